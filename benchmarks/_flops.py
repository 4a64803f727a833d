"""Arithmetic per call of a JAX function, counted on its jaxpr (scans multiplied by their length).

`count(fn, *args)` walks the jaxpr of `fn(*args)`: a `dot_general` counts `2 M N K`, an elementwise arithmetic
primitive one flop per output element (transcendentals such as sqrt, exp, log one each); `scan` bodies are
counted `length` times, `while` bodies once (their trip count is unknown), both branches of a `cond` (the
larger). Selects, comparisons, copies and reshapes are counted apart, as `other` (data movement, not flops).
"""

from __future__ import annotations

import math
from collections import Counter

import jax
from jax.extend import core as jex_core

FLOP_PRIMS = set(
    "add sub mul div neg max min abs sqrt rsqrt exp log log1p expm1 pow integer_pow square tanh logistic "
    "sin cos atan2 sign reduce_sum reduce_max reduce_min cumsum add_any rem erf exp2 cbrt reciprocal".split()
)


def _size(aval) -> int:
    return math.prod(getattr(aval, "shape", ())) if hasattr(aval, "shape") else 1


def _subjaxprs(eqn):
    for v in eqn.params.values():
        if isinstance(v, jex_core.ClosedJaxpr):
            yield v.jaxpr
        elif isinstance(v, jex_core.Jaxpr):
            yield v
        elif isinstance(v, (tuple, list)):
            for u in v:
                if isinstance(u, jex_core.ClosedJaxpr):
                    yield u.jaxpr
                elif isinstance(u, jex_core.Jaxpr):
                    yield u


def _walk(jaxpr, counts: Counter, mult: int):
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "scan":
            _walk(eqn.params["jaxpr"].jaxpr, counts, mult * eqn.params["length"])
        elif name == "cond":
            best = None
            for br in eqn.params["branches"]:
                c = Counter()
                _walk(br.jaxpr, c, mult)
                if best is None or c["flops"] > best["flops"]:
                    best = c
            counts.update(best)
        elif name == "dot_general":
            (lc, _), _ = eqn.params["dimension_numbers"]
            k = math.prod(eqn.invars[0].aval.shape[d] for d in lc) if lc else 1
            counts["flops"] += mult * 2 * _size(eqn.outvars[0].aval) * k
        elif name in FLOP_PRIMS:
            if name.startswith("reduce_"):
                counts["flops"] += mult * _size(eqn.invars[0].aval)
            else:
                counts["flops"] += mult * sum(_size(v.aval) for v in eqn.outvars)
        else:
            subs = list(_subjaxprs(eqn))
            if subs:
                for sub in subs:
                    _walk(sub, counts, mult)
            else:
                counts["other"] += mult * sum(_size(v.aval) for v in eqn.outvars)


def count(fn, *args, **kwargs) -> dict:
    """`{"flops": ..., "other": ...}` for one call of `fn(*args, **kwargs)`."""
    closed = jax.make_jaxpr(fn, **kwargs)(*args)
    counts = Counter()
    _walk(closed.jaxpr, counts, 1)
    return {"flops": int(counts["flops"]), "other": int(counts["other"])}
