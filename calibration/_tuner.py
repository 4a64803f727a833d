"""One way to choose a setting of the model file on the fitting trajectories, and one record of the choice.

Some settings are properties of a setup's data rather than of physics: the sidespin prior's scale and
whether the spin modes are used (`_sidespin`, `_spin_prior`). Each is chosen by a `Tuner`: its candidates
(the fields each sets, the start first) track the fitting trajectories once, and per lead bin (0.05 to 0.4 s,
`ppjax evaluate`'s bins) the median error of a candidate's per-capture prediction `H_k` is divided by the
start's on the same captures. A candidate's score of these ratios `r_b` is

    mean_b log r_b + LOSS_WEIGHT * mean_b max(log r_b, 0)

so a gain at one lead does not buy a loss at another. The guard: a candidate can win only where, resampling
the fitting trajectories (`RESAMPLES` bootstrap draws, paired across the candidates), it scores below the start
in at least `CONFIDENCE` of the draws. Of those that do, the lowest score wins (ties: the earlier); where none
does, the start stays (`guarded_choice`). On a dozen trajectories the per-lead medians move by several percent
from one draw to the next, and a choice made on that noise would make held-out prediction worse.

Every step of the calibration that chooses a setting, guarded or not (the hit covariance by its NEES,
`_consistency`; the noise levels by the likelihood, `_noise`; the file written by the held-out check,
`_validate`), reports it as one `Choice`.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

import ppjax

from ._evaluate import capture_errors

LEAD_MIN, LEAD_MAX = 0.05, 0.4  # [s]: the bins the score averages
LOSS_WEIGHT = 2.0  # how much more a loss against the reference counts than a gain
RESAMPLES = 200  # bootstrap draws of the fitting trajectories
CONFIDENCE = 0.9  # the fraction of draws in which the winner must beat the start


def lead_centres() -> tuple[float, ...]:
    """The centres [s] of the lead bins the score averages."""
    return tuple(float(c) for c in ppjax.LEAD_TIMES if LEAD_MIN - 1e-9 <= c <= LEAD_MAX + 1e-9)


def ratios(lead, err, ref) -> tuple[float, ...]:
    """Per lead bin: the median error `err` over the median reference error `ref`, on the captures both score
    (NaN: no capture). All of shape (N, T)."""
    scored = np.isfinite(lead) & np.isfinite(err) & np.isfinite(ref) & (ref > 0)
    out = []
    for c in lead_centres():
        ok = scored & (np.abs(lead - c) <= ppjax.LEAD_WIDTH / 2)
        out.append(float(np.median(err[ok]) / np.median(ref[ok])) if ok.any() else math.nan)
    return tuple(out)


def score(bin_ratios) -> float:
    """The module docstring's score of one candidate's per-bin ratios (NaN bins left out; inf: none)."""
    logs = np.log([r for r in bin_ratios if math.isfinite(r) and r > 0])
    if logs.size == 0:
        return math.inf
    return float(np.mean(logs) + LOSS_WEIGHT * np.mean(np.maximum(logs, 0.0)))


def support(runs, i: int, seed: int = 0) -> float:
    """The fraction of bootstrap draws of the trajectories (rows) in which candidate `i` scores below the start
    (candidate 0); `runs` holds each candidate's `(lead, err, ref)` of shape (N, T)."""
    n = runs[0][0].shape[0]
    rows = np.random.default_rng(seed).integers(0, n, (RESAMPLES, n))
    drawn = lambda k, r: score(ratios(*(a[r] for a in runs[k])))  # noqa: E731
    return float(np.mean([drawn(i, r) < drawn(0, r) for r in rows]))


def guarded_choice(scores, support_of, confidence: float = CONFIDENCE) -> tuple[int, int, tuple[float, ...]]:
    """`(best, chosen, supports)` of candidates scored `scores`, the first being the start that the others
    must beat: `best` scores lowest (ties: the earlier); `chosen` is, of the candidates scoring below the start
    whose bootstrap support `support_of(i)` (the fraction of draws in which `i` beats the start) is at least
    `confidence`, the lowest-scoring one (0, the start, where none is); `supports` holds each candidate's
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
        if supports[i] >= confidence:
            return best, i, tuple(supports)
    return best, 0, tuple(supports)


def with_fields(params, config, fields: dict):
    """`(params, config)` with `fields` set, each on the one of the two (`BallParams`, `FilterConfig`) that has
    it."""
    own = {f.name for f in dataclasses.fields(params)}
    return (
        dataclasses.replace(params, **{k: v for k, v in fields.items() if k in own}),
        dataclasses.replace(config, **{k: v for k, v in fields.items() if k not in own}),
    )


MEASURE = "per lead, median H_k error over the start's"


def _json_value(value):
    """A candidate's field for the report: an array, a name, or a learned rebound's arrays."""
    from ppjax._model.residual import ReboundResidual, residual_to_dict

    if isinstance(value, ReboundResidual):
        return residual_to_dict(value)
    return value if value is None or isinstance(value, str) else np.asarray(value)


@dataclasses.dataclass(frozen=True)
class Tuner:
    """A setting to choose by the hitting error of the fitting trajectories, guarded (the module docstring):
    what the report calls it, the `candidates` (per candidate the fields it sets, `BallParams` or
    `FilterConfig` field -> value; the start first) and their `labels`."""

    name: str
    title: str
    candidates: tuple
    labels: tuple
    # The bar of the guard. A setting whose gain was shown on held-out data before (the learned rebound, on
    # the held-out bounces) needs only to score lower here than the start in most draws.
    confidence: float = CONFIDENCE

    def choose(self, params, config, traj, plane=None) -> Choice:
        """Track `traj` with each candidate (`plane` as for `ppjax evaluate`) and choose (the module
        docstring)."""
        runs = [
            capture_errors(*with_fields(params, config, c), traj, plane, methods=("unfiltered",))
            for c in self.candidates
        ]
        runs = [(runs[0][0], run[1], runs[0][1]) for run in runs]  # (lead, H_k error, the start's)
        table = tuple(ratios(*run) for run in runs)
        scores = tuple(score(r) for r in table)
        best, chosen, supports = guarded_choice(scores, lambda i: support(runs, i), self.confidence)
        head = (self.name, self.title, self.candidates, self.labels, scores, best, chosen, len(runs[0][0]))
        return Choice(*head, MEASURE, lead_times=lead_centres(), ratios=table, supports=supports)

    @classmethod
    def scaled(cls, field: str, title: str, config, scales) -> Tuner:
        """The `FilterConfig` leaf `field` at `config`'s own value times `scales` (the first, 1: the start),
        labelled by value."""
        start = jnp.asarray(getattr(config, field))
        values = [float(start) * s for s in scales]
        candidates = tuple({field: jnp.asarray(v, start.dtype)} for v in values)
        return cls(field, title, candidates, tuple(f"{v:g}" for v in values))


@dataclasses.dataclass(frozen=True)
class Choice:
    """A setting chosen on the fitting data: the candidates (per candidate the fields it sets; the start
    first) and their labels, each one's score (`measure`, lower is better), the lowest score's `best`, the
    index `chosen`, `n` (of `unit`) scored; where scored by lead, the bins' centres [s] and each candidate's
    per-bin ratios; where guarded, each candidate's bootstrap `supports` (NaN where not computed); a `note`
    on why the start was kept."""

    name: str
    title: str
    candidates: tuple
    labels: tuple
    scores: tuple
    best: int
    chosen: int
    n: int
    measure: str
    unit: str = "fitting trajectories"
    lead_times: tuple = ()
    ratios: tuple = ()
    supports: tuple = ()
    note: str = ""

    @property
    def fields(self) -> dict:
        """The chosen candidate's fields."""
        return self.candidates[self.chosen]

    @property
    def support(self) -> float:
        """The fraction of bootstrap draws in which `best` beats the start (NaN: not computed)."""
        return self.supports[self.best] if self.supports else math.nan

    def apply(self, params, config):
        """`(params, config)` with the chosen candidate's fields (`with_fields`)."""
        return with_fields(params, config, self.fields)

    def verdict(self) -> str:
        start, best, label = self.labels[0], self.labels[self.best], self.labels[self.chosen]
        if not any(math.isfinite(s) for s in self.scores):
            return f"nothing could be scored (no capture before a crossing of the plane): {label} kept"
        if self.chosen:
            text = f"chosen {label}"
            if self.supports:
                text += f" (beats {start} in {self.supports[self.chosen]:.0%} of {RESAMPLES} draws)"
            if self.best != self.chosen:
                text += (
                    f"; {best} scores lower but beats it in only {self.support:.0%} (needs {CONFIDENCE:.0%})"
                )
            return text
        if self.best:
            return (
                f"{start} kept: none beats it in {CONFIDENCE:.0%} of {RESAMPLES} draws ({best} scores lowest "
                f"and beats it in {self.support:.0%})"
            )
        return f"{start} kept ({self.note or 'it scores lowest'})"

    def lines(self) -> list[str]:
        width = max(len(s) for s in self.labels + (("lead [s]",) if self.lead_times else ()))
        out = [f"{self.title} on {self.n} {self.unit} (score: {self.measure}): {self.verdict()}"]
        if self.lead_times:
            leads = "  ".join(f"{c:5.2f}" for c in self.lead_times)
            out.append(f"  {'lead [s]':>{width}}  {leads}   score")
        for i, (label, s) in enumerate(zip(self.labels, self.scores)):
            row = self.ratios[i] if self.ratios else ()
            cells = "".join("    nan" if not math.isfinite(x) else f"  {x:5.3f}" for x in row)
            mark = "  <- chosen" if i == self.chosen else ""
            out.append(f"  {label:>{width}}{cells}   {s:+.4f}{mark}")
        return out

    def to_json(self) -> dict:
        arrays = lambda fields: {k: _json_value(v) for k, v in fields.items()}  # noqa: E731
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "candidates"}
        out.update(
            candidates=[arrays(c) for c in self.candidates], support=self.support, **arrays(self.fields)
        )
        return ppjax.json_ready(out)
