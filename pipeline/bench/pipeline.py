"""Whole-pipeline benchmark -> ``results/bench/pipeline.json``.

Everything runs in a fresh clone of this checkout's committed ``HEAD`` (a temporary
folder), as a new user would start:

``venv_seconds``
    ``make venv`` (a new venv, ``pip install -e .[dev]``); ``--venv reuse`` links this
    checkout's venv instead (not timed, ``null``).
``videos_seconds``
    ``make videos``: the default 48-trial virtual-tank folder (``--synth-args`` makes
    another, e.g. ``"--quick"`` to prove the benchmark on 3 short trials).
``make_all_seconds``
    ``make all`` on those videos into an empty results folder (goal <= 600 s on 2
    cores, on a quiet machine: ``load_average`` records how quiet it was).
``rerun_one_sidecar_over_full``
    after touching one validation trial's sidecar, the rerun's wall time over the full
    run's (goal <= 0.1).
``peak_rss_mb``
    the largest resident set of any process of the ``make`` runs.
``dask``
    the per-trial stages of ``--dask-trials`` trials (a spread over the folder), once as
    ``make -jN trials`` and once through :mod:`pipeline.cluster` on a local cluster
    (``dask scheduler`` and N ``dask worker`` processes of one thread on 127.0.0.1,
    started before the clock starts, as an existing cluster is; one trial tracked first,
    untimed, so that neither run fills numba's kernel cache): ``throughput_ratio`` is
    the Dask run's trials per second over Make's (goal >= 0.9), ``identical`` says
    whether the two wrote the same tracks and states (provenance lines aside).
"""

from __future__ import annotations

import argparse
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from pipeline.io import atomic_write_json, provenance

GOALS = {"make_all_seconds": 600.0, "rerun_one_sidecar_over_full": 0.1}
DASK_GOAL = 0.9
PROJECT = Path(__file__).resolve().parents[2]


def _run(args: list[str], cwd: Path) -> tuple[float, int]:
    """Wall seconds and exit status of a command (its output's tail shown on failure)."""
    t0 = time.perf_counter()
    proc = subprocess.run(args, cwd=cwd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.stderr.write(f"$ {shlex.join(args)}  (exit {proc.returncode})\n"
                         + proc.stdout[-3000:] + proc.stderr[-3000:])  # fmt: skip
    return dt, proc.returncode


def _make(clone: Path, *args: str) -> tuple[float, int]:
    return _run(["make", "--no-print-directory", *args], clone)


def fresh_clone(dest: Path, venv: str) -> tuple[Path, float | None]:
    """Clone this checkout's HEAD into ``dest``; then build or link its venv.

    ``reuse`` links this checkout's venv and dates the clone's ``pyproject.toml`` before
    the venv's stamp, so that Make does not rebuild the shared venv.
    """
    clone = dest / "clone"
    subprocess.run(["git", "clone", "--quiet", str(PROJECT), str(clone)], check=True)
    if venv == "reuse":
        stamp = PROJECT / ".venv" / ".installed"
        (clone / ".venv").symlink_to(PROJECT / ".venv")
        old = stamp.stat().st_mtime - 60
        os.utime(clone / "pyproject.toml", (old, old))
        return clone, None
    dt, rc = _make(clone, "venv")
    if rc != 0:
        raise SystemExit("make venv failed in the fresh clone (see above)")
    return clone, dt


def _subset(videos: Path, n: int, dest: Path) -> list[str]:
    """Links to ``n`` trials spread evenly over ``videos`` (video + sidecar) in ``dest``."""
    from pipeline.contract import VIDEO_SUFFIXES

    stems = {p.stem for p in videos.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES}
    ids = sorted(p.stem for p in videos.glob("*.json") if p.stem in stems)
    if n < len(ids):
        ids = [ids[round(i * (len(ids) - 1) / max(n - 1, 1))] for i in range(n)]
    dest.mkdir(parents=True)
    for tid in ids:
        for f in videos.glob(f"{tid}.*"):
            (dest / f.name).symlink_to(f)
    return ids


def _bodies(results: Path) -> dict[str, str]:
    out = {}
    for p in sorted((results / "tracks").glob("*.csv")) + sorted(
            (results / "states").glob("*.csv")):  # fmt: skip
        lines = p.read_text().splitlines(True)
        out[f"{p.parent.name}/{p.name}"] = "".join(ln for ln in lines if not ln.startswith("#"))
    return out


def _start_cluster(clone: Path, workers: int, tmp: Path) -> tuple[list, Path]:
    bin_dir = clone / ".venv" / "bin"
    sched = tmp / "scheduler.json"
    log = open(tmp / "dask.log", "ab")  # noqa: SIM115 - closed with the processes
    # the cluster imports the clone's code, whatever the venv's editable install names
    env = {**os.environ, "PYTHONPATH": str(clone)}
    procs = [subprocess.Popen([str(bin_dir / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file", str(sched)],
                              stdout=log, stderr=log, cwd=tmp, env=env)]  # fmt: skip
    deadline = time.monotonic() + 120
    while not sched.is_file():
        if time.monotonic() > deadline or procs[0].poll() is not None:
            raise SystemExit(f"dask scheduler did not start; see {tmp / 'dask.log'}")
        time.sleep(0.2)
    for i in range(workers):
        procs.append(subprocess.Popen(
            [str(bin_dir / "dask"), "worker", "--nthreads", "1", "--nworkers", "1",
             "--no-dashboard", "--death-timeout", "60", "--local-directory",
             str(tmp / f"worker{i}"), "--scheduler-file", str(sched)],
            stdout=log, stderr=log, cwd=tmp, env=env))  # fmt: skip
    from distributed import Client

    with Client(scheduler_file=str(sched), timeout=60) as client:
        client.wait_for_workers(workers, timeout=300)
    return procs, sched


def _stop(procs: list) -> None:
    for p in procs[1:] + procs[:1]:
        if p.poll() is None:
            p.terminate()
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def dask_vs_make(clone: Path, videos: Path, n_trials: int, workers: int, tmp: Path) -> dict:
    """The per-trial stages of a subset, by ``make -jN trials`` and on a local Dask cluster."""
    sub = tmp / "subset"
    ids = _subset(videos, n_trials, sub)
    # neither run pays for the other's warm-up: numba's kernel cache is filled and the
    # videos read once, untimed, by tracking one trial first
    _subset(sub, 1, tmp / "warm")
    _make(clone, "trials", f"VIDEOS={tmp / 'warm'}", f"RESULTS={tmp / 'warm_results'}")
    for f in sub.iterdir():
        f.read_bytes()
    t_make, rc_make = _make(clone, f"-j{workers}", "trials", f"VIDEOS={sub}",
                            f"RESULTS={tmp / 'by_make'}")  # fmt: skip
    procs, sched = _start_cluster(clone, workers, tmp)
    try:
        t_dask, rc_dask = _run([str(clone / ".venv" / "bin" / "python"), "-m",
                                "pipeline.cluster", "--videos", str(sub), "--results",
                                str(tmp / "by_dask"), "--scheduler", str(sched)],
                               clone)  # fmt: skip
    finally:
        _stop(procs)
    a, b = _bodies(tmp / "by_make"), _bodies(tmp / "by_dask")
    ratio = t_make / t_dask
    return {"trials": ids, "n_trials": len(ids), "workers": workers,
            "make_seconds": t_make, "make_exit": rc_make,
            "dask_seconds": t_dask, "dask_exit": rc_dask,
            "throughput_ratio": ratio, "goal": DASK_GOAL, "pass": ratio >= DASK_GOAL,
            "identical": bool(a) and a == b, "files_compared": len(a),
            "note": f"subset of {len(ids)} trials; cluster start-up and a one-trial "
                    f"warm-up (numba cache, page cache) not timed"}  # fmt: skip


def run(venv: str = "build", synth_args: str = "", dask_trials: int = 8, workers: int = 2,
        keep: Path | None = None) -> dict:  # fmt: skip
    """Every measurement of the module docstring, in a fresh clone; returns the record."""
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_pipeline_") as tmp_name:
        tmp = keep or Path(tmp_name)
        tmp.mkdir(parents=True, exist_ok=True)
        clone, venv_s = fresh_clone(tmp, venv)
        revision = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=clone,
                                  capture_output=True, text=True).stdout.strip()  # fmt: skip
        make_vars = [f"WORKERS={workers}"]
        videos_s, rc = _make(clone, "videos", *make_vars,
                             *([f"SYNTH_ARGS={synth_args}"] if synth_args else []))  # fmt: skip
        if rc != 0:
            raise SystemExit("make videos failed in the fresh clone (see above)")
        full, rc_all = _make(clone, "all", *make_vars)
        side = sorted(p for p in (clone / "videos").glob("*.json") if "w28_xi70" not in p.name)[0]
        time.sleep(1.1)
        os.utime(side)
        rerun, rc_rerun = _make(clone, "all", *make_vars)
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        dask = dask_vs_make(clone, clone / "videos", dask_trials, workers, tmp / "dask")
        n_videos = len(list((clone / "videos").glob("*.json")))
    out = {"venv_seconds": venv_s, "venv": venv, "videos_seconds": videos_s,
           "n_trials": n_videos, "synth_args": synth_args,
           "make_all_seconds": full, "make_all_exit": rc_all, "rerun_seconds": rerun,
           "rerun_exit": rc_rerun, "rerun_one_sidecar_over_full": rerun / full,
           "touched": side.name, "peak_rss_mb": rss, "workers": workers,
           "cpu_count": os.cpu_count(), "load_average": list(load),
           "dask": dask, "goals": {**GOALS, "dask.throughput_ratio": DASK_GOAL},
           "clone_revision": revision}  # fmt: skip
    out["pass"] = {k: out[k] <= g for k, g in GOALS.items()}
    out["pass"]["dask.throughput_ratio"] = dask["pass"]
    out["provenance"] = provenance(synth_args=synth_args, venv=venv)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.pipeline",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--venv", choices=("build", "reuse"), default="build",
                    help="build the clone's venv (timed) or link this checkout's "
                         "(default: %(default)s)")
    ap.add_argument("--synth-args", default="",
                    help="SYNTH_ARGS for the clone's `make videos` (default: the 48-trial set)")
    ap.add_argument("--dask-trials", type=int, default=8,
                    help="trials of the Dask-against-Make comparison (default: %(default)s)")
    ap.add_argument("--workers", type=int, default=2,
                    help="WORKERS of the runs, Dask workers and make -j (default: %(default)s)")
    ap.add_argument("--keep", type=Path, default=None,
                    help="work in this folder and keep it (default: a temporary one)")
    ap.add_argument("--out", default="results/bench/pipeline.json")
    args = ap.parse_args(argv)
    res = run(args.venv, args.synth_args, args.dask_trials, args.workers, args.keep)
    atomic_write_json(args.out, res)
    print({k: res[k] for k in (*GOALS, "venv_seconds", "videos_seconds", "peak_rss_mb")},
          {k: res["dask"][k] for k in ("throughput_ratio", "identical", "n_trials")})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
