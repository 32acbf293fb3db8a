"""Optimal reciprocal collision avoidance (RVO2), through ``pyrvo`` (imported when
constructed)."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

from ergodic_dso.navigation.humans._shared import (
    INSTALL_HINT,
    box_polygons,
    cap_speed,
    goal_velocity,
)
from ergodic_dso.navigation.humans.base import HumanModel, WorldState

__all__ = ["ORCA"]


def _import_pyrvo() -> ModuleType:
    try:
        import pyrvo
    except ImportError as exc:
        raise ImportError(
            "ORCA needs the `pyrvo` package (RVO2 bindings); " + INSTALL_HINT.format(pkg="pyrvo")
        ) from exc
    return pyrvo


class ORCA(HumanModel):
    """Optimal reciprocal collision avoidance (van den Berg et al. 2011) of RVO2 via ``pyrvo``.

    One ``pyrvo.RVOSimulator`` per episode, with time step ``dt``, holds the ``H`` humans and,
    as agent ``H``, the robot. Every step all agents' positions and velocities are set from the
    world state, each human's preferred velocity points to its goal at its preferred speed
    (shortened so as not to overshoot, zero within ``goal_tolerance``), the robot's preferred
    velocity is its current velocity, and one ``do_step`` gives the humans' new velocities.
    Wall boxes are obstacles (counter-clockwise polygons, then ``process_obstacles``).

    ORCA assumes that the other agent takes half of the avoidance. The robot does not (its
    velocity is overwritten from the state), so a human only gets its half per step; re-planned
    every step this still kept the radii apart against a robot walking straight at the human
    (0.61 m for radii summing to 0.6 m). ``radius_margin`` inflates all radii in the avoidance
    for extra room. ORCA plans no paths: a goal behind a wall leaves the human standing at it.

    RVO2 computes in single precision; the returned velocities are float64 and capped at the
    maximum speed in float64.

    Parameters
    ----------
    neighbor_dist : float, default 5.0
        Distance (m) within which other agents are considered.
    max_neighbors : int, default 10
        Maximum number of agents considered.
    time_horizon : float, default 3.0
        Time (s) over which collisions with other agents are avoided.
    time_horizon_obst : float, default 1.0
        Time (s) over which collisions with walls are avoided.
    max_speed_factor : float, default 1.5
        Maximum speed as a multiple of each human's preferred speed.
    radius_margin : float, default 0.0
        Added to every agent's radius (m) in the avoidance.
    goal_tolerance : float, default 0.1
        Distance to the goal (m) within which a human stops.

    Raises
    ------
    ImportError
        If ``pyrvo`` is not installed.
    """

    name = "orca"

    def __init__(
        self,
        neighbor_dist: float = 5.0,
        max_neighbors: int = 10,
        time_horizon: float = 3.0,
        time_horizon_obst: float = 1.0,
        max_speed_factor: float = 1.5,
        radius_margin: float = 0.0,
        goal_tolerance: float = 0.1,
    ) -> None:
        self._rvo = _import_pyrvo()
        if not max_speed_factor > 0.0:
            raise ValueError(f"max_speed_factor must be positive, got {max_speed_factor}")
        self.neighbor_dist = float(neighbor_dist)
        self.max_neighbors = int(max_neighbors)
        self.time_horizon = float(time_horizon)
        self.time_horizon_obst = float(time_horizon_obst)
        self.max_speed_factor = float(max_speed_factor)
        self.radius_margin = float(radius_margin)
        self.goal_tolerance = float(goal_tolerance)
        self._sim: Any = None
        self._n_humans = -1

    def _robot_max_speed(self, state: WorldState) -> float:
        return max(float(np.linalg.norm(state.robot_vel)), 1e-3)

    def reset(self, state: WorldState) -> None:
        h = state.n_humans
        radius = float(state.humans_radius.max()) if h else 0.3
        sim = self._rvo.RVOSimulator(
            state.dt, self.neighbor_dist, self.max_neighbors, self.time_horizon,
            self.time_horizon_obst, radius + self.radius_margin, 1.0,
        )
        for i in range(h):
            sim.add_agent((float(state.humans_pos[i, 0]), float(state.humans_pos[i, 1])))
        sim.add_agent((float(state.robot_pos[0]), float(state.robot_pos[1])))
        for polygon in box_polygons(state.walls):
            sim.add_obstacle(polygon)
        sim.process_obstacles()
        self._sim = sim
        self._n_humans = h

    def step(self, state: WorldState) -> np.ndarray:
        h = state.n_humans
        if self._sim is None or h != self._n_humans:
            self.reset(state)
        if h == 0:
            return np.zeros((0, 2))
        sim = self._sim
        sim.set_time_step(state.dt)
        max_speed = self.max_speed_factor * state.humans_speed
        pref = goal_velocity(
            state.humans_pos, state.humans_goal, state.humans_speed, state.dt,
            self.goal_tolerance,
        )
        for i in range(h):
            sim.set_agent_position(i, tuple(state.humans_pos[i].tolist()))
            sim.set_agent_velocity(i, tuple(state.humans_vel[i].tolist()))
            sim.set_agent_pref_velocity(i, tuple(pref[i].tolist()))
            sim.set_agent_radius(i, float(state.humans_radius[i]) + self.radius_margin)
            sim.set_agent_max_speed(i, float(max_speed[i]))
        robot_vel = tuple(state.robot_vel.tolist())
        sim.set_agent_position(h, tuple(state.robot_pos.tolist()))
        sim.set_agent_velocity(h, robot_vel)
        sim.set_agent_pref_velocity(h, robot_vel)
        sim.set_agent_radius(h, state.robot_radius + self.radius_margin)
        sim.set_agent_max_speed(h, self._robot_max_speed(state))
        sim.do_step()
        vel = np.array([sim.get_agent_velocity(i).to_tuple() for i in range(h)], dtype=np.float64)
        vel = cap_speed(vel, max_speed)
        return np.where(np.isfinite(vel), vel, 0.0)
