"""Frame slots from presentation times, shared by the video readers.

Standard library only: the decoder process (:mod:`pipeline.vision._decode_worker`)
imports it without the tracker's dependencies.
"""

from __future__ import annotations

import math


class SlotClock:
    """The slot (``t = slot / fps``) of each decoded frame, from its presentation time.

    Frames are counted by decoding; the presentation times only detect frames the
    demuxer *dropped* inside the file (a corrupt middle section): the slot then jumps
    over them, so ``t`` stays right after the gap, and the gap is reported.  Times that
    go backwards, or are missing, switch the detection off (counting goes on).

    Parameters
    ----------
    fps
        frames per second of the slots (None: counting only).
    time_base
        seconds per presentation-time tick (None: counting only).
    negative_ok
        presentation times may be negative (a demuxer's edit list); else a negative
        time switches the detection off (OpenCV reports -1 when it has none).
    """

    def __init__(self, fps: float | None, time_base: float | None, *,
                 negative_ok: bool = True) -> None:  # fmt: skip
        self.fps = fps
        self.time_base = time_base
        self.negative_ok = negative_ok
        self.active = fps is not None and time_base is not None
        self.pts0: float | None = None
        self.last = -1

    def next(self, pts: float | None) -> tuple[int, str | None]:
        """Slot of the next decoded frame, and a problem to report (a gap) or None."""
        slot = self.last + 1
        problem = None
        if self.active:
            if pts is None or not math.isfinite(pts) or (pts < 0 and not self.negative_ok):
                self.active = False
            else:
                if self.pts0 is None:
                    self.pts0 = pts
                expected = int(round((pts - self.pts0) * self.time_base * self.fps))
                if expected > slot:
                    problem = (f"frames {slot}-{expected - 1} missing inside the file "
                               f"(presentation time jumps to {pts * self.time_base:.3f} s)")
                    slot = expected
                elif expected < self.last:  # timestamps not usable
                    self.active = False
        self.last = slot
        return slot, problem
