"""Synthetic shots with ground truth: launched from behind one end, over the net, one bounce on the far half.

The shots come from vectorised rejection sampling: a batch of random launches is simulated with
`integrate` (vmapped; RK4 steps of at most 1 ms, the impact located inside its step) and the
launches that meet every condition are kept, in the order drawn, until there are `n`. All randomness comes
from `numpy.random.default_rng(seed)`, so a seed gives the same set every time. The work is done in float64
(x64 is switched on inside `simulate` and restored after).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._compat import enable_x64
from .._model.params import BallParams
from .._model.physics import _derivative, flight_step, integrate, solve_event_time
from .sets import Trajectories
from .truth import first_up_crossing

__all__ = ["default_plane", "simulate"]

# Longest integration step of the ground truth [s].
TRUTH_STEP = 0.001
# Longest spacing of the samples on which the conditions are checked [s]; every k-th sample is a capture.
SCREEN_SPACING = 0.005
# How long a candidate is followed before it is rejected for not reaching the plane [s].
HORIZON = 1.5
# Candidates simulated per round of the rejection sampler (a fixed size: one compilation; the share kept:
# benchmarks/results/design_choices.md).
BATCH = 1024
# Rounds of the rejection sampler before `simulate` gives up.
MAX_ROUNDS = 50
# Newton iterations that locate a crossing inside one sample interval (from the secant guess; each one squares
# the relative error, ~1e-3 after the guess over 5 ms).
NEWTON_ITERS = 4

# The launch distribution, in the table frame of `BallParams` (x along the long side, z up).
SPEED_RANGE = (4.0, 12.0)  # [m/s]
HEIGHT_RANGE = (0.1, 0.4)  # launch height above the table surface [m]
BEHIND_RANGE = (0.0, 0.3)  # launch distance behind the near end [m]
LATERAL_RANGE = (-0.5, 0.5)  # launch y about the table's centre line [m]
AIM_MARGIN = (0.15, 0.07)  # aim points stay this far from the net and from the far end [m]
ELEVATION_SPREAD = 0.1  # launch elevation: the drag-free aim U(-0.1, 0.1) rad
OUTLIER_RANGE = (0.3, 1.0)  # outlier displacement [m]
PLANE_OFFSET = 0.3  # the default hitting plane lies this far behind the far end [m]


def default_plane(params: BallParams | None = None) -> np.ndarray:
    """The default hitting plane `[1, 0, 0, x_max + 0.3]` (x = 1.67 m by default), crossed along +x."""
    params = BallParams() if params is None else params
    return np.array([1.0, 0.0, 0.0, float(np.asarray(params.table_x)[1]) + PLANE_OFFSET])


def _check_plane(plane) -> np.ndarray:
    plane = np.asarray(plane, dtype=np.float64)
    if plane.shape != (4,) or not np.all(np.isfinite(plane)):
        raise ValueError(f"plane must be 4 finite numbers nx, ny, nz, d, got {np.asarray(plane).tolist()}")
    norm = np.linalg.norm(plane[:3])
    if norm == 0:
        raise ValueError("plane normal (nx, ny, nz) must not be zero")
    return plane / norm


def _check_arguments(n, rate_hz, noise_m, spin_max, jitter_s, drop_prob, outlier_prob):
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
    for name, value in (("noise_m", noise_m), ("spin_max", spin_max), ("jitter_s", jitter_s)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    for name, value in (("drop_prob", drop_prob), ("outlier_prob", outlier_prob)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {value!r}")


def _unit_vectors(rng: np.random.Generator, shape) -> np.ndarray:
    v = rng.normal(size=(*shape, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _sample_launches(rng: np.random.Generator, m: int, params: BallParams, spin_max: float):
    """`m` random launches, (m, 6) states and (m, 3) spins; the same numbers are drawn in the same order.

    The horizontal direction aims at a uniform point of the far half; the elevation is the lower drag-free
    (parabola) solution that reaches it at the contact height, spread by U(-0.1, 0.1) rad. Drag and spin move
    the real landing point, and the rejection step decides.
    """
    tx = np.asarray(params.table_x, dtype=np.float64)
    ty = np.asarray(params.table_y, dtype=np.float64)
    top = float(params.table_height)
    drop = float(params.ball_radius)
    g = float(params.g)
    x_net = tx.mean()
    behind = rng.uniform(*BEHIND_RANGE, m)
    lateral = rng.uniform(*LATERAL_RANGE, m)
    height = rng.uniform(*HEIGHT_RANGE, m)
    speed = rng.uniform(*SPEED_RANGE, m)
    aim_x = rng.uniform(x_net + AIM_MARGIN[0], tx[1] - AIM_MARGIN[1], m)
    aim_y = rng.uniform(ty[0] + AIM_MARGIN[1], ty[1] - AIM_MARGIN[1], m)
    spread = rng.uniform(-ELEVATION_SPREAD, ELEVATION_SPREAD, m)
    spin_dir = _unit_vectors(rng, (m,))
    spin_mag = rng.uniform(0.0, spin_max, m)

    pos = np.stack([tx[0] - behind, ty.mean() + lateral, top + height], axis=-1)
    dist = np.hypot(aim_x - pos[:, 0], aim_y - pos[:, 1])
    azimuth = np.arctan2(aim_y - pos[:, 1], aim_x - pos[:, 0])
    # z(dist) = z0 + dist u - a (1 + u^2) = contact height, u = tan(elevation), a = g dist^2 / (2 v^2).
    a = g * dist**2 / (2 * speed**2)
    disc = np.maximum(dist**2 - 4 * a * (a - (height - drop)), 0.0)
    elevation = np.arctan((dist - np.sqrt(disc)) / (2 * a)) + spread
    direction = np.stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], axis=-1
    )
    return np.concatenate([pos, speed[:, None] * direction], axis=-1), spin_dir * spin_mag[:, None]


def _simulate_many(params, states, spins, times, max_step, n_steps):
    """vmap of `integrate` over launches; `times` shared (T,) or one row per launch (m, T)."""
    time_axis = None if times.ndim == 1 else 0

    def one(state, spin, t):
        return integrate(params, state, spin, t, max_step=max_step, n_steps=n_steps)

    return jax.vmap(one, in_axes=(0, 0, time_axis))(states, spins, times)


_simulate_many_jit = jax.jit(_simulate_many, static_argnames=("max_step", "n_steps"))


@jax.jit
def _cross_plane(params, states, spins, dts, plane):
    """Where free flight from each state crosses the plane within `dt`: `(tau, state at tau)`, by Newton on the
    flight map from the secant guess (`solve_event_time`, as Part B locates its crossing).

    Only for intervals without a bounce (the callers check): one RK4 `flight_step` over `tau` is the flight.
    """

    def one(state, spin, dt):
        def flow(tau):
            return flight_step(params, state, spin, tau)

        def gap(s):
            return jnp.dot(plane[:3], s[:3]) - plane[3]

        g0, g1 = gap(state), gap(flow(dt))
        tau0 = jnp.clip(dt * g0 / jnp.where(g0 != g1, g0 - g1, 1.0), 0.0, dt)
        rate = lambda s: _derivative(params, s, spin)  # noqa: E731
        tau, _ = solve_event_time(gap, flow, rate, tau0, dt, jnp.ones((), bool), iters=NEWTON_ITERS)
        return tau, flow(tau)

    return jax.vmap(one)(states, spins, dts)


def _first_crossing(signed: np.ndarray):
    """Per row: whether `signed` goes from < 0 to >= 0 between two samples, and the first such interval."""
    crosses, k = first_up_crossing(signed)
    return crosses, np.maximum(k - 1, 0)


def _draw_shots(n, params, plane, spin_max, rng, spacing, n_steps):
    """Rejection sampling on the grid `k * spacing`.

    **Returns:** the kept launches (N, 6) and spins (N, 3), their states on the grid (N, L, 6), and the plane
    crossings (N, 4) x, y, z, t.
    """
    grid = np.arange(math.floor(HORIZON / spacing + 1e-9) + 1) * spacing
    tx = np.asarray(params.table_x, dtype=np.float64)
    x_net = tx.mean()
    contact = float(params.table_height) + float(params.ball_radius)
    net_top = contact + float(params.net_height)
    rows = np.arange(BATCH)
    dts = jnp.full(BATCH, spacing)
    kept = []
    total = tried = 0
    for round_ in range(MAX_ROUNDS):
        if round_ == 5 and total == 0:
            break  # nothing in 5 rounds: the conditions cannot be met
        tried += BATCH
        state0, spin0 = _sample_launches(rng, BATCH, params, spin_max)
        states, spins = _simulate_many_jit(
            params, *map(jnp.asarray, (state0, spin0, grid)), max_step=TRUTH_STEP, n_steps=n_steps
        )
        states, spins = np.asarray(states), np.asarray(spins)
        # The spin changes only at a bounce, and always does (eq. 6): a bounce inside interval i shows here.
        bounce = np.any(spins[:, 1:] != spins[:, :-1], axis=-1)
        n_bounces = bounce.sum(axis=1)
        first_bounce = np.argmax(bounce, axis=1)

        # The first crossing of the plane along +n, after exactly one bounce, none in the crossing's interval.
        crosses, c = _first_crossing(states[..., :3] @ plane[:3] - plane[3])
        bounces_before = (bounce & (np.arange(len(grid) - 1)[None, :] < c[:, None])).sum(axis=1)
        keep = crosses & (plane[:3] @ state0[:, :3].T < plane[3]) & (bounces_before == 1) & ~bounce[rows, c]
        # The bounce on the far half (x beyond the net: the ball bounces only inside the table's extent).
        keep &= states[rows, first_bounce, 0] >= x_net
        # Over the net before the bounce, the ball centre above net_height + radius.
        over, k = _first_crossing(states[..., 0] - x_net)
        keep &= over & (k < first_bounce) & (n_bounces >= 1)
        net_plane = jnp.array([1.0, 0.0, 0.0, x_net])
        _, at_net = _cross_plane(params, *map(jnp.asarray, (states[rows, k], spins[rows, k])), dts, net_plane)
        keep &= np.asarray(at_net)[:, 2] > net_top
        # The crossing itself above the contact height.
        tau, at = _cross_plane(params, *map(jnp.asarray, (states[rows, c], spins[rows, c])), dts, plane)
        at = np.asarray(at)
        keep &= at[:, 2] > contact

        idx = np.flatnonzero(keep)[: n - total]
        hit = np.concatenate([at[idx, :3], (grid[c[idx]] + np.asarray(tau)[idx])[:, None]], axis=1)
        kept.append((state0[idx], spin0[idx], states[idx], hit))
        total += idx.size
        if total == n:
            break
    if total < n:
        raise ValueError(
            f"simulate: only {total} of {n} launches met the conditions in {tried} candidates; "
            "check the plane and the table geometry"
        )
    return tuple(np.concatenate(parts) for parts in zip(*kept))


def simulate(
    n: int,
    *,
    params: BallParams | None = None,
    seed: int = 0,
    rate_hz: float = 200.0,
    noise_m: float = 0.002,
    spin_max: float = 600.0,
    jitter_s: float = 0.0,
    drop_prob: float = 0.0,
    outlier_prob: float = 0.0,
    plane=None,
) -> Trajectories:
    """Generate `n` synthetic shots with their ground truth.

    Each shot starts behind the near end of the table (x = x_min - U(0, 0.3) m, y = U(-0.5, 0.5) m about the
    centre line, 0.1-0.4 m above the surface) at U(4, 12) m/s towards the far half, with a spin of random
    direction and magnitude U(0, `spin_max`). A launch is kept only if its ball centre passes the net (x at
    the middle of the table) higher than `net_height + ball_radius` above the surface, it bounces exactly
    once, on the far half, and it then crosses the hitting plane (along +n) higher than the contact height
    `table_height + ball_radius`, within 1.5 s. The kept speeds, angles and spins are therefore not uniform:
    they are those of the launches that make such a shot. Flight: RK4 steps of at most 1 ms, the impact
    located inside its step; the net and plane crossings are located by Newton on the flight map.

    Captures run from t = 0 (the launch) to the crossing time, every `1 / rate_hz` s, with Gaussian timestamp
    jitter (then sorted; captures outside [0, crossing time] are left out). Positions: the true ones plus
    Gaussian noise.

    **Arguments:**

    - `n`: number of shots.
    - `params`: the ball and table model (default `BallParams()`), used in float64.
    - `seed`: seed of `numpy.random.default_rng`. The shots depend on `seed`, `params`, `spin_max`, `plane`
      (and, for the odd borderline launch, `rate_hz`); `noise_m`, `jitter_s`, `drop_prob` and `outlier_prob`
      change the captures, not the shots.
    - `rate_hz`: camera rate [Hz].
    - `noise_m`: position noise, std per axis [m].
    - `spin_max`: largest spin magnitude [rad/s].
    - `jitter_s`: timestamp jitter, std [s].
    - `drop_prob`: probability that a capture is missing: its `mask` is False and its `pos` 0, while `t` and
      `true_state` still hold its time and truth.
    - `outlier_prob`: probability that a capture is replaced by one displaced 0.3-1.0 m in a random direction.
    - `plane`: hitting plane `nx, ny, nz, d` (the points with `n . p = d`, crossed along +n; n is normalised).
      Default `default_plane(params)`: x = 1.67 m, crossed along +x.

    **Returns:**

    A `Trajectories` with names `syn000`, ...; `t`, `pos`, `mask` padded (mask False, `t` repeating the last
    time, `pos` 0) to the longest shot; `true_state` (N, T, 6) at the capture times (0 in the padding);
    `true_spin` (N, 3) the spin at launch, which holds until the bounce (there eq. 6, `rebound`, changes it);
    `true_hit` (N, 4) the crossing's x, y, z [m] and t [s]; `plane` (4,).

    **Raises:** `ValueError` for an invalid argument, or when too few launches meet the conditions (a plane
    the shots cannot reach, say).
    """
    _check_arguments(n, rate_hz, noise_m, spin_max, jitter_s, drop_prob, outlier_prob)
    # Conditions are checked on samples at most SCREEN_SPACING apart, every `every`-th of which is a capture.
    every = max(1, math.ceil(1 / (rate_hz * SCREEN_SPACING) - 1e-9))
    spacing = 1 / (rate_hz * every)
    n_steps = max(1, math.ceil(spacing / TRUTH_STEP - 1e-9))
    with enable_x64(True):
        params = BallParams() if params is None else params.astype(jnp.float64)
        plane = default_plane(params) if plane is None else _check_plane(plane)
        shot_rng, capture_rng = np.random.default_rng(seed).spawn(2)
        state0, spin0, states, hit = _draw_shots(n, params, plane, spin_max, shot_rng, spacing, n_steps)
        grid = np.arange(states.shape[1]) * spacing
        return _capture(
            params,
            (state0, spin0, states[:, ::every], grid[::every], hit),
            plane,
            capture_rng,
            noise_m=noise_m,
            jitter_s=jitter_s,
            drop_prob=drop_prob,
            outlier_prob=outlier_prob,
        )


def _capture(params, shots, plane, rng, *, noise_m, jitter_s, drop_prob, outlier_prob):
    """Capture times, the true states there, and noisy, dropped and outlying measurements."""
    state0, spin0, grid_states, base, hit = shots
    n = len(state0)
    t_hit = hit[:, 3]
    n_base = np.searchsorted(base, t_hit, side="right")  # capture slots k with base[k] <= t_hit
    # One random stream per shot (so a set is a prefix of a larger one with the same seed), each drawing the
    # same numbers in the same order whatever the options.
    draws = []
    for k, shot_rng in zip(n_base, rng.spawn(n)):
        draws.append(
            {
                "jitter": shot_rng.normal(size=k),
                "noise": shot_rng.normal(size=(k, 3)),
                "outlier_u": shot_rng.uniform(size=k),
                "outlier_r": shot_rng.uniform(*OUTLIER_RANGE, size=k),
                "outlier_dir": _unit_vectors(shot_rng, (k,)),
                "drop_u": shot_rng.uniform(size=k),
            }
        )
    times = []
    for i, k in enumerate(n_base):
        t_i = base[:k]
        if jitter_s > 0:
            t_i = np.sort(t_i + jitter_s * draws[i]["jitter"])
            t_i = t_i[(t_i >= 0) & (t_i <= t_hit[i])]
        times.append(t_i)
    counts = np.array([t_i.size for t_i in times])
    length = int(counts.max())
    valid = np.arange(length)[None, :] < counts[:, None]
    t = np.zeros((n, length))
    noise, outlier_dir = np.zeros((n, length, 3)), np.zeros((n, length, 3))
    outlier_u, outlier_r, drop_u = np.ones((n, length)), np.zeros((n, length)), np.ones((n, length))
    for i, t_i in enumerate(times):
        c = t_i.size
        t[i, :c] = t_i
        t[i, c:] = t_i[-1] if c else 0.0
        noise[i, :c], outlier_dir[i, :c] = draws[i]["noise"][:c], draws[i]["outlier_dir"][:c]
        outlier_u[i, :c], outlier_r[i, :c] = draws[i]["outlier_u"][:c], draws[i]["outlier_r"][:c]
        drop_u[i, :c] = draws[i]["drop_u"][:c]

    if jitter_s > 0:
        # Off the grid: simulate from the launch (t = 0) through the jittered capture times.
        sim_times = np.concatenate([np.zeros((n, 1)), t], axis=1)
        n_steps = max(1, math.ceil(float(np.diff(sim_times, axis=1).max()) / TRUTH_STEP - 1e-9))
        states, _ = _simulate_many_jit(
            params,
            jnp.asarray(state0),
            jnp.asarray(spin0),
            jnp.asarray(sim_times),
            max_step=TRUTH_STEP,
            n_steps=n_steps,
        )
        truth = np.asarray(states)[:, 1:]
    else:
        truth = grid_states[:, :length]
    true_state = np.where(valid[..., None], truth, 0.0)

    pos = true_state[..., :3] + noise_m * noise
    outlier = valid & (outlier_u < outlier_prob)
    pos = np.where(outlier[..., None], pos + outlier_r[..., None] * outlier_dir, pos)
    mask = valid & ~(drop_u < drop_prob)
    pos = np.where(mask[..., None], pos, 0.0)

    digits = max(3, len(str(n - 1)))
    return Trajectories(
        t=t,
        pos=pos,
        mask=mask,
        names=np.array([f"syn{i:0{digits}d}" for i in range(n)]),
        plane=plane,
        true_state=true_state,
        true_spin=spin0,
        true_hit=hit,
    )
