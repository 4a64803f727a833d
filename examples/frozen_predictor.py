"""Run a frozen predictor (`ppjax export`) with JAX and NumPy alone: this program does not import ppjax.

    ppjax export data/params_mpi.json --plane 1,0,0,3.0 --out frozen/      # once, where ppjax is installed
    python examples/frozen_predictor.py frozen/ shot.csv                   # columns t, x, y, z (header optional)
    python examples/frozen_predictor.py frozen/ data/synthetic_200hz.npz --row 3   # a row of a ppjax NPZ set

It prints the fused hitting point after each capture where there is one, and the time from the start of
loading to the first prediction. `load` prefers the step compiled for this machine (`tracker.compiled`), valid
only for the JAX, jaxlib and CPU it was compiled on, and otherwise compiles the portable `tracker.jaxexport`
(seconds; with JAX's persistent compilation cache on, a later start loads it from there).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import platform
import time
from pathlib import Path

import jax
import jax.export  # JAX before 0.8.0 does not import it with `import jax`
import jaxlib
import numpy as np


def this_machine() -> dict:
    """What a compiled step is valid for, as the manifest's `compiled.for` records it."""
    try:
        with open("/proc/cpuinfo") as fh:
            flags = next((line for line in fh if line.startswith(("flags", "Features"))), "")
    except OSError:
        flags = platform.processor()
    return {
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "backend": jax.default_backend(),
        "machine": platform.machine(),
        "cpu_flags": hashlib.sha256(flags.encode()).hexdigest()[:16],
    }


def load(folder, compiled: bool = True) -> tuple:
    """`(step, state0, form)`: `step(state, t, pos) -> (state, hit, hit_cov, valid)`, a new ball's state, and
    which file the step came from: the compiled one where it was compiled for this machine (and `compiled`),
    else the portable one."""
    folder = Path(folder)
    manifest = json.loads((folder / "manifest.json").read_text())
    jax.config.update("jax_enable_x64", manifest["dtype"] == "float64")
    # On the device from the start, as the step returns it: a jitted step given first a NumPy array, then its
    # own output, would compile twice (JAX keys its compiled programs on where the arguments live).
    state0 = jax.device_put(np.load(folder / manifest["files"]["state0"]), jax.devices()[0])
    exe = manifest["compiled"]
    if compiled and exe and exe["for"] == this_machine():
        from jax.experimental.serialize_executable import deserialize_and_load

        try:
            return (
                deserialize_and_load(*pickle.loads((folder / exe["file"]).read_bytes())),
                state0,
                exe["file"],
            )
        except Exception:  # unreadable here after all: the portable form below
            pass
    exported = jax.export.deserialize((folder / manifest["files"]["export"]).read_bytes())
    return jax.jit(exported.call), state0, manifest["files"]["export"]


def read_captures(path: Path, row: int) -> tuple[np.ndarray, np.ndarray]:
    """`(t (T,), pos (T, 3))` of a CSV of t, x, y, z, or of row `row` of a ppjax NPZ set (its present captures)."""
    if path.suffix.lower() == ".npz":
        with np.load(path) as z:
            mask = z["mask"][row] if "mask" in z.files else np.ones(z["t"].shape[1], bool)
            return z["t"][row][mask], z["pos"][row][mask]
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    delim = ";" if ";" in lines[0] else ","
    rows = [line.split(delim)[:4] for line in lines]
    if not all(_is_number(v) for v in rows[0]):
        rows = rows[1:]  # a header
    table = np.array([[float(v) if v.strip() else np.nan for v in r] for r in rows])
    return table[:, 0], table[:, 1:4]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("folder", help="the folder ppjax export wrote")
    parser.add_argument("captures", type=Path, help="a CSV of t, x, y, z [s, m], or a ppjax NPZ set")
    parser.add_argument("--row", type=int, default=0, help="which trajectory of an NPZ set (default 0)")
    args = parser.parse_args()
    t, pos = read_captures(args.captures, args.row)

    start = time.perf_counter()
    step, state, form = load(args.folder)
    for k, (tk, pk) in enumerate(zip(t - t[0], pos)):  # the step's clock starts at the ball's first capture
        state, hit, hit_cov, valid = step(state, tk, pk)
        if k == 0:
            print(f"first prediction {time.perf_counter() - start:.3f} s after loading began ({form})")
        if valid:
            sd = np.sqrt(np.diag(np.asarray(hit_cov)))
            x, y, z, th = np.asarray(hit)
            print(
                f"t={t[k]:.4f} s  hit x={x:+.3f} y={y:+.3f} z={z:+.3f} m  t={t[0] + th:.4f} s  sd={sd.round(4)}"
            )


if __name__ == "__main__":
    main()
