"""Measured joint motion of one trial: amplitudes and phases of phi1..phi3, the lag xi.

The tracker's whole-body fit measures the joint angles per frame
(:mod:`pipeline.vision.body_fit`; tracks columns ``phi1..phi3``).  Over the steady part of
the trial each joint follows the tail beat, so with the tail-beat phase psi(t) of the
estimation stage (:mod:`.tail_beat`) each is regressed as

    phi_k(t) = c_k + a_k cos psi(t) + b_k sin psi(t) + noise,

giving its amplitude ``A_k = hypot(a_k, b_k)`` and phase ``p_k = atan2(-b_k, a_k)``
(``phi_k = c_k + A_k cos(psi + p_k)``).  The CPG's rear joint lags the front one by xi, so
the measured lag is ``xi = p_1 - p_2`` (wrapped to (-180, 180] deg); the passive joint's
lag behind J2 is ``p_2 - p_3``.  The paper never measured these: they show the servo's
lag and the passive joint's response directly.

The regression is robust (Huber weights, a per-frame fit placed in the wrong basin is an
outlier) and its standard errors are scaled by the residual's autocorrelation (neighbour
frames' errors are not independent), so they are honest about the per-frame noise.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: Huber threshold, in robust residual sigmas
_HUBER = 1.5


def _robust_harmonic(phi: np.ndarray, psi: np.ndarray, ok: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, float] | None:  # fmt: skip
    """(c, a, b), their standard errors and the residual's robust sigma; None: too few."""
    m = ok & np.isfinite(phi) & np.isfinite(psi)
    if m.sum() < 20:
        return None
    A = np.c_[np.ones(m.sum()), np.cos(psi[m]), np.sin(psi[m])]
    y = phi[m]
    w = np.ones(y.size)
    for _ in range(10):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)[0]
        r = y - A @ coef
        s = 1.4826 * float(np.median(np.abs(r - np.median(r)))) or 1e-12
        w = np.minimum(1.0, _HUBER * s / np.maximum(np.abs(r), 1e-300))
    r = y - A @ coef
    inlier = np.abs(r) <= 3 * s
    # effective sample size from the lag-1 autocorrelation of the inlier residuals
    ri = r[inlier]
    rho = 0.0
    if ri.size > 3 and np.std(ri[:-1]) > 0 and np.std(ri[1:]) > 0:
        rho = float(np.corrcoef(ri[:-1], ri[1:])[0, 1])
    rho = min(max(rho, 0.0), 0.95)
    inflate = math.sqrt((1 + rho) / (1 - rho))
    cov = np.linalg.pinv((A * w[:, None]).T @ A) * s**2
    return coef, np.sqrt(np.diag(cov)) * inflate, s


def joint_motion(t: np.ndarray, phi: np.ndarray, ok: np.ndarray, psi: np.ndarray, *,
                 skip_s: float = 3.0) -> dict[str, Any] | None:  # fmt: skip
    """Amplitudes, phases and lags of the measured joint angles of one trial.

    Parameters
    ----------
    t : (N,) time, s.
    phi : (N, 3) measured phi1..phi3, rad (NaN where not measured).
    ok : (N,) frames whose measurement counts.
    psi : (N,) tail-beat phase, rad (unwrapped).
    skip_s : keyword-only, the start-up left out (the CPG's amplitudes still grow).

    Returns
    -------
    dict or None
        JSON-ready, degrees: ``phi{k}_amplitude_deg``, ``phi{k}_amplitude_std_deg``,
        ``phi{k}_offset_deg``, ``phi{k}_phase_deg``, ``phi{k}_residual_deg`` (robust
        per-frame scatter), ``xi_deg`` and ``xi_std_deg`` (phase of phi1 minus phase of
        phi2), ``passive_lag_deg`` (phase of phi2 minus phi3) with its std, and
        ``n_frames``; None when fewer than 20 usable frames exist.
    """
    steady = ok & (t >= t[0] + skip_s)
    out: dict[str, Any] = {"n_frames": int((steady & np.isfinite(phi).all(axis=1)).sum()),
                           "skip_s": float(skip_s)}  # fmt: skip
    phases, phase_std = [], []
    for k in range(3):
        fit = _robust_harmonic(phi[:, k], psi, steady)
        if fit is None:
            return None
        (c, a, b), (_, sa, sb), s = fit
        amp = math.hypot(a, b)
        ph = math.atan2(-b, a)
        # first-order propagation of the (a, b) errors
        s_amp = math.hypot(a * sa, b * sb) / max(amp, 1e-12)
        s_ph = math.hypot(b * sa, a * sb) / max(amp**2, 1e-12)
        phases.append(ph)
        phase_std.append(s_ph)
        key = f"phi{k + 1}"
        out[f"{key}_amplitude_deg"] = math.degrees(amp)
        out[f"{key}_amplitude_std_deg"] = math.degrees(s_amp)
        out[f"{key}_offset_deg"] = math.degrees(c)
        out[f"{key}_phase_deg"] = math.degrees(ph)
        out[f"{key}_residual_deg"] = math.degrees(s)

    def lag(i: int, j: int) -> tuple[float, float]:
        d = phases[i] - phases[j]
        d = math.atan2(math.sin(d), math.cos(d))
        return math.degrees(d), math.degrees(math.hypot(phase_std[i], phase_std[j]))

    out["xi_deg"], out["xi_std_deg"] = lag(0, 1)
    out["passive_lag_deg"], out["passive_lag_std_deg"] = lag(1, 2)
    return out
