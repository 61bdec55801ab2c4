"""The gap library is a plugin protocol: one registered class is a new candidate.

The test registers a measurement-side candidate of its own -- a camera scale error (the
sidecar's tank size or homography off by 1 % x size: positions about the tank centre and
velocities scaled) -- injects that error into a small state-space folder, and sees the
diagnosis rank it first and name it, with its size.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.gap.bench import QUICK_PICKS, _state_space_states, make_specs
from pipeline.gap.candidates import PhysicsCandidate
from pipeline.gap.library import (
    candidate_classes,
    library,
    register_candidate,
    unregister_candidate,
)

SCALE_PER_SIZE = 0.01
INJECTED_SIZE = 5.0


class ScaleError(PhysicsCandidate):
    """The camera's scale is off by ``SCALE_PER_SIZE`` x size (either sign)."""

    name = "scale_error"
    description = "positions about the tank centre and velocities scaled by 1 + 0.01 size"
    size_bounds = (-24.0, 24.0)
    size_scan = (-4.0, -1.0, 1.0, 4.0)

    @classmethod
    def observe(cls, exp, out, effect, size):
        k = 1.0 + SCALE_PER_SIZE * size
        L, W = exp.extra.get("tank_size_m", (5.0, 4.0))
        out["x0"] = L / 2 + k * (out["x0"] - L / 2)
        out["y0"] = W / 2 + k * (out["y0"] - W / 2)
        for s in ("vx", "vy", "v"):
            if s in out:
                out[s] = k * out[s]

    def physical(self, size):
        return {"scale": 1.0 + SCALE_PER_SIZE * size}


@pytest.fixture
def registered():
    register_candidate(ScaleError)
    yield ScaleError
    unregister_candidate(ScaleError.name)


def _scaled_folder(root, k: float):
    """A clean state-space folder whose measured positions and velocities are scaled."""
    from pipeline.identification import load_experiments
    from pipeline.io import atomic_write_csv, read_csv
    from pipeline.synth.generate import make_folder
    from pipeline.synth.measurement import MeasurementErrorModel

    specs = make_specs(None, 0.0, 3, QUICK_PICKS[:4])
    make_folder(specs, root, workers=1, render=False, progress=False, max_duration_s=6.0)
    states = _state_space_states(root, specs, MeasurementErrorModel())
    L, W = 5.0, 4.0
    for f in sorted(states.glob("*.csv")):
        st = read_csv(f)
        st["x0"] = L / 2 + k * (st["x0"] - L / 2)
        st["y0"] = W / 2 + k * (st["y0"] - W / 2)
        st["vx"], st["vy"] = k * st["vx"], k * st["vy"]
        atomic_write_csv(f, st)
    exps, _ = load_experiments(states, root)
    return exps


def test_registered_class_joins_the_library(registered):
    classes = candidate_classes()
    assert classes["scale_error"] is ScaleError
    # after the model's effects, in the parallel effect stage, and excludable
    assert list(classes).index("scale_error") > list(classes).index("camera_distortion")
    assert "scale_error" in [n for n, _ in library()["effect"]]
    assert "scale_error" not in [n for n, _ in library(["scale_error"])["effect"]]
    unregister_candidate("scale_error")
    assert "scale_error" not in candidate_classes()
    register_candidate(ScaleError)


def test_measurement_side_effect_needs_its_own_candidate():
    from pipeline.gap.camera import CameraCandidate

    # the lens error is measurement-side: the generic effect candidate cannot simulate it,
    # its registered class can (the sidecar then decides)
    assert "measurement-side" in PhysicsCandidate.applicable("camera_distortion", [])
    assert CameraCandidate.applicable("camera_distortion", []) is None
    assert PhysicsCandidate.applicable("servo_lag", []) is None


def test_unnamed_class_is_refused():
    class Nameless(PhysicsCandidate):
        pass

    with pytest.raises(ValueError, match="own name"):
        register_candidate(Nameless)


def test_registered_candidate_is_found_ranked_and_sized(registered, tmp_path):
    from pipeline.gap.diagnose import diagnose
    from pipeline.gap.options import GapOptions
    from pipeline.model.params import FishParams

    exps = _scaled_folder(tmp_path, 1.0 + SCALE_PER_SIZE * INJECTED_SIZE)
    # the published model: the virtual tank's own coefficients (the scale error is the gap)
    base = FishParams().hydro.values("identified")
    opts = GapOptions.from_dict({
        "library": {"exclude": ["joint_damping", "reynolds_drag", "reactive_thrust",
                                "camera_distortion", "wave_disturbance"]},
        "fit": {"max_nfev": 4, "max_nfev_null": 6}, "verdict": {"n_boot": 100},
        "where": {"run": False}})
    d = diagnose(exps, base, options=opts)
    names = {r["effect"] for r in d["ranking"]}
    assert names == {"null", "servo_lag", "current_drift", "scale_error", "catch_all"}
    assert d["named_ranking"][0] == "scale_error", d["named_ranking"]
    assert d["verdict"]["effect"] == "scale_error", d["verdict"]["candidate_checks"]
    top = next(r for r in d["ranking"] if r["effect"] == "scale_error")
    # the drag coefficients refitted with it (cd0, cd3) take part of a speed scale: a third
    # of the gap or more is left for the candidate, and its size has the injected sign and
    # at least a third of its value (measured: G 0.43, size 2.6 of 5)
    assert top["gap_closed"] > 0.3, top["gap_closed"]
    assert INJECTED_SIZE / 3 < top["params"]["size"] < 1.5 * INJECTED_SIZE, top["params"]
    assert np.isclose(top["params"]["physical"]["scale"],
                      1.0 + SCALE_PER_SIZE * top["params"]["size"])
