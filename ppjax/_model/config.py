"""Filter settings: noise levels (array leaves, so calibration can fit them) and static options."""

from __future__ import annotations

import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .fields import ANY, NONNEGATIVE, POSITIVE, Range, number_field, range_error

SPIN_MODES = ("rls", "state", "fixed")
# A gate or a reset that `inf` turns off.
_OR_INF = Range(lo=0.0, lo_open=True, inf_ok=True)


class FilterConfig(eqx.Module):
    """Settings of the tracker (Part A, spin, Part B).

    **Noise levels** (array leaves: differentiable, fitted by `calibration --loss nll`):

    - `meas_std`: camera position noise, std per axis [m]. Default 2 mm (stereo at 100-200 Hz: 1-5 mm).
    - `accel_std`: model error as white acceleration noise, spectral density sqrt [m/s^2/sqrt(Hz)]; the per-step
      noise `c_c` of eq. 13 is the discretisation of it over the step length, so irregular steps get the
      noise they should.
    - `accel_scale_after_bounce`: the white acceleration noise of the flight after the track's first bounce is
      `accel_std` times this [-]. Default 1. After a bounce the filter knows the spin and the rebound less
      well than before it, and the flight it must follow for the few captures before the plane deviates more
      from the model; `calibration fit` chooses it by the hitting error (`--after-bounce`).
    - `spin_std`: random-walk density of the spin in the 9-D state [rad/s/sqrt(s)].
    - `spin_prior_std`: prior std of each spin component [rad/s]; it regularises the RLS (rank-deficient early
      solves stay bounded) and is the spin's initial std in the 9-D state.
    - `spin_prior_mean`: (3,) prior mean of the spin in the frame of the ball's travel [rad/s]: topspin (about
      the horizontal axis across the travel, `z x h`, with `h` the horizontal direction of the velocity at the
      track's start; positive spins the ball's top forward, its Magnus force pushes down), sidespin (about
      `z`, counter-clockwise seen from above) and spin about `h` (no Magnus force). A set's shots share a
      kind of spin (a launcher's setting, a player's topspin): `calibration fit` sets it to the median of the
      spins fitted on the set (docs/calibration.md). It is the prior of a track given no spin (a zero `spin`
      to `track`); a given spin is that shot's own prior, and `spin_mode="fixed"` holds the given spin.
      Default 0. A (K, 3) array makes the prior a Gaussian sum of K spin modes (a set of several launcher
      settings, say): the tracker runs one filter per mode, each from its own mean with `spin_prior_std`, and
      reports their mixture, weighted by `spin_prior_weight` times how well each mode predicted the captures
      (docs/model.md). K modes cost K filters; `calibration fit` keeps a mixture only where it predicts better
      on the fitting trajectories.
    - `spin_prior_weight`: (K,) prior weights of the modes (positive, normalised by their sum). Default (1,).
    - `rebound_vel_std`, `rebound_lateral_std`, `rebound_normal_std`, `rebound_spin_std`: model error of the
      rebound, added at each bounce: of the velocity along the ball's horizontal travel [m/s], across it
      (horizontal) [m/s], normal to the table [m/s], and of each spin component [rad/s]. Real bounces scatter
      far more along the table than off it, and most along the travel (the values per set: docs/calibration.md,
      *The shipped models*); `calibration fit` measures the three velocity levels on the held-out bounces.
      `rebound_lateral_std` not given (None, the default; or a model file without it) is `rebound_vel_std`:
      the same error in every direction along the table.
    - `gate`: chi-square gate on the innovation's squared Mahalanobis distance (3 dof); 16.27 keeps 99.9% of good
      captures. `inf` turns gating off.
    - `reset_gap`: a gap between captures longer than this [s] restarts the track (and the fusion); so does a
      capture older than the last measured one by as much (a clock that jumped back).
    - `fusion_forget`: fading memory of the hitting-point fusion, in (0, 1]; 1 is eq. 15 as in the paper (see
      `fuse`). Default 0.9. With `fusion_lag` 0 it is the paper's fading fusion: steadier, and on simulated
      shots (noise around one value) more accurate than the unfiltered point near the plane, but on recorded
      sets, where successive H_k drift like a random walk, any fixed memory lags behind them and loses to the
      unfiltered point, and its covariance, which counts successive H_k as independent, is over-confident
      (benchmarks/results/default_fusion.md, fusion_candidates.md).
    - `fusion_lag`: fading memory from the fused point's lag behind the predictions (dimensionless, >= 0; 0
      turns it off): before each fusion the old covariance is also multiplied by `exp(min(lag b / a, 20))`, with
      `b` the squared distance of the new prediction H_k from the fused point and `a` that from the previous
      H_k, both in `c_h`'s metric (see `fuse`). Where the H_k scatter around one value it averages them, where
      they drift it follows the newest. Default 10: the fused point follows the newest H_k and its covariance
      is `c_h`'s, so the fusion never loses to its input (on every set measured: synthetic and recorded,
      default and calibrated coefficients) at the cost of the fading fusion's gain on simulated shots
      (benchmarks/results/default_fusion.md). 0 is the paper's fading fusion.
    - `hit_cov_scale`: multiplies Part B's covariance `c_h` (dimensionless, > 0), and so the fused `C_h`: the
      fusion is unchanged by a common scale of its covariances, so no predicted point moves. Default 1 (the
      covariance the noise levels give); `calibration fit` sets it from the hit NEES on the fitting
      trajectories (the values it chose on the public recordings: docs/calibration.md, *The shipped models*).
    - `hit_cov_growth`: how the covariances `track` and the `Tracker` report grow with the time to go [1/s]:
      the hitting point's `c_h` and fused `C_h` of a prediction `tau` seconds before its predicted crossing
      are multiplied by `exp(hit_cov_growth * tau)` (`tau` in [0, horizon]). The fusion runs on the
      unmultiplied ones, so no predicted point moves. Model error that is not white noise grows faster with
      the horizon than the noise levels make it (on the public recordings the fused NEES is too small a few
      tenths of a second ahead and too large at the plane: benchmarks/results/shipped_models.md). Default 0
      (off); any finite value. `calibration fit` chooses it with `hit_cov_scale` (docs/calibration.md).
    - `hit_cov_shape`: (3,) standard-deviation factors of the covariances `track` and the `Tracker` report,
      along the plane's vertical axis, its horizontal axis and time (dimensionless, > 0; see `plane_axes`):
      a reported hit covariance `C` becomes `T C T` with `T` the identity but for these factors along the
      three axes (the plane's normal keeps its zero variance). Like the growth it moves no predicted point:
      the fusion runs on the unshaped covariances. Model error is not shaped like the noise levels' covariance
      (on the SpinDOE recordings the covariance is too wide across the table and too narrow in time:
      benchmarks/results/shipped_models.md).
      Default (1, 1, 1) (off); `calibration fit` chooses it with the scale and the growth.
    - `sidespin_prior_scale`: before the track has seen a bounce, Part B predicts from the posterior the filter
      would hold under a sidespin prior this many times wider in variance than `spin_prior_std^2`
      (dimensionless, >= 1; `widen_sidespin_prior`, docs/model.md). Sidespin shows in the flight only through a
      small sideways curve, so early in a track the filter's estimate stays near its prior mean: a player's
      sidespins spread far more widely than the prior that keeps the filter steady, and what the sidespin does
      at the bounce and after it is then underestimated. Default 1 (the filter's own posterior); `calibration
      fit` chooses it by the hitting error on the fitting trajectories.

    **Static options:**

    - `spin_mode`: `"state"` (default: spin in the EKF state, beyond the paper), `"rls"` (the paper: spin by
      recursive least squares on the filtered velocities), `"fixed"` (spin held at the given value: zero, a
      measured spin, or the truth). On the synthetic yardstick "state" comes close to the error of a batch fit
      to every capture, and "rls" stays far from it (benchmarks/results/yardstick.md).
    - `n_init`: captures used by the least-squares initialisation (>= 2).
    - `max_step`, `n_substeps`: the integration step [s] and the steps per capture interval (Part A): whole
      steps of `max_step` then a partial one, or `n_substeps` equal steps for a longer interval. Default 1: at
      200 Hz one 5 ms step; a 10 ms interval is one step, still close to a fine integration (the errors per
      step length: docs/model.md, section 1).
    - `hit_step`, `horizon`: the integration step of the hitting-point prediction [s] and how far ahead it looks.
    - `hit_cov_steps`: steps of the covariance propagation to the crossing (Part B, eq. 13), >= 2: half of them
      before the first bounce and half after, with one more short step across it. Default 2: the predicted
      standard deviations stay close to a fine integration's (docs/performance.md, section 5).
    - `max_rejects`: this many gated captures in a row restart the track.
    """

    meas_std: Float[Array, ""] = number_field(0.002, POSITIVE)
    accel_std: Float[Array, ""] = number_field(0.5, NONNEGATIVE)
    accel_scale_after_bounce: Float[Array, ""] = number_field(1.0, NONNEGATIVE)
    spin_std: Float[Array, ""] = number_field(5.0, NONNEGATIVE)
    spin_prior_std: Float[Array, ""] = number_field(300.0, NONNEGATIVE)
    spin_prior_mean: Float[Array, "3"] | Float[Array, "K 3"] = number_field((0.0, 0.0, 0.0), ANY)
    spin_prior_weight: Float[Array, " K"] = number_field((1.0,), POSITIVE)
    rebound_vel_std: Float[Array, ""] = number_field(0.05, NONNEGATIVE)
    rebound_lateral_std: Float[Array, ""] = number_field(None, NONNEGATIVE)
    rebound_normal_std: Float[Array, ""] = number_field(0.05, NONNEGATIVE)
    rebound_spin_std: Float[Array, ""] = number_field(30.0, NONNEGATIVE)
    gate: Float[Array, ""] = number_field(16.27, _OR_INF)
    reset_gap: Float[Array, ""] = number_field(0.25, _OR_INF)
    fusion_forget: Float[Array, ""] = number_field(0.9, Range(0.0, 1.0, lo_open=True))
    fusion_lag: Float[Array, ""] = number_field(10.0, NONNEGATIVE)
    hit_cov_scale: Float[Array, ""] = number_field(1.0, POSITIVE)
    hit_cov_growth: Float[Array, ""] = number_field(0.0, ANY)
    hit_cov_shape: Float[Array, "3"] = number_field((1.0, 1.0, 1.0), POSITIVE)
    sidespin_prior_scale: Float[Array, ""] = number_field(1.0, Range(lo=1.0))
    spin_mode: str = eqx.field(static=True, default="state")
    n_init: int = eqx.field(static=True, default=3)
    max_step: float = eqx.field(static=True, default=0.005)
    n_substeps: int = eqx.field(static=True, default=1)
    hit_step: float = eqx.field(static=True, default=0.05)
    horizon: float = eqx.field(static=True, default=1.2)
    hit_cov_steps: int = eqx.field(static=True, default=2)
    max_rejects: int = eqx.field(static=True, default=5)

    def __post_init__(self):
        if self.rebound_lateral_std is None:  # not given: the same error across the travel as along it
            self.rebound_lateral_std = self.rebound_vel_std

    def __check_init__(self):
        if self.spin_mode not in SPIN_MODES:
            raise ValueError(f"spin_mode must be one of {SPIN_MODES}, got {self.spin_mode!r}")
        if self.n_init < 2:
            raise ValueError(f"n_init must be at least 2, got {self.n_init}")
        if not (self.max_step > 0 and self.hit_step > 0 and self.horizon > 0):
            raise ValueError("max_step, hit_step and horizon must be positive")
        if self.n_substeps < 1 or self.max_rejects < 1:
            raise ValueError("n_substeps and max_rejects must be at least 1")
        if self.hit_cov_steps < 2:
            raise ValueError(
                f"hit_cov_steps must be at least 2 (one before a bounce, one after), got {self.hit_cov_steps}"
            )

    @property
    def hit_steps(self) -> int:
        return int(-(-self.horizon // self.hit_step))

    def astype(self, dtype) -> FilterConfig:
        """A copy with every array leaf cast to `dtype`."""
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self)


# ---------------------------------------------------------------------------------------------------------------
# The filter section of the model file (see `ppjax.save_params`): every field by name, an infinite level as "inf".

CONFIG_NAMES: tuple[str, ...] = tuple(FilterConfig.__dataclass_fields__)
# The noise levels (the first group of `FilterConfig`'s fields, meas_std first): every leaf named as a standard
# deviation, and the flight's noise after a bounce relative to the one before it.
NOISE_NAMES: tuple[str, ...] = (*(n for n in CONFIG_NAMES if n.endswith("_std")), "accel_scale_after_bounce")
_DEFAULTS = FilterConfig()
# Leaves that are arrays, written as JSON lists (of lists) of finite numbers: the spin prior's mean (3 numbers,
# or K lists of 3 for a mixture), its weights (K positive numbers, 1 for a single mean) and the reported
# covariance's shape (3 positive numbers).
VECTOR_LEAVES = ("spin_prior_mean", "spin_prior_weight", "hit_cov_shape")


def _is_leaf(name: str) -> bool:
    return not FilterConfig.__dataclass_fields__[name].metadata.get("static", False)


def _number(value) -> float | None:
    if isinstance(value, str) and value.strip().lower() in ("inf", "infinity"):
        return math.inf
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _check_field(name: str, value, where: str):
    default = getattr(_DEFAULTS, name)
    if name in VECTOR_LEAVES:
        return _check_array(name, value, where)
    if _is_leaf(name):
        v = _number(value)
        if v is None or math.isnan(v):
            raise ValueError(f'{where}"filter"."{name}" must be a number, got {value!r}')
        problem = range_error(FilterConfig, name, v)
        if problem is not None:
            raise ValueError(f'{where}"filter"."{name}" {problem}')
        return v
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ValueError(f'{where}"filter"."{name}" must be a string, got {value!r}')
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f'{where}"filter"."{name}" must be an integer, got {value!r}')
        return value
    v = _number(value)
    if v is None or not math.isfinite(v):
        raise ValueError(f'{where}"filter"."{name}" must be a finite number, got {value!r}')
    return v


def _finite_list(value, size: int | None = None) -> list[float] | None:
    numbers = [_number(v) for v in value] if isinstance(value, list) else []
    ok = numbers and all(v is not None and math.isfinite(v) for v in numbers)
    return numbers if ok and (size is None or len(numbers) == size) else None


def _check_array(name: str, value, where: str) -> list:
    if name in ("spin_prior_weight", "hit_cov_shape"):
        numbers = _finite_list(value, 3 if name == "hit_cov_shape" else None)
        if numbers is None or range_error(FilterConfig, name, numbers) is not None:
            size = "3 " if name == "hit_cov_shape" else ""
            raise ValueError(
                f'{where}"filter"."{name}" must be a list of {size}positive numbers, got {value!r}'
            )
        return numbers
    rows = value if isinstance(value, list) and value and isinstance(value[0], list) else None
    checked = [_finite_list(r, 3) for r in rows] if rows is not None else [_finite_list(value, 3)]
    if any(r is None for r in checked):
        raise ValueError(
            f'{where}"filter"."{name}" must be a list of 3 finite numbers, or a list of such lists (one per '
            f"spin mode), got {value!r}"
        )
    return checked if rows is not None else checked[0]


def config_from_dict(values: object, source: str = "") -> FilterConfig:
    """`FilterConfig` from a mapping of field names (the model file's `"filter"` object); defaults where
    absent.

    **Raises:** `ValueError` naming the source and the key: an unknown key, a wrong type, a value out of range.
    """
    where = f"{source}: " if source else ""
    if not isinstance(values, dict):
        raise ValueError(f'{where}"filter" must be a JSON object of FilterConfig fields, got {values!r}')
    unknown = sorted(set(values) - set(CONFIG_NAMES))
    if unknown:
        raise ValueError(f'{where}unknown "filter" key(s) {unknown}; known: {list(CONFIG_NAMES)}')
    checked = {k: _check_field(k, v, where) for k, v in values.items()}
    # A section with one rebound level and no normal one describes an isotropic rebound error: it stays so.
    if "rebound_vel_std" in checked and "rebound_normal_std" not in checked:
        checked["rebound_normal_std"] = checked["rebound_vel_std"]
    # One level along the table and none across the travel: the same error in every direction along it.
    if "rebound_vel_std" in checked and "rebound_lateral_std" not in checked:
        checked["rebound_lateral_std"] = checked["rebound_vel_std"]
    modes = len(checked["spin_prior_mean"]) if isinstance(checked.get("spin_prior_mean", [0])[0], list) else 1
    weights = len(checked.get("spin_prior_weight", [1.0]))
    if weights != modes:
        raise ValueError(
            f'{where}"filter"."spin_prior_weight" must hold one weight per spin mode ({modes}), got {weights}'
        )
    try:
        return FilterConfig(**checked)
    except ValueError as err:
        raise ValueError(f'{where}"filter": {err}') from None


def config_to_dict(config: FilterConfig) -> dict:
    """The JSON-ready mapping of every field (an infinite level as the string "inf")."""
    out = {}
    for name in CONFIG_NAMES:
        value = getattr(config, name)
        if name in VECTOR_LEAVES:
            out[name] = np.asarray(jax.device_get(value), np.float64).tolist()
        elif _is_leaf(name):
            value = float(jax.device_get(value))
            out[name] = "inf" if math.isinf(value) else value
        else:
            out[name] = value
    return out


def load_config(path: str | os.PathLike) -> FilterConfig:
    """Read the filter settings of a model file: its `"filter"` object (see `ppjax.save_params`).

    **Arguments:** `path`: the same JSON as `ppjax.load_params` reads; a file without a `"filter"` object (an
    older one) gives the defaults.

    **Returns:** the `FilterConfig`, defaults for the fields the file does not hold.
    """
    from .params import FILTER_KEY, read_model_file

    values = read_model_file(path)
    return config_from_dict(values.get(FILTER_KEY, {}), source=str(path))
