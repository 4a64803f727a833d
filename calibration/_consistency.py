"""The hitting point's covariance scaled to its errors on the fitting trajectories: `FilterConfig.hit_cov_scale`.

Part B's covariance `c_h` comes from the filter's state covariance and the noise levels. On recorded data the two
disagree with the errors at the plane (model error is not white noise: the noise levels fitted to the captures
give, on the public recordings, a `c_h` whose hit NEES has a median of 0.3-1.1 where a consistent one has 2.37).
The fusion is unchanged by a common scale of its covariances, so a scale `s` moves no predicted point and
divides every hit NEES by `s`: over the captures before the crossing of the fitting trajectories (those
`ppjax evaluate` scores), the scale chosen brings the median of the fused point's NEES to the median of the
chi-square distribution with 3 degrees of freedom (the two in-plane axes and the time), clipped to
`[1e-2, 1e2]` times the starting scale. The median, not the mean: a few captures far off (a bounce the model
misses) would set the mean. Fewer than `MIN_CAPTURES` scored captures keep the starting scale.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

import ppjax

MIN_CAPTURES = 30
CHI2_3_MEDIAN = 2.365973884375338  # the median of the chi-square distribution with 3 degrees of freedom
FACTOR_RANGE = (1e-2, 1e2)  # the change of scale allowed in one choice


@dataclasses.dataclass(frozen=True)
class ScaleChoice:
    """The hitting point's covariance scale chosen on the fitting trajectories (see the module docstring)."""

    start: float  # the starting file's `hit_cov_scale`
    scale: float  # the chosen one
    n_captures: int  # scored captures
    inside_start: float  # fraction of fused-point NEES inside the band with the starting scale (NaN: none)
    inside: float  # ... with the chosen one

    def lines(self) -> list[str]:
        if self.n_captures < MIN_CAPTURES:
            return [
                f"hitting-point covariance scale: {self.n_captures} scored captures (needs {MIN_CAPTURES}): "
                f"kept at {self.start:.4g}"
            ]
        return [
            f"hitting-point covariance scale on {self.n_captures} captures: {self.start:.4g} -> {self.scale:.4g} "
            f"(fused hit NEES inside its 95% band: {self.inside_start:.1%} -> {self.inside:.1%})"
        ]

    def to_json(self) -> dict:
        clean = lambda x: x if math.isfinite(x) else None  # noqa: E731
        return {
            "start": self.start,
            "hit_cov_scale": self.scale,
            "n_captures": self.n_captures,
            "inside_start": clean(self.inside_start),
            "inside": clean(self.inside),
        }


def best_factor(nees: np.ndarray, band: tuple[float, float]) -> tuple[float, float, float]:
    """`(factor, inside at 1, inside at factor)`: the factor `f` that brings the median of `nees / f` to
    `CHI2_3_MEDIAN` (within `FACTOR_RANGE`; 1 where nothing is finite), and the fractions of `nees / f` inside
    `band` before and after."""
    lo, hi = band
    values = np.asarray(nees, np.float64)
    values = values[np.isfinite(values)]
    if not values.size:
        return 1.0, math.nan, math.nan
    factor = float(np.clip(np.median(values) / CHI2_3_MEDIAN, *FACTOR_RANGE))
    inside = lambda v: float(((v >= lo) & (v <= hi)).mean())  # noqa: E731
    return factor, inside(values), inside(values / factor)


def choose_hit_scale(params, config, traj, plane=None) -> tuple[ppjax.FilterConfig, ScaleChoice]:
    """`config` with `hit_cov_scale` chosen on the trajectories `traj` (see the module docstring), and the
    choice."""
    arrays = ppjax.evaluate_set(traj, params, plane=plane, config=config, baselines=(), chunk=len(traj))[
        "arrays"
    ]
    nees = arrays["nees"]["fused"]
    nees = nees[np.isfinite(nees)]
    start = float(config.hit_cov_scale)
    band = tuple(ppjax.nees_band(np.ones(1), 3)["band"])
    factor, at_start, at_best = best_factor(nees, band)
    if nees.size < MIN_CAPTURES:
        factor, at_best = 1.0, at_start
    choice = ScaleChoice(start, start * factor, int(nees.size), at_start, at_best)
    return dataclasses.replace(config, hit_cov_scale=choice.scale), choice
