"""Tests of the estimation stage (pipeline.estimation): tracks in, states out.

Synthetic truth (pipeline.estimation.synthetic): straight swim at 0.4 m/s, 2 Hz lateral
head sway of 0.08 m/s and a 2f surge ripple, fin tip from
pipeline.model.kinematics.joint_positions with sinusoidal phi1..phi3, 1 mm Gaussian
noise, 12 isolated lost frames and a 5-frame gap.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from pipeline.contract import STATE_COLUMNS
from pipeline.estimation import (
    estimate_tail_beat,
    estimate_trial,
    lateral_displacement,
    main,
    nis_consistency,
    synthetic_trial,
    validate_tracks,
)
from pipeline.estimation import position_filter as pf
from pipeline.estimation import position_noise as pn
from pipeline.estimation.ml_noise import ML_OPTIONS
from pipeline.estimation.options import DEFAULTS, EstimationOptions, PriorOptions
from pipeline.io import PipelineError, read_csv

NOISE = 1e-3


@pytest.fixture(scope="module")
def trial():
    return synthetic_trial(seed=1, noise_m=NOISE)


@pytest.fixture(scope="module")
def result(trial):
    return estimate_trial(trial.tracks, commanded_frequency=2.0, trial_id="syn")


@pytest.fixture(scope="module")
def step_trial():
    return synthetic_trial(seed=2, f_tail=1.8, f_step=(10.0, 2.3))


@pytest.fixture(scope="module")
def step_result(step_trial):
    return estimate_trial(step_trial.tracks, trial_id="step")


def _rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2, axis=0))


# ---------------------------------------------------------------------------- accuracy
def test_velocity_rmse_below_goal(trial, result):
    rmse = _rmse(result.states[["vx", "vy"]], trial.truth[["vx", "vy"]])
    assert rmse.max() < 0.005, rmse


def test_velocity_std_is_calibrated(trial, result):
    """Not over-confident; conservative by up to 4x on this toy trial: its sway and
    surge have constant amplitudes, which the likelihood hardly tells from slowly
    drifting ones (NLL within 0.2 over phasor noise densities 1e-14..1e-10), so the
    phasor noise stays near its start value and the std allows for a drift the truth
    lacks.  (On the virtual tank's 48 trials the stds were ~2x too small instead, the
    tracker's error that the on-axis phasors absorb as motion; with the calibration of
    position_filter 1.4 / 1.6 for vx / vy.)"""
    err = result.states[["vx", "vy"]].to_numpy() - trial.truth[["vx", "vy"]].to_numpy()
    z = err / result.states[["vx_std", "vy_std"]].to_numpy()
    ratio = np.sqrt(np.mean(z**2, axis=0))
    assert np.all((ratio > 0.25) & (ratio < 2.0)), ratio


def test_position_close_to_truth(trial, result):
    rmse = _rmse(result.states[["x0", "y0"]], trial.truth[["x0", "y0"]])
    assert rmse.max() < NOISE  # smoothing beats the raw 1 mm noise


def test_ml_measurement_noise_within_30_percent(result):
    sigma = result.summary["position"]["noise"]["measurement_std_m"]
    assert abs(sigma - NOISE) / NOISE < 0.3, sigma


def test_nis_consistent(result):
    nis = result.summary["position"]["nis"]
    assert nis["consistent"], nis
    lo, hi = nis["bounds"]
    assert lo <= nis["mean"] <= hi
    assert result.summary["position"]["nis_verdict"] == "consistent"
    assert "nis_inconsistent" not in result.summary["flags"]


def test_nis_check_detects_wrong_noise():
    rng = np.random.default_rng(1)
    good = rng.chisquare(2, 500)  # a consistent filter's NIS (this draw is inside the 95 %)
    assert nis_consistency(good, 2)["consistent"]
    assert not nis_consistency(4.0 * good, 2)["consistent"]  # noise std underestimated x2


def test_f_tail_within_0p01_hz(trial, result):
    f = result.states["f_tail"].to_numpy()
    assert abs(result.summary["f_tail_mean"] - 2.0) < 0.01
    assert np.max(np.abs(f - trial.truth["f_tail"].to_numpy())) < 0.01
    assert np.all(result.states["f_tail_std"] > 0)
    assert abs(result.summary["welch_peak_hz"] - 2.0) < 0.01
    tb = result.summary["tail_beat"]
    assert tb["agrees_with_welch"] and tb["agrees_with_commanded"]
    assert not result.states["f_tail_flag"].any()


def test_frequency_step_is_tracked(step_trial, step_result):
    t = step_result.states["t"].to_numpy()
    f = step_result.states["f_tail"].to_numpy()
    truth = step_trial.truth["f_tail"].to_numpy()
    away = np.abs(t - 10.0) > 1.5
    assert np.max(np.abs(f - truth)[away]) < 0.05
    assert abs(np.mean(f[(t > 2) & (t < 8)]) - 1.8) < 0.01
    assert abs(np.mean(f[(t > 12) & (t < 18)]) - 2.3) < 0.01
    # the whole-trial Welch peak sits on one side: the other half is flagged
    assert step_result.states["f_tail_flag"].any()
    assert "f_tail_vs_welch" in step_result.summary["flags"]
    rmse = _rmse(step_result.states[["vx", "vy"]].to_numpy()[away],
                 step_trial.truth[["vx", "vy"]].to_numpy()[away])
    assert rmse.max() < 0.008, rmse


def test_commanded_frequency_disagreement_is_flagged(trial):
    res = estimate_trial(trial.tracks, commanded_frequency=28 / (4 * math.pi))  # 2.23 Hz
    assert "f_tail_vs_commanded" in res.summary["flags"]
    assert res.states["f_tail_flag"].all()
    assert res.summary["tail_beat"]["agrees_with_commanded"] is False


def test_harmonic_model_beats_plain_ca(trial, result):
    """The reason for the phasor states: plain CA misses the 0.005 m/s goal here."""
    plain = EstimationOptions.from_dict({"harmonics": {"n_harm": 0, "compare_ca": False}})
    ca = estimate_trial(trial.tracks, options=plain)
    rmse_ca = _rmse(ca.states[["vx", "vy"]], trial.truth[["vx", "vy"]])
    rmse = _rmse(result.states[["vx", "vy"]], trial.truth[["vx", "vy"]])
    assert rmse_ca.max() > 0.005
    assert rmse.max() < 0.6 * rmse_ca.max()
    assert ca.summary["position"]["model"] == "ca"
    assert result.summary["position"]["ca_only"]["delta_aic_vs_harmonic"] > 100


# ---------------------------------------------------------------------------- lost frames
def test_lost_frames_are_counted_and_predicted(trial, result):
    lost = (trial.tracks["quality"] != "ok").to_numpy()
    s = result.states
    assert result.summary["n_lost"] == int(lost.sum()) == 17
    assert result.summary["longest_gap_frames"] == 5
    np.testing.assert_array_equal(s["lost"].to_numpy(), lost)
    assert s[["vx", "vy", "x0", "y0", "f_tail"]].notna().all().all()
    assert s["nis"][lost].isna().all()
    # the middle of the 5-frame gap (frames 150..154) is less certain than its edges
    assert s["x0_std"].iloc[152] > 1.01 * s["x0_std"].iloc[148]
    assert s["x0_std"][lost].mean() > s["x0_std"][~lost].mean()
    assert s["vx_std"][lost].mean() > s["vx_std"][~lost].mean()


def test_long_gap_is_bridged_with_growing_std():
    # 1 s without measurement, slowly varying speed (so the motion is not deterministic)
    syn = synthetic_trial(seed=3, n_lost=0, gap=(300, 30), speed_wobble=0.05)
    res = estimate_trial(syn.tracks)
    s = res.states
    assert res.summary["longest_gap_frames"] == 30
    assert s["x0_std"].iloc[315] > 2 * s["x0_std"].iloc[290]  # position: widest mid-gap
    for col in ("vx_std", "vy_std"):  # velocity: least known near the gap's ends
        assert s[col].iloc[300:330].max() > 1.2 * s[col].iloc[290], col
    inside = slice(300, 330)
    err = s[["vx", "vy"]].iloc[inside].to_numpy() - syn.truth[["vx", "vy"]].iloc[inside].to_numpy()
    assert np.sqrt(np.mean(err**2)) < 0.01
    # honest uncertainty: errors inside the gap within ~3 sigma
    assert np.all(np.abs(err) < 4 * s[["vx_std", "vy_std"]].iloc[inside].to_numpy())


def test_outliers_are_rejected(trial):
    tr = trial.tracks.copy()
    tr.loc[[100, 220, 221, 400], "x0"] += 0.03  # 3 cm mis-detections
    res = estimate_trial(tr)
    assert res.summary["n_rejected"] == 4
    assert res.states["rejected"].sum() == 4
    assert abs(res.summary["position"]["noise"]["measurement_std_m"] - NOISE) < 0.3 * NOISE
    rmse = _rmse(res.states[["vx", "vy"]], trial.truth[["vx", "vy"]])
    assert rmse.max() < 0.005


def test_irregular_time_steps(trial):
    keep = np.ones(len(trial.tracks), bool)
    keep[[50, 51, 300, 301, 302, 450]] = False  # frames missing from the file
    res = estimate_trial(trial.tracks[keep].reset_index(drop=True))
    truth = trial.truth[keep]
    rmse = _rmse(res.states[["vx", "vy"]], truth[["vx", "vy"]])
    assert len(res.states) == keep.sum()
    assert rmse.max() < 0.005


def test_no_fin_tip_falls_back_to_ca(trial):
    tr = trial.tracks.copy()
    tr[["xt", "yt"]] = np.nan
    res = estimate_trial(tr)
    assert res.states["f_tail"].isna().all()
    assert "tail_beat_unavailable" in res.summary["flags"]
    assert res.summary["position"]["model"] == "ca"
    assert res.states[["vx", "vy"]].notna().all().all()


# ---------------------------------------------------------------------------- internals
def test_kernel_likelihood_equals_filterpy(result):
    """The compiled likelihood used by the ML fit is that of the filterpy filters."""
    assert result.position.noise.nll == pytest.approx(result.position.extra["nll_filterpy"],
                                                      rel=1e-9)
    assert result.tail.noise.nll == pytest.approx(result.tail.extra["nll_filterpy"],
                                                  rel=1e-9)


def test_ukf_agrees_with_ekf(trial, result):
    lat = lateral_displacement(*(trial.tracks[c] for c in ("x0", "y0", "theta0", "xt", "yt")))
    ok = (trial.tracks["quality"] == "ok").to_numpy()
    ukf = estimate_tail_beat(trial.tracks["t"].to_numpy(), lat, ok, method="ukf")
    assert abs(np.mean(ukf.f) - result.summary["f_tail_mean"]) < 1e-3
    assert abs(np.mean(ukf.f) - 2.0) < 0.01


def test_lateral_displacement_sign():
    # heading +y, tip 0.3 m behind and 0.1 m to the fish's left (-x): lateral +0.1
    assert lateral_displacement(0.0, 0.0, np.pi / 2, -0.1, -0.3) == pytest.approx(0.1)


def test_harmonic_selection_reports_tests(result):
    tests = result.position.extra["harmonic_tests"]
    # fitted with f, 2f, 3f (AUTO_MAX_HARMONICS), 3f tested first, dropped top down
    assert tests[0]["harmonic"] == DEFAULTS.harmonics.auto_max == 3
    assert result.position.noise.n_harm == 3 - sum(not t["added"] for t in tests)
    assert all(t["threshold"] == pn.HARMONIC_F_THRESHOLD for t in tests)
    assert result.summary["position"]["model"].startswith("ca+harmonic(f,2f")


def test_surge_overtone_needs_its_own_phasor():
    """A head surge at 4f is a line of the states' error unless the model has a 4f phasor.

    The virtual tank's head surges at 4f too (0.6-3.6 mm/s of Vx): the default model
    (phasors up to 3f) reads none of it out, so its velocity error carries the whole
    overtone; with ``n_harm=4`` the symmetric read-out carries it along the body and
    keeps the lateral 4f phasor out (docs/decisions/estimation-4f-surge.md).
    """
    from pipeline.bench.measurement import harmonic_amplitudes

    ripple4, h = 0.004, 0.3
    syn = synthetic_trial(seed=4, duration=12.0, heading=h, noise_m=1e-4,
                          vx_ripple4=ripple4, n_lost=0, gap=None)  # fmt: skip
    t = syn.truth["t"].to_numpy()
    steady = t >= 3.0
    lines = {}
    for n in (3, 4):
        opts = EstimationOptions.from_dict({"harmonics": {"n_harm": n, "compare_ca": False}})
        states = estimate_trial(syn.tracks, trial_id="surge4", options=opts).states
        e = states[["vx", "vy"]].to_numpy() - syn.truth[["vx", "vy"]].to_numpy()
        along = e[:, 0] * np.cos(h) + e[:, 1] * np.sin(h)
        lateral = -e[:, 0] * np.sin(h) + e[:, 1] * np.cos(h)
        lines[n] = [harmonic_amplitudes(t[steady], x[steady], 2.0)[4] for x in (along, lateral)]
    assert lines[3][0] > 0.9 * ripple4  # the overtone is missing from the states
    assert lines[4][0] < 0.4 * ripple4  # ... and read out with its phasor
    assert max(lines[3][1], lines[4][1]) < 0.05 * ripple4  # nothing across the body


def test_cost_invariants(trial, monkeypatch):
    """What the run time rests on, without timing it (speed lives in the benchmark).

    Two things made the stage slow before: idle OpenBLAS threads spinning around the
    small-matrix filters (BLAS must be pinned to one thread while estimating), and a
    noise fit wandering over the flat likelihood (the optimiser must converge in a few
    dozen evaluations of the compiled filter, far below its cap).
    """
    from threadpoolctl import threadpool_info

    from pipeline.estimation import core

    seen: list[int] = []
    inner = core.estimate_positions

    def spy(*args, **kwargs):
        seen.extend(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")
        return inner(*args, **kwargs)

    monkeypatch.setattr(core, "estimate_positions", spy)
    res = estimate_trial(trial.tracks, commanded_frequency=2.0, trial_id="syn")
    assert seen and max(seen) == 1, seen
    noise = res.summary["position"]["noise"]
    assert noise["converged"]
    n_params = 2 + len(noise["q_harmonic_m2_s"])
    cap = ML_OPTIONS["maxiter"] * (n_params + 1)
    assert noise["n_evals"] <= 0.5 * cap, (noise["n_evals"], cap)


def test_plot_and_to_pandas(result):
    fig = result.plot()
    assert len(fig.axes) == 3
    df = result.to_pandas()
    assert df is not result.states and df.equals(result.states)


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.iloc[0:0], "no rows"),
        (lambda d: d.drop(columns=["theta0"]), "missing column"),
        (lambda d: d.assign(t=d["t"].where(d.index != 5, np.nan)), "NaN"),
        (lambda d: d.assign(t=d["t"].where(d.index != 5, 0.0)), "strictly increasing"),
        (lambda d: d.assign(quality=d["quality"].where(d.index != 3, "great")), "unknown quality"),
        (lambda d: d.assign(x0=d["x0"].astype(object).where(d.index != 3, "abc")), "non-numeric"),
        (lambda d: d.assign(quality="lost"), "only 0 of"),
        (lambda d: d.assign(quality=np.where(d.index % 10 == 0, "ok", "lost")), "20%"),
        (lambda d: d.iloc[:8], "need >= 10"),
    ],
)
def test_bad_tracks_raise_one_line_error(trial, mutate, message):
    bad = mutate(trial.tracks.copy())
    with pytest.raises(PipelineError) as exc:
        validate_tracks(bad, source="tracks/T.csv")
    text = str(exc.value)
    assert message in text and "tracks/T.csv" in text and "fix:" in text
    assert "\n" not in text


def test_nan_coordinates_in_ok_rows_are_missing(trial):
    tr = trial.tracks.copy()
    tr.loc[[40, 41], "x0"] = np.nan  # quality says ok, but no coordinate
    res = estimate_trial(tr)
    assert res.states["lost"].iloc[40] and res.states["lost"].iloc[41]
    assert res.summary["nan_coordinates_in_ok_rows"] == 2


# ---------------------------------------------------------------------------- CLI
def _sidecar(trial_id: str, omega: float) -> dict:
    return {
        "trial_id": trial_id,
        "joint": "JN1",
        "ks_gmm_per_deg": 100.0,
        "omega": omega,
        "xi_deg": 70.0,
        "calibration": {"tank_corners_px": [[10, 810], [1010, 810], [1010, 10], [10, 10]]},
    }


def test_cli_writes_states_and_summary(tmp_path, trial, capsys):
    tracks = tmp_path / "tracks"
    videos = tmp_path / "videos"
    out = tmp_path / "states"
    tracks.mkdir()
    videos.mkdir()
    trial.tracks.to_csv(tracks / "A.csv", index=False)
    (videos / "A.json").write_text(json.dumps(_sidecar("A", 8 * math.pi)))  # 2.0 Hz
    assert main(["--tracks", str(tracks), "--videos", str(videos), "--out", str(out)]) == 0
    states = read_csv(out / "A.csv")
    assert list(states.columns[: len(STATE_COLUMNS)]) == list(STATE_COLUMNS)
    assert (out / "A.csv").read_text().startswith("# package:")
    summary = json.loads((out / "A.json").read_text())
    assert summary["commanded_frequency_hz"] == pytest.approx(2.0)
    assert summary["commanded"]["omega"] == pytest.approx(8 * math.pi)
    assert summary["tail_beat"]["agrees_with_commanded"] is True
    assert summary["n_lost"] == 17
    assert "provenance" in summary
    assert sorted(p.name for p in out.iterdir()) == ["A.csv", "A.json"]  # no temp files


def test_cli_failures_continue_and_leave_nothing(tmp_path, trial, capsys):
    tracks = tmp_path / "tracks"
    videos = tmp_path / "videos"
    out = tmp_path / "states"
    tracks.mkdir()
    videos.mkdir()
    trial.tracks.to_csv(tracks / "good.csv", index=False)
    trial.tracks.iloc[::-1].to_csv(tracks / "reversed.csv", index=False)
    (tracks / "empty.csv").write_text("")
    trial.tracks.to_csv(tracks / "badside.csv", index=False)
    side = _sidecar("badside", 25.0)
    del side["omega"]
    (videos / "badside.json").write_text(json.dumps(side))
    code = main(["--tracks", str(tracks), "--videos", str(videos), "--out", str(out),
                 "good", "missing", "reversed", "empty", "badside"])
    err = capsys.readouterr().err
    assert code == 1
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 4
    assert any("missing.csv" in ln and "not found" in ln for ln in lines)
    assert any("reversed.csv" in ln and "strictly increasing" in ln for ln in lines)
    assert any("empty.csv" in ln and "empty" in ln for ln in lines)
    assert any("badside.json" in ln and "omega" in ln for ln in lines)
    # states for the good trial only; a failure record (pipeline.status) for each other
    assert sorted(p.name for p in out.iterdir() if p.suffix != ".error") == [
        "good.csv", "good.json"]
    assert {p.stem for p in out.glob("*.error")} == {"missing", "reversed", "empty", "badside"}
    summary = json.loads((out / "good.json").read_text())
    assert "no_sidecar" in summary["flags"]


def test_cli_missing_file_only_writes_nothing(tmp_path, capsys):
    out = tmp_path / "states"
    code = main(["--tracks", str(tmp_path / "tracks"), "--out", str(out), "T1"])
    assert code == 1
    assert "T1.csv" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["T1.error"]  # the failure record only


def test_cli_empty_tracks_folder(tmp_path, capsys):
    (tmp_path / "tracks").mkdir()
    code = main(["--tracks", str(tmp_path / "tracks"), "--out", str(tmp_path / "s")])
    assert code == 1
    assert "no <trial_id>.csv" in capsys.readouterr().err


def test_states_frame_is_contract_shaped(result):
    s = result.states
    assert list(s.columns[: len(STATE_COLUMNS)]) == list(STATE_COLUMNS)
    assert isinstance(s, pd.DataFrame) and len(s) == 600
    assert np.all(np.diff(s["t"]) > 0)
    assert (s[[c for c in STATE_COLUMNS if c.endswith("_std")]] > 0).all().all()


def _from_rest(seconds: float = 8.0, fps: float = 30.0, hidden_s: float = 1.5, seed: int = 4):
    """A robot that starts from rest (smooth ramp to 0.3 m/s over 2 s), first hidden."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * fps)) / fps
    ramp = 2.0
    v = np.where(t < ramp, 0.3 * (t / ramp) ** 2 * (3 - 2 * t / ramp), 0.3)
    x = 1.0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) / fps)])
    z = np.c_[x, np.full_like(x, 2.0)] + rng.normal(0, 1e-3, (len(t), 2))
    ok = t >= hidden_s
    z[~ok] = np.nan
    return t, z, ok, v


def test_track_starting_hidden_uses_rest_prior():
    """A track that begins with a gap (robot under glare at the start): the velocity in
    the unobserved lead-in is anchored by the trial's start from rest, instead of the
    first measured acceleration extrapolated backwards."""

    t, z, ok, v = _from_rest()
    lead = ~ok
    est = pf.estimate_positions(t, z, ok, None)
    err = np.sqrt(np.mean((est.vel[lead, 0] - v[lead]) ** 2))
    # (the lead-in is unobserved: a smooth ramp from 0, not the truth's exact shape)
    assert abs(est.vel[0, 0]) < 0.04
    assert err < 0.07
    # the same data with the diffuse start: the lead-in is extrapolated
    never = PriorOptions(rest_min_gap=10**9)
    diffuse = pf.estimate_positions(t, z, ok, None, prior=never)
    err_d = np.sqrt(np.mean((diffuse.vel[lead, 0] - v[lead]) ** 2))
    assert err_d > 2 * err
    # where the data start at frame 0 the prior stays diffuse: same result either way
    ok_all = np.ones_like(ok)
    z_all = np.c_[1.0 + np.cumsum(v) / 30.0, np.full(len(t), 2.0)]
    a = pf.estimate_positions(t, z_all, ok_all, None, prior=never)
    b = pf.estimate_positions(t, z_all, ok_all, None)
    np.testing.assert_allclose(a.vel, b.vel)


def test_frames_next_to_a_reflection_stretch_are_not_trusted(trial):
    """Glare creeps over the robot: frames 200-229 are ``reflection``; the ``ok`` frames
    within ``reflection_guard_s`` of them are predict-only steps too (counted as lost),
    frames farther away are still measurements, and ``reflection_guard_s=0`` uses
    them all (the gain is a benchmark figure, docs/decisions/estimation-reflection-guard.md:
    gradual glare onsets are not reproduced by this toy trial)."""
    guard = DEFAULTS.measurements.reflection_guard_s

    tracks = trial.tracks.copy()
    q = tracks["quality"].to_numpy().copy()
    q[200:230] = "reflection"
    tracks["quality"] = q
    t = tracks["t"].to_numpy()
    near = (np.abs(t - t[200]) <= guard + 1e-9) | (np.abs(t - t[229]) <= guard + 1e-9)
    near &= q == "ok"
    assert near.sum() >= 6
    guarded = estimate_trial(tracks, trial_id="g")
    unguarded = EstimationOptions.from_dict({"measurements": {"reflection_guard_s": 0.0}})
    plain = estimate_trial(tracks, trial_id="p", options=unguarded)
    lost_g = guarded.states["lost"].to_numpy()
    lost_p = plain.states["lost"].to_numpy()
    assert lost_g[near].all()
    assert lost_g[200:230].all() and lost_p[200:230].all()
    assert lost_p[near].sum() <= 1  # only the filter's own outlier gate, if at all
    far = np.ones(len(q), bool)
    far[150:280] = False
    np.testing.assert_array_equal(lost_g[far], lost_p[far])
    assert guarded.summary["n_lost"] == int(lost_g.sum())


# ----------------------------------------------------------------------------- options
def test_noise_spec_fixes_and_bounds_the_fits(trial):
    """A fixed noise value is used as given, a bound is kept, a bad spec names its key."""
    opts = EstimationOptions.from_dict({"noise": {
        "position": {"r_along": {"bounds": [1e-10, 2.5e-3], "fixed": 4e-6},
                     "q_jerk": {"bounds": [1e-3, 1e-1]}},
        "tail": {"q_f": {"bounds": [1e-10, 1.0], "fixed": 1e-4}}}})
    res = estimate_trial(trial.tracks, commanded_frequency=2.0, options=opts)
    noise = res.position.noise
    assert noise.measurement_std_along == pytest.approx(2e-3)
    assert 1e-3 <= noise.q_jerk <= 1e-1
    assert "r_along" not in noise.at_bound
    assert res.tail.noise.q_f == pytest.approx(1e-4)
    free = estimate_trial(trial.tracks, commanded_frequency=2.0)
    assert free.position.noise.measurement_std_along != pytest.approx(2e-3, rel=1e-3)
    with pytest.raises(PipelineError, match="noise.position.q_jerk"):
        EstimationOptions.from_dict({"noise": {"position": {"q_jerk": {"bounds": [1, 0.5]}}}})


def test_cli_options_file_flags_on_top_and_provenance(tmp_path, trial, capsys):
    tracks = tmp_path / "tracks"
    tracks.mkdir()
    trial.tracks.to_csv(tracks / "A.csv", index=False)
    opts = tmp_path / "est.json"
    opts.write_text(json.dumps({"harmonics": {"n_harm": 0}, "tail_beat": {"tol_hz": 0.2}}))
    base = ["--tracks", str(tracks), "--videos", str(tmp_path / "none"), "--options", str(opts)]
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    summary = json.loads((tmp_path / "a" / "A.json").read_text())
    assert summary["position"]["model"] == "ca"
    assert summary["tail_beat"]["tolerance_hz"] == 0.2
    assert summary["provenance"]["parameters"]["options"]["harmonics"]["n_harm"] == 0
    assert main([*base, "--out", str(tmp_path / "b"), "--harmonics", "2"]) == 0
    summary = json.loads((tmp_path / "b" / "A.json").read_text())
    assert summary["position"]["model"] == "ca+harmonic(f,2f)"
    capsys.readouterr()
    assert main(["--print-options"]) == 0
    printed = tmp_path / "defaults.yaml"
    printed.write_text(capsys.readouterr().out)
    assert EstimationOptions.load(printed) == EstimationOptions()
