"""Question 3: streaming. `Tracker.update` latency per capture over a long run, dispatch included.

One `Tracker` (`FilterConfig()` as shipped, plane x = 1.67 m) is fed the captures of bench_ekf.py shot after
shot (`reset()` between shots), `--captures` in all. Each latency is the wall time from the call to the moment
the fused prediction is on the host (`update(...)` then `block_until_ready` of its `hit`): argument
conversion, dispatch of the jitted step and the step itself. The "step alone" rows time the compiled step with
its inputs already on the device (what is left once Python's share is gone). Beside the wall times, the
process's CPU time per call (all threads, `time.process_time`): on a shared machine the wall time includes
waiting for a core, the CPU time is what the call itself costs.

Each dtype runs twice, in its own process each: with JAX's CPU defaults, and with
`jax.config.update("jax_cpu_enable_async_dispatch", False)` before the first computation, which runs a
computation on the calling thread instead of handing it to a worker thread and waiting for it (the setting the
README recommends for robot code on a CPU; JAX reads it when it creates the CPU client, and not from the
environment).

    python benchmarks/bench_tracker.py --captures 5000
"""

from __future__ import annotations

import argparse
import gc
import sys
import time

import _common as C
import numpy as np

jax = C.setup_jax(x64=C.wants_x64(sys.argv))
if "--inline-dispatch" in sys.argv:  # before the CPU client exists
    jax.config.update("jax_cpu_enable_async_dispatch", False)
import jax.numpy as jnp  # noqa: E402

import ppjax  # noqa: E402


def stats(lat_s, cpu_s=None) -> dict:
    us = 1e6 * np.asarray(lat_s)
    out = {
        "median_us": float(np.median(us)),
        "p90_us": float(np.percentile(us, 90)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
        "count": int(us.size),
    }
    if cpu_s is not None:  # CPU time of the process (all threads): what the call costs, whatever the load
        cpu = 1e6 * np.asarray(cpu_s)
        out.update(cpu_median_us=float(np.median(cpu)), cpu_p99_us=float(np.percentile(cpu, 99)))
    return out


def run_part(args) -> list[dict]:
    dname = args.dtypes
    dtype = np.dtype(dname).type
    length = 200
    n_shots = -(-args.captures // length)
    d = C.captures(n_shots, length, dtype=np.float64)
    start = time.perf_counter()
    tracker = ppjax.Tracker(ppjax.BallParams(), d["plane"], dtype=dtype)
    pred = tracker.update(0.0, d["pos"][0, 0])
    jax.block_until_ready(pred.hit)
    compile_s = time.perf_counter() - start
    tracker.reset()
    lat, cpu = [], []
    gc.disable()  # a collection inside a timed call would be Python's, not ppjax's; reported apart below
    try:
        for i in range(n_shots):
            tracker.reset()
            for k in range(length):
                if len(lat) == args.captures:
                    break
                t, p = float(d["t"][i, k]), d["pos"][i, k]
                c, s = time.process_time(), time.perf_counter()
                pred = tracker.update(t, p)
                jax.block_until_ready(pred)
                lat.append(time.perf_counter() - s)
                cpu.append(time.process_time() - c)
    finally:
        gc.enable()
    rows = [{"dtype": dname, "what": "Tracker.update, gc off", "compile_s": compile_s, **stats(lat, cpu)}]
    # With the garbage collector on, as robot code would run it (same captures, a second pass).
    lat_gc, cpu_gc = [], []
    for i in range(n_shots):
        tracker.reset()
        for k in range(length):
            if len(lat_gc) == args.captures:
                break
            c, s = time.process_time(), time.perf_counter()
            jax.block_until_ready(tracker.update(float(d["t"][i, k]), d["pos"][i, k]))
            lat_gc.append(time.perf_counter() - s)
            cpu_gc.append(time.process_time() - c)
    rows.append({"dtype": dname, "what": "Tracker.update, gc on", **stats(lat_gc, cpu_gc)})
    # The compiled step alone: inputs already on the device, the (packed) carry threaded through each shot and
    # reset between shots, as `update` does (every shot's clock starts at 0: without the reset, every capture
    # after the first shot would be dropped as out of order, the step's cheapest path).
    step = tracker._step
    tracker.reset()
    fresh = tracker._carry_vec
    shots = [
        [jnp.asarray([d["t"][i, k], *d["pos"][i, k], 1.0], dtype) for k in range(length)]
        for i in range(min(n_shots, 5))
    ]
    lat_step, cpu_step = [], []
    for shot in shots:
        carry = fresh
        for cap in shot:
            c, s = time.process_time(), time.perf_counter()
            carry, out = step(tracker._model, carry, cap)
            out.block_until_ready()
            lat_step.append(time.perf_counter() - s)
            cpu_step.append(time.process_time() - c)
    rows.append({"dtype": dname, "what": "jitted step alone (device inputs)", **stats(lat_step, cpu_step)})
    dispatch = "async (default)" if jax.config.read("jax_cpu_enable_async_dispatch") else "inline"
    for r in rows:
        r["dispatch"] = dispatch
        r["target_p99_1ms_met"] = bool(r["p99_us"] <= 1000)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--captures", type=int, default=5000)
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--out")
    ap.add_argument("--part", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--inline-dispatch", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.part:
        C.write_json("part", {"results": run_part(args)}, args.out)
        return
    argv = C.strip_args(sys.argv[1:], ("--dtypes", "--out"))
    results = [
        r
        for dname in args.dtypes.split(",")
        for extra in ([], ["--inline-dispatch"])
        for p in C.run_per_dtype(__file__, [*argv, *extra], [dname])
        for r in p["results"]
    ]
    cols = [
        ("dtype", "dtype", ""),
        ("dispatch", "dispatch", ""),
        ("what", "what", ""),
        ("median_us", "median us", ".0f"),
        ("p90_us", "p90 us", ".0f"),
        ("p99_us", "p99 us", ".0f"),
        ("max_us", "max us", ".0f"),
        ("cpu_median_us", "CPU median us", ".0f"),
        ("cpu_p99_us", "CPU p99 us", ".0f"),
        ("compile_s", "compile s", ".1f"),
        ("target_p99_1ms_met", "p99 <= 1 ms", ""),
    ]
    print(f"\n{args.captures} captures, one Tracker, reset between shots")
    print(C.table(results, cols))
    backend = jax.default_backend()
    name = "bench_tracker" if backend == "cpu" else f"bench_tracker_{backend}"
    print("wrote", C.write_json(name, {"machine": C.machine(), "results": results}, args.out))


if __name__ == "__main__":
    main()
