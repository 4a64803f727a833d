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
    "Batch": "._run.boundary",
    "prepare": "._run.boundary",
    "track_file": "._data.chunks",
    "FilterConfig": "._model.config",
    "config_to_dict": "._model.config",
    "load_config": "._model.config",
    "LoadReport": "._data.sets",
    "Trajectories": "._data.sets",
    "load_trajectories": "._data.sets",
    "save_trajectories": "._data.sets",
    "stack_trajectories": "._data.sets",
    "evaluate_set": "._eval.evaluate",
    "export_predictor": "._run.export",
    "Model": "._model.model",
    "load_model": "._model.model",
    "save_model": "._model.model",
    "model_from_dict": "._model.model",
    "model_to_dict": "._model.model",
    "fuse": "._model.hitting",
    "plane_axes": "._model.hitting",
    "predict_hit": "._model.hitting",
    "LEAD_TIMES": "._eval.metrics",
    "LEAD_WIDTH": "._eval.metrics",
    "lead_bins": "._eval.metrics",
    "nees_band": "._eval.metrics",
    "BallParams": "._model.params",
    "ReboundResidual": "._model.residual",
    "load_params": "._model.params",
    "save_params": "._model.params",
    "acceleration": "._model.physics",
    "euler_step": "._model.physics",
    "flight_step": "._model.physics",
    "integrate": "._model.physics",
    "propagate": "._model.physics",
    "rebound": "._model.physics",
    "step_with_bounce": "._model.physics",
    "plot_hit_predictions": "._eval.plots",
    "plot_lead_time_errors": "._eval.plots",
    "plot_positions": "._eval.plots",
    "save_figures": "._eval.plots",
    "format_report": "._eval.report",
    "json_ready": "._eval.report",
    "sharded_ekf": "._run.sharding",
    "sharded_track": "._run.sharding",
    "simulate": "._data.synth",
    "crossing_from_captures": "._data.truth",
    "find_bounce": "._data.truth",
    "plane_rule": "._data.truth",
    "STATUS_NAMES": "._run.carry",
    "EKFResult": "._run.ekf",
    "Prediction": "._run.tracker",
    "Step": "._run.carry",
    "Tracker": "._run.tracker",
    "TrackResult": "._run.carry",
    "ekf": "._run.ekf",
    "ekf_prepared": "._run.ekf",
    "track": "._run.batch",
    "track_prepared": "._run.batch",
    "enable_compilation_cache": "._run.cache",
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
    from ._data.chunks import track_file as track_file
    from ._data.sets import LoadReport as LoadReport
    from ._data.sets import Trajectories as Trajectories
    from ._data.sets import load_trajectories as load_trajectories
    from ._data.sets import save_trajectories as save_trajectories
    from ._data.sets import stack_trajectories as stack_trajectories
    from ._data.synth import simulate as simulate
    from ._data.truth import crossing_from_captures as crossing_from_captures
    from ._data.truth import find_bounce as find_bounce
    from ._data.truth import plane_rule as plane_rule
    from ._eval.evaluate import evaluate_set as evaluate_set
    from ._eval.metrics import LEAD_TIMES as LEAD_TIMES
    from ._eval.metrics import LEAD_WIDTH as LEAD_WIDTH
    from ._eval.metrics import lead_bins as lead_bins
    from ._eval.metrics import nees_band as nees_band
    from ._eval.plots import plot_hit_predictions as plot_hit_predictions
    from ._eval.plots import plot_lead_time_errors as plot_lead_time_errors
    from ._eval.plots import plot_positions as plot_positions
    from ._eval.plots import save_figures as save_figures
    from ._eval.report import format_report as format_report
    from ._eval.report import json_ready as json_ready
    from ._model.config import FilterConfig as FilterConfig
    from ._model.config import config_to_dict as config_to_dict
    from ._model.config import load_config as load_config
    from ._model.hitting import fuse as fuse
    from ._model.hitting import plane_axes as plane_axes
    from ._model.hitting import predict_hit as predict_hit
    from ._model.model import Model as Model
    from ._model.model import load_model as load_model
    from ._model.model import model_from_dict as model_from_dict
    from ._model.model import model_to_dict as model_to_dict
    from ._model.model import save_model as save_model
    from ._model.params import BallParams as BallParams
    from ._model.params import load_params as load_params
    from ._model.params import save_params as save_params
    from ._model.physics import acceleration as acceleration
    from ._model.physics import euler_step as euler_step
    from ._model.physics import flight_step as flight_step
    from ._model.physics import integrate as integrate
    from ._model.physics import propagate as propagate
    from ._model.physics import rebound as rebound
    from ._model.physics import step_with_bounce as step_with_bounce
    from ._model.residual import ReboundResidual as ReboundResidual
    from ._run.batch import track as track
    from ._run.batch import track_prepared as track_prepared
    from ._run.boundary import Batch as Batch
    from ._run.boundary import prepare as prepare
    from ._run.cache import enable_compilation_cache as enable_compilation_cache
    from ._run.carry import STATUS_NAMES as STATUS_NAMES
    from ._run.carry import Step as Step
    from ._run.carry import TrackResult as TrackResult
    from ._run.ekf import EKFResult as EKFResult
    from ._run.ekf import ekf as ekf
    from ._run.ekf import ekf_prepared as ekf_prepared
    from ._run.export import export_predictor as export_predictor
    from ._run.sharding import sharded_ekf as sharded_ekf
    from ._run.sharding import sharded_track as sharded_track
    from ._run.tracker import Prediction as Prediction
    from ._run.tracker import Tracker as Tracker
