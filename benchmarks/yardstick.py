"""How close is the tracker to the best estimate the captures allow? (a yardstick)

On a seeded synthetic set (the true coefficients), at lead times 0.1, 0.2, 0.3 s before the true crossing, compare
the median hitting-point error of:
- `track` fused (H_bar) and unfiltered (H_k), with the spin by RLS (the paper) and in the 9-D state;
- a batch fit: Gauss-Newton on the initial state and spin against every capture so far (same model, same noise,
  the same spin prior as the filter), then the crossing predicted from the fitted state. It uses all the
  information a causal estimator has, so it is a fair yardstick for what is achievable.

    python benchmarks/yardstick.py --n 200 --json benchmarks/results/yardstick.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import ppjax  # noqa: E402

LEADS = (0.1, 0.2, 0.3)


def batch_fit_hits(params, config, t, pos, mask, planes, cutoffs, spin0=None, iters=8):
    """Crossing of the plane of each row (`planes` (N, 4)) predicted from a Gauss-Newton MAP fit of (state0,
    spin0) to the captures at or before each cutoff; `spin0` (N, 3): the spin known (fixed), else fitted under
    the filter's prior (mean 0, `spin_prior_std`). The start: a line through the first three captures used."""
    sigma, prior = float(config.meas_std), float(config.spin_prior_std)
    fixed = spin0 is not None
    spin0 = jnp.zeros((t.shape[0], 3)) if spin0 is None else jnp.asarray(spin0)

    def one(t, z, m, plane, cutoff, w):
        use = m & (t <= cutoff)
        first = jnp.argmax(use)
        t_rel = jnp.maximum(t - t[first], 0.0)
        k = jnp.cumsum(use)
        w3 = use & (k <= 3)
        tt = jnp.where(w3, t_rel, 0.0)
        n3 = w3.sum()
        tm = tt.sum() / n3
        zm = (z * w3[:, None]).sum(0) / n3
        v0 = ((tt - tm)[:, None] * (z - zm) * w3[:, None]).sum(0) / ((tt - tm) ** 2 * w3).sum()
        theta = jnp.concatenate([zm - v0 * tm, v0, w])
        free = 6 if fixed else 9

        def resid(th):
            full = jnp.concatenate([th, theta[free:]])
            states, _ = ppjax.integrate(params, full[:6], full[6:], t_rel)
            r = jnp.where(use[:, None], (states[:, :3] - z) / sigma, 0.0)
            return r.ravel() if fixed else jnp.concatenate([r.ravel(), th[6:] / prior])

        def gn(th, _):
            r = resid(th)
            jac = jax.jacfwd(resid)(th)
            lhs = jac.T @ jac + 1e-9 * jnp.eye(free)
            return th - jnp.linalg.solve(lhs, jac.T @ r), None

        th, _ = jax.lax.scan(gn, theta[:free], None, length=iters)
        full = jnp.concatenate([th, theta[free:]])
        hit, _, valid = ppjax.predict_hit(config, params, plane, full, jnp.eye(9) * 1e-6, t[first])
        return hit, valid

    f = jax.jit(jax.vmap(one))
    return f(*map(jnp.asarray, (t, pos, mask, planes, cutoffs)), spin0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument(
        "--accel-std", type=float, default=None, help="FilterConfig.accel_std (default: its default)"
    )
    ap.add_argument(
        "--rebound-std",
        type=float,
        nargs=2,
        default=None,
        metavar=("VEL", "SPIN"),
        help="FilterConfig.rebound_vel_std (along and normal to the table alike) and rebound_spin_std",
    )
    ap.add_argument("--forget", type=float, default=None, help="FilterConfig.fusion_forget")
    ap.add_argument(
        "--lag",
        type=float,
        default=0.0,
        help="FilterConfig.fusion_lag (0: the fading fusion that --forget sets, as in the recorded results)",
    )
    args = ap.parse_args(argv)

    traj = ppjax.simulate(args.n, seed=args.seed, rate_hz=200.0, noise_m=0.002)
    params = ppjax.BallParams().astype(jnp.float64)
    truth = traj.true_hit
    rows, out = [], {"n": args.n, "seed": args.seed, "leads_s": LEADS}
    results = {}
    noise = {}
    if args.accel_std is not None:
        noise["accel_std"] = args.accel_std
    if args.rebound_std is not None:
        noise["rebound_vel_std"], noise["rebound_spin_std"] = args.rebound_std
        noise["rebound_normal_std"] = noise["rebound_vel_std"]
    if args.forget is not None:
        noise["fusion_forget"] = args.forget
    noise["fusion_lag"] = args.lag
    out["noise"] = noise
    for mode in ("rls", "state"):
        cfg = ppjax.FilterConfig(spin_mode=mode, **noise)
        t0 = time.perf_counter()
        results[mode] = ppjax.track(params, traj.t, traj.pos, traj.mask, traj.plane, config=cfg)
        jax.block_until_ready(results[mode])
        print(f"track {mode}: {time.perf_counter() - t0:.1f} s", flush=True)
    cfg = ppjax.FilterConfig(spin_mode="state").astype(jnp.float64)
    for lead in LEADS:
        # the last capture at least `lead` before the true crossing
        target = truth[:, 3:4] - lead
        idx = np.where(traj.mask & (traj.t <= target), np.arange(traj.t.shape[1]), -1).max(axis=1)
        have = idx >= 0
        rows_i = np.arange(len(traj))
        cutoff = traj.t[rows_i, np.maximum(idx, 0)]
        t0 = time.perf_counter()
        planes = np.tile(np.asarray(traj.plane, np.float64), (len(traj), 1))
        fit_hit, fit_valid = batch_fit_hits(params, cfg, traj.t, traj.pos, traj.mask, planes, cutoff)
        fit_hit, fit_valid = np.asarray(fit_hit), np.asarray(fit_valid) & have
        print(f"batch fit at lead {lead}: {time.perf_counter() - t0:.1f} s", flush=True)
        entry = {}

        def med(h, ok):
            e = h - truth
            return float(np.median(np.linalg.norm(e[ok, :3], axis=1))), float(np.median(np.abs(e[ok, 3])))

        entry["batch_fit"] = med(fit_hit, fit_valid)
        for mode, res in results.items():
            s = res.steps
            for kind, h, v in (("fused", s.hit, s.hit_valid), ("unfiltered", s.hit_raw, s.hit_raw_valid)):
                h = np.asarray(h)[rows_i, np.maximum(idx, 0)]
                ok = np.asarray(v)[rows_i, np.maximum(idx, 0)] & have
                entry[f"{mode}_{kind}"] = med(h, ok)
        out[str(lead)] = entry
        for name, (pos, tm) in entry.items():
            ratio = pos / entry["batch_fit"][0]
            rows.append((lead, name, pos * 1000, tm * 1000, ratio))

    print(f"\nmedian hitting-point error, {args.n} synthetic shots, 200 Hz, 2 mm noise, true coefficients")
    print(f"{'lead s':>6} {'estimator':<18} {'pos mm':>8} {'time ms':>8} {'pos / batch fit':>16}")
    for lead, name, pos, tm, ratio in rows:
        print(f"{lead:>6.1f} {name:<18} {pos:>8.2f} {tm:>8.2f} {ratio:>16.2f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
