"""``python -m pipeline.synth``: make a virtual-tank video folder per the data contract."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import yaml

from pipeline.io import PipelineError
from pipeline.model.effects import EFFECTS
from pipeline.model.params import FishParams, ModelConventions
from pipeline.robot.description import RobotDescription
from pipeline.synth.generate import (
    HARD,
    RenderSettings,
    folder_has_videos,
    is_unfinished,
    make_folder,
)
from pipeline.synth.outline_variant import OUTLINE_NAMES
from pipeline.synth.trials import DEFAULT_XIS, EffectSpec, default_trials, quick_trials


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.synth",
        description=(
            "Virtual tank: simulate the compliant robotic fish, render overhead-camera "
            "videos and write a contract folder (videos, sidecars, truth/). Default set: "
            "JN1-JN4 x omega 18..28 x xi 10, 70 (48 trials)."
        ),
    )
    ap.add_argument("--out", default="videos",
                    help="output folder, new or empty (default: videos); the virtual tank "
                         "never writes over files it did not make")
    ap.add_argument("--quick", action="store_true", help="3 short trials for tests")
    ap.add_argument("--xi", default=None,
                    help="comma list of xi in degrees (default 10,70; add 40 on request)")
    ap.add_argument("--joints", default="JN1,JN2,JN3,JN4")
    ap.add_argument("--omegas", default="18,20,22,24,26,28")
    ap.add_argument("--effect", default="", choices=["", *sorted(EFFECTS)],
                    help="inject one unmodelled effect into every trial")
    ap.add_argument("--size", type=float, default=1.0, help="effect size (0 = base physics)")
    ap.add_argument("--seed", type=int, default=0, help="seed of everything random")
    ap.add_argument("--look", default="alternate",
                    choices=["alternate", "dark_on_light", "colour_on_blue"])
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--hard", action="store_true",
                    help="harder variant: more noise and blur, 640x512, 25 fps")
    ap.add_argument("--duration", type=float, default=None,
                    help="cap each trial's length in seconds (default: wall or 20 s)")
    ap.add_argument("--container", default=".mp4", choices=[".mp4", ".avi", ".mkv"])
    ap.add_argument("--workers", type=int, default=2, help="parallel processes")
    ap.add_argument("--no-render", action="store_true",
                    help="truth and sidecars only (no video)")
    ap.add_argument("--convention", action="append", default=[], metavar="KEY=VALUE",
                    help="simulate with another ModelConventions value (repeatable), e.g. "
                         "--convention cpg_coupling=paper; the analysis keeps the defaults "
                         "(a model-form mismatch folder); truth/folder.json records them")
    ap.add_argument("--conventions", default=None, metavar="FILE",
                    help="JSON/YAML mapping of ModelConventions values (--convention on top)")
    ap.add_argument("--robot", default=None, metavar="FILE",
                    help="robot description YAML/JSON to simulate and draw (default: the "
                         "paper's robot, pipeline/robot/chen2021.yaml); saved as robot.yaml "
                         "beside the videos, where the tracker finds it (docs/robot.md)")
    ap.add_argument("--outline", default="nominal", choices=list(OUTLINE_NAMES),
                    help="outline the robot is DRAWN with (render only: the truth and the "
                         "sidecars keep the nominal robot): 'perturbed' widens the head "
                         "15 %%, narrows the mid links 15 %%, sharpens the nose and draws "
                         "another fin and colours (the outline-mismatch benchmark)")
    ap.add_argument("--if-empty", action="store_true",
                    help="do nothing when the folder already holds videos or sidecars "
                         "(it is checked by the preflight instead); an interrupted "
                         "virtual-tank folder is finished")
    return ap


def _holds_trials(path: str) -> bool:
    """True when ``path`` holds a video or a sidecar: a folder to check, not to fill."""
    p = Path(path)
    return folder_has_videos(p) or (p.is_dir() and any(
        f.suffix.lower() == ".json" and not f.name.startswith(".") for f in p.iterdir()))


def simulation_params(path: str | None, items: Sequence[str]) -> FishParams:
    """Parameters with the ``--conventions`` file's and ``--convention`` values applied.

    Raises
    ------
    PipelineError
        naming the item or file and the key that is unknown or invalid.
    """
    values: dict = {}
    if path:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise PipelineError(f"{path}: cannot read ({exc.strerror or exc}); give a "
                                "JSON/YAML file of ModelConventions values") from None
        data = yaml.safe_load(text)  # YAML reads JSON too
        if not isinstance(data, dict):
            raise PipelineError(f"{path}: must hold a mapping of ModelConventions values, "
                                "e.g. {\"cpg_coupling\": \"paper\"}")
        values.update(data)
    for item in items:
        if "=" not in item:
            raise PipelineError(f"--convention {item!r}: write KEY=VALUE, e.g. "
                                "--convention cpg_coupling=paper")
        k, v = item.split("=", 1)
        values[k.strip()] = yaml.safe_load(v)
    try:
        return FishParams(conventions=ModelConventions(**values))
    except ValueError as exc:
        known = ", ".join(ModelConventions.model_fields)
        first = str(exc).splitlines()
        raise PipelineError(f"{path or '--convention'}: invalid conventions "
                            f"({' '.join(first[:3])}); known keys: {known}") from None


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.if_empty and not is_unfinished(args.out) and _holds_trials(args.out):
        print(f"{args.out}: already holds videos or sidecars; nothing made")
        return 0
    effects = (EffectSpec(args.effect, args.size),) if args.effect else ()
    try:
        params = simulation_params(args.conventions, args.convention)
        robot = RobotDescription.load(args.robot) if args.robot else None
        if args.quick:
            specs = quick_trials(seed=args.seed, effects=effects)
        else:
            xis = [float(v) for v in args.xi.split(",")] if args.xi else list(DEFAULT_XIS)
            specs = default_trials(
                joints=args.joints.split(","), omegas=[float(v) for v in args.omegas.split(",")],
                xis=xis, seed=args.seed, effects=effects, look=args.look,
            )
        if args.hard:
            settings = HARD
        else:
            settings = RenderSettings(width=args.width, height=args.height, fps=args.fps,
                                      container=args.container)
        if args.quick:
            settings = RenderSettings(width=640, height=512, fps=settings.fps,
                                      container=args.container)
        settings = replace(settings, outline=args.outline)
        duration = 3.0 if args.quick and args.duration is None else args.duration
        t0 = time.perf_counter()
        info = make_folder(specs, args.out, settings=settings, workers=args.workers,
                           render=not args.no_render, max_duration_s=duration, params=params,
                           robot=robot)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (ValueError, RuntimeError) as exc:
        print(f"error: {args.out}: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(info['trials'])} trials to {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0
