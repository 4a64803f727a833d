"""Held-out accuracy on the recorded sets: calibrate on folds, predict the rest, error against lead time.

For each recorded set found under `--data` (a set that is absent is skipped, with a message), the trajectories
are split into `--folds` folds (seeded). For each fold, `calibration.fit` fits the coefficients on the other
folds (public API, modest steps; the rebound refitted to the bounces, `--bounces`) and `ppjax.evaluate_set`
scores the fold with

- the set's frame file alone (the sourced default coefficients),
- the coefficients fitted with each rebound model of `--rebounds` (`BallParams.rebound`: eq. 5 `"linear"`,
  `"speed"`, `"friction"`), each from the same frame, its own rebound coefficients refitted to the bounces,
- the `--main` model (default: `BallParams`' default rebound) also with other fusion settings (`--forget`,
  `--lag`: `FilterConfig.fusion_forget`, `fusion_lag`) and with the spin prior, sidespin prior scale and
  hitting-point covariance scale that `calibration fit` chooses on the fitting folds (its own
  `calibration.tune`: the spin modes where they predict better, the sidespin scale, then the covariance
  scale: "fitted fusion", what a calibrated model file holds; the recorded runs' `tune` also chose the
  fusion's memory),

each fitted column with the default `FilterConfig` but for the rebound's model errors the fit measured on the
bounces (`FitResult.coefficients_config`; the frame file's column: the default `FilterConfig`), fused and
unfiltered hitting point, and the polynomial baseline on the
same captures. Every capture of every fold is pooled: per lead bin the median position error over the captures
where every column has a valid prediction, Table I (the per-trajectory std of the error, mean over the
held-out trajectories), and the fraction of captures whose hit NEES lies in its 95% chi-square band (3 dof). The numbers go to stdout and to `--out` (JSON).

    python benchmarks/get_data.py --out DIR     # the recorded sets into DIR, once (docs/data.md)
    python benchmarks/real_data.py --data DIR
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the CLI's precision; this script is an application

import ppjax  # noqa: E402
from ppjax import calibration  # noqa: E402

LEADS = (0.05, 0.1, 0.2, 0.3, 0.4)  # bin centres [s], bins of `ppjax.LEAD_WIDTH`
AXES = ("x", "y", "z", "t")

# The recorded sets: folder under --data, frame file, plane (None: the rule of `ppjax evaluate`), and per rebound
# model the free coefficients of its trajectory fit (those the calibration commands of docs/calibration.md, *The
# shipped models*, free for the set; each model's own rebound coefficients are then refitted to the bounces).
SETS = {
    "spindoe": (
        "spindoe",
        "data/frame_spindoe.json",
        None,
        {"linear": "k_d,k_m,e_z,a2,a4", "speed": "k_d,k_m,e_z,a2,a4", "friction": "k_d,k_m,e_z,mu"},
    ),
    "mpi": (
        "mpi_ball_prediction",
        "data/frame_mpi.json",
        (1.0, 0.0, 0.0, 2.0),
        {"linear": "k_d,e_z,a1,a3", "speed": "k_d,e_z,a1,a3", "friction": "k_d,e_z,mu"},
    ),
}
LABELS = {"linear": "eq. 5", "speed": "speed", "friction": "friction"}  # column names of the rebound models


def _folds(n: int, k: int, seed: int) -> list[np.ndarray]:
    perm = np.random.default_rng(seed).permutation(n)
    return [np.sort(perm[i::k]) for i in range(k)]


def _fit(traj, frame, free, args, say):
    """`calibration.fit` on the fitting folds: the fitted coefficients and the filter settings that come with
    them (the starting ones with the rebound's model error measured on the bounces, `coefficients_config`)
    and the spin modes it found (or None)."""
    tic = time.perf_counter()
    res = calibration.fit(
        traj, init=frame, free=free, steps=args.steps, polish=args.polish, holdout=0.0, bounces=args.bounces
    )
    say(
        f"    fit on {len(traj)} trajectories in {time.perf_counter() - tic:.0f} s: "
        + ", ".join(f"{c.name} {c.before:.4g} -> {c.after:.4g}" for c in res.coefficients.values())
        + f"; rebound_vel_std {float(res.coefficients_config.rebound_vel_std):.3g}"
        + f", rebound_normal_std {float(res.coefficients_config.rebound_normal_std):.3g}"
    )
    modes = None if res.spin_prior is None else res.spin_prior.modes
    return res.params, res.coefficients_config, modes


def _score(test, params, plane, chunk, length, poly: bool, config=None):
    """`evaluate_set` on the held-out fold: arrays of every capture, one compile per set shape (the noise
    levels and `fusion_forget` are array leaves: another value is no new compile)."""
    res = ppjax.evaluate_set(
        test,
        params,
        plane=plane,
        config=config,
        chunk=chunk,
        min_length=length,
        baselines=("poly",) if poly else (),
    )
    arrays = dict(res["arrays"])
    arrays["nees"] = {k: res["summary"]["consistency"][f"hit_nees_{k}"] for k in ("fused", "unfiltered")}
    return arrays


def _pool(folds_out: list[dict], columns: list[str]) -> dict:
    """Pool every fold's captures: per lead bin, the median position error [m] and count over the captures
    where every column is valid; Table I means over the held-out trajectories used by every column."""
    errs = {c: [[] for _ in LEADS] for c in columns}
    t_errs = {c: [[] for _ in LEADS] for c in columns}
    table = {c: [] for c in columns}
    nees = {c: [] for c in columns}
    for out in folds_out:
        first = out[columns[0]]
        truth, lead = first["truth"], first["lead"]
        use = np.ones_like(first["use"])
        used = np.ones_like(first["used"])
        for c in columns:
            use &= out[c]["use"]
            used &= out[c]["used"]
            use &= out[c]["valid"]
        use &= used[:, None]
        bins = ppjax.lead_bins(np.where(np.isfinite(lead), lead, -1.0), LEADS) & use[..., None]
        for c in columns:
            hit = out[c]["hit"]
            pe = np.linalg.norm(hit[..., :3] - truth[:, None, :3], axis=-1)
            te = np.abs(hit[..., 3] - truth[:, None, 3])
            for b in range(len(LEADS)):
                errs[c][b].append(pe[bins[..., b]])
                t_errs[c][b].append(te[bins[..., b]])
            if out[c]["std"] is not None:
                table[c].append(out[c]["std"][used])
            if out[c].get("nees") is not None:
                nees[c].append(out[c]["nees"])
    result = {"lead_times": list(LEADS), "columns": {}}
    for c in columns:
        e = [np.concatenate(x) for x in errs[c]]
        te = [np.concatenate(x) for x in t_errs[c]]
        rec = {
            "n": [int(x.size) for x in e],
            "pos_median": [float(np.median(x)) if x.size else None for x in e],
            "pos_p90": [float(np.percentile(x, 90)) if x.size else None for x in e],
            "time_median": [float(np.median(x)) if x.size else None for x in te],
        }
        if table[c]:
            rows = np.concatenate(table[c])
            rec["table1_mean_std"] = dict(zip(AXES, np.nanmean(rows, axis=0).tolist()))
            rec["table1_n_trajectories"] = int(np.isfinite(rows[:, 3]).sum())
        if nees[c]:  # pooled over the folds, weighted by their counts (each fold's own captures)
            n_all = sum(x["n"] for x in nees[c])
            inside = sum(x["n"] * (x["inside"] or 0.0) for x in nees[c])
            rec["hit_nees_inside"] = inside / n_all if n_all else None
            rec["hit_nees_n"] = n_all
        result["columns"][c] = rec
    return result


def _columns_of(arrays: dict, tag: str, with_poly: bool, unfiltered: bool = True) -> dict:
    """Per column, what `_pool` needs: prediction, validity, Table I std rows, the shared truth and masks."""
    base = {k: arrays[k] for k in ("truth", "lead", "use", "used")}
    methods = arrays["methods"]
    cols = {
        f"{tag} fused": dict(
            base,
            hit=methods["fused"][0],
            valid=methods["fused"][1],
            std=arrays["table_fused"],
            nees=arrays["nees"]["fused"],
        ),
        f"{tag} unfiltered": dict(
            base,
            hit=methods["unfiltered"][0],
            valid=methods["unfiltered"][1],
            std=arrays["table_unfiltered"],
            nees=arrays["nees"]["unfiltered"],
        ),
    }
    if not unfiltered:
        del cols[f"{tag} unfiltered"]
    if with_poly:
        cols["polynomial"] = dict(
            base, hit=methods["polynomial"][0], valid=methods["polynomial"][1], std=None
        )
    return cols


def run_set(key: str, args, say) -> dict | None:
    folder, frame_file, plane, free_of = SETS[key]
    path = Path(args.data) / folder
    if not path.exists():
        say(f"{key}: {path} is absent, skipped")
        return None
    traj = ppjax.load_trajectories(path)
    frame = ppjax.load_params(ROOT / frame_file)
    n = len(traj)
    folds = _folds(n, args.folds, args.seed)
    chunk = max(f.size for f in folds)
    length = int(traj.t.shape[1])
    say(f"{key}: {n} trajectories, {args.folds} folds of {[f.size for f in folds]}")
    per_fold, fitted = [], []
    for i, test_idx in enumerate(folds):
        train_idx = np.setdiff1d(np.arange(n), test_idx)
        train, test = traj.select(train_idx), traj.select(test_idx)
        say(f"  fold {i + 1}/{args.folds}: fit on {train_idx.size}, score {test_idx.size}")
        out = dict(_columns_of(_score(test, frame, plane, chunk, length, True), "defaults", True))
        entry = {}
        fits = {}
        # Each rebound model fitted alike, scored with the filter settings its fit measured.
        for model in args.rebounds:
            fit, cfg, modes = _fit(
                train, dataclasses.replace(frame, rebound=model), free_of[model], args, say
            )
            fits[model] = (fit, cfg, modes)
            ball = ppjax.model_to_dict(ppjax.Model(fit, cfg))  # the model file's object: ball, "filter"
            filter_settings = ball.pop("filter")
            entry[model] = {"params": ball, "filter": filter_settings}
            arrays = _score(test, fit, plane, chunk, length, False, cfg)
            out.update(_columns_of(arrays, f"fitted {LABELS[model]}", False))
        fit, cfg, modes = fits[args.main]
        tag = f"fitted {LABELS[args.main]}"
        # The spin prior (the spin modes where they predict better), the sidespin scale, then the hitting
        # point's covariance scale, chosen on the fitting folds as `calibration fit` chooses them.
        fused_cfg, choices = calibration.tune(fit, cfg, train, plane, modes=modes)
        tuned = entry[args.main]
        if modes is not None:
            tuned["spin_modes"] = dict(modes.to_json(), choice=choices["spin_modes"].to_json())
            say("    " + modes.lines()[0] + ": " + ("used" if choices["spin_modes"].chosen else "not used"))
        for key, name in (
            ("sidespin", "sidespin_prior_scale"),
            ("hit_cov_scale", "hit_cov"),
        ):
            if name in choices:
                tuned[key] = choices[name].to_json()
                say("    " + choices[name].lines()[0])
        out.update(
            _columns_of(
                _score(test, fit, plane, chunk, length, False, fused_cfg), f"{tag}, fitted fusion", False
            )
        )
        variants = [(f"forget {f:g}", {"fusion_forget": f}) for f in args.forget]
        variants += [(f"lag {k:g}", {"fusion_lag": k}) for k in args.lag]
        for label, fields in variants:
            varied = dataclasses.replace(cfg, **{k: jnp.asarray(v) for k, v in fields.items()})
            arrays = _score(test, fit, plane, chunk, length, False, varied)
            out.update(_columns_of(arrays, f"{tag}, {label}", False, unfiltered=False))
        per_fold.append(out)
        fitted.append(entry)
        # Each fit, model and fusion setting leaves compiled programs behind; with several rebound models
        # they run the process out of memory maps. The next fold reloads what it needs from the disk cache.
        jax.clear_caches()
    columns = list(per_fold[0])
    pooled = _pool(per_fold, columns)
    pooled.update(name=key, n_trajectories=n, folds=args.folds, fitted=fitted, main=args.main)
    pooled["free"] = {m: free_of[m] for m in args.rebounds}
    return pooled


def format_set(res: dict) -> str:
    lines = [f"### {res['name']} ({res['n_trajectories']} trajectories, {res['folds']} folds, held-out)", ""]
    cols = res["columns"]
    head = "| lead | n | " + " | ".join(cols) + " |"
    lines += [head, "|" + "---|" * (len(cols) + 2)]
    for b, lead in enumerate(res["lead_times"]):
        n = next(iter(cols.values()))["n"][b]
        vals = [cols[c]["pos_median"][b] for c in cols]
        cells = ["-" if v is None else f"{100 * v:.2f} cm" for v in vals]
        lines.append(f"| {lead:.2f} s | {n} | " + " | ".join(cells) + " |")
    lines += ["", "| Table I: mean std | " + " | ".join(AXES) + " |", "|---|---|---|---|---|"]
    for c, rec in cols.items():
        if "table1_mean_std" in rec:
            s = rec["table1_mean_std"]
            cells = [f"{100 * s[a]:.2f} cm" for a in AXES[:3]] + [f"{1e3 * s['t']:.1f} ms"]
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += ["", "| hit NEES in its 95% band | fraction | captures |", "|---|---|---|"]
    for c, rec in cols.items():
        if rec.get("hit_nees_inside") is not None:
            lines.append(f"| {c} | {rec['hit_nees_inside']:.2f} | {rec['hit_nees_n']} |")
    return "\n".join(lines)


def data_parser(doc: str) -> argparse.ArgumentParser:
    """The command line of a script on the recorded sets: its docstring as the description, and `--data`."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    default = os.environ.get("PPJAX_DATA")  # no default outside the repository: a clone has no recordings
    parser.add_argument(
        "--data",
        default=default,
        required=default is None,
        help="folder of the recorded sets, spindoe/ and mpi_ball_prediction/, as benchmarks/get_data.py writes it "
        "(default: $PPJAX_DATA)",
    )
    return parser


def fold_parser(doc: str) -> argparse.ArgumentParser:
    """`data_parser` with the options of a script that calibrates on held-out folds of the recorded sets."""
    parser = data_parser(doc)
    parser.add_argument("--sets", default=",".join(SETS), help=f"which of {', '.join(SETS)}")
    parser.add_argument("--folds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=80, help="Adam steps of each fit")
    parser.add_argument("--polish", type=int, default=10, help="Levenberg-Marquardt iterations of each fit")
    return parser


def main(argv=None) -> int:
    parser = fold_parser(__doc__)
    parser.add_argument(
        "--forget",
        type=float,
        nargs="*",
        default=[0.05],
        help="also score the --main model with these fusion_forget values (the default config's is 0.9)",
    )
    parser.add_argument(
        "--lag",
        type=float,
        nargs="*",
        default=[10.0],
        help="also score the --main model with these fusion_lag values (the default config's is 0, off)",
    )
    parser.add_argument(
        "--rebounds",
        default=",".join(LABELS),
        help="the rebound models fitted and scored (BallParams.rebound), each a column",
    )
    parser.add_argument(
        "--main",
        default=ppjax.BallParams().rebound,
        help="the rebound model of the calibrated column, its fusion variants (default: BallParams' default)",
    )
    parser.add_argument(
        "--bounces",
        choices=("auto", "off"),
        default="auto",
        help="calibration.fit's rebound fit to the bounces (auto, its default) or the trajectory fit alone",
    )
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "real_data.json"))
    args = parser.parse_args(argv)
    args.rebounds = [m for m in args.rebounds.split(",") if m]
    for model in args.rebounds + [args.main]:
        if model not in LABELS:
            parser.error(f"unknown rebound model {model!r}; known: {', '.join(LABELS)}")
    if args.main not in args.rebounds:
        args.rebounds.append(args.main)
    say = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    ppjax.enable_compilation_cache()  # the command line's cache folder
    tic = time.perf_counter()
    results = []
    keys = [s for s in args.sets.split(",") if s]
    for key in keys:
        if key not in SETS:
            parser.error(f"unknown set {key!r}; known: {', '.join(SETS)}")
    for key in keys:
        res = run_set(key, args, say)
        if res is not None:
            results.append(res)
            print(format_set(res), "\n", flush=True)
    if not results:
        say(f"no recorded set found under {args.data}")
        return 1
    meta = {"command": " ".join(sys.argv), "elapsed_s": time.perf_counter() - tic, "config": "FilterConfig()"}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(ppjax.json_ready({"meta": meta, "sets": results}), indent=1) + "\n")
    say(f"wrote {args.out} ({meta['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
