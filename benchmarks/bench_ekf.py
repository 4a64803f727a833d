"""Question 1: Part A alone, batched: measurement updates per second of `ppjax.ekf` and its peers.

Every filter runs on the same N x T captures (`_common.captures`), the same ball model and noise (`_peers`),
in this one process, timed in turns (best of `--repeats`). `ppjax.ekf` runs with `spin_mode="fixed"` and the
true spin (the peers' model), the rest of `FilterConfig()` as shipped; two more ppjax rows show
`FilterConfig()` itself (its own spin mode) and `n_substeps=2` (the default before 200 Hz captures were
seen to make its second step zero-length). filterpy runs on the first `--filterpy-n`
trajectories (its rate does not depend on N). Also: arithmetic per update (counted on the jaxpr, `_flops`)
against the measured matmul peak, and each filter's position error against the truth (captures 3 onward, where
every filter has started; for ppjax over the captures where it has an estimate: a track that restarts has none
for the few captures of its re-initialisation, counted in `unfiltered_captures`).

    python benchmarks/bench_ekf.py                      # 10,000 x 200, float64 and float32
    python benchmarks/bench_ekf.py --n 1000 --repeats 2 # quicker
"""

from __future__ import annotations

import argparse
import sys
import time

import _common as C
import _flops
import _peers
import numpy as np

jax = C.setup_jax(x64=C.wants_x64(sys.argv))  # float32 runs in its own process with x64 off (see `main`)
import jax.numpy as jnp  # noqa: E402

import ppjax  # noqa: E402


def ppjax_flops_per_update(config, dtype) -> dict:
    """Arithmetic of one capture step of `ppjax.ekf`: `ekf_prepared` counted on one trajectory of three
    captures, less the count on two (the rest of the program, start and results, is the same in both)."""
    model = ppjax.Model(ppjax.BallParams(), config)

    def count(length):
        t = np.arange(length) * C.DT
        pos = np.zeros((1, length, 3))
        pos[..., 0] = 5.0 * t  # a ball moving along x; any positions give the same count
        batch = ppjax.prepare(t[None].astype(dtype), pos.astype(dtype), spin=np.zeros((1, 3), dtype))
        return _flops.count(lambda b: ppjax.ekf_prepared(model, b), batch)

    longer, shorter = count(3), count(2)
    return {key: longer[key] - shorter[key] for key in longer}


def rmse(states, truth, start=3, filtered=None) -> float:
    """Position RMSE from capture `start` on, over the captures where the filter has an estimate (`filtered`)."""
    err = np.sum((np.asarray(states, np.float64)[:, start:, :3] - truth[:, start:, :3]) ** 2, axis=-1)
    keep = np.ones(err.shape, bool) if filtered is None else np.asarray(filtered)[:, start:]
    return float(np.sqrt(np.mean(err[keep])))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--length", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--filterpy-n", type=int, default=20)
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--no-extra", action="store_true", help="only the headline rows")
    ap.add_argument("--out", help="JSON path (default benchmarks/results/bench_ekf[_<backend>].json)")
    ap.add_argument("--part", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    dtypes = args.dtypes.split(",")
    if len(dtypes) > 1:  # one process per dtype
        parts = C.run_per_dtype(__file__, C.strip_args(sys.argv[1:], ("--dtypes", "--out")), dtypes)
        results = [r for p in parts for r in p["results"]]
        report(results, parts[0]["peak_gflops"], args)
        return

    n, length, dt = args.n, args.length, C.DT
    updates = n * length
    peak = C.peak_flops()
    print("machine:", C.machine())
    print("peak:", {k: round(v, 1) for k, v in peak.items()}, "GFLOP/s")
    params = ppjax.BallParams()
    results = []
    for dname in dtypes:
        dtype = np.dtype(dname).type
        data = C.captures(n, length, dtype=dtype)
        t, pos, mask, spin, truth = data["t"], data["pos"], data["mask"], data["spin"], data["truth"]
        fixed = ppjax.FilterConfig(spin_mode="fixed")
        entries = {
            "ppjax.ekf": lambda: ppjax.ekf(params, t, pos, mask, config=fixed, spin=spin),
        }
        if not args.no_extra:
            # The previous default: at 200 Hz its second step has zero length.
            two = ppjax.FilterConfig(spin_mode="fixed", n_substeps=2)
            shipped = ppjax.FilterConfig()
            entries["ppjax.ekf n_substeps=2"] = lambda: ppjax.ekf(params, t, pos, mask, config=two, spin=spin)
            entries[f"ppjax.ekf FilterConfig() ({shipped.spin_mode})"] = lambda: ppjax.ekf(
                params, t, pos, mask, config=shipped, spin=spin
            )
        dyn = _peers.dynamax_ekf(dt, dtype)
        pos_j, spin_j = jnp.asarray(pos), jnp.asarray(spin)
        entries["dynamax EKF (vmap)"] = lambda: dyn(pos_j, spin_j)
        if not args.no_extra:
            dyn_b = _peers.dynamax_ekf(dt, dtype, bounce=True)
            entries["dynamax EKF + ppjax.step_with_bounce"] = lambda: dyn_b(pos_j, spin_j)
        entries["NumPy EKF (vectorised)"] = lambda: _peers.numpy_ekf(pos, spin, dt)

        first, best, outs = {}, {name: np.inf for name in entries}, {}
        for name, fn in entries.items():  # the first call compiles
            start = time.perf_counter()
            outs[name] = C.block(fn())
            first[name] = time.perf_counter() - start
            print(f"  {dname} {name}: first call {first[name]:.2f} s", flush=True)
        cpu = {}
        for _ in range(args.repeats):  # in turns, so that a busy moment hits them all alike
            for name, fn in entries.items():
                c, start = time.process_time(), time.perf_counter()
                C.block(fn())
                wall = time.perf_counter() - start
                if wall < best[name]:
                    best[name], cpu[name] = wall, time.process_time() - c
        fp_n = min(args.filterpy_n, n)
        fp_best, fp_cpu = np.inf, None
        for _ in range(3):
            c, start = time.process_time(), time.perf_counter()
            _peers.filterpy_ekf(pos[:fp_n].astype(np.float64), spin[:fp_n], dt)
            wall = time.perf_counter() - start
            if wall < fp_best:
                fp_best, fp_cpu = wall, time.process_time() - c
        fp_states = _peers.filterpy_ekf(pos[:fp_n].astype(np.float64), spin[:fp_n], dt)

        def states_of(name):
            o = outs[name]
            return o.state if hasattr(o, "state") else o[0]

        ref = np.asarray(states_of("NumPy EKF (vectorised)"), np.float64)
        base = updates / best["ppjax.ekf"]
        for name in entries:
            rate = updates / best[name]
            row = {
                "dtype": dname,
                "filter": name,
                "n": n,
                "length": length,
                "best_s": best[name],
                "cpu_s": cpu[name],
                "updates_per_s": rate,
                "updates_per_cpu_s": updates / cpu[name],
                "ppjax_speedup": base / rate,
                "compile_s": max(first[name] - best[name], 0.0),
                "pos_rmse_mm": 1e3
                * rmse(states_of(name), truth, filtered=getattr(outs[name], "filtered", None)),
                "unfiltered_captures": int((~np.asarray(outs[name].filtered)[:, 3:]).sum())
                if hasattr(outs[name], "filtered")
                else 0,
            }
            if not name.startswith("ppjax"):
                row["max_abs_diff_vs_numpy"] = float(
                    np.max(np.abs(np.asarray(states_of(name), np.float64) - ref))
                )
            results.append(row)
        fp_rate = fp_n * length / fp_best
        results.append(
            {
                "dtype": dname + " (filterpy: float64)",
                "filter": f"filterpy EKF (loop, {fp_n} traj.)",
                "n": fp_n,
                "length": length,
                "best_s": fp_best,
                "cpu_s": fp_cpu,
                "updates_per_s": fp_rate,
                "updates_per_cpu_s": fp_n * length / fp_cpu,
                "ppjax_speedup": base / fp_rate,
                "pos_rmse_mm": 1e3 * rmse(fp_states, truth[:fp_n]),
                "max_abs_diff_vs_numpy": float(np.max(np.abs(fp_states - ref[:fp_n].astype(np.float64)))),
            }
        )
        # Arithmetic per update, and how far the rate is from the measured peak.
        fl = ppjax_flops_per_update(fixed, dtype)
        peer_fl = _flops.count(dyn, pos_j[:1], spin_j[:1])  # one trajectory: T updates
        peak_key = f"numpy_matmul_{dname}"
        for r in results:
            if r["dtype"] == dname and r["filter"] == "ppjax.ekf":
                r["flops_per_update"] = fl["flops"]
                r["other_ops_per_update"] = fl["other"]
                r["gflops"] = fl["flops"] * r["updates_per_s"] / 1e9
                r["gflops_per_cpu_s"] = fl["flops"] * r["updates_per_cpu_s"] / 1e9
                r["fraction_of_peak"] = r["gflops"] / peak[peak_key]
            if r["dtype"] == dname and r["filter"] == "dynamax EKF (vmap)":
                r["flops_per_update"] = peer_fl["flops"] / length
                r["other_ops_per_update"] = peer_fl["other"] / length
                r["gflops"] = r["flops_per_update"] * r["updates_per_s"] / 1e9
                r["gflops_per_cpu_s"] = r["flops_per_update"] * r["updates_per_cpu_s"] / 1e9
                r["fraction_of_peak"] = r["gflops"] / peak[peak_key]
        outs = data = None  # free the memory before the next dtype
    if args.part:
        C.write_json("part", {"peak_gflops": peak, "results": results}, args.out)
        return
    report(results, peak, args)


def report(results, peak, args):
    cols = [
        ("dtype", "dtype", ""),
        ("filter", "filter", ""),
        ("updates_per_s", "updates/s", ",.0f"),
        ("ppjax_speedup", "ppjax.ekf x", ".2f"),
        ("updates_per_cpu_s", "updates/CPU-s", ",.0f"),
        ("compile_s", "compile s", ".1f"),
        ("pos_rmse_mm", "pos RMSE mm", ".2f"),
        ("flops_per_update", "flops/update", ",.0f"),
        ("gflops", "GFLOP/s", ".2f"),
        ("fraction_of_peak", "of peak", ".2%"),
    ]
    print(
        f"\n{args.n} trajectories x {args.length} captures; 'ppjax.ekf x' = ppjax.ekf's rate / the row's rate"
    )
    print(C.table(results, cols))
    backend = jax.default_backend()
    name = "bench_ekf" if backend == "cpu" else f"bench_ekf_{backend}"
    path = C.write_json(name, {"machine": C.machine(), "peak_gflops": peak, "results": results}, args.out)
    print("wrote", path)


if __name__ == "__main__":
    main()
