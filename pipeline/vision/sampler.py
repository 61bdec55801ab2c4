"""The learning window's background samples, from a second decoder: :class:`WindowSampler`.

Why a second decoder: holding every decoded frame of the first seconds until the last
sample arrives costs ~1 GB at 1280x1024, and keyframes decoded alone differ from the
frames tracked (docs/decisions/vision-sample-decoder.md).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pipeline.vision.video import YuvFrame, as_frame, av_fps, open_av


class WindowSampler:
    """Background samples spread over the first frames, from a second decoder.

    The tracker learns the background from ``n`` frames spread evenly over the first
    seconds of a trial.  Holding every decoded frame until the last sample arrives costs
    ~1 GB at 1280x1024 and leaves the tracker idle; keyframes decoded alone are cheap
    but differ from the frames tracked (intra-coded: other noise and blocking; on the
    hard variant; docs/decisions/vision-sample-decoder.md).  This decoder runs through
    the window on two threads (while the tracker waits and the reader's queue is full)
    and keeps only the sample frames: the same slots as from a buffer of the window
    (``linspace(0, frames - 1, n)`` rounded), so the background is the same.  When the
    keyframes are frequent it seeks to the one before each sample instead (``seek``).
    A longer window decodes again (rare: a fish that rests for long).

    Parameters
    ----------
    path
        the video.
    n
        samples per window.
    threads
        decoder threads (sequential decoding).
    seek
        seek to keyframes when that decodes at most 60 % of the window's frames.
    """

    def __init__(self, path: str | os.PathLike, *, n: int, threads: int = 2,
                 seek: bool = True) -> None:  # fmt: skip
        self.path = Path(path)
        self.n = int(n)
        self.threads = int(threads)
        self.seek = bool(seek)
        self.seeks = 0  # windows taken by seeking (the rest: decoded in sequence)
        self.decoded = 0  # frames of the last window (the window, or the video if shorter)

    def _seek_plan(self, container, st, slots: list[int], last: int
                   ) -> tuple[list[tuple[int, int | None]], float, float] | None:  # fmt: skip
        """Where to seek for each sample, when seeking decodes fewer frames.

        From the packets alone (no decoding): the keyframes' slots.  A sample is decoded
        from the last keyframe before it (seek), or onward from the sample before it
        when that is nearer.  None (decode in sequence) when it would not save 40 % of
        the frames (long groups of pictures), or the timestamps do not allow it.

        Returns (plan, pts0, ticks per frame); plan = [(slot, keyframe slot, seek)].
        """
        fps = av_fps(st, prefer_base=True)
        tb = float(st.time_base) if st.time_base else 0.0
        if not fps or tb <= 0:
            return None
        ticks = 1.0 / (fps * tb)
        pts0 = None
        keys: list[int] = []
        reached = False
        for p in container.demux(st):
            if p.size == 0:
                continue
            if p.pts is None:
                return None
            if pts0 is None:
                if not p.is_keyframe:
                    return None
                pts0 = p.pts
            slot = int(round((p.pts - pts0) / ticks))
            if p.is_keyframe and slot <= last:
                keys.append(slot)
            t_dec = p.dts if p.dts is not None else p.pts
            if (t_dec - pts0) / ticks > last + 4:  # past the window in decoding order
                reached = True
                break
        if not reached or not keys:
            return None  # the video ends inside the window: decode it in sequence
        keys = sorted(set(keys))
        plan: list[tuple[int, int, bool]] = []
        cost, pos = 0, -1
        for t in slots:
            k = keys[int(np.searchsorted(keys, t, side="right")) - 1] if keys[0] <= t else None
            if k is None:
                return None
            if 0 <= pos <= t and pos >= k:
                plan.append((t, k, False))  # decode on from the previous sample
                cost += t - pos + 1
            else:
                plan.append((t, k, True))
                cost += t - k + 1
            pos = t + 1
        if cost > 0.6 * (last + 1):
            return None
        return plan, float(pts0), ticks

    def _decode_seeking(self, container, st, plan, pts0: float, ticks: float
                        ) -> list[tuple[int, np.ndarray]] | None:  # fmt: skip
        kept = list(decode_planned(container, st, plan, pts0, ticks))
        # a sample's frame missing: None, and the caller decodes in sequence
        return kept if len(kept) == len(plan) else None

    def _seek_parts(self, container, st, plan, pts0: float, ticks: float
                    ) -> list[tuple[int, np.ndarray]] | None:  # fmt: skip
        """The plan in ``threads`` parts, each on its own demuxer and decoder (PyAV
        decodes without the GIL; the tracker is waiting for the samples)."""
        parts = max(1, min(self.threads, len(plan) // 4))
        if parts == 1:
            return self._decode_seeking(container, st, plan, pts0, ticks)
        import threading

        cuts = np.linspace(0, len(plan), parts + 1).round().astype(int)
        chunks = [plan[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        results: list[list | None] = [None] * parts

        def run(j: int) -> None:
            c, s2 = open_av(self.path, 1)
            try:
                results[j] = self._decode_seeking(c, s2, chunks[j], pts0, ticks)
            except Exception:  # noqa: BLE001 - that part decodes in sequence
                results[j] = None
            finally:
                c.close()

        workers = [threading.Thread(target=run, args=(j,), daemon=True) for j in range(1, parts)]
        for w in workers:
            w.start()
        results[0] = self._decode_seeking(container, st, chunks[0], pts0, ticks)
        for w in workers:
            w.join()
        if any(r is None for r in results):
            return None
        return [x for r in results for x in r]

    def _decode(self, slots: set[int], last: int) -> tuple[list[tuple[int, np.ndarray]], bool]:
        # seeking to the keyframe before each sample decodes fewer frames (92 instead of
        # 240 for 15 samples of 8 s at 30 fps with a keyframe every 12 frames: 0.15-0.19 s
        # instead of 0.34-0.40 s on one thread, measured), on ``threads`` threads
        if self.seek:
            container, st = open_av(self.path, 1)
            try:
                planned = self._seek_plan(container, st, sorted(slots), last)
                if planned is not None:
                    kept = self._seek_parts(container, st, *planned)
                    if kept is not None and len(kept) == len(slots):
                        self.decoded = last + 1
                        self.seeks += 1
                        return kept, False
            except Exception:  # noqa: BLE001 - any trouble: decode in sequence
                pass
            finally:
                container.close()
        container, st = open_av(self.path, self.threads)
        kept: list[tuple[int, YuvFrame | np.ndarray]] = []
        ended = True
        slot = -1
        try:
            for fr in container.decode(st):
                slot += 1
                if slot in slots:
                    kept.append((slot, as_frame(fr)))
                if slot >= last:
                    ended = False
                    break
        except Exception:  # noqa: BLE001 - corrupt data: the reader reports it
            pass
        finally:
            container.close()
        self.decoded = slot + 1
        return kept, ended

    def take(self, frames: int) -> tuple[list[tuple[int, YuvFrame | np.ndarray]], bool]:
        """Samples of the first ``frames`` frames: (slot, frame) pairs, and whether the
        video ended inside the window (then they are spread over the frames it has)."""
        last = max(0, int(frames) - 1)
        n = max(1, min(self.n, last + 1))
        slots = set(np.unique(np.linspace(0, last, n).round().astype(int)).tolist())
        kept, ended = self._decode(slots, last)
        if ended and 0 < self.decoded < last + 1:
            # a shorter video: spread the samples over the frames it has
            last = self.decoded - 1
            n = max(1, min(self.n, last + 1))
            slots = set(np.unique(np.linspace(0, last, n).round().astype(int)).tolist())
            kept, _ = self._decode(slots, last)
        return kept, ended


def decode_planned(container, st, plan, pts0: float, ticks: float,
                   size: tuple[int, int] | None = None
                   ) -> Iterator[tuple[int, YuvFrame | np.ndarray]]:  # fmt: skip
    """The frames of a seek plan (:meth:`WindowSampler._seek_plan`: slot, keyframe slot,
    whether to seek), each decoded onward from where the plan seeks; stops at the first
    frame the timestamps do not place where the plan expects it (the caller compares
    what it got with the plan)."""
    frames = None
    for n, (t, k, seek) in enumerate(plan):
        if seek or n == 0:
            container.seek(int(round(pts0 + k * ticks)), stream=st, backward=True,
                           any_frame=False)  # fmt: skip
            frames = container.decode(st)
        for fr in frames:
            if fr.pts is None:
                return
            slot = int(round((fr.pts - pts0) / ticks))
            if slot < t:
                continue
            if slot > t:
                return
            yield t, as_frame(fr, size)
            break
        else:
            return
