"""Tank-corner detection of :mod:`pipeline.calibrate` (the pure core: frames in, corners
and diagnostics out; the method is described in the package docstring).

The median frame, the tank model fitted jointly to the four sides' edge profiles, the
checks of the proposal and the corners' order live here; the edges themselves (the
sides' profiles, the tracing out to the corners and the intersections) in
:mod:`pipeline.calibrate.edges`."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.calibrate.edges import (
    _EDGE_SNR,
    _SIDE_NAMES,
    _coarse_lines,
    _corner,
    _intersect,
    _Lens,
    _line_points,
    _refine,
    _Side,
    _side,
    _trace_corners,
    _undistorted_gray,
)
from pipeline.camera import homography_4pt
from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.io import PipelineError


def median_frame(video: str | Path, *, n: int = 25) -> np.ndarray:
    """Per-pixel median of ``n`` frames spread over the video (BGR uint8)."""
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise PipelineError(f"{video}: cannot be opened as a video; check the file")
    frames = []
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or 0
    idx = set(np.linspace(0, max(total - 1, 0), n).astype(int)) if total > 0 else None
    k = 0
    while True:
        # grab() skips the colour conversion of frames not used
        if not cap.grab():
            break
        if idx is None or k in idx:
            ok, frame = cap.retrieve()
            if ok:
                frames.append(frame)
        k += 1
    cap.release()
    if not frames:
        raise PipelineError(f"{video}: no frame could be decoded; check the file")
    return np.median(np.stack(frames), axis=0).astype(np.uint8)


def order_corners(quad: np.ndarray) -> np.ndarray:
    """Contract order for 4 image points: (0,0), (L,0), (L,W), (0,W) as described above."""
    q = np.asarray(quad, float).reshape(4, 2)
    c = q.mean(axis=0)
    # sort counter-clockwise in the image's own (v-down) frame, i.e. clockwise on screen
    ang = np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0])
    q = q[np.argsort(ang)]
    # start at the bottom-left (largest v - u), so that the walk goes along the bottom
    start = int(np.argmax(q[:, 1] - q[:, 0]))
    q = np.roll(q, -start, axis=0)
    # the walk must be on-screen counter-clockwise: bottom-left -> bottom-right -> ...
    if q[1, 0] < q[3, 0]:
        q = q[[0, 3, 2, 1]]
    # x along the long side: if the first edge is the short one, start one corner later
    if np.linalg.norm(q[1] - q[0]) < np.linalg.norm(q[3] - q[0]):
        q = np.roll(q, -1, axis=0)
    return q


# ---------------------------------------------------------------------------------------
# corner detection
# ---------------------------------------------------------------------------------------
#
# The tank model.  Seen from above, each side of a tank shows, from the outside in, the
# rim's outer edge (Ro), the rim's inner edge = top of the inner wall (Ri), the waterline
# on the wall (W, what the contract asks for), and the floor-to-wall line seen through
# the water (F).  All are images of lines parallel to that side, so after undistortion
# they are straight lines through one vanishing point (a "pencil").  The dry wall between
# Ri and W and the wet wall between W and F are vertical: their width in the image grows
# with the distance from the camera's nadir (about the principal point for a camera
# looking down), ``Ri - W = h' (d0 + W)`` and ``W - F = D' (d0 + W)`` with the same
# ``h'`` (rim height / camera height) and ``D'`` (apparent depth / camera height) on all
# four sides; the rim's top is horizontal, so its width ``rho`` (px) is about the same on
# all sides.  Any one of these edges may be invisible on a given side (a rim of the lab
# floor's grey, a waterline with no contrast); the model fitted jointly on the four
# sides still places the waterline from the edges that are visible.

#: log-evidence below this counts as "edge not seen" (log1p of the SNR threshold).
_SEEN = math.log1p(_EDGE_SNR)
#: model grids: h' and D' (log-spaced), rim width rho (px at 1024 px frame height).
_H_GRID = np.exp(np.linspace(math.log(0.004), math.log(0.08), 44))
_D_GRID = np.exp(np.linspace(math.log(0.02), math.log(0.4), 56))


@dataclass
class _Fit:
    """Scores of model hypotheses on one side: per model, the best score and its edges."""

    score: np.ndarray  # (nk,)
    w: np.ndarray  # (nk,) waterline row coordinate
    ri: np.ndarray
    f: np.ndarray
    ro: np.ndarray
    alt: np.ndarray  # (nk,) best score with the waterline > 3 px away from w


def _fit_side(sd: _Side, hv: np.ndarray, dv: np.ndarray, rho: np.ndarray | None, s: int,
              *, w_out: float = 0.5, miss: float = 1.0, pen_in: float = 0.25,
              pen_out: float = 0.25) -> _Fit:
    """Score every placement of the tank model on one side, for each model (h', D', rho).

    A placement is anchored on a candidate edge taken as W, Ri, F (or Ro when the rim
    width is given); its score is the evidence of the edges the model predicts, minus
    ``miss`` per predicted edge not seen, minus a fraction of the evidence of strong
    edges it leaves unexplained on the dry side of the waterline (between W and Ro: a
    model shifted inward by one layer leaves the real rim there) and outward of the rim
    (the tank is the outermost such structure).  Texture inside the waterline (wall
    tiles, floor grid) is not penalised.
    """
    nk = len(hv)
    cand = sd.cand
    X = cand[None, None, :]
    ec = sd.evidence(cand, 0.75)[None, None, :]
    roles = 4 if rho is not None else 3
    a = np.repeat(cand, roles)[:, None]
    role = np.tile(np.arange(roles), len(cand))[:, None]
    d0 = sd.d0
    ri_from = a if rho is None else np.where(role == 3, a - rho, a)
    w = np.where(role == 0, a,
                 np.where(role == 2, (a + dv * d0) / (1 - dv), (ri_from - hv * d0) / (1 + hv)))
    ri = w + hv * (d0 + w)
    f = w - dv * (d0 + w)
    ok = (ri - w >= 2.5) & (w - f >= 2.0 * (ri - w)) & (w - f <= 0.15 * s)
    e_w, e_ri, e_f = sd.evidence(w, 0.75), sd.evidence(ri, 0.75), sd.evidence(f, 2.0)
    if rho is None:
        # rim outer edge free: the strongest candidate 2 px .. 0.04 s outward of Ri
        inwin = (X > ri[..., None] + 2.0) & (X < ri[..., None] + 0.04 * s)
        e_ro = np.max(np.where(inwin, ec, 0.0), axis=2)
        ro = np.where(e_ro > 0, np.take(cand, np.argmax(np.where(inwin, ec, -1.0), axis=2)),
                      ri + 0.02 * s)
    else:
        ro = ri + rho
        e_ro = sd.evidence(ro, 1.0)
    sc = e_w + e_ri + e_f + w_out * e_ro
    sc = sc - miss * ((e_w < _SEEN).astype(float) + (e_ri < _SEEN) + (e_f < _SEEN))
    if rho is not None:
        # a model whose rim outer edge falls on nothing is less likely (half the penalty:
        # a rim of the lab floor's colour is common)
        sc = sc - 0.5 * miss * (e_ro < _SEEN)
    expl = ((np.abs(X - w[..., None]) < 1.5) | (np.abs(X - ri[..., None]) < 1.5)
            | (np.abs(X - ro[..., None]) < 1.5))
    dry = (X > w[..., None]) & (X < ro[..., None] + 1.0) & ~expl
    out = (X >= ro[..., None] + 1.0) & ~expl
    sc = sc - pen_in * np.sum(np.where(dry, ec, 0.0), axis=2)
    sc = sc - pen_out * np.sum(np.where(out, ec, 0.0), axis=2)
    sc = np.where(ok, sc, -np.inf)
    best = np.argmax(sc, axis=0)
    cols = np.arange(nk)
    wb = w[best, cols]
    alt = np.max(np.where(np.abs(w - wb[None, :]) > 3.0, sc, -np.inf), axis=0)
    return _Fit(score=sc[best, cols], w=wb, ri=ri[best, cols], f=f[best, cols],
                ro=ro[best, cols], alt=alt)


def _fit_model(sides: list[_Side], s: int) -> dict:
    """Joint fit of the tank model on the four sides; the waterline per side and a margin.

    Stage 1 scores every (h', D') with the rim's outer edge free per side; stage 2 adds a
    common rim width for the 30 best, which separates the right model from one shifted
    by a layer (rim width and dry-wall height are often alike in pixels).
    """
    hh, dd = np.meshgrid(_H_GRID, _D_GRID, indexing="ij")
    hv, dv = hh.ravel(), dd.ravel()
    fits = [_fit_side(sd, hv, dv, None, s) for sd in sides]
    tot = np.sum([f.score for f in fits], axis=0)
    top = np.argsort(tot)[::-1][:30]
    top = top[np.isfinite(tot[top])]
    if len(top) == 0:
        raise PipelineError("no tank-like edge sequence (rim, waterline, floor edge) on all "
                            "four sides; give the corners by hand")
    rhos = np.arange(4.0, 0.05 * s, 0.5)  # a rim narrower than 4 px is not resolved
    h2 = np.repeat(hv[top], len(rhos))
    d2 = np.repeat(dv[top], len(rhos))
    r2 = np.tile(rhos, len(top))
    fits2 = [_fit_side(sd, h2, d2, r2, s, w_out=1.0) for sd in sides]
    tot2 = np.sum([f.score for f in fits2], axis=0)
    k = int(np.argmax(tot2))
    ws = np.array([f.w[k] for f in fits2])
    # margin 1: the best other model placing some waterline > 3 px elsewhere
    wall = np.stack([f.w for f in fits2], axis=1)
    differs = np.max(np.abs(wall - ws[None, :]), axis=1) > 3.0
    other = float(np.max(np.where(differs, tot2, -np.inf))) if np.any(differs) else -np.inf
    k_other = int(np.argmax(np.where(differs, tot2, -np.inf))) if np.any(differs) else k
    # margin 2: within the chosen model, each side's best other placement
    side_margin = [float(f.score[k] - f.alt[k]) for f in fits2]
    return {"h": float(h2[k]), "D": float(d2[k]), "rho": float(r2[k]), "score": float(tot2[k]),
            "margin": float(tot2[k] - other), "side_margin": side_margin,
            "runner_up": {"w": wall[k_other].tolist(), "h": float(h2[k_other]),
                          "D": float(d2[k_other]), "rho": float(r2[k_other])},
            "fits": [{key: float(getattr(f, key)[k]) for key in ("w", "ri", "f", "ro", "score")}
                     for f in fits2]}


def _waterline(sd: _Side, fit: dict, h: float) -> tuple[float, float, str]:
    """Row coordinate of the waterline on one side, of the edge it was placed from (itself,
    the rim top or the floor edge), and how.

    The model's waterline snaps to a profile edge within 1 px (the waterline seen);
    otherwise it is predicted from the rim top (or, failing that, the floor edge)."""
    w = fit["w"]
    near = sd.cand[np.abs(sd.cand - w) <= 1.0]
    if len(near):
        ev = sd.evidence(near, 0.0)
        r_w = float(near[np.argmax(ev)])
        return r_w, r_w, "waterline edge"
    ri = fit["ri"]
    near = sd.cand[np.abs(sd.cand - ri) <= 0.75]
    if len(near):
        r_ri = float(near[np.argmax(sd.evidence(near, 0.0))])
        return (float((r_ri - h * sd.d0) / (1 + h)), r_ri,
                "predicted from the rim top (waterline not seen)")
    near = sd.cand[np.abs(sd.cand - fit["f"]) <= 2.0]
    anchor = float(near[np.argmax(sd.evidence(near, 0.0))]) if len(near) else float(fit["f"])
    return float(w), anchor, "predicted from the floor edge (waterline and rim top not seen)"


def _waterlines(sides: list[_Side], model: dict) -> tuple[list[np.ndarray], list[np.ndarray],
                                                        list[float], dict[str, dict]]:
    """Per side the waterline's points and those of the edge it was placed from (working
    pixels, along the refined family line), the waterline's offset from that edge (px),
    and per side name how it was placed and the side's fit margin."""
    edges, anchors, deltas, info_sides = [], [], [], {}
    for i, sd in enumerate(sides):
        r_w, r_anchor, how = _waterline(sd, model["fits"][i], model["h"])
        # the line's course from the edge actually seen (a predicted waterline runs
        # parallel to its anchor edge in the pencil)
        corr = _refine(sd, r_anchor)
        anchors.append(_line_points(sd.strip, r_anchor, corr))
        edges.append(_line_points(sd.strip, r_w, corr))
        deltas.append(float(np.mean((edges[-1] - anchors[-1]) @ sd.strip.n)))
        info_sides[_SIDE_NAMES[i]] = {"how": how, "margin": model["side_margin"][i]}
    return edges, anchors, deltas, info_sides


def _homography_aspect(corners_u: np.ndarray, K: np.ndarray) -> float:
    """Aspect (side 0-1 over side 0-3, in metres) of the rectangle whose image is the
    quadrilateral ``corners_u`` (undistorted pixels) for the camera matrix K.

    With K known, the homography of a unit square to the quadrilateral is K [a r1, b r2, t]
    up to scale: |K^-1 h1| / |K^-1 h2| is the rectangle's aspect a / b.
    """
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    H = homography_4pt(sq, corners_u)
    M = np.linalg.inv(K) @ H
    return float(np.linalg.norm(M[:, 0]) / np.linalg.norm(M[:, 1]))


#: below this joint-fit margin (log-evidence units) the proposal is reported ambiguous.
MIN_MARGIN = 1.0


def _separators(gray_u: np.ndarray, quad_u: np.ndarray, *, margin: float = 0.08,
                min_width: float = 0.015, min_contrast: float = 12.0) -> list[str]:
    """Walls crossing the found tank from side to side: signs of several arenas in view.

    The quadrilateral's interior is rectified to a rectangle; along each axis the median
    across it (a stripe that crosses the whole tank survives the median) minus its
    running median gives bands that differ from the floor.  A band wider than
    ``min_width`` of the tank that differs by more than ``min_contrast`` grey levels (and
    6 noise sigmas) and still does so next to both walls is a wall between arenas; floor
    grid lines (narrow) and pool lane stripes (they stop short of the walls) are not.
    Returns where, e.g. ``["50 % of its length"]``.
    """
    from scipy.ndimage import median_filter

    q = np.asarray(quad_u, np.float32)
    lx = float(np.linalg.norm(q[1] - q[0]) + np.linalg.norm(q[2] - q[3])) / 2
    ly = float(np.linalg.norm(q[3] - q[0]) + np.linalg.norm(q[2] - q[1])) / 2
    k = min(1.0, 800 / max(lx, ly, 1.0))
    nx, ny = max(32, int(lx * k)), max(32, int(ly * k))
    dst = np.array([[0, 0], [nx - 1, 0], [nx - 1, ny - 1], [0, ny - 1]], np.float32)
    R = cv2.warpPerspective(gray_u.astype(np.float32), cv2.getPerspectiveTransform(q, dst),
                            (nx, ny), flags=cv2.INTER_AREA)  # fmt: skip
    found = []
    for img, name in ((R, "length"), (R.T, "width")):
        m, n = img.shape  # rows across, columns along this axis
        a, b = int(margin * m), int((1 - margin) * m)
        prof = np.median(img[a:b], axis=0)
        base = median_filter(prof, size=max(5, int(0.3 * n)) | 1, mode="nearest")
        dev = prof - base
        lo, hi = int(0.1 * n), int(0.9 * n)
        noise = 1.4826 * float(np.median(np.abs(dev[lo:hi] - np.median(dev[lo:hi]))))
        strong = np.abs(dev) > max(6 * noise, min_contrast)
        i = lo
        while i < hi:
            if not strong[i]:
                i += 1
                continue
            j = i
            while j < hi and strong[j]:
                j += 1
            if j - i >= min_width * n:
                # per row along the band: its mean difference from the floor (a wall's
                # bright rim and dark wet wall must not cancel)
                along = np.abs(img[a:b, i:j] - base[i:j]).mean(axis=1)
                hit = along > 0.5 * float(np.abs(dev[i:j]).mean())
                end = max(3, int(0.05 * m))
                if hit[:end].mean() > 0.8 and hit[-end:].mean() > 0.8 and hit.mean() > 0.9:
                    found.append(f"{100 * (i + j) / 2 / n:.0f} % of its {name}")
            i = j
    return found


def propose_corners(
    image: np.ndarray,
    *,
    camera_matrix: np.ndarray | None = None,
    dist_coeffs: np.ndarray | None = None,
    tank_size_m: Sequence[float] = DEFAULT_TANK_SIZE_M,
    seed: int = 0,
) -> tuple[np.ndarray, float]:
    """Tank corners (4, 2) at the waterline in raw pixels, contract order, and the
    quadrilateral's area fraction of the frame.

    Parameters
    ----------
    image : np.ndarray
        BGR (or gray) frame, ideally the median frame (:func:`median_frame`).
    camera_matrix, dist_coeffs : np.ndarray, optional, keyword-only
        OpenCV camera model; with it the edges are straight lines in undistorted pixels
        and the quadrilateral is checked against the tank's aspect ratio.
    tank_size_m : sequence of 2 floats, keyword-only
        tank length and width (for the aspect check).
    seed : int, keyword-only
        unused (the detector is deterministic); kept for compatibility.

    Returns
    -------
    corners : np.ndarray
        (4, 2) raw pixels, world (0,0), (L,0), (L,W), (0,W).
    frac : float
        area of the quadrilateral over the frame's.

    Raises
    ------
    PipelineError
        when no tank-like edge sequence is found or the proposal is ambiguous (one line
        asking to give the corners by hand).
    """
    corners, frac, info = detect_corners(image, camera_matrix=camera_matrix,
                                         dist_coeffs=dist_coeffs, tank_size_m=tank_size_m,
                                         seed=seed)
    if info["ambiguous"]:
        raise PipelineError(f"the tank corners are ambiguous ({info['why']}); check the frame "
                            "and give calibration.tank_corners_px by hand")
    return corners, frac


def detect_corners(
    image: np.ndarray,
    *,
    camera_matrix: np.ndarray | None = None,
    dist_coeffs: np.ndarray | None = None,
    tank_size_m: Sequence[float] = DEFAULT_TANK_SIZE_M,
    seed: int = 0,
) -> tuple[np.ndarray, float, dict]:
    """:func:`propose_corners` without the ambiguity check, plus diagnostics.

    Returns
    -------
    corners, frac
        as :func:`propose_corners` (the best proposal even when ambiguous).
    info : dict
        ``confidence`` (0..1), ``ambiguous`` (bool) and ``why`` (str), the fitted model
        (``model``: h', D', rim width, margins) and per side (``sides``) how the waterline
        was placed and its raw-pixel points.
    """
    img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    h, w = img.shape[:2]
    s = min(h, w)
    lens = _Lens(camera_matrix, dist_coeffs)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
    gray_u, valid = _undistorted_gray(gray, lens)
    lines = _coarse_lines(gray_u, valid)
    quad = np.array([_intersect(*lines[i - 1], *lines[i]) for i in range(4)])
    if not cv2.isContourConvex(quad.astype(np.float32).reshape(-1, 1, 2)) or \
            cv2.contourArea(quad.astype(np.float32)) < 0.1 * w * h:
        raise PipelineError("the tank edges found do not form a plausible quadrilateral; "
                            "give the corners by hand")
    centre = quad.mean(axis=0)
    pp = lens.K[:2, 2] if lens.K is not None else np.array([(w - 1) / 2, (h - 1) / 2])
    imgf = img.astype(np.float32)
    sides = [_side(imgf, lens, quad[i], quad[(i + 1) % 4], centre, pp, s)
             for i in range(4)]
    model = _fit_model(sides, s)
    edges, anchors, deltas, info_sides = _waterlines(sides, model)
    straight = lens.K is not None
    corners_w = np.array([_corner(edges[i - 1], edges[i], straight) for i in range(4)])
    # the edges found on the sides' middle parts, traced out to the corners: an
    # extrapolation over the last fifth of a side costs pixels (in raw pixels especially)
    first = corners_w.copy()
    corners_w, spreads = _trace_corners(imgf, lens, sides, anchors, edges, deltas, corners_w,
                                        straight, s)
    for i in range(4):
        info_sides[_SIDE_NAMES[i]]["points"] = lens.to_raw(edges[i])
    corners = lens.to_raw(corners_w)
    margin = min(model["margin"], min(model["side_margin"]))
    why = []
    if margin < MIN_MARGIN:
        weakest = _SIDE_NAMES[int(np.argmin(model["side_margin"]))]
        why.append(f"another edge sequence fits almost as well, e.g. on the {weakest} side")
    walls = _separators(gray_u, corners_w)
    if walls:
        why.append(f"the frame seems to hold several arenas (a wall crosses the tank at "
                   f"{', '.join(walls[:3])}): give one arena's corners by hand or search one "
                   "with --roi")
    edge = np.minimum(np.minimum(corners[:, 0], w - 1 - corners[:, 0]),
                      np.minimum(corners[:, 1], h - 1 - corners[:, 1]))  # fmt: skip
    if np.min(edge) < 0.01 * s:
        # the rim lies outward of the waterline: a corner on the frame's border has no rim
        # in view, and what ends there is more likely the frame than a tank
        why.append("a corner lies on the frame's border (is the whole tank in view?)")
    bent = [i for i in range(4) if spreads[i] > 2.0]
    if not straight:
        # in raw pixels the corners rest on the traced edges' bend; when tracing moved a
        # corner far from where the side's middle part points, that bend is in doubt
        moved = np.hypot(*(corners_w - first).T)
        bent += [i for i in range(4) if moved[i] > 0.008 * s]
    if bent:
        why.append("without a camera model the edges' bend near the corners is uncertain "
                   "(give --camera)")
    ordered = order_corners(corners)
    if lens.K is not None:
        cu = lens.to_u(ordered)
        aspect = _homography_aspect(cu, lens.K)
        want = max(tank_size_m) / min(tank_size_m)
        # 2 %: a side on the floor edge instead of the waterline is ~4 % on a 5 x 4 m tank
        if abs(aspect / want - 1) > 0.02:
            why.append(f"the corners map to a {aspect:.2f}:1 rectangle, not {want:.2f}:1")
    n_pred = sum("predicted" in v["how"] for v in info_sides.values())
    confidence = float(np.clip(margin / (4 * MIN_MARGIN), 0, 1)) * (0.85 ** n_pred)
    if why:
        confidence = min(confidence, 0.2)
    area = cv2.contourArea(corners.astype(np.float32))
    info = {"confidence": confidence, "ambiguous": bool(why), "why": "; ".join(why),
            "model": {k: model[k] for k in ("h", "D", "rho", "score", "margin", "side_margin",
                                            "runner_up")},
            "sides": info_sides}
    return ordered, area / (w * h), info
