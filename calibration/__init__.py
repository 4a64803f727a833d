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

_EXPORTS = {
    "BALL_BOUNDS": "._coeffs",
    "DEFAULT_FREE": "._coeffs",
    "NOISE_BOUNDS": "._coeffs",
    "HitErrors": "._evaluate",
    "hit_errors": "._evaluate",
    "reference_crossings": "._evaluate",
    "CoefficientFit": "._fit",
    "FitResult": "._fit",
    "fit": "._fit",
    "PRIORS": "._priors",
    "Validation": "._validate",
    "calibrate": "._validate",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ppjax.calibration' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:
    from ._coeffs import BALL_BOUNDS as BALL_BOUNDS
    from ._coeffs import DEFAULT_FREE as DEFAULT_FREE
    from ._coeffs import NOISE_BOUNDS as NOISE_BOUNDS
    from ._evaluate import HitErrors as HitErrors
    from ._evaluate import hit_errors as hit_errors
    from ._evaluate import reference_crossings as reference_crossings
    from ._fit import CoefficientFit as CoefficientFit
    from ._fit import FitResult as FitResult
    from ._fit import fit as fit
    from ._priors import PRIORS as PRIORS
    from ._validate import Validation as Validation
    from ._validate import calibrate as calibrate
