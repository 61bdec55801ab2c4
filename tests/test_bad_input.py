"""Bad-input suite: each case gives a one-line error naming the file and what to do,
a non-zero exit, the other trials processed, and no partial files."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.estimation.cli import main as estimation_main
from pipeline.identification.cli import main as ident_main
from pipeline.io import atomic_write_csv, read_csv
from pipeline.report.cli import main as report_main
from pipeline.synth.generate import RenderSettings, make_folder
from pipeline.synth.measurement import states_from_truth
from pipeline.synth.trials import TrialSpec


def _one_line_naming(err: str, *names: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error")]
    assert lines, err
    for line in lines:
        for n in names:
            assert n in line, (n, line)
    return lines[0]


def _no_temp_files(folder: Path) -> None:
    assert not [p for p in folder.rglob("*.tmp")], list(folder.rglob("*.tmp"))


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Two trials (truth + sidecars, no video) and their states."""
    root = tmp_path_factory.mktemp("bad")
    videos, states = root / "videos", root / "states"
    specs = [TrialSpec(trial_id="JN1_w28_xi70", joint="JN1", omega=28, xi_deg=70, seed=1),
             TrialSpec(trial_id="JN2_w20_xi70", joint="JN2", omega=20, xi_deg=70, seed=2)]
    make_folder(specs, videos, settings=RenderSettings(width=320, height=256), workers=1,
                render=False, max_duration_s=6.0, progress=False)
    for s in specs:
        truth = read_csv(videos / "truth" / f"{s.trial_id}.csv")
        atomic_write_csv(states / f"{s.trial_id}.csv", states_from_truth(truth, seed=1))
    return root, videos, states


def _copy(folder, tmp_path):
    root, videos, states = folder
    v, s = tmp_path / "videos", tmp_path / "states"
    shutil.copytree(videos, v)
    shutil.copytree(states, s)
    return v, s


# ---------------------------------------------------------------- sidecars
@pytest.mark.parametrize("change, key", [
    (lambda d: d.update(bogus=1), "bogus"),                       # unknown key
    (lambda d: d.pop("omega"), "omega"),                          # missing key
    (lambda d: d.update(xi_deg="seventy"), "xi_deg"),             # mistyped key
    (lambda d: d["calibration"].update(                           # corners not convex
        tank_corners_px=[[0, 0], [100, 100], [100, 0], [0, 100]]), "tank_corners_px"),
])
def test_invalid_sidecar_named_in_one_line(folder, tmp_path, capsys, change, key):
    v, s = _copy(folder, tmp_path)
    path = v / "JN1_w28_xi70.json"
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))
    out = tmp_path / "params.json"
    rc = ident_main(["--states", str(s), "--videos", str(v), "--out", str(out),
                     "--free", "cd3", "--max-nfev", "2"])
    err = capsys.readouterr().err
    assert rc != 0 and not out.exists()
    warn = [ln for ln in err.splitlines() if "JN1_w28_xi70.json" in ln]
    assert warn and key in warn[0]


def test_missing_sidecar(folder, tmp_path, capsys):
    v, s = _copy(folder, tmp_path)
    (v / "JN1_w28_xi70.json").unlink()
    rc = ident_main(["--states", str(s), "--videos", str(v), "--out", str(tmp_path / "p.json")])
    err = capsys.readouterr().err
    assert rc == 2
    _one_line_naming(err, "identification trial", "available: JN2_w20_xi70")


# ---------------------------------------------------------------- identification
def test_empty_folder(tmp_path, capsys):
    (tmp_path / "v").mkdir()
    rc = ident_main(["--states", str(tmp_path / "s"), "--videos", str(tmp_path / "v"),
                     "--out", str(tmp_path / "p.json")])
    assert rc == 2
    _one_line_naming(capsys.readouterr().err, "available: none")
    assert not (tmp_path / "p.json").exists()


def test_identification_trial_absent(folder, tmp_path, capsys):
    v, s = _copy(folder, tmp_path)
    rc = ident_main(["--states", str(s), "--videos", str(v), "--out", str(tmp_path / "p.json"),
                     "--trials", "JN3_w24_xi10"])
    assert rc == 2
    _one_line_naming(capsys.readouterr().err, "JN3_w24_xi10", "available")


def test_coefficient_outside_bounds(folder, tmp_path, capsys):
    v, s = _copy(folder, tmp_path)
    rc = ident_main(["--states", str(s), "--videos", str(v), "--out", str(tmp_path / "p.json"),
                     "--free", "cd3", "--fix", "cd0=99"])
    assert rc == 2
    _one_line_naming(capsys.readouterr().err, "cd0")
    # and a params.json edited out of bounds is refused by the validation stage
    good = tmp_path / "good.json"
    assert ident_main(["--states", str(s), "--videos", str(v), "--out", str(good),
                       "--free", "cd3", "--max-nfev", "3"]) in (0, 1)
    data = json.loads(good.read_text())
    data["coefficients"]["cma"] = 7.0
    good.write_text(json.dumps(data))
    rc = report_main(["validate", "--states", str(s), "--videos", str(v), "--params", str(good),
                      "--out", str(tmp_path / "val")])
    assert rc == 2 and not (tmp_path / "val" / "table5.csv").exists()
    _one_line_naming(capsys.readouterr().err, "cma")


def test_output_folder_not_writable(folder, tmp_path, capsys):
    v, s = _copy(folder, tmp_path)
    blocker = tmp_path / "file"
    blocker.write_text("a file where a folder should be")
    rc = ident_main(["--states", str(s), "--videos", str(v), "--out", str(blocker / "p.json"),
                     "--free", "cd3", "--max-nfev", "2"])
    assert rc == 2
    _one_line_naming(capsys.readouterr().err, str(blocker / "p.json"), "--out")


def test_states_with_nan_rows_still_fit(folder, tmp_path, capsys):
    v, s = _copy(folder, tmp_path)
    df = read_csv(s / "JN1_w28_xi70.csv")
    df.loc[50:60, ["vx", "vy"]] = np.nan
    atomic_write_csv(s / "JN1_w28_xi70.csv", df)
    rc = ident_main(["--states", str(s), "--videos", str(v), "--out", str(tmp_path / "p.json"),
                     "--free", "cd3", "--max-nfev", "5"])
    assert rc in (0, 1) and (tmp_path / "p.json").exists()


# ---------------------------------------------------------------- estimation
def _tracks_from_truth(videos: Path, tracks: Path, tid: str, *, lost=()):
    truth = read_csv(videos / "truth" / f"{tid}.csv")
    df = pd.DataFrame({"t": truth.t, "x0": truth.x0, "y0": truth.y0, "theta0": truth.theta0,
                       "xt": truth.xt, "yt": truth.yt, "quality": "ok"})
    rng = np.random.default_rng(0)
    for c in ("x0", "y0", "xt", "yt"):
        df[c] += rng.normal(0, 0.001, len(df))
    for a, b in lost:
        df.loc[a:b, ["x0", "y0", "theta0", "xt", "yt"]] = np.nan
        df.loc[a:b, "quality"] = "lost"
    atomic_write_csv(tracks / f"{tid}.csv", df)


def test_estimation_bad_track_others_processed(folder, tmp_path, capsys):
    v, _ = _copy(folder, tmp_path)
    tracks, out = tmp_path / "tracks", tmp_path / "out"
    _tracks_from_truth(v, tracks, "JN1_w28_xi70", lost=[(40, 55)])  # occluded frames
    (tracks / "JN2_w20_xi70.csv").write_text("t,x0\n0,nan\n")       # broken track
    rc = estimation_main(["--tracks", str(tracks), "--videos", str(v), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc != 0
    _one_line_naming(err, "JN2_w20_xi70")
    good = read_csv(out / "JN1_w28_xi70.csv")
    assert good.vx.notna().all()  # lost frames are predictions, never NaN
    assert not (out / "JN2_w20_xi70.csv").exists()
    summary = json.loads((out / "JN1_w28_xi70.json").read_text())
    assert json.dumps(summary).count("16") >= 1  # 16 lost frames counted somewhere
    _no_temp_files(out)


def test_interrupted_stage_rerun_completes_identically(folder, tmp_path):
    """Kill the estimation CLI mid-run: no partial file; a rerun gives the same result."""
    v, _ = _copy(folder, tmp_path)
    tracks = tmp_path / "tracks"
    for k in range(6):
        tid = "JN1_w28_xi70" if k % 2 == 0 else "JN2_w20_xi70"
        _tracks_from_truth(v, tracks, tid)
        if k > 1:
            shutil.copy(tracks / f"{tid}.csv", tracks / f"{tid}_r{k}.csv")
    out_a, out_b = tmp_path / "a", tmp_path / "b"
    cmd = [sys.executable, "-m", "pipeline.estimation", "--tracks", str(tracks), "--videos",
           str(v)]
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.Popen([*cmd, "--out", str(out_a)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not any(out_a.glob("*.csv")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    for p in out_a.glob("*.csv"):  # whatever exists is complete
        assert read_csv(p).shape[0] > 10
    subprocess.run([*cmd, "--out", str(out_a)], env=env, check=False, capture_output=True)
    subprocess.run([*cmd, "--out", str(out_b)], env=env, check=False, capture_output=True)
    a = sorted(p.name for p in out_a.glob("*.csv"))
    assert a == sorted(p.name for p in out_b.glob("*.csv")) and len(a) >= 2
    for name in a:
        pd.testing.assert_frame_equal(read_csv(out_a / name), read_csv(out_b / name))
    _no_temp_files(out_a)


# ---------------------------------------------------------------- videos
def test_zero_frame_video(folder, tmp_path, capsys):
    """A container with no frames: one line naming the video, exit 1, no track."""
    import cv2

    from pipeline.vision.cli import main as vision_main

    root, videos, _ = folder
    v = tmp_path / "videos"
    v.mkdir()
    tid = "JN2_w20_xi70"
    shutil.copy(videos / f"{tid}.json", v / f"{tid}.json")
    writer = cv2.VideoWriter(str(v / f"{tid}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0,
                             (320, 256))
    writer.release()  # opened and closed without a single frame
    out = tmp_path / "tracks"
    code = vision_main(["--videos", str(v), "--out", str(out)])
    line = _one_line_naming(capsys.readouterr().err, f"{tid}.mp4")
    assert code != 0
    assert "frame" in line or "cannot open" in line, line
    assert not (out / f"{tid}.csv").exists()
    if out.exists():
        _no_temp_files(out)
