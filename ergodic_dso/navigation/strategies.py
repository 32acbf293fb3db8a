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

Their settings and the state they plan from are :mod:`ergodic_dso.navigation.planning`'s
(re-exported here); the choice among the solves of the passing-side search is
``navigation/_side_search.py``'s.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.distributions.particles import ParticlePreference, TrajectorySampler
from ergodic_dso.measures.walls import Walls
from ergodic_dso.navigation._side_search import (  # noqa: F401 (TIE_RTOL: importable here)
    TIE_RTOL,
    SideMemory,
    best_result,
    passing_record,
    solve_on_samples,
)
from ergodic_dso.navigation.passing import particle_sides, passing_starts, yield_start
from ergodic_dso.navigation.planning import (
    PAIRS,
    PlannerConfig,
    PlanningState,
    plan_motion,
    robot_violation,
    straight_line_prior,
    within_speed,
)
from ergodic_dso.navigation.records import Plan
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.problem.motion import Motion, project_trajectories
from ergodic_dso.solvers import (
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
        self._sides = SideMemory()
        self._plan_motion: Motion | None = None
        self._fallback_used = False  # whether the last plan came from a fallback planner

    def reset(self) -> None:
        """Forget the warm start (a new episode)."""
        self._last = None
        self._passing = None
        self._sides = SideMemory()
        self._fallback_used = False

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
            last = self._last if cfg.warm_start else None
            problem = problem.with_motion(_anchored(self._plan_motion, problem, last))
        warm = self._warm_start(problem)
        if cfg.keep_right > 0 and problem.motion is None:
            warm = nudge_right(warm if warm is not None else problem.init, cfg.keep_right)
        self._passing = None
        result = self.solve(problem, warm)
        if problem.motion is not None:
            result = within_speed(problem, result, cfg.tol)
        self._last = result
        robot = result.preferences[0]
        command = self.command(robot, state)
        robot_viol = robot_violation(problem, result.violations)
        unsafe = cfg.stop_violation is not None and robot_viol > cfg.stop_violation
        if unsafe:
            # no plan meets the safety bounds: hold the position (always a motion) rather
            # than execute a plan through a wall or a person
            command = np.zeros_like(command)
        diag = {
            "status": result.status,
            "objective": result.objective,
            "max_violation": result.max_violation,
            "robot_violation": robot_viol,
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
        diag["fallback"] = self._fallback_used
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
        """A plan that is a motion; a re-plan whose warm plan can be executed makes at most
        two solves.

        The starts: the passing basins of the pairs that meet
        (:func:`~ergodic_dso.navigation.passing.passing_starts`: ``"right"``, ``"left"``,
        ``"yield"``), the robot waiting where it stands (``"yield"``) and the priors
        (``"prior"``).

        * The first plan of an episode (no warm start): from every basin (from the priors
          where nobody meets); from waiting and the priors too when the best of these
          misses ``tol``.
        * A re-plan: from the previous plan shifted by a step (with its multipliers). While
          pairs meet, every ``side_check_every`` re-plans, also from one basin of that warm
          start other than the plan's own (in turn, :class:`SideMemory`), solved beside the
          warm solve (``solve_threads``). Otherwise, when the warm solve does not converge,
          or misses ``tol``, from *one* other start of its result, the starts other than
          the plan's own in turn. With ``replan_evaluations`` every check follows the warm
          solve: when that meets ``tol``, the check gets what it left (it waits for a
          re-plan that leaves ``max_inner``) and is kept only if it converges; a warm solve
          that misses ``tol`` gets a full solve.
        * When the best so far cannot be executed (relative violation above
          ``stop_violation``, or ``tol`` without a stop rule): from every start.

        The solves of a plan that do not depend on each other (the first plan's starts, a
        due check and the warm solve, the search from every start) run on up to
        ``solve_threads`` threads; each is the same solve on any number. The feasible
        result of least objective is kept (else the least violating one;
        :func:`best_result`). Records the choice in ``self._passing``."""
        cfg = self.config
        opts = dict(cfg.solver_options(), penalty=max(self.penalty, MOTION_PENALTY))
        last = self._last if cfg.warm_start else None
        limit = cfg.stop_violation if cfg.stop_violation is not None else cfg.tol
        memory = self._sides
        free = [m != "fixed" for m in problem.modes]
        contact = [float(problem.radii[i] + problem.radii[j]) for i, j in problem.pairs]

        def starts(prefs: list[Preference], extra: bool) -> dict[str, dict[str, Any]]:
            """The starts from ``prefs`` (name: the keywords of its solve): the passing
            basins and, with ``extra``, waiting and the priors."""
            out: dict[str, dict[str, Any]] = {}
            if cfg.passing_sides:
                for st in passing_starts(prefs, problem.motion.start, free, problem.pairs,
                                         contact):
                    out[st.name] = {"warm_start": st.preferences}
            if extra:
                held = yield_start(prefs, problem.motion.start, free)
                if "yield" not in out and held is not None:
                    out["yield"] = {"warm_start": held.preferences}
                out["prior"] = {}
            return out

        def one(cands: dict[str, dict[str, Any]], first: SolveResult | None, budgeted: bool
                ) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
            """One start of ``cands`` (the next in turn) and, when ``budgeted``, the budget
            of its solve (the evaluations the warm solve ``first`` left of
            ``replan_evaluations``)."""
            budget: dict[str, Any] = {}
            if budgeted and cfg.replan_evaluations is not None and first is not None:
                left = cfg.replan_evaluations - first.evaluations
                if left < cfg.max_inner:  # too little left: the check waits
                    return {}, {}
                budget = {"max_evaluations": left}
            pick = memory.pick(list(cands)) if cands else None
            return ({}, {}) if pick is None else ({pick: cands[pick]}, budget)

        tried: list[tuple[str, SolveResult]] = []
        check: dict[str, Any] = {}  # the budget of a check (empty: none)
        replan = warm is not None and last is not None and len(last.preferences) == problem.A
        if replan:
            shifted = receding_candidates(last, problem.T)[0]
            due = memory.due(cfg.side_check_every)  # (counts the re-plan)
            # without a budget, a due check starts from a basin of the warm start and runs
            # beside the warm solve
            beside: dict[str, dict[str, Any]] = {}
            if due and cfg.replan_evaluations is None:
                beside, _ = one(starts(shifted.preferences, extra=False), None, False)
            solved = self._solve_all(problem, {"warm": {"candidates": [shifted]}, **beside},
                                     {}, opts)
            first = solved[0][1]
            tried += solved
            if first.max_violation > limit:
                todo = {n: kw for n, kw in starts(first.preferences, extra=True).items()
                        if n not in beside}
            elif beside:
                todo = {}
            elif first.max_violation > cfg.tol:  # a repair: never budgeted
                todo, check = one(starts(first.preferences, extra=True), first, False)
            elif not first.converged:  # within tol: the other start may improve it
                todo, check = one(starts(first.preferences, extra=True), first, True)
            elif due:
                todo, check = one(starts(first.preferences, extra=False), first, True)
            else:
                todo = {}
        else:
            todo = starts(problem.init, extra=False) or {"prior": {}}
        tried += self._solve_all(problem, todo, check, opts)
        # a check cut short by its budget is not compared: an augmented Lagrangian iterate
        # approaches the bound from outside, its objective below the optimum's
        pool = [(n, r) for n, r in tried if not check or n == "warm" or r.converged]
        name, best = best_result(pool, cfg.tol)
        if best.max_violation > (limit if replan else cfg.tol):
            # No start led to a plan that can be executed (the first plan: none met the
            # bounds). A warm start, or the prior whose straight line may run into a door
            # frame, can sit where a constraint has no gradient, deep inside a wall; the
            # robot waiting where it stands cannot: solve from every start not yet tried.
            names = {n for n, _ in tried}
            rest = {n: kw for n, kw in starts(tried[0][1].preferences, extra=True).items()
                    if n not in names}
            tried += self._solve_all(problem, rest, {}, opts)
            name, best = best_result(tried, cfg.tol)
        memory.chose(name)
        self._passing = passing_record(name, tried)
        return best

    def _solve_all(self, problem: CouplingProblem, todo: dict[str, dict[str, Any]],
                   check: dict[str, Any], opts: dict[str, Any]
                   ) -> list[tuple[str, SolveResult]]:
        """``solve(problem, **kw, **check, **opts)`` for each start ``name: kw`` of ``todo``,
        in its order, on up to ``solve_threads`` threads (the compiled inner solves release
        the GIL). The solves share nothing, so the results do not depend on the threads."""
        items = list(todo.items())
        threads = min(self.config.solve_threads, len(items))
        if threads <= 1:
            return [(n, solve(problem, **kw, **check, **opts)) for n, kw in items]
        problem.array_path()  # (the problem's evaluator and fast path, built once, here)
        with ThreadPoolExecutor(threads) as pool:
            futures = [pool.submit(solve, problem, **kw, **check, **opts) for _, kw in items]
            return [(n, f.result()) for (n, _), f in zip(items, futures, strict=True)]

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


def _anchored(motion: Motion, problem: CouplingProblem, last: SolveResult | None) -> Motion:
    """``motion`` with the spread rows' ``L^{-1}`` of a re-plan (``Motion.spread_anchor``):
    each agent's factor at step 1 of the last plan, what it said for the present (the agents
    have moved a step along it), where that plan has one; the prior's step 0 for the others.
    ``motion`` itself (the priors' step 0 for everybody) without a spread bound, an agent
    whose covariance is optimised, or a last plan of these agents. ``problem``: the plan's
    problem before its motion is attached."""
    if (motion.max_spread_step is None or last is None or len(last.preferences) != problem.A
            or "mean+cov" not in problem.modes):
        return motion
    rows = []
    for i, p in enumerate(last.preferences):
        ref = problem.references[i]
        if isinstance(p, GaussianPreference) and p.T >= 2 and p.d == problem.d:
            rows.append(p.cholesky[1].to(problem.dtype))
        elif isinstance(ref, GaussianPreference):
            rows.append(ref.cholesky[0].to(problem.dtype))
        else:  # (no spread rows for this agent)
            rows.append(torch.zeros(problem.d, problem.d, dtype=problem.dtype,
                                    device=problem.device))
    return replace(motion, spread_anchor=torch.stack(rows))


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
    """:func:`~ergodic_dso.solvers.receding_candidates` of the previous ``result`` (shifted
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

    With plans that are motions, a call whose best reweighting still violates the robot's
    rows beyond ``PlannerConfig.stop_violation`` falls back to the Gaussian special case of
    the same problem (:meth:`_gaussian_fallback`; ``Plan.diagnostics["fallback"]``): the
    samples of the robot start where it stands, and with few of them no mixture may lead
    past a person, where a Gaussian intent can still move anywhere within its speed.
    """

    name = "dsc-particle"

    def __init__(self, config: PlannerConfig | None = None, **overrides: Any) -> None:
        super().__init__(config, **overrides)
        self._fallback: GaussianDSC | None = None  # the Gaussian planner of the fallback
        # per agent (and whether the samples are anchored): its prior's trajectory sampler
        self._samplers: dict[tuple[int, bool], TrajectorySampler] = {}

    def reset(self) -> None:
        super().reset()
        if self._fallback is not None:
            self._fallback.reset()

    def solve(self, problem: CouplingProblem, warm: list[Preference] | None) -> SolveResult:
        """The exact-dual solver (:func:`ergodic_dso.solvers.dual.solve_dual`), from the previous
        call's weights shifted by a step (see the class) or from the priors' weights.
        Multipliers are not carried over (measured: no faster)."""
        cfg = self.config
        last = self._last if warm is not None and cfg.warm_start else None
        start = None
        if (
            cfg.particle_warm_start
            and last is not None
            and len(last.preferences) == problem.A
            and all(isinstance(p, ParticlePreference) for p in last.preferences)  # (fallback)
        ):
            start = [shift_preference(p) for p in last.preferences]  # (the solver uses weights)
        if cfg.particle_method == "moving":
            self._passing = None
            moved = problem.with_modes(
                [m if m == "fixed" else "weights+positions" for m in problem.modes])
            return self._gaussian_fallback(problem, solve(moved, method="moving"))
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
            best = solve(problem, method="trajectory-dual", **opts)
        else:
            # a mixture of samples on both sides of a person has its mean (the intent the
            # robot walks to) between them: solve on one side's samples at a time
            best = self._solve_sides(problem, dict(sides), opts)
        return self._gaussian_fallback(problem, best)

    def _solve_sides(self, problem: CouplingProblem, sides: dict[str, Any], opts: dict
                     ) -> SolveResult:
        """The passing side of a particle plan (:func:`solve_on_samples` on each side's
        samples ``sides``): the first plan of an episode solves both sides; a re-plan solves
        the side of the last plan, and the other side too where that solve does not converge
        to a feasible plan, or every ``side_check_every`` re-plans. Keeps the feasible result
        of least objective (ties to the side solved first). Records the choice in
        ``self._passing``."""
        cfg = self.config
        memory = self._sides
        names = list(sides)
        if cfg.warm_start and self._last is not None and memory.basin in sides:
            own = memory.basin
            tried = [(own, solve_on_samples(problem, sides[own], opts))]
            first = tried[0][1]
            if not (first.converged and first.max_violation <= cfg.tol):
                rest = [n for n in names if n != own]
            elif memory.due(cfg.side_check_every):
                rest = [n for n in [memory.pick(names)] if n is not None]
            else:
                rest = []
            tried += [(n, solve_on_samples(problem, sides[n], opts)) for n in rest]
        else:
            tried = [(n, solve_on_samples(problem, m, opts)) for n, m in sides.items()]
        name, best = best_result(tried, cfg.tol)
        memory.chose(name)
        self._passing = passing_record(name, tried)
        return best

    def _gaussian_fallback(self, problem: CouplingProblem, best: SolveResult) -> SolveResult:
        """``best``, or, where its rows that involve the robot violate
        ``PlannerConfig.stop_violation`` (no reweighting of the samples is safe: the robot
        would hold its position) and ``PlannerConfig.particle_fallback`` is on, the Gaussian
        special case of the same problem (``dsc-gaussian``'s means and spreads, the same
        priors, bounds and motion, solved from its starts: passing sides, waiting, the
        priors) when that violates the robot's rows less. The Gaussian planner keeps its own
        warm start only over consecutive fallbacks; a fallback is a repair, so its solves are
        outside ``PlannerConfig.replan_evaluations``."""
        cfg = self.config
        used = self._fallback_used
        self._fallback_used = False
        limit = cfg.stop_violation
        if not cfg.particle_fallback or limit is None:
            return best
        own = robot_violation(problem, best.violations)
        if own <= limit:
            return best
        if self._fallback is None:  # a repair: outside the re-plans' evaluation budget
            self._fallback = GaussianDSC(replace(cfg, replan_evaluations=None))
        if not used:
            self._fallback.reset()
        gaussian = self._fallback.build_problem(
            list(problem.priors), [float(r) for r in problem.radii], problem.walls
        ).with_motion(problem.motion)
        result = self._fallback.solve(gaussian, self._fallback._warm_start(gaussian))
        self._fallback._last = result
        if robot_violation(gaussian, result.violations) >= own:
            return best
        self._fallback_used = True
        self._passing = {"chosen": "gaussian-fallback",
                         "starts": (self._fallback._passing or {}).get("starts", {})}
        return result

    def _particles(self, priors: list[Preference]) -> list[ParticlePreference]:
        """Agent ``k``'s trajectory samples of its prior from the seed ``seed * 1000 + k`` at
        every call (its :class:`~ergodic_dso.distributions.particles.TrajectorySampler`,
        which keeps a Gaussian prior's draws)."""
        cfg = self.config
        anchored = self._plan_motion is not None and cfg.anchored_samples
        out = []
        for k, p in enumerate(priors):
            if isinstance(p, ParticlePreference):
                out.append(p)
                continue
            sampler = self._samplers.get((k, anchored))
            if sampler is None:
                sampler = self._samplers[(k, anchored)] = TrajectorySampler(
                    cfg.n_particles, cfg.seed * 1000 + k, lengthscale=cfg.gp_lengthscale,
                    dt=cfg.dt, anchored=anchored,
                )  # fmt: skip
            out.append(sampler.sample(p, bandwidth=cfg.bandwidth))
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
        turns = motion.max_turn
        feasible = [
            ParticlePreference(
                project_trajectories(
                    p.particles, motion.start[i].to(p.particles), float(motion.max_step[i]),
                    None if turns is None else motion.last_step[i],
                    math.inf if turns is None else float(turns[i]),
                ),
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
