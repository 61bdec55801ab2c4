"""The nose's tip from pooled blurred samples (pipeline.vision.nose_tip) and the
estimation's refusal of a tail beat the fin tips do not support (issue 21).

The pooled samples are made here independently of the fit's model: the outline is
filled on a fine grid, blurred with ``scipy.ndimage.gaussian_filter`` and sampled at
random positions, like frames with random sub-pixel placements.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter, map_coordinates

from pipeline.estimation import estimate_trial
from pipeline.estimation.synthetic import synthetic_trial
from pipeline.estimation.tail_beat import _unusable
from pipeline.robot import default_robot
from pipeline.vision.nose_tip import fit_tip, nose_offset, nose_tip, tip_profile

MPP = 0.0044  # m per work pixel (the default folder's binned work images)
TIP = 0.1535  # true tip, m ahead of the (arbitrary) window centroid


def _samples(half, sigma_px: float, n: int = 60000, seed: int = 0):
    """Pooled (s, t, alpha) around a tip at TIP whose half-width at a depth d behind it
    is ``half(d)``, blurred by a Gaussian of ``sigma_px`` work pixels."""
    step = MPP / 10.0
    s_ax = np.arange(TIP - 0.06, TIP + 0.03, step)
    t_ax = np.arange(-0.04, 0.04 + step / 2, step)
    d = TIP - s_ax[:, None]
    inside = (d > 0) & (np.abs(t_ax[None, :]) < half(np.clip(d, 0, None)))
    img = gaussian_filter(inside.astype(float), sigma_px * MPP / step)
    rng = np.random.default_rng(seed)
    s = rng.uniform(TIP - 8 * MPP, TIP + 3 * MPP, n)  # the kernel's sample box
    t = rng.uniform(-6 * MPP, 6 * MPP, n)
    a = map_coordinates(img, [(s - s_ax[0]) / step, (t - t_ax[0]) / step], order=1)
    return s, t, a + rng.normal(0.0, 0.02, n)


@pytest.fixture(scope="module")
def profile():
    return tip_profile(default_robot())


def test_described_nose_tip_is_recovered_where_the_half_crossing_is_inside(profile):
    s, t, a = _samples(lambda d: np.interp(d, *profile), 0.75)
    s05 = nose_offset(s, t, a, MPP)
    tip = nose_tip(s, t, a, MPP, profile)
    assert TIP - s05 > 0.15 * MPP  # the blurred wedge's 0.5 level lies inside the tip
    assert abs(tip - TIP) < 0.06 * MPP, (tip - TIP) / MPP
    _, info = fit_tip(s, t, a, MPP, s05, profile)
    assert info["shape"] == "described"
    assert info["sigma_t"] == pytest.approx(0.75 * MPP, rel=0.15)


def test_nose_pointier_than_described_is_fitted_free(profile):
    # an elliptic nose raised to the power 0.8 (the described one: 0.5, then a polygon)
    def half(d):
        x = np.clip(2.0 * d / 0.12 - (d / 0.12) ** 2, 0.0, 1.0)
        return 0.05 * x**0.8

    s, t, a = _samples(half, 0.75)
    s05 = nose_offset(s, t, a, MPP)
    _, info = fit_tip(s, t, a, MPP, s05, profile)
    tip = nose_tip(s, t, a, MPP, profile)
    assert info["shape"] == "power"  # the described wedge misfits: the samples say so
    assert info["rms_described"] > 2.0 * info["rms_power"]
    assert TIP - s05 > 0.3 * MPP
    assert abs(tip - TIP) < 0.15 * MPP, (tip - TIP) / MPP


def test_generic_body_has_no_described_nose_and_few_samples_give_nan():
    assert tip_profile(None) is None
    s = np.linspace(0, 0.01, 10)
    assert math.isnan(nose_tip(s, 0 * s, 0 * s + 1.0, MPP, None))


def test_unusable_tail_beat_reasons():
    f = np.full(100, 2.0)
    assert "not positive" in _unusable(-f, 100, 100, 2.0, 2.0, 0.1)
    assert "commanded" in _unusable(f + 1.0, 30, 100, 3.0, 2.0, 0.1)  # most tips missing
    assert _unusable(f, 30, 100, 2.0, 2.0, 0.1) == ""  # few tips, but on the command
    assert _unusable(f + 1.0, 100, 100, 3.0, 2.0, 0.1) == ""  # tips there: kept, flagged
    assert "spectral-peak" in _unusable(f + 1.0, 30, 100, 2.0, None, 0.1)


def test_most_tips_missing_is_warned_and_a_wrong_frequency_refused():
    trial = synthetic_trial(seed=3, duration=12.0)
    tracks = trial.tracks.copy()
    rng = np.random.default_rng(0)
    drop = rng.random(len(tracks)) < 0.65
    tracks.loc[drop, ["xt", "yt"]] = np.nan
    res = estimate_trial(tracks, commanded_frequency=2.0, trial_id="few_tips")
    assert "few_fin_tips" in res.summary["flags"]
    assert "fin tip" in res.summary["tail_beat"]["warning"]
    assert abs(res.summary["f_tail_mean"] - 2.0) < 0.05
    # the same tracks against a command the tips do not follow: refused, not used
    res = estimate_trial(tracks, commanded_frequency=3.0, trial_id="few_tips")
    assert "tail_beat_unavailable" in res.summary["flags"]
    assert "not used" in res.summary["tail_beat"]["warning"]
    assert np.isnan(res.states["f_tail"]).all()
    assert np.isfinite(res.states["vy"]).all()
