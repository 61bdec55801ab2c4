"""A synthetic robot head for the head-template tests: a half-ellipse nose on a straight
body, rendered as pixel-averaged coverage (4x4 supersampling) on a 4 mm pixel grid."""

from __future__ import annotations

import math

import numpy as np

MPP = 0.004  # m per pixel
NOSE = 0.15  # window centroid -> nose, m
HALF_W = 0.04  # half width of the body, m
N = 80  # ROI side, px


def coverage(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Inside test of the head shape in its own frame (s forward, t left)."""
    nose_len = 0.08
    body = (s <= NOSE - nose_len) & (np.abs(t) <= HALF_W)
    q = (s - (NOSE - nose_len)) / nose_len
    nose = (s > NOSE - nose_len) & (q**2 + (t / HALF_W) ** 2 <= 1.0)
    return (body | nose).astype(float)


def grid(cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) of the N x N pixel centres around (cx, cy), snapped to the grid."""
    u = (np.arange(N) - N / 2) * MPP + round(cx / MPP) * MPP
    v = (np.arange(N) - N / 2) * MPP + round(cy / MPP) * MPP
    return np.meshgrid(u, v)


def render(cx: float, cy: float, th: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel-averaged coverage of the head at pose (cx, cy, th) and the head-frame (s, t)
    of every pixel centre."""
    X, Y = grid(cx, cy)
    c, s_ = math.cos(th), math.sin(th)
    acc = np.zeros_like(X)
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    for a in sub:
        for b in sub:
            dx, dy = X + a * MPP - cx, Y + b * MPP - cy
            acc += coverage(dx * c + dy * s_, -dx * s_ + dy * c)
    dx, dy = X - cx, Y - cy
    return acc / 16, dx * c + dy * s_, -dx * s_ + dy * c


def pixels(cx: float, cy: float, soft: np.ndarray, valid: np.ndarray):
    """The template fit's pixels (:class:`~pipeline.vision.template.FitPixels`) of a
    rendered head within 0.23 m of (cx, cy)."""
    from pipeline.vision.template import FitPixels

    X, Y = grid(cx, cy)
    near = np.hypot(X - cx, Y - cy) < 0.23
    rows, cols = np.nonzero(near)
    return FitPixels(x=X[near].astype(np.float32), y=Y[near].astype(np.float32),
                     w=np.ones(int(near.sum()), np.float32),
                     soft=np.clip(soft[near], 0, 1).astype(np.float32), valid=valid[near],
                     rows=rows.astype(np.int16), cols=cols.astype(np.int16),
                     shape=near.shape)  # fmt: skip


def template_from_clean_heads(seed: int, n: int = 40):
    """A head template taught by ``n`` clean renders at random poses near (2, 1.5) m."""
    from pipeline.vision.template import HeadTemplate

    rng = np.random.default_rng(seed)
    tpl = HeadTemplate(MPP)
    for _ in range(n):
        cx, cy = 2.0 + rng.uniform(-0.01, 0.01), 1.5 + rng.uniform(-0.01, 0.01)
        th = rng.uniform(-math.pi, math.pi)
        soft, _, _ = render(cx, cy, th)
        tpl.add(pixels(cx, cy, soft, np.ones_like(soft, bool)), cx, cy, math.cos(th),
                math.sin(th))  # fmt: skip
    return tpl

