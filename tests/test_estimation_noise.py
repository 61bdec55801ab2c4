"""Tests of the position filter's noise model: anisotropic measurement noise in the
body frame, the co-rotating likelihood kernel, and the coloured-noise-safe harmonic
test (pipeline.estimation.position_filter)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.estimation import estimate_trial, synthetic_trial
from pipeline.estimation import position_filter as pf
from pipeline.estimation import position_model as pm
from pipeline.estimation import position_noise as pn
from pipeline.estimation import std_calibration as sc
from pipeline.estimation.options import DEFAULTS

ALONG, LATERAL = 1.2e-3, 0.3e-3


@pytest.fixture(scope="module")
def body_noise_trial():
    # heading 0.3 rad: the body frame is not the world frame
    return synthetic_trial(seed=3, noise_body_m=(ALONG, LATERAL))


def test_anisotropic_noise_recovered(body_noise_trial):
    """Along / across the body 1.2 / 0.3 mm: both stds and the frame by ML."""
    res = estimate_trial(body_noise_trial.tracks, trial_id="aniso")
    noise = res.summary["position"]["noise"]
    assert noise["measurement_std_along_m"] == pytest.approx(ALONG, rel=0.15)
    assert noise["measurement_std_lateral_m"] == pytest.approx(LATERAL, rel=0.2)
    assert noise["frame_angle_rad"] == pytest.approx(0.3, abs=0.02)
    assert res.summary["position"]["nis"]["consistent"]
    err = res.states[["vx", "vy"]].to_numpy() - body_noise_trial.truth[["vx", "vy"]].to_numpy()
    assert np.sqrt(np.mean(err**2, axis=0)).max() < 0.003
    # the stds are rotated back to the world axes with the estimates
    z = err / res.states[["vx_std", "vy_std"]].to_numpy()
    ratio = np.sqrt(np.mean(z**2, axis=0))
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_heading_axis_is_axial():
    """A head/tail swap (theta + pi) does not move the body axis."""
    th = np.full(100, 0.4)
    th[::7] += np.pi
    assert pm.heading_axis(th, np.ones(100, bool)) == pytest.approx(0.4)
    assert pm.heading_axis(None, np.ones(100, bool)) == 0.0
    v = np.array([[0.3, -0.1]])
    np.testing.assert_allclose(pm.from_frame(pm.to_frame(v, 0.7), 0.7), v)


def test_kernel_equals_filterpy_anisotropic_growing_envelope(body_noise_trial):
    """The co-rotating kernel is the filterpy filter: anisotropic noise in a rotated
    frame, phasors turning with the tail phase and growing with a CPG start-up."""
    tr = body_noise_trial.tracks
    t = tr["t"].to_numpy()
    dt = np.concatenate([[0.0], np.diff(t)])
    z = tr[["x0", "y0"]].to_numpy()
    ok = (tr["quality"] == "ok").to_numpy()
    f = np.full(len(t), 2.0)
    gain = np.clip(t / 3.0, 0.05, 1.0)
    drive = pm.Drive.from_tail(t, f, 2 * np.pi * 2.0 * t, gain)
    assert (drive.scale != 1.0).any()
    angle = pm.heading_axis(tr["theta0"].to_numpy(), ok)
    noise = pn.fit_position_noise(z, ok, dt, drive, n_harm=3, frame_angle=angle)
    assert noise.measurement_std_along > 2 * noise.measurement_std_lateral
    est = pf.run_position_filter(z, ok, dt, noise, drive)
    assert noise.nll == pytest.approx(est.extra["nll_filterpy"], rel=1e-9)


def _ar1(rng: np.random.Generator, n: int, rho: float) -> np.ndarray:
    x = np.zeros(n)
    w = rng.standard_normal(n)
    for k in range(1, n):
        x[k] = rho * x[k - 1] + w[k]
    return x / x.std()


def test_line_statistic_not_fooled_by_coloured_innovations():
    """Innovations with twice the white level near 4f but no line: the white-noise
    Wald test finds a "harmonic" often, the side-band referred one at its 1 % level;
    a real line is still found."""
    rng = np.random.default_rng(0)
    fps, n, f = 30.0, 600, 3.0
    t = np.arange(n) / fps
    ang = 2 * np.pi * 4 * f * t  # 12 Hz, where AR(1) with rho = -0.6 has ~2x the level
    white_hits = side_hits = found = 0
    m = 300
    for _ in range(m):
        e = np.c_[_ar1(rng, n, -0.6), _ar1(rng, n, -0.6)]
        white_hits += pn.line_statistic(e, ang) > pn.HARMONIC_WALD_THRESHOLD
        side_hits += pn.line_statistic(e, ang, t, f) > pn.HARMONIC_F_THRESHOLD
        line = 0.35 * np.c_[np.cos(ang + 0.3), np.sin(ang - 0.2)]
        found += pn.line_statistic(e + line, ang, t, f) > pn.HARMONIC_F_THRESHOLD
    assert white_hits / m > 0.08
    assert side_hits / m < 0.03
    assert found / m > 0.9


def test_absent_third_harmonic_is_dropped(body_noise_trial):
    """The synthetic head has no 3f motion: the fitted 3f phasor is tested and dropped."""
    res = estimate_trial(body_noise_trial.tracks, trial_id="aniso")
    tests = res.position.extra["harmonic_tests"]
    assert [t["harmonic"] for t in tests] == [3]
    assert not tests[0]["added"]
    assert res.summary["position"]["model"] == "ca+harmonic(f,2f)"


# ---------------------------------------------------------------------------- start-up
def test_envelope_ramps_from_rest_only_at_a_start_up():
    """The CPG grows the beat from rest: the frames the envelope's windows cannot
    resolve ramp up from the floor when a start-up is seen (or the robot is hidden at
    the start), and stay at 1 for a beat already steady at the first frame."""
    from pipeline.estimation.tail_signal import START_RAMP_BEATS, envelope_gain

    fps, f = 30.0, 2.0
    t = np.arange(300) / fps
    rng = np.random.default_rng(5)
    beat = 0.1 * np.sin(2 * np.pi * f * t)
    noise = 1e-3 * rng.standard_normal(t.size)
    ok = np.ones(t.size, bool)
    start_up = envelope_gain(t, np.minimum(1.0, t / 0.3) * beat + noise, ok, f)
    assert start_up[0] == pytest.approx(0.02)
    assert np.all(np.diff(start_up[:4]) > 0)
    assert np.all(start_up[t > START_RAMP_BEATS / f + 0.3] > 0.9)
    steady = envelope_gain(t, beat + noise, ok, f)
    np.testing.assert_allclose(steady, 1.0)
    hidden = ok.copy()
    hidden[:20] = False  # robot hidden for the first 2/3 s: it starts from rest
    late = envelope_gain(t, beat + noise, hidden, f)
    assert late[0] == pytest.approx(0.02)
    assert np.all(late[t >= START_RAMP_BEATS / f] > 0.99)


def test_start_up_anchors_the_first_velocity_at_rest():
    """Observed from frame 0, a robot that starts from rest (the tail beat's envelope
    starts up): the rest prior holds the first frames' velocity near 0, where the
    diffuse prior extrapolates the first acceleration backwards."""
    rng = np.random.default_rng(6)
    fps = 30.0
    t = np.arange(240) / fps
    ramp = 2.0
    v = np.where(t < ramp, 0.3 * (t / ramp) ** 2 * (3 - 2 * t / ramp), 0.3)
    x = 1.0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) / fps)])
    z = np.c_[x, np.full_like(x, 2.0)] + rng.normal(0, 1e-3, (len(t), 2))
    ok = np.ones(len(t), bool)
    f = np.full(len(t), 2.0)
    phase = 2 * np.pi * 2.0 * t
    gain = np.clip(t / 0.5, 0.02, 1.0)
    rest = pf.estimate_positions(t, z, ok, f, phase=phase, gain=gain, n_harm=2)
    steady = pf.estimate_positions(t, z, ok, f, phase=phase, gain=np.ones(len(t)),
                                   n_harm=2)
    first = t < 0.25
    err_rest = np.sqrt(np.mean((rest.vel[first, 0] - v[first]) ** 2))
    err_steady = np.sqrt(np.mean((steady.vel[first, 0] - v[first]) ** 2))
    assert abs(rest.vel[0, 0]) < 0.005
    assert err_rest < 0.5 * err_steady, (err_rest, err_steady)


# ---------------------------------------------------------------------------- symmetric gait
def test_slow_path_deviation_ignores_the_yaw_of_the_gait():
    """The heading's yaw at the tail beat averages out; a slow turn does not."""
    fps, f = 30.0, 2.0
    t = np.arange(600) / fps
    ok = np.ones(t.size, bool)
    yaw = 0.3 + np.deg2rad(4.0) * np.sin(2 * np.pi * f * t)
    assert np.degrees(pm.slow_path_deviation(yaw, ok, t, f, 0.3)) < 0.2
    turning = yaw + np.deg2rad(10.0) * np.sin(2 * np.pi * 0.1 * t)
    angle = pm.heading_axis(turning, ok)
    assert np.degrees(pm.slow_path_deviation(turning, ok, t, f, angle)) > pf.SYMMETRY_MAX_PATH_DEG
    assert np.isinf(pm.slow_path_deviation(None, ok, t, f, 0.0))
    np.testing.assert_array_equal(pm.gait_axes(3, True), [[False, True, False],
                                                         [True, False, True]])
    assert pm.gait_axes(3, False).all()


def test_phase_locked_tracker_error_off_the_gait_axes_is_not_velocity(monkeypatch):
    """A tracker error locked to the tail phase at f along the body (0.3 mm; the head
    moves along the body at 2f only): the symmetric-gait read-out leaves it out of the
    velocity, reading every phasor as motion does not."""
    base = synthetic_trial(seed=7, noise_body_m=(0.6e-3, 0.3e-3), n_lost=0, gap=None)
    tr = base.tracks.copy()
    t = tr["t"].to_numpy()
    psi = 2 * np.pi * 2.0 * t
    th = base.truth["theta0"].to_numpy()
    e_along = 0.3e-3 * np.sin(psi + 0.4)
    tr["x0"] += e_along * np.cos(th)
    tr["y0"] += e_along * np.sin(th)
    truth = base.truth[["vx", "vy"]].to_numpy()

    def rmse(res):
        return np.sqrt(np.mean((res.states[["vx", "vy"]].to_numpy() - truth) ** 2, axis=0))

    sym = estimate_trial(tr, trial_id="sym")
    assert sym.position.extra["symmetric_gait"]
    monkeypatch.setattr(pf, "SYMMETRY_MAX_PATH_DEG", -1.0)
    every = estimate_trial(tr, trial_id="every")
    assert not every.position.extra["symmetric_gait"]
    assert rmse(sym).max() < 0.5 * rmse(every).max(), (rmse(sym), rmse(every))
    # same filter, same innovations: only the read-out differs
    np.testing.assert_allclose(sym.position.nis, every.position.nis, equal_nan=True)


def test_starts_at_rest_from_a_still_head():
    """A still head over the first ``rest_test_s`` means a start from rest; a swimming
    head (or too few measurements) does not; a hidden start does."""
    rng = np.random.default_rng(8)
    t = np.arange(60) / 30.0
    still = np.c_[1.0 + 0.5 * t**3, np.full_like(t, 2.0)] + rng.normal(0, 1e-3, (60, 2))
    ok = np.ones(60, bool)
    assert pm.starts_at_rest(t, still, ok)
    moving = still + np.c_[0.1 * t, 0.0 * t]  # 0.1 m/s from the first frame
    assert not pm.starts_at_rest(t, moving, ok)
    hidden = ok.copy()
    hidden[: DEFAULTS.priors.rest_min_gap] = False
    assert pm.starts_at_rest(t, moving, hidden)
    sparse = np.zeros(60, bool)
    sparse[[0, 5, 30]] = True
    assert not pm.starts_at_rest(t, still, sparse)


def _ar1_noise_trial(seed: int, rho: float, std: float = 1e-3):
    """A synthetic trial whose position noise is AR(1) with lag-1 correlation ``rho``
    (the tracker's error is correlated over frames), and its truth."""
    trial = synthetic_trial(seed=seed, noise_m=1e-5)
    rng = np.random.default_rng(seed)
    n = len(trial.tracks)
    e = np.zeros((n, 2))
    w = rng.normal(0.0, std * np.sqrt(1 - rho**2), (n, 2))
    for k in range(1, n):
        e[k] = rho * e[k - 1] + w[k]
    tracks = trial.tracks.copy()
    tracks["x0"] += e[:, 0]
    tracks["y0"] += e[:, 1]
    return tracks, trial.truth


def test_band_noise_levels_white_and_coloured():
    """White innovations: level ~1 in every band; AR(1)-coloured ones (rho 0.6, whose
    spectrum at 2 Hz and 30 fps is 2.2x its mean): above 1 at the harmonics."""
    rng = np.random.default_rng(0)
    n = 3000
    t = np.arange(n) / 30.0
    phase = 2 * np.pi * 2.0 * t
    white = rng.normal(size=(n, 2))
    lv = sc.band_noise_levels(white, phase, t, 2.0, 2)
    assert lv.shape == (2, 3)
    np.testing.assert_allclose(lv, 1.0, atol=0.3)
    col = np.zeros((n, 2))
    for k in range(1, n):
        col[k] = 0.6 * col[k - 1] + white[k] * np.sqrt(1 - 0.36)
    assert (sc.band_noise_levels(col, phase, t, 2.0, 2) > 1.3).all()
    # too few innovations: no calibration
    assert (sc.band_noise_levels(white[:50], phase[:50], t[:50], 2.0, 2) == 1.0).all()


def test_velocity_std_covers_ar1_coloured_noise():
    """AR(1) position noise (rho 0.8, 1 mm): the white-noise covariance alone gave
    err/std rms 1.46 / 2.52 (vx / vy) on this trial; scaled by the innovations' level
    in the harmonic bands 0.85 / 1.33."""
    tracks, truth = _ar1_noise_trial(seed=6, rho=0.8)
    res = estimate_trial(tracks, trial_id="ar1")
    err = res.states[["vx", "vy"]].to_numpy() - truth[["vx", "vy"]].to_numpy()
    assert np.sqrt(np.mean(err**2, axis=0)).max() < 0.005
    z = err / res.states[["vx_std", "vy_std"]].to_numpy()
    ratio = np.sqrt(np.mean(z**2, axis=0))
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio
    levels = res.summary["position"]["std_calibration"]["band_noise_levels"]
    assert np.max(levels) > 1.0


def test_line_powers_find_a_line_and_not_white_noise():
    """A 0.5 mm line at 3f across the body (mean square 1.25e-7 m^2) in 1 mm white noise:
    its power within 30 %; white noise alone: no line on either axis."""
    rng = np.random.default_rng(1)
    n = 600
    t = np.arange(n) / 30.0
    ok = np.ones(n, bool)
    noise = rng.normal(0.0, 1e-3, (n, 2))
    assert (sc.line_powers(noise, ok, t, 2.0) == 0.0).all()
    resid = noise.copy()
    resid[:, 1] += 5e-4 * np.sin(2 * np.pi * 3 * 2.0 * t + 0.4)
    p = sc.line_powers(resid, ok, t, 2.0)
    assert p[1, 2] == pytest.approx(1.25e-7, rel=0.3)
    assert p[0].max() == 0.0 and np.delete(p[1], 2).max() == 0.0


def test_line_power_grows_continuously_from_the_threshold():
    """A line's power does not jump from 0 to its full value where it crosses the
    significance threshold: over a sweep of amplitudes (1 mm white noise, one seed) it
    never exceeds 1.5x the true mean square, the first amplitude detected gets well
    under it, and a clear line gets it within 30 %."""
    rng = np.random.default_rng(7)
    n = 600
    t = np.arange(n) / 30.0
    ok = np.ones(n, bool)
    noise = rng.normal(0.0, 1e-3, (n, 2))
    first = None
    for amp in np.geomspace(2e-5, 6e-4, 40):
        resid = noise.copy()
        resid[:, 0] += amp * np.sin(2 * np.pi * 4 * 2.0 * t + 0.3)
        p = sc.line_powers(resid, ok, t, 2.0)[0, 3]
        true = amp**2 / 2
        assert p <= 1.5 * true
        if p > 0 and first is None:
            first = p / true
    assert first is not None and first < 0.5
    assert p == pytest.approx(true, rel=0.3)


def test_line_readout_variance_follows_the_gait_axes():
    """Along the body (even harmonics are motion) with phasors f, 2f, 3f: the 2f
    phasor gets the mean power of the off-axis lines f, 3f, 5f; the unmodelled 4f line
    its excess over that; nothing without the symmetric read-out."""
    omega = np.full(4, 2 * np.pi * 2.0)
    periodic = np.array([True, True, True, False])
    powers = np.array([1e-8, 0.0, 3e-8, 6e-8, 2e-8])
    motion = pm.gait_axes(3, True)
    var = sc.line_readout_variance(powers, 3, motion[0], omega, periodic)
    level = 2e-8
    w = omega[0]
    assert var[0, 0] == pytest.approx(level + (6e-8 - level))
    assert var[0, 1] == pytest.approx((2 * w) ** 2 * level + (4 * w) ** 2 * (6e-8 - level))
    assert (var[3] == 0.0).all()
    # across the body: odd harmonics are motion, 2f and 4f the tracker's level
    var_l = sc.line_readout_variance(powers, 3, motion[1], omega, periodic)
    level_l = (0.0 + 6e-8) / 2
    assert var_l[0, 1] == pytest.approx(
        (w**2 + (3 * w) ** 2) * level_l + (5 * w) ** 2 * max(2e-8 - level_l, 0.0))
    assert (sc.line_readout_variance(powers, 3, np.ones(3, bool), omega, periodic)
            == 0.0).all()


def test_offaxis_error_spectrum_reads_the_white_level_off_axis():
    """White residual of the model's own variance: level ~1 at the off-axis harmonics
    (along f, 3f, 5f; across 2f, 4f), NaN on the gait's axes; twice the variance:
    ~2; the power within ABSORBED_BAND_HZ is the white density times the band."""
    rng = np.random.default_rng(2)
    n, dt, r = 3000, 1 / 30.0, 1e-6
    t = np.arange(n) * dt
    ok = np.ones(n, bool)
    resid = rng.normal(0.0, np.sqrt(r), (n, 2))
    level, power = sc.offaxis_error_spectrum(resid, ok, t, 2.0, np.array([r, r]))
    off = ~pm.gait_axes(sc.LOCKED_MAX_HARMONIC, True)
    off[:, 4] &= 5 * 2.0 + sc.ABSORBED_BAND_HZ <= 15.0
    assert np.isnan(level[~off]).all()
    np.testing.assert_allclose(level[off], 1.0, atol=0.35)
    np.testing.assert_allclose(power[off], 2 * r * dt * 2 * sc.ABSORBED_BAND_HZ, rtol=0.35)
    level2, _ = sc.offaxis_error_spectrum(resid * np.sqrt(2), ok, t, 2.0, np.array([r, r]))
    np.testing.assert_allclose(level2[off], 2.0, atol=0.7)


def test_absorbed_error_variance_grows_with_the_level_and_is_capped():
    """The on-axis 2f phasor along the body: the neighbours' level 4 over a band level
    1 adds 3x its block of J P J^T; a level of 1000 is capped by the neighbours' error
    power; below the band level nothing; nothing at the start-up frames."""
    n, d = 5, pm.axis_dim(3)
    omega = np.full(n, 2 * np.pi * 2.0)
    J = np.stack([np.stack(pm.readout_rows(w, 3)) for w in omega])
    P = np.broadcast_to(np.eye(d) * 1e-10, (n, d, d)).copy()
    motion = pm.gait_axes(3, True)[0]  # along: 2f only
    periodic = np.array([True] * 4 + [False])
    levels = np.ones(4)
    nan = np.nan
    power = np.array([1e-9, nan, 1e-9, nan, nan])
    var = sc.absorbed_error_variance(J, P, levels, np.array([4.0, nan, 4.0, nan, nan]),
                                     power, motion, omega, periodic)
    w2 = (2 * omega[0]) ** 2
    assert var[0, 1] == pytest.approx(3 * w2 * 1e-10)  # velocity reads s only
    assert (var[4] == 0).all()
    big = sc.absorbed_error_variance(J, P, levels, np.array([1e3, nan, 1e3, nan, nan]),
                                     power, motion, omega, periodic)
    assert big[0, 1] == pytest.approx(w2 * 1e-9)
    low = sc.absorbed_error_variance(J, P, np.full(4, 5.0),
                                     np.array([4.0, nan, 4.0, nan, nan]), power, motion,
                                     omega, periodic)
    assert (low == 0).all()
