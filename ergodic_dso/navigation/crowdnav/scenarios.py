"""CrowdNav-protocol test cases: circle crossing and square crossing, seeded per case.

The protocol of CrowdNav (Chen et al., ICRA 2019), as its public configuration defines it:
an open plane without walls; the robot (radius 0.3 m, preferred speed 1 m/s) goes from
``(0, -R)`` to ``(0, R)`` with ``R = circle_radius = 4`` m; ``H`` people (5, also 10 and
20; radius 0.3 m, preferred speed 1 m/s) are placed by one of two rules:

``"circle"`` (circle crossing)
    a start on the circle of radius ``R`` at a uniform angle ``a``, perturbed on each axis by
    ``(u - 1/2) w`` (``u`` uniform on [0, 1), ``w = perturbation`` = 1 m, CrowdNav's
    preferred speed times one second), and the goal at the opposite point, ``g = -s``.
``"square"`` (square crossing)
    a side ``sign`` = -1 or +1 (``u > 1/2`` gives -1), a start uniform on that half of the
    square of side ``W = square_width`` = 10 m (``x = u W / 2 * sign``, ``y = (u - 1/2) W``)
    and a goal uniform on the other half.

**Spacing.** Every person keeps ``r_i + r_j + discomfort_dist`` (0.2 m) from the agents
placed before them (the robot first): for circle crossing its start from their starts and
goals (and so, by the symmetry ``g = -s``, its goal from their goals and starts); for square
crossing its start from their starts and its goal from their goals. A draw that breaks the
rule is drawn again from the same generator, as CrowdNav does.

**Seeds.** Case ``i`` of the test set is generated with ``numpy.random.default_rng(100 +
i)`` (:func:`case_seed`: CrowdNav's test cases start after its 100 validation cases). The
draws are CrowdNav's in kind and order, but from numpy's ``Generator`` rather than the
legacy global ``RandomState``, so the cases are not CrowdNav's own cases one for one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ergodic_dso.navigation.scenes import Scene

__all__ = [
    "HUMAN_MODELS",
    "MAX_TRIES",
    "SCENARIOS",
    "TEST_SEED_OFFSET",
    "CrowdNavCase",
    "CrowdNavConfig",
    "case_scene",
    "case_seed",
    "generate_case",
]

#: The scenario rules (see the module docstring).
SCENARIOS = ("circle", "square")
#: The people's models of the protocol (names of the navigation's human models).
HUMAN_MODELS = ("orca", "social-force")
#: Case ``i`` of the test set is seeded with ``TEST_SEED_OFFSET + i``.
TEST_SEED_OFFSET = 100
#: Draws per person before giving up (a crowd too dense for its circle or square).
MAX_TRIES = 10_000


def _positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value}")
    return value


@dataclass(frozen=True)
class CrowdNavConfig:
    """One setting of the protocol (every number CrowdNav's default).

    Attributes
    ----------
    scenario : ``"circle"`` or ``"square"``
    n_humans : int, people ``H`` (>= 0)
    human_radius, robot_radius : float, body radii (m)
    human_speed, robot_speed : float, preferred speeds (m/s); also the speed limits
    circle_radius : float, ``R`` (m): the people's circle, and the robot's start ``(0, -R)``
        and goal ``(0, R)`` in both scenarios
    square_width : float, ``W`` (m) of square crossing
    perturbation : float, width ``w`` (m) of the uniform perturbation of circle starts
    dt : float, time step (s)
    time_limit : float, the episode's length at most (s): ``round(time_limit / dt)`` steps
    discomfort_dist : float, the spacing margin of the generator and the "danger" gap (m)
    human_model : ``"orca"`` or ``"social-force"``, the people's model
    robot_visible : bool, whether the people react to the robot (CrowdNav's test default:
        invisible)
    """

    scenario: str = "circle"
    n_humans: int = 5
    human_radius: float = 0.3
    robot_radius: float = 0.3
    human_speed: float = 1.0
    robot_speed: float = 1.0
    circle_radius: float = 4.0
    square_width: float = 10.0
    perturbation: float = 1.0
    dt: float = 0.25
    time_limit: float = 25.0
    discomfort_dist: float = 0.2
    human_model: str = "orca"
    robot_visible: bool = False

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        if self.human_model not in HUMAN_MODELS:
            raise ValueError(
                f"human_model must be one of {HUMAN_MODELS}, got {self.human_model!r}"
            )
        n = self.n_humans
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n_humans must be an int >= 0, got {n!r}")
        object.__setattr__(self, "n_humans", int(n))
        for name in ("human_radius", "robot_radius", "human_speed", "robot_speed",
                     "circle_radius", "square_width", "dt", "time_limit"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("perturbation", "discomfort_dist"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                math.isfinite(value) and value >= 0
            ):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not isinstance(self.robot_visible, (bool, np.bool_)):
            raise TypeError(f"robot_visible must be a bool, got {self.robot_visible!r}")
        if self.n_steps < 1:
            raise ValueError(
                f"time_limit ({self.time_limit}) must hold at least one step of dt ({self.dt})"
            )

    @property
    def n_steps(self) -> int:
        """Steps in an episode at most, ``round(time_limit / dt)`` (100)."""
        return int(round(self.time_limit / self.dt))


@dataclass(frozen=True)
class CrowdNavCase:
    """One test case: the robot's task and the people's starts and goals.

    Attributes
    ----------
    seed : int, the generator's seed
    robot_start, robot_goal : np.ndarray (2,)
    human_starts, human_goals : np.ndarray (H, 2)
    """

    seed: int
    robot_start: np.ndarray
    robot_goal: np.ndarray
    human_starts: np.ndarray
    human_goals: np.ndarray

    @property
    def n_humans(self) -> int:
        return int(self.human_starts.shape[0])


def case_seed(index: int) -> int:
    """The seed of test case ``index`` (>= 0): ``TEST_SEED_OFFSET + index``."""
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise ValueError(f"index must be an int >= 0, got {index!r}")
    return TEST_SEED_OFFSET + int(index)


def _clear(p: np.ndarray, placed: np.ndarray, radii: np.ndarray, r: float, margin: float) -> bool:
    """Whether ``p`` (2,) keeps ``r + radii + margin`` from every point of ``placed`` (N, 2)."""
    if placed.shape[0] == 0:
        return True
    return bool(np.all(np.linalg.norm(placed - p, axis=1) >= radii + r + margin))


def generate_case(config: CrowdNavConfig, seed: int) -> CrowdNavCase:
    """The case of ``config`` drawn with ``numpy.random.default_rng(seed)`` (see the module
    docstring for the rules); the same seed always gives the same case.

    Raises
    ------
    ValueError
        If a person cannot be placed in :data:`MAX_TRIES` draws (too many people).
    """
    if not isinstance(config, CrowdNavConfig):
        raise TypeError(f"config must be a CrowdNavConfig, got {type(config).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    R, W, margin = config.circle_radius, config.square_width, config.discomfort_dist
    r = config.human_radius
    robot_start, robot_goal = np.array([0.0, -R]), np.array([0.0, R])
    starts, goals = [robot_start], [robot_goal]
    radii = [config.robot_radius]
    for h in range(config.n_humans):
        rad = np.asarray(radii)
        if config.scenario == "circle":
            for _ in range(MAX_TRIES):
                angle = rng.random() * 2.0 * math.pi
                noise = (rng.random(2) - 0.5) * config.perturbation
                s = R * np.array([math.cos(angle), math.sin(angle)]) + noise
                g = -s
                # the start keeps clear of the others' starts and goals; by g = -s (and the
                # robot's symmetric task) the goal then keeps clear of them too
                both = np.concatenate([np.asarray(starts), np.asarray(goals)])
                if _clear(s, both, np.concatenate([rad, rad]), r, margin):
                    break
            else:
                raise ValueError(_crowded(config, h))
        else:
            sign = -1.0 if rng.random() > 0.5 else 1.0
            for _ in range(MAX_TRIES):
                s = np.array([rng.random() * W * 0.5 * sign, (rng.random() - 0.5) * W])
                if _clear(s, np.asarray(starts), rad, r, margin):
                    break
            else:
                raise ValueError(_crowded(config, h))
            for _ in range(MAX_TRIES):
                g = np.array([rng.random() * W * 0.5 * -sign, (rng.random() - 0.5) * W])
                if _clear(g, np.asarray(goals), rad, r, margin):
                    break
            else:
                raise ValueError(_crowded(config, h))
        starts.append(s)
        goals.append(g)
        radii.append(r)
    return CrowdNavCase(
        seed=int(seed),
        robot_start=robot_start,
        robot_goal=robot_goal,
        human_starts=np.array(starts[1:]).reshape(-1, 2),
        human_goals=np.array(goals[1:]).reshape(-1, 2),
    )


def _crowded(config: CrowdNavConfig, h: int) -> str:
    return (
        f"could not place person {h + 1} of {config.n_humans} ({config.scenario} crossing) "
        f"in {MAX_TRIES} draws; lower n_humans or discomfort_dist"
    )


def case_scene(config: CrowdNavConfig, case: CrowdNavCase, horizon: int = 8) -> Scene:
    """The case as a :class:`~ergodic_dso.navigation.scenes.Scene`: no walls, agent 0 the
    robot, the people after it; speed limits equal to the preferred speeds
    (``max_speed_factor = 1``), the config's ``dt`` and the planner's ``horizon``; bounds
    2 m around every start and goal."""
    starts = np.vstack([case.robot_start, case.human_starts])
    goals = np.vstack([case.robot_goal, case.human_goals])
    ext = float(np.abs(np.concatenate([starts, goals])).max()) + 2.0
    H = case.n_humans
    return Scene(
        name=f"crowdnav_{config.scenario}",
        walls=torch.zeros((0, 2, 2), dtype=torch.float64),
        bounds=(-ext, ext, -ext, ext),
        starts=starts,
        goals=goals,
        radii=np.concatenate([[config.robot_radius], np.full(H, config.human_radius)]),
        speeds=np.concatenate([[config.robot_speed], np.full(H, config.human_speed)]),
        dt=config.dt,
        horizon=int(horizon),
        doors=[],
        max_speed_factor=1.0,
    )
