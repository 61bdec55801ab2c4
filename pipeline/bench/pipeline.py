"""Whole-pipeline benchmark -> ``results/bench/pipeline.json``.

``make_all_seconds``: ``make -j2 all`` on the default 48-trial folder (``videos/``,
made first if empty, not timed) into an empty results folder (goal <= 600 s);
``rerun_one_sidecar_over_full``: after touching one validation trial's sidecar, the
rerun's wall time over the full run's (goal <= 0.1); ``peak_rss_mb``: the largest
resident set of any process of the run.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from pipeline.io import atomic_write_json, provenance

GOALS = {"make_all_seconds": 600.0, "rerun_one_sidecar_over_full": 0.1}


def _make(args: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(["make", "--no-print-directory", *args], capture_output=True,
                          text=True)
    dt = time.perf_counter() - t0
    if proc.returncode not in (0,):
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
    return dt


def run(videos: Path, jobs: int = 2, results: Path | None = None) -> dict:
    subprocess.run([sys.executable, "-m", "pipeline.synth", "--out", str(videos), "--if-empty"],
                   check=True)
    with tempfile.TemporaryDirectory() as tmp:
        res = results or Path(tmp) / "results"
        if any(res.glob("*/*.csv")):
            raise SystemExit(f"{res}: not empty; the benchmark times a run from empty results")
        common = [f"-j{jobs}", "all", f"VIDEOS={videos}", f"RESULTS={res}"]
        full = _make(common)
        # touch one validation trial's sidecar: only its tracks/states and the aggregate
        # stages re-run
        side = sorted(p for p in videos.glob("*.json") if "w28_xi70" not in p.name)[0]
        time.sleep(1.1)
        os.utime(side)
        rerun = _make(common)
        rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    out = {"make_all_seconds": full, "rerun_seconds": rerun,
           "rerun_one_sidecar_over_full": rerun / full, "touched": side.name,
           "peak_rss_mb": rss, "jobs": jobs, "goals": GOALS}
    out["pass"] = {k: out[k] <= g for k, g in GOALS.items()}
    out["provenance"] = provenance(videos=str(videos))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.pipeline",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--videos", default="videos")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--results", default=None,
                    help="results folder to fill (must be empty; default: a temporary one)")
    ap.add_argument("--out", default="results/bench/pipeline.json")
    args = ap.parse_args(argv)
    res = run(Path(args.videos).resolve(), args.jobs,
              Path(args.results).resolve() if args.results else None)
    atomic_write_json(args.out, res)
    print({k: res[k] for k in (*GOALS, "peak_rss_mb")})
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
