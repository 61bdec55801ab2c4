"""Blind benchmark of the gap diagnosis (``python -m pipeline.gap.bench``).

The virtual tank makes folders with one contract effect injected into every trial (7
effects x sizes 1, 2, 4 x seeds) and no-effect folders.  Each folder goes through the
pipeline's own steps WITHOUT its truth: states (state-space route: truth + measurement
errors drawn from the vision benchmark's error model, :func:`states_from_truth`; or,
with ``--video-route``, rendered video -> ``pipeline.vision`` -> ``pipeline.estimation``),
the base identification (:class:`GreyBoxIdentifier` on the folder's identification
trial), the diagnosis.  Only then is ``truth/effects.json`` read, to score.

Per folder 8 trials spanning the four builds and both xi (10 s each: the fish is in
steady swimming after ~3 s), so that the full grid (52 folders) fits in 60 min on 2
cores, folders in parallel processes (each process compiles the model kernels once).

Effect sizes are multiples of the noise floor (:func:`calibrate_sizes`): an effect of
size m changes Vx, Vy by m x the error model's velocity std RMS on the folder's
(noise-free) trials, so the grid scales with the error model the vision benchmark
measured.  The size is the *raw* change against the same coefficients; an effect that
a refit of the base coefficients can largely mimic (speed-dependent drag) leaves less
than that for the diagnosis to see.

The state-space states carry the measurement's own gait-locked lines
(:class:`~pipeline.synth.measurement.MeasurementErrorModel`, the vision benchmark's or the
default folder's typical ones; ``--no-lines`` for smooth noise alone), and each such
folder is diagnosed with the allowance of those lines, as a video folder is with its
calibration pass.

``--video-route`` (or ``--video-only``) adds every effect at 2x and 4x on two seeds
through rendered video (:data:`VIDEO_SEEDS`, :data:`VIDEO_SIZES`, :data:`VIDEO_PICKS`,
:data:`VIDEO_DURATION_S`; ``video_effects``: first-rank accuracy, gap closed, injected
size error), 14 clean video folders (``false_detections_video``), and a state-space twin
of each effect's first folder (``video_route`` compares the two routes' verdicts, gap
closed and fitted sizes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import atomic_write_csv, atomic_write_json, provenance, read_csv

#: 8 trials: every build at both xi, omegas spread over 18..28 (JN1 w28 xi70 identifies)
FULL_PICKS = (("JN1", 28, 70), ("JN1", 20, 10), ("JN2", 24, 70), ("JN2", 18, 10),
              ("JN3", 26, 10), ("JN3", 22, 70), ("JN4", 20, 70), ("JN4", 26, 10))
QUICK_PICKS = (("JN1", 28, 70), ("JN2", 20, 10), ("JN3", 24, 70), ("JN4", 26, 10),
               ("JN1", 22, 10))
#: effect sizes of the grid, as multiples of the noise floor (see :func:`calibrate_sizes`)
SIZES = (1.0, 2.0, 4.0)
#: the video route's folders (and their state-space twins): 4 trials each, as long as the
#: grid's trials (docs/decisions/gap-bench-video-route.md)
VIDEO_PICKS = QUICK_PICKS[:4]
VIDEO_DURATION_S = 10.0
#: the video route's effect folders: every effect at these sizes on these seeds
VIDEO_SEEDS = (0, 1)
VIDEO_SIZES = (2.0, 4.0)
#: clean folders through rendered video (false detections): seeds x looks, each folder's
#: four trials in one look, plus the variants below at seed 0 in alternating looks
CLEAN_VIDEO_SEEDS = 6
CLEAN_VIDEO_LOOKS = ("dark_on_light", "colour_on_blue")
CLEAN_VIDEO_VARIANTS = ("hard", "640x512")
#: synth ``size`` values at which each effect's RMS velocity change is simulated; the
#: size giving a wanted multiple of the noise floor is interpolated between them
CALIBRATION_SIZES = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
#: largest synth size the grid injects (the diagnosis fits sizes up to
#: pipeline.model.effects.DEFAULT_SIZE_BOUNDS)
MAX_SYNTH_SIZE = 16.0


def _effects():
    from pipeline.gap.diagnose import CONTRACT_EFFECTS

    return CONTRACT_EFFECTS


def folder_grid(quick: bool = False, seeds: int = 2, n_null: int = 10,
                effects: Sequence[str] | None = None) -> list[dict]:
    """The benchmark's folders: effect x size x seed, then the no-effect folders."""
    effects = list(effects or _effects())
    if quick:
        grid = [{"effect": e, "size": 4.0, "seed": 0} for e in effects]
        grid += [{"effect": None, "size": 0.0, "seed": s} for s in range(min(n_null, 2))]
        return grid
    grid = [{"effect": e, "size": z, "seed": s} for e in effects for z in SIZES
            for s in range(seeds)]
    grid += [{"effect": None, "size": 0.0, "seed": s} for s in range(n_null)]
    return grid


def make_specs(effect: str | None, size: float, seed: int, picks=FULL_PICKS):
    from pipeline.synth.trials import EffectSpec, TrialSpec, trial_id

    eff = (EffectSpec(effect, size),) if effect else ()
    # deterministic, distinct per (effect, seed): seeds of the trials (noise, waves, f)
    base = 7919 * (seed + 1)
    tag = sum(map(ord, effect or "none"))
    return [TrialSpec(trial_id=trial_id(j, w, x), joint=j, omega=float(w), xi_deg=float(x),
                      seed=base + 101 * tag + k, effects=eff,
                      look="dark_on_light" if k % 2 == 0 else "colour_on_blue")
            for k, (j, w, x) in enumerate(picks)]


def _observed_truth(folder: Path, spec, truth, settings):
    """The truth as the camera sees it: a lens error maps true positions through the true
    lens and back through the sidecar's (wrong) one -- the state-space route's stand-in
    for rendering; velocities get the derivative of the position error."""
    eff = next((e for e in spec.effects if e.name == "camera_distortion"), None)
    if eff is None:
        return truth
    from pipeline.camera import CameraModel
    from pipeline.contract import load_sidecar

    side = load_sidecar(folder / f"{spec.trial_id}.json")
    assumed = CameraModel.from_sidecar(side)
    effect = eff.build()
    effect.cameras = (settings.camera(), assumed)
    obs = effect.observe(truth)
    t = truth.t.to_numpy(float)
    for p, v in (("x0", "vx"), ("y0", "vy")):
        obs[v] = truth[v].to_numpy() + np.gradient(obs[p].to_numpy() - truth[p].to_numpy(), t)
    return obs


def effect_rms(effect: str, sizes: Sequence[float], picks=FULL_PICKS,
               duration: float = 10.0, seed: int = 0) -> list[float]:
    """RMS change (m/s) of Vx, Vy that ``effect`` at each synth size makes on the grid's
    trials, as the states see it (a lens error: through the camera), against the same
    trials (same seeds: same frequency scatter, start, waves) at size 0.

    Noise-free truth only (no rendering): a few seconds per effect.
    """
    from pipeline.synth.generate import RenderSettings, make_folder

    settings = RenderSettings()
    work = Path(tempfile.mkdtemp(prefix="gapcal_"))
    try:
        def observed(size: float) -> dict[str, Any]:
            specs = make_specs(effect, size, seed, picks)
            d = work / f"s{size:g}"
            make_folder(specs, d, settings=settings, workers=1, render=False, progress=False,
                        max_duration_s=duration)
            return {s.trial_id: _observed_truth(d, s, read_csv(d / "truth" / f"{s.trial_id}.csv"),
                                                settings) for s in specs}

        ref = observed(0.0)
        out = []
        for z in sizes:
            obs = observed(float(z))
            sq, n = 0.0, 0
            for tid, tr in obs.items():
                m = min(len(tr), len(ref[tid]))  # a wall may end a trial earlier
                for c in ("vx", "vy"):
                    dv = tr[c].to_numpy()[:m] - ref[tid][c].to_numpy()[:m]
                    sq += float(dv @ dv)
                    n += m
            out.append(math.sqrt(sq / max(n, 1)))
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _calibration_job(args) -> tuple[str, list[float]]:
    effect, picks, duration = args
    return effect, effect_rms(effect, CALIBRATION_SIZES, picks, duration)


def calibrate_sizes(noise_floor: float, multiples: Sequence[float] = SIZES, *,
                    picks=FULL_PICKS, duration: float = 10.0,
                    effects: Sequence[str] | None = None, workers: int = 2
                    ) -> dict[str, dict[str, Any]]:
    """Synth sizes that make each effect ``multiple`` x the noise floor.

    The grid's sizes are multiples of the noise floor (the velocity std of the
    measurement error model): an effect of multiple m changes Vx, Vy by m x noise floor
    RMS on the folder's trials.  The effect's RMS change is simulated at
    :data:`CALIBRATION_SIZES` and the synth size interpolated (log-log, monotone part);
    an effect that cannot reach m x floor within :data:`MAX_SYNTH_SIZE` is injected at
    that size and flagged ``saturated``.

    Returns
    -------
    dict
        effect -> {"rms_at_size": {size: m/s}, "synth_size": {multiple: size},
        "saturated": [multiples]}
    """
    effects = list(effects or _effects())
    jobs = [(e, picks, duration) for e in effects]
    if workers > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            curves = dict(pool.map(_calibration_job, jobs))
    else:
        curves = dict(map(_calibration_job, jobs))
    out = {}
    for e in effects:
        z = np.asarray(CALIBRATION_SIZES, float)
        r = np.maximum.accumulate(np.maximum(np.asarray(curves[e], float), 1e-12))
        sizes, sat = {}, []
        for m in multiples:
            target = m * noise_floor
            if target >= r[-1]:
                sizes[f"{m:g}"] = float(min(z[-1], MAX_SYNTH_SIZE))
                sat.append(m)
            elif target <= r[0]:
                sizes[f"{m:g}"] = float(z[0] * target / r[0])  # linear below the grid
            else:
                sizes[f"{m:g}"] = float(np.exp(np.interp(np.log(target), np.log(r), np.log(z))))
        out[e] = {"rms_at_size": {f"{a:g}": float(b) for a, b in zip(z, curves[e], strict=True)},
                  "synth_size": sizes, "saturated": sat}
    return out


def _state_space_states(folder: Path, specs, error_model, settings=None) -> Path:
    from pipeline.synth.generate import RenderSettings
    from pipeline.synth.measurement import states_from_truth

    settings = settings or RenderSettings()
    states = folder / "states"
    for k, s in enumerate(specs):
        truth = _observed_truth(folder, s, read_csv(folder / "truth" / f"{s.trial_id}.csv"),
                                settings)
        st = states_from_truth(truth, model=error_model, seed=s.seed + 17 * k)
        atomic_write_csv(states / f"{s.trial_id}.csv", st)
    return states


def video_states(folder: Path) -> Path:
    """Rendered video -> tracks -> states with the pipeline's own stages (subprocesses)."""
    py = sys.executable
    tracks, states = folder / "tracks", folder / "states"
    for cmd in ([py, "-m", "pipeline.vision", "--videos", str(folder), "--out", str(tracks)],
                [py, "-m", "pipeline.estimation", "--tracks", str(tracks), "--videos",
                 str(folder), "--out", str(states)]):
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode not in (0, 1) or not any(states.glob("*.csv")) and "estimation" in cmd[2]:
            raise RuntimeError(f"{' '.join(cmd[1:3])} failed: {r.stderr.strip()[-300:]}")
    return states


def _score_size_and_coefficients(res: dict[str, Any], job: dict, d: dict[str, Any],
                                 by: dict[str, dict], true_sizes: list[float],
                                 published: dict[str, float]) -> None:
    """Add the fitted size's and the refitted coefficients' errors against the truth."""
    from pipeline.model.params import FishParams

    truth_coefs = FishParams().hydro.values("identified")
    if job["effect"]:
        tr = by.get(job["effect"])
        res["true_size"] = float(np.mean(true_sizes)) if true_sizes else job["size"]
        if tr is not None:
            res["gap_closed_true"] = tr["gap_closed"]
            size = tr["params"].get("size")
            res["fitted_size"] = size
            if size is not None and res["true_size"] > 0:
                res["size_rel_error"] = abs(size - res["true_size"]) / res["true_size"]
            coefs = tr["params"].get("coefficients") or d["null"]["coefficients"]
        else:
            coefs = d["null"]["coefficients"]
    else:
        coefs = d["null"]["coefficients"]
    res["base_coef_rel_error"] = {k: abs(coefs[k] - truth_coefs[k]) / abs(truth_coefs[k])
                                  for k in d["refit_coefficients"]}
    res["published_coef_rel_error"] = {
        k: abs(published[k] - truth_coefs[k]) / abs(truth_coefs[k])
        for k in d["refit_coefficients"]}


def variant_settings(variant: str | None):
    """Render settings of a video folder: the default camera, the hard variant
    (:data:`pipeline.synth.generate.HARD`: 640x512, 25 fps, noise, blur) or 640x512."""
    from pipeline.synth.generate import HARD, RenderSettings

    if variant in (None, "default"):
        return RenderSettings()
    if variant == "hard":
        return HARD
    if variant == "640x512":
        return RenderSettings(width=640, height=512)
    raise ValueError(f"unknown video variant {variant!r}; known: default, hard, 640x512")


def measurement_floors(variants: Sequence[str], *, workers: int = 2,
                       tmp: str | None = None) -> dict[str, dict[str, Any]]:
    """The measurement calibration (:mod:`pipeline.gap.measurement_floor`) of each video
    variant's folders.

    The pass reads a folder's sidecars and frame size only, and every video folder of a
    variant has the same ones (the same camera and :data:`VIDEO_PICKS`), so one pass per
    variant is the pass each of its folders would run.  Made from sidecars alone
    (``render=False``), before the folders.
    """
    from pipeline.gap.measurement_floor import measurement_floor
    from pipeline.synth.generate import make_folder

    out = {}
    for v in variants:
        settings = variant_settings(v)
        work = Path(tempfile.mkdtemp(prefix="gapfloor_", dir=tmp))
        try:
            make_folder(make_specs(None, 0.0, 0, VIDEO_PICKS), work, settings=settings,
                        workers=1, render=False, progress=False,
                        max_duration_s=VIDEO_DURATION_S)
            rec = measurement_floor(work, workers=workers,
                                    frame_size=(settings.width, settings.height))
        finally:
            shutil.rmtree(work, ignore_errors=True)
        out[v] = {"allowance": rec["allowance"], "allowance_rule": rec["allowance_rule"],
                  "statistics": rec["statistics"], "seconds": rec["seconds"],
                  "n_usable": rec["n_usable"], "source": f"bench calibration ({v})",
                  "left_out": {t: r.get("error") or r["left_out"] for t, r in rec["trials"].items()
                               if "error" in r or "left_out" in r}}
    return out


def _ordered(jobs: list[dict]) -> list[dict]:
    """Video folders first, in rounds that each hold every effect at one seed and size
    and a share of the clean folders, so that the figures of a run cut short (the
    ``.partial.json`` file) are balanced; then the state-space folders, large effects
    first (a better packing on 2 workers)."""
    video = [j for j in jobs if j.get("route") == "video"]
    rounds = sorted({(j["seed"], j["size"]) for j in video if j["effect"]})
    clean = [j for j in video if not j["effect"]]
    n = max(len(rounds), 1)

    def key(j: dict) -> tuple:
        if j.get("route") != "video":
            return (1, -j["size"], 0)
        if j["effect"]:
            return (0, rounds.index((j["seed"], j["size"])), 1)
        return (0, clean.index(j) * n // max(len(clean), 1), 0)

    return sorted(jobs, key=key)


def _cached_floors(cache: str | None, variants: Sequence[str], workers: int
                   ) -> dict[str, dict[str, Any]]:
    """:func:`measurement_floors` of ``variants``, read from / added to ``cache`` (a JSON
    file; None: no cache).  The pass depends only on the variant's camera and
    :data:`VIDEO_PICKS`, so a rerun of the bench at the same code may reuse it."""
    path = Path(cache) if cache else None
    have = json.loads(path.read_text()) if path and path.is_file() else {}
    missing = [v for v in variants if v not in have]
    if missing:
        have.update(measurement_floors(missing, workers=workers))
        if path:
            atomic_write_json(path, have)
    return {v: have[v] for v in variants}


def clean_video_jobs(seeds: int = CLEAN_VIDEO_SEEDS,
                     variants: Sequence[str] = CLEAN_VIDEO_VARIANTS,
                     looks: Sequence[str] = CLEAN_VIDEO_LOOKS) -> list[dict]:
    """The clean video folders: seeds x looks (default camera), then each variant once."""
    jobs = [{"effect": None, "size": 0.0, "seed": s, "route": "video", "clean_video": True,
             "look": lk, "variant": "default"} for s in range(seeds) for lk in looks]
    jobs += [{"effect": None, "size": 0.0, "seed": 0, "route": "video", "clean_video": True,
              "look": None, "variant": v} for v in variants]
    return jobs


def video_effect_jobs(effects: Sequence[str], *, seeds: Sequence[int] = VIDEO_SEEDS,
                      sizes: Sequence[float] = VIDEO_SIZES) -> list[dict]:
    """Every effect at every size and seed through rendered video (scored as the video
    route's figures), and a state-space twin of the same trials for the first seed at
    the first size, and of one clean folder (the routes' agreement)."""
    jobs = [{"effect": e, "size": float(z), "seed": int(s), "route": "video",
             "pair": (s == seeds[0] and z == sizes[0])}
            for e in effects for s in seeds for z in sizes]
    jobs += [{"effect": e, "size": float(sizes[0]), "seed": int(seeds[0]), "pair": True}
             for e in effects]
    jobs += [{"effect": None, "size": 0.0, "seed": int(seeds[0]), "route": "video",
              "pair": True},
             {"effect": None, "size": 0.0, "seed": int(seeds[0]), "pair": True}]
    return jobs


def run_folder(job: dict) -> dict[str, Any]:
    """Generate, identify, diagnose (blind), then score one folder."""
    from pipeline.gap.diagnose import summarise
    from pipeline.identification import GreyBoxIdentifier, load_experiments, select_identification
    from pipeline.identification.options import FitOptions
    from pipeline.synth.generate import make_folder
    from pipeline.synth.measurement import MeasurementErrorModel

    t0 = time.perf_counter()
    if job.get("route") == "video" or job.get("pair"):  # a video folder or its state-space twin
        picks, duration = VIDEO_PICKS, VIDEO_DURATION_S
    else:
        picks, duration = (QUICK_PICKS if job.get("quick") else FULL_PICKS), job["duration"]
    # job["size"] is the multiple of the noise floor, job["synth_size"] the synth knob
    specs = make_specs(job["effect"], job.get("synth_size", job["size"]), job["seed"], picks)
    if job.get("look"):  # a clean video folder in one look
        specs = [dataclasses.replace(s, look=job["look"]) for s in specs]
    work = Path(tempfile.mkdtemp(prefix="gapbench_", dir=job.get("tmp")))
    try:
        video = job.get("route") == "video"
        # the video route renders like the default set, whose vision benchmark gave the
        # error model the state-space twins draw from (docs/decisions/gap-bench-video-route.md);
        # a clean video folder may be a variant (hard, 640x512)
        settings = variant_settings(job.get("variant"))
        make_folder(specs, work, settings=settings, workers=1, render=video, progress=False,
                    max_duration_s=duration)
        t_gen = time.perf_counter() - t0
        if video:
            states = video_states(work)
            # a video folder is diagnosed as the pipeline does: with its measurement floor
            lines = (job.get("measurement_floors") or {}).get(job.get("variant") or "default")
        else:
            em = dict(job["error_model"])  # read once by main: a rewrite mid-run is ignored
            em["velocity_bias"] = tuple(em["velocity_bias"])
            model = MeasurementErrorModel(**em)
            states = _state_space_states(work, specs, model, settings)
            # the drawn lines' own allowance: what a calibration of this measurement finds
            lines = model.line_allowance()
        # ---- blind part: only sidecars and states from here to the scoring
        exps, errors = load_experiments(states, work)
        ident, _ = select_identification(exps)
        t1 = time.perf_counter()
        base = GreyBoxIdentifier(FitOptions(max_nfev=job["base_nfev"])).fit(ident)
        t_base = time.perf_counter() - t1
        from pipeline.gap.diagnose import diagnose
        from pipeline.gap.options import GapOptions

        opts = GapOptions.from_dict({"fit": {"max_nfev": job["max_nfev"],
                                             "max_nfev_null": job["max_nfev_null"]},
                                     "verdict": {"n_boot": job["n_boot"]},
                                     "where": {"run": False}}, source="bench job")
        d = diagnose(exps, base.coefficients_, base_identifiable=base.report_["identifiable"],
                     options=opts, workers=1, measurement_lines=lines)
        objs = d.pop("_objects")
        if job.get("keep"):
            # a kept folder keeps its fitted library too: a changed verdict rule can then
            # be re-scored on it (pipeline.gap.diagnose.summarise) without refitting
            import pickle

            (work / "diagnosis_objects.pkl").write_bytes(pickle.dumps(objs))
        # leave-one-effect-out: the same fitted library without the true effect
        loeo = None
        # the same fitted library scored without the measurement floor: what it changes
        verdict_std_only = None
        if lines is not None:
            ctx0 = dataclasses.replace(objs["context"], measurement_lines=None)
            d0 = summarise(objs["candidates"], ctx0)
            d0.pop("_rho", None)
            verdict_std_only = d0["verdict"]["effect"]
        if job["effect"]:
            dl = summarise(objs["candidates"], objs["context"], exclude=[job["effect"]])
            dl.pop("_rho", None)
            loeo = {"verdict": dl["verdict"]["effect"],
                    "named_first": dl["named_ranking"][0] if dl["named_ranking"] else None}
        # ---- scoring: truth read only now
        truth_effects = json.loads((work / "truth" / "effects.json").read_text())
        true_sizes = [v[job["effect"]]["size"] for v in truth_effects.values()
                      if job["effect"] and job["effect"] in v]
        by = {r["effect"]: r for r in d["ranking"]}
        res: dict[str, Any] = {
            **{k: job[k] for k in ("effect", "size", "seed")},
            "synth_size": job.get("synth_size", job["size"]),
            "route": job.get("route", "state_space"),
            "pair": bool(job.get("pair")),
            "clean_video": bool(job.get("clean_video")),
            "look": job.get("look"), "variant": job.get("variant"),
            "measurement_floor_used": d["noise_floor"]["measurement_lines"]["used"],
            "verdict_without_measurement_floor": verdict_std_only,
            "catch_all_features": next((r["params"].get("features") for r in d["ranking"]
                                        if r["effect"] == "catch_all"), None),
            "n_trials": len(exps),
            "verdict": d["verdict"]["effect"],
            "confidence": d["verdict"]["confidence"],
            "named_ranking": d["named_ranking"],
            "ranking": [r["effect"] for r in d["ranking"]],
            "loeo": loeo,
            "null_heldout_rmse": d["null"]["heldout_rmse"]["combined"],
            "noise_floor": d["noise_floor"]["pooled"]["combined"],
            "published_rmse": d["baseline"]["rmse"]["combined"],
            "refit": d["refit_coefficients"],
            "errors": [str(e) for e in errors],  # TrialFailure -> "<id>: failed: <stage>: <why>"
            "seconds": {"total": time.perf_counter() - t0, "generate": t_gen,
                        "base_identification": t_base, "diagnosis": d["seconds"]},
        }
        _score_size_and_coefficients(res, job, d, by, true_sizes, base.coefficients_)
        return res
    finally:
        if not job.get("keep"):
            shutil.rmtree(work, ignore_errors=True)


def score(results: list[dict]) -> dict[str, Any]:
    """Benchmark figures from per-folder results."""
    eff = [r for r in results if r["effect"]]
    ge2 = [r for r in eff if r["size"] >= 2]
    nulls = [r for r in results if not r["effect"]]

    def frac(xs):
        return float(np.mean(xs)) if xs else math.nan

    def med(xs):
        xs = [x for x in xs if x is not None and math.isfinite(x)]
        return float(np.median(xs)) if xs else math.nan

    labels = [*_effects(), "none", "unknown"]
    confusion = {t: dict.fromkeys(labels, 0) for t in [*_effects(), "none"]}
    for r in results:
        confusion[r["effect"] or "none"][r["verdict"]] += 1
    per_size = {}
    for z in sorted({r["size"] for r in eff}):
        rs = [r for r in eff if r["size"] == z]
        per_size[f"{z:g}"] = {"verdict_accuracy": frac([r["verdict"] == r["effect"] for r in rs]),
                              "top2": frac([r["effect"] in r["named_ranking"][:2] for r in rs]),
                              "n": len(rs)}
    per_effect = {}
    for e in _effects():
        rs = [r for r in ge2 if r["effect"] == e]
        per_effect[e] = {"verdict_accuracy_ge2x": frac([r["verdict"] == e for r in rs]),
                         "gap_closed_median": med([r.get("gap_closed_true") for r in rs]),
                         "size_rel_error_median": med([r.get("size_rel_error") for r in rs]),
                         "n": len(rs)}
    coef_err = [v for r in ge2 for v in r["base_coef_rel_error"].values()]
    pub_err = [v for r in ge2 for v in r["published_coef_rel_error"].values()]
    loeo = [r["loeo"]["verdict"] for r in ge2 if r.get("loeo")]
    fd = sum(r["verdict"] != "none" for r in nulls)
    times = [r["seconds"]["total"] for r in results]
    return {
        "first_rank_accuracy_ge2x": frac([r["verdict"] == r["effect"] for r in ge2]),
        "named_first_rank_accuracy_ge2x": frac([r["named_ranking"][:1] == [r["effect"]]
                                                for r in ge2]),
        "top2_accuracy_ge2x": frac([r["effect"] in r["named_ranking"][:2] for r in ge2]),
        "false_detections": {"count": int(fd), "folders": len(nulls),
                             "rate": fd / len(nulls) if nulls else math.nan,
                             "per_15": 15 * fd / len(nulls) if nulls else math.nan},
        "gap_closed_median": med([r.get("gap_closed_true") for r in ge2]),
        "injected_param_rel_error_median": med([r.get("size_rel_error") for r in ge2]),
        "base_coef_rel_error_median": med(coef_err),
        "published_coef_rel_error_median": med(pub_err),
        "leave_one_effect_out": {
            "unknown_rate": frac([v == "unknown" for v in loeo]),
            "none_rate": frac([v == "none" for v in loeo]),
            "verdicts": {v: loeo.count(v) for v in sorted(set(loeo))}, "n": len(loeo)},
        "confusion_matrix": confusion,
        "per_size": per_size,
        "per_effect_ge2x": per_effect,
        "seconds_per_folder_median": med(times),
        "goals": {"first_rank_accuracy_ge2x": ">= 0.80", "top2_accuracy_ge2x": ">= 0.95",
                  "false_detections": "<= 2 per 15", "gap_closed_median": ">= 0.5",
                  "injected_param_rel_error_median": "<= 0.25",
                  "leave_one_effect_out.unknown_rate": ">= 0.70"},
    }


def score_clean_video(results: list[dict]) -> dict[str, Any]:
    """False detections on the clean video folders (any verdict but "none")."""
    rows = [r for r in results if r.get("clean_video")]
    fd = [r for r in rows if r["verdict"] != "none"]
    fd0 = [r for r in rows if r.get("verdict_without_measurement_floor") not in (None, "none")]
    return {"count": len(fd), "folders": len(rows),
            "rate": len(fd) / len(rows) if rows else math.nan,
            "count_without_measurement_floor": len(fd0),
            "goal": "<= 1 of 12",
            "per_folder": [{k: r.get(k) for k in (
                "seed", "look", "variant", "verdict", "confidence",
                "verdict_without_measurement_floor", "catch_all_features",
                "null_heldout_rmse", "noise_floor", "n_trials", "errors")}
                | {"seconds": r["seconds"]["total"]} for r in rows]}


def score_video_effects(results: list[dict]) -> dict[str, Any]:
    """The video route's figures: every effect folder rendered, tracked and diagnosed."""
    rows = [r for r in results if r["route"] == "video" and r["effect"]
            and not r.get("clean_video")]
    ge2 = [r for r in rows if r["size"] >= 2]

    def frac(xs):
        return float(np.mean(xs)) if xs else None

    def med(xs):
        xs = [x for x in xs if x is not None and math.isfinite(x)]
        return float(np.median(xs)) if xs else None

    size_err = [r.get("size_rel_error") for r in ge2]
    per_effect = {e: {"verdicts": {f"x{r['size']:g} seed {r['seed']}": r["verdict"]
                                   for r in ge2 if r["effect"] == e},
                      "gap_closed": [r.get("gap_closed_true") for r in ge2 if r["effect"] == e],
                      "size_rel_error": [r.get("size_rel_error") for r in ge2
                                         if r["effect"] == e]}
                  for e in sorted({r["effect"] for r in ge2})}
    return {"first_rank_accuracy_video_ge2x": frac([r["verdict"] == r["effect"] for r in ge2]),
            "top2_accuracy_video_ge2x": frac([r["effect"] in r["named_ranking"][:2]
                                              for r in ge2]),
            "gap_closed_median_video": med([r.get("gap_closed_true") for r in ge2]),
            "injected_size_rel_error_median_video": med(size_err),
            "injected_size_within_25pct_video": frac([e is not None and e <= 0.25
                                                      for e in size_err]),
            "per_size": {f"{z:g}": frac([r["verdict"] == r["effect"] for r in ge2
                                         if r["size"] == z])
                         for z in sorted({r["size"] for r in ge2})},
            "per_effect": per_effect, "n_folders": len(ge2),
            "goals": {"first_rank_accuracy_video_ge2x": ">= 0.85",
                      "gap_closed_median_video": ">= 0.5",
                      "injected_size_rel_error_median_video": "<= 0.25"}}


def _routes_agree(results: list[dict]) -> dict[str, Any]:
    vid = {(r["effect"], r["size"], r["seed"]): r for r in results
           if r["route"] == "video" and r.get("pair")}
    rows = []
    for key, v in vid.items():
        s = next((r for r in results if r["route"] == "state_space" and r.get("pair")
                  and (r["effect"], r["size"], r["seed"]) == key), None)
        if s is None:
            continue
        rows.append({"effect": key[0], "size": key[1], "seed": key[2],
                     "verdict_state_space": s["verdict"], "verdict_video": v["verdict"],
                     "gap_closed_state_space": s.get("gap_closed_true"),
                     "gap_closed_video": v.get("gap_closed_true"),
                     "fitted_size_state_space": s.get("fitted_size"),
                     "fitted_size_video": v.get("fitted_size"),
                     "true_size": v.get("true_size"),
                     "noise_floor_state_space": s["noise_floor"],
                     "noise_floor_video": v["noise_floor"],
                     "named_first_state_space": (s["named_ranking"] or [None])[0],
                     "named_first_video": (v["named_ranking"] or [None])[0],
                     "verdict_correct_state_space": s["verdict"] == (s["effect"] or "none"),
                     "verdict_correct_video": v["verdict"] == (v["effect"] or "none"),
                     "seconds_video": v["seconds"]["total"]})
    return {"pairs": rows,
            "verdict_agreement": (float(np.mean([r["verdict_state_space"] == r["verdict_video"]
                                                 for r in rows])) if rows else None),
            "named_first_agreement": (float(np.mean([r["named_first_state_space"]
                                                     == r["named_first_video"]
                                                     for r in rows])) if rows else None),
            "verdict_accuracy_state_space": (float(np.mean([r["verdict_correct_state_space"]
                                                            for r in rows])) if rows else None),
            "verdict_accuracy_video": (float(np.mean([r["verdict_correct_video"]
                                                      for r in rows])) if rows else None),
            "trials_per_folder": len(VIDEO_PICKS), "trial_duration_s": VIDEO_DURATION_S}


def _loadavg() -> list[float] | None:
    # the machine is shared: the wall time means little without the load it ran under
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m pipeline.gap.bench",
                                 description="Blind benchmark of the gap diagnosis.")
    ap.add_argument("--out", default="results/bench/gap.json")
    ap.add_argument("--quick", action="store_true", help="reduced grid (tests, minutes)")
    ap.add_argument("--workers", type=int, default=2, help="folders in parallel")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per effect and size")
    ap.add_argument("--null-folders", type=int, default=10)
    ap.add_argument("--effects", nargs="*", default=None, choices=list(_effects()),
                    help="restrict the grid to these effects (partial reruns)")
    ap.add_argument("--duration", type=float, default=None, help="trial length, s")
    ap.add_argument("--error-model", default="results/bench/vision.json",
                    help="vision benchmark JSON with the measurement error model")
    ap.add_argument("--video-route", action="store_true",
                    help="also run one seed per effect at 2x through rendered video, "
                         "pipeline.vision and pipeline.estimation")
    ap.add_argument("--video-seeds", type=int, nargs="+", default=list(VIDEO_SEEDS),
                    help="seeds of the video route's effect folders")
    ap.add_argument("--video-sizes", type=float, nargs="+", default=list(VIDEO_SIZES),
                    help="effect sizes (multiples of the noise floor) of the video route")
    ap.add_argument("--no-lines", action="store_true",
                    help="state-space states without the measurement's gait-locked lines "
                         "(smooth noise only, as before issue 22)")
    ap.add_argument("--video-only", action="store_true",
                    help="with --video-route: only the video folders and their "
                         "state-space twins")
    ap.add_argument("--clean-video", type=int, default=None, metavar="SEEDS",
                    help=f"clean folders through rendered video: SEEDS seeds x both looks "
                         f"plus the variants (default {CLEAN_VIDEO_SEEDS} with --video-route "
                         "or --video-only, else 0) -> false_detections_video")
    ap.add_argument("--clean-video-only", action="store_true",
                    help="only the clean video folders (no effect folders)")
    ap.add_argument("--clean-looks", nargs="*", default=list(CLEAN_VIDEO_LOOKS),
                    choices=list(CLEAN_VIDEO_LOOKS), help="looks of the clean video folders")
    ap.add_argument("--clean-variants", nargs="*", default=list(CLEAN_VIDEO_VARIANTS),
                    choices=list(CLEAN_VIDEO_VARIANTS),
                    help="variant clean video folders (seed 0, looks alternated)")
    ap.add_argument("--floors-cache", default=None, metavar="JSON",
                    help="read the video variants' measurement floors from this file, and "
                         "write the ones it lacks into it (reruns at the same code)")
    ap.add_argument("--keep", action="store_true", help=(
        "keep the generated folders (with diagnosis_objects.pkl, the fitted library)"))
    return ap


def _merge_video_route(path: str, out: dict[str, Any], results: list[dict],
                       failures: list[dict], prov: dict, load_start) -> bool:
    """Add a video-only run's section to the grid's file (True) if it has one.

    The video route runs as its own invocation (so the grid and it each stay inside the
    time budget): it adds its section to the grid's file rather than replace it.
    """
    merged = {}
    if Path(path).is_file():
        try:
            merged = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError):
            merged = {}
    if merged.get("folders"):
        vr = dict(out["video_route"] or {})
        vr.update(wall_time_s=out["wall_time_s"], load_average_start=load_start,
                  load_average_end=out["load_average_end"], failures=failures,
                  provenance=prov)
        if out.get("video_route") is not None and out["video_route"].get("pairs"):
            merged["video_route"] = vr
            merged["video_route_folders"] = [r for r in results if not r.get("clean_video")]
        if out.get("video_effects") is not None:
            merged["video_effects"] = out["video_effects"]
        if out.get("false_detections_video") is not None:
            merged["false_detections_video"] = out["false_detections_video"]
            merged["clean_video_folders"] = [r for r in results if r.get("clean_video")]
        merged["measurement_floors"] = out["measurement_floors"]
        atomic_write_json(path, merged)
        print(f"{path}: video route added to the grid's results; verdict agreement "
              f"{vr.get('verdict_agreement')}")
        return True
    return False


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    t0 = time.perf_counter()
    load_start = _loadavg()
    duration = args.duration or (6.0 if args.quick else 10.0)
    from pipeline.synth.measurement import TYPICAL_LINES_MM_S, MeasurementErrorModel

    # the state-space states carry the measurement's gait-locked lines: the vision
    # benchmark's, or the default folder's typical ones
    model = MeasurementErrorModel.from_bench(
        args.error_model, default_lines=None if args.no_lines else TYPICAL_LINES_MM_S)
    if args.no_lines:
        model = dataclasses.replace(model, harmonic_lines_mm_s=None)
    # hashed now: the error model file may be rewritten while the grid runs
    prov = provenance([args.error_model], error_model=args.error_model)
    common = {"duration": duration, "error_model": model.to_dict(), "quick": args.quick,
              "base_nfev": 12 if args.quick else 25, "max_nfev": 4 if args.quick else 5,
              "max_nfev_null": 6 if args.quick else 10, "n_boot": 200, "keep": args.keep}
    picks = QUICK_PICKS if args.quick else FULL_PICKS
    effects = list(args.effects or _effects())
    grid = folder_grid(args.quick, args.seeds, args.null_folders, effects)
    if args.video_only or args.clean_video_only:
        grid = []
    if (args.video_route or args.video_only) and not args.clean_video_only:
        # one seed per effect at 2x (and one clean folder) through rendered video, each
        # with a state-space twin of the same trials (VIDEO_PICKS, same seeds and synth
        # size): the pairs show whether the two routes agree; they are not scored with
        # the grid
        grid += video_effect_jobs(effects, seeds=args.video_seeds, sizes=args.video_sizes)
    n_clean = (args.clean_video if args.clean_video is not None else
               CLEAN_VIDEO_SEEDS if (args.video_route or args.video_only
                                     or args.clean_video_only) else 0)
    grid += clean_video_jobs(n_clean, args.clean_variants, args.clean_looks) if n_clean else []
    # the video folders' measurement floors: one calibration pass per camera variant
    t_floor = time.perf_counter()
    variants = sorted({g.get("variant") or "default" for g in grid if g.get("route") == "video"})
    floors = _cached_floors(args.floors_cache, variants, args.workers)
    t_floor = time.perf_counter() - t_floor
    common["measurement_floors"] = floors
    # effect sizes are multiples of the noise floor: calibrated once per effect on the
    # grid's trials (noise-free truth, seconds)
    t_cal = time.perf_counter()
    calibration = calibrate_sizes(model.velocity_std, sorted({g["size"] for g in grid
                                                              if g["effect"]}),
                                  picks=picks, duration=duration,
                                  effects=sorted({g["effect"] for g in grid if g["effect"]}),
                                  workers=args.workers)
    t_cal = time.perf_counter() - t_cal
    jobs = []
    for g in grid:
        z = calibration[g["effect"]]["synth_size"][f"{g['size']:g}"] if g["effect"] else 0.0
        jobs.append({**g, **common, "synth_size": z})
    jobs = _ordered(jobs)
    partial = Path(f"{args.out}.partial.json")
    results, failures = [], []
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        futs = {pool.submit(run_folder, j): j for j in jobs}
        for fut in as_completed(futs):
            j = futs[fut]
            try:
                r = fut.result()
                results.append(r)
                print(f"{r['route']:11s} {str(r['effect']):18s} x{r['size']:g} seed {r['seed']}: "
                      f"verdict {r['verdict']:18s} ({r['seconds']['total']:.0f} s)", flush=True)
                # the figures so far, for a long run read before its end
                atomic_write_json(partial, {
                    "complete": False, "n_done": len(results), "n_jobs": len(jobs),
                    "wall_time_s": time.perf_counter() - t0,
                    "video_effects": score_video_effects(results),
                    "false_detections_video": score_clean_video(results),
                    "folders": results})
            except Exception as exc:  # a failed folder is reported, not fatal
                failures.append({"job": {k: j[k] for k in ("effect", "size", "synth_size",
                                                           "seed")},
                                 "route": j.get("route", "state_space"), "error": repr(exc)})
                print(f"FAILED {j['effect']} x{j['size']} seed {j['seed']}: {exc!r}", flush=True)
    ss = [r for r in results if r["route"] == "state_space" and not r.get("pair")]
    out = {**score(ss), "wall_time_s": time.perf_counter() - t0,
           "error_model": model.to_dict(),
           "effect_size_definition": (
               "size = multiple of the noise floor: the injected effect changes Vx, Vy by "
               "size x error_model.velocity_std RMS on the folder's trials (noise-free, "
               "against the same trials without it); synth sizes in size_calibration"),
           "size_calibration": calibration, "calibration_seconds": t_cal,
           "load_average_start": load_start, "load_average_end": _loadavg(),
           "n_folders": len(results),
           "grid": "quick" if args.quick else "full", "trials_per_folder":
           len(QUICK_PICKS if args.quick else FULL_PICKS), "trial_duration_s": duration,
           "workers": args.workers, "cpu_count": os.cpu_count(),
           "video_route": (_routes_agree(results) if args.video_route or args.video_only
                           else None),
           "false_detections_video": score_clean_video(results) if n_clean else None,
           "video_effects": (score_video_effects(results)
                             if any(r["route"] == "video" and r["effect"] for r in results)
                             else None),
           "measurement_floors": floors, "measurement_floor_seconds": t_floor,
           "failures": failures, "folders": results,
           "provenance": prov}
    if ((args.video_only or args.clean_video_only)
            and _merge_video_route(args.out, out, results, failures, prov, load_start)):
        return 0 if not failures else 1
    atomic_write_json(args.out, out)
    print(f"{args.out}: first-rank {out['first_rank_accuracy_ge2x']:.2f}, top-2 "
          f"{out['top2_accuracy_ge2x']:.2f}, false detections {out['false_detections']['count']}"
          f"/{out['false_detections']['folders']}, gap closed {out['gap_closed_median']:.2f}, "
          f"LOEO unknown {out['leave_one_effect_out']['unknown_rate']:.2f}; "
          f"{out['wall_time_s'] / 60:.1f} min")
    return 0 if not failures else 1


if __name__ == "__main__":
    from pipeline.io import run_main

    run_main(main)
