"""The hitting-point fusion (`ppjax.fuse`, eq. 15 with fading memory) against a NumPy reference."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import ppjax

PLANE = np.array([0.6, 0.8, 0.0, 1.5])  # a plane not along an axis: n = (0.6, 0.8, 0), d = 1.5 m


def _basis(plane):
    """(4, 3) orthonormal basis of the directions a hitting point can vary in: along the plane and t."""
    n = np.concatenate([plane[:3], [0.0]])
    q, _ = np.linalg.qr(np.column_stack([n, np.eye(4)]))
    return q[:, 1:4]


def _sequence(rng, k, plane):
    """`k` predictions on the plane with random (plane-rank) covariances, and validity flags."""
    b = _basis(plane)
    n = plane[:3]
    hits, covs = [], []
    for _ in range(k):
        p = rng.normal(size=3) * 0.1
        p = p - (p @ n - plane[3]) * n  # onto the plane
        hits.append(np.concatenate([p, [0.5 + 0.01 * rng.normal()]]))
        a = rng.normal(size=(3, 3)) * np.array([0.02, 0.02, 0.005])
        covs.append(b @ (a @ a.T + 1e-5 * np.eye(3)) @ b.T)
    valid = rng.random(k) > 0.25
    valid[0] = True
    return np.array(hits), np.array(covs), valid


def _fuse_numpy(forget, plane, hits, covs, valid, lag=0.0):
    """The same rule written independently: information fusion in the plane's 3-D coordinates, the old
    covariance divided by `forget` (and times exp(min(lag b / a, 20)), b and a the squared distances of the new
    prediction from the fused point and from the last valid one, in its covariance's metric); the first valid
    prediction starts it, invalid ones are skipped."""
    b = _basis(plane)
    h_bar, c_bar, prev, out = None, None, None, []
    for h, c, v in zip(hits, covs, valid):
        if v:
            if h_bar is None:
                h_bar, c_bar = h.copy(), c.copy()
            else:
                metric = np.linalg.inv(b.T @ c @ b)
                far = (b.T @ (h - h_bar)) @ metric @ (b.T @ (h - h_bar))
                step = (b.T @ (h - prev)) @ metric @ (b.T @ (h - prev))
                p = b.T @ (c_bar / forget) @ b * np.exp(min(lag * far / max(step, 1e-12), 20.0))
                gain = p @ np.linalg.inv(p + b.T @ c @ b)
                h_bar = h_bar + b @ gain @ b.T @ (h - h_bar)
                c_bar = b @ np.linalg.inv(np.linalg.inv(p) + metric) @ b.T  # the information form
            prev = h
        out.append((np.zeros(4) if h_bar is None else h_bar, np.zeros((4, 4)) if c_bar is None else c_bar))
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


def _fuse_scan(forget, plane, hits, covs, valid, lag=None):
    """`ppjax.fuse` over a sequence, carrying the last valid prediction as `_capture_step` does."""
    dtype = hits.dtype

    def body(carry, x):
        h_bar, c_bar, fused, prev = carry
        lagged = {} if lag is None else {"h_prev": prev, "lag": lag}
        h_bar, c_bar, fused = ppjax.fuse(forget, plane, h_bar, c_bar, fused, *x, **lagged)
        return (h_bar, c_bar, fused, jnp.where(x[2], x[0], prev)), (h_bar, c_bar)

    init = (jnp.zeros(4, dtype), jnp.zeros((4, 4), dtype), jnp.zeros((), bool), jnp.zeros(4, dtype))
    _, (h, c) = jax.lax.scan(body, init, (hits, covs, valid))
    return h, c


_fuse_jit = jax.jit(_fuse_scan)  # one compile per dtype, sequence length and with / without lag


@pytest.mark.parametrize(
    "forget, lag", [(1.0, None), (0.9, None), (0.3, None), (0.9, 0.0), (1.0, 0.5), (0.9, 3.0)]
)
def test_fuse_matches_numpy_reference(dtype, forget, lag):
    hits, covs, valid = _sequence(np.random.default_rng(3), 12, PLANE)
    want_h, want_c = _fuse_numpy(forget, PLANE, hits, covs, valid, lag=lag or 0.0)
    cast = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    lag_arg = None if lag is None else cast(lag)
    h, c = _fuse_jit(cast(forget), cast(PLANE), cast(hits), cast(covs), jnp.asarray(valid), lag_arg)
    # float32: the covariances span ~2 decades (1e-5 to 4e-4 m^2), so a solve loses ~3 digits of 7, and
    # `lag` multiplies by exp(lag b / a): a relative error e of b / a becomes lag b / a * e (up to 20 e).
    atol_h, atol_c = (1e-12, 1e-15) if dtype == np.float64 else (1e-4, 1e-6)
    np.testing.assert_allclose(np.asarray(h, np.float64), want_h, rtol=0, atol=atol_h)
    np.testing.assert_allclose(np.asarray(c, np.float64), want_c, rtol=0, atol=atol_c)
    # The fused point stays on the plane, its covariance has no variance along the normal.
    n = np.concatenate([PLANE[:3], [0.0]])
    assert np.allclose(np.asarray(h, np.float64)[:, :3] @ PLANE[:3], PLANE[3], atol=10 * atol_h)
    assert np.allclose(np.einsum("i,kij,j->k", n, np.asarray(c, np.float64), n), 0.0, atol=atol_c)


def test_fading_memory_is_the_discounted_information_mean():
    """What `forget` claims: the fused point is the information-weighted mean of every valid prediction so far,
    prediction j of k weighted by forget^(k - j) (counting valid ones); forget = 1 is the paper's fusion, a
    small forget follows the newest prediction."""
    hits, covs, valid = _sequence(np.random.default_rng(5), 10, PLANE)
    b = _basis(PLANE)
    idx = np.flatnonzero(valid)
    for forget in (1.0, 0.5, 0.01):
        h, c = _fuse_jit(jnp.asarray(forget), jnp.asarray(PLANE), jnp.asarray(hits), jnp.asarray(covs), valid)
        w = forget ** (len(idx) - 1 - np.arange(len(idx)))
        info = [wj * np.linalg.inv(b.T @ covs[j] @ b) for wj, j in zip(w, idx)]
        total = np.linalg.inv(sum(info))
        mean = b @ total @ sum(i @ b.T @ (hits[j] - hits[idx[0]]) for i, j in zip(info, idx)) + hits[idx[0]]
        np.testing.assert_allclose(np.asarray(h)[-1], mean, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(c)[-1], b @ total @ b.T, rtol=1e-9, atol=1e-14)
    # With equal covariances the weights are forget^(k - j) / sum: forget 0.01 gives the newest 99%.
    same = np.broadcast_to(covs[0], covs.shape)
    h, _ = _fuse_jit(jnp.asarray(0.01), jnp.asarray(PLANE), jnp.asarray(hits), jnp.asarray(same), valid)
    w = 0.01 ** (len(idx) - 1 - np.arange(len(idx)))
    np.testing.assert_allclose(np.asarray(h)[-1], (w[:, None] * hits[idx]).sum(0) / w.sum(), rtol=1e-9)
    assert w[-1] / w.sum() > 0.99


def _drifting(rng, k, noise):
    """Predictions converging on the truth along a straight line (each 1 cm better than the last) with white
    noise of `noise` [m] on top, all with the same covariance."""
    b = _basis(PLANE)
    truth = np.array([0.9, 1.2, 0.1, 0.5])
    truth[:3] += (PLANE[3] - truth[:3] @ PLANE[:3]) * PLANE[:3]
    along = b[:, 0] / np.linalg.norm(b[:3, 0])
    off = 0.01 * np.arange(k, 0, -1)[:, None] * along + noise * (rng.normal(size=(k, 3)) @ b.T)
    cov = b @ np.diag([0.05, 0.05, 0.01]) ** 2 @ b.T
    return truth, truth + off, np.broadcast_to(cov, (k, 4, 4)), np.ones(k, bool)


def test_lag_follows_a_drift_and_averages_a_scatter():
    """What `lag` claims. Drifting predictions (each better than the last): the paper's fusion (forget 1) lags
    many steps behind, with a large `lag` the fused point stays within a tenth of a step of the newest one.
    Predictions scattered around the truth: with a moderate `lag` the fusion still averages them, its error
    below 0.7 of a single prediction's."""
    rng = np.random.default_rng(11)
    one = jnp.asarray(1.0)
    truth, hits, covs, valid = _drifting(rng, 30, 0.0)
    h_paper, _ = _fuse_jit(one, jnp.asarray(PLANE), jnp.asarray(hits), jnp.asarray(covs), valid)
    h_lag, _ = _fuse_jit(
        one, jnp.asarray(PLANE), jnp.asarray(hits), jnp.asarray(covs), valid, jnp.asarray(10.0)
    )
    step = 0.01
    assert np.linalg.norm(np.asarray(h_paper)[-1] - hits[-1]) > 10 * step
    assert np.all(np.linalg.norm(np.asarray(h_lag)[5:] - hits[5:], axis=1) < 0.1 * step)
    # Scatter: 30 predictions around the truth, 1 cm noise, no drift.
    b = _basis(PLANE)
    scatter = truth + 0.01 * (rng.normal(size=(200, 3)) @ b.T)
    covs = np.broadcast_to(b @ np.eye(3) * 1e-4 @ b.T, (200, 4, 4))
    h_avg, _ = _fuse_jit(
        one, jnp.asarray(PLANE), jnp.asarray(scatter), jnp.asarray(covs), np.ones(200, bool), jnp.asarray(1.0)
    )
    err_fused = np.linalg.norm(np.asarray(h_avg)[50:] - truth, axis=1)
    err_raw = np.linalg.norm(scatter[50:] - truth, axis=1)
    assert np.median(err_fused) < 0.7 * np.median(err_raw)  # 0.63 here (lag 0: 1 / sqrt(n) of it)


def test_fuse_gradient_matches_finite_differences():
    hits, covs, valid = _sequence(np.random.default_rng(7), 8, PLANE)
    plane, hits_j, covs_j = jnp.asarray(PLANE), jnp.asarray(hits), jnp.asarray(covs)

    def loss(forget, lag, hits):
        h, c = _fuse_scan(forget, plane, hits, covs_j, valid, lag)
        return jnp.sum(h[-1, 1:] ** 2) + 1e3 * jnp.trace(c[-1])

    loss = jax.jit(loss)
    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
    x = (jnp.asarray(0.7), jnp.asarray(0.5), hits_j)
    grads = grad(*x)
    eps = 1e-6
    for i in (0, 1):
        up = [*x]
        down = [*x]
        up[i], down[i] = x[i] + eps, x[i] - eps
        fd = (loss(*up) - loss(*down)) / (2 * eps)
        np.testing.assert_allclose(float(grads[i]), float(fd), rtol=1e-6)
    e = jnp.zeros_like(hits_j).at[5, 3].set(eps)
    fd_h = (loss(x[0], x[1], hits_j + e) - loss(x[0], x[1], hits_j - e)) / (2 * eps)
    np.testing.assert_allclose(float(grads[2][5, 3]), float(fd_h), rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(grads[2])))
    # lag = 0 has finite gradients too (the ratio is computed as lag * b / a, never 0 * inf).
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grad(x[0], jnp.asarray(0.0), hits_j))


@pytest.mark.parametrize(
    "field, value",
    [
        ("fusion_forget", 0.0),
        ("fusion_forget", 1.5),
        ("fusion_forget", float("nan")),
        ("fusion_lag", -1.0),
        ("hit_cov_scale", 0.0),
        ("hit_cov_scale", float("inf")),
    ],
)
def test_fusion_settings_outside_their_range_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        ppjax.Tracker(ppjax.BallParams(), [1.0, 0.0, 0.0, 1.0], config=ppjax.FilterConfig(**{field: value}))


@pytest.mark.slow
def test_tracker_reanchoring_keeps_the_lagged_fusion():
    """The Tracker moves its clock's origin during a long run; the previous prediction the lag compares with
    moves with it, so a re-anchored run fuses exactly as one that never re-anchors."""
    shots = ppjax.load_trajectories(Path(__file__).resolve().parents[1] / "data" / "synthetic_200hz.npz")
    m = shots.mask[0]
    t, pos = shots.t[0][m][:120], shots.pos[0][m][:120]
    config = ppjax.FilterConfig(fusion_lag=1.0)
    plain = ppjax.Tracker(ppjax.BallParams(), shots.plane, config=config)
    moved = ppjax.Tracker(ppjax.BallParams(), shots.plane, config=config)
    moved.REANCHOR_S = 0.1  # re-anchor every 0.1 s
    a = [plain.update(ti, p) for ti, p in zip(t, pos)]
    b = [moved.update(ti, p) for ti, p in zip(t, pos)]
    assert moved._t0 > 0.2  # it did move
    assert sum(x.valid for x in a) > 50
    for x, y in zip(a, b):
        np.testing.assert_allclose(y.hit, x.hit, rtol=0, atol=1e-9)


def test_fusion_score_counts_a_loss_more_than_a_gain():
    from ppjax.calibration._tuner import LOSS_WEIGHT
    from ppjax.calibration._tuner import score as fusion_score

    assert fusion_score([1.0, 1.0, float("nan")]) == 0.0
    assert fusion_score([0.8, 0.9]) == pytest.approx(np.mean(np.log([0.8, 0.9])))
    # A 10 % gain at one lead does not pay for a 10 % loss at another.
    mixed = fusion_score([1 / 1.1, 1.1])
    assert mixed == pytest.approx(LOSS_WEIGHT * np.log(1.1) / 2)
    assert mixed > 0.0
    assert fusion_score([float("nan")]) == float("inf")


def test_fusion_choice_needs_support_from_resampled_trajectories():
    """A memory that wins on every trajectory is supported; one that wins by noise is not."""
    from ppjax.calibration._tuner import RESAMPLES
    from ppjax.calibration._tuner import support as _support

    rng = np.random.default_rng(0)
    n, t = 20, 40
    lead = np.tile(np.linspace(0.02, 0.45, t), (n, 1))
    raw = rng.lognormal(-4.0, 0.5, (n, t))
    start = (lead, raw * rng.lognormal(0.0, 0.05, (n, t)), raw)
    better = (lead, start[1] * 0.8, raw)  # 20% closer at every capture
    # 1% closer on average, but better on some trajectories and worse on others (a factor per trajectory).
    noisy = (lead, start[1] * rng.lognormal(-0.01, 0.2, (n, 1)), raw)
    assert _support([start, better], 1) == 1.0
    assert _support([start, noisy], 1) < 0.9
    assert RESAMPLES >= 100


def test_hit_covariance_scale_recovers_the_factor_of_a_misscaled_covariance():
    """Hit NEES of a covariance `f` times too small are `f` chi2(3) draws: the scale found is `f` to ~10% (the
    fraction inside the band is flat near its best, and the two-sided 95% band is not where chi2(3) is densest,
    so its best lies a little above the true scale), and puts ~95% of them back inside the band."""
    from ppjax.calibration._consistency import best_factor

    band = tuple(ppjax.nees_band(np.ones(1), 3)["band"])
    draws = np.random.default_rng(0).chisquare(3, 4000)
    for f in (0.3, 1.0, 4.0):
        factor, before, after = best_factor(f * draws, band)
        assert abs(np.log(factor / f)) < 0.15, (f, factor)
        assert after >= before - 0.005 and 0.93 <= after <= 0.97
    assert best_factor(np.full(3, np.nan), band)[0] == 1.0  # nothing to score: no change


def test_hit_covariance_growth_recovers_a_covariance_too_small_far_ahead():
    """Hit NEES of a covariance `f exp(g tau)` times too small, `tau` the time to go: the growth found is `g`
    (on its grid) with the factor `f` to ~15%, and the fraction inside the band goes back to ~95%; NEES that
    are only mis-scaled keep the starting rate."""
    from ppjax.calibration._consistency import best_factor_and_growth

    band = tuple(ppjax.nees_band(np.ones(1), 3)["band"])
    rng = np.random.default_rng(1)
    draws, tau = rng.chisquare(3, 6000), rng.uniform(0.0, 0.6, 6000)
    factor, growth, before, after = best_factor_and_growth(0.4 * np.exp(5.0 * tau) * draws, tau, 0.0, band)
    assert growth == 5.0 and abs(np.log(factor / 0.4)) < 0.15, (growth, factor)
    assert before < 0.8 and 0.93 <= after <= 0.97, (before, after)
    factor, growth, _, _ = best_factor_and_growth(2.0 * draws, tau, 0.0, band)
    assert growth == 0.0 and abs(np.log(factor / 2.0)) < 0.15


def test_hit_covariance_shape_recovers_the_axes_a_covariance_gets_wrong():
    """Errors drawn with their covariance's standard deviations along (vertical, horizontal, time) times
    (1, 0.4, 3): the shape found is that ratio (normalised to a geometric mean of 1) to within two steps of
    its 10^0.1 grid (of the shapes about as good as the best, the one nearest the start is taken), its NEES go back to ~95% inside the band, and errors drawn from their own covariance keep
    the starting shape. `nees_terms` sums to the NEES."""
    from ppjax._eval.metrics import nees
    from ppjax.calibration._consistency import best_factor, best_shape, nees_terms

    band = tuple(ppjax.nees_band(np.ones(1), 3)["band"])
    rng = np.random.default_rng(2)
    a = rng.normal(size=(5000, 3, 3))
    cov = a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(3)
    white = rng.normal(size=(5000, 3))
    err = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), white)
    terms = nees_terms(err, cov)
    np.testing.assert_allclose(terms.sum(axis=(1, 2)), nees(err, cov), rtol=1e-10)
    true = np.array([1.0, 0.4, 3.0])
    shaped = nees_terms(true * err, cov)
    unshaped = best_factor(shaped.sum(axis=(1, 2)), band)
    ratio, factor, inside = best_shape(shaped, band, (unshaped[0], unshaped[2]))
    want = true / np.cbrt(true.prod())
    assert np.all(np.abs(np.log10(ratio / want)) <= 0.2 + 1e-9), ratio
    assert unshaped[2] < 0.9 and 0.93 <= inside <= 0.97, (unshaped, inside)
    kept = best_factor(terms.sum(axis=(1, 2)), band)
    ratio, factor, inside = best_shape(terms, band, (kept[0], kept[2]))
    assert np.all(ratio == 1.0) and factor == kept[0] and inside == kept[2]


def test_plane_axes_are_orthonormal_in_the_plane_with_the_vertical_up():
    """`plane_axes`: three orthonormal rows, the spatial two orthogonal to the normal, the first the world's
    vertical projected onto the plane (for a plane x = c it is z, and the second y), the same in NumPy and
    JAX."""
    normals = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.6, 0.8, 0.0], [0.6, 0.0, 0.8], [0.0, 0.0, 1.0]])
    axes = ppjax.plane_axes(normals, xp=np)
    np.testing.assert_allclose(
        axes @ np.swapaxes(axes, -1, -2), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-12
    )
    np.testing.assert_allclose(np.einsum("nkj,nj->nk", axes[:, :2, :3], normals), 0.0, atol=1e-12)
    np.testing.assert_allclose(axes[:, 2], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (5, 4)))
    up = np.abs(normals[:, 2]) < 0.9  # not near-horizontal planes: v is the vertical projected, pointing up
    v = np.array([0.0, 0.0, 1.0]) - normals[up] * normals[up, 2:3]
    np.testing.assert_allclose(axes[up, 0, :3], v / np.linalg.norm(v, axis=-1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(axes[0, :2, :3], [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(np.asarray(ppjax.plane_axes(jnp.asarray(normals))), axes, atol=1e-6)


def test_tuner_choice_against_made_up_errors(monkeypatch):
    """The tuner on per-capture errors made up per candidate: the start's `H_k` error 10% above the other
    candidate's at every capture gives that candidate `-log 1.1` (a gain; the start scores 0), and it beats the
    start in every bootstrap draw, so it is chosen; the record says so and sets its field."""
    from ppjax.calibration import _tuner

    rng = np.random.default_rng(0)
    lead = np.tile(np.round(0.05 * np.arange(1, 9), 10), (30, 1))
    raw = 0.02 * np.exp(rng.normal(0.0, 0.5, lead.shape))

    def fake(params, config, traj, plane=None, methods=("fused",)):
        assert methods == ("unfiltered",)
        return lead, raw * (1.1 if float(config.sidespin_prior_scale) == 1 else 1.0)

    monkeypatch.setattr(_tuner, "capture_errors", fake)
    fields = ({"sidespin_prior_scale": 1.0}, {"sidespin_prior_scale": 3.0})
    tuner = _tuner.Tuner("sidespin_prior_scale", "sidespin prior scale", fields, ("1", "3"))
    choice = tuner.choose(ppjax.BallParams(), ppjax.FilterConfig(), None)
    assert len(choice.candidates) == 2 and choice.scores[0] == 0.0
    assert choice.scores[1] == pytest.approx(-np.log(1.1))
    assert choice.chosen == choice.best == 1 and choice.support == 1.0
    assert choice.fields == {"sidespin_prior_scale": 3.0}
    _, config = choice.apply(ppjax.BallParams(), ppjax.FilterConfig())
    assert float(config.sidespin_prior_scale) == 3.0 and "chosen 3" in choice.lines()[0]
    assert choice.to_json()["sidespin_prior_scale"] == 3.0 and len(choice.to_json()["ratios"]) == 2
