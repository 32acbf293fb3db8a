"""The Gymnasium-style CrowdNav environment: determinism of reset, the step's contract, the
same episodes as the closed loop, and the gymnasium subclass where gymnasium is installed."""

from __future__ import annotations

import numpy as np
import pytest

from ergodic_dso.navigation.crowdnav import (
    CrowdNavConfig,
    CrowdNavEnv,
    CrowdNavWorld,
    case_seed,
    crowdnav_outcome,
    generate_case,
    make_env,
    make_policy,
)
from ergodic_dso.navigation.crowdnav import env as env_module
from ergodic_dso.navigation.loop import closed_loop

pytest.importorskip("pyrvo")

INFO_KEYS = {"success", "collision", "timeout", "time", "min_gap", "danger", "case_seed"}


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_reset_with_a_seed_is_deterministic():
    env = CrowdNavEnv()
    obs1, info1 = env.reset(seed=case_seed(3))
    obs2, _ = env.reset(seed=case_seed(3))
    _same(obs1, obs2)
    obs3, info3 = env.reset(options={"case": 3})
    _same(obs1, obs3)
    assert info1["case_seed"] == info3["case_seed"] == 103
    assert obs1["robot"].shape == (8,) and obs1["humans"].shape == (5, 5)
    starts = generate_case(env.config, 103).human_starts
    np.testing.assert_array_equal(obs1["humans"][:, :2], starts)
    # a reset without a seed continues the generator seeded by the last seed
    env.reset(seed=7)
    a = [env.reset()[1]["case_seed"] for _ in range(3)]
    env.reset(seed=7)
    assert [env.reset()[1]["case_seed"] for _ in range(3)] == a
    other, _ = env.reset(seed=case_seed(4))
    assert not np.allclose(other["humans"], obs1["humans"])


def test_step_contract_and_info_keys():
    env = CrowdNavEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0, 1.0])
    env.reset(seed=case_seed(0))
    with pytest.raises(ValueError, match="action"):
        env.step([0.0, np.nan])
    obs, reward, terminated, truncated, info = env.step([0.0, 3.0])  # scaled to 1 m/s
    assert set(info) == INFO_KEYS and info["time"] == 0.25
    np.testing.assert_allclose(obs["robot"][:4], [0.0, -3.75, 0.0, 1.0])
    assert not (terminated or truncated) and reward == 0.0
    # standing still until the limit: truncated, a timeout, after 100 steps
    n = 1
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step([0.0, 0.0])
        n += 1
    assert n == 100 or info["collision"]
    assert info["timeout"] == truncated and info["collision"] == terminated
    with pytest.raises(RuntimeError, match="over"):
        env.step([0.0, 0.0])


def test_the_env_plays_the_closed_loops_episodes():
    cfg = CrowdNavConfig()
    for i in range(4):
        env = CrowdNavEnv(cfg)
        env.reset(seed=case_seed(i))
        policy = make_policy("orca", env.planner)
        path, rewards, done = [env.planning_state().robot_pos], [], False
        while not done:
            action = policy.plan(env.planning_state()).command
            obs, reward, terminated, truncated, info = env.step(action)
            path.append(obs["robot"][:2])
            rewards.append(reward)
            done = terminated or truncated
        case = generate_case(cfg, case_seed(i))
        world = CrowdNavWorld(cfg, case, env.planner)
        ep = closed_loop(make_policy("orca", env.planner), world.robot, world, cfg.dt,
                         cfg.n_steps, goal_tolerance=cfg.robot_radius)
        np.testing.assert_allclose(np.array(path), ep.robot_path, atol=1e-12)
        out = crowdnav_outcome(ep.times, ep.robot_path, ep.human_paths, case.robot_goal)
        assert info[out["outcome"]]
        last = {"success": 1.0, "collision": -0.25}.get(out["outcome"])
        if last is not None:
            assert rewards[-1] == last
        # every other step: the discomfort penalty (gap - 0.2) * 0.5 * dt, or 0
        assert all(-0.25 * 0.5 * 0.2 <= r <= 0.0 for r in rewards[:-1])


@pytest.mark.filterwarnings("ignore:.*Box observation space:UserWarning")
def test_gymnasium_env_when_installed():
    gymnasium = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    env = make_env(CrowdNavConfig(n_humans=3), gym=True)
    assert isinstance(env, gymnasium.Env) and isinstance(env, CrowdNavEnv)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=101)
    assert env.observation_space.contains(obs)


def test_without_gymnasium_the_plain_env(monkeypatch):
    monkeypatch.setattr(env_module, "gym_available", lambda: False)
    env = make_env()
    assert type(env) is CrowdNavEnv
    with pytest.raises(ImportError, match="gymnasium"):
        make_env(gym=True)
