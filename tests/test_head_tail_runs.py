"""Head-tail judgement over runs of consistent heading (pipeline.vision.head_tail).

A heading can turn round a little at a time while the body is hidden (a glare passage),
so no frame-to-frame jump marks the swap; the body shape of the frames after it says
tail-first.  These tests drive :func:`head_tail_runs` with measurements made up to that
pattern, and :func:`shape_splits` with vote sequences.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from pipeline.vision import VisionOptions
from pipeline.vision.head_tail import head_tail_runs, shape_splits

FPS = 30.0


def test_shape_splits_finds_the_sign_change():
    votes = np.r_[np.full(40, 0.3), np.zeros(10), np.full(30, -0.3)]
    (k,) = shape_splits(votes, 4.0)
    # anywhere in the evidence-free stretch: each side keeps all of its own votes
    assert 40 <= k <= 50
    assert votes[:k].sum() > 0 > votes[k:].sum()


def test_shape_splits_needs_evidence_on_both_sides():
    # 10 opposite frames (3.0 of evidence) inside a long run: not enough for a split at 4
    votes = np.r_[np.full(60, 0.3), np.full(10, -0.3), np.full(60, 0.3)]
    assert shape_splits(votes, 4.0) == []
    assert shape_splits(votes, 0.0) == []  # 0 turns the split off
    # a clean run never splits, however long
    assert shape_splits(np.full(500, 0.3), 4.0) == []


def test_shape_splits_recurses():
    votes = np.r_[np.full(30, 0.3), np.full(30, -0.3), np.full(30, 0.3)]
    assert shape_splits(votes, 4.0) == [30, 60]


def _measurement(x: float, heading: float, skew: float, glare: float) -> SimpleNamespace:
    return SimpleNamespace(cx=x, cy=2.0, ux=math.cos(heading), uy=math.sin(heading),
                           skew=skew, glare_frac=glare, area_px=1000.0,
                           touches_frame=False)  # fmt: skip


def _gradual_swap(n_before: int = 60, n_turn: int = 20, n_after: int = 60) -> dict:
    """A robot swimming along +x; in a glare stretch the measured axis turns by 180 deg
    in 9 deg steps, and afterwards it is tail-first (heading -x, body shape says so)."""
    recs = {}
    i = 0
    for _ in range(n_before):
        recs[i] = _measurement(1.0 + 0.01 * i, 0.0, 0.3, 0.0)
        i += 1
    for k in range(n_turn):
        recs[i] = _measurement(1.0 + 0.01 * i, math.pi * (k + 1) / n_turn, 0.0, 0.5)
        i += 1
    for _ in range(n_after):
        recs[i] = _measurement(1.0 + 0.01 * i, math.pi, -0.3, 0.0)
        i += 1
    return recs


def test_gradual_swap_is_flipped_after_it():
    recs = _gradual_swap()
    flipped = head_tail_runs(recs, FPS, VisionOptions())
    after = set(range(80, 140))
    assert after <= flipped
    assert not flipped & set(range(60))


def test_gradual_swap_without_the_split_is_carried_tail_first():
    # the failure the split mends: one run, the earlier head-first frames outvote the
    # later tail-first ones, and the whole run keeps its sign
    recs = _gradual_swap(n_before=90)
    opts = VisionOptions(head_tail={"flip_split_evidence": 0.0})
    assert head_tail_runs(recs, FPS, opts) == set()
