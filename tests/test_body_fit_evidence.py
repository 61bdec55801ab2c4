"""The body fit's fin of its own colour (pipeline.vision.body_evidence) and its start
from the joints' periodic motion (pipeline.vision.body_harmonic): a black fin the body's
coverage misses is learned and fitted, the frames fitted before it was known are fitted
again, a darkened floor is no fin colour, a frame started in a wrong basin is recovered
from the periodic prediction, and the rigid build keeps phi3 = 0."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.model.params import BodyParams
from pipeline.robot import link_outlines
from pipeline.vision.body_evidence import BodyPixels, FinColour, fin_evidence
from pipeline.vision.body_fit import BodyFitter, BodyModel
from pipeline.vision.body_harmonic import HarmonicStart, huber_harmonic
from pipeline.vision.template import FitPixels

MPP = 0.0045  # metres per work pixel, as the default folder's
GEO = BodyParams().arrays()
FLOOR = np.array([200.0, 140.0, 40.0])  # blue tiles (BGR)
BODY = np.array([30.0, 120.0, 240.0])  # an orange robot
FIN = np.array([30.0, 30.0, 32.0])  # with a black fin plate
F_TAIL = 2.0  # Hz
FPS = 30.0


def _models(rigid: bool = False) -> tuple[BodyModel, BodyModel]:
    """The chain, and the same chain without its fin (a speck far behind)."""
    outlines = link_outlines()
    speck = np.array([[5.0, 0.0], [5.001, 0.0], [5.001, 0.001]])
    kw = dict(ramp_m=1.3 * MPP, rigid=rigid, joint_zone_m=0.0)
    full = BodyModel.from_outlines(outlines, GEO["length"], GEO["lc"][0], **kw)
    body = BodyModel.from_outlines([*outlines[:3], speck], GEO["length"], GEO["lc"][0], **kw)
    return full, body


def _truth(k: int, rigid: bool = False) -> np.ndarray:
    """Frame ``k``'s pose: the head swims along x, the joints beat at F_TAIL."""
    w = 2 * math.pi * F_TAIL * k / FPS
    phi3 = 0.0 if rigid else 0.45 * math.sin(w - 1.6)
    return np.array([1.0 + 0.01 * k, 1.0, 0.0, 0.40 * math.sin(w), 0.45 * math.sin(w - 0.8),
                     phi3, 1.0])  # fmt: skip


def _frame(models: tuple[BodyModel, BodyModel], pose: np.ndarray, fin_colour: np.ndarray,
           rng: np.random.Generator, *, fin_in_body: bool = False) -> BodyPixels:  # fmt: skip
    """The pixels of a disk round the body at ``pose``: colours of the body, the fin and
    the floor mixed by coverage, with noise; the soft coverage is the body's alone (the
    body's contrast direction misses the fin) unless ``fin_in_body``."""
    full, body = models
    cx, cy = pose[0] - 0.25 * math.cos(pose[2]), pose[1] - 0.25 * math.sin(pose[2])
    n = int(0.72 / MPP)
    g = (np.arange(n) - n / 2 + 0.5) * MPP
    X, Y = np.meshgrid(cx + g, cy + g)
    X, Y = X.ravel(), Y.ravel()
    keep = (X - cx) ** 2 + (Y - cy) ** 2 < 0.36**2
    X, Y = X[keep], Y[keep]
    a_all = full.coverage(pose, X, Y)
    a_body = body.coverage(pose, X, Y)
    a_fin = np.clip(a_all - a_body, 0.0, 1.0)
    colour = (FLOOR + a_body[:, None] * (BODY - FLOOR) + a_fin[:, None] * (fin_colour - FLOOR)
              + rng.normal(0.0, 2.0, (X.size, 3)))  # fmt: skip
    soft = a_all if fin_in_body else a_body
    px = FitPixels(x=X.astype(np.float32), y=Y.astype(np.float32),
                   w=np.ones(X.size, np.float32), soft=soft.astype(np.float32),
                   valid=np.ones(X.size, bool))  # fmt: skip
    floor = np.tile(FLOOR, (X.size, 1)).astype(np.float32)
    return BodyPixels(px=px, n_roi=X.size, colour=colour.astype(np.float32), floor=floor)


def _fin_direction_error_deg(fit_pose: np.ndarray, pose: np.ndarray) -> float:
    return abs(math.degrees((fit_pose[4] + fit_pose[5]) - (pose[4] + pose[5])))


def _fitter(model: BodyModel, harmonic: bool) -> BodyFitter:
    return BodyFitter(model, max_iter=8, checkerboard_m=MPP,
                      harmonic=HarmonicStart(FPS) if harmonic else None)  # fmt: skip


def test_a_black_fin_is_learned_and_fitted_and_the_learning_frames_again():
    models = _models()
    rng = np.random.default_rng(1)
    frames = [(_truth(k), _frame(models, _truth(k), FIN, rng)) for k in range(16)]
    fin = fin_evidence(models[0], MPP, shadow_min=0.4, learn_frames=10)
    plain = _fitter(models[0], harmonic=False)
    seen = _fitter(models[0], harmonic=False)
    fits, plain_err = [], []
    for k, (pose, bp) in enumerate(frames):
        head = (pose[0], pose[1], pose[2])
        plain_err.append(_fin_direction_error_deg(plain.fit(bp.px, k, head).pose, pose))
        fits.append(fin.fit(seen, bp, k, head, (math.nan, math.nan)))
    assert fin.colour is not None
    assert np.abs(fin.colour - FIN).max() < 15.0
    err = [_fin_direction_error_deg(f.pose, pose)
           for f, (pose, _) in zip(fits, frames, strict=True)]
    # the learning frames' fits were made without the fin; they are fitted again
    assert max(err) < 4.0
    # without the fin's colour the fin is not where the pixels put it
    assert np.median(plain_err) > 3 * max(np.median(err), 1.0)


def test_a_fin_of_the_body_s_colour_or_a_darkened_floor_is_no_fin_colour():
    models = _models()
    rng = np.random.default_rng(2)
    fin = FinColour(fin_area_px=400.0, shadow_min=0.4, learn_frames=5)
    for k in range(5):  # a dark fin the body's coverage already sees
        bp = _frame(models, _truth(k), 0.7 * BODY, rng, fin_in_body=True)
        assert fin.pixels(bp) is bp.px
        fin.learn(bp)
    assert fin.decided and fin.colour is None
    shadowed = FinColour(fin_area_px=400.0, shadow_min=0.4, learn_frames=5)
    for k in range(5):  # the fin's pixels a darker copy of the floor (a shadow's colour)
        shadowed.learn(_frame(models, _truth(k), 0.3 * FLOOR, rng))
    assert shadowed.decided and shadowed.colour is None


def test_a_frame_started_in_a_wrong_basin_is_recovered_from_the_periodic_motion():
    models = _models()
    rng = np.random.default_rng(3)
    results = {}
    for harmonic in (False, True):
        f = _fitter(models[0], harmonic)
        fin = fin_evidence(models[0], MPP, shadow_min=0.4, learn_frames=3)
        err = []
        for k in range(64):
            pose = _truth(k)
            bp = _frame(models, pose, FIN, rng)
            if k == 60:  # the warm start's last fits put the fin on the other side
                f._hist = [(s, np.r_[p[:4], -p[4], -p[5], p[6]]) for s, p in f._hist]
                f._misfit = [10.0] * len(f._misfit)  # (nothing triggers a reseed)
            fit = fin.fit(f, bp, k, (pose[0], pose[1], pose[2]), (math.nan, math.nan))
            err.append(_fin_direction_error_deg(fit.pose, pose))
        results[harmonic] = err[60]
    assert results[True] < 4.0
    assert results[False] > 10.0


def test_the_rigid_build_keeps_phi3_zero_with_both():
    models = _models(rigid=True)
    rng = np.random.default_rng(4)
    f = _fitter(models[0], harmonic=True)
    fin = fin_evidence(models[0], MPP, shadow_min=0.4, learn_frames=5)
    fits = []
    for k in range(36):
        pose = _truth(k, rigid=True)
        fits.append((pose, fin.fit(f, _frame(models, pose, FIN, rng), k,
                                   (pose[0], pose[1], pose[2]), (math.nan, math.nan))))
    assert fin.colour is not None
    for pose, fit in fits:  # the learning frames' fits included, fitted again
        assert fit.pose[5] == 0.0
        assert _fin_direction_error_deg(fit.pose, pose) < 4.0


def test_the_huber_harmonic_fit_ignores_a_wrong_basin_every_few_frames():
    t = np.arange(60) / FPS
    y = 0.5 * np.sin(2 * math.pi * F_TAIL * t - 0.3)
    bad = y.copy()
    bad[::6] += 0.9  # one frame in six in another basin
    c = huber_harmonic(t, np.c_[bad, y], F_TAIL)
    fit = np.c_[np.ones_like(t), np.cos(2 * math.pi * F_TAIL * t),
                np.sin(2 * math.pi * F_TAIL * t), np.cos(4 * math.pi * F_TAIL * t),
                np.sin(4 * math.pi * F_TAIL * t)] @ c  # fmt: skip
    assert np.abs(fit[:, 1] - y).max() < 1e-6
    assert np.abs(fit[:, 0] - y).max() < 0.05
    h = HarmonicStart(FPS)
    for k in range(60):
        p = np.zeros(7)
        p[3] = bad[k]
        h.add(k, p)
    pred = h.predict(60)
    assert pred is not None
    assert h.frequency == pytest.approx(F_TAIL, abs=0.05)
    assert pred[0] == pytest.approx(0.5 * math.sin(2 * math.pi * F_TAIL * 2.0 - 0.3), abs=0.05)
