"""Per-episode metrics of a robot's trajectory among people (docs/design.md, "Metrics").

Numpy (or anything array-like, torch tensors included) in, Python floats out, SI units:
metres, seconds, m/s^2, m/s^3. Paths are sampled on a time grid ``times`` of shape
``(K,)``; a path has shape ``(K, d)`` (``d = 2`` wherever a
:class:`~ergodic_dso.navigation.scenes.Scene`
is involved). Between samples a path is taken to be piecewise linear.

Conventions
-----------
- "Never happened" is ``math.inf`` for times and gaps (:func:`time_to_goal`,
  :func:`door_time_gap`), never NaN; NaN means "not defined in this scene" (a door time gap
  in a scene without doors).
- Contact counts are numbers of *distinct events*: entering contact counts once, however
  long the contact lasts.

Example
-------
>>> import numpy as np
>>> t = np.arange(0, 10.01, 0.5)                      # (K,)
>>> path = np.stack([t, np.zeros_like(t)], axis=1)    # (K, 2): 1 m/s along x
>>> path_length(path), time_to_goal(t, path, (10.0, 0.0), tol=0.2)
(10.0, 9.8)
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from .scenes import Scene

__all__ = [
    "path_length",
    "detour_ratio",
    "retreat",
    "time_to_goal",
    "min_separation",
    "segment_distances",
    "collisions",
    "wall_contacts",
    "peak_accel",
    "rms_jerk",
    "freezing",
    "freezing_time",
    "door_time_gap",
    "ade",
    "fde",
    "pacing_mismatch",
    "pacing_mismatch_terms",
    "episode_metrics",
    "plan_motion_checks",
    "EPISODE_KEYS",
]

#: Keys always present in :func:`episode_metrics`' result.
EPISODE_KEYS = (
    "time_to_goal",
    "reached_goal",
    "path_length",
    "detour_ratio",
    "retreat",
    "min_separation",
    "collisions",
    "wall_contacts",
    "peak_accel",
    "rms_jerk",
    "door_time_gap",
    "freezing",
    "freezing_time",
)


# ----------------------------------------------------------------------------- validation
def _array(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric array-like, got {type(x).__name__}") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def _path(x: Any, name: str, k: int | None = None, d: int | None = None) -> np.ndarray:
    """A path ``(K, d)``, with ``K >= 1`` (and ``K == k``, ``d == d`` when given)."""
    arr = _array(x, name)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name} must have shape (K, d), got {arr.shape}")
    if k is not None and arr.shape[0] != k:
        raise ValueError(f"{name} must have {k} samples (K = len(times)), got {arr.shape[0]}")
    if d is not None and arr.shape[1] != d:
        raise ValueError(f"{name} must have shape (K, {d}), got {arr.shape}")
    return arr


def _times(x: Any, name: str = "times") -> np.ndarray:
    """Strictly increasing sample times ``(K,)``."""
    arr = _array(x, name)
    if arr.ndim != 1 or arr.shape[0] < 1:
        raise ValueError(f"{name} must have shape (K,) with K >= 1, got {arr.shape}")
    if np.any(np.diff(arr) <= 0):
        raise ValueError(f"{name} must be strictly increasing")
    return arr


def _uniform_dt(times: np.ndarray, name: str = "times") -> float:
    """The step of a uniform grid; raises if the grid is not uniform (relative 1e-6)."""
    steps = np.diff(times)
    dt = float(steps.mean())
    if not np.allclose(steps, dt, rtol=1e-6, atol=1e-12):
        raise ValueError(
            f"{name} must be a uniform grid (steps range {steps.min()}..{steps.max()})"
        )
    return dt


def _point(x: Any, name: str, d: int) -> np.ndarray:
    arr = _array(x, name)
    if arr.shape != (d,):
        raise ValueError(f"{name} must have shape ({d},), got {arr.shape}")
    return arr


def _same_shape(a: Any, b: Any, name_a: str, name_b: str) -> tuple[np.ndarray, np.ndarray]:
    pa, pb = _path(a, name_a), _path(b, name_b)
    if pa.shape != pb.shape:
        raise ValueError(f"{name_b} must have the shape of {name_a} {pa.shape}, got {pb.shape}")
    return pa, pb


def _segment_min_distance(rel: np.ndarray) -> np.ndarray:
    """Minimum of ``||r(s)||`` over each segment of a piecewise-linear ``r (..., K, d)``,
    ``(..., K-1)``.

    ``r(s) = r_k + s (r_{k+1} - r_k)`` for ``s`` in ``[0, 1]``; the minimiser is
    ``s* = clip(-r_k . e / ||e||^2, 0, 1)`` with ``e = r_{k+1} - r_k``.
    """
    r0, e = rel[..., :-1, :], np.diff(rel, axis=-2)
    ee = (e * e).sum(-1)
    s = np.where(ee > 0, -(r0 * e).sum(-1) / np.where(ee > 0, ee, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    return np.linalg.norm(r0 + s[..., None] * e, axis=-1)


def _count_events(sample_in: np.ndarray, segment_in: np.ndarray | None = None) -> int:
    """Distinct contact events on a piecewise-linear timeline.

    ``sample_in`` ``(K,)`` says whether each sample is in contact; ``segment_in`` ``(K-1,)``
    (optional) whether any point of each segment is. A contact set on one segment is an
    interval, so an event starts at sample 0 if it is in contact, and in segment ``k`` if
    the segment has contact but its first sample does not.
    """
    n = int(sample_in[0])
    if segment_in is None:
        return n + int(np.sum(sample_in[1:] & ~sample_in[:-1]))
    return n + int(np.sum(segment_in & ~sample_in[:-1]))


# ----------------------------------------------------------------------------- geometry
def path_length(path: Any) -> float:
    r"""Length of a piecewise-linear path.

    .. math:: L = \sum_{k=0}^{K-2} \lVert x_{k+1} - x_k \rVert_2

    Parameters
    ----------
    path : array-like, (K, d)

    Returns
    -------
    float
        Metres; 0 for a single sample.
    """
    x = _path(path, "path")
    return float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum())


def detour_ratio(path: Any, start: Any, goal: Any) -> float:
    r"""Path length over the straight-line distance from start to goal.

    .. math:: \rho = L(x) / \lVert g - s \rVert_2

    1 for a straight path from ``start`` to ``goal``; larger for detours (and smaller than 1
    for a path that stops short of the goal).

    Parameters
    ----------
    path : array-like, (K, d)
    start, goal : array-like, (d,)

    Raises
    ------
    ValueError
        If ``start`` and ``goal`` coincide (the ratio is undefined).
    """
    x = _path(path, "path")
    s, g = _point(start, "start", x.shape[1]), _point(goal, "goal", x.shape[1])
    straight = float(np.linalg.norm(g - s))
    if straight <= 0.0:
        raise ValueError("start and goal must differ for a detour ratio")
    return path_length(x) / straight


def retreat(path: Any, start: Any, goal: Any) -> float:
    """How far the path backs away from its goal: the largest drop of its progress along the
    start-goal line below the best progress reached so far (m, ``>= 0``).

    With ``u = (goal - start) / |goal - start|`` and progress ``s_k = (x_k - start) . u``,
    ``max_k (max_{j <= k} s_j - s_k)``; 0 for a path that never moves back. Samples only
    (a piecewise-linear path's progress is extreme at its samples).
    """
    x = _path(path, "path")
    a = _point(start, "start", x.shape[1])
    b = _point(goal, "goal", x.shape[1])
    n = float(np.linalg.norm(b - a))
    if n == 0:
        raise ValueError("start and goal must differ")
    prog = (x - a) @ ((b - a) / n)
    return float(np.max(np.maximum.accumulate(prog) - prog))


def time_to_goal(times: Any, path: Any, goal: Any, tol: float = 0.2) -> float:
    r"""First time the path comes within ``tol`` of the goal.

    The path is linear between samples, so the first time is found exactly: the smallest
    ``t`` with :math:`\lVert x(t) - g \rVert_2 \le \mathrm{tol}`, solving the quadratic on
    the first segment that reaches the disc.

    Parameters
    ----------
    times : array-like, (K,)
        Strictly increasing, seconds.
    path : array-like, (K, d)
    goal : array-like, (d,)
    tol : float
        Arrival radius in metres (non-negative).

    Returns
    -------
    float
        Seconds from ``times[0]`` (i.e. ``t - times[0]``); ``math.inf`` if the goal is never
        reached.
    """
    t = _times(times)
    x = _path(path, "path", k=t.shape[0])
    g = _point(goal, "goal", x.shape[1])
    tol = float(tol)
    if not math.isfinite(tol) or tol < 0:
        raise ValueError(f"tol must be non-negative, got {tol}")
    rel = x - g
    if np.linalg.norm(rel[0]) <= tol:
        return 0.0
    if x.shape[0] < 2:
        return math.inf
    hit = np.flatnonzero(_segment_min_distance(rel) <= tol)
    if hit.size == 0:
        return math.inf
    k = int(hit[0])
    r0, e = rel[k], rel[k + 1] - rel[k]
    # ||r0 + s e||^2 = tol^2  ->  a s^2 + 2 b s + c = 0, first root in [0, 1]
    a, b, c = float(e @ e), float(r0 @ e), float(r0 @ r0) - tol * tol
    disc = max(b * b - a * c, 0.0)
    s = min(max((-b - math.sqrt(disc)) / a, 0.0), 1.0) if a > 0 else 0.0
    return float(t[k] + s * (t[k + 1] - t[k]) - t[0])


def min_separation(
    path_a: Any, path_b: Any, radii_sum: float = 0.0, interpolate: bool = True
) -> float:
    r"""Minimum distance between two agents moving on the same time grid.

    .. math:: \min_t \lVert a(t) - b(t) \rVert_2 - (r_a + r_b)

    Parameters
    ----------
    path_a, path_b : array-like, (K, d)
        Positions at the same times.
    radii_sum : float
        Subtracted from the centre distance (0: centre distance; the sum of the radii:
        clearance between bodies, negative when they overlap).
    interpolate : bool
        If true (default), both agents move linearly between samples and the minimum is
        exact over continuous time; otherwise it is the minimum over the samples.

    Returns
    -------
    float
        Metres.
    """
    a, b = _same_shape(path_a, path_b, "path_a", "path_b")
    rel = a - b
    if interpolate and rel.shape[0] > 1:
        dmin = float(_segment_min_distance(rel).min())
    else:
        dmin = float(np.linalg.norm(rel, axis=1).min())
    return dmin - float(radii_sum)


def segment_distances(path_a: Any, path_b: Any) -> np.ndarray:
    r"""The smallest distance between two agents over each step, both moving linearly.

    .. math::

        d_k = \min_{s \in [0, 1]} \lVert r_k + s (r_{k+1} - r_k) \rVert_2,
        \qquad r_k = a_k - b_k,

    with the minimiser :math:`s^* = \mathrm{clip}(-r_k \cdot e_k / \lVert e_k \rVert^2, 0,
    1)`, :math:`e_k = r_{k+1} - r_k`: the swept centre distance, continuous between the
    samples (a pass through each other between two samples counts).

    Parameters
    ----------
    path_a, path_b : array-like, (K, d)
        Positions at the same times, ``K >= 2``.

    Returns
    -------
    np.ndarray, (K - 1,)
        Metres, one per step ``[t_k, t_{k+1}]``.
    """
    a, b = _same_shape(path_a, path_b, "path_a", "path_b")
    if a.shape[0] < 2:
        raise ValueError(f"path_a must have at least 2 samples (one step), got {a.shape[0]}")
    return _segment_min_distance(a - b)


def collisions(path_a: Any, path_b: Any, radius_sum: float, interpolate: bool = True) -> int:
    r"""Number of distinct contact events between two agents.

    Contact is :math:`\lVert a(t) - b(t) \rVert_2 < r_a + r_b` (strict). Each maximal time
    interval of contact is one event: entering contact counts once, however long it lasts.

    Parameters
    ----------
    path_a, path_b : array-like, (K, d)
        Positions at the same times.
    radius_sum : float
        Contact distance between centres, metres (e.g. the sum of the radii, or a
        threshold such as 0.2 m for the pedestrian benchmarks).
    interpolate : bool
        If true (default), contact between samples (agents moving linearly) counts too;
        otherwise only the samples are tested.

    Returns
    -------
    int
    """
    a, b = _same_shape(path_a, path_b, "path_a", "path_b")
    rel = a - b
    thr = float(radius_sum)
    sample_in = np.linalg.norm(rel, axis=1) < thr
    if not interpolate or rel.shape[0] < 2:
        return _count_events(sample_in)
    return _count_events(sample_in, _segment_min_distance(rel) < thr)


def wall_contacts(path: Any, scene: Scene, radius: float, substeps: int = 4) -> int:
    r"""Number of distinct events in which an agent touches a wall.

    Contact is :math:`d_W(x) < r`, with :math:`d_W` the scene's signed distance to the
    walls (:meth:`Scene.signed_distance`). The path is refined to ``substeps`` points per
    segment (linear interpolation) and each maximal run of contact counts once.

    Parameters
    ----------
    path : array-like, (K, 2)
    scene : Scene
    radius : float
        The agent's radius, metres.
    substeps : int
        Points per segment (1: the samples only).

    Returns
    -------
    int
    """
    x = _path(path, "path", d=2)
    substeps = int(substeps)
    if substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps}")
    if substeps > 1 and x.shape[0] > 1:
        s = np.arange(substeps) / substeps  # (S,)
        fine = x[:-1, None] + s[None, :, None] * np.diff(x, axis=0)[:, None]  # (K-1, S, 2)
        x = np.concatenate([fine.reshape(-1, 2), x[-1:]])
    with torch.no_grad():
        sd = scene.signed_distance(torch.as_tensor(x, dtype=torch.float64)).cpu().numpy()
    return _count_events(sd < float(radius))


# ----------------------------------------------------------------------------- smoothness
def _finite_derivative(times: Any, path: Any, order: int, what: str) -> np.ndarray:
    """``order``-th finite difference of ``path (K, d)`` on the uniform grid ``times``,
    divided by ``dt^order``: ``(K - order, d)``."""
    t = _times(times)
    x = _path(path, "path", k=t.shape[0])
    if x.shape[0] < order + 1:
        raise ValueError(f"path needs at least {order + 1} samples for {what}, got {x.shape[0]}")
    return np.diff(x, n=order, axis=0) / _uniform_dt(t) ** order


def peak_accel(times: Any, path: Any) -> float:
    r"""Peak acceleration magnitude by central second differences.

    .. math:: \max_k \lVert x_{k+1} - 2 x_k + x_{k-1} \rVert_2 / \Delta t^2

    Parameters
    ----------
    times : array-like, (K,)
        A uniform grid (checked), ``K >= 3``.
    path : array-like, (K, d)

    Returns
    -------
    float
        m/s^2.
    """
    acc = _finite_derivative(times, path, 2, "an acceleration")
    return float(np.linalg.norm(acc, axis=1).max())


def rms_jerk(times: Any, path: Any) -> float:
    r"""Root-mean-square jerk by third differences.

    .. math::

        j_k = (x_{k+2} - 3 x_{k+1} + 3 x_k - x_{k-1}) / \Delta t^3, \qquad
        J = \sqrt{\tfrac{1}{K-3} \textstyle\sum_k \lVert j_k \rVert_2^2}

    Parameters
    ----------
    times : array-like, (K,)
        A uniform grid (checked), ``K >= 4``.
    path : array-like, (K, d)

    Returns
    -------
    float
        m/s^3.
    """
    jerk = _finite_derivative(times, path, 3, "a jerk")
    return float(np.sqrt(np.mean(np.sum(jerk**2, axis=1))))


# ----------------------------------------------------------------------------- freezing
def _freezing_runs(
    times: Any,
    path: Any,
    preferred_speed: float,
    frac: float,
    min_duration: float,
    until: float | None,
) -> list[float]:
    """Durations of the freezing episodes (see :func:`freezing`)."""
    t = _times(times)
    x = _path(path, "path", k=t.shape[0])
    v_pref = float(preferred_speed)
    if not math.isfinite(v_pref) or v_pref <= 0:
        raise ValueError(f"preferred_speed must be positive, got {preferred_speed}")
    frac, min_duration = float(frac), float(min_duration)
    if not 0 < frac < 1:
        raise ValueError(f"frac must lie in (0, 1), got {frac}")
    if not math.isfinite(min_duration) or min_duration < 0:
        raise ValueError(f"min_duration must be non-negative, got {min_duration}")
    if x.shape[0] < 2:
        return []
    dt = np.diff(t)
    speed = np.linalg.norm(np.diff(x, axis=0), axis=1) / dt  # (K-1,) per interval
    slow = speed < frac * v_pref
    if until is not None and math.isfinite(until):
        slow &= t[:-1] < t[0] + float(until)
    runs, current = [], 0.0
    for k in range(slow.shape[0]):
        if slow[k]:
            current += dt[k]
        elif current > 0:
            runs.append(current)
            current = 0.0
    if current > 0:
        runs.append(current)
    eps = 1e-9 * max(1.0, min_duration)
    return [r for r in runs if r >= min_duration - eps]


def freezing(
    times: Any,
    path: Any,
    preferred_speed: float,
    frac: float = 0.1,
    min_duration: float = 1.0,
    until: float | None = None,
) -> int:
    r"""Number of freezing episodes.

    The speed on interval ``k`` is :math:`v_k = \lVert x_{k+1} - x_k \rVert / (t_{k+1} -
    t_k)`. An episode is a maximal run of consecutive intervals with :math:`v_k <
    \mathrm{frac} \cdot v_\mathrm{pref}` lasting at least ``min_duration`` seconds.

    Parameters
    ----------
    times : array-like, (K,)
    path : array-like, (K, d)
    preferred_speed : float
        m/s.
    frac : float
        Fraction of the preferred speed below which the agent counts as frozen.
    min_duration : float
        Seconds a slow run must last to count.
    until : float, optional
        Ignore intervals starting at or after ``times[0] + until`` (pass the time to goal
        so that standing at the goal is not freezing).

    Returns
    -------
    int
    """
    return len(_freezing_runs(times, path, preferred_speed, frac, min_duration, until))


def freezing_time(
    times: Any,
    path: Any,
    preferred_speed: float,
    frac: float = 0.1,
    min_duration: float = 1.0,
    until: float | None = None,
) -> float:
    """Total duration in seconds of the freezing episodes of :func:`freezing`."""
    return float(sum(_freezing_runs(times, path, preferred_speed, frac, min_duration, until)))


# ----------------------------------------------------------------------------- doors
def door_time_gap(times: Any, path_a: Any, path_b: Any, scene: Scene, door_index: int = 0) -> float:
    r"""Absolute difference of two agents' door crossing times.

    .. math:: |t^*_a - t^*_b|

    with :math:`t^*` the first crossing of the door's line (:meth:`Scene.crossing_time`).
    Small gaps mean the two passed the door at nearly the same time.

    Parameters
    ----------
    times : array-like, (K,)
    path_a, path_b : array-like, (K, 2)
    scene : Scene
    door_index : int

    Returns
    -------
    float
        Seconds; ``math.inf`` if either agent never crosses; ``math.nan`` if the scene has
        no doors.
    """
    t = _times(times)
    a = _path(path_a, "path_a", k=t.shape[0], d=2)
    b = _path(path_b, "path_b", k=t.shape[0], d=2)
    if not scene.doors:
        return math.nan
    ta = scene.crossing_time(t, a, door_index)
    tb = scene.crossing_time(t, b, door_index)
    if ta is None or tb is None:
        return math.inf
    return abs(ta - tb)


# ----------------------------------------------------------------------------- prediction
def _pred_true(pred: Any, true: Any) -> tuple[np.ndarray, np.ndarray]:
    p, q = _array(pred, "pred"), _array(true, "true")
    if p.ndim < 2 or p.shape[-2] < 1 or p.shape[-1] < 1:
        raise ValueError(f"pred must have shape (..., K, d), got {p.shape}")
    if q.shape != p.shape:
        raise ValueError(f"true must have the shape of pred {p.shape}, got {q.shape}")
    return p, q


def ade(pred: Any, true: Any) -> float:
    r"""Average displacement error.

    .. math:: \mathrm{ADE} = \frac{1}{K} \sum_k \lVert \hat x_k - x_k \rVert_2

    Parameters
    ----------
    pred, true : array-like, (K, d) or (..., K, d)
        Predicted and realised positions; leading dimensions (agents, planning calls) are
        averaged over too.

    Returns
    -------
    float
        Metres.
    """
    p, q = _pred_true(pred, true)
    return float(np.linalg.norm(p - q, axis=-1).mean())


def fde(pred: Any, true: Any) -> float:
    r"""Final displacement error :math:`\lVert \hat x_{K} - x_{K} \rVert_2`.

    Parameters
    ----------
    pred, true : array-like, (K, d) or (..., K, d)
        Leading dimensions are averaged over.

    Returns
    -------
    float
        Metres.
    """
    p, q = _pred_true(pred, true)
    return float(np.linalg.norm(p[..., -1, :] - q[..., -1, :], axis=-1).mean())


def pacing_mismatch_terms(
    predicted_flex: Any,
    realised_flex: Any,
    predicted_speed: Any,
    realised_speed: Any,
    flex_floor: float = 1e-4,
) -> tuple[float, float]:
    r"""The two terms of :func:`pacing_mismatch`: ``(flexibility term, pace term)``.

    .. math::

        m_\mathrm{flex} = \frac{1}{K} \sum_k \left| \log \frac{\max(\hat f_k, f_0)}
            {\max(f_k, f_0)} \right|, \qquad
        m_\mathrm{pace} = \frac{\frac{1}{K} \sum_k |\hat v_k - v_k|}{\frac{1}{K} \sum_k v_k}

    See :func:`pacing_mismatch` for the parameters.
    """
    arrays = []
    for name, value in (
        ("predicted_flex", predicted_flex),
        ("realised_flex", realised_flex),
        ("predicted_speed", predicted_speed),
        ("realised_speed", realised_speed),
    ):
        arr = _array(value, name)
        if arr.ndim != 1 or arr.shape[0] < 1:
            raise ValueError(f"{name} must have shape (K,), got {arr.shape}")
        if np.any(arr < 0):
            raise ValueError(f"{name} must be non-negative")
        if arrays and arr.shape != arrays[0].shape:
            raise ValueError(
                f"{name} must have the shape of predicted_flex {arrays[0].shape}, got {arr.shape}"
            )
        arrays.append(arr)
    pf, rf, ps, rs = arrays
    f0 = float(flex_floor)
    if not math.isfinite(f0) or f0 <= 0:
        raise ValueError(f"flex_floor must be positive, got {flex_floor}")
    mean_speed = float(rs.mean())
    if mean_speed <= 0:
        raise ValueError("realised_speed must have a positive mean (the person must move)")
    flex_term = float(np.mean(np.abs(np.log(np.maximum(pf, f0) / np.maximum(rf, f0)))))
    pace_term = float(np.mean(np.abs(ps - rs)) / mean_speed)
    return flex_term, pace_term


def pacing_mismatch(
    predicted_flex: Any,
    realised_flex: Any,
    predicted_speed: Any,
    realised_speed: Any,
    flex_floor: float = 1e-4,
) -> float:
    r"""Pacing-mismatch index: how wrong the robot was about the person's flexibility and pace.

    .. math::

        M = \underbrace{\frac{1}{K} \sum_k \left| \log \frac{\hat f_k}{f_k} \right|}
              _{\text{flexibility}}
          + \underbrace{\frac{\frac{1}{K}\sum_k |\hat v_k - v_k|}{\frac{1}{K}\sum_k v_k}}
              _{\text{pace}}

    A dimensionless index, 0 exactly when the robot's prediction of the person's
    flexibility and pace matches what the person realised.

    - *Flexibility term*: the mean absolute log ratio of the predicted flexibility
      :math:`\hat f_k` (e.g. :math:`\mathrm{tr}\,\Sigma` of the predicted preference) to the
      realised one :math:`f_k`. Symmetric in over- and under-estimation (predicting twice
      or half the spread both cost :math:`\log 2 \approx 0.69`) and scale free.
    - *Pace term*: the mean absolute speed error as a fraction of the person's mean
      realised speed (0.1: the predicted pace was off by 10 % on average).

    Parameters
    ----------
    predicted_flex, realised_flex : array-like, (K,)
        Flexibilities in m^2, non-negative.
    predicted_speed, realised_speed : array-like, (K,)
        Speeds in m/s, non-negative; ``realised_speed`` must have a positive mean.
    flex_floor : float
        Both flexibilities are clamped below at ``flex_floor`` (m^2; default 1e-4, a
        standard deviation of under 1 cm) so that a point prediction (flexibility 0, as in
        prediction-then-planning) gives a large but finite mismatch.

    Returns
    -------
    float
    """
    flex_term, pace_term = pacing_mismatch_terms(
        predicted_flex, realised_flex, predicted_speed, realised_speed, flex_floor
    )
    return flex_term + pace_term


# ----------------------------------------------------------------------------- episode
def episode_metrics(
    times: Any,
    robot_path: Any,
    human_paths: Any,
    scene: Scene,
    *,
    goal: Any = None,
    goal_tol: float = 0.2,
    door_index: int = 0,
    freeze_frac: float = 0.1,
    freeze_duration: float = 1.0,
    interpolate: bool = True,
    predicted_human_paths: Any = None,
    predicted_flex: Any = None,
    realised_flex: Any = None,
    predicted_speed: Any = None,
    realised_speed: Any = None,
) -> dict[str, float]:
    """All metrics of one episode for the robot (agent 0 of ``scene``).

    Parameters
    ----------
    times : array-like, (K,)
        A uniform time grid, seconds, ``K >= 4``.
    robot_path : array-like, (K, 2)
    human_paths : array-like, (H, K, 2) or (K, 2)
        The people's realised paths, in the order of ``scene``'s agents ``1..H``
        (``H <= scene.n_humans``; ``H = 0`` is allowed).
    scene : Scene
        Supplies the goal, radii, preferred speed, walls and doors.
    goal : array-like, (2,), optional
        The robot's goal; default ``scene.goals[0]``.
    goal_tol : float
        Arrival radius for ``time_to_goal``.
    door_index : int
        The door for ``door_time_gap``.
    freeze_frac, freeze_duration : float
        Freezing thresholds (see :func:`freezing`).
    interpolate : bool
        Continuous-time separation and contacts (see :func:`min_separation`).
    predicted_human_paths : array-like, (H, K, 2) or (..., K, 2), optional
        If given (same shape as ``human_paths``), adds ``ade`` and ``fde``.
    predicted_flex, realised_flex, predicted_speed, realised_speed : array-like, (K',), optional
        If all four are given, adds ``pacing_mismatch``, ``pacing_flex`` and ``pacing_pace``.

    Returns
    -------
    dict of str to float
        The keys of :data:`EPISODE_KEYS`:

        - ``time_to_goal`` (s, ``inf`` if never reached) and ``reached_goal`` (1.0 or 0.0);
        - ``path_length`` (m) and ``detour_ratio`` (from ``robot_path[0]`` to the goal);
        - ``retreat``: how far the robot ever backs away from its goal (m, :func:`retreat`);
        - ``min_separation``: min over people of the centre distance minus the sum of the
          two radii (m; ``inf`` without people);
        - ``collisions``: contact events summed over people; ``wall_contacts``;
        - ``peak_accel`` (m/s^2), ``rms_jerk`` (m/s^3);
        - ``door_time_gap``: the smallest gap between the robot's and a person's crossing
          of the door (s; ``inf`` if no pair crosses, ``nan`` in a scene without doors);
        - ``freezing`` (episodes) and ``freezing_time`` (s), before the goal is reached;

        plus the optional prediction keys above. Counts are returned as floats.
    """
    t = _times(times)
    robot = _path(robot_path, "robot_path", k=t.shape[0], d=2)
    humans = _array(human_paths, "human_paths")
    if humans.ndim == 2:
        humans = humans[None]
    if humans.size == 0:
        humans = humans.reshape(0, t.shape[0], 2)
    if humans.ndim != 3 or humans.shape[1:] != (t.shape[0], 2):
        raise ValueError(f"human_paths must have shape (H, {t.shape[0]}, 2), got {humans.shape}")
    n_h = humans.shape[0]
    if n_h > scene.n_humans:
        raise ValueError(f"human_paths has {n_h} people but the scene has only {scene.n_humans}")
    radii = scene.radii.detach().cpu().numpy().astype(np.float64)
    goal_pt = scene.goals[0].detach().cpu().numpy() if goal is None else goal
    goal_pt = _point(goal_pt, "goal", 2)

    ttg = time_to_goal(t, robot, goal_pt, goal_tol)
    out: dict[str, float] = {
        "time_to_goal": ttg,
        "reached_goal": float(math.isfinite(ttg)),
        "path_length": path_length(robot),
    }
    if np.linalg.norm(goal_pt - robot[0]) > 0:
        out["detour_ratio"] = detour_ratio(robot, robot[0], goal_pt)
        out["retreat"] = retreat(robot, robot[0], goal_pt)
    else:
        out["detour_ratio"] = out["retreat"] = math.nan
    seps = [
        min_separation(robot, humans[h], radii[0] + radii[h + 1], interpolate) for h in range(n_h)
    ]
    out["min_separation"] = float(min(seps)) if seps else math.inf
    out["collisions"] = float(
        sum(collisions(robot, humans[h], radii[0] + radii[h + 1], interpolate) for h in range(n_h))
    )
    out["wall_contacts"] = float(wall_contacts(robot, scene, float(radii[0])))
    # Too short an episode has no acceleration (3 samples) or jerk (4 samples): NaN.
    out["peak_accel"] = peak_accel(t, robot) if len(t) >= 3 else math.nan
    out["rms_jerk"] = rms_jerk(t, robot) if len(t) >= 4 else math.nan
    if not scene.doors:
        out["door_time_gap"] = math.nan
    else:
        gaps = [door_time_gap(t, robot, humans[h], scene, door_index) for h in range(n_h)]
        out["door_time_gap"] = float(min(gaps)) if gaps else math.inf
    v_pref = float(scene.speeds[0])
    out["freezing"] = float(freezing(t, robot, v_pref, freeze_frac, freeze_duration, until=ttg))
    out["freezing_time"] = freezing_time(t, robot, v_pref, freeze_frac, freeze_duration, until=ttg)

    if predicted_human_paths is not None:
        pred = _array(predicted_human_paths, "predicted_human_paths")
        if pred.ndim == 2:
            pred = pred[None]
        if pred.shape != humans.shape:
            raise ValueError(
                f"predicted_human_paths must have the shape of human_paths {humans.shape}, "
                f"got {pred.shape}"
            )
        out["ade"] = ade(pred, humans)
        out["fde"] = fde(pred, humans)
    pacing = (predicted_flex, realised_flex, predicted_speed, realised_speed)
    if any(p is not None for p in pacing):
        if any(p is None for p in pacing):
            raise ValueError(
                "give all of predicted_flex, realised_flex, predicted_speed and "
                "realised_speed, or none"
            )
        flex_term, pace_term = pacing_mismatch_terms(*pacing)
        out["pacing_mismatch"] = flex_term + pace_term
        out["pacing_flex"] = flex_term
        out["pacing_pace"] = pace_term
    return out


def plan_motion_checks(
    robot_starts: Any,
    robot_plans: Any,
    human_starts: Any,
    human_plans: Any,
    dt: float,
) -> dict[str, float]:
    """Whether a run's plans are motions: their speeds and how close the planned intents come
    between the steps.

    Parameters
    ----------
    robot_starts : array-like (P, 2), where the robot stood at each of ``P`` plans
    robot_plans : array-like (P, T, 2), the robot's planned intents
    human_starts : array-like (P, H, 2), where the people stood
    human_plans : array-like (P, H, T, 2), their predicted intents
    dt : float, the plans' step (s)

    Returns
    -------
    dict with ``plan_speed_robot`` and ``plan_speed_human``, the largest speed of a planned
    intent from one step to the next, the first step from where the agent stood
    (``max |x^t - x^{t-1}| / dt``, m/s); and ``plan_min_distance``, the smallest distance
    between the robot's and a person's intents of the same plan, both moving linearly
    between the steps (from the start positions to the first step too; m, ``inf``
    without people).
    """
    rs = _array(robot_starts, "robot_starts")
    rp = _array(robot_plans, "robot_plans")
    hs = _array(human_starts, "human_starts")
    hp = _array(human_plans, "human_plans")
    if rp.ndim != 3 or rp.shape[-1] != 2 or rs.shape != (rp.shape[0], 2):
        raise ValueError(
            f"robot_plans must be (P, T, 2) and robot_starts (P, 2), got {rp.shape} and "
            f"{rs.shape}"
        )
    P, T = rp.shape[:2]
    good = hp.ndim == 4 and hp.shape[0] == P and hp.shape[2:] == (T, 2)
    if not good or hs.shape != hp.shape[:2] + (2,):
        raise ValueError(
            f"human_plans must be (P, H, {T}, 2) and human_starts (P, H, 2) with P = {P}, got "
            f"{hp.shape} and {hs.shape}"
        )
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number, got {dt!r}")
    r = np.concatenate([rs[:, None], rp], 1)  # (P, T + 1, 2)
    h = np.concatenate([hs[:, :, None], hp], 2)  # (P, H, T + 1, 2)
    out = {
        "plan_speed_robot": float(np.linalg.norm(np.diff(r, axis=1), axis=-1).max()) / dt,
        "plan_speed_human": (
            float(np.linalg.norm(np.diff(h, axis=2), axis=-1).max()) / dt if h.shape[1] else 0.0
        ),
        "plan_min_distance": math.inf,
    }
    if h.shape[1]:
        rel = h - r[:, None]  # (P, H, T + 1, 2)
        out["plan_min_distance"] = float(_segment_min_distance(rel).min())
    return out
