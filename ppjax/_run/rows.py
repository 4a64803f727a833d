"""Row padding: one way to bring a batch's leading (trajectory) axis to a fixed size."""

from __future__ import annotations

import numpy as np


def pad_rows(a, rows: int, fill=None, xp=np):
    """`a` padded along axis 0 to `rows` rows: `fill`, or copies of the last row for `fill=None` (a row that
    passes every check, for inputs whose padding results are dropped). `xp`: `numpy` on the host, `jax.numpy`
    inside a traced function."""
    extra = rows - a.shape[0]
    if extra == 0:
        return a
    if fill is None:
        pad = xp.broadcast_to(a[-1:], (extra, *a.shape[1:]))
    else:
        pad = xp.full((extra, *a.shape[1:]), fill, a.dtype)
    return xp.concatenate([a, pad], axis=0)
