"""The tracker's fast kernels equal the reference computations they replaced.

The references are the previous implementations (plain numpy / OpenCV, or the earlier
numba loops), kept here verbatim: the fast versions must give bit-identical results on
random data that exercises every branch (masked samples, ties, the ROI's border).
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit

from pipeline.vision import _kernels as K


# ---- reference: the former insertion-sort tile statistics ---------------------------------
@njit(cache=True)
def _ref_sort(buf, n):
    for i in range(1, n):
        v = buf[i]
        j = i - 1
        while j >= 0 and buf[j] > v:
            buf[j + 1] = buf[j]
            j -= 1
        buf[j + 1] = v


@njit(cache=True)
def _ref_stack_stats(stack, valid, d, min_valid, out_med, out_madc, out_madd, out_n):
    N, h, w = stack.shape[0], stack.shape[1], stack.shape[2]
    buf = np.empty(N, np.float32)
    idx = np.empty(N, np.int64)
    proj = np.empty(N, np.float32)
    for y in range(h):
        for x in range(w):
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
            if n >= 1:
                out_n[y, x] = n
            else:
                out_n[y, x] = -1
                if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > 0.25:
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
                    buf[k] = stack[idx[k], y, x, c]
                _ref_sort(buf, n)
                med = K._median_of_sorted(buf, n)
                out_med[y, x, c] = med
                out_madc[y, x, c] = K._mad_of_sorted(buf, n, med)
                for k in range(n):
                    proj[k] += (stack[idx[k], y, x, c] - med) * d[c]
            _ref_sort(proj, n)
            pm = K._median_of_sorted(proj, n)
            out_madd[y, x] = K._mad_of_sorted(proj, n, pm)


def _stats(fn, stack, valid, d, min_valid):
    h, w = stack.shape[1:3]
    out = (np.zeros((h, w, 3), np.float32), np.zeros((h, w, 3), np.float32),
           np.zeros((h, w), np.float32), np.zeros((h, w), np.int16))  # fmt: skip
    fn(stack, valid, d, min_valid, *out)
    return out


def test_stack_stats_equals_insertion_sort_reference():
    rng = np.random.default_rng(1)
    for trial in range(30):
        n_s = int(rng.integers(1, 20))
        # narrow value ranges make many ties (a quiet floor); wide ones none
        span = int(rng.choice([3, 12, 256]))
        lo = int(rng.integers(0, 256 - span + 1))
        stack = rng.integers(lo, lo + span, (n_s, 9, 11, 3)).astype(np.uint8)
        valid = rng.choice(np.array([0, 1, 2], np.uint8), size=(n_s, 9, 11),
                           p=rng.dirichlet(np.ones(3)))  # fmt: skip
        d = rng.normal(size=3)
        d = d / np.linalg.norm(d) if trial % 3 else np.zeros(3)
        min_valid = int(rng.integers(1, 8))
        ref = _stats(_ref_stack_stats, stack, valid, d, min_valid)
        new = _stats(K.stack_stats, stack, valid, d, min_valid)
        for a, b in zip(ref, new, strict=True):
            np.testing.assert_array_equal(a, b)


# ---- reference: the former numpy contrast and washed-ring fraction -------------------------
_K3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
_K5 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
_K9 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))


def _ref_contrast(med, madd, alpha, in2, fish, d, sig0d):
    core = in2 > 0
    if not np.any(core):
        return float("nan")
    bc = med[core]
    den = (fish[None, :] - bc) @ d
    p = alpha[core] * den
    noise = 1.4826 * madd[core] + np.float64(sig0d)
    return float(np.mean(p / noise))


def _ref_washed(img, med, solid, X, Y, pose, cut, sat_level):
    ys, xs = np.nonzero(cv2.dilate(solid, _K9) - cv2.dilate(solid, _K3))
    if ys.size == 0:
        return 0.0
    cx, cy, ux, uy = pose
    front = (X[ys, xs] - cx) * ux + (Y[ys, xs] - cy) * uy >= -0.5 * cut
    n = int(np.count_nonzero(front))
    if n == 0:
        return 0.0
    ys, xs = ys[front], xs[front]
    white = (img[ys, xs].min(axis=1) >= sat_level) & (med[ys, xs].min(axis=1) >= sat_level - 15.0)
    return float(np.count_nonzero(white)) / n


def _random_blob(rng, h, w):
    m = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.integers(1, 4))):
        c = (int(rng.integers(-5, w + 5)), int(rng.integers(-5, h + 5)))
        ax = (int(rng.integers(1, w // 2)), int(rng.integers(1, h // 3)))
        cv2.ellipse(m, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    m[rng.random((h, w)) < 0.01] = 1
    return m


def test_contrast_washed_equals_numpy_reference():
    rng = np.random.default_rng(2)
    for trial in range(60):
        h, w = int(rng.integers(8, 60)), int(rng.integers(8, 80))
        solid = _random_blob(rng, h, w) if trial % 10 else np.zeros((h, w), np.uint8)
        in2, out4 = cv2.erode(solid, _K5), cv2.dilate(solid, _K9)
        # bright patches so that some ring pixels are washed out
        img = rng.integers(200, 256, (h, w, 3)).astype(np.uint8)
        med = (img.astype(np.float32) - rng.integers(0, 30, (h, w, 3))).astype(np.float32)
        madd = rng.uniform(0, 5, (h, w)).astype(np.float32)
        alpha = rng.normal(0.5, 0.5, (h, w)).astype(np.float32)
        gx, gy = np.meshgrid(np.arange(w), np.arange(h))
        X = (1.0 + 0.004 * gx + 1e-5 * gy**2).astype(np.float32)
        Y = (2.0 + 0.004 * gy).astype(np.float32)
        fish, d = rng.uniform(0, 255, 3), rng.normal(size=3)
        d /= np.linalg.norm(d)
        ang = rng.uniform(0, 2 * np.pi)
        pose = (float(X.mean()), float(Y.mean()), float(np.cos(ang)), float(np.sin(ang)))
        cut, sat = 0.14 * rng.uniform(0.1, 1), float(rng.choice([235.0, 250.0]))
        c, wf = K.contrast_washed(img, med, madd, alpha, solid, in2, out4, X, Y, fish, d, 2.0,
                                  *pose, -0.5 * cut, sat)  # fmt: skip
        assert wf == _ref_washed(img, med, solid, X, Y, pose, cut, sat)
        rc = _ref_contrast(med, madd, alpha, in2, fish, d, 2.0)
        if np.isnan(rc):
            assert np.isnan(c)
        else:
            # sequential vs numpy's pairwise sum: equal to rounding
            assert abs(c - rc) <= 1e-12 * max(1.0, abs(rc))


def test_grow_tail_equals_labelling_reference():
    rng = np.random.default_rng(3)
    for _ in range(200):
        h, w = int(rng.integers(5, 50)), int(rng.integers(5, 50))
        fg = (rng.random((h, w)) < rng.uniform(0.2, 0.6)).astype(np.uint8)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
        if n < 2:
            continue
        k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        sx, sy, sw, sh = (int(v) for v in stats[k, :4])
        solid_b = (lab[sy : sy + sh, sx : sx + sw] == k).astype(np.uint8)
        solid = np.zeros_like(fg)
        solid[sy : sy + sh, sx : sx + sw] = solid_b
        weak = (rng.random((h, w)) < 0.3).astype(np.uint8)
        # reference: label weak | solid, keep the component holding the blob
        _, lab_w = cv2.connectedComponents(weak | solid, connectivity=8)
        ref = (lab_w == np.bincount(lab_w[solid > 0]).argmax()).astype(np.uint8)
        tail = np.empty((h, w), np.uint8)
        y0, x0, y1, x1 = K.grow_tail(weak, solid_b, sy, sx, tail)
        np.testing.assert_array_equal(tail, ref)
        ys, xs = np.nonzero(ref)
        assert (y0, x0, y1, x1) == (ys.min(), xs.min(), ys.max() + 1, xs.max() + 1)
