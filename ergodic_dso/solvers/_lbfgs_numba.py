"""numba kernel of the L-BFGS direction on NumPy vectors
(:class:`~ergodic_dso.solvers.quasi_newton.LBFGSMemory` in its array mode).

The two-loop recursion (Nocedal & Wright, algorithm 7.4) over the ``k`` stored pairs of a
ring buffer, as one compiled loop: at the sizes of the closed loop (``n`` a few hundred,
``k <= 20``) it takes microseconds, where the same recursion in NumPy calls makes ``4k``
small array operations.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["two_loop"]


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
