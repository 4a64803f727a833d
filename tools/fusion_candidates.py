"""Fusion rules for the hitting point compared offline on recorded and synthetic sets, held-out.

`ppjax.track` runs once per set (the default `FilterConfig`); every candidate rule then re-fuses the per-capture
predictions `H_k` (`Step.hit_raw`) and their covariances `c_h` in NumPy, with no new tracking. A rule's
settings are chosen on the even-numbered trajectories and scored on the odd ones, and the other way round.
Scores: per lead bin (0.05, 0.1, 0.2, 0.3, 0.4 s) the median position error of the fused point over the
captures where it and `H_k` are both valid, as a ratio to `H_k`'s; and Table I (per-trajectory std of the
error, mean over the trajectories) against `H_k`'s. A diagnostic beside them: how `H_k` moves from capture to
capture (the median size of a 1-capture and of a 5-capture change; a random walk gives a ratio of sqrt(5), noise
around a fixed value 1), which says whether any averaging of successive `H_k` can help.

    python benchmarks/get_data.py --out DIR     # the recorded sets into DIR, once (docs/data.md)
    python tools/fusion_candidates.py --data DIR

Candidates (`H_bar`, `C_bar` the fused point and covariance; each fuses by `K = C' (C' + c_h)^-1` with the
old covariance `C'` as the rule sets it):

- `forget f`: `C' = C_bar / f` (`ppjax.fuse`, `FilterConfig.fusion_forget`);
- `forget f, bounce`: the same, and the memory dropped once the filtered state shows the bounce (v_z from
  < 0 to > 0): predictions made before the bounce no longer count;
- `nis m`: `C' = C_bar / 0.9`, inflated by `max(1, d2 / m)` with `d2` the squared Mahalanobis distance of the
  innovation `H_k - H_bar` under `C'` (covariance matching: the fused covariance is kept consistent with the
  innovations it sees);
- `ci`: covariance intersection (improved fast CI weights), consistent for any unknown correlation between
  successive `H_k`;
- `lag k`: `C' = C_bar * exp(k r)`, `r` the innovation's size against the last change of `H_k` (both in
  `c_h`'s metric): a fused point that lags behind the predictions loses its memory;
- `horizon p`: `C' = C_bar (tau_then / tau_now)^p`, `tau` the time left to the crossing: an older prediction,
  made further ahead, counts less.

Two rules follow the drift of `H_k` instead of averaging it (where successive changes are correlated, as the
diagnostic shows on the recorded sets, the newest prediction still lags the truth):

- `trend b`: `H_k + b (H_k - H_(k-3))`, the last three valid changes extrapolated by the factor `b`;
- `holt (a, b)`: Holt's linear trend (double exponential smoothing) of `H_k`, level weight `a`, trend weight `b`.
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

jax.config.update("jax_enable_x64", True)

import ppjax  # noqa: E402
from benchmarks.real_data import data_parser  # noqa: E402
from ppjax._data import truth as _truth  # noqa: E402
from ppjax._eval import metrics as _metrics  # noqa: E402

LEADS = (0.05, 0.1, 0.2, 0.3, 0.4)
SETS = {  # name: (path under --data or in the repository, params file, plane or None for the rule)
    "spindoe": ("spindoe", "data/frame_spindoe.json", None),
    "spindoe fitted": ("spindoe", "data/params_spindoe.json", None),
    "mpi": ("mpi_ball_prediction", "data/frame_mpi.json", (1.0, 0.0, 0.0, 2.0)),
    "mpi fitted": ("mpi_ball_prediction", "data/params_mpi.json", (1.0, 0.0, 0.0, 2.0)),
}


def track_set(traj, params, plane) -> dict:
    """`track` over the set as `ppjax evaluate` runs it (plane, truth, captures up to the crossing)."""
    t, pos, mask = np.asarray(traj.t), np.asarray(traj.pos), np.asarray(traj.mask)
    n, length = t.shape
    if traj.true_hit is not None:
        planes = np.broadcast_to(np.asarray(traj.plane, float), (n, 4)).copy()
        truth = np.asarray(traj.true_hit)
        have = np.all(np.isfinite(truth), axis=1)
        mask = mask & (t <= truth[:, 3:4])
    else:
        if plane is None:
            planes, ok, _ = _truth.plane_rule(params, t, pos, mask)
        else:
            planes, ok = np.broadcast_to(np.asarray(plane, float), (n, 4)), np.ones(n, bool)
        planes = np.broadcast_to(planes, (n, 4)).copy()
        truth, after, have, _ = _truth.crossing_from_captures(t, pos, mask, planes)
        have &= ok
        planes[~have] = np.concatenate([_truth.long_axis(params), [_truth.FAR]])
        bounce = _truth.find_bounce(params, t, pos, mask)
        last = np.where(mask.any(1), length - 1 - np.argmax(mask[:, ::-1], 1), 0)
        need = np.where(after >= 0, after, np.where(have | (bounce < 0), last, bounce))
        cut = int(need.max()) + 1
        mask = (mask & (np.arange(length)[None] <= need[:, None]))[:, :cut]
        t, pos = t[:, :cut], pos[:, :cut]
    res = ppjax.track(params, t, pos, mask, planes, config=ppjax.FilterConfig())
    s = res.steps
    return {
        "t": t,
        "mask": mask,
        "plane": planes,
        "truth": np.where(have[:, None], truth, 0.0),
        "have": have,
        "lead": np.where(np.isfinite(truth[:, 3:4] - t), truth[:, 3:4] - t, -1.0),
        "hit_raw": np.asarray(s.hit_raw),
        "c_h": np.asarray(s.hit_raw_cov),
        "raw_valid": np.asarray(s.hit_raw_valid),
        "hit": np.asarray(s.hit),
        "fused_valid": np.asarray(s.hit_valid),
        "vz": np.asarray(s.state)[..., 5],
        "filtered": np.asarray(s.filtered),
        "status": np.asarray(res.status),
    }


# ---------------------------------------------------------------------------------------------------------------
# The rules: one NumPy loop over the captures, vectorised over the trajectories.


def refuse(d, old_cov, ci=False):
    """Fuse `H_k` in order; `old_cov(state) -> C'` gives the rule's old covariance (see the module docstring).

    `state` holds `k`, `h_bar`, `c_bar`, `fused`, the last valid `h_prev`, `t_prev`, and the previous filtered
    v_z. A track restart (the filter not initialised) restarts the fusion, as `ppjax.track` does."""
    H, C, V = d["hit_raw"], d["c_h"], d["raw_valid"]
    n, steps, _ = H.shape
    normal = np.concatenate([d["plane"][:, :3], np.zeros((n, 1))], 1)
    nn = normal[:, :, None] * normal[:, None, :]
    proj = np.eye(4)[None] - nn
    eye = np.eye(4)[None]
    st = {
        "h_bar": np.zeros((n, 4)),
        "c_bar": np.zeros((n, 4, 4)),
        "fused": np.zeros(n, bool),
        "h_prev": np.zeros((n, 4)),
        "t_prev": np.zeros(n),
        "vz_prev": np.zeros(n),
        "f_prev": np.zeros(n, bool),
        "nn": nn,
    }
    out, out_valid = np.zeros_like(H), np.zeros((n, steps), bool)
    for k in range(steps):
        fresh = ~d["filtered"][:, k]
        st["h_bar"] = np.where(fresh[:, None], 0.0, st["h_bar"])
        st["c_bar"] = np.where(fresh[:, None, None], 0.0, st["c_bar"])
        st["fused"] = st["fused"] & ~fresh
        v = V[:, k]
        ok = v & st["fused"]
        st.update(k=k, hit=H[:, k], c_h=C[:, k], t=d["t"][:, k], vz=d["vz"][:, k], ok=ok)
        c_old = old_cov(st)
        pad = np.where(~ok[:, None, None], eye, 0.0)
        if ci:  # covariance intersection of (h_bar, c_old) and (H_k, c_h)
            ia = np.linalg.inv(c_old + nn + pad)
            ib = np.linalg.inv(np.where(v[:, None, None], C[:, k] + nn, eye))
            da, db, ds = np.linalg.det(ia), np.linalg.det(ib), np.linalg.det(ia + ib)
            w = np.clip((ds - db + da) / (2 * ds), 0.0, 1.0)[:, None, None]
            c_new = np.linalg.inv(w * ia + (1 - w) * ib)
            h_new = np.einsum("nij,nj->ni", c_new, np.einsum("nij,nj->ni", w * ia, st["h_bar"]))
            h_new = h_new + np.einsum("nij,nj->ni", c_new, np.einsum("nij,nj->ni", (1 - w) * ib, H[:, k]))
        else:
            s = c_old + C[:, k] + nn + pad
            gain = np.linalg.solve(s, c_old).transpose(0, 2, 1)
            h_new = st["h_bar"] + np.einsum("nij,nj->ni", gain, H[:, k] - st["h_bar"])
            c_new = c_old - gain @ c_old
        c_new = proj @ (0.5 * (c_new + c_new.transpose(0, 2, 1))) @ proj
        h_new = np.where(st["fused"][:, None], h_new, H[:, k])
        c_new = np.where(st["fused"][:, None, None], c_new, C[:, k])
        st["h_bar"] = np.where(v[:, None], h_new, st["h_bar"])
        st["c_bar"] = np.where(v[:, None, None], c_new, st["c_bar"])
        st["h_prev"] = np.where(v[:, None], H[:, k], st["h_prev"])
        st["t_prev"] = np.where(v, d["t"][:, k], st["t_prev"])
        st["fused"] = st["fused"] | v
        filt = d["filtered"][:, k]
        st["vz_prev"] = np.where(filt, d["vz"][:, k], st["vz_prev"])
        st["f_prev"] = filt
        out[:, k], out_valid[:, k] = st["h_bar"], st["fused"]
    return out, out_valid


def _mahalanobis(x, cov, nn, ok):
    cov = cov + nn + np.where(~ok[:, None, None], np.eye(4)[None], 0.0)
    return np.einsum("ni,ni->n", x, np.linalg.solve(cov, x[..., None])[..., 0])


def rule_forget(f, bounce=False):
    def old_cov(st):
        lam = np.full(st["c_bar"].shape[0], f)
        if bounce:
            seen = st["f_prev"] & (st["vz_prev"] < 0) & (st["vz"] > 0)
            lam = np.where(seen, 1e-9, lam)
        return st["c_bar"] / lam[:, None, None]

    return old_cov


def rule_nis(m):
    def old_cov(st):
        c = st["c_bar"] / 0.9
        d2 = _mahalanobis(st["hit"] - st["h_bar"], c, st["nn"], st["ok"])
        return c * np.maximum(1.0, d2 / m)[:, None, None]

    return old_cov


def rule_lag(kappa):
    def old_cov(st):
        b = _mahalanobis(st["hit"] - st["h_bar"], st["c_h"], st["nn"], st["ok"])
        a = _mahalanobis(st["hit"] - st["h_prev"], st["c_h"], st["nn"], st["ok"])
        return st["c_bar"] * np.exp(np.minimum(kappa * b / np.maximum(a, 1e-30), 20.0))[:, None, None]

    return old_cov


def rule_horizon(p):
    def old_cov(st):
        ref = st["h_bar"][:, 3]
        ratio = np.maximum(ref - st["t"], 1e-6) / np.maximum(ref - st["t_prev"], 1e-6)
        return st["c_bar"] / (np.clip(ratio, 1e-3, 1.0) ** p)[:, None, None]

    return old_cov


def trend(d, b, lag=3):
    """`H_k + b (H_k - H_(k-lag))` over the valid predictions since the track (re)started; `H_k` until there
    are `lag` before it."""
    H, V = d["hit_raw"], d["raw_valid"]
    n, steps, _ = H.shape
    rows = np.arange(n)
    seen = np.full((n, steps, 4), np.nan)  # the valid predictions in order, since the last restart
    count = np.zeros(n, int)
    out = H.copy()
    for k in range(steps):
        count = np.where(d["filtered"][:, k], count, 0)
        v = V[:, k]
        old = seen[rows, np.maximum(count - lag, 0)]
        ahead = (count >= lag) & v
        out[:, k] = np.where(ahead[:, None], H[:, k] + b * (H[:, k] - old), H[:, k])
        seen[rows, count] = np.where(v[:, None], H[:, k], seen[rows, count])
        count = count + v
    return out, V.copy()


def holt(d, weights):
    """Holt's linear trend of the valid `H_k` (level weight `a`, trend weight `b`), restarted with the track;
    the first prediction starts the level, the second the trend."""
    a, b = weights
    H, V = d["hit_raw"], d["raw_valid"]
    n, steps, _ = H.shape
    level, slope, count = np.zeros((n, 4)), np.zeros((n, 4)), np.zeros(n, int)
    out, valid = np.zeros_like(H), np.zeros((n, steps), bool)
    for k in range(steps):
        count = np.where(d["filtered"][:, k], count, 0)
        v, h = V[:, k], H[:, k]
        first, second = (count == 0)[:, None], (count == 1)[:, None]
        new_level = np.where(first | second, h, a * h + (1 - a) * (level + slope))
        new_slope = np.where(
            first, 0.0, np.where(second, new_level - level, b * (new_level - level) + (1 - b) * slope)
        )
        level = np.where(v[:, None], new_level, level)
        slope = np.where(v[:, None], new_slope, slope)
        count = count + v
        out[:, k], valid[:, k] = level, count > 0
    return out, valid


CANDIDATES = {
    "forget": ("f", [1.0, 0.9, 0.7, 0.5, 0.3, 0.2, 0.1, 0.05], lambda d, f: refuse(d, rule_forget(f))),
    "forget, bounce": ("f", [0.9, 0.5, 0.2, 0.05], lambda d, f: refuse(d, rule_forget(f, True))),
    "nis": ("m", [3.0, 1.0, 0.3], lambda d, m: refuse(d, rule_nis(m))),
    "ci": ("-", [None], lambda d, _: refuse(d, lambda st: st["c_bar"], ci=True)),
    "lag": ("k", [0.3, 1.0, 3.0, 10.0], lambda d, k: refuse(d, rule_lag(k))),
    "horizon": ("p", [2.0, 4.0, 8.0, 16.0], lambda d, p: refuse(d, rule_horizon(p))),
    "trend": ("b", [0.05, 0.1, 0.2, 0.3], trend),
    "holt": ("(a, b)", [(0.95, 0.3), (0.85, 0.3), (0.85, 0.6), (0.7, 0.6)], holt),
}


# ---------------------------------------------------------------------------------------------------------------
# Scores


def score(d, hit, valid, rows) -> dict:
    """Median error per lead bin of the fused point and of `H_k` on the same captures, Table I means."""
    n = d["t"].shape[0]
    before = d["mask"] & (d["lead"] > 0) & d["have"][:, None]
    sel = np.zeros(n, bool)
    sel[rows] = True
    used = d["have"] & (d["status"] == 0) & sel
    use = before & used[:, None]
    tab = _metrics.table_one(d["hit_raw"], d["raw_valid"], hit, d["truth"], use)
    ok = tab["ok"] & used
    use &= ok[:, None]
    methods = {"fused": (hit, valid), "unfiltered": (d["hit_raw"], d["raw_valid"])}
    st = _metrics.lead_time_stats(d["lead"], use, methods, d["truth"], centres=LEADS)
    fused = np.array(st["methods"]["fused"]["pos_median"], float)
    raw = np.array(st["methods"]["unfiltered"]["pos_median"], float)
    std_f, std_u = np.nanmean(tab["fused"][ok], 0), np.nanmean(tab["unfiltered"][ok], 0)
    varies = std_u > 1e-9
    return {
        "fused_median": fused.tolist(),
        "unfiltered_median": raw.tolist(),
        "ratio": (fused / raw).tolist(),
        "max_ratio": float(np.nanmax(fused / raw)),
        "table1_fused": std_f.tolist(),
        "table1_unfiltered": std_u.tolist(),
        "steadier": bool(np.all(std_f[varies] < std_u[varies])),
    }


def increments(d) -> list[dict]:
    """Per lead bin: median |H_k - H_(k-1)|, median |H_k - H_(k-5)| (positions) and their ratio."""
    h, v = d["hit_raw"][..., :3], d["raw_valid"]
    out = []
    for lead in LEADS:
        rec = {"lead": lead}
        for lag in (1, 5):
            step = np.linalg.norm(h[:, lag:] - h[:, :-lag], axis=-1)
            sel = v[:, lag:] & v[:, :-lag] & (np.abs(d["lead"][:, lag:] - lead) < 0.025) & d["have"][:, None]
            rec[f"step_{lag}"] = float(np.median(step[sel])) if sel.any() else None
        if rec["step_1"] and rec["step_5"]:
            rec["ratio"] = rec["step_5"] / rec["step_1"]
        out.append(rec)
    return out


def held_out(d, name, fn, values):
    """Settings chosen on one half (smallest worst-lead ratio, then Table I), scored on the other."""
    n = d["t"].shape[0]
    halves = [np.arange(0, n, 2), np.arange(1, n, 2)]
    runs = {v: fn(d, v) for v in values}
    out = []
    for fit, test in ((0, 1), (1, 0)):

        def key(v):
            s = score(d, *runs[v], halves[fit])
            return (s["max_ratio"], 0 if s["steadier"] else 1)

        best = min(values, key=key)
        s = score(d, *runs[best], halves[test])
        s.update(chosen=best, scored_on="odd" if test == 1 else "even")
        out.append(s)
    return out


def main(argv=None) -> int:
    parser = data_parser(__doc__)
    parser.add_argument("--synthetic", default=str(ROOT / "data" / "synthetic_200hz.npz"))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fusion_candidates.json"))
    args = parser.parse_args(argv)
    tic = time.perf_counter()
    sets = {"synthetic": (ppjax.load_trajectories(args.synthetic), ppjax.BallParams(), None)}
    for name, (folder, pfile, plane) in SETS.items():
        path = Path(args.data) / folder
        if not path.exists():
            print(f"{name}: {path} is absent, skipped", file=sys.stderr)
            continue
        sets[name] = (ppjax.load_trajectories(path), ppjax.load_params(ROOT / pfile), plane)
    results = {}
    for name, (traj, params, plane) in sets.items():
        print(f"{name}: tracking {len(traj)} trajectories", file=sys.stderr, flush=True)
        d = track_set(traj, params, plane)
        every = np.arange(d["t"].shape[0])
        rec = {"increments": increments(d), "library": score(d, d["hit"], d["fused_valid"], every)}
        print(f"\n### {name}\n")
        print(
            "H_k's 5-capture change / 1-capture change (sqrt(5) = 2.24 for a random walk): "
            + ", ".join(f"{r['lead']:.2f} s {r.get('ratio', float('nan')):.2f}" for r in rec["increments"])
        )
        print(
            "\n| rule | chosen (each half) | fused / unfiltered median at "
            + ", ".join(f"{x:g}" for x in LEADS)
            + " s | worst | Table I steadier |"
        )
        print("|---|---|---|---|---|")
        for cand, (pname, values, fn) in CANDIDATES.items():
            rows = held_out(d, cand, fn, values)
            rec[cand] = rows
            for r in rows:
                ratios = " / ".join(f"{x:.3f}" for x in r["ratio"])
                print(
                    f"| {cand} | {pname} = {r['chosen']} ({r['scored_on']}) | {ratios} | {r['max_ratio']:.3f} | "
                    f"{'yes' if r['steadier'] else 'no'} |"
                )
        results[name] = rec
    meta = {"command": " ".join(sys.argv), "elapsed_s": time.perf_counter() - tic}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(ppjax.json_ready({"meta": meta, "sets": results}), indent=1) + "\n")
    print(f"\nwrote {args.out} ({meta['elapsed_s']:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
