"""Part B: the hitting point on a virtual plane with its covariance (eq. 14), and their fusion (eq. 15)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from .branch import branch_if
from .config import FilterConfig
from .kalman import noise_density, rebound_noise, transition_jacobian
from .linalg import matmul, spd_solve, symmetrize
from .params import BallParams
from .physics import _derivative, joint_step

# Newton iterations on stopped values before the last one, which locates Part B's crossing inside its step.
_NEWTON_ITERS = 2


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
    x: Float[Array, "9"],
    cov: Float[Array, "9 9"],
    t: Float[Array, ""],
    *,
    branch: bool | str | tuple[str, ...] = False,
    after_bounce: Bool[Array, ""] | bool = False,
):
    """Predict where and when the ball crosses the plane `n.p = d` along +n, from state `x` (covariance `cov`).

    Two passes. The first propagates the state alone by steps of `hit_step` (bounces included) up to `horizon`
    and locates the crossing inside its step by Newton on the flight map: that gives the hitting point and time.
    The second propagates the covariance by eq. 13 (Jacobians by `jax.jacfwd`, process noise step by step) in
    `hit_cov_steps` steps to exactly the crossing time, and a short one across the first bounce (`_cov_steps`):
    the covariance needs far less integration accuracy than the point. With `v` the velocity at the crossing, a
    state error moves the crossing by `dt = -n.dp / n.v` and `dp_hit = dp + v dt`, which gives the (4, 4)
    covariance `c_h` of `(x, y, z, t)` (rank 3: the point stays on the plane), times `config.hit_cov_scale`.
    `branch`: see `step_with_bounce`. `after_bounce`: the track has crossed a bounce already (the process noise
    of the flight after a bounce, `FilterConfig.accel_scale_after_bounce`, from the start; otherwise from the
    first bounce on the way).

    **Returns:** `(hit, c_h, valid)`: `hit` = x, y, z [m], t [s] (`t` plus the time to the plane); invalid (and
    zeroed) when the ball does not reach the plane within the horizon, hits the net, or drops below the table
    surface on the way.
    """
    # A ball already past the plane has nothing ahead; where the step branches, nothing is computed for it.
    ahead = jnp.vdot(x[:3], plane[:3]) - plane[3] < 0
    none = (jnp.zeros(4, x.dtype), jnp.zeros((4, 4), x.dtype), jnp.zeros((), bool))
    hit, c_h, ok = branch_if(
        branch,
        ahead,
        lambda: _hit_ahead(config, params, plane, x, cov, t, branch, after_bounce),
        lambda: none,
    )
    return jnp.where(ahead, hit, 0.0), jnp.where(ahead, c_h, 0.0), ok & ahead


def _hit_ahead(config, params, plane, x, cov, t, branch, after_bounce):
    """`predict_hit` for a ball that has not passed the plane yet."""
    n, d = plane[:3], plane[3]
    h = jnp.asarray(config.hit_step, x.dtype)

    def gap(s):
        return jnp.vdot(s[:3], n) - d

    def rate(s):
        return jnp.concatenate([_derivative(params, s[:6], s[6:]), jnp.zeros(3, s.dtype)])

    # One loop holds the search for the crossing step and then the Newton iterations that locate the crossing
    # inside it: both are steps of the flight map (bounces included), so its arithmetic is in the program once,
    # not once for the search and twice more for Newton (the compiled step's size is what a new process pays to
    # load it). The search's carry: steps taken, the previous state, the state, its gap, crossed, blocked, and
    # the time of the first bounce (the start of its step plus the impact's guessed time in it); Newton's: its iterations done, the
    # time inside the crossing step, and the located time and state (after the last iteration).
    def searching(search):
        i, _, _, g, crossed, blocked, _ = search
        return (i < config.hit_steps) & ~crossed & ~blocked & (g < 0)

    def crossing_step(search):
        """The crossing step's start (the initial state where none) and the secant guess inside it."""
        _, x_prev, _, g_last, crossed, _, _ = search
        xs = jnp.where(crossed, x_prev, x)
        g0, g_end = gap(xs), jnp.where(crossed, g_last, 0.0)
        return xs, jnp.where(crossed, h * g0 / jnp.where(crossed, g0 - g_end, 1.0), 0.0)

    def search_step(search, x2, bounced, tau_impact):
        i, _, xc, g, _, _, t_impact = search
        g2 = gap(x2)
        crossing = (g < 0) & (g2 >= 0)
        blocked = (x2[2] < params.table_height) | _net_blocks(params, xc, x2)
        t_impact = jnp.where(bounced & jnp.isinf(t_impact), i * h + tau_impact, t_impact)
        return i + 1, xc, x2, g2, crossing, ~crossing & blocked, t_impact

    def newton_step(search, newton, tau, x2):
        """`solve_event_time`'s iterations on the crossing step's flight map (`x2` the state at `tau`): the
        first `_NEWTON_ITERS` on stopped values, the last with gradients (the implicit-function derivative)."""
        k, _, tau_out, x_out = newton
        crossed = search[4]
        last = k == _NEWTON_ITERS
        s_dot = rate(x2)
        value, value_dot = jax.jvp(gap, (x2,), (s_dot,))
        value_dot = jnp.where(crossed & (jnp.abs(value_dot) > 0), value_dot, 1.0)
        keep = lambda a: jnp.where(last, a, lax.stop_gradient(a))
        new_tau = jnp.where(crossed, jnp.clip(tau - keep(value) / keep(value_dot), 0.0, h), tau)
        tau_out = jnp.where(last, new_tau, tau_out)
        x_out = jnp.where(last, x2 + s_dot * (new_tau - tau), x_out)
        return k + 1, new_tau, tau_out, x_out

    def body(carry):
        search, newton = carry
        go_on = searching(search)
        xs, tau0 = crossing_step(search)
        tau = lax.stop_gradient(jnp.where(newton[0] == 0, tau0, newton[1]))
        start, length = jnp.where(go_on, search[2], xs), jnp.where(go_on, h, tau)
        x2, bounced, tau_impact = joint_step(params, start, length, branch=branch, guess=True)
        stepped = search_step(search, x2, bounced, tau_impact)
        search = jax.tree.map(lambda a, b: jnp.where(go_on, a, b), stepped, search)
        newton = jax.tree.map(
            lambda a, b: jnp.where(go_on, b, a), newton_step(search, newton, tau, x2), newton
        )
        return search, newton

    # Step until the crossing, or until the ball is blocked (the result is then invalid), or the horizon, then
    # locate the crossing. A scan, so that reverse mode runs through it, each step a branch (`branch_if`) that is
    # skipped once the ball is located (one ball: the Tracker), or once every ball of the block is (a batch):
    # the work of a while loop. A stopped ball's carry stays as it is, so the crossing step is the last one
    # taken and starts from the carried previous state.
    def loop(carry, _):
        going = searching(carry[0]) | (carry[1][0] <= _NEWTON_ITERS)
        stepped = branch_if(branch, going, lambda: body(carry), lambda: carry)
        return jax.tree.map(lambda a, b: jnp.where(going, a, b), stepped, carry), None

    false = jnp.zeros((), bool)
    zero = jnp.zeros((), x.dtype)
    search0 = (zero, x, x, gap(x), false, false, jnp.asarray(jnp.inf, x.dtype))
    newton0 = (jnp.zeros((), jnp.int32), zero, zero, x)
    ((n_taken, _, _, _, crossed, bad, t_impact), (_, _, tau, xc)), _ = lax.scan(
        loop, (search0, newton0), None, length=config.hit_steps + _NEWTON_ITERS + 1
    )
    t_start = jnp.where(crossed, (n_taken - 1) * h, 0.0)
    t_cross = t_start + tau

    p, v = xc[:3], xc[3:6]
    nv = jnp.vdot(v, n)
    ok = crossed & ~bad & (nv > 0)
    dt_dp = -n / jnp.where(ok, nv, 1.0)  # (3,)
    jac = jnp.zeros((4, 9), x.dtype)
    jac = jac.at[:3, :3].set(jnp.eye(3, dtype=x.dtype) + v[:, None] * dt_dp[None, :]).at[3, :3].set(dt_dp)
    steps = _cov_steps(config.hit_cov_steps, t_cross, t_impact)
    # Only for a ball that reaches the plane; as a branch (`branch_if`), also so that the sweep is computed once:
    # inlined, XLA's CPU backend recomputed it inside each of its three consumers (design_choices.md).
    c_h = config.hit_cov_scale * branch_if(
        branch,
        ok,
        lambda: _hit_covariance(config, params, x, cov, steps, jac, branch=branch, after_bounce=after_bounce),
        lambda: jnp.zeros((4, 4), x.dtype),
    )
    # Onto the plane exactly (the Newton residual), so that fusing keeps the point there.
    p = p - (gap(xc) / jnp.vdot(n, n)) * n
    hit = jnp.concatenate([p, (t + t_cross)[None]])
    ok = ok & jnp.all(jnp.isfinite(hit)) & jnp.all(jnp.isfinite(c_h))
    return jnp.where(ok, hit, 0.0), jnp.where(ok, c_h, 0.0), ok


def _steps_before_bounce(n_steps: int) -> int:
    """How many of `_cov_steps`' long steps come before its short step across the bounce."""
    return n_steps - n_steps // 2


def _cov_steps(n_steps: int, t_cross: Array, t_impact: Array) -> Array:
    """Step lengths of Part B's covariance propagation over `[0, t_cross]`: `n_steps - n_steps // 2` equal steps
    up to 1 ms before the first impact at `t_impact`, a 2 ms step across it, and `n_steps // 2` equal steps
    after it; with no impact before the crossing, `n_steps` equal steps and a zero-length one.

    The rebound's noise enters at the end of the step that holds the impact, and the noise of a step is
    integrated as if the step's Jacobian held throughout it: a long step across the impact gets both wrong, a
    short one neither (the predicted stds against a fine integration: docs/performance.md, section 5, from
    benchmarks/bench_accuracy.py).
    """
    before = _steps_before_bounce(n_steps)
    after = n_steps - before
    mid = t_cross * before / n_steps
    bounce = t_impact < t_cross
    start = jnp.where(bounce, jnp.clip(t_impact - 1e-3, 0.0, t_cross), mid)
    end = jnp.where(bounce, jnp.clip(t_impact + 1e-3, 0.0, t_cross), mid)
    return jnp.concatenate(
        [jnp.full(before, start / before), (end - start)[None], jnp.full(after, (t_cross - end) / after)]
    )


def _hit_covariance(config, params, x, cov, steps, jac, *, branch=False, after_bounce=False):
    """`jac C jac^T`, with `C` the covariance propagated by eq. 13 from `(x, cov)` over the step lengths `steps`
    (the step Jacobians `A_k` by `jax.jacfwd`; each step's noise `Q_k` integrated along its Jacobian, see below,
    and the rebound noise at the step with a bounce). `steps` are laid out by `_cov_steps` from the ball's first
    impact: the steps before the short one must hold no impact. The steps after a bounce (all of them where
    `after_bounce`: the track has crossed one) get the flight's noise after a bounce (`process_noise`).

    `jac` (4 x 9) reads only the position, so rather than carry the 9 x 9 covariance forwards, this carries `jac`
    backwards through the steps, `L_k = L_{k+1} A_k`, and sums `L_0 cov L_0^T + sum_k L_{k+1} Q_k L_{k+1}^T`:
    the same quantity with a 4-row product per step instead of two 9 x 9 ones.
    """
    n_free = 6 if config.spin_mode == "fixed" else 9  # a known spin has no covariance (see covariance_step)

    # The steps before the bounce step end 1 ms before the first impact (`_cov_steps`), so they hold none: the
    # flight alone, whose Jacobian costs a quarter of the bounce-aware step's. The steps after it keep the
    # bounce (a serve bounces twice before the plane); they share one loop body, so that the bounce-aware
    # Jacobian is in the program once (its size is what a new process pays to load the compiled Tracker).
    before = _steps_before_bounce(steps.shape[0] - 1)
    xk, a_first, b_first = x, [], []
    for k in range(before):
        xk, b, a = transition_jacobian(params, xk, steps[k], n_free, branch=branch, impact=False)
        a_first.append(a[:n_free])
        b_first.append(b)

    def forward(xk, h):
        xk, b, a = transition_jacobian(params, xk, h, n_free, branch=branch)
        return xk, (a[:n_free], b)

    _, (a_rest, b_rest) = lax.scan(forward, xk, steps[before:])
    a_steps = jnp.concatenate([jnp.stack(a_first), a_rest]) if before else a_rest
    bounced = jnp.concatenate([jnp.stack(b_first), b_rest]) if before else b_rest
    rebound = rebound_noise(config, x[3:6])[:n_free, :n_free]
    densities = jnp.stack([noise_density(config, x.dtype, after)[:n_free] for after in (False, True)])
    # A step's noise is the flight's after a bounce where a bounce came before the step (or before the start).
    bounced_before = after_bounce | (jnp.cumsum(bounced) - bounced > 0)

    def backward(rows, step):  # rows = L_{k+1} (from the step's end) -> L_k (from its start)
        a, b, after, h = step
        density = jnp.where(after, densities[1], densities[0])
        rows_start = matmul(rows, a)
        # The step's noise, int_0^h Phi(s) W Phi(s)^T ds with the flow's Jacobian from time s to the step's end
        # interpolated linearly between A (s = 0) and I (s = h): exact for a free particle (it is then
        # `process_noise`), and it follows the drag and the rebound, which over Part B's long steps matter.
        sw, ew = rows_start * density[None, :], rows * density[None, :]
        noise = h * (
            (matmul(sw, rows_start.T) + matmul(ew, rows.T)) / 3
            + (matmul(sw, rows.T) + matmul(ew, rows_start.T)) / 6
        )
        noise = noise + jnp.where(b, 1.0, 0.0) * matmul(matmul(rows, rebound), rows.T)
        return rows_start, noise

    rows0, noises = lax.scan(
        backward, jac[:, :n_free], (a_steps, bounced, bounced_before, steps), reverse=True
    )
    return symmetrize(matmul(matmul(rows0, cov[:n_free, :n_free]), rows0.T) + noises.sum(axis=0))


# The fused covariance grows at most by exp(_LAG_CAP) in one fusion under `lag` (float32 keeps it finite).
_LAG_CAP = 20.0


def fuse(
    forget: Float[Array, ""],
    plane: Float[Array, "4"],
    h_bar: Float[Array, "4"],
    c_bar: Float[Array, "4 4"],
    fused: Bool[Array, ""],
    hit: Float[Array, "4"],
    c_h: Float[Array, "4 4"],
    valid: Bool[Array, ""],
    *,
    h_prev: Float[Array, "4"] | None = None,
    lag: Float[Array, ""] | float = 0.0,
):
    """Eq. 15, corrected (docs/model.md, section 6): `K = C_h[k-1] (C_h[k-1] + c_h)^-1`, `H += K (H_k - H)`.

    `forget` in (0, 1] divides the old covariance before each fusion (fading memory): 1 is the paper's filter,
    which treats successive H_k as independent and so grows over-confident (they share most of their
    information); below 1 older predictions are discounted and the fused point follows the improving ones.

    `lag` >= 0 (dimensionless; 0 turns it off) fades the memory by how far the fused point lags behind the
    predictions: with `h_prev` the previous valid prediction, `b = |H_k - H|^2` and `a = |H_k - h_prev|^2` in
    `c_h`'s metric, the old covariance is multiplied by `exp(min(lag b / a, 20))` too. Where successive H_k
    scatter around one value, `b` stays of the order of `a` and the fusion averages them; where they drift
    (each new one better than the last, as on recorded data, whose H_k move like a random walk), `b` outgrows
    `a` and the fused point follows the newest prediction. A large `lag` keeps the fused point within a
    fraction of the last step of H_k. Needs `h_prev` (without it `lag` is ignored).

    Both covariances are singular along the plane normal (the point lies on the plane), so the solve adds a
    unit variance in that one direction only; it changes nothing else, since no innovation lies along it.

    **Returns:** the fused `(h_bar, c_bar, fused)`; the first valid prediction starts the fusion.
    """
    # Only a fused prediction fades the memory: an invalid one (a gated capture, a ball short of the plane)
    # leaves the fused point and its covariance as they were.
    c_old = c_bar / forget
    normal = jnp.concatenate([plane[:3], jnp.zeros((1,), plane.dtype)])
    along = jnp.outer(normal, normal)
    if h_prev is not None:
        metric = jnp.where(valid, c_h, jnp.eye(4, dtype=hit.dtype)) + along  # invalid: a harmless stand-in
        drift, step = hit - h_bar, hit - h_prev
        b = jnp.vdot(drift, spd_solve(metric, drift))
        a = jnp.vdot(step, spd_solve(metric, step))
        # `lag * b` first, so that lag = 0 gives exactly 0; the floor on `a` keeps 1 / a^2 finite in float32.
        ratio = jnp.where(valid & fused, lag * b / jnp.maximum(a, 1e-12), 0.0)
        c_old = c_old * jnp.exp(jnp.minimum(ratio, _LAG_CAP))
    c_s = c_old + c_h + along
    weighed = spd_solve(c_s, c_old)  # c_s^-1 c_old
    gain = weighed.T  # c_old c_s^-1 (both symmetric)
    h_new = h_bar + matmul(gain, hit - h_bar)
    # (I - K) c_old as (c_h + along) c_s^-1 c_old: the same, without the cancellation of I - K when c_old is
    # far larger than c_h (a faded memory), which in float32 would leave nothing of c_h.
    c_new = symmetrize(matmul(c_h + along, weighed))
    # Keep the exactly-known normal direction at zero variance: rounding would otherwise let it drift (float32).
    proj = jnp.eye(4, dtype=hit.dtype) - along
    c_new = matmul(matmul(proj, c_new), proj)
    h_new = jnp.where(fused, h_new, hit)
    c_new = jnp.where(fused, c_new, c_h)
    return jnp.where(valid, h_new, h_bar), jnp.where(valid, c_new, c_bar), fused | valid


def plane_axes(normal, xp=jnp):
    """(..., 3, 4): the rows `v`, `h` and `t` mapping `(x, y, z, t)` to the plane's own coordinates: `v` the
    world's vertical projected onto the plane (up), `h = v x n` (horizontal in the plane, for a plane that
    is not horizontal) and time. `normal` (..., 3) is the plane's unit normal; `xp` is `jax.numpy` or `numpy`
    (the metrics compute in float64 NumPy). For a near-horizontal plane (|n_z| > 0.9) `v` is the world's y
    projected instead."""
    n = xp.asarray(normal)
    z_up, y_up = xp.asarray([0.0, 0.0, 1.0], n.dtype), xp.asarray([0.0, 1.0, 0.0], n.dtype)
    up = xp.where(xp.abs(n[..., 2:3]) < 0.9, z_up, y_up)
    v = up - n * xp.sum(up * n, axis=-1, keepdims=True)
    v = v / xp.linalg.norm(v, axis=-1, keepdims=True)
    h = xp.cross(v, n)
    zeros = xp.zeros(n.shape[:-1] + (1,), n.dtype)
    spatial = xp.stack([xp.concatenate([v, zeros], axis=-1), xp.concatenate([h, zeros], axis=-1)], axis=-2)
    time = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], n.dtype), n.shape[:-1] + (1, 4))
    return xp.concatenate([spatial, time], axis=-2)


def shape_cov(plane: Float[Array, "4"], shape: Float[Array, "3"], cov: Float[Array, "4 4"]) -> Array:
    """`T cov T` with `T = I + sum_i (shape_i - 1) b_i b_i^T` over the rows `b_i` of `plane_axes`: the standard
    deviations along the plane's vertical, horizontal and time axes times `shape` (`FilterConfig.hit_cov_shape`);
    the normal, orthogonal to all three, keeps its variance."""
    axes = plane_axes(plane[:3]).astype(cov.dtype)  # a float32 filter stays float32
    t = jnp.eye(4, dtype=cov.dtype) + jnp.einsum("ki,k,kj->ij", axes, shape - 1.0, axes)
    return symmetrize(matmul(matmul(t, cov), t))
