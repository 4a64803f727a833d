"""The frozen predictor's start-up: time from after `import jax` to the first prediction, and peak memory.

`ppjax.export_predictor` writes the folder once (the default model, plane x = 1.67 m). Each measurement is then a
fresh process with JAX alone (`python -I`, with `import ppjax` made to fail) that loads the folder with
examples/frozen_predictor.py's `load` and runs one capture, then the captures of a few shots of
data/synthetic_200hz.npz (reset between shots) for the latency per capture. Cases:

- `compiled`: the step compiled at export (`tracker.compiled`, deserialized: no tracing, no compile);
- `portable, cache cold`: `jax.jit(exported.call)` of `tracker.jaxexport` with an empty persistent compilation
  cache (traces, lowers, compiles; the cache is written);
- `portable, cache warm`: the same in a second process on that cache (traces and lowers, the compiled program
  comes from the cache);
- `jax alone`: `import jax` and the CPU client, nothing loaded: the floor of time and memory.

Reported per case: the median over `--repeats` fresh processes of the wall and CPU time (all threads) from after
`import jax` to the first prediction on the host (of which loading: the example's `load`), of the process's peak
resident memory after the first prediction and after the run (`VmHWM` of /proc/self/status: the `ru_maxrss` of
a process started from a shell; that of a process forked from a larger one, as here, also counts the parent's),
of what stays resident after the run once `malloc_trim(0)` hands glibc's freed heap back, and of the latency per
capture (the call until `valid` is on the host). Goals: first prediction within 0.5 s of `import jax`, at most
400 MB (10^6 bytes) resident.

    python benchmarks/bench_frozen.py                           # float64, 5 processes per case
    python benchmarks/bench_frozen.py --dtypes float64,float32 --repeats 3
    python benchmarks/bench_frozen.py --folder frozen/          # an existing export (ppjax export ...)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as C
import numpy as np

ROOT = C.HERE.parent
EXAMPLE = ROOT / "examples" / "frozen_predictor.py"
CAPTURES = ROOT / "data" / "synthetic_200hz.npz"
GOAL_S, GOAL_MB = 0.5, 400.0
# (row, the child's case, the persistent cache's folder: shared by the rows of a repeat that name the same one)
CASES = [
    ("jax alone", "jax", ""),
    ("a trivial program, compiled", "trivial", "trivial"),
    ("compiled", "compiled", ""),
    ("portable, cache cold", "portable", "jaxcache"),
    ("portable, cache warm", "portable", "jaxcache"),
    ("ppjax Tracker, cache cold", "tracker", "ppjaxcache"),
    ("ppjax Tracker, cache warm", "tracker", "ppjaxcache"),
]

# The measured process. Frozen cases: JAX alone (ppjax cannot be imported), the example's loader. The `tracker`
# case: ppjax's own Tracker on the same model and captures, its persistent compilation cache in `cache`.
_CHILD = r"""
import importlib.util, json, resource, sys, time
example, folder, case, cache, captures, shots = sys.argv[1:7]
if case != "tracker":
    class _Block:
        def find_spec(self, name, path=None, target=None):
            if name == "ppjax" or name.startswith("ppjax."):
                raise ImportError(name + " is blocked in this process")
    sys.meta_path.insert(0, _Block())
def status(key):  # [MB] from /proc/self/status: this process's own (ru_maxrss also counts a parent's at the fork)
    try:
        return int(open("/proc/self/status").read().split(key + ":")[1].split()[0]) * 1024 / 1e6
    except (OSError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6
t_import = time.perf_counter()
import jax
import numpy as np
out = {"import_jax_s": time.perf_counter() - t_import, "rss_after_import_mb": status("VmHWM")}
wall0, cpu0 = time.perf_counter(), time.process_time()
manifest = json.load(open(folder + "/manifest.json"))
dt = np.dtype(manifest["dtype"])
with np.load(captures) as z:
    shots = [(t[m] - t[m][0], p[m].astype(dt)) for t, p, m in zip(z["t"], z["pos"], z["mask"])][: int(shots)]
if case == "jax":
    jax.devices()
elif case == "trivial":  # a program of a few operations, serialized the same way: the loading's fixed cost
    import pickle
    from jax.experimental.serialize_executable import deserialize_and_load
    trivial = deserialize_and_load(*pickle.load(open(cache + "/trivial.compiled", "rb")))
    out["load_s"] = time.perf_counter() - wall0
    bool(trivial(np.zeros(3, np.float32), np.float32(1.0))[1])
elif case == "tracker":
    jax.config.update("jax_enable_x64", dt == np.float64)
    import ppjax
    ppjax.enable_compilation_cache(cache)
    open(cache + "/model.json", "w").write(json.dumps(manifest["model"]))
    tracker = ppjax.Tracker(ppjax.load_model(cache + "/model.json"), manifest["plane"], dtype=dt)
    out["load_s"] = time.perf_counter() - wall0
    bool(tracker.update(0.0, shots[0][1][0]).valid)
else:
    spec = importlib.util.spec_from_file_location("frozen_predictor", example)
    fp = importlib.util.module_from_spec(spec); spec.loader.exec_module(fp)
    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    step, state0, out["form"] = fp.load(folder, compiled=case == "compiled")
    out["load_s"] = time.perf_counter() - wall0
    bool(step(state0, np.asarray(0.0, dt), shots[0][1][0])[3])
out.update(first_s=time.perf_counter() - wall0, first_cpu_s=time.process_time() - cpu0, rss_first_mb=status("VmHWM"))
if case in ("jax", "trivial"):
    print(json.dumps(out)); sys.exit()
lat, cpu = [], []
for t, pos in shots:  # each shot a new ball, on its own clock
    if case == "tracker":
        tracker.reset()
    state = None if case == "tracker" else state0
    for tk, pk in zip(t, pos):
        c, s = time.process_time(), time.perf_counter()
        if case == "tracker":
            bool(tracker.update(tk, pk).valid)
        else:
            state, hit, cov, valid = step(state, np.asarray(tk, dt), pk)
            bool(valid)
        lat.append(time.perf_counter() - s); cpu.append(time.process_time() - c)
us = 1e6 * np.asarray(lat)
out.update(rss_end_mb=status("VmHWM"), step_median_us=float(np.median(us)), step_p99_us=float(np.percentile(us, 99)),
           step_cpu_median_us=float(1e6 * np.median(cpu)), steps=len(lat))
try:  # what stays resident once glibc hands the freed heap back (the peak is the loading's transient)
    import ctypes
    ctypes.CDLL("libc.so.6").malloc_trim(0)
    out["rss_trimmed_mb"] = status("VmRSS")
except (OSError, AttributeError):
    pass
print(json.dumps(out))
"""


def measure(folder: Path, case: str, cache: str, shots: int) -> dict:
    """One fresh process's figures (see `_CHILD`)."""
    isolated = [] if case == "tracker" else ["-I"]  # the Tracker imports this checkout's ppjax
    args = [str(EXAMPLE), str(folder), case, cache, str(CAPTURES), str(shots)]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    run = subprocess.run(
        [sys.executable, *isolated, "-c", _CHILD, *args], capture_output=True, text=True, env=env
    )
    if run.returncode != 0:
        raise RuntimeError(f"{case}: {run.stderr.strip()[-2000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def summarise(case: str, dname: str, runs: list[dict]) -> dict:
    keys = [k for k, v in runs[0].items() if isinstance(v, (int, float))]
    row = {
        "case": case,
        "dtype": dname,
        "repeats": len(runs),
        **{k: float(np.median([r[k] for r in runs])) for k in keys},
    }
    row["form"] = runs[0].get("form", "")
    row["goal_time_met"] = bool(row["first_s"] <= GOAL_S)
    row["goal_memory_met"] = bool(row.get("rss_end_mb", row["rss_first_mb"]) <= GOAL_MB)
    row["runs"] = runs
    return row


def _prepare_anatomy(folder: Path, tmp: Path, repeats: int) -> int:
    """Write the trivial program's executable for the `trivial` case into each repeat's folder; return the
    number of instructions of the step's compiled program (XLA's optimised HLO), whose size the loading's
    time and memory follow."""
    import pickle

    import jax
    from jax.experimental.serialize_executable import serialize

    x = np.zeros(3, np.float32)
    trivial = jax.jit(lambda x, a: (x * a, a > 0)).lower(x, x[0]).compile()
    for r in range(repeats):
        (tmp / f"trivial{r}").mkdir(exist_ok=True)
        (tmp / f"trivial{r}" / "trivial.compiled").write_bytes(pickle.dumps(serialize(trivial)))
    exported = jax.export.deserialize((folder / "tracker.jaxexport").read_bytes())
    args = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in exported.in_avals]
    text = jax.jit(exported.call).lower(*args).compile().as_text()
    return sum(1 for line in text.splitlines() if " = " in line)


def run_dtype(dname: str, folder: Path | None, repeats: int, shots: int) -> list[dict]:
    C.setup_jax(x64=True)  # a float32 export is cast from the float64 model
    with tempfile.TemporaryDirectory() as tmp:
        export_s = None
        if folder is None:
            import ppjax

            folder = Path(tmp) / "frozen"
            start = time.perf_counter()
            ppjax.export_predictor(ppjax.Model(), C.PLANE, folder, dtype=dname)
            export_s = time.perf_counter() - start
        instructions = _prepare_anatomy(folder, Path(tmp), repeats)
        runs = {case: [] for case, _, _ in CASES}
        for r in range(repeats):  # in turns, so that a busy moment of the machine hits every case alike
            for case, child, cache in CASES:
                folder_cache = Path(tmp) / f"{cache}{r}" if cache else None
                if folder_cache is not None:
                    folder_cache.mkdir(exist_ok=True)
                runs[case].append(measure(folder, child, str(folder_cache or ""), shots))
        rows = [summarise(case, dname, runs[case]) for case in runs]
        sizes = {p.name: p.stat().st_size for p in sorted(folder.iterdir())}
    for row in rows:
        row.update(export_s=export_s, file_bytes=sizes, hlo_instructions=instructions)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dtypes", default="float64", help="comma-separated: float64, float32")
    ap.add_argument("--repeats", type=int, default=5, help="fresh processes per case")
    ap.add_argument(
        "--shots", type=int, default=5, help="shots of data/synthetic_200hz.npz run for the latency"
    )
    ap.add_argument("--folder", type=Path, help="an existing export to measure (default: export one here)")
    ap.add_argument("--out", help="results JSON (default benchmarks/results/bench_frozen.json)")
    args = ap.parse_args()
    results = [r for d in args.dtypes.split(",") for r in run_dtype(d, args.folder, args.repeats, args.shots)]
    cols = [
        ("dtype", "dtype", ""),
        ("case", "case", ""),
        ("first_s", "first prediction s", ".3f"),
        ("first_cpu_s", "CPU s", ".3f"),
        ("load_s", "of which loading s", ".3f"),
        ("rss_first_mb", "peak RSS MB", ".0f"),
        ("rss_end_mb", "after the run MB", ".0f"),
        ("rss_trimmed_mb", "resident, trimmed MB", ".0f"),
        ("step_median_us", "step median us", ".0f"),
        ("step_p99_us", "step p99 us", ".0f"),
        ("goal_time_met", "<= 0.5 s", ""),
        ("goal_memory_met", "<= 400 MB", ""),
    ]
    print(f"\nfresh process, JAX alone; medians of {args.repeats} processes; import jax itself not counted")
    print(C.table(results, cols))
    import jaxlib

    goals = {"first_s": GOAL_S, "rss_mb": GOAL_MB}
    payload = {"machine": C.machine(), "jaxlib": jaxlib.__version__, "goals": goals, "results": results}
    print("wrote", C.write_json("bench_frozen", payload, args.out))


if __name__ == "__main__":
    main()
