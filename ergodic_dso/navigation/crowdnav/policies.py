"""Robot policies for the CrowdNav cases: the library's strategies and the reactive
baselines of the field, an ORCA robot and a social-force robot.

The baselines steer the robot with the *same code* that moves the people
(:class:`~ergodic_dso.navigation.humans.ORCA`, :class:`~ergodic_dso.navigation.humans.SocialForce`):
each step the robot is handed to the model as its person 0, with its goal and preferred
speed, and the people it senses follow as persons ``1..H`` at their observed positions and
velocities (goals unknown: each is sent on at its current velocity, which changes nothing of
the robot's reply: ORCA and the social force answer the others' current velocities). The
model's velocity for person 0 is the robot's command. The ORCA robot therefore assumes that
the people take half of every avoidance, which invisible people never do.

"Constant-velocity prediction then planning" is the library's ``ptp`` fed the
constant-velocity predictions of :class:`~ergodic_dso.navigation.crowdnav.world.CrowdNavWorld`
(its default): ``ptp`` keeps every person fixed at their prediction and plans the robot
alone against it, so no other policy is needed for it.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
import torch

from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.navigation.crowdnav.world import ORCA_OPTIONS
from ergodic_dso.navigation.humans import ORCA, HumanModel, SocialForce, WorldState
from ergodic_dso.navigation.humans.invisible import FAR_AWAY
from ergodic_dso.navigation.planning import PlannerConfig, PlanningState
from ergodic_dso.navigation.records import Plan
from ergodic_dso.navigation.strategies import STRATEGIES, Strategy, make_strategy

__all__ = [
    "POLICIES",
    "ROBOT_POLICIES",
    "ModelRobot",
    "ORCARobot",
    "SocialForceRobot",
    "make_policy",
    "robot_first_state",
]


def robot_first_state(state: PlanningState, dt: float) -> WorldState:
    """The :class:`~ergodic_dso.navigation.humans.WorldState` of a planning state with the
    robot as person 0 and the sensed people as persons ``1..H``, each sent on at their
    current velocity (goal ``x + v dt``, preferred speed ``|v|``); the state's own robot is
    put :data:`~ergodic_dso.navigation.humans.invisible.FAR_AWAY`, at rest."""
    hp = np.asarray(state.humans_pos, dtype=np.float64).reshape(-1, 2)
    hv = np.asarray(state.humans_vel, dtype=np.float64).reshape(-1, 2)
    walls = state.walls if state.walls is not None else np.zeros((0, 2, 2))
    return WorldState(
        t=state.t,
        dt=dt,
        humans_pos=np.vstack([state.robot_pos, hp]),
        humans_vel=np.vstack([state.robot_vel, hv]),
        humans_goal=np.vstack([state.robot_goal, hp + hv * dt]),
        humans_speed=np.concatenate([[state.robot_speed], np.linalg.norm(hv, axis=1)]),
        humans_radius=np.concatenate(
            [[state.robot_radius], np.asarray(state.humans_radius, dtype=np.float64)]
        ),
        robot_pos=np.full(2, FAR_AWAY),
        robot_vel=np.zeros(2),
        robot_radius=state.robot_radius,
        walls=walls,
    )


class ModelRobot(ABC):
    """A robot steered by a person model (see the module docstring): the closed loop's
    strategy interface (``name``, ``reset()``, ``plan(state) -> Plan``) without planning.

    The plan's robot preference is the one-step intent ``x + u dt`` (spread 1 mm) and its
    predictions are the state's priors; ``diagnostics["seconds"]`` is the call's time.

    Parameters
    ----------
    dt : float, the step (s)
    **options : the model's options
    """

    name = "model-robot"

    def __init__(self, dt: float, **options: Any) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.dt = float(dt)
        self.options = dict(options)
        self.model = self.make_model(**self.options)

    @abstractmethod
    def make_model(self, **options: Any) -> HumanModel:
        """The person model that steers the robot."""

    def reset(self) -> None:
        """A fresh model for a new episode."""
        self.model = self.make_model(**self.options)

    def plan(self, state: PlanningState) -> Plan:
        t0 = time.perf_counter()
        world = robot_first_state(state, self.dt)
        u = np.asarray(self.model.step(world), dtype=np.float64)[0]
        speed = float(np.linalg.norm(u))
        if speed > state.speed_limit:
            u = u * (state.speed_limit / speed)
        nxt = torch.as_tensor(np.asarray(state.robot_pos) + u * self.dt).reshape(1, 2)
        robot = GaussianPreference(nxt, 1e-6 * torch.eye(2, dtype=nxt.dtype).expand(1, 2, 2))
        diag = {"status": "reactive", "seconds": time.perf_counter() - t0}
        return Plan(self.name, robot, list(state.human_priors), u, diag)


class ORCARobot(ModelRobot):
    """The robot as an ORCA agent (:class:`~ergodic_dso.navigation.humans.ORCA` with
    CrowdNav's :data:`~ergodic_dso.navigation.crowdnav.world.ORCA_OPTIONS` unless
    ``options`` say otherwise; its speed at most the preferred speed)."""

    name = "orca"

    def make_model(self, **options: Any) -> HumanModel:
        return ORCA(**{**ORCA_OPTIONS, **options})


class SocialForceRobot(ModelRobot):
    """The robot as a social-force agent (:class:`~ergodic_dso.navigation.humans.SocialForce`,
    ``max_speed_factor=1``: it walks at its preferred speed when nothing is near)."""

    name = "social-force"

    def make_model(self, **options: Any) -> HumanModel:
        return SocialForce(**{"max_speed_factor": 1.0, **options})


#: The reactive baselines by name.
ROBOT_POLICIES: dict[str, type[ModelRobot]] = {
    "orca": ORCARobot,
    "social-force": SocialForceRobot,
}
#: Every policy name: the baselines and the library's strategies.
POLICIES = (*ROBOT_POLICIES, *STRATEGIES)


def make_policy(
    name: str, planner: PlannerConfig, **options: Any
) -> ModelRobot | Strategy:
    """A policy by name (:data:`POLICIES`): a baseline with the model ``options`` and the
    planner's ``dt``, or a strategy with the planner's settings (``options`` are refused)."""
    if name in ROBOT_POLICIES:
        return ROBOT_POLICIES[name](planner.dt, **options)
    if name in STRATEGIES:
        if options:
            raise ValueError(
                f"policy {name!r} takes its settings from the planner, not options {options}"
            )
        return make_strategy(name, planner)
    raise ValueError(f"policy must be one of {list(POLICIES)}, got {name!r}")
