"""``python -m pipeline.vision``: the tracking stage (see :mod:`pipeline.vision.cli`)."""

from pipeline.io import run_main
from pipeline.vision.cli import main

run_main(main)
