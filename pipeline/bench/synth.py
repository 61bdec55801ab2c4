"""Virtual-tank benchmark -> ``results/bench/synth.json``.

Keys: ``render_fps`` (1280x1024 frames per second on one core; goal >= 100),
``default_set_seconds`` (the 48-trial default set, 2 worker processes, wall time from
nothing to a complete folder; goal <= 240) with its per-trial ratio against the render
rate measured in the same run, and ``reprojection_error_px`` (rendered head-link
centroid vs. the camera projection of the truth; goal <= 0.5).

The machine may be shared: the set's CPU seconds (all processes) and the load average
before and after are recorded beside the wall time, so runs under different load can be
compared (``default_set_cpu_ms_per_frame`` barely depends on it, the wall time does).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Sequence

from pipeline.camera import PinholeCamera
from pipeline.io import atomic_write_json, provenance
from pipeline.synth.bench_render import measure_render_fps
from pipeline.synth.generate import RenderSettings, make_folder
from pipeline.synth.render import reprojection_error_px
from pipeline.synth.trials import default_trials

GOALS = {"render_fps": 100.0, "default_set_seconds": 240.0, "reprojection_error_px": 0.5}


def run(*, workers: int = 2, full_set: bool = True) -> dict:
    render = measure_render_fps(1280, 1024, n_frames=200, threads=1)
    rep = reprojection_error_px(PinholeCamera.default(1280, 1024), n_poses=30)
    out = {"render_fps": render["render_fps"], "render": render,
           "reprojection_error_px": rep["mask_max_px"], "reprojection": rep}
    if full_set:
        specs = default_trials()
        load0 = os.getloadavg()
        with tempfile.TemporaryDirectory() as tmp:
            c0 = _cpu_s()
            t0 = time.perf_counter()
            info = make_folder(specs, tmp, settings=RenderSettings(), workers=workers,
                               progress=False)
            secs = time.perf_counter() - t0
            cpu = _cpu_s() - c0  # the pool's workers have exited: their time is counted
        frames = sum(v["frames"] for v in info["trials"].values())
        out["default_set_seconds"] = secs
        out["default_set_frames"] = frames
        out["default_set_cpu_s"] = cpu
        out["default_set_cpu_ms_per_frame"] = 1e3 * cpu / frames
        out["load_average_before"] = list(load0)
        out["load_average_after"] = list(os.getloadavg())
        # frames per second of the whole set per worker, as a ratio of the bare render rate
        out["default_set_fps_per_worker_over_render_fps"] = frames / secs / workers / (
            render["render_fps"])
    out["goals"] = GOALS
    out["pass"] = {k: (out[k] >= g if k == "render_fps" else out[k] <= g)
                   for k, g in GOALS.items() if k in out}
    out["provenance"] = provenance(workers=workers)
    return out


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (user + system)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.synth",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/bench/synth.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-full-set", action="store_true", help="skip the 48-trial timing")
    args = ap.parse_args(argv)
    res = run(workers=args.workers, full_set=not args.no_full_set)
    atomic_write_json(args.out, res)
    print({k: res.get(k) for k in GOALS})
    return 0


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
