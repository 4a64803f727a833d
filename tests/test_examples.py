"""The examples run: `examples/robot_loop.py`'s `main` on a handful of shipped balls (one Tracker compile)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

import ppjax

ROOT = Path(__file__).resolve().parents[1]
MIN_TIME_TO_GO = 0.1


@pytest.fixture(scope="module")
def robot_loop():
    spec = importlib.util.spec_from_file_location("robot_loop", ROOT / "examples" / "robot_loop.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def two_streams(robot_loop):
    """Sixteen balls on two streams, 10% of the captures missing."""
    argv = ["--balls", "16", "--streams", "2", "--drop-prob", "0.1", "--min-time-to-go", str(MIN_TIME_TO_GO)]
    return robot_loop.main(argv)


def test_robot_loop_commits_close_to_the_truth(two_streams):
    """Most balls are committed to, once, within 3 cm of their true crossing (the shipped set's `true_hit`) and
    10 ms of its time, and within the committed prediction's std: the default fusion reports the newest
    prediction's own covariance, not one shrunk by counting successive predictions as independent (a ball
    whose std stays above the threshold until too late is not committed to)."""
    out = two_streams
    assert out["balls"] == 16 and out["committed"] >= 12
    balls = [c["ball"] for c in out["commits"]]
    assert len(balls) == len(set(balls))  # one commitment per ball
    assert {c["stream"] for c in out["commits"]} == {0, 1}
    err = np.array([c["error_m"] for c in out["commits"]])
    assert np.all(np.isfinite(err)) and err.max() < 0.03
    assert all(c["error_m"] <= c["std"] for c in out["commits"])
    assert max(abs(c["error_t"]) for c in out["commits"]) < 0.01
    lat = out["latency_us"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]


def test_robot_loop_never_commits_an_invalid_or_stale_prediction(robot_loop, two_streams):
    """Every commitment is a valid prediction at least the minimum time ahead, and the rule turns down an
    invalid, a gated, a stale and an imprecise one."""
    for c in two_streams["commits"]:
        assert c["valid"] and c["time_to_go"] > MIN_TIME_TO_GO and c["std"] <= 0.02
    tracker = ppjax.Tracker(ppjax.Model(), [1.0, 0.0, 0.0, 1.67])
    d = ppjax.load_trajectories(ROOT / "data" / "synthetic_200hz.npz")
    k = np.flatnonzero(d.mask[2])
    t = d.t[2, k]
    preds = [tracker.update(tk, p) for tk, p in zip(t, d.pos[2, k])]
    rule = dict(max_std=0.02, min_time_to_go=MIN_TIME_TO_GO)
    assert not preds[0].valid and not robot_loop.should_commit(preds[0], t[0], **rule)
    j = next(j for j, p in enumerate(preds) if robot_loop.should_commit(p, t[j], **rule))
    good, t_good = preds[j], t[j]
    gated = good._replace(step=good.step._replace(accepted=np.asarray(False)))
    assert not robot_loop.should_commit(gated, t_good, **rule)
    assert not robot_loop.should_commit(good, good.hit[3] + 0.01, **rule)  # past the plane
    assert not robot_loop.should_commit(good, good.hit[3] - 0.05, **rule)  # too late to swing
    assert not robot_loop.should_commit(good, t_good, max_std=1e-6, min_time_to_go=MIN_TIME_TO_GO)


def test_robot_loop_in_real_time(robot_loop):
    """Three balls on two streams replayed at their capture times (the loop sleeps to each): the first (spun at
    578 rad/s, it crosses 1.1 m sideways) and the second (554 rad/s) stay too uncertain to commit to until
    under 0.1 s before the plane, the third is committed to, within 3 cm."""
    out = robot_loop.main(["--balls", "3", "--streams", "2", "--realtime"])
    assert [c["ball"] for c in out["commits"]] == [2] and out["commits"][0]["error_m"] < 0.03
