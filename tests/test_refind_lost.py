"""Lost frames searched again after tracking (:func:`pipeline.vision.refind.refind_lost`).

The per-frame tracker can lose a frame in which the fish is plainly visible (on the
virtual tank: the blob kept touching the edge of its region of interest).  After
tracking, such a frame between tracked neighbours is searched again; what is found there
must come from the frame's own pixels and pass the head-template recovery, and a frame
without the fish must stay lost.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_vision import Clip, _errors

from pipeline.vision import track_video
from pipeline.vision.follow import Follower


@pytest.fixture(scope="module")
def clip() -> Clip:
    return Clip("dark_on_light", seed=3, seconds=3.0)


def test_dropped_frame_is_found_again(tmp_path, clip, monkeypatch):
    video = clip.write(tmp_path, "drop")
    orig = Follower.track_frame

    def dropping(self, slot, raw):
        return None if slot == 50 else orig(self, slot, raw)

    monkeypatch.setattr(Follower, "track_frame", dropping)
    res = track_video(video, tmp_path / "drop.json")
    tk = res.tracks
    assert res.summary["refound_lost"] == [50]
    # recovered by its own template fit (flagged until then), within a pixel (8.7 mm)
    assert tk.quality[50] == "ok" and tk.pose_fit[50] == 1
    e = _errors(tk, clip.truth)
    assert e["pos"][50] < 0.004, e["pos"][50]
    assert e["head"][50] < 1.0
    assert res.summary["lost"] == 0


def test_frame_without_fish_stays_lost(tmp_path, clip):
    frames = [clip.render(i, fish=False) if i == 50 else f for i, f in enumerate(clip.frames)]
    video = clip.write(tmp_path, "blank", frames=frames)
    res = track_video(video, tmp_path / "blank.json")
    tk = res.tracks
    assert tk.quality[50] == "lost"
    assert tk.loc[50, ["x0", "y0", "theta0"]].isna().all()
    assert res.summary["refound_lost"] == []
    assert np.all(tk.quality.drop(index=50).isin(["ok"]))
