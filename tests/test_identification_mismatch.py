"""Model-form mismatch: the conventions the virtual tank can simulate with, and an
identification that does not turn a small model difference into wrong coefficients."""

import json
import math

import numpy as np
import pytest

from pipeline.bench.mismatch import CASES, QUICK_PICKS, make_states
from pipeline.identification import GreyBoxIdentifier, load_experiments, select_identification
from pipeline.identification.cli import main as ident_main
from pipeline.identification.experiment import spanning_trials
from pipeline.identification.heldout import HELDOUT_WARN_RATIO, trial_dv
from pipeline.identification.options import FitOptions, StageFitOptions
from pipeline.model.dynamics import drag_point_offsets
from pipeline.model.kinematics import cm_offsets
from pipeline.model.params import FishParams, ModelConventions
from pipeline.model.simulate import TrialSetting, pack_physics, simulate
from pipeline.report.validation import heldout_lines

P = FishParams()
TRUE = P.hydro.values()
SETTING = TrialSetting(joint="JN1", tail_beat_frequency=2.2, xi_deg=70.0, duration=4.0)


def _series(res):
    return np.concatenate([res.q, res.q_dot, res.phi, res.torque], axis=1)


def test_new_kernel_routes_with_default_points_are_byte_identical():
    """The drag-at-other-points route given the CMs, and the soft-start envelope after its
    end, reproduce the default simulation bit for bit."""
    from pipeline.model.cpg import cpg_initial_state, cpg_parameter_vector
    from pipeline.model.dynamics import integrate_rk4, noop_drive_hook, noop_force_hook
    from pipeline.model.simulate import DEFAULT_OPTIONS, _initial_state

    stiff = P.spring_stiffness(100.0)
    phys = pack_physics(P, TRUE, stiff)
    assert phys[50] == 0.0
    alt = phys.copy()
    alt[34:50] = cm_offsets(P.body).ravel()
    alt[50] = 1.0
    prm = cpg_parameter_vector(P.cpg, P.conventions, 2.2, 70.0)
    assert prm[9] == 0.0
    y0 = _initial_state(P, SETTING, DEFAULT_OPTIONS, stiff, np.zeros(0))
    assert np.array_equal(y0[:4], cpg_initial_state(P.cpg, P.conventions))
    hp = np.zeros(1)
    a = integrate_rk4(y0, 0.0, 1 / 30, 60, 8, phys, prm, hp, noop_drive_hook,
                      noop_force_hook, 20.0)
    b = integrate_rk4(y0, 0.0, 1 / 30, 60, 8, alt, prm, hp, noop_drive_hook,
                      noop_force_hook, 20.0)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    # explicit defaults are the defaults
    explicit = FishParams(conventions=ModelConventions(
        cpg_start="hopf", drag_point="cm", added_mass_split="per_link"))
    assert _series(simulate(SETTING, explicit)).tobytes() == _series(
        simulate(SETTING, P)).tobytes()


def test_midpoint_offsets_are_the_link_centres():
    a = drag_point_offsets(P.body, "midpoint")
    geo = P.body.arrays()
    assert a[0, 0] == pytest.approx(geo["lc"][0] - geo["length"][0] / 2)
    assert a[3, 3] == pytest.approx(-geo["length"][3] / 2)
    assert a[3, 1] == cm_offsets(P.body)[3, 1]  # the chain to the link is unchanged


@pytest.mark.parametrize("case", sorted(set(CASES) - {"none"}))
def test_each_convention_changes_the_simulation(case):
    alt = FishParams(conventions=ModelConventions(**CASES[case]))
    if "omega_to_frequency_ratio" in CASES[case]:  # changes the drive, not the model
        assert alt.tail_beat_frequency(28) != pytest.approx(P.tail_beat_frequency(28))
        return
    a, b = simulate(SETTING, P), simulate(SETTING, alt)
    assert not b.diverged
    dv = math.sqrt(np.mean((a.vx - b.vx) ** 2 + (a.vy - b.vy) ** 2))
    assert dv > 2e-3, case  # m/s: comparable to or above the measurement noise


def test_ramp_start_is_from_rest_and_reaches_full_amplitude():
    alt = FishParams(conventions=ModelConventions(cpg_start="ramp", cpg_ramp_s=1.0))
    res = simulate(TrialSetting(joint="JN1", tail_beat_frequency=2.0, xi_deg=40.0,
                                duration=3.0, dt=0.005), alt)
    assert np.max(np.abs(res.phi[0, :2])) < 1e-9
    assert np.max(np.abs(res.phi_dot[0, :2])) < 1e-9
    assert np.max(np.abs(res.phi[-200:, 0])) == pytest.approx(math.radians(26.2), rel=0.01)


def test_spanning_selection_covers_builds_and_phase_lags(mismatch_folder):
    exps, _ = mismatch_folder
    chosen = spanning_trials(exps, 6)
    assert chosen[0].trial_id == "JN1_w28_xi70"  # the paper's trial first
    assert {e.joint for e in chosen} == {"JN1", "JN2", "JN3", "JN4"}
    assert {e.xi_deg for e in chosen} == {10.0, 70.0}
    # the stage fits at most half the folder: the rest is the held-out check's
    ident, rest = select_identification(exps, selection="span", max_trials=6)
    assert [e.trial_id for e in ident] == [e.trial_id for e in chosen[:4]]
    assert len(rest) == len(exps) - 4 == 4
    paper, _ = select_identification(exps, selection="paper")
    assert [e.trial_id for e in paper] == ["JN1_w28_xi70"]


@pytest.fixture(scope="module")
def mismatch_folder(tmp_path_factory):
    """8 trials of 6 s simulated by 'another implementation' (soft start, inertias about
    the joints), as states with measurement errors."""
    root = tmp_path_factory.mktemp("mismatch")
    states = make_states(root, CASES["other_implementation"], QUICK_PICKS, duration=6.0)
    exps, errors = load_experiments(states, root)
    assert not errors
    return exps, root


def _heldout_dv(exps, coefficients):
    return float(np.mean([trial_dv(e, coefficients)["dV"] for e in exps]))


def test_multi_trial_fit_survives_where_the_single_trial_fit_does_not(mismatch_folder):
    exps, _ = mismatch_folder
    # 4 spanning trials (one per build, both xi) against the paper's one; 4 held out
    ident, heldout = select_identification(exps, selection="span", max_trials=4)
    paper, _ = select_identification(exps, selection="paper")
    truth = _heldout_dv(heldout, TRUE)
    single = GreyBoxIdentifier(FitOptions(max_nfev=40)).fit(paper)
    multi = GreyBoxIdentifier(StageFitOptions(max_nfev=25)).fit(ident)
    assert {e.joint for e in ident} == {"JN1", "JN2", "JN3", "JN4"}
    assert _heldout_dv(heldout, single.coefficients_) > 1.5 * truth
    assert _heldout_dv(heldout, multi.coefficients_) <= 1.5 * truth
    for name in multi.report_["identifiable"]:
        assert multi.coefficients_[name] == pytest.approx(TRUE[name], rel=0.25), name


def test_heldout_check_warns_and_the_report_says_so(mismatch_folder, tmp_path):
    exps, root = mismatch_folder
    out = tmp_path / "params.json"
    rc = ident_main(["--states", str(root / "states"), "--videos", str(root), "--out",
                     str(out), "--selection", "paper", "--startup", "none",
                     "--initial-heading", "measured", "--max-nfev", "40"])
    assert rc in (0, 1)
    fit = json.loads(out.read_text())
    check = fit["heldout"]
    assert fit["selection"]["trials"] == ["JN1_w28_xi70"]
    assert set(check["heldout"]) == {e.trial_id for e in exps} - {"JN1_w28_xi70"}
    assert check["ratio"] > HELDOUT_WARN_RATIO
    assert check["warning"] and check["worst_heldout"][0] in check["warning"]
    assert check["moved_most"][0]["name"] in check["warning"]
    assert check["warning"] in fit["identifiability"]["warnings"]
    lines = heldout_lines(fit)
    assert "ratio" in lines[0] and "Warning" in lines[1]


def test_prior_pulls_toward_its_centre_and_is_reported(mismatch_folder):
    exps, _ = mismatch_folder
    one = [e for e in exps if e.trial_id == "JN1_w28_xi70"]
    free = FitOptions(free=("cd3",), start=TRUE, max_nfev=10)
    plain = GreyBoxIdentifier(free).fit(one)
    assert plain.to_dict()["prior"] is None
    pulled = GreyBoxIdentifier(free.model_copy(update={
        "prior": "table4", "prior_values": {"cd3": 3.0}, "prior_width": 0.01})).fit(one)
    rec = pulled.to_dict()["prior"]
    assert rec["centres"] == {"cd3": 3.0} and rec["data_weight_factor"] >= 1.0
    assert abs(pulled.coefficients_["cd3"] - 3.0) < abs(plain.coefficients_["cd3"] - 3.0)
    assert pulled.coefficients_["cd3"] == pytest.approx(3.0, rel=0.05)
    with pytest.raises(ValueError, match="prior_values"):
        GreyBoxIdentifier(free.model_copy(update={"prior_values": {"cd3": 3.0}})).fit(one)


def test_startup_cycles_are_left_out_and_reported(mismatch_folder):
    exps, _ = mismatch_folder
    one = [e for e in exps if e.trial_id == "JN1_w28_xi70"]
    auto = GreyBoxIdentifier(StageFitOptions(free=("cd3",), start=TRUE, max_nfev=1)).fit(one)
    assert auto.to_dict()["startup"]["mode"] == "none"  # "auto": one trial keeps it all
    est = GreyBoxIdentifier(StageFitOptions(free=("cd3",), start=TRUE, max_nfev=3,
                                            startup="skip")).fit(one)
    rec = est.to_dict()
    skip = 2.0 / one[0].tail_beat_frequency
    assert rec["startup"]["seconds_left_out"]["JN1_w28_xi70"] == pytest.approx(skip)
    n_skip = int(np.sum(one[0].t < skip))
    assert rec["n_samples_used"] == rec["n_samples"] - 2 * n_skip
    assert np.all(est.residuals_[:n_skip] == 0.0)  # vx rows of the start-up
    assert set(rec["heading_offsets_rad"]) == {"JN1_w28_xi70"}  # the stage fits it
