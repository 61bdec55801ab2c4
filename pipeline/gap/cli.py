"""``python -m pipeline.gap``: where the sim-to-real gap lies, which effect, how far it closes."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.cache import ResultCache, content_key, source_digest
from pipeline.identification.experiment import load_experiments
from pipeline.io import PipelineError, atomic_write_json, atomic_write_text, provenance, read_csv
from pipeline.model.params import HYDRO_NAMES, FishParams
from pipeline.options import add_options_arguments, options_from_args
from pipeline.robot import folder_params, require_robot
from pipeline.status import fitted_on_failed, left_out_line


def build_parser() -> argparse.ArgumentParser:
    from pipeline.gap.library import candidate_classes
    from pipeline.gap.options import GapOptions

    defaults = GapOptions()

    ap = argparse.ArgumentParser(
        prog="python -m pipeline.gap",
        description=(
            "Sim-to-real gap diagnosis: decompose the residuals of the identified model "
            "(where), fit a library of candidate unmodelled effects (the 7 contract effects, "
            "a null and a catch-all) with the base coefficients, rank them on held-out "
            "trials (which) and measure the gap closed (how far). Never reads truth/."),
    )
    ap.add_argument("--states", default="results/states", help="folder of <trial_id>.csv states")
    ap.add_argument("--videos", default="videos", help="folder of the sidecars")
    ap.add_argument("--params", default="results/identification/params.json",
                    help="identified coefficients (identification stage)")
    ap.add_argument("--out", default="results/gap", help="output folder")
    ap.add_argument("--workers", type=int, default=2, help="parallel candidate fits")
    ap.add_argument("--scheduler", default=None,
                    help="Dask scheduler address, 'serial' or 'inprocess' (pipeline.parallel)")
    ap.add_argument("--exclude-effect", action="append", default=[], metavar="NAME",
                    choices=list(candidate_classes()),
                    help="leave a candidate out of the library (repeatable; adds to the "
                         "options' library.exclude)")
    ap.add_argument("--max-nfev", type=int, default=None,
                    help=f"iteration cap of each effect fit (fit.max_nfev, default "
                         f"{defaults.fit.max_nfev})")
    ap.add_argument("--no-cache", action="store_true",
                    help="recompute even when the inputs' content is unchanged (the "
                         "diagnosis is cached under OUT/cache by the numbers it reads)")
    ap.add_argument("--max-trials", type=int, default=None, metavar="N",
                    help=("fit the candidates on at most N trials, a deterministic subset "
                          "stratified over build x xi with omegas spread; every other trial "
                          f"is scored held out (trials.max_trials, default "
                          f"{defaults.trials.max_trials}: about 2 min on 2 cores for 48 "
                          "trials; 0 = fit on all trials)"))
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    ap.add_argument("--bench", default=None, metavar="JSON",
                    help="blind-benchmark results summarised in the report section "
                         "(default: <out>/../bench/gap.json when it exists)")
    ap.add_argument("--model-params", default=None, help="model parameter file (JSON/YAML)")
    ap.add_argument("--measurement-floor", default=None, metavar="JSON",
                    help="the measurement chain's own gait-locked lines (python -m "
                         "pipeline.gap.measurement_floor; default: <out>/measurement_floor.json "
                         "when it exists; 'none': the estimation std alone)")
    ap.add_argument("-v", "--verbose", action="store_true")
    add_options_arguments(ap)
    return ap


def _resolve_options(args: argparse.Namespace):
    """The options file (or the defaults) with the explicit flags applied; None on
    ``--print-options``."""
    from pipeline.gap.library import candidate_classes
    from pipeline.gap.options import GapOptions

    opts = options_from_args(GapOptions, args)
    if opts is None:
        return None
    unknown = sorted(set(opts.library.exclude) - set(candidate_classes()))
    if unknown:
        raise PipelineError(f"{args.options}: library.exclude names unknown candidate(s) "
                            f"{unknown}; known: {sorted(candidate_classes())}")
    d = opts.to_dict()
    d["library"]["exclude"] = list(dict.fromkeys([*d["library"]["exclude"],
                                                  *args.exclude_effect]))
    if args.max_nfev is not None:
        d["fit"]["max_nfev"] = args.max_nfev
    if args.max_trials is not None:
        d["trials"]["max_trials"] = args.max_trials
    return GapOptions.from_dict(d, source="command line")


def _load_params(path: Path) -> tuple[dict[str, float], list[str]]:
    if not path.is_file():
        raise PipelineError(f"{path}: identified coefficients not found; run the "
                            "identification stage first (python -m pipeline.identification)")
    try:
        data = json.loads(path.read_text())
        coefs = {k: float(data["coefficients"][k]) for k in HYDRO_NAMES}
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise PipelineError(f"{path}: not an identification result ({type(exc).__name__}: "
                            f"{exc}); rerun the identification stage") from None
    ident = list((data.get("identifiability") or {}).get("identifiable") or [])
    return coefs, [k for k in ident if k in HYDRO_NAMES]


def _freq_prior(states_dir: Path, exps, nuisance) -> list[float]:
    # prior of the frequency correction: the estimation stage's f std when it reports
    # one (relative), floored at nuisance.freq_rel_std_min, else nuisance.freq_rel_std
    out = []
    for e in exps:
        sd = nuisance.freq_rel_std
        try:
            df = read_csv(states_dir / f"{e.trial_id}.csv")
            if "f_tail_std" in df:
                v = float(np.nanmedian(df.f_tail_std)) / e.tail_beat_frequency
                if np.isfinite(v) and v > 0:
                    sd = max(v, nuisance.freq_rel_std_min)
        except (OSError, ValueError):
            pass
        out.append(sd)
    return out


def _measurement_lines(args: argparse.Namespace, out: Path, opts) -> dict | None:
    """The measurement-floor record the diagnosis uses (None: the std alone)."""
    if args.measurement_floor == "none" or not opts.measurement.use_lines:
        return None
    path = (Path(args.measurement_floor) if args.measurement_floor
            else out / "measurement_floor.json")
    if not path.is_file():
        if args.measurement_floor:
            raise PipelineError(f"{path}: measurement floor not found; make it with python -m "
                                "pipeline.gap.measurement_floor --videos ... --out "
                                f"{path} (or pass --measurement-floor none)")
        return None
    try:
        rec = json.loads(path.read_text())
        if not isinstance(rec.get("allowance"), dict):
            raise ValueError("no 'allowance'")
    except (OSError, json.JSONDecodeError, ValueError, AttributeError) as exc:
        raise PipelineError(f"{path}: not a measurement floor ({exc}); rerun python -m "
                            "pipeline.gap.measurement_floor") from None
    return {"allowance": rec["allowance"], "allowance_rule": rec.get("allowance_rule"),
            "source": str(path)}


def _experiment_content(e) -> list:
    """What of an experiment the diagnosis reads (not its file times or headers)."""
    return [e.trial_id, e.joint, e.ks_gmm_per_deg, e.xi_deg, e.tail_beat_frequency,
            e.omega, list(e.initial_pose), e.t, e.outputs, e.stds, e.role, e.heading]


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s: %(message)s")
    out = Path(args.out)
    try:
        opts = _resolve_options(args)
        if opts is None:  # --print-options
            return 0
        require_robot(args.videos)  # the model needs a robot description
        coefs, ident = _load_params(Path(args.params))
        lines = _measurement_lines(args, out, opts)
        states = Path(args.states)
        if not states.is_dir() or not any(states.glob("*.csv")):
            raise PipelineError(f"{states}: no states (<trial_id>.csv); run the estimation "
                                "stage first (python -m pipeline.estimation)")
        exps, failures = load_experiments(states, args.videos)
        if failures:
            print(left_out_line("gap", failures, len(exps) + len(failures), args.videos,
                                states.parent), file=sys.stderr)
        if len(exps) < 2:
            raise PipelineError(f"{states}: {len(exps)} trial(s) passed ({len(failures)} "
                                f"failed); the diagnosis needs >= 2 (held-out trials)")
        fitted = json.loads(Path(args.params).read_text()).get("experiments", [])
        if stale := fitted_on_failed(fitted, failures):
            raise PipelineError(f"{args.params}: {stale}")
        # the folder's robot's links, CPG and builds (require_robot above refused a
        # generic body)
        params = folder_params(args.videos, FishParams.load(args.model_params)
                               if args.model_params else None)  # fmt: skip
        from pipeline.gap.diagnose import diagnose

        freq_prior = _freq_prior(states, exps, opts.nuisance)
        # the diagnosis is a pure function of the numbers below (workers and scheduler only
        # change where it runs): a rerun on unchanged content (a touched sidecar, states
        # rewritten with the same numbers) loads it instead of refitting every candidate
        cache = ResultCache(out / "cache", enabled=not args.no_cache)
        key = content_key(
            [_experiment_content(e) for e in exps], coefs, ident, opts.to_dict(), freq_prior,
            params, lines and lines["allowance"],
            source_digest("pipeline.gap", "pipeline.model", "pipeline.identification"))
        d = cache.get_or_compute(key, lambda: diagnose(
            exps, coefs, base_identifiable=ident, options=opts, freq_rel_std=freq_prior,
            params=params, workers=args.workers, scheduler=args.scheduler,
            measurement_lines=lines))
        if cache.hits:
            print(f"{out / 'cache'}: inputs unchanged, diagnosis reused (--no-cache to redo)",
                  file=sys.stderr)
    except (PipelineError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        # an earlier diagnosis would describe trials that may now fail
        for p in (out / "diagnosis.json", out / "report_section.md"):
            with contextlib.suppress(OSError):
                p.unlink(missing_ok=True)
        return 2
    figures: list[str] = []
    if not args.no_figures:
        from pipeline.gap.figures import make_figures

        figures = make_figures(d, out / "figures")
    d.pop("_objects")
    from pipeline.gap.report import report_section

    inputs = [Path(args.params)] + [states / f"{t}.csv" for t in d["trials"]]
    if lines:
        inputs.append(Path(lines["source"]))
    d["provenance"] = provenance(inputs, workers=args.workers, options=opts.to_dict())
    d["figures"] = [f"gap/figures/{f}" for f in figures]
    bench_path = Path(args.bench) if args.bench else out.parent / "bench" / "gap.json"
    bench = None
    if bench_path.is_file():
        try:
            bench = json.loads(bench_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            print(f"warning: {bench_path}: not read ({exc})", file=sys.stderr)
    atomic_write_text(out / "report_section.md", report_section(d, figures, bench=bench))
    atomic_write_json(out / "diagnosis.json", d)
    v = d["verdict"]
    print(f"{out / 'diagnosis.json'}: verdict {v['effect']} (gap closed "
          f"{v['gap_closed'] if v['gap_closed'] is not None else float('nan'):.2f}, "
          f"confidence {v['confidence']:.2f}) in {d['seconds']:.0f} s")
    return 0
