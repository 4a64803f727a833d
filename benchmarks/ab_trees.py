"""Before/after of two ppjax source trees in one process, the two alternating, for a machine whose speed drifts.

On this project's shared VM the speed moves by 2-3x within an hour, so timings from separate processes (even
alternated) can show a 15% change that is not there. This tool imports both trees' `ppjax` under two names
(`importlib`, each package's relative imports resolve within its own tree) and times them in turns on the same
inputs: batched calls round by round, Tracker steps shot by shot, swapping the order every round.

    git worktree add /tmp/before <commit>
    python benchmarks/ab_trees.py /tmp/before . ekf --dtype float64     # ppjax.ekf, 4,096 x 200
    python benchmarks/ab_trees.py /tmp/before . track --dtype float32   # ppjax.track, 1,024 x 200
    python benchmarks/ab_trees.py /tmp/before . step                    # the Tracker's jitted step alone
    python benchmarks/ab_trees.py /tmp/before . update                  # Tracker.update, inline dispatch

It prints each tree's best and median and the ratios (after / before: above 1 is faster). Run it again with the
two trees swapped to see the order's own effect. The Tracker modes run float64 with inline dispatch
(`jax_cpu_enable_async_dispatch` off, as the README recommends for robot code) and gc off.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(1, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402


def load(name: str, root: str):
    """The `ppjax` package of the source tree `root`, imported as `name`."""
    pkg = Path(root).resolve() / "ppjax"
    spec = importlib.util.spec_from_file_location(
        name, pkg / "__init__.py", submodule_search_locations=[str(pkg)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def batched(pp, what: str, data: dict):
    params = pp.BallParams()
    if what == "ekf":
        config = pp.FilterConfig(spin_mode="fixed")  # bench_ekf's headline row
        return lambda: pp.ekf(params, data["t"], data["pos"], data["mask"], config=config, spin=data["spin"])
    return lambda: pp.track(
        params, data["t"], data["pos"], data["mask"], plane=data["plane"], spin=data["spin"]
    )


def time_batched(trees, what, n, rounds, dtype, jax) -> dict:
    data = C.captures(n, 200, dtype=np.dtype(dtype).type)
    calls = {name: batched(pp, what, data) for name, pp in trees.items()}
    for call in calls.values():  # compile
        jax.block_until_ready(call())
    times = {name: [] for name in calls}
    for r in range(rounds):
        for name in list(calls)[:: 1 if r % 2 == 0 else -1]:
            start = time.perf_counter()
            jax.block_until_ready(calls[name]())
            times[name].append(time.perf_counter() - start)
    return {name: n * 200 / np.asarray(t) for name, t in times.items()}  # captures/s per round


def time_tracker(trees, what, shots, jax) -> dict:
    data = C.captures(shots + 1, 200)
    trackers = {name: pp.Tracker(pp.BallParams(), data["plane"]) for name, pp in trees.items()}
    # The step alone is fed the carries of one shot's updates, recorded on the way (device inputs, no Python).
    recorded = {name: [] for name in trackers}
    for name, tracker in trackers.items():
        for k in range(200):
            cap = np.array([data["t"][0, k] - data["t"][0, 0], *data["pos"][0, k], 1.0])
            recorded[name].append((tracker._carry_vec, cap))
            tracker.update(float(data["t"][0, k]), data["pos"][0, k])  # compile and warm up
    lat = {name: [] for name in trackers}
    gc.disable()
    for i in range(1, shots + 1):
        for name in list(trackers)[:: 1 if i % 2 else -1]:
            tracker = trackers[name]
            if what == "step":
                for carry, cap in recorded[name]:
                    start = time.perf_counter()
                    jax.block_until_ready(tracker._step(tracker._model, carry, cap))
                    lat[name].append(time.perf_counter() - start)
            else:
                tracker.reset()
                for k in range(200):
                    start = time.perf_counter()
                    tracker.update(float(data["t"][i, k]), data["pos"][i, k])
                    lat[name].append(time.perf_counter() - start)
    gc.enable()
    return {name: 1e6 * np.asarray(v) for name, v in lat.items()}  # us per call


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("before", help="source tree (a checkout or git worktree) holding ppjax/")
    ap.add_argument("after", help="the other source tree")
    ap.add_argument("what", choices=["ekf", "track", "step", "update"])
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"], help="ekf / track only")
    ap.add_argument("--n", type=int, help="trajectories (default: ekf 4,096, track 1,024)")
    ap.add_argument("--rounds", type=int, default=6, help="ekf / track: calls per tree")
    ap.add_argument("--shots", type=int, default=10, help="step / update: shots of 200 captures per tree")
    args = ap.parse_args()
    tracker = args.what in ("step", "update")
    jax = C.setup_jax(x64=tracker or args.dtype == "float64")
    if tracker:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    trees = {"before": load("ppjax_before", args.before), "after": load("ppjax_after", args.after)}
    print("machine:", C.machine())
    if tracker:
        lat = time_tracker(trees, args.what, args.shots, jax)
        for name, us in lat.items():
            print(
                f"{name:6s} {args.what}: median {np.median(us):.0f} p90 {np.percentile(us, 90):.0f} "
                f"p99 {np.percentile(us, 99):.0f} us ({us.size} calls)"
            )
        ratio = np.median(lat["before"]) / np.median(lat["after"])
        print(f"after / before (speed, by the median): {ratio:.3f}")
    else:
        n = args.n or (4096 if args.what == "ekf" else 1024)
        rates = time_batched(trees, args.what, n, args.rounds, args.dtype, jax)
        for name, r in rates.items():
            print(
                f"{name:6s} {args.what} {args.dtype}: best {r.max():,.0f} median {np.median(r):,.0f} captures/s"
            )
        best = rates["after"].max() / rates["before"].max()
        median = np.median(rates["after"]) / np.median(rates["before"])
        print(f"after / before (speed): best {best:.3f}, median {median:.3f}")


if __name__ == "__main__":
    main()
