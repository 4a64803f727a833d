"""Question 5: the cost of accuracy. Hitting-point error against the integration steps, and what each costs.

Shots from `ppjax.simulate` (`--n` of them, seed 2, 200 Hz, 2 mm noise, 5% of the captures dropped, so
some intervals are 10-15 ms), tracked by `ppjax.track` under one `FilterConfig` per row, varying one setting
at a time around the shipped default: Part A's `max_step` / `n_substeps`, Part B's `hit_step` (and
`hit_cov_steps`). Two errors of the point per row:

- **integration error**: the fused hitting point against the same filter with very fine steps (the reference
  row), at the same captures: what the discretisation alone costs;
- **total error**: against the true crossing (`true_hit`), from the last capture at least `lead` s before it
  (noise and model included).

Both as median / 90th percentile over the shots, in mm (position) and ms (time), and the row's captures/s (all
rows timed in turns, best of `--repeats`; captures per CPU-second too, which the machine's load does not
move). And two of the predicted covariance `c_h` (the raw prediction of every capture, where the row and the
reference are both valid), since Part B's covariance steps change it and hardly the point:

- **std error**: the predicted standard deviations of y, z, t against the reference's, `|std / std_ref - 1|`,
  the largest of the three per prediction; median and 90th percentile;
- **NEES**: the raw prediction's normalised squared error against the true crossing, `e^T c_h^+ e` over
  (y, z, t) (the plane is x = const), median over the predictions: what the covariance is worth as a weight
  (a consistent 3-dof covariance gives 2.37; the reference's own value says how far the model is from that).

    python benchmarks/bench_accuracy.py
"""

from __future__ import annotations

import argparse
import sys
import time

import _common as C
import numpy as np

jax = C.setup_jax()

import ppjax  # noqa: E402

LEADS = (0.3, 0.2, 0.1)


def variants() -> list[tuple[str, dict]]:
    default = ppjax.FilterConfig()
    ref = {"max_step": 0.000625, "n_substeps": 16, "hit_step": 0.0025, "hit_cov_steps": 64}
    rows = [("reference (fine steps)", ref), ("default", {})]
    for h in (0.01, 0.02, 0.05, 0.1):
        if h != default.hit_step:
            rows.append((f"hit_step={h}", {"hit_step": h}))
    for ms, ns in ((0.005, 1), (0.005, 2), (0.005, 3), (0.0025, 4)):
        if (ms, ns) != (default.max_step, default.n_substeps):
            rows.append((f"max_step={ms}, n_substeps={ns}", {"max_step": ms, "n_substeps": ns}))
    for k in (2, 3, 4, 8, 16):
        if k != default.hit_cov_steps:
            rows.append((f"hit_cov_steps={k}", {"hit_cov_steps": k}))
    cheap = {"n_substeps": 1, "hit_step": 0.1}
    rows.append(("cheap: " + ", ".join(f"{k}={v}" for k, v in cheap.items()), cheap))
    return rows


def at_lead(res, traj, lead):
    """Per shot: fused hit at the last capture at least `lead` s before the true crossing (NaN if none
    valid)."""
    t, mask = traj.t, traj.mask
    hit, valid = np.asarray(res.steps.hit), np.asarray(res.steps.hit_valid)
    cut = traj.true_hit[:, 3:4] - lead
    ok = mask & valid & (t <= cut)
    idx = np.where(ok.any(axis=1), t.shape[1] - 1 - np.argmax(ok[:, ::-1], axis=1), -1)
    out = np.full((len(t), 4), np.nan)
    has = idx >= 0
    out[has] = hit[np.arange(len(t))[has], idx[has]]
    return out


def err_stats(a, b, prefix):
    pos = 1e3 * np.linalg.norm(a[:, :3] - b[:, :3], axis=1)
    tim = 1e3 * np.abs(a[:, 3] - b[:, 3])
    keep = np.isfinite(pos) & np.isfinite(tim)
    pos, tim = pos[keep], tim[keep]
    return {
        f"{prefix}_pos_med_mm": float(np.median(pos)),
        f"{prefix}_pos_p90_mm": float(np.percentile(pos, 90)),
        f"{prefix}_t_med_ms": float(np.median(tim)),
        f"{prefix}_t_p90_ms": float(np.percentile(tim, 90)),
        f"{prefix}_count": int(keep.sum()),
    }


def cov_stats(res, ref, traj):
    """Covariance metrics of the raw predictions (see the module docstring)."""
    both = np.asarray(res.steps.hit_raw_valid) & np.asarray(ref.steps.hit_raw_valid)
    cov = np.asarray(res.steps.hit_raw_cov)[both][:, 1:, 1:]  # y, z, t: x is the plane's normal
    std = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1))
    std_ref = np.sqrt(np.diagonal(np.asarray(ref.steps.hit_raw_cov)[both][:, 1:, 1:], axis1=-2, axis2=-1))
    rel = np.max(np.abs(std / std_ref - 1), axis=1)
    err = (np.asarray(res.steps.hit_raw) - traj.true_hit[:, None, :])[both][:, 1:]
    nees = np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[..., None])[..., 0])
    return {
        "std_err_med": float(np.median(rel)),
        "std_err_p90": float(np.percentile(rel, 90)),
        "nees_med": float(np.median(nees)),
        "cov_count": int(both.sum()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out")
    args = ap.parse_args()
    traj = ppjax.simulate(args.n, seed=2, rate_hz=200.0, noise_m=0.002, drop_prob=0.05)
    params = ppjax.BallParams()
    captures = int(traj.mask.sum())
    print(traj.describe())
    outs, rows, fns = {}, [], {}
    for name, kw in variants():
        cfg = ppjax.FilterConfig(**kw)
        fns[name] = lambda cfg=cfg: ppjax.track(params, traj.t, traj.pos, traj.mask, traj.plane, config=cfg)
        start = time.perf_counter()
        outs[name] = C.block(fns[name]())
        first = time.perf_counter() - start
        rows.append({"config": name, "first_call_s": first, "settings": kw})
        print(f"  {name}: first call {first:.0f} s", flush=True)
    best, cpu = dict.fromkeys(fns, np.inf), {}
    for _ in range(args.repeats):  # in turns, so that the load changes hit every row alike
        for name, fn in fns.items():
            c, start = time.process_time(), time.perf_counter()
            C.block(fn())
            wall = time.perf_counter() - start
            if wall < best[name]:
                best[name], cpu[name] = wall, time.process_time() - c
    for row in rows:
        row["captures_per_s"] = captures / best[row["config"]]
        row["captures_per_cpu_s"] = captures / cpu[row["config"]]
    ref = outs["reference (fine steps)"]
    for row in rows:
        res = outs[row["config"]]
        for lead in LEADS:
            mine, theirs = at_lead(res, traj, lead), at_lead(ref, traj, lead)
            row.update(err_stats(mine, theirs, f"integ@{lead}"))
            row.update(err_stats(mine, traj.true_hit, f"total@{lead}"))
        both = np.asarray(res.steps.hit_valid) & np.asarray(ref.steps.hit_valid)
        diff = 1e3 * np.linalg.norm(
            np.asarray(res.steps.hit)[..., :3] - np.asarray(ref.steps.hit)[..., :3], axis=-1
        )
        row["integ_all_max_mm"] = float(diff[both].max()) if both.any() else float("nan")
        row.update(cov_stats(res, ref, traj))
        row["valid_fraction"] = float(np.asarray(res.steps.hit_valid)[traj.mask].mean())
    lead = 0.2
    cols = [
        ("config", "config", ""),
        ("captures_per_s", "captures/s", ",.0f"),
        ("captures_per_cpu_s", "captures/CPU-s", ",.0f"),
        (f"integ@{lead}_pos_med_mm", f"integ. err @{lead}s med mm", ".3f"),
        (f"integ@{lead}_pos_p90_mm", "p90 mm", ".3f"),
        (f"integ@{lead}_t_p90_ms", "p90 ms", ".3f"),
        ("integ_all_max_mm", "max over all captures mm", ".2f"),
        (f"total@{lead}_pos_med_mm", f"total err @{lead}s med mm", ".1f"),
        (f"total@{lead}_pos_p90_mm", "p90 mm", ".1f"),
        (f"total@{lead}_t_med_ms", "med ms", ".2f"),
        ("std_err_med", "c_h std err med", ".1%"),
        ("std_err_p90", "p90", ".1%"),
        ("nees_med", "NEES med", ".2f"),
    ]
    print(
        f"\n{args.n} shots, {captures} captures; errors of the fused hitting point {lead} s before crossing"
    )
    print(C.table(rows, cols))
    print("wrote", C.write_json("bench_accuracy", {"machine": C.machine(), "results": rows}, args.out))


if __name__ == "__main__":
    sys.exit(main())
