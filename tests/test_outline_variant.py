"""Render-only outline variants (pipeline.synth.outline_variant) and the benchmark's picks.

The perturbed outline differs from the nominal one by its stated factors, the truth and
the sidecars do not change with it, and the nominal drawing is the drawing without the
option.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.bench.vision import ratio_to_default, spread_trials
from pipeline.camera import PinholeCamera
from pipeline.io import read_csv
from pipeline.robot import default_robot
from pipeline.synth.cli import main as synth_main
from pipeline.synth.fish_shape import fish_outline, polygon_area
from pipeline.synth.generate import RenderSettings, make_trial
from pipeline.synth.outline_variant import PERTURBED, VariantShape, variant_shape
from pipeline.synth.render import Renderer
from pipeline.synth.trials import TRUTH_OUTPUT_COLUMNS, TrialSpec, default_trials

MM = 4000.0  # raster scale of the geometry checks: px per metre (0.25 mm pixels)


@pytest.fixture(scope="module")
def shapes():
    robot = default_robot()
    nominal, body = robot.fish_shape(), robot.body_params()
    return nominal, variant_shape("perturbed", nominal, body), body


def _column_widths(shape, body) -> tuple[np.ndarray, np.ndarray]:
    """Rasterised full width (m) of the straight body at each 0.5 mm of arclength."""
    o = fish_outline(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, shape=shape, body=body)
    nose_x = float(o["body"][0, 0])
    poly = (o["body"] - [nose_x - 0.6, -0.1]) * MM  # nose at x = 0.6 m, axis at y = 0.1 m
    m = np.zeros((int(0.2 * MM), int(0.7 * MM)), np.uint8)
    cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
    s = 0.6 - (np.arange(m.shape[1]) + 0.5) / MM  # arclength behind the nose
    return s, m.sum(axis=0) / MM


def test_perturbed_widths_differ_by_the_stated_factors(shapes):
    nominal, pert, body = shapes
    lengths = body.arrays()["length"]
    s_j1, s_j3 = float(lengths[0]), float(lengths[:3].sum())
    s, w_nom = _column_widths(nominal, body)
    _, w_pert = _column_widths(pert, body)
    head = (s > nominal.s_max_width) & (s < s_j1 - PERTURBED.scale_blend - 0.002)
    mid = (s > s_j1 + PERTURBED.scale_blend + 0.002) & (s < s_j3 - 0.02)
    # the profile itself: exactly the stated factors on the head link and the mid links
    for sel, factor in ((head, 1.15), (mid, 0.85)):
        np.testing.assert_allclose(pert.width(s[sel], s_j3), factor * nominal.width(s[sel], s_j3),
                                   rtol=1e-12)  # fmt: skip
    # the drawn widths (straight between vertices; 0.25 mm pixels): within 1 mm of it
    assert np.all(np.abs(w_pert[head] - 1.15 * w_nom[head]) <= 0.001)
    assert np.all(np.abs(w_pert[mid] - 0.85 * w_nom[mid]) <= 0.001)
    assert np.median(w_pert[head] / w_nom[head]) == pytest.approx(1.15, abs=0.01)
    assert np.median(w_pert[mid] / w_nom[mid]) == pytest.approx(0.85, abs=0.02)
    # the pointier nose: narrower than the widened ellipse over the first 5 cm
    nose = (s > 0.005) & (s < 0.05)
    assert np.all(w_pert[nose] < 1.15 * w_nom[nose] - 2.0 / MM)
    # the caudal fin is another shape: smaller, shorter, and still attached at J3
    f_nom, f_pert = nominal.fin_local(), pert.fin_local()
    assert polygon_area(f_pert) < 0.9 * polygon_area(f_nom)  # 0.84
    assert f_pert[:, 0].max() < f_nom[:, 0].max()
    assert f_pert[0, 1] == pytest.approx(0.5 * pert.width(np.array([s_j3]), s_j3)[0])


def test_variant_keeps_the_kinematics(shapes):
    nominal, pert, body = shapes
    pose = (2.0, 1.5, 0.4, 0.3, -0.2, 0.35)
    a = fish_outline(*pose, shape=nominal, body=body)
    b = fish_outline(*pose, shape=pert, body=body)
    for key in ("joints", "tip", "cm0"):
        np.testing.assert_array_equal(a[key], b[key])
    assert isinstance(pert, VariantShape) and variant_shape("nominal", nominal, body) is nominal
    with pytest.raises(ValueError, match="nominal"):
        variant_shape("wobbly", nominal, body)


@pytest.fixture(scope="module")
def cam():
    return PinholeCamera.default(320, 256, seed=1)


def test_nominal_option_is_the_drawing_without_it_and_variant_is_deterministic(cam):
    pose = np.array([[2.4, 2.0, 0.2, 0.3, 0.4, 0.2]])
    plain = Renderer(cam, look="colour_on_blue", seed=5)
    nominal = Renderer(cam, look="colour_on_blue", seed=5, outline="nominal")
    pert = Renderer(cam, look="colour_on_blue", seed=5, outline="perturbed")
    again = Renderer(cam, look="colour_on_blue", seed=5, outline="perturbed")
    assert nominal.shape == plain.shape
    np.testing.assert_array_equal(nominal.body_colour, plain.body_colour)
    # the variant's colours come from their own stream: the other draws stay
    assert pert.fin_alpha == plain.fin_alpha
    np.testing.assert_array_equal(pert.shadow_offset, plain.shadow_offset)
    assert pert.colour_name != plain.colour_name
    f_plain = plain.render(0.5, pose, frame_index=3)
    np.testing.assert_array_equal(nominal.render(0.5, pose, frame_index=3), f_plain)
    f_pert = pert.render(0.5, pose, frame_index=3)
    np.testing.assert_array_equal(again.render(0.5, pose, frame_index=3), f_pert)
    assert np.abs(f_pert.astype(int) - f_plain).max() > 60  # another robot is drawn
    # the two halves of the perturbation alone: outline with nominal colours, and back
    shape_only = Renderer(cam, look="colour_on_blue", seed=5, outline="perturbed-shape")
    colours_only = Renderer(cam, look="colour_on_blue", seed=5, outline="perturbed-colours")
    assert shape_only.shape == pert.shape and shape_only.colour_name == plain.colour_name
    assert colours_only.shape == plain.shape and colours_only.colour_name == pert.colour_name


def _dense_truth() -> tuple[pd.DataFrame, dict]:
    """A hand-made 0.4 s swim at 240 Hz in the truth's columns (no simulation needed)."""
    t = np.arange(0.0, 0.4 + 1e-9, 1 / 240)
    w = 2 * np.pi * 2.0
    cols = {c: np.zeros_like(t) for c in TRUTH_OUTPUT_COLUMNS}
    cols.update(t=t, x0=1.5 + 0.2 * t, y0=2.0 + 0.01 * t, theta0=0.05 * np.sin(w * t),
                phi1=0.4 * np.sin(w * t - 0.4), phi2=0.5 * np.sin(w * t - 1.1),
                phi3=0.3 * np.sin(w * t - 1.8), vx=np.full_like(t, 0.2), f_tail=2.0)  # fmt: skip
    info = {"effects": {}, "tail_beat_frequency": 2.0, "end_reason": "max_duration"}
    return pd.DataFrame(cols), info


def test_truth_and_sidecar_do_not_change_with_the_outline(tmp_path):
    spec = TrialSpec(trial_id="JN2_w20_xi70", joint="JN2", omega=20, xi_deg=70, seed=3,
                     look="dark_on_light")
    sim = _dense_truth()
    for outline in ("nominal", "perturbed"):
        make_trial(spec, tmp_path / outline, simulated=sim,
                   settings=RenderSettings(width=320, height=256, outline=outline))
    a, b = tmp_path / "nominal", tmp_path / "perturbed"
    pd.testing.assert_frame_equal(read_csv(a / "truth" / "JN2_w20_xi70.csv"),
                                  read_csv(b / "truth" / "JN2_w20_xi70.csv"))
    assert json.loads((a / "JN2_w20_xi70.json").read_text()) == json.loads(
        (b / "JN2_w20_xi70.json").read_text())
    assert (a / "JN2_w20_xi70.mp4").read_bytes() != (b / "JN2_w20_xi70.mp4").read_bytes()
    assert not (b / "robot.yaml").exists()  # the tracker keeps the nominal description


def test_cli_refuses_an_unknown_outline(capsys):
    with pytest.raises(SystemExit) as err:
        synth_main(["--outline", "wobbly", "--no-render"])
    assert err.value.code == 2
    assert "perturbed" in capsys.readouterr().err


def test_spread_trials_cover_builds_omegas_xi_and_looks():
    looks = {s.trial_id: s.look for s in default_trials()}
    ids = spread_trials(12)
    parts = [t.split("_") for t in ids]
    assert len(ids) == 12
    assert {(j, x) for j, _, x in parts} == {(f"JN{k}", x) for k in range(1, 5)
                                             for x in ("xi10", "xi70")}  # fmt: skip
    omegas = [w for _, w, _ in parts]
    assert sorted(set(omegas)) == [f"w{w}" for w in (18, 20, 22, 24, 26, 28)]
    assert all(omegas.count(w) == 2 for w in set(omegas))
    assert sorted(looks[t] for t in ids).count("dark_on_light") == 6
    # 8 per tank: every build at both xi; five shifted tanks pool to more of the set
    tanks = [spread_trials(8, offset=k) for k in range(5)]
    assert all(len(t) == 8 and len({x.split("_")[0] for x in t}) == 4 for t in tanks)
    assert len(set().union(*tanks)) == 40
    assert spread_trials(48) == [s.trial_id for s in default_trials()]


def test_ratio_to_default_judges_position_and_gait_lines():
    def figs(pos, line):
        return {"position_rmse_m": pos, "vx_rmse": 0.002, "n_trials": 3,
                "measurement": {"gait_locked_error_mm_s": {
                    "vx": {"2f": {"median": line, "max": 2 * line}}}}}  # fmt: skip

    r = ratio_to_default(figs(0.0012, 0.6), figs(0.001, 0.5))
    assert r["ratios"]["position_rmse_m"] == pytest.approx(1.2)
    assert r["ratios"]["gait_locked_error_mm_s.vx.2f.max"] == pytest.approx(1.2)
    assert r["all_pass"] and "vx_rmse" not in r["pass"]
    r = ratio_to_default(figs(0.002, 0.6), figs(0.001, 0.5))
    assert not r["all_pass"] and r["pass"] == {
        "position_rmse_m": False, "gait_locked_error_mm_s.vx.2f.median": True,
        "gait_locked_error_mm_s.vx.2f.max": True}
