"""``python -m pipeline.synth``: see :mod:`pipeline.synth.cli`."""

from pipeline.io import run_main
from pipeline.synth.cli import main

if __name__ == "__main__":  # guarded: spawned render workers import their parent's main
    run_main(main)
