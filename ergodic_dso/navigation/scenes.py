"""Scenes: rooms made of axis-aligned wall boxes, agents' starts and goals, and doors.

A :class:`Scene` is plain data plus geometry queries. Walls are a union of axis-aligned
rectangles ("boxes"); the room's outer boundary is made of boxes too (1 m thick, outside
the free room), so that "inside a wall" is a box test and the signed distance to the walls
is the signed distance to a union of boxes. Agent 0 is the robot, agents ``1..`` are people.

A :class:`Door` is a *gate*: a segment with a crossing direction. Real doors (gaps in a
dividing wall) are gates, and so are the virtual gates some scenes define (the middle of a
corridor, the passages beside a pillar), so that "when did this agent pass" is defined in
every scene that has a natural place to pass.

Factories build the scenes of the experiments; every number is a keyword default:

========================  ==============================================================
``bottleneck``            the paper's case study: a 12 m x 8 m room, a wall at ``x = 0``
                          with one 1.8 m door (docs/design.md)
``open_room``             no inner walls, random people (seeded), optionally by density
``corridor``              a long narrow room, robot and person approach head on
``two_door_room``         a dividing wall with two doors (a bimodal "door A or door B")
``pillar_room``           a square pillar in the middle of the room ("left or right")
========================  ==============================================================

Example
-------
>>> scene = make_scene("bottleneck", door_width=1.5)
>>> scene.walls.shape            # (R, 2, 2): 4 outer boxes + 2 halves of the dividing wall
torch.Size([6, 2, 2])
>>> float(scene.signed_distance(torch.tensor([0.0, 0.0])))  # door centre to the door jamb
0.75
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

__all__ = [
    "Door",
    "Scene",
    "SCENES",
    "make_scene",
    "bottleneck",
    "open_room",
    "corridor",
    "two_door_room",
    "pillar_room",
    "OUTER_WALL_THICKNESS",
]

#: Thickness in metres of the boxes that make the room's outer boundary.
OUTER_WALL_THICKNESS = 1.0


# ----------------------------------------------------------------------------- helpers
def _to_numpy(x: Any, name: str) -> np.ndarray:
    """Return ``x`` (array-like or tensor) as a float64 numpy array."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric array-like, got {type(x).__name__}") from exc


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value}")
    return value


def _pair(name: str, value: Sequence[float]) -> tuple[float, float]:
    arr = _to_numpy(value, name)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite pair (2,), got shape {arr.shape}")
    return float(arr[0]), float(arr[1])


def _points(name: str, value: Any) -> np.ndarray:
    """A point ``(2,)`` or a stack of points ``(H, 2)`` as an ``(H, 2)`` array."""
    arr = _to_numpy(value, name)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] == 0:
        raise ValueError(f"{name} must have shape (2,) or (H, 2), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def _box(xmin: float, ymin: float, xmax: float, ymax: float) -> list[list[float]]:
    return [[xmin, ymin], [xmax, ymax]]


def _outer_boxes(bounds: tuple[float, float, float, float]) -> list[list[list[float]]]:
    """Four boxes, ``OUTER_WALL_THICKNESS`` thick, enclosing the free room ``bounds``.

    The left and right boxes include the corners; the top and bottom boxes span the room's
    width only, so the four boxes touch but do not overlap.
    """
    xmin, xmax, ymin, ymax = bounds
    t = OUTER_WALL_THICKNESS
    return [
        _box(xmin - t, ymin - t, xmin, ymax + t),  # left
        _box(xmax, ymin - t, xmax + t, ymax + t),  # right
        _box(xmin, ymin - t, xmax, ymin),  # bottom
        _box(xmin, ymax, xmax, ymax + t),  # top
    ]


def _room_bounds(room: Sequence[float]) -> tuple[float, float, float, float]:
    width, height = _pair("room", room)
    _positive("room[0] (width)", width)
    _positive("room[1] (height)", height)
    return (-width / 2, width / 2, -height / 2, height / 2)


def _agent_params(
    radii: Sequence[float] | float, speeds: Sequence[float] | float, n_humans: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent radii and preferred speeds, ``(1 + n_humans,)`` each.

    A scalar applies to everyone; a pair ``(robot, human)`` is broadcast to all humans;
    otherwise one value per agent is expected.
    """
    out = []
    for name, value in (("radii", radii), ("speeds", speeds)):
        arr = np.atleast_1d(_to_numpy(value, name))
        if arr.ndim != 1:
            raise ValueError(f"{name} must be a scalar or a 1-D sequence, got {arr.shape}")
        if arr.shape[0] == 1:
            arr = np.repeat(arr, 1 + n_humans)
        elif arr.shape[0] == 2 and n_humans != 1:
            arr = np.concatenate([arr[:1], np.repeat(arr[1:], n_humans)])
        if arr.shape[0] != 1 + n_humans:
            raise ValueError(
                f"{name} must have 1, 2 or 1 + n_humans = {1 + n_humans} entries, "
                f"got {arr.shape[0]}"
            )
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ValueError(f"{name} must be positive and finite, got {arr.tolist()}")
        out.append(arr)
    return out[0], out[1]


# ----------------------------------------------------------------------------- Door
@dataclass(frozen=True)
class Door:
    """A gate: a segment of width ``width`` centred at ``centre``, crossed along ``normal``.

    Parameters
    ----------
    centre : tuple of float, (2,)
        The door's centre ``c`` in metres.
    normal : tuple of float, (2,)
        The crossing direction ``n``; normalised to unit length on construction.
    width : float
        The door's clear width in metres, measured along the tangent ``(-n_y, n_x)``.
    name : str
        An optional label (``"lower"``, ``"upper"``, ``"midline"`` ...).

    Notes
    -----
    The door's *line* is ``{x : (x - c) . n = 0}``; its *opening* is the part of that line
    with ``|(x - c) . t| <= width / 2``.
    """

    centre: tuple[float, float]
    normal: tuple[float, float]
    width: float
    name: str = ""

    def __post_init__(self) -> None:
        centre = _pair("centre", self.centre)
        normal = _pair("normal", self.normal)
        norm = math.hypot(*normal)
        if norm < 1e-12:
            raise ValueError("normal must be a non-zero vector")
        object.__setattr__(self, "centre", centre)
        object.__setattr__(self, "normal", (normal[0] / norm, normal[1] / norm))
        object.__setattr__(self, "width", _positive("width", self.width))

    @property
    def tangent(self) -> tuple[float, float]:
        """Unit tangent ``t = (-n_y, n_x)`` along the opening, (2,)."""
        return (-self.normal[1], self.normal[0])

    def endpoints(self) -> np.ndarray:
        """The opening's end points ``c -/+ (width / 2) t``, shape ``(2, 2)``."""
        c, t = np.array(self.centre), np.array(self.tangent)
        return np.stack([c - 0.5 * self.width * t, c + 0.5 * self.width * t])


# ----------------------------------------------------------------------------- Scene
@dataclass(eq=False)
class Scene:
    """A room: wall boxes, free-room bounds, agents, doors and timing.

    Parameters
    ----------
    name : str
        The scene's name (the factory's, by default).
    walls : Tensor, (R, 2, 2)
        Axis-aligned wall boxes: ``walls[r, 0] = (xmin, ymin)``, ``walls[r, 1] = (xmax,
        ymax)``. The room's outer boundary is included as boxes. ``R = 0`` is allowed.
    bounds : tuple of float
        ``(xmin, xmax, ymin, ymax)`` of the free room.
    starts, goals : Tensor, (A, 2)
        Start and goal positions; agent 0 is the robot, agents ``1..A-1`` are people.
    radii : Tensor, (A,)
        Body radii in metres.
    speeds : Tensor, (A,)
        Preferred speeds in m/s.
    dt : float
        Time step in seconds.
    horizon : int
        Planning horizon ``T`` in steps.
    doors : list of Door
        Gates whose crossing times are measured (may be empty).
    max_speed_factor : float
        Speed limit as a multiple of the preferred speed (see :attr:`speed_limits`).

    Notes
    -----
    Tensors are converted on construction: all share the dtype and device of ``walls``
    (float64 on the CPU when ``walls`` is not a floating tensor). Scenes compare by
    identity (``eq=False``: tensors have no single truth value).
    """

    name: str
    walls: torch.Tensor
    bounds: tuple[float, float, float, float]
    starts: torch.Tensor
    goals: torch.Tensor
    radii: torch.Tensor
    speeds: torch.Tensor
    dt: float
    horizon: int
    doors: list[Door] = field(default_factory=list)
    max_speed_factor: float = 1.5

    def __post_init__(self) -> None:
        if isinstance(self.walls, torch.Tensor) and self.walls.is_floating_point():
            dtype, device = self.walls.dtype, self.walls.device
        else:
            dtype, device = torch.float64, torch.device("cpu")

        def conv(x: Any) -> torch.Tensor:
            return torch.as_tensor(
                x.detach() if isinstance(x, torch.Tensor) else np.asarray(x, dtype=np.float64),
                dtype=dtype,
                device=device,
            )

        walls = conv(self.walls)
        if walls.numel() == 0:
            walls = walls.reshape(0, 2, 2)
        if walls.ndim != 3 or walls.shape[1:] != (2, 2):
            raise ValueError(f"walls must have shape (R, 2, 2), got {tuple(walls.shape)}")
        if bool((walls[:, 0] >= walls[:, 1]).any()):
            raise ValueError("walls must satisfy walls[r, 0] < walls[r, 1] (min < max corner)")
        self.walls = walls

        if len(self.bounds) != 4:
            raise ValueError("bounds must be (xmin, xmax, ymin, ymax)")
        xmin, xmax, ymin, ymax = (float(b) for b in self.bounds)
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"bounds must have xmin < xmax and ymin < ymax, got {self.bounds}")
        self.bounds = (xmin, xmax, ymin, ymax)

        self.starts, self.goals = conv(self.starts), conv(self.goals)
        if self.starts.ndim != 2 or self.starts.shape[1] != 2 or self.starts.shape[0] < 1:
            raise ValueError(f"starts must have shape (A, 2), got {tuple(self.starts.shape)}")
        n_agents = self.starts.shape[0]
        if tuple(self.goals.shape) != (n_agents, 2):
            raise ValueError(
                f"goals must have shape ({n_agents}, 2) like starts, got {tuple(self.goals.shape)}"
            )
        self.radii, self.speeds = conv(self.radii), conv(self.speeds)
        for label, value in (("radii", self.radii), ("speeds", self.speeds)):
            if tuple(value.shape) != (n_agents,):
                raise ValueError(f"{label} must have shape ({n_agents},), got {tuple(value.shape)}")
            if bool((value <= 0).any()):
                raise ValueError(f"{label} must be positive")
        self.dt = _positive("dt", self.dt)
        if int(self.horizon) != self.horizon or self.horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon}")
        self.horizon = int(self.horizon)
        self.doors = list(self.doors)
        for door in self.doors:
            if not isinstance(door, Door):
                raise ValueError(f"doors must hold Door objects, got {type(door).__name__}")
        self.max_speed_factor = _positive("max_speed_factor", self.max_speed_factor)

    # ------------------------------------------------------------------ convenience
    @property
    def n_agents(self) -> int:
        """Number of agents ``A`` (robot included)."""
        return int(self.starts.shape[0])

    @property
    def n_humans(self) -> int:
        """Number of people ``A - 1``."""
        return self.n_agents - 1

    @property
    def speed_limits(self) -> torch.Tensor:
        """Per-agent speed limits ``max_speed_factor * speeds``, (A,)."""
        return self.max_speed_factor * self.speeds

    def with_(self, **changes: Any) -> Scene:
        """A copy with some fields replaced (:func:`dataclasses.replace`; re-validated)."""
        return dataclasses.replace(self, **changes)

    def to(self, dtype: torch.dtype | None = None, device: Any = None) -> Scene:
        """A copy whose tensors have the given dtype and/or device, (shapes unchanged)."""
        names = ("walls", "starts", "goals", "radii", "speeds")
        return dataclasses.replace(
            self, **{n: getattr(self, n).to(dtype=dtype, device=device) for n in names}
        )

    # ------------------------------------------------------------------ geometry
    def signed_distance(self, points: torch.Tensor) -> torch.Tensor:
        r"""Signed Euclidean distance from ``points`` to the union of wall boxes.

        For a box with centre ``c`` and half-sizes ``h`` let ``q = |p - c| - h``
        (component-wise); the box's exact signed distance is

        .. math::

            d_r(p) = \lVert \max(q, 0) \rVert_2 + \min(\max(q_x, q_y), 0),

        and the scene's is :math:`d(p) = \min_r d_r(p)`.

        Parameters
        ----------
        points : Tensor, (..., 2)
            Query points (any floating dtype; the walls are cast to it).

        Returns
        -------
        Tensor, (...)
            Positive outside every wall (the exact distance to the nearest wall), zero on
            a wall's boundary, negative inside a wall. ``+inf`` when the scene has no walls.

        Notes
        -----
        Outside all boxes the minimum of the per-box exact distances *is* the exact
        distance to the union. Inside, the value is ``-max_r depth_r(p)``, the depth into
        the deepest box containing ``p`` (the *max-depth convention*). It equals the exact
        distance to the union's boundary when ``p`` lies in a single box that touches no
        other, and is otherwise a lower bound on its magnitude (a face shared by two
        touching boxes is not part of the union's boundary, but is counted as one).

        Differentiable in ``points``; the gradient is finite everywhere (at the measure-
        zero set of ties and box centres a subgradient is returned).
        """
        if not isinstance(points, torch.Tensor):
            points = torch.as_tensor(np.asarray(points, dtype=np.float64))
        if points.ndim < 1 or points.shape[-1] != 2:
            raise ValueError(f"points must have shape (..., 2), got {tuple(points.shape)}")
        if not points.is_floating_point():
            points = points.to(self.walls.dtype)
        if self.walls.shape[0] == 0:
            return torch.full(points.shape[:-1], math.inf, dtype=points.dtype, device=points.device)
        walls = self.walls.to(dtype=points.dtype, device=points.device)
        centre = 0.5 * (walls[:, 0] + walls[:, 1])  # (R, 2)
        half = 0.5 * (walls[:, 1] - walls[:, 0])  # (R, 2)
        q = (points[..., None, :] - centre).abs() - half  # (..., R, 2)
        pos = q.clamp(min=0.0)
        sq = (pos * pos).sum(-1)  # (..., R)
        # safe norm: sqrt has an infinite derivative at 0, so only take it where sq > 0
        has = sq > 0
        outside = torch.where(
            has, torch.sqrt(torch.where(has, sq, torch.ones_like(sq))), torch.zeros_like(sq)
        )
        inside = q.amax(-1).clamp(max=0.0)
        return (outside + inside).amin(-1)

    def in_wall(self, points: torch.Tensor) -> torch.Tensor:
        """Whether each point lies in (or on the boundary of) some wall box.

        Parameters
        ----------
        points : Tensor, (..., 2)

        Returns
        -------
        Tensor of bool, (...)
            ``any_r (walls[r, 0] <= p <= walls[r, 1])``. Points beyond the 1 m outer shell
            are *not* in a wall; use :meth:`in_bounds` to test for the free room.
        """
        if not isinstance(points, torch.Tensor):
            points = torch.as_tensor(np.asarray(points, dtype=np.float64))
        if points.ndim < 1 or points.shape[-1] != 2:
            raise ValueError(f"points must have shape (..., 2), got {tuple(points.shape)}")
        if self.walls.shape[0] == 0:
            return torch.zeros(points.shape[:-1], dtype=torch.bool, device=points.device)
        walls = self.walls.to(device=points.device)
        p = points[..., None, :].to(walls.dtype)
        inside = (p >= walls[:, 0]) & (p <= walls[:, 1])  # (..., R, 2)
        return inside.all(-1).any(-1)

    def in_bounds(self, points: torch.Tensor) -> torch.Tensor:
        """Whether each point lies in the closed free-room rectangle ``bounds``, (...) bool."""
        if not isinstance(points, torch.Tensor):
            points = torch.as_tensor(np.asarray(points, dtype=np.float64))
        if points.ndim < 1 or points.shape[-1] != 2:
            raise ValueError(f"points must have shape (..., 2), got {tuple(points.shape)}")
        xmin, xmax, ymin, ymax = self.bounds
        x, y = points[..., 0], points[..., 1]
        return (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)

    def crossing_time(
        self,
        times: Any,
        path: Any,
        door_index: int = 0,
        within_width: bool = False,
    ) -> float | None:
        r"""First time a path crosses a door's line.

        With ``s_k = (x_k - c) . n`` the signed distance of sample ``k`` to the door's line,
        a crossing happens between samples ``k`` and ``k + 1`` when the path leaves the side
        it was last strictly on: ``sigma s_k > 0`` and ``sigma s_{k+1} <= 0``, where
        ``sigma`` is that side's sign, and reaches the other side (``sigma s_j < 0``) before
        coming back. Its time is interpolated linearly,

        .. math::

            t^* = t_k + (t_{k+1} - t_k) \frac{s_k}{s_k - s_{k+1}}.

        Touching the line and turning back is not a crossing; either direction counts.

        Parameters
        ----------
        times : array-like or Tensor, (K,)
            Increasing sample times in seconds.
        path : array-like or Tensor, (K, 2)
            Positions at those times.
        door_index : int
            Which door of :attr:`doors`.
        within_width : bool
            If true, only crossings whose interpolated point lies in the opening
            (``|(x^* - c) . t| <= width / 2``) count; by default any crossing of the
            door's (infinite) line counts, which is what a wall with doors allows.

        Returns
        -------
        float or None
            The crossing time in seconds, or ``None`` if the path never crosses.
        """
        if not self.doors:
            raise ValueError(f"scene {self.name!r} has no doors")
        if not -len(self.doors) <= door_index < len(self.doors):
            raise ValueError(f"door_index {door_index} out of range for {len(self.doors)} door(s)")
        t = _to_numpy(times, "times")
        x = _to_numpy(path, "path")
        if t.ndim != 1:
            raise ValueError(f"times must have shape (K,), got {t.shape}")
        if x.shape != (t.shape[0], 2):
            raise ValueError(f"path must have shape ({t.shape[0]}, 2) like times, got {x.shape}")
        door = self.doors[door_index]
        c, n, tan = np.array(door.centre), np.array(door.normal), np.array(door.tangent)
        s = (x - c) @ n  # (K,)
        side = 0.0  # sign of the last side the path was strictly on
        last = -1  # index of the last sample strictly on that side
        k = 0
        while k < len(s):
            if side == 0.0:
                if s[k] != 0.0:
                    side, last = math.copysign(1.0, s[k]), k
            elif side * s[k] > 0:
                last = k
            elif side * s[k] < 0:
                # crossed between `last` and `last + 1`
                s0, s1 = s[last], s[last + 1]
                frac = s0 / (s0 - s1)
                t_star = t[last] + (t[last + 1] - t[last]) * frac
                x_star = x[last] + (x[last + 1] - x[last]) * frac
                if not within_width or abs((x_star - c) @ tan) <= 0.5 * door.width + 1e-12:
                    return float(t_star)
                side, last = -side, k
            k += 1
        return None


# ----------------------------------------------------------------------------- factories
def _two_agent_scene(
    name: str,
    walls: list[list[list[float]]],
    bounds: tuple[float, float, float, float],
    doors: list[Door],
    robot_start: Sequence[float],
    robot_goal: Sequence[float],
    human_start: Any,
    human_goal: Any,
    radii: Sequence[float] | float,
    speeds: Sequence[float] | float,
    dt: float,
    horizon: int,
    max_speed_factor: float,
) -> Scene:
    """Assemble a scene with one robot and one or more people, and check the endpoints."""
    rs = _points("robot_start", robot_start)
    rg = _points("robot_goal", robot_goal)
    if rs.shape[0] != 1 or rg.shape[0] != 1:
        raise ValueError("robot_start and robot_goal must be single points (2,)")
    hs = _points("human_start", human_start)
    hg = _points("human_goal", human_goal)
    if hs.shape != hg.shape:
        raise ValueError(
            f"human_start and human_goal must have the same shape, got {hs.shape} and {hg.shape}"
        )
    r, v = _agent_params(radii, speeds, hs.shape[0])
    scene = Scene(
        name=name,
        walls=torch.tensor(walls, dtype=torch.float64).reshape(-1, 2, 2),
        bounds=bounds,
        starts=np.concatenate([rs, hs]),
        goals=np.concatenate([rg, hg]),
        radii=r,
        speeds=v,
        dt=dt,
        horizon=horizon,
        doors=doors,
        max_speed_factor=max_speed_factor,
    )
    _check_free(scene, ["robot_start"] + ["human_start"] * hs.shape[0], scene.starts)
    _check_free(scene, ["robot_goal"] + ["human_goal"] * hs.shape[0], scene.goals)
    return scene


def _check_free(scene: Scene, names: list[str], points: torch.Tensor) -> None:
    """Raise if an agent's point is outside the room or closer to a wall than its radius."""
    sd = scene.signed_distance(points)
    inb = scene.in_bounds(points)
    for i, label in enumerate(names):
        if not bool(inb[i]) or float(sd[i]) < float(scene.radii[i]):
            raise ValueError(
                f"{label} {points[i].tolist()} must lie in the room at least the agent's "
                f"radius {float(scene.radii[i])} m from every wall (distance {float(sd[i]):.3g})"
            )


def _dividing_wall(
    bounds: tuple[float, float, float, float],
    thickness: float,
    gaps: list[tuple[float, float]],
) -> list[list[list[float]]]:
    """Boxes of a wall at ``x = 0`` spanning the room's height, minus the ``(ylo, yhi)`` gaps."""
    _, _, ymin, ymax = bounds
    boxes, y = [], ymin
    for lo, hi in sorted(gaps):
        if lo > y:
            boxes.append(_box(-thickness / 2, y, thickness / 2, lo))
        y = hi
    if y < ymax:
        boxes.append(_box(-thickness / 2, y, thickness / 2, ymax))
    return boxes


def bottleneck(
    door_width: float = 1.8,
    wall_thickness: float = 0.2,
    room: Sequence[float] = (12.0, 8.0),
    robot_start: Sequence[float] = (-5.0, 0.0),
    robot_goal: Sequence[float] = (5.0, 0.0),
    human_start: Any = (5.0, 0.0),
    human_goal: Any = (-5.0, 0.0),
    radii: Sequence[float] | float = (0.3, 0.3),
    speeds: Sequence[float] | float = (1.0, 1.2),
    dt: float = 0.2,
    horizon: int = 25,
    max_speed_factor: float = 1.5,
) -> Scene:
    """The paper's bottleneck case study (docs/design.md).

    A ``room[0]`` by ``room[1]`` room centred at the origin, split by a wall at ``x = 0`` of
    thickness ``wall_thickness`` with one door centred at ``y = 0``. Walls: 4 outer boxes
    and the 2 halves of the dividing wall, ``(6, 2, 2)``. ``doors[0]`` is the door, crossed
    along ``+x``.

    Parameters
    ----------
    door_width : float
        Clear width of the door; ``0 < door_width < room[1]``.
    wall_thickness : float
        Thickness of the dividing wall; ``0 < wall_thickness < room[0]``.
    room : (width, height)
        The free room's size in metres.
    robot_start, robot_goal : (2,)
        The robot's start and goal.
    human_start, human_goal : (2,) or (H, 2)
        The person's (or people's) start and goal.
    radii, speeds : sequence of float
        ``(robot, human)`` (broadcast to all people) or one per agent.
    dt, horizon, max_speed_factor
        See :class:`Scene`.
    """
    bounds = _room_bounds(room)
    width, height = bounds[1] - bounds[0], bounds[3] - bounds[2]
    door_width = _positive("door_width", door_width)
    wall_thickness = _positive("wall_thickness", wall_thickness)
    if door_width >= height:
        raise ValueError(f"door_width ({door_width}) must be less than the room height ({height})")
    if wall_thickness >= width:
        raise ValueError(
            f"wall_thickness ({wall_thickness}) must be less than the room width ({width})"
        )
    walls = _outer_boxes(bounds) + _dividing_wall(
        bounds, wall_thickness, [(-door_width / 2, door_width / 2)]
    )
    doors = [Door((0.0, 0.0), (1.0, 0.0), door_width, name="door")]
    return _two_agent_scene(
        "bottleneck",
        walls,
        bounds,
        doors,
        robot_start,
        robot_goal,
        human_start,
        human_goal,
        radii,
        speeds,
        dt,
        horizon,
        max_speed_factor,
    )


def two_door_room(
    door_width: float = 1.2,
    door_separation: float = 3.0,
    wall_thickness: float = 0.2,
    room: Sequence[float] = (12.0, 8.0),
    robot_start: Sequence[float] = (-5.0, 0.0),
    robot_goal: Sequence[float] = (5.0, 0.0),
    human_start: Any = (5.0, 0.0),
    human_goal: Any = (-5.0, 0.0),
    radii: Sequence[float] | float = (0.3, 0.3),
    speeds: Sequence[float] | float = (1.0, 1.2),
    dt: float = 0.2,
    horizon: int = 25,
    max_speed_factor: float = 1.5,
) -> Scene:
    """A dividing wall at ``x = 0`` with two doors at ``y = -/+ door_separation / 2``.

    The straight line from start to goal hits the wall between the doors, so an agent's
    open-space preference is bimodal ("door A or door B"). Walls: 4 outer boxes and 3
    pieces of the dividing wall, ``(7, 2, 2)``. ``doors[0]`` (``"lower"``) is at
    ``y = -door_separation / 2``, ``doors[1]`` (``"upper"``) at ``+door_separation / 2``.

    Parameters
    ----------
    door_width : float
        Clear width of each door, positive.
    door_separation : float
        Distance between the doors' centres; ``door_width < door_separation`` (a piece of
        wall between them) and ``door_separation / 2 + door_width / 2 < room[1] / 2``.
    wall_thickness, room, robot_start, robot_goal, human_start, human_goal, radii, speeds,
    dt, horizon, max_speed_factor
        As in :func:`bottleneck`.
    """
    bounds = _room_bounds(room)
    width, height = bounds[1] - bounds[0], bounds[3] - bounds[2]
    door_width = _positive("door_width", door_width)
    door_separation = _positive("door_separation", door_separation)
    wall_thickness = _positive("wall_thickness", wall_thickness)
    if door_separation <= door_width:
        raise ValueError(
            f"door_separation ({door_separation}) must exceed door_width ({door_width}) so "
            "that a piece of wall separates the doors"
        )
    if door_separation / 2 + door_width / 2 >= height / 2:
        raise ValueError(
            f"door_separation / 2 + door_width / 2 ({door_separation / 2 + door_width / 2}) "
            f"must be less than half the room height ({height / 2})"
        )
    if wall_thickness >= width:
        raise ValueError(
            f"wall_thickness ({wall_thickness}) must be less than the room width ({width})"
        )
    ys = (-door_separation / 2, door_separation / 2)
    walls = _outer_boxes(bounds) + _dividing_wall(
        bounds, wall_thickness, [(y - door_width / 2, y + door_width / 2) for y in ys]
    )
    doors = [
        Door((0.0, y), (1.0, 0.0), door_width, name=nm)
        for y, nm in zip(ys, ("lower", "upper"), strict=True)
    ]
    return _two_agent_scene(
        "two_door_room",
        walls,
        bounds,
        doors,
        robot_start,
        robot_goal,
        human_start,
        human_goal,
        radii,
        speeds,
        dt,
        horizon,
        max_speed_factor,
    )


def pillar_room(
    pillar_size: float = 1.0,
    pillar_centre: Sequence[float] = (0.0, 0.0),
    room: Sequence[float] = (12.0, 8.0),
    robot_start: Sequence[float] = (-5.0, 0.0),
    robot_goal: Sequence[float] = (5.0, 0.0),
    human_start: Any = (5.0, 0.0),
    human_goal: Any = (-5.0, 0.0),
    radii: Sequence[float] | float = (0.3, 0.3),
    speeds: Sequence[float] | float = (1.0, 1.2),
    dt: float = 0.2,
    horizon: int = 25,
    max_speed_factor: float = 1.5,
) -> Scene:
    """An open room with a square pillar: the person may pass it on the left or the right.

    Walls: 4 outer boxes and the pillar, ``(5, 2, 2)``. The two passages beside the pillar
    are virtual doors on the line ``x = pillar_centre[0]``: ``doors[0]`` (``"lower"``) spans
    from the room's bottom to the pillar, ``doors[1]`` (``"upper"``) from the pillar to the
    top.

    Parameters
    ----------
    pillar_size : float
        Side length of the pillar; the pillar must lie strictly inside the room.
    pillar_centre : (2,)
        Centre of the pillar.
    room, robot_start, robot_goal, human_start, human_goal, radii, speeds, dt, horizon,
    max_speed_factor
        As in :func:`bottleneck`.
    """
    bounds = _room_bounds(room)
    xmin, xmax, ymin, ymax = bounds
    s = _positive("pillar_size", pillar_size)
    cx, cy = _pair("pillar_centre", pillar_centre)
    if not (xmin < cx - s / 2 and cx + s / 2 < xmax and ymin < cy - s / 2 and cy + s / 2 < ymax):
        raise ValueError(
            f"pillar_size ({s}) and pillar_centre ({(cx, cy)}) put the pillar outside the "
            "room or against its wall; it must lie strictly inside"
        )
    walls = _outer_boxes(bounds) + [_box(cx - s / 2, cy - s / 2, cx + s / 2, cy + s / 2)]
    lo, hi = cy - s / 2, cy + s / 2
    doors = [
        Door((cx, 0.5 * (ymin + lo)), (1.0, 0.0), lo - ymin, name="lower"),
        Door((cx, 0.5 * (hi + ymax)), (1.0, 0.0), ymax - hi, name="upper"),
    ]
    return _two_agent_scene(
        "pillar_room",
        walls,
        bounds,
        doors,
        robot_start,
        robot_goal,
        human_start,
        human_goal,
        radii,
        speeds,
        dt,
        horizon,
        max_speed_factor,
    )


def corridor(
    length: float = 12.0,
    width: float = 2.4,
    robot_start: Sequence[float] | None = None,
    robot_goal: Sequence[float] | None = None,
    human_start: Any = None,
    human_goal: Any = None,
    human_offset: float = 0.0,
    radii: Sequence[float] | float = (0.3, 0.3),
    speeds: Sequence[float] | float = (1.0, 1.2),
    dt: float = 0.2,
    horizon: int = 25,
    max_speed_factor: float = 1.5,
) -> Scene:
    """A corridor along ``x``; the robot and the person approach each other head on.

    The free room is ``[-length/2, length/2] x [-width/2, width/2]``; walls are the 4 outer
    boxes. By default the robot goes from ``(-length/2 + 1, 0)`` to ``(length/2 - 1, 0)``
    and the person the other way, shifted sideways by ``human_offset`` (0 gives the exactly
    symmetric head-on encounter). ``doors[0]`` (``"midline"``) is a virtual gate across
    the corridor at ``x = 0``, so the door time gap measures when the two pass the middle.

    Parameters
    ----------
    length, width : float
        The corridor's size; ``length > 2`` (room for the default starts).
    robot_start, robot_goal, human_start, human_goal : (2,) or None
        Endpoints; ``None`` picks the defaults above.
    human_offset : float
        Lateral offset of the person's default start and goal.
    radii, speeds, dt, horizon, max_speed_factor
        As in :func:`bottleneck`.
    """
    length = _positive("length", length)
    width = _positive("width", width)
    half = length / 2
    if robot_start is None or robot_goal is None or human_start is None or human_goal is None:
        if length <= 2.0:
            raise ValueError(f"length ({length}) must exceed 2 m for the default starts")
    robot_start = (-half + 1.0, 0.0) if robot_start is None else robot_start
    robot_goal = (half - 1.0, 0.0) if robot_goal is None else robot_goal
    human_start = (half - 1.0, float(human_offset)) if human_start is None else human_start
    human_goal = (-half + 1.0, float(human_offset)) if human_goal is None else human_goal
    bounds = (-half, half, -width / 2, width / 2)
    doors = [Door((0.0, 0.0), (1.0, 0.0), width, name="midline")]
    return _two_agent_scene(
        "corridor",
        _outer_boxes(bounds),
        bounds,
        doors,
        robot_start,
        robot_goal,
        human_start,
        human_goal,
        radii,
        speeds,
        dt,
        horizon,
        max_speed_factor,
    )


def open_room(
    width: float = 12.0,
    height: float = 8.0,
    n_humans: int | None = None,
    density: float | None = None,
    seed: int | None = 0,
    robot_start: Sequence[float] | None = None,
    robot_goal: Sequence[float] | None = None,
    radii: Sequence[float] | float = (0.3, 0.3),
    speeds: Sequence[float] | float = (1.0, 1.2),
    clearance: float = 0.2,
    min_travel: float | None = None,
    dt: float = 0.2,
    horizon: int = 25,
    max_speed_factor: float = 1.5,
    rng: np.random.Generator | None = None,
) -> Scene:
    """An open room with no inner walls and randomly placed people.

    People's starts and goals are drawn uniformly in the room, at least ``radius +
    clearance`` from the walls, by rejection sampling so that no two starts (robot
    included) and no two goals are closer than the sum of radii plus ``clearance``, and
    each person travels at least ``min_travel``. ``doors`` is empty.

    Parameters
    ----------
    width, height : float
        The room's size; the room is centred at the origin.
    n_humans : int, optional
        Number of people. Give this or ``density``, not both; neither gives 1.
    density : float, optional
        People per square metre: ``n_humans = round(density * width * height)``.
    seed : int, optional
        Seed of the numpy generator (``numpy.random.default_rng(seed)``).
    robot_start, robot_goal : (2,), optional
        Default ``(xmin + 1, 0)`` and ``(xmax - 1, 0)``.
    radii, speeds : sequence of float
        ``(robot, human)`` or one per agent.
    clearance : float
        Extra spacing between sampled points, metres (non-negative).
    min_travel : float, optional
        Minimum start-to-goal distance of a person; default ``min(width, height) / 2``.
    dt, horizon, max_speed_factor
        See :class:`Scene`.
    rng : numpy.random.Generator, optional
        A generator to use instead of ``seed``.

    Raises
    ------
    ValueError
        For bad arguments, or when the people cannot be placed (density too high).
    """
    width = _positive("width", width)
    height = _positive("height", height)
    if n_humans is not None and density is not None:
        raise ValueError("give n_humans or density, not both")
    if density is not None:
        density = float(density)
        if not math.isfinite(density) or density < 0:
            raise ValueError(f"density must be non-negative, got {density}")
        n_humans = int(round(density * width * height))
    if n_humans is None:
        n_humans = 1
    if int(n_humans) != n_humans or n_humans < 0:
        raise ValueError(f"n_humans must be a non-negative integer, got {n_humans}")
    n_humans = int(n_humans)
    clearance = float(clearance)
    if not math.isfinite(clearance) or clearance < 0:
        raise ValueError(f"clearance must be non-negative, got {clearance}")
    min_travel = min(width, height) / 2 if min_travel is None else float(min_travel)
    if not math.isfinite(min_travel) or min_travel < 0:
        raise ValueError(f"min_travel must be non-negative, got {min_travel}")
    if min_travel >= math.hypot(width, height):
        raise ValueError(f"min_travel ({min_travel}) must be less than the room's diagonal")
    bounds = (-width / 2, width / 2, -height / 2, height / 2)
    xmin, xmax, ymin, ymax = bounds
    robot_start = (xmin + 1.0, 0.0) if robot_start is None else robot_start
    robot_goal = (xmax - 1.0, 0.0) if robot_goal is None else robot_goal
    rs = _points("robot_start", robot_start)
    rg = _points("robot_goal", robot_goal)
    if rs.shape[0] != 1 or rg.shape[0] != 1:
        raise ValueError("robot_start and robot_goal must be single points (2,)")
    r, v = _agent_params(radii, speeds, n_humans)
    gen = rng if rng is not None else np.random.default_rng(seed)

    starts, goals = [rs[0]], [rg[0]]
    max_tries = 2000
    for i in range(1, n_humans + 1):
        margin = r[i] + clearance
        if 2 * margin >= min(width, height):
            raise ValueError(f"radii[{i}] + clearance is too large for the room")
        lo, hi = np.array([xmin + margin, ymin + margin]), np.array([xmax - margin, ymax - margin])
        for _ in range(max_tries):
            s, g = gen.uniform(lo, hi), gen.uniform(lo, hi)
            if np.linalg.norm(g - s) < min_travel:
                continue
            gap = r[:i] + r[i] + clearance
            if np.any(np.linalg.norm(np.array(starts) - s, axis=1) < gap):
                continue
            if np.any(np.linalg.norm(np.array(goals) - g, axis=1) < gap):
                continue
            starts.append(s)
            goals.append(g)
            break
        else:
            raise ValueError(
                f"could not place person {i} of {n_humans} without overlap after {max_tries} "
                "tries; lower n_humans/density or clearance"
            )
    scene = Scene(
        name="open_room",
        walls=torch.tensor(_outer_boxes(bounds), dtype=torch.float64),
        bounds=bounds,
        starts=np.array(starts),
        goals=np.array(goals),
        radii=r,
        speeds=v,
        dt=dt,
        horizon=horizon,
        doors=[],
        max_speed_factor=max_speed_factor,
    )
    _check_free(scene, ["robot_start"] + ["human_start"] * n_humans, scene.starts)
    _check_free(scene, ["robot_goal"] + ["human_goal"] * n_humans, scene.goals)
    return scene


#: Scene factories by name, used by :func:`make_scene` and by experiment configs.
SCENES: dict[str, Callable[..., Scene]] = {
    "bottleneck": bottleneck,
    "open_room": open_room,
    "corridor": corridor,
    "two_door_room": two_door_room,
    "pillar_room": pillar_room,
}


def make_scene(name: str, **kwargs: Any) -> Scene:
    """Build the scene ``name`` from :data:`SCENES` with keyword overrides.

    Raises
    ------
    ValueError
        If ``name`` is unknown (the message lists the valid names), or for bad arguments.
    """
    try:
        factory = SCENES[name]
    except KeyError:
        raise ValueError(
            f"unknown scene {name!r}; valid names: {', '.join(sorted(SCENES))}"
        ) from None
    return factory(**kwargs)
