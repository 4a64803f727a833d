"""The frozen predictor: the streaming Tracker's step as a file that a program with only JAX and NumPy runs.

`export_predictor` writes a folder (docs/export.md):

- `tracker.jaxexport`: `step(state, t, pos) -> (state, hit, hit_cov, valid)`, serialized by `jax.export`, with
  the model (ball, filter, plane, spin) inside as constants. The portable form: any later JAX reads it.
- `state0.npy`: a new ball's state (a reset is a return to it).
- `tracker.compiled`: the same step compiled for this machine (`jax.experimental.serialize_executable`), valid
  only with the same jax and jaxlib versions and CPU; it loads without tracing or compiling anything.
- `tracker.stablehlo.mlir`: the StableHLO text of the step, for runtimes other than JAX.
- `manifest.json`: the whole model, the plane, the dtype, every input's and output's shape, dtype and units,
  the versions the compiled file is valid for, and how to call the step.

The step is `tracker._flat_tracker_fns`'s, the one every `Tracker` runs, so both give the same numbers; its
debug information (source lines, names) is left out of the files: it would make them larger and slower to load.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.export  # JAX before 0.8.0 does not import it with `import jax`
import jax.numpy as jnp
import jaxlib
import numpy as np
from jax.typing import ArrayLike

from .. import __version__
from .._atomic import atomic_path, write_text_atomic
from .._model.model import Model, model_to_dict, resolve_model
from .._model.params import BallParams
from .boundary import _check_spin, validate_model, validate_plane
from .tracker import _flat_tracker_fns

__all__ = ["export_predictor"]

FORMAT = 1  # bumped when the folder's layout or the step's signature changes
FILES = {
    "export": "tracker.jaxexport",
    "state0": "state0.npy",
    "compiled": "tracker.compiled",
    "stablehlo": "tracker.stablehlo.mlir",
    "manifest": "manifest.json",
}
DTYPES = ("float64", "float32")

# The manifest's "how_to_call": what a loader does (examples/frozen_predictor.py is one), line by line.
HOW_TO_CALL = [
    'jax.config.update("jax_enable_x64", True)  # for a float64 export, before any computation',
    "step = jax.jit(jax.export.deserialize(open('tracker.jaxexport', 'rb').read()).call)  # portable, or:",
    "step = jax.experimental.serialize_executable.deserialize_and_load(*pickle.load(open('tracker.compiled', "
    "'rb')))  # only where manifest['compiled']['for'] is this machine's (jax, jaxlib, CPU)",
    "state = jax.device_put(numpy.load('state0.npy'), jax.devices()[0])  # a new ball; on the device, as step "
    "returns it (a jitted step first given a NumPy array compiles a second time)",
    "for t, pos in captures:  # t [s] since the ball's first capture; pos (3,) [m], NaN for a missing capture",
    "    state, hit, hit_cov, valid = step(state, t, pos)  # hit: x, y, z [m] on the plane, t [s] on t's clock",
]


def _signature(state_size: int, dtype: str) -> dict:
    """The step's inputs and outputs: name, shape, dtype, units, meaning."""

    def arg(name, shape, units, doc, dt=dtype):
        return {"name": name, "shape": list(shape), "dtype": dt, "units": units, "doc": doc}

    state_doc = "the ball's filter state: state0.npy for a new ball, then what the last call returned"
    return {
        "inputs": [
            arg("state", (state_size,), "packed (opaque)", state_doc),
            arg("t", (), "s", "capture time since the ball's first capture"),
            arg("pos", (3,), "m", "captured x, y, z in the table frame; NaN for a missing capture (predict)"),
        ],
        "outputs": [
            arg("state", (state_size,), "packed (opaque)", "the state after this capture: the next call's"),
            arg("hit", (4,), "m, m, m, s", "fused hitting point: x, y, z on the plane, t on t's clock"),
            arg("hit_cov", (4, 4), "m^2, m s, s^2", "covariance of hit (x, y, z in m, t in s)"),
            arg("valid", (), "", "hit and hit_cov are a prediction (else ignore them)", dt="bool"),
        ],
    }


def _frozen_step(model, dtype):
    """`(step, state0)`: the exported function, the model inside as constants, and a new ball's state."""
    fns = _flat_tracker_fns(model, dtype)
    model_vec = fns.model.pack_host(model)
    present = np.ones(1, dtype)

    def step(state, t, pos):
        capture = jnp.concatenate([jnp.reshape(t, (1,)), pos, present])  # a NaN position: a pure predict
        state, out_vec = fns.step(jnp.asarray(model_vec), state, capture)
        out = fns.out.unpack(out_vec)
        return state, out.hit, out.hit_cov, out.hit_valid

    state0 = np.asarray(jax.jit(fns.init)(model_vec))
    return step, state0


def _without_debug_info(exported: jax.export.Exported) -> tuple[jax.export.Exported, str]:
    """`exported` with its module's locations stripped (half of the compiled program's metadata, which every
    process that loads it parses and keeps), and the module's StableHLO text."""
    from jax.extend.mlir import passmanager
    from jax.extend.mlir.dialects import stablehlo
    from jax.interpreters.mlir import make_ir_context

    with make_ir_context() as ctx:  # StableHLO's dialects loaded (a bare context reads the versioned form)
        module = stablehlo.deserialize_portable_artifact(ctx, exported.mlir_module_serialized)
        passmanager.PassManager.parse("builtin.module(strip-debuginfo)").run(module.operation)
        target = stablehlo.get_version_from_compatibility_requirement(
            stablehlo.StablehloCompatibilityRequirement.WEEK_4
        )
        text = module.operation.get_asm(enable_debug_info=False)
        serialized = stablehlo.serialize_portable_artifact(module, target)  # leaves `module` in VHLO
    return dataclasses.replace(exported, mlir_module_serialized=serialized), text


# Run in a fresh process, with JAX alone: compiles the portable file as a loader would, and serializes the result.
# A fresh process because an executable that JAX's persistent compilation cache supplied serializes without some
# of its compiled functions on the CPU (see `aot`). It prints what the loader compares (`this_machine` in
# examples/frozen_predictor.py computes the same).
_COMPILE = r"""
import hashlib, json, pickle, platform, sys
import jax, jax.export, jaxlib, numpy as np
from jax.experimental.serialize_executable import deserialize_and_load, serialize
export_file, out_file, dtype = sys.argv[1:4]
jax.config.update("jax_enable_x64", dtype == "float64")
exported = jax.export.deserialize(open(export_file, "rb").read())
args = [np.zeros(a.shape, a.dtype) for a in exported.in_avals]
blob = pickle.dumps(serialize(jax.jit(exported.call).lower(*args).compile()))
jax.block_until_ready(deserialize_and_load(*pickle.loads(blob))(*args))  # it runs
open(out_file, "wb").write(blob)
try:
    flags = next((l for l in open("/proc/cpuinfo") if l.startswith(("flags", "Features"))), "")
except OSError:
    flags = platform.processor()
print(json.dumps({"jax": jax.__version__, "jaxlib": jaxlib.__version__, "backend": jax.default_backend(),
                  "machine": platform.machine(), "cpu_flags": hashlib.sha256(flags.encode()).hexdigest()[:16]}))
"""


def _compile_in_child(export_file: Path, out_file: Path, dtype: str) -> dict:
    """Compile and serialize the portable file in a fresh JAX process (CPU, no persistent cache); returns the
    machine it is valid for."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_ENABLE_COMPILATION_CACHE": "false"}
    run = subprocess.run(
        [sys.executable, "-c", _COMPILE, str(export_file), str(out_file), dtype],
        env=env,
        capture_output=True,
        text=True,
    )
    if run.returncode != 0:
        tail = run.stderr.strip().splitlines()[-1:] or [f"exit status {run.returncode}"]
        raise RuntimeError(f"compiling the frozen predictor failed: {tail[0]} (compiled=False skips it)")
    return json.loads(run.stdout.strip().splitlines()[-1])


def _check_dtype(dtype) -> np.dtype:
    name = np.dtype(dtype).name if not isinstance(dtype, str) else dtype
    if name not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    if name == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(
            'dtype "float64" needs JAX\'s float64: jax.config.update("jax_enable_x64", True) at start-up'
        )
    return np.dtype(name)


def _out_folder(out_dir) -> Path:
    folder = Path(out_dir)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder}: exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{folder}: the folder is not writable")
    return folder


def export_predictor(
    model: Model | BallParams,
    plane: ArrayLike | Sequence[float],
    out_dir: str | os.PathLike,
    *,
    dtype: str = "float64",
    spin: ArrayLike | Sequence[float] | None = None,
    compiled: bool = True,
) -> Path:
    """Write the frozen predictor of `model` for `plane` into the folder `out_dir`: the `Tracker`'s step as a
    file that a program with JAX and NumPy alone (no ppjax) loads and runs (docs/export.md).

    The step is `step(state, t, pos) -> (state, hit, hit_cov, valid)`: one capture in, the fused hitting point
    out, as `Tracker.update` gives it, with `t` [s] counted from the ball's first capture (and `hit`'s time on
    that clock), a NaN `pos` for a missing capture, and `state` the ball's filter state, starting from
    `state0.npy`. examples/frozen_predictor.py loads and runs it.

    **Arguments:**

    - `model`: a `Model` (or `BallParams`, with the default `FilterConfig`).
    - `plane`: (4,) hitting plane `nx, ny, nz, d`.
    - `out_dir`: the folder to write (created if missing; the files in it are replaced).
    - `dtype`: `"float64"` (needs `jax_enable_x64`) or `"float32"`: the step's computation and arrays.
    - `spin`: (3,) spin [rad/s]: the prior mean, or the value used with `spin_mode="fixed"` (as for `Tracker`).
    - `compiled`: also write the step compiled for this machine (`tracker.compiled`), which a new process loads
      in a fraction of the time the portable file takes to compile; compiled in a fresh process.

    **Returns:** the folder. **Raises:** `ValueError` for a bad plane, spin, dtype, model or folder, before any
    tracing.
    """
    dt = _check_dtype(dtype)
    params, config = resolve_model(model, None)
    validate_model(params, config)
    plane = validate_plane(plane)
    if plane.shape != (4,):
        raise ValueError(f"plane must have shape (4,) (nx, ny, nz, d), got {plane.shape}")
    spin = _check_spin(np.zeros(3) if spin is None else spin, None)
    folder = _out_folder(out_dir)
    (folder / FILES["manifest"]).unlink(missing_ok=True)  # written last: no manifest while files are replaced
    leaves = (params.astype(dt), config.astype(dt), jnp.asarray(plane, dt), jnp.asarray(spin, dt))
    step, state0 = _frozen_step(leaves, dt)
    scalar = jax.ShapeDtypeStruct((), dt)
    avals = (jax.ShapeDtypeStruct(state0.shape, dt), scalar, jax.ShapeDtypeStruct((3,), dt))
    exported, text = _without_debug_info(jax.export.export(jax.jit(step), platforms=("cpu",))(*avals))
    with atomic_path(folder / FILES["export"]) as tmp:
        tmp.write_bytes(exported.serialize())
    with atomic_path(folder / FILES["state0"]) as tmp, open(tmp, "wb") as fh:
        np.save(fh, state0)
    write_text_atomic(folder / FILES["stablehlo"], text)
    machine = None
    if compiled:
        with atomic_path(folder / FILES["compiled"]) as tmp:
            machine = _compile_in_child(folder / FILES["export"], tmp, dt.name)
    else:
        (folder / FILES["compiled"]).unlink(missing_ok=True)  # an older export's would not match
    manifest = _manifest(Model(params, config), plane, spin, dt.name, state0.size, machine)
    write_text_atomic(folder / FILES["manifest"], json.dumps(manifest, indent=1, allow_nan=False) + "\n")
    return folder


def _manifest(model: Model, plane, spin, dtype: str, state_size: int, machine: dict | None) -> dict:
    files = {k: v for k, v in FILES.items() if k != "compiled" or machine is not None}
    compiled = None
    if machine is not None:
        compiled = {"file": FILES["compiled"], "for": machine, "xla_flags": os.environ.get("XLA_FLAGS", "")}
    return {
        "format": FORMAT,
        "what": "ppjax frozen predictor: the streaming Tracker's step, the model inside",
        "how_to_call": HOW_TO_CALL,
        "dtype": dtype,
        "plane": [float(v) for v in plane],  # nx, ny, nz (unit), d [m]: n.p = d, crossed along +n
        "spin": [float(v) for v in spin],  # [rad/s]
        "clock": "t and hit's time [s] count from the ball's first capture; go back to state0 for a new ball",
        "model": model_to_dict(model),
        **_signature(state_size, dtype),
        "files": files,
        "compiled": compiled,
        "platforms": ["cpu"],
        "versions": {"ppjax": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__},
    }
