"""The receding-horizon closed loop: the robot senses, plans, executes one speed-limited
step, and the people around it move.

Every step of length ``dt`` at time ``t = t0 + k dt`` (``t0`` the world's start time):

1. the :class:`World` tells the robot what it senses (an
   :class:`~ergodic_dso.navigation.records.Observation`: the people it plans with, their
   positions, velocities and open-space predictions);
2. the strategy plans from the :class:`~ergodic_dso.navigation.strategies.PlanningState` of
   the robot's task and that observation (its warm start dropped whenever the people in the
   problem change, since it is only valid for the same people in the same order); a robot
   already within ``goal_tolerance`` of its goal holds its position;
3. the world moves its people for ``dt`` (reacting to the robot's current position and
   velocity), and the robot moves by its command: ``x <- x + u dt``;
4. the loop ends when the world says so after the step (:meth:`World.ended`, e.g.
   ``"collision"`` in a world that stops at the first contact), when the robot and every
   person are within ``goal_tolerance`` of their goals (``"reached"``), or after ``n_steps``
   plans (``"timeout"``).

:mod:`ergodic_dso.navigation.simulation` gives the world of a scene with simulated people;
a world may as well replay recorded people (the pedestrian study's).

While the loop runs, every object alive when it starts is frozen out of Python's cyclic
garbage collector (:func:`gc.freeze`, undone at the end): a full collection then visits the
episode's own objects only. Without it a full collection also visits torch's, SciPy's and
numba's objects, a pause of a tenth of a second or more inside whichever planning call
triggers it (measured in `CHANGELOG.md`). Nothing else changes: the plans are the same.
"""

from __future__ import annotations

import gc
import traceback
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from ergodic_dso.navigation.planning import PlanningState
from ergodic_dso.navigation.records import Episode, Observation, Robot

__all__ = ["World", "closed_loop", "planning_state"]


class World(ABC):
    """The robot's surroundings in a closed loop: walls and people.

    Subclasses implement :meth:`observe`; worlds whose people move in response to the robot
    also :meth:`reset`, :meth:`step`, :meth:`arrived` and the records
    (:meth:`human_paths`, :meth:`human_flex`).
    """

    #: the people's model, recorded as :attr:`Episode.human_model`
    name: str = "world"
    #: the scene, recorded as :attr:`Episode.scene` (None where there is none)
    scene: Any = None
    #: wall boxes ``(R, 2, 2)`` handed to the planner, or None
    walls: np.ndarray | None = None
    #: the world's clock at the start of the episode (s), e.g. a recording's time
    start_time: float = 0.0

    def reset(  # noqa: B027 (optional hook)
        self, t: float, robot_pos: np.ndarray, robot_vel: np.ndarray
    ) -> None:
        """Prepare for an episode starting at time ``t`` with the robot at ``robot_pos``."""

    @abstractmethod
    def observe(self, t: float, robot_pos: np.ndarray, robot_vel: np.ndarray) -> Observation:
        """What the robot senses at time ``t`` from ``robot_pos`` (2,) moving at
        ``robot_vel`` (2,)."""

    def step(  # noqa: B027 (optional hook)
        self, t: float, dt: float, robot_pos: np.ndarray, robot_vel: np.ndarray
    ) -> None:
        """Move the people from ``t`` to ``t + dt``; the robot is at ``robot_pos`` moving at
        ``robot_vel`` (its command of the previous step)."""

    def ended(self, t: float, robot_pos: np.ndarray) -> str | None:
        """Called after every step, at time ``t`` with the robot at its new position
        ``robot_pos`` (2,): a status that ends the episode now (e.g. ``"collision"``), or
        None to go on (the default, always)."""
        return None

    def arrived(self, tol: float) -> bool:
        """Whether every person is within ``tol`` of their goal (people who do not take
        part in the ending, e.g. replayed ones, count as arrived)."""
        return True

    def human_paths(self) -> np.ndarray:
        """The people's paths ``(H, K, 2)``, one position per loop time; ``(0, 0, 2)``
        where the world keeps none."""
        return np.zeros((0, 0, 2))

    def human_flex(self) -> np.ndarray | None:
        """The people's realised flexibility ``(H, K)``, where their model has one."""
        return None


def planning_state(
    t: float,
    robot: Robot,
    robot_pos: np.ndarray,
    robot_vel: np.ndarray,
    obs: Observation,
    walls: np.ndarray | None,
) -> PlanningState:
    """The :class:`~ergodic_dso.navigation.planning.PlanningState` of the robot's task at
    time ``t``, at ``robot_pos`` moving at ``robot_vel`` (both copied), with the people of
    ``obs`` and the ``walls``."""
    return PlanningState(
        t=t,
        robot_pos=robot_pos.copy(),
        robot_vel=robot_vel.copy(),
        robot_goal=robot.goal,
        robot_speed=robot.speed,
        robot_radius=robot.radius,
        humans_pos=obs.positions,
        humans_vel=obs.velocities,
        human_priors=obs.priors,
        humans_radius=obs.radii,
        walls=walls,
        speed_limit=robot.speed_limit,
        humans_speed_limit=obs.speed_limits,
    )


def closed_loop(
    strategy: Any,
    robot: Robot,
    world: World,
    dt: float,
    n_steps: int,
    goal_tolerance: float = 0.2,
    catch_errors: bool = False,
    progress: bool = False,
) -> Episode:
    """Run the closed loop (see the module docstring) for at most ``n_steps`` plans.

    Parameters
    ----------
    strategy : a :class:`~ergodic_dso.navigation.strategies.Strategy` (anything with
        ``name``, ``reset()`` and ``plan(state) -> Plan``)
    robot : Robot, the robot's task
    world : World, its surroundings
    dt : float, step length (s)
    n_steps : int, plans at most (the times are ``world.start_time + k dt``)
    goal_tolerance : float, arrival radius (m)
    catch_errors : record an exception of the strategy or the world as status
        ``"failed"`` (with :attr:`Episode.error`) instead of raising it
    progress : show a progress bar

    Returns
    -------
    Episode with the robot's path, the plans and observations, the world's records and the
    status; ``metrics`` is left empty for the caller.
    """
    t0 = world.start_time
    robot_pos = np.array(robot.start, dtype=np.float64)
    robot_vel = np.zeros(2)
    goal = robot.goal
    times, path, plans, observations = [t0], [robot_pos.copy()], [], []
    status, error = "timeout", None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_steps, desc=f"{strategy.name} vs {world.name}", leave=False)
    # (a caller who froze objects already keeps them frozen: only an own freeze is undone)
    frozen = gc.get_freeze_count() == 0
    if frozen:
        gc.freeze()
    try:
        strategy.reset()
        world.reset(t0, robot_pos, robot_vel)
        last_ids: tuple[int, ...] | None = None
        for k in range(n_steps):
            t = t0 + k * dt
            obs = world.observe(t, robot_pos, robot_vel)
            if obs.ids != last_ids:
                strategy.reset()  # the warm start belongs to other people
                last_ids = obs.ids
            state = planning_state(t, robot, robot_pos, robot_vel, obs, world.walls)
            plan = strategy.plan(state)
            if np.linalg.norm(robot_pos - goal) <= goal_tolerance:
                # Arrived: stay put (the plan is still recorded for its predictions).
                plan.command = np.zeros(2)
            plans.append(plan)
            observations.append(obs)
            world.step(t, dt, robot_pos, robot_vel)
            robot_vel = np.asarray(plan.command, dtype=np.float64).reshape(2)
            robot_pos = robot_pos + robot_vel * dt
            times.append(t0 + (k + 1) * dt)
            path.append(robot_pos.copy())
            if bar is not None:
                bar.update(1)
            ended = world.ended(times[-1], robot_pos)
            if ended is not None:
                status = ended
                break
            if np.linalg.norm(robot_pos - goal) <= goal_tolerance and world.arrived(
                goal_tolerance
            ):
                status = "reached"
                break
    except Exception as exc:  # noqa: BLE001 - recorded when asked to
        if not catch_errors:
            raise
        status = "failed"
        error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"
    finally:
        if frozen:
            gc.unfreeze()
        if bar is not None:
            bar.close()
    return Episode(
        scene=world.scene,
        strategy=strategy.name,
        human_model=world.name,
        times=np.array(times),
        robot_path=np.array(path),
        human_paths=world.human_paths(),
        plans=plans,
        human_flex=world.human_flex(),
        status=status,
        robot=robot,
        observations=observations,
        error=error,
    )
