"""ppjax._model.physics against independent references: closed forms, a plain-NumPy RK4 at 0.1 ms with the impact
bisected, hand-written Jacobians, finite differences, and continuity in the sampling phase."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DTYPE_F32_SLOW, DTYPE_IDS, tree_allclose
from jax.flatten_util import ravel_pytree

from ppjax._compat import enable_x64
from ppjax._model import physics as ph
from ppjax._model.params import BallParams, params_to_dict

# One jitted integrate, shared by the tests: calls with the same shapes, dtypes and step options reuse one
# compilation (parameter values are arguments, not constants).
sim = jax.jit(ph.integrate, static_argnames=("max_step", "n_steps"))

# 1 s at 200 Hz: the grid of most tests (one compilation per dtype).
TIMES = np.arange(201) * 0.005


def _arr(x, dtype):
    return jnp.asarray(np.asarray(x, dtype=np.float64), dtype)


# ----------------------------------------------------------------------------------------------------------
# The independent reference: plain NumPy, vectorised over shots.
# ----------------------------------------------------------------------------------------------------------


def _np_derivative(p, s, w):
    v = s[:, 3:]
    speed = np.sqrt(np.sum(v * v, axis=1, keepdims=True))
    w_cross_v = np.stack(
        [
            w[:, 1] * v[:, 2] - w[:, 2] * v[:, 1],
            w[:, 2] * v[:, 0] - w[:, 0] * v[:, 2],
            w[:, 0] * v[:, 1] - w[:, 1] * v[:, 0],
        ],
        axis=1,
    )
    acc = -p["k_d"] * speed * v + p["k_m"] * w_cross_v
    acc[:, 2] -= p["g"]
    return np.concatenate([v, acc], axis=1)


def np_rk4(p, s, w, h):
    k1 = _np_derivative(p, s, w)
    k2 = _np_derivative(p, s + 0.5 * h * k1, w)
    k3 = _np_derivative(p, s + 0.5 * h * k2, w)
    k4 = _np_derivative(p, s + h * k3, w)
    return s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def np_rebound(p, v, w):
    """Eq. 5-6 as in docs/model.md, section 2."""
    v2 = np.array([p["a1"] * v[0] + p["a3"] * w[1], p["a2"] * v[1] + p["a4"] * w[0], -p["e_z"] * v[2]])
    w2 = np.array([p["b1"] * w[0] + p["b3"] * v[1], p["b2"] * w[1] + p["b4"] * v[0], p["e_w"] * w[2]])
    return v2, w2


def reference(p, s0, w0, times, flight=np_rk4, h_max=1e-4, tol=1e-12):
    """Shots (S, 6), (S, 3) from `times[0]` sampled at `times`, by `flight` steps of at most `h_max`.

    In a step where the centre comes down through the contact height, the impact instant is bisected to `tol`
    (tighter than the 1e-10 s asked for, so that it does not limit the comparison: 1e-10 s is ~3e-10 m here,
    the size of the RK4 error at 5 ms); inside the table the rebound applies and the flight finishes the step.

    **Returns:** states (S, T, 6), spins (S, T, 3), and the impacts as (shot, time, position) triples.
    """
    s, w = np.array(s0, dtype=np.float64), np.array(w0, dtype=np.float64)
    contact = p["table_height"] + p["ball_radius"]
    (x_lo, x_hi), (y_lo, y_hi) = p["table_x"], p["table_y"]
    out, spins, impacts = [s.copy()], [w.copy()], []
    for t0, t1 in zip(times[:-1], times[1:]):
        n = max(1, math.ceil((t1 - t0) / h_max - 1e-9))
        h = (t1 - t0) / n
        for j in range(n):
            new = np.array(flight(p, s, w, h))
            for i in np.flatnonzero((s[:, 2] >= contact) & (new[:, 2] < contact)):
                si, wi = s[i : i + 1], w[i : i + 1]
                lo, hi = 0.0, h
                while hi - lo > tol:
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if flight(p, si, wi, mid)[0, 2] >= contact else (lo, mid)
                tau = 0.5 * (lo + hi)
                hit = np.asarray(flight(p, si, wi, tau))[0]
                if x_lo <= hit[0] <= x_hi and y_lo <= hit[1] <= y_hi:
                    v2, w[i] = np_rebound(p, hit[3:], wi[0])
                    new[i] = flight(p, np.concatenate([hit[:3], v2])[None], w[i : i + 1], h - tau)[0]
                    impacts.append((int(i), t0 + j * h + tau, hit[:3]))
            s = new
        out.append(s.copy())
        spins.append(w.copy())
    return np.stack(out, axis=1), np.stack(spins, axis=1), impacts


def random_shots(n=8, seed=0):
    """Shots from behind the near end towards the far half; spins of random direction, up to 600 rad/s."""
    rng = np.random.default_rng(seed)
    s0 = np.stack(
        [
            rng.uniform(-1.5, -1.2, n),
            rng.uniform(-0.3, 0.3, n),
            rng.uniform(0.2, 0.4, n),
            rng.uniform(5, 8, n),
            rng.uniform(-1, 1, n),
            rng.uniform(0.5, 1.5, n),
        ],
        axis=1,
    )
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    magnitude = np.concatenate([[600.0], rng.uniform(0, 600, n - 1)])
    return s0, direction * magnitude[:, None]


@pytest.fixture(scope="module")
def shots():
    s0, w0 = random_shots()
    p = params_to_dict(BallParams())
    states, _, impacts = reference(p, s0, w0, TIMES)
    return s0, w0, states, impacts


# ----------------------------------------------------------------------------------------------------------
# Closed forms
# ----------------------------------------------------------------------------------------------------------


def parabola(p, s0, w0, times):
    """k_d = k_m = 0: exact piecewise parabolas, the rebound at the contact height inside the table."""
    contact = p["table_height"] + p["ball_radius"] + p["contact_offset"]
    g = p["g"]
    segments = []  # (start time, state, spin)
    t_s, s, w = times[0], np.array(s0, float), np.array(w0, float)
    while t_s <= times[-1]:
        segments.append((t_s, s, w))
        h = s[2] - contact
        if h < -1e-12:  # below the table (after a rebound the ball starts at the contact height, to rounding)
            break
        tau = (s[5] + math.sqrt(s[5] ** 2 + 2 * g * max(h, 0.0))) / g
        hit = np.concatenate([s[:3] + tau * s[3:] - [0, 0, g * tau**2 / 2], s[3:] - [0, 0, g * tau]])
        (x_lo, x_hi), (y_lo, y_hi) = p["table_x"], p["table_y"]
        if not (x_lo <= hit[0] <= x_hi and y_lo <= hit[1] <= y_hi):
            break
        v2, w = np_rebound(p, hit[3:], w)
        t_s, s = t_s + tau, np.concatenate([hit[:3], v2])
    out = []
    for t in times:
        t_s, s, w = [seg for seg in segments if seg[0] <= t][-1]
        tau = t - t_s
        out.append(np.concatenate([s[:3] + tau * s[3:] - [0, 0, g * tau**2 / 2], s[3:] - [0, 0, g * tau]]))
    return np.stack(out), len(segments) - 1


@pytest.mark.parametrize(
    "bounce, offset",
    [(False, 0.0), (True, 0.0), (True, -0.006)],
    ids=["free", "bounce", "bounce-lower-contact"],
)
def test_parabola_without_air(dtype, bounce, offset):
    # `contact_offset` moves the rebound below the rigid contact (the free flights of a real bounce meet there).
    params = BallParams(k_d=0.0, k_m=0.0, contact_offset=offset)
    s0 = [-1.2, 0.1, 0.3, 4.0, -0.5, 1.0] if bounce else [-1.2, 0.1, 8.0, 4.0, -0.5, 1.0]
    w0 = [100.0, -250.0, 50.0]
    exact, n_bounces = parabola(params_to_dict(params), s0, w0, TIMES)
    assert n_bounces == (2 if bounce else 0)
    states, _ = sim(params, _arr(s0, dtype), _arr(w0, dtype), _arr(TIMES, dtype))
    assert states.dtype == dtype
    # RK4 is exact for a constant acceleration and Newton on the quadratic impact converges to rounding, so
    # only rounding is left, on states of order 1-10 over 200 steps: measured 1e-14 in float64, 1e-5 in
    # float32 (6e-8 relative per operation).
    atol = 1e-11 if dtype == np.float64 else 5e-5
    np.testing.assert_allclose(np.asarray(states, np.float64), exact, rtol=0, atol=atol)


def test_drag_only_speed_law(dtype):
    k_d, v0 = 0.13, 10.0
    params = BallParams(g=0.0, k_m=0.0)
    u = np.array([math.cos(0.4), math.sin(0.4), 0.0])
    s0 = np.concatenate([[-1.0, 0.0, 1.0], v0 * u])
    states, _ = sim(params, _arr(s0, dtype), _arr([30.0, -20.0, 10.0], dtype), _arr(TIMES, dtype))
    states = np.asarray(states, np.float64)
    # Exact: |v| = v0 / (1 + k_d v0 t) along u, distance ln(1 + k_d v0 t) / k_d.
    speed = v0 / (1 + k_d * v0 * TIMES)
    dist = np.log1p(k_d * v0 * TIMES) / k_d
    # RK4 at 5 ms: the global error is ~ (k_d v0 h)^4 v0 t ~ 1e-10 (measured 8e-11 m/s, 2e-10 m); float32
    # rounding adds ~1e-7 relative per step (measured 4e-6 m/s over 200 steps).
    atol = 1e-9 if dtype == np.float64 else 3e-5
    np.testing.assert_allclose(np.linalg.norm(states[:, 3:], axis=1), speed, rtol=0, atol=atol)
    np.testing.assert_allclose(states[:, :3], s0[:3] + dist[:, None] * u, rtol=0, atol=atol)
    np.testing.assert_allclose(states[:, 3:], speed[:, None] * u, rtol=0, atol=atol)


# ----------------------------------------------------------------------------------------------------------
# Against the NumPy reference
# ----------------------------------------------------------------------------------------------------------


def _max_position_error(states, ref):
    return float(np.max(np.linalg.norm(np.asarray(states, np.float64)[..., :3] - ref[..., :3], axis=-1)))


def test_reference_shots_bounce(shots):
    s0, _, states, impacts = shots
    # Every shot bounces once, inside the table, and then falls past the far end.
    assert sorted(i for i, _, _ in impacts) == list(range(len(s0)))
    assert np.all(states[:, -1, 2] < -0.5)


def test_integrate_defaults_match_reference(dtype, shots):
    s0, w0, ref, _ = shots
    params = BallParams()
    err = max(
        _max_position_error(
            sim(params, _arr(s0[i], dtype), _arr(w0[i], dtype), _arr(TIMES, dtype))[0], ref[i]
        )
        for i in range(len(s0))
    )
    print(f"\nintegrate defaults (5 ms), {np.dtype(dtype).name}: max position error {err:.2e} m")
    # The requirement is 1 mm; measured ~2e-10 m in float64 and ~2e-6 m in float32 (rounding).
    assert err < 1e-3
    assert err < (1e-8 if dtype == np.float64 else 1e-4)


@pytest.mark.parametrize("max_step", [0.01, 0.02])
def test_integrate_step_sizes_match_reference(shots, max_step):
    s0, w0, ref, _ = shots
    every = round(max_step / 0.005)
    times = TIMES[::every]
    err = max(
        _max_position_error(
            sim(BallParams(), s0[i], w0[i], times, max_step=max_step, n_steps=1)[0], ref[i, ::every]
        )
        for i in range(len(s0))
    )
    print(f"\nintegrate max_step={max_step}: max position error {err:.2e} m")
    # RK4 error ~ h^4: measured 3.5e-9 m at 10 ms, 5.6e-8 m at 20 ms (float64).
    assert err < 1e-3
    assert err < 1e-6


def test_euler_error_at_5ms(shots):
    """The paper's Euler step (eq. 3) with the same exact event handling: far outside the 1 mm of RK4."""
    s0, w0, ref, _ = shots
    params = BallParams()
    euler = jax.jit(jax.vmap(ph.euler_step, in_axes=(None, 0, 0, None)))
    states, _, _ = reference(
        params_to_dict(params), s0, w0, TIMES, flight=lambda p, s, w, h: euler(params, s, w, h), h_max=0.005
    )
    err = _max_position_error(states, ref)
    print(f"\neuler_step at 5 ms: max position error {err:.2e} m")
    assert 1e-3 < err < 0.2  # measured 4.6e-2 m


# ----------------------------------------------------------------------------------------------------------
# The table's extent
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("xy", [(1.6, 0.0), (0.5, 0.9), (-1.5, -0.3)], ids=["beyond-end", "beside", "before"])
def test_ball_outside_table_falls_through(dtype, xy):
    params = BallParams()
    s0 = _arr([xy[0], xy[1], 0.3, 0.2, 0.0, -1.0], dtype)
    w0 = _arr([50.0, 200.0, -30.0], dtype)
    states, spins = sim(params, s0, w0, _arr(TIMES, dtype))
    states, spins = np.asarray(states), np.asarray(spins)
    assert np.all(states[1:, 5] < 0)  # never rebounds
    assert np.all(spins == spins[0])  # the spin changes only at a bounce
    assert states[-1, 2] < -3.0  # far below the table
    # The same ball over the table bounces.
    inside = _arr([0.5, 0.0, 0.3, 0.2, 0.0, -1.0], dtype)
    states_in, spins_in = sim(params, inside, w0, _arr(TIMES, dtype))
    assert np.any(np.asarray(states_in)[:, 5] > 0) and np.any(np.asarray(spins_in) != np.asarray(spins_in)[0])


def test_impact_guessed_over_the_margin_but_located_beside_the_table_is_plain_flight():
    """A long step (Part B's covariance sweep takes ~0.2 s ones) of a ball that comes down just past the table's
    end: the guess, over the table widened by its margin, says it may bounce; the located impact is beside the
    table. The step is then exactly the flight over the whole step, value and derivatives (split at the located
    time, the RK4 error of the two halves would depend on that time and put it into the derivatives)."""
    params = BallParams().astype(jnp.float64)
    x = jnp.asarray([0.3488, 0.1557, 0.2403, 7.4755, 0.7812, -0.5864, 1.18, -2.74, -5.99])
    dt = jnp.asarray(0.194)
    crossing, tau = ph.impact_guess(params, x[:6], x[6:], dt)
    assert bool(crossing) and float(x[0] + tau * x[3]) > float(params.table_x[1])  # guessed, yet past the end
    stepped, bounced = ph.joint_step(params, x, dt)
    assert not bool(bounced)
    np.testing.assert_array_equal(np.asarray(stepped), np.asarray(ph.joint_flight(params, x, dt)))

    def jac(f, k_d):  # the state Jacobian, as Part B uses it, as a function of the drag coefficient
        return jax.jacfwd(lambda x: f(eqx.tree_at(lambda p: p.k_d, params, k_d), x))(x)

    step = lambda p, x: ph.joint_step(p, x, dt)[0]  # noqa: E731
    flight = lambda p, x: ph.joint_flight(p, x, dt)  # noqa: E731
    k_d = jnp.asarray(params.k_d)
    # Compiled: one program each runs faster than the nested Jacobians primitive by primitive.
    d_step = jax.jit(jax.jacfwd(lambda k: jac(step, k)))(k_d)
    d_flight = jax.jit(jax.jacfwd(lambda k: jac(flight, k)))(k_d)
    np.testing.assert_allclose(np.asarray(d_step), np.asarray(d_flight), rtol=0, atol=1e-12)
    eps = 1e-6
    jac_step = jax.jit(lambda k: jac(step, k))
    fd = (jac_step(k_d + eps) - jac_step(k_d - eps)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(d_step), np.asarray(fd), rtol=0, atol=1e-7)


# ----------------------------------------------------------------------------------------------------------
# Jacobians
# ----------------------------------------------------------------------------------------------------------


def _skew(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def test_euler_jacobian_exact_and_printed(dtype):
    params = BallParams(k_d=0.14, k_m=1.2e-3)
    state = np.array([0.3, -0.2, 0.5, 6.0, -1.5, 2.0])
    spin = np.array([120.0, -340.0, 75.0])
    dt = 0.005
    args = (params.astype(dtype), _arr(state, dtype), _arr(spin, dtype), jnp.asarray(dt, dtype))
    jac = jax.jit(jax.jacfwd(ph.euler_step, argnums=1))(*args)
    printed = ph.printed_transition_matrix(*args)
    assert jac.dtype == dtype and printed.dtype == dtype
    jac, printed = np.asarray(jac, np.float64), np.asarray(printed, np.float64)

    v = state[3:]
    speed = np.linalg.norm(v)
    k_d, k_m = 0.14, 1.2e-3
    exact = np.block(
        [
            [np.eye(3), dt * np.eye(3)],
            [
                np.zeros((3, 3)),
                np.eye(3) + dt * (-k_d * (speed * np.eye(3) + np.outer(v, v) / speed) + k_m * _skew(spin)),
            ],
        ]
    )
    missing = np.zeros((6, 6))
    missing[3:, 3:] = -k_d * dt * np.outer(v, v) / speed  # the printed A lacks it (erratum 2)
    # Entries are O(1) and the missing term O(1e-3); float32 rounding of the inputs and products is ~1e-7
    # (measured 3e-8, and 1e-19 in float64).
    atol = 1e-14 if dtype == np.float64 else 2e-7
    np.testing.assert_allclose(jac, exact, rtol=0, atol=atol)
    np.testing.assert_allclose(jac - printed, missing, rtol=0, atol=atol)
    assert np.abs(missing).max() > 1e3 * atol  # the difference is real, not rounding


def test_step_jacobian_across_bounce_matches_finite_differences():
    params = BallParams()
    theta0, unravel = ravel_pytree(params)
    state = jnp.array([0.3, 0.1, 0.045, 4.0, 0.5, -5.0])  # the impact ~5 ms into a 10 ms step
    spin = jnp.array([150.0, -300.0, 80.0])
    dt = jnp.asarray(0.01)

    def f(state, spin, dt, theta):
        s, w, bounced = ph.step_with_bounce(unravel(theta), state, spin, dt)
        return jnp.concatenate([s, w]), bounced

    f_jit = jax.jit(f)
    out, bounced = f_jit(state, spin, dt, theta0)
    assert bool(bounced) and float(out[2]) > 0.02
    # The same step outside the table's extent falls through.
    out_beside, bounced_beside = f_jit(state.at[1].set(0.9), spin, dt, theta0)
    assert not bool(bounced_beside) and float(out_beside[2]) < 0.02

    jac = jax.jit(jax.jacfwd(lambda *a: f(*a)[0], argnums=(0, 1, 2, 3)))(state, spin, dt, theta0)
    args = [state, spin, dt, theta0]
    eps = 1e-6
    for k, x in enumerate(args):
        x = jnp.atleast_1d(x)
        fd = []
        for j in range(x.size):
            hi, lo = list(args), list(args)
            hi[k] = (x.at[j].add(eps)).reshape(args[k].shape)
            lo[k] = (x.at[j].add(-eps)).reshape(args[k].shape)
            fd.append((f_jit(*hi)[0] - f_jit(*lo)[0]) / (2 * eps))
        fd = np.stack(fd, axis=-1)
        # Central differences: truncation ~eps^2 |f'''| ~ 1e-10, rounding ~1e-16 |f| / eps ~ 1e-9. A
        # derivative lost through the impact time would be O(1) (e.g. d x / d z0 ~ v_x / v_z).
        np.testing.assert_allclose(np.asarray(jac[k]).reshape(fd.shape), fd, rtol=1e-6, atol=1e-6)


@pytest.mark.slow  # compile-bound: the step with and without its branches
@pytest.mark.parametrize("dtype", DTYPE_F32_SLOW, ids=DTYPE_IDS)  # float32 (another heavy compile): slow
def test_branching_step_is_the_same_step(dtype):
    """`step_with_bounce(branch=True)` (a `lax.cond` that skips the bounce's arithmetic when no impact is
    possible) gives the same state, spin, bounce flag and Jacobian as the select-both form, one state at a
    time and under vmap; so does `branch="rows"` under `vmap(..., axis_name="rows")` (the batch's form)."""
    params = BallParams().astype(dtype)
    states = _arr(
        [
            [0.3, 0.1, 0.045, 4.0, 0.5, -5.0],  # bounces inside the step
            [0.3, 0.9, 0.045, 4.0, 0.5, -5.0],  # beside the table: falls through
            [0.3, 0.1, 0.5, 4.0, 0.5, 1.0],  # free flight, far above the table
            [0.3, 0.1, 0.019, 4.0, 0.5, -1.0],  # a little below the contact height, coming down
            # Over the table's edge within the guess's margin, the located impact just beyond it: the step takes
            # the impact branch, whose rebound branch (no ball bounced) must then leave the flight alone.
            [0.3, 0.762, 0.045, 4.0, 0.5, -5.0],
        ],
        dtype,
    )
    spin, dt = _arr([150.0, -300.0, 80.0], dtype), jnp.asarray(0.01, dtype)
    assert bool(ph.impact_guess(params, states[4], spin, dt)[0])

    def f(branch):
        def one(state):
            s, w, bounced = ph.step_with_bounce(params, state, spin, dt, branch=branch)
            return jnp.concatenate([s, w]), bounced

        jac_one = jax.jacfwd(lambda s: one(s)[0])
        with_jac = lambda s: (*one(s), jac_one(s))  # noqa: E731
        each = jax.jit(with_jac)  # one state: the cond really branches
        x, b, jac = jax.jit(jax.vmap(with_jac))(states)  # value and Jacobian in one program
        return (x, b), [each(s) for s in states], jac

    (x_sel, b_sel), each_sel, jac_sel = f(False)
    (x_br, b_br), each_br, jac_br = f(True)
    # Equal to rounding: XLA fuses the programs differently (measured: up to 1e-14 in float64 on a spin component
    # near zero after the rebound, i.e. rounding relative to the spins of ~80 rad/s it is computed from).
    eps = np.finfo(dtype).eps
    tol = dict(rtol=8 * eps, atol=8 * eps * float(np.abs(np.asarray(x_sel)).max()))
    np.testing.assert_array_equal(np.asarray(b_sel), [True, False, False, True, False])
    np.testing.assert_array_equal(np.asarray(b_br), np.asarray(b_sel))
    np.testing.assert_allclose(np.asarray(x_br), np.asarray(x_sel), **tol)
    np.testing.assert_allclose(np.asarray(jac_br), np.asarray(jac_sel), **tol)
    for (x1, b1, j1), (x2, b2, j2) in zip(each_br, each_sel):
        assert bool(b1) == bool(b2)
        np.testing.assert_allclose(np.asarray(x1), np.asarray(x2), **tol)
        np.testing.assert_allclose(np.asarray(j1), np.asarray(j2), **tol)

    # A batch names its vmapped axis: one cond for the whole batch, on whether any of its balls can reach the
    # table. All five rows: the bounce path for every ball; the free flight alone: the flight branch; the edge row
    # alone: the bounce path, its rebound branch not taken.
    def one_of_batch(state):
        s, w, bounced = ph.step_with_bounce(params, state, spin, dt, branch="rows")
        return jnp.concatenate([s, w]), bounced

    jac_of_batch = jax.jacfwd(lambda s: one_of_batch(s)[0])
    batch = jax.vmap(lambda s: (*one_of_batch(s), jac_of_batch(s)), axis_name="rows")
    assert "cond[" in str(jax.make_jaxpr(batch)(states))  # a branch, not a select
    for rows in ([0, 1, 2, 3, 4], [2], [4]):
        x_b, b_b, j_b = jax.jit(batch)(states[np.array(rows)])
        np.testing.assert_array_equal(np.asarray(b_b), np.asarray(b_sel)[rows])
        np.testing.assert_allclose(np.asarray(x_b), np.asarray(x_sel)[rows], **tol)
        np.testing.assert_allclose(np.asarray(j_b), np.asarray(jac_sel)[rows], **tol)


def _phase_times(offset, h, n, t_end, dtype):
    """`[0, offset + h, ..., offset + (n - 1) h, t_end]`: the interior samples shifted by `offset`."""
    return jnp.concatenate(
        [jnp.zeros(1, dtype), offset + h * jnp.arange(1, n, dtype=dtype), jnp.full(1, t_end, dtype)]
    )


def test_gradients_finite_and_continuous_in_sampling_phase(dtype, shots):
    """Move the sample grid so that a sample passes over the impact: nothing may jump."""
    s0, w0, _, impacts = shots
    shot, t_impact, _ = impacts[0]
    params = BallParams().astype(dtype)
    state0, spin0 = _arr(s0[shot], dtype), _arr(w0[shot], dtype)
    h, n = 0.005, 80
    t_end = n * h
    assert t_impact < t_end - 2 * h

    def final(params, state0, times):
        states, spins = ph.integrate(params, state0, spin0, times)
        return jnp.concatenate([states[-1], spins[-1]])

    @eqx.filter_jit
    def value_and_jac(params, state0, offset):
        times = _phase_times(offset, h, n, t_end, dtype)
        return final(params, state0, times), jax.jacfwd(final, argnums=(0, 1))(params, state0, times)

    # The offset that puts a sample exactly on the impact, and one half a step away from it.
    boundary = t_impact - h * math.floor(t_impact / h)
    control = (boundary + 0.5 * h) % h
    eps = 1e-7 if dtype == np.float64 else 2e-5  # float32 resolves times of ~0.3 s to ~3e-8 s

    def at(offset):
        return jax.tree.leaves(value_and_jac(params, state0, jnp.asarray(offset, dtype)))

    before, after = at(boundary - eps), at(boundary + eps)
    near_a, near_b = at(control - eps), at(control + eps)
    for leaf in before + after:
        assert bool(jnp.all(jnp.isfinite(leaf)))
    # Every coefficient that shapes the flight or the bounce has a nonzero gradient (the table's extent and
    # the net height have none: they only decide where the ball bounces).
    _, (jac_params, _) = value_and_jac(params, state0, jnp.asarray(boundary - eps, dtype))
    for name in ("k_d", "k_m", "g", "a1", "a2", "a3", "a4", "b1", "b2", "b3", "b4", "e_z", "ball_radius"):
        assert float(jnp.abs(getattr(jac_params, name)).max()) > 0, name

    def change(a, b):  # per leaf (final state, then each Jacobian block), relative to the leaf's size
        return np.array(
            [float(jnp.abs(x - y).max()) / max(1.0, float(jnp.abs(x).max())) for x, y in zip(a, b)]
        )

    across, away = change(before, after), change(near_a, near_b)
    print(
        f"\n{np.dtype(dtype).name}: largest relative change over 2 eps: across {across.max():.0e}, "
        f"away {away.max():.0e}"
    )
    # Located inside the step, the impact moves from the end of one step to the start of the next with nothing
    # in between: the final state changes by O(eps) (here below rounding). Its gradients keep one kink of the
    # size of the RK4 error (~1e-10 relative, measured 1e-10 in float64: d/dtau of an RK4 step is the vector
    # field only to O(h^4)); float32 rounding is ~1e-7 on both sides. Without the in-step impact the state
    # would jump by ~v h (cm) and the gradients by O(1).
    assert np.all(across <= (1e-8 if dtype == np.float64 else 1e-5))
    assert np.all(away <= (1e-12 if dtype == np.float64 else 1e-5))


# ----------------------------------------------------------------------------------------------------------
# jit and vmap
# ----------------------------------------------------------------------------------------------------------


def test_integrate_vmap_1000_one_compile(shots):
    """One compilation for 1000 trajectories, reused for new states and new parameter values (float64: the
    dtype is followed under vmap as without it, and each dtype would cost another compilation)."""

    @jax.jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def batch(params, states, spins, times):
        return jax.vmap(ph.integrate, in_axes=(None, 0, 0, None))(params, states, spins, times)

    ref_s0, ref_w0, ref, _ = shots
    s0, w0 = random_shots(1000, seed=1)
    s0[: len(ref_s0)], w0[: len(ref_w0)] = ref_s0, ref_w0
    out1 = batch(BallParams(), jnp.asarray(s0), jnp.asarray(w0), jnp.asarray(TIMES))
    out2 = batch(BallParams(k_d=0.12, e_z=0.92), jnp.asarray(s0[::-1]), jnp.asarray(w0), jnp.asarray(TIMES))
    assert eqx.debug.get_num_traces(batch) == 1
    for states, spins in (out1, out2):
        assert states.shape == (1000, len(TIMES), 6) and spins.shape == (1000, len(TIMES), 3)
        assert states.dtype == np.float64 and spins.dtype == np.float64
        assert bool(jnp.all(jnp.isfinite(states)))
    # The batched rows are the single-trajectory results, and the reference shots among them stay within 1 mm.
    for i in (0, 999):
        single = sim(BallParams(), jnp.asarray(s0[i]), jnp.asarray(w0[i]), jnp.asarray(TIMES))
        assert tree_allclose((out1[0][i], out1[1][i]), single, rtol=1e-12, atol=1e-12)
    assert _max_position_error(out1[0][: len(ref_s0)], ref) < 1e-3


def test_safe_norm_derivatives():
    """The hand-written derivative of |v|: v/|v| and (I - u u^T)/|v| (forward and reverse), zero at v = 0."""
    from ppjax._model.physics import safe_norm

    with enable_x64(True):
        v = jnp.array([3.0, -4.0, 12.0])
        n = 13.0
        u = np.asarray(v) / n
        np.testing.assert_allclose(jax.grad(safe_norm)(v), u, rtol=1e-14)
        np.testing.assert_allclose(jax.jacfwd(safe_norm)(v), u, rtol=1e-14)
        np.testing.assert_allclose(jax.hessian(safe_norm)(v), (np.eye(3) - np.outer(u, u)) / n, atol=1e-15)
        zero = jnp.zeros(3)
        assert float(safe_norm(zero)) == 0.0
        np.testing.assert_array_equal(jax.grad(safe_norm)(zero), np.zeros(3))
        assert np.all(np.isfinite(jax.hessian(safe_norm)(zero)))
