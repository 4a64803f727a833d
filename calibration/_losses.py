"""The two losses, as pure functions of the unconstrained coefficients (and, for the trajectory fit, the
nuisances).

(a) Trajectory fit. Trajectory i is simulated (`_sim.simulate_grid`: `ppjax.step` per sample interval, bounce
    located inside the step) from its own initial state and spin, the nuisance parameters `s_i = s0_i + scale
    * nu_i` (position scale 1 cm, velocity 0.1 m/s, spin 10 rad/s: the optimiser works on numbers of order
    one), and compared with its captures:

        F = sum_i sum_{valid samples, axes} rho(r / meas_std)  +  sum_i |(w_i - w_known_i) / spin_std|^2 / 2

    with `rho` the Huber (or Cauchy) function of the residual in units of the camera noise; the second term is
    the Gaussian prior of a measured spin (`spin_mode="prior"`); `"fixed"` holds the spin at the measured
    value, `"free"` fits it without a prior. F is a negative log-likelihood up to constants, so its curvature
    at the optimum is an information matrix.

(b) EKF likelihood: `F = -sum_i ekf(...).loglik_i`, the innovations' Gaussian negative log-likelihood, with
    the filter's noise levels fittable too. No nuisance: the filter estimates the states itself.

Both add the coefficients' prior (`_priors`), `sum_k |(c_k(u) - mean_k) * prior_scale_k|^2 / 2` with
`prior_scale = sqrt(weight) / std`: F is then a negative log-posterior and its minimum the MAP estimate.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

import ppjax

from ._coeffs import apply_values, values_from_u
from ._sim import simulate_grid

ROBUST = ("huber", "cauchy", "l2")
SPIN_MODES = ("prior", "fixed", "free")
NUISANCE_SCALE = (0.01, 0.01, 0.01, 0.1, 0.1, 0.1, 10.0, 10.0, 10.0)


def rho(z, kind: str, delta: float):
    """Robust loss of a residual in noise units: quadratic near 0 (`z^2 / 2`), then linear (Huber) or log."""
    if kind == "l2":
        return 0.5 * z * z
    if kind == "huber":
        a = jnp.abs(z)
        return jnp.where(a <= delta, 0.5 * z * z, delta * (a - 0.5 * delta))
    return 0.5 * delta**2 * jnp.log1p((z / delta) ** 2)


def irls_weight(z, kind: str, delta: float):
    """`psi(z) / z`: the weight of a residual in iteratively reweighted least squares (Gauss-Newton)."""
    if kind == "l2":
        return jnp.ones_like(z)
    if kind == "huber":
        a = jnp.abs(z)
        return jnp.where(a <= delta, 1.0, delta / jnp.where(a > 0, a, 1.0))
    return 1.0 / (1.0 + (z / delta) ** 2)


class _Prior(eqx.Module):
    """The Gaussian prior of the free coefficients, as residuals in the coefficients' own units."""

    scales: jax.Array
    specs: tuple = eqx.field(static=True)
    prior_mean: jax.Array | None = None  # (k,) prior means of the free coefficients
    prior_scale: jax.Array | None = None  # (k,) sqrt(weight) / prior std; None: no prior

    def prior_residuals(self, u):
        """(k,) `(c(u) - mean) * prior_scale`, the coefficient through the fit's own transform."""
        if self.prior_mean is None or not self.specs:
            return jnp.zeros((0,), u.dtype)
        values = values_from_u(self.specs, self.scales, u)
        c = jnp.stack([values[spec[0]] for spec in self.specs])
        return (c - self.prior_mean) * self.prior_scale

    def prior_loss(self, u):
        return 0.5 * jnp.sum(self.prior_residuals(u) ** 2)

    def prior_blocks(self, u):
        """Gauss-Newton information `J^T J` (k, k) and gradient `J^T r` (k,) of the prior term at `u`."""
        k = u.shape[0]
        if self.prior_mean is None or k == 0:
            return jnp.zeros((k, k), u.dtype), jnp.zeros((k,), u.dtype)
        r = self.prior_residuals(u)
        jac = jax.jacfwd(self.prior_residuals)(u)
        return jac.T @ jac, jac.T @ r


class TrajectoryFit(_Prior):
    """The trajectory-fit loss: the frozen coefficients and the free ones' scales (arrays), settings
    (static), the prior (arrays, see `_Prior`)."""

    base: ppjax.BallParams = None
    robust: str = eqx.field(static=True, default="huber")
    delta: float = eqx.field(static=True, default=3.0)
    meas_std: float = eqx.field(static=True, default=0.002)
    spin_mode: str = eqx.field(static=True, default="prior")
    spin_std: float = eqx.field(static=True, default=30.0)

    @property
    def n_nuisance(self) -> int:
        return 6 if self.spin_mode == "fixed" else 9

    def params(self, u) -> ppjax.BallParams:
        params, _ = apply_values(self.base, None, values_from_u(self.specs, self.scales, u))
        return params

    def nuisance(self, nu, s0):
        """Initial state (6,) and spin (3,) from the normalised nuisance `nu` and the start `s0` (9,)."""
        scale = jnp.asarray(NUISANCE_SCALE[: self.n_nuisance], nu.dtype)
        s = s0.at[: self.n_nuisance].add(scale * nu)
        return s[:6], s[6:9]

    def simulate(self, u, nu, s0, t):
        """`(states (T, 6), spins (T, 3), bounced)` of one trajectory (see `_sim.simulate_grid`)."""
        state0, spin0 = self.nuisance(nu, s0)
        return simulate_grid(self.params(u), state0, spin0, t)

    def residuals(self, u, nu, s0, t, pos, mask, spin_known, known):
        """One trajectory's residuals: (3 T,) in noise units (0 where masked), and the spin prior's (3,)."""
        z, prior, _ = self.residuals_aux(u, nu, s0, t, pos, mask, spin_known, known)
        return z, prior

    def residuals_aux(self, u, nu, s0, t, pos, mask, spin_known, known):
        _, spin0 = self.nuisance(nu, s0)
        states, spins, _ = self.simulate(u, nu, s0, t)
        z = (states[:, :3] - pos) / self.meas_std
        z = jnp.where(mask[:, None], z, 0.0).reshape(-1)
        use_prior = known & (self.spin_mode == "prior")
        prior = jnp.where(use_prior, (spin0 - spin_known) / self.spin_std, 0.0)
        # A bounce between two valid samples (the table changes the spin there, eq. 6).
        changed = jnp.any(spins[1:] != spins[:-1], axis=-1)
        seen = jnp.cumsum(mask)  # valid samples up to each index
        bounced = jnp.any(changed & (seen[:-1] > 0) & (seen[:-1] < seen[-1]))
        return z, prior, bounced

    def traj_loss(self, u, nu, s0, t, pos, mask, spin_known, known):
        z, prior = self.residuals(u, nu, s0, t, pos, mask, spin_known, known)
        return jnp.sum(rho(z, self.robust, self.delta)) + 0.5 * jnp.sum(prior**2)

    def per_traj_loss(self, u, nu, batch):
        """Each trajectory's loss (N,), unweighted; `batch` = (s0, t, pos, mask, spin_known, known,
        weight)."""
        return jax.vmap(self.traj_loss, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))(u, nu, *batch[:6])

    def total_loss(self, u, nu, batch):
        """F: the trajectories' losses weighted by `batch[6]` (1 = used, 0 = left out), summed, plus the
        prior."""
        return jnp.sum(batch[6] * self.per_traj_loss(u, nu, batch)) + self.prior_loss(u)

    def blocks(self, u, nu, batch):
        """Per-trajectory Gauss-Newton blocks at (u, nu), IRLS-weighted, times the trajectory's weight.

        **Returns:** `(A, B, C, g_u, g_nu, loss, bounced)`: A (N, k, k) = J_u^T W J_u, B (N, k, d) = J_u^T W
        J_nu, C (N, d, d) = J_nu^T W J_nu, the gradients (N, k), (N, d) of each trajectory's loss, its loss
        (N,), and whether its simulation bounced (N,).
        """
        k = u.shape[0]

        def one(nu_i, s0, t, pos, mask, spin_known, known, weight):
            def res(x):
                z, prior, bounced = self.residuals_aux(x[:k], x[k:], s0, t, pos, mask, spin_known, known)
                r = jnp.concatenate([z, prior])
                return r, (r, bounced)

            x = jnp.concatenate([u, nu_i])
            jac, (r, bounced) = jax.jacfwd(res, has_aux=True)(x)
            w = jnp.concatenate([irls_weight(r[:-3], self.robust, self.delta), jnp.ones(3, r.dtype)])
            jw = jac * w[:, None]
            h = jac.T @ jw
            g = jw.T @ r
            loss = jnp.sum(rho(r[:-3], self.robust, self.delta)) + 0.5 * jnp.sum(r[-3:] ** 2)
            h, g = weight * h, weight * g
            return h[:k, :k], h[:k, k:], h[k:, k:], g[:k], g[k:], loss, bounced

        return jax.vmap(one)(nu, *batch)


class _Tracked(_Prior):
    """A loss through the filter: the frozen coefficients and filter settings, the free ones' scales, the
    prior; `total_loss` the sum of `per_traj_loss` and the prior."""

    base: ppjax.BallParams = None
    config: ppjax.FilterConfig = None

    def apply(self, u):
        return apply_values(self.base, self.config, values_from_u(self.specs, self.scales, u))

    def total_loss(self, u, batch):
        return jnp.sum(self.per_traj_loss(u, batch)) + self.prior_loss(u)


class EKFLikelihood(_Tracked):
    """The EKF negative log-likelihood loss."""

    def per_traj_loss(self, u, batch):
        """`-loglik` per trajectory; `batch` = (t, pos, mask, spin)."""
        t, pos, mask, spin = batch
        params, config = self.apply(u)
        return -ppjax.ekf(params, t, pos, mask, config=config, spin=spin).loglik


class HitLoss(_Tracked):
    """The hitting-point loss: the fused prediction `H_bar` of the tracker (`ppjax.track_prepared`, the
    model's coefficients and filter settings) at chosen leads before each trajectory's reference crossing,
    against that crossing:

        F = sum_i sum_{leads} rho(|H_bar_i(lead) - x_ref_i| / hit_std)  +  the coefficients' prior

    with `rho` per axis (x, y, z) as in the trajectory fit. The filter's noise levels may be free too. No
    nuisance: the filter estimates the states itself. `batch` = `(prepared, index, ref, use)`: the
    `ppjax.Batch` of the captures up to the crossing, (N, L) the capture at each lead, (N, 3) the reference
    crossing, (N, L) where a lead has a capture.
    """

    hit_std: float = eqx.field(static=True, default=0.01)  # [m]: the residuals' unit
    robust: str = eqx.field(static=True, default="huber")
    delta: float = eqx.field(static=True, default=3.0)

    def residuals(self, u, batch):
        """`(z (N, 3 L), valid (N, L))`: the error at each lead in units of `hit_std`, 0 where not scored."""
        prepared, index, ref, use = batch
        params, config = self.apply(u)
        steps = ppjax.track_prepared(params, prepared, config=config).steps
        hit = jnp.take_along_axis(steps.hit[..., :3], index[..., None], axis=1)  # (N, L, 3)
        valid = jnp.take_along_axis(steps.hit_valid, index, axis=1) & use
        hit = jnp.where(valid[..., None], hit, ref[:, None, :])  # an invalid prediction may be NaN
        z = (hit - ref[:, None, :]) / self.hit_std
        return z.reshape(z.shape[0], -1), valid

    def per_traj_loss(self, u, batch):
        z, _ = self.residuals(u, batch)
        return jnp.sum(rho(z, self.robust, self.delta), axis=-1)

    def blocks(self, u, batch):
        """Per-trajectory Gauss-Newton blocks, the Jacobian by forward mode (one tangent per coefficient: far
        cheaper to compile than reverse mode through the filter). **Returns:** `(A (N, k, k), g (N, k), loss
        (N,), z (N, 3 L))`, IRLS-weighted."""

        def res(x):
            z = self.residuals(x, batch)[0]
            return z, z

        jac, z = jax.jacfwd(res, has_aux=True)(u)  # (N, 3 L, k), (N, 3 L)
        w = irls_weight(z, self.robust, self.delta)
        jw = jac * w[..., None]  # (N, 3 L, k)
        a = jnp.einsum("nrk,nrl->nkl", jac, jw)
        g = jnp.einsum("nrk,nr->nk", jw, z)
        return a, g, jnp.sum(rho(z, self.robust, self.delta), axis=-1), z
