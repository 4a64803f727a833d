"""Hitting-point prediction error on (held-out) trajectories: what calibration is for.

For each trajectory the reference crossing of the hitting plane is the set's `true_hit` (synthetic) or, for
recorded data, the crossing interpolated linearly between the two captures on either side of the plane (the
paper's rule). Without a plane, each trajectory gets one by the rule of `ppjax evaluate`
(`ppjax.plane_rule`: perpendicular to the table's long axis, facing the travel, through the captured
ball 0.15 s after its first bounce). `ppjax.track` runs on the captures up to that crossing, and its fused
prediction `H_bar` is scored at two moments:

- `pre_bounce`: at the last capture before the bounce (the prediction relies on the rebound model: the
  calibration of e_z, a_i, b_i shows here). The bounce is the bounce capture of `ppjax evaluate`
  (`ppjax.find_bounce`: a local minimum of the height within 5 cm of the contact height, over the table), on
  the true positions where the set has them (synthetic); the capture before it counts as the last one before
  the bounce.
- `final`: at the last capture before the crossing (little left to predict: a check on the flight model).

Errors are the 3-D distance [m] between the predicted and reference (x, y, z), and |dt| [s].
"""

from __future__ import annotations

import dataclasses

import numpy as np

import ppjax


@dataclasses.dataclass(frozen=True)
class HitErrors:
    """Per-trajectory hitting-point errors (NaN where not scored) and their summary.

    - `pos_pre`, `t_pre`: (N,) 3-D position error [m] and |time error| [s] at the last capture before the
      bounce.
    - `pos_final`, `t_final`: (N,) the same at the last capture before the crossing.
    - `reason`: (N,) `""` where scored, else why not (no crossing in the captures, no bounce before it, no
      valid prediction).
    """

    pos_pre: np.ndarray
    t_pre: np.ndarray
    pos_final: np.ndarray
    t_final: np.ndarray
    reason: np.ndarray

    def summary(self, mask=None) -> dict:
        """Medians and 90th percentiles over the scored trajectories (or those in `mask`)."""
        out = {}
        for key in ("pos_pre", "t_pre", "pos_final", "t_final"):
            v = getattr(self, key)
            ok = np.isfinite(v) if mask is None else (np.isfinite(v) & mask)
            out[key] = {
                "n": int(ok.sum()),
                "median": float(np.median(v[ok])) if ok.any() else float("nan"),
                "p90": float(np.percentile(v[ok], 90)) if ok.any() else float("nan"),
                "mean": float(np.mean(v[ok])) if ok.any() else float("nan"),
            }
        return out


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


def planes_for(traj: ppjax.Trajectories, params: ppjax.BallParams, plane=None):
    """`(planes (N, 4), reason (N,))`: `plane` (or the set's own) for every trajectory, else the plane
    rule."""
    plane = traj.plane if plane is None else plane
    if plane is not None:
        return np.broadcast_to(np.asarray(plane, np.float64), (len(traj), 4)).copy(), np.full(len(traj), "")
    planes, ok, reason = ppjax.plane_rule(params, traj.t, traj.pos, traj.mask)
    return planes, np.asarray(reason, dtype=str)


def hit_errors(
    params: ppjax.BallParams,
    traj: ppjax.Trajectories,
    plane=None,
    *,
    config: ppjax.FilterConfig | None = None,
    spin=None,
) -> HitErrors:
    """Score `ppjax.track`'s fused prediction against the reference crossings (see the module docstring).

    **Arguments:** `params` (the coefficients under test; its table geometry also places the rule's planes),
    `traj`, `plane` ((4,) or (N, 4); default the set's own, else the plane rule), `config` (default
    `FilterConfig()`), `spin` ((N, 3) spin for the tracker: its prior, or its value with `spin_mode="fixed"`).
    """
    config = ppjax.FilterConfig() if config is None else config
    plane, plane_reason = planes_for(traj, params, plane)
    ref, last = reference_crossings(traj, plane)
    last = np.where(plane_reason == "", last, -1)
    pre = pre_bounce_index(traj, params, last)
    n = len(traj)
    reason = np.array([""] * n, dtype=object)
    reason[last < 0] = "no crossing in the captures"
    reason[plane_reason != ""] = plane_reason[plane_reason != ""]
    scored = last >= 0
    pos_pre, t_pre, pos_fin, t_fin = (np.full(n, np.nan) for _ in range(4))
    if scored.any():
        rows = np.flatnonzero(scored)
        width = int(last[rows].max()) + 1
        mask = traj.mask[rows, :width] & (np.arange(width)[None, :] <= last[rows, None])
        plane_arr = np.asarray(plane, np.float64)
        plane_rows = plane_arr[rows] if plane_arr.ndim == 2 else plane_arr
        spin_rows = None if spin is None else np.nan_to_num(np.asarray(spin, np.float64)[rows])
        res = ppjax.track(
            params,
            traj.t[rows, :width],
            traj.pos[rows, :width],
            mask,
            plane_rows,
            config=config,
            spin=spin_rows,
        )
        hit = np.asarray(res.steps.hit)
        valid = np.asarray(res.steps.hit_valid)
        for r, i in enumerate(rows):
            for j, (pos_out, t_out) in ((last[i], (pos_fin, t_fin)), (pre[i], (pos_pre, t_pre))):
                if j >= 0 and valid[r, j]:
                    pos_out[i] = np.linalg.norm(hit[r, j, :3] - ref[i, :3])
                    t_out[i] = abs(hit[r, j, 3] - ref[i, 3])
            if not np.isfinite(pos_fin[i]):
                reason[i] = "no valid prediction"
            elif pre[i] < 0:
                reason[i] = "no bounce before the crossing (final error only)"
    return HitErrors(pos_pre, t_pre, pos_fin, t_fin, reason.astype(str))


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
