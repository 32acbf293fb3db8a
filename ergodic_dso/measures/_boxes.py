"""Masses of Gaussians in axis-aligned boxes from products of normal CDFs, and the rules
shared by the cubatures of correlated Gaussians.

* :func:`ndtr_diff`: ``Phi(b) - Phi(a)`` without cancellation; :func:`ndtr_diff_ops` in an
  array namespace of :mod:`~ergodic_dso.measures._ops`.
* :func:`box_mass_iso`, :func:`box_mass_diag` (and :func:`box_mass_diag_vjp`, its value and
  vector-Jacobian product): exact masses ``sum_r prod_k [Phi((hi - m)/s) - Phi((lo - m)/s)]``.
* :func:`legendre`, :func:`genz_rule`: the quadrature rules on ``[0, 1]^k`` of Genz's
  conditioning; :func:`active_cells`, :func:`skip_threshold`: which (point, cell) pairs it
  computes.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import Tensor

from ergodic_dso.measures._ops import TorchOps

__all__ = [
    "NEGLIGIBLE",
    "active_cells",
    "box_mass_diag",
    "box_mass_diag_vjp",
    "box_mass_iso",
    "genz_rule",
    "legendre",
    "ndtr_diff",
    "ndtr_diff_ops",
    "skip_threshold",
]


def ndtr_diff_ops(ops, a, b):
    """:func:`ndtr_diff` in the namespace ``ops`` (no gradient bookkeeping)."""
    s = ops.flip_sign(a)
    return s * (ops.ndtr(s * b) - ops.ndtr(s * a))


def ndtr_diff(a: Tensor, b: Tensor) -> Tensor:
    """``Phi(b) - Phi(a)`` for ``a <= b`` computed on the side that avoids cancellation.

    With ``s = -1`` where ``a > 0`` and ``s = 1`` elsewhere (a constant, no gradient),
    ``Phi(b) - Phi(a) = s (Phi(s b) - Phi(s a))``: both CDFs are evaluated at points on the
    left of the origin (where they are small and accurate), and the whole thing is smooth in
    ``a, b``, so its derivative is a few multiplications instead of the masks of a ``where``.
    """
    with torch.no_grad():
        s = torch.where(a > 0, -1.0, 1.0).to(a.dtype)
    return s * (torch.special.ndtr(s * b) - torch.special.ndtr(s * a))


def box_mass_iso(means: Tensor, std: Tensor, cells: Tensor) -> Tensor:
    """Mass of ``N(means, std^2 I)`` (``means (..., K, d)``, ``std (..., K')``) in each cell,
    summed over cells: ``sum_r prod_k [Phi((hi - m)/s) - Phi((lo - m)/s)]``, ``(..., K)``."""
    s = std.unsqueeze(-1).unsqueeze(-1)  # (..., K', 1, 1)
    m = means.unsqueeze(-2)  # (..., K, 1, d)
    a = (cells[:, 0] - m) / s
    b = (cells[:, 1] - m) / s
    return ndtr_diff(a, b).prod(-1).sum(-1)


def box_mass_diag(means: Tensor, std: Tensor, cells: Tensor) -> Tensor:
    """Mass of ``N(m, diag(std^2))`` in a union of disjoint cells, exactly.

    ``sum_r prod_k [Phi((hi_rk - m_k) / s_k) - Phi((lo_rk - m_k) / s_k)]``; ``means (..., d)``,
    ``std (..., d)`` (broadcastable), ``cells (R, 2, d)``; returns ``(...)``.
    """
    m = means.unsqueeze(-2)  # (..., 1, d)
    s = std.unsqueeze(-2)
    a = (cells[:, 0] - m) / s
    b = (cells[:, 1] - m) / s
    return ndtr_diff(a, b).prod(-1).sum(-1)


def box_mass_diag_vjp(means, std, cells, ops=TorchOps):
    """:func:`box_mass_diag` and its vector-Jacobian product in the means (no autograd).

    With ``P_rk = Phi(b_rk) - Phi(a_rk)``, ``a = (lo - m) / s``, ``b = (hi - m) / s``:
    ``d / d m_k sum_r prod_j P_rj = -sum_r prod_{j != k} P_rj (phi(b_rk) - phi(a_rk)) / s_k``.
    Returns the value ``(...)`` and ``vjp(grad (...)) -> (..., d)``.
    """
    m = means[..., None, :]  # (..., 1, d)
    s = std[..., None, :]
    a = (cells[:, 0] - m) / s
    b = (cells[:, 1] - m) / s
    P = ndtr_diff_ops(ops, a, b)  # (..., R, d)
    d = P.shape[-1]
    value = P[..., 0] if d == 1 else P.prod(-1)
    value = value.sum(-1)

    def vjp(grad):
        c = 1.0 / math.sqrt(2.0 * math.pi)
        dP = -(c * ops.exp(-0.5 * b * b) - c * ops.exp(-0.5 * a * a)) / s  # d P / d m
        if d == 1:
            return grad[..., None] * dP.sum(-2)
        others = []
        for k in range(d):
            o = None
            for j in range(d):
                if j != k:
                    o = P[..., j] if o is None else o * P[..., j]
            others.append(o)
        return grad[..., None] * (ops.stack(others, -1) * dP).sum(-2)

    return value, vjp


#: the largest ``|rho|`` at which the corner CDFs of a 2-D box mass
#: (:func:`~ergodic_dso.measures._gauss2.bvn2_forward`) integrate over the correlation from
#: zero; above it, from ``|rho| = 1`` (the tail integral)
RHO_LIMIT = 0.925


def corner_rules() -> tuple[np.ndarray, np.ndarray]:
    """The Gauss-Legendre rules on ``[-1, 1]`` of the corner CDFs: row ``k`` the ``(6, 12,
    20)[k]``-point rule for ``|rho|`` below ``(0.3, 0.75, RHO_LIMIT)[k]`` (Genz 2004's
    choice), zero-padded to 20 nodes (a padded node has weight 0); nodes and weights ``(3,
    20)`` float64."""
    x = np.zeros((3, 20))
    w = np.zeros((3, 20))
    for k, n in enumerate((6, 12, 20)):
        x[k, :n], w[k, :n] = np.polynomial.legendre.leggauss(n)
    return x, w


#: correlations are clipped to ``[-RHO_MAX, RHO_MAX]`` in the corner CDFs (a factor with
#: ``l2`` below ``1e-8 |l1|`` rounds ``rho`` to exactly 1, where ``1 / sqrt(1 - rho^2)`` is
#: infinite); the mass moves by less than ``1e-6 sqrt(1 - RHO_MAX)``
RHO_MAX = 1.0 - 1e-12

#: The compiled wall masses leave out terms bounded by ``exp(-NEGLIGIBLE)`` (5.7e-19;
#: :mod:`~ergodic_dso.measures._bvn2_numba`, "Negligible terms").
NEGLIGIBLE = 42.0

#: at most this many panels of ``log t`` in the integral of a correlation ``|rho| >=
#: RHO_LIMIT`` (:mod:`~ergodic_dso.measures._bvn2_numba`), each a :func:`tail_rule`
MAX_PANELS = 50


def tail_rule() -> tuple[np.ndarray, np.ndarray]:
    """The 12-point Gauss-Legendre rule on ``[-1, 1]`` of each panel of that integral:
    nodes and weights ``(12,)`` float64."""
    return np.polynomial.legendre.leggauss(12)


def corner_rule_index(rho):
    """The row of :func:`corner_rules` for each correlation: 0, 1 or 2 (an integer array or
    tensor like ``rho``)."""
    a = abs(rho)
    return (a >= 0.3) * 1 + (a >= 0.75) * 1


@functools.lru_cache(maxsize=32)
def legendre(n: int, dtype, device) -> tuple[Tensor, Tensor]:
    """Gauss-Legendre nodes and weights on ``[0, 1]`` (cached)."""
    x, w = np.polynomial.legendre.leggauss(n)
    return (
        torch.as_tensor((x + 1) / 2, dtype=dtype, device=device),
        torch.as_tensor(w / 2, dtype=dtype, device=device),
    )


@functools.lru_cache(maxsize=32)
def genz_rule(d: int, nodes: int, dtype, device) -> tuple[Tensor, Tensor]:
    """The points ``u (Q, d - 1)`` on ``[0, 1]^{d-1}`` and weights ``(Q,)`` of the Genz
    expectation (cached): a tensor Gauss-Legendre rule with ``nodes`` points per axis for
    ``d <= 3``, a fixed scrambled Sobol set of 4096 points beyond."""
    if d == 1:
        return (
            torch.zeros(1, 0, dtype=dtype, device=device),
            torch.ones(1, dtype=dtype, device=device),
        )
    if d <= 3:
        x1, w1 = legendre(nodes, dtype, device)
        grids = torch.meshgrid(*([x1] * (d - 1)), indexing="ij")
        u = torch.stack([g.reshape(-1) for g in grids], -1)
        wg = torch.meshgrid(*([w1] * (d - 1)), indexing="ij")
        return u, torch.stack([g.reshape(-1) for g in wg], -1).prod(-1)
    sob = torch.quasirandom.SobolEngine(d - 1, scramble=True, seed=0)
    u = sob.draw(4096).to(dtype=dtype, device=device)
    return u, torch.full((4096,), 1 / 4096, dtype=dtype, device=device)


def skip_threshold(dtype) -> float:
    """Cell masses whose upper bound lies below ``eps^2`` are left out of the cubature: a
    constraint ``P(W) / p_wall - 1`` changes by less than its own round-off. ``dtype`` a
    torch or NumPy dtype."""
    eps = torch.finfo(dtype).eps if isinstance(dtype, torch.dtype) else np.finfo(dtype).eps
    return float(eps) ** 2


def active_cells(means: Tensor, std: Tensor, cells: Tensor, ops=TorchOps) -> Tensor:
    """Flat indices ``b * R + r`` of the (point, cell) pairs that can carry mass.

    The mass of ``N(m_b, S_b)`` in cell ``r`` is at most its smallest marginal mass,
    ``min_k [Phi((hi_rk - m_bk) / s_bk) - Phi((lo_rk - m_bk) / s_bk)]`` with ``s_bk^2 =
    S_b[k, k]``; pairs where that bound is below :func:`skip_threshold` are left out.
    ``means, std (B, d)``, ``cells (R, 2, d)``; returns a long tensor ``(E,)`` (an integer
    array with :class:`~ergodic_dso.measures._ops.NumpyOps`).
    """
    with torch.no_grad():
        m, s = means[:, None], std[:, None]  # (B, 1, d)
        marg = ndtr_diff_ops(ops, (cells[:, 0] - m) / s, (cells[:, 1] - m) / s)  # (B, R, d)
        bound = ops.amin_last(marg)
        return ops.flatnonzero(bound > skip_threshold(means.dtype))
