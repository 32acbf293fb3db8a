"""Planning strategies of the case study, each one ``plan(state) -> Plan`` call.

=================  =========================================================================
``ptp``            prediction then planning: the human is predicted as its prior (intent and
                   the open-space spread, not reacting); the robot plans its trajectory
                   (mean only) against it, the prior spreads acting as the safety zone
``tsc``            trajectory space coupling: both trajectories optimised jointly, spreads
                   fixed at the open-space prior (static flexibility)
``dsc-gaussian``   distribution space coupling: both agents' Gaussian means and covariances
``dsc-particle``   distribution space coupling on weighted particle sets (trajectory samples
                   of the priors; mixtures allowed)
``ibr``            iterative best response on the same particles, no constraint (baseline)
=================  =========================================================================

All five build a :class:`~ergodic_dso.CouplingProblem` and call
:func:`~ergodic_dso.solve`; they differ only in what is optimised. Trajectory-space
strategies check walls on the trajectory itself (``trajectory_wall_std``), distribution-space
ones on the whole preference. The robot's command is the velocity that reaches the first
step of its planned intent, limited to the speed limit.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from ergodic_dso.distributions.preferences import (
    GaussianMixturePreference,
    GaussianPreference,
    ParticlePreference,
    Preference,
)
from ergodic_dso.measures.safety import Walls
from ergodic_dso.navigation.passing import particle_sides, passing_starts
from ergodic_dso.navigation.records import Plan
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.problem.motion import Motion, max_planned_speed, project_trajectories
from ergodic_dso.solvers.al import (
    SolveResult,
    WarmStart,
    receding_candidates,
    shift_multipliers,
    shift_preference,
    solve,
)

__all__ = [
    "PAIRS",
    "STRATEGIES",
    "PlannerConfig",
    "PlanningState",
    "Strategy",
    "inflate_walls",
    "nudge_right",
    "plan_motion",
    "make_strategy",
    "receding_warm_starts",
    "straight_line_prior",
]


#: Values of :attr:`PlannerConfig.pairs`: every pair, or the robot's pairs only.
PAIRS = ("all", "robot")


@dataclass
class PlannerConfig:
    """Settings shared by the strategies (every number a default, not a constant).

    Attributes
    ----------
    horizon : int, steps planned ahead ``T``
    dt : float, step length (s)
    prior_std : float, open-space spread at the first step (m)
    prior_diffusion : float, growth of the prior variance (m^2/s)
    collision_probability : float, bound on ``pi rho^2 <P_r^t, P_h^t>`` per step
    max_wall_mass : float, bound on ``P^t(W)`` per step (walls inflated by the radius)
    collision_width : ``"disc"``, a float or None
        Width of the Gaussian collision kernel. ``None`` is the paper's Dirac delta, whose
        probability ``pi rho^2 <P_r, P_h>`` undercounts collisions once the spreads shrink
        below the bodies' size (it measures coincidence, not contact). ``"disc"`` (default)
        uses ``rho / 2``, the Gaussian with the second moment of the contact disc of radius
        ``rho = r_i + r_j``, so that ``pi rho^2 N(mu_i - mu_j; 0, S_i + S_j + rho^2/4 I)``
        approximates the contact probability at every spread
    divergence : {"kl", "ergodic", "wasserstein"}
    n_particles : int, particles per agent for ``dsc-particle`` and ``ibr``
    bandwidth : the particles' kernel width (``"prior"``: a tenth of the prior spread)
    gp_lengthscale : float, temporal correlation of particle trajectories (s)
    trajectory_wall_std : float, spread of the trajectory point in the wall check of
        ``ptp``/``tsc`` (m)
    wall_margin : float, wall cells farther than this from every prior mean are left out (m)
    keep_right : float, lateral offset (m) to the right of each agent's motion applied to the
        solver's starting point: head-on agents on one line sit at a saddle of the overlap
        (zero gradient across the line), and this breaks the tie by the keep-right
        convention; 0 disables it. Only for the per-step problem (``motion=False``): plans
        that are motions choose their side by the passing-side search instead
    tol, ftol, gtol, max_outer, max_inner : solver settings (``tol``: relative violation)
    time_limit : float, optional, a real-time budget per planning call (s): the solver
        returns its best iterate when it is spent (status ``"time_limit"``, not converged;
        off by default, as the plan then depends on the machine's speed)
    dual_max_iter : int, iterations (passes over the kernel tables) of ``dsc-particle``'s
        solver at most
    ibr_iters, ibr_beta : settings of ``ibr``
    warm_start : bool, warm-start each call from the previous solution shifted by a step
    particle_warm_start : bool, whether ``dsc-particle`` starts each call from the previous
        call's weights shifted by a step (with ``warm_start``; else from the priors'
        weights). Off by default. Measured: on the 60 calls of the case study the same
        objectives as planning from the priors (229.60 against 229.65 summed) in 18 % fewer
        passes, but in the batch experiments and on the recorded pedestrians it kept the
        robot closer to people (door-width sweep, stiff person: 0.07 to 0.10 m of
        clearance against 0.16 to 0.18 m; ETH: 2 contacts within 0.2 m against none). The
        previous weights *unshifted* were worse still (objectives 240.5)
    seed : int, seed of the particle draws
    dtype : torch dtype of the planning problem
    motion : bool, plans are motions (:mod:`ergodic_dso.problem.motion`): every free agent's intent
        moves at most its speed limit per step from its current position, and the overlap
        and wall bounds also hold at ``substeps`` interpolated instants per step
    substeps : int, interpolated instants checked between steps (see
        :mod:`ergodic_dso.problem.motion`
        for why one is enough at the case study's speeds)
    human_speed_limit : float, a person's speed limit (m/s) when the planning state gives
        none; a prediction is never held below the speed of its own prior
    passing_sides : bool, solve from a start in each passing basin (left, right, yield) of
        the pairs that meet (:mod:`ergodic_dso.navigation.passing`) and keep the best feasible plan;
        with a warm start the basins are tried again every ``side_check_every`` plans while
        an encounter lies ahead, and whenever the warm-started solve does not converge
    side_check_every : int, plans between two passing-side searches of a warm-started plan
    stop_violation : float or None, a plan whose relative violation exceeds this is not
        executed: the robot holds its position for the step (``None``: always execute)
    pairs : ``"all"`` or ``"robot"``, the agent pairs with a collision constraint: every
        pair, or only the robot's pairs ``(0, j)`` with each person (people replayed from a
        recording keep their own spacing, which need not meet the bound)
    """

    horizon: int = 25
    dt: float = 0.2
    prior_std: float = 0.3
    prior_diffusion: float = 0.02
    collision_probability: float = 0.01
    max_wall_mass: float = 0.01
    collision_width: Any = "disc"
    divergence: str = "kl"
    n_particles: int = 256
    bandwidth: Any = "prior"
    gp_lengthscale: float = 1.0
    trajectory_wall_std: float = 0.05
    wall_margin: float = 2.0
    keep_right: float = 0.01
    tol: float = 1e-2
    ftol: float = 1e-4
    gtol: float = 1e-5
    max_outer: int = 8
    max_inner: int = 60
    time_limit: float | None = None
    dual_max_iter: int = 200
    ibr_iters: int = 20
    ibr_beta: float = 1.0
    warm_start: bool = True
    particle_warm_start: bool = False
    seed: int = 0
    dtype: torch.dtype = torch.float64
    motion: bool = True
    substeps: int = 1
    human_speed_limit: float = 1.8
    passing_sides: bool = True
    side_check_every: int = 10
    stop_violation: float | None = 0.1
    pairs: str = "all"

    def __post_init__(self) -> None:
        if self.horizon < 2:
            raise ValueError(f"horizon must be at least 2, got {self.horizon}")
        for name in ("dt", "prior_std", "trajectory_wall_std"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.prior_diffusion < 0:
            raise ValueError(f"prior_diffusion must be non-negative, got {self.prior_diffusion}")
        for name in ("collision_probability", "max_wall_mass"):
            if not 0 < getattr(self, name) < 1:
                raise ValueError(f"{name} must lie in (0, 1), got {getattr(self, name)}")
        if self.n_particles < 2:
            raise ValueError(f"n_particles must be at least 2, got {self.n_particles}")
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"time_limit must be positive or None, got {self.time_limit}")
        if not self.human_speed_limit > 0:
            raise ValueError(
                f"human_speed_limit must be positive, got {self.human_speed_limit}"
            )
        if self.substeps < 0:
            raise ValueError(f"substeps must be non-negative, got {self.substeps}")
        if self.side_check_every < 1:
            raise ValueError(f"side_check_every must be at least 1, got {self.side_check_every}")
        if self.pairs not in PAIRS:
            raise ValueError(f"pairs must be one of {PAIRS}, got {self.pairs!r}")

    def solver_options(self) -> dict[str, Any]:
        """The augmented Lagrangian's settings of a closed-loop planning call, as keyword
        arguments of :func:`~ergodic_dso.solve` (``tol``, ``max_outer``, ``max_inner``,
        ``ftol``, ``gtol``, ``time_limit``)."""
        return {
            "tol": self.tol,
            "max_outer": self.max_outer,
            "max_inner": self.max_inner,
            "ftol": self.ftol,
            "gtol": self.gtol,
            "time_limit": self.time_limit,
        }


@dataclass
class PlanningState:
    """What the robot knows when it plans.

    Attributes
    ----------
    t : float, time (s)
    robot_pos, robot_vel, robot_goal : np.ndarray (2,)
    robot_speed, robot_radius : float
    humans_pos, humans_vel : np.ndarray (H, 2)
    human_priors : list[Preference]
        The robot's open-space prediction of each human over the horizon (Gaussian or
        mixture), built by the caller from what it has observed.
    humans_radius : np.ndarray (H,)
    walls : np.ndarray (R, 2, 2) or None
    speed_limit : float, the robot's maximum speed (m/s)
    robot_prior : Preference, optional; default the straight line to the goal
    humans_speed_limit : np.ndarray (H,), optional, the humans' speed limits (m/s); default
        ``PlannerConfig.human_speed_limit``
    """

    t: float
    robot_pos: np.ndarray
    robot_vel: np.ndarray
    robot_goal: np.ndarray
    robot_speed: float
    robot_radius: float
    humans_pos: np.ndarray
    humans_vel: np.ndarray
    human_priors: list[Preference]
    humans_radius: np.ndarray
    walls: np.ndarray | None
    speed_limit: float
    robot_prior: Preference | None = None
    extra: dict = field(default_factory=dict)
    humans_speed_limit: np.ndarray | None = None


def straight_line_prior(
    pos: np.ndarray,
    goal: np.ndarray,
    speed: float,
    config: PlannerConfig,
    std: float | None = None,
) -> GaussianPreference:
    """The open-space prior of DESIGN.md: straight line to the goal at the preferred speed,
    variance ``std^2 + diffusion (t + 1) dt`` per axis."""
    return GaussianPreference.straight_line(
        torch.as_tensor(pos, dtype=config.dtype),
        torch.as_tensor(goal, dtype=config.dtype),
        speed,
        config.dt,
        config.horizon,
        std=config.prior_std if std is None else std,
        diffusion=config.prior_diffusion,
    )


def inflate_walls(walls: np.ndarray | None, radius: float) -> Walls | None:
    """Boxes grown by ``radius`` on every side (Minkowski sum with the agent's square hull,
    a slight over-approximation of the disc), so that the agent's centre stays clear."""
    if walls is None or len(walls) == 0:
        return None
    b = np.array(walls, dtype=np.float64)
    b[:, 0] -= radius
    b[:, 1] += radius
    return Walls(torch.as_tensor(b))


class Strategy(ABC):
    """A planner: ``plan(state) -> Plan``; keeps its own warm start between calls."""

    name: str = ""
    #: whether the warm start is shifted by a step in time (by :meth:`solve`; ``dsc-particle``
    #: overrides it with its own, see :class:`ParticleDSC`)
    shift_warm_start: bool = True
    #: initial augmented-Lagrangian penalty of the Gaussian strategies (``dsc-particle``
    #: uses the dual solver, ``ibr`` no penalty)
    penalty: float = 1.0

    def __init__(self, config: PlannerConfig | None = None, **overrides: Any) -> None:
        self.config = replace(config or PlannerConfig(), **overrides)
        self._last: SolveResult | None = None
        self._passing: dict | None = None
        self._plans_since_sides = 0
        self._plan_motion: Motion | None = None

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""
        self._last = None
        self._passing = None
        self._plans_since_sides = 0

    def plan(self, state: PlanningState) -> Plan:
        """Plan from ``state``; returns the robot's plan, the predicted humans, the command."""
        cfg = self.config
        t0 = time.perf_counter()
        robot_prior = state.robot_prior or straight_line_prior(
            state.robot_pos, state.robot_goal, state.robot_speed, cfg
        )
        priors = [robot_prior.to(dtype=cfg.dtype)] + [
            p.to(dtype=cfg.dtype) for p in state.human_priors
        ]
        radii = [state.robot_radius] + [float(r) for r in state.humans_radius]
        walls = inflate_walls(state.walls, max(radii))
        if walls is not None:
            # Only the wall cells near the priors matter (and cost time).
            walls = walls.near(torch.cat([p.mean() for p in priors]), cfg.wall_margin)
        # (the particle strategies read the motion to make their samples speed-feasible)
        self._plan_motion = plan_motion(state, priors, cfg) if cfg.motion else None
        problem = self.build_problem(priors, radii, walls)
        if self._plan_motion is not None and problem.motion is None:
            problem = problem.with_motion(self._plan_motion)
        warm = self._warm_start(problem)
        if cfg.keep_right > 0 and problem.motion is None:
            warm = nudge_right(warm if warm is not None else problem.init, cfg.keep_right)
        self._passing = None
        result = self.solve(problem, warm)
        if problem.motion is not None:
            result = _within_speed(problem, result, cfg.tol)
        self._last = result
        robot = result.preferences[0]
        command = self.command(robot, state)
        unsafe = cfg.stop_violation is not None and result.max_violation > cfg.stop_violation
        if unsafe:
            # no plan meets the safety bounds: hold the position (always a motion) rather
            # than execute a plan through a wall or a person
            command = np.zeros_like(command)
        diag = {
            "status": result.status,
            "objective": result.objective,
            "max_violation": result.max_violation,
            "iterations": result.iterations,
            "inner_iterations": result.inner_iterations,
            "evaluations": result.evaluations,
            "seconds": time.perf_counter() - t0,
            "solver_seconds": result.seconds,
            "stopped": bool(unsafe),
        }
        if self._passing is not None:
            diag["passing"] = self._passing["chosen"]
            diag["passing_starts"] = self._passing["starts"]
        return Plan(self.name, robot, result.preferences[1:], command, diag, result)

    @abstractmethod
    def build_problem(
        self, priors: list[Preference], radii: list[float], walls: Walls | None
    ) -> CouplingProblem:
        """The coupling problem this strategy solves."""

    def solve(self, problem: CouplingProblem, warm: list[Preference] | None) -> SolveResult:
        if problem.motion is not None:
            return self._solve_motion(problem, warm)
        cfg = self.config
        opts = dict(cfg.solver_options(), penalty=self.penalty)
        last = self._last if cfg.warm_start else None
        if (
            warm is not None
            and last is not None
            and self.shift_warm_start
            and not problem.aggregate
            and len(last.preferences) == problem.A
        ):
            # Receding horizon: the previous plan shifted by a step (the agents moved along
            # it) and as it was (a stand-off); the solver keeps, per step, the better one.
            cands = receding_warm_starts(last, problem.T, cfg.keep_right)
            return solve(problem, candidates=cands, **opts)
        multipliers = None
        if warm is not None and last is not None:  # (aggregated constraints)
            multipliers = last.multipliers
            if self.shift_warm_start and not problem.aggregate:
                multipliers = shift_multipliers(multipliers, problem.T)
        return solve(problem, warm_start=warm, multipliers=multipliers, **opts)

    def _solve_motion(self, problem: CouplingProblem, warm: list[Preference] | None
                      ) -> SolveResult:
        """A plan that is a motion: from the previous plan shifted by a step (with its
        multipliers) and, where pairs meet, from a start in each passing
        basin (:func:`~ergodic_dso.navigation.passing.passing_starts`); the feasible result of least
        objective is kept (else the least violating one). Records the choice in
        ``self._passing``."""
        cfg = self.config
        opts = dict(cfg.solver_options(), penalty=max(self.penalty, MOTION_PENALTY))
        last = self._last if cfg.warm_start else None
        tried: list[tuple[str, SolveResult]] = []
        if warm is not None and last is not None and len(last.preferences) == problem.A:
            shifted = receding_candidates(last, problem.T)[0]
            tried.append(("warm", solve(problem, candidates=[shifted], **opts)))
        self._plans_since_sides += 1
        search = cfg.passing_sides and (
            not tried
            or not tried[0][1].converged
            or self._plans_since_sides >= cfg.side_check_every
        )
        if search:
            free = [m != "fixed" for m in problem.modes]
            contact = [float(problem.radii[i] + problem.radii[j]) for i, j in problem.pairs]
            base = tried[0][1].preferences if tried else problem.init
            starts = passing_starts(base, problem.motion.start, free, problem.pairs, contact)
            if starts:
                self._plans_since_sides = 0
            for st in starts:
                tried.append((st.name, solve(problem, warm_start=st.preferences, **opts)))
        if not tried:
            tried.append(("prior", solve(problem, **opts)))
        name, best = _best_result(tried, cfg.tol)
        self._passing = _passing_record(name, tried)
        return best

    def _warm_start(self, problem: CouplingProblem) -> list[Preference] | None:
        if not self.config.warm_start or self._last is None:
            return None
        prev = self._last.preferences
        if len(prev) != problem.A:
            return None
        return [shift_preference(p) if isinstance(p, GaussianPreference) else p for p in prev]

    def command(self, robot: Preference, state: PlanningState) -> np.ndarray:
        """Velocity to the first step of the planned intent, limited to the speed limit."""
        target = robot.mean()[0].detach().cpu().double().numpy()
        v = (target - np.asarray(state.robot_pos, dtype=np.float64)) / self.config.dt
        speed = float(np.linalg.norm(v))
        if speed > state.speed_limit:
            v = v * (state.speed_limit / speed)
        return v

    def _common(self, radii: list[float], walls: Walls | None) -> dict[str, Any]:
        """The :class:`~ergodic_dso.CouplingProblem` options every strategy shares (with
        ``pairs`` only when :attr:`PlannerConfig.pairs` is ``"robot"``)."""
        cfg = self.config
        opts = {
            "collision_probability": cfg.collision_probability,
            "radius": [r for r in radii],
            "walls": walls,
            "max_wall_mass": cfg.max_wall_mass,
            "divergence": cfg.divergence,
            "collision_width": _collision_width(cfg.collision_width, radii),
        }
        if cfg.pairs == "robot":
            opts["pairs"] = [(0, j) for j in range(1, len(radii))]
        return opts


#: initial augmented-Lagrangian penalty of a plan that is a motion: measured in the case
#: study, warm-started re-plans at 1 stall between 1 and 3 % violation for 8 outer
#: iterations (the multiplier steps are too small), at 10 they converge in 2 to 5
MOTION_PENALTY = 10.0

#: objectives within this relative distance of the least are ties, which go to the earlier
#: start (the warm start, then right, left, yield: the keep-right convention): mirror-image
#: plans have equal objectives up to the solver's tolerance, and a tie broken by that would
#: flip with the CPU, or differ between the robot and a person planning the same encounter
TIE_RTOL = 0.02


def _passing_record(chosen: str, tried: list[tuple[str, SolveResult]]) -> dict:
    """What the plan's diagnostics say of the passing-side search: the start chosen and what
    each start reached."""
    return {
        "chosen": chosen,
        "starts": {n: {"objective": r.objective, "max_violation": r.max_violation,
                       "status": r.status} for n, r in tried},
    }


def _best_result(tried: list[tuple[str, SolveResult]], tol: float) -> tuple[str, SolveResult]:
    """The feasible result (relative violation at most ``tol``) of least objective, else the
    least violating one; ties (:data:`TIE_RTOL`) go to the earlier start."""
    feasible = [(n, r) for n, r in tried if r.max_violation <= tol and r.status != "failed"
                and np.isfinite(r.objective)]
    if not feasible:
        return min(tried, key=lambda item: item[1].max_violation)
    least = min(r.objective for _, r in feasible)
    # the first start within the tie margin of the least (the least itself qualifies)
    return next((n, r) for n, r in feasible if r.objective <= least + TIE_RTOL * (1.0 + abs(least)))


def _within_speed(problem: CouplingProblem, result: SolveResult, tol: float) -> SolveResult:
    """``result`` with every free Gaussian intent that steps faster than its speed limit
    (``max_step sqrt(1 + tol)``, see :func:`plan_motion`; a plan that ends within the
    solver's tolerance never does) projected onto it
    (:func:`~ergodic_dso.problem.motion.project_trajectories`, spreads kept), and its objective and
    violations evaluated again: the recorded and executed plan is a motion."""
    mo = problem.motion
    prefs = list(result.preferences)
    changed = False
    for i in problem._speed_agents():
        p = prefs[i]
        if not isinstance(p, GaussianPreference):
            continue
        limit = float(mo.max_step[i]) * math.sqrt(1 + tol)
        m = p.mean()
        if max_planned_speed(m, mo.start[i], 1.0) <= limit:  # (the longest step, dt = 1)
            continue
        proj = project_trajectories(m.unsqueeze(1), mo.start[i].to(m), limit).squeeze(1)
        prefs[i] = GaussianPreference(proj, p.covariance(), validate=False, _chol=p.cholesky)
        changed = True
    if not changed:
        return result
    with torch.no_grad():
        viol = problem.violation_report(prefs)
        objective = float(problem.divergence_terms(prefs).sum())
    result.preferences = prefs
    result.violations = viol
    result.max_violation = max((float(v.max()) for v in viol.values() if v.numel()), default=0.0)
    result.objective = objective
    return result


def plan_motion(state: PlanningState, priors: list[Preference], config: PlannerConfig
                ) -> Motion:
    """The temporal coupling of a planning call: every agent's current position and its
    step bound ``v dt / sqrt(1 + tol)`` (so that a plan within the solver's tolerance moves
    at most ``v``), ``v`` the robot's speed limit and the humans' (``state.humans_speed_limit``
    or ``config.human_speed_limit``, raised to the speed of a human's own prior where that
    is faster: a prediction is never held below what its prior says)."""
    H = len(state.human_priors)
    start = np.concatenate(
        [np.asarray(state.robot_pos, dtype=np.float64).reshape(1, 2),
         np.asarray(state.humans_pos, dtype=np.float64).reshape(H, 2)]
    )
    limits = [float(state.speed_limit)]
    given = state.humans_speed_limit
    for h in range(H):
        v = config.human_speed_limit if given is None else float(np.asarray(given)[h])
        m = priors[1 + h].mean().detach().double().cpu()
        prev = torch.cat([torch.as_tensor(start[1 + h]).reshape(1, 2), m[:-1]])
        own = float(torch.linalg.vector_norm(m - prev, dim=-1).max()) / config.dt
        limits.append(max(v, own * (1 + 1e-3)))
    step = torch.as_tensor(limits, dtype=torch.float64) * config.dt / np.sqrt(1 + config.tol)
    return Motion(torch.as_tensor(start), step, config.substeps)


def _collision_width(width: Any, radii: list[float]) -> float | None:
    """The collision kernel width: ``"disc"`` -> ``rho / 2`` for the largest pair radius."""
    if width is None or width == 0:
        return None
    if width == "disc":
        r = sorted(radii)[-2:]
        return 0.5 * (r[0] + r[-1])
    return float(width)


def nudge_right(prefs: list[Preference], offset: float) -> list[Preference]:
    """Shift each Gaussian's means by ``offset`` to the right of its direction of motion
    (2-D only; other preferences unchanged)."""
    out: list[Preference] = []
    for p in prefs:
        if isinstance(p, GaussianPreference) and p.d == 2 and p.T >= 2:
            m = p.mean()
            v = m[-1] - m[0]
            n = torch.linalg.norm(v)
            if float(n) > 1e-9:
                right = torch.stack([v[1], -v[0]]) / n
                p = GaussianPreference(
                    m + offset * right, p.covariance(), validate=False, _chol=p.cholesky
                )
        out.append(p)
    return out


def receding_warm_starts(result: SolveResult, T: int, keep_right: float) -> list[WarmStart]:
    """:func:`~ergodic_dso.solvers.al.receding_candidates` of the previous ``result`` (shifted
    by a step and as it was), each nudged ``keep_right`` to the right of its motion like
    every other start point of the strategies (:func:`nudge_right`; 0: none)."""
    cands = receding_candidates(result, T)
    if keep_right > 0:
        cands = [c._replace(preferences=nudge_right(list(c.preferences), keep_right))
                 for c in cands]
    return cands


def _gaussian(p: Preference) -> GaussianPreference:
    """Gaussian strategies approximate a mixture prior by its moment-matched Gaussian."""
    if isinstance(p, GaussianMixturePreference):
        return p.moment_matched()
    if isinstance(p, GaussianPreference):
        return p
    return GaussianPreference(p.mean(), p.covariance())


class PredictionThenPlanning(Strategy):
    """``ptp``: the human fixed at its prior; the robot optimises its trajectory only."""

    name = "ptp"

    def build_problem(self, priors, radii, walls):
        g = [_gaussian(p) for p in priors]
        return CouplingProblem(
            g,
            optimize=["mean"] + ["fixed"] * (len(g) - 1),
            trajectory_wall_std=self.config.trajectory_wall_std,
            **self._common(radii, walls),
        )


class TrajectorySpaceCoupling(Strategy):
    """``tsc``: all trajectories optimised jointly, spreads fixed at the priors."""

    name = "tsc"

    def build_problem(self, priors, radii, walls):
        g = [_gaussian(p) for p in priors]
        return CouplingProblem(
            g,
            optimize=["mean"] * len(g),
            trajectory_wall_std=self.config.trajectory_wall_std,
            **self._common(radii, walls),
        )


class GaussianDSC(Strategy):
    """``dsc-gaussian``: means and covariances of every agent at every step."""

    name = "dsc-gaussian"

    def build_problem(self, priors, radii, walls):
        g = [_gaussian(p) for p in priors]
        return CouplingProblem(g, optimize=["mean+cov"] * len(g), **self._common(radii, walls))


class ParticleDSC(Strategy):
    """``dsc-particle``: log-weights of trajectory samples of every agent's prior.

    The particles are redrawn from the new priors at every call with the same seed, so
    particle ``n`` keeps its noise draw. With ``PlannerConfig.particle_warm_start`` (and
    ``warm_start``) each call starts from the previous call's weights shifted by a step
    (step ``t`` takes the old step ``t + 1``, the last step repeated), like the Gaussian
    plans; otherwise from the priors' weights.
    """

    name = "dsc-particle"

    def solve(self, problem: CouplingProblem, warm: list[Preference] | None) -> SolveResult:
        """The exact-dual solver (:func:`ergodic_dso.solvers.dual.solve_dual`), from the previous
        call's weights shifted by a step (see the class) or from the priors' weights.
        Multipliers are not carried over (measured: no faster)."""
        cfg = self.config
        last = self._last if warm is not None and cfg.warm_start else None
        start = None
        if cfg.particle_warm_start and last is not None and len(last.preferences) == problem.A:
            start = [shift_preference(p) for p in last.preferences]  # (the solver uses weights)
        opts = {"tol": cfg.tol, "max_iter": cfg.dual_max_iter, "warm_start": start}
        if problem.motion is None:
            return solve(problem, method="dual", **opts)
        sides = []
        if cfg.passing_sides:
            free = [m != "fixed" for m in problem.modes]
            contact = [float(problem.radii[i] + problem.radii[j]) for i, j in problem.pairs]
            sides = particle_sides(problem.init, free, problem.pairs, contact,
                                   problem.motion.start)
        if not sides:
            self._passing = None
            return solve(problem, method="trajectory-dual", **opts)
        # a mixture of samples on both sides of a person has its mean (the intent the robot
        # walks to) between them: solve on each side's samples and keep the better plan
        tried = [(name, _solve_on_samples(problem, masks, opts)) for name, masks in sides]
        name, best = _best_result(tried, cfg.tol)
        self._passing = _passing_record(name, tried)
        return best

    def _particles(self, priors: list[Preference]) -> list[ParticlePreference]:
        cfg = self.config
        out = []
        for k, p in enumerate(priors):
            if isinstance(p, ParticlePreference):
                out.append(p)
                continue
            g = torch.Generator().manual_seed(cfg.seed * 1000 + k)
            out.append(
                ParticlePreference.from_preference(
                    p,
                    cfg.n_particles,
                    g,
                    bandwidth=cfg.bandwidth,
                    lengthscale=cfg.gp_lengthscale,
                    dt=cfg.dt,
                )
            )
        return out

    def build_problem(self, priors, radii, walls):
        parts = self._particles(priors)
        motion = self._plan_motion
        if motion is None:
            return CouplingProblem(
                priors, init=parts, optimize=["weights"] * len(parts),
                **self._common(radii, walls)
            )
        # plans that are motions: one weight per trajectory sample, the samples made
        # speed-feasible from each agent's current position (see ergodic_dso.solvers.trajectory)
        feasible = [
            ParticlePreference(
                project_trajectories(p.particles, motion.start[i].to(p.particles),
                                     float(motion.max_step[i])),
                p.log_weights, p.bandwidth, validate=False,
            )
            for i, p in enumerate(parts)
        ]
        return CouplingProblem(
            priors, init=feasible, optimize=["trajectory-weights"] * len(parts),
            motion=motion, **self._common(radii, walls)
        )

    def _warm_start(self, problem):
        if not self.config.warm_start or self._last is None:
            return None
        return self._last.preferences


def _solve_on_samples(problem: CouplingProblem, masks: dict, opts: dict) -> SolveResult:
    """Solve ``problem`` with each agent in ``masks`` restricted to its samples where the
    mask ``(N,)`` holds (the others weigh 0), by the trajectory-weight dual; the objective
    is the KL to the full prior (``+ T log(N / N_kept)`` per restricted agent). An agent left
    with fewer than two samples keeps them all."""
    init = list(problem.init)
    kept: dict[int, torch.Tensor] = {}
    for a, m in masks.items():
        if int(m.sum()) >= 2:
            idx = torch.nonzero(m).squeeze(-1)
            q = init[a]
            init[a] = ParticlePreference(q.particles[:, idx], q.log_weights[:, idx], q.bandwidth,
                                         validate=False, normalize=True)
            kept[a] = idx
    sub = problem.with_init(init)
    warm = opts.get("warm_start")
    if warm is not None:
        warm = [w if a not in kept else ParticlePreference(
            w.particles[:, kept[a]], w.log_weights[:, kept[a]], w.bandwidth, validate=False,
            normalize=True) for a, w in enumerate(warm)]
    res = solve(sub, method="trajectory-dual", **{**opts, "warm_start": warm})
    prefs = list(res.preferences)
    extra = 0.0
    for a, idx in kept.items():
        q = problem.init[a]
        lw = torch.full_like(q.log_weights, _ZERO_LOG_WEIGHT)
        lw[:, idx] = prefs[a].log_weights
        prefs[a] = q.with_weights(lw, normalize=False)
        extra += problem.T * math.log(q.N / idx.numel())
    res.preferences = prefs
    res.objective = res.objective + extra
    return res


#: the log-weight of a sample left out of a side (finite: exp underflows to 0 in float32 and
#: float64, and differences of log-weights stay finite)
_ZERO_LOG_WEIGHT = -1e4


class IterativeBestResponse(ParticleDSC):
    """``ibr``: multiplicative weights on the same particles, no constraint."""

    name = "ibr"

    def solve(self, problem, warm):
        cfg = self.config
        return solve(problem, method="ibr", n_iters=cfg.ibr_iters, beta=cfg.ibr_beta)

    def _warm_start(self, problem):
        return None


STRATEGIES: dict[str, type[Strategy]] = {
    "ptp": PredictionThenPlanning,
    "tsc": TrajectorySpaceCoupling,
    "dsc-gaussian": GaussianDSC,
    "dsc-particle": ParticleDSC,
    "ibr": IterativeBestResponse,
}


def make_strategy(name: str, config: PlannerConfig | None = None, **overrides: Any) -> Strategy:
    """A strategy by name (see :data:`STRATEGIES`)."""
    if name not in STRATEGIES:
        raise ValueError(f"strategy must be one of {sorted(STRATEGIES)}, got {name!r}")
    return STRATEGIES[name](config, **overrides)
