"""The learned rebound and the joint coefficients, held out on the recorded sets: what `calibration fit`'s
bounce options buy at every lead.

Per set (as `ablation.py`: the frame file and plane), `--folds` seeded folds; each fold is calibrated on the
others with `ppjax.calibration.fit` (the default free coefficients; `--free set`: those of the set's
speed-rebound fit in `ablation.py`) and `tune`, both given the set's plane (as `ppjax calibrate --plane`: the
fit's choices are scored where the held-out fold is), and scored on itself (`ppjax.track`, the fused point).
Variants:

- `refit`: `bounces="refit", learned="off"`: every velocity coefficient refitted bounce by bounce;
- `refit + learned`: the same, then the learned rebound (`learned="auto"`);
- `physical`: `bounces="auto", learned="off"`: the trajectory fit's coefficients, the rest measured on the
  bounces;
- `auto`: the defaults: the same, then the learned rebound started from what the bounces say of every
  coefficient, kept where it predicts the bounces better held out and the hitting point better on the
  fitting trajectories, the rebound noise from the kept rebound's held-out residual;
- `auto, bounce couplings`: the defaults with `couplings="bounces"`: the spin couplings `a3, a4` always
  measured on the bounces (the defaults choose between that file and one with them fitted with the flight,
  `couplings="auto"`): what the choice buys;
- `auto, starting spread`: the same file with `spin_prior_std` put back to the starting file's (where the file
  has one spin mean; spin modes carry their own spread): what the spin prior's measured spread buys.

Per lead, pooled over the folds on the captures where every variant predicts: each variant's median fused
error and its ratio to `refit`, with a 95% interval from a bootstrap over the held-out trajectories.

    python benchmarks/learned_rebound.py --data DIR
"""

from __future__ import annotations

import dataclasses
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
from benchmarks.real_data import LEADS, SETS, _folds, fold_parser  # noqa: E402
from ppjax import calibration  # noqa: E402

BOUNCE_COUPLINGS = "auto, bounce couplings"  # the defaults with a3, a4 always measured on the bounces
# Variant -> the fit's options.
VARIANTS = {
    "refit": dict(bounces="refit", learned="off"),
    "refit + learned": dict(bounces="refit"),
    "physical": dict(learned="off"),
    "auto": {},
    BOUNCE_COUPLINGS: dict(couplings="bounces"),
}
STARTING_SPREAD = "auto, starting spread"  # the defaults' file, its spin prior's spread the starting file's
SCORED = (*VARIANTS, STARTING_SPREAD)
REFERENCE = "refit"


def _errors(test, params, config, plane, chunk, length):
    """Per capture of the held-out fold: the fused position error [m], its lead bins and the fused hit NEES
    (the plane's two axes and time)."""
    res = ppjax.evaluate_set(
        test, params, plane=plane, config=config, chunk=chunk, min_length=length, baselines=()
    )
    a = res["arrays"]
    hit, valid = a["methods"]["fused"]
    use = a["use"] & a["used"][:, None] & valid
    bins = ppjax.lead_bins(np.where(np.isfinite(a["lead"]), a["lead"], -1.0), LEADS) & use[..., None]
    err = np.linalg.norm(hit[..., :3] - a["truth"][:, None, :3], axis=-1)
    return err, bins, np.asarray(a["nees"]["fused"])


def fold_models(train, frame, free, plane, args, say) -> tuple[dict, dict]:
    """Each variant's `(params, config)` tuned on `train`, and per variant its seconds, rebound and
    learned-stage summary."""
    kw = dict(init=frame, free=free, steps=args.steps, polish=args.polish, holdout=0.0, plane=plane)
    models, info = {}, {}
    for name, opts in VARIANTS.items():
        res, seconds = _timed(calibration.fit, train, **kw, **opts)
        modes = None if res.spin_prior is None else res.spin_prior.modes
        cfg, _, t = _tune(res.params, res.filter_config, train, plane, modes)
        models[name] = (res.params, cfg)
        learned = None if res.residual_fit is None else res.residual_fit.to_json()
        chosen = res.choices.get("learned_rebound")
        couplings = res.choices.get("spin_couplings")
        noise_choice = res.choices.get("noise_under_physical")
        info[name] = {
            "seconds": seconds + t,
            "rebound": res.params.rebound,
            "accel_std": float(cfg.accel_std),
            "accel_scale_after_bounce": float(cfg.accel_scale_after_bounce),
            "learned": learned,
            "learned_rebound_choice": None if chosen is None else chosen.to_json(),
            "coefficients": {c.name: c.after for c in res.coefficients.values()},
            "free": list(res.free),
            "couplings": res.settings["couplings"],
            "couplings_choice": None if couplings is None else couplings.to_json(),
            "noise_under_physical_choice": None if noise_choice is None else noise_choice.to_json(),
        }
        say(
            f"    {name}: {seconds + t:.0f} s, rebound {res.params.rebound}, accel_std {float(cfg.accel_std):.3g}"
            f" (x {float(cfg.accel_scale_after_bounce):g} after the bounce)"
        )
        if name == "auto":
            params, cfg = models[name]
            one_mean = np.ndim(cfg.spin_prior_mean) == 1
            start = res.filter_config0.spin_prior_std if one_mean else cfg.spin_prior_std
            models[STARTING_SPREAD] = (params, dataclasses.replace(cfg, spin_prior_std=start))
            info[name]["spin_prior_std"] = float(cfg.spin_prior_std)
    return models, info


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
    errs = {v: [[] for _ in LEADS] for v in SCORED}
    nees = {v: [[] for _ in LEADS] for v in SCORED}
    rows = [[] for _ in LEADS]
    infos = []
    for i, test_idx in enumerate(folds):
        train = traj.select(np.setdiff1d(np.arange(len(traj)), test_idx))
        test = traj.select(test_idx)
        say(f"{key} fold {i + 1}/{args.folds}: calibrate on {len(train)}, score {len(test)}")
        free = free_of["speed"] if args.free == "set" else None
        models, info = fold_models(train, frame, free, plane, args, say)
        infos.append(info)
        per = {v: _errors(test, *models[v], plane, chunk, length) for v in SCORED}
        every = np.logical_and.reduce([per[v][1] for v in SCORED])
        for b in range(len(LEADS)):
            r, _ = np.nonzero(every[..., b])
            rows[b].append(test_idx[r])
            for v in SCORED:
                errs[v][b].append(per[v][0][every[..., b]])
                nees[v][b].append(per[v][2][every[..., b]])
        jax.clear_caches()
    rng = np.random.default_rng(args.seed)
    out = {"name": key, "n_trajectories": len(traj), "folds": args.folds, "leads": list(LEADS), "fits": infos}
    out.update(
        n=[], median={v: [] for v in SCORED}, ratio={v: [] for v in SCORED}, ci={v: [] for v in SCORED}
    )
    # Per lead, the fraction of the fused hit NEES inside its two-sided 95% band (3 dof: the plane's axes, time).
    out["nees_inside"] = {
        v: [ppjax.nees_band(np.concatenate(nees[v][b]), 3)["inside"] for b in range(len(LEADS))]
        for v in SCORED
    }
    for b in range(len(LEADS)):
        e = {v: np.concatenate(errs[v][b]) for v in SCORED}
        row = np.concatenate(rows[b])
        out["n"].append(int(row.size))
        ids = np.unique(row)
        groups = [np.flatnonzero(row == t) for t in ids]
        picks = [
            np.concatenate([groups[j] for j in rng.integers(0, ids.size, ids.size)]) for _ in range(args.boot)
        ]
        for v in SCORED:
            if row.size == 0:
                out["median"][v].append(None), out["ratio"][v].append(None), out["ci"][v].append(None)
                continue
            out["median"][v].append(float(np.median(e[v])))
            ratio, ci = _median_ratio(e[v], e[REFERENCE], picks)
            out["ratio"][v].append(ratio), out["ci"][v].append(ci)
        # What the measured spread buys: the defaults over the same file with the starting spread.
        spread = out.setdefault("spread_ratio", {"ratio": [], "ci": []})
        ratio, ci = _median_ratio(e["auto"], e[STARTING_SPREAD], picks) if row.size else (None, None)
        spread["ratio"].append(ratio), spread["ci"].append(ci)
        # What the choice of the spin couplings buys: the defaults over the same with the bounces' couplings.
        couplings = out.setdefault("couplings_ratio", {"ratio": [], "ci": []})
        ratio, ci = _median_ratio(e["auto"], e[BOUNCE_COUPLINGS], picks) if row.size else (None, None)
        couplings["ratio"].append(ratio), couplings["ci"].append(ci)
    return out


def _median_ratio(num: np.ndarray, den: np.ndarray, picks: list) -> tuple[float, list]:
    """The ratio of the two errors' medians and its 95% interval over the bootstrap resamples `picks`."""
    boot = [np.median(num[p]) / np.median(den[p]) for p in picks]
    return float(np.median(num) / np.median(den)), [float(x) for x in np.percentile(boot, [2.5, 97.5])]


def format_set(res: dict) -> str:
    lines = [f"### {res['name']} ({res['n_trajectories']} trajectories, {res['folds']} folds, held out)", ""]
    head = " | ".join(f"{v} [cm]" for v in SCORED)
    lines += [f"| lead | n | {head} |", "|---|---|" + "---|" * len(SCORED)]
    for b, lead in enumerate(res["leads"]):
        if res["median"][REFERENCE][b] is None:
            continue
        cells = []
        for v in SCORED:
            m = 100 * res["median"][v][b]
            if v == REFERENCE:
                cells.append(f"{m:.2f}")
            else:
                lo, hi = res["ci"][v][b]
                cells.append(f"{m:.2f} ({res['ratio'][v][b]:.3f}, {lo:.3f}-{hi:.3f})")
        lines.append(f"| {lead:.2f} s | {res['n'][b]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = fold_parser(__doc__)
    parser.add_argument(
        "--boot", type=int, default=1000, help="bootstrap resamples of the held-out trajectories"
    )
    parser.add_argument(
        "--free",
        choices=("default", "set"),
        default="default",
        help="the trajectory fit's free coefficients: the defaults of `ppjax calibrate`, or the set's (its "
        "shipped model's command)",
    )
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "learned_rebound.json"))
    args = parser.parse_args(argv)
    say = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    ppjax.enable_compilation_cache()
    tic = time.perf_counter()
    meta = dict(command=" ".join(["benchmarks/learned_rebound.py"] + sys.argv[1:]))
    results = [r for k in args.sets.split(",") if k and (r := run_set(k, args, say)) is not None]
    meta.update(elapsed_s=time.perf_counter() - tic, machine=_common.machine())
    Path(args.out).write_text(json.dumps(ppjax.json_ready({"meta": meta, "sets": results}), indent=1) + "\n")
    for res in results:
        print(format_set(res) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
