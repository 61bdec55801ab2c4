"""Tail-beat frequency from the fin tip's lateral motion in the head frame.

Signal
------
The fin tip's lateral displacement in the head frame
(:func:`~pipeline.estimation.tail_signal.lateral_displacement`), which swings at the
tail-beat frequency with an amplitude of ~0.1 m, far above the tracking noise.

Model
-----
A nonlinear state-space model with state ``x = [phi (rad), f (Hz), A (m), c (m)]``::

    phi_k = phi_{k-1} + 2 pi f_{k-1} dt + w_phi         (phase)
    f_k   = f_{k-1} + w_f                               (frequency, random walk)
    A_k   = A_{k-1} + w_A,   c_k = c_{k-1} + w_c        (amplitude, offset)
    lateral_k = c_k + g_k A_k sin(phi_k) + v_k,   v_k ~ N(0, R)

with ``g_k`` a known envelope gain, exactly 1 in steady swimming and below 1 while the
CPG grows the beat from rest
(:func:`~pipeline.estimation.tail_signal.envelope_gain`); process noise:
:func:`pipeline.estimation._kernels.tail_transition`.  The dynamics are *linear*; only
the measurement is nonlinear.  The default filter is filterpy's
:class:`~filterpy.kalman.ExtendedKalmanFilter` (``H = [g A cos phi, 0, g sin phi, 1]``)
and, because the dynamics are linear, the exact RTS smoother for it is filterpy's linear
``KalmanFilter.rts_smoother`` with the per-step ``F_k, Q_k``.  ``method="ukf"`` runs
filterpy's :class:`~filterpy.kalman.UnscentedKalmanFilter` and its ``rts_smoother``
instead: the same answer here (tested) at about five times the cost
(docs/decisions/estimation-tail-filter.md).  (filterpy's UKF smoother uses one fixed
``Q``: with irregular time steps it is approximate; the EKF path uses the exact per-step
``Q_k``.)

Noise and initialisation
------------------------
* ``f`` is initialised at the Welch-spectrum peak
  (:func:`~pipeline.estimation.tail_signal.welch_peak`, parabolic
  interpolation of the log power around the maximum) of the first 4 s (of the whole
  trial when that is too short or unclear); ``phi``, ``A``, ``c`` from a
  least-squares sinusoid at that frequency over the first ~2 beats.
* ``R`` and the process-noise densities ``q_f, q_phi, q_A (= q_c)`` are
  maximum-likelihood estimates (innovation likelihood of a compiled replica of the
  EKF, minimised with L-BFGS-B over the log-parameters).  Measurements with a 1-dof
  NIS beyond the chi-square 1e-6 quantile (e.g. a head/tail swap of the tracker, which
  flips the lateral sign) are outliers and treated as missing.

Cross-checks
------------
The smoothed ``f(t)`` is compared with the Welch peak and with the commanded frequency
(sidecar ``omega`` times ``omega_to_frequency_ratio``): a frame is flagged where
``|f - f_ref| > tol_hz`` *and* ``|f - f_ref| > 3 sigma_f`` (material and significant),
the trial where the mean frequency differs by more than ``tol_hz``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple

import numpy as np
from filterpy.kalman import (
    ExtendedKalmanFilter,
    KalmanFilter,
    MerweScaledSigmaPoints,
    UnscentedKalmanFilter,
)
from scipy import stats

from pipeline.estimation import _kernels
from pipeline.estimation.consistency import nis_consistency
from pipeline.estimation.ml_noise import maximise_likelihood
from pipeline.estimation.options import DEFAULTS, TailNoiseSpec, search_space
from pipeline.estimation.tail_signal import WelchPeak, envelope_gain, welch_peak

#: Updates left out of the likelihood and NIS statistics.
N_BURN = 10

#: Outlier gate on the 1-dof NIS (tail probability 1e-6; e.g. a head/tail swap of the
#: tracker flips the lateral sign) and the re-acquisition rule, as for the position.
GATE_NIS = float(stats.chi2.isf(1e-6, 1))
MAX_REJECT = 3

LOG_2PI = float(np.log(2 * np.pi))

#: Length of the initial window whose spectral peak starts the filter, s.
INIT_WINDOW_S = 4.0

#: Minimum Welch peak-to-median power ratio for a usable tail beat.
MIN_PEAK_SNR = 20.0
#: with fin tips in fewer than this fraction of the frames, the tail beat is checked
#: against the commanded frequency (refused when off it) and carries a warning
MIN_TIP_FRACTION = 0.5


@dataclass(frozen=True)
class TailNoise:
    """Maximum-likelihood noise of the tail-beat filter.

    Attributes
    ----------
    measurement_std : float
        lateral measurement noise std, m (tracking noise plus non-sinusoidal shape).
    q_f : float
        frequency random-walk density, Hz^2/s.
    q_phi : float
        phase diffusion density, rad^2/s.
    q_a : float
        amplitude and offset random-walk density, m^2/s.
    nll : float
        negative log-likelihood at the optimum (``log 2 pi`` terms included).
    n_evals : int
        likelihood evaluations.
    converged : bool
        optimiser success flag.
    rejected : ndarray of bool, shape (N,), optional
        outliers found by the gate (treated as missing by the fit and the filters).
    """

    measurement_std: float
    q_f: float
    q_phi: float
    q_a: float
    nll: float = float("nan")
    n_evals: int = 0
    converged: bool = True
    rejected: np.ndarray | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary."""
        return {
            "measurement_std_m": self.measurement_std,
            "q_f_hz2_s": self.q_f,
            "q_phi_rad2_s": self.q_phi,
            "q_amplitude_m2_s": self.q_a,
            "nll": self.nll,
            "n_evals": self.n_evals,
            "converged": self.converged,
            "n_rejected": 0 if self.rejected is None else int(self.rejected.sum()),
        }


@dataclass
class TailBeatEstimate:
    """Smoothed tail-beat states and cross-checks.

    Attributes
    ----------
    f, f_std : ndarray, shape (N,)
        smoothed tail-beat frequency and its std, Hz (NaN if unavailable).
    phase, amplitude, offset : ndarray, shape (N,)
        smoothed phase (rad, unwrapped), amplitude ``g A`` and offset (m).
    flag : ndarray of bool, shape (N,)
        frames where f disagrees with the Welch peak or the commanded frequency.
    ok : ndarray of bool, shape (N,)
        frames with a lateral measurement.
    welch : WelchPeak
    noise : TailNoise or None
    commanded : float or None
        commanded frequency, Hz.
    nis_stats : dict
        1-dof NIS consistency of the forward filter.
    gain : ndarray, shape (N,) or None
        envelope gain used (:func:`envelope_gain`).
    available : bool
        False when the lateral signal has no usable tail beat.
    reason : str
        why it is unavailable.
    extra : dict
        further diagnostics.
    """

    f: np.ndarray
    f_std: np.ndarray
    phase: np.ndarray
    amplitude: np.ndarray
    offset: np.ndarray
    flag: np.ndarray
    ok: np.ndarray
    welch: WelchPeak
    noise: TailNoise | None
    commanded: float | None
    nis_stats: dict[str, Any]
    gain: np.ndarray | None = None
    available: bool = True
    reason: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def phase_diffusion_per_beat(self) -> float:
        """Std (rad) by which the filter's phase diffuses over one beat,
        ``sqrt(q_phi / f)``: how loosely the fin tips pin the phase (NaN when
        unavailable).  A robot's CPG is a stable oscillator; the default folder's
        trials stay below 0.19 rad, wrong or missing tips reach 1.7
        (docs/decisions/estimation-tail-phase.md)."""
        if not self.available or self.noise is None:
            return float("nan")
        f = float(np.mean(self.f))
        return float(np.sqrt(self.noise.q_phi / f)) if f > 0 else float("nan")

    def summary(self, tol_hz: float = DEFAULTS.tail_beat.tol_hz) -> dict[str, Any]:
        """Per-trial summary: mean/std of f, Welch peak, commanded, agreement."""
        out: dict[str, Any] = {
            "available": self.available,
            "reason": self.reason or None,
            "welch_peak_hz": self.welch.frequency,
            "welch_snr": self.welch.snr,
            "commanded_hz": self.commanded,
            "tolerance_hz": tol_hz,
        }
        if "warning" in self.extra:  # one line for the stage's stderr
            out["warning"] = self.extra["warning"]
        if not self.available:
            return out
        mean = float(np.mean(self.f))
        out.update(
            {
                "f_mean_hz": mean,
                "f_std_hz": float(np.std(self.f)),
                "f_posterior_std_mean_hz": float(np.mean(self.f_std)),
                "amplitude_mean_m": float(np.mean(self.amplitude)),
                "noise": None if self.noise is None else self.noise.to_dict(),
                "nis": self.nis_stats,
                "n_lateral_ok": int(self.ok.sum()),
                "flagged_frames": int(self.flag.sum()),
                "delta_welch_hz": mean - self.welch.frequency,
                "agrees_with_welch": bool(abs(mean - self.welch.frequency) <= tol_hz),
                "delta_commanded_hz": None if self.commanded is None else mean - self.commanded,
                "agrees_with_commanded": None
                if self.commanded is None
                else bool(abs(mean - self.commanded) <= tol_hz),
            }
        )
        out.update(self.extra)
        return out


def drive_frequency(t: np.ndarray, phase: np.ndarray, ok: np.ndarray
                    ) -> tuple[float, float] | None:
    """The constant frequency whose phase follows the measured tail beat best, Hz.

    The model is driven at one constant f from t = 0, so what it needs is the f whose
    phase ``2 pi f t + c`` stays closest to the tail's over the trial: the least-squares
    slope of the smoothed, unwrapped phase against time over the frames with a lateral
    measurement,

        f = sum (t_i - t_bar)(phase_i - phase_bar) / (2 pi sum (t_i - t_bar)^2).

    The mean of the filtered f weights every frame alike, also the first beats, where
    the filter's f is still converging while its phase follows the data: on the default
    folder that bias reached 3-5 mHz in 3 of 48 trials, a phase drift of 0.4-0.6 rad
    over 20 s (docs/decisions/estimation-drive-frequency.md).

    Returns
    -------
    (f, se) or None
        the slope and its standard error from the fit's residuals (white-residual
        formula: a lower bound, the residuals are correlated); None with fewer than
        3 usable frames.
    """
    use = np.asarray(ok, bool) & np.isfinite(phase) & np.isfinite(t)
    if use.sum() < 3:
        return None
    tt, ph = np.asarray(t, float)[use], np.asarray(phase, float)[use]
    if np.ptp(tt) <= 0:
        return None
    fit = stats.linregress(tt, ph)
    return float(fit.slope) / (2 * math.pi), float(fit.stderr) / (2 * math.pi)


def _initial_state(
    t: np.ndarray, y: np.ndarray, ok: np.ndarray, f0: float, gain: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares sinusoid ``c + g (a cos(2 pi f0 t) + b sin(2 pi f0 t))`` over ~2 beats.

    ``a cos + b sin = A sin(2 pi f0 (t - t0) + phi0)`` with ``A = hypot(a, b)``,
    ``phi0 = atan2(a, b)`` at the first frame ``t0``.
    """
    t0 = t[0]
    g = np.ones(len(t)) if gain is None else gain
    idx = np.flatnonzero(ok)
    span = max(2.0 / f0, 15 * float(np.median(np.diff(t))))
    use = idx[t[idx] - t[idx[0]] <= span]
    if use.size < 6:
        use = idx[: max(6, min(idx.size, 30))]
    arg = 2 * np.pi * f0 * (t[use] - t0)
    M = np.column_stack([np.ones(use.size), g[use] * np.cos(arg), g[use] * np.sin(arg)])
    (c, a, b), *_ = np.linalg.lstsq(M, y[use], rcond=None)
    amp = float(np.hypot(a, b))
    phi0 = float(np.arctan2(a, b))
    scale = max(amp, float(np.std(y[ok])), 1e-3)
    x0 = np.array([phi0, f0, max(amp, 0.1 * scale), c])
    P0 = np.diag([0.3**2, 0.1**2, (0.3 * scale) ** 2, (0.3 * scale) ** 2])
    return x0, P0


# --------------------------------------------------------------------------------------
# maximum-likelihood noise fit
# --------------------------------------------------------------------------------------
def fit_tail_noise(
    y: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    x0: np.ndarray,
    P0: np.ndarray,
    *,
    gain: np.ndarray | None = None,
    n_burn: int = N_BURN,
    noise: TailNoiseSpec = DEFAULTS.noise.tail,
) -> TailNoise:
    """Maximum-likelihood ``R, q_f, q_phi, q_A`` of the tail-beat EKF.

    Parameters
    ----------
    y : ndarray, shape (N,)
        lateral displacement, m (ignored where ``~ok``).
    ok : ndarray of bool, shape (N,)
    dt : ndarray, shape (N,)
        time steps (``dt[0]`` unused).
    x0, P0 : ndarray
        initial state and covariance.
    gain : ndarray, shape (N,), optional
        envelope gain ``g_k`` (:func:`envelope_gain`; default 1).
    n_burn : int
        initial updates left out of the likelihood.
    noise : TailNoiseSpec
        bounds or fixed value of each parameter.

    Returns
    -------
    TailNoise
    """
    g = np.ones(len(y)) if gain is None else np.asarray(gain, dtype=float)
    amp = max(float(x0[2]), 1e-3)
    # start: 5 % of the amplitude as noise, frequency drifting by 0.01 Hz/sqrt(s),
    # phase by 0.03 rad/sqrt(s), amplitude by 1 %/sqrt(s)
    theta0 = np.log([(0.05 * amp) ** 2, 1e-4, 1e-3, (0.01 * amp) ** 2])
    params = noise.parameters()
    lbounds, free = search_space(params)
    theta0 = np.clip(theta0, [b[0] for b in lbounds], [b[1] for b in lbounds])
    for i, p in enumerate(params):
        if p.fixed is not None:
            theta0[i] = np.log(p.fixed)
    no_rej = np.empty(0, bool)

    def evaluate(theta: np.ndarray, use: np.ndarray, gate: float,
                 rej: np.ndarray) -> tuple[float, int, int]:
        r, qf, qphi, qa = np.exp(theta)
        yy = np.where(use, y, 0.0)
        return _kernels.tail_nll(yy, use, dt, g, r, qf, qphi, qa, qa, x0, P0, n_burn,
                                 gate, MAX_REJECT, rej)

    def outliers(theta: np.ndarray) -> np.ndarray:
        rej = np.zeros(len(y), bool)
        evaluate(theta, ok, GATE_NIS, rej)
        return rej

    def objective(use: np.ndarray) -> Callable[[np.ndarray], float]:
        return lambda theta: evaluate(theta, use, np.inf, no_rej)[0] / max(len(y), 1)

    fit = maximise_likelihood(objective, outliers, theta0, ok, lbounds, free)
    rejected = fit.rejected
    val, n_terms, _ = evaluate(fit.theta, ok & ~rejected, np.inf, no_rej)
    r, qf, qphi, qa = np.exp(fit.theta)
    return TailNoise(
        measurement_std=float(np.sqrt(r)),
        q_f=float(qf),
        q_phi=float(qphi),
        q_a=float(qa),
        nll=float(val + n_terms * np.log(2 * np.pi)),
        n_evals=fit.n_evals,
        converged=fit.converged,
        rejected=rejected,
    )


# --------------------------------------------------------------------------------------
# filterpy filters
# --------------------------------------------------------------------------------------
class TailFilterOutput(NamedTuple):
    """Output of :func:`run_tail_filter`.

    Attributes
    ----------
    xs : ndarray, shape (N, 4)
        smoothed states ``[phi, f, A, c]``.
    Ps : ndarray, shape (N, 4, 4)
        smoothed covariances.
    nis : ndarray, shape (N,)
        forward-filter NIS (1 dof), NaN at predict-only frames and in the burn-in.
    rejected : ndarray of bool, shape (N,)
        measurements rejected by the outlier gate (:data:`GATE_NIS`).
    nll : float
        innovation negative log-likelihood of the forward run (kernel convention).
    """

    xs: np.ndarray
    Ps: np.ndarray
    nis: np.ndarray
    rejected: np.ndarray
    nll: float


def _transitions(dt: np.ndarray, noise: TailNoise) -> tuple[np.ndarray, np.ndarray]:
    n = len(dt)
    Fs = np.zeros((n, 4, 4))
    Qs = np.zeros((n, 4, 4))
    Fs[0] = np.eye(4)
    for k in range(1, n):
        _kernels.tail_transition(
            Fs[k], Qs[k], float(dt[k]), noise.q_f, noise.q_phi, noise.q_a, noise.q_a
        )
    return Fs, Qs


def _hx(x: np.ndarray, g: float = 1.0) -> np.ndarray:
    """Measurement function ``h(x) = c + g A sin(phi)`` (``g``: envelope gain)."""
    return np.array([x[3] + g * x[2] * np.sin(x[0])])


def _h_jacobian(x: np.ndarray, g: float = 1.0) -> np.ndarray:
    """Jacobian ``dh/dx = [g A cos(phi), 0, g sin(phi), 1]``."""
    return np.array([[g * x[2] * np.cos(x[0]), 0.0, g * np.sin(x[0]), 1.0]])


def _fx(x: np.ndarray, dt: float) -> np.ndarray:
    """Process function for the UKF: ``phi += 2 pi f dt``."""
    out = x.copy()
    out[0] = x[0] + 2 * np.pi * x[1] * dt
    return out


def run_tail_filter(
    y: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    noise: TailNoise,
    x0: np.ndarray,
    P0: np.ndarray,
    *,
    gain: np.ndarray | None = None,
    method: Literal["ekf", "ukf"] = "ekf",
) -> TailFilterOutput:
    """Forward filterpy filter (predict-only on missing frames) and RTS smoother.

    Parameters
    ----------
    y : ndarray, shape (N,)
        lateral displacement, m.
    ok : ndarray of bool, shape (N,)
        frames with a measurement.
    dt : ndarray, shape (N,)
        time steps (``dt[0]`` unused).
    noise : TailNoise
    x0, P0 : ndarray
        initial state and covariance.
    gain : ndarray, shape (N,), optional
        envelope gain ``g_k`` of the measurement (:func:`envelope_gain`; default 1).
    method : {"ekf", "ukf"}
        filterpy ExtendedKalmanFilter + linear RTS smoother (exact for the linear
        dynamics), or UnscentedKalmanFilter + its own ``rts_smoother``.

    Returns
    -------
    TailFilterOutput
    """
    n = len(y)
    r = noise.measurement_std**2
    g = np.ones(n) if gain is None else np.asarray(gain, dtype=float)
    Fs, Qs = _transitions(dt, noise)
    Xf = np.zeros((n, 4))
    Pf = np.zeros((n, 4, 4))
    nis = np.full(n, np.nan)
    rejected = np.zeros(n, bool) if noise.rejected is None else noise.rejected.copy()
    use = np.asarray(ok, bool) & ~rejected
    n_upd = 0
    nll = 0.0
    if method == "ekf":
        ekf = ExtendedKalmanFilter(dim_x=4, dim_z=1)
        ekf.x = x0.astype(float).copy()
        ekf.P = P0.astype(float).copy()
        ekf.R = np.array([[r]])
        for k in range(n):
            if k > 0:
                ekf.F = Fs[k]
                ekf.Q = Qs[k]
                ekf.predict()
            if use[k]:
                ekf.update(np.array([y[k]]), _h_jacobian, _hx, args=(g[k],),
                           hx_args=(g[k],))
                if n_upd >= N_BURN:
                    s_k = float(ekf.S[0, 0])
                    nis[k] = float(ekf.y[0]) ** 2 / s_k
                    nll += np.log(s_k) + nis[k] + LOG_2PI
                n_upd += 1
            Xf[k] = ekf.x
            Pf[k] = ekf.P
        smoother = KalmanFilter(dim_x=4, dim_z=1)
        xs, ps, _, _ = smoother.rts_smoother(Xf, Pf, Fs=Fs, Qs=Qs)
        return TailFilterOutput(xs, ps, nis, rejected, float(nll))
    if method != "ukf":
        raise ValueError(f"unknown method {method!r}; use 'ekf' or 'ukf'")
    dt_med = float(np.median(dt[1:])) if n > 1 else 1.0
    points = MerweScaledSigmaPoints(4, alpha=0.5, beta=2.0, kappa=-1.0)
    ukf = UnscentedKalmanFilter(
        dim_x=4, dim_z=1, dt=dt_med, hx=_hx, fx=_fx, points=points,
        sqrt_fn=lambda P: np.linalg.cholesky(P).T,
    )
    ukf.x = x0.astype(float).copy()
    ukf.P = P0.astype(float).copy()
    ukf.R = np.array([[r]])
    for k in range(n):
        if k > 0:
            ukf.Q = Qs[k]
            ukf.predict(dt=float(dt[k]))
        if use[k]:
            ukf.update(np.array([y[k]]), g=g[k])
            if n_upd >= N_BURN:
                s_k = float(ukf.S[0, 0])
                nis[k] = float(ukf.y[0]) ** 2 / s_k
                nll += np.log(s_k) + nis[k] + LOG_2PI
            n_upd += 1
        Xf[k] = ukf.x
        Pf[k] = ukf.P
    # filterpy's UKF smoother propagates k -> k+1 with dts[k] and its own fixed Q
    ukf.Q = _transitions(np.array([0.0, dt_med]), noise)[1][1]
    dts_next = np.append(dt[1:], dt_med)
    xs, ps, _ = ukf.rts_smoother(Xf, Pf, dts=dts_next)
    return TailFilterOutput(xs, ps, nis, rejected, float(nll))


# --------------------------------------------------------------------------------------
# the whole tail-beat estimate
# --------------------------------------------------------------------------------------
def _unavailable(n: int, ok: np.ndarray, welch: WelchPeak, commanded: float | None,
                 reason: str) -> TailBeatEstimate:
    nan = np.full(n, np.nan)
    return TailBeatEstimate(
        f=nan, f_std=nan.copy(), phase=nan.copy(), amplitude=nan.copy(), offset=nan.copy(),
        flag=np.zeros(n, bool), ok=ok, welch=welch, noise=None, commanded=commanded,
        nis_stats=nis_consistency(np.array([]), 1), available=False, reason=reason,
    )


def _start_frequency(t: np.ndarray, y: np.ndarray, ok: np.ndarray, welch: WelchPeak,
                     min_frames: int) -> float:  # fmt: skip
    """Start frequency of the filter, Hz: the spectral peak of the first
    :data:`INIT_WINDOW_S` (the whole-trial peak can belong to a later part when the
    frequency changes), else the whole trial's."""
    f0 = welch.frequency
    head = t <= t[0] + INIT_WINDOW_S
    if t[-1] - t[0] > 1.5 * INIT_WINDOW_S and ok[head].sum() >= max(min_frames, 0.5 * head.sum()):
        local = welch_peak(t[head], y[head], ok[head], segment_s=INIT_WINDOW_S)
        if np.isfinite(local.frequency) and local.snr >= MIN_PEAK_SNR:
            f0 = local.frequency
    return f0


def _unusable(f: np.ndarray, n_ok: int, n: int, welch_hz: float, commanded: float | None,
              tol_hz: float) -> str:
    """Why the filtered tail-beat frequency is not to be used ('' when it is usable).

    A frequency that is not positive has no meaning.  With most fin tips missing
    (fewer than :data:`MIN_TIP_FRACTION` of the frames) the filter may follow the gaps'
    pattern rather than the tip's phase; its estimate is then refused when it leaves
    the commanded frequency (or, without one, the tip's own spectral peak) by more than
    ``tol_hz``.  A frequency that disagrees while the tips are there is kept and flagged
    (a real change of frequency, or a wrong command).
    """
    mean = float(np.mean(f))
    tips = f"{n_ok} of {n} frames have a fin tip"
    if not mean > 0:
        return f"the filter's mean tail-beat frequency {mean:.2f} Hz is not positive ({tips})"
    if n_ok >= MIN_TIP_FRACTION * n:
        return ""
    ref, name = ((commanded, "commanded") if commanded is not None and np.isfinite(commanded)
                 else (welch_hz, "spectral-peak"))  # fmt: skip
    if np.isfinite(ref) and abs(mean - ref) > tol_hz:
        return (f"only {tips} and the filter's mean frequency {mean:.2f} Hz is off the "
                f"{name} {ref:.2f} Hz")
    return ""


def _disagree(f: np.ndarray, f_std: np.ndarray, ref: float | None, tol_hz: float) -> np.ndarray:
    """Frames where ``f`` differs from ``ref`` materially (> ``tol_hz``) and
    significantly (> 3 sigma); none without a reference."""
    if ref is None or not np.isfinite(ref):
        return np.zeros(len(f), bool)
    d = np.abs(f - ref)
    return (d > tol_hz) & (d > 3 * f_std)


def estimate_tail_beat(
    t: np.ndarray,
    lateral: np.ndarray,
    ok: np.ndarray | None = None,
    *,
    commanded_frequency: float | None = None,
    method: Literal["ekf", "ukf"] = "ekf",
    tol_hz: float = DEFAULTS.tail_beat.tol_hz,
    min_frames: int = 10,
    min_fraction: float = 0.2,
    use_envelope: bool = DEFAULTS.tail_beat.use_envelope,
    from_rest: bool = False,
    noise: TailNoiseSpec = DEFAULTS.noise.tail,
    rest_min_gap: int = DEFAULTS.priors.rest_min_gap,
) -> TailBeatEstimate:
    """Tail-beat frequency f(t) with its std, smoothed, and its cross-checks.

    Parameters
    ----------
    t : ndarray, shape (N,)
        strictly increasing frame times, s.
    lateral : ndarray, shape (N,)
        fin-tip lateral displacement in the head frame, m
        (:func:`lateral_displacement`); NaN = missing.
    ok : ndarray of bool, shape (N,), optional
        usable frames (default: finite ``lateral``).
    commanded_frequency : float, optional
        commanded tail-beat frequency, Hz, for the cross-check.
    method : {"ekf", "ukf"}
        see :func:`run_tail_filter`.
    tol_hz : float
        disagreement tolerance, Hz.
    min_frames, min_fraction : int, float
        fewer usable frames than this -> tail beat unavailable.
    use_envelope : bool
        model the oscillation envelope as a known gain (:func:`envelope_gain`;
        docs/decisions/estimation-tail-envelope.md).
    from_rest : bool
        the trial is known to start from rest (:func:`envelope_gain`).
    noise : TailNoiseSpec
        bounds or fixed value of each noise parameter (:func:`fit_tail_noise`).
    rest_min_gap : int
        leading frames without a measurement that mark a start from rest
        (:func:`envelope_gain`).

    Returns
    -------
    TailBeatEstimate
        ``available=False`` (all NaN) when there are too few frames or no clear
        spectral peak.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(lateral, dtype=float)
    n = len(t)
    ok = np.isfinite(y) if ok is None else (np.asarray(ok, bool) & np.isfinite(y))
    nan_peak = WelchPeak(float("nan"), 0.0, float("nan"))
    if ok.sum() < max(min_frames, min_fraction * n):
        return _unavailable(n, ok, nan_peak, commanded_frequency,
                            f"only {int(ok.sum())} of {n} frames have a fin-tip lateral position")
    welch = welch_peak(t, y, ok)
    if not np.isfinite(welch.frequency) or welch.snr < MIN_PEAK_SNR:
        return _unavailable(n, ok, welch, commanded_frequency,
                            f"no clear tail-beat peak (Welch peak/median power {welch.snr:.1f} "
                            f"< {MIN_PEAK_SNR:g})")
    dt = np.concatenate([[0.0], np.diff(t)])
    f0 = _start_frequency(t, y, ok, welch, min_frames)
    gain = (envelope_gain(t, y, ok, f0, from_rest=from_rest, rest_min_gap=rest_min_gap)
            if use_envelope else np.ones(n))
    x0, P0 = _initial_state(t, y, ok, f0, gain)
    fitted = fit_tail_noise(y, ok, dt, x0, P0, gain=gain, noise=noise)
    xs, ps, nis, rejected, nll_fp = run_tail_filter(
        y, ok, dt, fitted, x0, P0, gain=gain, method=method
    )
    f = xs[:, 1].copy()
    f_std = np.sqrt(np.maximum(ps[:, 1, 1], 0.0))
    why = _unusable(f, int(ok.sum()), n, welch.frequency, commanded_frequency, tol_hz)
    if why:
        out = _unavailable(n, ok, welch, commanded_frequency, why)
        out.extra["warning"] = (f"tail beat not used: {why}; the positions are estimated "
                                "without tail-beat harmonics")  # fmt: skip
        return out
    flag_welch = _disagree(f, f_std, welch.frequency, tol_hz)
    flag_cmd = _disagree(f, f_std, commanded_frequency, tol_hz)
    est = TailBeatEstimate(
        f=f, f_std=f_std, phase=xs[:, 0].copy(), amplitude=gain * xs[:, 2],
        gain=gain,
        offset=xs[:, 3].copy(), flag=flag_welch | flag_cmd, ok=ok, welch=welch, noise=fitted,
        commanded=commanded_frequency, nis_stats=nis_consistency(nis, 1),
    )
    if ok.sum() < MIN_TIP_FRACTION * n:
        est.extra["warning"] = (f"only {int(ok.sum())} of {n} frames have a fin tip: the "
                                f"tail-beat frequency ({float(np.mean(f)):.2f} Hz) rests on "
                                "the few that do")  # fmt: skip
    est.extra.update(
        {
            "method": method,
            "flagged_frames_vs_welch": int(flag_welch.sum()),
            "flagged_frames_vs_commanded": int(flag_cmd.sum()),
            "n_rejected": int(rejected.sum()),
            "nll_filterpy": nll_fp,
        }
    )
    return est
