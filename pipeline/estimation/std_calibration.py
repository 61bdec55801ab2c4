"""Standard deviations of the position read-outs that allow for the tracker's coloured error.

A white-noise model's covariance misses the tracker's coloured error.  The smoothed
covariance is scaled per filter axis by the level of the normalised innovations in the
harmonic bands the read-outs pass (:func:`band_noise_levels`,
:func:`calibrated_covariance`; never below the model's own), and, with the
symmetric-gait read-out, the read-outs add the tracker's phase-locked error in the
phasors read out as motion and the on-axis lines the model has no phasor for, both
measured as significant lines of the read-out residual (:func:`line_powers`,
:func:`line_readout_variance`), the tracker's error that those phasors absorb as
motion, measured where the gait has none (:func:`offaxis_error_spectrum`,
:func:`absorbed_error_variance`), and the head's motion at the on-axis harmonics above
the model's, which the read-out cannot carry, measured phase-locked in the read-out
residual (:func:`locked_line_excess`, :func:`missing_motion_variance`).  The filter,
its innovations and the NIS are unchanged.  Evidence:
docs/decisions/estimation-std-calibration.md, docs/decisions/estimation-std-coverage.md.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

from pipeline.estimation.position_model import axis_dim, gait_axes
from pipeline.estimation.position_noise import HARMONIC_SIDEBANDS, wald_line_statistic

#: Frames a phase-locked line measure needs (:func:`locked_line_excess`): two seconds
#: at 30 fps, several beats of the 1.3-2.5 Hz robot.
LOCKED_MIN_FRAMES = 60

#: Significance level per line of the phase-locked measure (:func:`locked_line_excess`):
#: a line's excess counts in proportion to how far its ratio to the side bands clears
#: the F(2, 4 K) quantile (K side bands), as in :func:`line_powers`.  Per line, not over
#: all lines of a trial: the measure estimates a variance, it does not detect, and the
#: head's 4f surge sits at 2.3 times its side bands in the median default trial
#: (Bonferroni's 7.5 would drop most of it); without a level a chance excess of white
#: noise doubled a synthetic trial's vy std (docs/decisions/estimation-std-coverage.md).
MISSING_ALPHA = 0.05

#: Innovations needed to measure their level per band (:func:`band_noise_levels`).
CALIBRATION_MIN_INNOVATIONS = 100

#: Smallest band level the read-out covariance is scaled with
#: (:func:`calibrated_covariance`): 1, the white-noise model's own covariance.
CALIBRATION_MIN_LEVEL = 1.0

#: Welch segment (s) of the residual spectrum that measures the tracker's phase-locked
#: error (:func:`locked_error_power`): 256 frames at 30 fps, a resolution of 0.12 Hz.
LOCKED_SEGMENT_S = 8.5

#: Half width (Hz) of the band around ``j f`` whose excess power is the phase-locked
#: error: the Welch resolution plus the tail-beat frequency's wander in a steady trial.
LOCKED_BAND_HZ = 0.15

#: Offsets (Hz) from ``j f`` of the bands whose median spectrum is the residual's
#: broadband floor there: beyond the centre band, inside ``f / 2`` (no other harmonic).
LOCKED_FLOOR_HZ = (0.2, 0.5)

#: Significance level of the lines of a trial, all of them together (Bonferroni over
#: the 2 axes x :data:`LOCKED_MAX_HARMONIC` lines): a band's mean spectrum must exceed
#: the floor's by the F quantile of the two bands' dof (2 per segment and independent
#: bin) before its excess counts; a chance excess of white noise would otherwise be
#: read as a tracker error (docs/decisions/estimation-std-calibration.md).
LOCKED_ALPHA = 0.05

#: Equivalent noise bandwidth of the Hann window of :func:`scipy.signal.welch`, in
#: bins: ``1.5`` bins carry one bin's independent information (dof of the line test).
HANN_ENBW_BINS = 1.5

#: Half width (Hz) of the band around a harmonic whose tracker error a phasor can
#: absorb at most (:func:`absorbed_error_variance`): up to the floor bands' edge
#: (:data:`LOCKED_FLOOR_HZ`), below f / 2 for the 1.3-2.5 Hz robot.
ABSORBED_BAND_HZ = LOCKED_FLOOR_HZ[1]

#: Harmonics of the tail beat measured in the residual (:func:`line_powers`): the
#: model's phasors and the next two (the symmetric gait moves the head along the body
#: at 4f and across it at 5f too; 5 f < 15 Hz, the Nyquist frequency at 30 fps).
LOCKED_MAX_HARMONIC = 5


def band_noise_levels(nu_norm: np.ndarray, phase: np.ndarray, t: np.ndarray,
                      f_ref: float, n_harm: int) -> np.ndarray:
    """Level of the normalised innovations in the bands the read-outs pass, per axis.

    A white-noise model's smoothed covariance is right when the innovations are white
    with unit variance.  The tracker's error is coloured, and the velocity read-out
    passes it in narrow bands only: the slow CA part near 0 Hz and each phasor near
    ``j f``.  The level in such a band is the mean of the white-noise line statistic
    (2 dof per axis, :func:`~pipeline.estimation.position_noise.wald_line_statistic`)
    at the side bands of the band's centre
    (:data:`HARMONIC_SIDEBANDS`, fractions of ``f_ref``; for the slow band the
    frequencies ``delta f_ref`` themselves), divided by its white-noise mean 2: 1 for
    white innovations, ``S(f) / S_white`` for coloured ones.  The side bands, not the
    centre, because the phasor at ``j f`` whitens the innovations at its own line.

    Parameters
    ----------
    nu_norm : ndarray, shape (N, 2)
        normalised innovations per filter axis (NaN where there was none).
    phase : ndarray, shape (N,)
        tail-beat phase, rad.
    t : ndarray, shape (N,)
        frame times, s.
    f_ref : float
        median tail-beat frequency, Hz (not finite or <= 0: no band, all levels 1).
    n_harm : int
        phasors in the model.

    Returns
    -------
    ndarray, shape (2, n_harm + 1)
        level per axis, band 0 (slow) then ``f, 2f, ...``, all the pooled level of
        the harmonic bands; 1 without phasors or with too few innovations
        (< :data:`CALIBRATION_MIN_INNOVATIONS`).
    """
    levels = np.ones((2, n_harm + 1))
    use = np.isfinite(nu_norm).all(axis=1)
    if (not n_harm or use.sum() < CALIBRATION_MIN_INNOVATIONS or not np.isfinite(f_ref)
            or f_ref <= 0):
        return levels
    e, ph, tt = nu_norm[use], phase[use], t[use]
    for a in range(2):
        # one level per axis, pooled over the harmonic bands: a band's own level
        # (16 dof) scatters by +-35 % on white noise; the slow band is not measured,
        # the CA model absorbs the colour there (levels 0.1-6 on AR(1) noise of one
        # level)
        side = [wald_line_statistic(e[:, a : a + 1],
                                j * ph + sign * 2 * np.pi * frac * f_ref * tt)
                for j in range(1, n_harm + 1)
                for frac in HARMONIC_SIDEBANDS for sign in (-1.0, 1.0)]
        levels[a] = float(np.mean(side)) / 2.0
    return levels


def calibrated_covariance(ps: np.ndarray, levels: np.ndarray, n_harm: int) -> np.ndarray:
    """Smoothed covariance with each band's block scaled to its innovation level.

    ``P' = D P D`` with ``D`` the square root of :func:`band_noise_levels` on the
    state elements of each filter axis: ``p, v, a`` by the slow band's level, the
    phasor at ``j f`` by that band's.  The estimates' error from the measurement noise
    scales with the noise spectrum in their band (an effective-sample-size argument:
    a smoother averaging over many frames sees ``S(f)``, not the white level); levels
    below 1 are raised to 1 (:data:`CALIBRATION_MIN_LEVEL`): there the filter has
    already absorbed the colour as motion (across the body near 0 Hz: 0.1), which does
    not make the motion better known.
    """
    d = axis_dim(n_harm)
    scale = np.ones(2 * d)
    lv = np.sqrt(np.maximum(levels, CALIBRATION_MIN_LEVEL))
    for a in range(2):
        scale[a * d : a * d + 3] = lv[a, 0]
        for j in range(n_harm):
            i = a * d + 3 + 2 * j
            scale[i : i + 2] = lv[a, j + 1]
    return ps * scale[None, :, None] * scale[None, None, :]


def offaxis_error_spectrum(
    resid: np.ndarray,
    ok: np.ndarray,
    t: np.ndarray,
    f_ref: float,
    r: np.ndarray,
    n_lines: int = LOCKED_MAX_HARMONIC,
) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's error at the harmonics off the gait's axes, from the residual.

    Where a symmetric gait does not move the head (along the body at the odd
    harmonics, across it at the even ones, :func:`gait_axes`) the read-out residual
    (measurement less motion read-out) is the tracker's error.  Per filter axis and
    off-axis harmonic ``j f`` (up to ``n_lines``) its Welch spectrum gives the level
    within :data:`LOCKED_BAND_HZ` of ``j f`` over the white level the model assumes
    (``2 r dt``, one-sided), and the power (m^2) within :data:`ABSORBED_BAND_HZ`.

    Parameters
    ----------
    resid : ndarray, shape (N, 2)
        measurement less position read-out, per filter axis, m.
    ok : ndarray of bool, shape (N,)
        frames whose measurement was used (the others are interpolated over).
    t : ndarray, shape (N,)
        frame times, s.
    f_ref : float
        median tail-beat frequency, Hz.
    r : ndarray, shape (2,)
        the model's measurement variances per filter axis, m^2.
    n_lines : int
        harmonics looked at.

    Returns
    -------
    level, power : ndarray, shape (2, n_lines)
        NaN at the on-axis harmonics and where the band does not fit below Nyquist.
    """
    level = np.full((2, n_lines), np.nan)
    power = np.full((2, n_lines), np.nan)
    spectra = _residual_spectra(resid, ok, t, f_ref)
    if spectra is None:
        return level, power
    fr, specs, dt, _ = spectra
    gait = gait_axes(n_lines, True)
    for a, spec in enumerate(specs):
        for j in np.flatnonzero(~gait[a]):
            dist = np.abs(fr - (j + 1) * f_ref)
            centre = dist <= LOCKED_BAND_HZ
            if (j + 1) * f_ref + ABSORBED_BAND_HZ > fr[-1] or not centre.any():
                continue
            level[a, j] = float(np.mean(spec[centre])) / (2 * float(r[a]) * dt)
            power[a, j] = float(np.sum(spec[dist <= ABSORBED_BAND_HZ])) * float(fr[1] - fr[0])
    return level, power


def neighbour_mean(values: np.ndarray, j: int) -> float:
    """Geometric mean of the finite ``values`` at the harmonics next to ``j`` (0-based
    ``j - 1``, ``j + 1``): the off-axis neighbours of an on-axis harmonic; NaN if none."""
    near = [float(values[i]) for i in (j - 1, j + 1)
            if 0 <= i < len(values) and np.isfinite(values[i]) and values[i] > 0]
    return float(np.exp(np.mean(np.log(near)))) if near else float("nan")


def line_moments(power: float, k: int, omega: np.ndarray) -> np.ndarray:
    """Variance (N, 3) a line of mean square ``power`` at ``k omega`` has in position,
    velocity and acceleration: ``P``, ``(k omega)^2 P``, ``(k omega)^4 P``."""
    w2 = (k * np.asarray(omega, dtype=float)) ** 2
    return power * np.stack([np.ones_like(w2), w2, w2 * w2], axis=1)


def absorbed_error_variance(J: np.ndarray, P: np.ndarray, levels: np.ndarray,
                            off_level: np.ndarray, off_power: np.ndarray,
                            motion: np.ndarray, omega: np.ndarray,
                            periodic: np.ndarray) -> np.ndarray:  # fmt: skip
    """Variance (N, 3) of the tracker's error that the phasors on the gait's axes
    absorb as motion, for one filter axis.

    The read-out error of a phasor on the gait's axes is the tracker's error in the
    phasor's pass band.  The innovations cannot show it (the phasor absorbs it),
    but :func:`offaxis_error_spectrum` measures the same error next door, off the
    gait's axes; its level at an on-axis harmonic is taken as the geometric mean of
    the off-axis neighbours' (:func:`neighbour_mean`; the spectrum is smooth over one
    harmonic).  The phasor's read-out variance then grows with the level not yet allowed
    for (``max(level - band level, 0)`` times its block of ``J P J^T``, the band
    level from :func:`band_noise_levels` as in :func:`calibrated_covariance`), but by
    no more than the neighbours' error power within :data:`ABSORBED_BAND_HZ`
    (``(j omega)^2`` of it in velocity): a phasor cannot absorb more of the tracker's
    error than there is.  At the periodic frames only
    (docs/decisions/estimation-std-calibration.md).

    Parameters
    ----------
    J : ndarray, shape (N, 3, d)
        the axis' read-out rows (:func:`readout_rows`).
    P : ndarray, shape (N, d, d)
        the axis' block of the smoothed covariance.
    levels : ndarray, shape (n_harm + 1,)
        the axis' row of :func:`band_noise_levels`.
    off_level, off_power : ndarray, shape (n_lines,)
        the axis' rows of :func:`offaxis_error_spectrum`.
    motion : ndarray of bool, shape (n_harm,)
        the axis' row of :func:`gait_axes`.
    omega : ndarray, shape (N,)
        angular tail-beat frequency, rad/s.
    periodic : ndarray of bool, shape (N,)
        frames of the symmetric read-out.

    Returns
    -------
    ndarray, shape (N, 3)
    """
    n = len(omega)
    out = np.zeros((n, 3))
    for j in np.flatnonzero(motion):
        lev = neighbour_mean(off_level, j)
        pw = neighbour_mean(off_power, j)
        if not np.isfinite(lev) or not np.isfinite(pw):
            continue
        blk = slice(3 + 2 * j, 5 + 2 * j)
        part = np.einsum("nij,njk,nik->ni", J[:, :, blk], P[:, blk, blk], J[:, :, blk])
        grow = max(lev - max(float(levels[j + 1]), CALIBRATION_MIN_LEVEL), 0.0)
        out += np.minimum(grow * part, line_moments(pw, j + 1, omega))
    out[~periodic] = 0.0
    return out


def _residual_spectra(resid: np.ndarray, ok: np.ndarray, t: np.ndarray, f_ref: float
                      ) -> tuple[np.ndarray, list[np.ndarray], float, int] | None:  # fmt: skip
    """Welch spectra of the read-out residual per filter axis (the unused frames
    interpolated over, :data:`LOCKED_SEGMENT_S` segments): (frequencies, spectra, frame
    interval, segments), or None without a tail-beat frequency or two used frames."""
    from scipy import signal

    ok = np.asarray(ok, bool)
    if not np.isfinite(f_ref) or f_ref <= 0 or ok.sum() < 2:
        return None
    dt = float(np.median(np.diff(t)))
    nper = min(len(t), max(8, int(round(LOCKED_SEGMENT_S / dt))))
    n_seg = (len(t) - nper) // (nper // 2) + 1
    specs = []
    for a in range(2):
        x = np.interp(t, t[ok], resid[ok, a])
        fr, spec = signal.welch(x, fs=1.0 / dt, nperseg=nper, detrend="linear")
        specs.append(spec)
    return fr, specs, dt, n_seg


def line_powers(resid: np.ndarray, ok: np.ndarray, t: np.ndarray, f_ref: float,
                n_lines: int = LOCKED_MAX_HARMONIC) -> np.ndarray:
    """Power (m^2, mean square) of the lines at ``f, 2f, ..`` in the read-out residual.

    Per filter axis and harmonic ``j f``: the excess of the Welch spectrum of ``resid``
    (measurement less the motion read-out: it keeps the tracker's lines off the gait's
    axes and the lines the model has no phasor for) within :data:`LOCKED_BAND_HZ` of
    ``j f`` over its mean at :data:`LOCKED_FLOOR_HZ` from ``j f`` (the broadband,
    coloured floor: coloured noise without lines gives ~0), integrated over the band;
    0 where the band is not significantly above the floor (:data:`LOCKED_ALPHA`) or
    does not fit below the Nyquist frequency.

    Parameters
    ----------
    resid : ndarray, shape (N, 2)
        measurement less position read-out, per filter axis, m.
    ok : ndarray of bool, shape (N,)
        frames whose measurement was used (the others are interpolated over).
    t : ndarray, shape (N,)
        frame times, s.
    f_ref : float
        median tail-beat frequency, Hz.
    n_lines : int
        harmonics measured.

    Returns
    -------
    ndarray, shape (2, n_lines)
    """
    out = np.zeros((2, n_lines))
    spectra = _residual_spectra(resid, ok, t, f_ref)
    if spectra is None:
        return out
    fr, specs, _, n_seg = spectra
    for a, spec in enumerate(specs):
        for j in range(n_lines):
            dist = np.abs(fr - (j + 1) * f_ref)
            centre = dist <= LOCKED_BAND_HZ
            floor = (dist >= LOCKED_FLOOR_HZ[0]) & (dist <= LOCKED_FLOOR_HZ[1])
            if (j + 1) * f_ref + LOCKED_FLOOR_HZ[1] > fr[-1] or not centre.any():
                continue
            level = float(np.mean(spec[floor]))
            # F test of the band against the floor, the trial's 2 n_lines lines at
            # LOCKED_ALPHA together (Bonferroni); neighbouring bins of a Hann window
            # are not independent (:data:`HANN_ENBW_BINS`)
            dof_c = 2 * n_seg * int(centre.sum()) / HANN_ENBW_BINS
            dof_f = 2 * n_seg * int(floor.sum()) / HANN_ENBW_BINS
            alpha = LOCKED_ALPHA / (2 * n_lines)
            crit = float(stats.f.isf(alpha, dof_c, dof_f))
            ratio = float(np.mean(spec[centre])) / max(level, 1e-300)
            if ratio <= crit:
                continue  # no line above the floor
            # A line just at the threshold is as likely chance as a line: its excess
            # counts in proportion to how far it clears the threshold, fully once by the
            # threshold's own margin over the floor (all or nothing, a line crossing the
            # threshold would jump the std: docs/decisions/estimation-std-calibration.md)
            weight = min(1.0, (ratio - crit) / max(crit - 1.0, 1e-9))
            excess = float(np.sum(spec[centre] - level)) * float(fr[1] - fr[0])
            out[a, j] = weight * max(excess, 0.0)
    return out


def line_readout_variance(powers: np.ndarray, n_harm: int, motion: np.ndarray,
                          omega: np.ndarray, periodic: np.ndarray, *,
                          missing: bool = True) -> np.ndarray:  # fmt: skip
    """Variance (N, 3) that the lines of one filter axis add to its position,
    velocity and acceleration read-outs, with the symmetric-gait read-out.

    The lines off the gait's axes (:func:`gait_axes`) are the tracker's error locked to
    the tail phase.  The same error sits in the phasors on the gait's axes, where no
    position-only filter can tell it from motion, and the model's covariance knows
    nothing of it (a line, not white noise); its power there is taken as the mean
    power ``L`` of the off-axis lines of the axis (the tracker's silhouette error has
    a flat amplitude spectrum over the harmonics).  An on-axis line the model has no phasor
    for (``j > n_harm``) is motion the read-out misses, less that tracker error:
    ``max(P_j - L, 0)``.  A line of mean square ``P`` at ``j omega`` has mean square
    ``P`` in position, ``(j omega)^2 P`` in velocity, ``(j omega)^4 P`` in acceleration.
    Only at the periodic frames; nothing without off-axis lines (``motion`` all True:
    no symmetric read-out).

    Parameters
    ----------
    powers : ndarray, shape (n_lines,)
        :func:`line_powers` of the axis.
    n_harm : int
        phasors in the model.
    motion : ndarray of bool, shape (n_harm,)
        the axis' row of :func:`gait_axes`: phasors read out as motion.
    omega : ndarray, shape (N,)
        angular tail-beat frequency, rad/s.
    periodic : ndarray of bool, shape (N,)
        frames of the symmetric read-out.
    missing : bool
        also the on-axis lines above ``n_harm`` (False when
        :func:`missing_motion_variance` measures them).

    Returns
    -------
    ndarray, shape (N, 3)
    """
    out = np.zeros((len(omega), 3))
    if motion.all() or not periodic.any():
        return out
    n_lines = len(powers)
    # the gait's axes over all measured lines: this axis' parity follows from motion
    even_axis = bool(n_harm >= 2 and motion[1]) or bool(n_harm >= 1 and not motion[0])
    on_axis = (np.arange(1, n_lines + 1) % 2 == 0) == even_axis
    level = float(np.mean(powers[~on_axis])) if (~on_axis).any() else 0.0
    for j in np.flatnonzero(on_axis):
        if j >= n_harm and not missing:
            continue
        p = level if j < n_harm else max(float(powers[j]) - level, 0.0)
        if p <= 0:
            continue
        out += line_moments(p, j + 1, omega)
    out[~periodic] = 0.0
    return out


def _locked_power(t: np.ndarray, e: np.ndarray, ang: np.ndarray) -> float:
    """Mean square (``(a^2 + b^2) / 2``) of the least-squares line ``a cos ang + b sin
    ang`` in ``e``, fitted with a mean and a trend."""
    X = np.column_stack([np.ones_like(t), t - t.mean(), np.cos(ang), np.sin(ang)])
    c = np.linalg.lstsq(X, e, rcond=None)[0]
    return float(c[2] ** 2 + c[3] ** 2) / 2.0


def locked_line_excess(resid: np.ndarray, use: np.ndarray, phase: np.ndarray,
                       t: np.ndarray, f_ref: float,
                       n_lines: int = LOCKED_MAX_HARMONIC) -> np.ndarray:  # fmt: skip
    """Power (m^2, mean square) of the lines locked to the tail phase in the read-out
    residual, above the residual's own level next to them.

    Per filter axis and harmonic ``j f``: the least-squares line at ``j phase`` over the
    used frames (with a mean and a trend), less the mean of the same measure at the
    side bands ``j phase +- 2 pi delta f_ref t`` (:data:`HARMONIC_SIDEBANDS`): the
    broadband error leaks into a least-squares line by about its spectrum there, so the
    difference measures the line's power without that bias.  It counts in proportion
    to how far the line's ratio to the side bands clears the F quantile of
    :data:`MISSING_ALPHA`, fully once by the quantile's own margin over 1 (a chance
    excess of noise would otherwise read as a line).  Phase-locked
    over the whole trial, the measure keeps a line that drifts less than the tail
    phase does; the Welch band excess of :func:`line_powers` (2-3 segments of
    :data:`LOCKED_SEGMENT_S` in a 16-s trial) finds the head's 4f surge on none of six
    tracked trials (docs/decisions/estimation-4f-surge.md).

    Parameters
    ----------
    resid : ndarray, shape (N, 2)
        measurement less position read-out, per filter axis, m.
    use : ndarray of bool, shape (N,)
        frames measured (and periodic: the start-up's lines grow).
    phase : ndarray, shape (N,)
        tail-beat phase, rad.
    t : ndarray, shape (N,)
        frame times, s.
    f_ref : float
        median tail-beat frequency, Hz.
    n_lines : int
        harmonics measured.

    Returns
    -------
    ndarray, shape (2, n_lines)
        0 where the harmonic's side bands do not fit below the Nyquist frequency, and
        everywhere with fewer than :data:`LOCKED_MIN_FRAMES` frames or no frequency.
    """
    out = np.zeros((2, n_lines))
    use = np.asarray(use, bool) & np.isfinite(resid).all(axis=1)
    if use.sum() < LOCKED_MIN_FRAMES or not np.isfinite(f_ref) or f_ref <= 0:
        return out
    tt, ph, e = t[use], phase[use], resid[use]
    nyquist = 0.5 / float(np.median(np.diff(t)))
    crit = float(stats.f.isf(MISSING_ALPHA, 2, 4 * len(HARMONIC_SIDEBANDS)))
    for j in range(1, n_lines + 1):
        if (j + max(HARMONIC_SIDEBANDS)) * f_ref >= nyquist:
            continue
        sides = [j * ph + sign * 2 * np.pi * frac * f_ref * tt
                 for frac in HARMONIC_SIDEBANDS for sign in (-1.0, 1.0)]
        for a in range(2):
            line = _locked_power(tt, e[:, a], j * ph)
            floor = float(np.mean([_locked_power(tt, e[:, a], s) for s in sides]))
            ratio = line / max(floor, 1e-300)
            weight = min(1.0, max(ratio - crit, 0.0) / (crit - 1.0))
            out[a, j - 1] = weight * max(line - floor, 0.0)
    return out


def missing_motion_variance(excess: np.ndarray, n_harm: int, gait: np.ndarray,
                            omega: np.ndarray, periodic: np.ndarray) -> np.ndarray:
    """Variance (N, 3) of the head's motion that one filter axis' read-out misses: its
    lines at the on-axis harmonics above the model's phasors.

    With the symmetric-gait read-out the on-axis lines of the residual above ``n_harm``
    (along the body 4f, across it 5f with three phasors) are the head's motion, which
    the states do not hold (the 4f surge of 0.6-3.6 mm/s,
    docs/decisions/estimation-4f-surge.md), plus the tracker's error there; that error
    is taken as the geometric mean of the off-axis neighbours' lines
    (:func:`neighbour_mean`, as in :func:`absorbed_error_variance`).  A line of mean
    square ``P`` at ``j omega`` has ``P``, ``(j omega)^2 P`` and ``(j omega)^4 P`` in
    position, velocity and acceleration.  At the periodic frames only.

    Parameters
    ----------
    excess : ndarray, shape (n_lines,)
        the axis' row of :func:`locked_line_excess`.
    n_harm : int
        phasors in the model.
    gait : ndarray of bool, shape (n_lines,)
        the axis' row of ``gait_axes(n_lines, True)``: the harmonics the gait moves the
        head with on this axis.
    omega : ndarray, shape (N,)
        angular tail-beat frequency, rad/s.
    periodic : ndarray of bool, shape (N,)
        frames of the symmetric read-out.

    Returns
    -------
    ndarray, shape (N, 3)
    """
    out = np.zeros((len(omega), 3))
    off = np.where(gait, np.nan, excess)
    for j in range(n_harm, len(excess)):
        if not gait[j]:
            continue
        tracker = neighbour_mean(off, j)
        p = float(excess[j]) - (tracker if np.isfinite(tracker) else 0.0)
        if p <= 0:
            continue
        out += line_moments(p, j + 1, omega)
    out[~periodic] = 0.0
    return out
