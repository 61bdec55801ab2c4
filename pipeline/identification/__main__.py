from pipeline.identification.cli import main
from pipeline.io import run_main

run_main(main)
