"""Grey-box identification: truth recovery, identifiability report, error paths."""

import dataclasses
import json

import numpy as np
import pytest

from pipeline.identification import (
    Experiment,
    GreyBoxIdentifier,
    experiment_from_frames,
    fit_percent,
    select_identification,
)
from pipeline.identification.cli import main as ident_main
from pipeline.identification.options import BootstrapOptions, FitOptions, ParallelOptions
from pipeline.io import PipelineError, atomic_write_csv
from pipeline.model.params import FishParams
from pipeline.synth.generate import RenderSettings, make_trial
from pipeline.synth.measurement import states_from_truth
from pipeline.synth.trials import TrialSpec, simulate_trial, truth_at_frames

P = FishParams()
TRUE = P.hydro.values()


def _states(joint, omega, xi, seed, duration, role="validation", trial_id=None):
    """A simulated trial's states table (truth + drawn errors), its sidecar and info."""
    from pipeline.contract import Sidecar

    spec = TrialSpec(trial_id=trial_id or f"{joint}_w{omega}_xi{xi}", joint=joint,
                     omega=omega, xi_deg=xi, seed=seed)
    dense, info = simulate_trial(spec, max_duration_s=duration)
    states = states_from_truth(truth_at_frames(dense, 30.0), seed=seed)
    side = Sidecar.model_validate({
        "trial_id": spec.trial_id, "joint": joint,
        "ks_gmm_per_deg": P.joint(joint).ks_gmm_per_deg, "omega": omega, "xi_deg": xi,
        "calibration": {"homography": np.eye(3).tolist()}, "role": role})
    return states, side, info


def _experiment(joint, omega, xi, seed, duration=12.0, role="validation"):
    states, side, info = _states(joint, omega, xi, seed, duration, role)
    return experiment_from_frames(states, side, summary={"f_tail_mean": info[
        "tail_beat_frequency"]}, source=side.trial_id)


@pytest.fixture(scope="module")
def ident_exp():
    return _experiment("JN1", 28, 70.0, 11, role="identification")


@pytest.fixture(scope="module")
def fitted(ident_exp):
    return GreyBoxIdentifier().fit([ident_exp])


def test_recovers_identifiable_coefficients(fitted):
    rep = fitted.report_
    assert fitted.success_
    assert "cd3" in rep["identifiable"]
    for name in rep["identifiable"]:
        assert fitted.coef_[name] == pytest.approx(TRUE[name], rel=0.10), name




def test_fit_percent_and_predict(fitted, ident_exp):
    pred = fitted.predict(ident_exp)
    assert fit_percent(ident_exp.outputs["vx"], pred.vx.to_numpy()) > 85
    rms = np.sqrt(np.mean((pred.vx - ident_exp.outputs["vx"]) ** 2))
    assert rms < 2 * 0.003  # about the injected measurement noise


def test_identifiability_report_flags_lower_bound_frictions(fitted):
    rep = fitted.report_
    # the paper's cf = 0.01 at their lower bound: reported at the bound, without a std
    for name in rep["at_lower_bound"]:
        assert fitted.coef_std_[name] is None
    assert {"cf12", "cf3"} & set(rep["at_lower_bound"] + [
        n for d in rep["flat_directions"] for n in ("cf12", "cf3") if n in d["combination"]])
    assert rep["label"].startswith("local")
    corr = fitted.coef_corr_["cd3"]["cd3"]
    assert corr == pytest.approx(1.0)


def test_fixed_coefficients_stay_fixed(ident_exp):
    fit = FitOptions(free=("cd3", "cma"), start=TRUE | {"cd3": 3.0})
    est = GreyBoxIdentifier(fit).fit([ident_exp])
    assert set(est.coef_) == {"cd3", "cma"}
    assert est.coefficients_["cd0"] == 5.69
    assert est.coef_["cd3"] == pytest.approx(TRUE["cd3"], rel=0.1)


def test_start_on_bound_moved_inside_with_message(ident_exp):
    fit = FitOptions(free=("cd3",), start={"cd3": 0.1}, max_nfev=3)
    est = GreyBoxIdentifier(fit).fit([ident_exp])
    assert any("cd3" in m and "moved" in m for m in est.messages_)
    assert est.start_[0] > 0.1


def test_joint_fit_of_two_experiments(ident_exp):
    other = _experiment("JN4", 22, 10.0, 12, duration=8.0)
    fit = FitOptions(free=("cd3", "cd0"), start=TRUE | {"cd3": 3.0, "cd0": 3.0})
    est = GreyBoxIdentifier(fit).fit([ident_exp, other])
    assert est.coef_["cd3"] == pytest.approx(TRUE["cd3"], rel=0.1)
    assert set(est.report_["per_experiment"]) == {ident_exp.trial_id, other.trial_id}


def test_diverging_simulation_is_penalised_not_fatal(ident_exp):
    est = GreyBoxIdentifier(FitOptions(free=("cd3",), bounds={"cd3": (-60.0, 15.0)},
                                       start={"cd3": -55.0}, max_nfev=4))
    est.fit([ident_exp])
    assert est.history_.n_diverged > 0
    assert np.isfinite(est.cost_)
    assert not est.success_


def test_bad_coefficients_rejected(ident_exp):
    with pytest.raises(ValueError, match="cxx"):
        GreyBoxIdentifier(FitOptions(free=("cxx",))).fit([ident_exp])
    with pytest.raises(ValueError, match="cd0"):
        GreyBoxIdentifier(FitOptions(free=("cd3",), start={"cd0": 99.0})).fit([ident_exp])


def test_no_identification_trial_lists_available():
    e = Experiment("JN2_w20_xi70", "JN2", 200.0, 70.0, 1.6, np.arange(30) / 30,
                   {}, {}, (0, 0, 0))
    with pytest.raises(PipelineError, match="available: JN2_w20_xi70"):
        select_identification([e])


def test_cli_end_to_end_and_errors(tmp_path):
    videos, states = tmp_path / "v", tmp_path / "s"
    spec = TrialSpec(trial_id="JN1_w28_xi70", joint="JN1", omega=28, xi_deg=70, seed=21)
    make_trial(spec, videos, settings=RenderSettings(width=320, height=256), render=False,
               max_duration_s=8.0)
    import pandas as pd

    truth = pd.read_csv(videos / "truth" / "JN1_w28_xi70.csv", comment="#")
    atomic_write_csv(states / "JN1_w28_xi70.csv", states_from_truth(truth, seed=1))
    out = tmp_path / "params.json"
    rc = ident_main(["--states", str(states), "--videos", str(videos), "--out", str(out),
                     "--free", "cd3", "cd0", "--start", "cma=0.06", "cIa=0.1", "cf0=0.01",
                     "cf12=0.01", "cf3=0.01", "cd12=0.014"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["coefficients"]["cd3"] == pytest.approx(TRUE["cd3"], rel=0.15)
    assert data["converged"] and "provenance" in data and "bounds" in data
    # no identification trial
    (videos / "JN1_w28_xi70.json").rename(videos / "JN2_w20_xi70.json")
    assert ident_main(["--states", str(states), "--videos", str(videos),
                       "--out", str(tmp_path / "p2.json")]) == 2
    assert not (tmp_path / "p2.json").exists()


def test_parallel_fit_on_dask_matches_serial(ident_exp):
    other = _experiment("JN4", 22, 10.0, 12, duration=6.0)
    fit = FitOptions(free=("cd3",), start=TRUE | {"cd3": 3.0}, max_nfev=6)
    serial = GreyBoxIdentifier(fit).fit([ident_exp, other])
    dask = GreyBoxIdentifier(fit, parallel=ParallelOptions(scheduler="inprocess", workers=2)).fit(
        [ident_exp, other])
    assert dask.coef_["cd3"] == pytest.approx(serial.coef_["cd3"], rel=1e-9)


# ----------------------------------------------------------------------------- bootstrap
def test_get_params_round_trips(fitted):
    clone = GreyBoxIdentifier(**fitted.get_params())
    assert clone.get_params() == fitted.get_params()


def test_block_bootstrap_interval_covers_truth_and_is_honest(ident_exp):
    from pipeline.identification.bootstrap import bootstrap

    fit = FitOptions(free=("cd3", "cd0"), start=TRUE | {"cd3": 3.0, "cd0": 3.0})
    est = GreyBoxIdentifier(fit).fit([ident_exp])
    boot = bootstrap(est, [ident_exp], BootstrapOptions(replicates=12, random_state=1))
    assert boot.method == "blocks" and boot.samples.shape == (12, 2)
    assert boot.n_failed == 0
    lo, hi = boot.interval["cd3"]
    # the spread is real (the replicates differ) and the interval holds the fit and truth
    assert boot.std["cd3"] > 0
    assert lo <= est.coef_["cd3"] <= hi
    width = hi - lo
    assert lo - width <= TRUE["cd3"] <= hi + width
    # the original estimator is untouched and the summary is JSON-ready
    assert est.coef_["cd3"] == pytest.approx(est.x_[0])
    d = boot.to_dict()
    json.dumps(d)
    assert set(d["interval"]) == {"cd3", "cd0"}
    assert list(boot.to_pandas().columns) == ["cd3", "cd0"]


def test_bootstrap_over_trials_resamples_experiments(ident_exp):
    from pipeline.identification.bootstrap import bootstrap

    others = [_experiment("JN1", w, 70.0, 20 + w, duration=6.0) for w in (20, 24)]
    exps = [ident_exp, *others]
    est = GreyBoxIdentifier(FitOptions(free=("cd3",), max_nfev=10)).fit(exps)
    boot = bootstrap(est, exps, BootstrapOptions(replicates=6, random_state=2))
    assert boot.method == "trials"
    assert np.isfinite(boot.samples).all()
    with pytest.raises(ValueError, match="blocks"):
        bootstrap(est, [ident_exp], BootstrapOptions(method="trials", replicates=4))
    with pytest.raises(ValueError, match="fitted"):
        bootstrap(GreyBoxIdentifier(FitOptions(free=("cd3",))), exps,
                  BootstrapOptions(replicates=4))


def test_estimated_initial_heading_removes_a_start_heading_error(ident_exp):
    import dataclasses

    from pipeline.identification.greybox import heading_name

    x, y, th = ident_exp.initial_pose
    wrong = dataclasses.replace(ident_exp, initial_pose=(x, y, th + 0.02))
    start = TRUE | {"cd3": 3.0}
    measured = GreyBoxIdentifier(FitOptions(free=("cd3",), start=start)).fit([wrong])
    estimated = GreyBoxIdentifier(FitOptions(free=("cd3",), start=start,
                                             initial_heading="estimated")).fit([wrong])
    name = heading_name(ident_exp.trial_id)
    assert estimated.coef_[name] == pytest.approx(-0.02, abs=0.004)
    assert name not in estimated.coefficients_
    # the nuisance takes the Vy offset the drag coefficient would otherwise absorb
    assert estimated.cost_ < 0.5 * measured.cost_
    assert abs(estimated.coef_["cd3"] - TRUE["cd3"]) <= abs(measured.coef_["cd3"] - TRUE["cd3"])
    with pytest.raises(ValueError, match="initial_heading"):
        GreyBoxIdentifier(FitOptions(free=("cd3",), initial_heading="guess")).fit([wrong])


def test_failed_frequency_estimate_refused_with_one_line():
    """A trial whose measured f is far from the commanded one is refused (not fitted)."""
    states, side, info = _states("JN3", 24, 70.0, 3, 4.0, trial_id="JN3_w24_xi70")
    summary = {"f_tail_mean": 0.025, "commanded_frequency_hz": 1.91, "lost_fraction": 0.6}
    with pytest.raises(PipelineError, match="far from the commanded") as err:
        experiment_from_frames(states, side, summary=summary, source="states/JN3_w24_xi70.csv")
    assert "\n" not in str(err.value) and "60 %" in str(err.value)
    ok = experiment_from_frames(states, side, summary={
        "f_tail_mean": info["tail_beat_frequency"], "commanded_frequency_hz": 1.91},
        source="x")
    assert ok.tail_beat_frequency == pytest.approx(info["tail_beat_frequency"])


def test_rows_after_the_last_measurement_are_not_part_of_the_experiment():
    """The filter only predicts after the fish's last measured frame: not measured data."""
    states, side, info = _states("JN1", 24, 10.0, 4, 5.0, trial_id="JN1_w24_xi10")
    summary = {"f_tail_mean": info["tail_beat_frequency"]}
    n = len(states)
    states["lost"] = False
    states.loc[n - 40:, "lost"] = True  # hidden for the last 40 frames ...
    states.loc[n - 60:n - 50, "lost"] = True  # ... and for 10 frames before that
    drift = np.linspace(0.0, 0.4, 40)  # the extrapolation runs away
    states.loc[n - 40:, "vy"] = states.vy.iloc[n - 40:].to_numpy() + drift
    e = experiment_from_frames(states, side, summary=summary, source="x")
    assert e.t.size == n - 40 and e.t[-1] == pytest.approx(states.t.iloc[n - 41])
    assert np.all(np.abs(e.outputs["vy"]) < 0.3)
    # an inner predict-only stretch (measurements on both sides) stays, and a short one
    # counts as measured
    assert np.allclose(e.outputs["vy"][n - 60:n - 50], states.vy.iloc[n - 60:n - 50])
    assert e.measured[n - 60:n - 50].all()


def test_long_interpolated_stretches_do_not_count_in_eq18():
    """Inside a predict-only stretch longer than 1 s the smoother only interpolates."""
    from pipeline.identification.experiment import MAX_UNMEASURED_S
    from pipeline.report import validate

    states, side, info = _states("JN1", 24, 10.0, 4, 6.0, trial_id="JN1_w24_xi10")
    summary = {"f_tail_mean": info["tail_beat_frequency"]}
    n = len(states)
    states["lost"] = False
    states.loc[60:70, "lost"] = True  # 0.37 s: measured on both sides, kept
    states.loc[100:159, "lost"] = True  # 2 s: interpolated, the error grows
    states.loc[100:159, "vy"] = states.vy.iloc[100:160].to_numpy() + 0.1
    e = experiment_from_frames(states, side, summary=summary, source="x")
    assert MAX_UNMEASURED_S == 1.0
    assert e.t.size == n
    assert e.measured[60:71].all() and not e.measured[100:160].any()
    assert e.measured.sum() == n - 60
    coefs = P.hydro.values()
    masked = validate([e], coefs)[0].dVy.iloc[0]
    counted = validate([dataclasses.replace(e, measured=None)], coefs)[0].dVy.iloc[0]
    # 60 of the samples 0.1 m/s off: counted, they dominate the RMSE
    assert counted > masked + 0.02
    # a longer limit counts the stretch as measured
    e3 = experiment_from_frames(states, side, summary=summary, source="x", max_unmeasured_s=3.0)
    assert e3.measured.all()
    # without a lost column (a states table from another tool) every row counts
    full = experiment_from_frames(states.drop(columns="lost"), side, summary=summary,
                                  source="x")
    assert full.t.size == n


# ----------------------------------------------------------------------------- options
def test_options_file_then_flags_on_top(tmp_path, capsys):
    from pipeline.identification.cli import build_parser, resolve_options
    from pipeline.identification.options import IdentificationOptions

    opts = tmp_path / "ident.yaml"
    opts.write_text("fit: {max_nfev: 7, fixed: {cf0: 0.02}}\nbootstrap: {replicates: 5}\n")
    args = build_parser().parse_args(["--options", str(opts), "--max-nfev", "9",
                                      "--fix", "cd0=1.5", "--workers", "2"])
    o = resolve_options(args)
    assert (o.fit.max_nfev, o.bootstrap.replicates, o.parallel.workers) == (9, 5, 2)
    assert o.fit.fixed == {"cf0": 0.02, "cd0": 1.5}
    free, start = o.fit.resolved()
    assert "cf0" not in free and "cd0" not in free and start["cd0"] == 1.5
    # --print-options prints the defaults, which read back as the defaults
    assert resolve_options(build_parser().parse_args(["--print-options"])) is None
    printed = tmp_path / "defaults.yaml"
    printed.write_text(capsys.readouterr().out)
    assert IdentificationOptions.load(printed) == IdentificationOptions()
    opts.write_text("fit: {max_nfevs: 7}\n")
    with pytest.raises(PipelineError, match="fit.max_nfevs"):
        resolve_options(build_parser().parse_args(["--options", str(opts)]))
