"""numba kernel of one inner solve of the augmented Lagrangian on a fused 2-D Gaussian
problem: :func:`~ergodic_dso.solvers.quasi_newton.lbfgs` with its strong Wolfe line search,
the L-BFGS memory of :class:`~ergodic_dso.solvers.quasi_newton.LBFGSMemory` and the
augmented Lagrangian of :class:`~ergodic_dso.solvers.al._ArrayLagrangian` around the fused
evaluation (:mod:`ergodic_dso.problem._fused2_numba`), as one compiled loop.

In Python, the iteration around a compiled evaluation costs about a quarter of an
evaluation's time in the closed loop (the line search's decisions, the memory's ring
buffer, an :class:`~ergodic_dso.problem._fused2.ArrayEvaluation` and its state per call).
Here the same steps and decisions are taken on the same numbers: the same formulas in the
same order, the inner products summed in index order as
:func:`~ergodic_dso.solvers._lbfgs_numba.dot` sums them for the Python iteration, so the
two give the same iterates to the bit (``tests/solvers/test_array_path.py``).

:func:`inner_solve` releases the GIL (``nogil``): the solves of one plan from different
starts run on threads side by side (``PlannerConfig.solve_threads``).

``C`` is the problem's constants, a :class:`~ergodic_dso.problem._fused2.FusedConstants`
(:attr:`~ergodic_dso.problem._fused2.FusedGaussian2.constants`). An evaluation's ``aux`` is
``(objective, constraints, l0, l1, l2)``, what its problem state is built from.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ergodic_dso._numba_cache import drop_stale
from ergodic_dso.measures import _boxes, _bvn2_numba
from ergodic_dso.problem import _fused2_numba
from ergodic_dso.problem._fused2_numba import backward, forward
from ergodic_dso.solvers import _lbfgs_numba, quasi_newton
from ergodic_dso.solvers._lbfgs_numba import asum, dot, two_loop

# the kernels below compile in the fused evaluation, the L-BFGS helpers and the line
# search's cubic step
drop_stale(__file__, [_fused2_numba.__file__, _bvn2_numba.__file__, _boxes.__file__,
                      _lbfgs_numba.__file__, quasi_newton.__file__])

__all__ = ["evaluate", "inner_solve"]


@njit(cache=True, error_model="numpy")
def evaluate(z, C, lam, lam_sq, mu):
    """The augmented Lagrangian ``L = f + (|max(0, lam + mu g)|^2 - |lam|^2) / (2 mu)`` at
    ``z (n,)``, its gradient and the evaluation's ``aux`` (``inf`` and a NaN gradient where
    ``L`` is not finite)."""
    A, T = C.M0.shape[0], C.M0.shape[1]
    P = C.I.shape[0]
    kT = C.s.shape[0] * T
    M = np.empty((A, T, 2))
    l0, l1, l2 = np.empty((A, T)), np.empty((A, T)), np.empty((A, T))
    g = np.empty(C.rows)
    pair_sv = np.empty((P, T, 6))
    wall_jac = np.zeros((A, T, 5))
    D = np.empty((A, T, 2))
    E = np.empty((C.aidx.shape[0], T, 2))
    Ms = np.empty((A, kT, 2))
    s0, s1, s2 = np.empty((A, kT)), np.empty((A, kT)), np.empty((A, kT))
    sub_sv = np.empty((P, kT, 6))
    sub_jac = np.zeros((A, kT, 5))
    obj = forward(
        z, C.mean_off, C.raw_off, C.M0, C.R0,
        C.free, C.abc, C.mq, C.logdet_q,
        C.I, C.J, C.w2, C.lb, C.lb_first,
        C.kind, C.cstd, C.cstd_sub, C.cells, C.thr, C.neglect, C.max_wall,
        C.start, C.sidx, C.step2, C.aidx, C.last, C.turn2, C.s, C.motion,
        C.pidx, C.anchor, C.spread2, C.pair_first, C.wall_first,
        M, l0, l1, l2, g, pair_sv, wall_jac, D, E, Ms, s0, s1, s2, sub_sv, sub_jac,
    )
    aux = (obj, g, l0, l1, l2)
    f = obj
    if g.shape[0]:
        shifted = np.maximum(lam + mu * g, 0.0)
        f += (dot(shifted, shifted) - lam_sq) / (2.0 * mu)
    else:
        shifted = g
    if not math.isfinite(f):
        return math.inf, np.full(C.n, np.nan), aux
    out = np.empty(C.n)
    backward(
        1.0, shifted, C.mean_off, C.raw_off, C.free, C.abc, C.mq, C.I, C.J,
        C.kind, C.walls, C.max_wall,
        C.sidx, C.step2, C.aidx, C.turn2, C.s, C.motion, C.pidx, C.anchor, C.spread2,
        C.pair_first, C.wall_first,
        M, l0, l1, l2, pair_sv, wall_jac, D, E, s0, s1, s2, sub_sv, sub_jac, out,
    )
    return f, out, aux


# the cubic step of the line search: quasi_newton's own function, compiled
_cubic_min = njit(cache=True, error_model="numpy")(quasi_newton.cubic_min_between)


@njit(cache=True, error_model="numpy")
def _max_abs(v):
    m = 0.0
    for i in range(v.shape[0]):
        a = abs(v[i])
        if a > m or a != a:  # (NaN propagates, as NumPy's max)
            m = a
    return m


@njit(cache=True, error_model="numpy")
def _strong_wolfe(C, lam, lam_sq, mu, x, t, d, f, g, gtd, aux, c1, c2, tolerance_change,
                  max_ls, capped):
    """:func:`~ergodic_dso.solvers.quasi_newton.strong_wolfe` on :func:`evaluate` (a
    bracket of one point holds it twice):
    returns ``(f, g, aux, t, evaluations)`` at the accepted step."""
    d_norm = _max_abs(d)
    f_new, g_new, aux_new = evaluate(x + t * d, C, lam, lam_sq, mu)
    evals = 1
    while not math.isfinite(f_new) and evals < max_ls:
        t *= 0.1
        f_new, g_new, aux_new = evaluate(x + t * d, C, lam, lam_sq, mu)
        evals += 1
    gtd_new = dot(g_new, d)
    t_prev, f_prev, g_prev, gtd_prev, aux_prev = 0.0, f, g, gtd, aux
    done = False
    ls_iter = evals - 1 if capped else 0
    # the bracket: two entries (a one-point bracket holds its point twice)
    b0 = b1 = bf0 = bf1 = bgtd0 = bgtd1 = 0.0
    bg0 = bg1 = g
    baux0 = baux1 = aux
    bracketed = False
    while ls_iter < max_ls:
        if f_new > (f + c1 * t * gtd) or (ls_iter > 1 and f_new >= f_prev):
            b0, b1, bf0, bf1 = t_prev, t, f_prev, f_new
            bg0, bg1, bgtd0, bgtd1 = g_prev, g_new, gtd_prev, gtd_new
            baux0, baux1 = aux_prev, aux_new
            bracketed = True
            break
        if abs(gtd_new) <= -c2 * gtd:
            b0 = b1 = t
            bf0 = bf1 = f_new
            bg0 = bg1 = g_new
            baux0 = baux1 = aux_new
            done = True
            bracketed = True
            break
        if gtd_new >= 0:
            b0, b1, bf0, bf1 = t_prev, t, f_prev, f_new
            bg0, bg1, bgtd0, bgtd1 = g_prev, g_new, gtd_prev, gtd_new
            baux0, baux1 = aux_prev, aux_new
            bracketed = True
            break
        min_step = t + 0.01 * (t - t_prev)
        max_step = t * 10
        tmp = t
        t = _cubic_min(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, min_step, max_step)
        t_prev, f_prev, g_prev, gtd_prev, aux_prev = tmp, f_new, g_new, gtd_new, aux_new
        f_new, g_new, aux_new = evaluate(x + t * d, C, lam, lam_sq, mu)
        evals += 1
        gtd_new = dot(g_new, d) if math.isfinite(f_new) else math.nan
        ls_iter += 1
    if ls_iter == max_ls:
        b0, b1, bf0, bf1 = 0.0, t, f, f_new
        bg0, bg1, baux0, baux1 = g, g_new, aux, aux_new
        bgtd0, bgtd1 = gtd, gtd_new
        bracketed = True
    if not bracketed:  # (not reached: the Python search would fail here too)
        return f, g, aux, 0.0, evals
    insuf_progress = False
    low = 0 if bf0 <= bf1 else 1
    while not done and ls_iter < max_ls:
        if abs(b1 - b0) * d_norm < tolerance_change:
            break
        t = _cubic_min(b0, bf0, bgtd0, b1, bf1, bgtd1, min(b0, b1), max(b0, b1))
        bmax, bmin = max(b0, b1), min(b0, b1)
        eps = 0.1 * (bmax - bmin)
        if min(bmax - t, t - bmin) < eps:
            if insuf_progress or t >= bmax or t <= bmin:
                t = bmax - eps if abs(t - bmax) < abs(t - bmin) else bmin + eps
                insuf_progress = False
            else:
                insuf_progress = True
        else:
            insuf_progress = False
        f_new, g_new, aux_new = evaluate(x + t * d, C, lam, lam_sq, mu)
        evals += 1
        gtd_new = dot(g_new, d) if math.isfinite(f_new) else math.nan
        ls_iter += 1
        f_low = bf0 if low == 0 else bf1
        if not (f_new <= (f + c1 * t * gtd) and f_new < f_low):
            if low == 0:  # the new point replaces the high end
                b1, bf1, bg1, bgtd1, baux1 = t, f_new, g_new, gtd_new, aux_new
            else:
                b0, bf0, bg0, bgtd0, baux0 = t, f_new, g_new, gtd_new, aux_new
            low = 0 if bf0 <= bf1 else 1
        else:
            if abs(gtd_new) <= -c2 * gtd:
                done = True
            else:
                b_low = b0 if low == 0 else b1
                b_high = b1 if low == 0 else b0
                if gtd_new * (b_high - b_low) >= 0:  # the low end becomes the high end
                    if low == 0:
                        b1, bf1, bg1, bgtd1, baux1 = b0, bf0, bg0, bgtd0, baux0
                    else:
                        b0, bf0, bg0, bgtd0, baux0 = b1, bf1, bg1, bgtd1, baux1
            if low == 0:
                b0, bf0, bg0, bgtd0, baux0 = t, f_new, g_new, gtd_new, aux_new
            else:
                b1, bf1, bg1, bgtd1, baux1 = t, f_new, g_new, gtd_new, aux_new
    if low == 0:
        return bf0, bg0, baux0, b0, evals
    return bf1, bg1, baux1, b1, evals


@njit(cache=True, error_model="numpy", nogil=True)
def inner_solve(C, lam, lam_sq, mu, x, f, g, aux, V, rho, alpha, mem, max_iter,
                tolerance_grad, tolerance_change, max_eval, hard):
    """:func:`~ergodic_dso.solvers.quasi_newton.lbfgs` (``restart``, no deadline) from
    ``x (n,)`` with ``f, g, aux`` there, on :func:`evaluate`. The L-BFGS memory is ``V (2,
    m, n)`` (the pairs ``s``, ``y`` in ring slots), ``rho (m,)`` (``1 / s^T y``), ``alpha
    (m,)`` scratch and ``mem (3,)`` = ``(k, start, gamma)``, updated in place. ``max_eval``
    and ``hard`` as :func:`~ergodic_dso.solvers.quasi_newton.lbfgs` derives them.

    Returns ``(x, f, g, aux, iterations, evaluations)`` (not counting the one at ``x``)."""
    m = V.shape[1]
    evals = 1
    n_iter = 0
    if _max_abs(g) <= tolerance_grad or max_eval <= 1:
        return x, f, g, aux, 0, 0
    have_prev = False
    prev_g = g
    d = g
    t = 1.0
    while n_iter < max_iter:
        n_iter += 1
        if have_prev:
            y = g - prev_g
            s = d * t
            ys = dot(y, s)
            if ys > 1e-10:  # LBFGSMemory.push
                k, start = int(mem[0]), int(mem[1])
                if k < m:
                    slot = k
                    k += 1
                else:
                    slot = start
                    start = (start + 1) % m
                V[0, slot] = s
                V[1, slot] = y
                rho[slot] = 1.0 / ys
                mem[0], mem[1], mem[2] = k, start, ys / dot(y, y)
        k = int(mem[0])
        if k:
            d = two_loop(V[0], V[1], rho, int(mem[1]), k, mem[2], g, alpha)
            t = 1.0
        elif not have_prev:
            d = -g
            t = min(1.0, 1.0 / asum(g))
        else:
            d = g * (-mem[2])
            t = 1.0
        prev_g, prev_f = g, f
        have_prev = True
        gtd = dot(g, d)
        model = k > 0
        if gtd > -tolerance_change:
            if model:  # not a descent direction: forget the model
                mem[0], mem[1], mem[2] = 0.0, 0.0, 1.0
                have_prev = False
                continue
            break
        # (the line search's own tolerance_change is strong_wolfe's default, 1e-9, as in
        # lbfgs)
        f_new, g_new, aux_new, t, ls_evals = _strong_wolfe(
            C, lam, lam_sq, mu, x, t, d, f, g, gtd, aux, 1e-4, 0.9, 1e-9,
            max_eval - evals - (1 if hard else 0), hard,
        )
        evals += ls_evals
        if model and not f_new < f and evals < max_eval:
            # no decrease along the quasi-Newton direction: forget it, steepest descent
            mem[0], mem[1], mem[2] = 0.0, 0.0, 1.0
            have_prev = False
            continue
        if not math.isfinite(f_new):
            break
        f, g, aux = f_new, g_new, aux_new
        x = x + t * d
        if n_iter == max_iter or evals >= max_eval:
            break
        if _max_abs(g) <= tolerance_grad:
            break
        if _max_abs(d * t) <= tolerance_change:
            break
        if abs(f - prev_f) < tolerance_change:
            break
    return x, f, g, aux, n_iter, evals - 1
