"""Physics of the Lagrangian model: each test checks a law the equations must obey."""

import math

import numpy as np
import pytest

from pipeline.model.invariants import mechanical_energy, momentum
from pipeline.model.params import FishParams
from pipeline.model.simulate import SimulationOptions, TrialSetting, pack_physics, simulate

P = FishParams()


def _phys(res, fluid):
    return pack_physics(P, res.settings["coefficients"], res.stiffness, fluid=fluid)


@pytest.mark.parametrize("joint", ["JN1", "JN4"])
def test_momentum_conserved_in_vacuum(joint):
    res = simulate(
        TrialSetting(joint=joint, tail_beat_frequency=2.0, xi_deg=40, duration=3.0, dt=0.01),
        P,
        options=SimulationOptions(fluid=False, method="reference", rtol=1e-11),
    )
    lin, ang, scale = momentum(res, _phys(res, fluid=False))
    assert scale > 0.05  # the chain really moves
    assert np.max(np.abs(lin - lin[0])) / scale <= 1e-6
    assert np.max(np.abs(ang - ang[0])) / scale <= 1e-6


def test_fast_integrator_conserves_momentum_too():
    res = simulate(
        TrialSetting(joint="JN2", tail_beat_frequency=2.0, xi_deg=70, duration=3.0, dt=0.01),
        P,
        options=SimulationOptions(fluid=False, substeps=8),
    )
    lin, ang, scale = momentum(res, _phys(res, fluid=False))
    assert np.max(np.abs(lin - lin[0])) / scale <= 1e-6
    assert np.max(np.abs(ang - ang[0])) / scale <= 1e-6


#: the fin released from 30 deg with the servos off: the two energy tests' trial
PASSIVE_RELEASE = TrialSetting(
    joint="JN1", tail_beat_frequency=2.0, xi_deg=40, duration=3.0, dt=0.005,
    initial_phi3=math.radians(30),
)


def test_energy_conserved_passive_release():
    res = simulate(
        PASSIVE_RELEASE,
        P,
        options=SimulationOptions(fluid=False, actuated=False, method="reference", rtol=1e-11),
    )
    e = mechanical_energy(res, _phys(res, fluid=False))
    assert np.ptp(res.phi[:, 2]) > math.radians(30)  # the fin really oscillates
    assert np.max(np.abs(e - e[0])) / e[0] <= 1e-6


def test_energy_decays_with_fluid_on():
    res = simulate(
        PASSIVE_RELEASE,
        P,
        options=SimulationOptions(actuated=False),
    )
    e = mechanical_energy(res, _phys(res, fluid=True))
    assert e[-1] < 0.2 * e[0]
    assert np.all(np.diff(e) <= 1e-9 * e[0])  # drag only ever removes energy


@pytest.mark.parametrize("joint", ["JN1", "JN4"])
def test_power_balance_steady_swimming(joint):
    res = simulate(
        TrialSetting(joint=joint, tail_beat_frequency=2.27, xi_deg=70, duration=20.0, dt=1 / 600), P
    )
    m = res.whole_cycles(10)
    t = res.t[m]
    p_act = np.trapezoid(res.actuator_power[m], t)
    p_drag = np.trapezoid(res.drag_power[m], t)
    e = mechanical_energy(res, _phys(res, fluid=True))[m]
    assert p_drag > 0
    # over whole steady cycles the stored energy returns: work in = dissipation
    assert abs(e[-1] - e[0]) < 0.002 * p_drag
    assert abs(p_act - p_drag) / p_drag <= 0.01


def test_mirrored_gait_mirrors_trajectory():
    a = simulate(TrialSetting(joint="JN2", tail_beat_frequency=2.0, xi_deg=40, duration=8.0), P)
    seed = np.array([0.1, 0.0, 0.1, 0.0]) * math.sqrt(P.cpg.A1)
    a = simulate(
        TrialSetting(
            joint="JN2", tail_beat_frequency=2.0, xi_deg=40, duration=8.0, cpg_state0=seed
        ),
        P,
    )
    b = simulate(
        TrialSetting(
            joint="JN2", tail_beat_frequency=2.0, xi_deg=40, duration=8.0, cpg_state0=-seed
        ),
        P,
    )
    np.testing.assert_allclose(b.x0, a.x0, atol=1e-9)
    np.testing.assert_allclose(b.y0, -a.y0, atol=1e-9)
    np.testing.assert_allclose(b.theta0, -a.theta0, atol=1e-9)
    np.testing.assert_allclose(b.phi, -a.phi, atol=1e-9)
    assert np.ptp(a.y0) > 0.01  # not trivially zero


def test_symmetric_gait_has_no_mean_yaw_drift():
    res = simulate(TrialSetting(joint="JN1", tail_beat_frequency=2.0, xi_deg=40, duration=20.0), P)
    period = 1 / res.tail_beat_frequency
    cyc = np.floor(res.t / period).astype(int)
    means = np.array([res.theta0[cyc == k].mean() for k in range(10, cyc.max())])
    # heading settles: cycle means vary by < 0.3 deg over the steady part
    assert np.ptp(np.degrees(means)) < 0.3
    assert np.ptp(np.degrees(res.theta0)) > 2.0  # while the head does yaw within a cycle


def test_large_stiffness_converges_to_rigid_model():
    rigid = simulate(TrialSetting(joint="JN4", tail_beat_frequency=2.0, xi_deg=40, duration=6.0), P)
    errs, deflection = [], []
    for ks in (1e3, 1e4, 1e5):
        stiff = simulate(
            TrialSetting(
                ks_gmm_per_deg=ks, joint=None, tail_beat_frequency=2.0, xi_deg=40, duration=6.0
            ),
            P,
        )
        errs.append(np.max(np.abs(stiff.q_dot[:, :2] - rigid.q_dot[:, :2])))
        deflection.append(np.max(np.abs(stiff.phi[:, 2])))
    # velocity error and fin deflection both fall ~1/K once K is far above resonance
    assert errs[0] > 5 * errs[1] > 25 * errs[2]
    assert deflection[1] > 5 * deflection[2]
    assert errs[2] < 5e-4


def test_fast_matches_reference_20s():
    setting = TrialSetting(joint="JN1", tail_beat_frequency=2.27, xi_deg=10, duration=20.0)
    fast = simulate(setting, P)
    ref = simulate(setting, P, options=SimulationOptions(method="reference"))
    assert np.max(np.abs(fast.q_dot[:, :2] - ref.q_dot[:, :2])) <= 1e-4
    assert abs(fast.efficiency() - ref.efficiency()) / ref.efficiency() < 1e-3


def test_fast_matches_reference_rigid():
    setting = TrialSetting(joint="JN4", tail_beat_frequency=1.6, xi_deg=70, duration=5.0)
    fast = simulate(setting, P)
    ref = simulate(setting, P, options=SimulationOptions(method="reference"))
    assert np.max(np.abs(fast.q_dot[:, :2] - ref.q_dot[:, :2])) <= 1e-4


def test_swims_forward_and_compliance_matters():
    soft = simulate(
        TrialSetting(joint="JN1", tail_beat_frequency=2.27, xi_deg=10, duration=15.0), P
    )
    rigid = simulate(
        TrialSetting(joint="JN4", tail_beat_frequency=2.27, xi_deg=10, duration=15.0), P
    )
    assert soft.steady_speed() > 0.1 and rigid.steady_speed() > 0.1
    assert soft.x0[-1] > 1.0  # swims along +x (heading theta0 = 0)
    assert abs(soft.steady_speed() - rigid.steady_speed()) > 0.01


def test_diverging_coefficients_stop_early_not_hang():
    res = simulate(
        TrialSetting(joint="JN1", tail_beat_frequency=2.0, xi_deg=40, duration=5.0),
        P,
        coefficients={**P.hydro.values(), "cd3": -50.0},
        options=SimulationOptions(check_bounds=False),
    )
    assert res.diverged
    assert res.t.size < 151
