"""Options of the estimation stage, as one grouped model (:class:`EstimationOptions`).

``python -m pipeline.estimation --print-options`` prints them; ``--options FILE`` reads
any subset (YAML or JSON), and the stage's flags (``--harmonics``, ``--tail-filter``,
``--tol-hz``) override the file.  The resolved options go into every states file's
provenance.  :func:`~pipeline.estimation.core.estimate_trial` takes the same object.

The noise of both filters is a :class:`NoiseSpec`: per parameter, the bounds of its
maximum-likelihood search or a fixed value (natural units: variances in m^2, densities
per second).
"""

from __future__ import annotations

from typing import Literal

from pydantic import model_validator

from pipeline.estimation.ml_noise import NOISE_BOUNDS, log_bounds
from pipeline.options import OptionGroup, StageOptions

_POS = NOISE_BOUNDS["position"]
_TAIL = NOISE_BOUNDS["tail"]


class NoiseParameter(OptionGroup):
    """One noise parameter: searched by maximum likelihood within ``bounds``, or fixed.

    Attributes
    ----------
    bounds : (float, float)
        search bounds, natural units, ``0 < lower < upper`` (searched in log space).
    fixed : float, optional
        a value (> 0) to hold the parameter at instead of fitting it.
    """

    bounds: tuple[float, float]
    fixed: float | None = None

    @model_validator(mode="after")
    def _positive(self) -> NoiseParameter:
        lo, hi = self.bounds
        if not 0 < lo < hi:
            raise ValueError(f"bounds must satisfy 0 < lower < upper, got {self.bounds}")
        if self.fixed is not None and not self.fixed > 0:
            raise ValueError(f"a fixed noise value must be > 0, got {self.fixed}")
        return self


def search_space(params: list[NoiseParameter]) -> tuple[list[tuple[float, float]], list[bool]]:
    """Log-space bounds and the free mask of a fit's parameters, in order."""
    return log_bounds([p.bounds for p in params]), [p.fixed is None for p in params]


class PositionNoiseSpec(OptionGroup):
    """Noise of the position filter (:mod:`pipeline.estimation.position_noise`).

    Attributes
    ----------
    r_along, r_lateral : NoiseParameter
        measurement variance along and across the trial's mean heading, m^2.
    q_jerk : NoiseParameter
        white-jerk spectral density of the constant-acceleration part, m^2/s^5.
    q_harmonic : NoiseParameter
        noise density of each tail-beat phasor, m^2/s (the same for every harmonic).
    """

    r_along: NoiseParameter = NoiseParameter(bounds=_POS["r"])
    r_lateral: NoiseParameter = NoiseParameter(bounds=_POS["r"])
    q_jerk: NoiseParameter = NoiseParameter(bounds=_POS["q_jerk"])
    q_harmonic: NoiseParameter = NoiseParameter(bounds=_POS["q_harmonic"])

    def parameters(self, n_harm: int) -> list[NoiseParameter]:
        """The fit's parameters in its order: r_along, r_lateral, q_jerk, q_harmonic..."""
        return [self.r_along, self.r_lateral, self.q_jerk] + [self.q_harmonic] * n_harm


class TailNoiseSpec(OptionGroup):
    """Noise of the tail-beat filter (:mod:`pipeline.estimation.tail_beat`).

    Attributes
    ----------
    r : NoiseParameter
        lateral fin-tip measurement variance (tracking noise and the beat's shape), m^2.
    q_f : NoiseParameter
        frequency random-walk density, Hz^2/s.
    q_phi : NoiseParameter
        phase diffusion density, rad^2/s.
    q_a : NoiseParameter
        amplitude and offset random-walk density, m^2/s.
    """

    r: NoiseParameter = NoiseParameter(bounds=_TAIL["r"])
    q_f: NoiseParameter = NoiseParameter(bounds=_TAIL["q_f"])
    q_phi: NoiseParameter = NoiseParameter(bounds=_TAIL["q_phi"])
    q_a: NoiseParameter = NoiseParameter(bounds=_TAIL["q_a"])

    def parameters(self) -> list[NoiseParameter]:
        """The fit's parameters in its order: r, q_f, q_phi, q_a."""
        return [self.r, self.q_f, self.q_phi, self.q_a]


class NoiseSpec(OptionGroup):
    """Bounds or fixed values of every noise parameter of the stage."""

    position: PositionNoiseSpec = PositionNoiseSpec()
    tail: TailNoiseSpec = TailNoiseSpec()


class PriorOptions(OptionGroup):
    """Prior of the position filter's state at frame 0 (:func:`~.position_model.initial_state`).

    Attributes
    ----------
    p_std, v_std, a_std : float
        diffuse prior std of position (m), velocity (m/s), acceleration (m/s^2), per
        axis: weak against a second of data.
    phasor_f_std, phasor_std : float
        prior std of the phasor at f and of the higher ones, m.
    rest_v_std, rest_a_std : float
        velocity (m/s) and acceleration (m/s^2) std of a trial that starts from rest
        (docs/decisions/estimation-rest-prior.md).
    rest_reach_m_s : float
        speed (m/s) bounding how far the robot got before it was first seen.
    rest_min_gap : int
        leading frames without a measurement from which the rest prior applies.
    rest_test_s, rest_max_speed : float
        a head seen from the first frames starts at rest when its least-squares speed
        over the first ``rest_test_s`` (s) of measurements is below ``rest_max_speed``
        (m/s).
    """

    p_std: float = 0.02
    v_std: float = 1.0
    a_std: float = 3.0
    phasor_f_std: float = 0.02
    phasor_std: float = 0.005
    rest_v_std: float = 0.002
    rest_a_std: float = 0.3
    rest_reach_m_s: float = 0.3
    rest_min_gap: int = 3
    rest_test_s: float = 0.2
    rest_max_speed: float = 0.05


class HarmonicOptions(OptionGroup):
    """Tail-beat harmonics of the position model (docs/decisions/estimation-harmonic-phasors.md).

    Attributes
    ----------
    n_harm : int, optional
        phasors at f, 2f, ... (0: plain constant acceleration); None: chosen per trial,
        2 up to ``auto_max``.
    auto_max : int
        the most phasors the automatic choice starts from.
    compare_ca : bool
        also fit the plain constant-acceleration model and report the AIC difference.
    lock_to_tail_phase : bool
        rotate the phasors by the tail-beat filter's phase increments; False: at its
        smoothed frequency (integrated), the phase left to the head's own sway
        (docs/decisions/estimation-tail-phase.md).
    unlocked_phase_rad : float
        tail-beat phase diffusion over one beat (rad) above which the fin tips do not
        pin the tail's phase: the phasors' frequency is then fitted to the head's sway
        within ``tail_beat.tol_hz`` of the tail's, and the phasors do not follow the
        tips' envelope (their start-up ramp included).
    """

    n_harm: int | None = None
    auto_max: int = 3
    compare_ca: bool = True
    lock_to_tail_phase: bool = False
    unlocked_phase_rad: float = 0.5


class TailBeatOptions(OptionGroup):
    """The tail-beat filter and its cross-checks.

    Attributes
    ----------
    method : "ekf" or "ukf"
        filterpy EKF + linear RTS smoother, or UKF (same answer, ~5x the cost;
        docs/decisions/estimation-tail-filter.md).
    tol_hz : float
        disagreement tolerance of f_tail against the Welch peak and the commanded
        frequency, Hz.
    use_envelope : bool
        model the tail-beat envelope as a known gain
        (docs/decisions/estimation-tail-envelope.md).
    """

    method: Literal["ekf", "ukf"] = "ekf"
    tol_hz: float = 0.1
    use_envelope: bool = True


class MeasurementOptions(OptionGroup):
    """Which frames are measurements.

    Attributes
    ----------
    reflection_guard_s : float
        ``ok`` frames this close (s) to a ``reflection`` frame (or a pose recovered under
        glare) are predict-only too (docs/decisions/estimation-reflection-guard.md).
    min_ok_frames, min_ok_fraction : int, float
        fewest usable position frames, as a count and a fraction of all frames.
    """

    reflection_guard_s: float = 0.17
    min_ok_frames: int = 10
    min_ok_fraction: float = 0.2


class StdOptions(OptionGroup):
    """What the states' stds allow for beyond the white-noise model
    (:mod:`pipeline.estimation.std_calibration`).

    Attributes
    ----------
    missing_motion : bool
        add the head's motion at the on-axis harmonics above the model's phasors
        (along the body 4f, across it 5f), measured phase-locked in the read-out
        residual less its side bands and the tracker's error next door
        (:func:`~pipeline.estimation.std_calibration.missing_motion_variance`);
        False: only a Welch band excess above the threshold of
        :func:`~pipeline.estimation.std_calibration.line_powers` counts there, as
        before (docs/decisions/estimation-std-coverage.md).
    """

    missing_motion: bool = True


class EstimationOptions(StageOptions):
    """All options of ``python -m pipeline.estimation``."""

    noise: NoiseSpec = NoiseSpec()
    priors: PriorOptions = PriorOptions()
    harmonics: HarmonicOptions = HarmonicOptions()
    tail_beat: TailBeatOptions = TailBeatOptions()
    measurements: MeasurementOptions = MeasurementOptions()
    std: StdOptions = StdOptions()


#: The stage's defaults: the default arguments of its functions come from here.
DEFAULTS = EstimationOptions()
