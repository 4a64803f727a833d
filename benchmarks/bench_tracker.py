"""Question 3: streaming. `Tracker.update` latency per capture, and a new process's start-up, beside a baseline.

Two models, each fed what it was made for:

- `default`: `ppjax.Model()` (one spin prior), plane x = 1.67 m, fed the captures of bench_ekf.py shot after shot
  (`reset()` between shots), `--captures` in all;
- `mpi`: the calibrated launcher model `data/params_mpi.json` (a Gaussian sum over four spin modes, a (4, 3)
  `spin_prior_mean`), plane x = 2.0 m (benchmarks/real_data.py's), fed the recorded MPI trajectories under
  `--data DIR` (mpi_ball_prediction) one after another, repeated up to `--captures`; skipped without the set.

**Latency.** Each latency is the wall time from the call to the moment the fused prediction is on the host
(`update(...)`, whose result is NumPy, then `block_until_ready`): argument conversion, dispatch of the compiled
step and the step itself; beside it the process's CPU time per call (all threads, `time.process_time`: on a
shared machine the wall time includes waiting for a core, the CPU time is what the call itself costs). Rows:
`update` with the garbage collector off (a collection inside a timed call would be Python's, not ppjax's) and
on (as robot code runs it), and the compiled step alone with its inputs on the device (the carries recorded on
the way, replayed three times: every call, and each capture's best of the three, what the step costs whatever
else the machine runs meanwhile). With `--baseline TREE` (a source tree holding ppjax/: a `git worktree` of the
commit before a change) that tree's ppjax is imported beside this checkout's in the same process, and the two
are timed in turns, shot by shot, on the same captures, so that a busy moment of the shared machine hits both
alike; the new rows carry the ratios new / baseline of the median and p99. Each dtype runs twice, in its own
process each: with JAX's CPU defaults, and with `jax.config.update("jax_cpu_enable_async_dispatch", False)`
before the first computation (inline dispatch: the step runs on the calling thread; the setting the README
recommends for robot code).

**Start-up.** Fresh processes (float64, inline dispatch), each: `import jax`, then `import ppjax`,
`enable_compilation_cache(folder)`, the model, `Tracker(model, plane)` and its first `update`; timed from after
`import jax` to the first prediction on the host (wall and CPU), with the process's peak resident memory
(`VmHWM`) and its resident memory after the prediction (`VmRSS`). Cold: an empty cache folder (the step is
traced and compiled, then stored); warm: a later process on that folder (the compiled step is loaded from
it), the median of `--repeats` processes. The baseline tree runs the same, from its own folder
(`PYTHONPATH`). Beside them, `import jax` alone (the floor), and where benchmarks/bench_frozen.py exists, the
frozen predictor's cases from it (unless `--no-frozen`).

    python benchmarks/get_data.py --out DIR     # the recorded sets into DIR, once (docs/data.md)
    python benchmarks/bench_tracker.py --captures 5000 --baseline /tmp/baseline --data DIR
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as C
import numpy as np

ROOT = C.HERE.parent
sys.path.insert(0, str(ROOT))  # this checkout's ppjax, whatever is installed
jax = C.setup_jax(x64=C.wants_x64(sys.argv))
if "--inline-dispatch" in sys.argv:  # before the CPU client exists
    jax.config.update("jax_cpu_enable_async_dispatch", False)
import jax.numpy as jnp  # noqa: E402

import ppjax  # noqa: E402

MPI_MODEL = ROOT / "data" / "params_mpi.json"
MPI_PLANE = np.array([1.0, 0.0, 0.0, 2.0])
MPI_SET = "mpi_ball_prediction"
GOAL_P99_US, GOAL_START_S, GOAL_RSS_MIB = 300.0, 0.5, 400.0
STEP_ROUNDS = 3  # replays of the recorded steps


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


# ------------------------------------------------------------------------------------------------------------
# Latency (one process per dtype and dispatch, both trees in it)


def workloads(args) -> dict:
    """`{model name: (model file or None, plane, shots)}`, each shot a list of `(t, pos)` captures."""
    length = 200
    n_shots = -(-args.captures // length)
    d = C.captures(n_shots, length, dtype=np.float64)
    default = [[(float(d["t"][i, k]), d["pos"][i, k]) for k in range(length)] for i in range(n_shots)]
    out = {"default": (None, d["plane"], default)}
    folder = Path(args.data or "") / MPI_SET
    if args.data and folder.exists():
        traj = ppjax.load_trajectories(folder)
        recorded = [
            [(float(traj.t[i, k]), traj.pos[i, k]) for k in np.flatnonzero(traj.mask[i])]
            for i in range(len(traj))
        ]
        shots, n = [], 0
        while n < args.captures:  # the set again and again, up to --captures
            for shot in recorded:
                shots.append(shot)
                n += len(shot)
        out["mpi"] = (MPI_MODEL, MPI_PLANE, shots)
    else:
        print(f"{folder} is absent: no rows for the MPI model", file=sys.stderr)
    return out


def trees(args) -> dict:
    """`{"new": this checkout's ppjax, "baseline": --baseline's}` (the latter only where given)."""
    out = {"new": ppjax}
    if args.baseline:
        from ab_trees import load  # imports a source tree's ppjax under another name

        out["baseline"] = load("ppjax_baseline", args.baseline)
    return out


def build(pp, model_file, plane, first, dtype):
    start = time.perf_counter()
    model = pp.Model() if model_file is None else pp.load_model(model_file)
    tracker = pp.Tracker(model, plane, dtype=dtype)
    jax.block_until_ready(tracker.update(*first).hit)
    return tracker, time.perf_counter() - start


def time_updates(trackers: dict, shots, captures: int, gc_off: bool) -> dict:
    """Per tree, the wall and CPU time of every `update` over `captures` captures, the trees in turns."""
    lat = {name: ([], []) for name in trackers}
    order = list(trackers)
    n = 0
    if gc_off:
        gc.disable()
    try:
        for i, shot in enumerate(shots):
            shot = shot[: captures - n]
            n += len(shot)
            for name in order[:: 1 if i % 2 == 0 else -1]:
                tracker, (wall, cpu) = trackers[name], lat[name]
                tracker.reset()
                for t, p in shot:
                    c, s = time.process_time(), time.perf_counter()
                    jax.block_until_ready(tracker.update(t, p))
                    wall.append(time.perf_counter() - s)
                    cpu.append(time.process_time() - c)
            if n >= captures:
                break
    finally:
        gc.enable()
    return lat


def time_steps(trackers: dict, shots, dtype) -> dict:
    """Per tree, the compiled step alone on device inputs: the carries of five shots, recorded on the way
    (every shot's clock from 0, as `update` keeps it), replayed `STEP_ROUNDS` times, the trees in turns."""
    recorded = {}
    for name, tracker in trackers.items():
        rows = []
        for shot in shots[:5]:
            tracker.reset()
            t0 = shot[0][0]
            for t, p in shot:
                cap = jnp.asarray([t - t0, *p, 1.0], dtype)
                rows.append((tracker._carry_vec, cap))
                tracker.update(t, p)
        recorded[name] = rows
    lat = {name: ([], []) for name in trackers}
    gc.disable()
    try:
        for r in range(STEP_ROUNDS):
            for name in list(trackers)[:: 1 if r % 2 == 0 else -1]:
                tracker, (wall, cpu) = trackers[name], lat[name]
                for carry, cap in recorded[name]:
                    c, s = time.process_time(), time.perf_counter()
                    jax.block_until_ready(tracker._step(tracker._model, carry, cap))
                    wall.append(time.perf_counter() - s)
                    cpu.append(time.process_time() - c)
    finally:
        gc.enable()
    return lat


def run_part(args) -> list[dict]:
    dname = args.dtypes
    dtype = np.dtype(dname).type
    if args.cache:  # shared by the parts: the second dispatch of a dtype loads the steps the first compiled
        ppjax.enable_compilation_cache(args.cache)
    dispatch = "async (default)" if jax.config.read("jax_cpu_enable_async_dispatch") else "inline"
    pps = trees(args)
    rows = []
    for model_name, (model_file, plane, shots) in workloads(args).items():
        built = {name: build(pp, model_file, plane, shots[0][0], dtype) for name, pp in pps.items()}
        trackers = {name: b[0] for name, b in built.items()}
        steps = time_steps(trackers, shots, dtype)
        # Each capture's best of the rounds: what the step costs on a machine whose other load comes and goes.
        best = {
            name: tuple(np.min(np.reshape(x, (STEP_ROUNDS, -1)), axis=0) for x in v)
            for name, v in steps.items()
        }
        runs = [
            ("Tracker.update, gc off", time_updates(trackers, shots, args.captures, True)),
            ("Tracker.update, gc on", time_updates(trackers, shots, args.captures, False)),
            ("jitted step alone (device inputs)", steps),
            (f"jitted step alone, best of {STEP_ROUNDS} per capture", best),
        ]
        for what, lat in runs:
            for name in pps:
                row = {"dtype": dname, "dispatch": dispatch, "model": model_name, "tree": name, "what": what}
                if what.endswith("gc off"):
                    row["compile_s"] = built[name][1]
                rows.append({**row, **stats(*lat[name])})
    return rows


def with_ratios(rows: list[dict]) -> list[dict]:
    """The new rows with `new / baseline` of the median and p99 (below 1: faster), and the goal's verdict."""
    key = lambda r: (r["dtype"], r["dispatch"], r["model"], r["what"])  # noqa: E731
    base = {key(r): r for r in rows if r["tree"] == "baseline"}
    for r in rows:
        b = base.get(key(r))
        if r["tree"] == "new" and b is not None:
            r["median_vs_baseline"] = r["median_us"] / b["median_us"]
            r["p99_vs_baseline"] = r["p99_us"] / b["p99_us"]
        r["p99_goal_met"] = bool(r["p99_us"] <= GOAL_P99_US)
    return rows


# ------------------------------------------------------------------------------------------------------------
# Start-up (fresh processes)

_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
t_jax, c_jax = time.perf_counter(), time.process_time()
if sys.argv[1] == "jax":  # jax alone: the CPU client, nothing else
    jax.devices()
else:
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    import numpy as np
    import ppjax
    ppjax.enable_compilation_cache(sys.argv[1])
    model = ppjax.load_model(sys.argv[2]) if sys.argv[2] else ppjax.Model()
    t_model = time.perf_counter()
    tracker = ppjax.Tracker(model, json.loads(sys.argv[3]))
    t_tracker = time.perf_counter()
    pred = tracker.update(0.0, np.asarray(json.loads(sys.argv[4])))
    assert isinstance(pred.hit, np.ndarray)  # on the host
t_first = time.perf_counter()
status = open("/proc/self/status").read()
mib = lambda key: int(status.split(key + ":")[1].split()[0]) / 1024
out = {"import_jax_s": t_jax - t0, "first_prediction_s": t_first - t_jax,
       "first_prediction_cpu_s": time.process_time() - c_jax, "peak_rss_mib": mib("VmHWM"), "rss_mib": mib("VmRSS")}
if sys.argv[1] != "jax":
    out.update(model_s=t_model - t_jax, tracker_s=t_tracker - t_model, ppjax=ppjax.__file__)
print(json.dumps(out))
"""


def _child(tree: Path | None, argv: list[str], cwd: str) -> dict:
    """One fresh process of `_CHILD` with `tree`'s ppjax (its own folder first on the path)."""
    env = dict(os.environ, PYTHONPATH=str(tree) if tree else "")
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, *argv], capture_output=True, text=True, cwd=cwd, env=env, timeout=900
    )
    if out.returncode != 0:
        raise RuntimeError(f"start-up child failed:\n{out.stderr[-3000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if tree is not None and not res["ppjax"].startswith(str(tree)):
        raise RuntimeError(f"the child imported {res['ppjax']}, not the tree {tree}")
    return res


def _median_run(runs: list[dict]) -> dict:
    keys = [k for k, v in runs[0].items() if isinstance(v, float)]
    return {**{k: float(np.median([r[k] for r in runs])) for k in keys}, "processes": len(runs)}


def run_startup(args) -> list[dict]:
    """Cold and warm start-up of each tree and model (float64, inline dispatch), and `import jax` alone."""
    roots = {"new": ROOT}
    if args.baseline:
        roots = {"baseline": Path(args.baseline).resolve(), **roots}
    models = {"default": ("", C.PLANE), "mpi": (str(MPI_MODEL), MPI_PLANE)}
    first_pos = [0.0, 0.0, 0.3]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        jax_alone = [_child(None, ["jax"], tmp) for _ in range(args.repeats)]
        rows.append({"tree": "jax alone", "model": "", "cache": "", **_median_run(jax_alone)})
        for model_name, (model_file, plane) in models.items():
            for tree, root in roots.items():
                folder = Path(tmp) / f"cache-{tree}-{model_name}"
                argv = [str(folder), model_file, json.dumps(list(map(float, plane))), json.dumps(first_pos)]
                cold = _child(root, argv, tmp)
                warm = [_child(root, argv, tmp) for _ in range(args.repeats)]
                for cache, runs in (("cold", [cold]), ("warm", warm)):
                    rows.append({"tree": tree, "model": model_name, "cache": cache, **_median_run(runs)})
                print(f"start-up {tree} {model_name}: cold {cold['first_prediction_s']:.2f} s, warm "
                      f"{rows[-1]['first_prediction_s']:.2f} s", flush=True)  # fmt: skip
    base = {(r["model"], r["cache"]): r for r in rows if r["tree"] == "baseline"}
    for r in rows:
        b = base.get((r["model"], r["cache"]))
        if r["tree"] == "new" and b is not None:
            r["first_prediction_vs_baseline"] = r["first_prediction_s"] / b["first_prediction_s"]
            r["peak_rss_vs_baseline"] = r["peak_rss_mib"] / b["peak_rss_mib"]
        if r["cache"] == "warm":
            r["start_goal_met"] = bool(r["first_prediction_s"] <= GOAL_START_S)
            r["rss_goal_met"] = bool(r["peak_rss_mib"] <= GOAL_RSS_MIB)
    return rows


def run_frozen(args) -> list[dict]:
    """The frozen predictor's start-up cases, from benchmarks/bench_frozen.py where it exists."""
    script = C.HERE / "bench_frozen.py"
    if not args.frozen or not script.exists():
        return []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "frozen.json"
        cmd = [sys.executable, str(script), "--repeats", str(args.repeats), "--out", str(out)]
        subprocess.run(cmd, check=True, cwd=C.HERE)
        return json.loads(out.read_text())["results"]


# ------------------------------------------------------------------------------------------------------------

LATENCY_COLS = [
    ("dtype", "dtype", ""),
    ("dispatch", "dispatch", ""),
    ("model", "model", ""),
    ("tree", "tree", ""),
    ("what", "what", ""),
    ("median_us", "median us", ".0f"),
    ("p99_us", "p99 us", ".0f"),
    ("max_us", "max us", ".0f"),
    ("cpu_median_us", "CPU median us", ".0f"),
    ("cpu_p99_us", "CPU p99 us", ".0f"),
    ("median_vs_baseline", "median new/base", ".2f"),
    ("p99_vs_baseline", "p99 new/base", ".2f"),
    ("compile_s", "build s", ".1f"),
]
STARTUP_COLS = [
    ("model", "model", ""),
    ("tree", "tree", ""),
    ("cache", "cache", ""),
    ("first_prediction_s", "first prediction s", ".2f"),
    ("first_prediction_cpu_s", "CPU s", ".2f"),
    ("tracker_s", "of it Tracker() s", ".2f"),
    ("peak_rss_mib", "peak RSS MiB", ".0f"),
    ("rss_mib", "RSS after MiB", ".0f"),
    ("first_prediction_vs_baseline", "time new/base", ".2f"),
    ("peak_rss_vs_baseline", "peak RSS new/base", ".2f"),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--captures", type=int, default=5000, help="per model, tree and row")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--baseline", help="a source tree holding ppjax/ to time beside this checkout")
    ap.add_argument(
        "--data",
        default=os.environ.get("PPJAX_DATA"),
        help="folder of the recorded sets, as benchmarks/get_data.py writes it (default: $PPJAX_DATA); "
        "without it, no rows for the MPI model",
    )
    ap.add_argument("--repeats", type=int, default=3, help="fresh processes per warm start-up case")
    ap.add_argument("--no-startup", dest="startup", action="store_false", help="latency only")
    ap.add_argument(
        "--no-frozen", dest="frozen", action="store_false", help="without bench_frozen.py's cases"
    )
    ap.add_argument("--out")
    ap.add_argument("--part", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--inline-dispatch", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cache", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.part:
        C.write_json("part", {"results": run_part(args)}, args.out)
        return
    load = {"before": os.getloadavg()}
    argv = C.strip_args(sys.argv[1:], ("--dtypes", "--out"))
    with tempfile.TemporaryDirectory() as cache:
        results = [
            r
            for dname in args.dtypes.split(",")
            for extra in ([], ["--inline-dispatch"])
            for p in C.run_per_dtype(__file__, [*argv, *extra, "--cache", cache], [dname])
            for r in p["results"]
        ]
    results = with_ratios(results)
    print(f"\n{args.captures} captures per model and tree, one Tracker each, reset between shots")
    print(C.table(results, LATENCY_COLS))
    goals = {"p99_us": GOAL_P99_US, "first_prediction_s": GOAL_START_S, "peak_rss_mib": GOAL_RSS_MIB}
    payload = {"machine": C.machine(), "goals": goals, "results": results}
    if args.startup:
        payload["startup"] = run_startup(args)
        print("\nStart-up: after `import jax` to the first prediction (float64, inline dispatch)")
        print(C.table(payload["startup"], STARTUP_COLS))
        payload["frozen"] = run_frozen(args)
    load["after"] = os.getloadavg()
    payload["load_average"] = load  # of the shared machine, before and after (1, 5, 15 minutes)
    backend = jax.default_backend()
    name = "bench_tracker" if backend == "cpu" else f"bench_tracker_{backend}"
    print("wrote", C.write_json(name, payload, args.out))


if __name__ == "__main__":
    main()
