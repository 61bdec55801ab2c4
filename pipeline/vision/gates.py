"""The recovery's gates: a fit's pose against the motion of trusted frames around it.

Trusted poses are :class:`Pose` values (head-window centroid and heading) keyed by
frame: unaffected ``ok`` frames' measurements and well-determined fits.  From them
:func:`predict` starts the fits, :func:`motion_gate` accepts a clean fit that agrees with
the motion on both sides within a few frames, and :func:`stretch_gate` one further away
whose position along its axis agrees.  The prediction only gates: the pose written is
the fit's, from the frame's own pixels.  The measurements behind the tolerances are in
``docs/decisions/vision-motion-gate.md`` and ``vision-stretch-gate.md``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from pipeline.vision.template import HeadFit


class Pose(NamedTuple):
    """A head pose in the tank: window centroid ``cx, cy`` (m) and heading ``theta``
    (rad).  A tuple, so a set of poses is one ``np.array`` for the least squares."""

    cx: float
    cy: float
    theta: float

    @classmethod
    def of(cls, m: object) -> Pose:
        """The pose of anything with ``cx, cy, ux, uy`` (a measurement, a fit)."""
        return cls(m.cx, m.cy, math.atan2(m.uy, m.ux))  # type: ignore[attr-defined]


#: trusted poses by frame
Trusted = dict[int, Pose]


def same_pose(p: tuple[float, float, float], q: tuple[float, float, float],
              mpp: float) -> bool:  # fmt: skip
    """Two (cx, cy, theta) poses within a work pixel and a degree of each other."""
    return (math.hypot(p[0] - q[0], p[1] - q[1]) < mpp
            and math.cos(p[2] - q[2]) > math.cos(math.radians(1.0)))  # fmt: skip


def predict(trusted: Trusted, keys: np.ndarray, i: int, max_gap: int) -> Pose | None:
    """Head pose of frame ``i`` from the trusted poses around it (``keys``: their
    sorted frames).

    Linear interpolation between the nearest trusted frames before and after (both
    within ``max_gap``); else constant-velocity extrapolation from the two nearest on
    one side (within ``max_gap``; the nearest alone when its neighbour is missing);
    None when no trusted frame is that close.
    """
    k = int(np.searchsorted(keys, i))
    b = int(keys[k - 1]) if k > 0 and i - keys[k - 1] <= max_gap else None
    a = int(keys[k]) if k < keys.size and keys[k] - i <= max_gap else None
    if b is not None and a is not None:
        p, q = trusted[b], trusted[a]
        w = (i - b) / (a - b)
        return Pose(*on_line(trusted, b, a, i),
                    p[2] + w * math.remainder(q[2] - p[2], 2 * math.pi))  # fmt: skip
    for j, j2 in ((b, None if b is None else b - 1), (a, None if a is None else a + 1)):
        if j is None:
            continue
        if j2 is not None and j2 in trusted:
            return Pose(*on_line(trusted, j, j2, i), trusted[j][2])
        return trusted[j]
    return None


def motion_gate(reference: Trusted, fits: dict[int, HeadFit], span: int, tol_along: float,
                tol_lat: float, tol_rad: float, *, tol_reference: float
                ) -> dict[int, HeadFit]:  # fmt: skip
    """The ``fits`` (window-centroid poses) that agree with the motion of their neighbours.

    Why: with the nose hidden (a washed-out hotspot or a dark floor line next to it) a
    fit still fixes the lateral position and the heading from the flanks, but may slide
    along the axis while its residual and covariance look like a clean fit's.  The robot
    swims smoothly, so a fit is accepted when its position along and across the
    predicted heading and its heading are within ``tol_along``, ``tol_lat``, ``tol_rad``
    (m, m, rad) of :func:`predict_motion` from the ``reference`` poses on *both* sides,
    the nearest two at most ``span`` frames apart, neither of them further than
    ``tol_reference`` (m) from the motion of its own neighbours
    (:func:`doubtful_reference`).  Accepted fits do not become references: neighbouring
    fits share their bias, so a chain would carry it into a long stretch.
    """
    out: dict[int, HeadFit] = {}
    for i in sorted(fits):
        p = predict_motion(reference, i, span)
        if p is None or doubtful_reference(reference, i, span, tol_reference):
            continue
        f = fits[i]
        c, s = math.cos(p[2]), math.sin(p[2])
        dx, dy = f.cx - p[0], f.cy - p[1]
        dth = math.remainder(math.atan2(f.uy, f.ux) - p[2], 2 * math.pi)
        if (abs(dx * c + dy * s) <= tol_along and abs(-dx * s + dy * c) <= tol_lat
                and abs(dth) <= tol_rad):  # fmt: skip
            out[i] = f
    return out


def stretch_gate(reference: Trusted, fits: dict[int, HeadFit], *, min_gap: int, max_gap: int,
                 tol: float) -> dict[int, HeadFit]:  # fmt: skip
    """The ``fits`` inside a stretch without trusted frames whose position along their
    own axis agrees with the motion of the trusted frames around the stretch.

    Why: under a glitter of glare the nose may stay hidden for half a second, and
    :func:`motion_gate` sees no trusted frame near enough.  Across such a gap a straight
    line (least squares, in time) through the two nearest trusted frames on each side
    predicts the position along the axis well, the lateral position not (the sway at the
    tail-beat frequency).  So only the position along the fit's axis is checked, within
    ``tol`` (m), for more than ``min_gap`` and up to ``max_gap`` frames between the
    trusted frames (shorter gaps are the motion gate's); lateral position and heading
    are the fit's own.  As in :func:`motion_gate` accepted fits are not references.
    """
    out: dict[int, HeadFit] = {}
    keys = np.array(sorted(reference), dtype=int)
    for i in sorted(fits):
        k = int(np.searchsorted(keys, i))
        if k == 0 or k >= keys.size:
            continue  # trusted frames on both sides, or nothing
        b, a = int(keys[k - 1]), int(keys[k])
        if not min_gap < a - b <= max_gap:
            continue
        js = [int(j) for j in keys[max(0, k - 2):k] if b - j <= 3]
        js += [int(j) for j in keys[k:k + 2] if j - a <= 3]
        t = np.array(js, dtype=float) - i
        P = np.array([reference[j][:2] for j in js])
        coef = np.linalg.lstsq(np.vander(t, 2), P, rcond=None)[0]
        px, py = coef[-1]
        f = fits[i]
        if abs((f.cx - px) * f.ux + (f.cy - py) * f.uy) <= tol:
            out[i] = f
    return out


def nearest_trusted(trusted: Trusted, i: int, span: int) -> tuple[list[int], list[int]]:
    """The (at most) two nearest trusted frames before and after frame ``i``, nearest
    first, within ``span + 2`` frames of it: the frames :func:`predict_motion` and
    :func:`doubtful_reference` look at."""
    before = [j for j in range(i - 1, i - span - 3, -1) if j in trusted][:2]
    after = [j for j in range(i + 1, i + span + 3) if j in trusted][:2]
    return before, after


def on_line(trusted: Trusted, j0: int, j1: int, i: int) -> tuple[float, float]:
    """Position (cx, cy) at frame ``i`` on the line in time through trusted frames ``j0``
    and ``j1``."""
    w = (i - j0) / (j1 - j0)
    p, q = trusted[j0], trusted[j1]
    return p[0] + w * (q[0] - p[0]), p[1] + w * (q[1] - p[1])


def doubtful_reference(trusted: Trusted, i: int, span: int, tol: float) -> bool:
    """Whether a trusted frame that :func:`predict_motion` leans on for frame ``i`` --
    the nearest before or after -- itself disagrees with the motion: it lies more than
    ``tol`` (m) along its heading from the line between the nearest trusted frame on the
    other side of ``i`` and its own next trusted neighbour beyond it (a frame without
    such a neighbour is not judged).

    Why: a fit taken as well-determined can still be off by centimetres, and a
    prediction through it accepts wrong fits and refuses good ones; ``tol`` is wider
    than the gate's own tolerance (gross errors only).
    """
    before, after = nearest_trusted(trusted, i, span)
    if not before or not after:
        return False
    for j, far, near in ((before[0], before[1:], after[0]), (after[0], after[1:], before[0])):
        if not far:
            continue
        lx, ly = on_line(trusted, far[0], near, j)
        th = trusted[j][2]
        if abs((trusted[j][0] - lx) * math.cos(th) + (trusted[j][1] - ly) * math.sin(th)) > tol:
            return True
    return False


def predict_motion(trusted: Trusted, i: int, span: int) -> Pose | None:
    """Pose of frame ``i`` from the trusted frames around it; None unless there is one
    on each side (within ``span + 2`` frames of ``i``) and the nearest two are at most
    ``span`` frames apart.

    Heading and lateral position: a quadratic in time (least squares) through the two
    nearest trusted frames on each side (a line through two).  Position along that
    heading: the line between the nearest trusted frame before and the nearest after.
    Why both: the line predicts the along-axis position better in the tail (a quadratic
    through two frames on each side bends through a dip the nearest two share), the
    quadratic follows the lateral sway at the tail-beat frequency that a line misses.
    Two-sided only: extrapolated along-axis positions are off twice as far.
    """
    before, after = nearest_trusted(trusted, i, span)
    if not before or not after or after[0] - before[0] > span:
        return None
    js = np.array(sorted(before + after), dtype=float)
    P = np.array([trusted[int(j)] for j in js])
    P[:, 2] = P[0, 2] + np.unwrap(P[:, 2] - P[0, 2])
    deg = 2 if js.size >= 3 else 1
    A = np.vander(js - i, deg + 1)
    coef = np.linalg.lstsq(A, P, rcond=None)[0]
    cx, cy, th = (float(v) for v in coef[-1])
    # along the predicted heading, the line between the nearest frames on either side
    lx, ly = on_line(trusted, before[0], after[0], i)
    c, s = math.cos(th), math.sin(th)
    d = (lx - cx) * c + (ly - cy) * s
    return Pose(cx + d * c, cy + d * s, th)
