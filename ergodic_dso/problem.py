"""The distribution space coupling problem (paper, section III), apart from any solver.

.. math::

    \\min_{P_1..P_A} \\sum_i \\sum_t D(P_i^t \\| \\bar P_i^t)
    \\quad \\text{s.t.} \\quad V_d(\\rho_{ij}) \\langle P_i^t, P_j^t \\rangle \\le p_{coll},
    \\quad P_i^t(W) \\le p_{wall}

for every step ``t``, pair ``i < j`` and agent ``i``. A :class:`CouplingProblem` knows its
variables (what is optimised, per agent), how to turn a flat list of tensors into
preferences, and how to evaluate the objective and the constraints as ``g <= 0``; it knows
nothing about how it is solved (see :mod:`ergodic_dso.solver`).

What is optimised, per agent (``optimize``):

* Gaussian agents: ``"mean+cov"`` (distribution space coupling: intent and flexibility),
  ``"mean"`` (trajectory space coupling: the spread stays at the prior's), or ``"fixed"``;
* particle agents: ``"weights"`` (log-weights of fixed prior samples), ``"weights+positions"``,
  or ``"fixed"``.

Constraint functions, all dimensionless and ``<= 0`` when met:

* pairs: ``log <P_i^t, P_j^t> - log b_ij`` (log space keeps the scale of overlaps that span
  tens of orders of magnitude);
* walls: ``P_i^t(W) / p_wall - 1``;
* aggregated (the paper's single constraint, ``aggregate=True``):
  ``(sum_{t,i<j} <P_i^t, P_j^t> / b_ij + sum_{t,i} P_i^t(W) / p_wall) / budget - 1``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import torch
from torch import Tensor

from ergodic_dso.divergences import DIVERGENCES, kl_gaussian
from ergodic_dso.preferences import (
    GaussianMixturePreference,
    GaussianPreference,
    ParticlePreference,
    Preference,
)
from ergodic_dso.safety import Walls, ball_volume, log_overlap, wall_mass

__all__ = ["CouplingProblem", "ProblemState"]

GAUSSIAN_MODES = ("mean+cov", "mean", "fixed")
PARTICLE_MODES = ("weights", "weights+positions", "fixed")


@dataclass
class ProblemState:
    """What one evaluation of the problem returns.

    Attributes
    ----------
    objective : Tensor ()
        ``sum_i sum_t D(P_i^t || Pbar_i^t)`` (+ the smoothness term).
    constraints : Tensor (C,)
        All constraint functions ``g``; met when ``g <= 0``.
    preferences : list[Preference]
    """

    objective: Tensor
    constraints: Tensor
    preferences: list[Preference]


def _per_particle_wall_mass(p: ParticlePreference, walls: Walls) -> Tensor:
    """Mass of each particle's kernel inside the walls, ``(T, N)``."""
    from ergodic_dso.safety import _box_mass_iso

    cells = walls.cells.to(dtype=p.dtype, device=p.device)
    return _box_mass_iso(p.particles, p.bandwidth.unsqueeze(-1), cells)


def _tril_raw_from_chol(chol: Tensor) -> Tensor:
    raw = torch.tril(chol, -1)
    return raw + torch.diag_embed(torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)))


def _chol_from_raw(raw: Tensor) -> Tensor:
    return torch.tril(raw, -1) + torch.diag_embed(torch.exp(torch.diagonal(raw, dim1=-2, dim2=-1)))


@dataclass
class CouplingProblem:
    """Distribution space coupling of ``A`` agents over ``T`` steps in ``d`` dimensions.

    Parameters
    ----------
    priors : sequence of Preference
        The open-space preferences ``Pbar_i``, one per agent (agent 0 is the robot).
        Gaussian, mixture or particles; all share ``T``, ``d`` and dtype.
    init : sequence of Preference, optional
        Initial preferences (the representation that is optimised). By default a Gaussian
        prior starts from itself; a mixture prior needs an ``init`` (e.g. particles from
        :meth:`ParticlePreference.from_preference`, or its moment-matched Gaussian);
        particle priors start from themselves.
    collision_probability : float or Tensor (A, A), optional
        Bound on ``V_d(rho_ij) <P_i^t, P_j^t>`` per pair (``pi rho^2 <.,.>`` in 2-D).
    radius : float or sequence (A,)
        Agent radii; the collision radius of a pair is ``rho_ij = r_i + r_j``.
    max_overlap : float, Tensor (T,) or Tensor (A, A), optional
        A raw per-step overlap bound in density units (instead of ``collision_probability``).
    walls : Walls or Tensor (R, 2, d), optional
    max_wall_mass : float
        Bound ``p_wall`` on each ``P_i^t(W)``.
    divergence : {"kl", "ergodic", "wasserstein"}
    aggregate : bool
        Use the paper's single aggregated constraint instead of per-step ones.
    budget : float, optional
        Right-hand side of the aggregated constraint, in units of the per-step bounds
        (default ``T``).
    smoothness : float
        Weight of ``sum_t |mu_{t+1} - 2 mu_t + mu_{t-1}|^2`` on every free agent's mean
        (Gaussian means, particle weighted means); 0 by default.
    optimize : sequence of str, optional
        What is optimised per agent (see the module docstring); default ``"mean+cov"`` for
        Gaussians and ``"weights"`` for particles.
    free : sequence of bool, optional
        Shortcut: ``False`` marks an agent ``"fixed"`` (prediction then planning fixes the
        human).
    collision_width : float, optional
        Width of a Gaussian collision kernel (``None``: the Dirac delta).
    trajectory_wall_std : float, optional
        For agents optimised in ``"mean"`` mode (trajectory space), evaluate the wall
        constraint on the trajectory itself, as the mass of ``N(mu^t, s^2 I)`` with this
        ``s``, instead of on the fixed-spread preference (a trajectory planner checks its
        path against the walls, not the spread it does not control).
    pairs : sequence of (i, j), optional
        The agent pairs that carry a collision constraint (default: every pair). Agents in
        independent scenes solved as one problem have no pair across scenes.
    """

    priors: Sequence[Preference]
    init: Sequence[Preference] | None = None
    collision_probability: float | Tensor | None = None
    radius: float | Sequence[float] = 0.3
    max_overlap: float | Tensor | None = None
    walls: Walls | Tensor | None = None
    max_wall_mass: float = 0.01
    divergence: str = "kl"
    aggregate: bool = False
    budget: float | None = None
    smoothness: float = 0.0
    optimize: Sequence[str] | None = None
    free: Sequence[bool] | None = None
    collision_width: float | None = None
    trajectory_wall_std: float | None = None
    pairs: Sequence[tuple[int, int]] | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        self.priors = list(self.priors)
        if not self.priors:
            raise ValueError("priors must hold at least one preference")
        for i, p in enumerate(self.priors):
            if not isinstance(p, Preference):
                raise ValueError(f"priors[{i}] must be a Preference, got {type(p).__name__}")
        p0 = self.priors[0]
        for i, p in enumerate(self.priors):
            if (p.T, p.d, p.dtype) != (p0.T, p0.d, p0.dtype):
                raise ValueError(
                    f"priors[{i}] has (T, d, dtype) = {(p.T, p.d, p.dtype)}, expected "
                    f"{(p0.T, p0.d, p0.dtype)} like priors[0]"
                )
        if self.divergence not in DIVERGENCES:
            raise ValueError(
                f"divergence must be one of {sorted(DIVERGENCES)}, got {self.divergence!r}"
            )
        A = self.A
        if self.init is None:
            init = []
            for i, p in enumerate(self.priors):
                if isinstance(p, GaussianMixturePreference):
                    raise ValueError(
                        f"priors[{i}] is a mixture: give init (particles or a Gaussian) for it"
                    )
                init.append(p)
            self.init = init
        self.init = list(self.init)
        if len(self.init) != A:
            raise ValueError(f"init must hold {A} preferences, got {len(self.init)}")
        for i, q in enumerate(self.init):
            if (q.T, q.d, q.dtype) != (p0.T, p0.d, p0.dtype):
                raise ValueError(f"init[{i}] must match the priors' (T, d, dtype)")
            if isinstance(q, GaussianMixturePreference):
                raise ValueError(f"init[{i}] must be Gaussian or particles, not a mixture")
        # What is optimised.
        modes = []
        for i, q in enumerate(self.init):
            default = "mean+cov" if isinstance(q, GaussianPreference) else "weights"
            m = default if self.optimize is None else self.optimize[i]
            if self.free is not None and not self.free[i]:
                m = "fixed"
            allowed = GAUSSIAN_MODES if isinstance(q, GaussianPreference) else PARTICLE_MODES
            if m not in allowed:
                raise ValueError(f"optimize[{i}] must be one of {allowed} for {type(q).__name__}")
            modes.append(m)
        if self.optimize is not None and len(self.optimize) != A:
            raise ValueError(f"optimize must hold {A} entries, got {len(self.optimize)}")
        if self.free is not None and len(self.free) != A:
            raise ValueError(f"free must hold {A} entries, got {len(self.free)}")
        self.modes = modes
        # Radii and pair bounds.
        r = torch.as_tensor(self.radius, dtype=torch.float64)
        if r.dim() == 0:
            r = r.expand(A)
        if r.shape != (A,) or bool((r <= 0).any()):
            raise ValueError(f"radius must be positive, one value or one per agent ({A}), got {r}")
        self.radii = r
        if self.pairs is None:
            self.pairs = [(i, j) for i in range(A) for j in range(i + 1, A)]
        else:
            pairs = []
            for pair in self.pairs:
                i, j = (int(k) for k in pair)
                if not (0 <= i < A and 0 <= j < A and i != j):
                    raise ValueError(f"pairs must hold distinct agent indices in [0, {A}), "
                                     f"got {pair}")
                pairs.append((min(i, j), max(i, j)))
            self.pairs = sorted(set(pairs))
        free = set(self.free_agents)
        if free:
            # A pair of two fixed agents is a constant, not a constraint of this problem.
            self.pairs = [(i, j) for i, j in self.pairs if i in free or j in free]
        self._log_bounds = self._pair_log_bounds()
        if self.walls is not None and not isinstance(self.walls, Walls):
            self.walls = Walls(self.walls)
        if self.walls is not None:
            if self.walls.d != self.d:
                raise ValueError(f"walls must be in d = {self.d}, got {self.walls.d}")
            if not 0 < self.max_wall_mass < 1:
                raise ValueError(f"max_wall_mass must lie in (0, 1), got {self.max_wall_mass}")
            self.walls = self.walls.to(dtype=self.dtype, device=self.device)
        if self.smoothness < 0:
            raise ValueError(f"smoothness must be non-negative, got {self.smoothness}")
        if self.budget is not None and not self.budget > 0:
            raise ValueError(f"budget must be positive, got {self.budget}")
        # Particle references: weights-only particles measure KL to their own prior samples.
        self.references = [self._reference(i) for i in range(A)]

    # -- sizes -------------------------------------------------------------------------
    @property
    def A(self) -> int:
        return len(self.priors)

    @property
    def T(self) -> int:
        return self.priors[0].T

    @property
    def d(self) -> int:
        return self.priors[0].d

    @property
    def dtype(self) -> torch.dtype:
        return self.priors[0].dtype

    @property
    def device(self) -> torch.device:
        return self.priors[0].device

    @property
    def free_agents(self) -> list[int]:
        return [i for i, m in enumerate(self.modes) if m != "fixed"]

    # -- set-up ------------------------------------------------------------------------
    def _pair_log_bounds(self) -> dict[tuple[int, int], Tensor]:
        T, A = self.T, self.A
        if self.collision_probability is not None and self.max_overlap is not None:
            raise ValueError("give collision_probability or max_overlap, not both")
        out: dict[tuple[int, int], Tensor] = {}
        if not self.pairs:
            return out
        if self.collision_probability is None and self.max_overlap is None:
            raise ValueError(
                "a problem with two or more agents needs collision_probability or max_overlap"
            )
        for i, j in self.pairs:
            if self.collision_probability is not None:
                p = torch.as_tensor(self.collision_probability, dtype=torch.float64)
                pij = p[i, j] if p.dim() == 2 else p
                if pij.dim() != 0 or not 0 < float(pij) < 1:
                    raise ValueError(
                        "collision_probability must lie in (0, 1) (one value or an (A, A) "
                        f"matrix); got {pij.tolist()} for pair ({i}, {j})"
                    )
                rho = float(self.radii[i] + self.radii[j])
                b = torch.full((T,), float(pij) / ball_volume(rho, self.d), dtype=torch.float64)
            else:
                m = torch.as_tensor(self.max_overlap, dtype=torch.float64)
                if m.dim() == 2 and m.shape == (A, A):
                    m = m[i, j]
                b = m.expand(T) if m.dim() == 0 else m
                if b.shape != (T,) or bool((b <= 0).any()) or not bool(torch.isfinite(b).all()):
                    raise ValueError(
                        "max_overlap must be positive and finite: one value, (T,) or (A, A)"
                    )
            out[(i, j)] = torch.log(b).to(dtype=self.dtype, device=self.device)
        return out

    def _reference(self, i: int) -> Preference:
        prior, q = self.priors[i], self.init[i]
        if isinstance(q, ParticlePreference) and not isinstance(prior, ParticlePreference):
            # Weighted prior samples: KL to the uniformly weighted samples is the
            # importance-weight estimate of KL to the prior.
            return ParticlePreference(q.particles, None, q.bandwidth, validate=False)
        return prior

    def bound(self, i: int, j: int) -> Tensor:
        """The overlap bound ``b_ij`` per step in density units, ``(T,)``."""
        return self._log_bounds[(min(i, j), max(i, j))].exp()

    # -- variables ---------------------------------------------------------------------
    def variables(self, prefs: Sequence[Preference] | None = None) -> list[Tensor]:
        """Unconstrained variables (fresh leaf tensors) for the free agents.

        Gaussian ``"mean+cov"``: mean ``(T, d)`` and the log-diagonal Cholesky factor
        ``(T, d, d)``; ``"mean"``: the mean; particles ``"weights"``: log-weights ``(T, N)``;
        ``"weights+positions"``: log-weights and positions ``(T, N, d)``.
        """
        prefs = list(self.init if prefs is None else prefs)
        out: list[Tensor] = []
        for i in self.free_agents:
            q, m = prefs[i], self.modes[i]
            if isinstance(q, GaussianPreference):
                out.append(q.mean().detach().clone())
                if m == "mean+cov":
                    out.append(_tril_raw_from_chol(q.cholesky.detach()).clone())
            elif isinstance(q, ParticlePreference):
                out.append(q.log_weights.detach().clone())
                if m == "weights+positions":
                    out.append(q.particles.detach().clone())
            else:
                raise ValueError(f"preference {i} must be Gaussian or particles to be optimised")
        return [v.requires_grad_(True) for v in out]

    def preferences(self, variables: Sequence[Tensor]) -> list[Preference]:
        """The agents' preferences for these variables (fixed agents from ``init``)."""
        it = iter(variables)
        prefs: list[Preference] = []
        for i, q in enumerate(self.init):
            m = self.modes[i]
            if m == "fixed":
                prefs.append(q)
            elif isinstance(q, GaussianPreference):
                mean = next(it)
                if m == "mean+cov":
                    prefs.append(GaussianPreference.from_cholesky(mean, _chol_from_raw(next(it))))
                else:
                    # Trajectory space: the spread stays the prior's (not the warm start's).
                    fixed = self.priors[i] if isinstance(self.priors[i], GaussianPreference) else q
                    prefs.append(
                        GaussianPreference(
                            mean, fixed.covariance(), validate=False, _chol=fixed.cholesky
                        )
                    )
            else:
                assert isinstance(q, ParticlePreference)
                lw = next(it)
                lw = lw - torch.logsumexp(lw, -1, keepdim=True)
                x = next(it) if m == "weights+positions" else q.particles
                prefs.append(ParticlePreference(x, lw, q.bandwidth, validate=False))
        return prefs

    # -- evaluation --------------------------------------------------------------------
    def divergence_terms(self, prefs: Sequence[Preference]) -> Tensor:
        """``D(P_i^t || Pbar_i^t)`` for the free agents, ``(A_free, T)``."""
        rows = []
        for i in self.free_agents:
            p, ref = prefs[i], self.references[i]
            if (
                self.divergence == "kl"
                and self.modes[i] == "mean"
                and isinstance(ref, GaussianPreference)
            ):
                rows.append(kl_gaussian(p, ref))  # type: ignore[arg-type]
            else:
                rows.append(DIVERGENCES[self.divergence](p, ref))
        if not rows:
            return torch.zeros(0, self.T, dtype=self.dtype, device=self.device)
        return torch.stack(rows)

    def _log_pair_overlap(self, prefs: Sequence[Preference], i: int, j: int) -> Tensor:
        a, b = prefs[i], prefs[j]
        fixed_pos = (
            isinstance(a, ParticlePreference)
            and isinstance(b, ParticlePreference)
            and self.modes[i] in ("weights", "fixed")
            and self.modes[j] in ("weights", "fixed")
        )
        if not fixed_pos:
            return log_overlap(a, b, self.collision_width)
        # Positions do not move: the kernel matrix is computed once and reused, scaled by
        # its per-step maximum c_t so that log <P_i, P_j> = c_t + log(w^T exp(logK - c_t) v)
        # is a matrix-vector product instead of a logsumexp over N^2 terms.
        key = ("K", i, j)
        if key not in self._cache:
            from ergodic_dso.preferences import log_cross_kernel

            extra = 0.0 if self.collision_width is None else self.collision_width**2
            lk = log_cross_kernel(a.components(), b.components(), extra).detach()
            c = lk.flatten(1).amax(-1)
            self._cache[key] = (torch.exp(lk - c[:, None, None]), c)
        K, c = self._cache[key]
        kv = (K @ b.log_weights.exp().unsqueeze(-1)).squeeze(-1)
        inner = (a.log_weights.exp() * kv).sum(-1)
        return c + torch.log(inner.clamp_min(torch.finfo(inner.dtype).tiny))

    def pair_log_overlaps(self, prefs: Sequence[Preference]) -> Tensor:
        """``log <P_i^t, P_j^t>`` for every pair, ``(n_pairs, T)``."""
        if not self.pairs:
            return torch.zeros(0, self.T, dtype=self.dtype, device=self.device)
        return torch.stack([self._log_pair_overlap(prefs, i, j) for i, j in self.pairs])

    def wall_masses(self, prefs: Sequence[Preference]) -> Tensor:
        """``P_i^t(W)`` for every agent, ``(A, T)`` (zeros without walls).

        A fixed agent's row is zero: it is not planned, so its wall mass is not a constraint
        of this problem (a predicted person whose prior grazes a wall must not make the
        robot's problem infeasible).
        """
        if self.walls is None:
            return torch.zeros(self.A, self.T, dtype=self.dtype, device=self.device)
        rows = []
        for i, p in enumerate(prefs):
            mode = self.modes[i]
            if mode == "fixed":
                rows.append(torch.zeros(self.T, dtype=self.dtype, device=self.device))
                continue
            if isinstance(p, ParticlePreference) and mode in ("weights", "fixed"):
                # Fixed particles: the mass of each particle's kernel is computed once.
                key = ("wall", i)
                if key not in self._cache:
                    self._cache[key] = _per_particle_wall_mass(p, self.walls).detach()
                rows.append((p.weights * self._cache[key]).sum(-1))
            elif (
                self.trajectory_wall_std is not None
                and isinstance(p, GaussianPreference)
                and mode in ("mean", "fixed")
            ):
                eye = torch.eye(self.d, dtype=self.dtype, device=self.device)
                cov = (self.trajectory_wall_std**2 * eye).expand(self.T, self.d, self.d)
                point = GaussianPreference(p.mean(), cov, validate=False)
                rows.append(wall_mass(point, self.walls))
            else:
                rows.append(wall_mass(p, self.walls))
        return torch.stack(rows)

    def evaluate(self, variables: Sequence[Tensor]) -> ProblemState:
        """Objective and constraint functions ``g (C,)`` at ``variables``."""
        prefs = self.preferences(variables)
        obj = self.divergence_terms(prefs).sum()
        if self.smoothness > 0:
            for i in self.free_agents:
                mu = prefs[i].mean()
                if mu.shape[0] >= 3:
                    acc = mu[2:] - 2 * mu[1:-1] + mu[:-2]
                    obj = obj + self.smoothness * (acc * acc).sum()
        g = self.constraint_values(prefs)
        return ProblemState(obj, g, prefs)

    def constraint_values(self, prefs: Sequence[Preference]) -> Tensor:
        """All constraint functions, ``(C,)``: pairs x steps, then agents x steps (walls);
        a single value with ``aggregate``."""
        empty = torch.zeros(0, dtype=self.dtype, device=self.device)
        pair_g = empty
        if self.pairs:
            lb = torch.stack([self._log_bounds[p] for p in self.pairs])
            pair_g = (self.pair_log_overlaps(prefs) - lb).flatten()
        wall_ratio = empty
        if self.walls is not None:
            wall_ratio = (self.wall_masses(prefs) / self.max_wall_mass).flatten()
        if not self.aggregate:
            return torch.cat([pair_g, wall_ratio - 1.0])
        if not (self.pairs or self.walls is not None):
            return empty
        budget = float(self.T if self.budget is None else self.budget)
        total = torch.exp(pair_g).sum() + wall_ratio.sum()
        return (total / budget - 1.0).reshape(1)

    def violation_report(self, prefs: Sequence[Preference]) -> dict[str, Tensor]:
        """Relative violations ``max(value / bound - 1, 0)`` per constraint family.

        Returns a dict with ``"overlap"`` ``(n_pairs, T)`` (ratio of the overlap to its
        bound, minus one, floored at 0), ``"wall"`` ``(A, T)`` and, with ``aggregate``,
        ``"aggregate"`` ``(1,)``.
        """
        with torch.no_grad():
            out: dict[str, Tensor] = {}
            if self.pairs:
                lo = self.pair_log_overlaps(prefs)
                lb = torch.stack([self._log_bounds[p] for p in self.pairs])
                out["overlap"] = (torch.exp(lo - lb) - 1.0).clamp_min(0.0)
            if self.walls is not None:
                out["wall"] = (self.wall_masses(prefs) / self.max_wall_mass - 1.0).clamp_min(0.0)
            if self.aggregate:
                out["aggregate"] = self.constraint_values(prefs).clamp_min(0.0)
            return out

    def with_init(self, init: Sequence[Preference]) -> CouplingProblem:
        """The same problem started from other preferences.

        Cached kernel matrices are kept when every particle agent keeps its particles.
        """
        kwargs = {f.name: getattr(self, f.name) for f in fields(self) if f.init}
        kwargs["init"] = init
        new = CouplingProblem(**kwargs)
        same = all(
            not isinstance(a, ParticlePreference)
            or (isinstance(b, ParticlePreference) and a.particles is b.particles)
            for a, b in zip(self.init, new.init, strict=True)
        )
        if same:
            new._cache = self._cache
        new.references = self.references if same else new.references
        return new
