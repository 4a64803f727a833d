"""The fusion's memory chosen on the fitting trajectories: the `FilterConfig.fusion_forget` and `fusion_lag`
whose fused hitting point predicts best, compared with the per-capture prediction it fuses.

Eq. 15 averages the successive predictions `H_k`. That helps where they scatter around one value, and hurts
where they drift: on recorded data `H_k` moves like a random walk (model error, not noise), and any memory of
the older, worse predictions makes the fused point lag behind. Which case a setup is in is a property of its
data, so the calibration measures it: a `_tuner.Tuner` whose candidates (the starting file's memory first) are
scored by the fused point's median error over the unfiltered `H_k`'s on the same captures, guarded by the
bootstrap. A large `fusion_lag` makes the fused point follow `H_k` (ratio 1 at every lead): the candidates
always hold a memory that cannot lose much.
"""

from __future__ import annotations

import numpy as np

from ._tuner import Choice, Tuner

# (fusion_forget, fusion_lag): the paper's filter, fading memories, lag-driven memories.
CANDIDATES = ((1.0, 0.0), (0.9, 0.0), (0.7, 0.0), (0.9, 1.0), (0.9, 3.0), (0.9, 10.0))
FUSION = ("fit", "keep")


def choose_fusion(params, config, traj, plane=None, candidates=CANDIDATES) -> Choice:
    """The fusion memory that predicts best on `traj` (see the module docstring).

    **Arguments:** `params` (`BallParams`) and `config` (`FilterConfig`) of the fitted model, `traj` the
    fitting trajectories, `plane` as for `ppjax evaluate` (None: the set's own, else the rule), `candidates`
    `(fusion_forget, fusion_lag)` pairs tried after the config's own.
    """
    own = (float(config.fusion_forget), float(config.fusion_lag))
    tried = (own,) + tuple(c for c in candidates if not np.allclose(c, own))
    fields = tuple({"fusion_forget": f, "fusion_lag": k} for f, k in tried)
    labels = tuple(f"forget {f:g}, lag {k:g}" for f, k in tried)
    tuner = Tuner("fusion", "fusion memory", fields, labels, reference="unfiltered")
    return tuner.choose(params, config, traj, plane)
