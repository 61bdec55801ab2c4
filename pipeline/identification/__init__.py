"""Identification stage: grey-box fit of the hydrodynamic coefficients (nlgreyest-like)."""

from pipeline.identification.experiment import (
    Experiment,
    experiment_from_frames,
    load_experiment,
    load_experiments,
    select_identification,
)
from pipeline.identification.greybox import (
    GreyBoxIdentifier,
    fit_percent,
    rmse,
    simulate_experiment,
)
from pipeline.identification.options import (
    BootstrapOptions,
    FitOptions,
    IdentificationOptions,
    ParallelOptions,
)

__all__ = [
    "BootstrapOptions",
    "Experiment",
    "FitOptions",
    "IdentificationOptions",
    "ParallelOptions",
    "GreyBoxIdentifier",
    "experiment_from_frames",
    "fit_percent",
    "load_experiment",
    "load_experiments",
    "rmse",
    "select_identification",
    "simulate_experiment",
]
