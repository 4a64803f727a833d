"""Linear algebra on the filter's tiny matrices (3x3 to 9x9), written as plain elementwise arithmetic.

Why not `@`: under `vmap` over thousands of trajectories XLA's CPU backend lowers a batched product of 3x3 to
9x9 matrices to a batched-GEMM kernel whose per-matrix cost is several times the few flops it does, and which
cuts the surrounding loop fusion apart. The same product unrolled over its inner dimension is a chain of
multiply-adds that fuses with its neighbours, and runs several times faster (the measurement:
benchmarks/results/design_choices.md). (Vector dot products stay `jnp.vdot`: unrolled, XLA fuses them into
every consumer and recomputes them there, which made the primal RK4 step much slower.)
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def matmul(a: Array, b: Array) -> Array:
    """`a @ b` for small 1-D or 2-D operands, unrolled over the inner dimension (same semantics as `@`)."""
    a2 = a[None, :] if a.ndim == 1 else a
    b2 = b[:, None] if b.ndim == 1 else b
    if a2.shape[1] != b2.shape[0]:
        raise ValueError(f"matmul: inner dimensions differ, {a.shape} @ {b.shape}")
    out = a2[:, 0:1] * b2[0:1, :]
    for k in range(1, a2.shape[1]):
        out = out + a2[:, k : k + 1] * b2[k : k + 1, :]
    if a.ndim == 1:
        out = out[0]
    if b.ndim == 1:
        out = out[..., 0]
    return out


def symmetrize(m: Array) -> Array:
    return 0.5 * (m + jnp.swapaxes(m, -1, -2))


def inv3_spd(m: Float[Array, "3 3"]) -> tuple[Float[Array, "3 3"], Float[Array, ""]]:
    """Inverse and determinant of a symmetric 3x3 matrix by its adjugate: exact, branch-free, cheap under vmap."""
    a, b, c = m[0, 0], m[0, 1], m[0, 2]
    d, e, f = m[1, 1], m[1, 2], m[2, 2]
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    det = a * c00 + b * c01 + c * c02
    adj = jnp.stack([jnp.stack([c00, c01, c02]), jnp.stack([c01, c11, c12]), jnp.stack([c02, c12, c22])])
    return adj / det, det


def spd_solve(m: Array, b: Array) -> Array:
    """`m^-1 b` for a small symmetric positive definite `m`, by an unrolled Cholesky factorisation.

    Plain arithmetic on the entries instead of a LAPACK call: under `vmap` over thousands of trajectories the
    library call per 3x3 or 4x4 matrix costs far more than the few flops it does.
    """
    n = m.shape[-1]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        d = m[j, j] - sum(low[j][k] ** 2 for k in range(j))
        low[j][j] = jnp.sqrt(jnp.maximum(d, jnp.finfo(m.dtype).tiny))
        for i in range(j + 1, n):
            low[i][j] = (m[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    y = []
    for i in range(n):  # forward: L y = b
        y.append((b[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i])
    x = [None] * n
    for i in reversed(range(n)):  # backward: L^T x = y
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) / low[i][i]
    return jnp.stack(x)
