"""The public boundary: inputs checked once, before anything is traced, and each trajectory on its own clock.

`prepare` is the one step between a user's arrays and the pure core (`track_prepared`, `ekf_prepared`): it
raises a `ValueError` naming the trajectory and sample of bad input, and returns a `Batch` of JAX arrays with
every trajectory's times relative to its first present capture (so float32 keeps 0.1 us of resolution there)
and the clock origins `t0` to move the results back. `track` and `ekf` are `prepare` then the core.

Checks of values need values: an input that is a tracer (`prepare` called under `jax.jit` or `jax.grad`) gets
its shape and dtype checked, not its values; validate concrete data first (call `prepare` outside the
transformation and pass the `Batch` in). The arithmetic is the same either way: the same formulas, in NumPy
float64 for concrete times (so that Unix-time clocks lose nothing when x64 is off) and in JAX otherwise.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike
from jaxtyping import Array, Bool, Float

from .._model.config import FilterConfig
from .._model.fields import field_range, range_error
from .._model.params import BallParams
from .._model.residual import check_residual

# Part A alone needs a plane that is never crossed.
NO_PLANE = (1.0, 0.0, 0.0, 1e9)


class Batch(NamedTuple):
    """Validated inputs of the core, every trajectory on its own clock (`prepare`'s result).

    JAX arrays in the computation's dtype (that of `pos`), except `t0`: float64 NumPy for concrete times (so that
    it holds a Unix time whatever JAX's precision), the times' dtype for traced ones.
    """

    t: Float[Array, "N T"]  # capture times [s] since the trajectory's first present capture (0 where absent)
    pos: Float[Array, "N T 3"]  # captured positions [m]; non-finite entries are missing captures
    mask: Bool[Array, "N T"]  # a capture exists
    plane: Float[Array, "N 4"]  # hitting plane per trajectory, unit normal
    spin: Float[Array, "N 3"]  # spin prior (or fixed spin) [rad/s]
    t0: Float[Array, " N"]  # each clock's origin in the input's clock [s]


def _concrete(x) -> bool:
    """Whether `x` has values to check (not a tracer under `jit`/`grad`/`vmap`)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(x))


def prepare(
    t: ArrayLike,  # (N, T) capture times [s]
    pos: ArrayLike,  # (N, T, 3) captured positions [m]
    mask: ArrayLike | None = None,  # (N, T) bool
    plane: ArrayLike | None = None,  # (4,) or (N, 4)
    *,
    spin: ArrayLike | None = None,  # (3,) or (N, 3) [rad/s]
) -> Batch:
    """Check a batch and move each trajectory to its own clock: the inputs of `track_prepared`/`ekf_prepared`.

    **Arguments:** as for `track` (`plane` may be None: a plane never crossed, for `ekf`).

    **Returns:** a `Batch`. The computation's dtype is that of `pos` (float64 for integer positions).

    **Raises:** `ValueError` naming the array, trajectory and sample: a wrong shape or dtype, a non-finite
    timestamp where a capture is present, a plane with a zero or non-finite normal, a non-finite spin. Values of
    traced inputs are not checked (see the module notes).
    """
    t, pos, mask = _check_shapes(t, pos, mask)
    n = t.shape[0]
    if _concrete((t, mask)):
        _check_times(t, mask)
    dtype = _dtype_of(pos)
    plane = NO_PLANE if plane is None else plane
    if _concrete(plane):
        plane = validate_plane(plane, n)
    else:
        plane = _check_rows(plane, n, 4, "plane")
        plane = plane / jnp.linalg.norm(plane[..., :3], axis=-1, keepdims=True)
    spin = np.zeros(3) if spin is None else spin
    spin = _check_spin(spin, n) if _concrete(spin) else _check_rows(spin, n, 3, "spin")
    if _concrete((t, mask)):  # in float64 whatever JAX's precision: the input's clock may be Unix time
        t_rel, t0 = _own_clock(np, np.asarray(t, np.float64), mask)
    else:
        t_rel, t0 = _own_clock(jnp, t, mask)
    return Batch(
        t=jnp.asarray(t_rel, dtype),
        pos=jnp.asarray(pos, dtype),
        mask=jnp.asarray(mask),
        plane=jnp.broadcast_to(jnp.asarray(plane, dtype), (n, 4)),
        spin=jnp.broadcast_to(jnp.asarray(spin, dtype), (n, 3)),
        t0=t0,
    )


def _own_clock(xp, t, mask):
    """Times relative to each row's first present capture (0 where not finite), and those origins."""
    n = t.shape[0]
    t0 = xp.where(mask.any(axis=1), t[xp.arange(n), xp.argmax(mask, axis=1)], 0.0)
    return xp.where(xp.isfinite(t), t - t0[:, None], 0.0), t0


def _check_shapes(t, pos, mask):
    """Shapes and dtypes (known under a trace too); concrete inputs as NumPy, `mask` defaulting to all True."""
    t, pos = (_as_array(x, name) if _concrete(x) else x for x, name in ((t, "t"), (pos, "pos")))
    if jnp.ndim(t) != 2:
        raise ValueError(f"t must have shape (N, T), got {jnp.shape(t)}")
    n, length = jnp.shape(t)
    if length == 0 and n > 0:
        raise ValueError("t has no sample columns (T = 0): give every trajectory at least one (mask False)")
    if jnp.shape(pos) != (n, length, 3):
        raise ValueError(f"pos must have shape ({n}, {length}, 3) to match t, got {jnp.shape(pos)}")
    for name, arr in (("t", t), ("pos", pos)):
        dtype = np.dtype(arr.dtype)
        if not np.issubdtype(dtype, np.floating) and not np.issubdtype(dtype, np.integer):
            raise ValueError(f"{name} must be numeric, got dtype {dtype}")
        if np.issubdtype(dtype, np.floating) and np.finfo(dtype).bits < 32:
            raise ValueError(f"{name} has dtype {dtype}, too coarse for the filter (use float32/64)")
    if mask is None:
        mask = np.ones((n, length), bool)
    elif _concrete(mask):
        mask = _as_array(mask, "mask")
    if jnp.shape(mask) != (n, length):
        raise ValueError(f"mask must have shape ({n}, {length}), got {jnp.shape(mask)}")
    if np.dtype(mask.dtype) != bool:
        raise ValueError(f"mask must be boolean, got dtype {mask.dtype}")
    return t, pos, mask


def _check_times(t: np.ndarray, mask: np.ndarray) -> None:
    bad = mask & ~np.isfinite(t)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(
            f"trajectory {i}, sample {j}: timestamp {float(t[i, j])} is not finite ({bad.sum()} such)"
        )


def _check_rows(x, n: int, width: int, name: str):
    """A traced `(width,)` or `(n, width)` argument: its shape only."""
    if jnp.shape(x) not in ((width,), (n, width)):
        raise ValueError(f"{name} must have shape ({width},) or ({n}, {width}), got {jnp.shape(x)}")
    return x


def _dtype_of(pos) -> np.dtype:
    """The computation's dtype: that of `pos`, or the default float for integer positions."""
    dtype = jnp.result_type(pos)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.float64
    return jax.dtypes.canonicalize_dtype(dtype)


def _check_spin(spin, n: int | None) -> np.ndarray:
    """A finite spin (3,) (or (n, 3)) as float64; a `ValueError` naming the shape or the bad row otherwise."""
    want = "(3,)" if n is None else f"(3,) or ({n}, 3)"
    try:
        arr = np.asarray(spin, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"spin must be finite numbers with shape {want}, got {spin!r}") from None
    if arr.shape != (3,) and (n is None or arr.shape != (n, 3)):
        raise ValueError(f"spin must have shape {want}, got {arr.shape}")
    bad = ~np.all(np.isfinite(arr.reshape(-1, 3)), axis=1)
    if bad.any():
        where = f"spin of trajectory {int(np.argmax(bad))}" if arr.ndim == 2 else "spin"
        raise ValueError(f"{where} is not finite: {arr.reshape(-1, 3)[np.argmax(bad)].tolist()}")
    return arr


def validate_plane(plane, n: int | None = None) -> np.ndarray:
    """A plane `nx, ny, nz, d` (or (N, 4) of them) as float64 with a unit normal; a clear error otherwise."""
    try:
        arr = np.asarray(plane, dtype=np.float64)
    except (TypeError, ValueError):
        what = "4 numbers nx, ny, nz, d (or a row of them per trajectory)"
        raise ValueError(f"plane must be {what}, got {plane!r}") from None
    if arr.shape != (4,) and not (arr.ndim == 2 and arr.shape[1] == 4 and (n is None or arr.shape[0] == n)):
        want = "(4,)" if n is None else f"(4,) or ({n}, 4)"
        raise ValueError(f"plane must have shape {want} (nx, ny, nz, d), got {arr.shape}")
    rows = arr.reshape(-1, 4)
    for i, row in enumerate(rows):
        where = f"plane of trajectory {i}" if arr.ndim == 2 else "plane"
        if not np.all(np.isfinite(row)):
            raise ValueError(f"{where} has non-finite values: {row.tolist()}")
        if np.linalg.norm(row[:3]) == 0:
            raise ValueError(f"{where} has a zero normal: {row.tolist()}")
    return arr / np.linalg.norm(arr[..., :3], axis=-1, keepdims=True)


def validate_batch(t, pos, mask=None):
    """Check shapes, dtypes and timestamps of a batch; returns `(t, pos, mask)` as NumPy arrays.

    **Raises:** `ValueError` naming the trajectory and sample of a non-finite timestamp where a capture is
    present, or the array with a wrong shape. Non-finite positions are allowed: they count as missing captures.
    """
    t, pos, mask = _check_shapes(t, pos, mask)
    _check_times(t, mask)
    return t, pos, mask


def _as_array(x, name: str) -> np.ndarray:
    try:
        return np.asarray(x)
    except (TypeError, ValueError) as err:  # ragged nested lists, say
        raise ValueError(f"{name} is not a rectangular numeric array: {err}") from None


# The shapes of the model's array fields; every other field is a scalar. The spin prior's mean (3,) or (K, 3)
# and its weights (K,) are checked together (`_check_spin_prior`).
_FIELD_SHAPES = {"table_x": (2,), "table_y": (2,), "hit_cov_shape": (3,)}
_SPIN_PRIOR = ("spin_prior_mean", "spin_prior_weight")


def validate_model(params: BallParams, config: FilterConfig) -> None:
    """Check the concrete leaves of `params` and `config` (traced ones, under `jax.grad`, are skipped): each
    field's shape, and its values against the range declared with the field (`ppjax._model.fields`).

    **Raises:** `ValueError` naming the field: a wrong shape, a value outside its range (a NaN, a negative
    noise level, a `fusion_forget` outside (0, 1], ...; `gate` and `reset_gap` may be `inf`).
    """
    for owner, module in (("params", params), ("config", config)):
        for name, value in vars(module).items():
            if field_range(type(module), name) is None or not _concrete(value) or name in _SPIN_PRIOR:
                continue  # a static option (checked by the module itself), or traced
            arr = np.asarray(value)
            want = _FIELD_SHAPES.get(name, ())
            if arr.shape != want:
                raise ValueError(f"{owner}.{name} must have shape {want}, got {arr.shape}")
            if not np.issubdtype(arr.dtype, np.number):
                raise ValueError(f"{owner}.{name} must be numbers, got {value}")
            problem = range_error(type(module), name, arr)  # NumPy only: nothing traced under a `jit`
            if problem is not None:
                raise ValueError(f"{owner}.{name} {problem}")
    if params.residual is not None and _concrete(params.residual.out_weight):
        problem = check_residual(params.residual)  # its shapes are checked when it is built
        if problem is not None:
            raise ValueError(f"params.{problem}")
    _check_spin_prior(config)


def _check_spin_prior(config) -> None:
    """The spin prior's mean, (3,) or (K, 3) for K modes, and its K positive weights."""
    mean, weight = config.spin_prior_mean, config.spin_prior_weight
    if _concrete(mean):
        arr = np.asarray(mean)
        if (
            arr.shape[-1:] != (3,)
            or arr.ndim not in (1, 2)
            or arr.size == 0
            or range_error(FilterConfig, "spin_prior_mean", arr)
        ):
            raise ValueError(
                f"config.spin_prior_mean must be 3 finite numbers [rad/s], or (K, 3) for K spin modes, got {mean}"
            )
        modes = 1 if arr.ndim == 1 else arr.shape[0]
        if _concrete(weight):
            w = np.asarray(weight)
            if w.shape != (modes,) or range_error(FilterConfig, "spin_prior_weight", w):
                raise ValueError(
                    f"config.spin_prior_weight must be {modes} positive finite number(s), one per spin mode, "
                    f"got {weight}"
                )
