"""Held-out accuracy of the two calibration losses on the recorded sets: the trajectory fit (`loss="fit"`) and
the hitting-point loss (`loss="hit"`), each fitted on the same folds, scored on the others.

For each recorded set under `--data` (absent: skipped), the trajectories (the first `--max` of a seeded
permutation, a multiple of `--folds` so that every fold's fit has one shape: one compilation) are split into
folds. Per fold both losses fit the set's free coefficients (those of `real_data.py`) from its frame file,
the filter noise levels left at the frame file's (`noise=None`), the rebound not refitted to the bounces
(`bounces="off"`: the losses alone), and the held-out fold is scored with the
tracker at the frame file's settings: the error of the fused hitting point at every capture before the
crossing, pooled over the folds, median per lead bin, and the score of `calibration fit`'s held-out rule (mean
of the medians over 0.05-0.4 s).

    python benchmarks/get_data.py --out DIR     # the recorded sets into DIR, once (docs/data.md)
    python benchmarks/hit_loss.py --data DIR --folds 2 --max 88
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the CLI's precision; this script is an application

import ppjax  # noqa: E402
from ppjax import calibration  # noqa: E402
from ppjax.calibration import capture_errors, prepare_fit_data, summarise  # noqa: E402


def _pad_nan(a, width):
    """`a` (N, T, ...) padded with NaN to `width` captures."""
    return np.pad(
        a, [(0, 0), (0, max(width - a.shape[1], 0))] + [(0, 0)] * (a.ndim - 2), constant_values=np.nan
    )


SETS = {  # folder, frame file, plane (None: the rule of `ppjax evaluate`), free coefficients (as real_data.py)
    "spindoe": ("spindoe", "data/frame_spindoe.json", None, "k_d,k_m,e_z,a2,a4"),
    "mpi": ("mpi_ball_prediction", "data/frame_mpi.json", (1.0, 0.0, 0.0, 2.0), "k_d,e_z,a1,a3"),
}


def run_set(key: str, args, say) -> dict | None:
    folder, frame_file, plane, free = SETS[key]
    path = Path(args.data) / folder
    if not path.exists():
        say(f"{key}: {path} not found, skipped")
        return None
    traj = ppjax.load_trajectories(path)
    n = min(args.max or len(traj), len(traj)) // args.folds * args.folds
    rows = np.sort(np.random.default_rng(args.seed).permutation(len(traj))[:n])
    traj = traj.select(rows)
    frame = str(ROOT / frame_file)
    config0 = ppjax.load_config(frame)
    params0 = ppjax.load_params(frame)
    width = traj.t.shape[1]
    fit_width = prepare_fit_data(traj, "auto", max_interval=0.01).t.shape[1]
    perm = np.random.default_rng(args.seed).permutation(n)
    folds = [np.sort(perm[i :: args.folds]) for i in range(args.folds)]
    say(f"{key}: {n} trajectories, {args.folds} folds, free {free}")
    errs = {"initial": [], "fit": [], "hit": []}
    leads, fitted, times = [], [], {"fit": [], "hit": []}
    for k, test_idx in enumerate(folds):
        train, test = traj.select(np.setdiff1d(np.arange(n), test_idx)), traj.select(test_idx)
        # The losses alone: without the rebound's refit to the bounces, which would follow either one.
        common = dict(
            init=frame, free=free, noise=None, holdout=0.0, plane=plane, polish=args.polish, bounces="off"
        )
        common["prior_weight"] = (
            args.prior_weight if args.prior_weight == "auto" else float(args.prior_weight)
        )
        models = {"initial": params0}
        for loss in ("fit", "hit"):
            tic = time.perf_counter()
            extra = dict(min_width=fit_width, steps=args.steps) if loss == "fit" else dict(leads=args.leads)
            res = calibration.fit(train, loss=loss, **common, **extra)
            times[loss].append(time.perf_counter() - tic)
            models[loss] = res.params
            values = {c.name: c.after for c in res.coefficients.values()}
            fitted.append({"fold": k, "loss": loss, "coefficients": values, "fit_s": times[loss][-1]})
            say(f"  fold {k + 1}: {loss} in {times[loss][-1]:.0f} s: {values}")
        for label, params in models.items():
            lead, e = capture_errors(params, config0, test, plane, min_length=width)
            errs[label].append(_pad_nan(e, width))
        leads.append(_pad_nan(lead, width))
    lead = np.concatenate(leads)
    e0, e1, e2 = (np.concatenate(errs[c]) for c in ("initial", "fit", "hit"))
    v = summarise(f"{args.folds}-fold", lead, e0, e1, n, e2)  # its "coefficients" column: the hit loss
    every = np.isfinite(lead) & np.isfinite(e0) & np.isfinite(e1) & np.isfinite(e2)
    counts = ppjax.lead_bins(np.where(every, lead, -1.0), v.lead_times)[every].sum(axis=0)
    return {
        "set": key,
        "n": n,
        "folds": args.folds,
        "free": free,
        "leads_fitted": list(args.leads),
        "prior_weight": args.prior_weight,
        "lead_times": list(v.lead_times),
        "n_captures": counts.tolist(),
        "median_error_m": dict(zip(("initial", "fit", "hit"), map(list, v.ratios))),
        "score_m": dict(zip(("initial", "fit", "hit"), v.scores)),
        "fit_s": {k: float(np.mean(t)) for k, t in times.items()},
        "fitted": fitted,
    }


def format_set(r: dict) -> str:
    cm = lambda xs: "  ".join(f"{100 * x:6.2f}" for x in xs)  # noqa: E731
    lines = [
        f"{r['set']}: {r['n']} trajectories, {r['folds']}-fold, free {r['free']}; median fused error [cm]",
        f"  lead [s]  {'  '.join(f'{c:6.2f}' for c in r['lead_times'])}",
    ]
    for c in ("initial", "fit", "hit"):
        lines.append(f"  {c:8s}  {cm(r['median_error_m'][c])}   score {100 * r['score_m'][c]:.2f}")
    lines.append(f"  mean fit time [s]: {r['fit_s']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--data", required=True, help="folder of the recorded sets (benchmarks/get_data.py writes it)"
    )
    ap.add_argument("--sets", default="mpi,spindoe")
    ap.add_argument("--folds", type=int, default=2)
    ap.add_argument("--max", type=int, default=0, help="at most this many trajectories per set (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--polish", type=int, default=20)
    ap.add_argument("--leads", type=lambda s: tuple(float(x) for x in s.split(",")), default=(0.1, 0.2, 0.3))
    ap.add_argument("--prior-weight", default="auto", help="the fits' prior weight (default auto)")
    ap.add_argument("--out", help="JSON of the results")
    args = ap.parse_args(argv)
    say = lambda line: print(line, flush=True)  # noqa: E731
    results = [r for key in args.sets.split(",") if (r := run_set(key, args, say)) is not None]
    for r in results:
        print(format_set(r))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
