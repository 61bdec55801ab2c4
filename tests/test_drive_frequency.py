"""The tail-beat frequency the model is driven at: the phase slope, not the mean of f."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.estimation import estimate_trial, synthetic_trial
from pipeline.estimation.tail_beat import drive_frequency
from pipeline.identification import experiment_from_frames
from tests.test_identification import _states


def test_slope_of_the_phase_ignores_how_f_converged():
    # a tail beating at 2 Hz whose filtered f started 0.1 Hz high and took 3 s to settle:
    # the mean of f is biased, the phase (which follows the data) is not
    t = np.arange(0, 20, 1 / 30)
    f_filtered = 2.0 + 0.1 * np.exp(-t / 1.0)
    phase = 2 * math.pi * 2.0 * t + 0.3 + np.random.default_rng(0).normal(0, 0.02, t.size)
    f, se = drive_frequency(t, phase, np.ones(t.size, bool))
    assert abs(f - 2.0) < 2e-4 < abs(float(np.mean(f_filtered)) - 2.0)
    assert 0 < se < 1e-3


def test_only_frames_with_a_measurement_count():
    t = np.arange(0, 10, 0.05)
    phase = 2 * math.pi * 1.5 * t
    ok = np.ones(t.size, bool)
    phase[:40] += 5.0  # frames without a lateral measurement: their phase is a prediction
    ok[:40] = False
    f, _ = drive_frequency(t, phase, ok)
    assert f == pytest.approx(1.5, abs=1e-9)
    assert drive_frequency(t[:2], phase[:2], ok[:2]) is None
    assert drive_frequency(t, np.full(t.size, np.nan), ok) is None


def test_estimation_summary_has_the_drive_frequency():
    trial = synthetic_trial(seed=1, noise_m=1e-3)
    res = estimate_trial(trial.tracks, commanded_frequency=2.0, trial_id="syn")
    assert abs(res.summary["f_tail_drive"] - 2.0) < 0.005
    assert res.summary["tail_beat"]["f_drive_se_hz"] > 0


def test_experiment_is_driven_at_the_drive_frequency_unless_told_otherwise():
    states, side, info = _states("JN1", 22, 10.0, 3, 4.0)
    summary = {"f_tail_drive": 1.75, "f_tail_mean": 1.76}
    assert experiment_from_frames(states, side, summary=summary).tail_beat_frequency == 1.75
    mean = experiment_from_frames(states, side, summary=summary, drive_frequency="mean")
    assert mean.tail_beat_frequency == 1.76
    # states made before the drive frequency existed: the mean, as before
    old = experiment_from_frames(states, side, summary={"f_tail_mean": 1.76})
    assert old.tail_beat_frequency == 1.76
