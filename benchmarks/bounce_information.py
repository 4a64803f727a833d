"""Where does the tracker lose information at the bounce? Fused and unfiltered error against a batch MAP fit.

A seeded synthetic set with the default `BallParams` (the tracker gets the true coefficients, the exact
model), 200 Hz, 2 mm noise. Each shot gets its own hitting plane `x = x_true(t_k)`, crossed along +x, through
the true position at the capture `t_k` 0.10 s after the first capture past the true bounce (so the bounce is
0.100-0.105 s before the crossing, as the plane is on the recorded sets), and on the set's own plane x = 1.67
m (`--plane bounce` or `--plane default` runs one of the two). At the leads 0.05-0.3 s before the true
crossing (the last capture at least the lead before it) it reports the median hitting-point error of
`ppjax.track`'s fused and unfiltered points and of a batch Gauss-Newton MAP fit of (state0, spin0) to every
capture so far (the same model, noise and spin prior: `benchmarks/yardstick.py`), and their ratio, for a list
of filter settings (one change at a time from "calibrated": the rebound velocity errors at the calibration
floor 0.01 m/s, the other noise levels at their defaults).

    python benchmarks/bounce_information.py --n 200 --json benchmarks/results/bounce_information.json
    python benchmarks/bounce_information.py --n 200 --calibrated default bounces=refit learned=off \
        free=,bounces=off,learned=off --only calibrated --no-scan --plane default \
        --json benchmarks/results/bounce_information_calibrated.json

It also scans the EKF's log-likelihood (what `calibration fit` maximises) over accel_std and the rebound's
levels on the same captures (`--no-scan` skips it). About 5 minutes on two CPU cores.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from yardstick import batch_fit_hits  # noqa: E402  (the batch reference, run as a script from benchmarks/)

import ppjax  # noqa: E402

LEADS = (0.05, 0.1, 0.15, 0.2, 0.3)
RATE_HZ = 200.0
AFTER_BOUNCE = 0.10  # [s] from the first capture past the bounce to the plane

CAL = {"rebound_vel_std": 0.01, "rebound_normal_std": 0.01}
# the noise levels of the exact model, nearly: no rebound error, no spin walk, a trace of acceleration noise
NEAR = {
    "accel_std": 0.005,
    "spin_std": 0.0,
    "rebound_vel_std": 1e-4,
    "rebound_normal_std": 1e-4,
    "rebound_spin_std": 0.0,
}
# name -> (FilterConfig settings, spin given to track: None or "true", the batch reference to divide by)
SETTINGS = {
    "library defaults": ({}, None, "batch"),
    "calibrated": (CAL, None, "batch"),
    "rebound vel/normal 1e-4": ({**CAL, "rebound_vel_std": 1e-4, "rebound_normal_std": 1e-4}, None, "batch"),
    "rebound spin 0": ({**CAL, "rebound_spin_std": 0.0}, None, "batch"),
    "rebound all ~0": (
        {**CAL, "rebound_vel_std": 1e-4, "rebound_normal_std": 1e-4, "rebound_spin_std": 0.0},
        None,
        "batch",
    ),
    "accel_std 0.05": ({**CAL, "accel_std": 0.05}, None, "batch"),
    "spin_std 0": ({**CAL, "spin_std": 0.0}, None, "batch"),
    "fusion_lag 0": ({**CAL, "fusion_lag": 0.0}, None, "batch"),
    "matched (accel 0.05, rebound ~0, spin_std 0)": (
        {
            **CAL,
            "accel_std": 0.05,
            "spin_std": 0.0,
            "rebound_vel_std": 1e-4,
            "rebound_normal_std": 1e-4,
            "rebound_spin_std": 0.0,
        },
        None,
        "batch",
    ),
    "near exact (accel 0.005, rebound ~0, spin_std 0)": (
        {
            **CAL,
            "accel_std": 0.005,
            "spin_std": 0.0,
            "rebound_vel_std": 1e-4,
            "rebound_normal_std": 1e-4,
            "rebound_spin_std": 0.0,
        },
        None,
        "batch",
    ),
    "accel_std 0.005": ({**CAL, "accel_std": 0.005}, None, "batch"),
    "accel_std 0.02": ({**CAL, "accel_std": 0.02}, None, "batch"),
    "accel_std 0.044, rebound spin 0": ({**CAL, "accel_std": 0.044, "rebound_spin_std": 0.0}, None, "batch"),
    "accel_std 0.005, rebound spin 0": ({**CAL, "accel_std": 0.005, "rebound_spin_std": 0.0}, None, "batch"),
    "accel_std 0.005, rebound spin 3": ({**CAL, "accel_std": 0.005, "rebound_spin_std": 3.0}, None, "batch"),
    "near exact + rebound vel/normal 0.01": ({**NEAR, **CAL}, None, "batch"),
    "near exact + rebound spin 30": ({**NEAR, "rebound_spin_std": 30.0}, None, "batch"),
    "near exact + spin_std 5": ({**NEAR, "spin_std": 5.0}, None, "batch"),
    "near exact + accel 0.5": ({**NEAR, "accel_std": 0.5}, None, "batch"),
    "near exact, fusion_lag 0": ({**NEAR, "fusion_lag": 0.0}, None, "batch"),
    "fixed true spin": ({**CAL, "spin_mode": "fixed"}, "true", "batch_true_spin"),
    "fixed true spin, matched": (
        {**CAL, "spin_mode": "fixed", "accel_std": 0.05, "rebound_vel_std": 1e-4, "rebound_normal_std": 1e-4},
        "true",
        "batch_true_spin",
    ),
    "fixed true spin, near exact": (
        {
            **CAL,
            "spin_mode": "fixed",
            "accel_std": 0.005,
            "rebound_vel_std": 1e-4,
            "rebound_normal_std": 1e-4,
        },
        "true",
        "batch_true_spin",
    ),
}


def make_set(n, seed, plane_kind):
    """The captures, a plane per row, the true crossing and the true bounce time."""
    traj = ppjax.simulate(n, seed=seed, rate_hz=RATE_HZ, noise_m=0.002)
    t, pos, mask = np.asarray(traj.t), np.asarray(traj.pos), np.asarray(traj.mask)
    vz = np.asarray(traj.true_state)[..., 5]
    up = (vz[:, 1:] > 0) & (vz[:, :-1] < 0) & mask[:, 1:]
    ib = np.argmax(up, axis=1) + 1  # the first capture past the bounce
    rows = np.arange(len(t))
    # the bounce time: the ball comes down from the capture before it to the contact height (0.02 m)
    st = np.asarray(traj.true_state)
    before = st[rows, ib - 1]
    t_bounce = t[rows, ib - 1] + (before[:, 2] - 0.02) / np.maximum(-before[:, 5], 1e-6)
    if plane_kind == "default":
        planes = np.tile(np.asarray(traj.plane), (len(t), 1))
        truth = np.asarray(traj.true_hit)
        keep = up.any(axis=1)
    else:
        k = ib + int(round(AFTER_BOUNCE * RATE_HZ))
        keep = up.any(axis=1) & (k < mask.sum(axis=1))
        k = np.minimum(k, t.shape[1] - 1)
        xk = st[rows, k, :3]
        planes = np.stack([np.ones(len(t)), np.zeros(len(t)), np.zeros(len(t)), xk[:, 0]], axis=1)
        truth = np.concatenate([xk, t[rows, k][:, None]], axis=1)
        # the shot's captures end at its plane (as a set's would)
        mask = mask & (t <= t[rows, k][:, None])
    s = lambda a: a[keep]  # noqa: E731
    spin = np.asarray(traj.true_spin)
    return dict(
        t=s(t), pos=s(pos), mask=s(mask), planes=s(planes), truth=s(truth), t_bounce=s(t_bounce), spin=s(spin)
    )


def cut_indices(d, lead):
    target = d["truth"][:, 3:4] - lead
    idx = np.where(d["mask"] & (d["t"] <= target), np.arange(d["t"].shape[1]), -1).max(axis=1)
    return idx


def median_error(h, ok, truth):
    e = np.linalg.norm(h[ok, :3] - truth[ok, :3], axis=1)
    return float(np.median(e))


def run(d, settings, params, log=print):
    rows = np.arange(len(d["t"]))
    cuts = {lead: cut_indices(d, lead) for lead in LEADS}
    out = {"bounce": {}, "batch": {}, "settings": {}}
    for lead, idx in cuts.items():
        after = d["t"][rows, np.maximum(idx, 0)] - d["t_bounce"]
        out["bounce"][str(lead)] = {
            "share_of_cuts_after_bounce": float(np.mean(after > 0)),
            "median_cut_minus_bounce_s": float(np.median(after)),
        }
    base_cfg = ppjax.FilterConfig().astype(jnp.float64)
    for name, spin in (("batch", None), ("batch_true_spin", d["spin"])):
        out["batch"][name] = {}
        for lead, idx in cuts.items():
            t0 = time.perf_counter()
            cutoff = d["t"][rows, np.maximum(idx, 0)]
            h, v = batch_fit_hits(params, base_cfg, d["t"], d["pos"], d["mask"], d["planes"], cutoff, spin)
            ok = np.asarray(v) & (idx >= 0)
            out["batch"][name][str(lead)] = median_error(np.asarray(h), ok, d["truth"])
            log(
                f"{name} lead {lead}: {out['batch'][name][str(lead)] * 1000:.2f} mm ({time.perf_counter() - t0:.0f} s)"
            )
    lateral = hasattr(ppjax.FilterConfig(), "rebound_lateral_std")
    for name, (kw, spin, ref, *model) in settings.items():
        t0 = time.perf_counter()
        if model:  # a calibrated model: its own coefficients and filter settings
            run_params, cfg = model[0].params, model[0].config
            kw = ppjax.config_to_dict(cfg)
        else:
            if lateral and "rebound_vel_std" in kw and "rebound_lateral_std" not in kw:
                kw = {**kw, "rebound_lateral_std": kw["rebound_vel_std"]}
            run_params, cfg = params, ppjax.FilterConfig(**kw)
        res = ppjax.track(
            run_params, d["t"], d["pos"], d["mask"], d["planes"], config=cfg, spin=d["spin"] if spin else None
        )
        s = res.steps
        entry = {"config": {k: v for k, v in kw.items()}, "reference": ref}
        for kind, hh, vv in (("fused", s.hit, s.hit_valid), ("unfiltered", s.hit_raw, s.hit_raw_valid)):
            hh, vv = np.asarray(hh), np.asarray(vv)
            entry[kind] = {}
            for lead, idx in cuts.items():
                j = np.maximum(idx, 0)
                e = median_error(hh[rows, j], vv[rows, j] & (idx >= 0), d["truth"])
                entry[kind][str(lead)] = {"error_m": e, "ratio": e / out["batch"][ref][str(lead)]}
        out["settings"][name] = entry
        log(
            f"{name}: "
            + " ".join(
                f"{lead}: {entry['fused'][str(lead)]['ratio']:.2f}/{entry['unfiltered'][str(lead)]['ratio']:.2f}"
                for lead in LEADS
            )
            + f" ({time.perf_counter() - t0:.0f} s)"
        )
    return out


def table(out):
    lines = [
        "| setting | " + " | ".join(f"{lead} s fused (x batch) / unfiltered" for lead in LEADS) + " |",
        "|---|" + "---|" * len(LEADS),
    ]
    for ref, errs in out["batch"].items():
        lines.append(f"| {ref} | " + " | ".join(f"{errs[str(lead)] * 1000:.2f} mm" for lead in LEADS) + " |")
    for name, e in out["settings"].items():
        cells = []
        for lead in LEADS:
            f, u = e["fused"][str(lead)], e["unfiltered"][str(lead)]
            cells.append(
                f"{f['error_m'] * 1000:.2f} mm ({f['ratio']:.2f}x) / {u['error_m'] * 1000:.2f} ({u['ratio']:.2f}x)"
            )
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def likelihood_scan(n, seed, log=print):
    """The EKF's innovation log-likelihood (what `calibration fit` maximises for the noise levels) on the set's
    captures, for one level at a time around "calibrated" (accel_std) and around accel_std 0.005 (the rebound's
    levels): where the exact model's likelihood puts them."""
    import dataclasses

    import equinox as eqx

    params = ppjax.BallParams().astype(jnp.float64)
    traj = ppjax.simulate(n, seed=seed, rate_hz=RATE_HZ, noise_m=0.002)
    t, pos, mask = (jnp.asarray(a) for a in (traj.t, traj.pos, traj.mask))

    @eqx.filter_jit
    def loglik(cfg):
        return jnp.sum(ppjax.ekf(params, t, pos, mask, config=cfg).loglik)

    def cfg_of(kw):
        lateral = hasattr(ppjax.FilterConfig(), "rebound_lateral_std")
        if lateral and "rebound_vel_std" in kw:
            kw = {**kw, "rebound_lateral_std": kw["rebound_vel_std"]}
        return ppjax.FilterConfig(**kw).astype(jnp.float64)

    base = cfg_of(CAL)
    out = {
        "captures": int(np.asarray(traj.mask).sum()),
        "accel_std": {},
        "rebound_spin_std": {},
        "rebound_vel_std": {},
    }
    for a in (0.5, 0.2, 0.1, 0.05, 0.044, 0.02, 0.01, 0.005, 0.001):
        out["accel_std"][str(a)] = float(loglik(dataclasses.replace(base, accel_std=jnp.asarray(a))))
    small = cfg_of({**CAL, "accel_std": 0.005})
    for a in (30.0, 10.0, 3.0, 1.0, 0.1):
        out["rebound_spin_std"][str(a)] = float(
            loglik(dataclasses.replace(small, rebound_spin_std=jnp.asarray(a)))
        )
    for a in (0.05, 0.01, 0.003, 0.001):
        kw = {
            **CAL,
            "accel_std": 0.005,
            "rebound_spin_std": 3.0,
            "rebound_vel_std": a,
            "rebound_normal_std": a,
        }
        out["rebound_vel_std"][str(a)] = float(loglik(cfg_of(kw)))
    for name, scan in out.items():
        if isinstance(scan, dict):
            log(f"log-likelihood by {name}: " + ", ".join(f"{k}: {v:.1f}" for k, v in scan.items()))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plane", choices=("bounce", "default", "both"), default="both")
    ap.add_argument("--only", nargs="*", help="run only these settings (names as in SETTINGS)")
    ap.add_argument("--no-scan", action="store_true", help="skip the likelihood scan")
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument(
        "--calibrated",
        nargs="*",
        metavar="OPTIONS",
        help="also score the model files `ppjax calibrate` writes (`calibration.calibrate`, from the true "
        "coefficients) on another seeded set of the same kind: one per OPTIONS ('default', or options such as "
        "'bounces=refit,learned=off')",
    )
    args = ap.parse_args(argv)
    params = ppjax.BallParams().astype(jnp.float64)
    settings = {k: v for k, v in SETTINGS.items() if not args.only or k in args.only}
    result_fit = {}
    if args.calibrated is not None:
        from ppjax import calibration

        train = ppjax.simulate(args.n, seed=args.seed + 1000, rate_hz=RATE_HZ, noise_m=0.002)
        for options in args.calibrated or ["default"]:
            kw = dict(o.split("=", 1) for o in options.split(",")) if options != "default" else {}
            # What `ppjax calibrate` writes: the fit, its tuning and the held-out check's choice of file.
            res = calibration.calibrate(train, init=ppjax.BallParams(), say=print, **kw)
            with tempfile.TemporaryDirectory() as tmp:
                res.save(Path(tmp) / "model.json", force=False)
                model = ppjax.load_model(Path(tmp) / "model.json").astype(jnp.float64)
            settings[f"calibrated from the truth ({options})"] = ({}, None, "batch", model)
            result_fit[options] = ppjax.model_to_dict(model)
    result = {"seed": args.seed, "leads_s": LEADS, "rate_hz": RATE_HZ, "noise_m": 0.002, "planes": {}}
    if result_fit:
        result["calibrated"] = result_fit
    for plane in ("bounce", "default") if args.plane == "both" else (args.plane,):
        print(f"--- plane: {plane}", flush=True)
        d = make_set(args.n, args.seed, plane)
        out = run(d, settings, params)
        result["planes"][plane] = {"n": int(len(d["t"])), **out}
        print(json.dumps(out["bounce"], indent=1))
        print(table(out), flush=True)
    if not args.no_scan:
        result["loglik_scan"] = likelihood_scan(args.n, args.seed)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
