"""One filter's work on one capture: restarts, the chi-square gate and the update (Part A), the
initialisation, the hitting point from the new state (Part B) and its fusion."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jaxtyping import Array, Bool

from .._model.branch import branch_if
from .._model.config import FilterConfig
from .._model.hitting import fuse, predict_hit, shape_cov
from .._model.kalman import initial_state, predict, update, widen_sidespin_prior
from .._model.spin import rls_update
from .carry import Step, _Carry, _spin_prior_cov

# Beyond these the state is no ball's (a runaway filter): |position| [m], |velocity| [m/s], |spin| [rad/s].
_STATE_BOUNDS = (1e3, 1e3, 1e5)


def _sane(x, cov) -> Bool[Array, ""]:
    """A finite state inside `_STATE_BOUNDS` with a finite covariance: one step of the model from it stays
    finite (even in float32), so neither its values nor their gradients can turn NaN."""
    bound = jnp.repeat(jnp.asarray(_STATE_BOUNDS, x.dtype), 3)
    return jnp.all(jnp.abs(x) <= bound) & jnp.all(jnp.isfinite(cov))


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
        return predict_hit(config, params, plane, x, cov, s.t_new, branch=branch, after_bounce=s.bounced)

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
    x, cov, bounced = predict(
        config, params, carry.x, carry.cov, dt_go, branch=branch, after_bounce=carry.bounced
    )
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
