"""Spin from the filtered velocities by recursive least squares (eq. 7-8, docs/model.md section 4)."""

from __future__ import annotations

import jax.numpy as jnp

from .kalman import cross_matrix
from .linalg import matmul, spd_solve, symmetrize
from .params import BallParams
from .physics import safe_norm


def rls_update(params: BallParams, w, w_cov, v0, v1, dv_cov, dt, use):
    """One RLS refresh of the spin from two successive filtered velocities `v0` -> `v1`, `dt` apart.

    Eq. 8 with the errata (drag and gravity removed from the velocity change): `Delta = M_w(v) w`, with `v` the
    midpoint velocity (the paper takes `v(n)`; the midpoint is second-order accurate over the step). The filtered
    velocity changes by the model's prediction (with the current spin) plus the update's correction `K_v nu`, so
    the noise of `Delta` is that correction's covariance, `dv_cov / (k_m dt)^2` (`dv_cov = K_v S K_v^T`). The
    prior `N(w, w_cov)` is the regulariser that keeps the rank-deficient first solves bounded.
    """
    dtype = w.dtype
    vm = 0.5 * (v0 + v1)
    gravity = jnp.zeros(3, dtype).at[2].set(params.g)
    scale = params.k_m * jnp.where(dt > 0, dt, 1.0)
    delta = (v1 - v0 + (params.k_d * safe_norm(vm) * vm + gravity) * dt) / scale
    m = cross_matrix(vm)
    r = dv_cov / scale**2 + 1e-6 * jnp.eye(3, dtype=dtype)  # floor: [rad/s]^2, keeps s invertible
    s = symmetrize(matmul(matmul(m, w_cov), m.T) + r)
    k = spd_solve(s, matmul(m, w_cov)).T  # w_cov m^T s^-1
    w_new = w + matmul(k, delta - matmul(m, w))
    i_km = jnp.eye(3, dtype=dtype) - matmul(k, m)
    cov_new = symmetrize(matmul(matmul(i_km, w_cov), i_km.T) + matmul(matmul(k, r), k.T))
    use = use & (dt > 0)
    return jnp.where(use, w_new, w), jnp.where(use, cov_new, w_cov)
