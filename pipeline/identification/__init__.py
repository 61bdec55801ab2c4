"""Identification stage: grey-box fit of the hydrodynamic coefficients (nlgreyest-like)."""

from pipeline.identification.experiment import (
    Experiment,
    experiment_from_frames,
    load_experiment,
    load_experiments,
    select_identification,
    spanning_trials,
)
from pipeline.identification.greybox import (
    GreyBoxIdentifier,
    fit_percent,
    rmse,
    simulate_experiment,
)
from pipeline.identification.heldout import heldout_check
from pipeline.identification.options import (
    BootstrapOptions,
    FitOptions,
    IdentificationOptions,
    ParallelOptions,
    StageFitOptions,
    TrialOptions,
)

__all__ = [
    "BootstrapOptions",
    "Experiment",
    "FitOptions",
    "IdentificationOptions",
    "ParallelOptions",
    "StageFitOptions",
    "TrialOptions",
    "GreyBoxIdentifier",
    "experiment_from_frames",
    "fit_percent",
    "heldout_check",
    "load_experiment",
    "load_experiments",
    "rmse",
    "select_identification",
    "simulate_experiment",
    "spanning_trials",
]
