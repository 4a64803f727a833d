"""What the benchmarks share: the captures, the machine's description and peak, timing, tables and JSON.

The captures: 1,000 shots from `ppjax.simulate` (seed 0: launch from behind the near end, drag +
Magnus, one bounce on the far half), each flown for `T` captures at 200 Hz (5 ms apart) from its launch by
`ppjax.integrate` (RK4 steps of 1 ms, the bounce located inside its step), observed with 2 mm Gaussian noise
per axis. For N > 1,000 the shots repeat with fresh noise. Every capture is present (no padding), so each of
the N x T captures is one measurement update for every filter. The shots are cached in `$PPJAX_BENCH_CACHE`
(default: the system's temporary folder), never in the repository.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
RATE_HZ = 200.0
DT = 1.0 / RATE_HZ
NOISE_M = 0.002
N_SHOTS = 1000
PLANE = np.array([1.0, 0.0, 0.0, 1.67])


def setup_jax(x64: bool = True):
    import jax

    jax.config.update("jax_enable_x64", x64)
    return jax


def wants_x64(argv: list[str]) -> bool:
    """False for a float32-only run (`--dtypes float32`): it runs with x64 off, as a float32 user would."""
    for i, a in enumerate(argv):
        if a == "--dtypes" and i + 1 < len(argv):
            return argv[i + 1] != "float32"
        if a.startswith("--dtypes="):
            return a.split("=", 1)[1] != "float32"
    return True


# ------------------------------------------------------------------------------------------------------------
# Captures


def _shots(seed: int = 0):
    """(N_SHOTS, 6) launch states and (N_SHOTS, 3) spins of shots that clear the net and bounce once."""
    cache = Path(os.environ.get("PPJAX_BENCH_CACHE", tempfile.gettempdir())) / f"ppjax_bench_shots_{seed}.npz"
    if cache.exists():
        with np.load(cache) as d:
            return d["state0"], d["spin0"]
    import ppjax

    traj = ppjax.simulate(N_SHOTS, seed=seed, rate_hz=RATE_HZ, noise_m=NOISE_M)
    state0, spin0 = traj.true_state[:, 0], traj.true_spin
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, state0=state0, spin0=spin0)
    return state0, spin0


def captures(n: int, length: int = 200, *, seed: int = 0, dtype=np.float64) -> dict:
    """N x T captures: `t` (N, T), `pos` (N, T, 3), `mask`, `spin` (N, 3), `truth` (N, T, 6), `plane`."""
    import jax
    import jax.numpy as jnp

    import ppjax

    state0, spin0 = _shots(seed)
    times = np.arange(length) * DT
    with jax.enable_x64(True):  # the truth in float64, whatever the run's dtype
        params = ppjax.BallParams().astype(jnp.float64)
        fly = jax.jit(
            jax.vmap(
                lambda s, w: ppjax.integrate(params, s, w, jnp.asarray(times), max_step=0.001, n_steps=5)
            )
        )
        truth = np.asarray(fly(jnp.asarray(state0, jnp.float64), jnp.asarray(spin0, jnp.float64))[0])
    reps = -(-n // N_SHOTS)
    idx = np.arange(n) % N_SHOTS
    rng = np.random.default_rng(seed + 1)
    noise = rng.normal(size=(reps * N_SHOTS, length, 3))[:n]
    truth = truth[idx]
    pos = truth[..., :3] + NOISE_M * noise
    return {
        "t": np.broadcast_to(times, (n, length)).astype(dtype),
        "pos": pos.astype(dtype),
        "mask": np.ones((n, length), bool),
        "spin": spin0[idx].astype(dtype),
        "truth": truth,
        "plane": PLANE,
    }


# ------------------------------------------------------------------------------------------------------------
# The machine


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def code_version() -> dict:
    """The git commit, and a hash of the ppjax sources as run (the working tree may differ from it)."""
    import hashlib

    root = HERE.parent
    digest = hashlib.sha1()
    for path in sorted((root / "ppjax").glob("*.py")):
        digest.update(path.name.encode() + path.read_bytes())
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=root, timeout=10
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"commit": commit, "ppjax_sources_sha1": digest.hexdigest()[:12]}


def machine() -> dict:
    import jax

    info = {
        **code_version(),
        "cpu": cpu_model(),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "load_average": os.getloadavg(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    try:
        info["gpu"] = subprocess.run(
            ["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return info


def peak_flops(size: int = 2048, repeats: int = 5) -> dict:
    """Matmul rate [GFLOP/s] (NumPy's BLAS, XLA), float64 and float32: the machine's practical peak."""
    import jax
    import jax.numpy as jnp

    out = {}
    rng = np.random.default_rng(0)
    for dtype in (np.float64, np.float32):
        a = rng.normal(size=(size, size)).astype(dtype)
        b = rng.normal(size=(size, size)).astype(dtype)
        flops = 2.0 * size**3
        t_np = best_of(lambda: a @ b, repeats)[0]
        ja, jb = jnp.asarray(a), jnp.asarray(b)
        mm = jax.jit(lambda x, y: x @ y)
        t_jax = best_of(lambda: mm(ja, jb).block_until_ready(), repeats, warmup=1)[0]
        name = np.dtype(dtype).name
        out[f"numpy_matmul_{name}"] = flops / t_np / 1e9
        out[f"xla_matmul_{name}"] = flops / t_jax / 1e9
    return out


# ------------------------------------------------------------------------------------------------------------
# Timing and reporting


def best_of(fn, repeats: int = 3, warmup: int = 0):
    """`(best, all)` wall-clock seconds of `fn()` over `repeats` calls after `warmup` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times), times


def block(tree):
    import jax

    return jax.block_until_ready(tree)


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """A Markdown table: `columns` are `(key, header, format)`."""
    head = "| " + " | ".join(h for _, h, _ in columns) + " |"
    rule = "|" + "|".join("---" for _ in columns) + "|"
    body = []
    for r in rows:
        cells = []
        for key, _, fmt in columns:
            v = r.get(key)
            cells.append("" if v is None else (format(v, fmt) if fmt and not isinstance(v, str) else str(v)))
        body.append("| " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *body])


def write_json(name: str, payload: dict, out: str | None = None) -> Path:
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"benchmark": name, "command": " ".join([Path(sys.executable).name, *sys.argv]), **payload}
    path.write_text(json.dumps(payload, indent=2, default=_jsonable) + "\n")
    return path


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def max_rss_mib() -> float:
    """This process's peak resident memory [MiB] (Linux reports ru_maxrss in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_per_dtype(script: str, argv: list[str], dtypes: list[str]) -> list[dict]:
    """Run `script` once per dtype, each in its own process (float32 with x64 off); merge the parts."""
    rows = []
    for dname in dtypes:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "part.json"
            cmd = [sys.executable, script, *argv, "--dtypes", dname, "--out", str(out), "--part"]
            subprocess.run(cmd, check=True, cwd=HERE)
            rows.append(json.loads(out.read_text()))
    return rows


def strip_args(argv: list[str], names: tuple[str, ...]) -> list[str]:
    """`argv` without the options `names` (each followed by its value)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in names:
            skip = True
            continue
        if any(a.startswith(n + "=") for n in names):
            continue
        out.append(a)
    return out
