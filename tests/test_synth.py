"""ppjax.simulate: the truth against an independent NumPy re-simulation, the shot conditions, the
noise, determinism, and the jitter, drop and outlier options."""

import numpy as np
import pytest
from test_physics import np_rk4, reference

from ppjax import simulate
from ppjax._model.params import BallParams, params_to_dict

N = 24
FINE = 0.0005  # the re-simulation's sample spacing [s]; every 10th sample is a 200 Hz capture time
P = params_to_dict(BallParams())
CONTACT = P["table_height"] + P["ball_radius"]
NET_TOP = CONTACT + P["net_height"]


@pytest.fixture(scope="module")
def base():
    return simulate(N, seed=0)


@pytest.fixture(scope="module")
def resim(base):
    """The NumPy reference (RK4 at 0.5 ms, impacts bisected to 1e-12 s) from each shot's launch state."""
    times = np.arange(round(base.true_hit[:, 3].max() / FINE) + 3) * FINE
    states, spins, impacts = reference(P, base.true_state[:, 0], base.true_spin, times, h_max=FINE)
    return times, states, spins, impacts


def test_layout(base):
    n, length = base.t.shape
    assert n == N and base.pos.shape == (N, length, 3) and base.true_state.shape == (N, length, 6)
    assert base.true_spin.shape == (N, 3) and base.true_hit.shape == (N, 4)
    assert list(base.names[:3]) == ["syn000", "syn001", "syn002"]
    np.testing.assert_allclose(base.plane, [1.0, 0.0, 0.0, 1.37 + 0.3], rtol=0, atol=1e-15)
    lengths = base.mask.sum(axis=1)
    for i in range(N):
        k = lengths[i]
        assert base.mask[i, :k].all() and not base.mask[i, k:].any()  # no drops by default: padding only
        np.testing.assert_allclose(base.t[i, :k], np.arange(k) / 200.0, rtol=0, atol=1e-12)
        # Captures run up to the crossing.
        assert base.t[i, k - 1] <= base.true_hit[i, 3] < base.t[i, k - 1] + 0.005
        assert np.all(base.t[i, k:] == base.t[i, k - 1])
        assert np.all(base.pos[i, k:] == 0) and np.all(base.true_state[i, k:] == 0)
    # Launches as specified.
    s0 = base.true_state[:, 0]
    assert np.all((s0[:, 0] >= -1.67) & (s0[:, 0] <= -1.37))
    assert np.all(np.abs(s0[:, 1]) <= 0.5)
    assert np.all((s0[:, 2] >= 0.1) & (s0[:, 2] <= 0.4))
    speed = np.linalg.norm(s0[:, 3:], axis=1)
    assert np.all((speed >= 4.0) & (speed <= 12.0)) and np.all(s0[:, 3] > 0)
    assert np.all(np.linalg.norm(base.true_spin, axis=1) <= 600.0)


def test_true_state_matches_independent_resimulation(base, resim):
    times, states, _, _ = resim
    length = base.t.shape[1]
    ref = states[:, ::10][:, :length]  # the reference at the capture times k / 200 s
    np.testing.assert_allclose(times[::10][:length], np.arange(length) / 200.0, rtol=0, atol=1e-12)
    err = np.abs(ref - base.true_state)[base.mask]
    print(f"\ntrue_state vs NumPy reference: {err[:, :3].max():.1e} m, {err[:, 3:].max():.1e} m/s")
    # RK4 at 1 ms and at 0.5 ms are both within ~1e-11 m of the flow; the bounce is located to ~1e-12 s
    # in both.
    assert err[:, :3].max() < 1e-8 and err[:, 3:].max() < 1e-7


def test_every_shot_clears_the_net_and_bounces_once_on_the_far_half(base, resim):
    times, states, _, impacts = resim
    for i in range(N):
        t_hit = base.true_hit[i, 3]
        bounces = [(t, p) for j, t, p in impacts if j == i and t < t_hit]
        assert len(bounces) == 1, f"shot {i}: {len(bounces)} bounces before the plane"
        t_bounce, p_bounce = bounces[0]
        assert 0.0 < p_bounce[0] < 1.37 and abs(p_bounce[1]) < 0.7625
        # The ball centre passes x = 0 above net + radius (linear interpolation at 0.5 ms: < 1e-6 m off).
        x = states[i, :, 0]
        k = int(np.argmax((x[:-1] < 0) & (x[1:] >= 0)))
        assert times[k + 1] < t_bounce
        frac = -x[k] / (x[k + 1] - x[k])
        z_net = states[i, k, 2] + frac * (states[i, k + 1, 2] - states[i, k, 2])
        assert z_net > NET_TOP - 1e-6, f"shot {i}: {z_net:.4f} m over the net"


def test_true_hit_lies_on_the_plane_at_the_stated_time(base, resim):
    times, states, spins, _ = resim
    n, d = base.plane[:3], base.plane[3]
    hit = base.true_hit
    np.testing.assert_allclose(hit[:, :3] @ n, d, rtol=0, atol=1e-12)
    assert np.all(hit[:, 2] > CONTACT)  # above the table height
    for i in range(N):
        # The independent crossing: the first 0.5 ms interval that crosses (along +n), then bisection on the
        # RK4 flight (no bounce in that interval: the spin does not change).
        signed = states[i, :, :3] @ n - d
        k = int(np.argmax((signed[:-1] < 0) & (signed[1:] >= 0)))
        assert signed[k + 1] >= 0 and np.all(signed[: k + 1] < 0)
        assert np.array_equal(spins[i, k], spins[i, k + 1])
        s, w = states[i, k : k + 1], spins[i, k : k + 1]
        lo, hi = 0.0, FINE
        while hi - lo > 1e-13:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if np_rk4(P, s, w, mid)[0, :3] @ n < d else (lo, mid)
        tau = 0.5 * (lo + hi)
        assert abs(times[k] + tau - hit[i, 3]) < 1e-9
        np.testing.assert_allclose(hit[i, :3], np_rk4(P, s, w, tau)[0, :3], rtol=0, atol=1e-8)


def test_position_noise(base):
    residual = (base.pos - base.true_state[..., :3])[base.mask]
    assert residual.shape[0] > 1000
    std = residual.std(axis=0)
    # ~2800 samples per axis: the sample std is within ~1.3% (1 sigma) of the true one.
    np.testing.assert_allclose(std, 0.002, rtol=0.06)
    assert np.all(np.abs(residual.mean(axis=0)) < 4 * 0.002 / np.sqrt(residual.shape[0]))


def test_deterministic_for_a_seed(base):
    # Same seed: the same set, and a smaller set is a prefix of a larger one (shots kept in the order drawn,
    # one capture stream per shot).
    small = simulate(6, seed=0)
    length = small.t.shape[1]
    for key in ("t", "pos", "mask", "true_state"):
        np.testing.assert_array_equal(getattr(small, key), getattr(base, key)[:6, :length])
    assert not base.mask[:6, length:].any()
    for key in ("true_spin", "true_hit", "names"):
        np.testing.assert_array_equal(getattr(small, key), getattr(base, key)[:6])
    other = simulate(6, seed=1)
    assert not np.allclose(other.true_hit, base.true_hit[:6])


def test_drop_and_outlier_options(base):
    noisy = simulate(N, seed=0, drop_prob=0.2, outlier_prob=0.1)
    # The same shots and the same truth: only the captures change.
    np.testing.assert_array_equal(noisy.true_hit, base.true_hit)
    np.testing.assert_array_equal(noisy.true_state, base.true_state)
    np.testing.assert_array_equal(noisy.t, base.t)
    valid = base.mask
    dropped = valid & ~noisy.mask
    assert not np.any(noisy.mask & ~valid)
    n_valid = valid.sum()
    # ~2900 captures: a Bernoulli(0.2) fraction has a std of 0.007.
    assert abs(dropped.sum() / n_valid - 0.2) < 0.03
    assert np.all(noisy.pos[dropped] == 0)
    kept = noisy.mask
    displacement = np.linalg.norm(noisy.pos - noisy.true_state[..., :3], axis=-1)[kept]
    outliers = displacement > 0.2  # 2 mm noise never reaches 0.2 m
    assert abs(outliers.mean() - 0.1) < 0.03
    assert np.all((displacement[outliers] > 0.3 - 0.01) & (displacement[outliers] < 1.0 + 0.01))
    # The other captures are the clean ones, noise and all.
    clean_pos = base.pos[kept][~outliers]
    np.testing.assert_array_equal(noisy.pos[kept][~outliers], clean_pos)
    assert np.linalg.norm(base.pos - base.true_state[..., :3], axis=-1)[valid].max() < 0.02


def test_timestamp_jitter():
    tr = simulate(6, seed=2, jitter_s=0.001)
    for i in range(len(tr)):
        t = tr.t[i, tr.mask[i]]
        assert np.all(np.diff(t) >= 0) and t[0] >= 0 and t[-1] <= tr.true_hit[i, 3]
        assert np.abs(t - np.round(t * 200) / 200).max() > 1e-4  # off the 200 Hz grid
        # Re-simulate from the first capture (before the bounce, so the spin is still the launch spin).
        truth = tr.true_state[i, tr.mask[i]]
        ref, _, _ = reference(P, truth[:1], tr.true_spin[i : i + 1], t, h_max=FINE)
        np.testing.assert_allclose(truth, ref[0], rtol=0, atol=1e-7)


def test_invalid_arguments():
    with pytest.raises(ValueError):
        simulate(0)
    with pytest.raises(ValueError):
        simulate(2, drop_prob=1.5)
    with pytest.raises(ValueError):
        simulate(2, plane=[0.0, 0.0, 0.0, 1.0])
    with pytest.raises(ValueError):
        simulate(2, rate_hz=-1.0)


def test_cli_simulate_writes_a_loadable_set(tmp_path, capsys):
    from ppjax._cli import main
    from ppjax._data.sets import load_trajectories

    out = tmp_path / "syn.npz"
    assert main(["simulate", "--n", "3", "--out", str(out), "--seed", "0"]) == 0
    assert "3 trajectories" in capsys.readouterr().out
    loaded = load_trajectories(out)
    direct = simulate(3, seed=0)
    for key in ("t", "pos", "mask", "true_state", "true_spin", "true_hit", "plane"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(direct, key))
