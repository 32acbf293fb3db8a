"""Tables of particle agents whose positions do not move (modes ``"weights"``,
``"trajectory-weights"``, ``"fixed"``), computed once per problem and reused by every
evaluation.

* Pair ``(i, j)``: the kernel table ``K (T, N_i, N_j) = exp(log k(x_n, y_m) - c_t)`` with
  ``c_t`` its per-step largest log entry, so that

  .. math:: \\log \\langle P_i^t, P_j^t \\rangle = c_t + \\log(w_i^T K_t w_j)

  is a matrix-vector product instead of a logsumexp over ``N_i N_j`` terms;
* agent ``i``: the mass of each particle's kernel inside the walls, ``(T, N_i)``, so that
  ``P_i^t(W) = sum_n w_n^t m_n^t``.

The product ``w_i^T K_t w_j`` cannot fall below the dtype's smallest normal number (about
``1e-38`` in float32, ``1e-308`` in float64): a bound closer to it than :data:`TABLE_MARGIN`
nats, relative to ``exp(c_t)``, is evaluated in log space instead, ``logsumexp_{n,m}(log
w_n + log v_m + log k(x_n, y_m))`` on the table of log kernels (``N_i N_j`` exponentials per
evaluation rather than a product).

The tables depend on the particles, the collision kernel width and the walls only: a problem
started from other weights on the same particles (``CouplingProblem.with_init``) keeps them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ergodic_dso.distributions.components import log_cross_kernel
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures.walls import Walls

if TYPE_CHECKING:
    from ergodic_dso.problem.coupling import CouplingProblem

__all__ = [
    "BOX_MARGIN",
    "TABLE_MARGIN",
    "ParticleTables",
    "box_log_kernel_bounds",
    "max_log_kernel_ratio",
    "per_particle_wall_mass",
]

#: Nats between a pair's log bound (relative to its largest log kernel ``c_t``) and the log of
#: the dtype's smallest normal number within which its overlaps are evaluated in log space.
TABLE_MARGIN = 20.0


def _pair_rows(
    pairs: Sequence[tuple[int, int]], device: torch.device
) -> tuple[list[int], Tensor, Tensor]:
    """The agents of ``pairs`` (ascending) and, per pair, the rows of its two agents among
    them, ``(P,)`` each: per-agent quantities stacked once, then gathered for every pair."""
    agents = sorted({a for p in pairs for a in p})
    row = {a: r for r, a in enumerate(agents)}
    ii = torch.tensor([row[i] for i, _ in pairs], device=device)
    jj = torch.tensor([row[j] for _, j in pairs], device=device)
    return agents, ii, jj


def max_log_kernel_ratio(problem: CouplingProblem) -> float:
    """The largest ``log(K_max / b_ij^t)`` over the constrained pairs of two particle agents
    and their steps (``-inf`` without such pairs), with ``K_max = (2 pi (h_i^2 + h_j^2 +
    rho^2))^(-d/2)`` the kernel of two coincident particles: how far the largest entry of a
    kernel table in ratio units, ``K / b``, can reach. The dual solvers, which work in those
    units, take a problem only while it is moderate."""
    w2 = 0.0 if problem.collision_width is None else problem.collision_width**2
    init = problem.init
    pairs = [
        (i, j)
        for i, j in problem.pairs
        if isinstance(init[i], ParticlePreference) and isinstance(init[j], ParticlePreference)
    ]
    if not pairs:
        return -math.inf
    # every pair at once: the squared bandwidths per agent (A, T), the pairs' bounds (P, T)
    agents, ii, jj = _pair_rows(pairs, init[pairs[0][0]].device)
    # (stacked in the problem's dtype, then converted: the same values as agent by agent)
    h2 = torch.stack([init[a].bandwidth for a in agents]).double() ** 2
    var = h2[ii] + h2[jj] + w2
    log_kmax = -0.5 * problem.d * torch.log(2.0 * math.pi * var)
    lb = problem.log_bounds.stacked(pairs).to(log_kmax)
    return float((log_kmax - lb).max())


#: Nats added to :func:`box_log_kernel_bounds` for the rounding of the tables' own largest log
#: entries (float32 exponents of far pairs: thousands of nats at about 1e-7 relative).
BOX_MARGIN = 1e-2


def box_log_kernel_bounds(
    prefs: Sequence[ParticlePreference | None], pairs: Sequence[tuple[int, int]], extra_var: float
) -> Tensor:
    """Upper bounds on the pairs' largest log kernel entries per step, ``(P, T)`` float64:
    ``log N(d_t; 0, (h_i^2 + h_j^2 + extra) I)`` at the distance ``d_t`` between the bounding
    boxes of the two particle clouds (every particle, usable or not), plus
    :data:`BOX_MARGIN` and ``1e-5`` of its size for the rounding of the tables' ``c_t``:
    ``c_t <= bound_t`` for the table of :meth:`ParticleTables.kernel`, without building it.
    ``prefs[i]`` must be particles for every agent of ``pairs`` (others may be ``None``).

    So ``<P_i^t, P_j^t> <= exp(bound_t)`` (the weights sum to one): a pair whose bound lies
    below its log bound at every step meets it, exactly."""
    agents, ii, jj = _pair_rows(pairs, prefs[pairs[0][0]].device)  # type: ignore[union-attr]
    lo, hi, h2 = [], [], []
    for a in agents:
        x = prefs[a].particles.detach().double()  # type: ignore[union-attr]
        lo.append(x.amin(1))
        hi.append(x.amax(1))
        h2.append(prefs[a].bandwidth.detach().double() ** 2)  # type: ignore[union-attr]
    lo_, hi_, h2_ = torch.stack(lo), torch.stack(hi), torch.stack(h2)  # (A', T, d), (A', T)
    gap = (lo_[ii] - hi_[jj]).clamp_min(0.0) + (lo_[jj] - hi_[ii]).clamp_min(0.0)
    d2 = (gap * gap).sum(-1)  # (P, T)
    var = h2_[ii] + h2_[jj] + extra_var
    dim = lo_.shape[-1]
    top = -0.5 * (dim * torch.log(2.0 * math.pi * var) + d2 / var)
    return top + BOX_MARGIN + 1e-5 * top.abs()


def per_particle_wall_mass(p: ParticlePreference, walls: Walls) -> Tensor:
    """Mass of each particle's kernel inside the walls, ``(T, N)``."""
    from ergodic_dso.measures._boxes import box_mass_iso as _box_mass_iso

    cells = walls.cells.to(dtype=p.dtype, device=p.device)
    return _box_mass_iso(p.particles, p.bandwidth.unsqueeze(-1), cells)


class ParticleTables:
    """The kernel tables and per-particle wall masses of one problem's fixed particles.

    Parameters
    ----------
    collision_width : float, optional
        Width of the Gaussian collision kernel (``None``: the Dirac delta).
    walls : Walls, optional

    Attributes
    ----------
    kernels : dict, ``(i, j) -> (K (T, N_i, N_j), c (T,))`` per pair, largest entry of ``K``
        1 per step
    log_kernels : dict, ``(i, j) -> log k (T, N_i, N_j)``, the pairs evaluated in log space
    wall_masses : dict, ``i -> (T, N_i)`` per agent
    """

    def __init__(self, collision_width: float | None, walls: Walls | None):
        self.collision_width = collision_width
        self.walls = walls
        self.kernels: dict[tuple[int, int], tuple[Tensor, Tensor]] = {}
        self.log_kernels: dict[tuple[int, int], Tensor] = {}
        self.wall_masses: dict[int, Tensor] = {}

    def _log_kernel(self, a: ParticlePreference, b: ParticlePreference) -> Tensor:
        w = self.collision_width
        extra = 0.0 if w is None else w**2
        with torch.no_grad():  # (positions do not move: no gradient through them)
            return log_cross_kernel(a.components(), b.components(), extra)

    def log_kernel_bounds(
        self, prefs: Sequence[ParticlePreference | None], pairs: Sequence[tuple[int, int]]
    ) -> Tensor:
        """:func:`box_log_kernel_bounds` with this problem's collision kernel width, ``(P,
        T)``: above the ``c_t`` of each pair's table, which it does not build."""
        w = self.collision_width
        return box_log_kernel_bounds(prefs, pairs, 0.0 if w is None else w**2)

    def kernel(
        self, i: int, j: int, a: ParticlePreference, b: ParticlePreference
    ) -> tuple[Tensor, Tensor]:
        """The table ``(K, c)`` of pair ``(i, j)`` with particles ``a`` and ``b`` (built at
        first use)."""
        table = self.kernels.get((i, j))
        if table is None:
            lk = self._log_kernel(a, b)
            with torch.no_grad():
                c = lk.flatten(1).amax(-1)
                # in place: fresh buffers of this size cost as much in page faults as exp
                table = self.kernels[(i, j)] = (lk.sub_(c[:, None, None]).exp_(), c)
        return table

    def log_overlap(
        self,
        i: int,
        j: int,
        a: ParticlePreference,
        b: ParticlePreference,
        log_bound: Tensor | None = None,
    ) -> Tensor:
        """``log <P_i^t, P_j^t> = c_t + log(w_i^T K_t w_j)``, ``(T,)``; in log space when
        ``log_bound (T,)`` comes within :data:`TABLE_MARGIN` nats of what the product can
        represent (see the module docstring)."""
        K, c = self.kernel(i, j, a, b)
        if log_bound is not None:
            floor = math.log(torch.finfo(K.dtype).tiny) + TABLE_MARGIN
            if bool(((log_bound.to(c) - c) < floor).any()):
                lk = self.log_kernels.get((i, j))
                if lk is None:
                    lk = self.log_kernels[(i, j)] = self._log_kernel(a, b)
                terms = a.log_weights[:, :, None] + b.log_weights[:, None, :] + lk
                return torch.logsumexp(terms.flatten(1), -1)
        kv = (K @ b.log_weights.exp().unsqueeze(-1)).squeeze(-1)
        inner = (a.log_weights.exp() * kv).sum(-1)
        return c + torch.log(inner.clamp_min(torch.finfo(inner.dtype).tiny))

    def wall_mass(self, i: int, p: ParticlePreference) -> Tensor:
        """``P_i^t(W) = sum_n w_n^t m_n^t``, ``(T,)``, from the per-particle masses of agent
        ``i`` (built at first use)."""
        masses = self.wall_masses.get(i)
        if masses is None:
            masses = self.wall_masses[i] = per_particle_wall_mass(p, self.walls).detach()
        return (p.weights * masses).sum(-1)
