"""Numba kernel of the pose: soft mask, head-window fixed point, nose samples, fin tip.

Part of the tracker's kernels (:mod:`pipeline.vision._kernels`): :func:`pose_core` and its
helpers, called by :func:`pipeline.vision.pose.measure_frame`; its array arguments are
packed and unpacked by :mod:`pipeline.vision.kernel_params`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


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
    prior : (6,) float64 (:func:`~pipeline.vision.kernel_params.pack_prior`)
        ``[use_u, ux, uy, use_c, cx, cy]``: previous head axis (sign and start of the
        iteration) and predicted window centroid (world m; start of the iteration).
    geo : (7,) float64 (:class:`~pipeline.vision.kernel_params.PoseGeometry`)
        ``[mpp, head_cut, L0, L1 + L2, L3, nose_offset, 0]``.
    nose_buf : (cap, 3) float32 output
        soft-mask samples (s, t, alpha) around the nose, in the head frame.
    res : (21,) float64 output (:class:`~pipeline.vision.kernel_params.PoseResult`)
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
