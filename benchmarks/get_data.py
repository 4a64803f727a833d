"""Fetch the two public recordings and convert them into the folder that `--data` of the benchmarks reads.

    python benchmarks/get_data.py --out DIR                  # download the pinned snapshots, convert into DIR
    python benchmarks/get_data.py --urls                     # what to download by hand, without network access
    python benchmarks/get_data.py --out DIR --from DOWNLOADS # the files --urls lists, downloaded into DOWNLOADS

Then `python benchmarks/real_data.py --data DIR` (or `export PPJAX_DATA=DIR`). DIR receives

- `spindoe/trajectories/`: SpinDOE's `data/trajectories/trajectories.zip` (github.com/cogsys-tuebingen/spindoe)
  unpacked, every file as it is: `NNN.csv` (no header, `t;x;y;z` [s, m]) and `index.csv`
  (`traj_file,x_spin,y_spin,z_spin` [rad/s]);
- `mpi_ball_prediction/<set>/`, one folder per HDF5 file of the `data/` folder of
  github.com/intelligent-soft-robots/ball_prediction (`mn5008_backspin`, `mn5008_no_spin`, `mn5008_topspin`,
  `no_spin_robot_simple`): each trajectory `originals/<i>` as `NNN.csv` (header `t,x,y,z`: its `time_stamps`
  in seconds and its `positions` [m], values unchanged, six decimals; the stamps count from the recording's
  start, so where it dropped the first frames a trajectory starts a frame or two after 0) and `index.csv`
  (`traj_file` and the launcher settings `launch_phi,launch_theta,motor_top_left,motor_top_right,motor_bottom`
  of `launch_param`);
- a `SOURCE.txt` in each set's folder (where it came from, its licence; cite both: CITATION.cff), and the MPI
  repository's `LICENSE` where it was downloaded or found in `--from`.

`--from DIR` reads `trajectories.zip` and the four `<set>.hdf5` files (names as upstream) from DIR, or from
anywhere below it, and downloads nothing. The MPI files need h5py: `pip install 'ppjax[data]'` (or `pip install
h5py`); `--sets spindoe` does without it. An existing set folder is left alone unless `--force`; a set is
written to a temporary folder first, so that a failure leaves no half-converted set behind. The time stamps'
unit is found from their spacing (a camera at tens to hundreds of Hz: s, ms, us or ns); `--time-unit` sets it.
"""

from __future__ import annotations

import argparse
import io
import os
import posixpath
import re
import shutil
import sys
import tempfile
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

SPINDOE_REPO = "cogsys-tuebingen/spindoe"
SPINDOE_COMMIT = "e7046a84304c20ab53b3ead87d9f8ce96a050e0a"
SPINDOE_ZIP = "data/trajectories/trajectories.zip"
MPI_REPO = "intelligent-soft-robots/ball_prediction"
MPI_COMMIT = "6532302f11e715ee4bc20bfff25ca0391f5357ac"
MPI_SETS = ("mn5008_backspin", "mn5008_no_spin", "mn5008_topspin", "no_spin_robot_simple")
# Trajectory counts of the pinned snapshots: the figures in docs/ and benchmarks/results/ are on these.
EXPECTED = {
    "spindoe": 232,
    "mn5008_backspin": 15,
    "mn5008_no_spin": 10,
    "mn5008_topspin": 15,
    "no_spin_robot_simple": 48,
}

SPINDOE_INDEX = ("traj_file", "x_spin", "y_spin", "z_spin")
MPI_INDEX = ("traj_file", "launch_phi", "launch_theta", "motor_top_left", "motor_top_right", "motor_bottom")
TIME_UNITS = {"s": 1.0, "ms": 1e3, "us": 1e6, "ns": 1e9}  # ticks per second
# The median interval between two captures, in seconds, of any camera the unit detection accepts.
CAMERA_INTERVAL = (1e-3, 0.1)
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
LFS_POINTER = b"version https://git-lfs"


class DataError(Exception):
    """A problem with the inputs or the network, said in one line that names the file or the URL."""


def raw_url(repo: str, commit: str, path: str) -> str:
    return f"https://raw.githubusercontent.com/{repo}/{commit}/{path}"


def lfs_url(repo: str, commit: str, path: str) -> str:
    """Where GitHub serves a file kept in Git LFS (its raw URL then answers with the pointer only)."""
    return f"https://media.githubusercontent.com/media/{repo}/{commit}/{path}"


def downloads(sets: list[str]) -> list[tuple[str, str, str, str]]:
    """`(file name, repo, commit, path in the repo)` of every upstream file `sets` need."""
    out = []
    if "spindoe" in sets:
        out.append(("trajectories.zip", SPINDOE_REPO, SPINDOE_COMMIT, SPINDOE_ZIP))
    if "mpi" in sets:
        out += [(f"{name}.hdf5", MPI_REPO, MPI_COMMIT, f"data/{name}.hdf5") for name in MPI_SETS]
        out.append(("LICENSE", MPI_REPO, MPI_COMMIT, "LICENSE"))
    return out


def fetch(repo: str, commit: str, path: str, dest: Path, timeout: float = 60.0) -> None:
    """Download one upstream file to `dest` (through Git LFS's media URL where the raw URL gives a pointer)."""
    for url in (raw_url(repo, commit, path), lfs_url(repo, commit, path)):
        try:
            with urllib.request.urlopen(url, timeout=timeout) as response:
                data = response.read()
        except (urllib.error.URLError, OSError) as err:
            reason = getattr(err, "reason", None) or err
            raise DataError(
                f"could not download {url} ({reason}); without network access, download the files that "
                "--urls lists into a folder by hand and pass it with --from"
            ) from None
        if not data.startswith(LFS_POINTER):
            dest.write_bytes(data)
            return
    raise DataError(f"{lfs_url(repo, commit, path)} answered with a Git LFS pointer, not the file")


def find_input(folder: Path, name: str, url: str) -> Path:
    """`name` in `folder`, else the one file of that name below it."""
    if (folder / name).is_file():
        return folder / name
    found = sorted(p for p in folder.rglob(name) if p.is_file())
    if not found:
        raise DataError(f"{name} is not in {folder} (nor below it); download it from {url}")
    if len(found) > 1:
        raise DataError(
            f"{len(found)} files named {name} below {folder} ({found[0]}, {found[1]}, ...): keep one"
        )
    return found[0]


# --------------------------------------------------------------------------------------------------------------
# SpinDOE: the zip, unpacked
# --------------------------------------------------------------------------------------------------------------


def convert_spindoe(zip_path: Path, dest: Path) -> int:
    """Unpack SpinDOE's trajectories.zip into `dest` (index.csv and the numbered CSVs, bytes unchanged), whatever
    folder inside the zip holds them; returns the number of trajectories."""
    try:
        zf = zipfile.ZipFile(zip_path)
    except (zipfile.BadZipFile, OSError) as err:
        raise DataError(f"{zip_path}: not a readable zip file ({err})") from None
    with zf:
        names = [
            n
            for n in zf.namelist()
            if not n.endswith("/")
            and "__MACOSX" not in n.split("/")
            and not posixpath.basename(n).startswith("._")
        ]
        indexes = [n for n in names if posixpath.basename(n) == "index.csv"]
        if len(indexes) != 1:
            raise DataError(f"{zip_path}: expected one index.csv inside, found {len(indexes)}")
        folder = posixpath.dirname(indexes[0])
        members = {
            posixpath.basename(n): n
            for n in names
            if posixpath.dirname(n) == folder and re.fullmatch(r"\d+\.csv", posixpath.basename(n))
        }
        index = zf.read(indexes[0])
        header, rows = _index_rows(index, zip_path)
        if tuple(header[:4]) != SPINDOE_INDEX:
            raise DataError(
                f"{zip_path}: index.csv's header is {','.join(header)}, not {','.join(SPINDOE_INDEX)}"
            )
        numbers = {int(r[0]) for r in rows}
        missing = sorted(numbers - {int(n[:-4]) for n in members})
        if missing:
            raise DataError(
                f"{zip_path}: index.csv names trajectory {missing[0]}, whose {missing[0]:03d}.csv is absent"
            )
        dest.mkdir(parents=True, exist_ok=True)
        (dest / "index.csv").write_bytes(index)
        for base, member in members.items():
            (dest / base).write_bytes(zf.read(member))
    return len(members)


def _index_rows(data: bytes, source) -> tuple[list[str], list[list[str]]]:
    try:
        lines = data.decode("utf-8-sig").splitlines()
    except UnicodeDecodeError:
        raise DataError(f"{source}: index.csv is not text") from None
    rows = [line.split(",") for line in lines if line.strip()]
    if not rows:
        raise DataError(f"{source}: index.csv is empty")
    for i, row in enumerate(rows[1:], 2):
        if not row[0].strip().isdigit():
            raise DataError(f"{source}: index.csv line {i}: traj_file {row[0]!r} is not a number")
    return [h.strip() for h in rows[0]], rows[1:]


# --------------------------------------------------------------------------------------------------------------
# MPI: each HDF5 file as a folder of CSVs
# --------------------------------------------------------------------------------------------------------------


def _h5py():
    try:
        import h5py
    except ImportError:
        raise DataError(
            "reading the MPI HDF5 files needs h5py: pip install 'ppjax[data]' (or pip install h5py); "
            "--sets spindoe converts SpinDOE alone"
        ) from None
    return h5py


def time_scale(stamps: list, source, unit: str = "auto") -> float:
    """Ticks per second of the time stamps: `unit`'s, or the one unit that puts the median interval between
    captures within a camera's (`CAMERA_INTERVAL`)."""
    if unit != "auto":
        return TIME_UNITS[unit]
    import numpy as np

    steps = np.concatenate([np.diff(np.asarray(s, dtype=np.float64)) for s in stamps] + [np.zeros(0)])
    steps = steps[np.isfinite(steps) & (steps > 0)]
    if steps.size == 0:
        raise DataError(f"{source}: no two time stamps differ, so their unit is unknown; pass --time-unit")
    step = float(np.median(steps))
    fits = [s for s in TIME_UNITS.values() if CAMERA_INTERVAL[0] <= step / s <= CAMERA_INTERVAL[1]]
    if len(fits) != 1:
        raise DataError(
            f"{source}: the median interval between time stamps is {step:g} of their unit, a camera's in none "
            f"of {', '.join(TIME_UNITS)}; pass --time-unit"
        )
    return fits[0]


def _seconds(stamps, scale: float):
    """The time stamps in seconds, on their own clock (not moved to start at zero: values unchanged)."""
    import numpy as np

    return np.asarray(stamps).astype(np.float64) / scale


def convert_mpi(h5_path: Path, dest: Path, time_unit: str = "auto") -> int:
    """One MPI HDF5 file (`originals/<i>/{time_stamps, positions, launch_param}`) as `dest/NNN.csv` (NNN = i) and
    `dest/index.csv`; returns the number of trajectories."""
    import numpy as np

    h5py = _h5py()
    with open(h5_path, "rb") as f:
        head = f.read(len(LFS_POINTER))
    if not head.startswith(HDF5_SIGNATURE):
        what = "a Git LFS pointer, not the file" if head == LFS_POINTER else "not an HDF5 file"
        raise DataError(f"{h5_path}: {what}")
    with h5py.File(h5_path, "r") as f:
        if "originals" not in f:
            raise DataError(f"{h5_path}: no group 'originals' (groups: {', '.join(f.keys()) or 'none'})")
        group = f["originals"]
        keys = list(group.keys())
        bad = [k for k in keys if not k.isdigit()]
        if bad:
            raise DataError(f"{h5_path}: originals/{bad[0]} is not a numbered trajectory")
        keys.sort(key=int)
        if not keys:
            raise DataError(f"{h5_path}: 'originals' holds no trajectory")
        items = []
        for key in keys:
            g = group[key]
            for field in ("time_stamps", "positions", "launch_param"):
                if field not in g:
                    raise DataError(f"{h5_path}: originals/{key} has no {field}")
            stamps, pos = np.asarray(g["time_stamps"]).reshape(-1), np.asarray(g["positions"])
            launch = np.asarray(g["launch_param"]).reshape(-1)
            if pos.shape != (stamps.size, 3):
                raise DataError(
                    f"{h5_path}: originals/{key}: positions {pos.shape} for {stamps.size} time stamps"
                )
            if stamps.size == 0:
                raise DataError(f"{h5_path}: originals/{key} is empty")
            if launch.size != len(MPI_INDEX) - 1:
                raise DataError(f"{h5_path}: originals/{key}: launch_param has {launch.size} values, not 5")
            items.append((int(key), stamps, pos, launch))
    scale = time_scale([s for _, s, _, _ in items], h5_path, time_unit)
    dest.mkdir(parents=True, exist_ok=True)
    index = [",".join(MPI_INDEX)]
    for number, stamps, pos, launch in items:
        t = _seconds(stamps, scale)
        buf = io.StringIO()
        buf.write("t,x,y,z\n")
        for ti, (x, y, z) in zip(t.tolist(), pos.astype(np.float64).tolist()):
            buf.write(f"{ti:.6f},{x:.6f},{y:.6f},{z:.6f}\n")
        (dest / f"{number:03d}.csv").write_text(buf.getvalue(), newline="\n")
        index.append(",".join([f"{number:03d}", *(repr(float(v)) for v in launch)]))
    (dest / "index.csv").write_text("\n".join(index) + "\n", newline="\n")
    return len(items)


# --------------------------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------------------------


def _source_spindoe() -> str:
    return (
        f"Source: github.com/{SPINDOE_REPO} (snapshot {SPINDOE_COMMIT}),\n"
        f"{SPINDOE_ZIP} unpacked into trajectories/ by benchmarks/get_data.py (files unchanged).\n"
        "License: the repository carries no license file: research and testing only. Cite Gossard, Tebbe, Ziegler,\n"
        'Zell, "SpinDOE: A ball spin estimation method for table tennis robot", arXiv:2303.03879 (IROS 2023).\n'
        f"The frame (origin at the table's centre, z up): {raw_url(SPINDOE_REPO, SPINDOE_COMMIT, 'img/table_frame.png')}\n"
    )


def _source_mpi(licensed: bool) -> str:
    return (
        f"Source: github.com/{MPI_REPO} (snapshot {MPI_COMMIT}), folder data/.\n"
        "License: BSD-3-Clause, (c) 2023 Intelligent Soft Robots"
        + (" (LICENSE here).\n" if licensed else f": {raw_url(MPI_REPO, MPI_COMMIT, 'LICENSE')}\n")
        + "Converted by benchmarks/get_data.py: each HDF5 file a folder, each originals/<i> a CSV <i>.csv (header\n"
        "t,x,y,z: time_stamps in seconds, positions in metres, values unchanged, six decimals), index.csv its\n"
        "launch_param (launch_phi,launch_theta,motor_top_left,motor_top_right,motor_bottom).\n"
    )


def _install(tmp: Path, target: Path, force: bool) -> None:
    if target.exists():
        if not force:
            raise DataError(f"{target} exists (--force replaces it)")
        shutil.rmtree(target)
    os.replace(tmp, target)


def run(out: Path, sets: list[str], source: Path | None, time_unit: str, force: bool, say=print) -> dict:
    """Convert `sets` into `out`, from the files in `source` (None: download them); the trajectory counts."""
    targets = {"spindoe": out / "spindoe", "mpi": out / "mpi_ball_prediction"}
    for key in sets:
        if targets[key].exists() and not force:
            raise DataError(f"{targets[key]} exists (--force replaces it)")
    if "mpi" in sets:
        _h5py()  # before any download
    if source is not None and not source.is_dir():
        raise DataError(f"--from {source}: no such folder")
    out.mkdir(parents=True, exist_ok=True)
    counts = {}
    with tempfile.TemporaryDirectory(prefix=".get_data-", dir=out) as work:
        work = Path(work)
        files = {}
        for name, repo, commit, path in downloads(sets):
            if source is not None:
                if name == "LICENSE":
                    found = sorted(source.rglob("LICENSE"))
                    files[name] = found[0] if found else None
                    continue
                files[name] = find_input(source, name, raw_url(repo, commit, path))
            else:
                say(f"downloading {raw_url(repo, commit, path)}")
                files[name] = work / name
                try:
                    fetch(repo, commit, path, files[name])
                except DataError as err:
                    if name != "LICENSE":  # the licence is named in SOURCE.txt without its file
                        raise
                    say(f"note: {err}")
                    files[name] = None
        if "spindoe" in sets:
            tmp = work / "spindoe"
            counts["spindoe"] = convert_spindoe(files["trajectories.zip"], tmp / "trajectories")
            (tmp / "SOURCE.txt").write_text(_source_spindoe())
            _install(tmp, targets["spindoe"], force)
        if "mpi" in sets:
            tmp = work / "mpi_ball_prediction"
            for name in MPI_SETS:
                counts[name] = convert_mpi(files[f"{name}.hdf5"], tmp / name, time_unit)
            if files["LICENSE"] is not None:
                shutil.copyfile(files["LICENSE"], tmp / "LICENSE")
            (tmp / "SOURCE.txt").write_text(_source_mpi(files["LICENSE"] is not None))
            _install(tmp, targets["mpi"], force)
    for key, n in counts.items():
        where = targets["spindoe"] / "trajectories" if key == "spindoe" else targets["mpi"] / key
        note = "" if n == EXPECTED[key] else f" (the pinned snapshot holds {EXPECTED[key]}: the files differ)"
        say(f"{key}: {n} trajectories in {where}{note}")
    return counts


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="get_data.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, help="the folder to fill (what --data of the benchmarks reads)")
    parser.add_argument(
        "--from",
        dest="source",
        type=Path,
        help="folder of the upstream files, downloaded by hand (no download)",
    )
    parser.add_argument("--sets", default="spindoe,mpi", help="which of spindoe, mpi (default: both)")
    parser.add_argument(
        "--time-unit",
        default="auto",
        choices=["auto", *TIME_UNITS],
        help="of the MPI time stamps (default: found)",
    )
    parser.add_argument("--force", action="store_true", help="replace set folders that exist")
    parser.add_argument("--urls", action="store_true", help="print the upstream files' URLs and stop")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    sets = [s.strip() for s in args.sets.split(",") if s.strip()]
    unknown = [s for s in sets if s not in ("spindoe", "mpi")]
    if unknown or not sets:
        parser.error(
            f"--sets: unknown set {unknown[0]!r}; known: spindoe, mpi" if unknown else "--sets: none"
        )
    if args.urls:
        for name, repo, commit, path in downloads(sets):
            print(f"{name}\t{raw_url(repo, commit, path)}")
        return 0
    if args.out is None:
        parser.error("--out DIR is required (or --urls)")
    try:
        run(args.out, sets, args.source, args.time_unit, args.force)
    except DataError as err:
        print(f"get_data.py: error: {err}", file=sys.stderr)
        return 2
    print(f"Next: python benchmarks/real_data.py --data {args.out} (or export PPJAX_DATA={args.out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
