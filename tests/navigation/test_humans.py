"""Closed-loop checks of the human models in ``ergodic_dso.navigation.humans``.

Each scenario is integrated here as the simulator will do it (``pos += vel * dt``), with the
robot moving on its own straight line and never controlled by the model.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ergodic_dso.navigation import humans
from ergodic_dso.navigation.humans import (
    HUMAN_MODELS,
    ORCA,
    ConstantVelocity,
    Cooperative,
    HumanModel,
    WorldState,
    make_human_model,
)
from ergodic_dso.navigation.strategies import PlannerConfig

REPO = Path(__file__).resolve().parents[2]
DT = 0.2
SPEED = 1.3  # preferred speed (m/s)
RADIUS = 0.3  # human and robot radius (m)
MODELS = ["constant-velocity", "social-force", "orca"]


def room_walls(width: float = 12.0, height: float = 8.0, thick: float = 1.0) -> np.ndarray:
    """Four boxes just outside the room ``[-w/2, w/2] x [-h/2, h/2]``; shape (4, 2, 2)."""
    x, y = width / 2, height / 2
    return np.array(
        [
            [[-x - thick, -y - thick], [x + thick, -y]],
            [[-x - thick, y], [x + thick, y + thick]],
            [[-x - thick, -y], [-x, y]],
            [[x, -y], [x + thick, y]],
        ]
    )


def corridor_walls(half_width: float = 1.25) -> np.ndarray:
    """A straight corridor along x, ``|y| < half_width``; shape (2, 2, 2)."""
    return np.array(
        [
            [[-8.0, half_width], [8.0, half_width + 1.0]],
            [[-8.0, -half_width - 1.0], [8.0, -half_width]],
        ]
    )


def door_walls(door: float = 1.8) -> np.ndarray:
    """The room with a wall at x = 0 holding a door of width ``door`` centred at y = 0."""
    wall = np.array([[[-0.1, door / 2], [0.1, 4.0]], [[-0.1, -4.0], [0.1, -door / 2]]])
    return np.concatenate([room_walls(), wall])


def simulate(
    model: HumanModel,
    start: np.ndarray | list,
    goal: np.ndarray | list,
    walls: np.ndarray,
    robot_pos: np.ndarray | list,
    robot_vel: np.ndarray | list,
    duration: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run a closed loop; returns human positions (N+1, H, 2), robot positions (N+1, 2) and
    human velocities (N, H, 2)."""
    pos = np.array(start, dtype=float).reshape(-1, 2)
    goal = np.array(goal, dtype=float).reshape(-1, 2)
    n_h = pos.shape[0]
    vel = np.zeros_like(pos)
    rpos, rvel = np.array(robot_pos, dtype=float), np.array(robot_vel, dtype=float)
    traj, rtraj, vels = [pos.copy()], [rpos.copy()], []
    for k in range(int(round(duration / DT))):
        state = WorldState(
            t=k * DT,
            dt=DT,
            humans_pos=pos,
            humans_vel=vel,
            humans_goal=goal,
            humans_speed=np.full(n_h, SPEED),
            humans_radius=np.full(n_h, RADIUS),
            robot_pos=rpos,
            robot_vel=rvel,
            robot_radius=RADIUS,
            walls=walls,
        )
        if k == 0:
            model.reset(state)
        vel = model.step(state)
        assert vel.shape == (n_h, 2) and vel.dtype == np.float64
        assert np.all(np.isfinite(vel))
        pos = pos + vel * DT
        rpos = rpos + rvel * DT
        traj.append(pos.copy())
        rtraj.append(rpos.copy())
        vels.append(vel)
    return np.array(traj), np.array(rtraj), np.array(vels)


def box_clearance(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 2) to the nearest wall box (negative inside); shape (N,)."""
    lo, hi = walls[None, :, 0, :], walls[None, :, 1, :]
    p = points[:, None, :]
    outside = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=-1)
    inside = np.minimum(p - lo, hi - p).min(axis=-1)
    return np.where(outside > 0.0, outside, -inside).min(axis=1)


def first_arrival(traj: np.ndarray, goal: np.ndarray, tol: float = 0.1 + 1e-6) -> float:
    """Time at which human 0 first comes within ``tol`` of its goal (inf if never)."""
    dist = np.linalg.norm(traj[:, 0] - np.asarray(goal), axis=1)
    hit = np.flatnonzero(dist <= tol)
    return float(hit[0] * DT) if hit.size else np.inf


# --------------------------------------------------------------------------------------------
# registry and construction
# --------------------------------------------------------------------------------------------


def test_registry_and_factory() -> None:
    assert set(HUMAN_MODELS) == {"cooperative", *MODELS}
    for name in HUMAN_MODELS:
        model = make_human_model(name)
        assert isinstance(model, HUMAN_MODELS[name]) and model.name == name
    assert make_human_model("orca", time_horizon=1.0).time_horizon == 1.0
    with pytest.raises(ValueError, match="constant-velocity.*social-force.*orca"):
        make_human_model("helbing")


def test_world_state_converts_and_checks() -> None:
    state = WorldState(
        t=0,
        dt=0.2,
        humans_pos=[[0, 0]],
        humans_vel=[[0, 0]],
        humans_goal=[[1, 0]],
        humans_speed=[1],
        humans_radius=[0.3],
        robot_pos=[3, 3],
        robot_vel=[0, 0],
        robot_radius=0.3,
        walls=[],
    )
    assert state.humans_pos.dtype == np.float64 and state.walls.shape == (0, 2, 2)
    assert state.n_humans == 1
    with pytest.raises(ValueError, match="humans_goal"):
        bad_goal = [[1, 0], [2, 0]]
        WorldState(0, 0.2, [[0, 0]], [[0, 0]], bad_goal, [1], [0.3], [3, 3], [0, 0], 0.3, [])


def test_missing_libraries_raise_import_error_with_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyrvo", None)
    monkeypatch.setitem(sys.modules, "pysocialforce", None)
    monkeypatch.setattr(humans.social_force, "_PSF", None)
    with pytest.raises(ImportError, match="pip install pyrvo"):
        ORCA()
    with pytest.raises(ImportError, match="pip install pysocialforce"):
        make_human_model("social-force")
    # the rest still works
    traj, _, _ = simulate(
        make_human_model("constant-velocity"), [0, 0], [2, 0], room_walls(), [5, 3], [0, 0], 3.0
    )
    assert first_arrival(traj, [2, 0]) < 2.0


def test_social_force_import_leaves_logging_alone(tmp_path: Path) -> None:
    # pysocialforce sets the root logger to DEBUG and opens ./file.log when imported; checked
    # in a fresh interpreter, since the import happens once per process
    code = (
        "import logging, os\n"
        "from ergodic_dso.navigation.humans import SocialForce\n"
        "SocialForce()\n"
        "root = logging.getLogger()\n"
        "assert root.level == logging.WARNING, root.level\n"
        "assert not root.handlers, root.handlers\n"
        "assert not os.path.exists('file.log')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert "DEBUG" not in done.stderr


def test_cooperative_is_built_from_the_robots_planner() -> None:
    planner = PlannerConfig(horizon=7, dt=0.25)
    model = make_human_model(
        "cooperative", planner=planner, robot_speed=1.1, true_std=0.4, prior_std=0.2
    )
    assert isinstance(model, Cooperative)
    assert (model.config.horizon, model.config.dt, model.config.prior_std) == (7, 0.25, 0.2)
    assert model.true_std == 0.4 and model.robot_speed == 1.1
    assert planner.prior_std == 0.3  # the robot's own settings are left alone
    # the library models ignore what the simulator knows of the robot
    assert make_human_model("constant-velocity", planner=planner, robot_speed=1.1).name
    with pytest.raises(ValueError, match="not options of the cooperative human"):
        make_human_model("cooperative", planner=planner, wall_sigma=0.1)


# --------------------------------------------------------------------------------------------
# behaviour
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", MODELS)
def test_lone_human_reaches_goal_within_speed_limit(name: str) -> None:
    start, goal = np.array([-5.0, -3.0]), np.array([5.0, 3.0])
    straight_time = np.linalg.norm(goal - start) / SPEED  # 8.97 s
    traj, _, vel = simulate(
        make_human_model(name), start, goal, room_walls(), [5.5, -3.5], [0.0, 0.0], 20.0
    )
    # measured: 9.0 s (constant velocity), 9.2 s (social force), 9.0 s (ORCA)
    assert first_arrival(traj, goal) <= 1.2 * straight_time
    assert np.linalg.norm(traj[-1, 0] - goal) <= 0.1 + 1e-6  # and stays there
    assert np.linalg.norm(vel, axis=-1).max() <= 1.5 * SPEED + 1e-9


def head_on(name: str, offset: float = 0.0) -> tuple[float, float]:
    """Human from (-5, offset) to (5, offset) in a 2.5 m corridor; the robot walks from (5, 0)
    straight along y = 0 at 1 m/s. Returns (min centre distance, arrival time)."""
    start, goal = [-5.0, offset], [5.0, offset]
    traj, rtraj, vel = simulate(
        make_human_model(name), start, goal, corridor_walls(), [5.0, 0.0], [-1.0, 0.0], 14.0
    )
    assert np.linalg.norm(vel, axis=-1).max() <= 1.5 * SPEED + 1e-9
    return float(np.linalg.norm(traj[:, 0] - rtraj, axis=1).min()), first_arrival(traj, goal)


def test_head_on_constant_velocity_collides() -> None:
    # the non-reactive baseline shows the scenario is a real conflict
    assert head_on("constant-velocity")[0] < 0.2  # measured 0.12 (one step apart)


def test_head_on_orca_keeps_distance() -> None:
    d_min, arrival = head_on("orca")
    assert d_min > 0.3  # measured 0.608 (radii sum 0.6)
    assert arrival < 12.0  # measured 7.8 s


@pytest.mark.xfail(
    strict=True,
    reason="pysocialforce's social force has no sideways component for agents on one line and "
    "ignores radii: the robot pushes the human backwards; measured min centre distance 0.015 m",
)
def test_head_on_social_force_keeps_distance() -> None:
    assert head_on("social-force")[0] > 0.3


def test_head_on_social_force_avoids_when_off_line() -> None:
    # 0.2 m off the robot's line: constant velocity passes at 0.23 m, social force swerves
    d_min, arrival = head_on("social-force", offset=0.2)
    assert head_on("constant-velocity", offset=0.2)[0] < 0.25
    assert d_min > 0.3  # measured 0.42
    assert arrival < 12.0  # measured 8.2 s


@pytest.mark.parametrize(
    ("start", "goal", "arrives"),
    [
        ([5.0, 0.5], [-5.0, 0.5], True),  # through the 1.8 m door (measured clearance 0.40 m)
        ([2.0, -0.5], [-5.0, 3.0], True),  # through the door, then past its edge (0.33 m)
        # goal straight behind the wall: ORCA has no path planning, so the human walks up to
        # the wall and stays there (clearance 0.30 m = its radius) without entering it
        ([3.0, 2.5], [-3.0, 2.5], False),
    ],
)
def test_orca_never_enters_a_wall(start: list, goal: list, arrives: bool) -> None:
    walls = door_walls(1.8)
    traj, _, _ = simulate(make_human_model("orca"), start, goal, walls, [5.5, -3.5], [0, 0], 15.0)
    clearance = box_clearance(traj[:, 0], walls)
    assert clearance.min() > 0.0  # centre never inside a box
    assert clearance.min() >= RADIUS - 0.01  # and the body does not overlap one
    assert (first_arrival(traj, goal) < 12.0) == arrives


# --------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------


def crowd(seed: int = 0, n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    start = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-3, 3, n)])
    goal = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-3, 3, n)])
    return start, goal


@pytest.mark.parametrize("name", MODELS)
def test_crowd_outputs_are_finite_and_deterministic(name: str) -> None:
    start, goal = crowd()
    run = lambda model: simulate(  # noqa: E731
        model, start, goal, door_walls(), [-5.0, 0.0], [0.8, 0.1], 6.0
    )
    a = run(make_human_model(name))
    b = run(make_human_model(name))
    model = make_human_model(name)
    run(model)
    c = run(model)  # reused after reset
    for x, y, z in zip(a, b, c, strict=True):
        assert np.array_equal(x, y) and np.array_equal(x, z)
    assert a[2].shape == (30, 6, 2)
    assert np.linalg.norm(a[2], axis=-1).max() <= 1.5 * SPEED + 1e-9


@pytest.mark.parametrize("name", MODELS)
def test_no_humans(name: str) -> None:
    state = WorldState(
        0.0,
        DT,
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        np.zeros(0),
        np.zeros(0),
        np.zeros(2),
        np.ones(2),
        RADIUS,
        room_walls(),
    )
    model = make_human_model(name)
    model.reset(state)
    assert model.step(state).shape == (0, 2)


def test_constant_velocity_keeps_velocity_and_stops_at_goal() -> None:
    model = ConstantVelocity()
    state = WorldState(
        0.0,
        DT,
        [[0.0, 0.0], [1.0, 1.0]],
        [[0.5, 0.0], [0.0, 0.0]],
        [[-3.0, 0.0], [1.05, 1.0]],
        [1.0, 1.0],
        [0.3, 0.3],
        [9.0, 9.0],
        [0.0, 0.0],
        0.3,
        np.zeros((0, 2, 2)),
    )
    np.testing.assert_array_equal(model.step(state), [[0.5, 0.0], [0.0, 0.0]])
