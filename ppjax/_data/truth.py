"""Ground truth from the captures: the first crossing of a hitting plane, the first bounce, and the plane rule.

Plain NumPy functions of padded batches (`t` (N, T), `pos` (N, T, 3), `mask` (N, T)), the same for every
trajectory, never tuned per trajectory:

- **The interpolated crossing** (`crossing_from_captures`): real sets have no ground truth; the paper's rule
  ("the captured points at the hitting plane are considered as the ground truth") gives the first pair of
  successive present captures with the ball before and then on or beyond the plane (along +n), linearly
  interpolated to the plane, in position and time. It carries the cameras' noise.
- **A bounce** (`find_bounce`, `find_bounce_all`): a present capture that is a local minimum of z within
  `BOUNCE_TOL` of the contact height `table_height + ball_radius`, over the table (its extent plus
  `BOUNCE_TOL`).
- **A plane for real sets without one** (`plane_rule`): perpendicular to the table's long axis, facing the
  travel along it, through the captured position `PLANE_DELAY` (0.15 s) after the first bounce, interpolated
  between captures.
"""

from __future__ import annotations

import numpy as np

from .._model import physics as _physics

__all__ = ["crossing_from_captures", "find_bounce", "find_bounce_all", "first_up_crossing", "plane_rule"]

PLANE_DELAY = 0.15  # plane rule: the plane is where the ball is this long after its first bounce [s]
BOUNCE_TOL = 0.05  # a bounce is a local z minimum within this of the contact height, over the table [m]
FAR = 1e3  # a plane this far away is never reached (trajectories that are not evaluated for hits)


def present_order(mask: np.ndarray):
    """Per row, the indices of the present captures first (in time order), and their count."""
    order = np.argsort(~mask, axis=1, kind="stable")
    return order, mask.sum(axis=1)


def present_first(t, pos, mask, plane):
    """`(plane, order, count, tt, pp)`: the plane per row (N, 4), `present_order`, and the times (N, T) and
    positions (N, T, 3) in that order, all float64."""
    t, pos, mask = np.asarray(t, np.float64), np.asarray(pos, np.float64), np.asarray(mask, bool)
    plane = np.broadcast_to(np.asarray(plane, np.float64), (t.shape[0], 4))
    order, count = present_order(mask)
    tt = np.take_along_axis(t, order, axis=1)
    pp = np.take_along_axis(pos, order[..., None], axis=1)
    return plane, order, count, tt, pp


def contact_height(params) -> float:
    """`_physics.contact_height` as a number [m]: the ball's centre height at a bounce."""
    return float(np.asarray(_physics.contact_height(params)))


def find_bounce(params, t: np.ndarray, pos: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,) index of the first bounce capture of each trajectory, -1 where none is found.

    A bounce capture is a present capture whose z is lower than the previous present capture's and not higher
    than the next one's, within `BOUNCE_TOL` of the contact height, with x, y over the table (its extent
    widened by `BOUNCE_TOL`).
    """
    mask = np.asarray(mask, bool)
    order, count = present_order(mask)
    pp = np.take_along_axis(np.asarray(pos, np.float64), order[..., None], axis=1)
    present = np.arange(mask.shape[1])[None, :] < count[:, None]
    flags = find_bounce_all(params, pp, present)
    first = np.argmax(flags, axis=1)
    return np.where(flags.any(axis=1), order[np.arange(mask.shape[0]), first], -1)


def find_bounce_all(params, pp, present):
    """(N, T) bool: which captures are bounce captures (see `find_bounce`), for positions `pp` (N, T, 3) whose
    present captures `present` come first, in time order."""
    n, length = present.shape
    z = pp[..., 2]
    lm = np.zeros((n, length), bool)
    if length >= 3:
        lm[:, 1:-1] = (z[:, 1:-1] < z[:, :-2]) & (z[:, 1:-1] <= z[:, 2:])
    lm &= np.roll(present, -1, axis=1) & present
    lm[:, -1] = False
    lm &= np.abs(z - contact_height(params)) <= BOUNCE_TOL
    tx = np.asarray(params.table_x, np.float64)
    ty = np.asarray(params.table_y, np.float64)
    lm &= (pp[..., 0] >= tx[0] - BOUNCE_TOL) & (pp[..., 0] <= tx[1] + BOUNCE_TOL)
    lm &= (pp[..., 1] >= ty[0] - BOUNCE_TOL) & (pp[..., 1] <= ty[1] + BOUNCE_TOL)
    return lm


def long_axis(params) -> np.ndarray:
    tx = np.asarray(params.table_x, np.float64)
    ty = np.asarray(params.table_y, np.float64)
    return np.array([1.0, 0.0, 0.0]) if tx[1] - tx[0] >= ty[1] - ty[0] else np.array([0.0, 1.0, 0.0])


def _interp_at(t_row, p_row, m_row, when):
    """Position at time `when` interpolated between the present captures around it (None if outside)."""
    tt, pp = t_row[m_row], p_row[m_row]
    if tt.size < 2 or when < tt[0] or when > tt[-1]:
        return None
    k = int(np.searchsorted(tt, when, side="left"))
    if tt[k] == when:
        return pp[k]
    f = (when - tt[k - 1]) / (tt[k] - tt[k - 1])
    return pp[k - 1] + f * (pp[k] - pp[k - 1])


def plane_rule(params, t, pos, mask, delay: float = PLANE_DELAY):
    """A hitting plane per trajectory by the documented rule (module docstring).

    **Returns:** `(plane, ok, reason)`: (N, 4) planes (a far, never-reached plane where `ok` is False), (N,)
    bool, and (N,) the reason a plane could not be placed ("" where it could).
    """
    t = np.asarray(t, np.float64)
    pos = np.asarray(pos, np.float64)
    mask = np.asarray(mask, bool)
    n = t.shape[0]
    axis = long_axis(params)
    bounce = find_bounce(params, t, pos, mask)
    planes = np.tile(np.concatenate([axis, [FAR]]), (n, 1))
    ok = np.zeros(n, bool)
    reason = np.full(n, "", dtype=object)
    for i in range(n):
        if bounce[i] < 0:
            reason[i] = "plane rule: no bounce found in the captures"
            continue
        t_b = t[i, bounce[i]]
        target = _interp_at(t[i], pos[i], mask[i], t_b + delay)
        if target is None:
            reason[i] = f"plane rule: the captures end before {delay:g} s after the bounce"
            continue
        travel = float((target - pos[i, bounce[i]]) @ axis)
        if travel == 0:
            reason[i] = "plane rule: no travel along the table's long axis after the bounce"
            continue
        normal = np.sign(travel) * axis
        planes[i] = np.concatenate([normal, [normal @ target]])
        ok[i] = True
    return planes, ok, reason


def first_up_crossing(gap: np.ndarray, present: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per row of `gap` (N, T) (signed distance to a plane at successive samples): whether it goes from < 0 to
    >= 0 between two successive samples (both `present`, if given), and `k` (N,), the first sample on or
    beyond the plane after such a step (0 where none): the crossing lies between samples `k - 1` and `k`."""
    up = (gap[:, :-1] < 0) & (gap[:, 1:] >= 0)
    if present is not None:
        up &= present[:, 1:]
    ok = up.any(axis=1)
    return ok, np.where(ok, np.argmax(up, axis=1) + 1, 0)


def crossing_from_captures(t, pos, mask, plane):
    """The first crossing of the plane along +n, interpolated between the two captures around it.

    **Arguments:** `t` (N, T), `pos` (N, T, 3), `mask` (N, T), `plane` (4,) or (N, 4) with unit normals.

    **Returns:** `(hit, after, ok, reason)`: (N, 4) x, y, z, t of the crossing (NaN where none), (N,) the
    index of the first capture on or beyond the plane (-1 where none), (N,) bool, (N,) the reason where not
    ok.
    """
    n, length = np.shape(t)
    plane, order, count, tt, pp = present_first(t, pos, mask, plane)
    gap = np.einsum("ntk,nk->nt", pp, plane[:, :3]) - plane[:, 3:4]
    ok, k = first_up_crossing(gap, np.arange(length)[None, :] < count[:, None])
    rows = np.arange(n)
    km = np.maximum(k - 1, 0)
    g0, g1 = gap[rows, km], gap[rows, k]
    f = np.where(ok, -g0 / np.where(ok, g1 - g0, 1.0), 0.0)
    point = pp[rows, km] + f[:, None] * (pp[rows, k] - pp[rows, km])
    when = tt[rows, km] + f * (tt[rows, k] - tt[rows, km])
    hit = np.where(ok[:, None], np.concatenate([point, when[:, None]], axis=1), np.nan)
    after = np.where(ok, order[rows, k], -1)
    reason = np.full(n, "", dtype=object)
    reason[~ok & (count < 2)] = "fewer than 2 captures"
    starts_beyond = (count >= 1) & (gap[:, 0] >= 0)
    reason[~ok & (count >= 2) & starts_beyond] = "the captures start on or beyond the plane"
    reason[~ok & (count >= 2) & ~starts_beyond] = "the captures never reach the plane"
    return hit, after, ok, reason
