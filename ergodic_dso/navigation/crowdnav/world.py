"""The closed loop's world of a CrowdNav case: its people, what the robot senses of them,
and the end of an episode at the first collision.

:class:`CrowdNavWorld` is a :class:`~ergodic_dso.navigation.simulation.SimulatedWorld` of
the case's scene (:func:`~ergodic_dso.navigation.crowdnav.scenarios.case_scene`) whose people
are moved by the protocol's model (:func:`crowdnav_human_model`), with two changes:

* the episode ends after the step in which the robot touches anybody (the swept gap of
  :func:`~ergodic_dso.navigation.crowdnav.metrics.step_gaps` below zero; status
  ``"collision"``), and with ``"reached"`` as soon as the robot is at its goal (the people
  need not have arrived);
* the robot senses the people's positions and velocities, as in CrowdNav (which hides their
  goals), and predicts each by a constant-velocity prior (:func:`constant_velocity_prior`);
  ``prediction="goal"`` gives instead the straight line to their true goal
  (the simulation's default prior: privileged knowledge in this protocol).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.navigation.crowdnav.metrics import step_gaps
from ergodic_dso.navigation.crowdnav.scenarios import CrowdNavCase, CrowdNavConfig, case_scene
from ergodic_dso.navigation.humans import ORCA, HumanModel, RobotInvisible, SocialForce
from ergodic_dso.navigation.planning import PlannerConfig
from ergodic_dso.navigation.records import Observation
from ergodic_dso.navigation.simulation import SimulatedWorld, scene_robot

__all__ = [
    "ORCA_OPTIONS",
    "PREDICTIONS",
    "CrowdNavWorld",
    "constant_velocity_prior",
    "crowdnav_human_model",
]

#: The robot's predictions of the people (see the module docstring).
PREDICTIONS = ("constant-velocity", "goal")

#: CrowdNav's ORCA settings (its people and its ORCA robot): neighbours within 10 m, at most
#: 10, 5 s horizons, the radius plus 1 cm, the preferred speed as the maximum.
ORCA_OPTIONS: dict[str, Any] = {
    "neighbor_dist": 10.0,
    "max_neighbors": 10,
    "time_horizon": 5.0,
    "time_horizon_obst": 5.0,
    "max_speed_factor": 1.0,
    "radius_margin": 0.01,
}


def crowdnav_human_model(config: CrowdNavConfig) -> HumanModel:
    """The people's model of a setting: :class:`~ergodic_dso.navigation.humans.ORCA` with
    :data:`ORCA_OPTIONS`, or :class:`~ergodic_dso.navigation.humans.SocialForce` at most at
    the preferred speed; wrapped in :class:`~ergodic_dso.navigation.humans.RobotInvisible`
    unless ``config.robot_visible``."""
    if config.human_model == "orca":
        model: HumanModel = ORCA(**ORCA_OPTIONS)
    else:
        model = SocialForce(max_speed_factor=1.0)
    return model if config.robot_visible else RobotInvisible(model)


def constant_velocity_prior(
    pos: np.ndarray, vel: np.ndarray, config: PlannerConfig, std: float | None = None
) -> GaussianPreference:
    r"""The constant-velocity prediction of a person at ``pos`` (2,) moving at ``vel`` (2,):

    .. math::

        \mu_t = x + v\,(t + 1)\,\Delta t, \qquad
        \Sigma_t = (\sigma^2 + D\,(t + 1)\,\Delta t)\,I, \qquad t = 0..T-1,

    with the planner's ``dt``, ``horizon``, ``prior_diffusion`` ``D`` and spread ``std``
    (default ``prior_std``); a person at rest is predicted to stay. Shapes ``(T, 2)``,
    ``(T, 2, 2)``."""
    x = torch.as_tensor(np.asarray(pos, dtype=np.float64), dtype=config.dtype)
    v = torch.as_tensor(np.asarray(vel, dtype=np.float64), dtype=config.dtype)
    t = torch.arange(1, config.horizon + 1, dtype=config.dtype) * config.dt
    s = config.prior_std if std is None else float(std)
    var = s**2 + config.prior_diffusion * t
    eye = torch.eye(2, dtype=config.dtype)
    return GaussianPreference(x + t[:, None] * v, var[:, None, None] * eye)


class CrowdNavWorld(SimulatedWorld):
    """The people of a CrowdNav case in the closed loop (see the module docstring).

    Parameters
    ----------
    config : CrowdNavConfig, the setting
    case : CrowdNavCase
    planner : PlannerConfig, optional, the robot's planner (its ``dt`` must be the
        config's); default ``PlannerConfig(dt=config.dt, horizon=8)``
    prediction : ``"constant-velocity"`` (default) or ``"goal"``
    human_std : float, optional, the predictions' spread (default the planner's
        ``prior_std``)
    model : HumanModel, optional, instead of :func:`crowdnav_human_model`

    Attributes
    ----------
    crowdnav : CrowdNavConfig, the setting (``config`` is the planner's, as in every
        :class:`~ergodic_dso.navigation.simulation.SimulatedWorld`)
    case : CrowdNavCase
    robot : Robot, the robot's task (start, goal, preferred speed = speed limit, radius)
    gaps : list[float], the swept gap (m) of every step so far
    """

    def __init__(
        self,
        config: CrowdNavConfig,
        case: CrowdNavCase,
        planner: PlannerConfig | None = None,
        prediction: str = "constant-velocity",
        human_std: float | None = None,
        model: HumanModel | None = None,
    ) -> None:
        if not isinstance(config, CrowdNavConfig):
            raise TypeError(f"config must be a CrowdNavConfig, got {type(config).__name__}")
        if not isinstance(case, CrowdNavCase):
            raise TypeError(f"case must be a CrowdNavCase, got {type(case).__name__}")
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
        planner = planner or PlannerConfig(dt=config.dt, horizon=8)
        if abs(planner.dt - config.dt) > 1e-12:
            raise ValueError(
                f"planner.dt ({planner.dt}) must be the setting's dt ({config.dt})"
            )
        scene = case_scene(config, case, planner.horizon)
        super().__init__(scene, model or crowdnav_human_model(config), planner, human_std)
        self.crowdnav = config
        self.case = case
        self.prediction = prediction
        self.robot = scene_robot(scene)
        self.gaps: list[float] = []
        self._robot_prev = np.array(case.robot_start, dtype=np.float64)
        self._humans_prev = self.positions

    def reset(self, t: float, robot_pos: np.ndarray, robot_vel: np.ndarray) -> None:
        super().reset(t, robot_pos, robot_vel)
        self.gaps = []

    def step(self, t: float, dt: float, robot_pos: np.ndarray, robot_vel: np.ndarray) -> None:
        self._robot_prev = np.array(robot_pos, dtype=np.float64)
        self._humans_prev = self.positions
        super().step(t, dt, robot_pos, robot_vel)

    def ended(self, t: float, robot_pos: np.ndarray) -> str | None:
        """``"collision"`` when the robot's step from its last position to ``robot_pos``
        touched anybody (the swept gap below zero; recorded in :attr:`gaps`)."""
        robot = np.stack([self._robot_prev, np.asarray(robot_pos, dtype=np.float64)])
        humans = np.stack([self._humans_prev, self.positions], axis=1)
        radii = self.scene.radii.detach().cpu().double().numpy()
        gap = float(step_gaps(robot, humans, float(radii[0]), radii[1:])[0])
        self.gaps.append(gap)
        return "collision" if gap < 0.0 else None

    def arrived(self, tol: float) -> bool:
        """Always: the episode ends when the robot is at its goal, whatever the people do."""
        return True

    def observe(self, t: float, robot_pos: np.ndarray, robot_vel: np.ndarray) -> Observation:
        """Every person, in case order, with their position, velocity and prediction."""
        if self.prediction == "goal":
            return super().observe(t, robot_pos, robot_vel)
        pos, vel = self.positions, self.velocities
        priors = [
            constant_velocity_prior(p, v, self.config, self.human_std)
            for p, v in zip(pos, vel, strict=True)
        ]
        ids = tuple(range(len(priors)))
        return Observation(
            ids=ids,
            positions=pos,
            velocities=vel,
            priors=priors,
            radii=self.scene.radii.detach().cpu().double().numpy()[1:],
            speed_limits=self.scene.speed_limits.detach().cpu().double().numpy()[1:],
            seen=ids,
            prior_means={h: p.mean().detach().cpu().double().numpy() for h, p in enumerate(priors)},
        )
