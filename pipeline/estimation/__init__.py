"""Estimation stage: tracks in, Kalman states out.

Public API
----------
* :func:`estimate_trial` -- pure function, tracks DataFrame -> :class:`EstimationResult`
  (``.states``, ``.summary``, ``.to_pandas()``, ``.plot()``).
* :func:`validate_tracks` -- contract checks of a tracks table.
* :mod:`~pipeline.estimation.position_filter` -- head-CM Kalman filter / RTS smoother
  (:func:`estimate_positions`, :func:`run_position_filter`); its model
  (:mod:`~.position_model`), maximum-likelihood noise (:mod:`~.position_noise`,
  :func:`fit_position_noise`), read-out stds (:mod:`~.std_calibration`) and innovation
  tests (:mod:`~.consistency`, :func:`nis_consistency`).
* :mod:`~pipeline.estimation.tail_beat` -- tail-beat frequency EKF/UKF
  (:func:`estimate_tail_beat`); its signal (:mod:`~.tail_signal`:
  :func:`lateral_displacement`, :func:`welch_peak`).
* :func:`main` -- the command line, ``python -m pipeline.estimation --help``.
* :func:`synthetic_trial` -- tracks with known truth, for tests and benchmarks.
"""

from pipeline.estimation.cli import main
from pipeline.estimation.consistency import nis_consistency
from pipeline.estimation.core import EstimationResult, estimate_trial, validate_tracks
from pipeline.estimation.position_filter import (
    PositionEstimate,
    estimate_positions,
    run_position_filter,
)
from pipeline.estimation.position_model import PositionNoise
from pipeline.estimation.position_noise import fit_position_noise
from pipeline.estimation.synthetic import SyntheticTrial, synthetic_trial
from pipeline.estimation.tail_beat import TailBeatEstimate, estimate_tail_beat
from pipeline.estimation.tail_signal import lateral_displacement, welch_peak

__all__ = [
    "EstimationResult",
    "PositionEstimate",
    "PositionNoise",
    "SyntheticTrial",
    "TailBeatEstimate",
    "estimate_positions",
    "estimate_tail_beat",
    "estimate_trial",
    "fit_position_noise",
    "lateral_displacement",
    "main",
    "nis_consistency",
    "run_position_filter",
    "synthetic_trial",
    "validate_tracks",
    "welch_peak",
]
