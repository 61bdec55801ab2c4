"""WHICH and HOW FAR: fit the candidate library, rank it on held-out trials, give a verdict.

:func:`diagnose` is the pure core behind ``python -m pipeline.gap``.  Its steps:

1. the *published* model (params.json, f as measured) on every trial: the baseline of
   the contract and the residuals the WHERE analysis decomposes;
2. the *null* candidate: base physics, all eight coefficients refitted on the pooled
   trials with a per-trial frequency nuisance.  It is the baseline every effect must
   beat: an effect that only looks better than the published single-trial fit because
   it was fitted on more data is no effect.  Its identifiability (same criterion as the
   identification stage) gives the coefficients refitted with each effect, together
   with those the base identification called identifiable;
3. the seven contract effects (all but ``wave_disturbance`` as physics candidates, in
   parallel through :func:`pipeline.parallel.executor` -- the one ``map`` hook), the
   wave disturbance model and the catch-all;
4. per trial and candidate: held-out residuals (leave one trial = one regime out),
   in-sample residuals; pooled held-out RMSE, gap closed
   G = (RMSE_null - RMSE_cand) / (RMSE_null - noise floor), ΔBIC with the effective
   sample size of correlated residuals, and by resampling trials the probability of
   ranking first and the confidence of the verdict.

Verdict rule (:func:`verdict_rule`): a candidate *beats the null beyond noise* when its
held-out mean-square error is lower on the pooled trials by at least
:data:`MIN_REL_IMPROVEMENT`, the per-trial improvements are consistent
(t > :data:`T_CRIT` on the per-trial log MSE ratios, or ΔBIC < :data:`STRONG_BIC`),
it closes at least :data:`MIN_GAP_CLOSED` of the gap, and (for a
deterministic candidate) its ΔBIC is negative.  None beats it: "none".  The catch-all
beats it and closes :data:`UNKNOWN_MARGIN` more of the gap than the best named effect
(or no named effect beats it): "unknown" -- when its gain rests on the per-trial
harmonics alone, only if it closes :data:`UNKNOWN_HARMONIC_ONLY_MIN_GAP`.  Otherwise
the best named effect by held-out RMSE.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from pipeline.gap.candidates import (
    CatchAllCandidate,
    PhysicsCandidate,
    WaveCandidate,
    describe,
    lag1,
)
from pipeline.gap.core import DEFAULT_FREQ_REL_STD, SIGNALS, camera_applicable
from pipeline.identification.experiment import Experiment
from pipeline.identification.greybox import simulate_experiment
from pipeline.model.effects import EFFECTS
from pipeline.model.params import HYDRO_NAMES, FishParams

log = logging.getLogger(__name__)

CONTRACT_EFFECTS = tuple(EFFECTS)  # the 7 contract names
PHYSICS_EFFECTS = tuple(e for e in CONTRACT_EFFECTS if e != "wave_disturbance")

MIN_REL_IMPROVEMENT = 0.05
T_CRIT = 2.0
MIN_GAP_CLOSED = 0.2
UNKNOWN_MARGIN = 0.3
#: gap the catch-all must close for "unknown" when its pooled regression chose no
#: feature and its gain rests on the per-trial tail-beat harmonics alone: those cannot
#: tell a model error at the harmonics from the tracker's phase-locked error, which
#: the estimation's std under-reports (on the clean 48-trial default folder such a
#: catch-all closed 0.39 of a "gap" whose null RMSE, 0.0034 m/s, equals the measured
#: tracking error; the std-based floor said 0.0026)
UNKNOWN_HARMONIC_ONLY_MIN_GAP = 0.5
#: ΔBIC that counts as strong evidence on its own (Kass & Raftery: < -10 is very strong;
#: -30 leaves room for the approximate N_eff)
STRONG_BIC = -30.0
#: a gap exists when the null's held-out MSE exceeds the noise floor's by this factor
MIN_EXCESS = 1.05


# ----------------------------------------------------------------------------- jobs
def _fit_job(args) -> PhysicsCandidate:
    # module-level: picklable for the process pool / Dask workers.  The held-out
    # evaluation of the trials outside the fitted subset runs in the same task (it
    # needs the fitted candidate, and it parallelises with the fits).
    effect, exps, kw, others, others_sd, reject_cost = args
    t0 = time.perf_counter()
    cand = PhysicsCandidate(effect, **kw).fit(exps)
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


#: a trial whose noise floor (RMS of its states' std) exceeds this multiple of the
#: median trial's is left out of the diagnosis and listed under ``unreliable_trials``:
#: its tracking failed over much of it.  One such trial of a rendered clean folder had
#: a floor of 0.066 m/s against ~0.005 for the others and set the pooled floor and RMSEs.
MAX_TRIAL_FLOOR_FACTOR = 3.0


def unreliable_trials(experiments: Sequence[Experiment]) -> dict[str, str]:
    """Trial id -> why, for trials whose noise floor is far above the others'."""
    per = noise_floor(experiments)["per_trial"]
    vals = np.array([per[e.trial_id]["combined"] for e in experiments])
    if vals.size < 3:
        return {}
    med = float(np.median(vals))
    return {e.trial_id: (f"noise floor {v:.3g} m/s is over {MAX_TRIAL_FLOOR_FACTOR:g}x the "
                         f"median trial's {med:.3g}: its tracking failed over much of it "
                         "(check its tracks)")
            for e, v in zip(experiments, vals, strict=True)
            if v > MAX_TRIAL_FLOOR_FACTOR * med}


#: default number of trials the candidates are fitted on (``--max-trials``); the others
#: are held-out trials only.  12 covers every build x phase lag of the default folder
#: (4 x 2 strata, and 4 of them twice at different omega) and keeps the stage within
#: ~2 minutes on 2 cores for the 48-trial default folder.
DEFAULT_MAX_TRIALS = 12


def select_trials(experiments: Sequence[Experiment], max_trials: int | None = DEFAULT_MAX_TRIALS
                  ) -> list[int]:
    """Deterministic, stratified subset of the trials the candidates are fitted on.

    Strata are build x phase lag (joint, xi).  Rounds take one trial per stratum, in an
    order that alternates the builds and phase lags (so a partial round still covers
    every build); within a stratum the first pick is the identification trial if the
    stratum holds one, else the omega at a golden-ratio quantile that differs from
    stratum to stratum (so the subset spans the omega range), and later picks are the
    omega farthest from those already taken.  ``max_trials`` of None or <= 0, or >= the
    number of trials: all trials.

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


# ----------------------------------------------------------------------------- metrics
#: a sample whose estimated std exceeds this multiple of its trial's median std is not
#: scored: the tracker lost the fish there and the Kalman filter only predicted (its
#: std grows to dm/s), so its residual measures the gap in the track, not in the model.
#: The fits already give such samples ~no weight (1 / sigma); without the mask one lost
#: stretch would dominate the RMSEs and the noise floor.  States with a constant std
#: (the state-space route) are not affected.
RELIABLE_STD_FACTOR = 4.0


def reliable(exp: Experiment, name: str) -> np.ndarray:
    """Boolean mask of the samples of signal ``name`` scored in the statistics."""
    if name == "v":
        return reliable(exp, "vx") & reliable(exp, "vy")
    s = np.asarray(exp.stds[name], float)
    ok = np.isfinite(s)
    if not ok.any():
        return np.ones(s.shape, bool)
    return ok & (s <= RELIABLE_STD_FACTOR * float(np.median(s[ok])))


def _trial_stats(exps: Sequence[Experiment], res: dict[str, dict[str, np.ndarray]]
                 ) -> dict[str, np.ndarray]:
    """Per trial: SSE and sample count of vx, vy and speed residuals (reliable samples)."""
    out = {f"sse_{s}": [] for s in (*SIGNALS, "v")}
    out.update({f"n_{s}": [] for s in (*SIGNALS, "v")})
    for e in exps:
        r = res[e.trial_id]
        pvx = e.outputs["vx"] - r["vx"]
        pvy = e.outputs["vy"] - r["vy"]
        rv = e.outputs["v"] - np.hypot(pvx, pvy)
        for s, x in (("vx", r["vx"]), ("vy", r["vy"]), ("v", rv)):
            keep = reliable(e, s)
            m = np.isfinite(x) & keep
            diverged = int((~np.isfinite(x) & keep).sum())
            out[f"sse_{s}"].append(float(x[m] @ x[m]) + 1.0 * diverged)  # diverged: 1 m/s
            out[f"n_{s}"].append(int(keep.sum()))
    return {k: np.asarray(v, float) for k, v in out.items()}


def _combined(stats: dict[str, np.ndarray], idx: np.ndarray | None = None) -> float:
    sl = slice(None) if idx is None else idx
    sse = stats["sse_vx"][sl].sum() + stats["sse_vy"][sl].sum()
    n = stats["n_vx"][sl].sum() + stats["n_vy"][sl].sum()
    return math.sqrt(sse / max(n, 1))


def _rmse_dict(stats: dict[str, np.ndarray], idx=None) -> dict[str, float]:
    sl = slice(None) if idx is None else idx
    out = {s: math.sqrt(stats[f"sse_{s}"][sl].sum() / max(stats[f"n_{s}"][sl].sum(), 1))
           for s in (*SIGNALS, "v")}
    out["combined"] = _combined(stats, idx)
    return out


def noise_floor(exps: Sequence[Experiment]) -> dict[str, Any]:
    """RMS of the estimation stage's std per signal (reliable samples), pooled and per trial."""
    per = {}
    for e in exps:
        d = {s: float(np.sqrt(np.nanmean(np.asarray(e.stds[s])[reliable(e, s)] ** 2)))
             for s in (*SIGNALS, "v")}
        d["combined"] = math.sqrt((d["vx"] ** 2 + d["vy"] ** 2) / 2)
        d["unreliable_fraction"] = float(1.0 - reliable(e, "v").mean())
        per[e.trial_id] = d
    n = np.array([reliable(e, "v").sum() for e in exps], float)
    pooled = {s: float(np.sqrt(np.sum(n * np.array([per[e.trial_id][s] ** 2 for e in exps]))
                               / n.sum())) for s in (*SIGNALS, "v", "combined")}
    return {"pooled": pooled, "per_trial": per}


def gap_closed(rmse_null: float, rmse_cand: float, floor: float) -> float:
    """G = (RMSE_null - RMSE_cand) / (RMSE_null - floor); NaN when there is no gap."""
    den = rmse_null - floor
    if not (math.isfinite(den) and den > 0.02 * floor):
        return math.nan
    return float((rmse_null - rmse_cand) / den)


# ----------------------------------------------------------------------------- verdict
def verdict_rule(
    names: list[str], ho: dict[str, dict[str, np.ndarray]], dbic: dict[str, float],
    floor: float, idx: np.ndarray | None = None, *, named: Sequence[str] = CONTRACT_EFFECTS,
    rejected: Sequence[str] = (), catch_all_harmonic_only: bool = False,
) -> tuple[str, dict[str, dict[str, Any]]]:
    """Verdict from per-trial held-out statistics (on the trial subset ``idx``).

    ``rejected``: candidates rejected on their training fit (they cannot pass).
    ``catch_all_harmonic_only``: the catch-all's pooled part is empty (see
    :data:`UNKNOWN_HARMONIC_ONLY_MIN_GAP`).

    Returns the verdict and, per candidate, whether it passed and its numbers.
    """
    sl = slice(None) if idx is None else idx

    def mse_k(st):
        return (st["sse_vx"][sl] + st["sse_vy"][sl]) / (st["n_vx"][sl] + st["n_vy"][sl])

    null = ho["null"]
    r_null = _combined(null, idx)
    m_null = mse_k(null)
    info: dict[str, dict[str, Any]] = {}
    gap_exists = r_null**2 > MIN_EXCESS * floor**2
    for c in names:
        if c == "null":
            continue
        # per-trial improvement as a log MSE ratio: scale-free, so one trial with a large
        # gap (the passive joint's resonance near one omega) neither makes a candidate
        # that helps on every trial look inconsistent nor carries one that helps only
        # there (raw MSE differences made a catch-all that closed 80 % on each of 8
        # trials fail at t = 1.45)
        d = np.log(m_null) - np.log(np.maximum(mse_k(ho[c]), 1e-300))
        k = d.size
        tstat = (float(d.mean() / (d.std(ddof=1) / math.sqrt(k))) if k > 1 and d.std(ddof=1) > 0
                 else (math.inf if d.mean() > 0 else -math.inf))
        r_c = _combined(ho[c], idx)
        rel = 1.0 - r_c**2 / r_null**2
        g = gap_closed(r_null, r_c, floor)
        # consistency over trials (t) -- or, for an effect that acts on some builds
        # only (a passive-joint effect does nothing on the rigid JN4), strong in-sample
        # evidence (ΔBIC with the correlated-noise N_eff)
        consistent = tstat > T_CRIT or dbic.get(c, 0.0) < STRONG_BIC
        ok = (gap_exists and rel >= MIN_REL_IMPROVEMENT and consistent
              and math.isfinite(g) and g >= MIN_GAP_CLOSED)
        if (c in PHYSICS_EFFECTS and not dbic.get(c, -1.0) < 0) or c in rejected:
            ok = False
        if c == "catch_all" and catch_all_harmonic_only and not g >= UNKNOWN_HARMONIC_ONLY_MIN_GAP:
            ok = False
        info[c] = {"passes": bool(ok), "t": tstat, "rel_mse_reduction": rel, "gap_closed": g,
                   "rmse": r_c}
    passing = [c for c in named if c in info and info[c]["passes"]]
    best = min(passing, key=lambda c: info[c]["rmse"]) if passing else None
    ca = info.get("catch_all")
    if ca and ca["passes"] and (best is None
                                or ca["gap_closed"] - info[best]["gap_closed"] >= UNKNOWN_MARGIN):
        return "unknown", info
    return (best or "none"), info


# ----------------------------------------------------------------------------- main
def summarise(cands: dict[str, Any], ctx: dict[str, Any], *, exclude: Sequence[str] = ()
              ) -> dict[str, Any]:
    """Statistics, ranking and verdict of fitted candidates (all but ``exclude``).

    Separate from the fits so that a leave-one-effect-out verdict is the same library
    minus one candidate, without refitting anything.
    """
    cands = {c: v for c, v in cands.items() if c not in exclude or c == "null"}
    names = list(cands)
    exps, floor, pub_stats = ctx["experiments"], ctx["floor"], ctx["pub_stats"]
    ids = [e.trial_id for e in exps]
    null, pooled = cands["null"], ctx["pooled"]
    n_boot, seed = ctx["n_boot"], ctx["seed"]
    refit, base_identifiable = ctx["refit"], ctx["base_identifiable"]
    ident_null, null_std, skipped = ctx["ident_null"], ctx["null_std"], ctx["skipped"]
    exclude = sorted(set(ctx.get("exclude", ())) | set(exclude))
    # the trials the candidates were fitted on: in-sample statistics (BIC) are theirs;
    # held-out statistics cover every trial (the others are purely held out)
    fit_ids = set(ctx.get("fit_ids") or ids)
    fit_idx = np.array([k for k, t in enumerate(ids) if t in fit_ids])
    # 4. statistics
    ho = {c: _trial_stats(exps, cands[c].heldout_residuals_) for c in names}
    ins = {c: _trial_stats(exps, cands[c].insample_residuals_) for c in names}
    # noise correlation per trial: lag-1 autocorrelation of the catch-all's deterministic
    # residual (the flexible model's pooled regression, closest to the measurement noise;
    # before its per-trial harmonics, which would also take part of the noise)
    reg_res = getattr(cands.get("catch_all"), "regression_residuals_", None)
    ref_res = reg_res or null.insample_residuals_
    rho = np.array([np.mean([lag1(ref_res[t][s]) for s in SIGNALS]) for t in ids])
    # effective sample size of correlated residuals: N_eff = N (1 - rho) / (1 + rho)
    n_k = (ins["null"]["n_vx"] + ins["null"]["n_vy"])[fit_idx]
    n_eff = float(np.sum(n_k * (1 - rho[fit_idx]) / (1 + rho[fit_idx])))
    sse_in = {c: ins[c]["sse_vx"][fit_idx].sum() + ins[c]["sse_vy"][fit_idx].sum()
              for c in names}
    dbic = {}
    for c in names:
        # a physics candidate is the full null (all coefficients) plus one size
        dp = 1 if c in PHYSICS_EFFECTS else cands[c].n_params_ - null.n_params_
        dbic[c] = float(n_eff * math.log(sse_in[c] / sse_in["null"]) + dp * math.log(n_eff))
    fl = floor["pooled"]["combined"]
    rejected = list(ctx.get("early_rejected", ()))
    ca_obj = cands.get("catch_all")
    harmonic_only = bool(ca_obj is not None and hasattr(ca_obj, "features_")
                         and not any(ca_obj.features_.values()))
    verdict, vinfo = verdict_rule(names, ho, dbic, fl, rejected=rejected,
                                  catch_all_harmonic_only=harmonic_only)

    # bootstrap over trials: probability of ranking first, confidence of the verdict
    rng = np.random.default_rng(seed)
    K = len(exps)
    first = dict.fromkeys(names, 0)
    same = 0
    boot_verdicts: dict[str, int] = {}
    for _ in range(n_boot):
        idx = rng.integers(0, K, K)
        r = {c: _combined(ho[c], idx) for c in names}
        first[min(r, key=r.get)] += 1
        v, _ = verdict_rule(names, ho, dbic, fl, idx, rejected=rejected,
                            catch_all_harmonic_only=harmonic_only)
        boot_verdicts[v] = boot_verdicts.get(v, 0) + 1
        same += v == verdict
    p_first = {c: first[c] / max(n_boot, 1) for c in names}

    r_null = _combined(ho["null"])
    ranking = []
    for c in sorted(names, key=lambda c: _combined(ho[c])):
        rm = _rmse_dict(ho[c])
        per_trial = {}
        for k, t in enumerate(ids):
            idx = np.array([k])
            fk = floor["per_trial"][t]["combined"]
            per_trial[t] = {"heldout_rmse": _rmse_dict(ho[c], idx),
                            "gap_closed": gap_closed(_combined(ho["null"], idx),
                                                     _combined(ho[c], idx), fk)}
        entry = {
            "effect": c,
            "heldout_rmse": rm,
            "heldout_rmse_reduction": r_null - rm["combined"],
            "gap_closed": gap_closed(r_null, rm["combined"], fl),
            "gap_closed_vs_published": gap_closed(_combined(pub_stats), rm["combined"], fl),
            "delta_bic": dbic[c],
            "p_first": p_first[c],
            "params": describe(cands[c]),
            "insample_rmse": _rmse_dict(ins[c], fit_idx),
            "n_params": cands[c].n_params_,
            "passes": vinfo.get(c, {}).get("passes", False),
            "early_rejected": c in rejected,
            "t_statistic": vinfo.get(c, {}).get("t"),
            "per_trial": per_trial,
            "seconds": getattr(cands[c], "seconds_", None),
        }
        ranking.append(entry)
    by_name = {r["effect"]: r for r in ranking}
    if verdict == "none":
        g_v = 0.0
    else:
        g_v = by_name["catch_all" if verdict == "unknown" else verdict]["gap_closed"]
    named_rank = [r["effect"] for r in ranking if r["effect"] in CONTRACT_EFFECTS]
    out: dict[str, Any] = {
        "baseline": {
            "model": "published coefficients (params.json), tail-beat frequency as measured",
            "rmse": _rmse_dict(pub_stats),
            "per_trial": {t: _rmse_dict(pub_stats, np.array([k])) for k, t in enumerate(ids)},
        },
        "candidate_trials": {
            "fitted": [t for t in ids if t in fit_ids],
            "heldout_only": [t for t in ids if t not in fit_ids],
            "max_trials": ctx.get("max_trials"),
            "early_rejected": rejected,
            "rule": ("candidates (null included) are fitted on a deterministic subset "
                     "stratified over build x phase lag with omegas spread "
                     "(pipeline.gap.diagnose.select_trials); held-out residuals: leave one "
                     "fitted trial out (linearised refit), and every other trial purely "
                     "held out (only its frequency and heading corrections fitted)"),
        },
        "null": {
            "model": "base physics, all coefficients refitted on the pooled trials with a "
                     "per-trial tail-beat-frequency correction",
            "heldout_rmse": _rmse_dict(ho["null"]),
            "insample_rmse": _rmse_dict(ins["null"], fit_idx),
            "coefficients": null.coefficients_,
            "pooled_fit": {"coefficients": pooled.coefficients_, "coefficient_std": null_std,
                           "identifiable": ident_null, "n_simulations":
                           pooled.fit_.n_simulations, "seconds": pooled.seconds_},
            "frequency_correction": null.frequency_correction_,
            "heading_correction": null.heading_correction_,
            "gap_closed_vs_published": gap_closed(_combined(pub_stats), r_null, fl),
        },
        "noise_floor": floor,
        "effective_sample_size": {"n": float(n_k.sum()), "n_eff": n_eff,
                                  "lag1_per_trial": dict(zip(ids, rho.tolist(), strict=True))},
        "refit_coefficients": refit,
        "base_identifiable": list(base_identifiable),
        "ranking": ranking,
        "named_ranking": named_rank,
        "verdict": {
            "effect": verdict,
            "gap_closed": g_v,
            "confidence": same / max(n_boot, 1),
            "bootstrap_verdicts": {k: v / max(n_boot, 1) for k, v in boot_verdicts.items()},
            "params": by_name[verdict]["params"] if verdict in by_name else {},
            "candidate_checks": vinfo,
            "catch_all_harmonic_only": harmonic_only,
            "rule": {"min_rel_mse_reduction": MIN_REL_IMPROVEMENT, "t_crit": T_CRIT,
                     "min_gap_closed": MIN_GAP_CLOSED, "unknown_margin": UNKNOWN_MARGIN,
                     "unknown_harmonic_only_min_gap": UNKNOWN_HARMONIC_ONLY_MIN_GAP,
                     "gap_exists_mse_factor": MIN_EXCESS},
        },
        "excluded": exclude,
        "skipped": skipped,
        "trials": {e.trial_id: {"joint": e.joint, "ks_gmm_per_deg": e.ks_gmm_per_deg,
                                "fitted": e.trial_id in fit_ids,
                                "xi_deg": e.xi_deg, "omega": e.omega, "role": e.role,
                                "tail_beat_frequency": e.tail_beat_frequency,
                                "duration_s": float(e.t[-1] - e.t[0])} for e in exps},
        "folds": ("leave one fitted trial (= one regime: build x xi x omega) out; trials "
                  "outside the fitted subset are held out entirely"),
    }
    out["_rho"] = rho
    return out


def diagnose(
    experiments: Sequence[Experiment],
    base_coefficients: dict[str, float],
    *,
    base_identifiable: Sequence[str] = (),
    exclude: Sequence[str] = (),
    workers: int = 1,
    scheduler: str | None = None,
    max_nfev_null: int = 10,
    max_nfev: int = 5,
    n_boot: int = 400,
    seed: int = 0,
    freq_rel_std: Sequence[float] | None = None,
    where: bool = True,
    per_trial_fits: bool = True,
    params: FishParams | None = None,
    max_trials: int | None = DEFAULT_MAX_TRIALS,
) -> dict[str, Any]:
    """Diagnose the sim-to-real gap of ``experiments`` against the base model.

    Parameters
    ----------
    experiments : all trials with states (identification and validation)
    base_coefficients : the eight identified coefficients (params.json)
    base_identifiable : coefficients the base identification called identifiable
    exclude : candidate names left out of the library (leave-one-effect-out)
    workers, scheduler : parallel candidates (see :func:`pipeline.parallel.executor`)
    max_nfev_null, max_nfev : iteration caps of the null and of the effect fits
    n_boot : bootstrap resamples of trials
    freq_rel_std : per-trial prior std of the relative frequency correction
    where, per_trial_fits : run the WHERE analysis (and its per-trial coefficient fits,
        on the fitted subset)
    params : model parameters
    max_trials : candidates are fitted on at most this many trials
        (:func:`select_trials`; None or 0: all); every trial is scored held out

    Returns
    -------
    dict
        the ``diagnosis.json`` content (contract keys plus extras); non-JSON objects
        (fitted candidates, per-trial series for the figures) under ``"_objects"``.
    """
    t_start = time.perf_counter()
    exps = list(experiments)
    dropped = unreliable_trials(exps)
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
    sd = (np.full(len(exps), DEFAULT_FREQ_REL_STD) if freq_rel_std is None
          else np.asarray(freq_rel_std, float))
    ids = [e.trial_id for e in exps]
    floor = noise_floor(exps)

    # 1. the published model as validated
    published_res, published_sim = {}, {}
    for e in exps:
        sim, _ = simulate_experiment(e, base, params=params)
        published_sim[e.trial_id] = sim
        published_res[e.trial_id] = {s: e.outputs[s] - sim[s] for s in SIGNALS}
    pub_stats = _trial_stats(exps, published_res)

    # the fitted subset (all trials for a small folder) and the purely held-out rest
    sel = select_trials(exps, max_trials)
    fit_exps = [exps[i] for i in sel]
    rest = [i for i in range(len(exps)) if i not in set(sel)]
    others, others_sd = [exps[i] for i in rest], sd[rest]
    sd_fit = sd[sel]

    # 2. the null: base physics refitted on the subset (all coefficients, f nuisance)
    t0 = time.perf_counter()
    null = PhysicsCandidate(None, refit=HYDRO_NAMES, coefficients=base, freq_rel_std=sd_fit,
                            max_nfev=max_nfev_null, params=params).fit(fit_exps)
    null.seconds_ = time.perf_counter() - t0
    ident_null, null_std = null.identifiable_()
    refit = [k for k in HYDRO_NAMES if k in set(ident_null) | set(base_identifiable)]
    # at least the coefficients an effect is most confounded with: drag and added mass
    # set the mean speed and the tail-beat response every effect also moves
    if not refit:
        refit = ["cma", "cd0", "cd3"]
    pooled = null

    # 3. the library
    kw = {"refit": refit, "coefficients": pooled.coefficients_, "freq_rel_std": sd_fit,
          "delta_start": pooled.fit_.delta, "heading_start": pooled.fit_.heading,
          "max_nfev": max_nfev, "params": params}
    physics = [e for e in PHYSICS_EFFECTS if e not in exclude]
    skipped = {}
    if "camera_distortion" in physics and not all(camera_applicable(e) for e in exps):
        physics.remove("camera_distortion")
        skipped["camera_distortion"] = "no camera_matrix in the sidecars: lens error untestable"
    # the comparator of every effect is the same fit with the size held at 0: same
    # refitted coefficients, same start, same iteration budget -- so no effect wins by
    # merely continuing the pooled fit's iterations
    fitted = _map(_fit_job, [(eff, fit_exps, kw, others, others_sd, pooled.fit_.cost)
                             for eff in [None, *physics]], workers=workers, scheduler=scheduler)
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
    cands.update({c.effect: c for c in fitted[1:]})
    if "wave_disturbance" not in exclude:
        cands["wave_disturbance"] = WaveCandidate(null).fit(exps)
    if "catch_all" not in exclude:
        cands["catch_all"] = CatchAllCandidate(null).fit(exps)
    ctx = {"experiments": exps, "floor": floor, "pub_stats": pub_stats, "pooled": pooled,
           "n_boot": n_boot, "seed": seed, "refit": refit,
           "base_identifiable": list(base_identifiable), "ident_null": ident_null,
           "null_std": null_std, "skipped": skipped, "exclude": list(exclude),
           "fit_ids": [e.trial_id for e in fit_exps], "max_trials": max_trials,
           "early_rejected": rejected}
    out = summarise(cands, ctx)
    rho = out.pop("_rho")
    objects = {"candidates": cands, "published_residuals": published_res,
               "published_sim": published_sim, "experiments": exps, "context": ctx}
    if where:
        from pipeline.gap.where import analyse

        w = analyse(exps, published_res, published_sim, null, floor,
                    rho=dict(zip(ids, rho.tolist(), strict=True)), refit=refit,
                    per_trial_fits=per_trial_fits, params=params,
                    drift_trials=[e.trial_id for e in fit_exps])
        out["where"] = w.pop("features")
        out["where_details"] = w.pop("summary")
        objects["where"] = w
    else:
        out["where"] = []
    out["unreliable_trials"] = dropped
    out["seconds"] = time.perf_counter() - t_start
    out["_objects"] = objects
    return out
