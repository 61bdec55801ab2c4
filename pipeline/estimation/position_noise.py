"""Maximum-likelihood noise of the position filter and the choice of its harmonics.

Noise parameters
----------------
``measurement_std_along``, ``measurement_std_lateral``, ``q_jerk`` and ``q_harmonic``
are maximum-likelihood estimates from the innovations of the trial itself
(:func:`fit_position_noise`, through :func:`pipeline.estimation.ml_noise.maximise_likelihood`),
the likelihood evaluated with a compiled replica of the filterpy filter
(:mod:`pipeline.estimation._kernels`, in the phasors' co-rotating coordinates; the two
likelihoods agree to 1e-12, tested).  Measurements whose NIS exceeds the chi-square
1e-6 quantile are outliers (:func:`find_outliers`) and are treated as missing.  Nothing
is tuned per video.

How many harmonics
------------------
f and 2f always; 3f when the innovations call for it (:func:`select_harmonics`: fitted
with f, 2f, 3f, then a 1 % test of the 3f line in the innovations of the model without
it, referred to the innovations' own level at side bands of 3f so that coloured
tracking noise cannot pass for a line).  4f only on request (``n_harm=4``; see
``estimation.harmonics.auto_max``).  Why phasors at all, rather than the plain CA model:
docs/decisions/estimation-harmonic-phasors.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
from scipy import stats

from pipeline.estimation import _kernels
from pipeline.estimation.ml_noise import maximise_likelihood
from pipeline.estimation.options import (
    DEFAULTS,
    NoiseParameter,
    PositionNoiseSpec,
    PriorOptions,
    search_space,
)
from pipeline.estimation.position_model import (
    GATE_NIS,
    MAX_REJECT,
    N_BURN,
    Drive,
    PositionNoise,
    initial_state,
    to_frame,
)

#: A harmonic jf is added to the model when the Wald statistic (4 dof) of its
#: component in the innovations is significant at 1 % (13.3; see :func:`select_harmonics`).
HARMONIC_WALD_THRESHOLD = float(stats.chi2.isf(0.01, 4))

#: Side bands of the coloured-noise reference of that test, as fractions of the
#: median tail-beat frequency on either side of ``jf`` (below f/2: no other harmonic
#: inside; 0.1 f spacing: at least a spectral resolution cell apart for the 1.3-2.5 Hz
#: robot over the >= 8 s of a trial).
HARMONIC_SIDEBANDS = (0.1, 0.2, 0.3, 0.4)

#: Threshold of the side-band referred statistic: ``4 F(4, 8 len(HARMONIC_SIDEBANDS))``
#: at 1 % (15.9).
HARMONIC_F_THRESHOLD = float(4 * stats.f.isf(0.01, 4, 8 * len(HARMONIC_SIDEBANDS)))


#: Start value of the phasor noise densities, m^2/s.
Q_HARMONIC_START = 1e-10



def _robust_noise_var(z: np.ndarray, ok: np.ndarray,
                      bounds: list[tuple[float, float]]) -> np.ndarray:  # fmt: skip
    """Start value for the measurement variance from third differences.

    For a smooth signal sampled fast, ``d3 = z_k - 3 z_{k-1} + 3 z_{k-2} - z_{k-3}``
    is dominated by white noise of variance ``20 sigma^2``; the MAD makes it robust.
    One value per axis of ``z``, kept a factor 4 inside that axis' ``bounds``.
    """
    out = np.full(2, 1e-6)
    for a in range(2):
        zz = np.where(ok, z[:, a], np.nan)
        d = zz[3:] - 3 * zz[2:-1] + 3 * zz[1:-2] - zz[:-3]
        d = d[np.isfinite(d)]
        if d.size >= 5:
            mad = np.median(np.abs(d - np.median(d))) * 1.4826
            out[a] = mad**2 / 20.0
    lo, hi = np.array(bounds, dtype=float).T
    return np.clip(out, lo * 4, hi / 4)


def position_nll(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive,
    r: float | np.ndarray,
    q_jerk: float,
    q_harmonic: tuple[float, ...] | np.ndarray,
    *,
    n_burn: int = N_BURN,
    gate: float = GATE_NIS,
    innovations: np.ndarray | None = None,
    rejected: np.ndarray | None = None,
    prior: PriorOptions = DEFAULTS.priors,
) -> tuple[float, int, int]:
    """Negative log-likelihood of the innovations (``log 2 pi`` terms included).

    Parameters
    ----------
    z : ndarray, shape (N, 2)
        measurements in the filter frame (:func:`to_frame`; NaN allowed where ``~ok``).
    ok : ndarray of bool, shape (N,)
    dt : ndarray, shape (N,)
        ``t[k] - t[k-1]``.
    drive : Drive
        phasor timing.
    r, q_jerk, q_harmonic
        noise parameters (see :class:`PositionNoise`); ``r``: the measurement variance
        of each filter axis (a scalar: both).
    n_burn : int
        initial updates left out.
    gate : float
        outlier gate on the 2-dof NIS (``np.inf``: none).
    innovations : ndarray, shape (N, 2), optional
        filled with the normalised innovations ``nu / sqrt(S)`` of the updates after
        the burn-in (other rows are left as they are: pass NaN).
    rejected : ndarray of bool, shape (N,), optional
        set True at the measurements the gate rejects.
    prior : PriorOptions
        the filter's prior (:func:`initial_state`).

    Returns
    -------
    nll : float
    n_terms : int
    n_rejected : int
    """
    qh = np.asarray(q_harmonic, dtype=float)
    x0, P0 = initial_state(z, ok, len(qh), dt, drive.from_rest, prior)
    zz = np.where(ok[:, None], z, 0.0)
    innov = np.empty((0, 2)) if innovations is None else innovations
    rej = np.empty(0, bool) if rejected is None else rejected
    rr = np.broadcast_to(np.asarray(r, dtype=float), (2,)).copy()
    nll, n_terms, n_rej = _kernels.position_nll(
        zz, ok, dt, drive.omega_step, drive.scale, rr, float(q_jerk), qh, len(qh),
        x0, P0, n_burn, float(gate), MAX_REJECT, innov, rej,
    )
    return nll + n_terms * np.log(2 * np.pi), int(n_terms), int(n_rej)


def find_outliers(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive,
    r: float | np.ndarray,
    q_jerk: float,
    q_harmonic: tuple[float, ...] | np.ndarray,
    *,
    n_burn: int = N_BURN,
    prior: PriorOptions = DEFAULTS.priors,
) -> np.ndarray:
    """Measurements the gate rejects (2-dof NIS > :data:`GATE_NIS`, re-acquiring after
    :data:`MAX_REJECT` in a row), as a boolean mask (``z`` in the filter frame)."""
    rej = np.zeros(len(z), bool)
    position_nll(z, ok, dt, drive, r, q_jerk, q_harmonic, n_burn=n_burn, rejected=rej,
                 prior=prior)
    return rej


def _start_theta(z: np.ndarray, ok: np.ndarray, n_harm: int, start: PositionNoise | None,
                 params: list[NoiseParameter]) -> np.ndarray:  # fmt: skip
    """Start log-parameters of :func:`fit_position_noise` (``z`` in the filter frame).

    The robust noise variance; the slow CA part 1e-2 m^2/s^5 (acceleration changing by
    ~0.1 m/s^2 per second); phasors :data:`Q_HARMONIC_START` (a steady gait: the sway
    amplitude drifts by ~10 um/sqrt(s)); plain CA must absorb the sway as jerk, so it
    starts much higher.  (Start values matter: the likelihood is flat over decades of a
    phasor's q, and a start far above its optimum can stop the search early.)  A warm
    ``start`` replaces them, then they are clipped into the bounds; fixed parameters
    take their values.
    """
    q0 = [1e-2] if n_harm else [100.0]
    q0 += [Q_HARMONIC_START] * n_harm
    theta0 = np.log([*_robust_noise_var(z, ok, [p.bounds for p in params[:2]]), *q0])
    if start is not None and n_harm >= start.n_harm and (n_harm > 0) == (start.n_harm > 0):
        known = [*start.r, start.q_jerk, *start.q_harmonic]
        theta0[: len(known)] = np.log(known)
    lbounds, _ = search_space(params)
    theta0 = np.clip(theta0, [b[0] for b in lbounds], [b[1] for b in lbounds])
    for i, p in enumerate(params):
        if p.fixed is not None:
            theta0[i] = np.log(p.fixed)
    return theta0


def fit_position_noise(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive | None = None,
    *,
    n_harm: int = 2,
    n_burn: int = N_BURN,
    start: PositionNoise | None = None,
    frame_angle: float = 0.0,
    noise: PositionNoiseSpec = DEFAULTS.noise.position,
    prior: PriorOptions = DEFAULTS.priors,
) -> PositionNoise:
    """Maximum-likelihood measurement and process noise of the position filter.

    Minimises the innovation negative log-likelihood over
    ``theta = log(r_along, r_lateral, q_jerk, q_harmonic...)`` with L-BFGS-B
    (finite-difference gradient; a few dozen evaluations of the compiled filter,
    ~0.5 ms each for 600 frames).

    Parameters
    ----------
    z, ok, dt : ndarray, shapes (N, 2), (N,), (N,)
        measured head-CM positions (m), frames with a measurement, time steps (s,
        ``dt[0]`` unused).
    drive : Drive, optional
        tail-beat timing of the phasors; ``None`` -> plain CA model.
    n_harm : int
        number of phasors (at f, 2f, ...) when ``drive`` is given.
    n_burn : int
        initial updates left out of the likelihood.
    start : PositionNoise, optional
        warm start (e.g. the fit with one harmonic fewer).
    frame_angle : float
        world direction of the filter frame's first axis, rad (:func:`heading_axis`);
        the measurement noise is fitted per axis of that frame.
    noise, prior : PositionNoiseSpec, PriorOptions
        bounds or fixed value of each parameter; the filter's prior (:func:`initial_state`).

    Returns
    -------
    PositionNoise
    """
    if drive is None:
        n_harm = 0
        drive = Drive.none(len(z))
    z = to_frame(z, frame_angle)
    names = ["r_along", "r_lateral", "q_jerk"] + [f"q_harmonic{j + 1}" for j in range(n_harm)]
    params = noise.parameters(n_harm)
    lbounds, free = search_space(params)
    theta0 = _start_theta(z, ok, n_harm, start, params)
    x0, P0 = initial_state(z, ok, n_harm, dt, drive.from_rest, prior)
    no_innov = np.empty((0, 2))
    no_rej = np.empty(0, bool)

    def objective(use: np.ndarray) -> Callable[[np.ndarray], float]:
        zz = np.where(use[:, None], z, 0.0)

        def nll(theta: np.ndarray) -> float:
            p = np.exp(theta)
            val, _, _ = _kernels.position_nll(
                zz, use, dt, drive.omega_step, drive.scale, p[:2].copy(), p[2],
                p[3:].copy(), n_harm, x0, P0, n_burn, np.inf, MAX_REJECT, no_innov,
                no_rej,
            )
            # scale to O(1) per innovation: better conditioned finite differences
            return val / max(len(z), 1)

        return nll

    def outliers(theta: np.ndarray) -> np.ndarray:
        p = np.exp(theta)
        return find_outliers(z, ok, dt, drive, p[:2], p[2], p[3:], n_burn=n_burn,
                             prior=prior)

    fit = maximise_likelihood(objective, outliers, theta0, ok, lbounds, free)
    rejected = fit.rejected
    use = ok & ~rejected
    p = np.exp(fit.theta)
    at_bound = tuple(
        name
        for name, v, (lo, hi), f in zip(names, fit.theta, lbounds, free, strict=True)
        if f and (v <= lo + 1e-3 or v >= hi - 1e-3)
    )
    val, n_terms, _ = position_nll(z, use, dt, drive, p[:2], p[2], p[3:], n_burn=n_burn,
                                   gate=np.inf, prior=prior)
    return PositionNoise(
        measurement_std_along=float(np.sqrt(p[0])),
        measurement_std_lateral=float(np.sqrt(p[1])),
        q_jerk=float(p[2]),
        q_harmonic=tuple(float(v) for v in p[3:]),
        nll=float(val),
        n_terms=n_terms,
        n_evals=fit.n_evals,
        converged=fit.converged,
        at_bound=at_bound,
        rejected=rejected,
        frame_angle=float(frame_angle),
    )


def wald_line_statistic(e: np.ndarray, ang: np.ndarray) -> float:
    """``sum_axes e^T X (X^T X)^{-1} X^T e`` with ``X = [cos ang, sin ang]``."""
    X = np.column_stack([np.cos(ang), np.sin(ang)])
    b, *_ = np.linalg.lstsq(X, e, rcond=None)  # (2, 2): component x axis
    return float(np.sum((X @ b) * e))


def harmonic_wald(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive,
    noise: PositionNoise,
    harmonic: int,
    *,
    t: np.ndarray | None = None,
    prior: PriorOptions = DEFAULTS.priors,
) -> float:
    """Wald statistic of a harmonic ``j`` missing from the model, from its innovations.

    Under a model that explains the data the normalised innovations ``e_k`` are white
    with unit variance, so the least-squares fit ``e = X b`` with
    ``X = [cos(j phase_k), sin(j phase_k)]`` (per axis) gives
    ``W = sum_axes e^T X (X^T X)^{-1} X^T e ~ chi2(4)``; a sway component at ``j f`` that
    the model lacks raises ``W`` by its signal-to-noise ratio.

    With ``t`` (frame times) the statistic is referred to the innovations' own level
    around ``jf`` instead of the white-noise value: ``W`` is divided by the mean of the
    same statistic at the side bands ``j phase_k +- 2 pi delta_i t_k``
    (:data:`HARMONIC_SIDEBANDS`, fractions of the median tail-beat frequency) and
    multiplied by its white-noise mean, 4.  Coloured innovations (the tracker's error
    is correlated over 1-4 frames along the body) then cannot pass for a line; under
    white innovations the ratio is ``4 F(4, 4 K)`` (K side bands), see
    :data:`HARMONIC_F_THRESHOLD`.
    """
    innov = np.full((len(z), 2), np.nan)
    use = ok if noise.rejected is None else ok & ~noise.rejected
    position_nll(to_frame(z, noise.frame_angle), use, dt, drive, noise.r, noise.q_jerk,
                 noise.q_harmonic, gate=np.inf, innovations=innov, prior=prior)
    use = np.isfinite(innov).all(axis=1)
    if use.sum() < 10:
        return 0.0
    f_med = float(np.median(drive.omega)) / (2 * np.pi)
    return line_statistic(innov[use], harmonic * drive.phase[use],
                          None if t is None else np.asarray(t, dtype=float)[use], f_med)


def line_statistic(e: np.ndarray, ang: np.ndarray, t: np.ndarray | None = None,
                   f_ref: float = 1.0) -> float:  # fmt: skip
    """Statistic of a line at phase ``ang`` in normalised innovations ``e`` (n, 2).

    ``t is None``: the white-noise Wald statistic (chi2(4) without a line).  Else
    referred to the side bands ``ang +- 2 pi delta f_ref t`` (``delta`` in
    :data:`HARMONIC_SIDEBANDS`): ``4 W / mean(W_side)``, ``4 F(4, 8 K)`` without a line
    whatever the innovations' level near the line (see :func:`harmonic_wald`).
    """
    w = wald_line_statistic(e, ang)
    if t is None:
        return w
    side = [wald_line_statistic(e, ang + sign * 2 * np.pi * frac * f_ref * t)
            for frac in HARMONIC_SIDEBANDS for sign in (-1.0, 1.0)]
    return 4.0 * w / max(float(np.mean(side)), 1e-12)


def restrict_harmonics(noise: PositionNoise, n_harm: int) -> PositionNoise:
    """The same noise with only the phasors at f .. ``n_harm`` f (no refit)."""
    return replace(noise, q_harmonic=noise.q_harmonic[:n_harm])


def select_harmonics(
    z: np.ndarray,
    ok: np.ndarray,
    dt: np.ndarray,
    drive: Drive,
    *,
    n_min: int = 2,
    n_max: int = DEFAULTS.harmonics.auto_max,
    frame_angle: float = 0.0,
    t: np.ndarray | None = None,
    spec: PositionNoiseSpec = DEFAULTS.noise.position,
    prior: PriorOptions = DEFAULTS.priors,
) -> tuple[PositionNoise, list[dict[str, Any]]]:
    """Fit with ``n_max`` harmonics, then drop ``jf`` (top down) where the data do not
    call for it.

    The criterion is the velocity error, not the position likelihood: a phasor at
    ``jf`` is estimated with per-component std ``~ sigma sqrt(2/N)``, which costs
    ``(j omega)^2`` times that variance in the velocity, while leaving out a sway of
    amplitude ``A`` costs ``(j omega A)^2 / 2``.  Including it pays on average when its
    noncentrality ``lambda = A^2 N / (2 sigma^2)`` per component exceeds ~1, i.e. (with
    ``E[W] = lambda + dof``) when the Wald statistic of :func:`harmonic_wald` exceeds
    ``2 dof = 8`` (Akaike).  A spurious phasor is expensive, though, so the threshold
    is the 1 % significance level (docs/decisions/estimation-harmonic-phasors.md).  (The likelihood
    itself, with its diffuse-prior Occam factor, behaves like BIC and rejects weak
    harmonics that still improve the velocity: with sigma = 1 mm the 3f sway of a
    2.2 Hz beat, 0.14 mm, is such a case.)

    The test of ``jf`` runs on the innovations of the fitted model without its ``jf``
    phasor (:func:`restrict_harmonics`, same noise otherwise): one filter run instead
    of a fit per candidate, and a refit only when a phasor is dropped (the f, 2f model
    fitted first wanders over a poor fit without its 3f phasor).

    Returns
    -------
    noise : PositionNoise
        the selected model's maximum-likelihood noise.
    tests : list of dict
        ``harmonic, wald, threshold, added`` for each harmonic tested (``added``: kept
        in the model).
    """
    noise = fit_position_noise(z, ok, dt, drive, n_harm=n_max, frame_angle=frame_angle,
                               noise=spec, prior=prior)
    tests: list[dict[str, Any]] = []
    threshold = HARMONIC_WALD_THRESHOLD if t is None else HARMONIC_F_THRESHOLD
    while noise.n_harm > n_min:
        j = noise.n_harm
        w = harmonic_wald(z, ok, dt, drive, restrict_harmonics(noise, j - 1), j, t=t,
                          prior=prior)
        keep = w > threshold
        tests.append({"harmonic": j, "wald": w, "threshold": threshold,
                      "added": bool(keep)})
        if keep:
            break
        noise = fit_position_noise(z, ok, dt, drive, n_harm=j - 1,
                                   start=restrict_harmonics(noise, j - 1),
                                   frame_angle=frame_angle, noise=spec, prior=prior)
    return noise, tests
