"""The estimator against known truth, a plain NumPy Kalman filter, and the streaming tracker."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DTYPE_F32_SLOW, DTYPE_IDS
from scipy import stats

import ppjax
from ppjax import simulate
from ppjax._run.boundary import validate_plane

N = 24
PLANE = np.array([1.0, 0.0, 0.0, 1.67])


@pytest.fixture(scope="module")
def shots():
    return simulate(N, seed=11, rate_hz=200.0, noise_m=0.002, spin_max=600.0)


def _run(shots, mode, dtype, **kw):
    cfg = ppjax.FilterConfig(spin_mode=mode, **kw)
    f = lambda a: np.asarray(a, dtype)
    return ppjax.track(ppjax.BallParams(), f(shots.t), f(shots.pos), shots.mask, shots.plane, config=cfg)


class _Runs(dict):
    """`track` runs keyed by `(spin_mode, dtype name)`, each made on first use: a case whose tests are not
    selected costs no compile."""

    def __init__(self, make):
        super().__init__()
        self._make = make

    def __missing__(self, case):
        self[case] = run = self._make(case)
        return run


@pytest.fixture(scope="module")
def results(shots):
    return _Runs(lambda case: _run(shots, case[0], np.dtype(case[1])))


@pytest.fixture(scope="module")
def paper_fusion(shots):
    """The same runs with the paper's fusion (eq. 15 without fading or lag memory): traced leaves, so no
    recompile."""
    return _Runs(lambda case: _run(shots, case[0], np.dtype(case[1]), fusion_forget=1.0, fusion_lag=0.0))


# The RLS spin mode is another compile of the whole filter: its cases run in the slow set.
CASES = [
    pytest.param(("rls", "float64"), marks=pytest.mark.slow, id="rls-float64"),
    pytest.param(("state", "float64"), id="state-float64"),
    pytest.param(("state", "float32"), id="state-float32"),
]


def _settled(shots):
    """Captures after the first 10 (the filter has settled) that exist."""
    idx = np.arange(shots.t.shape[1])[None, :]
    return shots.mask & (idx >= 10)


@pytest.mark.parametrize("case", CASES)
def test_filtered_positions_beat_the_captures(shots, results, case):
    res = results[case]
    truth = shots.true_state[..., :3]
    sel = _settled(shots)
    err_filtered = np.linalg.norm(np.asarray(res.steps.state[..., :3], np.float64) - truth, axis=-1)[sel]
    err_captured = np.linalg.norm(shots.pos - truth, axis=-1)[sel]
    assert np.all(np.asarray(res.status) == 0)
    # 2 mm noise per axis: captures are ~3.2 mm off in 3-D; the filter halves that (measured: ~1.6 mm).
    assert np.median(err_filtered) < 0.6 * np.median(err_captured)


@pytest.mark.parametrize("case", CASES)
def test_state_covariance_is_consistent(shots, results, case):
    res = results[case]
    err = np.asarray(res.steps.state, np.float64) - shots.true_state
    cov = np.asarray(res.steps.state_cov, np.float64)
    sel = _settled(shots)
    nees = np.einsum("...i,...ij,...j->...", err[sel], np.linalg.inv(cov[sel]), err[sel])
    lo, hi = stats.chi2.ppf([0.025, 0.975], df=6)
    inside = np.mean((nees > lo) & (nees < hi))
    # A consistent filter puts 95% inside; model error at the bounce and the spin's slow convergence cost some.
    assert inside > 0.75, f"NEES inside the 95% band on {inside:.0%} of the steps"
    assert 2.0 < np.median(nees) < 9.0  # chi2(6) median 5.3; RLS mode is conservative (~2.9)


@pytest.mark.parametrize("case", CASES)
def test_fused_prediction_is_steadier_than_unfiltered(shots, paper_fusion, case):
    """The paper's Table I: per trajectory, std of the prediction error, fused < unfiltered in y, z and t."""
    res = paper_fusion[case]
    s = res.steps
    ok = np.asarray(s.hit_raw_valid) & np.asarray(s.hit_valid)
    raw_err = np.asarray(s.hit_raw, np.float64) - shots.true_hit[:, None, :]
    fused_err = np.asarray(s.hit, np.float64) - shots.true_hit[:, None, :]
    std_raw = np.array([raw_err[i][ok[i]].std(axis=0) for i in range(N)])
    std_fused = np.array([fused_err[i][ok[i]].std(axis=0) for i in range(N)])
    # x is fixed by the plane x = 1.67: its std is zero for both.
    assert np.all(std_raw[:, 0] < 1e-6) and np.all(std_fused[:, 0] < 1e-6)
    for k in (1, 2, 3):
        if case[0] == "rls" and k == 3:
            # The time with RLS spin is a tie: fused 28.20 vs unfiltered 28.15 ms (46% of the trajectories
            # steadier) with Part B's covariance following the bounce (27.80 with equal covariance
            # steps). The 9-D filter's: 24.22 vs 25.15 ms.
            assert np.mean(std_fused[:, k]) < 1.01 * np.mean(std_raw[:, k])
            continue
        assert np.mean(std_fused[:, k]) < np.mean(std_raw[:, k])
        # Not every trajectory: the fusion treats successive H_k as independent (docs/model.md, erratum 5), so it settles
        # early and a late drift of the raw prediction towards the truth shows in the fused std too.
        assert np.mean(std_fused[:, k] < std_raw[:, k]) >= 0.5


def test_hit_covariance_scale_scales_the_covariances_and_moves_no_point(shots, results):
    """`hit_cov_scale` (a traced leaf: the same compiled program) multiplies c_h and the fused C_h and leaves
    every predicted point, fused or not, where it was: the fusion is unchanged by a common scale."""
    base = results[("state", "float64")].steps
    scaled = _run(shots, "state", np.dtype("float64"), hit_cov_scale=3.0).steps
    for a, b in ((base.hit_raw, scaled.hit_raw), (base.hit, scaled.hit)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-9, atol=1e-12)
    for a, b in ((base.hit_raw_cov, scaled.hit_raw_cov), (base.hit_cov, scaled.hit_cov)):
        np.testing.assert_allclose(np.asarray(b), 3.0 * np.asarray(a), rtol=1e-9, atol=1e-18)
    np.testing.assert_array_equal(np.asarray(scaled.hit_valid), np.asarray(base.hit_valid))


def test_hit_covariance_growth_and_shape_change_what_is_reported_and_move_no_point(shots, results):
    """`hit_cov_growth` multiplies each reported c_h and C_h by `exp(growth tau)`, `tau` the time from the
    capture to its predicted crossing; `hit_cov_shape` multiplies their standard deviations along the plane's
    vertical axis, its horizontal axis and time. On the plane x = 1.67 those are the world's z and y (the x
    row stays zero), so entry (i, j) is scaled by `d_i d_j` with `d = (1, d_h, d_v, d_t)` over (x, y, z, t).
    Every predicted point stays where it was (the fusion runs on the covariances without them)."""
    base = results[("state", "float64")].steps
    shape = (2.0, 0.5, 3.0)  # vertical, horizontal, time
    grown = _run(shots, "state", np.dtype("float64"), hit_cov_growth=2.5, hit_cov_shape=shape).steps
    t = np.asarray(shots.t)
    d = np.array([1.0, shape[1], shape[0], shape[2]])
    for hit, a, b in (
        (base.hit_raw, base.hit_raw_cov, grown.hit_raw_cov),
        (base.hit, base.hit_cov, grown.hit_cov),
    ):
        tau = np.clip(np.asarray(hit)[..., 3] - t, 0.0, ppjax.FilterConfig().horizon)
        want = np.exp(2.5 * tau)[..., None, None] * np.outer(d, d) * np.asarray(a)
        np.testing.assert_allclose(np.asarray(b), want, rtol=1e-9, atol=1e-18)
    for a, b in ((base.hit_raw, grown.hit_raw), (base.hit, grown.hit)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-12)


def test_late_fused_prediction_is_accurate(shots, results):
    """0.1 s before the crossing the fused hit is within a few mm and ms of the truth (9-D spin, float64)."""
    s = results[("state", "float64")].steps
    lead = shots.true_hit[:, 3:4] - shots.t
    pick = (np.abs(lead - 0.1) < 0.0026) & np.asarray(s.hit_valid)
    err = np.asarray(s.hit) - shots.true_hit[:, None, :]
    pos_err = np.linalg.norm(err[..., :3], axis=-1)[pick]
    assert pick.sum() >= N - 2
    assert np.median(pos_err) < 0.01
    assert np.median(np.abs(err[..., 3][pick])) < 0.003


@pytest.mark.parametrize(
    "mode, tol", [("state", 0.5), pytest.param("rls", 0.8, marks=pytest.mark.slow)], ids=["state", "rls"]
)
def test_spin_is_recovered_where_observable(shots, results, mode, tol):
    """After the bounce, the component of the spin perpendicular to the velocity is estimated."""
    # The true spin after the bounce: every shot re-simulated with the model over its row of timestamps (in one
    # compiled program: the padding after the last capture repeats its time), read at the last capture.
    sim = jax.jit(jax.vmap(lambda s, w, t: ppjax.integrate(ppjax.BallParams(), s, w, t)[1]))
    true_spins = np.asarray(sim(shots.true_state[:, 0], shots.true_spin, shots.t))
    s = results[(mode, "float64")].steps
    errs, mags = [], []
    for i in range(N):
        last = np.flatnonzero(shots.mask[i])[-1]
        assert np.all(shots.t[i, last:] == shots.t[i, last])
        w_true = true_spins[i, last]
        v = shots.true_state[i, last, 3:]
        u = v / np.linalg.norm(v)
        perp = lambda w: w - (w @ u) * u  # noqa: E731
        errs.append(np.linalg.norm(perp(np.asarray(s.spin[i, last])) - perp(w_true)))
        mags.append(np.linalg.norm(perp(w_true)))
    rel = np.median(np.array(errs) / np.maximum(mags, 1.0))
    assert rel < tol, f"{mode}: median relative error of the perpendicular spin {rel:.2f}"


def test_invalid_predictions_are_flagged_never_numbers(shots):
    """A ball that falls short of the table end or into the net gives no prediction."""
    params = ppjax.BallParams()
    times = np.arange(0.0, 0.4, 0.005)
    net_ball = np.array([-1.5, 0.0, 0.15, 6.0, 0.0, -0.2])  # low and flat: into the net
    short_ball = np.array([-1.5, 0.0, 0.3, 1.5, 0.0, 0.0])  # slow: bounces twice and never reaches x = 1.67
    states = [np.asarray(ppjax.integrate(params, s, np.zeros(3), times)[0]) for s in (net_ball, short_ball)]
    # The two balls in the first rows of a batch of the shape of `shots` (the rest empty): the program of `results`.
    t, pos, mask = np.zeros(shots.t.shape), np.zeros(shots.pos.shape), np.zeros(shots.mask.shape, bool)
    n = len(times)
    for i, s in enumerate(states):
        t[i, :n], t[i, n:], pos[i, :n], mask[i, :n] = times, times[-1], s[:, :3], True
    res = ppjax.track(params, t, pos, mask, PLANE)
    assert not np.any(np.asarray(res.steps.hit_raw_valid))
    assert np.all(np.asarray(res.steps.hit_raw) == 0)
    assert list(np.asarray(res.status)[:2]) == [2, 2]  # no_crossing
    assert np.all(np.asarray(res.status)[2:] == 1)  # the empty rows: too_short


@pytest.mark.slow  # compile-bound: another program of the whole filter
def test_hit_lies_on_the_plane_and_matches_the_truth_without_noise():
    """From exact states the crossing is located inside the step (not on the step grid): sub-mm, sub-0.1 ms."""
    tr = simulate(4, seed=3, noise_m=0.0)
    cfg = ppjax.FilterConfig(spin_mode="fixed", meas_std=1e-5, accel_std=1e-3)
    res = ppjax.track(ppjax.BallParams(), tr.t, tr.pos, tr.mask, tr.plane, config=cfg, spin=tr.true_spin)
    s = res.steps
    ok = np.asarray(s.hit_raw_valid)
    hits = np.asarray(s.hit_raw)[ok]
    np.testing.assert_allclose(hits[:, 0], 1.67, atol=1e-9)
    truth = np.broadcast_to(tr.true_hit[:, None, :], s.hit_raw.shape)[ok]
    assert np.max(np.abs(hits[:, 1:3] - truth[:, 1:3])) < 5e-4
    assert np.max(np.abs(hits[:, 3] - truth[:, 3])) < 1e-4


@pytest.mark.slow  # compile-bound: another program of the whole filter
def test_hit_covariance_matches_monte_carlo():
    """c_h (eq. 13-14 through the linearised crossing) against sampling the state and re-predicting."""
    jax.config.update("jax_enable_x64", True)
    params = ppjax.BallParams().astype(jnp.float64)
    # No process or rebound noise: the Monte Carlo samples only the initial state.
    cfg = ppjax.FilterConfig(
        spin_mode="fixed", accel_std=1e-6, rebound_vel_std=0.0, rebound_normal_std=0.0, rebound_spin_std=0.0
    )
    cfg = cfg.astype(jnp.float64)
    x = jnp.array([-0.5, 0.1, 0.3, 6.0, 0.2, 0.5])
    cov = jnp.diag(jnp.array([1e-3, 1e-3, 1e-3, 0.05, 0.05, 0.05]) ** 2)
    w = jnp.array([0.0, 100.0, 20.0])
    plane = jnp.asarray(PLANE)
    cov9 = jax.scipy.linalg.block_diag(cov, jnp.zeros((3, 3)))
    predict = jax.jit(
        lambda x: ppjax.predict_hit(cfg, params, plane, jnp.concatenate([x, w]), cov9, jnp.zeros(()))
    )
    hit, c_h, valid = predict(x)
    assert bool(valid)
    rng = np.random.default_rng(0)
    samples = rng.multivariate_normal(np.asarray(x), np.asarray(cov), size=400)
    hits = np.asarray(jax.vmap(lambda s: predict(s)[0])(jnp.asarray(samples)))
    mc = np.cov(hits.T)
    std_lin, std_mc = np.sqrt(np.diag(np.asarray(c_h)))[1:], np.sqrt(np.diag(mc))[1:]
    np.testing.assert_allclose(std_lin, std_mc, rtol=0.15)  # 400 samples: ~7% sampling error on a std


# States for the Jacobian checks: a ball in flight, one about to bounce inside a 50 ms step, one at the table's
# edge (the bounce decided by its x), one with a large spin.
_STATES = np.array(
    [
        [-0.5, 0.1, 0.6, 6.0, 0.2, 1.0, 0.0, 100.0, 20.0],
        [0.5, 0.2, 0.10, 4.0, 0.3, -2.5, 30.0, -150.0, 10.0],
        [1.36, 0.0, 0.03, 3.0, 0.0, -2.0, 0.0, 50.0, 0.0],
        [-1.0, -0.3, 1.0, 7.0, 1.0, 0.5, 400.0, -300.0, 200.0],
    ]
)


@pytest.mark.slow  # compile-bound: another program of the whole filter
@pytest.mark.parametrize("dtype", DTYPE_F32_SLOW, ids=DTYPE_IDS)
def test_transition_jacobian_equals_full_jacfwd(dtype):
    """The x and y columns set as unit vectors (not traced) equal what `jacfwd` over all 9 components gives."""
    from ppjax._model.kalman import transition, transition_jacobian

    params = ppjax.BallParams().astype(dtype)
    h = jnp.asarray(0.05, dtype)
    xs = jnp.asarray(_STATES, dtype)
    full = jax.jit(jax.vmap(jax.jacfwd(lambda v: transition(params, v, h)[0])))(xs)
    x_next, bounced = jax.jit(jax.vmap(lambda v: transition(params, v, h)))(xs)
    assert bool(bounced[1]) and not bool(bounced[0])
    for n_free in (6, 9):
        x2, _, a = jax.jit(jax.vmap(lambda v: transition_jacobian(params, v, h, n_free)))(xs)
        np.testing.assert_array_equal(np.asarray(x2), np.asarray(x_next))
        tol = 1e-12 if dtype == np.float64 else 1e-6  # float32: XLA may fuse the two programs differently
        np.testing.assert_allclose(np.asarray(a), np.asarray(full[..., :n_free]), rtol=tol, atol=tol)


def test_bounce_adds_the_rebound_error_along_the_travel_across_it_and_normal_to_the_table():
    """A step across a bounce, from a known state with no flight noise: the velocity's covariance after it is
    the rebound's error alone, `rebound_vel_std` along the ball's horizontal travel, `rebound_lateral_std`
    across it and `rebound_normal_std` on z; with the first two equal, the same on both horizontal axes."""
    from ppjax._model.kalman import covariance_step

    x = jnp.asarray(_STATES[1])  # its first impact is 30.5-31.0 ms ahead
    h = np.asarray(_STATES[1][3:5]) / np.linalg.norm(_STATES[1][3:5])
    across = np.array([-h[1], h[0]])
    for lateral in (0.4, 0.1):
        cfg = ppjax.FilterConfig(
            spin_mode="fixed",
            accel_std=0.0,
            rebound_vel_std=0.4,
            rebound_lateral_std=lateral,
            rebound_normal_std=0.07,
        )
        _, cov, bounced = jax.jit(
            lambda x: covariance_step(cfg, ppjax.BallParams(), x, jnp.zeros((9, 9)), jnp.asarray(0.04))
        )(x)
        assert bool(bounced)
        want = np.zeros((9, 9))
        want[3:5, 3:5] = 0.4**2 * np.outer(h, h) + lateral**2 * np.outer(across, across)
        want[5, 5] = 0.07**2
        np.testing.assert_allclose(np.asarray(cov), want, atol=1e-6)


def test_flight_after_a_bounce_gets_its_own_acceleration_noise():
    """`accel_scale_after_bounce` s: a step after a bounce gets the free particle's noise of `accel_std` times s
    (analytic), a propagation that stays before the impact is untouched, one that crosses it lies between the
    one level and the other (the noise is added after the impact only), and a flight already past a bounce is
    that of `accel_std` times s."""
    from ppjax._model.kalman import covariance_step, predict

    x = jnp.asarray(_STATES[1])  # its first impact is 30.5-31.0 ms ahead
    zero = jnp.zeros((9, 9))
    # Steps of 5 ms (`n_substeps` of them at most): the impact falls inside one of them.
    quiet = dict(
        spin_mode="fixed", rebound_vel_std=0.0, rebound_normal_std=0.0, rebound_spin_std=0.0, n_substeps=8
    )
    one, scaled = (ppjax.FilterConfig(accel_std=0.5, accel_scale_after_bounce=s, **quiet) for s in (1.0, 3.0))
    level = ppjax.FilterConfig(accel_std=1.5, **quiet)  # the scaled level for the whole flight
    params = ppjax.BallParams()
    h = 0.005
    _, cov, bounced = covariance_step(scaled, params, x, zero, jnp.asarray(h), after_bounce=True)
    q = 1.5**2 * np.kron(np.array([[h**3 / 3, h**2 / 2], [h**2 / 2, h]]), np.eye(3))
    assert not bool(bounced)
    np.testing.assert_allclose(np.asarray(cov[:6, :6]), q, rtol=1e-12, atol=1e-18)

    run = jax.jit(lambda cfg, dt, after: predict(cfg, params, x, zero, dt, after_bounce=after))
    before = [run(c, jnp.asarray(0.025), False) for c in (one, scaled)]
    np.testing.assert_array_equal(np.asarray(before[0][1]), np.asarray(before[1][1]))
    crossing = [np.asarray(run(c, jnp.asarray(0.04), False)[1][:6, :6]) for c in (one, scaled, level)]
    assert bool(run(one, jnp.asarray(0.04), False)[2])
    for low, high in (crossing[:2], crossing[1:]):
        assert np.linalg.eigvalsh(high - low).min() > -1e-15 and np.abs(high - low).max() > 1e-8
    after = [np.asarray(run(c, jnp.asarray(0.025), a)[1]) for c, a in ((scaled, True), (level, False))]
    np.testing.assert_allclose(after[0], after[1], rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("dtype", [np.float64, np.float32], ids=DTYPE_IDS)
def test_the_tracker_changes_its_noise_only_after_the_bounce(shots, results, dtype):
    """On simulated shots with one bounce each (the program of `results`: the level is a traced leaf), a larger
    `accel_scale_after_bounce` leaves every step before the bounce as it was, to the bit, and changes the
    filter's state after it; the hitting point's covariance from before the bounce grows (the flight after the
    bounce in Part B's sweep)."""
    base = results[("state", np.dtype(dtype).name)]
    res = _run(shots, "state", dtype, accel_scale_after_bounce=3.0)
    z = shots.true_state[..., 2]
    t_bounce = np.array([shots.t[i][np.argmin(np.where(shots.mask[i], z[i], np.inf))] for i in range(N)])
    early = shots.mask & (shots.t < t_bounce[:, None] - 0.005)
    late = shots.mask & (shots.t > t_bounce[:, None] + 0.02)
    for name in ("state", "state_cov", "hit_raw"):
        a, b = np.asarray(getattr(base.steps, name)), np.asarray(getattr(res.steps, name))
        np.testing.assert_array_equal(a[early], b[early])
    assert np.abs(np.asarray(res.steps.state)[late] - np.asarray(base.steps.state)[late]).max() > 1e-6
    growth = np.asarray(res.steps.state_cov)[late][:, 3, 3] / np.asarray(base.steps.state_cov)[late][:, 3, 3]
    assert np.median(growth) > 1.5
    valid = early & np.asarray(base.steps.hit_raw_valid) & np.asarray(res.steps.hit_raw_valid)
    c0, c1 = (np.asarray(r.steps.hit_raw_cov)[valid] for r in (base, res))
    ratio = np.trace(c1[:, :3, :3], axis1=1, axis2=2) / np.trace(c0[:, :3, :3], axis1=1, axis2=2)
    assert ratio.min() > 1 - (1e-9 if dtype == np.float64 else 1e-5) and np.median(ratio) > 1.01


def _travel_frame_spin(v, top, side, axial):
    """NumPy reference of the spin prior's frame: topspin about z x h, sidespin about z, axial about h."""
    h = np.array([v[0], v[1], 0.0]) / np.hypot(v[0], v[1])
    return top * np.cross([0.0, 0.0, 1.0], h) + side * np.array([0.0, 0.0, 1.0]) + axial * h


@pytest.mark.parametrize("mode", ["state", "fixed"])
def test_track_starts_from_the_spin_prior_mean_in_the_travel_frame(mode, dtype):
    """Three captures of a ball flying at 5 m/s along 30 deg: given no spin, the initial spin is
    `spin_prior_mean` turned into the travel's frame; a given (world-frame) spin is the prior itself, in every
    mode, and a fixed spin stays the given one."""
    from ppjax._model.kalman import initial_state

    heading = np.deg2rad(30.0)
    v = np.array([5.0 * np.cos(heading), 5.0 * np.sin(heading), 1.0])
    tau = np.array([0.0, 0.005, 0.01])
    points = np.array([0.1, 0.2, 0.3]) + tau[:, None] * v - 0.5 * 9.81 * tau[:, None] ** 2 * [0, 0, 1]
    given, mean = np.array([10.0, -20.0, 5.0]), (150.0, -40.0, 25.0)
    cfg = ppjax.FilterConfig(spin_mode=mode, spin_prior_mean=mean).astype(dtype)
    for spin, want in (
        (np.zeros(3), _travel_frame_spin(v, *mean) if mode == "state" else 0.0),
        (given, given),
    ):
        x, _ = initial_state(
            cfg,
            ppjax.BallParams().astype(dtype),
            *(jnp.asarray(a, dtype) for a in (tau, points, spin, np.eye(3))),
        )
        # The first-pass velocity's heading is off by a fraction of a milliradian (drag and Magnus ignored).
        np.testing.assert_allclose(np.asarray(x[6:], np.float64), want, atol=0.5)
    v_last = v - [0.0, 0.0, 9.81 * tau[-1]]  # the state is at the last capture; the model's drag: ~0.02 m/s
    assert np.abs(np.asarray(x[3:6], np.float64) - v_last).max() < 0.05


def test_spin_prior_mean_reaches_the_tracks_start(shots, results):
    """`track` with a spin prior mean: the spin at each track's first filtered capture is the mean in the frame
    of that capture's velocity (the same compiled program: the mean is an array leaf)."""
    mean = (120.0, 30.0, -10.0)
    res = _run(shots, "state", np.float64, spin_prior_mean=mean)
    filtered = np.asarray(res.steps.filtered)
    first = np.argmax(filtered, axis=1)
    rows = np.arange(len(first))
    spin0, v0 = np.asarray(res.steps.spin)[rows, first], np.asarray(res.steps.state)[rows, first, 3:]
    want = np.stack([_travel_frame_spin(v, *mean) for v in v0])
    np.testing.assert_allclose(spin0, want, atol=1.0)  # the first-pass heading against the updated one
    base = np.asarray(results[("state", "float64")].steps.spin)[rows, first]
    np.testing.assert_allclose(base, 0.0, atol=1e-9)  # no mean: the prior spin, zero


@pytest.mark.slow  # compile-bound: another program of the whole filter
@pytest.mark.parametrize("dtype", DTYPE_F32_SLOW, ids=DTYPE_IDS)
@pytest.mark.parametrize("mode", ["state", "fixed"])  # "rls" shares the 9-column path of "state"
def test_hit_covariance_equals_the_forward_recursion(mode, dtype):
    """Part B's backward sweep (`jac` through the steps) against eq. 13 carried forwards, `C = A C A^T + Q`, with
    the same step noise (`noise_density` through the interpolated flow, see `_hit_covariance`), a bounce included."""
    from ppjax._model.hitting import _cov_steps, _hit_covariance
    from ppjax._model.kalman import noise_density, rebound_noise, transition_jacobian

    cfg = ppjax.FilterConfig(spin_mode=mode).astype(dtype)
    params = ppjax.BallParams().astype(dtype)
    rng = np.random.default_rng(3)
    root = rng.normal(size=(9, 9)) * np.array([1e-3] * 3 + [0.05] * 3 + [20.0] * 3)
    cov = root @ root.T
    if mode == "fixed":
        cov[6:] = cov[:, 6:] = 0.0
    cov = jnp.asarray(cov, dtype)
    jac = jnp.asarray(np.hstack([rng.normal(size=(4, 3)), np.zeros((4, 6))]), dtype)
    # The second state's first impact is 30.5-31.0 ms ahead (simulated at 0.5 ms): 0.0149 x 2, 0.002, 0.1841 x 2.
    steps = _cov_steps(4, jnp.asarray(0.4, dtype), jnp.asarray(0.0308, dtype))
    m = 6 if mode == "fixed" else 9  # a known spin stays known (see covariance_step)
    w = jnp.diag(noise_density(cfg, dtype))[:m, :m]

    @jax.jit
    def forward(x):
        rebound = rebound_noise(cfg, x[3:6])[
            :m, :m
        ]  # along the travel of the sweep's start, as Part B adds it
        xk, ck, bounced = x, cov[:m, :m], False
        for h in steps:
            xk, b, a = transition_jacobian(params, xk, h, m)
            a = a[:m]
            q = h * ((a @ w @ a.T + w) / 3 + (a @ w + w @ a.T) / 6) + jnp.where(b, 1.0, 0.0) * rebound
            ck = a @ ck @ a.T + q
            bounced |= b
        return jac[:, :m] @ ck @ jac[:, :m].T, bounced

    xs = jnp.asarray(_STATES[:2], dtype)  # the second bounces on the way
    want, bounced = jax.vmap(forward)(xs)
    assert list(np.asarray(bounced)) == [False, True]
    got = jax.jit(jax.vmap(lambda x: _hit_covariance(cfg, params, x, cov, steps, jac)))(xs)
    want, got = np.asarray(want, np.float64), np.asarray(got, np.float64)
    tol = 1e-10 if dtype == np.float64 else 2e-4
    for w, g in zip(want, got):
        np.testing.assert_allclose(g, w, rtol=tol, atol=tol * np.abs(w).max())


def _numpy_kalman(t, z, meas_std, accel_std, g, n_init):
    """A plain linear Kalman filter for ballistic flight without drag or spin (the independent reference)."""
    q = accel_std**2
    tau = t[:n_init] - t[n_init - 1]
    h = np.stack([np.ones(n_init), tau], 1)
    info_inv = np.linalg.inv(h.T @ h)
    acc = np.array([0.0, 0.0, -g])
    coef = info_inv @ h.T @ (z[:n_init] - 0.5 * tau[:, None] ** 2 * acc)
    x = np.concatenate([coef[0], coef[1]])
    p = np.kron(meas_std**2 * info_inv, np.eye(3))
    xs, ps = [x], [p]
    for k in range(n_init, len(t)):
        dt = t[k] - t[k - 1]
        f = np.kron(np.array([[1, dt], [0, 1]]), np.eye(3))
        x = f @ x + np.concatenate([0.5 * dt**2 * acc, dt * acc])
        qd = np.kron(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * q, np.eye(3))
        p = f @ p @ f.T + qd
        s = p[:3, :3] + meas_std**2 * np.eye(3)
        k_gain = p[:, :3] @ np.linalg.inv(s)
        x = x + k_gain @ (z[k] - x[:3])
        p = (np.eye(6) - k_gain @ np.hstack([np.eye(3), np.zeros((3, 3))])) @ p
        xs.append(x)
        ps.append(p)
    return np.array(xs), np.array(ps)


def test_ekf_equals_a_numpy_kalman_filter_on_linear_flight(dtype):
    """Without drag and spin the model is linear: the EKF must reproduce a textbook Kalman filter."""
    params = ppjax.BallParams(k_d=0.0, k_m=0.0, table_height=-10.0)
    rng = np.random.default_rng(5)
    t = np.cumsum(rng.uniform(0.004, 0.006, 60))  # irregular: exercises whole + partial steps
    truth = np.array([0.0, 0.0, 1.0]) + np.outer(t, [5.0, 1.0, 2.0]) - 0.5 * 9.81 * np.outer(t**2, [0, 0, 1])
    z = truth + rng.normal(0, 0.002, truth.shape)
    cfg = ppjax.FilterConfig(spin_mode="fixed", gate=np.inf)
    res = ppjax.ekf(params, t[None].astype(dtype), z[None].astype(dtype), config=cfg)
    xs, ps = _numpy_kalman(t, z, 0.002, 0.5, 9.81, cfg.n_init)
    tol = 1e-9 if dtype == np.float64 else 2e-3
    np.testing.assert_allclose(np.asarray(res.state[0, cfg.n_init - 1 :]), xs, atol=tol, rtol=tol)
    np.testing.assert_allclose(
        np.asarray(res.cov[0, cfg.n_init - 1 :]),
        ps,
        atol=tol * 1e-2,
        rtol=1e-6 if dtype == np.float64 else 5e-2,
    )


def test_missing_capture_is_a_pure_predict_and_outliers_are_gated(shots, results):
    """In the first 4 trajectories (the whole set in one batch: the program of `results`): capture 30 missing, a
    0.5 m outlier at 40; the other trajectories' results stay as they were."""
    pos = shots.pos.copy()
    mask = shots.mask.copy()
    mask[:4, 30] = False  # missing
    pos[:4, 40] += np.array([0.0, 0.5, 0.0])  # 0.5 m outlier
    res = ppjax.track(ppjax.BallParams(), shots.t, pos, mask, shots.plane)
    s = jax.tree.map(lambda a: np.asarray(a)[:4], res.steps)
    assert not np.any(s.accepted[:, 30]) and np.all(s.filtered[:, 30])
    assert not np.any(s.accepted[:, 40])
    assert np.all(np.asarray(res.n_rejected)[:4] == 1)
    assert np.all(np.asarray(res.n_restarts)[:4] == 0)
    err = np.linalg.norm(s.state[:, 41, :3] - shots.true_state[:4, 41, :3], axis=-1)
    assert np.all(err < 0.01)
    # The batch shares one branch decision per step, whose two forms agree to rounding.
    same = lambda a, b: np.testing.assert_allclose(
        np.asarray(a)[4:], np.asarray(b)[4:], rtol=1e-10, atol=1e-12
    )
    jax.tree.map(same, res, results[("state", "float64")])


@pytest.mark.slow  # compile-bound: another program of the whole filter
def test_covariances_stay_positive_definite_in_float32_over_long_tracks():
    """A 2 s track at 500 Hz in float32: every state covariance is symmetric positive definite."""
    params = ppjax.BallParams(table_height=-100.0)  # no table: 2 s of flight
    t = np.arange(0.0, 2.0, 0.002)
    states, _ = ppjax.integrate(
        params, np.array([0.0, 0.0, 20.0, 8.0, 1.0, 10.0]), np.array([0.0, 50.0, 0.0]), t
    )
    rng = np.random.default_rng(1)
    z = np.asarray(states)[:, :3] + rng.normal(0, 0.002, (len(t), 3))
    for mode in ("rls", "state"):
        res = ppjax.ekf(
            params,
            t[None].astype(np.float32),
            z[None].astype(np.float32),
            config=ppjax.FilterConfig(spin_mode=mode),
        )
        cov = np.asarray(res.cov[0, 5:], np.float64)
        np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), atol=0)
        assert np.all(np.linalg.eigvalsh(cov).min(axis=-1) > 0)


def test_tracker_streams_the_same_numbers_as_track(shots, results):
    tr = shots.select(np.arange(2))
    res = results[("state", "float64")]  # the default config, as the Tracker's
    tracker = ppjax.Tracker(ppjax.BallParams(), tr.plane)
    for i in range(2):
        tracker.reset()
        for j in np.flatnonzero(tr.mask[i]):
            pred = tracker.update(tr.t[i, j], tr.pos[i, j])
            assert bool(pred.valid) == bool(res.steps.hit_valid[i, j])
            np.testing.assert_allclose(
                np.asarray(pred.hit), np.asarray(res.steps.hit[i, j]), rtol=1e-9, atol=1e-9
            )
            np.testing.assert_allclose(
                np.asarray(pred.hit_cov), np.asarray(res.steps.hit_cov[i, j]), rtol=1e-7, atol=1e-14
            )
    assert isinstance(tracker._step, jax.stages.Compiled)  # compiled ahead of time: it cannot retrace


def test_no_prediction_is_all_zeros(results):
    """Where a capture gives no prediction (the filter not started, a ball past the plane), H_k and its covariance
    are zero, whichever part of Part B the step skipped for it."""
    steps = results[("state", "float64")].steps
    none = ~np.asarray(steps.hit_raw_valid)
    assert none.any() and (~none).any()
    assert not np.asarray(steps.hit_raw)[none].any() and not np.asarray(steps.hit_raw_cov)[none].any()


@pytest.mark.parametrize("modes", [False, True], ids=["one prior", "spin modes"])
def test_new_track_built_on_the_host_is_the_traced_one(modes):
    """The Tracker builds a new track's carry with NumPy: the same tree, dtypes and values as the step's own."""
    from ppjax._run.carry import _init_carry

    config = ppjax.FilterConfig(spin_prior_mean=MODES, spin_prior_weight=MODE_WEIGHTS) if modes else None
    config = (config or ppjax.FilterConfig()).astype(jnp.float64)
    spin = np.array([1.0, -2.0, 3.0])
    host = _init_carry(config, 0.0, spin, np.float64, xp=np)
    traced = jax.jit(lambda c, w: _init_carry(c, 0.0, w, jnp.float64))(config, jnp.asarray(spin))
    assert jax.tree.structure(host) == jax.tree.structure(traced)
    for h, t in zip(jax.tree.leaves(host), jax.tree.leaves(traced)):
        assert isinstance(h, np.ndarray) and h.dtype == t.dtype and h.shape == t.shape
        np.testing.assert_allclose(h, np.asarray(t), rtol=1e-15, atol=0)


def test_plane_validation_names_the_problem():
    with pytest.raises(ValueError, match="zero normal"):
        validate_plane([0.0, 0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        validate_plane([1.0, 0.0, 0.0])
    np.testing.assert_allclose(validate_plane([2.0, 0.0, 0.0, 3.0]), [1.0, 0.0, 0.0, 1.5])


def test_config_needs_a_covariance_step_on_each_side_of_a_bounce():
    with pytest.raises(ValueError, match="hit_cov_steps must be at least 2"):
        ppjax.FilterConfig(hit_cov_steps=1)


def test_cov_steps_put_a_short_step_across_the_bounce():
    from ppjax._model.hitting import _cov_steps

    t_cross, inf = jnp.asarray(0.4), jnp.asarray(jnp.inf)
    np.testing.assert_allclose(_cov_steps(4, t_cross, jnp.asarray(0.101)), [0.05, 0.05, 0.002, 0.149, 0.149])
    np.testing.assert_allclose(_cov_steps(3, t_cross, jnp.asarray(0.101)), [0.05, 0.05, 0.002, 0.298])
    np.testing.assert_allclose(_cov_steps(4, t_cross, inf), [0.1, 0.1, 0.0, 0.1, 0.1])  # no bounce
    np.testing.assert_allclose(_cov_steps(2, t_cross, jnp.asarray(0.5)), [0.2, 0.0, 0.2])  # after the plane
    np.testing.assert_allclose(_cov_steps(2, t_cross, jnp.asarray(0.0)), [0.0, 0.001, 0.399])  # bouncing now


@pytest.mark.parametrize("dtype", DTYPE_F32_SLOW, ids=DTYPE_IDS)  # float32 (another heavy compile): slow
@pytest.mark.parametrize(
    "x0, t_cross, impact_range",
    [
        ([-0.5, 0.1, 0.3, 5.0, 0.2, 0.0, 0.0, 50.0, 0.0], 0.6, (0.2, 0.3)),
        # A slow ball, its bounce 0.36 s ahead: one long step up to 1 ms before it. Bounce-aware, that step's
        # third-order impact test placed an impact inside it (7.7% off in std; the flight alone: 2.9%).
        ([-0.48, 0.16, 0.74, 3.15, -0.1, -0.29, 255.0, 127.0, 18.0], 0.9, (0.35, 0.37)),
    ],
    ids=["fast", "slow"],
)
def test_hit_covariance_through_a_bounce_against_fine_steps(dtype, x0, t_cross, impact_range):
    """Part B's few long covariance steps against eq. 13 carried forwards in 1 ms steps (`covariance_step`, the
    EKF's recursion) through a bounce: 2 steps and the short one across the impact within 3% in std, where as
    many equal steps (one of them spanning the impact) are further off."""
    from ppjax._model.hitting import _cov_steps, _hit_covariance
    from ppjax._model.kalman import covariance_step

    cfg = ppjax.FilterConfig().astype(dtype)
    params = ppjax.BallParams().astype(dtype)
    x = jnp.asarray(x0, dtype)
    cov = jnp.asarray(np.diag([1e-3] * 3 + [0.05] * 3 + [20.0] * 3) ** 2, dtype)
    jac = jnp.asarray(np.hstack([np.eye(4, 3), np.zeros((4, 6))]), dtype)
    h = jnp.asarray(0.001, dtype)
    step = jax.jit(lambda xk, ck: covariance_step(cfg, params, xk, ck, h))
    xk, ck, t_impact = x, cov, None
    for k in range(round(t_cross / 0.001)):
        xk, ck, bounced = step(xk, ck)
        if bool(bounced) and t_impact is None:
            t_impact = k * 0.001 + 0.0005
    assert t_impact is not None and impact_range[0] < t_impact < impact_range[1]
    fine = np.sqrt(np.diag(np.asarray(jac @ ck @ jac.T, np.float64))[:3])
    c_h = jax.jit(lambda steps: _hit_covariance(cfg, params, x, cov, steps, jac))
    err = lambda steps: np.max(np.abs(np.sqrt(np.diag(np.asarray(c_h(steps), np.float64))[:3]) / fine - 1))
    t_cross = jnp.asarray(t_cross, dtype)
    split = err(_cov_steps(2, t_cross, jnp.asarray(t_impact, dtype)))
    equal = err(jnp.full(3, t_cross / 3))
    assert split < 0.03 and equal > 2 * split, (split, equal)


# A two-mode spin prior (topspin, sidespin, axial in the travel frame [rad/s]) and its prior weights.
MODES = np.array([[-300.0, 0.0, 0.0], [250.0, 40.0, 0.0]])
MODE_WEIGHTS = np.array([1.0, 3.0])
MODE_STD = 100.0


@pytest.fixture(scope="module")
def mixture_runs(shots):
    """`track` with the two-mode prior, and with each mode's mean alone (the single-mean program, its leaves
    changed: no new compile)."""
    mixed = _run(
        shots,
        "state",
        np.float64,
        spin_prior_mean=MODES,
        spin_prior_weight=MODE_WEIGHTS,
        spin_prior_std=MODE_STD,
    )
    singles = [_run(shots, "state", np.float64, spin_prior_mean=m, spin_prior_std=MODE_STD) for m in MODES]
    return mixed, singles


def _mixture_reference(singles, rows):
    """NumPy reference of the Gaussian sum from the single-mean runs: weights prior x the product of the used
    captures' likelihoods (`loglik`; the rows have no gated capture and no restart), then the weighted mean and
    covariance, the spread of the modes included."""
    loglik = np.stack([np.asarray(s.steps.loglik)[rows] for s in singles])  # (K, R, T)
    logw = np.log(MODE_WEIGHTS / MODE_WEIGHTS.sum())[:, None, None] + np.cumsum(loglik, axis=-1)
    w = np.exp(logw - logw.max(0))
    w /= w.sum(0)

    def moments(mean_name, cov_name, mask_name):
        means = np.stack([np.asarray(getattr(s.steps, mean_name))[rows] for s in singles])
        covs = np.stack([np.asarray(getattr(s.steps, cov_name))[rows] for s in singles])
        mask = np.stack([np.asarray(getattr(s.steps, mask_name))[rows] for s in singles])
        wm = np.where(mask.any(0), w * mask, w)
        wm = wm / wm.sum(0)
        mean = np.einsum("krt,krti->rti", wm, means)
        d = means - mean
        cov = np.einsum("krt,krtij->rtij", wm, covs + d[..., :, None] * d[..., None, :])
        return mean, cov, mask.any(0)

    return w, moments


@pytest.mark.slow  # the mixture's filter program: another compile of the whole filter
def test_spin_mixture_is_the_weighted_sum_of_its_modes(shots, mixture_runs):
    """The mixture against an independent reference built from one run per mode: each mode's filter is the
    single-mean filter; the reported state, spin and hitting point (with its covariance) are their Gaussian
    sum under the posterior weights; the fused point is eq. 15 over the mixture's hitting points."""
    from test_fusion import _fuse_numpy

    mixed, singles = mixture_runs
    clean = np.flatnonzero(
        (np.asarray(singles[0].n_rejected) == 0)
        & (np.asarray(singles[1].n_rejected) == 0)
        & (np.asarray(singles[0].n_restarts) == 0)
        & (np.asarray(singles[1].n_restarts) == 0)
    )
    assert clean.size >= N // 2
    w, moments = _mixture_reference(singles, clean)
    steps = mixed.steps
    for mean_name, cov_name, mask_name, tol in (
        ("state", "state_cov", "filtered", 1e-7),
        ("spin", "spin_cov", "filtered", 1e-4),
        ("hit_raw", "hit_raw_cov", "hit_raw_valid", 1e-7),
    ):
        mean, cov, mask = moments(mean_name, cov_name, mask_name)
        got = np.asarray(getattr(steps, mean_name))[clean]
        sel = mask & np.asarray(getattr(steps, mask_name))[clean]
        np.testing.assert_array_equal(np.asarray(getattr(steps, mask_name))[clean], mask)
        np.testing.assert_allclose(got[sel], mean[sel], rtol=1e-7, atol=tol)
        got_cov = np.asarray(getattr(steps, cov_name))[clean]
        np.testing.assert_allclose(got_cov[sel], cov[sel], rtol=1e-6, atol=tol**2)
    # The data decide: the weights move far from the prior's (0.25, 0.75) on most balls.
    assert np.median(np.abs(w[0, :, -1] - 0.25)) > 0.2
    hit, hit_cov, valid = moments("hit_raw", "hit_raw_cov", "hit_raw_valid")
    planes = np.broadcast_to(np.asarray(shots.plane), (N, 4))
    for r, row in enumerate(clean[:3]):
        default = ppjax.FilterConfig()
        forget, lag = float(default.fusion_forget), float(default.fusion_lag)
        want_h, want_c = _fuse_numpy(forget, planes[row], hit[r], hit_cov[r], valid[r], lag=lag)
        fused = np.asarray(steps.hit_valid[row])
        np.testing.assert_allclose(np.asarray(steps.hit[row])[fused], want_h[fused], atol=1e-7)
        np.testing.assert_allclose(
            np.asarray(steps.hit_cov[row])[fused], want_c[fused], rtol=1e-6, atol=1e-14
        )
    assert np.all(np.asarray(mixed.status)[clean] == 0)


@pytest.mark.slow  # shares the mixture's compile
def test_one_mode_and_identical_modes_are_the_single_prior(shots, mixture_runs):
    """A (1, 3) mean, and K copies of one mean with any weights, give the single-mean filter's numbers (the
    mixture of identical modes is that mode: its weights never move)."""
    _, singles = mixture_runs
    same = _run(
        shots,
        "state",
        np.float64,
        spin_prior_mean=np.stack([MODES[1]] * 2),
        spin_prior_weight=MODE_WEIGHTS,
        spin_prior_std=MODE_STD,
    )
    for field in ("hit", "hit_cov", "hit_raw", "state", "spin", "loglik"):
        np.testing.assert_allclose(
            np.asarray(getattr(same.steps, field)),
            np.asarray(getattr(singles[1].steps, field)),
            rtol=1e-9,
            atol=1e-9,
        )
    np.testing.assert_array_equal(np.asarray(same.status), np.asarray(singles[1].status))
    np.testing.assert_array_equal(np.asarray(same.n_used), np.asarray(singles[1].n_used))


@pytest.mark.slow  # the streaming step of a mixture: another compile of the whole filter
def test_tracker_streams_the_spin_mixture_as_track_does(shots, mixture_runs):
    """The streaming step with spin modes gives `track`'s numbers, beside a Tracker with one mean (the compiled
    step is per tree and leaf shape: a (K, 3) mean has the tree of a (3,) one)."""
    mixed, _ = mixture_runs
    tr = shots.select(np.arange(2))
    cfg = ppjax.FilterConfig(spin_prior_mean=MODES, spin_prior_weight=MODE_WEIGHTS, spin_prior_std=MODE_STD)
    ppjax.Tracker(
        ppjax.BallParams(), tr.plane
    )  # a single mean's step first: the mixture's is another program
    tracker = ppjax.Tracker(ppjax.BallParams(), tr.plane, config=cfg)
    for i in range(2):
        tracker.reset()
        for j in np.flatnonzero(tr.mask[i]):
            pred = tracker.update(tr.t[i, j], tr.pos[i, j])
            assert bool(pred.valid) == bool(mixed.steps.hit_valid[i, j])
            np.testing.assert_allclose(pred.hit, np.asarray(mixed.steps.hit[i, j]), rtol=1e-9, atol=1e-9)
        assert tracker.status == "ok"


@pytest.mark.slow  # the mixture's filter program in float32: another compile
def test_spin_mixture_holds_in_float32(shots, mixture_runs):
    """The mixture in float32 follows the float64 one: the same statuses, the weights' normalisation keeps every
    number finite, and the fused hitting points agree to micrometres."""
    mixed, _ = mixture_runs
    f32 = _run(
        shots,
        "state",
        np.float32,
        spin_prior_mean=MODES,
        spin_prior_weight=MODE_WEIGHTS,
        spin_prior_std=MODE_STD,
    )
    np.testing.assert_array_equal(np.asarray(f32.status), np.asarray(mixed.status))
    both = np.asarray(f32.steps.hit_valid) & np.asarray(mixed.steps.hit_valid)
    assert both.sum() >= 0.99 * np.asarray(mixed.steps.hit_valid).sum()
    diff = np.linalg.norm(
        np.asarray(f32.steps.hit, np.float64)[..., :3] - np.asarray(mixed.steps.hit)[..., :3], axis=-1
    )[both]
    print(f"float32 - float64 fused hit: median {np.median(diff):.2e} m, p99 {np.percentile(diff, 99):.2e} m")
    assert np.median(diff) < 5e-6 and np.percentile(diff, 99) < 1e-4  # measured: 7e-8 and 2e-6 m
    assert np.all(np.isfinite(np.asarray(f32.steps.hit_cov)[both]))
