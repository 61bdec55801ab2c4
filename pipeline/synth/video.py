"""Atomic video writer of the virtual tank (mp4v in .mp4, or MJPG in .avi)."""

from __future__ import annotations

import os
import queue
import tempfile
import threading
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from pipeline.io import PipelineError

#: default FourCC per container suffix.
DEFAULT_CODECS = {".mp4": "mp4v", ".avi": "MJPG", ".mkv": "mp4v"}


def write_video(
    path: str | os.PathLike,
    frames: Iterable[np.ndarray],
    fps: float,
    *,
    codec: str | None = None,
    quality: float | None = None,
    bitrate: float | None = None,
    threaded: bool = True,
) -> int:
    """Write BGR uint8 frames to ``path`` atomically; returns the number of frames.

    The video is encoded into a temporary file next to ``path`` (same suffix, so the
    container is chosen the same way) and moved into place with :func:`os.replace`;
    an interrupted or failing write leaves no partial video behind.

    With ``threaded`` (default) the encoder runs in a background thread fed through a
    short queue, overlapped with whatever produces the frames (the renderer): both
    release the GIL in OpenCV, and encoding costs about as much as rendering.  The
    output is the same as unthreaded (frames are encoded in order by one encoder).

    Parameters
    ----------
    path
        ``.mp4`` (default codec mp4v), ``.avi`` (MJPG) or ``.mkv``.
    frames
        (H, W, 3) uint8 frames of one size (a generator is consumed lazily).
    fps
        frame rate stored in the container.
    codec : keyword-only
        FourCC, e.g. ``"mp4v"``, ``"MJPG"``; default by suffix.
    quality : keyword-only
        0..100 encoder quality where the backend supports it (MJPG); None = default.
    bitrate : keyword-only
        target bits per second of the mp4v encoder, as a camera's recording setting
        (OpenCV's default is near-lossless: ~20 Mbit/s for a noisy 1280x1024 frame at
        30 fps, and slower to encode); ignored for MJPG; None = OpenCV's default.
    threaded : keyword-only
        encode in a background thread; the frames must then not be modified after
        they are yielded (each must be its own array, not a reused buffer).

    Raises
    ------
    PipelineError
        when the encoder cannot be opened or a frame has the wrong size/type.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    fourcc_name = _fourcc(path, codec, fps)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{suffix}", dir=path.parent)
    os.close(fd)
    writer: cv2.VideoWriter | None = None
    encoder: _Encoder | None = None
    n = 0
    try:
        size: tuple[int, int] | None = None
        for frame in frames:
            _check_frame(path, frame, n, size)
            if writer is None:
                size = (frame.shape[1], frame.shape[0])
                writer = _open_writer(path, tmp, fourcc_name, fps, size,
                                      quality=quality, bitrate=bitrate)
                if threaded:
                    encoder = _Encoder(writer)
            if encoder is not None:
                encoder.put(np.ascontiguousarray(frame))
            else:
                writer.write(np.ascontiguousarray(frame))
            n += 1
        if writer is None:
            raise PipelineError(f"{path}: no frames to write")
        if encoder is not None:
            encoder.close()
            encoder = None
        writer.release()
        writer = None
        os.replace(tmp, path)
    finally:
        if encoder is not None:
            encoder.close(abandon=True)
        if writer is not None:
            writer.release()
        if os.path.exists(tmp):
            os.unlink(tmp)
    return n


def _fourcc(path: Path, codec: str | None, fps: float) -> str:
    """The FourCC to encode ``path`` with (``codec`` or the suffix's default).

    Raises
    ------
    PipelineError
        for an unknown suffix, a codec name that is not 4 characters, or fps <= 0.
    """
    fourcc_name = codec or DEFAULT_CODECS.get(path.suffix.lower())
    if fourcc_name is None or len(fourcc_name) != 4:
        raise PipelineError(
            f"{path}: unsupported video suffix or codec {codec!r}; use .mp4 or .avi"
        )
    if not fps > 0:
        raise PipelineError(f"{path}: fps must be positive, got {fps}")
    return fourcc_name


def _check_frame(path: Path, frame: np.ndarray, n: int, size: tuple[int, int] | None) -> None:
    """Refuse frame ``n`` unless it is (H, W, 3) uint8 of the first frame's ``size``.

    ``size`` is None for the first frame (any size is accepted then).
    """
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise PipelineError(
            f"{path}: frame {n} must be (H, W, 3) uint8, got {frame.dtype} {frame.shape}"
        )
    if size is not None and (frame.shape[1], frame.shape[0]) != size:
        raise PipelineError(
            f"{path}: frame {n} has size {frame.shape[1]}x{frame.shape[0]}, expected {size}"
        )


def _open_writer(path: Path, tmp: str, fourcc_name: str, fps: float, size: tuple[int, int], *,
                 quality: float | None, bitrate: float | None) -> cv2.VideoWriter:
    """An open ``cv2.VideoWriter`` on the temporary file ``tmp`` (errors name ``path``).

    ``bitrate`` is passed to the mp4v encoder only; ``quality`` is set where given.
    """
    params = []
    if bitrate is not None and fourcc_name.lower() == "mp4v":
        params = [cv2.VIDEOWRITER_PROP_BITRATE, int(round(bitrate))]
    writer = cv2.VideoWriter(
        tmp, cv2.VideoWriter_fourcc(*fourcc_name), float(fps), size, params
    )
    if not writer.isOpened():
        writer.release()
        raise PipelineError(
            f"{path}: cannot open a {fourcc_name} encoder; try codec='MJPG' with .avi"
        )
    if quality is not None:
        writer.set(cv2.VIDEOWRITER_PROP_QUALITY, float(quality))
    return writer


class _Encoder:
    """Feeds an open ``cv2.VideoWriter`` from a background thread, in order.

    The queue holds at most ``depth`` frames, so a fast producer waits for the encoder
    (bounded memory) and a slow one never starves it for long.
    """

    _STOP = None

    def __init__(self, writer: cv2.VideoWriter, depth: int = 3) -> None:
        self._writer = writer
        self._queue: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._abandon = False
        self._thread = threading.Thread(target=self._run, name="video-encoder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is self._STOP:
                return
            if self._error is None and not self._abandon:
                try:
                    self._writer.write(frame)
                except BaseException as exc:  # re-raised in the producer's thread
                    self._error = exc

    def put(self, frame: np.ndarray) -> None:
        """Queue one frame (blocks while the queue is full); re-raises encoder errors."""
        if self._error is not None:
            raise self._error
        self._queue.put(frame)

    def close(self, *, abandon: bool = False) -> None:
        """Wait until every queued frame is encoded (or drop them with ``abandon``)."""
        self._abandon = abandon
        self._queue.put(self._STOP)
        self._thread.join()
        if self._error is not None and not abandon:
            raise self._error


def video_info(path: str | os.PathLike) -> dict:
    """Frame count, fps and size of a video as OpenCV reads it."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise PipelineError(f"{path}: cannot open the video")
        return {
            "frames": int(cap.get(cv2.CAP_PROP_FRAME_COUNT)),
            "fps": float(cap.get(cv2.CAP_PROP_FPS)),
            "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        }
    finally:
        cap.release()
