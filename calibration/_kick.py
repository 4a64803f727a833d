"""The speed rebound's sidespin kick (`BallParams.a_side`) chosen by the hitting error it gives.

The bounce fit (`_bounces`) measures the kick against the filter's sidespin at the last capture before each
bounce. A prediction made a tenth of a second or more before the bounce rests on an earlier spin estimate, and
what moves its hitting point across the plane is the kick times that estimate. On the recorded player shots
the bounce fit's kick is smaller than the one whose predictions made before the bounce land nearest
(benchmarks/results/real_data.md, *The sidespin kick varied by hand*). So the kick is then chosen like the
fusion memory (`_fusion`): each candidate, the bounce fit's kick times one of `FACTORS`, tracks the fitting
trajectories once with the fitted file's filter settings, and per lead bin (0.05 to 0.4 s) the median error of
the per-capture prediction `H_k` (the rebound model's own prediction; the fusion's memory is chosen after it)
is divided by the bounce fit kick's on the same captures; the score is `_fusion.fusion_score` of these ratios
(a gain at one lead does not buy a loss at another). A candidate can win only where `CONFIDENCE` of the
bootstrap draws of the fitting trajectories (`_fusion.RESAMPLES`, paired across the candidates) score it below
the bounce fit's kick; of those that do, the lowest score wins, and where none does the bounce fit's kick
stays (`_fusion.supported_choice`). The candidates keep the bounce fit's sign, and a kick the bounces do not
show (within `SIGNIFICANCE` standard errors of 0) is not scaled up here.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from ._evaluate import capture_errors
from ._fusion import CONFIDENCE, _centres, candidate_ratios, candidate_support, fusion_score, supported_choice

# The candidate kicks, times the bounce fit's (the first: the bounce fit's own).
FACTORS = (1.0, 1.5, 2.0, 3.0, 4.0)
SIGNIFICANCE = 2.0  # the bounce fit's kick over its standard error, below which it is not scaled
KICK = ("auto", "off")  # `fit(kick=...)`: choose the kick by the hitting error, or keep the bounce fit's


@dataclasses.dataclass(frozen=True)
class KickChoice:
    """The kicks tried (`candidates` [m], the bounce fit's first), each one's per-lead ratios to the bounce
    fit's and score, the lowest score's `best`, the index `chosen`, the number of fitting trajectories and
    each candidate's bootstrap `supports` (NaN where not computed)."""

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
        """The fraction of bootstrap draws in which `best` beats the bounce fit's kick (NaN where the bounce
        fit's kick scores lowest)."""
        return self.supports[self.best]

    @property
    def value(self) -> float:
        return self.candidates[self.chosen]

    def lines(self) -> list[str]:
        tried = ", ".join(f"{1e3 * c:.3g} mm: {s:+.3f}" for c, s in zip(self.candidates, self.scores))
        if self.chosen:
            verdict = (
                f"chosen {1e3 * self.value:.3g} mm (beats the bounce fit's in {self.supports[self.chosen]:.0%} "
                "of draws)"
            )
            if self.best != self.chosen:
                verdict += (
                    f"; {1e3 * self.candidates[self.best]:.3g} mm scores lower but beats it in only "
                    f"{self.support:.0%} (needs {CONFIDENCE:.0%})"
                )
        elif self.best:
            verdict = (
                f"the bounce fit's {1e3 * self.value:.3g} mm kept: no kick beats it in {CONFIDENCE:.0%} of draws "
                f"({1e3 * self.candidates[self.best]:.3g} mm scores lowest and beats it in {self.support:.0%})"
            )
        else:
            verdict = f"the bounce fit's {1e3 * self.value:.3g} mm kept (it scores lowest)"
        return [
            f"sidespin kick a_side by the hitting error on {self.n_trajectories} fitting trajectories (score, "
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
            "a_side": self.value,
            "n_trajectories": self.n_trajectories,
        }


def choose_kick(params, config, traj, plane=None, sigma: float = 0.0, factors=FACTORS):
    """`(params, KickChoice)`: `params` with the kick that predicts best on the fitting trajectories `traj`
    (see the module docstring), tracked with `config`; `(params, None)` where the model has no kick
    (`rebound != "speed"`) or the bounce fit's, `params.a_side` with its standard error `sigma` [m], is
    within `SIGNIFICANCE` sigma of 0 (or is 0)."""
    start = float(params.a_side)
    if params.rebound != "speed" or start == 0.0 or abs(start) < SIGNIFICANCE * sigma:
        return params, None
    candidates = tuple(start * f for f in factors)
    tried = [dataclasses.replace(params, a_side=jnp.asarray(c, jnp.float64)) for c in candidates]
    runs = [capture_errors(p, config, traj, plane, methods=("unfiltered",)) for p in tried]
    lead = runs[0][0]
    errors = [e for _, e in runs]
    ratios = tuple(candidate_ratios(lead, e, errors[0]) for e in errors)
    scores = tuple(fusion_score(r) if i else 0.0 for i, r in enumerate(ratios))
    best, chosen, supports = supported_choice(scores, lambda i: candidate_support(lead, errors, i))
    choice = KickChoice(candidates, _centres(), ratios, scores, best, chosen, lead.shape[0], supports)
    return tried[chosen], choice
