"""Held-out validation of a calibration: does the fitted model file predict the hitting point better than the
starting one on trajectories it was not fitted to?

The error is the one `ppjax evaluate` reports: at each capture before the crossing, the distance between the
fused hitting point and the crossing (the truth of a synthetic set, else interpolated from the captures at the
plane), in lead-time bins (`ppjax.LEAD_TIMES`, 0.05 s wide). Each file runs the tracker with its own
filter settings. Three files are scored: the starting one, the fitted one (coefficients and filter noise
levels), and the fitted coefficients with the starting filter settings (the likelihood's noise levels need not
be the best for prediction; where the rebound was fitted to the bounces, its measured model error comes with the
coefficients as `rebound_vel_std`: `FitResult.coefficients_config`).

**The rule.** The score of a model file is the mean, over the lead bins from `LEAD_MIN` to `LEAD_MAX` (0.05 to
0.4 s), of the median error in the bin over the held-out captures where all the files give a prediction. The
fitted file is *worse* when its score is above the starting file's. `calibration fit` writes the file with the
lowest score (ties: the fitted one first, then the fitted coefficients alone), or the fitted one when forced.

**Which held-out trajectories.** A set of fewer than `KFOLD_BELOW` trajectories is too small to spare a
holdout: `folds`-fold cross-validation (each fold fitted on the others and scored, the errors pooled over the
folds), then the file is fitted on every trajectory. A larger set: the fit's own holdout split (fitted on the
rest, that fit is the file).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

import ppjax

from ._coeffs import parse_free
from ._evaluate import capture_errors
from ._sidespin import SIDESPIN, choose_sidespin_scale

LEAD_MIN, LEAD_MAX = 0.05, 0.4  # [s]: the bins the rule averages
KFOLD_BELOW = 60  # trajectories: fewer -> k-fold cross-validation
FOLDS = 5
VALIDATE = ("auto", "kfold", "holdout", "none")


@dataclasses.dataclass(frozen=True)
class Validation:
    """Held-out hitting-point error of the starting and the fitted model files (see the module docstring)."""

    mode: str  # "5-fold" or "holdout"
    n_held: int  # held-out trajectories scored (pooled over folds)
    lead_times: tuple  # bin centres [s]
    n_captures: tuple  # per bin, captures where both files predict
    initial: tuple  # per bin, median error of the starting file [m] (NaN: no capture)
    fitted: tuple
    score_initial: float  # mean of the per-bin medians over the rule's bins [m]
    score_fitted: float
    coefficients: tuple = ()  # per bin, the fitted coefficients with the starting filter settings
    score_coefficients: float = math.nan

    @property
    def worse(self) -> bool:
        """The rule: the fitted file is worse where its score is above the starting file's."""
        return math.isfinite(self.score_initial) and self.score_fitted > self.score_initial

    @property
    def choice(self) -> str:
        """The file with the lowest score: `"fitted"`, `"coefficients"` (fitted coefficients, starting filter
        settings) or `"initial"`; ties in that order; `"fitted"` where nothing could be scored."""
        scores = {
            "fitted": self.score_fitted,
            "coefficients": self.score_coefficients,
            "initial": self.score_initial,
        }
        finite = {k: v for k, v in scores.items() if math.isfinite(v)}
        if "initial" not in finite:
            return "fitted"
        return min(finite, key=lambda k: (finite[k], list(scores).index(k)))

    def lines(self) -> list[str]:
        leads = "  ".join(f"{c:6.2f}" for c in self.lead_times)
        cm = lambda xs: "  ".join("   nan" if not math.isfinite(x) else f"{100 * x:6.2f}" for x in xs)  # noqa: E731
        verdict = (
            "the fitted file is WORSE held-out than the starting one"
            if self.worse
            else "the fitted file is not worse held-out than the starting one"
        )
        if not math.isfinite(self.score_initial):
            verdict = (
                "NOTHING COULD BE SCORED (no held-out trajectory's captures reach past the plane, so there is no "
                "crossing to compare with: check --plane); the fitted file is written unchecked"
            )
        names = {
            "fitted": "fitted",
            "coefficients": "fitted coefficients, starting filter",
            "initial": "starting",
        }
        extra = []
        if self.coefficients:
            extra = [
                f"  coeffs    {cm(self.coefficients)}   score {100 * self.score_coefficients:.2f}"
                "  (fitted coefficients, starting filter settings)"
            ]
        return [
            f"held-out check ({self.mode}, {self.n_held} trajectories): median fused hitting-point error [cm]",
            f"  lead [s]  {leads}",
            f"  captures  {'  '.join(f'{n:6d}' for n in self.n_captures)}",
            f"  initial   {cm(self.initial)}   score {100 * self.score_initial:.2f}",
            f"  fitted    {cm(self.fitted)}   score {100 * self.score_fitted:.2f}",
            *extra,
            f"  score: mean of the medians over leads {LEAD_MIN:g}-{LEAD_MAX:g} s; {verdict}; "
            f"best: {names[self.choice]}",
        ]

    def to_json(self) -> dict:
        clean = lambda xs: [x if math.isfinite(x) else None for x in xs]  # noqa: E731
        return {
            "mode": self.mode,
            "n_held": self.n_held,
            "lead_times": list(self.lead_times),
            "n_captures": list(self.n_captures),
            "initial": clean(self.initial),
            "fitted": clean(self.fitted),
            "score_initial": clean([self.score_initial])[0],
            "score_fitted": clean([self.score_fitted])[0],
            "coefficients": clean(self.coefficients),
            "score_coefficients": clean([self.score_coefficients])[0],
            "worse": self.worse,
            "choice": self.choice,
        }


def summarise(mode, lead, err_initial, err_fitted, n_held, err_coefficients=None) -> Validation:
    """The per-bin medians and the rule's scores from pooled per-capture errors (NaN: not counted)."""
    centres = ppjax.LEAD_TIMES
    both = np.isfinite(err_initial) & np.isfinite(err_fitted) & np.isfinite(lead)
    if err_coefficients is not None:
        both &= np.isfinite(err_coefficients)
    bins = ppjax.lead_bins(np.where(both, lead, -1.0)) & both[..., None]
    med = lambda e, b: float(np.median(e[b])) if b.any() else math.nan  # noqa: E731
    ini = tuple(med(err_initial, bins[..., b]) for b in range(len(centres)))
    fit = tuple(med(err_fitted, bins[..., b]) for b in range(len(centres)))
    rule = [
        b
        for b, c in enumerate(centres)
        if LEAD_MIN - 1e-9 <= c <= LEAD_MAX + 1e-9 and math.isfinite(ini[b]) and math.isfinite(fit[b])
    ]
    score = lambda xs: float(np.mean([xs[b] for b in rule])) if rule else math.nan  # noqa: E731
    coef = ()
    if err_coefficients is not None:
        coef = tuple(med(err_coefficients, bins[..., b]) for b in range(len(centres)))
    return Validation(
        mode=mode,
        n_held=int(n_held),
        lead_times=tuple(float(c) for c in centres),
        n_captures=tuple(int(bins[..., b].sum()) for b in range(len(centres))),
        initial=ini,
        fitted=fit,
        score_initial=score(ini),
        score_fitted=score(fit),
        coefficients=coef,
        score_coefficients=score(coef) if coef else math.nan,
    )


def _pad(a, width, fill):
    extra = width - a.shape[1]
    if extra <= 0:
        return a
    pad = np.full((a.shape[0], extra) + a.shape[2:], fill, a.dtype)
    return np.concatenate([a, pad], axis=1)


def _held_plane(plane, rows):
    if plane is None:
        return None
    arr = np.asarray(plane, np.float64)
    return arr[rows] if arr.ndim == 2 else arr


def _fit_width(traj, kw) -> int:
    """The width of the whole set's fitting arrays: every fold is padded to it (one compilation)."""
    from ._data import prepare

    interval = kw.get("max_interval", 0.01) if kw.get("loss", "fit") == "fit" else math.inf
    return prepare(traj, kw.get("spin_source", "auto"), max_interval=interval).t.shape[1]


SPIN_MIXTURE = ("auto", "off")  # `calibrate(spin_mixture=...)`: try the spin modes where found, or not

# The fields the spin prior's choice, the sidespin prior scale's, the fusion's and the covariance scale's
# (growth's, shape's) set.
_TUNED = (
    "spin_prior_mean",
    "spin_prior_weight",
    "spin_prior_std",
    "sidespin_prior_scale",
    "fusion_forget",
    "fusion_lag",
    "hit_cov_scale",
    "hit_cov_growth",
    "hit_cov_shape",
)


def _tune(params, config, traj, plane, say, what: str, modes=None, widen: bool = True):
    """`config` with its spin prior (the spin `modes` where they predict better, `_spin_prior`), the sidespin
    prior's scale (`_sidespin`, where `widen`), its fusion memory (`_fusion`), then its hitting point's
    covariance scale (`_consistency`), chosen on the fitting trajectories `traj`; and the four choices (the
    spin prior's None without modes, the sidespin's None where not chosen)."""
    from ._consistency import choose_hit_scale
    from ._fusion import choose_fusion
    from ._spin_prior import choose_spin_prior

    say(f"spin prior, sidespin prior scale, fusion memory and covariance scale for {what}:")
    spin = None
    if modes is not None:
        config, spin = choose_spin_prior(params, config, modes, traj, plane)
        for line in spin.lines():
            say(line)
    sidespin = None
    if widen:
        config, sidespin = choose_sidespin_scale(params, config, traj, plane)
        for line in sidespin.lines() if sidespin is not None else ():
            say(line)
    config, fusion = choose_fusion(params, config, traj, plane)
    for line in fusion.lines():
        say(line)
    config, scale = choose_hit_scale(params, config, traj, plane)
    for line in scale.lines():
        say(line)
    return config, fusion, scale, spin, sidespin


def _with_fusion(res, traj, plane, fusion: str, say, spin_mixture: str = "auto", sidespin: str = "auto"):
    """`res` with the spin prior, the sidespin prior's scale, the fusion memory and the covariance scale chosen
    on its fitting trajectories `traj` (`_tune`), unless `fusion` is `"keep"`: for the fitted file and, on
    their own, for the fitted coefficients with the starting filter settings (`FitResult.coefficients_config`),
    so the held-out check scores each as it would be written. `spin_mixture="off"`: the spin modes are not
    tried (one mean); `sidespin="off"`: the sidespin prior's scale is kept."""
    if fusion == "keep" or res.filter_config is None:
        return res
    modes = None if res.spin_prior is None or spin_mixture == "off" else res.spin_prior.modes
    widen = sidespin == "auto"
    res.filter_config, res.fusion, res.hit_scale, res.spin_choice, res.sidespin = _tune(
        res.params, res.filter_config, traj, plane, say, "the fitted file", modes, widen
    )
    config, fusion_c, scale_c, res.coefficients_spin_choice, _ = _tune(
        res.params,
        res.coefficients_config,
        traj,
        plane,
        say,
        "the fitted coefficients, starting filter",
        modes,
        widen,
    )
    res.coefficients_tuning = {n: getattr(config, n) for n in _TUNED}
    res.coefficients_choices = (fusion_c, scale_c)
    return res


def calibrate(
    data,
    *,
    validate: str = "auto",
    folds: int = FOLDS,
    fusion: str = "fit",
    spin_mixture: str = "auto",
    sidespin: str = "auto",
    say=None,
    **fit_kwargs,
):
    """`fit`, checked on held-out trajectories (see the module docstring); the result's `validation` holds the
    check, and `FitResult.save` then writes the better of the starting and the fitted files.

    After each fit the fusion's memory is chosen on the fitting trajectories (`fusion="fit"`, see `_fusion`;
    `"keep"`: the starting file's), so the held-out check scores the fitted file as it will be used. With it,
    where the fitted spins form modes, the spin mixture is tried (`spin_mixture="auto"`, see `_spin_prior`;
    `"off"`: the one spin mean, one filter per track), and the sidespin prior's scale is chosen by the hitting
    error (`sidespin="auto"`, see `_sidespin`; `"off"`: the starting file's).

    **Arguments:** `data` and `fit_kwargs` as for `fit` (`holdout` is the fraction held out in `"holdout"`
    mode, default 0.2); `validate`: `"auto"` (k-fold below `KFOLD_BELOW` trajectories, else holdout),
    `"kfold"`, `"holdout"`, `"none"` (no check, `fit` as it is); `folds`: the k of k-fold (>= 2).

    **Returns:** a `FitResult`.
    """
    from ._fit import _as_trajectories, fit
    from ._fusion import FUSION

    if validate not in VALIDATE:
        raise ValueError(f"validate must be one of {VALIDATE}, got {validate!r}")
    if fusion not in FUSION:
        raise ValueError(f"fusion must be one of {FUSION}, got {fusion!r}")
    if spin_mixture not in SPIN_MIXTURE:
        raise ValueError(f"spin_mixture must be one of {SPIN_MIXTURE}, got {spin_mixture!r}")
    if sidespin not in SIDESPIN:
        raise ValueError(f"sidespin must be one of {SIDESPIN}, got {sidespin!r}")
    if fit_kwargs.get("free") is not None:
        parse_free(fit_kwargs["free"])  # a bad name is an error before the data is looked at
    say = say or (lambda line: None)
    traj = _as_trajectories(data)
    n = len(traj)
    plane = fit_kwargs.get("plane")
    if validate == "auto":
        validate = "kfold" if n < KFOLD_BELOW else "holdout"
    if validate == "none":
        res = fit(traj, **fit_kwargs)
        return _with_fusion(
            res, traj.select(res.train), _held_plane(plane, res.train), fusion, say, spin_mixture, sidespin
        )
    if validate == "holdout":
        kw = dict(fit_kwargs)
        kw.setdefault("holdout", 0.2)
        if kw["holdout"] <= 0:
            raise ValueError("validate='holdout' needs holdout > 0 (or validate='kfold' / 'none')")
        res = fit(traj, **kw)
        res = _with_fusion(
            res, traj.select(res.train), _held_plane(plane, res.train), fusion, say, spin_mixture, sidespin
        )
        held = traj.select(res.holdout)
        say(f"held-out check on {len(held)} trajectories: the starting and the fitted model files")
        lead, e0 = capture_errors(res.init_params, res.filter_config0, held, _held_plane(plane, res.holdout))
        _, e1 = capture_errors(res.params, res.filter_config, held, _held_plane(plane, res.holdout))
        _, e2 = capture_errors(res.params, res.coefficients_config, held, _held_plane(plane, res.holdout))
        res.validation = summarise("holdout", lead, e0, e1, len(held), e2)
        return res
    folds = int(folds)
    if not 2 <= folds <= n:
        raise ValueError(f"folds must be between 2 and the number of trajectories ({n}), got {folds}")
    kw = {k: v for k, v in fit_kwargs.items() if k != "holdout"}
    kw.setdefault("min_width", _fit_width(traj, kw))
    quiet = {k: v for k, v in kw.items() if k != "progress"}
    perm = np.random.default_rng(fit_kwargs.get("seed", 0)).permutation(n)
    groups = [np.sort(g) for g in np.array_split(perm, folds)]
    width = traj.t.shape[1]
    leads, errs0, errs1, errs2 = [], [], [], []
    for k, held_rows in enumerate(groups):
        train_rows = np.setdiff1d(np.arange(n), held_rows)
        say(f"fold {k + 1}/{folds}: fitting {train_rows.size} trajectories, scoring {held_rows.size}")
        res_k = fit(traj.select(train_rows), holdout=0.0, **quiet)
        res_k = _with_fusion(
            res_k,
            traj.select(train_rows),
            _held_plane(plane, train_rows),
            fusion,
            say,
            spin_mixture,
            sidespin,
        )
        held = traj.select(held_rows)
        p = _held_plane(plane, held_rows)
        lead, e0 = capture_errors(res_k.init_params, res_k.filter_config0, held, p, min_length=width)
        _, e1 = capture_errors(res_k.params, res_k.filter_config, held, p, min_length=width)
        _, e2 = capture_errors(res_k.params, res_k.coefficients_config, held, p, min_length=width)
        leads.append(_pad(lead, width, np.nan))
        errs0.append(_pad(e0, width, np.nan))
        errs1.append(_pad(e1, width, np.nan))
        errs2.append(_pad(e2, width, np.nan))
    say(f"fitting all {n} trajectories")
    res = fit(traj, holdout=0.0, **kw)
    res = _with_fusion(res, traj, plane, fusion, say, spin_mixture, sidespin)
    res.validation = summarise(
        f"{folds}-fold",
        np.concatenate(leads),
        np.concatenate(errs0),
        np.concatenate(errs1),
        n,
        np.concatenate(errs2),
    )
    return res
