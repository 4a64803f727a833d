"""The streams a robot meets, through the streaming `Tracker`: a second bounce, a net hit, a rolling ball, a clock
that jumps back, frames delivered twice, a new ball before the old one is out; and Trackers in threads.

One Tracker per dtype for the whole module (`reset()` between balls): two compiles. Every stream checks, capture
by capture, that whatever is valid is finite (`_stream`); each test then asserts what the fault must produce.
"""

import threading
import time
from pathlib import Path

import numpy as np
import pytest

import ppjax
from ppjax._run import tracker as _tracker

ROOT = Path(__file__).resolve().parents[1]
PLANE = np.array([1.0, 0.0, 0.0, 1.67])
MODEL = ppjax.Model()
N_INIT = MODEL.config.n_init
MAX_REJECTS = MODEL.config.max_rejects
RESET_GAP = float(MODEL.config.reset_gap)
RATE_HZ = 200.0
# float32 against float64 for the same captures on other clocks (rounding of the relative times only).
CLOSE = {np.dtype(np.float64): 1e-6, np.dtype(np.float32): 1e-3}


@pytest.fixture(scope="module", params=[np.float64, np.float32], ids=["float64", "float32"])
def tracker(request):
    return ppjax.Tracker(MODEL, PLANE, dtype=request.param)


@pytest.fixture(scope="module")
def shots():
    """The first few balls of the shipped synthetic set (200 Hz, 2 mm noise), as (t, pos, true_hit)."""
    d = ppjax.load_trajectories(ROOT / "data" / "synthetic_200hz.npz")
    out = []
    for i in range(6):
        k = np.flatnonzero(d.mask[i])
        out.append((d.t[i, k], d.pos[i, k], d.true_hit[i]))
    return out


class Run:
    """One stream's outputs, capture by capture (NumPy, float64)."""

    def __init__(self, preds):
        self.valid = np.array([bool(p.valid) for p in preds])
        self.hit = np.array([p.hit for p in preds])
        self.hit_cov = np.array([np.asarray(p.hit_cov, np.float64) for p in preds])
        self.filtered = np.array([bool(p.step.filtered) for p in preds])
        self.accepted = np.array([bool(p.step.accepted) for p in preds])
        self.state = np.array([np.asarray(p.step.state, np.float64) for p in preds])


def _stream(tracker, t, pos, present=None, *, reset=True) -> Run:
    """Feed captures one by one; every valid output finite, every filtered state finite; a status name."""
    if reset:
        tracker.reset()
    present = np.ones(len(t), bool) if present is None else present
    preds = [tracker.update(tk, zk, present=bool(m)) for tk, zk, m in zip(t, pos, present)]
    run = Run(preds)
    assert np.all(np.isfinite(run.hit[run.valid])) and np.all(np.isfinite(run.hit_cov[run.valid]))
    assert np.all(run.hit[~run.valid] == 0)
    assert np.all(np.isfinite(run.state[run.filtered]))
    assert tracker.status in ppjax.STATUS_NAMES
    return run


def _simulate(state0, n, seed=0):
    """A simulated ball (no spin) sampled at 200 Hz from t = 0, with 2 mm noise: (t, noisy pos, true states)."""
    t = np.arange(n) / RATE_HZ
    states = np.asarray(ppjax.integrate(MODEL.params, np.asarray(state0, float), np.zeros(3), t)[0])
    rng = np.random.default_rng(seed)
    return t, states[:, :3] + rng.normal(0, 0.002, (n, 3)), states


# ------------------------------------------------------------------------------------------------------------
# The table and the net
# ------------------------------------------------------------------------------------------------------------


def test_second_bounce(tracker):
    """A ball that bounces twice on the table (at x = -0.62 and 0.76 m) is tracked across both bounces, and
    the hit predicted through them converges on the crossing.

    The default fusion follows the newest prediction, whose scatter just after the second bounce (few captures
    of the new flight) no average hides: there the check is that each error lies within three standard
    deviations of the reported covariance; the last 0.15 s before the crossing, when a robot commits, must be
    within 2 cm and 5 ms."""
    launch = [-1.2, 0.0, 0.3, 5.5, 0.0, -2.0]
    t, pos, _ = _simulate(launch, 194)
    full = np.r_[t, 0.97]  # one sample past the plane
    states, _, bounced = ppjax.integrate(MODEL.params, np.asarray(launch), np.zeros(3), full, bounces=True)
    assert np.flatnonzero(np.asarray(bounced)).tolist() == [22, 121]  # two bounces before the plane
    truth = _crossing(full, np.asarray(states))
    run = _stream(tracker, t, pos)
    assert tracker.status == "ok"
    assert run.filtered[N_INIT - 1 :].all() and run.accepted.sum() >= len(t) - N_INIT
    after = run.valid.copy()
    after[:130] = False  # past the second bounce (capture 121)
    assert after.sum() > 50
    err = np.abs(run.hit[after] - truth)
    std = np.sqrt(np.diagonal(run.hit_cov[after], axis1=1, axis2=2))
    assert np.all(err[:, 1:] <= 3 * std[:, 1:])  # y, z, t (x is the plane's)
    late = truth[3] - t[after] < 0.15
    assert late.sum() > 20 and err[late, 1:3].max() < 0.02 and err[late, 3].max() < 0.005
    assert np.all(np.abs(run.hit[-1] - truth)[1:] < [0.005, 0.005, 0.002])


def _crossing(t, states):
    """The first crossing of `PLANE` between two samples of a true trajectory, interpolated."""
    hit, _, ok, _ = ppjax.crossing_from_captures(
        t[None], states[None, :, :3], np.ones((1, len(t)), bool), PLANE
    )
    assert ok[0]
    return hit[0]


@pytest.mark.parametrize("kind", ["stop", "reversal"])
def test_net_hit(tracker, kind):
    """A ball that hits the net (its velocity stops or reverses at x = 0): the captures after it are gated,
    the track restarts, and no hit is valid from then on (the ball no longer reaches the plane)."""
    launch = [-1.5, 0.0, 0.3, 6.0, 0.0, 1.0]
    t, pos, states = _simulate(launch, 200)
    k = int(np.argmax(states[:, 0] >= 0.0))
    hit_net = states[k].copy()
    hit_net[3:5] = 0.0 if kind == "stop" else -0.3 * hit_net[3:5]
    hit_net[5] = min(hit_net[5], 0.0)
    rest = np.asarray(ppjax.integrate(MODEL.params, hit_net, np.zeros(3), t[k:])[0])[:, :3]
    pos[k:] = rest + np.random.default_rng(1).normal(0, 0.002, rest.shape)
    run = _stream(tracker, t, pos)
    assert run.valid[k - 1]  # the prediction before the net
    assert not run.accepted[k + 1 : k + MAX_REJECTS].any()  # gated
    assert not run.valid[k + MAX_REJECTS + N_INIT :].any()
    assert run.filtered[-1]  # the new track follows the ball


def test_rolling_ball(tracker):
    """A ball rolling along the table (centre at the contact height, slowing down): tracked to within 1 cm,
    nothing gated, and no hitting point (it never flies to the plane)."""
    t = np.arange(300) / RATE_HZ
    x = -0.5 + 1.2 * t - 0.1 * t**2
    true = np.stack([x, np.full_like(t, 0.1), np.full_like(t, 0.02)], axis=1)
    pos = true + np.random.default_rng(2).normal(0, 0.002, true.shape)
    run = _stream(tracker, t, pos)
    assert run.filtered[N_INIT - 1 :].all() and run.accepted[N_INIT - 1 :].all()
    assert np.abs(run.state[N_INIT + 20 :, :3] - true[N_INIT + 20 :]).max() < 0.01
    assert not run.valid.any() and tracker.status == "no_crossing"


# ------------------------------------------------------------------------------------------------------------
# Clocks and frames
# ------------------------------------------------------------------------------------------------------------


def test_clock_jumps_back(tracker, shots):
    """The clock jumps back 1 s mid-flight: that capture starts a new track and the fusion starts over, so no
    hit of the old clock stays valid; the new track predicts again, on the new clock, as a fresh Tracker
    does from the same captures."""
    t, pos, truth = shots[0]
    k = 40
    jumped = np.where(np.arange(len(t)) >= k, t - 1.0, t)
    run = _stream(tracker, jumped, pos)
    assert run.valid[k - 1]
    assert not run.valid[k : k + N_INIT - 1].any() and not run.filtered[k : k + N_INIT - 1].any()
    assert run.valid[k + N_INIT - 1 :].all()
    shifted = truth - [0, 0, 0, 1.0]
    assert np.all(np.abs(run.hit[k:][run.valid[k:]] - shifted)[:, 3] < 0.05)
    fresh = _stream(tracker, jumped[k:], pos[k:])
    np.testing.assert_array_equal(fresh.valid, run.valid[k:])
    np.testing.assert_allclose(run.hit[k:], fresh.hit, rtol=0, atol=CLOSE[tracker.dtype])
    assert np.all(np.abs(run.hit[-1] - shifted)[1:] < [0.01, 0.01, 0.005])


def test_clock_jitters_back(tracker, shots):
    """A capture 10 ms older than the last one (within `reset_gap`) is a late frame: dropped, the prediction
    stays as it was, and the rest of the stream is the clean one's, bit for bit."""
    t, pos, _ = shots[1]
    k = 40
    late = np.r_[t[:k], t[k - 1] - 0.01, t[k:]]
    late_pos = np.r_[pos[:k], pos[k - 3 : k - 2], pos[k:]]
    assert 0 < 0.01 < RESET_GAP
    clean = _stream(tracker, t, pos)
    run = _stream(tracker, late, late_pos)
    assert not run.accepted[k]
    np.testing.assert_array_equal(run.hit[k], run.hit[k - 1])
    np.testing.assert_array_equal(np.delete(run.hit, k, axis=0), clean.hit)
    np.testing.assert_array_equal(np.delete(run.valid, k), clean.valid)


def test_clock_jumps_back_a_day(tracker, shots):
    """A jump back by 1e5 s: the relative clock re-anchors (float32 keeps its 5 ms steps), and the new track is
    a fresh Tracker's, bit for bit."""
    t, pos, truth = shots[2]
    k = 30
    jumped = np.where(np.arange(len(t)) >= k, t - 1e5, t)
    run = _stream(tracker, jumped, pos)
    fresh = _stream(tracker, jumped[k:], pos[k:])
    np.testing.assert_array_equal(run.hit[k:], fresh.hit)
    np.testing.assert_array_equal(run.valid[k:], fresh.valid)
    assert run.valid[-1] and np.all(np.abs(run.hit[-1] - (truth - [0, 0, 0, 1e5]))[1:] < [0.01, 0.01, 0.005])


def test_duplicated_frames(tracker, shots):
    """Frames delivered twice (the same time and position; one while the filter starts, then every 7th): each
    repeat is dropped, and the predictions are those without the repeats, bit for bit."""
    t, pos, _ = shots[3]
    idx = np.sort(np.r_[np.arange(len(t)), 1, np.arange(5, len(t), 7)])
    clean = _stream(tracker, t, pos)
    run = _stream(tracker, t[idx], pos[idx])
    repeat = np.r_[False, idx[1:] == idx[:-1]]
    assert not run.accepted[repeat].any()
    np.testing.assert_array_equal(run.hit[~repeat], clean.hit)
    np.testing.assert_array_equal(run.hit_cov[~repeat], clean.hit_cov)
    np.testing.assert_array_equal(run.valid[~repeat], clean.valid)
    np.testing.assert_array_equal(run.hit[repeat], run.hit[np.flatnonzero(repeat) - 1])


def test_missing_captures(tracker, shots):
    """Camera drop-outs (`present=False` and NaN positions, 20% of the captures): valid outputs stay finite and
    the last hit is within 1 cm / 5 ms of the crossing."""
    t, pos, truth = shots[4]
    rng = np.random.default_rng(5)
    drop = rng.random(len(t)) < 0.2
    drop[:N_INIT] = False
    nan = drop & (rng.random(len(t)) < 0.5)
    pos = np.where(nan[:, None], np.nan, pos)
    run = _stream(tracker, t, pos, present=~(drop & ~nan))
    assert not run.accepted[drop].any()
    assert run.valid[-1] and np.all(np.abs(run.hit[-1] - truth)[1:] < [0.01, 0.01, 0.005])


# ------------------------------------------------------------------------------------------------------------
# A new ball
# ------------------------------------------------------------------------------------------------------------


def test_new_ball_before_the_old_one_is_out(tracker, shots):
    """Ball B starts 5 ms after ball A's 40th capture, without `reset`: the gate rejects B's first captures
    (A's hit stays valid meanwhile: nothing yet says the ball is another), the track restarts on B, and from
    that capture on the predictions are a fresh Tracker's on the same captures; at the end, within 1 mm / 0.5 ms
    of a fresh Tracker's on all of B. With `reset()` between them, B's predictions are a fresh Tracker's, bit
    for bit."""
    ta, pa = shots[0][0][:40], shots[0][1][:40]
    tb, pb, truth_b = shots[5]
    tb = tb + ta[-1] + 0.005 - tb[0]
    fresh = _stream(tracker, tb, pb)
    _stream(tracker, ta, pa)
    run = _stream(tracker, tb, pb, reset=False)
    assert not run.accepted[: MAX_REJECTS - 1].any()  # gated against ball A
    r = int(np.argmin(run.filtered))  # the restart
    assert 0 < r <= MAX_REJECTS and not run.valid[r : r + N_INIT - 1].any()
    restarted = _stream(tracker, tb[r:], pb[r:])
    np.testing.assert_array_equal(run.valid[r:], restarted.valid)
    np.testing.assert_allclose(run.hit[r:], restarted.hit, rtol=0, atol=CLOSE[tracker.dtype])
    assert run.valid[-1] and np.all(np.abs(run.hit[-1] - fresh.hit[-1])[1:] < [0.001, 0.001, 0.0005])
    _stream(tracker, ta, pa)
    tracker.reset()
    again = _stream(tracker, tb, pb, reset=False)
    np.testing.assert_array_equal(again.hit, fresh.hit)
    np.testing.assert_array_equal(again.hit_cov, fresh.hit_cov)
    shift = tb[0] - shots[5][0][0]
    assert np.all(np.abs(fresh.hit[-1] - (truth_b + [0, 0, 0, shift]))[1:] < [0.01, 0.01, 0.005])


# ------------------------------------------------------------------------------------------------------------
# Threads: one Tracker per camera or robot
# ------------------------------------------------------------------------------------------------------------


def _all_fields(preds):
    return [np.asarray(leaf) for p in preds for leaf in (p.hit, p.hit_cov, p.valid, *p.step)]


def test_trackers_in_threads_match_the_serial_run(tracker, shots):
    """Four Trackers built and run in four threads at once, one ball each, give exactly what one Tracker gives
    for the same balls in turn: no state is shared between them."""
    balls = shots[:4]
    serial = []
    for t, pos, _ in balls:
        tracker.reset()
        serial.append(_all_fields([tracker.update(tk, zk) for tk, zk in zip(t, pos)]))
    barrier = threading.Barrier(len(balls))
    got, errors = [None] * len(balls), []

    def work(i):
        try:
            barrier.wait()
            own = ppjax.Tracker(MODEL, PLANE, dtype=tracker.dtype)
            t, pos, _ = balls[i]
            got[i] = _all_fields([own.update(tk, zk) for tk, zk in zip(t, pos)])
        except Exception as e:  # noqa: BLE001 (reported below, in the test's thread)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(balls))]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors
    for mine, theirs in zip(got, serial):
        assert len(mine) == len(theirs)
        for a, b in zip(mine, theirs):
            np.testing.assert_array_equal(a, b)


def test_trackers_built_in_threads_compile_once(tracker, monkeypatch):
    """Trackers built at once in several threads, before any step is compiled, compile it once and share it
    (the compile here stands in for the real one: it takes 0.2 s and hands back the compiled step)."""
    calls = []

    def slow_compile(model, key, dtype):
        calls.append(key)
        time.sleep(0.2)
        return tracker._compiled

    monkeypatch.setattr(_tracker, "_TRACKER_STEPS", {})
    monkeypatch.setattr(_tracker, "_compile_tracker_step", slow_compile)
    barrier = threading.Barrier(4)
    built = []

    def build():
        barrier.wait()
        built.append(ppjax.Tracker(MODEL, PLANE, dtype=tracker.dtype))

    threads = [threading.Thread(target=build) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(built) == 4 and len(calls) == 1
    assert all(b._compiled is tracker._compiled for b in built)


# ------------------------------------------------------------------------------------------------------------
# Soak (benchmarks/soak_tracker.py, short)
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.slow  # 1e4 captures per dtype
def test_soak_short(tracker, monkeypatch):
    """1e4 captures through one Tracker, with drop-outs and every fault of the soak: no valid output and no
    filtered state is non-finite, and the resident memory stays flat after the first window."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import soak_tracker

    balls = soak_tracker.load_balls(ROOT / "data" / "synthetic_200hz.npz")
    out = soak_tracker.soak(tracker, balls, 10_000, window=2_000, fault_prob=0.5, seed=1)
    assert out["captures"] == 10_000 and set(out["faults"]) == {"none", *soak_tracker.FAULTS}
    assert out["nonfinite_valid_outputs"] == 0 and out["nonfinite_filtered_states"] == 0
    assert out["valid_predictions"] > 5_000
    assert out["rss_growth_after_first_window_mib"] < 32
