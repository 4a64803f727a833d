"""The rebound fitted to measured bounces (`calibration._bounces`): the residual likelihood against a NumPy
reference and finite differences, MAP recovery of known coefficients from simulated bounces, the priors
holding coefficients no bounce can see, the measurement of bounces and of the contact height from captured
trajectories, and every rebound model refitted to the bounces through `calibration.fit`."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppjax
from ppjax import calibration, simulate
from ppjax._model.params import params_from_dict
from ppjax.calibration import _bounces

TRUTH = dict(a1=0.72, a2=0.78, a3=0.004, a4=-0.003, e_z=0.93)
NAMES = _bounces.VELOCITY_NAMES["linear"]


def _impacts(m, seed, spin_scale=200.0):
    """`m` impacts: velocity (m/s, travelling +x, coming down) and spin (rad/s)."""
    rng = np.random.default_rng(seed)
    v = np.stack([rng.uniform(2, 6, m), rng.uniform(-1, 1, m), rng.uniform(-4, -1.5, m)], axis=1)
    w = rng.uniform(-1, 1, (m, 3)) * spin_scale
    return np.concatenate([v, w], axis=1)


def _linear_numpy(c, vw):
    """Eq. 5's velocity after the bounce and its Jacobian in (v, w), written out."""
    jac = np.zeros((3, 6))
    jac[0, 0], jac[0, 4] = c["a1"], c["a3"]
    jac[1, 1], jac[1, 3] = c["a2"], c["a4"]
    jac[2, 2] = -c["e_z"]
    return jac @ vw, jac


def _simulated(m, seed, q=(0.1, 0.04), spin_scale=200.0):
    """Bounces as `collect_bounces` measures them, drawn from eq. 5 with `TRUTH`: the filter's impact estimate
    and, given it, the true impact distributed as its posterior `N(estimate, P)`; the velocity after from the
    true impact, plus the flight fit's error and the model error `q` (along the table, normal to it)."""
    rng = np.random.default_rng(seed + 1)
    impact = _impacts(m, seed, spin_scale)
    p_cov = np.diag([0.03**2] * 3 + [(0.2 * spin_scale) ** 2] * 3)
    c_post = 0.02**2 * np.eye(3)
    true = impact + rng.multivariate_normal(np.zeros(6), p_cov, m)
    after = np.stack([_linear_numpy(TRUTH, x)[0] for x in true])
    after += rng.normal(0, 0.02, (m, 3)) + rng.normal(0, 1, (m, 3)) * np.asarray([q[0], q[0], q[1]])
    return _bounces.Bounces(
        np.arange(m),
        impact,
        np.broadcast_to(p_cov, (m, 6, 6)).copy(),
        after,
        np.broadcast_to(c_post, (m, 3, 3)).copy(),
    )


def test_residual_likelihood_matches_a_numpy_reference(dtype):
    b = _simulated(12, seed=0)
    params = params_from_dict(TRUTH).astype(dtype)
    arrays = tuple(jnp.asarray(a, dtype) for a in (b.impact, b.impact_cov, b.after, b.after_cov))
    nll, r = _bounces.residual_nll(params, jnp.log(jnp.asarray([0.05, 0.03, 0.02], dtype)), arrays)
    assert nll.dtype == dtype and nll.shape == (12,)
    for k in range(12):
        pred, jac = _linear_numpy(TRUTH, b.impact[k])
        res = b.after[k] - pred
        # The model error along the ball's horizontal travel, across it and normal to the table.
        v = b.impact[k, :3]
        h = v[:2] / np.sqrt(v[0] ** 2 + v[1] ** 2 + 1e-4)
        frame = np.array([[h[0], h[1], 0.0], [-h[1], h[0], 0.0], [0.0, 0.0, 1.0]])
        q = frame.T @ np.diag([0.05**2, 0.03**2, 0.02**2]) @ frame
        s = jac @ b.impact_cov[k] @ jac.T + b.after_cov[k] + q
        ref = (
            0.5 * res @ np.linalg.solve(s, res) + 0.5 * np.linalg.slogdet(s)[1] + 1.5 * math.log(2 * math.pi)
        )
        rtol = 1e-10 if dtype == np.float64 else 1e-4
        np.testing.assert_allclose(np.asarray(r[k]), res, rtol=rtol, atol=rtol)
        np.testing.assert_allclose(float(nll[k]), ref, rtol=rtol, atol=10 * rtol)


def test_residual_likelihood_gradient_matches_central_differences():
    b = _simulated(12, seed=1)
    arrays = tuple(jnp.asarray(a) for a in (b.impact, b.impact_cov, b.after, b.after_cov))

    @jax.jit
    def total(x):
        params = dataclasses.replace(params_from_dict(TRUTH).astype(jnp.float64), a1=x[0], a4=x[1], e_z=x[2])
        return jnp.sum(_bounces.residual_nll(params, x[3:], arrays)[0])

    x = jnp.asarray([0.7, -0.004, 0.9, math.log(0.08), math.log(0.05), math.log(0.03)])
    grad = np.asarray(jax.jit(jax.grad(total))(x))
    for i in range(6):
        h = 1e-6 * max(1.0, abs(float(x[i])))
        fd = (float(total(x.at[i].add(h))) - float(total(x.at[i].add(-h)))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-6, abs=1e-6), (i, grad[i], fd)


def test_map_fit_recovers_the_coefficients_of_simulated_bounces():
    b = _simulated(60, seed=2)
    fitted, fit = _bounces.fit_rebound(ppjax.BallParams().astype(jnp.float64), b, NAMES)
    for name, truth in TRUTH.items():
        value, sigma = fit.values[name], fit.sigma[name]
        assert float(getattr(fitted, name)) == pytest.approx(value)
        assert abs(value - truth) < 4 * sigma, (name, value, truth, sigma)
        assert 0 < sigma < 0.1 * max(abs(truth), 0.01), (name, sigma)
    assert fit.q == pytest.approx(0.1, rel=0.3) and fit.q_normal == pytest.approx(0.04, rel=0.5)
    assert fit.nll_after < fit.nll_before and fit.n_bounces == 60


SPEED_TRUTH = dict(TRUTH, e_zv=-0.02, a_angle=0.25, a_side=0.0015)


def _speed_numpy(c, vw):
    """The speed rebound's velocity after the bounce, written out (NumPy): eq. 5 with the restitution and the
    retention at the impact's speed and incidence, and the sidespin kick across the travel."""
    v, w = vw[:3], vw[3:]
    grip = c["a_angle"] * (abs(v[2]) / np.linalg.norm(v) - 0.5)
    kick = c["a_side"] * w[2] * np.array([-v[1], v[0]]) / np.hypot(v[0], v[1])
    return np.array(
        [
            (c["a1"] + grip) * v[0] + c["a3"] * w[1] + kick[0],
            (c["a2"] + grip) * v[1] + c["a4"] * w[0] + kick[1],
            -(c["e_z"] + c["e_zv"] * (abs(v[2]) - 3.0)) * v[2],
        ]
    )


def test_map_fit_recovers_the_sidespin_kick_of_simulated_bounces():
    """Bounces drawn from the speed rebound (NumPy) with a sidespin kick: the MAP fit of its velocity
    coefficients recovers them, and it explains the bounces better than eq. 5 fitted to the same."""
    rng = np.random.default_rng(7)
    b = _simulated(120, seed=4)
    true = b.impact + rng.multivariate_normal(np.zeros(6), b.impact_cov[0], len(b))
    after = np.stack([_speed_numpy(SPEED_TRUTH, x) for x in true]) + rng.normal(0, 0.05, (len(b), 3))
    b = dataclasses.replace(b, after=after)
    start = ppjax.BallParams(rebound="speed").astype(jnp.float64)
    _, fit = _bounces.fit_rebound(start, b, _bounces.VELOCITY_NAMES["speed"])
    for name, truth in SPEED_TRUTH.items():
        value, sigma = fit.values[name], fit.sigma[name]
        assert abs(value - truth) < 4 * sigma, (name, value, truth, sigma)
    assert fit.sigma["a_side"] < 0.2 * SPEED_TRUTH["a_side"]
    _, eq5 = _bounces.fit_rebound(ppjax.BallParams().astype(jnp.float64), b, NAMES)
    assert fit.nll_after < eq5.nll_after and fit.q < eq5.q


def test_prior_holds_coefficients_that_no_bounce_can_see():
    # No spin at all (and none in the filter's covariance): a3 and a4 multiply nothing, so only the prior
    # speaks for them; the velocity terms are still recovered. Without the prior they keep their start.
    b = _simulated(60, seed=3, spin_scale=0.0)
    start = ppjax.BallParams(a3=0.002, a4=-0.001).astype(jnp.float64)
    _, fit = _bounces.fit_rebound(start, b, NAMES)
    prior = calibration.PRIORS
    assert fit.values["a3"] == pytest.approx(prior["a3"].mean, abs=1e-6)
    assert fit.values["a4"] == pytest.approx(prior["a4"].mean, abs=1e-6)
    assert fit.sigma["a3"] == pytest.approx(prior["a3"].std, rel=1e-3)
    assert abs(fit.values["e_z"] - TRUTH["e_z"]) < 0.01 and abs(fit.values["a1"] - TRUTH["a1"]) < 0.05
    _, ml = _bounces.fit_rebound(start, b, NAMES, prior_weight=0.0)
    assert ml.values["a3"] == pytest.approx(0.002, abs=1e-6) and ml.values["a4"] == pytest.approx(
        -0.001, abs=1e-6
    )


def test_prior_holds_the_sidespin_kick_without_spin():
    # Bounces without spin: the kick multiplies nothing, so its prior alone speaks for it. (120 bounces: the
    # shape of the recovery test above, one compile for both.)
    b = _simulated(120, seed=3, spin_scale=0.0)
    start = ppjax.BallParams(rebound="speed", a_side=0.002).astype(jnp.float64)
    _, fit = _bounces.fit_rebound(start, b, _bounces.VELOCITY_NAMES["speed"])
    prior = calibration.PRIORS["a_side"]
    assert fit.values["a_side"] == pytest.approx(prior.mean, abs=1e-6)
    assert fit.sigma["a_side"] == pytest.approx(prior.std, rel=1e-3)


@pytest.mark.slow  # the tracker and the post-bounce flight fit compile
def test_bounces_measured_from_captures_recover_the_rebound():
    truth = params_from_dict(dict(TRUTH, k_d=0.14))
    traj = simulate(40, params=truth, seed=11, noise_m=0.001, spin_max=300.0)
    # One trajectory's last five captures before its bounce 0.3 m off along x: the gate rejects them and the
    # track restarts, so no filter runs at the bounce and that bounce is left out (not measured from zeros).
    row, pre, _ = _bounces.bounce_windows(truth, traj)[0]
    pos = traj.pos.copy()
    pos[row, pre[-5:], 0] += 0.3
    traj = dataclasses.replace(traj, pos=pos)
    b = _bounces.collect_bounces(truth, ppjax.FilterConfig(), traj)
    assert len(b) >= 30 and 1 <= b.left_out <= 6 and row not in b.rows
    # The velocity just after each bounce, from the flight fit, against the simulation's own: within the
    # covariance it reports (Mahalanobis distance, 3 dof: median 2.37, 95% below 7.81).
    r = b.after - np.stack([_true_after(truth, traj, i) for i in b.rows])
    m2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(b.after_cov), r)
    assert 1.0 < np.median(m2) < 4.0 and np.mean(m2 < 7.81) > 0.85, (np.median(m2), np.mean(m2 < 7.81))
    assert np.median(np.linalg.norm(r, axis=1)) < 0.04
    start = dataclasses.replace(
        truth, **{k: jnp.asarray(v) for k, v in zip(NAMES, (0.6, 0.6, 0.008, -0.008, 0.9))}
    )
    _, fit = _bounces.fit_rebound(start, b, NAMES)
    for name in ("a1", "a2", "e_z"):
        assert abs(fit.values[name] - TRUTH[name]) < max(4 * fit.sigma[name], 0.015), (name, fit.values[name])
    # The spin couplings come out smaller than the truth, with its sign: the filter's spin estimate before the
    # bounce is poor, and the fit is the best prediction from it (it does not see the true spin).
    for name in ("a3", "a4"):
        assert 0 < fit.values[name] / TRUTH[name] <= 1.2, (name, fit.values[name])


def _true_after(params, traj, i):
    """The simulated velocity just after row `i`'s bounce: its true state at the last capture before it, flown
    to the contact height with the true spin, through eq. 5."""
    k = np.flatnonzero(traj.mask[i])
    before = k[int(np.argmin(traj.true_state[i, k, 2])) - 1]
    spin = jnp.asarray(traj.true_spin[i])
    state = _bounces.to_contact(
        _bounces.flight_only(params), jnp.asarray(traj.true_state[i, before]), spin, 1.0
    )
    return np.asarray(ppjax.rebound(params, state[3:], spin)[0])


@pytest.mark.slow  # the flight fits before and after the bounces compile
def test_contact_height_measured_where_the_flights_meet():
    # Shots simulated with the rebound 6 mm below the rigid contact, measured from a model with it at the
    # rigid one: the flights fitted before and after each bounce meet at the simulation's contact.
    truth = params_from_dict(dict(TRUTH, contact_offset=-0.006))
    traj = simulate(24, params=truth, seed=5, noise_m=0.001, spin_max=200.0)
    rigid = dataclasses.replace(truth, contact_offset=jnp.asarray(0.0))
    contact = _bounces.measure_contact(rigid, traj, _bounces.bounce_windows(rigid, traj))
    assert contact.n_bounces >= 18 and contact.spread < 0.002
    assert contact.offset == pytest.approx(-0.006, abs=max(3 * contact.sigma, 5e-4)), contact
    assert 0 < contact.sigma < 0.001 and abs(contact.offset) <= abs(contact.measured)  # shrunk to the prior


@pytest.mark.slow  # two fits, each through the bounce stages
@pytest.mark.parametrize(
    "rebound, truth", [("linear", dict(a1=0.45, e_z=0.85)), ("friction", dict(mu=0.15, e_z=0.85))]
)
def test_every_rebound_model_is_refitted_to_the_bounces(rebound, truth):
    # The bounce stages run for each rebound model, not only the default: the contact height and then the
    # model's own velocity coefficients fitted to the measured bounces, moving them from the defaults most of the
    # way to the simulation's values (not all of it: the bounce fit reads the filter's spin before the bounce,
    # which its prior shrinks, and eq. 5's a3 trades with a1); the sidespin kick is the speed model's alone.
    data = simulate(40, params=ppjax.BallParams(rebound=rebound, **truth), seed=11, noise_m=0.002)
    start = ppjax.BallParams(rebound=rebound)
    # The physical stages alone (the learned rebound would ride on the speed model: its own test).
    res = calibration.fit(
        data, init=start, free="k_d", steps=15, polish=3, holdout=0.0, seed=0, learned="off"
    )
    assert res.params.rebound == rebound and "kick" not in res.choices
    assert res.rebound_fit is not None
    assert set(res.rebound_fit.values) == set(_bounces.VELOCITY_NAMES[rebound])
    # The contact height measured on the bounces: the simulation's rigid contact.
    assert res.contact_fit is not None and abs(res.contact_fit.offset) < 1e-3
    for name, value in truth.items():
        fitted, begun = float(getattr(res.params, name)), float(getattr(start, name))
        assert abs(fitted - value) < 0.5 * abs(begun - value), (name, begun, fitted, value)
