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
from scipy.special import ndtr as _sp_ndtr
from scipy.special import ndtri as _sp_ndtri
from torch import Tensor

from ergodic_dso._validation import as_float_tensor, check_finite, check_same_space, check_shape
from ergodic_dso.distributions.preferences import Components, Preference, log_cross_kernel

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
        bn = np.ascontiguousarray(b.detach().cpu().double().numpy())
        # The split is pure geometry and a closed loop rebuilds the same walls at every
        # planning call: it is computed once per set of boxes (the merge is cubic in the
        # number of cells).
        cells = _disjoint_cells_cached(bn.tobytes(), bn.shape)
        return torch.tensor(cells, dtype=b.dtype, device=b.device)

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


@functools.lru_cache(maxsize=64)
def _disjoint_cells_cached(data: bytes, shape: tuple[int, ...]) -> np.ndarray:
    """Disjoint cells ``(R', 2, d)`` covering the union of float64 boxes ``(R, 2, d)`` given
    as bytes (cached; the returned array is read-only)."""
    bn = np.frombuffer(data, dtype=np.float64).reshape(shape)
    d = shape[-1]
    grids = [np.unique(bn[:, :, k]) for k in range(d)]
    cells = []
    for idx in itertools.product(*[range(len(g) - 1) for g in grids]):
        lo = np.array([grids[k][i] for k, i in enumerate(idx)])
        hi = np.array([grids[k][i + 1] for k, i in enumerate(idx)])
        c = 0.5 * (lo + hi)
        if np.any(np.all((bn[:, 0] <= c) & (c <= bn[:, 1]), axis=1)):
            cells.append(np.stack([lo, hi]))
    out = np.stack(_merge_cells(cells))
    out.setflags(write=False)
    return out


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


class _TorchOps:
    """The array operations of the written-out kernels, for torch tensors (any device).

    The kernels (:func:`_genz2_forward`, ``problem._core2_forward``, ...) are written once
    against this small namespace; :class:`_NumpyOps` runs the same code on NumPy arrays,
    whose per-call overhead on the CPU is about a third of torch's, for the planning
    problems' tiny tensors.
    """

    exp = staticmethod(torch.exp)
    log = staticmethod(torch.log)
    sqrt = staticmethod(torch.sqrt)
    ndtr = staticmethod(torch.special.ndtr)
    ndtri = staticmethod(torch.special.ndtri)

    @staticmethod
    def stack(arrays, axis: int = 0):
        return torch.stack(arrays, axis)

    @staticmethod
    def zeros(shape, like):
        return torch.zeros(shape, dtype=like.dtype, device=like.device)

    @staticmethod
    def clip(x, lo: float, hi: float):
        return x.clamp(lo, hi)

    @staticmethod
    def where(cond, a, b):
        return torch.where(cond, a, b)

    @staticmethod
    def flip_sign(a):
        """``-1`` where ``a > 0``, ``1`` elsewhere, in ``a``'s dtype."""
        return torch.where(a > 0, -1.0, 1.0).to(a.dtype)

    @staticmethod
    def index_add(target, index, values):
        """``target`` plus ``values`` added at the rows ``index`` (repeats accumulate)."""
        return target.index_add(0, index, values)

    @staticmethod
    def flatnonzero(mask):
        return torch.nonzero(mask.reshape(-1)).squeeze(-1)

    @staticmethod
    def amin_last(x):
        return x.amin(-1)

    @staticmethod
    def eps(x) -> float:
        return torch.finfo(x.dtype).eps


class _NumpyOps:
    """:class:`_TorchOps` for NumPy arrays (the CPU fast path)."""

    exp = staticmethod(np.exp)
    log = staticmethod(np.log)
    sqrt = staticmethod(np.sqrt)
    ndtr = staticmethod(_sp_ndtr)
    ndtri = staticmethod(_sp_ndtri)

    @staticmethod
    def stack(arrays, axis: int = 0):
        """``np.stack`` for same-shaped arrays along the first or the last axis (filling a
        preallocated array: half the overhead of ``np.stack`` for a few small arrays)."""
        first = arrays[0]
        if axis == 0:
            out = np.empty((len(arrays), *first.shape), dtype=first.dtype)
            for i, a in enumerate(arrays):
                out[i] = a
            return out
        if axis != -1:
            return np.stack(arrays, axis)
        out = np.empty((*first.shape, len(arrays)), dtype=first.dtype)
        for i, a in enumerate(arrays):
            out[..., i] = a
        return out

    @staticmethod
    def zeros(shape, like):
        return np.zeros(shape, dtype=like.dtype)

    @staticmethod
    def clip(x, lo: float, hi: float):
        return np.clip(x, lo, hi)

    @staticmethod
    def where(cond, a, b):
        return np.where(cond, a, b)

    @staticmethod
    def flip_sign(a):
        return np.where(a > 0, -1.0, 1.0).astype(a.dtype)

    @staticmethod
    def index_add(target, index, values):
        out = target.copy()
        np.add.at(out, index, values)
        return out

    @staticmethod
    def flatnonzero(mask):
        return np.flatnonzero(mask)

    @staticmethod
    def amin_last(x):
        return x.min(-1)

    @staticmethod
    def eps(x) -> float:
        return float(np.finfo(x.dtype).eps)


def _ndtr_diff_ops(ops, a, b):
    """:func:`_ndtr_diff` in the namespace ``ops`` (no gradient bookkeeping)."""
    s = ops.flip_sign(a)
    return s * (ops.ndtr(s * b) - ops.ndtr(s * a))


def _ndtr_diff(a: Tensor, b: Tensor) -> Tensor:
    """``Phi(b) - Phi(a)`` for ``a <= b`` computed on the side that avoids cancellation.

    With ``s = -1`` where ``a > 0`` and ``s = 1`` elsewhere (a constant, no gradient),
    ``Phi(b) - Phi(a) = s (Phi(s b) - Phi(s a))``: both CDFs are evaluated at points on the
    left of the origin (where they are small and accurate), and the whole thing is smooth in
    ``a, b``, so its derivative is a few multiplications instead of the masks of a ``where``.
    """
    with torch.no_grad():
        s = torch.where(a > 0, -1.0, 1.0).to(a.dtype)
    return s * (torch.special.ndtr(s * b) - torch.special.ndtr(s * a))


def _box_mass_iso(means: Tensor, std: Tensor, cells: Tensor) -> Tensor:
    """Mass of ``N(means, std^2 I)`` (``means (..., K, d)``, ``std (..., K')``) in each cell,
    summed over cells: ``sum_r prod_k [Phi((hi - m)/s) - Phi((lo - m)/s)]``, ``(..., K)``."""
    s = std.unsqueeze(-1).unsqueeze(-1)  # (..., K', 1, 1)
    m = means.unsqueeze(-2)  # (..., K, 1, d)
    a = (cells[:, 0] - m) / s
    b = (cells[:, 1] - m) / s
    return _ndtr_diff(a, b).prod(-1).sum(-1)


def _box_mass_diag(means: Tensor, std: Tensor, cells: Tensor) -> Tensor:
    """Mass of ``N(m, diag(std^2))`` in a union of disjoint cells, exactly.

    ``sum_r prod_k [Phi((hi_rk - m_k) / s_k) - Phi((lo_rk - m_k) / s_k)]``; ``means (..., d)``,
    ``std (..., d)`` (broadcastable), ``cells (R, 2, d)``; returns ``(...)``.
    """
    m = means.unsqueeze(-2)  # (..., 1, d)
    s = std.unsqueeze(-2)
    a = (cells[:, 0] - m) / s
    b = (cells[:, 1] - m) / s
    return _ndtr_diff(a, b).prod(-1).sum(-1)


def _box_mass_diag_vjp(means, std, cells, ops=_TorchOps):
    """:func:`_box_mass_diag` and its vector-Jacobian product in the means (no autograd).

    With ``P_rk = Phi(b_rk) - Phi(a_rk)``, ``a = (lo - m) / s``, ``b = (hi - m) / s``:
    ``d / d m_k sum_r prod_j P_rj = -sum_r prod_{j != k} P_rj (phi(b_rk) - phi(a_rk)) / s_k``.
    Returns the value ``(...)`` and ``vjp(grad (...)) -> (..., d)``.
    """
    m = means[..., None, :]  # (..., 1, d)
    s = std[..., None, :]
    a = (cells[:, 0] - m) / s
    b = (cells[:, 1] - m) / s
    P = _ndtr_diff_ops(ops, a, b)  # (..., R, d)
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


@functools.lru_cache(maxsize=32)
def _legendre(n: int, dtype, device) -> tuple[Tensor, Tensor]:
    """Gauss-Legendre nodes and weights on ``[0, 1]`` (cached)."""
    x, w = np.polynomial.legendre.leggauss(n)
    return (
        torch.as_tensor((x + 1) / 2, dtype=dtype, device=device),
        torch.as_tensor(w / 2, dtype=dtype, device=device),
    )


@functools.lru_cache(maxsize=32)
def _genz_rule(d: int, nodes: int, dtype, device) -> tuple[Tensor, Tensor]:
    """The points ``u (Q, d - 1)`` on ``[0, 1]^{d-1}`` and weights ``(Q,)`` of the Genz
    expectation (cached): a tensor Gauss-Legendre rule with ``nodes`` points per axis for
    ``d <= 3``, a fixed scrambled Sobol set of 4096 points beyond."""
    if d == 1:
        return (
            torch.zeros(1, 0, dtype=dtype, device=device),
            torch.ones(1, dtype=dtype, device=device),
        )
    if d <= 3:
        x1, w1 = _legendre(nodes, dtype, device)
        grids = torch.meshgrid(*([x1] * (d - 1)), indexing="ij")
        u = torch.stack([g.reshape(-1) for g in grids], -1)
        wg = torch.meshgrid(*([w1] * (d - 1)), indexing="ij")
        return u, torch.stack([g.reshape(-1) for g in wg], -1).prod(-1)
    sob = torch.quasirandom.SobolEngine(d - 1, scramble=True, seed=0)
    u = sob.draw(4096).to(dtype=dtype, device=device)
    return u, torch.full((4096,), 1 / 4096, dtype=dtype, device=device)


def _skip_threshold(dtype) -> float:
    """Cell masses whose upper bound lies below ``eps^2`` are left out of the cubature: a
    constraint ``P(W) / p_wall - 1`` changes by less than its own round-off. ``dtype`` a
    torch or NumPy dtype."""
    eps = torch.finfo(dtype).eps if isinstance(dtype, torch.dtype) else np.finfo(dtype).eps
    return float(eps) ** 2


def _active_cells(means: Tensor, std: Tensor, cells: Tensor, ops=_TorchOps) -> Tensor:
    """Flat indices ``b * R + r`` of the (point, cell) pairs that can carry mass.

    The mass of ``N(m_b, S_b)`` in cell ``r`` is at most its smallest marginal mass,
    ``min_k [Phi((hi_rk - m_bk) / s_bk) - Phi((lo_rk - m_bk) / s_bk)]`` with ``s_bk^2 =
    S_b[k, k]``; pairs where that bound is below :func:`_skip_threshold` are left out.
    ``means, std (B, d)``, ``cells (R, 2, d)``; returns a long tensor ``(E,)`` (an integer
    array with :class:`_NumpyOps`).
    """
    with torch.no_grad():
        m, s = means[:, None], std[:, None]  # (B, 1, d)
        marg = _ndtr_diff_ops(ops, (cells[:, 0] - m) / s, (cells[:, 1] - m) / s)  # (B, R, d)
        bound = ops.amin_last(marg)
        return ops.flatnonzero(bound > _skip_threshold(means.dtype))


def _genz2_forward(ops, m0, m1, l0, l1, l2, c, u, w):
    """The 2-D Genz cubature per (point, cell) pair and what its gradient needs.

    ``m0, m1, l0, l1, l2 (E,)``, the pairs' cells ``c (E, 2, 2)``, nodes ``u`` and weights
    ``w (Q,)``; returns the masses ``(E,)`` and the saved intermediates (see
    :func:`_genz2_backward`).
    """
    eps = ops.eps(m0)
    a0 = (c[:, 0, 0] - m0) / l0
    b0 = (c[:, 1, 0] - m0) / l0
    P0 = _ndtr_diff_ops(ops, a0, b0)
    p = ops.ndtr(a0)[:, None] + u * P0[:, None]
    inside = (p > eps) & (p < 1 - eps)
    z = ops.ndtri(ops.clip(p, eps, 1 - eps))  # (E, Q)
    shift = l1[:, None] * z
    il2 = (1.0 / l2)[:, None]
    al = ((c[:, 0, 1] - m1)[:, None] - shift) * il2
    be = ((c[:, 1, 1] - m1)[:, None] - shift) * il2
    Q = _ndtr_diff_ops(ops, al, be) @ w
    return P0 * Q, (a0, b0, P0, Q, z, al, be, inside, l0, l1, l2, u, w)


def _genz2_backward(ops, saved, grad):
    """Vector-Jacobian product of :func:`_genz2_forward`: ``grad (E,)`` to the gradients in
    ``(m0, m1, l0, l1, l2)`` (see :class:`_Genz2` for the formulas)."""
    a0, b0, P0, Q, z, al, be, inside, l0, l1, l2, u, w = saved
    c = 1.0 / math.sqrt(2.0 * math.pi)
    phi_al = c * ops.exp(-0.5 * al * al)
    phi_be = c * ops.exp(-0.5 * be * be)
    delta = phi_be - phi_al  # (E, Q)
    eps_ = be * phi_be - al * phi_al
    gP0 = grad * P0
    il2 = 1.0 / l2
    g_m1 = -gP0 * (delta @ w) * il2
    g_l1 = -gP0 * ((z * delta) @ w) * il2
    g_l2 = -gP0 * (eps_ @ w) * il2
    # dz / dp = 1 / phi(z) where the clamp of the CDF value is not active
    r = ops.where(inside, w * delta * ops.exp(0.5 * z * z) / c, 0.0)
    Ka = r @ (1.0 - u)
    Kb = r @ u
    k = gP0 * l1 * il2
    phi_a0 = c * ops.exp(-0.5 * a0 * a0)
    phi_b0 = c * ops.exp(-0.5 * b0 * b0)
    g_a0 = -phi_a0 * (grad * Q + k * Ka)
    g_b0 = phi_b0 * (grad * Q - k * Kb)
    il0 = 1.0 / l0
    g_m0 = -(g_a0 + g_b0) * il0
    g_l0 = -(g_a0 * a0 + g_b0 * b0) * il0
    return g_m0, g_m1, g_l0, g_l1, g_l2


class _Genz2(torch.autograd.Function):
    """The 2-D Genz cubature of :func:`_box_mass_chol2` on its active (point, cell) pairs,
    with the gradient written out (first derivatives only).

    Per pair, with ``P0 = Phi(b0) - Phi(a0)``, ``z_q = Phi^{-1}((1 - u_q) Phi(a0) + u_q
    Phi(b0))``, ``alpha_q, beta_q = (lo1 | hi1 - m1 - l1 z_q) / l2``, ``P1_q = Phi(beta_q) -
    Phi(alpha_q)`` and the value ``P0 Q``, ``Q = sum_q w_q P1_q``:

    * ``d / d m1 = -P0 sum_q w_q delta_q / l2``, ``d / d l1 = -P0 sum_q w_q z_q delta_q / l2``,
      ``d / d l2 = -P0 sum_q w_q eps_q / l2`` with ``delta_q = phi(beta_q) - phi(alpha_q)``,
      ``eps_q = beta_q phi(beta_q) - alpha_q phi(alpha_q)``;
    * through ``a0`` and ``b0`` (``d z_q / d a0 = (1 - u_q) phi(a0) / phi(z_q)``, ``d z_q / d b0
      = u_q phi(b0) / phi(z_q)``, zero where the clamp of the CDF value is active):
      ``d / d a0 = -phi(a0) (Q + P0 (l1 / l2) K_a)``, ``d / d b0 = phi(b0) (Q - P0 (l1 / l2)
      K_b)`` with ``K_a, K_b = sum_q w_q delta_q (1 - u_q | u_q) / phi(z_q)``; then ``d a0 / d
      m0 = -1 / l0``, ``d a0 / d l0 = -a0 / l0`` and likewise for ``b0``.
    """

    @staticmethod
    def forward(ctx, m0, m1, l0, l1, l2, c, u, w):
        value, ctx.saved = _genz2_forward(_TorchOps, m0, m1, l0, l1, l2, c, u, w)
        return value

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        return (*_genz2_backward(_TorchOps, ctx.saved, grad), None, None, None)


def _box_mass_chol2(
    m0: Tensor,
    m1: Tensor,
    l0: Tensor,
    l1: Tensor,
    l2: Tensor,
    cells: Tensor,
    nodes: int = 24,
) -> Tensor:
    """Mass of ``N(m, L L^T)`` in a union of disjoint boxes in 2-D, from the entries of
    ``L = [[l0, 0], [l1, l2]]``: Genz's conditioning (see :func:`_box_mass_full`) written out.

    .. math:: P = \\sum_r (\\Phi(b_0) - \\Phi(a_0)) \\sum_q w_q
              [\\Phi(b_1(z_q)) - \\Phi(a_1(z_q))]

    with ``a_0 = (lo_0 - m_0) / l_0``, ``b_0 = (hi_0 - m_0) / l_0``, ``z_q =
    Phi^{-1}(Phi(a_0) + u_q (Phi(b_0) - Phi(a_0)))``, ``a_1 = (lo_1 - m_1 - l_1 z_q) / l_2``
    and ``b_1`` likewise, Gauss-Legendre nodes ``u_q`` and weights ``w_q`` (``nodes`` of
    them). Exact for ``l_1 = 0`` (diagonal covariances). Only the (point, cell) pairs that can
    carry mass are computed (:func:`_active_cells`); the others add less than round-off.
    The cubature is one autograd node (:class:`_Genz2`, first derivatives only).

    ``m0, m1, l0, l1, l2`` all ``(B,)``, ``cells (R, 2, 2)``; returns ``(B,)``.
    """
    B, R = m0.shape[0], cells.shape[0]
    dtype, device = m0.dtype, m0.device
    out = torch.zeros(B, dtype=dtype, device=device)
    with torch.no_grad():
        std = torch.stack([l0, torch.sqrt(l1 * l1 + l2 * l2)], -1)
        idx = _active_cells(torch.stack([m0, m1], -1), std, cells)
    if idx.numel() == 0:
        return out
    b, r = idx // R, idx % R
    u, w = _legendre(nodes, dtype, device)
    mass = _Genz2.apply(m0[b], m1[b], l0[b], l1[b], l2[b], cells[r], u, w)
    return out.index_add(0, b, mass)


def _box_mass_full(means: Tensor, chol: Tensor, cells: Tensor, nodes: int = 24) -> Tensor:
    """Mass of ``N(m, L L^T)`` in a union of disjoint boxes by Genz's sequential conditioning.

    ``x = m + L z``: with ``z_1..z_{k-1}`` fixed, ``x_k`` in ``[lo_k, hi_k]`` bounds ``z_k`` to
    ``[a_k, b_k]``; the mass is ``E[prod_k (Phi(b_k) - Phi(a_k))]`` over ``z_k =
    Phi^{-1}(Phi(a_k) + u_k (Phi(b_k) - Phi(a_k)))``, ``u`` uniform on ``[0,1]^{d-1}``. The
    expectation is a tensor Gauss-Legendre rule with ``nodes`` points per axis for ``d <= 3``
    (exact in 1-D and smooth, hence very accurate, beyond), and a fixed scrambled Sobol set of
    4096 points for ``d > 3``. Differentiable in ``m`` and ``L``. Only the (point, cell) pairs
    whose mass can exceed ``eps^2`` are computed (see :func:`_active_cells`); in 2-D the
    entries of ``L`` go to :func:`_box_mass_chol2`.

    ``means (B, d)``, ``chol (B, d, d)``, ``cells (R, 2, d)``; returns ``(B,)``.
    """
    B, d = means.shape
    if d == 2:
        return _box_mass_chol2(
            means[:, 0], means[:, 1], chol[:, 0, 0], chol[:, 1, 0], chol[:, 1, 1], cells, nodes
        )
    dtype, device = means.dtype, means.device
    R = cells.shape[0]
    out = torch.zeros(B, dtype=dtype, device=device)
    with torch.no_grad():
        std = torch.sqrt((chol * chol).sum(-1))  # (B, d): sqrt of the diagonal of L L^T
        idx = _active_cells(means, std, cells)
    if idx.numel() == 0:
        return out
    b, r = idx // R, idx % R
    u, qw = _genz_rule(d, nodes, dtype, device)
    eps = torch.finfo(dtype).eps
    L, c = chol[b], cells[r]  # (E, d, d), (E, 2, d)
    lo = (c[:, 0] - means[b]).unsqueeze(1)  # (E, 1, d)
    hi = (c[:, 1] - means[b]).unsqueeze(1)
    prob = None
    zs: list[Tensor] = []
    for k in range(d):
        shift = sum(L[:, None, k, j] * zs[j] for j in range(k)) if k else 0.0
        a = (lo[..., k] - shift) / L[:, None, k, k]
        bk = (hi[..., k] - shift) / L[:, None, k, k]
        mass = _ndtr_diff(a, bk)
        prob = mass if prob is None else prob * mass
        if k < d - 1:
            p = (torch.special.ndtr(a) + u[None, :, k] * mass).clamp(eps, 1 - eps)
            zs.append(torch.special.ndtri(p))
    return out.index_add(0, b, prob @ qw)


def _chol2(c00: Tensor, c01: Tensor, c11: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Cholesky factor of 2x2 SPD matrices, elementwise: ``l0 = sqrt(c00)``, ``l1 = c01 /
    l0``, ``l2 = sqrt(c11 - l1^2)`` (``L = [[l0, 0], [l1, l2]]``), all ``(...)``."""
    l0 = torch.sqrt(c00)
    l1 = c01 / l0
    return l0, l1, torch.sqrt(c11 - l1 * l1)


def wall_mass(p: Preference, walls: Walls | Tensor, nodes: int = 24) -> Tensor:
    """Mass of each step's distribution inside the walls, ``P^t(W)``, ``(T,)``.

    .. math:: P^t(W) = \\sum_k w_k \\int_W N(x; m_k, C_k) dx

    Exact (products of normal CDFs) for isotropic components (particles' kernels) and
    diagonal covariances; for full covariances Genz's conditioning with Gauss-Legendre
    quadrature (see :func:`_box_mass_full`), exact for diagonal covariances and accurate to
    about ``1e-6`` for weak correlations in 2-D with the defaults. The rule converges slowly
    when a correlated Gaussian's box edge passes near its mean (the integrand's endpoint
    behaviour in ``u``): measured against adaptive quadrature and SciPy, up to ``5e-5`` for
    ``|rho| <= 0.5`` and ``1.2e-4`` for ``|rho| <= 0.95`` on random boxes. Differentiable.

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
    if d == 2:
        # the off-diagonal entry symmetrised, so that the gradient in cov is symmetric (as
        # through torch.linalg.cholesky)
        c01 = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
        l0, l1, l2 = _chol2(cov[..., 0, 0], c01, cov[..., 1, 1])
        m = c.means
        mass = _box_mass_chol2(
            m[..., 0].reshape(-1),
            m[..., 1].reshape(-1),
            l0.reshape(-1),
            l1.reshape(-1),
            l2.reshape(-1),
            cells,
            nodes,
        ).reshape(T, K)
        return (w * mass).sum(-1)
    chol = torch.linalg.cholesky(cov).reshape(T * K, d, d)
    mass = _box_mass_full(c.means.reshape(T * K, d), chol, cells, nodes).reshape(T, K)
    return (w * mass).sum(-1)
