"""Make a contract video folder: videos, sidecars, truth CSVs and ``truth/effects.json``.

Pure core (:func:`make_trial`, :func:`make_folder`); the CLI is :mod:`pipeline.synth.cli`.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from pipeline.camera import PinholeCamera
from pipeline.io import atomic_write_csv, atomic_write_json, provenance
from pipeline.model.params import FishParams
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
        "tank_size_m": [5.0, 4.0],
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
            **settings.extra,
        )
        n = write_video(out / f"{spec.trial_id}{settings.container}", frames, settings.fps,
                        bitrate=settings.bitrate())
        truth = truth.iloc[:n]
    prov = provenance(trial=spec.trial_id, seed=spec.seed, look=spec.look)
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
) -> dict[str, Any]:
    """Write every trial of ``specs`` into ``out_dir`` (in parallel processes).

    With ``workers > 1`` the calling process simulates the trials (the simulator compiles
    once) and ``workers`` processes render and encode them, in the order given; each
    worker keeps the scenes of recent sessions (:class:`~pipeline.synth.render.Renderer`)
    and encodes in a background thread.  The files are the same as :func:`make_trial`'s.

    Returns the folder's info; ``truth/effects.json`` maps each trial to its injected
    effects (``{}`` when none) and ``truth/folder.json`` records how it was made.
    """
    params = params or FishParams()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # jobs go out in the given order: the default set's runs session by session (the
    # workers' scene caches then build each tank once) and ends on its fastest, shortest
    # swims (omega 28), so neither worker idles long at the end
    jobs = [(s, out, settings, params, render, max_duration_s, None) for s in specs]
    disable = (not sys.stderr.isatty()) if progress is None else (not progress)
    results: dict[str, dict] = {}
    bar = tqdm(total=len(jobs), desc="virtual tank", disable=disable)
    if workers > 1 and len(jobs) > 1:
        # fresh ("spawn") workers: a forked child inherits the state of the caller's
        # OpenCV/numba/encoder threads without the threads and can deadlock on their locks
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                 initializer=_init_worker) as pool:  # fmt: skip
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
                if r is None:  # a scene warm-up
                    continue
                results[r["trial_id"]] = r
                bar.update()
    else:
        for j in jobs:
            r = _make_trial_job(j)
            results[r["trial_id"]] = r
            bar.update()
    bar.close()
    effects = {tid: {k: v for k, v in r["effects"].items()} for tid, r in sorted(results.items())}
    atomic_write_json(out / "truth" / "effects.json", effects)
    folder = {
        "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
        "trials": {tid: {k: r[k] for k in ("tail_beat_frequency", "end_reason", "frames", "look")}
                   for tid, r in sorted(results.items())},
        "provenance": provenance(),
    }
    atomic_write_json(out / "truth" / "folder.json", folder)
    return folder


def folder_has_videos(path: str | os.PathLike) -> bool:
    """True when ``path`` holds at least one contract video."""
    p = Path(path)
    return p.is_dir() and any(f.suffix in (".mp4", ".avi", ".mkv") for f in p.iterdir())
