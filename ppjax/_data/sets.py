"""Trajectory sets: a padded container, its NPZ form, and loaders for recorded CSV data.

NumPy only. The loaders read one NPZ written by `save_trajectories`, one CSV file (one trajectory, columns `t,
x, y, z`), a folder of CSV files (one trajectory each, optionally with an `index.csv`), or a folder of such
folders. Real recordings have quirks (duplicated and unsorted timestamps, non-finite rows, dropped frames);
they are fixed in a documented way and counted per trajectory in a `LoadReport`, never hidden. Malformed files
raise a `ValueError` that names the file and, for text files, the 1-based line number.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
import zipfile
import zlib
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from .._atomic import atomic_path

__all__ = [
    "GAP_FACTOR",
    "LoadReport",
    "Trajectories",
    "load_trajectories",
    "save_trajectories",
    "stack_trajectories",
]

# A time step over GAP_FACTOR times the trajectory's median time step counts as a gap (dropped frames).
GAP_FACTOR = 3.0

_REQUIRED_KEYS = ("t", "pos", "mask")
_NAMES_KEY = "names"  # optional in a file: default "0", "1", ... (`default_names`)
_OPTIONAL_KEYS = ("spin", "plane", "true_state", "true_spin", "true_hit")
_NPZ_KEYS = (*_REQUIRED_KEYS, _NAMES_KEY, *_OPTIONAL_KEYS)  # every key an NPZ set may hold


def default_names(start: int, stop: int) -> np.ndarray:
    """The names of rows `start:stop` of a set that has none: "0", "1", ..., their row numbers."""
    return np.arange(start, stop).astype(str)


_COLUMNS = ("t", "x", "y", "z")
_ALIASES = {"time": "t", "timestamp": "t", "t_s": "t", "x_m": "x", "y_m": "y", "z_m": "z"}
_SPIN_COLUMNS = ("x_spin", "y_spin", "z_spin")
_INDEX_NAME = "index.csv"


# ----------------------------------------------------------------------------------------------------------
# Containers
# ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LoadReport:
    """What the loader found and fixed in one trajectory.

    **Arguments:**

    - `name`: the trajectory's name (as in `Trajectories.names`).
    - `n_raw`: data rows read from the file (header and blank lines not counted).
    - `n_kept`: samples kept after the fixes below.
    - `duplicates_dropped`: samples dropped because their timestamp equals an earlier one (the first is kept).
    - `reordered`: samples that came after a later timestamp in the file and were moved by the stable sort by
      time.
    - `nonfinite_dropped`: rows dropped because a value was NaN or infinite.
    - `gaps`: time steps longer than `GAP_FACTOR` times the median time step (dropped frames; kept as they
      are).
    - `max_gap`: the largest time step [s] among the kept samples (0 with fewer than 2 samples).
    - `notes`: free-text remarks (short trajectory, missing spin in the index, ...).
    - `source`: the file the trajectory came from.
    - `index`: `(column, value)` pairs of the trajectory's row in its folder's `index.csv` (e.g. launcher
      settings), values as float where numeric, else str.
    """

    name: str
    n_raw: int
    n_kept: int
    duplicates_dropped: int = 0
    reordered: int = 0
    nonfinite_dropped: int = 0
    gaps: int = 0
    max_gap: float = 0.0
    notes: tuple[str, ...] = ()
    source: str = ""
    index: tuple[tuple[str, float | str], ...] = ()

    @property
    def clean(self) -> bool:
        """True when nothing was fixed, no gap was seen and there is no note."""
        return not (
            self.duplicates_dropped or self.reordered or self.nonfinite_dropped or self.gaps or self.notes
        )

    def summary(self) -> str:
        """One line: the name, the sample counts and whatever was fixed or noticed."""
        parts = [f"{self.name}: {self.n_kept}/{self.n_raw} samples kept"]
        if self.duplicates_dropped:
            parts.append(f"{self.duplicates_dropped} duplicated timestamp(s) dropped")
        if self.reordered:
            parts.append(f"{self.reordered} out-of-order sample(s) sorted")
        if self.nonfinite_dropped:
            parts.append(f"{self.nonfinite_dropped} non-finite row(s) dropped")
        if self.gaps:
            parts.append(f"{self.gaps} gap(s), max {1e3 * self.max_gap:.0f} ms")
        parts.extend(self.notes)
        return "; ".join(parts)


def measured_spin(spin) -> np.ndarray | None:
    """The `spin=` rows for `track` from a set's measured spin (`Trajectories.spin`: the NPZ `spin`,
    index.csv's `x_spin, y_spin, z_spin`), where the tracker is to use it.

    The one rule for a measured spin: the tracker (`track`, `Tracker`, `evaluate_set`, the command line, the
    choices `calibrate` makes by the hitting error) starts every shot from the model's spin prior
    (`FilterConfig.spin_prior_mean`, or its spin modes), as a robot without a spin sensor does, unless it is
    given a spin: `spin=` in Python, `--spin measured` on the command line. A given spin is that shot's prior
    mean (with `spin_mode="fixed"`: the spin used); a shot without one (a NaN row here) is given 0, which
    means none. `calibrate`'s fit of the coefficients is the one other use of a measured spin (`--spin`).
    `None` (no spin in the set) stays `None`.
    """
    if spin is None:
        return None
    spin = np.asarray(spin, np.float64)
    known = np.all(np.isfinite(spin), axis=-1, keepdims=True)
    return np.where(known, spin, 0.0)


def _optional_array(value, dtype) -> np.ndarray | None:
    return None if value is None else np.asarray(value, dtype=dtype)


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectories:
    """A padded set of N ball trajectories of up to T samples each.

    Trajectory `i` has `lengths[i]` valid samples where `mask[i]` is True; the loaders put them first, but a
    False entry inside a row (a dropped sample of synthetic data) is allowed. Padding: `pos` is 0 and `t`
    repeats the last valid time (0 for an empty trajectory), so `t` is finite along every row that
    `stack_trajectories` builds (and non-decreasing for loaded data). The arrays are converted to the dtypes
    below (not copied when they already have them); treat them as read-only.

    **Arguments:**

    - `t`: (N, T) float64 sample times [s].
    - `pos`: (N, T, 3) float64 measured ball centre positions [m].
    - `mask`: (N, T) bool, True where a sample exists.
    - `names`: (N,) str, one name per trajectory (file stem or folder-relative path for loaded data).
    - `spin`: optional (N, 3) float64 measured spin [rad/s] (NaN where unknown).
    - `plane`: optional (4,) or (N, 4) float64 hitting plane `nx, ny, nz, d`: the points p with `n . p = d`,
      crossed along +n (n a unit vector, d [m]).
    - `true_state`: optional (N, T, 6) float64 synthetic truth `x, y, z [m], vx, vy, vz [m/s]` at `t`.
    - `true_spin`: optional (N, 3) float64 synthetic true spin [rad/s].
    - `true_hit`: optional (N, 4) float64 true plane crossing `x, y, z [m], t [s]`.
    - `report`: `()` or a tuple of N `LoadReport` entries, one per trajectory. Not saved in the NPZ.
    """

    t: np.ndarray
    pos: np.ndarray
    mask: np.ndarray
    names: np.ndarray | Sequence[str]
    spin: np.ndarray | None = None
    plane: np.ndarray | None = None
    true_state: np.ndarray | None = None
    true_spin: np.ndarray | None = None
    true_hit: np.ndarray | None = None
    report: tuple = ()

    def __post_init__(self):
        conv = {
            "t": np.asarray(self.t, dtype=np.float64),
            "pos": np.asarray(self.pos, dtype=np.float64),
            "mask": np.asarray(self.mask, dtype=bool),
            "names": np.asarray(self.names, dtype=str),
            "spin": _optional_array(self.spin, np.float64),
            "plane": _optional_array(self.plane, np.float64),
            "true_state": _optional_array(self.true_state, np.float64),
            "true_spin": _optional_array(self.true_spin, np.float64),
            "true_hit": _optional_array(self.true_hit, np.float64),
            "report": tuple(self.report),
        }
        for key, value in conv.items():
            object.__setattr__(self, key, value)
        t = conv["t"]
        if t.ndim != 2:
            raise ValueError(f"Trajectories.t: expected shape (N, T), got {t.shape}")
        n, length = t.shape
        expected = {
            "pos": ("(N, T, 3)", (n, length, 3)),
            "mask": ("(N, T)", (n, length)),
            "names": ("(N,)", (n,)),
            "spin": ("(N, 3)", (n, 3)),
            "true_state": ("(N, T, 6)", (n, length, 6)),
            "true_spin": ("(N, 3)", (n, 3)),
            "true_hit": ("(N, 4)", (n, 4)),
        }
        for key, (wanted, shape) in expected.items():
            value = conv[key]
            if value is not None and value.shape != shape:
                raise ValueError(
                    f"Trajectories.{key}: expected shape {wanted} = {shape} (N={n}, T={length} from t), "
                    f"got {value.shape}"
                )
        plane = conv["plane"]
        if plane is not None and plane.shape not in ((4,), (n, 4)):
            raise ValueError(
                f"Trajectories.plane: expected shape (4,) or (N, 4) = ({n}, 4), got {plane.shape}"
            )
        report = conv["report"]
        if report and len(report) != n:
            raise ValueError(f"Trajectories.report: expected () or {n} LoadReport entries, got {len(report)}")

    def __len__(self) -> int:
        return self.t.shape[0]

    @property
    def lengths(self) -> np.ndarray:
        """(N,) int64: the number of valid samples of each trajectory."""
        return self.mask.sum(axis=1).astype(np.int64)

    def select(self, indices) -> Trajectories:
        """A subset of the trajectories, every per-trajectory field indexed consistently.

        **Arguments:**

        - `indices`: integer indices, a boolean mask of length N, a slice, or one integer (gives a set of 1).

        **Returns:**

        A new `Trajectories` with the same T; a shared `(4,)` plane is kept as it is.
        """
        idx = np.atleast_1d(np.arange(len(self))[indices])

        def take(a):
            return None if a is None else a[idx]

        plane = self.plane
        if plane is not None and plane.ndim == 2:
            plane = plane[idx]
        return Trajectories(
            t=self.t[idx],
            pos=self.pos[idx],
            mask=self.mask[idx],
            names=self.names[idx],
            spin=take(self.spin),
            plane=plane,
            true_state=take(self.true_state),
            true_spin=take(self.true_spin),
            true_hit=take(self.true_hit),
            report=tuple(self.report[i] for i in idx) if self.report else (),
        )

    def describe(self) -> str:
        """A few lines of totals: counts, lengths, sampling, what the loader fixed, the optional fields."""
        n = len(self)
        lengths = self.lengths
        lines = [f"{n} trajectories, {int(lengths.sum())} samples (padded to T={self.t.shape[1]})"]
        if n == 0:
            return lines[0]
        dts, durations = [], []
        for i in range(n):
            ti = self.t[i][self.mask[i]]
            if ti.size:
                durations.append(ti[-1] - ti[0])
            if ti.size > 1:
                dts.append(np.diff(ti))
        lines.append(
            f"length: min {lengths.min()}, median {np.median(lengths):g}, max {lengths.max()} samples"
            + (f"; duration {min(durations):.3f}-{max(durations):.3f} s" if durations else "")
        )
        if dts:
            dt = np.concatenate(dts)
            lines.append(
                f"time step: median {1e3 * np.median(dt):.2f} ms ({1 / np.median(dt):.0f} Hz), "
                f"max {1e3 * dt.max():.0f} ms"
            )
        if self.report:
            r = self.report

            def tally(field):
                values = [getattr(e, field) for e in r]
                return sum(1 for v in values if v), sum(values)

            dup_f, dup_n = tally("duplicates_dropped")
            ord_f, ord_n = tally("reordered")
            nf_f, nf_n = tally("nonfinite_dropped")
            gap_f, gap_n = tally("gaps")
            if dup_f or ord_f or nf_f:
                lines.append(
                    f"fixed: duplicated timestamps in {dup_f} ({dup_n} dropped), out-of-order samples in "
                    f"{ord_f} ({ord_n} sorted), non-finite rows in {nf_f} ({nf_n} dropped)"
                )
            max_gap = max(e.max_gap for e in r if e.gaps) if gap_f else 0.0
            lines.append(
                f"gaps > {GAP_FACTOR:g}x median dt: {gap_n} in {gap_f} trajectories"
                + (f" (largest {1e3 * max_gap:.0f} ms)" if gap_f else "")
            )
            noted = [e for e in r if e.notes]
            if noted:
                lines.append(
                    f"notes on {len(noted)}: "
                    + "; ".join(f"{e.name}: {', '.join(e.notes)}" for e in noted[:3])
                    + (" ..." if len(noted) > 3 else "")
                )
        if self.spin is not None:
            finite = np.isfinite(self.spin).all(axis=1)
            norm = np.linalg.norm(self.spin[finite], axis=1)
            lines.append(
                f"spin: {int(finite.sum())}/{n} finite"
                + (f", |w| median {np.median(norm):.0f} rad/s" if norm.size else "")
            )
        present = [k for k in _OPTIONAL_KEYS if k != "spin" and getattr(self, k) is not None]
        if present:
            lines.append("also: " + ", ".join(present))
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# Stacking
# ----------------------------------------------------------------------------------------------------------


def _pad_ragged(items: Sequence, n: int, length: int, width: int, field: str) -> np.ndarray:
    out = np.zeros((n, length, width))
    for i, a in enumerate(items):
        a = np.asarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != width or a.shape[0] > length:
            raise ValueError(
                f"stack_trajectories: {field}[{i}]: expected shape (n, {width}) with n <= {length}, "
                f"got {a.shape}"
            )
        out[i, : a.shape[0]] = a
    return out


def stack_trajectories(
    items: Iterable[tuple[np.ndarray, np.ndarray]],
    names: Sequence[str] | None = None,
    *,
    spin=None,
    plane=None,
    true_state=None,
    true_spin=None,
    true_hit=None,
    report: Sequence[LoadReport] = (),
    pad_to: int | None = None,
) -> Trajectories:
    """Pad ragged trajectories into one `Trajectories`.

    **Arguments:**

    - `items`: one `(t, pos)` pair per trajectory: `t` (n_i,) times [s], `pos` (n_i, 3) positions [m]; n_i may
      be 0. The samples are used in the given order (the loaders sort them first).
    - `names`: N names; default `"000"`, `"001"`, ...
    - `spin`, `plane`, `true_spin`, `true_hit`: optional arrays as in `Trajectories` ((N, 3), (4,) or (N, 4),
      (N, 3), (N, 4)).
    - `true_state`: optional (N, T, 6) array, or a sequence of N (n_i, 6) arrays (padded with 0).
    - `report`: optional N `LoadReport` entries.
    - `pad_to`: the padded length T; default the longest trajectory. Smaller than the longest is an error.

    **Returns:**

    A `Trajectories` with `mask[i, :n_i]` True, `pos` padded with 0 and `t` padded with the last valid time.
    """
    pairs = list(items)
    n = len(pairs)
    ts, ps = [], []
    for i, pair in enumerate(pairs):
        try:
            t_i, p_i = pair
        except (TypeError, ValueError):
            raise ValueError(f"stack_trajectories: item {i}: expected a (t, pos) pair") from None
        t_i = np.asarray(t_i, dtype=np.float64).reshape(-1)
        p_i = np.asarray(p_i, dtype=np.float64)
        if p_i.size == 0 and t_i.size == 0:
            p_i = p_i.reshape(0, 3)
        if p_i.ndim != 2 or p_i.shape != (t_i.size, 3):
            raise ValueError(
                f"stack_trajectories: item {i}: pos must have shape ({t_i.size}, 3) to match t, "
                f"got {p_i.shape}"
            )
        ts.append(t_i)
        ps.append(p_i)
    longest = max((t.size for t in ts), default=0)
    length = longest if pad_to is None else int(pad_to)
    if length < longest:
        raise ValueError(
            f"stack_trajectories: pad_to={pad_to} is shorter than the longest trajectory ({longest})"
        )
    t = np.zeros((n, length))
    pos = np.zeros((n, length, 3))
    mask = np.zeros((n, length), dtype=bool)
    for i, (t_i, p_i) in enumerate(zip(ts, ps)):
        k = t_i.size
        t[i, :k] = t_i
        t[i, k:] = t_i[-1] if k else 0.0
        pos[i, :k] = p_i
        mask[i, :k] = True
    if names is None:
        width = max(3, len(str(max(n - 1, 0))))
        names = [f"{i:0{width}d}" for i in range(n)]
    names = np.asarray(list(names), dtype=str)
    if names.shape != (n,):
        raise ValueError(f"stack_trajectories: names: expected {n} names, got shape {names.shape}")
    if true_state is not None and not (isinstance(true_state, np.ndarray) and true_state.ndim == 3):
        states = list(true_state)
        if len(states) != n:
            raise ValueError(f"stack_trajectories: true_state: expected {n} arrays, got {len(states)}")
        true_state = _pad_ragged(states, n, length, 6, "true_state")
    return Trajectories(
        t=t,
        pos=pos,
        mask=mask,
        names=names,
        spin=spin,
        plane=plane,
        true_state=true_state,
        true_spin=true_spin,
        true_hit=true_hit,
        report=tuple(report),
    )


# ----------------------------------------------------------------------------------------------------------
# NPZ
# ----------------------------------------------------------------------------------------------------------


def _write_npz(fh, arrays: dict[str, np.ndarray]) -> None:
    np.savez_compressed(fh, **arrays)


def save_trajectories(traj: Trajectories, path: str | os.PathLike) -> Path:
    """Write a trajectory set to an NPZ file, atomically.

    The data go to a temporary file in the same folder, which then replaces `path` with `os.replace`: an
    interrupted or failed write leaves no partial file, and an existing file at `path` is replaced only on
    success. The keys are `t, pos, mask, names` and those of `spin, plane, true_state, true_spin, true_hit`
    that are not None (`names` as a unicode array: the file loads with `allow_pickle=False`). `report` is not
    saved.

    **Arguments:**

    - `traj`: the `Trajectories` to save.
    - `path`: the file to write (the name is used as given; no `.npz` is appended).

    **Returns:**

    The `Path` written.
    """
    path = Path(path)
    arrays = {"t": traj.t, "pos": traj.pos, "mask": traj.mask, "names": np.asarray(traj.names, dtype=str)}
    for key in _OPTIONAL_KEYS:
        value = getattr(traj, key)
        if value is not None:
            arrays[key] = value
    return write_npz_atomic(path, arrays)


def write_npz_atomic(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """Write `arrays` to a compressed NPZ at `path`, all or nothing (`_atomic.atomic_path`)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        _write_npz(fh, arrays)
    return Path(path)


def _npz_error(path: Path, e: BaseException) -> ValueError:
    return ValueError(f"{path}: not a valid NPZ file, truncated or corrupt ({type(e).__name__}: {e})")


# What a damaged zip or npy member can raise while it is opened or read.
_NPZ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, KeyError, ValueError)


def _load_npz(path: Path, min_samples: int) -> Trajectories:
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":
        what = "an empty file" if not magic else f"starts with {magic!r}"
        raise ValueError(f"{path}: not a valid NPZ file: {what}, not the zip signature b'PK\\x03\\x04'")
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except _NPZ_ERRORS as e:
        raise _npz_error(path, e) from e
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: a single .npy array, not an NPZ archive of trajectories")
    arrays = {}
    with data:
        keys = list(data.files)
        allowed = _NPZ_KEYS
        for key in keys:
            if key not in allowed:
                raise ValueError(f"{path}: unknown key {key!r} (allowed: {', '.join(allowed)})")
        for key in _REQUIRED_KEYS:
            if key not in keys:
                raise ValueError(f"{path}: missing required key {key!r}")
        for key in keys:
            try:
                arrays[key] = data[key]
            except _NPZ_ERRORS as e:
                raise ValueError(f"{path}: key {key!r} cannot be read ({type(e).__name__}: {e})") from e
    if "names" not in arrays:
        t_shape = np.shape(arrays["t"])
        arrays["names"] = default_names(0, t_shape[0] if len(t_shape) == 2 else 0)
    if arrays["names"].dtype.kind not in "US":
        raise ValueError(f"{path}: key 'names' must be a string array, got dtype {arrays['names'].dtype}")
    try:
        traj = Trajectories(**arrays)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    reports = []
    for i in range(len(traj)):
        t_i = traj.t[i][traj.mask[i]]
        n_i = t_i.size
        gaps, max_gap = _gap_stats(t_i)
        notes = (f"only {n_i} samples (< min_samples={min_samples})",) if n_i < min_samples else ()
        reports.append(
            LoadReport(
                name=str(traj.names[i]),
                n_raw=n_i,
                n_kept=n_i,
                gaps=gaps,
                max_gap=max_gap,
                notes=notes,
                source=str(path),
            )
        )
    return dataclasses.replace(traj, report=tuple(reports))


# ----------------------------------------------------------------------------------------------------------
# CSV
# ----------------------------------------------------------------------------------------------------------


def _read_lines(path: Path) -> list[tuple[int, str]]:
    """The non-blank lines of a text file as (1-based line number, text) pairs."""
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise ValueError(f"{path}: line {line}: not UTF-8 text (a binary file?)") from None
    out = []
    for number, line in enumerate(text.split("\n"), start=1):
        line = line.rstrip("\r")
        if "\x00" in line:
            raise ValueError(f"{path}: line {number}: NUL byte (a binary file?)")
        if line.strip():
            out.append((number, line))
    if not out:
        raise ValueError(f"{path}: line 1: empty file (expected rows of t,x,y,z separated by ',' or ';')")
    return out


def _detect_delimiter(path: Path, number: int, line: str) -> str:
    if ";" in line:
        return ";"
    if "," in line:
        return ","
    if "\t" in line:
        found = "tab-separated"
    elif len(line.split()) > 1:
        found = "whitespace-separated"
    else:
        found = "a single column"
    raise ValueError(f"{path}: line {number}: {found}; expected columns separated by ',' or ';'")


def _split(line: str, delim: str) -> list[str]:
    return [f.strip().strip('"').strip("'").strip() for f in line.split(delim)]


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def _to_float(path: Path, number: int, column: str, field: str, delim: str) -> float:
    try:
        return float(field)
    except ValueError:
        hint = " (a decimal comma?)" if delim == ";" and "," in field else ""
        what = "empty field" if not field else f"non-numeric field {field!r}"
        raise ValueError(f"{path}: line {number}: {what} in column {column!r}{hint}") from None


def _read_table(path: Path, needed: Sequence[str], *, header_required: bool, aliases=None):
    """Parse a delimited text file.

    Returns (columns, {column: index}, rows) with rows a list of (line number, fields) where every row has
    exactly as many fields as the header (or as `needed` without a header).
    """
    lines = _read_lines(path)
    first_no, first = lines[0]
    delim = _detect_delimiter(path, first_no, first)
    fields = _split(first, delim)
    numeric = [_is_number(f) for f in fields]
    if all(numeric) and not header_required:
        columns = list(needed)
        body = lines
        if len(fields) != len(columns):
            raise ValueError(
                f"{path}: line {first_no}: expected {len(columns)} fields ({','.join(columns)}), "
                f"found {len(fields)}"
            )
    elif not any(numeric) or header_required:
        if delim == ";" and all(_is_number(f.replace(",", ".")) for f in fields):
            raise ValueError(
                f"{path}: line {first_no}: numbers with a decimal comma ({fields[0]!r}); expected a decimal "
                f"point"
            )
        columns = [f.lower() for f in fields]
        if aliases:
            columns = [aliases.get(c, c) for c in columns]
        for c in columns:
            if columns.count(c) > 1:
                raise ValueError(f"{path}: line {first_no}: header names column {c!r} twice")
        missing = [c for c in needed if c not in columns]
        if missing:
            raise ValueError(
                f"{path}: line {first_no}: header lacks column(s) {', '.join(map(repr, missing))} "
                f"(found {', '.join(map(repr, columns))}; delimiter {delim!r})"
            )
        body = lines[1:]
    else:
        bad = fields[numeric.index(False)]
        col = (
            needed[numeric.index(False)]
            if numeric.index(False) < len(needed)
            else str(numeric.index(False) + 1)
        )
        raise ValueError(
            f"{path}: line {first_no}: non-numeric field {bad!r} in column {col!r} "
            f"(a header must name all columns)"
        )
    rows = []
    for number, line in body:
        fs = _split(line, delim)
        if len(fs) != len(columns):
            raise ValueError(
                f"{path}: line {number}: expected {len(columns)} fields separated by {delim!r}, "
                f"found {len(fs)}"
            )
        rows.append((number, fs))
    return columns, {c: i for i, c in enumerate(columns)}, rows, delim


def _gap_stats(t: np.ndarray) -> tuple[int, float]:
    if t.size < 2:
        return 0, 0.0
    dt = np.diff(t)
    med = float(np.median(dt))
    # A small relative tolerance: the times are rounded (1 ms in spindoe), and 3 x 7 ms must not count as a
    # gap because of floating-point noise.
    gaps = int(np.count_nonzero(dt > GAP_FACTOR * med * (1 + 1e-6))) if med > 0 else 0
    return gaps, float(dt.max())


def _clean(name: str, source: Path, data: np.ndarray, min_samples: int):
    """Drop non-finite rows, sort by time (stable) and drop duplicated times; return (t, pos, report)."""
    n_raw = data.shape[0]
    finite = np.isfinite(data).all(axis=1)
    nonfinite = int(n_raw - finite.sum())
    data = data[finite]
    t = data[:, 0]
    if t.size:
        running_max = np.maximum.accumulate(t)
        reordered = int(np.count_nonzero(t[1:] < running_max[:-1]))
    else:
        reordered = 0
    order = np.argsort(t, kind="stable")
    data = data[order]
    t = data[:, 0]
    keep = np.ones(t.size, dtype=bool)
    keep[1:] = t[1:] != t[:-1]
    duplicates = int(t.size - keep.sum())
    data = data[keep]
    t, pos = data[:, 0].copy(), data[:, 1:4].copy()
    gaps, max_gap = _gap_stats(t)
    notes = []
    if t.size < min_samples:
        notes.append(f"only {t.size} samples (< min_samples={min_samples})")
    report = LoadReport(
        name=name,
        n_raw=n_raw,
        n_kept=int(t.size),
        duplicates_dropped=duplicates,
        reordered=reordered,
        nonfinite_dropped=nonfinite,
        gaps=gaps,
        max_gap=max_gap,
        notes=tuple(notes),
        source=str(source),
    )
    return t, pos, report


def _parse_csv(path: Path, name: str, min_samples: int):
    columns, col, rows, delim = _read_table(path, _COLUMNS, header_required=False, aliases=_ALIASES)
    data = np.empty((len(rows), 4))
    where = [col[c] for c in _COLUMNS]
    for r, (number, fields) in enumerate(rows):
        for j, (c, k) in enumerate(zip(_COLUMNS, where)):
            data[r, j] = _to_float(path, number, c, fields[k], delim)
    return _clean(name, path, data, min_samples)


# ----------------------------------------------------------------------------------------------------------
# index.csv
# ----------------------------------------------------------------------------------------------------------


def _index_key(value: str):
    """Match key of a `traj_file` entry or a csv stem: int of a number (0 -> 000.csv), else the stem."""
    stem = value[:-4] if value.lower().endswith(".csv") else value
    try:
        return int(stem)
    except ValueError:
        return stem


def _read_index(path: Path) -> tuple[bool, dict]:
    """Read an index.csv: (has_spin, {key: (line number, {column: value})})."""
    columns, col, rows, delim = _read_table(path, ("traj_file",), header_required=True)
    has_spin = all(c in col for c in _SPIN_COLUMNS)
    entries = {}
    for number, fields in rows:
        key = _index_key(fields[col["traj_file"]])
        if key in entries:
            raise ValueError(
                f"{path}: line {number}: traj_file {fields[col['traj_file']]!r} appears twice "
                f"(first at line {entries[key][0]})"
            )
        values = {}
        for c, f in zip(columns, fields):
            if c == "traj_file":
                continue
            if has_spin and c in _SPIN_COLUMNS:
                values[c] = _to_float(path, number, c, f, delim)
            else:
                values[c] = float(f) if _is_number(f) else f
        entries[key] = (number, values)
    return has_spin, entries


# ----------------------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------------------


def _csv_files(folder: Path) -> list[Path]:
    return sorted(
        p
        for p in folder.iterdir()
        if p.is_file()
        and p.suffix.lower() == ".csv"
        and p.name.lower() != _INDEX_NAME
        and not p.name.startswith(".")
    )


def _load_folder(root: Path, min_samples: int) -> Trajectories:
    folders = [root] + sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    groups = [(folder, _csv_files(folder)) for folder in folders]
    groups = [(folder, files) for folder, files in groups if files]
    if not groups:
        raise ValueError(f"{root}: no trajectory CSV files in the folder or its subfolders")
    items, names, reports, spins, spin_folder = [], [], [], [], []
    for folder, files in groups:
        index_path = next(
            (p for p in folder.iterdir() if p.name.lower() == _INDEX_NAME and p.is_file()), None
        )
        has_spin, entries = _read_index(index_path) if index_path is not None else (False, {})
        used = set()
        for f in files:
            rel = f.relative_to(root).with_suffix("").as_posix()
            t, pos, rep = _parse_csv(f, rel, min_samples)
            key = _index_key(f.stem)
            notes = list(rep.notes)
            spin = np.full(3, np.nan)
            if key in entries:
                used.add(key)
                values = entries[key][1]
                if has_spin:
                    spin = np.array([values[c] for c in _SPIN_COLUMNS])
                rep = dataclasses.replace(rep, index=tuple(values.items()))
            elif has_spin:
                notes.append(f"not in {index_path.name}: spin is NaN")
            elif index_path is not None:
                notes.append(f"not in {index_path.name}")
            items.append((t, pos))
            names.append(rel)
            reports.append(dataclasses.replace(rep, notes=tuple(notes)))
            spins.append(spin)
            spin_folder.append(has_spin)
        unused = [entries[k][0] for k in entries if k not in used]
        if unused:
            warnings.warn(
                f"{index_path}: {len(unused)} row(s) name no CSV file in {folder} (first at line "
                f"{min(unused)})",
                stacklevel=3,
            )
    any_spin = any(spin_folder)
    if any_spin:
        reports = [
            r
            if has
            else dataclasses.replace(r, notes=r.notes + ("no spin index in its folder: spin is NaN",))
            for r, has in zip(reports, spin_folder)
        ]
    spin = np.stack(spins) if any_spin else None
    return stack_trajectories(items, names, spin=spin, report=reports)


def load_trajectories(path: str | os.PathLike, *, min_samples: int = 1) -> Trajectories:
    """Load a trajectory set from an NPZ file, a CSV file, or a folder (of folders) of CSV files.

    - NPZ (suffix `.npz`, or any file starting with the zip signature): as written by `save_trajectories`:
      `t` (N, T), `pos` (N, T, 3) and `mask` (N, T) are required, `names` (N,) str is optional (default "0",
      "1", ...), and so are `spin, plane, true_state, true_spin, true_hit`. An unknown or missing key, a
      truncated or corrupt file raise `ValueError` naming the file (and the key).
    - CSV: one trajectory, columns `t [s], x, y, z [m]` separated by `,` or `;` (detected). An optional header
      row names the columns in any order (extra columns are ignored); without one the order is `t, x, y, z`.
    - Folder: every `*.csv` except `index.csv`, sorted by name, one trajectory each, named by the
      folder-relative path without suffix (`000`, or `mn5008_topspin/000` for CSVs in subfolders one level
      down). An `index.csv` with a `traj_file` column (the number of the csv: 0 matches `000.csv`) is matched
      per folder: with columns `x_spin, y_spin, z_spin` it fills `spin` [rad/s] (NaN, and a report note, for a
      trajectory it lacks); other columns (launcher settings) go to `LoadReport.index`.

    Quirks are fixed and counted per trajectory in `Trajectories.report`: rows with a non-finite value are
    dropped, the samples are sorted by time (stable), and of samples with the same time the first in the file
    is kept. Gaps (time steps over `GAP_FACTOR` x the median) and balls leaving the table are kept as data.
    Every file gives one trajectory, however short: N files in, N trajectories out.

    **Arguments:**

    - `path`: the file or folder.
    - `min_samples`: trajectories with fewer valid samples get a note in their report (they are kept).

    **Returns:**

    A `Trajectories` with one `LoadReport` per trajectory in `report`.

    **Raises:**

    `FileNotFoundError` when `path` does not exist; `ValueError` for a malformed file, naming the file and,
    for a text file, the 1-based line number.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.is_dir():
        return _load_folder(path, min_samples)
    if path.suffix.lower() == ".npz":
        return _load_npz(path, min_samples)
    if path.suffix.lower() != ".csv":
        with open(path, "rb") as fh:
            if fh.read(4) == b"PK\x03\x04":
                return _load_npz(path, min_samples)
    t, pos, rep = _parse_csv(path, path.stem, min_samples)
    return stack_trajectories([(t, pos)], [path.stem], report=[rep])
