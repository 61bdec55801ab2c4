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
from synthetic_head import MPP, grid, render

from pipeline.vision.template import FitPixels, HeadTemplate


def _render(cx: float, cy: float, th: float, hide: float | None = None) -> FitPixels:
    """The synthetic head's pixels around (cx, cy); ``hide``: pixels ahead of this s (m,
    head frame) are not visible (a hotspot over the nose)."""
    soft, s_head, _ = render(cx, cy, th)
    X, Y = grid(cx, cy)
    valid = np.ones_like(soft, bool) if hide is None else s_head < hide
    near = np.hypot(X - cx, Y - cy) < 0.23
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


@pytest.mark.parametrize("bound_sign", [1, -1])
def test_lightened_nose_bounded_not_read_as_floor(template, bound_sign):
    """Faint glare over the nose lightens a dark robot towards the floor without looking
    like glare: read as measured, the coverage there says "floor" and the fit slides
    back; as a bound (the true coverage is at least the observed one) the fit stays put,
    and the lightened pixels that still agree with the template count as seen."""
    cx, cy, th = 2.0017, 1.5009, -0.4
    soft, s_head, _ = render(cx, cy, th)
    X, Y = grid(cx, cy)
    near = np.hypot(X - cx, Y - cy) < 0.23
    zone = s_head > 0.10  # the front 5 cm (the nose) under faint glare
    seen = soft.copy()
    if bound_sign > 0:
        # a dark robot: glare lowers its coverage (towards the floor)
        seen[zone] *= np.where((np.arange(zone.sum()) % 3) == 0, 1.0, 0.25)
    else:
        # a bright robot: glare raises the floor's "coverage" ahead of it
        seen[zone] = np.maximum(seen[zone], np.where((np.arange(zone.sum()) % 3) == 0,
                                                      0.0, 0.75))  # fmt: skip
    start = (cx - 0.003 * math.cos(th), cy - 0.003 * math.sin(th), math.cos(th), math.sin(th))

    def pixels(bounded: bool) -> FitPixels:
        valid = ~zone if bounded else np.ones_like(zone)
        bound = np.where(zone, bound_sign, 0).astype(np.int8) if bounded else None
        return FitPixels(x=X[near].astype(np.float32), y=Y[near].astype(np.float32),
                         w=np.ones(int(near.sum()), np.float32),
                         soft=seen[near].astype(np.float32), valid=valid[near],
                         bound=None if bound is None else bound[near])  # fmt: skip

    def along(f) -> float:
        return (f.cx - cx) * math.cos(th) + (f.cy - cy) * math.sin(th)

    read = template.fit(pixels(False), start)
    bounded = template.fit(pixels(True), start)
    assert bounded.success
    assert abs(along(read)) > 3e-3  # slid by more than 3/4 of a pixel (or failed)
    # within half a pixel (the hinge's kink stops the optimiser a little early)
    assert abs(along(bounded)) < min(2e-3, 0.5 * abs(along(read))), along(bounded)
    # a third of the nose's pixels kept their coverage: seen, so the nose is not all lost
    assert bounded.cover_nose > 0.2


def test_glare_bound_sign():
    from pipeline.vision.pose import glare_bound_sign

    assert glare_bound_sign(np.array([-0.6, -0.6, -0.5])) == 1  # dark robot
    assert glare_bound_sign(np.array([0.5, 0.6, 0.6])) == -1  # bright robot
    assert glare_bound_sign(np.array([-0.55, 0.33, 0.77])) == 0  # coloured: no bound
    assert glare_bound_sign(np.zeros(3)) == 0
