"""The plain-text report of a `FitResult`."""

from __future__ import annotations

import dataclasses
import math

import ppjax


def _num(x: float) -> str:
    if not math.isfinite(x):
        return "inf" if x > 0 else ("nan" if x != x else "-inf")
    return f"{x:.5g}"


def format_report(res) -> str:
    st = res.settings
    lines = []
    head = f"calibration ({res.loss} loss"
    if res.loss == "fit":
        head += f", {st['robust']} at {st['delta']:g} x {1e3 * st['meas_std']:g} mm"
    head += f"): {st['n_used']} of {st['n_fit']} trajectories fitted"
    if res.holdout.size:
        head += f", {res.holdout.size} held out"
    head += f"; {res.elapsed_s:.1f} s"
    lines.append(head)
    spin = {"measured": "measured", "truth": "synthetic truth", "none": "none"}[res.spin_source]
    if res.loss == "fit":
        mode = f"spin mode {st['spin_mode']}"
        if st["spin_mode"] == "prior":
            mode += f" (prior std {st['spin_std']:g} rad/s)"
    else:
        mode = f"filter spin mode {res.config.spin_mode}"
    lines.append(f"known spin: {spin}; {mode}")
    if res.n_bounced >= 0:
        lines.append(f"trajectories whose fitted flight bounces: {res.n_bounced} of {st['n_used']}")
    if res.excluded.size:
        shown = ", ".join(res.excluded[:8]) + (" ..." if res.excluded.size > 8 else "")
        lines.append(f"left out (model cannot follow them): {res.excluded.size}: {shown}")
    lines.append("")
    lines.append(
        f"{'coefficient':<16}{'before':>11}  ->{'after':>11} {'± sigma':>11} {'(rel)':>8}"
        f"  {'laplace':>9} {'per-traj':>9} {'prior':>17}  note"
    )
    for c in res.coefficients.values():
        rel = c.rel_sigma
        rel_s = f"({100 * rel:.2g}%)" if math.isfinite(rel) else "(inf)"
        prior = f"{_num(c.prior_mean)} ± {_num(c.prior_std)}" if math.isfinite(c.prior_std) else "none"
        flag = c.flag
        if math.isfinite(c.prior_std) and abs(c.after - c.prior_mean) > 3 * c.prior_std:
            away = f"{abs(c.after - c.prior_mean) / c.prior_std:.1f} prior sigma from the sourced value"
            flag = f"{flag}; {away}" if flag else away
        lines.append(
            f"{c.name:<16}{_num(c.before):>11}  ->{_num(c.after):>11} {'± ' + _num(c.sigma):>11} "
            f"{rel_s:>8}  {_num(c.sigma_laplace):>9} {_num(c.sigma_robust):>9} {prior:>17}  {flag}"
        )
    lines.append("")
    unit = {"fit": "per residual (noise units)", "hit": "per hitting-point coordinate (cm units)"}.get(
        res.loss, "per capture coordinate (-loglik)"
    )
    lines.append(f"loss {unit}: before {res.loss_before:.6g} -> after {res.loss_after:.6g}")
    for measured in (res.contact_fit, res.spin_prior, res.rebound_fit, res.residual_fit):
        lines.extend(measured.lines() if measured is not None else [])
    for choice in res.choices.values():
        lines.extend(choice.lines())
    if res.coefficients_choices:
        lines.append("chosen for the fitted coefficients with the starting filter settings:")
    for choice in res.coefficients_choices.values():
        lines.extend("  " + line for line in choice.lines())
    if res.validation is not None:
        lines.extend(res.validation.lines())
    for note in res.notes:
        lines.append(f"note: {note}")
    return "\n".join(lines)


def to_json(res) -> dict:
    """The report's numbers as a JSON-ready dict (`ppjax.json_ready`: non-finite numbers as None)."""
    scalars = "loss settings loss_before loss_after n_bounced spin_source elapsed_s notes".split()
    out = {k: getattr(res, k) for k in scalars}
    out["coefficients"] = {
        c.name: {k: v for k, v in dataclasses.asdict(c).items() if k != "name"}
        for c in res.coefficients.values()
    }
    out["excluded"] = [str(n) for n in res.excluded]
    if res.filter_config is not None:
        out["filter"] = ppjax.config_to_dict(res.filter_config)
    for key in ("contact_fit", "spin_prior", "rebound_fit", "residual_fit", "validation"):
        if getattr(res, key) is not None:
            out[key] = getattr(res, key).to_json()
    out["choices"] = {name: c.to_json() for name, c in res.choices.items()}
    out["coefficients_choices"] = {name: c.to_json() for name, c in res.coefficients_choices.items()}
    return ppjax.json_ready(out)
