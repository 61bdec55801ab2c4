"""Step 3: head or tail -- the heading's sign, carried by continuity, checked by the body.

Continuity cannot swap head and tail from one frame to the next (the robot does not turn
by 180 deg in 1/30 s); only the start of a segment can be wrong.  Three checks:

* while tracking (:class:`SegmentCheck`): after 6 frames of a segment the body shape
  (the long thin tail skews the mass backwards) confirms its sign or the segment is
  re-measured the other way round;
* after tracking (:func:`head_tail_runs`): every run of consistent heading is judged by
  the evidence of all its frames, body shape and swimming direction, and the runs
  tracked tail-first are re-measured (:func:`remeasure_slots`);
* in the report (:func:`segment_report`): segments whose body shape and swimming
  direction disagree are named in a warning.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.vision.follow import Follower, decoded_slots, max_gap_frames
from pipeline.vision.options import VisionOptions
from pipeline.vision.pose import Measurement

#: frames of a new segment whose body shape is checked while tracking
SEGMENT_CHECK_FRAMES = 6
#: decoded frames held for that check (a longer segment start is not re-measured)
RING_FRAMES = 20
#: a segment whose median skew is below this was tracked tail-first
SKEW_FLIP = -0.05


class SegmentCheck:
    """The body-shape check of each new segment's heading, while tracking.

    :meth:`add` takes every tracked frame; it holds the last :data:`RING_FRAMES` decoded
    frames until the current segment's first :data:`SEGMENT_CHECK_FRAMES` are measured,
    then hands them back (``retire``): held decoded frames push the decoder's next frames
    out of cache (docs/decisions/vision-reader-queue.md).
    """

    def __init__(self, follower: Follower, recs: dict[int, Measurement | None],
                 retire: Callable[[tuple[int, np.ndarray]], None]) -> None:  # fmt: skip
        self.follower = follower
        self.recs = recs
        self.retire = retire
        self.ring: collections.deque = collections.deque()
        self.start = -1
        self.skews: list[float] = []
        self.checked = False
        self.events: list[dict[str, Any]] = []

    def hold(self, slot: int, frame: np.ndarray) -> None:
        """Keep a decoded frame (the oldest beyond the ring's length is handed back)."""
        self.ring.append((slot, frame))
        if len(self.ring) > RING_FRAMES:
            self.retire(self.ring.popleft())

    def add(self, meas: Measurement) -> None:
        """A frame was measured: check its segment's heading once it has enough frames."""
        ring, recs = self.ring, self.recs
        seg_start = self.follower.state.seg_start
        if seg_start != self.start:
            self.start, self.skews, self.checked = seg_start, [], False
            while ring and ring[0][0] < self.start:
                self.retire(ring.popleft())
        self.skews.append(meas.skew)
        if not self.checked and len(self.skews) >= SEGMENT_CHECK_FRAMES:
            self.checked = True
            if float(np.median(self.skews)) < SKEW_FLIP:
                redo = [(sl, fr) for sl, fr in ring if sl >= self.start]
                done = self.follower.remeasure_flipped(redo, recs)
                if done:
                    self.events.append({"frames": [done[0], done[-1]], "reason": "body shape"})
                    self.skews = [recs[sl].skew for sl in done if recs[sl] is not None]
        if self.checked:
            self.flush()

    def flush(self) -> None:
        """Hand back every held frame."""
        while self.ring:
            self.retire(self.ring.popleft())


def runs_of(slots: Sequence[int]) -> list[tuple[int, int]]:
    """Consecutive runs ``(first, last)`` of sorted frame indices."""
    out: list[tuple[int, int]] = []
    for v in sorted(slots):
        if out and v == out[-1][1] + 1:
            out[-1] = (out[-1][0], v)
        else:
            out.append((v, v))
    return out


def segments(slots: np.ndarray, max_gap: int) -> list[np.ndarray]:
    """Split sorted frame indices into runs whose gaps are at most ``max_gap``."""
    if slots.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(slots) > max_gap) + 1
    return np.split(slots, cuts)


def head_tail_runs(recs: dict[int, Measurement | None], fps: float,
                   opts: VisionOptions) -> set[int]:  # fmt: skip
    """Frames tracked tail-first, judged over whole runs of consistent heading.

    The check at the start of a segment sees only its first frames, which may be poor
    (glare, a blob cut by a background that still holds the resting fish); continuity
    then carries a wrong sign through the whole segment, and a bad stretch can swap head
    and tail in the middle of one.  Here every segment is split where the heading jumps
    by more than 90 deg between consecutive tracked frames; each run is judged by the
    evidence of all its frames: the body shape of well-measured frames (the thin tail
    skews the mass backwards), and where that is unclear also the swimming direction
    (the robot swims head first); a run with little evidence takes the sign that is
    continuous with its neighbour's (corrected) heading.

    A heading can also turn round a little at a time (a glare passage hides the body
    for a while and the measured axis drifts), with no jump to cut at: a run is also
    split where its body-shape evidence changes sign (:func:`shape_splits`), so the
    frames before and after are judged apart.
    """
    fl = opts.flags
    slots = np.array(sorted(i for i, r in recs.items() if r is not None), dtype=int)
    if slots.size < 2:
        return set()
    ref_area = float(np.median([recs[i].area_px for i in slots]))
    lo_a, hi_a = fl.area_tolerance
    max_gap = max_gap_frames(opts, fps)

    def shape_of(r: Measurement) -> float:
        # a well-measured frame's vote: the tail's side of the mass (clipped skew)
        if (r.glare_frac <= fl.reflection_glare_frac
                and lo_a <= r.area_px / ref_area <= hi_a and not r.touches_frame):
            return float(np.clip(r.skew, -0.5, 0.5))
        return 0.0

    runs: list[np.ndarray] = []
    for seg in segments(slots, max_gap):
        u = np.array([[recs[i].ux, recs[i].uy] for i in seg])
        cosd = np.sum(u[1:] * u[:-1], axis=1)
        cuts = np.flatnonzero(cosd < 0.0) + 1
        for run in np.split(seg, cuts):
            votes = np.array([shape_of(recs[i]) for i in run])
            runs.extend(np.split(run, shape_splits(votes, opts.head_tail.flip_split_evidence)))
    evid = [_run_evidence([recs[i] for i in run], shape_of, fps) for run in runs]
    sign = _run_signs(runs, evid, recs, max_gap)
    out: set[int] = set()
    for run, sg in zip(runs, sign, strict=True):
        if sg < 0:
            out.update(int(i) for i in run)
    return out


def _run_evidence(rs: list[Measurement], shape_of: Callable[[Measurement], float],
                  fps: float) -> float:  # fmt: skip
    """A run's evidence that its heading is right (> 0) or reversed (< 0): the body
    shape where it is clear, else shape plus half the swimming direction."""
    half = max(2, int(round(0.2 * fps)))  # swimming direction over ~0.4 s
    min_disp = 0.08 * 2 * half / fps  # at least ~8 cm/s
    shape = sum(shape_of(r) for r in rs)
    c = np.array([[r.cx, r.cy] for r in rs])
    u = np.array([[r.ux, r.uy] for r in rs])
    motion = 0.0
    for j in range(half, len(rs) - half):
        d = c[j + half] - c[j - half]
        nd = float(np.hypot(*d))
        if nd > min_disp:
            motion += float(np.clip(d @ u[j] / nd, -1.0, 1.0))
    # the body shape decides where it is clear (a fish can be pushed backwards, a
    # video reversed); the swimming direction only where the shape is unclear
    return shape if abs(shape) >= 1.5 else shape + 0.5 * motion


def _run_signs(runs: list[np.ndarray], evid: list[float],
               recs: dict[int, Measurement | None], max_gap: int) -> list[int]:  # fmt: skip
    """+1 keep, -1 flip per run: decided by clear evidence, else continuous with a
    decided neighbour (forward, then backward); 0 when neither."""
    sign = [0] * len(runs)
    for k, e in enumerate(evid):
        if abs(e) >= 2.0:
            sign[k] = 1 if e > 0 else -1
    for order in (range(len(runs)), range(len(runs) - 1, -1, -1)):
        prev = None
        for k in order:
            if sign[k] != 0:
                prev = k
                continue
            if prev is None:
                continue
            a, b = (runs[prev][-1], runs[k][0]) if prev < k else (runs[prev][0], runs[k][-1])
            if abs(int(a) - int(b)) > max_gap:
                prev = None
                continue
            ra, rb = recs[int(a)], recs[int(b)]
            same = ra.ux * rb.ux + ra.uy * rb.uy >= 0.0
            sign[k] = sign[prev] if same else -sign[prev]
            prev = k
    return sign


def shape_splits(votes: np.ndarray, min_evidence: float) -> list[int]:
    """Where a run's per-frame body-shape votes change sign: the split indices.

    ``votes`` are positive where the head is where the heading points.  When the run
    holds a stretch of each sign with at least ``min_evidence`` (the contiguous frames
    with the largest sum, and those with the smallest), the stretch of the sign the
    whole run disagrees with (the smallest sum when the run's total is positive) is cut
    out, and each piece is split again the same way.  A short contrary wobble inside a
    long run carries less than ``min_evidence`` and stays.  Returns the sorted indices
    (``np.split`` convention); none when ``min_evidence`` <= 0 or nothing qualifies.
    """
    if min_evidence <= 0 or votes.size < 2:
        return []

    def extreme(w: np.ndarray) -> tuple[float, int, int]:
        # the contiguous stretch [a, b) with the largest sum of w (Kadane, prefix sums)
        c = np.concatenate([[0.0], np.cumsum(w)])
        best, a_best, b_best, lo, a = -np.inf, 0, 0, np.inf, 0
        for b in range(1, c.size):
            if c[b - 1] < lo:
                lo, a = c[b - 1], b - 1
            if c[b] - lo > best:
                best, a_best, b_best = c[b] - lo, a, b
        return float(best), a_best, b_best

    pos, neg = extreme(votes), extreme(-votes)
    if pos[0] < min_evidence or neg[0] < min_evidence:
        return []
    _, a, b = neg if votes.sum() >= 0 else pos
    cuts = [k for k in (a, b) if 0 < k < votes.size]
    out: list[int] = []
    lo = 0
    for k in cuts + [votes.size]:
        out += [lo + j for j in shape_splits(votes[lo:k], min_evidence)]
        if k < votes.size:
            out.append(k)
        lo = k
    return out


def remeasure_slots(follower: Follower, path: Path, slots: set[int],
                    recs: dict[int, Measurement | None]) -> list[int]:  # fmt: skip
    """Decode the video again and measure ``slots`` with the opposite head direction."""
    done: list[int] = []
    for slot, raw in decoded_slots(path, slots, follower.opts):
        r = recs.get(slot)
        if r is not None:
            m = follower.remeasure_reversed(raw, r)
            if m is not None:
                recs[slot] = m
                done.append(slot)
    return done


def segment_report(recs: dict[int, Measurement | None], slots: np.ndarray, max_gap: int,
                   events: list[dict], warnings: list[str]) -> list[dict]:  # fmt: skip
    """Per segment, the body shape's and the swimming direction's vote; ``warnings``
    gets the corrections made (``events``) and the segments where the two disagree."""
    for ev in events:
        a, b = ev["frames"]
        warnings.append(
            f"head-tail: frames {a}-{b} were tracked tail-first (continuity alone); the body "
            f"shape says otherwise: re-measured with the head at the other end"
        )
    seg_info = []
    for seg in segments(slots, max_gap):
        sk = np.array([recs[i].skew for i in seg])
        shape_vote = float(np.median(sk))
        c = np.array([[recs[i].cx, recs[i].cy] for i in seg])
        u = np.array([[recs[i].ux, recs[i].uy] for i in seg])
        motion = float(np.sum(np.diff(c, axis=0) * u[1:])) if len(seg) > 1 else 0.0
        path = float(np.sum(np.hypot(*np.diff(c, axis=0).T))) if len(seg) > 1 else 0.0
        # the robot swims head first: net displacement along the heading > 0
        motion_vote = motion / path if path > 0.05 else 0.0
        seg_info.append({"frames": [int(seg[0]), int(seg[-1])], "shape": shape_vote,
                         "motion": motion_vote})  # fmt: skip
        if shape_vote < SKEW_FLIP or motion_vote < -0.3:
            warnings.append(
                f"head-tail: frames {seg[0]}-{seg[-1]}: body shape ({shape_vote:+.2f}) and "
                f"swimming direction ({motion_vote:+.2f}) disagree; the heading follows the "
                f"body shape, check these frames"
            )
    return seg_info
