"""Ball flight (eq. 1-4) and table rebound (eq. 5-6, or a friction model), differentiable, with the impact located inside the step.

A state is `[x, y, z, vx, vy, vz]` (m, m/s); a spin is `[wx, wy, wz]` (rad/s). Spin is constant in flight and
changes only at a bounce. Everything here is a pure function of arrays, so it can be jitted, vmapped and
differentiated (`jax.jacfwd` gives the exact Jacobian of a step, bounce included).

Integrator: classical RK4, with each interval split into steps of at most `max_step` (`step_lengths`). Against a
NumPy RK4 reference at 0.1 ms with a bisected impact (tests/test_physics.py), the largest position error after 1 s
of flight with a bounce and spins up to 600 rad/s is 2e-10 m at 5 ms steps, 4e-9 m at 10 ms, 6e-8 m at 20 ms and
2e-6 m at 50 ms (float64; float32 rounding adds ~2e-6 m). The paper's Euler step (`euler_step`) is 5e-2 m off at
5 ms: it is kept only as the printed reference of eq. 3-4. A step costs two RK4 evaluations (the flight to the
impact, or to the end of the step, and the flight after it), so 50 ms steps (the hitting-point prediction) are 10x
cheaper than 5 ms steps for the same time ahead at still negligible error.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.typing import ArrayLike
from jaxtyping import Array, Bool, Float

from .branch import branch_if
from .params import BallParams


@jax.custom_jvp
def safe_norm(v: Float[Array, "3"]) -> Float[Array, ""]:
    """|v|, with a finite derivative (zero) at v = 0.

    Its derivative is written out (`v . dv / |v|`) rather than traced through the square root: under `jacfwd` of a
    step that is the cheapest form XLA's CPU backend gets (its timing: benchmarks/results/design_choices.md; the
    primal step unchanged), and it keeps the `where` guard out of the tangents. The tangent's dot product is
    unrolled: under `jacfwd` a `vdot` with batched tangents is a batched matrix-vector product, which XLA's CPU
    backend runs as a library call of its own per RK4 stage instead of fusing it (design_choices.md).
    """
    sq = jnp.vdot(v, v)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


@safe_norm.defjvp
def _safe_norm_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    norm = safe_norm(v)
    positive = norm > 0
    v_dv = v[0] * dv[0] + v[1] * dv[1] + v[2] * dv[2]
    return norm, jnp.where(positive, v_dv / jnp.where(positive, norm, 1.0), 0.0)


def _gravity(params: BallParams, like: Array) -> Float[Array, "3"]:
    return jnp.zeros(3, like.dtype).at[2].set(params.g)


def acceleration(params: BallParams, vel: Float[Array, "3"], spin: Float[Array, "3"]) -> Float[Array, "3"]:
    """Eq. 2 with erratum 1 of docs/model.md: `-k_d |v| v + k_m (w x v) - g e_z` [m/s^2]."""
    return -params.k_d * safe_norm(vel) * vel + params.k_m * jnp.cross(spin, vel) - _gravity(params, vel)


def _derivative(params, state, spin):
    return jnp.concatenate([state[3:], acceleration(params, state[3:], spin)])


def contact_height(params: BallParams) -> Float[Array, ""]:
    """The ball centre's height at a bounce [m]: `table_height + ball_radius + contact_offset`."""
    return params.table_height + params.ball_radius + params.contact_offset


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
    """Velocity and spin just after a bounce from those just before, by the model `params.rebound` names.

    The choice is static (a Python string), so a compiled step holds one model's arithmetic only:

    - `"linear"`: eq. 5-6 (`linear_rebound`);
    - `"friction"`: contact-point friction with sliding and rolling (`friction_rebound`);
    - `"speed"`: eq. 5-6 with restitution and tangential retention depending on the impact (`speed_rebound`);
    - `"learned"`: the speed model plus the learned correction `params.residual` (`learned_rebound`).
    """
    return _REBOUNDS[params.rebound](params, vel, spin)


def linear_rebound(
    params: BallParams, vel: Float[Array, "3"], spin: Float[Array, "3"]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """Eq. 5-6 (docs/model.md, section 2): velocity and spin just after a bounce from those just before."""
    return _linear(params, vel, spin, params.a1, params.a2, params.e_z)


def _linear(p, vel, spin, a1, a2, e_z):
    vx, vy, vz = vel
    wx, wy, wz = spin
    vel2 = jnp.stack([a1 * vx + p.a3 * wy, a2 * vy + p.a4 * wx, -e_z * vz])
    spin2 = jnp.stack([p.b1 * wx + p.b3 * vy, p.b2 * wy + p.b4 * vx, p.e_w * wz])
    return vel2, spin2


# The reference impact of `speed_rebound`: there its coefficients are eq. 5's.
SPEED_REF = 3.0  # normal impact speed [m/s]
SINE_REF = 0.5  # sine of the incidence |v_z| / |v|
KICK_FLOOR = 1e-3  # [m/s] of velocity along the table, below which the sidespin kick fades out


def speed_rebound(
    params: BallParams, vel: Float[Array, "3"], spin: Float[Array, "3"]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """Eq. 5-6 with coefficients depending on the impact: the normal restitution on the normal impact speed,
    `e_z + e_zv (|v_z| - 3 m/s)`; the tangential retention on the incidence, `a_i + a_angle (|v_z| / |v| -
    0.5)`; and a sidespin kick, the tangential velocity gaining `a_side w_z` across the direction of travel
    (`a_side w_z (z x v_h) / |v_h|`, `v_h` the velocity along the table). The other terms as eq. 5-6. A ball's
    restitution falls with impact speed, a steep impact grips (rolls) where a grazing one slides, and a ball
    spinning about the vertical leaves the table pushed sideways; with `e_zv = a_angle = a_side = 0` it is eq.
    5-6 exactly."""
    speed_n = jnp.abs(vel[2])
    sine = speed_n / jnp.maximum(safe_norm(vel), jnp.finfo(vel.dtype).tiny)
    e_z = params.e_z + params.e_zv * (speed_n - SPEED_REF)
    grip = params.a_angle * (sine - SINE_REF)
    vel2, spin2 = _linear(params, vel, spin, params.a1 + grip, params.a2 + grip, e_z)
    across = jnp.stack([-vel[1], vel[0], jnp.zeros_like(vel[0])])  # z x v_h
    tangential = safe_norm(across)  # |z x v_h| = |v_h|
    # Below KICK_FLOOR the direction of travel is undefined: the kick fades out with |v_h| instead of turning
    # on a division by nearly zero (its value and derivatives stay bounded, in float32 too).
    kick = params.a_side * spin[2] / jnp.maximum(tangential, KICK_FLOOR)
    return vel2 + kick * across, spin2


def friction_rebound(
    params: BallParams, vel: Float[Array, "3"], spin: Float[Array, "3"]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """A rigid hollow ball (I = 2/3 m r^2) bouncing with Coulomb friction at its contact point (Nakashima et
    al. 2010): normal restitution `e_z`, friction `mu`, spin about the normal kept by `e_w`.

    The normal impulse is `J_n = (1 + e_z) m |v_z|`. The contact point's tangential (slip) velocity is
    `u = (v_x - r w_y, v_y + r w_x)`; a tangential impulse `J` changes it by `(1/m + r^2/I) J = 5/2 J / m`, so
    the impulse that stops it (the ball leaves rolling) is `-2/5 m u`. Friction gives at most `mu J_n` against
    the slip, so

        J = -m alpha u,    alpha = min(mu (1 + e_z) |v_z| / |u|, 2/5)

    (sliding throughout the contact, or rolling at its end: Rémond et al. 2023 find table tennis balls leave a
    hard surface rolling over a wide range of incidence), and `v_t += J / m`, `w += (r_c x J) / I` with `r_c =
    -r e_z`. In the coefficients of eq. 5-6: `a1 = a2 = 1 - alpha`, `a3 = -a4 = alpha r`, `b1 = b2 = 1 - 3 alpha
    / 2`, `b4 = -b3 = 3 alpha / (2 r)`. The switch is a `min`: the result is continuous in every input, its
    derivative piecewise smooth, and the sliding branch's division is guarded where its slip is zero (rolling).
    """
    r = params.ball_radius
    vx, vy, vz = vel
    wx, wy, wz = spin
    slip = jnp.stack([vx - r * wy, vy + r * wx])
    slip_norm = safe_norm(jnp.concatenate([slip, jnp.zeros((1,), slip.dtype)]))
    limit = params.mu * (1 + params.e_z) * jnp.abs(vz)  # the most friction can change the slip, / m
    sliding = limit < 0.4 * slip_norm
    alpha = jnp.where(sliding, limit / jnp.where(sliding, slip_norm, 1.0), 0.4)
    dv = -alpha * slip  # J / m
    vel2 = jnp.stack([vx + dv[0], vy + dv[1], -params.e_z * vz])
    # w += (r_c x J) / I = (-r e_z x J) / (2/3 m r^2) = 3 / (2 r) (J_y, -J_x, 0) / m
    spin2 = jnp.stack([wx + 1.5 * dv[1] / r, wy - 1.5 * dv[0] / r, params.e_w * wz])
    return vel2, spin2


def learned_rebound(
    params: BallParams, vel: Float[Array, "3"], spin: Float[Array, "3"]
) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """`speed_rebound` plus the correction of `params.residual` (`ReboundResidual`), a small network of the
    incoming velocity and spin in the frame of the ball's travel: the physics where it holds, a fitted
    correction where the recorded bounces leave it off. An unfitted residual corrects nothing."""
    vel2, spin2 = speed_rebound(params, vel, spin)
    dvel, dspin = params.residual.correction(vel, spin)
    return vel2 + dvel, spin2 + dspin


_REBOUNDS = {
    "linear": linear_rebound,
    "friction": friction_rebound,
    "speed": speed_rebound,
    "learned": learned_rebound,
}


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

    def stopped_newton(_, tau):
        _, _, value, value_dot = lax.stop_gradient(value_and_rate(tau))
        return jnp.where(active, jnp.clip(tau - value / value_dot, 0.0, lax.stop_gradient(dt)), tau)

    tau = lax.stop_gradient(tau0)
    # One loop body: the flow (a whole step, bounce included) is in the program once, not once per iteration.
    if iters:
        tau = lax.fori_loop(0, iters, stopped_newton, tau)
    s, s_dot, value, value_dot = value_and_rate(tau)
    new_tau = jnp.where(active, jnp.clip(tau - value / value_dot, 0.0, dt), tau)
    return new_tau, s + s_dot * (new_tau - tau)


def impact_guess(
    params: BallParams, state: Float[Array, "6"], spin: Float[Array, "3"], dt: Float[Array, ""]
) -> tuple[Bool[Array, ""], Float[Array, ""]]:
    """Whether the ball comes down to the table's height within `dt` over the table (give or take a margin:
    `step_with_bounce` checks the extent at the located impact), and when: the root of its height to third order in time
    (`dt` when there is none)."""
    z0, vz = state[2] - contact_height(params), state[5]
    accel = lambda v: acceleration(params, v, spin)
    a0 = accel(state[3:])
    az, jz = (a[2] for a in jax.jvp(accel, (state[3:],), (a0,)))  # d2z/dt2, d3z/dt3
    height = lambda tau: z0 + tau * (vz + tau * (az / 2 + tau * jz / 6))  # to third order in time
    # A state that starts a little below the contact height while still coming down (a filtered state can, from
    # noise, or a previous step that just missed the impact) bounces at once, rather than falling through.
    sunk = (z0 < 0) & (z0 > -params.ball_radius) & (vz < 0)
    crossing = ((z0 >= 0) | sunk) & (height(dt) < 0)
    # Its root in [0, dt]: the quadratic's (in the form stable for small z0), then Newton on the cubic.
    disc = vz**2 - 2 * az * z0
    denom = jnp.sqrt(jnp.where(disc > 0, disc, 0.0)) - vz
    tau = jnp.clip(2 * z0 / jnp.where(crossing & (denom > 0), denom, 1.0), 0.0, dt)
    for _ in range(2):
        rate = vz + tau * (az + tau * jz / 2)
        tau = jnp.clip(tau - height(tau) / jnp.where(crossing & (rate < 0), rate, -1.0), 0.0, dt)
    tau = jnp.where(sunk, 0.0, tau)
    # A ball that comes down beside the table falls through: its step is the flight alone. Most such steps are
    # balls past the table's end (2.7 of the 3.7 per bench_ekf trajectory), and a batch branches on any of its
    # balls (`step_with_bounce`). The margin bounds the horizontal flight's departure from a straight line over the
    # step, 0.5 |a| dt^2, twice over (|a| by the sum of the components), plus the ball's radius.
    xy = state[:2] + tau * state[3:5]
    margin = params.ball_radius + (jnp.abs(a0[0]) + jnp.abs(a0[1])) * dt**2
    crossing = crossing & _over_table(params, xy, margin)
    return crossing, jnp.where(crossing, tau, dt)


def _over_table(params: BallParams, xy: Float[Array, "2"], margin=0.0) -> Bool[Array, ""]:
    """Whether the point `xy` [m] lies within the table's extent, widened by `margin` [m] on every side."""
    return (
        (xy[0] >= params.table_x[0] - margin)
        & (xy[0] <= params.table_x[1] + margin)
        & (xy[1] >= params.table_y[0] - margin)
        & (xy[1] <= params.table_y[1] + margin)
    )


def step_with_bounce(
    params: BallParams,
    state: Float[Array, "6"],
    spin: Float[Array, "3"],
    dt: Float[Array, ""],
    *,
    branch: bool | str | tuple[str, ...] = False,
) -> tuple[Float[Array, "6"], Float[Array, "3"], Bool[Array, ""]]:
    """One sample step over `dt`: flight, and the rebound at the impact instant located inside the step.

    The ball bounces when its centre comes down through `contact_height` inside the table's extent;
    outside the extent it falls through. Two RK4 evaluations: the flight to the impact (to the end of the step
    when there is none), then the rest of the step after the rebound (a zero-length step when there is none).
    Whether and when the ball reaches the table comes from its height to third order in time (the fourth-order
    term is ~1e-9 m over 5 ms, 3e-5 m over 50 ms), refined by one Newton step on the flight map, taken with
    gradients (the implicit-function derivative of the impact time).

    `branch` chooses how the step skips the bounce's arithmetic where no impact is possible, always with the same
    result: `False` computes it and selects; `True` runs only the path the step needs (`lax.cond`: the flight
    alone when the ball cannot reach the table within `dt`), for one trajectory (a faster `Tracker.update`:
    docs/performance.md); under `vmap` a cond on a batched predicate would run both paths and select, which costs more
    than the bounce path alone. So a batch names its vmapped axis instead (`branch="rows"` under
    `jax.vmap(..., axis_name="rows")`): the step then runs the flight alone for the whole batch when no ball of
    it can reach the table (the predicate is reduced over the axis, so the cond stays a branch).

    **Returns:** the state and spin after `dt`, and whether it bounced.
    """
    x, bounced = joint_step(params, jnp.concatenate([state, spin]), dt, branch=branch)
    return x[:6], x[6:], bounced


def joint_step(
    params: BallParams,
    x: Float[Array, "9"],
    dt: Float[Array, ""],
    *,
    branch: bool | str | tuple[str, ...] = False,
    guess: bool = False,
) -> tuple[Float[Array, "9"], Bool[Array, ""]] | tuple[Float[Array, "9"], Bool[Array, ""], Float[Array, ""]]:
    """`step_with_bounce` on the joint vector `[state, spin]`. Its branch takes and returns that one buffer, so no kernels of
    their own cut it into state and spin before the branch and join them after (design_choices.md).

    The branch holds the impact alone (`_impact`: located, and the rebound): it hands the flight that ends the
    step its start, spin and length, which without an impact are the step's own, so that flight is one RK4 step
    in the program, taken after the branch, not one inside each of its two sides (the compiled step's size is
    what a new process pays to load it). `guess=True` also returns `impact_guess`'s time of the impact (`dt`
    where there is none), which Part B's search keeps for its first bounce rather than guessing it again."""
    crossing, tau0 = impact_guess(params, x[:6], x[6:], dt)
    start, length, bounced = branch_if(
        branch,
        crossing,
        lambda: _impact(params, x, dt, crossing, tau0, branch),
        lambda: (x, dt, jnp.zeros((), bool)),
    )
    x2 = joint_flight(params, start, length)
    return (x2, bounced, tau0) if guess else (x2, bounced)


def joint_flight(params: BallParams, x: Float[Array, "9"], dt: Float[Array, ""]) -> Float[Array, "9"]:
    """`flight_step` on the joint vector `[state, spin]` (the spin is constant in flight)."""
    return jnp.concatenate([flight_step(params, x[:6], x[6:], dt), x[6:]])


def _impact(params, x, dt, crossing, tau0, branch=False):
    """The flight that ends a step of `joint_step` from `impact_guess`'s `(crossing, tau0)`: `(start, length,
    bounced)`, with `start` the joint state just after the impact and `length` the rest of the step where the
    ball bounces, else the step's start and `dt`.

    The rebound is a branch of its own (`branch_if`): beyond skipping it where no ball bounced, its result is
    then a buffer, where XLA's CPU backend otherwise recomputes the rebound (and the event's derivative) inside
    the last RK4 stage for every element it touches."""
    state, spin = x[:6], x[6:]
    contact = contact_height(params)
    tau, impact = solve_event_time(
        lambda s: s[2] - contact,
        lambda tau: flight_step(params, state, spin, tau),
        lambda s: _derivative(params, s, spin),
        tau0,
        dt,
        crossing,
    )
    bounced = crossing & _over_table(params, impact[:2])

    def rebounded():
        vel2, spin2 = rebound(params, impact[3:], spin)
        mid = jnp.where(bounced, jnp.concatenate([impact[:3], vel2]), impact)
        return mid, jnp.where(bounced, spin2, spin)

    mid, spin = branch_if(branch, bounced, rebounded, lambda: (impact, spin))
    # An impact guessed over the table's margin but located beside it is none: the step is then the flight over
    # `dt` from its start, as `joint_flight` computes it, so that neither its value nor its derivatives depend on
    # the located time (split at it, a long step's RK4 error would, and Part B's covariance steps are long).
    start = jnp.where(bounced, jnp.concatenate([mid, spin]), x)
    return start, jnp.where(bounced, dt - tau, dt), bounced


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
    """Propagate over `dt` seconds by `step_with_bounce` steps of at most `max_step` (see `step_lengths`).

    **Returns:** state and spin after `dt`, and whether the ball bounced on the way.
    """
    if n_steps == 1:  # one step, no inner scan: a nested one makes `integrate`'s reverse mode dearer
        return step_with_bounce(params, state, spin, step_lengths(dt, max_step, 1)[0])

    def body(carry, h):
        s, w, b = carry
        s, w, bounced = step_with_bounce(params, s, w, h)
        return (s, w, b | bounced), None

    (state, spin, bounced), _ = lax.scan(
        body, (state, spin, jnp.zeros((), bool)), step_lengths(dt, max_step, n_steps)
    )
    return state, spin, bounced


def integrate(
    params: BallParams,
    state0: Float[ArrayLike, "6"],
    spin0: Float[ArrayLike, "3"],
    times: Float[ArrayLike, " T"],
    *,
    max_step: float = 0.005,
    n_steps: int = 2,
    bounces: bool = False,
) -> (
    tuple[Float[Array, "T 6"], Float[Array, "T 3"]]
    | tuple[Float[Array, "T 6"], Float[Array, "T 3"], Bool[Array, " T-1"]]
):
    """Integrate one ball's flight from `state0`, `spin0` at `times[0]`, sampled at every time in `times`
    (synthetic shots with their captures and truth: `simulate`).

    **Arguments:**

    - `params`: the ball model.
    - `state0`: (6,) initial x, y, z [m], vx, vy, vz [m/s] at `times[0]`.
    - `spin0`: (3,) initial spin [rad/s].
    - `times`: (T,) ascending sample times [s].
    - `max_step`, `n_steps`: each interval is integrated in `n_steps` RK4 steps of at most `max_step` [s]
      (`n_steps=1`: one `step_with_bounce` per interval, however long).
    - `bounces`: also return (T - 1,) bool, whether the ball bounced in each interval.

    **Returns:** `(states, spins)`, (T, 6) and (T, 3), with `states[0] = state0` (and the bounces, with
    `bounces=True`). jit- and vmap-compatible.
    """
    state0 = jnp.asarray(state0)
    params = params.astype(state0.dtype)
    spin0 = jnp.asarray(spin0, state0.dtype)
    times = jnp.asarray(times, state0.dtype)

    def body(carry, dt):
        s, w = carry
        s, w, bounced = propagate(params, s, w, dt, max_step=max_step, n_steps=n_steps)
        return (s, w), (s, w, bounced)

    _, (states, spins, bounced) = lax.scan(body, (state0, spin0), jnp.diff(times))
    out = jnp.concatenate([state0[None], states]), jnp.concatenate([spin0[None], spins])
    return (*out, bounced) if bounces else out
