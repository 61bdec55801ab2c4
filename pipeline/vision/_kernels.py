"""Numba kernels of the tracker: per-pixel work fused into single passes.

The throughput target (tracking at >= 0.8x the bare decoding speed) leaves well under a
millisecond per 1280x1024 frame for everything beyond decoding, so the per-pixel work
(foreground score, soft alpha, shadow and glare tests) is one fused loop over a small
region of interest instead of a dozen numpy temporaries.  All kernels release the GIL
(``nogil``) and are cached on disk.  The background statistics are in
:mod:`._kernels_stats`, the pose kernel in :mod:`._kernels_pose` (both re-exported here).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from pipeline.vision._kernels_pose import pose_core
from pipeline.vision._kernels_stats import stack_stats
from pipeline.vision.kernel_params import ForegroundParams, PoseGeometry, PoseResult, pack_prior

__all__ = ["contrast_washed", "fit_pixel_maps", "foreground", "gather_near", "grow_tail",
           "pick_blob", "pose_core", "rings", "stack_stats", "warm_up"]


@njit(cache=True, nogil=True)
def fit_pixel_maps(
    img: np.ndarray,
    alpha: np.ndarray,
    lev: np.ndarray,
    in2: np.ndarray,
    out2: np.ndarray,
    wy0: int,
    wx0: int,
    glare: np.ndarray,
    X: np.ndarray,
    Y: np.ndarray,
    cx: float,
    cy: float,
    radius: float,
    sat_level: float,
    near: np.ndarray,
    soft: np.ndarray,
    bad: np.ndarray,
) -> int:
    """Pixels of a region near a head and their soft coverage and visibility (one pass).

    Parameters
    ----------
    img : (h, w, 3) uint8
        the region of the frame.
    alpha, glare : (h, w)
        the pose kernel's soft alpha and glare classes.
    lev, in2, out2 : (wh, ww, 4), (wh, ww)
        local levels (outside mask, outside alpha, inside mask, inside alpha;
        box-filtered) and the inner / outer bands, over the blob's window, whose top-left
        corner is at row ``wy0``, column ``wx0`` of the region (outside it ``out2`` is 0:
        the window holds the blob dilated by 2 px).
    X, Y : (h, w) float32
        world coordinates of the pixel centres, m.
    cx, cy, radius : float
        the disk (world m) whose pixels are used.
    sat_level : float
        a pixel whose every channel is at least this bright is washed out.
    near, soft, bad : (h, w) outputs
        uint8 1 inside the disk; float32 soft coverage (1 inside the outline band, the
        locally re-scaled alpha in it, 0 outside); uint8 1 where not visible (washed out
        or glare-like).

    Returns
    -------
    int
        pixels inside the disk.
    """
    h, w = alpha.shape
    wh, ww = in2.shape
    r2 = radius * radius
    n = 0
    for y in range(h):
        for x in range(w):
            dx = X[y, x] - cx
            dy = Y[y, x] - cy
            if dx * dx + dy * dy < r2:
                near[y, x] = 1
                n += 1
            else:
                near[y, x] = 0
            m = min(img[y, x, 0], min(img[y, x, 1], img[y, x, 2]))
            bad[y, x] = 1 if (m >= sat_level or glare[y, x] > 0) else 0
            v = y - wy0
            u = x - wx0
            if not (0 <= v < wh and 0 <= u < ww):
                soft[y, x] = 0.0
            elif in2[v, u] > 0:
                soft[y, x] = 1.0
            elif out2[v, u] > 0:
                lo = lev[v, u, 1] / max(lev[v, u, 0], 1e-6) if lev[v, u, 0] > 0.02 else 0.0
                hi = lev[v, u, 3] / max(lev[v, u, 2], 1e-6) if lev[v, u, 2] > 0.02 else 1.0
                a = (alpha[y, x] - lo) / max(hi - lo, 0.3)
                soft[y, x] = min(max(a, 0.0), 1.0)
            else:
                soft[y, x] = 0.0
    return n


@njit(cache=True, nogil=True)
def gather_near(
    near: np.ndarray,
    soft: np.ndarray,
    bad: np.ndarray,
    X: np.ndarray,
    Y: np.ndarray,
    area: np.ndarray,
    n: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixels of ``near`` as flat arrays, in raster order (one pass).

    Replaces ``rows, cols = np.nonzero(near)`` and seven fancy-indexing gathers (with
    their dtype conversions) of the head-template pixels: ~0.2 ms per kept frame at
    1280x1024, where the disk covers most of the ROI.

    Parameters
    ----------
    near, bad : (h, w) uint8
        the pixels to take; not visible (grown glare / washed out).
    soft : (h, w) float32
        soft coverage.
    X, Y, area : (h, w) float32
        world coordinates and world area of the pixels.
    n : int
        number of nonzero pixels of ``near``.

    Returns
    -------
    (x, y, a, soft, valid, rows, cols)
        float32 x, y, area, soft coverage; bool ``bad == 0``; int16 row and column.
    """
    h, w = near.shape
    xo = np.empty(n, np.float32)
    yo = np.empty(n, np.float32)
    ao = np.empty(n, np.float32)
    so = np.empty(n, np.float32)
    vo = np.empty(n, np.bool_)
    ro = np.empty(n, np.int16)
    co = np.empty(n, np.int16)
    k = 0
    for y in range(h):
        for x in range(w):
            if near[y, x] == 0:
                continue
            xo[k] = X[y, x]
            yo[k] = Y[y, x]
            ao[k] = area[y, x]
            so[k] = soft[y, x]
            vo[k] = bad[y, x] == 0
            ro[k] = y
            co[k] = x
            k += 1
    return xo, yo, ao, so, vo, ro, co


@njit(cache=True, nogil=True)
def foreground(
    img: np.ndarray,
    bg: np.ndarray,
    madc: np.ndarray,
    madd: np.ndarray,
    d: np.ndarray,
    fish: np.ndarray,
    params: np.ndarray,
    alpha: np.ndarray,
    fg: np.ndarray,
    glare: np.ndarray,
) -> int:
    """Foreground classification and soft alpha of one region (one fused pass).

    Parameters
    ----------
    img : (h, w, 3) uint8
        the frame region (any strides: a low-resolution view ``frame[::s, ::s]`` works).
    bg, madc : (h, w, 3) float32
        background median and per-channel MAD over the sample frames.
    madd : (h, w) float32
        MAD of the samples projected on ``d``.
    d : (3,) float64
        learned contrast direction (fish minus background, whitened; unit length), or
        zeros before the appearance is known.
    fish : (3,) float64
        learned fish colour (BGR), used for the alpha scale ``(fish - bg) . d``.
    params : (11,) float64 (packed by :class:`~pipeline.vision.kernel_params.ForegroundParams`)
        ``sig0`` noise floor per channel (DN), ``sig0d`` noise floor along d,
        ``t_any`` threshold of the any-channel score, ``t_d`` threshold along d,
        ``a_bin`` minimum alpha for the d test, ``shadow_min`` lowest brightness ratio a
        shadow reaches, ``shadow_spread`` relative noise of the shadow model (compression,
        uneven light),
        ``glare_tau`` brightening of every channel (DN) that marks glare,
        ``glare_on`` (1/0), ``den_min`` smallest alpha scale (DN), ``veto_dark`` (1/0:
        the fish brightens some channel, so pixels darker in every channel are not fish
        for the d test).
    alpha, fg, glare : (h, w) outputs
        float32 soft alpha ``(img - bg) . d / (fish - bg) . d`` (unclipped); uint8 2 for
        clearly fish-like pixels, 1 for weakly fish-like ones by the any-channel test
        (half its threshold: grows the fin, which the contrast direction may miss), 0
        else; uint8 1 for glare-like pixels, 2 where alpha is undefined (the floor looks
        like the fish along d), 0 else.

    Returns
    -------
    int
        number of clearly fish-like pixels.

    Notes
    -----
    A pixel is fish-like when it differs from the background along the learned contrast
    direction by more than ``t_d`` robust standard deviations with alpha above
    ``a_bin`` (the 0.5-level silhouette), or when some channel differs by more than
    ``t_any`` robust standard deviations and the change is neither shadow-like
    (the floor times one common factor no lower than ``shadow_min``, within the noise)
    nor a brightening of every channel (caustics, glare; with ``glare_on``).  Glare-like
    pixels (every channel brighter by more than ``glare_tau``) are marked separately.
    The second test catches parts the contrast direction misses (a black fin on a yellow
    robot).  Robust standard
    deviations are ``1.4826 MAD`` plus the noise floor, so shimmering caustics and glare
    need a larger change.
    """
    sig0, sig0d, t_any, t_d, a_bin = params[0], params[1], params[2], params[3], params[4]
    shadow_min, shadow_spread, glare_tau = params[5], params[6], params[7]
    glare_on = params[8] > 0.5
    den_min = params[9]
    veto_dark = params[10] > 0.5
    h, w = img.shape[0], img.shape[1]
    d0, d1, d2 = d[0], d[1], d[2]
    f0, f1, f2 = fish[0], fish[1], fish[2]
    have_d = (d0 * d0 + d1 * d1 + d2 * d2) > 0.25
    half_any_lo = 0.5 * t_any * (1.0 - 1e-9)
    count = 0
    for y in range(h):
        for x in range(w):
            b0 = bg[y, x, 0]
            b1 = bg[y, x, 1]
            b2 = bg[y, x, 2]
            i0 = np.float32(img[y, x, 0])
            i1 = np.float32(img[y, x, 1])
            i2 = np.float32(img[y, x, 2])
            e0 = i0 - b0
            e1 = i1 - b1
            e2 = i2 - b2
            level = 0
            a = 0.0
            unknown = False
            if have_d:
                p = e0 * d0 + e1 * d1 + e2 * d2
                den = (f0 - b0) * d0 + (f1 - b1) * d1 + (f2 - b2) * d2
                if den < den_min:
                    # the floor here looks like the fish along d (a dark grid line under
                    # a dark robot): alpha is undefined, not large
                    unknown = True
                    den = den_min
                a = p / den
                darker = e0 < 0 and e1 < 0 and e2 < 0
                # a fish that brightens some channel (red, orange, yellow on blue) is
                # never darker in all three: such pixels are shadows or dark caustics
                if a > a_bin and not unknown and not (veto_dark and darker):
                    # (the score along d is needed only here: divided only here)
                    if p / (1.4826 * madd[y, x] + sig0d) > t_d:
                        level = 2
            alpha[y, x] = a
            # any-channel score z = max_c |e_c| / n_c.  Most pixels are floor, far below
            # half the threshold: a test by multiplication with a relative margin of
            # 1e-9 (rounding is ~1e-16) proves z <= t_any / 2 without the three
            # divisions (they were most of this kernel's time); otherwise z is computed
            # exactly as before, so the classification is unchanged.
            n0 = 1.4826 * madc[y, x, 0] + sig0
            n1 = 1.4826 * madc[y, x, 1] + sig0
            n2 = 1.4826 * madc[y, x, 2] + sig0
            ae0, ae1, ae2 = abs(e0), abs(e1), abs(e2)
            z = 0.0
            if ae0 > half_any_lo * n0 or ae1 > half_any_lo * n1 or ae2 > half_any_lo * n2:
                z = max(ae0 / n0, max(ae1 / n1, ae2 / n2))
            is_glare = False
            if z > 0.5 * t_any:
                if glare_on and e0 > 0 and e1 > 0 and e2 > 0:
                    # brighter in every channel: caustic or glare, never the fish (the
                    # learned fish is not brighter than the floor in all channels)
                    if z > t_any and min(e0, min(e1, e2)) > glare_tau:
                        is_glare = True
                elif level < 2:
                    # shadow: the floor times one common factor r (least squares), with
                    # residuals within the noise (a ratio test would be unstable in a
                    # dark channel); r no lower than the deepest shadow
                    shadow = False
                    bb = b0 * b0 + b1 * b1 + b2 * b2
                    if bb > 1.0:
                        r = (i0 * b0 + i1 * b1 + i2 * b2) / bb
                        if shadow_min <= r <= 1.05:
                            s0 = 1.4826 * madc[y, x, 0] + sig0 + shadow_spread * b0
                            s1 = 1.4826 * madc[y, x, 1] + sig0 + shadow_spread * b1
                            s2 = 1.4826 * madc[y, x, 2] + sig0 + shadow_spread * b2
                            q0 = (i0 - r * b0) / s0
                            q1 = (i1 - r * b1) / s1
                            q2 = (i2 - r * b2) / s2
                            if q0 * q0 + q1 * q1 + q2 * q2 < 9.0:
                                shadow = True
                    if not shadow:
                        level = max(level, 2 if z > t_any else 1)
            fg[y, x] = level
            glare[y, x] = 1 if is_glare else (2 if unknown else 0)
            if level == 2:
                count += 1
    return count


@njit(cache=True, nogil=True)
def pick_blob(
    stats: np.ndarray, cents: np.ndarray, min_area: float, use_prior: bool, px: float, py: float
) -> tuple[int, int]:
    """The fish's component among the labelled blobs of a ROI.

    Among the components (labels >= 1) of at least ``min_area`` pixels: with a
    prediction ``(px, py)``, the one with the lowest ``distance - 0.5 sqrt(area)``
    (nearest, but never a speck when a fish-sized blob is near); without, the largest;
    the first such label on ties.  The same values and tie-breaking as the numpy
    expressions it replaces (a dozen small-array operations, ~35 us per frame).

    Parameters
    ----------
    stats, cents
        ``cv2.connectedComponentsWithStats`` statistics and centroids.
    min_area : float
        smallest area considered.
    use_prior : bool
        whether ``(px, py)`` (ROI px) is a prediction.

    Returns
    -------
    (k, n_big) : (int, int)
        the chosen label (0 when none) and the number of components considered.
    """
    k = 0
    n_big = 0
    best = np.inf
    for i in range(1, stats.shape[0]):
        a = float(stats[i, 4])
        if not a >= min_area:
            continue
        n_big += 1
        if use_prior:
            score = math.hypot(cents[i, 0] - px, cents[i, 1] - py) - 0.5 * math.sqrt(a)
            if k == 0 or score < best:
                best = score
                k = i
        elif k == 0 or a > best:
            best = a
            k = i
    return k, n_big


@njit(cache=True, nogil=True)
def grow_tail(
    weak: np.ndarray, solid: np.ndarray, oy: int, ox: int, tail: np.ndarray
) -> tuple[int, int, int, int]:
    """The blob grown by the weakly fish-like pixels 8-connected to it (a faint fin).

    Same pixels as labelling ``weak | solid`` (8-connectivity) and keeping the component
    that holds the blob: the blob is 8-connected, so it lies in one component, and a
    flood fill from one of its pixels visits only that component (~the fish's pixels)
    instead of labelling the whole region (it cost a ``cv2.connectedComponents`` and
    two full-region comparisons, ~75 us per frame at 1280x1024; this scanline fill
    ~15 us).

    Parameters
    ----------
    weak : (h, w) uint8
        weakly fish-like pixels (closed), over the region.
    solid : (sh, sw) uint8
        the hole-free blob, in its bounding box, whose top-left corner is at row ``oy``,
        column ``ox`` of the region; it must hold at least one pixel.
    tail : (h, w) uint8 output
        1 on the grown blob, 0 elsewhere.

    Returns
    -------
    (y0, x0, y1, x1) : (int, int, int, int)
        bounding box of the grown blob in the region (end exclusive).
    """
    h, w = weak.shape
    sh, sw = solid.shape
    # tail as a state map: 0 not set, 1 set (weak or blob) not yet reached, 2 reached
    for y in range(h):
        for x in range(w):
            tail[y, x] = 1 if weak[y, x] > 0 else 0
    sy0, sx0 = -1, -1
    for y in range(sh):
        for x in range(sw):
            if solid[y, x] > 0:
                tail[y + oy, x + ox] = 1
                if sy0 < 0:
                    sy0, sx0 = y + oy, x + ox
    # scanline flood fill (8-connectivity) from one blob pixel: whole runs of a row are
    # filled at once, and the rows above and below are scanned over the run's extent
    # +-1 for the runs to continue from (a per-pixel fill that tested all 8 neighbours
    # of every pixel was 4x slower)
    stack = np.empty(2 * h * w + 2, np.int64)  # a pixel is pushed at most from above and below
    top = 0
    if sy0 >= 0:
        stack[0] = sy0 * w + sx0
        top = 1
    by0, bx0, by1, bx1 = h, w, 0, 0
    while top > 0:
        top -= 1
        q = stack[top]
        y = q // w
        x = q - y * w
        if tail[y, x] != 1:
            continue
        xl = x
        while xl > 0 and tail[y, xl - 1] == 1:
            xl -= 1
        xr = x
        while xr + 1 < w and tail[y, xr + 1] == 1:
            xr += 1
        for xx in range(xl, xr + 1):
            tail[y, xx] = 2
        by0 = min(by0, y)
        by1 = max(by1, y + 1)
        bx0 = min(bx0, xl)
        bx1 = max(bx1, xr + 1)
        for ny in (y - 1, y + 1):
            if ny < 0 or ny >= h:
                continue
            xx = max(0, xl - 1)
            xe = min(w - 1, xr + 1)
            while xx <= xe:
                if tail[ny, xx] == 1:
                    stack[top] = ny * w + xx
                    top += 1
                    while xx <= xe and tail[ny, xx] == 1:
                        xx += 1
                else:
                    xx += 1
    for y in range(h):
        for x in range(w):
            tail[y, x] = 1 if tail[y, x] == 2 else 0
    return by0, bx0, by1, bx1


@njit(cache=True, nogil=True)
def rings(
    alpha: np.ndarray,
    out2: np.ndarray,
    out4: np.ndarray,
    in2: np.ndarray,
    in4: np.ndarray,
    glare: np.ndarray,
    out: np.ndarray,
) -> None:
    """Masks and masked alpha of the rings just outside / just inside the outline band.

    ``out[..., 0]`` = ring 2-4 px outside the silhouette (glare excluded), ``out[..., 1]``
    = alpha on it; ``out[..., 2:4]`` the same 2-4 px inside.  Box-filtering the four
    channels and dividing gives the local outside / inside alpha levels (normalised
    convolution).
    """
    h, w = alpha.shape
    for y in range(h):
        for x in range(w):
            ok = glare[y, x] == 0
            mo = 1.0 if (ok and out4[y, x] > 0 and out2[y, x] == 0) else 0.0
            mi = 1.0 if (ok and in2[y, x] > 0 and in4[y, x] == 0) else 0.0
            out[y, x, 0] = mo
            out[y, x, 1] = mo * alpha[y, x]
            out[y, x, 2] = mi
            out[y, x, 3] = mi * alpha[y, x]


@njit(cache=True, nogil=True)
def contrast_washed(
    img: np.ndarray,
    med: np.ndarray,
    madd: np.ndarray,
    alpha: np.ndarray,
    solid: np.ndarray,
    in2: np.ndarray,
    out4: np.ndarray,
    X: np.ndarray,
    Y: np.ndarray,
    fish: np.ndarray,
    d: np.ndarray,
    sig0d: float,
    cx: float,
    cy: float,
    ux: float,
    uy: float,
    front_min: float,
    sat_level: float,
) -> tuple[float, float]:
    """Contrast of the covered pixels and washed-out fraction of the head's ring (one pass).

    Fuses two reductions of :func:`pipeline.vision.pose.measure_frame` that were a dozen
    numpy temporaries and fancy-indexing gathers (~0.3 ms per frame at 1280x1024, as much
    as the foreground kernel):

    * contrast: mean over the pixels of ``in2`` (the blob eroded by 2 px) of
      ``alpha (fish - med) . d / (1.4826 madd + sig0d)``, the fish-floor difference along
      ``d`` in robust floor sigmas; NaN without such pixels.
    * washed fraction: the ring 2-4 px outside the blob (``out4`` = the blob dilated by
      the 9x9 ellipse, minus the blob dilated by the 3x3 cross), restricted to its front
      part, ``(X - cx) ux + (Y - cy) uy >= front_min``; the fraction of those pixels
      whose every channel is at least ``sat_level`` in the frame and at least
      ``sat_level - 15`` in the background median; 0 without such pixels.

    Parameters
    ----------
    img : (h, w, 3) uint8
        the frame region.
    med : (h, w, 3) float32
        background median.
    madd : (h, w) float32
        background MAD along ``d``.
    alpha : (h, w) float32
        soft alpha.
    solid, in2, out4 : (h, w) uint8
        the hole-free blob, eroded by the 5x5 ellipse, dilated by the 9x9 ellipse.
    X, Y : (h, w) float32
        world coordinates of the pixel centres, m.
    fish, d : (3,) float64
        learned fish colour and contrast direction.
    sig0d : float
        noise floor along ``d``, DN.
    cx, cy, ux, uy : float
        head-window centroid and axis, world.
    front_min : float
        lowest position along the axis of the ring's front part, m.
    sat_level : float
        brightness of a washed-out pixel, DN.

    Returns
    -------
    (contrast, washed) : (float, float)

    Notes
    -----
    Why the washed-out ring: a saturated specular hotspot makes the fish and the floor
    equally white, so the part of the robot under it is not seen and the silhouette ends
    at the hotspot's edge (the nose vanishes first as the robot swims in).  The ring
    around the front half of the head window is then white where the body continues
    under the glare.  Requiring the background median to be nearly as white too keeps
    to lasting hotspots (glare that comes and goes is found by the brightening test of
    :func:`foreground`).

    The arithmetic follows the numpy expressions it replaces: the front test in float32
    (float32 coordinates with Python-float operands, NumPy 2 promotion), the contrast
    terms in float64 (the sum is sequential, numpy's mean pairwise: they differ in the
    last bits; the contrast is only reported).
    """
    h, w = alpha.shape
    f0, f1, f2 = fish[0], fish[1], fish[2]
    d0, d1, d2 = d[0], d[1], d[2]
    cx32, cy32 = np.float32(cx), np.float32(cy)
    ux32, uy32 = np.float32(ux), np.float32(uy)
    fm32 = np.float32(front_min)
    k32 = np.float32(1.4826)
    med_min = sat_level - 15.0
    csum = 0.0
    nc = 0
    n_front = 0
    n_white = 0
    for y in range(h):
        for x in range(w):
            if in2[y, x] > 0:
                den = (f0 - med[y, x, 0]) * d0 + (f1 - med[y, x, 1]) * d1 + (f2 - med[y, x, 2]) * d2
                noise = np.float64(k32 * madd[y, x]) + sig0d
                csum += (alpha[y, x] * den) / noise
                nc += 1
            if out4[y, x] == 0 or solid[y, x] > 0:
                continue
            # outside the 3x3-cross dilation of the blob (solid and its 4 neighbours)
            if y > 0 and solid[y - 1, x] > 0:
                continue
            if y + 1 < h and solid[y + 1, x] > 0:
                continue
            if x > 0 and solid[y, x - 1] > 0:
                continue
            if x + 1 < w and solid[y, x + 1] > 0:
                continue
            s = (X[y, x] - cx32) * ux32 + (Y[y, x] - cy32) * uy32
            if not s >= fm32:
                continue
            n_front += 1
            mi = min(img[y, x, 0], min(img[y, x, 1], img[y, x, 2]))
            mm = min(med[y, x, 0], min(med[y, x, 1], med[y, x, 2]))
            if mi >= sat_level and mm >= med_min:
                n_white += 1
    contrast = csum / nc if nc > 0 else np.nan
    washed = n_white / n_front if n_front > 0 else 0.0
    return contrast, washed


def warm_up() -> None:
    """Load (or compile) every kernel once on tiny inputs, with the real array layouts.

    The first call of a cached numba kernel in a process loads its machine code (a few
    tenths of a second in all); doing it up front keeps that one-off cost out of the
    timing of the first video.  The inputs are slices of larger arrays, as in real use,
    so that the same specialisations are loaded.
    """
    big3u = np.zeros((8, 8, 3), np.uint8)
    big3f = np.zeros((8, 8, 3), np.float32)
    big1f = np.ones((8, 8), np.float32)
    img, med, madd = big3u[:4, :4], big3f[:4, :4], big1f[:4, :4]
    f1 = np.zeros((4, 4), np.float32)
    u1 = np.zeros((4, 4), np.uint8)
    d = np.array([0.6, 0.6, 0.5])
    n16 = np.zeros((8, 8), np.int16)
    stack_stats(np.zeros((3, 4, 4, 3), np.uint8), np.full((3, 4, 4), 2, np.uint8), d, 1,
                big3f[:4, :4], big3f[:4, :4], big1f[:4, :4], n16[:4, :4])  # fmt: skip
    params = ForegroundParams(noise_floor=2.0, noise_floor_d=2.0, t_any=5.0, t_d=4.0,
                              a_bin=0.5, shadow_min=0.4, shadow_spread=0.04, glare_tau=25.0,
                              glare_on=True, den_min=3.0, veto_dark=False).pack()
    fish = np.zeros(3)
    # ROI call (slices of the frame, or a binned copy) and low-resolution call (strided
    # view, whole arrays)
    foreground(img, med, med, madd, d, fish, params, f1.copy(), u1.copy(), u1.copy())
    foreground(img.copy(), med, med, madd, d, fish, params, f1.copy(), u1.copy(), u1.copy())
    foreground(big3u[::2, ::2], big3f[:4, :4].copy(), big3f[:4, :4].copy(), big1f[:4, :4].copy(),
               d, fish, params, f1.copy(), u1.copy(), u1.copy())  # fmt: skip
    lev = np.zeros((4, 4, 4), np.float32)
    ones = np.ones((4, 4), np.uint8)
    # the blob's window: alpha, glare and the grown blob are views of ROI-sized arrays
    f1w, u1w = np.zeros((6, 6), np.float32)[1:5, 1:5], np.zeros((6, 6), np.uint8)[1:5, 1:5]
    rings(f1w, u1, u1, u1, u1, u1w, lev)
    try:  # the machine code is loaded at dispatch; the degenerate input may not run through
        pose_core(f1w + 1, ones, ones, ones, u1w, lev, u1w, big1f[:4, :4], big1f[:4, :4],
                  big1f[:4, :4], pack_prior(None, None),
                  PoseGeometry(mpp=0.01, head_cut_m=0.1, head_length_m=0.35, mid_length_m=0.09,
                               fin_length_m=0.11, nose_offset_m=0.15).pack(),
                  np.zeros((8, 3), np.float32), PoseResult.buffer())  # fmt: skip
    except ZeroDivisionError:
        pass
    for crop in (img, img.copy()):  # a frame's crop (view) or the lead's C-contiguous crop
        contrast_washed(crop[:3, :3], med[:3, :3], madd[:3, :3], f1w[:3, :3], u1[:3, :3],
                        u1[:3, :3], u1[:3, :3], big1f[:3, :3], big1f[:3, :3], fish, d, 2.0, 0.0,
                        0.0, 1.0, 0.0, -0.07, 235.0)  # fmt: skip
        fit_pixel_maps(crop, f1, lev, u1, u1, 0, 0, u1, big1f[:4, :4], big1f[:4, :4], 0.0, 0.0,
                       1.0, 235.0, u1.copy(), f1.copy(), u1.copy())  # fmt: skip
    grow_tail(u1, ones, 0, 0, np.empty((4, 4), np.uint8))
    gather_near(ones, f1, u1, big1f[:4, :4], big1f[:4, :4], big1f[:4, :4], 16)
    pick_blob(np.ones((3, 5), np.int32), np.ones((3, 2)), 1.0, True, 0.0, 0.0)
    # the head-template fit's kernels (pipeline.vision.template), with the tracker's
    # float32 pixel arrays
    from pipeline.vision.template import FitPixels, HeadTemplate

    tpl = HeadTemplate(0.01)
    xs = np.linspace(-0.1, 0.1, 30).astype(np.float32)
    X, Y = (a.ravel() for a in np.meshgrid(xs, xs))
    px = FitPixels(x=X, y=Y, w=np.ones_like(X), soft=(np.abs(Y) < 0.04).astype(np.float32),
                   valid=np.ones(X.size, bool))  # fmt: skip
    for _ in range(12):
        tpl.add(px, 0.0, 0.0, 1.0, 0.0)
    tpl.fit(px, (0.0, 0.0, 1.0, 0.0))
