"""Decoding a trial video with OpenCV, counting frames by decoding.

``CAP_PROP_FRAME_COUNT`` is only a header value (often estimated from the duration, wrong
for truncated or re-muxed files); frames are counted by decoding.  Each decoded frame's
presentation time (``CAP_PROP_POS_MSEC``) is used only to detect frames the demuxer
*dropped* inside the file (a corrupt middle section): the missing slots are skipped so
that ``t = frame_index / fps`` stays right after them.  When decoding stops before the
header's frame count, the missing tail is reported (and flagged lost by the tracker) --
never silently dropped.

:class:`FrameStream` decodes in a background thread into recycled buffers;
:func:`pure_decode_fps` times the bare ``read`` loop (the throughput yardstick).  The
learning window's second decoder is :class:`pipeline.vision.sampler.WindowSampler`.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.io import PipelineError
from pipeline.vision._slots import SlotClock

#: header frame counts above this many times the decoded count (+100) are not padded.
_HEADER_SANITY = 10.0


def open_capture(path: str | os.PathLike, *, threads: int | None = None) -> cv2.VideoCapture:
    """Open a video with OpenCV, or raise a one-line :class:`PipelineError`.

    ``threads`` sets the decoder's thread count (FFmpeg backend; None = its default).
    """
    p = Path(path)
    if not p.is_file():
        raise PipelineError(f"{p}: video file not found; put <trial_id>.mp4 next to its sidecar")
    if p.stat().st_size == 0:
        raise PipelineError(f"{p}: video file is empty (0 bytes); copy or export the video again")
    cap = None
    if threads is not None:
        cap = cv2.VideoCapture(str(p), cv2.CAP_FFMPEG, [cv2.CAP_PROP_N_THREADS, int(threads)])
        if not cap.isOpened():
            cap.release()
            cap = None
    if cap is None:
        cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        cap.release()
        raise PipelineError(
            f"{p}: cannot open as a video (not a video file, or an .mp4 truncated before its "
            f"index); re-export or copy the video again (ffmpeg -i in -c copy out.mkv may "
            f"rescue a partial file)"
        )
    return cap


def _container_fps(cap: cv2.VideoCapture) -> float | None:
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    # OpenCV reports 0, NaN or absurd values (1000, 90000: a time base) when unknown
    if not math.isfinite(fps) or fps <= 0 or fps > 1000:
        return None
    return fps


def pure_decode_fps(path: str | os.PathLike, *, max_frames: int | None = None) -> dict:
    """Frames per second of a bare ``cv2.VideoCapture.read`` loop (the throughput
    yardstick): ``{"frames", "seconds", "fps"}``."""
    cap = open_capture(path)
    n = 0
    t0 = time.perf_counter()
    try:
        while max_frames is None or n < max_frames:
            ok, _ = cap.read()
            if not ok:
                break
            n += 1
    finally:
        cap.release()
    dt = time.perf_counter() - t0
    return {"frames": n, "seconds": dt, "fps": n / dt if dt > 0 else float("nan")}


# ---- streaming decoder ---------------------------------------------------------------


def _idle_cores(cores: int) -> float:
    """Cores not busy over the last minute (load average), 0 when unknown."""
    try:
        return max(0.0, cores - os.getloadavg()[0])
    except (OSError, AttributeError):
        return 0.0


class _Reader:
    """What the readers share: the counters the tracker reads and the end-of-stream
    checks (nothing decoded; a tail shorter than the header announces)."""

    def _init_counts(self, path: str | os.PathLike, max_frames: int | None) -> None:
        self.path = Path(path)
        self.max_frames = max_frames
        self.problems: list[str] = []
        self.n_decoded = 0
        self.n_slots = 0
        self.truncated = False
        self.decode_seconds = 0.0

    def own(self, frame):
        """The frame itself: it stays valid until :meth:`release`."""
        return frame

    def ready(self) -> bool:
        """Whether the next frame (or the end) can be had without waiting; readers that
        cannot tell say True (the tracker then does no work in between)."""
        return True

    def _finish(self) -> None:
        if self.n_decoded == 0:
            raise PipelineError(
                f"{self.path}: no frame could be decoded (zero-frame or corrupt video); "
                f"re-export the video or check that the file is complete"
            )
        header = self.header_frames
        missing = 0 if header is None else header - self.n_slots
        if self.max_frames is None and missing > max(1, 0.01 * header if header else 0):
            self.truncated = True
            if header <= _HEADER_SANITY * self.n_slots + 100:
                self.problems.append(
                    f"decoding stopped after frame {self.n_slots - 1} but the header "
                    f"announces {header} frames; frames {self.n_slots}-{header - 1} are "
                    f"flagged lost"
                )
                self.n_slots = header
            else:
                self.problems.append(
                    f"decoding stopped after frame {self.n_slots - 1}; the header announces "
                    f"{header} frames (implausible, not padded)"
                )


class _QueueReader(_Reader):
    """A reader thread feeding a bounded queue (:class:`FrameStream`,
    :class:`AvFrameStream`): iteration, and :meth:`close` that stops the thread."""

    def __iter__(self):
        while True:
            item = self._q.get()
            if item is None:
                break
            yield item
        self._thread.join()
        if self._error is not None:
            raise self._error
        self._finish()

    def ready(self) -> bool:
        return not self._q.empty()

    def close(self) -> None:
        """Stop the reader early (the consumer gave up)."""
        self._stop.set()
        while self._thread.is_alive():
            try:
                while True:
                    self._q.get_nowait()
            except Exception:  # noqa: BLE001 - queue.Empty
                pass
            self._thread.join(timeout=0.05)


class FrameStream(_QueueReader):
    """Decodes a video in a background thread into recycled buffers.

    Storing every decoded frame costs more than decoding it (each new 4 MB array is
    page-faulted and zeroed by the kernel: ~2 ms per 1280x1024 frame), so the tracker
    keeps only what it needs (the first seconds for learning, a bank of background
    samples, a short ring for re-measuring) and hands every other frame back with
    :meth:`release`; the reader decodes into released buffers with
    ``cv2.VideoCapture.read(buf)``.  Decoding runs in its own thread (OpenCV releases the
    GIL), in parallel with the tracking when a second core is free.

    Frames are counted by decoding; presentation times (``CAP_PROP_POS_MSEC``) are used
    only to detect frames the demuxer dropped inside the file, whose slots are skipped
    (their rows become lost frames).

    Parameters
    ----------
    path, max_frames
        video file; stop after this many frames (keyword-only).
    queue_size, decoder_threads : keyword-only
        decoded frames the reader may run ahead of the consumer; FFmpeg decoder threads
        (default: one less than the usable cores, at least 1).
    prefault : keyword-only
        frame buffers to allocate and touch ahead of the reader in a helper thread (the
        frames the consumer will keep); 0 = none.

    Raises
    ------
    PipelineError
        missing, empty or non-video file (on construction); no frame decodable (on
        iteration).
    """

    def __init__(self, path: str | os.PathLike, *, max_frames: int | None = None,
                 queue_size: int = 24, decoder_threads: int | None = None,
                 prefault: int = 0) -> None:  # fmt: skip
        import queue
        import threading

        self._init_counts(path, max_frames)
        # The tracker works in parallel with the decoder: on a 2-core machine a
        # 2-thread decoder plus the tracker oversubscribe the cores, so the decoder gets
        # one thread less than there are cores (OpenCV's default is one per core).
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 2
        if decoder_threads is None:
            decoder_threads = max(1, min(cores - 1, 4))
        self.cap = open_capture(self.path, threads=decoder_threads)
        self.width = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.container_fps = _container_fps(self.cap)
        hdr = self.cap.get(cv2.CAP_PROP_FRAME_COUNT)
        self.header_frames = int(hdr) if math.isfinite(hdr) and hdr > 0 else None
        self._free: queue.SimpleQueue = queue.SimpleQueue()
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="video-reader", daemon=True)
        self._thread.start()
        # Buffers the consumer will keep (the learning buffer) are page-faulted and zeroed
        # by the kernel on first touch (~2 ms per 4 MB frame on a VM); touching them in
        # advance on another core takes that off the reader's critical path.
        self._prefault_n = int(prefault)
        if self._prefault_n > 0 and _idle_cores(cores) >= 1.0:
            self._pf = threading.Thread(target=self._prefault, name="video-prefault",
                                        daemon=True)  # fmt: skip
            self._pf.start()

    # ---- reader thread ----------------------------------------------------------------
    def _prefault(self) -> None:
        shape = (self.height, self.width, 3)
        for _ in range(self._prefault_n):
            if self._stop.is_set():
                return
            buf = np.empty(shape, np.uint8)
            buf.fill(0)
            self._free.put(buf)

    def _buffer(self) -> np.ndarray:
        try:
            return self._free.get_nowait()
        except Exception:  # noqa: BLE001 - queue.Empty: allocate a new buffer
            return np.empty((self.height, self.width, 3), np.uint8)

    def _run(self) -> None:
        cap = self.cap
        # OpenCV's positions are in ms, and -1 when it has none
        clock = SlotClock(self.container_fps, 1e-3, negative_ok=False)
        last_slot = -1
        n = 0
        t_read = 0.0
        try:
            while not self._stop.is_set() and (self.max_frames is None or n < self.max_frames):
                buf = self._buffer()
                t0 = time.perf_counter()
                ok, frame = cap.read(buf)
                t_read += time.perf_counter() - t0
                if not ok or frame is None:
                    break
                if frame.ndim == 2:  # a grey video: the tracker works on 3 channels
                    frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
                slot, problem = clock.next(float(cap.get(cv2.CAP_PROP_POS_MSEC))
                                           if clock.active else None)  # fmt: skip
                if problem:
                    self.problems.append(problem)
                last_slot = slot
                n += 1
                self._q.put((slot, frame))
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            self._error = exc
        finally:
            self.decode_seconds = t_read
            self.n_decoded = n
            self.n_slots = last_slot + 1
            cap.release()
            self._q.put(None)

    # ---- consumer -----------------------------------------------------------------------
    def release(self, frame: np.ndarray) -> None:
        """Hand a frame's buffer back to the reader (the array must not be used after)."""
        if frame.shape == (self.height, self.width, 3) and frame.dtype == np.uint8:
            self._free.put(frame)


# ======================================================================================
# PyAV decoder: frames stay in 4:2:0 until a crop of them is looked at
# ======================================================================================

try:  # PyAV (FFmpeg bindings); optional: without it the OpenCV reader is used
    import av as _av
except ImportError:  # pragma: no cover - av is a dependency; kept optional on purpose
    _av = None


def pyav_available() -> bool:
    """Whether the PyAV decoder (:class:`AvFrameStream`) can be used."""
    return _av is not None


class YuvFrame:
    """A decoded 4:2:0 (I420) frame, converted to BGR only where it is looked at.

    ``cv2.VideoCapture.read`` converts every whole frame to BGR (at 1280x1024 40 % of
    its time), while the tracker looks at a crop of ~3 % of the frame.
    ``frame[y0:y1, x0:x1]`` converts just that crop, :meth:`full` the whole frame
    (background samples, the global search).

    The crop is widened to even rows and columns (a chroma sample covers 2 x 2 pixels),
    converted with ``cv2.cvtColor(COLOR_YUV2BGR_I420)`` and trimmed, so a crop equals
    the same region of :meth:`full` exactly (tested).  OpenCV's conversion differs from
    FFmpeg's ``swscale`` (what ``VideoCapture.read`` returns) by 1 DN on average and at
    most 3 DN; every pixel the tracker sees, background included, goes through the same
    conversion.

    Parameters
    ----------
    buf
        (3 h / 2, w) uint8 array: the Y plane, then U, then V (each h/2 x w/2), packed.
    """

    __slots__ = ("buf", "shape")
    dtype = np.dtype(np.uint8)
    ndim = 3

    def __init__(self, buf: np.ndarray) -> None:
        h2, w = buf.shape
        self.buf = buf
        self.shape = (h2 * 2 // 3, w, 3)

    def _planes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, w = self.shape[:2]
        flat = self.buf.reshape(-1)
        q = h * w // 4
        return (self.buf[:h], flat[h * w : h * w + q].reshape(h // 2, w // 2),
                flat[h * w + q :].reshape(h // 2, w // 2))  # fmt: skip

    def __getitem__(self, key: tuple[slice, slice]) -> np.ndarray:
        ys, xs = key
        h, w = self.shape[:2]
        y0, y1, sy = ys.indices(h)
        x0, x1, sx = xs.indices(w)
        if sy != 1 or sx != 1:
            return self.full()[key]
        y1, x1 = max(y0, y1), max(x0, x1)
        if y1 == y0 or x1 == x0:
            return np.zeros((y1 - y0, x1 - x0, 3), np.uint8)
        # even-aligned box around the crop (chroma rows/columns cover two pixels)
        ye0, xe0 = y0 & ~1, x0 & ~1
        ye1, xe1 = min(h, y1 + (y1 & 1)), min(w, x1 + (x1 & 1))
        ch, cw = ye1 - ye0, xe1 - xe0
        Y, U, V = self._planes()
        tmp = np.empty((ch * 3 // 2, cw), np.uint8)
        flat = tmp.reshape(-1)
        q = ch * cw // 4
        tmp[:ch] = Y[ye0:ye1, xe0:xe1]
        flat[ch * cw : ch * cw + q].reshape(ch // 2, cw // 2)[:] = \
            U[ye0 // 2 : ye1 // 2, xe0 // 2 : xe1 // 2]  # fmt: skip
        flat[ch * cw + q :].reshape(ch // 2, cw // 2)[:] = \
            V[ye0 // 2 : ye1 // 2, xe0 // 2 : xe1 // 2]  # fmt: skip
        bgr = cv2.cvtColor(tmp, cv2.COLOR_YUV2BGR_I420)
        if (ye0, xe0, ye1, xe1) != (y0, x0, y1, x1):
            bgr = np.ascontiguousarray(bgr[y0 - ye0 : y1 - ye0, x0 - xe0 : x1 - xe0])
        return bgr

    def i420(self) -> np.ndarray:
        """The frame packed as (3 h / 2, w) I420 (``buf`` itself when it is packed)."""
        return self.buf

    def full(self) -> np.ndarray:
        """The whole frame in BGR (a new (h, w, 3) uint8 array)."""
        return cv2.cvtColor(self.i420(), cv2.COLOR_YUV2BGR_I420)


class _PlaneFrame(YuvFrame):
    """A :class:`YuvFrame` over a decoded av.VideoFrame's own three planes (no copy).

    The views keep the frame's reference-counted buffers alive (FFmpeg's decoder never
    writes into a buffer still referenced), and are read-only.  ``buf`` is None: there
    is no packed buffer to recycle.
    """

    __slots__ = ("planes",)

    def __init__(self, fr) -> None:
        h, w = fr.height, fr.width
        planes = []
        for pl, (pw, ph) in zip(fr.planes, ((w, h), (w // 2, h // 2), (w // 2, h // 2)),
                                strict=True):  # fmt: skip
            a = np.frombuffer(pl, np.uint8).reshape(ph, pl.line_size)[:, :pw]
            a.flags.writeable = False
            planes.append(a)
        self.planes = tuple(planes)
        self.shape = (h, w, 3)
        self.buf = None

    def _planes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.planes

    def i420(self) -> np.ndarray:
        """A packed copy of the three planes."""
        h, w = self.shape[:2]
        return np.concatenate([p.reshape(-1) for p in self.planes]).reshape(h * 3 // 2, w)


def _av_error(path: Path, exc: BaseException) -> PipelineError:
    return PipelineError(
        f"{path}: cannot open as a video (not a video file, or an .mp4 truncated before its "
        f"index: {type(exc).__name__}); re-export or copy the video again (ffmpeg -i in -c "
        f"copy out.mkv may rescue a partial file)"
    )


def open_av(path: str | os.PathLike, threads: int | None):
    """Open ``path`` with PyAV: (container, video stream); one-line errors like
    :func:`open_capture`."""
    p = Path(path)
    if not p.is_file():
        raise PipelineError(f"{p}: video file not found; put <trial_id>.mp4 next to its sidecar")
    if p.stat().st_size == 0:
        raise PipelineError(f"{p}: video file is empty (0 bytes); copy or export the video again")
    try:
        container = _av.open(str(p))
    except Exception as exc:  # noqa: BLE001 - av raises many FFmpegError subclasses
        raise _av_error(p, exc) from None
    if not container.streams.video:
        container.close()
        raise PipelineError(f"{p}: the file holds no video stream; export the video again")
    st = container.streams.video[0]
    # frame threading buffers frames inside the decoder: one thread keeps the decode
    # order simple and leaves the other core to the tracker
    st.thread_type = "NONE" if not threads or threads <= 1 else "AUTO"
    if threads and threads > 1:
        st.thread_count = int(threads)
    return container, st


def av_fps(st, *, prefer_base: bool = False) -> float | None:
    rates = (st.average_rate, st.guessed_rate, st.base_rate)
    for rate in (st.base_rate, *rates) if prefer_base else rates:
        try:
            fps = float(rate) if rate else float("nan")
        except (TypeError, ZeroDivisionError):
            continue
        if math.isfinite(fps) and 0 < fps <= 1000:
            return fps
    return None


def _av_props(reader, st) -> None:
    """Frame size, container frame rate and the header's frame count, from PyAV."""
    reader.width = int(st.codec_context.width)
    reader.height = int(st.codec_context.height)
    reader.container_fps = av_fps(st)
    reader.header_frames = int(st.frames) if st.frames and st.frames > 0 else None


def _i420_ok(fmt_name: str, width: int, height: int) -> bool:
    # yuvj420p is full-range (JPEG): OpenCV's I420 conversion assumes video range
    return fmt_name == "yuv420p" and width % 2 == 0 and height % 2 == 0


def as_frame(fr, size: tuple[int, int] | None = None) -> np.ndarray | YuvFrame:
    """A decoded av.VideoFrame as the tracker takes it: 4:2:0 (of ``size`` (w, h), when
    given) as a :class:`YuvFrame` over the decoder's own planes, no copy (a copy costs
    throughput); any other format converted whole to BGR by FFmpeg."""
    if _i420_ok(fr.format.name, fr.width, fr.height) and (
            size is None or (fr.width, fr.height) == size):  # fmt: skip
        return _PlaneFrame(fr)
    return fr.to_ndarray(format="bgr24")


class AvFrameStream(_QueueReader):
    """Decodes a video with PyAV in a background thread; frames stay 4:2:0.

    The same interface as :class:`FrameStream` (iteration yields ``(slot, frame)``;
    :meth:`release`, :meth:`close`; ``width``, ``height``, ``container_fps``,
    ``header_frames``, ``problems``, ``n_decoded``, ``n_slots``, ``truncated``,
    ``decode_seconds``), but a frame is a :class:`YuvFrame` (for 4:2:0 video) that
    converts to BGR only the crops the tracker looks at, and the decode itself runs on
    one thread, faster than ``VideoCapture.read`` on two
    (docs/decisions/vision-pyav-decoder.md).  Other pixel formats (full-range JPEG, grey,
    4:2:2, odd sizes) are converted whole by FFmpeg.

    A packet that fails to decode is skipped and reported (the frames it held become
    lost slots via the presentation times); decoding stops at a demuxer error (a
    truncated file), and the missing tail is reported as for :class:`FrameStream`.
    """

    def __init__(self, path: str | os.PathLike, *, max_frames: int | None = None,
                 queue_size: int = 24, decoder_threads: int | None = None,
                 prefault: int = 0, queue_mb: float | None = None) -> None:  # fmt: skip
        import queue
        import threading

        del prefault  # FrameStream's option: this reader allocates no frame buffers
        if _av is None:  # pragma: no cover
            raise PipelineError("PyAV is not installed; pip install av, or use the OpenCV reader")
        self._init_counts(path, max_frames)
        self.container, self._st = open_av(self.path, decoder_threads or 1)
        _av_props(self, self._st)
        if queue_mb is not None:  # as many 4:2:0 frames as fit in queue_mb
            frame_mb = 1.5 * self.width * self.height / 1e6
            queue_size = int(np.clip(queue_mb / max(frame_mb, 1e-6), queue_size, 512))
        self.queue_size = int(queue_size)
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="video-reader-av", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        st = self._st
        # frame slots from presentation times at the stream's base rate (FFmpeg's
        # r_frame_rate: every timestamp is a multiple of it); the average rate, which
        # OpenCV reports, is lower when frames are missing inside the file
        clock = SlotClock(av_fps(st, prefer_base=True),
                          float(st.time_base) if st.time_base else None)  # fmt: skip
        last_slot = -1
        n = 0
        bad_packets = 0
        t_dec = 0.0
        try:
            demux = self.container.demux(st)
            while not self._stop.is_set():
                try:
                    packet = next(demux)
                except StopIteration:
                    break
                except Exception as exc:  # noqa: BLE001 - a demuxer error: the file ends
                    self.problems.append(f"demuxing stopped after frame {last_slot} "
                                         f"({type(exc).__name__})")  # fmt: skip
                    break
                t0 = time.perf_counter()
                try:
                    frames = packet.decode()
                except Exception:  # noqa: BLE001 - a corrupt packet is skipped
                    bad_packets += 1
                    frames = []
                done = False
                for fr in frames:
                    item = as_frame(fr, (self.width, self.height))
                    slot, problem = clock.next(fr.pts)
                    if problem:
                        self.problems.append(problem)
                    last_slot = slot
                    n += 1
                    t_dec += time.perf_counter() - t0
                    self._q.put((slot, item))
                    t0 = time.perf_counter()
                    if self.max_frames is not None and n >= self.max_frames:
                        done = True
                        break
                t_dec += time.perf_counter() - t0
                if done:
                    break
            if bad_packets:
                self.problems.append(f"{bad_packets} corrupt packet(s) could not be decoded "
                                     f"and were skipped")  # fmt: skip
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            self._error = exc
        finally:
            self.decode_seconds = t_dec
            self.n_decoded = n
            self.n_slots = last_slot + 1
            self.container.close()
            self._q.put(None)

    def release(self, frame: np.ndarray | YuvFrame) -> None:
        """Nothing to hand back: a frame holds the decoder's planes until it is dropped."""


class ProcFrameStream(_Reader):
    """PyAV decoding in a child process into a ring of shared-memory 4:2:0 frames.

    The interface of :class:`FrameStream`; frames are :class:`YuvFrame` views of the
    ring, valid until :meth:`release` (as with the threaded readers' recycled buffers).
    A decoder *thread* needs the GIL after every frame and waits for the tracker's
    Python code; a process does not (but copies every frame: slower overall,
    docs/decisions/vision-decoder-process.md).  See :mod:`pipeline.vision._decode_worker`
    for the protocol.

    Parameters
    ----------
    path
        the video (4:2:0, even size: checked by :func:`open_stream`).
    max_frames : keyword-only
        stop after this many frames.
    ring : keyword-only
        frames in the shared ring (the child decodes ahead into it).
    threads : keyword-only
        the child's decoder threads.
    """

    def __init__(self, path: str | os.PathLike, *, max_frames: int | None = None,
                 ring: int = 64, threads: int = 1) -> None:  # fmt: skip
        import subprocess
        from multiprocessing import shared_memory

        self._init_counts(path, max_frames)
        container, st = open_av(self.path, 1)
        try:
            _av_props(self, st)
        finally:
            container.close()
        self.ring = int(ring)
        self.threads = max(1, int(threads))
        self._size = self.width * self.height * 3 // 2
        self._shm = shared_memory.SharedMemory(create=True, size=self.ring * self._size)
        self._views = [np.ndarray((self.height * 3 // 2, self.width), np.uint8,
                                  buffer=self._shm.buf, offset=k * self._size)
                       for k in range(self.ring)]  # fmt: skip
        self._error: str | None = None
        worker = Path(__file__).with_name("_decode_worker.py")
        self._proc = subprocess.Popen(
            [sys.executable, str(worker), str(self.path), self._shm.name, str(self.ring),
             str(-1 if self.max_frames is None else int(self.max_frames)), str(self.threads)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)  # fmt: skip

    def _read(self, n: int) -> bytes:
        out = self._proc.stdout
        buf = b""
        while len(buf) < n:
            chunk = out.read(n - len(buf))
            if not chunk:
                raise EOFError
            buf += chunk
        return buf

    def __iter__(self):
        import struct

        try:
            while True:
                kind = struct.unpack("<i", self._read(4))[0]
                if kind == 1:  # FRAME ring slot
                    k, slot = struct.unpack("<2i", self._read(8))
                    yield slot, _RingFrame(self._views[k], k)
                elif kind in (2, 4):  # PROBLEM / ERROR text
                    (n,) = struct.unpack("<i", self._read(4))
                    msg = self._read(n).decode("utf-8", "replace")
                    if kind == 2:
                        self.problems.append(msg)
                    else:
                        self._error = msg
                elif kind == 3:  # END
                    self.n_decoded, self.n_slots = struct.unpack("<2i", self._read(8))
                    (self.decode_seconds,) = struct.unpack("<d", self._read(8))
                    break
                else:
                    raise EOFError
        except EOFError:
            raise PipelineError(
                f"{self.path}: the decoder process stopped unexpectedly (exit code "
                f"{self._proc.poll()}); retry with --decoder opencv and report the video"
            ) from None
        if self._error is not None and self.n_decoded == 0:
            raise _av_error(self.path, RuntimeError(self._error))
        self._finish()

    def ready(self) -> bool:
        import select

        try:
            return bool(select.select([self._proc.stdout], [], [], 0)[0])
        except (OSError, ValueError):
            return True

    def own(self, frame: YuvFrame) -> YuvFrame:
        """A copy of a ring frame that stays valid, its slot handed back at once."""
        if isinstance(frame, _RingFrame):
            copy = YuvFrame(frame.buf.copy())
            self.release(frame)
            return copy
        return frame

    def release(self, frame: np.ndarray | YuvFrame) -> None:
        """Hand a frame's ring slot back to the decoder (the frame must not be used after)."""
        if isinstance(frame, _RingFrame) and frame.ring >= 0:
            k, frame.ring = frame.ring, -1
            try:
                self._proc.stdin.write(k.to_bytes(4, "little", signed=True))
            except (BrokenPipeError, OSError, ValueError):
                pass

    def close(self) -> None:
        """Stop the decoder and free the ring (frames of it must not be used after)."""
        proc = getattr(self, "_proc", None)
        if proc is not None:
            try:
                proc.stdin.write((-1).to_bytes(4, "little", signed=True))
                proc.stdin.close()
            except (BrokenPipeError, OSError, ValueError):
                pass
            try:
                proc.wait(timeout=2.0)
            except Exception:  # noqa: BLE001 - it hangs: kill it
                proc.kill()
                proc.wait()
            proc.stdout.close()
            self._proc = None
        shm = getattr(self, "_shm", None)
        if shm is not None:
            self._views = []
            try:
                shm.close()
            except BufferError:  # a view is still alive: the segment goes with the process
                pass
            try:
                shm.unlink()
            except FileNotFoundError:
                pass
            self._shm = None

    def __del__(self) -> None:  # pragma: no cover - safety net
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass


class _RingFrame(YuvFrame):
    """A :class:`YuvFrame` that is a slot of a :class:`ProcFrameStream`'s ring."""

    __slots__ = ("ring",)

    def __init__(self, buf: np.ndarray, ring: int) -> None:
        super().__init__(buf)
        self.ring = ring


def _shm_free_bytes() -> int:
    try:
        st = os.statvfs("/dev/shm")
        return st.f_bavail * st.f_frsize
    except (OSError, AttributeError):
        return 0


def open_stream(path: str | os.PathLike, *, decoder: str = "auto", **kwargs
                ) -> FrameStream | AvFrameStream | ProcFrameStream:  # fmt: skip
    """A frame stream of ``path``: PyAV (``decoder="pyav"``, the default when installed)
    or OpenCV (``"opencv"``); keyword arguments as for :class:`FrameStream`, and for
    PyAV ``queue_mb`` (frames decoded ahead) and ``process`` (decode in a child process,
    :class:`ProcFrameStream`, for 4:2:0 video when ``/dev/shm`` has room; else a
    thread, :class:`AvFrameStream`)."""
    if decoder not in ("auto", "pyav", "opencv"):
        raise ValueError(f"decoder must be 'auto', 'pyav' or 'opencv', not {decoder!r}")
    queue_mb = kwargs.pop("queue_mb", None)
    process = kwargs.pop("process", False)
    if decoder == "pyav" or (decoder == "auto" and _av is not None):
        if process:
            ring = _ring_for(path, queue_mb, kwargs.get("queue_size", 24))
            if ring:
                return ProcFrameStream(path, max_frames=kwargs.get("max_frames"), ring=ring,
                                       threads=kwargs.get("decoder_threads") or 1)  # fmt: skip
        return AvFrameStream(path, queue_mb=queue_mb, **kwargs)
    return FrameStream(path, **kwargs)


def _ring_for(path: str | os.PathLike, queue_mb: float | None, queue_size: int) -> int:
    """Ring frames for a :class:`ProcFrameStream` of ``path``, or 0 when it cannot be used
    (not 4:2:0 or an odd size, not openable: the threaded reader reports why; too little
    shared memory -- a container's /dev/shm is often 64 MB)."""
    try:
        container, st = open_av(path, 1)
    except PipelineError:
        return 0
    try:
        w, h = int(st.codec_context.width), int(st.codec_context.height)
        fmt = st.codec_context.pix_fmt or ""
    finally:
        container.close()
    if not _i420_ok(fmt, w, h):
        return 0
    frame_b = w * h * 3 // 2
    want = queue_size if queue_mb is None else int(queue_mb * 1e6 / frame_b)
    # the tracker holds up to ~24 frames (its head-tail ring, the frame in hand) besides
    # those decoded ahead
    ring = int(np.clip(want, queue_size, 512)) + 32
    if ring * frame_b > 0.5 * _shm_free_bytes():
        return 0
    return ring
