"""Tests of ppjax._data.sets: the Trajectories container, the NPZ round trip, the loaders, real data, bad files."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ppjax._data import sets as _data
from ppjax._data.sets import (
    GAP_FACTOR,
    LoadReport,
    Trajectories,
    load_trajectories,
    save_trajectories,
    stack_trajectories,
)

HERE = Path(__file__).resolve().parent
BAD = HERE / "bad_files"
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SPINDOE = SHARED / "spindoe" / "trajectories"
MPI = SHARED / "mpi_ball_prediction"


def _random_set(rng, n=5, with_optional=True):
    lengths = rng.integers(0, 12, size=n)
    lengths[0] = 12
    items, states = [], []
    for k in lengths:
        t = np.sort(rng.uniform(0, 1, k))
        items.append((t, rng.normal(size=(k, 3))))
        states.append(rng.normal(size=(k, 6)))
    extras = {}
    if with_optional:
        extras = dict(
            spin=rng.normal(size=(n, 3)) * 100,
            plane=np.array([1.0, 0.0, 0.0, 2.0]),
            true_state=states,
            true_spin=rng.normal(size=(n, 3)),
            true_hit=rng.normal(size=(n, 4)),
        )
    return stack_trajectories(items, [f"traj/{i}" for i in range(n)], **extras), items


def _assert_same(a: Trajectories, b: Trajectories):
    assert len(a) == len(b)
    for key in ("t", "pos", "mask", "spin", "plane", "true_state", "true_spin", "true_hit"):
        x, y = getattr(a, key), getattr(b, key)
        assert (x is None) == (y is None), key
        if x is not None:
            assert x.dtype == y.dtype, key
            np.testing.assert_array_equal(x, y, err_msg=key)
    assert list(a.names) == list(b.names)


# ------------------------------------------------------------------------------------------------------------
# Container and stacking
# ------------------------------------------------------------------------------------------------------------


def test_stack_pads_and_masks():
    t0, p0 = np.array([0.0, 0.1, 0.2]), np.arange(9.0).reshape(3, 3)
    t1, p1 = np.array([5.0]), np.ones((1, 3))
    tr = stack_trajectories([(t0, p0), (t1, p1), (np.zeros(0), np.zeros((0, 3)))])
    assert len(tr) == 3
    assert tr.t.shape == (3, 3) and tr.pos.shape == (3, 3, 3) and tr.mask.shape == (3, 3)
    assert tr.t.dtype == np.float64 and tr.pos.dtype == np.float64 and tr.mask.dtype == bool
    np.testing.assert_array_equal(tr.lengths, [3, 1, 0])
    np.testing.assert_array_equal(tr.t[1], [5.0, 5.0, 5.0])  # padded with the last valid time
    np.testing.assert_array_equal(tr.t[2], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(tr.pos[1, 1:], 0.0)
    assert list(tr.names) == ["000", "001", "002"]
    assert np.isfinite(tr.t).all()


def test_stack_pad_to_and_ragged_truth():
    tr = stack_trajectories(
        [(np.arange(2.0), np.zeros((2, 3)))], ["a"], true_state=[np.ones((2, 6))], pad_to=5
    )
    assert tr.t.shape == (1, 5) and tr.true_state.shape == (1, 5, 6)
    np.testing.assert_array_equal(tr.true_state[0, 2:], 0.0)
    with pytest.raises(ValueError, match="pad_to"):
        stack_trajectories([(np.arange(3.0), np.zeros((3, 3)))], pad_to=2)
    with pytest.raises(ValueError, match="item 0"):
        stack_trajectories([(np.arange(3.0), np.zeros((2, 3)))])
    with pytest.raises(ValueError, match="names"):
        stack_trajectories([(np.arange(3.0), np.zeros((3, 3)))], ["a", "b"])


def test_empty_set():
    tr = stack_trajectories([])
    assert len(tr) == 0 and tr.t.shape == (0, 0) and tr.pos.shape == (0, 0, 3)
    assert "0 trajectories" in tr.describe()


@pytest.mark.parametrize(
    "field, value, expected",
    [
        ("pos", np.zeros((2, 4, 2)), r"Trajectories.pos: expected shape \(N, T, 3\)"),
        ("mask", np.zeros((2, 3), bool), r"Trajectories.mask: expected shape \(N, T\)"),
        ("names", np.array(["a"]), r"Trajectories.names: expected shape \(N,\)"),
        ("spin", np.zeros((3, 3)), r"Trajectories.spin: expected shape \(N, 3\)"),
        ("plane", np.zeros(3), r"Trajectories.plane: expected shape \(4,\) or \(N, 4\)"),
        ("true_state", np.zeros((2, 4, 3)), r"Trajectories.true_state: expected shape \(N, T, 6\)"),
        ("true_spin", np.zeros(3), r"Trajectories.true_spin: expected shape \(N, 3\)"),
        ("true_hit", np.zeros((2, 3)), r"Trajectories.true_hit: expected shape \(N, 4\)"),
        ("report", (LoadReport("a", 1, 1),), r"Trajectories.report: expected \(\) or 2"),
    ],
)
def test_post_init_validates_shapes(field, value, expected):
    kwargs = dict(t=np.zeros((2, 4)), pos=np.zeros((2, 4, 3)), mask=np.ones((2, 4), bool), names=["a", "b"])
    kwargs[field] = value
    with pytest.raises(ValueError, match=expected):
        Trajectories(**kwargs)
    with pytest.raises(ValueError, match=r"Trajectories.t: expected shape \(N, T\)"):
        Trajectories(t=np.zeros(4), pos=np.zeros((1, 4, 3)), mask=np.ones((1, 4)), names=["a"])


def test_select_keeps_fields_consistent():
    rng = np.random.default_rng(0)
    tr, _ = _random_set(rng, n=6)
    tr = Trajectories(**{**tr.__dict__, "plane": np.tile([0.0, 1.0, 0.0, 1.0], (6, 1))})
    reports = tuple(LoadReport(str(n), 1, 1) for n in tr.names)
    tr = Trajectories(**{**tr.__dict__, "report": reports})
    sub = tr.select([4, 1])
    assert len(sub) == 2 and list(sub.names) == ["traj/4", "traj/1"]
    for key in ("t", "pos", "mask", "spin", "plane", "true_state", "true_spin", "true_hit"):
        np.testing.assert_array_equal(getattr(sub, key), getattr(tr, key)[[4, 1]])
    assert [r.name for r in sub.report] == ["traj/4", "traj/1"]
    assert len(tr.select(2)) == 1
    assert len(tr.select(slice(1, None, 2))) == 3
    assert list(tr.select(tr.lengths > 100).names) == []
    shared = _random_set(rng, n=3)[0]
    np.testing.assert_array_equal(shared.select([0]).plane, shared.plane)  # a (4,) plane stays shared


# ------------------------------------------------------------------------------------------------------------
# NPZ
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("with_optional", [True, False])
def test_npz_round_trip(tmp_path, with_optional):
    tr, _ = _random_set(np.random.default_rng(1), with_optional=with_optional)
    path = tmp_path / "set.npz"
    assert save_trajectories(tr, path) == path
    with np.load(path, allow_pickle=False) as data:
        keys = set(data.files)
        assert data["names"].dtype.kind == "U"
    expected = {"t", "pos", "mask", "names"}
    if with_optional:
        expected |= {"spin", "plane", "true_state", "true_spin", "true_hit"}
    assert keys == expected
    back = load_trajectories(path)
    _assert_same(tr, back)
    assert len(back.report) == len(tr)
    assert [r.n_kept for r in back.report] == list(tr.lengths)


def test_npz_without_suffix_is_sniffed(tmp_path):
    tr, _ = _random_set(np.random.default_rng(2), n=2, with_optional=False)
    path = save_trajectories(tr, tmp_path / "set.data")
    assert path.name == "set.data"  # no .npz appended
    _assert_same(tr, load_trajectories(path))


def test_save_is_atomic(tmp_path, monkeypatch):
    tr, _ = _random_set(np.random.default_rng(3), n=3)
    path = tmp_path / "set.npz"
    save_trajectories(tr, path)
    save_trajectories(tr.select([0]), path)  # replacing an existing file works
    assert len(load_trajectories(path)) == 1
    before = path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set.npz"]

    def failing_write(fh, arrays):
        fh.write(b"PK\x03\x04 half written")
        raise KeyboardInterrupt("simulated interruption")

    monkeypatch.setattr(_data, "_write_npz", failing_write)
    with pytest.raises(KeyboardInterrupt):
        save_trajectories(tr, path)
    assert path.read_bytes() == before  # the old file survives untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set.npz"]  # no temporary file left
    with pytest.raises(KeyboardInterrupt):
        save_trajectories(tr, tmp_path / "new.npz")
    assert not (tmp_path / "new.npz").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["set.npz"]


@settings(max_examples=25, deadline=None)
@given(
    lengths=st.lists(st.integers(0, 20), min_size=0, max_size=6),
    seed=st.integers(0, 2**16),
)
def test_npz_round_trip_property(tmp_path_factory, lengths, seed):
    rng = np.random.default_rng(seed)
    items = [(np.cumsum(rng.uniform(1e-3, 1e-2, k)), rng.normal(size=(k, 3))) for k in lengths]
    tr = stack_trajectories(items, [f"n{i}é" for i in range(len(items))])
    path = tmp_path_factory.mktemp("npz") / "p.npz"
    save_trajectories(tr, path)
    back = load_trajectories(path)
    _assert_same(tr, back)
    np.testing.assert_array_equal(back.lengths, lengths)


# ------------------------------------------------------------------------------------------------------------
# CSV and folders
# ------------------------------------------------------------------------------------------------------------


def test_csv_header_in_any_order_and_semicolons(tmp_path):
    a = tmp_path / "a.csv"
    a.write_text("z,t,y,x\r\n1.0,0.0,0.5,0.1\r\n\r\n1.1,0.01,0.6,0.2\r\n")  # CRLF and a blank line
    tr = load_trajectories(a)
    assert list(tr.names) == ["a"]
    np.testing.assert_allclose(tr.t[0], [0.0, 0.01])
    np.testing.assert_allclose(tr.pos[0], [[0.1, 0.5, 1.0], [0.2, 0.6, 1.1]])
    b = tmp_path / "b.csv"
    b.write_text("0.0;0.1;0.5;1.0\n0.01;0.2;0.6;1.1\n")  # no header: t, x, y, z
    np.testing.assert_allclose(load_trajectories(b).pos[0], [[0.1, 0.5, 1.0], [0.2, 0.6, 1.1]])
    c = tmp_path / "c.csv"
    c.write_text("\ufefftime;x;y;z;camera\n0.0;1;2;3;left\n")  # BOM, alias, extra column ignored
    np.testing.assert_allclose(load_trajectories(c).pos[0, 0], [1, 2, 3])


def test_csv_quirks_fixed_and_counted(tmp_path):
    path = tmp_path / "quirky.csv"
    path.write_text(
        "t,x,y,z\n"
        "0.000,0.0,0,1\n"
        "0.010,1.0,0,1\n"
        "0.010,9.0,0,1\n"  # duplicated time: dropped, the first one kept
        "0.030,3.0,0,1\n"
        "0.020,2.0,0,1\n"  # out of order: sorted
        "0.040,nan,0,1\n"  # non-finite: dropped
        "0.050,5.0,inf,1\n"  # non-finite: dropped
        "0.060,6.0,0,1\n"
        "0.200,7.0,0,-0.5\n"  # a gap, and the ball below the table: kept
    )
    tr = load_trajectories(path)
    (rep,) = tr.report
    assert rep.n_raw == 9 and rep.n_kept == 6
    assert rep.duplicates_dropped == 1
    assert rep.reordered == 1
    assert rep.nonfinite_dropped == 2
    assert rep.gaps == 1 and rep.max_gap == pytest.approx(0.14)
    assert not rep.clean
    np.testing.assert_allclose(tr.t[0], [0.0, 0.01, 0.02, 0.03, 0.06, 0.2])
    np.testing.assert_allclose(tr.pos[0, :, 0], [0.0, 1.0, 2.0, 3.0, 6.0, 7.0])
    assert tr.pos[0, -1, 2] == -0.5
    summary = rep.summary()
    for fragment in ("6/9", "1 duplicated", "1 out-of-order", "2 non-finite", "1 gap"):
        assert fragment in summary
    text = tr.describe()
    assert "duplicated timestamps in 1 (1 dropped)" in text and "non-finite rows in 1 (2 dropped)" in text


def test_reorder_counts_each_misplaced_sample(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("".join(f"{t};0;0;0\n" for t in (0.05, 0.01, 0.02, 0.03, 0.04, 0.06)))
    (rep,) = load_trajectories(path).report
    assert rep.reordered == 4 and rep.duplicates_dropped == 0


def test_short_trajectories_are_kept(tmp_path):
    folder = tmp_path / "set"
    folder.mkdir()
    (folder / "000.csv").write_text("t,x,y,z\n")  # header only: 0 samples
    (folder / "001.csv").write_text("0.0,1,2,3\n")
    (folder / "002.csv").write_text("nan,1,2,3\n0.1,nan,2,3\n")  # all rows dropped
    (folder / "003.csv").write_text("".join(f"{0.01 * i},0,0,0\n" for i in range(5)))
    tr = load_trajectories(folder, min_samples=3)
    assert list(tr.names) == ["000", "001", "002", "003"]  # N files in, N rows out
    np.testing.assert_array_equal(tr.lengths, [0, 1, 0, 5])
    assert [bool(r.notes) for r in tr.report] == [True, True, True, False]
    assert "min_samples=3" in tr.report[0].notes[0]
    assert tr.report[2].nonfinite_dropped == 2


def test_folder_with_spin_index(tmp_path):
    folder = tmp_path / "spin"
    folder.mkdir()
    for i in (0, 1, 7):
        (folder / f"{i:03d}.csv").write_text(f"0.0;{i};0;0\n0.007;{i};0;0\n")
    (folder / "index.csv").write_text("traj_file,x_spin,y_spin,z_spin\n7,1,2,3\n0,-1,-2,-3\n")
    tr = load_trajectories(folder)
    assert list(tr.names) == ["000", "001", "007"]
    np.testing.assert_array_equal(tr.spin[0], [-1, -2, -3])
    assert np.isnan(tr.spin[1]).all() and "spin is NaN" in tr.report[1].notes[0]
    np.testing.assert_array_equal(tr.spin[2], [1, 2, 3])
    assert tr.report[2].index == (("x_spin", 1.0), ("y_spin", 2.0), ("z_spin", 3.0))


def test_folder_of_folders_with_launcher_index(tmp_path):
    for sub, n, motor in (("b_top", 2, 1800.0), ("a_back", 1, 350.0)):
        (tmp_path / sub).mkdir()
        for i in range(n):
            (tmp_path / sub / f"{i:03d}.csv").write_text("t,x,y,z\n0.0,0,0,1\n0.0056,0.03,0,1\n")
        rows = "".join(f"{i:03d},0.5,0.5,{motor}\n" for i in range(n))
        (tmp_path / sub / "index.csv").write_text("traj_file,launch_phi,launch_theta,motor_top_left\n" + rows)
    (tmp_path / "notes").mkdir()  # a subfolder without CSV files is ignored
    (tmp_path / "notes" / "readme.txt").write_text("hello")
    tr = load_trajectories(tmp_path)
    assert list(tr.names) == ["a_back/000", "b_top/000", "b_top/001"]
    assert tr.spin is None
    assert dict(tr.report[1].index)["motor_top_left"] == 1800.0
    assert all(r.clean for r in tr.report)


def test_index_errors_name_file_and_line(tmp_path):
    (tmp_path / "000.csv").write_text("0,0,0,0\n")
    index = tmp_path / "index.csv"
    index.write_text("name,x_spin\n0,1\n")
    with pytest.raises(ValueError, match=r"index\.csv: line 1: header lacks column\(s\) 'traj_file'"):
        load_trajectories(tmp_path)
    index.write_text("traj_file,x_spin,y_spin,z_spin\n0,1,2,3\n0,1,2,3\n")
    with pytest.raises(ValueError, match=r"index\.csv: line 3: traj_file '0' appears twice"):
        load_trajectories(tmp_path)
    index.write_text("traj_file,x_spin,y_spin,z_spin\n0,1,fast,3\n")
    with pytest.raises(ValueError, match=r"index\.csv: line 2: non-numeric field 'fast' in column 'y_spin'"):
        load_trajectories(tmp_path)
    index.write_text("traj_file,x_spin,y_spin,z_spin\n0,1,2,3\n5,1,2,3\n")
    with pytest.warns(UserWarning, match="line 3"):
        load_trajectories(tmp_path)


def test_missing_path_and_empty_folder(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_trajectories(tmp_path / "nope.csv")
    with pytest.raises(ValueError, match="no trajectory CSV files"):
        load_trajectories(tmp_path)


# ------------------------------------------------------------------------------------------------------------
# Bad-file corpus
# ------------------------------------------------------------------------------------------------------------

# file name -> (1-based line number the message must give, or None for NPZ files; a fragment of the message)
BAD_FILES = {
    "truncated.npz": (None, "truncated or corrupt"),
    "corrupt_zip.npz": (None, "cannot be read"),
    "not_a_zip.npz": (None, "not a valid NPZ file"),
    "unknown_key.npz": (None, "unknown key 'velocity'"),
    "missing_key.npz": (None, "missing required key 'mask'"),
    "wrong_shape.npz": (None, "Trajectories.pos: expected shape (N, T, 3)"),
    "empty.csv": (1, "empty file"),
    "blank_lines.csv": (1, "empty file"),
    "tab.csv": (1, "tab-separated"),
    "whitespace.csv": (1, "whitespace-separated"),
    "single_column.csv": (1, "a single column"),
    "three_columns.csv": (1, "expected 4 fields"),
    "missing_column.csv": (1, "header lacks column(s) 'z'"),
    "duplicate_column.csv": (1, "column 'x' twice"),
    "decimal_comma.csv": (1, "decimal comma"),
    "bad_first_row.csv": (1, "non-numeric field 'zero' in column 'x'"),
    "nonnumeric.csv": (5, "non-numeric field 'O.716' in column 'y'"),
    "nonnumeric_header.csv": (4, "non-numeric field 'oops' in column 'y'"),
    "empty_field.csv": (3, "empty field in column 'x'"),
    "ragged.csv": (4, "expected 4 fields separated by ',', found 3"),
    "ragged_extra.csv": (2, "expected 4 fields separated by ';', found 5"),
    "binary.csv": (3, "not UTF-8"),
}


def test_bad_corpus_is_listed():
    present = {p.name for p in BAD.iterdir() if p.suffix in (".csv", ".npz")}
    assert present == set(BAD_FILES)


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_file_raises_value_error(name):
    line, fragment = BAD_FILES[name]
    path = BAD / name
    with pytest.raises(ValueError) as info:
        load_trajectories(path)
    message = str(info.value)
    assert str(path) in message
    assert fragment in message
    if line is not None:
        assert f"line {line}:" in message


def test_bad_file_inside_a_folder_names_it(tmp_path):
    (tmp_path / "000.csv").write_text("0,0,0,0\n")
    (tmp_path / "001.csv").write_bytes((BAD / "ragged.csv").read_bytes())
    with pytest.raises(ValueError, match=r"001\.csv: line 4:"):
        load_trajectories(tmp_path)


def test_corrupt_zip_is_really_a_zip():
    # The corrupt file must fail in the data, not in the zip structure, to test that path of the loader.
    with zipfile.ZipFile(BAD / "corrupt_zip.npz") as z:
        assert "t.npy" in z.namelist()


# ------------------------------------------------------------------------------------------------------------
# The real data sets in ../shared/data (README.md there)
# ------------------------------------------------------------------------------------------------------------


def _need(path: Path):
    if not path.is_dir():
        pytest.skip(f"real data not found at {path} (a fresh clone has no ../shared/data)")


@pytest.fixture(scope="module")
def spindoe():
    _need(SPINDOE)
    return load_trajectories(SPINDOE)


@pytest.fixture(scope="module")
def mpi():
    _need(MPI)
    return load_trajectories(MPI)


def test_spindoe_counts(spindoe):
    tr = spindoe
    assert len(tr) == 232
    assert tr.spin.shape == (232, 3) and np.isfinite(tr.spin).all()
    assert all(len(n) == 3 and n.isdigit() for n in tr.names)
    assert int(tr.names[-1]) == 294  # ids 0..294 with gaps
    lengths = tr.lengths
    assert (lengths.min(), lengths.max(), np.median(lengths)) == (25, 317, 59)
    n_raw = np.array([r.n_raw for r in tr.report])
    assert (n_raw.min(), n_raw.max(), np.median(n_raw)) == (25, 317, 59)
    norms = np.linalg.norm(tr.spin, axis=1)
    assert 195 < np.median(norms) < 215 and (norms > 1000).sum() == 7


def test_spindoe_quirks(spindoe):
    rep = spindoe.report
    dup = {r.name: r.duplicates_dropped for r in rep if r.duplicates_dropped}
    assert dup == {"056": 1, "109": 1, "167": 1, "282": 1}
    assert sum(r.reordered for r in rep) == 0 and sum(r.nonfinite_dropped for r in rep) == 0
    dt = np.concatenate([np.diff(spindoe.t[i][spindoe.mask[i]]) for i in range(len(spindoe))])
    assert np.median(dt) == pytest.approx(0.007)
    # Dropped frames: 18 files have a gap of 35-95 ms (the README says 19), 23 have a step over 3x median
    # (the 5 more have one of 27-28 ms). Steps of exactly 3 x 7 ms = 21 ms do not count.
    big = [r for r in rep if r.max_gap >= 0.035 - 1e-9]
    assert len(big) == 18
    assert min(r.max_gap for r in big) == pytest.approx(0.035) and max(
        r.max_gap for r in big
    ) == pytest.approx(0.095)
    assert GAP_FACTOR == 3.0
    assert sum(1 for r in rep if r.gaps) == 23
    assert sum(r.gaps for r in rep) == 36
    # Balls that fall off the table are kept: z down to -0.575 m in 19 trajectories below -0.1 m.
    zmin = np.array([spindoe.pos[i, : spindoe.lengths[i], 2].min() for i in range(len(spindoe))])
    assert zmin.min() == pytest.approx(-0.575) and (zmin < -0.1).sum() == 19
    assert "232 trajectories" in spindoe.describe()


def test_spindoe_parent_folder_recurses(spindoe):
    tr = load_trajectories(SPINDOE.parent)  # spindoe/ holds trajectories/ and img/
    assert len(tr) == 232 and tr.names[0] == "trajectories/000"
    np.testing.assert_array_equal(tr.spin, spindoe.spin)


def test_mpi_counts(mpi):
    tr = mpi
    assert len(tr) == 88
    folders = [n.split("/")[0] for n in tr.names]
    counts = {f: folders.count(f) for f in sorted(set(folders))}
    assert counts == {
        "mn5008_backspin": 15,
        "mn5008_no_spin": 10,
        "mn5008_topspin": 15,
        "no_spin_robot_simple": 48,
    }
    assert tr.spin is None
    assert (tr.lengths.min(), tr.lengths.max()) == (87, 171)
    dts = [np.diff(tr.t[i][tr.mask[i]]) for i in range(len(tr))]
    median_dt = np.median(np.concatenate(dts))
    assert 0.0055 < median_dt < 0.0057  # ~180 Hz
    durations = np.array([tr.t[i, tr.lengths[i] - 1] - tr.t[i, 0] for i in range(len(tr))])
    # README: 0.5-0.9 s; measured 0.483 (topspin) to 0.944 s (no_spin_robot_simple).
    assert 0.48 < durations.min() < 0.49 and 0.94 < durations.max() < 0.95
    rate = (tr.lengths - 1) / durations  # mean rate, lowered by dropped frames (backspin/014: 149 Hz)
    assert rate.max() < 181 and rate.min() > 145 and np.median(rate) > 175
    rep = tr.report
    assert sum(r.duplicates_dropped + r.reordered + r.nonfinite_dropped for r in rep) == 0
    assert sum(1 for r in rep if r.gaps) == 8
    # The launcher settings are kept, constant within a folder.
    for f in counts:
        settings_ = {r.index for r in rep if r.name.startswith(f + "/")}
        assert len(settings_) == 1
        assert {k for k, _ in next(iter(settings_))} == {
            "launch_phi",
            "launch_theta",
            "motor_top_left",
            "motor_top_right",
            "motor_bottom",
        }
    # Balls travel +x from ~0 to ~2.8 m.
    x = [tr.pos[i, : tr.lengths[i], 0] for i in range(len(tr))]
    assert all(a[-1] > a[0] + 2.0 for a in x)


def test_real_data_npz_round_trip(spindoe, tmp_path):
    path = save_trajectories(spindoe, tmp_path / "spindoe.npz")
    assert os.path.getsize(path) < 2_000_000
    _assert_same(spindoe, load_trajectories(path))


def test_atomic_writes_get_the_mode_of_a_plain_write(tmp_path):
    # mkstemp alone creates 0600 files: parameter files must stay readable by the other users of the robot.
    import ppjax

    umask = os.umask(0o022)
    try:
        ppjax.save_params(ppjax.BallParams(), tmp_path / "p.json")
        assert (tmp_path / "p.json").stat().st_mode & 0o777 == 0o644
        os.chmod(tmp_path / "p.json", 0o640)  # an existing file keeps its mode
        ppjax.save_params(ppjax.BallParams(), tmp_path / "p.json")
        assert (tmp_path / "p.json").stat().st_mode & 0o777 == 0o640
    finally:
        os.umask(umask)
    assert [p.name for p in tmp_path.iterdir()] == ["p.json"]  # no temporary left behind
