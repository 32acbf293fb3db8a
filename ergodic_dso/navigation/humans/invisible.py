"""A wrapper that hides the robot from a human model: its people do not react to it."""

from __future__ import annotations

import dataclasses

import numpy as np

from ergodic_dso.navigation.humans.base import HumanModel, WorldState

__all__ = ["FAR_AWAY", "RobotInvisible"]

#: Where a hidden robot is put (m): farther than any model's interaction range.
FAR_AWAY = 1.0e6


class RobotInvisible(HumanModel):
    """A human model whose people do not see the robot (CrowdNav's "invisible robot").

    Every state handed to the wrapped model has the robot moved to ``(FAR_AWAY, FAR_AWAY)``
    (10^6 m), standing still. For the reactive models that is the same as no robot: ORCA
    considers agents within its ``neighbor_dist`` only (metres), and the social force of an
    agent 10^6 m away, ``exp(-d / B)``, is exactly 0 in float64. The robot's true motion
    still enters the episode's records and metrics. (A cooperative person, who plans the
    encounter with the robot, is not meant to be wrapped.)

    Parameters
    ----------
    base : HumanModel
    """

    def __init__(self, base: HumanModel) -> None:
        if not isinstance(base, HumanModel):
            raise TypeError(f"base must be a HumanModel, got {type(base).__name__}")
        self.base = base
        self.name = base.name

    @property
    def last_flexibility(self) -> np.ndarray | None:
        """The wrapped model's realised flexibility (None where it has none)."""
        return getattr(self.base, "last_flexibility", None)

    @staticmethod
    def hidden(state: WorldState) -> WorldState:
        """``state`` with the robot far away and at rest."""
        return dataclasses.replace(
            state, robot_pos=np.full(2, FAR_AWAY), robot_vel=np.zeros(2)
        )

    def reset(self, state: WorldState) -> None:
        self.base.reset(self.hidden(state))

    def step(self, state: WorldState) -> np.ndarray:
        return self.base.step(self.hidden(state))
