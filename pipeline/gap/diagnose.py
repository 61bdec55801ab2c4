"""WHICH and HOW FAR: fit the candidate library, rank it on held-out trials, give a verdict.

:func:`diagnose` is the pure core behind ``python -m pipeline.gap``.  Its steps:

1. the *published* model (params.json, f as measured) on every trial: the baseline of
   the contract and the residuals the WHERE analysis decomposes;
2. the *null* candidate: base physics, all eight coefficients refitted on the pooled
   trials with per-trial frequency and heading nuisances.  It is the baseline every
   effect must beat: an effect that only looks better than the published single-trial
   fit because it was fitted on more data is no effect.  Its identifiability (same
   criterion as the identification stage) gives the coefficients refitted with each
   effect, together with those the base identification called identifiable;
3. the library (:func:`pipeline.gap.library.library`): the effect candidates in parallel
   through :func:`pipeline.parallel.executor` (the one ``map`` hook), then the residual
   candidates (the wave's turn model, the catch-all) on the fitted null;
4. per trial and candidate: held-out residuals (leave one trial = one regime out),
   in-sample residuals, each with the measurement chain's own gait-locked lines shrunk
   out (``measurement_lines``, :func:`pipeline.gap.metrics.without_measurement_lines`:
   a line at k f no larger than the measurement calibration's is no one's to explain);
   pooled held-out RMSE, gap closed
   G = (RMSE_null - RMSE_cand) / (RMSE_null - noise floor), ΔBIC with the effective
   sample size of correlated residuals, and by resampling trials the probability of
   ranking first and the confidence of the verdict.

Verdict rule (:func:`verdict_rule`, thresholds in :class:`pipeline.gap.options.VerdictOptions`):
a candidate *beats the null beyond noise* when its held-out mean-square error is lower on
the pooled trials by at least ``min_rel_improvement``, the per-trial improvements are
consistent (t > ``t_crit`` on the per-trial log MSE ratios, or ΔBIC < ``strong_bic``), it
closes at least ``min_gap_closed`` of the gap, and (for a deterministic candidate) its
ΔBIC is negative.  None beats it: "none" -- unless the null's held-out RMSE is
``unexplained_gap_factor`` times the noise floor or more, a gap no candidate closes:
"unknown".  The flexible candidate (the catch-all) beats it and closes
``unknown_margin`` more of the gap than the best named candidate (or no named one beats
it): "unknown" -- when its gain rests on the per-trial harmonics alone, only if it closes
``unknown_harmonic_only_min_gap``.  Otherwise the best named candidate by held-out RMSE.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.gap.candidates import PhysicsCandidate
from pipeline.gap.core import SIGNALS, lag1
from pipeline.gap.library import Candidate, candidate_names, library
from pipeline.gap.metrics import (
    combined,
    gap_closed,
    measurement_lines_summary,
    noise_floor,
    rmse_dict,
    trial_stats,
    unreliable_trials,
    without_measurement_lines,
)
from pipeline.gap.options import GapOptions, VerdictOptions
from pipeline.identification.experiment import Experiment
from pipeline.identification.greybox import simulate_experiment
from pipeline.model.effects import EFFECTS
from pipeline.model.params import HYDRO_NAMES, FishParams

log = logging.getLogger(__name__)

#: the contract's effect names (what the virtual tank injects)
CONTRACT_EFFECTS = tuple(EFFECTS)


@dataclass
class DiagnosisContext:
    """What :func:`summarise` needs besides the fitted candidates (one diagnosis's state)."""

    experiments: list[Experiment]
    floor: dict[str, Any]
    pub_stats: dict[str, np.ndarray]
    pooled: PhysicsCandidate
    refit: list[str]
    base_identifiable: list[str]
    ident_null: list[str]
    null_std: dict[str, float | None]
    skipped: dict[str, str]
    fit_ids: list[str]
    early_rejected: list[str] = field(default_factory=list)
    options: GapOptions = field(default_factory=GapOptions)
    #: the measurement chain's own lines (measurement_floor.json), None: not known
    measurement_lines: dict[str, Any] | None = None
    #: the published model's statistics with those lines shrunk out (None: as pub_stats)
    pub_stats_lines: dict[str, np.ndarray] | None = None


# ----------------------------------------------------------------------------- jobs
def _fit_job(args) -> PhysicsCandidate:
    # module-level: picklable for the process pool / Dask workers.  The held-out
    # evaluation of the trials outside the fitted subset runs in the same task (it
    # needs the fitted candidate, and it parallelises with the fits).
    cls, effect, exps, kw, others, others_sd, reject_cost = args
    t0 = time.perf_counter()
    cand = cls(effect, **kw).fit(exps)
    # early rejection: an effect whose training fit is no better than the pooled null's
    # (the comparator continues from that fit, so it is at least as good) has
    # delta-BIC > 0 and cannot pass the verdict rule; its evaluation on the trials
    # outside the subset is skipped (the comparator's residuals stand in for them)
    cand.early_rejected_ = bool(effect is not None and reject_cost is not None
                                and cand.fit_.cost >= reject_cost)
    if others and not cand.early_rejected_:
        cand.evaluate_heldout(others, freq_rel_std=others_sd)
    cand.seconds_ = time.perf_counter() - t0
    return cand


def select_trials(experiments: Sequence[Experiment], max_trials: int | None) -> list[int]:
    """Deterministic, stratified subset of the trials the candidates are fitted on.

    Strata are build x phase lag (joint, xi).  Rounds take one trial per stratum, in an
    order that alternates the builds and phase lags (so a partial round still covers
    every build); within a stratum the first pick is the identification trial if the
    stratum holds one, else the omega at a golden-ratio quantile that differs from
    stratum to stratum (so the subset spans the omega range), and later picks are the
    omega farthest from those already taken.  ``max_trials`` of None or <= 0, or >= the
    number of trials: all trials (the default is :attr:`TrialOptions.max_trials`, see
    docs/decisions/gap-max-trials.md).

    Returns
    -------
    list of int
        indices into ``experiments``, in their original order
    """
    exps = list(experiments)
    n = len(exps)
    if not max_trials or max_trials <= 0 or max_trials >= n:
        return list(range(n))
    joints = sorted({e.joint for e in exps})
    xis = sorted({float(e.xi_deg) for e in exps})
    strata: dict[tuple[str, float], list[int]] = {}
    for i, e in enumerate(exps):
        strata.setdefault((e.joint, float(e.xi_deg)), []).append(i)
    for v in strata.values():  # ties broken by trial id: deterministic for any order
        v.sort(key=lambda i: (exps[i].omega, exps[i].tail_beat_frequency, exps[i].trial_id))
    order = sorted(strata, key=lambda k: ((joints.index(k[0]) + xis.index(k[1])) % len(xis),
                                          joints.index(k[0]), k[1]))
    taken: dict[tuple[str, float], list[int]] = {k: [] for k in order}
    chosen: list[int] = []
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    while len(chosen) < max_trials:
        progressed = False
        for s_idx, key in enumerate(order):
            if len(chosen) >= max_trials:
                break
            pool = [i for i in strata[key] if i not in taken[key]]
            if not pool:
                continue
            if not taken[key]:
                ident = [i for i in pool if exps[i].role == "identification"]
                if ident:
                    pick = ident[0]
                else:
                    q = (s_idx * golden) % 1.0
                    pick = pool[min(int(q * len(pool)), len(pool) - 1)]
            else:
                def dist(i, key=key):
                    return min(abs(exps[i].omega - exps[j].omega) for j in taken[key])
                pick = max(pool, key=lambda i: (dist(i), -pool.index(i)))
            taken[key].append(pick)
            chosen.append(pick)
            progressed = True
        if not progressed:
            break
    return sorted(chosen)


def _map(fn, items: list, *, workers: int, scheduler: str | None) -> list:
    """The one place candidates are scattered (``pipeline.parallel``)."""
    if workers <= 1 and scheduler in (None, "serial"):
        return [fn(x) for x in items]
    if scheduler is None:
        # default: a plain process pool (no cluster start-up for a handful of tasks);
        # --scheduler routes the same map through pipeline.parallel (Dask)
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(fn, items))
    from pipeline.parallel import executor

    with executor(scheduler, workers=workers) as ex:
        return ex.map(fn, items)



# ----------------------------------------------------------------------------- verdict
def verdict_rule(
    names: list[str], ho: dict[str, dict[str, np.ndarray]], dbic: dict[str, float],
    floor: float, idx: np.ndarray | None = None, *, named: Sequence[str] | None = None,
    rejected: Sequence[str] = (), catch_all_harmonic_only: bool = False,
    deterministic: Sequence[str] | None = None, flexible: Sequence[str] | None = None,
    options: VerdictOptions | None = None,
) -> tuple[str, dict[str, dict[str, Any]]]:
    """Verdict from per-trial held-out statistics (on the trial subset ``idx``).

    ``rejected``: candidates rejected on their training fit (they cannot pass).
    ``catch_all_harmonic_only``: the flexible candidate's pooled part is empty (see
    :attr:`VerdictOptions.unknown_harmonic_only_min_gap`).  ``named``, ``deterministic``,
    ``flexible``: which names the verdict may give, which must have ΔBIC < 0, which win
    as "unknown" (default: as the library's classes say).

    Returns the verdict and, per candidate, whether it passed and its numbers.
    """
    vo = options or VerdictOptions()
    named = candidate_names(named=True) if named is None else named
    deterministic = (candidate_names(deterministic=True) if deterministic is None
                     else deterministic)
    flexible = candidate_names(named=False) if flexible is None else flexible
    sl = slice(None) if idx is None else idx

    def mse_k(st):
        return (st["sse_vx"][sl] + st["sse_vy"][sl]) / (st["n_vx"][sl] + st["n_vy"][sl])

    null = ho["null"]
    r_null = combined(null, idx)
    m_null = mse_k(null)
    info: dict[str, dict[str, Any]] = {}
    gap_exists = r_null**2 > vo.min_excess * floor**2
    for c in names:
        if c == "null":
            continue
        # per-trial improvement as a log MSE ratio: scale-free, so one trial with a large
        # gap neither makes a candidate that helps on every trial look inconsistent nor
        # carries one that helps only there (docs/decisions/gap-verdict-rule.md)
        d = np.log(m_null) - np.log(np.maximum(mse_k(ho[c]), 1e-300))
        k = d.size
        tstat = (float(d.mean() / (d.std(ddof=1) / math.sqrt(k))) if k > 1 and d.std(ddof=1) > 0
                 else (math.inf if d.mean() > 0 else -math.inf))
        r_c = combined(ho[c], idx)
        rel = 1.0 - r_c**2 / r_null**2
        g_raw = gap_closed(r_null, r_c, floor)
        # what goes below the noise floor is the measurement's own error: no evidence
        g = min(g_raw, vo.gap_closed_cap) if math.isfinite(g_raw) else g_raw
        # consistency over trials (t) -- or, for an effect that acts on some builds
        # only (a passive-joint effect does nothing on the rigid JN4), strong in-sample
        # evidence (ΔBIC with the correlated-noise N_eff)
        consistent = tstat > vo.t_crit or dbic.get(c, 0.0) < vo.strong_bic
        ok = (gap_exists and rel >= vo.min_rel_improvement and consistent
              and math.isfinite(g) and g >= vo.min_gap_closed)
        if (c in deterministic and not dbic.get(c, -1.0) < 0) or c in rejected:
            ok = False
        if (c in flexible and catch_all_harmonic_only
                and not g >= vo.unknown_harmonic_only_min_gap):
            ok = False
        info[c] = {"passes": bool(ok), "t": tstat, "rel_mse_reduction": rel, "gap_closed": g,
                   "gap_closed_uncapped": g_raw, "rmse": r_c}
    passing = [c for c in named if c in info and info[c]["passes"]]
    best = min(passing, key=lambda c: info[c]["rmse"]) if passing else None
    for f in flexible:
        ca = info.get(f)
        if ca and ca["passes"] and (
                best is None or ca["gap_closed"] - info[best]["gap_closed"] >= vo.unknown_margin):
            return "unknown", info
    if best is None and r_null >= vo.unexplained_gap_factor * floor:
        # every coefficient refitted, the model still misses by a multiple of the noise:
        # a gap, though no candidate (the catch-all included) closes enough of it
        return "unknown", info
    return (best or "none"), info


# ----------------------------------------------------------------------------- summary
def _bic(cands: dict[str, Candidate], names: list[str], ins: dict[str, dict[str, np.ndarray]],
         ids: list[str], fit_idx: np.ndarray
         ) -> tuple[dict[str, float], dict[str, Any], np.ndarray]:
    """ΔBIC of every candidate against the null, with the effective sample size."""
    null = cands["null"]
    # noise correlation per trial: lag-1 autocorrelation of the catch-all's deterministic
    # residual (the flexible model's pooled regression, closest to the measurement noise;
    # before its per-trial harmonics, which would also take part of the noise)
    reg_res = next((getattr(cands[c], "regression_residuals_", None) for c in names
                    if not cands[c].named and c != "null"), None)
    ref_res = reg_res or null.insample_residuals_
    rho = np.array([np.mean([lag1(ref_res[t][s]) for s in SIGNALS]) for t in ids])
    # effective sample size of correlated residuals: N_eff = N (1 - rho) / (1 + rho)
    n_k = (ins["null"]["n_vx"] + ins["null"]["n_vy"])[fit_idx]
    n_eff = float(np.sum(n_k * (1 - rho[fit_idx]) / (1 + rho[fit_idx])))
    sse_in = {c: ins[c]["sse_vx"][fit_idx].sum() + ins[c]["sse_vy"][fit_idx].sum()
              for c in names}
    dbic = {}
    for c in names:
        dp = cands[c].extra_params(null)
        dbic[c] = float(n_eff * math.log(sse_in[c] / sse_in["null"]) + dp * math.log(n_eff))
    ess = {"n": float(n_k.sum()), "n_eff": n_eff,
           "lag1_per_trial": dict(zip(ids, rho.tolist(), strict=True))}
    return dbic, ess, rho


def _bootstrap(names: list[str], ho: dict[str, dict[str, np.ndarray]], verdict: str,
               n_trials: int, rule: Any, options: VerdictOptions
               ) -> tuple[dict[str, float], float, dict[str, float]]:
    """Over resampled trials: P(ranking first), the verdict's confidence, all verdicts."""
    rng = np.random.default_rng(options.seed)
    n_boot = options.n_boot
    first = dict.fromkeys(names, 0)
    same = 0
    boot_verdicts: dict[str, int] = {}
    for _ in range(n_boot):
        idx = rng.integers(0, n_trials, n_trials)
        r = {c: combined(ho[c], idx) for c in names}
        first[min(r, key=r.get)] += 1
        v, _ = rule(idx)
        boot_verdicts[v] = boot_verdicts.get(v, 0) + 1
        same += v == verdict
    p_first = {c: first[c] / max(n_boot, 1) for c in names}
    return (p_first, same / max(n_boot, 1),
            {k: v / max(n_boot, 1) for k, v in boot_verdicts.items()})


def _ranking(cands: dict[str, Candidate], names: list[str], ho: dict, ins: dict,
             ctx: DiagnosisContext, dbic: dict[str, float], p_first: dict[str, float],
             vinfo: dict[str, dict[str, Any]], rejected: list[str], fit_idx: np.ndarray
             ) -> list[dict[str, Any]]:
    """One entry per candidate, by pooled held-out RMSE."""
    ids = [e.trial_id for e in ctx.experiments]
    fl = ctx.floor["pooled"]["combined"]
    r_null = combined(ho["null"])
    pub = ctx.pub_stats_lines if ctx.pub_stats_lines is not None else ctx.pub_stats
    ranking = []
    for c in sorted(names, key=lambda c: combined(ho[c])):
        rm = rmse_dict(ho[c])
        per_trial = {}
        for k, t in enumerate(ids):
            idx = np.array([k])
            fk = ctx.floor["per_trial"][t]["combined"]
            per_trial[t] = {"heldout_rmse": rmse_dict(ho[c], idx),
                            "gap_closed": gap_closed(combined(ho["null"], idx),
                                                     combined(ho[c], idx), fk)}
        ranking.append({
            "effect": c,
            "heldout_rmse": rm,
            "heldout_rmse_reduction": r_null - rm["combined"],
            "gap_closed": gap_closed(r_null, rm["combined"], fl),
            "gap_closed_vs_published": gap_closed(combined(pub), rm["combined"], fl),
            "delta_bic": dbic[c],
            "p_first": p_first[c],
            "params": cands[c].describe(),
            "insample_rmse": rmse_dict(ins[c], fit_idx),
            "n_params": cands[c].n_params_,
            "passes": vinfo.get(c, {}).get("passes", False),
            "early_rejected": c in rejected,
            "t_statistic": vinfo.get(c, {}).get("t"),
            "per_trial": per_trial,
            "seconds": getattr(cands[c], "seconds_", None),
        })
    return ranking


def _sections(cands: dict[str, Candidate], ctx: DiagnosisContext, ho: dict, ins: dict,
              fit_idx: np.ndarray) -> dict[str, Any]:
    """The baseline, candidate-trial and null sections of ``diagnosis.json``."""
    exps, pub_stats, null, pooled = ctx.experiments, ctx.pub_stats, cands["null"], ctx.pooled
    ids = [e.trial_id for e in exps]
    fit_ids = set(ctx.fit_ids or ids)
    fl = ctx.floor["pooled"]["combined"]
    # the candidates are scored without the measurement's lines: so is the published
    # model when it is compared with them (its "rmse" stays table 5's)
    pub_lines = ctx.pub_stats_lines if ctx.pub_stats_lines is not None else pub_stats
    return {
        "baseline": {
            "model": "published coefficients (params.json), tail-beat frequency as measured",
            "rmse": rmse_dict(pub_stats),
            "rmse_without_measurement_lines": rmse_dict(pub_lines),
            "per_trial": {t: rmse_dict(pub_stats, np.array([k])) for k, t in enumerate(ids)},
        },
        "candidate_trials": {
            "fitted": [t for t in ids if t in fit_ids],
            "heldout_only": [t for t in ids if t not in fit_ids],
            "max_trials": ctx.options.trials.max_trials,
            "early_rejected": list(ctx.early_rejected),
            "rule": ("candidates (null included) are fitted on a deterministic subset "
                     "stratified over build x phase lag with omegas spread "
                     "(pipeline.gap.diagnose.select_trials); held-out residuals: leave one "
                     "fitted trial out (linearised refit), and every other trial purely "
                     "held out (only its frequency and heading corrections fitted)"),
        },
        "null": {
            "model": "base physics, all coefficients refitted on the pooled trials with a "
                     "per-trial tail-beat-frequency correction",
            "heldout_rmse": rmse_dict(ho["null"]),
            "insample_rmse": rmse_dict(ins["null"], fit_idx),
            "coefficients": null.coefficients_,
            "pooled_fit": {"coefficients": pooled.coefficients_,
                           "coefficient_std": ctx.null_std,
                           "identifiable": ctx.ident_null, "n_simulations":
                           pooled.fit_.n_simulations, "seconds": pooled.seconds_},
            "frequency_correction": null.frequency_correction_,
            "heading_correction": null.heading_correction_,
            "gap_closed_vs_published": gap_closed(combined(pub_lines), combined(ho["null"]), fl),
        },
    }


def summarise(cands: dict[str, Any], ctx: DiagnosisContext, *, exclude: Sequence[str] = ()
              ) -> dict[str, Any]:
    """Statistics, ranking and verdict of fitted candidates (all but ``exclude``).

    Separate from the fits so that a leave-one-effect-out verdict is the same library
    minus one candidate, without refitting anything.
    """
    cands = {c: v for c, v in cands.items() if c not in exclude or c == "null"}
    names = list(cands)
    exps, opts = ctx.experiments, ctx.options
    vo = opts.verdict
    ids = [e.trial_id for e in exps]
    exclude = sorted(set(opts.library.exclude) | set(exclude))
    # the trials the candidates were fitted on: in-sample statistics (BIC) are theirs;
    # held-out statistics cover every trial (the others are purely held out)
    fit_ids = set(ctx.fit_ids or ids)
    fit_idx = np.array([k for k, t in enumerate(ids) if t in fit_ids])
    # 4. statistics, on residuals without the measurement chain's own lines: what the
    # measurement alone makes at the tail-beat harmonics is no candidate's to explain
    lines = ctx.measurement_lines

    def stats(c, attr):
        return trial_stats(exps, without_measurement_lines(exps, getattr(cands[c], attr), lines),
                           opts.trials)

    ho = {c: stats(c, "heldout_residuals_") for c in names}
    ins = {c: stats(c, "insample_residuals_") for c in names}
    dbic, ess, rho = _bic(cands, names, ins, ids, fit_idx)
    fl = ctx.floor["pooled"]["combined"]
    rejected = list(ctx.early_rejected)
    order = {n: i for i, n in enumerate(candidate_names())}  # the library's order
    others = sorted((c for c in names if c != "null"), key=lambda c: order.get(c, len(order)))
    kinds = {"named": [c for c in others if cands[c].named],
             "deterministic": [c for c in others if cands[c].deterministic],
             "flexible": [c for c in others if not cands[c].named]}
    harmonic_only = any(getattr(cands[c], "harmonic_only", False) for c in kinds["flexible"])

    def rule(idx=None):
        return verdict_rule(names, ho, dbic, fl, idx, rejected=rejected,
                            catch_all_harmonic_only=harmonic_only, options=vo, **kinds)

    verdict, vinfo = rule()
    p_first, confidence, boot_verdicts = _bootstrap(names, ho, verdict, len(exps), rule, vo)
    ranking = _ranking(cands, names, ho, ins, ctx, dbic, p_first, vinfo, rejected, fit_idx)
    by_name = {r["effect"]: r for r in ranking}
    flex = kinds["flexible"][0] if kinds["flexible"] else None
    # "unknown" because the catch-all closes the gap, or because nothing does and the
    # null still misses by ``unexplained_gap_factor`` floors (then no model closes any)
    unknown_reason = None
    if verdict == "unknown":
        unknown_reason = ("catch_all" if any(vinfo.get(c, {}).get("passes")
                                             for c in kinds["flexible"])
                          else "unexplained_gap")
    if verdict == "none" or unknown_reason == "unexplained_gap":
        g_v = 0.0
    else:
        g_v = by_name[flex if verdict == "unknown" else verdict]["gap_closed"]
    out: dict[str, Any] = _sections(cands, ctx, ho, ins, fit_idx)
    out.update({
        "noise_floor": ctx.floor,
        "effective_sample_size": ess,
        "refit_coefficients": ctx.refit,
        "base_identifiable": list(ctx.base_identifiable),
        "ranking": ranking,
        "named_ranking": [r["effect"] for r in ranking if r["effect"] in kinds["named"]],
        "verdict": {
            "effect": verdict,
            "gap_closed": g_v,
            "confidence": confidence,
            "bootstrap_verdicts": boot_verdicts,
            "unknown_reason": unknown_reason,
            "params": by_name[verdict]["params"] if verdict in by_name else {},
            "candidate_checks": vinfo,
            "catch_all_harmonic_only": harmonic_only,
            "rule": {"min_rel_mse_reduction": vo.min_rel_improvement, "t_crit": vo.t_crit,
                     "min_gap_closed": vo.min_gap_closed, "unknown_margin": vo.unknown_margin,
                     "unknown_harmonic_only_min_gap": vo.unknown_harmonic_only_min_gap,
                     "gap_closed_cap": vo.gap_closed_cap,
                     "gap_exists_mse_factor": vo.min_excess,
                     "unexplained_gap_factor": vo.unexplained_gap_factor},
        },
        "excluded": exclude,
        "skipped": ctx.skipped,
        "trials": {e.trial_id: {"joint": e.joint, "ks_gmm_per_deg": e.ks_gmm_per_deg,
                                "fitted": e.trial_id in fit_ids,
                                "xi_deg": e.xi_deg, "omega": e.omega, "role": e.role,
                                "tail_beat_frequency": e.tail_beat_frequency,
                                "duration_s": float(e.t[-1] - e.t[0])} for e in exps},
        "folds": ("leave one fitted trial (= one regime: build x xi x omega) out; trials "
                  "outside the fitted subset are held out entirely"),
    })
    out["_rho"] = rho
    return out


# ----------------------------------------------------------------------------- main
def _published(exps: list[Experiment], base: dict[str, float], params: FishParams,
               options: GapOptions) -> tuple[dict, dict, dict[str, np.ndarray]]:
    """The published model (f as measured) on every trial: residuals, outputs, statistics."""
    published_res, published_sim = {}, {}
    for e in exps:
        sim, _ = simulate_experiment(e, base, params=params)
        published_sim[e.trial_id] = sim
        published_res[e.trial_id] = {s: e.outputs[s] - sim[s] for s in SIGNALS}
    return published_res, published_sim, trial_stats(exps, published_res, options.trials)


def _fit_library(fit_exps: list[Experiment], exps: list[Experiment], pooled: PhysicsCandidate,
                 kw: dict[str, Any], others: list[Experiment], others_sd: np.ndarray,
                 options: GapOptions, workers: int, scheduler: str | None
                 ) -> tuple[dict[str, Any], dict[str, str], list[str]]:
    """Fit the library: the candidates, the ones skipped (why), the ones rejected early."""
    lib = library(options.library.exclude)
    effects, skipped = [], {}
    for name, cls in lib["effect"]:
        why = cls.applicable(name, exps)
        if why:
            skipped[name] = why
        else:
            effects.append((name, cls))
    # the comparator of every effect is the same fit with the size held at 0: same
    # refitted coefficients, same start, same iteration budget -- so no effect wins by
    # merely continuing the pooled fit's iterations
    jobs = [(PhysicsCandidate, None, fit_exps, kw, others, others_sd, pooled.fit_.cost)]
    jobs += [(cls, name, fit_exps, {**kw, "refit": _effect_refit(cls, name, kw["refit"], options)},
              others, others_sd, pooled.fit_.cost)
             for name, cls in effects]
    fitted = _map(_fit_job, jobs, workers=workers, scheduler=scheduler)
    null = fitted[0]
    rejected = []
    for c in fitted[1:]:
        if c.early_rejected_:
            rejected.append(c.effect)
            for e in others:
                tid = e.trial_id
                for attr in ("predictions_", "insample_residuals_", "heldout_residuals_",
                             "frequency_correction_", "heading_correction_"):
                    getattr(c, attr)[tid] = getattr(null, attr)[tid]
    cands: dict[str, Any] = {"null": null}
    cands.update({name: c for (name, _), c in zip(effects, fitted[1:], strict=True)})
    for name, cls in lib["residual"]:
        why = cls.applicable(name, exps)
        if why:
            skipped[name] = why
        else:
            cands[name] = cls(null, options=options).fit(exps)
    return cands, skipped, rejected


def _fit_null(fit_exps: list[Experiment], base: dict[str, float],
              base_identifiable: Sequence[str], sd_fit: np.ndarray, params: FishParams,
              opts: GapOptions) -> tuple[PhysicsCandidate, list[str], list[str], dict]:
    """The pooled null (all coefficients refitted), the coefficients the effects refit,
    and the null's identifiable coefficients and their stds."""
    t0 = time.perf_counter()
    null = PhysicsCandidate(None, refit=HYDRO_NAMES, coefficients=base, freq_rel_std=sd_fit,
                            max_nfev=opts.fit.max_nfev_null, params=params,
                            options=opts).fit(fit_exps)
    null.seconds_ = time.perf_counter() - t0
    ident_null, null_std = null.identifiable_()
    refit = [k for k in HYDRO_NAMES if k in set(ident_null) | set(base_identifiable)]
    # at least the coefficients an effect is most confounded with: drag and added mass
    # set the mean speed and the tail-beat response every effect also moves
    return null, refit or ["cma", "cd0", "cd3"], ident_null, null_std


def _effect_refit(cls: type, name: str, refit: Sequence[str], options: GapOptions) -> list[str]:
    """The coefficients effect ``name`` refits: the comparator's ``refit``, and for an
    effect on the dynamics also ``fit.always_refit``.

    The pooled null absorbs what it can of an effect into drag and added mass; an effect
    on the dynamics gets them back to move (docs/decisions/gap-always-refit.md).  The
    size-0 comparator keeps the identifiable set: a free coefficient the effect does not
    need costs held-out variance, so the extra freedom helps only where the effect moved
    them.  A measurement-side effect (an ``observe`` hook) does not change the dynamics.
    """
    on_dynamics = issubclass(cls, PhysicsCandidate) and cls.acts_on_dynamics(name)
    wanted = set(refit) | (set(options.fit.always_refit) if on_dynamics else set())
    return [k for k in HYDRO_NAMES if k in wanted]


def diagnose(
    experiments: Sequence[Experiment],
    base_coefficients: dict[str, float],
    *,
    base_identifiable: Sequence[str] = (),
    options: GapOptions | None = None,
    freq_rel_std: Sequence[float] | None = None,
    params: FishParams | None = None,
    workers: int = 1,
    scheduler: str | None = None,
    measurement_lines: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Diagnose the sim-to-real gap of ``experiments`` against the base model.

    Parameters
    ----------
    experiments : all trials with states (identification and validation)
    base_coefficients : the eight identified coefficients (params.json)
    base_identifiable : coefficients the base identification called identifiable
    options : the diagnosis's options (:class:`pipeline.gap.options.GapOptions`)
    freq_rel_std : per-trial prior std of the relative frequency correction
    params : model parameters
    workers, scheduler : where the candidates are fitted (see
        :func:`pipeline.parallel.executor`); they do not change the result
    measurement_lines : the measurement chain's own gait-locked lines
        (``measurement_floor.json``, :mod:`pipeline.gap.measurement_floor`): every
        candidate's residual lines are shrunk by its allowance before scoring.  None:
        the floor is the estimation std alone (the diagnosis says so)

    Returns
    -------
    dict
        the ``diagnosis.json`` content (contract keys plus extras); non-JSON objects
        (fitted candidates, per-trial series for the figures) under ``"_objects"``.
    """
    t_start = time.perf_counter()
    opts = options or GapOptions()
    exps = list(experiments)
    dropped = unreliable_trials(exps, opts.trials)
    for tid, why in dropped.items():
        log.warning("gap: trial %s left out: %s", tid, why)
    keep = [k for k, e in enumerate(exps) if e.trial_id not in dropped]
    exps = [exps[k] for k in keep]
    if freq_rel_std is not None:
        freq_rel_std = [freq_rel_std[k] for k in keep]
    if len(exps) < 2:
        raise ValueError("the gap diagnosis needs at least 2 trials (held-out evaluation)")
    params = params or FishParams()
    base = {k: float(base_coefficients[k]) for k in HYDRO_NAMES}
    sd = (np.full(len(exps), opts.nuisance.freq_rel_std) if freq_rel_std is None
          else np.asarray(freq_rel_std, float))
    ids = [e.trial_id for e in exps]
    floor = noise_floor(exps, opts.trials)
    floor["measurement_lines"] = measurement_lines_summary(measurement_lines)

    # 1. the published model as validated
    published_res, published_sim, pub_stats = _published(exps, base, params, opts)

    # the fitted subset (all trials for a small folder) and the purely held-out rest
    sel = select_trials(exps, opts.trials.max_trials)
    fit_exps = [exps[i] for i in sel]
    rest = [i for i in range(len(exps)) if i not in set(sel)]
    others, others_sd = [exps[i] for i in rest], sd[rest]
    sd_fit = sd[sel]

    # 2. the null: base physics refitted on the subset (all coefficients, f nuisance)
    pooled, refit, ident_null, null_std = _fit_null(fit_exps, base, base_identifiable, sd_fit,
                                                    params, opts)

    # 3. the library
    kw = {"refit": refit, "coefficients": pooled.coefficients_, "freq_rel_std": sd_fit,
          "delta_start": pooled.fit_.delta, "heading_start": pooled.fit_.heading,
          "max_nfev": opts.fit.max_nfev, "params": params, "options": opts}
    cands, skipped, rejected = _fit_library(fit_exps, exps, pooled, kw, others, others_sd,
                                            opts, workers, scheduler)
    null = cands["null"]
    ctx = DiagnosisContext(
        experiments=exps, floor=floor, pub_stats=pub_stats, pooled=pooled, refit=refit,
        base_identifiable=list(base_identifiable), ident_null=ident_null, null_std=null_std,
        skipped=skipped, fit_ids=[e.trial_id for e in fit_exps], early_rejected=rejected,
        options=opts, measurement_lines=measurement_lines,
        pub_stats_lines=trial_stats(
            exps, without_measurement_lines(exps, published_res, measurement_lines), opts.trials))
    out = summarise(cands, ctx)
    rho = out.pop("_rho")
    objects = {"candidates": cands, "published_residuals": published_res,
               "published_sim": published_sim, "experiments": exps, "context": ctx}
    if opts.where.run:
        from pipeline.gap.where import analyse

        w = analyse(exps, published_res, published_sim, null, floor,
                    rho=dict(zip(ids, rho.tolist(), strict=True)), refit=refit,
                    params=params, drift_trials=[e.trial_id for e in fit_exps], options=opts)
        out["where"] = w.pop("features")
        out["where_details"] = w.pop("summary")
        objects["where"] = w
    else:
        out["where"] = []
    out["unreliable_trials"] = dropped
    out["seconds"] = time.perf_counter() - t_start
    out["_objects"] = objects
    return out
