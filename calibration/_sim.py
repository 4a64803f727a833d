"""The simulation the trajectory fit runs: one `ppjax.step_with_bounce` per sample interval, on a grid without
long gaps.

This is `ppjax.integrate(..., n_steps=1)`: the same RK4 step with the impact located inside it, in one
`lax.scan` (whose reverse-mode gradient is cheaper on CPU than nested scans:
benchmarks/results/design_choices.md). Intervals longer than `max_interval` (dropped frames) are split
beforehand by `refine_grid`, which inserts masked sample times, so no single RK4 step is long (RK4's error
per step length: docs/model.md, section 1).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import ppjax


def simulate_grid(params, state0, spin0, times):
    """States (T, 6) and spins (T, 3) at `times` from `state0`, `spin0` at `times[0]`, and whether it
    bounced."""
    states, spins, bounced = ppjax.integrate(params, state0, spin0, times, n_steps=1, bounces=True)
    return states, spins, jnp.any(bounced)


def refine_grid(t: np.ndarray, pos: np.ndarray, mask: np.ndarray, max_interval: float):
    """Insert masked sample times so that no interval of a row exceeds `max_interval` [s].

    `t` (N, T) ascending per row, valid samples first. **Returns:** `(t, pos, mask)` with T' >= T columns.
    """
    rows = []
    for i in range(t.shape[0]):
        k = int(mask[i].sum())
        ti, pi = t[i, :k], pos[i, :k]
        new_t, new_p, new_m = [ti[:1]], [pi[:1]], [np.ones(1, bool)]
        for j in range(1, k):
            gap = ti[j] - ti[j - 1]
            extra = int(np.ceil(gap / max_interval - 1e-9)) - 1
            if extra > 0:
                fill = ti[j - 1] + gap * np.arange(1, extra + 1) / (extra + 1)
                new_t.append(fill)
                new_p.append(np.zeros((extra, 3)))
                new_m.append(np.zeros(extra, bool))
            new_t.append(ti[j : j + 1])
            new_p.append(pi[j : j + 1])
            new_m.append(np.ones(1, bool))
        rows.append((np.concatenate(new_t), np.concatenate(new_p), np.concatenate(new_m)))
    width = max(r[0].size for r in rows)
    out_t = np.zeros((len(rows), width))
    out_p = np.zeros((len(rows), width, 3))
    out_m = np.zeros((len(rows), width), bool)
    for i, (ti, pi, mi) in enumerate(rows):
        n = ti.size
        out_t[i, :n], out_p[i, :n], out_m[i, :n] = ti, pi, mi
        out_t[i, n:] = ti[-1]
    return out_t, out_p, out_m
