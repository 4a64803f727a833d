"""The hitting point's covariance scaled to its errors on the fitting trajectories: `FilterConfig.hit_cov_scale`.

Part B's covariance `c_h` comes from the filter's state covariance and the noise levels. On recorded data it is
the wrong size at the plane (model error is not white noise: on the public recordings, with the default noise
levels, the fused point's hit NEES runs well below the 2.37 median of a consistent one;
benchmarks/results/shipped_models.md).
The fusion is unchanged by a common scale of its covariances, so a scale `s` moves no predicted point and
divides every hit NEES by `s`. Over the captures before the crossing of the fitting trajectories (those
`ppjax evaluate` scores), the scale chosen puts the most of the fused point's NEES inside the two-sided 95%
chi-square band (3 dof: the two in-plane axes and the time), on a log grid of factors from 1e-2 to 1e2 on the
starting scale, for each growth rate of `GROWTH` (`FilterConfig.hit_cov_growth`: the covariance of a
prediction `tau` seconds ahead of its crossing times `exp(growth tau)`, which moves no point either). The
fraction inside is flat near its best, so of the factors within `PLATEAU` of the best the one nearest the
median match is taken (the factor that brings the median NEES to chi2(3)'s, 2.37): on NEES that are chi-square
shaped but mis-scaled that recovers the scale, and on heavy-tailed ones (SpinDOE's, where the median match
alone puts the tail above the band) the fraction inside stays the best (both measured:
benchmarks/results/design_choices.md). Of the growth rates, the one whose best fraction is highest, unless it
beats the starting rate's by less than `PLATEAU`. Then, at that rate, the covariance's shape
(`FilterConfig.hit_cov_shape`: standard-deviation factors along the plane's vertical axis, its horizontal axis
and time, which move no point either): of the factors `SHAPES` on the two spatial axes relative to time
(normalised to a geometric mean of 1, so the scale keeps the covariance's size), each with its best scale
factor, the shapes within `PLATEAU` of the best fraction inside, the one nearest the starting shape; it
replaces the starting shape only where it beats it by more than `PLATEAU`. (On the SpinDOE recordings the
covariance is too wide across the table and too narrow in time, and the shape puts more of the held-out NEES
inside the band: benchmarks/results/real_data.md.) Fewer than `MIN_CAPTURES` scored captures keep the starting
scale, growth and shape.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

import ppjax

from ._tuner import Choice

MIN_CAPTURES = 30
CHI2_3_MEDIAN = 2.365973884375338  # the median of the chi-square distribution with 3 degrees of freedom
GRID = 10.0 ** np.arange(-2.0, 2.0 + 1e-9, 0.005)  # candidate factors on the starting scale
PLATEAU = 0.005  # fractions inside the band within this of the best count as the best
GROWTH = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)  # [1/s], candidate `hit_cov_growth` rates
SHAPES = 10.0 ** np.arange(-0.6, 0.6 + 1e-9, 0.1)  # candidate factors of each spatial axis relative to time


def _label(scale, growth, shape) -> str:
    return f"scale {scale:.4g}, growth {growth:.3g} /s, shape ({', '.join(f'{v:.3g}' for v in shape)})"


def best_factor(nees: np.ndarray, band: tuple[float, float]) -> tuple[float, float, float]:
    """`(factor, inside at 1, inside at factor)`: the factor `f` of `GRID` that puts (within `PLATEAU`) the most
    of `nees / f` inside `band`, the nearest to the median match (see the module docstring); 1 where nothing is
    finite."""
    lo, hi = band
    values = np.asarray(nees, np.float64)
    values = values[np.isfinite(values)]
    if not values.size:
        return 1.0, math.nan, math.nan
    values = np.sort(values)
    inside = (
        np.searchsorted(values, hi * GRID, "right") - np.searchsorted(values, lo * GRID, "left")
    ) / values.size
    best = np.flatnonzero(inside >= inside.max() - PLATEAU)
    median_match = max(np.median(values), 1e-300) / CHI2_3_MEDIAN
    pick = best[np.argmin(np.abs(np.log(GRID[best] / median_match)))]
    at_one = float(((values >= lo) & (values <= hi)).mean())
    return float(GRID[pick]), at_one, float(inside[pick])


def choose_hit_scale(params, config, traj, plane=None) -> Choice:
    """`hit_cov_scale`, `hit_cov_growth` and `hit_cov_shape` chosen on the trajectories `traj` (see the module
    docstring), scored by the fraction of the fused point's NEES outside the band."""
    arrays = ppjax.evaluate_set(traj, params, plane=plane, config=config, baselines=(), chunk=len(traj))[
        "arrays"
    ]
    nees = np.asarray(arrays["nees"]["fused"])
    tau = np.clip(arrays["methods"]["fused"][0][..., 3] - arrays["t"], 0.0, config.horizon)
    ok = np.isfinite(nees) & np.isfinite(tau)
    terms = nees_terms(arrays["hit_axes"]["err"][ok], arrays["hit_axes"]["cov"][ok])
    nees, tau = nees[ok], tau[ok]
    start, growth0 = float(config.hit_cov_scale), float(config.hit_cov_growth)
    shape0 = np.asarray(config.hit_cov_shape, np.float64)
    band = tuple(ppjax.nees_band(np.ones(1), 3)["band"])
    factor, growth, at_start, at_best = best_factor_and_growth(nees, tau, growth0, band)
    terms = terms * np.exp((growth0 - growth) * tau)[:, None, None]
    ratio, factor, at_best = best_shape(terms, band, (factor, at_best))
    tried = [(start, growth0, shape0), (start * factor, growth, shape0 * ratio)]
    candidates = tuple(
        {"hit_cov_scale": s, "hit_cov_growth": g, "hit_cov_shape": jnp.asarray(r)} for s, g, r in tried
    )
    few = nees.size < MIN_CAPTURES
    return Choice(
        "hit_cov",
        "hitting-point covariance",
        candidates,
        tuple(_label(*c) for c in tried),
        (1 - at_start, 1 - at_best),
        int(not few),
        int(not few),
        int(nees.size),
        "fused hit NEES outside its 95% band",
        unit="scored captures",
        note=f"{MIN_CAPTURES} scored captures needed" if few else "",
    )


def nees_terms(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(N, 3, 3) `e_i e_j (C^-1)_ij` per capture, so that a covariance reshaped to `R C R` (`R =
    diag(r)`) has the NEES `sum_ij terms_ij / (r_i r_j)`."""
    err = np.asarray(err, np.float64)
    return err[:, :, None] * err[:, None, :] * np.linalg.inv(np.asarray(cov, np.float64))


def best_shape(terms: np.ndarray, band, unshaped: tuple[float, float]) -> tuple[np.ndarray, float, float]:
    """`(ratio, factor, inside)`: the shape ratio `r` (3,) on the starting covariance, with its scale factor
    and fraction inside `band`, of the `SHAPES` grid (see the module docstring); `unshaped` is the unshaped
    covariance's `(factor, inside)`, kept unless a shape beats it by more than `PLATEAU`."""
    v, h = np.meshgrid(SHAPES, SHAPES, indexing="ij")
    ratios = np.stack([v.ravel(), h.ravel(), np.ones(v.size)], axis=-1)
    ratios /= np.cbrt(ratios.prod(axis=-1, keepdims=True))
    weights = 1.0 / (ratios[:, :, None] * ratios[:, None, :])  # (S, 3, 3)
    values = np.einsum("nij,sij->sn", terms, weights)
    scored = [best_factor(row, band) for row in values]
    inside = np.array([x[2] for x in scored])
    if not inside.size or inside.max() <= unshaped[1] + PLATEAU:
        return np.ones(3), *unshaped
    near = np.flatnonzero(inside >= inside.max() - PLATEAU)
    pick = near[np.argmin(np.abs(np.log(ratios[near])).sum(axis=-1))]
    return ratios[pick], scored[pick][0], float(inside[pick])


def best_factor_and_growth(nees, tau, growth0: float, band) -> tuple[float, float, float, float]:
    """`(factor, growth, inside at the start, inside at the choice)` for NEES computed with the growth rate
    `growth0` at times to go `tau` [s]: of `GROWTH`, the rate whose `best_factor` puts the most inside `band`
    (the starting rate unless another beats it by more than `PLATEAU`), and its factor."""
    # Another growth rate divides each NEES by exp((growth - growth0) tau).
    tried = {g: best_factor(nees * np.exp((growth0 - g) * tau), band) for g in (growth0, *GROWTH)}
    best = max(tried, key=lambda g: tried[g][2])
    growth = best if tried[best][2] > tried[growth0][2] + PLATEAU else growth0
    return tried[growth][0], growth, tried[growth0][1], tried[growth][2]
