"""The learned part of `rebound="learned"`: a small network correcting the physical rebound.

Eq. 5-6 (and the speed model on top of it) leave real bounces' outgoing velocity a few tenths of a m/s off
along the table (docs/calibration.md, *The bounces*), and part of that follows the impact in ways no
coefficient of theirs does. `ReboundResidual` is a one-hidden-layer perceptron that adds a correction to the
speed model's outgoing velocity and spin, from the incoming velocity and spin. It works in the frame of the
ball's travel (along the horizontal velocity, across it, up), so that one correction serves every direction of
play, on inputs divided by `in_scale` and outputs multiplied by `out_scale`. Its output layer starts at zero:
an unfitted residual is the physical rebound exactly. Its weights are leaves like every coefficient, so the
tracker can be differentiated through them and the model file holds them (`residual_to_dict`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .fields import as_leaf

HIDDEN = 16  # units of the hidden layer (tanh): smooth, so the EKF's Jacobians through it are too
# The inputs' default scales: the incoming velocity along / across the travel and up [m/s], the spin about
# the travel axis, the topspin axis and the vertical [rad/s] (`calibration` sets them from the bounces).
IN_SCALE = (5.0, 1.0, 4.0, 100.0, 100.0, 100.0)
# The outputs' scales: the velocity correction [m/s] and the spin correction [rad/s] per unit of output.
OUT_SCALE = (0.5, 0.5, 0.5, 50.0, 50.0, 50.0)
# [m/s]: below this horizontal speed the direction of travel fades out rather than divide by nearly zero.
TRAVEL_FLOOR = 1e-2
_ARRAYS = (
    "hidden_weight",
    "hidden_bias",
    "out_weight",
    "out_bias",
    "linear_weight",
    "hidden_inputs",
    "in_scale",
    "out_scale",
)
_SHAPES = {
    "hidden_weight": (HIDDEN, 6),
    "hidden_bias": (HIDDEN,),
    "out_weight": (6, HIDDEN),
    "out_bias": (6,),
    "linear_weight": (6, 6),
    "hidden_inputs": (6,),
    "in_scale": (6,),
    "out_scale": (6,),
}


def _initial_hidden(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A fixed random hidden layer (NumPy: building a model compiles nothing): distinct units, so that the
    output layer's fit can use them, scaled so that normalised inputs fall in tanh's curved range."""
    rng = np.random.default_rng(seed)
    return rng.normal(0.0, 1.0 / math.sqrt(6), (HIDDEN, 6)), rng.normal(0.0, 0.5, HIDDEN)


class ReboundResidual(eqx.Module):
    """The learned correction of `rebound="learned"`: `out_scale * (W2 tanh(W1 (m * x) + b1) + L x + b2)` with
    `x = u / in_scale`, `u` the incoming velocity [m/s] and spin [rad/s] in the travel frame (`travel_frame`), added
    to the speed model's outgoing velocity and spin in that frame. The linear part `L` carries what a change of
    eq. 5's coefficients would (a retention, a spin coupling), the hidden layer what no coefficient does, from
    the inputs `m` (0 or 1 each) lets it read.

    **Arguments** (each an array leaf; defaults: a fixed random hidden layer and a zero output layer, i.e. no
    correction):

    - `hidden_weight` (16, 6), `hidden_bias` (16,): the hidden layer [-].
    - `out_weight` (6, 16), `out_bias` (6,), `linear_weight` (6, 6): the output layer and the linear part
      [-]; all zero: the physical rebound.
    - `hidden_inputs` (6,): which inputs the hidden layer reads (1) or not (0) [-]; default all.
    - `in_scale` (6,): what the inputs are divided by: velocity along, across the travel and up [m/s], spin
      about the travel axis, the topspin axis (`z x travel`) and up [rad/s].
    - `out_scale` (6,): what the outputs are multiplied by: the velocity correction [m/s] and the spin
      correction [rad/s] in the same frame.
    """

    hidden_weight: Float[Array, "16 6"]
    hidden_bias: Float[Array, "16"]
    out_weight: Float[Array, "6 16"]
    out_bias: Float[Array, "6"]
    linear_weight: Float[Array, "6 6"]
    hidden_inputs: Float[Array, "6"]
    in_scale: Float[Array, "6"]
    out_scale: Float[Array, "6"]

    def __init__(
        self,
        hidden_weight=None,
        hidden_bias=None,
        out_weight=None,
        out_bias=None,
        linear_weight=None,
        hidden_inputs=None,
        in_scale=None,
        out_scale=None,
    ):
        w1, b1 = _initial_hidden()
        self.hidden_weight = as_leaf(w1 if hidden_weight is None else hidden_weight)
        self.hidden_bias = as_leaf(b1 if hidden_bias is None else hidden_bias)
        self.out_weight = as_leaf(np.zeros((6, HIDDEN)) if out_weight is None else out_weight)
        self.out_bias = as_leaf(np.zeros(6) if out_bias is None else out_bias)
        self.linear_weight = as_leaf(np.zeros((6, 6)) if linear_weight is None else linear_weight)
        self.hidden_inputs = as_leaf(np.ones(6) if hidden_inputs is None else hidden_inputs)
        self.in_scale = as_leaf(np.asarray(IN_SCALE) if in_scale is None else in_scale)
        self.out_scale = as_leaf(np.asarray(OUT_SCALE) if out_scale is None else out_scale)

    def __check_init__(self):
        for name in _ARRAYS:
            shape = tuple(getattr(self, name).shape)
            if shape != _SHAPES[name]:
                raise ValueError(f"ReboundResidual.{name} must have shape {_SHAPES[name]}, got {shape}")

    def correction(
        self, vel: Float[Array, "3"], spin: Float[Array, "3"]
    ) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
        """The correction of the outgoing velocity [m/s] and spin [rad/s], in the table frame, for a ball
        arriving with `vel` and `spin`."""
        frame = travel_frame(vel)
        dtype = vel.dtype
        u = jnp.concatenate([frame @ vel, frame @ spin]) / self.in_scale.astype(dtype)
        read = self.hidden_inputs.astype(dtype) * u
        hidden = jnp.tanh(self.hidden_weight.astype(dtype) @ read + self.hidden_bias.astype(dtype))
        out = self.out_weight.astype(dtype) @ hidden + self.linear_weight.astype(dtype) @ u
        out = (out + self.out_bias.astype(dtype)) * self.out_scale.astype(dtype)
        return frame.T @ out[:3], frame.T @ out[3:]


def travel_frame(vel: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Rows: the horizontal direction of travel `h`, `z x h` (the topspin axis), and `z`. `h` is the horizontal
    velocity over `sqrt(|v_h|^2 + TRAVEL_FLOOR^2)`: a unit vector for any ball in play, fading to zero (no
    division by nearly zero) for one falling straight down."""
    norm = jnp.sqrt(vel[0] ** 2 + vel[1] ** 2 + TRAVEL_FLOOR**2)
    hx, hy = vel[0] / norm, vel[1] / norm
    zero, one = jnp.zeros_like(hx), jnp.ones_like(hx)
    return jnp.stack([jnp.stack([hx, hy, zero]), jnp.stack([-hy, hx, zero]), jnp.stack([zero, zero, one])])


def residual_to_dict(residual: ReboundResidual) -> dict:
    """The model file's `"residual"` object: each array as (nested) lists of floats."""
    return {name: np.asarray(getattr(residual, name), np.float64).tolist() for name in _ARRAYS}


def residual_from_dict(values: object, source: str = "") -> ReboundResidual:
    """A `ReboundResidual` from the model file's `"residual"` object; the defaults for arrays it does not hold.

    **Raises:** `ValueError` naming the source and the array: an unknown key, a wrong shape, a number that is
    not finite, a scale that is not positive."""
    where = f"{source}: " if source else ""
    if not isinstance(values, dict):
        raise ValueError(f'{where}"residual" must be a JSON object of arrays {list(_ARRAYS)}, got {values!r}')
    unknown = sorted(set(values) - set(_ARRAYS))
    if unknown:
        raise ValueError(f'{where}unknown "residual" key(s) {unknown}; known: {list(_ARRAYS)}')
    arrays = {}
    for name, value in values.items():
        try:
            arr = np.asarray(value, np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is None or arr.shape != _SHAPES[name] or not np.all(np.isfinite(arr)):
            raise ValueError(
                f'{where}"residual"."{name}" must be an array of shape {_SHAPES[name]} of finite numbers'
            )
        if name.endswith("scale") and not np.all(arr > 0):
            raise ValueError(f'{where}"residual"."{name}" must be positive')
        arrays[name] = arr
    return ReboundResidual(**arrays)


def check_residual(residual: ReboundResidual) -> str | None:
    """Why a concrete `ReboundResidual` is unusable (a number not finite, a scale not positive), or None."""
    for name in _ARRAYS:
        arr = np.asarray(getattr(residual, name))
        if not np.all(np.isfinite(arr)):
            return f"residual.{name} must be finite"
        if name.endswith("scale") and not np.all(arr > 0):
            return f"residual.{name} must be positive"
    return None
