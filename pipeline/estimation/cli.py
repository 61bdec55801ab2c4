"""Command line of the estimation stage: ``python -m pipeline.estimation``.

Reads ``<tracks>/<trial_id>.csv`` (and, when present, the video sidecar
``<videos>/<trial_id>.json`` for the commanded CPG ``omega``), writes
``<out>/<trial_id>.csv`` (states, provenance header) and ``<out>/<trial_id>.json``
(summary), both atomically.  A failing trial prints one line on stderr naming the file
and the fix, leaves no output for that trial (an earlier run's states are removed) but
the record ``<out>/<trial_id>.error`` holding that line (removed again on success), and
the others are still processed; the exit code is 1 if any trial failed.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd
from tqdm import tqdm

from pipeline.estimation.core import estimate_trial
from pipeline.estimation.options import DEFAULTS, EstimationOptions
from pipeline.io import (
    PipelineError,
    atomic_write_bytes,
    atomic_write_csv,
    atomic_write_json,
    provenance,
    read_csv,
)
from pipeline.model.params import FishParams
from pipeline.options import add_options_arguments, options_from_args
from pipeline.status import clear_failure, record_failure

FIX_TRACKS = "run the tracking stage first (python -m pipeline.vision) or check the trial id"


def load_tracks(path: str | os.PathLike) -> pd.DataFrame:
    """Read a tracks CSV (``#`` provenance lines skipped).

    Raises
    ------
    PipelineError
        missing, empty or unparseable file (one line naming the file and the fix).
    """
    p = Path(path)
    if not p.is_file():
        raise PipelineError(f"{p}: tracks file not found; fix: {FIX_TRACKS}")
    if p.stat().st_size == 0:
        raise PipelineError(f"{p}: tracks file is empty; fix: re-run the tracking stage")
    try:
        df = read_csv(p)
    except pd.errors.EmptyDataError:
        raise PipelineError(f"{p}: tracks file has no header or rows; fix: re-run the tracking "
                            f"stage") from None
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PipelineError(f"{p}: cannot parse the tracks CSV ({msg}); fix: re-run the "
                            f"tracking stage") from None
    from pipeline.contract import check_tracks  # 'ok' rows need a finite position

    check_tracks(df, p)
    return df


def read_commanded(path: str | os.PathLike) -> dict[str, Any] | None:
    """Commanded tail-beat frequency from a video sidecar, or None if there is none.

    ``f = omega * FishParams().conventions.omega_to_frequency_ratio`` (1/(4 pi) by
    default).  The sidecar is validated with :func:`pipeline.contract.load_sidecar`
    (falls back to a minimal check of ``omega`` if that module is unavailable).

    Returns
    -------
    dict or None
        ``{"omega", "ratio", "frequency_hz", "sidecar"}``; None if the file is absent.

    Raises
    ------
    PipelineError
        invalid sidecar (one line naming the file and the key).
    """
    p = Path(path)
    if not p.is_file():
        return None
    try:
        from pipeline.contract import load_sidecar
    except ImportError:  # pragma: no cover - contract module is part of the package
        load_sidecar = None
    if load_sidecar is not None:
        omega = float(load_sidecar(p).omega)
    else:  # pragma: no cover
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise PipelineError(f"{p}: invalid JSON ({exc}); fix the syntax") from None
        omega = data.get("omega") if isinstance(data, dict) else None
        if isinstance(omega, bool) or not isinstance(omega, int | float) or omega <= 0:
            raise PipelineError(f"{p}: key 'omega' missing or not a positive number; add the "
                                f"CPG omega set on the robot (paper: 18...28)")
        omega = float(omega)
    ratio = FishParams().conventions.omega_to_frequency_ratio
    return {"omega": omega, "ratio": ratio, "frequency_hz": omega * ratio, "sidecar": str(p)}


def _remove_quietly(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def process_trial(
    trial_id: str,
    tracks_dir: Path,
    videos_dir: Path | None,
    out_dir: Path,
    *,
    options: EstimationOptions = DEFAULTS,
    figures_dir: Path | None = None,
) -> dict[str, Any]:
    """Estimate one trial with ``options`` and write its outputs; returns the summary.

    Raises
    ------
    PipelineError
        any input problem; nothing is written then.
    """
    tracks_path = tracks_dir / f"{trial_id}.csv"
    tracks = load_tracks(tracks_path)
    commanded = None
    sidecar = None
    if videos_dir is not None:
        sidecar = videos_dir / f"{trial_id}.json"
        commanded = read_commanded(sidecar)
    result = estimate_trial(
        tracks,
        commanded_frequency=None if commanded is None else commanded["frequency_hz"],
        trial_id=trial_id,
        source=str(tracks_path),
        options=options,
    )
    summary = result.summary
    summary["commanded"] = commanded
    if commanded is None:
        summary["flags"].append("no_sidecar" if videos_dir is not None else "no_commanded")
    prov = provenance(
        [p for p in (tracks_path, sidecar) if p is not None],
        stage="estimation",
        trial_id=trial_id,
        options=options.to_dict(),
    )
    summary["provenance"] = prov
    csv_path = out_dir / f"{trial_id}.csv"
    json_path = out_dir / f"{trial_id}.json"
    try:
        atomic_write_csv(csv_path, result.states, prov)
        atomic_write_json(json_path, summary)
        if figures_dir is not None:
            buf = io.BytesIO()
            result.plot().savefig(buf, format="png", dpi=110)
            atomic_write_bytes(figures_dir / f"states_{trial_id}.png", buf.getvalue())
    except BaseException:
        # the pair (states, summary) is one output: never leave half of it
        _remove_quietly(csv_path)
        _remove_quietly(json_path)
        raise
    return summary


def _trial_ids(tracks_dir: Path, requested: Sequence[str]) -> list[str]:
    if requested:
        return [Path(r).stem if r.endswith(".csv") else r for r in requested]
    if not tracks_dir.is_dir():
        raise PipelineError(f"{tracks_dir}: tracks folder not found; fix: {FIX_TRACKS}")
    ids = sorted(p.stem for p in tracks_dir.glob("*.csv") if not p.name.startswith("."))
    if not ids:
        raise PipelineError(f"{tracks_dir}: no <trial_id>.csv track files; fix: {FIX_TRACKS}")
    return ids


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``python -m pipeline.estimation``."""
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.estimation",
        description=(
            "Estimation stage: tracks in, Kalman states out. For every trial, fits the "
            "measurement and process noise by maximum likelihood, runs a Kalman filter + "
            "RTS smoother on the head position (constant acceleration + tail-beat "
            "harmonics) and an EKF/UKF on the fin's lateral motion (tail-beat frequency), "
            "and writes <out>/<trial_id>.csv (t, x0, y0, vx, vy, f_tail and *_std) and "
            "<out>/<trial_id>.json (noise, NIS consistency, lost frames, f_tail checks)."
        ),
        epilog=(
            "Exit status: 0 all trials written, 1 at least one trial failed (one line "
            "each on stderr; the others are still processed), 2 usage error."
        ),
    )
    parser.add_argument("trial_ids", nargs="*", metavar="trial_id",
                        help="trials to process (default: every <tracks>/*.csv)")
    parser.add_argument("--tracks", type=Path, default=Path("results/tracks"),
                        help="folder of <trial_id>.csv track files (default: %(default)s)")
    parser.add_argument("--videos", type=Path, default=Path("videos"),
                        help="video folder with the <trial_id>.json sidecars, read for the "
                             "commanded omega; a missing sidecar only skips that check "
                             "(default: %(default)s)")
    parser.add_argument("--out", type=Path, default=Path("results/states"),
                        help="output folder (default: %(default)s)")
    parser.add_argument("--harmonics", default=None, choices=("auto", "0", "1", "2", "3", "4"),
                        help="tail-beat harmonics (f, 2f, ...) in the head-position model: "
                             "auto = 2 or 3, chosen per trial by the innovations' harmonic "
                             "content; 0 = plain constant acceleration (default: auto)")
    parser.add_argument("--tail-filter", choices=("ekf", "ukf"), default=None,
                        help="tail-beat filter (default: ekf; ukf is ~4x slower)")
    parser.add_argument("--tol-hz", type=float, default=None,
                        help="f_tail disagreement tolerance vs Welch peak / commanded, Hz "
                             f"(default: {DEFAULTS.tail_beat.tol_hz})")
    parser.add_argument("--figures", type=Path, default=None,
                        help="also save <figures>/states_<trial_id>.png")
    add_options_arguments(parser)
    return parser


def resolve_options(args: argparse.Namespace) -> EstimationOptions | None:
    """The options file (``--options``) with the command line's flags on top.

    Returns None after ``--print-options`` has printed the defaults.
    """
    opts = options_from_args(EstimationOptions, args)
    if opts is None:
        return None
    data = opts.to_dict()
    if args.harmonics is not None:
        data["harmonics"]["n_harm"] = None if args.harmonics == "auto" else int(args.harmonics)
    if args.tail_filter is not None:
        data["tail_beat"]["method"] = args.tail_filter
    if args.tol_hz is not None:
        data["tail_beat"]["tol_hz"] = args.tol_hz
    return EstimationOptions.from_dict(data, source="command line")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the estimation stage; returns the exit code (0 ok, 1 a trial failed)."""
    args = build_parser().parse_args(argv)
    err = sys.stderr
    try:
        options = resolve_options(args)
        if options is None:  # --print-options
            return 0
        ids = _trial_ids(args.tracks, args.trial_ids)
    except PipelineError as exc:
        print(f"error: {exc}", file=err)
        return 1
    failed = 0
    bar = tqdm(ids, desc="estimation", unit="trial", file=err, disable=not err.isatty())
    for tid in bar:
        try:
            summary = process_trial(tid, args.tracks, args.videos, args.out,
                                    options=options, figures_dir=args.figures)
            warning = (summary.get("tail_beat") or {}).get("warning")
            if warning:
                tqdm.write(f"warning: {args.tracks / (tid + '.csv')}: {warning}; fix: check "
                           "the fin tips (xt, yt) in the tracks, e.g. on the tracker's "
                           "overlays", file=err)  # fmt: skip
            clear_failure(args.out, tid)
            continue
        except PipelineError as exc:
            message = f"error: {exc}"
        except OSError:  # the environment (read-only folder, disk full), not the trial:
            raise  # one line naming the file from pipeline.io.run_main, exit 1
        except Exception as exc:  # noqa: BLE001 - report, keep going with other trials
            first = str(exc).splitlines()[0] if str(exc) else ""
            message = (f"error: {args.tracks / (tid + '.csv')}: estimation failed "
                       f"({type(exc).__name__}: {first}); fix: check the tracks for this "
                       "trial, and report a bug with the file attached if they look right")
        failed += 1
        tqdm.write(message, file=err)
        # the states of an earlier run are not of these inputs: remove them, and record
        # why, so the aggregate stages list the trial as failed (pipeline.status)
        for stale in (args.out / f"{tid}.csv", args.out / f"{tid}.json"):
            _remove_quietly(stale)
        if args.figures is not None:
            _remove_quietly(args.figures / f"states_{tid}.png")
        record_failure(args.out, tid, message)
    if failed:
        print(f"estimation: {len(ids) - failed} of {len(ids)} trial(s) written to "
              f"{args.out}, {failed} failed", file=err)
    return 1 if failed else 0
