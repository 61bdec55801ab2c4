"""Pose of a compromised head: fit of the trial's own rigid head template.

Why: a saturated glare hotspot makes the fish and the floor equally white, so the
silhouette ends at the hotspot's edge and the head window (a fixed fraction of the
silhouette) slides back with it; such frames used to be flagged and dropped, and the
frames at the edges of a glare stretch (glare just below the flag thresholds) were the
largest source of velocity error.  The head link is rigid, so its soft mask seen in
its own frame (origin at the head-window centroid, s forward along the heading, t to the
left) is the same in every frame.  It is learned from the trial's frames in clear view
(:meth:`HeadTemplate.add`) and, in a compromised frame, its pose (centroid and heading)
is fitted by Gauss-Newton least squares to the *unsaturated* pixels only
(:meth:`HeadTemplate.fit`), started from the motion prediction.

The fit is censored (:meth:`HeadTemplate.fit_censored`): a pixel the template is
certain about (deep inside or outside the head) whose coverage contradicts it -- a
specular glint on the robot's back, a shadow or dark floor line joined to a flank --
is left out together with its blurred rim, after a first fit and again after each refit.
Without that, fits of heads under glare are biased while their covariance looks small
(the glint's unsaturated rim biases the soft mask; docs/decisions/vision-fit-max-glare.md).

Next to glare a pixel's coverage is only a bound (``FitPixels.bound``): faint glare
lightens a dark robot towards the floor without looking like glare, and read as measured
a nose under it looked like floor, so the fit slid back
(docs/decisions/vision-fit-glare-zone.md).  A bounded pixel has
a one-sided (hinge) residual: it counts only where it is darker than the template says.

The fit is only used when it is well-determined: the visible, uncensored pixels must
carry enough of the template's outline (``cover``) and of its nose (``cover_nose``: it
alone fixes the position along the axis), its residual must look like the residual of
clean frames, and the covariance of the pose must be small compared with clean frames
(the thresholds are calibrated per trial on clean frames fitted the same way, see
:mod:`pipeline.vision.recovery`).  Otherwise the frame stays flagged: a pose is never
invented.  Fits that are not well-determined on their own (too little of the outline
seen: they may slide along the axis) are used only when they agree with the motion of
trusted frames (:mod:`pipeline.vision.gates`).  The accuracy of the recovered frames:
``docs/decisions/vision-fit-refine-ok.md``.  The fitter is a small Levenberg-Marquardt in
numba (~0.5 ms per fit), so the censoring rounds and two starts per frame are cheap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

#: a bounded pixel (next to glare) counts as seen where its coverage is within this of
#: the template's: the glare left it as it would be without
_BOUND_SEEN = 0.25


@dataclass
class FitPixels:
    """The pixels of one frame that a head fit uses (ROI around the blob, flattened).

    Attributes
    ----------
    x, y : world coordinates of the pixel centres, m.
    w : pixel world area relative to the ROI's median (weights).
    soft : soft fish coverage in [0, 1].
    valid : pixel neither washed out nor glare-like (its coverage is measured).
    bound : None, or per pixel (int8) where the coverage is only a bound (next to glare,
        not ``valid``): +1 the true coverage is at least ``soft`` (glare adds light, and
        lightens a robot darker than the floor towards the floor), -1 at most ``soft``
        (a robot brighter than the floor), 0 not usable.
    rows, cols, shape : where each pixel lies in its (h, w) ROI grid (None: unknown);
        :meth:`HeadTemplate.fit_censored` needs them to grow a censored region by its
        blurred rim.
    relaxed, relaxed_soft : None, or per pixel (int8, float32) the kind of
        :meth:`relax`'s last-resort pixels (1: fish-like off the blob, unusable and 0 in
        ``soft``; 2: measured next to those; 3: measured next to washed-out pixels;
        times the bound sign) and their coverage.
    """

    x: np.ndarray
    y: np.ndarray
    w: np.ndarray
    soft: np.ndarray
    valid: np.ndarray
    rows: np.ndarray | None = None
    cols: np.ndarray | None = None
    shape: tuple[int, int] | None = None
    bound: np.ndarray | None = None
    relaxed: np.ndarray | None = None
    relaxed_soft: np.ndarray | None = None

    def relax(self, level: int = 3) -> FitPixels | None:
        """The last-resort pixels (the fit of a frame nothing else recovers): where
        ``relaxed`` is non-zero, up to kind ``level``, the coverage is a bound of its
        sign, of ``relaxed_soft``: 1 fish-like pixels off the blob, 2 the measured pixels
        next to them, 3 the measured pixels next to washed-out ones.  None when no such
        pixel is there.
        """
        if self.relaxed is None or self.relaxed_soft is None:
            return None
        kind = np.abs(self.relaxed)
        r = (kind > 0) & (kind <= level)
        if not r.any():
            return None
        sign = np.sign(self.relaxed).astype(np.int8)
        bound = np.where(r, sign, 0 if self.bound is None else self.bound)
        return FitPixels(x=self.x, y=self.y, w=self.w, soft=self.relaxed_soft,
                         valid=self.valid & ~r, rows=self.rows, cols=self.cols,
                         shape=self.shape, bound=bound.astype(np.int8))  # fmt: skip

    def take(self, keep: np.ndarray) -> FitPixels:
        """The pixels where ``keep`` is true (their coverage, visibility and bounds); the
        subset has no ROI grid place (``rows``, ``cols`` None) and no last-resort kinds."""
        return FitPixels(x=self.x[keep], y=self.y[keep], w=self.w[keep],
                         soft=self.soft[keep], valid=self.valid[keep],
                         bound=None if self.bound is None else self.bound[keep])  # fmt: skip

    def with_valid(self, valid: np.ndarray, bound: np.ndarray | None = None) -> FitPixels:
        """The same pixels with another visibility mask (and bounds: default the same)."""
        return FitPixels(x=self.x, y=self.y, w=self.w, soft=self.soft, valid=valid,
                         rows=self.rows, cols=self.cols, shape=self.shape,
                         bound=self.bound if bound is None else bound)  # fmt: skip

    def usable(self) -> np.ndarray:
        """Pixels whose coverage enters a fit: measured, or bounded."""
        return self.valid if self.bound is None else self.valid | (self.bound != 0)

    def grow(self, mask: np.ndarray, radius_px: int) -> np.ndarray:
        """``mask`` (one value per pixel) grown by ``radius_px`` on the ROI grid."""
        if radius_px <= 0 or self.rows is None or self.cols is None or self.shape is None:
            return mask
        grid = np.zeros(self.shape, np.uint8)
        grid[self.rows[mask], self.cols[mask]] = 1
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1,) * 2)
        return cv2.dilate(grid, k)[self.rows, self.cols] > 0


@dataclass
class HeadFit:
    """Result of one template fit (window-centroid pose in world metres)."""

    cx: float
    cy: float
    ux: float
    uy: float
    resid: float  # rms residual of the visible pixels in the template's domain
    std_m: float  # largest position standard deviation (Gauss-Newton covariance), m
    std_rad: float  # heading standard deviation, rad
    cover: float  # fraction of the template's outline weight on visible pixels
    n_px: int  # visible pixels used
    success: bool
    n_censored: int = 0  # pixels left out as inconsistent with the template (fit_censored)
    cover_nose: float = 0.0  # the same as ``cover`` for the nose's outline alone


class HeadTemplate:
    """Mean soft mask of the rigid head in its own frame, on a fine grid.

    Parameters
    ----------
    mpp
        metres per work pixel (sets the grid cell: half a pixel).
    s_range
        extent along the axis relative to the window centroid, m: from behind the window
        (the body continues there: coverage ~1) to ahead of the nose.
    t_half
        half extent across the axis, m (beyond the head's flanks).
    nose_band_m
        the nose's outline (for ``HeadFit.cover_nose``): the template's outline ahead of
        this distance behind its front along the axis.
    """

    def __init__(self, mpp: float, s_range: tuple[float, float] = (-0.17, 0.20),
                 t_half: float = 0.075, nose_band_m: float = 0.04) -> None:  # fmt: skip
        self.h = 0.5 * mpp
        self.nose_band_m = nose_band_m
        self.nose_s = math.nan
        self.s0, self.s1 = s_range
        self.t_half = t_half
        self.ns = int(math.ceil((self.s1 - self.s0) / self.h)) + 1
        self.nt = int(math.ceil(2 * t_half / self.h)) + 1
        self._sum = np.zeros((self.ns, self.nt))
        self._wt = np.zeros((self.ns, self.nt))
        self.n_frames = 0
        self._T: np.ndarray | None = None
        self._Ts: np.ndarray | None = None
        self._Tt: np.ndarray | None = None
        self._G: np.ndarray | None = None

    # ---- learning -------------------------------------------------------------------
    def add(self, px: FitPixels, cx: float, cy: float, ux: float, uy: float) -> None:
        """Accumulate one clear frame's soft mask at its measured pose."""
        s, t = self._local(px, cx, cy, ux, uy)
        i = np.rint((s - self.s0) / self.h).astype(int)
        j = np.rint((t + self.t_half) / self.h).astype(int)
        m = px.valid & (i >= 0) & (i < self.ns) & (j >= 0) & (j < self.nt)
        np.add.at(self._sum, (i[m], j[m]), px.w[m] * px.soft[m])
        np.add.at(self._wt, (i[m], j[m]), px.w[m])
        self.n_frames += 1
        self._T = None

    def _build(self) -> None:
        # normalised convolution: fills cells no pixel centre fell on, and smooths at
        # the scale of a quarter pixel (the data are pixel-averaged coverages already)
        k = (5, 5)
        num = cv2.GaussianBlur(self._sum, k, 0.8)
        den = cv2.GaussianBlur(self._wt, k, 0.8)
        T = np.where(den > 1e-9, num / np.maximum(den, 1e-12), 0.0)
        self._T = T
        self._Ts, self._Tt = (g / self.h for g in np.gradient(T))
        # outline weight: where the template changes (the edges carry the pose)
        self._G = self._Ts**2 + self._Tt**2
        # the nose: the template's front outline along its axis (t = 0), where T falls
        # through 1/2; the outline ahead of ``nose_s - nose_band_m`` alone fixes the
        # position along the axis (the flanks behind it are nearly straight)
        axis = T[:, self.nt // 2]
        ahead = np.flatnonzero(axis >= 0.5)
        self.nose_s = self.s0 + float(ahead.max()) * self.h if ahead.size else math.nan

    def build(self) -> None:
        """Make the template from the frames added so far (else done by the first fit;
        call it before fitting from several threads)."""
        if self._T is None:
            self._build()

    @property
    def ready(self) -> bool:
        """Enough clear frames averaged (sub-pixel offsets sample the grid densely)."""
        return self.n_frames >= 12

    # ---- evaluation -----------------------------------------------------------------
    def _local(self, px: FitPixels, cx: float, cy: float, ux: float, uy: float
               ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        dx, dy = px.x.astype(np.float64) - cx, px.y.astype(np.float64) - cy
        return dx * ux + dy * uy, -dx * uy + dy * ux

    def fit(self, px: FitPixels, start: tuple[float, float, float, float]) -> HeadFit:
        """Least-squares pose of the template on the visible pixels of one frame.

        Parameters
        ----------
        px
            the frame's pixels (:class:`FitPixels`).
        start
            (cx, cy, ux, uy) start pose (the motion prediction or the measured pose).

        Returns
        -------
        HeadFit
            ``success`` False when the optimiser failed or too few pixels were visible
            (the thresholds on ``cover``, ``resid`` and ``std_m`` are applied by the
            caller).
        """
        if self._T is None:
            self._build()
        assert self._T is not None and self._Ts is not None and self._Tt is not None
        assert self._G is not None
        cx0, cy0, ux0, uy0 = start
        v = px.usable()
        n_vis = int(np.count_nonzero(v))
        if n_vis < 20:
            return HeadFit(cx0, cy0, ux0, uy0, math.inf, math.inf, math.inf, 0.0, 0, False)
        x, y, w, soft = (np.ascontiguousarray(a[v], dtype=np.float64)
                         for a in (px.x, px.y, px.w, px.soft))  # fmt: skip
        bound = (np.zeros(x.size, np.int8) if px.bound is None
                 else np.ascontiguousarray(np.where(px.valid, 0, px.bound)[v], np.int8))
        out = np.empty(13)
        _gauss_newton(x, y, w, soft, bound, self._T, self._Ts, self._Tt, self._G, self.s0,
                      self.t_half, self.h, cx0, cy0, math.atan2(uy0, ux0), 30, out)
        cx, cy, th, rr, n_in_f, conv = out[0], out[1], out[2], out[3], out[4], out[5]
        seen = out[12]
        n_in = int(n_in_f)
        ux, uy = math.cos(th), math.sin(th)
        if not math.isfinite(cx + cy + th + rr) or n_in < 20:
            return HeadFit(cx0, cy0, ux0, uy0, math.inf, math.inf, math.inf, 0.0, n_in, False)
        JtJ = np.array([[out[6], out[7], out[8]], [out[7], out[9], out[10]],
                        [out[8], out[10], out[11]]])  # fmt: skip
        sig2 = rr / max(n_in - 3, 1)
        try:
            cov = sig2 * np.linalg.inv(JtJ)
            std_m = float(math.sqrt(max(np.linalg.eigvalsh(cov[:2, :2]).max(), 0.0)))
            std_rad = float(math.sqrt(max(cov[2, 2], 0.0)))
        except np.linalg.LinAlgError:
            std_m = std_rad = math.inf
        # outline weight seen: visible pixels over all pixels of the domain at this pose
        Ta, Ga, ina, sa = self._values(px, (cx, cy, ux, uy))
        wa = px.w * Ga * ina
        tot = float(np.sum(wa))
        cover = seen / tot if tot > 0 else 0.0
        nose = sa >= self.nose_s - self.nose_band_m
        tot_n = float(np.sum(wa[nose]))
        cover_nose = float(np.sum(wa[nose & _seen(px, Ta)])) / tot_n if tot_n > 0 else 0.0
        return HeadFit(cx=float(cx), cy=float(cy), ux=ux, uy=uy,
                       resid=float(math.sqrt(rr / max(n_in, 1))), std_m=std_m,
                       std_rad=std_rad, cover=float(cover), n_px=n_in,
                       success=bool(conv > 0.5) and n_in >= 20,
                       cover_nose=cover_nose)  # fmt: skip

    def values(self, px: FitPixels, pose: tuple[float, float, float, float]
               ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Template value at every pixel for a pose (cx, cy, ux, uy), and in-domain."""
        T, _, inside, _ = self._values(px, pose)
        return T, inside

    def _values(self, px: FitPixels, pose: tuple[float, float, float, float]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Template value, outline weight, in-domain and s of every pixel (one pass)."""
        if self._T is None:
            self._build()
        assert self._T is not None and self._G is not None
        n = px.x.size
        T, G, s = np.empty(n), np.empty(n), np.empty(n)
        inside = np.empty(n, np.bool_)
        _sample_values(px.x, px.y, self._T, self._G, self.s0, self.t_half, self.h,
                       *(float(v) for v in pose), T, G, inside, s)  # fmt: skip
        return T, G, inside, s

    def fit_censored(self, px: FitPixels, start: tuple[float, float, float, float], *,
                     outlier: float = 0.4, core: float = 0.02, rim_px: int = 2,
                     rounds: int = 3) -> HeadFit:  # fmt: skip
        """:meth:`fit` that leaves out the pixels the template cannot explain.

        Why: a specular glint on the robot's back makes fish pixels look like floor, a
        shadow or a dark floor line joined to a flank makes floor pixels look like fish;
        read as coverage either biases the fit (2-28 mm under glare, measured on the
        virtual tank).  After a first fit, a pixel is an outlier where the template is
        certain -- deep inside (``T >= 1 - core``) yet the coverage is more than
        ``outlier`` lower, or deep outside (``T <= core``) yet more than ``outlier``
        higher; the outliers grown by ``rim_px`` (the blurred rim of a glint or shadow,
        which reaches the outline with a smaller, still biased, change) are censored:
        they carry no information, neither fish nor floor.  The pose is refitted from the
        last one on the remaining pixels, up to ``rounds`` times, until the censored set
        no longer changes.  Only pixels certain in the template are ever outlier seeds,
        so an outline a pixel off is corrected, not censored; what is censored lowers
        ``cover`` (the caller's test of how much of the outline was seen).

        Parameters
        ----------
        px
            the frame's pixels; ``rows``/``cols``/``shape`` set (else no rim growth).
        start
            (cx, cy, ux, uy) start pose.
        outlier, core, rim_px, rounds : keyword-only
            see above.

        Returns
        -------
        HeadFit
            with ``n_censored`` the pixels left out besides the invisible ones.
        """
        f = self.fit(px, start)
        bound = px.bound
        cur = px
        for _ in range(max(0, rounds)):
            if not f.success:
                break
            T, inside = self.values(px, (f.cx, f.cy, f.ux, f.uy))
            soft = px.soft
            looks_floor = (T >= 1.0 - core) & (soft < T - outlier)
            looks_fish = (T <= core) & (soft > T + outlier)
            if bound is not None:
                # a bounded pixel contradicts the template only against its bound (a
                # robot pixel lightened by glare towards the floor is what it allows)
                looks_floor &= ~(bound > 0)
                looks_fish &= ~(bound < 0)
            out = px.grow(inside & (looks_floor | looks_fish), rim_px) & inside
            valid = px.valid & ~out
            new_bound = None if bound is None else np.where(out, 0, bound).astype(np.int8)
            if np.array_equal(valid, cur.valid) and (
                    bound is None or np.array_equal(new_bound, cur.bound)):  # fmt: skip
                break
            cur = px.with_valid(valid, new_bound)
            f = self.fit(cur, (f.cx, f.cy, f.ux, f.uy))
        f.n_censored = int(np.count_nonzero(px.usable() & ~cur.usable()))
        return f


def _seen(px: FitPixels, T: np.ndarray) -> np.ndarray:
    """Pixels whose coverage was seen at a pose (template values ``T``): measured, or
    bounded and agreeing with the template."""
    if px.bound is None:
        return px.valid
    return px.valid | ((px.bound != 0) & (np.abs(px.soft - T) < _BOUND_SEEN))


@njit(cache=True, nogil=True)
def _bilinear(A: np.ndarray, i: int, j: int, a: float, b: float) -> float:
    """Bilinear interpolation of ``A`` at cell (i, j) + fractions (a, b)."""
    return ((1 - a) * (1 - b) * A[i, j] + a * (1 - b) * A[i + 1, j]
            + (1 - a) * b * A[i, j + 1] + a * b * A[i + 1, j + 1])  # fmt: skip


@njit(cache=True, nogil=True)
def _normal_equations(x: np.ndarray, y: np.ndarray, w: np.ndarray, soft: np.ndarray,
                      bound: np.ndarray, T: np.ndarray, Ts: np.ndarray, Tt: np.ndarray,
                      G: np.ndarray,
                      s0: float, t_half: float, h: float, cx: float, cy: float, th: float,
                      out: np.ndarray, seen: bool = False) -> None:  # fmt: skip
    """Residual sum, in-domain count, J^T J (6 entries), J^T r (3) and outline weight
    seen, at one pose; ``out`` (12,) = (rr, n_in, JtJ00, 01, 02, 11, 12, 22, g0, g1, g2)
    and out[11] = seen outline weight (only with ``seen``: the final pose).

    A pixel with ``bound`` +1 (-1) has a residual only where its coverage is above
    (below) the template's -- a one-sided (hinge) residual: the glare that lightened it
    may hide the robot, it cannot add one; such a pixel counts as seen where it agrees
    with the template (within ``_BOUND_SEEN``)."""
    ns, nt = T.shape
    ux, uy = np.cos(th), np.sin(th)
    for k in range(12):
        out[k] = 0.0
    for k in range(x.size):
        dx, dy = x[k] - cx, y[k] - cy
        s = dx * ux + dy * uy
        t = -dx * uy + dy * ux
        fi = (s - s0) / h
        fj = (t + t_half) / h
        if fi < 0 or fi > ns - 1.001 or fj < 0 or fj > nt - 1.001:
            continue  # outside the template's domain: no residual
        i, j = int(fi), int(fj)
        a, b = fi - i, fj - j
        tv = _bilinear(T, i, j, a, b)
        ts = _bilinear(Ts, i, j, a, b)
        tt = _bilinear(Tt, i, j, a, b)
        bk = bound[k]
        if bk != 0 and bk * (soft[k] - tv) <= 0.0:
            # inside its bound: no residual (it may be seen, though)
            if seen and abs(soft[k] - tv) < _BOUND_SEEN:
                out[11] += w[k] * _bilinear(G, i, j, a, b)
            continue
        sw = np.sqrt(w[k])
        r = sw * (soft[k] - tv)
        # d(s, t)/d(cx, cy, theta) = (-ux, -uy, t), (uy, -ux, -s); dr = -sw dT
        j0 = -sw * (-ts * ux + tt * uy)
        j1 = -sw * (-ts * uy - tt * ux)
        j2 = -sw * (ts * t - tt * s)
        out[0] += r * r
        out[1] += 1.0
        out[2] += j0 * j0
        out[3] += j0 * j1
        out[4] += j0 * j2
        out[5] += j1 * j1
        out[6] += j1 * j2
        out[7] += j2 * j2
        out[8] += j0 * r
        out[9] += j1 * r
        out[10] += j2 * r
        if seen and (bk == 0 or abs(soft[k] - tv) < _BOUND_SEEN):
            out[11] += w[k] * _bilinear(G, i, j, a, b)


@njit(cache=True, nogil=True)
def _gauss_newton(x: np.ndarray, y: np.ndarray, w: np.ndarray, soft: np.ndarray,
                  bound: np.ndarray, T: np.ndarray, Ts: np.ndarray, Tt: np.ndarray, G: np.ndarray,
                  s0: float, t_half: float, h: float, cx: float, cy: float, th: float,
                  max_iter: int, out: np.ndarray) -> None:  # fmt: skip
    """Levenberg-Marquardt pose (cx, cy, theta) of the template on the pixels.

    ``out`` (13,) = (cx, cy, theta, residual sum, in-domain count, converged, J^T J
    entries 00, 01, 02, 11, 12, 22, seen outline weight) at the final pose.
    """
    ne = np.empty(12)
    _normal_equations(x, y, w, soft, bound, T, Ts, Tt, G, s0, t_half, h, cx, cy, th, ne)
    cost = ne[0]
    lam = 1e-3
    conv = 0.0
    A = np.empty((3, 3))
    g = np.empty(3)
    trial = np.empty(12)
    for _ in range(max_iter):
        A[0, 0], A[0, 1], A[0, 2] = ne[2], ne[3], ne[4]
        A[1, 0], A[1, 1], A[1, 2] = ne[3], ne[5], ne[6]
        A[2, 0], A[2, 1], A[2, 2] = ne[4], ne[6], ne[7]
        g[0], g[1], g[2] = ne[8], ne[9], ne[10]
        improved = False
        for _inner in range(10):
            M = A.copy()
            for d in range(3):
                M[d, d] += lam * max(A[d, d], 1e-12)
            if abs(np.linalg.det(M)) < 1e-300:
                lam *= 10.0
                continue
            dp = -np.linalg.solve(M, g)
            _normal_equations(x, y, w, soft, bound, T, Ts, Tt, G, s0, t_half, h,
                              cx + dp[0], cy + dp[1], th + dp[2], trial)  # fmt: skip
            if trial[1] >= 20 and trial[0] <= cost:
                cx, cy, th = cx + dp[0], cy + dp[1], th + dp[2]
                small = (abs(dp[0]) < 1e-5 and abs(dp[1]) < 1e-5 and abs(dp[2]) < 1e-4)
                rel = (cost - trial[0]) <= 1e-8 * max(cost, 1e-30)
                cost = trial[0]
                ne[:] = trial
                lam = max(lam / 3.0, 1e-7)
                improved = True
                if small or rel:
                    conv = 1.0
                break
            lam *= 4.0
        if not improved:
            conv = 1.0  # no step lowers the cost: a (local) minimum
            break
        if conv > 0.5:
            break
    _normal_equations(x, y, w, soft, bound, T, Ts, Tt, G, s0, t_half, h, cx, cy, th, ne,
                      True)
    out[0], out[1], out[2], out[3], out[4], out[5] = cx, cy, th, ne[0], ne[1], conv
    out[6], out[7], out[8], out[9], out[10], out[11] = ne[2], ne[3], ne[4], ne[5], ne[6], ne[7]
    out[12] = ne[11]


@njit(cache=True, nogil=True)
def _sample_values(x: np.ndarray, y: np.ndarray, T: np.ndarray, G: np.ndarray, s0: float,
                   t_half: float, h: float, cx: float, cy: float, ux: float, uy: float,
                   outT: np.ndarray, outG: np.ndarray, inside: np.ndarray,
                   outS: np.ndarray) -> None:  # fmt: skip
    """Bilinear T and G at every pixel for one pose (0 outside the domain), in-domain
    flags and the pixels' s coordinates."""
    ns, nt = T.shape
    for k in range(x.size):
        dx, dy = x[k] - cx, y[k] - cy
        s = dx * ux + dy * uy
        t = -dx * uy + dy * ux
        outS[k] = s
        fi = (s - s0) / h
        fj = (t + t_half) / h
        if fi < 0 or fi > ns - 1.001 or fj < 0 or fj > nt - 1.001:
            inside[k] = False
            outT[k] = 0.0
            outG[k] = 0.0
            continue
        inside[k] = True
        i, j = int(fi), int(fj)
        a, b = fi - i, fj - j
        outT[k] = _bilinear(T, i, j, a, b)
        outG[k] = _bilinear(G, i, j, a, b)
