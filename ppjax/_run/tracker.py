"""The streaming `Tracker`: one capture in, the updated prediction out, through one compiled capture
step on packed vectors."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike
from jaxtyping import Array, Bool, Float

from .._model.config import FilterConfig
from .._model.model import Model, resolve_model
from .._model.params import BallParams
from . import aot as _aot
from .boundary import (
    _check_spin,
    validate_model,
    validate_plane,
)
from .carry import STATUS_NAMES, Step, _Carry, _init_carry, _MixCarry, _status
from .step import _capture_step


class Prediction(NamedTuple):
    """What `Tracker.update` returns: the fused hitting point and the filter's view of the ball."""

    # fused x, y, z [m], t [s] (the input's clock): float64 NumPy, whatever the dtype
    hit: Float[np.ndarray, "4"]
    hit_cov: Float[np.ndarray, "4 4"]
    valid: Bool[np.ndarray, ""]
    step: Step  # everything else about this capture (hit times in the tracker's own clock)


class _Flat:
    """A pytree of arrays as one vector of `dtype` and back (shapes and dtypes from an example or `eval_shape`).

    The Tracker's jitted step takes and returns a few such vectors instead of ~80 arrays: JAX's dispatch costs
    something per argument and result, which for the whole tree would cost as much as the step itself.
    """

    def __init__(self, example, dtype):
        leaves, self.treedef = jax.tree.flatten(example)
        self.dtype = dtype
        self._fields = []  # (start, stop, shape, dtype to cast to or None)
        start = 0
        for leaf in leaves:
            stop = start + math.prod(leaf.shape)
            cast = None if np.dtype(leaf.dtype) == np.dtype(dtype) else np.dtype(leaf.dtype)
            self._fields.append((start, stop, tuple(leaf.shape), cast))
            start = stop
        self.size = start

    def pack(self, tree) -> Array:
        return jnp.concatenate([jnp.ravel(leaf).astype(self.dtype) for leaf in jax.tree.leaves(tree)])

    def pack_host(self, tree) -> np.ndarray:
        """`pack` of a concrete tree, on the host (NumPy): no JAX op to compile in a new process."""
        leaves = [np.ravel(np.asarray(leaf)).astype(self.dtype) for leaf in jax.tree.leaves(tree)]
        return np.concatenate(leaves) if leaves else np.zeros(0, self.dtype)

    def unpack(self, vec):
        """The tree from `vec` (a JAX or NumPy vector); leaves of the vector's dtype are views into it (on the
        host this runs once per `Tracker.update`: no copies)."""
        leaves = []
        for start, stop, shape, cast in self._fields:
            leaf = vec[start:stop].reshape(shape)
            leaves.append(leaf if cast is None else leaf.astype(cast))
        return jax.tree.unflatten(self.treedef, leaves)


class _TrackerStep(NamedTuple):
    step: Callable  # compiled (model, carry, capture) vectors -> (carry, Step) vectors
    model: _Flat
    carry: _Flat
    out: _Flat


_TRACKER_STEPS: dict = {}  # (dtype, tree structure and leaf shapes of params, config, plane, spin) -> _TrackerStep
# Trackers built in several threads at once (one per camera or robot) compile a step once and share it.
_TRACKER_STEPS_LOCK = threading.Lock()
_status_jit = jax.jit(_status)  # a handful of ops: run eagerly, each would be dispatched on its own


def _tracker_step(params, config, plane, spin, dtype) -> _TrackerStep:
    """The compiled step on packed vectors, shared by every Tracker with the same dtype and static settings.

    Compiled ahead of time, once per process; where the persistent compilation cache is on, the compiled
    programs are also kept on disk whole (`aot`), so a new process loads them without tracing anything."""
    model = (params, config, plane, spin)
    # The leaves' shapes too: a spin mixture's (K, 3) mean has the tree of a single (3,) one.
    shapes = tuple(np.shape(leaf) for leaf in jax.tree.leaves(model))
    key = (np.dtype(dtype).name, jax.tree.structure(model), shapes)
    with _TRACKER_STEPS_LOCK:
        if key not in _TRACKER_STEPS:
            stored = _aot.load("tracker", key)
            if stored is not None:
                # NamedTuple trees; the model's (modules) is rebuilt here
                fns, (flat_carry, flat_out) = stored
                flat_model = _Flat(model, dtype)
                _TRACKER_STEPS[key] = _TrackerStep(fns["step"], flat_model, flat_carry, flat_out)
            else:
                _TRACKER_STEPS[key] = _compile_tracker_step(model, key, dtype)
        return _TRACKER_STEPS[key]


def _compile_tracker_step(model, key, dtype) -> _TrackerStep:
    fns = _flat_tracker_fns(model, dtype)
    model_vec = jax.ShapeDtypeStruct((fns.model.size,), dtype)
    carry_vec = jax.ShapeDtypeStruct((fns.carry.size,), dtype)
    cap_vec = jax.ShapeDtypeStruct((5,), dtype)
    # A new track's carry is built on the host (`Tracker.__init__`): the step is the one program to compile.
    lowered = {"step": jax.jit(fns.step).lower(model_vec, carry_vec, cap_vec)}
    compiled = _aot.compile_and_save("tracker", key, lowered, (fns.carry, fns.out))
    return _TrackerStep(compiled["step"], fns.model, fns.carry, fns.out)


class _FlatTrackerFns(NamedTuple):
    """The Tracker's step and a new track's carry as traceable functions of packed vectors, with the packings
    of their arguments and results (`_flat_tracker_fns`)."""

    step: Callable  # (model, carry, capture) vectors -> (carry, Step) vectors; capture: t, x, y, z, present
    init: Callable  # model vector -> the carry vector of a new track
    model: _Flat
    carry: _Flat
    out: _Flat


def _flat_tracker_fns(model, dtype) -> _FlatTrackerFns:
    """The functions `_compile_tracker_step` compiles, for `model = (params, config, plane, spin)` in `dtype`,
    uncompiled: for a program that embeds the Tracker's step (the frozen predictor, `export`)."""
    params, config, plane, spin = model
    flat_model = _Flat(model, dtype)
    carry = _init_carry(config, 0.0, spin, dtype)
    flat_carry = _Flat(carry, dtype)
    cap = (jnp.zeros((), dtype), jnp.zeros(3, dtype), jnp.ones((), bool))
    # The model an argument, not a constant: its leaves may be NumPy (a Tracker's, packed on the host).
    out_shape = jax.eval_shape(
        lambda m, c: _capture_step(m[1], m[0], m[2], m[3], True, c, cap)[1], model, carry
    )
    flat_out = _Flat(out_shape, dtype)

    def step(model_vec, carry_vec, cap_vec):
        params, config, plane, w0 = flat_model.unpack(model_vec)
        capture = (cap_vec[0], cap_vec[1:4], cap_vec[4] > 0)
        carry = flat_carry.unpack(carry_vec)
        carry, out = _capture_step(config, params, plane, w0, True, carry, capture, branch=True)
        return flat_carry.pack(carry), flat_out.pack(out)

    def init(model_vec):
        _, config, _, w0 = flat_model.unpack(model_vec)
        return flat_carry.pack(_init_carry(config, 0.0, w0, dtype))

    return _FlatTrackerFns(step, init, flat_model, flat_carry, flat_out)


def _shift_clock(c: _Carry | _MixCarry, shift) -> _Carry | _MixCarry:
    """The carry with every time it holds moved back by `shift` [s] (`Tracker._reanchor`)."""
    if isinstance(c, _MixCarry):
        return c._replace(modes=_shift_clock(c.modes, shift), fusion=_shift_clock(c.fusion, shift))
    h_bar = c.h_bar.at[..., 3].add(jnp.where(c.fused, -shift, 0.0))
    h_prev = c.h_prev.at[..., 3].add(jnp.where(c.fused, -shift, 0.0))
    return c._replace(
        t=c.t - shift, t_seen=c.t_seen - shift, buf_t=c.buf_t - shift, h_bar=h_bar, h_prev=h_prev
    )


def _on_host(module, dtype):
    """`module` (a `BallParams` or `FilterConfig`) with every array leaf a NumPy array of `dtype`."""
    return jax.tree.map(lambda a: np.asarray(a, dtype), module)


class Tracker:
    """Streaming tracker for robot code: one capture in, the updated fused prediction out.

    The step is the one `track` runs, compiled ahead of time once per (params dtype, config) in the first
    Tracker's construction: no compile or retrace in `update`. With the persistent compilation cache on
    (`enable_compilation_cache`), the compiled step is kept on disk, and a new process's first Tracker loads it
    instead of tracing and compiling (benchmarks/bench_compile_memory.py measures both). Times are kept
    relative to the first capture after `reset` (as `track` does), so float32 keeps its precision; the
    origin moves to the latest capture whenever it lies more than `REANCHOR_S` from it (a tracker left
    running without `reset`, or a clock that jumped back), and the hit time comes back in float64, so any clock
    (Unix time, say) works.
    What `update` returns is on the host (NumPy): nothing waits on the device afterwards. The step is one ball's,
    so it branches (`lax.cond`) where the batch selects: no bounce arithmetic on steps that cannot reach the
    table.

    On a CPU, robot code gets the lowest latency by running
    `jax.config.update("jax_cpu_enable_async_dispatch", False)` before its first JAX computation: the step then
    runs on the calling thread, rather than on a worker thread that `update` waits for (docs/performance.md,
    section 3). ppjax leaves that process-wide choice to the application.

    **Arguments:**

    - `model`, `plane`, `config`, `spin`: as for `track` (one trajectory): a `Model` (`load_model`), or its
      `BallParams` with `config`; `spin` (3,) a measured spin [rad/s], the shot's prior (zero: none known).
    - `dtype`: computation dtype (default: float64 when x64 is enabled, else float32).
    """

    def __init__(
        self, model: Model | BallParams, plane, *, config: FilterConfig | None = None, spin=None, dtype=None
    ):
        self.dtype = jax.dtypes.canonicalize_dtype(dtype or jnp.float64)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {np.dtype(dtype)}")
        params, config = resolve_model(model, config)
        validate_model(params, config)
        plane = validate_plane(plane)
        if plane.shape != (4,):
            raise ValueError(f"plane must have shape (4,) (nx, ny, nz, d) for one ball, got {plane.shape}")
        # The model in the tracker's dtype, and a new track's carry, built and packed on the host (NumPy):
        # building a Tracker runs no JAX computation (in a new process, each would first compile a program).
        self.params, self.config = _on_host(params, self.dtype), _on_host(config, self.dtype)
        self.plane = np.asarray(plane, self.dtype)
        self.spin = np.asarray(_check_spin(np.zeros(3) if spin is None else spin, None), self.dtype)
        self._compiled = _tracker_step(self.params, self.config, self.plane, self.spin, self.dtype)
        self._step = self._compiled.step
        self._model = jax.device_put(
            self._compiled.model.pack_host((self.params, self.config, self.plane, self.spin))
        )
        fresh = _init_carry(self.config, 0.0, self.spin, self.dtype, xp=np)
        self._fresh = jax.device_put(self._compiled.carry.pack_host(fresh))
        self.reset()

    REANCHOR_S = 10.0  # [s] the relative clock's origin moves to a capture once it lies this far from it

    @property
    def model(self) -> Model:
        """The `Model` this tracker runs (in its dtype)."""
        return Model(self.params, self.config)

    @property
    def _carry(self) -> _Carry | _MixCarry:
        return self._compiled.carry.unpack(self._carry_vec)

    @_carry.setter
    def _carry(self, carry: _Carry | _MixCarry) -> None:
        self._carry_vec = self._compiled.carry.pack(carry)

    def reset(self) -> None:
        """Forget the current ball; the next capture starts a new track."""
        self._t0: float | None = None
        self._carry_vec = self._fresh

    def _reanchor(self, t: float) -> None:
        """Move the relative clock's origin to `t`: every time the carry holds moves back by as much."""
        shift = jnp.asarray(t - self._t0, self.dtype)
        self._carry = _shift_clock(self._carry, shift)
        self._t0 = t

    def update(self, t: ArrayLike, pos: ArrayLike, present: bool = True) -> Prediction:
        """Process one capture at time `t` [s] (any clock) at position `pos` (3,) [m].

        A NaN position or `present=False` is a missing capture (pure predict); a capture older than the last
        one is dropped, unless it is older than the last measured one by more than `reset_gap` (the clock
        jumped back): that one starts a new track, as a long gap forward does. **Returns:** the current
        `Prediction`.
        """
        try:
            t = float(t)
            pos = np.asarray(pos, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"update needs a number t and 3 numbers pos, got t={t!r}, pos={pos!r}") from None
        if not np.isfinite(t):
            raise ValueError(f"timestamp {t!r} is not finite")
        if pos.shape != (3,):
            raise ValueError(f"pos must have shape (3,), got {pos.shape}")
        present = bool(present)
        if self._t0 is None and present:
            self._t0 = t
        elif present and abs(t - self._t0) > self.REANCHOR_S:
            self._reanchor(t)
        rel = t - (self._t0 if self._t0 is not None else t)
        cap = np.array([rel, *pos, float(present)], self.dtype)
        self._carry_vec, out_vec = self._step(self._model, self._carry_vec, cap)
        out = self._compiled.out.unpack(np.array(out_vec))  # a writable copy on the host
        hit = out.hit.astype(np.float64)  # the input's clock in float64: Unix times lose nothing
        if out.hit_valid:
            hit[3] += self._t0
        return Prediction(hit=hit, hit_cov=out.hit_cov, valid=out.hit_valid, step=out)

    @property
    def status(self) -> str:
        """The current track's status name (as in `STATUS_NAMES`)."""
        return STATUS_NAMES[int(_status_jit(self._carry))]
