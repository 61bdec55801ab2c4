"""Whole-body pose fit (pipeline.vision.body_fit): the chain recovers the pose of the
virtual tank's outline, censored pixels carry no information, a rigid build keeps
phi3 = 0, and through rendered video the tracks' joint angles follow the truth."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.camera import PinholeCamera
from pipeline.estimation.joints import joint_motion
from pipeline.model.params import BodyParams
from pipeline.robot import link_outlines
from pipeline.synth.fish_shape import fish_outline
from pipeline.synth.render import Renderer, frame_times, subframe_poses
from pipeline.synth.video import write_video
from pipeline.vision import track_video
from pipeline.vision.body_fit import (
    BodyFitter,
    BodyModel,
    fit_body,
    fit_coarse_to_fine,
)
from pipeline.vision.template import FitPixels

MPP = 0.008  # metres per work pixel (a 1280 px wide view of the tank, binned 2x2)
GEO = BodyParams().arrays()


def _model(*, rigid: bool = False) -> BodyModel:
    return BodyModel.from_outlines(link_outlines(),
                                   GEO["length"], GEO["lc"][0], ramp_m=1.3 * MPP,
                                   rigid=rigid, joint_zone_m=0.01)  # fmt: skip


def _coverage(pose: np.ndarray, *, ss: int = 8, blur_px: float = 0.5) -> FitPixels:
    """Pixel coverage of the virtual tank's outline at ``pose`` (supersampled, blurred)."""
    out = fish_outline(*pose[:6])
    x0, y0 = pose[0] - 0.6, pose[1] - 0.6
    n = int(1.2 / MPP)
    img = np.zeros((n * ss, n * ss), np.uint8)
    for k in ("body", "fin"):
        pts = ((out[k] - [x0, y0]) / MPP * ss * 16).astype(np.int32)
        cv2.fillPoly(img, [pts.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=4)
    cov = cv2.resize(img.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    cov = cv2.GaussianBlur(cov, (0, 0), blur_px)
    jj, ii = np.meshgrid(np.arange(n), np.arange(n))
    X = (x0 + (jj + 0.5 - 0.5 / ss) * MPP).ravel().astype(np.float32)
    Y = (y0 + (ii + 0.5 - 0.5 / ss) * MPP).ravel().astype(np.float32)
    return FitPixels(x=X, y=Y, w=np.ones(X.size, np.float32),
                     soft=cov.ravel().astype(np.float32), valid=np.ones(X.size, bool))


def _poses(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.array([1.0 + rng.uniform(0, MPP), 1.0 + rng.uniform(0, MPP),
                      rng.uniform(-3, 3), *rng.uniform(-0.45, 0.45, 3), 1.0])
            for _ in range(n)]  # fmt: skip


def test_chain_recovers_the_rendered_outlines_pose():
    """From a start 6 deg off in every joint, the fit lands within a degree or two."""
    model = _model()
    err = []
    for truth in _poses(12):
        start = truth + np.r_[0.002, -0.002, 0.02, np.radians([6.0, -6.0, 6.0]), 0.0]
        f = fit_body(_coverage(truth), model, start)
        err.append(np.r_[1000 * (f.pose[:2] - truth[:2]), np.degrees(f.pose[2:6] - truth[2:6])])
    rms = np.sqrt(np.mean(np.square(err), axis=0))
    assert rms[:2].max() < 0.5  # head-link CM, mm
    assert rms[2] < 0.3  # heading, deg
    assert rms[3] < 1.0 and rms[4] < 2.5 and rms[5] < 2.0  # phi1..3, deg


def test_censored_glare_pixels_do_not_move_the_fit():
    """A glint over the tail reads as fish where there is floor: marked not valid, the fit
    ignores it; read as measured, it drags the tail (the test can fail)."""
    model = _model()
    truth = np.array([1.0, 1.0, 0.3, 0.3, 0.35, -0.2, 1.0])
    px = _coverage(truth)
    start = truth + np.r_[0.0, 0.0, 0.0, np.radians([4.0, 4.0, -4.0]), 0.0]
    clean = fit_coarse_to_fine(px, model, start)
    # a 5 cm glint touching the fin's side: coverage 1 over the floor
    out = fish_outline(*truth[:6])
    th3 = truth[2:6].sum()
    side = np.array([-math.sin(th3), math.cos(th3)])
    j3 = out["joints"][2]
    centre = j3 - 0.06 * np.array([math.cos(th3), math.sin(th3)]) + 0.045 * side
    spot = np.hypot(px.x - centre[0], px.y - centre[1]) < 0.025
    soft = px.soft.copy()
    soft[spot] = 1.0
    censored = FitPixels(x=px.x, y=px.y, w=px.w, soft=soft, valid=~spot)
    trusted = FitPixels(x=px.x, y=px.y, w=px.w, soft=soft, valid=np.ones_like(spot))
    f_cens = fit_coarse_to_fine(censored, model, start)
    f_trust = fit_coarse_to_fine(trusted, model, start)
    moved_cens = np.degrees(np.abs(f_cens.pose[3:6] - clean.pose[3:6])).max()
    moved_trust = np.degrees(np.abs(f_trust.pose[3:6] - clean.pose[3:6])).max()
    assert moved_trust > 0.8, moved_trust
    assert moved_cens < 0.2 * moved_trust, (moved_cens, moved_trust)


def test_rigid_build_keeps_phi3_zero():
    model = _model(rigid=True)
    truth = np.array([1.0, 1.0, -1.0, 0.25, -0.3, 0.0, 1.0])
    f = fit_body(_coverage(truth), model, truth + np.r_[0, 0, 0, 0.05, 0.05, 0.3, 0])
    assert f.pose[5] == 0.0
    assert abs(math.degrees(f.pose[3] - truth[3])) < 1.5


def test_prediction_continues_the_seen_combinations():
    """The warm start continues phi1 and phi2 + phi3 and holds phi2 - phi3; a rigid
    build has no split to hold (its phi2 continues, phi3 stays 0)."""
    for rigid in (False, True):
        prev = np.array([1.0, 1.0, 0.0, 0.10, 0.20, 0.00, 1.0])
        last = np.array([1.0, 1.0, 0.0, 0.14, 0.26, 0.0 if rigid else 0.04, 1.0])
        fitter = BodyFitter(_model(rigid=rigid))
        fitter._hist = [(10, prev.copy()), (11, last.copy())]
        a = fitter.predicted_angles(12)
        assert fitter.predicted_angles(20) is None  # too far from the last fit
        assert a[0] == pytest.approx(0.14 + 0.8 * 0.04)
        rate = (last[4] + last[5]) - (prev[4] + prev[5])
        assert a[1] + a[2] == pytest.approx(last[4] + last[5] + 0.8 * rate)
        if rigid:
            assert a[2] == 0.0
        else:
            assert a[1] - a[2] == pytest.approx(last[4] - last[5])


# ------------------------------------------------------------------ through rendered video
W, H, FPS = 640, 512, 30.0


@pytest.fixture(scope="module")
def swim_clip(tmp_path_factory):
    """A 5 s rendered swim whose joints follow a CPG-like gait (xi = 40 deg)."""
    t = np.arange(0.0, 5.1, 1.0 / 240.0)
    w = 2 * np.pi * 1.8
    h = math.radians(10.0)
    dense = pd.DataFrame({
        "t": t, "x0": 1.2 + 0.3 * t * math.cos(h), "y0": 1.9 + 0.3 * t * math.sin(h),
        "theta0": h + 0.05 * np.sin(w * t),
        "phi1": np.radians(26.0) * np.sin(w * t),
        "phi2": np.radians(30.0) * np.sin(w * t - np.radians(40.0)),
        "phi3": np.radians(15.0) * np.sin(w * t - np.radians(100.0)),
    })  # fmt: skip
    cam = PinholeCamera.default(W, H)
    rend = Renderer(cam, look="dark_on_light", seed=4)
    times = frame_times(dense, FPS)
    poses = subframe_poses(dense, times, exposure=0.5 / FPS, n_subframes=rend.n_subframes)
    frames = [rend.render(float(times[i]), poses[i], frame_index=i) for i in range(len(times))]
    root = tmp_path_factory.mktemp("body_fit_clip")
    write_video(root / "swim.mp4", frames, FPS)
    (root / "swim.json").write_text(json.dumps({
        "trial_id": "swim", "joint": "JN2", "ks_gmm_per_deg": 200.0, "omega": 22.6,
        "xi_deg": 40.0, "fps": FPS, "calibration": cam.to_sidecar_calibration(),
        "tank_size_m": [5.0, 4.0]}))  # fmt: skip
    truth = pd.DataFrame({c: np.interp(times, dense.t, dense[c])
                          for c in ("t", "phi1", "phi2", "phi3")})  # fmt: skip
    return root, truth, w


def test_tracks_joint_angles_follow_the_rendered_gait(swim_clip):
    """The tracks' phi1..3 against truth, and the trial's measured amplitudes and xi."""
    root, truth, w = swim_clip
    tracks = track_video(root / "swim.mp4", root / "swim.json").tracks
    ok = (tracks.quality == "ok").to_numpy()
    assert ok.mean() > 0.9
    err = np.degrees(tracks.loc[ok, ["phi1", "phi2", "phi3"]].to_numpy()
                     - truth.loc[ok, ["phi1", "phi2", "phi3"]].to_numpy())  # fmt: skip
    med = np.median(np.abs(err), axis=0)
    assert med[0] < 2.0 and med[1] < 5.0 and med[2] < 6.0
    phi = tracks[["phi1", "phi2", "phi3"]].to_numpy()
    motion = joint_motion(tracks.t.to_numpy(), phi, ok, w * tracks.t.to_numpy(), skip_s=0.5)
    assert motion is not None
    assert abs(motion["phi1_amplitude_deg"] - 26.0) < 1.5
    assert abs(motion["phi2_amplitude_deg"] - 30.0) < 3.0
    assert abs(motion["xi_deg"] - 40.0) < 4.0


def test_report_counts_the_trials_off_the_command_in_words():
    import pandas as pd

    from pipeline.report.joints import joint_lines

    def table(xi_off):
        n = len(xi_off)
        return pd.DataFrame({
            "trial_id": [f"T{k}" for k in range(n)], "xi_deg": 10.0 + np.asarray(xi_off),
            "xi_commanded_deg": 10.0, "xi_std_deg": 0.3,
            "phi1_amplitude_deg": 26.0, "phi1_commanded_deg": 26.0,
            "phi2_amplitude_deg": 30.0, "phi2_commanded_deg": 30.0,
            "phi3_amplitude_deg": 20.0, "passive_lag_deg": 50.0})

    one = "\n".join(joint_lines(table([0.0, 8.0, 0.2]), None))
    assert "1 trial beyond ±5°" in one and "**1 trial moves differently" in one
    two = "\n".join(joint_lines(table([0.0, 8.0, -9.0]), None))
    assert "2 trials beyond ±5°" in two and "**2 trials move differently" in two
    assert "T1, T2" in two
    none = "\n".join(joint_lines(table([0.0, 1.0, -1.0]), None))
    assert "0 trials beyond" in none and "differently" not in none
