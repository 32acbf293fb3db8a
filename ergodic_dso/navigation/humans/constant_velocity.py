"""The non-reactive baseline: every human keeps its velocity."""

from __future__ import annotations

import numpy as np

from ergodic_dso.navigation.humans._shared import goal_velocity
from ergodic_dso.navigation.humans.base import HumanModel, WorldState

__all__ = ["ConstantVelocity"]


class ConstantVelocity(HumanModel):
    """Non-reactive baseline: every human keeps its current velocity.

    A human standing still walks straight to its goal at its preferred speed. A human whose
    straight path reaches its goal in the coming step is cut short there, and a human within
    ``goal_tolerance`` of its goal stops. Walls and the robot are ignored.

    Parameters
    ----------
    goal_tolerance : float, default 0.1
        Distance to the goal (m) within which a human stops.
    """

    name = "constant-velocity"

    def __init__(self, goal_tolerance: float = 0.1) -> None:
        self.goal_tolerance = float(goal_tolerance)

    def step(self, state: WorldState) -> np.ndarray:
        pos, goal, dt = state.humans_pos, state.humans_goal, state.dt
        vel = state.humans_vel.copy()
        still = np.linalg.norm(vel, axis=1) == 0.0
        vel[still] = goal_velocity(
            pos[still], goal[still], state.humans_speed[still], dt, self.goal_tolerance
        )
        # a straight step that passes its goal ends at the point closest to the goal
        delta = goal - pos
        vv = np.einsum("ij,ij->i", vel, vel)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(vv > 0.0, np.einsum("ij,ij->i", delta, vel) / (vv * dt), np.inf)
        closest = pos + vel * (np.clip(s, 0.0, 1.0) * dt)[:, None]
        reaches = (s < 1.0) & (np.linalg.norm(goal - closest, axis=1) <= self.goal_tolerance)
        vel[reaches] *= np.clip(s[reaches], 0.0, 1.0)[:, None]
        vel[np.linalg.norm(delta, axis=1) <= self.goal_tolerance] = 0.0
        return vel
