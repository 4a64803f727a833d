"""The set's typical spin, the tracker's spin prior mean (`FilterConfig.spin_prior_mean`).

A track starts knowing nothing of the spin but its prior, and the first tenths of a second of flight say little
about it: a prior mean of zero pulls every early spin estimate, and with it every far prediction, towards a
ball without spin. The shots of one set share a kind of spin (a launcher's setting, a player's topspin), in the
frame of their travel. The trajectory fit estimates each trajectory's spin from all of its captures; their
median, in that frame, is the set's typical spin:

- topspin (about `z x h`, `h` the horizontal direction of the fitted initial velocity) and sidespin (about `z`):
  the median over the trajectories the fit used, shrunk towards 0 with the median's standard error against
  the tracker's `spin_prior_std` as the prior's spread (a set's mean spin is as uncertain as one shot's);
- the spin about the travel: 0, whatever the fit says (it exerts no Magnus force, so positions do not show it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

MIN_TRAJECTORIES = 10  # fewer fitted trajectories: the prior mean stays the starting file's


@dataclasses.dataclass
class SpinPrior:
    """The spin prior mean [rad/s] (topspin, sidespin, about the travel), the medians it comes from, the robust
    spread (std) of the fitted spins and the trajectories used."""

    mean: tuple[float, float, float]
    median: tuple[float, float]
    spread: tuple[float, float]
    n_trajectories: int

    def lines(self) -> list[str]:
        top, side = self.median
        return [
            f"spin prior mean from {self.n_trajectories} fitted trajectories: topspin median {top:+.0f} rad/s "
            f"(spread {self.spread[0]:.0f}), sidespin {side:+.0f} (spread {self.spread[1]:.0f}); "
            f"spin_prior_mean [{self.mean[0]:+.1f}, {self.mean[1]:+.1f}, 0] rad/s"
        ]

    def to_json(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


def travel_components(velocity: np.ndarray, spin: np.ndarray) -> np.ndarray:
    """(N, 3) topspin, sidespin and spin about the travel [rad/s] of world-frame spins (N, 3) of balls moving
    with `velocity` (N, 3): the inverse of `ppjax._kalman.spin_in_travel_frame` (horizontal travel)."""
    h = velocity[:, :2] / np.maximum(np.linalg.norm(velocity[:, :2], axis=1, keepdims=True), 1e-9)
    top = -spin[:, 0] * h[:, 1] + spin[:, 1] * h[:, 0]
    axial = spin[:, 0] * h[:, 0] + spin[:, 1] * h[:, 1]
    return np.stack([top, spin[:, 2], axial], axis=1)


def measure_spin_prior(states0: np.ndarray, spins0: np.ndarray, prior_std: float) -> SpinPrior | None:
    """The spin prior from the fitted initial states (N, 6) and spins (N, 3) of the trajectories a fit used;
    None where fewer than `MIN_TRAJECTORIES`."""
    n = len(spins0)
    if n < MIN_TRAJECTORIES:
        return None
    comps = travel_components(np.asarray(states0)[:, 3:6], np.asarray(spins0))[:, :2]
    median = np.median(comps, axis=0)
    spread = 1.4826 * np.median(np.abs(comps - median), axis=0)
    se2 = (1.2533 * np.maximum(spread, 1.0)) ** 2 / n  # the median's variance, Gaussian spread
    weight = prior_std**2 / (prior_std**2 + se2)
    mean = weight * median
    return SpinPrior(
        (float(mean[0]), float(mean[1]), 0.0),
        (float(median[0]), float(median[1])),
        (float(spread[0]), float(spread[1])),
        int(n),
    )


def spin_prior_note(n: int) -> str:
    return (
        f"the spin prior mean: {n} fitted trajectories (at least {MIN_TRAJECTORIES} needed): kept at the "
        "starting file's"
    )
