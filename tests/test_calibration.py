"""Calibration: coefficient recovery on synthetic data, uncertainties, identifiability flags, the
CLI.

The recovery test (slow, as are the CLI fit and the likelihood fit: each a full fit) makes a synthetic set with
known, perturbed coefficients (one bounce per trajectory, 2 mm noise), starts 20% off and checks per-coefficient
tolerances. It fits 48 trajectories to keep the suite short; the 200-trajectory run of docs/calibration.md
(*Synthetic recovery*; its report in benchmarks/results/shipped_models.md) gives the same picture with ~2x smaller
uncertainties.
"""

import dataclasses
import json
import math
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppjax
from ppjax import calibration, simulate
from ppjax._compat import enable_x64
from ppjax._model.params import params_from_dict
from ppjax.calibration import _coeffs, _data, _sim

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"

# Truth: the defaults perturbed by 3-10%; start: 20% off the truth (e_z down, to stay below 1).
TRUTH = dict(
    k_d=0.13 * 1.05, k_m=1e-3 * 0.9, e_z=0.9 * 1.03, a1=0.6 * 0.9, a2=0.6 * 1.1, b1=0.4 * 1.1, b2=0.4 * 0.9
)
START = dict(k_d=0.2, k_m=-0.2, a1=0.2, a2=-0.2, b1=0.2, b2=-0.2, e_z=-0.2)
TOL = dict(k_d=0.03, k_m=0.03, e_z=0.02, a1=0.05, a2=0.05, b1=0.05, b2=0.05)


@pytest.fixture(scope="module")
def synthetic():
    return simulate(60, params=params_from_dict(TRUTH), seed=3, noise_m=0.002)


@pytest.fixture(scope="module")
def recovery(synthetic):
    init = params_from_dict({k: v * (1 + START[k]) for k, v in TRUTH.items()})
    # The trajectory fit's recovery of the physical values, with the true spins as its prior; the refit of the
    # rebound to the bounces fits what the tracker's own spin estimate predicts instead (test_bounces, and the
    # CLI test below).
    return calibration.fit(synthetic, init=init, steps=60, polish=15, holdout=0.2, seed=0, bounces="off")


# ---------------------------------------------------------------------------------------------------------------
# Pieces


def test_reparametrisation_round_trip_and_ranges():
    start = {"k_d": 0.13, "a4": -0.008, "e_z": 0.9, "b1": -0.3, "meas_std": 0.002}
    coefs = _coeffs.make_coefficients(tuple(start), start)
    u = _coeffs.u_from_values(coefs, start)
    np.testing.assert_allclose(
        u[[0, 1, 4]], math.log(math.e - 1)
    )  # scaled softplus: every one starts at 0.541
    back = _coeffs.values_from_u([c.spec for c in coefs], [c.scale for c in coefs], jnp.asarray(u))
    for name, value in start.items():
        assert float(back[name]) == pytest.approx(value, rel=1e-12)
    for c in coefs:  # any u maps inside the range
        for x in (-50.0, 0.0, 50.0):
            v = float(c.from_u(jnp.asarray(x)))
            assert c.lo <= v <= c.hi
    with pytest.raises(ValueError, match="outside its allowed range"):
        _coeffs.make_coefficients(("e_z",), {"e_z": 1.1})[0].to_u(1.1)


def test_parse_free_rejects_unknown_and_frozen_geometry():
    assert _coeffs.parse_free("k_d, e_z") == ("k_d", "e_z")
    with pytest.raises(ValueError, match="table_height"):
        _coeffs.parse_free("k_d,table_height")
    with pytest.raises(ValueError, match="repeated"):
        _coeffs.parse_free(["k_d", "k_d"])


def test_grid_simulation_matches_ppjax_integrate_and_refines_gaps():
    params = ppjax.BallParams().astype(jnp.float64)
    state0 = jnp.array([-1.5, 0.1, 0.25, 6.0, 0.2, 1.0])
    spin0 = jnp.array([50.0, -300.0, 100.0])
    times = jnp.linspace(0.0, 0.6, 121)
    ref, ref_spin = ppjax.integrate(params, state0, spin0, times, max_step=0.01, n_steps=1)
    got, got_spin, bounced = _sim.simulate_grid(params, state0, spin0, times)
    np.testing.assert_allclose(got, ref, atol=1e-12)
    np.testing.assert_allclose(got_spin, ref_spin, atol=1e-9)
    assert bool(bounced)
    t = np.array([[0.0, 0.007, 0.05, 0.057]])
    rt, rp, rm = _sim.refine_grid(t, np.ones((1, 4, 3)), np.ones((1, 4), bool), 0.01)
    assert np.max(np.diff(rt[0])) <= 0.01 + 1e-12 and rm.sum() == 4 and rt[0, -1] == 0.057


def test_prepare_orders_and_initial_states_track_the_truth(synthetic):
    sub = synthetic.select(np.arange(10))
    fd = _data.prepare(sub)
    assert fd.spin_source == "truth" and fd.spin_known.all()
    assert np.all(fd.t[:, 0] == 0) and np.all(np.diff(fd.t, axis=1) >= 0)
    s0 = _data.initial_states(fd)
    err = s0 - sub.true_state[:, 0]
    assert np.max(np.abs(err[:, :3])) < 0.005  # 2 mm noise, 8 samples
    assert np.max(np.abs(err[:, 3:])) < 0.5
    train, held = _data.split(10, 0.2, seed=1)
    assert len(held) == 2 and not set(train) & set(held)


def test_default_free_leaves_the_spin_terms_alone_where_no_spin_is_known(synthetic):
    # Without a known spin the fitted spins scale with 1 / k_m: the default does not fit the spin-only
    # coefficients and says so; a known spin, or an explicit list, fits them.
    from ppjax.calibration._fit import FitOptions, _prepare_problem

    sub = synthetic.select(np.arange(4))
    blind = _prepare_problem(sub, FitOptions(spin_source="none"))
    assert blind.spin_mode == "free"
    assert blind.free == ("k_d", "a1", "a2", "e_z")
    assert any("k_m, b1, b2 not fitted" in n for n in blind.notes)
    seen = _prepare_problem(sub, FitOptions())
    assert seen.free == calibration.DEFAULT_FREE and not seen.notes
    chosen = _prepare_problem(sub, FitOptions(spin_source="none", free="k_d,k_m"))
    assert chosen.free == ("k_d", "k_m") and not chosen.notes
    # The spin couplings fitted with the flight join either default, and only a default.
    flight = _prepare_problem(sub, FitOptions(couplings="flight"))
    assert flight.free == calibration.DEFAULT_FREE + ("a3", "a4") and not flight.notes
    flight_blind = _prepare_problem(sub, FitOptions(spin_source="none", couplings="flight"))
    assert flight_blind.free == ("k_d", "a1", "a2", "e_z", "a3", "a4")
    assert any("k_m, b1, b2 not fitted" in n for n in flight_blind.notes)
    given = _prepare_problem(sub, FitOptions(couplings="flight", free="k_d"))
    assert given.free == ("k_d",)


# ---------------------------------------------------------------------------------------------------------------
# Recovery (the "done when"), uncertainty, report


@pytest.mark.slow  # a full fit, end to end
def test_recovers_the_coefficients_from_20_percent_off(recovery):
    for name, truth in TRUTH.items():
        c = recovery.coefficients[name]
        assert c.before == pytest.approx(truth * (1 + START[name]))
        rel = abs(c.after / truth - 1)
        assert rel < TOL[name], f"{name}: {c.after:.5g} vs truth {truth:.5g} ({100 * rel:.2f}%)"
        # The uncertainty is honest: the error is within 4 sigma and sigma is not absurdly large.
        assert abs(c.after - truth) < 4 * c.sigma, f"{name}: error {c.after - truth:.3g}, sigma {c.sigma:.3g}"
        assert c.sigma < 0.05 * abs(truth)
        assert c.flag == "", f"{name}: {c.flag}"
    assert recovery.rebound_fit is None
    assert recovery.loss_after < 0.6 < 5 < recovery.loss_before  # ~0.5 is the noise floor (z^2 / 2)
    assert recovery.n_bounced >= len(recovery.names) - 3


@pytest.mark.slow  # a full fit, end to end
def test_holdout_error_improves_and_report_is_complete(recovery, synthetic, tmp_path):
    held = synthetic.select(recovery.holdout)
    config = ppjax.FilterConfig()
    lead, before = calibration.capture_errors(recovery.init_params, config, held)
    _, after = calibration.capture_errors(recovery.params, config, held)
    ok = np.isfinite(before) & np.isfinite(after) & (lead > 0.025) & (lead < 0.425)  # the check's leads
    assert ok.sum() >= 100
    assert np.median(after[ok]) < np.median(before[ok])
    text = recovery.report()
    for name in TRUTH:
        assert name in text
    assert "->" in text
    path = tmp_path / "fitted.json"
    recovery.save(path)
    loaded = ppjax.load_params(path)
    assert float(loaded.k_d) == pytest.approx(recovery.coefficients["k_d"].after)
    assert float(loaded.a3) == pytest.approx(0.008)  # frozen coefficients stay as they were


@pytest.mark.slow  # two fits
def test_flags_rebound_terms_without_bounces_and_spin_terms_without_spin(synthetic):
    # Only the flight before the bounce, and no spin known or fitted: the rebound coefficients cannot be seen,
    # and with the spin held at zero k_m has nothing to act on.
    sub = synthetic.select(np.arange(12))
    mask = sub.mask.copy()
    for i in range(len(sub)):
        z = sub.true_state[i, :, 2]
        first_low = int(np.argmax((z < 0.05) & mask[i]))
        mask[i, first_low - 1 :] = False
    pre = ppjax.Trajectories(t=sub.t, pos=sub.pos, mask=mask, names=sub.names)
    res = calibration.fit(
        pre,
        free="k_d,k_m,e_z,a1",
        steps=0,
        polish=4,
        profile=3,
        spin_source="none",
        spin_mode="fixed",
        noise=(),
    )
    assert res.n_bounced == 0
    # No bounce to measure either: the rebound is the trajectory fit's, and the report says why.
    assert res.rebound_fit is None and any("0 usable bounces of 0 found" in n for n in res.notes)
    for name in ("e_z", "a1"):
        assert "no bounce" in res.coefficients[name].flag
        assert res.coefficients[name].after == pytest.approx(res.coefficients[name].before)
    assert "not determined" in res.coefficients["k_m"].flag
    assert res.coefficients["k_d"].flag == ""
    assert res.coefficients["k_d"].rel_sigma < 0.05


# ---------------------------------------------------------------------------------------------------------------
# CLI and shipped files


@pytest.mark.slow  # a full fit, end to end
def test_cli_fit_writes_params_and_prints_report(synthetic, tmp_path, capsys):
    from ppjax.calibration.__main__ import main

    path = tmp_path / "syn.npz"
    ppjax.save_trajectories(synthetic, path)
    init = tmp_path / "init.json"
    init.write_text(json.dumps({k: v * (1 + START[k]) for k, v in TRUTH.items()}))
    out = tmp_path / "out.json"
    rc = main(
        [
            "fit",
            str(path),
            "--out",
            str(out),
            "--init",
            str(init),
            "--steps",
            "60",
            "--polish",
            "15",
            "--holdout",
            "0.2",
            "--seed",
            "0",
            "--json",
            str(tmp_path / "rep.json"),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "adam" in text and "loss" in text and " s" in text  # progress with the elapsed time
    assert "held-out check (holdout)" in text and "<- chosen" in text
    fitted = ppjax.load_params(out)
    assert abs(float(fitted.k_d) / TRUTH["k_d"] - 1) < TOL["k_d"]
    rep = json.loads((tmp_path / "rep.json").read_text())
    # The free coefficients, and the default rebound's velocity terms (the speed model: eq. 5's and its impact
    # terms) the trajectory fit left alone, fitted to the measured bounces.
    velocity = {"a1", "a2", "a3", "a4", "e_z", "e_zv", "a_angle", "a_side"}
    assert set(rep["coefficients"]) == set(calibration.DEFAULT_FREE) | velocity | {"contact_offset"}
    measured = velocity - set(calibration.DEFAULT_FREE)
    assert rep["rebound_fit"]["n_bounces"] >= 30 and set(rep["rebound_fit"]["values"]) == measured
    # The sidespin kick: the simulation has none, and the bounces show none (within 2 sigma of 0).
    kick, kick_sigma = rep["rebound_fit"]["values"]["a_side"], rep["rebound_fit"]["sigma"]["a_side"]
    assert abs(kick) < 2 * kick_sigma and "kick" not in rep["choices"], (kick, kick_sigma)
    # The sidespin prior's scale, chosen by the hitting error on the fitting trajectories, is in the report.
    sidespin = rep["choices"]["sidespin_prior_scale"]
    assert sidespin["candidates"][0]["sidespin_prior_scale"] == 1.0, sidespin
    # The contact height, measured on the bounces first: the simulation's rigid contact, to a millimetre.
    assert rep["contact_fit"]["n_bounces"] >= 30 and abs(rep["contact_fit"]["offset"]) < 1e-3
    assert float(fitted.contact_offset) == pytest.approx(rep["contact_fit"]["offset"])
    assert "contact height measured on" in text
    assert rep["coefficients"]["a3"]["flag"].startswith("fitted to the bounces")
    assert "rebound fitted to" in text
    # The rebound noise of the fitted filter section: from the held-out residual of the rebound kept, along the
    # travel, across it and normal to the table.
    levels = rep["residual_fit"]["levels"]
    for name in ("rebound_vel_std", "rebound_lateral_std", "rebound_normal_std"):
        assert rep["filter"][name] == pytest.approx(levels[name]) and levels[name] >= 0.01
    assert "learned rebound on" in text


@pytest.mark.slow  # a trajectory fit and a noise search
def test_nothing_free_keeps_the_given_coefficients_and_fits_the_filter(synthetic):
    # Coefficients known (here the truth): the fit only measures the trajectories and fits the tracker's
    # settings. With the exact model the likelihood wants far less acceleration noise than the default 0.5.
    truth = params_from_dict(TRUTH)
    res = calibration.fit(
        synthetic, init=truth, free="", steps=5, polish=2, bounces="off", learned="off", noise=("accel_std",)
    )
    assert res.coefficients == {} and res.free == ()
    for name in TRUTH:
        assert float(getattr(res.params, name)) == float(getattr(truth.astype(jnp.float64), name))
    assert float(res.filter_config.accel_std) < 0.05
    assert "spin prior" in res.report()


@pytest.mark.slow  # a full fit, end to end
def test_nll_loss_fits_drag_and_camera_noise():
    # The EKF likelihood, differentiated through the filter; it also fits the camera noise. Small: the filter's
    # reverse mode takes long to compile.
    data = simulate(6, seed=2, noise_m=0.003)
    n = 60
    data = ppjax.Trajectories(
        t=data.t[:, :n],
        pos=data.pos[:, :n],
        mask=data.mask[:, :n],
        names=data.names,
        true_spin=data.true_spin,
    )
    cfg = ppjax.FilterConfig(gate=math.inf, spin_mode="fixed")
    res = calibration.fit(
        data,
        init=params_from_dict({"k_d": 0.15}),
        free="k_d,meas_std",
        loss="nll",
        config=cfg,
        steps=8,
        lr=0.05,
        polish=3,
        noise=(),
    )
    assert res.loss_after < res.loss_before
    k_d, meas = res.coefficients["k_d"], res.coefficients["meas_std"]
    assert abs(k_d.after - 0.13) < 0.02 and math.isfinite(k_d.sigma)
    assert abs(meas.after - 0.003) < 0.0005 and meas.sigma < 0.0005
    assert float(res.config.meas_std) == pytest.approx(meas.after)
    with pytest.raises(ValueError, match="only be fitted with loss='nll'"):
        calibration.fit(data, free="meas_std", steps=0)


def test_cli_fit_rejects_frozen_geometry_before_any_work(tmp_path, capsys):
    from ppjax.calibration.__main__ import main

    path = tmp_path / "syn.npz"
    t = np.arange(10) * 0.01
    ppjax.save_trajectories(
        ppjax.Trajectories(t=t[None], pos=np.zeros((1, 10, 3)), mask=np.ones((1, 10), bool), names=["a"]),
        path,
    )
    assert main(["fit", str(path), "--out", str(tmp_path / "out.json"), "--free", "k_d,table_x"]) == 2
    err = capsys.readouterr().err
    assert "table_x" in err and "Traceback" not in err
    assert not (tmp_path / "out.json").exists()


@pytest.mark.parametrize("name", ["params_spindoe.json", "params_mpi.json"])
def test_shipped_fitted_files_are_physical(name):
    path = ROOT / "data" / name
    if not path.exists():
        pytest.skip(f"{path} not produced yet")
    p = ppjax.load_params(path)
    assert 0.08 < float(p.k_d) < 0.2
    assert 0 < float(p.k_m) < 5e-3
    assert 0.6 < float(p.e_z) < 1.0
    assert 0 < float(p.a1) < 1 and 0 < float(p.a2) < 1
    # The filter section `calibration fit` writes: read back whole, a covariance scale below 1 at most (on both
    # recordings the noise levels make the hitting point's covariance too large, never too small).
    assert "filter" in json.loads(path.read_text())
    config = ppjax.load_config(path)
    assert 0 < float(config.hit_cov_scale) <= 1 and float(config.fusion_lag) >= 0


@pytest.mark.skipif(not (SHARED / "spindoe").exists(), reason="../shared/data/spindoe is not present")
def test_spindoe_frame_file_matches_the_data():
    frame = ppjax.load_params(ROOT / "data" / "frame_spindoe.json")
    data = ppjax.load_trajectories(SHARED / "spindoe" / "trajectories")
    z_min = np.array([data.pos[i][data.mask[i]][:, 2].min() for i in range(len(data))])
    bounced = np.abs(z_min) < 0.02
    assert float(frame.table_height + frame.ball_radius) == pytest.approx(
        np.median(z_min[bounced]), abs=0.005
    )


def test_x64_is_restored_after_fit_api():
    assert jax.config.jax_enable_x64  # conftest enables it; fit must not switch it off


def test_the_written_file_keeps_every_setting_the_tuning_chooses():
    """The file written with the starting filter settings (`FitResult.coefficients_config`) takes every field
    its choices set: each array leaf of the spin prior (the sidespin's scale too), the fusion and the reported
    covariance, over what the fit measured (here the spin prior mean)."""
    from ppjax._model.config import CONFIG_NAMES, _is_leaf
    from ppjax.calibration._spin_prior import SpinPrior
    from ppjax.calibration._tuner import Choice

    prefixes = ("spin_prior_", "sidespin_prior_", "fusion_", "hit_cov_")
    tuned = [n for n in CONFIG_NAMES if _is_leaf(n) and n.startswith(prefixes)]
    start = ppjax.FilterConfig()
    values = {n: np.asarray(getattr(start, n)) * 0.5 + 1.0 for n in tuned}
    choices = {
        n: Choice(n, n, ({}, {n: jnp.asarray(v)}), ("start", "other"), (0.0, -1.0), 1, 1, 1, "")
        for n, v in values.items()
    }
    empty = np.zeros(0)
    res = calibration.FitResult(
        ppjax.BallParams(), ppjax.BallParams(), None, "fit", {}, 0.0, 0.0, np.zeros((0, 0)), [], *[empty] * 4,
        0, "none", {}, 0.0, filter_config0=start,
    )  # fmt: skip
    res.spin_prior = SpinPrior((9.0, 9.0, 0.0), (0.0, 0.0), (0.0, 0.0), 10, 300.0)
    res.coefficients_choices = choices
    written = res.coefficients_config
    for n, v in values.items():
        np.testing.assert_array_equal(np.asarray(getattr(written, n)), v, err_msg=n)


# ---------------------------------------------------------------------------------------------------------------
# Priors (MAP), the held-out check, the filter section


def test_prior_blocks_are_the_prior_terms_derivatives():
    # The Gauss-Newton blocks of the prior are J^T J and J^T r of the prior loss, through the same transform.
    from ppjax.calibration import _losses, _priors

    free = ("k_d", "e_z", "b1", "a4")
    start = {"k_d": 0.15, "e_z": 0.95, "b1": -0.2, "a4": -0.01}
    coefs = _coeffs.make_coefficients(free, start)
    mean, std = (jnp.asarray(x) for x in _priors.prior_arrays(free))
    prob = _losses.TrajectoryFit(
        scales=jnp.asarray([c.scale for c in coefs]),
        specs=tuple(c.spec for c in coefs),
        base=ppjax.BallParams(),
        prior_mean=mean,
        prior_scale=2.0 / std,
    )
    u = jnp.asarray(_coeffs.u_from_values(coefs, start)) + 0.1
    a, g = prob.prior_blocks(u)
    np.testing.assert_allclose(np.asarray(g), np.asarray(jax.grad(prob.prior_loss)(u)), rtol=1e-10)
    h = 1e-6
    fd = [(prob.prior_loss(u + h * e) - prob.prior_loss(u - h * e)) / (2 * h) for e in np.eye(len(free))]
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-6)
    assert np.allclose(np.asarray(a), np.diag(np.diag(np.asarray(a))))  # elementwise transform: diagonal
    values = _coeffs.values_from_u([c.spec for c in coefs], [c.scale for c in coefs], u)
    c = np.array([float(values[n]) for n in free])
    expected = 0.5 * np.sum(((c - np.asarray(mean)) * 2.0 / np.asarray(std)) ** 2)
    assert float(prob.prior_loss(u)) == pytest.approx(expected, rel=1e-12)


def test_docs_carry_the_prior_table():
    from ppjax.calibration._priors import markdown_table

    text = (ROOT / "docs" / "calibration.md").read_text()
    assert "## Priors" in text and markdown_table() in text


@pytest.fixture(scope="module")
def no_spin():
    # No spin anywhere: the spin retentions b1, b2 act on nothing (eq. 6 with w = 0), so no data can see them.
    return simulate(10, seed=4, noise_m=0.002, spin_max=0.0)


@pytest.mark.slow  # a full MAP fit
def test_prior_holds_an_unidentifiable_coefficient(no_spin):
    init = params_from_dict({"b1": -0.6, "b2": 0.9})
    kw = dict(
        init=init,
        free="k_d,e_z,b1,b2",
        steps=20,
        polish=5,
        spin_source="none",
        spin_mode="fixed",
        noise=(),
        bounces="off",  # the trajectory fit's own prior (the bounce fit's: test_bounces)
    )
    res = calibration.fit(no_spin, **kw)
    for name in ("b1", "b2"):
        c = res.coefficients[name]
        assert c.after == pytest.approx(calibration.PRIORS[name].mean, abs=1e-6), (name, c.after, c.flag)
        assert "held at its prior" in c.flag
        assert c.prior_std == calibration.PRIORS[name].std
    assert float(res.params.b1) == pytest.approx(0.4, abs=1e-6)
    assert abs(res.coefficients["e_z"].after - 0.9) < 0.01 and res.coefficients["e_z"].flag == ""
    # Without the prior (maximum likelihood) it keeps its start: nothing pulls it anywhere.
    ml = calibration.fit(no_spin, prior_weight=0, **kw)
    assert ml.coefficients["b1"].after == pytest.approx(-0.6, abs=1e-6)
    assert "kept at its starting value" in ml.coefficients["b1"].flag


@pytest.mark.slow
def test_fit_on_15_trajectories_is_not_worse_held_out(tmp_path):
    # 15 shots from coefficients off the defaults, 5-fold cross-validation as `calibration fit` runs it on a
    # small set: the fitted file (coefficients and filter noise) predicts held-out hitting points no worse than
    # the defaults it started from, and the better one is written.
    truth = params_from_dict(dict(k_d=0.14, e_z=0.94, a1=0.68, a2=0.66, b1=0.45, b2=0.35, k_m=1.1e-3))
    data = simulate(15, params=truth, seed=5, noise_m=0.002)
    from ppjax.calibration._validate import worse

    res = calibration.calibrate(data, steps=30, polish=6)
    v = res.validation
    assert v.title == "held-out check (5-fold)" and v.n == 15 and v.unit == "held-out trajectories"
    assert np.isfinite(v.ratios).all() and v.lead_times == (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4)
    assert v.scores[1] <= v.scores[0], v.lines()
    assert not worse(v.scores) and v.fields["file"] in ("fitted", "coefficients")
    # The noise levels: the camera's and the flight's from the EKF likelihood, the rebound's from the bounces
    # where there are enough of them.
    noise = res.choices["noise"].fields
    assert set(noise) >= {"meas_std", "accel_std"}
    if res.residual_fit is not None:
        for name, level in res.residual_fit.levels.items():
            assert float(getattr(res.filter_config, name)) == pytest.approx(level)
    elif res.rebound_fit is not None:
        for name, level in res.rebound_fit.filter_levels().items():
            assert float(getattr(res.filter_config, name)) == pytest.approx(level)
    else:
        assert "rebound_vel_std" in noise
    assert abs(float(res.filter_config.meas_std) - 0.002) < 0.0005  # the camera noise, from the likelihood
    # The hit covariance was fitted on the fitting trajectories and is the one written; the fusion's memory is
    # the starting file's.
    scale = res.choices["hit_cov"]
    assert scale.unit == "scored captures" and scale.n > 0
    assert float(res.filter_config.hit_cov_scale) == pytest.approx(scale.fields["hit_cov_scale"])
    assert "fusion" not in res.choices
    assert float(res.filter_config.fusion_lag) == float(res.filter_config0.fusion_lag)
    # ... and, on their own, those of the fitted coefficients with the starting filter settings.
    scale_c = res.coefficients_choices["hit_cov"].fields
    coeffs = res.coefficients_config
    assert float(coeffs.hit_cov_scale) == pytest.approx(scale_c["hit_cov_scale"])
    assert float(coeffs.meas_std) == float(res.filter_config0.meas_std)  # the starting noise levels
    path = tmp_path / "fitted.json"
    assert res.save(path, force=True) == "fitted"
    assert float(ppjax.load_params(path).e_z) == pytest.approx(res.coefficients["e_z"].after)
    assert float(ppjax.load_config(path).meas_std) == pytest.approx(float(res.filter_config.meas_std))
    text = res.report()
    assert "held-out check (5-fold) on 15 held-out trajectories" in text and "<- chosen" in text


@pytest.mark.slow  # a fit and four sets of tracks
def test_holdout_check_scores_the_three_files_on_the_held_out_trajectories(synthetic):
    """`validate="holdout"`: the check is the rule's summary of the starting, the fitted and the fitted
    coefficients' files, each tracked on the held-out trajectories the fit left out (recomputed here)."""
    from ppjax.calibration._evaluate import capture_errors
    from ppjax.calibration._validate import summarise

    data = synthetic.select(np.arange(12))
    kw = dict(steps=10, polish=2, noise=(), bounces="off", spin_mixture="off", sidespin="off", hit_cov="off")
    res = calibration.calibrate(data, validate="holdout", holdout=0.25, **kw)
    held = data.select(res.holdout)
    files = [(res.init_params, res.filter_config0), (res.params, res.filter_config)]
    runs = [capture_errors(*f, held) for f in files + [(res.params, res.coefficients_config)]]
    want = summarise("holdout", runs[0][0], runs[0][1], runs[1][1], len(held), runs[2][1])
    assert res.validation.title == "held-out check (holdout)" and res.validation.n == 3 == res.holdout.size
    assert res.validation.to_json() == want.to_json()
    assert np.isfinite(res.validation.scores[2])


def _scored(**errors):
    """A held-out check from per-capture errors at five leads (the 0.45 s bin is outside the rule)."""
    from ppjax.calibration._validate import summarise

    lead = np.array([[0.05, 0.1, 0.2, 0.3, 0.45]])
    rows = {k: np.array([v]) for k, v in errors.items()}
    return summarise("holdout", lead, rows["initial"], rows["fitted"], 1, rows.get("coefficients"))


GOOD, BAD = [0.01, 0.02, 0.03, 0.04, 0.5], [0.01, 0.02, 0.03, 0.05, 0.01]
BEST = [0.01, 0.02, 0.02, 0.03, 0.5]


def test_held_out_rule_finds_the_worse_file_and_the_best():
    # The rule: a fitted score above the starting one is worse, whatever the bins outside 0.05-0.4 s say.
    from ppjax.calibration._validate import worse

    v = _scored(initial=GOOD, fitted=BAD)
    assert worse(v.scores) and v.scores[1] > v.scores[0] and v.fields["file"] == "initial"
    assert v.scores[0] == pytest.approx(np.mean(GOOD[:4]))  # the mean of the medians over 0.05-0.4 s
    assert "the fitted file predicts worse" in v.lines()[0]
    assert not worse(_scored(initial=BAD, fitted=GOOD).scores)
    # The fitted coefficients with the starting filter settings predict best: that file is the choice.
    v3 = _scored(initial=GOOD, fitted=BAD, coefficients=BEST)
    assert v3.fields["file"] == "coefficients" and v3.scores[2] < v3.scores[0]
    # Ties go to the fitted file; where nothing is scored, the fitted file is written unchecked.
    assert _scored(initial=GOOD, fitted=GOOD, coefficients=GOOD).fields["file"] == "fitted"
    assert _scored(initial=[np.nan] * 5, fitted=GOOD).fields["file"] == "fitted"


@pytest.mark.slow  # a full fit (the `recovery` fixture)
def test_worse_fit_writes_the_starting_file(recovery, tmp_path):
    # The file the rule chooses is the one written (--write fitted: the fitted one).
    worse = dataclasses.replace(recovery, validation=_scored(initial=GOOD, fitted=BAD))
    assert worse.save(tmp_path / "a.json") == "initial"
    assert float(ppjax.load_params(tmp_path / "a.json").k_d) == pytest.approx(float(recovery.init_params.k_d))
    assert worse.save(tmp_path / "b.json", force=True) == "fitted"
    assert float(ppjax.load_params(tmp_path / "b.json").k_d) == pytest.approx(float(recovery.params.k_d))
    mixed = dataclasses.replace(
        recovery,
        validation=_scored(initial=GOOD, fitted=BAD, coefficients=BEST),
        filter_config=ppjax.FilterConfig(meas_std=0.004),
        filter_config0=ppjax.FilterConfig(meas_std=0.001),
    )
    assert mixed.save(tmp_path / "c.json") == "coefficients"
    assert float(ppjax.load_params(tmp_path / "c.json").k_d) == pytest.approx(float(recovery.params.k_d))
    assert float(ppjax.load_config(tmp_path / "c.json").meas_std) == pytest.approx(0.001)
    # Where the rebound was fitted to the bounces, its measured error comes with the coefficients.
    from ppjax.calibration._bounces import ReboundFit

    bounced = dataclasses.replace(mixed, rebound_fit=ReboundFit({}, {}, 0.3, 0.1, 2.0, 1.0, 40, 2))
    assert bounced.save(tmp_path / "d.json") == "coefficients"
    config = ppjax.load_config(tmp_path / "d.json")
    assert float(config.rebound_vel_std) == pytest.approx(0.3) and float(config.meas_std) == pytest.approx(
        0.001
    )
    assert float(config.rebound_normal_std) == pytest.approx(0.1)


# ---------------------------------------------------------------------------------------------------------------
# The hitting-point loss

HIT_TRUTH = params_from_dict(TRUTH)
HIT_LEADS = (0.1, 0.2, 0.3)


@pytest.fixture(scope="module")
def hit_set(synthetic):
    return synthetic.select(np.arange(4))  # the tracker estimates the spin: no measured spin in the set


def test_hit_batch_scores_the_capture_nearest_each_lead(hit_set):
    from ppjax.calibration._fit import LEAD_TOL, hit_batch

    prepared, index, ref, use = hit_batch(hit_set, HIT_TRUTH, HIT_LEADS)
    index, ref, use = np.asarray(index), np.asarray(ref), np.asarray(use)
    np.testing.assert_array_equal(ref, hit_set.true_hit[:, :3])  # a synthetic set's truth is the reference
    assert use.all()
    for i in range(len(hit_set)):
        lead = hit_set.true_hit[i, 3] - hit_set.t[i, index[i]]
        assert np.all(np.abs(lead - np.asarray(HIT_LEADS)) <= LEAD_TOL)
        after = hit_set.t[i] >= hit_set.true_hit[i, 3]
        assert not np.asarray(prepared.mask)[i][
            after
        ].any()  # the tracker sees the captures before the crossing
    with pytest.raises(ValueError, match="leads"):
        calibration.fit(hit_set, loss="hit", leads="0.1,-0.2")


def _hit_problem(hit_set, free=("k_d", "e_z")):
    from ppjax.calibration._fit import hit_batch
    from ppjax.calibration._losses import HitLoss

    params = HIT_TRUTH.astype(jnp.float64)
    start = {n: float(getattr(params, n)) for n in free}
    coefs = _coeffs.make_coefficients(free, start)
    prob = HitLoss(
        base=params,
        config=ppjax.FilterConfig().astype(jnp.float64),
        scales=jnp.asarray([c.scale for c in coefs]),
        specs=tuple(c.spec for c in coefs),
    )
    u = jnp.asarray(_coeffs.u_from_values(coefs, start)) + jnp.asarray([0.1, -0.05])
    return prob, u, hit_batch(hit_set, params, HIT_LEADS)


@pytest.mark.slow  # forward mode through the whole tracker: minutes to compile on two cores
def test_hit_loss_gradient_matches_central_differences(hit_set):
    from ppjax.calibration import _solve

    with enable_x64(True):
        prob, u, batch = _hit_problem(hit_set)
        # J^T psi(z): the data term's gradient, forward mode (no prior in this problem)
        _, g, _, _ = eqx.filter_jit(lambda p, u, b: p.blocks(u, b))(prob, u, batch)
        grad = np.asarray(g).sum(axis=0)
        h = 1e-5
        fd = []
        for j in range(u.shape[0]):
            e = jnp.zeros_like(u).at[j].set(h)
            lp, lm = (float(_solve._loss_u(prob, u + s * e, batch)) for s in (1, -1))
            fd.append((lp - lm) / (2 * h))
    # The located events (the bounce inside a step, the crossing) carry the implicit-function derivative at the
    # located time: exact at convergence, so the two agree to ~1e-4 of the gradient, not to rounding.
    np.testing.assert_allclose(grad, fd, rtol=1e-3, atol=1e-6 * np.abs(fd).max())
    assert np.abs(grad).min() > 0  # both coefficients move the prediction


@pytest.mark.slow  # a full fit through the tracker
def test_hit_loss_recovers_drag_and_restitution(hit_set):
    init = dataclasses.replace(HIT_TRUTH, k_d=HIT_TRUTH.k_d * 1.2, e_z=HIT_TRUTH.e_z * 0.95)
    res = calibration.fit(hit_set, init=init, loss="hit", free="k_d,e_z", noise=None, polish=8)
    for name in ("k_d", "e_z"):
        c = res.coefficients[name]
        truth = float(getattr(HIT_TRUTH, name))
        # Towards the truth, and there within the uncertainty (4 trajectories, the spin estimated by the filter).
        assert abs(c.after - truth) < abs(c.before - truth), (name, c.before, c.after)
        assert abs(c.after - truth) < 3 * c.sigma, (name, c.after, c.sigma)
    assert res.loss_after < res.loss_before
    config = ppjax.FilterConfig()
    _, before = calibration.capture_errors(init, config, hit_set)
    _, after = calibration.capture_errors(res.params, config, hit_set)
    assert np.nanmedian(after) < np.nanmedian(before)


def test_cli_options_are_the_fit_options():
    from ppjax.calibration.__main__ import _PASSED, build_parser
    from ppjax.calibration._fit import FitOptions

    args = build_parser().parse_args(
        ["fit", "in.npz", "--out", "p.json", "--loss", "hit", "--leads", "0.1,0.25"]
    )
    opts = FitOptions(**{kw: getattr(args, dest) for kw, dest in _PASSED.items()}).checked()
    assert opts.loss == "hit" and opts.leads == (0.1, 0.25)
    assert (
        opts.steps == 300
        and opts.polish == 20
        and opts.noise == ("meas_std", "accel_std", "rebound_vel_std", "rebound_spin_std")
    )
    with pytest.raises(ValueError, match="loss must be one of"):
        FitOptions(loss="hitting").checked()
    with pytest.raises(ValueError, match="couplings must be one of"):
        FitOptions(couplings="both").checked()


def test_spin_prior_is_the_median_spin_in_the_travel_frame():
    """Shots in random directions sharing a topspin and a sidespin (and random spin about the travel): the prior
    mean recovers both to within the median's error and sets the axial part to 0; the frame is the inverse of
    the tracker's (`spin_in_travel_frame`); a small prior spread shrinks it; the prior's spread is the spins'
    root mean square deviation, never wider than the start's; too few trajectories give none."""
    from ppjax._model.kalman import spin_in_travel_frame
    from ppjax.calibration._spin_prior import MIN_TRAJECTORIES, measure_spin_prior, travel_components

    rng = np.random.default_rng(4)
    n = 60
    heading = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(4.0, 9.0, n)
    v = np.stack([speed * np.cos(heading), speed * np.sin(heading), rng.normal(0.0, 1.0, n)], axis=1)
    comps = np.stack(
        [rng.normal(150.0, 80.0, n), rng.normal(-40.0, 30.0, n), rng.normal(0.0, 200.0, n)], axis=1
    )
    with enable_x64(True):
        spins = np.stack(
            [np.asarray(spin_in_travel_frame(jnp.asarray(a), jnp.asarray(c))) for a, c in zip(v, comps)]
        )
    np.testing.assert_allclose(travel_components(v, spins), comps, atol=1e-3)  # the floor: 1e-6 relative
    states = np.concatenate([np.zeros((n, 3)), v], axis=1)
    prior = measure_spin_prior(states, spins, prior_std=300.0)
    assert prior.n_trajectories == n and prior.mean[2] == 0.0
    se = 1.2533 * np.array([80.0, 30.0]) / np.sqrt(n)
    assert abs(prior.mean[0] - 150.0) < 3 * se[0] and abs(prior.mean[1] + 40.0) < 3 * se[1]
    assert abs(prior.spread[0] - 80.0) < 25.0
    # the prior's spread: the root mean square deviation of both from their medians (80 and 30 rad/s: 60)
    assert abs(prior.std - 60.4) < 12.0
    assert measure_spin_prior(states, spins, prior_std=40.0).std == 40.0  # never wider than the start's
    tight = measure_spin_prior(states, spins, prior_std=5.0)  # a prior spread below the median's error
    assert 0 < tight.mean[0] < 0.5 * prior.mean[0]
    assert measure_spin_prior(states[: MIN_TRAJECTORIES - 1], spins[: MIN_TRAJECTORIES - 1], 300.0) is None
    assert prior.modes is None  # one cluster: no spin modes


def test_spin_modes_recover_a_launchers_settings():
    """Fitted spins from three launcher settings (backspin, none, topspin: 40, 25 and 15 shots, each spread 15
    rad/s): three modes at the settings' medians with their shares, the within-mode std from the spread
    (times `MODE_STD_FACTOR`, at least `MIN_MODE_STD`); one setting alone gives none."""
    from ppjax.calibration._spin_prior import MIN_MODE_STD, MODE_STD_FACTOR, spin_modes

    rng = np.random.default_rng(5)
    settings = np.array([[-450.0, -20.0], [-40.0, 20.0], [330.0, -10.0]])
    sizes = (40, 25, 15)
    comps = np.concatenate([rng.normal(c, 15.0, (k, 2)) for c, k in zip(settings, sizes)])
    modes = spin_modes(comps, prior_std=300.0)
    assert modes is not None and len(modes.means) == 3
    np.testing.assert_allclose(modes.weights, np.array(sizes) / sum(sizes))  # largest first
    np.testing.assert_allclose(np.array(modes.means)[:, :2], settings, atol=3 * 1.2533 * 15.0 / np.sqrt(15))
    assert all(m[2] == 0.0 for m in modes.means)
    assert modes.std == pytest.approx(max(MIN_MODE_STD, MODE_STD_FACTOR * 15.0), rel=0.25)
    assert np.argmin(modes.bic) == 2
    assert spin_modes(rng.normal(settings[0], 15.0, (60, 2)), prior_std=300.0) is None


def _spin_setting_shots(topspins, seed):
    """Shots along +x over the default table, one per topspin [rad/s] (about +y), 200 Hz with 2 mm noise, up to
    just past the plane x = 0.2 m (in flight: they come down to the table beyond it)."""
    params = ppjax.BallParams()
    rng = np.random.default_rng(seed)
    times = np.arange(0.0, 0.6, 0.005)
    t, pos, mask = [], [], []
    with enable_x64(True):
        for top in topspins:
            state0 = [-1.6, rng.uniform(-0.3, 0.3), 0.3, rng.uniform(4.5, 5.5), rng.uniform(-0.3, 0.3), 2.0]
            spin0 = [rng.normal(0.0, 15.0), top + rng.normal(0.0, 15.0), rng.normal(0.0, 15.0)]
            states, _ = ppjax.integrate(params, np.array(state0), np.array(spin0), times)
            states = np.asarray(states)
            keep = np.cumsum(states[:, 0] > 0.2) <= 2  # two captures past the plane, for its crossing
            t.append(times)
            pos.append(states[:, :3] + rng.normal(0.0, 0.002, (len(times), 3)))
            mask.append(keep)
    names = [f"shot{i}" for i in range(len(topspins))]
    return ppjax.Trajectories(np.array(t), np.array(pos), np.array(mask), names)


@pytest.mark.slow  # two filter programs (one and two spin modes) on 40 shots
def test_spin_modes_are_chosen_where_the_shots_have_two_settings():
    """Half the shots with 350 rad/s of topspin, half with as much backspin: two spin modes at the settings
    predict the hitting point far better than the single mean between them, so `choose_spin_prior` takes
    them; where every shot is topspin, the same modes gain nothing over the setting's own mean, and the
    single mean stays."""
    from ppjax.calibration._spin_prior import SpinModes, choose_spin_prior

    params, plane = ppjax.BallParams(), np.array([1.0, 0.0, 0.0, 0.2])
    modes = SpinModes(((350.0, 0.0, 0.0), (-350.0, 0.0, 0.0)), (0.5, 0.5), 50.0, ())
    two = _spin_setting_shots([350.0, -350.0] * 20, seed=0)
    choice = choose_spin_prior(params, ppjax.FilterConfig(), two, plane, modes=modes)
    _, config = choice.apply(params, ppjax.FilterConfig())
    assert choice.chosen and choice.support >= 0.9 and choice.n == 40
    # 0.2-0.3 s ahead the single mean (no spin) errs by the settings' curvature; 0.4 s ahead is the shots'
    # first few captures, which do not tell the settings apart yet.
    mid = [r for c, r in zip(choice.lead_times, choice.ratios[1]) if 0.2 - 1e-9 <= c <= 0.3 + 1e-9]
    assert len(mid) == 3 and max(mid) < 0.7
    np.testing.assert_allclose(np.asarray(config.spin_prior_mean), np.array(modes.means))
    assert float(config.spin_prior_std) == 50.0
    one = _spin_setting_shots([350.0] * 40, seed=1)
    own = ppjax.FilterConfig(spin_prior_mean=(350.0, 0.0, 0.0), spin_prior_std=50.0)
    choice = choose_spin_prior(params, own, one, plane, modes=modes)
    _, config = choice.apply(params, own)
    assert not choice.chosen and np.asarray(config.spin_prior_mean).shape == (3,)


def test_spin_mixture_option_is_checked_before_any_work():
    with pytest.raises(ValueError, match="spin_mixture must be one of"):
        calibration.calibrate(np.zeros((2, 3, 4)), spin_mixture="maybe")


@pytest.mark.slow  # 160 trajectories through the trajectory fit and the bounce stages
def test_default_options_recover_eq5_with_the_bounce_stages():
    # Eq. 5 truth with measured spin, the default options: the contact height and the model error measured on
    # the bounces, the flight and the rebound's velocity coefficients from the trajectory fit, which sees each
    # bounce with the fitted spin; what the bounces say from the filter's spin before each goes to the learned
    # rebound, never into the physical coefficients.
    truth = dict(k_d=0.14, k_m=1.1e-3, e_z=0.92, a1=0.65, a2=0.55, a3=0.0095, a4=-0.007)
    data = simulate(200, params=ppjax.BallParams(rebound="linear", **truth), seed=21, noise_m=0.001)
    res = calibration.fit(data, init=ppjax.BallParams(rebound="linear"), holdout=0.2, seed=0)
    assert res.rebound_fit is not None and res.contact_fit is not None  # the bounce stages ran
    assert not set(res.rebound_fit.values) & set(truth)  # only the model error measured there
    assert res.rebound_fit.q < 0.05 and res.residual_fit is not None
    for name, value in truth.items():
        fitted = float(getattr(res.params, name))
        assert fitted == pytest.approx(value, rel=0.03), (name, fitted, value)
    # The refit, asked for, reads the filter's spin before each bounce: the spin couplings come out diluted.
    refit = calibration.fit(
        data, init=ppjax.BallParams(rebound="linear"), holdout=0.2, seed=0, bounces="refit"
    )
    assert abs(float(refit.params.a4) / truth["a4"] - 1) > 0.1


@pytest.mark.slow  # two fits of 120 trajectories through the bounce stages
def test_default_options_choose_the_spin_couplings_that_predict_better():
    # The speed model's default leaves a3, a4 out of the trajectory fit. With the spin known exactly (a synthetic
    # truth) the tracker's spin estimate before the bounce is good: the couplings fitted with the flight are the
    # truth, those measured on the bounces from the filter's spin come out diluted, and the fitting
    # trajectories' hitting error chooses the former.
    truth = dict(k_d=0.14, k_m=1.1e-3, e_z=0.92, a1=0.65, a2=0.55, a3=0.0095, a4=-0.007)
    data = simulate(120, params=ppjax.BallParams(**truth), seed=22, noise_m=0.001)
    res = calibration.fit(data, steps=150, polish=10)
    choice = res.choices["spin_couplings"]
    assert choice.labels == ("bounces", "flight") and choice.chosen == 1 and choice.supports[1] >= 0.9
    assert res.settings["couplings"] == "flight" and {"a3", "a4"} <= set(res.settings["free"])
    for name, value in truth.items():
        fitted = float(getattr(res.params, name))
        assert fitted == pytest.approx(value, rel=0.03), (name, fitted, value)
    diluted = choice.candidates[0]["a4"]
    assert abs(float(diluted) / truth["a4"] - 1) > 0.05, float(diluted)
    # The exact model: the likelihood takes the acceleration noise near 0 (fitted under the rebound kept).
    assert float(res.filter_config.accel_std) < 0.01, float(res.filter_config.accel_std)
    # Asked for, the bounces' file alone.
    alone = calibration.fit(data, steps=150, polish=10, couplings="bounces", learned="off")
    assert "spin_couplings" not in alone.choices and not {"a3", "a4"} & set(alone.settings["free"])
    assert {"a3", "a4"} <= set(alone.rebound_fit.values)  # measured on the bounces
    assert alone.settings["couplings"] == "bounces"


@pytest.mark.slow  # a full fit, end to end
def test_without_a_known_spin_the_trajectory_fit_measures_the_spin_couplings_asked_for():
    # No spin known: each trajectory's spin is fitted, its scale set by k_m (given). Asked for, a3, a4 are fitted
    # with the flight, against the spin the flight shows; the bounce stage measures only the impact terms.
    truth = dict(k_d=0.14, e_z=0.92, a1=0.65, a2=0.55, a3=0.0095, a4=-0.007)
    data = simulate(160, params=ppjax.BallParams(k_m=1.1e-3, **truth), seed=21, noise_m=0.001)
    init = ppjax.BallParams(k_m=1.1e-3)
    free = ("k_d", "a1", "a2", "e_z", "a3", "a4")
    res = calibration.fit(data, init=init, free=free, spin_source="none", learned="off", noise=())
    assert res.settings["free"] == free and res.spin_source == "none"
    assert res.rebound_fit is not None and not set(res.rebound_fit.values) & set(truth)
    for name, value in truth.items():
        fitted = float(getattr(res.params, name))
        assert fitted == pytest.approx(value, rel=0.03), (name, fitted, value)
    assert "a coupling to the fitted spins" in res.coefficients["a3"].flag
