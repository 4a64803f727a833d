"""Part B's wider sidespin prior against a larger sidespin kick, held out on SpinDOE's folds.

The table of benchmarks/results/sidespin_prior.md. For each fold of the given
`benchmarks/real_data.py` results (`--results`: the fold splits of their seeds), the fold's fitted speed-model
file as the results hold it (`fitted[i]["speed"]`: the coefficients and the filter settings fitted on the other
fold) with the bounce fit's kick (`kick.candidates[0]`) predicts the held-out fold, for each variant of
`VARIANTS`: the kick times a factor and `FilterConfig.sidespin_prior_scale`. Per lead bin (0.05 to 0.4 s) the
median error of the per-capture prediction `H_k`, pooled over every fold on the captures where every variant
and the polynomial baseline predict (as `real_data.py` pools them). The numbers go to stdout and to `--out` (JSON).

    python benchmarks/get_data.py --out DIR     # the recorded sets into DIR, once (docs/data.md)
    python benchmarks/sidespin_prior.py --data DIR
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the CLI's precision; this script is an application

import ppjax  # noqa: E402
from benchmarks.real_data import _folds, data_parser  # noqa: E402

LEADS = tuple(round(0.05 * k, 2) for k in range(1, 9))  # bin centres [s], bins of `ppjax.LEAD_WIDTH`
# (label, factor on the bounce fit's kick, sidespin_prior_scale)
VARIANTS = (
    ("the filter's own posterior", 1.0, 1.0),
    ("twice the bounce fit's kick", 2.0, 1.0),
    ("sidespin prior 3x wider", 1.0, 3.0),
    ("sidespin prior 10x wider", 1.0, 10.0),
    ("sidespin prior 30x wider", 1.0, 30.0),
    ("3x wider and twice the kick", 2.0, 3.0),
)
RESULTS = ("real_data_spindoe_seed1.json", "real_data_spindoe_seed2.json")


def _fold_errors(test, entry, chunk, length):
    """Per variant, `(lead, error, valid)` of every capture of the held-out fold `test`."""
    model = ppjax.model_from_dict({**entry["params"], "filter": entry["filter"]})
    params, config = model.params, model.config
    first = entry["kick"]["candidates"][0] if "kick" in entry else float(params.a_side)
    kick = first["a_side"] if isinstance(first, dict) else first  # a `calibration.Choice`'s, or older JSON
    out = []
    for _, factor, scale in VARIANTS:
        p = dataclasses.replace(params, a_side=jnp.asarray(kick * factor))
        c = dataclasses.replace(config, sidespin_prior_scale=jnp.asarray(scale))
        arrays = ppjax.evaluate_set(test, p, config=c, chunk=chunk, min_length=length, baselines=("poly",))[
            "arrays"
        ]
        hit, valid = arrays["methods"]["unfiltered"]
        error = np.linalg.norm(hit[..., :3] - arrays["truth"][:, None, :3], axis=-1)
        # The captures `real_data.py` pools: where the polynomial baseline predicts too.
        use = arrays["use"] & arrays["used"][:, None] & valid & arrays["methods"]["polynomial"][1]
        out.append((arrays["lead"], error, use))
    return out


def run(data: Path, results: list[Path], say) -> dict:
    traj = ppjax.load_trajectories(data / "spindoe")
    n, length = len(traj), int(traj.t.shape[1])
    pooled = [[[] for _ in LEADS] for _ in VARIANTS]
    for path in results:
        res = json.loads(path.read_text())
        seed = int(res["meta"]["command"].split("--seed ")[1].split()[0])
        fitted = next(s for s in res["sets"] if s["name"] == "spindoe")["fitted"]
        folds = _folds(n, len(fitted), seed)
        for i, test_idx in enumerate(folds):
            say(f"{path.name}: held-out fold {i + 1}/{len(folds)} ({test_idx.size} trajectories)")
            runs = _fold_errors(traj.select(test_idx), fitted[i]["speed"], max(f.size for f in folds), length)
            lead = runs[0][0]
            use = np.logical_and.reduce([u for _, _, u in runs])
            bins = ppjax.lead_bins(np.where(np.isfinite(lead), lead, -1.0), LEADS) & use[..., None]
            for v, (_, error, _) in enumerate(runs):
                for b in range(len(LEADS)):
                    pooled[v][b].append(error[bins[..., b]])
    medians = {
        label: [float(np.median(np.concatenate(x))) for x in pooled[v]]
        for v, (label, _, _) in enumerate(VARIANTS)
    }
    counts = [int(np.concatenate(x).size) for x in pooled[0]]
    return {
        "lead_times": list(LEADS),
        "n": counts,
        "pos_median": medians,
        "results": [p.name for p in results],
    }


def format_table(out: dict) -> str:
    head = "| Part B before the bounce | " + " | ".join(f"{t:g}" for t in out["lead_times"]) + " |"
    lines = [head, "|---" * (len(out["lead_times"]) + 1) + "|"]
    for label, row in out["pos_median"].items():
        lines.append(f"| {label} | " + " | ".join(f"{100 * x:.2f}" for x in row) + " |")
    lines.append("| captures | " + " | ".join(str(k) for k in out["n"]) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = data_parser(__doc__)
    parser.add_argument(
        "--results",
        nargs="*",
        default=[str(ROOT / "benchmarks" / "results" / r) for r in RESULTS],
        help="benchmarks/real_data.py results whose SpinDOE folds are scored",
    )
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "sidespin_prior.json"))
    args = parser.parse_args(argv)
    data = Path(args.data)
    if not (data / "spindoe").exists():
        print(f"{data / 'spindoe'} is absent: nothing to score")
        return 0
    out = run(data, [Path(r) for r in args.results], lambda line: print(line, flush=True))
    print(format_table(out))
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
