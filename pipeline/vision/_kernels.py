"""Numba kernels of the tracker: per-pixel work fused into single passes.

The throughput target (tracking at >= 0.8x the bare decoding speed) leaves well under a
millisecond per 1280x1024 frame for everything beyond decoding, so the per-pixel work
(foreground score, soft alpha, shadow and glare tests) is one fused loop over a small
region of interest instead of a dozen numpy temporaries.  All kernels release the GIL
(``nogil``) and are cached on disk.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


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
def _rank_sort(src: np.ndarray, n: int, dst: np.ndarray) -> None:
    """Stable sort of ``src[:n]`` into ``dst[:n]`` by counting ranks.

    The rank of ``src[i]`` is the number of values before it that are ``<=`` it plus
    the number after it that are ``<`` it: equal values keep their order, so ``dst`` is
    exactly what a stable insertion sort gives (the order of ``-0.0`` and ``0.0``
    included).  O(n^2) comparisons, but without data-dependent branches: for the
    ~15 background samples it is 1.5x faster than insertion sort, whose inner loop
    mispredicts on noisy data (measured 74 vs 112 ns per 15 values).
    """
    for i in range(n):
        v = src[i]
        r = 0
        for j in range(i):
            r += src[j] <= v
        for j in range(i + 1, n):
            r += src[j] < v
        dst[r] = v


@njit(cache=True, nogil=True)
def _sort15(src: np.ndarray, dst: np.ndarray) -> None:
    """Sort 15 values (``src[:15]`` into ``dst[:15]``) with a fixed sorting network.

    The tracker's default background has 15 samples, and a pixel away from the fish
    uses all of them: this is the common case of :func:`stack_stats`.  The network is
    Batcher's odd-even merge sort for 16 inputs without the comparators touching the
    16th input (a +inf there would never move, so they are no-ops): 59 compare-exchange
    steps, each a branch-free min / max on values held in registers -- 19 ns per sort
    against 74 ns for :func:`_rank_sort` and 112 ns for insertion sort (measured on
    noisy-floor values).  It was checked to sort all 2^15 0-1 inputs (0-1 principle).
    The sorted values are the same as any sort's (a min / max network may order -0.0 and
    0.0 differently, which changes no median or MAD value).
    """
    v0 = src[0]
    v1 = src[1]
    v2 = src[2]
    v3 = src[3]
    v4 = src[4]
    v5 = src[5]
    v6 = src[6]
    v7 = src[7]
    v8 = src[8]
    v9 = src[9]
    v10 = src[10]
    v11 = src[11]
    v12 = src[12]
    v13 = src[13]
    v14 = src[14]
    v0, v1 = min(v0, v1), max(v0, v1)
    v2, v3 = min(v2, v3), max(v2, v3)
    v0, v2 = min(v0, v2), max(v0, v2)
    v1, v3 = min(v1, v3), max(v1, v3)
    v1, v2 = min(v1, v2), max(v1, v2)
    v4, v5 = min(v4, v5), max(v4, v5)
    v6, v7 = min(v6, v7), max(v6, v7)
    v4, v6 = min(v4, v6), max(v4, v6)
    v5, v7 = min(v5, v7), max(v5, v7)
    v5, v6 = min(v5, v6), max(v5, v6)
    v0, v4 = min(v0, v4), max(v0, v4)
    v2, v6 = min(v2, v6), max(v2, v6)
    v2, v4 = min(v2, v4), max(v2, v4)
    v1, v5 = min(v1, v5), max(v1, v5)
    v3, v7 = min(v3, v7), max(v3, v7)
    v3, v5 = min(v3, v5), max(v3, v5)
    v1, v2 = min(v1, v2), max(v1, v2)
    v3, v4 = min(v3, v4), max(v3, v4)
    v5, v6 = min(v5, v6), max(v5, v6)
    v8, v9 = min(v8, v9), max(v8, v9)
    v10, v11 = min(v10, v11), max(v10, v11)
    v8, v10 = min(v8, v10), max(v8, v10)
    v9, v11 = min(v9, v11), max(v9, v11)
    v9, v10 = min(v9, v10), max(v9, v10)
    v12, v13 = min(v12, v13), max(v12, v13)
    v12, v14 = min(v12, v14), max(v12, v14)
    v13, v14 = min(v13, v14), max(v13, v14)
    v8, v12 = min(v8, v12), max(v8, v12)
    v10, v14 = min(v10, v14), max(v10, v14)
    v10, v12 = min(v10, v12), max(v10, v12)
    v9, v13 = min(v9, v13), max(v9, v13)
    v11, v13 = min(v11, v13), max(v11, v13)
    v9, v10 = min(v9, v10), max(v9, v10)
    v11, v12 = min(v11, v12), max(v11, v12)
    v13, v14 = min(v13, v14), max(v13, v14)
    v0, v8 = min(v0, v8), max(v0, v8)
    v4, v12 = min(v4, v12), max(v4, v12)
    v4, v8 = min(v4, v8), max(v4, v8)
    v2, v10 = min(v2, v10), max(v2, v10)
    v6, v14 = min(v6, v14), max(v6, v14)
    v6, v10 = min(v6, v10), max(v6, v10)
    v2, v4 = min(v2, v4), max(v2, v4)
    v6, v8 = min(v6, v8), max(v6, v8)
    v10, v12 = min(v10, v12), max(v10, v12)
    v1, v9 = min(v1, v9), max(v1, v9)
    v5, v13 = min(v5, v13), max(v5, v13)
    v5, v9 = min(v5, v9), max(v5, v9)
    v3, v11 = min(v3, v11), max(v3, v11)
    v7, v11 = min(v7, v11), max(v7, v11)
    v3, v5 = min(v3, v5), max(v3, v5)
    v7, v9 = min(v7, v9), max(v7, v9)
    v11, v13 = min(v11, v13), max(v11, v13)
    v1, v2 = min(v1, v2), max(v1, v2)
    v3, v4 = min(v3, v4), max(v3, v4)
    v5, v6 = min(v5, v6), max(v5, v6)
    v7, v8 = min(v7, v8), max(v7, v8)
    v9, v10 = min(v9, v10), max(v9, v10)
    v11, v12 = min(v11, v12), max(v11, v12)
    v13, v14 = min(v13, v14), max(v13, v14)
    dst[0] = v0
    dst[1] = v1
    dst[2] = v2
    dst[3] = v3
    dst[4] = v4
    dst[5] = v5
    dst[6] = v6
    dst[7] = v7
    dst[8] = v8
    dst[9] = v9
    dst[10] = v10
    dst[11] = v11
    dst[12] = v12
    dst[13] = v13
    dst[14] = v14


#: the comparators of :func:`_sort15`, for the pixel-parallel version in :func:`_batch15`
_NET15 = np.array(
    [
        (0, 1), (2, 3), (0, 2), (1, 3), (1, 2), (4, 5), (6, 7), (4, 6), (5, 7), (5, 6), (0, 4),
        (2, 6), (2, 4), (1, 5), (3, 7), (3, 5), (1, 2), (3, 4), (5, 6), (8, 9), (10, 11), (8, 10),
        (9, 11), (9, 10), (12, 13), (12, 14), (13, 14), (8, 12), (10, 14), (10, 12), (9, 13),
        (11, 13), (9, 10), (11, 12), (13, 14), (0, 8), (4, 12), (4, 8), (2, 10), (6, 14), (6, 10),
        (2, 4), (6, 8), (10, 12), (1, 9), (5, 13), (5, 9), (3, 11), (7, 11), (3, 5), (7, 9),
        (11, 13), (1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12), (13, 14),
    ],
    np.int64,
)


@njit(cache=True, nogil=True)
def _net_rows(V: np.ndarray, P: int) -> None:
    # the sorting network applied to the columns of V[:15, :P] at once: each
    # compare-exchange is a min / max of two rows, a loop over pixels that LLVM turns
    # into SIMD instructions (16 float32 or 8 float64 pixels per instruction)
    for t in range(_NET15.shape[0]):
        i = _NET15[t, 0]
        j = _NET15[t, 1]
        for q in range(P):
            a = V[i, q]
            b = V[j, q]
            V[i, q] = min(a, b)
            V[j, q] = max(a, b)


@njit(cache=True, nogil=True)
def _mad_rows(V: np.ndarray, P: int, out: np.ndarray) -> None:
    """MAD of each column of ``V[:15, :P]`` (sorted columns), into ``out[:P]`` (float64).

    The deviations from the median ``m = V[7]`` are two sorted runs, ``A_i = m - V[7 - i]``
    and ``B_j = V[7 + j] - m`` (i, j = 1..7), plus the median's own 0; the MAD, the 8th
    smallest deviation, is the 7th smallest of the union of the runs, which is
    ``min over i = 0..7 of max(A_i, B_(7 - i))`` (A_0 = B_0 = -inf) -- the k-th order
    statistic of two sorted lists.  15 branch-free min / max per pixel instead of
    sorting the deviations; the same values (the same float64 differences, selected).
    """
    for q in range(P):
        out[q] = np.float64(V[14, q]) - np.float64(V[7, q])  # i = 0
    for i in range(1, 7):
        for q in range(P):
            m = np.float64(V[7, q])
            out[q] = min(out[q], max(m - np.float64(V[7 - i, q]), np.float64(V[14 - i, q]) - m))
    for q in range(P):
        out[q] = min(out[q], np.float64(V[7, q]) - np.float64(V[0, q]))  # i = 7


@njit(cache=True, nogil=True)
def _batch15(
    stack: np.ndarray,
    y: int,
    xs: np.ndarray,
    P: int,
    d: np.ndarray,
    out_med: np.ndarray,
    out_madc: np.ndarray,
    out_madd: np.ndarray,
    V: np.ndarray,
    U: np.ndarray,
    M: np.ndarray,
    Pj: np.ndarray,
) -> None:
    """:func:`stack_stats` of the pixels ``xs[:P]`` of row ``y`` that use all 15 samples.

    The same arithmetic as the per-pixel path (sorting network, median = 8th value, MAD =
    8th smallest deviation computed in float64 (:func:`_mad_rows`), projections
    accumulated in float32 channel by channel), but pixel-parallel: the values of the P
    pixels are laid out as rows
    ``V[k, :P]`` (sample k) and every step is a loop over pixels.  Far from the fish,
    where every sample is free, this is almost every pixel of a tile.
    """
    for k in range(15):
        for q in range(P):
            Pj[k, q] = 0.0
    for c in range(3):
        dc = d[c]
        for k in range(15):
            for q in range(P):
                v = np.float32(stack[k, y, xs[q], c])
                V[k, q] = v
                U[k, q] = v
        _net_rows(V, P)
        _mad_rows(V, P, M)
        for q in range(P):
            out_med[y, xs[q], c] = V[7, q]
            out_madc[y, xs[q], c] = M[q]
        for k in range(15):
            for q in range(P):
                Pj[k, q] += (U[k, q] - np.float64(V[7, q])) * dc
    _net_rows(Pj, P)
    _mad_rows(Pj, P, M)
    for q in range(P):
        out_madd[y, xs[q]] = M[q]


@njit(cache=True, nogil=True)
def _mad15(buf: np.ndarray, med: float, dev: np.ndarray, dsort: np.ndarray) -> float:
    """MAD of 15 sorted values with median ``med``: the 8th smallest ``|v - med|``.

    The same value as :func:`_mad_of_sorted` (the same differences, computed in float64,
    and for an odd count the middle one: ``0.5 (v + v) = v`` exactly), but branch-free:
    the deviations go through the sorting network instead of the two-pointer walk, whose
    comparisons mispredict on noisy samples.
    """
    for i in range(15):
        dev[i] = abs(buf[i] - med)
    _sort15(dev, dsort)
    return dsort[7]


@njit(cache=True, nogil=True)
def _median_of_sorted(buf: np.ndarray, n: int) -> float:
    if n % 2 == 1:
        return buf[n // 2]
    return 0.5 * (buf[n // 2 - 1] + buf[n // 2])


@njit(cache=True, nogil=True)
def _mad_of_sorted(buf: np.ndarray, n: int, med: float) -> float:
    """Median absolute deviation of sorted values, without a second sort.

    The absolute deviations in increasing order are met by walking outwards from the
    median with two pointers (a merge of the left and right halves).
    """
    # first index with value >= med
    hi = 0
    while hi < n and buf[hi] < med:
        hi += 1
    lo = hi - 1
    k_lo = (n - 1) // 2
    k_hi = n // 2
    a = 0.0
    b = 0.0
    for k in range(k_hi + 1):
        if lo < 0:
            v = buf[hi] - med
            hi += 1
        elif hi >= n:
            v = med - buf[lo]
            lo -= 1
        elif med - buf[lo] <= buf[hi] - med:
            v = med - buf[lo]
            lo -= 1
        else:
            v = buf[hi] - med
            hi += 1
        if k == k_lo:
            a = v
        if k == k_hi:
            b = v
    return 0.5 * (a + b)


@njit(cache=True, nogil=True)
def stack_stats(
    stack: np.ndarray,
    valid: np.ndarray,
    d: np.ndarray,
    min_valid: int,
    out_med: np.ndarray,
    out_madc: np.ndarray,
    out_madd: np.ndarray,
    out_n: np.ndarray,
) -> None:
    """Per-pixel temporal median and MAD of a stack of frames, skipping masked samples.

    Parameters
    ----------
    stack : (N, h, w, 3) uint8
        sample frames.
    valid : (N, h, w) uint8
        per sample and pixel: 2 = background, 1 = near the fish (its shadow may be
        there: used only when fewer than ``min_valid`` samples are 2), 0 = the fish.
    d : (3,) float64
        contrast direction; ``out_madd`` is the MAD of the samples projected on it.
    min_valid : int
        fewer free samples than this: the near-fish ones are added; no usable sample at
        all (``out_n`` = -1, an uncertain background): the least fish-like sample along
        ``d``, or every sample before ``d`` is known.
    out_med, out_madc : (h, w, 3) float32
        median and MAD per channel.
    out_madd : (h, w) float32
        MAD of ``(x - median) . d``.
    out_n : (h, w) int16
        samples used (-1: none was usable, all used).

    Notes
    -----
    Cost (the tracker's 15 samples; tiles are computed lazily where the fish swims, so
    this runs during tracking): a pixel that uses all 15 samples (most of them, ~80 %
    on the default trials) goes to :func:`_batch15`, one row's such pixels at once,
    through a fixed sorting network whose compare-exchanges are SIMD loops over the
    pixels; the others are sorted one by one (network padded with +inf for fewer than
    15, rank sort for more).  Median and MAD are order statistics, so every path gives
    the values of a plain sort (tested against the former insertion-sort kernel); on
    the 121 calls of one default trial the kernel went from 474 to 155 ns per pixel.
    """
    N, h, w = stack.shape[0], stack.shape[1], stack.shape[2]
    raw = np.empty(N, np.float32)  # gathered samples, in sample order
    buf = np.empty(N, np.float32)  # ... sorted
    idx = np.empty(N, np.int64)
    proj = np.empty(N, np.float32)
    dev = np.empty(15, np.float64)
    dsort = np.empty(15, np.float64)
    pad = np.empty(15, np.float32)  # [:n] the samples, then +inf
    buf15 = np.empty(15, np.float32)
    # the pixel-parallel path for pixels using all of 15 samples (see _batch15)
    xs15 = np.empty(w, np.int64)
    V = np.empty((15, w), np.float32)
    U = np.empty((15, w), np.float32)
    M = np.empty(w, np.float64)
    Pj = np.empty((15, w), np.float32)
    for y in range(h):
        P = 0
        for x in range(w):
            # samples in order of preference: free (2), near the fish (1), fish (0)
            n = 0
            for k in range(N):
                if valid[k, y, x] >= 2:
                    idx[n] = k
                    n += 1
            if n < min_valid:
                for k in range(N):
                    if valid[k, y, x] == 1:
                        idx[n] = k
                        n += 1
            if n == 15 and N == 15:
                # every sample: the same multiset whatever the order
                out_n[y, x] = 15
                xs15[P] = x
                P += 1
                continue
            if n >= 1:
                out_n[y, x] = n
            else:
                out_n[y, x] = -1
                if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > 0.25:
                    # the fish was here in every sample (it rested): the least fish-like
                    # sample along d is the best guess of the floor (where the fish's edge
                    # moved a little it is the floor; inside, the blob's hole is filled)
                    best = 0
                    best_p = 1e30
                    for k in range(N):
                        pk = (stack[k, y, x, 0] * d[0] + stack[k, y, x, 1] * d[1]
                              + stack[k, y, x, 2] * d[2])
                        if pk < best_p:
                            best_p = pk
                            best = k
                    idx[0] = best
                    n = 1
                else:
                    for k in range(N):
                        idx[k] = k
                    n = N
            for k in range(n):
                proj[k] = 0.0
            for c in range(3):
                for k in range(n):
                    raw[k] = stack[idx[k], y, x, c]
                if n == 15:
                    _sort15(raw, buf)
                    med = np.float64(buf[7])
                    out_madc[y, x, c] = _mad15(buf, med, dev, dsort)
                elif n < 15:
                    # fewer samples: the network on the values padded with +inf (they
                    # stay at the end), then the general median / MAD of the first n
                    for k in range(15):
                        pad[k] = raw[k] if k < n else np.inf
                    _sort15(pad, buf15)
                    med = _median_of_sorted(buf15, n)
                    out_madc[y, x, c] = _mad_of_sorted(buf15, n, med)
                else:
                    _rank_sort(raw, n, buf)
                    med = _median_of_sorted(buf, n)
                    out_madc[y, x, c] = _mad_of_sorted(buf, n, med)
                out_med[y, x, c] = med
                for k in range(n):
                    proj[k] += (raw[k] - med) * d[c]
            if n == 15:
                _sort15(proj, buf)
                out_madd[y, x] = _mad15(buf, np.float64(buf[7]), dev, dsort)
            elif n < 15:
                for k in range(15):
                    pad[k] = proj[k] if k < n else np.inf
                _sort15(pad, buf15)
                pm = _median_of_sorted(buf15, n)
                out_madd[y, x] = _mad_of_sorted(buf15, n, pm)
            else:
                _rank_sort(proj, n, buf)
                pm = _median_of_sorted(buf, n)
                out_madd[y, x] = _mad_of_sorted(buf, n, pm)
        if P > 0:
            _batch15(stack, y, xs15, P, d, out_med, out_madc, out_madd, V, U, M, Pj)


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
    params : (11,) float64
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


@njit(cache=True, nogil=True, inline="always")
def _dist(dx: float, dy: float) -> float:
    # sqrt(dx^2 + dy^2) for the per-pixel distance tests of the fin-tip search: libm's
    # hypot (overflow-safe, ~40 cycles) cost more than the rest of those loops; the
    # distances here are < 1 m, and the two differ by at most an ulp (1e-16 m), which
    # moves a pixel across a threshold only when it lies that close to it
    return math.sqrt(dx * dx + dy * dy)


@njit(cache=True, nogil=True)
def _axis(sxx: float, syy: float, sxy: float) -> tuple[float, float]:
    ang = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    return np.cos(ang), np.sin(ang)


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _window_moments(
    xs: np.ndarray,
    ys: np.ndarray,
    aw: np.ndarray,
    cx: float,
    cy: float,
    ux: float,
    uy: float,
    cut: float,
    ramp: float,
) -> tuple[float, float, float, float, float, float]:
    """Raw moments (about the local origin) of the head window's soft weights.

    A pixel at ``s = (x - c) . u`` along the axis has weight
    ``aw * clip((s + cut) / ramp + 0.5, 0, 1)``: the window is the mass in front of a cut
    ``cut`` behind the centroid, with a linear ramp one pixel wide (so the fixed point is
    smooth in c and u).  Returns ``(m, sum w x, sum w y, sum w x^2, sum w y^2, sum w x y)``.

    The fixed-point iteration of :func:`pose_core` calls this up to ~10 times per frame
    over all the blob's pixels: it was most of that kernel's time.  ``reassoc`` lets
    LLVM split the six sums into SIMD lanes (4-8x fewer instructions); the sums then
    differ from the sequential ones in the last bits only (~1e-16 relative, far below
    the 2e-7 m convergence tolerance of the iteration).
    """
    mw = 0.0
    sx = 0.0
    sy = 0.0
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    for i in range(xs.size):
        s = (xs[i] - cx) * ux + (ys[i] - cy) * uy
        wt = aw[i] * min(max((s + cut) / ramp + 0.5, 0.0), 1.0)
        mw += wt
        sx += wt * xs[i]
        sy += wt * ys[i]
        sxx += wt * xs[i] * xs[i]
        syy += wt * ys[i] * ys[i]
        sxy += wt * xs[i] * ys[i]
    return mw, sx, sy, sxx, syy, sxy


@njit(cache=True, nogil=True)
def pose_core(
    alpha: np.ndarray,
    solid: np.ndarray,
    in2: np.ndarray,
    out2: np.ndarray,
    glare: np.ndarray,
    lev: np.ndarray,
    tail: np.ndarray,
    X: np.ndarray,
    Y: np.ndarray,
    area: np.ndarray,
    prior: np.ndarray,
    geo: np.ndarray,
    nose_buf: np.ndarray,
    res: np.ndarray,
) -> int:
    """Soft mask and pose of one blob, in world metres (see :mod:`pipeline.vision.pose`).

    Parameters
    ----------
    alpha, solid, in2, out2, glare : (h, w)
        measured alpha, hole-free blob, blob eroded / dilated by 2 px, glare pixels.
    lev : (h, w, 4) float32
        box-filtered ring masks and values (:func:`rings`): local outside / inside levels.
    tail : (h, w) uint8
        the blob grown by weakly fish-like pixels (a faint fin): used for the fin tip
        only, never for the head's soft mask.
    X, Y, area : (h, w) float32
        world coordinates and world area of each pixel.
    prior : (6,) float64
        ``[use_u, ux, uy, use_c, cx, cy]``: previous head axis (sign and start of the
        iteration) and predicted window centroid (world m; start of the iteration).
    geo : (7,) float64
        ``[mpp, head_cut, L0, L1 + L2, L3, nose_offset, 0]``.
    nose_buf : (cap, 3) float32 output
        soft-mask samples (s, t, alpha) around the nose, in the head frame.
    res : (21,) float64 output
        cx, cy, ux, uy, tipx, tipy, skew, mass, n_band and n_band_glare (outline band
        pixels of the head window, and those under glare), iterations, n_nose, x_min,
        x_max, y_min, y_max (silhouette extent in world m), glare pixels at the fin, fin
        area seen (m^2), front end of the soft mask ahead of the window centroid (m),
        head-window area (m^2) and lateral standard deviation (m).

    Returns
    -------
    int
        0 ok, 1 no mass, 2 empty head window.
    """
    h, w = alpha.shape
    n = 0
    for y in range(h):
        for x in range(w):
            if out2[y, x] > 0 or tail[y, x] > 0:
                n += 1
    xs = np.empty(n)
    ys = np.empty(n)
    aw = np.empty(n)  # world-area weighted soft alpha
    ap = np.empty(n)  # per-pixel soft alpha
    sol = np.empty(n, np.bool_)
    tl = np.empty(n, np.bool_)  # grown blob (fin tip)
    gband = np.zeros(n, np.bool_)  # band pixel under glare
    band = np.zeros(n, np.bool_)
    ox = 0.0
    oy = 0.0
    k = 0
    area_sum = 0.0
    for y in range(h):
        for x in range(w):
            if out2[y, x] == 0 and tail[y, x] == 0:
                continue
            if k == 0:
                ox = X[y, x]
                oy = Y[y, x]
            if out2[y, x] == 0:
                v = 0.0  # grown fin only: no weight in the head's soft mask
            elif in2[y, x] > 0:
                v = 1.0
            else:
                band[k] = True
                if glare[y, x] > 0:
                    # glare over the outline (1) or a floor that looks like the fish (2):
                    # alpha is meaningless there, use the blob
                    gband[k] = glare[y, x] == 1
                    v = 1.0 if solid[y, x] > 0 else 0.0
                else:
                    lo = lev[y, x, 1] / lev[y, x, 0] if lev[y, x, 0] > 0.02 else 0.0
                    hi = lev[y, x, 3] / lev[y, x, 2] if lev[y, x, 2] > 0.02 else 1.0
                    span = max(hi - lo, 0.3)
                    # no clipping at 0 / 1: the band's noise must average out, not
                    # pile up as mass on one side
                    v = min(max((alpha[y, x] - lo) / span, -0.5), 1.5)
            xs[k] = X[y, x] - ox
            ys[k] = Y[y, x] - oy
            ap[k] = v
            aw[k] = v * area[y, x]
            area_sum += area[y, x]
            sol[k] = solid[y, x] > 0
            tl[k] = tail[y, x] > 0 or solid[y, x] > 0
            k += 1
    if n == 0:
        return 1
    mean_area = area_sum / n
    # (passes over the pixels are merged where their sums are independent: each sum
    # still adds the same terms in the same order, so the results are unchanged)
    m0 = 0.0
    cx = 0.0
    cy = 0.0
    for i in range(n):
        aw[i] /= mean_area
        m0 += aw[i]
        cx += aw[i] * xs[i]
        cy += aw[i] * ys[i]
    if m0 <= 0:
        return 1
    cx /= m0
    cy /= m0
    sxx = 0.0
    syy = 0.0
    sxy = 0.0
    for i in range(n):
        dx = xs[i] - cx
        dy = ys[i] - cy
        sxx += aw[i] * dx * dx
        syy += aw[i] * dy * dy
        sxy += aw[i] * dx * dy
    ux, uy = _axis(sxx, syy, sxy)
    if prior[0] > 0.5:
        ux, uy = prior[1], prior[2]
    else:
        # the long thin tail skews the mass towards the rear: the head is at +u
        sk = 0.0
        for i in range(n):
            s = (xs[i] - cx) * ux + (ys[i] - cy) * uy
            sk += aw[i] * s * s * s
        if sk > 0:
            ux, uy = -ux, -uy
    if prior[3] > 0.5:
        cx, cy = prior[4] - ox, prior[5] - oy
    mpp, cut = geo[0], geo[1]
    ramp = mpp
    it = 0
    win_area = 0.0
    win_lat = 0.0
    for it in range(1, 40):  # noqa: B007 - the count is reported
        # one pass: raw moments about the local origin (coordinates < 1 m: float64 is
        # ample for the centred second moments)
        mw, sx, sy, sxx, syy, sxy = _window_moments(xs, ys, aw, cx, cy, ux, uy, cut, ramp)
        if mw <= 0:
            return 2
        ncx = sx / mw
        ncy = sy / mw
        nux, nuy = _axis(sxx / mw - ncx * ncx, syy / mw - ncy * ncy, sxy / mw - ncx * ncy)
        if nux * ux + nuy * uy < 0:
            nux, nuy = -nux, -nuy
        moved = np.hypot(ncx - cx, ncy - cy) + abs(nux * uy - nuy * ux) * cut
        cx, cy, ux, uy = ncx, ncy, nux, nuy
        # the head window's shape (a rigid part of the robot: constant within a trial):
        # its area and its spread across the axis; a blob cut by glare or grown by a
        # shadow changes them (checked per trial in the tracker)
        win_area = mw
        cxx = sxx / mw - ncx * ncx
        cyy = syy / mw - ncy * ncy
        cxy = sxy / mw - ncx * ncy
        win_lat = uy * uy * cxx + ux * ux * cyy - 2.0 * ux * uy * cxy
        if moved < 2e-7:
            break
    L0, Lmid, L3, dn = geo[2], geo[3], geo[4], geo[5]
    j1x = cx + (dn - L0) * ux
    j1y = cy + (dn - L0) * uy
    band_w = max(0.01, 1.5 * mpp)
    # first pass: mean position along the axis (head-tail shape check), front end of the
    # soft mask (nose samples), the silhouette on the circle of radius L1 + L2 around J1
    # (J3, fin tip), glare on the outline, the silhouette's extent
    ms = 0.0
    s_front = -1e9
    j3x = 0.0
    j3y = 0.0
    nj = 0
    n_band = 0
    n_band_glare = 0
    n_tail = 0
    n_tail_glare = 0
    x_min = 1e9
    x_max = -1e9
    y_min = 1e9
    y_max = -1e9
    for i in range(n):
        s = (xs[i] - cx) * ux + (ys[i] - cy) * uy
        ms += aw[i] * s
        if ap[i] > 0.5 and s > s_front:
            s_front = s
        behind_j1 = (xs[i] - j1x) * ux + (ys[i] - j1y) * uy < 0.02
        if tl[i] and behind_j1:
            r = _dist(xs[i] - j1x, ys[i] - j1y)
            if abs(r - Lmid) < band_w:
                j3x += xs[i]
                j3y += ys[i]
                nj += 1
        # glare on the outline: over the head window (the pose) and at the fin (the tip)
        if band[i]:
            if s >= -cut:
                n_band += 1
                if gband[i]:
                    n_band_glare += 1
            elif behind_j1:
                if _dist(xs[i] - j1x, ys[i] - j1y) > Lmid - 0.02:
                    n_tail += 1
                    if gband[i]:
                        n_tail_glare += 1
        if sol[i]:
            x_min = min(x_min, xs[i])
            x_max = max(x_max, xs[i])
            y_min = min(y_min, ys[i])
            y_max = max(y_max, ys[i])
    ms /= m0
    # second pass: third moment along the axis (head-tail), nose samples around the
    # front end of the axis, the fin beyond J3
    # fin tip: J1 from the head pose; J3 = centroid of the silhouette on the circle of
    # radius L1 + L2 around J1 (the thin peduncle); the fin beyond J3 is symmetric about
    # its own axis, so its centroid gives the fin direction; the tip is L3 along it
    do_fin = nj >= 2
    r3 = 0.0
    if do_fin:
        j3x /= nj
        j3y /= nj
        r3 = np.hypot(j3x - j1x, j3y - j1y)
    m2 = 0.0
    m3 = 0.0
    cap = nose_buf.shape[0]
    nn = 0
    fx = 0.0
    fy = 0.0
    fw = 0.0
    nf = 0
    for i in range(n):
        s0 = (xs[i] - cx) * ux + (ys[i] - cy) * uy
        s = s0 - ms
        m2 += aw[i] * s * s
        m3 += aw[i] * s * s * s
        t = -(xs[i] - cx) * uy + (ys[i] - cy) * ux
        if abs(t) < 6.0 * mpp and s0 > s_front - 8.0 * mpp and nn < cap:
            nose_buf[nn, 0] = s0
            nose_buf[nn, 1] = t
            nose_buf[nn, 2] = ap[i]
            nn += 1
        if do_fin and tl[i] and (xs[i] - j1x) * ux + (ys[i] - j1y) * uy < 0.02:
            far_j3 = _dist(xs[i] - j3x, ys[i] - j3y) > 0.03
            if far_j3 and _dist(xs[i] - j1x, ys[i] - j1y) > r3:
                wt = 1.0
                fx += wt * xs[i]
                fy += wt * ys[i]
                fw += wt
                nf += 1
    m2 /= m0
    m3 /= m0
    skew = -m3 / max(m2, 1e-12) ** 1.5
    tipx = np.nan
    tipy = np.nan
    if do_fin and nf >= 3:
        fx /= fw
        fy /= fw
        nrm = np.hypot(fx - j3x, fy - j3y)
        if nrm > 1e-6:
            tipx = j3x + L3 * (fx - j3x) / nrm + ox
            tipy = j3y + L3 * (fy - j3y) / nrm + oy
    # the fin seen (world area) vs the robot's fin plate (~0.0075 m^2): a fin mostly
    # hidden (glare) or missed gives no tip rather than a wrong one
    fin_area = nf * mean_area
    hidden = n_tail_glare >= 2 and fin_area < 0.003
    if hidden or (n_tail_glare >= 3 and n_tail_glare > 0.1 * n_tail):
        tipx = np.nan
        tipy = np.nan
    res[0] = cx + ox
    res[1] = cy + oy
    res[2] = ux
    res[3] = uy
    res[4] = tipx
    res[5] = tipy
    res[6] = skew
    res[7] = m0 * mean_area
    res[8] = n_band
    res[9] = n_band_glare
    res[10] = it
    res[11] = nn
    res[12] = x_min + ox
    res[13] = x_max + ox
    res[14] = y_min + oy
    res[15] = y_max + oy
    res[16] = n_tail_glare
    res[17] = fin_area
    # front end of the soft mask ahead of the window centroid (the nose, if visible),
    # the window's area (m^2) and its lateral standard deviation (m)
    res[18] = s_front
    res[19] = win_area * mean_area
    res[20] = np.sqrt(max(win_lat, 0.0))
    return 0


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
    params = np.array([2.0, 2.0, 5.0, 4.0, 0.5, 0.4, 0.04, 25.0, 1.0, 3.0, 0.0])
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
                  big1f[:4, :4], np.zeros(6), np.array([0.01, 0.1, 0.35, 0.09, 0.11, 0.15, 0.0]),
                  np.zeros((8, 3), np.float32), np.zeros(21))  # fmt: skip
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
