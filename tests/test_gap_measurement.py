"""The gap stage's measurement floor: lines measured, shrunk, calibrated; clean video: none."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.gap.measurement import (
    line_amplitudes,
    line_statistics,
    remove_measurement_lines,
)

FPS = 30.0
F_TAIL = 1.8


def _series(duration=12.0, seed=0, noise=1e-3):
    t = np.arange(0.0, duration, 1.0 / FPS)
    rng = np.random.default_rng(seed)
    ph = 2 * math.pi * F_TAIL * t
    return t, ph, noise * rng.standard_normal(t.size)


def test_line_amplitudes_recover_injected_sinusoids():
    t, ph, noise = _series()
    # lines at 2f (3 mm/s) and 3f (1.5 mm/s), a slow drift and a start-up transient
    r = (3e-3 * np.cos(2 * ph + 0.4) + 1.5e-3 * np.sin(3 * ph - 1.0) + 2e-3 * t / t[-1]
         + 0.02 * np.exp(-t / 0.5) + noise)
    a = line_amplitudes(t, F_TAIL, r)
    assert set(a) == {1, 2, 3, 4}
    assert a[2] == pytest.approx(3e-3, rel=0.08)
    assert a[3] == pytest.approx(1.5e-3, rel=0.12)
    assert a[1] < 4e-4 and a[4] < 4e-4


def test_a_short_transient_does_not_leak_into_the_lines():
    t, ph, noise = _series(seed=1)
    r = 2e-3 * np.cos(2 * ph) + noise
    clean = line_amplitudes(t, F_TAIL, r)
    # a half-second glare the tracker followed: 30 mm/s for 15 frames
    r[200:215] += 0.03
    a = line_amplitudes(t, F_TAIL, r)
    assert a[2] == pytest.approx(clean[2], rel=0.15)
    assert max(a[1], a[3], a[4]) < 6e-4


def test_remove_lines_takes_out_a_line_within_the_allowance_and_keeps_the_excess():
    t, ph, noise = _series(seed=2, noise=2e-4)
    small = 2e-3 * np.cos(2 * ph + 0.3)
    large = 6e-3 * np.sin(3 * ph)
    r = small + large + noise
    out = remove_measurement_lines(t, F_TAIL, r, {2: 3e-3, 3: 3e-3})
    a = line_amplitudes(t, F_TAIL, out)
    assert a[2] < 3e-4  # within the allowance: gone
    assert a[3] == pytest.approx(3e-3, rel=0.1)  # 6 - 3 mm/s left, same phase
    steady = t >= 3.0
    assert np.corrcoef(out[steady], large[steady])[0, 1] > 0.95
    # the start-up is a window of its own, shrunk the same way
    start = line_amplitudes(t[~steady], F_TAIL, out[~steady], t_skip=0.0)
    assert start[2] < 5e-4 and start[3] == pytest.approx(3e-3, rel=0.15)
    # no allowance changes nothing
    assert np.array_equal(remove_measurement_lines(t, F_TAIL, r, {}), r)


def test_line_statistics_median_quantile_max():
    per = {f"T{i}": {"vx": {k: 1e-3 * (i + 1) * k for k in (1, 2, 3, 4)},
                     "vy": {k: 1e-3 for k in (1, 2, 3, 4)}} for i in range(5)}
    st = line_statistics(per, quantile=0.75)
    assert st["vx"]["2"]["median"] == pytest.approx(6e-3)
    assert st["vx"]["2"]["quantile"] == pytest.approx(8e-3)
    assert st["vx"]["2"]["max"] == pytest.approx(10e-3)
    assert st["vy"]["4"]["n"] == 5


def test_without_a_floor_the_residuals_and_the_record_say_so():
    from pipeline.gap.metrics import measurement_lines_summary, without_measurement_lines

    res = {"A": {"vx": np.ones(3), "vy": np.ones(3)}}
    assert without_measurement_lines([], res, None) is res
    s = measurement_lines_summary(None)
    assert s["used"] is False and "std alone" in s["note"]
    s = measurement_lines_summary({"allowance": {"vx": {"2": 3e-3}}, "source": "mf.json"})
    assert s["used"] is True and s["allowance"]["vx"] == {"2": 3e-3}


def test_sidecar_camera_reproduces_the_tank_corners():
    from pipeline.camera import PinholeCamera
    from pipeline.contract import Sidecar
    from pipeline.gap.measurement_floor import sidecar_camera

    cam = PinholeCamera.default(1280, 1024, seed=5)
    side = Sidecar.model_validate({"trial_id": "JN1_w28_xi70", "joint": "JN1",
                                   "ks_gmm_per_deg": 100, "omega": 28, "xi_deg": 70,
                                   "calibration": cam.to_sidecar_calibration()})
    got = sidecar_camera(side, 1280, 1024)
    assert np.abs(got.tank_corners_px() - cam.tank_corners_px()).max() < 0.05
    assert np.linalg.norm(got.centre - cam.centre) < 1e-3
    # without a lens model: the nominal camera at the video's size
    side2 = side.model_copy(update={"calibration": side.calibration.model_copy(
        update={"camera_matrix": None, "dist_coeffs": None})})
    assert sidecar_camera(side2, 640, 512).width == 640


def test_gap_cli_refuses_a_named_floor_that_is_missing(tmp_path, capsys):
    from pipeline.gap.cli import main
    from pipeline.model.params import HYDRO_NAMES

    (tmp_path / "states").mkdir()
    (tmp_path / "states" / "A.csv").write_text("t\n0\n")
    (tmp_path / "params.json").write_text(json.dumps(
        {"coefficients": dict.fromkeys(HYDRO_NAMES, 1.0)}))
    rc = main(["--states", str(tmp_path / "states"), "--videos", str(tmp_path),
               "--params", str(tmp_path / "params.json"), "--out", str(tmp_path / "gap"),
               "--measurement-floor", str(tmp_path / "nope.json")])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {tmp_path / 'nope.json'}: measurement floor not found")
    assert not (tmp_path / "gap" / "diagnosis.json").exists()


def test_calibration_plan_copies_a_small_folder_in_both_looks():
    from types import SimpleNamespace

    from pipeline.gap.measurement_floor import CalibrationOptions, calibration_plan

    def trial(j, w, x):
        return SimpleNamespace(trial_id=f"{j}_w{w}_xi{x}", joint=j, omega=float(w),
                               xi_deg=float(x), tail_beat_frequency=float(w), role=None)

    small = [trial("JN1", 28, 70), trial("JN2", 20, 10), trial("JN3", 24, 70)]
    plan = calibration_plan(small, CalibrationOptions(n_trials=6))
    assert len(plan) == 6 and len({s.seed for s, _ in plan}) == 6
    for tr in small:  # each trial copied twice, once per look
        assert sorted(s.look for s, t in plan if t is tr) == ["colour_on_blue", "dark_on_light"]
    big = [trial(j, w, x) for j in ("JN1", "JN2", "JN3", "JN4") for x in (10, 70)
           for w in (18, 20, 22, 24, 26, 28)]
    plan = calibration_plan(big, CalibrationOptions(n_trials=8))
    assert len({t.trial_id for _, t in plan}) == 8
    assert {(t.joint, t.xi_deg) for _, t in plan} == {(j, x) for j in ("JN1", "JN2", "JN3", "JN4")
                                                     for x in (10.0, 70.0)}
    assert {s.look for s, _ in plan} == {"colour_on_blue", "dark_on_light"}


#: the end-to-end clean fixture: 640x512 (the bench's variant), short trials
E2E_SIZE = (640, 512)
E2E_DURATION_S = 8.0


@pytest.fixture(scope="module")
def clean_video_folder(tmp_path_factory):
    """Rendered clean video -> tracks -> states (the stages' CLIs), params from the model's
    own coefficients, and the folder's measurement floor."""
    import subprocess
    import sys

    from pipeline.gap.bench import VIDEO_PICKS, make_specs
    from pipeline.gap.measurement_floor import CalibrationOptions, MeasurementFloorOptions
    from pipeline.gap.measurement_floor import measurement_floor as calibrate
    from pipeline.io import atomic_write_json
    from pipeline.model.params import FishParams
    from pipeline.synth.generate import RenderSettings, make_folder

    root = tmp_path_factory.mktemp("gap_clean_video")
    videos = root / "videos"
    settings = RenderSettings(width=E2E_SIZE[0], height=E2E_SIZE[1])
    make_folder(make_specs(None, 0.0, 3, VIDEO_PICKS[:3]), videos, settings=settings,
                workers=2, progress=False, max_duration_s=E2E_DURATION_S)
    py = sys.executable
    for cmd in ([py, "-m", "pipeline.vision", "--videos", str(videos), "--out",
                 str(root / "tracks")],
                [py, "-m", "pipeline.estimation", "--tracks", str(root / "tracks"), "--videos",
                 str(videos), "--out", str(root / "states")]):
        subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    atomic_write_json(root / "params.json", {"coefficients": FishParams().hydro.values()})
    opts = MeasurementFloorOptions(calibration=CalibrationOptions(n_trials=4,
                                                                  duration_s=E2E_DURATION_S))
    floor = calibrate(videos, options=opts, workers=2)
    atomic_write_json(root / "measurement_floor.json", floor)
    return root


def test_clean_video_end_to_end_says_none_with_its_measurement_floor(clean_video_folder):
    from pipeline.gap.cli import main

    root = clean_video_folder
    floor = json.loads((root / "measurement_floor.json").read_text())
    assert floor["n_usable"] == 4
    # an allowance per signal and harmonic, the quantile of the copies' lines
    for s in ("vx", "vy"):
        for k in ("1", "2", "3", "4"):
            st = floor["statistics"][s][k]
            assert st["n"] == 4 and 0 <= st["median"] <= floor["allowance"][s][k] <= st["max"]
    opts = root / "gap_options.json"
    opts.write_text(json.dumps({"where": {"run": False}, "verdict": {"n_boot": 100}}))
    out = root / "gap"
    rc = main(["--states", str(root / "states"), "--videos", str(root / "videos"),
               "--params", str(root / "params.json"), "--out", str(out), "--workers", "2",
               "--max-nfev", "3", "--no-figures", "--options", str(opts),
               "--measurement-floor", str(root / "measurement_floor.json")])
    assert rc == 0
    d = json.loads((out / "diagnosis.json").read_text())
    ml = d["noise_floor"]["measurement_lines"]
    assert ml["used"] and ml["source"] == str(root / "measurement_floor.json")
    assert ml["allowance"] == floor["allowance"]
    assert d["verdict"]["effect"] == "none", d["verdict"]["candidate_checks"]
