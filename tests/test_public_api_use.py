"""The benchmarks, notebooks and examples use ppjax's public API only: none of them imports a private module.

A private module is a dotted name under `ppjax` with a part that starts with `_` (`ppjax._synth`,
`ppjax.calibration._validate`, `ppjax.calibration.__main__`). Found by reading the code, not by running it:
imports (`import ppjax._x`, `from ppjax._x import y`, `from ppjax import _x`), attribute chains on a ppjax module
(`ppjax._params.PARAM_NAMES`), and module names passed as strings (`python -m ppjax._cli`). Notebooks: the
source of their code cells. Probes of the internals live in tools/, which this test leaves alone.
"""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest
from conftest import types_unchecked

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("benchmarks", "notebooks", "examples")

_MODULE_NAME = re.compile(r"ppjax(\.[A-Za-z_]\w*)+")


def _private_prefix(dotted: str) -> str | None:
    """`dotted` up to its first private part (`ppjax._params` of `ppjax._params.PARAM_NAMES`), or None."""
    parts = dotted.split(".")
    if parts[0] != "ppjax":
        return None
    for i, part in enumerate(parts[1:], 1):
        if part.startswith("_") and part != "__version__":
            return ".".join(parts[: i + 1])
    return None


def _private(dotted: str) -> bool:
    return _private_prefix(dotted) is not None


def _dotted(node: ast.AST) -> str | None:
    """`a.b.c` for an attribute chain on a plain name, else None."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    return ".".join([node.id, *reversed(parts)]) if isinstance(node, ast.Name) else None


def private_uses(source: str) -> set[str]:
    """Every private ppjax module (or name taken from one) that `source` imports or reaches."""
    tree = ast.parse(source)
    modules = {}  # local name -> the ppjax module it is bound to
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "ppjax":
                    modules[alias.asname or "ppjax"] = alias.name if alias.asname else "ppjax"
                    found |= {alias.name} if _private(alias.name) else set()
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] != "ppjax":
                continue
            for alias in node.names:
                full = f"{node.module}.{alias.name}"
                modules[alias.asname or alias.name] = full
                found |= {full} if _private(full) else set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):  # nested chains give the same name, cut at its first private part
            dotted = _dotted(node)
            head = dotted and dotted.split(".")[0]
            if head in modules and not _private(modules[head]):
                prefix = _private_prefix(".".join([modules[head], *dotted.split(".")[1:]]))
                found |= {prefix} if prefix else set()
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            if _MODULE_NAME.fullmatch(node.value) and _private(node.value):
                found.add(node.value)
    return found


def _code_of(path: Path) -> str:
    if path.suffix != ".ipynb":
        return path.read_text()
    cells = json.loads(path.read_text())["cells"]
    lines = []
    for cell in cells:
        if cell["cell_type"] == "code":
            source = "".join(cell["source"])
            # IPython magics and shell lines are not Python.
            lines += ["" if line.lstrip().startswith(("%", "!")) else line for line in source.splitlines()]
    return "\n".join(lines)


FILES = sorted(
    p.relative_to(ROOT).as_posix()
    for folder in FOLDERS
    for pattern in ("*.py", "*.ipynb")
    for p in (ROOT / folder).rglob(pattern)
    if "__pycache__" not in p.parts and ".ipynb_checkpoints" not in p.parts
)


def test_the_checker_finds_each_kind_of_private_use():
    source = (
        "import ppjax\nimport ppjax._track as T\nfrom ppjax import _plots, calibration\n"
        "from ppjax._synth import generate\nfrom ppjax.calibration._validate import _tune\n"
        "x = ppjax._params.PARAM_NAMES\ny = calibration._fit.run\ncli = ['-m', 'ppjax._cli']\n"
        "ok = ppjax.simulate, ppjax.__version__, calibration.fit, T.anything\n"
        "text = 'a docstring naming ppjax._report in passing'\n"
    )
    assert private_uses(source) == {
        "ppjax._track",
        "ppjax._plots",
        "ppjax._synth.generate",
        "ppjax.calibration._validate._tune",
        "ppjax._params",
        "ppjax.calibration._fit",
        "ppjax._cli",
    }
    public = "import ppjax\nfrom ppjax import calibration\nppjax.track; calibration.fit\n"
    assert private_uses(public) == set()


def test_the_folders_hold_files_to_check():
    assert {"notebooks/01_synthetic.ipynb", "benchmarks/bench_track.py"} <= set(FILES)


@pytest.mark.parametrize("name", FILES)
def test_no_private_module_is_imported(name):
    used = private_uses(_code_of(ROOT / name))
    assert used == set(), (
        f"{name} uses private ppjax names; use the public API (ppjax.__all__, calibration's)"
    )


# ------------------------------------------------------------------------------------------------------------
# The public helpers the notebooks and benchmarks use: what they return, and a clear error on what they do not take


def test_model_dict_round_trip_and_its_errors():
    import ppjax

    model = ppjax.Model(ppjax.BallParams(k_d=0.12, rebound="friction"), ppjax.FilterConfig(meas_std=0.004))
    values = ppjax.model_to_dict(model)
    assert values["k_d"] == pytest.approx(0.12) and values["rebound"] == "friction"
    assert values["filter"]["meas_std"] == pytest.approx(0.004)
    assert ppjax.model_to_dict(ppjax.model_from_dict(json.loads(json.dumps(values)))) == values
    with types_unchecked(), pytest.raises(TypeError, match="expected a ppjax.Model, got BallParams"):
        ppjax.model_to_dict(model.params)
    with types_unchecked(), pytest.raises(TypeError, match="JSON object"):
        ppjax.model_from_dict([("k_d", 0.1)])
    with pytest.raises(ValueError, match="unknown parameter"):
        ppjax.model_from_dict({"k_q": 0.1})


def test_json_ready_and_the_report_helpers_refuse_what_is_not_an_evaluation():
    import numpy as np

    import ppjax

    got = ppjax.json_ready({"a": np.arange(2), 3: np.float32(np.nan), "b": (np.bool_(True), np.int64(4))})
    assert json.dumps(got, allow_nan=False) == '{"a": [0, 1], "3": null, "b": [true, 4]}'
    with types_unchecked(), pytest.raises(TypeError, match=r"evaluate_set\(\.\.\.\)\['summary'\]"):
        ppjax.format_report({"name": "not a summary"})
    with types_unchecked(), pytest.raises(TypeError, match="result of evaluate_set"):
        ppjax.save_figures({"summary": {}}, "never_written")
    assert not (ROOT / "never_written").exists()
