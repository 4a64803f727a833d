"""The default fusion against its input, the unfiltered point, on every set: which default never loses.

For each set (the shipped synthetic set; SpinDOE and MPI with their frame files, the default coefficients; and
with the shipped calibrated coefficients `data/params_*.json`) and each candidate fusion setting of
`FilterConfig` (everything else as the set's model has it), `ppjax.evaluate_set` runs the tracker once, and the
fused point's median position error per lead (`ppjax.LEAD_TIMES`, 0.05-0.5 s) is divided by the unfiltered
point's, on the same captures (`ppjax evaluate`'s lead-time table). Below 1 the fusion helps; above, it loses to its own input.
Beside it, Table I's std of the fused point over the unfiltered one's (steadiness, below 1: steadier), and the
hit NEES of both (pooled over the scored captures: the fraction inside the 95% band, above it: over-confident,
below it: too wide).

On the synthetic set each candidate also drives the robot loop of `examples/robot_loop.py` (its commit rule at
its default thresholds, the first `ROBOT_BALLS` balls): how many balls it commits to, how far ahead, the
committed hits' errors, and how many of them exceed the committed prediction's std.

    python benchmarks/get_data.py --out DIR     # the recorded sets into DIR, once (docs/data.md)
    python benchmarks/default_fusion.py --data DIR

Results: `benchmarks/results/default_fusion.json`.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the command line's precision; this script is an application

import ppjax  # noqa: E402
from benchmarks.real_data import data_parser  # noqa: E402

CANDIDATES = {  # name: the fusion fields of FilterConfig
    "forget 0.9": {"fusion_forget": 0.9, "fusion_lag": 0.0},  # the paper's fading fusion
    "forget 0.9, lag 1": {"fusion_forget": 0.9, "fusion_lag": 1.0},  # gentler lags: some averaging kept
    "forget 0.9, lag 3": {"fusion_forget": 0.9, "fusion_lag": 3.0},
    "forget 0.9, lag 10": {"fusion_forget": 0.9, "fusion_lag": 10.0},  # the default
    "forget 1 (eq. 15), lag 10": {"fusion_forget": 1.0, "fusion_lag": 10.0},
}
SETS = {  # name: (folder under --data, or None for the shipped synthetic set; model file; plane or None)
    "synthetic": (None, None, None),
    "spindoe": ("spindoe", "data/frame_spindoe.json", None),
    "spindoe fitted": ("spindoe", "data/params_spindoe.json", None),
    "mpi": ("mpi_ball_prediction", "data/frame_mpi.json", (1.0, 0.0, 0.0, 2.0)),
    "mpi fitted": ("mpi_ball_prediction", "data/params_mpi.json", (1.0, 0.0, 0.0, 2.0)),
}


ROBOT_BALLS = 60


def score(traj, model, plane) -> dict:
    """Fused over unfiltered median error per lead, Table I's stds and the hit NEES, with `model`."""
    summary = ppjax.evaluate_set(traj, model, plane=plane, baselines=(), chunk=len(traj))["summary"]
    methods = summary["lead_time"]["methods"]
    fused, raw = methods["fused"]["pos_median"], methods["unfiltered"]["pos_median"]
    ratio = [f / r if f is not None and r else None for f, r in zip(fused, raw)]
    t1 = summary["table1"]
    return {
        "fused_median_m": fused,
        "unfiltered_median_m": raw,
        "ratio": ratio,
        "worst": max(r for r in ratio if r is not None),
        "table1_mean_std": t1["mean"],  # per axis x, y, z [m], t [s]: fused and unfiltered
        "hit_nees": {k: _band(summary["consistency"][f"hit_nees_{k}"]) for k in ("fused", "unfiltered")},
    }


def _band(band: dict) -> dict:
    return {k: band[k] for k in ("n", "inside", "above", "below", "median")}


def robot_loop(model_file: Path, balls: int) -> dict:
    """`examples/robot_loop.py` on the shipped synthetic set with `model_file`, at its default thresholds."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("robot_loop", ROOT / "examples" / "robot_loop.py")
    loop = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loop)
    out = loop.main(["--balls", str(balls), "--model", str(model_file)])
    err = [c["error_m"] for c in out["commits"]]
    return {
        "balls": out["balls"],
        "committed": out["committed"],
        "time_to_go_median_s": out["time_to_go_median"],
        "error_median_m": out["error_m_median"],
        "error_max_m": out["error_m_max"],
        "error_p90_m": float(np.percentile(err, 90)) if err else None,
        "error_above_std": float(np.mean([c["error_m"] > c["std"] for c in out["commits"]])) if err else None,
    }


def main(argv=None) -> int:
    args = data_parser(__doc__).parse_args(argv)
    tic = time.perf_counter()
    out = {"meta": {"command": "python benchmarks/default_fusion.py --data DIR"}, "sets": {}}
    for name, (folder, model_file, plane) in SETS.items():
        if folder is None:
            traj = ppjax.load_trajectories(ROOT / "data" / "synthetic_200hz.npz")
            base = ppjax.Model()
        else:
            path = Path(args.data) / folder
            if not path.exists():
                print(f"{name}: {path} is absent, skipped")
                continue
            traj = ppjax.load_trajectories(path)
            base = ppjax.load_model(ROOT / model_file)
        rows = {}
        for cand, fields in CANDIDATES.items():
            config = base.config
            for field, value in fields.items():
                config = _replace(config, field, value)
            model = ppjax.Model(base.params, config)
            rows[cand] = score(traj, model, plane)
            if folder is None:
                with tempfile.TemporaryDirectory() as tmp:
                    ppjax.save_model(model, Path(tmp) / "model.json")
                    rows[cand]["robot_loop"] = robot_loop(Path(tmp) / "model.json", ROBOT_BALLS)
            ratios = " ".join(f"{r:.3f}" if r is not None else "  -  " for r in rows[cand]["ratio"])
            print(f"{name:15s} {cand:26s} fused/unfiltered at 0.05-0.5 s: {ratios}", flush=True)
        out["sets"][name] = rows
    out["meta"]["elapsed_s"] = time.perf_counter() - tic
    dest = ROOT / "benchmarks" / "results" / "default_fusion.json"
    dest.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {dest}")
    return 0


def _replace(config, field, value):
    import dataclasses

    import jax.numpy as jnp

    return dataclasses.replace(config, **{field: jnp.asarray(value)})


if __name__ == "__main__":
    sys.exit(main())
