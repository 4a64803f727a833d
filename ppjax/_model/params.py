"""Physical coefficients of the ball, the table and the rebound, and their JSON form."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._atomic import write_text_atomic
from .fields import ANY, NONNEGATIVE, NONPOSITIVE, POSITIVE, Range, number_field, range_error
from .residual import ReboundResidual, residual_from_dict, residual_to_dict

REBOUND_MODELS = ("linear", "friction", "speed", "learned")


class BallParams(eqx.Module):
    """Coefficients of the flight (eq. 1-2) and rebound (eq. 5-6) models, and the table geometry.

    Every field but `rebound` (static) is an array leaf, so a `BallParams` can be differentiated (calibration) and
    vmapped. Each number's range is declared once, with its field (a `Range` in its metadata, e.g. `a1` in
    [0, 1], `a4` <= 0: the friction model's signs, docs/model.md): `validate_model`, the model file and the
    calibration's bounds all read that declaration. Frame: z up, the table surface at `table_height`; spin in
    rad/s. The defaults describe a standard ball
    on a standard table centred at the origin with its long side along x.

    **Arguments:**

    - `k_d`: drag, `rho S C_D / (2 m)` [1/m]. Default 0.13: C_D ~0.45, rho 1.2 kg/m^3, r 20 mm, m 2.7 g gives
      0.126; robot codes fit 0.129 (MPI) to 0.1414 (Koc) (docs/model.md, sources).
    - `k_m`: Magnus, `C_M rho S r / (2 m)` [-] for spin in rad/s. Default 1e-3 (Koc et al.).
    - `g`: gravity [m/s^2], 9.81.
    - `a1`, `a2`: tangential velocity retention at the bounce [-]; `a3` [m] couples w_y into v_x, `a4` [m] couples
      w_x into v_y. `b1`, `b2`: spin retention [-]; `b3` [1/m] couples v_y into w_x, `b4` [1/m] couples v_x into w_y.
      `e_z`: normal restitution [-]; `e_w`: retention of the spin about z [-]. Defaults: the rolling case of the
      friction model of Nakashima et al. 2010 (alpha = 2/5): a1 = a2 = 0.6, a3 = -a4 = alpha r = 0.008 m,
      b1 = b2 = 0.4, b4 = -b3 = 3 alpha / (2 r) = 30 1/m, e_w = 1; e_z = 0.9 (measured 0.88-0.93).
    - `rebound`: which rebound model the step applies at the located impact (static: a choice of code, not a
      coefficient), one of `REBOUND_MODELS` (see `ppjax.rebound`): `"speed"` (default), eq. 5-6 with the
      coefficients above, the normal restitution and the tangential retention depending on the impact (`e_zv`,
      `a_angle`) and a sidespin kick (`a_side`), all three 0 by default, so that the default is eq. 5-6
      exactly (it predicts best held out on the recorded sets once fitted: docs/evaluation.md); `"linear"`,
      eq. 5-6 alone; `"friction"`, contact-point friction with sliding and rolling (Nakashima et al. 2010,
      hollow ball I = 2/3 m r^2), from `e_z`, `mu`, `e_w` and `ball_radius` alone; `"learned"`, the speed
      model plus the correction of `residual` (a small network fitted to a set's bounces by `calibration fit`).
    - `mu`: friction coefficient between ball and table [-] (`rebound="friction"`). Default 0.25, the order
      measured for a table tennis ball on a table (Nakashima et al. 2010).
    - `e_zv`: slope of the normal restitution in the normal impact speed [s/m] (`rebound="speed"`):
      `e_z + e_zv (|v_z| - 3 m/s)`. Default 0 (eq. 5).
    - `a_angle`: slope of the tangential retention `a1`, `a2` in the sine of the incidence `|v_z| / |v|` [-]
      (`rebound="speed"`): `a_i + a_angle (|v_z| / |v| - 0.5)`. Default 0 (eq. 5).
    - `a_side`: sidespin kick [m] (`rebound="speed"`): the velocity along the table gains `a_side w_z` across
      the direction of travel, `a_side w_z (z x v_h) / |v_h|`. Default 0 (eq. 5).
    - `ball_radius`: [m], 0.02. The rebound happens when the ball centre reaches the contact height
      `table_height + ball_radius + contact_offset`.
    - `table_height`: z of the table surface [m], 0.
    - `contact_offset`: where the rebound takes place relative to the rigid contact `table_height +
      ball_radius` [m], default 0. A real bounce is no rigid reflection: the ball deforms over a contact of
      about a millisecond, so the free flights before and after it meet a few millimetres lower, which
      `calibration fit` measures (the public recordings' values: docs/calibration.md, *The shipped models*).
    - `table_x`, `table_y`: the table's extent [min, max] along x and y [m]: 2.74 m x 1.525 m centred at the
      origin. The ball bounces only inside; outside it falls through.
    - `net_height`: height of the net above the table surface [m], 0.1525. The net stands across the middle of the
      table's longer side.
    - `residual`: the learned correction of `rebound="learned"` (`ReboundResidual`: its weights are leaves); None
      for the physical models. `BallParams(rebound="learned")` without one gets an unfitted residual, which
      corrects nothing.
    """

    k_d: Float[Array, ""] = number_field(0.13, NONNEGATIVE)
    k_m: Float[Array, ""] = number_field(1e-3, NONNEGATIVE)
    g: Float[Array, ""] = number_field(9.81, NONNEGATIVE)
    a1: Float[Array, ""] = number_field(0.6, Range(0.0, 1.0))
    a2: Float[Array, ""] = number_field(0.6, Range(0.0, 1.0))
    a3: Float[Array, ""] = number_field(0.008, NONNEGATIVE)
    a4: Float[Array, ""] = number_field(-0.008, NONPOSITIVE)
    b1: Float[Array, ""] = number_field(0.4, Range(-1.0, 1.0))
    b2: Float[Array, ""] = number_field(0.4, Range(-1.0, 1.0))
    b3: Float[Array, ""] = number_field(-30.0, NONPOSITIVE)
    b4: Float[Array, ""] = number_field(30.0, NONNEGATIVE)
    e_z: Float[Array, ""] = number_field(0.9, Range(0.0, 1.0))
    e_w: Float[Array, ""] = number_field(1.0, Range(0.0, 1.2))
    mu: Float[Array, ""] = number_field(0.25, NONNEGATIVE)
    e_zv: Float[Array, ""] = number_field(0.0, Range(-0.2, 0.2))
    a_angle: Float[Array, ""] = number_field(0.0, Range(-1.0, 1.0))
    a_side: Float[Array, ""] = number_field(0.0, Range(-0.01, 0.01))
    ball_radius: Float[Array, ""] = number_field(0.02, POSITIVE)
    table_height: Float[Array, ""] = number_field(0.0, ANY)
    contact_offset: Float[Array, ""] = number_field(0.0, Range(-0.03, 0.03))
    table_x: Float[Array, "2"] = number_field((-1.37, 1.37), ANY)
    table_y: Float[Array, "2"] = number_field((-0.7625, 0.7625), ANY)
    net_height: Float[Array, ""] = number_field(0.1525, NONNEGATIVE)
    rebound: str = eqx.field(static=True, default="speed")
    residual: ReboundResidual | None = None

    def __post_init__(self):
        if self.rebound == "learned" and self.residual is None:
            self.residual = ReboundResidual()

    def __check_init__(self):
        if self.rebound not in REBOUND_MODELS:
            raise ValueError(f"rebound must be one of {REBOUND_MODELS}, got {self.rebound!r}")
        if self.residual is not None and self.rebound != "learned":
            raise ValueError(f"a residual is read only by rebound='learned', not {self.rebound!r}")

    def astype(self, dtype) -> BallParams:
        """Return a copy with every leaf cast to `dtype` (the library follows the dtype of its inputs)."""
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)


PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in BallParams.__dataclass_fields__.values())
# The model file's key of the learned residual's arrays (an object, not a number): absent for the physical models.
RESIDUAL_KEY = "residual"
_VECTOR_NAMES = ("table_x", "table_y")


def _check_value(name: str, value, source: str):
    where = f"{source}: " if source else ""
    if name == "rebound":
        if value not in REBOUND_MODELS:
            raise ValueError(
                f"{where}parameter 'rebound' must be one of {list(REBOUND_MODELS)}, got {value!r}"
            )
        return value
    if name in _VECTOR_NAMES:
        ok = isinstance(value, (list, tuple)) and len(value) == 2
        ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        if not ok:
            raise ValueError(
                f"{where}parameter {name!r} must be a list of two numbers [min, max], got {value!r}"
            )
        if not all(math.isfinite(v) for v in value) or value[0] >= value[1]:
            raise ValueError(f"{where}parameter {name!r} must be finite with min < max, got {value!r}")
        return [float(v) for v in value]
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ValueError(f"{where}parameter {name!r} must be a finite number, got {value!r}")
    problem = range_error(BallParams, name, value)
    if problem is not None:
        raise ValueError(f"{where}parameter {name!r} {problem}")
    return float(value)


def params_from_dict(values: dict, source: str = "") -> BallParams:
    """Build `BallParams` from a flat mapping of field names to numbers (`rebound`: a model's name); missing
    names take their defaults.

    **Raises:** `ValueError` naming an unknown key, a non-numeric value or an unknown rebound model.
    """
    unknown = sorted(set(values) - set(PARAM_NAMES))
    if unknown:
        where = f"{source}: " if source else ""
        raise ValueError(f"{where}unknown parameter(s) {unknown}; known: {list(PARAM_NAMES)}")
    checked = {k: _check_value(k, v, source) for k, v in values.items() if k != RESIDUAL_KEY}
    if RESIDUAL_KEY in values:
        if checked.get("rebound") != "learned":
            where = f"{source}: " if source else ""
            raise ValueError(f'{where}a "residual" is read only by "rebound": "learned"')
        checked[RESIDUAL_KEY] = residual_from_dict(values[RESIDUAL_KEY], source)
    return BallParams(**checked)


def params_to_dict(params: BallParams) -> dict:
    """The flat JSON-ready mapping of every field (floats, [min, max] for the table extent, the rebound model's
    name, and the learned residual's arrays where there is one)."""
    out = {}
    for name in PARAM_NAMES:
        value = getattr(params, name)
        if name == "rebound":  # a static string
            out[name] = value
            continue
        if name == RESIDUAL_KEY:
            if value is not None:
                out[name] = residual_to_dict(value)
            continue
        value = jax.device_get(value)
        out[name] = [float(v) for v in value] if name in _VECTOR_NAMES else float(value)
    return out


def read_model_file(path: str | os.PathLike) -> dict:
    """The JSON object of a model file (`load_params`, `load_config`); a clear error naming the file."""
    path = Path(path)
    try:
        values = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON (line {err.lineno}): {err.msg}") from None
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not UTF-8 text (byte {err.start}): a binary file?") from None
    except RecursionError:
        raise ValueError(f"{path}: JSON nested too deeply") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path}: expected a JSON object of parameter names to numbers")
    return values


# The key of the model file's filter section (`FilterConfig` fields); `load_params` skips it.
FILTER_KEY = "filter"


def load_params(path: str | os.PathLike) -> BallParams:
    """Read `BallParams` from a model file: a JSON object of parameter names; any subset of the names.

    **Arguments:**

    - `path`: a JSON file such as `{"k_d": 0.129, "e_z": 0.91}`. A `"filter"` object in it holds the filter
      settings (`load_config`); it is ignored here.

    **Returns:** the parameters, defaults for the names the file does not hold.
    """
    values = read_model_file(path)
    values = {k: v for k, v in values.items() if k != FILTER_KEY}
    return params_from_dict(values, source=str(path))


def save_params(params: BallParams, path: str | os.PathLike, config=None) -> None:
    """Write every field of `params` to `path` as a JSON object, atomically; with `config` (a
    `FilterConfig`), its fields too, as the `"filter"` object (read back by `load_config`)."""
    values = params_to_dict(params)
    if config is not None:
        from .config import config_to_dict

        values[FILTER_KEY] = config_to_dict(config)
    write_text_atomic(Path(path), json.dumps(values, indent=2) + "\n")
