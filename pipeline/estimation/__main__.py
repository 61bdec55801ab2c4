"""``python -m pipeline.estimation``: see :mod:`pipeline.estimation.cli`."""

from pipeline.estimation.cli import main
from pipeline.io import run_main

run_main(main)
