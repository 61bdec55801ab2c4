"""Recovery of compromised heads: the censored head-template fit.

A synthetic head (as in ``test_template``: a half-ellipse nose on a straight body,
pixel-averaged coverage on a 4 mm grid) is spoiled the two ways the virtual tank spoils
it: specular glints on the robot's back (fish pixels that look like floor, their cores
detected as glare, their blurred rims not), and a shadow or dark floor line joined to
one flank (floor pixels that look like fish).  The plain least-squares fit is pulled off
by them; the censored fit must give the pose back within a fraction of a pixel.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from synthetic_head import HALF_W, MPP, NOSE, template_from_clean_heads
from synthetic_head import pixels as _pixels
from synthetic_head import render as _render

from pipeline.vision.template import HeadTemplate


@pytest.fixture(scope="module")
def template() -> HeadTemplate:
    return template_from_clean_heads(0)


POSE = (2.0031, 1.4987, 0.7)


def _start() -> tuple[float, float, float, float]:
    cx, cy, th = POSE
    st = th + math.radians(2)
    return cx + 0.004, cy - 0.003, math.cos(st), math.sin(st)


def _err(f) -> tuple[float, float]:
    cx, cy, th = POSE
    return (math.hypot(f.cx - cx, f.cy - cy),
            math.degrees(abs(math.remainder(math.atan2(f.uy, f.ux) - th, 2 * math.pi))))


def _blob(s: np.ndarray, t: np.ndarray, s0: float, t0: float, r_px: float) -> np.ndarray:
    """A glint: Gaussian blob of radius ``r_px`` (its blurred rim reaches ~2 r)."""
    return np.exp(-((s - s0) ** 2 + (t - t0) ** 2) / (2 * (r_px * MPP) ** 2))


def test_glints_on_the_back_are_censored(template):
    cx, cy, th = POSE
    soft, s, t = _render(cx, cy, th)
    g = np.zeros_like(soft)
    # glints on the back and one on the nose's flank, straddling the outline
    for s0, t0 in ((0.02, 0.01), (-0.06, -0.02), (0.11, 0.034), (0.13, -0.02)):
        g = np.maximum(g, _blob(s, t, s0, t0, 1.6))
    spoiled = soft * (1.0 - 0.9 * g)  # the fish looks like floor under the glint
    valid = g < 0.5  # the glare test finds the glints' cores, not their rims
    px = _pixels(cx, cy, spoiled, valid)
    plain = template.fit(px, _start())
    cens = template.fit_censored(px, _start())
    assert cens.success and cens.n_censored > 0
    e_pos, e_head = _err(cens)
    assert e_pos < 0.15e-3, e_pos  # within 1/25 px
    assert e_head < 0.1
    # the plain fit is pulled off by the rims (0.26 mm here: this is why censoring is
    # needed; real glints were larger and brighter)
    assert _err(plain)[0] > 3 * e_pos
    assert cens.cover > 0.6 and cens.cover_nose > 0.5


@pytest.mark.parametrize("depth", [0.9, 0.6])
def test_shadow_joined_to_a_flank_is_censored(template, depth):
    """A dark floor line / shadow along the left flank reads as fish coverage."""
    cx, cy, th = POSE
    soft, s, t = _render(cx, cy, th)
    band = (t > HALF_W) & (t < HALF_W + 3 * MPP) & (s < NOSE - 0.06)
    spoiled = np.maximum(soft, depth * band)
    px = _pixels(cx, cy, spoiled, np.ones_like(soft, bool))
    plain = template.fit(px, _start())
    cens = template.fit_censored(px, _start())
    e_pos, e_head = _err(cens)
    assert cens.success and cens.n_censored > 0
    assert e_pos < 0.15e-3, e_pos
    assert e_head < 0.1
    # read as fish, the band pulls the plain fit sideways by 0.9-2.1 mm
    assert _err(plain)[0] > 0.5e-3


def test_hidden_nose_is_reported(template):
    """With the nose's outline invisible the position along the axis is not fixed:
    ``cover_nose`` says so (the tracker then keeps the frame flagged)."""
    cx, cy, th = POSE
    soft, s, _ = _render(cx, cy, th)
    px = _pixels(cx, cy, soft, s < NOSE - 0.05)
    f = template.fit_censored(px, _start())
    assert f.cover_nose < 0.3
