"""The frames' whole-body and head-template fits on a thread of their own.

Why: the chain fit (:mod:`.body_fit`) and the ok frames' template fits (:mod:`._ok_fits`)
are most of the tracking thread's time (~5 of ~8 ms a frame), and nothing the tracker
does with the next frame reads their results -- they go to the measurement's ``chain``
and to the recovery's table, read once the whole video is tracked.  Their numba kernels
release the GIL, so on a second core they run while the tracking thread measures the
next frames (docs/decisions/vision-throughput.md).

Each job runs in the order it was given, one after the other, so every fit sees the
state (warm start, harmonic history, template) it would have seen run inline: the
tracks are the same.  Work whose order against the tracking thread matters (the fin
colour's learning frames, which complete background tiles) is run inline, after
:meth:`FitWorker.drain`.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any


class FitWorker:
    """Runs jobs in order on one background thread (inline when not ``enabled``).

    Parameters
    ----------
    enabled
        False: :meth:`submit` runs the job at once, on the caller's thread.
    max_pending
        jobs that may wait (the caller blocks beyond it): each holds one frame's pixels
        (~0.1 MB), so memory stays bounded when the fits are slower than the tracking.
    """

    def __init__(self, *, enabled: bool = True, max_pending: int = 64) -> None:
        self.enabled = bool(enabled)
        self._q: queue.Queue = queue.Queue(maxsize=max(1, int(max_pending)))
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def submit(self, job: Callable[..., Any], *args: Any) -> None:
        """Run ``job(*args)`` after the jobs given before it."""
        self._raise()
        if not self.enabled:
            job(*args)
            return
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="vision-fits", daemon=True)
            self._thread.start()
        self._q.put((job, args))

    def drain(self) -> None:
        """Wait until every job given so far has run; a job's exception is raised here."""
        if self._thread is not None:
            self._q.join()
        self._raise()

    def close(self) -> None:
        """Stop the thread after the jobs given so far (their errors are dropped)."""
        if self._thread is not None:
            self._q.put(None)
            self._thread.join()
            self._thread = None

    def _raise(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise err

    def _run(self) -> None:
        while True:
            item = self._q.get()
            try:
                if item is None:
                    return
                if self._error is None:  # after a failure the rest is skipped
                    job, args = item
                    job(*args)
            except BaseException as exc:  # noqa: BLE001 - handed to the tracking thread
                self._error = exc
            finally:
                self._q.task_done()
