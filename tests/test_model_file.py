"""The model file: BallParams at the top level, FilterConfig in its "filter" object, both round-tripped."""

import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import types_unchecked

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
    # The command line reads both sections of the same file, as one model.
    model = _cli._model(str(path))
    assert float(model.config.meas_std) == pytest.approx(0.0031)
    assert float(model.params.k_d) == pytest.approx(0.121)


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
        ({"hit_cov_shape": (1.0, 0.0, 1.0)}, "hit_cov_shape must be finite and > 0, got \\[1.0, 0.0, 1.0\\]"),
        ({"hit_cov_shape": (1.0, 1.0)}, "hit_cov_shape must have shape \\(3,\\)"),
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


# ------------------------------------------------------------------------------------------------------------
# One model: `Model` = BallParams + FilterConfig, one file, taken whole by every entry point


def test_model_round_trips_whole(tmp_path):
    """`save_model` then `load_model` gives the same model, both sections, spin modes included; the file is
    the one `load_params` and `load_config` read."""
    model = ppjax.load_model("data/params_mpi.json")
    assert ppjax.load_config("data/params_mpi.json").spin_prior_mean.shape == (4, 3)
    path = tmp_path / "model.json"
    ppjax.save_model(model, path)
    back = ppjax.load_model(path)
    assert bool(eqx.tree_equal(back, model))
    assert bool(eqx.tree_equal(ppjax.load_params(path), model.params))
    assert bool(eqx.tree_equal(ppjax.load_config(path), model.config))
    assert bool(eqx.tree_equal(ppjax.Model(), ppjax.Model(ppjax.BallParams(), ppjax.FilterConfig())))


def test_model_is_a_pytree_of_its_two_parts():
    """A `Model` flattens to its parts' leaves (so it goes through `jit`, `grad`, `vmap`) and casts whole."""
    model = ppjax.Model(ppjax.BallParams(k_d=0.12), ppjax.FilterConfig(meas_std=0.003))
    leaves = jax.tree.leaves(model)
    assert len(leaves) == len(jax.tree.leaves(model.params)) + len(jax.tree.leaves(model.config))
    cast = model.astype(np.float32)
    assert {leaf.dtype for leaf in jax.tree.leaves(cast)} == {np.dtype(np.float32)}
    assert cast.config.spin_mode == model.config.spin_mode  # static options stay
    doubled = jax.jit(lambda m: jax.tree.map(lambda x: 2 * x, m))(model)
    assert float(doubled.params.k_d) == pytest.approx(0.24)


def test_model_or_params_with_config_not_both():
    """A `Model` holds its settings: a `config=` beside it is refused, not silently preferred to one of them;
    anything else is a type error naming what was given."""
    with pytest.raises(TypeError, match="not both"):
        ppjax.Tracker(ppjax.Model(), [1.0, 0.0, 0.0, 1.0], config=ppjax.FilterConfig())
    with pytest.raises(TypeError, match="not both"):
        ppjax.track(
            ppjax.Model(),
            np.zeros((1, 3)),
            np.zeros((1, 3, 3)),
            plane=np.array([1.0, 0, 0, 1]),
            config=ppjax.FilterConfig(),
        )
    with (
        types_unchecked(),
        pytest.raises(TypeError, match="expected a ppjax.Model or ppjax.BallParams, got dict"),
    ):
        ppjax.ekf({"k_d": 0.1}, np.zeros((1, 3)), np.zeros((1, 3, 3)))


def test_load_model_reads_a_track_output_record(tmp_path):
    """The NPZ of `ppjax track` records the model it ran: `load_model` reads it back; an NPZ without the record
    (a trajectory set) is refused by name."""
    model = ppjax.Model(ppjax.BallParams(e_z=0.88), ppjax.FilterConfig(fusion_forget=0.5, spin_mode="rls"))
    out = tmp_path / "pred.npz"
    np.savez(
        out,
        model=np.asarray(json.dumps({**_params_dict(model), "filter": ppjax.config_to_dict(model.config)})),
    )
    assert bool(eqx.tree_equal(ppjax.load_model(out), model.astype(np.float64)))
    bare = tmp_path / "set.npz"
    np.savez(bare, t=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="not a ppjax track output"):
        ppjax.load_model(bare)


def _params_dict(model):
    from ppjax._model.params import params_to_dict

    return params_to_dict(model.params)


# ------------------------------------------------------------------------------------------------------------
# Each number's range, declared once with its field, read by validation, the model file and the calibration


def _outside(rng):
    """A value just outside a declared range (None where the range is the whole real line)."""
    if math.isfinite(rng.lo):
        return rng.lo - 1e-3 * max(1.0, abs(rng.lo))
    if math.isfinite(rng.hi):
        return rng.hi + 1e-3 * max(1.0, abs(rng.hi))
    return None


@pytest.mark.parametrize("cls", [ppjax.BallParams, ppjax.FilterConfig], ids=["params", "config"])
def test_every_range_is_read_from_its_declaration(tmp_path, cls):
    """For every declared range: a value just outside it is refused by `validate_model` and by the model file,
    both naming the field, and the calibration's bounds of a fittable field are that range."""
    from ppjax._model.fields import field_range
    from ppjax._run.boundary import validate_model
    from ppjax.calibration._coeffs import BALL_BOUNDS, NOISE_BOUNDS

    bounds = BALL_BOUNDS if cls is ppjax.BallParams else NOISE_BOUNDS
    checked = 0
    for name in cls.__dataclass_fields__:
        rng = field_range(cls, name)
        bad = None if rng is None else _outside(rng)
        if bad is None or name in ("spin_prior_weight", "hit_cov_shape", "table_x", "table_y"):
            continue  # no bound to cross, or a vector (its own messages: test_bad_filter_section...)
        default = np.asarray(getattr(cls(), name))
        obj = eqx.tree_at(lambda m: getattr(m, name), cls(), jnp.full(default.shape, bad))
        with pytest.raises(ValueError, match=rf"\.{name} must be"):
            validate_model(obj, ppjax.FilterConfig()) if cls is ppjax.BallParams else validate_model(
                ppjax.BallParams(), obj
            )
        path = tmp_path / f"{name}.json"
        section = {name: bad} if cls is ppjax.BallParams else {"filter": {name: bad}}
        path.write_text(json.dumps(section))
        with pytest.raises(ValueError, match=name):
            ppjax.load_model(path)
        if name in bounds:
            lo, hi = bounds[name][1:]
            assert (lo, hi) == (rng.lo, rng.hi), name
        checked += 1
    assert checked >= (15 if cls is ppjax.BallParams else 10)
