"""Rebound models compared on real bounces: residuals from what the filter knows, and held-out hitting error.

For each real set (SpinDOE, MPI: under `$PPJAX_DATA`, the folder `benchmarks/get_data.py --out DIR` writes,
else `../shared/data` beside the checkout) and each rebound model of
`BallParams.rebound` ("linear" = eq. 5-6, "friction", "speed", "learned" = the speed model plus the network
`ppjax.ReboundResidual`):

1. **The bounces**, measured as `calibration fit` measures them (`calibration._bounces`), for every trajectory
   with a bounce capture (`ppjax.find_bounce`):
   - *before*: `ppjax.track` (default `FilterConfig`: spin in the EKF state, zero spin prior) on the captures
     before the bounce capture; its state, spin and their covariances at the last one are flown to the contact
     height (the impact time located by Newton, the flight's Jacobian carrying the covariance): the impact
     velocity and spin with their covariance `P` (the state-spin cross-covariance is not returned by `track`
     and is taken as zero). Spin sources: the filter's estimate, zero (with zero covariance), and on SpinDOE the
     measured spin label (std 30 rad/s).
   - *after*: a flight fit (drag + Magnus, Gauss-Newton on position, state and spin free with a weak spin prior
     of std 300 rad/s) to the captures after the bounce capture, up to the next low point or 0.15 s, flown back
     to the contact height: the post-bounce velocity `v2` and its covariance `C` (residual-scaled).
   - *residual*: `r = v2 - rebound(v, w)`, with covariance `S = J P J^T + C + diag(q_t^2, q_t^2, q_n^2)` (`J`
     the model's Jacobian in (v, w), `q_t`, `q_n` a fitted model error along and normal to the table [m/s]).
2. **Calibration on folds.** Each model's velocity coefficients (linear: a1-a4, e_z; friction: e_z, mu; speed:
   the same as linear and e_zv, a_angle, a_side) and `q_t`, `q_n` are fitted by the Gaussian negative
   log-likelihood of the residuals on the training folds (`calibration._bounces.fit_rebound` without the priors: damped Newton on the
   coefficients' unconstrained variables), and the held-out bounces are scored: rms residual per axis and mean NLL per bounce.
   The learned rebound: on the same training bounces, `calibration.fit_learned(force=True)` on top of the
   fold's fitted speed model (its own 5-fold cross-validation inside them choosing the inputs and the weight
   decay), the network also where the calibration would not keep it (`kept`), so that the row is always the
   network's. Its model error is then
   fitted by maximum likelihood on the training bounces like the physical models' (the network fixed), but its
   held-out NLL is scored with the levels `fit_learned` measured from its cross-validation's held-out residuals
   (on the bounces it was fitted to, the network's residual, and the model error fitted with it, are smaller
   than held out); beside it, the speed model's NLL with its levels from the same cross-validation.
3. **Held-out hitting error.** The fold's fitted model runs `ppjax.track` on the held-out trajectories
   (default `FilterConfig`, plane per trajectory by the rule of `ppjax evaluate`: 0.15 s after the first
   bounce), scored by the fused prediction's 3-D error at the last capture
   before the bounce, and by lead (median over the captures in 0.05 s bins before the crossing). Every model
   runs with the same default rebound noise; the speed model and the learned rebound also with the levels
   `fit_learned` measured for each from the held-out residuals of its cross-validation (`levels_physical`,
   `levels_learned`: the same procedure for both).
   With `--calibrate`, each model is also calibrated with `calibration.fit` (trajectory fit, `--free` the
   model's default) on the training folds, and scored the same way.

Flight coefficients (k_d, k_m) are the shipped fitted files' (`data/params_*.json`), the same for every model;
the spin-coupling terms b1-b4 and e_w stay at their defaults (the velocity residual does not see them).

With `--synthetic`, the same comparison on `ppjax.simulate` shots whose rebound is the friction model
(`SYNTH_TRUTH`), from the true flight, frame and contact height, the true spin as the "measured" one, and the
true model in place of the shipped file: a set where the answer is known.

    python tools/rebound_models.py [--folds 2] [--sets spindoe,mpi] [--synthetic] [--calibrate] [--json PATH]

Writes `benchmarks/results/rebound_models.json` and prints the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import ppjax  # noqa: E402
from ppjax import calibration  # noqa: E402
from ppjax.calibration import _bounces  # noqa: E402
from ppjax.calibration._evaluate import planes_for, reference_crossings  # noqa: E402

DATA = Path(os.environ.get("PPJAX_DATA", ROOT.parent / "shared" / "data"))
SETS = {
    "spindoe": (DATA / "spindoe" / "trajectories", ROOT / "data" / "params_spindoe.json"),
    "mpi": (DATA / "mpi_ball_prediction", ROOT / "data" / "params_mpi.json"),
}
MODELS = ("linear", "friction", "speed")  # the physical models, fitted by `_bounces.fit_rebound`
LEARNED = "learned"  # the speed model plus `ppjax.ReboundResidual`, fitted by `_learned.fit_learned`
LABEL_STD = 30.0  # [rad/s], SpinDOE's measured spin as a prior
# The synthetic set: the friction model is the truth, with a low mu so that many bounces slide (eq. 5's
# retention then misses the slip's dependence on speed and spin) and a restitution unlike eq. 5's default.
SYNTH_TRUTH = {"mu": 0.15, "e_z": 0.85}
SYNTH_N = 300
SYNTH_SEED = 0
SYNTH_LABEL_STD = 1.0  # [rad/s], the true spin given as the "measured" one
LEADS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4)


def base_params(set_name: str) -> ppjax.BallParams:
    """The shipped file's flight, frame and contact height, the rebound coefficients at their defaults."""
    fitted = ppjax.load_params(SETS[set_name][1])
    keep = {
        k: getattr(fitted, k)
        for k in ("k_d", "k_m", "g", "ball_radius", "table_height", "contact_offset", "table_x", "table_y")
    }
    return ppjax.BallParams(**keep).astype(jnp.float64)


# ---------------------------------------------------------------------------------------------------------------
# The bounces: before (the filter) and after (a flight fit)


def impact_before(params, traj, windows, label_std=LABEL_STD):
    """The filter's impact velocity and spin (M, 6) and covariance (M, 6, 6), by spin source: the filter's
    estimate, zero, and the measured label where the set has one; and whether the filter runs before each
    bounce (M,)."""
    state, state_cov, spin_f, spin_cov, filtered = _bounces.filter_before(
        params, ppjax.FilterConfig(), traj, windows
    )
    sources = {"filter": (spin_f, spin_cov), "zero": (np.zeros_like(spin_f), np.zeros_like(spin_cov))}
    rows = np.array([w[0] for w in windows])
    if traj.spin is not None and np.isfinite(traj.spin[rows]).all():
        sources["measured"] = (traj.spin[rows], np.broadcast_to(label_std**2 * np.eye(3), spin_cov.shape))
    impacts = {
        name: _bounces.impact_from(params, state, state_cov, w, wc) for name, (w, wc) in sources.items()
    }
    return impacts, filtered


# ---------------------------------------------------------------------------------------------------------------
# The residual likelihood and its fit


def _model_params(base, model, values):
    return dataclasses.replace(base, **values, rebound=model)


def nll_terms(base, model, values, log_q, vw, p_cov, v2, c_post):
    """Per bounce: negative log-likelihood and the residual (M, 3)."""
    params = _model_params(base, model, {k: jnp.asarray(v) for k, v in values.items()})
    return params_nll_terms(params, log_q, vw, p_cov, v2, c_post)


def params_nll_terms(params, log_q, vw, p_cov, v2, c_post):
    bounces = _bounces.Bounces(np.arange(len(vw)), vw, p_cov, v2, c_post)
    return _bounces.residual_nll(params, jnp.asarray(log_q), bounces.arrays())


def fit_model(base, model, vw, p_cov, v2, c_post, train):
    """The model's coefficients and log q by maximum likelihood on the training bounces (`_bounces.fit_rebound`
    without the priors: the comparison asks what each model can do)."""
    b = _bounces.Bounces(np.flatnonzero(train), vw[train], p_cov[train], v2[train], c_post[train])
    names = _bounces.VELOCITY_NAMES[model]
    _, fit = _bounces.fit_rebound(_model_params(base, model, {}), b, names, prior_weight=0.0)
    return fit.values, _log_q(fit)


def _log_q(fit):
    """The model error of a `_bounces.ReboundFit` as `log_q`: along the travel, across it, normal."""
    return [math.log(max(q, 1e-12)) for q in (fit.q, fit.q_lateral, fit.q_normal)]


def _cv_log_q(levels):
    """`fit_learned`'s levels (`FilterConfig` field -> std [m/s]) as `log_q`."""
    return [math.log(levels[n]) for n in _bounces.LEVEL_NAMES]


def fit_learned_forced(speed, b):
    """The learned rebound on top of the fitted speed model `speed`, on the bounces `b`: `(params, log_q,
    fit, check)`, the network always (`fit_learned(force=True)`: also where it is not kept, `fit.kept`), and
    its model error by maximum likelihood on `b` like the physical models' (the network fixed); `check` is
    None (kept for the JSON's layout)."""
    params, fit = calibration.fit_learned(speed, b, force=True)
    _, qfit = _bounces.fit_rebound(params, b, (), prior_weight=0.0)
    return params, _log_q(qfit), fit, None


def _residual_summary(nll, r, axes):
    out = {"n": int(r.shape[0]), "nll": float(np.mean(nll))}
    for name, ax in axes.items():
        out[f"rms_{name}"] = float(np.sqrt(np.mean(r[:, ax] ** 2)))
    tangential = np.linalg.norm(r[:, :2], axis=1)
    out["rms_tangential"] = float(np.sqrt(np.mean(tangential**2)))
    out["median_tangential"] = float(np.median(tangential))
    return out


def residual_scores(base, model, values, log_q, vw, p_cov, v2, c_post, axes):
    values = {k: jnp.asarray(v) for k, v in values.items()}
    nll, r = nll_terms(base, model, values, log_q, vw, p_cov, v2, c_post)
    return _residual_summary(np.asarray(nll), np.asarray(r), axes)


# ---------------------------------------------------------------------------------------------------------------
# Held-out hitting error


def pre_bounce_index(traj: ppjax.Trajectories, params: ppjax.BallParams, last: np.ndarray) -> np.ndarray:
    """(N,) index of the last capture before the first bounce that comes before `last` (-1: none): the bounce
    of `ppjax.find_bounce`, on the true positions where the set has them, with at least 2 captures before it.
    """
    pos = traj.pos if traj.true_state is None else traj.true_state[..., :3]
    bounce = ppjax.find_bounce(params, traj.t, pos, traj.mask)
    out = np.full(len(traj), -1)
    for i in np.flatnonzero((last >= 0) & (bounce >= 0) & (bounce <= last)):
        before = np.flatnonzero(traj.mask[i, : bounce[i]])
        if before.size >= 2:
            out[i] = before[-1]
    return out


def hit_errors_matrix(params, traj, plane, ref, last, config):
    """(N, T) 3-D error [m] of the fused prediction at every capture up to the last before the crossing (NaN
    where there is no valid prediction)."""
    res = ppjax.track(params, traj.t, traj.pos, traj.mask, plane, config=config)
    hit, valid = np.asarray(res.steps.hit), np.asarray(res.steps.hit_valid)
    err = np.linalg.norm(hit[..., :3] - ref[:, None, :3], axis=-1)
    upto = np.arange(traj.mask.shape[1])[None, :] <= last[:, None]
    return np.where(valid & traj.mask & upto & (last[:, None] >= 0), err, np.nan)


def score_common(errors, traj, ref, pre):
    """Per candidate: errors at the last capture before the bounce and by lead, over the captures where every
    candidate has a valid prediction (the same captures for all)."""
    common = np.all([np.isfinite(e) for e in errors.values()], axis=0)
    lead = ref[:, 3:4] - traj.t
    rows = np.flatnonzero(pre >= 0)
    pre_ok = rows[common[rows, pre[rows]]]
    out = {}
    for label, e in errors.items():
        entry = {"pre_bounce": _summary(e[pre_ok, pre[pre_ok]]), "by_lead": {}}
        for c in LEADS:
            sel = common & (np.abs(lead - c) <= 0.025)
            entry["by_lead"][f"{c:.2f}"] = _summary(e[sel])
        out[label] = entry
    return out


def _summary(errors):
    if errors.size == 0:
        return {"n": 0, "median": float("nan"), "p90": float("nan")}
    return {
        "n": int(errors.size),
        "median": float(np.median(errors)),
        "p90": float(np.percentile(errors, 90)),
    }


# ---------------------------------------------------------------------------------------------------------------


def run_set(set_name, folds, seed, calibrate, say, limit=0):
    path, _ = SETS[set_name]
    traj = ppjax.load_trajectories(path)
    if limit:
        traj = traj.select(np.arange(min(limit, len(traj))))
    reference = ("shipped", ppjax.load_params(SETS[set_name][1]).astype(jnp.float64))
    return compare(set_name, traj, base_params(set_name), reference, folds, seed, calibrate, say, LABEL_STD)


def synthetic_truth() -> ppjax.BallParams:
    return ppjax.BallParams(rebound="friction", **SYNTH_TRUTH).astype(jnp.float64)


def run_synthetic(folds, seed, calibrate, say, limit=0):
    """The same comparison on shots simulated with the friction model (`SYNTH_TRUTH`): every model starts from
    the true flight, frame and contact height, its rebound coefficients at their defaults; the true spin is
    the "measured" one."""
    truth = synthetic_truth()
    traj = ppjax.simulate(limit or SYNTH_N, params=truth, seed=SYNTH_SEED)
    traj = dataclasses.replace(traj, spin=traj.true_spin)
    keep = {
        k: getattr(truth, k)
        for k in ("k_d", "k_m", "g", "ball_radius", "table_height", "contact_offset", "table_x", "table_y")
    }
    base = ppjax.BallParams(**keep).astype(jnp.float64)
    out = compare("synthetic", traj, base, ("truth", truth), folds, seed, calibrate, say, SYNTH_LABEL_STD)
    out["truth"] = {"rebound": truth.rebound, **SYNTH_TRUTH, "n_shots": len(traj), "seed": SYNTH_SEED}
    return out


def compare(set_name, traj, base, reference, folds, seed, calibrate, say, label_std):
    long_axis = (
        0 if float(base.table_x[1] - base.table_x[0]) >= float(base.table_y[1] - base.table_y[0]) else 1
    )
    axes = {"travel": long_axis, "lateral": 1 - long_axis, "vertical": 2}
    t0 = time.perf_counter()
    windows = _bounces.bounce_windows(base, traj)
    say(f"[{set_name}] {len(traj)} trajectories, {len(windows)} usable bounces; fitting before and after")
    before, filtered = impact_before(base, traj, windows, label_std)
    v2, c_post, post_rms = _bounces.flight_after(base, traj, windows)
    # Left out as `calibration fit` leaves them out: a flight fit after the bounce that does not follow the
    # captures, a filter not running before the bounce or already past it.
    good = (post_rms <= _bounces.POST_RMS_MAX) & filtered & (before["filter"][0][:, 2] < 0)
    say(
        f"[{set_name}] left out {int((~good).sum())} bounces (post-bounce fit rms > 4 mm or no filter before or past the bounce)"
    )
    windows = [w for w, g in zip(windows, good) if g]
    before = {k: (a[good], b[good]) for k, (a, b) in before.items()}
    v2, c_post, post_rms = v2[good], c_post[good], post_rms[good]
    say(
        f"[{set_name}] post-bounce flight fits: rms {1e3 * np.median(post_rms):.1f} mm (median), "
        f"velocity std {np.median(np.sqrt(np.einsum('nii->ni', c_post)), axis=0).round(3)} m/s; "
        f"{time.perf_counter() - t0:.0f} s"
    )
    rows = np.array([w[0] for w in windows])
    rng = np.random.default_rng(seed)
    fold_of_traj = rng.permutation(len(traj)) % folds
    fold_of_bounce = fold_of_traj[rows]
    out = {
        "n_trajectories": len(traj),
        "n_bounces": len(windows),
        "post_fit_rms_m": float(np.median(post_rms)),
    }

    # 1-2. Residuals, each model fitted on the other folds, scored on the held-out fold; the learned rebound on
    # top of the same fold's speed model.
    residuals = {}
    fitted = {}  # (model, fold) -> params, fitted with the filter's spin
    learned_fits = {}  # fold -> the learned stage's `ResidualFit`, with the filter's spin
    for source, (vw, p_cov) in before.items():
        speed_values = {}
        for model in (*MODELS, LEARNED):
            held_r = []
            for k in range(folds):
                tr, te = fold_of_bounce != k, fold_of_bounce == k
                held = tuple(a[te] for a in (vw, p_cov, v2, c_post))
                if model == LEARNED:
                    b = _bounces.Bounces(np.flatnonzero(tr), vw[tr], p_cov[tr], v2[tr], c_post[tr])
                    t_fit = time.perf_counter()
                    speed = _model_params(
                        base, "speed", {k_: jnp.asarray(v) for k_, v in speed_values[k].items()}
                    )
                    params, log_q, fit, check = fit_learned_forced(speed, b)
                    say(
                        f"[{set_name}] learned spin {source} fold {k}: {time.perf_counter() - t_fit:.0f} s, "
                        + fit.lines()[0]
                    )
                    info = {
                        "kept": fit.kept,
                        "inputs": fit.inputs,
                        "decay": fit.decay,
                        "inner_nll_physical": fit.nll_physical,
                        "inner_nll_learned": fit.nll_learned[fit.label],
                        "inner_nll_difference_se": fit.nll_difference_se,
                        "levels_physical": fit.levels_physical,
                        "levels_learned": fit.levels_learned,
                        "refit_check": check,
                    }
                    # The held-out NLL with the model error from `fit_learned`'s cross-validation (its
                    # held-out residual), not the in-sample fit's: on the bounces the network was fitted to,
                    # its residual is smaller than held out, and the in-sample model error with it. The same
                    # for the speed model beside it: a like-for-like pair.
                    info["q_in_sample"] = [math.exp(v) for v in log_q]
                    info["nll_in_sample_q"] = float(np.mean(params_nll_terms(params, log_q, *held)[0]))
                    log_q_speed = _cv_log_q(fit.levels_physical)
                    nll_speed = params_nll_terms(speed, log_q_speed, *held)[0]
                    info["nll_speed_cv_levels"] = float(np.mean(nll_speed))
                    log_q = _cv_log_q(fit.levels_learned)
                    if source == "filter":
                        learned_fits[k] = fit
                else:
                    values, log_q = fit_model(base, model, vw, p_cov, v2, c_post, tr)
                    params = _model_params(base, model, {k_: jnp.asarray(v) for k_, v in values.items()})
                    info = values
                    if model == "speed":
                        speed_values[k] = values
                if source == "filter":
                    fitted[(model, k)] = params
                s = params_nll_terms(params, log_q, *held)
                held_r.append((np.asarray(s[0]), np.asarray(s[1]), info, [math.exp(v) for v in log_q]))
            nll = np.concatenate([h[0] for h in held_r])
            r = np.concatenate([h[1] for h in held_r])
            entry = _residual_summary(nll, r, axes)
            entry["q"] = [h[3] for h in held_r]
            entry["learned_fit" if model == LEARNED else "coefficients"] = [h[2] for h in held_r]
            residuals[f"{model}/{source}"] = entry
            say(
                f"[{set_name}] residual {model:8s} spin {source:8s}: rms travel {entry['rms_travel']:.3f} lateral "
                f"{entry['rms_lateral']:.3f} vertical {entry['rms_vertical']:.3f} m/s, NLL {entry['nll']:.2f}"
            )
    # The defaults, unfitted, for reference.
    vw, p_cov = before["filter"]
    for model in MODELS:
        s = residual_scores(base, model, {}, math.log(0.1), vw, p_cov, v2, c_post, axes)
        residuals[f"{model}/filter/defaults"] = s
    out["residuals"] = residuals

    # 3. Held-out hitting error: every model with the default `FilterConfig` (its rebound noise the same for
    # all), and the speed model and the learned rebound with the levels `fit_learned` measured for each (the
    # same cross-validation inside the training bounces: a like-for-like pair).
    plane, plane_reason = planes_for(traj, base)
    ref, last = reference_crossings(traj, plane)
    last = np.where(plane_reason == "", last, -1)
    pre = pre_bounce_index(traj, base, last)
    default = ppjax.FilterConfig()
    candidates = {
        "linear/defaults": [(base, None, default)] * folds,
        reference[0]: [(reference[1], None, default)] * folds,
    }
    for model in (*MODELS, LEARNED):
        candidates[f"{model}/bounce-fit"] = [(fitted[(model, k)], None, default) for k in range(folds)]
    for model, field in (("speed", "levels_physical"), (LEARNED, "levels_learned")):
        candidates[f"{model}/bounce-fit, fitted levels"] = [
            (fitted[(model, k)], None, dataclasses.replace(default, **getattr(learned_fits[k], field)))
            for k in range(folds)
        ]
    if calibrate:
        for model in MODELS:
            cands = []
            for k in range(folds):
                train = np.flatnonzero(fold_of_traj != k)
                t_fit = time.perf_counter()
                res = calibration.fit(
                    traj.select(train), init=_model_params(base, model, {}), steps=100, polish=10
                )
                say(
                    f"[{set_name}] calibration.fit {model} fold {k}: {time.perf_counter() - t_fit:.0f} s, "
                    + ", ".join(f"{c.name} {c.after:.4g}" for c in res.coefficients.values())
                )
                cands.append((res.params, {c.name: c.after for c in res.coefficients.values()}, default))
            candidates[f"{model}/calibration.fit"] = cands
    errors = {}
    for label, per_fold in candidates.items():
        e = np.full(traj.mask.shape, np.nan)
        for k in range(folds):
            held = fold_of_traj == k
            e[held] = hit_errors_matrix(per_fold[k][0], traj, plane, ref, last, per_fold[k][2])[held]
        errors[label] = e
    hits = score_common(errors, traj, ref, pre)
    for label, per_fold in candidates.items():
        entry = hits[label]
        if per_fold[0][1] is not None:
            entry["coefficients"] = [p[1] for p in per_fold]
        if label.startswith(LEARNED):
            entry["kept"] = [learned_fits[k].kept for k in range(folds)]
        if label.endswith("fitted levels"):
            entry["levels"] = [{n: float(getattr(p[2], n)) for n in _bounces.LEVEL_NAMES} for p in per_fold]
        say(
            f"[{set_name}] hitting {label:24s}: at the last capture before the bounce median "
            f"{100 * entry['pre_bounce']['median']:.2f} cm (n {entry['pre_bounce']['n']}); by lead "
            + " ".join(f"{c}: {100 * entry['by_lead'][f'{c:.2f}']['median']:.2f}" for c in LEADS)
        )
    out["hitting"] = hits
    out["elapsed_s"] = time.perf_counter() - t0
    return out


def print_tables(results):
    for set_name, r in results.items():
        print(
            f"\n## {set_name}: {r['n_bounces']} bounces of {r['n_trajectories']} trajectories (held-out folds)"
        )
        print(
            "\n| model / spin before the bounce | rms travel | rms lateral | rms vertical | median tangential | "
            "NLL per bounce |"
        )
        print("|---|---|---|---|---|---|")
        for label, e in r["residuals"].items():
            print(
                f"| {label} | {e['rms_travel']:.3f} | {e['rms_lateral']:.3f} | {e['rms_vertical']:.3f} | "
                f"{e['median_tangential']:.3f} | {e['nll']:.2f} |"
            )
        leads = list(next(iter(r["hitting"].values()))["by_lead"])
        print(
            "\n| model | before the bounce: median [p90] | " + " | ".join(f"lead {c} s" for c in leads) + " |"
        )
        print("|---|---|" + "---|" * len(leads))
        for label, e in r["hitting"].items():
            pb = e["pre_bounce"]
            cells = " | ".join(f"{100 * e['by_lead'][c]['median']:.2f}" for c in leads)
            print(
                f"| {label} | {100 * pb['median']:.2f} [{100 * pb['p90']:.1f}] cm (n {pb['n']}) | {cells} |"
            )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="spindoe,mpi")
    ap.add_argument("--folds", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--limit", type=int, default=0, help="only the first N trajectories of each set (a quick try)"
    )
    ap.add_argument("--calibrate", action="store_true", help="also calibrate each model with calibration.fit")
    ap.add_argument(
        "--synthetic",
        action="store_true",
        help=f"also the synthetic set whose truth is the friction model ({SYNTH_N} shots; --limit N: N shots)",
    )
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results" / "rebound_models.json"))
    args = ap.parse_args(argv)
    names = [s.strip() for s in args.sets.split(",") if s.strip()]
    missing = [n for n in names if n not in SETS or not SETS[n][0].exists()]
    if missing:
        print(f"real data not found for {missing} under {DATA} (set PPJAX_DATA)", file=sys.stderr)
        return 2
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    results = {n: run_set(n, args.folds, args.seed, args.calibrate, say, args.limit) for n in names}
    out = {"settings": vars(args), "results": results}
    if args.synthetic:
        out["synthetic"] = run_synthetic(args.folds, args.seed, args.calibrate, say, args.limit)
    out["elapsed_s"] = time.perf_counter() - t0
    print_tables({**results, **({"synthetic": out["synthetic"]} if args.synthetic else {})})
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
