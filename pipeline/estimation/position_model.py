"""The head-CM motion model of the position filter: state, transition, read-outs, frame.

Each world axis (x, y) has the same state of ``3 + 2 m`` elements (both axes form one
filterpy :class:`~filterpy.kalman.KalmanFilter`, ordered ``[x-block, y-block]``)::

    [p, v, a, c1, s1, c2, s2, ..., cm, sm]

* ``p, v, a`` -- the slow swimming motion, a constant-acceleration (CA) model driven
  by white jerk of spectral density ``q_jerk`` (m^2/s^5).
* ``(cj, sj)`` -- a phasor turning at ``j`` times the tail-beat phase: ``j = 1`` is the
  head's lateral sway, ``j = 2`` the surge ripple (thrust peaks twice per beat),
  ``j = 3, 4`` their overtones.  Each phasor's components receive white noise of
  density ``q_harmonic[j-1]`` (m^2/s): the sway's amplitude and phase drift as a random
  walk (a turn rotates the sway between the world axes).  The phasors turn at the
  tail-beat frequency of :mod:`pipeline.estimation.tail_beat` (:class:`Drive`; by its
  phase increments on request), and grow with the tail-beat envelope while the CPG
  starts from rest.  Their own phase comes from the head's sway: the tail's phase is
  only as good as the fin tips that pin it (docs/decisions/estimation-tail-phase.md).

Measurement ``z = p + sum_j cj + noise`` per axis.  The axes are those of the *filter
frame*, turned to the trial's mean body axis (:func:`heading_axis`): the tracker's
position error is anisotropic in the body frame, so the noise has its own std along
(``measurement_std_along``) and across (``measurement_std_lateral``) that axis
(docs/decisions/estimation-body-frame-noise.md).  The motion model is isotropic, so
turning the frame changes nothing else; the read-outs are turned back to the world
axes.  Velocity and acceleration are linear read-outs of the state::

    v_head = v - sum_j j omega sj,     a_head = a - sum_j (j omega)^2 cj

(``dc/dt = -omega s``, ``ds/dt = omega c``).  A symmetric gait moves the head along the
body at the even harmonics and across it at the odd ones only; the phasors off those
axes fit the tracker's error, locked to the tail phase, and are left out of the
read-outs (:func:`gait_axes`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from pipeline.estimation import _kernels
from pipeline.estimation.options import DEFAULTS, PriorOptions

#: Updates left out of the likelihood and of the NIS statistics (diffuse start).
N_BURN = 10

#: Outlier gate: a measurement whose 2-dof NIS has chi-square tail probability below
#: 1e-6 (NIS > 27.6) is not used (see :mod:`pipeline.estimation._kernels`).
GATE_PROBABILITY = 1e-6
GATE_NIS = float(stats.chi2.isf(GATE_PROBABILITY, 2))

#: After this many consecutive rejections the next measurement is accepted.
MAX_REJECT = 3


@dataclass(frozen=True)
class PositionNoise:
    """Maximum-likelihood noise parameters of the position filter.

    Attributes
    ----------
    measurement_std_along : float
        position measurement noise std along the filter frame's first axis (the
        trial's mean heading, :func:`heading_axis`), m.
    measurement_std_lateral : float
        position measurement noise std across it, m.
    q_jerk : float
        white-jerk spectral density of the CA part, m^2/s^5.
    q_harmonic : tuple of float
        noise densities of the phasors at f, 2f, ..., m^2/s (empty for plain CA).
    nll : float
        negative log-likelihood at the optimum (``log 2 pi`` terms included).
    n_terms : int
        number of scalar innovations in the likelihood.
    n_evals : int
        likelihood evaluations used by the optimiser.
    converged : bool
        optimiser success flag.
    at_bound : tuple of str
        parameters that ended on a search bound.
    rejected : ndarray of bool, shape (N,), optional
        measurements found to be outliers (:func:`find_outliers`); the fit and the
        filter treat them as missing.
    frame_angle : float
        world direction of the filter frame's first axis, rad (0: world axes).
    """

    measurement_std_along: float
    measurement_std_lateral: float
    q_jerk: float
    q_harmonic: tuple[float, ...] = ()
    nll: float = float("nan")
    n_terms: int = 0
    n_evals: int = 0
    converged: bool = True
    at_bound: tuple[str, ...] = ()
    rejected: np.ndarray | None = field(default=None, repr=False, compare=False)
    frame_angle: float = 0.0

    @property
    def r(self) -> np.ndarray:
        """Measurement variances of the two filter axes (along, lateral), m^2."""
        return np.array([self.measurement_std_along, self.measurement_std_lateral]) ** 2

    @property
    def measurement_std(self) -> float:
        """RMS of the two axes' measurement noise std, m (one number for summaries)."""
        return float(np.sqrt(np.mean(self.r)))

    @property
    def n_harm(self) -> int:
        """Number of harmonic oscillators in the model."""
        return len(self.q_harmonic)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary."""
        return {
            "measurement_std_m": self.measurement_std,
            "measurement_std_along_m": self.measurement_std_along,
            "measurement_std_lateral_m": self.measurement_std_lateral,
            "frame_angle_rad": self.frame_angle,
            "q_jerk_m2_s5": self.q_jerk,
            "q_harmonic_m2_s": list(self.q_harmonic),
            "nll": self.nll,
            "n_terms": self.n_terms,
            "n_evals": self.n_evals,
            "converged": self.converged,
            "at_bound": list(self.at_bound),
            "n_rejected": 0 if self.rejected is None else int(self.rejected.sum()),
        }


# --------------------------------------------------------------------------------------
# model matrices
# --------------------------------------------------------------------------------------
def axis_dim(n_harm: int) -> int:
    """Per-axis state dimension ``3 + 2 n_harm``."""
    return 3 + 2 * n_harm


def measurement_row(n_harm: int) -> np.ndarray:
    """Per-axis measurement row ``h = [1, 0, 0, 1, 0, 1, 0, ...]`` (z = p + sum c_j)."""
    h = np.zeros(axis_dim(n_harm))
    h[0] = 1.0
    h[3::2] = 1.0
    return h


@dataclass(frozen=True)
class Drive:
    """Tail-beat timing that drives the phasors, per frame.

    Attributes
    ----------
    omega : ndarray, shape (N,)
        angular tail-beat frequency ``2 pi f_tail``, rad/s (velocity read-out).
    omega_step : ndarray, shape (N,)
        phasor rotation rate of the step k-1 -> k, rad/s: the tail-phase increment
        ``(phase_k - phase_{k-1}) / dt_k`` when a phase is given (the estimation
        stage gives one with ``harmonics.lock_to_tail_phase`` only), else the mean of
        the two frames' ``omega``.
    scale : ndarray, shape (N,)
        phasor growth of the step k-1 -> k, ``g_k / g_{k-1}`` with ``g`` the tail-beat
        envelope (:func:`pipeline.estimation.tail_signal.envelope_gain`): the sway grows
        with the tail beat when the CPG starts from rest.
    growth : ndarray, shape (N,)
        ``d ln g / dt`` (1/s), for the velocity read-out ``dc/dt = growth c - omega s``.
    phase : ndarray, shape (N,)
        tail-beat phase, rad (integrated ``omega_step`` when not given).
    from_rest : bool
        the tail beat starts up (envelope gain below 1 at the first frame): the trial
        starts from rest, and so does the head (:func:`initial_state`).
    startup : ndarray of bool, shape (N,), optional
        the frames of that start-up, before the envelope first reaches 1 (the beat is
        not yet periodic: no symmetric-gait read-out there, see :func:`gait_axes`).
    """

    omega: np.ndarray
    omega_step: np.ndarray
    scale: np.ndarray
    growth: np.ndarray
    phase: np.ndarray
    from_rest: bool = False
    startup: np.ndarray | None = None

    @classmethod
    def none(cls, n: int) -> Drive:
        """No tail beat: plain CA model (all zero, scale 1)."""
        z = np.zeros(n)
        return cls(z, z.copy(), np.ones(n), z.copy(), z.copy())

    @classmethod
    def from_tail(
        cls,
        t: np.ndarray,
        f_tail: np.ndarray,
        phase: np.ndarray | None = None,
        gain: np.ndarray | None = None,
    ) -> Drive:
        """Build from the tail-beat estimate (frequency Hz, phase rad, envelope gain)."""
        t = np.asarray(t, dtype=float)
        n = len(t)
        w = 2 * np.pi * np.asarray(f_tail, dtype=float)
        dt = np.diff(t)
        w_step = w.copy()
        if phase is not None and n > 1 and np.isfinite(phase).all():
            phase = np.asarray(phase, dtype=float)
            w_step[1:] = np.diff(phase) / dt
        else:
            if n > 1:
                w_step[1:] = 0.5 * (w[1:] + w[:-1])
            phase = np.concatenate([[0.0], np.cumsum(w_step[1:] * dt)])
        scale = np.ones(n)
        growth = np.zeros(n)
        from_rest = False
        startup = np.zeros(n, bool)
        if gain is not None and n > 1 and np.isfinite(gain).all() and (gain > 0).all():
            g = np.asarray(gain, dtype=float)
            scale[1:] = g[1:] / g[:-1]
            growth = np.gradient(np.log(g), t)
            from_rest = bool(g[0] < 1.0)
            if from_rest:
                steady = np.flatnonzero(g >= 1.0)
                startup[: steady[0] if steady.size else n] = True
        return cls(w, w_step, scale, growth, phase, from_rest, startup)


def readout_rows(
    omega: float, n_harm: int, growth: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-axis read-out rows for position, velocity and acceleration.

    ``p_head = p + sum_j c_j``, ``v_head = v + sum_j (growth c_j - j omega s_j)``,
    ``a_head = a - sum_j (j omega)^2 c_j`` (the envelope's small contribution to the
    acceleration is neglected).
    """
    d = axis_dim(n_harm)
    jp, jv, ja = np.zeros(d), np.zeros(d), np.zeros(d)
    jp[0], jv[1], ja[2] = 1.0, 1.0, 1.0
    for h in range(n_harm):
        w = (h + 1) * omega
        i = 3 + 2 * h
        jp[i] = 1.0
        jv[i] = growth
        jv[i + 1] = -w
        ja[i] = -w * w
    return jp, jv, ja


def axis_transition(
    dt: float,
    omega: float,
    q_jerk: float,
    q_harmonic: tuple[float, ...] | np.ndarray,
    scale: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis ``(F, Q)`` for one step (see :func:`_kernels.position_transition`)."""
    qh = np.asarray(q_harmonic, dtype=float)
    d = axis_dim(len(qh))
    F = np.zeros((d, d))
    Q = np.zeros((d, d))
    _kernels.position_transition(
        F, Q, float(dt), float(omega), float(q_jerk), qh, len(qh), float(scale)
    )
    return F, Q


def initial_state(
    z: np.ndarray,
    ok: np.ndarray,
    n_harm: int,
    dt: np.ndarray | None = None,
    at_rest: bool = False,
    prior: PriorOptions = DEFAULTS.priors,
) -> tuple[np.ndarray, np.ndarray]:
    """Initial state at frame 0: ``p`` at the first measurement, all else zero.

    With a measurement at frame 0 and a steady tail beat the prior is diffuse
    (``prior``): the data decide.  A trial starts from rest (the CPG starts from rest,
    as the tail-beat envelope of :class:`Drive` also assumes): when the track begins
    with a gap of ``prior.rest_min_gap`` frames or more (nothing observes the first
    frames), or the tail beat is seen to start up (``at_rest``,
    :attr:`Drive.from_rest`), ``v`` and ``a`` start at 0 with the rest stds of
    ``prior`` and ``p`` is widened by how far the robot may have swum before it was
    first seen (docs/decisions/estimation-rest-prior.md).

    Parameters
    ----------
    z, ok
        measurements and their mask (at least one ``ok``).
    n_harm
        phasors in the model.
    dt : optional
        time steps (``dt[0]`` unused), for the reach before the first measurement.
    at_rest : bool
        the trial is known to start from rest (tail-beat start-up).
    prior : PriorOptions
        the prior stds and the rest rule.

    Returns
    -------
    x0 : ndarray, shape (d, 2)
        one column per axis.
    P0 : ndarray, shape (d, d)
        diagonal.
    """
    d = axis_dim(n_harm)
    x0 = np.zeros((d, 2))
    first = int(np.flatnonzero(ok)[0])
    x0[0] = z[first]
    std = [prior.p_std, prior.v_std, prior.a_std]
    if first >= prior.rest_min_gap or at_rest:
        t_first = float(np.sum(dt[1 : first + 1])) if dt is not None else 0.0
        std = [prior.p_std + prior.rest_reach_m_s * t_first, prior.rest_v_std,
               prior.rest_a_std]  # fmt: skip
    for h in range(n_harm):
        std += [prior.phasor_f_std if h == 0 else prior.phasor_std] * 2
    return x0, np.diag(np.square(std))


# --------------------------------------------------------------------------------------
# filter frame: the noise is anisotropic along / across the body
# --------------------------------------------------------------------------------------
def heading_axis(theta: np.ndarray | None, ok: np.ndarray) -> float:
    """Direction of the trial's mean body axis, rad: the filter frame's first axis.

    The axial mean ``angle(mean(exp(2 i theta))) / 2`` of the tracked headings at the
    measured frames (a heading and its reverse give the same axis; the tracker's
    occasional head/tail swap does not move it).  0 (world axes) without headings.

    The tracker's error is anisotropic in the body frame; with the noise uncorrelated
    between the axes of a frame aligned with the body the filter keeps one covariance
    per axis (docs/decisions/estimation-body-frame-noise.md).
    """
    if theta is None:
        return 0.0
    th = np.asarray(theta, dtype=float)
    use = np.asarray(ok, bool) & np.isfinite(th)
    if not use.any():
        return 0.0
    m = np.mean(np.exp(2j * th[use]))
    return float(0.5 * np.angle(m)) if abs(m) > 0 else 0.0


def to_frame(v: np.ndarray, angle: float) -> np.ndarray:
    """World (x, y) rows -> filter frame (along, lateral) rows, for ``angle`` rad."""
    c, s = np.cos(angle), np.sin(angle)
    v = np.asarray(v, dtype=float)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


def from_frame(v: np.ndarray, angle: float) -> np.ndarray:
    """Filter frame (along, lateral) rows -> world (x, y) rows."""
    return to_frame(v, -angle)


def gait_axes(n_harm: int, symmetric: bool) -> np.ndarray:
    """Which phasor of which filter axis is head motion: bool array (2 axes, ``n_harm``).

    A symmetric gait (the CPG's beat to the left mirrors the beat to the right) moves
    the head along the body at the even harmonics of the tail beat and across it at
    the odd ones: the body at phase ``psi + pi`` is the mirror image of the body at
    ``psi``.  The tracks do carry lines off those axes: the tracker's error, locked to
    the tail phase.  So both axes keep all phasors in the filter (the lines would
    otherwise distort the noise fit), but with ``symmetric`` the read-out of the along
    axis takes only the even phasors and that of the lateral axis only the odd ones: the
    others are measurement error (docs/decisions/estimation-symmetric-gait.md).  Without
    ``symmetric`` every phasor is motion.
    """
    j = np.arange(1, n_harm + 1)
    if not symmetric:
        return np.ones((2, n_harm), bool)
    return np.stack([j % 2 == 0, j % 2 == 1])


def slow_path_deviation(theta: np.ndarray | None, ok: np.ndarray, t: np.ndarray,
                        f_ref: float, angle: float) -> float:  # fmt: skip
    """Rms deviation (rad) of the heading's one-beat running mean from ``angle``.

    The yaw oscillation of the gait averages out; what remains is how far the path
    turns away from the filter frame (:data:`SYMMETRY_MAX_PATH_DEG`).  ``inf`` without
    headings.
    """
    from scipy.ndimage import uniform_filter1d

    if theta is None or not np.isfinite(f_ref) or f_ref <= 0:
        return float("inf")
    th = np.asarray(theta, dtype=float)
    use = np.asarray(ok, bool) & np.isfinite(th)
    if use.sum() < 2:
        return float("inf")
    dev = 0.5 * np.angle(np.exp(2j * (th - angle)))
    dev = np.interp(t, t[use], dev[use])
    n = max(1, int(round(1.0 / (f_ref * float(np.median(np.diff(t)))))))
    slow = uniform_filter1d(uniform_filter1d(dev, n, mode="nearest"), n, mode="nearest")
    return float(np.sqrt(np.mean(slow[use] ** 2)))


def starts_at_rest(t: np.ndarray, z: np.ndarray, ok: np.ndarray,
                   prior: PriorOptions = DEFAULTS.priors) -> bool:
    """Whether the trial starts with the robot at rest, from its head positions.

    True when the track begins unobserved (``prior.rest_min_gap`` frames: a trial starts
    from rest, the robot hidden at first) or when the head's least-squares speed over the
    first ``prior.rest_test_s`` of measurements is below ``prior.rest_max_speed`` (needs
    four measurements there).  A still head is evidence the tail envelope's first
    frames cannot give: when the CPG's first beats overshoot, the envelope is above
    its median from the start (docs/decisions/estimation-rest-prior.md).
    """
    t = np.asarray(t, dtype=float)
    ok = np.asarray(ok, bool) & np.isfinite(z).all(axis=1)
    if not ok.any():
        return False
    first = int(np.flatnonzero(ok)[0])
    if first >= prior.rest_min_gap:
        return True
    w = ok & (t <= t[first] + prior.rest_test_s + 1e-9)
    if w.sum() < 4:
        return False
    tt = t[w] - t[w].mean()
    speed = np.hypot(*(tt @ (z[w] - z[w].mean(axis=0)) / (tt @ tt)))
    return bool(speed < prior.rest_max_speed)
