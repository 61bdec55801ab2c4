"""Bad-input suite: each case gives a one-line error naming the file and what to do,
a non-zero exit, the other trials processed, and no partial files."""

from __future__ import annotations

import errno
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
from pipeline.io import PipelineError, atomic_write_csv, read_csv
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


# ================================================================ inputs and environment
# (issue 24: the preflight, the contract's cross-key checks, the virtual tank never
# writing into a user's folder, environment errors as one line)
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(REPO)}


def _run(args, **kw):
    """``python -m <args>`` from the repository, output captured."""
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=ENV,
                          capture_output=True, text=True, **kw)


def _make(*args, timeout=600):
    return subprocess.run(["make", "--no-print-directory", "-C", str(REPO), *args], env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def _errors(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("error: ")]


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Two rendered trials, 320x256, 1.5 s: a folder the tracking stage can run on."""
    root = tmp_path_factory.mktemp("rendered") / "videos"
    specs = [TrialSpec(trial_id="JN1_w28_xi70", joint="JN1", omega=28, xi_deg=70, seed=1),
             TrialSpec(trial_id="JN2_w20_xi70", joint="JN2", omega=20, xi_deg=70, seed=2)]
    make_folder(specs, root, settings=RenderSettings(width=320, height=256), workers=1,
                max_duration_s=1.5, progress=False)
    return root


def _user_copy(rendered, tmp_path, name="videos"):
    """A user's copy of the folder: videos and sidecars, no truth/."""
    v = tmp_path / name
    v.mkdir()
    for p in rendered.iterdir():
        if p.is_file():
            shutil.copy(p, v / p.name)
    return v


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _check(videos, results):
    return _run(["pipeline", "check", "--videos", str(videos), "--results", str(results)])


# ---------------------------------------------------------------- sidecar values
def _reverse(d):
    d["calibration"]["tank_corners_px"] = d["calibration"]["tank_corners_px"][::-1]


def _rotate(d):
    c = d["calibration"]["tank_corners_px"]
    d["calibration"]["tank_corners_px"] = c[1:] + c[:1]


@pytest.mark.parametrize("change, words", [
    (lambda d: d.update(xi_deg=7000), ["'xi_deg'", "-180...180"]),
    (lambda d: d.update(omega=2800), ["'omega'", "(0, 100]"]),
    (lambda d: d.update(fps=3000), ["'fps'", "(0, 1000]"]),
    (lambda d: d["calibration"].update(swim_depth_m=30), ["'calibration.swim_depth_m'", "0...2"]),
    (lambda d: d.update(tank_size_m=[5000, 4000]), ["'tank_size_m'", "(0, 100]"]),
    (lambda d: d.update(ks_gmm_per_deg=None), ["'ks_gmm_per_deg'", "torsion spring"]),
    (lambda d: d.update(joint="JN4"), ["'ks_gmm_per_deg'", "rigid build"]),
    (_reverse, ["'calibration.tank_corners_px'", "mirrored world", "counter-clockwise"]),
    (_rotate, ["'calibration.tank_corners_px'", "rotated by one", "tank_size_m"]),
])
def test_bad_sidecar_listed_by_preflight_and_refused_by_tracking(rendered, tmp_path, change,
                                                                 words):
    """A sidecar value out of its range, a joint and spring that disagree, corners of a
    mirrored world or rotated by one: the preflight names file and key (exit 1, the
    other trial ready), the tracking stage refuses that trial and tracks the other."""
    v = _user_copy(rendered, tmp_path)
    bad = v / "JN1_w28_xi70.json"
    _edit(bad, change)
    res = tmp_path / "results"
    run = _check(v, res)
    assert run.returncode == 1, run.stderr
    lines = _errors(run.stderr)
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}: ")
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert "1 trial(s) ready, 1 with a problem" in run.stderr
    assert not res.exists()  # the preflight writes nothing
    if change is _reverse:  # the wrong world silently reached the ΔVy before: refused
        out = tmp_path / "tracks"
        run = _run(["pipeline.vision", "--videos", str(v), "--out", str(out)])
        assert run.returncode == 1
        assert [ln for ln in _errors(run.stderr) if "mirrored world" in ln][0].startswith(
            f"error: {bad}")
        assert not (out / "JN1_w28_xi70.csv").exists() and (out / "JN2_w20_xi70.csv").exists()
        _no_temp_files(out)


def test_ok_rows_without_position_refused(folder, tmp_path, capsys):
    """Tracks whose 'ok' rows hold NaN positions: refused with one line, the other trial's
    states written."""
    v, _ = _copy(folder, tmp_path)
    tracks, out = tmp_path / "tracks", tmp_path / "out"
    _tracks_from_truth(v, tracks, "JN1_w28_xi70")
    _tracks_from_truth(v, tracks, "JN2_w20_xi70")
    df = read_csv(tracks / "JN2_w20_xi70.csv")
    df.loc[30:40, ["x0", "y0"]] = np.nan  # still flagged ok
    atomic_write_csv(tracks / "JN2_w20_xi70.csv", df)
    rc = estimation_main(["--tracks", str(tracks), "--videos", str(v), "--out", str(out)])
    lines = _errors(capsys.readouterr().err)
    assert rc == 1 and len(lines) == 1
    assert lines[0].startswith(f"error: {tracks / 'JN2_w20_xi70.csv'}: 11 row(s) flagged 'ok' "
                               "without a finite x0, y0 (first: row 30")
    assert (out / "JN1_w28_xi70.csv").exists() and not (out / "JN2_w20_xi70.csv").exists()
    _no_temp_files(out)


# ---------------------------------------------------------------- the preflight
def test_preflight_lists_every_problem_at_once(rendered, tmp_path):
    v = _user_copy(rendered, tmp_path)
    _edit(v / "JN1_w28_xi70.json", lambda d: d.update(xi_deg=7000))
    shutil.copy(v / "JN2_w20_xi70.mp4", v / "CAM02.MP4")          # no sidecar
    shutil.copy(v / "JN2_w20_xi70.json", v / "lonely.json")        # no video
    shutil.copy(v / "JN2_w20_xi70.mp4", v / "JN2 w20.mp4")         # a space
    (v / "JN2 w20.json").write_text((v / "JN2_w20_xi70.json").read_text())
    (v / "truth").mkdir()
    (v / "truth" / "whatever.csv").write_text("ignored")           # truth/ is not read
    before = _files(v)
    run = _check(v, tmp_path / "results")
    assert run.returncode == 2
    lines = _errors(run.stderr)
    assert len(lines) == 4, run.stderr
    assert any(ln.startswith(f"error: {v / 'JN1_w28_xi70.json'}: key 'xi_deg'") for ln in lines)
    assert any(ln.startswith(f"error: {v / 'CAM02.MP4'}: no sidecar; write CAM02.json")
               for ln in lines)
    assert any(ln.startswith(f"error: {v / 'lonely.json'}: sidecar without video") for ln in lines)
    space = [ln for ln in lines if "JN2 w20" in ln][0]
    assert "a space" in space and "rename the trial's files (.mp4 and .json) to JN2_w20" in space
    assert "the run cannot start" in run.stderr.splitlines()[-1]
    assert _files(v) == before and not (tmp_path / "results").exists()


def test_upper_case_video_suffix_is_a_video(rendered, tmp_path):
    """An upper-case .MP4 among lower-case ones is a trial like the others, for the
    preflight and for Make."""
    v = _user_copy(rendered, tmp_path)
    (v / "JN2_w20_xi70.mp4").rename(v / "JN2_w20_xi70.MP4")
    res = tmp_path / "results"
    run = _check(v, res)
    assert run.returncode == 0 and "2 trial(s) ready" in run.stdout, run.stderr
    plan = _make("-n", "tracks", f"VIDEOS={v}", f"RESULTS={res}")
    assert plan.returncode == 0, plan.stderr
    assert f"--out {res}/tracks  JN2_w20_xi70" in plan.stdout.replace("\\\n", "")
    assert f"--out {res}/tracks  JN1_w28_xi70" in plan.stdout.replace("\\\n", "")


def test_space_in_a_name_stops_a_stage_before_any_work(rendered, tmp_path):
    v = _user_copy(rendered, tmp_path)
    for ext in (".mp4", ".json"):
        (v / f"JN2_w20_xi70{ext}").rename(v / f"JN2 w20 xi70{ext}")
    res = tmp_path / "results"
    run = _make("tracks", f"VIDEOS={v}", f"RESULTS={res}")
    assert run.returncode == 2
    lines = _errors(run.stderr)
    assert len(lines) == 1 and lines[0].startswith(f"error: {v / 'JN2 w20 xi70.mp4'}: trial id "
                                                   "holds a space")
    assert "to JN2_w20_xi70" in lines[0]
    assert "No rule to make target" not in run.stderr and not res.exists()


def test_video_without_sidecar_named_by_preflight_not_make(rendered, tmp_path):
    """The preflight's line, not Make's 'No rule to make target'; the other trial is
    tracked."""
    v = _user_copy(rendered, tmp_path)
    (v / "JN2_w20_xi70.json").unlink()
    res = tmp_path / "results"
    run = _make("-k", "tracks", f"VIDEOS={v}", f"RESULTS={res}")
    assert "No rule to make target" not in run.stderr
    lines = _errors(run.stderr)
    assert lines == [f"error: {v / 'JN2_w20_xi70.mp4'}: no sidecar; write JN2_w20_xi70.json "
                     "next to it (see CONTRACT.md, 'Sidecar')"]
    assert (res / "tracks" / "JN1_w28_xi70.csv").exists()
    assert not (res / "tracks" / "JN2_w20_xi70.csv").exists()
    _no_temp_files(res)


# ---------------------------------------------------------------- the user's folder
@pytest.mark.parametrize("content", ["empty", "sidecars only", "missing"])
def test_make_all_never_writes_into_a_given_folder(rendered, tmp_path, content):
    """make all VIDEOS=<empty / sidecars only / mistyped>: an error naming what it found,
    exit 2, the folder as it was (a mistyped path is not created), no results."""
    v = tmp_path / "mine"
    if content != "missing":
        v.mkdir()
    if content == "sidecars only":
        for p in rendered.glob("*.json"):
            shutil.copy(p, v / p.name)
        _edit(v / "JN1_w28_xi70.json", lambda d: d.update(role="validation"))
    before = _files(v) if v.exists() else None
    res = tmp_path / "results"
    run = _make("all", f"VIDEOS={v}", f"RESULTS={res}")
    assert run.returncode == 2, run.stdout + run.stderr
    lines = _errors(run.stderr)
    assert len(lines) == 1 and lines[0].startswith(f"error: {v}: ")
    assert {"empty": "holds no video", "sidecars only": "holds 2 sidecar(s) but no video",
            "missing": "video folder not found"}[content] in lines[0]
    assert "pipeline.synth" not in run.stdout
    if before is None:
        assert not v.exists()
    else:
        assert _files(v) == before
    assert not res.exists()


def test_synth_refuses_user_files(rendered, tmp_path):
    """make videos OUT=<a user's folder>: refused, every file left as it was."""
    v = _user_copy(rendered, tmp_path)
    before = _files(v)
    run = _make("videos", f"OUT={v}", "SYNTH_ARGS=--no-render --duration 1")
    assert run.returncode != 0
    lines = _errors(run.stderr)
    assert lines == [f"error: {v}: holds 2 video(s), 2 sidecar(s) (e.g. JN1_w28_xi70.json); "
                     "the virtual tank writes only into a new or empty folder, never over files "
                     "it did not make: choose another folder (make videos OUT=<new dir>, or "
                     "python -m pipeline.synth --out <new dir>) or empty this one"]
    assert _files(v) == before


# ---------------------------------------------------------------- the environment
def _read_only(folder: Path):
    """Popen prefix that makes ``folder`` read-only for the command (a read-only tmpfs
    mounted over it in a user namespace when running as root, else chmod)."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        folder.chmod(0o555)
        return []
    probe = subprocess.run(["unshare", "-rm", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("root without user namespaces: no way to make a folder read-only")
    return ["unshare", "-rm", "sh", "-c", f'mount -t tmpfs -o ro none "{folder}" && exec "$@"',
            "sh"]


def test_read_only_results_folder(folder, tmp_path):
    """Preflight: a folder problem (exit 2) naming the folder; a stage run anyway: one
    line naming the file it was writing, exit 1, no traceback."""
    v, _ = _copy(folder, tmp_path)
    tracks = tmp_path / "tracks"
    _tracks_from_truth(v, tracks, "JN1_w28_xi70")
    out = tmp_path / "ro"
    prefix = _read_only(out)
    cmd = [sys.executable, "-m", "pipeline", "check", "--videos", str(v), "--results", str(out)]
    run = subprocess.run([*prefix, *cmd], cwd=REPO, env=ENV, capture_output=True, text=True)
    lines = _errors(run.stderr)
    assert run.returncode == 2 and any(ln.startswith(f"error: {out}: cannot write (")
                                       for ln in lines), run.stderr
    cmd = [sys.executable, "-m", "pipeline.estimation", "--tracks", str(tracks), "--videos",
           str(v), "--out", str(out / "states")]
    run = subprocess.run([*prefix, *cmd], cwd=REPO, env=ENV, capture_output=True, text=True)
    assert run.returncode == 1 and "Traceback" not in run.stderr
    assert _errors(run.stderr) == [
        f"error: {out / 'states' / 'JN1_w28_xi70.csv'}: cannot write "
        f"({'Read-only file system' if prefix else 'Permission denied'}); make the folder "
        "writable or pass RESULTS=<dir> (a writable folder), then rerun"] or (
        # the states folder could not even be made
        _errors(run.stderr)[0].startswith(f"error: {out / 'states'}")), run.stderr


def _limit_file_size(nbytes: int):
    import resource

    def preexec():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write fails (EFBIG) instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
    return preexec


def test_disk_full_one_line_naming_the_file(folder, tmp_path):
    """A write that runs out of room (RLIMIT_FSIZE stands in for a full disk): one line
    naming the file being written, exit 1, no traceback, no partial or temporary file."""
    v, _ = _copy(folder, tmp_path)
    tracks, out = tmp_path / "tracks", tmp_path / "out"
    _tracks_from_truth(v, tracks, "JN1_w28_xi70")
    args = ["pipeline.estimation", "--tracks", str(tracks), "--videos", str(v),
            "--out", str(out)]
    target = out / "JN1_w28_xi70.csv"
    run = subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=ENV, capture_output=True,
                         text=True, preexec_fn=_limit_file_size(2000))
    assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr
    lines = _errors(run.stderr)
    assert len(lines) == 1 and lines[0].startswith(f"error: {target}: cannot write, disk full")
    assert not target.exists()
    _no_temp_files(out)


@pytest.mark.parametrize("exc, words", [
    (OSError(errno.ENOSPC, "No space left on device", "r/model_vs_paper.md"),
     "r/model_vs_paper.md: cannot write, disk full (No space left on device)"),
    (OSError(errno.EROFS, "Read-only file system", "r/gap/diagnosis.json"),
     "r/gap/diagnosis.json: cannot write (Read-only file system); make the folder writable"),
    (OSError(errno.ENOSPC, "No space left on device"), "(file unknown): cannot write, disk"),
    (KeyboardInterrupt(), "interrupted (Ctrl-C)"),
    (PipelineError("v/a.json: key 'omega' missing; add it"), "v/a.json: key 'omega' missing"),
])
def test_run_main_one_line_per_error(capsys, exc, words):
    """Every python -m entry point (model.paper, gap, ...) ends in run_main: one line."""
    from pipeline.io import run_main

    def main():
        raise exc

    with pytest.raises(SystemExit) as stop:
        run_main(main)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"error: {words}"), err
    assert stop.value.code == {OSError: 1, KeyboardInterrupt: 130, PipelineError: 2}[type(exc)]


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] != "Z"
    except (OSError, IndexError):
        return False


def test_ctrl_c_stops_the_virtual_tank_at_once(tmp_path):
    """SIGINT while the workers render: exit 130 with one line, the workers stopped, no
    temporary video left, the folder marked unfinished."""
    out = tmp_path / "v"
    args = ["pipeline.synth", "--out", str(out), "--joints", "JN1", "--omegas", "20,24",
            "--xi", "70", "--width", "320", "--height", "256", "--duration", "2",
            "--workers", "2"]
    proc = subprocess.Popen([sys.executable, "-m", *args], cwd=REPO, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not list(out.glob(".*.tmp.mp4")):
        time.sleep(0.02)
    assert proc.poll() is None, "finished before a worker started a video"
    children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children")
    workers = [int(p) for p in children.read_text().split()] if children.exists() else []
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    for pid in workers:  # terminated with their parent, not left rendering the queue
        deadline = time.time() + 20
        while time.time() < deadline and _alive(pid):
            time.sleep(0.05)
        assert not _alive(pid), pid
    assert err.strip().splitlines() == [
        "error: interrupted (Ctrl-C); finished files are kept, nothing half-written; rerun to "
        "complete"]
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]
    # the same command finishes it (tests/test_synth_folder.py checks the resumed files)
    assert (out / "truth" / ".making.json").exists()


def test_ctrl_c_in_a_stage_one_line(folder, tmp_path):
    """SIGINT to the estimation stage between trials: exit 130, one line, no traceback,
    every states file that exists complete."""
    v, _ = _copy(folder, tmp_path)
    tracks, out = tmp_path / "tracks", tmp_path / "out"
    for k in range(8):
        tid = "JN1_w28_xi70" if k % 2 == 0 else "JN2_w20_xi70"
        _tracks_from_truth(v, tracks, tid)
        if k > 1:
            shutil.copy(tracks / f"{tid}.csv", tracks / f"{tid}_r{k}.csv")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.estimation", "--tracks",
                             str(tracks), "--videos", str(v), "--out", str(out)], cwd=REPO,
                            env=ENV, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not any(out.glob("*.csv")):
        time.sleep(0.02)
    assert proc.poll() is None, "finished before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert _errors(err)[-1].startswith("error: interrupted (Ctrl-C)")
    assert len(list(out.glob("*.csv"))) < 8
    for p in out.glob("*.csv"):
        assert read_csv(p).shape[0] > 10 and (out / f"{p.stem}.json").exists()
    _no_temp_files(out)
