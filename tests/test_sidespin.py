"""The sidespin prior that Part B predicts under before the bounce (`FilterConfig.sidespin_prior_scale`).

The re-prior itself (`widen_sidespin_prior`) against the exact Gaussian posterior under the wider prior
(NumPy, float64 and float32), its identities, its gradient against finite differences, and where the tracker
applies it (before the track has crossed a bounce, not after); then its choice by the hitting error
(`calibration._sidespin`) against errors made up for each candidate (a clear gain is taken, a gain within the
noise is not, a steady gain is taken where a larger one is noisy, a loss at one lead is not bought by a gain at
another) and against the tracker's own errors on a simulated set whose spins its prior fits (the start kept)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppjax
from ppjax import calibration, simulate
from ppjax._model.config import config_from_dict
from ppjax._model.kalman import widen_sidespin_prior
from ppjax.calibration import _noise, _sidespin, _tuner

S = 50.0  # [rad/s] the prior std of the tests' filters
KICK = 0.004  # [m], the simulation's sidespin kick


def _posterior(prior_mean, prior_var, h, r, y):
    """The exact posterior of `x ~ N(prior_mean, diag(prior_var))` given `y = h x + N(0, r)` (NumPy)."""
    info = np.diag(1.0 / prior_var) + h.T @ np.linalg.solve(r, h)
    cov = np.linalg.inv(info)
    mean = cov @ (prior_mean / prior_var + h.T @ np.linalg.solve(r, y))
    return mean, cov


@pytest.fixture(scope="module")
def linear_case():
    """A 9-D Gaussian state seen through 5 noisy linear combinations (the sidespin among them, weakly)."""
    rng = np.random.default_rng(3)
    h = rng.normal(size=(5, 9))
    h[:, 8] *= 0.01  # the sidespin barely seen: its posterior stays near its prior
    r = np.diag(rng.uniform(0.5, 2.0, 5))
    mean0 = rng.normal(size=9)
    mean0[8] = 7.0
    var0 = np.concatenate([rng.uniform(1.0, 4.0, 8), [S**2]])
    y = rng.normal(size=5) * 3.0
    return h, r, mean0, var0, y


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
@pytest.mark.parametrize("scale", [1.0, 3.0, 30.0])
def test_widened_prior_is_the_posterior_under_the_wider_prior(linear_case, dtype, scale):
    h, r, mean0, var0, y = linear_case
    x, cov = _posterior(mean0, var0, h, r, y)
    wide_var = var0.copy()
    wide_var[8] *= scale
    want_x, want_cov = _posterior(mean0, wide_var, h, r, y)
    config = ppjax.FilterConfig(spin_prior_std=S, sidespin_prior_scale=scale).astype(dtype)
    got_x, got_cov = widen_sidespin_prior(config, jnp.asarray(x, dtype), jnp.asarray(cov, dtype), mean0[8])
    tol = 1e-9 if dtype == jnp.float64 else 2e-4
    assert np.allclose(got_x, want_x, rtol=tol, atol=tol * S)
    assert np.allclose(got_cov, want_cov, rtol=tol, atol=tol * S**2)
    if scale > 1:  # the sidespin leaves its prior mean, the more the less it was seen
        assert abs(want_x[8] - mean0[8]) > 1.5 * abs(x[8] - mean0[8])


def test_widening_leaves_a_known_spin_and_a_scale_of_one_alone():
    x = jnp.arange(9.0) * 0.3
    cov = jnp.eye(9).at[6:, 6:].set(0.0)  # a fixed spin: no spin covariance
    wide = ppjax.FilterConfig(sidespin_prior_scale=10.0)
    for config, c in ((wide, cov), (ppjax.FilterConfig(), jnp.eye(9) * 5.0)):
        x2, c2 = widen_sidespin_prior(config, x, c, 1.0)
        assert np.array_equal(x2, x) and np.array_equal(c2, c)


def test_widening_gain_stays_bounded_past_the_prior():
    # The spin's random walk can leave P_zz above spin_prior_std^2: the sidespin's gain stays at most the scale.
    config = ppjax.FilterConfig(spin_prior_std=S, sidespin_prior_scale=10.0).astype(jnp.float64)
    cov = jnp.eye(9, dtype=jnp.float64).at[8, 8].set(4 * S**2)
    x = jnp.zeros(9, jnp.float64).at[8].set(20.0)
    x2, c2 = widen_sidespin_prior(config, x, cov, 0.0)
    assert float(x2[8]) == pytest.approx(200.0) and float(c2[8, 8]) == pytest.approx(40 * S**2)


def test_widening_gradient_matches_finite_differences(linear_case):
    h, r, mean0, var0, y = linear_case
    x, cov = (jnp.asarray(a) for a in _posterior(mean0, var0, h, r, y))

    def f(log_scale, x):
        config = ppjax.FilterConfig(spin_prior_std=S, sidespin_prior_scale=1.0 + jnp.exp(log_scale))
        x2, c2 = widen_sidespin_prior(config.astype(jnp.float64), x, cov, mean0[8])
        return jnp.sum(jnp.sin(x2)) + jnp.sum(c2[8]) / S**2

    arg = (jnp.asarray(1.0, jnp.float64), x)
    grads = jax.grad(f, argnums=(0, 1))(*arg)
    eps = 1e-6
    fd_scale = (f(arg[0] + eps, x) - f(arg[0] - eps, x)) / (2 * eps)
    fd_x = [(f(arg[0], x.at[i].add(eps)) - f(arg[0], x.at[i].add(-eps))) / (2 * eps) for i in range(9)]
    assert float(grads[0]) == pytest.approx(float(fd_scale), rel=1e-6)
    assert np.allclose(grads[1], fd_x, rtol=1e-6, atol=1e-9)
    assert np.allclose(jax.jacfwd(f, argnums=1)(*arg), grads[1], rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def shots():
    """Player-like shots: sidespins up to 400 rad/s against a filter prior of `S`."""
    truth = ppjax.BallParams(rebound="speed", a_side=KICK).astype(jnp.float64)
    return truth, simulate(48, params=truth, seed=7, noise_m=0.002, spin_max=400.0)


def _narrow(scale=1.0):
    return ppjax.FilterConfig(spin_prior_std=S, sidespin_prior_scale=scale).astype(jnp.float64)


def test_tracker_widens_the_prior_before_the_bounce_only(shots):
    truth, traj = shots
    few = traj.select(np.arange(8))
    res = [ppjax.track(truth, few.t, few.pos, few.mask, few.plane, config=_narrow(c)) for c in (1.0, 10.0)]
    one, wide = (r.steps for r in res)
    bounce = ppjax.find_bounce(truth, few.t, few.true_state[..., :3], few.mask)
    j = np.arange(one.hit_raw.shape[1])[None, :]
    # A track restarted after its bounce has seen none: its prior is widened again.
    whole = np.asarray(res[0].n_restarts == 0)[:, None]
    valid = np.asarray(one.hit_raw_valid & wide.hit_raw_valid) & whole
    after = valid & (j > bounce[:, None] + 1) & (bounce[:, None] >= 0)
    before = valid & (j < bounce[:, None] - 1)
    moved = np.linalg.norm(np.asarray(wide.hit_raw - one.hit_raw)[..., :3], axis=-1)
    assert after.sum() > 50 and before.sum() > 50
    assert np.max(moved[after]) == 0.0  # the same filter, the same state: the same prediction
    assert np.median(moved[before]) > 1e-3  # [m]
    assert np.array_equal(one.state, wide.state)  # Part A is not touched


@pytest.mark.slow  # the Tracker's own compile
def test_tracker_streams_the_widened_predictions_as_track(shots):
    truth, traj = shots
    tr = traj.select(np.arange(1, 3))
    config = _narrow(10.0)
    res = ppjax.track(truth, tr.t, tr.pos, tr.mask, tr.plane, config=config).steps
    tracker = ppjax.Tracker(truth, tr.plane, config=config, dtype=jnp.float64)
    for i in range(2):
        tracker.reset()
        for j in np.flatnonzero(tr.mask[i]):
            pred = tracker.update(tr.t[i, j], tr.pos[i, j])
            assert bool(pred.valid) == bool(res.hit_valid[i, j])
            np.testing.assert_allclose(np.asarray(pred.hit), np.asarray(res.hit[i, j]), rtol=1e-9, atol=1e-9)


# The settings chosen by the hitting error (`_sidespin`, and `_noise`'s acceleration noise after the bounce, the
# same `Tuner`): (choose, candidate factors on the start, the field, the factors the tests below favour: a clear
# gain, one within the noise, a noisy and a steady gain; the label's unit).
STEPS = {
    "scale": (
        _sidespin.choose_sidespin_scale,
        _sidespin.SCALES,
        "sidespin_prior_scale",
        (10.0, 30.0, 30.0, 3.0),
        "",
    ),
    "after_bounce": (
        _noise.choose_after_bounce_scale,
        _noise.AFTER_BOUNCE_SCALES,
        "accel_scale_after_bounce",
        (2.0, 3.0, 3.0, 1.5),
        "",
    ),
}


def _start(step):
    """The model each step starts from: its field at 1 (a sidespin prior scale, a noise after the bounce)."""
    return ppjax.BallParams(rebound="speed"), ppjax.FilterConfig()


def _factor(step, params, config) -> float:
    """A candidate's factor on the start."""
    return round(float(getattr(config, STEPS[step][2])), 6)


def _made_up_errors(monkeypatch, step, factor_of, n=60, seed=0):
    """`capture_errors` replaced: 60 trajectories with one capture per lead bin (0.05 to 0.4 s), lognormal
    errors for the start, and each candidate's errors those times `factor_of(its factor on the start, lead)`
    (the same draws: paired, as the tracker's are). **Returns:** the choice."""
    rng = np.random.default_rng(seed)
    lead = np.tile(np.round(0.05 * np.arange(1, 9), 10), (n, 1))
    base = 0.02 * np.exp(rng.normal(0.0, 0.5, lead.shape))

    def fake(params, config, traj, plane=None, methods=("unfiltered",)):
        factor = _factor(step, params, config)
        noise = np.exp(rng.normal(0.0, 0.01, lead.shape)) if factor != 1 else 1.0
        return lead, base * factor_of(factor, lead) * noise

    monkeypatch.setattr(_tuner, "capture_errors", fake)
    return STEPS[step][0](*_start(step), None)


def _chosen_factor(step, choice) -> float:
    return _factor(step, *choice.apply(*_start(step)))


@pytest.mark.parametrize("step", STEPS)
def test_choice_takes_a_clear_gain_at_the_far_leads(monkeypatch, step):
    # 20% less error before the bounce (leads of 0.2 s and more), the same after it.
    _, factors, field, (clear, *_), unit = STEPS[step]
    choice = _made_up_errors(
        monkeypatch, step, lambda f, lead: np.where((f == clear) & (lead > 0.17), 0.8, 1.0)
    )
    assert choice.chosen == choice.best == factors.index(clear) and choice.support >= _tuner.CONFIDENCE
    assert _chosen_factor(step, choice) == clear and choice.fields == choice.candidates[choice.chosen]
    assert choice.scores[0] == 0 and choice.scores[choice.chosen] < 0
    assert f"chosen {clear:g}{unit}" in choice.lines()[0]
    assert choice.to_json()[field] == pytest.approx(float(choice.fields[field]))


@pytest.mark.parametrize("step", STEPS)
def test_choice_keeps_the_start_for_a_gain_within_the_noise(monkeypatch, step):
    # 0.3% less error, less than the paired draws' scatter.
    noisy = STEPS[step][3][1]
    choice = _made_up_errors(monkeypatch, step, lambda f, lead: np.where(f == noisy, 0.997, 1.0))
    assert choice.chosen == 0 and _chosen_factor(step, choice) == 1.0, choice
    assert "kept" in choice.lines()[0]


@pytest.mark.parametrize("step", STEPS)
def test_choice_takes_a_steady_gain_where_a_larger_one_is_noisy(monkeypatch, step):
    # The larger step: 20% less error before the bounce on half the trajectories, 10% more on the other half
    # (the lowest score, but not in 90% of the draws); the smaller one: 3% less on every one.
    _, factors, _, (_, _, noisy, steady), unit = STEPS[step]
    half = (np.arange(60) < 30)[:, None]

    def factor_of(f, lead):
        gain = {noisy: np.where(half, 0.8, 1.1), steady: 0.97}.get(f, 1.0)
        return np.where(lead > 0.17, gain, 1.0)

    choice = _made_up_errors(monkeypatch, step, factor_of)
    large, small = factors.index(noisy), factors.index(steady)
    assert choice.best == large and choice.support < _tuner.CONFIDENCE, choice
    assert choice.chosen == small and choice.supports[small] >= _tuner.CONFIDENCE, choice
    assert _chosen_factor(step, choice) == steady
    assert (
        f"chosen {steady:g}{unit}" in choice.lines()[0]
        and f"{noisy:g}{unit} scores lower" in choice.lines()[0]
    )
    assert choice.to_json()["supports"][large] == pytest.approx(choice.support)


@pytest.mark.parametrize("step", STEPS)
def test_choice_does_not_buy_a_loss_at_one_lead_with_gains_at_others(monkeypatch, step):
    # Three times the start: 10% better at four leads, 25% worse at the other four (a mean log ratio < 0).
    factor_of = lambda f, lead: np.where(f == 3, np.where(lead > 0.22, 1.25, 0.85), 1.0)  # noqa: E731
    choice = _made_up_errors(monkeypatch, step, factor_of)
    assert choice.chosen == 0 and choice.scores[STEPS[step][1].index(3.0)] > 0, choice


def test_no_choice_for_a_fixed_spin():
    config = ppjax.FilterConfig(spin_mode="fixed")
    assert _sidespin.choose_sidespin_scale(ppjax.BallParams(), config, None) is None  # nothing is tracked


@pytest.mark.slow  # four or five tracks of the set
@pytest.mark.parametrize("step", STEPS)
def test_tracker_keeps_the_start_that_fits_the_shots(shots, step):
    # The simulation's spins are within the default prior's spread (300 rad/s per component): a wider prior only
    # adds noise; the tracker's own errors say so.
    truth, traj = shots
    config = ppjax.FilterConfig().astype(jnp.float64)
    choice = STEPS[step][0](truth, config, traj)
    kept = choice.apply(truth, config)[1]
    assert choice.chosen == 0 and float(getattr(kept, STEPS[step][2])) == pytest.approx(1.0), choice
    assert all(s > 0 for s in choice.scores[1:]), choice.scores


def test_options_checked():
    with pytest.raises(ValueError, match="sidespin must be one of"):
        calibration.calibrate(None, sidespin="sometimes")  # checked before the data is looked at
    with pytest.raises(ValueError, match="after_bounce must be one of"):
        calibration.calibrate(None, after_bounce="sometimes")


def test_scale_checked_at_the_boundary_and_kept_by_the_model_file(tmp_path):
    with pytest.raises(ValueError, match="sidespin_prior_scale must be finite and >= 1"):
        ppjax.track(
            ppjax.BallParams(),
            np.zeros((1, 4)),
            np.zeros((1, 4, 3)),
            plane=np.array([1.0, 0.0, 0.0, 1.0]),
            config=_narrow(0.5),
        )
    with pytest.raises(ValueError, match='"sidespin_prior_scale" must be finite and >= 1'):
        config_from_dict({"sidespin_prior_scale": 0.9})
    path = tmp_path / "model.json"
    ppjax.save_params(ppjax.BallParams(), path, config=_narrow(3.0))
    assert float(ppjax.load_config(path).sidespin_prior_scale) == 3.0
