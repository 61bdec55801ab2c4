"""Head-template fits done while the tracker waits for the decoder, reused after it.

Why: the glare recovery (:func:`pipeline.vision.recovery.recover_glare`) fits the head
template to a few hundred frames once the whole video is tracked, while during tracking
the tracker's thread waits for the decoder (the measurements:
``docs/decisions/vision-fits-while-tracking.md``).  The inputs of most of those fits are
known long before the end:

* the template: the first ``recovery.template_frames`` clear even frames (and
  ``recovery.calib_frames`` clear odd frames calibrate the fit), fixed once both lists
  are full;
* a candidate frame's pixels and the starts of its first-pass fits: its own measured
  pose, and its motion prediction from the clear frames within ``max_gap`` of it
  (known once those frames are tracked).

So the template's build, the calibration fits and the candidates' first-pass fits are
run one at a time when no decoded frame is waiting, and kept with the exact inputs they
used.  The recovery takes a kept fit only when its inputs are the same objects and the same start:
a template built from exactly the frames it would use (the trial's flags may drop one,
then nothing is reused) and a start equal to the float.  The results are
therefore those of the recovery computing every fit itself (tested); only when they are
computed changes.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from pipeline.vision.template import FitPixels, HeadFit, HeadTemplate

Start = tuple[float, float, float, float]


def calibration_start(m: Any) -> Start:
    """Start of a clean frame's calibration fit: 4 mm ahead of and 1 deg off its
    measured pose (``m`` has ``cx, cy, ux, uy``)."""
    c1, s1 = math.cos(0.0175), math.sin(0.0175)
    return (m.cx + 0.004 * m.ux, m.cy + 0.004 * m.uy,
            m.ux * c1 - m.uy * s1, m.ux * s1 + m.uy * c1)  # fmt: skip


def candidate_start(pose: tuple[float, float, float], m: Any) -> Start:
    """Start (cx, cy, ux, uy) of a candidate frame's fit from a pose (cx, cy, theta):
    the heading's sign is the measured one's (``m``), which continuity carried."""
    th = pose[2] + (math.pi if math.cos(pose[2] - math.atan2(m.uy, m.ux)) < 0 else 0.0)
    return (pose[0], pose[1], math.cos(th), math.sin(th))


def own_start(m: Any) -> Start:
    """Start of a candidate frame's fit from its own measured pose."""
    return candidate_start((m.cx, m.cy, math.atan2(m.uy, m.ux)), m)


class SpeculativeFits:
    """Fits queued during tracking, run in idle moments, looked up by the recovery.

    Parameters
    ----------
    mpp
        metres per work pixel (the template's grid).
    fit
        ``fit(template, pixels, start) -> HeadFit``: the recovery's own fit (the
        censored fit with its options), so a kept fit is the one it would compute.
    predict : keyword-only
        ``predict(trusted, keys, i) -> (cx, cy, theta) | None``: the recovery's motion
        prediction of frame ``i`` from trusted poses (``keys`` their sorted frames),
        looking at most ``horizon`` frames either side.
    horizon : keyword-only
        frames after a candidate before its prediction is formed.
    enabled : keyword-only
        False: nothing is queued or kept (the recovery computes every fit itself).
    """

    def __init__(self, mpp: float, fit: Callable[[HeadTemplate, FitPixels, Start], HeadFit],
                 *, predict: Callable[..., tuple[float, float, float] | None] | None = None,
                 horizon: int = 0, enabled: bool = True) -> None:  # fmt: skip
        self.enabled = bool(enabled)
        self.mpp = mpp
        self._fit = fit
        self._predict = predict
        self.horizon = int(horizon)
        # clear frames' poses (the recovery's first-pass trusted poses when the trial's
        # flags agree with the running ones), and candidates awaiting their neighbours
        self._trusted: dict[int, tuple[float, float, float]] = {}
        self._waiting: collections.deque = collections.deque()
        self.template: HeadTemplate | None = None
        self._frames: list[tuple[int, Any]] = []  # (slot, measurement) the template used
        self._jobs: collections.deque = collections.deque()
        self._later: collections.deque = collections.deque()
        self._fits: dict[tuple[int, Start], tuple[FitPixels, HeadFit]] = {}
        self._started = False
        self._early: list[tuple[Callable[[], FitPixels], Start, bool]] = []
        self._hits: set[tuple[int, Start]] = set()
        self.computed = 0

    @property
    def started(self) -> bool:
        """:meth:`start` was called (the template may not be built yet)."""
        return self._started

    def start(self, template_frames: Sequence[tuple[int, Any, Callable[[], FitPixels]]],
              calib: Sequence[tuple[int, Any, Callable[[], FitPixels]]]) -> None:  # fmt: skip
        """Queue the template's build from ``template_frames`` (slot, measurement, pixels
        thunk) -- as the recovery builds it -- then the calibration fits of ``calib``."""
        if not self.enabled:
            return
        frames = list(template_frames)
        self._frames = [(int(s), m) for s, m, _ in frames]
        self._started = True
        self._jobs.append((self._build, frames))
        for _slot, m, px in calib:
            self._jobs.append((px, calibration_start(m)))
        for px, st, later in self._early:
            (self._later if later else self._jobs).append((px, st))
        self._early = []

    def _build(self, frames: list[tuple[int, Any, Callable[[], FitPixels]]]) -> None:
        template = HeadTemplate(self.mpp)
        for _slot, m, px in frames:
            template.add(px(), m.cx, m.cy, m.ux, m.uy)
        if template.ready:
            template.build()
            self.template = template
        else:  # too few frames: the recovery does without a template too
            self.clear()

    def add(self, px: Callable[[], FitPixels], start: Start, *, later: bool = False) -> None:
        """Queue one fit (held back until :meth:`start` has queued the template);
        ``later``: only once every other queued fit is done."""
        if not self._started:
            self._early.append((px, start, later))
        else:
            (self._later if later else self._jobs).append((px, start))

    def trusted(self, slot: int, m: Any) -> None:
        """A frame in clear view was measured (pose ``m``)."""
        if self.enabled:
            self._trusted[int(slot)] = (m.cx, m.cy, math.atan2(m.uy, m.ux))

    def candidate(self, slot: int, m: Any) -> None:
        """A frame whose pixels ``m.fit_px`` the recovery may fit, once the frames
        around it are tracked: from its motion prediction first and its own pose
        later (the recovery starts from the prediction, and from the frame's own pose
        only when that fit lands elsewhere), or from its own pose when nothing predicts
        it."""
        if not self.enabled:
            return
        if self._predict is None:
            self.add(m.fit_px, own_start(m))
        else:
            self._waiting.append((int(slot), m))

    def advance(self, slot: int) -> None:
        """Frames up to ``slot`` are tracked: queue the predictions now formed."""
        h = self.horizon
        while self._waiting and self._waiting[0][0] + h <= slot:
            i, m = self._waiting.popleft()
            if m.fit_px is None:  # its pixels already handed to the recovery
                continue
            near = {j: p for j, p in self._trusted.items() if abs(j - i) <= h}
            keys = np.array(sorted(near), dtype=int)
            pred = self._predict(near, keys, i) if keys.size else None
            if pred is None:
                self.add(m.fit_px, own_start(m))
            else:
                self.add(m.fit_px, candidate_start(pred, m))
                self.add(m.fit_px, own_start(m), later=True)
        for j in [j for j in self._trusted if j < slot - 3 * h]:
            del self._trusted[j]

    @property
    def pending(self) -> bool:
        return bool(self._jobs or self._later)

    def run_one(self) -> None:
        """Do the oldest queued job (the template's build, or one fit)."""
        px_fn, start = (self._jobs or self._later).popleft()
        if px_fn == self._build:
            self._build(start)
            return
        px = px_fn()
        k = (id(px), start)
        if k not in self._fits:
            self._fits[k] = (px, self._fit(self.template, px, start))
            self.computed += 1

    def matches(self, template_frames: Sequence[tuple[int, Any]]) -> bool:
        """Whether the template the recovery would build, from ``template_frames``
        (slot, measurement), is this one."""
        return (self.template is not None and len(template_frames) == len(self._frames)
                and all(int(s) == s0 and m is m0 for (s, m), (s0, m0)
                        in zip(template_frames, self._frames, strict=True)))  # fmt: skip

    def get(self, px: FitPixels, start: Start) -> HeadFit | None:
        """The kept fit of exactly these pixels from exactly this start, or None."""
        k = (id(px), start)
        hit = self._fits.get(k)
        if hit is None or hit[0] is not px:
            return None
        self._hits.add(k)  # (a set: looked up from two threads)
        return hit[1]

    @property
    def reused(self) -> int:
        """Kept fits the recovery took."""
        return len(self._hits)

    def clear(self) -> None:
        """Drop the queue and the kept fits (the recovery is done with them)."""
        self._jobs.clear()
        self._later.clear()
        self._fits.clear()
        self._waiting.clear()
        self._trusted.clear()
        self._early = []
        self._frames = []
        self._started = False
