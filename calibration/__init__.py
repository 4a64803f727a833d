"""calibration: fit the ball model's coefficients (drag, Magnus, rebound) to recorded trajectories.

It builds on `ppjax` (which never imports it). Two losses: a robust trajectory fit with per-trajectory initial
state and spin, and the EKF's innovation likelihood; Adam (optax) then a Gauss-Newton / Newton polish; an
uncertainty and an identifiability flag for every fitted coefficient. See `fit`, and `python -m ppjax.calibration
fit` (or `ppjax calibrate`).

The names below are imported from their modules on first use, so that the command line's `--help` does not
load JAX.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

_MODULES = {
    "._bounces": ("Bounces", "bounce_terms", "collect_bounces"),
    "._learned": ("ResidualFit", "fit_learned"),
    "._coeffs": ("BALL_BOUNDS", "DEFAULT_FREE", "NOISE_BOUNDS"),
    "._data": ("prepare_fit_data",),
    "._evaluate": (
        "capture_errors",
        "planes_for",
        "reference_crossings",
    ),
    "._fit": ("CoefficientFit", "FitResult", "fit"),
    "._priors": ("PRIORS",),
    "._tuner": ("Choice",),
    "._validate": ("calibrate", "summarise", "tune"),
    ".__main__": ("build_parser", "run_fit"),
}
_EXPORTS = {name: module for module, names in _MODULES.items() for name in names}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # the names, for type checkers and editors
    from .__main__ import build_parser, run_fit  # noqa: F401
    from ._bounces import Bounces, bounce_terms, collect_bounces  # noqa: F401
    from ._coeffs import BALL_BOUNDS, DEFAULT_FREE, NOISE_BOUNDS  # noqa: F401
    from ._data import prepare_fit_data  # noqa: F401
    from ._evaluate import (  # noqa: F401
        capture_errors,
        planes_for,
        reference_crossings,
    )
    from ._fit import CoefficientFit, FitResult, fit  # noqa: F401
    from ._learned import ResidualFit, fit_learned  # noqa: F401
    from ._priors import PRIORS  # noqa: F401
    from ._tuner import Choice  # noqa: F401
    from ._validate import calibrate, summarise, tune  # noqa: F401
