"""Frames wanted again after tracking, decoded from the keyframe before them.

Why: the steps after tracking (the relook of flagged runs, lost frames searched again,
head-tail re-measurement) need a few frames again, often late in the video; decoding
from the start up to the last of them cost up to ~1.5 s a trial while nothing else ran
(JN3_w18_xi10: 44 frames 344..593 wanted, 594 decoded).  A group of pictures decoded
from its keyframe gives the frames the tracker saw (the sample decoder reads its
background samples the same way, :mod:`.sampler`), so the tracks do not change
(docs/decisions/vision-throughput.md).
"""

from __future__ import annotations

import os
from collections.abc import Iterator

from pipeline.vision.sampler import WindowSampler, decode_planned
from pipeline.vision.video import YuvFrame, open_av


def seeking_slots(path: str | os.PathLike, slots: list[int]
                  ) -> Iterator[tuple[int, YuvFrame]] | None:  # fmt: skip
    """The frames ``slots`` (sorted) of ``path``, each decoded onward from the keyframe
    before it or from the wanted frame before it, whichever is nearer; None when seeking
    would not save 40 % of the frames or the timestamps do not allow it
    (:meth:`WindowSampler._seek_plan`).  The iterator stops early (StopIteration) where a
    frame is missing; the caller decodes the rest in sequence."""
    try:
        container, st = open_av(path, 1)
    except Exception:  # noqa: BLE001 - the sequential reader reports why
        return None
    try:
        planned = WindowSampler(path, n=1)._seek_plan(container, st, list(slots), max(slots))
    except Exception:  # noqa: BLE001 - any trouble: decode in sequence
        planned = None
    if planned is None:
        container.close()
        return None
    # frames as the trial's reader made them (AvFrameStream: the codec's frame size)
    size = (int(st.codec_context.width), int(st.codec_context.height))
    return _frames(container, st, *planned, size)


def _frames(container, st, plan, pts0: float, ticks: float,
            size: tuple[int, int] | None) -> Iterator[tuple[int, YuvFrame]]:  # fmt: skip
    try:
        yield from decode_planned(container, st, plan, pts0, ticks, size)
    except Exception:  # noqa: BLE001 - a missing frame or a decoding error: stop here
        return
    finally:
        container.close()
