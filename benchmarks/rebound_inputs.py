"""What the rebound's residual follows: held-out linear fits of the physical rebound's residual on features of
the impact, on the recorded sets' bounces.

The bounces are measured as `calibration fit` measures them (`calibration.collect_bounces`: the filter before each
bounce, a flight fit after it) with the shipped model file of each set; the residual is the velocity after the
bounce less the file's rebound, in the frame of the ball's travel (along it, across it, normal to the table).
For each feature set, a ridge-regularised linear map from the features (standardised, with an intercept) to the
residual is fitted on 4/5 of the bounces and scored on the rest (5 folds, seeded): the held-out rms per
component [m/s], against the intercept alone (the residual's mean, no feature).

    python benchmarks/rebound_inputs.py --data DIR
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import ppjax  # noqa: E402
from benchmarks import _common  # noqa: E402
from ppjax import calibration  # noqa: E402

MIN_BOUNCES = 10  # as the calibration needs

SETS = {
    "spindoe": ("spindoe", "data/params_spindoe.json"),
    "mpi": ("mpi_ball_prediction", "data/params_mpi.json"),
}
FEATURES = {
    "none (the mean)": (),
    "speed along the travel": ("v_along",),
    "normal speed": ("v_normal",),
    "incidence (angle)": ("sine",),
    "velocity (along, across, normal)": ("v_along", "v_across", "v_normal"),
    "velocity and incidence": ("v_along", "v_across", "v_normal", "sine"),
    "topspin estimate": ("w_top",),
    "sidespin estimate": ("w_side",),
    "spin about the travel axis (estimate)": ("w_travel",),
    "spin estimate (3)": ("w_travel", "w_top", "w_side"),
    "velocity and spin estimate": ("v_along", "v_across", "v_normal", "w_travel", "w_top", "w_side"),
}
RIDGE = 1.0  # per standardised feature, in units of one bounce


def travel_frames(vel: np.ndarray) -> np.ndarray:
    """Per impact (M, 3, 3), rows: the horizontal direction of travel `h`, `z x h`, `z`."""
    h = vel[:, :2] / np.linalg.norm(vel[:, :2], axis=1, keepdims=True)
    zero, one = np.zeros(len(h)), np.ones(len(h))
    rows = [
        np.stack([h[:, 0], h[:, 1], zero], 1),
        np.stack([-h[:, 1], h[:, 0], zero], 1),
        np.stack([zero, zero, one], 1),
    ]
    return np.stack(rows, 1)


def features(bounces) -> tuple[dict, np.ndarray]:
    """Per bounce: the named features of the impact (travel frame) and the frames (M, 3, 3)."""
    vw = np.asarray(bounces.impact)
    frames = travel_frames(vw[:, :3])
    v = np.einsum("nij,nj->ni", frames, vw[:, :3])
    w = np.einsum("nij,nj->ni", frames, vw[:, 3:])
    sine = np.abs(vw[:, 2]) / np.linalg.norm(vw[:, :3], axis=1)
    named = dict(v_along=v[:, 0], v_across=v[:, 1], v_normal=-v[:, 2], sine=sine)
    named.update(w_travel=w[:, 0], w_top=w[:, 1], w_side=w[:, 2])
    return named, frames


def held_out_rms(x: np.ndarray, y: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """Held-out rms (3,) of ridge fits of `y` (M, 3) on `x` (M, k) with an intercept."""
    m = len(y)
    fold = np.random.default_rng(seed).permutation(m) % folds
    pred = np.zeros_like(y)
    for k in range(folds):
        tr, te = fold != k, fold == k
        mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-12
        a = np.column_stack([np.ones(tr.sum()), (x[tr] - mu) / sd])
        reg = RIDGE * np.eye(a.shape[1])
        reg[0, 0] = 0.0
        coef = np.linalg.solve(a.T @ a + reg, a.T @ y[tr])
        pred[te] = np.column_stack([np.ones(te.sum()), (x[te] - mu) / sd]) @ coef
    return np.sqrt(np.mean((y - pred) ** 2, axis=0))


def run_set(key, args) -> dict | None:
    folder, model_file = SETS[key]
    path = Path(args.data) / folder
    if not path.exists():
        print(f"{key}: {path} is absent, skipped", file=sys.stderr)
        return None
    traj = ppjax.load_trajectories(path)
    model = ppjax.load_model(ROOT / model_file)
    bounces = calibration.collect_bounces(model.params, model.config, traj, min_bounces=MIN_BOUNCES)
    terms = calibration.bounce_terms(model.params.astype(jnp.float64), 0.0, bounces.arrays())
    r_travel = np.asarray(terms[2])
    named, _ = features(bounces)
    rows = {}
    for label, names in FEATURES.items():
        x = np.column_stack([named[n] for n in names]) if names else np.zeros((len(bounces), 0))
        rows[label] = [float(v) for v in held_out_rms(x, r_travel, args.folds, args.seed)]
    return {"name": key, "n_bounces": len(bounces), "model_file": model_file, "rms": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "rebound_inputs.json"))
    args = ap.parse_args(argv)
    results = [r for k in SETS if (r := run_set(k, args)) is not None]
    meta = dict(command=" ".join(["benchmarks/rebound_inputs.py"] + sys.argv[1:]), machine=_common.machine())
    Path(args.out).write_text(json.dumps(ppjax.json_ready({"meta": meta, "sets": results}), indent=1) + "\n")
    for res in results:
        print(f"\n{res['name']}: {res['n_bounces']} bounces; held-out rms along / across / normal [m/s]")
        for label, rms in res["rms"].items():
            print(f"  {label:<40} " + " / ".join(f"{v:.3f}" for v in rms))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
