"""Where the streaming Tracker's time goes: its step by parts, the spin modes' weights, its compiled program.

Three probes, on the calibrated four-mode MPI model (`data/params_mpi.json`) fed the recorded MPI trajectories
under `--data` (plane x = 2.0 m), float64, inline dispatch:

- `variants`: the compiled step alone on the carries of `--shots` recorded shots (device inputs), each capture
  timed `--rounds` times, its best kept (the step's cost, whatever else the shared machine runs); the variants
  in turns: the step as it is; Part A alone (`filter_step._raw_hit` replaced by "no prediction"); without Part B's
  covariance sweep (`_hitting._hit_covariance` replaced by zeros); one spin mode (the first mode's mean alone),
  with and without Part B; the default model's step on the same captures.
- `weights`: over every capture of the set, how many of the four modes hold a posterior weight of at least
  `eps` (the modes a pruning rule "leave out modes below eps" would keep), over all captures and over those
  with a valid prediction.
- `program`: the compiled step of each model: its HLO instructions after XLA's optimisation (as the stored
  program holds them), their share by the ppjax function that made them (from the instructions' stack
  frames, a function counting every instruction below it), the serialized size, and the time and memory to
  load it (`deserialize_and_load`, what a new process does with a warm cache), each in a fresh process.

    python benchmarks/get_data.py --out DIR     # the recorded sets into DIR, once (docs/data.md)
    python tools/tracker_profile.py --data DIR
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import gc
import json
import os
import pickle
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# `--tree PATH`: the ppjax of another source tree (a git worktree of an earlier commit), else this checkout's.
TREE = Path(sys.argv[sys.argv.index("--tree") + 1]).resolve() if "--tree" in sys.argv else ROOT
sys.path.insert(0, str(TREE))
sys.path.insert(1, str(ROOT / "benchmarks"))
import _common as C  # noqa: E402

jax = C.setup_jax(x64=True)
jax.config.update("jax_cpu_enable_async_dispatch", False)
import jax.numpy as jnp  # noqa: E402

import ppjax  # noqa: E402
from ppjax._model import hitting as _hitting  # noqa: E402
from ppjax._run import mixture as _mixture  # noqa: E402
from ppjax._run import step as _step  # noqa: E402
from ppjax._run import tracker as _tracker_mod  # noqa: E402

MPI_MODEL = ROOT / "data" / "params_mpi.json"
PLANE = np.array([1.0, 0.0, 0.0, 2.0])
EPS = (1e-2, 1e-3, 1e-4)


def _no_prediction(config, params, plane, w0, a, s, with_hit, branch):
    d = s.x.dtype
    return jnp.zeros(4, d), jnp.zeros((4, 4), d), jnp.zeros((), bool)


def _no_covariance(config, params, x, cov, steps, jac, *, branch=False):
    return jnp.zeros((4, 4), x.dtype)


@contextlib.contextmanager
def _patched(patches):
    old = [(m, name, getattr(m, name)) for m, name, _ in patches]
    for m, name, fn in patches:
        setattr(m, name, fn)
    try:
        yield
    finally:
        for m, name, fn in old:
            setattr(m, name, fn)


def _tracker(model, patches=()):
    """A Tracker whose step is compiled afresh with `patches` applied while it is traced."""
    _tracker_mod._TRACKER_STEPS.clear()
    with _patched(patches):
        return ppjax.Tracker(model, PLANE)


def _record(tracker, traj, shots) -> list:
    rows = []
    for i in shots:
        tracker.reset()
        t0 = None
        for k in np.flatnonzero(traj.mask[i]):
            t = float(traj.t[i, k])
            t0 = t if t0 is None else t0
            rows.append((tracker._carry_vec, jnp.asarray([t - t0, *traj.pos[i, k], 1.0])))
            tracker.update(t, traj.pos[i, k])
    return rows


def variants(traj, args) -> list[dict]:
    mpi = ppjax.load_model(MPI_MODEL)
    one_mode = {"spin_prior_mean": mpi.config.spin_prior_mean[0], "spin_prior_weight": (1.0,)}
    one = ppjax.Model(mpi.params, dataclasses.replace(mpi.config, **one_mode))
    cases = {
        "four modes, the step as it is": (mpi, []),
        "four modes, Part A alone": (
            mpi,
            [(_step, "_raw_hit", _no_prediction), (_mixture, "_raw_hit", _no_prediction)],
        ),
        "four modes, no Part B covariance sweep": (mpi, [(_hitting, "_hit_covariance", _no_covariance)]),
        "one mode, the step as it is": (one, []),
        "one mode, Part A alone": (
            one,
            [(_step, "_raw_hit", _no_prediction), (_mixture, "_raw_hit", _no_prediction)],
        ),
        "one default spin prior (FilterConfig())": (ppjax.Model(mpi.params), []),
    }
    shots = np.linspace(0, len(traj) - 1, args.shots).astype(int)
    built = {}
    for name, (model, patches) in cases.items():
        tracker = _tracker(model, patches)
        built[name] = (tracker, _record(tracker, traj, shots))
    best = {name: np.full(len(rows), np.inf) for name, (_, rows) in built.items()}
    gc.disable()
    try:
        for r in range(args.rounds):
            for name in list(built)[:: 1 if r % 2 == 0 else -1]:
                tracker, rows = built[name]
                for j, (carry, cap) in enumerate(rows):
                    s = time.perf_counter()
                    jax.block_until_ready(tracker._step(tracker._model, carry, cap))
                    best[name][j] = min(best[name][j], time.perf_counter() - s)
    finally:
        gc.enable()
    out = []
    for name, b in best.items():
        us = 1e6 * b
        p = {q: float(np.percentile(us, q)) for q in (50, 90, 99)}
        out.append({"variant": name, "median_us": p[50], "p90_us": p[90], "p99_us": p[99], "count": us.size})
    return out


def weights(traj) -> list[dict]:
    tracker = _tracker(ppjax.load_model(MPI_MODEL))
    w, valid = [], []
    for i in range(len(traj)):
        tracker.reset()
        for k in np.flatnonzero(traj.mask[i]):
            pred = tracker.update(float(traj.t[i, k]), traj.pos[i, k])
            w.append(np.exp(np.asarray(tracker._carry.logw)))
            valid.append(bool(pred.step.hit_raw_valid))
    w, valid = np.asarray(w), np.asarray(valid)
    rows = []
    for eps in EPS:
        kept = (w >= eps).sum(axis=1)
        for what, sel in (("every capture", slice(None)), ("captures with a valid prediction", valid)):
            frac = {f"{k} modes": float(np.mean(kept[sel] == k)) for k in range(1, w.shape[1] + 1)}
            rows.append({"eps": eps, "over": what, "captures": int(np.size(kept[sel])), **frac})
    return rows


_LOAD = r"""
import pickle, sys, time
import jax
from jax.experimental.serialize_executable import deserialize_and_load
sys.path.insert(0, sys.argv[2])
import ppjax._run.tracker  # the stored trees name its types
jax.devices()
anon = lambda: int(open("/proc/self/status").read().split("RssAnon:")[1].split()[0]) / 1024
blob = pickle.loads(open(sys.argv[1], "rb").read())
a0, t0 = anon(), time.perf_counter()
deserialize_and_load(*blob)
print(time.perf_counter() - t0, anon() - a0)
"""


# The Tracker's own plumbing, above every instruction of its step.
_PLUMBING = ("Tracker", "_tracker_step", "_compile_tracker_step", "_flat_tracker_fns")


def _instruction_shares(text: str, top: int) -> tuple[int, dict]:
    """The instruction count of an HLO module's text, and the share of each ppjax function (inclusive)."""
    sec, files, names, locs, parent, ppjax_functions = None, {}, {}, {}, {}, set()
    for line in text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            sec = line
        elif sec == "FileNames" and (m := re.match(r'(\d+) "(.*)"', line)):
            files[int(m[1])] = m[2]
        elif sec == "FunctionNames" and (m := re.match(r'(\d+) "(.*)"', line)):
            names[int(m[1])] = m[2]
        elif sec == "FileLocations" and (
            m := re.match(r"(\d+) \{file_name_id=(\d+) function_name_id=(\d+)", line)
        ):
            locs[int(m[1])] = name = names[int(m[3])]
            if "/ppjax/" in files[int(m[2])] and not name.startswith(_PLUMBING):
                ppjax_functions.add(name)
        elif sec == "StackFrames" and (
            m := re.match(r"(\d+) \{file_location_id=(\d+) parent_frame_id=(\d+)", line)
        ):
            parent[int(m[1])] = (locs[int(m[2])], int(m[3]) - 1)  # the parent's id, one less; 0: none
    counts, total = collections.Counter(), 0
    for line in text.splitlines():
        if not re.match(r"\s+(ROOT )?%[\w.\-]+ = ", line):
            continue
        total += 1
        m = re.search(r"stack_frame_id=(\d+)", line)
        frame, seen, functions = int(m[1]) if m else 0, set(), set()
        while frame in parent and frame not in seen:
            seen.add(frame)
            function, frame = parent[frame]
            functions.add(function)
        counts.update(functions)
    ranked = sorted((n for n in counts if n in ppjax_functions), key=lambda n: -counts[n])[:top]
    return total, {n: counts[n] / total for n in ranked}


def program(args) -> list[dict]:
    from jax.experimental.serialize_executable import serialize

    rows = []
    for name, model in (("default", ppjax.Model()), ("mpi", ppjax.load_model(MPI_MODEL))):
        lowered = {}
        compile_and_save = _tracker_mod._aot.compile_and_save

        def keep(kind, key, low, extra):
            lowered.update(low)
            return compile_and_save(kind, key, low, extra)

        with _patched([(_tracker_mod._aot, "compile_and_save", keep)]):
            _tracker(model)
        compiled = lowered["step"].compile()
        total, shares = _instruction_shares(compiled.as_text(), 12)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "step.pkl"
            path.write_bytes(pickle.dumps(serialize(compiled)))
            loads = []
            for _ in range(args.rounds):
                out = subprocess.run(
                    [sys.executable, "-c", _LOAD, str(path), str(TREE)],
                    capture_output=True,
                    text=True,
                    check=True,
                )
                loads.append([float(v) for v in out.stdout.split()])
            size = path.stat().st_size
        load_s, load_mib = np.median(np.asarray(loads), axis=0)
        rows.append(
            {
                "model": name,
                "instructions": total,
                "serialized_mb": size / 1e6,
                "load_s": float(load_s),
                "load_anon_mib": float(load_mib),
                "shares": shares,
            }
        )
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--data",
        default=os.environ.get("PPJAX_DATA"),
        required="PPJAX_DATA" not in os.environ,
        help="folder of the recorded sets, as benchmarks/get_data.py writes it (default: $PPJAX_DATA)",
    )
    ap.add_argument("--shots", type=int, default=16, help="recorded shots replayed by the variants")
    ap.add_argument("--rounds", type=int, default=5, help="timings per capture (variants), loads (program)")
    ap.add_argument("--tree", help="a source tree holding ppjax/ to probe instead of this checkout")
    ap.add_argument("--only", default="variants,weights,program", help="which probes, comma-separated")
    ap.add_argument("--baseline", help="a source tree whose compiled step the program probe measures too")
    ap.add_argument("--out", default=str(C.RESULTS / "tracker_profile.json"))
    args = ap.parse_args()
    folder = Path(args.data) / "mpi_ball_prediction"
    if not folder.exists():
        raise SystemExit(f"{folder} is absent: the probes run on the recorded MPI set")
    traj = ppjax.load_trajectories(folder)
    before, only = os.getloadavg(), args.only.split(",")
    payload = {"machine": C.machine(), "tree": str(TREE), "ppjax": ppjax.__file__}
    payload["variants"] = variants(traj, args) if "variants" in only else []
    payload["weights"] = weights(traj) if "weights" in only else []
    payload["program"] = program(args) if "program" in only else []
    if args.baseline and "program" in only:  # the other tree's, in a process of its own
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "baseline.json"
            cmd = [sys.executable, __file__, "--tree", args.baseline, "--only", "program", "--out", str(out)]
            subprocess.run([*cmd, "--rounds", str(args.rounds), "--data", args.data], check=True)
            payload["program_baseline"] = json.loads(out.read_text())["program"]
    payload["load_average"] = {"before": before, "after": os.getloadavg()}  # 1, 5, 15 minutes
    print(C.table(payload["variants"], [("variant", "variant", ""), ("median_us", "median us", ".0f"),
                                        ("p90_us", "p90 us", ".0f"), ("p99_us", "p99 us", ".0f")]))  # fmt: skip
    cols = [("eps", "eps", "g"), ("over", "over", "")] + [
        (f"{k} modes", f"{k} modes", ".2f") for k in range(1, 5)
    ]
    print(C.table(payload["weights"], cols))
    for r in payload["program"] + payload.get("program_baseline", []):
        top = ", ".join(f"{n} {v:.0%}" for n, v in list(r["shares"].items())[:8])
        print(f"{r['model']}: {r['instructions']} instructions, {r['serialized_mb']:.1f} MB, load {r['load_s']:.2f} s "
              f"+{r['load_anon_mib']:.0f} MiB; {top}")  # fmt: skip
    print("wrote", C.write_json("tracker_profile", payload, args.out))


if __name__ == "__main__":
    main()
