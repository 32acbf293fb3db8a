r"""The CrowdNav metrics of one episode, from its sampled paths.

Positions are sampled every ``dt`` on the time grid ``times`` (``K`` samples, ``K - 1``
steps); between samples everybody moves linearly (every model holds its velocity for the
step). For step ``k = 1..K-1`` (from ``t_{k-1}`` to ``t_k``) the **gap** is the smallest
surface-to-surface distance between the robot and anybody over the step,

.. math::

    g_k = \min_h \Big( \min_{s \in [0, 1]} \lVert r_{h,k-1} + s (r_{h,k} - r_{h,k-1})
    \rVert - (\rho_0 + \rho_h) \Big), \qquad r_{h,k} = x_{0,k} - x_{h,k},

the swept distance (:func:`~ergodic_dso.navigation.metrics.segment_distances`): two bodies
that pass through each other between two samples have a negative gap although both samples
are clear. The episode's events, CrowdNav's:

* **collision** at the first step with ``g_k < 0``;
* **success** at the first step whose end has the robot within its radius of the goal,
  ``||x_{0,k} - goal|| <= rho_0``, unless a collision comes first (a step with both is a
  collision, CrowdNav's order);
* **timeout** when neither happens in ``N = round(time_limit / dt)`` steps.

The episode *ends* at its event (step ``k_end``), or at ``N``; every other figure is taken
over the steps up to the end: the **navigation time** ``k_end dt`` of a success, the
**danger** steps, those with ``g_k < discomfort_dist`` (0.2 m; the collision step included),
their fraction of the episode's steps (pooled over episodes, ``sum danger / sum steps``, it
is CrowdNav's "frequency of being in danger"), the smallest gap, the path length and the RMS
jerk (:func:`~ergodic_dso.navigation.metrics.rms_jerk`) of the robot's path to the end.

CrowdNav itself differs in details of no consequence here: it tests ``< radius`` for success
(measure zero apart), counts a step as "danger" only when it ends in no event (at most one
step per episode apart), takes the humans' velocity before their update in its swept check
(ours is the motion as it happened), and times out at ``time_limit - 1`` s.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ergodic_dso.navigation import metrics as M

__all__ = ["OUTCOMES", "OUTCOME_KEYS", "crowdnav_outcome", "step_gaps"]

#: The events, one per episode.
OUTCOMES = ("success", "collision", "timeout")
#: Keys of :func:`crowdnav_outcome`'s result.
OUTCOME_KEYS = (
    "outcome",
    "success",
    "collision",
    "timeout",
    "navigation_time",
    "end_time",
    "steps",
    "danger_steps",
    "danger_frequency",
    "min_gap",
    "path_length",
    "rms_jerk",
)


def _paths(
    robot_path: Any, human_paths: Any, human_radii: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    robot = np.asarray(robot_path, dtype=np.float64)
    if robot.ndim != 2 or robot.shape[1] != 2 or robot.shape[0] < 1:
        raise ValueError(f"robot_path must have shape (K, 2), got {robot.shape}")
    humans = np.asarray(human_paths, dtype=np.float64)
    if humans.size == 0:
        humans = humans.reshape(0, robot.shape[0], 2)
    if humans.ndim != 3 or humans.shape[1:] != robot.shape:
        raise ValueError(
            f"human_paths must have shape (H, {robot.shape[0]}, 2), got {humans.shape}"
        )
    radii = np.broadcast_to(np.asarray(human_radii, dtype=np.float64), (humans.shape[0],))
    if not (np.all(np.isfinite(robot)) and np.all(np.isfinite(humans))):
        raise ValueError("robot_path and human_paths must be finite")
    return robot, humans, radii


def step_gaps(
    robot_path: Any, human_paths: Any, robot_radius: float, human_radii: Any
) -> np.ndarray:
    """The swept gap ``g_k`` of every step (see the module docstring).

    Parameters
    ----------
    robot_path : array-like (K, 2)
    human_paths : array-like (H, K, 2), on the same times
    robot_radius : float, m
    human_radii : float or array-like (H,), m

    Returns
    -------
    np.ndarray (K - 1,)
        Metres; ``+inf`` everywhere without people.
    """
    robot, humans, radii = _paths(robot_path, human_paths, human_radii)
    K = robot.shape[0]
    if K < 2:
        return np.zeros(0)
    if humans.shape[0] == 0:
        return np.full(K - 1, math.inf)
    gaps = [
        M.segment_distances(robot, humans[h]) - (float(robot_radius) + radii[h])
        for h in range(humans.shape[0])
    ]
    return np.min(np.stack(gaps), axis=0)


def crowdnav_outcome(
    times: Any,
    robot_path: Any,
    human_paths: Any,
    goal: Any,
    robot_radius: float = 0.3,
    human_radii: Any = 0.3,
    time_limit: float = 25.0,
    discomfort_dist: float = 0.2,
) -> dict[str, Any]:
    """The CrowdNav metrics of one episode (module docstring).

    Parameters
    ----------
    times : array-like (K,), a uniform grid (s), ``K >= 2``
    robot_path : array-like (K, 2)
    human_paths : array-like (H, K, 2)
    goal : array-like (2,), the robot's goal
    robot_radius : float, m; also the success radius
    human_radii : float or (H,), m
    time_limit : float, s
    discomfort_dist : float, the danger gap (m)

    Returns
    -------
    dict
        ``outcome`` (one of :data:`OUTCOMES`), ``success``, ``collision``, ``timeout`` (1.0
        or 0.0), ``navigation_time`` (s, NaN unless a success), ``end_time`` (s),
        ``steps`` (to the end), ``danger_steps``, ``danger_frequency`` (their fraction),
        ``min_gap`` (m, over the steps to the end), ``path_length`` (m), ``rms_jerk``
        (m/s^3; NaN for fewer than 4 samples).

    Raises
    ------
    ValueError
        For bad shapes, or a path that ends before the time limit with no event (an
        episode cut short, which has no CrowdNav outcome).
    """
    t = np.asarray(times, dtype=np.float64)
    robot, humans, radii = _paths(robot_path, human_paths, human_radii)
    if t.ndim != 1 or t.shape[0] != robot.shape[0] or t.shape[0] < 2:
        raise ValueError(
            f"times must have shape (K,) with K = len(robot_path) >= 2, got {t.shape}"
        )
    dt = float(np.diff(t).mean())
    if not np.allclose(np.diff(t), dt, rtol=1e-6, atol=1e-12) or dt <= 0:
        raise ValueError("times must be a uniform, increasing grid")
    g = np.asarray(goal, dtype=np.float64).reshape(-1)
    if g.shape != (2,):
        raise ValueError(f"goal must have shape (2,), got {g.shape}")
    n_limit = int(round(float(time_limit) / dt))
    if n_limit < 1:
        raise ValueError(f"time_limit ({time_limit}) must hold at least one step ({dt} s)")
    gaps = step_gaps(robot, humans, robot_radius, radii)[:n_limit]
    arrived = np.linalg.norm(robot[1 : n_limit + 1] - g, axis=1) <= float(robot_radius)
    hit = np.flatnonzero(gaps < 0.0)
    reach = np.flatnonzero(arrived)
    k_hit = int(hit[0]) + 1 if hit.size else math.inf
    k_reach = int(reach[0]) + 1 if reach.size else math.inf
    if k_hit <= k_reach and hit.size:
        outcome, k_end = "collision", int(k_hit)
    elif reach.size:
        outcome, k_end = "success", int(k_reach)
    else:
        if gaps.shape[0] < n_limit:
            raise ValueError(
                f"the episode ends after {gaps.shape[0]} steps with no collision or success, "
                f"before the time limit ({n_limit} steps of {dt} s)"
            )
        outcome, k_end = "timeout", n_limit
    g_end = gaps[:k_end]
    path = robot[: k_end + 1]
    danger = int(np.sum(g_end < float(discomfort_dist)))
    return {
        "outcome": outcome,
        "success": float(outcome == "success"),
        "collision": float(outcome == "collision"),
        "timeout": float(outcome == "timeout"),
        "navigation_time": k_end * dt if outcome == "success" else math.nan,
        "end_time": k_end * dt,
        "steps": float(k_end),
        "danger_steps": float(danger),
        "danger_frequency": danger / k_end,
        "min_gap": float(g_end.min()),
        "path_length": M.path_length(path),
        "rms_jerk": M.rms_jerk(t[: k_end + 1], path) if path.shape[0] >= 4 else math.nan,
    }
