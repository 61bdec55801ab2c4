"""A floor line across the fish in the first frames (pipeline.vision.tracker).

A dark floor line (grout, a painted grid) under a dark robot leaves a gap where the fish
does not stand out, and the silhouette falls apart in two.  The pose stage joins such
pieces when they are too small for the fish -- which needs a reference area.  The
running reference is made from the first five tracked frames; before this fix those
frames had none, measured the piece nearest the prediction (the front half, tracked
tail-first), and that piece's area became the reference that kept the pieces apart
(seed-2 virtual tank, JN3_w22_xi10: 34 frames).  The tracker now uses the fish's area
seen in the background samples until the running reference exists.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from test_vision import Clip, _errors

from pipeline.camera import CameraModel
from pipeline.contract import Sidecar
from pipeline.vision import track_video


@pytest.fixture(scope="module")
def clip() -> Clip:
    return Clip("dark_on_light", seed=3, seconds=3.0)


def with_floor_line(clip: Clip, behind_m: float, width_px: int) -> list[np.ndarray]:
    """The clip's frames with a dark floor line across the fish's body at frame 0.

    The line is painted on the floor only (where the frame equals the same frame
    rendered without the fish), as a line under the robot would be seen.
    """
    cam = CameraModel.from_sidecar(Sidecar.model_validate(clip.sidecar))
    tr = clip.truth
    h = float(tr.theta0[0])
    u, n = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
    mid = np.array([tr.x0[0], tr.y0[0]]) - behind_m * u
    a, b = (tuple(int(v) for v in cam.world_to_pixel(mid + s * n).round()) for s in (-0.4, 0.4))
    out = []
    for i, frame in enumerate(clip.frames):
        fish = np.abs(frame.astype(int) - clip.render(i, fish=False).astype(int)).max(axis=2) > 12
        lined = cv2.line(frame.copy(), a, b, (60, 60, 60), width_px, cv2.LINE_8)
        out.append(np.where(fish[..., None], frame, lined))
    return out


def test_a_fish_cut_in_two_by_a_floor_line_is_joined_from_the_first_frame(tmp_path, clip):
    # 2 px (16 mm) 5 cm behind the head's centre of mass: wider than the closing bridges
    frames = with_floor_line(clip, 0.05, 2)
    video = clip.write(tmp_path, "line", frames=frames)
    res = track_video(video, tmp_path / "line.json")
    tk = res.tracks
    e = _errors(tk, clip.truth)
    first = slice(0, 10)
    # the whole fish, head first: without the fallback frames 0-5 measured the front
    # piece (half the area), tail-first and ~0.1 m off
    assert (tk.quality[first] == "ok").all(), tk.quality[first].tolist()
    assert e["pos"][first].max() < 0.004, e["pos"][first]
    assert e["head"][first].max() < 2.0, e["head"][first]
    assert (tk.area_px[first] > 0.9 * np.median(tk.area_px)).all()
    assert e["ok"].all()
