"""The learned rebound (`rebound="learned"`) fitted to the set's bounces, kept only where it predicts better
held out; and the filter's rebound noise from the held-out residual of whichever rebound is kept.

The bounces are those the rebound stage measured (`_bounces.collect_bounces`: what the filter knew before
each bounce and the flight after it). On them:

- the network's weights (`ppjax.ReboundResidual`) and the model error (three levels: along the ball's travel,
  across it, normal to the table) are fitted by Adam (optax) on the residual's negative log-likelihood
  (`_bounces.bounce_terms`) under the physical rebound's explained covariance (the network moves the prediction,
  never its spread), plus weight decay, the prior that keeps a correction small unless many bounces show it,
  around its start: the unfitted network (a zero output: the physical rebound), or, given the refit's
  coefficients (`prior`), the linear part that carries the refit's rebound (`_linear_start`);
- `FOLDS`-fold cross-validation over the bounces picks the decay from `DECAYS` and the hidden layer's inputs
  from `INPUTS`, and scores the physical rebound the same way (its model error fitted on each fold, its
  coefficients as the trajectory and rebound stages left them);
- the network is kept where its held-out likelihood beats the physical rebound's by more than one standard
  error of the paired difference, then fitted on every bounce at the chosen candidate;
- the filter's `rebound_vel_std`, `rebound_lateral_std` and `rebound_normal_std` come from the kept model's
  held-out residuals: per component, the mean squared residual less what the filter's and the flight fit's
  covariances already carry through the model's own Jacobian (at least `FILTER_STD_MIN`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

import ppjax
from ppjax._compat import enable_x64
from ppjax._model import physics as ph
from ppjax._model.residual import travel_frame

from ._bounces import FILTER_STD_MIN, Q_START, Bounces, bounce_terms, explained_covariance, filter_levels

FOLDS = 5
# Weight decay per unit squared weight, in units of a bounce's log-likelihood.
DECAYS = (3.0, 30.0, 300.0, 3000.0)
STEPS = 400
LEARNING_RATE = 0.02
SEED = 0
IN_SCALE_MIN = (0.1, 0.1, 0.1, 5.0, 5.0, 5.0)  # [m/s], [rad/s]: the least input scale (a set of one speed)
# The inputs the hidden layer may read (`ReboundResidual.hidden_inputs`): the incoming velocity alone, or with
# the filter's spin estimate (which, uncertain before a bounce, can make a network that reads it steep where the
# filter knows least). The linear part reads both.
INPUTS = {
    "velocity": np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]),
    "velocity and spin": np.ones(6),
}
# The network's arrays the fit moves (its scales are set from the bounces).
TRAINED = ("hidden_weight", "hidden_bias", "out_weight", "out_bias", "linear_weight")


@dataclasses.dataclass(frozen=True)
class ResidualFit:
    """What the learned rebound's fit found: whether it was `kept`, the chosen `decay`, the held-out mean NLL
    per bounce of the physical rebound and of the network at each decay, the held-out residual rms (along the
    travel, across it, normal) of both [m/s], the filter levels set from the kept model's held-out residual,
    and the bounces used."""

    kept: bool
    inputs: str
    decay: float
    nll_physical: float
    nll_learned: dict
    nll_difference_se: float
    rms_physical: tuple
    rms_learned: tuple
    levels: dict
    levels_physical: dict
    levels_learned: dict
    n_bounces: int
    folds: int
    reason: str = ""  # why it was not kept, where not for the bounces

    def lines(self) -> list[str]:
        rms = lambda r: " / ".join(f"{v:.3f}" for v in r)  # noqa: E731
        why = self.reason or "the physical rebound predicts the bounces as well held out"
        verdict = "kept" if self.kept else f"not kept ({why})"
        levels = ", ".join(f"{k} {v:.3f}" for k, v in self.levels.items())
        return [
            f"learned rebound on {self.n_bounces} bounces, {self.folds}-fold held out: NLL per bounce "
            f"{self.nll_physical:.3f} physical, {self.nll_learned[self.label]:.3f} learned ({self.label}; "
            f"+- {self.nll_difference_se:.3f}); residual rms along / across / normal {rms(self.rms_physical)} -> "
            f"{rms(self.rms_learned)} m/s: {verdict}; the filter's {levels} from the held-out residual"
        ]

    @property
    def label(self) -> str:
        return f"{self.inputs}, decay {self.decay:g}"

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def _with_weights(params: ppjax.BallParams, theta: dict, hidden_inputs) -> ppjax.BallParams:
    arrays = {k: v for k, v in theta.items() if k != "log_q"}
    residual = dataclasses.replace(params.residual, **arrays, hidden_inputs=hidden_inputs)
    return dataclasses.replace(params, residual=residual)


def _objective(theta, params, start, weights, decay, hidden_inputs, learn, arrays, explained):
    """Weighted NLL of the bounces plus the weight decay around the starting network (`start`). The network
    moves the predicted velocity only: the residual's explained covariance stays the physical rebound's
    (`explained`), so that no fit can lower the likelihood by steepening the network to widen it."""
    trained = theta if learn else {**start, "log_q": theta["log_q"]}
    nll, *_ = bounce_terms(_with_weights(params, trained, hidden_inputs), trained["log_q"], arrays, explained)
    loss = jnp.sum(weights * nll) / jnp.sum(weights)
    if not learn:  # the physical rebound: its model error alone
        return loss
    penalty = sum(jnp.sum((theta[k] - start[k]) ** 2) for k in start)
    return loss + 0.5 * decay * penalty / jnp.sum(weights)


@functools.partial(jax.jit, static_argnames=("learn", "steps"))
def _train(params, start, weights, decay, hidden_inputs, arrays, explained, *, learn: bool, steps: int):
    """Adam on `_objective` from each row's starting network (`start`, its arrays stacked by row) and
    `Q_START`, vmapped over rows of `start`, `weights`, `decay` and `hidden_inputs`: one compilation for every fold
    and candidate."""
    opt = optax.adam(LEARNING_RATE)

    def one(start, w, d, mask):
        theta0 = {**start, "log_q": jnp.full(3, math.log(Q_START), w.dtype)}

        def body(carry, _):
            theta, state = carry
            grads = jax.grad(_objective)(theta, params, start, w, d, mask, learn, arrays, explained)
            updates, state = opt.update(grads, state)
            return (optax.apply_updates(theta, updates), state), None

        (theta, _), _ = jax.lax.scan(body, (theta0, opt.init(theta0)), None, length=steps)
        return theta

    return jax.vmap(one)(start, weights, decay, hidden_inputs)


@jax.jit
def _score(params, thetas, hidden_inputs, arrays, explained):
    """Per fitted row of `thetas`: the bounces' NLL (R, M) under the explained covariance the fit used
    (`explained`: every candidate judged by its prediction alone), the travel-frame residuals (R, M, 3) and the
    diagonals of the residual's covariance under the row's own Jacobian (R, M, 3): what the filter, which
    linearises the rebound it runs, carries through the bounce before its rebound noise."""

    def one(theta, mask):
        params_k = _with_weights(params, theta, mask)
        nll, _, r, _ = bounce_terms(params_k, theta["log_q"], arrays, explained)
        own = jnp.diagonal(
            jnp.einsum(
                "nij,njk,nlk->nil", _frames(arrays), explained_covariance(params_k, arrays), _frames(arrays)
            ),
            axis1=1,
            axis2=2,
        )
        return nll, r, own

    return jax.vmap(one)(thetas, hidden_inputs)


def _frames(arrays):
    return jax.vmap(travel_frame)(arrays[0][:, :3])


def _travel_inputs(arrays) -> np.ndarray:
    """The network's inputs on these bounces (M, 6): the impact velocity and spin in each one's travel frame."""
    frames, vw = np.asarray(_frames(arrays)), np.asarray(arrays[0])
    return np.concatenate(
        [np.einsum("nij,nj->ni", frames, vw[:, :3]), np.einsum("nij,nj->ni", frames, vw[:, 3:])], 1
    )


def _in_scale(bounces: Bounces) -> np.ndarray:
    """The inputs' spread on these bounces, in the travel frame (at least `IN_SCALE_MIN`)."""
    return np.maximum(_travel_inputs(bounces.arrays()).std(axis=0), IN_SCALE_MIN)


def _levels(r: np.ndarray, s0: np.ndarray) -> dict:
    """The filter levels from held-out residuals `r` and their explained variances `s0` (M, 3)."""
    q2 = np.maximum(np.mean(r**2, axis=0) - np.mean(s0, axis=0), FILTER_STD_MIN**2)
    return filter_levels(np.sqrt(q2))


def _linear_start(base, physical, prior, bounces) -> dict:
    """The starting network that carries `prior`'s rebound on top of `physical`'s: its linear part and output
    bias fitted by least squares to their difference in outgoing velocity on the bounces (exact where the
    difference is linear in the normalised inputs, as a change of eq. 5's coefficients is for shots along one
    axis of the table)."""
    arrays = bounces.arrays()
    vw = arrays[0]
    frames = _frames(arrays)
    diff = jax.vmap(lambda x: ph.rebound(prior, x[:3], x[3:])[0] - ph.rebound(physical, x[:3], x[3:])[0])(vw)
    target = np.asarray(jnp.einsum("nij,nj->ni", frames, diff)) / np.asarray(base.residual.out_scale[:3])
    u = _travel_inputs(arrays)
    x = np.column_stack([u / np.asarray(base.residual.in_scale), np.ones(len(u))])
    coef = np.linalg.lstsq(x, target, rcond=None)[0]  # (7, 3)
    start = {k: np.asarray(getattr(base.residual, k)) for k in TRAINED}
    linear, bias = start["linear_weight"].copy(), start["out_bias"].copy()
    linear[:3], bias[:3] = coef[:-1].T, coef[-1]
    return {**start, "linear_weight": linear, "out_bias": bias}


def fit_learned(
    params: ppjax.BallParams,
    bounces: Bounces,
    *,
    prior: ppjax.BallParams | None = None,
    folds: int = FOLDS,
    decays=DECAYS,
    steps: int = STEPS,
    force: bool = False,
) -> tuple[ppjax.BallParams, ResidualFit]:
    """The learned rebound fitted to `bounces` on top of `params`' physical rebound (see the module docstring).
    `prior`: another rebound the bounces measured (the coefficients refitted to them one by one), whose
    difference from `params`' the network starts from and decays to (`_linear_start`); default none (an
    unfitted network, the physical rebound).

    **Returns:** the params to keep (`rebound="learned"` with the fitted network, or `params` unchanged where
    the network does not predict better held out; with `force`, the fitted network always) and the
    `ResidualFit`."""
    with enable_x64(True):
        physical = params.astype(jnp.float64)
        residual = ppjax.ReboundResidual(in_scale=_in_scale(bounces))
        residual = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), residual)
        base = dataclasses.replace(physical, rebound="learned", residual=residual)
        unfitted = {k: np.asarray(getattr(residual, k)) for k in TRAINED}
        start = (
            unfitted if prior is None else _linear_start(base, physical, prior.astype(jnp.float64), bounces)
        )
        arrays = bounces.arrays()
        explained = explained_covariance(physical, arrays)
        m = len(bounces)
        fold_of = np.random.default_rng(SEED).permutation(m) % folds
        train = np.stack([fold_of != k for k in range(folds)]).astype(np.float64)  # (K, M)
        held = ~train.astype(bool)  # row k scores fold k's bounces
        candidates = [(inputs, float(dc)) for inputs in INPUTS for dc in decays]
        stack = lambda rows: {k: jnp.asarray(np.stack([r[k] for r in rows])) for k in TRAINED}  # noqa: E731
        rows = lambda a, n: jnp.asarray(np.repeat(np.asarray(a)[None], n, axis=0))  # noqa: E731
        # Rows: every candidate on every fold, then the physical rebound (its model error alone) on every fold.
        n = len(candidates) * folds
        w = jnp.asarray(np.tile(train, (len(candidates), 1)))
        d = jnp.asarray(np.repeat([dc for _, dc in candidates], folds))
        mask = jnp.asarray(np.repeat([INPUTS[i] for i, _ in candidates], folds, axis=0))
        learned = _train(base, stack([start] * n), w, d, mask, arrays, explained, learn=True, steps=steps)
        mask0, st0 = rows(INPUTS["velocity"], folds), stack([unfitted] * folds)
        plain = _train(
            base,
            st0,
            jnp.asarray(train),
            jnp.zeros(folds),
            mask0,
            arrays,
            explained,
            learn=False,
            steps=steps,
        )
        plain = {**st0, "log_q": plain["log_q"]}
        nll_l, r_l, s_l = (np.asarray(a) for a in _score(base, learned, mask, arrays, explained))
        nll_p, r_p, s_p = (np.asarray(a) for a in _score(base, plain, mask0, arrays, explained))

        def out_of_fold(a, row0=0):  # (rows, M, ...) -> (M, ...): each bounce scored by the fit without it
            return np.sum(a[row0 : row0 + folds] * held.reshape(folds, m, *([1] * (a.ndim - 2))), axis=0)

        oof_p = out_of_fold(nll_p)
        by_candidate = {c: out_of_fold(nll_l, i * folds) for i, c in enumerate(candidates)}
        best = min(candidates, key=lambda c: float(np.mean(by_candidate[c])))
        i_best = candidates.index(best)
        diff = by_candidate[best] - oof_p
        se = float(np.std(diff, ddof=1) / math.sqrt(m)) if m > 1 else math.inf
        kept = bool(np.mean(diff) < -se)
        r_best, r_plain = out_of_fold(r_l, i_best * folds), out_of_fold(r_p)
        s_best, s_plain = out_of_fold(s_l, i_best * folds), out_of_fold(s_p)
        chosen = rows(INPUTS[best[0]], 1)
        final = _train(
            base,
            stack([start]),
            jnp.ones((1, m)),
            jnp.asarray([best[1]]),
            chosen,
            arrays,
            explained,
            learn=True,
            steps=steps,
        )
        fitted = _with_weights(base, {k: v[0] for k, v in final.items() if k != "log_q"}, chosen[0])
        # The filter adds its rebound noise to the covariance its own Jacobian carries through the bounce.
        levels_learned, levels_physical = _levels(r_best, s_best), _levels(r_plain, s_plain)
        out = fitted.astype(params.k_d.dtype) if kept or force else params
    rms = lambda r: tuple(float(v) for v in np.sqrt(np.mean(r**2, axis=0)))  # noqa: E731
    fit = ResidualFit(
        kept,
        best[0],
        best[1],
        float(np.mean(oof_p)),
        {f"{i}, decay {dc:g}": float(np.mean(v)) for (i, dc), v in by_candidate.items()},
        se,
        rms(r_plain),
        rms(r_best),
        levels_learned if kept else levels_physical,
        levels_physical,
        levels_learned,
        m,
        folds,
    )
    return out, fit


__all__ = ["ResidualFit", "fit_learned"]
