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
`import jax` to the first prediction on the host, split into loading and the first call, and of the process's
peak resident memory after the first prediction and after the run (`VmHWM` of /proc/self/status: the
`ru_maxrss` of a process started from a shell; that of a process forked from a larger one, as here, also
counts the parent's); the latency per capture (the
call until `valid` is on the host) over the run. Goals: first prediction within 0.5 s of `import jax`, at most
400 MB (10^6 bytes) resident.

    python benchmarks/bench_frozen.py                           # float64, 5 processes per case
    python benchmarks/bench_frozen.py --dtypes float64,float32 --repeats 3
    python benchmarks/bench_frozen.py --folder frozen/          # an existing export (ppjax export ...)
"""

from __future__ import annotations

import argparse
import json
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

# The measured process: JAX alone (ppjax cannot be imported), the example's loader.
_CHILD = r"""
import importlib.util, json, resource, sys, time
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name == "ppjax" or name.startswith("ppjax."):
            raise ImportError(name + " is blocked in this process")
sys.meta_path.insert(0, _Block())
example, folder, case, cache, captures, shots = sys.argv[1:7]
def mb():  # peak resident memory [MB]: this process's own (ru_maxrss also counts the parent's at the fork)
    try:
        status = open("/proc/self/status").read()
        return int(status.split("VmHWM:")[1].split()[0]) * 1024 / 1e6
    except (OSError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6
t_import = time.perf_counter()
import jax
import numpy as np
out = {"import_jax_s": time.perf_counter() - t_import, "rss_after_import_mb": mb()}
wall0, cpu0 = time.perf_counter(), time.process_time()
if cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
if case == "jax":
    jax.devices()
    out.update(first_s=time.perf_counter() - wall0, first_cpu_s=time.process_time() - cpu0, rss_first_mb=mb())
    print(json.dumps(out)); sys.exit()
spec = importlib.util.spec_from_file_location("frozen_predictor", example)
fp = importlib.util.module_from_spec(spec); spec.loader.exec_module(fp)
step, state0, form = fp.load(folder, compiled=case == "compiled")
load_s = time.perf_counter() - wall0
with np.load(captures) as z:
    t, pos, mask = z["t"][: int(shots)], z["pos"][: int(shots)], z["mask"][: int(shots)]
dt = state0.dtype
state, hit, cov, valid = step(state0, np.asarray(0.0, dt), pos[0, 0].astype(dt))
bool(valid)
out.update(form=form, load_s=load_s, first_s=time.perf_counter() - wall0, first_cpu_s=time.process_time() - cpu0,
           rss_first_mb=mb())
lat, cpu = [], []
for i in range(len(t)):
    state = state0
    for tk, pk in zip(t[i][mask[i]] - t[i][mask[i]][0], pos[i][mask[i]]):
        c, s = time.process_time(), time.perf_counter()
        state, hit, cov, valid = step(state, np.asarray(tk, dt), pk.astype(dt))
        bool(valid)
        lat.append(time.perf_counter() - s); cpu.append(time.process_time() - c)
us = 1e6 * np.asarray(lat)
out.update(rss_end_mb=mb(), step_median_us=float(np.median(us)), step_p99_us=float(np.percentile(us, 99)),
           step_cpu_median_us=float(1e6 * np.median(cpu)), steps=len(lat))
print(json.dumps(out))
"""


def measure(folder: Path, case: str, cache: str, shots: int) -> dict:
    """One fresh process's figures (see `_CHILD`)."""
    cmd = [
        sys.executable,
        "-I",
        "-c",
        _CHILD,
        str(EXAMPLE),
        str(folder),
        case,
        cache,
        str(CAPTURES),
        str(shots),
    ]
    run = subprocess.run(cmd, capture_output=True, text=True, check=False)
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


def run_dtype(dname: str, folder: Path | None, repeats: int, shots: int) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        export_s = None
        if folder is None:
            C.setup_jax(x64=True)  # a float32 export is cast from the float64 model
            import ppjax

            folder = Path(tmp) / "frozen"
            start = time.perf_counter()
            ppjax.export_predictor(ppjax.Model(), C.PLANE, folder, dtype=dname)
            export_s = time.perf_counter() - start
        cases = {"jax alone": [], "compiled": [], "portable, cache cold": [], "portable, cache warm": []}
        for r in range(repeats):  # in turns, so that a busy moment of the machine hits every case alike
            cache = str(Path(tmp) / f"cache{r}")
            cases["jax alone"].append(measure(folder, "jax", "", shots))
            cases["compiled"].append(measure(folder, "compiled", "", shots))
            cases["portable, cache cold"].append(measure(folder, "portable", cache, shots))
            cases["portable, cache warm"].append(measure(folder, "portable", cache, shots))
        rows = [summarise(case, dname, runs) for case, runs in cases.items()]
        manifest = json.loads((folder / "manifest.json").read_text())
        sizes = {p.name: p.stat().st_size for p in sorted(folder.iterdir())}
    for row in rows:
        row.update(export_s=export_s, file_bytes=sizes, model_dtype=manifest["dtype"])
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
