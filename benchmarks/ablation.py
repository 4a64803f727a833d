"""What each step of `ppjax calibrate` earns: the full calibration, each step switched off in turn, all off.

For each recorded set under `--data` (SpinDOE and MPI, as `real_data.py`: the set's frame file, plane and the
free coefficients of its speed-rebound fit), the trajectories are split into `--folds` seeded folds; each
fold is calibrated on the others with `ppjax.calibration.fit` and `ppjax.calibration.tune` (what `ppjax
calibrate` runs before its held-out check; both given the set's plane, as `ppjax calibrate --plane`, so that
the fit's choices are scored where the held-out fold is) and scored on itself with `ppjax.evaluate_set`. The
variants:

- `full`: every step (`fit`, then `tune` with the spin modes where found, the acceleration noise after the
  bounce and the sidespin prior's scale);
- `bounces off` (`--bounces off`): the trajectory fit alone, no contact height, no rebound fit to the
  bounces;
- `noise off` (`--noise none`): the fitted coefficients with the starting filter settings and what the fit
  measured (`FitResult.coefficients_config`);
- `sidespin off` (`--sidespin off`), `after-bounce off` (`--after-bounce off`), `spin mixture off`
  (`--spin-mixture off`): `tune` without that step;
- `hit cov off` (`--hit-cov off`): the full file with the hit covariance back at the starting file's (the
  start of its `Choice`; it is chosen last, so this is the file `tune` gives without it). The recorded run's
  `fusion off` also took back the fusion's memory, which `tune` then chose too (it chose the starting file's
  on every fold);
- `all off`: the trajectory fit alone with the starting filter settings and the measured spin prior mean.

So two fits per fold (bounces on and off): the others switch off steps that come after the coefficients. Per
set, pooled over the folds on the captures where every variant predicts: the median fused hitting-point error
per lead (0.05-0.4 s) and the fraction of the fused hit NEES inside its 95% band (the hit covariance moves no
point: only the NEES shows it). Per step, its gain at each lead (`1 - full / off`) and the rule's verdict: a
step pays where it improves some lead by at least 3% on a set and on no set costs more at one lead than it
gains at its best. Each variant's wall time (its fit and its `tune`) and the trajectory count are recorded;
`--cli-n N` also times `ppjax calibrate` with its defaults (held-out check included) on N SpinDOE
trajectories (`--timing-only`: that alone, written into the `--out` JSON of an earlier run).

    python benchmarks/ablation.py --data DIR
    python benchmarks/ablation.py --data DIR --timing-only
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the command line's precision; this script is an application

import json  # noqa: E402

import ppjax  # noqa: E402
from benchmarks import _common  # noqa: E402
from benchmarks.real_data import LEADS, SETS, _columns_of, _folds, _pool, _score, fold_parser  # noqa: E402
from ppjax import calibration  # noqa: E402

VARIANTS = (
    "full",
    "bounces off",
    "noise off",
    "sidespin off",
    "after-bounce off",
    "spin mixture off",
    "hit cov off",
    "all off",
)
GAIN = 0.03  # the rule: a step must improve some lead by this fraction
HIT_COV_FIELDS = ("hit_cov",)  # the choices `hit cov off` takes back


def _timed(f, *args, **kwargs):
    tic = time.perf_counter()
    out = f(*args, **kwargs)
    return out, time.perf_counter() - tic


def _tune(params, config, train, plane, modes, **kw):
    (cfg, choices), seconds = _timed(calibration.tune, params, config, train, plane, modes=modes, **kw)
    return cfg, choices, seconds


def _summary(choices: dict) -> dict:
    return {name: c.labels[c.chosen] for name, c in choices.items()}


def fold_variants(train, frame, free, plane, args, say) -> tuple[dict, dict]:
    """Each variant's `(params, config)` fitted on `train`, and per variant its seconds and choices."""
    fit_kw = dict(init=frame, free=free, steps=args.steps, polish=args.polish, holdout=0.0, plane=plane)
    fa, t_a = _timed(calibration.fit, train, **fit_kw)
    fb, t_b = _timed(calibration.fit, train, bounces="off", **fit_kw)
    say(f"    fits: bounces auto {t_a:.0f} s, bounces off {t_b:.0f} s")
    modes_a = None if fa.spin_prior is None else fa.spin_prior.modes
    modes_b = None if fb.spin_prior is None else fb.spin_prior.modes
    models, info = {}, {}

    def add(name, params, config, seconds, choices=None):
        models[name] = (params, config)
        info[name] = {"seconds": seconds, "choices": _summary(choices or {})}
        say(f"    {name}: {seconds:.0f} s; {info[name]['choices']}")

    cfg, full_choices, t = _tune(fa.params, fa.filter_config, train, plane, modes_a)
    add("full", fa.params, cfg, t_a + t, full_choices)
    cfg, ch, t = _tune(fb.params, fb.filter_config, train, plane, modes_b)
    add("bounces off", fb.params, cfg, t_b + t, ch)
    cfg, ch, t = _tune(fa.params, fa.coefficients_config, train, plane, modes_a)
    add("noise off", fa.params, cfg, t_a + t, ch)
    cfg, ch, t = _tune(fa.params, fa.filter_config, train, plane, modes_a, widen=False)
    add("sidespin off", fa.params, cfg, t_a + t, ch)
    cfg, ch, t = _tune(fa.params, fa.filter_config, train, plane, modes_a, after_bounce=False)
    add("after-bounce off", fa.params, cfg, t_a + t, ch)
    if modes_a is not None:
        cfg, ch, t = _tune(fa.params, fa.filter_config, train, plane, None)
        add("spin mixture off", fa.params, cfg, t_a + t, ch)
    else:  # no modes found: nothing to switch off
        add("spin mixture off", *models["full"], info["full"]["seconds"], full_choices)
    start = {
        k: v
        for name in HIT_COV_FIELDS
        if name in full_choices
        for k, v in full_choices[name].candidates[0].items()
    }
    no_hit_cov = dataclasses.replace(models["full"][1], **start)
    rest = {k: v for k, v in full_choices.items() if k not in HIT_COV_FIELDS}
    add("hit cov off", fa.params, no_hit_cov, info["full"]["seconds"], rest)
    add("all off", fb.params, fb.coefficients_config, t_b)
    info["n_train"] = len(train)
    return models, info


def gains(columns: dict) -> dict:
    """Per step, `1 - full / off` at each lead (positive: the step helps), from pooled medians."""
    full = columns["full"]["pos_median"]
    out = {}
    for v in VARIANTS[1:]:
        off = columns[v]["pos_median"]
        out[v] = [None if a is None or b is None or b == 0 else 1.0 - a / b for a, b in zip(full, off)]
    return out


def verdicts(sets: list[dict]) -> dict:
    """Per step: the rule (module docstring) over the sets."""
    out = {}
    for v in VARIANTS[1:-1]:
        per_set = {}
        for res in sets:
            g = [x for x in res["gains"][v] if x is not None]
            best, worst = (max(g), min(g)) if g else (0.0, 0.0)
            per_set[res["name"]] = {
                "best_gain": best,
                "worst_gain": worst,
                "costs_more": -worst > max(best, 0),
            }
        improves = any(s["best_gain"] >= GAIN for s in per_set.values())
        costs = any(s["costs_more"] for s in per_set.values())
        out[v] = dict(per_set, pays=improves and not costs)
    return out


def run_set(key: str, args, say) -> dict | None:
    folder, frame_file, plane, free_of = SETS[key]
    path = Path(args.data) / folder
    if not path.exists():
        say(f"{key}: {path} is absent, skipped")
        return None
    traj = ppjax.load_trajectories(path)
    if args.max_n and len(traj) > args.max_n:
        traj = traj.select(np.sort(np.random.default_rng(args.seed).permutation(len(traj))[: args.max_n]))
    frame = ppjax.load_params(ROOT / frame_file)
    n = len(traj)
    folds = _folds(n, args.folds, args.seed)
    chunk, length = max(f.size for f in folds), int(traj.t.shape[1])
    say(f"{key}: {n} trajectories, {args.folds} folds of {[f.size for f in folds]}")
    per_fold, fold_info = [], []
    for i, test_idx in enumerate(folds):
        train_idx = np.setdiff1d(np.arange(n), test_idx)
        train, test = traj.select(train_idx), traj.select(test_idx)
        fold_plane = None if plane is None else np.asarray(plane, np.float64)
        say(f"  fold {i + 1}/{args.folds}: calibrate on {train_idx.size}, score {test_idx.size}")
        models, info = fold_variants(train, frame, free_of["speed"], fold_plane, args, say)
        out = {}
        for name in VARIANTS:
            params, config = models[name]
            arrays = _score(test, params, fold_plane, chunk, length, False, config)
            out.update({name: c for c in _columns_of(arrays, name, False, unfiltered=False).values()})
        per_fold.append(out)
        fold_info.append(info)
        jax.clear_caches()  # each fold's fits and files leave compiled programs behind
    pooled = _pool(per_fold, list(VARIANTS))
    pooled.update(name=key, n_trajectories=n, folds=args.folds, per_fold=fold_info)
    pooled["gains"] = gains(pooled["columns"])
    return pooled


def time_cli(args, say) -> dict | None:
    """`ppjax calibrate` with its defaults on `args.cli_n` SpinDOE trajectories: its wall time."""
    folder, frame_file, plane, _ = SETS["spindoe"]
    path = Path(args.data) / folder
    if not path.exists() or not args.cli_n:
        return None
    traj = ppjax.load_trajectories(path)
    sub = traj.select(np.sort(np.random.default_rng(args.seed).permutation(len(traj))[: args.cli_n]))
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "set.npz"
        ppjax.save_trajectories(sub, data)
        argv = ["fit", str(data), "--init", str(ROOT / frame_file), "--out", str(Path(tmp) / "model.json")]
        parsed = calibration.build_parser().parse_args(argv)
        with contextlib.redirect_stderr(io.StringIO()):
            (res, written), seconds = _timed(calibration.run_fit, parsed, lambda line: None, progress=False)
    say(f"ppjax calibrate on {len(sub)} SpinDOE trajectories (defaults): {seconds:.0f} s, wrote {written}")
    return {"n": len(sub), "seconds": seconds, "written": written, "machine": _common.machine()}


def format_set(res: dict) -> str:
    cols = res["columns"]
    lines = [f"### {res['name']} ({res['n_trajectories']} trajectories, {res['folds']} folds, held-out)", ""]
    lines += ["| lead | n | " + " | ".join(cols) + " |", "|" + "---|" * (len(cols) + 2)]
    for b, lead in enumerate(res["lead_times"]):
        cells = [
            "-" if cols[c]["pos_median"][b] is None else f"{100 * cols[c]['pos_median'][b]:.2f}" for c in cols
        ]
        lines.append(f"| {lead:.2f} s | {cols['full']['n'][b]} | " + " | ".join(cells) + " |")
    nees = [cols[c].get("hit_nees_inside") for c in cols]
    lines.append("| NEES in band | | " + " | ".join("-" if x is None else f"{x:.2f}" for x in nees) + " |")
    seconds = [np.mean([f[c]["seconds"] for f in res["per_fold"]]) for c in cols]
    lines.append("| seconds per fold | | " + " | ".join(f"{s:.0f}" for s in seconds) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = fold_parser(__doc__)
    parser.add_argument(
        "--max-n", type=int, default=0, help="at most this many trajectories per set (0: all)"
    )
    parser.add_argument(
        "--cli-n",
        type=int,
        default=100,
        help="time `ppjax calibrate` on this many SpinDOE trajectories (0: no)",
    )
    parser.add_argument("--timing-only", action="store_true", help="only time `ppjax calibrate` (--cli-n)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ablation.json"))
    args = parser.parse_args(argv)
    say = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    if args.timing_only:
        out = json.loads(Path(args.out).read_text())
        out["calibrate_timing"] = dict(time_cli(args, say), command=" ".join(sys.argv))
        Path(args.out).write_text(json.dumps(ppjax.json_ready(out), indent=1) + "\n")
        return 0
    keys = [s for s in args.sets.split(",") if s]
    for key in keys:
        if key not in SETS:
            parser.error(f"unknown set {key!r}; known: {', '.join(SETS)}")
    ppjax.enable_compilation_cache()
    tic = time.perf_counter()
    results = []
    for key in keys:
        res = run_set(key, args, say)
        if res is not None:
            results.append(res)
            print(format_set(res), "\n", flush=True)
    if not results:
        say(f"no recorded set found under {args.data}")
        return 1
    rule = verdicts(results)
    for v, r in rule.items():
        say(f"{v}: {'pays' if r['pays'] else 'does not pay'} {r}")
    cli = time_cli(args, say)
    meta = {"command": " ".join(sys.argv), "elapsed_s": time.perf_counter() - tic, "leads": list(LEADS)}
    meta["machine"] = _common.machine()
    out = {"meta": meta, "sets": results, "rule": rule, "calibrate_timing": cli}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(ppjax.json_ready(out), indent=1) + "\n")
    say(f"wrote {args.out} ({meta['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
