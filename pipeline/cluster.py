"""Per-trial stages on a Dask cluster: ``python -m pipeline.cluster``.

Tracking and estimation are independent per trial and take nearly all of a run's time;
a lab with hundreds of videos outgrows one machine there.  This module sends each
trial to the workers of an existing Dask cluster (``dask scheduler`` + ``dask worker``
on the lab's nodes, or dask-jobqueue on SLURM/PBS) over a folder that every node sees
at the same path.

A worker brings one trial up to date by running the project's own Makefile for that
trial's states (``make -C <project> <results>/states/<id>.csv VIDEOS=… RESULTS=…``):
the same recipes, the same up-to-date rule (tracks older than the video, sidecar or
stage source are remade, the rest is left alone, so a rerun is cheap), the same
``.DELETE_ON_ERROR`` clean-up and the same stage command lines as ``make trials``, hence
the same files, byte for byte.  A trial that fails (a stage's error, a lost worker) is
sent once more; if it fails again its stage's error lines are printed and the exit
status is 1: a trial is never dropped.  Ctrl-C cancels the queued trials and interrupts
the running ones (Make then removes their partial targets).

Pure core :func:`run_trials` (a ``dask.distributed.Client`` in, one
:class:`TrialOutcome` per trial out) and thin CLI :func:`main`.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import Field

from pipeline.options import OptionGroup, StageOptions, add_options_arguments, options_from_args
from pipeline.parallel import ENV_ADDRESS

#: environment of a Make run that a worker's own ``make`` must not inherit
_MAKE_ENV = ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES")
#: the Makefile's ``VENV`` default
DEFAULT_VENV = ".venv"


class RetryOptions(OptionGroup):
    """How often a failed trial is tried."""

    attempts: int = Field(2, ge=1, le=10,
                          description="tries per trial (2: a failed trial is retried once)")


class WorkerOptions(OptionGroup):
    """Waiting for and talking to the cluster's workers."""

    wait_s: float = Field(600.0, gt=0, description="seconds to wait for a first worker "
                                                   "(batch jobs may queue) before giving up")
    cancel_poll_s: float = Field(1.0, gt=0, le=60,
                                 description="seconds between a running trial's checks for "
                                             "Ctrl-C on the client")


class ClusterOptions(StageOptions):
    """Options of ``python -m pipeline.cluster``."""

    retry: RetryOptions = RetryOptions()
    workers: WorkerOptions = WorkerOptions()


@dataclass
class TrialOutcome:
    """What became of one trial: ``status`` is ``ran``, ``up to date`` or ``failed``."""

    trial_id: str
    status: str
    attempts: int
    returncode: int
    stdout: str = ""
    stderr: str = ""
    workers: list[str] = field(default_factory=list)

    @property
    def failed(self) -> bool:
        return self.status == "failed"


def project_dir() -> Path:
    """The project checkout whose Makefile the workers run (this package's parent)."""
    return Path(__file__).resolve().parents[1]


def path_for_make(path: str | os.PathLike, project: Path, cwd: Path | None = None) -> str:
    """``path`` as the project's Makefile sees it when run in ``project``.

    An absolute path stays as given; a relative one (relative to ``cwd``, the caller's
    folder) is rewritten relative to ``project``, unchanged when the caller runs in the
    project, as ``make all`` does: the stages then get the very arguments ``make trials``
    gives them, and write the same paths into their summaries.
    """
    p = os.fspath(path)
    cwd = Path.cwd() if cwd is None else cwd
    if os.path.isabs(p) or cwd.resolve() == project.resolve():
        return p
    return os.path.relpath(cwd / p, project)


def _clean_env() -> dict[str, str]:
    env = dict(os.environ)
    for key in _MAKE_ENV:
        env.pop(key, None)
    return env


def _mtimes(project: Path, results: str, trial_id: str) -> tuple:
    """Modification times of a trial's tracks and states (None when absent)."""
    out = []
    for stage in ("tracks", "states"):
        try:
            out.append((project / results / stage / f"{trial_id}.csv").stat().st_mtime_ns)
        except OSError:
            out.append(None)
    return tuple(out)


def _cancel_requested(event: Any) -> bool:
    try:
        return bool(event is not None and event.is_set())
    except Exception:  # noqa: BLE001 - scheduler gone: nobody is left to ask us to stop
        return False


def _cancel_event(name: str | None) -> Any:
    if name is None:
        return None
    try:
        from distributed import Event

        return Event(name)
    except Exception:  # noqa: BLE001 - not inside a worker (direct call): no Ctrl-C relay
        return None


def trial_task(trial_id: str, videos: str, results: str, project: str, *,
               venv: str = DEFAULT_VENV, make_vars: Sequence[str] = (),
               cancel: str | None = None, poll_s: float = 1.0,
               make: str = "make") -> dict[str, Any]:  # fmt: skip
    """Bring one trial's tracks and states up to date; runs on a worker.

    The venv's stamp is taken as up to date (``make -o``): the workers share one venv,
    which the client's ``make all`` builds; a changed ``pyproject.toml`` must not make
    every worker reinstall it at once.

    Returns ``{"status", "returncode", "stdout", "stderr", "worker"}``: ``up to date``
    when ``make`` left the trial's tracks and states as they were, ``ran`` when it
    rewrote them, ``failed`` (non-zero exit) or ``cancelled`` (the client set the Dask
    event ``cancel``; ``make`` got SIGINT and removed its partial targets).
    """
    import socket

    worker = socket.gethostname()
    try:
        from distributed import get_worker

        worker = get_worker().address
    except (ImportError, ValueError):
        pass
    res = {"worker": worker, "stdout": "", "stderr": ""}
    if not (Path(project) / "Makefile").is_file():
        return {**res, "status": "failed", "returncode": 1,
                "stderr": f"error: {project}/Makefile: not found on worker {worker}; fix: the "
                          f"workers must see the project, videos and results folders at the "
                          f"same paths as the client (a shared folder)\n"}  # fmt: skip
    target = f"{results}/states/{trial_id}.csv"
    # PREFLIGHT_DONE: the folder's preflight runs once, on the client, not per trial;
    # IDENT_IDS: only the aggregate rules read it, and it costs a Python start per parse
    base = [make, "--no-print-directory", "-C", project, "-o", f"{venv}/.installed",
            f"VIDEOS={videos}", f"RESULTS={results}", "PREFLIGHT_DONE=1",
            "IDENT_IDS="]  # fmt: skip
    if venv != DEFAULT_VENV:
        base.append(f"VENV={venv}")
    base.extend(make_vars)
    env = _clean_env()
    before = _mtimes(Path(project), results, trial_id)
    proc = subprocess.Popen([*base, "-s", target], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env,
                            process_group=0)  # fmt: skip
    event = _cancel_event(cancel)
    while True:
        try:
            out, err = proc.communicate(timeout=poll_s)
            break
        except subprocess.TimeoutExpired:
            if _cancel_requested(event):
                os.killpg(proc.pid, signal.SIGINT)
                out, err = proc.communicate()
                return {**res, "status": "cancelled", "returncode": proc.returncode,
                        "stdout": out, "stderr": err}  # fmt: skip
    if proc.returncode != 0:
        status = "failed"
    else:
        status = "up to date" if _mtimes(Path(project), results, trial_id) == before else "ran"
    return {**res, "status": status, "returncode": proc.returncode, "stdout": out,
            "stderr": err}  # fmt: skip


def _stage_lines(text: str) -> list[str]:
    """A failed Make run's lines without Make's own (``make: *** …``) ones."""
    return [ln for ln in text.splitlines()
            if ln.strip() and not ln.startswith(("make: ", "make[", "make:"))]  # fmt: skip


def _failure(trial_id: str, exc: BaseException) -> dict[str, Any]:
    first = str(exc).splitlines()[0] if str(exc) else ""
    return {"status": "failed", "returncode": -1, "stdout": "", "worker": "?",
            "stderr": f"error: {trial_id}: the cluster lost this trial ({type(exc).__name__}: "
                      f"{first}); fix: check the workers' logs (memory limit, node lost), "
                      f"then rerun (finished trials are not redone)\n"}  # fmt: skip


def run_trials(trial_ids: Sequence[str], videos: str | os.PathLike,
               results: str | os.PathLike, client: Any, *,
               options: ClusterOptions | None = None, project: Path | None = None,
               venv: str = DEFAULT_VENV, make_vars: Sequence[str] = (),
               log: Callable[[str], None] | None = None,
               progress: Any = None) -> list[TrialOutcome]:  # fmt: skip
    """Run each trial's tracking and estimation on ``client``'s workers.

    Parameters
    ----------
    trial_ids
        trials to bring up to date (video stems); sent in this order.
    videos, results
        the folders as ``make`` is given them (``VIDEOS=``, ``RESULTS=``); relative paths
        are taken relative to the current folder (see :func:`path_for_make`).
    client
        a connected ``dask.distributed.Client``.
    options
        retries and polling (:class:`ClusterOptions`).
    project
        the project checkout the workers run (default :func:`project_dir`).
    venv
        the Makefile's ``VENV`` (as given to ``make``).
    make_vars
        further ``NAME=VALUE`` variables of the caller's ``make`` the per-trial rules
        read (e.g. ``VISION_ARGS=--allow-fps-mismatch``).
    log
        called with each line of the trials' output as they finish (default: none).
    progress
        an object with ``update(n)`` (e.g. a tqdm bar), advanced once per finished trial.

    Returns
    -------
    list of TrialOutcome
        one per trial, in ``trial_ids`` order; a trial's ``stderr`` holds its stage's
        error lines when it failed on every attempt.

    Raises
    ------
    KeyboardInterrupt
        after the queued trials are cancelled and the running ones told to stop.
    """
    from distributed import Event, as_completed

    options = options or ClusterOptions()
    project = project or project_dir()
    emit = log or (lambda line: None)
    v, r = path_for_make(videos, project), path_for_make(results, project)
    run_id = uuid.uuid4().hex[:12]
    cancel = f"pipeline-cluster-cancel-{run_id}"
    event = Event(cancel, client=client)

    def submit(tid: str, attempt: int) -> Any:
        return client.submit(trial_task, tid, v, r, str(project), venv=venv,
                             make_vars=list(make_vars), cancel=cancel,
                             poll_s=options.workers.cancel_poll_s,
                             key=f"trial-{tid}-{attempt}-{run_id}", pure=False)  # fmt: skip

    meta = {}
    for tid in trial_ids:
        meta[submit(tid, 1)] = (tid, 1, [])
    done: dict[str, TrialOutcome] = {}
    pending = as_completed(list(meta))
    try:
        for fut in pending:
            tid, attempt, seen = meta.pop(fut)
            try:
                res = fut.result()
            except Exception as exc:  # noqa: BLE001 - a lost worker is a failed attempt
                res = _failure(tid, exc)
            seen = [*seen, res["worker"]]
            if res["status"] in ("failed", "cancelled") and attempt < options.retry.attempts:
                why = _failure_reason(res)
                emit(f"warning: {tid}: attempt {attempt} failed on {res['worker']} ({why}); "
                     f"trying again")  # fmt: skip
                nxt = submit(tid, attempt + 1)
                meta[nxt] = (tid, attempt + 1, seen)
                pending.add(nxt)
                continue
            status = "failed" if res["status"] == "cancelled" else res["status"]
            out = TrialOutcome(tid, status, attempt, res["returncode"], res["stdout"],
                               res["stderr"], seen)  # fmt: skip
            done[tid] = out
            _emit_outcome(out, emit, v, r)
            if progress is not None:
                progress.update(1)
    except KeyboardInterrupt:
        # the event stays set on the scheduler: a running trial sees it within
        # cancel_poll_s and interrupts its make, even after this client is gone
        event.set()
        client.cancel(list(meta))
        raise
    return [done[tid] for tid in trial_ids]


def _failure_reason(res: dict) -> str:
    """One line saying why a trial's attempt failed: its first ``error:`` line, else its
    stage's last line, else the exit status."""
    lines = _stage_lines(res["stderr"])
    return next((ln for ln in lines if ln.startswith("error:")),
                lines[-1] if lines else f"exit {res['returncode']}")


def _emit_outcome(out: TrialOutcome, emit: Callable[[str], None], v: str, r: str) -> None:
    """Pass a finished trial's output to ``emit``: its stdout lines, then its stage's
    stderr lines (for a failure without any, one line saying how to see why; ``v``, ``r``
    are the videos and results folders as given to ``make``)."""
    tid = out.trial_id
    for line in out.stdout.splitlines():
        emit(line)
    if out.failed:
        lines = _stage_lines(out.stderr) or [
            f"error: {tid}: make exited {out.returncode} without a message; fix: "
            f"run `make {r}/states/{tid}.csv VIDEOS={v} RESULTS={r}` to see why"]
        for line in lines:
            emit(line)
    else:
        for line in _stage_lines(out.stderr):
            emit(line)


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``python -m pipeline.cluster``."""
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.cluster",
        description=(
            "Per-trial stages (tracking, estimation) on an existing Dask cluster: each\n"
            "trial's states are brought up to date by a worker running the project's\n"
            "Makefile for that trial (same files as `make trials`).  The project, videos\n"
            "and results folders must be seen by every worker at the same path."
        ),
        epilog=(
            "Exit status: 0 every trial up to date; 1 at least one trial failed on every\n"
            "attempt (its stage's error lines are printed), the preflight found a trial\n"
            "problem, or no scheduler/worker could be reached; 2 the preflight found a\n"
            "folder problem (nothing sent), or a usage error; 130 interrupted."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("trial_ids", nargs="*", metavar="trial_id",
                    help="trials to run (default: every video of --videos)")
    ap.add_argument("--videos", default="videos",
                    help="contract video folder (default: %(default)s)")
    ap.add_argument("--results", default="results",
                    help="results folder; tracks/ and states/ are written in it "
                         "(default: %(default)s)")
    ap.add_argument("--scheduler", default=None,
                    help="scheduler address (tcp://host:port) or scheduler file (JSON written "
                         f"by `dask scheduler --scheduler-file`); default: ${ENV_ADDRESS}")
    ap.add_argument("--no-preflight", action="store_true",
                    help="skip the folder's preflight (`python -m pipeline check`), e.g. when "
                         "`make all` has just run it")
    ap.add_argument("--venv", default=DEFAULT_VENV,
                    help="the Makefile's VENV, the environment the workers' stages run in "
                         "(default: %(default)s)")
    ap.add_argument("--make-var", action="append", default=[], metavar="NAME=VALUE",
                    help="a variable for the workers' make, e.g. VISION_ARGS=--allow-fps-"
                         "mismatch (repeatable)")
    add_options_arguments(ap)
    return ap


def connect(scheduler: str | None, timeout_s: float = 30.0) -> Any:
    """A ``Client`` of ``scheduler``: an address or a scheduler file (default: the environment).

    Raises
    ------
    PipelineError
        no scheduler given, or it cannot be reached (one line naming it and the fix).
    """
    from distributed import Client

    from pipeline.io import PipelineError

    target = scheduler or os.environ.get(ENV_ADDRESS)
    if not target:
        raise PipelineError(f"no Dask scheduler given; fix: pass --scheduler tcp://host:port "
                            f"or set {ENV_ADDRESS}")
    try:
        if Path(target).is_file():
            return Client(scheduler_file=target, timeout=timeout_s)
        return Client(target, timeout=timeout_s)
    except (OSError, TimeoutError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PipelineError(f"{target}: cannot reach the Dask scheduler ({first}); fix: start "
                            f"it (`dask scheduler`) or correct {ENV_ADDRESS}/--scheduler") from None


def make_trials(videos: str | os.PathLike) -> list[str]:
    """The trials ``make trials`` runs: the stems with both a video and a sidecar.

    The others (a video without its sidecar or the reverse) are the preflight's to
    report, as in a local ``make all``.
    """
    from pipeline.contract import list_trials

    return [t.trial_id for t in list_trials(videos)
            if t.video_path is not None and t.sidecar_path is not None]  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    """Run the per-trial stages on the cluster; returns the exit code."""
    from tqdm import tqdm

    from pipeline.io import PipelineError

    args = build_parser().parse_args(argv)
    err = sys.stderr
    try:
        options = options_from_args(ClusterOptions, args)
        if options is None:
            return 0
        pre = 0
        if not args.no_preflight:
            from pipeline.preflight import main as preflight

            pre = preflight(["--videos", args.videos, "--results", args.results])
            if pre >= 2:
                return pre
        bad = [v for v in args.make_var if "=" not in v or not v.split("=", 1)[0].isidentifier()]
        if bad:
            raise PipelineError(f"--make-var {bad[0]!r}: not NAME=VALUE; fix: e.g. "
                                f"--make-var VISION_ARGS=--allow-fps-mismatch")
        ids = [Path(t).stem for t in args.trial_ids] or make_trials(args.videos)
        client = connect(args.scheduler)
    except PipelineError as exc:
        print(f"error: {exc}", file=err)
        return 1
    try:
        try:
            client.wait_for_workers(1, timeout=options.workers.wait_s)
        except TimeoutError:
            print(f"error: {client.scheduler.address}: no Dask worker connected within "
                  f"{options.workers.wait_s:g} s; fix: start workers (`dask worker "
                  f"{client.scheduler.address}`) or check the batch queue", file=err)
            return 1
        bar = tqdm(total=len(ids), desc="trials", unit="trial", file=err,
                   disable=not err.isatty())  # fmt: skip
        try:
            outcomes = run_trials(ids, args.videos, args.results, client, options=options,
                                  venv=args.venv, make_vars=args.make_var,
                                  log=lambda line: tqdm.write(line, file=err),
                                  progress=bar)  # fmt: skip
        except KeyboardInterrupt:
            bar.close()
            print("cluster: interrupted; queued trials cancelled, running ones stopped",
                  file=err)
            return 130
        bar.close()
    finally:
        client.close()
    failed = [o.trial_id for o in outcomes if o.failed]
    ran = sum(o.status == "ran" for o in outcomes)
    workers = sorted({w for o in outcomes if o.status == "ran" for w in o.workers})
    line = (f"cluster: {ran} trial(s) run on {len(workers)} worker(s), "
            f"{sum(o.status == 'up to date' for o in outcomes)} up to date")  # fmt: skip
    if failed:
        print(f"{line}, {len(failed)} failed after {options.retry.attempts} attempt(s): "
              f"{' '.join(failed)}", file=err)
        return 1
    print(line)
    return 1 if pre else 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
