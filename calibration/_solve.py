"""The optimisers: Adam (optax) over everything, then Levenberg-Marquardt polish, and the curvature at the
optimum.

The jitted pieces take the loss object (an `eqx.Module`: arrays traced, settings static) as an argument, so
one compilation serves every fit with the same shapes and settings. Adam runs as `lax.fori_loop` (in chunks, so
that the progress shows between them) and Levenberg-Marquardt (and the likelihood's damped Newton) as one
`lax.while_loop`, its damping retries inside: no host round trip per step.
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array

# ---------------------------------------------------------------------------------------------------------------
# Adam


def schedule(steps: int, lr: float, warmup_frac: float = 0.05, end_frac: float = 0.01):
    """Linear warmup over the first `warmup_frac` of the steps to `lr`, then cosine decay to `end_frac *
    lr`."""
    warmup = max(1, int(round(warmup_frac * steps)))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=lr,
        warmup_steps=warmup,
        decay_steps=max(steps, warmup + 1),
        end_value=end_frac * lr,
    )


def fit_total(x, args):
    """The trajectory fit's loss of `x = (u, nu)`, `args = (prob, batch)` (a function of arrays, for `adam`)."""
    prob, batch = args
    return prob.total_loss(x[0], x[1], batch)


def nll_total(u, args):
    """The EKF likelihood's loss of `u`, `args = (prob, batch)`."""
    prob, batch = args
    return prob.total_loss(u, batch)


@eqx.filter_jit
def _nll_value_and_grad(prob, u, batch):
    return jax.value_and_grad(prob.total_loss)(u, batch)


@eqx.filter_jit
def _loss_u(prob, u, batch):
    return prob.total_loss(u, batch)


@eqx.filter_jit
def _adam_chunk(loss, args, carry, n, size: int, steps: int, lr: float, factors):
    """`n` (traced, at most `size`) Adam steps compiled as one loop: `carry = (x, opt_state, best_loss,
    best_x)`; **returns** the carry and the (size,) losses, each at the iterate before its update (NaN past
    `n`). `n` is traced so that every chunk, and the last evaluation, share one compilation."""
    opt = optax.adam(schedule(steps, lr))
    value_and_grad = jax.value_and_grad(loss)

    def one(i, c):
        (x, state, best, best_x), values = c
        value, grad = value_and_grad(x, args)
        better = jnp.isfinite(value) & (value < best)
        best = jnp.where(better, value, best)
        best_x = jax.tree.map(lambda a, b: jnp.where(better, a, b), x, best_x)
        updates, state = opt.update(grad, state, x)
        if factors is not None:
            updates = jax.tree.map(lambda u, f: u * f, updates, factors)
        return (optax.apply_updates(x, updates), state, best, best_x), values.at[i].set(value)

    values = jnp.full((size,), jnp.nan, carry[2].dtype)
    return jax.lax.fori_loop(0, n, one, (carry, values))


def adam(
    loss,
    args,
    x0,
    steps: int,
    lr: float,
    *,
    progress=None,
    n_obs: int = 1,
    label: str = "adam",
    factors=None,
):
    """`steps` Adam updates of the pytree `x0` on `loss(x, args) -> scalar`, compiled.

    `loss` is a module-level function and `args` a pytree of arrays and modules (the loss object and the
    batch), so one compilation serves every fit with the same shapes and settings. The steps run as a
    `lax.fori_loop` in chunks of 5% of them, the progress printed between chunks.

    `factors`: a pytree like `x0` of numbers that scale each leaf's learning rate (None: all 1). The
    trajectory fit moves its nuisances at a tenth of the coefficients' rate: Adam's normalised steps have
    about the same size in every coordinate, also in those already at their optimum (the profiled nuisances),
    where full-size steps would only add jitter.

    **Returns:** `(x, history)`: the iterate with the lowest loss seen (Adam does not decrease monotonically)
    and `[(step, loss / n_obs, elapsed_s), ...]` every 5% of the steps.
    """
    state = optax.adam(schedule(steps, lr)).init(x0)
    x0 = jax.tree.map(jnp.asarray, x0)
    carry = (x0, state, jnp.asarray(jnp.inf, jax.tree.leaves(x0)[0].dtype), x0)
    history = []
    start = time.perf_counter()
    every = max(1, steps // 20)

    def record(i, value):
        elapsed = time.perf_counter() - start
        history.append((i, value / n_obs, elapsed))
        if progress:
            progress(f"{label} {i:5d}/{steps}  loss {value / n_obs:.6g}  {elapsed:7.1f} s")

    for i in range(0, steps, every):
        n = min(every, steps - i)
        carry, values = _adam_chunk(loss, args, carry, jnp.asarray(n), every, steps, lr, factors)
        values = np.asarray(values)[:n]
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            raise FloatingPointError(
                f"{label}: the loss became {values[bad[0]]} at step {i + bad[0]}; lower the learning rate"
            )
        record(i, float(values[0]))
    x, _, best, best_x = carry
    last = _adam_chunk(loss, args, carry, jnp.asarray(1), every, steps, lr, factors)  # the value at x
    value = float(last[1][0])
    record(steps, value)
    return (x if np.isfinite(value) and value < float(best) else best_x), history


# ---------------------------------------------------------------------------------------------------------------
# Levenberg-Marquardt on the trajectory fit, with the nuisances eliminated by the Schur complement


@eqx.filter_jit
def _blocks(prob, u, nu, batch):
    return prob.blocks(u, nu, batch)


def _damped(c, lam):
    """`c` (..., d, d) with `lam diag(c) + floor` added to its diagonal."""
    on_diag = jnp.arange(c.shape[-1])
    diag = jnp.diagonal(c, axis1=-2, axis2=-1)
    floor = 1e-9 * jnp.max(diag, axis=-1, keepdims=True) + 1e-12
    return c.at[..., on_diag, on_diag].add(lam * diag + floor)


def _damped_solve(s, r, diag_a, lam):
    """The damped Gauss-Newton step `-(s + diag(lam diag_a + floor))^-1 r` of the coefficients.

    Marquardt damping, and a floor relative to the best-determined direction: a coefficient the data (nearly)
    cannot see must not be thrown to the edge of its range by a stray gradient (a trial step that makes a
    trajectory bounce, say); in the unconstrained coordinates every coefficient is O(1), so one floor fits all.
    """
    floor = 1e-6 * jnp.max(jnp.abs(jnp.diagonal(s))) + 1e-12
    return -jnp.linalg.solve(s + jnp.diag(lam * diag_a + floor), r)


@jax.jit
def _lm_direction(blocks, lam, prior_a, prior_g):
    """The damped Gauss-Newton step `(du, dnu)` from the per-trajectory blocks (Schur complement on `nu`) and
    the prior's information `prior_a` (k, k) and gradient `prior_g` (k,) (the prior involves `u` alone)."""
    a, b, c, gu, gn = blocks[:5]
    cd = _damped(c, lam)
    cinv_bt = jnp.linalg.solve(cd, jnp.swapaxes(b, -1, -2))  # (N, d, k)
    cinv_g = jnp.linalg.solve(cd, gn[..., None])[..., 0]  # (N, d)
    k = a.shape[-1]
    if k == 0:
        return jnp.zeros((0,), gu.dtype), -cinv_g
    s = jnp.sum(a - b @ cinv_bt, axis=0) + prior_a
    r = jnp.sum(gu - jnp.einsum("nkd,nd->nk", b, cinv_g), axis=0) + prior_g
    du = _damped_solve(s, r, jnp.diagonal(jnp.sum(a, axis=0) + prior_a), lam)
    dnu = -(cinv_g + jnp.einsum("ndk,k->nd", cinv_bt, du))
    return du, dnu


# The damping of Levenberg-Marquardt: it starts at LAM0, grows 10x after a rejected trial (MAX_TRIES per
# step) and shrinks 10x, down to LAM_MIN, after an accepted one.
LAM0, LAM_MIN, MAX_TRIES = 1e-3, 1e-9, 12


def _damped_loop(loss_of, linearise, propose, x, iters: int, tol: float | Array):
    """Levenberg-Marquardt's damping as one `lax.while_loop` (a JAX function, for use under `jit`): at each step
    `lin = linearise(x)`, then trials `propose(x, lin, lam)` with the damping growing 10x until one does not
    raise `loss_of` (`MAX_TRIES`, an inner loop); it shrinks 10x after an accepted step. Stops when no trial is
    accepted or on a relative decrease below `tol`.

    **Returns:** `(x, loss, losses)`: `losses` (iters,) the loss after each accepted step, NaN after the last.
    """

    def step(carry):
        i, x, loss, lam, _, losses = carry
        lin = linearise(x)

        def trial(c):
            tries, lam, _, _, _ = c
            tx = propose(x, lin, lam)
            new = loss_of(tx)
            ok = jnp.isfinite(new) & (new <= loss)
            return tries + 1, jnp.where(ok, lam, 10.0 * lam), ok, tx, new

        first = (0, lam, jnp.asarray(False), x, loss)
        _, lam, ok, tx, new = jax.lax.while_loop(lambda c: (c[0] < MAX_TRIES) & ~c[2], trial, first)
        decrease = (loss - new) / jnp.maximum(jnp.abs(loss), 1e-300)
        keep = lambda a, b: jax.tree.map(lambda p, q: jnp.where(ok, p, q), a, b)  # noqa: E731
        losses = losses.at[i].set(keep(new, jnp.nan))
        lam = keep(jnp.maximum(lam / 10.0, LAM_MIN), lam)
        return i + 1, keep(tx, x), keep(new, loss), lam, ~ok | (decrease < tol), losses

    loss = loss_of(x)
    init = (
        0,
        x,
        loss,
        jnp.asarray(LAM0, loss.dtype),
        jnp.asarray(False),
        jnp.full((iters,), jnp.nan, loss.dtype),
    )
    _, x, loss, _, _, losses = jax.lax.while_loop(lambda c: (c[0] < iters) & ~c[4], step, init)
    return x, loss, losses


def _history(losses, iters: int, start: float, n_obs, progress, label: str) -> list:
    """A compiled loop's `[(step, loss / n_obs, elapsed_s), ...]` (the elapsed time of the whole loop: it ran
    as one program), printed to `progress`."""
    losses = np.asarray(losses)
    elapsed = time.perf_counter() - start
    history = []
    for i, value in enumerate(losses[np.isfinite(losses)]):
        history.append((i + 1, float(value) / n_obs, elapsed))
        if progress:
            progress(f"{label} {i + 1:3d}/{iters}  loss {value / n_obs:.6g}  {elapsed:7.1f} s")
    return history


@eqx.filter_jit
def _lm_loop(prob, u, nu, batch, iters: int, fix_u: bool, tol):
    """Levenberg-Marquardt on the trajectory fit, compiled (`_damped_loop`); **returns** `((u, nu), loss,
    losses)`."""

    def linearise(x):
        blocks = prob.blocks(x[0], x[1], batch)[:5]
        prior_a, prior_g = prob.prior_blocks(x[0])
        if fix_u:
            blocks = (blocks[0][:, :0, :0], blocks[1][:, :0, :], blocks[2], blocks[3][:, :0], blocks[4])
            prior_a, prior_g = prior_a[:0, :0], prior_g[:0]
        return blocks, prior_a, prior_g

    def propose(x, lin, lam):
        du, dnu = _lm_direction(lin[0], lam, *lin[1:])
        return (x[0] if fix_u else x[0] + du, x[1] + dnu)

    return _damped_loop(lambda x: prob.total_loss(x[0], x[1], batch), linearise, propose, (u, nu), iters, tol)


def levenberg_marquardt(
    prob,
    u,
    nu,
    batch,
    iters: int,
    *,
    fix_u: bool = False,
    progress=None,
    n_obs=1,
    tol: float = 1e-10,
    label: str = "gauss-newton",
):
    """Up to `iters` Levenberg-Marquardt steps on (u, nu) (nu only with `fix_u`), compiled (`_lm_loop`): the
    damping `lam` grows 10x until a trial does not raise the loss (12 tries) and shrinks 10x after each accepted
    step; stops when no trial is accepted or on a relative decrease below `tol`.

    **Returns:** `(u, nu, loss, history)`, the history `[(step, loss / n_obs, elapsed_s), ...]` (the elapsed
    time of the whole loop: it runs as one program)."""
    start = time.perf_counter()
    tol = jnp.asarray(tol, jnp.result_type(float))  # traced: the two polishes share one compilation
    (u, nu), loss, losses = _lm_loop(prob, u, nu, batch, int(iters), bool(fix_u), tol)
    return u, nu, float(loss), _history(losses, iters, start, n_obs, progress, label)


# ---------------------------------------------------------------------------------------------------------------
# Gauss-Newton on the hitting-point loss (no nuisances: the filter estimates the states)


@eqx.filter_jit
def _hit_loop(prob, u, batch, iters: int, tol):
    """Levenberg-Marquardt on the hit loss, compiled, and its Gauss-Newton blocks at the result (one program:
    the forward-mode Jacobian through the filter compiles once). **Returns:** `(u, loss_start, loss, losses,
    blocks)`."""

    def linearise(u):
        a, g, _, _ = prob.blocks(u, batch)
        prior_a, prior_g = prob.prior_blocks(u)
        return jnp.sum(a, axis=0) + prior_a, jnp.sum(g, axis=0) + prior_g

    def propose(u, lin, lam):
        return u + _damped_solve(lin[0], lin[1], jnp.diagonal(lin[0]), lam)

    loss_of = lambda u: prob.total_loss(u, batch)  # noqa: E731
    loss0 = loss_of(u)
    u, loss, losses = _damped_loop(loss_of, linearise, propose, u, iters, tol)
    return u, loss0, loss, losses, prob.blocks(u, batch)


def hit_gauss_newton(prob, u, batch, iters: int, *, progress=None, n_obs=1, tol=1e-10, label="gauss-newton"):
    """Up to `iters` Levenberg-Marquardt steps on the hit loss (`_hit_loop`).

    **Returns:** `(u, (loss_start, loss), history, (info (k, k), scores (N, k), scale))`: the losses (prior
    included) at the start and the end, the Gauss-Newton information of the data term at `u`, the
    per-trajectory scores and the residual variance factor (as `fit_curvature`'s)."""
    start = time.perf_counter()
    tol = jnp.asarray(tol, u.dtype)
    u, loss0, loss, losses, (a, g, _, z) = _hit_loop(prob, u, batch, int(iters), tol)
    a, g, z = np.asarray(a), np.asarray(g), np.asarray(z)
    w = np.asarray(_irls(prob, jnp.asarray(z)))
    n_res = int(np.asarray(batch[3]).sum()) * 3
    scale = float(np.sum(w * z**2)) / max(n_res - u.shape[0], 1)
    history = _history(losses, iters, start, n_obs, progress, label)
    return u, (float(loss0), float(loss)), history, (a.sum(axis=0), g, scale)


@eqx.filter_jit
def _per_traj_loss(prob, u, nu, batch):
    return prob.per_traj_loss(u, nu, batch)


@jax.jit
def _nuisance_direction(c, gn, lam):
    """Per-trajectory damped Gauss-Newton step of the nuisances alone, each with its own damping `lam`
    (N,)."""
    return -jnp.linalg.solve(_damped(c, lam[:, None]), gn[..., None])[..., 0]


def profile_nuisance(prob, u, nu, batch, iters: int, *, progress=None, n_obs=1, label="nuisance"):
    """Fit the nuisances with the coefficients held at `u`: Levenberg-Marquardt per trajectory, each with its
    own
    damping and acceptance (independent problems given `u`). **Returns:** `(nu, loss)`."""
    lam = np.full(nu.shape[0], 1e-3)
    losses = np.asarray(_per_traj_loss(prob, u, nu, batch))
    start = time.perf_counter()
    for i in range(iters):
        _, _, c, _, gn, _, _ = _blocks(prob, u, nu, batch)
        nu_new = nu + _nuisance_direction(c, gn, jnp.asarray(lam))
        new = np.asarray(_per_traj_loss(prob, u, nu_new, batch))
        better = np.isfinite(new) & (new <= losses)
        nu = jnp.where(jnp.asarray(better)[:, None], nu_new, nu)
        losses = np.where(better, new, losses)
        lam = np.clip(np.where(better, lam / 10, lam * 10), 1e-9, 1e9)
        if progress:
            progress(
                f"{label} {i + 1:3d}/{iters}  loss {losses.sum() / n_obs:.6g}  {time.perf_counter() - start:7.1f} s"
            )
    return nu, float(losses.sum())


def fit_curvature(prob, u, nu, batch, n_obs: int):
    """Information about the free coefficients at (u, nu), nuisances profiled out (Schur complement).

    **Returns:** `(s, scores, scale, bounced)`: the reduced Gauss-Newton information `s` (k, k) in the
    unconstrained coordinates, the per-trajectory reduced scores (N, k), the residual variance factor `sum w
    z^2 / (n - p)` (1 when the noise is as assumed), and which trajectories bounced (N,).
    """
    a, b, c, gu, gn, losses, bounced = (np.asarray(x) for x in _blocks(prob, u, nu, batch))
    k = a.shape[-1]
    cd = np.asarray(_damped(jnp.asarray(c), 0.0))
    cinv_bt = np.linalg.solve(cd, np.swapaxes(b, -1, -2))
    cinv_g = np.linalg.solve(cd, gn[..., None])[..., 0]
    s = np.sum(a - b @ cinv_bt, axis=0)
    scores = gu - np.einsum("nkd,nd->nk", b, cinv_g)
    z, _ = jax.vmap(prob.residuals, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))(u, nu, *batch[:6])
    used = np.asarray(batch[6]) > 0
    w = np.asarray(jax.vmap(lambda zz: _irls(prob, zz))(z))
    wrss = float(np.sum((w * np.asarray(z) ** 2)[used]))
    dof = max(n_obs - k - int(used.sum()) * nu.shape[1], 1)
    return s, scores, wrss / dof, bounced


def _irls(prob, z):
    from ._losses import irls_weight

    return irls_weight(z, prob.robust, prob.delta)


# ---------------------------------------------------------------------------------------------------------------
# Newton polish and curvature for the EKF likelihood


# Second derivatives of the EKF likelihood by central differences of its (jitted) gradient, and per-trajectory
# scores by central differences of the per-trajectory losses: no second compile of the filter's reverse mode
# (forward-over-reverse through the EKF is slow to compile: benchmarks/results/hit_loss.md). The step is 1e-4
# in the unconstrained coordinates (a 0.01% change of a coefficient): the error is ~1e-8 relative in float64.
FD_STEP = 1e-4


@eqx.filter_jit
def _nll_per_traj(prob, u, batch):
    return prob.per_traj_loss(u, batch)


def _central_differences(f, u, h=FD_STEP):
    """(..., k): the derivative of `f(u)` (an array) along each of the k coordinates of `u`."""
    cols = []
    for j in range(u.shape[0]):
        e = jnp.zeros_like(u).at[j].set(h)
        cols.append((np.asarray(f(u + e)) - np.asarray(f(u - e))) / (2 * h))
    return np.stack(cols, axis=-1)


def _nll_hessian(prob, u, batch):
    hess = _central_differences(lambda v: _nll_value_and_grad(prob, v, batch)[1], u)
    return 0.5 * (hess + hess.T)


def _nll_scores(prob, u, batch):
    return _central_differences(lambda v: _nll_per_traj(prob, v, batch), u)


@eqx.filter_jit
def _newton_loop(prob, u, batch, iters: int, tol):
    """Damped Newton on the EKF likelihood, compiled (`_damped_loop`), the Hessian by central differences of
    the gradient (`FD_STEP`: the gradients at `u` and at its 2k displaced points, one vmapped program);
    **returns** `(u, loss, losses)`."""
    grad = jax.vmap(jax.grad(prob.total_loss), in_axes=(0, None))

    def linearise(u):
        k = u.shape[0]
        step = FD_STEP * jnp.eye(k, dtype=u.dtype)
        g = grad(jnp.concatenate([u[None] + step, u[None] - step, u[None]]), batch)
        h = (g[:k] - g[k : 2 * k]).T / (2 * FD_STEP)
        return 0.5 * (h + h.T), g[-1]

    def propose(u, lin, lam):
        h, g = lin
        damped = h + lam * jnp.diag(jnp.abs(jnp.diagonal(h))) + 1e-12 * jnp.eye(u.shape[0], dtype=u.dtype)
        return u - jnp.linalg.solve(damped, g)

    return _damped_loop(lambda u: prob.total_loss(u, batch), linearise, propose, u, iters, tol)


def newton(prob, u, batch, iters: int, *, progress=None, n_obs=1, tol=1e-10, label="newton"):
    """Up to `iters` damped Newton steps on the EKF likelihood (`_newton_loop`); **returns** `(u, loss,
    history)`."""
    start = time.perf_counter()
    u, loss, losses = _newton_loop(prob, u, batch, int(iters), jnp.asarray(tol, u.dtype))
    return u, float(loss), _history(losses, iters, start, n_obs, progress, label)


def nll_curvature(prob, u, batch):
    """`(hessian (k, k), per-trajectory scores (N, k))` of the EKF negative log-likelihood at `u`."""
    return np.asarray(_nll_hessian(prob, u, batch)), np.asarray(_nll_scores(prob, u, batch))
