"""Ball flight (eq. 1-4) and table rebound (eq. 5-6), differentiable, with the impact located inside the step.

A state is `[x, y, z, vx, vy, vz]` (m, m/s); a spin is `[wx, wy, wz]` (rad/s). Spin is constant in flight and
changes only at a bounce. Everything here is a pure function of arrays, so it can be jitted, vmapped and
differentiated (`jax.jacfwd` gives the exact Jacobian of a step, bounce included).

Integrator: classical RK4, with each interval split into steps of at most `max_step` (`step_lengths`). Against a
NumPy RK4 reference at 0.1 ms with a bisected impact (tests/test_physics.py), the largest position error after 1 s
of flight with a bounce and spins up to 600 rad/s is 2e-10 m at 5 ms steps, 4e-9 m at 10 ms, 6e-8 m at 20 ms and
2e-6 m at 50 ms (float64; float32 rounding adds ~2e-6 m). The paper's Euler step (`euler_step`) is 5e-2 m off at
5 ms: it is kept only as the printed reference of eq. 3-4. A step costs three RK4 evaluations (free flight, the
impact point, the flight after it), so 50 ms steps (the hitting-point prediction) are 10x cheaper than 5 ms steps
for the same time ahead at still negligible error.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from ._params import BallParams


def safe_norm(v: Float[Array, "3"]) -> Float[Array, ""]:
    """|v|, with a finite gradient (zero) at v = 0."""
    sq = jnp.sum(v * v)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _gravity(params: BallParams, like: Array) -> Float[Array, "3"]:
    return jnp.zeros(3, like.dtype).at[2].set(params.g)


def acceleration(params: BallParams, vel: Float[Array, "3"], spin: Float[Array, "3"]) -> Float[Array, "3"]:
    """Eq. 2 with the errata of NOTES.md item 1: `-k_d |v| v + k_m (w x v) - g e_z` [m/s^2]."""
    return -params.k_d * safe_norm(vel) * vel + params.k_m * jnp.cross(spin, vel) - _gravity(params, vel)


def _derivative(params, state, spin):
    return jnp.concatenate([state[3:], acceleration(params, state[3:], spin)])


def flight_step(
    params: BallParams, state: Float[Array, "6"], spin: Float[Array, "3"], dt: Float[Array, ""]
) -> Float[Array, "6"]:
    """Free flight (no table) over `dt` seconds by one classical Runge-Kutta 4 step."""
    k1 = _derivative(params, state, spin)
    k2 = _derivative(params, state + 0.5 * dt * k1, spin)
    k3 = _derivative(params, state + 0.5 * dt * k2, spin)
    k4 = _derivative(params, state + dt * k3, spin)
    return state + (dt / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


def euler_step(
    params: BallParams, state: Float[Array, "6"], spin: Float[Array, "3"], dt: Float[Array, ""]
) -> Float[Array, "6"]:
    """The paper's transition, eq. 3: `S[n] = A S[n-1] + B U`, i.e. one explicit Euler step of eq. 2."""
    vel = state[3:]
    return jnp.concatenate([state[:3] + dt * vel, vel + dt * acceleration(params, vel, spin)])


def printed_transition_matrix(
    params: BallParams, state: Float[Array, "6"], spin: Float[Array, "3"], dt: Float[Array, ""]
) -> Float[Array, "6 6"]:
    """The matrix A of eq. 4 as printed: it treats |v| as a constant, so it is not the Jacobian of `euler_step`."""
    wx, wy, wz = spin
    km_dt = params.k_m * dt
    a_d = 1 - params.k_d * safe_norm(state[3:]) * dt
    p = jnp.stack(
        [
            jnp.stack([a_d, -km_dt * wz, km_dt * wy]),
            jnp.stack([km_dt * wz, a_d, -km_dt * wx]),
            jnp.stack([-km_dt * wy, km_dt * wx, a_d]),
        ]
    )
    eye = jnp.eye(3, dtype=state.dtype)
    zero = jnp.zeros((3, 3), state.dtype)
    return jnp.block([[eye, dt * eye], [zero, p]])


def rebound(
    params: BallParams, vel: Float[Array, "3"], spin: Float[Array, "3"]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """Eq. 5-6 (NOTES.md item 7): velocity and spin just after a bounce from those just before."""
    vx, vy, vz = vel
    wx, wy, wz = spin
    p = params
    vel2 = jnp.stack([p.a1 * vx + p.a3 * wy, p.a2 * vy + p.a4 * wx, -p.e_z * vz])
    spin2 = jnp.stack([p.b1 * wx + p.b3 * vy, p.b2 * wy + p.b4 * vx, p.e_w * wz])
    return vel2, spin2


def _hermite_root(g0, r0, g1, r1, dt, active):
    """Root in [0, dt] of the cubic Hermite interpolant of `g` with values g0, g1 and rates r0, r1 at the ends.

    Scalar arithmetic only: this is the cheap first guess of an event time, from the two states a step already
    has. Over a step of 50 ms of flight its error is ~1e-7 s, which one Newton step on the flight map removes.
    """
    ok = active & (g0 != g1)
    s = jnp.clip(jnp.where(ok, g0 / jnp.where(ok, g0 - g1, 1.0), 0.0), 0.0, 1.0)  # the secant
    a0, a1 = r0 * dt, r1 * dt
    for _ in range(3):  # Newton on the cubic
        p = (2 * s**3 - 3 * s**2 + 1) * g0 + (s**3 - 2 * s**2 + s) * a0 + (3 * s**2 - 2 * s**3) * g1 + (s**3 - s**2) * a1
        dp = (6 * s**2 - 6 * s) * (g0 - g1) + (3 * s**2 - 4 * s + 1) * a0 + (3 * s**2 - 2 * s) * a1
        dp = jnp.where(ok & (dp != 0), dp, 1.0)
        s = jnp.clip(s - jnp.where(ok, p / dp, 0.0), 0.0, 1.0)
    return s * dt


def solve_event_time(event, flow, rate, tau0, dt, active, iters=0):
    """The time `tau` in [0, dt] where `event(flow(tau))` is zero, and the state `flow(tau)` there.

    **Arguments:** `event(state) -> scalar`; `flow(tau) -> state`; `rate(state)` the state's time derivative;
    `tau0` a first guess; `iters` Newton iterations on stopped values before the last one.

    The last Newton step is taken with gradients, from a stopped time: `d tau = -d event / event'`, the
    implicit-function derivative, exact at convergence and continuous as the event moves across a step boundary.
    The state at `tau` is the first-order expansion from that last Newton point, so it costs no further flow.
    """

    def value_and_rate(tau):
        s = flow(tau)
        s_dot = rate(s)
        value, value_dot = jax.jvp(event, (s,), (s_dot,))
        # Guard the division: where the event is not active (or the rate vanishes) the result is unused.
        return s, s_dot, value, jnp.where(active & (jnp.abs(value_dot) > 0), value_dot, 1.0)

    tau = lax.stop_gradient(tau0)
    for _ in range(iters):
        _, _, value, value_dot = lax.stop_gradient(value_and_rate(tau))
        tau = jnp.clip(tau - value / value_dot, 0.0, lax.stop_gradient(dt))
    s, s_dot, value, value_dot = value_and_rate(tau)
    new_tau = jnp.clip(tau - value / value_dot, 0.0, dt)
    return new_tau, s + s_dot * (new_tau - tau)


def step(
    params: BallParams, state: Float[Array, "6"], spin: Float[Array, "3"], dt: Float[Array, ""]
) -> tuple[Float[Array, "6"], Float[Array, "3"], Bool[Array, ""]]:
    """One sample step over `dt`: flight, and the rebound at the impact instant located inside the step.

    The ball bounces when its centre comes down through `table_height + ball_radius` inside the table's extent;
    outside the extent it falls through. The impact time comes from a cubic Hermite guess on the step's two end
    states refined by one Newton step on the flight map: three RK4 evaluations per step in all.

    **Returns:** the state and spin after `dt`, and whether it bounced.
    """
    contact = params.table_height + params.ball_radius
    free = flight_step(params, state, spin, dt)
    z0 = state[2] - contact
    z1 = free[2] - contact
    # A state that starts a little below the contact height while still coming down (a filtered state can, from
    # noise) bounces at once, rather than falling through the table.
    sunk = (z0 < 0) & (z0 > -params.ball_radius) & (state[5] < 0)
    crossing = ((z0 >= 0) | sunk) & (z1 < 0)
    tau0 = jnp.where(sunk, 0.0, _hermite_root(z0, state[5], z1, free[5], dt, crossing))
    tau, impact = solve_event_time(
        lambda s: s[2] - contact,
        lambda tau: flight_step(params, state, spin, tau),
        lambda s: _derivative(params, s, spin),
        tau0,
        dt,
        crossing,
    )
    x, y = impact[0], impact[1]
    inside = (x >= params.table_x[0]) & (x <= params.table_x[1]) & (y >= params.table_y[0]) & (y <= params.table_y[1])
    bounced = crossing & inside
    vel2, spin2 = rebound(params, impact[3:], spin)
    after = flight_step(params, jnp.concatenate([impact[:3], vel2]), spin2, dt - tau)
    return jnp.where(bounced, after, free), jnp.where(bounced, spin2, spin), bounced


def step_lengths(dt: Float[Array, ""], max_step: float, n_steps: int) -> Float[Array, " n_steps"]:
    """Split an interval `dt` into `n_steps` step lengths: whole steps of `max_step`, one partial step, then zeros.

    An interval longer than `n_steps * max_step` (a gap in the captures) is split into `n_steps` equal steps
    instead, so that the scan stays bounded; RK4 stays accurate to well below a millimetre up to ~50 ms steps.
    """
    h = jnp.maximum(max_step, dt / n_steps)
    start = h * jnp.arange(n_steps, dtype=dt.dtype)
    return jnp.clip(dt - start, 0.0, h)


def propagate(
    params: BallParams,
    state: Float[Array, "6"],
    spin: Float[Array, "3"],
    dt: Float[Array, ""],
    *,
    max_step: float = 0.005,
    n_steps: int = 4,
) -> tuple[Float[Array, "6"], Float[Array, "3"], Bool[Array, ""]]:
    """Propagate over `dt` seconds by `step`s of at most `max_step` (see `step_lengths`).

    **Returns:** state and spin after `dt`, and whether the ball bounced on the way.
    """

    def body(carry, h):
        s, w, b = carry
        s, w, bounced = step(params, s, w, h)
        return (s, w, b | bounced), None

    (state, spin, bounced), _ = lax.scan(
        body, (state, spin, jnp.zeros((), bool)), step_lengths(dt, max_step, n_steps)
    )
    return state, spin, bounced


def simulate(
    params: BallParams,
    state0: Float[Array, "6"],
    spin0: Float[Array, "3"],
    times: Float[Array, " T"],
    *,
    max_step: float = 0.005,
    n_steps: int = 2,
) -> tuple[Float[Array, "T 6"], Float[Array, "T 3"]]:
    """Simulate a ball from `state0`, `spin0` at `times[0]` and sample it at every time in `times`.

    **Arguments:**

    - `params`: the ball model.
    - `state0`: (6,) initial x, y, z [m], vx, vy, vz [m/s] at `times[0]`.
    - `spin0`: (3,) initial spin [rad/s].
    - `times`: (T,) ascending sample times [s].
    - `max_step`, `n_steps`: each interval is integrated in `n_steps` RK4 steps of at most `max_step` [s].

    **Returns:** `(states, spins)`, (T, 6) and (T, 3), with `states[0] = state0`. jit- and vmap-compatible.
    """
    state0 = jnp.asarray(state0)
    params = params.astype(state0.dtype)
    spin0 = jnp.asarray(spin0, state0.dtype)
    times = jnp.asarray(times, state0.dtype)

    def body(carry, dt):
        s, w = carry
        s, w, _ = propagate(params, s, w, dt, max_step=max_step, n_steps=n_steps)
        return (s, w), (s, w)

    _, (states, spins) = lax.scan(body, (state0, spin0), jnp.diff(times))
    return jnp.concatenate([state0[None], states]), jnp.concatenate([spin0[None], spins])
