"""Question 4: compile time of each jitted entry point, start-up with the persistent compilation cache cold
and warm, and peak memory of the batched runs.

Every measurement runs in a fresh subprocess (empty in-memory caches, its own peak resident memory).
Compile: JAX's own timings of the first call (`jax.monitoring`: tracing to a jaxpr, lowering to MLIR, XLA's
backend compile), summed over the programs the first call compiles, beside the first and the second call's
wall time. The Tracker's first call is its construction (which compiles its step ahead of time) and its
first `update`. Start-up: the same first call in a first and then a second fresh process sharing one
persistent cache folder (`ppjax.enable_compilation_cache`), side by side, and the whole `ppjax track` and
`ppjax --help` processes (wall time from the parent, imports included). Memory: the process's peak resident
set (`getrusage` `ru_maxrss`) against its resident set just before the call (the inputs are already built),
and the bytes of the result.

    python benchmarks/bench_compile_memory.py                 # compile times, start-up, then memory
    python benchmarks/bench_compile_memory.py --skip-memory
    python benchmarks/bench_compile_memory.py --only-startup --n-startup 20
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import _common as C
import numpy as np

EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "xla_compile_s",
}


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def child(entry: str, dname: str, n: int, length: int, chunk: int, cache: str | None = None) -> dict:
    """One measurement (run in its own process); `cache`: the persistent compilation cache's folder."""
    jax = C.setup_jax(x64=dname == "float64")
    import ppjax

    if cache:
        ppjax.enable_compilation_cache(cache)

    dtype = np.dtype(dname).type
    spent = defaultdict(float)

    def listener(event, duration, **kw):
        if event in EVENTS:
            spent[EVENTS[event]] += duration

    jax.monitoring.register_event_duration_secs_listener(listener)
    d = C.captures(n, length, dtype=dtype)
    params = ppjax.BallParams()
    tmp = Path(tempfile.mkdtemp())
    if entry == "ekf":
        fn = lambda: ppjax.ekf(params, d["t"], d["pos"], d["mask"], spin=d["spin"])
    elif entry == "ekf_fixed":
        cfg = ppjax.FilterConfig(spin_mode="fixed")
        fn = lambda: ppjax.ekf(params, d["t"], d["pos"], d["mask"], config=cfg, spin=d["spin"])
    elif entry == "track":
        fn = lambda: ppjax.track(params, d["t"], d["pos"], d["mask"], d["plane"], spin=d["spin"])
    elif entry == "track_chunked":  # what `ppjax track` runs: the set read from an NPZ, results to an NPZ
        source = tmp / "set.npz"
        names = [str(i) for i in range(n)]
        traj = ppjax.Trajectories(t=d["t"], pos=d["pos"], mask=d["mask"], names=names, plane=d["plane"])
        ppjax.save_trajectories(traj, source)
        fn = lambda: ppjax.track_file(params, source, tmp / "out.npz", chunk=chunk, dtype=dtype)
    elif entry == "tracker":  # construction compiles the step (ahead of time), then the first update
        fn = lambda: ppjax.Tracker(params, d["plane"], dtype=dtype).update(0.0, d["pos"][0, 0])
    else:
        raise ValueError(entry)
    spent.clear()
    before = rss_mib()
    start, cpu = time.perf_counter(), time.process_time()
    out = C.block(fn())
    first = time.perf_counter() - start
    first_cpu = time.process_time() - cpu  # less sensitive than wall time to other load on the machine
    compile_parts = dict(spent)
    peak = C.max_rss_mib()
    second = None
    if n <= 100:  # the compile runs: a second call shows what the first one spent compiling
        start = time.perf_counter()
        C.block(fn())
        second = time.perf_counter() - start
    leaves = jax.tree.leaves(out)
    out_bytes = sum(np.asarray(x).nbytes for x in leaves) if entry != "track_chunked" else 0
    return {
        "entry": entry,
        "dtype": dname,
        "n": n,
        "length": length,
        "chunk": chunk if entry == "track_chunked" else None,
        "first_call_s": first,
        "first_call_cpu_s": first_cpu,
        "second_call_s": second,
        **{k: compile_parts.get(k, 0.0) for k in EVENTS.values()},
        "rss_before_mib": before,
        "peak_rss_mib": peak,
        "peak_minus_before_mib": peak - before,
        "result_mib": out_bytes / 2**20,
    }


def run_child(entry, dname, n, length, chunk=0, cache=None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, __file__, "--child", entry, "--dtypes", dname, "--n", str(n)]
        cmd += ["--length", str(length), "--chunk", str(chunk), "--out", str(out)]
        cmd += ["--cache", cache] if cache else []
        start = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=C.HERE)
        process = time.perf_counter() - start
        row = json.loads(out.read_text())
    row["process_s"] = process
    first, peak = row["first_call_s"], row["peak_rss_mib"]
    print(f"  {row['entry']} {dname} n={n}: first call {first:.2f} s, peak {peak:.0f} MiB", flush=True)
    return row


def _process_s(cmd, env) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=C.HERE.parent, env=env, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def startup_rows(dtypes, n: int, length: int) -> list[dict]:
    """First and second fresh process on one persistent cache folder, side by side, per entry point; then
    `ppjax track` on a saved set and `ppjax --help` as whole processes."""
    import os

    rows = []
    for dname in dtypes:
        for entry in ("track", "tracker"):
            with tempfile.TemporaryDirectory() as cache:
                for run in ("first", "second"):
                    row = run_child(entry, dname, n, length, cache=cache)
                    rows.append({**row, "run": run})
    with tempfile.TemporaryDirectory() as tmp:
        sys.path.insert(0, str(C.HERE.parent))
        import ppjax

        d = C.captures(n, length)
        data = Path(tmp) / "set.npz"
        ppjax.save_trajectories(
            ppjax.Trajectories(
                t=d["t"], pos=d["pos"], mask=d["mask"], names=[str(i) for i in range(n)], plane=d["plane"]
            ),
            data,
        )
        env = {**os.environ, "PPJAX_CACHE_DIR": str(Path(tmp) / "cache"), "PPJAX_NO_CACHE": ""}
        env["PYTHONPATH"] = str(C.HERE.parent) + os.pathsep + env.get("PYTHONPATH", "")
        cli = [sys.executable, "-m", "ppjax"]
        track = [*cli, "track", str(data), "--out", str(Path(tmp) / "out.npz")]
        for run in ("first", "second"):
            rows.append({"entry": "ppjax track (CLI)", "dtype": "float64", "n": n, "length": length,
                         "run": run, "process_s": _process_s(track, env)})  # fmt: skip
        rows.append({"entry": "ppjax --help", "dtype": "", "n": None, "length": None, "run": "any",
                     "process_s": _process_s([*cli, "--help"], env)})  # fmt: skip
    for row in rows[-3:]:
        print(f"  {row['entry']} ({row['run']}): {row['process_s']:.2f} s", flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--n", type=int, default=10_000, help="trajectories of the memory runs of ekf")
    ap.add_argument("--n-track", type=int, default=2_000, help="trajectories of the memory runs of track")
    ap.add_argument("--length", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--n-startup", type=int, default=100, help="trajectories of the start-up runs")
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--only-startup", action="store_true", help="only the cold / warm cache start-up rows")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--cache", help=argparse.SUPPRESS)
    ap.add_argument("--out")
    args = ap.parse_args()
    if args.child:
        row = child(args.child, args.dtypes, args.n, args.length, args.chunk, args.cache)
        Path(args.out).write_text(json.dumps(row))
        return
    dtypes = args.dtypes.split(",")
    compile_rows, memory_rows = [], []
    if not args.only_startup:
        for dname in dtypes:  # compile times on a small batch (compile time does not depend on N)
            for entry in ("ekf", "ekf_fixed", "track", "tracker"):
                compile_rows.append(run_child(entry, dname, 100, args.length))
    start_rows = startup_rows(dtypes, args.n_startup, args.length)
    if not args.skip_memory and not args.only_startup:
        for dname in dtypes:
            memory_rows.append(run_child("ekf", dname, args.n, args.length))
        nt = args.n_track
        memory_rows.append(run_child("track", "float64", nt, args.length))
        for n in (nt // 2, nt, 2 * nt):  # the chunked path's peak should not grow with N
            memory_rows.append(run_child("track_chunked", "float64", n, args.length, args.chunk))
    ccols = [
        ("entry", "entry point", ""),
        ("dtype", "dtype", ""),
        ("trace_s", "trace s", ".1f"),
        ("lower_s", "lower s", ".1f"),
        ("xla_compile_s", "XLA compile s", ".1f"),
        ("first_call_s", "first call s", ".1f"),
        ("second_call_s", "second call s", ".3f"),
    ]
    if compile_rows:
        print(f"\nCompile (fresh process, 100 x {args.length} captures)")
        print(C.table(compile_rows, ccols))
    scols = [
        ("entry", "entry point", ""),
        ("dtype", "dtype", ""),
        ("run", "process", ""),
        ("first_call_s", "first call s", ".2f"),
        ("first_call_cpu_s", "first call CPU s", ".2f"),
        ("xla_compile_s", "XLA compile s", ".2f"),
        ("process_s", "whole process s", ".2f"),
    ]
    print(f"\nStart-up: a first and a second fresh process on one compilation cache ({args.n_startup} x "
          f"{args.length} captures)")  # fmt: skip
    print(C.table(start_rows, scols))
    if memory_rows:
        mcols = [
            ("entry", "run", ""),
            ("dtype", "dtype", ""),
            ("n", "N", ""),
            ("chunk", "chunk", ""),
            ("rss_before_mib", "RSS before MiB", ".0f"),
            ("peak_rss_mib", "peak RSS MiB", ".0f"),
            ("peak_minus_before_mib", "peak - before MiB", ".0f"),
            ("result_mib", "result MiB", ".0f"),
        ]
        print(f"\nPeak memory (T = {args.length})")
        print(C.table(memory_rows, mcols))
    payload = {"machine": C.machine(), "compile": compile_rows, "startup": start_rows, "memory": memory_rows}
    print("wrote", C.write_json("bench_compile_memory", payload, args.out))


if __name__ == "__main__":
    main()
