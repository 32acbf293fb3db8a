"""Tables of particle agents whose positions do not move (modes ``"weights"``,
``"trajectory-weights"``, ``"fixed"``), computed once per problem and reused by every
evaluation.

* Pair ``(i, j)``: the kernel table ``K (T, N_i, N_j) = exp(log k(x_n, y_m) - c_t)`` with
  ``c_t`` its per-step largest log entry, so that

  .. math:: \\log \\langle P_i^t, P_j^t \\rangle = c_t + \\log(w_i^T K_t w_j)

  is a matrix-vector product instead of a logsumexp over ``N_i N_j`` terms;
* agent ``i``: the mass of each particle's kernel inside the walls, ``(T, N_i)``, so that
  ``P_i^t(W) = sum_n w_n^t m_n^t``.

The tables depend on the particles, the collision kernel width and the walls only: a problem
started from other weights on the same particles (``CouplingProblem.with_init``) keeps them.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ergodic_dso.distributions.components import log_cross_kernel
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures.walls import Walls

__all__ = ["ParticleTables", "per_particle_wall_mass"]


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
    wall_masses : dict, ``i -> (T, N_i)`` per agent
    """

    def __init__(self, collision_width: float | None, walls: Walls | None):
        self.collision_width = collision_width
        self.walls = walls
        self.kernels: dict[tuple[int, int], tuple[Tensor, Tensor]] = {}
        self.wall_masses: dict[int, Tensor] = {}

    def kernel(
        self, i: int, j: int, a: ParticlePreference, b: ParticlePreference
    ) -> tuple[Tensor, Tensor]:
        """The table ``(K, c)`` of pair ``(i, j)`` with particles ``a`` and ``b`` (built at
        first use)."""
        table = self.kernels.get((i, j))
        if table is None:
            w = self.collision_width
            extra = 0.0 if w is None else w**2
            with torch.no_grad():  # (positions do not move: no gradient through them)
                lk = log_cross_kernel(a.components(), b.components(), extra)
                c = lk.flatten(1).amax(-1)
                # in place: fresh buffers of this size cost as much in page faults as exp
                table = self.kernels[(i, j)] = (lk.sub_(c[:, None, None]).exp_(), c)
        return table

    def log_overlap(
        self, i: int, j: int, a: ParticlePreference, b: ParticlePreference
    ) -> Tensor:
        """``log <P_i^t, P_j^t> = c_t + log(w_i^T K_t w_j)``, ``(T,)``."""
        K, c = self.kernel(i, j, a, b)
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
