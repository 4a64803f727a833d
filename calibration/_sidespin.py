"""The sidespin's two settings chosen by the hitting error they give: the speed rebound's kick
(`BallParams.a_side`) and the sidespin prior that Part B predicts under (`FilterConfig.sidespin_prior_scale`).

Sidespin shows in a flight only through a small sideways curve, so before the bounce the filter's estimate of
it stays near its prior mean, and a prediction made a tenth of a second or more before the bounce rests on it.

- The kick: the bounce fit (`_bounces`) measures it against the filter's sidespin at the last capture before
  each bounce, but what moves a far prediction across the plane is the kick times an earlier estimate; on the
  recorded player shots the bounce fit's kick is smaller than the one whose predictions made before the bounce
  land nearest (benchmarks/results/real_data.md, *The sidespin kick varied by hand*). The candidates are the
  bounce fit's kick times `FACTORS`, with its sign, those within the kick's range (`_coeffs.BALL_BOUNDS`); a
  kick the bounces do not show (within `SIGNIFICANCE` standard errors of 0) is not scaled up.
- The prior's scale: a player's sidespins spread far more widely than the prior that keeps the filter steady
  (`spin_prior_std`), and what the sidespin does at the bounce and after it is then underestimated; on the
  recorded player shots predictions 0.3 s ahead land nearer with a wider prior
  (benchmarks/results/sidespin_prior.md). The candidates are the starting scale times `SCALES` (the first, 1:
  the filter's own posterior); a fixed spin (`spin_mode="fixed"`) has no prior to widen.

Each is a `_tuner.Tuner` scored by the per-capture prediction `H_k` against the start's (the fusion's memory is
chosen after them).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._coeffs import BALL_BOUNDS
from ._tuner import Choice, Tuner

FACTORS = (1.0, 1.5, 2.0, 3.0, 4.0)  # the candidate kicks, times the bounce fit's (the first: its own)
SIGNIFICANCE = 2.0  # the bounce fit's kick over its standard error, below which it is not scaled
KICK = ("auto", "off")  # `fit(kick=...)`: choose the kick by the hitting error, or keep the bounce fit's
SCALES = (1.0, 3.0, 10.0, 30.0)  # the candidate widenings of the sidespin prior's variance (the first: none)
SIDESPIN = ("auto", "off")  # `calibrate(sidespin=...)`: choose the scale by the hitting error, or keep it


def choose_kick(params, config, traj, plane=None, sigma: float = 0.0, factors=FACTORS) -> Choice | None:
    """The kick that predicts best on the fitting trajectories `traj` (see the module docstring), tracked with
    `config`; None where the model has no kick (`rebound != "speed"`) or the bounce fit's, `params.a_side` with
    its standard error `sigma` [m], is within `SIGNIFICANCE` sigma of 0 (or is 0)."""
    start = float(params.a_side)
    if params.rebound != "speed" or start == 0.0 or abs(start) < SIGNIFICANCE * sigma:
        return None
    _, lo, hi = BALL_BOUNDS["a_side"]
    kicks = [start * f for f in factors if lo <= start * f <= hi]  # a kick out of its range is no model
    candidates = tuple({"a_side": jnp.asarray(c, jnp.float64)} for c in kicks)
    labels = tuple(f"{1e3 * c:.3g} mm" for c in kicks)
    return Tuner("kick", "sidespin kick a_side", candidates, labels).choose(params, config, traj, plane)


def choose_sidespin_scale(params, config, traj, plane=None, scales=SCALES) -> Choice | None:
    """The `sidespin_prior_scale` that predicts best on the fitting trajectories `traj` (see the module
    docstring), of `config`'s own scale times `scales`; None for a fixed spin."""
    if config.spin_mode == "fixed":
        return None
    start = float(config.sidespin_prior_scale)
    values = [start * s for s in scales]
    candidates = tuple({"sidespin_prior_scale": jnp.asarray(c)} for c in values)
    labels = tuple(f"{c:g}" for c in values)
    tuner = Tuner("sidespin_prior_scale", "sidespin prior scale", candidates, labels)
    return tuner.choose(params, config, traj, plane)
