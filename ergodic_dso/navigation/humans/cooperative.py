"""The cooperative human: plans the encounter with the robot's own distribution space
coupling, from its point of view, and walks its own plan."""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any

import numpy as np

from ergodic_dso.navigation.humans.base import HumanModel, WorldState
from ergodic_dso.navigation.planning import PlannerConfig, PlanningState, straight_line_prior
from ergodic_dso.navigation.strategies import GaussianDSC

__all__ = ["Cooperative"]

#: Speed limits of the cooperative human's plan, as a multiple of each agent's preferred speed.
SPEED_LIMIT_FACTOR = 1.5


class Cooperative(HumanModel):
    """A cooperative human: solves the same Gaussian distribution space coupling from its own
    point of view, with its own true flexibility, and walks to the first step of its intent.

    The human assumes the robot follows the robot's open-space prior (it does not see the
    robot's plan), plans both preferences jointly with the same planner as the robot's
    ``dsc-gaussian`` (motions, passing sides, warm starts), with speed limits of 1.5 times
    each agent's preferred speed, and executes its own intent. Its realised flexibility is
    the trace of its planned covariance at the first step (:attr:`last_flexibility`).

    Parameters
    ----------
    config : PlannerConfig, the human's planner settings (horizon, bounds)
    true_std : float, optional, the human's own open-space spread (default the config's)
    robot_speed : float, the robot's preferred speed the human assumes (m/s)
    """

    name = "cooperative"

    def __init__(
        self,
        config: PlannerConfig | None = None,
        true_std: float | None = None,
        robot_speed: float = 1.0,
    ) -> None:
        self.config = config or PlannerConfig()
        self.true_std = true_std
        self.robot_speed = robot_speed
        self._planner = GaussianDSC(self.config)
        self.last_flexibility: np.ndarray | None = None
        self.last_plan = None

    @classmethod
    def from_options(
        cls,
        planner: PlannerConfig | None = None,
        robot_speed: float | None = None,
        **options: Any,
    ) -> Cooperative:
        """The robot's ``planner`` settings with the :class:`PlannerConfig` fields among
        ``options`` replaced, ``true_std`` from ``options`` and the robot's preferred speed
        (1 m/s when not given); any other option is a ValueError."""
        planner_fields = {f.name for f in fields(PlannerConfig)}
        unknown = [k for k in options if k not in planner_fields and k != "true_std"]
        if unknown:
            raise ValueError(
                f"human options {unknown} are not options of the cooperative human "
                f"(true_std, robot_speed or PlannerConfig fields)"
            )
        overrides = {k: v for k, v in options.items() if k in planner_fields}
        config = replace(planner or PlannerConfig(), **overrides)
        speed = 1.0 if robot_speed is None else float(robot_speed)
        return cls(config, true_std=options.get("true_std"), robot_speed=speed)

    def reset(self, state: WorldState) -> None:
        self._planner.reset()
        self.last_flexibility = None
        self.last_plan = None

    def _view(self, state: WorldState) -> PlanningState:
        """The encounter as the human plans it: both agents from their open-space priors,
        the robot heading for its goal (else on along its velocity for the horizon)."""
        cfg = self.config
        H = state.n_humans
        robot_goal = state.robot_goal
        robot_goal = (
            state.robot_pos + state.robot_vel * cfg.horizon * cfg.dt
            if robot_goal is None
            else robot_goal
        )
        priors = [
            straight_line_prior(
                state.humans_pos[h],
                state.humans_goal[h],
                float(state.humans_speed[h]),
                cfg,
                std=self.true_std,
            )
            for h in range(H)
        ]
        robot_speed = max(self.robot_speed, 1e-3)
        return PlanningState(
            t=state.t,
            robot_pos=np.asarray(state.robot_pos, dtype=np.float64),
            robot_vel=np.asarray(state.robot_vel, dtype=np.float64),
            robot_goal=np.asarray(robot_goal, dtype=np.float64),
            robot_speed=robot_speed,
            robot_radius=float(state.robot_radius),
            humans_pos=np.asarray(state.humans_pos, dtype=np.float64),
            humans_vel=np.asarray(state.humans_vel, dtype=np.float64),
            human_priors=priors,
            humans_radius=np.asarray(state.humans_radius, dtype=np.float64),
            walls=state.walls,
            speed_limit=SPEED_LIMIT_FACTOR * robot_speed,
            humans_speed_limit=SPEED_LIMIT_FACTOR
            * np.asarray(state.humans_speed, dtype=np.float64),
        )

    def step(self, state: WorldState) -> np.ndarray:
        cfg = self.config
        H = state.n_humans
        if H == 0:
            return np.zeros((0, 2))
        view = self._view(state)
        plan = self._planner.plan(view)
        vel = np.zeros((H, 2))
        flex = np.zeros(H)
        for h in range(H):
            p = plan.humans[h]
            target = p.mean()[0].detach().double().numpy()
            v = (target - state.humans_pos[h]) / cfg.dt
            limit = float(view.humans_speed_limit[h])
            s = float(np.linalg.norm(v))
            vel[h] = v if s <= limit else v * limit / s
            flex[h] = float(p.flexibility()[0])
        self.last_flexibility = flex
        self.last_plan = plan
        return vel
