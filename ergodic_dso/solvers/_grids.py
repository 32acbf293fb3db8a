"""Regular grids, one per time step, for the moving-particle solver (1-D and 2-D).

A density lives on a grid as point masses on its nodes, ``(B, T, *shape)`` (``B`` agents,
``T`` steps, ``shape`` the nodes per axis, the same at every step). Every step ``t`` has its
own origin ``o_t (d,)`` and node spacing ``dx_t`` (the same along every axis), so node
``k`` of step ``t`` sits at ``o_t + k dx_t``. On these grids:

* :meth:`StepGrids.blur`, the Gaussian convolution ``(G_h v)_k = sum_m v_m g_h(k - m)``
  with normalised taps ``g_h`` (out to ``6 h``), separable by axis (a product with the
  banded matrix of the taps per axis, one kernel ``h_{bt}`` per agent and step):
  ``G_h pi / dx^d`` is the kernel density of point masses ``pi``, ``G_h f`` the local
  average ``int f(y) N(x_k - y; 0, h^2 I) dy`` of a function sampled at the nodes (both to
  the trapezoid rule's error, ``exp(-2 pi^2 (h / dx)^2)`` relative for a Gaussian: nothing
  at ``h / dx >= 2``);
* :meth:`StepGrids.bin`, weighted particles as point masses (linear binning, the
  cloud-in-cell scheme: each particle's weight split over the ``2^d`` nodes around it),
  and :meth:`StepGrids.read`, node values read at particles (multilinear interpolation);
* :meth:`StepGrids.place`, particles placed at the quantiles of a density: in 1-D at the
  inverse distribution function of ``(k + 1/2) / N``; in 2-D through the Knothe-Rosenblatt
  map (the first coordinate's marginal quantile, then the second's conditional one) of the
  Hammersley points ``((k + 1/2) / N, v_2(k))`` (``v_2`` the base-2 radical inverse,
  centred). The densities are linear between nodes;
* :meth:`StepGrids.quantize`, weighted particles that quantize node masses (Lloyd's
  centroidal steps, the weights the cells' masses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["StepGrids", "hammersley", "tiny"]

_REACH = 6.0  # blur taps out to this many kernel widths


def tiny(t: Tensor) -> float:
    """The smallest positive normal number of ``t``'s dtype, the floor of a division or a
    ``log`` (``1e-300`` underflows to 0 in float32, where ``log`` of it is ``-inf`` and ``0
    * log 0`` a NaN)."""
    return torch.finfo(t.dtype).tiny


@dataclass(frozen=True)
class StepGrids:
    """One regular grid per step: node ``k`` of step ``t`` at ``origin[t] + k spacing[t]``.

    Attributes
    ----------
    origin : Tensor (T, d)
    spacing : Tensor (T,)
    shape : tuple of int
        Nodes per axis (``d`` entries), the same at every step.
    """

    origin: Tensor
    spacing: Tensor
    shape: tuple[int, ...]
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def covering(cls, lo: Tensor, hi: Tensor, spacing: Tensor, max_nodes: int) -> StepGrids:
        """Grids over the boxes ``[lo_t, hi_t]`` (``(T, d)`` each) at most ``spacing_t``
        apart and at most ``max_nodes`` per axis (wider spacing where a box needs it),
        each box centred in its grid."""
        extent = (hi - lo).clamp_min(0)  # (T, d)
        dx = torch.maximum(spacing, extent.max(-1).values / (max_nodes - 1))
        n = torch.ceil(extent / dx[:, None]).long() + 1  # (T, d)
        shape = tuple(int(v) for v in n.max(0).values)
        span = torch.tensor([s - 1 for s in shape], dtype=lo.dtype, device=lo.device)
        origin = 0.5 * (lo + hi) - 0.5 * span * dx[:, None]
        return cls(origin, dx, shape)

    @property
    def d(self) -> int:
        return len(self.shape)

    @property
    def T(self) -> int:
        return self.origin.shape[0]

    @property
    def M(self) -> int:
        """Nodes per step."""
        return math.prod(self.shape)

    @property
    def cell(self) -> Tensor:
        """The volume ``dx_t^d`` of a cell, ``(T,)``."""
        return self.spacing**self.d

    def nodes(self) -> Tensor:
        """Node coordinates ``(T, M, d)``, the last axis fastest."""
        axes = [torch.arange(n, dtype=self.origin.dtype, device=self.origin.device)
                for n in self.shape]
        k = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, self.d)
        return self.origin[:, None, :] + k[None] * self.spacing[:, None, None]

    # -- convolution ------------------------------------------------------------------
    def blur(self, v: Tensor, h: Tensor) -> Tensor:
        """``G_h v``: each ``v[b, t]`` convolved with the normalised Gaussian taps of
        width ``h[b, t]`` (``(B, T)``) along every axis, zero outside the grid (a product
        with the banded matrix of the taps per axis, faster than a convolution on these
        sizes). ``v (B, T, *shape)``, returns the same shape."""
        B, T = v.shape[:2]
        ratio = (h / self.spacing[None]).reshape(-1)  # kernel widths in nodes, (B T,)
        out = v.reshape(B * T, *self.shape)
        for axis, n in enumerate(self.shape):
            G = self._taps(ratio, n, v.dtype)  # (B T or 1, n, n)
            moved = out.movedim(axis + 1, -1)
            rest = moved.shape[1:-1]
            y = moved.reshape(B * T, -1, n) @ G.transpose(-1, -2)
            out = y.reshape(B * T, *rest, n).movedim(-1, axis + 1)
        return out.reshape(v.shape)

    def _taps(self, ratio: Tensor, n: int, dtype: torch.dtype) -> Tensor:
        """The matrices ``G[k, m] = g(k - m) / sum g`` of ``n`` nodes for the kernel widths
        ``ratio (R,)`` in nodes, ``(R, n, n)`` (``(1, n, n)`` when they are all one),
        cached by the widths."""
        key = (n, dtype, ratio.detach().cpu().numpy().tobytes())
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        uniq, inverse = torch.unique(ratio, return_inverse=True)
        k = torch.arange(n, dtype=dtype, device=ratio.device)
        diff = (k[:, None] - k[None]).abs()
        half = int(math.ceil(_REACH * float(uniq.max())))
        offs = torch.arange(-half, half + 1, dtype=dtype, device=ratio.device)
        norm = torch.exp(-0.5 * (offs[None] / uniq[:, None]) ** 2).sum(-1)  # (U,)
        G = torch.exp(-0.5 * (diff[None] / uniq[:, None, None]) ** 2) / norm[:, None, None]
        G = torch.where(diff[None] <= half, G, 0.0)
        G = G if uniq.numel() == 1 else G[inverse]
        if len(self._cache) > 16:
            self._cache.clear()
        self._cache[key] = G
        return G

    # -- particles on the grid ----------------------------------------------------------
    def _corners(self, x: Tensor):
        """For particles ``x (B, T, N, d)``: the flat node index ``(B, T, N, 2^d)`` of the
        ``2^d`` nodes around each, their multilinear weights and whether each is on the
        grid."""
        u = (x - self.origin[None, :, None, :]) / self.spacing[None, :, None, None]
        k0 = torch.floor(u)
        frac = u - k0
        k0 = k0.long()
        idx, wts, inside = [], [], []
        n = torch.tensor(self.shape, device=x.device)
        for corner in range(2**self.d):
            bits = torch.tensor([(corner >> a) & 1 for a in range(self.d)], device=x.device)
            k = k0 + bits
            ok = ((k >= 0) & (k < n)).all(-1)
            w = torch.where(bits.bool(), frac, 1 - frac).prod(-1)
            flat = torch.zeros_like(k[..., 0])
            for a in range(self.d):
                flat = flat * self.shape[a] + k[..., a].clamp(0, self.shape[a] - 1)
            idx.append(flat)
            wts.append(w)
            inside.append(ok)
        return torch.stack(idx, -1), torch.stack(wts, -1), torch.stack(inside, -1)

    def bin(self, x: Tensor, w: Tensor) -> Tensor:
        """Weights ``w (B, T, N)`` of particles ``x (B, T, N, d)`` as point masses on the
        nodes (linear binning), ``(B, T, *shape)``; weight off the grid is dropped."""
        B, T, N = w.shape
        idx, cw, inside = self._corners(x)
        mass = (w[..., None] * cw * inside).reshape(B, T, -1)
        out = w.new_zeros(B, T, self.M)
        out.scatter_add_(-1, idx.reshape(B, T, -1), mass)
        return out.reshape(B, T, *self.shape)

    def read(self, v: Tensor, x: Tensor) -> Tensor:
        """Node values ``v (B, T, *shape)`` read at particles ``x (B, T, N, d)`` by
        multilinear interpolation (0 off the grid), ``(B, T, N)``."""
        B, T, N = x.shape[:3]
        idx, cw, inside = self._corners(x)
        vals = torch.gather(v.reshape(B, T, -1), -1, idx.reshape(B, T, -1))
        return (vals.reshape(B, T, N, -1) * cw * inside).sum(-1)

    # -- quantiles ------------------------------------------------------------------------
    def place(self, pi: Tensor, u: Tensor) -> Tensor:
        """Particles at the quantiles ``u (N, d)`` (in ``[0, 1)^d``) of the densities
        ``pi (B, T, *shape)`` (point masses, linear between nodes): the inverse
        distribution function (1-D), the Knothe-Rosenblatt map (2-D; the first axis's
        marginal, then the second's conditional at that coordinate). ``(B, T, N, d)``."""
        B, T = pi.shape[:2]
        N = u.shape[0]
        dx = self.spacing[None, :, None]
        if self.d == 1:
            k, frac = _inverse_cdf(pi.reshape(B, T, -1), u[:, 0].expand(B, T, N))
            return (self.origin[None, :, None, 0] + (k - 1 + frac) * dx)[..., None]
        if self.d != 2:
            raise ValueError(f"grids place particles in 1-D and 2-D, got d = {self.d}")
        n0, n1 = self.shape
        marg = pi.sum(-1)  # (B, T, n0)
        k, frac = _inverse_cdf(marg, u[:, 0].expand(B, T, N))
        x0 = self.origin[None, :, None, 0] + (k - 1 + frac) * dx
        rows = pi.reshape(B, T, n0, n1)
        lo = torch.gather(rows, 2, (k - 1).long()[..., None].expand(B, T, N, n1))
        hi = torch.gather(rows, 2, k.long()[..., None].expand(B, T, N, n1))
        cond = (1 - frac)[..., None] * lo + frac[..., None] * hi  # (B, T, N, n1)
        k1, frac1 = _inverse_cdf(cond, u[:, 1].expand(B, T, N)[..., None], rowwise=True)
        x1 = self.origin[None, :, None, 1] + (k1 - 1 + frac1) * dx
        return torch.stack([x0, x1], -1)


    def quantize(self, mass: Tensor, x: Tensor, iters: int, chunk: int = 1 << 22
                 ) -> tuple[Tensor, Tensor]:
        """Weighted particles that quantize the node masses ``mass (T, M)``: ``iters``
        Lloyd steps from ``x (T, N, d)`` (each node's mass goes to its nearest particle,
        each particle to the centre of mass of its nodes; one without nodes stays), the
        weights the masses of the particles' cells. Returns ``(T, N, d)`` and ``(T, N)``.
        The centroidal points minimise ``sum_k mass_k min_a |g_k - x_a|^2``, the squared
        Wasserstein distance from the node masses to weighted points."""
        # The nodes that hold mass at some step (below 1e-10 of a step's largest, none).
        keep = (mass > 1e-10 * mass.amax(-1, keepdim=True)).any(0)
        nodes, mass = self.nodes()[:, keep], mass[:, keep]
        T, N, d = x.shape
        M = nodes.shape[1]
        step = max(1, chunk // max(1, T * N))
        w = mass.new_zeros(T, N)
        for _ in range(iters):
            near = torch.cat([torch.cdist(nodes[:, a:a + step], x).argmin(-1)
                              for a in range(0, M, step)], 1)  # (T, M)
            w = mass.new_zeros(T, N).scatter_add_(1, near, mass)
            moment = mass.new_zeros(T, N, d).scatter_add_(
                1, near[..., None].expand(T, M, d), mass[..., None] * nodes)
            x = torch.where(w[..., None] > 0, moment / w.clamp_min(tiny(w))[..., None], x)
        return x, w / w.sum(-1, keepdim=True)


def _inverse_cdf(mass: Tensor, u: Tensor, rowwise: bool = False) -> tuple[Tensor, Tensor]:
    """Where the distribution function of node masses ``mass (..., n)`` (a density linear
    between nodes: the trapezoid rule's cumulative sums) reaches ``u``: the node interval
    ``[k - 1, k]`` (``k (...)``, a float) and the fraction of the way through it. ``u``:
    ``(..., N)``, or with ``rowwise`` ``(..., 1)`` against ``mass (..., n)`` row by row."""
    cdf = torch.cumsum(0.5 * (mass[..., 1:] + mass[..., :-1]), -1)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf], -1)
    cdf = cdf / cdf[..., -1:].clamp_min(tiny(cdf))
    n = cdf.shape[-1]
    k = torch.searchsorted(cdf.contiguous(), u.contiguous()).clamp(1, n - 1)
    c0 = torch.gather(cdf, -1, k - 1)
    c1 = torch.gather(cdf, -1, k)
    frac = ((u - c0) / (c1 - c0).clamp_min(tiny(c0))).clamp(0, 1)
    if rowwise:
        k, frac = k[..., 0], frac[..., 0]
    return k.to(mass.dtype), frac


def hammersley(N: int, d: int, dtype: torch.dtype, device: torch.device | None = None
               ) -> Tensor:
    """``N`` points in ``[0, 1)^d``: ``(k + 1/2) / N`` and (2-D) the base-2 radical inverse
    of ``k`` plus half of its resolution ``2^-ceil(log2 N)``, ``(N, d)``."""
    k = torch.arange(N, device=device)
    cols = [(k.to(dtype) + 0.5) / N]
    if d >= 2:
        bits = max(1, int(math.ceil(math.log2(N))))
        r = torch.zeros(N, dtype=dtype, device=device)
        for b in range(bits):
            r = r + ((k >> b) & 1).to(dtype) * 0.5 ** (b + 1)
        cols.append(r + 0.5**(bits + 1))
    if d > 2:
        raise ValueError(f"hammersley gives 1-D and 2-D points, got d = {d}")
    return torch.stack(cols, -1)
