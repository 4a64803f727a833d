"""benchmarks/get_data.py: the public recordings' upstream files, converted into the layout `--data` reads.

The upstream files are rebuilt from the shared copy of the recordings (../shared/data, its README.md): a zip of
spindoe/trajectories laid out as SpinDOE's, and HDF5 files `originals/<i>/{time_stamps, positions,
launch_param}` from the MPI CSVs, with the time stamps in seconds, microseconds or nanoseconds. Converted back,
every file is byte for byte the shared one, and `ppjax.load_trajectories` reads the same sets from both. Those
tests skip where ../shared/data (a fresh clone has none) or h5py is absent; the errors are tested on small files.
"""

from __future__ import annotations

import importlib.util
import io
import sys
import urllib.error
import zipfile
from pathlib import Path

import numpy as np
import pytest

import ppjax

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SPINDOE = SHARED / "spindoe" / "trajectories"
MPI = SHARED / "mpi_ball_prediction"

_spec = importlib.util.spec_from_file_location("get_data", ROOT / "benchmarks" / "get_data.py")
get_data = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(get_data)

need_shared = pytest.mark.skipif(
    not (SPINDOE.is_dir() and MPI.is_dir()),
    reason=f"the shared recordings are not at {SHARED} (a fresh clone has no ../shared/data)",
)


def _h5py():
    return pytest.importorskip("h5py", reason="h5py is not installed (pip install 'ppjax[data]')")


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*.csv"))}


def _run(capsys, *argv) -> tuple[int, str]:
    rc = get_data.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return rc, captured.out + captured.err


# --------------------------------------------------------------------------------------------------------------
# Upstream files rebuilt from the shared copy
# --------------------------------------------------------------------------------------------------------------


def spindoe_zip(dest: Path) -> Path:
    """SpinDOE's trajectories.zip as its reader expects it (`trajectories/NNN.csv`, `trajectories/index.csv`),
    with the entries a zip made on a Mac also carries, which the conversion leaves out."""
    path = dest / "trajectories.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("trajectories/", b"")
        for p in sorted(SPINDOE.iterdir()):
            zf.write(p, f"trajectories/{p.name}")
        zf.writestr("__MACOSX/trajectories/._000.csv", b"\x00\x05\x16\x07")
    return path


def mpi_hdf5(dest: Path, unit: str) -> None:
    """The four HDF5 files from the MPI CSVs: time stamps as floats in seconds, or integers in `unit`."""
    h5py = _h5py()
    for name in get_data.MPI_SETS:
        folder = MPI / name
        index = np.loadtxt(folder / "index.csv", delimiter=",", skiprows=1, ndmin=2)
        with h5py.File(dest / f"{name}.hdf5", "w") as f:
            group = f.create_group("originals")
            for row in index:
                number = int(row[0])
                data = np.loadtxt(folder / f"{number:03d}.csv", delimiter=",", skiprows=1, ndmin=2)
                t = data[:, 0]
                stamps = t if unit == "s" else np.rint(t * get_data.TIME_UNITS[unit]).astype(np.int64)
                g = group.create_group(str(number))
                g.create_dataset("time_stamps", data=stamps)
                g.create_dataset("positions", data=data[:, 1:])
                g.create_dataset("velocities", data=np.zeros_like(data[:, 1:]))  # upstream has them; unused
                g.create_dataset("launch_param", data=row[1:])


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The sets converted from rebuilt upstream files (MPI time stamps in seconds; SpinDOE alone without h5py):
    the output folder."""
    if not (SPINDOE.is_dir() and MPI.is_dir()):
        pytest.skip(f"the shared recordings are not at {SHARED}")
    downloads, out = tmp_path_factory.mktemp("downloads"), tmp_path_factory.mktemp("out") / "data"
    spindoe_zip(downloads)
    sets = "spindoe"
    try:
        import h5py  # noqa: F401
    except ImportError:
        pass
    else:
        mpi_hdf5(downloads, "s")
        (downloads / "LICENSE").write_bytes((MPI / "LICENSE").read_bytes())
        sets = "spindoe,mpi"
    assert get_data.main(["--out", str(out), "--from", str(downloads), "--sets", sets]) == 0
    return out


@need_shared
def test_spindoe_round_trip(converted):
    """The zip unpacked is the shared folder byte for byte (the Mac entries and the folder entry left out)."""
    got = _files(converted / "spindoe" / "trajectories")
    assert got == _files(SPINDOE)
    assert len(got) == 233  # 232 trajectories and index.csv
    assert sorted(p.name for p in (converted / "spindoe").iterdir()) == ["SOURCE.txt", "trajectories"]


@need_shared
def test_mpi_round_trip(converted):
    _h5py()
    got, want = _files(converted / "mpi_ball_prediction"), _files(MPI)
    assert got.keys() == want.keys() and len(got) == 88 + 4
    assert [k for k in got if got[k] != want[k]] == []
    assert (converted / "mpi_ball_prediction" / "LICENSE").read_bytes() == (MPI / "LICENSE").read_bytes()


@need_shared
@pytest.mark.parametrize("unit", ["us", "ns"])
def test_mpi_integer_time_stamps(tmp_path, capsys, unit):
    """Integer stamps in microseconds or nanoseconds come out as the same seconds, their unit found from their
    spacing or named with --time-unit."""
    _h5py()
    mpi_hdf5(tmp_path, unit)
    for i, option in enumerate([[], ["--time-unit", unit]]):
        out = tmp_path / f"out{i}"
        rc, text = _run(capsys, "--out", out, "--from", tmp_path, "--sets", "mpi", *option)
        assert rc == 0, text
        assert _files(out / "mpi_ball_prediction") == _files(MPI)


@need_shared
def test_loaders_read_the_same_sets(converted):
    """What the benchmarks read (`ppjax.load_trajectories` on each set's folder) is the same from both copies."""
    for folder in ("spindoe", "mpi_ball_prediction"):
        if not (converted / folder).exists():
            continue  # no h5py: test_mpi_round_trip says so
        a, b = ppjax.load_trajectories(converted / folder), ppjax.load_trajectories(SHARED / folder)
        assert (
            list(a.names) == list(b.names) and len(a) == {"spindoe": 232, "mpi_ball_prediction": 88}[folder]
        )
        for key in ("t", "pos", "mask", "spin"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=f"{folder}: {key}")


@need_shared
def test_urls_are_the_shared_snapshots():
    """The URLs are pinned to the snapshots the shared copy names in its SOURCE.txt files."""
    assert get_data.SPINDOE_COMMIT in (SHARED / "spindoe" / "SOURCE.txt").read_text()
    assert get_data.MPI_COMMIT in (MPI / "SOURCE.txt").read_text()
    urls = [get_data.raw_url(r, c, p) for _, r, c, p in get_data.downloads(["spindoe", "mpi"])]
    assert urls[0].endswith(
        f"/cogsys-tuebingen/spindoe/{get_data.SPINDOE_COMMIT}/data/trajectories/trajectories.zip"
    )
    assert {u.rsplit("/", 1)[1] for u in urls[1:5]} == {f"{n}.hdf5" for n in get_data.MPI_SETS}
    assert {p.name for p in MPI.iterdir() if p.is_dir()} == set(get_data.MPI_SETS)


# --------------------------------------------------------------------------------------------------------------
# Downloads and errors (small files, no shared copy needed)
# --------------------------------------------------------------------------------------------------------------


def small_zip(path, index: str, files: dict[str, str], folder: str = "trajectories/"):
    if isinstance(path, Path):
        path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr(f"{folder}index.csv", index)
        for name, text in files.items():
            zf.writestr(folder + name, text)
    return path


SMALL_INDEX = "traj_file,x_spin,y_spin,z_spin\n0,1.5,-2.0,3.0\n7,0.0,0.0,0.0\n"
SMALL_FILES = {"000.csv": "0.000;0.0;0.0;0.3\n0.007;0.0;-0.1;0.3\n", "007.csv": "0.000;0.1;0.0;0.2\n"}


def test_zip_at_any_depth(tmp_path, capsys):
    """The numbered CSVs beside index.csv are taken from whatever folder of the zip holds them, bytes unchanged;
    other files (and a path that would leave the output folder) are not written."""
    src = tmp_path / "dl"
    src.mkdir()
    small_zip(
        src / "trajectories.zip", SMALL_INDEX, {**SMALL_FILES, "notes.txt": "x"}, folder="data/trajectories/"
    )
    with zipfile.ZipFile(src / "trajectories.zip", "a") as zf:
        zf.writestr("../../escape.csv", "0;0;0;0\n")
    rc, text = _run(capsys, "--out", tmp_path / "out", "--from", src, "--sets", "spindoe")
    assert rc == 0, text
    folder = tmp_path / "out" / "spindoe" / "trajectories"
    assert sorted(p.name for p in folder.iterdir()) == ["000.csv", "007.csv", "index.csv"]
    assert (folder / "index.csv").read_text() == SMALL_INDEX and (
        folder / "007.csv"
    ).read_text() == SMALL_FILES["007.csv"]
    assert not (tmp_path / "escape.csv").exists()
    assert "spindoe: 2 trajectories" in text and "the pinned snapshot holds 232" in text
    tr = ppjax.load_trajectories(tmp_path / "out" / "spindoe")
    np.testing.assert_array_equal(tr.spin, [[1.5, -2.0, 3.0], [0.0, 0.0, 0.0]])


@pytest.mark.parametrize(
    ("index", "files", "message"),
    [
        (
            SMALL_INDEX,
            {"000.csv": SMALL_FILES["000.csv"]},
            "index.csv names trajectory 7, whose 007.csv is absent",
        ),
        ("traj_file,spin\n0,1\n", SMALL_FILES, "index.csv's header is traj_file,spin"),
        (
            "traj_file,x_spin,y_spin,z_spin\nzero,1,2,3\n",
            SMALL_FILES,
            "line 2: traj_file 'zero' is not a number",
        ),
    ],
)
def test_zip_errors(tmp_path, capsys, index, files, message):
    src = tmp_path / "dl"
    src.mkdir()
    small_zip(src / "trajectories.zip", index, files)
    rc, text = _run(capsys, "--out", tmp_path / "out", "--from", src, "--sets", "spindoe")
    assert rc == 2 and message in text and text.startswith("get_data.py: error:")
    assert not (tmp_path / "out" / "spindoe").exists()  # nothing half-written


def test_not_a_zip(tmp_path, capsys):
    (tmp_path / "trajectories.zip").write_text("<html>404</html>")
    rc, text = _run(capsys, "--out", tmp_path / "out", "--from", tmp_path, "--sets", "spindoe")
    assert rc == 2 and "trajectories.zip: not a readable zip file" in text


def test_missing_input_names_its_url(tmp_path, capsys):
    rc, text = _run(capsys, "--out", tmp_path / "out", "--from", tmp_path, "--sets", "spindoe")
    assert rc == 2 and f"trajectories.zip is not in {tmp_path}" in text
    assert get_data.raw_url(get_data.SPINDOE_REPO, get_data.SPINDOE_COMMIT, get_data.SPINDOE_ZIP) in text


def test_existing_set_needs_force(tmp_path, capsys):
    src = tmp_path / "dl"
    src.mkdir()
    small_zip(src / "trajectories.zip", SMALL_INDEX, SMALL_FILES)
    (tmp_path / "out" / "spindoe").mkdir(parents=True)
    (tmp_path / "out" / "spindoe" / "old.txt").write_text("mine")
    rc, text = _run(capsys, "--out", tmp_path / "out", "--from", src, "--sets", "spindoe")
    assert rc == 2 and "exists (--force replaces it)" in text
    assert (tmp_path / "out" / "spindoe" / "old.txt").exists()
    rc, text = _run(capsys, "--out", tmp_path / "out", "--from", src, "--sets", "spindoe", "--force")
    assert rc == 0 and sorted(p.name for p in (tmp_path / "out" / "spindoe").iterdir()) == [
        "SOURCE.txt",
        "trajectories",
    ]
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["spindoe"]  # the work folder is gone


def test_download(tmp_path, capsys, monkeypatch):
    """Without --from the pinned raw URL is downloaded, and the LFS media URL where it answers with a pointer."""
    buf = io.BytesIO()
    small_zip(buf, SMALL_INDEX, SMALL_FILES)
    asked = []

    def urlopen(url, timeout):
        asked.append(url)
        if url.startswith("https://raw.githubusercontent.com/"):
            return io.BytesIO(b"version https://git-lfs.github.com/spec/v1\noid sha256:0\nsize 1\n")
        return io.BytesIO(buf.getvalue())

    monkeypatch.setattr(get_data.urllib.request, "urlopen", urlopen)
    rc, text = _run(capsys, "--out", tmp_path / "out", "--sets", "spindoe")
    assert rc == 0, text
    path = f"{get_data.SPINDOE_REPO}/{get_data.SPINDOE_COMMIT}/{get_data.SPINDOE_ZIP}"
    assert asked == [
        f"https://raw.githubusercontent.com/{path}",
        f"https://media.githubusercontent.com/media/{path}",
    ]
    assert (tmp_path / "out" / "spindoe" / "trajectories" / "007.csv").read_text() == SMALL_FILES["007.csv"]


def test_no_network(tmp_path, capsys, monkeypatch):
    def urlopen(url, timeout):
        raise urllib.error.URLError("Name or service not known")

    monkeypatch.setattr(get_data.urllib.request, "urlopen", urlopen)
    rc, text = _run(capsys, "--out", tmp_path / "out", "--sets", "spindoe")
    assert rc == 2 and "could not download https://raw.githubusercontent.com/cogsys-tuebingen" in text
    assert "Name or service not known" in text and "--from" in text
    assert not (tmp_path / "out" / "spindoe").exists()


def test_urls(capsys):
    rc, text = _run(capsys, "--urls", "--sets", "mpi")
    lines = text.splitlines()
    assert rc == 0 and [line.split("\t")[0] for line in lines] == [
        *(f"{n}.hdf5" for n in get_data.MPI_SETS),
        "LICENSE",
    ]
    assert all(get_data.MPI_COMMIT in line for line in lines)


def test_without_h5py(tmp_path, capsys, monkeypatch):
    """The MPI files without h5py: one line saying how to install it, before anything is read or written."""
    monkeypatch.setitem(sys.modules, "h5py", None)
    rc, text = _run(capsys, "--out", tmp_path / "out", "--from", tmp_path, "--sets", "mpi")
    assert rc == 2 and "needs h5py: pip install 'ppjax[data]'" in text and "--sets spindoe" in text
    assert not (tmp_path / "out").exists()


def test_hdf5_errors(tmp_path):
    h5py = _h5py()
    path = tmp_path / "x.hdf5"
    path.write_bytes(b"version https://git-lfs.github.com/spec/v1\n")
    with pytest.raises(get_data.DataError, match="a Git LFS pointer"):
        get_data.convert_mpi(path, tmp_path / "out")
    path.write_text("<html></html>")
    with pytest.raises(get_data.DataError, match="not an HDF5 file"):
        get_data.convert_mpi(path, tmp_path / "out")
    with h5py.File(path, "w") as f:
        f.create_group("trajectories")
    with pytest.raises(get_data.DataError, match="no group 'originals' \\(groups: trajectories\\)"):
        get_data.convert_mpi(path, tmp_path / "out")
    with h5py.File(path, "w") as f:
        g = f.create_group("originals/3")
        g.create_dataset("time_stamps", data=[0.0, 0.005])
        g.create_dataset("positions", data=np.zeros((3, 3)))
        g.create_dataset("launch_param", data=np.zeros(5))
    with pytest.raises(get_data.DataError, match="originals/3: positions \\(3, 3\\) for 2 time stamps"):
        get_data.convert_mpi(path, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_hdf5_numbers_and_values(tmp_path):
    """A file's trajectories keep their numbers (in numeric order) and their values to the sixth decimal."""
    h5py = _h5py()
    path = tmp_path / "x.hdf5"
    with h5py.File(path, "w") as f:
        for key, t0 in (("10", 0.0), ("2", 0.0056)):
            g = f.create_group(f"originals/{key}")
            g.create_dataset("time_stamps", data=t0 + 0.0055 * np.arange(3))
            g.create_dataset(
                "positions", data=np.array([[0.1, -0.0000004, 1.0], [0.2, 0.0, 1.1], [0.3, 0.0, 1.2]])
            )
            g.create_dataset("launch_param", data=np.array([0.5, 0.5, 350, 350, 2800], np.float32))
    assert get_data.convert_mpi(path, tmp_path / "out") == 2
    assert (tmp_path / "out" / "index.csv").read_text() == (
        "traj_file,launch_phi,launch_theta,motor_top_left,motor_top_right,motor_bottom\n"
        "002,0.5,0.5,350.0,350.0,2800.0\n010,0.5,0.5,350.0,350.0,2800.0\n"
    )
    assert (tmp_path / "out" / "002.csv").read_text() == (
        "t,x,y,z\n0.005600,0.100000,-0.000000,1.000000\n0.011100,0.200000,0.000000,1.100000\n"
        "0.016600,0.300000,0.000000,1.200000\n"
    )


def test_time_unit():
    """The unit that puts the median interval between captures at a camera's (1-100 ms), else an error."""
    rate = 1 / 180
    for unit, scale in get_data.TIME_UNITS.items():
        stamps = [np.arange(50) * rate * scale + 7 * scale, np.arange(3) * rate * scale]
        assert get_data.time_scale(stamps, "f") == scale, unit
    assert get_data.time_scale([np.arange(5.0)], "f", "ms") == 1e3  # named: taken as it is
    with pytest.raises(
        get_data.DataError, match="median interval between time stamps is 0.5 .* pass --time-unit"
    ):
        get_data.time_scale([np.arange(5) * 0.5], "f")
    with pytest.raises(get_data.DataError, match="no two time stamps differ"):
        get_data.time_scale([np.zeros(4), np.zeros(1)], "f")


def test_inputs_below_the_folder(tmp_path, capsys):
    """`--from` finds an input anywhere below the folder, and refuses two of the same name."""
    small_zip(tmp_path / "dl" / "spindoe" / "trajectories.zip", SMALL_INDEX, SMALL_FILES, folder="")
    rc, text = _run(capsys, "--out", tmp_path / "out", "--from", tmp_path / "dl", "--sets", "spindoe")
    assert rc == 0, text
    small_zip(tmp_path / "dl" / "again" / "trajectories.zip", SMALL_INDEX, SMALL_FILES)
    rc, text = _run(capsys, "--out", tmp_path / "out2", "--from", tmp_path / "dl", "--sets", "spindoe")
    assert rc == 2 and "2 files named trajectories.zip below" in text and "keep one" in text
