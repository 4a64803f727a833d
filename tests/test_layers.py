"""The package's layers: each imports only from the layers below it (and the shared `_atomic` writer and the
`_compat` shims).

`ppjax._model` (the model and its math) < `ppjax._run` (the capture step, batched and streaming) <
`ppjax._data` (trajectory sets, chunks, synthetic shots) < `ppjax._eval` (metrics, evaluation, reports) <
the public API (`ppjax/__init__.py`) and the command line (`ppjax/_cli.py`).
"""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "ppjax"
LAYERS = ["_model", "_run", "_data", "_eval"]


def _imported_layers(path: Path) -> set[str]:
    """The ppjax subpackages a module of `ppjax/<layer>/` imports, relative or absolute."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level == 2 and node.module:
                out.add(node.module.split(".")[0])
            elif node.level == 0 and node.module and node.module.split(".")[0] == "ppjax":
                parts = node.module.split(".")
                out.add(parts[1] if len(parts) > 1 else "")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "ppjax" and len(parts) > 1:
                    out.add(parts[1])
    return out


@pytest.mark.parametrize("layer", LAYERS)
def test_a_layer_imports_only_the_layers_below(layer):
    allowed = set(LAYERS[: LAYERS.index(layer)]) | {"_atomic", "_compat"}
    modules = sorted((PKG / layer).glob("*.py"))
    assert modules, layer
    for path in modules:
        above = _imported_layers(path) - allowed
        assert not above, (
            f"ppjax/{layer}/{path.name} imports {sorted(above)}, a layer above it or the package"
        )


def test_every_module_lives_in_a_layer():
    flat = sorted(p.name for p in PKG.glob("*.py"))
    assert flat == ["__init__.py", "__main__.py", "_atomic.py", "_cli.py", "_compat.py"]


def test_every_layer_is_installed():
    import tomllib

    with open(PKG.parent / "pyproject.toml", "rb") as f:
        packages = tomllib.load(f)["tool"]["setuptools"]["packages"]
    assert {f"ppjax.{layer}" for layer in LAYERS} <= set(packages)
