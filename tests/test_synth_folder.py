"""Virtual-tank folders: contract layout, video integrity, truth consistency, CLI."""

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.camera import CameraModel, PinholeCamera
from pipeline.contract import load_sidecar
from pipeline.io import PipelineError
from pipeline.synth.cli import main as synth_main
from pipeline.synth.generate import RenderSettings, make_folder, make_trial
from pipeline.synth.trials import EffectSpec, TrialSpec, default_trials, simulate_trial


def _decode_count(path):
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    return n, fps


def test_quick_folder_layout_and_videos(quick_videos):
    vids = sorted(quick_videos.glob("*.mp4"))
    assert len(vids) == 3
    effects = json.loads((quick_videos / "truth" / "effects.json").read_text())
    for v in vids:
        side = load_sidecar(v.with_suffix(".json"))
        assert side.trial_id == v.stem
        n, fps = _decode_count(v)
        truth = pd.read_csv(quick_videos / "truth" / f"{v.stem}.csv", comment="#")
        assert n == len(truth) == 91  # 3 s at 30 fps, frame 0 at t = 0
        assert fps == pytest.approx(side.fps)
        np.testing.assert_allclose(np.diff(truth.t), 1 / 30, atol=1e-6)
        for col in ("t", "x0", "y0", "theta0", "phi1", "phi2", "phi3", "vx", "vy", "f_tail"):
            assert truth[col].notna().all()
        assert effects[v.stem] == {}


def test_truth_consistent_through_calibration(quick_videos):
    """The sidecar calibration maps the true camera's pixels of the truth back to it."""
    cam = PinholeCamera.default(640, 512, seed=0)
    for side_path in quick_videos.glob("*.json"):
        side = load_sidecar(side_path)
        model = CameraModel.from_sidecar(side)
        truth = pd.read_csv(quick_videos / "truth" / f"{side.trial_id}.csv", comment="#")
        xy = truth[["x0", "y0"]].to_numpy()
        px = cam.project_xy(xy)
        np.testing.assert_allclose(model.world_to_pixel(xy), px, atol=0.5)
        np.testing.assert_allclose(model.pixel_to_world(px), xy, atol=1e-3)


def test_truth_velocity_is_position_derivative(quick_videos):
    truth = pd.read_csv(quick_videos / "truth" / "JN1_w28_xi70.csv", comment="#")
    vx = np.gradient(truth.x0, truth.t)
    assert np.abs(vx - truth.vx)[2:-2].max() < 0.02


def test_default_set_is_48_trials_with_both_looks():
    specs = default_trials()
    assert len(specs) == 48 and len({s.trial_id for s in specs}) == 48
    assert {s.look for s in specs} == {"dark_on_light", "colour_on_blue"}
    assert len(default_trials(xis=(10, 40, 70))) == 72


def test_trial_starts_from_rest_and_stops_at_wall():
    spec = TrialSpec(trial_id="t", joint="JN3", omega=28, xi_deg=10, seed=1)
    dense, info = simulate_trial(spec)
    assert abs(dense.vx.iloc[0]) < 1e-9 and abs(dense.vy.iloc[0]) < 1e-9
    assert dense.x0.iloc[0] < 1.2
    assert info["end_reason"] == "wall"
    assert dense.x0.max() < 5.0 - 0.3


def test_frequency_scatter_and_determinism():
    a = TrialSpec(trial_id="a", joint="JN1", omega=28, xi_deg=70, seed=5)
    b = TrialSpec(trial_id="b", joint="JN1", omega=28, xi_deg=70, seed=6)
    from pipeline.model.params import FishParams

    p = FishParams()
    fa, fb = a.tail_beat_frequency(p), b.tail_beat_frequency(p)
    assert fa != fb and abs(fa / p.tail_beat_frequency(28) - 1) < 0.06
    assert a.tail_beat_frequency(p) == fa


def test_make_trial_deterministic(tmp_path):
    spec = TrialSpec(trial_id="JN2_w20_xi70", joint="JN2", omega=20, xi_deg=70, seed=2,
                     look="colour_on_blue")
    s = RenderSettings(width=320, height=256)
    make_trial(spec, tmp_path / "a", settings=s, max_duration_s=1.0)
    make_trial(spec, tmp_path / "b", settings=s, max_duration_s=1.0)
    assert (tmp_path / "a" / "JN2_w20_xi70.mp4").read_bytes() == (
        tmp_path / "b" / "JN2_w20_xi70.mp4").read_bytes()


def test_effect_folder_records_truth_and_perturbs_calibration(tmp_path):
    spec = TrialSpec(trial_id="JN1_w24_xi10", joint="JN1", omega=24, xi_deg=10, seed=4,
                     effects=(EffectSpec("camera_distortion", 2.0),))
    info = make_trial(spec, tmp_path, settings=RenderSettings(width=320, height=256),
                      max_duration_s=1.0, render=False)
    side = load_sidecar(tmp_path / "JN1_w24_xi10.json")
    true = PinholeCamera.default(320, 256, seed=0)
    assert side.calibration.dist_coeffs[0] == pytest.approx(true.dist[0] + 0.08)
    assert info["effects"]["camera_distortion"]["delta_k1"] == pytest.approx(0.08)


def test_cli_no_render_and_if_empty(tmp_path):
    out = tmp_path / "v"
    assert synth_main(["--out", str(out), "--joints", "JN4", "--omegas", "20", "--xi", "70",
                       "--no-render", "--duration", "1", "--workers", "1",
                       "--effect", "servo_lag", "--size", "2"]) == 0
    eff = json.loads((out / "truth" / "effects.json").read_text())
    assert eff["JN4_w20_xi70"]["servo_lag"]["tau_s"] == pytest.approx(0.06)
    (out / "x.mp4").write_bytes(b"")
    assert synth_main(["--out", str(out), "--if-empty"]) == 0


def test_parallel_folder_matches_single_trials(tmp_path):
    """Parent-side simulation + worker rendering gives the same files as make_trial."""
    specs = [TrialSpec(trial_id=f"JN1_w2{k}_xi70", joint="JN1", omega=20 + k, xi_deg=70,
                       seed=k, look=look, scene_seed=77)
             for k, look in enumerate(("dark_on_light", "colour_on_blue", "dark_on_light"))]
    s = RenderSettings(width=320, height=256)
    info = make_folder(specs, tmp_path / "par", settings=s, workers=2, max_duration_s=0.5,
                       progress=False)
    assert sorted(info["trials"]) == sorted(sp.trial_id for sp in specs)
    for sp in specs:
        make_trial(sp, tmp_path / "one", settings=s, max_duration_s=0.5)
        for name in (f"{sp.trial_id}.mp4", f"{sp.trial_id}.json"):
            assert (tmp_path / "par" / name).read_bytes() == (tmp_path / "one" / name).read_bytes()
        a = pd.read_csv(tmp_path / "par" / "truth" / f"{sp.trial_id}.csv", comment="#")
        b = pd.read_csv(tmp_path / "one" / "truth" / f"{sp.trial_id}.csv", comment="#")
        pd.testing.assert_frame_equal(a, b)


# ---------------------------------------------------------------- never over a user's files
_TINY = ["--joints", "JN4", "--omegas", "20,22", "--xi", "70", "--no-render", "--duration",
         "1", "--workers", "1"]


@pytest.mark.parametrize("user_file", ["JN1_w28_xi70.json", "CAM01.MP4", "notes.txt",
                                       "truth/JN1_w28_xi70.csv"])
def test_refuses_a_folder_holding_anything(tmp_path, capsys, user_file):
    """A folder with any file of the user's is refused, the file left as it was."""
    out = tmp_path / "v"
    (out / user_file).parent.mkdir(parents=True, exist_ok=True)
    (out / user_file).write_text("the user's")
    assert synth_main(["--out", str(out), *_TINY]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {out}: holds ")
    assert "OUT=<new dir>" in err
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) == [
        user_file]
    assert (out / user_file).read_text() == "the user's"


def test_refuses_a_finished_virtual_tank_folder(tmp_path, capsys):
    """Even a folder the virtual tank made is not remade: its sidecars may be edited."""
    out = tmp_path / "v"
    assert synth_main(["--out", str(out), *_TINY]) == 0
    side = out / "JN4_w20_xi70.json"
    edited = side.read_text().replace('"fps": 30.0', '"fps": 30.0, "role": "identification"')
    side.write_text(edited)
    assert synth_main(["--out", str(out), *_TINY]) == 2
    assert "holds 2 sidecar(s)" in capsys.readouterr().err
    assert side.read_text() == edited
    # --if-empty (make all on the default folder) leaves it alone, with exit 0
    assert synth_main(["--out", str(out), "--if-empty", *_TINY]) == 0
    assert side.read_text() == edited


def test_if_empty_leaves_upper_case_videos_and_bare_sidecars_alone(tmp_path):
    """.MP4 is a video; a folder of sidecars only is the user's too (the preflight
    reports what is missing): --if-empty makes nothing in either."""
    for name in ("CAM01.MP4", "JN1_w28_xi70.json"):
        out = tmp_path / name.split(".")[0]
        out.mkdir()
        (out / name).write_text("x")
        assert synth_main(["--out", str(out), "--if-empty", *_TINY]) == 0
        assert [p.name for p in out.iterdir()] == [name]
    from pipeline.synth.generate import folder_has_videos

    assert folder_has_videos(tmp_path / "CAM01")
    assert not folder_has_videos(tmp_path / "JN1_w28_xi70")


def test_interrupted_folder_is_finished_by_the_same_command(tmp_path):
    """A run stopped between trials leaves truth/.making.json; the same command makes
    only what is missing, and the folder equals one made in one go."""
    from pipeline.synth.generate import MARKER, is_unfinished

    specs = [TrialSpec(trial_id=f"JN4_w2{k}_xi70", joint="JN4", omega=20 + k, xi_deg=70,
                       seed=k) for k in range(3)]
    s = RenderSettings(width=320, height=256)
    kw = dict(settings=s, workers=1, render=False, max_duration_s=1.0, progress=False)
    make_folder(specs, tmp_path / "one", **kw)
    calls = []

    def stop_after_first(*args, **kwargs):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return make_trial(*args, **kwargs)

    import pipeline.synth.generate as gen

    orig = gen.make_trial
    gen.make_trial = stop_after_first
    try:
        with pytest.raises(KeyboardInterrupt):
            make_folder(specs, tmp_path / "two", **kw)
    finally:
        gen.make_trial = orig
    two = tmp_path / "two"
    assert is_unfinished(two) and sorted(p.name for p in two.glob("*.json")) == [
        "JN4_w20_xi70.json"]
    assert not list(two.rglob("*.tmp*"))
    before = (two / "JN4_w20_xi70.json").stat().st_mtime_ns
    # other settings are refused; the same ones finish the folder
    with pytest.raises(PipelineError, match=r"\.making\.json: an unfinished virtual-tank"):
        make_folder(specs, two, **{**kw, "max_duration_s": 2.0})
    make_folder(specs, two, **kw)
    assert not (two / "truth" / MARKER).exists()
    assert (two / "JN4_w20_xi70.json").stat().st_mtime_ns == before  # not remade
    for sp in specs:
        assert (two / f"{sp.trial_id}.json").read_bytes() == (
            tmp_path / "one" / f"{sp.trial_id}.json").read_bytes()
    a = json.loads((two / "truth" / "folder.json").read_text())
    b = json.loads((tmp_path / "one" / "truth" / "folder.json").read_text())
    assert a["trials"] == b["trials"]
