"""A trajectory set arranged for fitting: valid samples first, each trajectory on its own clock, known spins.

NumPy only; the arrays go into the jitted losses as arguments (never as traced constants).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ppjax import Trajectories

from ._sim import refine_grid

SPIN_SOURCES = ("auto", "measured", "truth", "none")
# Samples used by the polynomial fit that starts each trajectory's initial state.
INIT_SAMPLES = 8


@dataclasses.dataclass(frozen=True, eq=False)
class FitData:
    """Trajectories for the losses (N trajectories, T samples, valid ones first).

    - `t`: (N, T) time since the trajectory's first valid sample [s], ascending; padding repeats the last time
      (zero steps); masked times may sit inside a gap (no interval is longer than the `max_interval` of
      `prepare`).
    - `pos`: (N, T, 3) positions [m], 0 where masked; `mask`: (N, T) valid samples.
    - `spin`: (N, 3) known spin [rad/s] (0 where unknown); `spin_known`: (N,) where it is known.
    - `t0`: (N,) the first valid sample's time in the input clock; `names`: (N,).
    - `spin_source`: where the known spins came from (`"measured"`, `"truth"` or `"none"`).
    """

    t: np.ndarray
    pos: np.ndarray
    mask: np.ndarray
    spin: np.ndarray
    spin_known: np.ndarray
    t0: np.ndarray
    names: np.ndarray
    spin_source: str

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def n_obs(self) -> int:
        """Number of residual components (3 per valid sample)."""
        return int(3 * self.mask.sum())


def known_spin(traj: Trajectories, source: str = "auto") -> tuple[np.ndarray | None, str]:
    """The spins to use as known, and their source.

    `"auto"`: the set's measured `spin` (spindoe) if it has one, else a synthetic set's `true_spin`, else
    none. Rows that are NaN count as unknown.
    """
    if source not in SPIN_SOURCES:
        raise ValueError(f"spin source must be one of {SPIN_SOURCES}, got {source!r}")
    if source in ("auto", "measured") and traj.spin is not None:
        return traj.spin, "measured"
    if source in ("auto", "truth") and traj.true_spin is not None:
        return traj.true_spin, "truth"
    if source in ("measured", "truth"):
        raise ValueError(f"spin source {source!r} asked for, but the set has no such spin")
    return None, "none"


def prepare(
    traj: Trajectories,
    spin_source: str = "auto",
    min_samples: int = 5,
    max_interval: float = 0.01,
    min_width: int = 0,
) -> FitData:
    """Arrange `traj` for fitting: valid samples sorted and first, masked times inserted into gaps longer than
    `max_interval` [s] (see `_sim.refine_grid`), padded to at least `min_width` samples (masked, zero steps).
    Fewer than `min_samples` valid samples raise a ValueError."""
    n, length = traj.t.shape
    lengths = traj.mask.sum(axis=1)
    short = np.flatnonzero(lengths < min_samples)
    if short.size:
        names = ", ".join(str(traj.names[i]) for i in short[:5])
        raise ValueError(
            f"{short.size} trajectories have fewer than {min_samples} valid samples ({names}...); "
            "select the others first (Trajectories.select)"
        )
    width = int(lengths.max())
    t = np.zeros((n, width))
    pos = np.zeros((n, width, 3))
    mask = np.zeros((n, width), bool)
    t0 = np.zeros(n)
    for i in range(n):
        m = traj.mask[i] & np.isfinite(traj.t[i]) & np.all(np.isfinite(traj.pos[i]), axis=-1)
        ti, pi = traj.t[i][m], traj.pos[i][m]
        order = np.argsort(ti, kind="stable")
        ti, pi = ti[order], pi[order]
        k = ti.size
        t0[i] = ti[0]
        t[i, :k] = ti - ti[0]
        t[i, k:] = t[i, k - 1]
        pos[i, :k] = pi
        mask[i, :k] = True
    t, pos, mask = refine_grid(t, pos, mask, max_interval)
    if min_width > t.shape[1]:
        extra = min_width - t.shape[1]
        t = np.concatenate([t, np.repeat(t[:, -1:], extra, axis=1)], axis=1)
        pos = np.concatenate([pos, np.zeros((n, extra, 3))], axis=1)
        mask = np.concatenate([mask, np.zeros((n, extra), bool)], axis=1)
    spin, source = known_spin(traj, spin_source)
    if spin is None:
        spin_arr, known = np.zeros((n, 3)), np.zeros(n, bool)
    else:
        known = np.all(np.isfinite(spin), axis=1)
        spin_arr = np.where(known[:, None], np.nan_to_num(spin), 0.0)
    return FitData(t, pos, mask, spin_arr, known, t0, np.asarray(traj.names), source)


def initial_states(data: FitData, n_samples: int = INIT_SAMPLES, tol: float = 0.006) -> np.ndarray:
    """(N, 6) initial position and velocity at each trajectory's first sample, from the data.

    A quadratic in time fitted per axis to the first `n_samples` valid samples; while a fitted sample misses
    by more than `tol` [m] (a bounce, an outlier among them), the last sample is dropped, down to 4 samples.
    The constant and linear terms are the position and velocity at t = 0.
    """
    out = np.zeros((len(data), 6))
    for i in range(len(data)):
        m = data.mask[i]
        t, p = data.t[i][m], data.pos[i][m]
        use = min(t.size, n_samples)
        while True:
            deg = 2 if use >= 4 else 1
            design = np.vander(t[:use], deg + 1, increasing=True)
            coef, *_ = np.linalg.lstsq(design, p[:use], rcond=None)
            miss = np.max(np.abs(design @ coef - p[:use]))
            if miss <= tol or use <= 4:
                break
            use -= 1
        out[i, :3] = coef[0]
        out[i, 3:] = coef[1]
    return out


def before_first_low(data: FitData) -> np.ndarray:
    """(N, T) mask of the valid samples before each trajectory's lowest one, where that is not its first or last
    sample (the first bounce, or the ball leaving the table); all valid samples otherwise.

    The nuisances are first fitted to these alone: the free flight then fixes where the simulated ball meets the
    table, so the whole-trajectory fit starts on the right side of the bounce (from a poor start it may find a
    flight that misses the table and fit the post-bounce samples as well as it can without it).
    """
    out = data.mask.copy()
    for i in range(len(data)):
        idx = np.flatnonzero(data.mask[i])
        low = int(np.argmin(data.pos[i, idx, 2]))
        if 4 <= low < idx.size - 1:
            out[i, idx[low - 1] :] = False
    return out


def split(n: int, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random (train, held-out) index arrays; `fraction` of the trajectories (at least 1 if > 0) held out."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"holdout fraction must be in [0, 1), got {fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_out = 0 if fraction == 0 else max(1, int(round(fraction * n)))
    if n - n_out < 1:
        raise ValueError(f"holdout {fraction} leaves no trajectory to fit")
    return np.sort(perm[n_out:]), np.sort(perm[:n_out])


# The public name of `prepare` (`ppjax.calibration.prepare_fit_data`): `ppjax.prepare` is the tracker's.
prepare_fit_data = prepare
