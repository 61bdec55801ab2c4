"""The PyAV reader (frames kept 4:2:0, converted per crop) against OpenCV's reader, and
the second decoder that takes the background samples.

Videos are written here with PyAV so that the group-of-pictures length (how often a
keyframe comes) is known: OpenCV's writer fixes it at 12 frames.
"""

from __future__ import annotations

import json
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from pipeline.io import PipelineError
from pipeline.vision import VisionOptions, track_video
from pipeline.vision.sampler import WindowSampler
from pipeline.vision.video import (
    AvFrameStream,
    FrameStream,
    ProcFrameStream,
    YuvFrame,
    open_stream,
)

W, H, FPS = 320, 240, 30


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """A textured floor with a dark ellipse moving across: colour, edges and motion."""
    rng = np.random.default_rng(seed)
    floor = cv2.GaussianBlur(rng.integers(60, 200, (H, W, 3), dtype=np.uint8), (0, 0), 3)
    out = []
    for i in range(n):
        f = floor.copy()
        cv2.ellipse(f, (40 + 3 * i, 120), (30, 8), 5.0, 0, 360, (40, 50, 30), -1)
        cv2.circle(f, (200, 60), 10, (255, 255, 255), -1)  # a saturated glint
        out.append(f)
    return out


def _write(path: Path, frames: list[np.ndarray], *, gop: int, fps: int = FPS,
           codec: str = "mpeg4") -> Path:  # fmt: skip
    with av.open(str(path), "w") as c:
        st = c.add_stream(codec, rate=fps)
        st.width, st.height, st.pix_fmt = W, H, "yuv420p"
        if codec == "libx264":  # a camera's H.264: B-frames, frames decoded out of order
            st.options = {"x264-params": f"keyint={gop}:min-keyint={gop}:bframes=2:scenecut=0"}
        else:
            st.codec_context.gop_size = gop
            st.bit_rate = 4_000_000
        for f in frames:
            for p in st.encode(av.VideoFrame.from_ndarray(f, format="bgr24")):
                c.mux(p)
        for p in st.encode():
            c.mux(p)
    return path


@pytest.fixture(scope="module", params=["mpeg4", "libx264"])
def video(tmp_path_factory, request) -> Path:
    return _write(tmp_path_factory.mktemp("dec") / "v.mp4", _frames(60), gop=10,
                  codec=request.param)  # fmt: skip


def test_crop_equals_the_same_region_of_the_whole_frame(video):
    """Crops at odd and even edges, at the borders and empty: exactly the whole-frame
    conversion there, C-contiguous (numba kernels take them)."""
    stream = AvFrameStream(video)
    slot, frame = next(iter(stream))
    stream.close()
    assert isinstance(frame, YuvFrame) and frame.shape == (H, W, 3)
    full = frame.full()
    rng = np.random.default_rng(1)
    boxes = [(0, H, 0, W), (1, 2, 1, 2), (0, 7, 3, 11), (H - 3, H, W - 5, W)]
    boxes += [tuple(sorted(rng.integers(0, H, 2))) + tuple(sorted(rng.integers(0, W, 2)))
              for _ in range(40)]  # fmt: skip
    for y0, y1, x0, x1 in boxes:
        crop = frame[y0:y1, x0:x1]
        assert crop.shape == (y1 - y0, x1 - x0, 3)
        assert crop.flags.c_contiguous
        np.testing.assert_array_equal(crop, full[y0:y1, x0:x1])


def test_pyav_reader_matches_opencv(video):
    """Same frame count, slots, frame rate and header; pixels within the two YUV->BGR
    conversions' rounding (FFmpeg's swscale vs OpenCV's cvtColor: a few DN)."""
    a, b = AvFrameStream(video), FrameStream(video)
    assert (a.width, a.height) == (b.width, b.height) == (W, H)
    assert a.container_fps == pytest.approx(b.container_fps)
    assert a.header_frames == b.header_frames == 60
    pairs = list(zip(a, b, strict=True))
    assert [s for (s, _), _ in pairs] == [s for _, (s, _) in pairs] == list(range(60))
    diffs = [np.abs(fa.full().astype(int) - fb.astype(int)) for (_, fa), (_, fb) in pairs]
    assert max(d.max() for d in diffs) <= 4
    assert np.mean([d.mean() for d in diffs]) < 1.5
    assert a.n_decoded == a.n_slots == 60 and not a.truncated and not a.problems


def test_process_reader_gives_the_threaded_readers_frames(video):
    """The decoder process hands out exactly the thread reader's frames and slots through
    its shared ring; a ring frame made to last (:meth:`own`) is a copy and frees its
    slot; the ring and the process are gone after :meth:`close`."""
    a, b = AvFrameStream(video), open_stream(video, process=True, queue_size=4)
    assert isinstance(b, ProcFrameStream) and b.ring == 4 + 32
    kept = []
    for (sa, fa), (sb, fb) in zip(a, b, strict=True):
        assert sa == sb
        np.testing.assert_array_equal(fa.i420(), fb.i420())
        kept.append((sb, b.own(fb)))  # all 60 kept: more than the ring holds
    assert len(kept) == 60 and b.n_decoded == b.n_slots == 60 and not b.problems
    seq = [f for _, f in AvFrameStream(video)]
    for s, f in kept:
        np.testing.assert_array_equal(f.i420(), seq[s].i420())
    name = b._shm.name
    b.close()
    from multiprocessing import shared_memory

    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=name)


def test_thread_reader_frames_stay_intact_while_held(video):
    """The thread reader hands out the decoder's own planes, without a copy: frames held
    while the decoder goes on (all 60 here, as the learning buffer holds its seconds)
    keep their pixels, equal to the process reader's copies, and are read-only."""
    held = list(AvFrameStream(video, queue_size=2))
    copies = open_stream(video, process=True, queue_size=4)
    ref = [(s, copies.own(f)) for s, f in copies]
    copies.close()
    assert [s for s, _ in held] == [s for s, _ in ref] == list(range(60))
    for (_, a), (_, b) in zip(held, ref, strict=True):
        np.testing.assert_array_equal(a.i420(), b.i420())
        np.testing.assert_array_equal(a[3:41, 5:60], b[3:41, 5:60])
    with pytest.raises(ValueError):
        held[0][1].planes[0][0, 0] = 1


def test_sampler_takes_the_buffers_samples(video):
    """The samples are the frames a buffer of the window would give at
    ``linspace(0, frames - 1, n)`` (first and last frame included), decoded in sequence;
    a window longer than the video spreads them over the frames it has."""
    seq = [f for _, f in AvFrameStream(video)]
    sampler = WindowSampler(video, n=5)
    first, ended = sampler.take(30)
    assert not ended and sampler.decoded == 30
    assert [s for s, _ in first] == [0, 7, 14, 22, 29]
    for s, f in first:
        np.testing.assert_array_equal(f.i420(), seq[s].i420())
    more, ended = sampler.take(90)  # beyond the end (60 frames)
    assert ended and sampler.decoded == 60
    assert [s for s, _ in more] == [0, 15, 30, 44, 59]
    for s, f in more:
        np.testing.assert_array_equal(f.i420(), seq[s].i420())


@pytest.mark.parametrize("codec", ["mpeg4", "libx264"])
def test_sampler_seeks_to_keyframes_when_cheaper(tmp_path, codec):
    """With a keyframe every 10 frames, 15 samples of a 240-frame window are decoded from
    the keyframe before each (no more than 60 % of the window decoded) and are exactly
    the frames of sequential decoding, B-frames (H.264) included."""
    video = _write(tmp_path / "long.mp4", _frames(300), gop=10, codec=codec)
    seeking = WindowSampler(video, n=15)
    got, ended = seeking.take(240)
    assert seeking.seeks == 1 and not ended and seeking.decoded == 240
    plain = WindowSampler(video, n=15, seek=False)
    ref, _ = plain.take(240)
    assert plain.seeks == 0
    assert [s for s, _ in got] == [s for s, _ in ref] == list(
        np.unique(np.linspace(0, 239, 15).round().astype(int)))  # fmt: skip
    for (_, a), (_, b) in zip(got, ref, strict=True):
        np.testing.assert_array_equal(a.i420(), b.i420())
    # beyond the end of the video: decoded in sequence, spread over what there is
    short, ended = WindowSampler(video, n=15).take(400)
    assert ended and short[-1][0] == 299


def test_errors_one_line(tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 100)
    with pytest.raises(PipelineError, match="junk.mp4: cannot open as a video"):
        AvFrameStream(junk)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(PipelineError, match="empty"):
        AvFrameStream(empty)
    with pytest.raises(ValueError, match="decoder"):
        open_stream(junk, decoder="gstreamer")


def test_frames_dropped_inside_the_file_are_lost_slots(tmp_path):
    """Packets missing from the middle (presentation times jump): the slots after the gap
    keep t = index / fps and the gap is reported."""
    frames = _frames(40)
    src = _write(tmp_path / "src.mp4", frames, gop=1)
    cut = tmp_path / "cut.mp4"
    with av.open(str(src)) as ic, av.open(str(cut), "w") as oc:
        ist = ic.streams.video[0]
        ost = oc.add_stream_from_template(ist)
        for k, p in enumerate(ic.demux(ist)):
            if p.size == 0 or 15 <= k < 20:
                continue
            p.stream = ost
            oc.mux(p)
    for s in (AvFrameStream(cut), open_stream(cut, process=True)):
        slots = []
        for slot, f in s:
            slots.append(slot)
            s.release(f)
        assert slots == list(range(15)) + list(range(20, 40)), type(s)
        assert any("frames 15-19 missing" in p for p in s.problems), type(s)
        s.close()


def test_learning_from_the_sampler_and_from_the_buffer(tmp_path):
    """The same clip learnt from the second decoder's samples (PyAV reader) and from the
    buffer of decoded frames (OpenCV reader): both track the fish as well, on an H.264
    camera-like video (B-frames, a keyframe per second) and on MPEG-4."""
    from test_vision import Clip, _errors, _rms

    clip = Clip("dark_on_light", seed=3)
    results = {}
    for codec in ("mpeg4", "libx264"):
        folder = tmp_path / codec
        folder.mkdir()
        video = folder / "x.mp4"
        h, w = clip.frames[0].shape[:2]
        with av.open(str(video), "w") as c:
            st = c.add_stream(codec, rate=int(FPS))
            st.width, st.height, st.pix_fmt = w, h, "yuv420p"
            if codec == "libx264":
                st.options = {"x264-params": "keyint=30:bframes=2:crf=18"}
            else:
                st.bit_rate = 8_000_000
            for f in clip.frames:
                for p in st.encode(av.VideoFrame.from_ndarray(f, format="bgr24")):
                    c.mux(p)
            for p in st.encode():
                c.mux(p)
        (folder / "x.json").write_text(json.dumps(dict(clip.sidecar, trial_id="x")))
        for decoder in ("pyav", "opencv"):
            # the process reader with its ring smaller than the buffer the OpenCV path
            # holds: the learning must not wait for slots
            res = track_video(video, folder / "x.json",
                              options=VisionOptions(decoder={"decoder": decoder,
                                                                    "reader_queue_mb": 1.0}))
            err = _errors(res.to_pandas(), clip.truth)
            results[codec, decoder] = (res.summary["learn_source"], err["ok"].mean(),
                                       _rms(err["pos"][err["ok"]]))  # fmt: skip
    for (codec, decoder), (source, ok_frac, pos_rms) in results.items():
        assert source == ("sampler" if decoder == "pyav" else "buffer"), (codec, decoder)
        assert ok_frac > 0.95 and pos_rms < 0.004, (codec, decoder, ok_frac, pos_rms)
    for codec in ("mpeg4", "libx264"):
        a, b = results[codec, "pyav"][2], results[codec, "opencv"][2]
        assert abs(a - b) < 0.25 * b, (codec, a, b)
