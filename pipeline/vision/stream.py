"""The frame stream of one trial: decoding, learning window, following, timing, memory.

The speed machinery sits here, behind :func:`open_trial_stream`, :func:`learn_window`
and :func:`follow_all`; none of it changes the tracks:

* the decoder runs ahead of the tracker in a reader thread (PyAV: frames stay 4:2:0 and
  only the crops looked at are converted; or OpenCV) or, optionally, a child process;
* the learning window's samples come from a second decoder (:class:`WindowSampler`), so
  the frames are tracked as they arrive and handed back; with the OpenCV reader the
  window's decoded frames are held instead;
* while the tracker waits for the decoder it runs the recovery's early-known template
  fits (:mod:`._speculative`);
* the phases' wall and CPU times and the trial's peak memory go into the summary.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.contract import Sidecar
from pipeline.io import PipelineError
from pipeline.vision._speculative import SpeculativeFits
from pipeline.vision.follow import Follower, max_gap_frames
from pipeline.vision.gates import predict
from pipeline.vision.head_tail import SegmentCheck
from pipeline.vision.learn import Learned, learn
from pipeline.vision.options import VisionOptions
from pipeline.vision.pose import Measurement
from pipeline.vision.recovery import censored_fit
from pipeline.vision.sampler import WindowSampler
from pipeline.vision.scene import Scene, never_found_line
from pipeline.vision.video import (
    AvFrameStream,
    FrameStream,
    ProcFrameStream,
    open_stream,
    pyav_available,
)

Stream = FrameStream | AvFrameStream | ProcFrameStream
#: the most frames a learning buffer is pre-faulted for (a hint only)
PREFAULT_MAX = 2000


def open_trial_stream(video_path: Path, sidecar: Sidecar, opts: VisionOptions) -> Stream:
    """The trial's frame reader, with the options' decoder and queue.

    The OpenCV reader may run half a second ahead: every queued frame is a full BGR
    frame (a longer queue holds more memory without being faster); its buffer frames
    are pre-faulted in a helper thread.  The PyAV reader decodes ahead into
    ``decoder.reader_queue_mb`` of 4:2:0 frames while the background is learnt (its core
    is otherwise idle then).
    """
    dec = opts.decoder
    sampled = dec.sample_decoder and (
        dec.decoder == "pyav" or (dec.decoder == "auto" and pyav_available()))
    prefault = 0 if sampled else _expected_buffer(video_path, sidecar, opts) + dec.queue_frames
    return open_stream(video_path, decoder=dec.decoder, max_frames=opts.work.max_frames,
                       queue_size=dec.queue_frames, queue_mb=dec.reader_queue_mb,
                       decoder_threads=dec.threads, process=dec.process,
                       prefault=prefault)  # fmt: skip


def _expected_buffer(video_path: Path, sidecar: Sidecar, opts: VisionOptions) -> int:
    """Frames the learning buffer will hold (from the header: a hint for pre-faulting)."""
    cap = cv2.VideoCapture(str(video_path))
    try:
        fps = sidecar.fps or cap.get(cv2.CAP_PROP_FPS) or 30.0
        n = cap.get(cv2.CAP_PROP_FRAME_COUNT)
    finally:
        cap.release()
    want = int(round(opts.background.buffer_s * float(fps)))
    if math.isfinite(n) and n > 0:
        want = min(want, int(n))
    return max(0, min(want, PREFAULT_MAX))


def frame_rate(stream: Stream, sidecar: Sidecar, sidecar_path: Path,
               warnings: list[str]) -> float:  # fmt: skip
    """The fps used: the sidecar's (a disagreeing container fps is a warning), else the
    container's.

    Raises
    ------
    PipelineError
        neither says.
    """
    if sidecar.fps is not None:
        fps = float(sidecar.fps)
        cfps = stream.container_fps
        if cfps is not None and abs(cfps - fps) > 0.01 * fps:
            warnings.append(
                f"fps mismatch: container says {cfps:g} fps, sidecar says {fps:g} fps; the "
                f"sidecar's value is used (t = frame / {fps:g})"
            )
        return fps
    if stream.container_fps is not None:
        return stream.container_fps
    raise PipelineError(
        f"{sidecar_path}: key 'fps' missing and the video reports no frame rate; add "
        f"\"fps\": <frames per second> to the sidecar"
    )


@dataclass
class LearningWindow:
    """The learning step's outcome and the frames it held.

    Attributes
    ----------
    learned : what was learnt (:class:`~.learn.Learned`).
    buffer : decoded frames held (OpenCV reader; empty with the sampler), tracked first.
    sampled_frames : frames of the window the sampler took samples from (0: buffer).
    n_frames : frames of the learning window.
    exhausted : the video ended inside the window.
    frames : the stream's iterator (the frames after the buffer).
    warnings : what learning found the user should know.
    """

    learned: Learned
    buffer: list[tuple[int, np.ndarray]]
    sampled_frames: int
    n_frames: int
    exhausted: bool
    frames: Iterator
    warnings: list[str] = field(default_factory=list)


def _grow_target(n_now: int, travel_m: float, found: bool, need: float, step_n: int,
                 limit: int) -> int:  # fmt: skip
    """Frames the window grows to: where the fish's pace says it will have travelled
    far enough (each re-learn costs as much as decoding ~50 frames), else doubling."""
    target = int(1.3 * n_now * need / travel_m) if found and travel_m > 0.05 else 2 * n_now
    return min(limit, max(target, n_now + step_n // 2))


def learn_window(stream: Stream, scene: Scene, opts: VisionOptions) -> LearningWindow:
    """Learn background and appearance from the first ``background.buffer_s`` seconds,
    extended (up to ``max_buffer_s``) until the fish has swum a body length plus twice
    ``exclusion_margin_m`` away from where it rested: the background there is reliable
    only once it has left.

    Raises
    ------
    PipelineError
        the fish is never found.
    """
    bo = opts.background
    fps = scene.fps
    step_n = max(30, int(round(bo.buffer_s * fps)))
    limit = max(step_n, int(round(bo.max_buffer_s * fps)))
    need = scene.body_length + 2 * bo.exclusion_margin_m
    warnings: list[str] = []
    frames_iter = iter(stream)
    buffer: list[tuple[int, np.ndarray]] = []
    exhausted = False

    def fill(n: int) -> None:
        nonlocal exhausted
        for item in frames_iter:
            # a frame of a process reader's ring is copied: the buffer may hold more
            # frames than the ring
            buffer.append((item[0], stream.own(item[1])))
            if len(buffer) >= n:
                return
        exhausted = True

    learned, sampled = _learn_from_sampler(stream, scene, opts, need, warnings)
    if not sampled:
        fill(step_n)
        if not buffer:
            fill(1)  # raises "no frame could be decoded"
        learned = learn(scene, opts, [f for _, f in buffer], warnings)
        while not exhausted and len(buffer) < limit and learned.buffer_travel_m < need:
            fill(_grow_target(len(buffer), learned.buffer_travel_m, learned.found, need,
                              step_n, limit))  # fmt: skip
            learned = learn(scene, opts, [f for _, f in buffer], warnings)
    if not learned.found:
        n_win = max(len(buffer), sampled)
        raise PipelineError(never_found_line(
            stream.path, scene, opts, n_win, f"no elongated blob of the body's size recurs "
            f"in the {n_win} frames ({n_win / fps:.1f} s) learnt from"))
    return LearningWindow(learned=learned, buffer=buffer, sampled_frames=sampled,
                          n_frames=len(buffer) if buffer else sampled, exhausted=exhausted,
                          frames=frames_iter, warnings=warnings)


def _learn_from_sampler(stream: Stream, scene: Scene, opts: VisionOptions, need: float,
                        warnings: list[str]) -> tuple[Learned | None, int]:  # fmt: skip
    """Learn from samples a second decoder takes from the first frames; what was learnt
    and the frames of the learning window, or ``(None, 0)`` when the buffer must be used
    (OpenCV reader, option off, nothing decodes).  The window and its growth are the
    buffer's, frame for frame."""
    bo = opts.background
    if not opts.decoder.sample_decoder or isinstance(stream, FrameStream):
        return None, 0
    sampler = WindowSampler(stream.path, n=max(5, bo.samples))
    step_n = max(30, int(round(bo.buffer_s * scene.fps)))
    limit = max(step_n, int(round(bo.max_buffer_s * scene.fps)))
    # the reader decodes ahead meanwhile (started at once: deferring it until the
    # samples were in gave the sampler both cores but cost throughput)
    samples, ended = sampler.take(step_n)
    if len(samples) < 2:
        return None, 0  # nothing decodes: the reader says why
    n_now = sampler.decoded
    learned = learn(scene, opts, [f for _, f in samples], warnings)
    while not ended and n_now < limit and learned.buffer_travel_m < need:
        samples, ended = sampler.take(_grow_target(n_now, learned.buffer_travel_m,
                                                   learned.found, need, step_n, limit))
        n_now = sampler.decoded
        learned = learn(scene, opts, [f for _, f in samples], warnings)
    return learned, n_now


def make_follower(scene: Scene, learned: Learned, opts: VisionOptions) -> Follower:
    """The follower, with the recovery's fits to do while the decoder is behind."""
    max_gap = max_gap_frames(opts, scene.fps)
    spec = SpeculativeFits(
        scene.geo.mpp, censored_fit(opts.recovery), horizon=max_gap + 1,
        predict=lambda trusted, keys, i: predict(trusted, keys, i, max_gap),
        enabled=opts.decoder.fits_while_tracking)  # fmt: skip
    return Follower(scene, learned, opts, spec)


def follow_all(stream: Stream, follower: Follower, window: LearningWindow,
               progress: Any = None) -> tuple[dict[int, Measurement | None], list[dict]]:
    """Track every frame, the buffered ones first; the measurements by frame (None:
    lost) and the head-tail corrections made while tracking.

    Now and then a tracked frame (fish masked out) replaces the oldest background sample
    (not the learning window's frames: they are what it was learnt from).
    """
    recs: dict[int, Measurement | None] = {}
    sample_ids = follower.learned.sample_ids
    bank_every = max(1, int(round(follower.opts.background.bank_every_s * follower.scene.fps)))

    def retire(item: tuple[int, np.ndarray]) -> None:
        if id(item[1]) not in sample_ids:
            stream.release(item[1])

    check = SegmentCheck(follower, recs, retire)

    def handle(slot: int, frame: np.ndarray, from_buffer: bool) -> None:
        meas = follower.track_frame(slot, frame)
        recs[slot] = meas
        follower.spec.advance(slot)
        check.hold(slot, frame)
        if progress is not None:
            progress.update(1)
        if meas is None:
            return
        check.add(meas)
        ref_area = follower.state.ref_area
        if not from_buffer and slot % bank_every == 0 and ref_area:
            if 0.7 <= meas.area_px / ref_area <= 1.4:
                follower.bank(frame, meas)

    try:
        for slot, frame in window.buffer:
            handle(int(slot), frame, True)
        window.buffer.clear()  # the ring and the samples still hold what they need
        if not window.exhausted:
            spec = follower.spec
            for slot, frame in window.frames:
                handle(int(slot), frame, int(slot) < window.sampled_frames)
                # the decoder is behind: a template fit the recovery will want meanwhile
                while spec.pending and not stream.ready():
                    spec.run_one()
        check.flush()
        follower.fits.drain()  # every frame's chain and template fit is in
    finally:
        follower.fits.close()
    return recs, check.events


class PhaseClock:
    """Wall and tracking-thread CPU time at the phases' boundaries."""

    def __init__(self, t_start: float) -> None:
        self.t_start = t_start
        self.marks: dict[str, tuple[float, float]] = {}

    def mark(self, name: str) -> None:
        self.marks[name] = (time.perf_counter(), time.thread_time())

    def timing(self, stream: Stream) -> dict[str, Any]:
        """The summary's ``timing`` (phases ``learn``, ``track``, ``post``)."""
        (wl, cl), (wt, ct), (wp, cp), (we, ce) = (
            self.marks[k] for k in ("learn", "track", "post", "end"))
        n_dec = stream.n_decoded
        return {
            "decode_s": stream.decode_seconds,
            "learn_s": wt - wl,
            "track_s": wp - wt,
            "post_s": we - wp,
            "total_s": we - self.t_start,
            "decode_fps": n_dec / stream.decode_seconds if stream.decode_seconds > 0 else None,
            "tracking_fps": n_dec / (we - self.t_start),
            # the tracking thread's own CPU time per phase (wall time minus waiting, and a
            # figure that does not grow with other processes' load)
            "cpu_learn_s": ct - cl,
            "cpu_track_s": cp - ct,
            "cpu_post_s": ce - cp,
        }


def decoder_name(stream: Stream) -> str:
    """The summary's ``decoder``: ``pyav``, ``pyav-process`` or ``opencv``."""
    return {AvFrameStream: "pyav", ProcFrameStream: "pyav-process"}.get(type(stream), "opencv")


def reset_peak_rss() -> None:
    """Start this process's memory high-water mark afresh (Linux; elsewhere nothing).

    So :func:`peak_rss_mb` reports one trial's own peak when several are tracked in one
    process (the folder CLI), not the largest so far.
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process, MB (None where not reported).

    Linux: ``VmHWM`` of ``/proc/self/status``, since the last :func:`reset_peak_rss`.
    ``getrusage``'s high-water mark is not used there: a process started by a larger
    one (``subprocess`` from the bench) inherits its parent's size as a floor.
    Elsewhere the ``getrusage`` figure, an upper bound.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource
    except ImportError:  # pragma: no cover - not on POSIX
        return None
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports KiB, macOS bytes
    return float(kb) / (1024.0**2 if sys.platform == "darwin" else 1024.0)
