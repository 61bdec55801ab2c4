"""Preflight: every problem of a run's inputs and outputs, listed at once, before any work.

``python -m pipeline check --videos V --results R`` (``make check VIDEOS=V``; also the
first step of ``make all`` and of each stage target run alone).  The pure core,
:func:`preflight`, returns the problems as one line each (``<file>: <problem>; <fix>``);
nothing is read beyond the folder listing, the sidecars and each video's header, and
nothing is written but one temporary file per results folder, removed at once.

Two kinds of problem:

* *folder* problems stop the run before it starts (exit 2): the video folder missing,
  empty or half-made, a name Make cannot handle (a space splits one trial into several),
  the results folder not writable, too little free disk;
* *trial* problems concern one trial (exit 1): a video without its sidecar or the
  reverse, two videos of one trial, an invalid sidecar, an empty or unreadable video.
  The other trials still run; these are listed again by the stage that meets them and
  in the final status.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.contract import VIDEO_SUFFIXES, check_frame_size, load_sidecar
from pipeline.io import PipelineError

#: characters a trial id may not hold: white space and what Make or the shell treat
#: specially in a file name (pattern %, variables $, wildcards, quoting, separators)
_BAD_CHARS = re.compile(r"[\s:#%$*?\[\]\\;'\"`|&<>(){}=]")
#: results sub-folders the stages write into (checked for writability when present)
RESULT_FOLDERS = ("tracks", "states", "identification", "validation", "gap", "figures")
#: room the results need: a fraction of the videos' bytes plus a fixed part (figures,
#: gap caches, report); the default set's results through validation are 16 MB, 2 % of
#: its 835 MB of video
RESULT_FRACTION = 0.05
RESULT_FIXED_BYTES = 50 * 2**20
#: the virtual tank's marker of a folder it is still making
_MAKING = Path("truth") / ".making.json"


@dataclass(frozen=True)
class Problem:
    """One problem: the line to print and whether it stops the whole run."""

    line: str
    fatal: bool
    trial_id: str | None = None


@dataclass
class Report:
    """What :func:`preflight` found: the trials ready to run and every problem."""

    ready: list[str] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    video_bytes: int = 0
    free_bytes: int | None = None

    @property
    def fatal(self) -> bool:
        return any(p.fatal for p in self.problems)

    @property
    def exit_code(self) -> int:
        """0 nothing wrong, 1 some trials cannot run, 2 the run cannot start."""
        return 2 if self.fatal else (1 if self.problems else 0)


def safe_name(stem: str) -> str:
    """``stem`` with every character Make or the shell cannot take replaced by ``_``."""
    name = _BAD_CHARS.sub("_", stem)
    return "_" + name[1:] if name.startswith("-") else name


def name_problem(stem: str) -> str | None:
    """Why a trial id cannot be a file name of the run, or None."""
    if _BAD_CHARS.search(stem) or stem.startswith("-"):
        return ("trial id holds a space or a character Make or the shell cannot handle in a "
                "file name (white space : # % $ * ? [ ] \\ ; ' \" ` | & < > ( ) { } =, or a "
                "leading -)")
    return None


def _check_videos_folder(root: Path, report: Report) -> dict[str, list[Path]] | None:
    """Folder-level checks; returns the video files by stem, or None when unusable."""
    def fatal(line: str) -> None:
        report.problems.append(Problem(line, True))

    if not root.exists():
        fatal(f"{root}: video folder not found (nothing is created for a path that does not "
              "exist); check VIDEOS=, or leave it out for the virtual tank's default folder")
        return None
    if not root.is_dir():
        fatal(f"{root}: not a folder; VIDEOS= must be a folder of <trial_id>.mp4 + .json")
        return None
    if (root / _MAKING).is_file():
        fatal(f"{root / _MAKING}: the virtual tank's making of this folder was interrupted; "
              "rerun the command that made it (make videos / make all) to finish it")
        return None
    files = [p for p in sorted(root.iterdir()) if p.is_file() and not p.name.startswith(".")]
    videos: dict[str, list[Path]] = {}
    for p in files:
        if p.suffix.lower() in VIDEO_SUFFIXES:
            videos.setdefault(p.stem, []).append(p)
    sidecars = [p for p in files if p.suffix.lower() == ".json"]
    if not videos and not sidecars:
        fatal(f"{root}: holds no video ({', '.join(VIDEO_SUFFIXES)}, any case) and no "
              "sidecar; put one <trial_id>.mp4 + <trial_id>.json per trial there, or leave "
              "VIDEOS= out to use the virtual tank's default folder")
        return None
    if not videos:
        fatal(f"{root}: holds {len(sidecars)} sidecar(s) but no video (.mp4, .avi, .mkv, any "
              "case); add the videos next to their sidecars")
        return None
    return videos


def _check_trials(root: Path, videos: dict[str, list[Path]], report: Report) -> None:
    """Per-trial checks: names, pairing, sidecars, video headers."""
    files = {p.name: p for p in root.iterdir() if p.is_file() and not p.name.startswith(".")}
    sidecars = {Path(n).stem: p for n, p in files.items() if Path(n).suffix == ".json"}
    for name, p in sorted(files.items()):
        if Path(name).suffix.lower() == ".json" and Path(name).suffix != ".json":
            report.problems.append(Problem(
                f"{p}: sidecar extension in upper case; rename it to {Path(name).stem}.json",
                False, Path(name).stem))
    for stem in sorted(set(videos) | set(sidecars)):
        vids = videos.get(stem, [])
        side = sidecars.get(stem)
        first = vids[0] if vids else side
        bad = name_problem(stem)
        if bad:
            new = safe_name(stem)
            exts = " and ".join(p.suffix for p in [*vids, *([side] if side else [])])
            report.problems.append(Problem(
                f"{first}: {bad}; rename the trial's files ({exts}) to {new} (and set "
                f"trial_id to {new!r} in its sidecar)", True, stem))
            continue
        if len(vids) > 1:
            names = ", ".join(v.name for v in vids)
            report.problems.append(Problem(
                f"{root / stem}: several videos of one trial ({names}); keep one", False, stem))
            continue
        if not vids:
            report.problems.append(Problem(
                f"{side}: sidecar without video; add {stem}.mp4 next to it or remove it",
                False, stem))
            continue
        if side is None:
            report.problems.append(Problem(
                f"{vids[0]}: no sidecar; write {stem}.json next to it (see CONTRACT.md, "
                "'Sidecar')", False, stem))
            continue
        problem = _trial_problem(vids[0], side)
        if problem:
            report.problems.append(Problem(problem, False, stem))
        else:
            report.ready.append(stem)


def _trial_problem(video: Path, sidecar_path: Path) -> str | None:
    """The first problem of one paired trial (sidecar, then video header), or None."""
    try:
        sidecar = load_sidecar(sidecar_path)
    except PipelineError as exc:
        return str(exc)
    if video.stat().st_size == 0:
        return f"{video}: empty file (0 bytes); copy the video again"
    import cv2

    cap = cv2.VideoCapture(str(video))
    try:
        if not cap.isOpened():
            return (f"{video}: cannot be opened as a video; check that it is an .mp4/.avi/.mkv "
                    "file and copy it again")
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    if width > 0 and height > 0:
        try:
            check_frame_size(sidecar, width, height, path=sidecar_path)
        except PipelineError as exc:
            return str(exc)
    return None


def _existing_ancestor(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_results(results: Path, report: Report) -> None:
    """The results folder (or, when new, its nearest existing parent) is writable and
    its disk has room for the run."""
    targets = [results] if results.exists() else [_existing_ancestor(results)]
    targets += [results / sub for sub in RESULT_FOLDERS if (results / sub).is_dir()]
    for folder in targets:
        if not folder.is_dir():
            report.problems.append(Problem(
                f"{folder}: not a folder; RESULTS= must be a folder (or a new path)", True))
            return
        try:
            fd, tmp = tempfile.mkstemp(prefix=".preflight.", suffix=".tmp", dir=folder)
            os.close(fd)
            os.unlink(tmp)
        except OSError as exc:
            where = f"{folder}: cannot write" if folder.is_relative_to(results.absolute()) \
                or folder == results else f"{results}: cannot be created, {folder} is not writable"
            report.problems.append(Problem(
                f"{where} ({exc.strerror}); make it writable or pass "
                "RESULTS=<a writable folder>", True))
            return
    free = shutil.disk_usage(targets[0]).free
    report.free_bytes = free
    need = int(RESULT_FRACTION * report.video_bytes) + RESULT_FIXED_BYTES
    if free < need:
        report.problems.append(Problem(
            f"{results}: {free / 2**20:.0f} MB free on its disk, the run needs about "
            f"{need / 2**20:.0f} MB (for {report.video_bytes / 2**20:.0f} MB of video); free "
            "space or pass RESULTS=<a folder on another disk>", True))


def preflight(videos: str | os.PathLike, results: str | os.PathLike) -> Report:
    """Check a run's video folder and results folder; every problem at once.

    Parameters
    ----------
    videos
        the contract folder (``<trial_id>.mp4|.avi|.mkv`` + ``<trial_id>.json``; video
        suffixes in any case; ``truth/`` and hidden files ignored).
    results
        where the stages write (created by the run when new).
    """
    report = Report()
    root = Path(videos)
    for what, path in (("VIDEOS", root), ("RESULTS", Path(results))):
        if _BAD_CHARS.search(str(path)):
            report.problems.append(Problem(
                f"{path}: the {what} path holds a space or a character Make cannot handle; "
                f"rename the folder, or link it from a plain path (ln -s '{path}' "
                f"{safe_name(path.name) or 'folder'}) and pass that", True))
    if report.problems:
        return report
    found = _check_videos_folder(root, report)
    if found is not None:
        report.video_bytes = sum(p.stat().st_size for ps in found.values() for p in ps)
        _check_trials(root, found, report)
    _check_results(Path(results), report)
    return report


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``python -m pipeline check``."""
    ap = argparse.ArgumentParser(
        prog="python -m pipeline check",
        description="Preflight of a run: videos and sidecars paired, sidecars valid, names "
                    "usable, results folder writable, enough free disk. Lists every problem "
                    "at once, one line each; writes nothing.",
        epilog="Exit status: 0 no problem; 1 some trials cannot run (the others can); "
               "2 the run cannot start.")
    ap.add_argument("--videos", type=Path, default=Path("videos"),
                    help="video folder (default: %(default)s)")
    ap.add_argument("--results", type=Path, default=Path("results"),
                    help="results folder (default: %(default)s)")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Run the preflight; returns its exit code (see :attr:`Report.exit_code`)."""
    args = build_parser().parse_args(argv)
    report = preflight(args.videos, args.results)
    for p in report.problems:
        print(f"error: {p.line}", file=sys.stderr)
    n_bad = len({p.trial_id for p in report.problems if p.trial_id is not None})
    summary = f"check: {args.videos}: {len(report.ready)} trial(s) ready"
    if n_bad:
        summary += f", {n_bad} with a problem (listed above)"
    if report.fatal:
        summary += "; the run cannot start until the folder problem(s) above are fixed"
    print(summary, file=sys.stderr if report.problems else sys.stdout)
    return report.exit_code


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
