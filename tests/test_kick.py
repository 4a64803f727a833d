"""The speed rebound's sidespin kick chosen by the hitting error (`calibration._sidespin.choose_kick`): the choice against
errors made up for each candidate (a clear gain is taken, a gain within the noise is not, a steady gain is taken
where a larger one is noisy, a loss at one lead is not bought by a gain at another), the tracker's own errors
keeping a kick that is the simulation's truth, and models without a kick left alone."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import ppjax
from ppjax import calibration, simulate
from ppjax.calibration import _sidespin, _tuner

KICK = 0.004  # [m], the simulation's sidespin kick


@pytest.fixture(scope="module")
def shots():
    truth = ppjax.BallParams(rebound="speed", a_side=KICK).astype(jnp.float64)
    return truth, simulate(48, params=truth, seed=7, noise_m=0.002, spin_max=400.0)


def _with_kick(params, value):
    return dataclasses.replace(params, a_side=jnp.asarray(value, jnp.float64))


def _made_up_errors(monkeypatch, factor_of, n=60, seed=0):
    """`capture_errors` replaced: 60 trajectories with one capture per lead bin (0.05 to 0.4 s), lognormal
    errors for the starting kick, and each candidate's errors those times `factor_of(candidate factor,
    lead)` (the same draws: paired, as the tracker's are)."""
    rng = np.random.default_rng(seed)
    lead = np.tile(np.round(0.05 * np.arange(1, 9), 10), (n, 1))
    base = 0.02 * np.exp(rng.normal(0.0, 0.5, lead.shape))
    start = 0.001

    def fake(params, config, traj, plane=None, methods=("unfiltered",)):
        factor = float(params.a_side) / start
        noise = np.exp(rng.normal(0.0, 0.01, lead.shape)) if factor != 1 else 1.0
        return lead, base * factor_of(factor, lead) * noise

    monkeypatch.setattr(_tuner, "capture_errors", fake)
    return _with_kick(ppjax.BallParams(rebound="speed"), start)


def test_kick_choice_takes_a_clear_gain_at_the_far_leads(monkeypatch):
    # Twice the kick: 20% less error before the bounce (leads of 0.2 s and more), the same after it.
    params = _made_up_errors(monkeypatch, lambda f, lead: np.where((f == 2) & (lead > 0.17), 0.8, 1.0))
    choice = _sidespin.choose_kick(params, ppjax.FilterConfig(), None)
    chosen, _ = choice.apply(params, ppjax.FilterConfig())
    assert (
        choice.chosen == choice.best == _sidespin.FACTORS.index(2.0) and choice.support >= _tuner.CONFIDENCE
    )
    assert float(chosen.a_side) == pytest.approx(0.002) and float(choice.fields["a_side"]) == pytest.approx(
        0.002
    )
    assert choice.scores[0] == 0 and choice.scores[choice.chosen] < 0
    assert "chosen 2 mm" in choice.lines()[0] and choice.to_json()["a_side"] == pytest.approx(0.002)


def test_kick_choice_keeps_the_start_for_a_gain_within_the_noise(monkeypatch):
    # Four times the kick: 0.3% less error, less than the paired draws' scatter.
    params = _made_up_errors(monkeypatch, lambda f, lead: np.where(f == 4, 0.997, 1.0))
    choice = _sidespin.choose_kick(params, ppjax.FilterConfig(), None)
    kept, _ = choice.apply(params, ppjax.FilterConfig())
    assert choice.chosen == 0 and float(kept.a_side) == pytest.approx(0.001), choice
    assert "kept" in choice.lines()[0]


def test_kick_choice_takes_a_steady_gain_where_a_larger_one_is_noisy(monkeypatch):
    # Four times the kick: 20% less error before the bounce on half the trajectories, 10% more on the other
    # half (the lowest score, but not in 90% of the draws); 1.5 times: 3% less on every one.
    half = (np.arange(60) < 30)[:, None]

    def factor_of(f, lead):
        gain = {4.0: np.where(half, 0.8, 1.1), 1.5: 0.97}.get(round(f, 6), 1.0)
        return np.where(lead > 0.17, gain, 1.0)

    params = _made_up_errors(monkeypatch, factor_of)
    choice = _sidespin.choose_kick(params, ppjax.FilterConfig(), None)
    chosen, _ = choice.apply(params, ppjax.FilterConfig())
    four, one_half = _sidespin.FACTORS.index(4.0), _sidespin.FACTORS.index(1.5)
    assert choice.best == four and choice.support < _tuner.CONFIDENCE, choice
    assert choice.chosen == one_half and choice.supports[one_half] >= _tuner.CONFIDENCE, choice
    assert float(chosen.a_side) == pytest.approx(0.0015)
    assert "chosen 1.5 mm" in choice.lines()[0] and "4 mm scores lower" in choice.lines()[0]
    assert choice.to_json()["supports"][four] == pytest.approx(choice.support)


def test_kick_choice_does_not_buy_a_loss_at_one_lead_with_gains_at_others(monkeypatch):
    # Three times the kick: 10% better at four leads, 25% worse at the other four (a mean log ratio < 0).
    params = _made_up_errors(
        monkeypatch, lambda f, lead: np.where(f == 3, np.where(lead > 0.22, 1.25, 0.85), 1.0)
    )
    choice = _sidespin.choose_kick(params, ppjax.FilterConfig(), None)
    assert choice.chosen == 0 and choice.scores[_sidespin.FACTORS.index(3.0)] > 0, choice


@pytest.mark.slow  # five tracks of the set
def test_kick_at_the_truth_kept_by_the_tracker(shots):
    # The tracker's errors: started at the simulation's kick, the larger ones predict worse.
    truth, traj = shots
    config = ppjax.FilterConfig().astype(jnp.float64)
    choice = _sidespin.choose_kick(truth, config, traj)
    kept, _ = choice.apply(truth, config)
    assert choice.chosen == 0 and float(kept.a_side) == pytest.approx(KICK), choice
    assert all(s > 0 for s in choice.scores[1:]), choice.scores


def test_kick_left_alone_without_one_to_choose():
    speed = ppjax.BallParams(rebound="speed")
    for params in (speed, dataclasses.replace(_with_kick(speed, KICK), rebound="linear")):
        assert _sidespin.choose_kick(params, ppjax.FilterConfig(), None) is None  # nothing is tracked
    # A kick within twice its standard error of 0: the bounces do not show it.
    assert (
        _sidespin.choose_kick(_with_kick(speed, KICK), ppjax.FilterConfig(), None, sigma=KICK / 1.9) is None
    )


def test_kick_option_checked():
    with pytest.raises(ValueError, match="kick must be one of"):
        calibration.fit(None, kick="sometimes")  # checked before the data is looked at
