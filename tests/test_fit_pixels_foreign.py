"""The head-template fit's pixels: fish-like pixels off the blob are not floor.

A dark floor line across the nose hides the fish there (its alpha is undefined), so the
silhouette -- the blob -- ends at the line and the nose's tip beyond it is a separate
piece.  :func:`pipeline.vision.pose.fit_pixels` used to read every pixel away from the
blob's outline band as floor (coverage 0), and the fit slid the template back until its
nose ended at the line; the tip's pixels must carry no information instead.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from synthetic_head import MPP, NOSE, N, grid, render, template_from_clean_heads

from pipeline.vision._kernels import rings
from pipeline.vision.pose import fit_pixels

K5 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
K9 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))


def _blob_behind_line(alpha: np.ndarray, s: np.ndarray, t: np.ndarray, line_s: float):
    """A dark floor line 2 px wide across the axis at ``line_s`` (head frame): undefined
    alpha (glare class 2) on it; the blob is the part of the silhouette behind it.
    Returns (line, glare, solid)."""
    line = np.abs(s - line_s) < MPP
    glare = np.where(line, 2, 0).astype(np.uint8)
    fg = ((alpha >= 0.5) & ~line).astype(np.uint8)
    _, lab = cv2.connectedComponents(fg, connectivity=8)
    behind = lab[(s < 0) & (np.abs(t) < 0.01) & (fg > 0)]
    return line, glare, (lab == np.bincount(behind).argmax()).astype(np.uint8)


def _pixels_with_line_across_nose(cx: float, cy: float, th: float):
    alpha, s, t = render(cx, cy, th)
    X, Y = grid(cx, cy)
    # a dark floor line 3 cm behind the nose
    _, glare, solid = _blob_behind_line(alpha, s, t, NOSE - 0.03)
    assert np.any((alpha > 0.9) & (solid == 0) & (s > NOSE - 0.02))  # the cut-off tip
    out2, out4 = cv2.dilate(solid, K5), cv2.dilate(solid, K9)
    in2, in4 = cv2.erode(solid, K5), cv2.erode(solid, K9)
    a32 = alpha.astype(np.float32)
    lev = np.empty((N, N, 4), np.float32)
    rings(a32, out2, out4, in2, in4, glare, lev)
    lev = cv2.blur(lev, (7, 7))
    img = np.full((N, N, 3), 120, np.uint8)
    area = np.ones((N, N), np.float32)
    return fit_pixels(img, a32, lev, in2, out2, (0, 0), glare, X.astype(np.float32),
                       Y.astype(np.float32), area, (cx, cy), 235.0, rim_px=1)


def test_nose_cut_off_by_a_floor_line_is_not_floor():
    tpl = template_from_clean_heads(0)
    cx, cy, th = 2.0017, 1.5009, 0.35
    px = _pixels_with_line_across_nose(cx, cy, th)
    st = th + math.radians(1)
    f = tpl.fit_censored(px, (cx - 0.003, cy + 0.002, math.cos(st), math.sin(st)))
    assert f.success
    along = (f.cx - cx) * math.cos(th) + (f.cy - cy) * math.sin(th)
    # read as floor, the tip put the fit 6 mm off along the axis
    assert abs(along) < 1e-3, along * 1e3
    assert math.hypot(f.cx - cx, f.cy - cy) < 1.5e-3


def test_pixels_next_to_glare_are_bounds():
    """Next to glare-like pixels the coverage is a bound (sign from the robot's contrast),
    not a measurement; washed-out pixels and their surroundings are not bounded; with no
    zone or no sign the pixels are as before."""
    cx, cy, th = 2.0017, 1.5009, 0.35
    alpha, s, t = render(cx, cy, th)
    X, Y = grid(cx, cy)
    solid = (alpha >= 0.5).astype(np.uint8)
    out2, out4 = cv2.dilate(solid, K5), cv2.dilate(solid, K9)
    in2, in4 = cv2.erode(solid, K5), cv2.erode(solid, K9)
    a32 = alpha.astype(np.float32)
    glare = np.zeros((N, N), np.uint8)
    spot = np.hypot(s - NOSE, t) < 1.5 * MPP  # a glint at the nose's tip
    glare[spot] = 1
    img = np.full((N, N, 3), 120, np.uint8)
    washed = np.hypot(s + 0.05, t - 0.06) < 2 * MPP  # a washed-out patch off the flank
    img[washed] = 250
    lev = np.empty((N, N, 4), np.float32)
    rings(a32, out2, out4, in2, in4, glare, lev)
    lev = cv2.blur(lev, (7, 7))
    args = (img, a32, lev, in2, out2, (0, 0), glare, X.astype(np.float32),
            Y.astype(np.float32), np.ones((N, N), np.float32), (cx, cy), 235.0)

    def at(px, mask):  # per-pixel values of the ROI mask at the fit's pixels
        return mask[px.rows, px.cols]

    plain = fit_pixels(*args, rim_px=1)
    assert plain.bound is None
    for sign in (1, -1):
        px = fit_pixels(*args, rim_px=1, zone_px=3, bound_sign=sign)
        assert px.bound is not None
        zone = cv2.dilate(spot.astype(np.uint8), cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (7, 7))) > 0  # fmt: skip
        z = at(px, zone)
        assert np.all(px.bound[z & ~at(px, spot)] == sign)
        assert np.all(px.bound[~z] == 0) and not np.any(px.valid & z)
        assert np.all(px.bound[at(px, washed)] == 0)
        # away from the glint nothing changes
        assert np.array_equal(px.valid[~z], plain.valid[~z])
    assert fit_pixels(*args, rim_px=1, zone_px=3, bound_sign=0).bound is None
    assert fit_pixels(*args, rim_px=1, zone_px=0, bound_sign=1).bound is None


def _lightened_nose_pixels(cx: float, cy: float, th: float, **kw):
    """The nose cut off by a floor line, lightened by glare and next to a washed-out
    hotspot: the tip beyond the line still looks fish-like (alpha 0.6 of its coverage),
    its front rim, next to the hotspot, as light as the floor (alpha 0.1 of it)."""
    alpha, s, t = render(cx, cy, th)
    X, Y = grid(cx, cy)
    line, glare, solid = _blob_behind_line(alpha, s, t, NOSE - 0.05)
    img = np.full((N, N, 3), 120, np.uint8)
    hot = (s > NOSE + 1.5 * MPP) & (np.abs(t) < 0.05) & (s < NOSE + 0.03)
    img[hot] = 250
    rim = cv2.dilate(hot.astype(np.uint8), cv2.getStructuringElement(
        cv2.MORPH_ELLIPSE, (7, 7))) > 0  # fmt: skip
    tip = s > NOSE - 0.05 + MPP
    seen = np.where(tip & rim, 0.1, np.where(tip, 0.6, 1.0)) * alpha
    a32 = seen.astype(np.float32)
    out2, out4 = cv2.dilate(solid, K5), cv2.dilate(solid, K9)
    in2, in4 = cv2.erode(solid, K5), cv2.erode(solid, K9)
    lev = np.empty((N, N, 4), np.float32)
    rings(a32, out2, out4, in2, in4, glare, lev)
    lev = cv2.blur(lev, (7, 7))
    px = fit_pixels(img, a32, lev, in2, out2, (0, 0), glare, X.astype(np.float32),
                     Y.astype(np.float32), np.ones((N, N), np.float32), (cx, cy), 235.0,
                     rim_px=1, **kw)  # fmt: skip
    off_blob = (seen > 0.3) & (out2 == 0) & ~line
    return px, {"foreign": tip & ~rim & off_blob, "rim": rim & ~hot,
                "hot": hot, "alpha": seen}  # fmt: skip


def test_relaxed_pixels_are_an_extra_only():
    """The last-resort pixels: fish-like pixels off the blob are bounds at their alpha
    (kind 1), the measured pixels next to them (2) and next to washed-out ones (3) bounds
    at their coverage, all of the robot's sign; the first fit's pixels are exactly as
    without them."""
    cx, cy, th = 2.0017, 1.5009, 0.35
    plain, _ = _lightened_nose_pixels(cx, cy, th, bound_sign=1)
    assert plain.relaxed is None and plain.relax() is None
    for sign in (1, -1):
        px, m = _lightened_nose_pixels(cx, cy, th, bound_sign=sign, relax_px=3)
        for name in ("x", "y", "w", "soft", "valid", "rows", "cols"):
            assert np.array_equal(getattr(px, name), getattr(plain, name)), name
        at = {k: v[px.rows, px.cols] for k, v in m.items()}
        kind = np.abs(px.relaxed)
        assert np.all(np.sign(px.relaxed[kind > 0]) == sign)
        assert np.any(at["foreign"]) and np.all(kind[at["foreign"]] == 1)
        assert np.allclose(px.relaxed_soft[at["foreign"]],
                           np.clip(at["alpha"][at["foreign"]], 0, 1))  # fmt: skip
        assert np.all(px.soft[at["foreign"]] == 0) and not np.any(px.valid[at["foreign"]])
        assert np.all(kind[at["hot"]] == 0)
        for k in (2, 3):
            assert np.any(kind == k) and np.all(plain.valid[kind == k])
            assert np.array_equal(px.relaxed_soft[kind == k], px.soft[kind == k])
        assert np.all(at["rim"][kind == 3])
        for level in (1, 2, 3):
            r = px.relax(level)
            on = (kind > 0) & (kind <= level)
            assert np.all(r.bound[on] == sign) and not np.any(r.valid[on])
            assert np.array_equal(r.valid[~on], px.valid[~on])
            assert np.all(r.bound[(kind > level)] == 0)
    assert _lightened_nose_pixels(cx, cy, th, bound_sign=0, relax_px=3)[0].relaxed is None


def test_relaxed_fit_finds_a_lightened_cut_off_nose():
    """Read as the first fit reads them, the lightened tip's rim looks like floor and the
    fit slides back, seeing little of the nose; with the fish-like pixels off the blob and
    the pixels next to them as bounds it finds the nose."""
    tpl = template_from_clean_heads(0)
    cx, cy, th = 2.0017, 1.5009, 0.35
    px, _ = _lightened_nose_pixels(cx, cy, th, bound_sign=1, relax_px=3)

    def along(f):
        return (f.cx - cx) * math.cos(th) + (f.cy - cy) * math.sin(th)

    for dth in (0.0, 1.0):
        st = th + math.radians(dth)
        start = (cx - 0.001 * dth, cy + 0.001 * dth, math.cos(st), math.sin(st))
        first = tpl.fit_censored(px, start)
        last = tpl.fit_censored(px.relax(2), start)
        assert first.success and last.success
        assert along(first) < -3e-3 and first.cover_nose < 0.1
        # (0.1 mm from the truth, 1.4 mm from the start 1 mm / 1 deg off)
        assert abs(along(last)) < 1.5e-3 and last.cover_nose > 0.3
