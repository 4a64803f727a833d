"""Shared test set-up: float64 available, a `dtype` fixture over float64 and float32, `tree_allclose`, and each
module's compiled programs released after it (the default set stays under 3 GiB in one process), or sooner where
they near the kernel's limit on memory maps.

How to keep the default run fast (share compiled programs and fixtures, small shapes, `@pytest.mark.slow` for
end-to-end runs): tests/README.md.
"""

import contextlib
import gc
import importlib.util
import os
import sys
from pathlib import Path

# Compiling dominates the tests' time (one filter program: ~10 s of tracing, ~20 s of XLA), their shapes are tiny,
# and the arithmetic is the same: the tests compile with XLA's CPU back-end optimisations off (about 40% less
# compile time). Set XLA_FLAGS yourself to test with other flags.
os.environ.setdefault(
    "XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Float64 must exist for the float64 half of the `dtype` fixture. The library follows the dtype of its inputs,
# so float32 tests pass float32 arrays explicitly.
jax.config.update("jax_enable_x64", True)
# The CLI's persistent compilation cache stays off in tests (run in-process, it would persist programs across
# runs and write to the user's cache folder); tests of the cache turn it on in a temporary folder.
os.environ.setdefault("PPJAX_NO_CACHE", "1")

if importlib.util.find_spec("ppjax") is None:  # a checkout that is not pip-installed
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# The jaxtyping annotations are checked at run time in the tests: every annotated function and module of ppjax
# and calibration, imported after this line, checks its arguments' types and shapes (consistent named axes
# within a call) with beartype, so an annotation that lies fails a test. An int where a float is annotated is
# accepted (PEP 484's numeric tower), as static checkers accept it.
from jaxtyping import install_import_hook  # noqa: E402

install_import_hook(
    ["ppjax", "calibration"], "beartype.beartype(conf=beartype.BeartypeConf(is_pep484_tower=True))"
)


@contextlib.contextmanager
def types_unchecked():
    """Run-time type checks off, for tests that pass what the annotations exclude on purpose (a string for a
    plane, a ragged list): they check the boundary's own messages, which a user sees."""
    import jaxtyping

    before = jaxtyping.config.jaxtyping_disable
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", before)


def pytest_configure(config):
    """No implicit rank promotion anywhere in the tests: a broadcast the code means is written out (`x[None, :]`),
    so a shape slip is an error rather than a silent broadcast."""
    jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """After each module, drop JAX's compiled programs: modules rarely share shapes, and the executables of the
    whole run held at once would take several GiB."""
    yield
    _release_compiled()


def _release_compiled():
    jax.clear_caches()
    gc.collect()


def _map_limit() -> int | None:
    """The kernel's limit on a process's memory maps (Linux), else None."""
    try:
        with open("/proc/sys/vm/max_map_count") as limit:
            return int(limit.read())
    except OSError:
        return None


_MAP_LIMIT = _map_limit()


@pytest.fixture(autouse=True)
def _release_compiled_programs_near_the_map_limit():
    """Each compiled program holds memory maps until it is released; past the kernel's limit (`vm.max_map_count`,
    65530 by default) the next compile aborts the process ("Cannot allocate memory" from LLVM), however much
    memory is free. So after any test that leaves the process holding more than half the limit, every compiled
    program is released (what the module still needs compiles again)."""
    yield
    if _MAP_LIMIT is None:
        return
    with open("/proc/self/maps") as maps:
        if sum(1 for _ in maps) > _MAP_LIMIT // 2:
            _release_compiled()


@pytest.fixture(params=[np.float64, np.float32], ids=["float64", "float32"])
def dtype(request):
    """The floating dtype a test runs in; build every input array with it."""
    return request.param


# For a test whose float32 half is another compile of a heavy program that the float64 half already checks: float64
# in the default run, float32 in the slow one (`@pytest.mark.parametrize("dtype", DTYPE_F32_SLOW, ids=DTYPE_IDS)`).
DTYPE_IDS = ["float64", "float32"]
DTYPE_F32_SLOW = [np.float64, pytest.param(np.float32, marks=pytest.mark.slow)]


def tree_allclose(a, b, rtol=1e-5, atol=1e-8) -> bool:
    """Whether two pytrees have the same structure and all their leaves are close (`numpy.allclose`)."""
    leaves_a, tree_a = jax.tree.flatten(a)
    leaves_b, tree_b = jax.tree.flatten(b)
    if tree_a != tree_b:
        return False
    return all(
        np.shape(x) == np.shape(y) and np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)
        for x, y in zip(leaves_a, leaves_b)
    )
