"""`branch_if`: skip work that a result does not need, for one ball or for a block of balls under `vmap`."""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool


def branch_if(branch: bool | str | tuple[str, ...], pred: Bool[Array, ""], needed, otherwise):
    """`needed()`, or `otherwise()` where `pred` is False: the caller makes sure that where `pred` is False its
    own results do not depend on which of the two ran. By `branch` (see `step_with_bounce`): `False` runs `needed` alone;
    `True` branches on `pred` (one trajectory); a vmapped axis's name (or a tuple of nested ones: a batch's rows
    and a spin mixture's modes) branches on `pred` for any ball of those axes (the reduced predicate is the same
    for every ball, so under vmap the cond stays a branch).

    Beyond the skipped work, a branch's result is a buffer: XLA's CPU backend does not fuse across it, where it
    would otherwise recompute a long chain of small operations inside each of its consumers.
    """
    if branch is False:
        return needed()
    if branch is not True:
        pred = lax.psum(pred.astype(jnp.int32), branch) > 0
    return lax.cond(pred, needed, otherwise)
