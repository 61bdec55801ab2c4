"""Step 4a: lost frames searched again after tracking, around the frames tracked near them.

Two searches, both on frames decoded again: :func:`refind_lost` (a lost frame between
tracked neighbours a few frames away) and :func:`track_back` (a run of lost frames that
ends at a tracked frame, tracked backwards from it).  What they find keeps its fit
pixels and is flagged ``reflection`` by the caller: only its own head-template fit
(:mod:`.recovery`) makes it ``ok``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pipeline.contract import QUALITY_OK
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


def relook_flagged(follower: Follower, path: Path, recs: dict[int, Measurement | None],
                   quality: np.ndarray, fps: float) -> list[int]:  # fmt: skip
    """Measure runs of flagged frames again backwards from the ``ok`` frame after them,
    taking the blob nearest the head; the slots whose measurement changed.

    Why: a saturated hotspot the robot swims through cuts its silhouette in two once
    the head has come out on the far side.  Going forwards the tracker keeps the piece
    it followed in, the rear one, whose front it takes for the head, so the frames are
    flagged although the head is in plain view.  Each run of measured frames not ``ok`` (at most
    ``recovery.refind.relook_max_s``) that ends at an ``ok`` frame is decoded again and
    measured from its end backwards, each frame in the previous one's box grown as
    while tracking, choosing the blob nearest to the previous frame's nose, seeded by its
    heading.  The walk stops at the first frame that gives nothing, whose head window
    moved further than the robot swims in a frame (``relook_speed_m_s``) or turned by
    more than 30 deg (the head went under the hotspot: the rear piece is nearest).  A
    frame keeps its own measurement unless the new one lies further than that from it
    (another piece of the robot); a changed frame keeps its fit pixels, stays flagged
    until its head-template fit recovers it (:mod:`.recovery`), and has no fin tip when
    its blob is too small to hold the fin (``flags.area_tolerance``).
    """
    ro = follower.opts.recovery.refind
    max_run = int(round(ro.relook_max_s * fps))
    if max_run < 1:
        return []
    n = len(quality)
    # measured frames only: a lost run is track_back's (a lost frame ends a run)
    bad = [i for i in range(n) if quality[i] != QUALITY_OK and recs.get(i) is not None]
    runs = [(a, last + 1) for a, last in runs_of(bad)
            if last + 1 - a <= max_run and last + 1 < n and quality[last + 1] == QUALITY_OK
            and recs.get(last + 1) is not None]  # fmt: skip
    if not runs:
        return []
    step = max(ro.relook_speed_m_s / fps, 2.0 * follower.scene.geo.mpp)
    boxes = {b: _run_box(follower, recs, a, b) for a, b in runs}
    want = {i: b for a, b in runs for i in range(a, b)}
    crops: dict[int, tuple[np.ndarray, tuple[int, int, int, int]]] = {}
    for slot, raw in decoded_slots(path, want, follower.opts):
        x0, y0, x1, y1 = box = boxes[want[slot]]
        crops[slot] = (np.ascontiguousarray(work_view(raw, follower.scene.bin)[y0:y1, x0:x1]),
                       box)  # fmt: skip
    done: list[int] = []
    for a, b in runs:
        done += _walk_back(follower, recs, crops, a, b, step)
    return done


def _run_box(follower: Follower, recs: dict[int, Measurement | None], a: int, b: int
             ) -> tuple[int, int, int, int]:  # fmt: skip
    """The work-pixel box the frames ``a..b`` are looked at in: their blobs' boxes grown
    by the ROI margin and by the larger ROI a blob on the ROI's edge is retried in."""
    sc = follower.scene
    bbs = [recs[i].bbox for i in range(a, b + 1) if recs.get(i) is not None]  # type: ignore[union-attr]
    box = (min(x[0] for x in bbs), min(x[1] for x in bbs), max(x[2] for x in bbs),
           max(x[3] for x in bbs))  # fmt: skip
    return expand(box, 2 * sc.roi_margin + 0.3 * sc.body_length / sc.geo.mpp, sc.W, sc.H)


def _walk_back(follower: Follower, recs: dict[int, Measurement | None],
               crops: dict[int, tuple[np.ndarray, tuple[int, int, int, int]]], a: int, b: int,
               step: float) -> list[int]:  # fmt: skip
    """:func:`relook_flagged` on one run ``[a, b)`` (``b`` ok): the frames changed."""
    sc, fl = follower.scene, follower.opts.flags
    prev = recs[b]
    assert prev is not None
    work = np.zeros((sc.H, sc.W, 3), np.uint8)
    done: list[int] = []
    for i in range(b - 1, a - 1, -1):
        if i not in crops:
            break
        crop, (x0, y0, x1, y1) = crops.pop(i)
        work[y0:y1, x0:x1] = crop
        rx0, ry0, rx1, ry1 = expand(prev.bbox, sc.roi_margin, sc.W, sc.H)
        roi = (max(rx0, x0), max(ry0, y0), min(rx1, x1), min(ry1, y1))
        m = follower.measure(work, roi, _nose_px(follower, prev), (prev.ux, prev.uy), True,
                             (prev.cx, prev.cy))  # fmt: skip
        if (m is None or math.hypot(m.cx - prev.cx, m.cy - prev.cy) > step
                or m.ux * prev.ux + m.uy * prev.uy < math.cos(math.radians(30.0))):  # fmt: skip
            break
        old = recs.get(i)
        if old is None or math.hypot(m.cx - old.cx, m.cy - old.cy) > step:
            follower.keep_refound(m)  # (its pixels, while the frame is in the buffer)
            ref = follower.state.ref_area
            if ref and m.area_px < fl.area_tolerance[0] * ref:
                m.tipx = m.tipy = float("nan")  # a piece of the robot: the fin is elsewhere
            recs[i] = m
            done.append(i)
        m.fit_src = None
        work[y0:y1, x0:x1] = 0
        prev = m
    for i in range(a, b):
        crops.pop(i, None)
    return done


def _nose_px(follower: Follower, m: Measurement) -> tuple[float, float]:
    """The nose of measurement ``m`` in work pixels (the blob the walk looks for holds it)."""
    sc = follower.scene
    d = follower.state.nose_est
    raw = sc.cam.world_to_pixel(np.array([m.cx + d * m.ux, m.cy + d * m.uy]))
    return ((float(raw[0]) + 0.5) / sc.bin - 0.5, (float(raw[1]) + 0.5) / sc.bin - 0.5)
