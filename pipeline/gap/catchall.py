"""The catch-all candidate: the flexible alternative to the named effects.

Sparse regression, pooled over trials, of the null residual on tail-beat-phase harmonics
x (1, speed, f, xi, Ks), speed polynomials and the start-up transient, tank position and
position x velocity terms and the measured turn, features chosen by leave-one-trial-out
prediction; then per-trial tail-beat harmonics, cross-validated over alternating cycles.
Held out: the regression fitted on the other trials.  When it closes much more of the gap
than any named effect the gap is real but "unknown" (docs/decisions/gap-catch-all.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from pipeline.contract import DEFAULT_TANK_SIZE_M
from pipeline.gap.core import SIGNALS
from pipeline.gap.library import Candidate, register_candidate
from pipeline.gap.options import CatchAllOptions, GapOptions
from pipeline.gap.wave import turn_regressors
from pipeline.identification.experiment import Experiment

#: relative ridge of the selected features' normal equations (numerical safety only)
SELECTION_RIDGE = 1e-8
#: default relative ridge of the per-trial harmonic fit: keeps the normal matrix of a
#: short trial well conditioned without shrinking a real harmonic noticeably
BAND_RIDGE = 1e-2


def _ridge(X: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    m = np.isfinite(y) & np.all(np.isfinite(X), axis=1)
    X, y = X[m], y[m]
    A = X.T @ X
    return np.linalg.solve(A + lam * np.trace(A) / max(A.shape[0], 1) * np.eye(A.shape[0]),
                           X.T @ y)



HARMONICS = (1, 2, 3)
TURN_FEATURE_LAGS_S = (0.0, 0.4)
#: names of the columns of :func:`catchall_features` (u: cycle-averaged model speed /
#: 0.3 m/s; f, xi, Ks normalised; x, y: tank position in -1..1; turn: the measured
#: turn's velocity change, :func:`turn_regressor`)
CATCHALL_FEATURE_NAMES = (
    "1", "u", "u^2", "u^3", "du/dt", "vx_model", "vy_model", "exp(-t)", "t exp(-t)",
    *[f"{fn}({k}phi){'' if m == '1' else ' ' + m}" for k in HARMONICS
      for m in ("1", "u", "f", "xi", "Ks") for fn in ("cos", "sin")],
    *[f"{pos}{v}" for pos in ("x", "y", "x^2", "y^2", "xy") for v in ("", " vx", " vy")],
    *[f"turn_{c}(lag {tau:g} s)" for tau in TURN_FEATURE_LAGS_S for c in ("vx", "vy")],
)


def catchall_features(exp: Experiment, sim: dict[str, np.ndarray]) -> np.ndarray:
    """Regressors of the flexible candidate for one trial (N, F).

    Built from the null model's own outputs (speed, transient), the drive (tail-beat
    phase, f, xi, Ks) and the measured track (tank position): what the named effects
    act through, without their physics.
    """
    t = exp.t - exp.t[0]
    f = exp.tail_beat_frequency
    ph = 2 * np.pi * f * t
    vx, vy = sim["vx"], sim["vy"]
    speed = np.hypot(vx, vy)
    # cycle-averaged speed: the slow part that drag/thrust effects change
    # (at most the trial's length: convolve(mode="same") returns the longer of the two,
    # so a short trial or a wrongly low f would otherwise change the feature's length)
    n = min(max(1, int(round(1.0 / (f * exp.dt)))), speed.size)
    u = np.convolve(np.nan_to_num(speed), np.ones(n) / n, mode="same")
    u_n = u / 0.3
    du = np.gradient(u, exp.t)
    L, W = exp.extra.get("tank_size_m", DEFAULT_TANK_SIZE_M)
    xn = 2 * exp.outputs["x0"] / L - 1
    yn = 2 * exp.outputs["y0"] / W - 1
    f_n = (f - 1.8) / 0.4
    xi_n = (exp.xi_deg - 40.0) / 30.0
    ks_n = 0.0 if exp.ks_gmm_per_deg is None else exp.ks_gmm_per_deg / 100.0
    cols = [np.ones_like(t), u_n, u_n**2, u_n**3, du, vx / 0.3, vy / 0.3,
            np.exp(-t / 1.0), t * np.exp(-t / 1.0)]
    for k in HARMONICS:
        c, s = np.cos(k * ph), np.sin(k * ph)
        for m in (1.0, u_n, f_n, xi_n, ks_n):
            cols += [c * m, s * m]
    for pos in (xn, yn, xn * xn, yn * yn, xn * yn):
        cols += [pos, pos * vx / 0.3, pos * vy / 0.3]
    # a turn seen in the measured heading (slow, whatever turned the robot), at two lags
    turns = turn_regressors(exp, sim, TURN_FEATURE_LAGS_S)
    for tau in TURN_FEATURE_LAGS_S:
        a = turns[tau] if turns is not None else {"vx": np.zeros_like(t), "vy": np.zeros_like(t)}
        cols += [a["vx"], a["vy"]]
    X = np.stack([np.broadcast_to(np.asarray(c, float), t.shape) for c in cols], axis=1)
    return np.nan_to_num(X)


def _solve_subset(A: np.ndarray, b: np.ndarray, S: list[int]) -> np.ndarray:
    M = A[np.ix_(S, S)]
    return np.linalg.solve(M + SELECTION_RIDGE * np.diag(np.diag(M) + 1e-300), b[S])


def forward_select(Xs: list[np.ndarray], ys: list[np.ndarray], yh: list[np.ndarray], *,
                   options: CatchAllOptions | None = None) -> list[int]:
    """Columns chosen greedily by leave-one-trial-out prediction error.

    ``Xs``: each training trial's features; ``ys``: its in-sample target (what a fit
    learns from); ``yh``: its held-out target (what the left-out trial is scored on).
    All from per-trial Gram matrices, so each step costs a few small solves.  A feature
    is taken while it lowers the pooled SSE by ``options.selection_min_gain`` and its
    per-trial relative gains are consistent (mean ``options.selection_t`` standard
    errors above 0), at most ``options.max_features``.
    """
    co = options or CatchAllOptions()
    K = len(Xs)
    if K < 2:
        return []
    A = [X.T @ X for X in Xs]
    b = [X.T @ y for X, y in zip(Xs, ys, strict=True)]
    c = [X.T @ y for X, y in zip(Xs, yh, strict=True)]
    yy = [float(y @ y) for y in yh]
    A_all, b_all = sum(A), sum(b)

    def loto(S: list[int]) -> np.ndarray:
        sse = np.array(yy, float)
        if not S:
            return sse
        for k in range(K):
            beta = _solve_subset(A_all - A[k], b_all - b[k], S)
            sse[k] += -2 * float(beta @ c[k][S]) + float(beta @ A[k][np.ix_(S, S)] @ beta)
        return sse

    def accepted(new: np.ndarray, old: np.ndarray) -> bool:
        # pooled gain, and the per-trial relative gains consistent (one-standard-error
        # rule: their mean at least selection_t standard errors above 0) -- with 3-4
        # trials a feature that fits one trial's tracking error lowers the pooled sum
        # while the other folds get worse
        if not new.sum() < old.sum() * (1.0 - co.selection_min_gain):
            return False
        d = 1.0 - new / np.maximum(old, 1e-300)
        se = d.std(ddof=1) / math.sqrt(d.size)
        return bool(d.mean() > co.selection_t * se)

    chosen: list[int] = []
    current = loto(chosen)
    usable = [j for j in range(A_all.shape[0]) if A_all[j, j] > 0]
    while len(chosen) < co.max_features:
        trials = sorted(((loto([*chosen, j]), j) for j in usable if j not in chosen),
                        key=lambda x: x[0].sum())
        pick = next(((sse, j) for sse, j in trials if accepted(sse, current)), None)
        if pick is None:
            break
        current, j = pick
        chosen.append(j)
    return chosen


def harmonic_basis(exp: Experiment, sim: dict[str, np.ndarray], *,
                   slow: str = "quadratic") -> np.ndarray:
    """Per-trial flexible terms: tail-beat harmonics 1..3 x (1, speed), and the slow
    terms ``slow``: "quadratic" (a constant, t/T, (t/T)^2), "constant" or "none".

    Cross-validation over alternating cycles cannot hold out a slow term (both folds
    share it), so a per-trial trend is fitted nearly in sample; a per-trial constant
    takes only a trial's offset (docs/decisions/gap-catch-all-trend.md).
    """
    t = exp.t - exp.t[0]
    T = max(float(t[-1]), 1.0)
    ph = 2 * np.pi * exp.tail_beat_frequency * t
    u = np.hypot(np.nan_to_num(sim["vx"]), np.nan_to_num(sim["vy"])) / 0.3
    if slow not in ("quadratic", "constant", "none"):
        raise ValueError(f"per-trial slow terms {slow!r}: quadratic, constant or none")
    cols = [] if slow == "none" else [np.ones_like(t)]
    if slow == "quadratic":
        cols += [t / T, (t / T) ** 2]
    for k in (1, 2, 3):
        for m in (1.0, u):
            cols += [np.cos(k * ph) * m, np.sin(k * ph) * m]
    return np.stack([np.broadcast_to(np.asarray(c, float), t.shape) for c in cols], axis=1)


def harmonic_fit(exp: Experiment, r: np.ndarray, sim: dict[str, np.ndarray], *,
                 penalty: float = BAND_RIDGE, slow: str = "quadratic"
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """In-sample fit, in-trial CV prediction and parameter count of the harmonic terms.

    CV folds alternate whole tail-beat cycles: the fold pattern's period (two cycles,
    f/2) is not in the harmonic basis, so it cannot alias into it.  ``penalty`` is the
    ridge penalty relative to the mean eigenvalue of the normal matrix.
    """
    X = harmonic_basis(exp, sim, slow=slow)
    ok = np.isfinite(r)
    fit_in = np.zeros_like(r)
    cv = np.zeros_like(r)
    if ok.sum() < 3 * X.shape[1]:
        return fit_in, cv, 0
    fit_in[ok] = X[ok] @ _ridge(X[ok], r[ok], penalty)
    cyc = np.floor((exp.t - exp.t[0]) * exp.tail_beat_frequency).astype(int) % 2
    for b in (0, 1):
        tr, te = ok & (cyc != b), cyc == b
        cv[te] = X[te] @ _ridge(X[tr], r[tr], penalty)
    return fit_in, cv, X.shape[1]


@register_candidate
class CatchAllCandidate(Candidate):
    """Flexible residual model: sparse pooled regression on phase/speed/position/turn
    features, plus per-trial tail-beat harmonics.

    The regression's features (:data:`CATCHALL_FEATURE_NAMES`) are chosen by forward
    selection on leave-one-trial-out prediction (:func:`forward_select`) over the
    trials the null was fitted on; held out, a trial is predicted by the regression
    fitted without it (the others: with all of them).  The per-trial harmonic terms
    (:func:`harmonic_fit`) take what differs from trial to trial at the tail-beat
    harmonics (a resonance of the passive joint near one omega); held out, they are
    cross-validated over alternating cycles, which pure noise does not survive.

    Parameters
    ----------
    base : a fitted null :class:`pipeline.gap.candidates.PhysicsCandidate`
    options : the diagnosis's options (the ``catch_all`` group is read)

    Attributes
    ----------
    coef_ : signal -> regression coefficients over all features (0 where not chosen)
    features_ : signal -> names of the chosen features, in the order chosen
    harmonic_penalty_ : signal -> chosen relative penalty of the per-trial harmonics
    insample_residuals_, heldout_residuals_, n_params_
    regression_residuals_ : trial id -> {signal: residual after the pooled regression,
        before the per-trial harmonics}
    """

    name = "catch_all"
    named = False
    description = "flexible residual model: the gap is real but none of the named effects"

    def __init__(self, base: Candidate, *, options: GapOptions | None = None) -> None:
        self.base = base
        self.options = options or GapOptions()

    def fit(self, experiments: Sequence[Experiment]) -> CatchAllCandidate:
        exps = list(experiments)
        base = self.base
        feats = {e.trial_id: catchall_features(e, base.predictions_[e.trial_id])
                 for e in exps}
        self.coef_, self.features_, self.harmonic_penalty_ = {}, {}, {}
        self.regression_residuals_: dict[str, dict[str, np.ndarray]] = {}
        self.insample_residuals_ = {e.trial_id: {} for e in exps}
        self.heldout_residuals_ = {e.trial_id: {} for e in exps}
        n_par = base.n_params_
        # the regression learns only from the trials the base was fitted on; the others (see
        # PhysicsCandidate.evaluate_heldout) are held out from it as well
        fitted = set(getattr(base, "trial_ids_", None) or [e.trial_id for e in exps])
        for s in SIGNALS:
            n_par += self._fit_signal(s, exps, feats, fitted)
        self.n_params_ = n_par
        self.coefficients_ = base.coefficients_
        self.size_ = None
        return self

    def _fit_signal(self, s: str, exps: list[Experiment], feats: dict[str, np.ndarray],
                    fitted: set[str]) -> int:
        """Fit signal ``s``'s regression and harmonics; returns the parameters it used."""
        base, co = self.base, self.options.catch_all
        train = [e for e in exps if e.trial_id in fitted]
        train_index = {e.trial_id: k for k, e in enumerate(train)}

        def finite(e, res):
            y = res[e.trial_id][s]
            m = np.isfinite(y)
            return feats[e.trial_id][m], y[m]

        ins = [finite(e, base.insample_residuals_) for e in train]
        hos = [finite(e, base.heldout_residuals_) for e in train]
        S = forward_select([a for a, _ in ins], [b for _, b in ins], [b for _, b in hos],
                           options=co)
        A = sum(a.T @ a for a, _ in ins)
        bb = sum(a.T @ y for a, y in ins)
        beta = np.zeros(len(CATCHALL_FEATURE_NAMES))
        if S:
            beta[S] = _solve_subset(A, bb, S)
        self.coef_[s], self.features_[s] = beta, [CATCHALL_FEATURE_NAMES[j] for j in S]
        n_par = len(S)
        r_reg = {e.trial_id: base.insample_residuals_[e.trial_id][s]
                 - feats[e.trial_id] @ beta for e in exps}

        def harmonic_cv_sse(pen):
            sse = 0.0
            for e in train:
                r = r_reg[e.trial_id]
                _, cv, _ = harmonic_fit(e, r, base.predictions_[e.trial_id], penalty=pen,
                                        slow=co.per_trial_slow)
                d = (r - cv)[np.isfinite(r)]
                sse += float(d @ d)
            return sse

        pen_h = min(co.harmonic_penalties, key=harmonic_cv_sse)
        self.harmonic_penalty_[s] = pen_h
        for e in exps:
            tid = e.trial_id
            sim = base.predictions_[tid]
            r_in = r_reg[tid]
            self.regression_residuals_.setdefault(tid, {})[s] = r_in
            h_in, _, nh = harmonic_fit(e, r_in, sim, penalty=pen_h, slow=co.per_trial_slow)
            self.insample_residuals_[tid][s] = r_in - h_in
            b_o = beta
            if tid in fitted:
                n_par += nh
                if S and len(train) > 1:
                    a_k, y_k = ins[train_index[tid]]
                    b_o = np.zeros_like(beta)
                    b_o[S] = _solve_subset(A - a_k.T @ a_k, bb - a_k.T @ y_k, S)
            r_ho = base.heldout_residuals_[tid][s] - feats[tid] @ b_o
            _, cv_h, _ = harmonic_fit(e, r_ho, sim, penalty=pen_h, slow=co.per_trial_slow)
            self.heldout_residuals_[tid][s] = r_ho - cv_h
        return n_par

    @property
    def harmonic_only(self) -> bool:
        """The pooled regression chose no feature: the gain rests on per-trial harmonics."""
        return hasattr(self, "features_") and not any(self.features_.values())

    def predict(self, experiment: Experiment) -> dict[str, np.ndarray]:
        """Null prediction plus the pooled regression (the per-trial harmonics need the
        trial's own residual and are not part of a prediction)."""
        sim = dict(self.base.predict(experiment))
        X = catchall_features(experiment, sim)
        for s in SIGNALS:
            sim[s] = sim[s] + X @ self.coef_[s]
        return sim

    def describe(self) -> dict:
        return {"features": self.features_, "harmonic_penalty": self.harmonic_penalty_,
                "n_params": self.n_params_}
