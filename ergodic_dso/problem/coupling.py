"""The distribution space coupling problem (paper, section III), apart from any solver.

.. math::

    \\min_{P_1..P_A} \\sum_i \\sum_t D(P_i^t \\| \\bar P_i^t)
    \\quad \\text{s.t.} \\quad V_d(\\rho_{ij}) \\langle P_i^t, P_j^t \\rangle \\le p_{coll},
    \\quad P_i^t(W) \\le p_{wall}

for every step ``t``, pair ``i < j`` and agent ``i``. A :class:`CouplingProblem` knows its
variables (what is optimised, per agent: :mod:`ergodic_dso.problem.modes`), how to turn a
flat list of tensors into preferences, and the layout of its constraints ``g <= 0``; it knows
nothing about how it is solved (see :mod:`ergodic_dso.solvers.al`). Its evaluation is done by
an evaluator built from it at first use (:func:`~ergodic_dso.problem.evaluators.evaluator_for`:
:class:`~ergodic_dso.problem.gaussian.GaussianEvaluator` when every agent starts Gaussian,
otherwise :class:`~ergodic_dso.problem.reference.ReferenceEvaluator`).

Constraint functions, all dimensionless and ``<= 0`` when met:

* pairs: ``log <P_i^t, P_j^t> - log b_ij`` (log space keeps the scale of overlaps that span
  tens of orders of magnitude);
* walls: ``P_i^t(W) / p_wall - 1``;
* aggregated (the paper's single constraint, ``aggregate=True``), in log form:
  ``log(sum_{t,i<j} <P_i^t, P_j^t> / b_ij + sum_{t,i} P_i^t(W) / p_wall) - log budget``
  (:mod:`ergodic_dso.problem._aggregate`: a log-sum-exp, so that ratios of a tight bound,
  ``1e-300`` against overlaps of ``1e-30``, do not overflow);
* with ``motion`` (:class:`~ergodic_dso.problem.motion.Motion`, plans that are motions), after
  those: the speed of every free agent's intent, then the pairs and the walls at the
  interpolated sub-steps (rows of ``T`` each, see :mod:`ergodic_dso.problem.motion`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from ergodic_dso._validation import check_real
from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures.divergences import DIVERGENCES
from ergodic_dso.measures.overlaps import ball_volume
from ergodic_dso.measures.walls import Walls
from ergodic_dso.problem._aggregate import log_total
from ergodic_dso.problem._factors import chol_from_raw, raw_from_chol
from ergodic_dso.problem._fused2 import FusedGaussian2
from ergodic_dso.problem.evaluators import evaluator_for
from ergodic_dso.problem.gaussian import GaussianEvaluator
from ergodic_dso.problem.modes import GAUSSIAN_MODES, PARTICLE_MODES
from ergodic_dso.problem.motion import Motion
from ergodic_dso.problem.particles import ParticleTables
from ergodic_dso.problem.reference import VJP, ReferenceEvaluator
from ergodic_dso.problem.state import ProblemState

__all__ = ["CouplingProblem", "LogBounds", "ProblemState"]


class LogBounds(dict):
    """The pairs' log overlap bounds ``log b_ij``, ``(i, j) -> Tensor (T,)``, with their
    stack ``(P, T)`` over a list of pairs (stacked again when an entry is replaced)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._stack: tuple | None = None

    def stacked(self, pairs: Sequence[tuple[int, int]]) -> Tensor:
        """``torch.stack([self[p] for p in pairs])``, ``(P, T)``."""
        tensors = tuple(self[p] for p in pairs)
        held = self._stack
        if held is None or len(held[0]) != len(tensors) or any(
            a is not b for a, b in zip(held[0], tensors, strict=True)
        ):
            held = self._stack = (tensors, torch.stack(tensors))
        return held[1]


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
        What is optimised per agent (:mod:`ergodic_dso.problem.modes`); default ``"mean+cov"`` for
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
    motion : Motion, optional
        Temporal coupling (:mod:`ergodic_dso.problem.motion`): every free agent's intent moves at
        most ``motion.max_step`` per step from ``motion.start`` (and, with
        ``motion.max_turn``, changes its step by at most that much per step), and the pair
        and wall constraints also hold at ``motion.substeps`` interpolated instants per step.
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
    motion: Motion | None = None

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
        self.init = self._checked_init()
        self.modes = self._resolved_modes()
        A = self.A
        # Radii and pair bounds.
        r = torch.as_tensor(self.radius, dtype=torch.float64)
        if r.dim() == 0:
            r = r.expand(A)
        if r.shape != (A,) or not bool(((r > 0) & torch.isfinite(r)).all()):
            raise ValueError(
                f"radius must be positive and finite, one value or one per agent ({A}), got "
                f"{r.tolist()}"
            )
        self.radii = r
        self.pairs = self._resolved_pairs()
        self._log_bounds = self._pair_log_bounds()
        if self.walls is not None and not isinstance(self.walls, Walls):
            self.walls = Walls(self.walls)
        if self.walls is not None:
            if self.walls.d != self.d:
                raise ValueError(f"walls must be in d = {self.d}, got {self.walls.d}")
            if not 0 < self.max_wall_mass < 1:
                raise ValueError(f"max_wall_mass must lie in (0, 1), got {self.max_wall_mass}")
            self.walls = self.walls.to(dtype=self.dtype, device=self.device)
        if not (math.isfinite(self.smoothness) and self.smoothness >= 0):
            raise ValueError(f"smoothness must be finite and >= 0, got {self.smoothness}")
        if self.collision_width is not None and not (
            math.isfinite(self.collision_width) and self.collision_width > 0
        ):
            raise ValueError(
                f"collision_width must be None (the Dirac kernel) or a finite width > 0, got "
                f"{self.collision_width}"
            )
        if self.budget is not None:
            check_real("budget", self.budget, low=0.0, low_open=True)
        if self.motion is not None:
            if not isinstance(self.motion, Motion):
                raise TypeError(f"motion must be a Motion, got {type(self.motion).__name__}")
            self.motion = self.motion.checked(A, self.d, self.dtype, self.device)
        # Particle references: weights-only particles measure KL to their own prior samples.
        self.references = [self._reference(i) for i in range(A)]
        # The fixed particles' kernel tables and wall masses (shared by with_init).
        self.particle_tables = ParticleTables(self.collision_width, self.walls)
        # The evaluator, built at first use (see the evaluator property).
        self._evaluator: ReferenceEvaluator | None = None
        self._shapes = self._variable_shapes()
        self._log_row_mask: Tensor | None = None  # log_rows(), at first use

    def _checked_init(self) -> list[Preference]:
        """``init`` (by default the priors), checked against the priors."""
        A, p0 = self.A, self.priors[0]
        init = self.init
        if init is None:
            init = []
            for i, p in enumerate(self.priors):
                if isinstance(p, GaussianMixturePreference):
                    raise ValueError(
                        f"priors[{i}] is a mixture: give init (particles or a Gaussian) for it"
                    )
                init.append(p)
        init = list(init)
        if len(init) != A:
            raise ValueError(f"init must hold {A} preferences, got {len(init)}")
        for i, q in enumerate(init):
            if (q.T, q.d, q.dtype) != (p0.T, p0.d, p0.dtype):
                raise ValueError(f"init[{i}] must match the priors' (T, d, dtype)")
            if isinstance(q, GaussianMixturePreference):
                raise ValueError(f"init[{i}] must be Gaussian or particles, not a mixture")
        return init

    def _resolved_modes(self) -> list[str]:
        """What is optimised per agent (``optimize`` and ``free`` on the kinds of ``init``)."""
        A = self.A
        if self.optimize is not None and len(self.optimize) != A:
            raise ValueError(f"optimize must hold {A} entries, got {len(self.optimize)}")
        if self.free is not None and len(self.free) != A:
            raise ValueError(f"free must hold {A} entries, got {len(self.free)}")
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
        return modes

    def _resolved_pairs(self) -> list[tuple[int, int]]:
        """The constrained pairs ``(i, j)``, ``i < j``, sorted (``pairs``, by default every
        pair), without the pairs of two fixed agents."""
        A = self.A
        if self.pairs is None:
            pairs = [(i, j) for i in range(A) for j in range(i + 1, A)]
        else:
            given = []
            for pair in self.pairs:
                if len(pair) != 2:
                    raise ValueError(f"pairs must hold (i, j) index pairs, got {pair!r}")
                i, j = (int(k) for k in pair)
                if not (0 <= i < A and 0 <= j < A and i != j):
                    raise ValueError(f"pairs must hold distinct agent indices in [0, {A}), "
                                     f"got {pair}")
                given.append((min(i, j), max(i, j)))
            pairs = sorted(set(given))
        free = set(self.free_agents)
        if free:
            # A pair of two fixed agents is a constant, not a constraint of this problem.
            pairs = [(i, j) for i, j in pairs if i in free or j in free]
        return pairs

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
    def _pair_log_bounds(self) -> LogBounds:
        T, A = self.T, self.A
        if self.collision_probability is not None and self.max_overlap is not None:
            raise ValueError("give collision_probability or max_overlap, not both")
        out = LogBounds()
        if not self.pairs:
            return out
        if self.collision_probability is None and self.max_overlap is None:
            raise ValueError(
                "a problem with two or more agents needs collision_probability or max_overlap"
            )
        if self.collision_probability is not None:
            p = torch.as_tensor(self.collision_probability, dtype=torch.float64)
            if p.dim() != 0 and p.shape != (A, A):
                raise ValueError(
                    f"collision_probability must be one value or an (A, A) = ({A}, {A}) matrix, "
                    f"got shape {tuple(p.shape)}"
                )
        # pairs of one probability and one contact distance share their bound (most pairs of
        # a crowd do: one tensor, not one per pair)
        shared: dict[tuple[float, float], Tensor] = {}
        for i, j in self.pairs:
            if self.collision_probability is not None:
                pij = p[i, j] if p.dim() == 2 else p
                if pij.dim() != 0 or not 0 < float(pij) < 1:
                    raise ValueError(
                        "collision_probability must lie in (0, 1) (one value or an (A, A) "
                        f"matrix); got {pij.tolist()} for pair ({i}, {j})"
                    )
                key = (float(pij), float(self.radii[i] + self.radii[j]))
                if key not in shared:
                    b = torch.full((T,), key[0] / ball_volume(key[1], self.d), dtype=torch.float64)
                    shared[key] = torch.log(b).to(dtype=self.dtype, device=self.device)
                out[(i, j)] = shared[key]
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
        ``"trajectory-weights"``: log-weights ``(N,)``; ``"weights+positions"``: log-weights
        and positions ``(T, N, d)``.
        """
        prefs = list(self.init if prefs is None else prefs)
        out: list[Tensor] = []
        for i in self.free_agents:
            q, m = prefs[i], self.modes[i]
            if isinstance(q, GaussianPreference):
                out.append(q.mean().detach().clone())
                if m == "mean+cov":
                    out.append(raw_from_chol(q.cholesky.detach()).clone())
            elif isinstance(q, ParticlePreference):
                if m == "trajectory-weights":
                    lw = q.log_weights.detach()
                    if q.T > 1 and not bool((lw == lw[:1]).all()):
                        raise ValueError(
                            f"init[{i}] must have the same weights at every step for "
                            "optimize='trajectory-weights'"
                        )
                    out.append(lw[0].clone())
                    continue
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
                    prefs.append(GaussianPreference.from_cholesky(mean, chol_from_raw(next(it))))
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
                if m == "trajectory-weights":
                    lw = lw.expand(q.T, -1)
                x = next(it) if m == "weights+positions" else q.particles
                prefs.append(ParticlePreference(x, lw, q.bandwidth, validate=False))
        return prefs


    def variable_shapes(self) -> list[torch.Size]:
        """Shapes of the tensors :meth:`variables` returns, in order (without building them)."""
        return self._shapes

    def _variable_shapes(self) -> list[torch.Size]:
        out: list[torch.Size] = []
        T, d = self.T, self.d
        for i in self.free_agents:
            q, m = self.init[i], self.modes[i]
            if isinstance(q, GaussianPreference):
                out.append(torch.Size((T, d)))
                if m == "mean+cov":
                    out.append(torch.Size((T, d, d)))
            elif m == "trajectory-weights":
                out.append(torch.Size((q.N,)))
            else:
                out.append(torch.Size((T, q.N)))
                if m == "weights+positions":
                    out.append(torch.Size((T, q.N, d)))
        return out

    # -- evaluation (by the evaluator) -------------------------------------------------
    @property
    def evaluator(self) -> ReferenceEvaluator:
        """The evaluator of this problem, the fastest that applies (built at first use by
        :func:`~ergodic_dso.problem.evaluators.evaluator_for`)."""
        if self._evaluator is None:
            self._evaluator = evaluator_for(self)
        return self._evaluator

    @property
    def gaussian_stacked(self) -> bool:
        """Whether :meth:`evaluate` takes the stacked all-Gaussian path (every agent's
        ``init`` Gaussian)."""
        return isinstance(self.evaluator, GaussianEvaluator)

    def evaluate(self, variables: Sequence[Tensor]) -> ProblemState:
        """Objective and constraint functions ``g (C,)`` at ``variables``.

        All-Gaussian problems are evaluated stacked
        (:class:`~ergodic_dso.problem.gaussian.GaussianEvaluator`: every agent at once as
        ``(A, T, ...)`` tensors, every pair as ``(P, T, ...)``, closed forms for ``d = 2``);
        other problems agent by agent (:meth:`evaluate_loop`). Both give the same numbers up
        to round-off.
        """
        return self.evaluator.evaluate(variables)

    def evaluate_loop(self, variables: Sequence[Tensor]) -> ProblemState:
        """:meth:`evaluate` agent by agent and pair by pair, for every representation (the
        reference the stacked Gaussian evaluation is tested against)."""
        return self.evaluator.evaluate_loop(variables)

    def evaluate_vjp(self, x: Tensor) -> tuple[ProblemState, VJP]:
        """Evaluate at flat variables and return a vector-Jacobian product.

        Parameters
        ----------
        x : Tensor (n,)
            The variables of :meth:`variables`, flattened and concatenated.

        Returns
        -------
        state : ProblemState
            As :meth:`evaluate` (its tensors may carry an autograd graph; use their values).
        vjp : callable ``(w_obj, w_c (C,)) -> Tensor (n,)``
            ``d (w_obj f(x) + w_c^T g(x)) / dx``, once per evaluation.

        2-D all-Gaussian problems with the KL divergence use the written-out derivatives of
        the stacked evaluation (no autograd graph); every other problem autograd.
        """
        return self.evaluator.evaluate_vjp(x)

    def array_path(self) -> FusedGaussian2 | None:
        """The evaluation of this problem on NumPy arrays, for a solver that iterates on
        them (``solve(method="al")`` does): the fused sweeps of a 2-D Gaussian problem with
        the KL, float64 on the CPU, with numba installed
        (:meth:`~ergodic_dso.problem._fused2.FusedGaussian2.evaluate_array`, the same
        numbers as :meth:`evaluate_vjp`); ``None`` for every other problem."""
        return self.evaluator.array_path()

    def divergence_terms(self, prefs: Sequence[Preference]) -> Tensor:
        """``D(P_i^t || Pbar_i^t)`` for the free agents, ``(A_free, T)``."""
        return self.evaluator.divergence_terms(prefs)

    def pair_log_overlaps(self, prefs: Sequence[Preference]) -> Tensor:
        """``log <P_i^t, P_j^t>`` for every pair, ``(n_pairs, T)``.

        Gaussian preferences are evaluated stacked, in closed form; others pair by pair.
        """
        return self.evaluator.pair_log_overlaps(prefs)

    def wall_masses(self, prefs: Sequence[Preference]) -> Tensor:
        """``P_i^t(W)`` for every agent, ``(A, T)`` (zeros without walls).

        A fixed agent's row is zero: it is not planned, so its wall mass is not a constraint
        of this problem (a predicted person whose prior grazes a wall must not make the
        robot's problem infeasible). Gaussian preferences are evaluated stacked, others agent
        by agent.
        """
        return self.evaluator.wall_masses(prefs)

    def motion_values(self, prefs: Sequence[Preference]) -> Tensor:
        """The motion constraints ``g (R T,)`` at ``prefs`` in the order of
        :meth:`motion_rows`: ``|mu_i^t - mu_i^{t-1}|^2 / l_i^2 - 1`` for the speed, the
        acceleration rows of :func:`~ergodic_dso.problem.motion.accel_rows`, then
        ``log <P_i^s, P_j^s> - log b_ij^t`` and ``P_i^s(W) / p_wall - 1`` at the sub-steps
        ``s`` of the interval ending at step ``t``
        (:func:`~ergodic_dso.problem.motion.interpolate`).
        """
        return self.evaluator.motion_values(prefs)

    def constraint_values(self, prefs: Sequence[Preference]) -> Tensor:
        """All constraint functions, ``(C,)``: pairs x steps, then agents x steps (walls);
        a single value with ``aggregate``."""
        lo = self.pair_log_overlaps(prefs) if self.pairs else None
        W = self.wall_masses(prefs) if self.walls is not None else None
        g = self.assemble_constraints(lo, W)
        if self.motion is not None:
            g = torch.cat([g, self.motion_values(prefs)])
        return g

    def violation_report(self, prefs: Sequence[Preference]) -> dict[str, Tensor]:
        """Relative violations ``max(value / bound - 1, 0)`` per constraint family.

        Returns a dict with ``"overlap"`` ``(n_pairs, T)`` (ratio of the overlap to its
        bound, minus one, floored at 0), ``"wall"`` ``(A, T)`` and, with ``aggregate``,
        ``"aggregate"`` ``(1,)``.
        """
        with torch.no_grad():
            out: dict[str, Tensor] = {}
            if self.pairs:
                lb = torch.stack([self._log_bounds[p] for p in self.pairs])
                out["overlap"] = (torch.exp(self._report_log_overlaps(prefs, lb) - lb) - 1.0
                                  ).clamp_min(0.0)  # fmt: skip
            if self.walls is not None:
                out["wall"] = (self.wall_masses(prefs) / self.max_wall_mass - 1.0).clamp_min(0.0)
            if self.aggregate:
                out["aggregate"] = torch.expm1(self.constraint_values(prefs)[:1]).clamp_min(0.0)
            if self.motion is not None:
                gm = self.motion_values(prefs)
                off = 0
                for name, n in self.motion_rows():
                    rows = gm[off : off + n * self.T].view(n, self.T)
                    off += n * self.T
                    rel = torch.expm1(rows) if name == "substep_overlap" else rows
                    out[name] = rel.clamp_min(0.0)
            return out

    def _report_log_overlaps(self, prefs: Sequence[Preference], lb: Tensor) -> Tensor:
        """The pairs' log overlaps ``(P, T)`` for :meth:`violation_report`; a pair of fixed
        particle clouds whose bounding boxes alone keep it below its bound at every step
        (``evaluator.pairs_met``) gets ``lb - 1`` instead, without its kernel table: its
        reported violation, 0, is exact either way (the other rows are evaluated as
        :meth:`evaluate` does)."""
        ev = self.evaluator
        met = ev.pairs_met(prefs)
        if not any(met):
            return ev.pair_log_overlaps(prefs)
        rows = [
            lb[n] - 1.0 if met[n] else ev.pair_log_overlap(prefs, i, j)
            for n, (i, j) in enumerate(self.pairs)
        ]
        return torch.stack(rows)

    def agent_rows(self, agent: int) -> dict[str, list[int]]:
        """The rows of each family of :meth:`violation_report` that involve ``agent``:
        its pairs of ``"overlap"`` (``(P, T)``), its row of ``"wall"`` (``(A, T)``), its row
        of ``"speed"`` (one per agent of :meth:`speed_agents`), of ``"accel"`` (one per
        agent of :meth:`accel_agents`, listed where there are any), and its rows of
        ``"substep_overlap"`` and ``"substep_wall"`` (``(k P, T)`` and ``(k A, T)``, pair-
        and agent-major: pair ``p``'s sub-steps are rows ``p k .. p k + k - 1``). An
        ``"aggregate"`` row involves every agent and is not listed."""
        k = self.motion.substeps if self.motion is not None else 0
        pairs = [n for n, (i, j) in enumerate(self.pairs) if agent in (i, j)]
        rows = {
            "overlap": pairs,
            "wall": [agent],
            "speed": [n for n, a in enumerate(self.speed_agents()) if a == agent]
            if self.motion is not None else [],
            "substep_overlap": [p * k + s for p in pairs for s in range(k)],
            "substep_wall": list(range(agent * k, agent * k + k)),
        }
        if self.motion is not None and self.accel_agents():
            rows["accel"] = [n for n, a in enumerate(self.accel_agents()) if a == agent]
        if self.motion is not None and self.spread_agents():
            rows["spread"] = [n for n, a in enumerate(self.spread_agents()) if a == agent]
        return rows

    # -- constraint layout -------------------------------------------------------------
    @property
    def log_bounds(self) -> LogBounds:
        """The log bound of every pair, ``{(i, j): (T,)}`` (``log b_ij^t``, in density units);
        :func:`~ergodic_dso.solvers.batched.merge_problems` writes per-step entries into it."""
        return self._log_bounds

    def pair_log_bounds(self) -> Tensor:
        """The pairs' log bounds ``(P, T)``, stacked once (read at first use: merge_problems
        writes per-step bounds after construction)."""
        return self._log_bounds.stacked(self.pairs)

    def assemble_constraints(self, lo: Tensor | None, W: Tensor | None) -> Tensor:
        """Constraint vector from log-overlaps ``lo (P, T)`` and wall masses ``W (A, T)``:
        pairs x steps, then agents x steps; a single value with ``aggregate``, ``log(sum_k
        exp(lo_k - log b_k) + sum W / p_wall) - log budget`` (a log-sum-exp:
        :func:`~ergodic_dso.problem._aggregate.log_total`)."""
        empty = torch.zeros(0, dtype=self.dtype, device=self.device)
        pair_g = empty if lo is None else (lo - self.pair_log_bounds()).flatten()
        wall_ratio = empty if W is None else (W / self.max_wall_mass).flatten()
        if not self.aggregate:
            if lo is None:
                return wall_ratio - 1.0
            if W is None:
                return pair_g
            return torch.cat([pair_g, wall_ratio - 1.0])
        if lo is None and W is None:
            return empty
        budget = float(self.T if self.budget is None else self.budget)
        log_sum, _, _ = log_total(
            None if lo is None else pair_g, None if W is None else wall_ratio
        )
        return (log_sum - math.log(budget)).reshape(1)

    def motion_rows(self) -> list[tuple[str, int]]:
        """The motion constraints' families and their numbers of rows of ``T``, in order:
        ``("speed", F)`` (free agents with a finite step bound), ``("accel", F_a)`` (free
        agents with a finite ``motion.max_turn``), ``("spread", F_s)``
        (:meth:`spread_agents`), ``("substep_overlap", k P)``,
        ``("substep_wall", k A)`` (with walls); empty without ``motion``."""
        if self.motion is None:
            return []
        k = self.motion.substeps
        rows = [("speed", len(self.speed_agents())), ("accel", len(self.accel_agents())),
                ("spread", len(self.spread_agents()))]
        if k and self.pairs:
            rows.append(("substep_overlap", k * len(self.pairs)))
        if k and self.walls is not None:
            rows.append(("substep_wall", k * self.A))
        return [r for r in rows if r[1]]

    def speed_agents(self) -> list[int]:
        """The free agents with a finite step bound (``motion.max_step``)."""
        steps = self.motion.max_step
        return [i for i in self.free_agents if bool(torch.isfinite(steps[i]))]

    def spread_agents(self) -> list[int]:
        """The agents whose covariance is optimised (``"mean+cov"``) with a finite spread
        bound (``motion.max_spread_step``)."""
        bounds = self.motion.max_spread_step
        if bounds is None:
            return []
        return [i for i in self.free_agents
                if self.modes[i] == "mean+cov" and bool(torch.isfinite(bounds[i]))]

    def spread_anchor(self) -> Tensor:
        """The ``L^{-1}`` of the spread rows of :meth:`spread_agents`, ``(F_s, d, d)``:
        ``motion.spread_anchor`` where given, else the references' step-0 Cholesky
        factors."""
        agents = self.spread_agents()
        if not agents:
            return torch.zeros(0, self.d, self.d, dtype=self.dtype, device=self.device)
        if self.motion.spread_anchor is not None:
            return self.motion.spread_anchor[agents]
        return torch.stack([self.references[i].cholesky[0].to(self.dtype) for i in agents])

    def accel_agents(self) -> list[int]:
        """The free agents with a finite acceleration bound (``motion.max_turn``)."""
        turns = self.motion.max_turn
        if turns is None:
            return []
        return [i for i in self.free_agents if bool(torch.isfinite(turns[i]))]

    def first_interval_checked(self) -> tuple[Tensor, Tensor]:
        """Which rows of the first interval, from the current positions to step 0, are
        checked at its sub-steps: ``(pairs (P,), walls (A,))`` bool.

        The interval starts at a state the plan cannot change (the agents' positions, points
        of zero spread), and it is the one the robot executes. Every pair is checked, against
        :meth:`first_interval_log_bounds` (a pair already closer than its bound allows may
        not come closer), but two agents at the very same point without a collision kernel
        (a bound of ``+inf``); an agent's walls are checked where it stands outside every
        (inflated) wall cell: one that stands within a wall's inflation, as people do
        passing a door frame, would otherwise make every plan infeasible (its step 0 is
        checked). Without ``motion`` nothing is checked."""
        P, A = len(self.pairs), self.A
        none = (torch.zeros(P, dtype=torch.bool, device=self.device),
                torch.zeros(A, dtype=torch.bool, device=self.device))
        if self.motion is None:
            return none
        pairs = torch.isfinite(self.first_interval_log_bounds())
        walls = none[1]
        if self.walls is not None:
            x = self.motion.start.to(torch.float64)
            c = self.walls.cells.to(torch.float64)
            inside = ((x[:, None] >= c[None, :, 0]) & (x[:, None] <= c[None, :, 1])).all(-1)
            walls = ~inside.any(-1)
        return pairs, walls

    def first_interval_log_bounds(self) -> Tensor:
        """The log bounds ``(P,)`` of the pairs' rows in the first interval: ``max(log
        b_ij^0, lo_ij^now)``, ``lo^now = log N(x_i - x_j; 0, w^2 I)`` the overlap of the
        current positions ``x`` with the collision kernel alone (``w`` its width; without a
        kernel ``-inf`` for distinct points, ``+inf`` for one point). Where the present
        meets the bound this is the bound; where two agents already stand closer, the
        interval may not bring them closer than they are (its sub-steps' spreads are wider
        than the present's points, so keeping the distance meets it). Float64; ``(0,)``
        without pairs or ``motion``."""
        P = len(self.pairs)
        if self.motion is None or not P:
            return torch.zeros(0 if self.motion is None else P, dtype=torch.float64,
                               device=self.device)
        x = self.motion.start.to(torch.float64)
        i = [a for a, _ in self.pairs]
        j = [b for _, b in self.pairs]
        d2 = (x[i] - x[j]).pow(2).sum(-1)
        w = self.collision_width
        if w is None:
            lo = torch.where(d2 > 0, -math.inf, math.inf).to(torch.float64)
        else:
            w2 = float(w) ** 2
            lo = -0.5 * d2 / w2 - 0.5 * self.d * math.log(2.0 * math.pi * w2)
        return torch.maximum(lo, self.pair_log_bounds()[:, 0].to(torch.float64))

    def substep_pair_log_bounds(self) -> Tensor:
        """The pairs' log bounds at the sub-steps ``(P, 1, T)``: step ``t``'s for the
        interval ending at ``t``, :meth:`first_interval_log_bounds` for the first (0 where
        that is ``+inf``: the row is not checked, :meth:`first_interval_checked`)."""
        lb = self.pair_log_bounds().clone()
        if self.motion is not None and lb.shape[0]:
            first = self.first_interval_log_bounds()
            lb[:, 0] = torch.where(torch.isfinite(first), first, torch.zeros_like(first)).to(lb)
        return lb[:, None, :]

    def skip_first_interval(self, g: Tensor, checked: Tensor) -> Tensor:
        """``g (R, k, T)`` with the first interval (``g[r, :, 0]``) set to -1 (met) for the
        rows ``r`` that :meth:`first_interval_checked` leaves unchecked (``checked (R,)``
        bool, one of its two masks)."""
        skip = torch.zeros(g.shape, dtype=torch.bool, device=g.device)
        skip[..., 0] = ~checked.to(g.device)[:, None]
        return torch.where(skip, torch.full_like(g, -1.0), g)


    def log_rows(self) -> Tensor:
        """Which constraint values are log-ratios (pair overlaps, the aggregated constraint),
        ``(C,)`` bool; their relative violation is ``exp(g) - 1``, the others' ``g``."""
        T = self.T
        if self.aggregate:
            flags = [torch.ones(1 if (self.pairs or self.walls is not None) else 0,
                                dtype=torch.bool)]
        else:
            flags = [torch.ones(len(self.pairs) * T, dtype=torch.bool)]
            if self.walls is not None:
                flags.append(torch.zeros(self.A * T, dtype=torch.bool))
        for name, n in self.motion_rows():
            flags.append(torch.full((n * T,), name == "substep_overlap", dtype=torch.bool))
        return torch.cat(flags).to(self.device)

    def relative_violation(self, g: Tensor) -> Tensor:
        """Relative violations ``max(value / bound - 1, 0)`` from constraint values ``g (C,)``
        (``exp(g) - 1`` for log-ratios)."""
        if g.numel() == 0:
            return g
        mask = self._log_row_mask
        if mask is None:
            mask = self._log_row_mask = self.log_rows()
        if mask.numel() != g.numel():
            raise ValueError(f"g must hold {mask.numel()} constraint values, got {g.numel()}")
        return torch.where(mask, torch.expm1(g), g).clamp_min(0.0)

    # -- variants ----------------------------------------------------------------------
    def with_motion(self, motion: Motion | None) -> CouplingProblem:
        """The same problem with other temporal coupling (``None``: the steps alone)."""
        kwargs = {f.name: getattr(self, f.name) for f in fields(self) if f.init}
        kwargs["motion"] = motion
        return CouplingProblem(**kwargs)

    def with_modes(self, optimize: Sequence[str]) -> CouplingProblem:
        """The same problem with other optimisation modes, one per agent (``"fixed"``,
        ``"weights"``, ``"weights+positions"``, ...; the free agents follow from them)."""
        kwargs = {f.name: getattr(self, f.name) for f in fields(self) if f.init}
        kwargs.update(optimize=list(optimize), free=None)
        return CouplingProblem(**kwargs)

    def with_init(self, init: Sequence[Preference]) -> CouplingProblem:
        """The same problem started from other preferences.

        When every particle agent keeps its particles, the new problem shares this one's
        references and its :class:`~ergodic_dso.problem.particles.ParticleTables` (the
        kernel tables and wall masses either builds serve both).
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
            new.particle_tables = self.particle_tables
            new.references = self.references
        return new
