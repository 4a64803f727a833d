"""The whole algorithm (the paper's Fig. 2), one capture at a time: batched `track` and streaming `Tracker`.

Both run the same jitted per-capture step, `_capture_step`; the batched entry points (`track`, and `ekf` in
`_ekf`) `vmap` a `lax.scan` of it over trajectories, the `Tracker` calls it once per capture. So their numbers
agree by construction.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.typing import ArrayLike
from jaxtyping import Array, Bool, Float, Int

from . import _aot
from ._boundary import (
    Batch,
    _check_spin,
    prepare,
    validate_batch,  # noqa: F401 (re-exported: the boundary's checks, for the CLI, loaders and tests)
    validate_model,
    validate_plane,
)
from ._branch import branch_if
from ._config import FilterConfig
from ._hitting import fuse, predict_hit, shape_cov
from ._kalman import initial_state, predict, update, widen_sidespin_prior
from ._model import Model, resolve_model
from ._params import BallParams
from ._rows import pad_rows
from ._spin import rls_update

STATUS_NAMES = ("ok", "too_short", "no_crossing", "diverged")
OK, TOO_SHORT, NO_CROSSING, DIVERGED = range(4)


class _Carry(NamedTuple):
    t: Array  # time of the last capture the filter has reached
    t_seen: Array  # time of the last measured capture (the reset gap is timed from it)
    z_seen: Array  # (3,) its position (an exact repeat of both, a frame delivered twice, is dropped)
    x: Array  # (9,) joint state: position, velocity, spin
    cov: Array  # (9, 9)
    buf_t: Array  # (n_init,) captures waiting for the initialisation
    buf_p: Array  # (n_init, 3)
    count: Array  # captures in the current track, saturating at n_init
    rejects: Array  # gated captures in a row
    h_bar: Array  # (4,) fused hitting point
    c_bar: Array  # (4, 4)
    fused: Array  # a fused prediction exists
    h_prev: Array  # (4,) the last valid prediction H_k (for `FilterConfig.fusion_lag`)
    counts: Array  # (5,) used, rejected, missing, out of order, restarts
    ever_valid: Array
    diverged: Array
    bounced: Array  # the current track has crossed a bounce (`FilterConfig.sidespin_prior_scale`)


class Step(NamedTuple):
    """What the tracker says after one capture (leading axes (N, T) from `track`, none from `Tracker`)."""

    state: Float[Array, "... 6"]  # filtered (or predicted, for a missing capture) x, y, z, vx, vy, vz
    state_cov: Float[Array, "... 6 6"]
    spin: Float[Array, "... 3"]  # spin estimate [rad/s]
    spin_cov: Float[Array, "... 3 3"]
    filtered: Bool[Array, "..."]  # the filter is initialised (state is an estimate)
    accepted: Bool[Array, "..."]  # this capture updated the filter
    nis: Float[Array, "..."]  # innovation's squared Mahalanobis distance (0 where none)
    loglik: Float[Array, "..."]  # innovation log-likelihood (0 where not accepted)
    hit_raw: Float[Array, "... 4"]  # H_k: x, y, z [m], t [s] predicted from this state (0 where not valid)
    hit_raw_cov: Float[Array, "... 4 4"]  # c_h
    hit_raw_valid: Bool[Array, "..."]
    hit: Float[Array, "... 4"]  # fused prediction H_bar
    hit_cov: Float[Array, "... 4 4"]  # C_h
    hit_valid: Bool[Array, "..."]


class TrackResult(NamedTuple):
    """`track`'s output: per capture (`Step` fields, (N, T, ...)), and per trajectory `status` and counts."""

    steps: Step
    status: Int[Array, " N"]  # index into `STATUS_NAMES`
    n_used: Int[Array, " N"]
    n_rejected: Int[Array, " N"]  # by the chi-square gate
    n_missing: Int[Array, " N"]  # present captures without a finite position
    # dropped: older than the last one by at most `reset_gap`, an exact repeat of the last measured one, or its
    # timestamp repeated while initialising
    n_out_of_order: Int[Array, " N"]
    n_restarts: Int[Array, " N"]


def _spin_prior_cov(config: FilterConfig, dtype, xp=jnp) -> Array | np.ndarray:
    """The spin's prior covariance; a fixed spin is taken as known."""
    std = 0.0 if config.spin_mode == "fixed" else config.spin_prior_std
    return std**2 * xp.eye(3, dtype=dtype)


def _init_mode_carry(config: FilterConfig, t0, w0, dtype, xp=jnp) -> _Carry:
    """One filter's carry before its first capture (a spin mixture holds one per mode); `xp=np` builds it on
    the host, from a concrete model (the Tracker's new track: no JAX computation)."""
    zero_i = xp.zeros((), xp.int32)
    false = xp.zeros((), bool)
    off = xp.zeros((6, 3), dtype)
    return _Carry(
        t=xp.asarray(t0, dtype),
        t_seen=xp.asarray(t0, dtype),
        z_seen=xp.zeros(3, dtype),
        x=xp.concatenate([xp.zeros(6, dtype), xp.asarray(w0, dtype)]),
        cov=xp.block([[xp.eye(6, dtype=dtype), off], [off.T, _spin_prior_cov(config, dtype, xp)]]),
        buf_t=xp.zeros(config.n_init, dtype),
        buf_p=xp.zeros((config.n_init, 3), dtype),
        count=zero_i,
        rejects=zero_i,
        h_bar=xp.zeros(4, dtype),
        c_bar=xp.zeros((4, 4), dtype),
        fused=false,
        h_prev=xp.zeros(4, dtype),
        counts=xp.zeros(5, xp.int32),
        ever_valid=false,
        diverged=false,
        bounced=false,
    )


class _MixCarry(NamedTuple):
    """The carry of a Gaussian sum over spin modes (`FilterConfig.spin_prior_mean` of shape (K, 3)): one filter
    per mode, each started from its mode's spin, their weights, and one fusion of the mixture's hitting point."""

    modes: _Carry  # every leaf with a leading axis of K (their fusion fields unused)
    logw: Array  # (K,) log posterior weights, normalised
    fusion: _Carry  # the fused point: h_bar, c_bar, fused, h_prev, ever_valid (the rest unused)


# The vmapped axis of a spin mixture's modes (their steps branch together, as a batch's rows do).
_MODES = "modes"


def _spin_mixture(config: FilterConfig) -> bool:
    """Whether the spin prior is a Gaussian sum (a (K, 3) `spin_prior_mean`, static by its shape); a fixed spin
    is the given one and ignores it."""
    return jnp.ndim(config.spin_prior_mean) == 2 and config.spin_mode != "fixed"


def _log_prior_weights(config: FilterConfig, dtype, xp=jnp) -> Array | np.ndarray:
    w = xp.asarray(config.spin_prior_weight, dtype)
    return xp.log(w) - xp.log(xp.sum(w))


def _init_carry(config: FilterConfig, t0, w0, dtype, xp=jnp) -> _Carry | _MixCarry:
    """The carry before the first capture: one filter's, or a spin mixture's (`xp`: see `_init_mode_carry`)."""
    base = _init_mode_carry(config, t0, w0, dtype, xp)
    if not _spin_mixture(config):
        return base
    k = config.spin_prior_mean.shape[0]
    modes = jax.tree.map(lambda a: xp.broadcast_to(a, (k, *a.shape)), base)
    return _MixCarry(modes, _log_prior_weights(config, dtype, xp), base)


# Beyond these the state is no ball's (a runaway filter): |position| [m], |velocity| [m/s], |spin| [rad/s].
_STATE_BOUNDS = (1e3, 1e3, 1e5)


def _sane(x, cov) -> Bool[Array, ""]:
    """A finite state inside `_STATE_BOUNDS` with a finite covariance: one step of the model from it stays
    finite (even in float32), so neither its values nor their gradients can turn NaN."""
    bound = jnp.repeat(jnp.asarray(_STATE_BOUNDS, x.dtype), 3)
    return jnp.all(jnp.abs(x) <= bound) & jnp.all(jnp.isfinite(cov))


def _capture_step(config, params, plane, w0, with_hit, carry, capture, branch=False):
    """Process one capture `(t, z, present)`: predict, gate, update, spin, restarts, start, hitting point, fusion.

    `branch` (see `step_with_bounce`) skips the bounce's arithmetic with `lax.cond`s where no impact is
    possible: `True` for one trajectory (the `Tracker`), the vmapped axis's name for a batch (`_run_batch`). A
    spin mixture's carry (`_MixCarry`) runs `_mixture_step`."""
    if _spin_mixture(config):
        return _mixture_step(config, params, plane, w0, with_hit, carry, capture, branch)
    t, z, present = capture
    blank = _init_mode_carry(config, 0.0, w0, z.dtype)
    carry, sane = _sanitise(carry, blank)
    a = _filter(config, params, carry, sane, t, z, present, branch)
    s = _restart_and_start(config, params, carry, blank, a, t, z, w0, branch)
    raw = _raw_hit(config, params, plane, w0, a, s, with_hit, branch)
    if with_hit:
        fused_hit = _fuse_step(config, plane, carry, s.fresh, raw)
        reported = (
            _reported_cov(config, plane, raw[0], s.t_new, raw[1]),
            _reported_cov(config, plane, fused_hit[0], s.t_new, fused_hit[1]),
        )
    else:  # Part A alone (`ekf`): no hitting point, nothing to report
        fused_hit = (carry.h_bar, carry.c_bar, carry.fused, carry.h_prev)
        reported = (raw[1], carry.c_bar)
    return _outputs(carry, a, s, t, present, raw, fused_hit, reported)


def _raw_hit(config, params, plane, w0, a: "_Filtered", s: "_Started", with_hit, branch):
    """Part B from the state after this capture: `(H_k, c_h, valid)` (zeros, not valid, without the hit and
    where the capture gives no prediction). Until the track has crossed a bounce, from the state under the
    wider sidespin prior of `FilterConfig.sidespin_prior_scale` (`widen_sidespin_prior`): after it, the filter
    has seen what the sidespin did at the bounce."""
    dtype = s.x.dtype
    none = (jnp.zeros(4, dtype), jnp.zeros((4, 4), dtype), jnp.zeros((), bool))
    if not with_hit:
        return none

    def predict():
        x, cov = s.x, s.cov
        if config.spin_mode != "fixed":  # a fixed spin is known: no prior to widen
            # The sidespin's prior mean in the world frame: the travel frame's sidespin axis is z (a given spin:
            # its own, as `initial_state` takes it).
            mean_z = jnp.where(jnp.all(w0 == 0), config.spin_prior_mean[1], w0[2]).astype(dtype)
            wide_x, wide_cov = widen_sidespin_prior(config, x, cov, mean_z)
            x, cov = jnp.where(s.bounced, x, wide_x), jnp.where(s.bounced, cov, wide_cov)
        return predict_hit(config, params, plane, x, cov, s.t_new, branch=branch)

    # Only a capture the filter used (or started from) gives a prediction; for any other, none (zeros), and
    # Part B is skipped where the step branches (one ball, or a block of balls none of which needs it).
    wanted = s.tracking & (a.accepted | s.start)
    hit_raw, c_h, valid = branch_if(branch, wanted, predict, lambda: none)
    return jnp.where(wanted, hit_raw, 0.0), jnp.where(wanted, c_h, 0.0), valid & wanted


def _fuse_step(config, plane, carry: _Carry, fresh, raw):
    """Eq. 15 with the new prediction `raw`; `fresh`: a new track, the fusion starts over."""
    hit_raw, c_h, valid = raw
    h_bar, c_bar, fused = fuse(
        config.fusion_forget,
        plane,
        jnp.where(fresh, 0.0, carry.h_bar),
        jnp.where(fresh, 0.0, carry.c_bar),
        carry.fused & ~fresh,
        hit_raw,
        c_h,
        valid,
        h_prev=carry.h_prev,
        lag=config.fusion_lag,
    )
    return h_bar, c_bar, fused, jnp.where(valid, hit_raw, carry.h_prev)


def _mixture_step(config, params, plane, w0, with_hit, carry: _MixCarry, capture, branch):
    """`_capture_step` for a Gaussian sum over spin modes (a multiple-model filter).

    Each mode runs the one-filter step from its own spin prior (`spin_prior_mean[k]`, with `spin_prior_std`),
    vmapped; its weight is the prior weight times the likelihood of the captures it used (each innovation's
    Gaussian density, capped at the gate, so a capture one mode gates counts against it by as much as the gate
    allows), and a mode's restart puts it back at its prior weight. What the step reports is the mixture's:
    the weighted mean and covariance (the spread of the modes included) of the state, the spin and the
    hitting point, and the fusion (eq. 15) of the mixture's hitting point; the gate's verdict, the NIS and the
    counts are those of the heaviest mode."""
    t, z, present = capture
    mode_branch = False if branch is False else (_MODES if branch is True else (branch, _MODES))

    def one_mode(mean, c: _Carry):
        cfg = eqx.tree_at(lambda k: k.spin_prior_mean, config, mean)
        blank = _init_mode_carry(cfg, 0.0, w0, z.dtype)
        c, sane = _sanitise(c, blank)
        a = _filter(cfg, params, c, sane, t, z, present, mode_branch)
        s = _restart_and_start(cfg, params, c, blank, a, t, z, w0, mode_branch)
        raw = _raw_hit(cfg, params, plane, w0, a, s, with_hit, mode_branch)
        new, out = _outputs(
            c, a, s, t, present, raw, (c.h_bar, c.c_bar, c.fused, c.h_prev), (raw[1], c.c_bar)
        )
        return new, out, s.fresh, a.evidence, s.t_new

    modes, outs, fresh, evidence, t_new = jax.vmap(one_mode, axis_name=_MODES)(
        config.spin_prior_mean, carry.modes
    )
    logw = jnp.where(fresh, _log_prior_weights(config, z.dtype), carry.logw + evidence)
    logw = logw - jax.nn.logsumexp(logw)
    w = jnp.exp(logw)
    filtered = jnp.any(outs.filtered)
    state, state_cov = _moments(w, outs.state, outs.state_cov, outs.filtered)
    spin, spin_cov = _moments(w, outs.spin, outs.spin_cov, outs.filtered)
    hit_raw, c_h = _moments(w, outs.hit_raw, outs.hit_raw_cov, outs.hit_raw_valid)
    raw = (hit_raw, c_h, jnp.any(outs.hit_raw_valid))
    f = carry.fusion
    t_now = jnp.max(t_new)
    if with_hit:
        h_bar, c_bar, fused, h_prev = _fuse_step(config, plane, f, jnp.any(fresh), raw)
        reported = (
            _reported_cov(config, plane, hit_raw, t_now, c_h),
            _reported_cov(config, plane, h_bar, t_now, c_bar),
        )
    else:
        (h_bar, c_bar, fused, h_prev) = (f.h_bar, f.c_bar, f.fused, f.h_prev)
        reported = (c_h, c_bar)
    best = jnp.argmax(logw)
    dtype = z.dtype
    loglik = jnp.where(jnp.any(outs.accepted), jax.nn.logsumexp(carry.logw + evidence), 0.0)
    out = Step(
        state=jnp.where(filtered, state, jnp.zeros(6, dtype)),
        state_cov=jnp.where(filtered, state_cov, jnp.eye(6, dtype=dtype)),
        spin=spin,
        spin_cov=spin_cov,
        filtered=filtered,
        accepted=outs.accepted[best],
        nis=outs.nis[best],
        loglik=loglik,
        hit_raw=hit_raw,
        hit_raw_cov=reported[0],
        hit_raw_valid=raw[2],
        hit=h_bar,
        hit_cov=reported[1],
        hit_valid=fused,
    )
    fusion = f._replace(
        h_bar=h_bar, c_bar=c_bar, fused=fused, h_prev=h_prev, ever_valid=f.ever_valid | raw[2]
    )
    return _MixCarry(modes, logw, fusion), out


def _moments(w, means, covs, mask):
    """The mean and covariance of a Gaussian sum over the modes where `mask` (all of them where none is), with
    weights `w` renormalised over those."""
    w = jnp.where(jnp.any(mask), jnp.where(mask, w, 0.0), w)
    w = w / jnp.sum(w)
    mean = jnp.einsum("k,k...->...", w, means)
    d = means - mean[None]
    cov = jnp.einsum("k,kij->ij", w, covs + d[:, :, None] * d[:, None, :])
    return mean, cov


# The exponent of the covariance's growth stays within +-this (float32 keeps the factor finite).
_GROWTH_CAP = 30.0


def _reported_cov(config: FilterConfig, plane, hit, t, cov) -> Array:
    """The hit covariance `cov` as reported: shaped by `hit_cov_shape` (`shape_cov`) and times
    `exp(hit_cov_growth * tau)`, `tau` the time to go in [0, horizon] (see `FilterConfig`); the fusion keeps
    its own."""
    tau = jnp.clip(hit[3] - t, 0.0, config.horizon)
    growth = jnp.exp(jnp.clip(config.hit_cov_growth * tau, -_GROWTH_CAP, _GROWTH_CAP))
    return growth * shape_cov(plane, config.hit_cov_shape.astype(cov.dtype), cov)


def _sanitise(carry: _Carry, blank: _Carry):
    """A runaway state (possible only without a gate) replaced before any arithmetic touches it (it ends the
    track: its values would be discarded anyway, but their NaN would reach the gradients as 0 * inf)."""
    sane = _sane(carry.x, carry.cov)
    carry = carry._replace(x=jnp.where(sane, carry.x, blank.x), cov=jnp.where(sane, carry.cov, blank.cov))
    return carry, sane


class _Filtered(NamedTuple):
    """Part A's result for one capture (`_filter`)."""

    x: Array
    cov: Array
    measured: Array  # a present capture with a finite position and time
    tracking: Array  # the filter was running before this capture
    runaway: Array
    in_order: Array
    since_seen: Array  # more than `reset_gap` from the last measured capture, either way
    advance: Array  # the filter predicts to this capture
    use: Array  # ... and updates with it
    accepted: Array
    rejected: Array
    nis: Array
    loglik: Array
    evidence: Array  # the innovation's log-likelihood, capped at the gate (`update`)
    bounced: Array  # the prediction to this capture crossed a bounce


def _filter(config, params, carry: _Carry, sane, t, z, present, branch) -> _Filtered:
    """Part A: predict to `t` (a present capture without a position too: pure predict), update, spin.

    An absent (masked) capture's timestamp means nothing: the filter stays where it is. No pure predict reaches
    past `reset_gap` from the last measured capture: that track is over (the next measured capture restarts it),
    and one RK4 step over a long gap would blow its covariance up to non-positive-definite."""
    measured = present & jnp.all(jnp.isfinite(z)) & jnp.isfinite(t)
    tracking = carry.count >= config.n_init
    runaway = tracking & ~sane
    dt = jnp.where(jnp.isfinite(t), t - carry.t, 0.0)
    in_order = (dt >= 0) | (carry.count == 0)
    # Back as well as forward: a capture from more than `reset_gap` before the last measured one is no late frame
    # of this ball but a clock that jumped back (a smaller step back is a late frame, dropped as out of order).
    since_seen = jnp.abs(t - carry.t_seen) > config.reset_gap
    # A frame delivered twice is dropped: a second update with the same measurement would count it twice.
    repeat = (carry.count > 0) & (t == carry.t_seen) & jnp.all(z == carry.z_seen)
    advance = tracking & in_order & jnp.isfinite(t) & present & ~since_seen & ~runaway & ~repeat
    dt_go = jnp.where(advance, dt, 0.0)
    x, cov, bounced = predict(config, params, carry.x, carry.cov, dt_go, branch=branch)
    use = advance & measured
    x, cov, accepted, nis, loglik, dv_cov, evidence = update(config, x, cov, z, use, branch=branch)
    # Spin by RLS on the filtered velocities; across a bounce the prediction has already mapped the spin and its
    # covariance through the rebound (eq. 6), and the regression skips that interval.
    if config.spin_mode == "rls":
        w, w_cov = rls_update(
            params, x[6:], cov[6:, 6:], carry.x[3:6], x[3:6], dv_cov, dt_go, accepted & ~bounced
        )
        x = x.at[6:].set(w)
        cov = cov.at[6:, 6:].set(w_cov)
    return _Filtered(
        x,
        cov,
        measured,
        tracking,
        runaway,
        in_order,
        since_seen,
        advance,
        use,
        accepted,
        use & ~accepted,
        nis,
        loglik,
        evidence,
        bounced,
    )


class _Started(NamedTuple):
    """The track's state after restarts and the initialisation (`_restart_and_start`)."""

    x: Array
    cov: Array
    restart: Array
    broken: Array  # the filter left `_STATE_BOUNDS`
    fresh: Array  # this capture ends the previous track, or none was running
    buffer: Array  # the capture went into the initialisation buffer
    buf_t: Array
    buf_p: Array
    count: Array
    start: Array  # the filter starts at this capture
    rejects: Array
    tracking: Array  # the filter runs after this capture
    t_new: Array
    bounced: Array  # the track running after this capture has crossed a bounce
    z_seen: Array  # the position of the last measured capture, this one where used or buffered


def _restart_and_start(config, params, carry: _Carry, blank: _Carry, a: _Filtered, t, z, w0, branch):
    """Restarts (a long gap, too many rejections in a row, a non-finite filter), then the buffer of captures
    until the least-squares initialisation, which starts the filter."""
    n_init = config.n_init
    # A long gap from the last measured capture ends the track (or a half-filled initialisation), and so does a
    # clock that jumped back by more than `reset_gap`: this capture starts the next one, and the fusion starts
    # over (no hit of the old clock stays valid). Missing captures in between do not hide the gap.
    gap = a.measured & (carry.count > 0) & a.since_seen
    rejects = jnp.where(a.accepted, 0, carry.rejects + a.rejected.astype(jnp.int32))
    broken = a.runaway | (a.tracking & ~_sane(a.x, a.cov))
    restart = gap | a.runaway | (a.measured & a.tracking & ((rejects >= config.max_rejects) | broken))

    fresh = restart | (carry.count == 0)
    x = jnp.where(fresh, blank.x, a.x)  # nothing of an ended track is carried while the next one starts
    cov = jnp.where(fresh, blank.cov, a.cov)
    count = jnp.where(fresh, 0, carry.count)
    last_t = jnp.where(count > 0, carry.buf_t[jnp.maximum(count - 1, 0)], -jnp.inf)
    buffer = a.measured & (fresh | (~a.tracking & (t > last_t)))
    slot = jnp.minimum(count, n_init - 1)
    buf_t = jnp.where(buffer, carry.buf_t.at[slot].set(t), carry.buf_t)
    buf_p = jnp.where(buffer, carry.buf_p.at[slot].set(z), carry.buf_p)
    count = count + buffer.astype(jnp.int32)
    start = buffer & (count == n_init)
    # Used at a track's start only: a branch skips it on the other captures (a batch: where no ball starts).
    x0, cov0 = branch_if(
        branch,
        start,
        lambda: initial_state(config, params, buf_t, buf_p, w0, _spin_prior_cov(config, z.dtype)),
        lambda: (x, cov),
    )
    x = jnp.where(start, x0, x)  # a new track starts from the prior (or fixed) spin
    cov = jnp.where(start, cov0, cov)
    rejects = jnp.where(fresh, 0, rejects)
    t_new = jnp.where(a.advance | buffer, t, carry.t)
    bounced = ~fresh & ~start & (carry.bounced | a.bounced)
    z_seen = jnp.where(a.use | buffer, z, carry.z_seen)
    return _Started(
        x,
        cov,
        restart,
        broken,
        fresh,
        buffer,
        buf_t,
        buf_p,
        count,
        start,
        rejects,
        count >= n_init,
        t_new,
        bounced,
        z_seen,
    )


def _outputs(carry: _Carry, a: _Filtered, s: _Started, t, present, raw, fused_hit, reported):
    """The next carry and this capture's `Step`, whose hit covariances are `reported` (`_reported_cov` of the
    prediction's and the fused point's; the carry keeps the fusion's own)."""
    hit_raw, c_h, valid = raw
    h_bar, c_bar, fused, h_prev = fused_hit
    dtype = s.x.dtype
    # A measured capture is used (or rejected) by the update, buffered for a start, or dropped: older than the
    # last one, an exact repeat of the last measured one, or a repeated timestamp while the filter initialises.
    dropped = a.measured & ~a.use & ~s.buffer
    counts = carry.counts + jnp.stack(
        [a.accepted | s.start, a.rejected, present & ~a.measured, dropped, s.restart]
    ).astype(jnp.int32)
    new = _Carry(
        t=s.t_new,
        t_seen=jnp.where(a.use | s.buffer, t, carry.t_seen),
        z_seen=s.z_seen,
        x=s.x,
        cov=s.cov,
        buf_t=s.buf_t,
        buf_p=s.buf_p,
        count=s.count,
        rejects=s.rejects,
        h_bar=h_bar,
        c_bar=c_bar,
        fused=fused,
        h_prev=h_prev,
        counts=counts,
        ever_valid=carry.ever_valid | valid,
        diverged=carry.diverged | s.broken,
        bounced=s.bounced,
    )
    out = Step(
        state=jnp.where(s.tracking, s.x[:6], jnp.zeros(6, dtype)),
        state_cov=jnp.where(s.tracking, s.cov[:6, :6], jnp.eye(6, dtype=dtype)),
        spin=s.x[6:],
        spin_cov=s.cov[6:, 6:],
        filtered=s.tracking,
        accepted=a.accepted | s.start,
        nis=jnp.where(a.use, a.nis, 0.0),
        loglik=a.loglik,
        hit_raw=hit_raw,
        hit_raw_cov=reported[0],
        hit_raw_valid=valid,
        hit=h_bar,
        hit_cov=reported[1],
        hit_valid=fused,
    )
    return new, out


def _final(carry: _Carry | _MixCarry) -> _Carry:
    """The carry the status and counts come from: a mixture's heaviest mode, with the mixture's crossing."""
    if not isinstance(carry, _MixCarry):
        return carry
    best = jnp.argmax(carry.logw)
    mode = jax.tree.map(lambda a: a[best], carry.modes)
    return mode._replace(ever_valid=carry.fusion.ever_valid)


def _status(carry: _Carry | _MixCarry) -> Int[Array, ""]:
    carry = _final(carry)
    started = carry.counts[0] > 0
    status = jnp.where(carry.ever_valid, OK, NO_CROSSING)
    status = jnp.where(carry.diverged & ~carry.ever_valid, DIVERGED, status)
    return jnp.where(started, status, TOO_SHORT).astype(jnp.int32)


# Trajectories filtered together in one vmapped scan: a larger batch runs block after block, so that the scan's
# carry and per-step temporaries stay in cache. Part A alone (`ekf`) has a smaller step, so smaller blocks.
# Measured (Intel Xeon, 2 cores, 4,096 x 200 float64): `ekf` 218k updates/s in blocks of 1,024, 309k in blocks
# of 128; `track` 50k captures/s in blocks of 1,024, 43k in blocks of 128 (the same order with the per-block
# branch below: 340k at 128-256 for `ekf`, 56k at 1,024 for `track`).
BLOCK_ROWS = {"track": 1024, "ekf": 128}

# The name of the vmapped batch axis: a block's steps branch on all of its balls at once (`step_with_bounce`'s
# `branch`).
_ROWS = "rows"

# The per-capture outputs `ekf` returns: the scan does not store the others.
_EKF_FIELDS = ("state", "state_cov", "spin", "filtered", "accepted", "loglik")


def _run_batch_impl(config, params, plane, spin0, t, pos, mask, with_hit, block: int | None = None):
    """Every trajectory's `(Step per capture, status, counts)`, in blocks of at most `block` trajectories
    (default `BLOCK_ROWS`). Without the hitting point, only the `_EKF_FIELDS` of `Step` (the rest `None`)."""
    block = BLOCK_ROWS["track" if with_hit else "ekf"] if block is None else block
    unused = {} if with_hit else {f: None for f in Step._fields if f not in _EKF_FIELDS}

    def one(plane, w0, t, pos, mask):
        carry = _init_carry(config, 0.0, w0, pos.dtype)

        def step(c, cap):
            c, out = _capture_step(config, params, plane, w0, with_hit, c, cap, branch=_ROWS)
            return c, out._replace(**unused)

        carry, out = lax.scan(step, carry, (t, pos, mask))
        return out, _status(carry), _final(carry).counts

    rows = (plane, spin0, t, pos, mask)
    n = t.shape[0]
    if n <= block:
        return jax.vmap(one, axis_name=_ROWS)(*rows)
    # Equal blocks of at most `block` rows, padded by fewer rows than there are blocks (none when they divide the
    # batch: then no copy of the result is made to cut them off). Padding rows repeat the last row.
    n_blocks = -(-n // block)
    block = -(-n // n_blocks)
    pad = lambda a: pad_rows(a, n_blocks * block, xp=jnp)
    blocks = jax.tree.map(lambda a: pad(a).reshape(n_blocks, block, *a.shape[1:]), rows)
    out = lax.map(lambda r: jax.vmap(one, axis_name=_ROWS)(*r), blocks)
    return jax.tree.map(lambda a: a.reshape(n_blocks * block, *a.shape[2:])[:n], out)


_run_batch = eqx.filter_jit(_run_batch_impl)
_STORED_BATCH: dict = {}  # `_stored_batch`'s programs of this process


def _stored_batch(config, params, plane, spin0, t, pos, mask):
    """`_run_batch(..., with_hit=True)` on concrete arrays, compiled ahead of time; where the persistent
    compilation cache is on, the compiled program is kept whole on disk (`_aot`), so a new process with the
    same shapes loads it without tracing. The same function, so the same numbers as `_run_batch`, which it
    is where the cache is off (one compile shared with `track`)."""
    if _aot.cache_folder() is None:
        return _run_batch(config, params, plane, spin0, t, pos, mask, True)
    arrays, static = eqx.partition((config, params), eqx.is_array)
    model_leaves, model_tree = jax.tree.flatten(arrays)
    # Plain arrays in, no module: the stored program's argument tree must unpickle in another process.
    args = (model_leaves, plane, spin0, t, pos, mask)
    leaves = jax.tree.leaves(args)
    avals = tuple((np.shape(a), np.dtype(a.dtype).name, bool(getattr(a, "weak_type", False))) for a in leaves)
    key = (repr(static), str(model_tree), avals)
    fn = _STORED_BATCH.get(key)
    if fn is None:
        stored = _aot.load("track", key)
        if stored is not None:
            fn = stored[0]["run"]
        else:

            def run_batch(model_leaves, plane, spin0, t, pos, mask):
                config, params = eqx.combine(jax.tree.unflatten(model_tree, model_leaves), static)
                return _run_batch_impl(config, params, plane, spin0, t, pos, mask, True)

            fn = _aot.compile_and_save("track", key, {"run": jax.jit(run_batch).lower(*args)}, None)["run"]
        _STORED_BATCH[key] = fn
    return fn(*args)


def _on_input_clock(out: Step, t0, xp=jnp) -> Step:
    """Hit times moved from each trajectory's own clock back to the input's (`t0` (N,), `Batch.t0`), in the
    wider of the two dtypes: float32 spacing at a Unix time of 1.7e9 s is 128 s. `xp=np` for results on the
    host (`sharded_track`)."""

    def move(h, valid):
        h = xp.asarray(h, xp.result_type(h.dtype, t0.dtype))
        shift = xp.where(valid, xp.asarray(t0, h.dtype)[:, None], 0.0)
        return xp.concatenate([h[..., :3], h[..., 3:] + shift[..., None]], axis=-1)

    return out._replace(hit_raw=move(out.hit_raw, out.hit_raw_valid), hit=move(out.hit, out.hit_valid))


def _result(out: Step, status, counts) -> TrackResult:
    return TrackResult(
        steps=out,
        status=status,
        n_used=counts[:, 0],
        n_rejected=counts[:, 1],
        n_missing=counts[:, 2],
        n_out_of_order=counts[:, 3],
        n_restarts=counts[:, 4],
    )


def _core_args(params: BallParams, config: FilterConfig, batch: Batch) -> tuple:
    """`_run_batch`'s leading arguments from a prepared batch, the model cast to the batch's dtype."""
    model = (config.astype(batch.pos.dtype), params.astype(batch.pos.dtype))
    return (*model, batch.plane, batch.spin, batch.t, batch.pos, batch.mask)


def track_prepared(
    model: Model | BallParams, batch: Batch, *, config: FilterConfig | None = None
) -> TrackResult:
    """`track`'s computation on a prepared batch: the pure core, a JAX function of arrays and modules.

    It works the same under `jax.jit`, `jax.grad`, `jax.jacfwd`/`jacrev` and `jax.vmap`, with respect to the
    model's leaves (`params`, `config`'s noise levels) and `batch.pos` (the captures); what to differentiate
    when fitting to the hitting point. `batch` comes from `prepare` (concrete data, validated once, outside the
    transformation). Hitting times come back in the input's clock (`batch.t0` added back), as from `track`.
    """
    params, config = resolve_model(model, config)
    out, status, counts = _run_batch(*_core_args(params, config, batch), True)
    return _result(_on_input_clock(out, batch.t0), status, counts)


def track(
    model: Model | BallParams,
    t: ArrayLike,  # (N, T) capture times [s]
    pos: ArrayLike,  # (N, T, 3) captured positions [m]
    mask: ArrayLike | None = None,  # (N, T) bool
    plane: ArrayLike | None = None,  # (4,) or (N, 4)
    *,
    config: FilterConfig | None = None,
    spin: ArrayLike | None = None,  # (3,) or (N, 3) [rad/s]
) -> TrackResult:
    """Run the whole algorithm over a batch of trajectories: EKF, spin, hitting point and its fusion.

    **Arguments:**

    - `model`: a `Model` (`load_model`), or its `BallParams` alone (then `config` gives the filter settings,
      default `FilterConfig()`).
    - `t`: (N, T) capture times [s], ascending within a trajectory (any clock; each trajectory is processed on its
      own clock from its first capture, and hitting times come back in the input's clock).
    - `pos`: (N, T, 3) captured positions [m]; NaN/inf entries count as missing captures. Its dtype sets the
      computation's dtype.
    - `mask`: (N, T) bool, True where a capture exists (padding False). Default: all True.
    - `plane`: (4,) or (N, 4) hitting plane `nx, ny, nz, d` (n.p = d, crossed along +n).
    - `config`: a `FilterConfig`, with `BallParams` only (a `Model` holds its own).
    - `spin`: (3,) or (N, 3) a measured spin [rad/s]: each shot's prior mean (`"rls"`, `"state"`) or the value
      used (`"fixed"`); a zero row means none known: the model's `spin_prior_mean` (see `measured_spin`).

    **Returns:** a `TrackResult` of JAX arrays: every input row gets an output row, with its `status` (see
    `STATUS_NAMES`); hitting times in float64 when x64 is on (with it off JAX has no float64: for a clock far
    from 0, such as Unix time, subtract an origin first). One compile per batch shape, dtype and config.

    `track` is `prepare` (the checks, each trajectory on its own clock) then `track_prepared` (the pure core):
    under `jax.jit`/`jax.grad` it computes the same, but traced inputs' values are not checked; to
    differentiate, prepare the data once and transform `track_prepared`.
    """
    if plane is None:
        raise ValueError("track needs a hitting plane (nx, ny, nz, d)")
    params, config = resolve_model(model, config)
    validate_model(params, config)
    return track_prepared(params, prepare(t, pos, mask, plane, spin=spin), config=config)


def track_concrete(
    model: Model | BallParams, t, pos, mask=None, plane=None, *, config: FilterConfig | None = None, spin=None
) -> TrackResult:
    """`track` for concrete (NumPy) inputs only, as the command line runs it: the same results, from a
    program compiled ahead of time and, where the persistent compilation cache is on, loaded from disk in a
    new process (no tracing). Not for use under `jit`/`grad`/`vmap`: use `track` there."""
    if plane is None:
        raise ValueError("track needs a hitting plane (nx, ny, nz, d)")
    params, config = resolve_model(model, config)
    validate_model(params, config)
    batch = prepare(t, pos, mask, plane, spin=spin)
    out, status, counts = _stored_batch(*_core_args(params, config, batch))
    return _result(_on_input_clock(out, batch.t0, np), status, counts)


class Prediction(NamedTuple):
    """What `Tracker.update` returns: the fused hitting point and the filter's view of the ball."""

    # fused x, y, z [m], t [s] (the input's clock): float64 NumPy, whatever the dtype
    hit: Float[np.ndarray, "4"]
    hit_cov: Float[np.ndarray, "4 4"]
    valid: Bool[np.ndarray, ""]
    step: Step  # everything else about this capture (hit times in the tracker's own clock)


class _Flat:
    """A pytree of arrays as one vector of `dtype` and back (shapes and dtypes from an example or `eval_shape`).

    The Tracker's jitted step takes and returns a few such vectors instead of ~80 arrays: JAX's dispatch costs
    something per argument and result, which for the whole tree would cost as much as the step itself.
    """

    def __init__(self, example, dtype):
        leaves, self.treedef = jax.tree.flatten(example)
        self.dtype = dtype
        self._fields = []  # (start, stop, shape, dtype to cast to or None)
        start = 0
        for leaf in leaves:
            stop = start + math.prod(leaf.shape)
            cast = None if np.dtype(leaf.dtype) == np.dtype(dtype) else np.dtype(leaf.dtype)
            self._fields.append((start, stop, tuple(leaf.shape), cast))
            start = stop
        self.size = start

    def pack(self, tree) -> Array:
        return jnp.concatenate([jnp.ravel(leaf).astype(self.dtype) for leaf in jax.tree.leaves(tree)])

    def pack_host(self, tree) -> np.ndarray:
        """`pack` of a concrete tree, on the host (NumPy): no JAX op to compile in a new process."""
        leaves = [np.ravel(np.asarray(leaf)).astype(self.dtype) for leaf in jax.tree.leaves(tree)]
        return np.concatenate(leaves) if leaves else np.zeros(0, self.dtype)

    def unpack(self, vec):
        """The tree from `vec` (a JAX or NumPy vector); leaves of the vector's dtype are views into it (on the
        host this runs once per `Tracker.update`: no copies)."""
        leaves = []
        for start, stop, shape, cast in self._fields:
            leaf = vec[start:stop].reshape(shape)
            leaves.append(leaf if cast is None else leaf.astype(cast))
        return jax.tree.unflatten(self.treedef, leaves)


class _TrackerStep(NamedTuple):
    step: Callable  # compiled (model, carry, capture) vectors -> (carry, Step) vectors
    model: _Flat
    carry: _Flat
    out: _Flat


_TRACKER_STEPS: dict = {}  # (dtype, tree structure and leaf shapes of params, config, plane, spin) -> _TrackerStep
# Trackers built in several threads at once (one per camera or robot) compile a step once and share it.
_TRACKER_STEPS_LOCK = threading.Lock()
_status_jit = jax.jit(_status)  # a handful of ops: eagerly, ~10 ms a call


def _tracker_step(params, config, plane, spin, dtype) -> _TrackerStep:
    """The compiled step on packed vectors, shared by every Tracker with the same dtype and static settings.

    Compiled ahead of time, once per process; where the persistent compilation cache is on, the compiled
    programs are also kept on disk whole (`_aot`), so a new process loads them without tracing anything."""
    model = (params, config, plane, spin)
    # The leaves' shapes too: a spin mixture's (K, 3) mean has the tree of a single (3,) one.
    shapes = tuple(np.shape(leaf) for leaf in jax.tree.leaves(model))
    key = (np.dtype(dtype).name, jax.tree.structure(model), shapes)
    with _TRACKER_STEPS_LOCK:
        if key not in _TRACKER_STEPS:
            stored = _aot.load("tracker", key)
            if stored is not None:
                # NamedTuple trees; the model's (modules) is rebuilt here
                fns, (flat_carry, flat_out) = stored
                flat_model = _Flat(model, dtype)
                _TRACKER_STEPS[key] = _TrackerStep(fns["step"], flat_model, flat_carry, flat_out)
            else:
                _TRACKER_STEPS[key] = _compile_tracker_step(model, key, dtype)
        return _TRACKER_STEPS[key]


def _compile_tracker_step(model, key, dtype) -> _TrackerStep:
    fns = _flat_tracker_fns(model, dtype)
    model_vec = jax.ShapeDtypeStruct((fns.model.size,), dtype)
    carry_vec = jax.ShapeDtypeStruct((fns.carry.size,), dtype)
    cap_vec = jax.ShapeDtypeStruct((5,), dtype)
    # A new track's carry is built on the host (`Tracker.__init__`): the step is the one program to compile.
    lowered = {"step": jax.jit(fns.step).lower(model_vec, carry_vec, cap_vec)}
    compiled = _aot.compile_and_save("tracker", key, lowered, (fns.carry, fns.out))
    return _TrackerStep(compiled["step"], fns.model, fns.carry, fns.out)


class _FlatTrackerFns(NamedTuple):
    """The Tracker's step and a new track's carry as traceable functions of packed vectors, with the packings
    of their arguments and results (`_flat_tracker_fns`)."""

    step: Callable  # (model, carry, capture) vectors -> (carry, Step) vectors; capture: t, x, y, z, present
    init: Callable  # model vector -> the carry vector of a new track
    model: _Flat
    carry: _Flat
    out: _Flat


def _flat_tracker_fns(model, dtype) -> _FlatTrackerFns:
    """The functions `_compile_tracker_step` compiles, for `model = (params, config, plane, spin)` in `dtype`,
    uncompiled: for a program that embeds the Tracker's step (the frozen predictor, `_export`)."""
    params, config, plane, spin = model
    flat_model = _Flat(model, dtype)
    carry = _init_carry(config, 0.0, spin, dtype)
    flat_carry = _Flat(carry, dtype)
    cap = (jnp.zeros((), dtype), jnp.zeros(3, dtype), jnp.ones((), bool))
    # The model an argument, not a constant: its leaves may be NumPy (a Tracker's, packed on the host).
    out_shape = jax.eval_shape(
        lambda m, c: _capture_step(m[1], m[0], m[2], m[3], True, c, cap)[1], model, carry
    )
    flat_out = _Flat(out_shape, dtype)

    def step(model_vec, carry_vec, cap_vec):
        params, config, plane, w0 = flat_model.unpack(model_vec)
        capture = (cap_vec[0], cap_vec[1:4], cap_vec[4] > 0)
        carry = flat_carry.unpack(carry_vec)
        carry, out = _capture_step(config, params, plane, w0, True, carry, capture, branch=True)
        return flat_carry.pack(carry), flat_out.pack(out)

    def init(model_vec):
        _, config, _, w0 = flat_model.unpack(model_vec)
        return flat_carry.pack(_init_carry(config, 0.0, w0, dtype))

    return _FlatTrackerFns(step, init, flat_model, flat_carry, flat_out)


def _shift_clock(c: _Carry | _MixCarry, shift) -> _Carry | _MixCarry:
    """The carry with every time it holds moved back by `shift` [s] (`Tracker._reanchor`)."""
    if isinstance(c, _MixCarry):
        return c._replace(modes=_shift_clock(c.modes, shift), fusion=_shift_clock(c.fusion, shift))
    h_bar = c.h_bar.at[..., 3].add(jnp.where(c.fused, -shift, 0.0))
    h_prev = c.h_prev.at[..., 3].add(jnp.where(c.fused, -shift, 0.0))
    return c._replace(
        t=c.t - shift, t_seen=c.t_seen - shift, buf_t=c.buf_t - shift, h_bar=h_bar, h_prev=h_prev
    )


def _on_host(module, dtype):
    """`module` (a `BallParams` or `FilterConfig`) with every array leaf a NumPy array of `dtype`."""
    return jax.tree.map(lambda a: np.asarray(a, dtype), module)


class Tracker:
    """Streaming tracker for robot code: one capture in, the updated fused prediction out.

    The step is the one `track` runs, compiled ahead of time once per (params dtype, config) in the first
    Tracker's construction: no compile or retrace in `update`. With the persistent compilation cache on
    (`enable_compilation_cache`), the compiled step is kept on disk, and a new process's first Tracker loads it
    instead of tracing and compiling (benchmarks/bench_compile_memory.py measures both). Times are kept
    relative to the first capture after `reset` (as `track` does), so float32 keeps its precision; the
    origin moves to the latest capture whenever it lies more than `REANCHOR_S` from it (a tracker left
    running without `reset`, or a clock that jumped back), and the hit time comes back in float64, so any clock
    (Unix time, say) works.
    What `update` returns is on the host (NumPy): nothing waits on the device afterwards. The step is one ball's,
    so it branches (`lax.cond`) where the batch selects: no bounce arithmetic on steps that cannot reach the
    table.

    On a CPU, robot code gets the lowest latency by running
    `jax.config.update("jax_cpu_enable_async_dispatch", False)` before its first JAX computation: the step then
    runs on the calling thread, rather than on a worker thread that `update` waits for (docs/performance.md,
    section 3). ppjax leaves that process-wide choice to the application.

    **Arguments:**

    - `model`, `plane`, `config`, `spin`: as for `track` (one trajectory): a `Model` (`load_model`), or its
      `BallParams` with `config`; `spin` (3,) a measured spin [rad/s], the shot's prior (zero: none known).
    - `dtype`: computation dtype (default: float64 when x64 is enabled, else float32).
    """

    def __init__(
        self, model: Model | BallParams, plane, *, config: FilterConfig | None = None, spin=None, dtype=None
    ):
        self.dtype = jax.dtypes.canonicalize_dtype(dtype or jnp.float64)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32 or float64, got {np.dtype(dtype)}")
        params, config = resolve_model(model, config)
        validate_model(params, config)
        plane = validate_plane(plane)
        if plane.shape != (4,):
            raise ValueError(f"plane must have shape (4,) (nx, ny, nz, d) for one ball, got {plane.shape}")
        # The model in the tracker's dtype, and a new track's carry, built and packed on the host (NumPy):
        # building a Tracker runs no JAX computation (in a new process, each would first compile a program).
        self.params, self.config = _on_host(params, self.dtype), _on_host(config, self.dtype)
        self.plane = np.asarray(plane, self.dtype)
        self.spin = np.asarray(_check_spin(np.zeros(3) if spin is None else spin, None), self.dtype)
        self._compiled = _tracker_step(self.params, self.config, self.plane, self.spin, self.dtype)
        self._step = self._compiled.step
        self._model = jax.device_put(
            self._compiled.model.pack_host((self.params, self.config, self.plane, self.spin))
        )
        fresh = _init_carry(self.config, 0.0, self.spin, self.dtype, xp=np)
        self._fresh = jax.device_put(self._compiled.carry.pack_host(fresh))
        self.reset()

    REANCHOR_S = 10.0  # [s] the relative clock's origin moves to a capture once it lies this far from it

    @property
    def model(self) -> Model:
        """The `Model` this tracker runs (in its dtype)."""
        return Model(self.params, self.config)

    @property
    def _carry(self) -> _Carry | _MixCarry:
        return self._compiled.carry.unpack(self._carry_vec)

    @_carry.setter
    def _carry(self, carry: _Carry | _MixCarry) -> None:
        self._carry_vec = self._compiled.carry.pack(carry)

    def reset(self) -> None:
        """Forget the current ball; the next capture starts a new track."""
        self._t0: float | None = None
        self._carry_vec = self._fresh

    def _reanchor(self, t: float) -> None:
        """Move the relative clock's origin to `t`: every time the carry holds moves back by as much."""
        shift = jnp.asarray(t - self._t0, self.dtype)
        self._carry = _shift_clock(self._carry, shift)
        self._t0 = t

    def update(self, t: ArrayLike, pos: ArrayLike, present: bool = True) -> Prediction:
        """Process one capture at time `t` [s] (any clock) at position `pos` (3,) [m].

        A NaN position or `present=False` is a missing capture (pure predict); a capture older than the last
        one is dropped, unless it is older than the last measured one by more than `reset_gap` (the clock
        jumped back): that one starts a new track, as a long gap forward does. **Returns:** the current
        `Prediction`.
        """
        try:
            t = float(t)
            pos = np.asarray(pos, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"update needs a number t and 3 numbers pos, got t={t!r}, pos={pos!r}") from None
        if not np.isfinite(t):
            raise ValueError(f"timestamp {t!r} is not finite")
        if pos.shape != (3,):
            raise ValueError(f"pos must have shape (3,), got {pos.shape}")
        present = bool(present)
        if self._t0 is None and present:
            self._t0 = t
        elif present and abs(t - self._t0) > self.REANCHOR_S:
            self._reanchor(t)
        rel = t - (self._t0 if self._t0 is not None else t)
        cap = np.array([rel, *pos, float(present)], self.dtype)
        self._carry_vec, out_vec = self._step(self._model, self._carry_vec, cap)
        out = self._compiled.out.unpack(np.array(out_vec))  # a writable copy on the host
        hit = out.hit.astype(np.float64)  # the input's clock in float64: Unix times lose nothing
        if out.hit_valid:
            hit[3] += self._t0
        return Prediction(hit=hit, hit_cov=out.hit_cov, valid=out.hit_valid, step=out)

    @property
    def status(self) -> str:
        """The current track's status name (as in `STATUS_NAMES`)."""
        return STATUS_NAMES[int(_status_jit(self._carry))]
