"""The per-capture step that `track`, `ekf`, the `Tracker` and the frozen predictor all run (the paper's
Fig. 2): one filter's, or a spin mixture's. So their numbers agree by construction."""

from __future__ import annotations

from .carry import _init_mode_carry, _spin_mixture
from .filter_step import _filter, _fuse_step, _outputs, _raw_hit, _reported_cov, _restart_and_start, _sanitise
from .mixture import _mixture_step


def _capture_step(config, params, plane, w0, with_hit, carry, capture, branch=False):
    """Process one capture `(t, z, present)`: predict, gate, update, spin, restarts, start, hitting point, fusion.

    `branch` (see `step_with_bounce`) skips the bounce's arithmetic with `lax.cond`s where no impact is
    possible: `True` for one trajectory (the `Tracker`), the vmapped axis's name for a batch (`_run_batch`). A
    spin mixture's carry (`_MixCarry`) runs `_mixture_step`."""
    if _spin_mixture(config):
        return _mixture_step(config, params, plane, w0, with_hit, carry, capture, branch)
    t, z, present = capture
    blank = _init_mode_carry(config, 0.0, w0, z.dtype)
    carry, sane = _sanitise(carry, blank)
    a = _filter(config, params, carry, sane, t, z, present, branch)
    s = _restart_and_start(config, params, carry, blank, a, t, z, w0, branch)
    raw = _raw_hit(config, params, plane, w0, a, s, with_hit, branch)
    if with_hit:
        fused_hit = _fuse_step(config, plane, carry, s.fresh, raw)
        reported = (
            _reported_cov(config, plane, raw[0], s.t_new, raw[1]),
            _reported_cov(config, plane, fused_hit[0], s.t_new, fused_hit[1]),
        )
    else:  # Part A alone (`ekf`): no hitting point, nothing to report
        fused_hit = (carry.h_bar, carry.c_bar, carry.fused, carry.h_prev)
        reported = (raw[1], carry.c_bar)
    return _outputs(carry, a, s, t, present, raw, fused_hit, reported)
