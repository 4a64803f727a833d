"""The frozen predictor (`ppjax.export_predictor`, `ppjax export`): run by examples/frozen_predictor.py in a
process where ppjax cannot be imported, it predicts what `ppjax.Tracker` predicts from the same captures.

Each export is made once per module (a trace and lowering here, the compile in the exporter's own child
process); the frozen runs share one fresh process per export. The float32 half, the spin mixture and the
portable file's own compile in the loader are slow.
"""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import DTYPE_F32_SLOW, DTYPE_IDS

import ppjax
from ppjax import _cli
from ppjax._model.model import model_to_dict

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "frozen_predictor.py"
PLANE = np.array([1.0, 0.0, 0.0, 1.67])
# The MPI model's table is at x in [0, 2.74] m, 0.745 m up: the synthetic shots moved there.
MPI_SHIFT = np.array([1.37, 0.0, 0.745])

# In a fresh interpreter with JAX alone: ppjax made unimportable (checked), then the example's `load` on each
# folder (`case`: which file it picked), and the captures of every ball run through the folders marked to run.
RUN_FROZEN = r"""
import importlib.util, json, sys
import numpy as np
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name == "ppjax" or name.startswith("ppjax."):
            raise ImportError(name + " is not importable here")
sys.meta_path.insert(0, _Block())
try:
    import ppjax
    sys.exit("ppjax was importable")
except ImportError:
    pass
example, captures, out, jobs = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
spec = importlib.util.spec_from_file_location("frozen_predictor", example)
fp = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fp)
with np.load(captures) as z:
    t, pos = z["t"], z["pos"]
forms, results = {}, {}
for name, (folder, run) in jobs.items():
    step, state0, forms[name] = fp.load(folder)
    if not run:
        continue
    hits, covs, valid = [], [], []
    for tb, pb in zip(t, pos):
        state = state0
        for tk, pk in zip(tb - tb[0], pb):
            state, hit, hit_cov, ok = step(state, np.asarray(tk, state0.dtype), pk.astype(state0.dtype))
            hits.append(np.asarray(hit)); covs.append(np.asarray(hit_cov)); valid.append(bool(ok))
    results.update({name + "_hit": hits, name + "_cov": covs, name + "_valid": valid})
np.savez(out, **results)
print(json.dumps({"forms": forms, "modules": sorted(m for m in sys.modules if m.split(".")[0] == "ppjax")}))
"""


def run_frozen(tmp: Path, balls: dict, jobs: dict) -> tuple[dict, dict]:
    """`(forms, results)` of `RUN_FROZEN` on `balls` (t (B, T), pos (B, T, 3)); `jobs`: name -> (folder, run)."""
    captures, out = tmp / "captures.npz", tmp / "frozen_out.npz"
    np.savez(captures, t=balls["t"], pos=balls["pos"])
    jobs = {k: (str(folder), run) for k, (folder, run) in jobs.items()}
    cmd = [sys.executable, "-I", "-c", RUN_FROZEN, str(EXAMPLE), str(captures), str(out), json.dumps(jobs)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["modules"] == []
    with np.load(out) as z:
        return report["forms"], {k: z[k] for k in z.files}


def balls(shift=np.zeros(3)) -> dict:
    """Two shots of the shipped synthetic set, 60 captures each: one with a missing capture (NaN) and one
    with two, the second a whole ball later on the input's clock (each runs on its own from its first)."""
    with np.load(ROOT / "data" / "synthetic_200hz.npz") as z:
        t, pos = z["t"][:2, :60].copy(), z["pos"][:2, :60].copy() + shift
    pos[0, 20] = np.nan
    pos[1, [7, 30]] = np.nan
    t[1] += 100.0
    return {"t": t, "pos": pos}


def tracker_run(model, plane, data: dict, dtype) -> dict:
    """What `Tracker.update` says after each capture (a reset per ball), hit times on the ball's own clock."""
    tracker = ppjax.Tracker(model, plane, dtype=dtype)
    hits, covs, valid = [], [], []
    for tb, pb in zip(data["t"], data["pos"]):
        tracker.reset()
        for tk, pk in zip(tb, pb):
            pred = tracker.update(tk, pk)
            hit = pred.hit.copy()
            hit[3] -= tb[0] if pred.valid else 0.0
            hits.append(hit)
            covs.append(np.asarray(pred.hit_cov, np.float64))
            valid.append(bool(pred.valid))
    return {"hit": np.array(hits), "cov": np.array(covs), "valid": np.array(valid)}


class _Exports:
    """One export (and its frozen and Tracker runs) per case, made on first use."""

    def __init__(self, tmp: Path):
        self.tmp, self.done = tmp, {}

    def get(self, case: str, dtype) -> dict:
        key = (case, np.dtype(dtype).name)
        if key not in self.done:
            self.done[key] = self._make(case, np.dtype(dtype))
        return self.done[key]

    def _make(self, case, dtype) -> dict:
        model = {
            "mpi": lambda: ppjax.load_model(ROOT / "data" / "params_mpi.json"),
            "learned": _learned_model,
        }
        model = model.get(case, ppjax.Model)()
        plane = PLANE + np.r_[0, 0, 0, MPI_SHIFT[0]] if case == "mpi" else PLANE
        data = balls(MPI_SHIFT if case == "mpi" else np.zeros(3))
        folder = self.tmp / f"{case}_{dtype.name}"
        ppjax.export_predictor(model, plane, folder, dtype=dtype.name)
        return {"folder": folder, "model": model, "plane": plane, "data": data, "dtype": dtype}


def _learned_model() -> ppjax.Model:
    """A learned rebound whose correction is large enough to move the hits (a seeded network, not a fitted one):
    the residual's weights travel in the exported step as constants."""
    rng = np.random.default_rng(6)
    residual = ppjax.ReboundResidual(
        out_weight=rng.normal(0, 0.05, np.shape(ppjax.ReboundResidual().out_weight)),
        out_bias=rng.normal(0, 0.05, 6),
        linear_weight=rng.normal(0, 0.05, (6, 6)),
    )
    return ppjax.Model(ppjax.BallParams(rebound="learned", residual=residual))


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    return _Exports(tmp_path_factory.mktemp("frozen"))


TOL = {"float64": dict(rtol=1e-9, atol=1e-9), "float32": dict(rtol=1e-4, atol=1e-4)}


def assert_agree(frozen: dict, name: str, ref: dict, dtype) -> None:
    tol = TOL[np.dtype(dtype).name]
    np.testing.assert_array_equal(frozen[name + "_valid"], ref["valid"])
    assert ref["valid"].sum() > 50  # the shots cross the plane: most captures predict
    np.testing.assert_allclose(frozen[name + "_hit"], ref["hit"], **tol)
    scale = np.abs(ref["cov"]).max(axis=(1, 2), keepdims=True)  # covariances compared at their own scale
    scale = np.where(scale > 0, scale, 1.0)
    np.testing.assert_allclose(frozen[name + "_cov"] / scale, ref["cov"] / scale, **tol)


# ------------------------------------------------------------------------------------------------------------
# The frozen predictor against the Tracker


@pytest.mark.parametrize("dtype", DTYPE_F32_SLOW, ids=DTYPE_IDS)
def test_frozen_predictor_without_ppjax_predicts_what_the_tracker_does(exports, dtype, tmp_path):
    e = exports.get("default", dtype)
    folder = e["folder"]
    # The same export without its compiled file, and with one compiled for another machine: the portable one.
    absent, other = tmp_path / "absent", tmp_path / "other"
    shutil.copytree(folder, absent)
    shutil.copytree(folder, other)
    (absent / "tracker.compiled").unlink()
    manifest = json.loads((absent / "manifest.json").read_text())
    manifest["compiled"] = None
    (absent / "manifest.json").write_text(json.dumps(manifest))
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["compiled"]["for"]["jaxlib"] = "0.0.1"
    (other / "manifest.json").write_text(json.dumps(manifest))
    jobs = {"compiled": (folder, True), "absent": (absent, False), "other": (other, False)}
    forms, frozen = run_frozen(tmp_path, e["data"], jobs)
    assert forms == {
        "compiled": "tracker.compiled",
        "absent": "tracker.jaxexport",
        "other": "tracker.jaxexport",
    }
    assert_agree(frozen, "compiled", tracker_run(e["model"], e["plane"], e["data"], dtype), dtype)


@pytest.mark.slow  # the loader compiles the portable file (seconds), which the compiled one was made from
def test_portable_export_predicts_what_the_tracker_does(exports, tmp_path):
    e = exports.get("default", np.float64)
    other = tmp_path / "other"
    shutil.copytree(e["folder"], other)
    (other / "tracker.compiled").write_bytes(b"not an executable")  # matching manifest, unreadable file
    forms, frozen = run_frozen(tmp_path, e["data"], {"portable": (other, True)})
    assert forms == {"portable": "tracker.jaxexport"}
    assert_agree(frozen, "portable", tracker_run(e["model"], e["plane"], e["data"], np.float64), np.float64)


@pytest.mark.slow  # four spin modes: a filter four times the size, exported and compiled for the Tracker
def test_frozen_predictor_of_a_calibrated_spin_mixture(exports, tmp_path):
    e = exports.get("mpi", np.float64)
    assert np.shape(e["model"].config.spin_prior_mean) == (4, 3)
    forms, frozen = run_frozen(tmp_path, e["data"], {"compiled": (e["folder"], True)})
    assert forms == {"compiled": "tracker.compiled"}
    assert_agree(frozen, "compiled", tracker_run(e["model"], e["plane"], e["data"], np.float64), np.float64)


@pytest.mark.slow  # a third export: the step with the learned rebound's network inside
def test_frozen_predictor_of_a_learned_rebound(exports, tmp_path):
    e = exports.get("learned", np.float64)
    forms, frozen = run_frozen(tmp_path, e["data"], {"compiled": (e["folder"], True)})
    assert forms == {"compiled": "tracker.compiled"}
    ref = tracker_run(e["model"], e["plane"], e["data"], np.float64)
    assert_agree(frozen, "compiled", ref, np.float64)
    physical = tracker_run(ppjax.Model(), e["plane"], e["data"], np.float64)  # the speed model, no network
    both = ref["valid"] & physical["valid"]
    moved = np.abs(ref["hit"][both, :3] - physical["hit"][both, :3]).max()
    assert moved > 1e-3  # the network is inside the frozen step: it moves the hits by millimetres or more


# ------------------------------------------------------------------------------------------------------------
# What the folder holds


def test_manifest_describes_the_model_the_step_and_the_files(exports):
    e = exports.get("default", np.float64)
    folder = e["folder"]
    manifest = json.loads((folder / "manifest.json").read_text())
    assert sorted(p.name for p in folder.iterdir()) == sorted(manifest["files"].values())
    assert manifest["dtype"] == "float64" and manifest["plane"] == PLANE.tolist()
    assert manifest["model"] == model_to_dict(e["model"])  # the model file's JSON: load_model reads it back
    model_file = folder.parent / "model_from_manifest.json"
    model_file.write_text(json.dumps(manifest["model"]))
    assert model_to_dict(ppjax.load_model(model_file)) == manifest["model"]
    state0 = np.load(folder / "state0.npy")
    signature = {a["name"]: (a["shape"], a["dtype"]) for a in manifest["inputs"]}
    assert signature == {"state": ([state0.size], "float64"), "t": ([], "float64"), "pos": ([3], "float64")}
    outputs = [(a["name"], a["shape"], a["dtype"], a["units"]) for a in manifest["outputs"]]
    assert outputs[1:] == [
        ("hit", [4], "float64", "m, m, m, s"),
        ("hit_cov", [4, 4], "float64", "m^2, m s, s^2"),
        ("valid", [], "bool", ""),
    ]
    import jax
    import jaxlib

    assert manifest["versions"]["jax"] == jax.__version__
    assert manifest["compiled"]["for"]["jaxlib"] == jaxlib.__version__
    assert manifest["compiled"]["file"] == "tracker.compiled"
    exported = jax.export.deserialize((folder / "tracker.jaxexport").read_bytes())
    assert [a.shape for a in exported.in_avals] == [state0.shape, (), (3,)]
    assert [a.shape for a in exported.out_avals] == [state0.shape, (4,), (4, 4), ()]
    mlir = (folder / "tracker.stablehlo.mlir").read_text()
    assert (
        mlir.startswith("module @jit_step") and "stablehlo." in mlir and "ppjax/_run" not in mlir
    )  # no source lines


def test_bad_arguments_are_named_before_any_tracing(tmp_path):
    model = ppjax.Model()
    with pytest.raises(ValueError, match="zero normal"):
        ppjax.export_predictor(model, [0.0, 0.0, 0.0, 1.0], tmp_path / "a")
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        ppjax.export_predictor(model, np.ones((2, 4)), tmp_path / "a")
    with pytest.raises(ValueError, match="dtype must be one of"):
        ppjax.export_predictor(model, PLANE, tmp_path / "a", dtype="float16")
    with pytest.raises(ValueError, match=r"spin must have shape \(3,\)"):
        ppjax.export_predictor(model, PLANE, tmp_path / "a", spin=[1.0, 2.0])
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="not a folder"):
        ppjax.export_predictor(model, PLANE, tmp_path / "file")
    assert not (tmp_path / "a").exists()


# ------------------------------------------------------------------------------------------------------------
# The command


def _error(capsys, *argv) -> str:
    rc = _cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1, err
    return err


def test_command_names_a_bad_model_file_or_plane_before_any_work(tmp_path, capsys, monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("work started before the options were checked")

    monkeypatch.setattr(_cli, "_start_jax", forbidden)
    out = tmp_path / "frozen"
    model = ROOT / "data" / "params_mpi.json"
    assert "nope.json: no such file" in _error(
        capsys, "export", tmp_path / "nope.json", "--plane", "1,0,0,1", "--out", out
    )
    assert "a folder, not a model file" in _error(
        capsys, "export", tmp_path, "--plane", "1,0,0,1", "--out", out
    )
    assert "nonzero normal" in _error(capsys, "export", model, "--plane", "0,0,0,1", "--out", out)
    assert "finite" in _error(capsys, "export", model, "--plane", "1,0,nan,1", "--out", out)
    (tmp_path / "file").write_text("")
    assert "not a folder" in _error(capsys, "export", model, "--plane", "1,0,0,1", "--out", tmp_path / "file")
    with pytest.raises(SystemExit):  # argparse: three numbers
        _cli.main(["export", str(model), "--plane", "1,0,0", "--out", str(out)])
    assert "4 comma-separated numbers" in capsys.readouterr().err
    assert not out.exists()


def test_command_help_shows_the_defaults(capsys):
    with pytest.raises(SystemExit):
        _cli.main(["export", "--help"])
    text = capsys.readouterr().out
    assert "--plane" in text and "--out DIR" in text and "(default: float64)" in text


@pytest.mark.slow  # a whole export in float32 (the command runs in float64)
def test_command_writes_a_float32_export_of_a_model_file(tmp_path, capsys):
    out = tmp_path / "frozen32"
    rc = _cli.main(["export", str(ROOT / "data" / "params_spindoe.json"), "--plane", "1,0,0,1.67", "--dtype",
                    "float32", "--out", str(out)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    assert "wrote" in capsys.readouterr().out
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["dtype"] == "float32" and np.load(out / "state0.npy").dtype == np.float32
    assert manifest["model"] == model_to_dict(ppjax.load_model(ROOT / "data" / "params_spindoe.json"))
    assert {a["dtype"] for a in manifest["inputs"]} == {"float32"}


def test_example_reads_a_csv_with_or_without_a_header_and_a_set_row(tmp_path):
    spec = importlib.util.spec_from_file_location("frozen_predictor", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    (tmp_path / "a.csv").write_text("t,x,y,z\n0.0,1,2,3\n0.005,1.1,,3.1\n")
    (tmp_path / "b.csv").write_text("0.0;1;2;3\n0.005;1.1;2.1;3.1\n")
    t, pos = example.read_captures(tmp_path / "a.csv", 0)
    np.testing.assert_array_equal(t, [0.0, 0.005])
    np.testing.assert_array_equal(pos, [[1, 2, 3], [1.1, np.nan, 3.1]])
    t, pos = example.read_captures(tmp_path / "b.csv", 0)
    np.testing.assert_array_equal(pos[1], [1.1, 2.1, 3.1])
    with np.load(ROOT / "data" / "synthetic_200hz.npz") as z:
        t_set, pos_set, mask = z["t"][3], z["pos"][3], z["mask"][3]
    t, pos = example.read_captures(ROOT / "data" / "synthetic_200hz.npz", 3)
    np.testing.assert_array_equal(t, t_set[mask])
    np.testing.assert_array_equal(pos, pos_set[mask])
