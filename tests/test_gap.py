"""Gap diagnosis: an injected effect is found blind, a clean folder gives "none", CLI I/O."""

from __future__ import annotations

import json

import pytest

from pipeline.gap.bench import QUICK_PICKS, _state_space_states, make_specs

DURATION_S = 6.0


def _folder(root, effect, size, seed):
    """A state-space-route folder: sidecars, truth, states; and the base identification."""
    from pipeline.identification import GreyBoxIdentifier, load_experiments, select_identification
    from pipeline.identification.options import FitOptions
    from pipeline.io import atomic_write_json
    from pipeline.synth.generate import make_folder
    from pipeline.synth.measurement import MeasurementErrorModel

    specs = make_specs(effect, size, seed, QUICK_PICKS[:4])
    make_folder(specs, root, workers=1, render=False, progress=False,
                max_duration_s=DURATION_S)
    _state_space_states(root, specs, MeasurementErrorModel())
    exps, _ = load_experiments(root / "states", root)
    ident, _ = select_identification(exps)
    base = GreyBoxIdentifier(FitOptions(max_nfev=10)).fit(ident)
    atomic_write_json(root / "params.json", base.to_dict())
    return exps, base


def _options(n_boot: int, max_trials: int = 12):
    """Small fit budgets, no WHERE analysis: the options the fast tests diagnose with."""
    from pipeline.gap.options import GapOptions

    return GapOptions.from_dict({"fit": {"max_nfev": 4, "max_nfev_null": 6},
                                 "verdict": {"n_boot": n_boot}, "where": {"run": False},
                                 "trials": {"max_trials": max_trials}})


@pytest.fixture(scope="module")
def effect_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("gap_effect")
    return _folder(root, "servo_lag", 3.0, 1)


@pytest.fixture(scope="module")
def clean_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("gap_clean")
    _folder(root, None, 0.0, 2)
    return root


def test_injected_effect_ranked_first_and_gap_closed(effect_folder):
    from pipeline.gap.diagnose import diagnose

    exps, base = effect_folder
    d = diagnose(exps, base.coefficients_, base_identifiable=base.report_["identifiable"],
                 options=_options(n_boot=100))
    assert d["verdict"]["effect"] == "servo_lag", d["named_ranking"]
    assert d["named_ranking"][0] == "servo_lag"
    top = next(r for r in d["ranking"] if r["effect"] == "servo_lag")
    assert top["gap_closed"] > 0.5
    assert abs(top["params"]["size"] - 3.0) / 3.0 < 0.5
    # an effect on the dynamics refits the coefficients every effect is confounded with,
    # besides the comparator's; its delta-BIC counts them
    from pipeline.gap.options import GapOptions

    always = set(GapOptions().fit.always_refit)
    assert always | set(d["refit_coefficients"]) == set(top["params"]["refit"])
    null = next(r for r in d["ranking"] if r["effect"] == "null")
    assert set(null["params"]["refit"]) == set(d["refit_coefficients"])
    cam = next(r for r in d["ranking"] if r["effect"] == "camera_distortion")
    assert set(cam["params"]["refit"]) == set(d["refit_coefficients"])  # measurement side


def test_always_refit_names_known_coefficients():
    from pipeline.gap.options import GapOptions

    assert GapOptions.from_dict({"fit": {"always_refit": []}}).fit.always_refit == ()
    with pytest.raises(Exception, match="unknown coefficients"):
        GapOptions.from_dict({"fit": {"always_refit": ["cd9"]}})


def test_clean_folder_verdict_none_and_schema(clean_folder):
    from pipeline.gap.cli import main

    out = clean_folder / "gap"
    rc = main(["--states", str(clean_folder / "states"), "--videos", str(clean_folder),
               "--params", str(clean_folder / "params.json"), "--out", str(out),
               "--workers", "1", "--max-nfev", "4"])
    assert rc == 0
    d = json.loads((out / "diagnosis.json").read_text())
    assert d["verdict"]["effect"] == "none"
    # the resolved options (the flag applied) are in the provenance
    from pipeline.gap.options import GapOptions

    assert d["provenance"]["parameters"]["options"] == GapOptions.from_dict(
        {"fit": {"max_nfev": 4}}).to_dict()
    # contract minimum schema
    assert set(d["baseline"]["rmse"]) >= {"vx", "vy", "v"}
    assert set(d["baseline"]["per_trial"]) == set(d["trials"])
    for w in d["where"]:
        assert {"signal", "feature", "trials", "strength"} <= set(w)
        assert w["signal"] in ("vx", "vy", "v")
    names = {r["effect"] for r in d["ranking"]}
    assert {"null", "catch_all", "servo_lag", "joint_damping", "reynolds_drag",
            "reactive_thrust", "wave_disturbance", "current_drift",
            "camera_distortion"} <= names
    for r in d["ranking"]:
        assert {"effect", "heldout_rmse", "gap_closed", "delta_bic", "p_first", "params"} <= set(r)
    assert {"effect", "gap_closed", "confidence"} <= set(d["verdict"])
    md = (out / "report_section.md").read_text()
    assert md.startswith("## Gap diagnosis")
    for f in d["figures"]:
        assert f.startswith("gap/figures/") and (out / "figures" / f.split("/")[-1]).is_file()
        assert f in md


def test_cli_missing_params_writes_nothing(tmp_path, clean_folder):
    from pipeline.gap.cli import main

    out = tmp_path / "gap"
    rc = main(["--states", str(clean_folder / "states"), "--videos", str(clean_folder),
               "--params", str(tmp_path / "nope.json"), "--out", str(out)])
    assert rc != 0
    assert not out.exists()


def test_cli_no_states_writes_nothing(tmp_path, clean_folder, capsys):
    from pipeline.gap.cli import main

    (tmp_path / "states").mkdir()
    out = tmp_path / "gap"
    rc = main(["--states", str(tmp_path / "states"), "--videos", str(clean_folder),
               "--params", str(clean_folder / "params.json"), "--out", str(out)])
    assert rc != 0
    assert not out.exists()
    err = capsys.readouterr().err
    assert "states" in err and "\n" not in err.strip()


def test_print_options_gives_the_defaults_and_options_file_sets_them(tmp_path, capsys):
    import yaml

    from pipeline.gap.cli import _resolve_options, build_parser, main
    from pipeline.gap.options import GapOptions

    assert main(["--print-options"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert GapOptions.from_dict(printed) == GapOptions()
    f = tmp_path / "gap.yaml"
    f.write_text("verdict:\n  n_boot: 50\nlibrary:\n  exclude: [servo_lag]\n")
    args = build_parser().parse_args(["--options", str(f), "--exclude-effect", "catch_all",
                                      "--max-trials", "0"])
    opts = _resolve_options(args)
    assert opts.verdict.n_boot == 50 and opts.trials.max_trials == 0
    assert opts.library.exclude == ("servo_lag", "catch_all")  # the flag adds to the file
    assert opts.fit.max_nfev == GapOptions().fit.max_nfev


def test_bad_options_file_is_one_line_and_writes_nothing(tmp_path, capsys):
    from pipeline.gap.cli import main

    out = tmp_path / "gap"
    for text in ("verdict:\n  t_krit: 2\n", "library:\n  exclude: [magnetism]\n"):
        f = tmp_path / "gap.yaml"
        f.write_text(text)
        assert main(["--options", str(f), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err
        assert ("t_krit" in err) or ("magnetism" in err)
    assert not out.exists()


def test_verdict_rule_none_without_gap():
    import numpy as np

    from pipeline.gap.diagnose import verdict_rule

    st = {"sse_vx": np.full(4, 9e-6 * 100), "sse_vy": np.full(4, 9e-6 * 100),
          "n_vx": np.full(4, 100.0), "n_vy": np.full(4, 100.0)}
    ho = {"null": st, "servo_lag": {k: v * (0.99 if k.startswith("sse") else 1)
                                    for k, v in st.items()}}
    v, info = verdict_rule(["null", "servo_lag"], ho, {"servo_lag": -5.0}, 0.003)
    assert v == "none" and not info["servo_lag"]["passes"]


def _stub_experiment(joint, omega, xi, role="validation"):
    import numpy as np

    from pipeline.identification.experiment import Experiment

    t = np.arange(3) * 0.1
    return Experiment(trial_id=f"{joint}_w{omega}_xi{xi}", joint=joint, ks_gmm_per_deg=100.0,
                      xi_deg=float(xi), tail_beat_frequency=omega / 12.566, t=t,
                      outputs={}, stds={}, initial_pose=(0.0, 0.0, 0.0), role=role,
                      omega=float(omega))


def test_select_trials_stratified_and_deterministic():
    from pipeline.gap.diagnose import select_trials

    exps = [_stub_experiment(j, w, x, "identification" if (j, w, x) == ("JN1", 28, 70)
                             else "validation")
            for j in ("JN1", "JN2", "JN3", "JN4") for w in (18, 20, 22, 24, 26, 28)
            for x in (10, 70)]
    sel = select_trials(exps, 12)
    assert len(sel) == 12 and sel == sorted(sel)
    picked = [exps[i] for i in sel]
    # every build x phase lag stratum, the identification trial, omegas spread
    assert {(e.joint, e.xi_deg) for e in picked} == {(j, x) for j in ("JN1", "JN2", "JN3", "JN4")
                                                     for x in (10.0, 70.0)}
    assert any(e.role == "identification" for e in picked)
    assert len({e.omega for e in picked}) >= 4
    # deterministic whatever the input order
    rev = exps[::-1]
    assert sorted(rev[i].trial_id for i in select_trials(rev, 12)) == sorted(
        e.trial_id for e in picked)
    assert select_trials(exps, 0) == list(range(len(exps)))
    assert select_trials(exps[:5], 12) == list(range(5))


def test_subset_fit_scores_every_trial_held_out(effect_folder):
    """Fitted on 3 of 4 trials, the effect still wins, and it also predicts the 4th
    (purely held-out) trial better than the null does."""
    from pipeline.gap.diagnose import diagnose

    exps, base = effect_folder
    d = diagnose(exps, base.coefficients_, base_identifiable=base.report_["identifiable"],
                 options=_options(n_boot=50, max_trials=3))
    ct = d["candidate_trials"]
    assert len(ct["fitted"]) == 3 and len(ct["heldout_only"]) == 1
    assert sum(not v["fitted"] for v in d["trials"].values()) == 1
    assert d["named_ranking"][0] == "servo_lag"
    (out,) = ct["heldout_only"]
    by = {r["effect"]: r for r in d["ranking"]}
    assert set(by["servo_lag"]["per_trial"]) == {e.trial_id for e in exps}
    assert by["servo_lag"]["per_trial"][out]["gap_closed"] > 0.3


def test_lost_stretch_not_scored():
    """Predict-only samples (std grown far above the trial's) do not set the noise floor
    or the RMSE; a constant std (state-space route) keeps every sample."""
    import numpy as np

    from pipeline.gap.metrics import noise_floor, reliable, trial_stats

    e = _stub_experiment("JN1", 28, 70)
    n = 200
    e.t = np.arange(n) / 30.0
    std = np.full(n, 0.004)
    std[50:80] = np.linspace(0.02, 0.7, 30)  # the tracker lost the fish: std grows
    e.stds = {"vx": std, "vy": std.copy(), "v": std.copy()}
    e.outputs = {"vx": np.zeros(n), "vy": np.zeros(n), "v": np.zeros(n)}
    assert reliable(e, "vx").sum() == n - 30
    fl = noise_floor([e])["pooled"]
    assert abs(fl["vx"] - 0.004) < 1e-12
    res = np.full(n, 0.004)
    res[50:80] = 0.5  # the lost stretch's residual is the gap in the track
    st = trial_stats([e], {e.trial_id: {"vx": res, "vy": res}})
    assert st["n_vx"][0] == n - 30
    assert abs(np.sqrt(st["sse_vx"][0] / st["n_vx"][0]) - 0.004) < 1e-12
    e.stds = {k: np.full(n, 0.004) for k in ("vx", "vy", "v")}
    assert reliable(e, "v").all()


def test_rerun_on_unchanged_content_reuses_the_diagnosis(clean_folder, tmp_path, capsys):
    """A touched states file with the same numbers loads the cached diagnosis; a changed number
    gives a new key (so it would be recomputed)."""
    import dataclasses
    import os
    import time

    from pipeline.cache import content_key
    from pipeline.gap.cli import _experiment_content, main
    from pipeline.identification import load_experiments

    out = tmp_path / "gap"
    argv = ["--states", str(clean_folder / "states"), "--videos", str(clean_folder),
            "--params", str(clean_folder / "params.json"), "--out", str(out),
            "--workers", "1", "--max-nfev", "4"]
    assert main(argv) == 0
    first = json.loads((out / "diagnosis.json").read_text())
    capsys.readouterr()
    # states rewritten with the same numbers (a touched sidecar would make them stale)
    st = sorted((clean_folder / "states").glob("*.csv"))[0]
    time.sleep(0.01)
    os.utime(st)  # what `touch` does: same content, newer file
    assert main(argv) == 0
    assert "reused" in capsys.readouterr().err
    second = json.loads((out / "diagnosis.json").read_text())
    first.pop("provenance"), second.pop("provenance")
    assert first == second
    exps, _ = load_experiments(clean_folder / "states", clean_folder)
    e = exps[0]
    bumped = dataclasses.replace(e, outputs={**e.outputs, "vx": e.outputs["vx"] + 1e-9})
    assert content_key(_experiment_content(e)) != content_key(_experiment_content(bumped))
