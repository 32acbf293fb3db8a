"""Helpers shared by the human models: speed caps, goal-seeking velocities, arrival, wall
polygons, and the install hint of the library-backed models."""

from __future__ import annotations

import numpy as np

__all__ = ["INSTALL_HINT", "arrive", "box_polygons", "cap_speed", "goal_velocity"]

INSTALL_HINT = "install it with `pip install {pkg}` or `pip install 'ergodic_dso[humans]'`"


def cap_speed(vel: np.ndarray, max_speed: np.ndarray) -> np.ndarray:
    """Scale each row of ``vel`` (N, 2) down to at most ``max_speed`` (N,); returns a copy."""
    speed = np.linalg.norm(vel, axis=1)
    scale = np.ones_like(speed)
    over = speed > max_speed
    scale[over] = max_speed[over] / speed[over]
    return vel * scale[:, None]


def goal_velocity(
    pos: np.ndarray, goal: np.ndarray, speed: np.ndarray, dt: float, tol: float
) -> np.ndarray:
    """Velocity straight to the goal at preferred speed, slowing so as not to overshoot it.

    Parameters
    ----------
    pos, goal : np.ndarray, shape (N, 2)
    speed : np.ndarray, shape (N,)
    dt : float
    tol : float
        Agents within ``tol`` of their goal get zero velocity.

    Returns
    -------
    np.ndarray, shape (N, 2)
    """
    delta = goal - pos
    dist = np.linalg.norm(delta, axis=1)
    vel = np.zeros_like(pos)
    moving = dist > tol
    step_speed = np.minimum(speed[moving], dist[moving] / dt)
    vel[moving] = delta[moving] / dist[moving, None] * step_speed[:, None]
    return vel


def arrive(
    vel: np.ndarray, pos: np.ndarray, goal: np.ndarray, dt: float, tol: float
) -> np.ndarray:
    """Stop agents at their goals: zero within ``tol``, and no step longer than the distance.

    Parameters
    ----------
    vel, pos, goal : np.ndarray, shape (N, 2)
    dt, tol : float

    Returns
    -------
    np.ndarray, shape (N, 2)
    """
    dist = np.linalg.norm(goal - pos, axis=1)
    out = cap_speed(vel, dist / dt)
    out[dist <= tol] = 0.0
    return out


def box_polygons(walls: np.ndarray) -> list[list[tuple[float, float]]]:
    """Corners of each wall box in counter-clockwise order.

    Parameters
    ----------
    walls : np.ndarray, shape (R, 2, 2)

    Returns
    -------
    list of R lists of four ``(x, y)`` tuples.
    """
    polys = []
    for (x0, y0), (x1, y1) in walls:
        xmin, xmax = min(x0, x1), max(x0, x1)
        ymin, ymax = min(y0, y1), max(y0, y1)
        if xmax - xmin <= 0.0 or ymax - ymin <= 0.0:
            continue
        polys.append([(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)])
    return polys
