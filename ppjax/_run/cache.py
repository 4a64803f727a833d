"""JAX's persistent compilation cache: compiled programs kept on disk, so a new process skips compiling.

The library never turns it on by itself (importing ppjax changes no JAX setting): the `ppjax` command line
does, unless `PPJAX_NO_CACHE=1`, and robot code calls `enable_compilation_cache()` once at start-up, before
its first `Tracker` or `track` call.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir_from_env", "default_cache_dir", "enable_compilation_cache"]

ENV_DIR = "PPJAX_CACHE_DIR"
ENV_OFF = "PPJAX_NO_CACHE"
# Programs that compile faster than this are not written (each entry costs a file read on the next start;
# below this a compile is about as cheap). The costly ones (`track`, the Tracker's step) take seconds.
MIN_COMPILE_TIME_S = 0.1


def default_cache_dir() -> Path:
    """`$PPJAX_CACHE_DIR` if set, else `$XDG_CACHE_HOME/ppjax/jax` (default `~/.cache/ppjax/jax`)."""
    env = os.environ.get(ENV_DIR)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "ppjax" / "jax"


def cache_dir_from_env() -> Path | None:
    """The folder the command line caches compiled programs in: `default_cache_dir()`, or None where the
    environment turns the cache off (`PPJAX_NO_CACHE` set to anything but "", "0")."""
    if os.environ.get(ENV_OFF, "") not in ("", "0"):
        return None
    return default_cache_dir()


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache for this process, in the folder `path`.

    Every program that takes more than 0.1 s to compile is written there, and a later process that compiles
    the same program (same function, shapes, dtypes, static options, JAX version and machine) loads it
    instead: a new process's first `Tracker.update` or `track` call then takes well under a second rather
    than seconds. Call it once at start-up, before the first compile (a call after one also works: the cache
    is set up anew).

    This sets global JAX options (`jax_compilation_cache_dir` and the thresholds of what is cached), which
    is why the library never calls it itself.

    **Arguments:**

    - `path`: the cache folder (created if missing). Default: `$PPJAX_CACHE_DIR` if set, else
      `~/.cache/ppjax/jax` (`$XDG_CACHE_HOME/ppjax/jax` where that is set).

    **Returns:** the folder used.
    """
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    folder = Path(default_cache_dir() if path is None else path).expanduser()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"compilation cache: cannot create the folder {folder}: {e.strerror or e}") from e
    compilation_cache.reset_cache()  # a compile before this call may have settled "no cache" for the process
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
