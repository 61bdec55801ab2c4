"""Unmodelled effects: neutral at size 0, measurable at size 1, parameters validated."""

import numpy as np
import pytest

from pipeline.camera import PinholeCamera
from pipeline.model.effects import EFFECTS, CameraDistortion, make_effect
from pipeline.model.simulate import TrialSetting, simulate

CONTRACT_NAMES = {"servo_lag", "joint_damping", "reynolds_drag", "reactive_thrust",
                  "wave_disturbance", "current_drift", "camera_distortion"}
SETTING = TrialSetting(joint="JN1", tail_beat_frequency=2.0, xi_deg=40.0, duration=12.0,
                       initial_pose=(0.8, 1.6, 0.0))
MODEL_EFFECTS = sorted(CONTRACT_NAMES - {"camera_distortion"})


@pytest.fixture(scope="module")
def base():
    return simulate(SETTING)


def test_registry_has_contract_names():
    assert CONTRACT_NAMES <= set(EFFECTS)


@pytest.mark.parametrize("name", MODEL_EFFECTS)
def test_size_zero_is_base_physics_exactly(base, name):
    res = simulate(SETTING, extensions=[make_effect(name, 0.0)])
    np.testing.assert_array_equal(res.q_dot[:, :2], base.q_dot[:, :2])


@pytest.mark.parametrize("name", MODEL_EFFECTS)
def test_size_one_changes_velocity_measurably(base, name):
    res = simulate(SETTING, extensions=[make_effect(name, 1.0)])
    rms = np.sqrt(np.mean((res.q_dot[:, :2] - base.q_dot[:, :2]) ** 2, axis=0))
    assert rms.max() > 0.005  # m/s: above the vision noise floor
    res2 = simulate(SETTING, extensions=[make_effect(name, 2.0)])
    rms2 = np.sqrt(np.mean((res2.q_dot[:, :2] - base.q_dot[:, :2]) ** 2, axis=0))
    assert rms2.max() > 1.3 * rms.max()  # size is a real knob


def test_two_effects_compose(base):
    one = simulate(SETTING, extensions=[make_effect("joint_damping", 1.0)])
    both = simulate(SETTING, extensions=[make_effect("joint_damping", 1.0),
                                      make_effect("current_drift", 1.0)])
    assert np.max(np.abs(both.vy - one.vy)) > 1e-3


def test_unknown_effect_and_parameter_rejected():
    with pytest.raises(ValueError, match="unknown effect"):
        make_effect("magnetism")
    with pytest.raises(ValueError, match="tau_x"):
        make_effect("servo_lag", tau_x=0.1)
    with pytest.raises(ValueError, match="size"):
        make_effect("servo_lag", -1.0)


def test_camera_distortion_observation():
    import pandas as pd

    cam = PinholeCamera.default(640, 512)
    eff = CameraDistortion(size=1.0)
    wrong = PinholeCamera(**{**cam.__dict__, "dist": cam.dist + np.array(
        [eff.values["delta_k1"], eff.values["delta_k2"], 0, 0, 0])})
    eff.cameras = (cam, wrong.camera_model())
    track = pd.DataFrame({"x0": np.linspace(0.5, 4.5, 50), "y0": np.full(50, 3.5)})
    seen = eff.observe(track)
    err = np.hypot(seen.x0 - track.x0, seen.y0 - track.y0)
    assert err.max() > 0.01  # metres near the tank edge
    assert CameraDistortion(size=0.0, cameras=eff.cameras).observe(track).equals(track)


def test_composed_kernels_are_cached_across_instances():
    """Two instances of one effect share the compiled chain (no recompile per simulation)."""
    from pipeline.model.extensions import SimulationContext, compose_hooks
    from pipeline.model.params import FishParams

    params = FishParams()
    context = SimulationContext(
        coefficients=dict(params.hydro.values("identified")),
        tail_beat_frequency=2.27, xi_deg=70.0, stiffness=1.0,
        fluid_density=params.conventions.fluid_density, body=params.body,
    )
    first = compose_hooks([make_effect("joint_damping", 1.0)], context)
    second = compose_hooks([make_effect("joint_damping", 2.0)], context)
    assert first[0] is second[0] and first[1] is second[1]
    assert not np.array_equal(first[2], second[2])
