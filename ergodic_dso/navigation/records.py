"""Plain records passed between strategies, the closed loop, metrics and plots."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from ergodic_dso.distributions.base import Preference

__all__ = ["Episode", "Observation", "Plan", "Robot"]


@dataclass
class Plan:
    """What a strategy's ``plan(state)`` returns.

    Attributes
    ----------
    strategy : str
        The strategy's name (``"ptp"``, ``"tsc"``, ``"dsc-gaussian"``, ``"dsc-particle"``,
        ``"ibr"``).
    robot : Preference
        The robot's planned preference over the horizon, ``(T, 2)`` space; its mean is the
        planned trajectory (the intent).
    humans : list[Preference]
        The predicted preference of each human, same ``T``.
    command : np.ndarray (2,)
        The robot's velocity command for the next step (m/s), already speed-limited.
    diagnostics : dict
        Solver status, objective, ``max_violation``, iterations, ``seconds`` (planning time)
        and anything strategy-specific.
    solution : Any
        The solver's result, used to warm-start the next call.
    """

    strategy: str
    robot: Preference
    humans: list[Preference]
    command: np.ndarray
    diagnostics: dict = field(default_factory=dict)
    solution: Any = None


@dataclass(frozen=True)
class Robot:
    """The robot's task in a closed loop.

    Attributes
    ----------
    start, goal : np.ndarray (2,), where it starts and where it heads (m)
    speed : float, its preferred speed (m/s)
    speed_limit : float, its maximum speed (m/s)
    radius : float, its body radius (m)
    """

    start: np.ndarray
    goal: np.ndarray
    speed: float
    speed_limit: float
    radius: float


class Observation(NamedTuple):
    """What the robot senses of the people at one planning time.

    ``H`` is the number of people in the planning problem, in a fixed order (``ids``); the
    strategy's warm start is only valid while ``ids`` stays the same.
    """

    # the people the robot plans with
    ids: tuple[int, ...]  # their ids, (H,)
    positions: np.ndarray  # (H, 2), last observed positions (m)
    velocities: np.ndarray  # (H, 2), m/s
    priors: list  # H Preferences, the robot's open-space predictions over the horizon
    radii: np.ndarray  # (H,), body radii (m)
    speed_limits: np.ndarray | None  # (H,) m/s, or None: the planner's default
    # everything sensed (for the record)
    seen: tuple[int, ...]  # ids of every person sensed, planned or not
    prior_means: dict  # id -> (T, 2), the prediction's mean of every person sensed


@dataclass
class Episode:
    """A closed-loop run.

    Attributes
    ----------
    scene : Scene or None
        The scene (``None`` where the surroundings are a recording).
    strategy : str
    human_model : str
        The people's model (``"cooperative"``, ...; ``"replayed"`` for recorded people).
    times : np.ndarray (K,)
        Simulation times (s), ``times[0]`` the start.
    robot_path : np.ndarray (K, 2)
    human_paths : np.ndarray (H, K, 2)
        The simulated people's paths; ``(0, 0, 2)`` where there are none (recorded people
        are in their recording).
    plans : list[Plan]
        The plan made at each of the first ``K - 1`` times (``plans[k]`` at ``times[k]``).
    human_flex : np.ndarray (H, K) or None
        The humans' realised flexibility where the human model has one (cooperative), else
        None.
    metrics : dict[str, float]
    status : str
        ``"reached"`` (everyone at their goal), ``"timeout"``, ``"failed"`` (the strategy
        raised; the paths end where it did) or a status the world ended the episode with
        (:meth:`~ergodic_dso.navigation.loop.World.ended`, e.g. ``"collision"``).
    robot : Robot or None
        The robot's task.
    observations : list[Observation]
        What the robot sensed for each plan (``observations[k]`` for ``plans[k]``).
    error : str or None
        The exception and its traceback of a failed episode.
    source : dict
        Where the episode comes from beyond the scene (e.g. a recording's name and the
        replaced person).
    """

    scene: Any
    strategy: str
    human_model: str
    times: np.ndarray
    robot_path: np.ndarray
    human_paths: np.ndarray
    plans: list[Plan] = field(default_factory=list)
    human_flex: np.ndarray | None = None
    metrics: dict = field(default_factory=dict)
    status: str = "timeout"
    robot: Robot | None = None
    observations: list[Observation] = field(default_factory=list)
    error: str | None = None
    source: dict = field(default_factory=dict)
