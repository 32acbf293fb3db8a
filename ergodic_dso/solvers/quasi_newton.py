"""Quasi-Newton minimisation of a smooth function of a flat vector: curvature models
(:class:`LBFGSMemory`, the compact L-BFGS form; :class:`BlockBFGS`, one dense BFGS matrix
per time step) and the iteration :func:`lbfgs` with the strong Wolfe line search
:func:`strong_wolfe` (the steps and decisions of :class:`torch.optim.LBFGS`).

References: Nocedal & Wright, *Numerical Optimization*, 2nd ed., section 7.2 (L-BFGS; the
compact form: Byrd, Nocedal & Schnabel, Math. Programming 63, 1994) and section 7.4
(partially separable functions; Griewank & Toint, *Partitioned variable metric updates for
large structured optimization problems*, Numer. Math. 39, 1982).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from scipy.linalg.lapack import dtrtri as _dtrtri
from torch import Tensor

from ergodic_dso._compat import optional_module

__all__ = [
    "BlockBFGS", "InnerResult", "LBFGSMemory", "Vector", "array_dot", "cubic_min",
    "cubic_min_between", "eval_budget", "lbfgs", "max_abs", "strong_wolfe",
]

#: A flat vector: a tensor, or a float64 NumPy array on the array path of the solvers
#: (:meth:`~ergodic_dso.problem.coupling.CouplingProblem.array_path`); the iteration is
#: the same on both.
Vector = Tensor | np.ndarray


def max_abs(v: Vector) -> float:
    """``max_i |v_i|``."""
    return float(np.abs(v).max()) if isinstance(v, np.ndarray) else float(v.abs().max())


def _kernels():
    """:mod:`ergodic_dso.solvers._lbfgs_numba` (compiled, or loaded from numba's cache, on
    first use), ``None`` without numba."""
    return optional_module("ergodic_dso.solvers._lbfgs_numba")


def _asum(v: Vector) -> float:
    """``sum_i |v_i|`` (on arrays, summed in index order where numba is installed: the same
    rounding on every CPU, :mod:`~ergodic_dso.solvers._lbfgs_numba`)."""
    if isinstance(v, np.ndarray):
        K = _kernels()
        return K.asum(v) if K is not None else float(np.abs(v).sum())
    return float(v.abs().sum())


def array_dot(a: np.ndarray, b: np.ndarray) -> float:
    """``a^T b`` of two float64 vectors, summed in index order where numba is installed (the
    same rounding on every CPU; NumPy's ``a @ b`` calls the CPU's own BLAS kernel,
    :mod:`~ergodic_dso.solvers._lbfgs_numba`), ``a @ b`` without it."""
    K = _kernels()
    return K.dot(a, b) if K is not None else float(a @ b)


def _dot(a: Vector, b: Vector) -> float:
    """``a^T b`` (:func:`array_dot` on arrays)."""
    return array_dot(a, b) if isinstance(a, np.ndarray) else float(a.dot(b))


class LBFGSMemory:
    """Limited-memory BFGS inverse Hessian in compact form (Byrd, Nocedal & Schnabel 1994).

    With the ``k <= size`` most recent pairs ``s_i = x_{i+1} - x_i``, ``y_i = g_{i+1} - g_i``
    (oldest first) as rows of ``S, Y (k, n)``, ``R = triu(S Y^T)`` (``R_ij = s_i^T y_j``,
    ``i <= j``), ``D = diag(R)`` and ``gamma = s^T y / y^T y`` of the newest pair,

    .. math:: H = \\gamma I + V^T \\Gamma \\begin{pmatrix} R^{-T} (D + \\gamma Y Y^T) R^{-1}
              & -R^{-T} \\\\ -R^{-1} & 0 \\end{pmatrix} \\Gamma V, \\qquad
              V = \\begin{pmatrix} S \\\\ Y \\end{pmatrix}, \\quad
              \\Gamma = \\mathrm{diag}(I_k, \\gamma I_k),

    the same matrix as the two-loop recursion of :class:`torch.optim.LBFGS`. The pairs sit in
    a ring buffer ``(2, size, n)`` (no copies when the oldest is dropped); the Gram matrices
    ``S Y^T``, ``Y Y^T`` and the middle ``(2k, 2k)`` block are kept in float64 NumPy arrays,
    the block formed once per new pair. A direction ``-H g`` is then three small
    matrix-vector products instead of the ``4k`` vector operations of the two-loop recursion.

    Given NumPy vectors (the array path of :func:`~ergodic_dso.solvers.al.solve_al`), the
    memory keeps the pairs in NumPy and a direction is the two-loop recursion itself
    (Nocedal & Wright, algorithm 7.4; one compiled loop where numba is installed,
    :mod:`ergodic_dso.solvers._lbfgs_numba`): the same matrix, no Gram matrices to update.
    """

    def __init__(self, size: int) -> None:
        self.size = int(size)
        self.V: Vector | None = None  # (2, size, n): s_i then y_i, in ring order
        self.reset()

    def reset(self) -> None:
        """Forget every pair (``H = I``)."""
        m = self.size
        self.k = 0  # stored pairs
        self.start = 0  # ring slot of the oldest pair
        self.SY = np.zeros((m, m))  # s_a^T y_b, ring slots
        self.YY = np.zeros((m, m))  # y_a^T y_b
        self._upper = np.triu(np.ones((m, m)))
        self.mid: Tensor | None = None  # (2k, 2k), ring order, Gamma folded in
        self.gamma = 1.0

    def array_buffers(self, n: int) -> None:
        """Make the NumPy ring buffers of pairs of ``n`` variables (``V (2, size, n)``,
        ``rho``, the two-loop scratch), dropping every pair, unless they are there already."""
        if isinstance(self.V, np.ndarray) and self.V.shape[-1] == n:
            return
        m = self.size
        self.V = np.zeros((2, m, n))
        self.rho = np.zeros(m)
        self._alpha = np.zeros(m)
        self.k = self.start = 0

    def push(self, s: Vector, y: Vector, ys: float) -> None:
        """Store the pair ``(s, y)`` (``ys = s^T y > 0``), dropping the oldest when full.
        Tensors or NumPy arrays (then the pairs are kept in NumPy)."""
        m = self.size
        array = isinstance(s, np.ndarray)
        V = self.V
        if array:
            fresh = not isinstance(V, np.ndarray) or V.shape[-1] != s.size
        else:
            fresh = not isinstance(V, Tensor) or V.shape[-1] != s.numel() or V.dtype != s.dtype
        if fresh:
            if array:
                self.array_buffers(s.size)
            else:
                self.V = torch.zeros(2, m, s.numel(), dtype=s.dtype, device=s.device)
                self.k = self.start = 0
        if self.k < m:
            slot = self.k
            self.k += 1
        else:
            slot = self.start
            self.start = (self.start + 1) % m
        k = self.k
        V = self.V
        if array:  # the two-loop recursion needs the pair and 1 / s^T y only
            V[0, slot] = s
            V[1, slot] = y
            self.rho[slot] = 1.0 / ys
            self.gamma = ys / array_dot(y, y)
            return
        V[0, slot].copy_(s)
        V[1, slot].copy_(y)
        # products of every stored vector with the new pair: [S s, S y; Y s, Y y]
        P = torch.matmul(V[:, :k], torch.stack([s, y], 1))  # (2, k, 2)
        P = P.numpy() if P.device.type == "cpu" and P.dtype == torch.float64 else (
            P.double().cpu().numpy()
        )
        mid = self._middle(P, slot, ys)
        if mid is None:
            self.mid = None
        elif s.device.type == "cpu" and s.dtype == torch.float64:
            self.mid = torch.from_numpy(mid)
        else:
            self.mid = torch.as_tensor(mid, dtype=s.dtype, device=s.device)

    def _middle(self, P: np.ndarray, slot: int, ys: float) -> np.ndarray | None:
        """Enter the products ``P (2, k, 2)`` of the pair stored in ``slot`` into the Gram
        matrices and return the middle block ``(2k, 2k)`` (ring order); ``None`` after a
        reset (a singular ``R``)."""
        m, k = self.size, self.k
        SY, YY = self.SY, self.YY
        SY[:k, slot] = P[0, :, 1]  # s_a^T y_new
        SY[slot, :k] = P[1, :, 0]  # s_new^T y_b
        YY[:k, slot] = YY[slot, :k] = P[1, :, 1]
        gamma = ys / float(P[1, slot, 1])
        self.gamma = gamma
        # the middle block in chronological order (oldest first), then back to ring order
        wrapped = k == m and self.start != 0
        if wrapped:
            order = (self.start + np.arange(k)) % m
            SYc, YYc = SY[order][:, order], YY[order][:, order]
        else:
            SYc, YYc = SY[:k, :k], YY[:k, :k]
        R = SYc * self._upper[:k, :k]
        Rinv, info = _dtrtri(R, lower=0)
        if info != 0:  # not expected (the diagonal s^T y is positive); start afresh
            self.reset()
            return None
        inner = gamma * YYc
        inner.flat[:: k + 1] += np.diagonal(SYc)
        mid = np.zeros((2 * k, 2 * k))
        mid[:k, :k] = Rinv.T @ inner @ Rinv
        mid[:k, k:] = -gamma * Rinv.T
        mid[k:, :k] = -gamma * Rinv
        if wrapped:
            inv = np.empty(k, dtype=np.int64)
            inv[order] = np.arange(k)
            both = np.concatenate([inv, inv + k])
            mid = mid[both][:, both]
        return mid

    def direction(self, g: Vector) -> Vector:
        """The quasi-Newton direction ``-H g`` (``-g`` without pairs)."""
        if not self.k:
            return -g
        if isinstance(g, np.ndarray):
            K = _kernels()
            if K is None:
                return self.two_loop(g)
            return K.two_loop(
                self.V[0], self.V[1], self.rho, self.start, self.k, self.gamma, g, self._alpha
            )
        Vk = self.V[:, : self.k]  # (2, k, n)
        t = self.mid @ (Vk @ g).reshape(-1)  # (2k,)
        Hg = (t.view(2, 1, self.k) @ Vk).sum(0).squeeze(0)
        return Hg.add_(g, alpha=self.gamma).neg_()

    def two_loop(self, g: np.ndarray) -> np.ndarray:
        """``-H g`` by the two-loop recursion in NumPy, on the pairs stored from arrays (what
        :func:`ergodic_dso.solvers._lbfgs_numba.two_loop` compiles; used without numba)."""
        S, Y, m = self.V[0], self.V[1], self.size
        order = [(self.start + j) % m for j in range(self.k)]  # oldest first
        alpha = {}
        q = g.copy()
        for i in reversed(order):
            alpha[i] = self.rho[i] * float(S[i] @ q)
            q -= alpha[i] * Y[i]
        q *= self.gamma
        for i in order:
            q += (alpha[i] - self.rho[i] * float(Y[i] @ q)) * S[i]
        return -q


class BlockBFGS:
    """Partitioned quasi-Newton model for step-separable problems (Griewank & Toint 1982;
    Nocedal & Wright, section 7.4): one dense BFGS inverse Hessian per time step.

    When the augmented Lagrangian is a sum of per-step terms, ``L(x) = sum_t L_t(x_t)`` with
    ``x_t`` the variables of step ``t`` (every agent's mean and factor at ``t``), its Hessian
    is block diagonal and the block parts ``s_t, y_t`` of a step and its gradient change are
    exact secant pairs of ``L_t``. Each block ``H_t (B, B)`` gets the BFGS update

    .. math:: H_t \\leftarrow (I - \\rho s y^T) H_t (I - \\rho y s^T) + \\rho s s^T,
              \\qquad \\rho = 1 / (y^T s),

    skipped where ``y^T s`` is not positive, and starts at ``(y^T s / y^T y) I`` at its first
    update. All blocks are updated at once (``(T, B, B)`` tensors); the direction is
    ``-H_t g_t`` per block. This keeps the full curvature of every step (``T B^2`` numbers)
    instead of the ``2 m n`` of L-BFGS, and converges in far fewer iterations.

    Parameters
    ----------
    index : Tensor (T, B)
        Flat positions of each block's variables.
    """

    def __init__(self, index: Tensor) -> None:
        self.index = index
        self.reset()

    def reset(self, steps: Tensor | None = None) -> None:
        """Forget every update (``H_t = I``), or only those of the blocks where ``steps
        (T,)`` (bool) is true."""
        if steps is not None and self.H is not None:
            mask = steps.cpu().numpy() if self._np else steps.to(self.index.device)
            if self._np:
                B = self.H.shape[-1]
                self.H[mask] = np.eye(B, dtype=self.H.dtype)
                self.started[mask] = False
            else:
                B = self.H.shape[-1]
                self.H[mask] = torch.eye(B, dtype=self.H.dtype, device=self.H.device)
                self.started[mask] = False
            if bool(mask.all()):
                self.reset()
            return
        self.H = None  # (T, B, B), a tensor or (on the CPU) a NumPy array
        self.started = None  # (T,) bool: block updated at least once
        self.k = 0
        self.gamma = 1.0
        self._np: bool | None = None  # NumPy arithmetic (CPU), decided at the first push

    def warm(self, H: Tensor) -> None:
        """Start from the inverse Hessians ``H (T, B, B)`` (a previous solve's, shifted by
        :func:`shift_curvature`) instead of the identity; ignored on a shape mismatch."""
        T, B = self.index.shape
        if tuple(H.shape) != (T, B, B) or not bool(torch.isfinite(H).all()):
            return
        self._np = self.index.device.type == "cpu"
        if self._np:
            self._index_np = self.index.cpu().numpy()
            self.H = H.detach().cpu().double().numpy().copy()
            self.started = np.ones(T, dtype=bool)
        else:
            self.H = H.detach().to(self.index.device).clone()
            self.started = torch.ones(T, dtype=torch.bool, device=self.index.device)
        self.k = 1

    def push(self, s: Tensor, y: Tensor, ys: float) -> None:
        """Update every block with its part of the pair ``(s, y)`` (``ys = s^T y``)."""
        if self._np is None:
            self._np = isinstance(s, np.ndarray) or s.device.type == "cpu"
            if self._np:
                self._index_np = self.index.cpu().numpy()
        if isinstance(s, np.ndarray):
            self._push_numpy(s, y, ys)
            return
        if self._np:
            self._push_numpy(s.numpy(), y.numpy(), ys)
            return
        idx = self.index
        S, Y = s[idx], y[idx]  # (T, B)
        T, B = S.shape
        self.gamma = ys / float(y.dot(y))
        if self.H is None:
            eye = torch.eye(B, dtype=s.dtype, device=s.device)
            self.H = eye.expand(T, B, B).clone()
            self.started = torch.zeros(T, dtype=torch.bool, device=s.device)
        sy = (S * Y).sum(-1)
        yy = (Y * Y).sum(-1)
        # curvature condition per block, with a margin on the angle between s_t and y_t (a
        # block that barely moved has a secant pair made of round-off)
        ok = sy > 1e-8 * torch.sqrt((S * S).sum(-1) * yy)
        # the first update of a block scales its identity by y^T s / y^T y
        scale = torch.where(ok & ~self.started, sy / torch.where(ok, yy, 1.0), 1.0)
        H = self.H * scale[:, None, None]
        rho = torch.where(ok, 1.0 / torch.where(ok, sy, 1.0), 0.0)
        Hy = (H @ Y.unsqueeze(-1)).squeeze(-1)  # (T, B)
        yHy = (Y * Hy).sum(-1)
        upd = (
            -(rho[:, None, None])
            * (S.unsqueeze(-1) * Hy.unsqueeze(-2) + Hy.unsqueeze(-1) * S.unsqueeze(-2))
            + (rho * rho * yHy + rho)[:, None, None] * (S.unsqueeze(-1) * S.unsqueeze(-2))
        )
        new = H + upd
        finite = torch.isfinite(new).flatten(1).all(-1)
        ok = ok & finite
        self.H = torch.where(ok[:, None, None], new, self.H)
        self.started = self.started | ok
        self.k += 1

    def _push_numpy(self, s: np.ndarray, y: np.ndarray, ys: float) -> None:
        """:meth:`push` on NumPy views of CPU tensors (the same update; a third of the
        per-call overhead of the torch version for these small arrays)."""
        idx = self._index_np
        S, Y = s[idx], y[idx]  # (T, B)
        T, B = S.shape
        self.gamma = ys / float(y @ y)
        if self.H is None:
            self.H = np.broadcast_to(np.eye(B, dtype=s.dtype), (T, B, B)).copy()
            self.started = np.zeros(T, dtype=bool)
        sy = np.einsum("tb,tb->t", S, Y)
        yy = np.einsum("tb,tb->t", Y, Y)
        ss = np.einsum("tb,tb->t", S, S)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            ok = sy > 1e-8 * np.sqrt(ss * yy)
            first = ok & ~self.started
            H = self.H if not first.any() else self.H * np.where(
                first, sy / np.where(ok, yy, 1.0), 1.0
            )[:, None, None]
            rho = np.where(ok, 1.0 / np.where(ok, sy, 1.0), 0.0)
            Hy = np.einsum("tab,tb->ta", H, Y)
            yHy = np.einsum("tb,tb->t", Y, Hy)
            SHy = S[:, :, None] * Hy[:, None, :]
            new = H - rho[:, None, None] * (SHy + SHy.transpose(0, 2, 1)) + (
                (rho * rho * yHy + rho)[:, None, None] * (S[:, :, None] * S[:, None, :])
            )
            ok &= np.isfinite(new).reshape(T, -1).all(-1)
        self.H = np.where(ok[:, None, None], new, self.H)
        self.started = self.started | ok
        self.k += 1

    def direction(self, g: Tensor) -> Tensor:
        """``-H_t g_t`` per block; blocks without an update yet take the scaled steepest
        descent ``-gamma g_t`` of L-BFGS (``gamma = s^T y / y^T y`` of the last full step)."""
        if not self.k:
            return -g
        if self._np:
            array = isinstance(g, np.ndarray)
            idx = self._index_np
            G = (g if array else g.numpy())[idx]
            D = np.einsum("tab,tb->ta", self.H, G)
            D = np.where(self.started[:, None], D, self.gamma * G)
            d = np.zeros(g.shape[0], dtype=D.dtype)
            d[idx] = -D
            return d if array else torch.from_numpy(d)
        G = g[self.index]
        D = (self.H @ G.unsqueeze(-1)).squeeze(-1)
        D = torch.where(self.started[:, None], D, self.gamma * G)
        d = torch.zeros_like(g)
        d[self.index] = -D
        return d


def cubic_min(x1, f1, g1, x2, f2, g2, bounds=None) -> float:
    """Minimiser of the cubic through ``(x1, f1, g1)`` and ``(x2, f2, g2)``, clipped to
    ``bounds`` (default the interval), as in :func:`torch.optim.lbfgs._cubic_interpolate`."""
    lo, hi = bounds if bounds is not None else (min(x1, x2), max(x1, x2))
    return cubic_min_between(x1, f1, g1, x2, f2, g2, lo, hi)


def cubic_min_between(x1, f1, g1, x2, f2, g2, lo, hi) -> float:
    """:func:`cubic_min` clipped to ``[lo, hi]``; plain arithmetic on floats, which
    :mod:`~ergodic_dso.solvers._al_numba` compiles as it is."""
    if not (math.isfinite(f1) and math.isfinite(g1) and math.isfinite(f2)
            and math.isfinite(g2)):  # a step too far: bisect
        return (lo + hi) / 2.0
    d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2)
    d2_square = d1 * d1 - g1 * g2
    if d2_square >= 0:
        d2 = math.sqrt(d2_square)
        if x1 <= x2:
            pos = x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2))
        else:
            pos = x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2))
        return min(max(pos, lo), hi)
    return (lo + hi) / 2.0


def strong_wolfe(
    fg, x, t, d, f, g, gtd, aux=None, c1=1e-4, c2=0.9, tolerance_change=1e-9, max_ls=25,
    capped=False,
):
    """Strong Wolfe line search along ``d`` from ``x`` (``f, g, gtd`` at ``x``): the
    bracketing and cubic zoom of :func:`torch.optim.lbfgs._strong_wolfe` (same steps, same
    decisions), on Python floats. ``fg(x) -> (f, g, aux)``; ``aux`` is the one at ``x``.
    It makes up to ``max_ls + 1`` evaluations, and more after non-finite values (the
    back-off steps are not counted, as torch's); with ``capped`` they are, so that
    ``max_ls + 1`` is a hard limit.

    Returns ``(f, g, aux, t, evaluations)`` at the accepted step ``t``.
    """
    d_norm = max_abs(d)
    f_new, g_new, aux_new = fg(x + t * d)
    evals = 1
    # a non-finite value (a step so long that a spread overflows): back off by 10 first
    while not math.isfinite(f_new) and evals < max_ls:
        t *= 0.1
        f_new, g_new, aux_new = fg(x + t * d)
        evals += 1
    gtd_new = _dot(g_new, d)
    t_prev, f_prev, g_prev, gtd_prev, aux_prev = 0.0, f, g, gtd, aux
    done = False
    ls_iter = evals - 1 if capped else 0
    bracket = bracket_f = bracket_g = bracket_gtd = bracket_aux = None
    while ls_iter < max_ls:
        if f_new > (f + c1 * t * gtd) or (ls_iter > 1 and f_new >= f_prev):
            bracket, bracket_f = [t_prev, t], [f_prev, f_new]
            bracket_g, bracket_gtd = [g_prev, g_new], [gtd_prev, gtd_new]
            bracket_aux = [aux_prev, aux_new]
            break
        if abs(gtd_new) <= -c2 * gtd:
            bracket, bracket_f, bracket_g, bracket_aux = [t], [f_new], [g_new], [aux_new]
            done = True
            break
        if gtd_new >= 0:
            bracket, bracket_f = [t_prev, t], [f_prev, f_new]
            bracket_g, bracket_gtd = [g_prev, g_new], [gtd_prev, gtd_new]
            bracket_aux = [aux_prev, aux_new]
            break
        min_step = t + 0.01 * (t - t_prev)
        max_step = t * 10
        tmp = t
        t = cubic_min(t_prev, f_prev, gtd_prev, t, f_new, gtd_new, bounds=(min_step, max_step))
        t_prev, f_prev, g_prev, gtd_prev, aux_prev = tmp, f_new, g_new, gtd_new, aux_new
        f_new, g_new, aux_new = fg(x + t * d)
        evals += 1
        gtd_new = _dot(g_new, d) if math.isfinite(f_new) else math.nan
        ls_iter += 1
    if ls_iter == max_ls:
        bracket, bracket_f, bracket_g = [0.0, t], [f, f_new], [g, g_new]
        bracket_aux = [aux, aux_new]
        bracket_gtd = [gtd, gtd_new]
    insuf_progress = False
    low, high = (0, 1) if bracket_f[0] <= bracket_f[-1] else (1, 0)
    while not done and ls_iter < max_ls:
        if abs(bracket[1] - bracket[0]) * d_norm < tolerance_change:
            break
        t = cubic_min(
            bracket[0], bracket_f[0], bracket_gtd[0], bracket[1], bracket_f[1], bracket_gtd[1]
        )
        eps = 0.1 * (max(bracket) - min(bracket))
        if min(max(bracket) - t, t - min(bracket)) < eps:
            if insuf_progress or t >= max(bracket) or t <= min(bracket):
                t = max(bracket) - eps if abs(t - max(bracket)) < abs(t - min(bracket)) else (
                    min(bracket) + eps
                )
                insuf_progress = False
            else:
                insuf_progress = True
        else:
            insuf_progress = False
        f_new, g_new, aux_new = fg(x + t * d)
        evals += 1
        gtd_new = _dot(g_new, d) if math.isfinite(f_new) else math.nan
        ls_iter += 1
        if not (f_new <= (f + c1 * t * gtd) and f_new < bracket_f[low]):
            bracket[high], bracket_f[high], bracket_g[high] = t, f_new, g_new
            bracket_gtd[high], bracket_aux[high] = gtd_new, aux_new
            low, high = (0, 1) if bracket_f[0] <= bracket_f[1] else (1, 0)
        else:
            if abs(gtd_new) <= -c2 * gtd:
                done = True
            elif gtd_new * (bracket[high] - bracket[low]) >= 0:
                bracket[high], bracket_f[high], bracket_g[high] = (
                    bracket[low],
                    bracket_f[low],
                    bracket_g[low],
                )
                bracket_gtd[high], bracket_aux[high] = bracket_gtd[low], bracket_aux[low]
            bracket[low], bracket_f[low], bracket_g[low] = t, f_new, g_new
            bracket_gtd[low], bracket_aux[low] = gtd_new, aux_new
    t = bracket[low]
    return bracket_f[low], bracket_g[low], bracket_aux[low], t, evals


@dataclass
class InnerResult:
    """Where :func:`lbfgs` stopped."""

    x: Vector  # (n,) the point reached
    f: float  # the function there
    g: Vector  # (n,) its gradient
    aux: object  # what the function returned with them (the problem state)
    iterations: int  # iterations made
    evaluations: int  # evaluations made, not counting the one at the start


def eval_budget(max_iter: int, max_eval: int | None) -> tuple[int, bool]:
    """:func:`lbfgs`'s evaluation limit and whether it is hard: ``1.25 max_iter`` (torch's
    ``max_eval``), or ``max_eval`` where that is smaller, hard (a budget: torch's rule lets
    the last line search make one evaluation past its limit, a budget may not)."""
    cap = max_iter * 5 // 4
    hard = max_eval is not None and max_eval <= cap
    return (cap if max_eval is None else min(cap, max_eval)), hard


def lbfgs(
    fg,
    x: Vector,
    f: float,
    g: Vector,
    aux,
    memory: LBFGSMemory,
    max_iter: int,
    tolerance_grad: float,
    tolerance_change: float,
    deadline: float = math.inf,
    restart: bool = True,
    max_eval: int | None = None,
) -> InnerResult:
    """Minimise from ``x`` (``f, g, aux = fg(x)`` given) by L-BFGS with the strong Wolfe
    line search, the iteration and stopping rules of :class:`torch.optim.LBFGS` (``lr = 1``,
    ``max_eval = 1.25 max_iter`` evaluations counting the one at ``x``), except that the
    curvature pairs live in ``memory``, which the caller may keep from an earlier call (an
    augmented Lagrangian subproblem with other multipliers): the first step is then a
    quasi-Newton step of length 1 instead of ``-g`` scaled to ``min(1, 1/|g|_1)``.

    With ``restart``, a quasi-Newton direction that is not a descent direction, or along
    which the line search finds no decrease, discards the model (the next step is steepest
    descent); without, the first stops the iteration and the second is taken.
    Stops early (after a completed iteration) once ``time.perf_counter()`` passes
    ``deadline``. ``max_eval`` (default ``1.25 max_iter``, counting the evaluation at
    ``x``): up to the default it is a hard budget; torch's own rule, kept without one,
    lets the last line search make one more. Returns the point reached, its ``f, g, aux``, the
    iterations and the evaluations made (not counting the one at ``x``).
    """
    max_eval, hard = eval_budget(max_iter, max_eval)
    evals = 1  # the evaluation at x, as torch counts it
    n_iter = 0
    if max_abs(g) <= tolerance_grad or max_eval <= 1:
        return InnerResult(x, f, g, aux, 0, 0)
    prev_g: Vector | None = None
    d = g
    t = 1.0
    while n_iter < max_iter:
        n_iter += 1
        if prev_g is not None:
            y = g - prev_g
            s = d * t
            ys = _dot(y, s)
            if ys > 1e-10:
                memory.push(s, y, ys)
        if memory.k:
            d = memory.direction(g)
            t = 1.0
        elif prev_g is None:
            d = -g
            t = min(1.0, 1.0 / _asum(g))
        else:  # no pair accepted yet: scaled steepest descent, as torch
            d = g * (-memory.gamma)
            t = 1.0
        prev_g, prev_f = g, f
        gtd = _dot(g, d)
        model = memory.k > 0
        if gtd > -tolerance_change:
            if model and restart:  # not a descent direction: forget the model
                memory.reset()
                prev_g = None
                continue
            break
        f_new, g_new, aux_new, t, ls_evals = strong_wolfe(
            fg, x, t, d, f, g, gtd, aux, max_ls=max_eval - evals - hard, capped=hard
        )
        evals += ls_evals
        if restart and model and not f_new < f and evals < max_eval:
            # no decrease along the quasi-Newton direction (a model kept from another
            # subproblem or another call can be that wrong): forget it, steepest descent
            memory.reset()
            prev_g = None
            continue
        if not math.isfinite(f_new):  # no finite point along d: stop where we are
            break
        f, g, aux = f_new, g_new, aux_new
        x = x + t * d
        if n_iter == max_iter or evals >= max_eval:
            break
        if max_abs(g) <= tolerance_grad:
            break
        if max_abs(d * t) <= tolerance_change:
            break
        if abs(f - prev_f) < tolerance_change:
            break
        if time.perf_counter() > deadline:
            break
    return InnerResult(x, f, g, aux, n_iter, evals - 1)

