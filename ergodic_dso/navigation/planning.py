"""What a planning call is given: the planner's settings, the robot's knowledge of the
moment, the open-space prior, and the speed bounds of plans that are motions.

:class:`PlannerConfig` and :class:`PlanningState` are read by every strategy
(:mod:`ergodic_dso.navigation.strategies`); :func:`plan_motion` builds the temporal coupling
of a call from its state and :func:`within_speed` projects a solved plan back onto it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.problem.motion import Motion, max_planned_speed, project_trajectories
from ergodic_dso.solvers import SolveResult

__all__ = [
    "PAIRS",
    "PlannerConfig",
    "PlanningState",
    "plan_motion",
    "robot_violation",
    "straight_line_prior",
    "within_speed",
]


#: Values of :attr:`PlannerConfig.pairs`: every pair, or the robot's pairs only.
PAIRS = ("all", "robot")
PARTICLE_METHODS = ("dual", "moving")  # the values of PlannerConfig.particle_method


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
    particle_method : ``"dual"`` or ``"moving"``, how ``dsc-particle`` plans: ``"dual"``
        (default) reweights its samples by the exact duals (per step without motion, one
        weight per trajectory with it); ``"moving"`` solves for the samples' positions and
        weights (:func:`~ergodic_dso.solvers.moving.solve_moving`), some 700 times slower on
        the case study's plans and no better there (``docs/design.md``, "Moving particles"):
        for offline plans with few samples or an optimum far from them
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
    particle_fallback : bool, with ``motion``: ``dsc-particle`` plans a call with the
        Gaussian special case (``dsc-gaussian``'s problem and starts) when no reweighting
        of its samples keeps the robot's rows within ``stop_violation`` and the Gaussian
        plan does better (``Plan.diagnostics["fallback"]``); off, the robot holds its
        position then
    anchored_samples : bool, with ``motion``: the particle strategies' trajectory samples
        start where the agent stands (the prior's noise conditioned on zero deviation at the
        present, :meth:`~ergodic_dso.ParticlePreference.from_preference`'s ``anchored``), so
        that their unweighted mean is the prior's intent; without it every sample's first
        step is an independent draw of the prior's spread (0.3 m, farther than a step) and
        the speed projection pulls the mean back towards the agent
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
    human_accel_limit : float or None, with ``motion``: a planned person's intent changes
        its velocity by at most this (m/s^2) per second, starting from the person's observed
        velocity (the ``"accel"`` rows of :mod:`ergodic_dso.problem.motion`); the robot's
        is not bounded. ``None`` (default): no acceleration rows
    spread_rate : float or None, with ``motion``: a Gaussian plan's spread changes from one
        step to the next by at most this multiple of the agent's step bound ``v dt``
        (``||L^t - L^{t-1}||_F``, the mean-square change of a sample path's deviation from
        the intent; step 0 from the prior's; the ``"spread"`` rows of
        :mod:`ergodic_dso.problem.motion`): a spread that changes no faster than the agent
        walks. Without it a plan can meet a sub-step's bounds by widening the next step's
        spread instead of moving its intent (``docs/motion.md``). ``None``: unbounded
    passing_sides : bool, the first plan of an episode solves from a start in each passing
        basin (left, right, yield) of the pairs that meet
        (:mod:`ergodic_dso.navigation.passing`) and keeps the best feasible plan; a re-plan
        solves from the warm start and, every ``side_check_every`` re-plans while pairs meet,
        from one other basin of the warm start beside it (``solve_threads``), else, when the
        warm solve does not converge or misses ``tol``, from one other start of its result
        (a basin, waiting or the priors, in turn); from all of
        them when the warm plan's relative violation exceeds ``stop_violation`` (``tol``
        without a stop rule). ``dsc-particle`` likewise with the samples on each side
    side_check_every : int, re-plans between two checks of another passing basin (one
        basin per check, the others in turn)
    replan_evaluations : int or None, a budget of the Gaussian strategies' re-plans in
        evaluations of the augmented Lagrangian (not seconds, so that the plans do not
        depend on the machine's speed): when the warm solve meets ``tol``, the check from
        another start (the periodic one, or the one after a warm solve that ended at its
        iteration limit) gets what the warm solve left of it (:func:`~ergodic_dso.solve`'s
        ``max_evaluations``), waits for a re-plan that leaves ``max_inner``, and is kept only
        if it converges. A warm solve that misses ``tol`` is repaired by a full solve from
        one other start, outside the budget, and so is ``dsc-particle``'s Gaussian fallback.
        ``None`` (default): no budget. A budget bounds a re-plan's work but changes which
        checks run and so the episodes, not always for the better (``docs/motion.md``, "The
        budget of a re-plan", gives the measurements)
    solve_threads : int, threads for a plan's independent solves (the first plan's starts,
        a periodic check beside the warm solve, the search from every start): each solve
        runs alone on its thread, so the plans are the same to the bit for any number; 1
        solves them one after another
    stop_violation : float or None, a plan whose relative violation on the rows that involve
        the robot (:func:`robot_violation`) exceeds this is not executed: the robot holds its
        position for the step (``None``: always execute)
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
    particle_method: str = "dual"
    ibr_iters: int = 20
    ibr_beta: float = 1.0
    warm_start: bool = True
    particle_warm_start: bool = False
    anchored_samples: bool = True
    particle_fallback: bool = True
    seed: int = 0
    dtype: torch.dtype = torch.float64
    motion: bool = True
    substeps: int = 1
    human_speed_limit: float = 1.8
    human_accel_limit: float | None = None
    spread_rate: float | None = 1.0
    passing_sides: bool = True
    side_check_every: int = 10
    replan_evaluations: int | None = None
    solve_threads: int = 2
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
            raise ValueError(f"human_speed_limit must be positive, got {self.human_speed_limit}")
        for name in ("human_accel_limit", "spread_rate"):
            a = getattr(self, name)
            if a is not None and not (isinstance(a, (int, float)) and math.isfinite(a) and a > 0):
                raise ValueError(f"{name} must be a positive number or None, got {a!r}")
        if self.substeps < 0:
            raise ValueError(f"substeps must be non-negative, got {self.substeps}")
        if self.side_check_every < 1:
            raise ValueError(f"side_check_every must be at least 1, got {self.side_check_every}")
        if not (isinstance(self.solve_threads, int) and self.solve_threads >= 1):
            raise ValueError("solve_threads must be a positive integer, got "
                             f"{self.solve_threads!r}")
        if self.replan_evaluations is not None and not (
                isinstance(self.replan_evaluations, int) and self.replan_evaluations >= 1):
            raise ValueError("replan_evaluations must be a positive integer or None, got "
                             f"{self.replan_evaluations!r}")
        if self.pairs not in PAIRS:
            raise ValueError(f"pairs must be one of {PAIRS}, got {self.pairs!r}")
        if self.particle_method not in PARTICLE_METHODS:
            raise ValueError(f"particle_method must be one of {PARTICLE_METHODS}, got "
                             f"{self.particle_method!r}")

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
    """The open-space prior: straight line to the goal at the preferred speed,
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


def within_speed(problem: CouplingProblem, result: SolveResult, tol: float) -> SolveResult:
    """``result`` with every free Gaussian intent that steps faster than its speed limit
    (``max_step sqrt(1 + tol)``, see :func:`plan_motion`; a plan that ends within the
    solver's tolerance never does) projected onto it
    (:func:`~ergodic_dso.problem.motion.project_trajectories`, spreads kept), and its objective and
    violations evaluated again: the recorded and executed plan is a motion."""
    mo = problem.motion
    prefs = list(result.preferences)
    changed = False
    for i in problem.speed_agents():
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


def plan_motion(state: PlanningState, priors: list[Preference], config: PlannerConfig) -> Motion:
    """The temporal coupling of a planning call: every agent's current position and its
    step bound ``v dt / sqrt(1 + tol)`` (so that a plan within the solver's tolerance moves
    at most ``v``), ``v`` the robot's speed limit and the humans' (``state.humans_speed_limit``
    or ``config.human_speed_limit``, raised to the speed of a human's own prior where that
    is faster: a prediction is never held below what its prior says). With
    ``config.human_accel_limit`` ``a`` every person's step may change by at most ``a dt^2 /
    sqrt(1 + tol)`` per step, from the observed step ``state.humans_vel dt``. With
    ``config.spread_rate`` ``r`` a Gaussian plan's Cholesky factor changes by at most ``r``
    times the agent's step bound per step (``Motion.max_spread_step``)."""
    H = len(state.human_priors)
    start = np.concatenate(
        [
            np.asarray(state.robot_pos, dtype=np.float64).reshape(1, 2),
            np.asarray(state.humans_pos, dtype=np.float64).reshape(H, 2),
        ]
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
    spread = None if config.spread_rate is None else config.spread_rate * step
    if config.human_accel_limit is None:
        return Motion(torch.as_tensor(start), step, config.substeps, max_spread_step=spread)
    vel = np.concatenate(
        [
            np.asarray(state.robot_vel, dtype=np.float64).reshape(1, 2),
            np.asarray(state.humans_vel, dtype=np.float64).reshape(H, 2),
        ]
    )
    turn = torch.full((1 + H,), config.human_accel_limit * config.dt**2 / np.sqrt(1 + config.tol),
                      dtype=torch.float64)
    turn[0] = math.inf  # the robot's acceleration is not bounded
    last = torch.as_tensor(vel * config.dt)
    # an observed step faster than the agent's own step bound is shortened to it (else the
    # first acceleration row could not be met)
    n = torch.linalg.vector_norm(last, dim=-1)
    last = last * torch.clamp(step / n.clamp_min(1e-300), max=1.0)[:, None]
    return Motion(torch.as_tensor(start), step, config.substeps, last, turn, spread)


def robot_violation(problem: CouplingProblem, violations: dict[str, Tensor]) -> float:
    """The largest relative violation among the rows that involve the robot (agent 0),
    :meth:`~ergodic_dso.CouplingProblem.agent_rows` of ``violations`` as
    :meth:`~ergodic_dso.CouplingProblem.violation_report` lays them out: its pairs, its
    wall masses, its speed and their sub-step rows (an ``aggregate`` row counts whole). The
    rows of the people alone (a person's wall mass where the person already stands inside a
    wall's inflation, two people who walk closer than contact) constrain the prediction,
    not the robot's safety."""
    rows = problem.agent_rows(0)
    worst = 0.0
    for name, v in violations.items():
        if not v.numel():
            continue
        take = rows.get(name)
        part = v if take is None else v[take]
        if part.numel():
            worst = max(worst, float(part.max()))
    return worst
