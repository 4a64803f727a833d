"""The rebound's coefficients fitted to the set's bounces, from what the filter knows.

The trajectory fit sees a rebound only through the positions after it, mixed with the flight and the
nuisance states of every trajectory. Here each bounce is measured on its own:

- *before*: `ppjax.track` (the model file's filter settings) on the captures before the bounce capture; its
  state, spin and their covariances at the last one are flown to the contact height (the impact located by
  Newton, the flight's Jacobian carrying the covariance): the impact velocity and spin `(v, w)` with their
  covariance `P` (the state-spin cross-covariance is not returned by `track` and is taken as zero);
- *after*: a flight fit (drag + Magnus, Gauss-Newton on the positions, a weak spin prior) to the captures after
  the bounce capture, up to the next low point or `POST_WINDOW`, flown back to the contact height: the velocity
  after the bounce `v2` with its covariance `C`;
- *residual*: `r = v2 - rebound(v, w)`, Gaussian with covariance `S = J P J^T + C + diag(q_t^2, q_t^2, q_n^2)`
  (`J` the rebound's Jacobian in `(v, w)`; `q_t`, `q_n` the model error along and normal to the table [m/s],
  fitted too: real bounces scatter far more along the table than off it).

Where the bounce takes place comes first (`measure_contact`): flights fitted to the captures just before and
just after each bounce meet below the rigid contact `table_height + ball_radius` (the ball deforms over a contact
of about a millisecond); the median height where they meet, with its prior, is `BallParams.contact_offset`.

The rebound model's velocity coefficients (`VELOCITY_NAMES`) and `q_t`, `q_n` are fitted by MAP: this likelihood plus
the coefficients' priors (`_priors.PRIORS`), by damped saddle-free Newton on the unconstrained variables of
`_coeffs` (exact Hessian: a handful of variables). The spin-only coefficients (b1-b4, e_w) do not move the
velocity after the bounce and keep the trajectory fit's values. `q_t`, `q_n` are the rebound's error beyond
what the filter's covariance before the bounce already carries: that filter's `FilterConfig.rebound_vel_std`
and `rebound_normal_std`.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

import ppjax
from ppjax._compat import enable_x64
from ppjax._data.truth import find_bounce, find_bounce_all
from ppjax._model import physics as ph
from ppjax._model.residual import travel_frame

from ._coeffs import jacobian_diag, make_coefficients, u_from_values, values_from_u
from ._priors import prior_arrays

# The coefficients each rebound model's velocity after the bounce depends on.
VELOCITY_NAMES = {
    "linear": ("a1", "a2", "a3", "a4", "e_z"),
    "friction": ("e_z", "mu"),
    "speed": ("a1", "a2", "a3", "a4", "e_z", "e_zv", "a_angle", "a_side"),
}
VELOCITY_NAMES["learned"] = VELOCITY_NAMES["speed"]
MIN_BOUNCES = 10  # fewer usable bounces: the trajectory fit's rebound stays
POST_WINDOW = 0.15  # [s] of captures after the bounce fitted by the flight
POST_MIN = 6  # captures needed after the bounce
PRE_MIN = 8  # captures needed before it
SPIN_PRIOR_POST = 300.0  # [rad/s], the post-bounce flight fit's weak spin prior
CLEAR = 0.015  # [m] above the contact height: the captures used on either side of the bounce
POST_RMS_MAX = 0.004  # [m]: a post-bounce flight fit worse than this is left out (a second contact, a hit)
Q_START = 0.1  # [m/s], the model error's starting value
# [m/s], the least rebound noise the filter is given (a fitted model error of 0 is not an exact model).
FILTER_STD_MIN = 0.01


@dataclasses.dataclass(frozen=True)
class Bounces:
    """The usable bounces of a set: what the filter knew just before each and what the flight after it shows.

    - `rows`: (M,) the trajectory of each bounce.
    - `impact`, `impact_cov`: (M, 6) velocity [m/s] and spin [rad/s] at the contact, and their (M, 6, 6)
      covariance, from the filter.
    - `after`, `after_cov`: (M, 3) velocity at the contact just after the bounce [m/s], and its (M, 3, 3)
      covariance, from the flight fit.
    - `left_out`: bounces found but not usable (a post-bounce fit that does not follow the captures, a filter
      already past the bounce).
    """

    rows: np.ndarray
    impact: np.ndarray
    impact_cov: np.ndarray
    after: np.ndarray
    after_cov: np.ndarray
    left_out: int = 0

    def __len__(self) -> int:
        return int(self.rows.size)

    def arrays(self) -> tuple:
        """`(impact, impact_cov, after, after_cov)` as float64 JAX arrays: `residual_nll`'s `bounces_arrays`."""
        return tuple(
            jnp.asarray(a, jnp.float64) for a in (self.impact, self.impact_cov, self.after, self.after_cov)
        )

    def select(self, keep: np.ndarray) -> Bounces:
        return Bounces(
            self.rows[keep],
            self.impact[keep],
            self.impact_cov[keep],
            self.after[keep],
            self.after_cov[keep],
            self.left_out,
        )


def bounce_windows(params: ppjax.BallParams, traj: ppjax.Trajectories) -> list:
    """Per trajectory with a usable first bounce: `(row, indices before, indices after)` of its captures."""
    bounce = find_bounce(params, traj.t, traj.pos, traj.mask)
    contact = float(params.table_height + params.ball_radius)
    out = []
    for i in np.flatnonzero(bounce >= 0):
        idx = np.flatnonzero(traj.mask[i])
        # Clear of the contact height: else the filter's own step may bounce just before its last capture.
        high = traj.pos[i, idx, 2] > contact + CLEAR
        pre = idx[(idx < bounce[i]) & high]
        post = idx[(idx > bounce[i]) & high]
        if pre.size < PRE_MIN or post.size < POST_MIN:
            continue
        flags = find_bounce_all(params, traj.pos[i, post][None], np.ones((1, post.size), bool))[0]
        if flags.any():  # up to a second bounce
            post = post[: int(np.argmax(flags))]
        post = post[traj.t[i, post] <= traj.t[i, bounce[i]] + POST_WINDOW]
        if post.size >= POST_MIN:
            out.append((int(i), pre, post))
    return out


def flight_only(params: ppjax.BallParams) -> ppjax.BallParams:
    """`params` with the table moved out of reach: the flight alone."""
    return dataclasses.replace(
        params, table_x=jnp.asarray([1e3, 1e3 + 1.0]), table_y=jnp.asarray([1e3, 1e3 + 1.0])
    )


def to_contact(params, state, spin, direction):
    """The state where the flight from `state` (forward, direction +1, or back, -1) meets the contact height."""
    contact = ph.contact_height(params)
    z0, vz = state[2] - contact, state[5]
    tau0 = jnp.clip(jnp.abs(z0 / jnp.where(jnp.abs(vz) > 0.05, vz, -0.05)), 0.0, 0.05)
    _, s = ph.solve_event_time(
        lambda s: s[2] - contact,
        lambda tau: ph.flight_step(params, state, spin, direction * tau),
        lambda s: direction * jnp.concatenate([s[3:], ph.acceleration(params, s[3:], spin)]),
        tau0,
        jnp.asarray(0.1, state.dtype),
        jnp.asarray(True),
        iters=4,
    )
    return s


def filter_before(params, config, traj, windows):
    """The filter's state (M, 6), its covariance (M, 6, 6), spin (M, 3) and spin covariance (M, 3, 3) at the
    last capture before each bounce, and whether the filter runs there (M,): a track that has not started (or
    has just restarted) holds no estimate."""
    rows = np.array([w[0] for w in windows])
    sub = traj.select(rows)
    last = np.array([w[1][-1] for w in windows])
    mask = np.zeros_like(sub.mask)
    for k, (_, pre, _) in enumerate(windows):
        mask[k, pre] = True
    width = int(last.max()) + 1
    far = np.array([1.0, 0.0, 0.0, 1e3])  # no crossing: the filter alone matters
    res = ppjax.track(params, sub.t[:, :width], sub.pos[:, :width], mask[:, :width], far, config=config)
    k, st = np.arange(len(rows)), res.steps
    return tuple(np.asarray(a)[k, last] for a in (st.state, st.state_cov, st.spin, st.spin_cov, st.filtered))


def _impact_one(params, x):
    s = to_contact(params, x[:6], x[6:], 1.0)
    return jnp.concatenate([s[3:], x[6:]])


@jax.jit
def _impacts(params, x):
    return jax.vmap(lambda xi: (_impact_one(params, xi), jax.jacfwd(lambda y: _impact_one(params, y))(xi)))(x)


def impact_from(params, state, state_cov, spin, spin_cov):
    """The filter's states flown to the contact height: velocity and spin (M, 6) and their covariance."""
    x = np.concatenate([state, spin], axis=1)
    cov = np.zeros((len(x), 9, 9))
    cov[:, :6, :6], cov[:, 6:, 6:] = state_cov, spin_cov
    vw, jac = (np.asarray(a) for a in _impacts(flight_only(params), jnp.asarray(x)))
    return vw, np.einsum("nij,njk,nlk->nil", jac, cov, jac)


def _post_arrays(traj, windows):
    m, width = len(windows), max(w[2].size for w in windows)
    t, pos, msk, x0 = (
        np.zeros((m, width)),
        np.zeros((m, width, 3)),
        np.zeros((m, width), bool),
        np.zeros((m, 9)),
    )
    for k, (i, _, post) in enumerate(windows):
        n = post.size
        t[k, :n], pos[k, :n], msk[k, :n] = traj.t[i, post], traj.pos[i, post], True
        t[k, n:] = t[k, n - 1]
        p = np.polyfit(t[k, :n] - t[k, 0], pos[k, :n], 2)  # (3, 3): a quadratic per axis, the start
        x0[k, :3], x0[k, 3:6] = p[2], p[1]
    return t, pos, msk, x0


def _post_residuals(params, x, t, pos, mask):
    states, _ = ph.integrate(params, x[:6], x[6:], t, max_step=0.01, n_steps=1)
    r = jnp.where(mask[:, None], states[:, :3] - pos, 0.0).reshape(-1)
    return jnp.concatenate([r, x[6:] / SPIN_PRIOR_POST * 0.002])  # the prior in units of a 2 mm residual


@jax.jit
def _gauss_newton_step(params, x, t, pos, mask, lam):
    """One damped Gauss-Newton step per bounce (vmapped): the step, the cost before and after, the normal
    matrix."""

    def one(x, t, pos, mask, lam):
        f = lambda y: _post_residuals(params, y, t, pos, mask)  # noqa: E731
        r, jac = f(x), jax.jacfwd(f)(x)
        h = jac.T @ jac
        dx = -jnp.linalg.solve(h + lam * jnp.diag(jnp.diag(h)), jac.T @ r)
        return dx, jnp.sum(r**2), jnp.sum(f(x + dx) ** 2), h

    return jax.vmap(one)(x, t, pos, mask, lam)


def _back_one(params, x):
    return to_contact(params, x[:6], x[6:], -1.0)[3:]


@jax.jit
def _backs(params, x):
    return jax.vmap(lambda xi: (_back_one(params, xi), jax.jacfwd(lambda y: _back_one(params, y))(xi)))(x)


def _flight_fits(flight, traj, windows, iters: int):
    """Levenberg-damped Gauss-Newton flight fits to the captures `windows[k][2]`: the state and spin (M, 9) at
    each window's first capture, the windows' times (M, W), the normal matrices (M, 9, 9) and the residual
    variances (M,) [m^2]."""
    t, pos, msk, x0 = _post_arrays(traj, windows)
    x, lam = jnp.asarray(x0), jnp.full(len(windows), 1e-3)
    args = tuple(jnp.asarray(a) for a in (t, pos, msk))
    for _ in range(iters):
        dx, c, c_new, _ = _gauss_newton_step(flight, x, *args, lam)
        better = c_new < c
        x = jnp.where(better[:, None], x + dx, x)
        lam = jnp.where(better, lam / 3, lam * 4)
    _, c, _, h = _gauss_newton_step(flight, x, *args, lam)
    return x, t, np.asarray(h), np.asarray(c) / np.maximum(3 * msk.sum(axis=1) - 9, 1)


def flight_after(params, traj, windows, iters: int = 12):
    """Velocity at the contact just after each bounce (M, 3), its covariance (M, 3, 3) and the fit's rms [m],
    from a Levenberg-damped Gauss-Newton flight fit to the captures after it."""
    flight = flight_only(params)
    x, _, h, sigma2 = _flight_fits(flight, traj, windows, iters)
    cov_x = np.linalg.inv(h) * sigma2[:, None, None]
    v2, jac = (np.asarray(a) for a in _backs(flight, x))
    return v2, np.einsum("nij,njk,nlk->nil", jac, cov_x, jac), np.sqrt(sigma2)


# ---------------------------------------------------------------------------------------------------------------
# The contact height: where the flights before and after a bounce meet

PRE_SPAN = 0.1  # [s] of captures before the bounce fitted by the flight for the contact height
# Times between the last capture before a bounce and the first after it, where the two flights are compared.
MEET_GRID = 65


@jax.jit
def _meeting_heights(flight, x_pre, t_pre, x_post, t_post):
    """Per bounce: the height [m] where the flight fitted before it (state `x_pre` at `t_pre[:, 0]`) and the
    one fitted after it (at `t_post[:, 0]`) meet, between the two captures either side; and whether they do."""

    def one(xa, ta, xb, tb):
        end, _ = ph.integrate(flight, xa[:6], xa[6:], ta, max_step=0.01, n_steps=1)
        t_last, t_first = ta[-1], tb[0]
        grid = t_last + (t_first - t_last) * jnp.linspace(0.0, 1.0, MEET_GRID, dtype=xa.dtype)
        za = jax.vmap(lambda g: ph.flight_step(flight, end[-1], xa[6:], g - t_last)[2])(grid)
        zb = jax.vmap(lambda g: ph.flight_step(flight, xb[:6], xb[6:], g - t_first)[2])(grid)
        gap = za - zb  # > 0 before the meeting (coming down above the flight after), < 0 after it
        k = jnp.clip(jnp.argmax(gap <= 0), 1, MEET_GRID - 1)
        frac = gap[k - 1] / jnp.where(gap[k - 1] != gap[k], gap[k - 1] - gap[k], 1.0)
        found = (gap[0] > 0) & (gap[-1] <= 0)
        return za[k - 1] + frac * (za[k] - za[k - 1]), found

    return jax.vmap(one)(x_pre, t_pre, x_post, t_post)


@dataclasses.dataclass(frozen=True)
class ContactFit:
    """The contact offset measured on the bounces: `offset` [m] relative to `table_height + ball_radius` and
    its posterior `sigma` [m] (with the prior `PRIORS["contact_offset"]`), the median `measured` and the robust
    `spread` (std) of the per-bounce meeting heights [m], the bounces used and left out."""

    offset: float
    sigma: float
    measured: float
    spread: float
    n_bounces: int
    left_out: int

    def lines(self) -> list[str]:
        return [
            f"contact height measured on {self.n_bounces} bounces ({self.left_out} left out): the flights before "
            f"and after meet {1e3 * self.measured:+.1f} mm from table_height + ball_radius (spread "
            f"{1e3 * self.spread:.1f} mm); contact_offset {1e3 * self.offset:+.2f} mm (+- {1e3 * self.sigma:.2f})"
        ]

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def measure_contact(params: ppjax.BallParams, traj: ppjax.Trajectories, windows) -> ContactFit | None:
    """The contact offset from the bounces' `windows` (`bounce_windows`): per bounce, flights fitted to the
    last `PRE_SPAN` of captures before it and to those after it (`flight_after`'s) and the height where they
    meet; their median, with the precision-weighted prior `PRIORS["contact_offset"]` (the median's standard
    error from the spread). None where no bounce gives two flights that meet."""
    from ._priors import PRIORS

    with enable_x64(True):
        flight = flight_only(params.astype(jnp.float64))
        pre = [(i, b, b[traj.t[i, b] >= traj.t[i, b[-1]] - PRE_SPAN]) for i, b, _ in windows]
        x_pre, t_pre, _, var_pre = _flight_fits(flight, traj, pre, 12)
        x_post, t_post, _, var_post = _flight_fits(flight, traj, windows, 12)
        height, found = (np.asarray(a) for a in _meeting_heights(flight, x_pre, t_pre, x_post, t_post))
    good = found & (np.sqrt(np.maximum(var_pre, var_post)) <= POST_RMS_MAX)
    if not good.any():
        return None
    rigid = float(params.table_height + params.ball_radius)
    d = height[good] - rigid
    measured = float(np.median(d))
    spread = 1.4826 * float(np.median(np.abs(d - measured)))
    se2 = (1.2533 * max(spread, 1e-4)) ** 2 / d.size  # the median's variance, Gaussian spread
    prior = PRIORS["contact_offset"]
    weight = prior.std**2 / (prior.std**2 + se2)
    offset = prior.mean + weight * (measured - prior.mean)
    sigma = math.sqrt(weight * se2)
    return ContactFit(offset, sigma, measured, spread, int(d.size), int((~good).sum()))


def collect_bounces(
    params: ppjax.BallParams,
    config: ppjax.FilterConfig,
    traj: ppjax.Trajectories,
    min_bounces: int = 1,
) -> Bounces:
    """The usable bounces of `traj` (float64 inside): see the module docstring. Where fewer than `min_bounces`
    captured bounces are found, none is measured (an empty `Bounces`, at the cost of a search)."""
    windows = bounce_windows(params, traj)
    if len(windows) < max(min_bounces, 1):
        empty = np.zeros((0,))
        return Bounces(
            empty.astype(int),
            empty.reshape(0, 6),
            empty.reshape(0, 6, 6),
            empty.reshape(0, 3),
            empty.reshape(0, 3, 3),
            len(windows),
        )
    with enable_x64(True):
        params, config = params.astype(jnp.float64), config.astype(jnp.float64)
        *before, filtered = filter_before(params, config, traj, windows)
        impact, impact_cov = impact_from(params, *before)
        after, after_cov, rms = flight_after(params, traj, windows)
    # Left out: a flight fit after the bounce that does not follow the captures, a filter not running before
    # it or already past it.
    good = (rms <= POST_RMS_MAX) & filtered & (impact[:, 2] < 0)
    rows = np.array([w[0] for w in windows])
    return Bounces(rows, impact, impact_cov, after, after_cov, int((~good).sum())).select(good)


def _noise_levels(log_q, dtype):
    """`log_q` (a scalar: one level; 2: along the table, normal to it; 3: along the travel, across it, normal)
    as the three variances along the travel, across it and normal to the table."""
    log_q = jnp.atleast_1d(jnp.asarray(log_q))
    log_q = log_q[jnp.array([0, 0, 0])] if log_q.size == 1 else log_q
    log_q = log_q[jnp.array([0, 0, 1])] if log_q.size == 2 else log_q
    return jnp.exp(2 * log_q).astype(dtype)


def bounce_terms(params: ppjax.BallParams, log_q, bounces_arrays, explained=None):
    """Per bounce (M,): the residual's Gaussian negative log-likelihood, the residual `v2 - rebound(v, w)` (M, 3)
    [m/s] in the table frame, and in the frame of the ball's travel (along it, across it, normal to the table)
    the residual and the diagonal of its covariance without the model error (`J P J^T + C`) [m^2/s^2].

    `log_q`: the model error's log-std, 3 levels (along the travel, across it, normal), 2 (along the table,
    normal to it) or 1 (every direction): it is added as `F^T diag(q^2) F`, with `F` the travel frame of the
    impact velocity (`ppjax._model.residual.travel_frame`). `explained`: (M, 3, 3) covariances to use for
    `J P J^T + C` instead of this rebound's (`explained_covariance` of another one)."""
    given = explained is not None
    explained = explained_covariance(params, bounces_arrays) if explained is None else explained

    def one(vw, v2, s0):
        pred = ph.rebound(params, vw[:3], vw[3:])[0]
        frame = travel_frame(vw[:3])
        s = s0 + frame.T @ jnp.diag(_noise_levels(log_q, vw.dtype)) @ frame
        r = v2 - pred
        chol = jnp.linalg.cholesky(s)
        z = jax.scipy.linalg.solve_triangular(chol, r, lower=True)
        nll = 0.5 * z @ z + jnp.sum(jnp.log(jnp.diag(chol))) + 1.5 * math.log(2 * math.pi)
        return nll, r, frame @ r, jnp.diag(frame @ s0 @ frame.T)

    s0 = jax.lax.stop_gradient(explained) if given else explained
    return jax.vmap(one)(bounces_arrays[0], bounces_arrays[2], s0)


def explained_covariance(params: ppjax.BallParams, bounces_arrays):
    """Per bounce (M, 3, 3): the covariance of the residual that the filter's and the flight fit's
    uncertainties explain, `J P J^T + C`, with `J` the rebound's Jacobian in the impact velocity and spin."""

    def one(vw, p, c):
        jac = jax.jacfwd(lambda y: ph.rebound(params, y[:3], y[3:])[0])(vw)
        return jac @ p @ jac.T + c

    return jax.vmap(one)(bounces_arrays[0], bounces_arrays[1], bounces_arrays[3])


def residual_nll(params: ppjax.BallParams, log_q, bounces_arrays):
    """Per bounce: the residual's Gaussian negative log-likelihood (M,) and the residual (M, 3) [m/s], in the
    table frame (`bounce_terms`: `log_q` the model error's log-std, 3, 2 or 1 levels)."""
    nll, r, _, _ = bounce_terms(params, log_q, bounces_arrays)
    return nll, r


@dataclasses.dataclass(frozen=True)
class ReboundFit:
    """The rebound coefficients fitted to the bounces: `values` and their `sigma` (name -> float), the model
    error `q` along the ball's travel, `q_lateral` across it and `q_normal` normal to the table [m/s], the mean
    negative log-likelihood per bounce before and after (at the starting coefficients and `Q_START`), the
    number of bounces used and left out."""

    values: dict
    sigma: dict
    q: float
    q_normal: float
    nll_before: float
    nll_after: float
    n_bounces: int
    left_out: int
    q_lateral: float = math.nan

    def filter_levels(self) -> dict:
        """The filter's rebound noise levels from this fit (`FilterConfig` field -> value [m/s]): the model
        error, at least `FILTER_STD_MIN`."""
        lateral = self.q if math.isnan(self.q_lateral) else self.q_lateral
        return filter_levels((self.q, lateral, self.q_normal))

    def lines(self) -> list[str]:
        coefs = ", ".join(f"{k} {v:.4g} (+- {self.sigma[k]:.2g})" for k, v in self.values.items())
        levels = self.filter_levels()
        return [
            f"rebound fitted to {self.n_bounces} bounces ({self.left_out} left out): {coefs}; model error "
            f"{self.q:.3f} m/s along the travel, {self.q_lateral:.3f} across it, {self.q_normal:.3f} normal to "
            f"the table (the filter's rebound_vel_std {levels['rebound_vel_std']:.3f}, rebound_lateral_std "
            f"{levels['rebound_lateral_std']:.3f}, rebound_normal_std {levels['rebound_normal_std']:.3f}); NLL "
            f"per bounce {self.nll_before:.2f} -> {self.nll_after:.2f}"
        ]

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


LEVEL_NAMES = ("rebound_vel_std", "rebound_lateral_std", "rebound_normal_std")


def filter_levels(q) -> dict:
    """The filter's rebound noise levels (`FilterConfig` field -> value [m/s]) from the model error along the
    travel, across it and normal to the table, each at least `FILTER_STD_MIN`."""
    return {name: max(float(v), FILTER_STD_MIN) for name, v in zip(LEVEL_NAMES, q)}


def _objective(x, specs, scales, params, arrays, means, stds, prior_weight):
    """The negative log-posterior: the bounces' NLL at the coefficients `x[:-2]` (unconstrained) and the model
    error `exp(x[-3:])` (along the travel, across it, normal to the table), plus the coefficients' priors."""
    values = values_from_u(specs, scales, x[:-3])
    c = jnp.stack([values[s[0]] for s in specs]) if specs else jnp.zeros(0, x.dtype)
    nll, _ = residual_nll(dataclasses.replace(params, **values), x[-3:], arrays)
    return jnp.sum(nll) + 0.5 * prior_weight * jnp.sum(((c - means) / stds) ** 2)


@functools.partial(jax.jit, static_argnums=1)
def _value_grad_hessian(x, specs, *args):
    f = lambda y: _objective(y, specs, *args)  # noqa: E731
    return f(x), jax.grad(f)(x), jax.hessian(f)(x)


@functools.partial(jax.jit, static_argnums=1)
def _value(x, specs, *args):
    return _objective(x, specs, *args)


@jax.jit
def _mean_nll(params, log_q, arrays):
    return jnp.mean(residual_nll(params, log_q, arrays)[0])


def _damped_newton(x, specs, args, iters: int):
    """Newton steps on `_objective`, saddle-free (the Hessian's eigenvalues taken by magnitude, so every step
    goes downhill even where the posterior is not convex) with Levenberg damping: a step that does not lower
    the objective is refused and the damping raised."""
    lam = 1e-3
    for _ in range(iters):
        f, g, h = _value_grad_hessian(x, specs, *args)
        w, v = np.linalg.eigh(np.asarray(h))
        scale = np.abs(w) + lam * max(float(np.abs(w).max()), 1e-12)
        step = jnp.asarray(-(v @ ((v.T @ np.asarray(g)) / scale)))
        f_new = _value(x + step, specs, *args) if bool(jnp.all(jnp.isfinite(step))) else jnp.inf
        if f_new < f:
            x, lam = x + step, max(lam / 3, 1e-9)
            if f - f_new < 1e-10 * max(1.0, abs(float(f))):
                break
        else:
            lam *= 10
            if lam > 1e6:
                break
    return x, np.asarray(_value_grad_hessian(x, specs, *args)[2])


def fit_rebound(
    params: ppjax.BallParams, bounces: Bounces, names, *, prior_weight: float = 1.0, iters: int = 40
) -> tuple[ppjax.BallParams, ReboundFit]:
    """`params` with the rebound coefficients `names` fitted to `bounces` by MAP (see the module docstring),
    from their values in `params` (none: the model error alone), and the summary (sigma from the curvature)."""
    with enable_x64(True):
        params = params.astype(jnp.float64)
        start = {n: float(getattr(params, n)) for n in names}
        coefs = make_coefficients(names, start)
        specs, scales = tuple(c.spec for c in coefs), jnp.asarray([c.scale for c in coefs], jnp.float64)
        means, stds = (jnp.asarray(a, jnp.float64) for a in prior_arrays(names))
        arrays = bounces.arrays()
        args = (scales, params, arrays, means, stds, jnp.asarray(prior_weight, jnp.float64))
        x0 = jnp.asarray(np.append(u_from_values(coefs, start), [math.log(Q_START)] * 3))
        x, hessian = _damped_newton(x0, specs, args, iters)
        values = {k: float(v) for k, v in values_from_u(specs, scales, x[:-3]).items()}
        fitted = dataclasses.replace(params, **{k: jnp.asarray(v) for k, v in values.items()})
        cov_u = np.linalg.pinv(hessian)[:-3, :-3]
        dvdu = jacobian_diag(coefs, np.asarray(x[:-3]))
        sigma = {n: float(abs(dvdu[i]) * math.sqrt(max(cov_u[i, i], 0.0))) for i, n in enumerate(names)}
        nll0, nll1 = float(_mean_nll(params, x0[-3:], arrays)), float(_mean_nll(fitted, x[-3:], arrays))
    q, q_lateral, q_normal = (math.exp(float(v)) for v in x[-3:])
    summary = ReboundFit(values, sigma, q, q_normal, nll0, nll1, len(bounces), bounces.left_out, q_lateral)
    return fitted, summary


__all__ = [
    "VELOCITY_NAMES",
    "Bounces",
    "ContactFit",
    "ReboundFit",
    "bounce_terms",
    "collect_bounces",
    "filter_levels",
    "fit_rebound",
    "measure_contact",
    "residual_nll",
]
