"""A saturated hotspot that cuts the robot in two (:func:`pipeline.vision.refind.relook_flagged`).

The robot swims through a static hotspot smaller than itself.  Once its head has come
out on the far side, the silhouette is two pieces; going forwards the tracker keeps the
rear one, whose front it takes for the head.  After tracking, the flagged run is measured
again backwards from the ok frame after it, taking the piece that holds the head, and the
head-template fit (started where the piece's front puts the head) recovers those frames.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_vision import Clip, _errors, _hotspot

from pipeline.vision import VisionOptions, track_video

#: metres per pixel of the clips (640 px over the 5 m tank)
MPP = 5.0 / 640


@pytest.fixture(scope="module")
def crossing(tmp_path_factory):
    """A coloured robot on the blue floor swimming through a hotspot (radius 6 cm
    saturated, fading out by 10 cm) on its path: the clip, its video and the frames
    whose head is out beyond the hotspot while the hotspot still cuts the body."""
    clip = Clip("colour_on_blue", seed=6, start=(1.2, 2.4), heading_deg=-12.0)
    tr = clip.truth
    k = int(0.3 * len(tr))
    u = np.c_[np.cos(tr.theta0), np.sin(tr.theta0)]
    centre_w = np.array([tr.x0[k], tr.y0[k]]) + 0.10 * u[k]
    centre = clip.camera.project_xy(centre_w)
    frames = [_hotspot(f, centre, 0.06 / MPP, 0.10 / MPP) for f in clip.frames]
    folder = tmp_path_factory.mktemp("relook")
    video = clip.write(folder, "crossing", frames=frames)
    # along the body from the nose (0.19 m ahead of the head CM) back to the fin's root
    nose = np.c_[tr.x0, tr.y0] + 0.19 * u
    rel = centre_w - nose
    behind = -(rel * u).sum(axis=1)  # how far behind the nose the hotspot's centre is
    lateral = np.abs(rel[:, 0] * u[:, 1] - rel[:, 1] * u[:, 0])
    # the nose 10 cm clear of the hotspot's fading edge, which still cuts the body
    cut = (behind > 0.20) & (behind < 0.40) & (lateral < 0.02)
    return clip, video, cut


def test_head_beyond_the_hotspot_is_recovered(crossing):
    clip, video, cut = crossing
    res = track_video(video, video.with_suffix(".json"))
    tk = res.tracks
    e = _errors(tk, clip.truth)
    q = tk.quality.to_numpy()[: len(cut)]
    assert cut.sum() >= 10
    assert res.summary["relooked"] > 0
    # the frames whose head is in view beyond the hotspot: tracked, and right
    assert (q[cut] == "ok").mean() >= 0.75, (q[cut] == "ok").mean()
    ok = e["ok"]
    good = cut & ok[: len(cut)]
    assert np.nanmax(e["pos"][: len(cut)][good]) < 0.008  # (a pixel is 7.8 mm)
    assert np.nanmax(e["head"][: len(cut)][good]) < 2.0
    # and every ok frame of the clip is the robot to within ~a pixel and a half
    assert np.nanmax(e["pos"][ok]) < 0.012, np.nanmax(e["pos"][ok])


def test_without_the_relook_those_frames_stay_flagged(crossing):
    """The same clip with the relook off: the frames cut by the hotspot are flagged (the
    tracker held the rear piece), so the recovery above is the relook's."""
    clip, video, cut = crossing
    opts = VisionOptions.from_dict({"recovery": {"refind": {"relook_max_s": 0.0}}})
    res = track_video(video, video.with_suffix(".json"), options=opts)
    q = res.tracks.quality.to_numpy()[: len(cut)]
    assert res.summary["relooked"] == 0
    assert (q[cut] == "ok").mean() < 0.5


def test_fit_starts_place_a_short_piece_by_its_front():
    """A candidate whose blob front lies further than a fit may slide from where the
    trial's head puts it also starts where its front puts the head (moved along its own
    axis by the difference); one within that reach starts from its own pose only."""
    from types import SimpleNamespace

    from pipeline.vision.gates import Pose
    from pipeline.vision.recovery import MAX_SLIDE_M, fit_starts

    u = np.array([np.cos(0.4), np.sin(0.4)])
    piece = SimpleNamespace(cx=1.0, cy=2.0, ux=u[0], uy=u[1], front_m=0.06)
    pred = Pose(0.99, 1.99, 0.41)
    starts = fit_starts(piece, pred, front_ref=0.15)
    assert starts[0] == pred and starts[1] == Pose(1.0, 2.0, 0.4)
    assert len(starts) == 3
    moved = np.array(starts[2][:2]) - np.array([1.0, 2.0])
    np.testing.assert_allclose(moved, -0.09 * u, atol=1e-12)  # back by 9 cm, along u
    assert starts[2][2] == 0.4
    near = SimpleNamespace(cx=1.0, cy=2.0, ux=u[0], uy=u[1],
                           front_m=0.15 - 0.5 * MAX_SLIDE_M)  # fmt: skip
    assert fit_starts(near, None, front_ref=0.15) == [Pose(1.0, 2.0, 0.4)]
    nan_front = SimpleNamespace(cx=1.0, cy=2.0, ux=u[0], uy=u[1], front_m=float("nan"))
    assert len(fit_starts(nan_front, None, front_ref=0.15)) == 1
