"""Where Part A's time goes: `ppjax.ekf`'s batched step (fixed spin, as in bench_ekf.py) with parts of the
per-capture step replaced by trivial stand-ins, timed in turns in one process.

Rows: the full step; without the least-squares initialisation (computed every capture, used at a start); without
the measurement update; without the propagation; without both. What is left in the last row is the step's
bookkeeping (gating, restarts, the initialisation buffer, the outputs per capture), not the filter's arithmetic.
Not a peer comparison: a profile for whoever optimises the step next.

    python tools/ekf_ablation.py --n 2048
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))  # the benchmarks' captures
import _common as C  # noqa: E402

jax = C.setup_jax(True)
import jax.numpy as jnp  # noqa: E402

import ppjax  # noqa: E402
import ppjax._run.batch as T  # noqa: E402


def _no_update(config, x, cov, z, use, branch=False):
    zero = jnp.zeros((), x.dtype)
    return x, cov, use, zero, zero, jnp.zeros((3, 3), x.dtype), zero


def _no_predict(config, params, x, cov, dt, branch=False):
    return x, cov, jnp.zeros((), bool)


def _no_init(config, params, t, points, spin, spin_cov):
    return jnp.concatenate([points[-1], jnp.zeros(3, points.dtype), spin]), 1e-4 * jnp.eye(
        9, dtype=points.dtype
    )


VARIANTS = {
    "full step": {},
    "no initialisation": {"initial_state": _no_init},
    "no update": {"update": _no_update},
    "no propagation": {"predict": _no_predict},
    "no propagation, no update": {"predict": _no_predict, "update": _no_update},
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=2048)
    ap.add_argument("--length", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    d = C.captures(args.n, args.length)
    cfg = ppjax.FilterConfig(spin_mode="fixed").astype(jnp.float64)
    params = ppjax.BallParams().astype(jnp.float64)
    plane = jnp.broadcast_to(jnp.asarray(C.PLANE, jnp.float64), (args.n, 4))
    inputs = tuple(jnp.asarray(d[k]) for k in ("spin", "t", "pos", "mask"))
    originals = {name: getattr(T, name) for name in ("initial_state", "update", "predict")}
    fns = {}
    for label, patch in VARIANTS.items():  # each variant traced with its stand-ins, then the originals back
        for name, fn in {**originals, **patch}.items():
            setattr(T, name, fn)
        # The function under `_run_batch`'s jit: through the jitted one, every variant would get the first
        # variant's cached trace (same static arguments), i.e. the same program five times.
        f = jax.jit(lambda w, t, p, m: T._run_batch.__wrapped__(cfg, params, plane, w, t, p, m, False))
        jax.block_until_ready(f(*inputs))
        fns[label] = f
    for name, fn in originals.items():
        setattr(T, name, fn)
    best = {label: float("inf") for label in fns}
    for _ in range(args.repeats):
        for label, f in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(f(*inputs))
            best[label] = min(best[label], time.perf_counter() - start)
    updates = args.n * args.length
    rows = [
        {"variant": k, "us_per_update": 1e6 * v / updates, "updates_per_s": updates / v}
        for k, v in best.items()
    ]
    print(f"\n{args.n} x {args.length} float64, spin fixed; best of {args.repeats}")
    print(
        C.table(
            rows,
            [
                ("variant", "variant", ""),
                ("us_per_update", "us/update", ".3f"),
                ("updates_per_s", "updates/s", ",.0f"),
            ],
        )
    )


if __name__ == "__main__":
    main()
