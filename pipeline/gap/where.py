"""WHERE: decompose the residual (measured - simulated) of every trial and signal.

Each feature is a number with a standard error from the measurement noise floor (the
estimation stage's std) and the *effective* sample size of correlated noise,
``N_eff = N (1 - rho) / (1 + rho)`` per window; its strength is value / std error (a
z-score).  Features with strength >= ``z_significant`` in at least one trial are
listed.  Decomposed are

* mean offset over the steady part (steady-speed error) and the start-up transient
  (first ``t_startup_s``) relative to it;
* amplitude of the residual at 0, f, 2f, 3f (tail-beat harmonics), and the measured vs
  simulated amplitude and phase of each harmonic;
* phase drift: the growth of the f / 2f residual from the first to the second half
  (a tail-beat-frequency mismatch grows linearly in time);
* the residual folded over the tail-beat cycle;
* the dependence on the distance to the nearest wall (near < ``wall_near_m``);
* residual power in the wave band (0.3-1.3 Hz) against the noise's expected share;
* trends across the regime (tail-beat frequency, xi, Ks) of the steady offset and the
  harmonic errors, and the drift of the refitted coefficients when each trial is
  fitted alone.

Both the *published* model (params.json as validated) and the *refit* null (pooled
coefficients, frequency and heading nuisances) are decomposed: the first says where
the validated model fails, the second what remains once the base model has done its
best.  The thresholds are :class:`pipeline.gap.options.WhereOptions`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.gap.candidates import PhysicsCandidate
from pipeline.gap.core import SIGNALS
from pipeline.gap.options import GapOptions, WhereOptions
from pipeline.identification.experiment import Experiment
from pipeline.model.params import FishParams

HARMONICS = ("0", "f", "2f", "3f")


def wall_distance(exp: Experiment) -> np.ndarray:
    """Distance (m) of the measured head position to the nearest tank wall."""
    L, W = exp.extra.get("tank_size_m", DEFAULT_TANK_SIZE_M)
    x, y = exp.outputs["x0"], exp.outputs["y0"]
    return np.maximum(np.minimum.reduce([x, L - x, y, W - y]), 0.0)


def noise_band_fraction(rho: float, band: tuple[float, float] | None = None,
                        dt: float = 1.0 / 30.0) -> float:
    """Fraction of an AR(1) noise's variance (lag-1 correlation ``rho``) in ``band``.

    The WHERE analysis compares a residual's in-band power with this expected share of
    the noise floor: correlated noise alone puts this much power in the band.
    ``band`` (Hz) defaults to :attr:`WhereOptions.band_hz`.
    """
    band = WhereOptions().band_hz if band is None else band
    w = np.linspace(0.0, np.pi, 4001)
    S = (1 - rho**2) / (1 - 2 * rho * np.cos(w) + rho**2)
    f = w / (2 * np.pi * dt)
    m = (f >= band[0]) & (f <= band[1])
    return float(np.trapezoid(S * m, w) / np.trapezoid(S, w))





def _neff(n: int, rho: float) -> float:
    return max(n * (1 - rho) / (1 + rho), 1.0)


def _harmonic_fit(t: np.ndarray, y: np.ndarray, f: float) -> np.ndarray:
    """Complex amplitudes c_0..c_3 (c_k: y ~ Re(c_k exp(i 2 pi k f t)))."""
    cols = [np.ones_like(t)]
    for k in (1, 2, 3):
        cols += [np.cos(2 * np.pi * k * f * t), np.sin(2 * np.pi * k * f * t)]
    A = np.stack(cols, axis=1)
    m = np.isfinite(y)
    if m.sum() < A.shape[1] + 2:
        return np.full(4, np.nan + 0j)
    c, *_ = np.linalg.lstsq(A[m], y[m], rcond=None)
    return np.array([c[0] + 0j] + [c[1 + 2 * i] - 1j * c[2 + 2 * i] for i in range(3)])


def decompose(exp: Experiment, r: np.ndarray, sim: np.ndarray, sigma: float, rho: float,
              options: WhereOptions | None = None) -> dict[str, Any]:
    """Features of one residual series ``r`` (signal ``sim`` simulated) with z-scores."""
    wo = options or WhereOptions()
    n_bins = wo.phase_bins
    t = exp.t - exp.t[0]
    f = exp.tail_beat_frequency
    T = float(t[-1])
    t_ss = min(wo.t_startup_s, T / 3)
    ss, tr = t >= t_ss, t < t_ss
    ok = np.isfinite(r)
    out: dict[str, Any] = {}
    n_ss = _neff(int((ss & ok).sum()), rho)
    n_tr = _neff(int((tr & ok).sum()), rho)
    mo = float(np.nanmean(r[ss]))
    out["mean_offset"] = {"value": mo, "z": abs(mo) / (sigma / math.sqrt(n_ss))}
    tv = float(np.nanmean(r[tr])) - mo if (tr & ok).any() else math.nan
    se = sigma * math.sqrt(1 / n_tr + 1 / n_ss)
    out["startup_transient"] = {"value": tv, "z": abs(tv) / se if math.isfinite(tv) else 0.0}
    c_r = _harmonic_fit(t[ss], r[ss], f)
    c_s = _harmonic_fit(t[ss], sim[ss], f)
    c_m = c_r + c_s  # measured = simulated + residual
    se_amp = sigma * math.sqrt(2.0 / n_ss)
    for k, h in enumerate(HARMONICS):
        amp = float(abs(c_r[k]))
        entry = {"value": amp, "z": amp / (se_amp if k else sigma / math.sqrt(n_ss)),
                 "amplitude_measured": float(abs(c_m[k])),
                 "amplitude_model": float(abs(c_s[k]))}
        if k:
            entry["phase_error_deg"] = float(np.degrees(np.angle(c_m[k] / c_s[k])))
            entry["amplitude_error"] = float(abs(c_m[k]) - abs(c_s[k]))
        out[f"harmonic_{h}"] = entry
    # phase drift: residual at the dominant harmonic, second half vs first half
    half = t_ss + (T - t_ss) / 2
    h1, h2 = ss & (t < half), t >= half
    if h1.sum() > 20 and h2.sum() > 20:
        a1 = np.abs(_harmonic_fit(t[h1], r[h1], f))[1:3]
        a2 = np.abs(_harmonic_fit(t[h2], r[h2], f))[1:3]
        g = float(np.max(a2 - a1))
        se_g = sigma * math.sqrt(2.0 / _neff(int(h1.sum()), rho) + 2.0 / _neff(int(h2.sum()), rho))
        out["phase_drift"] = {"value": g, "z": max(g, 0.0) / se_g}
    # folded over the tail-beat cycle (steady part)
    ph = np.mod(2 * np.pi * f * t, 2 * np.pi)
    bins = np.minimum((ph / (2 * np.pi) * n_bins).astype(int), n_bins - 1)
    means = np.array([np.nanmean(r[ss & (bins == b)] - mo) if np.any(ss & (bins == b))
                      else np.nan for b in range(n_bins)])
    rms_f = float(np.sqrt(np.nanmean(means**2)))
    out["phase_folded"] = {"value": rms_f,
                           "z": rms_f / (sigma / math.sqrt(n_ss / n_bins)),
                           "bins": means.tolist()}
    # wall proximity: residual (about its mean) near vs far
    d = wall_distance(exp)
    near, far = ok & (d < wo.wall_near_m), ok & (d >= wo.wall_near_m)
    if near.sum() > 15 and far.sum() > 15:
        rn = float(np.sqrt(np.mean((r[near] - mo) ** 2)))
        rf = float(np.sqrt(np.mean((r[far] - mo) ** 2)))
        n_near, n_far = _neff(int(near.sum()), rho), _neff(int(far.sum()), rho)
        se_w = sigma**2 * math.sqrt(2 / n_near + 2 / n_far)
        out["wall_proximity"] = {"value": rn - rf, "rms_near": rn, "rms_far": rf,
                                 "z": max(rn**2 - rf**2, 0.0) / se_w}
    # wave band power against the noise's share
    if ok.sum() > 60:
        rr = np.where(ok, r - np.nanmean(r), 0.0)
        spec = np.abs(np.fft.rfft(rr)) ** 2
        fr = np.fft.rfftfreq(rr.size, exp.dt)
        band = (fr >= wo.band_hz[0]) & (fr <= wo.band_hz[1])
        p_band = float(spec[band].sum() / max(spec.sum(), 1e-300)) * float(np.mean(rr**2))
        exp_band = sigma**2 * noise_band_fraction(rho, wo.band_hz, dt=exp.dt)
        se_b = exp_band * math.sqrt(2.0 / max(2 * band.sum(), 1))
        out["band_power"] = {"value": p_band, "expected_noise": exp_band,
                             "z": max(p_band - exp_band, 0.0) / max(se_b, 1e-300)}
    return out


def _corr_t(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    m = np.isfinite(x) & np.isfinite(y)
    if m.sum() < 4 or np.std(x[m]) == 0 or np.std(y[m]) == 0:
        return math.nan, 0.0
    r = float(np.corrcoef(x[m], y[m])[0, 1])
    k = int(m.sum())
    t = abs(r) * math.sqrt(k - 2) / math.sqrt(max(1 - r * r, 1e-12))
    return r, t


def regime_variables(exps: Sequence[Experiment]) -> dict[str, np.ndarray]:
    return {"tail_beat_frequency": np.array([e.tail_beat_frequency for e in exps]),
            "xi_deg": np.array([e.xi_deg for e in exps]),
            "ks_gmm_per_deg": np.array([np.nan if e.ks_gmm_per_deg is None
                                        else e.ks_gmm_per_deg for e in exps])}


def _coefficient_drift(drift_exps: list[Experiment], null: PhysicsCandidate,
                       refit: Sequence[str], params: FishParams | None, opts: GapOptions,
                       trends: list[dict], features: list[dict]) -> dict[str, Any]:
    """Each trial fitted alone: its refitted coefficients, and their trends over the
    regime (appended to ``trends`` and, when significant, ``features``)."""
    drift: dict[str, Any] = {}
    z_sig = opts.where.z_significant
    dids = [e.trial_id for e in drift_exps]
    dreg = regime_variables(drift_exps)
    for e in drift_exps:
        c = PhysicsCandidate(None, refit=refit, coefficients=null.coefficients_,
                             freq_rel_std=[opts.nuisance.freq_rel_std],
                             max_nfev=opts.fit.drift_max_nfev, params=params,
                             options=opts).fit([e], heldout=False)
        _, std = c.identifiable_()
        drift[e.trial_id] = {"coefficients": {k: c.coefficients_[k] for k in refit},
                             "std": {k: std.get(k) for k in refit}}
    for k in refit:
        y = np.array([drift[t]["coefficients"][k] for t in dids])
        for var, x in dreg.items():
            r, tstat = _corr_t(x, y)
            trends.append({"model": "per_trial_fit", "signal": "coefficient",
                           "feature": k, "variable": var, "r": r, "t": tstat})
            if tstat >= z_sig:
                features.append({"signal": "v", "feature": f"coefficient_drift_{k}_vs_{var}",
                                 "trials": dids, "strength": tstat, "value": r,
                                 "model": "per_trial_fit"})
    return drift


def analyse(
    exps: Sequence[Experiment],
    published_res: dict[str, dict[str, np.ndarray]],
    published_sim: dict[str, dict[str, np.ndarray]],
    null: PhysicsCandidate,
    floor: dict[str, Any],
    *,
    rho: dict[str, float] | None = None,
    refit: Sequence[str] = (),
    params: FishParams | None = None,
    drift_trials: Sequence[str] | None = None,
    options: GapOptions | None = None,
) -> dict[str, Any]:
    """The WHERE analysis: per-trial decomposition, significant features, regime trends.

    The coefficient drift (each trial fitted alone, when ``options.where.per_trial_fits``)
    runs on ``drift_trials`` (default: all): the costly part of the analysis, a few tens
    of simulations per trial.

    Returns a dict with ``features`` (the contract's ``where`` list), ``summary``
    (JSON-able details) and the arrays the figures need.
    """
    opts = options or GapOptions()
    wo = opts.where
    z_sig = wo.z_significant
    exps = list(exps)
    rho = rho or {}
    models = {"published": (published_res, published_sim),
              "refit": (null.insample_residuals_, null.predictions_)}
    decomp: dict[str, dict[str, dict[str, Any]]] = {m: {} for m in models}
    for m, (res, sims) in models.items():
        for e in exps:
            tid = e.trial_id
            decomp[m][tid] = {}
            for s in SIGNALS:
                sig = floor["per_trial"][tid][s]
                decomp[m][tid][s] = decompose(e, res[tid][s], sims[tid][s], sig,
                                              rho.get(tid, 0.5), wo)
    features = []
    for m in models:
        for s in SIGNALS:
            names = sorted({k for tid in decomp[m] for k in decomp[m][tid][s]})
            for feat in names:
                zs = {tid: decomp[m][tid][s][feat]["z"] for tid in decomp[m]
                      if feat in decomp[m][tid][s]}
                sig = [tid for tid, z in zs.items() if z >= z_sig]
                if sig:
                    vals = [decomp[m][tid][s][feat]["value"] for tid in sig]
                    features.append({"signal": s, "feature": feat, "trials": sig,
                                     "strength": float(np.median([zs[t] for t in sig])),
                                     "value": float(np.median(vals)), "model": m,
                                     "n_trials": len(zs)})
    # trends across the regime of the steady offset and the harmonic residuals
    reg = regime_variables(exps)
    trends = []
    ids = [e.trial_id for e in exps]
    for m in models:
        for s in SIGNALS:
            for feat in ("mean_offset", "harmonic_f", "harmonic_2f"):
                y = np.array([decomp[m][t][s][feat]["value"] for t in ids])
                for var, x in reg.items():
                    r, tstat = _corr_t(x, y)
                    trends.append({"model": m, "signal": s, "feature": feat, "variable": var,
                                   "r": r, "t": tstat})
                    if tstat >= z_sig:
                        features.append({"signal": s, "feature": f"trend_{feat}_vs_{var}",
                                         "trials": ids, "strength": tstat, "value": r,
                                         "model": m})
    # coefficient drift: each trial fitted alone (refit coefficients + its nuisances)
    drift_exps = [e for e in exps if drift_trials is None or e.trial_id in set(drift_trials)]
    drift: dict[str, Any] = {}
    if wo.per_trial_fits and refit and drift_exps:
        drift = _coefficient_drift(drift_exps, null, refit, params, opts, trends, features)
    features.sort(key=lambda d: -d["strength"])
    summary = {
        "z_significant": z_sig,
        "decomposition": {m: {t: {s: {k: {kk: vv for kk, vv in v.items() if kk != "bins"}
                                      for k, v in decomp[m][t][s].items()}
                                  for s in SIGNALS} for t in decomp[m]} for m in decomp},
        "trends": trends,
        "coefficient_drift": drift,
    }
    return {"features": features, "summary": summary, "decomposition": decomp,
            "drift": drift, "trends": trends, "regime": reg}
