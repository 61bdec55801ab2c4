"""The frames' chain and template fits on a thread of their own
(:mod:`pipeline.vision._fit_worker`, ``decoder.fit_thread``) change when the fits are
computed, never the tracks."""

from __future__ import annotations

import threading

import numpy as np
import pandas as pd
import pytest

import pipeline.vision.tracker as tracker
from pipeline.vision._fit_worker import FitWorker
from pipeline.vision.options import VisionOptions


def test_tracks_are_the_same_with_and_without_the_fit_thread(quick_videos):
    """Every column -- the chain's joint angles and the template-refined poses included --
    is identical on the 3 s clips, and the ok frames have their chain."""
    for video in sorted(quick_videos.glob("*.mp4")):
        side = video.with_suffix(".json")
        a, b = (tracker.track_video(video, side, options=VisionOptions(
            decoder={"fit_thread": on})).tracks for on in (True, False))  # fmt: skip
        pd.testing.assert_frame_equal(a, b)
        ok = a.quality.eq("ok").to_numpy()
        assert ok.sum() > 30
        assert np.isfinite(a.loc[ok, ["phi1", "phi2", "phi3"]].to_numpy()).mean() > 0.9


def test_jobs_run_in_order_off_the_callers_thread():
    w = FitWorker()
    seen: list[tuple[int, str]] = []
    for i in range(200):
        w.submit(lambda k: seen.append((k, threading.current_thread().name)), i)
    w.drain()
    assert [k for k, _ in seen] == list(range(200))
    assert {name for _, name in seen} == {"vision-fits"}
    w.close()
    assert not any(t.name == "vision-fits" for t in threading.enumerate())


def test_disabled_worker_runs_jobs_inline():
    w = FitWorker(enabled=False)
    seen: list[str] = []
    w.submit(lambda: seen.append(threading.current_thread().name))
    assert seen == [threading.current_thread().name]


def test_a_failing_job_is_raised_to_the_caller_and_the_rest_skipped():
    w = FitWorker()
    seen: list[int] = []

    def boom() -> None:
        raise ValueError("bad fit")

    w.submit(seen.append, 1)
    w.submit(boom)
    w.submit(seen.append, 2)
    with pytest.raises(ValueError, match="bad fit"):
        w.drain()
    assert seen == [1]
    w.close()
