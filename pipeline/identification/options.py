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
        plus a fitted per-trial offset (a nuisance parameter).
    heading_bound_rad : float
        bound of the fitted heading offsets, rad.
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
    random_state: int = 0

    def resolved(self) -> tuple[tuple[str, ...], dict[str, float]]:
        """(free coefficients, start values) with ``fixed`` applied."""
        free = tuple(n for n in self.free if n not in self.fixed)
        return free, {**self.start, **self.fixed}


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


class IdentificationOptions(StageOptions):
    """All options of ``python -m pipeline.identification``."""

    fit: FitOptions = FitOptions()
    bootstrap: BootstrapOptions = BootstrapOptions()
    parallel: ParallelOptions = ParallelOptions()
