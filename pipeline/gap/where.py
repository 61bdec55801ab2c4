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
* the dependence on the distance to the nearest wall (near < ``wall_near_m``) at equal
  time in the trial: the robots start and end near a wall, where the start-up and the
  model's accumulated drift also sit, so the squared residual is regressed on time
  first (per trial, and pooled over trials in ``wall_confound``);
* residual power in the wave band (0.3-1.3 Hz, steady part) against the noise's share;
* trends across the regime (tail-beat frequency, xi, Ks) of the steady offset and the
  harmonic errors, and the drift of the refitted coefficients when each trial is
  fitted alone.

Every feature carries its excess power (noise bias removed), so that
:func:`leading_features` ranks them by their share of the residual power -- the
report's plain-language sentences.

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
#: width (s) of the time bins within which wall proximity is compared (equal time in the
#: trial: the start-up and the end, where the robots meet the walls, are not the wall)
WALL_TIME_BIN_S = 1.0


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


def _time_bins(t: np.ndarray, width: float) -> np.ndarray:
    """Index of the time bin (``width`` s) of every sample."""
    return np.floor(np.asarray(t, float) / width).astype(int)


def _demean_by(y: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """``y`` minus its mean within each group (the projection off group dummies)."""
    _, inv = np.unique(groups, return_inverse=True)
    cnt = np.bincount(inv)
    return y - (np.bincount(inv, weights=y) / cnt)[inv]


def time_controlled_contrast(y: np.ndarray, near: np.ndarray, groups: np.ndarray,
                             rho: float, min_var: float = 0.0) -> tuple[float, float]:
    """Near-minus-far difference of ``y`` at equal time, and its standard error.

    The regression ``y ~ group dummies + near`` (Frisch-Waugh: both sides projected off
    the groups), with ``groups`` the time bins (per trial, or trial x time bin pooled):
    only samples that share a time bin with samples on the other side of the wall
    threshold inform the contrast.  The standard error is inflated for the series'
    correlation (``(1 + rho) / (1 - rho)``) and uses at least ``min_var`` as the
    residual variance.  (nan, inf) when near and far never share a bin.
    """
    x = _demean_by(near.astype(float), groups)
    sxx = float(np.sum(x * x))
    if sxx < 4.0:  # fewer than a few samples' worth of equal-time contrast
        return math.nan, math.inf
    yr = _demean_by(y, groups)
    c = float(np.sum(x * yr) / sxx)
    e = yr - c * x
    dof = max(y.size - np.unique(groups).size - 1, 1)
    s2 = max(float(np.sum(e * e)) / dof, min_var)
    infl = (1 + rho) / max(1 - rho, 1e-3)
    return c, math.sqrt(s2 * infl / sxx)


def _wall_feature(exp: Experiment, r: np.ndarray, mo: float, sigma: float, rho: float,
                  wo: WhereOptions) -> dict[str, Any] | None:
    """Residual power near a wall against far from it, at equal time in the trial.

    The robots start near a wall and end near one, where the start-up transient and the
    model's accumulated drift also sit: a raw near-vs-far contrast measures the time in
    the trial as much as the wall.  The contrast here is taken within time bins of
    ``WALL_TIME_BIN_S`` (the squared residual regressed on time first); the raw one is
    kept as ``z_uncontrolled``.
    """
    d = wall_distance(exp)
    ok = np.isfinite(r)
    near, far = ok & (d < wo.wall_near_m), ok & (d >= wo.wall_near_m)
    if near.sum() <= 15 or far.sum() <= 15:
        return None
    t = exp.t - exp.t[0]
    rn = float(np.sqrt(np.mean((r[near] - mo) ** 2)))
    rf = float(np.sqrt(np.mean((r[far] - mo) ** 2)))
    n_near, n_far = _neff(int(near.sum()), rho), _neff(int(far.sum()), rho)
    z_raw = max(rn**2 - rf**2, 0.0) / (sigma**2 * math.sqrt(2 / n_near + 2 / n_far))
    y = (r[ok] - mo) ** 2
    c, se = time_controlled_contrast(y, near[ok], _time_bins(t[ok], WALL_TIME_BIN_S), rho,
                                     min_var=2 * sigma**4)
    sep = math.isfinite(c)
    frac = float(near.sum() / ok.sum())
    return {"value": (math.sqrt(max(rf**2 + c, 0.0)) - rf) if sep else 0.0,
            "z": max(c, 0.0) / se if sep else 0.0, "z_uncontrolled": z_raw,
            "rms_near": rn, "rms_far": rf, "excess_ms_equal_time": c if sep else None,
            "separable": sep, "near_fraction": frac,
            "power": max(c, 0.0) * frac if sep else 0.0}


def _band_feature(exp: Experiment, r: np.ndarray, sigma: float, rho: float,
                  wo: WhereOptions, f_ss: float) -> dict[str, Any]:
    """Residual power in the wall-wave band against the noise's expected share.

    ``r`` is the steady part (the start-up's power is the start-up feature's);
    ``f_ss`` its fraction of the trial, which scales ``power`` to the whole trial.
    """
    ok = np.isfinite(r)
    rr = np.where(ok, r - np.nanmean(r), 0.0)
    spec = np.abs(np.fft.rfft(rr)) ** 2
    fr = np.fft.rfftfreq(rr.size, exp.dt)
    band = (fr >= wo.band_hz[0]) & (fr <= wo.band_hz[1])
    p_band = float(spec[band].sum() / max(spec.sum(), 1e-300)) * float(np.mean(rr**2))
    exp_band = sigma**2 * noise_band_fraction(rho, wo.band_hz, dt=exp.dt)
    se_b = exp_band * math.sqrt(2.0 / max(2 * band.sum(), 1))
    return {"value": p_band, "expected_noise": exp_band,
            "z": max(p_band - exp_band, 0.0) / max(se_b, 1e-300),
            "power": max(p_band - exp_band, 0.0) * f_ss}


def _harmonics(t: np.ndarray, r: np.ndarray, sim: np.ndarray, f: float, sigma: float,
               n_ss: float, f_ss: float, lines: dict[int, float] | None = None
               ) -> dict[str, dict[str, Any]]:
    """Residual, measured and simulated amplitude (and phase) at 0, f, 2f, 3f.

    ``power`` is the residual's excess mean square at the harmonic over the trial (its
    amplitude's noise bias removed), ``amplitude_share`` the part of it an amplitude
    error alone explains (the rest is a phase error).  ``lines``: k -> RMS amplitude
    (m/s) the measurement chain alone makes at k f (``noise_floor.measurement_lines``);
    the z-score and the power count only the amplitude beyond it (the soft threshold
    the verdict applies), so that nothing within the measurement's own lines leads.
    """
    lines = lines or {}
    c_r = _harmonic_fit(t, r, f)
    c_s = _harmonic_fit(t, sim, f)
    c_m = c_r + c_s  # measured = simulated + residual
    se_amp = sigma * math.sqrt(2.0 / n_ss)
    out = {}
    for k, h in enumerate(HARMONICS):
        amp = float(abs(c_r[k]))
        entry = {"value": amp, "z": amp / (se_amp if k else sigma / math.sqrt(n_ss)),
                 "amplitude_measured": float(abs(c_m[k])),
                 "amplitude_model": float(abs(c_s[k])), "power": 0.0}
        if k:  # harmonic 0 is the mean offset's (its power counted there)
            ae = float(abs(c_m[k]) - abs(c_s[k]))
            entry["phase_error_deg"] = float(np.degrees(np.angle(c_m[k] / c_s[k])))
            entry["amplitude_error"] = ae
            allow = math.sqrt(2.0) * float(lines.get(k, 0.0))  # RMS -> amplitude
            beyond = max(amp - allow, 0.0) if math.isfinite(amp) else 0.0
            if allow > 0:
                entry["measurement_allowance"] = allow
                entry["z"] = beyond / se_amp
            entry["power"] = max(beyond**2 - se_amp**2, 0.0) / 2 * f_ss
            entry["se"] = se_amp
            entry["amplitude_share"] = min(ae**2 / amp**2, 1.0) if amp > 0 else 0.0
        out[f"harmonic_{h}"] = entry
    return out


def _folded(r: np.ndarray, ss: np.ndarray, bins: np.ndarray, n_bins: int,
            mo: float) -> np.ndarray:
    """Mean residual (about ``mo``) per tail-beat phase bin over the steady part."""
    return np.array([np.nanmean(r[ss & (bins == b)] - mo) if np.any(ss & (bins == b))
                     else np.nan for b in range(n_bins)])


def _without_lines(t: np.ndarray, r: np.ndarray, ss: np.ndarray, f: float,
                   lines: dict[int, float]) -> np.ndarray:
    """``r`` with its harmonic lines (steady part) shrunk by the measurement's own
    amplitude ``lines`` (k -> RMS m/s; soft threshold)."""
    c = _harmonic_fit(t[ss], r[ss], f)
    out = np.array(r, float)
    for k in (1, 2, 3):
        amp, allow = abs(c[k]), math.sqrt(2.0) * float(lines.get(k, 0.0))
        if amp > 0 and allow > 0 and math.isfinite(amp):
            out = out - min(1.0, allow / amp) * np.real(c[k] * np.exp(2j * np.pi * k * f * t))
    return out


def decompose(exp: Experiment, r: np.ndarray, sim: np.ndarray, sigma: float, rho: float,
              options: WhereOptions | None = None, lines: dict[int, float] | None = None
              ) -> dict[str, Any]:
    """Features of one residual series ``r`` (signal ``sim`` simulated) with z-scores.

    Every feature carries ``power``: its excess mean square over the whole trial (m²/s²,
    noise bias removed), so that features compare by their share of the residual power
    (:func:`residual_power` gives the total).  ``lines``: the measurement chain's own
    gait-locked lines (k -> RMS m/s), discounted from the harmonics (:func:`_harmonics`).
    """
    wo = options or WhereOptions()
    n_bins = wo.phase_bins
    t = exp.t - exp.t[0]
    f = exp.tail_beat_frequency
    T = float(t[-1])
    t_ss = min(wo.t_startup_s, T / 3)
    ss, tr = t >= t_ss, t < t_ss
    ok = np.isfinite(r)
    n_ok = max(int(ok.sum()), 1)
    f_ss, f_tr = float((ss & ok).sum() / n_ok), float((tr & ok).sum() / n_ok)
    out: dict[str, Any] = {}
    n_ss = _neff(int((ss & ok).sum()), rho)
    n_tr = _neff(int((tr & ok).sum()), rho)
    mo = float(np.nanmean(r[ss]))
    m_tr = float(np.nanmean(r[tr & ok])) if (tr & ok).any() else math.nan
    # the offset's power: over the steady part, and in the start-up as far as the start-up
    # shares it (an offset from t = 0 on counts over the whole trial)
    shared = min(abs(mo), abs(m_tr)) if math.isfinite(m_tr) and mo * m_tr > 0 else 0.0
    out["mean_offset"] = {"value": mo, "z": abs(mo) / (sigma / math.sqrt(n_ss)),
                          "model_mean": float(np.nanmean(sim[ss])),
                          "power": max(mo**2 * f_ss + shared**2 * f_tr - sigma**2 / n_ss, 0.0)}
    tv = m_tr - mo
    se = sigma * math.sqrt(1 / n_tr + 1 / n_ss)
    # start-up: its mean's departure from the offset, and the excess of its variance over
    # the steady part's (a transient that oscillates has no mean)
    p_var = (float(np.nanvar(r[tr & ok]) - np.nanmean((r[ss & ok] - mo) ** 2))
             if (tr & ok).sum() > 1 else 0.0)
    z_mean = abs(tv) / se if math.isfinite(tv) else 0.0
    z_pow = max(p_var, 0.0) / (sigma**2 * math.sqrt(2 / n_tr + 2 / n_ss))
    p_mean = max(tv**2 - se**2, 0.0) if math.isfinite(tv) else 0.0
    out["startup_transient"] = {"value": tv, "z": max(z_mean, z_pow), "z_mean": z_mean,
                                "z_power": z_pow, "rms_excess": math.sqrt(max(p_var, 0.0)),
                                "mode": "mean" if z_mean >= z_pow else "power",
                                "t_startup_s": t_ss,
                                "power": (p_mean + max(p_var, 0.0)) * f_tr}
    out.update(_harmonics(t[ss], r[ss], sim[ss], f, sigma, n_ss, f_ss, lines))
    # phase drift: residual at the dominant harmonic, second half vs first half
    half = t_ss + (T - t_ss) / 2
    h1, h2 = ss & (t < half), t >= half
    if h1.sum() > 20 and h2.sum() > 20:
        a1 = np.abs(_harmonic_fit(t[h1], r[h1], f))[1:3]
        a2 = np.abs(_harmonic_fit(t[h2], r[h2], f))[1:3]
        g = float(np.max(a2 - a1))
        se_g = sigma * math.sqrt(2.0 / _neff(int(h1.sum()), rho) + 2.0 / _neff(int(h2.sum()), rho))
        out["phase_drift"] = {"value": g, "z": max(g, 0.0) / se_g, "power": 0.0}
    # folded over the tail-beat cycle (steady part; its power is the harmonics')
    ph = np.mod(2 * np.pi * f * t, 2 * np.pi)
    bins = np.minimum((ph / (2 * np.pi) * n_bins).astype(int), n_bins - 1)
    means = _folded(r, ss, bins, n_bins, mo)
    rms_f = float(np.sqrt(np.nanmean(means**2)))
    # its z: beyond the measurement's own lines (each shrunk by its allowance, as the
    # harmonics' are); the bins show the residual as it is
    rms_z = (float(np.sqrt(np.nanmean(_folded(_without_lines(t, r, ss, f, lines), ss, bins,
                                                  n_bins, mo) ** 2))) if lines else rms_f)
    out["phase_folded"] = {"value": rms_f,
                           "z": rms_z / (sigma / math.sqrt(n_ss / n_bins)),
                           "bins": means.tolist(), "power": 0.0}
    wall = _wall_feature(exp, r, mo, sigma, rho, wo)
    if wall is not None:
        out["wall_proximity"] = wall
    if (ss & ok).sum() > 60:
        out["band_power"] = _band_feature(exp, r[ss], sigma, rho, wo, f_ss)
    return out


def residual_power(r: np.ndarray, sigma: float) -> dict[str, float]:
    """Mean square of a residual series, the noise floor's share of it, its sample count."""
    ok = np.isfinite(r)
    return {"ms": float(np.mean(r[ok] ** 2)) if ok.any() else math.nan,
            "noise_ms": float(sigma**2), "n": int(ok.sum())}


def wall_confound(exps: Sequence[Experiment], residuals: dict[str, dict[str, np.ndarray]],
                  floor: dict[str, Any], rho: dict[str, float],
                  options: WhereOptions | None = None) -> dict[str, Any]:
    """Wall proximity against time in the trial, pooled over the trials, per signal.

    The squared residual (about each trial's steady offset, in units of the trial's
    noise floor) is regressed on trial intercepts and ``near`` (uncontrolled), and on
    trial intercepts, time-in-trial bins shared by all trials and ``near`` (controlled:
    trials near a wall compared with trials far from one at the same time).  Returns
    per signal the two excess powers (fractions of the floor), their z-scores, how
    near-a-wall correlates with time, and where in the trial the robots are near one.
    """
    wo = options or WhereOptions()
    out: dict[str, Any] = {}
    for s in SIGNALS:
        ys, nears, trial_idx, tbins, ts, rhos = [], [], [], [], [], []
        for i, e in enumerate(exps):
            r = np.asarray(residuals[e.trial_id][s], float)
            t = e.t - e.t[0]
            ok = np.isfinite(r)
            if ok.sum() < 30:
                continue
            ss = t >= min(wo.t_startup_s, float(t[-1]) / 3)
            mo = float(np.nanmean(r[ss]))
            sig = floor["per_trial"][e.trial_id][s]
            ys.append(((r[ok] - mo) / sig) ** 2)
            nears.append(wall_distance(e)[ok] < wo.wall_near_m)
            trial_idx.append(np.full(int(ok.sum()), i))
            tbins.append(_time_bins(t[ok], WALL_TIME_BIN_S))
            ts.append(t[ok])
            rhos.append(rho.get(e.trial_id, 0.5))
        if not ys:
            continue
        y, near = np.concatenate(ys), np.concatenate(nears)
        ti, tb, tt = np.concatenate(trial_idx), np.concatenate(tbins), np.concatenate(ts)
        r_med = float(np.median(rhos))
        c0, se0 = time_controlled_contrast(y, near, ti, r_med, min_var=2.0)
        c1, se1 = _two_way_contrast(y, near.astype(float), ti, tb, r_med)
        corr = float(np.corrcoef(near, tt)[0, 1]) if 0 < near.mean() < 1 else math.nan
        t_rel = np.concatenate([t / max(t[-1], 1e-9) for t in ts])
        out[s] = {"excess_uncontrolled": c0, "z_uncontrolled": _z(c0, se0),
                  "excess_equal_time": c1, "z_equal_time": _z(c1, se1),
                  "corr_near_time": corr, "near_fraction": float(near.mean()),
                  "near_fraction_startup": float(near[tt < wo.t_startup_s].mean())
                  if np.any(tt < wo.t_startup_s) else math.nan,
                  "near_fraction_last_quarter": float(near[t_rel >= 0.75].mean())
                  if np.any(t_rel >= 0.75) else math.nan}
    return out


def _z(c: float, se: float) -> float:
    return max(c, 0.0) / se if math.isfinite(c) and math.isfinite(se) and se > 0 else 0.0


def _two_way_contrast(y: np.ndarray, x: np.ndarray, g1: np.ndarray, g2: np.ndarray,
                      rho: float) -> tuple[float, float]:
    """OLS coefficient of ``x`` in ``y ~ dummies(g1) + dummies(g2) + x`` and its std error."""
    _, i1 = np.unique(g1, return_inverse=True)
    _, i2 = np.unique(g2, return_inverse=True)
    n1, n2 = i1.max() + 1, i2.max() + 1
    A = np.zeros((y.size, n1 + n2))
    A[np.arange(y.size), i1] = 1.0
    A[np.arange(y.size), n1 + i2] = 1.0
    A = A[:, :-1]  # one time bin is the reference (the trial intercepts carry the level)
    Q, _ = np.linalg.qr(A)
    xr = x - Q @ (Q.T @ x)
    sxx = float(xr @ xr)
    if sxx < 4.0:
        return math.nan, math.inf
    yr = y - Q @ (Q.T @ y)
    c = float(xr @ yr / sxx)
    e = yr - c * xr
    s2 = max(float(e @ e) / max(y.size - A.shape[1] - 1, 1), 2.0)
    return c, math.sqrt(s2 * (1 + rho) / max(1 - rho, 1e-3) / sxx)


#: the features that partition the residual power (the others re-express it)
POWER_FEATURES = ("mean_offset", "startup_transient", "harmonic_f", "harmonic_2f",
                  "harmonic_3f", "band_power", "wall_proximity")


def _kind(feat: str, amplitude_share: float) -> str:
    if feat.startswith("harmonic_"):
        return "harmonic amplitude" if amplitude_share >= 0.5 else "harmonic phase"
    return {"mean_offset": "mean offset", "startup_transient": "start-up",
            "band_power": "wave band", "wall_proximity": "wall proximity"}[feat]


def _signed(feat: str, kind: str, e: dict[str, Any]) -> float:
    """The feature's signed size: m/s (offsets, amplitudes), degrees (phase)."""
    if kind == "harmonic phase":
        return float(e.get("phase_error_deg", math.nan))
    if kind == "harmonic amplitude":
        return float(e.get("amplitude_error", math.nan))
    if feat == "startup_transient" and e.get("mode") == "power":
        return float(e.get("rms_excess", math.nan))
    if feat == "band_power":
        return math.sqrt(max(e.get("power", 0.0), 0.0))
    return float(e["value"])


def leading_features(details: dict[str, Any], model: str = "published",
                     z_sig: float | None = None, top: int | None = 3) -> list[dict[str, Any]]:
    """The features carrying the most residual power beyond the noise, strongest first.

    ``details``: the WHERE summary (``diagnosis.json``'s ``where_details``).  Per signal
    and feature, the excess power (:func:`decompose`'s ``power``) is summed over the
    trials where the feature is significant (z >= ``z_sig``) and expressed as a share of
    that signal's residual power over all trials.  Each entry names the signal, the
    feature, its kind (mean offset, start-up, harmonic amplitude or phase, wave band,
    wall proximity), the significant trials, the median signed size over them, the
    agreement of their signs, and what the refit null leaves of it (``refit``).
    ``top``: how many to return (None: all).
    """
    z_sig = details.get("z_significant", 3.0) if z_sig is None else z_sig
    dec = (details.get("decomposition") or {}).get(model) or {}
    pw = (details.get("power") or {}).get(model) or {}
    out = []
    for s in SIGNALS:
        tot = sum(pw[t][s]["n"] * pw[t][s]["ms"] for t in pw if s in pw[t]) or math.nan
        noise = sum(pw[t][s]["n"] * pw[t][s]["noise_ms"] for t in pw if s in pw[t])
        for feat in POWER_FEATURES:
            rows = [(t, dec[t][s][feat]) for t in dec if feat in dec[t].get(s, {})]
            sig = [(t, e) for t, e in rows if e["z"] >= z_sig]
            if not sig:
                continue
            n = {t: pw.get(t, {}).get(s, {}).get("n", 1) for t, _ in sig}
            p = sum(n[t] * e.get("power", 0.0) for t, e in sig)
            if p <= 0:
                continue
            ash = sum(n[t] * e.get("power", 0.0) * e.get("amplitude_share", 1.0)
                      for t, e in sig) / p
            kind = _kind(feat, ash)
            mode = (_majority([e.get("mode", "mean") for _, e in sig])
                    if feat == "startup_transient" else None)
            vals = np.array([_signed(feat, kind, {**e, "mode": mode} if mode else e)
                             for _, e in sig])
            med = float(np.nanmedian(vals))
            agree = float(np.mean(np.sign(vals) == np.sign(med))) if med else 0.0
            out.append({"model": model, "signal": s, "feature": feat, "kind": kind,
                        "power": p, "share": p / tot, "noise_share": noise / tot,
                        "trials": [t for t, _ in sig], "n_trials": len(rows),
                        "value": med, "sign_agreement": agree,
                        "strength": float(np.median([e["z"] for _, e in sig])),
                        "t_startup_s": float(np.median([e.get("t_startup_s", 3.0)
                                                        for _, e in sig])),
                        "model_mean": float(np.nanmedian([e.get("model_mean", math.nan)
                                                          for _, e in sig]))
                        if feat == "mean_offset" else None,
                        "from_start": _from_start(dec, s, [t for t, _ in sig], z_sig)
                        if feat == "mean_offset" else None,
                        "mode": mode,
                        "refit": _refit_left(details, s, feat, kind, z_sig)
                        if model != "refit" else None})
    out.sort(key=lambda d: -d["power"])
    return out if top is None else out[:top]


def _majority(xs: list[str]) -> str:
    return max(set(xs), key=xs.count)


def _from_start(dec: dict[str, Any], s: str, trials: list[str], z_sig: float) -> bool:
    """Whether an offset runs through the start-up (no start-up departure from it) in
    most of ``trials``."""
    flat = [dec[t][s].get("startup_transient", {}).get("z", 0.0) < z_sig for t in trials]
    return bool(flat) and sum(flat) >= len(flat) / 2


def _refit_left(details: dict[str, Any], s: str, feat: str, kind: str,
                z_sig: float) -> dict[str, Any]:
    """The same feature in the refit null's residual: its significant trials and size."""
    dec = (details.get("decomposition") or {}).get("refit") or {}
    sig = [dec[t][s][feat] for t in dec if feat in dec[t].get(s, {})
           and dec[t][s][feat]["z"] >= z_sig]
    return {"n_trials": len(sig), "value": float(np.nanmedian([_signed(feat, kind, e)
                                                             for e in sig]))
            if sig else None}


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
    power: dict[str, dict[str, dict[str, Any]]] = {m: {} for m in models}
    allowance = ((floor.get("measurement_lines") or {}).get("allowance") or {})
    lines = {s: {int(k): float(v) for k, v in (allowance.get(s) or {}).items()
                 if v is not None and math.isfinite(v)} for s in SIGNALS}
    for m, (res, sims) in models.items():
        for e in exps:
            tid = e.trial_id
            decomp[m][tid], power[m][tid] = {}, {}
            for s in SIGNALS:
                sig = floor["per_trial"][tid][s]
                decomp[m][tid][s] = decompose(e, res[tid][s], sims[tid][s], sig,
                                              rho.get(tid, 0.5), wo, lines[s])
                power[m][tid][s] = residual_power(res[tid][s], sig)
    features = []
    for m in models:
        for s in SIGNALS:
            names = sorted({k for tid in decomp[m] for k in decomp[m][tid][s]})
            for feat in names:
                zs = {tid: decomp[m][tid][s][feat]["z"] for tid in decomp[m]
                      if feat in decomp[m][tid][s]}
                sig = [tid for tid, z in zs.items() if z >= z_sig]
                if sig:
                    entries = [decomp[m][tid][s][feat] for tid in sig]
                    mode = _majority([e.get("mode", "mean") for e in entries])
                    # a start-up that differs in power, not in mean: its excess RMS
                    key = "rms_excess" if mode == "power" else "value"
                    features.append({"signal": s, "feature": feat, "trials": sig,
                                     "strength": float(np.median([zs[t] for t in sig])),
                                     "value": float(np.median([e[key] for e in entries])),
                                     "model": m, "n_trials": len(zs),
                                     **({"mode": mode} if "mode" in entries[0] else {})})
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
        "power": power,
        "wall_confound": {m: wall_confound(exps, models[m][0], floor, rho, wo)
                          for m in models},
        "trends": trends,
        "coefficient_drift": drift,
    }
    summary["leading"] = {m: leading_features(summary, m, z_sig, top=5) for m in models}
    return {"features": features, "summary": summary, "decomposition": decomp,
            "drift": drift, "trends": trends, "regime": reg}
