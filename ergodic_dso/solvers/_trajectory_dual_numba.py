"""Compiled twins of the trajectory-weight solver's hot loops
(:mod:`ergodic_dso.solvers.trajectory_dual`), on the CPU where numba is installed.

**The subproblem dual.** :func:`dual_solve` is ``_Dual(ga, gv, rho, base, tau).solve(lam,
dtol, max_newton)`` as one numba call. The maths is that of
:class:`~ergodic_dso.solvers.trajectory_dual._Dual`, step for step: with ``F`` free agents of
``N`` (padded) particles and ``E`` constraints, each with a field on at most two agents
(``ga (E, 2)``, ``F``: no agent; ``gv (E, 2, N)``),

    log w_i'(lam) = (base_i - sum_e lam_e g_{e,i}) / (1 + tau) - log Z_i(lam),
    D(lam) = -(1 + tau) sum_i log Z_i(lam) - lam . rho,
    grad D_e = sum_i g_{e,i} . w_i' - rho_e,
    -hess D_ef = sum_i Cov_{w_i'}(g_{e,i}, g_{f,i}) / (1 + tau),

maximised over ``0 <= lam <= lam_cap`` by projected Newton steps on the free constraints
(``lam_e > 0`` or a positive gradient; the curvature shifted until it factorises, the
multipliers at zero whose step would leave the bound dropped, at most ``bound_rounds``
factorisations), an Armijo backtracking of 30 halvings, the curvature's diagonal where no
Newton step length ascends, and the weak-duality certificate ``D > cap`` of an infeasible
subproblem. The torch class does the same in about a hundred tensor operations per Newton
step.

**The tables.** :func:`build_blocks` builds the tables ``K~[n, m] = exp(xa[n] . ya[:, m])``
of free-free blocks from their augmented coordinates (entries at or below the floor are 0)
and, reading each row once while it is in the cache, each table's largest entry, its
smallest on the supports and both fields ``K~ w_j`` and ``K~^T w_i``.

Every loop runs in index order without reassociation (numba's default; a row product is
four partial sums in a fixed order), the dual and the fields in float64, so a result does
not depend on the CPU's vector width; the exponentials of the tables are the per-step
dual's fast exp (``solvers/dual/_numba.py``), compiled with FMA contraction like its other
callers. The results are not the torch path's to the bit (its sums run in another order):
``tests/solvers/test_trajectory_dual.py`` holds the two to each other within tolerances.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ergodic_dso._numba_cache import drop_stale
from ergodic_dso.solvers.dual import _numba as _dual_numba
from ergodic_dso.solvers.dual._numba import exponent_row, fast_exp

# the table sweep compiles in the fast exp of the per-step dual's kernels
drop_stale(__file__, [_dual_numba.__file__])

__all__ = ["build_blocks", "dual_solve"]


@njit(cache=True)
def _evaluate(ga, gv, rho, base, t1, lam, logw, w):
    """``D(lam)`` and ``grad D`` ``(E,)``; writes ``log w'`` and ``w'`` ``(F, N)``."""
    F, N = base.shape
    E = lam.shape[0]
    for f in range(F):
        for n in range(N):
            logw[f, n] = 0.0
    for e in range(E):
        le = lam[e]
        for k in range(2):
            a = ga[e, k]
            if a < F:
                for n in range(N):
                    logw[a, n] += gv[e, k, n] * le
    lse_sum = 0.0
    for f in range(F):
        m = -math.inf
        for n in range(N):
            x = (base[f, n] - logw[f, n]) / t1
            logw[f, n] = x
            if x > m:
                m = x
        if m == -math.inf:
            lse = -math.inf
        else:
            s = 0.0
            for n in range(N):
                s += math.exp(logw[f, n] - m)
            lse = m + math.log(s)
        for n in range(N):
            x = logw[f, n] - lse
            logw[f, n] = x
            w[f, n] = math.exp(x)
        lse_sum += lse
    lr = 0.0
    for e in range(E):
        lr += lam[e] * rho[e]
    D = -t1 * lse_sum - lr
    grad = np.empty(E)
    for e in range(E):
        s = 0.0
        for k in range(2):
            a = ga[e, k]
            if a < F:
                for n in range(N):
                    s += gv[e, k, n] * w[a, n]
        grad[e] = s - rho[e]
    return D, grad


@njit(cache=True)
def _hessian(ga, gv, t1, idx, w):
    """``-hess D`` ``(n, n)`` on the constraints ``idx``: ``sum_i Cov_{w_i'}(g_e, g_f) /
    (1 + tau)``, the fields of a constraint on one agent summed."""
    F, N = w.shape
    n = idx.shape[0]
    G = np.zeros((n, F, N))
    on = np.zeros((n, F), dtype=np.bool_)
    for r in range(n):
        e = idx[r]
        for k in range(2):
            a = ga[e, k]
            if a < F:
                on[r, a] = True
                for j in range(N):
                    G[r, a, j] += gv[e, k, j]
    mu = np.zeros((n, F))
    for r in range(n):
        for a in range(F):
            if on[r, a]:
                s = 0.0
                for j in range(N):
                    s += G[r, a, j] * w[a, j]
                mu[r, a] = s
    H = np.empty((n, n))
    for r in range(n):
        for c in range(r + 1):
            s = 0.0
            for a in range(F):
                if on[r, a] and on[c, a]:
                    t = 0.0
                    for j in range(N):
                        t += G[r, a, j] * G[c, a, j] * w[a, j]
                    s += t - mu[r, a] * mu[c, a]
            H[r, c] = s / t1
            H[c, r] = s / t1
    return H


@njit(cache=True)
def _cholesky(C, L):
    """The lower Cholesky factor of ``C`` into ``L``; whether ``C`` is positive definite."""
    n = C.shape[0]
    for j in range(n):
        s = C[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = C[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def _chol_solve(L, b):
    """``x`` with ``L L^T x = b``."""
    n = b.shape[0]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@njit(cache=True)
def _newton_step(ga, gv, t1, idx, lam, g, w, bound_rounds):
    """The shifted Newton step on ``idx`` with the multipliers at zero whose step would leave
    the bound dropped (``_Dual._newton_step``); returns ``(idx, step)``."""
    step = np.empty(0)
    for rounds_left in range(bound_rounds - 1, -1, -1):
        C = _hessian(ga, gv, t1, idx, w)
        n = idx.shape[0]
        dmax = -math.inf
        for i in range(n):
            if C[i, i] > dmax:
                dmax = C[i, i]
        nu = 1e-10 * dmax + 1e-14
        for i in range(n):
            C[i, i] += nu
        L = np.zeros((n, n))
        factored = _cholesky(C, L)
        while not factored and nu < 1e300:
            nu *= 100.0
            for i in range(n):
                C[i, i] += nu
            factored = _cholesky(C, L)
        if not factored:  # a curvature that is not finite: no step
            return idx, np.zeros(n)
        b = np.empty(n)
        for i in range(n):
            b[i] = g[idx[i]]
        step = _chol_solve(L, b)
        n_leave = 0
        for i in range(n):
            if lam[idx[i]] <= 0.0 and step[i] < 0.0:
                n_leave += 1
        if rounds_left == 0 or n_leave == 0 or n_leave == n:
            break
        keep = np.empty(n - n_leave, dtype=idx.dtype)
        m = 0
        for i in range(n):
            if not (lam[idx[i]] <= 0.0 and step[i] < 0.0):
                keep[m] = idx[i]
                m += 1
        idx = keep
    return idx, step


@njit(cache=True)
def _ascend(ga, gv, rho, base, t1, lam, D, g, idx, step, lam_cap, logw, w):
    """Armijo backtracking along ``step`` on ``idx`` (``_Dual._ascend``); returns whether a
    step length ascended, the new multipliers, ``D`` and its gradient (``logw``, ``w``
    hold the new weights when it did)."""
    alpha = 1.0
    E = lam.shape[0]
    for _ in range(30):
        new = lam.copy()
        for i in range(idx.shape[0]):
            v = lam[idx[i]] + alpha * step[i]
            new[idx[i]] = min(max(v, 0.0), lam_cap)
        Dn, gn = _evaluate(ga, gv, rho, base, t1, new, logw, w)
        gain = 0.0
        for e in range(E):
            gain += g[e] * (new[e] - lam[e])
        if Dn >= D + 1e-4 * max(gain, 0.0) and Dn >= D - 1e-12 * abs(D):
            return True, new, Dn, gn
        alpha *= 0.5
    return False, lam, D, g


@njit(cache=True)
def dual_solve(ga, gv, rho, base, t1, lam, dtol, max_newton, lam_cap, bound_rounds):
    """Projected Newton ascent of the subproblem dual from ``lam`` (module docstring).

    ``ga`` ``(E, 2)`` int64, ``gv`` ``(E, 2, N)``, ``rho`` ``(E,)``, ``base`` ``(F, N)``
    (``-inf`` off the supports), ``lam`` ``(E,)``, all float64; ``t1 = 1 + tau``. Returns
    ``(lam, log w' (F, N), iterations, certified)``; ``certified``: ``D`` rose past ``cap =
    sum_i max_n (-base_{i,n})`` (over the supports), the largest primal objective."""
    F, N = base.shape
    E = lam.shape[0]
    cap = 0.0
    for f in range(F):
        low = math.inf
        for n in range(N):
            if math.isfinite(base[f, n]) and base[f, n] < low:
                low = base[f, n]
        cap -= low
    lam = lam.copy()
    logw = np.empty((F, N))
    w = np.empty((F, N))
    logw_t = np.empty((F, N))  # a trial step's weights
    w_t = np.empty((F, N))
    D, g = _evaluate(ga, gv, rho, base, t1, lam, logw, w)
    certified = False
    it = 0
    for it in range(1, max_newton + 1):  # noqa: B007
        worst = 0.0
        for e in range(E):
            pg = g[e] if lam[e] > 0.0 else max(g[e], 0.0)
            a = abs(pg)
            if a != a:
                worst = a
                break
            if a > worst:
                worst = a
        if worst <= dtol:
            break
        n_free = 0
        for e in range(E):
            if lam[e] > 0.0 or g[e] > 0.0:
                n_free += 1
        if n_free == 0:  # a non-finite gradient (overflowing ratios): no step
            break
        free = np.empty(n_free, dtype=np.int64)
        m = 0
        for e in range(E):
            if lam[e] > 0.0 or g[e] > 0.0:
                free[m] = e
                m += 1
        idx, step = _newton_step(ga, gv, t1, free, lam, g, w, bound_rounds)
        ok, new, Dn, gn = _ascend(ga, gv, rho, base, t1, lam, D, g, idx, step, lam_cap,
                                  logw_t, w_t)
        if not ok:  # the projected gradient scaled by the curvature's diagonal
            H = _hessian(ga, gv, t1, free, w)
            dmax = -math.inf
            for i in range(n_free):
                if H[i, i] > dmax:
                    dmax = H[i, i]
            floor = 1e-12 * dmax + 1e-300
            step = np.empty(n_free)
            for i in range(n_free):
                step[i] = g[free[i]] / max(H[i, i], floor)
            ok, new, Dn, gn = _ascend(ga, gv, rho, base, t1, lam, D, g, free, step, lam_cap,
                                      logw_t, w_t)
        if not ok:
            break
        moved = 0.0
        top = 0.0
        for e in range(E):
            moved = max(moved, abs(new[e] - lam[e]))
            top = max(top, abs(new[e]))
        lam, D, g = new, Dn, gn
        logw, logw_t = logw_t, logw
        w, w_t = w_t, w
        if D > cap + 1e-9 * (1.0 + abs(cap)):  # weak duality: infeasible
            certified = True
            break
        if moved <= 1e-12 * (1.0 + top):
            break
    return lam, logw, it, certified



# ------------------------------------------------------------------------------ the tables


@njit(error_model="numpy", fastmath={"contract"}, cache=True)
def _table_row(x, ya, floor, row):
    """``row[m] = exp(e_m)`` for ``e_m = sum_k x[k] ya[k, m] > floor``, else 0 (``x (D,)``,
    ``ya (D, N)``, in the tables' dtype; the fast exp of the per-step dual's kernels)."""
    exponent_row(x, ya, row)
    for m in range(row.shape[0]):
        e = row[m]
        row[m] = fast_exp(e) if e > floor else row.dtype.type(0.0)


@njit(error_model="numpy", cache=True)
def build_blocks(xa, ya, floor, wi, wj, si, sj, table, kmax, kmin, c, d):
    """The tables of ``B`` blocks and what the solver reads of them, in one sweep.

    ``table[q, n, m] = exp(xa[q, n] . ya[q, :, m])`` where the exponent exceeds ``floor``,
    else 0 (``xa (B, N, D)``, ``ya (B, D, N)``: the augmented coordinates of
    ``trajectory_dual``'s ``build``, ``-inf`` off the supports); ``kmax[q]`` its largest
    entry, ``kmin[q]`` its smallest on the supports (``si, sj (B, N)``), ``c[q] = table[q]
    wj[q]`` and ``d[q] = table[q]^T wi[q]`` (``wi, wj (B, N)`` float64; ``c, d`` float64).
    Each row is built, then read once for the four results; the row products are four
    partial sums over the columns ``m mod 4`` added in a fixed order (the same on every
    CPU)."""
    B, N = table.shape[0], table.shape[1]
    N4 = N - N % 4
    for q in range(B):
        dq = d[q]
        for m in range(N):
            dq[m] = 0.0
        top = -math.inf
        low = math.inf
        for n in range(N):
            row = table[q, n]
            _table_row(xa[q, n], ya[q], floor, row)
            u = wi[q, n]
            w = wj[q]
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            s3 = 0.0
            for m in range(0, N4, 4):
                x0 = np.float64(row[m])
                x1 = np.float64(row[m + 1])
                x2 = np.float64(row[m + 2])
                x3 = np.float64(row[m + 3])
                s0 += x0 * w[m]
                s1 += x1 * w[m + 1]
                s2 += x2 * w[m + 2]
                s3 += x3 * w[m + 3]
                dq[m] += u * x0
                dq[m + 1] += u * x1
                dq[m + 2] += u * x2
                dq[m + 3] += u * x3
            for m in range(N4, N):
                x = np.float64(row[m])
                s0 += x * w[m]
                dq[m] += u * x
            c[q, n] = (s0 + s1) + (s2 + s3)
            on = si[q, n]
            for m in range(N):
                x = np.float64(row[m])
                if x > top:
                    top = x
                if on and sj[q, m] and x < low:
                    low = x
        kmax[q] = top
        kmin[q] = low
