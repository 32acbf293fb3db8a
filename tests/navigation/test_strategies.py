"""The particle strategies' trajectory samples in plans that are motions.

With nobody near, a ``dsc-particle`` plan is the prior's reweighting that changes nothing,
so the robot should walk at its preferred speed. Its samples are anchored at the robot's
position (:meth:`~ergodic_dso.ParticlePreference.from_preference`'s ``anchored``): their
mean is the prior's intent, and the speed projection of the motion leaves it there. Without
the anchor every sample's first step is an independent draw of the prior's 0.3 m spread,
farther than a step at the speed limit, and the projection pulls the mean back.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.navigation.strategies import (
    PlannerConfig,
    PlanningState,
    make_strategy,
    straight_line_prior,
)


def _open_space_state(cfg: PlannerConfig) -> PlanningState:
    # one person far away, walking away from the robot: no constraint is near active
    h0 = np.array([0.0, 40.0])
    ph = straight_line_prior(h0, np.array([0.0, 60.0]), 1.2, cfg)
    return PlanningState(
        t=0.0, robot_pos=np.array([-2.0, 0.0]), robot_vel=np.zeros(2),
        robot_goal=np.array([8.0, 0.0]), robot_speed=1.0, robot_radius=0.3,
        humans_pos=h0[None], humans_vel=np.zeros((1, 2)), human_priors=[ph],
        humans_radius=np.array([0.3]), walls=None, speed_limit=1.5,
    )


@pytest.mark.parametrize("strategy", ["dsc-particle", "ibr"])
def test_particle_plan_in_open_space_walks_at_the_preferred_speed(strategy):
    cfg = PlannerConfig(horizon=15, n_particles=128)
    plan = make_strategy(strategy, cfg).plan(_open_space_state(cfg))
    speed = float(np.linalg.norm(plan.command))
    assert speed == pytest.approx(1.0, rel=0.1)
    # the intent over the whole horizon keeps the pace: 15 steps of 0.2 s at 1 m/s
    end = plan.robot.mean()[-1].double().numpy()
    assert end[0] - (-2.0) == pytest.approx(3.0, rel=0.1)


def test_unanchored_samples_lose_speed_to_the_projection():
    """The reason for the anchor, measured: the same plan from unanchored samples walks
    markedly slower than the anchored one."""
    cfg = PlannerConfig(horizon=15, n_particles=128)
    state = _open_space_state(cfg)
    anchored = make_strategy("dsc-particle", cfg).plan(state)
    loose = make_strategy("dsc-particle", cfg, anchored_samples=False).plan(state)
    assert np.linalg.norm(loose.command) < 0.8 * np.linalg.norm(anchored.command)


def test_robot_violation_reads_only_the_robots_rows():
    """The stop rule's violation: the robot's pairs, walls, speed and their sub-step rows
    count; a person's wall rows and the pair of two people do not."""
    from ergodic_dso.navigation.planning import robot_violation

    T, dt = 6, 0.2
    cfg = PlannerConfig(horizon=T, dt=dt)
    starts = np.array([[-2.0, 0.0], [2.0, 0.0], [2.0, 1.0]])
    priors = [straight_line_prior(s, s + np.array([1.0, 0.0]), 1.0, cfg) for s in starts]
    walls = eds.Walls(torch.tensor([[[-1.0, 2.0], [1.0, 3.0]]], dtype=torch.float64))
    motion = eds.Motion.from_speeds(torch.tensor(starts), [1.5, 1.8, 1.8], dt, 2)
    problem = eds.CouplingProblem(priors, collision_probability=0.01, radius=0.3, walls=walls,
                                  motion=motion)
    zero = {k: torch.zeros_like(v) for k, v in problem.violation_report(priors).items()}
    assert set(zero) == {"overlap", "wall", "speed", "substep_overlap", "substep_wall"}
    assert problem.pairs == [(0, 1), (0, 2), (1, 2)]
    assert robot_violation(problem, zero) == 0.0

    def only(name, row, value=5.0):
        v = {k: x.clone() for k, x in zero.items()}
        v[name][row, 3] = value
        return robot_violation(problem, v)

    # the robot's rows: pairs (0, 1) and (0, 2), its wall row, its speed row, and the
    # sub-step rows (k = 2 per pair, pair-major; 2 per agent, agent-major)
    for name, row in [("overlap", 0), ("overlap", 1), ("wall", 0), ("speed", 0),
                      ("substep_overlap", 0), ("substep_overlap", 3), ("substep_wall", 1)]:
        assert only(name, row) == 5.0, (name, row)
    # the people's rows
    for name, row in [("overlap", 2), ("wall", 1), ("wall", 2), ("speed", 2),
                      ("substep_overlap", 4), ("substep_overlap", 5), ("substep_wall", 2),
                      ("substep_wall", 5)]:
        assert only(name, row) == 0.0, (name, row)


def _crossing_state(cfg: PlannerConfig) -> PlanningState:
    """A person walking up at 1.2 m/s across the robot's line 1.5 m ahead of it."""
    h0, hv = np.array([0.0, -1.2]), np.array([0.0, 1.2])
    ph = straight_line_prior(h0, h0 + 20 * hv, 1.2, cfg)
    return PlanningState(
        t=0.0, robot_pos=np.array([-1.5, 0.0]), robot_vel=np.array([1.0, 0.0]),
        robot_goal=np.array([8.0, 0.0]), robot_speed=1.0, robot_radius=0.3,
        humans_pos=h0[None], humans_vel=hv[None], human_priors=[ph],
        humans_radius=np.array([0.3]), walls=None, speed_limit=1.5,
    )


def test_plan_motion_bounds_the_peoples_acceleration_only():
    """``human_accel_limit``: acceleration rows for the people (from their observed
    velocity), none for the robot; an observed step beyond the step bound is shortened."""
    from ergodic_dso.navigation.planning import plan_motion

    cfg = PlannerConfig(horizon=10, human_accel_limit=2.0)
    state = _crossing_state(cfg)
    priors = [straight_line_prior(state.robot_pos, state.robot_goal, 1.0, cfg),
              *state.human_priors]
    mo = plan_motion(state, priors, cfg)
    assert mo.max_turn[0] == float("inf")
    assert float(mo.max_turn[1]) == pytest.approx(2.0 * cfg.dt**2 / np.sqrt(1 + cfg.tol))
    torch.testing.assert_close(mo.last_step[1], torch.tensor([0.0, 1.2 * cfg.dt],
                                                             dtype=torch.float64))
    fast = PlanningState(**{**state.__dict__, "humans_vel": np.array([[0.0, 9.0]])})
    mo = plan_motion(fast, priors, cfg)
    assert float(torch.linalg.vector_norm(mo.last_step[1])) == pytest.approx(float(mo.max_step[1]))
    assert plan_motion(state, priors, PlannerConfig(horizon=10)).max_turn is None
    with pytest.raises(ValueError, match="human_accel_limit"):
        PlannerConfig(human_accel_limit=-1.0)


@pytest.mark.parametrize("strategy", ["tsc", "dsc-gaussian", "dsc-particle"])
def test_predicted_people_accelerate_within_the_limit(strategy):
    """Every strategy that predicts the person plans their intent within the acceleration
    bound (to the solver's tolerance), from their observed velocity; without the bound the
    same plans make the person swerve at more than 1.5 m/s^2 (measured 2.5 to 4.3)."""
    from ergodic_dso.problem.motion import accel_rows

    def worst(limit):
        cfg = PlannerConfig(horizon=10, n_particles=64, human_accel_limit=limit)
        state = _crossing_state(cfg)
        plan = make_strategy(strategy, cfg).plan(state)
        m = plan.humans[0].mean().double().unsqueeze(0)
        start = torch.as_tensor(state.humans_pos, dtype=torch.float64)
        last = torch.as_tensor(state.humans_vel * cfg.dt, dtype=torch.float64)
        rows = accel_rows(m, start, last, torch.tensor([cfg.dt**2], dtype=torch.float64))
        return float((rows.max() + 1).sqrt()), cfg.tol  # m/s^2

    bounded, tol = worst(1.0)
    assert bounded <= 1.0 * (1 + tol) ** 0.5
    assert worst(None)[0] > 1.5


def test_particle_plan_falls_back_to_the_gaussian_special_case():
    """Sixteen samples of a 5 cm prior spread, a person head-on 1.6 m ahead: no reweighting
    meets the bound (the robot would hold its position); with ``particle_fallback`` the plan
    is the Gaussian special case, which does, and says so; warm over consecutive calls, and
    outside a re-plan's evaluation budget."""
    def plan_twice(fallback):
        cfg = PlannerConfig(horizon=10, n_particles=16, prior_std=0.05,
                            particle_fallback=fallback, replan_evaluations=600)
        h0 = np.array([0.8, 0.0])
        ph = straight_line_prior(h0, np.array([-8.0, 0.0]), 1.0, cfg)
        state = PlanningState(
            t=0.0, robot_pos=np.array([-0.8, 0.0]), robot_vel=np.array([1.0, 0.0]),
            robot_goal=np.array([8.0, 0.0]), robot_speed=1.0, robot_radius=0.3,
            humans_pos=h0[None], humans_vel=np.array([[-1.0, 0.0]]), human_priors=[ph],
            humans_radius=np.array([0.3]), walls=None, speed_limit=1.5,
        )
        strategy = make_strategy("dsc-particle", cfg)
        return strategy, [strategy.plan(state), strategy.plan(state)], cfg

    _, held, cfg = plan_twice(False)
    for plan in held:
        d = plan.diagnostics
        assert d["stopped"] and not d["fallback"] and d["robot_violation"] > 10
        assert isinstance(plan.robot, eds.ParticlePreference)
    strategy, plans, cfg = plan_twice(True)
    for plan in plans:
        d = plan.diagnostics
        assert d["fallback"] and not d["stopped"] and d["passing"] == "gaussian-fallback"
        assert d["robot_violation"] <= cfg.stop_violation
        assert isinstance(plan.robot, eds.GaussianPreference)
        assert np.linalg.norm(plan.command) > 0.1
    assert strategy._fallback._last is not None
    # the fallback is a repair: its solves are outside the re-plans' evaluation budget
    assert strategy.config.replan_evaluations == 600
    assert strategy._fallback.config.replan_evaluations is None
    strategy.reset()
    assert strategy._fallback._last is None and not strategy._fallback_used
