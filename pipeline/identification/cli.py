"""``python -m pipeline.identification``: fit the hydrodynamic coefficients on chosen trials."""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from pipeline.identification.experiment import load_experiments, select_identification
from pipeline.identification.greybox import GreyBoxIdentifier
from pipeline.identification.options import IdentificationOptions, StageFitOptions
from pipeline.io import PipelineError, atomic_write_json, provenance
from pipeline.model.params import FishParams
from pipeline.options import add_options_arguments, options_from_args
from pipeline.robot import folder_params
from pipeline.status import left_out_line


def _parse_fix(items: Sequence[str]) -> dict[str, float]:
    out = {}
    for item in items:
        if "=" not in item:
            raise PipelineError(f"--fix {item!r}: write NAME=VALUE, e.g. --fix cf0=0.01")
        k, v = item.split("=", 1)
        out[k.strip()] = float(v)
    return out


def resolve_options(args: argparse.Namespace) -> IdentificationOptions | None:
    """The options file (``--options``) with the command line's flags on top.

    Returns None after ``--print-options`` has printed the defaults.
    """
    opts = options_from_args(IdentificationOptions, args)
    if opts is None:
        return None
    fit: dict = {}
    if args.free is not None:
        fit["free"] = tuple(args.free)
    if args.fix is not None:
        fit["fixed"] = {**opts.fit.fixed, **_parse_fix(args.fix)}
    if args.start is not None:
        fit["start"] = {**opts.fit.start, **_parse_fix(args.start)}
    for key in ("outputs", "multi_start", "max_nfev", "initial_heading", "startup",
                "startup_cycles", "prior", "prior_width"):
        if getattr(args, key) is not None:
            fit[key] = getattr(args, key)
    trials = {k: v for k, v in (("selection", args.selection), ("max_trials", args.max_trials))
              if v is not None}
    boot = {k: v for k, v in (("replicates", args.bootstrap),
                              ("method", args.bootstrap_method)) if v is not None}
    par = {k: v for k, v in (("workers", args.workers), ("scheduler", args.scheduler))
           if v is not None}
    return IdentificationOptions.from_dict(
        {"trials": {**opts.trials.model_dump(), **trials},
         "fit": {**opts.fit.model_dump(), **fit},
         "bootstrap": {**opts.bootstrap.model_dump(), **boot},
         "parallel": {**opts.parallel.model_dump(), **par}},
        source="command line")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.identification",
        description=(
            "Grey-box identification (as MATLAB nlgreyest) of the 8 table-4 hydrodynamic "
            "coefficients from Kalman states: output error on Vx, Vy, bounds and start "
            "values from table 4, several trials jointly, std devs and an identifiability "
            "report. Default trials: the sidecars' explicit role 'identification', else "
            "up to 6 trials spanning builds, phase lags and frequencies (--selection paper: "
            "JN1 omega=28 xi=70 alone, as the paper). Every run checks the fit on the "
            "trials it was not fitted on (params.json 'heldout')."
        ),
    )
    ap.add_argument("--states", default="results/states", help="folder of <trial_id>.csv states")
    ap.add_argument("--videos", default="videos", help="folder of the sidecars")
    ap.add_argument("--out", default="results/identification/params.json")
    ap.add_argument("--trials", nargs="*", default=None,
                    help="identification trial ids (default: by role)")
    fit = StageFitOptions()
    ap.add_argument("--free", nargs="*", default=None,
                    help="coefficients to estimate (others fixed at their start values; "
                         "default: all eight)")
    ap.add_argument("--fix", nargs="*", default=None, metavar="NAME=VALUE",
                    help="fix coefficients at values (removes them from --free)")
    ap.add_argument("--start", nargs="*", default=None, metavar="NAME=VALUE",
                    help="start values (default: table 4 initial values)")
    ap.add_argument("--outputs", nargs="*", default=None,
                    choices=["vx", "vy", "x0", "y0", "v"],
                    help=f"signals fitted (default: {' '.join(fit.outputs)})")
    ap.add_argument("--multi-start", type=int, default=None,
                    help=f"extra random starts (default: {fit.multi_start})")
    ap.add_argument("--max-nfev", type=int, default=None,
                    help=f"least-squares evaluations at most (default: {fit.max_nfev})")
    ap.add_argument("--initial-heading", default=None, choices=["measured", "estimated"],
                    help="start heading of each simulation: the trial's first measured "
                         "heading, or that plus a fitted per-trial offset (nuisance; "
                         f"default: {fit.initial_heading})")
    ap.add_argument("--selection", default=None, choices=["span", "paper", "role"],
                    help="identification trials without --trials: span (default: the "
                         "sidecars' explicit roles, else a set spanning the regime), paper "
                         "(role, else the paper's single trial JN1 w28 xi70)")
    ap.add_argument("--max-trials", type=int, default=None,
                    help="size of the spanning set (default: 6)")
    ap.add_argument("--startup", default=None, choices=["auto", "skip", "none"],
                    help="leave each trial's first --startup-cycles tail-beat cycles out of "
                         "the residual (skip) or not (none); auto: skip on >= 3 trials; "
                         f"default: {fit.startup}")
    ap.add_argument("--startup-cycles", type=float, default=None,
                    help=f"cycles left out by --startup skip (default: {fit.startup_cycles:g})")
    ap.add_argument("--prior", default=None, choices=["none", "table4"],
                    help="pull the free coefficients toward table 4 (Gaussian in log c of "
                         f"std --prior-width); default: {fit.prior}")
    ap.add_argument("--prior-width", type=float, default=None,
                    help=f"std of the prior in log(coefficient) (default: {fit.prior_width:g})")
    ap.add_argument("--bootstrap", type=int, default=None, metavar="N",
                    help="bootstrap replicates for intervals (0 = off, the default; 50 is a "
                         "usual choice; each refit costs a few fits' worth of simulations)")
    ap.add_argument("--bootstrap-method", default=None, choices=["auto", "trials", "blocks"],
                    help="resample trials (>= 3 trials) or residual blocks of one tail-beat "
                         "cycle (any number, default for 1-2 trials; default: auto)")
    ap.add_argument("--workers", type=int, default=None,
                    help="parallel simulation processes (default: 1)")
    ap.add_argument("--scheduler", default=None,
                    help="Dask scheduler address (tcp://host:port) for the simulations; "
                         "default: $DASK_SCHEDULER_ADDRESS or local processes")
    add_options_arguments(ap)
    ap.add_argument("--params", default=None, help="model parameter file (JSON/YAML)")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        opts = resolve_options(args)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if opts is None:  # --print-options
        return 0
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s: %(message)s")
    try:
        # the model needs a robot description: the folder's robot's links, CPG and builds
        params = folder_params(args.videos,
                               FishParams.load(args.params) if args.params else None)
        exps, failures = load_experiments(args.states, args.videos)
        if failures:
            print(left_out_line("identification", failures, len(exps) + len(failures),
                                args.videos, Path(args.states).parent), file=sys.stderr)
        ident, others = select_identification(exps, args.trials, failures,
                                              selection=opts.trials.selection,
                                              max_trials=opts.trials.max_trials)
        est = GreyBoxIdentifier(opts.fit, parallel=opts.parallel, params=params)
        est.fit(ident)
        boot = None
        if opts.bootstrap.replicates:
            from pipeline.identification.bootstrap import bootstrap

            boot = bootstrap(est, ident, opts.bootstrap, parallel=opts.parallel)
    except (PipelineError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        # the old coefficients were fitted on trials that may now fail: never leave them
        # for the validation and gap stages to read
        with contextlib.suppress(OSError):
            Path(args.out).unlink(missing_ok=True)
        return 2
    out = est.to_dict()
    from pipeline.identification.heldout import heldout_check

    out["selection"] = {"trials": [e.trial_id for e in ident],
                        "how": "--trials" if args.trials else opts.trials.selection}
    out["heldout"] = heldout_check(ident, others, est.coefficients_, params=params,
                                   free=est.free)
    if out["heldout"]["warning"]:
        out["identifiability"]["warnings"].append(out["heldout"]["warning"])
        print(f"warning: {out['heldout']['warning']}", file=sys.stderr)
    if boot is not None:
        out["bootstrap"] = boot.to_dict()
    inputs = [Path(args.states) / f"{e.trial_id}.csv" for e in ident]
    inputs += [Path(args.videos) / f"{e.trial_id}.json" for e in ident]
    out["provenance"] = provenance(inputs, options=opts.to_dict())
    out["experiment_settings"] = {
        e.trial_id: {"joint": e.joint, "ks_gmm_per_deg": e.ks_gmm_per_deg, "xi_deg": e.xi_deg,
                     "omega": e.omega, "tail_beat_frequency": e.tail_beat_frequency}
        for e in ident
    }
    try:
        atomic_write_json(args.out, out)
    except OSError as exc:
        print(f"error: {args.out}: cannot write ({exc.strerror or exc}); choose a writable "
              "--out", file=sys.stderr)
        return 2
    state = "converged" if est.success_ else f"NOT converged ({est.message_})"
    print(f"{args.out}: {state}; cost {est.cost_:.4g} on {', '.join(est.experiments_)}")
    for n in est.names_:
        s = est.coef_std_[n]
        note = "at bound" if n in est.report_["at_lower_bound"] + est.report_["at_upper_bound"] \
            else (f"± {s:.3g}" if s is not None else "no std")
        print(f"  {n:5s} = {est.coef_[n]:.4g} {note}")
    return 0 if est.success_ else 1
