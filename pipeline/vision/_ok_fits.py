"""Head-template fits of the ok frames in clear view, made as the frames arrive.

Why: the head window is the mass in front of a cut placed relative to its own centroid,
so any change of the mask that is not a rigid translation -- the video codec moving the
decoded chroma edges of a colour robot's head in step with the tail beat -- moves it by
~1.7-2 times its direct effect; a rigid least-squares fit of the trial's head template
weighs each edge pixel by its gradient and does not amplify it
(``docs/decisions/vision-gait-locked-source.md``).  With ``recovery.refine_every_ok`` the
recovery (:mod:`pipeline.vision.recovery`) therefore gives every ok frame whose fit is
well-determined the fitted pose, not only the frames touched by glare.

The fits of those frames are made here while tracking, so that no frame's pixels are
held to the end of the video: once the template's frames are all collected
(``recovery.template_frames`` clear even frames) the template is built, the frames that
waited for it are fitted, and every later clear frame is fitted as it arrives and its
pixels dropped.  At most :data:`MAX_WAITING` frames wait (the oldest beyond that keep
their window pose), so the memory does not grow with the video's length.  Each fit
starts from the frame's own measured pose; the recovery judges it at the end with the
trial's calibrated limits.  The template is built exactly as the recovery builds it
from the same frames, so whether the recovery's own fits run while tracking
(``decoder.fits_while_tracking``) does not change the tracks.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence
from typing import Any

from pipeline.vision._speculative import own_start
from pipeline.vision.options import RecoveryOptions
from pipeline.vision.template import FitPixels, HeadFit, HeadTemplate

#: frames whose pixels may wait for the template (~70-130 kB each): about 10 s at 30 fps
MAX_WAITING = 300


def censored_fit(rec: RecoveryOptions) -> Callable[[HeadTemplate, FitPixels, tuple], HeadFit]:
    """The recovery's template fit with the options' censoring."""

    def fit(template: HeadTemplate, px: FitPixels, start: tuple) -> HeadFit:
        return template.fit_censored(px, start, outlier=rec.fit.censor_outlier,
                                     rim_px=rec.fit.censor_rim_px)  # fmt: skip

    return fit


class OkFits:
    """The ok frames' template fits, made while tracking (module docstring).

    Parameters
    ----------
    mpp
        metres per work pixel (the template's grid).
    fit
        ``fit(template, pixels, start) -> HeadFit``: the recovery's censored fit.
    enabled
        False: nothing is kept or fitted (``recovery.refine_every_ok`` off).
    max_waiting
        frames whose pixels may wait for the template.
    """

    def __init__(self, mpp: float, fit: Callable[[HeadTemplate, FitPixels, tuple], HeadFit],
                 *, enabled: bool = True, max_waiting: int = MAX_WAITING) -> None:  # fmt: skip
        self.enabled = bool(enabled)
        self.mpp = mpp
        self._fit = fit
        self.max_waiting = int(max_waiting)
        self.template: HeadTemplate | None = None
        self._frames: list[tuple[int, Any]] = []
        self._waiting: collections.deque = collections.deque()
        #: frame -> (the measurement it was fitted for, its fit)
        self.fits: dict[int, tuple[Any, HeadFit]] = {}
        self.dropped = 0

    def add(self, slot: int, m: Any, px: Callable[[], FitPixels]) -> None:
        """A clear frame ``m`` with its pixels' thunk: fitted now when the template
        exists, else kept waiting for it."""
        if not self.enabled:
            return
        if self.template is not None:
            self.fits[int(slot)] = (m, self._fit(self.template, px(), own_start(m)))
            return
        self._waiting.append((int(slot), m, px))
        if len(self._waiting) > self.max_waiting:
            self._waiting.popleft()
            self.dropped += 1

    def set_template(self, frames: Sequence[tuple[int, Any, Callable[[], FitPixels]]]) -> None:
        """Build the template from ``frames`` (slot, measurement, pixels thunk), as the
        recovery does, and fit the frames that waited for it."""
        if not self.enabled or self.template is not None:
            return
        template = HeadTemplate(self.mpp)
        for _slot, m, px in frames:
            template.add(px(), m.cx, m.cy, m.ux, m.uy)
        if not template.ready:
            return  # the recovery builds its own at the end; the frames keep waiting
        template.build()
        self.template = template
        self._frames = [(int(s), m) for s, m, _ in frames]
        while self._waiting:
            slot, m, px = self._waiting.popleft()
            self.fits[slot] = (m, self._fit(template, px(), own_start(m)))

    def matches(self, template_frames: Sequence[tuple[int, Any]]) -> bool:
        """Whether the template the recovery would build from ``template_frames``
        (slot, measurement) is this one."""
        return (self.template is not None and len(template_frames) == len(self._frames)
                and all(int(s) == s0 and m is m0 for (s, m), (s0, m0)
                        in zip(template_frames, self._frames, strict=True)))  # fmt: skip

    def waiting(self) -> dict[int, tuple[Any, Callable[[], FitPixels]]]:
        """The frames still waiting (no template was built while tracking)."""
        return {slot: (m, px) for slot, m, px in self._waiting}

    def clear(self) -> None:
        """Drop the fits and the waiting pixels (the recovery is done with them)."""
        self._waiting.clear()
        self.fits.clear()
        self._frames = []
        self.template = None
