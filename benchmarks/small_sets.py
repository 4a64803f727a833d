"""The user's calibration on small, low-rate recordings: does `calibration fit` ever make prediction worse?

A user records a few dozen shots, often with a slower camera, calibrates on some of them with the command's
default options and tracks the others. This script repeats that on the recorded sets under `--data`: for
each set, each capture rate of `--rates` (`native`, or a rate in Hz: every trajectory thinned to the capture
nearest each tick of that clock, so the jitter of the recording stays) and each of `--draws` random draws,
`--n-fit` trajectories are calibrated exactly as `python -m ppjax.calibration fit IN --init FRAME --out P.json`
does it (its own parser's defaults, the set's frame file and plane as in `real_data.py`), and `--n-score`
other trajectories are tracked with the frame file and with the model file the command wrote (the better
of the starting and the fitted files by its own held-out check).

Printed and written to `--out`: per set and rate, pooled over the draws on the same captures, the median
error of the hitting point [cm] against lead for the frame file (fused, unfiltered) and the written file
(fused, unfiltered) on the captures where all four predict, and the written file's fused point beside the
polynomial baseline on the captures where both predict; per draw, which file was written and the written
file's fused median over the frame file's at each lead.

    python benchmarks/get_data.py --out DIR     # the recorded sets into DIR, once (docs/data.md)
    python benchmarks/small_sets.py --data DIR
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the command line's precision; this script is an application

import ppjax  # noqa: E402
from benchmarks.real_data import LEADS, SETS, _columns_of, _pool, _score, data_parser  # noqa: E402
from ppjax.calibration import build_parser, run_fit  # noqa: E402

FILES = ["frame file fused", "frame file unfiltered", "written file fused", "written file unfiltered"]


def thin(traj: ppjax.Trajectories, rate: float) -> ppjax.Trajectories:
    """Each trajectory's captures nearest the ticks of a `rate` [Hz] clock started at its first capture (one
    capture per tick at most, none further than half a tick away)."""
    items = []
    for i in range(len(traj)):
        t, pos = traj.t[i][traj.mask[i]], traj.pos[i][traj.mask[i]]
        ticks = np.arange(t[0], t[-1] + 0.5 / rate, 1.0 / rate)
        nearest = np.abs(t[None, :] - ticks[:, None]).argmin(axis=1)
        close = np.abs(t[nearest] - ticks) <= 0.5 / rate
        keep = np.unique(nearest[close])
        items.append((t[keep], pos[keep]))
    return ppjax.stack_trajectories(items, list(traj.names), spin=traj.spin)


def _calibrate(fit_set, frame_file: str, plane, folder: Path, say):
    """`python -m ppjax.calibration fit` on `fit_set` with its default options: the model file's path and which
    file it wrote, with the held-out check's scores."""
    data, out = folder / "fit.npz", folder / "model.json"
    ppjax.save_trajectories(fit_set, data)
    argv = ["fit", str(data), "--init", str(ROOT / frame_file), "--out", str(out)]
    if plane is not None:
        argv += ["--plane", ",".join(f"{v:g}" for v in plane)]
    log = []
    with contextlib.redirect_stderr(io.StringIO()):  # the fit's progress bars
        res, written = run_fit(build_parser().parse_args(argv), log.append, progress=False)
    v = res.validation
    say(
        f"    wrote the {written} file; held-out scores: starting {100 * v.scores[0]:.2f}, fitted "
        f"{100 * v.scores[1]:.2f}, coefficients {100 * v.scores[2]:.2f} cm"
    )
    check = v.to_json()
    return out, {"written": written, "check": check, "log": log}


def _ratios(cols: dict, a: str, b: str) -> list:
    """Per lead, column `a`'s median over column `b`'s (None where a bin is empty)."""
    ma, mb = cols[a]["pos_median"], cols[b]["pos_median"]
    return [None if x is None or y is None or y == 0 else x / y for x, y in zip(ma, mb)]


def run_rate(key: str, traj, rate, args, say) -> dict:
    _, frame_file, plane, _ = SETS[key]
    frame = ppjax.load_params(ROOT / frame_file)
    sub = traj if rate == "native" else thin(traj, float(rate))
    n_need = args.n_fit + args.n_score
    per_draw, draws = [], []
    for d in range(args.draws):
        rows = np.random.default_rng([args.seed, d]).permutation(len(sub))[:n_need]
        fit_set, score_set = sub.select(np.sort(rows[: args.n_fit])), sub.select(np.sort(rows[args.n_fit :]))
        say(
            f"  {key} at {_rate(rate)}, draw {d + 1}/{args.draws}: calibrate on {args.n_fit}, score {args.n_score}"
        )
        tic = time.perf_counter()
        with tempfile.TemporaryDirectory() as folder:
            path, info = _calibrate(fit_set, frame_file, plane, Path(folder), say)
            params, config = ppjax.load_params(path), ppjax.load_config(path)
            info["model"] = json.loads(path.read_text())
        length, chunk = int(score_set.t.shape[1]), args.n_score
        out = dict(_columns_of(_score(score_set, frame, plane, chunk, length, True), "frame file", True))
        out.update(
            _columns_of(_score(score_set, params, plane, chunk, length, False, config), "written file", False)
        )
        one = _pool([out], FILES)
        info["written_over_frame"] = _ratios(one["columns"], "written file fused", "frame file fused")
        info["seconds"] = time.perf_counter() - tic
        say(
            "    written / frame file, fused, per lead: "
            + " ".join(_fmt(r) for r in info["written_over_frame"])
        )
        per_draw.append(out)
        draws.append(info)
        jax.clear_caches()  # each draw's fits leave compiled programs behind
    # The files on the captures where all four predict; the polynomial (it needs captures since the bounce,
    # and at a low rate it predicts at fewer of them) beside the written file, on theirs.
    pooled = _pool(per_draw, FILES)
    poly = _pool(per_draw, ["written file fused", "polynomial"])["columns"]
    pooled["against_polynomial"] = {
        "n": poly["polynomial"]["n"],
        "polynomial": poly["polynomial"]["pos_median"],
        "written_fused": poly["written file fused"]["pos_median"],
    }
    pooled.update(set=key, rate=rate, n_fit=args.n_fit, n_score=args.n_score, draws=draws)
    pooled["median_dt"] = float(np.nanmedian(np.where(sub.mask[:, 1:], np.diff(sub.t, axis=1), np.nan)))
    return pooled


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def _rate(rate: str) -> str:
    return "the native rate" if rate == "native" else f"{rate} Hz"


def _cm(x) -> str:
    return "-" if x is None else f"{100 * x:.2f}"


def format_rate(res: dict) -> str:
    cols, poly = res["columns"], res["against_polynomial"]
    rate = _rate(res["rate"])
    lines = [
        f"### {res['set']}, {rate} (median interval {1e3 * res['median_dt']:.1f} ms): calibrated on "
        f"{res['n_fit']}, scored on {res['n_score']}, {len(res['draws'])} draws pooled [cm]",
        "",
        "| lead | n | " + " | ".join(cols) + " | n | written file fused | polynomial |",
        "|" + "---|" * (len(cols) + 5),
    ]
    for b, lead in enumerate(res["lead_times"]):
        n = next(iter(cols.values()))["n"][b]
        cells = [_cm(cols[c]["pos_median"][b]) for c in cols]
        cells += [str(poly["n"][b]), _cm(poly["written_fused"][b]), _cm(poly["polynomial"][b])]
        lines.append(f"| {lead:.2f} s | {n} | " + " | ".join(cells) + " |")
    leads = " / ".join(f"{x:g}" for x in LEADS)
    lines += ["", f"| draw | written | written / frame file, fused, {leads} s |", "|---|---|---|"]
    for d, info in enumerate(res["draws"]):
        ratios = " / ".join(_fmt(r) for r in info["written_over_frame"])
        lines.append(f"| {d + 1} | {info['written']} | {ratios} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = data_parser(__doc__)
    parser.add_argument("--sets", default=",".join(SETS), help=f"which of {', '.join(SETS)}")
    parser.add_argument("--rates", default="native,60", help="capture rates: 'native' or Hz, comma-separated")
    parser.add_argument(
        "--draws", type=int, default=3, help="random draws of the trajectories per set and rate"
    )
    parser.add_argument("--n-fit", type=int, default=17, help="trajectories calibrated on")
    parser.add_argument("--n-score", type=int, default=17, help="other trajectories scored")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "small_sets.json"))
    args = parser.parse_args(argv)
    keys = [s for s in args.sets.split(",") if s]
    for key in keys:
        if key not in SETS:
            parser.error(f"unknown set {key!r}; known: {', '.join(SETS)}")
    rates = [r for r in args.rates.split(",") if r]
    for r in rates:
        if r != "native" and not (r.replace(".", "", 1).isdigit() and float(r) > 0):
            parser.error(f"a rate is 'native' or a positive number of Hz, got {r!r}")
    say = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    ppjax.enable_compilation_cache()
    tic = time.perf_counter()
    results = []
    for key in keys:
        path = Path(args.data) / SETS[key][0]
        if not path.exists():
            say(f"{key}: {path} is absent, skipped")
            continue
        traj = ppjax.load_trajectories(path)
        if len(traj) < args.n_fit + args.n_score:
            parser.error(f"{key} has {len(traj)} trajectories, fewer than --n-fit + --n-score")
        for rate in rates:
            res = run_rate(key, traj, rate, args, say)
            results.append(res)
            print(format_rate(res), "\n", flush=True)
    if not results:
        say(f"no recorded set found under {args.data}")
        return 1
    meta = {"command": " ".join(sys.argv), "elapsed_s": time.perf_counter() - tic}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(ppjax.json_ready({"meta": meta, "sets": results}), indent=1) + "\n")
    say(f"wrote {args.out} ({meta['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
