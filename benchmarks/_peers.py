"""The peers of `ppjax.ekf`: the same ball model and filter written the way a user of each tool would write
it.

Every peer filters the 6-D state `x, y, z, vx, vy, vz` with the spin held fixed at its true value (ppjax's
`spin_mode="fixed"`), the flight of eq. 2 (`-k_d |v| v + k_m w x v - g e_z`, `BallParams()` coefficients)
integrated by one classical RK4 step per capture interval (dt = 5 ms, ppjax's `max_step`), its exact Jacobian,
the same process noise (white acceleration, `accel_std`, discretised over dt as in ppjax's eq. 13) and
measurement noise (`meas_std`), and the same start (position = first capture, velocity from the first two, a
loose covariance). They do not model the bounce (ppjax locates it inside the step and maps the state through
the rebound), nor gate outliers, nor handle missing captures: they do less work per update than ppjax.

- `numpy_ekf`: vectorised over the batch, a Python loop over the captures; Joseph-form update.
- `filterpy_ekf`: `filterpy.kalman.ExtendedKalmanFilter`, one filter per trajectory in a Python loop (its
  `predict_x` overridden by the RK4 step, `F` set to the step's Jacobian before each predict).
- `dynamax_ekf`: `dynamax.nonlinear_gaussian_ssm.extended_kalman_filter` under `jax.vmap` and `jax.jit`, the
  dynamics a JAX function of the state (its Jacobian by `jax.jacfwd`, as dynamax does); `bounce=True` gives it
  ppjax's own bounce-aware `ppjax.step_with_bounce` as the dynamics instead (the identical physical model).
"""

from __future__ import annotations

import numpy as np

# BallParams() defaults and FilterConfig() defaults, spelt out.
K_D, K_M, G = 0.13, 1e-3, 9.81
ACCEL_STD, MEAS_STD = 0.5, 0.002


def process_noise(h: float, dtype=np.float64) -> np.ndarray:
    """White acceleration noise over a step `h`: `q [[h^3/3, h^2/2], [h^2/2, h]] (x) I3` (ppjax's eq. 13)."""
    blk = ACCEL_STD**2 * np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]])
    return np.kron(blk, np.eye(3)).astype(dtype)


def initial_state(pos: np.ndarray, dt: float):
    """`(x0, P0)` from the first two captures: (..., 6) and (..., 6, 6)."""
    x0 = np.concatenate([pos[..., 0, :], (pos[..., 1, :] - pos[..., 0, :]) / dt], axis=-1)
    var = np.array([MEAS_STD**2] * 3 + [2 * MEAS_STD**2 / dt**2 + 1.0] * 3)
    p0 = np.broadcast_to(np.diag(var), (*x0.shape[:-1], 6, 6)).astype(pos.dtype)
    return x0.astype(pos.dtype), p0.copy()


# ------------------------------------------------------------------------------------------------------------
# NumPy: the model and its Jacobian, vectorised over any leading axes.


def _skew(w):
    z = np.zeros_like(w[..., 0])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def _accel(v, w):
    speed = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    a = -K_D * speed * v + K_M * np.cross(w, v)
    a[..., 2] -= G
    return a, speed


def _accel_jac(v, w, speed, skew_w):
    """d a / d v = -k_d (|v| I + v v^T / |v|) + k_m [w]x: (..., 3, 3)."""
    outer = v[..., :, None] * v[..., None, :] / np.maximum(speed[..., None], 1e-12)
    eye = np.eye(3, dtype=v.dtype)
    return -K_D * (speed[..., None] * eye + outer) + K_M * skew_w


def rk4_with_jacobian(x, w, h):
    """One RK4 step of the flight over `h` and its exact Jacobian: `(x', A)`, (..., 6) and (..., 6, 6)."""
    skew_w = _skew(w)
    eye6 = np.broadcast_to(np.eye(6, dtype=x.dtype), (*x.shape[:-1], 6, 6))

    def f_and_jvp(xs, m):
        # f(x) = [v, a(v)]; J_f m = [m_v; (da/dv) m_v] with m_v the velocity rows of m.
        a, speed = _accel(xs[..., 3:], w)
        mv = m[..., 3:, :]
        return np.concatenate([xs[..., 3:], a], -1), np.concatenate(
            [mv, _accel_jac(xs[..., 3:], w, speed, skew_w) @ mv], -2
        )

    k1, j1 = f_and_jvp(x, eye6)
    k2, j2 = f_and_jvp(x + 0.5 * h * k1, eye6 + 0.5 * h * j1)
    k3, j3 = f_and_jvp(x + 0.5 * h * k2, eye6 + 0.5 * h * j2)
    k4, j4 = f_and_jvp(x + h * k3, eye6 + h * j3)
    return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4), eye6 + (h / 6) * (j1 + 2 * j2 + 2 * j3 + j4)


def numpy_ekf(pos: np.ndarray, spin: np.ndarray, dt: float):
    """The EKF over (N, T, 3) captures, vectorised over N: states (N, T, 6) and covariances (N, T, 6, 6)."""
    n, length, _ = pos.shape
    dtype = pos.dtype
    x, p = initial_state(pos, dt)
    q = process_noise(dt, dtype)
    r = (MEAS_STD**2 * np.eye(3)).astype(dtype)
    eye6 = np.eye(6, dtype=dtype)
    states = np.empty((n, length, 6), dtype)
    covs = np.empty((n, length, 6, 6), dtype)
    for k in range(length):
        if k > 0:
            x, a = rk4_with_jacobian(x, spin, dt)
            p = a @ p @ np.swapaxes(a, -1, -2) + q
        s = p[:, :3, :3] + r
        gain = p[:, :, :3] @ np.linalg.inv(s)
        x = x + (gain @ (pos[:, k] - x[:, :3])[..., None])[..., 0]
        i_kh = eye6 - np.concatenate([gain, np.zeros((n, 6, 3), dtype)], -1)
        p = i_kh @ p @ np.swapaxes(i_kh, -1, -2) + gain @ r @ np.swapaxes(gain, -1, -2)
        states[:, k] = x
        covs[:, k] = p
    return states, covs


def filterpy_ekf(pos: np.ndarray, spin: np.ndarray, dt: float):
    """filterpy's `ExtendedKalmanFilter`, one per trajectory, in a Python loop: states (N, T, 6)."""
    from filterpy.kalman import ExtendedKalmanFilter

    class BallEKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = self._x_next

    h_mat = np.hstack([np.eye(3), np.zeros((3, 3))])
    n, length, _ = pos.shape
    x0, p0 = initial_state(pos, dt)
    out = np.empty((n, length, 6))
    for i in range(n):
        kf = BallEKF(dim_x=6, dim_z=3)
        kf.x = x0[i][:, None].copy()
        kf.P = p0[i].copy()
        kf.Q = process_noise(dt)
        kf.R = MEAS_STD**2 * np.eye(3)
        for k in range(length):
            if k > 0:
                x_next, a = rk4_with_jacobian(kf.x[:, 0], spin[i], dt)
                kf._x_next = x_next[:, None]
                kf.F = a
                kf.predict()
            kf.update(pos[i, k][:, None], HJacobian=lambda x: h_mat, Hx=lambda x: x[:3])
            out[i, k] = kf.x[:, 0]
    return out


# ------------------------------------------------------------------------------------------------------------
# dynamax


def jax_flight_step(x, w, h):
    """One RK4 step of the flight, in JAX (the same arithmetic as `rk4_with_jacobian`'s state part)."""
    import jax.numpy as jnp

    def f(s):
        v = s[3:]
        a = -K_D * jnp.sqrt(jnp.sum(v * v)) * v + K_M * jnp.cross(w, v) - jnp.array([0.0, 0.0, G], s.dtype)
        return jnp.concatenate([v, a])

    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


def dynamax_ekf(dt: float, dtype, bounce: bool = False):
    """Jitted `(pos (N, T, 3), spin (N, 3)) -> (means (N, T, 6), covs (N, T, 6, 6))`: dynamax, vmapped."""
    import jax
    import jax.numpy as jnp
    from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, extended_kalman_filter

    import ppjax

    params = ppjax.BallParams().astype(dtype)
    q = jnp.asarray(process_noise(dt), dtype)
    r = jnp.asarray(MEAS_STD**2 * np.eye(3), dtype)
    h = jnp.asarray(dt, dtype)

    def one(pos, w):
        x0 = jnp.concatenate([pos[0], (pos[1] - pos[0]) / h])
        var = jnp.asarray([MEAS_STD**2] * 3 + [2 * MEAS_STD**2 / dt**2 + 1.0] * 3, dtype)
        if bounce:
            dynamics = lambda x: ppjax.step_with_bounce(params, x, w, h)[0]
        else:
            dynamics = lambda x: jax_flight_step(x, w, h)
        model = ParamsNLGSSM(
            initial_mean=x0,
            initial_covariance=jnp.diag(var),
            dynamics_function=dynamics,
            dynamics_covariance=q,
            emission_function=lambda x: x[:3],
            emission_covariance=r,
        )
        post = extended_kalman_filter(model, pos, output_fields=["filtered_means", "filtered_covariances"])
        return post.filtered_means, post.filtered_covariances

    return jax.jit(jax.vmap(one))
