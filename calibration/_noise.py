"""The filter's noise levels for the model file's "filter" section: MAP under the EKF likelihood.

After the coefficients are fitted, the tracker's own filter (`ppjax.ekf` with the settings it will run with,
gate included) is run over the fitted trajectories, and its innovation log-likelihood plus the noise levels'
priors (`_priors.PRIORS`) is maximised by a coordinate search on a logarithmic grid: a few rounds, each level
in turn over factors of `GRID_SPAN` around its current value, the span shrinking each round; a level whose best
value lies at its grid's edge is searched again around it (up to `MAX_SHIFTS` times), so that the search
reaches a likelihood's optimum however far it lies from the start (the exact model's acceleration noise is
two decades below a recorded set's). Forward runs
only (one compile; the levels are array leaves): no reverse mode through the filter, which is slow to compile
(benchmarks/results/hit_loss.md), and a search is indifferent to the likelihood's kinks where the gate admits
or rejects a capture.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import ppjax

from ._priors import PRIORS
from ._tuner import Choice, Tuner

# The levels `calibration fit` estimates by default (the others keep the starting file's values).
NOISE_FITTED = ("meas_std", "accel_std", "rebound_vel_std", "rebound_spin_std")
GRID_SPAN = 4.0  # first round: factors 1/4 .. 4 around the start
GRID_POINTS = 9
ROUNDS = 3
MAX_SHIFTS = 4  # searches again around a level whose best value is at its grid's edge, per round
# The candidate factors on the starting file's `accel_scale_after_bounce` (the first: none).
AFTER_BOUNCE_SCALES = (1.0, 1.5, 2.0, 3.0)
AFTER_BOUNCE = ("auto", "off")  # `calibrate(after_bounce=...)`: choose it by the hitting error, or keep it


@eqx.filter_jit
def _neg_loglik(params, config, t, pos, mask):
    return -jnp.sum(ppjax.ekf(params, t, pos, mask, config=config).loglik)


def _levels_of(name: str, value: float, names) -> dict:
    """The fields a trial value of `name` sets: with no lateral level of its own searched, the rebound's error
    along the table is the same across the travel as along it."""
    out = {name: jnp.asarray(value, jnp.float64)}
    if name == "rebound_vel_std" and "rebound_lateral_std" not in names:
        out["rebound_lateral_std"] = out[name]
    return out


def fit_noise(
    params: ppjax.BallParams,
    config: ppjax.FilterConfig,
    traj: ppjax.Trajectories,
    names=NOISE_FITTED,
    *,
    prior_weight: float = 1.0,
    say=None,
) -> Choice:
    """The noise levels `names` of `config` at the MAP of the EKF likelihood on `traj` (see the module): a
    `Choice` of the starting and the fitted levels, scored by the negative log-posterior per capture
    coordinate."""
    say = say or (lambda line: None)
    t = jnp.asarray(traj.t, jnp.float64)
    pos = jnp.asarray(traj.pos, jnp.float64)
    mask = jnp.asarray(traj.mask)
    n_obs = max(3 * int(np.asarray(traj.mask).sum()), 1)
    params = params.astype(jnp.float64)
    config = config.astype(jnp.float64)
    ppjax.ekf(params, traj.t[:1], traj.pos[:1], traj.mask[:1], config=config)  # validates, concretely

    def objective(cfg) -> float:
        value = float(_neg_loglik(params, cfg, t, pos, mask))
        for n in names:
            p = PRIORS[n]
            value += 0.5 * prior_weight * ((float(getattr(cfg, n)) - p.mean) / p.std) ** 2
        return value if math.isfinite(value) else math.inf

    levels = lambda c: ", ".join(f"{n} {float(c[n]):.4g}" for n in names)  # noqa: E731
    start = {n: float(getattr(config, n)) for n in names}
    best = objective(config)
    before = best
    for r in range(ROUNDS):
        span = GRID_SPAN ** (1.0 / 2**r)
        for n in names:
            for _ in range(1 + MAX_SHIFTS):
                current, edge = float(getattr(config, n)), False
                factors = np.exp(np.linspace(-math.log(span), math.log(span), GRID_POINTS))
                for k, f in enumerate(factors):
                    trial = dataclasses.replace(config, **_levels_of(n, current * f, names))
                    value = objective(trial)
                    if value < best:
                        best, config, edge = value, trial, k in (0, GRID_POINTS - 1)
                if not edge:
                    break
        fitted = {n: getattr(config, n) for n in names}
        if "rebound_vel_std" in names and "rebound_lateral_std" not in names:
            fitted["rebound_lateral_std"] = config.rebound_lateral_std
        say(f"filter noise, round {r + 1}/{ROUNDS}: {levels(fitted)}  -log posterior {best / n_obs:.6g}")
    return Choice(
        "noise",
        "filter noise levels (EKF likelihood, MAP)",
        (start, fitted),
        (levels(start), levels(fitted)),
        (before / n_obs, best / n_obs),
        1,
        1,
        len(traj),
        "-log posterior per capture coordinate",
    )


def choose_after_bounce_scale(params, config, traj, plane=None, scales=AFTER_BOUNCE_SCALES) -> Choice:
    """`accel_scale_after_bounce` chosen by the hitting error of the fitting trajectories `traj` (`plane` as for
    `ppjax evaluate`): of `config`'s own factor times `scales`, a guarded `_tuner.Tuner`. The likelihood scores
    the next capture, a few milliseconds ahead, and after a bounce it asks for less noise (the bounce's error
    is in the rebound's levels); a prediction made after the bounce reaches a tenth of a second ahead, where
    what the rebound and the spin left in the flight grows, and more noise, following the newest captures
    more closely, may predict it better. Only the predictions made after a bounce change, and those from
    before it through Part B's covariance."""
    tuner = Tuner.scaled("accel_scale_after_bounce", "acceleration noise after the bounce", config, scales)
    return tuner.choose(params, config, traj, plane)
