"""The model: the ball's coefficients and the filter's settings together, as one model file holds them."""

from __future__ import annotations

import json
import os
from pathlib import Path

import equinox as eqx

from .._atomic import write_text_atomic
from .config import FilterConfig, config_from_dict, config_to_dict
from .params import FILTER_KEY, BallParams, params_from_dict, params_to_dict, read_model_file

# The key of `ppjax track`'s output NPZ that records the whole model used, as the model file's JSON text.
NPZ_KEY = "model"


class Model(eqx.Module):
    """Everything the tracker needs to know about the ball and itself: what `ppjax calibrate` writes.

    A pytree like its two parts: it can be differentiated, vmapped, and passed through `jax.jit`.

    **Arguments:**

    - `params`: the `BallParams` (flight, rebound, table; SI units, see there).
    - `config`: the `FilterConfig` (noise levels [m, m/s^2/sqrt(Hz), rad/s], spin prior, fusion and static
      options, see there).
    """

    params: BallParams = eqx.field(default_factory=BallParams)
    config: FilterConfig = eqx.field(default_factory=FilterConfig)

    def astype(self, dtype) -> Model:
        """A copy with every array leaf of both parts cast to `dtype`."""
        return Model(self.params.astype(dtype), self.config.astype(dtype))


def resolve_model(model: Model | BallParams, config: FilterConfig | None) -> tuple[BallParams, FilterConfig]:
    """`(params, config)` from what a public function was given: a `Model`, or `BallParams` with an optional
    `FilterConfig` (default `FilterConfig()`). A `Model` carries its own settings: passing `config` beside one
    is an error, not a silent choice of one of the two."""
    if isinstance(model, Model):
        if config is not None:
            raise TypeError(
                "pass a Model (which holds its FilterConfig) or BallParams with config=, not both"
            )
        return model.params, model.config
    if not isinstance(model, BallParams):
        raise TypeError(f"expected a ppjax.Model or ppjax.BallParams, got {type(model).__name__}")
    return model, FilterConfig() if config is None else config


def model_to_dict(model: Model) -> dict:
    """The model file's JSON object: every `BallParams` field, and the `FilterConfig` under `"filter"`
    (`model_from_dict` reads it back; `save_model` writes it to a file)."""
    if not isinstance(model, Model):
        raise TypeError(f"expected a ppjax.Model, got {type(model).__name__}")
    return {**params_to_dict(model.params), FILTER_KEY: config_to_dict(model.config)}


def model_from_dict(values: dict, source: str = "") -> Model:
    """A `Model` from the model file's JSON object; defaults for whatever it does not hold. **Raises:**
    `ValueError` naming `source` and the key at fault."""
    if not isinstance(values, dict):
        raise TypeError(f"expected the model file's JSON object (a dict), got {type(values).__name__}")
    ball = {k: v for k, v in values.items() if k != FILTER_KEY}
    return Model(params_from_dict(ball, source), config_from_dict(values.get(FILTER_KEY, {}), source))


def _read_npz_record(path: Path) -> dict:
    """The model recorded in a `ppjax track` output NPZ."""
    import numpy as np

    with np.load(path, allow_pickle=False) as z:
        if NPZ_KEY not in z.files:
            raise ValueError(f"{path}: not a ppjax track output (no {NPZ_KEY!r} record); give a model JSON")
        text = str(z[NPZ_KEY][()])
    try:
        values = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: its {NPZ_KEY!r} record is not valid JSON ({err.msg})") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path}: its {NPZ_KEY!r} record is not a JSON object")
    return values


def load_model(path: str | os.PathLike) -> Model:
    """Read a model file: the JSON that `ppjax calibrate` and `save_model` write (BallParams keys, the
    FilterConfig under `"filter"`; any subset, defaults for the rest), or the `model` record of a
    `ppjax track` output NPZ (the model that run used: the same model reproduces it).

    **Raises:** `ValueError` naming the file and the key: not JSON, an unknown key, a value out of range.
    """
    path = Path(path)
    values = _read_npz_record(path) if path.suffix.lower() == ".npz" else read_model_file(path)
    return model_from_dict(values, source=str(path))


def save_model(model: Model, path: str | os.PathLike) -> None:
    """Write the whole model to `path` as the model file's JSON (atomically): `load_model` reads it back."""
    write_text_atomic(Path(path), model_json(model) + "\n")


def model_json(model: Model) -> str:
    """The model file's JSON text of `model`."""
    return json.dumps(model_to_dict(model), indent=2)
