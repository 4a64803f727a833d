"""The polynomial baseline (paper ref. [9] style), against which the tracker's predictions are compared.

At each capture, a quadratic in time per axis is fitted to the last `POLY_WINDOW` (20) captures, none from
before the last bounce seen so far (a bounce, `find_bounce_all`, is seen one capture after its local z
minimum); it needs `POLY_MIN` (6) captures. It is extrapolated to the plane; if the parabola reaches the
contact height over the table first, the velocity there goes through the rebound without spin, `(a1 vx, a2 vy,
-e_z vz)` (eq. 5 with w = 0), and the fitted accelerations carry on.
"""

from __future__ import annotations

import numpy as np

from .._data.truth import BOUNCE_TOL, contact_height, find_bounce_all, present_first

__all__ = ["polynomial_baseline"]

POLY_WINDOW = 20  # captures in the polynomial baseline's fit
POLY_MIN = 6  # fewest captures for a fit
POLY_HORIZON = 1.2  # how far ahead the polynomial may extrapolate [s]


def _first_root(a, b, c, lo, hi):
    """Smallest root of `a s^2 + b s + c` in (lo, hi] where the quadratic goes up through zero; NaN if none.

    The roots come from the cancellation-free form `q = -(b + sign(b) sqrt(b^2 - 4ac)) / 2`: `q / a` and `c /
    q`.
    """
    a, b, c = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (a, b, c)))
    disc = b * b - 4 * a * c
    real = disc >= 0
    sq = np.sqrt(np.where(real, disc, 0.0))
    q = -0.5 * (b + np.where(b >= 0, sq, -sq))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(a != 0, q / a, np.nan)
        r2 = np.where(q != 0, c / q, np.nan)
    out = np.full(a.shape, np.nan)
    for r in (np.fmin(r1, r2), np.fmax(r1, r2)):
        rising = 2 * a * r + b > 0
        good = real & np.isfinite(r) & (r > lo) & (r <= hi) & rising & np.isnan(out)
        out = np.where(good, r, out)
    return out


def _first_down_root(a, b, c, hi):
    """Smallest s in (0, hi] where `a s^2 + b s + c` goes down through zero (the ball reaching the table)."""
    return _first_root(-a, -b, -c, 0.0, hi)


def polynomial_baseline(
    params, t, pos, mask, plane, *, window: int = POLY_WINDOW, min_points: int = POLY_MIN
):
    """Quadratic-per-axis extrapolation of the recent captures to the plane (module docstring), at every
    capture.

    **Arguments:** `params` (table geometry, contact height, `a1`, `a2`, `e_z`), `t` (N, T), `pos` (N, T, 3),
    `mask` (N, T), `plane` (4,) or (N, 4).

    **Returns:** `(hit, valid)`: (N, T, 4) predicted x, y, z, t at every capture and (N, T) bool.
    """
    n, length = np.shape(t)
    plane, order, count, tt, pp = present_first(t, pos, mask, plane)
    jj = np.arange(length)
    present = jj[None, :] < count[:, None]

    # Bounces seen so far: a local z minimum near the contact height, known one capture later.
    bounce_at = find_bounce_all(params, pp, present)  # (N, T) bool in present order
    last_bounce = np.where(bounce_at, jj[None, :], -1)
    seen = np.full((n, length), -1)
    seen[:, 1:] = np.maximum.accumulate(last_bounce, axis=1)[:, :-1]  # bounce j is seen at capture j + 1

    # The window of capture k: present captures max(k - window + 1, seen + 1) .. k.
    offs = jj[:window] - (window - 1)  # (W,) -window+1 .. 0
    idx = jj[:, None] + offs[None, :]  # (T, W)
    in_win = (idx[None] >= 0) & (idx[None] > seen[..., None]) & present[..., None]
    idx_c = np.clip(idx, 0, length - 1)
    tw = tt[:, idx_c] - tt[:, :, None]  # (N, T, W) time relative to capture k
    pw = pp[:, idx_c]  # (N, T, W, 3)
    wgt = in_win.astype(np.float64)
    enough = in_win.sum(axis=-1) >= min_points
    # Least squares p(s) = c0 + c1 s + c2 s^2, with s scaled by the window's span for conditioning.
    span = np.where(enough, -np.min(np.where(in_win, tw, 0.0), axis=-1), 1.0)
    span = np.where(span > 0, span, 1.0)
    s = tw / span[..., None]
    design = np.stack([np.ones_like(s), s, s * s], axis=-1) * wgt[..., None]  # (N, T, W, 3)
    ata = np.einsum("ntwi,ntwj->ntij", design, design)
    atb = np.einsum("ntwi,ntwk->ntik", design, pw * wgt[..., None])
    ata = np.where(enough[..., None, None], ata, np.eye(3))
    coef = np.linalg.solve(ata, atb)  # (N, T, 3, 3): rows c0, c1, c2 (scaled), columns axes
    c0 = coef[..., 0, :]
    v0 = coef[..., 1, :] / span[..., None]
    acc = 2 * coef[..., 2, :] / span[..., None] ** 2  # p(s) = c0 + v0 s + acc s^2 / 2

    nrm = plane[:, None, :3]
    d = plane[:, None, 3]
    t_plane = _first_root(
        0.5 * (acc * nrm).sum(-1), (v0 * nrm).sum(-1), (c0 * nrm).sum(-1) - d, 0.0, POLY_HORIZON
    )

    # A bounce ahead: only when no bounce has been seen yet.
    contact = contact_height(params)
    ahead = seen < 0
    t_imp = _first_down_root(0.5 * acc[..., 2], v0[..., 2], c0[..., 2] - contact, POLY_HORIZON)
    p_imp = c0 + v0 * t_imp[..., None] + 0.5 * acc * t_imp[..., None] ** 2
    tx = np.asarray(params.table_x, np.float64)
    ty = np.asarray(params.table_y, np.float64)
    over = (
        (p_imp[..., 0] >= tx[0])
        & (p_imp[..., 0] <= tx[1])
        & (p_imp[..., 1] >= ty[0])
        & (p_imp[..., 1] <= ty[1])
    )
    bounce = ahead & np.isfinite(t_imp) & over & ~(t_plane <= t_imp)
    v_imp = v0 + acc * t_imp[..., None]
    gains = np.array([float(params.a1), float(params.a2), -float(params.e_z)])
    v_after = v_imp * gains
    t_after = _first_root(
        0.5 * (acc * nrm).sum(-1),
        (v_after * nrm).sum(-1),
        (p_imp * nrm).sum(-1) - d,
        0.0,
        POLY_HORIZON - np.where(np.isfinite(t_imp), t_imp, 0.0),
    )
    s_hit = np.where(bounce, t_after, t_plane)
    base = np.where(bounce[..., None], p_imp, c0)
    vel = np.where(bounce[..., None], v_after, v0)
    point = base + vel * s_hit[..., None] + 0.5 * acc * s_hit[..., None] ** 2
    when = tt + np.where(bounce, t_imp + t_after, t_plane)
    hit_c = np.concatenate([point, when[..., None]], axis=-1)
    valid_c = enough & np.isfinite(s_hit) & np.all(np.isfinite(hit_c), axis=-1)
    # After a bounce the ball must stay above the contact height on the way (else it is lost).
    valid_c &= point[..., 2] >= contact - BOUNCE_TOL

    # Back to the input's capture order.
    hit = np.zeros((n, length, 4))
    valid = np.zeros((n, length), bool)
    rows = np.arange(n)[:, None]
    hit[rows, order] = np.where(valid_c[..., None], hit_c, 0.0)
    valid[rows, order] = valid_c & present
    return hit, valid
