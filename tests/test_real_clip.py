"""Generic mode on a real recording: Tracktor's fast-start clip (one real fish, MIT).

The clip (``../shared/data/real/tracktor_faststart_onefish_annotated.mp4`` beside the
repository, see its README.md) is 960x540 px, 30 fps, 528 frames: a slender fish in a
round tank makes a C-bend escape turn (frames ~44-60) when something is dropped into the
water, then swims off left under a splash with bubbles and ripples.  It is another
tracker's output: a red contour and centroid are drawn on the fish, a frame counter top
left, and in some frames a false red contour on the splash or a bubble.

The sidecar (written here, generic mode):

* tank corners: the frame's corners.  The round tank's wall passes through the frame's
  corners (its bounding square lies partly outside the picture), so the frame is the
  largest rectangle of water the camera sees; the fish never leaves it.
* scale: unknown (no reference in the picture); 1 mm per pixel is assumed, so the tank
  is 0.96 x 0.54 m.  Only the ratio of body length to pixels matters to the tracker.
* body_length_m 0.12: the fish measured by eye on 4x-zoomed crops with a 10 px grid,
  nose to the faint caudal-fin tip: 127 px (frame 300) and 125 px (frame 400) when
  straight, 118 px chord when bent (frame 0); the source's README says ~120 px.
  (At 0.125 m the track stays on the fish with all frames ok, but in frames 76-81 of the
  fast run the silhouette loses the nose and the tracked point slides ~12 px back along
  the body: the hand-checked frame 79 below, 10.3 px off, then fails its 8 px tolerance.)

The hand-checked frames: each frame's nose and a point on the body's midline ~0.35 body
lengths behind it (the generic body's tracked point) were read off zoomed crops with a
pixel grid, independently of the tracks, and drawn back on the crops to confirm them.
They include the escape turn (48, 56), the fast swim after it (79, 87), the fish next to
the splash (150, 200) and the frames with a false red contour on the splash or a bubble
(87, 265, 358, 373).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
CLIP = REPO.parent / "shared" / "data" / "real" / "tracktor_faststart_onefish_annotated.mp4"
BODY_M = 0.12
MM_PER_PX = 1.0
BODY_PX = BODY_M * 1e3 / MM_PER_PX

#: frame -> (nose (u, v), midline point ~0.35 L behind the nose (u, v)), raw pixels
HAND_CHECKED = {
    0: ((737, 207), (758, 172)),  # resting before the escape
    48: ((719, 184), (765, 181)),  # C-bend of the escape turn
    56: ((703, 205), (745, 186)),  # S-bend after the turn
    79: ((634, 258), (674, 241)),  # fast swim after the turn
    87: ((610, 268), (651, 253)),  # false red contour on the splash at (529, 172)
    150: ((501, 270), (542, 255)),  # next to the splash
    200: ((351, 336), (393, 326)),  # a bubble just ahead of the tail
    265: ((211, 364), (254, 354)),  # false red contour on the splash at (669, 236)
    358: ((123, 371), (164, 365)),  # false red contour on the splash at (607, 304)
    373: ((115, 371), (157, 364)),  # false red contour on a bubble at (333, 440)
    450: ((78, 370), (120, 365)),
    527: ((53, 354), (96, 360)),  # last frame
}
#: frame -> centre of the false red contour another tracker drew off the fish
FALSE_CONTOURS = {87: (529, 172), 265: (669, 236), 358: (607, 304), 373: (333, 440)}

pytestmark = pytest.mark.skipif(
    not CLIP.is_file(), reason=f"the shared real clip is not present ({CLIP})")


def _sidecar() -> dict:
    w_px, h_px = 960, 540
    return {"trial_id": "fast", "joint": "JN4", "ks_gmm_per_deg": None, "omega": 20.0,
            "xi_deg": 0.0, "fps": 30.0,
            "calibration": {"tank_corners_px": [[0, h_px], [w_px, h_px], [w_px, 0], [0, 0]]},
            "tank_size_m": [w_px * MM_PER_PX / 1e3, h_px * MM_PER_PX / 1e3],
            "body_length_m": BODY_M}  # fmt: skip


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The clip tracked and estimated through the stages' command lines."""
    from pipeline.estimation.cli import main as estimation_main
    from pipeline.vision.cli import main as vision_main

    root = tmp_path_factory.mktemp("real")
    videos = root / "videos"
    videos.mkdir()
    (videos / "fast.mp4").symlink_to(CLIP)
    (videos / "fast.json").write_text(json.dumps(_sidecar()))
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = vision_main(["--videos", str(videos), "--out", str(root / "tracks")])
    tracks = pd.read_csv(root / "tracks" / "fast.csv", comment="#")
    summary = json.loads((root / "tracks" / "fast.json").read_text())
    with contextlib.redirect_stderr(io.StringIO()):
        est = estimation_main(["--tracks", str(root / "tracks"), "--videos", str(videos),
                               "--out", str(root / "states")])  # fmt: skip
    return {"root": root, "code": code, "stderr": err.getvalue(), "tracks": tracks,
            "summary": summary, "estimation": est}  # fmt: skip


def _pixel_heading(theta: float) -> np.ndarray:
    """The heading as a pixel direction (the corners put world y up the picture)."""
    return np.array([math.cos(theta), -math.sin(theta)])


def test_fish_found_in_almost_every_frame(run):
    df = run["tracks"]
    assert run["code"] == 0 and "warning" not in run["stderr"], run["stderr"]
    assert len(df) == 528
    assert (df.quality == "ok").mean() >= 0.95
    assert run["summary"]["quality_counts"]["lost"] == 0
    # the escape turn and the fast swim after it (a bending real head, not a rigid robot
    # head) are not flagged: the track is right there (see the hand-checked frames)
    assert (df.quality[40:90] == "ok").all()


def test_no_jump_beyond_one_body_length(run):
    """Consecutive ok frames: the tracked point moves less than one body length (the
    splash or the drawn contours are 2-5 body lengths from the fish)."""
    df = run["tracks"]
    ok = (df.quality == "ok").to_numpy()
    both = ok[1:] & ok[:-1]
    step = np.hypot(np.diff(df.x0.to_numpy()), np.diff(df.y0.to_numpy()))[both]
    assert step.size > 0.9 * len(df) and step.max() < BODY_M


def test_positions_on_the_fish_at_hand_checked_frames(run):
    """At every hand-checked frame the tracked point is on the fish's midline where it
    was marked (within 8 px, 0.07 body lengths; measured <= 5.3 px) and the heading
    points to the nose
    (within 25 deg; measured <= 15 deg, in the C-bend); at the frames with a false
    contour it is far from that contour."""
    df = run["tracks"]
    for i, (nose, mid) in HAND_CHECKED.items():
        r = df.iloc[i]
        assert r.quality == "ok", i
        at = np.array([r.u0, r.v0])
        assert np.hypot(*(at - mid)) <= 8.0, (i, at, mid)
        to_nose = np.subtract(nose, mid) / np.hypot(*np.subtract(nose, mid))
        cos = float(np.dot(_pixel_heading(r.theta0), to_nose))
        assert cos >= math.cos(math.radians(25.0)), (i, math.degrees(math.acos(min(cos, 1))))
    for i, centre in FALSE_CONTOURS.items():
        r = df.iloc[i]
        assert np.hypot(r.u0 - centre[0], r.v0 - centre[1]) > BODY_PX, i


def test_heading_continuous_through_the_escape_turn(run):
    """No heading step over 60 deg between consecutive frames (measured: 22 deg at most,
    in the C-bend), and no head-tail flip over a run: wherever the fish swims faster
    than half a body length per second the heading is within 60 deg of its motion."""
    df = run["tracks"]
    th = df.theta0.to_numpy()
    ok = (df.quality == "ok").to_numpy()
    step = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(th)))))
    assert step[ok[1:] & ok[:-1]].max() < 60.0
    assert np.degrees(np.abs(np.diff(th))).max() < 60.0  # unwrapped: no 2 pi wraps left
    k = 5  # the motion over 1/6 s
    x, y = df.x0.to_numpy(), df.y0.to_numpy()
    vx, vy = (x[k:] - x[:-k]) * 30.0 / k, (y[k:] - y[:-k]) * 30.0 / k
    mid_th = np.angle(np.exp(1j * th[:-k]) + np.exp(1j * th[k:]))
    speed = np.hypot(vx, vy)
    moving = (speed > 0.5 * BODY_M) & ok[:-k] & ok[k:]
    cos = (vx * np.cos(mid_th) + vy * np.sin(mid_th))[moving] / speed[moving]
    assert moving.sum() > 50 and cos.min() > 0.5
    # through the escape the unwrapped heading turns as the hand-checked headings do
    # (frame 0 to 87: -39 deg), not by an extra half or full turn
    def hand(i: int) -> float:
        (nu, nv), (mu, mv) = HAND_CHECKED[i]
        return math.atan2(-(nv - mv), nu - mu)

    turn = np.degrees(th[87] - th[0])
    assert abs(turn - np.degrees(hand(87) - hand(0))) < 15.0, turn


def test_estimation_runs_and_model_stages_need_a_robot(run, capsys):
    """Generic mode: estimation runs on the track; identification and validation stop
    with one line naming the sidecar and saying they need a robot description."""
    from pipeline.identification.cli import main as ident_main
    from pipeline.report.cli import main as report_main

    root = run["root"]
    assert run["estimation"] == 0
    states = pd.read_csv(root / "states" / "fast.csv", comment="#")
    assert len(states) > 500 and np.isfinite(states.x0).mean() > 0.95
    capsys.readouterr()
    side = root / "videos" / "fast.json"
    runs = {
        "identification": lambda: ident_main(["--states", str(root / "states"), "--videos",
                                              str(root / "videos"), "--out",
                                              str(root / "ident")]),
        "validation": lambda: report_main(["validate", "--states", str(root / "states"),
                                           "--videos", str(root / "videos"), "--params",
                                           str(root / "params.json"), "--out",
                                           str(root / "val")]),
    }  # fmt: skip
    for stage, call in runs.items():
        code = call()
        captured = capsys.readouterr()
        err = [ln for ln in captured.err.splitlines() if ln.strip()]
        assert code != 0, stage
        assert len(err) == 1 and err[0].startswith(f"error: {side}"), (stage, err)
        assert "need a robot description" in err[0], (stage, err)
        assert not (root / "ident").exists() and not (root / "val").exists()
