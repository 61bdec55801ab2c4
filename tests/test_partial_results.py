"""Partial results, loudly: one bad trial among three is listed (table 5's status column,
the report's first section, ``python -m pipeline status``'s exit code) and the other two
go through validation and the report unchanged; no output of the bad trial survives."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.estimation.cli import main as estimation_main
from pipeline.identification.cli import main as ident_main
from pipeline.io import atomic_write_csv, atomic_write_json, read_csv
from pipeline.report.cli import main as report_main
from pipeline.status import main as status_main
from pipeline.synth.generate import RenderSettings, make_folder
from pipeline.synth.trials import TrialSpec
from pipeline.vision.cli import main as vision_main

IDENT, BAD, OTHER = "JN1_w28_xi70", "JN1_w22_xi10", "JN2_w20_xi70"
NUMBERS = ["f_tail", "dVx", "dVy", "dV", "dVx_norm", "dVy_norm", "dV_norm",
           "steady_speed_measured", "steady_speed_model"]


def _tracks_from_truth(videos: Path, tracks: Path, tid: str, seed: int = 0) -> None:
    """A clean track of the trial's truth with 1 mm of noise (the tracking stage's output)."""
    truth = read_csv(videos / "truth" / f"{tid}.csv")
    df = pd.DataFrame({"t": truth.t, "x0": truth.x0, "y0": truth.y0, "theta0": truth.theta0,
                       "xt": truth.xt, "yt": truth.yt, "quality": "ok"})
    rng = np.random.default_rng(seed)
    for c in ("x0", "y0", "xt", "yt"):
        df[c] += rng.normal(0, 0.001, len(df))
    atomic_write_csv(tracks / f"{tid}.csv", df)


def _validate(videos: Path, res: Path) -> int:
    return report_main(["validate", "--states", str(res / "states"), "--videos", str(videos),
                        "--params", str(res / "identification" / "params.json"),
                        "--out", str(res / "validation"), "--curve-frequencies", "2.0"])


def _report(videos: Path, res: Path) -> int:
    return report_main(["report", "--validation", str(res / "validation"), "--params",
                        str(res / "identification" / "params.json"), "--videos", str(videos),
                        "--figures", str(res / "figures"), "--out", str(res / "report.md"),
                        "--gap-section", str(res / "gap" / "report_section.md")])


def _status(videos: Path, res: Path, capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = status_main(["--videos", str(videos), "--results", str(res)])
    return rc, capsys.readouterr().out.strip().splitlines()


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    """Three trials (sidecars and truth, tracks made from the truth) through estimation,
    identification, validation and the report, all passing."""
    root = tmp_path_factory.mktemp("partial")
    videos, res = root / "videos", root / "results"
    specs = [TrialSpec(trial_id=t, joint=j, omega=w, xi_deg=x, seed=k)
             for k, (t, j, w, x) in enumerate([(IDENT, "JN1", 28, 70.0), (BAD, "JN1", 22, 10.0),
                                               (OTHER, "JN2", 20, 70.0)])]
    make_folder(specs, videos, settings=RenderSettings(width=320, height=256), workers=1,
                render=False, max_duration_s=6.0, progress=False)
    for s in specs:
        _tracks_from_truth(videos, res / "tracks", s.trial_id)
    assert estimation_main(["--tracks", str(res / "tracks"), "--videos", str(videos),
                            "--out", str(res / "states")]) == 0
    assert ident_main(["--states", str(res / "states"), "--videos", str(videos), "--out",
                       str(res / "identification" / "params.json"), "--free", "cd3", "cma",
                       "--max-nfev", "8"]) in (0, 1)
    assert _validate(videos, res) == 0
    assert _report(videos, res) == 0
    return root


def _copy(good_run: Path, tmp_path: Path) -> tuple[Path, Path]:
    shutil.copytree(good_run, tmp_path / "run", symlinks=True)
    return tmp_path / "run" / "videos", tmp_path / "run" / "results"


# each case breaks trial BAD after the good run the way a user's rerun would
def _tracks_fail(videos: Path, res: Path, capsys) -> None:
    # the video is replaced by something that is not one: the tracking stage fails and,
    # as under `make -k`, the estimation stage is not run again, so old states stay
    (videos / f"{BAD}.mp4").write_bytes(b"this is not a video\n" * 50)
    assert vision_main(["--videos", str(videos), "--out", str(res / "tracks"), BAD]) == 1
    err = capsys.readouterr().err
    assert f"{BAD}.mp4" in err
    assert (res / "tracks" / f"{BAD}.error").is_file()
    assert not (res / "tracks" / f"{BAD}.csv").exists()
    assert (res / "states" / f"{BAD}.csv").is_file()


def _estimation_fails(videos: Path, res: Path, capsys) -> None:
    (res / "tracks" / f"{BAD}.csv").write_text("t,x0\n0,nan\n")
    assert estimation_main(["--tracks", str(res / "tracks"), "--videos", str(videos),
                            "--out", str(res / "states"), BAD]) == 1
    record = (res / "states" / f"{BAD}.error").read_text()
    assert record.count("\n") == 1 and f"{BAD}.csv" in record
    assert not (res / "states" / f"{BAD}.csv").exists()
    assert not (res / "states" / f"{BAD}.json").exists()


def _sidecar_breaks(videos: Path, res: Path, capsys) -> None:
    path = videos / f"{BAD}.json"
    data = json.loads(path.read_text())
    data["omega"] = -22
    path.write_text(json.dumps(data))


def _states_missing(videos: Path, res: Path, capsys) -> None:
    (res / "states" / f"{BAD}.csv").unlink()
    (res / "states" / f"{BAD}.json").unlink()


def _tracks_changed(videos: Path, res: Path, capsys) -> None:
    # new tracks (another noise draw) without new states: the states are of old tracks
    _tracks_from_truth(videos, res / "tracks", BAD, seed=7)


def _no_tail_beat(videos: Path, res: Path, capsys) -> None:
    states = read_csv(res / "states" / f"{BAD}.csv")
    states["f_tail"] = np.nan
    atomic_write_csv(res / "states" / f"{BAD}.csv", states)
    summary = json.loads((res / "states" / f"{BAD}.json").read_text())
    # what the estimation writes when the tail beat is unavailable: no frequency at all
    summary["f_tail_mean"] = summary["f_tail_drive"] = None
    summary["tail_beat"] = {"available": False,
                            "reason": "only 9 of 91 frames have a fin-tip lateral position"}
    atomic_write_json(res / "states" / f"{BAD}.json", summary)


CASES = {
    "tracks_fail": (_tracks_fail, "stale", ["tracks failed", f"{BAD}.mp4"]),
    "estimation_fails": (_estimation_fails, "estimation", [f"{BAD}.csv"]),
    "sidecar_breaks": (_sidecar_breaks, "stale", ["sidecar no longer loads", "omega"]),
    "states_missing": (_states_missing, "estimation", ["no states", "make states"]),
    "tracks_changed": (_tracks_changed, "stale", ["tracks changed", "rerun `make states`"]),
    "no_tail_beat": (_no_tail_beat, "experiment", ["no tail-beat frequency", "9 of 91"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_one_bad_trial_listed_the_others_validated(good_run, tmp_path, capsys, case):
    videos, res = _copy(good_run, tmp_path)
    before = read_csv(res / "validation" / "table5.csv").set_index("trial_id")
    assert (res / "validation" / "series" / f"{BAD}.csv").is_file()
    assert (before.status == "ok").all()
    breaks, stage, needles = CASES[case]
    breaks(videos, res, capsys)
    capsys.readouterr()

    # validation: exit 0 on the two trials that pass, one warning naming the stage
    assert _validate(videos, res) == 0
    err = capsys.readouterr().err
    warnings = [ln for ln in err.splitlines() if ln.startswith("warning")]
    assert len(warnings) == 1 and warnings[0].startswith("warning: validate: 1 of 3")
    assert f"{BAD} ({stage})" in warnings[0]
    table = read_csv(res / "validation" / "table5.csv").set_index("trial_id")
    assert sorted(table.index) == sorted([IDENT, BAD, OTHER])
    assert table.columns[-1] == "status"
    status = table.loc[BAD, "status"]
    assert status.startswith(f"failed: {stage}: ")
    for needle in needles:
        assert needle in status, (needle, status)
    assert table.loc[BAD, NUMBERS].isna().all()
    for tid in (IDENT, OTHER):  # the others' numbers are those of the good run
        assert table.loc[tid, "status"] == "ok"
        assert table.loc[tid, NUMBERS].tolist() == before.loc[tid, NUMBERS].tolist()
    series = res / "validation" / "series"
    assert not (series / f"{BAD}.csv").exists()
    assert (series / f"{IDENT}.csv").is_file() and (series / f"{OTHER}.csv").is_file()

    # the report: made, its first section names the failed trial, stage and reason
    assert _report(videos, res) == 0
    text = (res / "report.md").read_text()
    sections = [ln for ln in text.splitlines() if ln.startswith("## ")]
    assert sections[0] == "## Trial status"
    first = text.split("## Trial status", 1)[1].split("\n## ", 1)[0]
    assert "**1 of 3 trials failed**" in first
    listed = [ln for ln in first.splitlines() if ln.startswith(f"- `{BAD}`")]
    assert len(listed) == 1 and f"failed at **{stage}**: " in listed[0]
    assert needles[0] in first
    assert f"| {BAD} | failed ({stage}) |" in text

    # the status command: the one failed trial, exit 1
    rc, lines = _status(videos, res, capsys)
    assert rc == 1
    assert len(lines) == 1 and lines[0].startswith(f"failed: {BAD}: {stage}: ")


def test_all_good_status_and_report(good_run, capsys):
    videos, res = good_run / "videos", good_run / "results"
    rc, lines = _status(videos, res, capsys)
    assert rc == 0 and lines == []
    text = (res / "report.md").read_text()
    assert text.split("\n## ")[1].startswith("Trial status\n\nAll 3 trials passed")
    assert not list(res.rglob("*.error"))


def test_fixed_trial_passes_again(good_run, tmp_path, capsys):
    """A rerun after the fix removes the failure record and the trial is used again."""
    videos, res = _copy(good_run, tmp_path)
    good = (res / "tracks" / f"{BAD}.csv").read_bytes()
    _estimation_fails(videos, res, capsys)
    assert _status(videos, res, capsys)[0] == 1
    (res / "tracks" / f"{BAD}.csv").write_bytes(good)
    assert estimation_main(["--tracks", str(res / "tracks"), "--videos", str(videos),
                            "--out", str(res / "states"), BAD]) == 0
    assert not (res / "states" / f"{BAD}.error").exists()
    assert _status(videos, res, capsys) == (0, [])
    # the same states as the good run's (the estimation is deterministic)
    a = read_csv(good_run / "results" / "states" / f"{BAD}.csv")
    pd.testing.assert_frame_equal(a, read_csv(res / "states" / f"{BAD}.csv"))


def test_identification_trial_failed_named_with_reason(good_run, tmp_path, capsys):
    videos, res = _copy(good_run, tmp_path)
    params = res / "identification" / "params.json"
    (res / "states" / f"{IDENT}.csv").unlink()
    (res / "states" / f"{IDENT}.json").unlink()
    capsys.readouterr()
    rc = ident_main(["--states", str(res / "states"), "--videos", str(videos), "--out",
                     str(params), "--free", "cd3"])
    err = capsys.readouterr().err
    assert rc == 2
    errors = [ln for ln in err.splitlines() if ln.startswith("error")]
    assert len(errors) == 1
    assert errors[0].startswith(f"error: no identification trial passed: {IDENT} failed at "
                                "estimation: ")
    assert "no states" in errors[0]
    assert not params.exists()  # old coefficients of a trial that now fails are gone
    # the other trials fail nothing but this stage: validation is refused (no params)
    assert _validate(videos, res) == 2


def test_coefficients_of_a_trial_that_now_fails_are_not_used(good_run, tmp_path, capsys):
    """params.json fitted on a trial that now fails (identification not rerun): validation
    and gap refuse it, and the old table 5 goes."""
    from pipeline.gap.cli import main as gap_main

    videos, res = _copy(good_run, tmp_path)
    (res / "tracks" / f"{IDENT}.csv").write_text("t,x0\n0,nan\n")
    assert estimation_main(["--tracks", str(res / "tracks"), "--videos", str(videos),
                            "--out", str(res / "states"), IDENT]) == 1
    capsys.readouterr()
    assert _validate(videos, res) == 2
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if ln.startswith("error")]
    assert len(line) == 1 and f"fitted on {IDENT}, which now fails at estimation" in line[0]
    assert "`make identify`" in line[0]
    assert not (res / "validation" / "table5.csv").exists()
    assert not list((res / "validation" / "series").glob("*.csv"))
    rc = gap_main(["--states", str(res / "states"), "--videos", str(videos), "--params",
                   str(res / "identification" / "params.json"), "--out", str(res / "gap")])
    assert rc == 2 and f"fitted on {IDENT}" in capsys.readouterr().err


def test_other_trial_failing_does_not_stop_identification(good_run, tmp_path, capsys):
    videos, res = _copy(good_run, tmp_path)
    _states_missing(videos, res, capsys)
    capsys.readouterr()
    out = tmp_path / "p.json"
    rc = ident_main(["--states", str(res / "states"), "--videos", str(videos), "--out",
                     str(out), "--free", "cd3", "--max-nfev", "3"])
    err = capsys.readouterr().err
    assert rc in (0, 1) and out.is_file()
    assert json.loads(out.read_text())["experiments"] == [IDENT]
    warnings = [ln for ln in err.splitlines() if ln.startswith("warning: identification:")]
    assert len(warnings) == 1 and f"{BAD} (estimation)" in warnings[0]


def test_gap_needs_two_passing_trials_and_drops_its_old_diagnosis(good_run, tmp_path, capsys):
    from pipeline.gap.cli import main as gap_main

    videos, res = _copy(good_run, tmp_path)
    gap = res / "gap"
    gap.mkdir()
    (gap / "diagnosis.json").write_text("{}")
    (gap / "report_section.md").write_text("old\n")
    _states_missing(videos, res, capsys)
    (res / "states" / f"{OTHER}.csv").unlink()
    capsys.readouterr()
    rc = gap_main(["--states", str(res / "states"), "--videos", str(videos), "--params",
                   str(res / "identification" / "params.json"), "--out", str(gap)])
    err = capsys.readouterr().err
    assert rc == 2
    assert "1 trial(s) passed (2 failed)" in err
    assert not (gap / "diagnosis.json").exists() and not (gap / "report_section.md").exists()


def test_video_without_sidecar_is_listed(good_run, tmp_path, capsys):
    videos, res = _copy(good_run, tmp_path)
    (videos / "JN3_w24_xi10.MP4").write_bytes(b"\0" * 100)
    rc, lines = _status(videos, res, capsys)
    assert rc == 1
    assert lines == [f"failed: JN3_w24_xi10: input: {videos / 'JN3_w24_xi10.MP4'}: no sidecar; "
                     "write JN3_w24_xi10.json next to it (see CONTRACT.md, 'Sidecar')"]


def test_failure_record_is_one_line_and_not_rewritten_when_unchanged(tmp_path):
    from pipeline.status import read_failure, record_failure

    record_failure(tmp_path, "T", "error: a.csv: broken\n  second line; fix it")
    path = tmp_path / "T.error"
    assert path.read_text() == "a.csv: broken second line; fix it\n"
    old = path.stat().st_mtime_ns
    os.utime(path, ns=(old - 10**9, old - 10**9))
    record_failure(tmp_path, "T", "a.csv: broken second line; fix it")
    assert path.stat().st_mtime_ns == old - 10**9  # Make sees no new failure
    assert read_failure(tmp_path, "T") == "a.csv: broken second line; fix it"
    assert read_failure(tmp_path, "U") is None


def test_status_cli_through_the_entry_point(good_run, tmp_path):
    videos, res = _copy(good_run, tmp_path)
    _states_missing(videos, res, None)
    proc = subprocess.run([sys.executable, "-m", "pipeline", "status", "--videos", str(videos),
                           "--results", str(res)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stdout.startswith(f"failed: {BAD}: estimation: ")
    assert "1 of 3 trial(s) failed" in proc.stderr


REPO = Path(__file__).resolve().parents[1]
#: lighter aggregate settings than the default run (no bootstrap, two model-curve
#: frequencies, two iterations per gap candidate): the same stages and files, in minutes
QUICK_MAKE_ARGS = ["IDENT_ARGS=--bootstrap 0", "VALIDATE_ARGS=--curve-frequencies 1.6,2.4",
                   "GAP_ARGS=--max-nfev 2"]


def test_quick_folder_make_all_end_to_end(tmp_path):
    """`python -m pipeline.synth --quick` then `make all`: the report is written whatever
    fails, every failed trial is listed in it and in table 5, and the exit status says
    whether any trial failed (on this folder a blue-floor trial has its fin tip in 9 of
    91 frames: no tail-beat frequency)."""
    videos, res = tmp_path / "v", tmp_path / "r"
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "MPLBACKEND": "Agg"}
    subprocess.run([sys.executable, "-m", "pipeline.synth", "--quick", "--out", str(videos)],
                   check=True, capture_output=True, cwd=REPO, env=env, timeout=600)
    # a small measurement calibration (2 copies of 5 s): the route, not its precision
    floor_opts = tmp_path / "floor.yaml"
    floor_opts.write_text("calibration:\n  n_trials: 2\n  duration_s: 5.0\n")
    proc = subprocess.run(["make", "--no-print-directory", "all", f"VIDEOS={videos}",
                           f"RESULTS={res}", f"VENV={Path(sys.executable).parents[1]}",
                           *QUICK_MAKE_ARGS, f"MEASUREMENT_FLOOR_ARGS=--options {floor_opts}"],
                          capture_output=True, text=True, cwd=REPO, env=env,
                          timeout=1800)  # fmt: skip
    status = subprocess.run([sys.executable, "-m", "pipeline", "status", "--videos",
                             str(videos), "--results", str(res)], capture_output=True,
                            text=True, cwd=REPO, env=env, timeout=300)
    failed = [ln.split(": ")[1] for ln in status.stdout.splitlines()]
    assert status.returncode == (1 if failed else 0), status.stderr
    # make exits 2 when a recipe (here make all's, exit 1) fails
    assert (proc.returncode != 0) == bool(failed), proc.stderr[-3000:]
    table = read_csv(res / "validation" / "table5.csv").set_index("trial_id")
    assert len(table) == 3 and (res / "gap" / "diagnosis.json").is_file()
    assert sorted(table.index[table.status != "ok"]) == sorted(failed)
    assert table.loc[table.status == "ok", NUMBERS].notna().all().all()
    report = (res / "report.md").read_text()
    first = report.split("## Trial status", 1)[1].split("\n## ", 1)[0]
    assert report.index("## Trial status") < report.index("## Data")
    if failed:
        assert f"**{len(failed)} of 3 trials failed**" in first
        assert "make all: some trials failed" in proc.stderr
        for tid in failed:
            assert f"- `{tid}`" in first
            assert not (res / "validation" / "series" / f"{tid}.csv").exists()
    else:
        assert "All 3 trials passed" in first
    assert not list(res.rglob("*.tmp"))
