"""numba kernels of the fused 2-D Gaussian evaluation (:mod:`ergodic_dso.problem._fused2`).

Two sweeps per evaluation instead of some four hundred array operations:

* :func:`forward` reads the flat variables, builds every agent's mean and Cholesky entries
  ``l0 = exp(R00)``, ``l1 = R10``, ``l2 = exp(R11)``, and writes the objective (the free
  agents' KL), the constraint vector in the problem's row order (pairs, walls, speed,
  acceleration, spread, sub-step pairs, sub-step walls; a first interval that
  :meth:`~ergodic_dso.CouplingProblem.first_interval_checked` leaves unchecked reads -1)
  and what the backward sweep needs: the
  pairs' ``(s0, s1, s2, 1/det, v0, v1)``, the walls' five partials, the steps and step
  changes;
* :func:`backward` takes the weights of the objective and of every row to the gradient of
  the flat variables (the formulas of :mod:`ergodic_dso.problem._gauss2` and
  :mod:`ergodic_dso.problem.motion`, summed per entry as they are met).

Everything is float64; the wall mass of a moving spread is
:func:`~ergodic_dso.measures._bvn2_numba.box_mass`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ergodic_dso._numba_cache import drop_stale
from ergodic_dso.measures import _boxes, _bvn2_numba
from ergodic_dso.measures._bvn2_numba import (
    MAX_NODES,
    axis_mass,
    axis_units,
    box_mass_terms,
    far_cell,
)

# the kernels below compile in the wall masses' helpers and constants
drop_stale(__file__, [_bvn2_numba.__file__, _boxes.__file__])

_LOG_2PI = math.log(2.0 * math.pi)


@njit(cache=True, error_model="numpy", inline="always")
def _pair(m, l0, l1, l2, i, j, t, w2, out, p):
    """``log N(m_i - m_j; 0, S_i + S_j + w2 I)`` at index ``t`` of the arrays, with ``(s0,
    s1, s2, 1/det, v0, v1)`` written into ``out[p, t] (6,)``.

    The helpers called per point take numbers where they can, index rows in place and are
    inlined: numba counts a reference to each array a compiled call takes (atomically, at
    its start and end), which at a hundred wall points and fifty pairs per evaluation was
    a tenth of its time."""
    li0, li1, li2, lj0, lj1, lj2 = l0[i, t], l1[i, t], l2[i, t], l0[j, t], l1[j, t], l2[j, t]
    c00i, c01i, c11i = li0 ** 2, li0 * li1, li1 ** 2 + li2 ** 2
    c00j, c01j, c11j = lj0 ** 2, lj0 * lj1, lj1 ** 2 + lj2 ** 2
    s0 = c00i + c00j + w2
    s1 = c01i + c01j
    s2 = c11i + c11j + w2
    dx = m[i, t, 0] - m[j, t, 0]
    dy = m[i, t, 1] - m[j, t, 1]
    det = s0 * s2 - s1 * s1
    idet = 1.0 / det
    v0 = (s2 * dx - s1 * dy) * idet
    v1 = (s0 * dy - s1 * dx) * idet
    out[p, t, 0], out[p, t, 1], out[p, t, 2] = s0, s1, s2
    out[p, t, 3], out[p, t, 4], out[p, t, 5] = idet, v0, v1
    return -0.5 * (2.0 * _LOG_2PI + math.log(det) + (dx * v0 + dy * v1))


@njit(cache=True, error_model="numpy", inline="always")
def _pair_back(g, sv, p, l0, l1, l2, i, j, t, gm, g0, g1, g2):
    """Add the gradient of ``g * lo`` (saved ``sv[p, t] (6,)``) to ``gm (.., 2)``, ``g0, g1,
    g2`` at index ``t`` of agents ``i`` and ``j``."""
    s0, s1, s2 = sv[p, t, 0], sv[p, t, 1], sv[p, t, 2]
    idet, v0, v1 = sv[p, t, 3], sv[p, t, 4], sv[p, t, 5]
    h0 = -0.5 * g * (s2 * idet - v0 * v0)
    h1 = g * (s1 * idet + v0 * v1)
    h2 = -0.5 * g * (s0 * idet - v1 * v1)
    gm[i, t, 0] -= g * v0
    gm[i, t, 1] -= g * v1
    gm[j, t, 0] += g * v0
    gm[j, t, 1] += g * v1
    for a in (i, j):
        e0, e1, e2 = l0[a, t], l1[a, t], l2[a, t]
        g0[a, t] += 2.0 * e0 * h0 + e1 * h1
        g1[a, t] += e0 * h1 + 2.0 * e1 * h2
        g2[a, t] += 2.0 * e2 * h2


@njit(cache=True, error_model="numpy", inline="always")
def _wall_back(gw, jac, a, q, gm, g0, g1, g2):
    """Add ``gw`` times a wall row's partials ``jac[a, q] (5,)`` (in ``m0, m1, l0, l1, l2``)
    to ``gm``, ``g0``, ``g1``, ``g2`` at index ``q`` of agent ``a``."""
    gm[a, q, 0] += gw * jac[a, q, 0]
    gm[a, q, 1] += gw * jac[a, q, 1]
    g0[a, q] += gw * jac[a, q, 2]
    g1[a, q] += gw * jac[a, q, 3]
    g2[a, q] += gw * jac[a, q, 4]


@njit(cache=True, error_model="numpy", inline="always")
def _spread_change(l0, l1, l2, anchor, n, a, t):
    """``L^t - L^{t-1}`` of agent ``a`` (spread agent ``n``) as its entries ``(d0, d1,
    d2)``, ``L^{-1}`` the anchor ``anchor[n]``."""
    if t == 0:
        return l0[a, 0] - anchor[n, 0], l1[a, 0] - anchor[n, 1], l2[a, 0] - anchor[n, 2]
    return (l0[a, t] - l0[a, t - 1], l1[a, t] - l1[a, t - 1], l2[a, t] - l2[a, t - 1])


@njit(cache=True, error_model="numpy", inline="always")
def _kl_terms(qa, qb, qc, d0, d1, e0, e1, e2):
    """The KL's terms of a free agent at a step: ``L_q^{-1} L = [[t0, 0], [t1, t2]]`` and ``z
    = L_q^{-1} (m_q - m) = (z0, z1)``, with ``L_q^{-1} = [[qa, 0], [qb, qc]]``, ``m_q - m =
    (d0, d1)``, ``L = [[e0, 0], [e1, e2]]``."""
    return (qa * e0, qb * e0 + qc * e1, qc * e2, qa * d0, qb * d0 + qc * d1)


@njit(cache=True, error_model="numpy", inline="always")
def _diag_mass(m0, m1, s0, s1, cells, neglect):
    """The exact mass of ``N((m0, m1), diag(s0^2, s1^2))`` in the union of ``cells``,
    ``sum_r P_r0 P_r1`` with ``P_rk = Phi(b_rk) - Phi(a_rk)``, and its partials in the mean
    (``d / d m_k = -sum_r P_r,1-k (phi(b_rk) - phi(a_rk)) / s_k``): ``(mass, d / d m0, d /
    d m1)`` (the spread is constant). A cell beyond ``sqrt(2 neglect)``
    deviations on an axis is left out (its mass is at most ``Phi(-sqrt(2 neglect))``, 2.4e-20
    at the default; :mod:`~ergodic_dso.measures._bvn2_numba`, "Negligible terms")."""
    tot = d0 = d1 = 0.0
    c = 1.0 / math.sqrt(2.0 * math.pi)
    zf = math.sqrt(2.0 * neglect)
    for r in range(cells.shape[0]):
        a0, b0 = axis_units(cells[r, 0, 0], cells[r, 1, 0], m0, s0)
        a1, b1 = axis_units(cells[r, 0, 1], cells[r, 1, 1], m1, s1)
        if far_cell(a0, b0, a1, b1, zf):
            continue
        p0 = axis_mass(a0, b0, zf)
        p1 = axis_mass(a1, b1, zf)
        tot += p0 * p1
        d0 -= p1 * c * (math.exp(-0.5 * b0 * b0) - math.exp(-0.5 * a0 * a0)) / s0
        d1 -= p0 * c * (math.exp(-0.5 * b1 * b1) - math.exp(-0.5 * a1 * a1)) / s1
    return tot, d0, d1


@njit(cache=True, error_model="numpy", inline="always")
def _wall(kind, m0, m1, e0, e1, e2, c0, c1, cells, thr, neglect, jac, a, q, nodes):
    """The wall mass of a point ``(m0, m1)`` with factor entries ``(e0, e1, e2)`` (``kind``
    1: its spread moves, :func:`~ergodic_dso.measures._bvn2_numba.box_mass`; 2: the constant
    per-axis spread ``(c0, c1)``; 0: none), terms bounded by ``exp(-neglect)`` left out; its
    partials written into ``jac[a, q] (5,)`` (kinds 1 and 2)."""
    if kind == 1:
        tot, j0, j1, j2, j3, j4 = box_mass_terms(m0, m1, e0, e1, e2, cells, thr, neglect,
                                                 nodes)
    elif kind == 2:
        tot, j0, j1 = _diag_mass(m0, m1, c0, c1, cells, neglect)
        j2 = j3 = j4 = 0.0
    else:
        return 0.0
    jac[a, q, 0], jac[a, q, 1], jac[a, q, 2], jac[a, q, 3], jac[a, q, 4] = j0, j1, j2, j3, j4
    return tot


@njit(cache=True, error_model="numpy")
def forward(
    x, mean_off, raw_off, M0, R0,  # variables
    free, abc, mq, logdet_q,  # KL
    I, J, w2, lb, lb_first,  # pairs (lb_first (P,): the first interval's bounds)
    kind, cstd, cstd_sub, cells, thr, neglect, max_wall,  # walls (cells (0, 2, 2): none)
    start, sidx, step2, aidx, last, turn2, s, motion,  # motion (motion: 0/1)
    pidx, anchor, spread2,  # the spread rows' agents, L^{-1} entries (F_s, 3), bounds^2
    pair_first, wall_first,  # (P,), (A,) 1 where the first interval is checked
    M, l0, l1, l2, g, pair_sv, wall_jac, D, E, Ms, s0_, s1_, s2_, sub_sv, sub_jac,
):
    """One evaluation; returns the objective and fills ``g`` and the work arrays."""
    A, T = M.shape[0], M.shape[1]
    P = I.shape[0]
    k = s.shape[0]
    walls = cells.shape[0] > 0
    nodes = np.empty((2, MAX_NODES))  # box_mass_terms's work array
    r00 = np.empty((A, T))
    r11 = np.empty((A, T))
    for a in range(A):
        mo, ro = mean_off[a], raw_off[a]
        for t in range(T):
            if mo >= 0:
                M[a, t, 0] = x[mo + 2 * t]
                M[a, t, 1] = x[mo + 2 * t + 1]
            else:
                M[a, t, 0] = M0[a, t, 0]
                M[a, t, 1] = M0[a, t, 1]
            if ro >= 0:
                q00, q10, q11 = x[ro + 4 * t], x[ro + 4 * t + 2], x[ro + 4 * t + 3]
            else:
                q00, q10, q11 = R0[a, t, 0], R0[a, t, 2], R0[a, t, 3]
            r00[a, t], r11[a, t] = q00, q11
            l0[a, t] = math.exp(q00)
            l1[a, t] = q10
            l2[a, t] = math.exp(q11)
    # the free agents' KL
    F = free.shape[0]
    obj = 0.0
    if F:
        total = 0.0
        for n in range(F):
            a_ = free[n]
            for t in range(T):
                t0, t1, t2, z0, z1 = _kl_terms(
                    abc[0, n, t], abc[1, n, t], abc[2, n, t], mq[n, t, 0] - M[a_, t, 0],
                    mq[n, t, 1] - M[a_, t, 1], l0[a_, t], l1[a_, t], l2[a_, t])
                total += t0 * t0 + t1 * t1 + t2 * t2 + z0 * z0 + z1 * z1
                total -= 2.0 * (r00[a_, t] + r11[a_, t])
        obj = 0.5 * (total + (logdet_q - 2.0 * F * T))
    row = 0
    for p in range(P):
        for t in range(T):
            g[row] = _pair(M, l0, l1, l2, I[p], J[p], t, w2, pair_sv, p) - lb[p, t]
            row += 1
    if walls:
        for a in range(A):
            for t in range(T):
                mass = _wall(kind[a], M[a, t, 0], M[a, t, 1], l0[a, t], l1[a, t], l2[a, t],
                             cstd[a, t, 0], cstd[a, t, 1], cells, thr, neglect, wall_jac, a, t,
                             nodes)
                g[row] = mass / max_wall - 1.0
                row += 1
    if not motion:
        return obj
    # steps from the current positions, and their changes from the last observed step
    for a in range(A):
        for t in range(T):
            for c in range(2):
                prev = start[a, c] if t == 0 else M[a, t - 1, c]
                D[a, t, c] = M[a, t, c] - prev
    for n in range(sidx.shape[0]):
        a = sidx[n]
        for t in range(T):
            g[row] = (D[a, t, 0] ** 2 + D[a, t, 1] ** 2) / step2[n] - 1.0
            row += 1
    for n in range(aidx.shape[0]):
        a = aidx[n]
        for t in range(T):
            for c in range(2):
                E[n, t, c] = D[a, t, c] - (last[n, c] if t == 0 else D[a, t - 1, c])
            g[row] = (E[n, t, 0] ** 2 + E[n, t, 1] ** 2) / turn2[n] - 1.0
            row += 1
    for n in range(pidx.shape[0]):
        a = pidx[n]
        for t in range(T):
            d0, d1, d2 = _spread_change(l0, l1, l2, anchor, n, a, t)
            g[row] = (d0 * d0 + d1 * d1 + d2 * d2) / spread2[n] - 1.0
            row += 1
    if k == 0 or (P == 0 and not walls):
        return obj
    # the sub-steps: means and factor entries interpolated (from the start and a zero
    # spread before step 0); index j T + t between steps t - 1 and t
    for a in range(A):
        for j in range(k):
            sj = s[j]
            for t in range(T):
                q = j * T + t
                for c in range(2):
                    prev = start[a, c] if t == 0 else M[a, t - 1, c]
                    Ms[a, q, c] = (1.0 - sj) * prev + sj * M[a, t, c]
                p0 = 0.0 if t == 0 else l0[a, t - 1]
                p1 = 0.0 if t == 0 else l1[a, t - 1]
                p2 = 0.0 if t == 0 else l2[a, t - 1]
                s0_[a, q] = (1.0 - sj) * p0 + sj * l0[a, t]
                s1_[a, q] = (1.0 - sj) * p1 + sj * l1[a, t]
                s2_[a, q] = (1.0 - sj) * p2 + sj * l2[a, t]
    for p in range(P):
        for j in range(k):
            for t in range(T):
                q = j * T + t
                if t == 0 and not pair_first[p]:  # an unchecked first interval
                    g[row] = -1.0
                else:
                    lo = _pair(Ms, s0_, s1_, s2_, I[p], J[p], q, w2, sub_sv, p)
                    g[row] = lo - (lb_first[p] if t == 0 else lb[p, t])
                row += 1
    if walls:
        for a in range(A):
            for j in range(k):
                for t in range(T):
                    q = j * T + t
                    if t == 0 and not wall_first[a]:
                        g[row] = -1.0
                    else:
                        mass = _wall(kind[a], Ms[a, q, 0], Ms[a, q, 1], s0_[a, q], s1_[a, q],
                                     s2_[a, q], cstd_sub[a, q, 0], cstd_sub[a, q, 1], cells,
                                     thr, neglect, sub_jac, a, q, nodes)
                        g[row] = mass / max_wall - 1.0
                    row += 1
    return obj


@njit(cache=True, error_model="numpy")
def backward(
    w_obj, wc, mean_off, raw_off,
    free, abc, mq,
    I, J,
    kind, walls, max_wall,
    sidx, step2, aidx, turn2, s, motion, pidx, anchor, spread2, pair_first, wall_first,
    M, l0, l1, l2, pair_sv, wall_jac, D, E, s0_, s1_, s2_, sub_sv, sub_jac,
    out,
):
    """The gradient of ``w_obj * objective + wc . constraints`` in the flat variables,
    written into ``out`` (zeroed here)."""
    A, T = M.shape[0], M.shape[1]
    P = I.shape[0]
    k = s.shape[0]
    gm = np.zeros((A, T, 2))
    g0 = np.zeros((A, T))
    g1 = np.zeros((A, T))
    g2 = np.zeros((A, T))
    glog = np.zeros(A)  # d / d R00 and d / d R11 of the KL's -log det
    F = free.shape[0]
    if F and w_obj != 0.0:
        for n in range(F):
            a_ = free[n]
            glog[a_] = w_obj
            for t in range(T):
                qa, qb, qc = abc[0, n, t], abc[1, n, t], abc[2, n, t]
                t0, t1, t2, z0, z1 = _kl_terms(
                    qa, qb, qc, mq[n, t, 0] - M[a_, t, 0], mq[n, t, 1] - M[a_, t, 1],
                    l0[a_, t], l1[a_, t], l2[a_, t])
                g0[a_, t] += w_obj * (qa * t0 + qb * t1)
                g1[a_, t] += w_obj * (qc * t1)
                g2[a_, t] += w_obj * (qc * t2)
                gm[a_, t, 0] -= w_obj * (qa * z0 + qb * z1)
                gm[a_, t, 1] -= w_obj * (qc * z1)
    row = 0
    for p in range(P):
        for t in range(T):
            if wc[row] != 0.0:
                _pair_back(wc[row], pair_sv, p, l0, l1, l2, I[p], J[p], t, gm, g0, g1, g2)
            row += 1
    if walls:
        for a in range(A):
            for t in range(T):
                gw = wc[row] / max_wall
                if kind[a] and gw != 0.0:
                    _wall_back(gw, wall_jac, a, t, gm, g0, g1, g2)
                row += 1
    if motion:
        gD = np.zeros((A, T, 2))
        for n in range(sidx.shape[0]):
            a = sidx[n]
            for t in range(T):
                c_ = 2.0 * wc[row] / step2[n]
                gD[a, t, 0] += c_ * D[a, t, 0]
                gD[a, t, 1] += c_ * D[a, t, 1]
                row += 1
        for n in range(aidx.shape[0]):
            a = aidx[n]
            for t in range(T):
                c_ = 2.0 * wc[row] / turn2[n]
                for c in range(2):
                    ge = c_ * E[n, t, c]
                    gD[a, t, c] += ge
                    if t > 0:
                        gD[a, t - 1, c] -= ge
                row += 1
        for n in range(pidx.shape[0]):
            a = pidx[n]
            for t in range(T):
                c_ = 2.0 * wc[row] / spread2[n]
                if c_ != 0.0:
                    d0, d1, d2 = _spread_change(l0, l1, l2, anchor, n, a, t)
                    g0[a, t] += c_ * d0
                    g1[a, t] += c_ * d1
                    g2[a, t] += c_ * d2
                    if t > 0:
                        g0[a, t - 1] -= c_ * d0
                        g1[a, t - 1] -= c_ * d1
                        g2[a, t - 1] -= c_ * d2
                row += 1
        for a in range(A):
            for t in range(T):
                for c in range(2):
                    gm[a, t, c] += gD[a, t, c]
                    if t > 0:
                        gm[a, t - 1, c] -= gD[a, t, c]
        if k and (P or walls):
            gms = np.zeros((A, k * T, 2))
            gs0 = np.zeros((A, k * T))
            gs1 = np.zeros((A, k * T))
            gs2 = np.zeros((A, k * T))
            for p in range(P):
                for j in range(k):
                    for t in range(T):
                        q = j * T + t
                        if (t > 0 or pair_first[p]) and wc[row] != 0.0:
                            _pair_back(wc[row], sub_sv, p, s0_, s1_, s2_, I[p], J[p], q,
                                       gms, gs0, gs1, gs2)
                        row += 1
            if walls:
                for a in range(A):
                    for j in range(k):
                        for t in range(T):
                            q = j * T + t
                            gw = wc[row] / max_wall
                            if kind[a] and (t > 0 or wall_first[a]) and gw != 0.0:
                                _wall_back(gw, sub_jac, a, q, gms, gs0, gs1, gs2)
                            row += 1
            # the transpose of the interpolation (step t - 1 weighs 1 - s, step t weighs s)
            for a in range(A):
                for j in range(k):
                    sj = s[j]
                    for t in range(T):
                        q = j * T + t
                        for c in range(2):
                            gm[a, t, c] += sj * gms[a, q, c]
                        g0[a, t] += sj * gs0[a, q]
                        g1[a, t] += sj * gs1[a, q]
                        g2[a, t] += sj * gs2[a, q]
                        if t > 0:
                            for c in range(2):
                                gm[a, t - 1, c] += (1.0 - sj) * gms[a, q, c]
                            g0[a, t - 1] += (1.0 - sj) * gs0[a, q]
                            g1[a, t - 1] += (1.0 - sj) * gs1[a, q]
                            g2[a, t - 1] += (1.0 - sj) * gs2[a, q]
    # to the flat variables: l0 = exp(R00), l1 = R10, l2 = exp(R11); the upper entry unused
    out[:] = 0.0
    for a in range(A):
        mo, ro = mean_off[a], raw_off[a]
        for t in range(T):
            if mo >= 0:
                out[mo + 2 * t] = gm[a, t, 0]
                out[mo + 2 * t + 1] = gm[a, t, 1]
            if ro >= 0:
                out[ro + 4 * t] = g0[a, t] * l0[a, t] - glog[a]
                out[ro + 4 * t + 2] = g1[a, t]
                out[ro + 4 * t + 3] = g2[a, t] * l2[a, t] - glog[a]
