"""The states' velocity std covers the head motion the read-out misses (issue 21).

With phasors up to 3f the states hold no 4f surge along the body (nor 5f sway across
it); ``std.missing_motion`` measures those lines phase-locked in the read-out residual
and adds them to the read-out variance
(docs/decisions/estimation-std-coverage.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.estimation import estimate_trial
from pipeline.estimation import std_calibration as sc
from pipeline.estimation.options import EstimationOptions
from pipeline.estimation.position_model import gait_axes
from pipeline.estimation.synthetic import synthetic_trial

HEADING = 0.3


def _phase(t: np.ndarray, f: float) -> np.ndarray:
    return 2 * np.pi * f * t


def test_locked_line_excess_measures_a_line_and_not_noise():
    """A line in white noise comes out at its mean square; coloured noise alone leaks
    into a least-squares line by its spectrum there, which the side bands take out."""
    rng = np.random.default_rng(3)
    t = np.arange(450) / 30.0
    f, amp, sigma = 2.0, 5e-5, 5e-5
    ph = _phase(t, f)
    resid = rng.normal(0.0, sigma, (t.size, 2))
    resid[:, 0] += amp * np.cos(4 * ph + 0.7)
    use = np.ones(t.size, bool)
    ex = sc.locked_line_excess(resid, use, ph, t, f)
    assert ex.shape == (2, sc.LOCKED_MAX_HARMONIC)
    assert ex[0, 3] == pytest.approx(amp**2 / 2, rel=0.35)
    assert np.max(ex[1]) < 0.05 * amp**2 / 2
    # too few frames or no frequency: nothing is measured
    assert not sc.locked_line_excess(resid, use & (t < 1.0), ph, t, f).any()
    assert not sc.locked_line_excess(resid, use, ph, t, float("nan")).any()
    # AR(1) noise (rho 0.9) without any line: the raw line measure is its spectrum;
    # the side bands and the significance weight leave little of it
    raw, excess = [], []
    for seed in range(10):
        r = np.random.default_rng(seed)
        e = np.zeros((t.size, 2))
        for k in range(1, t.size):
            e[k] = 0.9 * e[k - 1] + r.normal(0.0, 3e-4, 2)
        excess.append(sc.locked_line_excess(e, use, ph, t, f)[:, :3])
        raw.append([[sc._locked_power(t, e[:, a], j * ph) for j in (1, 2, 3)]
                    for a in range(2)])
    assert np.mean(excess) < 0.1 * np.mean(raw)


def test_missing_motion_variance_is_the_line_less_the_tracker_next_door():
    """Along the body (on-axis 2f, 4f) the 4f line above 3 phasors counts, less the
    geometric mean of its off-axis neighbours 3f and 5f, in velocity times (4 omega)^2;
    nothing at the start-up's frames, nothing below the neighbours."""
    n = 50
    omega = np.full(n, 2 * np.pi * 2.0)
    periodic = np.ones(n, bool)
    periodic[:10] = False
    gait = gait_axes(sc.LOCKED_MAX_HARMONIC, True)
    ex = np.array([4e-9, 9e-9, 1e-10, 2e-9, 4e-10])
    var = sc.missing_motion_variance(ex, 3, gait[0], omega, periodic)
    p = 2e-9 - np.sqrt(1e-10 * 4e-10)
    assert var[20, 0] == pytest.approx(p)
    assert var[20, 1] == pytest.approx((4 * omega[0]) ** 2 * p)
    assert not var[:10].any()
    # the 2f line is read out (a phasor): not missing motion, however large
    assert sc.missing_motion_variance(ex, 4, gait[0], omega, periodic).sum() == 0
    # a 4f line no larger than the tracker's error beside it is not motion
    low = ex.copy()
    low[3] = 1.5e-10
    assert not sc.missing_motion_variance(low, 3, gait[0], omega, periodic).any()
    # across the body 5f is the on-axis harmonic above 3 phasors; its neighbour is 4f
    lat = np.array([0.0, 0.0, 0.0, 1e-10, 9e-10])
    var_lat = sc.missing_motion_variance(lat, 3, gait[1], omega, periodic)
    assert var_lat[20, 1] == pytest.approx((5 * omega[0]) ** 2 * 8e-10)
    assert sc.missing_motion_variance(lat, 3, gait[0], omega, periodic).sum() == 0


def _run(ripple4: float, missing: bool):
    syn = synthetic_trial(seed=4, duration=12.0, heading=HEADING, noise_m=1e-4,
                          vx_ripple4=ripple4, n_lost=0, gap=None)  # fmt: skip
    opts = EstimationOptions.from_dict({"harmonics": {"n_harm": 3, "compare_ca": False},
                                        "std": {"missing_motion": missing}})  # fmt: skip
    res = estimate_trial(syn.tracks, trial_id="surge4", options=opts)
    return syn, res


@pytest.fixture(scope="module")
def surge_runs():
    return {(r, m): _run(r, m) for r in (0.0, 0.002, 0.006) for m in (False, True)}


def test_a_missing_surge_raises_the_std_to_cover_it(surge_runs):
    """The states miss a 4f surge; with ``missing_motion`` their Vx std covers it (error
    over std rms much nearer 1 than without), a larger surge gives a larger std, and
    the states' values are the same with the option on and off."""
    z = {}
    for ripple in (0.002, 0.006):
        syn, off = surge_runs[(ripple, False)]
        _, on = surge_runs[(ripple, True)]
        t = syn.truth["t"].to_numpy()
        steady = t >= 3.0
        for c in ("x0", "y0", "vx", "vy", "f_tail"):
            np.testing.assert_array_equal(on.states[c].to_numpy(), off.states[c].to_numpy())
        err = (on.states["vx"] - syn.truth["vx"]).to_numpy()[steady]
        for key, res in (("off", off), ("on", on)):
            sd = res.states["vx_std"].to_numpy()[steady]
            z[ripple, key] = float(np.sqrt(np.mean((err / sd) ** 2)))
        assert np.all(on.states["vx_std"].to_numpy() >= off.states["vx_std"].to_numpy() - 1e-12)
        assert abs(z[ripple, "on"] - 1) < abs(z[ripple, "off"] - 1)
        ex = on.summary["position"]["std_calibration"]["locked_excess_m2"]
        assert np.argmax(ex[0]) == 3  # the 4f line along the body is what it measured
    # the small surge is below the Welch measure's threshold: the old std misses it
    assert z[0.002, "off"] > 3.0
    assert z[0.002, "on"] < 1.5
    small = surge_runs[(0.002, True)][1].states["vx_std"].median()
    large = surge_runs[(0.006, True)][1].states["vx_std"].median()
    assert large > 1.8 * small


def test_no_surge_no_change(surge_runs):
    """Without a surge (white measurement noise only) nothing is counted as missing
    motion: the stds are the option-off ones (a chance excess of the noise at 5f
    would have doubled the vy std)."""
    _, off = surge_runs[(0.0, False)]
    _, on = surge_runs[(0.0, True)]
    for c in ("vx_std", "vy_std", "x0_std", "y0_std"):
        np.testing.assert_allclose(on.states[c].to_numpy(), off.states[c].to_numpy(),
                                   rtol=1e-12)  # fmt: skip


def test_the_option_off_measures_nothing_phase_locked(surge_runs):
    """Off, no phase-locked line is measured (the summary's ``locked_excess_m2`` is 0)
    and only the Welch measure of :func:`line_powers` counts above the model, as before
    issue 21; on, the surge is measured where it is, along the body at 4f."""
    _, off = surge_runs[(0.006, False)]
    _, on = surge_runs[(0.006, True)]
    zero = [[0.0] * sc.LOCKED_MAX_HARMONIC] * 2
    assert off.summary["position"]["std_calibration"]["locked_excess_m2"] == zero
    ex = np.array(on.summary["position"]["std_calibration"]["locked_excess_m2"])
    amp = 0.006 / (2 * np.pi * 4 * 2.0)  # the surge's position amplitude, m
    assert ex[0, 3] == pytest.approx(amp**2 / 2, rel=0.4)
