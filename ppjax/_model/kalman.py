"""Part A's filter math — propagation with covariance (eq. 9-13), the measurement update, initialisation.

The filter carries one joint state `x = [x, y, z, vx, vy, vz, wx, wy, wz]` (m, m/s, rad/s) and its 9x9
covariance in every spin mode; the modes differ only in who updates the spin:

- `"state"`: the Kalman update, through the position-spin cross-covariance (spin in the EKF state, beyond the
  paper);
- `"rls"`: the paper's recursive least squares (`_spin.py`); the EKF treats the spin as known in its update (the
  cross-covariance is cleared before it), but the spin's uncertainty still propagates into the position and
  velocity covariance, coherently over the interval, so the filter is not over-confident while the spin is poor;
- `"fixed"`: nobody (zero spin covariance): the spin is known, or ignored.

Spin is constant in flight and maps through the rebound (eq. 6) at a bounce, covariance included (jacfwd).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from .branch import branch_if
from .config import FilterConfig
from .linalg import inv3_spd, matmul, symmetrize
from .params import BallParams
from .physics import acceleration, joint_flight, joint_step, step_lengths
from .residual import travel_frame


def cross_matrix(v: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """`M_w(v)` of eq. 7: `M_w(v) w = w x v` (rank 2: spin along `v` is unobservable from one sample)."""
    vx, vy, vz = v
    zero = jnp.zeros_like(vx)
    return jnp.stack([jnp.stack([zero, vz, -vy]), jnp.stack([-vz, zero, vx]), jnp.stack([vy, -vx, zero])])


def transition(
    params: BallParams,
    x: Float[Array, "9"],
    h: Array,
    *,
    branch: bool | str | tuple[str, ...] = False,
    impact: bool = True,
) -> tuple[Float[Array, "9"], Bool[Array, ""]]:
    """One step of length `h` of the joint state; returns `(x', bounced)` (`branch`: see
    `step_with_bounce`).

    `impact=False` is for a step known to hold no impact: the flight alone (`joint_flight`), several times
    cheaper under `jacfwd` than the bounce-aware `step_with_bounce` (benchmarks/results/design_choices.md), which it
    equals where there is no impact.
    """
    if not impact:
        return joint_flight(params, x, h), jnp.zeros((), bool)
    return joint_step(params, x, h, branch=branch)


def transition_jacobian(
    params: BallParams,
    x: Array,
    h: Array,
    n_free: int = 9,
    *,
    branch: bool | str | tuple[str, ...] = False,
    impact: bool = True,
):
    """`(x', bounced, A)` with `A = d x' / d x[:n_free]` (9 x n_free) by `jax.jacfwd`: exact, bounce included
    (`branch`, `impact`: see `transition`).

    `n_free=6` leaves the spin out (a known spin: its tangents would only multiply a zero covariance). The flight
    and the rebound do not depend on the horizontal position (the table's edges decide only whether the ball
    bounces, which has no derivative), so A's x and y columns are unit vectors: only the other columns are traced,
    7 tangents instead of 9 (tests/test_estimator.py checks them against the full `jacfwd`).
    """

    def f(free):
        x2, bounced = transition(
            params, jnp.concatenate([x[:2], free, x[n_free:]]), h, branch=branch, impact=impact
        )
        return x2, (x2, bounced)

    a, (x2, bounced) = jax.jacfwd(f, has_aux=True)(x[2:n_free])
    return x2, bounced, jnp.concatenate([jnp.eye(9, 2, dtype=a.dtype), a], axis=1)


def noise_density(config: FilterConfig, dtype, after_bounce=False) -> Float[Array, "9"]:
    """The diagonal of the continuous-time noise density: `accel_std^2` on the velocity (white acceleration
    noise; times `accel_scale_after_bounce^2` where `after_bounce`, a flight that has crossed a bounce),
    `spin_std^2` on the spin in `"state"` mode (a random walk), zero on the position."""
    walk = config.spin_std**2 if config.spin_mode == "state" else jnp.zeros((), dtype)
    zero, one = jnp.zeros(3, dtype), jnp.ones(3, dtype)
    accel = config.accel_std * jnp.where(after_bounce, config.accel_scale_after_bounce, 1.0)
    return jnp.concatenate([zero, accel**2 * one, walk * one]).astype(dtype)


def process_noise(config: FilterConfig, h: Array, after_bounce=False) -> Array:
    """The per-step noise `c_c` of eq. 13: `noise_density` integrated over a free flight of length `h`, so that
    steps of any length get the noise they should."""
    density = noise_density(config, h.dtype, after_bounce)
    q, walk = density[3], density[6]
    blk = jnp.stack([jnp.stack([h**3 / 3, h**2 / 2]), jnp.stack([h**2 / 2, h])]) * q
    eye3 = jnp.eye(3, dtype=h.dtype)
    return jax.scipy.linalg.block_diag(jnp.kron(blk, eye3), walk * h * eye3)


def rebound_noise(config: FilterConfig, vel: Float[Array, "3"]) -> Array:
    """Covariance added at a bounce: the rebound model's error in velocity and (unless fixed) spin. The
    velocity's is `rebound_vel_std` along the ball's horizontal travel (the direction of `vel`),
    `rebound_lateral_std` across it and `rebound_normal_std` normal to the table: real bounces scatter most
    along the travel. Where the first two are equal the error is the same in every direction along the table."""
    dtype = vel.dtype
    along, lateral, normal = (
        jnp.asarray(v, dtype) ** 2
        for v in (config.rebound_vel_std, config.rebound_lateral_std, config.rebound_normal_std)
    )
    h = travel_frame(vel)[0, :2]
    horizontal = lateral * jnp.eye(2, dtype=dtype) + (along - lateral) * jnp.outer(h, h)
    vel_cov = jax.scipy.linalg.block_diag(horizontal, normal[None, None])
    spin = (
        jnp.zeros(3, dtype)
        if config.spin_mode == "fixed"
        else config.rebound_spin_std**2 * jnp.ones(3, dtype)
    )
    zero = jnp.zeros((3, 3), dtype)
    return jax.scipy.linalg.block_diag(zero, vel_cov, jnp.diag(spin))


def covariance_step(
    config: FilterConfig,
    params: BallParams,
    x,
    cov,
    h,
    *,
    branch: bool | str | tuple[str, ...] = False,
    after_bounce=False,
):
    """One step of the state and of the covariance recurrence eq. 13, `C = A C A^T + c_c` (+ rebound noise);
    `after_bounce`: the flight has crossed a bounce before this step (`process_noise`).

    With `spin_mode="fixed"` the spin is known (zero covariance, kept so across bounces): only the 6 position
    and velocity columns of A are computed, 2/3 of the tangents and a 6x6 product.

    **Returns:** `(x', cov', bounced)`.
    """
    n_free = 6 if config.spin_mode == "fixed" else 9
    x2, bounced, a = transition_jacobian(params, x, h, n_free, branch=branch)
    a = a[:n_free]
    cov2 = jnp.zeros_like(cov).at[:n_free, :n_free].set(matmul(matmul(a, cov[:n_free, :n_free]), a.T))
    cov2 = (
        cov2
        + process_noise(config, h, after_bounce)
        + jnp.where(bounced, 1.0, 0.0) * rebound_noise(config, x[3:6])
    )
    return x2, symmetrize(cov2), bounced


def predict(
    config: FilterConfig,
    params: BallParams,
    x,
    cov,
    dt,
    *,
    branch: bool | str | tuple[str, ...] = False,
    after_bounce=False,
):
    """Propagate state and covariance over `dt`: whole steps of `max_step`, then a partial step (`branch`: see
    `step_with_bounce`). `after_bounce`: the track has crossed a bounce already; the steps after it, and those
    after a bounce on the way, get the flight's noise after a bounce (`process_noise`).

    **Returns:** `(x, cov, bounced)`: whether the ball bounced on the way.
    """

    def body(carry, h):
        x, cov, bounced = carry
        x, cov, b = covariance_step(
            config, params, x, cov, h, branch=branch, after_bounce=after_bounce | bounced
        )
        return (x, cov, bounced | b), None

    def propagate():
        lengths = step_lengths(dt, config.max_step, config.n_substeps)
        # Unrolled: a few steps, and a loop's per-iteration overhead would dominate one trajectory's step.
        return lax.scan(body, (x, cov, jnp.zeros((), bool)), lengths, unroll=True)[0]

    # Over no time (a capture that does not move the filter on) the state stays as it is, and where the step
    # branches (one ball, or a block none of whose balls moves) the propagation is skipped.
    moving = dt != 0
    x2, cov2, bounced = branch_if(branch, moving, propagate, lambda: (x, cov, jnp.zeros((), bool)))
    return jnp.where(moving, x2, x), jnp.where(moving, cov2, cov), bounced & moving


def update(
    config: FilterConfig,
    x,
    cov,
    z: Float[Array, "3"],
    use: Bool[Array, ""],
    *,
    branch: bool | str | tuple[str, ...] = False,
):
    """Measurement update with a position capture `z`, gated by chi-square; Joseph form.

    **Returns:** `(x, cov, accepted, nis, loglik, dv_cov, evidence)`: `nis` is the innovation's squared
    Mahalanobis distance, `loglik` the Gaussian log-likelihood of the innovation (0 where not accepted), `dv_cov`
    the covariance of the velocity correction `K_v S K_v^T` (the noise of a filtered velocity change, for the
    RLS), `evidence` the log-likelihood with `nis` capped at the gate, for every used capture (0 where not
    used): what a gated capture says against the filter, for the weights of a spin mixture. `branch` (see
    `step_with_bounce`) skips the arithmetic where no capture is used; its result is then a buffer, which XLA's
    CPU backend would otherwise recompute inside each of its many consumers (the compiled step's size is what a
    new process pays to load it).
    """
    # Outside `"state"` mode the spin is not the Kalman update's to change: the position-spin cross-covariance
    # is cleared, and the update works on the 6 x 6 position-velocity block alone (the spin's block is kept).
    n = 9 if config.spin_mode == "state" else 6
    if n < 9:
        cov = cov.at[:6, 6:].set(0.0).at[6:, :6].set(0.0)

    def updated():
        r = config.meas_std**2 * jnp.eye(3, dtype=x.dtype)
        # Masked or non-finite captures never enter the arithmetic (the double-where rule).
        nu = jnp.where(use, z, x[:3]) - x[:3]
        s = symmetrize(cov[:3, :3] + r)
        s_inv, det = inv3_spd(s)
        nis = matmul(matmul(nu, s_inv), nu)
        accepted = use & (nis <= config.gate)
        p = cov[:n, :n]
        k = matmul(p[:, :3], s_inv)
        x_new = x.at[:n].add(matmul(k, nu))
        # Joseph form (I - K H) P (I - K H)^T + K R K^T, with H = [I 0] picking the position: the products by
        # (I - K H) are rank-3 corrections, a third of the dense arithmetic.
        m = p - matmul(k, p[:3, :])
        cov_new = cov.at[:n, :n].set(
            symmetrize(m - matmul(m[:, :3], k.T) + config.meas_std**2 * matmul(k, k.T))
        )
        log_norm = jnp.log(jnp.where(det > 0, det, 1.0)) + 3 * jnp.log(2 * jnp.pi)
        loglik = -0.5 * (nis + log_norm)
        evidence = -0.5 * (jnp.minimum(nis, config.gate) + log_norm)
        return (
            jnp.where(accepted, x_new, x),
            jnp.where(accepted, cov_new, cov),
            accepted,
            nis,
            jnp.where(accepted, loglik, 0.0),
            matmul(matmul(k[3:6], s), k[3:6].T),
            jnp.where(use, evidence, 0.0),
        )

    def skipped():  # what `updated` gives where `use` is False (its `dv_cov` is only read with a used capture)
        zero = jnp.zeros((), x.dtype)
        return x, cov, jnp.zeros((), bool), zero, zero, jnp.zeros((3, 3), x.dtype), zero

    return branch_if(branch, use, updated, skipped)


# [m/s]: below this horizontal speed the travel's direction fades out of `spin_in_travel_frame` smoothly.
_TRAVEL_SPEED_FLOOR = 0.01


def spin_in_travel_frame(velocity: Float[Array, "3"], components: Float[Array, "3"]) -> Float[Array, "3"]:
    """The world-frame spin [rad/s] of `components` = (topspin, sidespin, spin about the travel) for a ball
    moving with `velocity` (see `FilterConfig.spin_prior_mean`): axes `z x h`, `z` and `h`, with `h` the
    horizontal direction of `velocity` (z up). Smooth in both arguments; for a ball falling straight down only
    the sidespin remains."""
    vx, vy = velocity[0], velocity[1]
    scale = jnp.sqrt(vx**2 + vy**2 + _TRAVEL_SPEED_FLOOR**2)
    hx, hy = vx / scale, vy / scale
    top, side, axial = components[0], components[1], components[2]
    return jnp.stack([-top * hy + axial * hx, top * hx + axial * hy, side])


def initial_state(config: FilterConfig, params: BallParams, times, points, spin, spin_cov):
    """Joint state and covariance at the last of `n_init` captures, by least squares on them (spin: the prior).

    Each axis is fitted as `p(tau) = p + v tau + a tau^2 / 2` (tau relative to the last capture), with `a` the
    model's acceleration at a first-pass velocity (gravity, drag and Magnus with the prior spin), so the fit is
    linear in `(p, v)`. Its covariance is the exact least-squares one, `meas_std^2 (H^T H)^-1`: with the filter
    starting after these captures (never re-using them), the initial covariance is the posterior given them.
    Where the spin is estimated and none is given (`spin` zero), its prior mean is `config.spin_prior_mean` in
    the frame of the first-pass velocity.
    """
    dtype = points.dtype
    tau = times - times[-1]
    design = jnp.stack([jnp.ones_like(tau), tau], axis=1)  # (n, 2)
    info = matmul(design.T, design)
    det = info[0, 0] * info[1, 1] - info[0, 1] ** 2
    # A half-filled buffer (its result unused) must not put NaN in the gradient.
    det = jnp.where(det > 0, det, 1.0)
    info_inv = jnp.stack([jnp.stack([info[1, 1], -info[0, 1]]), jnp.stack([-info[0, 1], info[0, 0]])]) / det

    def fit(accel):
        target = points - 0.5 * tau[:, None] ** 2 * accel[None, :]
        return matmul(matmul(info_inv, design.T), target)  # (2, 3): rows p, v

    first = fit(acceleration(params, jnp.zeros(3, dtype), spin))
    if config.spin_mode != "fixed":  # a static option: a fixed spin is the given one
        # A track given no spin (zero) starts from the set's typical one; a given spin is that shot's prior.
        typical = spin_in_travel_frame(first[1], config.spin_prior_mean.astype(dtype))
        spin = jnp.where(jnp.all(spin == 0), typical, spin)
    coef = fit(acceleration(params, first[1], spin))
    c = config.meas_std**2 * info_inv
    eye3 = jnp.eye(3, dtype=dtype)
    cov6 = jnp.kron(c, eye3)
    x = jnp.concatenate([coef[0], coef[1], spin])
    return x, jax.scipy.linalg.block_diag(cov6, spin_cov)


def widen_sidespin_prior(config: FilterConfig, x: Float[Array, "9"], cov: Float[Array, "9 9"], mean_z):
    """The state and covariance the filter would hold had its sidespin prior (`w_z`, mean `mean_z` [rad/s])
    been `config.sidespin_prior_scale` times wider in variance than `spin_prior_std^2`.

    Exchanging a Gaussian prior in a linear-Gaussian posterior is a rank-one change of its information,
    `P'^-1 = P^-1 - d e e^T` with `e` the sidespin's axis and `d = (1 - 1/c) / s^2`, and Sherman-Morrison gives
    `P' = P + g d (P e)(P e)^T` and `x' = x + g d (P e)(x_z - mean_z)`, `g = 1 / (1 - d P_zz)`: the sidespin
    moves away from its prior mean by the gain `g`, between 1 (well measured, `P_zz << s^2`) and `c` (not
    measured at all), and what is correlated with it follows. The spin's random walk can carry `P_zz` past
    `s^2`; `d` is then taken against `P_zz`, which keeps `g <= c`. A scale of 1 changes nothing; a fixed spin
    (`P_zz = 0`) neither.
    """
    s2 = jnp.maximum(config.spin_prior_std**2, cov[8, 8])
    d = (1.0 - 1.0 / config.sidespin_prior_scale) / s2
    g = 1.0 / (1.0 - d * cov[8, 8])
    col = cov[:, 8]
    x = x + (g * d * (x[8] - mean_z)) * col
    cov = symmetrize(cov + (g * d) * col[:, None] * col[None, :])
    return x, cov
