from pipeline.io import run_main
from pipeline.report.cli import main

run_main(main)
