"""Performance: no retrace for one shape, chunked == unchunked, sharded == one device (no timing asserts)."""

import contextlib
import functools
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import jax
import numpy as np
import pytest

import ppjax
from ppjax import simulate
from ppjax._cli import main as cli_main
from ppjax._data import chunks as _chunks

BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
N = 10
CHUNK = 4  # 10 rows: chunks of 4, 4 and 2 (padded to 4)
FIELDS = ("state", "spin", "hit_raw", "hit", "hit_cov", "hit_valid")
EKF_CONFIG = ppjax.FilterConfig(spin_mode="fixed", n_substeps=1)


# The name lists of the `compiles` blocks open now. One listener, registered once, fills them: JAX before 0.8.1
# has no public way to unregister a `jax.monitoring` listener.
_COLLECTING: dict[int, list[str]] = {}


def _on_duration(event, duration, **kwargs):
    if event == BACKEND_COMPILE:
        for names in _COLLECTING.values():
            names.append(kwargs.get("fun_name", "?"))


jax.monitoring.register_event_duration_secs_listener(_on_duration)


@contextlib.contextmanager
def compiles():
    """Collect the names of the functions XLA compiles inside the block."""
    names = []
    _COLLECTING[id(names)] = names
    try:
        yield names
    finally:
        del _COLLECTING[id(names)]


def assert_close(a, b):
    """Equal up to rounding: discrete fields exactly, floats to ~1e-9 relative (XLA may vectorise a batch of 4
    differently from one of 10: last-bit differences, never more)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype
    if a.dtype.kind in "fc":
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-14)
    else:
        np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def shots():
    return simulate(N, seed=5, rate_hz=200.0, noise_m=0.002, drop_prob=0.05)


@pytest.fixture(scope="module")
def reference(shots):
    """`track` over the whole set in one call (float64)."""
    return ppjax.track(ppjax.BallParams(), shots.t, shots.pos, shots.mask, shots.plane)


@pytest.fixture(scope="module")
def set_path(shots, tmp_path_factory):
    path = tmp_path_factory.mktemp("set") / "set.npz"
    ppjax.save_trajectories(shots, path)
    return path


def test_track_does_not_retrace_for_the_same_shape(shots, reference):
    rng = np.random.default_rng(0)
    pos = shots.pos + 1e-4 * rng.normal(size=shots.pos.shape)
    with compiles() as names:
        for _ in range(2):
            jax.block_until_ready(ppjax.track(ppjax.BallParams(), shots.t, pos, shots.mask, shots.plane))
    assert not [n for n in names if "run_batch" in n], names


def test_ekf_compiles_once_per_shape(shots):
    with compiles() as names:
        for k in range(3):
            pos = shots.pos + 1e-4 * (k + 1)
            jax.block_until_ready(ppjax.ekf(ppjax.BallParams(), shots.t, pos, shots.mask, config=EKF_CONFIG))
    assert len([n for n in names if "run_batch" in n]) == 1, names


def test_tracker_update_does_not_retrace(shots):
    tracker = ppjax.Tracker(ppjax.BallParams(), shots.plane)
    i = 0
    tracker.update(shots.t[i, 0], shots.pos[i, 0])  # the first call compiles
    with compiles() as names:
        for k in range(1, int(shots.mask[i].sum())):
            jax.block_until_ready(tracker.update(shots.t[i, k], shots.pos[i, k], bool(shots.mask[i, k])))
        tracker.reset()
        jax.block_until_ready(tracker.update(0.0, shots.pos[1, 0]))
    assert names == [], names


@pytest.mark.slow  # compile-bound: another program of the whole filter
def test_blocked_batch_equals_one_block(shots, reference, monkeypatch):
    """A batch larger than `BLOCK_ROWS` runs block after block (10 rows in blocks of 4: the last padded)."""
    from ppjax._run import batch as _batch

    monkeypatch.setattr(_batch, "_run_batch", functools.partial(_batch._run_batch, block=CHUNK))
    res = ppjax.track(ppjax.BallParams(), shots.t, shots.pos, shots.mask, shots.plane)
    jax.tree.map(assert_close, res, reference)


@pytest.mark.slow  # compile-bound: another program of the whole filter
def test_chunked_track_equals_one_call_and_compiles_once(shots, reference, tmp_path):
    out = tmp_path / "chunked.npz"
    rows = _chunks._rows_of_arrays({"t": shots.t, "pos": shots.pos, "mask": shots.mask, "plane": shots.plane})
    with compiles() as names:
        counts = _chunks.track_to_npz(ppjax.BallParams(), rows, out, chunk=CHUNK)
    assert len([n for n in names if "run_batch" in n]) == 1, names  # 3 chunks, the last padded: one program
    with np.load(out) as got:
        assert sorted(got.files) == sorted((*FIELDS, "status", *_chunks.TRACK_DESCRIPTION_KEYS))
        assert got["names"].tolist() == [str(i) for i in range(N)]  # a set without names: row numbers
        for key in FIELDS:
            assert_close(got[key], getattr(reference.steps, key))
        names_ref = np.asarray(ppjax.STATUS_NAMES)[np.asarray(reference.status)]
        np.testing.assert_array_equal(got["status"], names_ref)
    assert sum(counts.values()) == N
    assert not [p for p in tmp_path.iterdir() if p.name != "chunked.npz"]  # no temporary files left


@pytest.mark.slow  # compile-bound: another program of the whole filter
def test_cli_track_chunked_keeps_its_keys_and_shapes(shots, reference, set_path, tmp_path, capsys):
    out = tmp_path / "out.npz"
    assert cli_main(["track", str(set_path), "--out", str(out), "--chunk", str(CHUNK)]) == 0
    assert "10 trajectories" in capsys.readouterr().out
    length = shots.t.shape[1]
    shapes = {
        "state": (N, length, 6),
        "spin": (N, length, 3),
        "hit_raw": (N, length, 4),
        "hit": (N, length, 4),
        "hit_cov": (N, length, 4, 4),
        "hit_valid": (N, length),
        "status": (N,),
        "names": (N,),
        "t": (N, length),
        "mask": (N, length),
        "status_code": (N,),
        "status_names": (4,),
        "plane": (N, 4),
        "model": (),
    }
    with np.load(out, allow_pickle=False) as got:
        assert {k: got[k].shape for k in got.files} == shapes
        for key in FIELDS:
            assert_close(got[key], getattr(reference.steps, key))


@pytest.mark.slow  # compile-bound: the chunked program (test_npz_rows_streams_row_blocks checks the reader)
def test_streamed_input_equals_loaded_input(set_path, tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    with _chunks.open_rows(set_path) as rows:  # small: through load_trajectories
        assert not rows.streamed
    ppjax.track_file(ppjax.BallParams(), set_path, a, chunk=CHUNK)  # what `ppjax track` runs: loaded
    with _chunks.open_rows(set_path, load_limit=0) as rows:  # streamed from the NPZ, row block by row block
        assert rows.streamed
        _chunks.track_to_npz(ppjax.BallParams(), rows, b, chunk=CHUNK)
    with np.load(a) as x, np.load(b) as y:
        for key in x.files:
            np.testing.assert_array_equal(x[key], y[key])


def test_track_file_without_a_plane_fails_before_any_work(shots, tmp_path):
    path = tmp_path / "no_plane.npz"
    ppjax.save_trajectories(
        ppjax.Trajectories(t=shots.t, pos=shots.pos, mask=shots.mask, names=shots.names), path
    )
    with compiles() as names, pytest.raises(ValueError, match=r"no_plane\.npz: the set has no hitting plane"):
        ppjax.track_file(ppjax.Model(), path, tmp_path / "out.npz")
    assert not [n for n in names if "run_batch" in n] and not (tmp_path / "out.npz").exists()


def test_npz_rows_streams_row_blocks(tmp_path):
    rng = np.random.default_rng(1)
    arrays = {
        "a": rng.normal(size=(23, 5, 3)),
        "b": rng.integers(0, 9, size=(23,)),
        "c": np.array([1.0, 2.0]),
    }
    for compressed in (False, True):
        path = tmp_path / f"x{compressed}.npz"
        (np.savez_compressed if compressed else np.savez)(path, **arrays)
        with _chunks.NpzRows(path) as src:
            assert src.shapes == {k: v.shape for k, v in arrays.items()}
            for key, value in arrays.items():
                blocks = [src.read(key, a, b) for a, b in _chunks.chunk_bounds(len(value), 7)]
                np.testing.assert_array_equal(np.concatenate(blocks), value)
            np.testing.assert_array_equal(
                src.read("a", 3, 9), arrays["a"][3:9]
            )  # a restart from earlier rows


def test_map_chunks_pads_the_last_chunk_and_keeps_row_order(tmp_path):
    seen = []

    def fn(d):
        seen.append(d["x"].shape)
        return {"y": 2 * d["x"], "s": np.where(d["x"][:, 0] > 0, "pos", "nonpos")}

    x = np.arange(11 * 2, dtype=np.float64).reshape(11, 2) - 3
    out = tmp_path / "m.npz"
    _chunks.map_chunks(fn, lambda a, b: {"x": x[a:b]}, len(x), out, chunk=4, pad={"x": 0.0})
    assert seen == [(4, 2)] * 3
    with np.load(out) as got:
        np.testing.assert_array_equal(got["y"], 2 * x)
        assert list(got["s"]) == ["pos" if v > 0 else "nonpos" for v in x[:, 0]]
    with zipfile.ZipFile(out) as zf:
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in zf.infolist())


def test_map_chunks_leaves_nothing_behind_on_failure(tmp_path):
    def fn(d):
        if d["x"][0] > 5:
            raise RuntimeError("boom")
        return {"y": d["x"]}

    x = np.arange(10.0)
    with pytest.raises(RuntimeError):
        _chunks.map_chunks(fn, lambda a, b: {"x": x[a:b]}, len(x), tmp_path / "m.npz", chunk=3)
    assert list(tmp_path.iterdir()) == []


SHARDED_SCRIPT = textwrap.dedent(
    """
    import sys
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    import ppjax
    from ppjax._run.sharding import batch_mesh, sharded_ekf, sharded_track

    assert jax.device_count() == 2, jax.devices()
    mesh = batch_mesh()
    assert mesh.devices.size == 2
    shots = ppjax.load_trajectories(sys.argv[1])
    ref = np.load(sys.argv[2])
    p = ppjax.BallParams()

    def check(prefix, res, rows):
        for name, x in res._asdict().items():
            if name == "steps":
                for key, y in x._asdict().items():
                    check_one(np.asarray(y), ref[f"{prefix}steps.{key}"][:rows])
            else:
                check_one(np.asarray(x), ref[f"{prefix}{name}"][:rows])

    def check_one(x, y):
        assert x.shape == y.shape, (x.shape, y.shape)
        if x.dtype.kind == "f":
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-14)
        else:
            np.testing.assert_array_equal(x, y)

    # 10 rows over 2 devices; then 5 rows, padded to 6 (the padding row is dropped again).
    check("track.", sharded_track(p, shots.t, shots.pos, shots.mask, shots.plane, mesh=mesh), 10)
    cfg = ppjax.FilterConfig(spin_mode="fixed", n_substeps=1)
    sub = shots.select(slice(0, 5))
    check("ekf.", sharded_ekf(p, sub.t, sub.pos, sub.mask, config=cfg, mesh=mesh), 5)
    print("SHARDED OK")
    """
)


def _flat(prefix, res) -> dict:
    out = {}
    for name, x in res._asdict().items():
        if name == "steps":
            out.update({f"{prefix}steps.{k}": np.asarray(v) for k, v in x._asdict().items()})
        else:
            out[f"{prefix}{name}"] = np.asarray(x)
    return out


@pytest.mark.slow  # a process of its own: imports JAX and compiles everything again
def test_sharded_equals_one_device_on_two_host_devices(shots, reference, set_path, tmp_path):
    """Run in a subprocess: the device count must be set before JAX starts."""
    ekf_ref = ppjax.ekf(ppjax.BallParams(), shots.t, shots.pos, shots.mask, config=EKF_CONFIG)
    ref_path = tmp_path / "ref.npz"
    np.savez(ref_path, **_flat("track.", reference), **_flat("ekf.", ekf_ref))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    script = tmp_path / "sharded.py"
    script.write_text(SHARDED_SCRIPT)
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(script), str(set_path), str(ref_path)]
    proc = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True)
    assert proc.returncode == 0 and "SHARDED OK" in proc.stdout, proc.stdout + proc.stderr


@pytest.mark.slow  # compile-bound: another program of the whole filter
def test_sharded_on_one_device_matches_track(shots, reference):
    from ppjax._run.sharding import batch_mesh, sharded_track

    res = sharded_track(ppjax.BallParams(), shots.t, shots.pos, shots.mask, shots.plane, mesh=batch_mesh())
    for key in FIELDS:
        assert_close(getattr(res.steps, key), getattr(reference.steps, key))
    np.testing.assert_array_equal(res.status, np.asarray(reference.status))
