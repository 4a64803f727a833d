"""`fit`: calibrate the ball model's coefficients on recorded (or synthetic) trajectories.

Pipeline of the trajectory-fit loss (`loss="fit"`):

1. Data: valid samples first, each trajectory on its own clock, gaps refined (`_data.prepare`); initial states
   from a quadratic fit of the first samples, spins from the known (measured or synthetic-truth) spin, else 0.
2. Nuisances profiled at the initial coefficients (Levenberg-Marquardt per trajectory, first on the flight
   before the bounce alone so that the simulated ball meets the table where the captured one did): "loss
   before" is the best the initial coefficients can do, so before/after compare coefficients, not initial-state
   guesses.
3. Adam (optax) on everything, coefficients and nuisances, `steps` steps with a warmup + cosine schedule. Why
   Adam: its per-coordinate normalisation makes one learning rate fit unknowns of very different sizes
   (positions in cm, spins in hundreds of rad/s, coefficients in unconstrained units), and it tolerates the
   kinks of the robust loss and of bounces that appear or vanish at the table edge. The warmup keeps its
   first, badly normalised steps small; the cosine decay lets it settle instead of jittering around the
   optimum.
4. Trajectories the model cannot fit at all (per-sample loss over `trim` times the median: a bounce at the
   table edge that the simulation misses, a ball hitting the net or the edge) are left out, named in the
   report.
5. Polish by Levenberg-Marquardt (Gauss-Newton on the IRLS-weighted residuals, the nuisances eliminated by the
   Schur complement): near the optimum the problem is a smooth least squares, where Gauss-Newton converges in
   a few steps to a precision that first-order methods reach only after thousands.
6. Uncertainty from the curvature at the optimum with the nuisances profiled out (the Schur complement of the
   Gauss-Newton information): the Laplace value `sigma_laplace` (independent noise, scale estimated from the
   residuals) and the per-trajectory sandwich `sigma_robust` (a linearised bootstrap over trajectories: it
   holds when residuals within a trajectory are correlated, i.e. when the model is imperfect, as on real
   data). The reported sigma is the larger one.

With `loss="nll"` the loss is the EKF's innovation negative log-likelihood (no nuisances; the filter's noise
levels can be free too), Adam then damped Newton (Hessian by central differences of the gradient), the same two
uncertainties.

Both are MAP fits: every free coefficient's sourced prior (`_priors.PRIORS`) is part of the loss in Adam and in
the polish, so a coefficient the data cannot see stays at its prior. Last, the filter's noise levels of the
model file (`filter_config`) are fitted under the tracker's own EKF likelihood (`_noise`). `_validate.calibrate`
wraps `fit` with the held-out check of `calibration fit`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import ppjax

from . import _solve
from ._coeffs import (
    NOISE_BOUNDS,
    REBOUND_NAMES,
    SPIN_NAMES,
    check_rebound_names,
    jacobian_diag,
    make_coefficients,
    parse_free,
    u_from_values,
    values_from_u,
)
from ._data import before_first_low, initial_states, known_spin, prepare, split
from ._evaluate import HitErrors, hit_errors
from ._losses import EKFLikelihood, TrajectoryFit
from ._noise import NOISE_FITTED, fit_noise
from ._priors import PRIORS, prior_arrays

LOSSES = ("fit", "nll")
# Adam's learning rate of the nuisances relative to the coefficients' (see `_solve.adam`).
NUISANCE_LR = 0.1


@dataclasses.dataclass(frozen=True)
class CoefficientFit:
    """One free coefficient: start, fitted value, uncertainties (1 sigma) and what the data can say about
    it."""

    name: str
    before: float
    after: float
    sigma: float  # the larger of the two below
    sigma_laplace: float
    sigma_robust: float
    flag: str = ""  # "" when determined; else why not (or how poorly)
    prior_mean: float = math.nan  # the prior (`_priors.PRIORS`) the MAP fit used; NaN: none
    prior_std: float = math.nan

    @property
    def rel_sigma(self) -> float:
        return self.sigma / abs(self.after) if self.after != 0 else math.inf


@dataclasses.dataclass(eq=False)
class FitResult:
    """What `fit` returns. `params` (and, for `loss="nll"`, `config`) are the fitted model; `save` writes
    it."""

    params: ppjax.BallParams
    init_params: ppjax.BallParams
    config: ppjax.FilterConfig | None
    loss: str
    coefficients: dict[str, CoefficientFit]
    loss_before: float  # per residual component (fit) or per capture coordinate (nll)
    loss_after: float
    correlation: np.ndarray  # (k, k) of the free coefficients
    history: list  # (stage, step, loss, elapsed_s)
    train: np.ndarray  # indices into the input set
    holdout: np.ndarray
    names: np.ndarray  # names of the fitted (train) trajectories
    excluded: np.ndarray  # names of train trajectories left out of the final fit (see `trim`)
    n_bounced: int  # fitted trajectories whose simulation bounces (fit loss; -1 for nll)
    spin_source: str
    settings: dict
    elapsed_s: float
    states0: np.ndarray | None = None  # (N_train, 6) fitted initial states (fit loss)
    spins0: np.ndarray | None = None  # (N_train, 3) fitted initial spins
    hit_before: HitErrors | None = None  # held-out hitting-point errors, initial coefficients
    hit_after: HitErrors | None = None  # ... fitted coefficients
    evaluations: dict = dataclasses.field(default_factory=dict)  # label -> (before, after), first = hit_*
    notes: list = dataclasses.field(default_factory=list)
    # The tracker's settings: the starting ones and those written with the fit (noise levels fitted).
    filter_config0: ppjax.FilterConfig | None = None
    filter_config: ppjax.FilterConfig | None = None
    noise: dict = dataclasses.field(default_factory=dict)  # level -> (start, fitted); see `_noise.fit_noise`
    validation: object = None  # a `_validate.Validation` where the fit was checked on held-out trajectories
    fusion: object = None  # a `_fusion.FusionChoice` where the fusion's memory was chosen on the fitting set

    @property
    def free(self) -> tuple[str, ...]:
        return tuple(self.coefficients)

    def save(self, path: str | os.PathLike, *, force: bool = False) -> str:
        """Write the model file: `BallParams` and the filter settings (`ppjax.load_params`, `ppjax.load_config`).

        Where the fit was checked on held-out trajectories (`validation`), the file that predicted best there
        (`Validation.choice`): the fitted one, the fitted coefficients with the starting filter settings, or
        the starting one; with `force` (or unchecked) the fitted one. **Returns:** which was written,
        `"fitted"`, `"coefficients"` or `"initial"`.
        """
        choice = "fitted" if self.validation is None or force else self.validation.choice
        params = self.init_params if choice == "initial" else self.params
        config = self.filter_config if choice == "fitted" else self.filter_config0
        ppjax.save_params(params, path, config=config)
        return choice

    def report(self) -> str:
        from ._report import format_report

        return format_report(self)


# ---------------------------------------------------------------------------------------------------------------


def _as_trajectories(data) -> ppjax.Trajectories:
    """A `Trajectories`, a path, or several of either (concatenated; a spin missing from one set is NaN)."""
    if isinstance(data, ppjax.Trajectories):
        return data
    if isinstance(data, (str, os.PathLike)):
        return ppjax.load_trajectories(data)
    sets = [_as_trajectories(d) for d in data]
    if len(sets) == 1:
        return sets[0]
    items, names, spins, truth = [], [], [], []
    for k, s in enumerate(sets):
        for i in range(len(s)):
            m = s.mask[i]
            items.append((s.t[i][m], s.pos[i][m]))
            names.append(f"{k}:{s.names[i]}")
        spins.append(s.spin if s.spin is not None else np.full((len(s), 3), np.nan))
        truth.append(s.true_spin if s.true_spin is not None else np.full((len(s), 3), np.nan))
    spin = np.concatenate(spins)
    true_spin = np.concatenate(truth)
    return ppjax.stack_trajectories(
        items,
        names,
        spin=None if np.all(np.isnan(spin)) else spin,
        true_spin=None if np.all(np.isnan(true_spin)) else true_spin,
    )


def parse_noise(noise) -> tuple[str, ...]:
    """The noise levels to fit (a tuple, a comma-separated string, "none" or None: none)."""
    if noise is None or (isinstance(noise, str) and noise.strip().lower() in ("", "none")):
        return ()
    if isinstance(noise, str):
        noise = [n.strip() for n in noise.split(",") if n.strip()]
    unknown = [n for n in noise if n not in NOISE_BOUNDS]
    if unknown:
        raise ValueError(f"cannot fit the noise level(s) {unknown}: known {list(NOISE_BOUNDS)}")
    return tuple(noise)


def _effective_prior_weight(prob, u, nu, batch, n_obs: int) -> float:
    """The weight of the prior against the trajectory fit's data term, from the data at `(u, nu)`.

    The data term counts every residual as independent at the assumed noise. On real data the residuals are
    larger (the variance factor `scale`) and correlated within a trajectory (the model is imperfect), so the
    data know less than the term's curvature says: the per-trajectory sandwich variance over the Laplace one
    measures by how much. The weight is `scale` times the median of that ratio over the coefficients (at
    least 1): the prior then weighs against the information the data actually carry.
    """
    info, scores, scale, _ = _solve.fit_curvature(prob, u, nu, batch, n_obs)
    used = np.asarray(batch[6]) > 0
    k = np.asarray(info).shape[0]
    sig_l, sig_r, _, _ = _uncertainty(np.asarray(info), np.asarray(scores)[used], scale, np.ones(k))
    ok = np.isfinite(sig_l) & np.isfinite(sig_r) & (sig_l > 0)
    ratio = float(np.median((sig_r[ok] / sig_l[ok]) ** 2)) if ok.any() else 1.0
    return max(1.0, scale * max(1.0, ratio))


def _uncertainty(info: np.ndarray, scores: np.ndarray, scale: float, dvdu: np.ndarray):
    """Laplace and sandwich standard deviations in coefficient units, the correlation, and degenerate
    directions.

    `info` (k, k) is the information in the unconstrained coordinates (curvature of the loss), `scores` (N, k)
    the per-trajectory gradients, `scale` the residual variance factor of the Laplace value, `dvdu` (k,) the
    coefficient's derivative with respect to its unconstrained variable.
    """
    k = info.shape[0]
    evals, evecs = np.linalg.eigh(0.5 * (info + info.T))
    top = max(evals.max(), 1e-300)
    good = evals > 1e-10 * top
    inv = (evecs[:, good] / evals[good]) @ evecs[:, good].T
    cov_l = scale * inv
    n = scores.shape[0]
    meat = scores.T @ scores * (n / max(n - 1, 1))
    cov_r = inv @ meat @ inv
    sig_l = np.sqrt(np.maximum(np.diag(cov_l), 0.0)) * np.abs(dvdu)
    sig_r = np.sqrt(np.maximum(np.diag(cov_r), 0.0)) * np.abs(dvdu)
    # Directions the data does not see at all: infinite uncertainty along them.
    null = evecs[:, ~good]
    loading = np.sum(null**2, axis=1) if null.size else np.zeros(k)
    sig_l = np.where(loading > 1e-2, np.inf, sig_l)
    sig_r = np.where(loading > 1e-2, np.inf, sig_r)
    sd = np.sqrt(np.maximum(np.diag(cov_l), 1e-300))
    corr = cov_l / np.outer(sd, sd)
    return sig_l, sig_r, corr, loading


def _flags(names, values, sigmas, loading, corr, coefs, *, n_bounced, spin_known_any, spin_mode, rel_tol):
    flags = {}
    for i, name in enumerate(names):
        notes = []
        if name in REBOUND_NAMES and n_bounced == 0:
            notes.append("not determined: no bounce in the fitted data")
        elif loading[i] > 1e-2 or not np.isfinite(sigmas[i]):
            notes.append("not determined: the loss is flat along it")
        elif abs(values[i]) > 0 and sigmas[i] / abs(values[i]) > rel_tol:
            notes.append(f"poorly determined: sigma/value {sigmas[i] / abs(values[i]):.0%} > {rel_tol:.0%}")
        c = coefs[i]
        if c.kind == "interval":
            frac = (values[i] - c.lo) / (c.hi - c.lo)
            if frac < 1e-3 or frac > 1 - 1e-3:
                notes.append(f"at the edge of its range ({c.lo:g}, {c.hi:g})")
        elif abs(values[i]) < 1e-3 * c.scale:
            notes.append(f"at the edge of its range (driven to 0 from {c.scale:g})")
        if name in SPIN_NAMES and not spin_known_any and spin_mode != "fixed":
            notes.append("spin unknown: confounded with the fitted spins")
        strong = [names[j] for j in range(len(names)) if j != i and abs(corr[i, j]) > 0.95]
        if strong:
            notes.append("correlated (|r| > 0.95) with " + ", ".join(strong))
        flags[name] = "; ".join(notes)
    return flags


EVAL_SPIN = ("auto", "fixed", "default", "both")


def _eval_configs(eval_spin, eval_config, known, measured):
    """The tracker settings the held-out error is scored with: `[(label, config, spin), ...]`.

    - "spin fixed at the known spin": `spin_mode="fixed"` at the spin the fit knew (measured or synthetic
      truth), so that the coefficients, not the spin estimate, decide the prediction;
    - "default tracker": `FilterConfig()` (spin estimated in the EKF state) with the set's measured spin, if
      any, as its prior (what `ppjax track` does), never a synthetic truth.
    """
    if eval_spin not in EVAL_SPIN:
        raise ValueError(f"eval_spin must be one of {EVAL_SPIN}, got {eval_spin!r}")
    fixed = ("tracker with the spin fixed at the known spin", ppjax.FilterConfig(spin_mode="fixed"), known)
    default = ("default tracker (spin estimated)", eval_config or ppjax.FilterConfig(), measured)
    if eval_spin == "fixed" and known is None:
        raise ValueError("eval_spin='fixed' needs a known spin")
    if eval_spin == "fixed" or (eval_spin == "auto" and known is not None):
        return [fixed]
    if eval_spin == "both" and known is not None:
        return [fixed, default]
    return [default]


def fit(
    data,
    *,
    init: ppjax.BallParams | str | os.PathLike | None = None,
    free: Sequence[str] | str | None = None,
    loss: str = "fit",
    steps: int = 300,
    lr: float = 0.02,
    polish: int = 20,
    profile: int = 6,
    robust: str = "huber",
    delta: float = 3.0,
    meas_std: float = 0.002,
    spin_mode: str | None = None,
    spin_std: float = 30.0,
    spin_source: str = "auto",
    config: ppjax.FilterConfig | None = None,
    holdout: float = 0.0,
    seed: int = 0,
    plane=None,
    trim: float = 10.0,
    rel_tol: float = 0.1,
    max_interval: float = 0.01,
    eval_config: ppjax.FilterConfig | None = None,
    eval_spin: str = "auto",
    prior_weight: float | str = "auto",
    filter_config: ppjax.FilterConfig | None = None,
    noise: Sequence[str] | str | None = NOISE_FITTED,
    min_width: int = 0,
    progress: Callable[[str], None] | bool | None = None,
) -> FitResult:
    """Fit the free coefficients of `init` to trajectories; every other coefficient (and the table) stays
    frozen.

    **Arguments:**

    - `data`: a `ppjax.Trajectories`, a path `ppjax.load_trajectories` reads, or a list of them
      (concatenated).
    - `init`: the starting `BallParams` (or a JSON path); it also carries the frame: table height and extent.
    - `free`: names to fit (tuple or "k_d,k_m,..."); default `k_d, k_m, a1, a2, b1, b2, e_z` (with
      `init.rebound="friction"`: `k_d, k_m, e_z, mu`; `"speed"`: the linear default and `e_zv, a_angle`). The noise levels
      `meas_std, accel_std, rebound_vel_std, rebound_spin_std, spin_std` may be free with `loss="nll"`.
    - `loss`: `"fit"` (trajectory fit, robust) or `"nll"` (EKF innovation likelihood).
    - `steps`, `lr`: Adam steps and peak learning rate (unconstrained units; 0.02 = about 2% per step).
    - `polish`: Levenberg-Marquardt (fit) or Newton (nll) iterations after Adam; `profile`: nuisance-only
      iterations before Adam (fit).
    - `robust`, `delta`: `"huber"`, `"cauchy"` or `"l2"`, and the threshold in units of `meas_std` [m], the
      camera noise the residuals are scaled by.
    - `spin_mode`: `"prior"` (fit each spin, Gaussian prior of std `spin_std` [rad/s] at the known spin),
      `"fixed"` (hold it at the known spin), `"free"` (fit it, no prior). Default: `"prior"` where a spin is
      known, else `"free"`. `spin_source`: `"auto"` (the set's measured spin, else a synthetic set's truth),
      `"measured"`, `"truth"`, `"none"`.
    - `config`: the filter settings of `loss="nll"` (default `FilterConfig(gate=inf)`, spin `"fixed"` at the
      known spin where there is one, else `"rls"`). The gate is off by default: gated captures make the
      likelihood piecewise.
    - `holdout`, `seed`: the fraction of trajectories held out (never fitted) and the seed of the split; the
      held-out hitting-point error is scored with the initial and the fitted coefficients on `plane` (default
      the set's own, else a plane per trajectory by the rule of `ppjax evaluate`). `eval_spin`: the tracker's
      spin there: `"fixed"` at the known spin, `"default"` (`eval_config`, default `FilterConfig()`, spin
      estimated), `"both"`, or `"auto"` (fixed where a spin is known, else default).
    - `trim`: leave out trajectories whose loss per residual exceeds `trim` times the median (0: keep all).
    - `rel_tol`: a coefficient with sigma / |value| above it is flagged as poorly determined.
    - `max_interval`: longest integration step of the trajectory fit [s] (longer gaps are split).
    - `prior_weight`: the weight of the coefficients' priors (`_priors.PRIORS`; the fit is MAP): a number (0:
      no prior, maximum likelihood), or `"auto"`: for the trajectory fit, first (Adam) the residual variance
      factor at the initial coefficients (at least 1), then (the polish) that factor at the fitted ones times
      the median inflation of the per-trajectory sandwich variance over the Laplace one (see
      `_effective_prior_weight`: the data term then counts at the information the data carry); 1 for the EKF
      likelihood.
    - `filter_config`: the tracker's settings the model file starts from (default: the `"filter"` object of
      `init` where it is a path, else `FilterConfig()`); `noise`: its noise levels fitted to the fitted
      trajectories after the coefficients (MAP under the EKF likelihood with the tracker's own settings, see
      `_noise`); default `meas_std, accel_std, rebound_vel_std`; `None` or `()` fits none. The result's
      `filter_config` is what `save` writes.
    - `min_width`: pad the fitted arrays to at least this many samples per trajectory, so that fits of
      different subsets of one set (cross-validation folds) share one compilation.
    - `progress`: a callable taking a line of text (or True: print) for progress.

    **Returns:** a `FitResult`. The work runs in float64.
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    if progress is True:
        progress = lambda line: print(line, flush=True)  # noqa: E731
    say = progress or (lambda line: None)
    with jax.enable_x64(True):
        return _fit(
            _as_trajectories(data),
            init=init,
            free=None if free is None else parse_free(free),  # the default depends on init's rebound model
            loss=loss,
            steps=int(steps),
            lr=float(lr),
            polish=int(polish),
            profile=int(profile),
            robust=robust,
            delta=float(delta),
            meas_std=float(meas_std),
            spin_mode=spin_mode,
            spin_std=float(spin_std),
            spin_source=spin_source,
            config=config,
            holdout=float(holdout),
            seed=int(seed),
            plane=plane,
            trim=float(trim),
            rel_tol=float(rel_tol),
            max_interval=float(max_interval),
            eval_config=eval_config,
            eval_spin=eval_spin,
            prior_weight=prior_weight,
            filter_config=filter_config,
            noise=noise,
            min_width=int(min_width),
            say=say,
            progress=progress,
        )


def _fit(
    traj,
    *,
    init,
    free,
    loss,
    steps,
    lr,
    polish,
    profile,
    robust,
    delta,
    meas_std,
    spin_mode,
    spin_std,
    spin_source,
    config,
    holdout,
    seed,
    plane,
    trim,
    rel_tol,
    max_interval,
    eval_config,
    eval_spin,
    prior_weight,
    filter_config,
    noise,
    min_width,
    say,
    progress,
):
    t_start = time.perf_counter()
    if isinstance(init, (str, os.PathLike)):
        if filter_config is None:
            filter_config = ppjax.load_config(init)
        init = ppjax.load_params(init)
    filter_config = (ppjax.FilterConfig() if filter_config is None else filter_config).astype(jnp.float64)
    noise = parse_noise(noise)
    params0 = (ppjax.BallParams() if init is None else init).astype(jnp.float64)
    free = parse_free(free, params0.rebound)
    check_rebound_names(free, params0.rebound)
    if loss == "fit" and any(n in NOISE_BOUNDS for n in free):
        raise ValueError(
            f"the noise levels {[n for n in free if n in NOISE_BOUNDS]} can only be fitted with "
            "loss='nll' (the trajectory fit has no filter)"
        )
    if robust not in ("huber", "cauchy", "l2"):
        raise ValueError(f"robust must be 'huber', 'cauchy' or 'l2', got {robust!r}")
    train, held = split(len(traj), holdout, seed)
    fit_set = traj.select(train)
    fd = prepare(
        fit_set, spin_source, max_interval=max_interval if loss == "fit" else math.inf, min_width=min_width
    )
    any_known = bool(fd.spin_known.any())
    if spin_mode is None:
        spin_mode = "prior" if any_known else "free"
    if spin_mode not in ("prior", "fixed", "free"):
        raise ValueError(f"spin_mode must be 'prior', 'fixed' or 'free', got {spin_mode!r}")

    base_config = (
        config
        if config is not None
        else ppjax.FilterConfig(gate=math.inf, spin_mode="fixed" if any_known else "rls")
    )
    base_config = base_config.astype(jnp.float64)
    start_values = {n: float(getattr(base_config if n in NOISE_BOUNDS else params0, n)) for n in free}
    coefs = make_coefficients(free, start_values)
    u0 = jnp.asarray(u_from_values(coefs, start_values))
    specs = tuple(c.spec for c in coefs)
    scales = jnp.asarray([c.scale for c in coefs], jnp.float64)
    if not (prior_weight == "auto" or (isinstance(prior_weight, (int, float)) and prior_weight >= 0)):
        raise ValueError(f"prior_weight must be 'auto' or a number >= 0, got {prior_weight!r}")
    prior_mean, prior_std = (jnp.asarray(x, jnp.float64) for x in prior_arrays(free))
    weight0 = 1.0 if prior_weight == "auto" else float(prior_weight)
    prior = dict(prior_mean=prior_mean, prior_scale=math.sqrt(weight0) / prior_std)
    history = []
    notes = []
    say(
        f"fitting {len(fd)} trajectories ({fd.n_obs // 3} captures), free: {', '.join(free)}; loss {loss}, "
        f"spin {spin_source if fd.spin_source == 'none' else fd.spin_source} ({spin_mode})"
    )

    if loss == "fit":
        prob = TrajectoryFit(
            base=params0,
            scales=scales,
            specs=specs,
            robust=robust,
            delta=delta,
            meas_std=meas_std,
            spin_mode=spin_mode,
            spin_std=spin_std,
            **prior,
        )
        s0 = np.zeros((len(fd), 9))
        s0[:, :6] = initial_states(fd)
        s0[:, 6:] = fd.spin
        weight = np.ones(len(fd))
        arrays = lambda w: tuple(
            jnp.asarray(x) for x in (s0, fd.t, fd.pos, fd.mask, fd.spin, fd.spin_known, w)
        )
        batch = arrays(weight)
        n_obs = fd.n_obs
        nu = jnp.zeros((len(fd), prob.n_nuisance))
        if profile > 0:  # the flight before the bounce first (see `_data.before_first_low`)
            early = batch[:3] + (jnp.asarray(before_first_low(fd)),) + batch[4:]
            nu, _ = _solve.profile_nuisance(
                prob,
                u0,
                nu,
                early,
                profile,
                progress=progress,
                n_obs=n_obs,
                label="nuisance (before the bounce)",
            )
        nu, loss0 = _solve.profile_nuisance(prob, u0, nu, batch, profile, progress=progress, n_obs=n_obs)
        history.append(("profile", profile, loss0 / n_obs, time.perf_counter() - t_start))
        if prior_weight == "auto":
            # The data term as the likelihood at the noise the residuals show (their variance factor).
            weight0 = max(1.0, 2.0 * loss0 / n_obs)
            prob = eqx.tree_at(lambda p: p.prior_scale, prob, math.sqrt(weight0) / prior_std)
        per_b = np.asarray(_solve._per_traj_loss(prob, u0, nu, batch))
        u = u0
        if steps > 0:
            vg = lambda x: _solve._fit_value_and_grad(prob, x[0], x[1], batch)  # noqa: E731
            (u, nu), hist = _solve.adam(
                vg, (u, nu), steps, lr, progress=progress, n_obs=n_obs, factors=(1.0, NUISANCE_LR)
            )
            history += [("adam",) + h for h in hist]
        if polish > 0:  # a first pass, to tell the trajectories the model cannot follow from the others
            u, nu, _, hist = _solve.levenberg_marquardt(
                prob, u, nu, batch, polish, progress=progress, n_obs=n_obs, tol=1e-4 if trim > 0 else 1e-10
            )
            history += [("polish",) + h for h in hist]
        if trim > 0:
            # Each trajectory's nuisances once more on their own (own damping), at the fitted coefficients: one
            # stuck while the others pulled the shared step is not mistaken for one the model cannot follow.
            nu, _ = _solve.profile_nuisance(prob, u, nu, batch, profile)
            per = np.asarray(_solve._per_traj_loss(prob, u, nu, batch)) / (3 * fd.mask.sum(axis=1))
            weight = (per <= trim * np.median(per)).astype(np.float64)
            if weight.sum() < len(weight):
                say(
                    f"left out {int(len(weight) - weight.sum())} trajectories the model cannot follow "
                    f"(loss per residual > {trim:g} x median {np.median(per):.3g})"
                )
                batch = arrays(weight)
                n_out = int(len(weight) - weight.sum())
                history.append(("trim", n_out, float("nan"), time.perf_counter() - t_start))
        reweighted = False
        if prior_weight == "auto" and polish > 0 and len(free):
            weight0 = _effective_prior_weight(prob, u, nu, batch, int(3 * fd.mask[weight > 0].sum()))
            prob = eqx.tree_at(lambda p: p.prior_scale, prob, math.sqrt(weight0) / prior_std)
            reweighted = True
            say(f"prior weight {weight0:.3g} (residual variance x correlation inflation)")
        if polish > 0 and (trim > 0 or reweighted):
            n_used = int(3 * fd.mask[weight > 0].sum())
            u, nu, _, hist = _solve.levenberg_marquardt(
                prob, u, nu, batch, polish, progress=progress, n_obs=n_used
            )
            history += [("polish",) + h for h in hist]
        used = weight > 0
        n_obs_used = int(3 * fd.mask[used].sum())
        info, scores, scale, bounced = _solve.fit_curvature(prob, u, nu, batch, n_obs_used)
        per = np.asarray(_solve._per_traj_loss(prob, u, nu, batch))
        loss_after = float(per[used].sum()) / n_obs_used
        # Loss before on the same trajectories as after (nuisances profiled at the initial coefficients).
        loss_before = float(per_b[used].sum()) / n_obs_used
        n_bounced = int(np.asarray(bounced)[used].sum())
        states0, spins0 = jax.vmap(prob.nuisance)(nu, batch[0])
        states0, spins0 = np.asarray(states0), np.asarray(spins0)
        excluded = fd.names[~used]
        params, fitted_config = prob.params(u), None
        if scale > 4:
            notes.append(
                f"residuals are {math.sqrt(scale):.1f}x the assumed noise ({1e3 * meas_std:g} mm): the "
                "model does not follow the data to the noise (sigma_laplace scaled by it)"
            )
    else:
        prob = EKFLikelihood(base=params0, config=base_config, scales=scales, specs=specs, **prior)
        spin = np.where(fd.spin_known[:, None], fd.spin, 0.0)
        batch = tuple(jnp.asarray(x) for x in (fd.t, fd.pos, fd.mask, spin))
        n_obs = fd.n_obs
        loss_before = float(_solve._nll_loss(prob, u0, batch)) / n_obs
        u = u0
        if steps > 0:
            vg = lambda x: _solve._nll_value_and_grad(prob, x, batch)  # noqa: E731
            u, hist = _solve.adam(vg, u, steps, lr, progress=progress, n_obs=n_obs)
            history += [("adam",) + h for h in hist]
        if polish > 0:
            u, _, hist = _solve.newton(prob, u, batch, polish, progress=progress, n_obs=n_obs)
            history += [("polish",) + h for h in hist]
        info, scores = _solve.nll_curvature(prob, u, batch)
        scale = 1.0
        loss_after = float(_solve._nll_loss(prob, u, batch)) / n_obs
        params, fitted_config = prob.apply(u)
        n_bounced = -1
        excluded = np.array([], dtype=str)
        states0 = spins0 = None
        used = np.ones(len(fd), bool)

    values = {k: float(v) for k, v in values_from_u(specs, scales, u).items()}
    dvdu = jacobian_diag(coefs, np.asarray(u))
    sig_l, sig_r, corr, loading = _uncertainty(np.asarray(info), np.asarray(scores)[used], scale, dvdu)
    sigma = np.maximum(sig_l, sig_r)
    names = [c.name for c in coefs]
    n_b = n_bounced if n_bounced >= 0 else 1
    flags = _flags(
        names,
        [values[n] for n in names],
        sigma,
        loading,
        corr,
        coefs,
        n_bounced=n_b,
        spin_known_any=any_known,
        spin_mode=spin_mode,
        rel_tol=rel_tol,
    )
    # A coefficient the data does not determine at all is held at its prior mean (the MAP value of a flat
    # likelihood; without a prior, its starting value): wherever the optimiser left it (a stray gradient, the
    # edge of its range), that value is not a measurement.
    undetermined = [i for i, n in enumerate(names) if flags[n].startswith("not determined")]
    if undetermined:
        held_at = {
            names[i]: PRIORS[names[i]].mean if weight0 > 0 else start_values[names[i]] for i in undetermined
        }
        u_held = u_from_values([coefs[i] for i in undetermined], held_at)
        u = jnp.asarray(u).at[jnp.asarray(undetermined)].set(jnp.asarray(u_held))
        for i in undetermined:
            values[names[i]] = held_at[names[i]]
            flags[names[i]] += "; held at its prior" if weight0 > 0 else "; kept at its starting value"
        if loss == "fit":
            params = prob.params(u)
            per = np.asarray(_solve._per_traj_loss(prob, u, nu, batch))
            loss_after = float(per[used].sum()) / n_obs_used
        else:
            params, fitted_config = prob.apply(u)
            loss_after = float(_solve._nll_loss(prob, u, batch)) / n_obs
    coefficients = {
        n: CoefficientFit(
            n,
            start_values[n],
            values[n],
            float(sigma[i]),
            float(sig_l[i]),
            float(sig_r[i]),
            flags[n],
            PRIORS[n].mean if weight0 > 0 else math.nan,
            PRIORS[n].std if weight0 > 0 else math.nan,
        )
        for i, n in enumerate(names)
    }
    params = params.astype(jnp.float64)
    result = FitResult(
        params=params,
        init_params=params0,
        config=fitted_config,
        loss=loss,
        coefficients=coefficients,
        loss_before=loss_before,
        loss_after=loss_after,
        correlation=corr,
        history=history,
        train=train,
        holdout=held,
        names=fd.names,
        excluded=np.asarray(excluded),
        n_bounced=n_bounced,
        spin_source=fd.spin_source,
        elapsed_s=0.0,
        states0=states0,
        spins0=spins0,
        notes=notes,
        settings=dict(
            free=free,
            loss=loss,
            steps=steps,
            lr=lr,
            polish=polish,
            robust=robust,
            delta=delta,
            meas_std=meas_std,
            spin_mode=spin_mode,
            spin_std=spin_std,
            holdout=holdout,
            seed=seed,
            trim=trim,
            prior_weight=weight0,
            n_fit=len(fd),
            n_used=int(used.sum()),
        ),
    )
    # The tracker's settings written with the fit: levels the EKF-likelihood loss fitted, then the others.
    fitted_filter = filter_config
    if fitted_config is not None:
        fitted_filter = dataclasses.replace(
            fitted_filter, **{n: getattr(fitted_config, n) for n in free if n in NOISE_BOUNDS}
        )
    search = tuple(n for n in noise if not (loss == "nll" and n in free))
    if search:
        # The trajectories left out by `trim` are masked rather than dropped: one shape, one compile.
        fit_set_used = dataclasses.replace(fit_set, mask=fit_set.mask & used[:, None])
        fitted_filter, result.noise = fit_noise(params, fitted_filter, fit_set_used, search, say=say)
    result.filter_config0, result.filter_config = filter_config, fitted_filter
    result.elapsed_s = time.perf_counter() - t_start
    say(f"fit done in {result.elapsed_s:.1f} s")

    if held.size:
        held_set = traj.select(held)
        plane_held = None
        if plane is not None:
            plane_arr = np.asarray(plane, np.float64)
            plane_held = plane_arr[held] if plane_arr.ndim == 2 else plane_arr
        spin_held, _ = known_spin(held_set, spin_source)
        for label, ec, spin_ec in _eval_configs(eval_spin, eval_config, spin_held, held_set.spin):
            changed = set(result.noise) - {"nll_before", "nll_after"}
            changed |= {n for n in free if n in NOISE_BOUNDS}
            ec_fit = dataclasses.replace(ec, **{n: getattr(fitted_filter, n) for n in changed})
            say(f"scoring the hitting point on {held.size} held-out trajectories ({label})")
            before = hit_errors(params0, held_set, plane_held, config=ec, spin=spin_ec)
            after = hit_errors(params, held_set, plane_held, config=ec_fit, spin=spin_ec)
            result.evaluations[label] = (before, after)
        result.hit_before, result.hit_after = next(iter(result.evaluations.values()))
    return result
