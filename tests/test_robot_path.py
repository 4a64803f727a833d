"""From the model file to robot code: the batch command, the streaming `Tracker` and the calibrated model agree.

A calibrated model (the shipped MPI file: four spin modes, its fusion memory, noise levels and covariance
shape) goes through `ppjax track --params MODEL` and through `ppjax.Tracker(ppjax.load_model(MODEL))`, one
capture at a time: the same predictions to 1e-9 in float64, validity included. The frozen predictor's side of
the same comparison is in test_export.py.
"""

from pathlib import Path

import numpy as np
import pytest

import ppjax
from ppjax import _cli, simulate

MODEL = Path(__file__).resolve().parents[1] / "data" / "params_mpi.json"
PLANE = np.array([1.0, 0.0, 0.0, 2.0])  # the MPI set's hitting plane
N_SHOTS = 3


@pytest.mark.slow  # compiles the four-mode filter twice (batch and stream)
def test_track_command_and_tracker_agree_on_a_calibrated_model(tmp_path, capsys):
    model = ppjax.load_model(MODEL)
    assert model.config.spin_prior_mean.shape == (4, 3)  # the case with spin modes
    shots = simulate(N_SHOTS, params=model.params, seed=3, rate_hz=180.0, spin_max=300.0, plane=PLANE)
    shots_file, out = tmp_path / "shots.npz", tmp_path / "pred.npz"
    ppjax.save_trajectories(shots, shots_file)
    assert _cli.main(["track", str(shots_file), "--params", str(MODEL), "--out", str(out)]) == 0
    capsys.readouterr()
    tracker = ppjax.Tracker(model, plane=PLANE)
    with np.load(out) as z:
        hit, hit_cov, valid = z["hit"], z["hit_cov"], z["hit_valid"]
        assert z["model"][()] == ppjax._model.model.model_json(model)
    assert valid.any(axis=1).all()  # every shot predicts: the comparison is not empty
    for i in range(N_SHOTS):
        tracker.reset()
        for k in np.flatnonzero(shots.mask[i]):
            pred = tracker.update(shots.t[i, k], shots.pos[i, k])
            assert bool(pred.valid) == bool(valid[i, k]), (i, k)
            if pred.valid:
                np.testing.assert_allclose(pred.hit, hit[i, k], rtol=0, atol=1e-9)
                np.testing.assert_allclose(pred.hit_cov, hit_cov[i, k], rtol=1e-9, atol=1e-12)
