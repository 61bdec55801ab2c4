"""``python -m pipeline.calibrate``: see :mod:`pipeline.calibrate`."""

from pipeline.calibrate.cli import main
from pipeline.io import run_main

run_main(main)
