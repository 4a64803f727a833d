"""`Tracker.update` latency in one short run, for before/after comparisons across commits on a noisy machine.

The loop of bench_tracker.py (float64, gc off, 9 shots of 200 captures after one of warm-up), printing one line,
so that two trees can be alternated in fresh processes within minutes of each other:

    git worktree add /tmp/before <commit>
    for i in 1 2; do for m in async inline; do
        (cd /tmp && PYTHONPATH=/tmp/before python /path/to/benchmarks/tracker_ab.py $m)
        (cd /tmp && python /path/to/benchmarks/tracker_ab.py $m)
    done; done

(Run from outside the checkout, so that `PYTHONPATH` decides which ppjax is imported; the line names it.)
`inline` sets `jax_cpu_enable_async_dispatch` to False first, as the README recommends for robot code.
"""

import gc
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(1, str(Path(__file__).resolve().parent))
import _common as C  # noqa: E402

jax = C.setup_jax(True)
if "inline" in sys.argv[1:]:
    jax.config.update("jax_cpu_enable_async_dispatch", False)
import ppjax  # noqa: E402


def main():
    d = C.captures(10, 200)
    tracker = ppjax.Tracker(ppjax.BallParams(), d["plane"])
    for k in range(200):  # compile and warm up
        tracker.update(float(d["t"][0, k]), d["pos"][0, k])
    lat = []
    gc.disable()
    for i in range(1, 10):
        tracker.reset()
        for k in range(200):
            start = time.perf_counter()
            tracker.update(float(d["t"][i, k]), d["pos"][i, k])
            lat.append(time.perf_counter() - start)
    us = 1e6 * np.asarray(lat)
    mode = "inline" if "inline" in sys.argv[1:] else "async (default)"
    print(
        f"{ppjax.__file__} dispatch {mode}: median {np.median(us):.0f} p90 {np.percentile(us, 90):.0f} "
        f"p99 {np.percentile(us, 99):.0f} us ({us.size} captures)"
    )


if __name__ == "__main__":
    main()
