"""The head's phasors when the fin tips do not pin the tail-beat phase.

Unseen tank seed 5, JN4_w20_xi10: a flagged stretch of 1.9 s near the start and fin tips
that are wrong by 8 cm (and missing for 3 s after the stretch) gave the tail-beat filter
a phase that diffuses by 1.7 rad per beat.  Phasors turned by that phase could not follow
the head, the noise fit made the constant-acceleration part follow every frame
(q_jerk 4.8 m^2/s^5), and Vx was 9.5 mm/s off after the first 3 s
(docs/decisions/estimation-tail-phase.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.estimation import estimate_trial, synthetic_trial
from pipeline.estimation.options import EstimationOptions
from pipeline.estimation.position_filter import sway_frequency_scale
from pipeline.estimation.position_model import Drive, heading_axis
from pipeline.estimation.position_noise import fit_position_noise

F_TRUE = 1.56


def _trial(tip_noise_m: float, seed: int = 0):
    """A 20-s trial with 56 flagged frames from 1.3 s, its fin tips noisy by
    ``tip_noise_m``, missing from 3.2 to 6.3 s and in 40 % of the other frames."""
    trial = synthetic_trial(duration=20.0, seed=seed, noise_body_m=(4.5e-4, 1.5e-4),
                            speed=0.15, f_tail=F_TRUE, vy_amp=0.09, gap=(39, 56), n_lost=0)
    tk = trial.tracks.copy()
    rng = np.random.default_rng(seed + 100)
    ok = tk["quality"].eq("ok").to_numpy()
    for c in ("xt", "yt"):
        tk.loc[ok, c] += rng.normal(0.0, tip_noise_m, ok.sum())
    i = np.arange(len(tk))
    drop = ((i >= 95) & (i < 190)) | (rng.random(len(tk)) < 0.4)
    tk.loc[drop, ["xt", "yt"]] = np.nan
    return tk, trial.truth


@pytest.fixture(scope="module")
def bad_tips():
    tk, truth = _trial(0.15)
    return estimate_trial(tk, commanded_frequency=F_TRUE), truth


def _after(res, truth, t0: float = 3.5):
    st = res.states
    steady = st["t"].to_numpy() >= t0
    out = {}
    for s in ("vx", "vy"):
        e = (st[s] - truth[s]).to_numpy()[steady]
        z = e / st[f"{s}_std"].to_numpy()[steady]
        out[s] = (float(np.sqrt(np.mean(e**2))), float(np.sqrt(np.mean(z**2))),
                  float(np.mean(np.abs(z) <= 2)))
    return out


def test_a_phase_the_tips_do_not_pin_is_flagged_and_refitted_from_the_head(bad_tips):
    res, _ = bad_tips
    assert res.tail.phase_diffusion_per_beat > 0.5
    assert "tail_phase_not_locked" in res.summary["flags"]
    assert "do not pin the tail-beat phase" in res.summary["tail_beat"]["warning"]
    f_tail = float(np.median(res.tail.f))
    f_head = f_tail * res.position.extra["sway_frequency_scale"]
    assert abs(f_tail - F_TRUE) > 0.02  # the tips' frequency is off ...
    assert abs(f_head - F_TRUE) < 0.005  # ... the head's sway is not


def test_states_after_a_flagged_stretch_are_right_within_their_std(bad_tips):
    res, truth = bad_tips
    after = _after(res, truth)
    for s in ("vx", "vy"):
        rmse, z_rms, cover = after[s]
        assert rmse < 0.003, (s, rmse)
        assert z_rms < 1.3, (s, z_rms)
        assert cover > 0.9, (s, cover)
    # inside the stretch the states are predictions, marked lost, with a std to match
    gap = res.states.iloc[39:95]
    assert gap["lost"].all()
    for s in ("vx", "vy"):
        z = ((gap[s] - truth[s].iloc[39:95]) / gap[f"{s}_std"]).to_numpy()
        assert np.sqrt(np.mean(z**2)) < 1.5, s


def test_good_tips_keep_the_tail_frequency():
    tk, truth = _trial(0.002, seed=1)
    res = estimate_trial(tk, commanded_frequency=F_TRUE)
    assert res.tail.phase_diffusion_per_beat < 0.5
    assert "tail_phase_not_locked" not in res.summary["flags"]
    assert "do not pin" not in res.summary["tail_beat"].get("warning", "")
    assert res.position.extra["sway_frequency_scale"] == 1.0
    for s in ("vx", "vy"):
        assert _after(res, truth)[s][0] < 0.004


def test_an_unlocked_tail_leaves_its_envelope_out(bad_tips, monkeypatch):
    import pipeline.estimation.core as core

    res, _ = bad_tips
    seen = {}
    real = core.estimate_positions

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(core, "estimate_positions", spy)
    tk, _ = _trial(0.15)
    estimate_trial(tk, commanded_frequency=F_TRUE)
    assert seen["gain"] is None and seen["phase"] is None
    assert seen["fit_frequency_hz"] > 0
    assert res.tail.gain is not None  # the tail filter itself still uses it


def test_locking_to_the_tail_phase_is_an_option(bad_tips):
    tk, truth = _trial(0.15)
    opts = EstimationOptions.model_validate({"harmonics": {"lock_to_tail_phase": True,
                                                           "unlocked_phase_rad": 100.0}})
    locked = estimate_trial(tk, commanded_frequency=F_TRUE, options=opts)
    res, _ = bad_tips
    # turned by the diffusing phase, the phasors leave the sway to the CA part
    assert locked.position.noise.q_jerk > 10 * res.position.noise.q_jerk
    assert _after(locked, truth, 0.0)["vy"][0] > 2 * _after(res, truth, 0.0)["vy"][0]


def test_sway_frequency_scale_finds_the_head_frequency():
    trial = synthetic_trial(duration=16.0, seed=2, f_tail=F_TRUE, speed=0.15,
                            noise_body_m=(4.5e-4, 1.5e-4), vy_amp=0.09)
    tk = trial.tracks
    t = tk["t"].to_numpy()
    z = tk[["x0", "y0"]].to_numpy()
    ok = np.isfinite(z).all(axis=1)
    dt = np.r_[0.0, np.diff(t)]
    f_wrong = np.full(len(t), F_TRUE - 0.04)
    drive = Drive.from_tail(t, f_wrong)
    angle = heading_axis(tk["theta0"].to_numpy(), ok)
    noise = fit_position_noise(z, ok, dt, drive, n_harm=2, frame_angle=angle)
    k = sway_frequency_scale(t, z, ok, dt, f_wrong, None, noise, 0.1)
    assert abs((F_TRUE - 0.04) * k - F_TRUE) < 0.003
