"""The tail beat's signal: the fin tip's lateral motion, its spectral peak, its envelope.

The fin tip's lateral displacement in the head frame (head-link x axis forward,
y to the left)::

    lateral = -(xt - x0) sin(theta0) + (yt - y0) cos(theta0)

swings at the tail-beat frequency with an amplitude of ~0.1 m, two orders of magnitude
above the tracking noise, so it carries far more frequency information than the
head's own sway.  :func:`welch_peak` finds its frequency, :func:`envelope_gain` the
growth of the beat while the CPG starts from rest; both start the tail-beat filter of
:mod:`pipeline.estimation.tail_beat`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

from pipeline.estimation.options import DEFAULTS

#: Search band of the tail-beat frequency, Hz (robot: 1.3-2.5 Hz; simulations to 3.2).
F_BAND = (0.3, 6.0)

#: Duration of the CPG's start from rest, in tail-beat periods, for the part of the
#: start-up the envelope's half-period windows cannot resolve (:func:`envelope_gain`):
#: the Hopf oscillator grows the beat to its amplitude within about a beat.
START_RAMP_BEATS = 1.0


@dataclass(frozen=True)
class WelchPeak:
    """Welch-spectrum peak of the lateral fin motion.

    Attributes
    ----------
    frequency : float
        interpolated peak frequency, Hz (NaN if none in the band).
    snr : float
        peak power over the median power in the search band.
    resolution : float
        bin spacing of the (zero-padded) spectrum, Hz.
    """

    frequency: float
    snr: float
    resolution: float


def lateral_displacement(x0, y0, theta0, xt, yt) -> np.ndarray:
    """Fin-tip displacement perpendicular to the heading, m.

    ``lateral = -(xt - x0) sin(theta0) + (yt - y0) cos(theta0)`` (positive to the
    fish's left); NaN where any input is NaN.
    """
    x0, y0, theta0, xt, yt = (np.asarray(v, dtype=float) for v in (x0, y0, theta0, xt, yt))
    return -(xt - x0) * np.sin(theta0) + (yt - y0) * np.cos(theta0)


def _uniform(t: np.ndarray, y: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, float]:
    """Resample the ok samples onto a uniform grid (linear interpolation over gaps)."""
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1] + 0.5 * dt, dt)
    return np.interp(grid, t[ok], y[ok]), 1.0 / dt


def welch_peak(
    t: np.ndarray,
    y: np.ndarray,
    ok: np.ndarray,
    *,
    band: tuple[float, float] = F_BAND,
    segment_s: float = 8.0,
    pad: int = 8,
) -> WelchPeak:
    """Dominant frequency of ``y`` by Welch's method with peak interpolation.

    Parameters
    ----------
    t : ndarray, shape (N,)
        sample times, s (gaps in ``ok`` are bridged by linear interpolation).
    y : ndarray, shape (N,)
        signal.
    ok : ndarray of bool, shape (N,)
        usable samples.
    band : (float, float)
        search band, Hz (clipped below Nyquist).
    segment_s : float
        Welch segment length, s (Hann window, 50 % overlap).
    pad : int
        zero-padding factor of each segment's FFT.

    Returns
    -------
    WelchPeak

    Notes
    -----
    The peak bin ``k`` of the log power spectrum ``L`` is refined by the vertex of the
    parabola through ``L[k-1], L[k], L[k+1]``::

        delta = (L[k-1] - L[k+1]) / (2 (L[k-1] - 2 L[k] + L[k+1])),  f = f_k + delta df
    """
    yy, fs = _uniform(t, y, ok)
    nper = int(min(len(yy), max(16, round(segment_s * fs))))
    freqs, psd = signal.welch(
        yy, fs=fs, window="hann", nperseg=nper, noverlap=nper // 2, nfft=pad * nper,
        detrend="linear",
    )
    lo, hi = band[0], min(band[1], 0.45 * fs)
    sel = np.flatnonzero((freqs >= lo) & (freqs <= hi))
    df = float(freqs[1] - freqs[0])
    if sel.size < 3 or not np.any(psd[sel] > 0):
        return WelchPeak(float("nan"), 0.0, df)
    k = int(sel[np.argmax(psd[sel])])
    f = float(freqs[k])
    if 0 < k < len(psd) - 1 and np.all(psd[k - 1 : k + 2] > 0):
        lm, l0, lp = np.log(psd[k - 1 : k + 2])
        den = lm - 2 * l0 + lp
        if den < 0:
            f += 0.5 * (lm - lp) / den * df
    snr = float(psd[k] / max(np.median(psd[sel]), 1e-300))
    return WelchPeak(f, snr, df)


def envelope_gain(
    t: np.ndarray,
    y: np.ndarray,
    ok: np.ndarray,
    f0: float,
    *,
    floor: float = 0.02,
    deadband: float = 0.08,
    from_rest: bool = False,
    rest_min_gap: int = DEFAULTS.priors.rest_min_gap,
) -> np.ndarray:
    """Relative oscillation envelope ``g(t)`` of ``y`` (1 = the trial's median amplitude).

    A running RMS over half a beat period (after removing a running mean over two
    periods), smoothed by a second half-period running mean, times sqrt(2), divided by
    its median.  ``sin^2`` has period ``1/(2 f0)``, so the two half-period box filters
    remove its ripple (to < 0.1 % even when the half period is not a whole number of
    frames) while following a start-up within about half a beat.

    The filters use ``g`` as a *known* gain of the oscillation
    (``lateral = c + g A sin(phi)``, and the head-sway phasors of the position filter
    grow with it), so that the start of a trial, when the CPG grows the tail beat from
    rest within a beat or two, or a stop, is not mistaken for noise or for a frequency
    change; in steady swimming ``g`` is exactly 1 (deadband) and the random-walk
    amplitude ``A`` follows the rest (docs/decisions/estimation-tail-envelope.md).
    The first frames, which the half-period windows do not resolve, ramp up from
    ``floor`` when the trial starts from rest (a start-up in the first resolved
    envelope, or no measurement in the first ``rest_min_gap`` frames): up to the first
    resolved value, over at most :data:`START_RAMP_BEATS` periods.

    Parameters
    ----------
    t, y, ok : ndarray, shape (N,)
        times (s), signal, usable samples (gaps bridged linearly).
    f0 : float
        tail-beat frequency, Hz.
    floor : float
        lower clip of ``g`` (keeps the model's phase observable in principle).
    deadband : float
        deviations from 1 smaller than this are ignored (soft threshold).
    from_rest : bool
        the trial is known to start from rest (e.g. the head is still,
        :func:`pipeline.estimation.position_model.starts_at_rest`): ramp the first
        frames even when the first resolved envelope is not below 1.
    rest_min_gap : int
        leading frames without a measurement that mark a start from rest.

    Returns
    -------
    ndarray, shape (N,)
    """

    t = np.asarray(t, dtype=float)
    fs = 1.0 / float(np.median(np.diff(t)))
    # frame index on the nominal grid (gaps in t keep their length)
    idx = np.round((t - t[0]) * fs).astype(int)
    m = int(idx[-1]) + 1
    yy = np.zeros(m)
    w = np.zeros(m)
    good = np.asarray(ok, bool) & np.isfinite(y)
    yy[idx[good]] = y[good]
    w[idx[good]] = 1.0

    # normalised convolution over windows that are whole and >= 75 % filled: gaps and
    # the ends of the record neither bias the offset nor the RMS (an RMS over part of a
    # half period depends on the phase); other frames take the nearest valid value
    n1 = max(3, int(round(2 * fs / f0)))  # offset: two periods
    n2 = max(2, int(round(fs / (2 * f0))))  # RMS: half a period (sin^2 has period T/2)
    frac1 = _box(w, n1)
    ok1 = _inside(m, n1) & (frac1 >= 0.75)
    if not ok1.any():
        return np.ones(len(t))
    mean = _box(w * yy, n1) / np.maximum(frac1, 1e-12)
    mean = np.interp(np.arange(m), np.flatnonzero(ok1), mean[ok1])
    frac2 = _box(w, n2)
    ok2 = _inside(m, n2) & (frac2 >= 0.75)
    if not ok2.any():
        return np.ones(len(t))
    var = _box(w * (yy - mean) ** 2, n2) / np.maximum(frac2, 1e-12)
    rms = np.interp(np.arange(m), np.flatnonzero(ok2), np.sqrt(np.maximum(var[ok2], 0.0)))
    env = np.sqrt(2.0) * _box(rms, n2) / np.maximum(_box(np.ones(m), n2), 1e-12)
    ok3 = _inside(m, n2)
    if ok3.any():
        env = np.interp(np.arange(m), np.flatnonzero(ok3), env[ok3])
    med = float(np.median(env[idx[good]]))
    if not med > 0:
        return np.ones(len(t))
    g = env[idx] / med
    # soft threshold: the few-per-cent ripple of a steady beat (shape harmonics,
    # noise) is left to the random-walk amplitude, only real changes are kept
    dev = g - 1.0
    g = 1.0 + np.sign(dev) * np.maximum(np.abs(dev) - deadband, 0.0)
    g = np.clip(g, floor, 3.0)
    # the start from rest: before the first envelope value the windows resolve (half a
    # window after the first whole RMS window) the value is only held
    k0 = int(np.searchsorted(idx, int(np.flatnonzero(ok2)[0]) + n2 // 2))
    first = int(np.flatnonzero(good)[0])
    if 0 < k0 < len(t) and (from_rest or g[k0] < 1.0 or first >= rest_min_gap):
        _ramp_from_rest(g, t, k0, f0, floor)
    return g


def _box(v: np.ndarray, size: int) -> np.ndarray:
    """Running sum over ``size`` samples, zero outside the record."""
    from scipy.ndimage import uniform_filter1d

    return uniform_filter1d(v, size, mode="constant", cval=0.0)


def _inside(m: int, size: int) -> np.ndarray:
    """Centres (of ``m`` samples) whose whole window of ``size`` lies inside the record."""
    c = np.zeros(m, bool)
    c[size // 2 : m - (size - 1 - size // 2)] = True
    return c


def _ramp_from_rest(g: np.ndarray, t: np.ndarray, k0: int, f0: float, floor: float) -> None:
    """Replace the held gain of the frames before ``k0`` by a ramp from ``floor``.

    The trial starts from rest (a start-up seen there, or the robot hidden at the
    start): the beat grew from zero, over at most :data:`START_RAMP_BEATS` periods.
    """
    ramp_s = min(float(t[k0] - t[0]), START_RAMP_BEATS / f0)
    frac = np.clip((t[:k0] - t[0]) / max(ramp_s, 1e-9), 0.0, 1.0)
    g[:k0] = floor + (g[k0] - floor) * frac
