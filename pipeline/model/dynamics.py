"""Lagrangian dynamics of the four-link fish with Morison hydrodynamics (eqs. 2-17).

Full coordinates  p = [x0, y0, theta0, phi1, phi2, phi3]  (head CM, heading, joints).
The generalized coordinates of eq. (12) are the free subset q = [x0, y0, theta0, phi3];
phi1, phi2 are prescribed by the CPG.  For the rigid build JN4 phi3 is prescribed too
(phi3 = 0, a holonomic constraint), giving the 3-DOF equations in (x0, y0, theta0).

Kinematics (see :mod:`pipeline.model.kinematics`): link CM positions are linear in the
forward unit vectors u_k = (cos theta_k, sin theta_k),

    r_i = r_0 + sum_k a_ik u_k,     theta_k = theta0 + sum_{j<=k} phi_j,

so their velocity is v_i = J_i(p) p_dot with

    J_i = [I_2 | sum_k a_ik u_k' S_k],  u_k' = (-sin theta_k, cos theta_k),

where S_k (1x6) selects the angles that theta_k sums, and the acceleration is
a_i = J_i p_ddot + b_i with the centripetal bias b_i = -sum_k a_ik u_k theta_k_dot^2.

Lagrange's equations (eq. 12) for T = sum 1/2 m_i |v_i|^2 + 1/2 I_i theta_i_dot^2 and
E = 1/2 K phi3^2 (K = springs_per_joint * Ks; E = Ks phi3^2 for two springs, eq. 10)
are then exactly the Jacobian-projected Newton-Euler equations

    M(p) p_ddot + h(p, p_dot) = Q(p, p_dot) + tau,
    M = sum m_i J_i^T J_i + I_i S_i^T S_i,   h = sum m_i J_i^T b_i,

with tau = [0, 0, 0, tau1, tau2, -K phi3].  Fluid forces (eqs. 13-17):

* added mass -m_a,i a_i and added inertia -I_a,i theta_i_ddot (m_a = cma m_i,
  I_a = cIa I_i) are linear in the accelerations, so they are moved to the left:
  m_i -> (1 + cma) m_i, I_i -> (1 + cIa) I_i.  This counts them once, as the Morison
  reaction (``ModelConventions.added_mass = "morison"``); ``"double"`` also keeps them
  in the kinetic energy as eq. (9) literally does (m_i -> (1 + 2 cma) m_i).
* drag in each link's frame at its CM, eq. (14) (``ModelConventions.drag_point =
  "midpoint"`` evaluates and applies it at the link's geometric centre instead, with
  that point's velocity and Jacobian):
  F_x = -1/2 rho cf_i Sx_i |v_x| v_x,  F_y = -1/2 rho cd_i Sy_i |v_y| v_y,
  rotated to the world (eq. 15) and projected: Q += J_i^T F_i.

Partitioning p into free (F) and prescribed (P) coordinates,

    M_FF p_ddot_F = Q_F + tau_F - h_F - M_FP p_ddot_P,
    tau_P = M_PF p_ddot_F + M_PP p_ddot_P + h_P - Q_P,

the second line giving the servo torques tau1, tau2 for the efficiency, eq. (19).

Extension hooks
---------------
The compiled integrator takes two numba functions so effects the base model lacks can
be added without touching this file (see :mod:`pipeline.model.extensions`):

* ``drive_hook(t, phi_c, dphi_c, ddphi_c, hp, es, phi, dphi, ddphi, esd)`` maps the
  CPG command of J1, J2 to the joints' actual motion (e.g. a servo lag), may own
  extension states ``es`` (derivatives into ``esd``);
* ``force_hook(t, p, pd, r, v, th, thd, J, hp, es, Q, esd)`` adds generalized forces
  into ``Q`` (6,) from the link CM positions ``r`` (4,2), velocities ``v`` (4,2),
  angles ``th``, rates ``thd`` and Jacobians ``J`` (4,2,6).

A function taking dispatchers cannot be cached on disk as such, so ``rhs_full`` and
``integrate_rk4`` are compiled per process and hook pair; the base model and the
built-in effects reach them through one cached caller with fixed hooks
(:mod:`pipeline.model.hook_cache`).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from pipeline.model.cpg import cpg_joint_command as from_cpg_cmd
from pipeline.model.cpg import cpg_rhs as from_cpg_rhs
from pipeline.model.cpg import start_envelope

# state layout: [cpg(4) | x0 y0 theta0 phi3 | rates(4) | extension states]
N_CPG = 4
N_Q = 4
IDX_Q = 4
IDX_QD = 8
N_BASE = 12

# physical-parameter vector layout (see pack_physics)
#   [0:4] effective mass, [4:8] effective inertia, [8:24] a (4x4 row-major),
#   [24:28] 1/2 rho cf S_x, [28:32] 1/2 rho cd S_y, [32] K (N m/rad), [33] rigid flag,
#   [34:50] drag-point offsets (4x4, as a), [50] 1 = drag at those points, 0 = at the CMs
N_PHYS = 51
# diagnostics per sample: tau1 tau2 P_act P_drag phi1..3 dphi1..3 ddphi1 ddphi2
N_DIAG = 12


def drag_point_offsets(body, where: str) -> np.ndarray:
    """Offsets a[i, k] (as :func:`~pipeline.model.kinematics.cm_offsets`) of the points
    the drag acts at: ``"midpoint"``, each link's geometric centre (L0: l_0/2 behind
    the nose, i.e. lc_0 - l_0/2 ahead of C0; link i >= 1: l_i/2 behind J_i)."""
    from pipeline.model.kinematics import cm_offsets

    if where != "midpoint":
        raise ValueError(f"drag_point={where!r}: use 'cm' or 'midpoint'")
    geo = body.arrays()
    a = cm_offsets(body)
    a[0, 0] = geo["lc"][0] - 0.5 * geo["length"][0]
    for i in range(1, 4):
        a[i, i] = -0.5 * geo["length"][i]
    return a


@nb.njit(cache=True)
def noop_drive_hook(t, phi_c, dphi_c, ddphi_c, hp, es, phi, dphi, ddphi, esd):
    """Identity drive: the joints follow the CPG command exactly."""
    for i in range(2):
        phi[i] = phi_c[i]
        dphi[i] = dphi_c[i]
        ddphi[i] = ddphi_c[i]


@nb.njit(cache=True)
def noop_force_hook(t, p, pd, r, v, th, thd, J, hp, es, Q, esd):
    """No extra generalized force."""
    return


@nb.njit(cache=True)
def link_state(p, pd, a, r, v, th, thd, J, bias):
    """Fill link CM positions, velocities, angles, rates, Jacobians and biases."""
    th[0] = p[2]
    thd[0] = pd[2]
    for k in range(1, 4):
        th[k] = th[k - 1] + p[2 + k]
        thd[k] = thd[k - 1] + pd[2 + k]
    for i in range(4):
        for c in range(6):
            J[i, 0, c] = 0.0
            J[i, 1, c] = 0.0
        J[i, 0, 0] = 1.0
        J[i, 1, 1] = 1.0
        rx = p[0]
        ry = p[1]
        bx = 0.0
        by = 0.0
        for k in range(i + 1):
            aik = a[i, k]
            if aik == 0.0:
                continue
            ck = math.cos(th[k])
            sk = math.sin(th[k])
            rx += aik * ck
            ry += aik * sk
            # theta_k depends on theta0 (column 2) and phi_j, j <= k (columns 3..2+k)
            for c in range(2, 3 + k):
                J[i, 0, c] += -aik * sk
                J[i, 1, c] += aik * ck
            w2 = thd[k] * thd[k]
            bx -= aik * ck * w2
            by -= aik * sk * w2
        r[i, 0] = rx
        r[i, 1] = ry
        bias[i, 0] = bx
        bias[i, 1] = by
        vx = 0.0
        vy = 0.0
        for c in range(6):
            vx += J[i, 0, c] * pd[c]
            vy += J[i, 1, c] * pd[c]
        v[i, 0] = vx
        v[i, 1] = vy


@nb.njit(cache=True)
def mass_bias_drag(phys, r, v, th, J, bias, M, h, Q, vd, Jd):
    """Mass matrix M (6x6), bias h (6,) and drag generalized force Q (6,).

    The drag uses the drag points' velocities ``vd`` and Jacobians ``Jd`` (the CMs'
    ``v``, ``J`` unless ``ModelConventions.drag_point`` says otherwise).
    """
    for c1 in range(6):
        h[c1] = 0.0
        Q[c1] = 0.0
        for c2 in range(6):
            M[c1, c2] = 0.0
    for i in range(4):
        m = phys[i]
        inertia = phys[4 + i]
        for c1 in range(6):
            j0 = J[i, 0, c1]
            j1 = J[i, 1, c1]
            if j0 == 0.0 and j1 == 0.0:
                continue
            for c2 in range(c1, 6):
                M[c1, c2] += m * (j0 * J[i, 0, c2] + j1 * J[i, 1, c2])
            h[c1] += m * (j0 * bias[i, 0] + j1 * bias[i, 1])
        # rotational part: S_i selects theta0 and phi_1..phi_i (columns 2..2+i)
        for c1 in range(2, 3 + i):
            for c2 in range(c1, 3 + i):
                M[c1, c2] += inertia
        # drag in the link frame at the CM (eq. 14), rotated to the world (eq. 15)
        ct = math.cos(th[i])
        st = math.sin(th[i])
        vxl = ct * vd[i, 0] + st * vd[i, 1]
        vyl = -st * vd[i, 0] + ct * vd[i, 1]
        fxl = -phys[24 + i] * abs(vxl) * vxl
        fyl = -phys[28 + i] * abs(vyl) * vyl
        fx = ct * fxl - st * fyl
        fy = st * fxl + ct * fyl
        for c in range(6):
            Q[c] += Jd[i, 0, c] * fx + Jd[i, 1, c] * fy
    for c1 in range(6):
        for c2 in range(c1):
            M[c1, c2] = M[c2, c1]


@nb.njit(cache=True)
def solve_spd(A, b, n, x):
    """Solve A[:n,:n] x = b[:n] for symmetric positive definite A (Cholesky, in place)."""
    L = np.zeros((4, 4))
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(s) if s > 0.0 else 1e-300
            else:
                L[i, j] = s / L[j, j]
    y = np.zeros(4)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@nb.njit(cache=False)  # takes hook dispatchers: numba cannot cache those
def rhs_full(t, y, phys, cpg_prm, hp, drive_hook, force_hook, dy, diag):
    """State derivative ``dy``; ``diag`` receives [tau1, tau2, P_act, P_drag, phi1..3 & rates].

    ``diag`` (12,): tau1, tau2, actuator power tau.phi_dot, drag dissipation
    -sum F_i.v_i (>= 0), phi1, phi2, phi3, dphi1, dphi2, dphi3, ddphi1, ddphi2.
    """
    n_ext = y.shape[0] - N_BASE
    es = y[N_BASE:]
    esd = np.zeros(max(n_ext, 1))
    # CPG and drive
    cpg_s = y[0:4]
    cpg_d = np.empty(4)
    from_cpg_rhs(cpg_s, cpg_prm, cpg_d)
    phi_c = np.empty(2)
    dphi_c = np.empty(2)
    ddphi_c = np.empty(2)
    from_cpg_cmd(cpg_s, cpg_prm, phi_c, dphi_c, ddphi_c)
    if cpg_prm[9] > 0.0:  # soft start (ModelConventions.cpg_start = "ramp")
        start_envelope(t, cpg_prm[9], phi_c, dphi_c, ddphi_c)
    phi = np.empty(2)
    dphi = np.empty(2)
    ddphi = np.empty(2)
    drive_hook(t, phi_c, dphi_c, ddphi_c, hp, es, phi, dphi, ddphi, esd)
    rigid = phys[33] != 0.0
    p = np.empty(6)
    pd = np.empty(6)
    p[0] = y[IDX_Q]
    p[1] = y[IDX_Q + 1]
    p[2] = y[IDX_Q + 2]
    p[3] = phi[0]
    p[4] = phi[1]
    p[5] = 0.0 if rigid else y[IDX_Q + 3]
    pd[0] = y[IDX_QD]
    pd[1] = y[IDX_QD + 1]
    pd[2] = y[IDX_QD + 2]
    pd[3] = dphi[0]
    pd[4] = dphi[1]
    pd[5] = 0.0 if rigid else y[IDX_QD + 3]
    a = phys[8:24].reshape((4, 4))
    r = np.empty((4, 2))
    v = np.empty((4, 2))
    th = np.empty(4)
    thd = np.empty(4)
    J = np.empty((4, 2, 6))
    bias = np.empty((4, 2))
    link_state(p, pd, a, r, v, th, thd, J, bias)
    M = np.empty((6, 6))
    h = np.empty(6)
    Q = np.empty(6)
    if phys[50] != 0.0:  # drag at other points than the CMs
        rd = np.empty((4, 2))
        vd = np.empty((4, 2))
        thdd = np.empty(4)
        thd_d = np.empty(4)
        Jd = np.empty((4, 2, 6))
        bias_d = np.empty((4, 2))
        link_state(p, pd, phys[34:50].reshape((4, 4)), rd, vd, thdd, thd_d, Jd, bias_d)
        mass_bias_drag(phys, r, v, th, J, bias, M, h, Q, vd, Jd)
    else:
        mass_bias_drag(phys, r, v, th, J, bias, M, h, Q, v, J)
    # drag dissipation before hooks add their forces
    p_drag = 0.0
    for c in range(6):
        p_drag -= Q[c] * pd[c]
    force_hook(t, p, pd, r, v, th, thd, J, hp, es, Q, esd)
    if not rigid:
        Q[5] -= phys[32] * p[5]
    # free / prescribed partition
    nf = 3 if rigid else 4
    free = np.array([0, 1, 2, 5])
    pdd_p = np.zeros(6)
    pdd_p[3] = ddphi[0]
    pdd_p[4] = ddphi[1]
    Mff = np.empty((4, 4))
    rhs = np.empty(4)
    for i in range(nf):
        fi = free[i]
        s = Q[fi] - h[fi]
        for c in range(3, 5):
            s -= M[fi, c] * pdd_p[c]
        rhs[i] = s
        for j in range(nf):
            Mff[i, j] = M[fi, free[j]]
    acc = np.zeros(4)
    solve_spd(Mff, rhs, nf, acc)
    pdd = pdd_p.copy()
    for i in range(nf):
        pdd[free[i]] = acc[i]
    # servo torques tau_P = (M pdd + h - Q)_P on the active joints
    for jj in range(2):
        c = 3 + jj
        s = h[c] - Q[c]
        for k in range(6):
            s += M[c, k] * pdd[k]
        diag[jj] = s
    diag[2] = diag[0] * pd[3] + diag[1] * pd[4]
    diag[3] = p_drag
    diag[4] = p[3]
    diag[5] = p[4]
    diag[6] = p[5]
    diag[7] = pd[3]
    diag[8] = pd[4]
    diag[9] = pd[5]
    diag[10] = ddphi[0]
    diag[11] = ddphi[1]
    # assemble dy
    for i in range(4):
        dy[i] = cpg_d[i]
    dy[IDX_Q] = pd[0]
    dy[IDX_Q + 1] = pd[1]
    dy[IDX_Q + 2] = pd[2]
    dy[IDX_Q + 3] = pd[5]
    dy[IDX_QD] = pdd[0]
    dy[IDX_QD + 1] = pdd[1]
    dy[IDX_QD + 2] = pdd[2]
    dy[IDX_QD + 3] = 0.0 if rigid else pdd[5]
    for i in range(n_ext):
        dy[N_BASE + i] = esd[i]



@nb.njit(cache=False)  # takes hook dispatchers: numba cannot cache those
def integrate_rk4(y0, t0, dt_out, n_out, substeps, phys, cpg_prm, hp, drive_hook, force_hook,
                  v_limit):
    """Classical RK4 with ``substeps`` fixed steps per output interval.

    Returns (Y (n_out, n_state), D (n_out, N_DIAG), n_done).  Integration stops early
    (``n_done < n_out``) when the state turns non-finite or the head speed exceeds
    ``v_limit``: a diverging simulation costs at most one trial's effort.
    """
    n = y0.shape[0]
    Y = np.full((n_out, n), np.nan)
    D = np.full((n_out, N_DIAG), np.nan)
    y = y0.copy()
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    tmp = np.empty(n)
    diag = np.empty(N_DIAG)
    h = dt_out / substeps
    t = t0
    for i in range(n_out):
        rhs_full(t, y, phys, cpg_prm, hp, drive_hook, force_hook, k1, diag)
        ok = True
        for j in range(n):
            if not math.isfinite(y[j]):
                ok = False
        if not ok or math.hypot(y[IDX_QD], y[IDX_QD + 1]) > v_limit:
            return Y, D, i
        Y[i] = y
        D[i] = diag
        if i == n_out - 1:
            break
        for s in range(substeps):
            if s > 0:  # the first stage's k1 is the output evaluation above
                rhs_full(t, y, phys, cpg_prm, hp, drive_hook, force_hook, k1, diag)
            for j in range(n):
                tmp[j] = y[j] + 0.5 * h * k1[j]
            rhs_full(t + 0.5 * h, tmp, phys, cpg_prm, hp, drive_hook, force_hook, k2, diag)
            for j in range(n):
                tmp[j] = y[j] + 0.5 * h * k2[j]
            rhs_full(t + 0.5 * h, tmp, phys, cpg_prm, hp, drive_hook, force_hook, k3, diag)
            for j in range(n):
                tmp[j] = y[j] + h * k3[j]
            rhs_full(t + h, tmp, phys, cpg_prm, hp, drive_hook, force_hook, k4, diag)
            for j in range(n):
                y[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            t += h
        t = t0 + (i + 1) * dt_out
    return Y, D, n_out
