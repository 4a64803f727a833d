"""Out-of-core batches: a trajectory set larger than memory, processed in chunks of one fixed shape.

The rows (trajectories) are taken `chunk` at a time; the last chunk is padded with empty rows (no captures) to
the same shape, so the jitted program compiles once. Each chunk's results go straight to disk, one raw `.npy`
file per output key in a temporary folder beside the output (written sequentially, never memory-mapped, so
they do not count towards the process's resident memory); at the end they are streamed, block by block, into
the final compressed NPZ, which replaces the output path atomically (`os.replace`). An interrupted run leaves
no output and no temporary files.

Inputs stream as well: `open_rows` reads an NPZ member by member and row block by row block (decompressing as
it goes) when the set is larger than `load_limit` bytes; smaller sets (and CSV input) go through
`load_trajectories`, with its checks and repairs.

**Memory bound** (what is resident at any time, besides the JAX runtime and the compiled program):

- one chunk of inputs, `chunk * T * 5 * 8` bytes (t, pos, mask; float64), read by `open_rows`;
- one chunk of `track`'s results with XLA's temporaries, a few times the results alone (~0.8 kB per capture,
  every `Step` field, in float64; the measured size per capture: benchmarks/results/design_choices.md);
- one copy block (`COPY_BLOCK`, 16 MiB) while the NPZ is assembled.

With the default `chunk=1024` the bound does not grow with the number of rows (the peak measured:
docs/performance.md, section 4).
Disk: the uncompressed outputs once in the temporary folder, plus the compressed NPZ.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import zipfile
import zlib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from .._atomic import atomic_path
from .._model.config import FilterConfig
from .._model.model import Model
from .._model.params import BallParams
from .._run.rows import pad_rows

__all__ = [
    "DEFAULT_CHUNK",
    "NpzRows",
    "chunk_bounds",
    "map_chunks",
    "open_rows",
    "track_file",
    "track_to_npz",
]

DEFAULT_CHUNK = 1024
COPY_BLOCK = 16 << 20  # bytes copied at a time into the NPZ
LOAD_LIMIT = 256 << 20  # sets whose t, pos and mask take more bytes than this are streamed by `open_rows`
# What a damaged zip member can raise while it is opened or read.
_ZIP_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, KeyError, ValueError, OSError)

TRACK_KEYS = ("state", "spin", "hit_raw", "hit", "hit_cov", "hit_valid", "status")  # `track`'s results
# What `track_to_npz` writes besides them: the input's names, times and mask, the status as codes, the planes
# (per row) and the params used, so that the file describes itself.
TRACK_DESCRIPTION_KEYS = ("names", "t", "mask", "status_code", "status_names", "plane", "model")


def chunk_bounds(n: int, chunk: int) -> Iterator[tuple[int, int]]:
    """`(start, stop)` of the chunks of `n` rows, `chunk` at a time (the last one may be shorter)."""
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1, got {chunk}")
    for start in range(0, n, chunk):
        yield start, min(start + chunk, n)


# ------------------------------------------------------------------------------------------------------------
# Reading: row blocks of an NPZ member, decompressed as they are read.


def _read_header(fh) -> tuple[tuple[int, ...], bool, np.dtype]:
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(fh)
    return np.lib.format.read_array_header_2_0(fh)


class NpzRows:
    """The arrays of an NPZ file, read in increasing blocks of rows without loading any of them whole.

    `shapes` and `dtypes` come from the members' headers. `read(key, start, stop)` returns rows
    `start:stop` of `key`; the rows of a key must be asked for in order (each key is one forward stream), and
    a key of less than one dimension is read whole.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            self._open()
        except _ZIP_ERRORS as e:
            raise ValueError(f"{self.path}: not a valid NPZ file ({type(e).__name__}: {e})") from e

    def _open(self) -> None:
        self._zip = zipfile.ZipFile(self.path)
        self._streams: dict[str, tuple] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.dtypes: dict[str, np.dtype] = {}
        for name in self._zip.namelist():
            if not name.endswith(".npy"):
                continue
            key = name[:-4]
            with self._zip.open(name) as fh:
                shape, fortran, dtype = _read_header(fh)
            if fortran and len(shape) > 1:
                raise ValueError(
                    f"{self.path}: key {key!r} is stored in Fortran order; rows cannot be streamed"
                )
            if dtype.hasobject:
                raise ValueError(f"{self.path}: key {key!r} holds Python objects")
            self.shapes[key] = tuple(shape)
            self.dtypes[key] = dtype

    def __contains__(self, key: str) -> bool:
        return key in self.shapes

    def read(self, key: str, start: int, stop: int) -> np.ndarray:
        try:
            return self._read(key, start, stop)
        except (zipfile.BadZipFile, zlib.error, EOFError) as e:
            raise ValueError(f"{self.path}: key {key!r} cannot be read ({type(e).__name__}: {e})") from e

    def _read(self, key: str, start: int, stop: int) -> np.ndarray:
        shape, dtype = self.shapes[key], self.dtypes[key]
        if len(shape) == 0:
            with self._zip.open(key + ".npy") as fh:
                _read_header(fh)
                return np.frombuffer(fh.read(dtype.itemsize), dtype).reshape(())
        stream = self._streams.get(key)
        if stream is None or start < stream[1]:
            if stream is not None:
                stream[0].close()
            fh = self._zip.open(key + ".npy")
            _read_header(fh)
            stream = (fh, 0)
        fh, at = stream
        row = dtype.itemsize * int(np.prod(shape[1:], dtype=np.int64))
        if start > at:
            _read_exactly(fh, (start - at) * row, self.path, key)  # skip
        data = _read_exactly(fh, (stop - start) * row, self.path, key)
        self._streams[key] = (fh, stop)
        return np.frombuffer(data, dtype).reshape((stop - start, *shape[1:])).copy()

    def close(self) -> None:
        for fh, _ in self._streams.values():
            fh.close()
        self._streams.clear()
        self._zip.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _read_exactly(fh, size: int, path, key) -> bytes:
    data = fh.read(size)
    if len(data) != size:
        raise ValueError(f"{path}: key {key!r} is truncated")
    return data


class _Rows:
    """Row access over a set: `n`, `length` (T), `read(key, start, stop)`, `has(key)`, `shared_plane`, and
    `streamed` (read from the file block by block, not held in memory)."""

    def __init__(self, n, length, read, has, shared_plane, close=lambda: None, streamed=False):
        self.n, self.length, self.read, self.has = n, length, read, has
        self.shared_plane, self.close, self.streamed = shared_plane, close, streamed

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _rows_of_arrays(arrays: Mapping[str, np.ndarray]) -> _Rows:
    t = arrays["t"]
    plane = arrays.get("plane")
    shared = None if plane is None or np.ndim(plane) == 2 else np.asarray(plane)
    return _Rows(
        n=t.shape[0],
        length=t.shape[1],
        read=_with_default_names(lambda key, a, b: np.asarray(arrays[key][a:b]), arrays.get("names") is None),
        has=lambda key: arrays.get(key) is not None and not (key == "plane" and shared is not None),
        shared_plane=shared,
    )


def _with_default_names(read, missing: bool):
    """`read`, answering `read("names", a, b)` with the default names where the set has none."""
    if not missing:
        return read
    from .sets import default_names

    return lambda key, a, b: default_names(a, b) if key == "names" else read(key, a, b)


def open_rows(path: str | os.PathLike, *, load_limit: int = LOAD_LIMIT) -> _Rows:
    """Row-block access to the trajectory set at `path` (NPZ, CSV or a folder of CSVs).

    An NPZ whose `t`, `pos` and `mask` take more than `load_limit` bytes is streamed (`NpzRows`: checked for
    the required keys and their shapes, no repairs); anything else is read by `load_trajectories`.
    """
    path = Path(path)
    size = 0
    if path.is_file() and zipfile.is_zipfile(path):
        try:
            with NpzRows(path) as peek:
                shapes = peek.shapes
                size = sum(
                    int(np.prod(shapes[k], dtype=np.int64)) * peek.dtypes[k].itemsize
                    for k in ("t", "pos", "mask")
                    if k in shapes
                )
        except ValueError:
            size = 0  # a damaged file: `load_trajectories` says what is wrong with it
    if size > load_limit:
        return _stream_npz(path)
    from .sets import load_trajectories

    traj = load_trajectories(path)
    return _rows_of_arrays(
        {
            "t": traj.t,
            "pos": traj.pos,
            "mask": traj.mask,
            "names": traj.names,
            "spin": traj.spin,
            "plane": traj.plane,
        }
    )


def _stream_npz(path: Path) -> _Rows:
    from .sets import _NPZ_KEYS, _REQUIRED_KEYS

    src = NpzRows(path)
    try:
        shapes = src.shapes
        for key in shapes:
            if key not in _NPZ_KEYS:
                raise ValueError(f"{path}: unknown key {key!r} (allowed: {', '.join(_NPZ_KEYS)})")
        for key in _REQUIRED_KEYS:
            if key not in shapes:
                raise ValueError(f"{path}: missing required key {key!r}")
        if len(shapes["t"]) != 2:
            raise ValueError(f"{path}: t must have shape (N, T), got {shapes['t']}")
        n, length = shapes["t"]
        want = {"pos": (n, length, 3), "mask": (n, length), "names": (n,), "spin": (n, 3)}
        for key, shape in want.items():
            if key in shapes and shapes[key] != shape:
                raise ValueError(f"{path}: {key} must have shape {shape}, got {shapes[key]}")
        if "names" in shapes and src.dtypes["names"].kind not in "US":
            raise ValueError(f"{path}: key 'names' must be a string array, got dtype {src.dtypes['names']}")
        shared = None
        if "plane" in shapes:
            if shapes["plane"] == (4,):
                shared = src.read("plane", 0, 4).astype(np.float64)
            elif shapes["plane"] != (n, 4):
                raise ValueError(f"{path}: plane must have shape (4,) or ({n}, 4), got {shapes['plane']}")
    except BaseException:
        src.close()
        raise
    return _Rows(
        n=n,
        length=length,
        read=_with_default_names(src.read, "names" not in src),
        has=lambda key: key in src and not (key == "plane" and shared is not None),
        shared_plane=shared,
        close=src.close,
        streamed=True,
    )


# ------------------------------------------------------------------------------------------------------------
# Writing: raw .npy files appended chunk by chunk, then streamed into one NPZ.


class _NpyAppender:
    """A `.npy` file of a known final shape, written row block by row block."""

    def __init__(self, path: Path, shape: tuple[int, ...], dtype: np.dtype):
        self.path, self.shape, self.dtype, self.rows = path, shape, np.dtype(dtype), 0
        self._fh = open(path, "wb")
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False, "shape": shape}
        np.lib.format.write_array_header_2_0(self._fh, header)

    def append(self, block: np.ndarray) -> None:
        block = np.ascontiguousarray(block, self.dtype)
        if block.shape[1:] != self.shape[1:] or self.rows + block.shape[0] > self.shape[0]:
            raise ValueError(f"{self.path.name}: block of shape {block.shape} does not fit {self.shape}")
        self._fh.write(block.data)
        self.rows += block.shape[0]

    def close(self) -> None:
        self._fh.close()


def _stream_to_npz(out: Path, members: Mapping[str, Path]) -> Path:
    """The `.npy` files `members` into a compressed NPZ at `out`, atomically, `COPY_BLOCK` bytes at a time."""
    with atomic_path(out) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED, allowZip64=True) as zf:
            for key, npy in members.items():
                with open(npy, "rb") as src, zf.open(key + ".npy", "w", force_zip64=True) as dst:
                    shutil.copyfileobj(src, dst, COPY_BLOCK)
    return out


def map_chunks(
    fn: Callable[[dict[str, np.ndarray]], Mapping[str, np.ndarray]],
    read: Callable[[int, int], dict[str, np.ndarray]],
    n: int,
    out: str | os.PathLike,
    *,
    chunk: int = DEFAULT_CHUNK,
    pad: Mapping[str, object] | None = None,
    on_chunk: Callable[[int, int, Mapping[str, np.ndarray]], None] | None = None,
    extra: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Run `fn` over `n` rows in chunks of one shape and write what it returns, row for row, to the NPZ `out`.

    **Arguments:**

    - `fn`: takes a dict of input arrays with `chunk` rows (or `n`, if fewer), returns a dict of arrays with
      as many rows; the same keys, shapes and dtypes every time.
    - `read(start, stop)`: the input rows `start:stop`, as a dict of arrays.
    - `n`: the number of rows.
    - `out`: the NPZ to write (replaced atomically once everything is written).
    - `chunk`: rows per call of `fn`; the last chunk is padded to it (`pad[key]`: the fill value of an input
      key; missing or None: copies of the last row), and the padding's results are dropped.
    - `on_chunk(start, stop, results)`: called after each chunk with its (unpadded) results, e.g. to count.
    - `extra`: arrays that are not per row (a description of the run), written to the NPZ as they are.

    **Returns:** the path written.
    """
    out = Path(out)
    if n < 1:
        raise ValueError("there are no rows to process")
    size = min(chunk, n)
    pad = {} if pad is None else pad
    work = Path(tempfile.mkdtemp(dir=out.parent if str(out.parent) else ".", prefix=f".{out.name}.chunks."))
    files: dict[str, _NpyAppender] = {}
    try:
        for start, stop in chunk_bounds(n, size):
            inputs = {k: pad_rows(np.asarray(v), size, pad.get(k)) for k, v in read(start, stop).items()}
            try:
                results = {k: np.asarray(v)[: stop - start] for k, v in fn(inputs).items()}
            except ValueError as e:
                if n <= size:
                    raise
                raise ValueError(f"rows {start}-{stop - 1} (numbered from {start} below): {e}") from e
            for key, value in results.items():
                if key not in files:
                    files[key] = _NpyAppender(work / f"{key}.npy", (n, *value.shape[1:]), value.dtype)
                files[key].append(value)
            if on_chunk is not None:
                on_chunk(start, stop, results)
            del inputs, results
        for f in files.values():
            f.close()
        members = {k: f.path for k, f in files.items()}
        for key, value in (extra or {}).items():
            members[key] = work / f"{key}.npy"
            np.save(members[key], np.asarray(value), allow_pickle=False)
        return _stream_to_npz(out, members)
    finally:
        for f in files.values():
            f.close()
        shutil.rmtree(work, ignore_errors=True)


# ------------------------------------------------------------------------------------------------------------
# `track` over a set, chunked: what `ppjax track` runs.


def track_to_npz(
    model: Model | BallParams,
    rows: _Rows,
    out: str | os.PathLike,
    *,
    plane=None,
    config: FilterConfig | None = None,
    chunk: int = DEFAULT_CHUNK,
    dtype=np.float64,
    use_measured_spin: bool = False,
) -> dict[str, int]:
    """`track` over every row of `rows` (`open_rows`), chunk by chunk, into the NPZ `out`.

    The NPZ describes itself. Per trajectory: `names` (N,) and the input's `t` (N, T) and `mask` (N, T); the
    results `state` (N, T, 6), `spin` (N, T, 3), `hit_raw` (N, T, 4), `hit` (N, T, 4), `hit_cov`
    (N, T, 4, 4), `hit_valid` (N, T); `status` (N,) as names and `status_code` (N,) int8 as codes
    (`status_names` (4,): `STATUS_NAMES`, the name of each code); `plane` (N, 4), the plane each row was
    tracked against. And `model` (), the whole model used (`Model`: ball and filter) as the model file's JSON
    text: `load_model` reads it back from the NPZ, and it reproduces the run. The plane is `plane` if given,
    else the set's own. Every shot starts from the model's spin prior; with `use_measured_spin`, a measured spin
    in the set is its prior (`measured_spin`). One compile for all chunks. `model` and `config` as for
    `track`.

    **Returns:** the number of trajectories with each status.
    """
    import jax

    from .._model.model import NPZ_KEY, model_json, resolve_model
    from .._run.batch import track_concrete
    from .._run.boundary import validate_plane
    from .._run.carry import STATUS_NAMES
    from .sets import measured_spin

    params, config = resolve_model(model, config)

    if plane is not None:
        plane = validate_plane(plane)
        per_row = False
    elif rows.shared_plane is not None:
        plane = validate_plane(rows.shared_plane)
        per_row = False
    elif rows.has("plane"):
        per_row = True
    else:
        raise ValueError("the set has no hitting plane; pass one (nx, ny, nz, d)")
    has_spin = use_measured_spin and rows.has("spin")
    names = np.asarray(STATUS_NAMES)
    counts = dict.fromkeys(STATUS_NAMES, 0)

    def read(start, stop):
        d = {k: rows.read(k, start, stop) for k in ("t", "pos", "mask", "names")}
        if per_row:
            d["plane"] = rows.read("plane", start, stop)
        if has_spin:
            d["spin"] = measured_spin(rows.read("spin", start, stop))
        return d

    def run(d):
        n_rows = len(d["t"])
        planes = validate_plane(d["plane"], n_rows) if per_row else plane
        res = track_concrete(
            params,
            np.asarray(d["t"], dtype),
            np.asarray(d["pos"], dtype),
            np.asarray(d["mask"], bool),
            planes,
            config=config,
            spin=d.get("spin"),
        )
        s = jax.device_get(res.steps)
        code = np.asarray(res.status)
        return {
            "names": np.asarray(d["names"], str),
            "t": np.asarray(d["t"], np.float64),
            "mask": np.asarray(d["mask"], bool),
            "state": s.state,
            "spin": s.spin,
            "hit_raw": s.hit_raw,
            "hit": s.hit,
            "hit_cov": s.hit_cov,
            "hit_valid": s.hit_valid,
            "status": names[code],
            "status_code": code.astype(np.int8),
            "plane": np.broadcast_to(np.asarray(planes, np.float64), (n_rows, 4)),
        }

    def count(start, stop, results):
        for name in results["status"]:
            counts[str(name)] += 1

    # Padding rows: no captures (mask False, t 0, pos 0), spin 0; a per-row plane and the names repeat the
    # last real row.
    pad = {"t": 0.0, "pos": 0.0, "mask": False, "spin": 0.0, "plane": None, "names": None}
    extra = {"status_names": names, NPZ_KEY: np.asarray(model_json(Model(params, config)))}
    map_chunks(run, read, rows.n, out, chunk=chunk, pad=pad, on_chunk=count, extra=extra)
    return counts


def track_file(
    model: Model | BallParams,
    source: str | os.PathLike,
    out: str | os.PathLike,
    *,
    plane=None,
    config: FilterConfig | None = None,
    chunk: int = DEFAULT_CHUNK,
    dtype=np.float64,
    use_measured_spin: bool = False,
) -> dict[str, int]:
    """`track` over every trajectory of the set at `source` (NPZ, CSV or a folder of CSVs), `chunk` rows at a
    time, into the NPZ `out`: what `ppjax track` runs. Memory stays bounded by the chunk, not the set (this
    module's docstring gives the bound); `out` appears whole or not at all.

    The NPZ describes itself: per trajectory `names`, the input's `t` and `mask`, the results `state`, `spin`,
    `hit_raw`, `hit`, `hit_cov`, `hit_valid`, `status` (names) and `status_code`, and the `plane` it was
    tracked against; and `model`, the model used (`load_model(out)` reads it back). The plane is `plane` if
    given, else the set's own. Every shot starts from the model's spin prior; with `use_measured_spin`, from a
    spin the set records. `model` and `config` as for `track`.

    **Returns:** the number of trajectories with each status (`STATUS_NAMES`).

    **Raises:** `ValueError` naming `source` when it cannot be read or has no plane and none is given.
    """
    with open_rows(source) as rows:
        if plane is None and rows.shared_plane is None and not rows.has("plane"):
            raise ValueError(f"{source}: the set has no hitting plane; pass plane=(nx, ny, nz, d)")
        return track_to_npz(
            model,
            rows,
            out,
            plane=plane,
            config=config,
            chunk=chunk,
            dtype=dtype,
            use_measured_spin=use_measured_spin,
        )
