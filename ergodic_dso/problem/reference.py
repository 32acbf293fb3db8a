"""The reference evaluation of a coupling problem: agent by agent and pair by pair, for every
representation (the oracle the stacked evaluations are tested against), and the
preference-level evaluations that every evaluator shares.

For agents ``i``, pairs ``(i, j)`` and steps ``t``:

* objective: ``sum_i sum_t D(P_i^t || Pbar_i^t)`` over the free agents, plus
  ``smoothness * sum_t |mu_{t+1} - 2 mu_t + mu_{t-1}|^2`` on their means;
* pairs: ``log <P_i^t, P_j^t>`` (:func:`~ergodic_dso.measures.overlaps.log_overlap`; fixed
  particles through their kernel tables, :class:`~ergodic_dso.problem.particles.ParticleTables`);
* walls: ``P_i^t(W)`` (:func:`~ergodic_dso.measures.walls.wall_mass`; zero for fixed agents);
* motion: the speed rows and the pairs and walls at the interpolated sub-steps.

The constraint vector is assembled by the problem
(:meth:`~ergodic_dso.problem.coupling.CouplingProblem.assemble_constraints`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures._boxes import box_mass_diag as _box_mass_diag
from ergodic_dso.measures._gauss2 import box_mass_chol2 as _box_mass_chol2
from ergodic_dso.measures._gauss2 import chol2 as _chol2
from ergodic_dso.measures._genz import box_mass_full as _box_mass_full
from ergodic_dso.measures.divergences import DIVERGENCES, kl_gaussian
from ergodic_dso.measures.overlaps import log_overlap
from ergodic_dso.measures.walls import wall_mass
from ergodic_dso.problem._factors import LOG_2PI
from ergodic_dso.problem.modes import FIXED_POSITION_MODES
from ergodic_dso.problem.motion import accel_rows, interpolate, speed_rows, spread_rows
from ergodic_dso.problem.state import ProblemState

if TYPE_CHECKING:
    from ergodic_dso.problem._fused2 import FusedGaussian2
    from ergodic_dso.problem.coupling import CouplingProblem

__all__ = ["VJP", "ReferenceEvaluator", "gauss_log_overlaps", "gauss_wall_masses"]

#: ``(w_obj, w_c (C,)) -> Tensor (n,)``: ``d (w_obj f(x) + w_c^T g(x)) / dx``
VJP = Callable[[float, Tensor], Tensor]


def gauss_log_overlaps(
    prefs: Sequence[GaussianPreference],
    pairs: Sequence[tuple[int, int]],
    collision_width: float | None,
) -> Tensor:
    """``log N(m_i - m_j; 0, S_i + S_j + w^2 I)`` for every pair ``(P, T)``, stacked: in 2-D
    on the entries of ``S`` (``det S = s00 s11 - s01^2``), beyond by a batched Cholesky."""
    I = [i for i, _ in pairs]
    J = [j for _, j in pairs]
    M = torch.stack([p.mean() for p in prefs])
    C = torch.stack([p.covariance() for p in prefs])
    S = C[I] + C[J]
    diff = M[I] - M[J]
    d = M.shape[-1]
    w2 = 0.0 if collision_width is None else collision_width**2
    if d == 2:
        s0, s2 = S[..., 0, 0] + w2, S[..., 1, 1] + w2
        s1 = 0.5 * (S[..., 0, 1] + S[..., 1, 0])
        dx, dy = diff.unbind(-1)
        det = s0 * s2 - s1 * s1
        quad = (s2 * dx * dx - 2.0 * s1 * dx * dy + s0 * dy * dy) / det
        return -0.5 * (2.0 * LOG_2PI + torch.log(det) + quad)
    if w2:
        S = S + w2 * torch.eye(d, dtype=S.dtype, device=S.device)
    Ls = torch.linalg.cholesky(S)
    z = torch.linalg.solve_triangular(Ls, diff.unsqueeze(-1), upper=False)
    logdet = 2.0 * torch.log(torch.diagonal(Ls, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (d * LOG_2PI + logdet + (z * z).sum((-2, -1)))


def gauss_wall_masses(problem: CouplingProblem, prefs: Sequence[GaussianPreference]) -> Tensor:
    """Stacked wall masses of Gaussian preferences ``(A, T)``: trajectory points (``"mean"``
    agents with ``trajectory_wall_std``) as exact products of CDFs, every other free agent by
    the full-covariance box mass on its own covariance (exact for diagonal ones), zero rows
    for fixed agents."""
    A, T, d = problem.A, problem.T, problem.d
    cells = problem.walls.cells
    W = torch.zeros(A, T, dtype=problem.dtype, device=problem.device)
    iso = [
        i
        for i, m in enumerate(problem.modes)
        if m == "mean" and problem.trajectory_wall_std is not None
    ]
    full = [i for i, m in enumerate(problem.modes) if m != "fixed" and i not in iso]
    rows, values = [], []
    if iso:
        M = torch.stack([prefs[i].mean() for i in iso])
        s = torch.full_like(M, problem.trajectory_wall_std**2).sqrt()
        rows += iso
        values.append(_box_mass_diag(M, s, cells))
    if full:
        M = torch.stack([prefs[i].mean() for i in full])
        C = torch.stack([prefs[i].covariance() for i in full])
        if d == 1:
            values.append(_box_mass_diag(M, C[..., 0].sqrt(), cells))
        elif d == 2:
            c01 = 0.5 * (C[..., 0, 1] + C[..., 1, 0])
            l0, l1, l2 = _chol2(C[..., 0, 0], c01, C[..., 1, 1])
            values.append(
                _box_mass_chol2(
                    M[..., 0].reshape(-1),
                    M[..., 1].reshape(-1),
                    l0.reshape(-1),
                    l1.reshape(-1),
                    l2.reshape(-1),
                    cells,
                ).view(len(full), T)
            )
        else:
            L = torch.linalg.cholesky(C)
            values.append(
                _box_mass_full(M.reshape(-1, d), L.reshape(-1, d, d), cells).view(len(full), T)
            )
        rows += full
    if not rows:
        return W
    idx = torch.tensor(rows, dtype=torch.long, device=problem.device)
    return W.index_copy(0, idx, torch.cat(values))


class ReferenceEvaluator:
    """Evaluates a :class:`~ergodic_dso.problem.coupling.CouplingProblem` agent by agent and
    pair by pair; applies to every problem.

    Its preference-level methods (:meth:`pair_log_overlaps`, :meth:`wall_masses`) take the
    stacked closed forms when every preference is Gaussian; :meth:`evaluate_loop` never does
    (it is the reference). Faster evaluators subclass it and replace :meth:`evaluate` and
    :meth:`evaluate_vjp`.
    """

    def __init__(self, problem: CouplingProblem):
        self.problem = problem

    @classmethod
    def applies(cls, problem: CouplingProblem) -> bool:
        """Whether this evaluator can evaluate ``problem`` (every problem)."""
        return True

    # -- preference level --------------------------------------------------------------
    def divergence_terms(self, prefs: Sequence[Preference]) -> Tensor:
        """``D(P_i^t || Pbar_i^t)`` for the free agents, ``(A_free, T)``."""
        pb = self.problem
        rows = []
        for i in pb.free_agents:
            p, ref = prefs[i], pb.references[i]
            if (
                pb.divergence == "kl"
                and pb.modes[i] == "mean"
                and isinstance(ref, GaussianPreference)
            ):
                rows.append(kl_gaussian(p, ref))  # type: ignore[arg-type]
            else:
                rows.append(DIVERGENCES[pb.divergence](p, ref))
        if not rows:
            return torch.zeros(0, pb.T, dtype=pb.dtype, device=pb.device)
        return torch.stack(rows)

    def objective(self, prefs: Sequence[Preference]) -> Tensor:
        """The objective ``()`` at ``prefs``: the free agents' divergences, plus the smoothness
        term ``smoothness sum_i sum_t |mu_i^{t+1} - 2 mu_i^t + mu_i^{t-1}|^2`` where it is set."""
        pb = self.problem
        obj = self.divergence_terms(prefs).sum()
        if pb.smoothness > 0:
            for i in pb.free_agents:
                mu = prefs[i].mean()
                if mu.shape[0] >= 3:
                    acc = mu[2:] - 2 * mu[1:-1] + mu[:-2]
                    obj = obj + pb.smoothness * (acc * acc).sum()
        return obj

    def pairs_met(self, prefs: Sequence[Preference]) -> list[bool]:
        """Per pair, whether it meets its bound at every step by the bounding boxes of two
        fixed particle clouds alone (:meth:`~ergodic_dso.problem.particles.ParticleTables.
        log_kernel_bounds` below the log bound), without a kernel table; ``False`` for every
        other pair (not known without evaluating it)."""
        pb = self.problem
        fixed = [self._tabled(prefs, i, j) for i, j in pb.pairs]
        pairs = [p for p, f in zip(pb.pairs, fixed, strict=True) if f]
        if not pairs:
            return [False] * len(pb.pairs)
        bound = pb.particle_tables.log_kernel_bounds(prefs, pairs)  # type: ignore[arg-type]
        lb = pb.log_bounds.stacked(pairs).double()
        met = iter((bound < lb).all(-1).tolist())
        return [next(met) if f else False for f in fixed]

    def _tabled(self, prefs: Sequence[Preference], i: int, j: int) -> bool:
        """Whether pair ``(i, j)`` is two particle clouds whose positions do not move, the
        pairs evaluated through a kernel table (:class:`~ergodic_dso.problem.particles.
        ParticleTables`)."""
        modes = self.problem.modes
        return (
            isinstance(prefs[i], ParticlePreference)
            and isinstance(prefs[j], ParticlePreference)
            and modes[i] in FIXED_POSITION_MODES
            and modes[j] in FIXED_POSITION_MODES
        )

    def pair_log_overlap(self, prefs: Sequence[Preference], i: int, j: int) -> Tensor:
        """``log <P_i^t, P_j^t>``, ``(T,)``: fixed particle pairs through their kernel
        table, others by :func:`~ergodic_dso.measures.overlaps.log_overlap`."""
        pb = self.problem
        a, b = prefs[i], prefs[j]
        if not self._tabled(prefs, i, j):
            return log_overlap(a, b, pb.collision_width)
        return pb.particle_tables.log_overlap(i, j, a, b, pb.log_bounds.get((i, j)))

    def pair_log_overlaps(self, prefs: Sequence[Preference]) -> Tensor:
        """``log <P_i^t, P_j^t>`` for every pair, ``(n_pairs, T)``: Gaussian preferences
        stacked, in closed form (:func:`gauss_log_overlaps`); others pair by pair."""
        pb = self.problem
        if pb.pairs and all(type(p) is GaussianPreference for p in prefs):
            return gauss_log_overlaps(prefs, pb.pairs, pb.collision_width)
        return self.pair_log_overlaps_loop(prefs)

    def pair_log_overlaps_loop(self, prefs: Sequence[Preference]) -> Tensor:
        """:meth:`pair_log_overlaps` pair by pair."""
        pb = self.problem
        if not pb.pairs:
            return torch.zeros(0, pb.T, dtype=pb.dtype, device=pb.device)
        return torch.stack([self.pair_log_overlap(prefs, i, j) for i, j in pb.pairs])

    def wall_masses(self, prefs: Sequence[Preference]) -> Tensor:
        """``P_i^t(W)`` for every agent, ``(A, T)`` (zeros without walls, zero rows for fixed
        agents): Gaussian preferences stacked (:func:`gauss_wall_masses`), others agent by
        agent."""
        pb = self.problem
        if pb.walls is not None and all(type(p) is GaussianPreference for p in prefs):
            return gauss_wall_masses(pb, prefs)
        return self.wall_masses_loop(prefs)

    def wall_masses_loop(self, prefs: Sequence[Preference]) -> Tensor:
        """:meth:`wall_masses` agent by agent (fixed particles through their per-particle
        masses, trajectory points as ``N(mu^t, s^2 I)``)."""
        pb = self.problem
        if pb.walls is None:
            return torch.zeros(pb.A, pb.T, dtype=pb.dtype, device=pb.device)
        rows = []
        for i, p in enumerate(prefs):
            mode = pb.modes[i]
            if mode == "fixed":
                rows.append(torch.zeros(pb.T, dtype=pb.dtype, device=pb.device))
                continue
            if isinstance(p, ParticlePreference) and mode in FIXED_POSITION_MODES:
                rows.append(pb.particle_tables.wall_mass(i, p))
            elif (
                pb.trajectory_wall_std is not None
                and isinstance(p, GaussianPreference)
                and mode in ("mean", "fixed")
            ):
                eye = torch.eye(pb.d, dtype=pb.dtype, device=pb.device)
                cov = (pb.trajectory_wall_std**2 * eye).expand(pb.T, pb.d, pb.d)
                point = GaussianPreference(p.mean(), cov, validate=False)
                rows.append(wall_mass(point, pb.walls))
            else:
                rows.append(wall_mass(p, pb.walls))
        return torch.stack(rows)

    def motion_values(self, prefs: Sequence[Preference]) -> Tensor:
        """The motion constraints ``g (R T,)`` at ``prefs`` in the order of
        :meth:`~ergodic_dso.problem.coupling.CouplingProblem.motion_rows`:
        ``|mu_i^t - mu_i^{t-1}|^2 / l_i^2 - 1`` for the speed, the acceleration rows of
        :func:`~ergodic_dso.problem.motion.accel_rows`, the spread rows of
        :func:`~ergodic_dso.problem.motion.spread_rows`, then ``log <P_i^s, P_j^s> -
        log b_ij^t`` and ``P_i^s(W) / p_wall - 1`` at the sub-steps ``s`` of the interval
        ending at step ``t`` (:func:`~ergodic_dso.problem.motion.interpolate`)."""
        pb = self.problem
        mo = pb.motion
        out = []
        agents = pb.speed_agents()
        if agents:
            M = torch.stack([prefs[i].mean() for i in agents])
            out.append(speed_rows(M, mo.start[agents], mo.max_step[agents]).flatten())
        agents = pb.accel_agents()
        if agents:
            M = torch.stack([prefs[i].mean() for i in agents])
            out.append(
                accel_rows(M, mo.start[agents], mo.last_step[agents], mo.max_turn[agents])
                .flatten()
            )
        agents = pb.spread_agents()
        if agents:
            L = torch.stack([prefs[i].cholesky for i in agents])
            out.append(spread_rows(L, pb.spread_anchor(), mo.max_spread_step[agents]).flatten())
        k = mo.substeps
        if k and (pb.pairs or pb.walls is not None):
            first_pairs, first_walls = pb.first_interval_checked()
            sub = [interpolate(p, mo.start[i], k) for i, p in enumerate(prefs)]
            if pb.pairs:
                if all(type(p) is GaussianPreference for p in sub):
                    lo = gauss_log_overlaps(sub, pb.pairs, pb.collision_width)
                else:
                    lo = torch.stack(
                        [log_overlap(sub[i], sub[j], pb.collision_width) for i, j in pb.pairs]
                    )
                lo = lo.view(len(pb.pairs), k, pb.T) - pb.substep_pair_log_bounds()
                out.append(pb.skip_first_interval(lo, first_pairs).flatten())
            if pb.walls is not None:
                W = (self.substep_walls(sub) / pb.max_wall_mass - 1.0).view(pb.A, k, pb.T)
                out.append(pb.skip_first_interval(W, first_walls).flatten())
        if not out:
            return torch.zeros(0, dtype=pb.dtype, device=pb.device)
        return torch.cat(out)

    def substep_walls(self, sub: Sequence[Preference]) -> Tensor:
        """Wall masses at the sub-steps ``(A, k T)`` (fixed agents 0; trajectory points of
        ``"mean"`` agents with ``trajectory_wall_std`` as in :meth:`wall_masses`)."""
        pb = self.problem
        rows = []
        for i, p in enumerate(sub):
            mode = pb.modes[i]
            if mode == "fixed":
                rows.append(torch.zeros(p.T, dtype=pb.dtype, device=pb.device))
            elif (
                pb.trajectory_wall_std is not None
                and isinstance(p, GaussianPreference)
                and mode == "mean"
            ):
                s = torch.full_like(p.mean(), pb.trajectory_wall_std)
                rows.append(_box_mass_diag(p.mean().unsqueeze(0), s.unsqueeze(0),
                                           pb.walls.cells)[0])
            else:
                rows.append(wall_mass(p, pb.walls))
        return torch.stack(rows)

    # -- variables level ---------------------------------------------------------------
    def evaluate_loop(self, variables: Sequence[Tensor]) -> ProblemState:
        """Objective and constraints ``g (C,)`` at ``variables``, agent by agent and pair by
        pair, for every representation."""
        pb = self.problem
        prefs = pb.preferences(variables)
        obj = self.objective(prefs)
        lo = self.pair_log_overlaps_loop(prefs) if pb.pairs else None
        W = self.wall_masses_loop(prefs) if pb.walls is not None else None
        g = pb.assemble_constraints(lo, W)
        if pb.motion is not None:
            g = torch.cat([g, pb.motion_values(prefs)])
        return ProblemState(obj, g, prefs)

    def evaluate(self, variables: Sequence[Tensor]) -> ProblemState:
        """Objective and constraints at ``variables`` (here :meth:`evaluate_loop`)."""
        return self.evaluate_loop(variables)

    def array_path(self) -> FusedGaussian2 | None:
        """The NumPy-level evaluation an array solver can iterate on, or ``None`` (here:
        none; see :meth:`~ergodic_dso.problem.coupling.CouplingProblem.array_path`)."""
        return None

    def evaluate_vjp(self, x: Tensor) -> tuple[ProblemState, VJP]:
        """Evaluate at flat variables ``x (n,)`` (the problem's own ``evaluate``) and return
        the state and its vector-Jacobian product by autograd (see
        :meth:`~ergodic_dso.problem.coupling.CouplingProblem.evaluate_vjp`)."""
        pb = self.problem
        shapes = pb.variable_shapes()
        sizes = [math.prod(sh) for sh in shapes]
        with torch.enable_grad():
            leaf = x.detach().requires_grad_(True)
            variables = [v.view(sh) for v, sh in zip(leaf.split(sizes), shapes, strict=True)]
            state = pb.evaluate(variables)

        def vjp(w_obj: float, w_c: Tensor) -> Tensor:
            outs, weights = [], []
            if state.objective.requires_grad:
                outs.append(state.objective)
                weights.append(torch.as_tensor(w_obj, dtype=x.dtype, device=x.device))
            if state.constraints.numel() and state.constraints.requires_grad:
                outs.append(state.constraints)
                weights.append(w_c.to(state.constraints))
            if not outs:
                return torch.zeros_like(x)
            (grad,) = torch.autograd.grad(outs, leaf, weights, allow_unused=True, retain_graph=True)
            return torch.zeros_like(x) if grad is None else grad

        return state, vjp
