"""Which coefficients can be fitted, the range each must stay in, and the map to unconstrained variables.

The ranges are not stated here: each is the one declared with its field in ppjax (`ppjax._model.fields.Range`),
which validation and the model file read too.

Every free coefficient `c` is optimised as an unconstrained number `u`:

- a positive coefficient (`k_d`, `k_m`, `g`, `a3`, `b4`, the noise levels) as `c = s * softplus(u)`, with the
  scale `s` fixed at the starting value, so that `u` starts at `softplus^-1(1) = 0.541` for every one of them
  and a step in `u` is a *relative* change of `c` (the units of `k_m` ~1e-3 and `b4` ~30 do not matter to the
  optimiser);
- a negative one (`a4`, `b3`) as `c = -s * softplus(u)`;
- a bounded one (`a1`, `a2`, `e_z` in (0, 1); `b1`, `b2` in (-1, 1); `e_w` in (0, 1.2)) as `c = lo + (hi - lo)
  * sigmoid(u)`.

The ranges are those of the friction model of Nakashima et al. 2010 (docs/model.md): velocity retention and normal
restitution below 1, spin retention `1 - 3 alpha / 2` in (-1, 1), friction couplings with the signs `a3 > 0,
a4 < 0, b3 < 0, b4 > 0`. `e_w` (spin about the normal) is allowed slightly above 1 so that its default of 1 is
inside the range. The other rebound models' coefficients: `mu` (friction) positive, the slopes `e_zv` in
(-0.2, 0.2) s/m and `a_angle` in (-1, 1) of `rebound="speed"`, wide enough for any restitution and retention
in (0, 1) over the impacts of play, and its sidespin kick `a_side` in (-1, 1) cm (a kick of 1 m/s at 100 rad/s).
`contact_offset` in (-3, 3) cm: a ball deforms by millimetres.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

import ppjax
from ppjax._model.fields import field_range


def _bounds(cls, name: str) -> tuple[str, float, float]:
    """A fitted coefficient's kind and bounds, from the range declared with its field (`ppjax._model.fields`): a
    half-line from 0 is "positive" or "negative" (a softplus of a relative step), a finite interval is one
    (a sigmoid); the fit stays strictly inside."""
    rng = field_range(cls, name)
    if rng.lo == 0.0 and math.isinf(rng.hi):
        return ("positive", 0.0, math.inf)
    if rng.hi == 0.0 and math.isinf(rng.lo):
        return ("negative", -math.inf, 0.0)
    if not (math.isfinite(rng.lo) and math.isfinite(rng.hi)):
        raise ValueError(f"{name}: its declared range {rng} is no interval a fit can keep it in")
    return ("interval", rng.lo, rng.hi)


# The ball's coefficients a fit may free: name -> ("positive" | "negative" | "interval", lo, hi). The other
# rebound models' coefficients come with them (friction `mu`, the speed model's slopes and kick), and
# `contact_offset` (`bounces="auto"` measures it, `--free contact_offset` fits it).
_FITTABLE_BALL = ("k_d", "k_m", "g", "a1", "a2", "a3", "a4", "b1", "b2", "b3", "b4", "e_z", "e_w")
_FITTABLE_BALL += ("mu", "e_zv", "a_angle", "a_side", "contact_offset")
BALL_BOUNDS: dict[str, tuple[str, float, float]] = {n: _bounds(ppjax.BallParams, n) for n in _FITTABLE_BALL}
# Noise levels of the filter (FilterConfig leaves); only the EKF likelihood loss can fit them.
_FITTABLE_NOISE = (
    "meas_std",
    "accel_std",
    "accel_scale_after_bounce",
    "rebound_vel_std",
    "rebound_normal_std",
    "rebound_spin_std",
)
NOISE_BOUNDS: dict[str, tuple[str, float, float]] = {
    n: _bounds(ppjax.FilterConfig, n) for n in (*_FITTABLE_NOISE, "spin_std")
}
_LINEAR = ("a1", "a2", "a3", "a4", "b1", "b2", "b3", "b4", "e_z", "e_w")
REBOUND_NAMES = _LINEAR + ("mu", "e_zv", "a_angle", "a_side")
# The rebound coefficients each rebound model reads (`BallParams.rebound`).
REBOUND_USES = {
    "linear": _LINEAR,
    "friction": ("e_z", "mu", "e_w"),
    "speed": _LINEAR + ("e_zv", "a_angle", "a_side"),
}
REBOUND_USES["learned"] = REBOUND_USES["speed"]  # and its network, fitted by `_learned` alone
# Coefficients that act only through the spin before the bounce (no spin: nothing to see).
SPIN_NAMES = ("k_m", "a3", "a4", "b1", "b2", "e_w", "a_side")
DEFAULT_FREE = ("k_d", "k_m", "a1", "a2", "b1", "b2", "e_z")
# The trajectory fit's default: the speed model's impact terms come from the bounces (`_bounces`), which see
# them directly; where there are too few, they stay at 0 (eq. 5). So do its a3, a4: fitted with the flight they
# are the physical couplings, while the tracker predicts the bounce from its own estimate of the spin, and the
# bounces measure them from that one; `FitOptions.couplings` chooses between the two files.
DEFAULT_FREE_BY_REBOUND = {
    "linear": DEFAULT_FREE + ("a3", "a4"),
    "friction": ("k_d", "k_m", "e_z", "mu"),
    "speed": DEFAULT_FREE,
    "learned": DEFAULT_FREE,
}
_SOFTPLUS_INV_1 = math.log(math.e - 1.0)  # softplus(0.5413) = 1


def _softplus_inv(y):
    return y + np.log(-np.expm1(-y))


@dataclasses.dataclass(frozen=True)
class Coefficient:
    """One free coefficient: its name, range and the scale of its softplus (the starting magnitude)."""

    name: str
    kind: str
    lo: float
    hi: float
    scale: float = 1.0

    def to_u(self, value: float) -> float:
        """The unconstrained variable of a value (which must lie strictly inside the range)."""
        value = float(value)
        if not (self.lo < value < self.hi):
            raise ValueError(
                f"{self.name} = {value:g} is outside its allowed range ({self.lo:g}, {self.hi:g}); "
                "start from a value inside it"
            )
        if self.kind == "positive":
            return float(_softplus_inv(value / self.scale))
        if self.kind == "negative":
            return float(_softplus_inv(-value / self.scale))
        p = (value - self.lo) / (self.hi - self.lo)
        return float(math.log(p) - math.log1p(-p))

    def from_u(self, u, scale=None):
        """The coefficient from its unconstrained variable (jnp, differentiable); `scale` may be traced."""
        return transform(self.kind, self.lo, self.hi, self.scale if scale is None else scale, u)

    @property
    def spec(self) -> tuple[str, str, float, float]:
        """The static part (name, kind, lo, hi); the scale travels as an array."""
        return (self.name, self.kind, self.lo, self.hi)

    def dvalue_du(self, u: float) -> float:
        """d coefficient / d u at `u` (for mapping a covariance from u to the coefficient)."""
        s = _sigmoid(u)
        if self.kind in ("positive", "negative"):
            sign = 1.0 if self.kind == "positive" else -1.0
            return sign * self.scale * s
        return (self.hi - self.lo) * s * (1.0 - s)


def _sigmoid(u: float) -> float:
    """1 / (1 + exp(-u)) without overflow for any float."""
    if u >= 0:
        return 1.0 / (1.0 + math.exp(-u))
    e = math.exp(u)
    return e / (1.0 + e)


def transform(kind: str, lo: float, hi: float, scale, u):
    """Unconstrained `u` -> coefficient (see the module docstring)."""
    if kind == "positive":
        return scale * jax.nn.softplus(u)
    if kind == "negative":
        return -scale * jax.nn.softplus(u)
    return lo + (hi - lo) * jax.nn.sigmoid(u)


def parse_free(free, rebound: str = "speed") -> tuple[str, ...]:
    """A tuple of names from a tuple or a comma-separated string (None: the default of the rebound model
    `rebound`); a clear error for an unknown or repeated one."""
    if free is None:
        return DEFAULT_FREE_BY_REBOUND[rebound]
    if isinstance(free, str):
        free = [f.strip() for f in free.split(",") if f.strip()]
    names = tuple(free)
    known = {**BALL_BOUNDS, **NOISE_BOUNDS}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(
            f"cannot fit {unknown}: the free coefficients must be among {list(BALL_BOUNDS)} "
            f"(and, with the EKF likelihood loss, the noise levels {list(NOISE_BOUNDS)})"
        )
    if len(set(names)) != len(names):
        raise ValueError(f"free coefficients repeated: {list(names)}")
    return names


def check_rebound_names(names, rebound: str) -> None:
    """A clear error for a free rebound coefficient that the rebound model `rebound` does not read (its loss
    would be flat along it)."""
    unused = [n for n in names if n in REBOUND_NAMES and n not in REBOUND_USES[rebound]]
    if unused:
        raise ValueError(
            f"cannot fit {unused} with rebound={rebound!r}: that model reads only {list(REBOUND_USES[rebound])} "
            "(choose the model with the init file's 'rebound')"
        )


def make_coefficients(names, start: dict[str, float]) -> tuple[Coefficient, ...]:
    """The `Coefficient` of each free name, with the softplus scale set by its starting value."""
    out = []
    for name in names:
        kind, lo, hi = {**BALL_BOUNDS, **NOISE_BOUNDS}[name]
        value = float(start[name])
        scale = abs(value) if kind != "interval" and value != 0 else 1.0
        out.append(Coefficient(name, kind, lo, hi, scale))
    return tuple(out)


def values_from_u(specs, scales, u) -> dict:
    """name -> coefficient value (jnp) for the unconstrained vector `u`; `specs` from `Coefficient.spec`."""
    return {name: transform(kind, lo, hi, scales[i], u[i]) for i, (name, kind, lo, hi) in enumerate(specs)}


def u_from_values(coefs, values: dict) -> np.ndarray:
    return np.array([c.to_u(values[c.name]) for c in coefs], dtype=np.float64)


def jacobian_diag(coefs, u) -> np.ndarray:
    """d value / d u for every free coefficient (the map is elementwise, so its Jacobian is diagonal)."""
    return np.array([c.dvalue_du(float(u[i])) for i, c in enumerate(coefs)])


def apply_values(params, config, values: dict):
    """`params` and `config` with the named leaves replaced (the others, frozen, untouched)."""
    ball = {k: jnp.asarray(v) for k, v in values.items() if k in BALL_BOUNDS}
    noise = {k: jnp.asarray(v) for k, v in values.items() if k in NOISE_BOUNDS}
    if ball:
        params = dataclasses.replace(params, **ball)
    if noise and config is not None:
        config = dataclasses.replace(config, **noise)
    return params, config


__all__ = [
    "BALL_BOUNDS",
    "DEFAULT_FREE",
    "NOISE_BOUNDS",
    "REBOUND_NAMES",
    "SPIN_NAMES",
    "Coefficient",
    "make_coefficients",
    "parse_free",
]
