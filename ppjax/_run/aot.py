"""Compiled programs kept on disk whole (traced, lowered and compiled), for a fast start of a new process.

JAX's persistent compilation cache (`enable_compilation_cache`) skips XLA's compile, but a new process still
traces and lowers the Python function first: for the Tracker's step and for `track`'s batch program that is
most of what remains. Where the cache is on, the Tracker's programs and the batch programs of the command line
(`batch.track_concrete`) are also written to its folder as serialized executables
(`jax.experimental.serialize_executable`), with what is needed to call them, under a key of everything they
depend on: the static structure (dtypes, static options), the JAX and jaxlib versions, the device and CPU, and
the source of ppjax itself. A file that cannot be read (another version, damaged) is ignored and rewritten.

Only a program that XLA compiled in this process is stored (`compile_and_save`). One that JAX's own persistent
cache supplied serializes, on the CPU, without some of its compiled functions: stored, it loads in the next
process and fails when run ("NOT_FOUND: Function compare_convert_fusion.18 not found").
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import pickle
import platform
import threading
from pathlib import Path

import jax
import jaxlib

from .._atomic import atomic_path

__all__ = ["cache_folder", "compile_and_save", "load", "release_free_heap", "save"]

_FORMAT = 2  # bumped when the layout of a stored file changes
_CACHE_HIT = "/jax/compilation_cache/cache_hits"  # the `jax.monitoring` event of a persistent-cache hit


def cache_folder() -> Path | None:
    """The persistent compilation cache's folder, where one is set (`enable_compilation_cache`), else None."""
    folder = jax.config.jax_compilation_cache_dir
    return None if not folder or not jax.config.jax_enable_compilation_cache else Path(folder)


def _source_digest() -> str:
    h = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


_SOURCE = None


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            return next((line for line in fh if line.startswith(("flags", "Features"))), "")
    except OSError:
        return platform.processor()


def _path(name: str, key) -> Path | None:
    global _SOURCE
    folder = cache_folder()
    if folder is None:
        return None
    if _SOURCE is None:
        _SOURCE = _source_digest()
    dev = jax.devices()[0]
    parts = (
        _FORMAT,
        name,
        repr(key),
        jax.__version__,
        jaxlib.__version__,
        dev.platform,
        dev.device_kind,
        platform.machine(),
        _cpu_flags(),
        os.environ.get("XLA_FLAGS", ""),
        bool(jax.config.jax_enable_x64),
        _SOURCE,
    )
    digest = hashlib.sha256(repr(parts).encode()).hexdigest()[:32]
    return folder / f"ppjax-{name}-{digest}.aot"


def save(name: str, key, compiled: dict, extra) -> None:
    """Store `compiled` (name -> a `jax.stages.Compiled`) and the picklable `extra` under `key`.

    Best effort: a folder that cannot be written costs the next process its start-up time, nothing else."""
    from jax.experimental.serialize_executable import serialize

    path = _path(name, key)
    if path is None:
        return
    try:
        blob = pickle.dumps(({k: serialize(c) for k, c in compiled.items()}, extra))
        with atomic_path(path) as tmp:
            tmp.write_bytes(blob)
    except (OSError, TypeError, ValueError, pickle.PicklingError, jax.errors.JaxRuntimeError):
        pass


# The cache-hit counts of the `compile_and_save` calls in progress. One listener, registered once and never
# removed, feeds them all: JAX before 0.8.1 has no public way to unregister a `jax.monitoring` listener.
_LISTENING: dict[int, list[str]] = {}  # id -> hits: two empty lists are equal, not the same
_LISTENING_LOCK = threading.Lock()
_LISTENER_REGISTERED = False


def _on_event(event: str, **kwargs) -> None:
    if event == _CACHE_HIT:
        with _LISTENING_LOCK:
            for hits in _LISTENING.values():
                hits.append(event)


def _listen_for_cache_hits() -> None:
    global _LISTENER_REGISTERED
    with _LISTENING_LOCK:
        if not _LISTENER_REGISTERED:
            jax.monitoring.register_event_listener(_on_event)
            _LISTENER_REGISTERED = True


def compile_and_save(name: str, key, lowered: dict, extra) -> dict:
    """`{name: lowered.compile()}` for the `jax.stages.Lowered` programs in `lowered`, stored under `key` with
    `extra` (`save`) where XLA compiled every one of them here, not where JAX's persistent cache supplied
    one (see the module docstring)."""
    hits = []
    _listen_for_cache_hits()
    with _LISTENING_LOCK:
        _LISTENING[id(hits)] = hits
    try:
        compiled = {k: v.compile() for k, v in lowered.items()}
    finally:
        with _LISTENING_LOCK:
            del _LISTENING[id(hits)]
    if not hits:
        save(name, key, compiled, extra)
    release_free_heap()
    return compiled


def load(name: str, key):
    """`(name -> callable, extra)` stored under `key`, or None (no cache folder, no file, or unreadable)."""
    from jax.experimental.serialize_executable import deserialize_and_load

    path = _path(name, key)
    if path is None or not path.is_file():
        return None
    try:
        stored, extra = pickle.loads(path.read_bytes())
        loaded = {k: deserialize_and_load(*v) for k, v in stored.items()}
    except Exception:  # any damage or mismatch: compile afresh (and overwrite the file)
        return None
    release_free_heap()
    return loaded, extra


def release_free_heap() -> None:
    """Hand the heap that compiling or loading a program used and freed back to the system (`malloc_trim`).

    XLA builds the whole program's analyses to compile or to load it, many times the size of what it keeps;
    glibc keeps what they freed, so without this the process would stay about as large as at that peak for
    the rest of its life. Best effort: nothing where the C library has no `malloc_trim`."""
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError, TypeError):
        pass
