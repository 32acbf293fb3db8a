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
