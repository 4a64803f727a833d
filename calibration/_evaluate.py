"""Hitting-point prediction error on (held-out) trajectories: what calibration is for.

For each trajectory the reference crossing of the hitting plane is the set's `true_hit` (synthetic) or, for
recorded data, the crossing interpolated linearly between the two captures on either side of the plane (the
paper's rule). Without a plane, each trajectory gets one by the rule of `ppjax evaluate` (`ppjax.plane_rule`:
perpendicular to the table's long axis, facing the travel, through the captured ball 0.15 s after its first
bounce). `capture_errors` scores every capture before the crossing as `ppjax.evaluate_set` does: the 3-D
distance [m] between the predicted and the reference (x, y, z), with the capture's lead.
"""

from __future__ import annotations

import numpy as np

import ppjax


def reference_crossings(traj: ppjax.Trajectories, plane) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) reference crossing (x, y, z, t) and (N,) the index of the last capture before it (-1: none).

    With a finite `true_hit` (synthetic) the reference is the truth; else the first crossing of the captures
    along +n (`ppjax.crossing_from_captures`).
    """
    plane = np.broadcast_to(np.asarray(plane, np.float64), (len(traj), 4))
    plane = plane / np.linalg.norm(plane[:, :3], axis=1, keepdims=True)
    mask = np.asarray(traj.mask, bool)
    cols = np.arange(mask.shape[1])
    last_where = lambda sel: np.where(sel, cols, -1).max(axis=1)  # noqa: E731 (the last column of `sel`, -1)
    out, after, ok, _ = ppjax.crossing_from_captures(traj.t, traj.pos, mask, plane)
    last = np.where(ok, last_where(mask & (cols < after[:, None])), -1)
    if traj.true_hit is not None:
        truth = np.asarray(traj.true_hit, np.float64)
        known = np.all(np.isfinite(truth), axis=1)
        last_true = last_where(mask & (np.asarray(traj.t) < truth[:, 3:4]))
        out = np.where(known[:, None], np.where(last_true[:, None] >= 0, truth, np.nan), out)
        last = np.where(known, last_true, last)
    return out, last


def planes_for(traj: ppjax.Trajectories, params: ppjax.BallParams, plane=None):
    """`(planes (N, 4), reason (N,))`: `plane` (or the set's own) for every trajectory, else the plane
    rule."""
    plane = traj.plane if plane is None else plane
    if plane is not None:
        return np.broadcast_to(np.asarray(plane, np.float64), (len(traj), 4)).copy(), np.full(len(traj), "")
    planes, ok, reason = ppjax.plane_rule(params, traj.t, traj.pos, traj.mask)
    return planes, np.asarray(reason, dtype=str)


def capture_errors(params, config, traj, plane=None, min_length: int = 0, methods=("fused",)):
    """`(lead (N, T), error (N, T) per method)`: the lead [s] and the position error [m] of each of `methods`'
    predictions (`"fused"` `H_bar`, `"unfiltered"` `H_k`) at every capture before the crossing, NaN where the
    capture does not count or any of them has no prediction (the rules of `ppjax.evaluate_set`)."""
    arrays = ppjax.evaluate_set(
        traj, params, plane=plane, config=config, baselines=(), min_length=min_length, chunk=len(traj)
    )["arrays"]
    truth = arrays["truth"][:, None, :3]
    ok = arrays["use"]
    for m in methods:
        ok = ok & arrays["methods"][m][1]
    errors = [np.linalg.norm(arrays["methods"][m][0][..., :3] - truth, axis=-1) for m in methods]
    return (np.where(ok, arrays["lead"], np.nan), *(np.where(ok, e, np.nan) for e in errors))
