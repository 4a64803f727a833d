"""Question 2: the whole algorithm. Captures per second of `ppjax.track` (EKF, spin RLS, hitting point,
fusion).

The captures are those of bench_ekf.py (`_common.captures`); `FilterConfig()` as shipped, the true spin as the
spin prior, the hitting plane x = 1.67 m. Rows: `ppjax.track` in one call; with `--learned`, the same with `rebound="learned"` (a fitted network); the same through the chunked path
(`ppjax.track_file`, what `ppjax track` runs: the set read from an NPZ, `--chunk` rows at a time, the results
streamed to a compressed NPZ on disk); and, with `--sharded`, `ppjax.sharded_track` over 2 host devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=2`, in a subprocess that times one-device `track` beside
it).

    python benchmarks/bench_track.py --n 10000
    python benchmarks/bench_track.py --n 1000 --repeats 2 --sharded
    python benchmarks/bench_track.py --n 2000 --chunk 0 --learned   (the learned rebound's cost, same run)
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

jax = C.setup_jax(x64=C.wants_x64(sys.argv))

import ppjax  # noqa: E402


def _some_residual():
    """A learned rebound's network with a nonzero output layer (the cost does not depend on its values)."""
    rng = np.random.default_rng(0)
    return ppjax.ReboundResidual(
        out_weight=rng.normal(0, 0.05, (6, 16)),
        out_bias=rng.normal(0, 0.05, 6),
        linear_weight=rng.normal(0, 0.05, (6, 6)),
    )


def run_part(args) -> list[dict]:
    dname = args.dtypes
    dtype = np.dtype(dname).type
    d = C.captures(args.n, args.length, dtype=dtype)
    params = ppjax.BallParams()
    captures = args.n * args.length
    rows = []
    if args.sharded_child:
        fns = {
            "ppjax.track (1 device)": lambda: ppjax.track(
                params, d["t"], d["pos"], d["mask"], d["plane"], spin=d["spin"]
            ),
            f"sharded_track ({jax.device_count()} devices)": lambda: ppjax.sharded_track(
                params, d["t"], d["pos"], d["mask"], d["plane"], spin=d["spin"]
            ),
        }
    else:
        fns = {
            "ppjax.track": lambda: ppjax.track(
                params, d["t"], d["pos"], d["mask"], d["plane"], spin=d["spin"]
            ),
        }
        if args.learned:
            learned = ppjax.BallParams(rebound="learned", residual=_some_residual())
            fns["ppjax.track, learned rebound"] = lambda: ppjax.track(
                learned, d["t"], d["pos"], d["mask"], d["plane"], spin=d["spin"]
            )
        if args.chunk:
            tmp = Path(tempfile.mkdtemp())
            source = tmp / "set.npz"
            names = [str(i) for i in range(args.n)]
            ppjax.save_trajectories(
                ppjax.Trajectories(t=d["t"], pos=d["pos"], mask=d["mask"], names=names, plane=d["plane"]),
                source,
            )
            fns[f"track_file (chunks of {args.chunk}, NPZ to NPZ)"] = lambda: ppjax.track_file(
                params, source, tmp / "out.npz", chunk=args.chunk, dtype=dtype
            )
    first = {}
    best = {k: np.inf for k in fns}
    for name, fn in fns.items():
        start = time.perf_counter()
        C.block(fn())
        first[name] = time.perf_counter() - start
        print(f"  {dname} {name}: first call {first[name]:.1f} s", flush=True)
    cpu = {}
    for _ in range(args.repeats):
        for name, fn in fns.items():
            c, start = time.process_time(), time.perf_counter()
            C.block(fn())
            wall = time.perf_counter() - start
            if wall < best[name]:
                best[name], cpu[name] = wall, time.process_time() - c
    base = captures / best[next(iter(fns))]
    for name in fns:
        rate = captures / best[name]
        rows.append(
            {
                "dtype": dname,
                "entry": name,
                "n": args.n,
                "length": args.length,
                "best_s": best[name],
                "captures_per_s": rate,
                "cpu_s": cpu[name],
                "captures_per_cpu_s": captures / cpu[name],
                "vs_first_row": rate / base,
                "first_call_s": first[name],
                "target_100k_met": bool(rate >= 100_000),
            }
        )
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--length", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--chunk", type=int, default=1024, help="also time the chunked path (0: skip)")
    ap.add_argument("--sharded", action="store_true", help="also time sharded_track on 2 host devices")
    ap.add_argument(
        "--learned", action="store_true", help="also time track with the learned rebound (rebound='learned')"
    )
    ap.add_argument("--out")
    ap.add_argument("--part", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--sharded-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    dtypes = args.dtypes.split(",")
    if args.part:
        C.write_json("part", {"results": run_part(args)}, args.out)
        return
    argv = C.strip_args(sys.argv[1:], ("--dtypes", "--out"))
    argv = [a for a in argv if a != "--sharded"]
    results = [r for p in C.run_per_dtype(__file__, argv, dtypes) for r in p["results"]]
    if args.sharded:
        env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
        for dname in dtypes:
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) / "s.json"
                cmd = [sys.executable, __file__, *argv, "--dtypes", dname, "--out", str(out), "--part"]
                subprocess.run([*cmd, "--sharded-child"], check=True, env=env, cwd=C.HERE)
                results += json.loads(out.read_text())["results"]
    cols = [
        ("dtype", "dtype", ""),
        ("entry", "entry", ""),
        ("captures_per_s", "captures/s", ",.0f"),
        ("vs_first_row", "x first row", ".2f"),
        ("captures_per_cpu_s", "captures/CPU-s", ",.0f"),
        ("first_call_s", "first call s", ".1f"),
        ("target_100k_met", ">= 100k/s", ""),
    ]
    print(f"\n{args.n} trajectories x {args.length} captures ('x first row': against its group's first row)")
    print(C.table(results, cols))
    backend = jax.default_backend()
    name = "bench_track" if backend == "cpu" else f"bench_track_{backend}"
    print("wrote", C.write_json(name, {"machine": C.machine(), "results": results}, args.out))


if __name__ == "__main__":
    main()
