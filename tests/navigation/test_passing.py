"""The passing side (:mod:`ergodic_dso.navigation.passing`) and its use in the strategies.

* Starts: the right, left and yield starts move the agents that meet to either side of their
  own motion (and hold the robot), leave agents that do not meet alone, and none is made
  when nobody meets.
* The search keeps the lower objective: on a head-on encounter with the person offset to one
  side, the start on that side reaches a lower objective than the other, and the strategy's
  search chooses it and reports the choice in the plan's diagnostics.
* Ties (mirror-image plans) go to the keep-right start, whatever their last digits.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.navigation._side_search import TIE_RTOL, best_result
from ergodic_dso.navigation.passing import encounters, passing_starts, waiting
from ergodic_dso.navigation.strategies import (
    PlannerConfig,
    PlanningState,
    make_strategy,
    straight_line_prior,
)
from ergodic_dso.problem.motion import Motion

F64 = torch.float64


def _priors(lateral: float, T: int = 20):
    cfg = PlannerConfig(horizon=T)
    r0, h0 = np.array([-2.0, 0.0]), np.array([2.0, lateral])
    pr = straight_line_prior(r0, np.array([5.0, 0.0]), 1.0, cfg)
    ph = straight_line_prior(h0, np.array([-5.0, lateral]), 1.2, cfg)
    return cfg, [pr, ph], torch.tensor(np.stack([r0, h0]))


def test_starts_move_meeting_agents_to_either_side():
    cfg, priors, start = _priors(0.0)
    starts = passing_starts(priors, start, [True, True], [(0, 1)], [0.6])
    assert [s.name for s in starts] == ["right", "left", "yield"]
    e = encounters(priors, [(0, 1)], [0.6])[0]
    right, left = starts[0].preferences, starts[1].preferences
    # the robot moves in +x: its right is -y; the person moves in -x: its right is +y
    assert float(right[0].mean()[e.step, 1]) < -0.1 and float(right[1].mean()[e.step, 1]) > 0.1
    assert float(left[0].mean()[e.step, 1]) > 0.1 and float(left[1].mean()[e.step, 1]) < -0.1
    held = starts[2].preferences[0].mean()
    torch.testing.assert_close(held, start[0].expand_as(held))
    # a fixed person is not moved; the robot then moves the whole contact distance
    only = passing_starts(priors, start, [True, False], [(0, 1)], [0.6])
    torch.testing.assert_close(only[0].preferences[1].mean(), priors[1].mean())
    assert float(only[0].preferences[0].mean()[e.step, 1]) == pytest.approx(-0.6, rel=1e-6)


def test_no_start_when_nobody_meets():
    cfg, priors, start = _priors(3.0)  # 3 m apart laterally: no encounter
    assert passing_starts(priors, start, [True, True], [(0, 1)], [0.6]) == []


def test_waiting_start_holds_the_position():
    _, priors, start = _priors(0.0)
    w = waiting(priors[0], start[0])
    assert w.T == priors[0].T
    torch.testing.assert_close(w.covariance(), priors[0].covariance())


def _solve_from(problem, prefs):
    return eds.solve(problem, warm_start=prefs, tol=1e-2, max_outer=20, penalty=10.0)


def test_search_finds_the_lower_objective_of_two_starts():
    """With the person 0.25 m to the robot's left, passing it on the right (each keeping to
    its own right: the robot to -y, the person further to +y) costs less than squeezing past
    on the left; the search picks it and says so."""
    cfg, priors, start = _priors(0.25)
    mo = Motion.from_speeds(start, [1.5, 1.8], cfg.dt, 1)
    problem = eds.CouplingProblem(priors, collision_probability=0.01, radius=0.3,
                                  collision_width=0.3, motion=mo)
    starts = {s.name: s for s in passing_starts(priors, start, [True, True], [(0, 1)], [0.6])}
    right = _solve_from(problem, starts["right"].preferences)
    left = _solve_from(problem, starts["left"].preferences)
    assert right.max_violation <= 1e-2 and left.max_violation <= 1e-2
    assert right.objective < left.objective * (1 - TIE_RTOL)
    state = PlanningState(
        t=0.0, robot_pos=start[0].numpy(), robot_vel=np.zeros(2), robot_goal=np.array([5.0, 0]),
        robot_speed=1.0, robot_radius=0.3, humans_pos=start[1:].numpy(),
        humans_vel=np.zeros((1, 2)), human_priors=[priors[1]], humans_radius=np.array([0.3]),
        walls=None, speed_limit=1.5,
    )
    plan = make_strategy("dsc-gaussian", cfg).plan(state)
    assert plan.diagnostics["passing"] == "right"
    # (the strategy solves with the closed loop's budget: the same plan to 1 %)
    assert plan.diagnostics["passing_starts"]["right"]["objective"] == pytest.approx(
        right.objective, rel=1e-2
    )
    assert plan.diagnostics["max_violation"] <= cfg.tol


class _R:
    def __init__(self, objective, viol=0.0, status="converged"):
        self.objective, self.max_violation, self.status = objective, viol, status


def test_ties_go_to_the_earlier_start():
    tried = [("right", _R(10.0 + 1e-6)), ("left", _R(10.0)), ("yield", _R(30.0))]
    assert best_result(tried, 1e-2)[0] == "right"
    tried = [("right", _R(11.0)), ("left", _R(10.0)), ("yield", _R(30.0))]
    assert best_result(tried, 1e-2)[0] == "left"
    # an infeasible start loses to any feasible one; if none is feasible, the least violating
    tried = [("right", _R(1.0, 0.5)), ("left", _R(10.0)), ("yield", _R(3.0, 0.2))]
    assert best_result(tried, 1e-2)[0] == "left"
    tried = [("right", _R(1.0, 0.5)), ("yield", _R(3.0, 0.2))]
    assert best_result(tried, 1e-2)[0] == "yield"


def _walled_state(robot_pos, goal, human_pos=None):
    """A robot (and maybe a standing person) beside a thick wall ``[0, 2] x [-3, 3]``."""
    walls = np.array([[[0.0, -3.0], [2.0, 3.0]]])
    humans = np.zeros((0, 2)) if human_pos is None else np.array([human_pos], dtype=float)
    cfg = PlannerConfig(horizon=10)
    priors = [straight_line_prior(h, h, 1.0, cfg) for h in humans]
    return PlanningState(
        t=0.0, robot_pos=np.array(robot_pos, dtype=float), robot_vel=np.zeros(2),
        robot_goal=np.array(goal, dtype=float), robot_speed=1.0, robot_radius=0.3,
        humans_pos=humans, humans_vel=np.zeros_like(humans), human_priors=priors,
        humans_radius=np.full(len(humans), 0.3), walls=walls, speed_limit=1.5,
    ), cfg


def test_an_infeasible_plan_falls_back_to_waiting():
    """The prior runs straight into a thick wall 0.2 m ahead of the robot, and nobody meets
    it, so the prior is the only start; its solve ends far inside the wall's inflation
    (relative violation above 1). The strategy then also solves from the robot waiting
    where it stands, which ends near the bound, and keeps that plan. (Without the spread
    rows: with them the prior's own solve reaches the bound here, which the end checks.)"""
    state, cfg = _walled_state([-0.5, 0.0], [6.0, 0.0])
    plan = make_strategy("dsc-gaussian", replace(cfg, spread_rate=None)).plan(state)
    starts = plan.diagnostics["passing_starts"]
    assert list(starts) == ["prior", "yield"]
    assert starts["prior"]["max_violation"] > 1.0
    assert starts["yield"]["max_violation"] < 0.1 * starts["prior"]["max_violation"]
    assert plan.diagnostics["passing"] == "yield"
    assert plan.diagnostics["max_violation"] == starts["yield"]["max_violation"]
    # with the spread rows (the default) the solve from the prior stays out of the wall
    plan = make_strategy("dsc-gaussian", cfg).plan(state)
    assert list(plan.diagnostics["passing_starts"]) == ["prior"]
    assert plan.diagnostics["max_violation"] <= cfg.tol


def test_a_feasible_plan_tries_no_extra_start():
    state, cfg = _walled_state([-1.0, 0.0], [-1.0, 4.0])  # walking along the wall
    plan = make_strategy("dsc-gaussian", cfg).plan(state)
    assert plan.diagnostics["max_violation"] <= cfg.tol
    assert set(plan.diagnostics.get("passing_starts", {"prior": None})) == {"prior"}


def test_a_person_inside_a_walls_inflation_does_not_stop_the_robot():
    """A person standing within a wall's inflation (as people do beside a door frame) makes
    the person's own wall rows infeasible; the robot, far from both, still executes its
    plan: the stop rule reads the robot's rows only. (The solve cannot converge: its
    penalty grows to 1e7 on the person's rows, and the robot's rows end within a few
    per cent of their bound, the digits depending on the iterates, below the stop rule's
    10 %.)"""
    state, cfg = _walled_state([-3.0, 0.0], [-3.0, 4.0], human_pos=[0.5, 0.0])
    plan = make_strategy("dsc-gaussian", cfg).plan(state)
    viol = plan.solution.violations
    assert float(viol["wall"][1].max()) > cfg.stop_violation  # the person's, not met
    assert plan.diagnostics["max_violation"] > 10 * cfg.stop_violation
    assert plan.diagnostics["robot_violation"] <= 0.5 * cfg.stop_violation
    assert not plan.diagnostics["stopped"]
    assert np.linalg.norm(plan.command) > 0.5
