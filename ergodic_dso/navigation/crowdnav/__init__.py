"""The CrowdNav protocol (Chen et al., ICRA 2019; Liu et al., ICRA 2023): seeded circle- and
square-crossing cases, its metrics, the baselines, and a Gymnasium-style environment.

=====================  ======================================================================
``scenarios``          :class:`CrowdNavConfig` (one setting), :func:`generate_case` (case
                       ``i`` seeded :func:`case_seed` ``= 100 + i``), :func:`case_scene`
``metrics``            :func:`crowdnav_outcome`: success, collision (swept, continuous between
                       samples), timeout, navigation time, danger frequency, path, jerk
``world``              :class:`CrowdNavWorld`: the closed loop's world of a case (ends at the
                       first collision; constant-velocity predictions)
``policies``           :func:`make_policy`: the ORCA and social-force robots, and the library's
                       strategies
``env``                :class:`CrowdNavEnv` / :func:`make_env` (``gymnasium.Env`` where
                       installed)
=====================  ======================================================================
"""

from ergodic_dso.navigation.crowdnav.env import REWARDS, CrowdNavEnv, gym_available, make_env
from ergodic_dso.navigation.crowdnav.metrics import (
    OUTCOME_KEYS,
    OUTCOMES,
    crowdnav_outcome,
    step_gaps,
)
from ergodic_dso.navigation.crowdnav.policies import (
    POLICIES,
    ROBOT_POLICIES,
    ModelRobot,
    ORCARobot,
    SocialForceRobot,
    make_policy,
    robot_first_state,
)
from ergodic_dso.navigation.crowdnav.scenarios import (
    SCENARIOS,
    TEST_SEED_OFFSET,
    CrowdNavCase,
    CrowdNavConfig,
    case_scene,
    case_seed,
    generate_case,
)
from ergodic_dso.navigation.crowdnav.world import (
    ORCA_OPTIONS,
    PREDICTIONS,
    CrowdNavWorld,
    constant_velocity_prior,
    crowdnav_human_model,
)

__all__ = [
    "ORCA_OPTIONS",
    "OUTCOMES",
    "OUTCOME_KEYS",
    "POLICIES",
    "PREDICTIONS",
    "REWARDS",
    "ROBOT_POLICIES",
    "SCENARIOS",
    "TEST_SEED_OFFSET",
    "CrowdNavCase",
    "CrowdNavConfig",
    "CrowdNavEnv",
    "CrowdNavWorld",
    "ModelRobot",
    "ORCARobot",
    "SocialForceRobot",
    "case_scene",
    "case_seed",
    "constant_velocity_prior",
    "crowdnav_human_model",
    "crowdnav_outcome",
    "generate_case",
    "gym_available",
    "make_env",
    "make_policy",
    "robot_first_state",
    "step_gaps",
]
