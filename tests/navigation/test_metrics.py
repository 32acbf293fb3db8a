"""Tests for ergodic_dso.navigation.metrics on hand-made trajectories with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ergodic_dso.navigation import metrics as M
from ergodic_dso.navigation.scenes import bottleneck, open_room


def _line(
    speed: float = 1.0,
    t_end: float = 10.0,
    dt: float = 0.1,
    start=(-5.0, 0.0),
    direction=(1.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    t = np.round(np.arange(0.0, t_end + 1e-9, dt), 12)
    path = np.asarray(start) + speed * t[:, None] * np.asarray(direction)
    return t, path


def test_straight_line_constant_speed() -> None:
    t, path = _line(speed=1.0, t_end=10.0)
    assert M.path_length(path) == pytest.approx(10.0)
    assert M.detour_ratio(path, path[0], path[-1]) == pytest.approx(1.0)
    assert M.peak_accel(t, path) == pytest.approx(0.0, abs=1e-9)
    assert M.rms_jerk(t, path) == pytest.approx(0.0, abs=1e-6)
    # first time within 0.2 m of the goal (5, 0) at 1 m/s from (-5, 0): exactly 9.8 s
    assert M.time_to_goal(t, path, (5.0, 0.0), tol=0.2) == pytest.approx(9.8)
    assert M.time_to_goal(t, path, (5.0, 3.0), tol=0.2) == math.inf
    assert M.freezing(t, path, preferred_speed=1.0) == 0
    assert M.freezing_time(t, path, preferred_speed=1.0) == 0.0


def test_l_shaped_path() -> None:
    leg = np.linspace(0.0, 3.0, 31)
    path = np.concatenate(
        [np.stack([leg, 0 * leg], 1), np.stack([0 * leg[1:] + 3, leg[1:] * 4 / 3], 1)]
    )
    assert M.path_length(path) == pytest.approx(7.0)  # 3 + 4
    assert M.detour_ratio(path, (0.0, 0.0), (3.0, 4.0)) == pytest.approx(7.0 / 5.0)


def test_plan_motion_checks_on_hand_made_plans():
    # one plan: the robot from (0, 0) steps (1, 0), (2, 0); the person from (2, 0.5) to
    # (0, 0.5) then (-1, 0.5): they cross between the start and the first step at 0.5 m
    rs = np.array([[0.0, 0.0]])
    rp = np.array([[[1.0, 0.0], [2.0, 0.0]]])
    hs = np.array([[[2.0, 0.5]]])
    hp = np.array([[[[0.0, 0.5], [-1.0, 0.5]]]])
    out = M.plan_motion_checks(rs, rp, hs, hp, dt=0.5)
    assert out["plan_speed_robot"] == pytest.approx(2.0)  # 1 m per 0.5 s
    assert out["plan_speed_human"] == pytest.approx(4.0)  # 2 m in the first step
    # relative motion from (2, 0.5) to (-1, 0.5): passes at 0.5 m, between the samples
    assert out["plan_min_distance"] == pytest.approx(0.5)
    # at the samples alone the closest would be |(-1, 0.5)| = 1.12 m
    with pytest.raises(ValueError, match="human_plans"):
        M.plan_motion_checks(rs, rp, hs, hp[:, :, :1], dt=0.5)
    with pytest.raises(ValueError, match="dt"):
        M.plan_motion_checks(rs, rp, hs, hp, dt=0.0)


def test_retreat_is_the_largest_drop_of_progress():
    # along x to 2, back to 0.5, on to 3: backs away 1.5 m; sideways motion is no retreat
    path = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.5, 1.0], [3.0, 0.0]])
    assert M.retreat(path, (0.0, 0.0), (4.0, 0.0)) == pytest.approx(1.5)
    assert M.retreat(path[:3], (0.0, 0.0), (4.0, 0.0)) == 0.0
    # the progress is measured along the start-goal line, whatever its direction
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    assert M.retreat(path @ rot.T, (0.0, 0.0), (0.0, 4.0)) == pytest.approx(1.5)
    with pytest.raises(ValueError, match="start and goal"):
        M.retreat(path, (1.0, 0.0), (1.0, 0.0))


def test_accel_and_jerk_known_values() -> None:
    t = np.arange(0.0, 2.0 + 1e-9, 0.1)
    a = 0.8
    quad = np.stack([0.5 * a * t**2, np.zeros_like(t)], 1)
    assert M.peak_accel(t, quad) == pytest.approx(a)
    assert M.rms_jerk(t, quad) == pytest.approx(0.0, abs=1e-8)
    c = 0.3
    cubic = np.stack([c * t**3, np.zeros_like(t)], 1)
    assert M.rms_jerk(t, cubic) == pytest.approx(6 * c)
    with pytest.raises(ValueError, match="uniform"):
        M.peak_accel(np.array([0.0, 0.1, 0.3, 0.4]), np.zeros((4, 2)))


def test_min_separation_known_distance() -> None:
    # a at y = 0 going +x, b at y = 1 going -x: they pass 1 m apart at t = 5 (between samples)
    t = np.arange(0.0, 10.0 + 1e-9, 0.3)
    a = np.stack([-5.0 + t, np.zeros_like(t)], 1)
    b = np.stack([5.0 - t, np.ones_like(t)], 1)
    assert M.min_separation(a, b) == pytest.approx(1.0)
    assert M.min_separation(a, b, radii_sum=0.6) == pytest.approx(0.4)
    sampled = M.min_separation(a, b, interpolate=False)
    assert sampled > 1.0 and sampled == pytest.approx(math.hypot(0.2, 1.0))


def test_exactly_two_contacts() -> None:
    # b sits still; a passes through contact, leaves, and comes back once more
    t = np.arange(0.0, 8.0 + 1e-9, 0.1)
    x = np.where(t < 4.0, -2.0 + t, 6.0 - t)  # there and back along x
    a = np.stack([x, np.zeros_like(t)], 1)
    b = np.zeros_like(a)
    assert M.collisions(a, b, radius_sum=0.6) == 2
    assert M.collisions(a, b, radius_sum=0.6, interpolate=False) == 2
    assert M.collisions(a, b + np.array([0.0, 0.7]), radius_sum=0.6) == 0


def test_contact_between_samples_only_counts_with_interpolation() -> None:
    t = np.array([0.0, 1.0, 2.0])
    a = np.array([[-1.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    b = np.zeros_like(a)
    assert M.collisions(a, b, 0.5) == 1
    assert M.collisions(a, b, 0.5, interpolate=False) == 0
    assert M.min_separation(a, b) == pytest.approx(0.0)
    del t


def test_wall_contacts() -> None:
    scene = bottleneck()
    # a path along y = 3.5 (0.5 m from the top wall) that dips to y = 3.8 twice
    t = np.arange(0.0, 10.0 + 1e-9, 0.1)
    y = np.full_like(t, 3.5)
    y[(t > 2) & (t < 3)] = 3.8
    y[(t > 6) & (t < 7)] = 3.8
    x = -5.0 + 0.4 * t  # stays left of the dividing wall
    path = np.stack([x, y], 1)
    assert M.wall_contacts(path, scene, radius=0.3) == 2
    assert M.wall_contacts(path, scene, radius=0.1) == 0


def test_freezing_one_episode_of_known_duration() -> None:
    dt = 0.1
    t = np.round(np.arange(0.0, 6.0 + 1e-9, dt), 12)
    # moves at 1 m/s, stands still on [2.0, 3.5], then moves again
    x = np.where(t < 2.0, t, np.where(t < 3.5, 2.0, 2.0 + (t - 3.5)))
    path = np.stack([x, np.zeros_like(t)], 1)
    assert M.freezing(t, path, preferred_speed=1.0) == 1
    assert M.freezing_time(t, path, preferred_speed=1.0) == pytest.approx(1.5)
    # a 1.5 s stop is not an episode when 2 s are required
    assert M.freezing(t, path, preferred_speed=1.0, min_duration=2.0) == 0
    # standing still after arrival is ignored with `until`
    assert M.freezing(t, path, preferred_speed=1.0, until=2.0) == 0


def test_door_time_gap_known() -> None:
    scene = bottleneck()
    t = np.arange(0.0, 12.0 + 1e-9, 0.2)
    robot = np.stack([-5.0 + t, np.zeros_like(t)], 1)  # crosses x = 0 at 5 s
    human = np.stack([5.0 - 1.25 * t, 0.3 * np.ones_like(t)], 1)  # crosses at 4 s
    assert M.door_time_gap(t, robot, human, scene) == pytest.approx(1.0)
    still = np.tile([3.0, 0.0], (t.shape[0], 1))
    assert M.door_time_gap(t, robot, still, scene) == math.inf
    assert math.isnan(M.door_time_gap(t, robot, human, open_room()))


def test_ade_fde_and_pacing_mismatch() -> None:
    true = np.stack([np.arange(5.0), np.zeros(5)], 1)
    pred = true + np.array([0.0, 0.5])
    pred[-1, 1] = 1.5
    assert M.ade(pred, true) == pytest.approx((4 * 0.5 + 1.5) / 5)
    assert M.fde(pred, true) == pytest.approx(1.5)
    assert M.ade(np.stack([pred, true]), np.stack([true, true])) == pytest.approx(0.35)

    f = np.full(4, 0.2)
    v = np.full(4, 1.2)
    assert M.pacing_mismatch(f, f, v, v) == pytest.approx(0.0)
    # twice the flexibility and 10 % too slow
    flex, pace = M.pacing_mismatch_terms(2 * f, f, 0.9 * v, v)
    assert flex == pytest.approx(math.log(2.0)) and pace == pytest.approx(0.1)
    assert M.pacing_mismatch(f / 2, f, 1.1 * v, v) == pytest.approx(math.log(2.0) + 0.1)
    # a point prediction gives a large but finite value
    assert math.isfinite(M.pacing_mismatch(np.zeros(4), f, v, v))


def test_episode_metrics_keys_and_values() -> None:
    scene = bottleneck()
    t = np.round(np.arange(0.0, 12.0 + 1e-9, 0.2), 12)
    robot = np.stack([np.minimum(-5.0 + t, 5.0), np.zeros_like(t)], 1)
    human = np.stack([np.maximum(5.0 - 1.25 * t, -5.0), 0.8 * np.ones_like(t)], 1)
    out = M.episode_metrics(
        t,
        robot,
        human[None],
        scene,
        predicted_human_paths=human[None],
        predicted_flex=np.ones(3),
        realised_flex=np.ones(3),
        predicted_speed=np.ones(3),
        realised_speed=np.ones(3),
    )
    for key in M.EPISODE_KEYS + ("ade", "fde", "pacing_mismatch"):
        assert key in out and isinstance(out[key], float)
    assert out["time_to_goal"] == pytest.approx(9.8)
    assert out["path_length"] == pytest.approx(10.0)
    assert out["detour_ratio"] == pytest.approx(1.0)
    assert out["min_separation"] == pytest.approx(0.8 - 0.6)
    assert out["collisions"] == 0.0 and out["wall_contacts"] == 0.0
    assert out["door_time_gap"] == pytest.approx(1.0)
    assert out["freezing"] == 0.0  # standing at the goal after 10 s is not freezing
    assert out["peak_accel"] == pytest.approx(1.0 / 0.2)  # the stop at the goal
    assert out["ade"] == 0.0 and out["pacing_mismatch"] == 0.0
    # torch inputs and a (K, 2) single human work too
    out2 = M.episode_metrics(torch.as_tensor(t), torch.as_tensor(robot), human, scene)
    assert out2["min_separation"] == pytest.approx(out["min_separation"])


@pytest.mark.parametrize(
    ("call", "arg"),
    [
        (lambda: M.path_length(np.zeros(5)), "path"),
        (lambda: M.detour_ratio(np.zeros((3, 2)), (0.0, 0.0, 0.0), (1.0, 0.0)), "start"),
        (lambda: M.detour_ratio(np.zeros((3, 2)), (1.0, 0.0), (1.0, 0.0)), "start and goal"),
        (lambda: M.time_to_goal(np.arange(3.0), np.zeros((4, 2)), (0.0, 0.0)), "path"),
        (lambda: M.time_to_goal(np.array([0.0, 0.0, 1.0]), np.zeros((3, 2)), (0, 0)), "times"),
        (lambda: M.min_separation(np.zeros((3, 2)), np.zeros((4, 2))), "path_b"),
        (lambda: M.collisions(np.zeros((3, 2)), np.zeros((3, 3)), 0.6), "path_b"),
        (lambda: M.wall_contacts(np.zeros((3, 3)), bottleneck(), 0.3), "path"),
        (lambda: M.peak_accel(np.arange(2.0), np.zeros((2, 2))), "path"),
        (lambda: M.rms_jerk(np.arange(3.0), np.zeros((3, 2))), "path"),
        (lambda: M.freezing(np.arange(3.0), np.zeros((3, 2)), 0.0), "preferred_speed"),
        (lambda: M.ade(np.zeros((3, 2)), np.zeros((4, 2))), "true"),
        (
            lambda: M.pacing_mismatch(np.ones(3), np.ones(4), np.ones(3), np.ones(3)),
            "realised_flex",
        ),
        (
            lambda: M.pacing_mismatch(np.ones(3), np.ones(3), np.ones(3), np.zeros(3)),
            "realised_speed",
        ),
        (
            lambda: M.episode_metrics(
                np.arange(5.0), np.zeros((5, 2)), np.zeros((1, 4, 2)), bottleneck()
            ),
            "human_paths",
        ),
        (
            lambda: M.episode_metrics(
                np.arange(5.0), np.zeros((5, 2)), np.zeros((3, 5, 2)), bottleneck()
            ),
            "human_paths",
        ),
    ],
)
def test_bad_shapes_raise(call, arg) -> None:
    with pytest.raises(ValueError, match=arg):
        call()
