"""The interface of a human model and the world state it is handed every step."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ergodic_dso.navigation.planning import PlannerConfig

__all__ = ["HumanModel", "WorldState"]


def _as_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """Convert ``value`` to a float64 array and check its shape (``None`` entries are free)."""
    arr = np.asarray(value, dtype=np.float64)
    ok = arr.ndim == len(shape) and all(
        s is None or s == n for s, n in zip(shape, arr.shape, strict=True)
    )
    if not ok:
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


@dataclass
class WorldState:
    """Snapshot of the scene handed to a :class:`HumanModel` at every step.

    All arrays are converted to ``float64`` numpy arrays on construction.

    Parameters
    ----------
    t : float
        Simulation time in seconds.
    dt : float
        Length of the coming step in seconds; the returned velocities are held for ``dt``.
    humans_pos : np.ndarray, shape (H, 2)
        Human positions in metres.
    humans_vel : np.ndarray, shape (H, 2)
        Human velocities in metres per second.
    humans_goal : np.ndarray, shape (H, 2)
        Human goal positions.
    humans_speed : np.ndarray, shape (H,)
        Preferred (unobstructed walking) speeds in metres per second.
    humans_radius : np.ndarray, shape (H,)
        Human body radii in metres.
    robot_pos : np.ndarray, shape (2,)
        Robot position.
    robot_vel : np.ndarray, shape (2,)
        Robot velocity.
    robot_radius : float
        Robot radius in metres.
    walls : np.ndarray, shape (R, 2, 2)
        Axis-aligned wall boxes: ``walls[r, 0] = (xmin, ymin)``, ``walls[r, 1] = (xmax, ymax)``.
        ``R`` may be zero.
    robot_goal : np.ndarray, shape (2,), optional
        The robot's goal, for models that plan the encounter (:class:`Cooperative
        <ergodic_dso.navigation.humans.cooperative.Cooperative>`); ``None`` where unknown.
    """

    t: float
    dt: float
    humans_pos: np.ndarray
    humans_vel: np.ndarray
    humans_goal: np.ndarray
    humans_speed: np.ndarray
    humans_radius: np.ndarray
    robot_pos: np.ndarray
    robot_vel: np.ndarray
    robot_radius: float
    walls: np.ndarray
    robot_goal: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t = float(self.t)
        self.dt = float(self.dt)
        if not self.dt > 0.0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        self.humans_pos = _as_array("humans_pos", self.humans_pos, (None, 2))
        h = self.humans_pos.shape[0]
        self.humans_vel = _as_array("humans_vel", self.humans_vel, (h, 2))
        self.humans_goal = _as_array("humans_goal", self.humans_goal, (h, 2))
        self.humans_speed = _as_array("humans_speed", self.humans_speed, (h,))
        self.humans_radius = _as_array("humans_radius", self.humans_radius, (h,))
        self.robot_pos = _as_array("robot_pos", self.robot_pos, (2,))
        self.robot_vel = _as_array("robot_vel", self.robot_vel, (2,))
        self.robot_radius = float(self.robot_radius)
        walls = np.asarray(self.walls, dtype=np.float64)
        if walls.size == 0:
            walls = walls.reshape(0, 2, 2)
        self.walls = _as_array("walls", walls, (None, 2, 2))
        if self.robot_goal is not None:
            self.robot_goal = _as_array("robot_goal", self.robot_goal, (2,))

    @property
    def n_humans(self) -> int:
        """Number of humans ``H``."""
        return int(self.humans_pos.shape[0])


class HumanModel(ABC):
    """A policy that moves the humans of a scene, reacting to each other and to the robot.

    Subclasses implement :meth:`step`; stateful ones also :meth:`reset`. The robot's motion is
    read from the state each step and never controlled by the model.
    """

    name: str = "human-model"

    @classmethod
    def from_options(
        cls,
        planner: PlannerConfig | None = None,
        robot_speed: float | None = None,
        **options: Any,
    ) -> HumanModel:
        """The model built by :func:`~ergodic_dso.navigation.humans.make_human_model`.

        ``planner`` (the robot's :class:`~ergodic_dso.navigation.strategies.PlannerConfig`)
        and ``robot_speed`` (its preferred speed, m/s) are what the simulator knows of the
        episode; a model that plans reads them, the others ignore them. ``options`` are the
        constructor's keyword arguments.
        """
        return cls(**options)

    def reset(self, state: WorldState) -> None:  # noqa: B027 (optional hook)
        """Prepare for a new episode; called once with the initial state.

        Parameters
        ----------
        state : WorldState
            Initial state of the episode.
        """

    @abstractmethod
    def step(self, state: WorldState) -> np.ndarray:
        """Velocities of the humans for the coming ``state.dt``.

        Parameters
        ----------
        state : WorldState
            Current state (humans and robot).

        Returns
        -------
        np.ndarray, shape (H, 2)
            New human velocities, float64; the simulator integrates ``pos += vel * dt``.
        """

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"
