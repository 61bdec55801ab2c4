"""Options of the identification stage, as one grouped model (:class:`IdentificationOptions`).

``python -m pipeline.identification --print-options`` prints them; ``--options FILE``
reads any subset (YAML or JSON), and the stage's flags (``--free``, ``--max-nfev``,
``--bootstrap`` ...) override the file.  The resolved options go into ``params.json``'s
provenance.  The groups are also the grey-box entry points' arguments:
:class:`~pipeline.identification.greybox.GreyBoxIdentifier` takes a :class:`FitOptions`
and a :class:`ParallelOptions`, :func:`~pipeline.identification.bootstrap.bootstrap` a
:class:`BootstrapOptions`.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from pipeline.model.params import HYDRO_NAMES
from pipeline.options import OptionGroup, StageOptions


class FitOptions(OptionGroup):
    """The grey-box fit: which coefficients, from where, within what, how hard.

    Attributes
    ----------
    free : tuple of str
        coefficients to estimate (default all eight of table 4); the others stay at
        their start values.
    fixed : dict name -> value
        coefficients held at a value (taken out of ``free``).
    start : dict name -> value
        start values (default table 4's initial values); also the values of the
        coefficients that are not free.
    bounds : dict name -> (lower, upper)
        search bounds (default table 4's).
    outputs : tuple of str
        measured signals fitted: ``vx``, ``vy`` (default), ``x0``, ``y0``, ``v``.
    sigma_floor : float
        added in quadrature to the measurement std, m/s (0: the Kalman std alone).
    diff_step : float
        relative forward-difference step of the Jacobian (1e-4: far above the
        residual's round-off, small against its curvature; see the module notes of
        :mod:`~pipeline.identification.greybox`).
    max_nfev : int
        cap on least-squares function evaluations.
    multi_start : int
        extra random starts (log-uniform inside the bounds); the best fit is kept.
    initial_heading : "measured" or "estimated"
        start heading of each simulation: the trial's first measured heading, or that
        plus a fitted per-trial offset (a nuisance parameter; the stage's default, see
        :class:`StageFitOptions`: the start-up turns the fish by an amount a small
        model-form difference changes, and a fixed start heading then leaves a Vy offset
        for the drag coefficients to absorb).
    heading_bound_rad : float
        bound of the fitted heading offsets, rad (the stage: 0.2, a start-up turn of a
        few degrees more or less than the model's, and the first heading's noise).
    startup : "auto", "skip" or "none"
        ``"skip"``: the first ``startup_cycles`` tail-beat cycles of each trial are left
        out of the residual (the start from rest is where implementations of the same
        model differ most: how the CPG starts, the first strokes' added mass; the
        simulation still starts at t = 0 from rest); ``"none"``: every sample counts, as
        the paper fitted (the estimator's default); ``"auto"`` (the stage's default):
        ``"skip"`` on three or more trials,
        ``"none"`` on fewer (a single trial needs its start-up: without it cd3's local
        std grows from 1 % to 9-11 % on the clean JN1 w28 xi70).
    startup_cycles : float
        cycles left out by ``startup="skip"``.
    prior : "none" or "table4"
        optional prior toward given values: ``"table4"`` pulls each free coefficient
        toward the paper's identified value (table 4), or toward ``prior_values`` where
        given, by a Gaussian in log(coefficient) of std ``prior_width`` -- one residual
        row per coefficient, (log c - log c_prior) / prior_width.  Reported in
        ``params.json`` (``prior``) when used.
    prior_values : dict name -> value
        prior centres replacing table 4's (``prior="table4"`` only).
    prior_width : float
        std of the prior in log(coefficient): 0.5 = a factor 1.65 at one std.
    prior_scale : "data" or "none"
        ``"data"`` (default): the prior weighs against the data's actual misfit and
        correlation (the data rows count as the effective number of samples of the
        misfit's variance, see :meth:`GreyBoxIdentifier._scale_prior`); ``"none"``: as if
        the data rows were independent measurement-noise samples (a prior that rarely
        matters).
    random_state : int
        seed of the random starts.
    """

    free: tuple[str, ...] = HYDRO_NAMES
    fixed: dict[str, float] = Field(default_factory=dict)
    start: dict[str, float] = Field(default_factory=dict)
    bounds: dict[str, tuple[float, float]] = Field(default_factory=dict)
    outputs: tuple[str, ...] = ("vx", "vy")
    sigma_floor: float = 0.0
    diff_step: float = 1e-4
    max_nfev: int = 60
    multi_start: int = 0
    initial_heading: str = "measured"
    heading_bound_rad: float = 0.05
    startup: Literal["auto", "skip", "none"] = "none"
    startup_cycles: float = Field(2.0, ge=0)
    prior: Literal["none", "table4"] = "none"
    prior_values: dict[str, float] = Field(default_factory=dict)
    prior_width: float = Field(0.5, gt=0)
    prior_scale: Literal["data", "none"] = "data"
    random_state: int = 0

    def resolved(self) -> tuple[tuple[str, ...], dict[str, float]]:
        """(free coefficients, start values) with ``fixed`` applied."""
        free = tuple(n for n in self.free if n not in self.fixed)
        return free, {**self.start, **self.fixed}


class StageFitOptions(FitOptions):
    """The identification stage's fit: :class:`FitOptions` with the start-up nuisances on.

    The estimator's own defaults (:class:`FitOptions`) stay the paper's fit (start heading
    as measured, every sample counted); the stage (``python -m pipeline.identification``,
    ``make identify``) fits each trial's start heading (bound 0.2 rad) and, on three or
    more trials, leaves the first two cycles out (``startup="auto"``):
    docs/decisions/identification-trials.md.
    """

    initial_heading: str = "estimated"
    heading_bound_rad: float = 0.2
    startup: Literal["auto", "skip", "none"] = "auto"


class ParallelOptions(OptionGroup):
    """Where the simulations run (see :mod:`pipeline.parallel`).

    Attributes
    ----------
    workers : int
        parallel simulation processes (1: serial, in this process).
    scheduler : str, optional
        Dask scheduler: ``None`` (local processes when ``workers > 1``, or
        ``$DASK_SCHEDULER_ADDRESS``), ``"tcp://host:port"``, ``"inprocess"`` or
        ``"serial"``.
    """

    workers: int = 1
    scheduler: str | None = None


class BootstrapOptions(OptionGroup):
    """Bootstrap intervals of the fitted coefficients.

    Attributes
    ----------
    replicates : int
        refits (0: no bootstrap; 50 is a usual choice).
    method : "auto", "trials" or "blocks"
        resample trials (>= 3 trials for "auto") or residual blocks of one tail-beat
        cycle (any number of trials).
    level : float
        central interval probability.
    max_nfev : int
        iteration cap of each refit (they start from the solution).
    random_state : int
        seed of the resampling.
    """

    replicates: int = 0
    method: Literal["auto", "trials", "blocks"] = "auto"
    level: float = 0.95
    max_nfev: int = 20
    random_state: int = 0


class TrialOptions(OptionGroup):
    """Which trials the coefficients are fitted on (docs/decisions/identification-trials.md).

    Attributes
    ----------
    selection : "span", "paper" or "role"
        ``"span"`` (default): the sidecars' explicit ``role: identification`` when any
        trial has one, else up to ``max_trials`` trials spanning the folder's regime
        (every build, both phase lags, the frequency range; the paper's trial first),
        at most half the folder's trials (the rest are the held-out check's); the
        paper's trial anchors the set and must pass, as with ``"paper"``;
        ``"paper"`` / ``"role"``: the sidecar role, else the paper's single trial v2,6
        (JN1, omega = 28, xi = 70).  ``--trials`` names them instead.
    max_trials : int
        size of the spanning set.
    """

    selection: Literal["span", "paper", "role"] = "span"
    max_trials: int = Field(6, ge=1)


class IdentificationOptions(StageOptions):
    """All options of ``python -m pipeline.identification``."""

    trials: TrialOptions = TrialOptions()
    fit: StageFitOptions = StageFitOptions()
    bootstrap: BootstrapOptions = BootstrapOptions()
    parallel: ParallelOptions = ParallelOptions()
