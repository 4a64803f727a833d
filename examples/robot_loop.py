"""A robot's loop around ppjax's streaming `Tracker`: captures in, a committed hitting point out.

A recorded or simulated set is replayed at its capture times, as cameras would deliver them: as fast as
possible (default), or in real time (`--realtime`: the loop sleeps until each capture's time). With
`--streams N`, the balls are dealt to N streams (N cameras, or N robots), interleaved on one clock; each stream
has its own `Tracker`, and plays its balls one after another, `--between` seconds apart.

What the loop does with each prediction is what robot code must do:

- **Commit** to a hit (start the swing) once the prediction is `valid`, comes from a capture the filter used
  (`step.accepted`: not a gated or a missing one), the hitting point's standard deviation along the plane (from
  `hit_cov`) is below `--max-std`, and the time to go, `hit[3] - t_now`, is above `--min-time-to-go` (the
  arm's reaction time). Never on an invalid prediction, nor on a stale one (time to go <= 0: the ball has
  passed the plane, or the track has ended).
- **Reset** the Tracker once the ball is done (its committed or last valid hit time has passed), so the next
  capture starts a new ball; and notice a new ball the Tracker found itself (it restarts its track on a long
  gap, a clock that jumped back, or `max_rejects` gated captures in a row: `step.filtered` falls): whatever
  was committed to before belongs to another ball.
- **Camera drop-outs** (`--drop-prob`): a missing capture is passed on, as `present=False` or as a NaN
  position (every other one here): the Tracker predicts across it.

It prints the latency of `update` (p50, p99, max), how many balls were committed to, and the committed hits'
errors against the set's truth (`true_hit` of a synthetic set; for a recorded one, the crossing of the plane
interpolated between the two captures around it, `ppjax.crossing_from_captures`).

    python examples/robot_loop.py                                   # data/synthetic_200hz.npz, defaults
    python examples/robot_loop.py --streams 2 --drop-prob 0.1 --realtime --balls 10
    python examples/robot_loop.py --data DIR/mpi_ball_prediction --model data/params_mpi.json \\
        --plane 1 0 0 2.0                                           # DIR: benchmarks/get_data.py --out DIR
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import ppjax

DEFAULT_DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_200hz.npz"
PAST_S = 0.05  # [s] a ball is over this long after its hit time


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DEFAULT_DATA), help="an NPZ, a CSV, or a folder of CSVs")
    ap.add_argument("--model", help="model file (ppjax.load_model); default: ppjax.Model()")
    ap.add_argument("--plane", type=float, nargs=4, help="nx ny nz d (default: the set's)")
    ap.add_argument("--balls", type=int, help="replay only the first BALLS balls")
    ap.add_argument("--streams", type=int, default=1, help="cameras / robots, one Tracker each")
    ap.add_argument("--between", type=float, default=0.5, help="[s] between two balls of a stream")
    ap.add_argument("--realtime", action="store_true", help="sleep until each capture's time")
    ap.add_argument("--drop-prob", type=float, default=0.0, help="probability that a capture is missing")
    ap.add_argument("--max-std", type=float, default=0.02, help="[m] commit below this std along the plane")
    ap.add_argument(
        "--min-time-to-go", type=float, default=0.1, help="[s] commit only this long before the hit"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dtype", choices=("float64", "float32"), help="default: float64 where x64 is on")
    args = ap.parse_args(argv)
    if args.streams < 1:
        ap.error("--streams must be at least 1")
    if not 0.0 <= args.drop_prob < 1.0:
        ap.error("--drop-prob must be in [0, 1)")
    return args


def load_set(args):
    """The balls to replay, the plane, and each ball's reference crossing (N, 4) (NaN where it has none)."""
    traj = ppjax.load_trajectories(args.data)
    if args.balls is not None:
        traj = traj.select(np.arange(min(args.balls, len(traj))))
    if args.plane is not None:
        plane = np.asarray(args.plane, float)
    elif traj.plane is not None and np.ndim(traj.plane) == 1:
        plane = traj.plane
    else:
        raise SystemExit(f"{args.data}: no single hitting plane in the set; give --plane nx ny nz d")
    plane = np.r_[plane[:3] / np.linalg.norm(plane[:3]), plane[3] / np.linalg.norm(plane[:3])]
    if traj.true_hit is not None:
        truth = traj.true_hit
    else:
        truth = ppjax.crossing_from_captures(traj.t, traj.pos, traj.mask, plane)[0]
    return traj, plane, truth


def schedule(traj, truth, n_streams: int, between: float):
    """Every capture of every ball, in time order: `(t, stream, ball, k)` rows; each stream plays its balls one
    after another on the shared clock (stream s starts s ms late, so that the streams interleave). Also the
    reference crossing of each ball on that clock."""
    rows, truth_on_clock = [], np.full((len(traj), 4), np.nan)
    start = [0.001 * s for s in range(n_streams)]
    for ball in range(len(traj)):
        s = ball % n_streams
        k = np.flatnonzero(traj.mask[ball])
        if k.size == 0:
            continue
        t = traj.t[ball, k] - traj.t[ball, k[0]] + start[s]
        truth_on_clock[ball] = truth[ball] + [0, 0, 0, start[s] - traj.t[ball, k[0]]]
        rows.extend((tk, s, ball, kk) for tk, kk in zip(t, k))
        start[s] = t[-1] + between
    rows.sort()
    return rows, truth_on_clock


def plane_std(pred) -> float:
    """The largest standard deviation [m] of the hitting point (it lies on the plane: rank 2 along it)."""
    return float(np.sqrt(max(np.linalg.eigvalsh(np.asarray(pred.hit_cov)[:3, :3])[-1], 0.0)))


def should_commit(pred, t_now: float, *, max_std: float, min_time_to_go: float) -> bool:
    """Whether to commit to this prediction (see the module docstring): valid, from a capture the filter used,
    precise enough, and far enough ahead."""
    if not bool(pred.valid) or not bool(pred.step.accepted):
        return False
    time_to_go = float(pred.hit[3]) - t_now
    return time_to_go > max(min_time_to_go, 0.0) and plane_std(pred) <= max_std


class Stream:
    """One camera's (or robot's) Tracker and what it has decided about the current ball."""

    def __init__(self, model, plane, dtype):
        self.tracker = ppjax.Tracker(model, plane, dtype=dtype)
        self.filtered = False
        self.committed = None  # (hit, t_commit, std, ball) once committed
        self.done_at = None  # the hit time after which the ball is over

    def new_ball(self):
        self.committed, self.done_at = None, None


def run(args, traj, plane, truth):
    """Replay the set; every commit as a dict, and the latencies of `update` [s]."""
    model = ppjax.load_model(args.model) if args.model else ppjax.Model()
    dtype = None if args.dtype is None else np.dtype(args.dtype).type
    streams = [Stream(model, plane, dtype) for _ in range(args.streams)]
    rows, truth_on_clock = schedule(traj, truth, args.streams, args.between)
    rng = np.random.default_rng(args.seed)
    commits, latency = [], []
    wall0 = time.perf_counter()
    for i, (t, s, ball, k) in enumerate(rows):
        st = streams[s]
        if st.done_at is not None and t > st.done_at + PAST_S:  # the ball is past the plane: the next is new
            st.tracker.reset()
            st.new_ball()
        pos, present = traj.pos[ball, k], True
        if rng.random() < args.drop_prob:  # a camera drop-out: say so, or send no position
            present, pos = (False, pos) if i % 2 else (True, np.full(3, np.nan))
        if args.realtime:
            time.sleep(max(0.0, t - (time.perf_counter() - wall0)))
        start = time.perf_counter()
        pred = st.tracker.update(t, pos, present=present)
        latency.append(time.perf_counter() - start)
        filtered = bool(pred.step.filtered)
        if st.filtered and not filtered:  # the tracker restarted its track: a new ball (or the old one lost)
            st.new_ball()
        st.filtered = filtered
        if bool(pred.valid) and st.committed is None:
            st.done_at = float(pred.hit[3])
        if st.committed is None and should_commit(
            pred, t, max_std=args.max_std, min_time_to_go=args.min_time_to_go
        ):
            st.committed = (pred.hit.copy(), t, plane_std(pred), ball)
            st.done_at = float(pred.hit[3])
            commits.append(_commit_record(pred, t, ball, s, truth_on_clock[ball]))
    return commits, np.asarray(latency)


def _commit_record(pred, t_now, ball, stream, truth) -> dict:
    hit = np.asarray(pred.hit, float)
    return {
        "ball": int(ball),
        "stream": int(stream),
        "t": float(t_now),
        "hit": hit,
        "valid": bool(pred.valid),
        "time_to_go": float(hit[3] - t_now),
        "std": plane_std(pred),
        "error_m": float(np.linalg.norm(hit[:3] - truth[:3])),  # NaN where the ball has no reference
        "error_t": float(hit[3] - truth[3]),
    }


def summary(commits, latency, n_balls) -> dict:
    us = 1e6 * latency
    err = np.array([c["error_m"] for c in commits])
    err_t = np.abs([c["error_t"] for c in commits])
    ok = np.isfinite(err)
    return {
        "captures": int(us.size),
        "latency_us": {
            "p50": float(np.median(us)),
            "p99": float(np.percentile(us, 99)),
            "max": float(us.max()),
        },
        "balls": n_balls,
        "committed": len({c["ball"] for c in commits}),
        "commits": commits,
        "error_m_median": float(np.median(err[ok])) if ok.any() else float("nan"),
        "error_m_max": float(err[ok].max()) if ok.any() else float("nan"),
        "error_t_median": float(np.median(err_t[ok])) if ok.any() else float("nan"),
        "time_to_go_median": float(np.median([c["time_to_go"] for c in commits]))
        if commits
        else float("nan"),
    }


def main(argv=None) -> dict:
    args = parse_args(argv)
    traj, plane, truth = load_set(args)
    commits, latency = run(args, traj, plane, truth)
    out = summary(commits, latency, len(traj))
    lat = out["latency_us"]
    print(f"{out['captures']} captures, {args.streams} stream(s): update p50 {lat['p50']:.0f} us, ", end="")
    print(f"p99 {lat['p99']:.0f} us, max {lat['max']:.0f} us")
    print(
        f"committed to {out['committed']} of {out['balls']} balls, a median {out['time_to_go_median']:.3f} s ahead"
    )
    print(
        f"committed hit error: median {1e3 * out['error_m_median']:.1f} mm, max {1e3 * out['error_m_max']:.1f} mm,"
        f" time median {1e3 * out['error_t_median']:.1f} ms"
    )
    return out


if __name__ == "__main__":
    # Application-wide settings, before the first JAX computation: the step then runs on this thread rather than
    # on a worker thread that `update` waits for (the lowest latency on a CPU), and compiled programs are kept on
    # disk, so the next start loads the Tracker's step instead of compiling it.
    import jax

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    ppjax.enable_compilation_cache()
    main(sys.argv[1:])
