"""A Gymnasium-style environment over the CrowdNav cases, for any policy, learned or not.

:class:`CrowdNavEnv` is plain Python (no dependency); :func:`make_env` returns a subclass of
``gymnasium.Env`` with its ``observation_space`` and ``action_space`` where ``gymnasium`` is
installed (``pip install 'ergodic_dso[gym]'``), the plain one otherwise. Both step the same
:class:`~ergodic_dso.navigation.crowdnav.world.CrowdNavWorld` in the order of the library's
closed loop: the people move reacting to the robot's state at ``t`` (if it is visible to
them), then the robot moves by the action, ``x <- x + u dt``.

``reset(seed=s)`` plays the case generated with seed ``s``
(:func:`~ergodic_dso.navigation.crowdnav.scenarios.generate_case`), so
``reset(seed=case_seed(i))`` or ``reset(options={"case": i})`` is test case ``i``;
``reset()`` draws a seed from the environment's generator (itself seeded by the last
``seed`` given). The action is the robot's velocity ``(2,)`` in m/s, scaled down to the
preferred speed when faster (holonomic, as CrowdNav's). The observation is a dict:

* ``"robot"`` ``(8,)``: ``px, py, vx, vy, gx, gy, radius, preferred speed``;
* ``"humans"`` ``(H, 5)``: ``px, py, vx, vy, radius`` of every person (CrowdNav's
  observable state; goals hidden).

The step's reward is CrowdNav's: +1 on success, -0.25 on collision, else
``(g - 0.2) * 0.5 * dt`` when the swept gap ``g`` is below the discomfort distance, else 0.
``terminated`` on success or collision, ``truncated`` at the time limit; ``info`` holds
``success``, ``collision``, ``timeout`` (bools), ``time`` (s), ``min_gap`` (the step's swept
gap, m), ``danger`` and ``case_seed``. The events are those of
:func:`~ergodic_dso.navigation.crowdnav.metrics.crowdnav_outcome`.

Example::

    env = make_env(CrowdNavConfig(n_humans=5))
    obs, info = env.reset(seed=case_seed(0))
    policy = make_policy("orca", env.planner)
    done = False
    while not done:
        action = policy.plan(env.planning_state()).command
        obs, reward, terminated, truncated, info = env.step(action)
        done = terminated or truncated
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ergodic_dso.navigation.crowdnav.scenarios import (
    CrowdNavCase,
    CrowdNavConfig,
    case_seed,
    generate_case,
)
from ergodic_dso.navigation.crowdnav.world import CrowdNavWorld
from ergodic_dso.navigation.loop import planning_state
from ergodic_dso.navigation.planning import PlannerConfig, PlanningState

__all__ = ["REWARDS", "CrowdNavEnv", "gym_available", "make_env"]

#: CrowdNav's reward: success, collision, and the factor of the discomfort penalty.
REWARDS = {"success": 1.0, "collision": -0.25, "discomfort_factor": 0.5}


class CrowdNavEnv:
    """The CrowdNav cases as an environment (see the module docstring).

    Parameters
    ----------
    config : CrowdNavConfig, optional (default: 5 people, circle crossing, ORCA, invisible
        robot)
    planner : PlannerConfig, optional, the settings of the predictions handed to
        :meth:`planning_state` (default ``dt`` the config's, ``horizon=8``)
    prediction : ``"constant-velocity"`` or ``"goal"`` (see
        :class:`~ergodic_dso.navigation.crowdnav.world.CrowdNavWorld`)
    """

    metadata: dict[str, Any] = {"render_modes": []}
    render_mode = None

    def __init__(
        self,
        config: CrowdNavConfig | None = None,
        planner: PlannerConfig | None = None,
        prediction: str = "constant-velocity",
    ) -> None:
        self.config = config if config is not None else CrowdNavConfig()
        if not isinstance(self.config, CrowdNavConfig):
            raise TypeError(f"config must be a CrowdNavConfig, got {type(config).__name__}")
        self.planner = planner if planner is not None else PlannerConfig(
            dt=self.config.dt, horizon=8
        )
        self.prediction = prediction
        self.world: CrowdNavWorld | None = None
        self.case: CrowdNavCase | None = None
        self._np_random: np.random.Generator | None = None
        self._seed: int | None = None
        self._t, self._k = 0.0, 0
        self._pos, self._vel = np.zeros(2), np.zeros(2)
        self._done = True

    @property
    def np_random(self) -> np.random.Generator:
        """The generator that draws the case seeds of ``reset()`` without a seed."""
        if self._np_random is None:
            self._np_random = np.random.default_rng()
        return self._np_random

    @property
    def time(self) -> float:
        """The episode's clock (s)."""
        return self._t

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start the case of ``seed`` (or of ``options["case"]``, a test-case index, or of
        a seed drawn from :attr:`np_random`); returns ``(observation, info)``."""
        options = dict(options or {})
        index = options.pop("case", None)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; allowed: ['case']")
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise ValueError(f"seed must be an int >= 0 or None, got {seed!r}")
            self._np_random = np.random.default_rng(int(seed))
        if index is not None:
            chosen = case_seed(index)
        elif seed is not None:
            chosen = int(seed)
        else:
            chosen = int(self.np_random.integers(0, 2**31 - 1))
        self._seed = chosen
        self.case = generate_case(self.config, chosen)
        self.world = CrowdNavWorld(self.config, self.case, self.planner, self.prediction)
        self._t, self._k = 0.0, 0
        self._pos = np.array(self.case.robot_start, dtype=np.float64)
        self._vel = np.zeros(2)
        self._done = False
        self.world.reset(0.0, self._pos, self._vel)
        return self._observation(), {"case_seed": chosen, "time": 0.0}

    def step(
        self, action: Any
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Move everybody by one ``dt``; returns ``(observation, reward, terminated,
        truncated, info)``."""
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode is over (terminated or truncated); call reset()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be a finite velocity (2,), got {action!r}")
        v_max = self.config.robot_speed
        speed = float(np.linalg.norm(a))
        if speed > v_max:
            a = a * (v_max / speed)
        cfg, dt = self.config, self.config.dt
        self.world.step(self._t, dt, self._pos, self._vel)
        self._vel = a
        self._pos = self._pos + a * dt
        self._k += 1
        self._t = self._k * dt
        collision = self.world.ended(self._t, self._pos) == "collision"
        gap = self.world.gaps[-1]
        success = not collision and bool(
            np.linalg.norm(self._pos - self.case.robot_goal) <= cfg.robot_radius
        )
        timeout = not (collision or success) and self._k >= cfg.n_steps
        danger = gap < cfg.discomfort_dist
        if success:
            reward = REWARDS["success"]
        elif collision:
            reward = REWARDS["collision"]
        elif danger:
            reward = (gap - cfg.discomfort_dist) * REWARDS["discomfort_factor"] * dt
        else:
            reward = 0.0
        self._done = collision or success or timeout
        info = {
            "success": success,
            "collision": collision,
            "timeout": timeout,
            "time": self._t,
            "min_gap": gap,
            "danger": bool(danger),
            "case_seed": self._seed,
        }
        return self._observation(), float(reward), collision or success, timeout, info

    def planning_state(self) -> PlanningState:
        """The robot's :class:`~ergodic_dso.navigation.planning.PlanningState` now, as the
        closed loop builds it, for the library's strategies and baselines
        (``policy.plan(env.planning_state()).command`` is an action)."""
        if self.world is None:
            raise RuntimeError("call reset() before planning_state()")
        obs = self.world.observe(self._t, self._pos, self._vel)
        return planning_state(
            self._t, self.world.robot, self._pos, self._vel, obs, self.world.walls
        )

    def _observation(self) -> dict[str, np.ndarray]:
        cfg, case = self.config, self.case
        robot = np.concatenate(
            [self._pos, self._vel, case.robot_goal, [cfg.robot_radius, cfg.robot_speed]]
        )
        H = case.n_humans
        humans = np.concatenate(
            [self.world.positions, self.world.velocities, np.full((H, 1), cfg.human_radius)],
            axis=1,
        ) if H else np.zeros((0, 5))
        return {"robot": robot.astype(np.float64), "humans": humans.astype(np.float64)}


_GYM_CLASS: type | None = None


def gym_available() -> bool:
    """Whether ``gymnasium`` can be imported."""
    try:
        import gymnasium  # noqa: F401
    except ImportError:
        return False
    return True


def _gym_class() -> type:
    """:class:`CrowdNavEnv` as a subclass of ``gymnasium.Env``, with its spaces (built
    once, when first asked for)."""
    global _GYM_CLASS
    if _GYM_CLASS is not None:
        return _GYM_CLASS
    import gymnasium
    from gymnasium import spaces

    class CrowdNavGymEnv(CrowdNavEnv, gymnasium.Env):
        """:class:`CrowdNavEnv` as a ``gymnasium.Env``: ``observation_space`` a ``Dict`` of
        ``Box`` es ``robot (8,)`` and ``humans (H, 5)``, ``action_space`` the velocity box
        ``[-v, v]^2`` (an action is further scaled to ``|u| <= v``)."""

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            CrowdNavEnv.__init__(self, *args, **kwargs)
            H, v = self.config.n_humans, self.config.robot_speed
            self.observation_space = spaces.Dict({
                "robot": spaces.Box(-np.inf, np.inf, (8,), np.float64),
                "humans": spaces.Box(-np.inf, np.inf, (H, 5), np.float64),
            })
            self.action_space = spaces.Box(-v, v, (2,), np.float64)

    _GYM_CLASS = CrowdNavGymEnv
    return _GYM_CLASS


def make_env(
    config: CrowdNavConfig | None = None, *, gym: bool | None = None, **kwargs: Any
) -> CrowdNavEnv:
    """A CrowdNav environment: a ``gymnasium.Env`` subclass if ``gym`` (default: whenever
    ``gymnasium`` is installed), the plain :class:`CrowdNavEnv` otherwise; ``kwargs`` go to
    its constructor (``planner``, ``prediction``).

    Raises
    ------
    ImportError
        If ``gym=True`` and ``gymnasium`` is not installed.
    """
    use_gym = gym_available() if gym is None else bool(gym)
    if use_gym:
        if not gym_available():
            raise ImportError(
                "make_env(gym=True) needs gymnasium; install it with `pip install gymnasium` "
                "or `pip install 'ergodic_dso[gym]'`"
            )
        return _gym_class()(config, **kwargs)
    return CrowdNavEnv(config, **kwargs)
