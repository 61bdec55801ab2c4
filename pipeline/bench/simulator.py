"""Simulator benchmark -> ``results/bench/simulator.json``.

Keys: ``sim_20s_seconds`` (one 20 s trial, fast simulator, one core, after JIT
warm-up; median of repeats), ``reference_20s_seconds`` (numpy + solve_ivp RK45,
rtol 1e-9, same run), ``speedup_vs_reference`` and ``max_velocity_diff`` (m/s, head
velocity, fast vs reference over the 20 s).  Goals from issue 2 are recorded next to
the figures with a pass flag; nothing here is tuned to reach them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Sequence

import numpy as np

from pipeline.io import atomic_write_json, provenance
from pipeline.model.params import FishParams
from pipeline.model.simulate import SimulationOptions, TrialSetting, simulate

GOALS = {"sim_20s_seconds": 0.040, "speedup_vs_reference": 50.0, "max_velocity_diff": 1e-4}


def run(repeats: int = 15) -> dict:
    params = FishParams()
    kw = dict(joint="JN1", tail_beat_frequency=2.27, xi_deg=70.0, duration=20.0)
    setting = TrialSetting(**kw)
    simulate(setting, params)  # JIT warm-up (and cache load)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fast = simulate(setting, params)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    ref = simulate(setting, params, options=SimulationOptions(method="reference", rtol=1e-9))
    t_ref = time.perf_counter() - t0
    sim = statistics.median(times)
    diff = float(np.max(np.abs(fast.q_dot[:, :2] - ref.q_dot[:, :2])))
    out = {
        "sim_20s_seconds": sim,
        "sim_20s_seconds_min": min(times),
        "reference_20s_seconds": t_ref,
        "speedup_vs_reference": t_ref / sim,
        "max_velocity_diff": diff,
        "goals": GOALS,
        "pass": {
            "sim_20s_seconds": sim <= GOALS["sim_20s_seconds"],
            "speedup_vs_reference": t_ref / sim >= GOALS["speedup_vs_reference"],
            "max_velocity_diff": diff <= GOALS["max_velocity_diff"],
        },
        "setting": kw,
        "provenance": provenance(),
    }
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.simulator",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/bench/simulator.json")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args(argv)
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    result = run(args.repeats)
    atomic_write_json(args.out, result)
    print({k: result[k] for k in GOALS})
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
