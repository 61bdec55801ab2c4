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
from pipeline.vision import _kernels_stats as KS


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
                med = KS.median_of_sorted(buf, n)
                out_med[y, x, c] = med
                out_madc[y, x, c] = KS.mad_of_sorted(buf, n, med)
                for k in range(n):
                    proj[k] += (stack[idx[k], y, x, c] - med) * d[c]
            _ref_sort(proj, n)
            pm = KS.median_of_sorted(proj, n)
            out_madd[y, x] = KS.mad_of_sorted(proj, n, pm)


def _stats(fn, stack, valid, d, min_valid):
    h, w = stack.shape[1:3]
    out = (np.zeros((h, w, 3), np.float32), np.zeros((h, w, 3), np.float32),
           np.zeros((h, w), np.float32), np.zeros((h, w), np.int16))  # fmt: skip
    fn(stack, valid, d, min_valid, *out)
    return out


def test_stack_stats_equals_insertion_sort_reference():
    rng = np.random.default_rng(1)
    for trial in range(30):
        # 15 samples (the default) take the sorting network, others the rank sort
        n_s = 15 if trial % 2 else int(rng.integers(1, 20))
        # narrow value ranges make many ties (a quiet floor); wide ones none
        span = int(rng.choice([3, 12, 256]))
        lo = int(rng.integers(0, 256 - span + 1))
        stack = rng.integers(lo, lo + span, (n_s, 9, 11, 3)).astype(np.uint8)
        valid = rng.choice(np.array([0, 1, 2], np.uint8), size=(n_s, 9, 11),
                           p=rng.dirichlet(np.ones(3)))  # fmt: skip
        if trial % 4 == 1:
            valid[:] = 2  # every sample free: all pixels have 15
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


# ---- reference: the former foreground kernel (every division computed) -------------------
@njit(cache=True)
def _ref_foreground(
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
    sig0, sig0d, t_any, t_d, a_bin = params[0], params[1], params[2], params[3], params[4]
    shadow_min, shadow_spread, glare_tau = params[5], params[6], params[7]
    glare_on = params[8] > 0.5
    den_min = params[9]
    veto_dark = params[10] > 0.5
    h, w = img.shape[0], img.shape[1]
    d0, d1, d2 = d[0], d[1], d[2]
    f0, f1, f2 = fish[0], fish[1], fish[2]
    have_d = (d0 * d0 + d1 * d1 + d2 * d2) > 0.25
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
                zd = p / (1.4826 * madd[y, x] + sig0d)
                darker = e0 < 0 and e1 < 0 and e2 < 0
                # a fish that brightens some channel (red, orange, yellow on blue) is
                # never darker in all three: such pixels are shadows or dark caustics
                if a > a_bin and not unknown and not (veto_dark and darker):
                    if zd > t_d:
                        level = 2
            alpha[y, x] = a
            z0 = abs(e0) / (1.4826 * madc[y, x, 0] + sig0)
            z1 = abs(e1) / (1.4826 * madc[y, x, 1] + sig0)
            z2 = abs(e2) / (1.4826 * madc[y, x, 2] + sig0)
            z = max(z0, max(z1, z2))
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


def test_foreground_equals_reference():
    rng = np.random.default_rng(4)
    for trial in range(40):
        h, w = int(rng.integers(5, 40)), int(rng.integers(5, 40))
        bg = rng.uniform(20, 230, (h, w, 3)).astype(np.float32)
        madc = rng.choice([0.0, 0.5, 1.0, 3.0], (h, w, 3)).astype(np.float32)
        madd = rng.choice([0.0, 0.5, 2.0], (h, w)).astype(np.float32)
        # floor noise, shadows, glare and a fish-coloured patch
        img = bg + rng.normal(0, rng.choice([0.5, 3.0, 10.0]), (h, w, 3))
        img[: h // 3] *= rng.uniform(0.4, 1.0)
        img[h // 2 :, : w // 2] += rng.uniform(0, 60)
        fish = rng.uniform(0, 255, 3)
        img[h // 3 : h // 2, w // 3 :] = fish + rng.normal(0, 5, 3)
        img = np.clip(img, 0, 255).round().astype(np.uint8)
        d = (fish - bg.reshape(-1, 3).mean(0)) if trial % 4 else np.zeros(3)
        d = d / max(np.linalg.norm(d), 1e-12) if trial % 4 else d
        params = np.array([float(rng.choice([0.5, 2.0])), 2.0, float(rng.choice([4.0, 5.0])), 4.0,
                           0.5, 0.45, 0.04, 25.0, float(trial % 2), 3.0, float(trial % 3 == 0)])
        outs = []
        for fn in (_ref_foreground, K.foreground):
            alpha = np.empty((h, w), np.float32)
            fg = np.empty((h, w), np.uint8)
            gl = np.empty((h, w), np.uint8)
            n = fn(img, bg, madc, madd, d, fish, params, alpha, fg, gl)
            outs.append((n, alpha, fg, gl))
        assert outs[0][0] == outs[1][0]
        for a, b in zip(outs[0][1:], outs[1][1:], strict=True):
            np.testing.assert_array_equal(a, b)


def test_background_blocks_equal_single_tiles():
    """Tiles computed in blocks (one kernel call) equal tiles computed one at a time."""
    from pipeline.vision.background import BackgroundModel

    rng = np.random.default_rng(5)
    samples = [rng.integers(90, 110, (70, 90, 3)).astype(np.uint8) for _ in range(15)]
    lev = rng.integers(0, 3, (20, 25)).astype(np.uint8)

    def model():
        bg = BackgroundModel([s.copy() for s in samples], tile=16)
        bg.set_direction(np.array([0.6, 0.6, 0.529]))
        bg.exclude(3, 10, 5, 40, 30, level=0)
        bg.exclude(4, 20, 20, 60, 50, level=1)
        bg.exclude_levels(7, lev, (30, 12))
        return bg

    one = model()
    for ty in range(one._done.shape[0]):
        for tx in range(one._done.shape[1]):
            one._compute_tiles(ty, ty + 1, tx, tx + 1)
    blk = model()
    blk.ensure(18, 3, 61, 40)  # part of the frame, then the rest (ragged missing tiles)
    blk.ensure(0, 0, 90, 70)
    assert blk._done.all()
    for a, b in ((one.med, blk.med), (one.madc, blk.madc), (one.madd, blk.madd),
                 (one.nvalid, blk.nvalid)):  # fmt: skip
        np.testing.assert_array_equal(a, b)


def test_median_equals_numpy():
    from pipeline.vision.pose import fast_median

    rng = np.random.default_rng(7)
    for n in list(range(1, 12)) + [999, 1000, 9001, 9002]:
        for dt in (np.float32, np.float64):
            a = rng.uniform(1e-5, 2e-5, n).astype(dt)
            if n > 4:
                a[: n // 3] = a[0]  # ties
            assert fast_median(a) == float(np.median(a))


def test_gather_near_equals_fancy_indexing():
    rng = np.random.default_rng(8)
    h, w = 23, 31
    near = (rng.random((h, w)) < 0.6).astype(np.uint8)
    bad = (rng.random((h, w)) < 0.2).astype(np.uint8)
    soft, X, Y, A = (rng.random((h, w)).astype(np.float32) for _ in range(4))
    x, y, a, s, v, r, c = K.gather_near(near, soft, bad, X, Y, A, int(near.sum()))
    rows, cols = np.nonzero(near)
    for got, ref in ((x, X[rows, cols]), (y, Y[rows, cols]), (a, A[rows, cols]),
                     (s, soft[rows, cols]), (v, bad[rows, cols] == 0),
                     (r, rows.astype(np.int16)), (c, cols.astype(np.int16))):  # fmt: skip
        assert got.dtype == ref.dtype
        np.testing.assert_array_equal(got, ref)


def test_pick_blob_equals_numpy_selection():
    rng = np.random.default_rng(9)
    for trial in range(300):
        n = int(rng.integers(1, 8))
        stats = np.zeros((n, 5), np.int32)
        stats[:, 4] = rng.integers(1, 60, n) if trial % 2 else rng.choice([10, 20], n)  # ties
        cents = rng.integers(0, 30, (n, 2)).astype(float)  # integer centroids: tied scores
        min_area = float(rng.choice([5.0, 15.0, 30.0]))
        use_prior = bool(trial % 3)
        px, py = float(rng.integers(0, 30)), float(rng.integers(0, 30))
        areas = stats[1:, 4].astype(float)
        big = np.flatnonzero(areas >= min_area) + 1
        k, n_big = K.pick_blob(stats, cents, min_area, use_prior, px, py)
        assert n_big == big.size
        if big.size == 0:
            continue
        if use_prior:
            dist = np.hypot(cents[big, 0] - px, cents[big, 1] - py)
            ref = int(big[np.argmin(dist - 0.5 * np.sqrt(areas[big - 1]))])
        else:
            ref = int(big[np.argmax(areas[big - 1])])
        assert k == ref


def test_16bit_labels_equal_32bit_labels():
    """measure_frame labels with CV_16U (faster): the same labels, stats and centroids."""
    rng = np.random.default_rng(10)
    for trial in range(200):
        h, w = (int(v) for v in rng.integers(2, 300, 2))
        m = (rng.random((h, w)) < rng.uniform(0.02, 0.8)).astype(np.uint8)
        if trial % 2:
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _K3)
        a = cv2.connectedComponentsWithStats(m, connectivity=8)
        b = cv2.connectedComponentsWithStats(m, connectivity=8, ltype=cv2.CV_16U)
        assert a[0] == b[0]
        np.testing.assert_array_equal(a[1], b[1])
        np.testing.assert_array_equal(a[2], b[2])
        np.testing.assert_array_equal(a[3], b[3])  # (NaN == NaN here)
