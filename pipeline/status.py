"""Which trials of a results folder the aggregate stages can use, and why the others not.

``python -m pipeline status --videos V --results R`` prints every failed trial, one line
each, and exits 1 when any trial failed (0 when all passed); ``make all`` ends with it,
so a run with a failed trial ends non-zero after writing everything the other trials
allow.

A trial fails at one stage:

* ``input``: a video without its sidecar;
* ``sidecar``: the sidecar does not load (no states were made from it yet);
* ``tracking``: the tracking stage's failure record ``tracks/<id>.error``, or no tracks;
* ``estimation``: the estimation stage's record ``states/<id>.error``, or no states;
* ``stale``: states exist but were made from inputs that now fail or changed since (the
  tracks failed, the tracks or the sidecar changed, the sidecar no longer loads); under
  ``make -k`` a trial whose tracking fails keeps its old states on disk, and they must
  not be used;
* ``experiment``: the states cannot make an experiment (too few valid rows, no
  tail-beat frequency, a frequency far from the commanded one), see
  :func:`pipeline.identification.experiment.experiment_from_frames`.

The per-trial stages write the failure records (:func:`record_failure`, one line, the
message they printed) and remove them on success (:func:`clear_failure`).  Whether the
states are older than their inputs is judged by content: the SHA-256 of the tracks and
the sidecar recorded in the states' provenance header against the files now (a copy
of a results folder keeps its status); states without such a record fall back to file
times, as Make does.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pipeline.io import atomic_write_text, file_sha256

#: suffix of the per-trial failure records of the tracking and estimation stages
ERROR_SUFFIX = ".error"
STAGES = ("input", "sidecar", "tracking", "estimation", "stale", "experiment")


@dataclass(frozen=True)
class TrialFailure:
    """One trial the aggregate stages leave out: the stage it failed at and why.

    ``role``, ``joint``, ``omega`` and ``xi_deg`` are the sidecar's when it loads (None
    or NaN otherwise), so a failed trial keeps its place in table 5.
    """

    trial_id: str
    stage: str
    reason: str
    role: str | None = None
    joint: str | None = None
    omega: float = math.nan
    xi_deg: float = math.nan

    @property
    def status(self) -> str:
        """The value of table 5's ``status`` column: ``failed: <stage>: <reason>``."""
        return f"failed: {self.stage}: {self.reason}"

    def __str__(self) -> str:
        return f"{self.trial_id}: {self.status}"


def _one_line(message: str) -> str:
    text = " ".join(str(message).split())
    return text[6:].lstrip() if text.startswith("error:") else text


def record_failure(folder: str | os.PathLike, trial_id: str, message: str) -> None:
    """Write ``<folder>/<trial_id>.error``: the one-line message of a failed trial.

    An unchanged record is not rewritten (its time stays, so Make does not rerun the
    aggregate stages for a trial that fails as before).  Best effort: when the folder
    cannot be written (the reason the trial failed, often) the message on stderr is all
    there is.
    """
    path = Path(folder) / f"{trial_id}{ERROR_SUFFIX}"
    text = _one_line(message) + "\n"
    try:
        if path.is_file() and path.read_text(encoding="utf-8", errors="replace") == text:
            return
        atomic_write_text(path, text)
    except OSError:
        pass


def clear_failure(folder: str | os.PathLike, trial_id: str) -> None:
    """Remove ``<folder>/<trial_id>.error`` (the trial's stage now succeeded)."""
    try:
        (Path(folder) / f"{trial_id}{ERROR_SUFFIX}").unlink()
    except FileNotFoundError:
        pass


def read_failure(folder: str | os.PathLike, trial_id: str) -> str | None:
    """The recorded failure of a trial at a stage, or None when there is none."""
    path = Path(folder) / f"{trial_id}{ERROR_SUFFIX}"
    try:
        text = path.read_text(encoding="utf-8", errors="replace").strip()
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"{path}: failure record not readable ({exc.strerror or exc})"
    return text or f"{path}: failed (empty failure record)"


def recorded_inputs(states_path: str | os.PathLike) -> dict[str, str]:
    """Input file name -> SHA-256 from a states CSV's ``# inputs:`` provenance line."""
    out: dict[str, str] = {}
    try:
        with open(states_path, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if not line.startswith("# "):
                    break
                key, _, value = line[2:].partition(":")
                if key.strip() == "inputs":
                    try:
                        data = json.loads(value)
                    except json.JSONDecodeError:
                        return {}
                    if isinstance(data, dict):
                        out = {Path(k).name: str(v) for k, v in data.items()}
    except OSError:
        return {}
    return out


def _changed_since(path: Path, states: Path, recorded: dict[str, str]) -> bool:
    digest = recorded.get(path.name)
    if digest is not None:
        return file_sha256(path) != digest
    return path.stat().st_mtime_ns > states.stat().st_mtime_ns


def default_tracks_dir(states_dir: str | os.PathLike) -> Path | None:
    """The tracks folder next to a states folder (``R/states`` -> ``R/tracks``), if any."""
    cand = Path(states_dir).parent / "tracks"
    return cand if cand.is_dir() else None


def upstream_failure(
    trial_id: str,
    states_dir: str | os.PathLike,
    tracks_dir: str | os.PathLike | None,
    sidecar_path: str | os.PathLike,
) -> tuple[str, str] | None:
    """``(stage, reason)`` when a trial's states are missing, failed or stale; else None.

    ``tracks_dir`` None skips the tracks checks (states made by another tool, or
    without a tracks folder).  The sidecar is assumed to load (checked by the caller).
    """
    states_dir = Path(states_dir)
    states = states_dir / f"{trial_id}.csv"
    have_states = states.is_file()
    tracks = None if tracks_dir is None else Path(tracks_dir) / f"{trial_id}.csv"
    if tracks_dir is not None:
        why = read_failure(tracks_dir, trial_id)
        if why is not None:
            if have_states:
                return "stale", f"tracks failed: {why} (its old states are not used)"
            return "tracking", why
    why = read_failure(states_dir, trial_id)
    if why is not None:
        return "estimation", why
    if not have_states:
        if tracks is not None and not tracks.is_file():
            return "tracking", f"{tracks}: no tracks for this trial; run `make tracks`"
        return "estimation", f"{states}: no states for this trial; run `make states`"
    recorded = recorded_inputs(states)
    if tracks is not None:
        if not tracks.is_file():
            return "stale", (f"{states}: its tracks {tracks} no longer exist; rerun "
                             "`make tracks states`")
        if _changed_since(tracks, states, recorded):
            return "stale", (f"{states}: made from an older {tracks.name} (the tracks "
                             "changed since); rerun `make states`")
    sidecar = Path(sidecar_path)
    if sidecar.is_file() and _changed_since(sidecar, states, recorded):
        return "stale", (f"{states}: made with an older {sidecar} (the sidecar changed "
                         "since); rerun `make all`")
    return None


def videos_without_sidecar(videos_dir: str | os.PathLike) -> dict[str, Path]:
    """Trial id -> video of the videos in a folder that have no sidecar."""
    from pipeline.contract import VIDEO_SUFFIXES

    root = Path(videos_dir)
    if not root.is_dir():
        return {}
    out: dict[str, Path] = {}
    for p in sorted(root.iterdir()):
        if (p.suffix.lower() in VIDEO_SUFFIXES and not p.name.startswith(".") and p.is_file()
                and not (root / f"{p.stem}.json").is_file()):
            out.setdefault(p.stem, p)
    return out


def fitted_on_failed(fit_trials: Sequence[str], failures: Sequence[TrialFailure]
                     ) -> str | None:
    """Why identified coefficients are stale: the trials they were fitted on that now
    fail (one line), or None when all of them still pass."""
    bad = [f for f in failures if f.trial_id in set(fit_trials)]
    if not bad:
        return None
    return ("fitted on " + "; ".join(f"{f.trial_id}, which now fails at {f.stage}: {f.reason}"
                                     for f in bad)
            + "; rerun the identification (`make identify`)")


def left_out_line(stage: str, failures: Sequence[TrialFailure], n_trials: int,
                  videos: str | os.PathLike, results: str | os.PathLike) -> str:
    """The one warning an aggregate stage prints about the failed trials it leaves out."""
    names = ", ".join(f"{f.trial_id} ({f.stage})" for f in failures)
    return (f"warning: {stage}: {len(failures)} of {n_trials} trial(s) failed and are left "
            f"out: {names}; `python -m pipeline status --videos {videos} --results {results}` "
            "gives the reasons")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline status",
        description="List the trials that failed at any stage (one line each: trial, stage, "
                    "reason and fix); exit 1 when any did, 0 when every trial passed.")
    ap.add_argument("--videos", default="videos", help="the video folder (sidecars)")
    ap.add_argument("--results", default="results",
                    help="the results folder (tracks/, states/ under it)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Print the failed trials of a results folder; 1 when any trial failed."""
    from pipeline.identification.experiment import load_experiments

    args = build_parser().parse_args(argv)
    results = Path(args.results)
    exps, failures = load_experiments(results / "states", args.videos)
    n = len(exps) + len(failures)
    for f in failures:
        print(f"failed: {f.trial_id}: {f.stage}: {f.reason}")
    if not n:
        print(f"status: {args.videos}: no trial (no sidecar or video found)", file=sys.stderr)
        return 1
    if failures:
        print(f"status: {len(failures)} of {n} trial(s) failed (listed above); the results "
              f"in {results} use the other {len(exps)}", file=sys.stderr)
        return 1
    print(f"status: all {n} trial(s) passed", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    from pipeline.io import run_main

    run_main(main)
