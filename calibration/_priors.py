"""Priors of the fitted coefficients: one table, sourced values and spreads.

The fit is MAP: the loss adds `weight / 2 * sum(((c - mean) / std)^2)` over the free coefficients, `c` taken
through the same transform from the unconstrained variable as everywhere else (`_coeffs.transform`), so the
Adam loss, the Gauss-Newton polish (one extra residual per coefficient) and the Newton polish of the EKF
likelihood minimise the same function. A coefficient the data cannot see stays at its prior mean instead of
wandering to the edge of its range.

The means are the defaults of `ppjax.BallParams` / `ppjax.FilterConfig`; the spreads cover the sourced range
at about 1-2 sigma. docs/calibration.md carries the same table.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Prior:
    """A Gaussian prior on a coefficient's value (in its own units) and where the numbers come from."""

    mean: float
    std: float
    source: str


# Nakashima et al. 2010 friction model, rolling case (alpha = 2/5, r = 20 mm) for the rebound means.
PRIORS: dict[str, Prior] = {
    "k_d": Prior(0.13, 0.015, "rho S C_D / (2 m) with C_D 0.40-0.50: 0.11-0.15 1/m; robot fits 0.129-0.141"),
    "k_m": Prior(1e-3, 4e-4, "C_M rho S r / (2 m), spin in rad/s: about 1e-3 (Koc et al.)"),
    "g": Prior(9.81, 0.02, "standard gravity; local values 9.78-9.83"),
    "a1": Prior(0.6, 0.12, "1 - alpha, rolling: 0.6; fitted ~0.75 (Zhang et al. 2014)"),
    "a2": Prior(0.6, 0.12, "as a1"),
    "a3": Prior(0.008, 0.004, "alpha r, rolling: 0.008 m"),
    "a4": Prior(-0.008, 0.004, "-alpha r, rolling: -0.008 m"),
    "b1": Prior(0.4, 0.15, "1 - 3 alpha / 2, rolling: 0.4; fitted 0.5-0.6 (Zhang et al. 2014)"),
    "b2": Prior(0.4, 0.15, "as b1"),
    "b3": Prior(-30.0, 15.0, "-3 alpha / (2 r), rolling: -30 1/m"),
    "b4": Prior(30.0, 15.0, "3 alpha / (2 r), rolling: 30 1/m"),
    "e_z": Prior(0.9, 0.04, "normal restitution, measured 0.88-0.93; fitted ~0.97 (Zhang et al. 2014)"),
    "e_w": Prior(1.0, 0.1, "friction model: the spin about the normal is kept (e_w = 1)"),
    "mu": Prior(
        0.25, 0.1, "ball-table friction, the order measured by Nakashima et al. 2010 (friction rebound)"
    ),
    "e_zv": Prior(
        0.0, 0.05, "restitution slope in the normal speed [s/m]: 0 is eq. 5 (speed rebound), no source"
    ),
    "a_angle": Prior(
        0.0, 0.3, "retention slope in the incidence sine: 0 is eq. 5 (speed rebound), no source"
    ),
    "a_side": Prior(0.0, 0.003, "sidespin kick [m]: 0 is eq. 5 (speed rebound), no source; r / 10 is 0.002"),
    "contact_offset": Prior(
        0.0, 0.005, "effective contact below the rigid one [m]: the ball deforms over ~1 ms; no source, wide"
    ),
    "meas_std": Prior(0.002, 0.0015, "stereo cameras at 100-200 Hz: 1-5 mm per axis [m]"),
    "accel_std": Prior(0.5, 0.5, "model error as white acceleration [m/s^2/sqrt(Hz)]: no source, wide"),
    "accel_scale_after_bounce": Prior(
        1.0, 1.0, "the acceleration noise after a bounce over accel_std [-]: 1 is one level, no source, wide"
    ),
    "spin_std": Prior(5.0, 5.0, "spin random walk [rad/s/sqrt(s)]: constant in flight, wide"),
    "rebound_vel_std": Prior(
        0.05, 0.3, "rebound model error along the table [m/s]: real bounces leave up to ~0.4 m/s"
    ),
    "rebound_normal_std": Prior(
        0.05, 0.1, "rebound model error normal to the table [m/s]: restitution scatters less; no source, wide"
    ),
    "rebound_spin_std": Prior(30.0, 30.0, "rebound spin model error [rad/s]: wide"),
}


def prior_arrays(names) -> tuple[list[float], list[float]]:
    """`(means, stds)` of the named coefficients, in order."""
    return [PRIORS[n].mean for n in names], [PRIORS[n].std for n in names]


def markdown_table() -> str:
    """The table as markdown (the docs' copy is checked against it)."""
    lines = ["| coefficient | prior mean | prior std | source |", "|---|---|---|---|"]
    for name, p in PRIORS.items():
        lines.append(f"| `{name}` | {p.mean:g} | {p.std:g} | {p.source} |")
    return "\n".join(lines)


__all__ = ["PRIORS", "Prior", "markdown_table", "prior_arrays"]
