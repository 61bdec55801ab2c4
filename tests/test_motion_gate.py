"""Motion gate of the head-template recovery (:func:`pipeline.vision.gates.motion_gate`).

A head whose nose is hidden (washed out) still gives a clean-looking fit, but when the
hotspot's unsaturated rim also dims the front of the head the fit slides back along the
axis by several mm -- lateral position and heading stay right, the residual and the
covariance look like a good fit's (the failure on the virtual tank).  The gate must
accept the fit of a merely hidden nose, reject the slid one, and never accept a fit
without trusted motion on both sides.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from synthetic_head import NOSE, template_from_clean_heads
from synthetic_head import pixels as _pixels
from synthetic_head import render as _render

from pipeline.vision.gates import doubtful_reference, motion_gate, predict_motion, stretch_gate
from pipeline.vision.options import VisionOptions
from pipeline.vision.template import HeadFit, HeadTemplate

FPS = 30.0


@pytest.fixture(scope="module")
def template() -> HeadTemplate:
    return template_from_clean_heads(1)


def _path(k: int) -> tuple[float, float, float]:
    """A smooth swim: 0.2 m/s, the heading oscillating by 3 deg at 2 Hz."""
    th0, v = 0.7, 0.2
    t = k / FPS
    th = th0 + math.radians(3.0) * math.sin(2 * math.pi * 2.0 * t)
    # position: the speed along the mean heading plus a small lateral sway
    sway = 0.002 * math.sin(2 * math.pi * 2.0 * t)
    cx = 2.0 + v * t * math.cos(th0) - sway * math.sin(th0)
    cy = 1.5 + v * t * math.sin(th0) + sway * math.cos(th0)
    return cx, cy, th


def _hidden_nose_fit(tpl: HeadTemplate, k: int, dim: float) -> HeadFit:
    """Fit of frame ``k`` with the front 3 cm of the head washed out (invisible) and the
    2 cm behind it dimmed by ``dim`` (the hotspot's unsaturated rim)."""
    cx, cy, th = _path(k)
    soft, s, _ = _render(cx, cy, th)
    hidden = NOSE - 0.03
    valid = s < hidden
    soft = soft.copy()
    soft[(s >= hidden - 0.02) & valid] *= 1.0 - dim
    px = _pixels(cx, cy, soft, valid)
    start = (cx + 0.003 * math.cos(th), cy + 0.003 * math.sin(th), math.cos(th), math.sin(th))
    return tpl.fit_censored(px, start)


def _along(f: HeadFit, k: int) -> float:
    cx, cy, th = _path(k)
    return (f.cx - cx) * math.cos(th) + (f.cy - cy) * math.sin(th)


def _gate(reference, fits):
    o = VisionOptions().recovery.motion
    span = max(2, int(round(o.span_s * FPS)))
    return motion_gate(reference, fits, span, o.along_mm * 1e-3, o.lat_mm * 1e-3,
                       math.radians(o.deg), tol_reference=o.reference_mm * 1e-3)


def test_slid_fit_rejected_true_fit_accepted(template):
    good = _hidden_nose_fit(template, 10, 0.0)
    slid = _hidden_nose_fit(template, 13, 0.35)
    # the premise: both fits look clean and see little of the nose; the slid one is
    # several mm behind the truth along the axis, the good one within a millimetre
    for f in (good, slid):
        assert f.success and f.cover > 0.7 and f.cover_nose < 0.5
    assert abs(_along(good, 10)) < 1e-3
    assert _along(slid, 13) < -3e-3
    reference = {k: _path(k) for k in range(30) if k not in (10, 13)}
    out = _gate(reference, {10: good, 13: slid})
    assert set(out) == {10}
    # the pose written is the fit's own, not the prediction
    assert out[10] is good


def test_no_acceptance_without_both_sides(template):
    good = _hidden_nose_fit(template, 10, 0.0)
    # trusted frames only before: an extrapolation never decides
    assert _gate({k: _path(k) for k in range(10)}, {10: good}) == {}
    # trusted frames on both sides but 6 frames apart (> 0.14 s)
    ref = {k: _path(k) for k in range(30) if not 10 <= k < 15}
    assert _gate(ref, {10: good}) == {}


def test_accepted_fits_do_not_extend_the_reference(template):
    """Fits share their bias with their neighbours: a stretch is not eaten from its ends
    by a chain of accepted fits."""
    fits = {k: _hidden_nose_fit(template, k, 0.0) for k in range(10, 17)}
    ref = {k: _path(k) for k in range(40) if k not in fits}
    out = _gate(ref, fits)
    # frames 10-16: the nearest trusted frames, 9 and 17, are 8 frames apart: none
    assert out == {}
    ref[13] = _path(13)  # a trusted frame in the middle: 10-16 now within 4 frames
    assert set(_gate(ref, {k: f for k, f in fits.items() if k != 13})) == {10, 11, 12, 14,
                                                                          15, 16}


def _fit_at(k: int, along: float = 0.0, lateral: float = 0.0) -> HeadFit:
    """A clean-looking fit of frame ``k`` of the swim, ``along`` / ``lateral`` m off."""
    cx, cy, th = _path(k)
    c, s = math.cos(th), math.sin(th)
    return HeadFit(cx=cx + along * c - lateral * s, cy=cy + along * s + lateral * c, ux=c,
                   uy=s, resid=0.05, std_m=2e-4, std_rad=5e-4, cover=0.45, n_px=500,
                   success=True, cover_nose=0.2)  # fmt: skip


def _stretch(reference, fits):
    o = VisionOptions().recovery
    span = max(2, int(round(o.motion.span_s * FPS)))
    return stretch_gate(reference, fits, min_gap=span, max_gap=int(o.stretch.max_s * FPS),
                        tol=o.stretch.along_mm * 1e-3)


def test_stretch_gate_along_the_axis_only():
    """A 13-frame stretch without trusted frames (out of the motion gate's reach): fits
    within a few mm along their axis are taken, a fit slid by 2 cm is not; the lateral
    position is the fit's own (the sway at the tail-beat frequency makes a prediction
    across a long gap worthless)."""
    gap = range(20, 33)
    ref = {k: _path(k) for k in range(60) if k not in gap}
    fits = {k: _fit_at(k, along=0.002 * (-1) ** k) for k in gap}
    fits[25] = _fit_at(25, along=-0.02)
    fits[27] = _fit_at(27, lateral=0.006)
    out = _stretch(ref, fits)
    assert set(out) == set(gap) - {25}
    assert out[27] is fits[27]  # the pose written is the fit's
    assert _gate(ref, fits) == {}  # the motion gate alone takes none of them


def test_stretch_gate_needs_both_sides_and_a_short_gap():
    # trusted frames only before the stretch (the video's end): nothing
    assert _stretch({k: _path(k) for k in range(20)}, {k: _fit_at(k) for k in (20, 21)}) == {}
    # a gap longer than fit_stretch_max_s (0.5 s = 15 frames here): nothing
    gap = range(20, 40)
    ref = {k: _path(k) for k in range(60) if k not in gap}
    assert _stretch(ref, {k: _fit_at(k) for k in gap}) == {}
    # a short gap is the motion gate's: a fit 3 mm off it refused stays refused
    ref = {k: _path(k) for k in range(60) if k != 20}
    slid = {20: _fit_at(20, along=0.003)}
    assert _gate(ref, slid) == {} and _stretch(ref, slid) == {}


def test_predict_motion_quadratic_across_line_along():
    def p(k):
        return 1.0 + 0.01 * k + 0.001 * k**2, 2.0 - 0.02 * k + 0.0005 * k**2, 0.01 * k**2

    trusted = {k: p(k) for k in (3, 4, 7, 8)}
    got = predict_motion(trusted, 5, 3)
    assert got is not None
    # heading: the quadratic through the four
    assert got[2] == pytest.approx(p(5)[2], abs=1e-9)
    # along that heading, the line between frames 4 and 7; across it, the quadratic
    c, s = math.cos(got[2]), math.sin(got[2])
    line = np.array(p(4)[:2]) + (np.array(p(7)[:2]) - np.array(p(4)[:2])) / 3
    quad = np.array(p(5)[:2])
    g = np.array(got[:2])
    assert (g - line) @ (c, s) == pytest.approx(0.0, abs=1e-12)
    assert (g - quad) @ (-s, c) == pytest.approx(0.0, abs=1e-12)
    assert abs((quad - line) @ (c, s)) > 1e-4  # the two do differ along here
    # heading continuous across +-pi
    tw = {3: (0.0, 0.0, math.pi - 0.02), 4: (0.0, 0.0, math.pi - 0.01),
          6: (0.0, 0.0, -math.pi + 0.01), 7: (0.0, 0.0, -math.pi + 0.02)}
    th = predict_motion(tw, 5, 3)[2]
    assert abs(math.remainder(th - math.pi, 2 * math.pi)) < 1e-9
    assert predict_motion({k: p(k) for k in (3, 4)}, 5, 3) is None
    # the span is between the nearest trusted frames on either side
    wide = {k: p(k) for k in (2, 3, 7, 8)}
    assert predict_motion(wide, 5, 4) is not None
    assert predict_motion(wide, 5, 3) is None
    assert predict_motion({k: p(k) for k in (1, 9)}, 5, 3) is None


def test_predict_motion_along_does_not_overshoot_a_shared_bias():
    """Next to a hotspot the nearest trusted fits share a bias along the axis (the
    default set's JN3_w22_xi10 450 and 453: 2.7 and 2.5 mm behind the truth, 449 and 454
    within 0.7 mm).  A quadratic through the four bends through the dip and predicts 451
    further back than either neighbour (3.9 mm behind), so a good fit there (0.9 mm
    behind) was refused; the line between the nearest two predicts within their range."""
    v = 0.01  # m per frame, heading 0
    bias = {2: -0.0007, 3: -0.0027, 6: -0.0025, 7: -0.0001}
    trusted = {k: (v * k + b, 0.0, 0.0) for k, b in bias.items()}
    got = predict_motion(trusted, 4, 4)
    assert got is not None
    along_bias = got[0] - v * 4
    assert -0.0027 <= along_bias <= -0.0025
    js = np.array(sorted(bias), dtype=float)
    quad = np.polyval(np.polyfit(js - 4, [bias[int(j)] for j in js], 2), 0.0)
    assert quad < -0.0030  # what the quadratic alone would have predicted


def test_transient_hotspot_on_the_nose_recovered_on_a_clip(tmp_path):
    """End to end: a saturated hotspot (3 cm core, fading by 7 cm) sits on the nose in two
    single frames of a clip.  The frames are flagged, their fits see too little of the
    nose to be well-determined on their own, and the motion of the frames around them
    recovers them within a pixel (8.7 mm); with the gate off they stay flagged."""
    from test_vision import Clip, _errors, _hotspot

    from pipeline.vision import VisionOptions, track_video

    clip = Clip("dark_on_light", seed=3, seconds=3.0)
    tr = clip.truth
    mpp = 5.0 / 640
    hit = (40, 60)
    frames = []
    for i, f in enumerate(clip.frames):
        if i in hit:
            nose = np.array([tr.x0[i] + 0.19 * math.cos(tr.theta0[i]),
                             tr.y0[i] + 0.19 * math.sin(tr.theta0[i])])  # fmt: skip
            f = _hotspot(f, clip.camera.project_xy(nose), 0.03 / mpp, 0.07 / mpp)
        frames.append(f)
    video = clip.write(tmp_path, "nose_hotspot", frames=frames)
    res = track_video(video, tmp_path / "nose_hotspot.json")
    tk = res.tracks
    assert res.summary["glare_recovery"]["motion_gated"] == list(hit)
    e = _errors(tk, tr)
    for k in hit:
        assert tk.quality[k] == "ok" and tk.pose_fit[k] == 1
        assert e["pos"][k] < 0.004, e["pos"][k]
    off = track_video(video, tmp_path / "nose_hotspot.json",
                      options=VisionOptions(recovery={"motion": {"along_mm": 0.0}}))  # fmt: skip
    assert all(off.tracks.quality[k] == "reflection" for k in hit)


def _shifted(k: int, along: float) -> tuple[float, float, float]:
    cx, cy, th = _path(k)
    return cx + along * math.cos(th), cy + along * math.sin(th), th


def test_a_reference_off_the_motion_vouches_for_nothing():
    """The seed-3 tank's JN1_w20_xi70 405: a well-determined fit 17 mm behind the truth
    was a reference; the line through it accepted a fit 11 mm behind (406).  A reference
    that would not pass the along-axis gate against its own neighbours does not vouch."""
    ref = {k: _path(k) for k in range(40) if k not in (20, 21, 22, 23, 24, 26, 27)}
    ref.update({22: _path(22), 25: _shifted(25, -0.017), 28: _path(28)})
    # 26 lies between 25 (off) and 28: a fit on the line through them would be accepted
    w = 1 / 3
    on_line = _fit_at(26, along=-0.017 * (1 - w))
    assert _gate(ref, {26: on_line}) == {}
    assert doubtful_reference(ref, 26, 3, 0.005)
    # the same neighbours, 25 right: a right fit is accepted; 25 off by 3 mm (within the
    # reference tolerance) still vouches for a fit on the line through it
    ref[25] = _path(25)
    assert set(_gate(ref, {26: _fit_at(26)})) == {26}
    ref[25] = _shifted(25, -0.003)
    assert not doubtful_reference(ref, 26, 3, 0.005)
    assert set(_gate(ref, {26: _fit_at(26, along=-0.003 * (1 - w))})) == {26}


def test_an_unjudged_reference_still_vouches():
    # the nearest frame after has no trusted neighbour beyond it within reach: not judged
    ref = {k: _path(k) for k in range(20)}
    ref[22] = _path(22)
    assert not doubtful_reference(ref, 21, 3, 0.005)
    assert set(_gate(ref, {21: _fit_at(21)})) == {21}
