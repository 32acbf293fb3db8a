"""Reactive human models for closed-loop simulation of a robot among people.

A closed-loop simulator moves one robot and ``H`` humans in a 2-D scene whose walls are
axis-aligned boxes. Every step of length ``dt`` it hands the current :class:`WorldState` to a
:class:`HumanModel`, which returns the humans' velocities for the next ``dt``; the simulator then
integrates ``pos += vel * dt``. The robot's motion is part of the state: models react to the
robot as to any other agent, but never control it.

Models
------
``"constant-velocity"``
    :class:`ConstantVelocity`, the non-reactive baseline.
``"social-force"``
    :class:`SocialForce`, the Helbing social force model of ``pysocialforce``.
``"orca"``
    :class:`ORCA`, optimal reciprocal collision avoidance of RVO2 through ``pyrvo``.

The two library-backed models import their library only when constructed, so this module (and
the baseline) work without them; constructing one whose library is missing raises an
:class:`ImportError` saying what to install.
"""

from __future__ import annotations

import copy
import logging
import os
import tempfile
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

__all__ = [
    "HUMAN_MODELS",
    "ORCA",
    "ConstantVelocity",
    "HumanModel",
    "SocialForce",
    "WorldState",
    "make_human_model",
]

_INSTALL_HINT = "install it with `pip install {pkg}` or `pip install 'ergodic_dso[humans]'`"


# ---------------------------------------------------------------------------------------------
# state
# ---------------------------------------------------------------------------------------------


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

    @property
    def n_humans(self) -> int:
        """Number of humans ``H``."""
        return int(self.humans_pos.shape[0])


# ---------------------------------------------------------------------------------------------
# shared helpers
# ---------------------------------------------------------------------------------------------


def _cap_speed(vel: np.ndarray, max_speed: np.ndarray) -> np.ndarray:
    """Scale each row of ``vel`` (N, 2) down to at most ``max_speed`` (N,); returns a copy."""
    speed = np.linalg.norm(vel, axis=1)
    scale = np.ones_like(speed)
    over = speed > max_speed
    scale[over] = max_speed[over] / speed[over]
    return vel * scale[:, None]


def _goal_velocity(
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


def _arrive(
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
    out = _cap_speed(vel, dist / dt)
    out[dist <= tol] = 0.0
    return out


def _box_polygons(walls: np.ndarray) -> list[list[tuple[float, float]]]:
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


# ---------------------------------------------------------------------------------------------
# interface
# ---------------------------------------------------------------------------------------------


class HumanModel(ABC):
    """A policy that moves the humans of a scene, reacting to each other and to the robot.

    Subclasses implement :meth:`step`; stateful ones also :meth:`reset`. The robot's motion is
    read from the state each step and never controlled by the model.
    """

    name: str = "human-model"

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


# ---------------------------------------------------------------------------------------------
# constant velocity
# ---------------------------------------------------------------------------------------------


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
        vel[still] = _goal_velocity(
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


# ---------------------------------------------------------------------------------------------
# social force (pysocialforce)
# ---------------------------------------------------------------------------------------------

_PSF: ModuleType | None = None


def _import_pysocialforce() -> ModuleType:
    """Import ``pysocialforce`` once, undoing its import-time logging side effects.

    Importing it sets the root logger to DEBUG and attaches a console handler and a
    ``file.log`` handler in the working directory; the level is restored and both handlers
    are removed again here, and the log file too if the import created it (empty).
    """
    global _PSF
    if _PSF is not None:
        return _PSF
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    log_file = os.path.abspath("file.log")
    log_file_existed = os.path.exists(log_file)
    disabled = logging.root.manager.disable
    logging.disable(logging.CRITICAL)  # silence the DEBUG records emitted while importing
    try:
        import pysocialforce
    except ImportError as exc:
        raise ImportError(
            "SocialForce needs the `pysocialforce` package; "
            + _INSTALL_HINT.format(pkg="pysocialforce")
        ) from exc
    finally:
        logging.disable(disabled)
        root.setLevel(level)
        for handler in list(root.handlers):
            if handler in handlers:
                continue
            root.removeHandler(handler)
            handler.close()
            path = getattr(handler, "baseFilename", None)
            if path == log_file and not log_file_existed:
                try:
                    if os.path.getsize(path) == 0:
                        os.remove(path)
                except OSError:
                    pass
    _PSF = pysocialforce
    return pysocialforce


def _deep_update(base: dict[str, Any], new: Mapping[str, Any]) -> dict[str, Any]:
    """Recursively merge ``new`` into ``base`` (in place) and return ``base``."""
    for key, value in new.items():
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _deep_update(base[key], value)
        else:
            base[key] = copy.deepcopy(value)
    return base


class SocialForce(HumanModel):
    """Social force model of ``pysocialforce`` (Helbing & Molnar 1998; Moussaid et al. 2009).

    One ``pysocialforce.Simulator`` per episode holds the ``H`` humans and, as agent ``H``, the
    robot, whose row (position, velocity) is overwritten from the world state every step. The
    library's forces (goal attraction, pairwise social force, wall repulsion) are evaluated
    each step and integrated with the library's explicit scheme and time step ``dt``::

        v' = cap(v + dt * F, max_speed_factor * preferred_speed)

    followed by arrival at the goal (a human within ``goal_tolerance`` of its goal stops, and
    no step overshoots it). The library's own ``Simulator.step`` is not called: it stops agents
    0.5 m short of their goals and keeps every past state in memory.

    Configuration: the library's defaults with groups disabled, the goal threshold of its goal
    force set to ``goal_tolerance``, the wall-force range ``sigma`` set to ``wall_sigma``, and
    the per-agent entries ``step_width = dt``, ``agent_radius`` (largest human radius),
    ``max_speed_multiplier`` and ``tau`` at the top level of the config, the only place
    ``pysocialforce`` 1.1 reads them. The result is written to a temporary toml file that the
    ``Simulator`` loads. ``config`` overrides any entry (nested dict in the layout of the
    library's ``default.toml``, e.g. ``{"social_force": {"factor": 3.0}}``); the library reads
    entries as ``value or default``, so an override of zero falls back to the default.

    Walls are obstacle line segments along the four edges of each box, which the library
    samples at ``resolution`` points per metre (default 10). Its wall force sums over all
    samples in range, so it grows with the resolution; with the library's ``sigma = 0.2`` a
    human stays about 0.86 m (centre) from any wall, cannot reach goals nearer a wall than
    about 1 m and stalls at doors narrower than about 1.8 m. The default ``wall_sigma = 0.1``
    lets humans come to about 0.5 m of a wall and pass doors of 1.2 m.

    The library's goal force drives each agent towards its *maximum* speed, so the default
    ``max_speed_factor = 1.0`` makes an unobstructed human walk at its preferred speed.

    The library's social force ignores body radii and, for agents on exactly the same line,
    has no sideways component: a robot walking straight at a human on its line pushes it
    backwards at centre distances of a few centimetres instead of being avoided.

    Parameters
    ----------
    max_speed_factor : float, default 1.0
        Desired and maximum speed as a multiple of each human's preferred speed.
    goal_tolerance : float, default 0.1
        Distance to the goal (m) within which a human stops.
    wall_sigma : float, default 0.1
        Range (m) of the wall force (``obstacle_force.sigma``; the library default is 0.2).
    config : mapping, optional
        Further overrides of the ``pysocialforce`` config, applied last.

    Raises
    ------
    ImportError
        If ``pysocialforce`` is not installed.
    """

    name = "social-force"

    def __init__(
        self,
        max_speed_factor: float = 1.0,
        goal_tolerance: float = 0.1,
        wall_sigma: float = 0.1,
        config: Mapping[str, Any] | None = None,
    ) -> None:
        self._psf = _import_pysocialforce()
        if not max_speed_factor > 0.0:
            raise ValueError(f"max_speed_factor must be positive, got {max_speed_factor}")
        if not goal_tolerance > 0.0:
            raise ValueError(f"goal_tolerance must be positive, got {goal_tolerance}")
        if not wall_sigma > 0.0:
            raise ValueError(f"wall_sigma must be positive, got {wall_sigma}")
        self.max_speed_factor = float(max_speed_factor)
        self.goal_tolerance = float(goal_tolerance)
        self.wall_sigma = float(wall_sigma)
        self.config_overrides: dict[str, Any] = _deep_update({}, config or {})
        self._sim: Any = None
        self._n_humans = -1

    def _config(self, state: WorldState) -> dict[str, Any]:
        """Full ``pysocialforce`` config for an episode starting at ``state``."""
        from pysocialforce.utils import DefaultConfig

        cfg = copy.deepcopy(DefaultConfig().config)
        radius = float(state.humans_radius.max()) if state.n_humans else 0.35
        ours = {
            # read at the top level by pysocialforce 1.1 (its [scene] copies are not used)
            "step_width": state.dt,
            "agent_radius": radius,
            "max_speed_multiplier": self.max_speed_factor,
            "tau": cfg.get("scene", {}).get("tau", 0.5),
            "resolution": cfg.get("scene", {}).get("resolution", 10),
            "scene": {"enable_group": False},
            "desired_force": {"goal_threshold": self.goal_tolerance},
            "obstacle_force": {"sigma": self.wall_sigma},
        }
        _deep_update(cfg, ours)
        return _deep_update(cfg, self.config_overrides)

    @staticmethod
    def _obstacles(walls: np.ndarray, resolution: float) -> list[tuple[float, ...]]:
        """Box edges as ``(startx, endx, starty, endy)`` segments, the library's layout."""
        segments = []
        for corners in _box_polygons(walls):
            for (xa, ya), (xb, yb) in zip(corners, corners[1:] + corners[:1], strict=True):
                if int(np.hypot(xb - xa, yb - ya) * resolution) < 1:
                    continue  # the library would sample no point on it
                segments.append((float(xa), float(xb), float(ya), float(yb)))
        return segments

    def _agent_states(self, state: WorldState) -> np.ndarray:
        """Library state rows ``(x, y, vx, vy, goal_x, goal_y)``: humans, then the robot."""
        robot_goal = state.robot_pos + state.robot_vel  # only steers the (discarded) robot row
        robot = np.concatenate([state.robot_pos, state.robot_vel, robot_goal])
        humans = np.concatenate([state.humans_pos, state.humans_vel, state.humans_goal], axis=1)
        return np.vstack([humans, robot[None, :]])

    def _speeds(self, state: WorldState) -> np.ndarray:
        return np.append(state.humans_speed, np.linalg.norm(state.robot_vel))

    def reset(self, state: WorldState) -> None:
        cfg = self._config(state)
        obstacles = self._obstacles(state.walls, float(cfg["resolution"]))
        import toml  # a dependency of pysocialforce

        with tempfile.TemporaryDirectory(prefix="ergodic_dso_sf_") as tmp:
            path = os.path.join(tmp, "social_force.toml")
            with open(path, "w", encoding="utf-8") as fh:
                toml.dump(cfg, fh)
            self._sim = self._psf.Simulator(
                self._agent_states(state), groups=None, obstacles=obstacles or None,
                config_file=path,
            )
        self._n_humans = state.n_humans

    def step(self, state: WorldState) -> np.ndarray:
        h = state.n_humans
        if self._sim is None or h != self._n_humans:
            self.reset(state)
        if h == 0:
            return np.zeros((0, 2))
        peds = self._sim.peds
        # preferred speeds enter the library as its "initial speeds"; the state setter derives
        # the maximum (= desired) speeds from them
        peds.initial_speeds = self._speeds(state)
        peds.step_width = state.dt
        peds.update(self._agent_states(state), None)
        del peds.ped_states[:-1], peds.group_states[:-1]  # the library keeps every state
        force = np.asarray(self._sim.compute_forces(), dtype=np.float64)[:h]
        vel = state.humans_vel + state.dt * force
        vel = _cap_speed(vel, self.max_speed_factor * state.humans_speed)
        vel = _arrive(vel, state.humans_pos, state.humans_goal, state.dt, self.goal_tolerance)
        return np.where(np.isfinite(vel), vel, 0.0)


# ---------------------------------------------------------------------------------------------
# ORCA (pyrvo / RVO2)
# ---------------------------------------------------------------------------------------------


def _import_pyrvo() -> ModuleType:
    try:
        import pyrvo
    except ImportError as exc:
        raise ImportError(
            "ORCA needs the `pyrvo` package (RVO2 bindings); " + _INSTALL_HINT.format(pkg="pyrvo")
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
        for polygon in _box_polygons(state.walls):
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
        pref = _goal_velocity(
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
        vel = _cap_speed(vel, max_speed)
        return np.where(np.isfinite(vel), vel, 0.0)


# ---------------------------------------------------------------------------------------------
# registry
# ---------------------------------------------------------------------------------------------

HUMAN_MODELS: dict[str, type[HumanModel]] = {
    "constant-velocity": ConstantVelocity,
    "social-force": SocialForce,
    "orca": ORCA,
    # "cooperative": the planner-based cooperative model, to be added here by the lead (it
    # needs the planner, so it is registered where the planner is importable).
}


def make_human_model(name: str, **kwargs: Any) -> HumanModel:
    """Construct a registered human model by name.

    Parameters
    ----------
    name : str
        One of the keys of :data:`HUMAN_MODELS`.
    **kwargs
        Passed to the model's constructor.

    Returns
    -------
    HumanModel

    Raises
    ------
    ValueError
        If ``name`` is not registered (the message lists the valid names).
    ImportError
        If the model's library is not installed.
    """
    try:
        cls = HUMAN_MODELS[name]
    except KeyError:
        valid = ", ".join(repr(k) for k in HUMAN_MODELS)
        raise ValueError(f"unknown human model {name!r}; valid names: {valid}") from None
    return cls(**kwargs)
