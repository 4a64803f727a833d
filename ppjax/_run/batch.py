"""The whole algorithm over a batch: `track` (and Part A alone, `ekf`), a `vmap` of a `lax.scan` of the
capture step over trajectories, in blocks."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.typing import ArrayLike

from .._model.config import FilterConfig
from .._model.model import Model, resolve_model
from .._model.params import BallParams
from . import aot as _aot
from .boundary import (
    Batch,
    prepare,
    validate_model,
)
from .carry import Step, TrackResult, _final, _init_carry, _status
from .rows import pad_rows
from .step import _capture_step

# Trajectories filtered together in one vmapped scan: a larger batch runs block after block, so that the scan's
# carry and per-step temporaries stay in cache. Part A alone (`ekf`) has a smaller step, so smaller blocks
# (the sizes measured: benchmarks/results/design_choices.md).
BLOCK_ROWS = {"track": 1024, "ekf": 128}

# The name of the vmapped batch axis: a block's steps branch on all of its balls at once (`step_with_bounce`'s
# `branch`).
_ROWS = "rows"

# The per-capture outputs `ekf` returns: the scan does not store the others.
_EKF_FIELDS = ("state", "state_cov", "spin", "filtered", "accepted", "loglik")


def _run_batch_impl(config, params, plane, spin0, t, pos, mask, with_hit, block: int | None = None):
    """Every trajectory's `(Step per capture, status, counts)`, in blocks of at most `block` trajectories
    (default `BLOCK_ROWS`). Without the hitting point, only the `_EKF_FIELDS` of `Step` (the rest `None`)."""
    block = BLOCK_ROWS["track" if with_hit else "ekf"] if block is None else block
    unused = {} if with_hit else {f: None for f in Step._fields if f not in _EKF_FIELDS}

    def one(plane, w0, t, pos, mask):
        carry = _init_carry(config, 0.0, w0, pos.dtype)

        def step(c, cap):
            c, out = _capture_step(config, params, plane, w0, with_hit, c, cap, branch=_ROWS)
            return c, out._replace(**unused)

        carry, out = lax.scan(step, carry, (t, pos, mask))
        return out, _status(carry), _final(carry).counts

    rows = (plane, spin0, t, pos, mask)
    n = t.shape[0]
    if n <= block:
        return jax.vmap(one, axis_name=_ROWS)(*rows)
    # Equal blocks of at most `block` rows, padded by fewer rows than there are blocks (none when they divide the
    # batch: then no copy of the result is made to cut them off). Padding rows repeat the last row.
    n_blocks = -(-n // block)
    block = -(-n // n_blocks)
    pad = lambda a: pad_rows(a, n_blocks * block, xp=jnp)
    blocks = jax.tree.map(lambda a: pad(a).reshape(n_blocks, block, *a.shape[1:]), rows)
    out = lax.map(lambda r: jax.vmap(one, axis_name=_ROWS)(*r), blocks)
    return jax.tree.map(lambda a: a.reshape(n_blocks * block, *a.shape[2:])[:n], out)


_run_batch = eqx.filter_jit(_run_batch_impl)
_STORED_BATCH: dict = {}  # `_stored_batch`'s programs of this process


def _stored_batch(config, params, plane, spin0, t, pos, mask):
    """`_run_batch(..., with_hit=True)` on concrete arrays, compiled ahead of time; where the persistent
    compilation cache is on, the compiled program is kept whole on disk (`aot`), so a new process with the
    same shapes loads it without tracing. The same function, so the same numbers as `_run_batch`, which it
    is where the cache is off (one compile shared with `track`)."""
    if _aot.cache_folder() is None:
        return _run_batch(config, params, plane, spin0, t, pos, mask, True)
    arrays, static = eqx.partition((config, params), eqx.is_array)
    model_leaves, model_tree = jax.tree.flatten(arrays)
    # Plain arrays in, no module: the stored program's argument tree must unpickle in another process.
    args = (model_leaves, plane, spin0, t, pos, mask)
    leaves = jax.tree.leaves(args)
    avals = tuple((np.shape(a), np.dtype(a.dtype).name, bool(getattr(a, "weak_type", False))) for a in leaves)
    key = (repr(static), str(model_tree), avals)
    fn = _STORED_BATCH.get(key)
    if fn is None:
        stored = _aot.load("track", key)
        if stored is not None:
            fn = stored[0]["run"]
        else:

            def run_batch(model_leaves, plane, spin0, t, pos, mask):
                config, params = eqx.combine(jax.tree.unflatten(model_tree, model_leaves), static)
                return _run_batch_impl(config, params, plane, spin0, t, pos, mask, True)

            fn = _aot.compile_and_save("track", key, {"run": jax.jit(run_batch).lower(*args)}, None)["run"]
        _STORED_BATCH[key] = fn
    return fn(*args)


def _on_input_clock(out: Step, t0, xp=jnp) -> Step:
    """Hit times moved from each trajectory's own clock back to the input's (`t0` (N,), `Batch.t0`), in the
    wider of the two dtypes: float32 spacing at a Unix time of 1.7e9 s is 128 s. `xp=np` for results on the
    host (`sharded_track`)."""

    def move(h, valid):
        h = xp.asarray(h, xp.result_type(h.dtype, t0.dtype))
        shift = xp.where(valid, xp.asarray(t0, h.dtype)[:, None], 0.0)
        return xp.concatenate([h[..., :3], h[..., 3:] + shift[..., None]], axis=-1)

    return out._replace(hit_raw=move(out.hit_raw, out.hit_raw_valid), hit=move(out.hit, out.hit_valid))


def _result(out: Step, status, counts) -> TrackResult:
    return TrackResult(
        steps=out,
        status=status,
        n_used=counts[:, 0],
        n_rejected=counts[:, 1],
        n_missing=counts[:, 2],
        n_out_of_order=counts[:, 3],
        n_restarts=counts[:, 4],
    )


def _core_args(params: BallParams, config: FilterConfig, batch: Batch) -> tuple:
    """`_run_batch`'s leading arguments from a prepared batch, the model cast to the batch's dtype."""
    model = (config.astype(batch.pos.dtype), params.astype(batch.pos.dtype))
    return (*model, batch.plane, batch.spin, batch.t, batch.pos, batch.mask)


def track_prepared(
    model: Model | BallParams, batch: Batch, *, config: FilterConfig | None = None
) -> TrackResult:
    """`track`'s computation on a prepared batch: the pure core, a JAX function of arrays and modules.

    It works the same under `jax.jit`, `jax.grad`, `jax.jacfwd`/`jacrev` and `jax.vmap`, with respect to the
    model's leaves (`params`, `config`'s noise levels) and `batch.pos` (the captures); what to differentiate
    when fitting to the hitting point. `batch` comes from `prepare` (concrete data, validated once, outside the
    transformation). Hitting times come back in the input's clock (`batch.t0` added back), as from `track`.
    """
    params, config = resolve_model(model, config)
    out, status, counts = _run_batch(*_core_args(params, config, batch), True)
    return _result(_on_input_clock(out, batch.t0), status, counts)


def track(
    model: Model | BallParams,
    t: ArrayLike,  # (N, T) capture times [s]
    pos: ArrayLike,  # (N, T, 3) captured positions [m]
    mask: ArrayLike | None = None,  # (N, T) bool
    plane: ArrayLike | None = None,  # (4,) or (N, 4)
    *,
    config: FilterConfig | None = None,
    spin: ArrayLike | None = None,  # (3,) or (N, 3) [rad/s]
) -> TrackResult:
    """Run the whole algorithm over a batch of trajectories: EKF, spin, hitting point and its fusion.

    **Arguments:**

    - `model`: a `Model` (`load_model`), or its `BallParams` alone (then `config` gives the filter settings,
      default `FilterConfig()`).
    - `t`: (N, T) capture times [s], ascending within a trajectory (any clock; each trajectory is processed on its
      own clock from its first capture, and hitting times come back in the input's clock).
    - `pos`: (N, T, 3) captured positions [m]; NaN/inf entries count as missing captures. Its dtype sets the
      computation's dtype.
    - `mask`: (N, T) bool, True where a capture exists (padding False). Default: all True.
    - `plane`: (4,) or (N, 4) hitting plane `nx, ny, nz, d` (n.p = d, crossed along +n).
    - `config`: a `FilterConfig`, with `BallParams` only (a `Model` holds its own).
    - `spin`: (3,) or (N, 3) a measured spin [rad/s]: each shot's prior mean (`"rls"`, `"state"`) or the value
      used (`"fixed"`); a zero row means none known: the model's `spin_prior_mean` (see `measured_spin`).

    **Returns:** a `TrackResult` of JAX arrays: every input row gets an output row, with its `status` (see
    `STATUS_NAMES`); hitting times in float64 when x64 is on (with it off JAX has no float64: for a clock far
    from 0, such as Unix time, subtract an origin first). One compile per batch shape, dtype and config.

    `track` is `prepare` (the checks, each trajectory on its own clock) then `track_prepared` (the pure core):
    under `jax.jit`/`jax.grad` it computes the same, but traced inputs' values are not checked; to
    differentiate, prepare the data once and transform `track_prepared`.
    """
    if plane is None:
        raise ValueError("track needs a hitting plane (nx, ny, nz, d)")
    params, config = resolve_model(model, config)
    validate_model(params, config)
    return track_prepared(params, prepare(t, pos, mask, plane, spin=spin), config=config)


def track_concrete(
    model: Model | BallParams, t, pos, mask=None, plane=None, *, config: FilterConfig | None = None, spin=None
) -> TrackResult:
    """`track` for concrete (NumPy) inputs only, as the command line runs it: the same results, from a
    program compiled ahead of time and, where the persistent compilation cache is on, loaded from disk in a
    new process (no tracing). Not for use under `jit`/`grad`/`vmap`: use `track` there."""
    if plane is None:
        raise ValueError("track needs a hitting plane (nx, ny, nz, d)")
    params, config = resolve_model(model, config)
    validate_model(params, config)
    batch = prepare(t, pos, mask, plane, spin=spin)
    out, status, counts = _stored_batch(*_core_args(params, config, batch))
    return _result(_on_input_clock(out, batch.t0, np), status, counts)
