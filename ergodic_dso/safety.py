"""Safety as inner products of distributions.

* Pairwise safety with a Dirac delta collision function (paper, Remark 1):

  .. math:: E[S] = \\langle P_i^t, P_j^t \\rangle = \\int p_i(x) p_j(x) dx

  in closed form for every pair of representations, since all are Gaussian mixtures:
  ``sum_{k,l} w_k v_l N(m_k - n_l; 0, C_k + D_l)``. An optional Gaussian collision kernel of
  width ``rho`` adds ``rho^2 I`` to each covariance sum.
* Collision probability: ``V_d(rho) <P_i, P_j>`` (``pi rho^2 <P_i, P_j>`` in 2-D) approximates
  the probability that the agents' centres are closer than ``rho`` (the sum of the radii).
* Wall safety ``P^t(W)``: the mass of a preference inside a union of axis-aligned boxes.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import torch
from torch import Tensor

from ergodic_dso._validation import as_float_tensor, check_finite, check_same_space, check_shape
from ergodic_dso.preferences import Components, Preference, log_cross_kernel

__all__ = [
    "Walls",
    "ball_volume",
    "log_overlap",
    "overlap",
    "overlap_to_probability",
    "probability_to_overlap",
    "wall_mass",
]


def log_overlap(p: Preference, q: Preference, collision_width: float | None = None) -> Tensor:
    """``log <P^t, Q^t>`` per step, ``(T,)``, computed with ``logsumexp`` (see :func:`overlap`)."""
    check_same_space("p", p, "q", q)
    a, b = p.components(), q.components()
    extra = 0.0
    if collision_width is not None:
        if not collision_width > 0:
            raise ValueError(f"collision_width must be positive, got {collision_width}")
        extra = collision_width**2
    lk = log_cross_kernel(a, b, extra)
    return torch.logsumexp(
        (a.log_weights[:, :, None] + b.log_weights[:, None, :] + lk).flatten(1), -1
    )


def overlap(p: Preference, q: Preference, collision_width: float | None = None) -> Tensor:
    """Inner product of two preferences' densities per step, ``(T,)``, in density units.

    .. math:: \\langle P^t, Q^t \\rangle = \\sum_{k,l} w_k^t v_l^t
              N(m_k^t - n_l^t; 0, C_k^t + D_l^t + \\rho^2 I)

    Gaussian and Gaussian: ``N(mu_p - mu_q; 0, Sigma_p + Sigma_q)``; particles and particles:
    ``sum_{n,m} w_n v_m N(x_n - y_m; 0, (h_p^2 + h_q^2) I)``; Gaussian and particles:
    ``sum_m v_m N(mu - y_m; 0, Sigma + h^2 I)``; mixtures likewise.

    Parameters
    ----------
    p, q : Preference
        Same ``T``, ``d`` and dtype.
    collision_width : float, optional
        Width ``rho`` of a Gaussian collision kernel ``N(x_p - x_q; 0, rho^2 I)``; ``None``
        is the Dirac delta of the paper.

    Returns
    -------
    Tensor (T,)
    """
    return log_overlap(p, q, collision_width).exp()


def ball_volume(radius: float, d: int) -> float:
    """Volume of the ``d``-ball, ``pi^{d/2} r^d / Gamma(d/2 + 1)``.

    ``2 r`` in 1-D, ``pi r^2`` in 2-D.
    """
    if not radius > 0:
        raise ValueError(f"radius must be positive, got {radius}")
    return math.pi ** (d / 2) * radius**d / math.gamma(d / 2 + 1)


def overlap_to_probability(overlap_value: Tensor | float, radius: float, d: int = 2):
    """Collision probability ``V_d(rho) <P, Q>`` from an overlap in density units."""
    return overlap_value * ball_volume(radius, d)


def probability_to_overlap(probability: Tensor | float, radius: float, d: int = 2):
    """Overlap bound in density units for a collision probability ``p``: ``p / V_d(rho)``."""
    if isinstance(probability, (int, float)) and not 0 < probability < 1:
        raise ValueError(f"probability must lie in (0, 1), got {probability}")
    return probability / ball_volume(radius, d)


class Walls:
    """A union of axis-aligned boxes, stored as disjoint boxes.

    Parameters
    ----------
    boxes : Tensor (R, 2, d)
        ``boxes[r, 0]`` is the lower corner, ``boxes[r, 1]`` the upper one; boxes may
        overlap (the union is split into disjoint cells on the grid of their coordinates, so
        no mass is counted twice).
    """

    def __init__(self, boxes: Tensor) -> None:
        b = as_float_tensor("boxes", boxes)
        if b.dim() == 2 and b.shape[0] == 2:
            b = b.unsqueeze(0)
        check_shape("boxes", b, (None, 2, None), "(R, 2, d)")
        check_finite("boxes", b)
        if bool((b[:, 1] <= b[:, 0]).any()):
            raise ValueError("boxes must have upper corners strictly above lower corners")
        self.boxes = b
        self.cells = self._disjoint_cells(b)

    @staticmethod
    def _disjoint_cells(b: Tensor) -> Tensor:
        R, _, d = b.shape
        if R <= 1:
            return b.clone()
        bn = b.detach().cpu().double().numpy()
        grids = [np.unique(bn[:, :, k]) for k in range(d)]
        cells = []
        for idx in itertools.product(*[range(len(g) - 1) for g in grids]):
            lo = np.array([grids[k][i] for k, i in enumerate(idx)])
            hi = np.array([grids[k][i + 1] for k, i in enumerate(idx)])
            c = 0.5 * (lo + hi)
            if np.any(np.all((bn[:, 0] <= c) & (c <= bn[:, 1]), axis=1)):
                cells.append(np.stack([lo, hi]))
        cells = _merge_cells(cells)
        return torch.as_tensor(np.stack(cells), dtype=b.dtype, device=b.device)

    @property
    def d(self) -> int:
        return self.boxes.shape[-1]

    def to(self, dtype=None, device=None) -> Walls:
        w = Walls.__new__(Walls)
        w.boxes = self.boxes.to(dtype=dtype, device=device)
        w.cells = self.cells.to(dtype=dtype, device=device)
        return w

    def near(self, points: Tensor, margin: float) -> Walls | None:
        """The cells within ``margin`` (Euclidean) of any of ``points (M, d)``; ``None`` if
        no cell is that close. Far cells carry no mass for preferences near the points."""
        pts = torch.as_tensor(points, dtype=self.cells.dtype, device=self.cells.device)
        pts = pts.reshape(-1, self.d)
        gap = (torch.clamp(self.cells[None, :, 0] - pts[:, None], min=0)
               + torch.clamp(pts[:, None] - self.cells[None, :, 1], min=0))
        keep = (gap.norm(dim=-1) <= margin).any(0)
        if not bool(keep.any()):
            return None
        w = Walls.__new__(Walls)
        w.boxes = self.cells[keep]
        w.cells = self.cells[keep]
        return w

    def contains(self, x: Tensor) -> Tensor:
        """Whether points ``x (..., d)`` lie in the union, ``(...)`` bool."""
        x = x.unsqueeze(-2)
        return ((x >= self.boxes[:, 0]) & (x <= self.boxes[:, 1])).all(-1).any(-1)


def _merge_cells(cells: list[np.ndarray]) -> list[np.ndarray]:
    """Greedily merge disjoint boxes that share a whole face (fewer cells, same union)."""
    cells = [c.copy() for c in cells]
    merged = True
    while merged:
        merged = False
        for a in range(len(cells)):
            for b in range(a + 1, len(cells)):
                ca, cb = cells[a], cells[b]
                same = np.isclose(ca, cb).all(0)  # axes on which both extents agree
                if same.sum() != ca.shape[1] - 1:
                    continue
                k = int(np.flatnonzero(~same)[0])
                if np.isclose(ca[1, k], cb[0, k]) or np.isclose(cb[1, k], ca[0, k]):
                    lo = min(ca[0, k], cb[0, k])
                    hi = max(ca[1, k], cb[1, k])
                    ca[0, k], ca[1, k] = lo, hi
                    del cells[b]
                    merged = True
                    break
            if merged:
                break
    return cells


def _ndtr_diff(a: Tensor, b: Tensor) -> Tensor:
    """``Phi(b) - Phi(a)`` for ``a <= b`` computed on the side that avoids cancellation."""
    flip = a > 0
    lo = torch.where(flip, -b, a)
    hi = torch.where(flip, -a, b)
    return torch.special.ndtr(hi) - torch.special.ndtr(lo)


def _box_mass_iso(means: Tensor, std: Tensor, cells: Tensor) -> Tensor:
    """Mass of ``N(means, std^2 I)`` (``means (..., K, d)``, ``std (..., K')``) in each cell,
    summed over cells: ``sum_r prod_k [Phi((hi - m)/s) - Phi((lo - m)/s)]``, ``(..., K)``."""
    s = std.unsqueeze(-1).unsqueeze(-1)  # (..., K', 1, 1)
    m = means.unsqueeze(-2)  # (..., K, 1, d)
    a = (cells[:, 0] - m) / s
    b = (cells[:, 1] - m) / s
    return _ndtr_diff(a, b).prod(-1).sum(-1)


@functools.lru_cache(maxsize=32)
def _legendre(n: int, dtype, device) -> tuple[Tensor, Tensor]:
    """Gauss-Legendre nodes and weights on ``[0, 1]`` (cached)."""
    x, w = np.polynomial.legendre.leggauss(n)
    return (
        torch.as_tensor((x + 1) / 2, dtype=dtype, device=device),
        torch.as_tensor(w / 2, dtype=dtype, device=device),
    )


def _box_mass_full(means: Tensor, chol: Tensor, cells: Tensor, nodes: int = 24) -> Tensor:
    """Mass of ``N(m, L L^T)`` in a union of disjoint boxes by Genz's sequential conditioning.

    ``x = m + L z``: with ``z_1..z_{k-1}`` fixed, ``x_k`` in ``[lo_k, hi_k]`` bounds ``z_k`` to
    ``[a_k, b_k]``; the mass is ``E[prod_k (Phi(b_k) - Phi(a_k))]`` over ``z_k =
    Phi^{-1}(Phi(a_k) + u_k (Phi(b_k) - Phi(a_k)))``, ``u`` uniform on ``[0,1]^{d-1}``. The
    expectation is a tensor Gauss-Legendre rule with ``nodes`` points per axis for ``d <= 3``
    (exact in 1-D and smooth, hence very accurate, beyond), and a fixed scrambled Sobol set of
    4096 points for ``d > 3``. Differentiable in ``m`` and ``L``.

    ``means (B, d)``, ``chol (B, d, d)``, ``cells (R, 2, d)``; returns ``(B,)``.
    """
    B, d = means.shape
    dtype, device = means.dtype, means.device
    if d == 1:
        u = torch.zeros(1, 0, dtype=dtype, device=device)
        qw = torch.ones(1, dtype=dtype, device=device)
    elif d <= 3:
        x1, w1 = _legendre(nodes, dtype, device)
        grids = torch.meshgrid(*([x1] * (d - 1)), indexing="ij")
        u = torch.stack([g.reshape(-1) for g in grids], -1)
        wg = torch.meshgrid(*([w1] * (d - 1)), indexing="ij")
        qw = torch.stack([g.reshape(-1) for g in wg], -1).prod(-1)
    else:
        sob = torch.quasirandom.SobolEngine(d - 1, scramble=True, seed=0)
        u = sob.draw(4096).to(dtype=dtype, device=device)
        qw = torch.full((4096,), 1 / 4096, dtype=dtype, device=device)
    eps = torch.finfo(dtype).eps
    diag = torch.diagonal(chol, dim1=-2, dim2=-1)  # (B, d)
    # Every cell at once: (R, B, Q) arrays; cells (R, 2, d) broadcast against the means.
    lo = (cells[:, 0, None, :] - means[None]).unsqueeze(2)  # (R, B, 1, d)
    hi = (cells[:, 1, None, :] - means[None]).unsqueeze(2)
    prob = None
    zs: list[Tensor] = []
    for k in range(d):
        shift = sum(chol[None, :, None, k, j] * zs[j] for j in range(k)) if k else 0.0
        a = (lo[..., k] - shift) / diag[None, :, None, k]
        b = (hi[..., k] - shift) / diag[None, :, None, k]
        mass = _ndtr_diff(a, b)
        prob = mass if prob is None else prob * mass
        if k < d - 1:
            p = (torch.special.ndtr(a) + u[None, None, :, k] * mass).clamp(eps, 1 - eps)
            zs.append(torch.special.ndtri(p))
    return (prob * qw).sum(-1).sum(0)


def wall_mass(p: Preference, walls: Walls | Tensor, nodes: int = 24) -> Tensor:
    """Mass of each step's distribution inside the walls, ``P^t(W)``, ``(T,)``.

    .. math:: P^t(W) = \\sum_k w_k \\int_W N(x; m_k, C_k) dx

    Exact (products of normal CDFs) for isotropic components (particles' kernels) and
    diagonal covariances; for full covariances Genz's conditioning with Gauss-Legendre
    quadrature (see :func:`_box_mass_full`), accurate to about ``1e-6`` with the defaults in
    2-D. Differentiable.

    Parameters
    ----------
    p : Preference
    walls : Walls or Tensor (R, 2, d)
    nodes : int, quadrature points per axis for full covariances
    """
    if not isinstance(walls, Walls):
        walls = Walls(walls)
    if walls.d != p.d:
        raise ValueError(f"walls must live in d = {p.d} dimensions, got d = {walls.d}")
    cells = walls.cells.to(dtype=p.dtype, device=p.device)
    c: Components = p.components()
    w = c.log_weights.exp()
    if c.kind == "iso":
        return (w * _box_mass_iso(c.means, c.cov.sqrt(), cells)).sum(-1)
    T, K, d = c.means.shape
    cov = c.cov.expand(T, K, d, d)
    offdiag = cov - torch.diag_embed(torch.diagonal(cov, dim1=-2, dim2=-1))
    # The product-of-CDFs shortcut for diagonal covariances has no derivative in the
    # off-diagonal entries (which is not zero), so it is taken only when no gradient is needed.
    needs_grad = d > 1 and torch.is_grad_enabled() and cov.requires_grad
    if not needs_grad and not bool(offdiag.abs().gt(0).any()):
        std = torch.diagonal(cov, dim1=-2, dim2=-1).sqrt()  # (T, K, d)
        m = c.means.unsqueeze(-2)
        a = (cells[:, 0] - m) / std.unsqueeze(-2)
        b = (cells[:, 1] - m) / std.unsqueeze(-2)
        return (w * _ndtr_diff(a, b).prod(-1).sum(-1)).sum(-1)
    chol = torch.linalg.cholesky(cov).reshape(T * K, d, d)
    mass = _box_mass_full(c.means.reshape(T * K, d), chol, cells, nodes).reshape(T, K)
    return (w * mass).sum(-1)
