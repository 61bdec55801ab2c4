"""Tests of the rigid head-template fit (pipeline.vision.template).

A synthetic head (a half-ellipse nose on a straight body, pixel-averaged coverage) is
rendered at random sub-pixel poses on a 4 mm pixel grid: the template learned from
clean renders must give back the pose of a new render, also with part of the head not
visible, and say so (low cover) when most of the outline is hidden.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.vision.template import FitPixels, HeadTemplate

MPP = 0.004  # m per pixel
NOSE = 0.15  # window centroid -> nose, m
HALF_W = 0.04  # half width of the body, m


def _coverage(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Inside test of the head shape in its own frame (s forward, t left)."""
    nose_len = 0.08
    body = (s <= NOSE - nose_len) & (np.abs(t) <= HALF_W)
    q = (s - (NOSE - nose_len)) / nose_len
    nose = (s > NOSE - nose_len) & (q**2 + (t / HALF_W) ** 2 <= 1.0)
    return (body | nose).astype(float)


def _render(cx: float, cy: float, th: float, hide: float | None = None) -> FitPixels:
    """Pixel-averaged coverage (4x4 supersampling) around (cx, cy); ``hide``: pixels
    ahead of this s (m, head frame) are not visible (a hotspot over the nose)."""
    n = 80
    u = (np.arange(n) - n / 2) * MPP + round(cx / MPP) * MPP
    v = (np.arange(n) - n / 2) * MPP + round(cy / MPP) * MPP
    X, Y = np.meshgrid(u, v)
    c, s_ = math.cos(th), math.sin(th)
    acc = np.zeros_like(X)
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    for a in sub:
        for b in sub:
            dx, dy = X + a * MPP - cx, Y + b * MPP - cy
            acc += _coverage(dx * c + dy * s_, -dx * s_ + dy * c)
    soft = acc / 16
    dx, dy = X - cx, Y - cy
    s_head = dx * c + dy * s_
    valid = np.ones_like(soft, bool) if hide is None else s_head < hide
    near = np.hypot(dx, dy) < 0.23
    return FitPixels(x=X[near].astype(np.float32), y=Y[near].astype(np.float32),
                     w=np.ones(int(near.sum()), np.float32),
                     soft=soft[near].astype(np.float32), valid=valid[near])  # fmt: skip


@pytest.fixture(scope="module")
def template() -> HeadTemplate:
    rng = np.random.default_rng(0)
    tpl = HeadTemplate(MPP)
    for _ in range(40):
        cx, cy = 2.0 + rng.uniform(-0.01, 0.01), 1.5 + rng.uniform(-0.01, 0.01)
        th = rng.uniform(-math.pi, math.pi)
        tpl.add(_render(cx, cy, th), cx, cy, math.cos(th), math.sin(th))
    assert tpl.ready
    return tpl


@pytest.mark.parametrize("hide", [None, 0.11])
def test_fit_recovers_pose(template, hide):
    cx, cy, th = 2.0031, 1.4987, 0.7
    px = _render(cx, cy, th, hide=hide)
    # start 8 mm and 3 deg off, as a motion prediction would be
    st = th + math.radians(3)
    f = template.fit(px, (cx + 0.006, cy - 0.005, math.cos(st), math.sin(st)))
    assert f.success
    # a quarter pixel with the nose's tip hidden (the template is the blurred outline:
    # with one side of it missing the blur no longer cancels), an eighth without
    assert math.hypot(f.cx - cx, f.cy - cy) < (0.5e-3 if hide is None else 1.0e-3)
    assert abs(math.remainder(math.atan2(f.uy, f.ux) - th, 2 * math.pi)) < math.radians(0.3)
    if hide is None:
        assert f.cover > 0.99
    else:
        assert 0.5 < f.cover < 0.99  # the nose's outline is missing from the visible part


def test_hidden_head_is_reported_by_cover(template):
    px = _render(2.0, 1.5, 0.2, hide=-0.05)  # only the straight body behind is visible
    f = template.fit(px, (2.004, 1.5, math.cos(0.2), math.sin(0.2)))
    # along the straight body the position along the axis is not determined: the
    # visible part carries little of the outline, so the caller rejects the fit
    assert f.cover < 0.6
