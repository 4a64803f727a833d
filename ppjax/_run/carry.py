"""What one ball's track carries from capture to capture (one filter's, or a Gaussian sum's over spin
modes), the outputs of a step and of a batch, a new track's state and a finished track's status."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .._model.config import FilterConfig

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
