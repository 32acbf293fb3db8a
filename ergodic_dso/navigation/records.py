"""Plain records passed between strategies, the simulator, metrics and plots."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ergodic_dso.distributions.preferences import Preference

__all__ = ["Episode", "Plan"]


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


@dataclass
class Episode:
    """A closed-loop run.

    Attributes
    ----------
    scene : Scene
    strategy : str
    human_model : str
    times : np.ndarray (K,)
        Simulation times, ``times[0] = 0``.
    robot_path : np.ndarray (K, 2)
    human_paths : np.ndarray (H, K, 2)
    plans : list[Plan]
        The plan made at each of the first ``K - 1`` times (``plans[k]`` at ``times[k]``).
    human_flex : np.ndarray (H, K) or None
        The humans' realised flexibility where the human model has one (cooperative), else
        None.
    metrics : dict[str, float]
    status : str
        ``"reached"`` (everyone at their goal), ``"timeout"`` or ``"failed: ..."``.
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
