"""Step 4a: lost frames searched again after tracking, around the frames tracked near them.

Two searches, both on frames decoded again: :func:`refind_lost` (a lost frame between
tracked neighbours a few frames away) and :func:`track_back` (a run of lost frames that
ends at a tracked frame, tracked backwards from it).  What they find keeps its fit
pixels and is flagged ``reflection`` by the caller: only its own head-template fit
(:mod:`.recovery`) makes it ``ok``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.vision.follow import Follower, decoded_slots
from pipeline.vision.head_tail import runs_of
from pipeline.vision.pose import Measurement
from pipeline.vision.scene import expand, work_view
from pipeline.vision.video import YuvFrame


def refind_lost(follower: Follower, path: Path, recs: dict[int, Measurement | None],
                fps: float) -> list[int]:  # fmt: skip
    """Search the lost frames between tracked neighbours again; the slots found.

    Why: a frame is lost when the fish's blob keeps touching the edge of its region of
    interest (a dark floor line or the tail joined to it) and the global search finds
    nothing either.  A lost frame whose nearest tracked frames on both sides are within
    ``recovery.refind.gap_s`` is decoded again and measured in the union of their boxes
    grown by ``recovery.refind.margin_m``, seeded by their interpolated position and the
    earlier one's heading, with the tracker's silhouette and, failing that, its stricter
    one (the frame's own pixels; the seeds only choose the blob).
    """
    opts = follower.opts.recovery.refind
    sc = follower.scene
    gap = max(1, int(round(opts.gap_s * fps)))
    todo: dict[int, tuple[Measurement, Measurement, float]] = {}
    for i, r in recs.items():
        if r is not None:
            continue
        b = next((j for j in range(i - 1, i - gap - 1, -1) if recs.get(j) is not None), None)
        a = next((j for j in range(i + 1, i + gap + 1) if recs.get(j) is not None), None)
        if b is None or a is None:
            continue
        rb, ra = recs[b], recs[a]
        assert rb is not None and ra is not None
        if rb.ux * ra.ux + rb.uy * ra.uy < 0.0:
            continue  # the heading flips between them: no seed
        todo[int(i)] = (rb, ra, (i - b) / (a - b))
    if not todo:
        return []
    done: list[int] = []
    margin = opts.margin_m / sc.geo.mpp
    for slot, raw in decoded_slots(path, todo, follower.opts):
        rb, ra, w = todo[slot]
        box = (min(rb.bbox[0], ra.bbox[0]), min(rb.bbox[1], ra.bbox[1]),
               max(rb.bbox[2], ra.bbox[2]), max(rb.bbox[3], ra.bbox[3]))  # fmt: skip
        roi = expand(box, margin, sc.W, sc.H)
        pred = (rb.centroid_px[0] + w * (ra.centroid_px[0] - rb.centroid_px[0]),
                rb.centroid_px[1] + w * (ra.centroid_px[1] - rb.centroid_px[1]))
        pc = (rb.cx + w * (ra.cx - rb.cx), rb.cy + w * (ra.cy - rb.cy))
        frame = work_view(raw, sc.bin)
        m = follower.measure(frame, roi, pred, (rb.ux, rb.uy), True, pc)
        if m is None:
            m = follower.measure_strict(frame, roi, pred, (rb.ux, rb.uy), pc)
        if m is not None:
            follower.keep_refound(m)
            recs[slot] = m
            done.append(slot)
    return done


def track_back(follower: Follower, path: Path, recs: dict[int, Measurement | None],
               fps: float) -> list[int]:  # fmt: skip
    """Track runs of lost frames backwards from the tracked frame after them; the slots
    found.

    Why: going forwards, the tracker loses the fish while its body is under a blown-out
    glare patch and finds it again only when the whole blob is back in view; the head
    came out in front of the patch frames earlier.  Each lost run of at most
    ``recovery.refind.backtrack_max_s`` whose next frame is tracked is decoded again
    (kept as BGR frames) and measured from its end backwards, each frame in the previous
    one's box grown as while tracking, seeded by its position and heading, until a frame
    gives nothing.
    """
    sc = follower.scene
    max_run = int(round(follower.opts.recovery.refind.backtrack_max_s * fps))
    if max_run < 1:
        return []
    # [a, b): lost frames, b tracked
    runs = [(a, last + 1) for a, last in runs_of([i for i, r in recs.items() if r is None])
            if last + 1 - a <= max_run and recs.get(last + 1) is not None]
    if not runs:
        return []
    want = {i for a, b in runs for i in range(a, b)}
    frames: dict[int, np.ndarray] = {}
    for slot, raw in decoded_slots(path, want, follower.opts):
        frames[slot] = raw.full() if isinstance(raw, YuvFrame) else np.array(raw)
    done: list[int] = []
    for a, b in runs:
        prev = recs[b]
        assert prev is not None
        for i in range(b - 1, a - 1, -1):
            if i not in frames:
                break
            roi = expand(prev.bbox, sc.roi_margin, sc.W, sc.H)
            m = follower.measure(work_view(frames.pop(i), sc.bin), roi, prev.centroid_px,
                                 (prev.ux, prev.uy), True, (prev.cx, prev.cy))  # fmt: skip
            if m is None:
                break
            follower.keep_refound(m)
            recs[i] = m
            done.append(i)
            prev = m
        for i in range(a, b):
            frames.pop(i, None)
    return done
