"""`track` and `ekf` with the batch axis sharded over a `jax.sharding.Mesh`: one device, several, or several
hosts.

Trajectories are independent, so the batch axis splits across devices with no communication: the batch is
padded to a multiple of the device count (padding rows have no captures and are dropped again), every array
with a leading batch axis is placed with `NamedSharding(mesh, P("batch"))`, the parameters and the config are
replicated, and each device runs `track`'s own program (`_run_batch`, block by block) on its rows, by
`jax.shard_map`. Each device runs exactly the per-trajectory arithmetic of the one-device program, so the results
are the same (tests/test_performance.py checks them for equality on two host devices).

**One machine, several CPU cores:** XLA runs a CPU backend as one device; ask for more before JAX starts, e.g.
`XLA_FLAGS=--xla_force_host_platform_device_count=2 python ...`, and each device runs its shard on its own
core.

**Several GPUs on one host:** nothing to change; `batch_mesh()` takes every device `jax.devices()` lists.

**Several hosts** (`jax.distributed`): start one process per host (or per GPU) and call, in each process,
before any other JAX call,

```python
jax.distributed.initialize(coordinator_address="host0:1234", num_processes=P, process_id=i)
res = ppjax.sharded_track(params, t, pos, mask, plane)   # the same (global) arrays in every process
```

`jax.devices()` then lists the devices of all processes, the mesh spans them, each process computes only the
rows of its own devices, and `gather=True` (the default) brings the full result back to every process with
`multihost_utils.process_allgather` (pass `gather=False` to keep global `jax.Array`s, sharded over the hosts).
On a cluster manager (SLURM, Cloud TPU, Kubernetes) `jax.distributed.initialize()` finds its arguments itself.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .._model.config import FilterConfig
from .._model.params import BallParams
from .batch import _on_input_clock, _result, _run_batch
from .boundary import prepare, validate_batch, validate_model
from .carry import TrackResult
from .ekf import EKFResult, _ekf_result
from .rows import pad_rows

__all__ = ["batch_mesh", "sharded_ekf", "sharded_track"]

AXIS = "batch"


def batch_mesh(devices=None, axis: str = AXIS) -> Mesh:
    """A one-axis `Mesh` named `axis` over `devices` (default: all of `jax.devices()`, every host's)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices, dtype=object), (axis,))


def _per_row(x, n: int, width: int, name: str):
    """An optional `(width,)` or `(n, width)` argument as an `(n, width)` NumPy array (None stays None)."""
    if x is None:
        return None
    arr = np.asarray(x, np.float64)
    if arr.shape == (width,):
        arr = np.broadcast_to(arr, (n, width))
    if arr.shape != (n, width):
        raise ValueError(f"{name} must have shape ({width},) or ({n}, {width}), got {arr.shape}")
    return np.ascontiguousarray(arr)


def _place(x, sharding: NamedSharding):
    """A global `jax.Array` with `sharding` from a host array (each process fills only its own devices)."""
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def _host(x, n: int, gather: bool):
    """The first `n` rows of a (maybe multi-host) result leaf: NumPy, or a `jax.Array` if not gathered."""
    if x.is_fully_addressable:
        return np.asarray(x)[:n]
    if not gather:
        return x
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))[:n]


@functools.partial(jax.jit, static_argnames=("mesh", "with_hit"))
def _sharded_run_batch(config, params, plane, spin, t, pos, mask, *, mesh, with_hit):
    """`_run_batch` on each device's own rows (`shard_map`): every device runs its shard block by block, as
    `track` does on one device. Left to XLA's partitioner (`jit` of `_run_batch` with the rows' sharding in),
    the blocks cut across the devices' shards: the same numbers, more slowly (`tools/sharding_modes.py`
    measures both; its runs: benchmarks/results/design_choices.md)."""
    rows = P(mesh.axis_names[0])
    args = (config, params, plane, spin, t, pos, mask)
    specs = tuple(jax.tree.map(lambda _: P() if i < 2 else rows, a) for i, a in enumerate(args))
    local = lambda *a: _run_batch(*a, with_hit)
    return jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=rows, check_vma=False)(*args)


def _run(params, config, t, pos, mask, plane, spin, mesh, with_hit, gather):
    mesh = batch_mesh() if mesh is None else mesh
    axis = mesh.axis_names[0]
    n_dev = mesh.shape[axis]
    t, pos, mask = validate_batch(t, pos, mask)
    n = t.shape[0]
    if n == 0:
        raise ValueError("the batch is empty")
    n_pad = -n % n_dev
    # Padding rows have no captures (their status is "too_short"); they are dropped from the result.
    rows = n + n_pad
    t = pad_rows(t, rows, 0)
    pos = pad_rows(np.asarray(pos), rows, 0.0)
    mask = pad_rows(mask, rows, False)
    plane = _per_row(plane, n, 4, "plane")
    spin = _per_row(spin, n, 3, "spin")
    plane = None if plane is None else pad_rows(plane, rows)
    spin = None if spin is None else pad_rows(spin, rows, 0.0)
    # Validation and the relative clock run on the host, so no accelerator holds the whole batch at once.
    validate_model(params, config)
    with jax.default_device(jax.devices("cpu")[0]):
        batch = jax.tree.map(np.asarray, prepare(t, pos, mask, plane, spin=spin))
        dtype = batch.pos.dtype
        params, config = jax.tree.map(np.asarray, (params.astype(dtype), config.astype(dtype)))
    rows = NamedSharding(mesh, P(axis))
    whole = NamedSharding(mesh, P())
    params, config = jax.tree.map(lambda x: _place(x, whole), (params, config))
    t_rel, pos, mask, plane, spin = (_place(x, rows) for x in batch[:5])
    out, status, counts = _sharded_run_batch(
        config, params, plane, spin, t_rel, pos, mask, mesh=mesh, with_hit=with_hit
    )
    out, status, counts = jax.tree.map(lambda x: _host(x, n, gather), (out, status, counts))
    return out, status, counts, batch.t0[:n]


def sharded_track(
    params: BallParams,
    t,
    pos,
    mask=None,
    plane=None,
    *,
    config: FilterConfig = FilterConfig(),
    spin=None,
    mesh: Mesh | None = None,
    gather: bool = True,
) -> TrackResult:
    """`track` with the batch axis split across the devices of `mesh` (default: `batch_mesh()`, all devices).

    **Arguments:** as for `track`, plus

    - `mesh`: a `Mesh` whose first axis the batch is split along.
    - `gather`: on several hosts, bring every row back to every process (see the module notes).

    **Returns:** a `TrackResult` equal to `track`'s, as NumPy arrays (one row per input row).
    """
    if plane is None:
        raise ValueError("track needs a hitting plane (nx, ny, nz, d)")
    out, status, counts, t0 = _run(params, config, t, pos, mask, plane, spin, mesh, True, gather)
    # Gathered, the result is on the host already; otherwise it stays in global (sharded) jax.Arrays.
    return _result(_on_input_clock(out, t0, np if gather else jnp), status, counts)


def sharded_ekf(
    params: BallParams,
    t,
    pos,
    mask=None,
    *,
    config: FilterConfig = FilterConfig(),
    spin=None,
    mesh: Mesh | None = None,
    gather: bool = True,
) -> EKFResult:
    """`ekf` with the batch axis split across the devices of `mesh`; arguments as for `sharded_track`.

    **Returns:** an `EKFResult` equal to `ekf`'s, as NumPy arrays.
    """
    out, status, _, _ = _run(params, config, t, pos, mask, None, spin, mesh, False, gather)
    res = _ekf_result(out, status)
    return jax.tree.map(np.asarray, res) if gather else res
