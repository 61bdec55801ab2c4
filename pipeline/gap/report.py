"""The "## Gap diagnosis" Markdown section (appended to results/report.md)."""

from __future__ import annotations

import math
from typing import Any


def _f(v: Any, fmt: str = ".4f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(v, fmt)


def _subset_text(d: dict[str, Any]) -> list[str]:
    ct = d.get("candidate_trials") or {}
    held = ct.get("heldout_only") or []
    if not held:
        return []
    rej = ct.get("early_rejected") or []
    return [f"Candidates fitted on {len(ct['fitted'])} of {len(d['trials'])} trials "
            "(a deterministic subset stratified over build × ξ with ω spread, "
            f"`--max-trials {ct.get('max_trials')}`); the other {len(held)} are held out "
            "entirely (only their frequency and heading corrections fitted)."
            + (f" Rejected on their training fit (no better than the null): {', '.join(rej)}."
               if rej else ""), ""]


def bench_section(bench: dict[str, Any]) -> list[str]:
    """Lines summarising the blind benchmark (results/bench/gap.json), if given."""
    lines = ["### Blind benchmark (`make bench-gap`)", ""]
    em = bench.get("error_model") or {}
    lines.append(
        f"{bench.get('n_folders', '–')} folders, effect sizes in multiples of the noise floor "
        f"(velocity std {_f(em.get('velocity_std'))} m/s of the vision error model), "
        f"{bench.get('trials_per_folder', '–')} trials of {bench.get('trial_duration_s', '–')} s "
        f"each; wall time {_f((bench.get('wall_time_s') or math.nan) / 60, '.1f')} min on "
        f"{bench.get('workers', '–')} workers (load average at start "
        f"{bench.get('load_average_start')}).")
    lines += ["", "| figure | value | goal |", "|---|---|---|"]
    goals = bench.get("goals", {})
    fd = bench.get("false_detections") or {}
    loeo = bench.get("leave_one_effect_out") or {}
    for key, val in (("first_rank_accuracy_ge2x", bench.get("first_rank_accuracy_ge2x")),
                     ("top2_accuracy_ge2x", bench.get("top2_accuracy_ge2x")),
                     ("gap_closed_median", bench.get("gap_closed_median")),
                     ("injected_param_rel_error_median",
                      bench.get("injected_param_rel_error_median")),
                     ("leave_one_effect_out.unknown_rate", loeo.get("unknown_rate"))):
        lines.append(f"| {key} | {_f(val, '.2f')} | {goals.get(key, '')} |")
    lines.append(f"| false_detections | {fd.get('count', '–')}/{fd.get('folders', '–')} "
                 f"({_f(fd.get('per_15'), '.1f')} per 15) | {goals.get('false_detections', '')} |")
    vr = bench.get("video_route") or {}
    if vr.get("pairs"):
        lines += ["", "Rendered video end to end against the state-space route (same trials, "
                  f"{vr.get('trials_per_folder')} x {vr.get('trial_duration_s')} s, effect at "
                  f"2x): verdicts agree in {_f(vr.get('verdict_agreement'), '.2f')} of the "
                  "pairs, the best named candidate in "
                  f"{_f(vr.get('named_first_agreement'), '.2f')}; verdict accuracy "
                  f"{_f(vr.get('verdict_accuracy_state_space'), '.2f')} (state space) vs "
                  f"{_f(vr.get('verdict_accuracy_video'), '.2f')} (video).", "",
                  "| effect | verdict (state space) | verdict (video) | G state space | "
                  "G video | size state space | size video | true size |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in vr["pairs"]:
            lines.append(f"| {r['effect'] or 'none'} | {r['verdict_state_space']} | "
                         f"{r['verdict_video']} | {_f(r.get('gap_closed_state_space'), '.2f')} | "
                         f"{_f(r.get('gap_closed_video'), '.2f')} | "
                         f"{_f(r.get('fitted_size_state_space'), '.3g')} | "
                         f"{_f(r.get('fitted_size_video'), '.3g')} | "
                         f"{_f(r.get('true_size'), '.3g')} |")
    return lines + [""]


def _unreliable_text(d: dict[str, Any]) -> list[str]:
    bad = d.get("unreliable_trials") or {}
    if not bad:
        return []
    return [f"Left out of the diagnosis ({len(bad)} trial(s)): "
            + "; ".join(f"{t}: {why}" for t, why in sorted(bad.items())) + ".", ""]


def _where_lines(d: dict[str, Any]) -> list[str]:
    """The WHERE table: significant residual features, strongest first."""
    lines: list[str] = []
    lines += ["", "### Where: significant residual features", ""]
    feats = d.get("where") or []
    if feats:
        lines += ["| model | signal | feature | strength (z) | value | trials |",
                  "|---|---|---|---|---|---|"]
        for f in feats[:25]:
            tr = f["trials"]
            tr_s = ", ".join(tr[:4]) + (f" … ({len(tr)})" if len(tr) > 4 else "")
            lines.append(f"| {f.get('model', '')} | {f['signal']} | {f['feature']} | "
                         f"{_f(f['strength'], '.1f')} | {_f(f.get('value'), '.4g')} | {tr_s} |")
        if len(feats) > 25:
            lines.append(f"\n({len(feats) - 25} more in diagnosis.json)")
    else:
        lines.append("No feature exceeds the noise (z < 3 everywhere).")
    return lines


def _how_far_lines(d: dict[str, Any]) -> list[str]:
    """The HOW FAR table: per-trial RMSE of the published, null and verdict's models."""
    v = d["verdict"]
    lines: list[str] = []
    by = {r["effect"]: r for r in d["ranking"]}
    lines += ["", "### How far: before / after (table 5 style, RMSE in m/s)", "",
              "| trial | ΔVx published | ΔVy published | ΔVx null | ΔVy null | "
              f"ΔVx +{v['effect']} | ΔVy +{v['effect']} | G (trial) |",
              "|---|---|---|---|---|---|---|---|"]
    for t in d["trials"]:
        pub = d["baseline"]["per_trial"][t]
        nl = by["null"]["per_trial"][t]["heldout_rmse"]
        if v["effect"] in by and v["effect"] != "null":
            c = by[v["effect"]]["per_trial"][t]
            cv, g = c["heldout_rmse"], c["gap_closed"]
        else:
            cv, g = nl, None
        lines.append(f"| {t} | {_f(pub['vx'])} | {_f(pub['vy'])} | {_f(nl['vx'])} | "
                     f"{_f(nl['vy'])} | {_f(cv['vx'])} | {_f(cv['vy'])} | {_f(g, '.2f')} |")
    return lines


def report_section(d: dict[str, Any], figures: list[str], fig_prefix: str = "gap/figures",
                   bench: dict[str, Any] | None = None) -> str:
    """Markdown of a diagnosis; figures referenced relative to results/.

    ``bench``: the blind benchmark's results (``results/bench/gap.json``), summarised at
    the end when given.
    """
    v = d["verdict"]
    fl = d["noise_floor"]["pooled"]
    lines = ["## Gap diagnosis", ""]
    verdict_text = {
        "none": "the base model explains the data to within the measurement noise",
        "unknown": "a real gap that no named candidate closes (the catch-all does)",
    }.get(v["effect"], f"the gap is attributed to **{v['effect']}**")
    lines += [
        f"**Verdict: {v['effect']}** — {verdict_text}; "
        f"gap closed G = {_f(v['gap_closed'], '.2f')}, "
        f"bootstrap confidence {_f(v['confidence'], '.2f')} (resampling trials).",
        "",
        f"Noise floor (RMS of the Kalman std): Vx {_f(fl['vx'])} m/s, Vy {_f(fl['vy'])} m/s. "
        "Published model (params.json, measured f): "
        f"RMSE Vx {_f(d['baseline']['rmse']['vx'])}, "
        f"Vy {_f(d['baseline']['rmse']['vy'])} m/s. Null (base physics, coefficients "
        f"{', '.join(d['refit_coefficients'])} refitted on the pooled trials with per-trial "
        f"tail-beat-frequency and start-heading corrections), held out: "
        f"Vx {_f(d['null']['heldout_rmse']['vx'])}, "
        f"Vy {_f(d['null']['heldout_rmse']['vy'])} m/s.",
        "",
        *_unreliable_text(d),
        *_subset_text(d),
        "G = (RMSE_null − RMSE_candidate) / (RMSE_null − noise floor) on held-out trials "
        "(leave one fitted trial = one regime out; the others held out entirely); ΔBIC "
        "(on the fitted trials) against the null with the effective "
        "sample size of correlated residuals "
        f"(N_eff = {_f(d['effective_sample_size']['n_eff'], '.0f')} "
        f"of N = {_f(d['effective_sample_size']['n'], '.0f')}); p_first = bootstrap probability "
        "of ranking first.",
        "",
        "### Which: candidate ranking",
        "",
        "| rank | candidate | held-out RMSE Vx (m/s) | Vy (m/s) | G | ΔBIC | p_first | "
        "fitted size | passes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(d["ranking"], 1):
        size = r["params"].get("size")
        lines.append(
            f"| {i} | {r['effect']} | {_f(r['heldout_rmse']['vx'])} | "
            f"{_f(r['heldout_rmse']['vy'])} | {_f(r['gap_closed'], '.2f')} | "
            f"{_f(r['delta_bic'], '.1f')} | {_f(r['p_first'], '.2f')} | "
            f"{_f(size, '.3g') if size is not None else '–'} | {'yes' if r['passes'] else 'no'} |")
    ca = next((r for r in d["ranking"] if r["effect"] == "catch_all"), None)
    if ca is not None:
        chosen = ca["params"].get("features") or {}
        lines += ["", "Catch-all features chosen (pooled sparse regression): "
                  + "; ".join(f"{s}: {', '.join(v) if v else 'none'}"
                              for s, v in chosen.items()) + "."]
        rule = v.get("rule", {})
        if v.get("catch_all_harmonic_only") and "unknown_harmonic_only_min_gap" in rule:
            lines += ["Its gain rests on the per-trial tail-beat harmonics alone, which also "
                      "fit a tracker's phase-locked error: it would call the gap unknown only "
                      f"at G >= {rule['unknown_harmonic_only_min_gap']:g}."]
    lines += _where_lines(d)
    lines += _how_far_lines(d)
    lines += [""]
    captions = {
        "ranking.png": "Held-out RMSE and gap closed per candidate.",
        "before_after.png": "Per-trial RMSE: published model, refit null and the verdict's model.",
        "residuals.png": "Residuals over time with the ±2σ noise band.",
        "harmonics.png": "Residual amplitude at the tail-beat harmonics against the noise.",
        "phase_folded.png": "Residual folded over the tail-beat cycle.",
        "wall_proximity.png": "Residual RMS against the distance to the nearest wall.",
        "regime_trends.png": "Residual features across tail-beat frequency, build and ξ.",
        "coefficient_drift.png": "Coefficients refitted on each trial alone.",
    }
    for name in figures:
        lines += [f"![{captions.get(name, name)}]({fig_prefix}/{name})", "",
                  f"*{captions.get(name, name)}*", ""]
    if bench:
        lines += bench_section(bench)
    return "\n".join(lines) + "\n"
