"""numba kernels of the quasi-Newton iteration on NumPy vectors
(:class:`~ergodic_dso.solvers.quasi_newton.LBFGSMemory` in its array mode, and the inner
products of :func:`~ergodic_dso.solvers.quasi_newton.lbfgs` and of the array path's
augmented Lagrangian).

* :func:`two_loop`: the two-loop recursion (Nocedal & Wright, algorithm 7.4) over the ``k``
  stored pairs of a ring buffer, as one compiled loop: at the sizes of the closed loop (``n``
  a few hundred, ``k <= 20``) it takes microseconds, where the same recursion in NumPy calls
  makes ``4k`` small array operations.
* :func:`dot` and :func:`asum`: ``a^T b`` and ``sum_i |a_i|`` summed in index order, one
  addition after another. NumPy's ``a @ b`` calls the BLAS ``ddot`` that OpenBLAS picks for
  the CPU at run time (four or eight partial sums in SIMD registers, in an order that differs
  between AVX2, AVX-512 and older cores), so on another CPU the line search's slopes, and
  with them the closed loop's plans, came out different in their last bits (measured:
  ``OPENBLAS_CORETYPE=Prescott`` moved ``ptp``'s peak acceleration in the case study from
  6.67 to 5.82 m/s²). These loops round the same on every CPU: numba compiles them without
  fast-math flags, so LLVM may neither reassociate the sum nor fuse a product into it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["asum", "dot", "two_loop"]


@njit(cache=True)
def dot(a: np.ndarray, b: np.ndarray) -> float:
    """``sum_i a_i b_i`` of two float64 vectors ``(n,)``, in index order."""
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@njit(cache=True)
def asum(a: np.ndarray) -> float:
    """``sum_i |a_i|`` of a float64 vector ``(n,)``, in index order."""
    s = 0.0
    for i in range(a.shape[0]):
        s += abs(a[i])
    return s


@njit(cache=True)
def two_loop(
    S: np.ndarray,
    Y: np.ndarray,
    rho: np.ndarray,
    start: int,
    k: int,
    gamma: float,
    g: np.ndarray,
    alpha: np.ndarray,
) -> np.ndarray:
    """``-H g`` for the L-BFGS inverse Hessian of the pairs ``S[i], Y[i] (m, n)`` with
    ``rho[i] = 1 / s_i^T y_i``, the oldest in slot ``start`` and ``k`` of them in ring order,
    and ``H_0 = gamma I``; ``alpha (m,)`` is scratch."""
    m, n = S.shape
    q = g.copy()
    for j in range(k - 1, -1, -1):  # newest first
        i = (start + j) % m
        a = 0.0
        for c in range(n):
            a += S[i, c] * q[c]
        a *= rho[i]
        alpha[i] = a
        for c in range(n):
            q[c] -= a * Y[i, c]
    for c in range(n):
        q[c] *= gamma
    for j in range(k):  # oldest first
        i = (start + j) % m
        b = 0.0
        for c in range(n):
            b += Y[i, c] * q[c]
        b = alpha[i] - rho[i] * b
        for c in range(n):
            q[c] += b * S[i, c]
    for c in range(n):
        q[c] = -q[c]
    return q
