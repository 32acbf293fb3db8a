"""Tests for ergodic_dso.navigation.scenes: geometry against brute force, factories, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ergodic_dso.navigation.scenes import (
    OUTER_WALL_THICKNESS,
    SCENES,
    Door,
    Scene,
    bottleneck,
    corridor,
    make_scene,
    open_room,
    pillar_room,
    two_door_room,
)

SPACING = 0.004  # boundary sample spacing (m) of the brute-force reference
TOL = SPACING  # brute force over-estimates the distance by at most SPACING / 2


def _union_boundary(walls: np.ndarray, spacing: float = SPACING) -> np.ndarray:
    """Dense samples of the boundary of a union of boxes, (M, 2).

    A point of a box's boundary is on the union's boundary unless it lies in the open
    interior of another box, or on a face shared with a touching box (tested by nudging
    the point outward: if the nudged point is still in some box, it is interior).
    """
    pts = []
    for (x0, y0), (x1, y1) in walls:
        nx = max(int(math.ceil((x1 - x0) / spacing)), 1) + 1
        ny = max(int(math.ceil((y1 - y0) / spacing)), 1) + 1
        xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
        for edge, normal in (
            (np.stack([xs, np.full(nx, y0)], 1), (0.0, -1.0)),
            (np.stack([xs, np.full(nx, y1)], 1), (0.0, 1.0)),
            (np.stack([np.full(ny, x0), ys], 1), (-1.0, 0.0)),
            (np.stack([np.full(ny, x1), ys], 1), (1.0, 0.0)),
        ):
            out = edge + 1e-7 * np.array(normal)
            inside = (
                ((out[:, None, :] > walls[None, :, 0]) & (out[:, None, :] < walls[None, :, 1]))
                .all(-1)
                .any(-1)
            )
            pts.append(edge[~inside])
    return np.concatenate(pts)


def _brute_distance(points: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    d2 = ((points[:, None, :] - boundary[None, :, :]) ** 2).sum(-1)
    return np.sqrt(d2.min(1))


@pytest.mark.parametrize("name", sorted(SCENES))
def test_signed_distance_matches_brute_force_outside(name: str) -> None:
    scene = make_scene(name)
    walls = scene.walls.numpy()
    boundary = _union_boundary(walls)
    rng = np.random.default_rng(1)
    xmin, xmax, ymin, ymax = scene.bounds
    pad = OUTER_WALL_THICKNESS + 0.5
    pts = rng.uniform([xmin - pad, ymin - pad], [xmax + pad, ymax + pad], size=(400, 2))
    sd = scene.signed_distance(torch.as_tensor(pts)).numpy()
    inside = scene.in_wall(torch.as_tensor(pts)).numpy()
    ref = _brute_distance(pts, boundary)
    assert inside.any() and (~inside).any()
    # outside every box the union's signed distance is exact
    np.testing.assert_allclose(sd[~inside], ref[~inside], atol=TOL)
    # inside: negative, and the max-depth value never exceeds the true depth
    assert np.all(sd[inside] <= 0)
    assert np.all(-sd[inside] <= ref[inside] + TOL)


def test_signed_distance_inside_isolated_box_is_exact() -> None:
    scene = pillar_room(pillar_size=1.0)
    boundary = _union_boundary(scene.walls.numpy())
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.5, 0.5, size=(200, 2))
    sd = scene.signed_distance(torch.as_tensor(pts)).numpy()
    assert np.all(sd < 0)
    np.testing.assert_allclose(-sd, _brute_distance(pts, boundary), atol=TOL)
    # known value: the pillar's centre is 0.5 m deep
    assert float(scene.signed_distance(torch.zeros(2, dtype=torch.float64))) == pytest.approx(-0.5)


def test_signed_distance_batch_shape_dtype_and_gradcheck() -> None:
    scene = bottleneck()
    pts = torch.zeros(3, 5, 2, dtype=torch.float32)
    out = scene.signed_distance(pts)
    assert out.shape == (3, 5) and out.dtype == torch.float32
    # gradcheck in float64 at points away from ties and corners
    x = torch.tensor([[-3.1, 1.3], [2.2, -2.7], [0.03, 2.5], [0.05, 0.4]], dtype=torch.float64)
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(scene.signed_distance, (x,))
    # finite gradients everywhere, also inside walls and on box centres
    y = torch.tensor(
        [[0.0, 2.45], [-6.5, 0.0], [0.0, 0.0]], dtype=torch.float64, requires_grad=True
    )
    scene.signed_distance(y).sum().backward()
    assert torch.isfinite(y.grad).all()


def test_door_is_open_and_wall_is_closed() -> None:
    scene = bottleneck()
    doorway = torch.tensor([[0.0, y] for y in np.linspace(-0.85, 0.85, 9)], dtype=torch.float64)
    assert not scene.in_wall(doorway).any()
    assert (scene.signed_distance(doorway) > 0).all()
    # the door centre is half a door width from either jamb
    assert float(scene.signed_distance(torch.tensor([0.0, 0.0]))) == pytest.approx(0.9)
    wall = torch.tensor([[0.0, 2.0], [0.0, -2.0], [0.09, 3.9], [-0.09, -1.0]])
    assert scene.in_wall(wall).all()
    assert (scene.signed_distance(wall) < 0).all()
    outer = torch.tensor([[-6.5, 0.0], [6.5, 3.0], [0.0, 4.5], [2.0, -4.9]])
    assert scene.in_wall(outer).all()
    assert not scene.in_bounds(outer).any()


def test_bottleneck_matches_design_numbers() -> None:
    scene = bottleneck()
    assert scene.name == "bottleneck"
    assert scene.bounds == (-6.0, 6.0, -4.0, 4.0)
    assert scene.walls.shape == (6, 2, 2) and scene.walls.dtype == torch.float64
    # dividing wall: two boxes at |x| <= 0.1 leaving a 1.8 m gap around y = 0
    inner = scene.walls[4:]
    torch.testing.assert_close(inner[:, 0, 0], torch.full((2,), -0.1, dtype=torch.float64))
    torch.testing.assert_close(inner[:, 1, 0], torch.full((2,), 0.1, dtype=torch.float64))
    gap = sorted([float(inner[0, 1, 1]), float(inner[1, 0, 1])])
    assert gap == pytest.approx([-0.9, 0.9])
    assert len(scene.doors) == 1
    door = scene.doors[0]
    assert door.centre == (0.0, 0.0) and door.normal == (1.0, 0.0) and door.width == 1.8
    torch.testing.assert_close(
        scene.starts, torch.tensor([[-5.0, 0.0], [5.0, 0.0]], dtype=torch.float64)
    )
    torch.testing.assert_close(
        scene.goals, torch.tensor([[5.0, 0.0], [-5.0, 0.0]], dtype=torch.float64)
    )
    assert scene.radii.tolist() == [0.3, 0.3]
    assert scene.speeds.tolist() == [1.0, 1.2]
    assert scene.dt == 0.2 and scene.horizon == 25
    assert scene.speed_limits.tolist() == pytest.approx([1.5, 1.8])
    assert scene.n_agents == 2 and scene.n_humans == 1


def test_crossing_time_straight_path() -> None:
    scene = bottleneck()
    times = np.arange(0.0, 10.0 + 1e-9, 0.3)  # crossing falls between samples
    speed = 1.0
    path = np.stack([-5.0 + speed * times, np.zeros_like(times)], 1)
    assert scene.crossing_time(times, path) == pytest.approx(5.0)
    # the other direction, at 1.25 m/s from x = 5: crossing at t = 4
    back = np.stack([5.0 - 1.25 * times, 0.2 * np.ones_like(times)], 1)
    assert scene.crossing_time(times, back) == pytest.approx(4.0)
    # torch input works too
    assert scene.crossing_time(torch.as_tensor(times), torch.as_tensor(path)) == pytest.approx(5.0)
    # never crossing
    assert scene.crossing_time(times, path * 0.1 - 2.0) is None


def test_crossing_time_touch_is_not_a_crossing_and_within_width() -> None:
    scene = bottleneck()
    times = np.arange(5.0)
    touch = np.array([[-1.0, 0.0], [0.0, 0.0], [-1.0, 0.0], [-0.5, 0.0], [0.5, 0.0]])
    assert scene.crossing_time(times, touch) == pytest.approx(3.5)
    # crossing the wall's line outside the opening counts only without within_width
    through_wall = np.array([[-1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])
    assert scene.crossing_time(times, through_wall) == pytest.approx(0.5)
    assert scene.crossing_time(times, through_wall, within_width=True) is None
    # two doors: the same line, different openings
    two = two_door_room()
    lower = np.array([[-1.0, -1.5], [1.0, -1.5], [1.0, -1.5], [1.0, -1.5], [1.0, -1.5]])
    assert two.crossing_time(times, lower, door_index=0, within_width=True) == pytest.approx(0.5)
    assert two.crossing_time(times, lower, door_index=1, within_width=True) is None


def test_crossing_time_bad_arguments() -> None:
    scene = bottleneck()
    with pytest.raises(ValueError, match="path"):
        scene.crossing_time(np.arange(3.0), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="door_index"):
        scene.crossing_time(np.arange(3.0), np.zeros((3, 2)), door_index=3)
    with pytest.raises(ValueError, match="no doors"):
        open_room().crossing_time(np.arange(3.0), np.zeros((3, 2)))


def test_with_and_to() -> None:
    scene = bottleneck()
    slow = scene.with_(dt=0.1, horizon=50)
    assert slow.dt == 0.1 and slow.horizon == 50 and scene.dt == 0.2
    with pytest.raises(ValueError, match="dt"):
        scene.with_(dt=-1.0)
    f32 = scene.to(dtype=torch.float32)
    assert f32.walls.dtype == f32.starts.dtype == f32.radii.dtype == torch.float32
    assert scene.walls.dtype == torch.float64


def test_scene_validates_shapes() -> None:
    scene = bottleneck()
    with pytest.raises(ValueError, match="walls"):
        scene.with_(walls=torch.zeros(3, 2))
    with pytest.raises(ValueError, match="goals"):
        scene.with_(goals=torch.zeros(3, 2))
    with pytest.raises(ValueError, match="radii"):
        scene.with_(radii=torch.ones(3))
    with pytest.raises(ValueError, match="points"):
        scene.signed_distance(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="normal"):
        Door((0.0, 0.0), (0.0, 0.0), 1.0)
    assert Door((0.0, 0.0), (3.0, 4.0), 1.0).normal == pytest.approx((0.6, 0.8))


def test_factories() -> None:
    two = two_door_room()
    assert two.walls.shape == (7, 2, 2)
    assert [d.centre for d in two.doors] == [(0.0, -1.5), (0.0, 1.5)]
    # the straight line from start to goal hits the wall between the doors
    assert bool(two.in_wall(torch.tensor([0.0, 0.0])))
    assert not two.in_wall(torch.tensor([[0.0, -1.5], [0.0, 1.5]])).any()

    pil = pillar_room(pillar_size=1.0)
    assert pil.walls.shape == (5, 2, 2) and bool(pil.in_wall(torch.tensor([0.0, 0.0])))
    assert [d.width for d in pil.doors] == pytest.approx([3.5, 3.5])

    cor = corridor(length=12.0, width=2.4, human_offset=0.2)
    assert cor.bounds == (-6.0, 6.0, -1.2, 1.2)
    assert cor.starts.tolist() == [[-5.0, 0.0], [5.0, 0.2]]

    room = open_room(n_humans=5, seed=3)
    again = open_room(n_humans=5, seed=3)
    other = open_room(n_humans=5, seed=4)
    assert room.n_humans == 5 and room.walls.shape == (4, 2, 2) and room.doors == []
    torch.testing.assert_close(room.starts, again.starts)
    assert not torch.allclose(room.starts, other.starts)
    d = torch.cdist(room.starts, room.starts) + 10 * torch.eye(6, dtype=torch.float64)
    assert float(d.min()) >= 0.6 + 0.2 - 1e-12
    assert open_room(density=0.1).n_humans == round(0.1 * 96)
    # several humans in the bottleneck, radii/speeds broadcast
    crowd = bottleneck(human_start=[[5.0, 1.0], [5.0, -1.0]], human_goal=[[-5, 1], [-5, -1]])
    assert crowd.n_humans == 2 and crowd.speeds.tolist() == [1.0, 1.2, 1.2]


@pytest.mark.parametrize(
    ("factory", "kwargs", "arg"),
    [
        (bottleneck, {"door_width": 0.0}, "door_width"),
        (bottleneck, {"door_width": 8.0}, "door_width"),
        (bottleneck, {"wall_thickness": -0.1}, "wall_thickness"),
        (bottleneck, {"robot_start": (0.0, 2.0)}, "robot_start"),
        (bottleneck, {"human_goal": (-5.9, 0.0)}, "human_goal"),
        (bottleneck, {"radii": (0.3, 0.3, 0.3)}, "radii"),
        (bottleneck, {"room": (12.0, -8.0)}, "room"),
        (two_door_room, {"door_separation": 1.0}, "door_separation"),
        (two_door_room, {"door_separation": 7.5}, "door_separation"),
        (pillar_room, {"pillar_size": 0.0}, "pillar_size"),
        (pillar_room, {"pillar_size": 9.0}, "pillar_size"),
        (corridor, {"width": 0.5}, "robot_start"),
        (open_room, {"n_humans": 2, "density": 0.1}, "density"),
        (open_room, {"n_humans": -1}, "n_humans"),
        (open_room, {"n_humans": 500}, "n_humans"),
    ],
)
def test_factory_validation(factory, kwargs, arg) -> None:
    with pytest.raises(ValueError, match=arg):
        factory(**kwargs)


def test_make_scene_unknown_name_lists_valid_names() -> None:
    with pytest.raises(ValueError, match="bottleneck.*corridor"):
        make_scene("nope")
    assert isinstance(make_scene("corridor", length=8.0), Scene)
