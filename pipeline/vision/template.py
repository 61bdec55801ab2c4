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

The fit is only used when it is well-determined: the visible pixels must carry enough of
the template's outline (``cover``), its residual must look like the residual of clean
frames, and the covariance of the pose must be small compared with clean frames (the
thresholds are calibrated per trial on clean frames fitted the same way, see
:func:`pipeline.vision.tracker._finish`).  Otherwise the frame stays flagged: a pose is
never invented.

Where it works, measured on the virtual tank: heads flagged for their shape alone (a
shadow joined to a flank, a window grown or cut without glare on it) are fitted to
0.1-1 mm.  Heads under glare are not: even with the saturated and glare-like pixels left
out, the hotspot's unsaturated rim biases the soft mask, and the fits were 2-28 mm off
while their covariance claimed 0.2-0.4 mm, so the tracker does not use them
(``TrackOptions.fit_max_glare``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import optimize


@dataclass
class FitPixels:
    """The pixels of one frame that a head fit uses (ROI around the blob, flattened).

    Attributes
    ----------
    x, y : world coordinates of the pixel centres, m.
    w : pixel world area relative to the ROI's median (weights).
    soft : soft fish coverage in [0, 1].
    valid : pixel neither washed out nor glare-like (its coverage is measured).
    """

    x: np.ndarray
    y: np.ndarray
    w: np.ndarray
    soft: np.ndarray
    valid: np.ndarray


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
    """

    def __init__(self, mpp: float, s_range: tuple[float, float] = (-0.17, 0.20),
                 t_half: float = 0.075) -> None:  # fmt: skip
        self.h = 0.5 * mpp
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

    @property
    def ready(self) -> bool:
        """Enough clear frames averaged (sub-pixel offsets sample the grid densely)."""
        return self.n_frames >= 12

    # ---- evaluation -----------------------------------------------------------------
    def _local(self, px: FitPixels, cx: float, cy: float, ux: float, uy: float
               ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        dx, dy = px.x.astype(np.float64) - cx, px.y.astype(np.float64) - cy
        return dx * ux + dy * uy, -dx * uy + dy * ux

    def _sample(self, s: np.ndarray, t: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Bilinear template value, its s and t derivatives, outline weight, in-domain."""
        assert self._T is not None and self._Ts is not None and self._Tt is not None
        fi = (s - self.s0) / self.h
        fj = (t + self.t_half) / self.h
        inside = (fi >= 0) & (fi <= self.ns - 1.001) & (fj >= 0) & (fj <= self.nt - 1.001)
        fi = np.clip(fi, 0, self.ns - 1.001)
        fj = np.clip(fj, 0, self.nt - 1.001)
        i, j = fi.astype(int), fj.astype(int)
        a, b = fi - i, fj - j

        def bil(A: np.ndarray) -> np.ndarray:
            return ((1 - a) * (1 - b) * A[i, j] + a * (1 - b) * A[i + 1, j]
                    + (1 - a) * b * A[i, j + 1] + a * b * A[i + 1, j + 1])  # fmt: skip

        assert self._G is not None
        return bil(self._T), bil(self._Ts), bil(self._Tt), bil(self._G), inside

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
        cx0, cy0, ux0, uy0 = start
        th0 = math.atan2(uy0, ux0)
        v = px.valid
        x, y, w, soft = (a[v].astype(np.float64) for a in (px.x, px.y, px.w, px.soft))
        sw = np.sqrt(w)

        def parts(p: np.ndarray):
            ux, uy = math.cos(p[2]), math.sin(p[2])
            dx, dy = x - p[0], y - p[1]
            s, t = dx * ux + dy * uy, -dx * uy + dy * ux
            T, Ts, Tt, G, inside = self._sample(s, t)
            return ux, uy, s, t, T, Ts, Tt, G, inside

        def fun(p: np.ndarray) -> np.ndarray:
            *_, T, _, _, _, inside = parts(p)
            return np.where(inside, sw * (soft - T), 0.0)

        def jac(p: np.ndarray) -> np.ndarray:
            ux, uy, s, t, _, Ts, Tt, _, inside = parts(p)
            # d(s, t)/d(cx, cy, theta) = (-ux, -uy, t), (uy, -ux, -s)
            g = -np.where(inside, sw, 0.0)
            return np.stack([g * (-Ts * ux + Tt * uy), g * (-Ts * uy - Tt * ux),
                             g * (Ts * t - Tt * s)], axis=1)  # fmt: skip

        if x.size < 20:
            return HeadFit(cx0, cy0, ux0, uy0, math.inf, math.inf, math.inf, 0.0, 0, False)
        try:
            res = optimize.least_squares(fun, np.array([cx0, cy0, th0]), jac=jac,
                                         method="lm", x_scale=np.array([0.005, 0.005, 0.02]),
                                         max_nfev=60)  # fmt: skip
        except (ValueError, np.linalg.LinAlgError):
            return HeadFit(cx0, cy0, ux0, uy0, math.inf, math.inf, math.inf, 0.0, 0, False)
        p = res.x
        ux, uy, s, t, T, _, _, G, inside = parts(p)
        n_in = int(np.count_nonzero(inside))
        r = res.fun
        dof = max(n_in - 3, 1)
        sig2 = float(r @ r) / dof
        J = res.jac
        try:
            cov = sig2 * np.linalg.inv(J.T @ J)
            std_m = float(math.sqrt(max(np.linalg.eigvalsh(cov[:2, :2]).max(), 0.0)))
            std_rad = float(math.sqrt(max(cov[2, 2], 0.0)))
        except np.linalg.LinAlgError:
            std_m = std_rad = math.inf
        # outline weight seen: visible pixels over all pixels of the domain at this pose
        dxa, dya = px.x.astype(np.float64) - p[0], px.y.astype(np.float64) - p[1]
        sa, ta = dxa * ux + dya * uy, -dxa * uy + dya * ux
        _, _, _, Ga, ina = self._sample(sa, ta)
        tot = float(np.sum(px.w.astype(np.float64) * Ga * ina))
        seen = float(np.sum(w * G * inside))
        cover = seen / tot if tot > 0 else 0.0
        return HeadFit(cx=float(p[0]), cy=float(p[1]), ux=ux, uy=uy,
                       resid=float(math.sqrt(float(r @ r) / max(n_in, 1))), std_m=std_m,
                       std_rad=std_rad, cover=cover, n_px=n_in,
                       success=bool(res.success) and n_in >= 20)  # fmt: skip
