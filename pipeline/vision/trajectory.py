"""Gross pose errors seen against the fish's own motion: :func:`along_track_residuals`.

Why
---
Every test of the tracker judges a frame by its own pixels (the blob's size and shape,
the head window, glare on the outline, the head template's fit) or by trusted frames a
few frames away.  Both fail together when the whole head is under a blown-out glare
patch for longer than that: the visible rear body ends at the patch's rounded edge, the
template fits that end as a nose and the fit looks well-determined, while no trusted
frame is near enough to contradict it.  Such "heads" stand still at the patch while the
robot swims on.

The robot's position along its track is smooth over a second (a quadratic in time
predicts it to a few mm), across the track the head sways at the tail-beat frequency,
so only the position along the track is tested (the measurements:
``docs/decisions/vision-trajectory-check.md``).

How
---
For each ``ok`` frame the other ``ok`` frames within ``window_s`` give their positions
along the window's median heading relative to the frame.  A quadratic in time is fitted
to them by least median of squares: the exact quadratics through every triple of ~10
frames spread over the window are tried, and the one with the smallest median absolute
residual wins, so up to half of the window may be wrong -- a stretch of bad fits does
not pull it.  It is refitted by least squares to the neighbours within ``inlier_m``,
and the frame's residual is its distance along the heading from that fit at its own
time.  A frame that has too few neighbours for that (a gap, a stretch of flagged frames,
next to it) is judged over a window reaching its ``min_frames``-th neighbour on each
side (up to ``max_window_s``), with the tolerances scaled by the window.  One numba pass
over the trial (a triple whose median cannot beat the best one's is dropped after one
counting pass).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pipeline.contract import QUALITY_OK, QUALITY_REFLECTION
from pipeline.vision.options import TrajectoryOptions

__all__ = ["along_track_residuals", "trajectory_outliers"]


def along_track_residuals(
    t: np.ndarray,
    xy: np.ndarray,
    heading: np.ndarray,
    ok: np.ndarray,
    *,
    window_s: float = 1.0,
    max_window_s: float = 2.5,
    inlier_m: float = 0.015,
    min_frames: int = 8,
    anchors: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Each trusted frame's position along the track minus its neighbours' robust fit.

    Parameters
    ----------
    t : (N,) times in s, increasing.
    xy : (N, 2) positions in m (NaN where not measured).
    heading : (N,) headings in rad.
    ok : (N,) bool, the frames that are tested and serve as neighbours.
    window_s : neighbours are the other ``ok`` frames within this time of the frame ...
    max_window_s : ... or, for a frame that cannot be judged so (too few of them: a gap
        next to it), as far as its ``min_frames``-th neighbour on either side (where the
        trial has that many there), up to this time: a frame isolated in a long flagged
        stretch is judged against the motion on both sides of it (on the default trials'
        truth, a quadratic over such a window predicts frames in the middle of 0.5-3 s
        gaps to 17 mm at most, 4-8 mm at the 99th percentile).
    inlier_m : the neighbours within this distance along the track of the least-median
        quadratic (its supporters) refit it by least squares; for a widened window,
        scaled with it (``inlier_m * window / window_s``).
    min_frames : fewer neighbours (or supporters) than this: no residual.
    anchors : the candidates are the quadratics through every triple of this many
        neighbours spread evenly over the window (120 triples for 10).

    Returns
    -------
    residuals : (N,) in m, signed along the window's median heading (positive: ahead of
        the motion); NaN for frames not ``ok``, with too few neighbours, or with
        supporters on one side only and none within ``window_s / 2`` (no extrapolation
        far outside the data).
    windows : (N,) the half-width of each frame's window, s (NaN where not ``ok``).
    The inputs are not modified.
    """
    t = np.asarray(t, dtype=float)
    xy = np.asarray(xy, dtype=float)
    heading = np.asarray(heading, dtype=float)
    if xy.shape != (t.size, 2) or heading.shape != t.shape or np.shape(ok) != t.shape:
        raise ValueError("t, xy, heading and ok must describe the same frames")
    ok = np.asarray(ok, dtype=bool) & np.isfinite(xy).all(axis=1) & np.isfinite(heading)
    out = np.full(t.shape, np.nan)
    win = np.full(t.shape, np.nan)
    idx = np.flatnonzero(ok)
    if idx.size > min_frames:
        res, w = _residuals(t[idx], xy[idx, 0].copy(), xy[idx, 1].copy(), heading[idx],
                            float(window_s), float(max(max_window_s, window_s)),
                            float(inlier_m), int(min_frames), int(anchors))  # fmt: skip
        out[idx] = res
        win[idx] = w
    return out, win


@njit(cache=True, nogil=True)
def _residuals(t: np.ndarray, x: np.ndarray, y: np.ndarray, h: np.ndarray,
               window_s: float, max_window_s: float, inlier_m: float, min_frames: int,
               anchors: int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    n = t.size
    out = np.full(n, np.nan)
    wins = np.full(n, np.nan)
    reach = 0.5 * window_s
    for i in range(n):
        r = _residual_at(t, x, y, h, i, window_s, inlier_m, reach, min_frames, anchors)
        w = window_s
        if math.isnan(r):
            # too few neighbours within window_s (a gap next to the frame): as far as the
            # min_frames-th neighbour on either side, where the trial has that many
            far = 0.0
            if i >= min_frames:
                far = max(far, t[i] - t[i - min_frames])
            if i + min_frames < n:
                far = max(far, t[i + min_frames] - t[i])
            wide = min(max_window_s, far)
            if wide > window_s:
                w = wide
                r = _residual_at(t, x, y, h, i, w, inlier_m * w / window_s, reach,
                                 min_frames, anchors)  # fmt: skip
        out[i] = r
        wins[i] = w
    return out, wins


@njit(cache=True, nogil=True)
def _residual_at(t: np.ndarray, x: np.ndarray, y: np.ndarray, h: np.ndarray, i: int,
                 w: float, tol: float, reach: float, min_frames: int, anchors: int
                 ) -> float:  # fmt: skip
    # frame i against the least-median quadratic of the others within w (NaN: not judged;
    # supporters on one side only must come within reach of it)
    lo = np.searchsorted(t, t[i] - w, side="left")
    hi = np.searchsorted(t, t[i] + w, side="right")
    m = hi - lo - 1
    if m < min_frames:
        return math.nan
    dt = np.empty(m)
    al = np.empty(m)
    s = np.empty(m)
    c = np.empty(m)
    k = 0
    for j in range(lo, hi):
        if j != i:
            s[k] = math.sin(h[j])
            c[k] = math.cos(h[j])
            dt[k] = t[j] - t[i]
            k += 1
    hh = math.atan2(np.median(s), np.median(c))
    ux, uy = math.cos(hh), math.sin(hh)
    k = 0
    for j in range(lo, hi):
        if j != i:
            al[k] = (x[j] - x[i]) * ux + (y[j] - y[i]) * uy
            k += 1
    na = min(anchors, m)
    anc = np.empty(na, dtype=np.int64)
    for q in range(na):
        anc[q] = int(round(q * (m - 1) / max(1, na - 1)))
    best = math.inf
    b0, b1, b2 = 0.0, 0.0, 0.0  # the winner: al = b0 + b1 (dt - t1) + b2 (dt - t1)(dt - t2)
    bt1, bt2 = 0.0, 0.0
    err = np.empty(m)
    half = m // 2  # the median: the (m // 2 + 1)-th smallest absolute residual
    for p in range(na):
        for q in range(p + 1, na):
            for r in range(q + 1, na):
                t1, t2, t3 = dt[anc[p]], dt[anc[q]], dt[anc[r]]
                if t1 == t2 or t2 == t3:
                    continue  # an anchor repeated (fewer neighbours than anchors)
                a1, a2, a3 = al[anc[p]], al[anc[q]], al[anc[r]]
                d12 = (a2 - a1) / (t2 - t1)
                c2 = ((a3 - a1) / (t3 - t1) - d12) / (t3 - t2)
                below = 0
                for j in range(m):
                    err[j] = abs(a1 + (dt[j] - t1) * (d12 + (dt[j] - t2) * c2) - al[j])
                    if err[j] < best:
                        below += 1
                if below <= half:
                    continue  # its median is not smaller than the best one's
                best = np.partition(err, half)[half]
                b0, b1, b2, bt1, bt2 = a1, d12, c2, t1, t2
    # least squares on the supporters (normal equations; |dt| <= w: well
    # conditioned), and how close the nearest one is in time
    N = np.zeros((3, 3))
    v = np.zeros(3)
    before = math.inf
    after = math.inf
    cnt = 0
    for j in range(m):
        e = abs(b0 + (dt[j] - bt1) * (b1 + (dt[j] - bt2) * b2) - al[j])
        if e <= tol:
            row = (1.0, dt[j], dt[j] * dt[j])
            for a in range(3):
                v[a] += row[a] * al[j]
                for b in range(3):
                    N[a, b] += row[a] * row[b]
            if dt[j] < 0:
                before = min(before, -dt[j])
            else:
                after = min(after, dt[j])
            cnt += 1
    one_sided = before == math.inf or after == math.inf
    if cnt < min_frames or (one_sided and min(before, after) > reach):
        return math.nan  # no extrapolation far outside the supporters
    coef = np.linalg.solve(N, v)
    return -coef[0]  # the frame sits at 0 along the track, the fit at coef[0]


def trajectory_outliers(opts: TrajectoryOptions, fps: float, quality: np.ndarray,
                        x0: np.ndarray, y0: np.ndarray, theta0: np.ndarray
                        ) -> dict[int, float]:  # fmt: skip
    """Flag (in place) the ``ok`` frames far along the track from their neighbours' motion.

    The last check, after every per-frame test and the glare recovery: the head-link
    positions ``x0, y0`` (m) of the ``ok`` frames against a least-median quadratic in
    time of the other ``ok`` frames within ``opts.window_s`` (a frame with too few of
    them: within a window reaching its 8th neighbour on each side, up to
    ``opts.max_window_s``, the tolerance scaled by the window;
    :func:`along_track_residuals`).  Returns ``{frame: residual in mm}`` of the frames
    flagged ``reflection``; nothing when ``opts.along_mm`` is 0.
    """
    tol = opts.along_mm * 1e-3
    if tol <= 0:
        return {}
    window = opts.window_s
    res, used = along_track_residuals(
        np.arange(quality.size) / fps, np.c_[x0, y0], theta0,
        quality == QUALITY_OK, window_s=window,
        max_window_s=opts.max_window_s, inlier_m=tol)  # fmt: skip
    # a window widened across a gap widens the tolerance with it; NaN: not tested
    bad = np.flatnonzero(np.abs(res) > tol * used / window)
    quality[bad] = QUALITY_REFLECTION
    return {int(i): round(float(res[i]) * 1e3, 1) for i in bad}
