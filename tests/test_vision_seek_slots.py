"""Frames wanted again after tracking (:mod:`pipeline.vision._seek_slots`,
``follow.decoded_slots``): decoded from the keyframe before them, they are the frames the
tracker saw."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.vision._seek_slots import seeking_slots
from pipeline.vision.follow import decoded_slots
from pipeline.vision.options import VisionOptions
from pipeline.vision.scene import full_image
from pipeline.vision.video import open_stream, pyav_available

pytestmark = pytest.mark.skipif(not pyav_available(), reason="needs PyAV")


def _sequential(video, slots):
    out = {}
    stream = open_stream(video, max_frames=max(slots) + 1)
    try:
        for slot, raw in stream:
            if int(slot) in slots:
                out[int(slot)] = full_image(raw).copy()
    finally:
        stream.close()
    return out


def test_seeked_frames_are_the_sequential_ones(quick_videos):
    video = sorted(quick_videos.glob("*.mp4"))[0]
    slots = [50, 51, 52, 60, 75, 76, 80]
    seeking = seeking_slots(video, slots)
    assert seeking is not None  # late frames: seeking saves most of the decoding
    got = {s: full_image(f).copy() for s, f in seeking}
    assert sorted(got) == slots
    want = _sequential(video, set(slots))
    for s in slots:
        np.testing.assert_array_equal(got[s], want[s])


def test_early_frames_are_decoded_in_sequence(quick_videos):
    """Where seeking would not save 40 % of the frames there is no plan."""
    video = sorted(quick_videos.glob("*.mp4"))[0]
    assert seeking_slots(video, [0, 3, 5]) is None


@pytest.mark.parametrize("decoder", ["pyav", "opencv"])
def test_decoded_slots_yields_the_wanted_frames_in_order(quick_videos, decoder):
    video = sorted(quick_videos.glob("*.mp4"))[1]
    slots = {12, 40, 41, 70, 80}
    opts = VisionOptions(decoder={"decoder": decoder})
    got = [(s, full_image(f).copy()) for s, f in decoded_slots(video, slots, opts)]
    assert [s for s, _ in got] == sorted(slots)
    if decoder == "pyav":
        want = _sequential(video, slots)
        for s, f in got:
            np.testing.assert_array_equal(f, want[s])


def test_decoded_slots_goes_on_in_sequence_where_seeking_stops(quick_videos, monkeypatch):
    """A frame the seeking decoder cannot place ends it; the frames after the last one
    it gave come from the sequential reader, each once."""
    import pipeline.vision.follow as follow

    video = sorted(quick_videos.glob("*.mp4"))[2]
    slots = {30, 31, 55, 70, 80}

    def stops_early(path, wanted):
        for k, item in enumerate(seeking_slots(path, wanted)):
            if k == 2:
                return
            yield item

    monkeypatch.setattr(follow, "seeking_slots", stops_early)
    got = [(s, full_image(f).copy()) for s, f in decoded_slots(video, slots, VisionOptions())]
    assert [s for s, _ in got] == sorted(slots)
    want = _sequential(video, slots)
    for s, f in got:
        np.testing.assert_array_equal(f, want[s])
