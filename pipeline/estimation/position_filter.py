"""Kalman filter and RTS smoother for the head-link centre of mass (x0, y0).

Model
-----
Each world axis (x, y) has the same state of ``3 + 2 m`` elements (both axes form one
filterpy :class:`~filterpy.kalman.KalmanFilter`, ordered ``[x-block, y-block]``)::

    [p, v, a, c1, s1, c2, s2, ..., cm, sm]

* ``p, v, a`` -- the slow swimming motion, a constant-acceleration (CA) model driven
  by white jerk of spectral density ``q_jerk`` (m^2/s^5).
* ``(cj, sj)`` -- a phasor turning at ``j`` times the tail-beat phase: ``j = 1`` is the
  head's lateral sway, ``j = 2`` the surge ripple (thrust peaks twice per beat),
  ``j = 3, 4`` their overtones.  Each phasor's components receive white noise of
  density ``q_harmonic[j-1]`` (m^2/s): the sway's amplitude and phase drift as a random
  walk (a turn rotates the sway between the world axes).  The phasors turn by the tail
  phase increments of :mod:`pipeline.estimation.tail_beat` (:class:`Drive`): the head
  motion is phase-locked to the tail, whose phase is known far better (fin amplitude
  ~0.1 m against ~6 mm of head sway), and grow with the tail-beat envelope while the
  CPG starts from rest.

Measurement ``z = p + sum_j cj + noise`` per axis.  The axes are those of the *filter
frame*, turned to the trial's mean body axis (:func:`heading_axis`): the tracker's
position error is anisotropic in the body frame (virtual tank, 48 trials, against
truth: 0.5-1.6 mm std along the body, 0.1-0.7 mm across it), so the noise has its own
std along (``measurement_std_along``) and across (``measurement_std_lateral``) that
axis.  The motion model is isotropic, so turning the frame changes nothing else; the
read-outs are turned back to the world axes.  (Measured on those trials: one std for
both world axes -> vx RMSE 0.0075 m/s, per body axis 0.0068 m/s, vy unchanged 0.0043.)
Velocity and acceleration are linear read-outs of the state::

    v_head = v - sum_j j omega sj,     a_head = a - sum_j (j omega)^2 cj

(``dc/dt = -omega s``, ``ds/dt = omega c``) with variances ``J P J^T`` from the smoothed
covariance ``P``.  A symmetric gait moves the head along the body at the even harmonics
and across it at the odd ones only; the phasors off those axes fit the tracker's error,
locked to the tail phase, and are left out of the read-outs (:func:`gait_axes`; when
the path keeps to the filter frame, and not during a start-up from rest).  Measured on
the virtual tank's 48 trials: vx RMSE 0.0058 -> 0.0043 m/s, vy 0.0032 -> 0.0031.

Why not the plain CA model
--------------------------
The head sways at 1.3-2.5 Hz with a lateral speed of +-0.05-0.1 m/s.  A CA model sees
that sway as jerk; a linear smoother that passes f without loss lets measurement noise
of density ``N = sigma^2 dt`` into the velocity as ``var(v) ~ N wc^3 / (3 pi)``: with
sigma = 1 mm, 30 fps and a cut-off just above 2 Hz (wc = 16 rad/s) that alone is
0.004 m/s, and the maximum-likelihood CA smoother (response ``1 / (1 + (w/wc)^6)``)
also attenuates the sway.  Measured on the synthetic trial of
``tests/test_estimation.py`` (1 mm, 30 fps, 2 Hz sway of 0.08 m/s): plain CA reaches a
vx/vy RMSE of 0.008/0.007 m/s, above the 0.005 m/s goal; CA + phasors at f, 2f
0.0015/0.0022 m/s.  The phasors give the smoother a narrow pass band at each harmonic
(the sway is a line in the spectrum, not broadband jerk).

How many harmonics
------------------
f and 2f always; 3f when the innovations call for it (:func:`select_harmonics`: fitted
with f, 2f, 3f, then a 1 % test of the 3f line in the innovations of the model without
it, referred to the innovations' own level at side bands of 3f so that coloured
tracking noise cannot pass for a line): on the Lagrangian model's own simulations the
sway carries a 3f component of ~0.005 m/s, which is worth modelling at 0.5-1 mm noise
but not at 2 mm and 25 fps, where its estimate costs more than it gains.  4f only on
request (``n_harm=4``; see :data:`AUTO_MAX_HARMONICS`): the 4f lines the tracks show
are the tracker's own error, locked to the tail phase.

Noise parameters
----------------
``measurement_std_along``, ``measurement_std_lateral``, ``q_jerk`` and ``q_harmonic``
are maximum-likelihood estimates from the innovations of the trial itself
(:func:`fit_position_noise`): minimise ``sum log|S_k| + nu_k^T S_k^{-1} nu_k`` over the
log-parameters with :func:`scipy.optimize.minimize` (L-BFGS-B), evaluating the
likelihood with a compiled replica of the filterpy filter
(:mod:`pipeline.estimation._kernels`, in the phasors' co-rotating coordinates; the two
likelihoods agree to 1e-12, tested).  Measurements whose NIS exceeds the chi-square
1e-6 quantile are outliers (:func:`find_outliers`) and are treated as missing.  Nothing
is tuned per video.

Consistency
-----------
The normalised innovation squared ``NIS_k = nu_k^T S_k^{-1} nu_k`` (2 dof) of the
filterpy run is checked with :func:`nis_consistency`: ``n * mean(NIS)`` is chi-square
with ``2n`` dof for a consistent filter; :func:`whiteness` adds a Ljung-Box test of the
normalised innovations (a model that misses a harmonic leaves them coloured).

The read-outs' stds allow for the tracker's coloured error, which a white-noise model's
covariance misses: the smoothed covariance is scaled per filter axis by the level of
the normalised innovations in the harmonic bands the read-outs pass
(:func:`band_noise_levels`, :func:`calibrated_covariance`; never below the model's own),
and, with the symmetric-gait read-out, they add the tracker's phase-locked error in
the phasors read out as motion and the on-axis lines the model has no phasor for, both
measured as significant lines of the read-out residual (:func:`line_powers`,
:func:`line_readout_variance`), and the tracker's error that those phasors absorb as
motion, measured where the gait has none (:func:`offaxis_error_spectrum`,
:func:`absorbed_error_variance`).  The filter, its innovations and the NIS are
unchanged.  Measured on the virtual tank's 48 trials (error / std rms, vx / vy):
2.17 / 1.88 -> 1.75 / 1.81 (band levels) -> 1.63 / 1.66 (lines) -> 1.37 / 1.58
(absorbed error); on AR(1) noise of rho 0.8 (:mod:`tests.test_estimation_noise`)
1.46 / 2.52 -> 0.85 / 1.33.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy import stats

from pipeline.estimation import _kernels
from pipeline.estimation.ml_noise import NOISE_BOUNDS, log_bounds, maximise_likelihood

#: Updates left out of the likelihood and of the NIS statistics (diffuse start).
N_BURN = 10

#: Outlier gate: a measurement whose 2-dof NIS has chi-square tail probability below
#: 1e-6 (NIS > 27.6) is not used (see :mod:`pipeline.estimation._kernels`).
GATE_PROBABILITY = 1e-6
GATE_NIS = float(stats.chi2.isf(GATE_PROBABILITY, 2))
#: After this many consecutive rejections the next measurement is accepted.
MAX_REJECT = 3

#: A harmonic jf is added to the model when the Wald statistic (4 dof) of its
#: component in the innovations is significant at 1 % (13.3; see :func:`select_harmonics`).
HARMONIC_WALD_THRESHOLD = float(stats.chi2.isf(0.01, 4))
#: Side bands of the coloured-noise reference of that test, as fractions of the
#: median tail-beat frequency on either side of ``jf`` (below f/2: no other harmonic
#: inside; 0.1 f spacing: at least a spectral resolution cell apart for the 1.3-2.5 Hz
#: robot over the >= 8 s of a trial).
HARMONIC_SIDEBANDS = (0.1, 0.2, 0.3, 0.4)
#: Threshold of the side-band referred statistic: ``4 F(4, 8 len(HARMONIC_SIDEBANDS))``
#: at 1 % (15.9).
HARMONIC_F_THRESHOLD = float(4 * stats.f.isf(0.01, 4, 8 * len(HARMONIC_SIDEBANDS)))
#: Harmonics the automatic selection starts from (and drops top down, see
#: :func:`select_harmonics`).  Not 4: on the virtual tank's 48 trials the 4f lines of
#: the innovations (statistic up to 47) are the tracker's silhouette error, locked to
#: the tail phase (0.05-0.24 mm along the body at 4f against ~0.02 mm of true head
#: surge), which a position-only filter cannot tell from motion; a 4f phasor raised
#: the vx RMSE in 35 of the 48 trials (all: 0.0066 -> 0.0072 m/s).
AUTO_MAX_HARMONICS = 3

#: Largest rms deviation (deg) of the trial's slow heading (one-beat running mean)
#: from its mean axis for the symmetric-gait read-out (:func:`gait_axes`): the sway
#: then leaks at most sin(3 deg) = 5 % of itself into the along axis (virtual tank:
#: 0.2-1.3 deg on all 48 trials).
SYMMETRY_MAX_PATH_DEG = 3.0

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
#: read as a tracker error of 0.1 mm at 1 mm noise (seen on a synthetic trial at 1 %
#: per line).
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

#: Prior standard deviations of the state, per axis: p (m), v (m/s), a (m/s^2),
#: phasor at f (m), phasor at 2f (m).  Weak compared with a second of data.
PRIOR_STD = {"p": 0.02, "v": 1.0, "a": 3.0, "h1": 0.02, "h2": 0.005}

#: Prior of a trial that starts from rest (see :func:`initial_state`): v (m/s) and
#: a (m/s^2) at rest, and the speed (m/s) bounding how far the robot got unseen.  At
#: rest in still water the head does not move (v: a 2 mm/s drift at most); the thrust
#: builds within the first frame (a).  Measured on the virtual tank's 48 trials, v std
#: 0.02 -> 0.002 m/s: vx RMSE 0.0061 -> 0.0058 m/s (a std 0.3 or 0.05: the same).
REST_STD = {"v": 0.002, "a": 0.3, "reach_m_s": 0.3}
#: Leading frames without a measurement from which the rest prior applies.
REST_MIN_GAP = 3
#: A head seen from the first frames starts at rest when its least-squares speed over
#: the first REST_TEST_S of measurements is below REST_MAX_SPEED (m/s): the robot swims
#: at 0.1-0.3 m/s, a still head's fitted speed is the tracking noise (~0.01 m/s at
#: 1 mm and 30 fps).  Virtual tank, 47 trials seen from frame 0: 0.002-0.037 m/s.
REST_TEST_S = 0.2
REST_MAX_SPEED = 0.05

#: Start value of the phasor noise densities, m^2/s.
Q_HARMONIC_START = 1e-10

#: The position filter's bounds.
BOUNDS = NOISE_BOUNDS["position"]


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
        ``(phase_k - phase_{k-1}) / dt_k`` when the phase is known (the sway is
        phase-locked to the tail, so an error of the frequency estimate cannot make the
        phasors, above all the 3f one, drift against the data over a trial), else the
        mean of the two frames' ``omega``.
    scale : ndarray, shape (N,)
        phasor growth of the step k-1 -> k, ``g_k / g_{k-1}`` with ``g`` the tail-beat
        envelope (:func:`pipeline.estimation.tail_beat.envelope_gain`): the sway grows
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


def initial_state(z: np.ndarray, ok: np.ndarray, n_harm: int,
                  dt: np.ndarray | None = None,
                  at_rest: bool = False) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Initial state at frame 0: ``p`` at the first measurement, all else zero.

    With a measurement at frame 0 and a steady tail beat the prior is diffuse
    (:data:`PRIOR_STD`): the data decide.  When the track begins with a gap (the robot
    starts hidden, e.g. under a glare hotspot) nothing observes the first frames, and
    a diffuse prior lets the smoother extrapolate the first measured acceleration
    backwards (on the virtual tank: -0.2 m/s at frame 0 for a robot at rest).  A trial
    starts from rest (the CPG starts from rest, as the tail-beat envelope of
    :class:`Drive` also assumes), so then ``v`` and ``a`` start at 0 with
    :data:`REST_STD`, and ``p`` is widened by how far the robot may have swum before
    it was first seen.  The same rest prior applies when the tail beat is seen to
    start up (``at_rest``, :attr:`Drive.from_rest`): the first frames' velocity is
    poorly observed at the edge of the record, where the diffuse prior left
    -0.04 m/s (7 std) at frame 0 of a robot at rest on the virtual tank.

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
    std = [PRIOR_STD["p"], PRIOR_STD["v"], PRIOR_STD["a"]]
    if first >= REST_MIN_GAP or at_rest:
        t_first = float(np.sum(dt[1 : first + 1])) if dt is not None else 0.0
        std = [PRIOR_STD["p"] + REST_STD["reach_m_s"] * t_first, REST_STD["v"],
               REST_STD["a"]]  # fmt: skip
    for h in range(n_harm):
        std += [PRIOR_STD["h1"] if h == 0 else PRIOR_STD["h2"]] * 2
    return x0, np.diag(np.square(std))


# --------------------------------------------------------------------------------------
# filter frame: the noise is anisotropic along / across the body
# --------------------------------------------------------------------------------------
def heading_axis(theta: np.ndarray | None, ok: np.ndarray) -> float:
    """Direction of the trial's mean body axis, rad: the filter frame's first axis.

    The axial mean ``angle(mean(exp(2 i theta))) / 2`` of the tracked headings at the
    measured frames (a heading and its reverse give the same axis; the tracker's
    occasional head/tail swap does not move it).  0 (world axes) without headings.

    The tracker's error is anisotropic in the body frame (virtual tank, 48 trials, vs
    truth: along the body 0.5-1.6 mm std, across it 0.1-0.7 mm); with the noise
    uncorrelated between the axes of a frame aligned with the body the filter keeps one
    covariance per axis (twice the cost of the isotropic filter, against four for a
    per-frame ``Rot(theta_k) diag Rot(theta_k)^T``).  The robot's heading stays within
    +-10 deg of its mean on these trials, where the two models differ little (a turn of
    ``delta`` leaks ``sin^2(delta)`` of the along-axis variance into the lateral one: 3 %
    at 10 deg).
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
    ``psi``.  Measured on the virtual tank's truth, in the frame of the mean heading:
    along 0.024-0.037 m/s at 2f, <= 0.0007 at f and 3f; across 0.07-0.12 m/s at f,
    0.005-0.012 at 3f, <= 0.0014 at 2f and 4f.  The tracks do carry lines there: the
    tracker's error, locked to the tail phase (along the body at f 0.03-0.38 mm, i.e.
    0.4-5 mm/s of velocity).  So both axes keep all phasors in the filter (dropping
    them left those lines to distort the noise fit: along-axis noise at its bound, a
    2f phasor 700x noisier), but with ``symmetric`` the read-out of the along axis
    takes only the even phasors and that of the lateral axis only the odd ones: the
    others are measurement error.  Without ``symmetric`` every phasor is motion.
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


def starts_at_rest(t: np.ndarray, z: np.ndarray, ok: np.ndarray) -> bool:
    """Whether the trial starts with the robot at rest, from its head positions.

    True when the track begins unobserved (:data:`REST_MIN_GAP`: a trial starts from
    rest, the robot hidden at first) or when the head's least-squares speed over the
    first :data:`REST_TEST_S` of measurements is below :data:`REST_MAX_SPEED` (needs
    four measurements there).  A still head is evidence the tail envelope's first
    frames cannot give: when the CPG's first beats overshoot, the envelope is above
    its median from the start (virtual tank: 1.18 at frame 0 of a robot at rest).
    """
    t = np.asarray(t, dtype=float)
    ok = np.asarray(ok, bool) & np.isfinite(z).all(axis=1)
    if not ok.any():
        return False
    first = int(np.flatnonzero(ok)[0])
    if first >= REST_MIN_GAP:
        return True
    w = ok & (t <= t[first] + REST_TEST_S + 1e-9)
    if w.sum() < 4:
        return False
    tt = t[w] - t[w].mean()
    speed = np.hypot(*(tt @ (z[w] - z[w].mean(axis=0)) / (tt @ tt)))
    return bool(speed < REST_MAX_SPEED)


# --------------------------------------------------------------------------------------
# maximum-likelihood noise fit
# --------------------------------------------------------------------------------------
def _robust_noise_var(z: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Start value for the measurement variance from third differences.

    For a smooth signal sampled fast, ``d3 = z_k - 3 z_{k-1} + 3 z_{k-2} - z_{k-3}``
    is dominated by white noise of variance ``20 sigma^2``; the MAD makes it robust.
    One value per axis of ``z``.
    """
    out = np.full(2, 1e-6)
    for a in range(2):
        zz = np.where(ok, z[:, a], np.nan)
        d = zz[3:] - 3 * zz[2:-1] + 3 * zz[1:-2] - zz[:-3]
        d = d[np.isfinite(d)]
        if d.size >= 5:
            mad = np.median(np.abs(d - np.median(d))) * 1.4826
            out[a] = mad**2 / 20.0
    return np.clip(out, BOUNDS["r"][0] * 4, BOUNDS["r"][1] / 4)


def position_nll(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive,
    r: float | np.ndarray,
    q_jerk: float,
    q_harmonic: tuple[float, ...] | np.ndarray,
    *,
    n_burn: int = N_BURN,
    gate: float = GATE_NIS,
    innovations: np.ndarray | None = None,
    rejected: np.ndarray | None = None,
) -> tuple[float, int, int]:
    """Negative log-likelihood of the innovations (``log 2 pi`` terms included).

    Parameters
    ----------
    z : ndarray, shape (N, 2)
        measurements in the filter frame (:func:`to_frame`; NaN allowed where ``~ok``).
    ok : ndarray of bool, shape (N,)
    dt : ndarray, shape (N,)
        ``t[k] - t[k-1]``.
    drive : Drive
        phasor timing.
    r, q_jerk, q_harmonic
        noise parameters (see :class:`PositionNoise`); ``r``: the measurement variance
        of each filter axis (a scalar: both).
    n_burn : int
        initial updates left out.
    gate : float
        outlier gate on the 2-dof NIS (``np.inf``: none).
    innovations : ndarray, shape (N, 2), optional
        filled with the normalised innovations ``nu / sqrt(S)`` of the updates after
        the burn-in (other rows are left as they are: pass NaN).
    rejected : ndarray of bool, shape (N,), optional
        set True at the measurements the gate rejects.

    Returns
    -------
    nll : float
    n_terms : int
    n_rejected : int
    """
    qh = np.asarray(q_harmonic, dtype=float)
    x0, P0 = initial_state(z, ok, len(qh), dt, drive.from_rest)
    zz = np.where(ok[:, None], z, 0.0)
    innov = np.empty((0, 2)) if innovations is None else innovations
    rej = np.empty(0, bool) if rejected is None else rejected
    rr = np.broadcast_to(np.asarray(r, dtype=float), (2,)).copy()
    nll, n_terms, n_rej = _kernels.position_nll(
        zz, ok, dt, drive.omega_step, drive.scale, rr, float(q_jerk), qh, len(qh),
        x0, P0, n_burn, float(gate), MAX_REJECT, innov, rej,
    )
    return nll + n_terms * np.log(2 * np.pi), int(n_terms), int(n_rej)


def find_outliers(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive,
    r: float | np.ndarray,
    q_jerk: float,
    q_harmonic: tuple[float, ...] | np.ndarray,
    *,
    n_burn: int = N_BURN,
) -> np.ndarray:
    """Measurements the gate rejects (2-dof NIS > :data:`GATE_NIS`, re-acquiring after
    :data:`MAX_REJECT` in a row), as a boolean mask (``z`` in the filter frame)."""
    rej = np.zeros(len(z), bool)
    position_nll(z, ok, dt, drive, r, q_jerk, q_harmonic, n_burn=n_burn, rejected=rej)
    return rej


def fit_position_noise(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive | None = None,
    *,
    n_harm: int = 2,
    n_burn: int = N_BURN,
    start: PositionNoise | None = None,
    frame_angle: float = 0.0,
) -> PositionNoise:
    """Maximum-likelihood measurement and process noise of the position filter.

    Minimises the innovation negative log-likelihood over
    ``theta = log(r_along, r_lateral, q_jerk, q_harmonic...)`` with L-BFGS-B
    (finite-difference gradient; a few dozen evaluations of the compiled filter,
    ~0.5 ms each for 600 frames).

    Parameters
    ----------
    z : ndarray, shape (N, 2)
        measured head-CM positions, m.
    ok : ndarray of bool, shape (N,)
        frames with a measurement.
    dt : ndarray, shape (N,)
        time steps (``dt[0]`` unused).
    drive : Drive, optional
        tail-beat timing of the phasors; ``None`` -> plain CA model.
    n_harm : int
        number of phasors (at f, 2f, ...) when ``drive`` is given.
    n_burn : int
        initial updates left out of the likelihood.
    start : PositionNoise, optional
        warm start (e.g. the fit with one harmonic fewer).
    frame_angle : float
        world direction of the filter frame's first axis, rad (:func:`heading_axis`);
        the measurement noise is fitted per axis of that frame.

    Returns
    -------
    PositionNoise
    """
    if drive is None:
        n_harm = 0
        drive = Drive.none(len(z))
    # start values: robust noise variance; slow CA part 1e-2 m^2/s^5 (acceleration
    # changing by ~0.1 m/s^2 per second); phasors 1e-10 m^2/s (a steady gait: the sway
    # amplitude drifts by ~10 um/sqrt(s)); plain CA must absorb the sway as jerk, so it
    # starts much higher.  (Start values matter: the likelihood is flat over decades
    # of a phasor's q, and a start far above its optimum can stop the search early.)
    z = to_frame(z, frame_angle)
    q0 = [1e-2] if n_harm else [100.0]
    q0 += [Q_HARMONIC_START] * n_harm
    theta0 = np.log([*_robust_noise_var(z, ok), *q0])
    if start is not None and n_harm >= start.n_harm and (n_harm > 0) == (start.n_harm > 0):
        known = [*start.r, start.q_jerk, *start.q_harmonic]
        theta0[: len(known)] = np.log(known)
    names = ["r_along", "r_lateral", "q_jerk"] + [f"q_harmonic{j + 1}" for j in range(n_harm)]
    bounds = [BOUNDS["r"], BOUNDS["r"], BOUNDS["q_jerk"]] + [BOUNDS["q_harmonic"]] * n_harm
    lbounds = log_bounds(bounds)
    theta0 = np.clip(theta0, [b[0] for b in lbounds], [b[1] for b in lbounds])
    x0, P0 = initial_state(z, ok, n_harm, dt, drive.from_rest)
    no_innov = np.empty((0, 2))
    no_rej = np.empty(0, bool)

    def objective(use: np.ndarray) -> Callable[[np.ndarray], float]:
        zz = np.where(use[:, None], z, 0.0)

        def nll(theta: np.ndarray) -> float:
            p = np.exp(theta)
            val, _, _ = _kernels.position_nll(
                zz, use, dt, drive.omega_step, drive.scale, p[:2].copy(), p[2],
                p[3:].copy(), n_harm, x0, P0, n_burn, np.inf, MAX_REJECT, no_innov,
                no_rej,
            )
            # scale to O(1) per innovation: better conditioned finite differences
            return val / max(len(z), 1)

        return nll

    def outliers(theta: np.ndarray) -> np.ndarray:
        p = np.exp(theta)
        return find_outliers(z, ok, dt, drive, p[:2], p[2], p[3:], n_burn=n_burn)

    fit = maximise_likelihood(objective, outliers, theta0, ok, lbounds)
    res, rejected = fit.result, fit.rejected
    use = ok & ~rejected
    p = np.exp(res.x)
    at_bound = tuple(
        name
        for name, v, (lo, hi) in zip(names, res.x, lbounds, strict=True)
        if v <= lo + 1e-3 or v >= hi - 1e-3
    )
    val, n_terms, _ = position_nll(z, use, dt, drive, p[:2], p[2], p[3:], n_burn=n_burn,
                                   gate=np.inf)
    return PositionNoise(
        measurement_std_along=float(np.sqrt(p[0])),
        measurement_std_lateral=float(np.sqrt(p[1])),
        q_jerk=float(p[2]),
        q_harmonic=tuple(float(v) for v in p[3:]),
        nll=float(val),
        n_terms=n_terms,
        n_evals=fit.n_evals,
        converged=bool(res.success),
        at_bound=at_bound,
        rejected=rejected,
        frame_angle=float(frame_angle),
    )


def _line_statistic(e: np.ndarray, ang: np.ndarray) -> float:
    """``sum_axes e^T X (X^T X)^{-1} X^T e`` with ``X = [cos ang, sin ang]``."""
    X = np.column_stack([np.cos(ang), np.sin(ang)])
    b, *_ = np.linalg.lstsq(X, e, rcond=None)  # (2, 2): component x axis
    return float(np.sum((X @ b) * e))


def harmonic_wald(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive,
    noise: PositionNoise,
    harmonic: int,
    *,
    t: np.ndarray | None = None,
) -> float:
    """Wald statistic of a harmonic ``j`` missing from the model, from its innovations.

    Under a model that explains the data the normalised innovations ``e_k`` are white
    with unit variance, so the least-squares fit ``e = X b`` with
    ``X = [cos(j phase_k), sin(j phase_k)]`` (per axis) gives
    ``W = sum_axes e^T X (X^T X)^{-1} X^T e ~ chi2(4)``; a sway component at ``j f`` that
    the model lacks raises ``W`` by its signal-to-noise ratio.

    With ``t`` (frame times) the statistic is referred to the innovations' own level
    around ``jf`` instead of the white-noise value: ``W`` is divided by the mean of the
    same statistic at the side bands ``j phase_k +- 2 pi delta_i t_k``
    (:data:`HARMONIC_SIDEBANDS`, fractions of the median tail-beat frequency) and
    multiplied by its white-noise mean, 4.  Coloured innovations (the tracker's error
    is correlated over 1-4 frames along the body) then cannot pass for a line; under
    white innovations the ratio is ``4 F(4, 4 K)`` (K side bands), see
    :data:`HARMONIC_F_THRESHOLD`.
    """
    innov = np.full((len(z), 2), np.nan)
    use = ok if noise.rejected is None else ok & ~noise.rejected
    position_nll(to_frame(z, noise.frame_angle), use, dt, drive, noise.r, noise.q_jerk,
                 noise.q_harmonic, gate=np.inf, innovations=innov)
    use = np.isfinite(innov).all(axis=1)
    if use.sum() < 10:
        return 0.0
    f_med = float(np.median(drive.omega)) / (2 * np.pi)
    return line_statistic(innov[use], harmonic * drive.phase[use],
                          None if t is None else np.asarray(t, dtype=float)[use], f_med)


def line_statistic(e: np.ndarray, ang: np.ndarray, t: np.ndarray | None = None,
                   f_ref: float = 1.0) -> float:  # fmt: skip
    """Statistic of a line at phase ``ang`` in normalised innovations ``e`` (n, 2).

    ``t is None``: the white-noise Wald statistic (chi2(4) without a line).  Else
    referred to the side bands ``ang +- 2 pi delta f_ref t`` (``delta`` in
    :data:`HARMONIC_SIDEBANDS`): ``4 W / mean(W_side)``, ``4 F(4, 8 K)`` without a line
    whatever the innovations' level near the line (see :func:`harmonic_wald`).
    """
    w = _line_statistic(e, ang)
    if t is None:
        return w
    side = [_line_statistic(e, ang + sign * 2 * np.pi * frac * f_ref * t)
            for frac in HARMONIC_SIDEBANDS for sign in (-1.0, 1.0)]
    return 4.0 * w / max(float(np.mean(side)), 1e-12)


def restrict_harmonics(noise: PositionNoise, n_harm: int) -> PositionNoise:
    """The same noise with only the phasors at f .. ``n_harm`` f (no refit)."""
    return replace(noise, q_harmonic=noise.q_harmonic[:n_harm])


def select_harmonics(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive,
    *,
    n_min: int = 2,
    n_max: int = AUTO_MAX_HARMONICS,
    frame_angle: float = 0.0,
    t: np.ndarray | None = None,
) -> tuple[PositionNoise, list[dict[str, Any]]]:
    """Fit with ``n_max`` harmonics, then drop ``jf`` (top down) where the data do not
    call for it.

    The criterion is the velocity error, not the position likelihood: a phasor at
    ``jf`` is estimated with per-component std ``~ sigma sqrt(2/N)``, which costs
    ``(j omega)^2`` times that variance in the velocity, while leaving out a sway of
    amplitude ``A`` costs ``(j omega A)^2 / 2``.  Including it pays on average when its
    noncentrality ``lambda = A^2 N / (2 sigma^2)`` per component exceeds ~1, i.e. (with
    ``E[W] = lambda + dof``) when the Wald statistic of :func:`harmonic_wald` exceeds
    ``2 dof = 8`` (Akaike).  A spurious phasor is expensive, though (on a synthetic
    trial without any 3f motion, a chance W = 10.5 raised the vy RMSE from 0.002 to
    0.007 m/s), so the threshold is the 1 % significance level.  (The likelihood
    itself, with its diffuse-prior Occam factor, behaves like BIC and rejects weak
    harmonics that still improve the velocity: with sigma = 1 mm the 3f sway of a
    2.2 Hz beat, 0.14 mm, is such a case.)

    The test of ``jf`` runs on the innovations of the fitted model without its ``jf``
    phasor (:func:`restrict_harmonics`, same noise otherwise): one filter run instead
    of a fit per candidate, and a refit only when a phasor is dropped.  (Fitting the
    smaller model first and adding upwards cost ~340 likelihood evaluations per trial
    for the f, 2f model alone, which without its 3f phasor wanders over a poor fit.)

    Returns
    -------
    noise : PositionNoise
        the selected model's maximum-likelihood noise.
    tests : list of dict
        ``harmonic, wald, threshold, added`` for each harmonic tested (``added``: kept
        in the model).
    """
    noise = fit_position_noise(z, ok, dt, drive, n_harm=n_max, frame_angle=frame_angle)
    tests: list[dict[str, Any]] = []
    threshold = HARMONIC_WALD_THRESHOLD if t is None else HARMONIC_F_THRESHOLD
    while noise.n_harm > n_min:
        j = noise.n_harm
        w = harmonic_wald(z, ok, dt, drive, restrict_harmonics(noise, j - 1), j, t=t)
        keep = w > threshold
        tests.append({"harmonic": j, "wald": w, "threshold": threshold,
                      "added": bool(keep)})
        if keep:
            break
        noise = fit_position_noise(z, ok, dt, drive, n_harm=j - 1,
                                   start=restrict_harmonics(noise, j - 1),
                                   frame_angle=frame_angle)
    return noise, tests


# --------------------------------------------------------------------------------------
# filterpy filter + RTS smoother
# --------------------------------------------------------------------------------------
def nis_consistency(nis: np.ndarray, dof: int, *, alpha: float = 0.05) -> dict[str, Any]:
    """Chi-square consistency test of the normalised innovation squared.

    For a consistent filter the NIS values are independent chi-square(``dof``) so that
    ``n * mean(NIS) ~ chi2(n * dof)``; the two-sided ``1 - alpha`` acceptance region of
    the mean is ``[chi2.ppf(alpha/2, n dof) / n, chi2.ppf(1 - alpha/2, n dof) / n]``.
    Also reported: the fraction of single NIS values outside their own two-sided
    ``1 - alpha`` region (``~alpha`` when consistent).

    Parameters
    ----------
    nis : ndarray
        NIS values (NaN entries are ignored).
    dof : int
        measurement dimension.
    alpha : float
        test level.

    Returns
    -------
    dict
        ``mean, n, dof, bounds, consistent, fraction_outside, alpha``.
    """
    v = np.asarray(nis, dtype=float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"mean": None, "n": 0, "dof": dof, "bounds": [None, None], "consistent": False,
                "fraction_outside": None, "alpha": alpha}
    lo = stats.chi2.ppf(alpha / 2, n * dof) / n
    hi = stats.chi2.ppf(1 - alpha / 2, n * dof) / n
    one_lo, one_hi = stats.chi2.ppf([alpha / 2, 1 - alpha / 2], dof)
    mean = float(v.mean())
    return {
        "mean": mean,
        "n": n,
        "dof": dof,
        "bounds": [float(lo), float(hi)],
        "consistent": bool(lo <= mean <= hi),
        "fraction_outside": float(np.mean((v < one_lo) | (v > one_hi))),
        "alpha": alpha,
    }


def whiteness(nu: np.ndarray, *, max_lag: int = 5) -> dict[str, Any]:
    """Autocorrelation of normalised innovations (Ljung-Box test).

    Parameters
    ----------
    nu : ndarray, shape (N,)
        normalised scalar innovations ``nu / sqrt(S)`` (NaN = missing, dropped).
    max_lag : int
        largest lag.

    Returns
    -------
    dict
        ``acf`` (lags 1..max_lag), Ljung-Box ``q`` and ``p_value``.
    """
    x = np.asarray(nu, dtype=float)
    x = x[np.isfinite(x)]
    n = x.size
    if n <= max_lag + 2:
        return {"acf": [], "q": None, "p_value": None}
    x = x - x.mean()
    c0 = float(x @ x)
    acf = np.array([float(x[k:] @ x[:-k]) / c0 for k in range(1, max_lag + 1)])
    q = n * (n + 2) * float(np.sum(acf**2 / (n - np.arange(1, max_lag + 1))))
    return {"acf": acf.tolist(), "q": q, "p_value": float(stats.chi2.sf(q, max_lag))}


def band_noise_levels(nu_norm: np.ndarray, phase: np.ndarray, t: np.ndarray,
                      f_ref: float, n_harm: int) -> np.ndarray:
    """Level of the normalised innovations in the bands the read-outs pass, per axis.

    A white-noise model's smoothed covariance is right when the innovations are white
    with unit variance.  The tracker's error is coloured, and the velocity read-out
    passes it in narrow bands only: the slow CA part near 0 Hz and each phasor near
    ``j f``.  The level in such a band is the mean of the white-noise line statistic
    (2 dof per axis, :func:`_line_statistic`) at the side bands of the band's centre
    (:data:`HARMONIC_SIDEBANDS`, fractions of ``f_ref``; for the slow band the
    frequencies ``delta f_ref`` themselves), divided by its white-noise mean 2: 1 for
    white innovations, ``S(f) / S_white`` for coloured ones.  The side bands, not the
    centre, because the phasor at ``j f`` whitens the innovations at its own line.
    (Virtual tank, 24 of the 48 trials: along the body 1.4 near 0 Hz and 1.8-1.9 at
    f, 2f; across it 0.1 near 0 Hz and 0.7-1.1 at f, 2f, 3f.)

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
        side = [_line_statistic(e[:, a : a + 1],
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


def absorbed_error_variance(J: np.ndarray, P: np.ndarray, levels: np.ndarray,
                            off_level: np.ndarray, off_power: np.ndarray,
                            motion: np.ndarray, omega: np.ndarray,
                            periodic: np.ndarray) -> np.ndarray:  # fmt: skip
    """Variance (N, 3) of the tracker's error that the phasors on the gait's axes
    absorb as motion, for one filter axis.

    The read-out error of a phasor on the gait's axes is the tracker's error in the
    phasor's pass band (virtual tank, against truth: the read-out's error at 2f along
    the body and at f, 3f across it correlates 0.5-1.0 with the tracker's error there,
    in one-second windows).  The innovations cannot show it (the phasor absorbs it),
    but :func:`offaxis_error_spectrum` measures the same error next door, off the
    gait's axes; its level at an on-axis harmonic is taken as the geometric mean of
    the off-axis neighbours' (:func:`neighbour_mean`; the spectrum is smooth over one
    harmonic: virtual tank, along the body 0.2-0.8 mm at f, 0.2-0.5 at 2f, 0.13-0.37
    at 3f).  The phasor's read-out variance then grows with the level not yet allowed
    for (``max(level - band level, 0)`` times its block of ``J P J^T``, the band
    level from :func:`band_noise_levels` as in :func:`calibrated_covariance`), but by
    no more than the neighbours' error power within :data:`ABSORBED_BAND_HZ`
    (``(j omega)^2`` of it in velocity): a phasor cannot absorb more of the tracker's
    error than there is (without the cap, an axis whose white noise sits at its
    10 um bound had a level of 1000).  At the periodic frames only.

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
        w2 = ((j + 1) * np.asarray(omega, dtype=float)) ** 2
        cap = pw * np.stack([np.ones(n), w2, w2 * w2], axis=1)
        out += np.minimum(grow * part, cap)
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
            # threshold's own margin over the floor.  All or nothing, a 4f line of
            # 3e-8 m^2 that crossed the threshold between two tracks of one trial
            # tripled its vx std (3.3 -> 10.2 mm/s; its error is 4.8 mm/s).
            weight = min(1.0, (ratio - crit) / max(crit - 1.0, 1e-9))
            excess = float(np.sum(spec[centre] - level)) * float(fr[1] - fr[0])
            out[a, j] = weight * max(excess, 0.0)
    return out


def line_readout_variance(powers: np.ndarray, n_harm: int, motion: np.ndarray,
                          omega: np.ndarray, periodic: np.ndarray) -> np.ndarray:  # fmt: skip
    """Variance (N, 3) that the lines of one filter axis add to its position,
    velocity and acceleration read-outs, with the symmetric-gait read-out.

    The lines off the gait's axes (:func:`gait_axes`) are the tracker's error locked to
    the tail phase.  The same error sits in the phasors on the gait's axes, where no
    position-only filter can tell it from motion, and the model's covariance knows
    nothing of it (a line, not white noise); its power there is taken as the mean
    power ``L`` of the off-axis lines of the axis (the tracker's silhouette error has
    a flat amplitude spectrum over the harmonics: along the body 0.03-0.38 mm at f and
    0.05-0.24 mm at 4f on the virtual tank).  An on-axis line the model has no phasor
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
        p = level if j < n_harm else max(float(powers[j]) - level, 0.0)
        if p <= 0:
            continue
        w2 = ((j + 1) * np.asarray(omega, dtype=float)) ** 2
        out[:, 0] += p
        out[:, 1] += w2 * p
        out[:, 2] += w2 * w2 * p
    out[~periodic] = 0.0
    return out


def run_position_filter(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    noise: PositionNoise,
    drive: Drive | None = None,
    *,
    symmetric: bool = False,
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
    d = axis_dim(n_harm)
    D = 2 * d
    # the filter runs in the noise's frame (along / across the mean heading), where the
    # measurement noise is uncorrelated; the read-outs are rotated back to the world
    angle = noise.frame_angle
    z = to_frame(z, angle)

    Fs = np.zeros((n, D, D))
    Qs = np.zeros((n, D, D))
    Fs[0] = np.eye(D)
    for k in range(1, n):
        F, Q = axis_transition(
            dt[k], drive.omega_step[k], noise.q_jerk, noise.q_harmonic, drive.scale[k]
        )
        Fs[k, :d, :d] = Fs[k, d:, d:] = F
        Qs[k, :d, :d] = Qs[k, d:, d:] = Q

    h = measurement_row(n_harm)
    kf = KalmanFilter(dim_x=D, dim_z=2)
    kf.H = np.zeros((2, D))
    kf.H[0, :d] = h
    kf.H[1, d:] = h
    kf.R = np.diag(noise.r)
    x0, P0 = initial_state(z, ok, n_harm, dt, drive.from_rest)
    kf.x = np.concatenate([x0[:, 0], x0[:, 1]])
    kf.P = np.zeros((D, D))
    kf.P[:d, :d] = kf.P[d:, d:] = P0

    rejected = np.zeros(n, bool) if noise.rejected is None else noise.rejected.copy()
    use = np.asarray(ok, bool) & ~rejected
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
    xs, ps, _, _ = kf.rts_smoother(Xs, Ps, Fs=Fs, Qs=Qs)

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
    for a in range(2):
        cov[:, :, a, a] += line_readout_variance(locked[a], n_harm, motion[a], drive.omega,
                                                 periodic)
    # the tracker's error that the on-axis phasors absorb as motion, measured off axis
    off_level, off_power = offaxis_error_spectrum(resid, use, t_rel, f_ref, noise.r)
    if not motion.all():
        for a in range(2):
            blk = slice(a * d, (a + 1) * d)
            cov[:, :, a, a] += absorbed_error_variance(
                Js[a], ps[:, blk, blk], levels[a], off_level[a], off_power[a], motion[a],
                drive.omega, periodic)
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
               "std_calibration": {"band_noise_levels": levels.tolist(),
                                   "offaxis_level": np.nan_to_num(off_level, nan=-1).tolist(),
                                   "line_power_m2": locked.tolist()}},
    )


def estimate_positions(
    t: np.ndarray,
    z: np.ndarray,
    ok: np.ndarray,
    f_tail: np.ndarray | None = None,
    *,
    phase: np.ndarray | None = None,
    gain: np.ndarray | None = None,
    n_harm: int | None = None,
    n_max: int = AUTO_MAX_HARMONICS,
    compare_ca: bool = True,
    heading: np.ndarray | None = None,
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
    tests: list[dict[str, Any]] = []
    if drive is None:
        noise = fit_position_noise(z, ok, dt, None, frame_angle=angle)
    elif n_harm is None:
        noise, tests = select_harmonics(z, ok, dt, drive, n_min=min(2, n_max), n_max=n_max,
                                        frame_angle=angle, t=t)
    else:
        noise = fit_position_noise(z, ok, dt, drive, n_harm=n_harm, frame_angle=angle)
    # the symmetric-gait read-out needs the filter frame on the body axis and a path
    # that keeps to it
    path_dev = float("inf")
    if drive is not None:
        path_dev = slow_path_deviation(heading, ok, t, float(np.median(f_tail)), angle)
    symmetric = bool(path_dev <= np.deg2rad(SYMMETRY_MAX_PATH_DEG))
    est = run_position_filter(z, ok, dt, noise, drive, symmetric=symmetric)
    est.extra["harmonic_tests"] = tests
    est.extra["slow_path_deviation_deg"] = (float(np.degrees(path_dev))
                                            if np.isfinite(path_dev) else None)
    if compare_ca and noise.n_harm:
        ca = fit_position_noise(z, ok, dt, None, frame_angle=angle)
        k_full = 3 + noise.n_harm
        est.extra["ca_only"] = {
            "nll": ca.nll,
            "measurement_std_m": ca.measurement_std,
            "q_jerk_m2_s5": ca.q_jerk,
            # AIC = 2 k + 2 NLL; positive = the harmonic model is better
            "delta_aic_vs_harmonic": (2 * 3 + 2 * ca.nll) - (2 * k_full + 2 * noise.nll),
        }
    return est
