"""ppjax: table tennis ball tracking and hitting-point prediction in JAX.

The whole public API is re-exported here, by name (`__all__`). Each name is imported from its module on first
use, so `import ppjax` itself is cheap (the command line answers `--help` without loading JAX); the first
access to a name such as `ppjax.track` imports JAX and the module that defines it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# The public API: name -> the module that defines it.
_EXPORTS = {
    "Batch": "._boundary",
    "prepare": "._boundary",
    "track_file": "._chunks",
    "FilterConfig": "._config",
    "config_to_dict": "._config",
    "load_config": "._config",
    "LoadReport": "._data",
    "Trajectories": "._data",
    "load_trajectories": "._data",
    "save_trajectories": "._data",
    "stack_trajectories": "._data",
    "evaluate_set": "._evaluate",
    "export_predictor": "._export",
    "Model": "._model",
    "load_model": "._model",
    "save_model": "._model",
    "model_from_dict": "._model",
    "model_to_dict": "._model",
    "fuse": "._hitting",
    "plane_axes": "._hitting",
    "predict_hit": "._hitting",
    "LEAD_TIMES": "._metrics",
    "LEAD_WIDTH": "._metrics",
    "lead_bins": "._metrics",
    "nees_band": "._metrics",
    "BallParams": "._params",
    "load_params": "._params",
    "save_params": "._params",
    "acceleration": "._physics",
    "euler_step": "._physics",
    "flight_step": "._physics",
    "integrate": "._physics",
    "propagate": "._physics",
    "rebound": "._physics",
    "step_with_bounce": "._physics",
    "plot_hit_predictions": "._plots",
    "plot_lead_time_errors": "._plots",
    "plot_positions": "._plots",
    "save_figures": "._plots",
    "format_report": "._report",
    "json_ready": "._report",
    "sharded_ekf": "._sharding",
    "sharded_track": "._sharding",
    "simulate": "._synth",
    "crossing_from_captures": "._truth",
    "find_bounce": "._truth",
    "plane_rule": "._truth",
    "STATUS_NAMES": "._track",
    "EKFResult": "._ekf",
    "Prediction": "._track",
    "Step": "._track",
    "Tracker": "._track",
    "TrackResult": "._track",
    "ekf": "._ekf",
    "ekf_prepared": "._ekf",
    "track": "._track",
    "track_prepared": "._track",
    "enable_compilation_cache": "._cache",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        # AttributeError (not ImportError) lets `from ppjax import _submodule` fall back to importing it.
        raise AttributeError(f"module 'ppjax' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value  # later accesses skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # for type checkers and IDEs: the same names, imported eagerly
    from ._boundary import Batch as Batch
    from ._boundary import prepare as prepare
    from ._cache import enable_compilation_cache as enable_compilation_cache
    from ._chunks import track_file as track_file
    from ._config import FilterConfig as FilterConfig
    from ._config import config_to_dict as config_to_dict
    from ._config import load_config as load_config
    from ._data import LoadReport as LoadReport
    from ._data import Trajectories as Trajectories
    from ._data import load_trajectories as load_trajectories
    from ._data import save_trajectories as save_trajectories
    from ._data import stack_trajectories as stack_trajectories
    from ._ekf import EKFResult as EKFResult
    from ._ekf import ekf as ekf
    from ._ekf import ekf_prepared as ekf_prepared
    from ._evaluate import evaluate_set as evaluate_set
    from ._export import export_predictor as export_predictor
    from ._hitting import fuse as fuse
    from ._hitting import plane_axes as plane_axes
    from ._hitting import predict_hit as predict_hit
    from ._metrics import LEAD_TIMES as LEAD_TIMES
    from ._metrics import LEAD_WIDTH as LEAD_WIDTH
    from ._metrics import lead_bins as lead_bins
    from ._metrics import nees_band as nees_band
    from ._model import Model as Model
    from ._model import load_model as load_model
    from ._model import model_from_dict as model_from_dict
    from ._model import model_to_dict as model_to_dict
    from ._model import save_model as save_model
    from ._params import BallParams as BallParams
    from ._params import load_params as load_params
    from ._params import save_params as save_params
    from ._physics import acceleration as acceleration
    from ._physics import euler_step as euler_step
    from ._physics import flight_step as flight_step
    from ._physics import integrate as integrate
    from ._physics import propagate as propagate
    from ._physics import rebound as rebound
    from ._physics import step_with_bounce as step_with_bounce
    from ._plots import plot_hit_predictions as plot_hit_predictions
    from ._plots import plot_lead_time_errors as plot_lead_time_errors
    from ._plots import plot_positions as plot_positions
    from ._plots import save_figures as save_figures
    from ._report import format_report as format_report
    from ._report import json_ready as json_ready
    from ._sharding import sharded_ekf as sharded_ekf
    from ._sharding import sharded_track as sharded_track
    from ._synth import simulate as simulate
    from ._track import STATUS_NAMES as STATUS_NAMES
    from ._track import Prediction as Prediction
    from ._track import Step as Step
    from ._track import Tracker as Tracker
    from ._track import TrackResult as TrackResult
    from ._track import track as track
    from ._track import track_prepared as track_prepared
    from ._truth import crossing_from_captures as crossing_from_captures
    from ._truth import find_bounce as find_bounce
    from ._truth import plane_rule as plane_rule
