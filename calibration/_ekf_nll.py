"""The EKF innovation log-likelihood per trajectory, differentiable, with a work-around for a NaN gradient.

`ppjax.ekf(...).loglik` is the quantity. Its gradient with respect to the coefficients is NaN in the core as
it stands: `ppjax._track._capture_step` evaluates `ppjax._ekf.initial_state` at every capture, also while the
buffer of the first `n_init` captures is not full, when its design matrix is singular (buffered times all 0 at
the first capture); `info_inv = adjugate / det` is then inf/NaN, and although `jnp.where(start, x0, x)`
discards the value, reverse mode multiplies the zero cotangent by it: 0 * NaN = NaN (the "double where" rule).
The loss values are right; only the gradient breaks.

Work-around (values unchanged): while tracing the likelihood, `initial_state` is given regular placeholder
times where the buffered ones are not strictly increasing, which is exactly where the caller discards its
result. The batch function is traced through `_run_batch.__wrapped__`, so the core's own jit cache (possibly
traced unpatched by another caller with the same shapes) is not reused. Once the core guards the determinant,
this module can go.
"""

from __future__ import annotations

import contextlib

import jax.numpy as jnp

from ppjax import _track


def _regular_initial_state(original):
    def initial_state(config, params, times, points, spin, spin_cov):
        tau = times - times[-1]
        n = times.shape[0]
        regular = jnp.all(tau[:-1] < 0)
        placeholder = times[-1] - 0.01 * jnp.arange(n - 1, -1, -1, dtype=times.dtype)
        return original(config, params, jnp.where(regular, times, placeholder), points, spin, spin_cov)

    return initial_state


@contextlib.contextmanager
def _guarded_initial_state():
    original = _track.initial_state
    _track.initial_state = _regular_initial_state(original)
    try:
        yield
    finally:
        _track.initial_state = original


def ekf_loglik(params, config, t, pos, mask, spin):
    """(N,) `ppjax.ekf(params, t, pos, mask, config=config, spin=spin).loglik`, with a finite gradient."""
    params, config, t_rel, pos, mask, plane, spin, _ = _track._prepare(
        params, config, t, pos, mask, None, spin
    )
    with _guarded_initial_state():
        out, _, _ = _track._run_batch.__wrapped__(config, params, plane, spin, t_rel, pos, mask, False)
    return out.loglik.sum(axis=1)
