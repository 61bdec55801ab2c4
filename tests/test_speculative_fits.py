"""The glare recovery's fits made while tracking (:mod:`pipeline.vision._speculative`)
change when the fits are computed, never the tracks."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

import pipeline.vision.tracker as tracker
from pipeline.vision._speculative import (
    SpeculativeFits,
    calibration_start,
    candidate_start,
    own_start,
)
from pipeline.vision.options import VisionOptions
from pipeline.vision.template import HeadFit


def _pose(cx: float, cy: float, th: float) -> SimpleNamespace:
    return SimpleNamespace(cx=cx, cy=cy, ux=math.cos(th), uy=math.sin(th))


def test_tracks_are_the_same_with_and_without_fits_while_tracking(quick_videos, monkeypatch):
    """On the 3 s clips (the template and calibration lists shortened so that the fits
    can start within 90 frames, and the reader made to look behind after every frame:
    these small frames decode faster than they are tracked) the tracks and the
    recovery's figures are identical, and some fits made while tracking were taken."""
    import pipeline.vision.video as video_mod

    for reader in (video_mod.AvFrameStream, video_mod.FrameStream):
        monkeypatch.setattr(reader, "ready", lambda self: False)
    reused = 0
    for video in sorted(quick_videos.glob("*.mp4")):
        side = video.with_suffix(".json")
        runs = [tracker.track_video(video, side, options=VisionOptions(
            recovery={"template_frames": 14, "calib_frames": 10},
            decoder={"fits_while_tracking": on})) for on in (True, False)]  # fmt: skip
        a, b = (r.tracks for r in runs)
        pd.testing.assert_frame_equal(a, b)
        ga, gb = (r.summary["glare_recovery"] for r in runs)
        assert gb.get("fits_reused", 0) == 0 and gb.get("fits_while_tracking", 0) == 0
        for k in ("candidates", "recovered", "refined", "motion_gated"):
            assert ga.get(k) == gb.get(k)
        reused += ga.get("fits_reused", 0)
    assert reused > 0


def _fit(template, px, start) -> HeadFit:
    return HeadFit(*start, resid=0.1, std_m=1e-4, std_rad=1e-3, cover=0.9, n_px=50,
                   success=True)  # fmt: skip


class _Template:
    ready = True


def test_a_kept_fit_is_taken_only_for_the_same_pixels_and_start(monkeypatch):
    """Looked up by the pixels object and the exact start floats; the template counts
    only when built from the same measurements in the same order."""
    import pipeline.vision._speculative as spec_mod

    monkeypatch.setattr(spec_mod, "HeadTemplate", lambda mpp: SimpleNamespace(
        add=lambda *a: None, ready=True, build=lambda: None))  # fmt: skip
    px_a, px_b = object(), object()
    m = _pose(1.0, 2.0, 0.3)
    frames = [(0, _pose(1.0, 2.0, 0.3), lambda: px_a), (2, _pose(1.1, 2.0, 0.3), lambda: px_a)]
    spec = SpeculativeFits(0.004, _fit)
    spec.add(lambda: px_a, own_start(m))  # before start: held back, run after the build
    spec.start(frames, [(1, m, lambda: px_b)])
    while spec.pending:
        spec.run_one()
    assert spec.computed == 2
    assert spec.get(px_a, own_start(m)) is not None
    assert spec.get(px_b, calibration_start(m)) is not None
    assert spec.get(px_b, own_start(m)) is None  # another start
    assert spec.get(object(), own_start(m)) is None  # other pixels
    nudged = (m.cx + 1e-12, *own_start(m)[1:])
    assert spec.get(px_a, nudged) is None
    assert spec.reused == 2
    assert spec.matches([(s, fm) for s, fm, _ in frames])
    assert not spec.matches([(s, fm) for s, fm, _ in frames[:1]])
    assert not spec.matches([(0, _pose(1.0, 2.0, 0.3)), (2, frames[1][1])])  # a re-measure


def test_predictions_wait_for_the_frames_after_the_candidate():
    """A candidate's predicted start is formed once ``horizon`` frames have followed it,
    from the clear frames around it, with the measured heading's sign."""
    calls = []

    def predict(trusted, keys, i):
        calls.append((i, sorted(trusted)))
        b, a = max(k for k in keys if k < i), min(k for k in keys if k > i)
        w = (i - b) / (a - b)
        p, q = trusted[b], trusted[a]
        return tuple(p[k] + w * (q[k] - p[k]) for k in range(3))

    spec = SpeculativeFits(0.004, _fit, predict=predict, horizon=3)
    spec.start([], [])
    for j in (1, 2, 3):
        spec.trusted(j, _pose(0.01 * j, 0.0, 0.0))
    cand = _pose(0.04, 0.001, math.pi)  # measured tail-first: the sign is kept
    cand.fit_px = lambda: None
    spec.candidate(4, cand)
    spec.advance(5)
    assert not calls
    spec.trusted(5, _pose(0.05, 0.0, 0.0))
    spec.advance(7)
    assert calls == [(4, [1, 2, 3, 5])]
    start = spec._jobs[-1][1]
    assert start == candidate_start((0.04, 0.0, 0.0), cand)
    assert start[2] == pytest.approx(-1.0) and np.isclose(start[0], 0.04)
    # its own pose comes later: the recovery needs that fit only when the predicted
    # one lands elsewhere
    assert [st for _, st in spec._later] == [own_start(cand)]
