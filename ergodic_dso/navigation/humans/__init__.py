"""Human models for closed-loop simulation of a robot among people.

A closed-loop simulator moves one robot and ``H`` humans in a 2-D scene whose walls are
axis-aligned boxes. Every step of length ``dt`` it hands the current :class:`WorldState` to a
:class:`HumanModel`, which returns the humans' velocities for the next ``dt``; the simulator then
integrates ``pos += vel * dt``. The robot's motion is part of the state: models react to the
robot as to any other agent, but never control it.

Models (:data:`HUMAN_MODELS`, built by name with :func:`make_human_model`)
--------------------------------------------------------------------------
``"cooperative"``
    :class:`Cooperative`, plans the encounter with the robot's ``dsc-gaussian`` planner.
``"constant-velocity"``
    :class:`ConstantVelocity`, the non-reactive baseline.
``"social-force"``
    :class:`SocialForce`, the Helbing social force model of ``pysocialforce``.
``"orca"``
    :class:`ORCA`, optimal reciprocal collision avoidance of RVO2 through ``pyrvo``.

:class:`ViaPointHuman` wraps any of them to send people through a via point first, and
:class:`RobotInvisible` to hide the robot from them (they do not react to it).

The two library-backed models import their library only when constructed, so this package (and
the other models) work without them; constructing one whose library is missing raises an
:class:`ImportError` saying what to install.
"""

from __future__ import annotations

from typing import Any

from ergodic_dso.navigation.humans.base import HumanModel, WorldState
from ergodic_dso.navigation.humans.constant_velocity import ConstantVelocity
from ergodic_dso.navigation.humans.cooperative import Cooperative
from ergodic_dso.navigation.humans.invisible import RobotInvisible
from ergodic_dso.navigation.humans.orca import ORCA
from ergodic_dso.navigation.humans.social_force import SocialForce
from ergodic_dso.navigation.humans.via_point import ViaPointHuman
from ergodic_dso.navigation.planning import PlannerConfig

__all__ = [
    "HUMAN_MODELS",
    "ORCA",
    "ConstantVelocity",
    "Cooperative",
    "HumanModel",
    "RobotInvisible",
    "SocialForce",
    "ViaPointHuman",
    "WorldState",
    "make_human_model",
]

#: The human models by name.
HUMAN_MODELS: dict[str, type[HumanModel]] = {
    "cooperative": Cooperative,
    "constant-velocity": ConstantVelocity,
    "social-force": SocialForce,
    "orca": ORCA,
}


def make_human_model(
    name: str,
    planner: PlannerConfig | None = None,
    robot_speed: float | None = None,
    **options: Any,
) -> HumanModel:
    """Construct a registered human model by name.

    Parameters
    ----------
    name : str
        One of the keys of :data:`HUMAN_MODELS`.
    planner : PlannerConfig, optional
        The robot's planner settings: a cooperative human plans with them (its
        :class:`PlannerConfig` fields among ``options`` replaced); the other models ignore it.
    robot_speed : float, optional
        The robot's preferred speed (m/s), as ``planner``.
    **options
        The model's options (:meth:`HumanModel.from_options`): its constructor's keyword
        arguments, or for ``"cooperative"`` ``true_std`` and PlannerConfig fields.

    Returns
    -------
    HumanModel

    Raises
    ------
    ValueError
        If ``name`` is not registered (the message lists the valid names), or an option is
        not one of a cooperative human.
    ImportError
        If the model's library is not installed.
    """
    try:
        cls = HUMAN_MODELS[name]
    except KeyError:
        valid = ", ".join(repr(k) for k in HUMAN_MODELS)
        raise ValueError(f"unknown human model {name!r}; valid names: {valid}") from None
    return cls.from_options(planner=planner, robot_speed=robot_speed, **options)
