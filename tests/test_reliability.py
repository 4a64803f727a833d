"""Reliability: bad input is a clear error, hard data is processed, nothing is lost or shuffled.

Every new input shape, dtype or config recompiles `track`, so the whole file shares a handful of programs:
`track` on one padded batch shape (N_ROWS x T_PAD) in float64 (the property tests, the fault table, the row
order checks and the CLI run) and in float32, one float32 `Tracker`, and one gradient of `ekf`. Hypothesis
draws the faults on top of a fixed pool of clean shots, always padded to that one shape.

The table of what each fault produces (docs/reliability.md) is `FAULT_TABLE` below, asserted row by row.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import types_unchecked
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ppjax
from ppjax import _cli
from ppjax._data import chunks as _chunks
from ppjax._model.config import NOISE_NAMES
from ppjax._model.params import params_to_dict
from ppjax._run.boundary import validate_batch, validate_plane
from ppjax._run.carry import STATUS_NAMES

ROOT = Path(__file__).resolve().parents[1]
BAD_FILES = Path(__file__).resolve().parent / "bad_files"
N_ROWS, T_PAD = 8, 96  # the one batch shape of this file
RATE_HZ = 100.0
PLANE = np.array([1.0, 0.0, 0.0, 1.67])
PARAMS = ppjax.BallParams()
N_INIT = ppjax.FilterConfig().n_init
OK, TOO_SHORT, NO_CROSSING, DIVERGED = range(4)

# Hypothesis examples per property test (docs/reliability.md quotes these).
BATCH_EXAMPLES = 40  # batches of N_ROWS faulted trajectories
STREAM_EXAMPLES = 15  # faulted streams through the Tracker

# float32 against float64 on clean synthetic shots (measured: 0.23 um, 0.04 mm/s, 2.7 um, 4.3 us, 3e-5).
F32_TOL = {"pos": 1e-5, "vel": 1e-3, "hit_pos": 1e-4, "hit_t": 1e-4, "std_rel": 1e-3}


# ------------------------------------------------------------------------------------------------------------
# The pool of clean shots and the batch helpers
# ------------------------------------------------------------------------------------------------------------


def _shipped_shots():
    """Clean synthetic shots at 100 Hz: the shipped 200 Hz set, every other capture (else `simulate`)."""
    path = ROOT / "data" / "synthetic_200hz.npz"
    if path.exists():
        d = ppjax.load_trajectories(path)
        step = 2
    else:  # pragma: no cover - the set is shipped
        from ppjax import simulate

        d = simulate(24, seed=7, rate_hz=RATE_HZ)
        step = 1
    shots = []
    for i in range(len(d)):
        k = np.flatnonzero(d.mask[i])[::step]
        if 30 <= k.size <= 88:
            shots.append(dict(t=d.t[i, k], pos=d.pos[i, k], hit=d.true_hit[i], name=f"shot{i}"))
        if len(shots) == 8:
            break
    return shots


def _special_shots():
    """Balls the generator never makes: 2000 rad/s spins, flying away, beside the table, falling short."""
    launches = {
        "topspin_2000": ([-1.6, 0.0, 0.3, 7.0, 0.0, 1.0], [0.0, 2000.0, 0.0]),
        "sidespin_2000": ([-1.6, -0.3, 0.3, 7.0, 0.0, 1.2], [0.0, 0.0, 2000.0]),
        "away_from_plane": ([1.0, 0.0, 0.3, -5.0, 0.0, 1.0], [0.0, 0.0, 0.0]),
        "beside_table": ([-1.5, 1.2, 0.3, 5.0, 1.0, 1.0], [0.0, 0.0, 0.0]),
        "falls_short": ([-1.5, 0.0, 0.3, 1.5, 0.0, 0.0], [0.0, 0.0, 0.0]),
    }
    times = np.arange(80) / RATE_HZ
    states = np.array([v[0] for v in launches.values()])
    spins = np.array([v[1] for v in launches.values()])
    sim = jax.jit(jax.vmap(lambda s, w: ppjax.integrate(PARAMS, s, w, times)[0]))
    out = np.asarray(sim(states, spins))
    rng = np.random.default_rng(0)
    return [
        dict(t=times, pos=out[j, :, :3] + rng.normal(0, 0.002, (len(times), 3)), hit=None, name=name)
        for j, name in enumerate(launches)
    ]


@pytest.fixture(scope="module")
def pool():
    return _shipped_shots() + _special_shots()


def pad_rows(rows, pad="last"):
    """Rows `(t, pos, mask)` of up to T_PAD captures into one (N_ROWS, T_PAD) batch; missing rows are empty.

    `pad`: the timestamps after a row's end: "last" (the loaders' choice), "zero" or "nan" (all valid).
    """
    assert len(rows) <= N_ROWS
    t = np.zeros((N_ROWS, T_PAD))
    pos = np.zeros((N_ROWS, T_PAD, 3))
    mask = np.zeros((N_ROWS, T_PAD), bool)
    for i, (ti, pi, mi) in enumerate(rows):
        n = len(ti)
        assert n <= T_PAD
        t[i, :n], pos[i, :n], mask[i, :n] = ti, pi, mi
        if n:
            t[i, n:] = {"last": ti[-1], "zero": 0.0, "nan": np.nan}[pad if isinstance(pad, str) else pad[i]]
    return t, pos, mask


def run(t, pos, mask, dtype=np.float64):
    """`track` on one batch (compiled once per dtype for the whole file), fetched to NumPy."""
    res = ppjax.track(PARAMS, t.astype(dtype), pos.astype(dtype), mask, PLANE)
    return jax.device_get(res)


def row_of(res, i):
    """Row `i` of a `TrackResult` (every field), for comparisons."""
    return jax.tree.map(lambda a: a[i], res)


def clean_row(shot):
    n = len(shot["t"])
    return shot["t"].copy(), shot["pos"].copy(), np.ones(n, bool)


# ------------------------------------------------------------------------------------------------------------
# Faults
# ------------------------------------------------------------------------------------------------------------


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def apply_fault(kind, row, k, rng):
    """One fault at capture `k` of the row `(t, pos, mask)`; returns the new row."""
    t, p, m = (a.copy() for a in row)
    n = len(t)
    if n == 0:
        return t, p, m
    k = min(k, n - 1)
    if kind == "nan":  # a missing capture: some coordinates NaN
        axes = rng.random(3) < 0.5
        axes[rng.integers(3)] = True
        p[k, axes] = np.nan
    elif kind == "inf":
        p[k, rng.integers(3)] = rng.choice([np.inf, -np.inf])
    elif kind == "occlusion":  # 0.24 s of missing captures: 0.25 s between measured ones, = reset_gap
        p[k : k + 24] = np.nan
    elif kind == "duplicate":  # the same timestamp twice, measured twice
        t = np.insert(t, k, t[k])
        p = np.insert(p, k, p[k] + rng.normal(0, 0.002, 3), axis=0)
        m = np.insert(m, k, True)
    elif kind == "repeat":  # a frame delivered twice: the same time and position
        t, p, m = np.insert(t, k, t[k]), np.insert(p, k, p[k], axis=0), np.insert(m, k, m[k])
    elif kind == "stale":  # an old capture delivered late: out of order
        j = max(k - int(rng.integers(1, 6)), 0)
        t, p, m = np.insert(t, k, t[j]), np.insert(p, k, p[j], axis=0), np.insert(m, k, m[j])
    elif kind == "swap":  # two captures in the wrong order
        if k + 1 < n:
            t[[k, k + 1]], p[[k, k + 1]] = t[[k + 1, k]], p[[k + 1, k]]
    elif kind == "gap":  # 100 ms without captures
        keep = (np.arange(n) < k) | (np.arange(n) >= k + 10)
        t, p, m = t[keep], p[keep], m[keep]
    elif kind == "long_gap":  # longer than reset_gap: the rest comes later
        t[k:] += rng.uniform(0.3, 2.0)
    elif kind == "clock_back":  # the clock jumps back by more than reset_gap: the rest comes earlier
        t[k:] -= rng.uniform(0.3, 2.0)
    elif kind == "outlier":  # a 1 m jump
        p[k] += _unit(rng)
    elif kind == "burst":  # six 1 m jumps in a row: more than max_rejects
        p[k : k + 6] += _unit(rng)
    elif kind == "dropped":  # a capture masked out inside the row (t kept)
        m[k] = False
    elif kind == "huge":  # a finite but absurd position
        p[k] = rng.choice([-1.0, 1.0]) * 1e6
    else:  # pragma: no cover
        raise AssertionError(kind)
    return t[:T_PAD], p[:T_PAD], m[:T_PAD]


FAULT_KINDS = (
    "nan", "inf", "occlusion", "duplicate", "stale", "swap", "gap", "long_gap", "outlier", "burst", "dropped",
    "huge",
)  # fmt: skip


@st.composite
def faulted_rows(draw, n_bases):
    """A row: a clean base shot, up to four faults, then a cut to 0-3 captures or a prefix (or none)."""
    base = draw(st.integers(0, n_bases - 1))
    faults = draw(
        st.lists(st.tuples(st.sampled_from(FAULT_KINDS), st.integers(0, 90)), min_size=0, max_size=4)
    )
    cut = draw(st.one_of(st.none(), st.integers(0, 3), st.integers(4, 90)))
    seed = draw(st.integers(0, 2**16))
    return base, tuple(faults), cut, seed


def build_row(shot, spec):
    _, faults, cut, seed = spec
    rng = np.random.default_rng(seed)
    row = clean_row(shot)
    for kind, k in faults:
        row = apply_fault(kind, row, k, rng)
    if cut is not None:
        row = tuple(a[:cut] for a in row)
    return row


# ------------------------------------------------------------------------------------------------------------
# Malformed input: a ValueError naming the trajectory and sample, the array, the key or the field
# ------------------------------------------------------------------------------------------------------------


def _small_batch():
    t = np.tile(np.arange(10) * 0.01, (2, 1))
    pos = np.zeros((2, 10, 3))
    return t, pos, np.ones((2, 10), bool)


def _with(**changes):
    t, pos, mask = _small_batch()
    args = dict(t=t, pos=pos, mask=mask, plane=PLANE, params=PARAMS, config=ppjax.FilterConfig(), spin=None)
    for key, fn in changes.items():
        args[key] = fn(args[key])
    return args


def _set(a, index, value):
    a = np.array(a, dtype=float)
    a[index] = value
    return a


MALFORMED = {
    "t NaN where present": (
        _with(t=lambda t: _set(t, (1, 4), np.nan)),
        r"trajectory 1, sample 4: timestamp nan",
    ),
    "t +inf where present": (
        _with(t=lambda t: _set(t, (0, 7), np.inf)),
        r"trajectory 0, sample 7: timestamp inf",
    ),
    "t -inf where present": (_with(t=lambda t: _set(t, (1, 0), -np.inf)), r"trajectory 1, sample 0"),
    "t 1-D": (_with(t=lambda t: t[0]), r"t must have shape \(N, T\), got \(10,\)"),
    "t 3-D": (_with(t=lambda t: t[None]), r"t must have shape \(N, T\)"),
    "t no columns": (_with(t=lambda t: t[:, :0], pos=lambda p: p[:, :0], mask=lambda m: m[:, :0]), r"T = 0"),
    "t strings": (_with(t=lambda t: t.astype(str)), r"t must be numeric"),
    "t complex": (_with(t=lambda t: t.astype(complex)), r"t must be numeric"),
    "t bool": (_with(t=lambda t: t > 0), r"t must be numeric"),
    "pos wrong shape": (_with(pos=lambda p: p[..., :2]), r"pos must have shape \(2, 10, 3\) to match t, got"),
    "pos not matching t": (_with(pos=lambda p: p[:1]), r"pos must have shape \(2, 10, 3\)"),
    "pos ragged": (_with(pos=lambda p: [[[0.0, 0.0, 0.0]], [[0.0, 0.0]]]), r"pos is not a rectangular"),
    "pos float16": (_with(pos=lambda p: p.astype(np.float16)), r"pos has dtype float16"),
    "pos objects": (_with(pos=lambda p: p.astype(object)), r"pos must be numeric"),
    "mask int": (_with(mask=lambda m: m.astype(int)), r"mask must be boolean, got dtype int"),
    "mask shape": (_with(mask=lambda m: m[:, :5]), r"mask must have shape \(2, 10\)"),
    "plane zero normal": (_with(plane=lambda p: [0.0, 0.0, 0.0, 1.0]), r"plane has a zero normal"),
    "plane NaN": (_with(plane=lambda p: [np.nan, 0.0, 0.0, 1.0]), r"plane has non-finite values"),
    "plane row zero normal": (
        _with(plane=lambda p: [[1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]]),
        r"plane of trajectory 1 has a zero normal",
    ),
    "plane rows not N": (
        _with(plane=lambda p: np.tile(PLANE, (3, 1))),
        r"plane must have shape \(4,\) or \(2, 4\)",
    ),
    "plane 3 numbers": (_with(plane=lambda p: p[:3]), r"plane must have shape"),
    "plane text": (_with(plane=lambda p: "x=1.67"), r"plane must be 4 numbers"),
    "plane missing": (_with(plane=lambda p: None), r"track needs a hitting plane"),
    "spin NaN": (_with(spin=lambda s: [np.nan, 0.0, 0.0]), r"spin is not finite"),
    "spin row inf": (_with(spin=lambda s: [[0.0, 0.0, 0.0], [0.0, np.inf, 0.0]]), r"spin of trajectory 1"),
    "spin shape": (_with(spin=lambda s: [1.0, 2.0]), r"spin must have shape \(3,\) or \(2, 3\)"),
    "params NaN": (_with(params=lambda p: ppjax.BallParams(k_d=np.nan)), r"params\.k_d must be finite"),
    "params inf": (_with(params=lambda p: ppjax.BallParams(g=np.inf)), r"params\.g must be finite"),
    "params shape": (
        _with(params=lambda p: ppjax.BallParams(e_z=[0.9, 0.9])),
        r"params\.e_z must have shape",
    ),
    "config NaN": (_with(config=lambda c: ppjax.FilterConfig(meas_std=np.nan)), r"config\.meas_std must be"),
    "config zero noise": (
        _with(config=lambda c: ppjax.FilterConfig(meas_std=0.0)),
        r"config\.meas_std must be",
    ),
    "config negative": (
        _with(config=lambda c: ppjax.FilterConfig(accel_std=-1.0)),
        r"config\.accel_std must be",
    ),
    "config gate NaN": (_with(config=lambda c: ppjax.FilterConfig(gate=np.nan)), r"config\.gate must be > 0"),
    "config shape": (
        _with(config=lambda c: ppjax.FilterConfig(reset_gap=[1.0, 2.0])),
        r"config\.reset_gap must",
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_track_rejects_malformed_input(case):
    """Before anything is traced (no compile): a ValueError that names what is wrong and where."""
    args, message = MALFORMED[case]
    params, t, pos, mask, plane = (args[k] for k in ("params", "t", "pos", "mask", "plane"))
    with types_unchecked(), pytest.raises(ValueError, match=message):
        ppjax.track(params, t, pos, mask, plane, config=args["config"], spin=args["spin"])
    if case.startswith(("t ", "pos", "mask")):
        with types_unchecked(), pytest.raises(ValueError, match=message):
            validate_batch(t, pos, mask)
    if not case.startswith("plane"):
        with types_unchecked(), pytest.raises(ValueError, match=message):
            ppjax.ekf(params, t, pos, mask, config=args["config"], spin=args["spin"])


def test_valid_edge_values_are_accepted_by_validation():
    """Not malformed: NaN/inf positions, NaN/inf timestamps where masked, integer times, gate = inf."""
    t, pos, mask = _small_batch()
    t = _set(t, (0, 9), np.nan)
    mask[0, 9] = False
    pos = _set(pos, (1, 3, 0), np.inf)
    t2, pos2, mask2 = validate_batch(t, pos, mask)
    assert t2.shape == (2, 10) and pos2.shape == (2, 10, 3) and mask2.dtype == bool
    validate_batch(np.zeros((2, 10), int), pos, mask)
    ppjax._run.boundary.validate_model(
        PARAMS, ppjax.FilterConfig(gate=np.inf, reset_gap=np.inf, rebound_vel_std=0.0)
    )
    np.testing.assert_allclose(validate_plane([[0.0, 2.0, 0.0, 3.0]] * 2, 2), [[0.0, 1.0, 0.0, 1.5]] * 2)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(plane=[0.0, 0.0, 0.0, 1.0]), r"plane has a zero normal"),
        (dict(plane=np.tile(PLANE, (2, 1))), r"plane must have shape \(4,\) .* for one ball"),
        (dict(plane=PLANE, spin=[0.0, np.nan, 0.0]), r"spin is not finite"),
        (dict(plane=PLANE, dtype=np.int32), r"dtype must be float32 or float64"),
        (dict(plane=PLANE, dtype=np.float16), r"dtype must be float32 or float64"),
        (dict(plane=PLANE, config=ppjax.FilterConfig(gate=np.nan)), r"config\.gate"),
        (dict(plane=PLANE, params=ppjax.BallParams(k_m=np.inf)), r"params\.k_m must be finite"),
    ],
)
def test_tracker_rejects_malformed_settings(kwargs, message):
    params = kwargs.pop("params", PARAMS)
    with pytest.raises(ValueError, match=message):
        ppjax.Tracker(params, **kwargs)


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "content, message",
    [
        ('{"k_d": 0.13, "velocity": 1.0}', r"unknown parameter\(s\) \['velocity'\]"),
        ('{"k_d": "0.13"}', r"parameter 'k_d' must be a finite number, got '0.13'"),
        ('{"e_z": NaN}', r"parameter 'e_z' must be a finite number, got nan"),
        ('{"g": Infinity}', r"parameter 'g' must be a finite number"),
        ('{"g": 1e999}', r"parameter 'g' must be a finite number"),
        ('{"k_m": true}', r"parameter 'k_m' must be a finite number, got True"),
        ('{"k_m": [1, 2]}', r"parameter 'k_m' must be a finite number"),
        ('{"table_x": [1.37, -1.37]}', r"parameter 'table_x' must be finite with min < max"),
        ('{"table_y": [0.0]}', r"parameter 'table_y' must be a list of two numbers"),
        ('{"k_d": 0.13,', r"not valid JSON \(line 1\)"),
        ("", r"not valid JSON \(line 1\)"),
        ("[0.13, 0.6]", r"expected a JSON object"),
        ("[" * 100000 + "]" * 100000, r"nested too deeply|not valid JSON"),
    ],
)
def test_load_params_names_file_and_key(tmp_path, content, message):
    path = _write(tmp_path / "params.json", content)
    with pytest.raises(ValueError, match=message) as info:
        ppjax.load_params(path)
    assert str(path) in str(info.value)


def test_load_params_binary_file(tmp_path):
    path = tmp_path / "params.json"
    path.write_bytes(b"\xff\xfe\x00\x01 not text")
    with pytest.raises(ValueError, match=r"params\.json: not UTF-8 text"):
        ppjax.load_params(path)


# ------------------------------------------------------------------------------------------------------------
# The CLI: one line on stderr, a non-zero exit, no traceback
# ------------------------------------------------------------------------------------------------------------


def run_cli(capsys, *argv):
    rc = _cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _one_error_line(err, command):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"ppjax {command}: error: ")
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("name", sorted(p.name for p in BAD_FILES.iterdir() if p.suffix in (".csv", ".npz")))
def test_cli_bad_file_is_one_line(capsys, tmp_path, name):
    """Each file of the bad-file corpus (tests/bad_files): `ppjax track` and `evaluate` exit 2, one line."""
    path = BAD_FILES / name
    out = tmp_path / "out.npz"
    rc, stdout, err = run_cli(capsys, "track", str(path), "--out", str(out), "--plane", "1,0,0,1.67")
    line = _one_error_line(err, "track")
    assert rc == 2 and stdout == "" and str(path) in line
    assert not out.exists() and list(tmp_path.iterdir()) == []
    rc, _, err = run_cli(capsys, "evaluate", str(path), "--quiet")
    assert rc == 2 and str(path) in _one_error_line(err, "evaluate")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["track", "{missing}", "--out", "{out}"], r"nope.npz: no such file"),
        (["track", "{csv}", "--out", "{out}"], r"the set has no hitting plane; pass --plane"),
        (["track", "{csv}", "--out", "{out}", "--plane", "0,0,0,1"], r"plane has a zero normal"),
        (
            ["track", "{csv}", "--out", "{out}", "--plane", "1,0,0,1", "--params", "{unknown}"],
            r"unknown parameter",
        ),
        (
            ["track", "{csv}", "--out", "{out}", "--plane", "1,0,0,1", "--params", "{text}"],
            r"must be a finite",
        ),
        (
            ["simulate", "--n", "2", "--out", "{out}", "--params", "{unknown}"],
            r"unknown parameter\(s\) \['spin'\]",
        ),
        (["simulate", "--n", "0", "--out", "{out}"], r"n must be a positive integer"),
        (["evaluate", "{csv}", "--baselines", "poly,magic", "--quiet"], r"--baselines: unknown \['magic'\]"),
    ],
)
def test_cli_errors_are_one_line(capsys, tmp_path, argv, message):
    files = {
        "missing": tmp_path / "nope.npz",
        "out": tmp_path / "out.npz",
        "csv": _write(tmp_path / "ball.csv", "t,x,y,z\n0.0,0,0,0.3\n0.01,0.05,0,0.3\n"),
        "unknown": _write(tmp_path / "p.json", '{"spin": 3}'),
        "text": _write(tmp_path / "q.json", '{"k_d": "fast"}'),
    }
    argv = [a.format(**files) for a in argv]
    rc, stdout, err = run_cli(capsys, *argv)
    assert rc == 2, err
    assert stdout == ""
    assert re.search(message, _one_error_line(err, argv[0]))
    assert not files["out"].exists()


def test_cli_bad_arguments_exit_2_without_traceback(capsys):
    for argv in (
        ["track"],
        ["track", "x.npz", "--out", "o.npz", "--plane", "1,0,0"],
        ["track", "x", "--out", "o", "--chunk", "0"],
        ["frobnicate"],
    ):
        with pytest.raises(SystemExit) as info:
            _cli.main(argv)
        assert info.value.code == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("ppjax")


def test_cli_corrupt_zip_in_a_real_process(tmp_path):
    """The corpus file that once escaped `ppjax track` as a zlib traceback, in a real process."""
    out = tmp_path / "o.npz"
    proc = subprocess.run(
        [sys.executable, "-m", "ppjax._cli", "track", str(BAD_FILES / "corrupt_zip.npz"), "--out", str(out),
         "--plane", "1,0,0,1.67"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == "" and "Traceback" not in proc.stderr
    line = _one_error_line(proc.stderr, "track")
    assert "corrupt_zip.npz" in line and ("cannot be read" in line or "corrupt or truncated" in line)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------------------
# `ppjax track --out`: results for every row, written atomically
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clean_batch(pool):
    """The first N_ROWS clean shots of the pool as one batch, and their float64 results."""
    t, pos, mask = pad_rows([clean_row(s) for s in pool[:N_ROWS]])
    return (t, pos, mask), run(t, pos, mask)


@pytest.fixture(scope="module")
def set_file(tmp_path_factory, clean_batch):
    (t, pos, mask), _ = clean_batch
    path = tmp_path_factory.mktemp("cli") / "set.npz"
    names = [f"row{i}" for i in range(N_ROWS)]
    ppjax.save_trajectories(ppjax.Trajectories(t=t, pos=pos, mask=mask, names=names, plane=PLANE), path)
    return path


def test_cli_track_writes_every_row_in_order(capsys, tmp_path, set_file, clean_batch):
    out = tmp_path / "out.npz"
    rc, stdout, err = run_cli(capsys, "track", str(set_file), "--out", str(out))
    assert rc == 0, err
    assert f"{N_ROWS} trajectories" in stdout
    _, res = clean_batch
    (t, _, mask), _ = clean_batch
    with np.load(out, allow_pickle=False) as z:
        assert list(z["status"]) == [STATUS_NAMES[s] for s in res.status]
        np.testing.assert_array_equal(z["hit_valid"], res.steps.hit_valid)
        np.testing.assert_allclose(z["hit"], res.steps.hit, rtol=1e-12, atol=1e-12)
        # The file describes itself: which rows, their captures, the status as codes, the plane and params.
        assert z["names"].tolist() == [f"row{i}" for i in range(N_ROWS)]
        np.testing.assert_array_equal(z["t"], t)
        np.testing.assert_array_equal(z["mask"], mask)
        np.testing.assert_array_equal(z["status_code"], res.status)
        assert z["status_names"].tolist() == list(STATUS_NAMES)
        np.testing.assert_array_equal(z["status_names"][z["status_code"]], z["status"])
        np.testing.assert_allclose(z["plane"], np.broadcast_to(PLANE, (N_ROWS, 4)))
        # The whole model used, ball and filter: the record reads back as the model that ran.
        recorded = json.loads(z["model"][()])
        assert {k: v for k, v in recorded.items() if k != "filter"} == params_to_dict(PARAMS)
        assert recorded["filter"] == ppjax.config_to_dict(ppjax.FilterConfig())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz"]
    assert bool(eqx.tree_equal(ppjax.load_model(out), ppjax.Model(PARAMS)))


def _fail_midway(exc):
    """A `copyfileobj` that writes part of the first member, then fails (a full disk, a Ctrl-C)."""

    def copy(src, dst, length=0):
        dst.write(src.read(1000))
        raise exc

    return copy


def test_cli_track_reproduces_from_its_own_record(capsys, tmp_path, set_file, clean_batch):
    """`--params` given a track output reruns its whole model (ball and filter): the same predictions; and the
    one rule for a measured spin: the set's spin reaches the tracker only with `--spin measured`, as `spin=`
    does in Python."""
    (t, pos, mask), _ = clean_batch
    model = ppjax.Model(ppjax.BallParams(e_z=0.87), ppjax.FilterConfig(fusion_forget=0.6, accel_std=0.8))
    model_file = tmp_path / "model.json"
    ppjax.save_model(model, model_file)
    spin = np.tile([[150.0, -40.0, 0.0]], (N_ROWS, 1))
    spin[0] = np.nan  # a shot without a measured spin: the model's prior
    names = np.arange(N_ROWS).astype(str)
    with_spin = tmp_path / "spin.npz"
    traj = ppjax.Trajectories(t=t, pos=pos, mask=mask, names=names, plane=PLANE, spin=spin)
    ppjax.save_trajectories(traj, with_spin)
    first, again, measured = (tmp_path / f"{k}.npz" for k in ("first", "again", "measured"))
    for args in (
        (str(with_spin), "--params", str(model_file), "--out", str(first)),
        (str(with_spin), "--params", str(first), "--out", str(again)),
        (str(with_spin), "--params", str(model_file), "--spin", "measured", "--out", str(measured)),
    ):
        rc, _, err = run_cli(capsys, "track", *args)
        assert rc == 0, err
    want = ppjax.track(model, t, pos, mask, PLANE)
    want_spin = ppjax.track(model, t, pos, mask, PLANE, spin=np.nan_to_num(spin))
    with np.load(first) as a, np.load(again) as b, np.load(measured) as m:
        assert a["model"][()] == b["model"][()]
        for key in ("hit", "hit_cov", "hit_valid", "state", "spin"):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        np.testing.assert_array_equal(a["hit_valid"], want.steps.hit_valid)
        np.testing.assert_allclose(a["hit"], want.steps.hit, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(m["hit_valid"], want_spin.steps.hit_valid)
        np.testing.assert_allclose(m["hit"], want_spin.steps.hit, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(m["hit"][0], a["hit"][0])  # no measured spin: as without --spin
        assert not np.array_equal(m["hit"][1:], a["hit"][1:])


@pytest.mark.parametrize(
    "where, exc, rc_want, message",
    [
        ("assemble", OSError(28, "No space left on device"), 2, "No space left on device"),
        ("assemble", KeyboardInterrupt(), 130, "interrupted"),
        ("chunk", KeyboardInterrupt(), 130, "interrupted"),
        ("chunk", OSError(5, "Input/output error"), 2, "Input/output error"),
    ],
)
def test_cli_track_output_is_atomic(capsys, tmp_path, monkeypatch, set_file, where, exc, rc_want, message):
    """An interrupted or failing write leaves the old output untouched, no new file and no temporary files."""
    old = tmp_path / "old.npz"
    old.write_bytes(b"the previous results")
    if where == "assemble":  # while the final NPZ is streamed together
        monkeypatch.setattr(_chunks.shutil, "copyfileobj", _fail_midway(exc))
    else:  # while a chunk's results are appended

        def append(self, block):
            raise exc

        monkeypatch.setattr(_chunks._NpyAppender, "append", append)
    for target in (old, tmp_path / "new.npz"):
        rc, _, err = run_cli(capsys, "track", str(set_file), "--out", str(target))
        assert rc == rc_want
        assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert old.read_bytes() == b"the previous results"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.npz"]


# ------------------------------------------------------------------------------------------------------------
# Hard but valid data: each fault alone in a clean shot, what it produces (docs/reliability.md)
# ------------------------------------------------------------------------------------------------------------

BASE = 2  # the pool's shot the faults are put into (72 captures at 100 Hz)


def _fault(kind, k=30, seed=3):
    return lambda pool: apply_fault(kind, clean_row(pool[BASE]), k, np.random.default_rng(seed))


def _cut(n):
    return lambda pool: tuple(a[:n] for a in clean_row(pool[BASE]))


def _shot(name):
    return lambda pool: clean_row(next(s for s in pool if s["name"] == name))


# name -> (row builder, status, expected counts (used, rejected, missing, out of order, restarts) given the
# number L of captures in the row, or None for "any"; whether the final fused hit matches the clean shot's
# within 2 mm / 2 ms)
FAULT_TABLE = {
    "clean": (_cut(None), OK, lambda L: (L - 2, 0, 0, 0, 0), True),
    "NaN position": (_fault("nan"), OK, lambda L: (L - 3, 0, 1, 0, 0), True),
    "inf position": (_fault("inf"), OK, lambda L: (L - 3, 0, 1, 0, 0), True),
    "0.24 s of NaN positions": (_fault("occlusion", 20), OK, lambda L: (L - 26, 0, 24, 0, 0), True),
    "masked capture inside": (_fault("dropped"), OK, lambda L: (L - 2, 0, 0, 0, 0), True),
    "duplicated timestamp": (_fault("duplicate"), OK, lambda L: (L - 2, 0, 0, 0, 0), True),
    "frame delivered twice": (_fault("repeat"), OK, lambda L: (L - 3, 0, 0, 1, 0), True),
    "stale capture (out of order)": (_fault("stale"), OK, lambda L: (L - 3, 0, 0, 1, 0), True),
    "two captures swapped": (_fault("swap"), OK, lambda L: (L - 3, 0, 0, 1, 0), True),
    "100 ms gap": (_fault("gap", 20), OK, lambda L: (L - 2, 0, 0, 0, 0), True),
    "gap > reset_gap (0.3-2 s)": (_fault("long_gap"), OK, lambda L: (L - 4, 0, 0, 0, 1), True),
    "clock back > reset_gap (0.3-2 s)": (_fault("clock_back"), OK, lambda L: (L - 4, 0, 0, 0, 1), True),
    "1 m outlier": (_fault("outlier"), OK, lambda L: (L - 3, 1, 0, 0, 0), True),
    "1e6 m position": (_fault("huge"), OK, lambda L: (L - 3, 1, 0, 0, 0), True),
    "six 1 m outliers in a row": (_fault("burst"), OK, lambda L: (None, None, 0, 0, None), True),
    "empty": (_cut(0), TOO_SHORT, lambda L: (0, 0, 0, 0, 0), False),
    "1 capture": (_cut(1), TOO_SHORT, lambda L: (0, 0, 0, 0, 0), False),
    "2 captures": (_cut(2), TOO_SHORT, lambda L: (0, 0, 0, 0, 0), False),
    "3 captures": (_cut(3), OK, lambda L: (1, 0, 0, 0, 0), False),
    "topspin 2000 rad/s": (_shot("topspin_2000"), OK, lambda L: (None, None, 0, 0, 0), False),
    "sidespin 2000 rad/s": (_shot("sidespin_2000"), OK, lambda L: (None, None, 0, 0, 0), False),
    "flying away from the plane": (
        _shot("away_from_plane"),
        NO_CROSSING,
        lambda L: (L - 2, 0, 0, 0, 0),
        False,
    ),
    "beside the table (no bounce)": (_shot("beside_table"), OK, lambda L: (L - 2, 0, 0, 0, 0), False),
    "falls short of the plane": (_shot("falls_short"), NO_CROSSING, lambda L: (L - 2, 0, 0, 0, 0), False),
}


@pytest.fixture(scope="module")
def fault_results(pool):
    """Every FAULT_TABLE row, N_ROWS at a time through the one compiled batch shape."""
    names = list(FAULT_TABLE)
    rows = {name: FAULT_TABLE[name][0](pool) for name in names}
    out = {}
    for start in range(0, len(names), N_ROWS):
        chunk = names[start : start + N_ROWS]
        t, pos, mask = pad_rows([rows[n] for n in chunk])
        res = run(t, pos, mask)
        for i, name in enumerate(chunk):
            out[name] = (rows[name], row_of(res, i))
    return out


def _last_hit(row, res):
    present = np.flatnonzero(row[2])
    if present.size == 0 or not res.steps.hit_valid[present[-1]]:
        return None
    return res.steps.hit[present[-1]]


@pytest.mark.parametrize("name", list(FAULT_TABLE))
def test_fault_table(fault_results, name):
    """Each fault gets its status and exact counts; the harmless ones leave the final fused hit in place."""
    _, status, counts, same_hit = FAULT_TABLE[name]
    row, res = fault_results[name]
    n_present = int(row[2].sum())
    got = (res.n_used, res.n_rejected, res.n_missing, res.n_out_of_order, res.n_restarts)
    for field, want, have in zip(
        ("used", "rejected", "missing", "out_of_order", "restarts"), counts(n_present), got
    ):
        if want is not None:
            assert have == want, f"{name}: n_{field} = {have}, expected {want}"
    assert STATUS_NAMES[res.status] == STATUS_NAMES[status]
    _assert_row_invariants(row, res)
    if same_hit:
        clean_row_, clean_res = fault_results["clean"]
        ref, hit = _last_hit(clean_row_, clean_res), _last_hit(row, res)
        assert hit is not None
        shift = row[0][row[2]][-1] - clean_row_[0][-1]  # a late rest of the row moves the crossing as much
        assert np.all(np.abs(hit[:3] - ref[:3]) < 2e-3), (hit, ref)
        assert abs(hit[3] - shift - ref[3]) < 2e-3


def test_six_outliers_restart_and_recover(fault_results):
    """More than max_rejects outliers in a row restart the track; the filter still ends on the ball."""
    row, res = fault_results["six 1 m outliers in a row"]
    assert res.n_restarts >= 1 and res.n_rejected >= ppjax.FilterConfig().max_rejects
    assert res.n_used + res.n_rejected <= row[2].sum()
    assert res.steps.hit_valid[np.flatnonzero(row[2])[-1]]


# ------------------------------------------------------------------------------------------------------------
# Invariants of one row's result, for any input
# ------------------------------------------------------------------------------------------------------------


def _assert_row_invariants(row, res, *, dtype=np.float64):
    """What every trajectory's result must satisfy, whatever its faults (`row`: its unpadded t, pos, mask)."""
    t_row, p_row, m_row = row
    n = len(t_row)
    s = res.steps
    f, hv, hrv = np.asarray(s.filtered), np.asarray(s.hit_valid), np.asarray(s.hit_raw_valid)
    assert f.shape == (T_PAD,)
    present = m_row.sum()
    finite = np.all(np.isfinite(p_row), axis=-1)
    measured = int((m_row & finite).sum())
    # Counts: missing is exact; nothing counted twice beyond the captures there are.
    assert res.n_missing == int((m_row & ~finite).sum())
    assert res.n_used == int(np.asarray(s.accepted).sum())
    assert res.n_used + res.n_rejected + res.n_missing + res.n_out_of_order <= present
    assert min(res.n_used, res.n_rejected, res.n_out_of_order, res.n_restarts) >= 0
    # Status.
    assert 0 <= res.status < len(STATUS_NAMES)
    assert (res.status == TOO_SHORT) == (res.n_used == 0)
    if measured < N_INIT:
        assert res.status == TOO_SHORT
    assert (res.status == OK) == bool(hrv.any())
    if hv.any():
        assert res.status == OK
    # Nothing happens on the padding: no capture there.
    assert not np.any(np.asarray(s.accepted)[n:])
    # Finite where valid, zero where not.
    tol = 1e-9 if dtype == np.float64 else 1e-5
    state, cov = np.asarray(s.state, np.float64), np.asarray(s.state_cov, np.float64)
    assert np.all(np.isfinite(state[f])) and np.all(np.isfinite(cov[f]))
    assert np.all(np.isfinite(np.asarray(s.spin)[f])) and np.all(np.isfinite(np.asarray(s.spin_cov)[f]))
    assert np.all(state[~f] == 0)
    if f.any():
        c = cov[f]
        np.testing.assert_array_equal(c, np.swapaxes(c, -1, -2))
        assert np.all(np.linalg.eigvalsh(c)[:, 0] > 0), "state covariance not positive definite"
    for hit, hcov, valid in ((s.hit, s.hit_cov, hv), (s.hit_raw, s.hit_raw_cov, hrv)):
        hit, hcov = np.asarray(hit, np.float64)[valid], np.asarray(hcov, np.float64)[valid]
        assert np.all(np.isfinite(hit)) and np.all(np.isfinite(hcov))
        np.testing.assert_allclose(hit[:, :3] @ PLANE[:3], PLANE[3], atol=tol * 10)  # on the plane
        if valid.any():
            np.testing.assert_allclose(hcov, np.swapaxes(hcov, -1, -2), rtol=0, atol=tol * np.abs(hcov).max())
            eig = np.linalg.eigvalsh(hcov)
            assert np.all(eig[:, 0] >= -tol * eig[:, -1]), "hit covariance not positive semi-definite"
    assert np.all(np.asarray(s.hit)[~hv] == 0)


# ------------------------------------------------------------------------------------------------------------
# Property: faulted batches, N rows in, N rows out, in order, each as if alone
# ------------------------------------------------------------------------------------------------------------

FAULT_COUNTS: dict = {}  # fault kind -> rows drawn with it (printed with -s; docs/reliability.md)


@settings(
    max_examples=BATCH_EXAMPLES,
    derandomize=True,  # reproducible CI; what a wider random search finds goes into FOUND_ROWS below
    deadline=None,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.function_scoped_fixture,
        HealthCheck.data_too_large,
    ],
)
@given(data=st.data())
def test_faulted_batches(pool, data):
    specs = data.draw(st.lists(faulted_rows(len(pool)), min_size=N_ROWS, max_size=N_ROWS), label="rows")
    pad = data.draw(st.lists(st.sampled_from(["last", "zero", "nan"]), min_size=N_ROWS, max_size=N_ROWS))
    rows = [build_row(pool[spec[0]], spec) for spec in specs]
    for spec in specs:
        for kind in {k for k, _ in spec[1]} | ({"cut"} if spec[2] is not None and spec[2] < 4 else set()):
            FAULT_COUNTS[kind] = FAULT_COUNTS.get(kind, 0) + 1
    t, pos, mask = pad_rows(rows, pad)
    res = run(t, pos, mask)
    assert res.status.shape == (N_ROWS,) and res.steps.hit.shape == (N_ROWS, T_PAD, 4)
    for i, row in enumerate(rows):
        _assert_row_invariants(row, row_of(res, i))
    # One row alone in another slot of an otherwise empty batch: the same numbers (nothing shuffled or mixed).
    i = data.draw(st.integers(0, N_ROWS - 1), label="row")
    j = data.draw(st.integers(0, N_ROWS - 1), label="slot")
    alone = [(np.zeros(0), np.zeros((0, 3)), np.zeros(0, bool))] * N_ROWS
    alone[j] = rows[i]
    t1, pos1, mask1 = pad_rows(alone, pad[i])
    res1 = run(t1, pos1, mask1)
    jax.tree.map(np.testing.assert_array_equal, row_of(res1, j), row_of(res, i))
    for k in range(N_ROWS):
        if k != j:
            assert res1.status[k] == TOO_SHORT and not res1.steps.filtered[k].any()


# Rows the random search above found, kept as fixed regressions: (base, faults, cut, seed) of `faulted_rows`.
FOUND_ROWS = {
    # NaN captures 1.3-2 s after the last measured one: one pure-predict RK4 step over the whole gap gave a state
    # covariance of 1e10 m^2 that rounded to non-positive-definite (min eigenvalue -1.7e6).
    "pure_predict_over_long_gap": (0, (("nan", 3), ("long_gap", 3), ("burst", 2)), None, 0),
}


@pytest.mark.parametrize("name", sorted(FOUND_ROWS))
def test_found_rows(pool, name):
    spec = FOUND_ROWS[name]
    row = build_row(pool[spec[0]], spec)
    _assert_row_invariants(row, row_of(run(*pad_rows([row])), 0))


def test_every_fault_kind_was_drawn():
    """The property test above covered every kind of fault (and the 0-3 capture cuts)."""
    if not FAULT_COUNTS:
        pytest.skip("runs after test_faulted_batches")
    assert set(FAULT_COUNTS) == set(FAULT_KINDS) | {"cut"}, FAULT_COUNTS


# ------------------------------------------------------------------------------------------------------------
# The streaming Tracker (float32, as robot code without x64 gets it): the same faults, capture by capture
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tracker32():
    return ppjax.Tracker(PARAMS, PLANE, dtype=np.float32)


def _stream(tracker, row, offset=0.0):
    """Feed a row capture by capture; check every prediction; return them as (hit, valid, filtered)."""
    preds = []
    for t, p, m in zip(*row):
        pred = tracker.update(t + offset, p, present=bool(m))
        valid = bool(pred.valid)
        hit = np.asarray(pred.hit)
        assert hit.dtype == np.float64
        if valid:
            hc = np.asarray(pred.hit_cov, np.float64)
            assert np.all(np.isfinite(hit)) and np.all(np.isfinite(hc))
            assert abs(hit[:3] @ PLANE[:3] - PLANE[3]) < 1e-4
            np.testing.assert_array_equal(hc, hc.T)
        if bool(pred.step.filtered):
            assert np.all(np.isfinite(np.asarray(pred.step.state)))
            assert np.all(np.isfinite(np.asarray(pred.step.state_cov)))
        preds.append((hit, valid, bool(pred.step.filtered)))
    assert tracker.status in STATUS_NAMES
    return preds


@pytest.fixture(scope="module")
def reference_stream(pool, tracker32):
    """A clean ball through a fresh tracker: what every recovery must reproduce."""
    row = clean_row(pool[BASE])
    tracker32.reset()
    preds = _stream(tracker32, row)
    assert preds[-1][1]
    return row, preds


@pytest.mark.slow  # compile-bound: the float32 Tracker (test_estimator streams in the default set)
@settings(
    max_examples=STREAM_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(spec=st.data())
def test_tracker_survives_faults_and_recovers(pool, tracker32, reference_stream, spec):
    row_spec = spec.draw(faulted_rows(len(pool)), label="row")
    row = build_row(pool[row_spec[0]], row_spec)
    ref_row, ref = reference_stream
    # The faulted ball, then reset: the next ball gives exactly the reference predictions.
    tracker32.reset()
    _stream(tracker32, row)
    tracker32.reset()
    again = _stream(tracker32, ref_row)
    for (h, v, _), (h_ref, v_ref, _) in zip(again, ref):
        assert v == v_ref
        np.testing.assert_array_equal(h, h_ref)
    # The faulted ball, then, without reset, the next ball 1 s after its last capture: a restart on the gap.
    tracker32.reset()
    _stream(tracker32, row)
    offset = (np.max(row[0]) if len(row[0]) else 0.0) + 1.0 - ref_row[0][0]
    after = _stream(tracker32, ref_row, offset)
    hit, valid, _ = after[-1]
    assert valid
    # Whatever state the faulted ball left (tracking, or a start half-filled), the new ball restarts cleanly.
    np.testing.assert_allclose(hit[:3], ref[-1][0][:3], atol=1e-3)
    assert abs(hit[3] - offset - ref[-1][0][3]) < 1e-3


@pytest.mark.slow  # compile-bound: the float32 Tracker (test_estimator streams in the default set)
def test_tracker_bad_call_changes_nothing(pool, tracker32, reference_stream):
    """A malformed capture is a ValueError, and the tracker goes on as if it had never been called."""
    ref_row, ref = reference_stream
    tracker32.reset()
    for j, (t, p, m) in enumerate(zip(*ref_row)):
        if j == 20:
            for bad in ((np.nan, p), (np.inf, p), (t, p[:2]), (t, "here"), (None, p)):
                with types_unchecked(), pytest.raises(ValueError):
                    tracker32.update(*bad)
        pred = tracker32.update(t, p, present=bool(m))
    np.testing.assert_array_equal(np.asarray(pred.hit), ref[-1][0])


@pytest.mark.slow  # compile-bound: the float32 Tracker (test_estimator streams in the default set)
def test_tracker_any_clock_and_long_idle(tracker32, reference_stream):
    """Unix timestamps in float32, and a next ball an hour later without `reset`: nothing lost to rounding."""
    ref_row, ref = reference_stream
    unix = 1.7e9 + 0.123456  # float32 spacing at 1.7e9 is 128 s
    tracker32.reset()
    first = _stream(tracker32, ref_row, unix)
    # The next ball 9.6 s after the first: the clock re-anchors in its middle (REANCHOR_S = 10 s).
    middle = _stream(tracker32, ref_row, unix + 9.6)
    later = _stream(tracker32, ref_row, unix + 3600.0)
    for preds, shift in ((first, unix), (middle, unix + 9.6), (later, unix + 3600.0)):
        hit, valid, _ = preds[-1]
        assert valid
        np.testing.assert_allclose(hit[:3], ref[-1][0][:3], atol=1e-4)
        assert abs(hit[3] - shift - ref[-1][0][3]) < 1e-4


@pytest.fixture(scope="module")
def long_track32():
    """2 s at 500 Hz in float32 (1000 captures, a ball beside the table) through a Tracker: every Step."""
    t = np.arange(1000) / 500.0
    launch, spin = np.array([-1.5, 2.0, 3.0, 3.0, 0.0, 8.0]), np.array([0.0, 50.0, 0.0])
    states, _ = ppjax.integrate(PARAMS, launch, spin, t)
    z = np.asarray(states)[:, :3] + np.random.default_rng(4).normal(0, 0.002, (len(t), 3))
    tracker = ppjax.Tracker(PARAMS, PLANE, dtype=np.float32)  # a new one shares the compiled step
    preds = [tracker.update(tk, zk) for tk, zk in zip(t, z)]
    steps = jax.device_get([p.step for p in preds])
    return jax.tree.map(lambda *a: np.stack(a), *steps), np.array([p.hit for p in preds])


@pytest.mark.slow  # compile-bound: the float32 Tracker (test_estimator streams in the default set)
def test_tracker_long_track_float32_state_covariances(long_track32):
    """Every capture of the long track is used; the state and spin covariances stay symmetric PD."""
    s, _ = long_track32
    assert s.accepted[N_INIT - 1 :].all()  # no capture gated over the whole track
    for m in (s.state_cov[N_INIT - 1 :], s.spin_cov):
        np.testing.assert_array_equal(m, np.swapaxes(m, -1, -2))
        assert np.linalg.eigvalsh(m.astype(np.float64))[:, 0].min() > 0
    c = s.hit_raw_cov[s.hit_raw_valid].astype(np.float64)  # the unfused c_h: rank 3, positive semi-definite
    assert len(c) > 300
    eig = np.linalg.eigvalsh(c)
    assert np.all(eig[:, 0] >= -1e-5 * eig[:, -1])


@pytest.mark.slow  # compile-bound: the float32 Tracker (test_estimator streams in the default set)
def test_tracker_long_track_float32_fused_covariance(long_track32):
    s, hit = long_track32
    v = s.hit_valid
    assert v.sum() > 300
    assert np.all(np.isfinite(hit[v])) and np.all(np.isfinite(s.hit_cov[v]))
    eig = np.linalg.eigvalsh(s.hit_cov[v].astype(np.float64))
    assert np.all(eig[:, 0] >= -1e-5 * eig[:, -1])


# ------------------------------------------------------------------------------------------------------------
# float32 against float64
# ------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clean_batch32(clean_batch):
    (t, pos, mask), _ = clean_batch
    return run(t, pos, mask, np.float32)


@pytest.mark.slow  # compile-bound: the float32 filter (test_estimator runs it in the default set)
def test_float32_agrees_with_float64(clean_batch, clean_batch32):
    """On realistic shots (100 Hz, 2 mm noise), within F32_TOL: the same decisions, micrometres apart."""
    _, a = clean_batch
    b = clean_batch32
    for field in ("filtered", "accepted", "hit_valid", "hit_raw_valid"):
        np.testing.assert_array_equal(getattr(a.steps, field), getattr(b.steps, field), err_msg=field)
    np.testing.assert_array_equal(a.status, b.status)
    f = a.steps.filtered
    err = np.abs(a.steps.state - b.steps.state)[f]
    assert err[:, :3].max() < F32_TOL["pos"] and err[:, 3:].max() < F32_TOL["vel"]
    v = a.steps.hit_valid
    err = np.abs(a.steps.hit - b.steps.hit)[v]
    assert err[:, :3].max() < F32_TOL["hit_pos"] and err[:, 3].max() < F32_TOL["hit_t"]
    sd = lambda c: np.sqrt(np.diagonal(np.asarray(c, np.float64), axis1=-2, axis2=-1))  # noqa: E731
    assert np.max(np.abs(sd(b.steps.state_cov[f]) / sd(a.steps.state_cov[f]) - 1)) < F32_TOL["std_rel"]


@pytest.mark.slow  # compile-bound: the float32 filter (test_estimator runs it in the default set)
def test_float32_faulted_batch(pool):
    """The float32 program on a batch of faults (one of each row of FAULT_TABLE): every invariant holds."""
    rows = [FAULT_TABLE[name][0](pool) for name in list(FAULT_TABLE)[: N_ROWS * 2]]
    for start in (0, N_ROWS):
        t, pos, mask = pad_rows(rows[start : start + N_ROWS])
        res = run(t, pos, mask, np.float32)
        for i in range(N_ROWS):
            _assert_row_invariants(rows[start + i], row_of(res, i), dtype=np.float32)


# ------------------------------------------------------------------------------------------------------------
# Gradients: one bad trajectory must not poison a fit
# ------------------------------------------------------------------------------------------------------------

NOISE_LEAVES = NOISE_NAMES  # every noise level of FilterConfig, meas_std first


@pytest.mark.slow  # compile-bound: the reverse mode through the filter
def test_gradients_finite_with_a_bad_trajectory(pool):
    """The reverse-mode gradient (`jax.vjp`, as `jax.grad` takes it) of the summed log-likelihood w.r.t. BallParams
    and the noise levels, under jit with traced inputs, on 7 clean shots and one with NaN, inf and 1 m outliers: finite; the good rows are unchanged."""
    rng = np.random.default_rng(5)
    bad = clean_row(pool[BASE])
    for kind, k in (
        ("nan", 10),
        ("inf", 15),
        ("outlier", 20),
        ("burst", 30),
        ("huge", 50),
        ("duplicate", 40),
    ):
        bad = apply_fault(kind, bad, k, rng)
    rows = [clean_row(s) for s in pool[: N_ROWS - 1]] + [bad]
    t, pos, mask = pad_rows(rows)

    @jax.jit
    def loglik_and_grad(params, config, t, pos, mask):
        """Per-row log-likelihoods and the gradient of their sum, from one compiled reverse-mode program."""
        ll, vjp = jax.vjp(lambda p, c: ppjax.ekf(p, t, pos, mask, config=c).loglik, params, config)
        return ll, vjp(jnp.ones_like(ll))

    params = PARAMS.astype(jnp.float64)
    lls = {}
    for gate in (16.27, math.inf):  # the default gate, and calibration's (a traced leaf: one compile)
        config = ppjax.FilterConfig(gate=gate).astype(jnp.float64)
        lls[gate], (g_params, g_config) = loglik_and_grad(params, config, t, pos, mask)
        bad_leaves = [
            k
            for k, v in vars(g_params).items()
            if k not in ("rebound", "residual") and not np.all(np.isfinite(np.asarray(v)))
        ]  # rebound: the static model name, no gradient; residual: None, no learned rebound
        bad_leaves += [k for k in NOISE_LEAVES if not np.isfinite(float(getattr(g_config, k)))]
        assert not bad_leaves, f"non-finite gradient for {bad_leaves} (gate {gate})"
    # The bad row changes nothing in the others' log-likelihood (the same batch shape: the same program).
    config = ppjax.FilterConfig().astype(jnp.float64)
    ll = np.asarray(lls[16.27])
    t0, pos0, mask0 = pad_rows(rows[:-1])
    np.testing.assert_array_equal(
        np.asarray(loglik_and_grad(params, config, t0, pos0, mask0)[0])[:-1], ll[:-1]
    )
    assert np.isfinite(ll[-1])


# ------------------------------------------------------------------------------------------------------------
# Bugs found here, fixed in `ppjax._run`'s capture step and batch result: regression tests
# ------------------------------------------------------------------------------------------------------------


def _two_balls(pool, between):
    """Ball A (20 captures), then `between` (t, pos, mask) arrays, then ball B starting 10 ms after them."""
    a, b = pool[BASE], pool[3]
    ta, pa = a["t"][:20], a["pos"][:20]
    tg, pg, mg = between(ta[-1])
    start = (tg[-1] if len(tg) else ta[-1]) + 0.01
    tb = b["t"][:40] - b["t"][0] + start
    row = (np.r_[ta, tg, tb], np.r_[pa, pg, b["pos"][:40]], np.r_[np.ones(20, bool), mg, np.ones(40, bool)])
    ref = (tb, b["pos"][:40], np.ones(40, bool))
    return row, ref


@pytest.mark.parametrize("kind", ["masked", "nan"])
def test_gap_of_missing_captures_restarts(pool, kind):
    between = lambda t_end: (  # noqa: E731
        t_end + 0.01 * np.arange(1, 31),
        np.full((30, 3), np.nan) if kind == "nan" else np.zeros((30, 3)),
        np.full(30, kind == "nan"),
    )
    row, ref = _two_balls(pool, between)
    res = run(*pad_rows([row, ref]))
    assert res.n_restarts[0] == 1
    assert res.n_rejected[0] == 0, f"{res.n_rejected[0]} captures of the second ball rejected"


def test_masked_timestamps_are_ignored(pool):
    t, p, m = clean_row(pool[BASE])
    m[30], t[30] = False, 1e6  # an absent capture: its timestamp means nothing
    res = run(*pad_rows([(t, p, m)]))
    s = row_of(res, 0).steps
    assert np.all(np.isfinite(s.state[s.filtered]))
    assert res.n_out_of_order[0] == 0 and res.n_restarts[0] == 0


def test_gap_while_initialising_drops_stale_captures(pool):
    ref = tuple(a[:40] for a in clean_row(pool[3]))
    lone = (np.r_[-1.0, ref[0]], np.r_[[[0.5, 0.5, 0.5]], ref[1]], np.r_[True, ref[2]])  # 1 s before the ball
    res = run(*pad_rows([lone, ref]))
    assert res.n_rejected[0] == 0, f"{res.n_rejected[0]} captures of the ball rejected"
    assert res.n_used[0] == res.n_used[1]


def test_duplicate_while_initialising_is_counted(pool):
    t, p, m = apply_fault("duplicate", clean_row(pool[BASE]), 1, np.random.default_rng(0))
    res = run(*pad_rows([(t, p, m)]))
    accounted = res.n_used[0] + res.n_rejected[0] + res.n_missing[0] + res.n_out_of_order[0] + (N_INIT - 1)
    assert accounted == m.sum()


def test_float32_hit_time_on_an_absolute_clock(clean_batch):
    (t, pos, mask), a = clean_batch
    unix = 1.7e9 + 0.123456  # t stays float64 (the input's clock); pos in float32 sets the computation
    b = jax.device_get(ppjax.track(PARAMS, t + unix, pos.astype(np.float32), mask, PLANE))
    v = a.steps.hit_valid
    np.testing.assert_array_equal(b.steps.hit_valid, v)
    err = np.abs(np.asarray(b.steps.hit[..., 3], np.float64) - unix - a.steps.hit[..., 3])[v]
    assert err.max() < F32_TOL["hit_t"]
