"""Throughput of the tracking stage: tracking fps over pure decoding fps of the same video.

``python -m pipeline.vision.bench VIDEO [SIDECAR]`` prints the JSON of
:func:`measure_throughput`.  The goal is a ratio >= 0.8: tracking (decoding included)
may cost at most 25 % more time than decoding alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.vision._kernels import warm_up
from pipeline.vision.options import VisionOptions
from pipeline.vision.tracker import track_video
from pipeline.vision.video import pure_decode_fps


def measure_throughput(
    video_path: str | Path,
    sidecar_path: str | Path,
    *,
    options: VisionOptions | None = None,
    repeats: int = 3,
) -> dict:
    """Decode fps (bare ``cv2.VideoCapture.read`` loop) vs tracking fps of one video.

    ``repeats`` rounds, each a bare decode then a tracking run, and the ratio of the
    medians: the same statistic on both sides, and a change of machine load during the
    measurement affects both alike (on this 2-core VM one tracking run's time varies by
    up to +-20 % from run to run).  A short warm-up call first loads the compiled
    kernels, and one untimed tracking run warms the caches (once-per-process costs,
    not per video).

    Parameters
    ----------
    video_path, sidecar_path
        the video and its sidecar.
    options : keyword-only
        tracker options (default :class:`~pipeline.vision.options.VisionOptions`).
    repeats : keyword-only
        rounds of (decode, track).

    Returns
    -------
    dict
        ``decode_fps``, ``tracking_fps``, ``ratio`` (= tracking / decode, medians),
        ``frames``, ``decode_s``, ``tracking_s`` (medians), ``ratios`` (per round), and
        the tracker's own timing breakdown ``timing`` of the median run.
    """
    opts = options or VisionOptions()
    warm_up()
    track_video(video_path, sidecar_path, options=opts)
    dec, trk = [], []
    for _ in range(max(1, repeats)):
        dec.append(pure_decode_fps(video_path))
        t0 = time.perf_counter()
        res = track_video(video_path, sidecar_path, options=opts)
        trk.append((time.perf_counter() - t0, res))
    decode_s = float(np.median([d["seconds"] for d in dec]))
    order = np.argsort([t for t, _ in trk])
    dt, res = trk[int(order[len(order) // 2])]
    dt = float(np.median([t for t, _ in trk]))
    n = res.summary["frames_decoded"]
    decode_fps = dec[0]["frames"] / decode_s if decode_s > 0 else float("nan")
    tracking_fps = n / dt
    return {
        "video": str(video_path),
        "frames": n,
        "decode_fps": decode_fps,
        "tracking_fps": tracking_fps,
        "ratio": tracking_fps / decode_fps,
        "ratios": [d["seconds"] / t for d, (t, _) in zip(dec, trk, strict=True)],
        "decode_s": decode_s,
        "tracking_s": dt,
        "timing": res.summary["timing"],
        "decoder": res.summary.get("decoder"),
        "work_scale": res.summary["work_scale"],
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.vision.bench",
                                 description=__doc__.splitlines()[0])  # fmt: skip
    ap.add_argument("video", type=Path)
    ap.add_argument("sidecar", type=Path, nargs="?", default=None,
                    help="default: the video's <trial_id>.json")
    ap.add_argument("--bin", choices=("auto", "1", "2"), default="auto")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--decoder-threads", type=int, default=None)
    args = ap.parse_args(argv)
    side = args.sidecar or args.video.with_suffix(".json")
    opts = VisionOptions().with_changes(
        work={"bin_factor": None if args.bin == "auto" else int(args.bin)},
        decoder={"threads": args.decoder_threads})
    out = measure_throughput(args.video, side, options=opts, repeats=args.repeats)
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":  # pragma: no cover
    from pipeline.io import run_main

    run_main(main)
