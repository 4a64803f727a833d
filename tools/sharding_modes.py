"""Two ways to shard `track`'s batch over 2 host devices, side by side in one process: `jit` with
`in_shardings` over `track`'s own `_run_batch` (XLA's partitioner splits the program), and `sharded_track`
(`shard_map`: each device runs `_run_batch` on its own rows); one device beside them. Same numbers (the hits
agree to rounding); the captures per second decide which `sharded_track` uses.

    python tools/sharding_modes.py
"""

import os
import sys
import time
from pathlib import Path

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"  # before JAX starts
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # the benchmarks' captures
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
import _common as C  # noqa: E402
from jax.sharding import NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

import ppjax  # noqa: E402
from ppjax._run import batch as _batch  # noqa: E402
from ppjax._run.sharding import batch_mesh, sharded_track  # noqa: E402


def main():
    d = C.captures(1000, 200, dtype=np.float64)
    params = ppjax.BallParams()
    mesh = batch_mesh()
    rows, whole = NamedSharding(mesh, P("batch")), NamedSharding(mesh, P())
    batch = ppjax.prepare(d["t"], d["pos"], d["mask"], d["plane"], spin=d["spin"])
    cfg, prm = ppjax.FilterConfig().astype(jnp.float64), params.astype(jnp.float64)
    args = (cfg, prm, batch.plane, batch.spin, batch.t, batch.pos, batch.mask)
    place = lambda x, s: jax.device_put(x, s)
    cfg_p, prm_p = jax.tree.map(lambda x: place(x, whole), (cfg, prm))
    rest = [place(x, rows) for x in args[2:]]
    f = jax.jit(lambda c, p, *r: _batch._run_batch_impl(c, p, *r, True))

    def run_jit():
        out = f(cfg_p, prm_p, *rest)
        jax.block_until_ready(out)
        return out

    def run_shard():
        return sharded_track(params, d["t"], d["pos"], d["mask"], d["plane"], spin=d["spin"])

    def run_one():
        return ppjax.track(params, d["t"], d["pos"], d["mask"], d["plane"], spin=d["spin"])

    for name, fn in (
        ("jit in_shardings", run_jit),
        ("sharded_track (shard_map)", run_shard),
        ("track 1 device", run_one),
    ):
        t0 = time.perf_counter()
        first = fn()
        t1 = time.perf_counter()
        best = min((lambda s: (fn(), time.perf_counter() - s)[1])(time.perf_counter()) for _ in range(3))
        print(
            f"{name}: first {t1 - t0:.1f} s, best {best:.2f} s, {1000 * 200 / best:,.0f} captures/s",
            flush=True,
        )
        if name.startswith("jit"):
            out_jit = first
        if name.startswith("sharded"):
            out_sh = first
    hj = np.asarray(out_jit[0].hit)
    hs = np.asarray(out_sh.steps.hit) - np.asarray(batch.t0)[:, None, None] * np.array([0, 0, 0, 1.0])
    print("max |hit jit - sharded| (t relative)", np.nanmax(np.abs(hj - hs)))


if __name__ == "__main__":
    main()
