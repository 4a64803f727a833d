"""Batch evaluation over trajectory sets: the paper's Table I, error against lead time with baselines, filter
consistency, spin error, and an account of every trajectory and capture used or left out.

`evaluate_set` runs `track` over a set in fixed-size chunks and puts the pieces together, in named steps: the
reference crossing and the plane (`_data.truth`), the captures cut at the crossing, the tracker, the metrics
(`metrics`), the baselines (`baselines`), and the summary; `format_report` (`report`) prints it and `plots`
draws it (matplotlib, optional). Units: metres, seconds, rad/s; every number in the JSON form is SI.

Rules (the same for every trajectory, never tuned per trajectory):

- **The reference crossing** the predictions are scored against. Synthetic sets: the true crossing,
  `true_hit`. Real sets have no ground truth: the interpolated crossing of the captures
  (`crossing_from_captures`); it carries the cameras' noise, and the reports name it as such.
- **A plane for real sets without one**: `plane_rule` (0.15 s after the first bounce).
- **Table I** over the captures before the crossing where the unfiltered prediction `hit_raw` is valid; the
  fused `hit` on the same captures. **Lead time** bins of 0.05 s (`lead_bins`).
- **Baselines on the same captures**: the lead-time statistics of every method are taken over the captures of
  the bin where all methods have a valid prediction; each method's coverage is reported beside them.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import Counter

import numpy as np

from .._data.truth import FAR, PLANE_DELAY, crossing_from_captures, find_bounce, long_axis, plane_rule
from .baselines import polynomial_baseline
from .metrics import (
    AXES,
    fused_smaller,
    hit_axes,
    hit_nees,
    lead_time_stats,
    mean4,
    median4,
    nees,
    nees_band,
    spin_errors,
    table_one,
)
from .report import json_ready

__all__ = ["evaluate_set", "run_chunks"]

CHUNK = 1024  # trajectories per `track` call


def _progress_printer(enabled: bool):
    start = time.perf_counter()

    def say(msg):
        if enabled:
            print(f"[{time.perf_counter() - start:7.1f} s] {msg}", file=sys.stderr, flush=True)

    return say


def run_chunks(params, t, pos, mask, plane, config, spin, reduce, *, chunk=CHUNK, say=None, label=""):
    """`track` over the rows in chunks of `min(chunk, N)` trajectories, the last one padded to the same shape
    (one compile for the whole set; padding rows have no capture: a cheap "too_short"). `reduce(result,
    rows)` turns each chunk's `TrackResult` (padded) into a dict of arrays for the real rows `rows` (global
    indices); they are concatenated over the chunks. `track_concrete`: `track`, loaded from disk where the
    persistent compilation cache is on.
    """
    from .._data.chunks import chunk_bounds
    from .._run.batch import track_concrete as track
    from .._run.rows import pad_rows

    n = t.shape[0]
    if n == 0:
        return {}
    size = min(chunk, n)
    n_chunks = -(-n // size)
    plane = np.broadcast_to(np.asarray(plane, np.float64), (n, 4))
    spin = np.broadcast_to(np.zeros(3) if spin is None else np.asarray(spin, np.float64), (n, 3))
    parts = []
    tic0 = time.perf_counter()
    for c, (start, stop) in enumerate(chunk_bounds(n, size)):
        pad = lambda a, fill=None: pad_rows(a[start:stop], size, fill)  # noqa: E731
        res = track(params, pad(t), pad(pos), pad(mask, False), pad(plane), config=config, spin=pad(spin))
        parts.append(reduce(res, np.arange(start, stop)))
        if say is not None:
            say(
                f"{label}: {stop}/{n} trajectories ({c + 1}/{n_chunks} chunks, "
                f"{time.perf_counter() - tic0:.1f} s)"
            )
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _np(x, n):
    return np.asarray(x)[:n]


@dataclasses.dataclass
class _Scope:
    """What the steps of `evaluate_set` share: the set as scored. `reason` (N,) is `""` for a trajectory still
    used, else why it is left out (each step may add reasons)."""

    label: str
    names: list
    t: np.ndarray  # (N, T) the input's captures
    pos: np.ndarray
    mask: np.ndarray
    reason: np.ndarray
    synthetic: bool
    planes: np.ndarray = None  # (N, 4) per trajectory (a far plane where there is no reference)
    plane_source: str = ""
    truth: np.ndarray = None  # (N, 4) the reference crossing (NaN where none)
    have_truth: np.ndarray = None
    after: np.ndarray = None  # (N,) the first capture beyond the plane (-1: none, or a true crossing)
    reference: str = ""
    reference_source: str = ""
    bounce: np.ndarray = None  # (N,) the first bounce capture (-1: none)
    t_c: np.ndarray = None  # (N, T') the captures up to the crossing (padded to `min_length`)
    pos_c: np.ndarray = None
    mask_c: np.ndarray = None
    lead: np.ndarray = None  # (N, T') [s]
    before: np.ndarray = None  # (N, T') present captures before the crossing of a trajectory with one
    true_state: np.ndarray = None

    @property
    def n(self) -> int:
        return self.t.shape[0]

    @property
    def t_eff(self) -> int:
        return self.t_c.shape[1]

    @property
    def truth_safe(self) -> np.ndarray:
        return np.where(self.have_truth[:, None], self.truth, 0.0)


def _scope(traj, name: str) -> _Scope:
    label = name or "set"
    t = np.asarray(traj.t, np.float64)
    if t.shape[0] == 0:
        raise ValueError(f"{label}: the set holds no trajectory")
    return _Scope(
        label=label,
        names=[str(s) for s in traj.names],
        t=t,
        pos=np.asarray(traj.pos, np.float64),
        mask=np.asarray(traj.mask, bool),
        reason=np.full(t.shape[0], "", dtype=object),
        synthetic=traj.true_hit is not None,
    )


def _place_planes(s: _Scope, traj, params, plane) -> None:
    """The plane per trajectory: `plane`, else the set's own, else the plane rule."""
    from .._run.boundary import validate_plane

    if plane is not None:
        planes, s.plane_source = validate_plane(plane, s.n), "given"
    elif traj.plane is not None:
        planes, s.plane_source = validate_plane(traj.plane, s.n), "set"
    else:
        planes, plane_ok, plane_reason = plane_rule(params, s.t, s.pos, s.mask)
        s.plane_source = "rule"
        s.reason[~plane_ok] = plane_reason[~plane_ok]
    s.planes = np.broadcast_to(planes, (s.n, 4)).copy()


def _reference_crossing(s: _Scope, traj, params) -> None:
    """The crossing the predictions are scored against: the truth (synthetic) or the interpolated one."""
    if s.synthetic:
        s.truth = np.asarray(traj.true_hit, np.float64)
        s.have_truth = np.all(np.isfinite(s.truth), axis=1)
        s.after = np.full(s.n, -1)
        s.reason[(s.reason == "") & ~s.have_truth] = "no true crossing"
        s.reference, s.reference_source = "true crossing", "the set's true_hit"
    else:
        s.truth, s.after, s.have_truth, truth_reason = crossing_from_captures(s.t, s.pos, s.mask, s.planes)
        s.have_truth &= s.reason == ""
        none = (s.reason == "") & ~s.have_truth
        s.reason[none] = truth_reason[none]
        s.reference = "interpolated crossing"
        s.reference_source = "the captures either side of the plane, interpolated to it (not a ground truth)"
    s.planes[~s.have_truth] = np.concatenate([long_axis(params), [FAR]])


def _cut_at_crossing(s: _Scope, traj, params, min_length: int) -> None:
    """Only the captures up to the first one beyond the plane matter (the filter is causal): cut the rest, and
    pad to `min_length` captures."""
    n, length = s.t.shape
    s.bounce = find_bounce(params, s.t, s.pos, s.mask)
    last = np.where(s.mask.any(axis=1), length - 1 - np.argmax(s.mask[:, ::-1], axis=1), 0)
    need = np.where(s.after >= 0, s.after, np.where(s.have_truth | (s.bounce < 0), last, s.bounce))
    t_eff = int(need.max()) + 1
    keep = np.arange(length)[None, :] <= need[:, None]
    t_c, pos_c, mask_c = s.t[:, :t_eff], s.pos[:, :t_eff], (s.mask & keep)[:, :t_eff]
    if min_length > t_eff:
        extra = min_length - t_eff
        t_c = np.concatenate([t_c, np.repeat(t_c[:, -1:], extra, axis=1)], axis=1)
        pos_c = np.concatenate([pos_c, np.zeros((n, extra, 3))], axis=1)
        mask_c = np.concatenate([mask_c, np.zeros((n, extra), bool)], axis=1)
        t_eff = min_length
    s.t_c, s.pos_c, s.mask_c = t_c, pos_c, mask_c
    s.lead = s.truth[:, 3:4] - t_c
    s.before = mask_c & (s.lead > 0) & s.have_truth[:, None]
    if traj.true_state is not None:
        true_state = np.asarray(traj.true_state, np.float64)[:, :t_eff]
        s.true_state = np.concatenate([true_state, np.zeros((n, t_eff - true_state.shape[1], 6))], axis=1)


def _track_main(s: _Scope, params, config, spin, chunk, say) -> dict:
    """The tracker under evaluation, on every trajectory (`spin`: the set's measured spin priors, or None).
    Covariances are reduced chunk by chunk to NEES values, so that a big set never holds them all."""
    truth_safe = s.truth_safe

    def reduce_main(res, rows):
        st, m = res.steps, rows.size
        out = {
            "hit_raw": _np(st.hit_raw, m),
            "raw_valid": _np(st.hit_raw_valid, m),
            "hit": _np(st.hit, m),
            "fused_valid": _np(st.hit_valid, m),
            "state": _np(st.state, m),
            "spin": _np(st.spin, m),
            "filtered": _np(st.filtered, m),
            "accepted": _np(st.accepted, m),
            "nis": _np(st.nis, m),
        }
        for key in ("status", "n_used", "n_rejected", "n_missing", "n_out_of_order", "n_restarts"):
            out[key] = _np(getattr(res, key), m)
        tr, pl, bf = truth_safe[rows], s.planes[rows], s.before[rows]
        raw = hit_nees(out["hit_raw"], _np(st.hit_raw_cov, m), tr, pl)
        err, cov = hit_axes(out["hit"], _np(st.hit_cov, m), tr, pl)
        scored = out["fused_valid"] & bf
        out["nees_raw"] = np.where(out["raw_valid"] & bf, raw, np.nan)
        out["nees_fused"] = np.where(scored, nees(err, cov), np.nan)
        out["axes_err"] = np.where(scored[..., None], err, np.nan)
        out["axes_cov"] = np.where(scored[..., None, None], cov, np.nan)
        if s.true_state is not None:
            sel = out["accepted"] & out["filtered"] & s.mask_c[rows]
            err = out["state"] - s.true_state[rows][..., :6]
            out["nees_state"] = np.where(sel, nees(err, _np(st.state_cov, m)), np.nan)
        return out

    label = f"{s.label}: ppjax (spin {config.spin_mode})"
    return run_chunks(
        params,
        s.t_c,
        s.pos_c,
        s.mask_c,
        s.planes,
        config,
        spin,
        reduce_main,
        chunk=chunk,
        say=say,
        label=label,
    )


def _tables(s: _Scope, main: dict) -> tuple[dict, dict]:
    """Table I over the used trajectories' captures before the crossing, and over those after the first bounce
    only (the bounce, not the flight, limits a prediction made before it). Leaves out the trajectories the
    tracker failed on or with too few predictions."""
    from .._run.carry import STATUS_NAMES

    status_name = np.asarray(STATUS_NAMES, dtype=object)[main["status"]]
    tracked_bad = s.have_truth & (main["status"] != 0)
    s.reason[tracked_bad & (s.reason == "")] = np.array(
        [f"tracker status {name}" for name in status_name[tracked_bad]], dtype=object
    )
    args = (main["hit_raw"], main["raw_valid"], main["hit"], s.truth_safe)
    table = table_one(*args, s.before & (s.reason == "")[:, None])
    s.reason[(s.reason == "") & ~table["ok"]] = "fewer than 2 valid predictions before the crossing"
    table_post = table_one(*args, _after_bounce(s, _use(s)))
    return table, table_post


def _use(s: _Scope) -> np.ndarray:
    """(N, T') the captures that count: before the crossing, of a used trajectory."""
    return s.before & (s.reason == "")[:, None]


def _after_bounce(s: _Scope, use: np.ndarray) -> np.ndarray:
    return use & (np.arange(s.t_eff)[None, :] > np.where(s.bounce >= 0, s.bounce, s.t_eff)[:, None])


def _methods(s: _Scope, traj, params, config, main, baselines, chunk, say) -> dict:
    """Every method's `(hit (N, T', 4), valid (N, T'))`: the tracker's fused and unfiltered predictions and
    the baselines asked for (on the used trajectories)."""
    methods = {
        "fused": (main["hit"], main["fused_valid"]),
        "unfiltered": (main["hit_raw"], main["raw_valid"]),
    }
    evaluated = np.flatnonzero(s.reason == "")
    if "poly" in baselines:
        tic = time.perf_counter()
        methods["polynomial"] = polynomial_baseline(params, s.t_c, s.pos_c, s.mask_c, s.planes)
        say(f"{s.label}: polynomial baseline in {time.perf_counter() - tic:.1f} s")
    fixed = dataclasses.replace(config, spin_mode="fixed")

    def reduce_hit(res, rows):
        return {"hit": _np(res.steps.hit, rows.size), "valid": _np(res.steps.hit_valid, rows.size)}

    def run_on_used(spin, tag):
        hit = np.zeros((s.n, s.t_eff, 4))
        valid = np.zeros((s.n, s.t_eff), bool)
        if evaluated.size:
            e = evaluated
            args = (params, s.t_c[e], s.pos_c[e], s.mask_c[e], s.planes[e], fixed, spin[e], reduce_hit)
            out = run_chunks(*args, chunk=chunk, say=say, label=f"{s.label}: {tag}")
            hit[e], valid[e] = out["hit"], out["valid"]
        return hit, valid

    if "nospin" in baselines:
        methods["ekf_no_spin"] = run_on_used(np.zeros((s.n, 3)), "EKF without spin")
    if "oracle" in baselines and s.synthetic and traj.true_spin is not None:
        methods["oracle"] = run_on_used(np.asarray(traj.true_spin, np.float64), "oracle")
    return methods


def _consistency(s: _Scope, main: dict, use: np.ndarray) -> dict:
    accepted_all = main["accepted"] & s.mask_c
    used = s.reason == ""
    return {
        "nis": nees_band(main["nis"][accepted_all & (main["nis"] > 0)], 3),
        "hit_nees_unfiltered": nees_band(main["nees_raw"][use], 3),
        "hit_nees_fused": nees_band(main["nees_fused"][use], 3),
        "state_nees": nees_band(main["nees_state"][used], 6) if "nees_state" in main else None,
        "note": "band: two-sided 95% chi-square; NIS over accepted captures; hit NEES in the plane's "
        "coordinates (2 in-plane axes and t) over the Table I captures"
        + ("" if s.synthetic else ", against the interpolated crossing (its own noise included)"),
    }


def _spin_summary(s: _Scope, traj, main: dict) -> dict | None:
    """Spin error where spin is known: at the last accepted capture before the first bounce (else the last
    one)."""
    known = traj.true_spin if traj.true_spin is not None else traj.spin
    if known is None:
        return None
    known = np.asarray(known, np.float64)
    accepted_all = main["accepted"] & s.mask_c
    bounce_c = np.where(s.bounce < s.t_eff, s.bounce, -1)
    est, tru, vel, which = [], [], [], []
    for i in range(s.n):
        if main["status"][i] == 1 or not np.all(np.isfinite(known[i])):
            continue
        acc_i = accepted_all[i] & main["filtered"][i]
        if bounce_c[i] >= 0:
            acc_i = acc_i & (np.arange(s.t_eff) < bounce_c[i])
        if not acc_i.any():
            continue
        k = int(np.flatnonzero(acc_i)[-1])
        est.append(main["spin"][i, k])
        tru.append(known[i])
        vel.append(main["state"][i, k, 3:6])
        which.append(i)
    out = spin_errors(*(np.array(v).reshape(-1, 3) for v in (est, tru, vel)))
    out["source"] = "true_spin (launch spin)" if traj.true_spin is not None else "measured spin (index.csv)"
    out["where"] = "the last accepted capture before the first bounce capture (else the last accepted)"
    out["n_trajectories"] = len(which)
    return out


def _capture_account(s: _Scope, main: dict, use: np.ndarray) -> dict:
    """Every capture of the set: used, or why not."""
    used = s.reason == ""
    mask, mask_c = s.mask, s.mask_c
    return {
        "total": int(mask.sum()),
        "in_used_trajectories": int(mask[used].sum()),
        "before_crossing": int(use.sum()),
        "table1": int((use & main["raw_valid"]).sum()),
        "left_out": {
            "after_the_crossing": int((mask[used].sum()) - (mask_c[used] & (s.lead[used] > 0)).sum()),
            "initialisation (before the filter starts)": int((use & ~main["filtered"]).sum()),
            "rejected by the gate": int((use & main["filtered"] & ~main["accepted"]).sum()),
            "no valid prediction otherwise": int((use & main["accepted"] & ~main["raw_valid"]).sum()),
            "in left-out trajectories": int(mask[~used].sum()),
        },
        "filter_counts_used": {
            k: int(main[k][used].sum())
            for k in ("n_used", "n_rejected", "n_missing", "n_out_of_order", "n_restarts")
        },
    }


def _table_summary(s: _Scope, table: dict, table_post: dict, main: dict, use: np.ndarray) -> dict:
    used = s.reason == ""
    axes = lambda v: dict(zip(AXES, map(float, v)))  # noqa: E731
    rows = [
        {
            "name": s.names[i],
            "n": int(table["n"][i]),
            **{k: axes(table[k][i]) for k in ("unfiltered", "fused", "rmse_unfiltered", "rmse_fused")},
        }
        for i in np.flatnonzero(used)
    ]
    post_ok = used & table_post["ok"]
    return {
        "rows": rows,
        "mean": {"unfiltered": mean4(table, "unfiltered", used), "fused": mean4(table, "fused", used)},
        "median": {k: median4(table, k, used) for k in ("unfiltered", "fused")},
        "mean_rmse": {
            "unfiltered": mean4(table, "rmse_unfiltered", used),
            "fused": mean4(table, "rmse_fused", used),
        },
        "fused_smaller": fused_smaller(table, used),
        "after_bounce": {
            "n_trajectories": int(post_ok.sum()),
            "n_captures": int((_after_bounce(s, use) & main["raw_valid"]).sum()),
            "mean": {k: mean4(table_post, k, post_ok) for k in ("unfiltered", "fused")},
            "median": {k: median4(table_post, k, post_ok) for k in ("unfiltered", "fused")},
        },
    }


def _plane_info(s: _Scope) -> dict:
    info = {"source": s.plane_source}
    if s.plane_source == "rule":
        info.update(
            rule=f"perpendicular to the table's long axis, facing the travel, through the captured "
            f"position {PLANE_DELAY:g} s after the first bounce",
            delay=PLANE_DELAY,
        )
    else:
        uniq = np.unique(np.round(s.planes[s.have_truth], 12), axis=0)
        info["plane"] = uniq[0].tolist() if len(uniq) == 1 else None
    return info


def _trajectory_account(s: _Scope, status: np.ndarray) -> dict:
    from .._run.carry import STATUS_NAMES

    left = [i for i in range(s.n) if s.reason[i]]
    return {
        "total": s.n,
        "used": int((s.reason == "").sum()),
        "left_out": [{"name": s.names[i], "reason": str(s.reason[i])} for i in left],
        "left_out_counts": dict(Counter(str(s.reason[i]) for i in left)),
        "status_counts": dict(Counter(str(name) for name in np.asarray(STATUS_NAMES, dtype=object)[status])),
    }


def _figure_arrays(s: _Scope, main: dict, table: dict, methods: dict, use: np.ndarray, n_examples: int):
    """The arrays `plots` draws; the examples evenly spread over the used trajectories (first, last,
    between)."""
    evaluated = np.flatnonzero(s.reason == "")
    pick = np.unique(np.linspace(0, evaluated.size - 1, n_examples).round().astype(int))
    return {
        "names": np.asarray(s.names),
        "used": s.reason == "",
        "examples": evaluated[pick] if evaluated.size else evaluated,
        "t": s.t_c,
        "pos": s.pos_c,
        "mask": s.mask_c,
        "truth": s.truth,
        "reference": s.reference,
        "lead": s.lead,
        "use": use,
        "plane": s.planes,
        **{k: main[k] for k in ("state", "filtered", "accepted", "spin", "status")},
        "bounce": s.bounce,
        "methods": methods,
        # per capture (NaN where none): the hit NEES (3 dof) of H_k and of the fused point, over Table I's captures
        "nees": {
            "unfiltered": np.where(use, main["nees_raw"], np.nan),
            "fused": np.where(use, main["nees_fused"], np.nan),
        },
        # the fused point's error and covariance (NaN where its NEES is) in the plane's axes (`hit_axes`)
        "hit_axes": {
            "err": np.where(use[..., None], main["axes_err"], np.nan),
            "cov": np.where(use[..., None, None], main["axes_cov"], np.nan),
        },
        "table_unfiltered": table["unfiltered"],
        "table_fused": table["fused"],
        "true_state": s.true_state,
    }


def evaluate_set(
    traj,
    model,
    *,
    plane=None,
    config=None,
    chunk: int = CHUNK,
    baselines: tuple[str, ...] = ("poly", "nospin", "oracle"),
    progress: bool = False,
    name: str = "",
    n_examples: int = 3,
    min_length: int = 0,
    use_measured_spin: bool = False,
) -> dict:
    """Evaluate the tracker on one set of trajectories (see the module docstring for every rule).

    **Arguments:**

    - `traj`: a `Trajectories` (synthetic with `true_hit`, or real).
    - `model`: the evaluated `Model` (`load_model`), or its `BallParams` alone with `config`. Its
      `BallParams` hold the set's frame (table geometry); on synthetic sets also the oracle's truth.
    - `plane`: (4,) or (N, 4) hitting plane; default the set's own, else `plane_rule`.
    - `config`: the `FilterConfig` of the evaluated tracker, with `BallParams` only (default
      `FilterConfig()`).
    - `use_measured_spin`: give the tracker the set's measured spin (`Trajectories.spin`) as each shot's spin
      prior (`measured_spin`); default False: every shot starts from the model's spin prior, as a tracker
      without a spin sensor does (the rule of `track`, `Tracker` and the command line).
    - `chunk`: trajectories per `track` call.
    - `baselines`: any of `"poly"` (polynomial fit), `"nospin"` (the EKF without spin), `"oracle"` (true spin
      and coefficients; synthetic sets only).
    - `progress`: print progress to stderr.
    - `n_examples`: how many used trajectories the figures show, evenly spread over the set (first and last).
    - `min_length`: pad the captures to at least this many per trajectory, so that sets of different lengths
      share one compiled shape (with `chunk` equal to their size).

    **Returns:** a dict: `summary` (JSON-ready: every number) and `arrays` (NumPy arrays for the figures).
    """
    from .._data.sets import measured_spin
    from .._model.model import resolve_model
    from .._model.params import params_to_dict

    params, config = resolve_model(model, config)
    say = _progress_printer(progress)
    s = _scope(traj, name)
    _place_planes(s, traj, params, plane)
    _reference_crossing(s, traj, params)
    _cut_at_crossing(s, traj, params, min_length)
    say(
        f"{s.label}: {s.n} trajectories, T = {s.t_eff} (of {s.t.shape[1]}), plane from {s.plane_source}, "
        f"scored against the {s.reference}"
    )
    spin = measured_spin(traj.spin) if use_measured_spin else None
    main = _track_main(s, params, config, spin, chunk, say)
    table, table_post = _tables(s, main)
    use = _use(s)
    methods = _methods(s, traj, params, config, main, baselines, chunk, say)
    summary = {
        "name": name,
        "synthetic": bool(s.synthetic),
        "reference": s.reference,
        "reference_source": s.reference_source,
        "plane": _plane_info(s),
        "params": params_to_dict(params),
        "config": {
            "spin_mode": config.spin_mode,
            "spin_prior_mean": np.asarray(config.spin_prior_mean, np.float64).tolist(),
            "spin_prior_weight": np.asarray(config.spin_prior_weight, np.float64).tolist(),
        },
        "trajectories": _trajectory_account(s, main["status"]),
        "captures": _capture_account(s, main, use),
        "table1": _table_summary(s, table, table_post, main, use),
        "lead_time": lead_time_stats(np.where(np.isfinite(s.lead), s.lead, -1.0), use, methods, s.truth_safe),
        "consistency": _consistency(s, main, use),
        "spin": _spin_summary(s, traj, main),
    }
    return {
        "summary": json_ready(summary),
        "arrays": _figure_arrays(s, main, table, methods, use, n_examples),
    }
