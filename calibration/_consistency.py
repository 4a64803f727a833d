"""The hitting point's covariance scaled to its errors on the fitting trajectories: `FilterConfig.hit_cov_scale`.

Part B's covariance `c_h` comes from the filter's state covariance and the noise levels. On recorded data it is
the wrong size at the plane (model error is not white noise: on the public recordings, with the default noise
levels, the fused point's hit NEES has a median of 0.3-1.1 where a consistent one has 2.37).
The fusion is unchanged by a common scale of its covariances, so a scale `s` moves no predicted point and
divides every hit NEES by `s`. Over the captures before the crossing of the fitting trajectories (those
`ppjax evaluate` scores), the scale chosen puts the most of the fused point's NEES inside the two-sided 95%
chi-square band (3 dof: the two in-plane axes and the time), on a log grid of factors from 1e-2 to 1e2 on the
starting scale, for each growth rate of `GROWTH` (`FilterConfig.hit_cov_growth`: the covariance of a
prediction `tau` seconds ahead of its crossing times `exp(growth tau)`, which moves no point either). The
fraction inside is flat near its best, so of the factors within `PLATEAU` of the best the one nearest the
median match is taken (the factor that brings the median NEES to chi2(3)'s, 2.37): on
NEES that are chi-square shaped but mis-scaled that recovers the scale to ~10%, and on heavy-tailed ones
(SpinDOE's: the median match alone puts the tail above the band, 79% inside -> 74% on a fitting fold) the
fraction inside stays the best. Of the growth rates, the one whose best fraction is highest, unless it beats
the starting rate's by less than `PLATEAU`. Fewer than `MIN_CAPTURES` scored captures keep the starting scale
and growth.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

import ppjax

MIN_CAPTURES = 30
CHI2_3_MEDIAN = 2.365973884375338  # the median of the chi-square distribution with 3 degrees of freedom
GRID = 10.0 ** np.arange(-2.0, 2.0 + 1e-9, 0.005)  # candidate factors on the starting scale
PLATEAU = 0.005  # fractions inside the band within this of the best count as the best
GROWTH = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0)  # [1/s], candidate `hit_cov_growth` rates


@dataclasses.dataclass(frozen=True)
class ScaleChoice:
    """The hitting point's covariance scale chosen on the fitting trajectories (see the module docstring)."""

    start: float  # the starting file's `hit_cov_scale`
    scale: float  # the chosen one
    n_captures: int  # scored captures
    inside_start: float  # fraction of fused-point NEES inside the band with the starting scale (NaN: none)
    inside: float  # ... with the chosen one
    growth_start: float = 0.0  # the starting file's `hit_cov_growth` [1/s]
    growth: float = 0.0  # the chosen one

    def lines(self) -> list[str]:
        if self.n_captures < MIN_CAPTURES:
            return [
                f"hitting-point covariance scale: {self.n_captures} scored captures (needs {MIN_CAPTURES}): "
                f"kept at {self.start:.4g}"
            ]
        return [
            f"hitting-point covariance scale on {self.n_captures} captures: {self.start:.4g} -> {self.scale:.4g}, "
            f"growth {self.growth_start:.3g} -> {self.growth:.3g} /s (fused hit NEES inside its 95% band: "
            f"{self.inside_start:.1%} -> {self.inside:.1%})"
        ]

    def to_json(self) -> dict:
        clean = lambda x: x if math.isfinite(x) else None  # noqa: E731
        return {
            "start": self.start,
            "hit_cov_scale": self.scale,
            "n_captures": self.n_captures,
            "inside_start": clean(self.inside_start),
            "inside": clean(self.inside),
            "growth_start": self.growth_start,
            "hit_cov_growth": self.growth,
        }


def best_factor(nees: np.ndarray, band: tuple[float, float]) -> tuple[float, float, float]:
    """`(factor, inside at 1, inside at factor)`: the factor `f` of `GRID` that puts (within `PLATEAU`) the most
    of `nees / f` inside `band`, the nearest to the median match (see the module docstring); 1 where nothing is
    finite."""
    lo, hi = band
    values = np.asarray(nees, np.float64)
    values = values[np.isfinite(values)]
    if not values.size:
        return 1.0, math.nan, math.nan
    inside = ((values[None, :] >= lo * GRID[:, None]) & (values[None, :] <= hi * GRID[:, None])).mean(axis=1)
    best = np.flatnonzero(inside >= inside.max() - PLATEAU)
    median_match = max(np.median(values), 1e-300) / CHI2_3_MEDIAN
    pick = best[np.argmin(np.abs(np.log(GRID[best] / median_match)))]
    at_one = float(((values >= lo) & (values <= hi)).mean())
    return float(GRID[pick]), at_one, float(inside[pick])


def choose_hit_scale(params, config, traj, plane=None) -> tuple[ppjax.FilterConfig, ScaleChoice]:
    """`config` with `hit_cov_scale` and `hit_cov_growth` chosen on the trajectories `traj` (see the module
    docstring), and the choice."""
    arrays = ppjax.evaluate_set(traj, params, plane=plane, config=config, baselines=(), chunk=len(traj))[
        "arrays"
    ]
    nees = np.asarray(arrays["nees"]["fused"])
    tau = np.clip(arrays["methods"]["fused"][0][..., 3] - arrays["t"], 0.0, config.horizon)
    ok = np.isfinite(nees) & np.isfinite(tau)
    nees, tau = nees[ok], tau[ok]
    start, growth0 = float(config.hit_cov_scale), float(config.hit_cov_growth)
    band = tuple(ppjax.nees_band(np.ones(1), 3)["band"])
    factor, growth, at_start, at_best = best_factor_and_growth(nees, tau, growth0, band)
    if nees.size < MIN_CAPTURES:
        factor, growth, at_best = 1.0, growth0, at_start
    choice = ScaleChoice(start, start * factor, int(nees.size), at_start, at_best, growth0, growth)
    return dataclasses.replace(config, hit_cov_scale=choice.scale, hit_cov_growth=growth), choice


def best_factor_and_growth(nees, tau, growth0: float, band) -> tuple[float, float, float, float]:
    """`(factor, growth, inside at the start, inside at the choice)` for NEES computed with the growth rate
    `growth0` at times to go `tau` [s]: of `GROWTH`, the rate whose `best_factor` puts the most inside `band`
    (the starting rate unless another beats it by more than `PLATEAU`), and its factor."""
    # Another growth rate divides each NEES by exp((growth - growth0) tau).
    tried = {g: best_factor(nees * np.exp((growth0 - g) * tau), band) for g in (growth0, *GROWTH)}
    best = max(tried, key=lambda g: tried[g][2])
    growth = best if tried[best][2] > tried[growth0][2] + PLATEAU else growth0
    return tried[growth][0], growth, tried[growth0][1], tried[growth][2]
