"""A start for the body fit from the joints' recent periodic motion.

Why: the per-frame chain fits settle in a wrong basin in runs of frames -- the fin on
the wrong side, or folded into pixels that carry no information -- at a misfit within
~1 % of the right one, and the warm start (the last fits' motion) carries a wrong basin
on.  The joints are driven periodically at the tail-beat frequency, so the last two
tail-beat cycles of fitted angles, fitted robustly with a few harmonics, predict the
next frame's angles from more than the last two frames and are not thrown by a few
wrong ones.  The prediction is only a *start*: the fitter tries it when it disagrees
with its own fit and keeps whichever fits the pixels better
(:meth:`pipeline.vision.body_fit.BodyFitter.fit`); and it starts the weakly seen split
phi2 - phi3 (which the warm start otherwise holds at the last frame's value).  The
output stays the per-frame fit: a real robot's joints need not be periodic, a wrong
prediction only costs one more start.  Measurements: docs/decisions/vision-body-fit-fin-colour.md.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.vision._kernels_body import huber_harmonic_fit, periodogram_peak

#: Huber's tuning constant (in robust standard deviations of the residuals)
_HUBER = 1.345


def huber_harmonic(t: np.ndarray, y: np.ndarray, f: float, *, n_harmonics: int = 2,
                   iterations: int = 5) -> np.ndarray:  # fmt: skip
    """Coefficients (mean, then cos, sin of each harmonic k f) of ``y(t)``, each column of
    ``y`` (n, m) fitted on its own by iteratively reweighted least squares with Huber
    weights on the residuals scaled by their MAD; the result is (1 + 2 n_harmonics, m)."""
    t = np.asarray(t, float)
    y = np.ascontiguousarray(np.asarray(y, float).reshape(len(t), -1))
    A = np.ascontiguousarray(harmonic_design(t, f, n_harmonics))
    coef = np.zeros((A.shape[1], y.shape[1]))
    huber_harmonic_fit(A, y, int(iterations), _HUBER, coef)
    return coef


def harmonic_design(t: np.ndarray, f: float, n_harmonics: int) -> np.ndarray:
    """The design matrix (n, 1 + 2 n_harmonics): 1, cos and sin of 2 pi k f t."""
    t = np.asarray(t, float)
    cols = [np.ones_like(t)]
    for k in range(1, int(n_harmonics) + 1):
        w = 2.0 * math.pi * k * f * t
        cols += [np.cos(w), np.sin(w)]
    return np.column_stack(cols)


def dominant_frequency(t: np.ndarray, y: np.ndarray, f_min: float, f_max: float,
                       step: float = 0.01) -> float:  # fmt: skip
    """The frequency (Hz) of the largest periodogram peak of ``y(t)`` in [f_min, f_max]:
    on a grid of 5 ``step``, then refined to ``step`` round the best."""
    t = np.asarray(t, float)
    t = t - t[0]
    y = np.asarray(y, float) - float(np.mean(y))

    def best(fs: np.ndarray) -> float:
        return periodogram_peak(t, y, np.ascontiguousarray(fs, dtype=float))

    f0 = best(np.arange(f_min, f_max + 2.5 * step, 5 * step))
    return best(np.arange(max(f_min, f0 - 5 * step), min(f_max, f0 + 5 * step) + 0.5 * step,
                          step))


class HarmonicStart:
    """Predicts a frame's joint combinations from the fits of the last cycles.

    The combinations are phi1, phi2 + phi3 (the fin's direction relative to L1) and
    phi2 - phi3 (the split).

    Parameters
    ----------
    fps : frames per second (a frame's slot / fps is its time).
    cycles : tail-beat cycles of past fits the prediction is fitted to.
    n_harmonics : harmonics of the tail-beat frequency in the fit.
    min_frames : fits needed (over at least 1.5 cycles of the window, and 3 cycles of
        history for the frequency) before anything is predicted.
    history : fits kept (they also give the tail-beat frequency, from phi1's periodogram).
    """

    def __init__(self, fps: float, *, cycles: float = 2.0, n_harmonics: int = 2,
                 min_frames: int = 20, history: int = 150) -> None:  # fmt: skip
        self.fps = float(fps)
        self.cycles = float(cycles)
        self.n_harmonics = int(n_harmonics)
        self.min_frames = int(min_frames)
        self.history = int(history)
        self._slots: list[int] = []
        self._angles: list[tuple[float, float, float]] = []
        self.frequency: float | None = None
        self._f_at = -1
        self._cache: tuple[int, np.ndarray | None] = (-1, None)

    def reset(self) -> None:
        """Forget the fits (the evidence changed: they may lie in a wrong basin)."""
        self._slots, self._angles = [], []
        self.frequency, self._f_at = None, -1
        self._cache = (-1, None)

    def add(self, slot: int, pose: np.ndarray) -> None:
        """Record frame ``slot``'s fitted pose (7,)."""
        p = np.asarray(pose, float)
        self._slots.append(int(slot))
        self._angles.append((p[3], p[4] + p[5], p[4] - p[5]))
        if len(self._slots) > self.history:
            del self._slots[0], self._angles[0]
        self._cache = (-1, None)

    def predict(self, slot: int) -> np.ndarray | None:
        """phi1, phi2 + phi3, phi2 - phi3 (rad) predicted for ``slot`` (None: too few
        recent fits, or no tail beat in them)."""
        if self._cache[0] == slot:
            return self._cache[1]
        out = self._predict(int(slot))
        self._cache = (int(slot), out)
        return out

    def _predict(self, slot: int) -> np.ndarray | None:
        if len(self._slots) < self.min_frames:
            return None
        t = np.asarray(self._slots, float) / self.fps
        a = np.asarray(self._angles)
        if self.frequency is None or len(self._slots) - self._f_at >= 30 or self._f_at < 0:
            span = t[-1] - t[0]
            if span <= 0:
                return None
            f_min = max(1.5 / span, 0.2)
            f_max = 0.45 * self.fps
            if f_min >= f_max:
                return None
            self.frequency = dominant_frequency(t, a[:, 0], f_min, f_max)
            self._f_at = len(self._slots)
        f = self.frequency
        if f * (t[-1] - t[0]) < 3.0:  # a periodogram over < 3 cycles: too coarse
            return None
        t_now = slot / self.fps
        keep = t >= t_now - self.cycles / f
        if keep.sum() < self.min_frames or t_now - t[keep][0] < 1.5 / f:
            return None
        c = huber_harmonic(t[keep] - t_now, a[keep], f, n_harmonics=self.n_harmonics)
        return harmonic_design(np.zeros(1), f, self.n_harmonics)[0] @ c
