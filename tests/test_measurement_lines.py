"""The state-space route's gait-locked lines: drawn as measured, and allowed for."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from pipeline.bench.measurement import harmonic_amplitudes
from pipeline.synth.measurement import (
    TYPICAL_LINES_MM_S,
    MeasurementErrorModel,
    gait_locked_lines,
    states_from_truth,
)


def _truth(f: float = 1.4, duration: float = 20.0) -> pd.DataFrame:
    t = np.arange(0.0, duration, 1 / 30)
    z = np.zeros_like(t)
    return pd.DataFrame({"t": t, "x0": z, "y0": z, "vx": z + 0.1, "vy": z,
                         "f_tail": z + f, "theta0": z})


def test_lines_sit_at_the_tail_beat_harmonics_with_the_stated_amplitudes():
    lines = {"vx": {"2f": {"median": 2.0, "max": 2.0}}, "vy": {"3f": {"median": 1.0,
                                                                     "max": 1.0}}}
    tr = _truth()
    drawn = gait_locked_lines(tr, lines, np.random.default_rng(4))
    t = tr.t.to_numpy()
    ax = harmonic_amplitudes(t, drawn["vx"], 1.4)
    ay = harmonic_amplitudes(t, drawn["vy"], 1.4)
    assert ax[2] == pytest.approx(2e-3, rel=1e-3)  # no spread: exactly the median
    assert ay[3] == pytest.approx(1e-3, rel=1e-3)
    assert max(ax[1], ax[3], ax[4], ay[1], ay[2], ay[4]) < 1e-6


def test_amplitudes_spread_between_median_and_max():
    tr = _truth(duration=6.0)
    amps = [harmonic_amplitudes(tr.t.to_numpy(), gait_locked_lines(
        tr, TYPICAL_LINES_MM_S, np.random.default_rng(s))["vx"], 1.4)[2] for s in range(200)]
    med = TYPICAL_LINES_MM_S["vx"]["2f"]["median"] * 1e-3
    assert np.median(amps) == pytest.approx(med, rel=0.15)
    assert med < np.max(amps) < 3 * TYPICAL_LINES_MM_S["vx"]["2f"]["max"] * 1e-3


def test_states_without_lines_are_unchanged_by_the_option():
    tr = _truth()
    a = states_from_truth(tr, model=MeasurementErrorModel(), seed=2)
    b = states_from_truth(tr, model=MeasurementErrorModel(harmonic_lines_mm_s=TYPICAL_LINES_MM_S),
                          seed=2)
    # the broadband noise is the same draw; only the lines are added
    pd.testing.assert_series_equal(a.x0, b.x0)
    d = (b.vx - a.vx).to_numpy()
    amp = harmonic_amplitudes(tr.t.to_numpy(), d, 1.4)
    assert np.sqrt(np.mean(d**2)) > 5e-4 and max(amp.values()) > 5e-4


def test_allowance_is_the_quantile_of_the_amplitude_law():
    m = MeasurementErrorModel(harmonic_lines_mm_s=TYPICAL_LINES_MM_S)
    al = m.line_allowance(0.9)["allowance"]
    for s, per in TYPICAL_LINES_MM_S.items():
        for k, st in per.items():
            v = al[s][k[:-1]]
            assert st["median"] * 1e-3 < v < st["max"] * 1e-3
    assert MeasurementErrorModel().line_allowance() is None


def test_from_bench_prefers_the_measured_lines(tmp_path):
    measured = {s: {f"{k}f": {"median": 0.1 * k, "max": 0.3 * k} for k in range(1, 5)}
                for s in ("vx", "vy")}
    p = tmp_path / "vision.json"
    p.write_text(json.dumps({"error_model": {"velocity_std": 0.004},
                             "measurement": {"gait_locked_error_mm_s": measured}}))
    m = MeasurementErrorModel.from_bench(p, default_lines=TYPICAL_LINES_MM_S)
    assert m.velocity_std == 0.004 and m.harmonic_lines_mm_s == measured
    p.write_text(json.dumps({"error_model": {"velocity_std": 0.004}}))
    assert MeasurementErrorModel.from_bench(
        p, default_lines=TYPICAL_LINES_MM_S).harmonic_lines_mm_s == TYPICAL_LINES_MM_S
    assert MeasurementErrorModel.from_bench(tmp_path / "absent.json").harmonic_lines_mm_s is None
    assert math.isclose(MeasurementErrorModel.from_bench(tmp_path / "absent.json").velocity_std,
                        MeasurementErrorModel().velocity_std)


@pytest.mark.parametrize("case,expected", [("none", None),
                                           ("cpg_start_ramp", ("vx", "start-up"))])
def test_mismatch_reference_names_the_true_model_form_difference(tmp_path, case, expected):
    """The "where" reference of a mismatch folder (noise-free truth against the model
    with the true coefficients) is empty for the control and leads with the start-up
    for a CPG that ramps up instead of starting at full amplitude."""
    from pipeline.bench.mismatch import CASES, make_states
    from pipeline.bench.mismatch_gap import _label, expected_features, noise_free
    from pipeline.gap.metrics import noise_floor
    from pipeline.identification import load_experiments
    from pipeline.model.params import FishParams

    states = make_states(tmp_path, CASES[case], (("JN1", 28, 70), ("JN3", 22, 10)),
                         duration=6.0)
    exps, _ = load_experiments(states, tmp_path)
    clean = noise_free(exps, tmp_path / "truth")
    lead = expected_features(clean, FishParams().hydro.values("identified"),
                             noise_floor(exps))
    assert (_label(lead[0]) if lead else None) == expected
