"""The sidespin prior that Part B predicts under (`FilterConfig.sidespin_prior_scale`), chosen by the hitting
error it gives.

Sidespin shows in a flight only through a small sideways curve, so before the bounce the filter's estimate of
it stays near its prior mean, and a prediction made a tenth of a second or more before the bounce rests on it.
A player's sidespins spread far more widely than the prior that keeps the filter steady (`spin_prior_std`), and
what the sidespin does at the bounce and after it is then underestimated; on the recorded player shots
predictions 0.3 s ahead land nearer with a wider prior (benchmarks/results/sidespin_prior.md). The candidates
are the starting scale times `SCALES` (the first, 1: the filter's own posterior); a fixed spin
(`spin_mode="fixed"`) has no prior to widen. A `_tuner.Tuner` scored by the per-capture prediction `H_k`
against the start's.
"""

from __future__ import annotations

from ._tuner import Choice, Tuner

SCALES = (1.0, 3.0, 10.0, 30.0)  # the candidate widenings of the sidespin prior's variance (the first: none)
SIDESPIN = ("auto", "off")  # `calibrate(sidespin=...)`: choose the scale by the hitting error, or keep it


def choose_sidespin_scale(params, config, traj, plane=None, scales=SCALES) -> Choice | None:
    """The `sidespin_prior_scale` that predicts best on the fitting trajectories `traj` (see the module
    docstring), of `config`'s own scale times `scales`; None for a fixed spin."""
    if config.spin_mode == "fixed":
        return None
    tuner = Tuner.scaled("sidespin_prior_scale", "sidespin prior scale", config, scales)
    return tuner.choose(params, config, traj, plane)
