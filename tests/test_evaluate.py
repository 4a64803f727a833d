"""Evaluation metrics against hand-computed references, and `ppjax evaluate` end to end on a tiny synthetic
set."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import ppjax
from ppjax._data import truth as _truth
from ppjax._eval import baselines as _baselines
from ppjax._eval import evaluate as _evaluate
from ppjax._eval import metrics as _metrics
from ppjax._eval import report as _report

# ------------------------------------------------------------------------------------------------------------
# Chi-square band and NEES


@pytest.mark.parametrize(
    "p, dof, want",
    [
        (0.975, 3, 9.348403604),
        (0.025, 3, 0.215795283),
        (0.975, 6, 14.449375335),
        (0.025, 6, 1.237344246),
        (0.95, 1, 3.841458821),
        (0.5, 2, 2 * math.log(2)),
    ],
)
def test_chi2_quantile(p, dof, want):
    assert _metrics.chi2_quantile(p, dof) == pytest.approx(want, rel=1e-8)


def test_nees_and_band():
    assert _metrics.nees(np.array([1.0, 2.0]), np.diag([1.0, 4.0])) == pytest.approx(2.0)
    # A singular covariance gives NaN, not an exception.
    assert np.isnan(_metrics.nees(np.array([1.0, 2.0]), np.zeros((2, 2))))
    band = _metrics.nees_band(np.array([0.1, 1.0, 5.0, 20.0, np.nan]), 3)
    assert band["band"] == pytest.approx([0.215795283, 9.348403604])
    assert band["n"] == 4
    assert (band["inside"], band["above"], band["below"]) == (0.5, 0.25, 0.25)
    assert band["mean"] == pytest.approx(26.1 / 4)


def test_hit_nees_in_plane_coordinates():
    # Plane x = 1: the error lies in (y, z, t); the covariance is singular along x (the normal).
    hit = np.array([[[1.0, 0.2, 0.0, 0.51]]])
    truth = np.array([[1.0, 0.0, 0.0, 0.50]])
    cov = np.diag([0.0, 0.01, 0.04, 1e-4])[None, None]
    got = _metrics.hit_nees(hit, cov, truth, np.array([1.0, 0.0, 0.0, 1.0]))
    assert got[0, 0] == pytest.approx(0.2**2 / 0.01 + 0.01**2 / 1e-4)


# ------------------------------------------------------------------------------------------------------------
# Table I, lead-time binning and statistics


def test_table_one_by_hand():
    truth = np.array([[2.0, 0.0, 0.5, 1.0]])
    raw = np.zeros((1, 4, 4))
    raw[0, :, :] = truth
    raw[0, :3, 1] = [1.0, 3.0, 5.0]  # y errors 1, 3, 5 on the valid captures
    raw[0, 3, 1] = 100.0  # invalid: must not count
    raw[0, :3, 3] = 1.0 + np.array([-0.002, 0.0, 0.002])
    fused = np.tile(truth, (1, 4, 1))
    fused[0, :, 1] = 2.0  # a constant error: std 0, RMSE 2
    valid = np.array([[True, True, True, False]])
    use = np.ones((1, 4), bool)
    out = _metrics.table_one(raw, valid, fused, truth, use)
    assert out["n"][0] == 3 and out["ok"][0]
    np.testing.assert_allclose(out["unfiltered"][0], [0.0, math.sqrt(8 / 3), 0.0, math.sqrt(8e-6 / 3)])
    np.testing.assert_allclose(out["fused"][0], 0.0, atol=1e-15)
    np.testing.assert_allclose(out["rmse_fused"][0], [0.0, 2.0, 0.0, 0.0])
    np.testing.assert_allclose(out["rmse_unfiltered"][0, 1], math.sqrt(35 / 3))
    # Fewer than 2 captures: NaN and not ok.
    one = _metrics.table_one(raw, np.array([[True, False, False, False]]), fused, truth, use)
    assert not one["ok"][0] and np.all(np.isnan(one["unfiltered"][0]))


def test_lead_bins():
    lead = np.array([0.05, 0.074, 0.075, 0.0249, 0.525, 0.5249, 0.3, -0.1])
    bins = _metrics.lead_bins(lead)
    got = [np.flatnonzero(b).tolist() for b in bins]
    assert got == [[0], [0], [1], [], [], [9], [5], []]
    assert _metrics.LEAD_TIMES.tolist() == pytest.approx([0.05 * k for k in range(1, 11)])


def test_lead_time_stats_on_common_captures():
    # One trajectory, 5 captures, truth at the origin, t = 1.0.
    truth = np.array([[0.0, 0.0, 0.0, 1.0]])
    lead = np.array([[0.50, 0.10, 0.09, 0.11, 0.05]])
    a = np.zeros((1, 5, 4))
    a[0, :, 1] = [9.0, 1.0, 2.0, 3.0, 0.5]  # |pos error| = |y|
    a[0, :, 3] = 1.0 + np.array([0.0, 0.01, -0.02, 0.03, 0.0])
    b = a.copy()
    b[0, :, 1] *= 10
    va = np.ones((1, 5), bool)
    vb = np.array([[True, True, False, True, True]])  # b has no prediction at capture 2
    out = _metrics.lead_time_stats(lead, np.ones((1, 5), bool), {"a": (a, va), "b": (b, vb)}, truth)
    k = 1  # the 0.10 s bin holds captures 1, 2, 3; common to both: 1 and 3
    assert out["n_captures"][k] == 3 and out["n_common"][k] == 2
    assert out["methods"]["a"]["pos_median"][k] == pytest.approx(2.0)  # median of 1, 3
    assert out["methods"]["b"]["pos_median"][k] == pytest.approx(20.0)
    assert out["methods"]["a"]["pos_p90"][k] == pytest.approx(1.0 + 0.9 * 2.0)
    assert out["methods"]["a"]["time_median"][k] == pytest.approx(0.02)
    assert out["methods"]["a"]["coverage"][k] == 1.0
    assert out["methods"]["b"]["coverage"][k] == pytest.approx(2 / 3)
    assert out["methods"]["a"]["pos_median"][2] is None  # an empty bin
    assert out["n_captures"][0] == 1 and out["n_captures"][9] == 1


# ------------------------------------------------------------------------------------------------------------
# Ground truth, bounces, the plane rule


def _row(t, pos):
    return t[None], pos[None], np.ones((1, t.size), bool)


def test_crossing_from_captures_interpolates():
    t = np.linspace(0.0, 1.0, 11)
    pos = np.stack([t, 0.5 * t, np.ones_like(t)], axis=1)
    hit, after, ok, reason = _truth.crossing_from_captures(*_row(t, pos), np.array([1.0, 0.0, 0.0, 0.55]))
    assert ok[0] and after[0] == 6 and reason[0] == ""
    np.testing.assert_allclose(hit[0], [0.55, 0.275, 1.0, 0.55])
    hit, after, ok, reason = _truth.crossing_from_captures(*_row(t, pos), np.array([1.0, 0.0, 0.0, 5.0]))
    assert not ok[0] and after[0] == -1 and "never reach" in reason[0] and np.all(np.isnan(hit[0]))


def _bounce_row(params, n=40, dt=0.01):
    """A ball along -y, bouncing (V-shaped z) at capture 15 on a table with contact height 0."""
    t = np.arange(n) * dt
    y = 1.0 - 3.0 * t
    z = 0.002 + 2.0 * np.abs(t - t[15])
    return t, np.stack([np.zeros(n), y, z], axis=1)


def test_find_bounce_and_plane_rule():
    params = ppjax.BallParams(table_height=-0.02, table_x=(-0.7625, 0.7625), table_y=(-1.37, 1.37))
    t, pos = _bounce_row(params)
    tt, pp, mm = _row(t, pos)
    assert _truth.find_bounce(params, tt, pp, mm).tolist() == [15]
    plane, ok, reason = _truth.plane_rule(params, tt, pp, mm)
    assert ok[0] and reason[0] == ""
    y_plane = 1.0 - 3.0 * (t[15] + 0.15)
    np.testing.assert_allclose(plane[0], [0.0, -1.0, 0.0, -y_plane], atol=1e-12)  # facing the travel (-y)
    # Too short after the bounce, and no bounce at all.
    plane, ok, reason = _truth.plane_rule(params, tt[:, :25], pp[:, :25], mm[:, :25])
    assert not ok[0] and "end before" in reason[0]
    flat = pos.copy()
    flat[:, 2] = 0.3
    plane, ok, reason = _truth.plane_rule(params, *_row(t, flat))
    assert not ok[0] and "no bounce" in reason[0]


# ------------------------------------------------------------------------------------------------------------
# The polynomial baseline


def _parabola(params, t, p0, v0, plane_x):
    """Exact piecewise parabola: gravity only, one bounce through the spin-free rebound (a1, a2, -e_z)."""
    g = np.array([0.0, 0.0, -float(params.g)])
    contact = float(params.table_height) + float(params.ball_radius)
    # z(t) = contact: 0.5 g t^2 + v0z t + (z0 - contact) = 0, the later root.
    a, b, c = 0.5 * g[2], v0[2], p0[2] - contact
    t_i = (-b - math.sqrt(b * b - 4 * a * c)) / (2 * a)
    p_i = p0 + v0 * t_i + 0.5 * g * t_i**2
    v_i = v0 + g * t_i
    v2 = v_i * np.array([float(params.a1), float(params.a2), -float(params.e_z)])

    def at(tt):
        tt = np.asarray(tt)[..., None]
        pre = p0 + v0 * tt + 0.5 * g * tt**2
        s = tt - t_i
        post = p_i + v2 * s + 0.5 * g * s**2
        return np.where(tt < t_i, pre, post)

    # The plane x = plane_x, crossed after the bounce.
    s = (plane_x - p_i[0]) / v2[0]
    t_hit = t_i + s
    return at(t), np.concatenate([at(t_hit), [t_hit]]), t_i


def test_polynomial_baseline_exact_parabola():
    params = ppjax.BallParams()
    t = np.arange(0.0, 0.9, 0.005)
    p0, v0 = np.array([-1.2, 0.1, 0.3]), np.array([7.0, 0.2, 0.5])
    pos, true_hit, t_i = _parabola(params, t, p0, v0, plane_x=1.67)
    keep = t < true_hit[3]
    t, pos = t[keep], pos[keep]
    plane = np.array([1.0, 0.0, 0.0, 1.67])
    hit, valid = _baselines.polynomial_baseline(params, *_row(t, pos), plane)
    hit, valid = hit[0], valid[0]
    pre = (np.arange(t.size) >= _baselines.POLY_MIN - 1) & (t < t_i)
    assert valid[pre].all()
    np.testing.assert_allclose(hit[pre], np.tile(true_hit, (pre.sum(), 1)), atol=1e-6)  # through the rebound
    k_b = int(np.flatnonzero(t >= t_i)[0])  # the bounce capture is the z minimum: k_b - 1 or k_b
    post = np.arange(t.size) >= k_b + 1 + _baselines.POLY_MIN
    assert valid[post].all()
    np.testing.assert_allclose(hit[post], np.tile(true_hit, (post.sum(), 1)), atol=1e-6)
    assert not valid[: _baselines.POLY_MIN - 1].any()  # too few captures


def test_polynomial_baseline_no_bounce_and_missing_captures():
    # Over no table (far away): a plain parabola, with a dropped capture in the middle.
    params = ppjax.BallParams(table_x=(10.0, 12.0))
    t = np.arange(0.0, 0.4, 0.005)
    g = float(params.g)
    pos = np.stack([3.0 * t, 0.0 * t, 1.0 + 1.0 * t - 0.5 * g * t**2], axis=1)
    mask = np.ones((1, t.size), bool)
    mask[0, 30] = False
    pos_in = pos.copy()
    pos_in[30] = np.nan
    plane = np.array([1.0, 0.0, 0.0, 1.5])
    hit, valid = _baselines.polynomial_baseline(params, t[None], pos_in[None], mask, plane)
    t_hit = 0.5
    want = [1.5, 0.0, 1.0 + t_hit - 0.5 * g * t_hit**2, t_hit]
    sel = valid[0]
    assert sel.sum() == t.size - 1 - (_baselines.POLY_MIN - 1) and not sel[30]
    np.testing.assert_allclose(hit[0, sel], np.tile(want, (sel.sum(), 1)), atol=1e-8)


# ------------------------------------------------------------------------------------------------------------
# Spin error by magnitude, and the chunked runner


def test_spin_errors_bins_and_implausible():
    true = np.array([[50.0, 0, 0], [150.0, 0, 0], [250.0, 0, 0], [1500.0, 0, 0]])
    est = true + np.array([[0, 10.0, 0], [0, 0, 20.0], [30.0, 0, 0], [0, 500.0, 0]])
    vel = np.tile([1.0, 0, 0], (4, 1))  # along x: the x error of the third is unobservable
    out = _metrics.spin_errors(est, true, vel)
    b = {tuple(r["range"]): r for r in out["bins"]}
    assert b[(0.0, 100.0)]["n"] == 1 and b[(0.0, 100.0)]["err_median"] == pytest.approx(10.0)
    assert b[(200.0, 400.0)]["perp_err_median"] == pytest.approx(0.0)
    assert b[(200.0, 400.0)]["err_median"] == pytest.approx(30.0)
    assert out["all"]["n"] == 3 and out["all"]["err_median"] == pytest.approx(20.0)
    assert out["implausible"]["n"] == 1 and out["implausible"]["err_median"] == pytest.approx(500.0)


def test_run_chunks_pads_to_one_shape(monkeypatch):
    import ppjax._run.batch as trk

    shapes = []

    def fake_track(params, t, pos, mask, plane, *, config, spin):
        shapes.append(t.shape)
        steps = SimpleNamespace(hit=np.where(mask[..., None], t[..., None], -1.0))
        return SimpleNamespace(steps=steps, status=mask.any(axis=1).astype(int))

    monkeypatch.setattr(trk, "track_concrete", fake_track)
    n, length = 7, 4
    t = np.arange(n * length, dtype=float).reshape(n, length)
    out = _evaluate.run_chunks(
        None,
        t,
        np.zeros((n, length, 3)),
        np.ones((n, length), bool),
        np.array([1.0, 0, 0, 1]),
        None,
        None,
        lambda res, rows: {
            "hit": np.asarray(res.steps.hit)[: rows.size],
            "status": res.status[: rows.size],
            "rows": rows,
        },
        chunk=3,
    )
    assert shapes == [(3, length)] * 3  # the last chunk (1 row) padded to 3
    np.testing.assert_array_equal(out["rows"], np.arange(n))
    np.testing.assert_array_equal(out["hit"][..., 0], t)
    assert out["status"].tolist() == [1] * n


def test_json_ready_replaces_non_finite():
    got = _report.json_ready(
        {"a": np.float64("nan"), "b": [np.int64(3), np.inf], "c": np.array([1.5, 2.5]), "d": np.bool_(1)}
    )
    assert got == {"a": None, "b": [3, None], "c": [1.5, 2.5], "d": True}
    json.dumps(got, allow_nan=False)


# ------------------------------------------------------------------------------------------------------------
# End to end: `ppjax evaluate` on a tiny synthetic set (one compile per filter configuration)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    from ppjax import simulate
    from ppjax._cli import main

    folder = tmp_path_factory.mktemp("evaluate")
    path = folder / "tiny.npz"
    shipped = Path(__file__).resolve().parents[1] / "data" / "synthetic_200hz.npz"
    # Four shots of the shipped set (no simulation to compile), else four new ones.
    traj = ppjax.load_trajectories(shipped).select(range(4)) if shipped.exists() else simulate(4, seed=3)
    ppjax.save_trajectories(traj, path)
    # A second set of the same shape (no new compile): every input is evaluated on its own.
    ppjax.save_trajectories(traj.select([1, 0, 3, 2]), folder / "again.npz")
    out_json, plots = folder / "out.json", folder / "plots"
    args = ["evaluate", str(path), str(folder / "again.npz"), "--json", str(out_json), "--quiet"]
    args += ["--rows", "2"]
    try:
        import matplotlib  # noqa: F401

        args += ["--plots", str(plots)]
    except ImportError:
        plots = None
    rc = main(args)
    return rc, json.loads(out_json.read_text()), plots


@pytest.mark.slow  # `ppjax evaluate` end to end: every method's filter compiled
def test_cli_evaluate_json(evaluated, capsys):
    rc, out, _ = evaluated
    assert rc == 0
    s, again = out["sets"]
    # The same trajectories in another order give the same set means.
    for key in ("unfiltered", "fused"):
        assert again["table1"]["mean"][key] == pytest.approx(s["table1"]["mean"][key], rel=1e-9)
    used = {r["name"] for r in s["table1"]["rows"]}
    order = [n for n in ("syn001", "syn000", "syn003", "syn002") if n in used]
    assert [r["name"] for r in again["table1"]["rows"]] == order
    assert {
        "table1",
        "lead_time",
        "consistency",
        "spin",
        "trajectories",
        "captures",
        "plane",
        "params",
    } <= set(s)
    assert s["synthetic"] and s["reference"] == "true crossing" and s["plane"]["source"] == "set"
    assert s["trajectories"]["total"] == 4
    assert s["trajectories"]["used"] + len(s["trajectories"]["left_out"]) == 4
    assert len(s["table1"]["rows"]) == s["trajectories"]["used"] >= 3
    row = s["table1"]["rows"][0]
    assert set(row["unfiltered"]) == set(row["fused"]) == {"x", "y", "z", "t"}
    assert set(s["lead_time"]["methods"]) == {"fused", "unfiltered", "polynomial", "ekf_no_spin", "oracle"}
    assert len(s["lead_time"]["lead_times"]) == 10
    assert s["consistency"]["state_nees"]["n"] > 0 and s["consistency"]["state_nees"]["dof"] == 6
    assert s["spin"]["n_trajectories"] == 4
    # The oracle (true spin and coefficients) is at least as good as the tracker close to the plane.
    lt = s["lead_time"]["methods"]
    assert lt["oracle"]["pos_median"][0] <= lt["fused"]["pos_median"][0] + 1e-3
    assert s["captures"]["table1"] <= s["captures"]["before_crossing"] <= s["captures"]["total"]


@pytest.mark.slow  # `ppjax evaluate` end to end: every method's filter compiled
def test_report_names_its_reference_and_prints_positions_in_cm(evaluated):
    _, out, _ = evaluated
    s = out["sets"][0]
    text = _report.format_report(s, rows=0)
    assert "scored against: true crossing" in text and "[cm, ms]" in text and "[mm" not in text
    mean = next(line for line in text.splitlines() if line.strip().startswith("mean "))
    cells = [float(v) for v in mean.split()[1:]]  # x unf, x fus, y unf, ..., t fus
    unf, fus = s["table1"]["mean"]["unfiltered"], s["table1"]["mean"]["fused"]
    assert cells[0] == pytest.approx(100 * unf["x"], abs=1e-3)  # cm
    assert cells[5] == pytest.approx(100 * fus["z"], abs=1e-3)
    assert cells[7] == pytest.approx(1000 * fus["t"], abs=1e-2)  # ms
    # A real set is scored against the crossing interpolated from its captures, and says so.
    real = {**s, "reference": "interpolated crossing", "reference_source": "the captures either side"}
    assert "scored against: interpolated crossing" in _report.format_report(real, rows=0)


def test_hit_panels_leave_out_the_axis_the_plane_is_perpendicular_to():
    from ppjax._eval.plots import hit_panels

    assert hit_panels([1.0, 0.0, 0.0, 1.67]) == [1, 2, 3]  # x is the plane's offset: flat
    assert hit_panels([0.0, -1.0, 0.0, 0.5]) == [0, 2, 3]
    assert hit_panels([0.6, 0.8, 0.0, 1.0]) == [0, 1, 2, 3]  # oblique: no coordinate is constant


@pytest.mark.slow  # `ppjax evaluate` end to end: every method's filter compiled
def test_cli_evaluate_plots(evaluated):
    _, out, plots = evaluated
    if plots is None:
        pytest.skip("matplotlib is not installed (the plot extra)")
    names = sorted(p.name for p in plots.glob("*.png"))
    assert "tiny_lead_time.png" in names
    assert sum(n.startswith("tiny_fig3_") for n in names) == 3
    assert sum(n.startswith("tiny_fig4_") for n in names) == 3
    assert all((plots / n).stat().st_size > 1000 for n in names)


def test_cli_evaluate_rejects_unknown_baseline(tmp_path, capsys):
    from ppjax._cli import main

    assert main(["evaluate", str(tmp_path / "none.npz"), "--baselines", "poly,magic"]) == 2
    assert "magic" in capsys.readouterr().err
