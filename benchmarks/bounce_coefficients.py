"""Where the rebound's velocity coefficients come from, held out on the recorded sets: `bounces="auto"`, the
default (the trajectory fit's coefficients; the contact height, the rebound's model error and the coefficients
it left alone measured on the bounces; then the learned rebound) against `bounces="refit"` (the coefficients
refitted bounce by bounce, from the filter's state before each).

Per set (as `ablation.py`: the frame file, plane and free coefficients of its speed-rebound fit), `--folds`
seeded folds; each fold is calibrated on the others with `ppjax.calibration.fit` and `tune` and scored on
itself with `ppjax.evaluate_set`. Per lead, pooled over the folds on the captures where both predict: the
median fused hitting-point error of each and their ratio, with a 95% interval from a bootstrap over the
held-out trajectories (a ratio whose interval lies above 1 is worse beyond noise).

`--synthetic`: instead, the recovery of eq. 5 (the slow test's set: 200 simulated shots, the true spin
known, 160 fitted) under the default options but `bounces`, each of the two: the relative error of each coefficient.

    python benchmarks/bounce_coefficients.py --data DIR
    python benchmarks/bounce_coefficients.py --synthetic
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the command line's precision; this script is an application

import ppjax  # noqa: E402
from benchmarks import _common  # noqa: E402
from benchmarks.ablation import _timed, _tune  # noqa: E402
from benchmarks.real_data import LEADS, SETS, _folds, _score, fold_parser  # noqa: E402
from ppjax import calibration  # noqa: E402

VARIANTS = ("auto", "refit")


def _errors(test, params, config, plane, chunk, length):
    """Per capture of the held-out fold: the fused position error [m], its lead bin and trajectory row."""
    a = _score(test, params, plane, chunk, length, False, config)
    hit, valid = a["methods"]["fused"]
    use = a["use"] & a["used"][:, None] & valid
    bins = ppjax.lead_bins(np.where(np.isfinite(a["lead"]), a["lead"], -1.0), LEADS) & use[..., None]
    err = np.linalg.norm(hit[..., :3] - a["truth"][:, None, :3], axis=-1)
    return err, bins


def run_set(key, args, say) -> dict | None:
    folder, frame_file, plane, free_of = SETS[key]
    path = Path(args.data) / folder
    if not path.exists():
        say(f"{key}: {path} is absent, skipped")
        return None
    traj = ppjax.load_trajectories(path)
    frame = ppjax.load_params(ROOT / frame_file)
    folds = _folds(len(traj), args.folds, args.seed)
    chunk, length = max(f.size for f in folds), int(traj.t.shape[1])
    plane = None if plane is None else np.asarray(plane, np.float64)
    rows = {v: [[] for _ in LEADS] for v in VARIANTS}
    errs = {v: [[] for _ in LEADS] for v in VARIANTS}
    seconds, coefs = {v: [] for v in VARIANTS}, {v: [] for v in VARIANTS}
    for i, test_idx in enumerate(folds):
        train = traj.select(np.setdiff1d(np.arange(len(traj)), test_idx))
        test = traj.select(test_idx)
        say(f"{key} fold {i + 1}/{args.folds}: calibrate on {len(train)}, score {len(test)}")
        per = {}
        for v in VARIANTS:
            kw = dict(init=frame, free=free_of["speed"], steps=args.steps, polish=args.polish, holdout=0.0)
            res, t_fit = _timed(calibration.fit, train, bounces=v, **kw)
            modes = None if res.spin_prior is None else res.spin_prior.modes
            cfg, _, t_tune = _tune(res.params, res.filter_config, train, plane, modes)
            seconds[v].append(t_fit + t_tune)
            coefs[v].append({c.name: c.after for c in res.coefficients.values()})
            per[v] = _errors(test, res.params, cfg, plane, chunk, length)
            say(f"  {v}: {t_fit + t_tune:.0f} s; {coefs[v][-1]}")
        both = per[VARIANTS[0]][1] & per[VARIANTS[1]][1]  # the captures where both predict
        for v in VARIANTS:
            err = per[v][0]
            for b in range(len(LEADS)):
                r, _ = np.nonzero(both[..., b])
                errs[v][b].append(err[both[..., b]])
                rows[v][b].append(test_idx[r])
        jax.clear_caches()
    rng = np.random.default_rng(args.seed)
    out = {"name": key, "n_trajectories": len(traj), "folds": args.folds, "leads": list(LEADS)}
    out.update(seconds=seconds, coefficients=coefs, n=[], median={v: [] for v in VARIANTS}, ratio=[], ci=[])
    for b in range(len(LEADS)):
        e = {v: np.concatenate(errs[v][b]) for v in VARIANTS}
        row = np.concatenate(rows[VARIANTS[0]][b])
        out["n"].append(int(row.size))
        if row.size == 0:
            out["ratio"].append(None), out["ci"].append(None)
            for v in VARIANTS:
                out["median"][v].append(None)
            continue
        for v in VARIANTS:
            out["median"][v].append(float(np.median(e[v])))
        out["ratio"].append(float(np.median(e["auto"]) / np.median(e["refit"])))
        ids = np.unique(row)
        groups = [np.flatnonzero(row == t) for t in ids]
        boot = []
        for _ in range(args.boot):
            pick = np.concatenate([groups[j] for j in rng.integers(0, ids.size, ids.size)])
            boot.append(np.median(e["auto"][pick]) / np.median(e["refit"][pick]))
        out["ci"].append([float(x) for x in np.percentile(boot, [2.5, 97.5])])
    return out


# The slow test's truth (tests/test_calibration.py), fitted from the defaults.
TRUTH = dict(k_d=0.14, k_m=1.1e-3, e_z=0.92, a1=0.65, a2=0.55, a3=0.0095, a4=-0.007)


def synthetic(args, say) -> dict:
    data = ppjax.simulate(200, params=ppjax.BallParams(rebound="linear", **TRUTH), seed=21, noise_m=0.001)
    out = {"truth": TRUTH, "n_simulated": 200, "holdout": 0.2}
    for v in VARIANTS:
        res, seconds = _timed(
            calibration.fit, data, init=ppjax.BallParams(rebound="linear"), holdout=0.2, bounces=v
        )
        err = {k: float(getattr(res.params, k)) / t - 1 for k, t in TRUTH.items()}
        out[v] = {"seconds": seconds, "relative_error": err, "free": res.settings["free"]}
        say(f"{v}: {seconds:.0f} s; " + ", ".join(f"{k} {100 * e:+.1f}%" for k, e in err.items()))
    return out


def format_set(res: dict) -> str:
    lines = [f"### {res['name']} ({res['n_trajectories']} trajectories, {res['folds']} folds, held-out)", ""]
    lines += ["| lead | n | auto [cm] | refit [cm] | auto / refit (95%) |", "|---|---|---|---|---|"]
    for b, lead in enumerate(res["leads"]):
        if res["ratio"][b] is None:
            continue
        a, r = (100 * res["median"][v][b] for v in VARIANTS)
        lo, hi = res["ci"][b]
        lines.append(
            f"| {lead:.2f} s | {res['n'][b]} | {a:.2f} | {r:.2f} | {res['ratio'][b]:.3f} ({lo:.3f}-{hi:.3f}) |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = fold_parser(__doc__)
    parser.add_argument(
        "--boot", type=int, default=1000, help="bootstrap resamples of the held-out trajectories"
    )
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "bounce_coefficients.json"))
    parser.add_argument("--synthetic", action="store_true", help="the recovery of eq. 5 on simulated shots")
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--synthetic" in argv and "--data" not in argv:
        argv += ["--data", ""]  # no recorded set needed
    args = parser.parse_args(argv)
    say = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    ppjax.enable_compilation_cache()
    tic = time.perf_counter()
    meta = dict(command=" ".join(["benchmarks/bounce_coefficients.py"] + sys.argv[1:]))
    if args.synthetic:
        out = synthetic(args, say)
        meta.update(elapsed_s=time.perf_counter() - tic, machine=_common.machine())
        path = Path(args.out).with_name(Path(args.out).stem + "_synthetic.json")
        path.write_text(json.dumps(ppjax.json_ready(dict(out, meta=meta)), indent=1) + "\n")
        return 0
    results = [r for k in args.sets.split(",") if k and (r := run_set(k, args, say)) is not None]
    meta.update(elapsed_s=time.perf_counter() - tic, machine=_common.machine())
    Path(args.out).write_text(json.dumps(ppjax.json_ready({"meta": meta, "sets": results}), indent=1) + "\n")
    for res in results:
        print(format_set(res) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
