"""Part A alone over a batch: `ekf`, the filtered states and covariances at every capture.

The same per-capture step as `track` (`batch._run_batch`, without the hitting point); the filter's math is in
`_model.kalman`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax.typing import ArrayLike
from jaxtyping import Array, Bool, Float, Int

from .._model.config import FilterConfig
from .._model.model import Model, resolve_model
from .._model.params import BallParams
from .batch import _core_args, _run_batch
from .boundary import Batch, prepare, validate_model
from .carry import OK, TOO_SHORT, Step


class EKFResult(NamedTuple):
    """`ekf`'s output."""

    state: Float[Array, "N T 6"]
    cov: Float[Array, "N T 6 6"]
    spin: Float[Array, "N T 3"]
    filtered: Bool[Array, "N T"]
    accepted: Bool[Array, "N T"]
    loglik: Float[Array, " N"]  # sum of the innovations' log-likelihoods
    status: Int[Array, " N"]


def ekf(
    model: Model | BallParams,
    t: ArrayLike,  # (N, T) capture times [s]
    pos: ArrayLike,  # (N, T, 3) captured positions [m]
    mask: ArrayLike | None = None,  # (N, T) bool
    *,
    config: FilterConfig | None = None,
    spin: ArrayLike | None = None,  # (3,) or (N, 3) [rad/s]
) -> EKFResult:
    """Part A alone over a batch: filtered states and covariances at every capture (spin as in `config`).

    Arguments as for `track`, without the plane; `prepare` then `ekf_prepared`, as `track` is (differentiable
    with respect to `params`, `config`'s noise levels and `pos`). `status` is `"ok"` once the filter started,
    `"too_short"` otherwise.
    """
    params, config = resolve_model(model, config)
    validate_model(params, config)
    return ekf_prepared(params, prepare(t, pos, mask, spin=spin), config=config)


def ekf_prepared(model: Model | BallParams, batch: Batch, *, config: FilterConfig | None = None) -> EKFResult:
    """`ekf`'s computation on a prepared batch (`prepare`): the pure core, as `track_prepared` is for `track`."""
    params, config = resolve_model(model, config)
    out, status, _ = _run_batch(*_core_args(params, config, batch), False)
    return _ekf_result(out, status)


def _ekf_result(out: Step, status) -> EKFResult:
    return EKFResult(
        state=out.state,
        cov=out.state_cov,
        spin=out.spin,
        filtered=out.filtered,
        accepted=out.accepted,
        loglik=out.loglik.sum(axis=1),
        status=jnp.where(status == TOO_SHORT, TOO_SHORT, OK),
    )
