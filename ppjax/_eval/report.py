"""The text report of an evaluation (`format_report`, the CLI's units: cm and ms) and its JSON form
(`json_ready`: every number SI)."""

from __future__ import annotations

import math

import numpy as np

from .metrics import AXES

__all__ = ["format_report", "json_ready"]


def json_ready(obj):
    """`obj` with NumPy scalars and arrays as Python numbers and lists, non-finite floats as None: what
    `json.dumps` writes as strict JSON (`evaluate_set`'s summary is already in this form)."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_ready(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    return obj


_SCALE = {"x": 1e2, "y": 1e2, "z": 1e2, "t": 1e3}
_SPEC = {"x": "7.3f", "y": "7.3f", "z": "7.3f", "t": "7.2f"}


def _fmt(v, scale=1.0, spec="7.2f"):
    return (
        " " * (int(spec.split(".")[0]) - 1) + "-"
        if v is None or not np.isfinite(v)
        else format(v * scale, spec)
    )


def _common_folder(names) -> str:
    """The folder prefix (ending in '/') that every name shares, '' if none."""
    if not names:
        return ""
    first = names[0]
    cut = first.rfind("/") + 1
    while cut > 0 and not all(n.startswith(first[:cut]) for n in names):
        cut = first.rfind("/", 0, cut - 1) + 1
    return first[:cut]


def format_report(summary: dict, rows: int = 11) -> str:
    """The text report of one set, as `ppjax evaluate` prints it: Table I (its first `rows` rows, mean,
    median), the lead-time table, consistency, spin error, and the account of trajectories and captures.

    `summary` is `evaluate_set(...)["summary"]`.
    """
    if not isinstance(summary, dict) or not {"table1", "lead_time", "trajectories"} <= set(summary):
        raise TypeError("format_report takes the summary of an evaluation: evaluate_set(...)['summary']")
    s = summary
    tr = s["trajectories"]
    plane = s["plane"].get("plane") or s["plane"]["source"]
    out = [f"== {s['name'] or 'set'}: {tr['used']} of {tr['total']} trajectories used"]
    out.append(f"   scored against: {s['reference']} ({s['reference_source']}); plane: {plane}")
    if s["plane"]["source"] == "rule":
        out.append(f"   plane rule: {s['plane']['rule']}")
    out += ["", *_table_one_lines(s["table1"], rows)]
    out += ["", *_lead_time_lines(s["lead_time"], s["reference"])]
    out += ["", *_consistency_lines(s["consistency"])]
    if s.get("spin") is not None:
        out += ["", *_spin_lines(s["spin"])]
    out += ["", *_account_lines(s["captures"], tr)]
    return "\n".join(out)


def _table_one_lines(t1: dict, rows: int) -> list[str]:
    out = ["Table I: std of the predicted hitting point per trajectory, unfiltered | fused [cm, ms]"]
    out.append(f"{'trajectory':>14} {'n':>4} " + " ".join(f"{a + ' unf':>7} {a + ' fus':>7}" for a in AXES))

    def line(label, n, unf, fus):
        return f"{label:>14} {n:>4} " + " ".join(
            f"{_fmt(unf[a], _SCALE[a], _SPEC[a])} {_fmt(fus[a], _SCALE[a], _SPEC[a])}" for a in AXES
        )

    prefix = _common_folder([r["name"] for r in t1["rows"]])
    for r in t1["rows"][:rows]:
        out.append(line(r["name"][len(prefix) :][-14:], r["n"], r["unfiltered"], r["fused"]))
    if len(t1["rows"]) > rows:
        out.append(f"{'...':>14} ({len(t1['rows']) - rows} more rows in --report)")
    if t1["rows"]:
        out.append(line("mean", "", t1["mean"]["unfiltered"], t1["mean"]["fused"]))
        out.append(line("median", "", t1["median"]["unfiltered"], t1["median"]["fused"]))
        out.append(line("mean RMSE", "", t1["mean_rmse"]["unfiltered"], t1["mean_rmse"]["fused"]))
        ab = t1["after_bounce"]
        if ab["n_trajectories"]:
            out.append(line("after bounce", "", ab["mean"]["unfiltered"], ab["mean"]["fused"]))
        fs = t1["fused_smaller"]
        out.append(
            "fused std below unfiltered in "
            + ", ".join(f"{a} {100 * fs[a]:.0f}%" for a in AXES if fs[a] is not None)
            + " of the trajectories ('after bounce': mean over the captures after the first bounce only)"
        )
    return out


def _lead_time_lines(lt: dict, reference: str) -> list[str]:
    names = list(lt["methods"])
    out = [f"Error against lead time, from the {reference}, on the captures where every method is valid:"]
    out.append("  each cell: |position error| median/p90 [cm], |time error| median [ms]")
    out.append(f"{'lead [s]':>8} {'n':>6} " + " ".join(f"{m[:20]:>20}" for m in names))
    for b, lead in enumerate(lt["lead_times"]):
        cells = []
        for m in names:
            r = lt["methods"][m]
            pos = f"{_fmt(r['pos_median'][b], 1e2, '6.2f')}/{_fmt(r['pos_p90'][b], 1e2, '6.2f')}"
            cells.append(f"{pos} {_fmt(r['time_median'][b], 1e3, '5.1f')}")
        out.append(f"{lead:8.2f} {lt['n_common'][b]:>6} " + " ".join(f"{c:>20}" for c in cells))

    def mean_cov(m):
        vals = [c for c in lt["methods"][m]["coverage"] if c is not None]
        return f"{np.mean(vals):.2f}" if vals else "-"

    out.append(
        "  coverage (valid / all captures, mean over bins): " + ", ".join(f"{m} {mean_cov(m)}" for m in names)
    )
    return out


def _consistency_lines(consistency: dict) -> list[str]:
    out = ["Consistency: fraction inside the two-sided 95% chi-square band (ideal 0.95), mean (ideal dof)"]
    labels = (
        ("state_nees", "state NEES (6 dof)"),
        ("nis", "innovation NIS (3 dof)"),
        ("hit_nees_unfiltered", "hit NEES unfiltered (3)"),
        ("hit_nees_fused", "hit NEES fused (3)"),
    )
    for key, label in labels:
        r = consistency.get(key)
        if r and r["n"]:
            out.append(
                f"  {label:<24} n={r['n']:>7} inside {r['inside']:.3f} above {r['above']:.3f} "
                f"below {r['below']:.3f} mean {r['mean']:7.2f} median {r['median']:6.2f}"
            )
    return out


def _spin_lines(sp: dict) -> list[str]:
    out = [f"Spin error [rad/s] against the {sp['source']}, at {sp['where']}:"]
    cols = ("n", "median", "p90", "rel", "angle", "perp", "|w|true", "|w|est")
    out.append(f"  {'|w| range':>14} " + " ".join(f"{c:>7}" for c in cols))
    for r in sp["bins"] + [sp["all"], sp["implausible"]]:
        lo, hi = r["range"]
        rng = ("all " if r is sp["all"] else "") + (f"{lo:.0f}-{hi:.0f}" if hi is not None else f">{lo:.0f}")
        vals = [r[k] for k in ("err_median", "err_p90", "rel_median", "angle_median", "perp_err_median")]
        vals += [r["true_mag_median"], r["est_mag_median"]]
        specs = ("7.0f", "7.0f", "7.2f", "7.0f", "7.0f", "7.0f", "7.0f")
        out.append(f"  {rng:>14} {r['n']:>7} " + " ".join(_fmt(v, 1, f) for v, f in zip(vals, specs)))
    out.append("  (rel: |error| / |w|; angle between the vectors [deg]; perp: the error across the velocity)")
    return out


def _account_lines(cap: dict, tr: dict) -> list[str]:
    out = [
        f"Captures: {cap['total']} in the set, {cap['in_used_trajectories']} in used trajectories, "
        f"{cap['before_crossing']} before the crossing, {cap['table1']} with a valid prediction (Table I)"
    ]
    out.append("  not in Table I: " + "; ".join(f"{k} {v}" for k, v in cap["left_out"].items()))
    if tr["left_out"]:
        out.append(f"Trajectories left out ({len(tr['left_out'])}):")
        out += [f"  {v:>4} {k}" for k, v in tr["left_out_counts"].items()]
        prefix = _common_folder([e["name"] for e in tr["left_out"]])
        shown = ", ".join(e["name"][len(prefix) :] for e in tr["left_out"][:20])
        more = " ..." if len(tr["left_out"]) > 20 else ""
        out.append(f"  {prefix}{{{shown}{more}}} (each with its reason in --report)")
    return out
