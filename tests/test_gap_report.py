"""The gap section in words: leading features, the wall-vs-time confound, `none`, How far.

Diagnoses are constructed from known residuals (no fit): the WHERE analysis
(:func:`pipeline.gap.where.analyse`) runs on them and the report is read back.
"""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.gap.options import GapOptions
from pipeline.gap.report import report_section, where_sentences
from pipeline.gap.where import analyse, leading_features
from pipeline.identification.experiment import Experiment

FPS, DURATION_S, F_TAIL, SIGMA = 30.0, 15.0, 1.6, 0.002
IDS = ("JN1_w20_xi10", "JN2_w20_xi70", "JN3_w20_xi10")


def _trial(tid: str, rng: np.random.Generator, *, vy_offset: float = 0.0,
           startup_burst: float = 0.0, near_wall_start_end: bool = False,
           vx_line_2f: float = 0.0):
    """One trial: an experiment, the model's signals and the measured ones.

    ``vy_offset``: a constant Vy offset from t = 0 on; ``startup_burst``: a decaying
    oscillation (amplitude, m/s) the model lacks in the first seconds;
    ``near_wall_start_end``: the robot starts 0.3 m from a wall, leaves it by t = 3.5 s
    and meets one again from t = 12 s (otherwise it stays in the middle of the tank);
    ``vx_line_2f``: a line at twice the tail-beat frequency (amplitude, m/s) in Vx.
    """
    t = np.arange(0.0, DURATION_S, 1 / FPS)
    w = 2 * np.pi * F_TAIL
    sim = {"vx": 0.2 + 0.01 * np.sin(2 * w * t), "vy": 0.02 * np.sin(w * t)}
    meas = {s: sim[s] + SIGMA * rng.standard_normal(t.size) for s in sim}
    meas["vy"] = meas["vy"] + vy_offset
    meas["vx"] = meas["vx"] + vx_line_2f * np.sin(2 * w * t + 0.7)
    burst = startup_burst * np.exp(-t / 1.0) * np.sin(2 * np.pi * 3.1 * t)
    meas["vx"], meas["vy"] = meas["vx"] + burst, meas["vy"] + burst
    if near_wall_start_end:  # wall at x = 0 and x = 5 m: near = closer than 0.8 m
        x = np.where(t < 12.0, 0.3 + 0.5 * t / 3.5, 4.4 + 0.05 * (t - 12.0))
    else:
        x = 1.5 + 0.1 * t
    y = np.full_like(t, 2.0)
    outputs = {**meas, "x0": x, "y0": y, "v": np.hypot(meas["vx"], meas["vy"])}
    stds = {s: np.full_like(t, SIGMA) for s in outputs}
    exp = Experiment(trial_id=tid, joint=tid[:3], ks_gmm_per_deg=None,
                     xi_deg=float(tid[-2:]), tail_beat_frequency=F_TAIL, t=t,
                     outputs=outputs, stds=stds, initial_pose=(x[0], y[0], 0.0),
                     omega=20.0, extra={"tank_size_m": (5.0, 4.0)})
    return exp, sim, {s: meas[s] - sim[s] for s in sim}


def _diagnosis(trials, verdict: str = "unknown", model_gain: float = 0.5,
               published_vx_offset: float = 0.0, allowance: dict | None = None) -> dict:
    """A diagnosis dict of the schema report_section reads, its WHERE part computed.

    The published model and the refit null share the residuals (the published one
    shifted by ``published_vx_offset`` in Vx); the verdict's model (``servo_lag`` for a
    named verdict, the catch-all for ``unknown``) removes ``model_gain`` of each trial's
    excess over the floor.  ``allowance``: the measurement chain's own lines
    (signal -> "k" -> RMS m/s), as the gap stage records them in the noise floor.
    """
    exps = [e for e, _, _ in trials]
    res = {e.trial_id: r for e, _, r in trials}
    pub = {t: {"vx": r["vx"] + published_vx_offset, "vy": r["vy"]} for t, r in res.items()}
    sims = {e.trial_id: s for e, s, _ in trials}
    rmse = {t: {s: float(np.sqrt(np.mean(r[s] ** 2))) for s in r} for t, r in res.items()}
    rmse_pub = {t: {s: float(np.sqrt(np.mean(r[s] ** 2))) for s in r} for t, r in pub.items()}
    for r in rmse.values():
        r["combined"] = math.hypot(r["vx"], r["vy"]) / math.sqrt(2)
    fl = {"vx": SIGMA, "vy": SIGMA, "combined": SIGMA}
    floor = {"pooled": fl, "per_trial": {t: dict(fl) for t in res},
             "measurement_lines": {"used": bool(allowance), "allowance": allowance or {}}}
    null = SimpleNamespace(insample_residuals_=res, predictions_=sims)
    opts = GapOptions.from_dict({"where": {"per_trial_fits": False}})
    w = analyse(exps, pub, sims, null, floor, rho={t: 0.0 for t in res}, options=opts)

    def scaled(g: float) -> dict:
        per = {t: {"heldout_rmse": {s: fl[s] + (1 - g) * (v - fl[s]) for s, v in r.items()}}
               for t, r in rmse.items()}
        pooled = {s: float(np.mean([p["heldout_rmse"][s] for p in per.values()]))
                  for s in ("vx", "vy", "combined")}
        return {"per_trial": per, "heldout_rmse": pooled}

    model = {"none": None, "unknown": "catch_all"}.get(verdict, verdict)
    ranking = [{"effect": "null", **scaled(0.0), "gap_closed": 0.0, "delta_bic": 0.0,
                "p_first": 0.0, "params": {"size": 0.0}, "passes": False}]
    if model:
        ranking.insert(0, {"effect": model, **scaled(model_gain), "gap_closed": model_gain,
                           "delta_bic": -50.0, "p_first": 1.0, "params": {}, "passes": True})
    pooled_pub = {s: float(np.mean([r[s] for r in rmse_pub.values()])) for s in ("vx", "vy")}
    return {
        "verdict": {"effect": verdict, "gap_closed": model_gain if model else 0.0,
                    "confidence": 1.0},
        "noise_floor": floor,
        "baseline": {"rmse": pooled_pub, "per_trial": rmse_pub},
        "null": {"heldout_rmse": ranking[-1]["heldout_rmse"]},
        "ranking": ranking,
        "trials": {e.trial_id: {"joint": e.joint, "xi_deg": e.xi_deg, "fitted": True}
                   for e in exps},
        "refit_coefficients": ["cma", "cd0"],
        "effective_sample_size": {"n": 1350, "n_eff": 1350},
        "where": w["features"],
        "where_details": w["summary"],
    }


@pytest.fixture(scope="module")
def vy_offset_diagnosis():
    rng = np.random.default_rng(3)
    trials = [_trial(t, rng, vy_offset=0.013 if k < 2 else 0.0) for k, t in enumerate(IDS)]
    return _diagnosis(trials, verdict="unknown")


def test_sentence_names_the_vy_offset_and_its_trials(vy_offset_diagnosis):
    d = vy_offset_diagnosis
    lead = leading_features(d["where_details"], "published")[0]
    assert (lead["signal"], lead["kind"]) == ("vy", "mean offset")
    assert sorted(lead["trials"]) == sorted(IDS[:2])
    assert lead["share"] > 0.8  # the offset dominates the residual power
    sentences = where_sentences(d)
    assert 2 <= len(sentences) <= 5
    s = sentences[1]  # the first feature sentence follows the verdict's
    assert s.startswith("Vy is offset by +")
    size = float(re.search(r"offset by \+(\d+\.\d) mm/s", s).group(1))
    assert abs(size - 13.0) < 0.5
    assert "2 of 3 trials" in s and IDS[0] in s and IDS[1] in s and IDS[2] not in s
    assert "course is turned" in s  # the physical reading of a lateral offset
    # the section opens with the sentences, then the (short) z-score table
    md = report_section(d, [])
    assert md.startswith("## Gap diagnosis\n\n" + " ".join(sentences))
    assert md.index("Vy is offset") < md.index("### Where") < md.index("### Which")


def test_how_far_shows_the_verdict_model_and_numeric_g_per_trial(vy_offset_diagnosis):
    for verdict, model in (("unknown", "catch_all"), ("servo_lag", "servo_lag")):
        d = {**vy_offset_diagnosis, **_diagnosis_like(vy_offset_diagnosis, verdict)}
        md = report_section(d, [])
        how = md[md.index("### How far"):]
        assert f"ΔVx +{model}" in how
        rows = [r for r in how.splitlines() if r.startswith(("| JN1", "| JN2", "| JN3"))]
        assert len(rows) == 3
        for r in rows:
            cells = [c.strip() for c in r.strip("|").split("|")]
            g = float(cells[-1].rstrip(" †"))
            assert abs(g - 0.5) < 1e-6  # the model removes half of each trial's excess
            if cells[0] in IDS[:2]:  # the offset trials: the verdict's column is not the null's
                assert float(cells[6]) < float(cells[4])


def _diagnosis_like(d: dict, verdict: str) -> dict:
    """``d`` with its verdict (and the verdict's ranking entry) renamed."""
    model = "catch_all" if verdict == "unknown" else verdict
    ranking = [dict(r, effect=model) if r["effect"] not in ("null",) else r
               for r in d["ranking"]]
    return {"verdict": dict(d["verdict"], effect=verdict), "ranking": ranking}


def test_wall_proximity_confounded_with_time_is_not_the_lead():
    # the residual is large only in the start-up, which is also where the robots are
    # near a wall (and they meet one again at the end, where the residual is plain noise)
    rng = np.random.default_rng(5)
    trials = [_trial(t, rng, startup_burst=0.02, near_wall_start_end=True) for t in IDS]
    d = _diagnosis(trials, verdict="unknown")
    dec = d["where_details"]["decomposition"]["published"]
    raw = [dec[t][s]["wall_proximity"]["z_uncontrolled"] for t in IDS for s in ("vx", "vy")]
    ctl = [dec[t][s]["wall_proximity"]["z"] for t in IDS for s in ("vx", "vy")]
    assert min(raw) > 3.0  # uncontrolled, the wall would be "significant" everywhere
    assert max(ctl) < 3.0  # at equal time in the trial it is not
    leads = leading_features(d["where_details"], "published", top=None)
    assert leads[0]["kind"] == "start-up"
    assert all(lead["feature"] != "wall_proximity" for lead in leads)
    sentences = where_sentences(d)
    assert "start-up" in sentences[1]
    assert not any("near a wall at equal time by" in s for s in sentences)
    assert "Wall proximity is compared at equal time" in sentences[-1]
    md = report_section(d, [])
    table = md[md.index("### Where"):md.index("### Verdict")]
    first_row = next(r for r in table.splitlines() if r.startswith("| published"))
    assert "wall_proximity" not in first_row


def test_none_verdict_says_so_first_and_nothing_exceeds_the_floor():
    rng = np.random.default_rng(7)
    d = _diagnosis([_trial(t, rng) for t in IDS], verdict="none")
    assert not [f for f in d["where"] if f["model"] == "published"
                and f["feature"] in ("mean_offset", "startup_transient", "harmonic_f")]
    sentences = where_sentences(d)
    assert sentences[0].startswith("**The model explains the measurements within the "
                                   "measurement's own error**")
    assert "no candidate physics is needed" in sentences[0]
    assert sentences[1].startswith("Nothing exceeds the floor")
    md = report_section(d, [])
    how = md[md.index("### How far"):]
    assert "no candidate is needed" in how and "floor Vx" in how and "+" not in how.split(
        "\n| trial")[1].splitlines()[0]


def test_none_verdict_with_wrong_published_coefficients_says_the_refit_removes_it():
    rng = np.random.default_rng(11)
    d = _diagnosis([_trial(t, rng) for t in IDS], verdict="none", published_vx_offset=-0.02)
    sentences = where_sentences(d)
    assert sentences[0].startswith("**The model explains the measurements")
    assert sentences[1].startswith("Nothing exceeds the floor")
    assert sentences[2].startswith("With the published coefficients, Vx mean offset in all 3")
    assert sentences[2].endswith("refitting the coefficients removes it.")


def test_a_line_within_the_measurements_own_lines_does_not_lead():
    # every trial has a 6 mm/s line at 2f in Vx: a gap, unless the measurement chain
    # itself makes such a line (its allowance, RMS = amplitude / sqrt 2, a bit above it)
    rng = np.random.default_rng(13)
    trials = [_trial(t, rng, vx_line_2f=0.006) for t in IDS]
    lead = leading_features(_diagnosis(trials, "unknown")["where_details"], "refit")[0]
    assert (lead["signal"], lead["feature"]) == ("vx", "harmonic_2f")
    assert len(lead["trials"]) == 3
    d = _diagnosis(trials, "none", allowance={"vx": {"2": 1.2 * 0.006 / math.sqrt(2)}})
    assert not leading_features(d["where_details"], "refit", top=None)
    assert not d["where"]  # neither the harmonic nor the folded cycle is left over
    assert where_sentences(d)[1].startswith("Nothing exceeds the floor: no feature")
    # the line's size is still on record
    dec = d["where_details"]["decomposition"]["refit"][IDS[0]]["vx"]["harmonic_2f"]
    assert abs(dec["value"] - 0.006) < 0.001 and dec["measurement_allowance"] > dec["value"]


def test_unexplained_gap_says_no_candidate_closes_it_and_shows_no_model(vy_offset_diagnosis):
    d = vy_offset_diagnosis
    excess = d["null"]["heldout_rmse"]["combined"] / d["noise_floor"]["pooled"]["combined"]
    assert excess > 2.0  # the fixture's null misses by more than twice the floor
    d = {**d, "verdict": {"effect": "unknown", "unknown_reason": "unexplained_gap",
                          "gap_closed": 0.0, "confidence": 0.9},
         "ranking": [r for r in d["ranking"] if r["effect"] == "null"]}
    first = where_sentences(d)[0]
    assert first.startswith(f"**The model misses the measurements by {excess:.1f}× their own")
    assert "no candidate closes the gap, the catch-all included" in first
    md = report_section(d, [])
    how = md[md.index("### How far"):]
    assert "Verdict `unknown`: no candidate closes the gap" in how
    assert "ΔVx +" not in how  # no verdict model to show
    assert "no candidate closes, the catch-all included" in md[md.index("### Verdict"):]


def test_none_verdict_above_the_floor_does_not_claim_the_model_explains(vy_offset_diagnosis):
    # a null a little above the floor (between the gap-exists and the unexplained-gap
    # factors) with no candidate passing: "none", but not "explains within the error"
    d = vy_offset_diagnosis
    fl = d["noise_floor"]["pooled"]["combined"]
    d = {**d, "verdict": {"effect": "none", "gap_closed": 0.0, "confidence": 0.9},
         "null": {"heldout_rmse": {"vx": 1.5 * fl, "vy": 1.5 * fl, "combined": 1.5 * fl}},
         "ranking": [r for r in d["ranking"] if r["effect"] == "null"]}
    first = where_sentences(d)[0]
    assert first.startswith("**The refit model misses the measurements by 1.5× their own")
    assert "explains" not in first
