"""Kalman filter and RTS smoother for the head-link centre of mass (x0, y0).

The model (:mod:`~pipeline.estimation.position_model`): constant acceleration plus
phasors at the tail-beat frequency ``f, 2f, ..``, per axis of a frame turned to
the trial's mean body axis.  :func:`estimate_positions` fits its noise by maximum
likelihood and picks its harmonics (:mod:`~pipeline.estimation.position_noise`), then
:func:`run_position_filter` runs filterpy's filter and smoother, reads out position,
velocity and acceleration with their stds (those allow for the tracker's coloured
error, :mod:`~pipeline.estimation.std_calibration`) and checks the innovations
(:mod:`~pipeline.estimation.consistency`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter

from pipeline.estimation.consistency import nis_consistency, whiteness
from pipeline.estimation.options import DEFAULTS, PositionNoiseSpec, PriorOptions, StdOptions
from pipeline.estimation.position_model import (
    N_BURN,
    Drive,
    PositionNoise,
    axis_dim,
    axis_transition,
    gait_axes,
    heading_axis,
    initial_state,
    measurement_row,
    readout_rows,
    slow_path_deviation,
    to_frame,
)
from pipeline.estimation.position_noise import (
    fit_position_noise,
    position_nll,
    select_harmonics,
)
from pipeline.estimation.std_calibration import (
    LOCKED_MAX_HARMONIC,
    absorbed_error_variance,
    band_noise_levels,
    calibrated_covariance,
    line_powers,
    line_readout_variance,
    locked_line_excess,
    missing_motion_variance,
    offaxis_error_spectrum,
)

#: Largest rms deviation (deg) of the trial's slow heading (one-beat running mean)
#: from its mean axis for the symmetric-gait read-out (:func:`gait_axes`): the sway
#: then leaks at most sin(3 deg) = 5 % of itself into the along axis
#: (docs/decisions/estimation-symmetric-gait.md).
SYMMETRY_MAX_PATH_DEG = 3.0

#: Step (Hz) of the scan that fits the phasors' frequency to the head's own sway
#: (:func:`sway_frequency_scale`): a tenth of the likelihood peak's width over a 20-s
#: trial (docs/decisions/estimation-tail-phase.md).
SWAY_SCAN_STEP_HZ = 0.0025


@dataclass
class PositionEstimate:
    """Smoothed head-CM states.

    Attributes
    ----------
    pos, vel, acc : ndarray, shape (N, 2)
        smoothed position (m), velocity (m/s), acceleration (m/s^2).
    pos_std, vel_std, acc_std : ndarray, shape (N, 2)
        their standard deviations from the smoothed covariance.
    nis : ndarray, shape (N,)
        filter NIS (2 dof) at each update, NaN at predict-only frames.
    ok : ndarray of bool, shape (N,)
        frames that had a measurement.
    rejected : ndarray of bool, shape (N,)
        measurements rejected by the outlier gate (predict-only as well).
    noise : PositionNoise
        the noise parameters used.
    nis_stats : dict
        :func:`nis_consistency` of ``nis`` after the burn-in.
    model : str
        ``"ca"`` or ``"ca+harmonic(f,2f)"``.
    extra : dict
        diagnostics: ``nll_filterpy`` (innovation NLL of this filterpy run, same
        convention as :attr:`PositionNoise.nll`), ``ca_only`` (plain-CA fit), ...
    """

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    pos_std: np.ndarray
    vel_std: np.ndarray
    acc_std: np.ndarray
    nis: np.ndarray
    ok: np.ndarray
    rejected: np.ndarray
    noise: PositionNoise
    nis_stats: dict[str, Any]
    model: str
    extra: dict[str, Any] = field(default_factory=dict)


def _transitions(dt: np.ndarray, drive: Drive, noise: PositionNoise
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Per-frame ``F_k, Q_k`` of both axes (``[x-block, y-block]``), ``F_0 = I``."""
    n = len(dt)
    d = axis_dim(noise.n_harm)
    D = 2 * d
    Fs = np.zeros((n, D, D))
    Qs = np.zeros((n, D, D))
    Fs[0] = np.eye(D)
    for k in range(1, n):
        F, Q = axis_transition(
            dt[k], drive.omega_step[k], noise.q_jerk, noise.q_harmonic, drive.scale[k]
        )
        Fs[k, :d, :d] = Fs[k, d:, d:] = F
        Qs[k, :d, :d] = Qs[k, d:, d:] = Q
    return Fs, Qs


def _forward(z: np.ndarray, use: np.ndarray, Fs: np.ndarray, Qs: np.ndarray,
             noise: PositionNoise, x0: np.ndarray, P0: np.ndarray) -> tuple:  # fmt: skip
    """filterpy's forward filter over the frames, updating at ``use`` (``z`` in the
    filter frame): (filter, states, covariances, NIS, normalised innovations, NLL)."""
    n = len(z)
    n_harm = noise.n_harm
    d = axis_dim(n_harm)
    D = 2 * d
    h = measurement_row(n_harm)
    kf = KalmanFilter(dim_x=D, dim_z=2)
    kf.H = np.zeros((2, D))
    kf.H[0, :d] = h
    kf.H[1, d:] = h
    kf.R = np.diag(noise.r)
    kf.x = np.concatenate([x0[:, 0], x0[:, 1]])
    kf.P = np.zeros((D, D))
    kf.P[:d, :d] = kf.P[d:, d:] = P0

    Xs = np.zeros((n, D))
    Ps = np.zeros((n, D, D))
    nis = np.full(n, np.nan)
    nu_norm = np.full((n, 2), np.nan)
    n_upd = 0
    nll_fp = 0.0
    log2pi = np.log(2 * np.pi)
    for k in range(n):
        if k > 0:
            kf.predict(F=Fs[k], Q=Qs[k])
        if use[k]:
            kf.update(z[k])
            if n_upd >= N_BURN:
                y = np.ravel(kf.y)
                nis[k] = float(y @ kf.SI @ y)
                nu_norm[k] = y / np.sqrt(np.diag(kf.S))
                nll_fp += np.log(np.linalg.det(kf.S)) + nis[k] + 2 * log2pi
            n_upd += 1
        Xs[k] = kf.x
        Ps[k] = kf.P
    return kf, Xs, Ps, nis, nu_norm, nll_fp


def _readout_matrices(drive: Drive, n_harm: int, symmetric: bool
                      ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:  # fmt: skip
    """Read-out rows ``J`` (N, 3, d) per filter axis, the gait's motion mask and the
    frames of the symmetric read-out (:func:`gait_axes`)."""
    n = len(drive.omega)
    d = axis_dim(n_harm)
    # read-outs J x and sqrt(diag(J P J^T)) per frame and axis, J = [jp; jv; ja](omega_k)
    J = np.stack(
        [np.stack(readout_rows(wk, n_harm, gk))
         for wk, gk in zip(drive.omega, drive.growth, strict=True)]
    ) if n_harm else np.broadcast_to(np.stack(readout_rows(0.0, 0)), (n, 3, d))
    # per axis: the read-out of the phasors that are head motion (:func:`gait_axes`),
    # except during a start-up from rest (the first beats are not yet periodic)
    motion = gait_axes(n_harm, symmetric)
    periodic = np.ones(n, bool) if drive.startup is None else ~drive.startup
    Js = []
    for a in range(2):
        Ja = np.array(J)
        for j in np.flatnonzero(~motion[a]):
            Ja[periodic, :, 3 + 2 * j : 5 + 2 * j] = 0.0
        Js.append(Ja)
    return Js, motion, periodic


def _readout_moments(z: np.ndarray, use: np.ndarray, dt: np.ndarray, nu_norm: np.ndarray,
                     xs: np.ndarray, ps: np.ndarray, Js: list[np.ndarray],
                     motion: np.ndarray, periodic: np.ndarray, drive: Drive,
                     noise: PositionNoise, std: StdOptions = DEFAULTS.std) -> tuple:  # fmt: skip
    """Mean (N, 3, 2) and covariance (N, 3, 2, 2) of the position, velocity and
    acceleration read-outs in the filter frame, the covariance calibrated for the
    tracker's coloured error and the motion the read-out misses
    (:mod:`~pipeline.estimation.std_calibration`, ``std``), and the calibration's
    diagnostics."""
    n = len(z)
    n_harm = noise.n_harm
    d = axis_dim(n_harm)
    # the std of the read-outs allows for the tracker's coloured error, which the
    # white-noise model's covariance misses (see :func:`calibrated_covariance`)
    t_rel = np.concatenate([[0.0], np.cumsum(dt[1:])])
    f_ref = float(np.median(drive.omega)) / (2 * np.pi)
    levels = band_noise_levels(nu_norm, drive.phase, t_rel, f_ref, n_harm)
    ps_cal = calibrated_covariance(ps, levels, n_harm)
    mean = np.zeros((n, 3, 2))  # (frame, p|v|a, filter axis)
    cov = np.zeros((n, 3, 2, 2))
    for a in range(2):
        blk = slice(a * d, (a + 1) * d)
        mean[:, :, a] = np.einsum("nij,nj->ni", Js[a], xs[:, blk])
        for b in range(2):
            blk_b = slice(b * d, (b + 1) * d)
            cov[:, :, a, b] = np.einsum("nij,njk,nik->ni", Js[a], ps_cal[:, blk, blk_b],
                                        Js[b])
    # the tracker's phase-locked error in the phasors read out as motion
    resid = np.where(use[:, None], z - mean[:, 0, :], np.nan)
    locked = (line_powers(resid, use, t_rel, f_ref) if n_harm
              else np.zeros((2, LOCKED_MAX_HARMONIC)))
    # the head's motion at the on-axis harmonics above the model's, which the read-out
    # cannot carry (with the symmetric read-out only: it tells motion from error)
    measure_missing = std.missing_motion and bool(n_harm) and not motion.all()
    excess = (locked_line_excess(resid, use & periodic, drive.phase, t_rel, f_ref)
              if measure_missing else np.zeros((2, LOCKED_MAX_HARMONIC)))
    gait = gait_axes(LOCKED_MAX_HARMONIC, True)
    for a in range(2):
        cov[:, :, a, a] += line_readout_variance(locked[a], n_harm, motion[a], drive.omega,
                                                 periodic, missing=not measure_missing)
        if measure_missing:
            cov[:, :, a, a] += missing_motion_variance(excess[a], n_harm, gait[a],
                                                       drive.omega, periodic)
    # the tracker's error that the on-axis phasors absorb as motion, measured off axis
    off_level, off_power = offaxis_error_spectrum(resid, use, t_rel, f_ref, noise.r)
    if not motion.all():
        for a in range(2):
            blk = slice(a * d, (a + 1) * d)
            cov[:, :, a, a] += absorbed_error_variance(
                Js[a], ps[:, blk, blk], levels[a], off_level[a], off_power[a], motion[a],
                drive.omega, periodic)
    calibration = {"band_noise_levels": levels.tolist(),
                   "offaxis_level": np.nan_to_num(off_level, nan=-1).tolist(),
                   "line_power_m2": locked.tolist(),
                   "locked_excess_m2": excess.tolist()}
    return mean, cov, calibration


def run_position_filter(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    noise: PositionNoise,
    drive: Drive | None = None,
    *,
    symmetric: bool = False,
    prior: PriorOptions = DEFAULTS.priors,
    std: StdOptions = DEFAULTS.std,
) -> PositionEstimate:
    """Run filterpy's KalmanFilter forward and its RTS smoother backward.

    Parameters
    ----------
    z : ndarray, shape (N, 2)
        measured (x0, y0), m (NaN where ``~ok``; never fed to the filter).
    ok : ndarray of bool, shape (N,)
        frames with a measurement; the others are predict-only steps.
    dt : ndarray, shape (N,)
        time steps (``dt[0]`` unused).
    noise : PositionNoise
        noise parameters (typically from :func:`fit_position_noise`).
    drive : Drive, optional
        tail-beat timing of the phasors (required when ``noise.n_harm > 0``).
    symmetric : bool
        read out only the phasors a symmetric gait moves the head with
        (:func:`gait_axes`; not in ``drive.startup``): the others are the tracker's
        error, locked to the tail phase.
    prior : PriorOptions
        the filter's prior (:func:`~pipeline.estimation.position_model.initial_state`).
    std : StdOptions
        what the read-outs' stds allow for (:func:`_readout_moments`).

    Returns
    -------
    PositionEstimate

    Notes
    -----
    Measurements in ``noise.rejected`` (outliers found by the noise fit) are treated
    as missing.  Loop ``predict(F_k, Q_k)`` / ``update(z_k)`` by hand: filterpy's ``batch_filter``
    mis-handles ``z`` of shape (N, 2) and cannot skip frames.  ``Fs[k]`` is the
    transition *into* frame k, the convention of ``KalmanFilter.rts_smoother``
    (which uses ``Fs[k+1]`` to go from k to k+1).
    """
    n = len(z)
    n_harm = noise.n_harm
    if n_harm and drive is None:
        raise ValueError("a Drive is required for a model with harmonic oscillators")
    if drive is None or not n_harm:
        drive = Drive.none(n)
    # the filter runs in the noise's frame (along / across the mean heading), where the
    # measurement noise is uncorrelated; the read-outs are rotated back to the world
    angle = noise.frame_angle
    z = to_frame(z, angle)

    Fs, Qs = _transitions(dt, drive, noise)

    rejected = np.zeros(n, bool) if noise.rejected is None else noise.rejected.copy()
    use = np.asarray(ok, bool) & ~rejected
    x0, P0 = initial_state(z, ok, n_harm, dt, drive.from_rest, prior)
    kf, Xs, Ps, nis, nu_norm, nll_fp = _forward(z, use, Fs, Qs, noise, x0, P0)
    xs, ps, _, _ = kf.rts_smoother(Xs, Ps, Fs=Fs, Qs=Qs)

    Js, motion, periodic = _readout_matrices(drive, n_harm, symmetric)
    mean, cov, calibration = _readout_moments(z, use, dt, nu_norm, xs, ps, Js, motion,
                                              periodic, drive, noise, std)
    # back to world axes: mean Rot m, covariance Rot C Rot^T
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    mean = mean @ rot.T
    var = np.einsum("ia,nkab,ib->nki", rot, cov, rot)
    std = np.sqrt(np.maximum(var, 0.0))
    pos, vel, acc = (mean[:, i].copy() for i in range(3))
    pos_std, vel_std, acc_std = (std[:, i].copy() for i in range(3))

    nis_stats = nis_consistency(nis, 2)
    nis_stats["whiteness"] = whiteness(nu_norm.ravel())
    return PositionEstimate(
        pos=pos,
        vel=vel,
        acc=acc,
        pos_std=pos_std,
        vel_std=vel_std,
        acc_std=acc_std,
        nis=nis,
        ok=np.asarray(ok, bool).copy(),
        rejected=rejected,
        noise=noise,
        nis_stats=nis_stats,
        model="ca" if n_harm == 0 else "ca+harmonic(" + ",".join(
            "f" if j == 0 else f"{j + 1}f" for j in range(n_harm)) + ")",
        # the filterpy run's own innovation likelihood: equals noise.nll when the noise
        # came from fit_position_noise (the kernel replicates this filter)
        extra={"nll_filterpy": float(nll_fp), "symmetric_gait": bool(symmetric and n_harm),
               "std_calibration": calibration},
    )


def sway_frequency_scale(t: np.ndarray, z: np.ndarray, ok: np.ndarray, dt: np.ndarray,
                         f_tail: np.ndarray, gain: np.ndarray | None, noise: PositionNoise,
                         tol_hz: float,
                         prior: PriorOptions = DEFAULTS.priors) -> float:  # fmt: skip
    """Factor on ``f_tail`` that best explains the head's own sway.

    The position likelihood at ``noise`` (innovations of the used frames, no gate) is
    scanned over phasor frequencies ``k f_tail(t)`` whose median lies within ``tol_hz``
    of the tail's (steps of :data:`SWAY_SCAN_STEP_HZ`), the best step refined by a
    parabola through it and its neighbours.  The head sways at the tail-beat frequency
    and its harmonics, so the likelihood peaks sharply at the true frequency (width
    ~0.02 Hz over 20 s) even where the fin tips do not pin the tail's phase.
    """
    f_med = float(np.median(f_tail))
    if not (np.isfinite(f_med) and f_med > 0 and tol_hz > 0):
        return 1.0
    n_step = int(np.ceil(tol_hz / SWAY_SCAN_STEP_HZ))
    ks = 1.0 + np.arange(-n_step, n_step + 1) * SWAY_SCAN_STEP_HZ / f_med
    ks = ks[ks > 0]
    zf = to_frame(z, noise.frame_angle)
    use = np.asarray(ok, bool) if noise.rejected is None else ok & ~noise.rejected

    def nll(k: float) -> float:
        drive = Drive.from_tail(t, f_tail * k, None, gain)
        val, _, _ = position_nll(zf, use, dt, drive, noise.r, noise.q_jerk,
                                 noise.q_harmonic, gate=np.inf, prior=prior)
        return val

    vals = np.array([nll(k) for k in ks])
    i = int(np.argmin(vals))
    if 0 < i < len(ks) - 1:
        a, b, c = vals[i - 1 : i + 2]
        den = a - 2 * b + c
        if den > 0:
            k_ref = ks[i] + 0.5 * (a - c) / den * (ks[1] - ks[0])
            if nll(k_ref) < vals[i]:
                return float(k_ref)
    return float(ks[i])


def estimate_positions(
    t: np.ndarray,
    z: np.ndarray,
    ok: np.ndarray,
    f_tail: np.ndarray | None = None,
    *,
    phase: np.ndarray | None = None,
    gain: np.ndarray | None = None,
    n_harm: int | None = None,
    n_max: int = DEFAULTS.harmonics.auto_max,
    compare_ca: bool = True,
    heading: np.ndarray | None = None,
    noise: PositionNoiseSpec = DEFAULTS.noise.position,
    prior: PriorOptions = DEFAULTS.priors,
    std: StdOptions = DEFAULTS.std,
    fit_frequency_hz: float = 0.0,
) -> PositionEstimate:
    """Fit the noise by maximum likelihood, then filter and smooth.

    Parameters
    ----------
    t : ndarray, shape (N,)
        strictly increasing frame times, s.
    z : ndarray, shape (N, 2)
        measured head-CM positions, m (NaN where ``~ok``).
    ok : ndarray of bool, shape (N,)
        frames with a measurement.
    f_tail : ndarray, shape (N,), optional
        tail-beat frequency per frame, Hz; ``None`` (or all NaN) -> plain CA model.
    phase : ndarray, shape (N,), optional
        tail-beat phase per frame, rad (recommended with ``f_tail``).
    gain : ndarray, shape (N,), optional
        tail-beat envelope gain per frame (see :class:`Drive`).
    n_harm : int, optional
        number of phasors at f, 2f, ... when ``f_tail`` is given; ``None``: chosen by
        :func:`select_harmonics` (2 to ``n_max``).
    n_max : int
        largest number of phasors the selection may use.
    compare_ca : bool
        also fit the plain CA model and report its likelihood (AIC comparison).
    heading : ndarray, shape (N,), optional
        tracked heading per frame, rad: the measurement noise is fitted along and
        across the trial's mean heading (:func:`heading_axis`); ``None``: world axes.
    noise : PositionNoiseSpec
        bounds or fixed value of each noise parameter.
    prior : PriorOptions
        the filter's prior.
    std : StdOptions
        what the read-outs' stds allow for.
    fit_frequency_hz : float
        > 0: the phasors' frequency is fitted to the head's sway within this many Hz
        of ``f_tail`` (:func:`sway_frequency_scale`), for a tail beat whose phase the
        fin tips do not pin; 0: ``f_tail`` as it is.

    Returns
    -------
    PositionEstimate
    """
    t = np.asarray(t, dtype=float)
    angle = heading_axis(heading, ok)
    dt = np.concatenate([[0.0], np.diff(t)])
    drive = None
    if f_tail is not None and np.isfinite(f_tail).all() and n_harm != 0:
        drive = Drive.from_tail(t, f_tail, phase, gain)
    spec = {"noise": noise, "prior": prior}

    def fit(drive: Drive | None, start: PositionNoise | None = None
            ) -> tuple[PositionNoise, list[dict[str, Any]]]:  # fmt: skip
        if drive is None:
            return fit_position_noise(z, ok, dt, None, frame_angle=angle, **spec), []
        if n_harm is None:
            return select_harmonics(z, ok, dt, drive, n_min=min(2, n_max), n_max=n_max,
                                    frame_angle=angle, t=t, spec=noise, prior=prior)
        return fit_position_noise(z, ok, dt, drive, n_harm=n_harm, frame_angle=angle,
                                  start=start, **spec), []

    fitted, tests = fit(drive)
    scale = 1.0
    if drive is not None and fit_frequency_hz > 0:
        scale = sway_frequency_scale(t, z, ok, dt, f_tail, gain, fitted, fit_frequency_hz,
                                     prior)
        f_tail = np.asarray(f_tail, dtype=float) * scale
        drive = Drive.from_tail(t, f_tail, None, gain)
        fitted, tests = fit(drive, fitted)
    # the symmetric-gait read-out needs the filter frame on the body axis and a path
    # that keeps to it
    path_dev = float("inf")
    if drive is not None:
        path_dev = slow_path_deviation(heading, ok, t, float(np.median(f_tail)), angle)
    symmetric = bool(path_dev <= np.deg2rad(SYMMETRY_MAX_PATH_DEG))
    est = run_position_filter(z, ok, dt, fitted, drive, symmetric=symmetric, prior=prior,
                              std=std)
    est.extra["harmonic_tests"] = tests
    est.extra["sway_frequency_scale"] = scale
    est.extra["slow_path_deviation_deg"] = (float(np.degrees(path_dev))
                                            if np.isfinite(path_dev) else None)
    if compare_ca and fitted.n_harm:
        ca = fit_position_noise(z, ok, dt, None, frame_angle=angle, **spec)
        k_full = 3 + fitted.n_harm
        est.extra["ca_only"] = {
            "nll": ca.nll,
            "measurement_std_m": ca.measurement_std,
            "q_jerk_m2_s5": ca.q_jerk,
            # AIC = 2 k + 2 NLL; positive = the harmonic model is better
            "delta_aic_vs_harmonic": (2 * 3 + 2 * ca.nll) - (2 * k_full + 2 * fitted.nll),
        }
    return est
