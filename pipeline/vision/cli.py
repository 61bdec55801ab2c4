"""Command line of the tracking stage: ``python -m pipeline.vision``.

For every trial of a contract video folder (``<trial_id>.mp4|.avi|.mkv`` + sidecar
``<trial_id>.json``) it writes ``<out>/<trial_id>.csv`` (the contract's columns ``t, x0,
y0, theta0, xt, yt, quality`` plus extras, with a provenance header) and
``<out>/<trial_id>.json`` (summary: frames decoded, lost count, fps used, warnings), both
atomically.  A failing trial prints one line on stderr naming the file and the fix, and
the other trials are still processed; the folder's ``truth/`` is never read.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from pipeline.contract import list_trials, load_sidecar
from pipeline.io import PipelineError, atomic_write_csv, atomic_write_json, provenance
from pipeline.options import add_options_arguments, options_from_args
from pipeline.status import clear_failure, record_failure
from pipeline.vision.flags import most_flagged_line
from pipeline.vision.options import VisionOptions
from pipeline.vision.result import TrackResult, summary_line
from pipeline.vision.tracker import track_video

EPILOG = """\
Exit status: 0 every trial tracked cleanly; 1 at least one trial failed (no output for
it: not a video, zero frames, missing/invalid sidecar, fish never found), or was tracked
with a problem that needs a look (truncated/corrupt video: the frames that decode are
tracked and the rest flagged lost; container fps disagrees with the sidecar's fps: the
sidecar wins, unless --allow-fps-mismatch); 2 usage error.  Every problem is one line on
stderr naming the file and the fix.  Outputs of a trial that now fails are removed, so
no stale tracks survive a changed input, and its line is kept in <out>/<trial_id>.error
(removed when the trial tracks cleanly) for the aggregate stages to list the trial.
A trial with more than half its frames flagged is tracked (exit 0) with one loud
warning: the count, the counts per flag and per reason, and the likely cause.
"""


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``python -m pipeline.vision``."""
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.vision",
        description=(
            "Tracking stage: find the robot fish without markers in every video of a\n"
            "contract folder and write its per-frame pose in tank metres (head-link centre\n"
            "of mass x0, y0, heading theta0, fin tip xt, yt, quality flag ok / lost / wall /\n"
            "reflection) to <out>/<trial_id>.csv, with a summary <out>/<trial_id>.json.\n"
            "The folder's truth/ is never read."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("trial_ids", nargs="*", metavar="trial_id",
                    help="trials to track (default: every video of --videos)")
    ap.add_argument("--videos", type=Path, default=Path("videos"),
                    help="contract video folder (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=Path("results/tracks"),
                    help="output folder (default: %(default)s)")
    ap.add_argument("--buffer-s", type=float, default=None,
                    help="seconds of video the background and the robot's appearance are "
                         "learnt from (samples taken by a second decoder, or decoded frames held "
                         "in memory with --decoder opencv), extended while the robot "
                         "has not swum away from where it rested (background.buffer_s; "
                         f"default: {VisionOptions().background.buffer_s:g})")
    ap.add_argument("--bin", choices=("auto", "1", "2"), default=None,
                    help="work at full resolution (1) or on 2x2-binned images (2, faster, "
                         "a little less precise); auto bins only when the robot is "
                         ">= 36 px wide (work.bin_factor; default: auto)")
    ap.add_argument("--samples", type=int, default=None,
                    help="background sample frames per video (background.samples; "
                         f"default: {VisionOptions().background.samples})")
    ap.add_argument("--overlays", type=Path, default=None,
                    help="also save <overlays>/<trial_id>_<frame>.png: outline, head axis, "
                         "CM and fin tip drawn on three frames of each trial")
    ap.add_argument("--figures", type=Path, default=None,
                    help="also save <figures>/tracks_<trial_id>.png (trajectory and flags)")
    ap.add_argument("--decoder", choices=("auto", "pyav", "opencv"), default=None,
                    help="pyav keeps frames in 4:2:0 and converts only the region around the "
                         "fish (faster, less memory); opencv converts every frame whole; "
                         "auto = pyav when installed (decoder.decoder; default: auto)")
    ap.add_argument("--allow-fps-mismatch", action="store_true",
                    help="a container fps that disagrees with the sidecar's fps is only a "
                         "warning (the sidecar's value is used either way)")
    add_options_arguments(ap)
    return ap


def resolve_options(args: argparse.Namespace) -> VisionOptions | None:
    """The options of ``--options FILE`` (or the defaults), overridden by the flags that
    were given; None after ``--print-options``."""
    opts = options_from_args(VisionOptions, args)
    if opts is None:
        return None
    changes: dict[str, dict] = {}
    if args.buffer_s is not None:
        changes.setdefault("background", {})["buffer_s"] = args.buffer_s
    if args.samples is not None:
        changes.setdefault("background", {})["samples"] = args.samples
    if args.bin is not None:
        changes.setdefault("work", {})["bin_factor"] = None if args.bin == "auto" else int(args.bin)
    if args.decoder is not None:
        changes.setdefault("decoder", {})["decoder"] = args.decoder
    return opts.with_changes(**changes) if changes else opts


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _fail(out: Path, trial_id: str, message: str) -> None:
    """Report a failed trial: its line on stderr, its earlier tracks removed, and the
    record ``<out>/<trial_id>.error`` the aggregate stages read (pipeline.status)."""
    print(f"error: {message}", file=sys.stderr)
    _remove_quietly(out / f"{trial_id}.csv")
    _remove_quietly(out / f"{trial_id}.json")
    record_failure(out, trial_id, message)


def _write_outputs(result: TrackResult, out: Path, video: Path, sidecar: Path,
                   options: VisionOptions) -> None:  # fmt: skip
    tid = result.summary["trial_id"]
    csv_path, json_path = out / f"{tid}.csv", out / f"{tid}.json"
    prov = provenance([video, sidecar], stage="vision", trial_id=tid,
                      decoder=result.summary.get("decoder"),
                      learn_source=result.summary.get("learn_source"),
                      options=options.to_dict())  # fmt: skip
    summary = dict(result.summary)
    summary["provenance"] = prov
    try:
        atomic_write_csv(csv_path, result.tracks, prov)
        atomic_write_json(json_path, summary)
    except BaseException:
        # the pair (tracks, summary) is one output: never leave half of it
        _remove_quietly(csv_path)
        _remove_quietly(json_path)
        raise


def _extras(result: TrackResult, video: Path, overlays: Path | None,
            figures: Path | None) -> None:  # fmt: skip
    import cv2

    from pipeline.io import atomic_write_bytes

    tid = result.summary["trial_id"]
    if figures is not None:
        import io

        import matplotlib.pyplot as plt

        fig = result.plot()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        plt.close(fig)
        atomic_write_bytes(figures / f"tracks_{tid}.png", buf.getvalue())
    if overlays is not None and result.overlays:
        from pipeline.vision.overlay import draw_overlay, read_frames

        frames = read_frames(video, sorted(result.overlays))
        for i, frame in frames.items():
            img = draw_overlay(frame, result.overlays[i])
            ok, png = cv2.imencode(".png", img)
            if ok:
                atomic_write_bytes(overlays / f"{tid}_{i:05d}.png", png.tobytes())


def run_trial(video: Path, sidecar_path: Path, out: Path, options: VisionOptions, *,
              progress: Any = None) -> TrackResult:  # fmt: skip
    """Track one trial and write its outputs; returns the result.

    Raises
    ------
    PipelineError
        any input problem; nothing is written then.
    """
    sidecar = load_sidecar(sidecar_path)
    result = track_video(video, sidecar, options=options, progress=progress)
    result.summary["sidecar"] = str(sidecar_path)
    _write_outputs(result, out, video, sidecar_path, options)
    return result


def _return_freed_memory() -> None:
    """Hand the heap memory freed by a finished trial back to the system (glibc only).

    The decoded frames (2 MB each at 1280x1024, ~130 queued) are freed when a trial
    ends, but glibc keeps that memory for reuse and fragments it, so a folder tracked in
    one process would grow (docs/decisions/vision-malloc-trim.md).
    """
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to do
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Run the tracking stage; returns the exit code (0 ok, 1 a trial failed or needs a look)."""
    args = build_parser().parse_args(argv)
    err = sys.stderr
    try:
        options = resolve_options(args)
    except PipelineError as exc:
        print(f"error: {exc}", file=err)
        return 2
    if options is None:
        return 0
    try:
        trials = list_trials(args.videos)
    except PipelineError as exc:
        print(f"error: {exc}", file=err)
        return 1
    if args.trial_ids:
        wanted = {Path(t).stem for t in args.trial_ids}
        unknown = sorted(wanted - {t.trial_id for t in trials})
        trials = [t for t in trials if t.trial_id in wanted]
        for tid in unknown:
            print(f"error: {args.videos / tid}: no such trial (no {tid}.mp4/.avi/.mkv); "
                  f"check the trial id or --videos", file=err)
        bad = len(unknown)
    else:
        bad = 0
    tty = err.isatty()
    for trial in trials:
        if trial.error is not None:
            _fail(args.out, trial.trial_id, trial.error)
            bad += 1
            continue
        bar = tqdm(desc=trial.trial_id, unit="frame", file=err, disable=not tty, leave=False)
        try:
            result = run_trial(trial.video_path, trial.sidecar_path, args.out, options,
                               progress=bar)  # fmt: skip
        except PipelineError as exc:
            bar.close()
            _fail(args.out, trial.trial_id, str(exc))
            bad += 1
            continue
        except OSError:  # the environment (read-only folder, disk full), not the trial:
            raise  # one line naming the file from pipeline.io.run_main, exit 1
        except Exception as exc:  # noqa: BLE001 - report, keep going with other trials
            bar.close()
            first = str(exc).splitlines()[0] if str(exc) else ""
            _fail(args.out, trial.trial_id,
                  f"{trial.video_path}: tracking failed ({type(exc).__name__}: {first}); fix: "
                  "check the video and its sidecar, and report a bug with the files attached "
                  "if they look right")
            bad += 1
            continue
        bar.close()
        s = result.summary
        problems = []  # a trial tracked with a problem that needs a look fails too
        for w in s["warnings"]:
            if w.startswith("fps mismatch"):
                fix = ("fix: correct 'fps' in the sidecar, or re-mux the video with the "
                       "right frame rate, or pass --allow-fps-mismatch")
                line = f"{trial.sidecar_path}: {w}; {fix}"
                if args.allow_fps_mismatch:
                    print(f"warning: {line}", file=err)
                else:
                    problems.append(line)
        if s["truncated"] or s["frames_undecoded"]:
            where = "; ".join(p for p in s["warnings"] if "decod" in p or "missing" in p)
            problems.append(f"{trial.video_path}: video truncated or corrupt ({where}); tracks "
                            "written for the decodable frames; fix: copy or export the video "
                            "again")
        if s["quality_counts"]["ok"] == 0:
            problems.append(f"{trial.video_path}: no frame with quality 'ok'; fix: check the "
                            "video and the sidecar's calibration")
        elif most_flagged_line(s["quality_counts"], s.get("flag_reasons", {})):
            # loud, not an error: the ok frames may be right (a real animal's fast turns)
            line = most_flagged_line(s["quality_counts"], s.get("flag_reasons", {}))
            print(f"warning: {trial.video_path}: {line}", file=err)
        for line in problems:
            print(f"error: {line}", file=err)
        if problems:
            record_failure(args.out, trial.trial_id, " | ".join(problems))
        else:
            clear_failure(args.out, trial.trial_id)
        bad += int(bool(problems))
        try:
            _extras(result, trial.video_path, args.overlays, args.figures)
        except Exception as exc:  # noqa: BLE001 - figures are a convenience, not the output
            print(f"warning: {trial.trial_id}: overlay/figure not written ({exc})", file=err)
        print(summary_line(s))
        del result
        _return_freed_memory()
    if bad:
        print(f"vision: {len(trials) - bad} of {len(trials)} trial(s) tracked cleanly into "
              f"{args.out}; {bad} failed or need a look (see above)", file=err)
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    from pipeline.io import run_main

    run_main(main)
