"""Gap candidates without simulations: the turn model of the wave, the catch-all's
penalty choice, the verdict's consistency statistic, the measured heading."""

from __future__ import annotations

import numpy as np
import pandas as pd

from pipeline.gap.core import SIGNALS
from pipeline.identification.experiment import Experiment

DT = 1 / 30.0
F_TAIL = 1.9


def _experiment(tid: str, n: int = 300, heading: np.ndarray | None = None,
                joint: str = "JN1") -> Experiment:
    t = np.arange(n) * DT
    z = np.zeros(n)
    return Experiment(trial_id=tid, joint=joint, ks_gmm_per_deg=100.0, xi_deg=40.0,
                      tail_beat_frequency=F_TAIL, t=t,
                      outputs={"vx": z.copy(), "vy": z.copy(), "x0": 1.0 + 0.2 * t,
                               "y0": np.full(n, 2.0), "v": z.copy()},
                      stds={s: np.full(n, 0.004) for s in ("vx", "vy", "x0", "y0", "v")},
                      initial_pose=(1.0, 2.0, 0.0), heading=heading)


class _Null:
    """A fitted null's attributes, as the wave and catch-all candidates read them."""

    def __init__(self, exps, sims, fitted):
        self.trial_ids_ = list(fitted)
        self.predictions_ = sims
        self.insample_residuals_ = {e.trial_id: {s: e.outputs[s] - sims[e.trial_id][s]
                                                 for s in SIGNALS} for e in exps}
        self.heldout_residuals_ = {k: {s: v.copy() for s, v in r.items()}
                                   for k, r in self.insample_residuals_.items()}
        self.n_params_ = 8
        self.coefficients_ = {}

    def predict(self, e):
        return dict(self.predictions_[e.trial_id])


def _turning_folder(rng, *, turn: bool, drift: float = 0.0, k: int = 6):
    """Trials whose measured velocity is the model's rotated by a slow random turn (turn)
    or shifted sideways by a current (drift, no turn), plus white noise."""
    exps, sims = [], {}
    for j in range(k):
        n = 300
        t = np.arange(n) * DT
        ph = 2 * np.pi * F_TAIL * t
        yaw = np.deg2rad(6.0) * np.sin(ph)  # the head yaws at f in model and robot alike
        vx_m = 0.25 * (1 - np.exp(-t / 1.5)) + 0.02 * np.cos(2 * ph)
        vy_m = 0.06 * np.cos(ph)
        psi = 0.0
        if turn:  # slow wander: a few tenths of a rad over the trial
            c = rng.normal(0, 0.08, 3)
            psi = c[0] * t / t[-1] + c[1] * np.sin(2 * np.pi * 0.2 * t + c[2])
        e = _experiment(f"JN{1 + j % 3}_w{20 + 2 * j}_xi40", n, heading=yaw + psi)
        vx = np.cos(psi) * vx_m - np.sin(psi) * vy_m
        vy = np.sin(psi) * vx_m + np.cos(psi) * vy_m + drift
        e.outputs["vx"] = vx + rng.normal(0, 0.004, n)
        e.outputs["vy"] = vy + rng.normal(0, 0.004, n)
        sims[e.trial_id] = {"vx": vx_m, "vy": vy_m, "theta0": yaw,
                            "x0": e.outputs["x0"], "y0": e.outputs["y0"]}
        exps.append(e)
    return exps, sims


def _sse(cand, exps):
    return sum(float(np.nansum(cand.heldout_residuals_[e.trial_id][s] ** 2))
               for e in exps for s in SIGNALS)


def test_catchall_feature_names_match_the_columns():
    from pipeline.gap.catchall import CATCHALL_FEATURE_NAMES, catchall_features

    exps, sims = _turning_folder(np.random.default_rng(5), turn=True, k=1)
    X = catchall_features(exps[0], sims[exps[0].trial_id])
    assert X.shape == (exps[0].t.size, len(CATCHALL_FEATURE_NAMES))
    assert len(set(CATCHALL_FEATURE_NAMES)) == len(CATCHALL_FEATURE_NAMES)


def test_heading_deviation_removes_the_tail_beat_yaw_and_keeps_the_turn():
    from pipeline.gap.wave import heading_deviation

    n = 300
    t = np.arange(n) * DT
    yaw = np.deg2rad(6.0) * np.sin(2 * np.pi * F_TAIL * t)
    e = _experiment("JN1_w24_xi40", n, heading=yaw + 0.1 * t + 2 * np.pi)  # unwrapped +2pi
    d = heading_deviation(e, {"theta0": yaw})
    # the 2 pi offset is folded away, the ramp kept (the centred cycle average of a
    # ramp is the ramp), nothing of the yaw left
    inner = slice(20, n - 20)
    assert np.max(np.abs(d[inner] - 0.1 * t[inner])) < 1e-3
    e2 = _experiment("JN1_w24_xi40", n, heading=yaw + np.deg2rad(2.0) * np.sin(
        2 * np.pi * F_TAIL * t + 0.3))  # a model error at f only: no turn
    d2 = heading_deviation(e2, {"theta0": yaw})
    assert np.max(np.abs(d2[inner])) < np.deg2rad(0.3)
    assert heading_deviation(_experiment("x", n), {"theta0": yaw}) is None


def test_wave_candidate_explains_a_measured_turn_with_unit_gain():
    from pipeline.gap.wave import WaveCandidate

    exps, sims = _turning_folder(np.random.default_rng(0), turn=True)
    null = _Null(exps, sims, [e.trial_id for e in exps[:4]])
    w = WaveCandidate(null).fit(exps)
    assert abs(w.gain_ - 1.0) < 0.1
    # held out (trials 5, 6 never seen; 1-4 left out in turn): most of the gap closed
    assert _sse(w, exps) < 0.5 * _sse(null, exps)
    assert w.n_params_ == null.n_params_ + 1
    wg = WaveCandidate(null, fit_gain=True).fit(exps)
    assert abs(wg.gain_ - 1.0) < 0.1 and wg.n_params_ == null.n_params_ + 2


def test_wave_candidate_cannot_take_a_current_that_does_not_turn_the_robot():
    from pipeline.gap.wave import WaveCandidate

    exps, sims = _turning_folder(np.random.default_rng(1), turn=False, drift=0.01)
    null = _Null(exps, sims, [e.trial_id for e in exps[:4]])
    w = WaveCandidate(null).fit(exps)
    # the sideways drift stays in the residual: the heading says the robot did not turn
    assert _sse(w, exps) > 0.97 * _sse(null, exps)


def test_wave_candidate_without_heading_changes_nothing():
    from pipeline.gap.wave import WaveCandidate

    exps, sims = _turning_folder(np.random.default_rng(2), turn=True)
    for e in exps:
        e.heading = None
    null = _Null(exps, sims, [e.trial_id for e in exps[:4]])
    w = WaveCandidate(null).fit(exps)
    assert _sse(w, exps) == _sse(null, exps)


def test_catch_all_selects_nothing_from_pure_noise():
    from pipeline.gap.catchall import CatchAllCandidate

    exps, sims = _turning_folder(np.random.default_rng(3), turn=False)
    null = _Null(exps, sims, [e.trial_id for e in exps[:4]])
    ca = CatchAllCandidate(null).fit(exps)
    assert set(ca.features_) == set(SIGNALS)
    assert sum(len(v) for v in ca.features_.values()) <= 2, ca.features_
    # nothing but white noise left: held out, the flexible model may not beat the null
    # by more than the noise of its own estimate (a few %)
    assert _sse(ca, exps) > 0.97 * _sse(null, exps)


def test_catch_all_finds_a_turn_it_is_not_told_about():
    from pipeline.gap.catchall import CatchAllCandidate

    exps, sims = _turning_folder(np.random.default_rng(4), turn=True)
    null = _Null(exps, sims, [e.trial_id for e in exps[:4]])
    ca = CatchAllCandidate(null).fit(exps)
    assert _sse(ca, exps) < 0.6 * _sse(null, exps)
    assert any(f.startswith("turn_") for f in ca.features_["vy"]), ca.features_


def test_consistency_is_scale_free_over_trials():
    """A candidate removing 60 % of the MSE on every trial is consistent, even when one
    trial's gap is 30x the others' (raw MSE differences gave t < 2 there)."""
    from pipeline.gap.diagnose import verdict_rule

    n = np.full(8, 300.0)
    m_null = np.array([30.0, 1.5, 1.2, 1.4, 1.3, 1.6, 1.2, 1.5]) * 1e-4
    rng = np.random.default_rng(0)
    m_c = m_null * 0.4 * np.exp(rng.normal(0, 0.05, 8))
    st = {"null": {"sse_vx": m_null * n, "sse_vy": m_null * n, "n_vx": n, "n_vy": n},
          "servo_lag": {"sse_vx": m_c * n, "sse_vy": m_c * n, "n_vx": n, "n_vy": n}}
    v, info = verdict_rule(["null", "servo_lag"], st, {"servo_lag": -5.0}, 0.006)
    assert info["servo_lag"]["t"] > 10 and v == "servo_lag"
    # helping one trial and hurting the others is not consistent
    m_bad = m_null * np.r_[0.05, np.full(7, 1.1)]
    st["servo_lag"] = {"sse_vx": m_bad * n, "sse_vy": m_bad * n, "n_vx": n, "n_vy": n}
    v, info = verdict_rule(["null", "servo_lag"], st, {"servo_lag": -5.0}, 0.006)
    # not named; the null, 3.7 floors off, is a gap nothing closes: unknown
    assert info["servo_lag"]["t"] < 2 and not info["servo_lag"]["passes"] and v == "unknown"


def test_measured_heading_from_states_is_unwrapped_and_gap_filled():
    from pipeline.identification.experiment import _measured_heading

    t = np.arange(100) * DT
    th = np.angle(np.exp(1j * (3.0 + 0.5 * t)))  # crosses +-pi: wrapped
    th[40:45] = np.nan  # lost frames
    h = _measured_heading(pd.DataFrame({"theta0": th}), t)
    assert np.allclose(h, 3.0 + 0.5 * t, atol=1e-9)
    assert _measured_heading(pd.DataFrame({"vx": t}), t) is None


def test_trial_with_a_failed_track_is_left_out_of_the_diagnosis():
    from pipeline.gap.metrics import unreliable_trials

    exps = [_experiment(f"JN1_w{20 + 2 * k}_xi40") for k in range(5)]
    exps[2].stds = {s: np.full(300, 0.05) for s in ("vx", "vy", "x0", "y0", "v")}
    bad = unreliable_trials(exps)
    assert list(bad) == [exps[2].trial_id] and "tracks" in bad[exps[2].trial_id]
    assert unreliable_trials(exps[:2]) == {}  # too few trials to call one an outlier


def test_forward_selection_refuses_a_feature_that_helps_one_trial_only():
    from pipeline.gap.catchall import forward_select

    rng = np.random.default_rng(7)
    n, K = 300, 4
    Xs, ys = [], []
    for k in range(K):
        X = rng.normal(size=(n, 3))
        y = rng.normal(0, 1.0, n)
        if k == 0:  # column 0 carries a signal in one trial only
            y = y + 3.0 * X[:, 0]
        Xs.append(X)
        ys.append(y)
    assert forward_select(Xs, ys, ys) == []
    # the same signal in every trial is chosen
    ys2 = [y + 3.0 * X[:, 1] for X, y in zip(Xs, ys, strict=True)]
    assert forward_select(Xs, ys2, ys2)[0] == 1


def test_unknown_from_per_trial_harmonics_alone_needs_half_the_gap():
    from pipeline.gap.diagnose import verdict_rule
    from pipeline.gap.options import VerdictOptions

    min_gap = VerdictOptions().unknown_harmonic_only_min_gap

    n = np.full(8, 300.0)
    m_null = np.full(8, 3.4e-3**2)
    floor = 2.6e-3
    # catch-all closes ~0.39 of the apparent gap, every trial alike
    m_ca = np.full(8, 3.06e-3**2) * np.exp(np.random.default_rng(1).normal(0, 0.01, 8))
    st = {"null": {"sse_vx": m_null * n, "sse_vy": m_null * n, "n_vx": n, "n_vy": n},
          "catch_all": {"sse_vx": m_ca * n, "sse_vy": m_ca * n, "n_vx": n, "n_vy": n}}
    v, info = verdict_rule(["null", "catch_all"], st, {}, floor)
    assert v == "unknown" and info["catch_all"]["gap_closed"] < min_gap
    v, _ = verdict_rule(["null", "catch_all"], st, {}, floor, catch_all_harmonic_only=True)
    assert v == "none"


def test_a_gap_no_candidate_closes_is_unknown_not_none():
    """A refit null that misses by twice the floor is a gap even when no candidate helps
    (a model-form difference none of them describes); below that factor it stays none."""
    from pipeline.gap.diagnose import verdict_rule
    from pipeline.gap.options import VerdictOptions

    factor = VerdictOptions().unexplained_gap_factor
    n = np.full(8, 300.0)
    floor = 3.0e-3
    rng = np.random.default_rng(2)

    def folder(r_null):
        m_null = np.full(8, r_null**2)
        # the candidate changes nothing beyond noise
        m_c = m_null * np.exp(rng.normal(0, 0.01, 8))
        return {"null": {"sse_vx": m_null * n, "sse_vy": m_null * n, "n_vx": n, "n_vy": n},
                "servo_lag": {"sse_vx": m_c * n, "sse_vy": m_c * n, "n_vx": n, "n_vy": n},
                "catch_all": {"sse_vx": m_c * n, "sse_vy": m_c * n, "n_vx": n, "n_vy": n}}

    v, info = verdict_rule(["null", "servo_lag", "catch_all"], folder(1.1 * factor * floor),
                           {"servo_lag": 1.0}, floor)
    assert v == "unknown" and not any(c["passes"] for c in info.values())
    v, _ = verdict_rule(["null", "servo_lag", "catch_all"], folder(0.8 * factor * floor),
                        {"servo_lag": 1.0}, floor)
    assert v == "none"
    off = VerdictOptions(unexplained_gap_factor=100.0)
    v, _ = verdict_rule(["null", "servo_lag", "catch_all"], folder(1.1 * factor * floor),
                        {"servo_lag": 1.0}, floor, options=off)
    assert v == "none"


def test_going_below_the_noise_floor_is_no_evidence_for_the_catch_all():
    """The camera-distortion case of the video route: the named effect closes 0.76 of the
    gap, the catch-all 1.06 (here 1.1) -- the part above 1 below the noise floor, the
    measurement's own error.  The rule counts G at most ``gap_closed_cap`` (1), so the
    margin is 0.24 and the named effect is the verdict; uncapped it is 'unknown'."""
    from pipeline.gap.diagnose import verdict_rule
    from pipeline.gap.options import VerdictOptions

    n = np.full(8, 300.0)
    floor, r_null = 2.48e-3, 3.77e-3
    rng = np.random.default_rng(3)

    def cand(g):
        r = r_null - g * (r_null - floor)
        m = np.full(8, r**2) * np.exp(rng.normal(0, 0.002, 8))
        return {"sse_vx": m * n, "sse_vy": m * n, "n_vx": n, "n_vy": n}

    st = {"null": cand(0.0), "camera_distortion": cand(0.76), "catch_all": cand(1.1)}
    names = ["null", "camera_distortion", "catch_all"]
    v, info = verdict_rule(names, st, {"camera_distortion": -50.0}, floor)
    assert v == "camera_distortion"
    assert info["catch_all"]["gap_closed"] == VerdictOptions().gap_closed_cap
    assert info["catch_all"]["gap_closed_uncapped"] > 1.0
    v, _ = verdict_rule(names, st, {"camera_distortion": -50.0}, floor,
                        options=VerdictOptions(gap_closed_cap=10.0))
    assert v == "unknown"


def test_catch_all_per_trial_slow_terms_decide_what_is_fitted_trial_by_trial():
    """``catch_all.per_trial_slow``: "quadratic" fits each trial's offset and trend,
    "constant" its offset only, "none" neither; the per-trial harmonics are fitted in
    every case."""
    from pipeline.gap.catchall import CatchAllCandidate, harmonic_basis
    from pipeline.gap.options import GapOptions

    rng = np.random.default_rng(4)
    exps, sims = [], {}
    for j in range(6):
        e = _experiment(f"JN{1 + j % 3}_w{20 + 2 * j}_xi40")
        t = e.t
        ph = 2 * np.pi * F_TAIL * t
        sims[e.trial_id] = {s: np.zeros_like(t) for s in ("vx", "vy", "v")}
        # Vx: a random per-trial offset; Vy: a random per-trial trend and a gait-locked line
        e.outputs["vx"] = rng.normal(0, 0.01) + rng.normal(0, 0.002, t.size)
        e.outputs["vy"] = (rng.normal(0, 0.02) * (t / t[-1] - 0.5) + 0.01 * np.cos(2 * ph)
                           + rng.normal(0, 0.002, t.size))
        exps.append(e)
    sim0 = sims[exps[0].trial_id]
    assert [harmonic_basis(exps[0], sim0, slow=k).shape[1]
            for k in ("quadratic", "constant", "none")] == [15, 13, 12]
    null = _Null(exps, sims, [e.trial_id for e in exps])

    def heldout_rms(slow, s):
        opts = GapOptions.from_dict({"catch_all": {"per_trial_slow": slow}})
        ca = CatchAllCandidate(null, options=opts).fit(exps)
        return float(np.sqrt(np.mean(np.concatenate(
            [ca.heldout_residuals_[e.trial_id][s] for e in exps]) ** 2)))

    assert heldout_rms("quadratic", "vx") < 0.004  # offsets fitted per trial: noise is left
    assert heldout_rms("constant", "vx") < 0.004
    assert heldout_rms("none", "vx") > 0.006  # offsets differ by trial: no term takes them
    assert heldout_rms("quadratic", "vy") < 0.004  # trend and line fitted
    assert heldout_rms("constant", "vy") > heldout_rms("quadratic", "vy") + 0.001
    assert heldout_rms("none", "vy") < heldout_rms("none", "vx")  # the line is still fitted
