"""The values each number of the model may take, declared once, with its field.

Every array field of `BallParams` and `FilterConfig` carries a `Range` in its dataclass metadata
(`number_field`). Three readers use it, and no other place states a field's range: `validate_model` (the
objects handed to `track`, `Tracker`, ...), the model file's loaders (`load_model`, `load_params`,
`load_config`), and the calibration's bounds of a fitted coefficient (`ppjax.calibration`).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Range", "field_range", "number_field", "range_error"]


@dataclasses.dataclass(frozen=True)
class Range:
    """The numbers a field may hold: every element in `[lo, hi]`, a bound left out where `lo_open` / `hi_open`,
    never NaN, and infinite only where `inf_ok` (a gate or a reset turned off)."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    inf_ok: bool = False

    def holds(self, values) -> bool:
        """Whether every element of `values` (NumPy) lies in the range."""
        v = np.asarray(values, np.float64)
        finite = np.isfinite(v) | (self.inf_ok & (v == math.inf))
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return bool(np.all(finite & above & below))

    def describe(self) -> str:
        """The range in words, for error messages: "finite and >= 0", "in (0, 1]", "> 0 (or inf)"."""
        if math.isinf(self.lo) and math.isinf(self.hi):
            return "finite"
        if math.isinf(self.hi):
            text = f"{'>' if self.lo_open else '>='} {self.lo:g}"
            return f"{text} (or inf)" if self.inf_ok else f"finite and {text}"
        if math.isinf(self.lo):
            return f"finite and {'<' if self.hi_open else '<='} {self.hi:g}"
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"in {left}{self.lo:g}, {self.hi:g}{right}"


ANY = Range()
NONNEGATIVE = Range(lo=0.0)
POSITIVE = Range(lo=0.0, lo_open=True)
NONPOSITIVE = Range(hi=0.0)


def number_field(default, rng: Range = ANY):
    """An array leaf of a model module: converted as `jnp.asarray` converts (`as_leaf`), its range declared
    (`Range`)."""
    return eqx.field(converter=as_leaf, default=default, metadata={"range": rng})


def as_leaf(value):
    """`jnp.asarray(value)`, the same dtype and weak type; a host value (a Python number or sequence, a NumPy
    array) is put on the device with `jax.device_put`, where `jnp.asarray` would compile a small program for
    each new shape: in a new process, building a model would cost several compiles."""
    if isinstance(value, jax.Array):  # tracers too
        return jnp.asarray(value)
    return jax.device_put(np.asarray(value) if isinstance(value, (list, tuple)) else value)


def field_range(cls, name: str) -> Range | None:
    """The declared `Range` of `cls`'s field `name` (None: a static option, or no number)."""
    return cls.__dataclass_fields__[name].metadata.get("range")


def range_error(cls, name: str, value) -> str | None:
    """Why `value` is not a valid `name` of `cls` ("must be ... got ..."), or None where it is."""
    rng = field_range(cls, name)
    if rng is None or rng.holds(value):
        return None
    return f"must be {rng.describe()}, got {np.asarray(value).tolist()}"
