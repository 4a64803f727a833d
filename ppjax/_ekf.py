"""Part A: the EKF's pieces — propagation with covariance (eq. 9-13), the measurement update, initialisation.

The filter state is `x = [x, y, z, vx, vy, vz]` (6-D) or `[..., wx, wy, wz]` (9-D, spin in the state). In the
6-D modes the spin `w` travels beside the state: it is used by the dynamics and mapped through a bounce, but the
EKF treats it as known (the paper's design).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from ._config import FilterConfig
from ._params import BallParams
from ._physics import acceleration, step, step_lengths


def cross_matrix(v: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """`M_w(v)` of eq. 7: `M_w(v) w = w x v` (rank 2: spin along `v` is unobservable from one sample)."""
    vx, vy, vz = v
    zero = jnp.zeros_like(vx)
    return jnp.stack([jnp.stack([zero, vz, -vy]), jnp.stack([-vz, zero, vx]), jnp.stack([vy, -vx, zero])])


def symmetrize(m: Array) -> Array:
    return 0.5 * (m + jnp.swapaxes(m, -1, -2))


def transition(params: BallParams, x: Array, w: Float[Array, "3"], h: Array):
    """One step of length `h` of the filter state; returns `(x', w', bounced)` (`w` is read from `x` in 9-D)."""
    if x.shape[-1] == 9:
        s, w, bounced = step(params, x[:6], x[6:], h)
        return jnp.concatenate([s, w]), w, bounced
    s, w, bounced = step(params, x, w, h)
    return s, w, bounced


def transition_jacobian(params: BallParams, x: Array, w: Array, h: Array):
    """`(x', w', bounced, A)` with `A = d x' / d x` by `jax.jacfwd` (exact, bounce included)."""

    def f(x):
        x2, w2, bounced = transition(params, x, w, h)
        return x2, (x2, w2, bounced)

    a, (x2, w2, bounced) = jax.jacfwd(f, has_aux=True)(x)
    return x2, w2, bounced, a


def process_noise(config: FilterConfig, h: Array, dim: int) -> Array:
    """The per-step noise `c_c` of eq. 13: white acceleration noise (and a spin random walk in 9-D) over `h`."""
    q = config.accel_std**2
    blk = jnp.stack([jnp.stack([h**3 / 3, h**2 / 2]), jnp.stack([h**2 / 2, h])]) * q
    eye3 = jnp.eye(3, dtype=h.dtype)
    noise = jnp.kron(blk, eye3)
    if dim == 9:
        noise = jax.scipy.linalg.block_diag(noise, config.spin_std**2 * h * eye3)
    return noise


def rebound_noise(config: FilterConfig, dim: int, dtype) -> Array:
    """Covariance added at a bounce: the rebound model's error in velocity (and spin in 9-D)."""
    diag = [0.0, 0.0, 0.0] + [config.rebound_vel_std**2] * 3
    if dim == 9:
        diag += [config.rebound_spin_std**2] * 3
    return jnp.diag(jnp.stack([jnp.asarray(d, dtype) for d in diag]))


def spin_noise(params: BallParams, x, w_cov, h):
    """Covariance a spin error `N(0, w_cov)` adds over a step `h` in 6-D modes: `G w_cov G^T`, `G = dx'/dw`.

    The EKF treats the RLS spin as known; without this term it would be over-confident while the spin estimate is
    still poor. `G = k_m [h^2/2 M; h M]` with `M = d(w x v)/dw`, the leading order of the step's spin Jacobian.
    """
    m = params.k_m * cross_matrix(x[3:6])
    g = jnp.concatenate([0.5 * h**2 * m, h * m])
    return g @ w_cov @ g.T


def covariance_step(config, params, x, cov, w, h, w_cov=None):
    """One step of the state and of the covariance recurrence eq. 13, `C = A C A^T + c_c` (+ rebound noise).

    In 6-D modes, `w_cov` (the spin estimate's covariance) adds `spin_noise`.
    """
    dim = x.shape[-1]
    x2, w2, bounced, a = transition_jacobian(params, x, w, h)
    cov2 = a @ cov @ a.T + process_noise(config, h, dim)
    if w_cov is not None and dim == 6:
        cov2 = cov2 + spin_noise(params, x, w_cov, h)
        # At a bounce the spin enters the velocity through a3, a4 (eq. 5): its error does too.
        g = jnp.zeros((6, 3), x.dtype).at[3, 1].set(params.a3).at[4, 0].set(params.a4)
        cov2 = cov2 + jnp.where(bounced, 1.0, 0.0) * (g @ w_cov @ g.T)
    cov2 = cov2 + jnp.where(bounced, 1.0, 0.0) * rebound_noise(config, dim, x.dtype)
    return x2, symmetrize(cov2), w2, bounced, a


def predict(config: FilterConfig, params: BallParams, x, cov, w, dt, w_cov=None):
    """Propagate state, covariance and spin over `dt`: whole steps of `max_step`, then a partial step.

    **Returns:** `(x, cov, w, bounced)`: `w` has passed through the rebound if the ball bounced on the way.
    """

    def body(carry, h):
        x, cov, w, bounced = carry
        x, cov, w, b, _ = covariance_step(config, params, x, cov, w, h, w_cov)
        return (x, cov, w, bounced | b), None

    lengths = step_lengths(dt, config.max_step, config.n_substeps)
    (x, cov, w, bounced), _ = lax.scan(body, (x, cov, w, jnp.zeros((), bool)), lengths)
    return x, cov, w, bounced


def inv3_spd(m: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Inverse of a symmetric 3x3 matrix by its adjugate: exact, branch-free and cheap under vmap."""
    a, b, c = m[0, 0], m[0, 1], m[0, 2]
    d, e, f = m[1, 1], m[1, 2], m[2, 2]
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    det = a * c00 + b * c01 + c * c02
    adj = jnp.stack([jnp.stack([c00, c01, c02]), jnp.stack([c01, c11, c12]), jnp.stack([c02, c12, c22])])
    return adj / det, det


def update(config: FilterConfig, x, cov, z: Float[Array, "3"], use: Bool[Array, ""]):
    """Measurement update with a position capture `z`, gated by chi-square; Joseph form.

    **Returns:** `(x, cov, accepted, nis, loglik, dv_cov)`: `nis` is the innovation's squared Mahalanobis
    distance, `loglik` the Gaussian log-likelihood of the innovation (0 where not accepted), `dv_cov` the
    covariance of the velocity correction `K_v S K_v^T` (the noise of a filtered velocity change, for the RLS).
    """
    dim = x.shape[-1]
    r = config.meas_std**2 * jnp.eye(3, dtype=x.dtype)
    z = jnp.where(use, z, x[:3])  # masked or non-finite captures never enter the arithmetic (double-where rule)
    nu = z - x[:3]
    s = symmetrize(cov[:3, :3] + r)
    s_inv, det = inv3_spd(s)
    nis = nu @ s_inv @ nu
    accepted = use & (nis <= config.gate)
    k = cov[:, :3] @ s_inv
    i_kh = jnp.eye(dim, dtype=x.dtype).at[:, :3].add(-k)
    x_new = x + k @ nu
    cov_new = symmetrize(i_kh @ cov @ i_kh.T + k @ r @ k.T)
    loglik = -0.5 * (nis + jnp.log(jnp.where(det > 0, det, 1.0)) + 3 * jnp.log(2 * jnp.pi))
    return (
        jnp.where(accepted, x_new, x),
        jnp.where(accepted, cov_new, cov),
        accepted,
        nis,
        jnp.where(accepted, loglik, 0.0),
        k[3:6] @ s @ k[3:6].T,
    )


def initial_state(config: FilterConfig, params: BallParams, times, points, spin, spin_cov):
    """State and covariance at the last of `n_init` captures, by least squares on them.

    Each axis is fitted as `p(tau) = p + v tau + a tau^2 / 2` (tau relative to the last capture), with `a` the
    model's acceleration at a first-pass velocity (gravity, drag and Magnus with the prior spin), so the fit is
    linear in `(p, v)`. Its covariance is the exact least-squares one, `meas_std^2 (H^T H)^-1`: with the filter
    starting after these captures (never re-using them), the initial covariance is the posterior given them.
    """
    dtype = points.dtype
    tau = times - times[-1]
    design = jnp.stack([jnp.ones_like(tau), tau], axis=1)  # (n, 2)
    info_inv = jnp.linalg.inv(design.T @ design)

    def fit(accel):
        target = points - 0.5 * tau[:, None] ** 2 * accel[None, :]
        return info_inv @ design.T @ target  # (2, 3): rows p, v

    first = fit(acceleration(params, jnp.zeros(3, dtype), spin))
    coef = fit(acceleration(params, first[1], spin))
    c = config.meas_std**2 * info_inv
    eye3 = jnp.eye(3, dtype=dtype)
    cov6 = jnp.kron(c, eye3)
    x = jnp.concatenate([coef[0], coef[1]])
    if config.state_dim == 9:
        x = jnp.concatenate([x, spin])
        cov6 = jax.scipy.linalg.block_diag(cov6, spin_cov)
    return x, cov6
