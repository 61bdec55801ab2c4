"""Hand-written Kalman-filter likelihood loops used by the maximum-likelihood noise fits.

The final filters and smoothers of this stage are filterpy's; these loops only evaluate
the innovation log-likelihood many times during the noise fit, where filterpy's
per-step Python overhead (~70 us/step for the 14-state position filter) would cost
seconds.  They are compiled with numba when it is importable (it is a declared
dependency of the package) and fall back to plain Python otherwise (same numbers,
~100x slower).

Every kernel reproduces exactly the recursion of the filterpy filter it stands in for
(same F, Q, H, R, same initial state, predict-only on missing frames), so the
parameters found here are the maximum-likelihood parameters *of the filterpy filter*;
``tests/test_estimation.py`` checks that the two likelihoods agree.

Negative log-likelihood convention (the constant ``log 2 pi`` per term omitted)::

    NLL(theta) = sum_k [ log |S_k| + min(NIS_k, gate) ],   NIS_k = nu_k^T S_k^{-1} nu_k,

over the updates after the burn-in, with innovation ``nu_k = z_k - H x_k|k-1`` and its
covariance ``S_k = H P_k|k-1 H^T + R``.  The first ``n_burn`` updates are dropped: they
are dominated by the diffuse prior, not by the noise parameters.  A measurement with
``NIS_k > gate`` (chi-square tail probability 1e-6: never on clean Gaussian data) is an
outlier: it is not used for the update and its term is capped, which keeps a single
mis-detection from inflating the noise estimates (a Huber-type robust likelihood; for
clean data it is the exact Gaussian likelihood).  The callers use this dynamic gate
only to *find* the outliers (``rej``) and then fit and filter with those frames
removed and the gate off (``gate = inf``): a gate inside the optimisation would make
the likelihood jump whenever a frame crosses it.
"""

from __future__ import annotations

import math

import numpy as np

try:  # pragma: no cover - exercised implicitly
    from numba import njit as _njit

    def njit(func):  # noqa: D103 - thin wrapper
        return _njit(cache=True, nogil=True, fastmath=False)(func)

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - fallback path

    def njit(func):  # noqa: D103
        return func

    HAVE_NUMBA = False


# --------------------------------------------------------------------------------------
# position model (per axis): constant acceleration + harmonic oscillators at j*omega
# --------------------------------------------------------------------------------------
@njit
def position_transition(F, Q, dt, omega, qj, qh, n_harm, scale=1.0):
    """Fill the per-axis transition ``F`` and process noise ``Q`` in place.

    State ``[p, v, a, c_1, s_1, ..., c_m, s_m]`` (m = ``n_harm``):

    * ``p, v, a``: constant-acceleration model driven by white jerk of spectral density
      ``qj`` (m^2/s^5), the exact discretisation (filterpy's Q_continuous_white_noise)::

          F_ca = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]
          Q_ca = qj [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2],
                     [dt^3/6, dt^2/2, dt]]

    * ``(c_j, s_j)``: a phasor rotating at ``j*omega`` (rad/s), ``dc/dt = -j omega s``,
      ``ds/dt = j omega c``, with isotropic white noise of density ``qh[j-1]`` (m^2/s)
      on both components; rotation preserves an isotropic covariance, so the exact
      discretisation is ``F_j = Rot(j omega dt)``, ``Q_j = qh_j dt I_2``.
      ``scale`` (``g_k / g_{k-1}``, the change of the tail-beat envelope, 1 in steady
      swimming) multiplies the rotation: the sway grows and shrinks with the tail beat.
    """
    d = 3 + 2 * n_harm
    for i in range(d):
        for j in range(d):
            F[i, j] = 0.0
            Q[i, j] = 0.0
    F[0, 0] = 1.0
    F[0, 1] = dt
    F[0, 2] = 0.5 * dt * dt
    F[1, 1] = 1.0
    F[1, 2] = dt
    F[2, 2] = 1.0
    dt2 = dt * dt
    dt3 = dt2 * dt
    Q[0, 0] = qj * dt3 * dt2 / 20.0
    Q[0, 1] = Q[1, 0] = qj * dt2 * dt2 / 8.0
    Q[0, 2] = Q[2, 0] = qj * dt3 / 6.0
    Q[1, 1] = qj * dt3 / 3.0
    Q[1, 2] = Q[2, 1] = qj * dt2 / 2.0
    Q[2, 2] = qj * dt
    for h in range(n_harm):
        i = 3 + 2 * h
        ang = (h + 1) * omega * dt
        ca = math.cos(ang)
        sa = math.sin(ang)
        F[i, i] = scale * ca
        F[i, i + 1] = -scale * sa
        F[i + 1, i] = scale * sa
        F[i + 1, i + 1] = scale * ca
        Q[i, i] = qh[h] * dt
        Q[i + 1, i + 1] = qh[h] * dt


@njit
def position_nll(z, ok, dt, omega, scale, r, qj, qh, n_harm, x0, P0, n_burn, gate,
                 max_reject, innov, rej):
    """Innovation negative log-likelihood of the two-axis position filter.

    Parameters
    ----------
    z : ndarray, shape (N, 2)
        measured head-CM positions in the filter frame (along, lateral), m; values at
        ``~ok`` are ignored.
    ok : ndarray of bool, shape (N,)
        frames with a usable measurement; the others are predict-only steps.
    dt : ndarray, shape (N,)
        ``t[k] - t[k-1]`` (``dt[0]`` unused).
    omega : ndarray, shape (N,)
        angular tail-beat frequency (rad/s) used for the step k-1 -> k.
    scale : ndarray, shape (N,)
        phasor growth factor of the step k-1 -> k (envelope ratio, 1 = none).
    r : ndarray, shape (2,)
        measurement variance (m^2) of each filter axis (the noise is uncorrelated
        between the two axes of the filter frame).
    qj : float
        white-jerk spectral density (m^2/s^5).
    qh : ndarray, shape (n_harm,)
        oscillator noise densities (m^2/s).
    n_harm : int
        number of harmonic oscillators (0 = plain constant-acceleration model).
    x0 : ndarray, shape (d, 2)
        initial state, one column per axis (d = 3 + 2 n_harm).
    P0 : ndarray, shape (d, d)
        initial covariance (same for both axes).
    n_burn : int
        number of initial updates left out of the sum.
    gate : float
        NIS (2 dof) above which a measurement is an outlier: not used, and its
        likelihood term capped (``np.inf``: no gating).
    max_reject : int
        after this many consecutive rejections the next measurement is accepted
        (re-acquisition after a manoeuvre the model did not expect).
    innov : ndarray, shape (N, 2) or (0, 2)
        if of length N, receives the normalised innovations ``nu / sqrt(s)`` of the
        updates after the burn-in (other rows untouched); a (0, 2) array skips this.
    rej : ndarray of bool, shape (N,) or (0,)
        if of length N, set True at the rejected measurements.

    Returns
    -------
    nll : float
        ``sum log s_x + log s_y + min(NIS, gate)`` (``log 2 pi`` omitted).
    n_terms : int
        number of scalar innovations in the sum.
    n_rejected : int
        measurements rejected by the gate.

    Notes
    -----
    The axes share F, Q and H and their noise is uncorrelated, so the filterpy filter's
    covariance is block diagonal: one ``P`` per axis (identical when ``r[0] == r[1]``).

    The recursion runs in the phasors' co-rotating coordinates: with ``phase_k`` the
    summed ``omega dt``, the filterpy state's phasor ``(c_j, s_j)_k`` is
    ``Rot(j phase_k) (c'_j, s'_j)_k``.  Then the phasors' transition is the growth
    ``scale`` alone (the rotation moves into the measurement row
    ``h_k = [1, 0, 0, cos(phase_k), -sin(phase_k), cos(2 phase_k), ...]``), their
    isotropic noise ``qh dt I`` is unchanged by the rotation, and so are the isotropic
    prior, the innovations and the likelihood: the same filter as filterpy's (to
    round-off; tested), at about half the cost of the rotating form
    (``F P F^T`` touches only the three CA rows and columns)::

        predict: x <- F x,   P <- F P F^T + Q
        update:  S = h P h^T + r,  K = P h^T / S,  x <- x + K nu,  P <- P - K S K^T
    """
    n = z.shape[0]
    d = 3 + 2 * n_harm
    P = np.zeros((2, d, d))
    for a in range(2):
        for i in range(d):
            for j in range(d):
                P[a, i, j] = P0[i, j]
    x = x0.copy()
    ph = np.zeros((2, d))
    s = np.zeros(2)
    nu = np.zeros(2)
    h = np.zeros(d)
    h[0] = 1.0
    phase = 0.0
    nll = 0.0
    n_terms = 0
    n_upd = 0
    n_rej = 0
    n_rejected = 0
    for k in range(n):
        if k > 0:
            t = dt[k]
            t2 = 0.5 * t * t
            g = scale[k]
            phase += omega[k] * t
            # x <- F x: CA block, phasors only scaled (they rotate with h, see Notes)
            for a in range(2):
                x[0, a] += t * x[1, a] + t2 * x[2, a]
                x[1, a] += t * x[2, a]
                if g != 1.0:
                    for i in range(3, d):
                        x[i, a] *= g
            for a in range(2):
                # P <- F P F^T: the CA rows, then the CA columns (P symmetric) ...
                for j in range(d):
                    P[a, 0, j] += t * P[a, 1, j] + t2 * P[a, 2, j]
                    P[a, 1, j] += t * P[a, 2, j]
                for i in range(d):
                    P[a, i, 0] += t * P[a, i, 1] + t2 * P[a, i, 2]
                    P[a, i, 1] += t * P[a, i, 2]
                # ... the phasors' growth ...
                if g != 1.0:
                    for i in range(3, d):
                        for j in range(d):
                            P[a, i, j] *= g
                            P[a, j, i] *= g
                # ... + Q (white jerk; isotropic phasor noise, invariant under rotation)
                P[a, 0, 0] += qj * t * t * t * t * t / 20.0
                P[a, 0, 1] += qj * t * t * t * t / 8.0
                P[a, 1, 0] += qj * t * t * t * t / 8.0
                P[a, 0, 2] += qj * t * t * t / 6.0
                P[a, 2, 0] += qj * t * t * t / 6.0
                P[a, 1, 1] += qj * t * t * t / 3.0
                P[a, 1, 2] += qj * t * t / 2.0
                P[a, 2, 1] += qj * t * t / 2.0
                P[a, 2, 2] += qj * t
                for j in range(n_harm):
                    P[a, 3 + 2 * j, 3 + 2 * j] += qh[j] * t
                    P[a, 4 + 2 * j, 4 + 2 * j] += qh[j] * t
        if not ok[k]:
            continue
        # measurement row at this phase: z = p + sum_j (cos(j phase) c_j - sin(j phase) s_j)
        for j in range(n_harm):
            h[3 + 2 * j] = math.cos((j + 1) * phase)
            h[4 + 2 * j] = -math.sin((j + 1) * phase)
        # P h^T and S, per axis
        nis = 0.0
        for a in range(2):
            sa = r[a]
            for i in range(d):
                acc = 0.0
                for j in range(d):
                    acc += P[a, i, j] * h[j]
                ph[a, i] = acc
                sa += h[i] * acc
            s[a] = sa
            va = z[k, a]
            for i in range(d):
                va -= h[i] * x[i, a]
            nu[a] = va
            nis += va * va / sa
        if n_upd >= n_burn:
            logdet = math.log(s[0]) + math.log(s[1])
            if nis > gate and n_rej < max_reject:
                # outlier: no update; bounded contribution to the likelihood
                nll += logdet + gate
                n_terms += 2
                n_rej += 1
                n_rejected += 1
                if rej.shape[0] == n:
                    rej[k] = True
                continue
            nll += logdet + nis
            n_terms += 2
            if innov.shape[0] == n:
                innov[k, 0] = nu[0] / math.sqrt(s[0])
                innov[k, 1] = nu[1] / math.sqrt(s[1])
        n_rej = 0
        for a in range(2):
            for i in range(d):
                x[i, a] += ph[a, i] * nu[a] / s[a]
            for i in range(d):
                for j in range(i, d):
                    v = P[a, i, j] - ph[a, i] * ph[a, j] / s[a]
                    P[a, i, j] = v
                    P[a, j, i] = v
        n_upd += 1
    return nll, n_terms, n_rejected


# --------------------------------------------------------------------------------------
# tail-beat model: phase, frequency, amplitude, offset; lateral = c + A sin(phase)
# --------------------------------------------------------------------------------------
@njit
def tail_transition(F, Q, dt, qf, qphi, qa, qc):
    """Fill the tail-beat transition ``F`` and process noise ``Q`` in place.

    State ``[phi (rad), f (Hz), A (m), c (m)]``::

        phi_k = phi_{k-1} + 2 pi f_{k-1} dt + w_phi      (phase diffusion qphi, rad^2/s)
        f_k   = f_{k-1} + w_f                            (random walk, qf Hz^2/s)
        A_k   = A_{k-1} + w_A,   c_k = c_{k-1} + w_c     (random walks qa, qc m^2/s)

    The (phi, f) block is the exact discretisation of a continuous white-noise
    frequency: ``Q = qf [[(2 pi)^2 dt^3/3, 2 pi dt^2/2], [2 pi dt^2/2, dt]]`` plus
    ``qphi dt`` on the phase.
    """
    tp = 2.0 * math.pi
    for i in range(4):
        for j in range(4):
            F[i, j] = 0.0
            Q[i, j] = 0.0
        F[i, i] = 1.0
    F[0, 1] = tp * dt
    Q[0, 0] = qf * tp * tp * dt * dt * dt / 3.0 + qphi * dt
    Q[0, 1] = Q[1, 0] = qf * tp * dt * dt / 2.0
    Q[1, 1] = qf * dt
    Q[2, 2] = qa * dt
    Q[3, 3] = qc * dt


@njit
def tail_nll(y, ok, dt, gain, r, qf, qphi, qa, qc, x0, P0, n_burn, gate, max_reject,
             rej):
    """Innovation negative log-likelihood of the tail-beat extended Kalman filter.

    Parameters
    ----------
    y : ndarray, shape (N,)
        lateral fin-tip displacement in the head frame, m.
    ok : ndarray of bool, shape (N,)
        frames with a usable measurement.
    dt : ndarray, shape (N,)
        time steps (``dt[0]`` unused).
    gain : ndarray, shape (N,)
        known envelope gain ``g_k`` of the measurement (1 in steady swimming).
    r : float
        measurement variance, m^2.
    qf, qphi, qa, qc : float
        process-noise densities (see :func:`tail_transition`).
    x0 : ndarray, shape (4,)
        initial state.
    P0 : ndarray, shape (4, 4)
        initial covariance.
    n_burn : int
        initial updates left out of the sum.
    gate, max_reject, rej
        outlier gate on the 1-dof NIS, as in :func:`position_nll`.

    Returns
    -------
    nll : float
    n_terms : int
    n_rejected : int

    Notes
    -----
    EKF update with ``h_k(x) = c + g_k A sin(phi)``, Jacobian
    ``H = [g_k A cos(phi), 0, g_k sin(phi), 1]`` evaluated at the prior (as filterpy's
    ExtendedKalmanFilter).  The Joseph form used by filterpy equals the simple form
    ``P - K S K^T`` for the optimal gain.
    """
    n = y.shape[0]
    F = np.zeros((4, 4))
    Q = np.zeros((4, 4))
    M = np.zeros((4, 4))
    P = P0.copy()
    x = x0.copy()
    xn = np.zeros(4)
    H = np.zeros(4)
    ph = np.zeros(4)
    nll = 0.0
    n_terms = 0
    n_upd = 0
    n_rej = 0
    n_rejected = 0
    for k in range(n):
        if k > 0:
            tail_transition(F, Q, dt[k], qf, qphi, qa, qc)
            for i in range(4):
                acc = 0.0
                for j in range(4):
                    acc += F[i, j] * x[j]
                xn[i] = acc
            for i in range(4):
                x[i] = xn[i]
            for i in range(4):
                for j in range(4):
                    acc = 0.0
                    for m in range(4):
                        acc += F[i, m] * P[m, j]
                    M[i, j] = acc
            for i in range(4):
                for j in range(i, 4):
                    acc = Q[i, j]
                    for m in range(4):
                        acc += M[i, m] * F[j, m]
                    P[i, j] = acc
                    P[j, i] = acc
        if not ok[k]:
            continue
        sphi = math.sin(x[0])
        H[0] = gain[k] * x[2] * math.cos(x[0])
        H[1] = 0.0
        H[2] = gain[k] * sphi
        H[3] = 1.0
        s = r
        for i in range(4):
            acc = 0.0
            for j in range(4):
                acc += P[i, j] * H[j]
            ph[i] = acc
            s += H[i] * acc
        nu = y[k] - (x[3] + gain[k] * x[2] * sphi)
        nis = nu * nu / s
        if n_upd >= n_burn:
            if nis > gate and n_rej < max_reject:
                nll += math.log(s) + gate
                n_terms += 1
                n_rej += 1
                n_rejected += 1
                if rej.shape[0] == n:
                    rej[k] = True
                continue
            nll += math.log(s) + nis
            n_terms += 1
        n_rej = 0
        for i in range(4):
            x[i] += ph[i] * nu / s
        for i in range(4):
            for j in range(i, 4):
                v = P[i, j] - ph[i] * ph[j] / s
                P[i, j] = v
                P[j, i] = v
        n_upd += 1
    return nll, n_terms, n_rejected
