"""Parameter validation, conventions and the CPG's steady state."""

import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from pipeline.model.cpg import cpg_initial_state, cpg_joint_command, cpg_parameter_vector, cpg_rhs
from pipeline.model.params import FishParams, ModelConventions
from pipeline.model.simulate import TrialSetting, simulate

P = FishParams()


def test_tables_loaded():
    assert P.body.body_length == pytest.approx(0.55)
    assert P.cpg.amplitudes_deg == pytest.approx((26.2, 30.3), abs=0.05)
    assert P.hydro.values()["cd0"] == 5.69
    assert P.joint("JN4").rigid and P.joint("JN2").ks_gmm_per_deg == 200


def test_spring_unit_and_two_springs():
    assert P.conventions.ks_unit_nm_per_rad == pytest.approx(5.62e-4, rel=1e-3)
    assert P.spring_stiffness(100) == pytest.approx(2 * 100 * 5.62e-4, rel=1e-3)
    one = FishParams(conventions=ModelConventions(springs_per_joint=1))
    assert one.spring_stiffness(100) == pytest.approx(P.spring_stiffness(100) / 2)
    assert P.spring_stiffness(None) is None


def test_omega_to_frequency_ratio_configurable():
    assert P.tail_beat_frequency(28) == pytest.approx(28 / (4 * math.pi))
    other = FishParams(conventions=ModelConventions(omega_to_frequency_ratio=0.081))
    assert other.tail_beat_frequency(28) == pytest.approx(2.268)
    a = simulate(TrialSetting(omega=28, xi_deg=70, duration=2.0), P)
    assert a.tail_beat_frequency == pytest.approx(P.tail_beat_frequency(28))


@pytest.mark.parametrize(
    "data, name",
    [
        ({"body": {"links": [{"mass": -1, "length": 0.35, "lc": 0.19, "area_x": 0.07,
                              "area_y": 0.02, "inertia": 0.06}] * 4}}, "mass"),
        ({"joints": {"JN1": {"name": "JN1", "ks_gmm_per_deg": -5}}}, "ks_gmm_per_deg"),
        ({"hydro": {"coefficients": {"cma": {"lower": 0.01, "upper": 1, "initial": 0.1,
                                             "identified": 3.0}}}}, "cma"),
        ({"bogus": 1}, "bogus"),
        ({"conventions": {"omega_to_frequency_ratio": -1}}, "omega_to_frequency_ratio"),
    ],
)
def test_invalid_values_name_the_parameter(data, name):
    with pytest.raises(ValueError, match=name):
        FishParams.model_validate(data)


def test_coefficients_checked_against_bounds():
    with pytest.raises(ValueError, match="cd3"):
        P.hydro.check({**P.hydro.values(), "cd3": 99.0})
    with pytest.raises(ValueError, match="cxx"):
        P.hydro.check({**P.hydro.values(), "cxx": 1.0})
    with pytest.raises(ValueError, match="cd3"):
        simulate(
            TrialSetting(tail_beat_frequency=2), P, coefficients={**P.hydro.values(), "cd3": 99.0}
        )


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_save_load_round_trip(tmp_path, suffix):
    p2 = FishParams(conventions=ModelConventions(added_mass="double", springs_per_joint=1))
    path = p2.save(tmp_path / f"params{suffix}")
    assert FishParams.load(path) == p2
    if suffix == ".json":
        data = json.loads(path.read_text())
        data["conventions"]["nonsense"] = 1
        path.write_text(json.dumps(data))
        with pytest.raises(ValueError, match="nonsense"):
            FishParams.load(path)


def _steady_cpg(coupling, f, xi):
    params = FishParams(conventions=ModelConventions(cpg_coupling=coupling))
    prm = cpg_parameter_vector(params.cpg, params.conventions, f, xi)

    def rhs(t, s):
        out = np.empty(4)
        cpg_rhs(s, prm, out)
        return out

    s0 = cpg_initial_state(params.cpg, params.conventions)
    t = np.linspace(15, 15 + 20 / f, 20001)  # whole cycles: no spectral leakage
    sol = solve_ivp(rhs, (0, t[-1]), s0, t_eval=t, rtol=1e-10, atol=1e-12)
    phi = np.degrees(params.cpg.c * np.pi / 180 * sol.y[[1, 3]])
    basis = np.exp(-2j * np.pi * f * t)
    c = 2 * (phi[:, :-1] * basis[:-1]).mean(axis=1)
    zc = t[1:][(phi[0, :-1] < 0) & (phi[0, 1:] >= 0)]
    return np.abs(c), np.degrees(np.angle(c[0] / c[1])), 1 / np.diff(zc).mean(), prm, sol


@pytest.mark.parametrize("xi", [10.0, 40.0, 70.0])
def test_cpg_steady_amplitude_lag_frequency(xi):
    amp, lag, freq, _, _ = _steady_cpg("phase_locked", 2.27, xi)
    assert amp == pytest.approx([26.21, 30.30], abs=0.02)
    assert lag == pytest.approx(xi, abs=0.05)  # rear joint lags by xi
    assert freq == pytest.approx(2.27, abs=1e-3)


def test_paper_literal_coupling_is_available_and_differs():
    amp, lag, freq, _, _ = _steady_cpg("paper", 2.27, 70.0)
    assert abs(lag - 70.0) > 2.0
    assert freq == pytest.approx(2.27, abs=0.05)


def test_cpg_derivatives_are_consistent():
    _, _, _, prm, sol = _steady_cpg("phase_locked", 2.0, 40.0)
    phi = np.empty((sol.t.size, 2))
    dphi = np.empty_like(phi)
    ddphi = np.empty_like(phi)
    a, b, c = np.empty(2), np.empty(2), np.empty(2)
    for i in range(sol.t.size):
        cpg_joint_command(sol.y[:, i], prm, a, b, c)
        phi[i], dphi[i], ddphi[i] = a, b, c
    dt = sol.t[1] - sol.t[0]
    np.testing.assert_allclose(np.gradient(phi, dt, axis=0)[5:-5], dphi[5:-5], atol=1e-4)
    np.testing.assert_allclose(np.gradient(dphi, dt, axis=0)[5:-5], ddphi[5:-5], atol=2e-3)


def test_smooth_start_from_rest():
    res = simulate(TrialSetting(tail_beat_frequency=2.0, xi_deg=40, duration=3.0, dt=0.005), P)
    assert np.max(np.abs(res.phi[0, :2])) < math.radians(1.0)
    assert np.max(np.abs(res.phi_dot[0, :2])) < 0.5  # rad/s, vs ~6 rad/s when swimming
    assert np.max(np.abs(res.phi[-200:, 0])) == pytest.approx(math.radians(26.2), rel=0.01)


def test_inertia_convention_changes_dynamics():
    geo = P.body.arrays()
    joint = P.body.cm_inertia("joint")
    np.testing.assert_allclose(joint, geo["inertia"] - geo["mass"] * geo["lc"] ** 2)
    assert np.all(joint > 0)
    alt = FishParams(conventions=ModelConventions(inertia_about="joint"))
    a = simulate(TrialSetting(tail_beat_frequency=2.0, xi_deg=40, duration=6.0), P)
    b = simulate(TrialSetting(tail_beat_frequency=2.0, xi_deg=40, duration=6.0), alt)
    assert abs(a.steady_speed() - b.steady_speed()) > 1e-3
