"""`fit`: calibrate the ball model's coefficients on recorded (or synthetic) trajectories (the stages:
docs/calibration.md, *How the fit works*).

The trajectory fit (`loss="fit"`): the data prepared (`_data.prepare`: valid samples first, each trajectory on
its own clock, gaps refined); the nuisances (initial states and spins) profiled at the initial coefficients,
first on the flight before the bounce, so that "loss before" compares coefficients, not initial-state guesses;
Adam (optax) on everything, with a warmup and a cosine decay (its per-coordinate normalisation moves unknowns
of very different sizes at one learning rate, and it tolerates the kinks of the robust loss and of bounces at
the table edge); the trajectories the model cannot follow (loss per residual over `trim` times the median)
left out; a Levenberg-Marquardt polish, the nuisances eliminated by the Schur complement (near the optimum a
smooth least squares, where Gauss-Newton converges in a few steps); the uncertainty from the curvature there:
the Laplace `sigma_laplace` and the per-trajectory sandwich `sigma_robust` (which holds where residuals within
a trajectory are correlated, as on real data), the larger one reported.

`loss="hit"`: the tracker's fused hitting point at chosen leads before each reference crossing
(`_losses.HitLoss`), Levenberg-Marquardt with a forward-mode Jacobian (reverse mode through the tracker is far
slower to compile: benchmarks/results/hit_loss.md). `loss="nll"`: the EKF's innovation likelihood, Adam then
damped Newton. All are MAP fits under the sourced priors (`_priors.PRIORS`).

With `bounces="auto"` the contact height is measured first and, after the trajectory fit, the rebound's model
error and the coefficients the fit left alone on the bounces (`_bounces`); then the learned rebound (`_learned`),
kept where it predicts the bounces better held out and the hitting point better on the fitting trajectories,
with the filter's rebound noise from the kept rebound's held-out residual; the filter's other noise levels are
then fitted (`_noise`). Where the default free set leaves the spin couplings `a3, a4` to the bounces,
`couplings="auto"` also makes the file with them fitted with the flight and keeps the one that predicts the
fitting trajectories' hitting point better (`_choose_couplings`). `_validate.calibrate` wraps
`fit` with the held-out check and the settings chosen on the fitting trajectories.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import ppjax
from ppjax._compat import enable_x64

from . import _solve
from ._bounces import (
    MIN_BOUNCES,
    VELOCITY_NAMES,
    ContactFit,
    ReboundFit,
    bounce_windows,
    collect_bounces,
    fit_rebound,
    measure_contact,
)
from ._coeffs import (
    NOISE_BOUNDS,
    REBOUND_NAMES,
    REBOUND_USES,
    SPIN_NAMES,
    check_rebound_names,
    jacobian_diag,
    make_coefficients,
    parse_free,
    u_from_values,
    values_from_u,
)
from ._data import before_first_low, initial_states, prepare, split
from ._evaluate import planes_for, reference_crossings
from ._learned import ResidualFit, fit_learned
from ._losses import ROBUST, EKFLikelihood, HitLoss, TrajectoryFit
from ._noise import NOISE_FITTED, fit_noise
from ._priors import PRIORS, prior_arrays
from ._spin_prior import SpinPrior, measure_spin_prior, spin_prior_note
from ._tuner import Tuner

if TYPE_CHECKING:
    from ._tuner import Choice

LOSSES = ("fit", "nll", "hit")
BOUNCES = ("auto", "refit", "off")
LEARNED = ("auto", "off")
COUPLINGS = ("auto", "bounces", "flight")
SPIN_COUPLINGS = ("a3", "a4")  # the rebound's coupling of the outgoing velocity to the incoming spin
# The learned rebound's check on the hitting error: its gain was shown on the held-out bounces, so here it needs
# only to score below the physical rebound in most bootstrap draws (`_tuner.Tuner.confidence`).
LEARNED_CONFIDENCE = 0.5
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
    notes: list = dataclasses.field(default_factory=list)
    # The tracker's settings: the starting ones and those written with the fit.
    filter_config0: ppjax.FilterConfig | None = None
    filter_config: ppjax.FilterConfig | None = None
    validation: Choice | None = None  # the held-out check's choice of the file, where the fit was checked
    rebound_fit: ReboundFit | None = None  # where the rebound was fitted to the set's bounces
    residual_fit: ResidualFit | None = None  # where the learned rebound was tried on them
    contact_fit: ContactFit | None = None  # where the contact height was measured on them
    spin_prior: SpinPrior | None = None  # where the set's typical spin was measured
    # The settings chosen on the fitting data (`_tuner.Choice`, by name) for the fitted file, and those chosen
    # for the fitted coefficients with the starting filter settings (see `coefficients_config`).
    choices: dict = dataclasses.field(default_factory=dict)
    coefficients_choices: dict = dataclasses.field(default_factory=dict)

    @property
    def free(self) -> tuple[str, ...]:
        return tuple(self.coefficients)

    def measured_filter(self) -> dict:
        """The filter settings the coefficients' fit itself measured (`FilterConfig` field -> value): the
        spin prior mean from the fitted spins (`spin_prior`), the rebound's model error where the rebound was
        fitted to the bounces (`rebound_fit`)."""
        out = {}
        if self.spin_prior is not None:
            out["spin_prior_mean"] = jnp.asarray(self.spin_prior.mean, jnp.float64)
        if self.rebound_fit is not None:
            out.update(self.rebound_fit.filter_levels())
        if self.residual_fit is not None:  # from the held-out residual of the rebound kept
            out.update(self.residual_fit.levels)
        return out

    @property
    def coefficients_config(self) -> ppjax.FilterConfig | None:
        """The starting filter settings with what the coefficients' fit itself measured (`measured_filter`)
        and the settings chosen for them (`coefficients_choices`). The file the held-out check calls "the
        fitted coefficients with the starting filter settings" holds these."""
        if self.filter_config0 is None:
            return None
        chosen = {k: v for c in self.coefficients_choices.values() for k, v in c.fields.items()}
        return dataclasses.replace(self.filter_config0, **{**self.measured_filter(), **chosen})

    def save(self, path: str | os.PathLike, *, force: bool = False) -> str:
        """Write the model file: `BallParams` and the filter settings (`ppjax.load_params`, `ppjax.load_config`).

        Where the fit was checked on held-out trajectories (`validation`), the file that predicted best there
        (`_validate.summarise`): the fitted one, the fitted coefficients with the starting filter settings, or
        the starting one (`coefficients_config`: with the rebound error measured on the bounces); with
        `force` (or unchecked) the fitted one. **Returns:** which was written,
        `"fitted"`, `"coefficients"` or `"initial"`.
        """
        choice = "fitted" if self.validation is None or force else self.validation.fields["file"]
        params = self.init_params if choice == "initial" else self.params
        config = {"fitted": self.filter_config, "coefficients": self.coefficients_config}.get(
            choice, self.filter_config0
        )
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


def parse_leads(leads) -> tuple[float, ...]:
    """The leads of the hit loss [s] (a sequence or a comma-separated string), each > 0."""
    if isinstance(leads, str):
        try:
            leads = [float(x) for x in leads.split(",") if x.strip()]
        except ValueError:
            raise ValueError(f"leads must be comma-separated numbers [s], got {leads!r}") from None
    leads = tuple(float(x) for x in leads)
    if not leads or not all(math.isfinite(x) and x > 0 for x in leads):
        raise ValueError(f"leads must be positive numbers [s], got {leads}")
    return leads


def _effective_prior_weight(prob, u, nu, batch, n_obs: int) -> float:
    """The weight of the prior against the trajectory fit's data term, from the data at `(u, nu)`
    (`_prior_weight_of` of its curvature)."""
    info, scores, scale, _ = _solve.fit_curvature(prob, u, nu, batch, n_obs)
    used = np.asarray(batch[6]) > 0
    return _prior_weight_of(np.asarray(info), np.asarray(scores)[used], scale)


def _prior_weight_of(info: np.ndarray, scores: np.ndarray, scale: float) -> float:
    """The weight of the prior against a data term of curvature `info`, per-trajectory scores `scores` and
    residual variance factor `scale`.

    The data term counts every residual as independent at the assumed noise. On real data the residuals are
    larger (the variance factor `scale`) and correlated within a trajectory (the model is imperfect), so the
    data know less than the term's curvature says: the per-trajectory sandwich variance over the Laplace one
    measures by how much. The weight is `scale` times the median of that ratio over the coefficients (at
    least 1): the prior then weighs against the information the data actually carry.
    """
    k = info.shape[0]
    sig_l, sig_r, _, _ = _uncertainty(info, scores, scale, np.ones(k))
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
    if k == 0:  # nothing free: the coefficients are given, only the tracker's settings are fitted
        return np.zeros(0), np.zeros(0), np.zeros((0, 0)), np.zeros(0)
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
        edge = _edge_note(coefs[i], values[i])
        if edge:
            notes.append(edge)
        if name in SPIN_NAMES and not spin_known_any and spin_mode != "fixed":
            scaled = name in ("a3", "a4") and "k_m" not in names
            notes.append(
                "spin unknown: a coupling to the fitted spins (their scale set by k_m)"
                if scaled
                else "spin unknown: confounded with the fitted spins"
            )
        strong = [names[j] for j in range(len(names)) if j != i and abs(corr[i, j]) > 0.95]
        if strong:
            notes.append("correlated (|r| > 0.95) with " + ", ".join(strong))
        flags[name] = "; ".join(notes)
    return flags


def _edge_note(c, value: float) -> str:
    """Where a fitted value sits at the edge of its coefficient's range, a note saying so; else ""."""
    if c.kind == "interval":
        frac = (value - c.lo) / (c.hi - c.lo)
        return f"at the edge of its range ({c.lo:g}, {c.hi:g})" if frac < 1e-3 or frac > 1 - 1e-3 else ""
    return f"at the edge of its range (driven to 0 from {c.scale:g})" if abs(value) < 1e-3 * c.scale else ""


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """The settings of a fit: `fit`'s keyword arguments, in one immutable object (the command line's options:
    docs/calibration.md).

    - `init`: the starting `BallParams` (or a model file's path); it also carries the frame (the table).
    - `free`: names to fit (tuple or "k_d,k_m,..."); default `_coeffs.DEFAULT_FREE_BY_REBOUND` for `init`'s
      rebound model, without the spin-only coefficients (`k_m, b1, b2`) where no spin is known and the spins
      are fitted freely; `""`: none (the coefficients given, the tracker's settings fitted). The noise levels
      may be free with `loss="nll"` or `"hit"`.
    - `loss`: `"fit"` (trajectory fit, robust), `"nll"` (EKF innovation likelihood) or `"hit"` (the fused
      hitting point's error at `leads` [s] before each reference crossing, through the tracker with the model
      file's filter settings; Gauss-Newton only, `robust`/`delta` in units of 1 cm).
    - `steps`, `lr`: Adam steps and peak learning rate (unconstrained units; 0.02 = about 2% per step);
      `polish`: Levenberg-Marquardt (fit, hit) or Newton (nll) iterations after it; `profile`: nuisance-only
      iterations before it (fit).
    - `robust`, `delta`: `"huber"`, `"cauchy"` or `"l2"`, and its threshold in units of `meas_std` [m].
    - `spin_mode`: `"prior"` (each spin fitted under a Gaussian prior of std `spin_std` [rad/s] at the known
      spin), `"fixed"` (held at it) or `"free"`; default `"prior"` where a spin is known, else `"free"`.
      `spin_source`: `"auto"` (measured, else a synthetic set's truth), `"measured"`, `"truth"`, `"none"`.
    - `config`: the EKF likelihood's filter settings (default `FilterConfig(gate=inf)`: gated captures make the
      likelihood piecewise; spin `"fixed"` at the known spin, else `"rls"`).
    - `holdout`, `seed`: the fraction of trajectories held out of the fit and the split's seed (the held-out
      check, `_validate.calibrate`, scores them); `plane`: the hitting plane of the stages scored by the
      hitting error (default the set's own, else the plane rule).
    - `trim`: leave out trajectories with a loss per residual over `trim` times the median (0: keep all);
      `rel_tol`: sigma / |value| above it flags a coefficient as poorly determined; `max_interval`: the
      trajectory fit's longest integration step [s]; `min_width`: pad the arrays to at least this many
      samples (folds of one set share one compilation).
    - `prior_weight`: the weight of the priors (0: maximum likelihood), or `"auto"` (the residual variance
      factor, times the per-trajectory sandwich's inflation at the polish: `_prior_weight_of`).
    - `filter_config`: the tracker's starting settings (default the `"filter"` section of `init`'s file);
      `noise`: its levels fitted after the coefficients (`_noise`; `None` or `()`: none).
    - `bounces`: `"auto"`: with the trajectory fit, the contact height measured on the bounces and the rebound's
      velocity coefficients the loss fitted kept (the physical values: it sees each bounce with the flight's
      spin), the rest and the model error measured on them (`_bounces`), what the bounces say of every
      coefficient passed to the learned rebound as its start; `"refit"`: every velocity coefficient refitted
      to the bounces one by one (what follows from the filter's state before each, so `a3`, `a4` near 0);
      `"off"`: none.
    - `couplings`: where the default free set leaves out the spin couplings `a3, a4` (the speed model's), who
      fits them: `"bounces"`: the bounce stage, from the filter's spin before each bounce (what the tracker's
      own spin estimate answers); `"flight"`: the trajectory fit, with the flight's spin (the physical
      couplings); `"auto"`: both files are made, and the one that predicts the hitting point of the fitting
      trajectories better is kept (a guarded `_tuner.Tuner`, the bounces' file the start). An explicit `free`
      decides alone.
    - `learned`: `"auto"`: after the bounce stages, the learned rebound (`rebound="learned"`) fitted to the
      bounces and kept where it predicts them better held out, and the filter's rebound noise from the kept
      rebound's held-out residual (`_learned`); `"off"`: the physical rebound, its noise from the bounce fit.
    """

    init: ppjax.BallParams | str | os.PathLike | None = None
    free: Sequence[str] | str | None = None
    loss: str = "fit"
    steps: int = 300
    lr: float = 0.02
    polish: int = 20
    profile: int = 6
    robust: str = "huber"
    delta: float = 3.0
    meas_std: float = 0.002
    spin_mode: str | None = None
    spin_std: float = 30.0
    spin_source: str = "auto"
    config: ppjax.FilterConfig | None = None
    holdout: float = 0.0
    seed: int = 0
    plane: object = None
    trim: float = 10.0
    rel_tol: float = 0.1
    max_interval: float = 0.01
    prior_weight: float | str = "auto"
    filter_config: ppjax.FilterConfig | None = None
    noise: Sequence[str] | str | None = NOISE_FITTED
    min_width: int = 0
    leads: Sequence[float] | str = (0.1, 0.2, 0.3)
    bounces: str = "auto"
    learned: str = "auto"
    couplings: str = "auto"

    def checked(self) -> FitOptions:
        """The options with numbers as numbers and names parsed; a `ValueError` for a bad choice."""
        for name, allowed in (
            ("loss", LOSSES),
            ("bounces", BOUNCES),
            ("learned", LEARNED),
            ("couplings", COUPLINGS),
            ("robust", ROBUST),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        w = self.prior_weight
        if not (w == "auto" or (isinstance(w, (int, float)) and w >= 0)):
            raise ValueError(f"prior_weight must be 'auto' or a number >= 0, got {w!r}")
        ints = ("steps", "polish", "profile", "seed", "min_width")
        floats = ("lr", "delta", "meas_std", "spin_std", "holdout", "trim", "rel_tol", "max_interval")
        return dataclasses.replace(
            self,
            # the default `free` depends on init's rebound model: parsed (names checked) here, defaulted later
            free=None if self.free is None else parse_free(self.free),
            noise=parse_noise(self.noise),
            leads=parse_leads(self.leads),
            **{k: int(getattr(self, k)) for k in ints},
            **{k: float(getattr(self, k)) for k in floats},
        )


def fit(
    data, options: FitOptions | None = None, *, progress: Callable[[str], None] | bool | None = None, **kwargs
) -> FitResult:
    """Fit the free coefficients of `init` to trajectories; every other coefficient (and the table) stays
    frozen.

    **Arguments:**

    - `data`: a `ppjax.Trajectories`, a path `ppjax.load_trajectories` reads, or a list of them
      (concatenated).
    - `options`: a `FitOptions` (default: its defaults); `kwargs`: any of its fields, which override it.
    - `progress`: a callable taking a line of text (or True: print) for progress.

    **Returns:** a `FitResult`. The work runs in float64.
    """
    opts = dataclasses.replace(options or FitOptions(), **kwargs).checked()
    if progress is True:
        progress = lambda line: print(line, flush=True)  # noqa: E731
    say = progress or (lambda line: None)
    with enable_x64(True):
        traj = _as_trajectories(data)
        if opts.couplings != "auto" or opts.bounces != "auto" or opts.free is not None:
            return _fit(traj, opts, say, progress)
        bounces = _fit(traj, dataclasses.replace(opts, couplings="bounces"), say, progress)
        measured = () if bounces.rebound_fit is None else bounces.rebound_fit.values
        if not set(SPIN_COUPLINGS) <= set(measured):  # the bounces did not measure them: nothing to choose
            return bounces
        return _choose_couplings(traj, opts, bounces, say, progress)


@dataclasses.dataclass(eq=False)
class _Problem:
    """What every stage of a fit shares: the data, the starting model, the free coefficients and their
    priors, and the history and notes the stages add to."""

    fit_set: ppjax.Trajectories  # the train trajectories
    fd: object  # `_data.FitData` of `fit_set`
    train: np.ndarray
    held: np.ndarray
    params0: ppjax.BallParams  # the starting file's
    # What the losses start from: `params0`, with the contact height measured (`_measure_contact`).
    base: ppjax.BallParams
    filter_config: ppjax.FilterConfig  # the tracker's starting settings (the model file's)
    base_config: ppjax.FilterConfig  # the EKF likelihood's
    free: tuple[str, ...]
    coefs: tuple
    start_values: dict
    u0: jax.Array
    spin_mode: str
    prior_std: jax.Array
    prior: dict  # prior_mean, prior_scale of the losses
    weight0: float  # the prior's weight (updated by the trajectory fit's "auto")
    t_start: float
    history: list = dataclasses.field(default_factory=list)
    notes: list = dataclasses.field(default_factory=list)

    @property
    def specs(self) -> tuple:
        return tuple(c.spec for c in self.coefs)

    @property
    def scales(self) -> jax.Array:
        return jnp.asarray([c.scale for c in self.coefs], jnp.float64)

    def loss_args(self) -> dict:
        """What every loss takes: the starting model, the free coefficients' transforms and their priors."""
        return dict(base=self.base, scales=self.scales, specs=self.specs, **self.prior)

    def elapsed(self) -> float:
        return time.perf_counter() - self.t_start


@dataclasses.dataclass(eq=False)
class _Optimum:
    """A loss's optimum: the unconstrained coefficients `u`, the curvature there and what the result
    reports. `evaluate(u) -> (params, config, loss_after)` re-scores another `u` (a coefficient held at its
    prior)."""

    u: jax.Array
    info: np.ndarray
    scores: np.ndarray  # (N, k) per trajectory
    scale: float
    used: np.ndarray  # (N,) trajectories in the final fit
    loss_before: float
    loss_after: float
    n_bounced: int
    params: ppjax.BallParams
    config: ppjax.FilterConfig | None
    evaluate: Callable
    states0: np.ndarray | None = None
    spins0: np.ndarray | None = None


def _fit(traj, o: FitOptions, say, progress) -> FitResult:
    p = _prepare_problem(traj, o)
    say(
        f"fitting {len(p.fd)} trajectories ({p.fd.n_obs // 3} captures), free: {', '.join(p.free)}; loss "
        f"{o.loss}, spin {o.spin_source if p.fd.spin_source == 'none' else p.fd.spin_source} ({p.spin_mode})"
    )
    bounce_stages = o.bounces != "off" and o.loss == "fit"
    contact = _measure_contact(p, say) if bounce_stages and "contact_offset" not in p.free else None
    optimise = {"fit": _fit_trajectories, "nll": _fit_likelihood, "hit": _fit_hits}[o.loss]
    opt = optimise(p, o, say, progress)
    coefficients, corr = _coefficient_results(p, o, opt)
    result = _assemble(p, o, opt, coefficients, corr)
    if contact is not None:
        result.contact_fit = contact
        result.coefficients["contact_offset"] = _contact_coefficient(p, contact)
    if o.loss == "fit" and p.spin_mode != "fixed":  # each trajectory's spin was fitted
        _measure_spin_prior(result, p, opt.used, say)
    if bounce_stages:
        _fit_rebound_to_bounces(result, p, o, opt, say)
    _fit_filter_noise(result, p, o, opt.used, say)
    if result.residual_fit is not None and result.residual_fit.kept:
        _choose_learned(result, p, o, opt.used, say)
    result.elapsed_s = p.elapsed()
    say(f"fit done in {result.elapsed_s:.1f} s")
    return result


def _prepare_problem(traj, o: FitOptions) -> _Problem:
    """The starting model, the train/held-out split, the data for the losses and the free coefficients."""
    t_start = time.perf_counter()
    init, filter_config = o.init, o.filter_config
    if isinstance(init, (str, os.PathLike)):
        if filter_config is None:
            filter_config = ppjax.load_config(init)
        init = ppjax.load_params(init)
    filter_config = (ppjax.FilterConfig() if filter_config is None else filter_config).astype(jnp.float64)
    params0 = (ppjax.BallParams() if init is None else init).astype(jnp.float64)
    if params0.rebound == "learned":  # its network is refitted after the physics, from the physics
        params0 = dataclasses.replace(params0, rebound="speed", residual=None)
    free = parse_free(o.free, params0.rebound)
    check_rebound_names(free, params0.rebound)
    if o.loss == "fit" and any(n in NOISE_BOUNDS for n in free):
        raise ValueError(
            f"the noise levels {[n for n in free if n in NOISE_BOUNDS]} can only be fitted with "
            "loss='nll' or 'hit' (the trajectory fit has no filter)"
        )
    train, held = split(len(traj), o.holdout, o.seed)
    fit_set = traj.select(train)
    interval = o.max_interval if o.loss == "fit" else math.inf
    fd = prepare(fit_set, o.spin_source, max_interval=interval, min_width=o.min_width)
    any_known = bool(fd.spin_known.any())
    spin_mode = o.spin_mode if o.spin_mode is not None else ("prior" if any_known else "free")
    if spin_mode not in ("prior", "fixed", "free"):
        raise ValueError(f"spin_mode must be 'prior', 'fixed' or 'free', got {spin_mode!r}")
    notes = []
    flight = SPIN_COUPLINGS if o.free is None and o.couplings == "flight" else ()
    flight = tuple(n for n in flight if n in REBOUND_USES[params0.rebound])  # the spin couplings fitted here
    if o.free is None and spin_mode == "free":
        # With no spin known, each trajectory's fitted spin scales with 1 / k_m: only the bounce's spin terms,
        # themselves free, separate them, and a misfit there runs k_m off (on small launcher sets:
        # benchmarks/results/small_sets.md). The default leaves the spin-only coefficients alone.
        kept = [n for n in free if n in SPIN_NAMES and n not in flight]
        free = tuple(n for n in free if n not in SPIN_NAMES)
        if kept:
            notes.append(
                f"no spin is known: {', '.join(kept)} not fitted, kept as in the starting file (confounded "
                "with the fitted spins; --free fits them anyway)"
            )
    free += tuple(n for n in flight if n not in free)
    base_config = o.config
    if base_config is None:
        base_config = ppjax.FilterConfig(gate=math.inf, spin_mode="fixed" if any_known else "rls")
    base_config = base_config.astype(jnp.float64)
    # Free noise levels start from the likelihood's settings (nll) or the tracker's (hit).
    noise_from = filter_config if o.loss == "hit" else base_config
    start_values = {n: float(getattr(noise_from if n in NOISE_BOUNDS else params0, n)) for n in free}
    coefs = make_coefficients(free, start_values)
    prior_mean, prior_std = (jnp.asarray(x, jnp.float64) for x in prior_arrays(free))
    weight0 = 1.0 if o.prior_weight == "auto" else float(o.prior_weight)
    return _Problem(
        fit_set=fit_set,
        fd=fd,
        train=train,
        held=held,
        params0=params0,
        base=params0,
        filter_config=filter_config,
        base_config=base_config,
        free=free,
        coefs=coefs,
        start_values=start_values,
        u0=jnp.asarray(u_from_values(coefs, start_values)),
        spin_mode=spin_mode,
        prior_std=prior_std,
        prior=dict(prior_mean=prior_mean, prior_scale=math.sqrt(weight0) / prior_std),
        weight0=weight0,
        t_start=t_start,
        notes=notes,
    )


# ---------------------------------------------------------------------------------------------------------------
# The trajectory fit: profile the nuisances, Adam, trim, Levenberg-Marquardt polish, curvature


@dataclasses.dataclass(eq=False)
class _TrajectoryState:
    """The trajectory fit's moving parts: the loss, the iterate `(u, nu)`, the batch and trajectory
    weights."""

    prob: TrajectoryFit
    fd: object
    u: jax.Array
    nu: jax.Array
    s0: np.ndarray
    weight: np.ndarray
    batch: tuple = ()

    def __post_init__(self):
        self.set_weight(self.weight)

    def set_weight(self, weight: np.ndarray) -> None:
        self.weight, self.batch = weight, self.arrays(weight)

    def arrays(self, weight) -> tuple:
        fd = self.fd
        return tuple(jnp.asarray(x) for x in (self.s0, fd.t, fd.pos, fd.mask, fd.spin, fd.spin_known, weight))

    def set_prior_weight(self, p: _Problem, weight0: float) -> None:
        p.weight0 = weight0
        self.prob = eqx.tree_at(lambda q: q.prior_scale, self.prob, math.sqrt(weight0) / p.prior_std)

    def n_used(self) -> int:
        return int(3 * self.fd.mask[self.weight > 0].sum())

    def per_traj_loss(self, u=None) -> np.ndarray:
        return np.asarray(_solve._per_traj_loss(self.prob, self.u if u is None else u, self.nu, self.batch))

    def polish(self, iters: int, progress, n_obs: int, tol: float = 1e-10) -> list:
        self.u, self.nu, _, hist = _solve.levenberg_marquardt(
            self.prob, self.u, self.nu, self.batch, iters, progress=progress, n_obs=n_obs, tol=tol
        )
        return [("polish",) + h for h in hist]


def _fit_trajectories(p: _Problem, o: FitOptions, say, progress) -> _Optimum:
    st, per_before = _trajectory_start(p, o, progress)
    if o.steps > 0:
        (st.u, st.nu), hist = _solve.adam(
            _solve.fit_total,
            (st.prob, st.batch),
            (st.u, st.nu),
            o.steps,
            o.lr,
            progress=progress,
            n_obs=p.fd.n_obs,
            factors=(1.0, NUISANCE_LR),
        )
        p.history += [("adam",) + h for h in hist]
    if o.polish > 0:  # a first pass, to tell the trajectories the model cannot follow from the others
        p.history += st.polish(o.polish, progress, p.fd.n_obs, tol=1e-4 if o.trim > 0 else 1e-10)
    if o.trim > 0:
        _trim(st, p, o, say)
    reweighted = False
    if o.prior_weight == "auto" and o.polish > 0 and len(p.free):
        st.set_prior_weight(p, _effective_prior_weight(st.prob, st.u, st.nu, st.batch, st.n_used()))
        reweighted = True
        say(f"prior weight {p.weight0:.3g} (residual variance x correlation inflation)")
    if o.polish > 0 and (o.trim > 0 or reweighted):
        p.history += st.polish(o.polish, progress, st.n_used())
    return _trajectory_optimum(st, p, o, per_before)


def _trajectory_start(p: _Problem, o: FitOptions, progress) -> tuple[_TrajectoryState, np.ndarray]:
    """The loss, the initial states, and the nuisances profiled at the starting coefficients (first on the
    flight before the bounce, see `_data.before_first_low`); with `prior_weight="auto"` the prior's weight
    from the residuals there. **Returns:** the state and the per-trajectory loss there ("loss before")."""
    fd = p.fd
    robust = {k: getattr(o, k) for k in ("robust", "delta", "meas_std", "spin_std")}
    prob = TrajectoryFit(spin_mode=p.spin_mode, **robust, **p.loss_args())
    s0 = np.zeros((len(fd), 9))
    s0[:, :6] = initial_states(fd)
    s0[:, 6:] = fd.spin
    st = _TrajectoryState(prob, fd, p.u0, jnp.zeros((len(fd), prob.n_nuisance)), s0, np.ones(len(fd)))
    prof = dict(progress=progress, n_obs=fd.n_obs)
    if o.profile > 0:
        early = st.batch[:3] + (jnp.asarray(before_first_low(fd)),) + st.batch[4:]
        st.nu, _ = _solve.profile_nuisance(
            prob, st.u, st.nu, early, o.profile, label="nuisance (before the bounce)", **prof
        )
    st.nu, loss0 = _solve.profile_nuisance(prob, st.u, st.nu, st.batch, o.profile, **prof)
    p.history.append(("profile", o.profile, loss0 / fd.n_obs, p.elapsed()))
    if o.prior_weight == "auto":
        # The data term as the likelihood at the noise the residuals show (their variance factor).
        st.set_prior_weight(p, max(1.0, 2.0 * loss0 / fd.n_obs))
    return st, st.per_traj_loss()


def _trim(st: _TrajectoryState, p: _Problem, o: FitOptions, say) -> None:
    """Leave out the trajectories the model cannot follow (loss per residual over `trim` x the median)."""
    # Each trajectory's nuisances once more on their own (own damping), at the fitted coefficients: one stuck
    # while the others pulled the shared step is not mistaken for one the model cannot follow.
    st.nu, _ = _solve.profile_nuisance(st.prob, st.u, st.nu, st.batch, o.profile)
    per = st.per_traj_loss() / (3 * p.fd.mask.sum(axis=1))
    weight = (per <= o.trim * np.median(per)).astype(np.float64)
    if weight.sum() < len(weight):
        n_out = int(len(weight) - weight.sum())
        say(
            f"left out {n_out} trajectories the model cannot follow "
            f"(loss per residual > {o.trim:g} x median {np.median(per):.3g})"
        )
        st.set_weight(weight)
        p.history.append(("trim", n_out, float("nan"), p.elapsed()))


def _trajectory_optimum(st: _TrajectoryState, p: _Problem, o: FitOptions, per_before) -> _Optimum:
    used = st.weight > 0
    n_obs_used = st.n_used()
    info, scores, scale, bounced = _solve.fit_curvature(st.prob, st.u, st.nu, st.batch, n_obs_used)
    states0, spins0 = jax.vmap(st.prob.nuisance)(st.nu, st.batch[0])
    if scale > 4:
        p.notes.append(
            f"residuals are {math.sqrt(scale):.1f}x the assumed noise ({1e3 * o.meas_std:g} mm): the "
            "model does not follow the data to the noise (sigma_laplace scaled by it)"
        )

    def evaluate(u):
        return st.prob.params(u), None, float(st.per_traj_loss(u)[used].sum()) / n_obs_used

    params, _, loss_after = evaluate(st.u)
    return _Optimum(
        u=st.u,
        info=np.asarray(info),
        scores=np.asarray(scores),
        scale=scale,
        used=used,
        # Loss before on the same trajectories as after (nuisances profiled at the initial coefficients).
        loss_before=float(per_before[used].sum()) / n_obs_used,
        loss_after=loss_after,
        n_bounced=int(np.asarray(bounced)[used].sum()),
        params=params,
        config=None,
        evaluate=evaluate,
        states0=np.asarray(states0),
        spins0=np.asarray(spins0),
    )


# ---------------------------------------------------------------------------------------------------------------
# The EKF likelihood: Adam, damped Newton polish, curvature


def _fit_likelihood(p: _Problem, o: FitOptions, say, progress) -> _Optimum:
    fd = p.fd
    prob = EKFLikelihood(config=p.base_config, **p.loss_args())
    spin = np.where(fd.spin_known[:, None], fd.spin, 0.0)
    batch = tuple(jnp.asarray(x) for x in (fd.t, fd.pos, fd.mask, spin))
    n_obs = fd.n_obs
    loss_before = float(_solve._loss_u(prob, p.u0, batch)) / n_obs
    u = p.u0
    if o.steps > 0:
        u, hist = _solve.adam(
            _solve.nll_total, (prob, batch), u, o.steps, o.lr, progress=progress, n_obs=n_obs
        )
        p.history += [("adam",) + h for h in hist]
    if o.polish > 0:
        u, _, hist = _solve.newton(prob, u, batch, o.polish, progress=progress, n_obs=n_obs)
        p.history += [("polish",) + h for h in hist]
    info, scores = _solve.nll_curvature(prob, u, batch)

    def evaluate(u):
        params, config = prob.apply(u)
        return params, config, float(_solve._loss_u(prob, u, batch)) / n_obs

    params, config, loss_after = evaluate(u)
    return _Optimum(
        u=u,
        info=info,
        scores=scores,
        scale=1.0,
        used=np.ones(len(fd), bool),
        loss_before=loss_before,
        loss_after=loss_after,
        n_bounced=-1,
        params=params,
        config=config,
        evaluate=evaluate,
    )


# ---------------------------------------------------------------------------------------------------------------
# The hitting-point loss: Gauss-Newton through the tracker, curvature


def hit_batch(traj: ppjax.Trajectories, params: ppjax.BallParams, leads, plane=None, spin=None) -> tuple:
    """The hit loss's batch (`_losses.HitLoss`): the captures up to each reference crossing (prepared, on the
    plane of `planes_for`), at each lead the capture nearest that lead before the crossing (within half a lead
    bin, `LEAD_TOL`), and the crossing. A trajectory without a crossing keeps its row, with nothing scored."""
    planes, reason = planes_for(traj, params, plane)
    ref, last = reference_crossings(traj, planes)
    last = np.where(reason == "", last, -1)
    cols = np.arange(traj.t.shape[1])
    mask = traj.mask & (cols[None, :] <= last[:, None])
    lead = np.where(mask, np.nan_to_num(ref[:, 3:4]) - traj.t, np.inf)  # (N, T) lead of each capture
    dist = np.abs(lead[:, :, None] - np.asarray(leads, np.float64)[None, None, :])  # (N, T, L)
    index = np.argmin(dist, axis=1)
    use = np.take_along_axis(dist, index[:, None, :], axis=1)[:, 0] <= LEAD_TOL
    spin = np.zeros((len(traj), 3)) if spin is None else np.nan_to_num(np.asarray(spin, np.float64))
    prepared = ppjax.prepare(traj.t, np.where(mask[..., None], traj.pos, 0.0), mask, planes, spin=spin)
    return prepared, jnp.asarray(index), jnp.asarray(np.nan_to_num(ref[:, :3])), jnp.asarray(use)


LEAD_TOL = 0.025  # [s]: half the 0.05 s lead bins of `ppjax evaluate`


def _fit_hits(p: _Problem, o: FitOptions, say, progress) -> _Optimum:
    """Coefficients (and noise levels) fitted to the fused hitting point's error at `o.leads` through the
    tracker with the model file's settings and the set's measured spin: Gauss-Newton, forward-mode Jacobian."""
    config = p.filter_config
    batch = hit_batch(p.fit_set, p.base, o.leads, o.plane, p.fit_set.spin)
    n_scored = int(np.asarray(batch[3]).sum())
    if n_scored == 0:
        raise ValueError(f"loss='hit': no capture at the leads {o.leads} s before a crossing of the plane")
    say(f"hit loss: {n_scored} predictions at leads {', '.join(f'{x:g}' for x in o.leads)} s")
    prob = HitLoss(config=config, robust=o.robust, delta=o.delta, **p.loss_args())
    n_obs = 3 * n_scored

    def polish(prob, u):
        return _solve.hit_gauss_newton(prob, u, batch, o.polish, progress=progress, n_obs=n_obs)

    u, (loss0, loss1), hist, (info, scores, scale) = polish(prob, p.u0)
    loss_before = (loss0 - float(prob.prior_loss(p.u0))) / n_obs
    p.history += [("polish",) + h for h in hist]
    if o.prior_weight == "auto" and len(p.free):
        # As the trajectory fit's: the residuals' variance and their correlation within a trajectory (three
        # leads of one track share its errors) at the fit, then the polish again under that weight.
        p.weight0 = _prior_weight_of(info, scores, scale)
        prob = eqx.tree_at(lambda q: q.prior_scale, prob, math.sqrt(p.weight0) / p.prior_std)
        say(f"prior weight {p.weight0:.3g} (residual variance x correlation inflation)")
        u, (_, loss1), hist, (info, scores, scale) = polish(prob, u)
        p.history += [("polish",) + h for h in hist]
    data_term = lambda u, loss: loss - float(prob.prior_loss(u))  # noqa: E731  (the data part, as reported)

    def evaluate(u):
        params, config = prob.apply(u)
        return params, config, data_term(u, float(_solve._loss_u(prob, u, batch))) / n_obs

    params, config = prob.apply(u)
    return _Optimum(
        u=u,
        info=info,
        scores=scores,
        scale=max(scale, 1.0),
        used=np.ones(len(p.fd), bool),
        loss_before=loss_before,
        loss_after=data_term(u, loss1) / n_obs,
        n_bounced=-1,
        params=params,
        config=config,
        evaluate=evaluate,
    )


# ---------------------------------------------------------------------------------------------------------------
# Uncertainty, flags and the result


def _coefficient_results(p: _Problem, o: FitOptions, opt: _Optimum) -> tuple[dict, np.ndarray]:
    """Each free coefficient's value, uncertainties and flag, and their correlation; a coefficient the data
    does not determine at all is held at its prior (`opt` is updated then)."""
    coefs = p.coefs
    values = {k: float(v) for k, v in values_from_u(p.specs, p.scales, opt.u).items()}
    dvdu = jacobian_diag(coefs, np.asarray(opt.u))
    sig_l, sig_r, corr, loading = _uncertainty(opt.info, opt.scores[opt.used], opt.scale, dvdu)
    sigma = np.maximum(sig_l, sig_r)
    names = [c.name for c in coefs]
    flags = _flags(
        names,
        [values[n] for n in names],
        sigma,
        loading,
        corr,
        coefs,
        n_bounced=opt.n_bounced if opt.n_bounced >= 0 else 1,
        spin_known_any=bool(p.fd.spin_known.any()),
        spin_mode=p.spin_mode,
        rel_tol=o.rel_tol,
    )
    _hold_undetermined(p, opt, names, values, flags)
    prior = p.weight0 > 0
    coefficients = {
        n: CoefficientFit(
            n,
            p.start_values[n],
            values[n],
            float(sigma[i]),
            float(sig_l[i]),
            float(sig_r[i]),
            flags[n],
            PRIORS[n].mean if prior else math.nan,
            PRIORS[n].std if prior else math.nan,
        )
        for i, n in enumerate(names)
    }
    return coefficients, corr


def _hold_undetermined(p: _Problem, opt: _Optimum, names, values: dict, flags: dict) -> None:
    """A coefficient the data does not determine at all is held at its prior mean (the MAP value of a flat
    likelihood; without a prior, its starting value): wherever the optimiser left it (a stray gradient, the
    edge of its range), that value is not a measurement."""
    undetermined = [i for i, n in enumerate(names) if flags[n].startswith("not determined")]
    if not undetermined:
        return
    prior = p.weight0 > 0
    held_at = {names[i]: PRIORS[names[i]].mean if prior else p.start_values[names[i]] for i in undetermined}
    u_held = u_from_values([p.coefs[i] for i in undetermined], held_at)
    opt.u = jnp.asarray(opt.u).at[jnp.asarray(undetermined)].set(jnp.asarray(u_held))
    for i in undetermined:
        values[names[i]] = held_at[names[i]]
        flags[names[i]] += "; held at its prior" if prior else "; kept at its starting value"
    opt.params, opt.config, opt.loss_after = opt.evaluate(opt.u)


def _assemble(p: _Problem, o: FitOptions, opt: _Optimum, coefficients: dict, corr) -> FitResult:
    settings = {k: getattr(o, k) for k in SETTINGS}
    settings.update(free=p.free, spin_mode=p.spin_mode, prior_weight=p.weight0)
    settings.update(n_fit=len(p.fd), n_used=int(opt.used.sum()))
    return FitResult(
        params=opt.params.astype(jnp.float64),
        init_params=p.params0,
        config=opt.config,
        loss=o.loss,
        coefficients=coefficients,
        loss_before=opt.loss_before,
        loss_after=opt.loss_after,
        correlation=corr,
        history=p.history,
        train=p.train,
        holdout=p.held,
        names=p.fd.names,
        excluded=np.asarray(p.fd.names[~opt.used]),
        n_bounced=opt.n_bounced,
        spin_source=p.fd.spin_source,
        elapsed_s=0.0,
        states0=opt.states0,
        spins0=opt.spins0,
        notes=p.notes,
        settings=settings,
    )


# The options the result's `settings` repeats (in this order, with the resolved free, spin_mode and weight).
SETTINGS = tuple(
    "free loss steps lr polish robust delta meas_std spin_mode spin_std holdout seed trim".split()
)
SETTINGS += ("prior_weight", "bounces", "learned", "couplings")


def _measure_contact(p: _Problem, say):
    """The contact height measured on the fitting set's bounces (`_bounces.measure_contact`), before the
    losses run: `p.base` gets its `contact_offset`. None (and a note) where too few bounces show it."""
    windows = bounce_windows(p.params0, p.fit_set)
    contact = measure_contact(p.params0, p.fit_set, windows) if len(windows) >= MIN_BOUNCES else None
    if contact is None or contact.n_bounces < MIN_BOUNCES:
        note = (
            f"the contact height: {0 if contact is None else contact.n_bounces} bounces show it (at least "
            f"{MIN_BOUNCES} needed): contact_offset kept at {float(p.params0.contact_offset):g} m"
        )
        p.notes.append(note)
        say(note)
        return None
    for line in contact.lines():
        say(line)
    p.base = dataclasses.replace(p.base, contact_offset=jnp.asarray(contact.offset, jnp.float64))
    return contact


def _contact_coefficient(p: _Problem, contact) -> CoefficientFit:
    s = contact.sigma
    prior = PRIORS["contact_offset"]
    start = float(p.params0.contact_offset)
    return CoefficientFit(
        "contact_offset", start, contact.offset, s, s, s, "measured on the bounces", prior.mean, prior.std
    )


def _measure_spin_prior(result: FitResult, p: _Problem, used: np.ndarray, say) -> None:
    """The set's typical spin from the fitted spins of the trajectories the fit used (`_spin_prior`): the
    tracker's `spin_prior_mean` (a note where too few)."""
    prior = measure_spin_prior(
        result.states0[used], result.spins0[used], float(p.filter_config.spin_prior_std)
    )
    if prior is None:
        p.notes.append(spin_prior_note(int(used.sum())))
        say(p.notes[-1])
        return
    result.spin_prior = prior
    for line in prior.lines():
        say(line)


def _fit_rebound_to_bounces(result: FitResult, p: _Problem, o: FitOptions, opt: _Optimum, say) -> None:
    """The rebound's model error and the velocity coefficients the trajectory fit left alone, fitted to the
    bounces of the trajectories the fit used (`_bounces`); with `bounces="refit"` (or where no fitted
    trajectory bounced) every velocity coefficient (what the tracker's state before a bounce predicts, so
    a3, a4 near 0). Then the learned rebound (`_learned`), started from the refit where the two differ."""
    used_set = p.fit_set.select(np.flatnonzero(opt.used))
    config = dataclasses.replace(p.filter_config, **result.measured_filter())
    bounces = collect_bounces(result.params, config, used_set, min_bounces=MIN_BOUNCES)
    if len(bounces) < MIN_BOUNCES:
        found = len(bounces) + bounces.left_out
        note = (
            f"{len(bounces)} usable bounces of {found} found (at least {MIN_BOUNCES} needed): the rebound is the "
            "loss's fit alone"
        )
        p.notes.append(note)
        say(note)
        return
    every = VELOCITY_NAMES[result.params.rebound]
    joint = o.bounces == "auto" and opt.n_bounced > 0  # the trajectory fit saw the rebound
    names = tuple(n for n in every if n not in p.free) if joint else every
    weight = 0.0 if o.prior_weight == 0 else 1.0  # a proper likelihood: the priors count once
    # From the starting file's rebound (a well-posed problem of its own), with the fitted flight.
    flight = result.params
    start = dataclasses.replace(flight, **{n: getattr(p.params0, n) for n in names})
    result.params, fit = fit_rebound(start, bounces, names, prior_weight=weight)
    result.rebound_fit = fit
    for line in fit.lines():
        say(line)
    if o.learned == "auto" and result.params.rebound in ("speed", "linear"):
        # What the bounces measured one by one say of every velocity coefficient (the filter's spin before a
        # bounce is poor, and they answer what follows from it): the learned rebound starts from it.
        prior = None
        if joint and names != every:
            prior, _ = fit_rebound(
                dataclasses.replace(flight, **{n: getattr(p.params0, n) for n in every}),
                bounces,
                every,
                prior_weight=weight,
            )
            prior = dataclasses.replace(prior, rebound="speed")
        # The speed model with its impact terms at 0 is eq. 5: the network corrects either.
        physical = dataclasses.replace(result.params, rebound="speed")
        learned, result.residual_fit = fit_learned(physical, bounces, prior=prior)
        result.params = learned if result.residual_fit.kept else result.params
        for line in result.residual_fit.lines():
            say(line)
    coefs = make_coefficients(names, {n: float(getattr(p.params0, n)) for n in names})
    edges = {c.name: _edge_note(c, fit.values[c.name]) for c in coefs}
    for n in names:
        s = fit.sigma[n]
        result.coefficients[n] = CoefficientFit(
            n,
            float(getattr(p.params0, n)),
            fit.values[n],
            s,
            s,
            s,
            "; ".join(["fitted to the bounces"] + [edges[n]] * bool(edges[n])),
            PRIORS[n].mean if weight else math.nan,
            PRIORS[n].std if weight else math.nan,
        )


def _choose_learned(result: FitResult, p: _Problem, o: FitOptions, used: np.ndarray, say) -> None:
    """The learned rebound, kept where it predicts the held-out bounces better, kept in the file only where it
    also predicts the hitting point better on the fitting trajectories (`_tuner`, in most bootstrap draws):
    the bounces are scored from the filter's state just before each, a prediction from much earlier states
    too, where a correction fitted to the former may not hold. Where the physical rebound stays, the filter's
    noise levels are fitted again under it (`_choose_noise_under_physical`)."""
    fit = result.residual_fit
    # The physical rebound as the fit left it (eq. 5 stays eq. 5; the network rides on the speed model, which is
    # eq. 5 where its impact terms are 0).
    physical = {"rebound": p.params0.rebound, "residual": None, **fit.levels_physical}
    learned = {"rebound": "learned", "residual": result.params.residual, **fit.levels_learned}
    tuner = Tuner(
        "learned_rebound",
        "the rebound: physical or learned",
        (physical, learned),
        ("physical", "learned"),
        confidence=LEARNED_CONFIDENCE,
    )
    choice = tuner.choose(
        result.params, result.filter_config, p.fit_set.select(np.flatnonzero(used)), o.plane
    )
    result.params, result.filter_config = choice.apply(result.params, result.filter_config)
    result.choices[choice.name] = choice
    for line in choice.lines():
        say(line)
    if not choice.chosen:  # the physical rebound stays, and with it its noise levels
        why = "the physical rebound predicts the hitting point as well on the fitting trajectories"
        result.residual_fit = dataclasses.replace(fit, kept=False, levels=fit.levels_physical, reason=why)
        _choose_noise_under_physical(result, p, o, used, say)


def _choose_noise_under_physical(
    result: FitResult, p: _Problem, o: FitOptions, used: np.ndarray, say
) -> None:
    """Where the learned rebound is dropped, the filter's other noise levels were fitted under it: fitted again
    under the physical rebound, and of the two the ones that predict the hitting point of the fitting
    trajectories better kept (guarded: those fitted under the learned rebound stay unless the others win in
    most bootstrap draws). Under the exact model (synthetic shots) the refit's smaller levels keep the
    information the flight carries; on recorded shots the larger ones may stand for a model error that the
    physical rebound has as well."""
    under_learned, noise = result.filter_config, result.choices.get("noise")
    _fit_filter_noise(result, p, o, used, say)
    choice = _choose_file(
        "noise_under_physical",
        "the filter's noise levels: fitted under the learned rebound or under the physical one kept",
        ("under the learned rebound", "under the physical rebound"),
        (result.params, under_learned),
        (result.params, result.filter_config),
        p.fit_set.select(np.flatnonzero(used)),
        o.plane,
    )
    if choice is None:  # nothing searched, or the same levels
        return
    result.filter_config = choice.apply(result.params, under_learned)[1]
    result.choices[choice.name] = choice
    if not choice.chosen and noise is not None:
        result.choices["noise"] = noise
    for line in choice.lines():
        say(line)


def _choose_file(
    name: str, title: str, labels: tuple, start: tuple, other: tuple, traj, plane
) -> Choice | None:
    """Of two model files `(params, config)`, the one that predicts the hitting point of `traj` better: a
    guarded `Tuner` over the fields in which they differ, `start` the one to beat (None where they are the
    same file)."""
    fields = [
        {f.name: getattr(x, f.name) for x in file for f in dataclasses.fields(x)} for file in (start, other)
    ]
    differ = [k for k in fields[0] if not bool(eqx.tree_equal(fields[0][k], fields[1][k]))]
    if not differ:
        return None
    tuner = Tuner(name, title, tuple({k: f[k] for k in differ} for f in fields), labels)
    return tuner.choose(*start, traj, plane)


def _choose_couplings(traj, o: FitOptions, bounces: FitResult, say, progress) -> FitResult:
    """`couplings="auto"`: the fit again with the spin couplings `a3, a4` free in the trajectory fit, and of
    the two files the one that predicts the hitting point of the fitting trajectories better (guarded: the
    bounces' file stays unless the other wins in most bootstrap draws). The couplings the bounces measure
    answer the tracker's spin before each bounce; those fitted with the flight are the physical ones, which
    predict better where the tracker's spin estimate is good (a launcher's few spin settings, say) and worse
    where it is not."""
    say("the spin couplings a3, a4 fitted with the flight instead:")
    flight = _fit(traj, dataclasses.replace(o, couplings="flight"), say, progress)
    choice = _choose_file(
        "spin_couplings",
        "the spin couplings a3, a4: measured on the bounces or fitted with the flight",
        ("bounces", "flight"),
        (bounces.params, bounces.filter_config),
        (flight.params, flight.filter_config),
        traj.select(bounces.train),
        o.plane,
    )
    result = flight if choice is not None and choice.chosen else bounces
    result.elapsed_s = bounces.elapsed_s + flight.elapsed_s  # both fits ran, whichever file is written
    if choice is None:  # the same file either way
        return result
    result.choices[choice.name] = choice
    for line in choice.lines():
        say(line)
    return result


def _fit_filter_noise(result: FitResult, p: _Problem, o: FitOptions, used: np.ndarray, say) -> None:
    """The tracker's settings written with the fit: levels the EKF-likelihood loss fitted, what the fit measured
    (`FitResult.measured_filter`: the spin prior mean, the rebound's model error from the bounce fit), the spin
    prior's spread, then the other levels (`_noise.fit_noise` on the trajectories the fit used)."""
    measured = result.measured_filter()
    fitted_filter = dataclasses.replace(p.filter_config, **measured)
    if result.spin_prior is not None:
        # The tracker's prior spread is the set's; the bounce stages measured under the starting file's, as
        # the filter they read ran (and as the rebound's noise levels were measured).
        fitted_filter = dataclasses.replace(
            fitted_filter, spin_prior_std=jnp.asarray(result.spin_prior.std, jnp.float64)
        )
    if result.config is not None:
        fitted = {n: getattr(result.config, n) for n in p.free if n in NOISE_BOUNDS}
        fitted_filter = dataclasses.replace(fitted_filter, **fitted)
    search = tuple(n for n in o.noise if not (o.loss != "fit" and n in p.free))
    search = tuple(n for n in search if n not in measured)
    if search:
        # The trajectories left out by `trim` are masked rather than dropped: one shape, one compile.
        fit_set_used = dataclasses.replace(p.fit_set, mask=p.fit_set.mask & used[:, None])
        noise = result.choices["noise"] = fit_noise(
            result.params, fitted_filter, fit_set_used, search, say=say
        )
        _, fitted_filter = noise.apply(result.params, fitted_filter.astype(jnp.float64))
    result.filter_config0, result.filter_config = p.filter_config, fitted_filter
