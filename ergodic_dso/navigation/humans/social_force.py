"""The Helbing social force model, through ``pysocialforce`` (imported when constructed)."""

from __future__ import annotations

import copy
import logging
import os
import tempfile
from collections.abc import Mapping
from types import ModuleType
from typing import Any

import numpy as np

from ergodic_dso.navigation.humans._shared import INSTALL_HINT, arrive, box_polygons, cap_speed
from ergodic_dso.navigation.humans.base import HumanModel, WorldState

__all__ = ["SocialForce"]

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
            + INSTALL_HINT.format(pkg="pysocialforce")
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
        for corners in box_polygons(walls):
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
        vel = cap_speed(vel, self.max_speed_factor * state.humans_speed)
        vel = arrive(vel, state.humans_pos, state.humans_goal, state.dt, self.goal_tolerance)
        return np.where(np.isfinite(vel), vel, 0.0)
