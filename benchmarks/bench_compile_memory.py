"""Question 4: compile time of each jitted entry point, and peak memory of the batched runs.

Every measurement runs in a fresh subprocess (empty compilation caches, its own peak resident memory).
Compile: JAX's own timings of the first call (`jax.monitoring`: tracing to a jaxpr, lowering to MLIR, XLA's
backend compile), summed over the programs the first call compiles, beside the first and the second call's
wall time. Memory: the process's peak resident set (`getrusage` `ru_maxrss`) against its resident set just
before the call (the inputs are already built), and the bytes of the result.

    python benchmarks/bench_compile_memory.py                 # compile times, then memory
    python benchmarks/bench_compile_memory.py --skip-memory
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


def child(entry: str, dname: str, n: int, length: int, chunk: int) -> dict:
    """One measurement (run in its own process)."""
    jax = C.setup_jax(x64=dname == "float64")
    import ppjax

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
    elif entry == "track_chunked":
        from ppjax import _chunks

        src = _chunks._rows_of_arrays({k: d[k] for k in ("t", "pos", "mask", "plane", "spin")})
        fn = lambda: _chunks.track_to_npz(params, src, tmp / "out.npz", chunk=chunk, dtype=dtype)
    elif entry == "tracker":
        tracker = ppjax.Tracker(params, d["plane"], dtype=dtype)
        fn = lambda: tracker.update(0.0, d["pos"][0, 0])
    else:
        raise ValueError(entry)
    spent.clear()
    before = rss_mib()
    start = time.perf_counter()
    out = C.block(fn())
    first = time.perf_counter() - start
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
        "second_call_s": second,
        **{k: compile_parts.get(k, 0.0) for k in EVENTS.values()},
        "rss_before_mib": before,
        "peak_rss_mib": peak,
        "peak_minus_before_mib": peak - before,
        "result_mib": out_bytes / 2**20,
    }


def run_child(entry, dname, n, length, chunk=0) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, __file__, "--child", entry, "--dtypes", dname, "--n", str(n)]
        cmd += ["--length", str(length), "--chunk", str(chunk), "--out", str(out)]
        subprocess.run(cmd, check=True, cwd=C.HERE)
        row = json.loads(out.read_text())
    first, peak = row["first_call_s"], row["peak_rss_mib"]
    print(f"  {row['entry']} {dname} n={n}: first call {first:.1f} s, peak {peak:.0f} MiB", flush=True)
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--n", type=int, default=10_000, help="trajectories of the memory runs of ekf")
    ap.add_argument("--n-track", type=int, default=2_000, help="trajectories of the memory runs of track")
    ap.add_argument("--length", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=256)
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out")
    args = ap.parse_args()
    if args.child:
        row = child(args.child, args.dtypes, args.n, args.length, args.chunk)
        Path(args.out).write_text(json.dumps(row))
        return
    dtypes = args.dtypes.split(",")
    compile_rows, memory_rows = [], []
    for dname in dtypes:  # compile times on a small batch (compile time does not depend on N)
        for entry in ("ekf", "ekf_fixed", "track", "tracker"):
            compile_rows.append(run_child(entry, dname, 100, args.length))
    if not args.skip_memory:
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
    print(f"\nCompile (fresh process, 100 x {args.length} captures)")
    print(C.table(compile_rows, ccols))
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
    payload = {"machine": C.machine(), "compile": compile_rows, "memory": memory_rows}
    print("wrote", C.write_json("bench_compile_memory", payload, args.out))


if __name__ == "__main__":
    main()
