"""Held-out validation of a calibration: does the fitted model file predict the hitting point better than the
starting one on trajectories it was not fitted to?

The error is the one `ppjax evaluate` reports: at each capture before the crossing, the distance between the
fused hitting point and the crossing (the truth of a synthetic set, else interpolated from the captures at the
plane), in lead-time bins (`ppjax.LEAD_TIMES`, 0.05 s wide). Each file runs the tracker with its own
filter settings. Three files are scored: the starting one, the fitted one (coefficients and filter noise
levels), and the fitted coefficients with the starting filter settings (the likelihood's noise levels need not
be the best for prediction; where the rebound was fitted to the bounces, its measured model error comes with the
coefficients as `rebound_vel_std`: `FitResult.coefficients_config`).

**The rule.** The score of a model file is the mean, over the lead bins of `_tuner.lead_centres` (0.05 to
0.4 s), of the median error in the bin over the held-out captures where all the files give a prediction. The
fitted file is *worse* when its score is above the starting file's. `calibration fit` writes the file with the
lowest score (ties: the fitted one first, then the fitted coefficients alone), or the fitted one when forced.

**Which held-out trajectories.** A set of fewer than `KFOLD_BELOW` trajectories is too small to spare a
holdout: `folds`-fold cross-validation (each fold fitted on the others and scored, the errors pooled over the
folds), then the file is fitted on every trajectory. A larger set: the fit's own holdout split (fitted on the
rest, that fit is the file).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import numpy as np

import ppjax

from ._coeffs import parse_free
from ._evaluate import capture_errors
from ._noise import AFTER_BOUNCE, choose_after_bounce_scale
from ._sidespin import SIDESPIN, choose_sidespin_scale
from ._tuner import Choice, lead_centres

KFOLD_BELOW = 60  # trajectories: fewer -> k-fold cross-validation
FOLDS = 5
VALIDATE = ("auto", "kfold", "holdout", "none")


FILES = ("initial", "fitted", "coefficients")  # the files the check scores, in this order (the start first)
LABELS = ("starting", "fitted", "fitted coefficients, starting filter")
TIES = (1, 2, 0)  # equal scores: the fitted file, then the fitted coefficients alone, then the starting one


def summarise(mode, lead, err_initial, err_fitted, n_held, err_coefficients=None) -> Choice:
    """The held-out check as a `Choice` of the files (`FILES`; the rule of the module docstring) from pooled
    per-capture errors (NaN: not counted): per lead bin of the rule the median error [m] of each file on the
    captures where all predict (`ratios`), their mean (`scores`); the lowest is `chosen` (ties: `TIES`), the
    fitted file where nothing could be scored."""
    errs = [e for e in (err_initial, err_fitted, err_coefficients) if e is not None]
    ok = np.isfinite(lead) & np.logical_and.reduce([np.isfinite(e) for e in errs])
    bins = ppjax.lead_bins(np.where(ok, lead, -1.0), lead_centres()) & ok[..., None]
    med = lambda e, b: float(np.median(e[b])) if b.any() else math.nan  # noqa: E731
    table = tuple(tuple(med(e, bins[..., b]) for b in range(bins.shape[-1])) for e in errs)
    scores = tuple(float(np.nanmean(row)) if np.isfinite(row).any() else math.nan for row in table)
    scored = [i for i in TIES if i < len(errs) and math.isfinite(scores[i])]
    chosen = min(scored, key=lambda i: scores[i]) if 0 in scored else 1
    return Choice(
        "held-out",
        f"held-out check ({mode})",
        tuple({"file": f} for f in FILES[: len(errs)]),
        LABELS[: len(errs)],
        scores,
        chosen,
        chosen,
        int(n_held),
        "mean over the leads of the median fused hitting-point error [m]",
        unit="held-out trajectories",
        lead_times=lead_centres(),
        ratios=table,
        note="the fitted file predicts worse" if worse(scores) else "",
    )


def worse(scores) -> bool:
    """The rule: the fitted file is worse where its score (`scores[1]`) is above the starting file's."""
    return math.isfinite(scores[0]) and scores[1] > scores[0]


def _held_plane(plane, rows):
    return plane if plane is None or np.ndim(plane) < 2 else np.asarray(plane, np.float64)[rows]


def _fit_width(traj, kw) -> int:
    """The width of the whole set's fitting arrays: every fold is padded to it (one compilation)."""
    from ._data import prepare

    interval = kw.get("max_interval", 0.01) if kw.get("loss", "fit") == "fit" else math.inf
    return prepare(traj, kw.get("spin_source", "auto"), max_interval=interval).t.shape[1]


SPIN_MIXTURE = ("auto", "off")  # `calibrate(spin_mixture=...)`: try the spin modes where found, or not
HIT_COV = ("auto", "off")  # `calibrate(hit_cov=...)`: fit the hitting point's covariance to its NEES, or not


def tune(
    params,
    config,
    traj,
    plane=None,
    *,
    modes=None,
    after_bounce: bool = True,
    widen: bool = True,
    hit_cov: bool = True,
    say=None,
    what: str = "the model",
):
    """`config` with its spin prior (the spin `modes` where they predict better, `_spin_prior`), the
    acceleration noise after the bounce (`_noise.choose_after_bounce_scale`, where `after_bounce`), the sidespin
    prior's scale (`_sidespin`, where `widen`), then its hitting point's covariance (`_consistency`, where
    `hit_cov`), each chosen on the fitting trajectories `traj` (`plane` as for `ppjax evaluate`) after the ones
    before it; and the choices (`Choice`) by name. `say` gets the report's lines. The fusion's memory is the
    starting file's (the default follows the newest prediction: `FilterConfig.fusion_lag`)."""
    from ._consistency import choose_hit_scale
    from ._spin_prior import choose_spin_prior

    steps = [functools.partial(choose_spin_prior, modes=modes)] if modes is not None else []
    steps += [choose_after_bounce_scale] if after_bounce else []
    steps += [choose_sidespin_scale] if widen else []
    steps += [choose_hit_scale] if hit_cov else []
    say = say or (lambda line: None)
    say(f"spin prior, noise after the bounce, sidespin prior scale and covariance scale for {what}:")
    choices = {}
    for step in steps:
        choice = step(params, config, traj, plane)
        if choice is not None:
            choices[choice.name] = choice
            params, config = choice.apply(params, config)
            for line in choice.lines():
                say(line)
    return config, choices


def _tune_result(
    res,
    traj,
    plane,
    say,
    spin_mixture: str = "auto",
    sidespin: str = "auto",
    hit_cov: str = "auto",
    after_bounce: str = "auto",
):
    """`res` with the settings of `tune` chosen on its fitting trajectories `traj`: for the fitted file and, on
    their own, for the fitted coefficients with the starting filter settings (`FitResult.coefficients_config`;
    where those are the fitted file's, its choices), so the held-out check scores each as it would be written.
    `spin_mixture="off"`: the spin modes are not tried (one mean); `sidespin="off"`: the sidespin prior's scale
    is kept; `hit_cov="off"`: the hitting point's covariance is kept; `after_bounce="off"`: the acceleration
    noise after the bounce is kept."""
    if res.filter_config is None:
        return res
    modes = None if res.spin_prior is None or spin_mixture == "off" else res.spin_prior.modes
    start = res.coefficients_config
    same = bool(eqx.tree_equal(start, res.filter_config))  # then the same choices: tuned once
    kw = dict(modes=modes, widen=sidespin == "auto", hit_cov=hit_cov == "auto", say=say)
    kw.update(after_bounce=after_bounce == "auto")
    res.filter_config, fitted = tune(res.params, res.filter_config, traj, plane, what="the fitted file", **kw)
    res.choices.update(fitted)
    what = "the fitted coefficients, starting filter"
    res.coefficients_choices = fitted if same else tune(res.params, start, traj, plane, what=what, **kw)[1]
    return res


def calibrate(
    data,
    *,
    validate: str = "auto",
    folds: int = FOLDS,
    spin_mixture: str = "auto",
    sidespin: str = "auto",
    hit_cov: str = "auto",
    after_bounce: str = "auto",
    say=None,
    **fit_kwargs,
):
    """`fit`, checked on held-out trajectories (see the module docstring); the result's `validation` holds the
    check, and `FitResult.save` then writes the better of the starting and the fitted files.

    After each fit, on the fitting trajectories (so that the held-out check scores the fitted file as it will
    be used): where the fitted spins form modes, the spin mixture is tried (`spin_mixture="auto"`, see
    `_spin_prior`; `"off"`: the one spin mean, one filter per track), the acceleration noise after the bounce
    is chosen by the hitting error (`after_bounce="auto"`, see `_noise.choose_after_bounce_scale`; `"off"`:
    the starting file's), the sidespin prior's scale is chosen by
    the hitting error (`sidespin="auto"`, see `_sidespin`; `"off"`: the starting file's), and the hitting
    point's covariance is fitted to its NEES (`hit_cov="auto"`, see `_consistency`; `"off"`: the starting
    file's).

    **Arguments:** `data` and `fit_kwargs` as for `fit` (`holdout` is the fraction held out in `"holdout"`
    mode, default 0.2); `validate`: `"auto"` (k-fold below `KFOLD_BELOW` trajectories, else holdout),
    `"kfold"`, `"holdout"`, `"none"` (no check, `fit` as it is); `folds`: the k of k-fold (>= 2).

    **Returns:** a `FitResult`.
    """
    from ._fit import _as_trajectories, fit

    if validate not in VALIDATE:
        raise ValueError(f"validate must be one of {VALIDATE}, got {validate!r}")
    if hit_cov not in HIT_COV:
        raise ValueError(f"hit_cov must be one of {HIT_COV}, got {hit_cov!r}")
    if spin_mixture not in SPIN_MIXTURE:
        raise ValueError(f"spin_mixture must be one of {SPIN_MIXTURE}, got {spin_mixture!r}")
    if sidespin not in SIDESPIN:
        raise ValueError(f"sidespin must be one of {SIDESPIN}, got {sidespin!r}")
    if after_bounce not in AFTER_BOUNCE:
        raise ValueError(f"after_bounce must be one of {AFTER_BOUNCE}, got {after_bounce!r}")
    if fit_kwargs.get("free") is not None:
        parse_free(fit_kwargs["free"])  # a bad name is an error before the data is looked at
    say = say or (lambda line: None)
    traj = _as_trajectories(data)
    n = len(traj)
    plane = fit_kwargs.get("plane")
    if validate == "auto":
        validate = "kfold" if n < KFOLD_BELOW else "holdout"

    def tuned(res, rows=None):  # chosen on the fitting trajectories `rows` (None: all)
        fitting, fitting_plane = (
            (traj, plane) if rows is None else (traj.select(rows), _held_plane(plane, rows))
        )
        return _tune_result(res, fitting, fitting_plane, say, spin_mixture, sidespin, hit_cov, after_bounce)

    def scored(res, rows, width=0):  # the held-out errors of the starting, fitted and coefficients' files
        held, p = traj.select(rows), _held_plane(plane, rows)
        files = ((res.init_params, res.filter_config0), (res.params, res.filter_config))
        files += ((res.params, res.coefficients_config),)
        runs = [capture_errors(*f, held, p, min_length=width) for f in files]
        pad = ((0, 0), (0, max(0, width - runs[0][0].shape[1])))
        return [np.pad(a, pad, constant_values=np.nan) for a in (runs[0][0], *(e for _, e in runs))]

    if validate == "none":
        res = fit(traj, **fit_kwargs)
        return tuned(res, res.train)
    if validate == "holdout":
        kw = dict(fit_kwargs)
        kw.setdefault("holdout", 0.2)
        if kw["holdout"] <= 0:
            raise ValueError("validate='holdout' needs holdout > 0 (or validate='kfold' / 'none')")
        res = fit(traj, **kw)
        res = tuned(res, res.train)
        say(f"held-out check on {res.holdout.size} trajectories: the starting and the fitted model files")
        lead, e0, e1, e2 = scored(res, res.holdout)
        res.validation = summarise("holdout", lead, e0, e1, res.holdout.size, e2)
        return res
    folds = int(folds)
    if not 2 <= folds <= n:
        raise ValueError(f"folds must be between 2 and the number of trajectories ({n}), got {folds}")
    kw = {k: v for k, v in fit_kwargs.items() if k != "holdout"}
    kw.setdefault("min_width", _fit_width(traj, kw))
    quiet = {k: v for k, v in kw.items() if k != "progress"}
    perm = np.random.default_rng(fit_kwargs.get("seed", 0)).permutation(n)
    pooled = []
    for k, held_rows in enumerate(np.sort(g) for g in np.array_split(perm, folds)):
        train_rows = np.setdiff1d(np.arange(n), held_rows)
        say(f"fold {k + 1}/{folds}: fitting {train_rows.size} trajectories, scoring {held_rows.size}")
        res_k = tuned(fit(traj.select(train_rows), holdout=0.0, **quiet), train_rows)
        pooled.append(scored(res_k, held_rows, traj.t.shape[1]))
    say(f"fitting all {n} trajectories")
    res = tuned(fit(traj, holdout=0.0, **kw))
    lead, e0, e1, e2 = (np.concatenate(a) for a in zip(*pooled))
    res.validation = summarise(f"{folds}-fold", lead, e0, e1, n, e2)
    return res
