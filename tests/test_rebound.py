"""The rebound models (`BallParams.rebound`) against independent references: the friction model's closed forms
(pure sliding, pure rolling, angular momentum about the contact point), finite-difference gradients on both
sides of its sliding/rolling switch, the speed model's closed form (its sidespin kick across the travel at any
heading, bounded for a ball falling straight down) and gradients, float32, jit/vmap, the step's impact located
exactly with each model, the JSON form and the calibration's names."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppjax
from ppjax import calibration
from ppjax._compat import enable_x64
from ppjax._model import physics as ph
from ppjax._model.params import BallParams, params_from_dict, params_to_dict
from ppjax.calibration import _coeffs

R = 0.02
MASS = 0.0027  # cancels out; kept so that the references read as impulses and momenta
INERTIA = 2 / 3 * MASS * R**2  # hollow sphere
CONTACT = np.array([0.0, 0.0, -R])  # contact point relative to the centre


def np_friction(mu, e, e_w, v, w):
    """An independent reference: Coulomb friction at the contact point, written with impulses and cross
    products (NumPy), the rolling end found by solving the linear equations of zero slip."""
    v, w = np.asarray(v, float), np.asarray(w, float)
    j_n = (1 + e) * MASS * abs(v[2])
    slip = v + np.cross(w, CONTACT)
    slip[2] = 0.0
    # The impulse that stops the slip: solve u(J) = u + J/m + (r_c x J / I) x r_c = 0 for J = (Jx, Jy, 0).
    a = np.zeros((2, 2))
    for k in range(2):
        unit = np.eye(3)[k]
        a[:, k] = (unit / MASS + np.cross(np.cross(CONTACT, unit) / INERTIA, CONTACT))[:2]
    j_roll = np.append(np.linalg.solve(a, -slip[:2]), 0.0)
    if np.linalg.norm(j_roll) <= mu * j_n:
        j_t = j_roll
    else:
        j_t = -mu * j_n * slip / np.linalg.norm(slip)
    v2 = v + j_t / MASS
    v2[2] = -e * v[2]
    w2 = w + np.cross(CONTACT, j_t) / INERTIA
    w2[2] = e_w * w[2]
    return v2, w2, j_t


def _contact_momentum(v, w):
    """Angular momentum about the contact point, tangential part: no impulse at that point changes it."""
    return (INERTIA * np.asarray(w) + MASS * np.cross(-CONTACT, np.asarray(v)))[:2]


def _friction(mu=0.25, e=0.9, e_w=1.0, **kw):
    return BallParams(rebound="friction", mu=mu, e_z=e, e_w=e_w, ball_radius=R, **kw)


# Impacts: grazing with a large slip (slides throughout), steep with a small slip (ends rolling).
SLIDING = ([6.0, -1.5, -2.0], [20.0, 150.0, 40.0])
ROLLING = ([1.0, 0.4, -5.0], [-10.0, 30.0, -60.0])


def test_pure_sliding_is_the_friction_impulse_along_minus_the_slip():
    v, w = (np.array(x) for x in SLIDING)
    p = _friction()
    with enable_x64(True):
        v2, w2 = (np.asarray(x) for x in ph.rebound(p.astype(jnp.float64), jnp.asarray(v), jnp.asarray(w)))
    slip = (v + np.cross(w, CONTACT))[:2]
    j_expected = -0.25 * (1 + 0.9) * MASS * abs(v[2]) * slip / np.linalg.norm(slip)
    np.testing.assert_allclose(MASS * (v2[:2] - v[:2]), j_expected, rtol=1e-12)
    assert v2[2] == pytest.approx(0.9 * 2.0, rel=1e-14) and w2[2] == pytest.approx(40.0, rel=1e-14)
    # Still slipping, in the same direction, after the contact.
    slip2 = (v2 + np.cross(w2, CONTACT))[:2]
    assert np.linalg.norm(slip2) > 0.1 and np.dot(slip2, slip) > 0
    np.testing.assert_allclose(_contact_momentum(v2, w2), _contact_momentum(v, w), rtol=1e-12)
    ref_v, ref_w, _ = np_friction(0.25, 0.9, 1.0, v, w)
    np.testing.assert_allclose(v2, ref_v, rtol=1e-12)
    np.testing.assert_allclose(w2, ref_w, rtol=1e-12)


def test_pure_rolling_stops_the_contact_point_and_keeps_its_angular_momentum():
    v, w = (np.array(x) for x in ROLLING)
    p = _friction()
    with enable_x64(True):
        v2, w2 = (np.asarray(x) for x in ph.rebound(p.astype(jnp.float64), jnp.asarray(v), jnp.asarray(w)))
    np.testing.assert_allclose((v2 + np.cross(w2, CONTACT))[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(_contact_momentum(v2, w2), _contact_momentum(v, w), rtol=1e-12)
    # The closed form of rolling with I = 2/3 m r^2: v_x' = (3 v_x + 2 r w_y) / 5, w_y' = v_x' / r, and alike.
    np.testing.assert_allclose(v2[0], (3 * v[0] + 2 * R * w[1]) / 5, rtol=1e-12)
    np.testing.assert_allclose(v2[1], (3 * v[1] - 2 * R * w[0]) / 5, rtol=1e-12)
    np.testing.assert_allclose(w2[:2], [-v2[1] / R, v2[0] / R], rtol=1e-12)
    ref_v, ref_w, j = np_friction(0.25, 0.9, 1.0, v, w)
    assert (
        np.linalg.norm(j) < 0.25 * 1.9 * MASS * 5.0
    )  # the reference rolls too: friction had impulse to spare
    np.testing.assert_allclose(v2, ref_v, rtol=1e-12)
    np.testing.assert_allclose(w2, ref_w, rtol=1e-12)


def _switch_point(ratio):
    """An impact whose friction limit is `ratio` times the impulse that makes it roll (> 1 rolls, < 1
    slides)."""
    v = np.array([2.0, 0.5, -3.0])
    w = np.array([30.0, -40.0, 10.0])
    slip = np.linalg.norm((v + np.cross(w, CONTACT))[:2])
    mu = ratio * 0.4 * slip / ((1 + 0.9) * 3.0)
    return mu, v, w


def _flat_rebound(x):
    """The friction rebound as a map of (v, w, mu, e_z, e_w) (9,) to (v', w') (6,)."""
    p = BallParams(rebound="friction", mu=x[6], e_z=x[7], e_w=x[8], ball_radius=jnp.asarray(R, x.dtype))
    v2, w2 = ph.rebound(p, x[:3], x[3:6])
    return jnp.concatenate([v2, w2])


@pytest.mark.parametrize("ratio", [0.9, 1.1, 1e6], ids=["sliding", "rolling", "rolling-zero-slip"])
def test_friction_gradients_match_finite_differences_on_both_sides_of_the_switch(ratio):
    with enable_x64(True):
        mu, v, w = _switch_point(ratio)
        if ratio > 1e3:  # no slip at all: the sliding branch's division is guarded, gradients stay finite
            w = np.array([v[1] / -R, v[0] / R, 10.0])
            mu = 0.25
        x = jnp.asarray(np.concatenate([v, w, [mu, 0.9, 0.95]]))
        fwd = np.asarray(jax.jacfwd(_flat_rebound)(x))
        rev = np.asarray(jax.jacrev(_flat_rebound)(x))
        assert np.all(np.isfinite(fwd)) and np.all(np.isfinite(rev))
        np.testing.assert_allclose(fwd, rev, rtol=1e-12, atol=1e-12)
        eps = 1e-6 * np.maximum(1.0, np.abs(np.asarray(x)))
        fd = np.stack(
            [
                (
                    np.asarray(_flat_rebound(x.at[k].add(eps[k])))
                    - np.asarray(_flat_rebound(x.at[k].add(-eps[k])))
                )
                / (2 * eps[k])
                for k in range(9)
            ],
            axis=1,
        )
        np.testing.assert_allclose(fwd, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_friction_is_continuous_across_the_switch():
    with enable_x64(True):
        out = {}
        for ratio in (1 - 1e-9, 1 + 1e-9):
            mu, v, w = _switch_point(ratio)
            out[ratio] = np.asarray(_flat_rebound(jnp.asarray(np.concatenate([v, w, [mu, 0.9, 1.0]]))))
        a, b = out.values()
        np.testing.assert_allclose(a, b, rtol=1e-7)


@pytest.mark.parametrize("case", [SLIDING, ROLLING], ids=["sliding", "rolling"])
@pytest.mark.parametrize("model", ["friction", "speed"])
def test_rebound_models_float32_match_float64(case, model):
    p = BallParams(rebound=model, e_zv=-0.02, a_angle=0.1, a_side=0.001)
    v, w = case
    with enable_x64(True):
        ref = ph.rebound(p.astype(jnp.float64), jnp.asarray(v, jnp.float64), jnp.asarray(w, jnp.float64))
    got = ph.rebound(p.astype(jnp.float32), jnp.asarray(v, jnp.float32), jnp.asarray(w, jnp.float32))
    for g, r in zip(got, ref):
        assert g.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(g, np.float64), np.asarray(r), rtol=2e-6, atol=2e-4)


def test_friction_under_jit_and_vmap_matches_the_reference():
    rng = np.random.default_rng(1)
    v = np.stack([rng.uniform(-6, 6, 64), rng.uniform(-3, 3, 64), rng.uniform(-8, -0.5, 64)], axis=1)
    w = rng.normal(scale=200.0, size=(64, 3))
    with enable_x64(True):
        p = _friction(mu=0.3, e=0.88, e_w=0.9).astype(jnp.float64)
        v2, w2 = jax.jit(jax.vmap(ph.rebound, in_axes=(None, 0, 0)))(p, jnp.asarray(v), jnp.asarray(w))
    refs = [np_friction(0.3, 0.88, 0.9, v[i], w[i]) for i in range(64)]
    np.testing.assert_allclose(np.asarray(v2), np.stack([r[0] for r in refs]), rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(np.asarray(w2), np.stack([r[1] for r in refs]), rtol=1e-11, atol=1e-9)
    rolled = [np.linalg.norm(r[2]) < 0.3 * 1.88 * MASS * abs(v[i, 2]) - 1e-12 for i, r in enumerate(refs)]
    assert 5 < sum(rolled) < 59  # the batch holds both kinds of bounce


def test_speed_model_is_eq5_at_zero_slopes_and_scales_by_the_impact():
    v, w = jnp.asarray([3.0, 1.0, -4.0]), jnp.asarray([50.0, -80.0, 20.0])
    lin = ph.rebound(BallParams(), v, w)
    same = ph.rebound(BallParams(rebound="speed"), v, w)
    for a, b in zip(lin, same):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    p = BallParams(rebound="speed", e_zv=-0.02, a_angle=0.3, a_side=0.002)
    v2, w2 = ph.rebound(p, v, w)
    sine = 4.0 / math.sqrt(9 + 1 + 16)
    e = 0.9 - 0.02 * (4.0 - 3.0)
    a = 0.6 + 0.3 * (sine - 0.5)
    kick = 0.002 * 20.0 * np.array([-1.0, 3.0]) / math.sqrt(10.0)  # a_side w_z (z x v_h) / |v_h|
    expected = [a * 3 + 0.008 * -80 + kick[0], a * 1 - 0.008 * 50 + kick[1], e * 4]
    np.testing.assert_allclose(np.asarray(v2), expected, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(w2), np.asarray(lin[1]), rtol=1e-6)  # the spin as eq. 6


def _turn(theta):
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("theta", [0.0, 0.7, -2.2, math.pi])
def test_sidespin_kick_is_across_the_travel_whatever_its_heading(theta):
    """With eq. 5's coefficients isotropic in the table plane the speed model turns with the impact: the kick
    is `a_side w_z` along z x the direction of travel, for a ball travelling any way across the table."""
    iso = dict(rebound="speed", a1=0.7, a2=0.7, a3=0.005, a4=-0.005, b1=0.5, b2=0.5, b3=-25.0, b4=25.0)
    iso.update(e_zv=-0.02, a_angle=0.2)
    turn = _turn(theta)
    v, w = turn @ np.array([5.0, 0.0, -3.0]), turn @ np.array([40.0, -120.0, 150.0])
    with enable_x64(True):
        out = {}
        for side in (0.0, 0.0015):
            p = BallParams(a_side=side, **iso).astype(jnp.float64)
            out[side] = [np.asarray(x) for x in ph.rebound(p, jnp.asarray(v), jnp.asarray(w))]
        v0, w0 = (
            np.asarray(x)
            for x in ph.rebound(
                BallParams(a_side=0.0015, **iso).astype(jnp.float64),
                jnp.asarray(turn.T @ v),
                jnp.asarray(turn.T @ w),
            )
        )
    across = turn @ np.array([0.0, 1.0, 0.0])
    np.testing.assert_allclose(out[0.0015][0] - out[0.0][0], 0.0015 * 150.0 * across, atol=1e-12)
    np.testing.assert_allclose(out[0.0015][1], out[0.0][1], atol=1e-12)  # the spin is eq. 6's
    np.testing.assert_allclose(out[0.0015][0], turn @ v0, atol=1e-12)
    np.testing.assert_allclose(out[0.0015][1], turn @ w0, atol=1e-9)


def _flat_speed(x):
    """The speed rebound as a map of (v, w, e_zv, a_angle, a_side) (9,) to (v', w') (6,)."""
    p = BallParams(rebound="speed", e_zv=x[6], a_angle=x[7], a_side=x[8]).astype(x.dtype)
    v2, w2 = ph.rebound(p, x[:3], x[3:6])
    return jnp.concatenate([v2, w2])


def test_speed_model_gradients_match_finite_differences():
    with enable_x64(True):
        x = jnp.asarray([3.0, -1.2, -4.0, 60.0, -150.0, 120.0, -0.03, 0.25, 0.0012])
        fwd, rev = np.asarray(jax.jacfwd(_flat_speed)(x)), np.asarray(jax.jacrev(_flat_speed)(x))
        np.testing.assert_allclose(fwd, rev, rtol=1e-12, atol=1e-12)
        eps = 1e-6 * np.maximum(1.0, np.abs(np.asarray(x)))
        fd = np.stack(
            [
                (np.asarray(_flat_speed(x.at[k].add(eps[k]))) - np.asarray(_flat_speed(x.at[k].add(-eps[k]))))
                / (2 * eps[k])
                for k in range(9)
            ],
            axis=1,
        )
    np.testing.assert_allclose(fwd, fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())
    assert np.abs(fwd[1, 8]) > 1.0 and np.abs(fwd[0, 5]) > 1e-4  # the kick moves with a_side and w_z


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_sidespin_kick_stays_finite_for_a_ball_falling_straight_down(dtype):
    """No velocity along the table, no direction of travel: the kick fades out (value and derivatives finite)
    instead of dividing by zero, in float32 as in float64."""
    with enable_x64(dtype == jnp.float64):
        x = jnp.asarray([0.0, 0.0, -4.0, 50.0, -80.0, 900.0, -0.03, 0.25, 0.01], dtype)
        out, jac = _flat_speed(x), jax.jacfwd(_flat_speed)(x)
        assert (
            out.dtype == dtype
            and np.all(np.isfinite(np.asarray(out)))
            and np.all(np.isfinite(np.asarray(jac)))
        )
        creeping = _flat_speed(x.at[0].set(1e-6))  # 1 um/s along the table
        no_kick = _flat_speed(x.at[0].set(1e-6).at[8].set(0.0))
        assert float(jnp.max(jnp.abs(creeping - no_kick))) <= 0.01 * 900.0 * 1e-6 / ph.KICK_FLOOR * 1.001


@pytest.mark.parametrize("model", ["friction", "speed"])
def test_step_applies_each_model_at_the_located_impact(model):
    """k_d = k_m = 0: a parabola down to the contact height, the model's rebound, a parabola up, sampled on
    a 5 ms grid whatever the impact's phase in its step."""
    params = BallParams(k_d=0.0, k_m=0.0, rebound=model, mu=0.2, e_zv=-0.03, a_angle=0.2, a_side=0.0015)
    s0 = np.array([-0.5, 0.1, 0.3, 4.0, -0.5, -1.0])
    w0 = np.array([100.0, -250.0, 50.0])
    times = np.arange(61) * 0.005
    g, contact = 9.81, 0.02
    tau = (s0[5] + math.sqrt(s0[5] ** 2 + 2 * g * (s0[2] - contact))) / g
    v_hit = s0[3:] - [0, 0, g * tau]
    p_hit = s0[:3] + tau * s0[3:] - [0, 0, g * tau**2 / 2]
    with enable_x64(True):
        v2, w2 = (
            np.asarray(x) for x in ph.rebound(params.astype(jnp.float64), jnp.asarray(v_hit), jnp.asarray(w0))
        )
        states, spins = ph.integrate(
            params.astype(jnp.float64), jnp.asarray(s0), jnp.asarray(w0), jnp.asarray(times)
        )
    if model == "friction":
        ref_v, ref_w, _ = np_friction(0.2, 0.9, 1.0, v_hit, w0)
        np.testing.assert_allclose(v2, ref_v, rtol=1e-12)
        np.testing.assert_allclose(w2, ref_w, rtol=1e-12)
    for k, t in enumerate(times):
        if t < tau:
            ref = np.concatenate([s0[:3] + t * s0[3:] - [0, 0, g * t**2 / 2], s0[3:] - [0, 0, g * t]])
        else:
            d = t - tau
            ref = np.concatenate([p_hit + d * v2 - [0, 0, g * d**2 / 2], v2 - [0, 0, g * d]])
        np.testing.assert_allclose(np.asarray(states[k]), ref, atol=1e-10)
    np.testing.assert_allclose(np.asarray(spins[-1]), w2, rtol=1e-12)


# ---------------------------------------------------------------------------------------------------------------
# The model's name in BallParams, the JSON and the calibration


def test_rebound_choice_round_trips_through_json(tmp_path):
    p = BallParams(rebound="friction", mu=0.31, e_z=0.93)
    d = params_to_dict(p)
    assert d["rebound"] == "friction" and d["mu"] == pytest.approx(0.31)
    back = params_from_dict(d)
    assert back.rebound == "friction" and float(back.mu) == pytest.approx(0.31)
    path = tmp_path / "p.json"
    ppjax.save_params(p, path)
    loaded = ppjax.load_params(path)
    assert loaded.rebound == "friction" and float(loaded.e_z) == pytest.approx(0.93)
    old = params_from_dict({"k_d": 0.14})  # a file without the key or the impact terms: eq. 5
    assert old.rebound == "speed" and float(old.e_zv) == float(old.a_angle) == float(old.a_side) == 0.0
    assert p.astype(jnp.float32).rebound == "friction"  # static: dtype casts keep it
    with pytest.raises(ValueError, match="rebound"):
        params_from_dict({"rebound": "bouncy"}, source="p.json")
    with pytest.raises(ValueError, match="rebound"):
        params_from_dict({"rebound": 1.0})
    with pytest.raises(ValueError, match="rebound must be one of"):
        BallParams(rebound="bouncy")


def test_calibration_knows_each_models_coefficients():
    assert _coeffs.parse_free(None, "friction") == ("k_d", "k_m", "e_z", "mu")
    assert _coeffs.parse_free("mu,e_z") == ("mu", "e_z")
    _coeffs.check_rebound_names(("k_d", "e_z", "mu"), "friction")
    _coeffs.check_rebound_names(("a1", "e_zv", "a_angle", "a_side"), "speed")
    with pytest.raises(ValueError, match="rebound='linear'"):
        _coeffs.check_rebound_names(("a_side",), "linear")
    with pytest.raises(ValueError, match="rebound='friction'"):
        _coeffs.check_rebound_names(("a1",), "friction")
    with pytest.raises(ValueError, match="rebound='linear'"):
        _coeffs.check_rebound_names(("mu",), "linear")
    start = {"mu": 0.25, "e_zv": 0.0, "a_angle": 0.0, "a_side": 0.0}
    coefs = _coeffs.make_coefficients(tuple(start), start)
    u = _coeffs.u_from_values(coefs, start)
    back = _coeffs.values_from_u([c.spec for c in coefs], [c.scale for c in coefs], jnp.asarray(u))
    for name, value in start.items():
        assert float(back[name]) == pytest.approx(value, abs=1e-12)


@pytest.mark.slow
def test_calibration_recovers_the_friction_coefficient():
    """Synthetic shots bounced by the friction model (mu = 0.18, e_z = 0.92), fitted from mu = 0.25, e_z = 0.9
    with the true spin as the prior: the trajectory fit moves both to the truth."""
    from ppjax import simulate

    truth = BallParams(rebound="friction", mu=0.18, e_z=0.92)
    data = simulate(16, params=truth, seed=5, noise_m=0.002)
    init = BallParams(rebound="friction")
    res = calibration.fit(data, init=init, free="e_z,mu", steps=40, polish=10, bounces="off")
    assert res.params.rebound == "friction"
    assert res.coefficients["mu"].after == pytest.approx(0.18, rel=0.05)
    assert res.coefficients["e_z"].after == pytest.approx(0.92, rel=0.01)
    assert res.loss_after < res.loss_before
