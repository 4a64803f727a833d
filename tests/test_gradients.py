"""Gradients through the estimator against central finite differences (float64), on shots with a bounce.

The loss is a fixed random weighting of the fused hitting point and its covariance at each trajectory's last
valid step. Reverse mode (`jax.grad`, one jitted `value_and_grad`) is compared with central differences of
the same jitted loss, with respect to every `BallParams` coefficient, every `FilterConfig` noise level (and
the fusion's forgetting factor, the hit covariance's scale and growth, the spin prior mean, a spin mixture's
modes and weights) and the captures.

Where an event is located (the bounce inside its step, the crossing of the plane), the derivative is the
implicit-function one at the located time (`solve_event_time`): exact at convergence, while the located time
carries a small residual. So the two agree to a small fraction (`RTOL`) of the largest component of each
gradient group, not to rounding (drag coefficient on the full track: 1.4e-4 relative); a missing or wrong term
is off by far more.
"""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppjax
from ppjax._model.config import NOISE_NAMES

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_200hz.npz"
NOISE = NOISE_NAMES  # every noise level of FilterConfig, meas_std first
FUSION = ("fusion_forget", "hit_cov_scale")  # the fusion's memory, the hit covariance's scale
# Agreement with central differences, relative to the largest component of a gradient group (module notes).
RTOL = 2e-3


def _shots(rows, every):
    """Shots of the shipped synthetic set (each bounces once, then crosses x = 1.67 m), every `every`-th capture
    up to the crossing."""
    d = np.load(DATA)
    t, pos, mask = d["t"][rows, ::every], d["pos"][rows, ::every], d["mask"][rows, ::every]
    return t, pos, mask, d["plane"]


def _leaves(tree, names):
    return {k: jnp.asarray(getattr(tree, k)) for k in names}


def _with(tree, values):
    """`tree` with some leaves replaced, each cast to the old leaf's dtype and made strongly typed: a weak-typed
    scalar (`jnp.asarray(0.1)`) would be a new signature for the jitted loss, one more compile of the whole filter
    per replaced leaf, and each compile's program stays mapped until the module ends."""
    names = list(values)
    new = [jnp.asarray(values[k], dtype=jnp.asarray(getattr(tree, k)).dtype) for k in names]
    return eqx.tree_at(lambda m: [getattr(m, k) for k in names], tree, new)


def _central(f, x, eps):
    return (f(x + eps) - f(x - eps)) / (2 * eps)


def _check_group(name, ad, fd):
    """AD and FD of one group of scalars (dicts of arrays) agree to `RTOL` of the group's largest component."""
    ad_v = np.concatenate([np.ravel(ad[k]) for k in ad])
    fd_v = np.concatenate([np.ravel(fd[k]) for k in ad])
    scale = np.max(np.abs(fd_v))
    assert scale > 0, f"{name}: the loss does not depend on any of them"
    err = np.abs(ad_v - fd_v)
    worst = int(np.argmax(err))
    print(f"{name}: max |AD - FD| = {err[worst]:.3g} of scale {scale:.3g} ({len(err)} components)")
    assert err[worst] <= RTOL * scale, (
        f"{name}: component {worst} AD {ad_v[worst]:.6g} vs FD {fd_v[worst]:.6g} (scale {scale:.3g})"
    )
    return err.max() / scale


@pytest.fixture(scope="module")
def problem():
    """A jitted loss of (params, config, pos) on two short bouncing shots, its jitted gradient, the point."""
    jax.config.update("jax_enable_x64", True)
    t, pos, mask, plane = _shots([0, 1], every=4)  # 50 Hz, ~60 captures, bounce in the middle
    params = ppjax.BallParams().astype(jnp.float64)
    config = ppjax.FilterConfig().astype(jnp.float64)
    batch = ppjax.prepare(t, pos, mask, plane)
    res = ppjax.track_prepared(params, batch, config=config)
    valid = np.asarray(res.steps.hit_valid)
    assert valid.any(axis=1).all(), "every shot needs a valid fused prediction"
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)  # each row's last valid step
    rows = np.arange(valid.shape[0])
    rng = np.random.default_rng(0)
    w_hit = jnp.asarray(rng.normal(size=(len(rows), 4)))
    w_cov = jnp.asarray(rng.normal(size=(len(rows), 4, 4)) * 1e3)  # the covariance is ~1e-4 m^2

    def loss(params, config, pos):
        steps = ppjax.track_prepared(params, batch._replace(pos=pos), config=config).steps
        hit, cov = steps.hit[rows, last], steps.hit_cov[rows, last]
        # The time relative to the first capture: the absolute one would swamp the differences in rounding.
        hit = hit.at[:, 3].add(-batch.t0)
        return jnp.sum(w_hit * hit) + jnp.sum(w_cov * cov)

    value = jax.jit(loss)
    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
    return value, grad, params, config, batch.pos


@pytest.mark.slow
def test_grad_of_fused_hit_matches_finite_differences(problem):
    value, grad, params, config, pos = problem
    g_params, g_config, g_pos = grad(params, config, pos)

    # Every BallParams coefficient (the table's extents too: they decide only where the ball bounces, so their
    # derivative is zero both ways), one at a time.
    names = [k for k in vars(params) if k not in ("rebound", "residual")]  # a static name; no learned rebound
    ad, fd = {}, {}
    for k in names:
        v = jnp.asarray(getattr(params, k))
        ad[k] = np.asarray(getattr(g_params, k))
        eps = 1e-6 * (np.abs(np.asarray(v)) + 1e-2)
        cols = []
        for i in np.ndindex(v.shape):
            e = jnp.zeros_like(v).at[i].set(eps[i])
            cols.append(
                (
                    value(_with(params, {k: v + e}), config, pos)
                    - value(_with(params, {k: v - e}), config, pos)
                )
                / (2 * eps[i])
            )
        fd[k] = np.asarray(cols).reshape(v.shape)
    _check_group("BallParams", ad, fd)

    # Every noise level and the fusion's forgetting factor.
    ad = {k: np.asarray(getattr(g_config, k)) for k in NOISE + FUSION}
    fd = {}
    for k in NOISE + FUSION:
        v = float(getattr(config, k))
        f = lambda x, k=k: value(params, _with(config, {k: jnp.asarray(x)}), pos)  # noqa: E731
        fd[k] = np.asarray(_central(f, v, 1e-6 * v))
    _check_group("FilterConfig", ad, fd)

    # The spin prior mean (a vector leaf, in the frame of each track's first velocity) and the reported
    # covariance's shape, component by component, and its growth with the time to go, all away from their
    # defaults.
    mean, shape = np.array([100.0, -30.0, 20.0]), np.array([1.5, 0.7, 1.2])
    moved = {"spin_prior_mean": mean, "hit_cov_growth": 2.0, "hit_cov_shape": shape}
    at = _with(config, {k: jnp.asarray(v) for k, v in moved.items()})
    g_at = grad(params, at, pos)[1]
    for name, h in (("spin_prior_mean", 1e-3), ("hit_cov_shape", 1e-6)):
        fd = []
        for i in range(3):
            f = lambda s, i=i: value(params, _with(at, {name: jnp.asarray(moved[name]).at[i].set(s)}), pos)  # noqa: E731
            fd.append(_central(f, moved[name][i], h))
        _check_group(name, {"m": np.asarray(getattr(g_at, name))}, {"m": np.asarray(fd)})
    f = lambda s: value(params, _with(at, {"hit_cov_growth": jnp.asarray(s)}), pos)  # noqa: E731
    _check_group(
        "hit_cov_growth", {"g": np.asarray(g_at.hit_cov_growth)}, {"g": np.asarray(_central(f, 2.0, 1e-5))}
    )

    # The captures: directional derivatives along random perturbations of every present capture.
    rng = np.random.default_rng(1)
    ad, fd = {}, {}
    for j in range(3):
        u = jnp.asarray(rng.normal(size=pos.shape))
        ad[f"u{j}"] = np.asarray(jnp.vdot(g_pos, u))
        fd[f"u{j}"] = np.asarray(_central(lambda s, u=u: value(params, config, pos + s * u), 0.0, 1e-7))
    _check_group("captures", ad, fd)
    assert np.any(np.asarray(g_pos) != 0)


@pytest.mark.slow  # another program of the whole filter: one filter per spin mode
def test_grad_through_the_spin_mixture_matches_finite_differences(problem):
    """A two-mode spin prior: the gradients in each mode's mean, the prior weights and std, a noise level, a
    coefficient and the captures, through the mixture's weights (the innovations' likelihoods) and moments.

    With the paper's fusion (`fusion_lag` 0): the lag's `exp(lag b / a)` divides by the squared step between
    successive predictions, which magnifies the one part of the derivative that is exact only at convergence
    (the impact time's implicit derivative after a finite number of Newton steps) past this test's tolerance;
    the lag's own gradient is checked on one filter in `test_grad_of_fused_hit_matches_finite_differences`."""
    value, grad, params, config, pos = problem
    modes = np.array([[-250.0, 30.0, 10.0], [200.0, -20.0, 0.0]])
    weights = np.array([0.4, 0.6])
    at = _with(
        config,
        {
            "spin_prior_mean": jnp.asarray(modes),
            "spin_prior_weight": jnp.asarray(weights),
            "spin_prior_std": jnp.asarray(120.0),
            "fusion_lag": jnp.asarray(0.0),
        },
    )
    g_params, g_at, g_pos = grad(params, at, pos)
    for name, x0, eps in (("spin_prior_mean", modes, 1e-3), ("spin_prior_weight", weights, 1e-6)):
        fd = np.zeros_like(x0)
        for i in np.ndindex(x0.shape):
            f = lambda s, i=i, name=name, x0=x0: value(  # noqa: E731
                params, _with(at, {name: jnp.asarray(x0).at[i].set(s)}), pos
            )
            fd[i] = _central(f, x0[i], eps)
        _check_group(name, {"g": np.asarray(getattr(g_at, name))}, {"g": fd})
    for name in ("spin_prior_std", "meas_std"):
        v = float(getattr(at, name))
        f = lambda x, name=name: value(params, _with(at, {name: jnp.asarray(x)}), pos)  # noqa: E731
        _check_group(
            name, {"g": np.asarray(getattr(g_at, name))}, {"g": np.asarray(_central(f, v, 1e-6 * v))}
        )
    f = lambda x: value(_with(params, {"k_d": jnp.asarray(x)}), at, pos)  # noqa: E731
    k_d = float(params.k_d)
    _check_group("k_d", {"g": np.asarray(g_params.k_d)}, {"g": np.asarray(_central(f, k_d, 1e-6 * k_d))})
    u = jnp.asarray(np.random.default_rng(2).normal(size=pos.shape))
    fd_u = _central(lambda s: value(params, at, pos + s * u), 0.0, 1e-7)
    _check_group("captures", {"u": np.asarray(jnp.vdot(g_pos, u))}, {"u": np.asarray(fd_u)})


@pytest.fixture(scope="module")
def part_b():
    """Part B alone on two filtered states of one bouncing shot: the hit from each, fused (one compile)."""
    jax.config.update("jax_enable_x64", True)
    t, pos, mask, plane = _shots([0], every=1)
    params = ppjax.BallParams().astype(jnp.float64)
    config = ppjax.FilterConfig().astype(jnp.float64)
    e = ppjax.ekf(params, t, pos, mask, config=config)
    k = np.flatnonzero(np.asarray(e.filtered[0]))[[5, 15]]  # early in flight: the ball still has to bounce
    x = jnp.concatenate([e.state[0, k], e.spin[0, k]], axis=1)
    cov = jax.vmap(jax.scipy.linalg.block_diag)(e.cov[0, k], jnp.eye(3)[None].repeat(2, 0) * 100.0)
    tk = jnp.asarray(t[0, k] - t[0, 0])
    plane = jnp.asarray(plane)
    rng = np.random.default_rng(2)
    w_hit, w_cov = jnp.asarray(rng.normal(size=4)), jnp.asarray(rng.normal(size=(4, 4)) * 1e3)

    def loss(params, config, x):
        # One Part B for both states (vmapped: one copy of its reverse mode to compile), then fused in order.
        hits = jax.vmap(lambda xi, ci, ti: ppjax.predict_hit(config, params, plane, xi, ci, ti))(x, cov, tk)
        h, c, fused = jnp.zeros(4), jnp.zeros((4, 4)), jnp.zeros((), bool)
        for i in range(2):
            h, c, fused = ppjax.fuse(config.fusion_forget, plane, h, c, fused, *(a[i] for a in hits))
        return jnp.sum(w_hit * h) + jnp.sum(w_cov * c)

    return jax.jit(loss), jax.jit(jax.grad(loss, argnums=(0, 1, 2))), params, config, x


@pytest.mark.slow
def test_grad_of_predict_hit_and_fuse_matches_finite_differences(part_b):
    """The crossing search (a bounded scan), the bounce inside a step, the covariance sweep and the fusion:
    reverse mode through them against central differences."""
    value, grad, params, config, x = part_b
    g_params, g_config, g_x = grad(params, config, x)
    names = [k for k in vars(params) if k not in ("table_x", "table_y", "rebound", "residual")]
    ad = {k: np.asarray(getattr(g_params, k)) for k in names}
    fd = {}
    for k in names:
        v = float(getattr(params, k))
        eps = 1e-6 * (abs(v) + 1e-2)
        fd[k] = np.asarray(
            _central(lambda s, k=k: value(_with(params, {k: jnp.asarray(s)}), config, x), v, eps)
        )
    _check_group("BallParams", ad, fd)
    ad = {k: np.asarray(getattr(g_config, k)) for k in NOISE[1:] + FUSION}  # meas_std does not enter Part B
    fd = {}
    for k in ad:
        v = float(getattr(config, k))
        fd[k] = np.asarray(
            _central(lambda s, k=k: value(params, _with(config, {k: jnp.asarray(s)}), x), v, 1e-6 * v)
        )
    _check_group("FilterConfig", ad, fd)
    u = jnp.asarray(np.random.default_rng(3).normal(size=x.shape))
    _check_group(
        "state",
        {"u": np.asarray(jnp.vdot(g_x, u))},
        {"u": np.asarray(_central(lambda s: value(params, config, x + s * u), 0.0, 1e-6))},
    )


@pytest.mark.slow  # compile-bound: the whole filter compiled again under an outer jit
def test_jit_of_track_equals_track():
    """`track` under `jax.jit` (its inputs traced: the checks see shapes only) computes what it computes
    eagerly, hitting times in the input's clock included."""
    jax.config.update("jax_enable_x64", True)
    t, pos, mask, plane = _shots([2, 3], every=4)
    params = ppjax.BallParams()
    eager = ppjax.track(params, t + 1.7e9, pos, mask, plane)
    jitted = jax.jit(lambda p, t, x, m, pl: ppjax.track(p, t, x, m, pl))(params, t + 1.7e9, pos, mask, plane)
    assert np.asarray(eager.steps.hit_valid).any()
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted)):
        assert isinstance(b, jax.Array) and isinstance(a, jax.Array)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
