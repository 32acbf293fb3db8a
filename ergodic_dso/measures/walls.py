"""Wall safety ``P^t(W)``: the mass of a preference inside a union of axis-aligned boxes.

:class:`Walls` stores the union as disjoint cells; :func:`wall_mass` sums the per-component
box masses: products of normal CDFs for isotropic and diagonal components
(:mod:`~ergodic_dso.measures._boxes`); for full covariances in 2-D the bivariate normal CDF
at the cells' corners (:mod:`~ergodic_dso.measures._gauss2`), beyond 2-D Genz's
conditioning (:mod:`~ergodic_dso.measures._genz`).
"""

from __future__ import annotations

import functools
import itertools

import numpy as np
import torch
from torch import Tensor

from ergodic_dso._validation import (
    ArgumentTypeError,
    as_float_tensor,
    check_device,
    check_dtype,
    check_finite,
    check_int,
    check_shape,
    describe,
)
from ergodic_dso.distributions.base import Preference, check_preference
from ergodic_dso.distributions.components import Components
from ergodic_dso.measures._boxes import box_mass_iso, ndtr_diff
from ergodic_dso.measures._gauss2 import box_mass_chol2, chol2
from ergodic_dso.measures._genz import box_mass_full

__all__ = ["Walls", "wall_mass"]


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
        if b.shape[0] == 0 or b.shape[2] == 0:
            raise ValueError(
                f"boxes must have shape (R, 2, d) with R, d >= 1, got {tuple(b.shape)}"
            )
        check_finite("boxes", b)
        if bool((b[:, 1] <= b[:, 0]).any()):
            r = int((b[:, 1] <= b[:, 0]).any(-1).nonzero()[0, 0])
            raise ValueError(
                "boxes must have upper corners strictly above lower corners, got box "
                f"{r} from {b[r, 0].tolist()} to {b[r, 1].tolist()}"
            )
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
        dtype, device = check_dtype("dtype", dtype), check_device("device", device)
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


def wall_mass(p: Preference, walls: Walls | Tensor, nodes: int = 24) -> Tensor:
    """Mass of each step's distribution inside the walls, ``P^t(W)``, ``(T,)``.

    .. math:: P^t(W) = \\sum_k w_k \\int_W N(x; m_k, C_k) dx

    Exact (products of normal CDFs) for isotropic components (particles' kernels) and
    diagonal covariances. For full covariances in 2-D, the bivariate normal CDF at each
    cell's corners, for every correlation
    (:func:`~ergodic_dso.measures._gauss2.bvn2_forward`; within ``1e-14`` of adaptive
    quadrature in ``tests/measures/test_bvn2.py``); beyond 2-D Genz's conditioning with
    ``nodes`` Gauss-Legendre points per axis (see
    :func:`~ergodic_dso.measures._genz.box_mass_full`). That rule converges slowly when a
    correlated Gaussian's box edge passes near its mean (the integrand's endpoint behaviour
    in ``u``): in 2-D, where it was used before the corner CDFs, it was off by up to ``5e-5``
    absolute for ``|rho| <= 0.5`` and ``5e-4`` for ``|rho|`` up to 0.99 on random boxes.
    Differentiable.

    Parameters
    ----------
    p : Preference
    walls : Walls or Tensor (R, 2, d)
    nodes : int, quadrature points per axis of Genz's conditioning (``d > 2``)
    """
    check_preference("p", p)
    if isinstance(walls, (str, bytes)) or walls is None:
        raise ArgumentTypeError(
            f"walls must be a Walls or a tensor (R, 2, d), got {describe(walls)}"
        )
    if not isinstance(walls, Walls):
        try:
            walls = Walls(walls)
        except ValueError as exc:
            raise type(exc)(f"walls, given as boxes (R, 2, d): {exc}") from exc
    check_int("nodes", nodes, 1)
    if walls.d != p.d:
        raise ValueError(f"walls must live in d = {p.d} dimensions, got d = {walls.d}")
    cells = walls.cells.to(dtype=p.dtype, device=p.device)
    c: Components = p.components()
    w = c.log_weights.exp()
    if c.kind == "iso":
        return (w * box_mass_iso(c.means, c.cov.sqrt(), cells)).sum(-1)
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
        return (w * ndtr_diff(a, b).prod(-1).sum(-1)).sum(-1)
    if d == 2:
        # the off-diagonal entry symmetrised, so that the gradient in cov is symmetric (as
        # through torch.linalg.cholesky)
        c01 = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
        l0, l1, l2 = chol2(cov[..., 0, 0], c01, cov[..., 1, 1])
        m = c.means
        mass = box_mass_chol2(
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
    mass = box_mass_full(c.means.reshape(T * K, d), chol, cells, nodes).reshape(T, K)
    return (w * mass).sum(-1)
