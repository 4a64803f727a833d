"""The command line's first contact: `--help` without JAX, every option checked before any work, the
persistent compilation cache, `ppjax calibrate`, friendly NPZ input.

Cheap by design: nothing here compiles `track`; the one test that compiles the Tracker in fresh processes is
marked slow.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import ppjax
from ppjax import _cli
from ppjax._data import chunks as _chunks
from ppjax._run import aot as _aot
from ppjax._run import cache as _cache

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _python(code: str, **env) -> subprocess.CompletedProcess:
    """`code` in a fresh interpreter that imports this checkout's ppjax."""
    return subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=600,
        env={**ENV, **env},
        cwd=ROOT,
    )


def run_cli(capsys, *argv):
    rc = _cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def _one_line(err: str, command: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"ppjax {command}: error: "), err
    return lines[0]


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if any data is loaded or any computation starts."""

    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the options were checked")

    from ppjax._data import sets as _data
    from ppjax._eval import evaluate as _evaluate

    monkeypatch.setattr(_data, "load_trajectories", forbidden)
    monkeypatch.setattr(_chunks, "open_rows", forbidden)
    monkeypatch.setattr(_evaluate, "evaluate_set", forbidden)
    monkeypatch.setattr(_cli, "_start_jax", forbidden)


# ------------------------------------------------------------------------------------------------------------
# --help and bad arguments answer without JAX


HELP_CODE = """
import sys
from ppjax import _cli
from ppjax.calibration import __main__ as cal
for argv in (["--help"], ["--version"], ["track", "--help"], ["evaluate", "--help"], ["simulate", "--help"],
             ["calibrate", "--help"], ["frobnicate"], ["track"], ["evaluate", "x", "--rows", "-1"]):
    try:
        _cli.main(argv)
    except SystemExit as e:
        print("@@", argv[0], e.code)
try:
    cal.main(["fit", "--help"])
except SystemExit as e:
    print("@@ calibration", e.code)
heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "equinox", "optax"))
print("@@ heavy", heavy)
"""


def test_help_and_bad_arguments_never_import_jax():
    proc = _python(HELP_CODE)
    assert proc.returncode == 0, proc.stderr
    codes = [line[3:] for line in proc.stdout.splitlines() if line.startswith("@@ ")]
    assert codes == [
        "--help 0", "--version 0", "track 0", "evaluate 0", "simulate 0", "calibrate 0", "frobnicate 2",
        "track 2", "evaluate 2", "calibration 0", "heavy []",
    ]  # fmt: skip
    assert "ppjax 0." in proc.stdout  # --version
    assert "usage: ppjax calibrate" in proc.stdout and "status_code" in proc.stdout  # track's output layout
    assert "Traceback" not in proc.stderr


def test_import_is_lazy_and_the_public_api_explicit():
    proc = _python(
        "import sys, ppjax\n"
        "print(any(m.split('.')[0] == 'jax' for m in sys.modules))\n"
        "print(ppjax.track.__module__, ppjax.STATUS_NAMES[0], ppjax.Tracker.__name__)\n"
        "import jax\n"
        "print(jax.config.jax_enable_x64, jax.config.jax_compilation_cache_dir)\n"
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n")[:3] == ["False", "ppjax._run.batch ok Tracker", "False None"]
    # The names of the type checkers' block are exactly those exported, each from the module that defines it.
    tree = ast.parse((ROOT / "ppjax" / "__init__.py").read_text())
    checked = {
        alias.asname: f".{node.module}"
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.level == 1
        for alias in node.names
    }
    assert checked == ppjax._EXPORTS
    assert ppjax.__all__ == sorted(checked)
    for name in ppjax.__all__:
        assert getattr(ppjax, name) is not None and name in dir(ppjax)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ppjax.nope  # noqa: B018


# ------------------------------------------------------------------------------------------------------------
# Every option checked before any work


def test_plots_without_matplotlib_fails_before_loading(capsys, tmp_path, monkeypatch, no_work):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` raises ImportError
    out_json = tmp_path / "out.json"
    data = ROOT / "data" / "synthetic_200hz.npz"
    rc, stdout, err = run_cli(capsys, "evaluate", data, "--plots", tmp_path / "figs", "--json", out_json)
    assert rc == 2 and stdout == ""
    assert "pip install 'ppjax[plot]'" in _one_line(err, "evaluate")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["track", "{data}", "--out", "{tmp}/no/such/folder/out.npz"], r"--out .* does not exist"),
        (["track", "{data}", "--out", "{tmp}"], r"--out .*: is a folder"),
        (["track", "{data}", "--out", "{tmp}/o.npz", "--params", "{tmp}/p.json"], r"p\.json: no such file"),
        (["evaluate", "{data}", "{tmp}/second.npz", "--quiet"], r"second\.npz: no such file"),
        (["evaluate", "{data}", "--json", "{tmp}/x/y.json"], r"--json .* does not exist"),
        (["evaluate", "{data}", "--baselines", "poly,magic"], r"--baselines: unknown \['magic'\]"),
        (["evaluate", "{data}", "--plots", "{data}"], r"--plots .*: exists and is not a folder"),
        (
            ["calibrate", "{data}", "--out", "{tmp}/p.json", "--init", "{tmp}/i.json"],
            r"i\.json: no such file",
        ),
        (["calibrate", "{tmp}/none", "--out", "{tmp}/p.json"], r"none: no such file"),
        (["simulate", "--out", "{tmp}/no/s.npz"], r"--out .* does not exist"),
    ],
)
def test_options_are_checked_before_any_work(capsys, tmp_path, no_work, argv, message):
    import re

    data = ROOT / "data" / "synthetic_200hz.npz"
    argv = [a.format(data=data, tmp=tmp_path) for a in argv]
    rc, stdout, err = run_cli(capsys, *argv)
    assert rc == 2 and stdout == ""
    assert re.search(message, _one_line(err, argv[0])), err
    assert list(tmp_path.iterdir()) == []


def test_evaluate_json_keeps_the_sets_done_when_a_later_one_fails(capsys, tmp_path, monkeypatch):
    """Two sets; the second fails: the JSON holds the first, marked incomplete, and is never half-written."""
    from ppjax._data import sets as _data
    from ppjax._eval import evaluate as _evaluate
    from ppjax._eval import report as _report

    calls = []

    def fake_evaluate(traj, params, **kwargs):
        calls.append(kwargs["name"])
        if len(calls) == 2:
            raise ValueError(f"{kwargs['name']}: something late went wrong")
        return {"summary": {"name": kwargs["name"]}, "arrays": {}}

    monkeypatch.setattr(_data, "load_trajectories", lambda path: None)
    monkeypatch.setattr(_evaluate, "evaluate_set", fake_evaluate)
    monkeypatch.setattr(_report, "format_report", lambda summary, rows: f"report of {summary['name']}")
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    a.write_bytes(b"")
    b.write_bytes(b"")
    out = tmp_path / "out.json"
    rc, stdout, err = run_cli(capsys, "evaluate", a, b, "--json", out, "--quiet")
    assert rc == 2 and "something late went wrong" in _one_line(err, "evaluate")
    assert calls == ["a", "b"] and "report of a" in stdout
    doc = json.loads(out.read_text())
    assert doc == {"complete": False, "sets": [{"name": "a", "input": str(a)}]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "b.npz", "out.json"]  # no temporary files


# ------------------------------------------------------------------------------------------------------------
# ppjax calibrate = python -m ppjax.calibration fit


def _options(parser):
    return {a.dest: (tuple(a.option_strings), a.default, a.choices, a.nargs) for a in parser._actions}


def test_calibrate_has_the_options_of_calibration_fit(capsys, tmp_path, monkeypatch):
    from ppjax.calibration import __main__ as cal

    def subparser(parser, name):
        return next(
            a for a in parser._actions if hasattr(a, "choices") and isinstance(a.choices, dict)
        ).choices[name]

    assert _options(subparser(_cli.build_parser(), "calibrate")) == _options(
        subparser(cal.build_parser(), "fit")
    )
    # It runs the fit command with the parsed options (the fit itself is tested in test_calibration).
    seen = {}
    monkeypatch.setattr(cal, "_cmd_fit", lambda args: seen.update(vars(args)) or 0)
    monkeypatch.setattr(_cli, "_start_jax", lambda: None)
    data = ROOT / "data" / "synthetic_200hz.npz"
    rc, _, err = run_cli(capsys, "calibrate", data, "--out", tmp_path / "p.json", "--steps", "5")
    assert rc == 0, err
    assert seen["inputs"] == [str(data)] and seen["steps"] == 5 and seen["loss"] == "fit"
    assert seen["spin_mixture"] == "auto"


def test_calibration_is_a_layer_on_top_of_the_library(tmp_path):
    """No module of ppjax imports the calibration package (its command comes in through an entry point), and
    the package installs as `ppjax.calibration`, under no generic top-level name."""
    for path in (ROOT / "ppjax").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            assert not any(n.split(".")[:1] == ["calibration"] or "calibration" in n for n in names), path
    try:
        from importlib.metadata import distribution

        entry = [e for e in distribution("ppjax").entry_points if e.group == _cli.COMMANDS_GROUP]
    except Exception:  # a checkout that is not pip-installed: no entry points, no installed layout
        pytest.skip("ppjax is not installed (pip install -e .): no entry points to check")
    assert [e.value for e in entry] == ["ppjax.calibration.__main__:register"]
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "import ppjax.calibration\ntry:\n import calibration\nexcept ImportError:\n print('none')",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,  # away from the checkout: only what is installed
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "none", proc.stderr


# ------------------------------------------------------------------------------------------------------------
# The persistent compilation cache


@pytest.fixture
def restore_jax_cache():
    from jax.experimental.compilation_cache import compilation_cache

    names = (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
        "jax_enable_compilation_cache",
    )
    before = {n: getattr(jax.config, n) for n in names}
    yield
    for n, v in before.items():
        jax.config.update(n, v)
    compilation_cache.reset_cache()


def test_cache_folder_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("PPJAX_NO_CACHE", raising=False)
    monkeypatch.delenv("PPJAX_CACHE_DIR", raising=False)
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert _cache.cache_dir_from_env() == tmp_path / ".cache" / "ppjax" / "jax"
    monkeypatch.setenv("PPJAX_CACHE_DIR", str(tmp_path / "elsewhere"))
    assert _cache.cache_dir_from_env() == tmp_path / "elsewhere"
    for off in ("1", "yes"):
        monkeypatch.setenv("PPJAX_NO_CACHE", off)
        assert _cache.cache_dir_from_env() is None
    monkeypatch.setenv("PPJAX_NO_CACHE", "0")
    assert _cache.cache_dir_from_env() == tmp_path / "elsewhere"


def test_cli_turns_the_cache_on_unless_told_not_to(monkeypatch, tmp_path, restore_jax_cache):
    monkeypatch.setenv("PPJAX_CACHE_DIR", str(tmp_path / "c"))
    monkeypatch.setenv("PPJAX_NO_CACHE", "1")
    _cli._start_jax()
    assert jax.config.jax_compilation_cache_dir != str(tmp_path / "c") and jax.config.jax_enable_x64
    monkeypatch.setenv("PPJAX_NO_CACHE", "")
    _cli._start_jax()
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c") and (tmp_path / "c").is_dir()
    assert _aot.cache_folder() == tmp_path / "c"


def test_enable_compilation_cache_writes_compiled_programs(tmp_path, restore_jax_cache):
    folder = ppjax.enable_compilation_cache(tmp_path / "jax")
    assert folder == tmp_path / "jax"
    assert jax.config.jax_persistent_cache_min_compile_time_secs == _cache.MIN_COMPILE_TIME_S
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # this tiny program too
    f = jax.jit(lambda x: jax.numpy.sin(x) * 3.0 + x**2)
    jax.block_until_ready(f(np.arange(7.0)))
    assert any(p.name.startswith("jit__lambda") for p in folder.iterdir())


def test_enable_compilation_cache_names_an_unusable_folder(tmp_path, restore_jax_cache):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OSError, match="cannot create the folder"):
        ppjax.enable_compilation_cache(blocker / "jax")


def test_stored_tracker_that_cannot_be_read_is_ignored(tmp_path, monkeypatch):
    monkeypatch.setattr(_aot, "cache_folder", lambda: tmp_path)
    key = ("float64", "some structure")
    assert _aot.load("tracker", key) is None  # nothing stored
    path = _aot._path("tracker", key)
    path.write_bytes(b"not a pickle")
    assert _aot.load("tracker", key) is None
    assert _aot._path("tracker", ("float32", "some structure")) != path


TRACKER_CODE = """
import sys, time
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
import ppjax
from ppjax._run import tracker as _tracker
ppjax.enable_compilation_cache(sys.argv[1])
if sys.argv[2] == "warm":  # must come from the disk: compiling would fail
    _tracker._compile_tracker_step = None
tic = time.perf_counter()
tracker = ppjax.Tracker(ppjax.BallParams(), [1.0, 0.0, 0.0, 1.67])
for k in range(40):
    pred = tracker.update(0.005 * k, [-1.2 + 0.03 * k, 0.01 * k, 0.3 + 0.02 * k - 0.1 * (0.005 * k) ** 2 * 49])
print(repr(pred.hit.tolist()), bool(pred.valid), tracker.status)
"""


@pytest.mark.slow
def test_tracker_starts_from_the_stored_program(tmp_path):
    """A fresh process with the cache on compiles the Tracker once; the next one loads it and predicts the same."""
    cold = subprocess.run(
        [sys.executable, "-c", TRACKER_CODE, str(tmp_path), "cold"], capture_output=True, text=True, env=ENV,
        timeout=600,
    )  # fmt: skip
    assert cold.returncode == 0, cold.stderr
    assert len(list(tmp_path.glob("ppjax-tracker-*.aot"))) == 1
    warm = subprocess.run(
        [sys.executable, "-c", TRACKER_CODE, str(tmp_path), "warm"], capture_output=True, text=True, env=ENV,
        timeout=600,
    )  # fmt: skip
    assert warm.returncode == 0, warm.stderr
    assert warm.stdout == cold.stdout and "True" in cold.stdout


TRACK_CODE = """
import sys
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
import ppjax
from ppjax import simulate
from ppjax._run.batch import track_concrete
ppjax.enable_compilation_cache(sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # JAX caches it however fast it compiles
data = simulate(3, seed=5)
res = track_concrete(ppjax.BallParams(), data.t, data.pos, data.mask, data.plane)
print(repr(np.asarray(res.steps.hit[:, -1]).tolist()), np.asarray(res.status).tolist())
"""


def _run_track(folder):
    return subprocess.run(
        [sys.executable, "-c", TRACK_CODE, str(folder)], capture_output=True, text=True, env=ENV, timeout=600
    )


@pytest.mark.slow
def test_batch_program_from_the_jax_cache_is_not_stored(tmp_path):
    """A batch program that JAX's persistent cache supplied is not written as a stored program: stored, it
    would load in the next process and fail when run (XLA-CPU: "Function ... not found")."""
    cold = _run_track(tmp_path)
    assert cold.returncode == 0, cold.stderr
    stored = list(tmp_path.glob("ppjax-track-*.aot"))
    assert len(stored) == 1  # compiled here: stored
    stored[0].unlink()
    from_jax_cache, again = _run_track(tmp_path), _run_track(tmp_path)
    assert from_jax_cache.returncode == 0, from_jax_cache.stderr
    assert again.returncode == 0, again.stderr  # it would load what the one before it stored
    assert not list(tmp_path.glob("ppjax-track-*.aot"))
    assert cold.stdout == from_jax_cache.stdout == again.stdout and cold.stdout.endswith(" [0, 0, 0]\n")


# ------------------------------------------------------------------------------------------------------------
# Friendly data: an NPZ without names


def test_npz_without_names_gets_row_numbers(tmp_path):
    path = tmp_path / "set.npz"
    rng = np.random.default_rng(0)
    t = np.tile(np.arange(5) * 0.01, (3, 1))
    np.savez(path, t=t, pos=rng.normal(size=(3, 5, 3)), mask=np.ones((3, 5), bool))
    traj = ppjax.load_trajectories(path)
    assert traj.names.tolist() == ["0", "1", "2"]
    assert [r.name for r in traj.report] == ["0", "1", "2"]
    for limit in (_chunks.LOAD_LIMIT, 0):  # loaded, and streamed block by block
        with _chunks.open_rows(path, load_limit=limit) as rows:
            assert rows.streamed == (limit == 0)
            assert rows.read("names", 0, 2).tolist() == ["0", "1"]
            assert rows.read("names", 2, 3).tolist() == ["2"]
    np.savez(path, t=t, pos=rng.normal(size=(3, 5, 3)), mask=np.ones((3, 5), bool), names=np.arange(3))
    with pytest.raises(ValueError, match="'names' must be a string array"):
        ppjax.load_trajectories(path)
    with pytest.raises(ValueError, match="'names' must be a string array"):
        _chunks.open_rows(path, load_limit=0)


@pytest.mark.slow
def test_cli_track_from_the_stored_program_gives_the_same_file(tmp_path):
    """`ppjax track` twice on one cache folder (the second loads the compiled program), and once without the
    cache (plain `track`): three identical files."""
    data = tmp_path / "set.npz"
    ppjax.save_trajectories(
        ppjax.load_trajectories(ROOT / "data" / "synthetic_200hz.npz").select(range(3)), data
    )
    cache = tmp_path / "cache"
    outs = []
    for run, off in (("cold", ""), ("warm", ""), ("off", "1")):
        out = tmp_path / f"{run}.npz"
        proc = subprocess.run(
            [sys.executable, "-m", "ppjax._cli", "track", str(data), "--out", str(out)],
            capture_output=True, text=True, timeout=600, cwd=tmp_path,
            env={**ENV, "PPJAX_CACHE_DIR": str(cache), "PPJAX_NO_CACHE": off},
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        outs.append(out)
        if run == "cold":
            assert len(list(cache.glob("ppjax-track-*.aot"))) == 1
    with np.load(outs[0]) as a, np.load(outs[1]) as b, np.load(outs[2]) as c:
        assert a.files == b.files == c.files
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])
            np.testing.assert_array_equal(a[key], c[key])
