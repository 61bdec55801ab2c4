"""Decoder process of :class:`pipeline.vision.video.ProcFrameStream` (run as a script).

Why a process: the tracker's main thread runs Python between its compiled kernels, and a
reader *thread* needs the GIL after every decoded frame (frame objects, plane copies,
the queue) and waits for the tracker (docs/decisions/vision-pyav-decoder.md).  In its own
process the decoder never waits for the tracker's GIL.

Run as ``python _decode_worker.py VIDEO SHM_NAME RING MAX_FRAMES [THREADS]`` by the
parent, which
owns the shared memory (``RING`` slots of one packed I420 frame each).  Only the standard
library and PyAV are imported (numpy only when the planes are padded), so it starts in
~0.1 s.

Protocol (little-endian int32 words):

* parent -> child (stdin): a ring slot the parent is done with; -1 = stop.
* child -> parent (stdout): ``FRAME ring slot``; ``PROBLEM n`` + n bytes of UTF-8;
  ``END n_decoded n_slots`` + float64 decode seconds; ``ERROR n`` + n bytes.
"""

from __future__ import annotations

import math
import os
import struct
import sys
import time

# run as a script, so its folder is on sys.path: the shared slot clock is imported from
# there, not through the package (whose __init__ imports the tracker's dependencies)
from _slots import SlotClock

FRAME, PROBLEM, END, ERROR = 1, 2, 3, 4


def _write(out, *words: int) -> None:
    out.write(struct.pack(f"<{len(words)}i", *words))


def _text(out, kind: int, msg: str) -> None:
    b = msg.encode("utf-8", "replace")
    _write(out, kind, len(b))
    out.write(b)


def _copy_planes(fr, mv: memoryview, off: int, w: int, h: int) -> None:
    """Pack the frame's Y, U, V planes at ``off`` (no padding between rows)."""
    for plane, (pw, ph) in zip(fr.planes, ((w, h), (w // 2, h // 2), (w // 2, h // 2)),
                               strict=True):  # fmt: skip
        ls = plane.line_size
        src = memoryview(plane)
        if ls == pw:
            mv[off : off + pw * ph] = src[: pw * ph]
        else:  # padded rows
            for r in range(ph):
                mv[off + r * pw : off + (r + 1) * pw] = src[r * ls : r * ls + pw]
        off += pw * ph


def _stream_fps(st) -> float | None:
    """The stream's frame rate (base, average or guessed rate; None: none plausible)."""
    for rate in (st.base_rate, st.average_rate, st.guessed_rate):
        try:
            v = float(rate) if rate else float("nan")
        except (TypeError, ZeroDivisionError):
            continue
        if math.isfinite(v) and 0 < v <= 1000:
            return v
    return None


def main(argv: list[str]) -> int:
    from multiprocessing import resource_tracker, shared_memory

    import av

    path, shm_name, ring, max_frames = argv[0], argv[1], int(argv[2]), int(argv[3])
    threads = int(argv[4]) if len(argv) > 4 else 1
    out = os.fdopen(sys.stdout.fileno(), "wb", buffering=0)
    inp = os.fdopen(sys.stdin.fileno(), "rb", buffering=0)
    shm = shared_memory.SharedMemory(name=shm_name)
    # the parent owns (and unlinks) the segment: this process must not clean it up
    try:
        resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001
    except Exception:  # noqa: BLE001 - older Pythons: nothing registered
        pass
    mv = shm.buf
    free = list(range(ring))[::-1]

    def take() -> int | None:
        while not free:
            b = inp.read(4)
            if len(b) < 4:
                return None
            (k,) = struct.unpack("<i", b)
            if k < 0:
                return None
            free.append(k)
        return free.pop()

    n = 0
    last_slot = -1
    t_dec = 0.0
    try:
        container = av.open(path)
        st = container.streams.video[0]
        if threads > 1:  # frame threads: more CPU in all, done sooner when a core idles
            st.thread_type = "FRAME"
            st.thread_count = threads
        else:
            st.thread_type = "NONE"
        w, h = st.codec_context.width, st.codec_context.height
        size = w * h * 3 // 2
        clock = SlotClock(_stream_fps(st), float(st.time_base) if st.time_base else None)
        bad = 0
        stop = False
        demux = container.demux(st)
        while not stop:
            t0 = time.perf_counter()
            try:
                packet = next(demux)
            except StopIteration:
                break
            except Exception as exc:  # noqa: BLE001 - a demuxer error: the file ends
                _text(out, PROBLEM, f"demuxing stopped after frame {last_slot} "
                                    f"({type(exc).__name__})")  # fmt: skip
                break
            try:
                frames = packet.decode()
            except Exception:  # noqa: BLE001 - a corrupt packet is skipped
                bad += 1
                frames = []
            t_dec += time.perf_counter() - t0
            for fr in frames:
                k = take()
                if k is None:
                    stop = True
                    break
                t0 = time.perf_counter()
                _copy_planes(fr, mv, k * size, w, h)
                slot, problem = clock.next(fr.pts)
                if problem:
                    _text(out, PROBLEM, problem)
                last_slot = slot
                n += 1
                t_dec += time.perf_counter() - t0
                _write(out, FRAME, k, slot)
                if 0 <= max_frames <= n:
                    stop = True
                    break
        if bad:
            _text(out, PROBLEM, f"{bad} corrupt packet(s) could not be decoded and were skipped")
        container.close()
    except BrokenPipeError:
        return 0
    except Exception as exc:  # noqa: BLE001 - handed to the parent
        try:
            _text(out, ERROR, f"{type(exc).__name__}: {exc}")
        except BrokenPipeError:
            return 0
    try:
        _write(out, END, n, last_slot + 1)
        out.write(struct.pack("<d", t_dec))
    except BrokenPipeError:
        pass
    del mv
    shm.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
