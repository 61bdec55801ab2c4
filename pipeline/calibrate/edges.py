"""The tank's edges for :mod:`pipeline.calibrate` (the pure core's first part: a frame in,
per side an edge profile across the wall band, and the edges' course out to the corners).

One long straight line per image side (Hough) places a band across each side; the band
is sampled along the side's family of edge lines (they meet in one vanishing point, the
"pencil") and its median along the side is the side's 1-D profile across the wall, whose
gradient peaks are the edge candidates the tank model of :mod:`pipeline.calibrate.detect`
is fitted to.  Once that model has chosen the waterline, its course is refined, traced
out to the corners and intersected with the neighbouring sides'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d, maximum_filter1d

from pipeline.camera import distort_pixels, undistort_pixels
from pipeline.io import PipelineError

_SIDE_NAMES = ("bottom", "right", "top", "left")

#: profile edges weaker than this multiple of the profile's median gradient are ignored.
_EDGE_SNR = 3.0


class _Lens:
    """Raw <-> undistorted pixels; the identity without a camera model."""

    def __init__(self, K: np.ndarray | None, dist: np.ndarray | None) -> None:
        self.K = None if K is None else np.asarray(K, float).reshape(3, 3)
        self.dist = None if dist is None else np.asarray(dist, float).ravel()

    def to_u(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        if self.K is None:
            return p.copy()
        return undistort_pixels(p.reshape(-1, 2), self.K, self.dist).reshape(p.shape)

    def to_raw(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, float)
        if self.K is None:
            return p.copy()
        return distort_pixels(p.reshape(-1, 2), self.K, self.dist).reshape(p.shape)


def _undistorted_gray(gray: np.ndarray, lens: _Lens) -> tuple[np.ndarray, np.ndarray]:
    """The gray frame resampled to undistorted pixels (same K) and its valid-pixel mask."""
    h, w = gray.shape
    if lens.K is None:
        return gray, np.ones((h, w), bool)
    mx, my = cv2.initUndistortRectifyMap(lens.K, lens.dist, None, lens.K, (w, h),
                                         cv2.CV_32FC1)
    out = cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    valid = (mx >= 1) & (mx <= w - 2) & (my >= 1) & (my <= h - 2)
    return out, valid


def _intersect(p: np.ndarray, r: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Intersection of the lines p + t r and q + u s."""
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-12:
        raise PipelineError("two tank edges are parallel; give the corners by hand")
    t = ((q[0] - p[0]) * s[1] - (q[1] - p[1]) * s[0]) / den
    return p + t * r


def _coarse_lines(gray_u: np.ndarray, valid: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """One long straight edge per image side (bottom, right, top, left): (point, direction).

    Hough lines (``cv2.HoughLinesWithAccumulator``) of the Canny edges of the undistorted
    frame, within 25 degrees of the image axes; per side the outermost line with at least
    35 % of that side's best vote count, within 1.5 degrees of its best-voted line.  This
    only has to land somewhere in the side's wall band (rim, waterline or floor edge):
    the strips sampled around it are wide
    enough to hold the whole band either way.
    """
    h, w = gray_u.shape
    s = min(h, w)
    blur = cv2.GaussianBlur(gray_u, (0, 0), max(1.0, s / 500))
    gx = cv2.Sobel(blur, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(blur, cv2.CV_32F, 0, 1, ksize=3)
    mag = cv2.magnitude(gx, gy)
    inner = cv2.erode(valid.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    inner[:4] = inner[-4:] = False  # codec / sensor artefacts along the frame border
    inner[:, :4] = inner[:, -4:] = False
    if not np.any(inner):
        raise PipelineError("the frame is empty; give the corners by hand")
    hi = float(np.percentile(mag[inner], 92))
    edges = cv2.Canny(gx.astype(np.int16), gy.astype(np.int16), 0.4 * hi, hi, L2gradient=True)
    edges[~inner] = 0
    cands: list[list[float]] = []
    for lo_t, hi_t in ((0.0, math.radians(25)), (math.radians(155), math.pi),
                       (math.radians(65), math.radians(115))):
        found = cv2.HoughLinesWithAccumulator(edges, 1, np.pi / 720, int(0.15 * s),
                                              min_theta=lo_t, max_theta=hi_t)
        if found is not None:
            cands.extend(found.reshape(-1, 3).tolist())
    cx, cy = (w - 1) / 2, (h - 1) / 2
    per_side: list[list[tuple[float, float, np.ndarray, np.ndarray]]] = [[], [], [], []]
    span = np.linspace(-3 * max(h, w), 3 * max(h, w), 2001)
    for rho, th, votes in cands:
        n = np.array([math.cos(th), math.sin(th)])
        e = np.array([-n[1], n[0]])
        p0 = n * rho
        q = p0 + span[:, None] * e
        ok = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
        if not np.any(ok):
            continue
        mid = p0 + 0.5 * (span[ok][0] + span[ok][-1]) * e
        if abs(n[0]) > abs(n[1]):  # a near-vertical line
            side = 1 if mid[0] > cx else 3
            out = abs(mid[0] - cx) / (w / 2)
        else:
            side = 0 if mid[1] > cy else 2
            out = abs(mid[1] - cy) / (h / 2)
        per_side[side].append((out, votes, p0, e))
    lines = []
    for i, found_i in enumerate(per_side):
        if not found_i:
            raise PipelineError(f"no tank edge found on the {_SIDE_NAMES[i]} side of the "
                                "frame; give the corners by hand")
        # the side's direction is the best-voted line's; a line crossing the wall band
        # obliquely can collect many votes from several edges but is not one of them
        top = max(found_i, key=lambda c: c[1])
        vmax = top[1]
        par = [c for c in found_i if c[1] >= 0.35 * vmax
               and abs(float(c[3] @ top[3])) > math.cos(math.radians(1.5))]
        best = max(par, key=lambda c: c[0])
        lines.append((best[2], best[3]))
    return lines


@dataclass
class _Strip:
    """Sample grid on a band across one side, in undistorted pixels.

    Column j is at ``t[j]`` px along the side from ``p0`` (direction ``e``); row
    coordinate ``r`` is the outward offset (along ``n``) at the strip's middle, and a row
    follows the pencil ``d(r, tau) = r + (a + b r) tau + c tau^2`` (``tau`` = t scaled to
    [-1, 1]): with the pencil fitted, every row is one line of the side's edge family.
    """

    p0: np.ndarray
    e: np.ndarray
    n: np.ndarray
    t: np.ndarray
    r: np.ndarray
    a: float = 0.0
    b: float = 0.0
    c: float = 0.0

    @property
    def tau(self) -> np.ndarray:
        return (self.t - self.t.mean()) / max(float(np.ptp(self.t)) / 2, 1e-9)

    def offset(self, r: np.ndarray | float, tau: np.ndarray) -> np.ndarray:
        return r + (self.a + self.b * np.asarray(r)) * tau + self.c * tau**2

    def points(self, r: float) -> np.ndarray:
        """Undistorted image points (nt, 2) of the family line at row coordinate r."""
        d = self.offset(r, self.tau)
        return self.p0 + np.outer(self.t, self.e) + d[:, None] * self.n


def _sample(img: np.ndarray, lens: _Lens, st: _Strip) -> tuple[np.ndarray, np.ndarray]:
    """Samples (nr, nt, channels) of the raw frame on the strip grid, and their validity.

    The grid is in undistorted pixels; it is mapped to raw pixels and sampled there, so
    the frame is interpolated once.
    """
    h, w = img.shape[:2]
    tau = st.tau
    d = st.offset(st.r[:, None], tau[None, :])
    pts = st.p0 + st.t[None, :, None] * st.e + d[..., None] * st.n
    raw = lens.to_raw(pts).astype(np.float32)
    mx, my = np.ascontiguousarray(raw[..., 0]), np.ascontiguousarray(raw[..., 1])
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    valid = (mx >= 1) & (mx <= w - 2) & (my >= 1) & (my <= h - 2)
    return out.reshape(out.shape[0], out.shape[1], -1), valid


def _row_gradient(smp: np.ndarray, valid: np.ndarray, dr: float, dt: float) -> np.ndarray:
    """Colour-gradient magnitude across the rows (per px), zero near invalid samples."""
    sb = cv2.GaussianBlur(smp, (0, 0), sigmaX=2.0 / dt, sigmaY=0.7 / dr)
    sb = sb.reshape(smp.shape)
    diff = (sb[2:] - sb[:-2]) / (2 * dr)
    g = np.sqrt(np.sum(diff**2, axis=2))
    g = np.vstack([g[:1], g, g[-1:]])
    bad = cv2.dilate((~valid).astype(np.uint8), np.ones((7, 3), np.uint8)).astype(bool)
    g[bad] = 0.0
    return g


def _edge_curves(g: np.ndarray, st: _Strip, deg: int, *, max_curves: int = 12,
                 tol: float = 0.8) -> list[dict]:
    """Long edge curves across a strip: Hough voting of the per-column gradient peaks in
    (offset, slope), then a polynomial r(tau) refit on each line's inliers (degree 1 in
    undistorted pixels, 2 in raw ones, where the lens bends the edges slightly).

    Voting, unlike random sampling, does not miss a long edge among the many short
    texture peaks of a tiled floor."""
    nt = len(st.t)
    tau = st.tau
    noise = float(np.median(g[g > 0])) if np.any(g > 0) else 1.0
    core = g[1:-1]
    is_peak = (core > g[:-2]) & (core >= g[2:]) & (core > max(3.0 * noise, 1.0))
    di, ti = np.nonzero(is_peak)
    if len(ti) < 0.3 * nt:
        return []
    di = di + 1
    ga, gb, gc = g[di - 1, ti], g[di, ti], g[di + 1, ti]
    den = ga - 2 * gb + gc
    safe = np.where(np.abs(den) > 1e-9, den, 1.0)
    off = np.where(np.abs(den) > 1e-9, 0.5 * (ga - gc) / safe, 0.0)
    dpk = st.r[di] + np.clip(off, -0.5, 0.5) * (st.r[1] - st.r[0])
    tp = tau[ti]
    # slopes up to ~6 degrees of the coarse line (px of offset per unit tau)
    smax = max(4.0, 0.1 * float(np.ptp(st.t)) / 2)
    slopes = np.arange(-smax, smax + 1e-9, 0.25)
    r_lo, bw = float(st.r[0]), 0.5
    nb = int(np.ceil(np.ptp(st.r) / bw)) + 2
    acc = np.zeros((len(slopes), nb))
    for k, sl in enumerate(slopes):
        b = np.floor((dpk - sl * tp - r_lo) / bw).astype(int)
        ok = (b >= 0) & (b < nb)
        acc[k] = np.bincount(b[ok], minlength=nb)[:nb]
    acc = acc + np.roll(acc, 1, axis=1)  # an edge straddling two bins
    curves: list[dict] = []
    for _ in range(max_curves):
        k, b = np.unravel_index(int(np.argmax(acc)), acc.shape)
        if acc[k, b] < 0.3 * nt:
            break
        r0 = r_lo + b * bw
        acc[max(k - 8, 0):k + 9, max(b - 3, 0):b + 4] = 0.0  # this line's neighbourhood
        coef = np.array([slopes[k], r0]) if deg == 1 else np.array([0.0, slopes[k], r0])
        inl = np.abs(np.polyval(coef, tp) - dpk) < tol
        for _ref in range(2):
            if inl.sum() < 6:
                break
            coef = np.polyfit(tp[inl], dpk[inl], deg, w=np.sqrt(gb[inl]))
            inl = np.abs(np.polyval(coef, tp) - dpk) < tol
        if deg == 2 and abs(coef[0]) > 0.02 * np.ptp(st.t):  # implausibly bent
            continue
        cols = np.unique(ti[inl])
        if len(cols) < 0.3 * nt:
            continue
        curves.append({"coef": coef, "support": len(cols) / nt,
                       "strength": float(np.median(gb[inl]))})
    return curves


def _fit_pencil(curves: list[dict], deg: int) -> tuple[float, float, float]:
    """Pencil ``(a, b, c)`` of a side's edge family from its long edge curves.

    Lines through one vanishing point have slopes linear in their offset
    (``slope = a + b r``); fitted robustly over the strong long curves.  ``c`` is the
    common bend of raw-pixel curves (lens distortion), 0 for straight lines.
    """
    if not curves:
        return 0.0, 0.0, 0.0
    good = [c for c in curves if c["support"] >= 0.5] or curves
    top = max(c["strength"] for c in good)
    good = [c for c in good if c["strength"] >= 0.25 * top]
    r0 = np.array([np.polyval(c["coef"], 0.0) for c in good])
    slope = np.array([c["coef"][-2] for c in good])
    wts = np.array([c["support"] * c["strength"] for c in good])
    bend = float(np.average([c["coef"][0] for c in good], weights=wts)) if deg == 2 else 0.0
    if len(good) < 3 or np.ptp(r0) < 8:
        return float(np.average(slope, weights=wts)), 0.0, bend
    keep = np.ones(len(good), bool)
    sol = np.array([float(np.average(slope, weights=wts)), 0.0])
    for _ in range(3):
        A = np.c_[np.ones(keep.sum()), r0[keep]] * np.sqrt(wts[keep])[:, None]
        sol = np.linalg.lstsq(A, slope[keep] * np.sqrt(wts[keep]), rcond=None)[0]
        res = slope - (sol[0] + sol[1] * r0)
        new = np.abs(res) < 3 * (1.4826 * np.median(np.abs(res[keep])) + 0.02)
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    return float(sol[0]), float(sol[1]), bend


@dataclass
class _Side:
    """One side's wall band: its strip, 1-D edge profile and edge candidates."""

    strip: _Strip
    d0: float  # distance of the strip's r = 0 line from the principal point, px
    r: np.ndarray  # row coordinates of the profile
    snr: np.ndarray  # profile gradient / its median
    cand: np.ndarray  # candidate edge positions (profile peaks above _EDGE_SNR)
    smp: np.ndarray  # (nr, nt, channels) samples on the pencil grid
    valid: np.ndarray  # (nr, nt)
    _ev: dict[int, np.ndarray] = field(default_factory=dict, repr=False)  # evidence cache

    def evidence(self, x: np.ndarray, tol: float) -> np.ndarray:
        """log(1 + SNR) of the strongest candidate edge within +-tol px of x."""
        dr = self.r[1] - self.r[0]
        k = max(int(round(tol / dr)), 0)
        arr = self._ev.get(k)
        if arr is None:
            # only the peaks count: a strong edge's flanks must not lend evidence to a
            # predicted edge 1-2 px beside it
            peaks = np.zeros_like(self.snr)
            j = np.clip(np.round((self.cand - self.r[0]) / dr).astype(int), 0, len(self.r) - 1)
            peaks[j] = self.snr[j]
            arr = np.log1p(maximum_filter1d(peaks, 2 * k + 1))
            self._ev[k] = arr
        j = np.clip(np.round((x - self.r[0]) / dr).astype(int), 0, len(self.r) - 1)
        return np.where((x < self.r[0]) | (x > self.r[-1]), 0.0, arr[j])


def _side(img: np.ndarray, lens: _Lens, p0: np.ndarray, p1: np.ndarray, centre: np.ndarray,
          pp: np.ndarray, s: int) -> _Side:
    """Sample one side's wall band and extract its edge profile."""
    length = float(np.linalg.norm(p1 - p0))
    e = (p1 - p0) / length
    n = np.array([e[1], -e[0]])
    if np.dot(n, (p0 + p1) / 2 - centre) < 0:
        n = -n
    # the adjacent sides' wall bands lie near the corners: keep away from them
    margin = 0.16 * s
    step_t = max(1.0, s / 400)
    t = np.arange(margin, length - margin, step_t)
    if len(t) < 20:
        raise PipelineError("the tank edges found are too short; give the corners by hand")
    extent = (-0.15 * s, 0.10 * s)  # inward / outward of the coarse line
    deg = 1 if lens.K is not None else 2
    # pass 1: long edges across the band, for the pencil
    st = _Strip(p0, e, n, t, np.arange(*extent, 0.5))
    smp, valid = _sample(img, lens, st)
    curves = _edge_curves(_row_gradient(smp, valid, 0.5, step_t), st, deg)
    a, b, c = _fit_pencil(curves, deg)
    # pass 2: samples along the pencil's lines; the median over each row is the band's
    # colour profile across the side (robust to the fish, glare, a drain or a ladder)
    dr = 0.25
    st = _Strip(p0, e, n, t, np.arange(*extent, dr), a, b, c)
    smp, valid = _sample(img, lens, st)
    masked = np.where(valid[..., None], smp, np.nan)
    rows_ok = valid.mean(axis=1) > 0.3
    if rows_ok.sum() < 10:
        raise PipelineError("the tank edge is not visible along enough of one side; give "
                            "the corners by hand")
    with np.errstate(all="ignore"):
        prof = np.nanmedian(masked[rows_ok], axis=1)
    idx = np.arange(len(st.r))
    prof = np.stack([np.interp(idx, idx[rows_ok], prof[:, ch]) for ch in range(prof.shape[1])],
                    axis=1)
    sm = gaussian_filter1d(prof, 0.6 / dr, axis=0, mode="nearest")
    grad = np.sqrt(np.sum(np.gradient(sm, dr, axis=0) ** 2, axis=1))
    grad[~rows_ok] = 0.0
    snr = grad / (float(np.median(grad[rows_ok])) + 1e-6)
    pk = np.nonzero((snr[1:-1] > snr[:-2]) & (snr[1:-1] >= snr[2:]) & (snr[1:-1] > _EDGE_SNR))[0]
    pk = pk + 1
    ga, gb, gc = snr[pk - 1], snr[pk], snr[pk + 1]
    den = ga - 2 * gb + gc
    off = np.where(np.abs(den) > 1e-12, 0.5 * (ga - gc) / np.where(np.abs(den) > 1e-12, den, 1),
                   0.0)
    cand = st.r[pk] + np.clip(off, -0.5, 0.5) * dr
    if len(cand) == 0:
        # a uniform band (a field, a frame edge, one arena's floor of several): no wall
        raise PipelineError("no edge across the wall band of one side (is a tank in view, "
                            "whole?); give calibration.tank_corners_px by hand")
    d0 = float((p0 - pp) @ n)
    return _Side(strip=st, d0=d0, r=st.r, snr=snr, cand=np.sort(cand), smp=smp, valid=valid)


def _refine(sd: _Side, r0: float, *, groups: int = 8, win: float = 2.5) -> np.ndarray | None:
    """Correction ``(e0, e1[, e2])`` of the family line at row r0 to the edge's true course.

    The pencil comes from line fits over the whole band and may be off by a fraction of a
    degree, which moves the extrapolated corners by pixels.  Per group of columns (an eighth of the
    side), the median profile's gradient peak within +-win px of r0 is located; a robust
    polynomial in tau through those peaks (degree 1, 2 in raw pixels) is the correction.
    ``None`` when the edge is not seen in enough groups.
    """
    st = sd.strip
    dr = float(sd.r[1] - sd.r[0])
    lo = int(max(np.floor((r0 - win - 2.0 - sd.r[0]) / dr), 0))
    hi = int(min(np.ceil((r0 + win + 2.0 - sd.r[0]) / dr) + 1, len(sd.r)))
    if hi - lo < 8:
        return None
    cols = np.array_split(np.arange(len(st.t)), groups)
    tau = st.tau
    taus, pos, wts = [], [], []
    for cg in cols:
        sub = np.where(sd.valid[lo:hi, cg][..., None], sd.smp[lo:hi, cg], np.nan)
        if np.mean(sd.valid[lo:hi, cg]) < 0.8:
            continue
        with np.errstate(all="ignore"):
            prof = np.nanmedian(sub, axis=1)
        if not np.all(np.isfinite(prof)):
            continue
        sm = gaussian_filter1d(prof, 0.6 / dr, axis=0, mode="nearest")
        g = np.sqrt(np.sum(np.gradient(sm, dr, axis=0) ** 2, axis=1))
        rr = sd.r[lo:hi]
        inwin = np.abs(rr - r0) <= win
        j = int(np.argmax(np.where(inwin, g, -1.0)))
        if j in (0, len(g) - 1) or not inwin[j] or g[j] <= max(g[j - 1], g[j + 1]) - 1e-12:
            continue
        den = g[j - 1] - 2 * g[j] + g[j + 1]
        off = 0.5 * (g[j - 1] - g[j + 1]) / den if abs(den) > 1e-12 else 0.0
        taus.append(float(np.mean(tau[cg])))
        pos.append(float(rr[j] + np.clip(off, -0.5, 0.5) * dr - r0))
        wts.append(float(g[j] / (np.median(g) + 1e-6)))
    deg = 1 if st.c == 0.0 else 2
    if len(taus) < max(5, deg + 3):
        return None
    tt, pp_, ww = np.array(taus), np.array(pos), np.sqrt(np.array(wts))
    keep = np.ones(len(tt), bool)
    coef = np.zeros(deg + 1)
    for _ in range(3):
        coef = np.polyfit(tt[keep], pp_[keep], deg, w=ww[keep])
        res = np.abs(np.polyval(coef, tt) - pp_)
        new = res < max(3 * 1.4826 * np.median(res[keep]), 0.4)
        if new.sum() < deg + 3 or np.array_equal(new, keep):
            break
        keep = new
    # a correction larger than the search window is a different edge: do not use it
    if np.max(np.abs(np.polyval(coef, np.array([-1.0, 0.0, 1.0])))) > win:
        return None
    return coef[::-1]


def _line_points(st: _Strip, r0: float, corr: np.ndarray | None) -> np.ndarray:
    """Undistorted points along the family line at row r0, corrected by ``corr``."""
    tau = st.tau
    r = np.full(len(tau), float(r0))
    if corr is not None:
        r = r + sum(c * tau**k for k, c in enumerate(corr))
    d = st.offset(r, tau)
    return st.p0 + np.outer(st.t, st.e) + d[:, None] * st.n


def _trace(img: np.ndarray, lens: _Lens, st: _Strip, pts: np.ndarray, ca: np.ndarray,
           cb: np.ndarray, straight: bool, s: int) -> tuple[np.ndarray, float] | None:
    """An edge's course followed over the whole side, close to its corners.

    ``pts`` (working pixels) is the edge found in the side's middle part; ``ca``, ``cb``
    the current corners at its ends.  A band of +-8 px along the edge, from 2.5 % of the
    frame off each corner, is sampled; per 12 px the median profile's gradient peak is
    followed from the middle outwards, each step searched within 1.5 px of the course
    extrapolated from the steps before (in raw pixels the lens bends the edge most near
    the corners, beyond what the middle part predicts).  A robust polynomial in t through
    the peaks (a line in undistorted pixels, a cubic in raw ones) is returned as points
    from corner to corner, with the spread (px) between the cubic and a quadratic at the
    corners (how uncertain the bend is where the edge was not followed; 0 for lines).
    ``None`` when the edge is not seen along most of the side.
    """
    t_mid = (pts - st.p0) @ st.e
    d_mid = (pts - st.p0) @ st.n
    base = np.polyfit(t_mid, d_mid, 1 if straight else 2)
    ta, tb = float((ca - st.p0) @ st.e), float((cb - st.p0) @ st.e)
    m = 0.025 * s
    t = np.arange(min(ta, tb) + m, max(ta, tb) - m, 2.0)
    if len(t) < 30:
        return None
    du = 0.25
    u = np.arange(-8.0, 8.0 + du / 2, du)
    tcs, grads = _trace_profiles(img, lens, st, base, t, u, du)
    t_in = ((t_mid.min() <= tcs) & (tcs <= t_mid.max()))
    mid_idx = np.nonzero(t_in)[0]
    if len(mid_idx) == 0:
        return None
    start = int(mid_idx[len(mid_idx) // 2])
    found = _follow_peaks(grads, tcs, u, du, start, straight)
    deg = 1 if straight else 3
    if len(found) < max(0.6 * len(grads), deg + 4):
        return None
    return _fit_traced(st, base, tcs, found, deg, straight, ta, tb)


def _trace_profiles(img: np.ndarray, lens: _Lens, st: _Strip, base: np.ndarray, t: np.ndarray,
                    u: np.ndarray, du: float) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """Gradient profiles across the edge per group of 6 columns, for :func:`_trace`.

    The band ``u`` (px) across the course ``base`` (polynomial in t) is sampled at the
    columns ``t``; per group, the median profile's colour-gradient magnitude over its
    median (``None`` where the group leaves the frame), and the group's mean t.
    """
    d = np.polyval(base, t)[None, :] + u[:, None]
    grid = st.p0 + t[None, :, None] * st.e + d[..., None] * st.n
    raw = lens.to_raw(grid).astype(np.float32)
    h, w = img.shape[:2]
    smp = cv2.remap(img, np.ascontiguousarray(raw[..., 0]), np.ascontiguousarray(raw[..., 1]),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    smp = smp.reshape(smp.shape[0], smp.shape[1], -1)
    valid = ((raw[..., 0] >= 1) & (raw[..., 0] <= w - 2) & (raw[..., 1] >= 1)
             & (raw[..., 1] <= h - 2))
    groups = np.array_split(np.arange(len(t)), max(len(t) // 6, 1))
    tcs = np.array([float(np.mean(t[cg])) for cg in groups])
    grads: list[np.ndarray | None] = []
    for cg in groups:
        if not np.all(valid[:, cg]):
            grads.append(None)
            continue
        prof = np.median(smp[:, cg], axis=1)
        sm = gaussian_filter1d(prof, 0.6 / du, axis=0, mode="nearest")
        g = np.sqrt(np.sum(np.gradient(sm, du, axis=0) ** 2, axis=1))
        grads.append(g / (np.median(g) + 1e-6))
    return tcs, grads


def _trace_peak(g: np.ndarray | None, u: np.ndarray, du: float,
                pred_u: float) -> tuple[float, float] | None:
    """(position, strength) of the gradient peak of profile ``g`` within 1 px of ``pred_u``
    (sub-sample by a parabola), or ``None`` when there is none of strength >= 2."""
    if g is None:
        return None
    inwin = np.abs(u - pred_u) <= 1.0
    j = int(np.argmax(np.where(inwin, g, -1.0)))
    if j in (0, len(g) - 1) or not inwin[j] or g[j] < 2.0:
        return None
    den = g[j - 1] - 2 * g[j] + g[j + 1]
    off = 0.5 * (g[j - 1] - g[j + 1]) / den if abs(den) > 1e-12 else 0.0
    return float(u[j] + np.clip(off, -0.5, 0.5) * du), float(g[j])


def _follow_peaks(grads: list[np.ndarray | None], tcs: np.ndarray, u: np.ndarray, du: float,
                  start: int, straight: bool) -> dict[int, tuple[float, float]]:
    """The edge's peak per group, followed from group ``start`` outwards both ways.

    Each group is searched around the course extrapolated from the (up to 15) nearest
    groups found so far (a line, or a quadratic in raw pixels), once 6 are found; around
    the starting course before that.
    """
    found: dict[int, tuple[float, float]] = {}
    for direction in (1, -1):
        k = start if direction == 1 else start - 1
        while 0 <= k < len(grads):
            ks = sorted(found, key=lambda q: abs(q - k))[:15]
            if len(ks) >= 6:
                fdeg = 1 if straight else 2
                tt = tcs[ks]
                c = np.polyfit(tt - tcs[k], [found[q][0] for q in ks], fdeg)
                pred = float(np.polyval(c, 0.0))
            else:
                pred = 0.0
            got = _trace_peak(grads[k], u, du, pred)
            if got is not None:
                found[k] = got
            k += direction
    return found


def _fit_traced(st: _Strip, base: np.ndarray, tcs: np.ndarray,
                found: dict[int, tuple[float, float]], deg: int, straight: bool, ta: float,
                tb: float) -> tuple[np.ndarray, float]:
    """Robust polynomial of degree ``deg`` through the followed peaks, as 200 points from
    t = ``ta`` to ``tb`` (the corners), and the spread against a quadratic at the ends
    (0 when ``straight``); see :func:`_trace`."""
    ks = np.array(sorted(found))
    tt = tcs[ks]
    pp_ = np.array([np.polyval(base, tcs[q]) + found[q][0] for q in ks])
    ww = np.sqrt(np.array([found[q][1] for q in ks]))
    tn = (tt - tt.mean()) / max(np.ptp(tt) / 2, 1e-9)
    keep = np.ones(len(tt), bool)
    coef = np.polyfit(tn, pp_, deg, w=ww)
    for _ in range(4):
        res = np.abs(np.polyval(coef, tn) - pp_)
        new = res < max(3 * 1.4826 * np.median(res[keep]), 0.3)
        if new.sum() < deg + 4 or np.array_equal(new, keep):
            break
        keep = new
        coef = np.polyfit(tn[keep], pp_[keep], deg, w=ww[keep])
    # points over the whole side, corners included, for the intersections
    t_out = np.linspace(min(ta, tb), max(ta, tb), 200)
    tn_out = (t_out - tt.mean()) / max(np.ptp(tt) / 2, 1e-9)
    d_out = np.polyval(coef, tn_out)
    spread = 0.0
    if not straight:
        quad = np.polyfit(tn[keep], pp_[keep], 2, w=ww[keep])
        spread = float(np.max(np.abs(np.polyval(quad, tn_out[[0, -1]]) - d_out[[0, -1]])))
    return st.p0 + np.outer(t_out, st.e) + d_out[:, None] * st.n, spread


def _corner(pa: np.ndarray, pb: np.ndarray, straight: bool) -> np.ndarray:
    """Intersection of two tank edges given as points along each (working pixels).

    Straight lines (undistorted pixels) are fitted with ``cv2.fitLine``; raw-pixel edges,
    bent by the lens, as cubics in their own frame, intersected by Newton's method.
    """
    if straight:
        la = cv2.fitLine(pa.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
        lb = cv2.fitLine(pb.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
        return _intersect(la[2:].astype(float), la[:2].astype(float),
                          lb[2:].astype(float), lb[:2].astype(float))

    def frame(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        c = p.mean(axis=0)
        e = np.linalg.svd(p - c)[2][0]
        nrm = np.array([-e[1], e[0]])
        return c, e, nrm, np.polyfit((p - c) @ e, (p - c) @ nrm, 3)

    def point(fr: tuple, u: float) -> np.ndarray:
        c, e, nrm, coef = fr
        return c + u * e + np.polyval(coef, u) * nrm

    fa, fb = frame(pa), frame(pb)
    x = _intersect(fa[0], fa[1], fb[0], fb[1])
    ua, ub = float((x - fa[0]) @ fa[1]), float((x - fb[0]) @ fb[1])
    for _ in range(20):
        res = point(fa, ua) - point(fb, ub)
        ja = (point(fa, ua + 1e-3) - point(fa, ua - 1e-3)) / 2e-3
        jb = (point(fb, ub + 1e-3) - point(fb, ub - 1e-3)) / 2e-3
        step = np.linalg.solve(np.column_stack([ja, -jb]), -res)
        ua, ub = ua + step[0], ub + step[1]
        if np.max(np.abs(step)) < 1e-6:
            break
    return point(fa, ua)


def _trace_corners(img: np.ndarray, lens: _Lens, sides: list[_Side], anchors: list[np.ndarray],
                   edges: list[np.ndarray], deltas: list[float], corners_w: np.ndarray,
                   straight: bool, s: int) -> tuple[np.ndarray, list[float]]:
    """The corners (working pixels) after tracing each side's anchor edge out to them.

    Two rounds: each side's anchor edge is followed by :func:`_trace` between the current
    corners, its waterline (``deltas`` off the anchor) replaced in ``edges`` (and the
    anchor in ``anchors``, both updated in place), and the corners intersected anew.
    Returns the corners and per side the bend spread at the corners (px).
    """
    spreads = [0.0] * 4
    for _ in range(2):
        for i, sd in enumerate(sides):
            got = _trace(img, lens, sd.strip, anchors[i], corners_w[i], corners_w[(i + 1) % 4],
                         straight, s)
            if got is not None:
                anchors[i] = got[0]
                edges[i] = got[0] + deltas[i] * sd.strip.n
                spreads[i] = got[1]
        corners_w = np.array([_corner(edges[i - 1], edges[i], straight) for i in range(4)])
    return corners_w, spreads
