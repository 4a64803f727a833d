"""calibration: fit the ball model's coefficients (drag, Magnus, rebound) to recorded trajectories.

It builds on `ppjax` (which never imports it). Two losses: a robust trajectory fit with per-trajectory initial
state and spin, and the EKF's innovation likelihood; Adam (optax) then a Gauss-Newton / Newton polish; an
uncertainty and an identifiability flag for every fitted coefficient. See `fit`, and `python -m calibration
fit`.
"""

from ._coeffs import BALL_BOUNDS as BALL_BOUNDS
from ._coeffs import DEFAULT_FREE as DEFAULT_FREE
from ._coeffs import NOISE_BOUNDS as NOISE_BOUNDS
from ._evaluate import HitErrors as HitErrors
from ._evaluate import hit_errors as hit_errors
from ._evaluate import reference_crossings as reference_crossings
from ._fit import CoefficientFit as CoefficientFit
from ._fit import FitResult as FitResult
from ._fit import fit as fit

__all__ = [
    "BALL_BOUNDS",
    "DEFAULT_FREE",
    "NOISE_BOUNDS",
    "CoefficientFit",
    "FitResult",
    "HitErrors",
    "fit",
    "hit_errors",
    "reference_crossings",
]
