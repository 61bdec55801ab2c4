"""Numba kernels of the background model: per-pixel median and MAD of the sample stack.

Part of the tracker's kernels (:mod:`pipeline.vision._kernels`): sorting networks and
rank sorts for 15 samples, and :func:`stack_stats`, used by
:class:`pipeline.vision.background.BackgroundModel`.  All release the GIL and are cached
on disk.
"""

from __future__ import annotations

import numpy as np
from numba import njit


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

    The same value as :func:`mad_of_sorted` (the same differences, computed in float64,
    and for an odd count the middle one: ``0.5 (v + v) = v`` exactly), but branch-free:
    the deviations go through the sorting network instead of the two-pointer walk, whose
    comparisons mispredict on noisy samples.
    """
    for i in range(15):
        dev[i] = abs(buf[i] - med)
    _sort15(dev, dsort)
    return dsort[7]


@njit(cache=True, nogil=True)
def median_of_sorted(buf: np.ndarray, n: int) -> float:
    if n % 2 == 1:
        return buf[n // 2]
    return 0.5 * (buf[n // 2 - 1] + buf[n // 2])


@njit(cache=True, nogil=True)
def mad_of_sorted(buf: np.ndarray, n: int, med: float) -> float:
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
                    med = median_of_sorted(buf15, n)
                    out_madc[y, x, c] = mad_of_sorted(buf15, n, med)
                else:
                    _rank_sort(raw, n, buf)
                    med = median_of_sorted(buf, n)
                    out_madc[y, x, c] = mad_of_sorted(buf, n, med)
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
                pm = median_of_sorted(buf15, n)
                out_madd[y, x] = mad_of_sorted(buf15, n, pm)
            else:
                _rank_sort(proj, n, buf)
                pm = median_of_sorted(buf, n)
                out_madd[y, x] = mad_of_sorted(buf, n, pm)
        if P > 0:
            _batch15(stack, y, xs15, P, d, out_med, out_madc, out_madd, V, U, M, Pj)
