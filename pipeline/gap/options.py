"""Options of the gap diagnosis: :class:`GapOptions`, one pydantic model in groups.

``python -m pipeline.gap --print-options`` prints the defaults as YAML; ``--options FILE``
reads any subset of them; the resolved options go into ``diagnosis.json``'s provenance.
Each field says what it means, its unit and range, and in one line why it has its value;
the measurements behind the tuned values are in ``docs/decisions/gap-*.md``.

Where the diagnosis runs (``--workers``, ``--scheduler``) is not an option: it does not
change the result.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from pipeline.options import OptionGroup, StageOptions


class FitOptions(OptionGroup):
    """Least-squares budgets of the candidate fits."""

    max_nfev: int = Field(5, ge=1, le=200, description=(
        "iteration cap of each effect fit; effects start from the pooled null's fit, so a "
        "few Gauss-Newton steps reach effects of a few noise floors"))
    max_nfev_null: int = Field(10, ge=1, le=200, description=(
        "iteration cap of the pooled null fit (all eight coefficients)"))
    always_refit: tuple[str, ...] = Field(("cma", "cd0", "cd3"), description=(
        "coefficients an effect on the dynamics refits besides the comparator's "
        "identifiable ones: added mass and drag set the mean speed and the tail-beat "
        "response that every effect also moves, so the pooled null absorbs an effect "
        "into them and an effect that cannot move them back closes little of its own "
        "gap; the size-0 comparator and measurement-side effects keep the identifiable "
        "set (docs/decisions/gap-always-refit.md)"))
    loo_damping: float = Field(0.05, ge=0.0, le=10.0, description=(
        "Marquardt damping of the linearised leave-one-trial-out step, relative to the "
        "full data's curvature: directions only the held-out trial pinned do not run off"))
    identifiable_rel_std: float = Field(0.10, gt=0.0, le=1.0, description=(
        "a refitted coefficient is identifiable when its autocorrelation-corrected std is "
        "at most this fraction of its value (the identification stage's criterion)"))
    drift_max_nfev: int = Field(6, ge=1, le=200, description=(
        "iteration cap of the WHERE analysis's per-trial coefficient fits"))

    @field_validator("always_refit")
    @classmethod
    def _known_coefficients(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        from pipeline.model.params import HYDRO_NAMES

        unknown = sorted(set(v) - set(HYDRO_NAMES))
        if unknown:
            raise ValueError(f"unknown coefficients {unknown}; choose from {list(HYDRO_NAMES)}")
        return tuple(v)


class NuisanceOptions(OptionGroup):
    """Priors of the per-trial nuisances every candidate refits (frequency, heading)."""

    freq_rel_std: float = Field(0.003, gt=0.0, le=0.1, description=(
        "prior std of the relative tail-beat-frequency correction when the states give "
        "none (docs/decisions/gap-frequency-nuisance.md)"))
    freq_rel_std_min: float = Field(1e-3, gt=0.0, le=0.1, description=(
        "floor of the prior taken from the states' f_tail_std: a Kalman std of a constant "
        "f shrinks with N and understates the model-relevant error"))
    heading_std_rad: float = Field(0.01, gt=0.0, le=1.0, description=(
        "prior std (rad) of the start-heading correction: the states' first heading is "
        "one noisy sample; 0.01 rad is a Vy offset of about one noise floor"))
    bound_stds: float = Field(5.0, gt=0.0, le=100.0, description=(
        "the corrections are bounded at this many prior stds"))


class TrialOptions(OptionGroup):
    """Which trials the candidates are fitted on and which samples are scored."""

    max_trials: int = Field(12, ge=0, description=(
        "candidates are fitted on at most this many trials (a stratified subset; 0 = all), "
        "every other trial is scored held out (docs/decisions/gap-max-trials.md)"))
    max_floor_factor: float = Field(3.0, gt=1.0, description=(
        "a trial whose noise floor exceeds this multiple of the median trial's is left "
        "out (its tracking failed; docs/decisions/gap-unreliable-trials.md)"))
    reliable_std_factor: float = Field(4.0, gt=1.0, description=(
        "a sample whose std exceeds this multiple of its trial's median std is not scored "
        "(the tracker lost the fish there, the filter only predicted)"))


class VerdictOptions(OptionGroup):
    """The verdict rule and its bootstrap (docs/decisions/gap-verdict-rule.md)."""

    min_rel_improvement: float = Field(0.05, ge=0.0, lt=1.0, description=(
        "least relative held-out MSE reduction over the null for a candidate to pass"))
    t_crit: float = Field(2.0, gt=0.0, description=(
        "least t statistic of the per-trial log MSE ratios (consistency over trials)"))
    strong_bic: float = Field(-30.0, lt=0.0, description=(
        "a ΔBIC below this is consistent on its own (Kass & Raftery: < -10 is very "
        "strong; -30 leaves room for the approximate N_eff)"))
    min_gap_closed: float = Field(0.2, ge=0.0, le=1.0, description=(
        "least gap closed G for a candidate to pass"))
    unknown_margin: float = Field(0.3, ge=0.0, le=1.0, description=(
        "the catch-all wins ('unknown') when it closes this much more of the gap than "
        "the best named effect"))
    gap_closed_cap: float = Field(1.0, ge=1.0, description=(
        "the rule counts a candidate's gap closed G at most this: below the noise floor "
        "a candidate fits the measurement's own error, which is no evidence for it "
        "(docs/decisions/gap-closed-cap.md); the ranking reports G uncapped"))
    unknown_harmonic_only_min_gap: float = Field(0.5, ge=0.0, le=1.0, description=(
        "gap the catch-all must close for 'unknown' when only its per-trial harmonics "
        "help (docs/decisions/gap-unknown-harmonic-only.md)"))
    min_excess: float = Field(1.05, ge=1.0, description=(
        "a gap exists when the null's held-out MSE exceeds the noise floor's by this "
        "factor"))
    unexplained_gap_factor: float = Field(2.0, ge=1.0, description=(
        "a null whose held-out RMSE is at least this multiple of the noise floor is a "
        "gap even when no candidate closes it: 'unknown', not 'none' "
        "(docs/decisions/gap-unexplained-gap.md)"))
    n_boot: int = Field(400, ge=0, description=(
        "bootstrap resamples of trials (probability of ranking first, confidence)"))
    seed: int = Field(0, ge=0, description="seed of the bootstrap")


class WaveOptions(OptionGroup):
    """The wave candidate: a disturbance that turns the robot, seen in its heading."""

    heading_average_cycles: float = Field(1.0, gt=0.0, description=(
        "tail-beat cycles the measured-minus-model heading is averaged over: the yaw at f "
        "is the harmonic terms' business, a turn acts on longer time scales"))
    turn_lags_s: tuple[float, ...] = Field((0.0, 0.1, 0.2, 0.4, 0.8), min_length=1,
                                           description=(
        "time constants (s) tried for the lag of the swimming direction behind a turned "
        "heading (sideslip relaxes through lateral drag and added mass)"))
    fit_gain: bool = Field(False, description=(
        "fit the turn's gain instead of 1 (docs/decisions/gap-wave-turn-model.md)"))


class CatchAllOptions(OptionGroup):
    """The flexible candidate's feature selection (docs/decisions/gap-catch-all.md)."""

    selection_min_gain: float = Field(0.005, ge=0.0, lt=1.0, description=(
        "forward selection stops when the best further feature lowers the "
        "leave-one-trial-out SSE by less than this fraction"))
    selection_t: float = Field(1.0, ge=0.0, description=(
        "... or when the per-trial relative gains' mean is less than this many standard "
        "errors (1 = the one-standard-error rule)"))
    max_features: int = Field(12, ge=0, description="most features the selection takes")
    harmonic_penalties: tuple[float, ...] = Field((1e-2, 1e-1, 1.0, 10.0, 100.0),
                                                  min_length=1, description=(
        "relative ridge penalties tried for the per-trial harmonic terms, chosen by "
        "in-trial cross-validation"))
    per_trial_slow: Literal["quadratic", "constant", "none"] = Field("quadratic", description=(
        "slow per-trial terms beside the tail-beat harmonics: a constant and a quadratic "
        "trend in time, a constant only, or none (docs/decisions/gap-catch-all-trend.md)"))


class WhereOptions(OptionGroup):
    """The WHERE analysis: the residual's decomposition and what counts as significant."""

    run: bool = Field(True, description="run the WHERE analysis")
    per_trial_fits: bool = Field(True, description=(
        "also fit the refitted coefficients per trial (their drift over the regime)"))
    z_significant: float = Field(3.0, gt=0.0, description=(
        "a feature is listed when its z-score reaches this in at least one trial"))
    t_startup_s: float = Field(3.0, gt=0.0, description=(
        "start-up transient, s (the steady part follows; at most a third of a trial)"))
    wall_near_m: float = Field(0.8, gt=0.0, description="near a wall: closer than this, m")
    phase_bins: int = Field(16, ge=2, description="bins of the residual folded over a cycle")
    band_hz: tuple[float, float] = Field((0.3, 1.3), description=(
        "wall-wave band (Hz): below every tail-beat frequency of the robot (1.4-2.2 Hz)"))


class MeasurementOptions(OptionGroup):
    """The measurement chain's own gait-locked lines (docs/decisions/gap-measurement-floor.md)."""

    use_lines: bool = Field(True, description=(
        "shrink every candidate's lines at k f by the measurement calibration's allowance "
        "(measurement_floor.json) before scoring, when one is given: the tracker's own "
        "lines are not a gap"))


class LibraryOptions(OptionGroup):
    """Which candidates of the library (:mod:`pipeline.gap.library`) are fitted."""

    exclude: tuple[str, ...] = Field((), description=(
        "candidates left out of the library (leave-one-effect-out), by name"))


class GapOptions(StageOptions):
    """All options of the gap diagnosis."""

    library: LibraryOptions = LibraryOptions()
    fit: FitOptions = FitOptions()
    nuisance: NuisanceOptions = NuisanceOptions()
    trials: TrialOptions = TrialOptions()
    verdict: VerdictOptions = VerdictOptions()
    wave: WaveOptions = WaveOptions()
    catch_all: CatchAllOptions = CatchAllOptions()
    where: WhereOptions = WhereOptions()
    measurement: MeasurementOptions = MeasurementOptions()
