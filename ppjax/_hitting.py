"""Part B: the hitting point on a virtual plane with its covariance (eq. 14), and their fusion (eq. 15)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from ._config import FilterConfig
from ._ekf import covariance_step, symmetrize
from ._params import BallParams
from ._physics import solve_event_time


def _net_blocks(params: BallParams, s0: Array, s1: Array) -> Bool[Array, ""]:
    """Whether the segment s0 -> s1 passes through the net (across the middle of the table's longer side)."""
    along_x = (params.table_x[1] - params.table_x[0]) >= (params.table_y[1] - params.table_y[0])
    axis_lo, axis_hi = jnp.where(along_x, params.table_x, params.table_y)
    side_lo, side_hi = jnp.where(along_x, params.table_y, params.table_x)
    a0, a1 = jnp.where(along_x, s0[0], s0[1]), jnp.where(along_x, s1[0], s1[1])
    b0, b1 = jnp.where(along_x, s0[1], s0[0]), jnp.where(along_x, s1[1], s1[0])
    mid = 0.5 * (axis_lo + axis_hi)
    crosses = (a0 - mid) * (a1 - mid) < 0
    frac = jnp.where(crosses, (mid - a0) / jnp.where(crosses, a1 - a0, 1.0), 0.0)
    z = s0[2] + frac * (s1[2] - s0[2])
    lateral = b0 + frac * (b1 - b0)
    overhang = params.net_height  # the posts stand 15.25 cm outside the table, as high as the net
    inside = (lateral >= side_lo - overhang) & (lateral <= side_hi + overhang)
    top = params.table_height + params.net_height + params.ball_radius
    return crosses & inside & (z < top)


def predict_hit(
    config: FilterConfig,
    params: BallParams,
    plane: Float[Array, "4"],
    x: Array,
    cov: Array,
    w: Float[Array, "3"],
    w_cov: Float[Array, "3 3"],
    t: Float[Array, ""],
):
    """Predict where and when the ball crosses the plane `n.p = d` along +n, from state `x` (covariance `cov`).

    The state and its covariance are propagated by steps of `hit_step` (eq. 13, bounces included) up to
    `horizon`; the crossing is located inside its step by Newton on the flight map. With `p` the crossing point
    and `v` the velocity there, a state error moves the crossing by `dt = -n.dp / n.v` and `dp_hit = dp + v dt`,
    which gives the (4, 4) covariance `c_h` of `(x, y, z, t)` (rank 3: the point stays on the plane).

    **Returns:** `(hit, c_h, valid)`: `hit` = x, y, z [m], t [s]; invalid (and zeroed) when the ball does not
    reach the plane within the horizon, hits the net, or drops below the table surface on the way.
    """
    n, d = plane[:3], plane[3]
    dim = x.shape[-1]
    h = jnp.asarray(config.hit_step, x.dtype)

    def gap(s):
        return s[:3] @ n - d

    def body(carry, i):
        xc, cc, wc, done, bad, start = carry
        x2, c2, w2, _, _ = covariance_step(config, params, xc, cc, wc, h, w_cov)
        crossing = ~done & (gap(xc) < 0) & (gap(x2) >= 0)
        blocked = (x2[2] < params.table_height) | _net_blocks(params, xc, x2)
        bad = bad | (~done & ~crossing & blocked)
        here = (xc, cc, wc, gap(x2), i * h)  # the crossing step: its start, and the gap at its end
        start = jax.tree.map(lambda a, b: jnp.where(crossing, a, b), here, start)
        return (x2, c2, w2, done | crossing, bad, start), None

    false = jnp.zeros((), bool)
    zero = jnp.zeros((), x.dtype)
    init = (x, cov, w, false, false, (x, cov, w, zero, zero))
    steps = jnp.arange(config.hit_steps, dtype=x.dtype)
    (_, _, _, crossed, bad, (xs, cs, ws, g_end, t_start)), _ = lax.scan(body, init, steps)

    # Locate the crossing inside its step; the state and covariance there come from one partial step.
    spin = xs[6:] if dim == 9 else ws
    tau = solve_event_time(gap, xs[:6], spin, h, gap(xs), g_end, crossed, params)
    xc, cc, _, _, _ = covariance_step(config, params, xs, cs, ws, tau, w_cov)
    p, v = xc[:3], xc[3:6]
    nv = v @ n
    ok = crossed & ~bad & (nv > 0)
    nv_safe = jnp.where(ok, nv, 1.0)
    dt_dp = -n / nv_safe  # (3,)
    jac = jnp.zeros((4, dim), x.dtype)
    jac = jac.at[:3, :3].set(jnp.eye(3, dtype=x.dtype) + v[:, None] * dt_dp[None, :]).at[3, :3].set(dt_dp)
    c_h = symmetrize(jac @ cc @ jac.T)
    hit = jnp.concatenate([p, (t + t_start + tau)[None]])
    ok = ok & jnp.all(jnp.isfinite(hit)) & jnp.all(jnp.isfinite(c_h))
    return jnp.where(ok, hit, 0.0), jnp.where(ok, c_h, 0.0), ok


def fuse(
    plane: Float[Array, "4"],
    h_bar: Float[Array, "4"],
    c_bar: Float[Array, "4 4"],
    fused: Bool[Array, ""],
    hit: Float[Array, "4"],
    c_h: Float[Array, "4 4"],
    valid: Bool[Array, ""],
):
    """Eq. 15 as corrected in NOTES.md item 5: `K = C_h[k-1] (C_h[k-1] + c_h)^-1`, `H += K (H_k - H)`.

    Both covariances are singular along the plane normal (the point lies on the plane), so the solve adds a
    unit variance in that one direction only; it changes nothing else, since no innovation lies along it.

    **Returns:** the fused `(h_bar, c_bar, fused)`; the first valid prediction starts the fusion.
    """
    normal = jnp.concatenate([plane[:3], jnp.zeros((1,), plane.dtype)])
    c_s = c_bar + c_h + jnp.outer(normal, normal)
    gain = jnp.linalg.solve(c_s, c_bar).T  # c_bar c_s^-1 (both symmetric)
    h_new = h_bar + gain @ (hit - h_bar)
    c_new = symmetrize((jnp.eye(4, dtype=hit.dtype) - gain) @ c_bar)
    h_new = jnp.where(fused, h_new, hit)
    c_new = jnp.where(fused, c_new, c_h)
    return jnp.where(valid, h_new, h_bar), jnp.where(valid, c_new, c_bar), fused | valid
