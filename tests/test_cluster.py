"""Per-trial stages on a real Dask cluster (``dask scheduler`` + two ``dask worker``).

The cluster runs on 127.0.0.1 in subprocesses; its results are compared with the stage
CLIs run in this process on the same trials (the commands ``make trials`` runs), and a
truncated video is retried once, then reported.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import cluster

BIN = Path(sys.executable).parent


def _body(path: Path) -> str:
    """A CSV without its provenance lines."""
    return "".join(ln for ln in path.read_text().splitlines(True) if not ln.startswith("#"))


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.fixture(scope="module")
def scheduler_file(tmp_path_factory):
    """A scheduler and two one-thread workers on 127.0.0.1; stopped after the module."""
    if shutil.which("make") is None or not (BIN / "dask").is_file():
        pytest.skip("needs make and the dask command line")
    tmp = tmp_path_factory.mktemp("dask")
    sched = tmp / "scheduler.json"
    procs: list[subprocess.Popen] = []
    logs = []

    def start(args: list[str], name: str) -> None:
        log = open(tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed in the finaliser
        logs.append(log)
        # the workers import this checkout (the one under test), whatever the venv's
        # editable install points at
        env = {**os.environ, "PYTHONPATH": str(cluster.project_dir())}
        procs.append(subprocess.Popen([str(BIN / "dask"), *args], stdout=log, stderr=log,
                                      cwd=tmp, env=env))  # fmt: skip

    try:
        start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
               "--scheduler-file", str(sched)], "scheduler")  # fmt: skip
        deadline = time.monotonic() + 120
        while not sched.is_file():
            if time.monotonic() > deadline or procs[0].poll() is not None:
                pytest.fail(f"dask scheduler did not start: {(tmp / 'scheduler.log').read_text()}")
            time.sleep(0.2)
        for i in range(2):
            start(["worker", "--nthreads", "1", "--nworkers", "1", "--no-dashboard",
                   "--death-timeout", "60", "--local-directory", str(tmp / f"w{i}"),
                   "--scheduler-file", str(sched)], f"worker{i}")  # fmt: skip
        yield sched
    finally:
        _stop(procs[1:])
        _stop(procs[:1])
        for log in logs:
            log.close()


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Two rendered trials (2 s at 320x256): the identification one and a validation one."""
    from pipeline.synth.generate import RenderSettings, make_folder
    from pipeline.synth.trials import quick_trials

    out = tmp_path_factory.mktemp("cluster_videos")
    make_folder(quick_trials(seed=3)[:2], out, settings=RenderSettings(width=320, height=256),
                workers=1, max_duration_s=2.0, progress=False)
    return out


@pytest.fixture(scope="module")
def client(scheduler_file, folder):
    from distributed import Client

    c = Client(scheduler_file=str(scheduler_file), timeout=60)
    c.wait_for_workers(2, timeout=180)
    yield c
    c.close()


@pytest.fixture(scope="module")
def cluster_run(client, folder, scheduler_file, tmp_path_factory):
    """``python -m pipeline.cluster`` on the folder, run twice (the second finds all done)."""
    results = tmp_path_factory.mktemp("cluster_results")
    args = ["--videos", str(folder), "--results", str(results),
            "--scheduler", str(scheduler_file)]  # fmt: skip
    first = cluster.main(args)
    stamps = {p: p.stat().st_mtime_ns for p in results.rglob("*.csv")}
    outcomes = cluster.run_trials(sorted(p.stem for p in folder.glob("*.mp4")), folder,
                                  results, client)  # fmt: skip
    return results, first, stamps, outcomes


def test_cluster_matches_a_local_run(cluster_run, folder, tmp_path):
    from pipeline.estimation.cli import main as estimation_main
    from pipeline.vision.cli import main as vision_main

    results, first, stamps, rerun = cluster_run
    assert first == 0
    ids = sorted(p.stem for p in folder.glob("*.mp4"))
    local = tmp_path / "local"
    for tid in ids:  # the commands of the Makefile's per-trial rules, in this process
        assert vision_main(["--videos", str(folder), "--out", str(local / "tracks"), tid]) == 0
        assert estimation_main(["--tracks", str(local / "tracks"), "--videos", str(folder),
                                "--out", str(local / "states"), tid]) == 0  # fmt: skip
    for stage in ("tracks", "states"):
        for tid in ids:
            assert _body(results / stage / f"{tid}.csv") == _body(local / stage / f"{tid}.csv")
            assert (results / stage / f"{tid}.json").is_file()
    # the rerun finds every trial up to date and rewrites nothing
    assert [(o.trial_id, o.status) for o in rerun] == [(t, "up to date") for t in ids]
    assert {p: p.stat().st_mtime_ns for p in results.rglob("*.csv")} == stamps


def test_failed_trial_is_retried_once_then_reported(cluster_run, folder, scheduler_file,
                                                    tmp_path, capsys):  # fmt: skip
    results, *_ = cluster_run
    videos = tmp_path / "videos"
    shutil.copytree(folder, videos)  # copy2 keeps the times: the good trial stays up to date
    res = tmp_path / "results"
    shutil.copytree(results, res)
    ids = sorted(p.stem for p in videos.glob("*.mp4"))
    bad, good = ids[0], ids[1]
    video = videos / f"{bad}.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    rc = cluster.main(["--videos", str(videos), "--results", str(res),
                       "--scheduler", str(scheduler_file)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1, err
    assert f"warning: {bad}: attempt 1 failed" in err
    assert f"error: {video}:" in err  # the stage's own line, naming the file
    assert f"1 failed after 2 attempt(s): {bad}" in err
    assert not (res / "tracks" / f"{bad}.csv").exists()
    for stage in ("tracks", "states"):
        assert _body(res / stage / f"{good}.csv") == _body(results / stage / f"{good}.csv")


def test_trial_task_reports_a_project_the_worker_cannot_see(tmp_path):
    out = cluster.trial_task("JN1_w22_xi10", "videos", "results", str(tmp_path / "nowhere"))
    assert out["status"] == "failed"
    assert "shared folder" in out["stderr"] and "Makefile" in out["stderr"]


def test_paths_are_given_to_make_as_the_caller_means_them(tmp_path):
    project = tmp_path / "proj"
    (project / "sub").mkdir(parents=True)
    assert cluster.path_for_make("videos", project, cwd=project) == "videos"
    assert cluster.path_for_make("/data/v", project, cwd=project / "sub") == "/data/v"
    assert cluster.path_for_make("v", project, cwd=project / "sub") == os.path.join("sub", "v")


def test_no_scheduler_is_one_line_naming_the_fix(monkeypatch, capsys):
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    assert cluster.main(["--no-preflight", "--videos", "nowhere", "JN1_w22_xi10"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: no Dask scheduler given") and "\n" not in err
