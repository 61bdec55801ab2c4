"""Generic mode's checks in the vision stage: a trial with most frames flagged warns
loudly with the count and the likely cause, positions outside the tank corners are never
``ok``, and a generic body's bending head does not flag a frame.

The constructed clip: the paper's robot rendered swimming straight along +x in the
virtual tank (5 x 4 m), while the sidecar's tank corners enclose only x <= 1.45 m of it.
The robot starts inside and swims out: in most frames its silhouette crosses or lies
beyond the corners' edge, so most frames are ``wall``, and the warning names the tank
corners as the likely cause.  Outside the corners the flag is ``wall`` (the contract's
flags are ok/lost/wall/reflection only, and ``wall`` already says the tank's edge makes
the position untrustworthy; see pipeline/vision/flags.py).
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pandas as pd
import pytest

from pipeline.camera import PinholeCamera
from pipeline.contract import QUALITY_LOST, QUALITY_OK, QUALITY_REFLECTION, QUALITY_WALL
from pipeline.synth.render import Renderer
from pipeline.synth.video import write_video
from pipeline.vision.flags import flag_outside_tank, most_flagged_line, reason_counts

W, H, FPS = 640, 512, 30.0
N_FRAMES = 40
TANK_L = 1.45  # the sidecar's tank: x in [0, 1.45] m of the rendered 5 x 4 m tank


def _x0(i: int) -> float:
    """The head-link CM's x (m) in frame ``i`` (0.75 m/s along +x, y = 2 m)."""
    return 1.0 + 0.025 * i


@pytest.fixture(scope="module")
def out_of_tank(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The clip tracked by the stage's command line: exit code, stderr, tracks, summary."""
    from pipeline.vision.cli import main as vision_main

    root = tmp_path_factory.mktemp("generic")
    videos = root / "videos"
    videos.mkdir()
    cam = PinholeCamera.default(W, H)
    rnd = Renderer(cam, look="dark_on_light", seed=3, n_subframes=1)
    frames = []
    for i in range(N_FRAMES):
        s = np.sin(i / 3.0)
        pose = np.array([[_x0(i), 2.0, 0.0, 0.3 * s, 0.3 * np.sin(i / 3.0 - 1.0), 0.0]])
        frames.append(rnd.render(i / FPS, pose, frame_index=i))
    write_video(videos / "out.mp4", frames, FPS)
    cal = cam.to_sidecar_calibration()
    rim = np.array([[0.0, 0.0], [TANK_L, 0.0], [TANK_L, 4.0], [0.0, 4.0]])
    corners = cam.camera_model().world_to_pixel(rim, 0.0)
    cal["tank_corners_px"] = [[float(u), float(v)] for u, v in corners]
    side = {"trial_id": "out", "joint": "JN1", "ks_gmm_per_deg": 100.0, "omega": 28.0,
            "xi_deg": 70.0, "fps": FPS, "calibration": cal, "tank_size_m": [TANK_L, 4.0]}
    (videos / "out.json").write_text(json.dumps(side))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = vision_main(["--videos", str(videos), "--out", str(root / "tracks")])
    tracks = pd.read_csv(root / "tracks" / "out.csv", comment="#")
    summary = json.loads((root / "tracks" / "out.json").read_text())
    return {"code": code, "stderr": err.getvalue(), "tracks": tracks, "summary": summary}


def test_positions_outside_the_tank_corners_are_never_ok(out_of_tank):
    """The tracker follows the robot out of the corners (its positions beyond x = L are
    finite and where it swims), but no frame there is ok; frames well inside are."""
    df = out_of_tank["tracks"]
    x = df.x0.to_numpy()
    outside = np.isfinite(x) & ((x > TANK_L) | (x < 0) | (df.y0 < 0) | (df.y0 > 4.0))
    assert outside.sum() >= 15  # it is tracked there, not lost
    truth = np.array([_x0(i) for i in range(N_FRAMES)])
    assert np.abs(x[outside] - truth[outside]).max() < 0.05
    assert not (df.quality[outside] == QUALITY_OK).any()
    assert (df.quality[outside] == QUALITY_WALL).all()
    # the whole body (nose 0.19 m ahead of the CM) more than the wall margin inside
    inside = truth + 0.19 + 0.02 < TANK_L - 0.03
    assert inside.sum() >= 3 and (df.quality[inside] == QUALITY_OK).all()


def test_most_frames_flagged_warns_loudly_with_count_and_cause(out_of_tank):
    """More than half the frames flagged: one warning line on stderr (and in the
    summary) with the count of flagged frames, per flag and per reason, and the likely
    cause (the tank corners); the tracks are still written, exit status 0."""
    run = out_of_tank
    q = run["summary"]["quality_counts"]
    n_bad = N_FRAMES - q["ok"]
    assert n_bad > N_FRAMES / 2 and q["wall"] == n_bad
    lines = [ln for ln in run["stderr"].splitlines() if ln.startswith("warning:")]
    flagged = [ln for ln in lines if "frames" in ln and "likely cause" in ln]
    assert len(flagged) == 1, run["stderr"]
    line = flagged[0]
    assert f"{n_bad} of {N_FRAMES} frames" in line and f"{n_bad} wall" in line
    assert "tank_corners_px" in line and "out.mp4" in line
    assert "outside the tank corners" in line.split("likely cause: ")[1]
    assert any("likely cause" in w for w in run["summary"]["warnings"])
    reasons = run["summary"]["flag_reasons"]
    assert sum(reasons.values()) == n_bad
    assert set(reasons) <= {"tank_edge", "outside_tank", "frame_edge"}
    assert run["code"] == 0


def test_flag_outside_tank_only_demotes_ok_frames():
    """ok frames outside the corners become wall; other flags stay; a wall frame
    outside takes the reason outside_tank unless the frame border cut it."""
    q = np.array([QUALITY_OK, QUALITY_OK, QUALITY_OK, QUALITY_REFLECTION, QUALITY_LOST,
                  QUALITY_OK, QUALITY_WALL, QUALITY_WALL], dtype=object)  # fmt: skip
    x = np.array([0.5, -0.01, 1.2, 2.0, np.nan, 1.0, 1.1, 1.1])
    y = np.array([0.5, 0.5, 0.5, 0.5, np.nan, 0.61, 0.3, 0.3])
    why = np.array(["", "", "", "area", "", "", "tank_edge", "frame_edge"], dtype=object)
    assert flag_outside_tank(q, x, y, (1.0, 0.6), why) == 3
    assert q.tolist() == [QUALITY_OK, QUALITY_WALL, QUALITY_WALL, QUALITY_REFLECTION,
                          QUALITY_LOST, QUALITY_WALL, QUALITY_WALL, QUALITY_WALL]  # fmt: skip
    assert why.tolist() == ["", "outside_tank", "outside_tank", "area", "", "outside_tank",
                            "outside_tank", "frame_edge"]  # fmt: skip
    assert reason_counts(q, why) == {"outside_tank": 4, "area": 1, "frame_edge": 1}


@pytest.mark.parametrize(("reasons", "cause"), [
    ({"head_shape": 30, "area": 5}, "body_length_m"),
    ({"glare": 20, "area": 16}, "glare"),
    ({"area": 35}, "merges with something"),
    ({"trajectory": 25, "refound": 11}, "jumps off"),
])  # fmt: skip
def test_most_flagged_line_names_the_dominant_cause(reasons, cause):
    n_bad = sum(reasons.values())
    counts = {QUALITY_OK: 60 - n_bad, QUALITY_LOST: 0, QUALITY_WALL: 0,
              QUALITY_REFLECTION: n_bad}  # fmt: skip
    line = most_flagged_line(counts, reasons)
    assert "\n" not in line and f"{n_bad} of 60 frames" in line
    assert cause in line.split("likely cause: ")[1]


def test_most_flagged_line_quiet_at_half_or_fewer_and_lost_counts():
    counts = {QUALITY_OK: 30, QUALITY_LOST: 0, QUALITY_WALL: 30, QUALITY_REFLECTION: 0}
    assert most_flagged_line(counts, {"tank_edge": 30}) == ""
    counts = {QUALITY_OK: 10, QUALITY_LOST: 40, QUALITY_WALL: 0, QUALITY_REFLECTION: 10}
    line = most_flagged_line(counts, {"area": 10})
    assert "50 of 60 frames" in line and "40 lost" in line
    assert "body size" in line.split("likely cause: ")[1]
