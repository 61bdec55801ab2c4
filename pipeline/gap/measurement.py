"""The measurement chain's own gait-locked lines: measured, and kept out of the verdict.

The tracker's estimate of the head centre of mass follows the body's bending a little,
so the states carry lines at the tail-beat harmonics that no physics made (issue 21:
Vx at 2f and 4f, Vy at f and 3f, a few mm/s).  The estimation stage's std does not
describe them.  This module

* measures a line: :func:`line_fit` fits, per harmonic k = 1..4, ``cos(k phi)`` and
  ``sin(k phi)`` with a linear trend in time (a slowly changing amplitude, and the phase
  drift of a slightly wrong f) to a signal after its start-up, and gives the line's RMS
  amplitude ``sqrt(2 mean(line^2))``;
* summarises lines over trials: :func:`line_statistics` (median and a high quantile per
  signal and harmonic), what ``results/gap/measurement_floor.json`` holds
  (:mod:`pipeline.gap.measurement_floor`);
* takes the measurement's share out of a residual: :func:`remove_measurement_lines`
  shrinks each harmonic line of a residual by the calibrated amplitude (soft threshold):
  a line no larger than the measurement's is removed whole, of a larger one only the
  excess remains.  The diagnosis applies it to every candidate's residuals, the null's
  included, so that nothing within the measurement's lines is evidence of a gap, and an
  effect that changes a line by more than that still is (docs/decisions/gap-measurement-floor.md).

The same :func:`line_fit` measures the calibration pass's lines (states minus truth)
and shrinks the diagnosis's residuals, so both see a line the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

#: harmonics of the tail-beat frequency whose lines are measured and shrunk
LINE_HARMONICS = (1, 2, 3, 4)
#: signals whose lines are measured
LINE_SIGNALS = ("vx", "vy")
#: start-up left out of a line's fit, s (the CPG and the speed settle in ~3 s)
LINE_T_SKIP_S = 3.0
#: fewest samples per fitted column for a line fit
MIN_SAMPLES_PER_COLUMN = 4
#: Huber threshold of the line fit, in robust standard deviations of its residual: a
#: short transient (a glare the tracker followed for half a second, 20-40 mm/s) would
#: otherwise leak into every line's amplitude
HUBER_C = 2.5
#: reweighting steps of the Huber fit
HUBER_STEPS = 6


def _huber_lstsq(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares with Huber weights (iteratively reweighted; plain LS on clean data)."""
    w = np.ones(y.size)
    beta = np.zeros(X.shape[1])
    for _ in range(HUBER_STEPS):
        sw = np.sqrt(w)
        beta, *_ = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)
        r = y - X @ beta
        scale = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        if not scale > 0:
            break
        u = np.abs(r) / (HUBER_C * scale)
        w_new = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-12))
        if np.allclose(w_new, w, atol=1e-3):
            break
        w = w_new
    return beta


def _line_basis(t: np.ndarray, f: float, k: int, t_mid: float, span: float) -> np.ndarray:
    ph = 2.0 * math.pi * f * k * t
    tau = (t - t_mid) / span
    c, s = np.cos(ph), np.sin(ph)
    return np.stack([c, s, c * tau, s * tau], axis=1)


def line_fit(t: np.ndarray, f: float, r: np.ndarray, *,
             harmonics: Sequence[int] = LINE_HARMONICS, t_skip: float = LINE_T_SKIP_S
             ) -> dict[int, tuple[float, np.ndarray]]:
    """The harmonic lines of ``r`` after ``t_skip``: k -> (RMS amplitude, line).

    Parameters
    ----------
    t : (N,) sample times, s (t[0] is the start of the trial)
    f : tail-beat frequency, Hz
    r : (N,) signal (NaN where not measured)
    harmonics : the k of the lines k f
    t_skip : start-up left out, s (at most a third of the trial)

    Returns
    -------
    dict
        k -> (amplitude, line): ``line`` is the fitted component (N,), zero before
        ``t_skip`` and where ``r`` is not finite; ``amplitude`` is ``sqrt(2 mean(line^2))``
        over the fitted samples (m/s for a velocity).  The harmonics are fitted jointly
        (least squares, a constant and a trend in time as well), so one line does not
        leak into another's amplitude; Huber weights keep a short transient out of
        them (:data:`HUBER_C`).  Empty when too few samples are left.
    """
    t = np.asarray(t, float) - float(t[0])
    r = np.asarray(r, float)
    skip = min(t_skip, float(t[-1]) / 3.0) if t.size else t_skip
    m = np.isfinite(r) & (t >= skip)
    ks = list(harmonics)
    if not (math.isfinite(f) and f > 0) or m.sum() < MIN_SAMPLES_PER_COLUMN * (4 * len(ks) + 2):
        return {}
    tm = t[m]
    t_mid, span = 0.5 * (tm[0] + tm[-1]), max(0.5 * (tm[-1] - tm[0]), 1e-9)
    blocks = [_line_basis(t, f, k, t_mid, span) for k in ks]
    X = np.concatenate([np.ones((t.size, 1)), ((t - t_mid) / span)[:, None], *blocks], axis=1)
    beta = _huber_lstsq(X[m], r[m])
    out = {}
    for j, k in enumerate(ks):
        line = np.zeros_like(r)
        line[m] = blocks[j][m] @ beta[2 + 4 * j: 6 + 4 * j]
        out[k] = (float(math.sqrt(2.0 * np.mean(line[m] ** 2))), line)
    return out


def line_amplitudes(t: np.ndarray, f: float, r: np.ndarray, **kw: Any) -> dict[int, float]:
    """RMS amplitude of each harmonic line of ``r`` (:func:`line_fit`), k -> m/s."""
    return {k: a for k, (a, _) in line_fit(t, f, r, **kw).items()}


def line_statistics(per_trial: Mapping[str, Mapping[str, Mapping[int, float]]], *,
                    quantile: float = 0.9) -> dict[str, dict[str, dict[str, float]]]:
    """Median, high quantile and max over trials of each signal's line amplitudes.

    ``per_trial``: trial -> signal -> k -> amplitude.  Returns signal -> "k" ->
    {"median", "quantile", "max", "n"} (JSON keys are strings).
    """
    out: dict[str, dict[str, dict[str, float]]] = {}
    for s in LINE_SIGNALS:
        out[s] = {}
        for k in LINE_HARMONICS:
            a = np.array([v[s][k] for v in per_trial.values() if s in v and k in v[s]], float)
            a = a[np.isfinite(a)]
            out[s][str(k)] = ({"median": float(np.median(a)),
                               "quantile": float(np.quantile(a, quantile)),
                               "max": float(a.max()), "n": int(a.size)} if a.size else
                              {"median": math.nan, "quantile": math.nan, "max": math.nan,
                               "n": 0})
    return out


def remove_measurement_lines(t: np.ndarray, f: float, r: np.ndarray,
                             allowance: Mapping[int, float], *, t_skip: float = LINE_T_SKIP_S
                             ) -> np.ndarray:
    """``r`` with each harmonic line shrunk by the measurement's amplitude (soft threshold).

    ``allowance``: k -> RMS amplitude the measurement chain alone makes at k f (m/s).  A
    line of ``r`` whose amplitude a is at most the allowance is taken out whole, a larger
    one is scaled to a - allowance (same phase and shape).  The start-up (before
    ``t_skip``, at most a third of the trial) and the steady part are two windows, each
    with lines of its own: the tracker's lines are there from the first cycle, while the
    CPG and the speed still change.
    """
    r = np.asarray(r, float)
    if not allowance:
        return r
    t = np.asarray(t, float)
    t0 = t - t[0]
    skip = min(t_skip, float(t0[-1]) / 3.0) if t0.size else t_skip
    out = r.copy()
    for win in (t0 < skip, t0 >= skip):
        if not win.any():
            continue
        fits = line_fit(t0[win], f, r[win], harmonics=sorted(allowance), t_skip=0.0)
        for k, (a, line) in fits.items():
            w = float(allowance.get(k, 0.0))
            if a > 0 and w > 0:
                out[win] -= min(1.0, w / a) * line
    return out


def allowance_from_floor(floor: Mapping[str, Any] | None, signal: str) -> dict[int, float]:
    """The per-harmonic allowance of ``signal`` from a measurement-floor record
    (``measurement_floor.json``'s ``"allowance"``: signal -> "k" -> m/s); {} without one."""
    if not floor:
        return {}
    al = (floor.get("allowance") or {}).get(signal) or {}
    return {int(k): float(v) for k, v in al.items() if v is not None and math.isfinite(v)}
