"""The robot description: the shipped paper robot, files, scaling, the sidecar's choice,
generic bodies, the link outlines of the pose fit, and the tracker's size message."""

from __future__ import annotations

import json
import math
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from pipeline.camera import PinholeCamera
from pipeline.contract import load_sidecar
from pipeline.io import PipelineError
from pipeline.model.params import BodyParams, CPGParams, FishParams
from pipeline.robot import (
    GenericBody,
    RobotDescription,
    body_size,
    default_robot,
    link_outlines,
    robot_for_sidecar,
)
from pipeline.robot.outlines import pose_link_outlines
from pipeline.synth.fish_shape import FishShape, fish_outline
from pipeline.synth.render import Renderer
from pipeline.synth.video import write_video
from pipeline.vision import VisionOptions, track_video
from pipeline.vision.scene import make_scene

W, H, FPS = 640, 512, 30.0


def _sidecar(trial_id: str = "t", **extra) -> dict:
    cam = PinholeCamera.default(W, H)
    return {"trial_id": trial_id, "joint": "JN1", "ks_gmm_per_deg": 100.0, "omega": 28.0,
            "xi_deg": 70.0, "fps": FPS, "calibration": cam.to_sidecar_calibration(),
            "tank_size_m": [5.0, 4.0], **extra}  # fmt: skip


def _write_sidecar(folder: Path, trial_id: str = "t", **extra) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f"{trial_id}.json"
    p.write_text(json.dumps(_sidecar(trial_id, **extra)))
    return p


# --------------------------------------------------------------------------------------
# the shipped robot and files
# --------------------------------------------------------------------------------------


def test_shipped_yaml_is_the_papers_tables():
    """chen2021.yaml holds tables 1-3 exactly, the renderer's outline and the head CM."""
    d = default_robot()
    assert d.body_params() == BodyParams()
    assert d.cpg_params() == CPGParams()
    assert d.joints == FishParams().joints
    assert d.fish_shape() == FishShape()
    assert d.tracked_behind_nose_m == BodyParams().links[0].lc == 0.19
    assert d.body_length_m == pytest.approx(0.55)
    assert d.file == "default robot"
    # shipped as package data: found through the package, not the source tree
    assert resources.files("pipeline.robot").joinpath("chen2021.yaml").is_file()


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_save_load_round_trip(tmp_path, suffix):
    d = default_robot().scaled(0.7)
    path = d.save(tmp_path / f"robot{suffix}")
    back = RobotDescription.load(path)
    assert back == d and back.file == str(path)


def test_partial_file_keeps_the_rest(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump({"outline": {"max_width": 0.09}, "joints": {"JX": {
        "ks_gmm_per_deg": 50.0}}}))
    d = RobotDescription.load(p)
    assert d.outline.max_width == 0.09 and d.outline.fin_lobe_s == FishShape().fin_lobe_s
    assert d.links == default_robot().links
    assert d.joint("JX").ks_gmm_per_deg == 50.0 and d.joint("JX").name == "JX"
    with pytest.raises(ValueError, match="unknown joint build 'JN1'"):
        d.joint("JN1")


@pytest.mark.parametrize(("data", "key"), [
    ({"links": [{"mass": -1.0, "length": 0.35, "lc": 0.19, "area_x": 0.07, "area_y": 0.02,
                 "inertia": 0.06}] * 4}, "links.0.mass"),
    ({"outline": {"max_widht": 0.1}}, "outline.max_widht"),
    ({"outline": {"fin_notch_s": 0.2}}, "outline"),
    ({"outline": {"s_max_width": 0.6}}, "s_max_width"),
    ({"joints": {"JN1": {"ks_gmm_per_deg": -5.0}}}, "joints.JN1.ks_gmm_per_deg"),
    ({"joints": {"JN1": {"name": "JN2", "ks_gmm_per_deg": 5.0}}}, "joints.JN1"),
    ({"cpg": {"c": 0.0}}, "cpg.c"),
    ({"tracked_point": {"behind_nose_m": 0.5}}, "tracked_point.behind_nose_m"),
])  # fmt: skip
def test_invalid_values_name_the_key(tmp_path, data, key):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(PipelineError) as exc:
        RobotDescription.load(p)
    line = str(exc.value)
    assert "\n" not in line and line.startswith(str(p)) and key in line


def test_unreadable_files(tmp_path):
    with pytest.raises(PipelineError, match="not found"):
        RobotDescription.load(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text("links: [unclosed\n")
    with pytest.raises(PipelineError, match="not a readable"):
        RobotDescription.load(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(PipelineError, match="mapping"):
        RobotDescription.load(tmp_path / "list.yaml")


# --------------------------------------------------------------------------------------
# scaling
# --------------------------------------------------------------------------------------


def test_scaled_is_geometric():
    d, f = default_robot(), 0.4
    s = d.scaled(f)
    for a, b in zip(d.links, s.links, strict=True):
        assert b.length == pytest.approx(f * a.length) and b.lc == pytest.approx(f * a.lc)
        assert b.area_x == pytest.approx(f**2 * a.area_x)
        assert b.area_y == pytest.approx(f**2 * a.area_y)
        assert b.mass == pytest.approx(f**3 * a.mass)
        assert b.inertia == pytest.approx(f**5 * a.inertia)
    assert s.body_length_m == pytest.approx(f * 0.55)
    assert s.outline.max_width == pytest.approx(f * d.outline.max_width)
    assert s.outline.taper_power == d.outline.taper_power
    assert s.outline.n_side == d.outline.n_side
    assert s.joints == d.joints and s.cpg == d.cpg
    assert s.tracked_behind_nose_m == pytest.approx(f * d.tracked_behind_nose_m)
    assert d.scaled(1.0).links == d.links
    # the drawn outline is the default's, scaled about the origin
    pose = (1.0, 2.0, 0.4, 0.3, -0.4, 0.2)
    big = fish_outline(*pose, robot=d)
    small = fish_outline(f * 1.0, f * 2.0, *pose[2:], robot=s)
    for key in ("body", "fin", "joints", "tip"):
        np.testing.assert_allclose(small[key], f * big[key], atol=1e-12)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="scale factor"):
            d.scaled(bad)


# --------------------------------------------------------------------------------------
# which body a trial shows
# --------------------------------------------------------------------------------------


def test_sidecar_resolution_order(tmp_path):
    """body_length_m > the sidecar's robot > robot.yaml beside the videos > default."""
    folder = tmp_path / "videos"
    side = _write_sidecar(folder)
    assert robot_for_sidecar(side, load_sidecar(side)) == default_robot()
    assert robot_for_sidecar(side, load_sidecar(side)).file == "default robot"

    beside = default_robot().scaled(0.5).save(folder / "robot.yaml")
    got = robot_for_sidecar(side, load_sidecar(side))
    assert got.body_length_m == pytest.approx(0.275) and got.file == str(beside)

    (tmp_path / "robots").mkdir()
    named = default_robot().scaled(2.0).save(tmp_path / "robots" / "big.yaml")
    side = _write_sidecar(folder, robot="../robots/big.yaml")
    got = robot_for_sidecar(side, load_sidecar(side))
    assert got.body_length_m == pytest.approx(1.1)
    assert Path(got.file).resolve() == named.resolve()

    side = _write_sidecar(folder, body_length_m=0.12, body_width_m=0.02)
    got = robot_for_sidecar(side, load_sidecar(side))
    assert isinstance(got, GenericBody) and got.length_m == 0.12 and got.width_m == 0.02
    assert str(side) in got.file and "body_length_m" in got.file

    side = _write_sidecar(folder, robot="missing.yaml")
    with pytest.raises(PipelineError, match="missing.yaml.*does not exist"):
        robot_for_sidecar(side, load_sidecar(side))


def test_contract_keys_validated(tmp_path):
    for extra, key in (({"robot": "r.yaml", "body_length_m": 0.2}, "body_length_m"),
                       ({"body_width_m": 0.02}, "body_width_m"),
                       ({"body_length_m": 0.1, "body_width_m": 0.2}, "body_width_m"),
                       ({"body_length_m": 0.0}, "body_length_m"),
                       ({"robot": ""}, "robot")):  # fmt: skip
        side = _write_sidecar(tmp_path, **extra)
        with pytest.raises(PipelineError, match=f"key '{key}'"):
            load_sidecar(side)


def test_generic_body_sets_the_scene(tmp_path):
    """The tracker's sizes follow body_length_m at the documented proportions; the
    default robot gives the tables' head length and CM."""
    opts = VisionOptions()
    side = _write_sidecar(tmp_path)
    ref = make_scene(W, H, FPS, load_sidecar(side), opts, side)
    assert (ref.body_length, ref.head_length, ref.head_cm) == (
        BodyParams().body_length, 0.35, 0.19)
    assert ref.body.file == "default robot" and not ref.body.generic
    side = _write_sidecar(tmp_path, body_length_m=0.2)
    gen = make_scene(W, H, FPS, load_sidecar(side), opts, side)
    assert gen.body.generic and gen.body_length == 0.2
    assert gen.head_length == pytest.approx(0.2 * 0.35 / 0.55)
    assert gen.head_cm == pytest.approx(0.2 * 0.19 / 0.55)
    assert gen.nominal_px == pytest.approx(ref.nominal_px * (0.2 / ref.body_length) ** 2)
    size = body_size(GenericBody(length_m=0.2, width_m=0.05))
    assert size.width_m == 0.05 and sum(size.link_lengths_m) == pytest.approx(0.2)


# --------------------------------------------------------------------------------------
# link outlines: the pose fit's chain covers what the virtual tank draws
# --------------------------------------------------------------------------------------

_RES = 1e-4  # m per raster pixel


def _raster(polys: list[np.ndarray], origin: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    for p in polys:
        cv2.fillPoly(m, [np.round((p - origin) / _RES * 16).astype(np.int32)], 1, shift=4)
    return m


@pytest.mark.parametrize("robot", [default_robot(), default_robot().scaled(0.5)],
                         ids=["paper", "half"])
def test_link_outlines_cover_the_drawn_outline(robot):
    """Posed by the model's kinematics at several joint angles, the union of the link
    polygons covers the rendered body + fin to within 1 mm everywhere (IoU >= 0.99);
    it exceeds it only in the concave corner of a bent joint (the tank's 15 mm normal
    blend), by at most ~2.5 mm at 0.5 rad."""
    polys = link_outlines(robot)
    assert len(polys) == 4 and all(p.shape[1] == 2 for p in polys)
    f = robot.body_length_m / 0.55
    for pose in [(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (1.0, 2.0, 0.3, 0.45, 0.5, 0.4),
                 (-1.0, 0.5, -2.0, -0.45, -0.5, -0.4), (0.0, 0.0, 2.0, 0.45, -0.5, 0.4)]:
        o = fish_outline(*pose, robot=robot)
        posed = pose_link_outlines(polys, *pose, description=robot)
        drawn = [o["body"], o["fin"]]
        pts = np.vstack(drawn + posed)
        origin = pts.min(0) - 0.005
        shape = tuple(np.ceil((pts.max(0) - origin + 0.005) / _RES).astype(int)[::-1])
        a, b = _raster(drawn, origin, shape), _raster(posed, origin, shape)
        iou = (a & b).sum() / (a | b).sum()
        to_b = cv2.distanceTransform(1 - b, cv2.DIST_L2, 5) * _RES
        to_a = cv2.distanceTransform(1 - a, cv2.DIST_L2, 5) * _RES
        assert iou >= 0.99, pose
        assert to_b[a > 0].max() <= 1e-3, pose  # every drawn pixel within 1 mm of the chain
        assert to_a[b > 0].max() <= 2.5e-3 * max(f, 0.5), pose


def test_link_outline_frames():
    """s grows backwards from the link's front joint, t is lateral; L0 starts at the
    nose, the joints' rounded ends reach one half width past the joint."""
    d = default_robot()
    polys = link_outlines(d)
    l0 = d.links[0].length
    assert polys[0][:, 0].min() == pytest.approx(0.0)
    half_j1 = polys[0][np.argmin(np.abs(polys[0][:, 0] - l0)), 1]
    assert polys[0][:, 0].max() == pytest.approx(l0 + abs(half_j1), abs=1e-3)
    assert polys[1][:, 0].min() == pytest.approx(-abs(half_j1), abs=1e-3)
    for p in polys:
        np.testing.assert_allclose(np.sort(p[:, 1]), np.sort(-p[:, 1]), atol=1e-12)
    np.testing.assert_array_equal(polys[3], d.fish_shape().fin_local())


# --------------------------------------------------------------------------------------
# the tracker's "never found" message
# --------------------------------------------------------------------------------------


def _clip(tmp_path: Path, trial_id: str, *, fish: bool, **side) -> Path:
    """40 frames of the default robot swimming slowly (or of the empty tank)."""
    cam = PinholeCamera.default(W, H)
    rnd = Renderer(cam, look="dark_on_light", seed=2, n_subframes=1)
    frames = []
    for i in range(40):
        x = 1.2 + 0.025 * i
        pose = np.array([[x, 2.0, 0.1, 0.3 * math.sin(i / 3), 0.3 * math.sin(i / 3 - 1), 0.0]])
        frames.append(rnd.render(i / FPS, pose if fish else np.full_like(pose, np.nan),
                                 frame_index=i))
    video = tmp_path / f"{trial_id}.mp4"
    write_video(video, frames, FPS)
    _write_sidecar(tmp_path, trial_id, **side)
    return video


def test_never_found_says_sizes_and_source(tmp_path):
    """A sidecar whose generic body is far larger than the robot in the video: the
    message gives the size looked for (px), the file that set it, and the largest
    candidate, robot-sized."""
    video = _clip(tmp_path, "big", fish=True, body_length_m=2.0)
    with pytest.raises(PipelineError) as exc:
        track_video(video, tmp_path / "big.json")
    line = str(exc.value)
    assert "\n" not in line and "fish never found" in line and "big.mp4" in line
    assert "2 m =" in line and "big.json (body_length_m)" in line
    seen = line.split("largest candidate seen is ")[1]
    length_m = float(seen.split("(")[1].split(" m")[0])
    assert 0.35 < length_m < 0.75  # the 0.55 m robot, not the 2 m looked for
    looked_px = float(line.split("2 m = ")[1].split(" px")[0])
    assert float(seen.split(" px")[0]) < 0.5 * looked_px


def test_never_found_in_an_empty_tank(tmp_path):
    video = _clip(tmp_path, "empty", fish=False)
    with pytest.raises(PipelineError) as exc:
        track_video(video, tmp_path / "empty.json")
    line = str(exc.value)
    assert "fish never found" in line and "size set by default robot" in line
    assert "0.55 m =" in line and ("no candidate blob" in line or "largest candidate" in line)


# --------------------------------------------------------------------------------------
# the model stages need a robot
# --------------------------------------------------------------------------------------


def test_model_stages_refuse_generic_bodies(tmp_path, capsys):
    """Identification, validation and gap exit with one line naming the sidecar when the
    folder's bodies are generic (body_length_m)."""
    from pipeline.gap.cli import main as gap_main
    from pipeline.identification.cli import main as ident_main
    from pipeline.report.cli import main as report_main

    videos = tmp_path / "videos"
    side = _write_sidecar(videos, "fish", body_length_m=0.1)
    states = tmp_path / "results" / "states"
    states.mkdir(parents=True)
    (states / "fish.csv").write_text("t,x0\n0,0\n")
    params = tmp_path / "params.json"
    params.write_text("{}")
    runs = {
        "identification": lambda: ident_main(["--states", str(states), "--videos", str(videos),
                                              "--out", str(tmp_path / "ident")]),
        "validation": lambda: report_main(["validate", "--states", str(states), "--videos",
                                           str(videos), "--params", str(params), "--out",
                                           str(tmp_path / "val")]),
        "gap": lambda: gap_main(["--states", str(states), "--videos", str(videos), "--params",
                                 str(params), "--out", str(tmp_path / "gap")]),
    }  # fmt: skip
    for stage, run in runs.items():
        code = run()
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert code != 0, stage
        assert len(err) == 1 and err[0].startswith(f"error: {side}"), (stage, err)
        assert "need a robot description" in err[0] and "body_length_m" in err[0]
    # a robot folder passes the guard (and fails later for its own reasons)
    _write_sidecar(videos, "fish")
    ident_main(["--states", str(states), "--videos", str(videos), "--out", str(tmp_path / "i")])
    assert "robot description" not in capsys.readouterr().err


def test_virtual_tank_draws_and_simulates_the_named_robot(tmp_path):
    """synth --robot: the truth is the scaled robot's (its fin tip from its own links),
    the sidecars carry its springs, and robot.yaml lies beside the videos."""
    from pipeline.model.kinematics import joint_positions
    from pipeline.synth.cli import main as synth_main

    robot = default_robot().scaled(0.6, springs=True)
    path = robot.save(tmp_path / "small.yaml")
    out = tmp_path / "v"
    assert synth_main(["--quick", "--no-render", "--duration", "0.5", "--workers", "1",
                       "--robot", str(path), "--out", str(out)]) == 0
    assert RobotDescription.load(out / "robot.yaml") == robot
    side = json.loads((out / "JN1_w28_xi70.json").read_text())
    assert side["ks_gmm_per_deg"] == pytest.approx(100.0 * 0.6**5)
    from pipeline.io import read_csv

    truth = read_csv(out / "truth" / "JN1_w28_xi70.csv")
    tip = joint_positions(truth.x0, truth.y0, truth.theta0, truth.phi1, truth.phi2, truth.phi3,
                          body=robot.body_params())["tip"]
    np.testing.assert_allclose(np.c_[truth.xt, truth.yt], tip, atol=1e-9)
    assert robot_for_sidecar(out / "JN1_w28_xi70.json", side) == robot


def test_model_stages_use_the_folders_robot(tmp_path):
    """folder_params: the paper's robot by default (parameters unchanged), a robot.yaml
    beside the videos gives its links, CPG and builds; two robots in one folder are
    refused in one line naming a sidecar."""
    from pipeline.io import PipelineError
    from pipeline.model.params import FishParams
    from pipeline.robot import folder_params

    side = {"trial_id": "a", "joint": "JN1", "ks_gmm_per_deg": 100.0, "omega": 20.0,
            "xi_deg": 10.0, "fps": 30.0,
            "calibration": {"tank_corners_px": [[10, 500], [630, 500], [630, 10], [10, 10]]},
            "tank_size_m": [5.0, 4.0]}  # fmt: skip
    (tmp_path / "a.json").write_text(json.dumps(side))
    assert folder_params(tmp_path) == FishParams()
    small = default_robot().scaled(0.5)
    small.save(tmp_path / "robot.yaml")
    p = folder_params(tmp_path)
    assert p.body == small.body_params() and p.hydro == FishParams().hydro
    other = tmp_path / "other.yaml"
    default_robot().save(other)
    (tmp_path / "b.json").write_text(json.dumps({**side, "trial_id": "b", "robot": "other.yaml"}))
    with pytest.raises(PipelineError, match="b.json: names another robot"):
        folder_params(tmp_path)
