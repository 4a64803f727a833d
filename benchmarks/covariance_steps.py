"""How many covariance steps Part B needs: the hitting point's predicted standard deviations (y, z, t) with
`hit_cov_steps` = 1, 2, 4 against 32 steps, on 24 synthetic shots (every valid prediction of every capture).

    python benchmarks/covariance_steps.py
"""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

import ppjax  # noqa: E402
from ppjax._synth import generate  # noqa: E402


def main():
    shots = generate(24, seed=1)
    std, valid = {}, {}
    for k in (1, 2, 4, 32):
        cfg = ppjax.FilterConfig(hit_cov_steps=k)
        res = ppjax.track(ppjax.BallParams(), shots.t, shots.pos, shots.mask, shots.plane, config=cfg)
        cov = np.asarray(res.steps.hit_raw_cov)
        std[k] = np.sqrt(np.diagonal(cov, axis1=-2, axis2=-1)[..., 1:])  # y, z, t (x is the plane's normal)
        valid[k] = np.asarray(res.steps.hit_raw_valid)
    print("relative error of the predicted std against 32 steps (y, z, t)")
    for k in (1, 2, 4):
        ok = valid[k] & valid[32]
        rel = np.abs(std[k][ok] / std[32][ok] - 1)
        print(
            f"hit_cov_steps={k}: median {np.round(np.median(rel, axis=0), 4)}, "
            f"p90 {np.round(np.percentile(rel, 90, axis=0), 3)}, max {np.round(rel.max(axis=0), 2)} ({ok.sum()} predictions)"
        )


if __name__ == "__main__":
    main()
