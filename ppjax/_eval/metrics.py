"""The evaluation's metrics, plain NumPy functions of arrays (each testable on a hand-made example).

- **Lead time** of a prediction: the true crossing time minus the capture's time. Bins of width `LEAD_WIDTH`
  (0.05 s) centred at 0.05, 0.10, ..., 0.50 s (`lead_bins`); every capture of a used trajectory falling in a
  bin counts. `lead_time_stats` takes every method's statistics over the captures of the bin where all
  methods have a valid prediction, and reports each method's coverage (valid / all captures of the bin).
- **Table I** (`table_one`, per trajectory): the standard deviation (ddof 0) of the prediction error in x, y,
  z, t over the given captures where the unfiltered prediction is valid; the fused one on the same captures.
- **Consistency**: `nees` (squared Mahalanobis distance), `hit_nees` (in the plane's coordinates, `hit_axes`), and
  `nees_band` (the fraction inside the two-sided chi-square band, `chi2_quantile`).
- **Spin error** (`spin_errors`) by bins of the true spin magnitude.

Units: metres, seconds, rad/s.
"""

from __future__ import annotations

import math

import numpy as np

from .._model.hitting import plane_axes

__all__ = [
    "LEAD_TIMES",
    "LEAD_WIDTH",
    "chi2_quantile",
    "hit_axes",
    "hit_nees",
    "lead_bins",
    "lead_time_stats",
    "nees",
    "nees_band",
    "spin_errors",
    "table_one",
]

LEAD_TIMES = np.round(0.05 * np.arange(1, 11), 10)  # bin centres [s]
LEAD_WIDTH = 0.05  # [s]
SPIN_EDGES = (0.0, 100.0, 200.0, 400.0, 1000.0)  # spin magnitude bins [rad/s]
SPIN_IMPLAUSIBLE = 1000.0  # labels above this are reported apart [rad/s]
AXES = ("x", "y", "z", "t")


# Chi-square quantiles (no SciPy): the regularised lower incomplete gamma by its series, inverted by bisection.


def _chi2_cdf(x: float, dof: int) -> float:
    if x <= 0:
        return 0.0
    a, y = dof / 2.0, x / 2.0
    term = total = 1.0 / a
    n = 1
    while abs(term) > 1e-17 * abs(total) and n < 10000:
        term *= y / (a + n)
        total += term
        n += 1
    return min(1.0, math.exp(a * math.log(y) - y - math.lgamma(a)) * total)


def chi2_quantile(p: float, dof: int) -> float:
    """The `p` quantile of the chi-square distribution with `dof` degrees of freedom (to ~1e-12 relative)."""
    if not 0 < p < 1:
        raise ValueError(f"p must be in (0, 1), got {p}")
    lo, hi = 0.0, float(dof)
    while _chi2_cdf(hi, dof) < p:
        hi *= 2
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _chi2_cdf(mid, dof) < p else (lo, mid)
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """`e^T C^-1 e` over leading axes; NaN where `C` is singular or not finite."""
    err = np.asarray(err, np.float64)
    cov = np.asarray(cov, np.float64)
    out = np.full(err.shape[:-1], np.nan)
    ok = np.all(np.isfinite(cov), axis=(-1, -2)) & np.all(np.isfinite(err), axis=-1)
    if ok.any():
        c, e = cov[ok], err[ok]
        det_ok = np.linalg.det(c) > 0
        val = np.full(e.shape[0], np.nan)
        if det_ok.any():
            sol = np.linalg.solve(c[det_ok], e[det_ok][..., None])[..., 0]
            val[det_ok] = np.sum(e[det_ok] * sol, axis=-1)
        out[ok] = val
    return out


def nees_band(values: np.ndarray, dof: int, level: float = 0.95) -> dict:
    """How many squared Mahalanobis distances lie inside the two-sided chi-square band of `level`.

    **Returns:** a dict: `n`, the band `[lo, hi]`, the fractions `inside` (ideal `level`), `above` (the
    covariance too small: over-confident), `below` (too large), and the `mean` (ideal `dof`) and `median`.
    """
    values = np.asarray(values, np.float64).ravel()
    values = values[np.isfinite(values)]
    lo = chi2_quantile((1 - level) / 2, dof)
    hi = chi2_quantile((1 + level) / 2, dof)
    n = int(values.size)
    frac = (lambda m: float(m.mean())) if n else (lambda m: None)
    return {
        "dof": dof,
        "level": level,
        "band": [lo, hi],
        "n": n,
        "inside": frac((values >= lo) & (values <= hi)),
        "above": frac(values > hi),
        "below": frac(values < lo),
        "mean": float(values.mean()) if n else None,
        "median": float(np.median(values)) if n else None,
    }


def hit_nees(hit: np.ndarray, cov: np.ndarray, truth: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """NEES (3 dof) of hitting points `hit` (N, T, 4) with covariances `cov` (N, T, 4, 4) against `truth` (N,
    4).

    Both points lie on the plane and the covariance is singular along its normal, so error and covariance are
    taken in the plane's coordinates (two in-plane axes and time).
    """
    return nees(*hit_axes(hit, cov, truth, plane))


def hit_axes(hit: np.ndarray, cov: np.ndarray, truth: np.ndarray, plane: np.ndarray):
    """`(err, c)`: the errors (N, T, 3) of hitting points `hit` (N, T, 4) against `truth` (N, 4) and their
    covariances `cov` (N, T, 4, 4) as (N, T, 3, 3), in the plane's vertical, horizontal and time axes
    (`plane_axes`)."""
    basis = plane_axes(np.broadcast_to(plane, (hit.shape[0], 4))[:, :3], xp=np)[:, None]  # (N, 1, 3, 4)
    err = np.einsum("ntij,ntj->nti", basis, hit - truth[:, None, :])
    return err, basis @ cov @ np.swapaxes(basis, -1, -2)


def table_one(hit_raw, raw_valid, hit, truth, use, min_captures: int = 2):
    """The paper's Table I: per trajectory, the std of the prediction error in x, y, z, t, unfiltered vs
    fused.

    **Arguments:** `hit_raw`, `hit` (N, T, 4) predictions; `raw_valid` (N, T); `truth` (N, 4); `use` (N, T)
    the captures that may count (present, before the crossing, of a used trajectory). Both columns are taken
    over `use & raw_valid`.

    **Returns:** a dict with `n` (N,) captures per row, `unfiltered`, `fused` (N, 4) std [m, s] (NaN for rows
    with fewer than `min_captures`), `rmse_unfiltered`, `rmse_fused`, `bias_fused` (N, 4), and `ok` (N,).
    """
    sel = np.asarray(use, bool) & np.asarray(raw_valid, bool)
    count = sel.sum(axis=1)
    ok = count >= min_captures
    w = sel[..., None].astype(np.float64)
    out = {"n": count, "ok": ok}
    for key, pred in (("unfiltered", hit_raw), ("fused", hit)):
        err = np.where(sel[..., None], np.asarray(pred, np.float64) - truth[:, None, :], 0.0)
        cnt = np.maximum(count, 1)[:, None]
        mean = (err * w).sum(axis=1) / cnt
        var = (((err - mean[:, None, :]) * w) ** 2).sum(axis=1) / cnt
        rms = np.sqrt((err**2 * w).sum(axis=1) / cnt)
        out[key] = np.where(ok[:, None], np.sqrt(var), np.nan)
        out[f"rmse_{key}"] = np.where(ok[:, None], rms, np.nan)
        out[f"bias_{key}"] = np.where(ok[:, None], mean, np.nan)
    return out


def lead_bins(lead: np.ndarray, centres=LEAD_TIMES, width: float = LEAD_WIDTH) -> np.ndarray:
    """(..., B) bool: which bin(s) each lead time falls in, `[c - w/2, c + w/2)`."""
    lead = np.asarray(lead, np.float64)[..., None]
    c = np.asarray(centres, np.float64)
    return (lead >= c - width / 2 - 1e-12) & (lead < c + width / 2 - 1e-12)


def lead_time_stats(lead, use, methods: dict, truth, centres=LEAD_TIMES, width: float = LEAD_WIDTH) -> dict:
    """Error against lead time: per bin, the median and 90th percentile of the position error norm and of the
    absolute time error of every method, over the bin's captures where every method is valid.

    **Arguments:** `lead` (N, T) [s]; `use` (N, T) captures that may count; `methods` name -> `(hit (N, T, 4),
    valid (N, T))`; `truth` (N, 4).

    **Returns:** a dict: `lead_times`, `width`, `n_captures` (per bin), `n_common`, and per method
    `coverage`, `pos_median`, `pos_p90` [m], `time_median`, `time_p90` [s] (lists, None where empty).
    """
    bins = lead_bins(lead, centres, width) & np.asarray(use, bool)[..., None]  # (N, T, B)
    common = np.ones(np.shape(lead), bool)
    errs = {}
    for name, (pred, valid) in methods.items():
        pred = np.asarray(pred, np.float64)
        common &= np.asarray(valid, bool)
        errs[name] = (
            np.linalg.norm(pred[..., :3] - truth[:, None, :3], axis=-1),
            np.abs(pred[..., 3] - truth[:, None, 3]),
        )
    nb = len(centres)
    out = {
        "lead_times": [float(c) for c in centres],
        "width": float(width),
        "n_captures": [int(bins[..., b].sum()) for b in range(nb)],
        "n_common": [int((bins[..., b] & common).sum()) for b in range(nb)],
        "methods": {},
    }

    def q(x, p):
        return float(np.percentile(x, p)) if x.size else None

    for name, (pred, valid) in methods.items():
        pos_err, t_err = errs[name]
        rec = {k: [] for k in ("coverage", "pos_median", "pos_p90", "time_median", "time_p90")}
        for b in range(nb):
            sel = bins[..., b]
            n_all = int(sel.sum())
            rec["coverage"].append(float((sel & valid).sum() / n_all) if n_all else None)
            both = sel & common
            pe, te = pos_err[both], t_err[both]
            rec["pos_median"].append(q(pe, 50))
            rec["pos_p90"].append(q(pe, 90))
            rec["time_median"].append(q(te, 50))
            rec["time_p90"].append(q(te, 90))
        out["methods"][name] = rec
    return out


def spin_errors(est, true, vel, edges=SPIN_EDGES, implausible: float = SPIN_IMPLAUSIBLE) -> dict:
    """Spin error by true spin magnitude bins; labels above `implausible` reported apart.

    **Arguments:** `est`, `true` (M, 3) estimated and known spin [rad/s]; `vel` (M, 3) the ball's velocity
    there (the spin component along it is unobservable from the flight, so the error across it is reported
    too).

    **Returns:** a dict with `bins` (list of dicts: `range`, `n`, `err_median`, `err_p90` [rad/s],
    `rel_median`, `angle_median` [deg], `perp_err_median` [rad/s]), `all` (the plausible ones together) and
    `implausible`.
    """
    est = np.asarray(est, np.float64).reshape(-1, 3)
    true = np.asarray(true, np.float64).reshape(-1, 3)
    vel = np.asarray(vel, np.float64).reshape(-1, 3)
    mag = np.linalg.norm(true, axis=1)
    diff = est - true
    err = np.linalg.norm(diff, axis=1)
    vhat = vel / np.maximum(np.linalg.norm(vel, axis=1, keepdims=True), 1e-12)
    perp = np.linalg.norm(diff - (diff * vhat).sum(1, keepdims=True) * vhat, axis=1)
    cosang = (est * true).sum(1) / np.maximum(np.linalg.norm(est, axis=1) * mag, 1e-12)
    angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))

    def summary(sel, label):
        n = int(sel.sum())
        med = (lambda x: float(np.median(x[sel]))) if n else (lambda x: None)
        return {
            "range": label,
            "n": n,
            "err_median": med(err),
            "err_p90": float(np.percentile(err[sel], 90)) if n else None,
            "rel_median": float(np.median(err[sel] / np.maximum(mag[sel], 1e-9))) if n else None,
            "angle_median": float(np.median(angle[sel & (mag > 0)])) if (sel & (mag > 0)).any() else None,
            "perp_err_median": med(perp),
            "true_mag_median": med(mag),
            "est_mag_median": med(np.linalg.norm(est, axis=1)),
        }

    bins = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        bins.append(summary((mag >= lo) & (mag < hi), [lo, hi]))
    plausible = mag <= implausible
    return {
        "bins": bins,
        "all": summary(plausible & (mag >= edges[0]), [edges[0], implausible]),
        "implausible": summary(mag > implausible, [implausible, None]),
    }


# Table I's summaries over the trajectories `ok`: per axis, dicts x, y, z, t (None where there is none).


def mean4(table, key, ok):
    """The mean of `table[key]` (N, 4) over the rows `ok`, per axis (NaN rows skipped)."""
    rows = table[key][ok]
    if not rows.size:
        return {a: None for a in AXES}
    return {a: float(v) for a, v in zip(AXES, np.nanmean(rows, axis=0))}


def median4(table, key, ok):
    """The median of `table[key]` (N, 4) over the rows `ok`, per axis (NaN rows skipped)."""
    rows = table[key][ok]
    if not rows.size:
        return {a: None for a in AXES}
    return {a: float(v) for a, v in zip(AXES, np.nanmedian(rows, axis=0))}


def fused_smaller(table, ok):
    """Per axis, the fraction of trajectories whose fused std is below the unfiltered one (None for an axis
    that does not vary: the plane's normal)."""
    unf, fus = table["unfiltered"][ok], table["fused"][ok]
    out = {}
    for j, a in enumerate(AXES):
        varies = unf[:, j] > 1e-9
        out[a] = float(np.mean(fus[varies, j] < unf[varies, j])) if varies.any() else None
    return out
