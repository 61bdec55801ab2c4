"""Make a contract video folder: videos, sidecars, truth CSVs and ``truth/effects.json``.

Pure core (:func:`make_trial`, :func:`make_folder`); the CLI is :mod:`pipeline.synth.cli`.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import signal
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from pipeline.camera import PinholeCamera
from pipeline.contract import DEFAULT_TANK_SIZE_M, VIDEO_SUFFIXES
from pipeline.io import PipelineError, atomic_write_csv, atomic_write_json, provenance
from pipeline.model.params import FishParams
from pipeline.robot.description import ROBOT_FILE_NAME, RobotDescription
from pipeline.synth.trials import TrialSpec, simulate_trial, truth_at_frames


@dataclass(frozen=True)
class RenderSettings:
    """Camera and image settings of a folder (one lab camera for all its trials)."""

    width: int = 1280
    height: int = 1024
    fps: float = 30.0
    camera_seed: int | None = 0
    noise: float = 1.0
    n_subframes: int = 4
    exposure: float | None = None
    container: str = ".mp4"
    swim_depth_m: float = 0.0
    #: mp4v bits per pixel and frame, a camera's recording setting: 0.25 is 10 Mbit/s at
    #: 1280x1024 and 30 fps (None: OpenCV's near-lossless default, ~2x the bits and
    #: ~20 % slower to encode on the noisy blue look)
    bits_per_pixel: float | None = 0.25
    #: the outline the robot is DRAWN with: "nominal" (its description's) or a variant of
    #: :mod:`pipeline.synth.outline_variant` ("perturbed": other link widths, nose, fin
    #: and colours over the same kinematics; the sidecars keep the nominal robot)
    outline: str = "nominal"
    extra: dict[str, Any] = field(default_factory=dict)

    def camera(self) -> PinholeCamera:
        return PinholeCamera.default(self.width, self.height, seed=self.camera_seed)

    def bitrate(self) -> float | None:
        """Encoder target in bits per second (None = the encoder's default)."""
        if self.bits_per_pixel is None:
            return None
        return self.bits_per_pixel * self.width * self.height * self.fps


#: the harder variant of the vision benchmark: more noise and blur, 640x512, 25 fps
HARD = RenderSettings(width=640, height=512, fps=25.0, noise=2.5, n_subframes=6,
                      exposure=0.035, bits_per_pixel=None)


def _sidecar(spec: TrialSpec, params: FishParams, settings: RenderSettings,
             calibration: dict) -> dict:
    side = {
        "trial_id": spec.trial_id,
        "joint": spec.joint,
        "ks_gmm_per_deg": params.joint(spec.joint).ks_gmm_per_deg,
        "omega": spec.omega,
        "xi_deg": spec.xi_deg,
        "fps": settings.fps,
        "calibration": calibration,
        "tank_size_m": list(DEFAULT_TANK_SIZE_M),
    }
    if spec.role:
        side["role"] = spec.role
    return side


def make_trial(
    spec: TrialSpec,
    out_dir: str | os.PathLike,
    *,
    settings: RenderSettings = RenderSettings(),
    params: FishParams | None = None,
    render: bool = True,
    max_duration_s: float | None = None,
    simulated: tuple[pd.DataFrame, dict] | None = None,
) -> dict[str, Any]:
    """Simulate, render and write one trial into ``out_dir``; returns its truth info.

    With ``render=False`` only the truth and sidecar are written (the state-space
    route of the gap benchmark, which adds measurement noise instead of rendering).
    ``simulated`` is the trial's :func:`~pipeline.synth.trials.simulate_trial` result
    when it was already computed (by :func:`make_folder`'s parent process).
    """
    params = params or FishParams()
    out = Path(out_dir)
    if simulated is None:
        simulated = simulate_trial(spec, params, max_duration_s=max_duration_s or 20.0)
    dense, info = simulated
    camera = settings.camera()
    calibration = camera.to_sidecar_calibration(swim_depth_m=settings.swim_depth_m)
    dist_effect = next((e for e in spec.effects if e.name == "camera_distortion"), None)
    if dist_effect is not None:
        eff = dist_effect.build()
        d = np.array(calibration["dist_coeffs"], float)
        d[0] += eff.values["delta_k1"]
        d[1] += eff.values["delta_k2"]
        calibration["dist_coeffs"] = [float(v) for v in d]
    side = _sidecar(spec, params, settings, calibration)
    truth = truth_at_frames(dense, settings.fps)
    if render:
        from pipeline.synth.render import render_trial
        from pipeline.synth.video import write_video

        frames = render_trial(
            dense, look=spec.look, camera=camera, fps=settings.fps, exposure=settings.exposure,
            seed=spec.seed, n_subframes=settings.n_subframes, noise=settings.noise,
            swim_depth_m=settings.swim_depth_m, scene_seed=spec.scene_seed,
            time_offset=spec.lab_clock_s() if spec.scene_seed is not None else 0.0,
            outline=settings.outline, **settings.extra,
        )
        n = write_video(out / f"{spec.trial_id}{settings.container}", frames, settings.fps,
                        bitrate=settings.bitrate())
        truth = truth.iloc[:n]
    prov = provenance(trial=spec.trial_id, seed=spec.seed, look=spec.look,
                      **_conventions_record(params))
    atomic_write_csv(out / "truth" / f"{spec.trial_id}.csv", truth, prov)
    atomic_write_json(out / f"{spec.trial_id}.json", side)
    return {
        "trial_id": spec.trial_id,
        "effects": info["effects"],
        "tail_beat_frequency": info["tail_beat_frequency"],
        "end_reason": info["end_reason"],
        "frames": len(truth),
        "look": spec.look,
    }


def _conventions_record(params: FishParams) -> dict[str, Any]:
    """``{"conventions": {key: value}}`` of the non-default conventions, ``{}`` for none."""
    from pipeline.model.params import ModelConventions

    changed = params.conventions.model_dump(mode="json", exclude_defaults=True)
    default = ModelConventions().model_dump(mode="json")
    changed = {k: v for k, v in changed.items() if v != default[k]}
    return {"conventions": changed} if changed else {}


def _make_trial_job(args):
    spec, out_dir, settings, params, render, max_duration_s, simulated = args
    return make_trial(spec, out_dir, settings=settings, params=params, render=render,
                      max_duration_s=max_duration_s, simulated=simulated)


def _warm_scene(spec: TrialSpec, settings: RenderSettings) -> None:
    """Build (and cache in this worker) the scene a trial will be rendered over."""
    from pipeline.synth.render import Renderer

    Renderer(settings.camera(), look=spec.look, seed=spec.seed, scene_seed=spec.scene_seed,
             n_subframes=settings.n_subframes, noise=settings.noise,
             swim_depth_m=settings.swim_depth_m, **settings.extra)


def _init_worker() -> None:
    # one process per core already: OpenCV's own thread pool on top would only add
    # oversubscription (each worker's encoder thread overlaps its rendering instead)
    import cv2

    cv2.setNumThreads(1)
    # Ctrl-C in a terminal reaches the whole process group: the parent alone handles it
    # (it terminates the workers), so no worker prints a traceback of its own
    signal.signal(signal.SIGINT, signal.SIG_IGN)


#: a generation in progress (or interrupted): its recipe and the trials finished so far.
MARKER = ".making.json"


def _recipe(specs: Sequence[TrialSpec], settings: RenderSettings, params: FishParams,
            render: bool, max_duration_s: float | None) -> str:
    """Digest of everything that decides a folder's files (to resume only the same run)."""
    text = repr((list(specs), settings, params.model_dump(mode="json"), render, max_duration_s))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def describe_folder(root: Path) -> str:
    """What a folder holds, for an error message: counts of videos, sidecars, others."""
    names = sorted(p.name for p in root.iterdir() if not p.name.startswith("."))
    videos = [n for n in names if Path(n).suffix.lower() in VIDEO_SUFFIXES]
    sidecars = [n for n in names if Path(n).suffix.lower() == ".json"]
    other = [n for n in names if n not in videos and n not in sidecars]
    parts = [f"{len(x)} {what}" for x, what in ((videos, "video(s)"), (sidecars, "sidecar(s)"),
                                                 (other, "other file(s)/folder(s)")) if x]
    return ", ".join(parts) + f" (e.g. {names[0]})"


def _prepare_target(out: Path, recipe: str, specs: Sequence[TrialSpec],
                    container: str) -> dict[str, dict]:
    """Check that ``out`` may be written; returns the trials an interrupted run finished.

    The virtual tank writes only into a new or empty folder, or into one it is still
    making with the same recipe (``truth/.making.json``, left by an interrupted run):
    nothing of a user's is ever overwritten, a previous finished virtual-tank folder
    included (its sidecars may have been edited since).

    Raises
    ------
    PipelineError
        ``out`` is a file, or holds anything else.
    """
    if not out.exists():
        return {}
    if not out.is_dir():
        raise PipelineError(f"{out}: is a file, not a folder; give a new folder to --out")
    entries = [p for p in out.iterdir() if not p.name.startswith(".")]
    marker = out / "truth" / MARKER
    fix = ("the virtual tank writes only into a new or empty folder, never over files it "
           "did not make: choose another folder (make videos OUT=<new dir>, or "
           "python -m pipeline.synth --out <new dir>) or empty this one")
    if marker.is_file():
        try:
            state = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            state = {}
        if state.get("recipe") != recipe:
            raise PipelineError(
                f"{marker}: an unfinished virtual-tank folder made with other settings; "
                "rerun the command that started it, or remove the folder")
        ours = {"truth"} | {f"{s.trial_id}{e}" for s in specs for e in (container, ".json")}
        foreign = sorted(p.name for p in entries if p.name not in ours)
        if foreign:
            raise PipelineError(f"{out / foreign[0]}: not made by the virtual tank; {fix}")
        return {tid: info for tid, info in state.get("done", {}).items()
                if (out / f"{tid}.json").is_file()}
    if entries:
        raise PipelineError(f"{out}: holds {describe_folder(out)}; {fix}")
    return {}


def _remove_temporaries(out: Path) -> None:
    """Temporary files of writers that were stopped (terminated workers leave theirs)."""
    for folder in (out, out / "truth"):
        if folder.is_dir():
            for p in folder.glob(".*.tmp*"):
                try:
                    p.unlink()
                except OSError:
                    pass


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what is queued and terminate the workers now (Ctrl-C must not wait)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=10)


def _run_pool(jobs: list, specs: Sequence[TrialSpec], settings: RenderSettings,
              params: FishParams, render: bool, max_duration_s: float | None,
              workers: int, record) -> None:
    # fresh ("spawn") workers: a forked child inherits the state of the caller's
    # OpenCV/numba/encoder threads without the threads and can deadlock on their locks
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker)
    try:
        futs = []
        if render:
            # The simulator compiles its kernel in every process (~5 s; numba cannot
            # cache kernels that take hook dispatchers), and simulating costs little
            # after that: the parent simulates every trial once compiled, while the
            # workers build the first session's scenes, and then only render.
            first = {(s.look, s.scene_seed): s for s in specs if s.scene_seed is not None}
            for s in list(first.values())[:workers]:
                futs.append(pool.submit(_warm_scene, s, settings))
            for j in jobs:
                sim = simulate_trial(j[0], params, max_duration_s=max_duration_s or 20.0)
                futs.append(pool.submit(_make_trial_job, (*j[:-1], sim)))
        else:
            futs = [pool.submit(_make_trial_job, j) for j in jobs]
        for fut in as_completed(futs):
            r = fut.result()
            if r is not None:  # None: a scene warm-up
                record(r)
    except BaseException:
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def make_folder(
    specs: Sequence[TrialSpec],
    out_dir: str | os.PathLike,
    *,
    settings: RenderSettings = RenderSettings(),
    params: FishParams | None = None,
    workers: int = 2,
    render: bool = True,
    progress: bool | None = None,
    max_duration_s: float | None = None,
    robot: RobotDescription | None = None,
) -> dict[str, Any]:
    """Write every trial of ``specs`` into ``out_dir`` (in parallel processes).

    ``robot`` (default: the shipped paper robot) is simulated (its links, springs and
    CPG replace ``params``') and drawn, and saved as ``robot.yaml`` beside the videos,
    where the tracker finds it.

    With ``workers > 1`` the calling process simulates the trials (the simulator compiles
    once) and ``workers`` processes render and encode them, in the order given; each
    worker keeps the scenes of recent sessions (:class:`~pipeline.synth.render.Renderer`)
    and encodes in a background thread.  The files are the same as :func:`make_trial`'s.

    ``out_dir`` must be new or empty (see :func:`_prepare_target`); while the folder is
    being made ``truth/.making.json`` records the finished trials, so a rerun of the
    same command after an interruption (Ctrl-C: the workers are terminated at once and
    their temporary files removed) makes only the trials still missing.

    Returns the folder's info; ``truth/effects.json`` maps each trial to its injected
    effects (``{}`` when none) and ``truth/folder.json`` records how it was made.

    Raises
    ------
    PipelineError
        when ``out_dir`` holds files the virtual tank did not make.
    """
    params = params or FishParams()
    if robot is not None:
        params = robot.fish_params(params)
        settings = replace(settings, extra={**settings.extra, "robot": robot.to_dict()})
    out = Path(out_dir)
    recipe = _recipe(specs, settings, params, render, max_duration_s)
    results: dict[str, dict] = _prepare_target(out, recipe, specs, settings.container)
    marker = out / "truth" / MARKER

    def record(r: dict) -> None:
        results[r["trial_id"]] = r
        atomic_write_json(marker, {"recipe": recipe, "done": results})
        bar.update()

    # jobs go out in the given order: the default set's runs session by session (the
    # workers' scene caches then build each tank once) and ends on its fastest, shortest
    # swims (omega 28), so neither worker idles long at the end
    todo = [s for s in specs if s.trial_id not in results]
    jobs = [(s, out, settings, params, render, max_duration_s, None) for s in todo]
    disable = (not sys.stderr.isatty()) if progress is None else (not progress)
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="virtual tank",
               disable=disable)
    atomic_write_json(marker, {"recipe": recipe, "done": results})
    try:
        if workers > 1 and len(jobs) > 1:
            _run_pool(jobs, todo, settings, params, render, max_duration_s, workers, record)
        else:
            for j in jobs:
                record(_make_trial_job(j))
    except BaseException:
        _remove_temporaries(out)
        raise
    finally:
        bar.close()
    effects = {tid: {k: v for k, v in r["effects"].items()} for tid, r in sorted(results.items())}
    atomic_write_json(out / "truth" / "effects.json", effects)
    folder = {
        "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
        "trials": {tid: {k: r[k] for k in ("tail_beat_frequency", "end_reason", "frames", "look")}
                   for tid, r in sorted(results.items())},
        # the model conventions the truth was simulated with (the analysis uses the
        # defaults: any other value here makes a model-form mismatch folder)
        "conventions": params.conventions.model_dump(mode="json"),
        "conventions_changed": _conventions_record(params).get("conventions", {}),
        "provenance": provenance(),
    }
    atomic_write_json(out / "truth" / "folder.json", folder)
    if robot is not None:
        robot.save(out / ROBOT_FILE_NAME)
    marker.unlink()
    return folder


def is_unfinished(path: str | os.PathLike) -> bool:
    """True when ``path`` is a virtual-tank folder whose making was interrupted."""
    return (Path(path) / "truth" / MARKER).is_file()


def folder_has_videos(path: str | os.PathLike) -> bool:
    """True when ``path`` holds at least one contract video (any case: ``.MP4`` too)."""
    p = Path(path)
    return p.is_dir() and any(
        f.suffix.lower() in VIDEO_SUFFIXES and not f.name.startswith(".") for f in p.iterdir()
    )
