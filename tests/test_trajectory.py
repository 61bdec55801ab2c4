"""Gross pose errors against the fish's own motion (pipeline.vision.trajectory).

A head wholly under a blown-out glare patch can be fitted at the patch's edge, pass
every per-frame test and stand still there while the robot swims on.  These tests
drive :func:`along_track_residuals` with made-up tracks of that pattern (a swimming
robot: speeding up from rest, its head swaying at the tail-beat frequency, 1 mm of
measurement noise) and the tracker's last check, :func:`trajectory_outliers`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.contract import QUALITY_OK, QUALITY_REFLECTION
from pipeline.vision import VisionOptions
from pipeline.vision.trajectory import along_track_residuals, trajectory_outliers

FPS = 30.0


def swim(n: int = 450, *, seed: int = 0, heading: float = 0.4):
    """Times, head positions, headings of a robot speeding up to 0.3 m/s and swaying."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    s = 0.3 * (t - 1.5 * (1 - np.exp(-t / 1.5)))  # along the track, from rest
    sway = 0.010 * np.sin(2 * math.pi * 2.3 * t)  # 10 mm at 2.3 Hz, across it
    u = np.array([math.cos(heading), math.sin(heading)])
    v = np.array([-u[1], u[0]])
    xy = 1.0 + s[:, None] * u + sway[:, None] * v + rng.normal(0, 0.001, (n, 2))
    th = heading + 0.15 * np.cos(2 * math.pi * 2.3 * t)  # the head yaws as it sways
    return t, xy, th


def test_a_smooth_swim_has_small_residuals_and_nothing_past_the_tolerance():
    t, xy, th = swim()
    r = along_track_residuals(t, xy, th, np.ones(t.size, bool))[0]
    assert np.isfinite(r).all()
    # the sway (10 mm) is across the track: along it only the noise and the model remain
    assert np.sqrt(np.mean(r**2)) < 0.002
    assert np.abs(r).max() < 0.006


def test_a_stretch_standing_still_behind_the_robot_is_found():
    t, xy, th = swim()
    ok = np.ones(t.size, bool)
    ok[260:298] = False  # under the patch: flagged by the per-frame tests ...
    bad = [273, 278, 280, 283, 284, 285]  # ... but these were fitted at the patch's edge
    ok[bad] = True
    xy = xy.copy()
    xy[bad] = xy[259] + (xy[259] - xy[258]) * np.linspace(0.2, 2.0, len(bad))[:, None]
    r = along_track_residuals(t, xy, th, ok)[0]
    assert (np.abs(r[bad]) > 0.1).all()  # 10-25 cm behind: all of them
    assert (r[bad] < 0).all()  # behind the motion, not ahead of it
    good = np.flatnonzero(ok & ~np.isin(np.arange(t.size), bad))
    # the six bad frames do not pull the fit at the good frames next to them
    assert np.nanmax(np.abs(r[good])) < 0.008


def test_least_squares_alone_would_be_pulled():
    # why the least-median fit: with a plain least-squares quadratic the same six frames
    # pull the prediction at the good frames next to the gap by centimetres
    t, xy, th = swim()
    ok = np.ones(t.size, bool)
    ok[260:298] = False
    bad = [273, 278, 280, 283, 284, 285]
    ok[bad] = True
    xy = xy.copy()
    xy[bad] = xy[259]
    u = np.array([math.cos(0.4), math.sin(0.4)])
    i = 298
    js = np.flatnonzero(ok & (np.abs(t - t[i]) <= 1.0))
    js = js[js != i]
    c = np.polyfit(t[js] - t[i], (xy[js] - xy[i]) @ u, 2)
    assert abs(c[-1]) > 0.015
    r = along_track_residuals(t, xy, th, ok)[0]
    assert abs(r[i]) < 0.008


def test_frames_not_ok_or_not_measured_are_neither_tested_nor_neighbours():
    t, xy, th = swim(200)
    xy = xy.copy()
    ok = np.ones(t.size, bool)
    ok[100] = False
    xy[100] += 0.5  # a wild flagged frame
    xy[120] = np.nan  # a lost one, left ok by mistake: not measured, not tested
    r = along_track_residuals(t, xy, th, ok)[0]
    assert np.isnan(r[[100, 120]]).all()
    assert np.abs(r[np.isfinite(r)]).max() < 0.006


def test_no_far_extrapolation_and_no_residual_without_neighbours():
    t, xy, th = swim(200)
    ok = np.zeros(t.size, bool)
    ok[:60] = True
    ok[90] = True  # 1 s past the last neighbour, beyond window_s / 2 of it: untested
    ok[75] = False
    r = along_track_residuals(t, xy, th, ok)[0]
    assert np.isnan(r[90])
    assert np.isfinite(r[:60]).all()
    few = np.zeros(t.size, bool)
    few[:5] = True
    assert np.isnan(along_track_residuals(t, xy, th, few)[0]).all()


def test_across_a_gap_the_fit_interpolates():
    # neighbours on both sides, the nearest 0.6 s away: tested (interpolation)
    t, xy, th = swim()
    ok = np.ones(t.size, bool)
    ok[200:238] = False
    ok[219] = True
    r = along_track_residuals(t, xy, th, ok)[0]
    assert abs(r[219]) < 0.008


def test_inputs_are_not_modified_and_shapes_are_checked():
    t, xy, th = swim(120)
    ok = np.ones(t.size, bool)
    copies = [a.copy() for a in (t, xy, th, ok)]
    along_track_residuals(t, xy, th, ok)
    for a, b in zip((t, xy, th, ok), copies, strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="same frames"):
        along_track_residuals(t, xy[:-1], th, ok)


def test_the_tracker_flags_the_outliers_and_the_option_turns_it_off():
    t, xy, th = swim()
    xy = xy.copy()
    xy[300:304] -= 0.05 * np.array([math.cos(0.4), math.sin(0.4)])  # 5 cm behind
    cols = (xy[:, 0], xy[:, 1], th)
    quality = np.array([QUALITY_OK] * t.size, dtype=object)
    opts = VisionOptions().trajectory
    assert opts.along_mm == 15.0 and opts.window_s == 1.0
    flagged = trajectory_outliers(opts, FPS, quality, *cols)
    assert sorted(flagged) == [300, 301, 302, 303]
    assert all(-55 < v < -45 for v in flagged.values())  # residuals in mm
    assert (quality[300:304] == QUALITY_REFLECTION).all()
    assert (np.delete(quality, np.s_[300:304]) == QUALITY_OK).all()
    # 5 cm behind passes a 60 mm tolerance, and 0 turns the check off
    quality[:] = QUALITY_OK
    assert trajectory_outliers(opts.model_copy(update={"along_mm": 60.0}), FPS, quality,
                               *cols) == {}
    assert trajectory_outliers(opts.model_copy(update={"along_mm": 0.0}), FPS, quality,
                               *cols) == {}
    assert (quality == QUALITY_OK).all()


def test_frames_isolated_in_a_long_gap_are_judged_across_it():
    # seed-4 tank, JN1_w20_xi10: flagged 120-186, three frames in the middle fitted at a
    # patch's edge 0.2 m behind the robot
    t, xy, th = swim()
    ok = np.ones(t.size, bool)
    ok[120:187] = False
    mid = [148, 149, 150]
    ok[mid] = True
    r, window = along_track_residuals(t, xy, th, ok)
    # good frames there: judged over a window reaching 8 neighbours past the gap
    assert np.all(np.abs(r[mid]) < 0.008)
    assert np.all(window[mid] > 1.4) and window[100] == 1.0
    bad = xy.copy()
    bad[mid] -= 0.2 * np.array([math.cos(0.4), math.sin(0.4)])
    r, window = along_track_residuals(t, bad, th, ok)
    assert np.all(r[mid] < -0.15)
    # with the window kept at 1 s they had too few neighbours to be judged at all
    r1, _ = along_track_residuals(t, bad, th, ok, max_window_s=1.0)
    assert np.isnan(r1[mid]).all()
    # the tracker scales its tolerance with the window and flags them
    cols = (bad[:, 0], bad[:, 1], th)
    quality = np.where(ok, QUALITY_OK, QUALITY_REFLECTION).astype(object)
    assert sorted(trajectory_outliers(VisionOptions().trajectory, FPS, quality, *cols)) == mid
