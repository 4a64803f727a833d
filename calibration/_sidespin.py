"""The sidespin prior that Part B predicts under (`FilterConfig.sidespin_prior_scale`), chosen by the hitting
error it gives.

Sidespin shows in a flight only through a small sideways curve, so before the bounce the filter's estimate of
it stays near its prior mean; a player's sidespins spread far more widely than the prior that keeps the filter
steady (`spin_prior_std`), and what the sidespin does at the bounce (the speed rebound's kick) and after it is
then underestimated: on the recorded player shots predictions 0.3 s ahead land nearer with a wider prior
(benchmarks/results/sidespin_prior.md). How much wider is a property of the data, so the
calibration chooses it like the fusion memory (`_fusion`): each candidate scale of `SCALES` (the first, 1:
the filter's own posterior) tracks the fitting trajectories once, and per lead bin (0.05 to 0.4 s) the median
error of the per-capture prediction `H_k` (the fusion's memory is chosen after it) is divided by the first
candidate's on the same captures; the score is `_fusion.fusion_score` of these ratios (a gain at one lead does
not buy a loss at another). A candidate can win only where `CONFIDENCE` of the bootstrap draws of the fitting
trajectories (`_fusion.RESAMPLES`, paired across the candidates) score it below the filter's own posterior; of those
that do, the lowest score wins, and where none does the scale stays 1 (`_fusion.supported_choice`). A fixed
spin (`spin_mode="fixed"`) has no prior to widen.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from ._evaluate import capture_errors
from ._fusion import CONFIDENCE, _centres, candidate_ratios, candidate_support, fusion_score, supported_choice

# The candidate widenings of the sidespin prior's variance (the first: none).
SCALES = (1.0, 3.0, 10.0, 30.0)
SIDESPIN = ("auto", "off")  # `calibrate(sidespin=...)`: choose the scale by the hitting error, or keep it


@dataclasses.dataclass(frozen=True)
class SidespinChoice:
    """The scales tried (`candidates`, 1 first), each one's per-lead ratios to the first's and score, the
    lowest score's `best`, the index `chosen`, the number of fitting trajectories and each candidate's
    bootstrap `supports` (NaN where not computed)."""

    candidates: tuple
    leads: tuple
    ratios: tuple
    scores: tuple
    best: int
    chosen: int
    n_trajectories: int
    supports: tuple

    @property
    def support(self) -> float:
        """The fraction of bootstrap draws in which `best` beats the filter's own posterior (NaN where that
        scores lowest)."""
        return self.supports[self.best]

    @property
    def value(self) -> float:
        return self.candidates[self.chosen]

    def lines(self) -> list[str]:
        tried = ", ".join(f"{c:g}: {s:+.3f}" for c, s in zip(self.candidates, self.scores))
        if self.chosen:
            verdict = f"chosen {self.value:g} (beats 1 in {self.supports[self.chosen]:.0%} of draws)"
            if self.best != self.chosen:
                verdict += (
                    f"; {self.candidates[self.best]:g} scores lower but beats 1 in only {self.support:.0%} "
                    f"(needs {CONFIDENCE:.0%})"
                )
        elif self.best:
            verdict = (
                f"1 kept: no scale beats it in {CONFIDENCE:.0%} of draws ({self.candidates[self.best]:g} scores "
                f"lowest and beats it in {self.support:.0%})"
            )
        else:
            verdict = "1 kept (it scores lowest)"
        return [
            f"sidespin prior scale by the hitting error on {self.n_trajectories} fitting trajectories (score, "
            f"lower is better): {tried}; {verdict}"
        ]

    def to_json(self) -> dict:
        clean = lambda x: x if math.isfinite(x) else None  # noqa: E731
        return {
            "candidates": list(self.candidates),
            "leads": list(self.leads),
            "ratios": [[clean(r) for r in row] for row in self.ratios],
            "scores": [clean(s) for s in self.scores],
            "best": self.best,
            "support": clean(self.support),
            "supports": [clean(x) for x in self.supports],
            "sidespin_prior_scale": self.value,
            "n_trajectories": self.n_trajectories,
        }


def choose_sidespin_scale(params, config, traj, plane=None, scales=SCALES):
    """`(config, SidespinChoice)`: `config` with the `sidespin_prior_scale` that predicts best on the fitting
    trajectories `traj` (see the module docstring); `(config, None)` for a fixed spin. The candidates are
    `config`'s own scale times `scales`."""
    if config.spin_mode == "fixed":
        return config, None
    start = float(config.sidespin_prior_scale)
    candidates = tuple(start * s for s in scales)
    tried = [dataclasses.replace(config, sidespin_prior_scale=jnp.asarray(c)) for c in candidates]
    runs = [capture_errors(params, c, traj, plane, methods=("unfiltered",)) for c in tried]
    lead = runs[0][0]
    errors = [e for _, e in runs]
    ratios = tuple(candidate_ratios(lead, e, errors[0]) for e in errors)
    scores = tuple(fusion_score(r) if i else 0.0 for i, r in enumerate(ratios))
    best, chosen, supports = supported_choice(scores, lambda i: candidate_support(lead, errors, i))
    choice = SidespinChoice(candidates, _centres(), ratios, scores, best, chosen, lead.shape[0], supports)
    return tried[chosen], choice
