"""Soak: a million captures through one `Tracker`, as a robot's loop would feed it for hours.

The balls of a trajectory set (default: the shipped synthetic set, fresh 2 mm noise on its truth at every pass)
follow one another on one clock (from a Unix-like origin, 0.3 s between balls), through one Tracker, with
`reset()` between balls, camera drop-outs (`--drop-prob`: half `present=False`, half NaN positions) and, in a
fraction `--fault-prob` of the balls, one fault: frames delivered twice, a 1 m outlier, the clock jumping back
1 s or forward 0.5 s mid-flight, or no `reset()` before the ball (the tracker's own restart must find it).

Reported per window of `--window` captures: the latency of `update` (p50, p99, max; wall time of the call,
whose result is on the host), to show it does not drift; the process's resident memory (VmRSS) over the run,
to show it does not grow; and over the whole run, the count of valid predictions with a non-finite hit or
covariance and of filtered states that are not finite (both must be 0), the statuses and the faults.

    python benchmarks/soak_tracker.py                            # 1e6 captures, float64
    python benchmarks/soak_tracker.py --captures 10000 --window 1000 --out /tmp/soak.json
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from pathlib import Path

import _common as C
import numpy as np

DEFAULT_DATA = C.HERE.parent / "data" / "synthetic_200hz.npz"
FAULTS = ("repeat", "outlier", "clock_back", "long_gap", "no_reset")
ORIGIN_S = 1.7e9  # a Unix-like clock
BETWEEN_S = 0.3  # between one ball's last capture and the next one's first


def rss_mib() -> float:
    """This process's resident memory now [MiB] (Linux; NaN elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def load_balls(path) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """Each trajectory's present captures as `(t, positions, whether they are the truth)`: the true positions
    where the set has them (fresh noise is added at each pass), else the recorded ones."""
    import ppjax

    d = ppjax.load_trajectories(path)
    balls = []
    for i in range(len(d)):
        k = np.flatnonzero(d.mask[i])
        if k.size:
            truth = d.true_state is not None
            balls.append((d.t[i, k], (d.true_state[i, k, :3] if truth else d.pos[i, k]), truth))
    if not balls:
        raise SystemExit(f"{path}: no captures")
    return balls


def ball_stream(ball, rng, origin: float, *, drop_prob: float, fault_prob: float, noise_m: float):
    """One ball's captures with its faults: `(t, pos, present, fault or None)`, `t` on the shared clock."""
    t, pos, truth = ball
    t = t - t[0] + origin
    pos = pos + rng.normal(0.0, noise_m, pos.shape) if truth else pos.copy()
    n = len(t)
    fault = str(rng.choice(FAULTS)) if rng.random() < fault_prob else None
    k = int(rng.integers(n // 4, max(n // 4 + 1, 3 * n // 4)))
    if fault == "repeat":
        idx = np.sort(np.r_[np.arange(n), rng.choice(n, size=min(5, n), replace=False)])
        t, pos = t[idx], pos[idx]
    elif fault == "outlier":
        v = rng.normal(size=3)
        pos[k] += v / np.linalg.norm(v)
    elif fault == "clock_back":
        t[k:] -= 1.0
    elif fault == "long_gap":
        t[k:] += 0.5
    n = len(t)
    missing = rng.random(n) < drop_prob
    nan = missing & (rng.random(n) < 0.5)
    pos[nan] = np.nan
    return t, pos, ~(missing & ~nan), fault


def soak(
    tracker, balls, n_captures: int, *, window: int, drop_prob=0.05, fault_prob=0.2, noise_m=0.002, seed=0
):
    """Feed `n_captures` captures of `balls` (cycled) through `tracker`; what the module docstring reports."""
    rng = np.random.default_rng(seed)
    lat = np.empty(n_captures)
    rss = [(0, rss_mib())]
    rss_every = max(1, min(window, 10_000))
    bad_valid = bad_state = n_valid = 0
    statuses, faults = Counter(), Counter()
    origin, i, ball_no = ORIGIN_S, 0, 0
    while i < n_captures:
        t, pos, present, fault = ball_stream(
            balls[ball_no % len(balls)],
            rng,
            origin,
            drop_prob=drop_prob,
            fault_prob=fault_prob,
            noise_m=noise_m,
        )
        faults[fault or "none"] += 1
        if fault != "no_reset":
            tracker.reset()
        for tk, zk, mk in zip(t, pos, present):
            if i == n_captures:
                break
            start = time.perf_counter()
            pred = tracker.update(tk, zk, present=bool(mk))
            lat[i] = time.perf_counter() - start
            if pred.valid:
                n_valid += 1
                bad_valid += not (np.isfinite(pred.hit).all() and np.isfinite(pred.hit_cov).all())
            if pred.step.filtered:
                bad_state += not np.isfinite(np.asarray(pred.step.state)).all()
            i += 1
            if i % rss_every == 0:
                rss.append((i, rss_mib()))
        statuses[tracker.status] += 1
        origin = float(np.max(t)) + BETWEEN_S
        ball_no += 1
    return _summary(lat, rss, window, bad_valid, bad_state, n_valid, statuses, faults, ball_no)


def _summary(lat, rss, window, bad_valid, bad_state, n_valid, statuses, faults, balls) -> dict:
    us = 1e6 * lat
    windows = []
    for w, start in enumerate(range(0, len(us), window)):
        part = us[start : start + window]
        at = [m for c, m in rss if c <= start + len(part)][-1]
        windows.append(
            {
                "window": w,
                "captures": f"{start}-{start + len(part)}",
                "p50_us": float(np.median(part)),
                "p99_us": float(np.percentile(part, 99)),
                "max_us": float(part.max()),
                "rss_mib": at,
            }
        )
    after_first = [m for c, m in rss if c >= min(window, len(us))]
    return {
        "captures": len(us),
        "balls": balls,
        "valid_predictions": n_valid,
        "nonfinite_valid_outputs": bad_valid,
        "nonfinite_filtered_states": bad_state,
        "statuses": dict(statuses),
        "faults": dict(faults),
        "p50_last_over_first_window": windows[-1]["p50_us"] / windows[0]["p50_us"],
        "p99_last_over_first_window": windows[-1]["p99_us"] / windows[0]["p99_us"],
        "rss_start_mib": rss[0][1],
        "rss_growth_after_first_window_mib": after_first[-1] - after_first[0] if after_first else 0.0,
        "rss_mib": rss,
        "windows": windows,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--captures", type=int, default=1_000_000)
    ap.add_argument("--window", type=int, default=100_000)
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--data", default=str(DEFAULT_DATA), help="trajectory set (NPZ, CSV or folder)")
    ap.add_argument("--drop-prob", type=float, default=0.05)
    ap.add_argument("--fault-prob", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--inline-dispatch", action="store_true", help="jax_cpu_enable_async_dispatch off (robot setting)"
    )
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    jax = C.setup_jax(x64=args.dtype == "float64")
    if args.inline_dispatch:  # before the CPU client exists
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    import ppjax

    balls = load_balls(args.data)
    start = time.perf_counter()
    tracker = ppjax.Tracker(ppjax.Model(), C.PLANE, dtype=np.dtype(args.dtype).type)
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    out = soak(
        tracker,
        balls,
        args.captures,
        window=args.window,
        drop_prob=args.drop_prob,
        fault_prob=args.fault_prob,
        seed=args.seed,
    )
    out.update(build_s=build_s, run_s=time.perf_counter() - start, dtype=args.dtype)
    out["dispatch"] = "async (default)" if jax.config.read("jax_cpu_enable_async_dispatch") else "inline"
    cols = [
        ("window", "window", ""),
        ("captures", "captures", ""),
        ("p50_us", "p50 us", ".0f"),
        ("p99_us", "p99 us", ".0f"),
        ("max_us", "max us", ".0f"),
        ("rss_mib", "RSS MiB", ".1f"),
    ]
    print(C.table(out["windows"], cols))
    keys = ("captures", "balls", "valid_predictions", "nonfinite_valid_outputs", "nonfinite_filtered_states")
    print({k: out[k] for k in keys}, "statuses", out["statuses"], "faults", out["faults"])
    print(
        f"p50 last/first window {out['p50_last_over_first_window']:.2f}, RSS growth after the first window "
        f"{out['rss_growth_after_first_window_mib']:.1f} MiB, {out['run_s']:.0f} s"
    )
    print("wrote", C.write_json("soak_tracker", {"machine": C.machine(), **out}, args.out))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
