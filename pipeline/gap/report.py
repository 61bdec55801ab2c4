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


SIGNAL_NAME = {"vx": "Vx", "vy": "Vy", "v": "V"}
#: a feature earns a sentence when it carries at least this share of its signal's
#: residual power (smaller ones stay in the z-score table)
LEAD_MIN_SHARE = 0.05


def _mm(v: float | None, fmt: str = ".1f") -> str:
    """m/s as mm/s (a typographic minus)."""
    return _f(None if v is None else 1e3 * v, fmt).replace("-", "−")


def _trials_note(lead: dict[str, Any], meta: dict[str, Any]) -> str:
    """'in 2 of 3 trials (JN1_w18_xi10, JN2_w20_xi70)', or '(all JN1)' for a common build."""
    tr, n = lead["trials"], lead["n_trials"]
    if len(tr) == n:
        return f"in all {n} trials"
    text = f"in {len(tr)} of {n} trials"
    if len(tr) <= 3:
        return f"{text} ({', '.join(tr)})"
    for key, lab in (("joint", ""), ("xi_deg", "ξ ")):
        vals = {(meta.get(t) or {}).get(key) for t in tr}
        if len(vals) == 1 and None not in vals and len(tr) < n:
            v = vals.pop()
            return f"{text} (all {lab}{_f(v, 'g') if isinstance(v, float) else v})"
    return text


def _n_trials(k: int) -> str:
    return f"{k} trial" if k == 1 else f"{k} trials"


def _reading(lead: dict[str, Any]) -> str:
    """A physical reading of a leading feature (what in the robot or the model it means)."""
    s, kind, v = lead["signal"], lead["kind"], lead["value"]
    if kind == "mean offset":
        if s == "vx":
            faster = (lead.get("model_mean") or 0.0) * v > 0
            return ("the robot swims faster than the model (the model's thrust too low or "
                    "its drag too high)" if faster else
                    "the robot swims slower than the model (the model's thrust too high or "
                    "its drag too low)")
        return ("the robot's course is turned against the model's (one turns during the "
                "start-up and the other does not, or a yaw bias)")
    if kind == "start-up":
        return "the model starts from rest unlike the robot (CPG start, added mass, heading)"
    if kind == "harmonic amplitude":
        what = "sways" if s == "vy" else "surges"
        more = "more" if v > 0 else "less"
        return (f"the robot {what} {more} within each beat than the model (fin and body "
                "forces, or the tracker's gait-locked error)")
    if kind == "harmonic phase":
        return ("the timing within a beat differs (servo lag, a tail-beat frequency a little "
                "off, or the tracker's gait-locked error)")
    if kind == "wave band":
        return "waves in the tank or a slow current, which the model has not"
    return "a wall effect (waves, reflections) the model has not"


def _feature_sentence(lead: dict[str, Any], meta: dict[str, Any]) -> str:
    """One plain sentence: signal, feature, size, trials, share of the power, reading."""
    S = SIGNAL_NAME.get(lead["signal"], lead["signal"])
    kind, v = lead["kind"], lead["value"]
    h = lead["feature"].removeprefix("harmonic_")
    mixed = lead.get("sign_agreement", 1.0) < 0.75
    if kind == "mean offset":
        when = ("from the start on" if lead.get("from_start") else
                f"after the start-up (from {_f(lead['t_startup_s'], '.0f')} s on)")
        what = (f"{S} is offset by {'±' if mixed else ''}{_mm(abs(v) if mixed else v, '+.1f')}"
                f" mm/s {when}")
    elif kind == "start-up" and lead.get("mode") == "power":
        what = (f"{S}'s residual is larger during the start-up (the first "
                f"{_f(lead['t_startup_s'], '.0f')} s), by {_mm(v)} mm/s RMS beyond the "
                "steady part's")
    elif kind == "start-up":
        what = (f"{S} departs by {_mm(v, '+.1f')} mm/s from its steady offset during the "
                f"start-up (the first {_f(lead['t_startup_s'], '.0f')} s)")
    elif kind == "harmonic amplitude":
        what = (f"{S}'s oscillation at {h} (tail-beat harmonic) is "
                f"{_mm(abs(v))} mm/s {'larger' if v > 0 else 'smaller'} in amplitude than the "
                "model's" if not mixed else
                f"{S}'s oscillation at {h} differs in amplitude by ±{_mm(abs(v))} mm/s")
    elif kind == "harmonic phase":
        what = (f"{S}'s oscillation at {h} {'leads' if v > 0 else 'lags'} the model's by "
                f"{_f(abs(v), '.1f')}°" if not mixed else
                f"{S}'s oscillation at {h} is out of phase with the model's by "
                f"±{_f(abs(v), '.1f')}°")
    elif kind == "wave band":
        what = f"{S} carries a slow oscillation (0.3–1.3 Hz, {_mm(v)} mm/s RMS) beyond the noise"
    else:
        what = f"{S}'s residual is larger near a wall at equal time by {_mm(v)} mm/s RMS"
    text = (f"{what} {_trials_note(lead, meta)} ({_f(100 * lead['share'], '.0f')} % of the "
            f"{S} residual power): {_reading(lead)}")
    rf = lead.get("refit")
    if rf is not None:
        text += ("; refitting the coefficients removes it" if not rf["n_trials"] else
                 f"; refitting the coefficients leaves it in {_n_trials(rf['n_trials'])}")
    return text + "."


def _null_excess(d: dict[str, Any]) -> float:
    """The refit null's held-out RMSE over the pooled noise floor (combined signals)."""
    fl = d["noise_floor"]["pooled"]["combined"]
    return d["null"]["heldout_rmse"]["combined"] / fl if fl > 0 else math.nan


def _null_within_floor(d: dict[str, Any]) -> bool:
    """Whether the refit null is within the verdict rule's gap-exists factor of the floor
    (the rule compares mean squares, hence the square root)."""
    factor = d["verdict"].get("rule", {}).get("gap_exists_mse_factor", 1.05)
    return not _null_excess(d) > factor**0.5


def _verdict_sentence(d: dict[str, Any]) -> str:
    v, fl = d["verdict"], d["noise_floor"]["pooled"]
    pub, nl = d["baseline"]["rmse"], d["null"]["heldout_rmse"]
    nums = (f"refit null Vx {_mm(nl['vx'])}, Vy {_mm(nl['vy'])} mm/s RMS against a noise "
            f"floor of {_mm(fl['vx'])}, {_mm(fl['vy'])} mm/s; the published model "
            f"{_mm(pub['vx'])}, {_mm(pub['vy'])}")
    excess = _null_excess(d)
    if v["effect"] == "none" and _null_within_floor(d):
        return ("**The model explains the measurements within the measurement's own error** "
                f"({nums}): no candidate physics is needed.")
    if v["effect"] == "none":
        return (f"**The refit model misses the measurements by {excess:.1f}× their own "
                f"error** ({nums}), but no candidate closes enough of that to be named: "
                "no candidate physics is called for at this size.")
    if v.get("unknown_reason") == "unexplained_gap":
        return (f"**The model misses the measurements by {excess:.1f}× their own error** "
                f"({nums}) even with every coefficient refitted, and no candidate closes "
                "the gap, the catch-all included: physics the model lacks that none of the "
                "candidates describes (see *where* for the signal and feature).")
    if v["effect"] == "unknown":
        return ("**The model misses the measurements by more than their own error** "
                f"({nums}), and no named physics closes the gap: only the catch-all does "
                f"(G = {_f(v['gap_closed'], '.2f')}).")
    return ("**The model misses the measurements by more than their own error** "
            f"({nums}); adding **{v['effect']}** closes G = {_f(v['gap_closed'], '.2f')} of "
            f"the rest (bootstrap confidence {_f(v['confidence'], '.2f')}).")


def _wall_sentence(d: dict[str, Any]) -> str | None:
    """How wall proximity was told apart from the time in the trial."""
    wd = d.get("where_details") or {}
    wc = (wd.get("wall_confound") or {}).get("published") or {}
    if not wc:
        return None
    z_sig = wd.get("z_significant", 3.0)
    dec = (wd.get("decomposition") or {}).get("published") or {}
    per = {s: sum(1 for t in dec if (dec[t].get(s, {}).get("wall_proximity") or {})
                  .get("z", 0.0) >= z_sig) for s in wc}
    c = next(iter(wc.values()))
    if not c.get("near_fraction"):
        return None  # never near a wall: nothing to tell apart
    sig = " and ".join(SIGNAL_NAME[s] for s in wc)
    raw = " and ".join(_f(wc[s]["z_uncontrolled"], ".0f") for s in wc)
    eq = " and ".join(_f(wc[s]["z_equal_time"], ".1f") for s in wc)
    within = " and ".join(str(per[s]) for s in wc)
    return ("Wall proximity is compared at equal time in the trial (the residual power "
            "regressed on time first), because being near a wall goes with the time in the "
            f"trial ({_f(100 * c['near_fraction_startup'], '.0f')} % of the start-up's "
            f"samples, {_f(100 * c['near_fraction_last_quarter'], '.0f')} % of the last "
            f"quarter's, {_f(100 * c['near_fraction'], '.0f')} % overall): the raw "
            f"near-vs-far contrast of {sig}, z {raw}, is z {eq} at equal time, and "
            f"significant within {within} of {len(dec)} trials.")


def _none_sentences(wd: dict[str, Any], leads: list[dict[str, Any]], meta: dict[str, Any],
                    z_txt: str) -> list[str]:
    """Verdict `none`: nothing exceeds the floor once the coefficients are refitted (what
    remains of the refit null's residual), and what the published coefficients alone miss."""
    from pipeline.gap.where import leading_features

    refit = (wd.get("leading") or {}).get("refit")
    if refit is None and wd:
        refit = leading_features(wd, "refit", top=1)
    if refit:
        top = refit[0]
        S = SIGNAL_NAME[top["signal"]]
        out = [f"Nothing exceeds the floor as a whole; the largest feature left after "
               f"refitting the coefficients, {S} {top['kind']} {_trials_note(top, meta)}, "
               f"carries {_f(100 * top['share'], '.0f')} % of the {S} residual power."]
    else:
        out = [f"Nothing exceeds the floor: no feature of the refit residual reaches z {z_txt} "
               "in any trial."]
    if leads:
        top = leads[0]
        S = SIGNAL_NAME[top["signal"]]
        left = (top.get("refit") or {}).get("n_trials")
        out.append(f"With the published coefficients, {S} {top['kind']} "
                   f"{_trials_note(top, meta)} carries {_f(100 * top['share'], '.0f')} % of "
                   f"the {S} residual power; refitting the coefficients "
                   + ("removes it." if not left else
                      f"leaves it in {_n_trials(left)}, within the floor."))
    return out


def where_sentences(d: dict[str, Any], max_features: int = 3) -> list[str]:
    """The gap section's opening: at most five plain sentences.

    The verdict in words first; then the leading features of the published model's
    residual by their share of the residual power (signal, feature, size, trials, a
    physical reading, what the refit leaves), or that nothing exceeds the floor; last,
    how wall proximity was told apart from the time in the trial.
    """
    from pipeline.gap.where import leading_features

    out = [_verdict_sentence(d)]
    wd = d.get("where_details") or {}
    leads = (wd.get("leading") or {}).get("published")
    if leads is None and wd:
        leads = leading_features(wd, "published", top=max_features)
    every = leads or []
    leads = [x for x in every if x["share"] >= LEAD_MIN_SHARE][:max_features]
    meta = d.get("trials") or {}
    z_txt = _f(wd.get("z_significant", 3.0), "g")
    if d["verdict"]["effect"] == "none":
        out += _none_sentences(wd, leads, meta, z_txt)
    elif leads:
        out += [_feature_sentence(lead, meta) for lead in leads]
    elif every:
        top = every[0]
        out.append(f"No residual feature carries {_f(100 * LEAD_MIN_SHARE, '.0f')} % of a "
                   "signal's residual power: the gap is spread over the trials and the "
                   f"spectrum (the largest, {SIGNAL_NAME[top['signal']]} {top['kind']}, "
                   f"{_f(100 * top['share'], '.0f')} %).")
    else:
        out.append(f"No single residual feature reaches z {z_txt}: the gap is spread over "
                   "the trials and the spectrum.")
    ws = _wall_sentence(d)
    if ws:
        out.append(ws)
    return out[:5]


#: rows of the z-score table in the report (the rest stays in diagnosis.json)
WHERE_ROWS = 12
#: features that restate another one's power (harmonic 0 = the mean offset), not listed
_RESTATED = ("harmonic_0",)


def _size(f: dict[str, Any]) -> str:
    """A feature's size with its unit: mm/s, RMS mm/s in the wave band, r of a trend."""
    v = f.get("value")
    if f["feature"].startswith(("trend_", "coefficient_drift_")):
        return f"r {_f(v, '+.2f')}".replace("-", "−")
    if f["feature"] == "band_power":
        return f"{_mm(math.sqrt(v) if v is not None and v >= 0 else None)} mm/s RMS"
    if f.get("mode") == "power":
        return f"{_mm(v, '.2f')} mm/s RMS more"
    return f"{_mm(v, '.2f')} mm/s"


def _where_lines(d: dict[str, Any]) -> list[str]:
    """The WHERE table: significant residual features, strongest first, shortened."""
    from pipeline.gap.where import leading_features

    lines = ["", "### Where: residual features (z-scores)", ""]
    feats = [f for f in d.get("where") or [] if f["feature"] not in _RESTATED]
    wd = d.get("where_details") or {}
    share = {(m, r["signal"], r["feature"]): r["share"] for m in ("published", "refit")
             for r in (leading_features(wd, m, top=None) if wd else [])}
    if not feats:
        return lines + [f"No feature exceeds the noise (z < {_f(wd.get('z_significant', 3.0), 'g')}"
                        " everywhere)."]
    lines += ["Model: published = the coefficients of params.json as validated, refit = the "
              "null (coefficients refitted on the pooled trials). "
              "Strongest by share of the residual power first. z: the feature's size over its "
              "standard error from the noise floor, median over the trials where it reaches "
              "the threshold; size: median over those trials; share: the feature's power "
              "beyond the noise in those trials, of the signal's residual power over all "
              "trials (– for features that restate others' power); wall proximity at equal "
              "time in the trial"
              + ("; harmonics beyond the measurement chain's own gait-locked lines."
                 if (d["noise_floor"].get("measurement_lines") or {}).get("used") else "."), "",
              "| model | signal | feature | z | size | share of power | trials |",
              "|---|---|---|---|---|---|---|"]
    # the rows that matter first: by their share of the residual power, then by z
    feats.sort(key=lambda f: (-share.get((f.get("model"), f["signal"], f["feature"]), 0.0),
                              -f["strength"]))
    for f in feats[:WHERE_ROWS]:
        tr = f["trials"]
        n = f.get("n_trials") or len(d.get("trials") or tr)
        tr_s = ", ".join(tr) if len(tr) <= 2 else f"{len(tr)} of {n}"
        sh = share.get((f.get("model"), f["signal"], f["feature"]))
        lines.append(f"| {f.get('model', '')} | {f['signal']} | {f['feature']} | "
                     f"{_f(f['strength'], '.1f')} | {_size(f)} | "
                     f"{_f(None if sh is None else 100 * sh, '.0f')}{' %' if sh else ''} | "
                     f"{tr_s} |")
    if len(feats) > WHERE_ROWS:
        lines += ["", f"({len(feats) - WHERE_ROWS} more in diagnosis.json, `where`; every "
                  "trial's decomposition in `where_details`.)"]
    return lines


def verdict_model(d: dict[str, Any]) -> str | None:
    """The ranking entry that stands for the verdict: the named effect, the catch-all for
    ``unknown``, None for ``none``."""
    v = d["verdict"]["effect"]
    names = [r["effect"] for r in d["ranking"]]
    if v == "none" or d["verdict"].get("unknown_reason") == "unexplained_gap":
        return None
    if v == "unknown":
        return next((n for n in names if n == "catch_all"),
                    next((n for n in names if n not in ("null",)), None))
    return v if v in names else None


def trial_gap_closed(null: float, cand: float, floor: float) -> float:
    """Per-trial G = (null - candidate) / (null - floor) from the combined RMSEs."""
    den = null - floor
    return (null - cand) / den if den > 0 else math.nan


def _how_far_lines(d: dict[str, Any]) -> list[str]:
    """The HOW FAR table: per-trial RMSE of the published, null and verdict's models."""
    by = {r["effect"]: r for r in d["ranking"]}
    model = verdict_model(d)
    fl = d["noise_floor"]["per_trial"]
    lines = ["", "### How far: before / after (table 5 style, RMSE in m/s)", ""]
    if model is None:
        lead = ("Verdict `none`: no candidate is needed" if d["verdict"]["effect"] == "none"
                else "Verdict `unknown`: no candidate closes the gap")
        lines += [f"{lead}; the refit null against each trial's noise floor.", "",
                  "| trial | ΔVx published | ΔVy published | ΔVx null | ΔVy null | "
                  "floor Vx | floor Vy |", "|---|---|---|---|---|---|---|"]
        for t in d["trials"]:
            pub, nl = d["baseline"]["per_trial"][t], by["null"]["per_trial"][t]["heldout_rmse"]
            lines.append(f"| {t} | {_f(pub['vx'])} | {_f(pub['vy'])} | {_f(nl['vx'])} | "
                         f"{_f(nl['vy'])} | {_f(fl[t]['vx'])} | {_f(fl[t]['vy'])} |")
        return lines
    lab = model if model == d["verdict"]["effect"] else f"{model} ({d['verdict']['effect']})"
    lines += [f"The verdict's model: **+{lab}**, held out. G (trial) = (null − model) / "
              "(null − floor) from the trial's combined Vx, Vy RMSE; † the null is within "
              "10 % of the trial's floor, so its G divides by a small number.", "",
              f"| trial | ΔVx published | ΔVy published | ΔVx null | ΔVy null | ΔVx +{model} | "
              f"ΔVy +{model} | floor Vx | floor Vy | G (trial) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for t in d["trials"]:
        pub = d["baseline"]["per_trial"][t]
        nl = by["null"]["per_trial"][t]["heldout_rmse"]
        cv = by[model]["per_trial"][t]["heldout_rmse"]
        g = by[model]["per_trial"][t].get("gap_closed")
        if g is None:
            g = trial_gap_closed(nl["combined"], cv["combined"], fl[t]["combined"])
        small = nl["combined"] < 1.1 * fl[t]["combined"]
        lines.append(f"| {t} | {_f(pub['vx'])} | {_f(pub['vy'])} | {_f(nl['vx'])} | "
                     f"{_f(nl['vy'])} | {_f(cv['vx'])} | {_f(cv['vy'])} | {_f(fl[t]['vx'])} | "
                     f"{_f(fl[t]['vy'])} | {_f(g, '.2f')}{' †' if small else ''} |")
    return lines


def report_section(d: dict[str, Any], figures: list[str], fig_prefix: str = "gap/figures",
                   bench: dict[str, Any] | None = None) -> str:
    """Markdown of a diagnosis; figures referenced relative to results/.

    ``bench``: the blind benchmark's results (``results/bench/gap.json``), summarised at
    the end when given.
    """
    v = d["verdict"]
    fl = d["noise_floor"]["pooled"]
    lines = ["## Gap diagnosis", "", " ".join(where_sentences(d)), ""]
    lines += _where_lines(d)
    lines += ["", "### Verdict", ""]
    verdict_text = {
        "none": ("the base model explains the data to within the measurement noise"
                 if _null_within_floor(d)
                 else "the refit base model misses by a little more than the noise, and no "
                      "candidate closes enough of it to be named"),
        "unknown": ("a real gap that no candidate closes, the catch-all included"
                    if v.get("unknown_reason") == "unexplained_gap"
                    else "a real gap that no named candidate closes (the catch-all does)"),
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
