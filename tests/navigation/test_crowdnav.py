"""The CrowdNav protocol: the seeded case generator, the metrics on hand-made episodes, the
world of the closed loop and the baselines."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ergodic_dso.navigation import metrics as M
from ergodic_dso.navigation.crowdnav import (
    CrowdNavConfig,
    CrowdNavWorld,
    case_seed,
    crowdnav_outcome,
    generate_case,
    make_policy,
    step_gaps,
)
from ergodic_dso.navigation.loop import closed_loop
from ergodic_dso.navigation.planning import PlannerConfig
from ergodic_dso.navigation.records import Plan

pytest.importorskip("pyrvo")

CONTACT = 0.3 + 0.3
SPACING = CONTACT + 0.2  # radii plus CrowdNav's discomfort distance


def _pairwise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a[:, None] - b[None], axis=-1)


# --------------------------------------------------------------------------- generator


@pytest.mark.parametrize("scenario", ["circle", "square"])
@pytest.mark.parametrize("n", [5, 10])
def test_same_seed_same_case_other_seed_other_case(scenario, n):
    cfg = CrowdNavConfig(scenario=scenario, n_humans=n)
    a, b = generate_case(cfg, case_seed(7)), generate_case(cfg, case_seed(7))
    np.testing.assert_array_equal(a.human_starts, b.human_starts)
    np.testing.assert_array_equal(a.human_goals, b.human_goals)
    c = generate_case(cfg, case_seed(8))
    assert not np.allclose(a.human_starts, c.human_starts)
    assert a.seed == 107 and a.human_starts.shape == (n, 2)
    np.testing.assert_array_equal(a.robot_start, [0.0, -4.0])
    np.testing.assert_array_equal(a.robot_goal, [0.0, 4.0])


def test_case_seed_is_the_test_offset_plus_the_index():
    assert [case_seed(i) for i in (0, 1, 499)] == [100, 101, 599]
    with pytest.raises(ValueError, match="index"):
        case_seed(-1)


# 20 people do not fit on the 4 m circle (42 starts and goals 0.8 m apart on 25 m): they
# get CrowdNav++'s circle of 6 sqrt(2) m
@pytest.mark.parametrize("n, radius", [(5, 4.0), (10, 4.0), (20, 6 * math.sqrt(2))])
def test_circle_cases_keep_the_spacing_rule(n, radius):
    cfg = CrowdNavConfig(scenario="circle", n_humans=n, circle_radius=radius)
    for i in range(40):
        case = generate_case(cfg, case_seed(i))
        starts = np.vstack([case.robot_start, case.human_starts])
        goals = np.vstack([case.robot_goal, case.human_goals])
        np.testing.assert_allclose(case.human_goals, -case.human_starts)
        # within the uniform perturbation (each axis +-0.5 m) of the circle of 4 m
        r = np.linalg.norm(case.human_starts, axis=1)
        assert np.all(np.abs(r - radius) <= math.sqrt(0.5) + 1e-12)
        off = ~np.eye(n + 1, dtype=bool)
        for x, y in itertools.product((starts, goals), repeat=2):
            assert _pairwise(x, y)[off].min() >= SPACING - 1e-12


@pytest.mark.parametrize("n", [5, 20])
def test_square_cases_keep_the_spacing_rule_and_cross_sides(n):
    cfg = CrowdNavConfig(scenario="square", n_humans=n)
    for i in range(40):
        case = generate_case(cfg, case_seed(i))
        starts = np.vstack([case.robot_start, case.human_starts])
        goals = np.vstack([case.robot_goal, case.human_goals])
        off = ~np.eye(n + 1, dtype=bool)
        assert _pairwise(starts, starts)[off].min() >= SPACING - 1e-12
        assert _pairwise(goals, goals)[off].min() >= SPACING - 1e-12
        # each person crosses from one half of the 10 m square to the other
        assert np.all(case.human_starts[:, 0] * case.human_goals[:, 0] <= 0)
        assert np.all(np.abs(np.concatenate([case.human_starts, case.human_goals])) <= 5.0)


def test_a_crowded_circle_draws_again_until_the_rule_holds():
    # on a 2.5 m circle 6 people 0.8 m apart (14 starts and goals on 15.7 m) take redraws
    cfg = CrowdNavConfig(n_humans=6, circle_radius=2.5, perturbation=0.0)
    loose = CrowdNavConfig(n_humans=6, circle_radius=2.5, perturbation=0.0, discomfort_dist=0.0)
    redrawn = 0
    for seed in range(10):
        case = generate_case(cfg, seed)
        pts = np.vstack([case.robot_start, case.robot_goal, case.human_starts, case.human_goals])
        assert _pairwise(pts, pts)[~np.eye(len(pts), dtype=bool)].min() >= SPACING - 1e-12
        redrawn += not np.array_equal(case.human_starts, generate_case(loose, seed).human_starts)
    assert redrawn >= 5  # the margin rejected draws that the looser rule kept
    with pytest.raises(ValueError, match="could not place person"):
        generate_case(CrowdNavConfig(n_humans=40, circle_radius=1.0), 0)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"scenario": "line"}, "scenario"),
        ({"n_humans": -1}, "n_humans"),
        ({"dt": 0.0}, "dt"),
        ({"human_model": "cooperative"}, "human_model"),
        ({"discomfort_dist": -0.1}, "discomfort_dist"),
        ({"time_limit": 0.1}, "time_limit"),
    ],
)
def test_bad_settings_name_the_field(kw, match):
    with pytest.raises((ValueError, TypeError), match=match):
        CrowdNavConfig(**kw)


# --------------------------------------------------------------------------- metrics


def _grid(n_steps: int, dt: float) -> np.ndarray:
    return np.arange(n_steps + 1) * dt


def test_a_collision_between_two_samples_counts():
    """The robot walks along +x, a person along +y, both at 1 m/s, sampled every 1 s; they
    pass 0.3 m apart (centres; contact is 0.6) half-way between the samples 5 and 6, where
    the samples are 0.77 m apart."""
    t = _grid(10, 1.0)
    robot = np.stack([-5.0 + t, np.zeros_like(t)], 1)
    mid = np.array([0.5, 0.0]) - 0.3 * np.array([1.0, 1.0]) / math.sqrt(2)
    human = mid + (t - 5.5)[:, None] * np.array([0.0, 1.0])
    # the samples alone see no contact ...
    assert np.linalg.norm(robot - human, axis=1).min() > CONTACT + 0.16
    assert M.min_separation(robot, human, CONTACT, interpolate=False) > 0
    out = crowdnav_outcome(t, robot, human[None], goal=(5.0, 0.0), time_limit=10.0)
    # ... the swept distance does, in step 6 (from t = 5 to t = 6)
    assert out["outcome"] == "collision" and out["collision"] == 1.0
    assert out["success"] == 0.0 and math.isnan(out["navigation_time"])
    assert out["end_time"] == 6.0 and out["steps"] == 6.0
    assert out["min_gap"] == pytest.approx(0.3 - CONTACT, abs=1e-12)
    gaps = step_gaps(robot, human[None], 0.3, 0.3)
    assert gaps[5] == pytest.approx(-0.3, abs=1e-12) and np.all(np.delete(gaps, 5) > 0)


def test_success_time_is_the_first_sample_within_the_radius():
    dt = 0.25
    t = _grid(100, dt)
    y = np.minimum(-4.0 + t, 4.0)  # 1 m/s to the goal, then standing on it
    robot = np.stack([np.zeros_like(t), y], 1)
    far = np.tile([[20.0, 20.0]], (len(t), 1))[None]
    out = crowdnav_outcome(t, robot, far, goal=(0.0, 4.0))
    # 8 - 0.25 k <= 0.3 first at k = 31
    assert out["outcome"] == "success" and out["navigation_time"] == pytest.approx(31 * dt)
    assert out["steps"] == 31.0 and out["danger_steps"] == 0.0
    assert out["path_length"] == pytest.approx(31 * dt)
    assert out["rms_jerk"] == pytest.approx(0.0, abs=1e-9)


def test_timeout_and_the_danger_frequency():
    """A robot standing at the origin for 25 s; a person passes on y = 0.75 at 1 m/s from
    x = -5: the gap sqrt(x^2 + 0.75^2) - 0.6 is below 0.2 m for |x| < 0.278, touched by
    the four steps that end at x = -0.25, 0, 0.25 and 0.5."""
    dt = 0.25
    t = _grid(100, dt)
    robot = np.zeros((len(t), 2))
    human = np.stack([-5.0 + t, np.full_like(t, 0.75)], 1)
    out = crowdnav_outcome(t, robot, human[None], goal=(0.0, 4.0))
    assert out["outcome"] == "timeout" and out["end_time"] == 25.0 and out["steps"] == 100
    assert out["danger_steps"] == 4.0 and out["danger_frequency"] == pytest.approx(0.04)
    assert out["min_gap"] == pytest.approx(0.15, abs=1e-12)
    assert out["path_length"] == 0.0


def test_a_step_with_contact_and_arrival_is_a_collision():
    t = _grid(4, 1.0)
    robot = np.stack([np.zeros(5), np.array([0.0, 1.0, 2.0, 3.0, 4.0])], 1)
    human = np.tile([[0.0, 4.5]], (5, 1))  # 0.5 m beside the goal, 0.5 m from the robot
    out = crowdnav_outcome(t, robot, human[None], goal=(0.0, 4.0), time_limit=4.0)
    assert out["outcome"] == "collision" and out["end_time"] == 4.0


def test_an_episode_cut_short_has_no_outcome():
    t = _grid(10, 0.25)
    robot = np.zeros((11, 2))
    with pytest.raises(ValueError, match="before the time limit"):
        crowdnav_outcome(t, robot, np.full((1, 11, 2), 9.0), goal=(0.0, 4.0))


def test_step_gaps_match_dense_sampling():
    rng = np.random.default_rng(0)
    robot = np.cumsum(rng.normal(0, 0.4, (30, 2)), 0)
    humans = robot[None] + rng.normal(0, 1.0, (3, 30, 2))
    s = np.linspace(0, 1, 4001)[:, None]
    dense = []
    for k in range(29):
        per = []
        for h in range(3):
            r0 = robot[k] - humans[h, k]
            r1 = robot[k + 1] - humans[h, k + 1]
            per.append(np.linalg.norm(r0 + s * (r1 - r0), axis=1).min() - CONTACT)
        dense.append(min(per))
    np.testing.assert_allclose(step_gaps(robot, humans, 0.3, 0.3), dense, atol=1e-6)


# --------------------------------------------------------------------------- the loop


def _run(config, case, policy, planner):
    world = CrowdNavWorld(config, case, planner)
    ep = closed_loop(policy, world.robot, world, config.dt, config.n_steps,
                     goal_tolerance=config.robot_radius)
    out = crowdnav_outcome(ep.times, ep.robot_path, ep.human_paths, case.robot_goal,
                           time_limit=config.time_limit)
    return ep, out


class _Standing:
    """A robot that never moves."""

    name = "standing"

    def reset(self):
        pass

    def plan(self, state):
        return Plan(self.name, None, [], np.zeros(2), {"seconds": 0.0})


PLANNER = PlannerConfig(dt=0.25, horizon=8)


@pytest.mark.parametrize("policy", ["orca", "social-force"])
def test_the_loop_ends_at_the_event_of_the_metrics(policy):
    if policy == "social-force":
        pytest.importorskip("pysocialforce")
    cfg = CrowdNavConfig()
    seen = set()
    for i in range(6):
        case = generate_case(cfg, case_seed(i))
        ep, out = _run(cfg, case, make_policy(policy, PLANNER), PLANNER)
        expect = {"success": "reached", "collision": "collision", "timeout": "timeout"}
        assert ep.status == expect[out["outcome"]]
        assert ep.times[-1] == pytest.approx(out["end_time"])
        moved = np.linalg.norm(np.diff(ep.robot_path, axis=0), axis=1) / cfg.dt
        assert 0.5 < moved.max() <= cfg.robot_speed + 1e-9
        seen.add(out["outcome"])
    # invisible people never make room: both baselines collide in some of these cases
    assert "collision" in seen


def test_invisible_robot_leaves_the_people_alone_visible_does_not():
    case = generate_case(CrowdNavConfig(), case_seed(2))
    paths = {}
    for visible in (False, True):
        cfg = CrowdNavConfig(robot_visible=visible)
        for name, pol in (("standing", _Standing()), ("orca", make_policy("orca", PLANNER))):
            ep, _ = _run(cfg, case, pol, PLANNER)
            paths[visible, name] = ep.human_paths
    k = min(paths[False, "orca"].shape[1], paths[False, "standing"].shape[1])
    np.testing.assert_array_equal(paths[False, "orca"][:, :k], paths[False, "standing"][:, :k])
    k = min(paths[True, "orca"].shape[1], paths[True, "standing"].shape[1])
    assert not np.allclose(paths[True, "orca"][:, :k], paths[True, "standing"][:, :k])


def test_constant_velocity_predictions_follow_the_observed_velocity():
    cfg = CrowdNavConfig()
    world = CrowdNavWorld(cfg, generate_case(cfg, case_seed(0)), PLANNER)
    world.reset(0.0, np.array([0.0, -4.0]), np.zeros(2))
    obs0 = world.observe(0.0, np.array([0.0, -4.0]), np.zeros(2))
    np.testing.assert_allclose(obs0.priors[0].mean().numpy(), np.tile(obs0.positions[0], (8, 1)))
    world.step(0.0, 0.25, np.array([0.0, -4.0]), np.zeros(2))
    obs = world.observe(0.25, np.array([0.0, -4.0]), np.zeros(2))
    v = obs.velocities[0]
    assert np.linalg.norm(v) > 0.5
    want = obs.positions[0] + 0.25 * np.arange(1, 9)[:, None] * v
    np.testing.assert_allclose(obs.priors[0].mean().numpy(), want, atol=1e-12)


def test_policies_by_name():
    assert make_policy("ptp", PLANNER).name == "ptp"
    with pytest.raises(ValueError, match="policy must be one of"):
        make_policy("sarl", PLANNER)
    with pytest.raises(ValueError, match="options"):
        make_policy("ptp", PLANNER, radius_margin=0.1)
