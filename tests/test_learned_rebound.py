"""The learned rebound (`rebound="learned"`, `ReboundResidual`) against independent references: a NumPy
forward pass of its network, the speed model exactly where it is unfitted, its weights through the model file,
gradients of `track` in its weights against central differences (float64), float32 against float64, and the
calibration's learned stage on simulated bounces (a correction the physics misses is learned and kept; where
the physics is exact the guard keeps the physics)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppjax
from ppjax._model import physics as ph
from ppjax._model.residual import HIDDEN, ReboundResidual
from ppjax.calibration import _bounces, _learned

VEL = np.array([3.2, -0.7, -3.1])


@pytest.fixture(scope="module")
def small_set():
    return ppjax.simulate(3, seed=11)


SPIN = np.array([40.0, -120.0, 25.0])


def _fitted_residual(seed=0, scale=0.2) -> ReboundResidual:
    rng = np.random.default_rng(seed)
    return ReboundResidual(
        out_weight=rng.normal(0, scale, (6, HIDDEN)),
        out_bias=rng.normal(0, scale, 6),
        linear_weight=rng.normal(0, scale, (6, 6)),
        hidden_inputs=np.array([1.0, 1.0, 1.0, 0.0, 1.0, 1.0]),
    )


def _numpy_correction(res: ReboundResidual, vel, spin):
    """The network written out in NumPy: the travel frame, the scaled inputs, tanh, the scaled outputs."""
    r = {k: np.asarray(getattr(res, k), np.float64) for k in vars(res)}
    norm = math.sqrt(vel[0] ** 2 + vel[1] ** 2 + 1e-4)
    h = np.array([vel[0], vel[1], 0.0]) / norm
    frame = np.stack([h, np.cross([0.0, 0.0, 1.0], h), [0.0, 0.0, 1.0]])
    u = np.concatenate([frame @ vel, frame @ spin]) / r["in_scale"]
    hidden = np.tanh(r["hidden_weight"] @ (r["hidden_inputs"] * u) + r["hidden_bias"])
    out = (r["out_weight"] @ hidden + r["linear_weight"] @ u + r["out_bias"]) * r["out_scale"]
    return frame.T @ out[:3], frame.T @ out[3:]


def test_learned_rebound_is_the_speed_model_plus_the_network():
    speed = ppjax.BallParams(e_zv=0.03, a_angle=0.1).astype(jnp.float64)
    res = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), _fitted_residual())
    learned = dataclasses.replace(speed, rebound="learned", residual=res)
    v2, w2 = ph.rebound(learned, jnp.asarray(VEL), jnp.asarray(SPIN))
    v_ref, w_ref = ph.speed_rebound(speed, jnp.asarray(VEL), jnp.asarray(SPIN))
    dv, dw = _numpy_correction(res, VEL, SPIN)
    np.testing.assert_allclose(np.asarray(v2), np.asarray(v_ref) + dv, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(w2), np.asarray(w_ref) + dw, rtol=1e-12, atol=1e-10)
    # Unfitted (the output layer at zero): the speed model, bit for bit.
    plain = dataclasses.replace(speed, rebound="learned", residual=ReboundResidual())
    for a, b in zip(ph.rebound(plain, jnp.asarray(VEL), jnp.asarray(SPIN)), (v_ref, w_ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_correction_turns_with_the_direction_of_play():
    """The network reads the impact in the travel frame: a shot turned about z gets the same correction,
    turned."""
    res = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), _fitted_residual(1))
    theta = 2.1
    rot = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    dv, dw = (np.asarray(a) for a in res.correction(jnp.asarray(VEL), jnp.asarray(SPIN)))
    dv_r, dw_r = (np.asarray(a) for a in res.correction(jnp.asarray(rot @ VEL), jnp.asarray(rot @ SPIN)))
    np.testing.assert_allclose(dv_r, rot @ dv, atol=1e-12)
    np.testing.assert_allclose(dw_r, rot @ dw, atol=1e-10)


def test_unfitted_learned_model_tracks_as_the_speed_model(small_set):
    traj = small_set
    base = ppjax.track(ppjax.BallParams(), traj.t, traj.pos, traj.mask, traj.plane)
    learned = ppjax.track(ppjax.BallParams(rebound="learned"), traj.t, traj.pos, traj.mask, traj.plane)
    for name in ("hit", "hit_cov", "state"):
        np.testing.assert_array_equal(
            np.asarray(getattr(learned.steps, name)), np.asarray(getattr(base.steps, name))
        )


def test_weights_round_trip_through_the_model_file(tmp_path):
    params = ppjax.BallParams(rebound="learned", residual=_fitted_residual(2), k_d=0.141)
    model = ppjax.Model(params, ppjax.FilterConfig(rebound_vel_std=0.4, rebound_lateral_std=0.2))
    ppjax.save_model(model, tmp_path / "m.json")
    back = ppjax.load_model(tmp_path / "m.json")
    assert back.params.rebound == "learned" and float(back.config.rebound_lateral_std) == pytest.approx(0.2)
    for name in vars(params.residual):
        np.testing.assert_array_equal(
            np.asarray(getattr(back.params.residual, name)), np.asarray(getattr(params.residual, name))
        )
    # A physical model's file holds no residual; an older file's one rebound level is the same across the travel.
    ppjax.save_model(ppjax.Model(), tmp_path / "p.json")
    assert "residual" not in (tmp_path / "p.json").read_text()
    (tmp_path / "old.json").write_text('{"filter": {"rebound_vel_std": 0.3}}')
    assert float(ppjax.load_model(tmp_path / "old.json").config.rebound_lateral_std) == pytest.approx(0.3)


@pytest.mark.parametrize(
    "values, message",
    [
        ({"rebound": "learned", "residual": {"out_bias": [0.0] * 5}}, "shape"),
        ({"rebound": "learned", "residual": {"in_scale": [1.0] * 5 + [-1.0]}}, "positive"),
        ({"rebound": "learned", "residual": {"weights": []}}, "unknown"),
        ({"rebound": "speed", "residual": {}}, "learned"),
    ],
)
def test_a_bad_residual_in_a_model_file_is_named(tmp_path, values, message):
    import json

    path = tmp_path / "bad.json"
    path.write_text(json.dumps(values))
    with pytest.raises(ValueError, match=message) as err:
        ppjax.load_model(path)
    assert "bad.json" in str(err.value)


def _weights_loss(small_set):
    traj = small_set.select(np.arange(2))
    res = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), _fitted_residual(3, scale=0.05))
    params = ppjax.BallParams(rebound="learned", residual=res).astype(jnp.float64)
    names = ("out_weight", "linear_weight", "hidden_weight")

    def loss(weights):
        p = dataclasses.replace(params, residual=dataclasses.replace(res, **dict(zip(names, weights))))
        r = ppjax.track(p, traj.t, traj.pos, traj.mask, traj.plane)
        return jnp.sum(jnp.where(r.steps.hit_valid[..., None], r.steps.hit, 0.0) ** 2)

    return loss, tuple(getattr(res, n) for n in names)


def test_track_derivative_in_the_network_weights_matches_central_differences(small_set):
    """Forward mode (what the calibration's hit loss uses) along a random direction of every trained array."""
    loss, x = _weights_loss(small_set)
    rng = np.random.default_rng(5)
    direction = tuple(jnp.asarray(rng.normal(size=a.shape)) for a in x)
    _, slope = jax.jit(lambda w, d: jax.jvp(loss, (w,), (d,)))(x, direction)
    f = jax.jit(loss)
    h = 1e-6
    fd = (
        float(f(tuple(a + h * d for a, d in zip(x, direction))))
        - float(f(tuple(a - h * d for a, d in zip(x, direction))))
    ) / (2 * h)
    assert abs(float(slope)) > 1e-6 and float(slope) == pytest.approx(fd, rel=1e-5, abs=1e-8)


@pytest.mark.slow  # reverse mode through the whole tracker: a long compile
def test_track_gradient_in_the_network_weights_matches_central_differences(small_set):
    loss, x = _weights_loss(small_set)
    grads = jax.jit(jax.grad(loss))(x)
    f = jax.jit(loss)
    for arg, index in ((0, (0, 3)), (1, (2, 1)), (2, (5, 1))):
        h = 1e-6
        up = tuple(a.at[index].add(h) if i == arg else a for i, a in enumerate(x))
        down = tuple(a.at[index].add(-h) if i == arg else a for i, a in enumerate(x))
        fd = (float(f(up)) - float(f(down))) / (2 * h)
        assert float(grads[arg][index]) == pytest.approx(fd, rel=1e-5, abs=1e-7), (arg, index)


def test_learned_model_in_float32_matches_float64(small_set):
    traj = small_set
    params = ppjax.BallParams(rebound="learned", residual=_fitted_residual(4, scale=0.05))
    out = {}
    for dtype in (jnp.float32, jnp.float64):
        r = ppjax.track(
            params.astype(dtype),
            *(jnp.asarray(a, dtype) for a in (traj.t, traj.pos)),
            traj.mask,
            jnp.asarray(traj.plane, dtype),
        )
        out[dtype] = np.where(
            np.asarray(r.steps.hit_valid)[..., None], np.asarray(r.steps.hit, np.float64), 0.0
        )
    assert np.asarray(out[jnp.float32]).dtype == np.float64
    np.testing.assert_allclose(out[jnp.float32], out[jnp.float64], atol=2e-3)


def _bounces_from(rebound_params, m, seed):
    """Simulated bounce measurements: the filter's estimate of the impact, the true impact from its
    posterior, the velocity after from `rebound_params`' rebound, the flight fit's error and a model error."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-math.pi, math.pi, m)
    speed = rng.uniform(2.0, 6.0, m)
    vel = np.stack([speed * np.cos(heading), speed * np.sin(heading), -rng.uniform(1.5, 4.5, m)], 1)
    spin = rng.normal(0, 60, (m, 3))
    impact = np.concatenate([vel, spin], 1)
    p_cov = np.diag([0.03**2] * 3 + [20.0**2] * 3)
    true = impact + rng.multivariate_normal(np.zeros(6), p_cov, m)
    f = jax.jit(jax.vmap(lambda x: ph.rebound(rebound_params, x[:3], x[3:])[0]))
    after = np.asarray(f(jnp.asarray(true))) + rng.normal(0, 0.03, (m, 3))
    c_post = 0.02**2 * np.eye(3)
    return _bounces.Bounces(
        np.arange(m),
        impact,
        np.broadcast_to(p_cov, (m, 6, 6)).copy(),
        after,
        np.broadcast_to(c_post, (m, 3, 3)).copy(),
    )


def test_learned_stage_learns_what_the_physics_misses_and_keeps_the_physics_where_it_is_exact():
    eq5 = ppjax.BallParams(a3=0.0, a4=0.0, b3=0.0, b4=0.0).astype(jnp.float64)
    # The truth retains less of the travel at speed: a smooth correction of the incoming speed.
    truth = dataclasses.replace(eq5, rebound="friction", mu=0.15)
    learned, fit = _learned.fit_learned(eq5, _bounces_from(truth, 120, seed=0), steps=250)
    assert fit.kept and learned.rebound == "learned", fit.lines()
    assert fit.rms_learned[0] < 0.8 * fit.rms_physical[0], fit.lines()
    assert set(fit.levels) == {"rebound_vel_std", "rebound_lateral_std", "rebound_normal_std"}
    # Exact physics: nothing to learn, the physical rebound is kept and its noise levels are near the truth's 0.
    same, fit = _learned.fit_learned(eq5, _bounces_from(eq5, 120, seed=1), steps=250)
    assert not fit.kept and same is eq5, fit.lines()
    assert max(fit.levels.values()) < 0.05, fit.lines()


def test_learned_stage_starts_from_what_the_bounces_say_of_every_coefficient():
    """The start of the learned rebound carries the refit's rebound on top of the physical one: for shots along
    one axis of the table a change of eq. 5's coefficients is linear in the travel frame, so the start
    reproduces it."""
    physical = ppjax.BallParams().astype(jnp.float64)
    refit = dataclasses.replace(physical, a2=jnp.asarray(0.7), a4=jnp.asarray(-0.001), e_z=jnp.asarray(0.93))
    b = _bounces_from(physical, 40, seed=2)
    along_y = b.impact * np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    along_y[:, 1] = np.abs(along_y[:, 1]) + 2.0
    b = dataclasses.replace(b, impact=along_y)
    learned, _ = _learned.fit_learned(physical, b, prior=refit, steps=0, force=True)
    f = jax.vmap(lambda p, x: ph.rebound(p, x[:3], x[3:])[0], in_axes=(None, 0))
    x = jnp.asarray(b.impact)
    # (to the travel frame's smoothing of the direction at low speed, 1e-5 relative here)
    np.testing.assert_allclose(np.asarray(f(learned, x)), np.asarray(f(refit, x)), atol=1e-4)


def test_a_learned_model_file_reaches_the_tracker_whole(tmp_path, small_set):
    """Saved, loaded and streamed one capture at a time, a learned model predicts what `track` does with it."""
    model = ppjax.Model(ppjax.BallParams(rebound="learned", residual=_fitted_residual(6, scale=0.05)))
    ppjax.save_model(model, tmp_path / "m.json")
    loaded = ppjax.load_model(tmp_path / "m.json")
    traj, plane = small_set.select(np.arange(1)), np.asarray(small_set.plane)
    tracker = ppjax.Tracker(loaded, plane=plane)
    captured = np.flatnonzero(traj.mask[0])
    for k in captured:
        pred = tracker.update(t=float(traj.t[0, k]), pos=traj.pos[0, k])
    res = ppjax.track(model, traj.t, traj.pos, traj.mask, plane)
    assert bool(pred.valid) and bool(res.steps.hit_valid[0, captured[-1]])
    np.testing.assert_allclose(np.asarray(pred.hit), np.asarray(res.steps.hit[0, captured[-1]]), atol=1e-5)
