"""The set's typical spin, the tracker's spin prior mean (`FilterConfig.spin_prior_mean`).

A track starts knowing nothing of the spin but its prior, and the first tenths of a second of flight say little
about it: a prior mean of zero pulls every early spin estimate, and with it every far prediction, towards a
ball without spin. The shots of one set share a kind of spin (a launcher's setting, a player's topspin), in the
frame of their travel. The trajectory fit estimates each trajectory's spin from all of its captures; their
median, in that frame, is the set's typical spin:

- topspin (about `z x h`, `h` the horizontal direction of the fitted initial velocity) and sidespin (about `z`):
  the median over the trajectories the fit used, shrunk towards 0 with the median's standard error against
  the tracker's `spin_prior_std` as the prior's spread (a set's mean spin is as uncertain as one shot's);
- the spin about the travel: 0, whatever the fit says (it exerts no Magnus force, so positions do not show it);
- the prior's spread (`spin_prior_std` of the written filter): the fitted topspins' and sidespins' root mean
  square deviation from their medians (a variance, not a robust spread: a Gaussian prior shrinks by the
  variance), at least `MIN_MODE_STD` and at most the starting file's. A prior wider than the set's spins lets
  a track's early spin estimates, and every far prediction made from them, stray further than the set's
  spins do.

A set of several spin settings (a launcher's backspin, no-spin and topspin folders, say) has no typical spin: a
median between its settings is a poor prior for each. So the fitted spins are also clustered (k-means on
topspin and sidespin, 2 to `MAX_MODES` clusters of at least `MIN_MODE_SHARE` of the trajectories, the number
by BIC, each cluster a Gaussian with its own spread along each axis): where more than one cluster is found,
the clusters' medians (shrunk as above), their shares and a within-mode spread make a Gaussian-sum prior, the
tracker's spin modes (`FilterConfig.spin_prior_mean` of shape (K, 3)). The within-mode std is `MODE_STD_FACTOR` times the pooled
robust spread of the spins about their cluster's median, at least `MIN_MODE_STD` and at most the single
prior's `spin_prior_std`. Whether the tracker uses the modes is decided by how well they predict
(`choose_spin_prior`): on a set whose fitted spins form clusters that are artefacts of the fit rather than of
the shots, a mixture predicts worse, and the single mean stays.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

MIN_TRAJECTORIES = 10  # fewer fitted trajectories: the prior mean stays the starting file's
MAX_MODES = 4  # the most spin modes tried
MIN_MODE_SHARE = 0.08  # the smallest cluster, as a fraction of the fitted trajectories ...
MIN_MODE_SIZE = 5  # ... and in trajectories
MODE_STD_FACTOR = 2.0  # the within-mode prior std over the pooled robust spread of the fitted spins
MIN_MODE_STD = 50.0  # [rad/s]: the within-mode prior std is at least this
KMEANS_RESTARTS = 10


@dataclasses.dataclass
class SpinModes:
    """A Gaussian-sum spin prior: per mode the mean [rad/s] (topspin, sidespin, 0), the share of the fitted
    trajectories, and the within-mode std [rad/s]; the BIC of each number of modes tried (1 first)."""

    means: tuple  # ((top, side, 0), ...)
    weights: tuple
    std: float
    bic: tuple

    def filter_fields(self) -> dict:
        """The `FilterConfig` fields of this prior."""
        import jax.numpy as jnp

        return {
            "spin_prior_mean": jnp.asarray(self.means, jnp.float64),
            "spin_prior_weight": jnp.asarray(self.weights, jnp.float64),
            "spin_prior_std": jnp.asarray(self.std, jnp.float64),
        }

    def lines(self) -> list[str]:
        modes = ", ".join(f"[{m[0]:+.0f}, {m[1]:+.0f}] ({w:.0%})" for m, w in zip(self.means, self.weights))
        return [f"spin modes (topspin, sidespin) [rad/s]: {modes}; within-mode std {self.std:.0f} rad/s"]

    def to_json(self) -> dict:
        return {
            "means": [list(m) for m in self.means],
            "weights": list(self.weights),
            "std": self.std,
            "bic": list(self.bic),
        }


@dataclasses.dataclass
class SpinPrior:
    """The spin prior mean [rad/s] (topspin, sidespin, about the travel), the medians it comes from, the robust
    spread (std) of the fitted spins and the trajectories used."""

    mean: tuple[float, float, float]
    median: tuple[float, float]
    spread: tuple[float, float]
    n_trajectories: int
    std: float  # [rad/s]: the tracker's spin_prior_std
    modes: SpinModes | None = None  # where the fitted spins form clusters

    def lines(self) -> list[str]:
        top, side = self.median
        out = [
            f"spin prior mean from {self.n_trajectories} fitted trajectories: topspin median {top:+.0f} rad/s "
            f"(spread {self.spread[0]:.0f}), sidespin {side:+.0f} (spread {self.spread[1]:.0f}); "
            f"spin_prior_mean [{self.mean[0]:+.1f}, {self.mean[1]:+.1f}, 0] rad/s, spin_prior_std {self.std:.0f}"
        ]
        return out + (self.modes.lines() if self.modes is not None else [])

    def to_json(self) -> dict:
        out = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}
        out["modes"] = None if self.modes is None else self.modes.to_json()
        return out


def travel_components(velocity: np.ndarray, spin: np.ndarray) -> np.ndarray:
    """(N, 3) topspin, sidespin and spin about the travel [rad/s] of world-frame spins (N, 3) of balls moving
    with `velocity` (N, 3): the inverse of `ppjax._model.kalman.spin_in_travel_frame` (horizontal travel)."""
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
    median, spread, mean = _shrunk_median(comps, prior_std)
    std = float(np.clip(np.sqrt(np.mean((comps - median) ** 2)), MIN_MODE_STD, prior_std))
    return SpinPrior(
        (float(mean[0]), float(mean[1]), 0.0),
        (float(median[0]), float(median[1])),
        (float(spread[0]), float(spread[1])),
        int(n),
        std,
        spin_modes(comps, prior_std),
    )


def _shrunk_median(comps: np.ndarray, prior_std: float):
    """The median of `comps` (n, 2), its robust spread, and the median shrunk towards 0 by its standard error
    against `prior_std`."""
    median = np.median(comps, axis=0)
    spread = 1.4826 * np.median(np.abs(comps - median), axis=0)
    se2 = (1.2533 * np.maximum(spread, 1.0)) ** 2 / len(comps)  # the median's variance, Gaussian spread
    return median, spread, prior_std**2 / (prior_std**2 + se2) * median


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Cluster labels of the rows of `x` (k-means++ starts, medians as centres, the best of restarts)."""
    best, best_cost = None, np.inf
    for _ in range(KMEANS_RESTARTS):
        centres = x[rng.choice(len(x), 1)]
        while len(centres) < k:
            d2 = ((x[:, None] - centres[None]) ** 2).sum(-1).min(1)
            centres = np.vstack([centres, x[rng.choice(len(x), p=d2 / d2.sum())]])
        for _ in range(100):
            labels = ((x[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
            new = np.array(
                [np.median(x[labels == j], 0) if (labels == j).any() else centres[j] for j in range(k)]
            )
            if np.allclose(new, centres):
                break
            centres = new
        cost = ((x - centres[labels]) ** 2).sum()
        if cost < best_cost:
            best, best_cost = labels, cost
    return best


def _bic(x: np.ndarray, labels: np.ndarray, k: int) -> float:
    """BIC of `k` Gaussian clusters, each with its own per-axis variance (means, variances, k - 1 shares), on
    the clusters' labels."""
    n, d = x.shape
    loglik = 0.0
    for j in range(k):
        g = x[labels == j]
        var = np.maximum(g.var(axis=0), 1.0)  # [rad^2/s^2]: a floor of 1 rad/s
        loglik += len(g) * np.log(len(g) / n) - 0.5 * len(g) * np.sum(np.log(2 * np.pi * var) + 1)
    return float(-2 * loglik + (2 * k * d + k - 1) * np.log(n))


def spin_modes(comps: np.ndarray, prior_std: float, seed: int = 0) -> SpinModes | None:
    """The Gaussian-sum spin prior of the fitted (topspin, sidespin) `comps` (n, 2) (see the module docstring),
    or None where one cluster describes them best."""
    n = len(comps)
    smallest = max(MIN_MODE_SIZE, math.ceil(MIN_MODE_SHARE * n))
    rng = np.random.default_rng(seed)
    bics, found = [_bic(comps, np.zeros(n, int), 1)], {}
    for k in range(2, MAX_MODES + 1):
        if k * smallest > n:
            break
        labels = _kmeans(comps, k, rng)
        if np.bincount(labels, minlength=k).min() < smallest:
            bics.append(math.inf)
            continue
        bics.append(_bic(comps, labels, k))
        found[k] = labels
    k = int(np.argmin(bics)) + 1
    if k == 1:
        return None
    labels = found[k]
    groups = [comps[labels == j] for j in range(k)]
    means = [_shrunk_median(g, prior_std)[2] for g in groups]
    deviations = np.concatenate([np.abs(g - np.median(g, 0)).ravel() for g in groups])
    std = float(np.clip(MODE_STD_FACTOR * 1.4826 * np.median(deviations), MIN_MODE_STD, prior_std))
    order = np.argsort([-len(g) for g in groups])
    return SpinModes(
        tuple((float(means[j][0]), float(means[j][1]), 0.0) for j in order),
        tuple(float(len(groups[j]) / n) for j in order),
        std,
        tuple(float(b) for b in bics),
    )


def spin_prior_note(n: int) -> str:
    return (
        f"the spin prior mean: {n} fitted trajectories (at least {MIN_TRAJECTORIES} needed): kept at the "
        "starting file's"
    )


def choose_spin_prior(params, config, traj, plane=None, *, modes: SpinModes):
    """The spin `modes` against `config`'s own (single) spin prior on the fitting trajectories `traj`: a
    `_tuner.Tuner` scored by the unfiltered hitting point's error against the single prior's; the modes are
    used where they score below it in at least `_tuner.CONFIDENCE` of bootstrap draws of the trajectories."""
    from ._tuner import Tuner

    own = {k: getattr(config, k) for k in ("spin_prior_mean", "spin_prior_weight", "spin_prior_std")}
    labels = ("one mean", f"{len(modes.means)} modes")
    tuner = Tuner("spin_modes", "spin modes", (own, modes.filter_fields()), labels)
    return tuner.choose(params, config, traj, plane)
