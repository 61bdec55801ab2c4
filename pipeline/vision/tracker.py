"""Markerless tracking of the robot fish in one video: :func:`track_video`.

The sub-pipeline of one video (pure: reads the video and the sidecar, writes nothing),
one module per step:

0. :mod:`.stream` -- decode once (a reader thread or process; PyAV frames stay 4:2:0 and
   only the crops looked at are converted), ``t = frame_index / fps`` with the sidecar's
   fps if given, else the container's; :mod:`.scene` -- the video's geometry;
1. :mod:`.learn` -- background and appearance from the first seconds;
2. :mod:`.follow` -- every frame as it arrives: region of interest around the predicted
   position, soft mask and pose (:func:`pipeline.vision.pose.measure_frame`), running
   references, and the pixels of compromised heads kept for the recovery;
3. :mod:`.head_tail` -- the heading's sign, carried by continuity, checked by body shape
   and swimming direction;
4. :mod:`.refind` -- lost frames searched again; :mod:`.flags` -- the trial's references
   (area, head-window shape, nose offset) and every frame's quality flag;
5. :mod:`.recovery` -- the trial's rigid head template fitted to compromised frames,
   accepted when well-determined or when its :mod:`.gates` agree with the motion, and
   (``recovery.refine_every_ok``) to every ok frame as it arrives (:mod:`._ok_fits`);
6. :mod:`.trajectory` -- last, every ``ok`` frame against the fish's own motion;
   :mod:`.assemble` -- the tracks table, overlays and summary (:class:`TrackResult`).

Options: :class:`~pipeline.vision.options.VisionOptions`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.contract import QUALITY_REFLECTION, Sidecar, check_frame_size, load_sidecar
from pipeline.io import PipelineError
from pipeline.vision.assemble import (
    apply_chain,
    apply_fitted,
    finish_heading_and_pixels,
    measured_columns,
    overlay_outlines,
    quality_counts,
    tracks_table,
    trial_summary,
)
from pipeline.vision.flags import (
    flag_frames,
    flag_outside_tank,
    most_flagged_line,
    reason_counts,
    trial_references,
)
from pipeline.vision.follow import Follower, max_gap_frames
from pipeline.vision.head_tail import head_tail_runs, remeasure_slots, runs_of, segment_report
from pipeline.vision.nose_tip import tip_profile
from pipeline.vision.options import VisionOptions
from pipeline.vision.pose import Measurement
from pipeline.vision.recovery import recover_glare
from pipeline.vision.refind import refind_lost, relook_flagged, track_back
from pipeline.vision.result import EXTRA_COLUMNS, TrackResult, summary_line, tracked_columns
from pipeline.vision.scene import body_scaled_options, make_scene, never_found_line
from pipeline.vision.stream import (
    PhaseClock,
    Stream,
    decoder_name,
    follow_all,
    frame_rate,
    learn_window,
    make_follower,
    open_trial_stream,
    peak_rss_mb,
    reset_peak_rss,
)
from pipeline.vision.trajectory import trajectory_outliers

__all__ = ["EXTRA_COLUMNS", "TrackResult", "VisionOptions", "summary_line", "track_video",
           "tracked_columns"]  # fmt: skip


def track_video(
    video_path: str | Path,
    sidecar: Sidecar | str | Path,
    *,
    options: VisionOptions | None = None,
    progress: Any = None,
) -> TrackResult:
    """Track the robot fish in one video.

    Parameters
    ----------
    video_path
        the trial video.
    sidecar
        validated :class:`~pipeline.contract.Sidecar` or the path of ``<trial_id>.json``.
    options : keyword-only
        :class:`~pipeline.vision.options.VisionOptions` (default: the defaults).
    progress : keyword-only
        tqdm-like object; ``update(1)`` per tracked frame (``total`` is set from the
        container's frame count, a hint only).

    Returns
    -------
    TrackResult

    Raises
    ------
    PipelineError
        one line naming the file and the fix: unreadable / zero-frame video, sidecar
        problems, calibration for another resolution, no frame rate, fish never found.
    """
    opts = options or VisionOptions()
    reset_peak_rss()
    clock = PhaseClock(time.perf_counter())
    video_path = Path(video_path)
    if not isinstance(sidecar, Sidecar):
        sidecar_path = Path(sidecar)
        sidecar = load_sidecar(sidecar_path)
    else:
        sidecar_path = video_path.with_suffix(".json")
    stream = open_trial_stream(video_path, sidecar, opts)
    try:
        return _track_stream(stream, sidecar, sidecar_path, opts, progress, clock)
    finally:
        stream.close()


def _track_stream(stream: Stream, sidecar: Sidecar, sidecar_path: Path, opts: VisionOptions,
                  progress: Any, clock: PhaseClock) -> TrackResult:  # fmt: skip
    """Learn, follow every frame, judge the heading over whole runs, then finish."""
    check_frame_size(sidecar, stream.width, stream.height, path=sidecar_path)
    warnings: list[str] = []
    fps = frame_rate(stream, sidecar, sidecar_path, warnings)
    if progress is not None and hasattr(progress, "total") and stream.header_frames:
        progress.total = stream.header_frames
    scene = make_scene(stream.width, stream.height, fps, sidecar, opts, sidecar_path)
    opts = body_scaled_options(opts, scene.body)  # the robot's metre options, to its size
    clock.mark("learn")
    window = learn_window(stream, scene, opts)
    clock.mark("track")
    learned = window.learned
    if learned.buffer_travel_m < 0.3 * scene.body_length:
        warnings.append(
            f"the fish moved only {learned.buffer_travel_m:.2f} m while the background was "
            f"learnt: where it rested the background is uncertain"
        )
    follower = make_follower(scene, learned, opts)
    recs, events = follow_all(stream, follower, window, progress)
    # ---- head-tail over whole runs: body shape and swimming direction ------------------
    flip = head_tail_runs(recs, fps, opts)
    if flip:
        done = remeasure_slots(follower, stream.path, flip, recs)
        for a, b in runs_of(done):
            events.append({"frames": [a, b], "reason": "body shape and swimming direction"})
    clock.mark("post")
    result = finish_trial(follower, stream, recs, warnings, events, window.warnings)
    clock.mark("end")
    result.summary["buffer_frames"] = window.n_frames
    result.summary["learn_source"] = "sampler" if window.sampled_frames else "buffer"
    result.summary["decoder"] = decoder_name(stream)
    result.summary["peak_rss_mb"] = peak_rss_mb()
    result.summary["timing"] = clock.timing(stream)
    return result


def finish_trial(follower: Follower, stream: Stream, recs: dict[int, Measurement | None],
                 warnings: list[str], events: list[dict],
                 learn_warnings: list[str]) -> TrackResult:  # fmt: skip
    """After tracking: re-search, head-tail report, references and flags, recovery,
    trajectory check, table, overlays and summary."""
    sc, opts, fps = follower.scene, follower.opts, follower.scene.fps
    n = stream.n_slots
    warnings = warnings + list(stream.problems)
    refound = set(refind_lost(follower, stream.path, recs, fps))
    refound |= set(track_back(follower, stream.path, recs, fps))
    slots = np.array(sorted(i for i, r in recs.items() if r is not None), dtype=int)
    if slots.size == 0:
        raise PipelineError(never_found_line(
            stream.path, sc, opts, max(2, min(stream.n_decoded, round(20 * fps))),
            f"in any frame; learned contrast {follower.learned.app.snr:.1f} floor sigmas"))
    max_gap = max_gap_frames(opts, fps)
    seg_info = segment_report(recs, slots, max_gap, events, warnings)
    refs = trial_references(recs, slots, refound, opts, sc.geo.mpp, sc.head_cm, warnings,
                            nose_profile=tip_profile(sc.robot))
    cols, n_blobs = measured_columns(recs, slots, n, refs.off, sc.scale)
    reasons = np.full(n, "", dtype=object)
    quality, affected = flag_frames(recs, slots, n, refs, refound, opts,
                                    rigid_head=not (sc.body and sc.body.generic),
                                    reasons=reasons)  # fmt: skip
    relooked = relook_flagged(follower, stream.path, recs, quality, fps)
    if relooked:
        # measured again (another piece of the robot): flagged until their fits recover them
        quality[relooked], affected[relooked] = QUALITY_REFLECTION, True
        reasons[[i for i in relooked if not reasons[i]]] = "refound"
        slots = np.array(sorted(i for i, r in recs.items() if r is not None), dtype=int)
        cols, n_blobs = measured_columns(recs, slots, n, refs.off, sc.scale)
    rec = recover_glare(follower, recs, slots, quality, refs.off, max_gap, affected)
    follower.spec.clear()
    follower.ok_fits.clear()
    apply_fitted(cols, rec.fitted, refs.off)
    if opts.body_fit.cm_from_chain:
        apply_chain(cols, quality)
    outliers = trajectory_outliers(opts.trajectory, fps, quality, cols["x0"], cols["y0"],
                                   cols["theta0"])  # fmt: skip
    reasons[list(outliers)] = "trajectory"
    n_out = flag_outside_tank(quality, cols["x0"], cols["y0"], sc.geo.tank_size_m, reasons)
    if n_out:
        warnings.append(f"{n_out} frame(s) tracked outside the tank corners: flagged wall")
    if outliers:
        warnings.append(
            f"frame(s) {', '.join(str(i) for i in list(outliers)[:5])}"
            f"{' ...' if len(outliers) > 5 else ''} lie more than "
            f"{opts.trajectory.along_mm:g} mm along the track from the motion of the ok "
            f"frames around them: flagged reflection"
        )
    finish_heading_and_pixels(cols, slots, n, sc, warnings)
    df = tracks_table(cols, n_blobs, quality, rec.columns, fps, n)
    counts, undecoded = quality_counts(df, n, stream.n_decoded, len(recs), warnings)
    why = reason_counts(quality, reasons)
    if most_flagged_line(counts, why):
        warnings.append(most_flagged_line(counts, why))
    overlays = overlay_outlines(recs, slots, cols, quality, refs.nose_m, sc,
                                opts.work.overlay_frames)  # fmt: skip
    summary = trial_summary(follower, stream, refs, counts, undecoded,
                            warnings + learn_warnings,
                            {"segments": seg_info, "corrected": events}, rec.summary,
                            refound, outliers)  # fmt: skip
    summary["flag_reasons"] = why
    summary["relooked"] = len(relooked)
    return TrackResult(tracks=df, summary=summary, overlays=overlays)
