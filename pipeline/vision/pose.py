"""The fish in one frame: blob selection, soft mask and pose in tank metres.

Per frame the tracker looks only at a region of interest (ROI) around the predicted
position.  In it:

1. :func:`pipeline.vision._kernels.foreground` classifies pixels (fish-like, glare-like)
   against the background model and gives each pixel a *soft alpha*: the fraction of
   the pixel covered by the fish, from the mixing model ``I = (1 - a) B + a C`` projected
   on the learned contrast direction.
2. The fish blob is the connected component nearest the prediction; its holes are
   filled (the robot is opaque: highlights and caustics on its back must not make holes).
3. Soft mask (sub-pixel accuracy): alpha is 1 well inside the blob, 0 well outside, and
   in a band of +-2 px around the 0.5-level outline it is the measured alpha re-scaled
   between the *local* outside and inside levels (normalised box filters of the rings
   just outside and just inside the band).  The local outside level removes what a
   shadow, a caustic line or a slightly wrong background adds next to the fish; the
   inside level follows the fish's own shading.
4. Pose, in world metres (every pixel mapped through the calibrated camera model):

   * head window: the part of the body in front of a cut placed ``head_cut_m`` behind
     the window's own centroid (fixed point, found by iteration).  It is a rigid part of
     the head link (front ~0.27 m of the 0.35 m link), so tail beats do not move it;
   * heading = principal axis of the head window (second moments of the soft mask);
   * the window centroid is a point fixed on the head; the head-link CM lies
     ``nose_offset - 0.19 m`` ahead of it, where the nose offset (window centroid ->
     nose) is calibrated per trial from the soft-mask samples around the nose collected
     over all frames: the tip of a blurred outline fitted to them
     (:func:`pipeline.vision.nose_tip.nose_tip`), not from truth;
   * moments are world-area moments: each pixel is weighted by its area in the tank
     plane (lens distortion and perspective make pixels unequal by several per cent);
   * fin tip: J1 from the head pose, J3 on the circle of radius L1 + L2 around it (the
     thin peduncle), the fin's own centroid gives its direction from J3 and the tip lies
     L3 along it -- the model's tip sits in the fork of the caudal fin, not on the
     outline.  Glare over the fin gives no tip (NaN) rather than a wrong one.

The numeric core (soft mask assembly, head-window fixed point, nose samples, fin tip)
is the numba kernel :func:`pipeline.vision._kernels.pose_core`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.vision._kernels import (
    contrast_washed,
    fit_pixel_maps,
    foreground,
    gather_near,
    grow_tail,
    pick_blob,
    pose_core,
    rings,
)
from pipeline.vision.kernel_params import ForegroundParams, PoseGeometry, PoseResult, pack_prior
from pipeline.vision.nose_tip import nose_offset, nose_tip, tip_profile  # noqa: F401 (re-exported)
from pipeline.vision.template import FitPixels

if TYPE_CHECKING:
    from pipeline.vision.body_fit import ChainFit

_K3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
_K5 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
_K9 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))
#: nose samples one frame may give (the kernel's buffer; a head has a few hundred)
NOSE_SAMPLES_MAX = 512


@dataclass
class Appearance:
    """What the tracker learned about the fish and the floor of one video.

    Attributes
    ----------
    d : (3,) unit contrast direction (BGR, whitened by the floor's variability).
    fish : (3,) typical fish colour (BGR).
    delta : (3,) typical fish-minus-floor difference (BGR).
    params : (11,) packed kernel parameters (:class:`~.kernel_params.ForegroundParams`,
        read back as :attr:`settings`).
    area_m2 : typical silhouette area (m^2).
    snr : contrast along d in floor-noise standard deviations.
    """

    d: np.ndarray
    fish: np.ndarray
    delta: np.ndarray
    params: np.ndarray
    area_m2: float
    snr: float = float("nan")

    @functools.cached_property
    def settings(self) -> ForegroundParams:
        """The kernel parameters by name (``params`` is not changed after construction)."""
        return ForegroundParams.unpack(self.params)


@dataclass
class Measurement:
    """One frame's raw measurement (before the per-trial nose calibration)."""

    cx: float  # head-window centroid, world m
    cy: float
    ux: float  # head axis (unit, towards the nose)
    uy: float
    tipx: float  # fin tip, world m
    tipy: float
    area_px: float  # silhouette area, px (stored resolution)
    area_m2: float
    n_blobs: int
    contrast: float  # median fish-floor difference along d, robust sigmas
    glare_frac: float  # fraction of the head window's outline band covered by glare
    skew: float  # third moment of the mass along -u (> 0: tail behind, as expected)
    touches_frame: bool
    wall_dist: float  # closest silhouette point to a tank wall, m
    bbox: tuple[int, int, int, int]  # solid blob box in frame px (x0, y0, x1, y1)
    centroid_px: tuple[float, float]  # solid blob centroid, frame px
    nose_s: np.ndarray  # soft-mask samples around the nose: along the axis (m) ...
    nose_t: np.ndarray  # ... across it (m) ...
    nose_a: np.ndarray  # ... and their alpha
    contour: np.ndarray | None = None  # outline in frame px (for overlays)
    iterations: int = 0
    front_m: float = float("nan")  # front end of the soft mask ahead of (cx, cy), m
    win_area_m2: float = float("nan")  # head-window area, m^2
    win_width_m: float = float("nan")  # head window's lateral standard deviation, m
    washed_frac: float = 0.0  # outline ring around the head window that is washed out
    # the pixels a head-template fit would use (pipeline.vision.template):
    # ``fit_src(rim_px)`` must be called while the frame is in memory and returns a
    # thunk that makes them later (only when a fit is needed); the tracker drops it
    # unless it keeps the thunk in ``fit_px``
    fit_src: Callable[..., Callable[[], FitPixels]] | None = None
    fit_px: Callable[[], FitPixels] | None = None
    # the whole body's chain fitted to the frame (pipeline.vision.body_fit; None: not
    # fitted)
    chain: ChainFit | None = None
    # the region of interest the frame was measured in, frame px (x0, y0, x1, y1): where
    # ``fit_src``'s pixels lie (pipeline.vision.body_evidence reads their colours)
    roi: tuple[int, int, int, int] | None = None


@dataclass
class Geometry:
    """Per-video constants of the pose computation (scale and robot geometry)."""

    mpp: float  # metres per stored pixel (tank centre)
    head_cut_m: float = 0.14
    tank_size_m: tuple[float, float] = DEFAULT_TANK_SIZE_M
    min_area_px: float = 20.0
    head_length_m: float = 0.35  # L0: nose -> J1
    mid_length_m: float = 0.09  # L1 + L2: J1 -> J3
    fin_length_m: float = 0.11  # L3: J3 -> fin tip


def _solid_from_component(lab: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Hole-free mask of component ``k`` and its outer contour (in ``lab``'s pixels).

    ``lab`` may be the component's bounding box only: the outline and the filled mask are
    the same as in the whole label image (checked on 3000 random blobs, many touching the
    border).
    """
    comp = (lab == k).astype(np.uint8)
    contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return comp, np.zeros((0, 1, 2), np.int32)
    c = max(contours, key=cv2.contourArea)
    solid = np.zeros_like(comp)
    cv2.drawContours(solid, [c], -1, 1, thickness=-1)
    solid |= comp
    return solid, c


def _merge_split(lab: np.ndarray, stats: np.ndarray, cents: np.ndarray, pieces: np.ndarray,
                 k: int, ref_area_px: float, reach: int = 3) -> int:
    """Join to component ``k`` the fish-sized pieces the fish was split into.

    A dark line of the floor (grout, a painted grid) or a caustic across a dark robot
    leaves a gap of a pixel or two where the fish does not stand out, and the silhouette
    falls apart in two; tracking the piece nearest the prediction then cuts the head
    off.  A piece (any size) within ``reach`` px (~2.5 cm) of ``k`` is joined (the gap
    bridged) when ``k`` alone is too small for the fish and both together are not too
    large.  ``lab``, ``stats`` and
    ``cents`` are updated in place; returns the label of the joined component.
    """
    area_k = float(stats[k, cv2.CC_STAT_AREA])
    if area_k >= 0.85 * ref_area_px:
        return k
    comp = (lab == k).astype(np.uint8)
    ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach + 1, 2 * reach + 1))
    near = cv2.dilate(comp, ker)
    joined = comp.copy()
    total = area_k
    for j in pieces:
        j = int(j)
        if j == k:
            continue
        aj = float(stats[j, cv2.CC_STAT_AREA])
        if total + aj > 1.25 * ref_area_px:
            continue
        cj = lab == j
        if not np.any(near[cj]):
            continue
        joined[cj] = 1
        total += aj
    if total == area_k:
        return k
    bridged = cv2.morphologyEx(joined, cv2.MORPH_CLOSE, ker)
    lab[bridged > 0] = k
    ys, xs = np.nonzero(lab == k)
    x0, y0 = int(xs.min()), int(ys.min())
    stats[k, :5] = (x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1, xs.size)
    cents[k] = (float(xs.mean()), float(ys.mean()))
    return k


def measure_frame(
    frame: np.ndarray,
    roi: tuple[int, int, int, int],
    bg,
    app: Appearance,
    X: np.ndarray,
    Y: np.ndarray,
    geo: Geometry,
    *,
    area: np.ndarray | None = None,
    prior_px: tuple[float, float] | None = None,
    prior_u: tuple[float, float] | None = None,
    prior_c: tuple[float, float] | None = None,
    ref_area_px: float | None = None,
    nose_offset_m: float = 0.154,
    keep_contour: bool = False,
    sat_level: float = 235.0,
    debug: dict | None = None,
) -> tuple[Measurement | None, str]:
    """Find the fish in ``roi`` of ``frame`` and measure its pose.

    Parameters
    ----------
    frame, roi
        (H, W, 3) uint8 frame (work resolution); (x0, y0, x1, y1) frame pixels.
    bg, app, geo
        :class:`~pipeline.vision.background.BackgroundModel`, learned
        :class:`Appearance`, scale and window constants.
    X, Y
        (H, W) float32 world coordinates (m) of every pixel centre (swim-depth plane).
    area : keyword-only
        (H, W) float32 world area of every pixel (m^2): moments are world-area moments
        (lens distortion and perspective make pixels unequal in the tank plane).
    prior_px, prior_u, prior_c : keyword-only
        predicted blob centroid (frame px: the component nearest to it is taken),
        previous head axis (world, unit: keeps the heading's sign continuous), predicted
        head-window centroid (world m; with ``prior_u`` the start of the fixed point).
    ref_area_px : keyword-only
        typical blob area; components below 15 % of it are ignored.
    nose_offset_m : keyword-only
        window centroid -> nose estimate, m (places J1 for the fin-tip search).
    keep_contour, sat_level, debug : keyword-only
        store the outline (overlays); brightness (DN, every channel) of a washed-out
        pixel; a dict to receive the intermediate images.

    Returns
    -------
    (Measurement or None, reason)
        ``reason``: ``"ok"``, ``"roi_border"`` (the blob touches the ROI's inner edge:
        retry with a larger ROI) or why nothing was measured."""
    H, W = frame.shape[:2]
    x0, y0, x1, y1 = roi
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None, "roi_empty"
    img = frame[y0:y1, x0:x1]
    med, madc, madd = bg.region(x0, y0, x1, y1)
    h, w = y1 - y0, x1 - x0
    alpha = np.empty((h, w), np.float32)
    fg = np.empty((h, w), np.uint8)
    glare = np.empty((h, w), np.uint8)
    n_fg = foreground(img, med, madc, madd, app.d, app.fish, app.params, alpha, fg, glare)
    rimg = _RoiImages(x0=x0, y0=y0, x1=x1, y1=y1, img=img, med=med, madd=madd, alpha=alpha,
                      glare=glare)  # fmt: skip
    min_area = max(geo.min_area_px, 0.15 * ref_area_px) if ref_area_px else geo.min_area_px
    if n_fg < min_area:
        return None, "no_blob"
    k, n_big, lab, stats, cents = _find_blob(fg, min_area, prior_px, x0, y0, ref_area_px, geo)
    if n_big == 0:
        return None, "no_blob"
    sx, sy, sw, sh = (int(v) for v in stats[k, :4])
    touches_roi = (
        (sx == 0 and x0 > 0) or (sy == 0 and y0 > 0)
        or (sx + sw == w and x1 < W) or (sy + sh == h and y1 < H)
    )  # fmt: skip
    if touches_roi:
        return None, "roi_border"
    touches_frame = sx == 0 or sy == 0 or sx + sw == w or sy + sh == h
    win, contour = _blob_window(fg, alpha, glare, lab, k, (sx, sy, sw, sh))
    gy0, gy1, gx0, gx1 = y0 + win.y0, y0 + win.y1, x0 + win.x0, x0 + win.x1  # frame px
    if area is None:
        area = np.ones_like(X)
    geo_v = PoseGeometry(mpp=geo.mpp, head_cut_m=geo.head_cut_m,
                         head_length_m=geo.head_length_m, mid_length_m=geo.mid_length_m,
                         fin_length_m=geo.fin_length_m, nose_offset_m=nose_offset_m).pack()
    nose_buf = np.empty((NOSE_SAMPLES_MAX, 3), np.float32)
    res = PoseResult.buffer()
    status = pose_core(win.alpha, win.solid, win.in2, win.out2, win.glare, win.lev, win.tail,
                       X[gy0:gy1, gx0:gx1], Y[gy0:gy1, gx0:gx1], area[gy0:gy1, gx0:gx1],
                       pack_prior(prior_u, prior_c), geo_v, nose_buf, res)  # fmt: skip
    if debug is not None:
        _store_debug(debug, res, win, alpha, fg, glare, (x0, y0, x1, y1))
    if status != 0:
        return None, "no_blob" if status == 1 else "no_head"
    blob = _Blob(k=k, n_big=n_big, area_px=float(stats[k, cv2.CC_STAT_AREA]),
                 centroid=(x0 + float(cents[k, 0]), y0 + float(cents[k, 1])),
                 box=(sx, sy, sw, sh), touches_frame=bool(touches_frame),
                 contour=contour if keep_contour else None)  # fmt: skip
    return _to_measurement(PoseResult.unpack(res), nose_buf, rimg, win, blob, X, Y, area,
                           app, geo, sat_level), "ok"


@dataclass(slots=True)
class _RoiImages:
    """The ROI (frame px ``x0:x1``, ``y0:y1``), its pixels, background and maps."""

    x0: int
    y0: int
    x1: int
    y1: int
    img: np.ndarray
    med: np.ndarray
    madd: np.ndarray
    alpha: np.ndarray
    glare: np.ndarray


@dataclass(slots=True)
class _Blob:
    """The fish's blob in the ROI: label, blobs seen, area (px), centroid (frame px),
    box (ROI px), whether it touches the frame, outline (None: not kept)."""

    k: int
    n_big: int
    area_px: float
    centroid: tuple[float, float]
    box: tuple[int, int, int, int]
    touches_frame: bool
    contour: np.ndarray | None


def _to_measurement(pr: PoseResult, nose_buf: np.ndarray, r: _RoiImages, win: _BlobWindow,
                    blob: _Blob, X: np.ndarray, Y: np.ndarray, area: np.ndarray,
                    app: Appearance, geo: Geometry, sat_level: float) -> Measurement:  # fmt: skip
    """The frame's :class:`Measurement` from the pose kernel's result."""
    x0, y0, x1, y1 = r.x0, r.y0, r.x1, r.y1
    img, alpha, glare = r.img, r.alpha, r.glare
    sx, sy, sw, sh = blob.box
    cx, cy, ux, uy = pr.cx, pr.cy, pr.ux, pr.uy
    nose = nose_buf[:pr.n_nose]
    wy0, wy1, wx0, wx1 = win.y0, win.y1, win.x0, win.x1
    gy0, gy1, gx0, gx1 = y0 + wy0, y0 + wy1, x0 + wx0, x0 + wx1  # window in frame px
    # contrast along d of the fully covered pixels, in robust floor sigmas, and the
    # washed-out part of the ring around the front of the head (one numba pass; see
    # :func:`~pipeline.vision._kernels.contrast_washed` for why a saturated ring matters)
    contrast, washed = contrast_washed(img[wy0:wy1, wx0:wx1], r.med[wy0:wy1, wx0:wx1],
                                       r.madd[wy0:wy1, wx0:wx1], win.alpha, win.solid, win.in2,
                                       win.out4, X[gy0:gy1, gx0:gx1], Y[gy0:gy1, gx0:gx1],
                                       app.fish, app.d, app.settings.noise_floor_d, cx, cy, ux,
                                       uy, -0.5 * geo.head_cut_m, float(sat_level))  # fmt: skip
    L, Wt = geo.tank_size_m
    wall = float(min(pr.x_min, L - pr.x_max, pr.y_min, Wt - pr.y_max))
    Xr, Yr, Ar = X[y0:y1, x0:x1], Y[y0:y1, x0:x1], area[y0:y1, x0:x1]
    lev, in2, out2 = win.lev, win.in2, win.out2

    def fit_src(rim_px: int = 1, zone_px: int = 0, relax_px: int = 0, *,
                radius_m: float = 0.23, back_m: float = 0.0, pad_px: int = 0
                ) -> Callable[[], FitPixels]:  # fmt: skip
        # Made now, while the frame is in memory (one numba pass): the compact pixels
        # take a third of the memory of the crops they come from.  The disk is centred
        # ``back_m`` behind the head window's centroid (the whole body: body_fit), and
        # ``pad_px`` adds the floor around the ROI (see floor_ring).
        centre = (cx - back_m * ux, cy - back_m * uy)
        px = fit_pixels(img, alpha, lev, in2, out2, (wy0, wx0), glare, Xr, Yr, Ar, centre,
                        sat_level, radius_m=radius_m, rim_px=rim_px, zone_px=zone_px,
                        bound_sign=glare_bound_sign(app.d), relax_px=relax_px)  # fmt: skip
        if pad_px > 0:
            px = floor_ring(px, X, Y, area, (x0, y0, x1, y1), pad_px, centre, radius_m)
        return lambda: px

    cont = None
    if blob.contour is not None and blob.contour.size:
        cont = blob.contour.reshape(-1, 2) + np.array([x0 + sx, y0 + sy])
    return Measurement(
        cx=cx, cy=cy, ux=ux, uy=uy, tipx=pr.tipx, tipy=pr.tipy,
        area_px=blob.area_px, area_m2=pr.mass, n_blobs=blob.n_big,
        contrast=contrast, glare_frac=pr.n_band_glare / max(pr.n_band, 1), skew=pr.skew,
        touches_frame=blob.touches_frame, wall_dist=wall,
        bbox=(x0 + int(sx), y0 + int(sy), x0 + int(sx + sw), y0 + int(sy + sh)),
        centroid_px=(float(blob.centroid[0]), float(blob.centroid[1])),
        nose_s=nose[:, 0].copy(), nose_t=nose[:, 1].copy(), nose_a=nose[:, 2].copy(),
        contour=cont, iterations=pr.iterations, front_m=pr.front_m,
        win_area_m2=pr.win_area_m2, win_width_m=pr.win_width_m, washed_frac=washed,
        fit_src=fit_src, roi=(x0, y0, x1, y1),
    )  # fmt: skip


def _find_blob(fg: np.ndarray, min_area: float, prior_px: tuple[float, float] | None,
               x0: int, y0: int, ref_area_px: float | None, geo: Geometry
               ) -> tuple[int, int, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """The fish's component of the clearly fish-like pixels: its label, the number of
    blobs of at least ``min_area`` (0: none), and the labels, stats and centroids.

    Among those of at least ``min_area``, the nearest to the prediction (but never a
    speck when a fish-sized blob is near), else the largest; pieces the fish was split
    into are joined to it (:func:`_merge_split`).
    """
    h, w = fg.shape
    # bridge 1-px gaps (thin peduncle, compression noise) before labelling
    fgc = cv2.morphologyEx((fg == 2).astype(np.uint8), cv2.MORPH_CLOSE, _K3)
    # 16-bit labels when they cannot overflow (8-connected components are at least one
    # 2x2 block apart): OpenCV labels them exactly as with 32-bit labels (checked on 3000
    # random masks up to 800x800: labels, stats, centroids) but 2.5x faster on the
    # tracker's ROIs (the 32-bit call takes a slower path)
    ltype = cv2.CV_16U if ((h + 1) // 2) * ((w + 1) // 2) < 65535 else cv2.CV_32S
    n_lab, lab, stats, cents = cv2.connectedComponentsWithStats(fgc, connectivity=8, ltype=ltype)
    use_prior = prior_px is not None
    px, py = (prior_px[0] - x0, prior_px[1] - y0) if use_prior else (0.0, 0.0)
    k, n_big = pick_blob(stats, cents, float(min_area), use_prior, float(px), float(py))
    if n_big and ref_area_px and n_lab > 2:
        # pieces of any size: one cut by the ROI's edge is small, and once joined the
        # blob touches the edge, so the ROI is grown and the whole fish seen
        areas = stats[1:, cv2.CC_STAT_AREA].astype(float)
        pieces = np.flatnonzero(areas >= max(8.0, 0.01 * ref_area_px)) + 1
        reach = int(np.clip(round(0.025 / geo.mpp), 3, 15))
        k = _merge_split(lab, stats, cents, pieces, k, ref_area_px, reach)
    return k, n_big, lab, stats, cents


@dataclass(slots=True)
class _BlobWindow:
    """The part of the ROI the soft mask and pose look at, rows ``y0:y1``, columns
    ``x0:x1`` of the ROI, and its masks: hole-free blob, the blob grown by weak pixels
    (fin tip only), blob dilated / eroded by 2 px, dilated by 4 px, the rings' local
    levels, and the ROI's alpha and glare maps over the window."""

    y0: int
    x0: int
    y1: int
    x1: int
    solid: np.ndarray
    tail: np.ndarray
    out2: np.ndarray
    out4: np.ndarray
    in2: np.ndarray
    lev: np.ndarray
    alpha: np.ndarray
    glare: np.ndarray


def _blob_window(fg: np.ndarray, alpha: np.ndarray, glare: np.ndarray, lab: np.ndarray,
                 k: int, box: tuple[int, int, int, int]) -> tuple[_BlobWindow, np.ndarray]:
    """The blob's window and masks (see :class:`_BlobWindow`) and its outer contour.

    Everything the pose looks at is the blob, its outline band and rings (<= 4 px out)
    and the rings' 7x7 local means (3 px more), and the grown blob: the window of the
    blob's box + 5 px and the grown blob's box (clipped to the ROI, where the morphology
    and the box filter then see the same border as on the whole ROI) gives the same
    values as the whole ROI, and is ~half its pixels.
    """
    sx, sy, sw, sh = box
    h, w = fg.shape
    # hole-free blob, made in its own bounding box (the same outline as in the whole ROI,
    # at a fraction of the pixels)
    solid_b, contour = _solid_from_component(lab[sy : sy + sh, sx : sx + sw], k)
    # the blob grown by weakly fish-like pixels connected to it (a faint fin), for the
    # fin tip only
    weak = cv2.morphologyEx((fg > 0).astype(np.uint8), cv2.MORPH_CLOSE, _K3)
    tail_r = np.empty((h, w), np.uint8)
    ty0, tx0, ty1, tx1 = grow_tail(weak, solid_b, sy, sx, tail_r)
    wy0, wx0 = max(0, min(sy - 5, ty0)), max(0, min(sx - 5, tx0))
    wy1, wx1 = min(h, max(sy + sh + 5, ty1)), min(w, max(sx + sw + 5, tx1))
    solid = np.zeros((wy1 - wy0, wx1 - wx0), np.uint8)
    solid[sy - wy0 : sy - wy0 + sh, sx - wx0 : sx - wx0 + sw] = solid_b
    alpha_w, glare_w = alpha[wy0:wy1, wx0:wx1], glare[wy0:wy1, wx0:wx1]
    out2 = cv2.dilate(solid, _K5)
    out4 = cv2.dilate(solid, _K9)
    in2 = cv2.erode(solid, _K5)
    in4 = cv2.erode(solid, _K9)
    lev = np.empty((wy1 - wy0, wx1 - wx0, 4), np.float32)
    rings(alpha_w, out2, out4, in2, in4, glare_w, lev)
    # local levels: mean over ~7 px along the outline (shadows and caustics vary slowly)
    lev = cv2.blur(lev, (7, 7))
    return _BlobWindow(y0=wy0, x0=wx0, y1=wy1, x1=wx1, solid=solid,
                       tail=tail_r[wy0:wy1, wx0:wx1], out2=out2, out4=out4, in2=in2,
                       lev=lev, alpha=alpha_w, glare=glare_w), contour  # fmt: skip


def _store_debug(debug: dict, res: np.ndarray, win: _BlobWindow, alpha: np.ndarray,
                 fg: np.ndarray, glare: np.ndarray, roi: tuple[int, int, int, int]) -> None:
    """The intermediate images of :func:`measure_frame`, ROI-sized, into ``debug``."""
    h, w = alpha.shape
    debug["res"] = res

    def roi_sized(a: np.ndarray) -> np.ndarray:  # a window array placed in the ROI
        out = np.zeros((h, w) + a.shape[2:], a.dtype)
        out[win.y0 : win.y1, win.x0 : win.x1] = a
        return out

    lev_r, in2_r, out2_r = roi_sized(win.lev), roi_sized(win.in2), roi_sized(win.out2)
    lo = np.where(lev_r[..., 0] > 0.02, lev_r[..., 1] / np.maximum(lev_r[..., 0], 1e-6), 0.0)
    hi = np.where(lev_r[..., 2] > 0.02, lev_r[..., 3] / np.maximum(lev_r[..., 2], 1e-6), 1.0)
    soft = np.clip((alpha - lo) / np.maximum(hi - lo, 0.3), -0.5, 1.5)
    soft = np.where(in2_r > 0, 1.0, np.where(out2_r > 0, soft, 0.0))
    debug.update(roi=roi, alpha=alpha, fg=fg, glare=glare,
                 solid=roi_sized(win.solid), soft=soft, a_out=lo, a_in=hi)  # fmt: skip


def fast_median(a: np.ndarray) -> float:
    """``float(np.median(a))`` of a non-empty float array without NaN, at a third of the cost.

    The same partition and the same arithmetic (an even count: the two middle values
    added and halved in ``a``'s dtype, as ``np.mean`` does), without ``np.median``'s
    generic-axis and NaN-check overhead (~50 us per call on ~9000 pixel areas).
    """
    n = a.size
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    part = np.partition(a, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2)


def glare_bound_sign(d: np.ndarray, *, min_cos: float = 0.5) -> int:
    """How glare moves the soft alpha of a robot with contrast direction ``d``.

    Glare adds light to every channel alike, ``(1, 1, 1)``; along ``d`` that changes the
    alpha by a multiple of ``sum(d)``.  A robot darker than the floor in every channel
    (``d`` near ``-(1, 1, 1)``) is lightened towards the floor: its observed coverage is a
    lower bound of the true one (+1).  A robot brighter than the floor: an upper bound
    (-1).  A coloured robot (``d`` within ``acos(min_cos)`` of no such direction: glare
    moves its alpha little or either way): 0, no bound.
    """
    d = np.asarray(d, float)
    n = float(np.linalg.norm(d))
    if n == 0:
        return 0
    c = float(np.sum(d)) / (n * math.sqrt(3.0))
    return 1 if c <= -min_cos else (-1 if c >= min_cos else 0)


@functools.lru_cache(maxsize=8)
def _zone_kernel(zone_px: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * zone_px + 1,) * 2)


def fit_pixels(img: np.ndarray, alpha: np.ndarray, lev: np.ndarray, in2: np.ndarray,
               out2: np.ndarray, origin: tuple[int, int], glare: np.ndarray, X: np.ndarray,
               Y: np.ndarray, area: np.ndarray, centre: tuple[float, float], sat_level: float,
               radius_m: float = 0.23, rim_px: int = 1,
               foreign_alpha: float = 0.3, zone_px: int = 0,
               bound_sign: int = 0, relax_px: int = 0) -> FitPixels:  # fmt: skip
    """Soft coverage and visibility of the ROI pixels near the head (template fit).

    The soft coverage is the one the pose kernel uses (1 inside, the locally re-scaled
    alpha in the outline band, 0 outside).  A pixel is not visible when it is washed
    out (every channel at least ``sat_level``: fish and floor look alike) or glare-like,
    grown by ``rim_px`` pixels (the hotspot's blurred rim is brightened too, less than
    the glare test's threshold, and biases the coverage).  The pixels' places in the ROI
    grid are kept, for the censored fit's rim growth.  ``lev``, ``in2`` and ``out2``
    cover the blob's window only, placed at ``origin`` (row, column) of the ROI.

    Away from the blob's outline band the coverage is 0: a floor pixel.  A pixel there
    that looks like fish (soft alpha above ``foreign_alpha``) is not floor, though: the
    nose cut off the blob by a dark floor line that hides the fish, a shadow, another
    object.  Such *foreign* pixels are not visible (not grown by the rim: the band next
    to the blob keeps its outline); read as floor, they slid the fit back.

    Next to glare (``zone_px`` > 0) the coverage is only a bound (``bound_sign``, see
    :func:`glare_bound_sign`): those pixels are not ``valid`` but ``bound``
    (:func:`_glare_zone_bounds`).  For a last-resort fit (``relax_px`` > 0) the kinds of
    :meth:`~pipeline.vision.template.FitPixels.relax` are marked
    (:func:`_relax_kinds`).  The measurements behind these choices:
    ``docs/decisions/vision-fit-glare-zone.md``, ``vision-fit-foreign-pixels.md`` and
    ``vision-fit-relaxed.md``.
    """
    h, w = alpha.shape
    near = np.empty((h, w), np.uint8)
    soft_map = np.empty((h, w), np.float32)
    bad = np.empty((h, w), np.uint8)
    n = fit_pixel_maps(img, alpha, lev, in2, out2, int(origin[0]), int(origin[1]), glare, X, Y,
                       float(centre[0]), float(centre[1]), float(radius_m), float(sat_level),
                       near, soft_map, bad)  # fmt: skip
    if rim_px > 0:
        bad = cv2.dilate(bad, cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                        (2 * rim_px + 1,) * 2))  # fmt: skip
    wh, ww = out2.shape
    r0, c0 = int(origin[0]), int(origin[1])
    band = np.zeros((h, w), np.uint8)
    band[r0 : r0 + wh, c0 : c0 + ww] = out2
    foreign = (alpha > foreign_alpha) & (band == 0)
    bound_map = None
    glare_like = (glare == 1).view(np.uint8) if zone_px > 0 and bound_sign != 0 else None
    zoned = glare_like is not None and bool(glare_like.any())
    relax = relax_px > 0 and bound_sign != 0
    washed = cv2.inRange(img, (sat_level,) * 3, (255,) * 3) if zoned or relax else None
    if zoned:
        bound_map, zone = _glare_zone_bounds(glare_like, glare, washed, foreign, zone_px,
                                             bound_sign)  # fmt: skip
        bad |= zone
    relax_map = relax_soft_map = None
    if relax:
        relax_map, relax_soft_map = _relax_kinds(foreign, glare, washed, bad, alpha, soft_map,
                                                 relax_px, bound_sign)  # fmt: skip
    bad |= foreign.astype(np.uint8)
    # float32 storage: frames of a long glare stretch wait for the fit until the end
    x, y, a, soft, valid, rows, cols = gather_near(near, soft_map, bad, X, Y, area, n)
    relaxed = relaxed_soft = None
    if relax_map is not None:
        relaxed = relax_map[rows, cols]
        if relaxed.any():
            relaxed_soft = soft if relax_soft_map is None else relax_soft_map[rows, cols]
        else:
            relaxed = None
    wt = (a / max(fast_median(a) if a.size else 1.0, 1e-12)).astype(np.float32)
    bound = None
    if bound_map is not None:
        bound = bound_map[rows, cols]
        if not bound.any():
            bound = None
    return FitPixels(x=x, y=y, w=wt, soft=soft, valid=valid, rows=rows, cols=cols,
                     shape=(int(h), int(w)), bound=bound, relaxed=relaxed,
                     relaxed_soft=relaxed_soft)  # fmt: skip


def _glare_zone_bounds(glare_like: np.ndarray, glare: np.ndarray, washed: np.ndarray,
                       foreign: np.ndarray, zone_px: int, bound_sign: int
                       ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The bound map (int8, times ``bound_sign``) of the pixels within ``zone_px`` of
    glare-like ones, and that zone (uint8).

    Next to glare the glare's fainter parts lighten the robot too, without being
    glare-like: there the coverage is only a bound.  Not next to washed-out pixels (a
    floor pixel just short of saturation is floor); washed-out, undefined-alpha and
    foreign pixels stay unusable.
    """
    zone = cv2.dilate(glare_like, _zone_kernel(zone_px))
    bound_map = ((zone > 0) & (washed == 0) & (glare != 2) & ~foreign).view(np.int8)
    if bound_sign < 0:
        bound_map = -bound_map
    return bound_map, zone


def _relax_kinds(foreign: np.ndarray, glare: np.ndarray, washed: np.ndarray, bad: np.ndarray,
                 alpha: np.ndarray, soft_map: np.ndarray, relax_px: int, bound_sign: int
                 ) -> tuple[np.ndarray, np.ndarray | None]:  # fmt: skip
    """The last-resort fit's pixel kinds (int8, times ``bound_sign``; see
    :meth:`~pipeline.vision.template.FitPixels.relax`) and its coverage (None: the first
    fit's).

    1: the foreign pixels that are neither glare-like nor washed out -- a nose cut off by
    a floor line under glare is fish, at least as dark as it looks (their coverage: the
    clipped alpha); 2: measured pixels within ``relax_px`` of them (the lightened nose's
    rim looks like floor); 3: measured pixels within ``relax_px`` of washed-out ones (the
    glare's fainter rim lightens a nose next to a hotspot to the floor's level).
    """
    lone = foreign & (glare == 0) & (washed == 0)
    kz = _zone_kernel(relax_px)
    measured = (washed == 0) & (glare != 2) & (bad == 0)
    near_lone = (cv2.dilate(lone.view(np.uint8), kz) > 0) & measured
    rim = (cv2.dilate(washed, kz) > 0) & measured
    relax_map = np.where(lone, 1, np.where(near_lone, 2, np.where(rim, 3, 0))
                         ).astype(np.int8)  # fmt: skip
    relax_map *= np.int8(bound_sign)
    relax_soft_map = None
    if lone.any():  # (else the relaxed coverage is the first fit's)
        relax_soft_map = soft_map.copy()
        relax_soft_map[lone] = np.clip(alpha[lone], 0.0, 1.0)
    return relax_map, relax_soft_map


def floor_ring(px: FitPixels, X: np.ndarray, Y: np.ndarray, area: np.ndarray,
               roi: tuple[int, int, int, int], pad_px: int, centre: tuple[float, float],
               radius_m: float) -> FitPixels:  # fmt: skip
    """``px`` with the pixels of a ring ``pad_px`` wide around the ROI added as floor
    (coverage 0, measured), those inside the disk.

    The fish's blob does not reach the ROI's edge (else the ROI is grown), so no fish
    lies there; without them a whole-body fit could place a part of the body outside
    the ROI, where no pixel contradicts it.  The ring has no ROI grid place (``rows``
    and ``cols`` become None: no rim growth on it).
    """
    H, W = X.shape
    x0, y0, x1, y1 = roi
    a0, b0 = max(0, x0 - pad_px), max(0, y0 - pad_px)
    a1, b1 = min(W, x1 + pad_px), min(H, y1 + pad_px)
    Xs, Ys, As = X[b0:b1, a0:a1], Y[b0:b1, a0:a1], area[b0:b1, a0:a1]
    ring = np.ones(Xs.shape, bool)
    ring[y0 - b0 : y1 - b0, x0 - a0 : x1 - a0] = False
    ring &= (Xs - centre[0]) ** 2 + (Ys - centre[1]) ** 2 < radius_m**2
    if not ring.any():
        return px
    med = fast_median(As[ring])
    n = int(ring.sum())
    wt = (As[ring] / max(med, 1e-12)).astype(np.float32)
    bound = None if px.bound is None else np.r_[px.bound, np.zeros(n, np.int8)]
    return FitPixels(x=np.r_[px.x, Xs[ring].astype(np.float32)],
                     y=np.r_[px.y, Ys[ring].astype(np.float32)], w=np.r_[px.w, wt],
                     soft=np.r_[px.soft, np.zeros(n, np.float32)],
                     valid=np.r_[px.valid, np.ones(n, bool)], bound=bound)  # fmt: skip
