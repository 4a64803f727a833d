"""The fusion's memory chosen on the fitting trajectories: the `FilterConfig.fusion_forget` and `fusion_lag` whose
fused hitting point predicts best, compared with the per-capture prediction it fuses.

Eq. 15 averages the successive predictions `H_k`. That helps where they scatter around one value, and hurts
where they drift: on recorded data `H_k` moves like a random walk (model error, not noise), and any memory of
the older, worse predictions makes the fused point lag behind. Which case a setup is in is a property of its
data, so the calibration measures it: each candidate memory tracks the fitting trajectories once, and per lead
bin (0.05 to 0.4 s, `ppjax evaluate`'s bins) the median error of the fused point is divided by the median error
of the unfiltered `H_k` on the same captures. The score of a candidate is

    mean_b log r_b + LOSS_WEIGHT * mean_b max(log r_b, 0)

so a gain at one lead does not buy a loss at another. A candidate can win only where the data supports it:
resampling the fitting trajectories (`RESAMPLES` bootstrap draws, paired across the candidates), it must score
below the starting memory in at least `CONFIDENCE` of the draws. Of the candidates that do, the lowest score
wins (ties: the earlier candidate, the starting file's own settings first); where none does, the starting
memory stays (`supported_choice`). On a dozen trajectories the per-lead medians move by several percent from
one draw to the next, and a choice made on that noise would make held-out prediction worse. A large `fusion_lag` makes the fused point follow `H_k` (ratio 1 at
every lead): the candidates always hold a memory that cannot lose much.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

import ppjax

from ._evaluate import capture_errors

LEAD_MIN, LEAD_MAX = 0.05, 0.4  # [s]: the bins the score averages
LOSS_WEIGHT = 2.0  # how much more a loss against H_k counts than a gain
# (fusion_forget, fusion_lag): the paper's filter, fading memories, lag-driven memories.
CANDIDATES = ((1.0, 0.0), (0.9, 0.0), (0.7, 0.0), (0.9, 1.0), (0.9, 3.0), (0.9, 10.0))
FUSION = ("fit", "keep")
RESAMPLES = 200  # bootstrap draws of the fitting trajectories
CONFIDENCE = 0.9  # the fraction of draws in which the winner must beat the starting memory


@dataclasses.dataclass(frozen=True)
class FusionChoice:
    """The fusion settings tried on the fitting trajectories and the one chosen (see the module docstring)."""

    candidates: tuple  # ((forget, lag), ...); the first is the starting file's
    lead_times: tuple  # bin centres [s] of the score
    ratios: tuple  # per candidate, per bin: median fused error / median unfiltered error (NaN: no capture)
    scores: tuple  # per candidate
    chosen: int  # index into candidates
    n_trajectories: int
    best: int = 0  # the lowest score's candidate
    supports: tuple = ()  # per candidate, the fraction of bootstrap draws in which it beats the starting
    # memory, where it was computed (NaN elsewhere)

    @property
    def support(self) -> float:
        """The fraction of bootstrap draws in which `best` beats the starting memory (NaN: not computed)."""
        return self.supports[self.best] if self.supports else math.nan

    @property
    def forget(self) -> float:
        return float(self.candidates[self.chosen][0])

    @property
    def lag(self) -> float:
        return float(self.candidates[self.chosen][1])

    def lines(self) -> list[str]:
        leads = "  ".join(f"{c:5.2f}" for c in self.lead_times)
        out = [
            f"fusion memory on the {self.n_trajectories} fitting trajectories: median fused / unfiltered "
            "hitting-point error",
            f"  forget   lag   lead [s] {leads}   score",
        ]
        for i, ((f, k), r, s) in enumerate(zip(self.candidates, self.ratios, self.scores)):
            mark = "  <- chosen" if i == self.chosen else ""
            cells = "  ".join("  nan" if not math.isfinite(x) else f"{x:5.3f}" for x in r)
            out.append(f"  {f:6.3g} {k:5.3g}            {cells}  {s:+.4f}{mark}")
        if self.best != self.chosen:
            kept = (
                "nor does any other, and the starting memory is kept"
                if not self.chosen
                else f"({self.forget:g}, {self.lag:g}) beats it in {self.supports[self.chosen]:.0%} and is chosen"
            )
            out.append(
                f"  the best ({self.candidates[self.best][0]:g}, {self.candidates[self.best][1]:g}) beats the "
                f"starting memory in only {self.support:.0%} of {RESAMPLES} resamples of the trajectories (needs "
                f"{CONFIDENCE:.0%}): {kept}"
            )
        if not any(math.isfinite(s) for s in self.scores):
            out.append(
                "  nothing could be scored (no fitting trajectory's captures reach past the plane): the starting "
                "memory is kept"
            )
        return out

    def to_json(self) -> dict:
        clean = lambda x: x if math.isfinite(x) else None  # noqa: E731
        return {
            "candidates": [list(c) for c in self.candidates],
            "lead_times": list(self.lead_times),
            "ratios": [[clean(x) for x in r] for r in self.ratios],
            "scores": [clean(s) for s in self.scores],
            "chosen": self.chosen,
            "fusion_forget": self.forget,
            "fusion_lag": self.lag,
            "n_trajectories": self.n_trajectories,
            "best": self.best,
            "support": clean(self.support),
            "supports": [clean(x) for x in self.supports],
        }


def _centres() -> tuple[float, ...]:
    return tuple(float(c) for c in ppjax.LEAD_TIMES if LEAD_MIN - 1e-9 <= c <= LEAD_MAX + 1e-9)


def _ratios(lead, fused, raw) -> tuple[float, ...]:
    """Per lead bin: the median fused error over the median unfiltered error (NaN: no capture)."""
    out = []
    for c in _centres():
        ok = np.isfinite(lead) & (np.abs(lead - c) <= ppjax.LEAD_WIDTH / 2) & (raw > 0)
        out.append(float(np.median(fused[ok]) / np.median(raw[ok])) if ok.any() else math.nan)
    return tuple(out)


def _support(errors, best: int, seed: int = 0) -> float:
    """The fraction of bootstrap draws of the trajectories (rows) in which candidate `best` scores below the
    starting memory (candidate 0); `errors` holds each candidate's `(lead, fused, raw)` of shape (N, T)."""
    n = errors[0][0].shape[0]
    rows = np.random.default_rng(seed).integers(0, n, (RESAMPLES, n))
    wins = [
        fusion_score(_ratios(*(a[r] for a in errors[best])))
        < fusion_score(_ratios(*(a[r] for a in errors[0])))
        for r in rows
    ]
    return float(np.mean(wins))


def candidate_ratios(lead, err, err0) -> tuple[float, ...]:
    """Per lead bin: a candidate's median error `err` over the first candidate's `err0`, on the captures both
    score (NaN: no capture). For choices scored by the per-capture prediction `H_k` (`_kick`, `_sidespin`)."""
    out = []
    for c in _centres():
        ok = (
            np.isfinite(lead)
            & (np.abs(lead - c) <= ppjax.LEAD_WIDTH / 2)
            & np.isfinite(err)
            & np.isfinite(err0)
            & (err0 > 0)
        )
        out.append(float(np.median(err[ok]) / np.median(err0[ok])) if ok.any() else math.nan)
    return tuple(out)


def candidate_support(lead, errors, best: int, seed: int = 0) -> float:
    """The fraction of bootstrap draws of the trajectories (rows of `lead` and of each of `errors`) in which
    candidate `best`'s `candidate_ratios` against candidate 0 score below 0."""
    n = lead.shape[0]
    rows = np.random.default_rng(seed).integers(0, n, (RESAMPLES, n))
    return float(
        np.mean([fusion_score(candidate_ratios(lead[r], errors[best][r], errors[0][r])) < 0 for r in rows])
    )


def supported_choice(scores, support_of) -> tuple[int, int, tuple[float, ...]]:
    """`(best, chosen, supports)` of candidates scored `scores`, the first being the start that the others
    must beat: `best` scores lowest (ties: the earlier); `chosen` is, of the candidates scoring below the start
    whose bootstrap support `support_of(i)` (the fraction of draws in which `i` beats the start) is at least
    `CONFIDENCE`, the lowest-scoring one (0, the start, where none is); `supports` holds each candidate's
    support where it was computed, in order of score until one passes (NaN elsewhere).

    Testing only `best` against the bar would keep the start where the lowest score is a large but noisy
    gain and another candidate (a smaller step from the start, say) gives a steadier one."""
    n = len(scores)
    best = min(range(n), key=lambda i: (scores[i], i))
    supports = [math.nan] * n
    for i in sorted(range(1, n), key=lambda i: (scores[i], i)):
        if not scores[i] < scores[0]:
            break
        supports[i] = support_of(i)
        if supports[i] >= CONFIDENCE:
            return best, i, tuple(supports)
    return best, 0, tuple(supports)


def fusion_score(ratios) -> float:
    """The module docstring's score of one candidate's per-bin ratios (NaN bins left out; inf: none)."""
    logs = np.log([r for r in ratios if math.isfinite(r) and r > 0])
    if logs.size == 0:
        return math.inf
    return float(np.mean(logs) + LOSS_WEIGHT * np.mean(np.maximum(logs, 0.0)))


def choose_fusion(params, config, traj, plane=None, candidates=CANDIDATES):
    """The fusion memory that predicts best on `traj` (see the module docstring).

    **Arguments:** `params` (`BallParams`) and `config` (`FilterConfig`) of the fitted model, `traj` the
    fitting trajectories, `plane` as for `ppjax evaluate` (None: the set's own, else the rule), `candidates`
    `(fusion_forget, fusion_lag)` pairs tried after the config's own.

    **Returns:** `(config, FusionChoice)`: `config` with the chosen `fusion_forget` and `fusion_lag`.
    """
    own = (float(config.fusion_forget), float(config.fusion_lag))
    tried = (own,) + tuple(c for c in candidates if not np.allclose(c, own))
    errors = [
        capture_errors(
            params,
            dataclasses.replace(config, fusion_forget=f, fusion_lag=k),
            traj,
            plane,
            methods=("fused", "unfiltered"),
        )
        for f, k in tried
    ]
    ratios = tuple(_ratios(*e) for e in errors)
    scores = tuple(fusion_score(r) for r in ratios)
    best, chosen, supports = supported_choice(scores, lambda i: _support(errors, i))
    forget, lag = tried[chosen]
    choice = FusionChoice(tried, _centres(), ratios, scores, chosen, len(traj), best, supports)
    return dataclasses.replace(config, fusion_forget=forget, fusion_lag=lag), choice
