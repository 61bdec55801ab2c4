"""Synthetic track files with known truth, for the estimation stage's tests and benchmarks.

A kinematic (not dynamic) swimmer: the head-link centre of mass moves along a straight
line at a mean speed, with a lateral sway at the tail-beat frequency and a surge ripple
at twice that frequency, its heading yaws at the tail-beat frequency, and the fin tip
follows from :func:`pipeline.model.kinematics.joint_positions` with sinusoidal joint
angles.  Gaussian noise is added to the measured coordinates and some frames are marked
lost, exactly as a tracker would report them (contract: ``results/tracks/<trial>.csv``).

Truth (head centre of mass, tail phase ``psi(t) = 2 pi int f dt``)::

    p(t) = p0 + (U t + a_s sin(2 psi + d_s) + a_4 sin(4 psi + d_4)) e_par + a_n sin(psi) e_perp
    v(t) = (U + 2 a_s psi' cos(2 psi + d_s) + 4 a_4 psi' cos(4 psi + d_4)) e_par
           + a_n psi' cos(psi) e_perp

with ``e_par = (cos h, sin h)``, ``e_perp = (-sin h, cos h)``, ``h`` the mean heading and
``psi' = 2 pi f(t)``.  The lateral sway amplitude ``a_n`` is set from the requested
peak lateral speed ``vy_amp`` at the initial frequency, the surge ripple's ``a_s`` and
its overtone's ``a_4`` likewise from ``vx_ripple`` and ``vx_ripple4``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.model.kinematics import joint_positions


@dataclass(frozen=True)
class SyntheticTrial:
    """A synthetic track table and its truth.

    Attributes
    ----------
    tracks : pandas.DataFrame
        ``t, x0, y0, theta0, xt, yt, quality`` as the tracking stage writes them.
    truth : pandas.DataFrame
        ``t, x0, y0, theta0, vx, vy, f_tail`` (noise-free).
    """

    tracks: pd.DataFrame
    truth: pd.DataFrame


def synthetic_trial(
    *,
    duration: float = 20.0,
    fps: float = 30.0,
    speed: float = 0.4,
    heading: float = 0.3,
    f_tail: float = 2.0,
    f_step: tuple[float, float] | None = None,
    vy_amp: float = 0.08,
    vx_ripple: float = 0.015,
    vx_ripple4: float = 0.0,
    speed_wobble: float = 0.0,
    yaw_amp_deg: float = 4.0,
    joint_amp_deg: tuple[float, float, float] = (26.0, 30.0, 20.0),
    joint_lag_deg: tuple[float, float] = (70.0, 40.0),
    noise_m: float = 1e-3,
    noise_body_m: tuple[float, float] | None = None,
    heading_noise_rad: float = 0.01,
    n_lost: int = 12,
    gap: tuple[int, int] | None = (150, 5),
    seed: int = 0,
) -> SyntheticTrial:
    """Build a synthetic trial.

    Parameters
    ----------
    duration, fps : float
        trial length (s) and frame rate (Hz).
    speed : float
        mean swimming speed U, m/s.
    heading : float
        mean heading h, rad.
    f_tail : float
        tail-beat frequency, Hz.
    f_step : (float, float), optional
        ``(t_step, f_after)``: the frequency jumps to ``f_after`` at ``t_step``
        (phase-continuous).
    vy_amp : float
        peak lateral (sway) speed of the head at the initial frequency, m/s.
    vx_ripple : float
        peak surge-speed ripple at twice the tail-beat frequency, m/s.
    vx_ripple4 : float
        peak surge-speed overtone at four times the tail-beat frequency, m/s (the
        virtual tank's head carries 0.6-3.6 mm/s there:
        docs/decisions/estimation-4f-surge.md).
    speed_wobble : float
        slow variation of the mean speed, m/s: four sinusoids at 0.1-0.6 Hz with
        random phases, amplitudes summing to this (exact derivatives, so the truth
        velocity stays exact).
    yaw_amp_deg : float
        heading oscillation amplitude, degrees.
    joint_amp_deg, joint_lag_deg : tuple of float
        joint angle amplitudes (phi1, phi2, phi3) and the phase lags of phi2 behind
        phi1 and of phi3 behind phi2, degrees.
    noise_m : float
        std of the Gaussian noise on x0, y0, xt, yt, m.
    noise_body_m : (float, float), optional
        ``(along, lateral)``: the noise on x0, y0 instead has these stds along and
        across the true heading, m (a tracker's error is anisotropic in the body frame).
    heading_noise_rad : float
        std of the noise on theta0, rad.
    n_lost : int
        number of isolated random lost frames.
    gap : (int, int), optional
        ``(start_frame, length)`` of a run of consecutive lost frames.
    seed : int
        random seed.

    Returns
    -------
    SyntheticTrial
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration * fps))
    t = np.arange(n) / fps
    f = np.full(n, float(f_tail))
    if f_step is not None:
        f[t >= f_step[0]] = f_step[1]
    # psi(t) = 2 pi int_0^t f: exact for piecewise-constant f
    psi = 2 * np.pi * np.concatenate([[0.0], np.cumsum(f[:-1] * np.diff(t))])
    dpsi = 2 * np.pi * f
    a_n = vy_amp / (2 * np.pi * f_tail)
    a_s = vx_ripple / (4 * np.pi * f_tail)
    d_s = 0.7
    a_4, d_4 = vx_ripple4 / (8 * np.pi * f_tail), -0.4
    e_par = np.array([np.cos(heading), np.sin(heading)])
    e_perp = np.array([-np.sin(heading), np.cos(heading)])
    s_par = speed * t + a_s * np.sin(2 * psi + d_s) + a_4 * np.sin(4 * psi + d_4)
    s_perp = a_n * np.sin(psi)
    v_par = (speed + 2 * a_s * dpsi * np.cos(2 * psi + d_s)
             + 4 * a_4 * dpsi * np.cos(4 * psi + d_4))
    if speed_wobble:
        v_par, s_par = _wobble(t, v_par, s_par, speed_wobble, rng)
    v_perp = a_n * dpsi * np.cos(psi)
    p0 = np.array([1.0, 1.2])
    pos = p0 + s_par[:, None] * e_par + s_perp[:, None] * e_perp
    vel = v_par[:, None] * e_par + v_perp[:, None] * e_perp
    # heading yaws a quarter period ahead of the sway
    theta0 = heading + np.deg2rad(yaw_amp_deg) * np.sin(psi + np.pi / 2)
    truth, tip = _truth_table(t, pos, vel, theta0, psi, f, joint_amp_deg, joint_lag_deg)
    meas = _measured(truth, tip, rng, noise_m=noise_m, noise_body_m=noise_body_m,
                     heading_noise_rad=heading_noise_rad, n_lost=n_lost, gap=gap)
    return SyntheticTrial(tracks=meas, truth=truth)


def _measured(truth: pd.DataFrame, tip: np.ndarray, rng: np.random.Generator, *,
              noise_m: float, noise_body_m: tuple[float, float] | None,
              heading_noise_rad: float, n_lost: int,
              gap: tuple[int, int] | None) -> pd.DataFrame:  # fmt: skip
    """The tracks a tracker would report for ``truth`` (see :func:`synthetic_trial`)."""
    n = len(truth)
    t = truth["t"].to_numpy()
    pos = truth[["x0", "y0"]].to_numpy()
    theta0 = truth["theta0"].to_numpy()
    # (drawn in the same order with either noise model: same stream for the rest)
    err = np.c_[rng.standard_normal(n), rng.standard_normal(n)]
    if noise_body_m is None:
        err = noise_m * err
    else:
        e_a, e_l = noise_body_m[0] * err[:, 0], noise_body_m[1] * err[:, 1]
        err = np.c_[e_a * np.cos(theta0) - e_l * np.sin(theta0),
                    e_a * np.sin(theta0) + e_l * np.cos(theta0)]
    meas = pd.DataFrame(
        {
            "t": t,
            "x0": pos[:, 0] + err[:, 0],
            "y0": pos[:, 1] + err[:, 1],
            "theta0": theta0 + heading_noise_rad * rng.standard_normal(n),
            "xt": tip[:, 0] + noise_m * rng.standard_normal(n),
            "yt": tip[:, 1] + noise_m * rng.standard_normal(n),
            "quality": "ok",
        }
    )
    lost = np.zeros(n, bool)
    if n_lost:
        lost[rng.choice(np.arange(5, n - 5), size=n_lost, replace=False)] = True
    if gap is not None:
        lost[gap[0] : gap[0] + gap[1]] = True
    meas.loc[lost, "quality"] = "lost"
    meas.loc[lost, ["x0", "y0", "theta0", "xt", "yt"]] = np.nan
    return meas


def _wobble(t: np.ndarray, v_par: np.ndarray, s_par: np.ndarray, speed_wobble: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Add the slow speed variation of :func:`synthetic_trial` (four sinusoids at
    0.1-0.6 Hz, random phases, exact integral) to the along-track speed and path."""
    nu = np.array([0.1, 0.23, 0.37, 0.6])
    b = speed_wobble * np.array([0.4, 0.3, 0.2, 0.1])
    ph = rng.uniform(0, 2 * np.pi, nu.size)
    arg = 2 * np.pi * nu[:, None] * t[None, :] + ph[:, None]
    v_par = v_par + (b[:, None] * np.sin(arg)).sum(axis=0)
    s_par = s_par - (b[:, None] / (2 * np.pi * nu[:, None]) * (np.cos(arg) - np.cos(
        ph[:, None]))).sum(axis=0)
    return v_par, s_par


def _truth_table(t: np.ndarray, pos: np.ndarray, vel: np.ndarray, theta0: np.ndarray,
                 psi: np.ndarray, f: np.ndarray, joint_amp_deg: tuple[float, float, float],
                 joint_lag_deg: tuple[float, float]
                 ) -> tuple[pd.DataFrame, np.ndarray]:  # fmt: skip
    """Truth table (sinusoidal joint angles behind the tail phase ``psi``) and fin tip."""
    a1, a2, a3 = np.deg2rad(joint_amp_deg)
    l2, l3 = np.deg2rad(joint_lag_deg)
    phi1 = a1 * np.sin(psi)
    phi2 = a2 * np.sin(psi - l2)
    phi3 = a3 * np.sin(psi - l2 - l3)
    tip = joint_positions(pos[:, 0], pos[:, 1], theta0, phi1, phi2, phi3)["tip"]
    truth = pd.DataFrame(
        {
            "t": t,
            "x0": pos[:, 0],
            "y0": pos[:, 1],
            "theta0": theta0,
            "phi1": phi1,
            "phi2": phi2,
            "phi3": phi3,
            "vx": vel[:, 0],
            "vy": vel[:, 1],
            "f_tail": f,
        }
    )
    return truth, tip
