"""The model file: BallParams at the top level, FilterConfig in its "filter" object, both round-tripped."""

import json
import math

import numpy as np
import pytest

import ppjax
from ppjax import _cli


def test_round_trip_with_filter_section(tmp_path):
    params = ppjax.BallParams(k_d=0.121, e_z=0.93, table_x=(-1.0, 1.5))
    config = ppjax.FilterConfig(
        meas_std=0.0031,
        accel_std=0.8,
        rebound_normal_std=0.07,
        spin_prior_mean=(120.0, -15.5, 0.0),
        hit_cov_growth=-1.5,
        hit_cov_shape=(1.25, 0.5, 2.0),
        gate=math.inf,
        fusion_forget=0.7,
        spin_mode="rls",
        n_init=4,
    )
    path = tmp_path / "model.json"
    ppjax.save_params(params.astype(np.float64), path, config=config.astype(np.float64))
    raw = json.loads(path.read_text())  # standard JSON: an infinite gate is the string "inf"
    assert raw["filter"]["gate"] == "inf" and raw["k_d"] == pytest.approx(0.121)
    back = ppjax.load_params(path)
    assert float(back.k_d) == pytest.approx(0.121) and float(back.e_z) == pytest.approx(0.93)
    np.testing.assert_allclose(np.asarray(back.table_x), [-1.0, 1.5])
    cfg = ppjax.load_config(path)
    assert float(cfg.meas_std) == pytest.approx(0.0031) and float(cfg.accel_std) == pytest.approx(0.8)
    assert math.isinf(float(cfg.gate)) and float(cfg.fusion_forget) == pytest.approx(0.7)
    assert float(cfg.rebound_normal_std) == pytest.approx(0.07) and float(
        cfg.rebound_vel_std
    ) == pytest.approx(0.05)
    assert raw["filter"]["spin_prior_mean"] == [120.0, -15.5, 0.0]  # a vector leaf: a JSON list
    np.testing.assert_allclose(np.asarray(cfg.spin_prior_mean), [120.0, -15.5, 0.0])
    assert float(cfg.hit_cov_growth) == pytest.approx(-1.5)  # of either sign
    assert raw["filter"]["hit_cov_shape"] == [1.25, 0.5, 2.0]
    np.testing.assert_allclose(np.asarray(cfg.hit_cov_shape), [1.25, 0.5, 2.0])
    assert cfg.spin_mode == "rls" and cfg.n_init == 4 and cfg.horizon == ppjax.FilterConfig().horizon
    # The command line reads both sections of the same file.
    assert float(_cli._config(str(path)).meas_std) == pytest.approx(0.0031)
    assert float(_cli._params(str(path)).k_d) == pytest.approx(0.121)


def test_round_trip_with_spin_modes(tmp_path):
    """A Gaussian-sum spin prior: (K, 3) means as K JSON lists, K weights; the file's arrays come back."""
    modes = [[-470.0, -20.0, 0.0], [-35.0, 20.0, 0.0], [340.0, -12.0, 0.0]]
    config = ppjax.FilterConfig(spin_prior_mean=modes, spin_prior_weight=(0.2, 0.5, 0.3), spin_prior_std=50.0)
    path = tmp_path / "modes.json"
    ppjax.save_params(ppjax.BallParams().astype(np.float64), path, config=config.astype(np.float64))
    raw = json.loads(path.read_text())["filter"]
    assert raw["spin_prior_mean"] == modes and raw["spin_prior_weight"] == [0.2, 0.5, 0.3]
    cfg = ppjax.load_config(path)
    np.testing.assert_allclose(np.asarray(cfg.spin_prior_mean), modes)
    np.testing.assert_allclose(np.asarray(cfg.spin_prior_weight), [0.2, 0.5, 0.3])
    # A file with a single mean writes one weight, and reads back as before.
    ppjax.save_params(
        ppjax.BallParams().astype(np.float64), path, config=ppjax.FilterConfig().astype(np.float64)
    )
    assert json.loads(path.read_text())["filter"]["spin_prior_weight"] == [1.0]


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"spin_prior_mean": np.zeros((2, 2))}, "spin_prior_mean must be 3 finite numbers .* or \\(K, 3\\)"),
        ({"spin_prior_mean": np.zeros((2, 3))}, "spin_prior_weight must be 2 positive finite number"),
        (
            {"spin_prior_mean": np.zeros((2, 3)), "spin_prior_weight": (1.0, -1.0)},
            "spin_prior_weight must be 2",
        ),
        ({"spin_prior_weight": (1.0, 1.0)}, "spin_prior_weight must be 1 positive finite number"),
        ({"hit_cov_shape": (1.0, 0.0, 1.0)}, "hit_cov_shape must be 3 finite numbers > 0"),
        ({"hit_cov_shape": (1.0, 1.0)}, "hit_cov_shape must be 3 finite numbers > 0"),
    ],
)
def test_bad_spin_modes_are_refused_before_tracking(fields, match):
    config = ppjax.FilterConfig(**fields)
    with pytest.raises(ValueError, match=match):
        ppjax.Tracker(ppjax.BallParams(), [1.0, 0.0, 0.0, 1.67], config=config)


def test_flat_file_without_filter_gives_default_config(tmp_path):
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"k_d": 0.129, "e_z": 0.91}))
    assert float(ppjax.load_params(path).k_d) == pytest.approx(0.129)
    cfg, default = ppjax.load_config(path), ppjax.FilterConfig()
    for name in ("meas_std", "accel_std", "gate", "fusion_forget"):
        assert float(getattr(cfg, name)) == pytest.approx(float(getattr(default, name)))
    assert cfg.spin_mode == default.spin_mode
    # Partial filter section: the rest takes its defaults.
    path.write_text(json.dumps({"k_d": 0.129, "filter": {"meas_std": 0.004}}))
    cfg = ppjax.load_config(path)
    assert float(cfg.meas_std) == pytest.approx(0.004) and float(cfg.accel_std) == pytest.approx(0.5)
    # One rebound error and no normal one (an isotropic file): both levels take it; both given, each its own.
    path.write_text(json.dumps({"filter": {"rebound_vel_std": 0.3}}))
    cfg = ppjax.load_config(path)
    assert float(cfg.rebound_vel_std) == pytest.approx(0.3) and float(
        cfg.rebound_normal_std
    ) == pytest.approx(0.3)
    path.write_text(json.dumps({"filter": {"rebound_vel_std": 0.3, "rebound_normal_std": 0.07}}))
    assert float(ppjax.load_config(path).rebound_normal_std) == pytest.approx(0.07)


@pytest.mark.parametrize(
    "section, match",
    [
        ({"meas_sd": 0.002}, 'unknown "filter" key'),
        ({"meas_std": "small"}, '"filter"."meas_std" must be a number'),
        ({"meas_std": 0.0}, '"filter"."meas_std" must be finite and > 0'),
        ({"accel_std": -1.0}, '"filter"."accel_std" must be finite and >= 0'),
        ({"fusion_forget": 1.5}, '"filter"."fusion_forget" must be in'),
        ({"gate": 0}, '"filter"."gate" must be > 0'),
        ({"n_init": 2.5}, '"filter"."n_init" must be an integer'),
        ({"n_init": 1}, "n_init must be at least 2"),
        ({"spin_mode": "magic"}, "spin_mode must be one of"),
        ({"spin_mode": 3}, '"filter"."spin_mode" must be a string'),
        ({"hit_cov_growth": "inf"}, '"filter"."hit_cov_growth" must be finite'),
        ({"spin_prior_mean": [100.0, 0.0]}, '"filter"."spin_prior_mean" must be a list of 3 finite'),
        ({"spin_prior_mean": 100.0}, '"filter"."spin_prior_mean" must be a list of 3 finite'),
        (
            {"hit_cov_shape": [1.0, -2.0, 1.0]},
            '"filter"."hit_cov_shape" must be a list of 3 positive numbers',
        ),
        ({"spin_prior_mean": [1.0, "inf", 0.0]}, '"filter"."spin_prior_mean" must be a list of 3 finite'),
        (
            {"spin_prior_mean": [[1.0, 2.0, 0.0], [1.0, 2.0]]},
            '"filter"."spin_prior_mean" must be a list of 3',
        ),
        ({"spin_prior_mean": [[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]]}, "one weight per spin mode \\(2\\), got 1"),
        ({"spin_prior_weight": [1.0, 1.0]}, "one weight per spin mode \\(1\\), got 2"),
        (
            {"spin_prior_mean": [[1.0, 2.0, 0.0], [3.0, 4.0, 0.0]], "spin_prior_weight": [1.0, 0.0]},
            '"filter"."spin_prior_weight" must be a list of positive numbers',
        ),
        ([1, 2], '"filter" must be a JSON object'),
    ],
)
def test_bad_filter_section_names_file_and_key(tmp_path, section, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"k_d": 0.13, "filter": section}))
    with pytest.raises(ValueError, match=match) as info:
        ppjax.load_config(path)
    assert str(path) in str(info.value)
    assert float(ppjax.load_params(path).k_d) == pytest.approx(0.13)  # the ball section is unaffected
