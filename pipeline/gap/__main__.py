"""``python -m pipeline.gap``: see :mod:`pipeline.gap.cli`."""

from pipeline.gap.cli import main
from pipeline.io import run_main

run_main(main)
