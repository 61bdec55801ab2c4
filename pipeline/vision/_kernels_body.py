"""Numba kernel of the whole-body pose fit (:mod:`pipeline.vision.body_fit`).

The model of one frame's fish coverage
--------------------------------------
The pose is ``p = (X, Y, theta0, phi1, phi2, phi3, kappa)``: the head-link CM, the
heading, the three joint angles (``theta_i = theta0 + sum_{j<=i} phi_j``, the chain of
:mod:`pipeline.model.kinematics`) and the fin's opacity ``kappa`` (a caudal fin is thinner
and often lighter than the body, so its coverage saturates below 1).

Link ``i`` has its frame at its front joint ``O_i`` (the nose for L0), ``u_i`` forward,
``n_i`` to the left; a world point ``P`` lies at

    s_i = (O_i - P) . u_i        (behind the joint)
    t_i = (P - O_i) . n_i        (to the left)

and the link's outline is a signed-distance grid ``D_i(s, t)`` (m, > 0 inside).  With
``r(d) = clip(1/2 + d / w, 0, 1)`` the coverage of a pixel of width ``w`` by a straight
edge at signed distance ``d``, the model coverage is

    c(P) = max( r(D_0), r(D_1), r(D_2), kappa r(D_3) ).

Origins: ``O_0 = C + lc0 u_0``, ``O_1 = C - (l0 - lc0) u_0``, ``O_{i+1} = O_i - l_i u_i``.

The fit minimises ``sum_j w_j rho_j^2`` over the frame's usable pixels, with
``rho_j = soft_j - c_j`` for a measured pixel and the one-sided (hinge) residual for a
pixel whose coverage is only a bound (next to glare: ``bound = +1`` the true coverage is
at least ``soft``, so only ``c < soft`` counts; ``-1`` the reverse).  The Jacobian is
analytic: ``dc/dq = (1/w) (dD/ds ds/dq + dD/dt dt/dq)`` on the winning link inside its
ramp, with

    ds_i/dq = dO_i/dq . u_i + (O_i - P) . du_i/dq
    dt_i/dq = -dO_i/dq . n_i + (P - O_i) . dn_i/dq

``du_i/da_k = n_i``, ``dn_i/da_k = -u_i`` for every angle parameter ``a_k`` that turns
link ``i`` (theta0 turns all; phi_k links k..3).  Levenberg-Marquardt on these normal
equations converges in a few iterations from the previous frame's joint angles.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: parameters of the fit: X, Y, theta0, phi1, phi2, phi3, kappa (fin opacity)
N_PARAMS = 7


@njit(cache=True, nogil=True)
def _frames(p: np.ndarray, lengths: np.ndarray, lc0: float
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Link origins O (4, 2), forward units u (4, 2), and dO/dp (4, 2, 6)."""
    org = np.zeros((4, 2))
    u = np.zeros((4, 2))
    dorg = np.zeros((4, 2, 6))
    th = p[2]
    for i in range(4):
        if i > 0:
            th += p[2 + i]
        u[i, 0] = math.cos(th)
        u[i, 1] = math.sin(th)
    # nose and J1 from the head CM
    org[0, 0] = p[0] + lc0 * u[0, 0]
    org[0, 1] = p[1] + lc0 * u[0, 1]
    back = lengths[0] - lc0
    org[1, 0] = p[0] - back * u[0, 0]
    org[1, 1] = p[1] - back * u[0, 1]
    for i in range(2):
        dorg[i, 0, 0] = 1.0
        dorg[i, 1, 1] = 1.0
    # d/dtheta0 of u_0 is n_0 = (-u_y, u_x)
    dorg[0, 0, 2] = -lc0 * u[0, 1]
    dorg[0, 1, 2] = lc0 * u[0, 0]
    dorg[1, 0, 2] = back * u[0, 1]
    dorg[1, 1, 2] = -back * u[0, 0]
    for i in range(1, 3):
        org[i + 1, 0] = org[i, 0] - lengths[i] * u[i, 0]
        org[i + 1, 1] = org[i, 1] - lengths[i] * u[i, 1]
        for q in range(6):
            dorg[i + 1, 0, q] = dorg[i, 0, q]
            dorg[i + 1, 1, q] = dorg[i, 1, q]
        # -l_i du_i/da_k for the angles k <= i (theta0 is q=2, phi_k is q=2+k)
        for k in range(i + 1):
            dorg[i + 1, 0, 2 + k] += lengths[i] * u[i, 1]
            dorg[i + 1, 1, 2 + k] -= lengths[i] * u[i, 0]
    return org, u, dorg


@njit(cache=True, nogil=True, inline="always")
def _lookup(grid: np.ndarray, i: int, s: float, t: float, s0: float, t0: float, h: float,
            ns: int, nt: int, outside: float) -> tuple[float, float, float]:  # fmt: skip
    """Bilinear signed distance of link ``i`` at (s, t) and its gradient (dD/ds, dD/dt)."""
    # products with reciprocals, not divisions (a few times faster; the same numbers to
    # ~1e-16 relative)
    fs = (s - s0) * (1.0 / h)
    ft = (t - t0) * (1.0 / h)
    if fs < 0.0 or ft < 0.0 or fs >= ns - 1 or ft >= nt - 1:
        return outside, 0.0, 0.0
    a = int(fs)
    b = int(ft)
    ds = fs - a
    dt = ft - b
    # float32 storage (half the memory: the lookups are cache-bound), float64 arithmetic
    v00 = np.float64(grid[i, a, b])
    v01 = np.float64(grid[i, a, b + 1])
    v10 = np.float64(grid[i, a + 1, b])
    v11 = np.float64(grid[i, a + 1, b + 1])
    val = (v00 * (1 - ds) * (1 - dt) + v10 * ds * (1 - dt) + v01 * (1 - ds) * dt
           + v11 * ds * dt)  # fmt: skip
    gs = ((v10 - v00) * (1 - dt) + (v11 - v01) * dt) / h
    gt = ((v01 - v00) * (1 - ds) + (v11 - v10) * ds) / h
    return val, gs, gt


@njit(cache=True, nogil=True)
def normal_equations(p: np.ndarray, x: np.ndarray, y: np.ndarray, w: np.ndarray,
                     soft: np.ndarray, kind: np.ndarray, grid: np.ndarray, gbox: np.ndarray,
                     gsize: np.ndarray, h: float, lengths: np.ndarray, lc0: float,
                     ramp: float, zone: float, JtJ: np.ndarray, Jtr: np.ndarray
                     ) -> tuple[float, int]:  # fmt: skip
    """Weighted normal equations of the coverage residual at ``p``; (SSE, pixels used).

    ``kind`` per pixel: 0 not usable, 1 measured, 2 at least ``soft``, 3 at most
    ``soft``.  ``gbox[i] = (s0, t0)`` and ``gsize[i] = (ns, nt)`` place link i's grid;
    outside its grid a pixel is ``3 ramp`` outside the link.
    """
    org, u, dorg = _frames(p, lengths, lc0)
    JtJ[:, :] = 0.0
    Jtr[:] = 0.0
    sse = 0.0
    used = 0
    jac = np.zeros(N_PARAMS)
    outside = -1.0
    inv_ramp = 1.0 / ramp
    kappa = p[6]
    for j in range(x.size):
        k = kind[j]
        if k == 0:
            continue
        px = x[j]
        py = y[j]
        best = 0.0
        bi = -1
        bgs = 0.0
        bgt = 0.0
        bss = 0.0
        for i in range(4):
            ox = org[i, 0]
            oy = org[i, 1]
            ux = u[i, 0]
            uy = u[i, 1]
            s = (ox - px) * ux + (oy - py) * uy
            t = -(px - ox) * uy + (py - oy) * ux
            d, gs, gt = _lookup(grid, i, s, t, gbox[i, 0], gbox[i, 1], h, gsize[i, 0],
                                gsize[i, 1], outside)  # fmt: skip
            r = 0.5 + d * inv_ramp
            r = 0.0 if r < 0.0 else (1.0 if r > 1.0 else r)
            c = kappa * r if i == 3 else r
            if c > best or bi < 0:
                best = c
                bi = i
                bgs = gs
                bgt = gt
                bss = s
        c = best
        if zone > 0.0 and ((bi > 0 and bss < zone) or (bi < 3 and bss > lengths[bi] - zone)):
            continue
        res = soft[j] - c
        if (k == 2 and res <= 0.0) or (k == 3 and res >= 0.0):
            continue  # a bound that the model satisfies
        used += 1
        wj = w[j]
        sse += wj * res * res
        for q in range(N_PARAMS):
            jac[q] = 0.0
        rr = c / kappa if bi == 3 and kappa > 0 else c
        if 0.0 < rr < 1.0:
            scale = (kappa if bi == 3 else 1.0) / ramp
            ux = u[bi, 0]
            uy = u[bi, 1]
            dx = org[bi, 0] - px  # O - P
            dy = org[bi, 1] - py
            for q in range(6):
                dox = dorg[bi, 0, q]
                doy = dorg[bi, 1, q]
                ds = dox * ux + doy * uy
                dt = -(-dox * uy + doy * ux)
                if q >= 2 and (q == 2 or q - 2 <= bi):
                    # du = n = (-uy, ux); dn = -u
                    ds += dx * (-uy) + dy * ux
                    dt += -(dx * (-ux) + dy * (-uy))
                jac[q] = scale * (bgs * ds + bgt * dt)
        if bi == 3:
            jac[6] = rr
        # d rho / dp = -dc/dp
        for a in range(N_PARAMS):
            if jac[a] == 0.0:
                continue
            Jtr[a] += wj * jac[a] * res
            for b in range(a, N_PARAMS):
                JtJ[a, b] += wj * jac[a] * jac[b]
    for a in range(N_PARAMS):
        for b in range(a):
            JtJ[a, b] = JtJ[b, a]
    return sse, used


@njit(cache=True, nogil=True)
def fit_chain(p0: np.ndarray, x: np.ndarray, y: np.ndarray, w: np.ndarray, soft: np.ndarray,
              kind: np.ndarray, grid: np.ndarray, gbox: np.ndarray, gsize: np.ndarray,
              h: float, lengths: np.ndarray, lc0: float, ramp: float, zone: float,
              max_iter: int, fixed: np.ndarray, prior_w: np.ndarray, lo: np.ndarray,
              hi: np.ndarray, out_cov: np.ndarray, tie: bool = False,
              ) -> tuple[np.ndarray, float, int, int]:  # fmt: skip
    """Levenberg-Marquardt fit of the chain from ``p0``; (p, SSE, pixels, iterations).

    ``fixed[q]`` holds parameter q at its start (phi3 of a rigid build); ``prior_w[q]``
    adds ``prior_w[q] (p_q - p0_q)^2`` to the cost (a weak pull towards the start that
    keeps an unseen joint where the motion puts it); every step is clipped to the box
    ``lo <= p <= hi`` (a joint's mechanical range, the fin's opacity).  ``out_cov`` receives
    ``(J^T W J)^-1`` of the free parameters at the solution (zeros for fixed ones).
    ``tie``: phi2 and phi3 take the same steps (their difference stays at the start's).
    """
    n = N_PARAMS
    p = p0.copy()
    JtJ = np.zeros((n, n))
    Jtr = np.zeros(n)
    sse, used = normal_equations(p, x, y, w, soft, kind, grid, gbox, gsize, h, lengths, lc0,
                                 ramp, zone, JtJ, Jtr)  # fmt: skip
    cost = sse
    for q in range(n):
        cost += prior_w[q] * (p[q] - p0[q]) ** 2
    lam = 1e-3
    it = 0
    A = np.zeros((n, n))
    g = np.zeros(n)
    JtJ2 = np.zeros((n, n))
    Jtr2 = np.zeros(n)
    while it < max_iter:
        it += 1
        for a in range(n):
            g[a] = Jtr[a] - prior_w[a] * (p[a] - p0[a])
            for b in range(n):
                A[a, b] = JtJ[a, b]
            A[a, a] += prior_w[a] + lam * (JtJ[a, a] + 1e-12)
            if fixed[a]:
                for b in range(n):
                    A[a, b] = 0.0
                    A[b, a] = 0.0
                A[a, a] = 1.0
                g[a] = 0.0
        if tie and not fixed[5]:
            # phi2 and phi3 take one step: their difference is held
            for b in range(n):
                A[4, b] += A[5, b]
            for b in range(n):
                A[b, 4] += A[b, 5]
            g[4] += g[5]
            for b in range(n):
                A[5, b] = 0.0
                A[b, 5] = 0.0
            A[5, 5] = 1.0
            g[5] = 0.0
        step = np.linalg.solve(A, g)
        if tie and not fixed[5]:
            step[5] = step[4]
        pn = p + step
        for q in range(n):
            if pn[q] < lo[q]:
                pn[q] = lo[q]
            elif pn[q] > hi[q]:
                pn[q] = hi[q]
        sse2, used2 = normal_equations(pn, x, y, w, soft, kind, grid, gbox, gsize, h, lengths,
                                       lc0, ramp, zone, JtJ2, Jtr2)  # fmt: skip
        cost2 = sse2
        for q in range(n):
            cost2 += prior_w[q] * (pn[q] - p0[q]) ** 2
        if cost2 <= cost:
            small = cost - cost2 <= 1e-6 * cost
            if not small:
                small = True
                for q in range(6):
                    lim = 2e-5 if q < 2 else 5e-4
                    if abs(step[q]) > lim:
                        small = False
            p = pn
            cost, sse, used = cost2, sse2, used2
            JtJ[:, :] = JtJ2
            Jtr[:] = Jtr2
            lam = max(lam * 0.3, 1e-7)
            if small:
                break
        else:
            lam *= 10.0
            if lam > 1e4:
                break
    for a in range(n):
        for b in range(n):
            A[a, b] = JtJ[a, b]
        A[a, a] += prior_w[a] + 1e-12
        if fixed[a]:
            for b in range(n):
                A[a, b] = 0.0
                A[b, a] = 0.0
            A[a, a] = 1.0
    inv = np.linalg.inv(A)
    for a in range(n):
        for b in range(n):
            out_cov[a, b] = 0.0 if (fixed[a] or fixed[b]) else inv[a, b]
    return p, sse, used, it


@njit(cache=True, nogil=True)
def coverage_at(p: np.ndarray, x: np.ndarray, y: np.ndarray, grid: np.ndarray,
                gbox: np.ndarray, gsize: np.ndarray, h: float, lengths: np.ndarray,
                lc0: float, ramp: float) -> np.ndarray:  # fmt: skip
    """The model coverage ``c`` of the points (x, y) at pose ``p``."""
    org, u, _ = _frames(p, lengths, lc0)
    out = np.zeros(x.size)
    outside = -1.0
    inv_ramp = 1.0 / ramp
    for j in range(x.size):
        best = 0.0
        for i in range(4):
            s = (org[i, 0] - x[j]) * u[i, 0] + (org[i, 1] - y[j]) * u[i, 1]
            t = -(x[j] - org[i, 0]) * u[i, 1] + (y[j] - org[i, 1]) * u[i, 0]
            d, _, _ = _lookup(grid, i, s, t, gbox[i, 0], gbox[i, 1], h, gsize[i, 0],
                              gsize[i, 1], outside)  # fmt: skip
            r = 0.5 + d * inv_ramp
            r = 0.0 if r < 0.0 else (1.0 if r > 1.0 else r)
            c = p[6] * r if i == 3 else r
            if c > best:
                best = c
        out[j] = best
    return out


@njit(cache=True, nogil=True)
def _cover_and_depth(p: np.ndarray, xj: float, yj: float, org: np.ndarray, u: np.ndarray,
                     grid: np.ndarray, gbox: np.ndarray, gsize: np.ndarray, h: float,
                     inv_ramp: float, outside: float) -> tuple[float, float]:  # fmt: skip
    """The chain's coverage of one pixel (the largest link's ramp, the fin's scaled by
    ``p[6]``) and its largest signed distance inside a link (m)."""
    best = 0.0
    dmax = outside
    for i in range(4):
        s = (org[i, 0] - xj) * u[i, 0] + (org[i, 1] - yj) * u[i, 1]
        t = -(xj - org[i, 0]) * u[i, 1] + (yj - org[i, 1]) * u[i, 0]
        d, _, _ = _lookup(grid, i, s, t, gbox[i, 0], gbox[i, 1], h, gsize[i, 0],
                          gsize[i, 1], outside)  # fmt: skip
        if d > dmax:
            dmax = d
        r = 0.5 + d * inv_ramp
        r = 0.0 if r < 0.0 else (1.0 if r > 1.0 else r)
        c = p[6] * r if i == 3 else r
        if c > best:
            best = c
    return best, dmax


@njit(cache=True, nogil=True)
def pixel_pass(p: np.ndarray, x: np.ndarray, y: np.ndarray, w: np.ndarray, soft: np.ndarray,
               kind: np.ndarray, grid: np.ndarray, gbox: np.ndarray, gsize: np.ndarray,
               h: float, lengths: np.ndarray, lc0: float, ramp: float, band: float,
               keep: np.ndarray) -> float:  # fmt: skip
    """One pass over a frame's pixels at pose ``p``: ``keep`` marks those that inform a
    fit started there (in the observed outline band, within ``band`` of the model's
    outline, or where observation and model disagree by more than a half); returns the
    weighted RMS residual over all usable pixels (the fit's misfit, hinge for bounds).
    """
    org, u, _ = _frames(p, lengths, lc0)
    outside = -1.0
    inv_ramp = 1.0 / ramp
    sse = 0.0
    wsum = 0.0
    for j in range(x.size):
        best, dmax = _cover_and_depth(p, x[j], y[j], org, u, grid, gbox, gsize, h, inv_ramp,
                                      outside)  # fmt: skip
        sj = soft[j]
        res = sj - best
        keep[j] = (0.01 < sj < 0.99) or abs(dmax) < band or abs(res) > 0.5
        k = kind[j]
        if k == 0:
            keep[j] = False
            continue
        wsum += w[j]
        if (k == 2 and res <= 0.0) or (k == 3 and res >= 0.0):
            continue
        sse += w[j] * res * res
    return math.sqrt(sse / wsum) if wsum > 0.0 else math.inf


@njit(cache=True, nogil=True)
def pixel_pass_two(p: np.ndarray, x: np.ndarray, y: np.ndarray, soft: np.ndarray,
                   kind: np.ndarray, grid: np.ndarray, gbox: np.ndarray, gsize: np.ndarray,
                   h: float, lengths: np.ndarray, lc0: float, ramp: float, band: float,
                   band2: float, keep: np.ndarray, keep2: np.ndarray) -> None:  # fmt: skip
    """:func:`pixel_pass`'s selection at two bands in one pass: ``keep`` within ``band``,
    ``keep2`` within ``band2`` (the same test, the same numbers; no misfit)."""
    org, u, _ = _frames(p, lengths, lc0)
    outside = -1.0
    inv_ramp = 1.0 / ramp
    for j in range(x.size):
        best, dmax = _cover_and_depth(p, x[j], y[j], org, u, grid, gbox, gsize, h, inv_ramp,
                                      outside)  # fmt: skip
        sj = soft[j]
        res = sj - best
        edge = (0.01 < sj < 0.99) or abs(res) > 0.5
        usable = kind[j] != 0
        keep[j] = usable and (edge or abs(dmax) < band)
        keep2[j] = usable and (edge or abs(dmax) < band2)


@njit(cache=True, nogil=True)
def pixel_kinds_of(valid: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """Per pixel: 0 unusable, 1 measured, 2 coverage at least ``soft``, 3 at most
    (``bound`` of length 0: no bounds)."""
    kind = np.zeros(valid.size, np.int8)
    has_bound = bound.size == valid.size
    for j in range(valid.size):
        if valid[j]:
            kind[j] = 1
        elif has_bound:
            if bound[j] > 0:
                kind[j] = 2
            elif bound[j] < 0:
                kind[j] = 3
    return kind


@njit(cache=True, nogil=True)
def compact(keep: np.ndarray, x: np.ndarray, y: np.ndarray, w: np.ndarray, soft: np.ndarray,
            kind: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                       np.ndarray]:  # fmt: skip
    """The pixels where ``keep`` is true, as float64 (x, y, w, soft) and int8 kind."""
    n = 0
    for j in range(keep.size):
        if keep[j]:
            n += 1
    xs = np.empty(n)
    ys = np.empty(n)
    ws = np.empty(n)
    ss = np.empty(n)
    ks = np.empty(n, np.int8)
    m = 0
    for j in range(keep.size):
        if keep[j]:
            xs[m] = x[j]
            ys[m] = y[j]
            ws[m] = w[j]
            ss[m] = soft[j]
            ks[m] = kind[j]
            m += 1
    return xs, ys, ws, ss, ks


@njit(cache=True, nogil=True)
def checker_mask(x: np.ndarray, y: np.ndarray, cell: float) -> np.ndarray:
    """The pixels on the black squares of a checkerboard of ``cell`` (float32
    arithmetic, as numpy does it on the float32 pixel coordinates)."""
    keep = np.empty(x.size, np.bool_)
    c = np.float32(cell)
    for j in range(x.size):
        a = np.floor(np.float32(x[j]) / c) + np.floor(np.float32(y[j]) / c)
        keep[j] = (a % 2) == 0
    return keep


@njit(cache=True, nogil=True)
def fit_from(start: np.ndarray, x: np.ndarray, y: np.ndarray, w: np.ndarray,
             soft: np.ndarray, kind: np.ndarray, grid: np.ndarray, gbox: np.ndarray,
             gsize: np.ndarray, h: float, lengths: np.ndarray, lc0: float, ramp: float,
             zone: float, coarse: float, band: float, coarse_iter: int, fine_iter: int,
             fixed: np.ndarray, lo: np.ndarray, hi: np.ndarray, out_cov: np.ndarray,
             coarse_tie: bool, start_keep: np.ndarray,
             ) -> tuple[np.ndarray, float, int, int, float, float, int]:  # fmt: skip
    """One start's coarse-to-fine fit (``body_fit.fit_coarse_to_fine``) in one call.

    The coarse stage (edges ``coarse`` times wider, ``coarse_iter`` iterations at most,
    phi2 - phi3 held when ``coarse_tie``) fits the pixels within ``coarse`` ramp widths
    of the start's outline; the fine stage
    (``fine_iter``; 0: none) those within ``band`` ramp widths of the coarse result's.
    ``fixed[5]`` (a rigid build) also sets phi3 to 0; the start's joints are clipped to
    ``lo``, ``hi``.  Returns (p, SSE, pixels used and iterations of the fine stage, its
    pixel weight, the misfit of p over all the pixels given, and the work done: model
    evaluations at a pixel, a load-free measure of the cost); ``out_cov`` as
    :func:`fit_chain`'s, of the last stage.  ``start_keep`` (empty: none) is the coarse
    stage's selection at ``start`` when the caller has it (:func:`pixel_pass_two`).
    """
    n = N_PARAMS
    keep = np.empty(x.size, np.bool_)
    pw = np.zeros(n)
    p = start.copy()
    if fixed[5]:
        p[5] = 0.0
    for q in range(3, 6):
        p[q] = min(max(p[q], lo[q]), hi[q])
    # the coarse stage's pixels are selected at the start as given
    work = x.size
    if start_keep.size == x.size:
        keep[:] = start_keep
    else:
        pixel_pass(start, x, y, w, soft, kind, grid, gbox, gsize, h, lengths, lc0, ramp,
                   coarse * ramp, keep)  # fmt: skip
        work += x.size
    xs, ys, ws, ss, ks = compact(keep, x, y, w, soft, kind)
    p, sse, used, it = fit_chain(p, xs, ys, ws, ss, ks, grid, gbox, gsize, h, lengths, lc0,
                                 ramp * coarse, zone, coarse_iter, fixed, pw, lo, hi,
                                 out_cov, coarse_tie)  # fmt: skip
    work += (it + 1) * xs.size
    wsum = 1.0
    if fine_iter > 0:
        pixel_pass(p, x, y, w, soft, kind, grid, gbox, gsize, h, lengths, lc0, ramp,
                   band * ramp, keep)  # fmt: skip
        xs, ys, ws, ss, ks = compact(keep, x, y, w, soft, kind)
        p, sse, used, it = fit_chain(p, xs, ys, ws, ss, ks, grid, gbox, gsize, h, lengths,
                                     lc0, ramp, zone, fine_iter, fixed, pw, lo, hi,
                                     out_cov)  # fmt: skip
        work += x.size + (it + 1) * xs.size
        wsum = 0.0
        for j in range(ws.size):
            if ks[j] > 0:
                wsum += ws[j]
    mis = pixel_pass(p, x, y, w, soft, kind, grid, gbox, gsize, h, lengths, lc0, ramp,
                     band * ramp, keep)  # fmt: skip
    return p, sse, used, it, wsum, mis, work


@njit(cache=True, nogil=True)
def _solve_small(M: np.ndarray, b: np.ndarray, x: np.ndarray) -> None:
    """``x = M^-1 b`` for a small symmetric positive (semi-)definite ``M`` (Gaussian
    elimination with partial pivoting on copies; a vanishing pivot gives 0 there)."""
    p = b.size
    A = M.copy()
    r = b.copy()
    for k in range(p):
        piv = k
        for i in range(k + 1, p):
            if abs(A[i, k]) > abs(A[piv, k]):
                piv = i
        if piv != k:
            for j in range(p):
                A[k, j], A[piv, j] = A[piv, j], A[k, j]
            r[k], r[piv] = r[piv], r[k]
        if abs(A[k, k]) < 1e-12:
            continue
        for i in range(k + 1, p):
            g = A[i, k] / A[k, k]
            for j in range(k, p):
                A[i, j] -= g * A[k, j]
            r[i] -= g * r[k]
    for k in range(p - 1, -1, -1):
        s = r[k]
        for j in range(k + 1, p):
            s -= A[k, j] * x[j]
        x[k] = s / A[k, k] if abs(A[k, k]) >= 1e-12 else 0.0


@njit(cache=True, nogil=True)
def huber_harmonic_fit(A: np.ndarray, y: np.ndarray, iterations: int, huber: float,
                       coef: np.ndarray) -> None:  # fmt: skip
    """Robust least squares of each column of ``y`` (n, m) on the design ``A`` (n, p):
    iteratively reweighted with Huber weights on the residuals scaled by 1.4826 MAD;
    the coefficients into ``coef`` (p, m)."""
    n, p = A.shape
    m = y.shape[1]
    w = np.ones(n)
    M = np.empty((p, p))
    b = np.empty(p)
    x = np.zeros(p)
    r = np.empty(n)
    for j in range(m):
        for i in range(n):
            w[i] = 1.0
        for _ in range(iterations):
            for a in range(p):
                b[a] = 0.0
                for c in range(p):
                    M[a, c] = 1e-9 if a == c else 0.0
            for i in range(n):
                for a in range(p):
                    wa = w[i] * A[i, a]
                    b[a] += wa * y[i, j]
                    for c in range(p):
                        M[a, c] += wa * A[i, c]
            _solve_small(M, b, x)
            for i in range(n):
                s = y[i, j]
                for a in range(p):
                    s -= A[i, a] * x[a]
                r[i] = abs(s)
            scale = 1.4826 * np.median(r) + 1e-6
            for i in range(n):
                u = r[i] / (huber * scale)
                w[i] = 1.0 if u <= 1.0 else 1.0 / u
        for a in range(p):
            coef[a, j] = x[a]


@njit(cache=True, nogil=True)
def periodogram_peak(t: np.ndarray, y: np.ndarray, fs: np.ndarray) -> float:
    """The frequency of ``fs`` with the largest periodogram of ``y(t)`` (mean removed)."""
    n = t.size
    mean = 0.0
    for i in range(n):
        mean += y[i]
    mean /= max(n, 1)
    best, f_best = -1.0, fs[0]
    for k in range(fs.size):
        w = 2.0 * np.pi * fs[k]
        re = 0.0
        im = 0.0
        for i in range(n):
            re += (y[i] - mean) * np.cos(w * t[i])
            im += (y[i] - mean) * np.sin(w * t[i])
        pw = re * re + im * im
        if pw > best:
            best, f_best = pw, fs[k]
    return f_best


@njit(cache=True, nogil=True)
def fin_pixels(colour: np.ndarray, floor: np.ndarray, fin: np.ndarray, soft: np.ndarray,
               valid: np.ndarray, n_roi: int, known: np.ndarray, shadow_min: float,
               floor_like: float, small: float, not_body: float, out_soft: np.ndarray,
               out_valid: np.ndarray, bound: np.ndarray) -> None:  # fmt: skip
    """One pass of :func:`pipeline.vision.body_evidence.with_fin`: per pixel the fin's
    coverage (projection of colour - floor on fin - floor, 0..1, snapped to 0 / 1
    within ``small`` of them), the coverage the larger of it and the body's (the ROI's
    first ``n_roi`` pixels; the ring's is 0), and the pixels a shadow could have made
    as well (brightness ratio to the floor in [shadow_min, floor_like), fin coverage
    above ``small``, body coverage below ``not_body``) not valid.  ``known`` (empty: all)
    marks the pixels whose floor is known; the others keep their body coverage.  The
    shadow-ambiguous pixels' ``bound`` (empty: none) is set to 0 (unusable)."""
    n = soft.size
    has_bound = bound.size == n
    all_known = known.size == 0
    for i in range(n):
        body = soft[i] if i < n_roi else 0.0
        out_soft[i] = soft[i]
        out_valid[i] = valid[i]
        if not all_known and not known[i]:
            continue
        dd = 0.0
        num = 0.0
        cf = 0.0
        ff = 0.0
        for c in range(3):
            d = fin[c] - floor[i, c]
            e = colour[i, c] - floor[i, c]
            dd += d * d
            num += e * d
            cf += colour[i, c] * floor[i, c]
            ff += floor[i, c] * floor[i, c]
        a = num / max(dd, 1e-6)
        a = min(max(a, 0.0), 1.0)
        if a < small:
            a = 0.0
        elif a > 1.0 - small:
            a = 1.0
        k = cf / max(ff, 1e-6)
        if valid[i]:
            out_soft[i] = max(body, a)
        if k >= shadow_min and k < floor_like and a > small and body < not_body:
            out_valid[i] = False
            if has_bound:
                bound[i] = 0


@njit(cache=True, nogil=True)
def ring_places(X: np.ndarray, Y: np.ndarray, a0: int, b0: int, a1: int, b1: int,
                x0: int, y0: int, x1: int, y1: int, cx: float, cy: float, r2: float,
                rows: np.ndarray, cols: np.ndarray) -> int:  # fmt: skip
    """The frame places (row-major, as :func:`pipeline.vision.pose.floor_ring` takes
    them) of the pixels of the box [a0, a1) x [b0, b1) outside the ROI [x0, x1) x
    [y0, y1) whose world point lies within sqrt(r2) of (cx, cy), into ``rows``,
    ``cols``; their number."""
    n = 0
    for r in range(b0, b1):
        for c in range(a0, a1):
            if y0 <= r < y1 and x0 <= c < x1:
                continue
            dx = X[r, c] - cx  # float32 throughout, as floor_ring computes it
            dy = Y[r, c] - cy
            if dx * dx + dy * dy < r2:
                rows[n] = r
                cols[n] = c
                n += 1
    return n


@njit(cache=True, nogil=True)
def gather_colours(crop: np.ndarray, a0: int, b0: int, med: np.ndarray, done: np.ndarray,
                   tile: int, rows: np.ndarray, cols: np.ndarray, colour: np.ndarray,
                   floor: np.ndarray, known: np.ndarray) -> None:  # fmt: skip
    """Per place (``rows``, ``cols``: frame pixels): its colour in ``crop`` (the frame's
    box from column ``a0``, row ``b0``), its background ``med`` and whether the
    background tile is computed (``done``, tiles of ``tile`` pixels; empty: all are);
    where it is not, the floor is the pixel's own colour."""
    check = done.size > 0
    for i in range(rows.size):
        r, c = rows[i], cols[i]
        ok = True
        if check:
            ok = done[min(r // tile, done.shape[0] - 1), min(c // tile, done.shape[1] - 1)]
        known[i] = ok
        for k in range(3):
            v = np.float32(crop[r - b0, c - a0, k])
            colour[i, k] = v
            floor[i, k] = med[r, c, k] if ok else v
