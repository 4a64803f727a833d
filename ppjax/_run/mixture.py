"""The capture step of a Gaussian sum over spin modes (`FilterConfig.spin_prior_mean` of shape (K, 3)):
one filter per mode, vmapped, weighted by their evidence."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .carry import _MODES, Step, _Carry, _init_mode_carry, _log_prior_weights, _MixCarry
from .filter_step import _filter, _fuse_step, _outputs, _raw_hit, _reported_cov, _restart_and_start, _sanitise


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
