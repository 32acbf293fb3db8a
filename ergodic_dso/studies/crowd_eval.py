"""The robot in place of a recorded pedestrian (docs/design.md).

One *episode* replaces pedestrian ``pid`` of an ETH / UCY recording by the robot:

* the robot starts where and when the person was first seen, heads for the person's last
  position, prefers the person's own mean speed (clamped to ``[0.3, 2.0]`` m/s) and may
  go at most 1.5 times that;
* it plans at the recording's rate (the planner's ``dt`` is ``recording.dt``, 0.4 s) and
  executes one speed-limited step per plan (single integrator);
* everybody else is replayed as recorded: they do not react to the robot;
* at each planning time ``t`` the robot sees the others present at ``t``
  (:meth:`~ergodic_dso.studies.pedestrians.Track.present_at`) whose last observed position is
  within ``sensing_radius``, the nearest ``max_others`` of them, and predicts each from
  :meth:`Recording.history(other, t) <ergodic_dso.studies.pedestrians.Recording.history>` alone
  with :func:`~ergodic_dso.studies.pedestrians.constant_velocity_prior` (positions only; the
  recorded velocity columns are not used). Nothing recorded after ``t`` reaches a plan;
* there are no walls; the episode ends when the robot is within ``goal_tol`` of the goal
  or after ``time_limit_factor`` times the person's duration.

The loop is the navigation layer's
(:func:`~ergodic_dso.navigation.loop.closed_loop`), among :class:`ReplayedPeople`.

The metrics compare the robot with the person it replaced (the *human reference*, the
same figures computed on the recorded path): contact events at two centre-distance
thresholds (0.2 m: contact; 0.6 m: two 0.3 m bodies), the minimum centre distance to any
other, the path-length ratio (robot path over the person's path), the time to goal, the
number of freezing episodes (below 10 % of the preferred speed for at least 1 s, before
the goal) and the planning time.

Two choices of this module, both on by default and both switchable:

* ``pairs="robot"``: the planning problem constrains only the robot-person pairs. The
  replayed people are not coupled with one another (their mutual spacing is already in
  the data, and groups walking 0.5 m apart would make the people-people constraints
  infeasible from the start for ``ptp``, whose people are fixed). ``pairs="all"`` keeps
  the every-pair problem of docs/design.md.
* ``relevance_distance=3.0``: a seen person whose predicted mean path stays farther than
  this from the robot's straight-line prior at every step is left out of the planning
  problem (their collision constraint is far from active: at 3 m the overlap is below a
  tenth of the bound at the last step); they still count in every metric. ``None``
  keeps every seen person.

The command line is ``ergodic-dso pedestrians`` (:func:`ergodic_dso.studies.cli.main_pedestrians`).
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.priors import straight_line_intent
from ergodic_dso.navigation import metrics as M
from ergodic_dso.navigation.loop import World, closed_loop
from ergodic_dso.navigation.records import Episode, Observation, Robot
from ergodic_dso.navigation.strategies import STRATEGIES, PlannerConfig, make_strategy
from ergodic_dso.studies._json import dumps
from ergodic_dso.studies.pedestrians import (
    TIME_TOL,
    Recording,
    Track,
    constant_velocity_prior,
    load_obsmat,
    select_episodes,
)

__all__ = [
    "COLLISION_THRESHOLDS",
    "DEFAULT_STRATEGIES",
    "EPISODE_METRIC_KEYS",
    "SUMMARY_KEYS",
    "PedestrianEpisode",
    "ReplayedPeople",
    "default_planner",
    "evaluate_sequence",
    "finite_values",
    "observe_others",
    "pedestrian_robot",
    "run_pedestrian_episode",
    "simulate_pedestrian_episode",
    "summarize",
]

#: Centre-distance thresholds (m) of the contact counts: contact, and two 0.3 m bodies.
COLLISION_THRESHOLDS = (0.2, 0.6)
#: Strategies evaluated by default.
DEFAULT_STRATEGIES = ("ptp", "tsc", "dsc-gaussian", "dsc-particle")
#: Preferred-speed clamp (m/s) and the speed limit as a multiple of the preferred speed.
SPEED_RANGE = (0.3, 2.0)
SPEED_LIMIT_FACTOR = 1.5
#: Freezing: slower than this fraction of the preferred speed for at least this long (s).
FREEZE_FRAC, FREEZE_DURATION = 0.1, 1.0

#: Metric keys of every episode record (robot and human reference alike; ``None`` where a
#: figure does not exist, e.g. planning times of the human).
EPISODE_METRIC_KEYS = (
    "collisions_0.2",
    "collisions_0.6",
    "min_distance",
    "path_length",
    "path_length_ratio",
    "time_to_goal",
    "success",
    "freezing",
    "freezing_time",
    "plan_time_mean",
    "plan_time_max",
)

#: Keys of each entry of ``summary.json``.
SUMMARY_KEYS = (
    "n_episodes",
    "n_failed",
    "collisions_0.2",
    "collisions_0.6",
    "episodes_with_collision_0.2",
    "episodes_with_collision_0.6",
    "min_distance_mean",
    "min_distance_min",
    "path_length_ratio_mean",
    "time_to_goal_mean",
    "success_rate",
    "freezing",
    "freezing_time",
    "plan_time_mean",
    "plan_time_max",
)


# --------------------------------------------------------------------------- settings
#: The acceleration limit of a planned person (m/s^2): the 99th percentile (2.9 m/s^2) of
#: the recorded people's accelerations in ETH, Hotel and Zara01 at their 0.4 s rate
#: (18 681 second differences; 95th 1.7, 99.9th 4.9), rounded up (docs/motion.md, "Acceleration").
HUMAN_ACCEL_LIMIT = 3.0


def study_substeps(dt: float, contact: float = 0.6) -> int:
    """The sub-steps per planning step that this evaluation's speeds need: the smallest
    ``k >= 1`` with ``2 v_max dt / (k + 1) <= contact``, ``v_max`` the fastest speed limit
    of anybody here (:data:`SPEED_LIMIT_FACTOR` times the top of :data:`SPEED_RANGE`, 3 m/s),
    ``contact`` the contact distance of two 0.3 m bodies: two intents head-on at their
    limits then move at most the contact distance towards each other between two checked
    instants (:mod:`ergodic_dso.problem.motion`). 3 at the recordings' 0.4 s."""
    v_max = SPEED_LIMIT_FACTOR * SPEED_RANGE[1]
    return max(1, math.ceil(2.0 * v_max * float(dt) / contact - 1e-9) - 1)


def default_planner(dt: float = 0.4, **overrides: Any) -> PlannerConfig:
    """The planner settings of this evaluation: ``horizon=12`` (4.8 s at 0.4 s),
    ``n_particles=128``, ``human_accel_limit`` :data:`HUMAN_ACCEL_LIMIT`, ``substeps``
    :func:`study_substeps` of ``dt``, ``dt`` the recording's; anything else as
    :class:`PlannerConfig`."""
    kw: dict[str, Any] = {
        "horizon": 12,
        "n_particles": 128,
        "dt": float(dt),
        "human_accel_limit": HUMAN_ACCEL_LIMIT,
        "substeps": study_substeps(float(dt)),
    }
    kw.update(overrides)
    return PlannerConfig(**kw)


def _preferred_speed(track: Track) -> float:
    lo, hi = SPEED_RANGE
    return float(min(max(track.mean_speed, lo), hi))


# --------------------------------------------------------------------------- perception
def observe_others(
    recording: Recording,
    pid: int,
    t: float,
    robot_pos: np.ndarray,
    sensing_radius: float = 6.0,
    max_others: int = 6,
) -> list[Track]:
    """What the robot sees at time ``t``: the histories of the nearest others.

    The candidates are the people other than ``pid`` present at ``t``; each is seen as
    ``recording.history(other, t)`` (observations up to ``t`` only), at the distance of
    its last observed position from ``robot_pos``. Those within ``sensing_radius`` are
    kept, the nearest ``max_others`` of them, returned in ascending id order (a stable
    agent order for warm starts).

    Returns
    -------
    list[Track]
        The histories, each ending at or before ``t``.
    """
    robot_pos = np.asarray(robot_pos, dtype=np.float64)
    seen: list[tuple[float, Track]] = []
    for other, track in recording.tracks.items():
        if other == pid or not track.present_at(t):
            continue
        hist = recording.history(other, t)
        dist = float(np.linalg.norm(hist.positions[-1] - robot_pos))
        if dist <= sensing_radius:
            seen.append((dist, hist))
    seen.sort(key=lambda item: (item[0], item[1].pid))
    nearest = [h for _, h in seen[: max(int(max_others), 0)]]
    return sorted(nearest, key=lambda h: h.pid)


# --------------------------------------------------------------------------- closed loop
#: The episode record of this study: the closed loop's.
PedestrianEpisode = Episode


class ReplayedPeople(World):
    """The recorded people other than ``pid``, replayed as recorded (they do not react to
    the robot), as the robot senses them.

    The episode starts when ``pid`` is first seen. At time ``t`` the robot sees
    :func:`observe_others` and predicts each seen person by
    :func:`~ergodic_dso.studies.pedestrians.constant_velocity_prior` from their history up
    to ``t``; the people in the planning problem are those seen whose predicted mean comes
    within ``relevance_distance`` of the robot's straight-line intent at some step (all
    seen when ``None``), in ascending id order, with radius ``human_radius``. There are no
    walls.

    Parameters
    ----------
    recording : Recording
    pid : int, the replaced person
    robot : Robot, the robot's task (its goal and preferred speed give the straight line)
    config : PlannerConfig (``dt``, ``horizon``, ``dtype``)
    sensing_radius, max_others : what the robot sees (:func:`observe_others`)
    human_radius : float (m)
    base_std, diffusion : the predictions' spread at the first step (m) and its growth
        (m^2/s)
    relevance_distance : float or None (m)
    human_speed_factor : float or None
        Each planned person's speed limit is this many times their observed pace (the
        mean speed of their history up to ``t``, clamped to ``SPEED_RANGE``), the rule
        that gives the robot its own limit; ``None``: the planner's
        ``human_speed_limit`` for everybody.
    """

    name = "replayed"

    def __init__(
        self,
        recording: Recording,
        pid: int,
        robot: Robot,
        config: PlannerConfig,
        sensing_radius: float,
        max_others: int,
        human_radius: float,
        base_std: float,
        diffusion: float,
        relevance_distance: float | None,
        human_speed_factor: float | None = SPEED_LIMIT_FACTOR,
    ) -> None:
        if human_speed_factor is not None and not (
            math.isfinite(human_speed_factor) and human_speed_factor > 0
        ):
            raise ValueError(
                f"human_speed_factor must be a positive number or None, got {human_speed_factor!r}"
            )
        self.recording = recording
        self.pid = int(pid)
        self.start_time = float(recording.tracks[pid].times[0])
        self.robot = robot
        self.config = config
        self.sensing_radius = sensing_radius
        self.max_others = max_others
        self.human_radius = float(human_radius)
        self.base_std = base_std
        self.diffusion = diffusion
        self.relevance_distance = relevance_distance
        self.human_speed_factor = human_speed_factor

    def _relevant(self, planned: list[int], priors: dict, robot_pos: np.ndarray) -> list[int]:
        """The ids among ``planned`` whose predicted mean comes within
        ``relevance_distance`` of the robot's straight-line intent."""
        cfg, robot = self.config, self.robot
        nominal = (
            straight_line_intent(
                torch.as_tensor(robot_pos.copy()),
                torch.as_tensor(robot.goal),
                robot.speed,
                cfg.dt,
                cfg.horizon,
            )
            .double()
            .numpy()
        )
        return [
            o
            for o in planned
            if float(np.linalg.norm(priors[o][0] - nominal, axis=1).min())
            < self.relevance_distance
        ]

    def observe(self, t: float, robot_pos: np.ndarray, robot_vel: np.ndarray) -> Observation:
        cfg = self.config
        dt = cfg.dt
        seen = observe_others(
            self.recording, self.pid, t, robot_pos, self.sensing_radius, self.max_others
        )
        priors: dict[int, tuple[np.ndarray, np.ndarray]] = {
            h.pid: constant_velocity_prior(
                h, cfg.horizon, dt, base_std=self.base_std, diffusion=self.diffusion, t_now=t
            )
            for h in seen
        }
        planned = [h.pid for h in seen]
        if self.relevance_distance is not None and planned:
            planned = self._relevant(planned, priors, robot_pos)
        ids = tuple(planned)
        hist = {h.pid: h for h in seen}
        prefs = [
            GaussianPreference(
                torch.as_tensor(priors[o][0], dtype=cfg.dtype),
                torch.as_tensor(priors[o][1], dtype=cfg.dtype),
            )
            for o in ids
        ]
        positions = np.array([hist[o].positions[-1] for o in ids]).reshape(-1, 2)
        velocities = np.array([(priors[o][0][1] - priors[o][0][0]) / dt for o in ids]).reshape(
            -1, 2
        )
        return Observation(
            ids=ids,
            positions=positions,
            velocities=velocities,
            priors=prefs,
            radii=np.full(len(ids), self.human_radius),
            speed_limits=None
            if self.human_speed_factor is None
            else np.array([self.human_speed_factor * _preferred_speed(hist[o]) for o in ids]),
            seen=tuple(h.pid for h in seen),
            prior_means={o: priors[o][0] for o in priors},
        )


def pedestrian_robot(recording: Recording, pid: int, robot_radius: float = 0.3) -> Robot:
    """The robot's task in place of pedestrian ``pid``: the person's first and last
    positions, their clamped mean speed and :data:`SPEED_LIMIT_FACTOR` times that."""
    track = recording.tracks[pid]
    v_pref = _preferred_speed(track)
    return Robot(
        start=track.start,
        goal=track.goal,
        speed=v_pref,
        speed_limit=SPEED_LIMIT_FACTOR * v_pref,
        radius=float(robot_radius),
    )


def simulate_pedestrian_episode(
    recording: Recording,
    pid: int,
    strategy: str,
    planner: PlannerConfig | None = None,
    max_others: int = 6,
    sensing_radius: float = 6.0,
    time_limit_factor: float = 2.0,
    goal_tol: float = 0.3,
    robot_radius: float = 0.3,
    human_radius: float = 0.3,
    human_std: float | None = None,
    human_diffusion: float = 0.1,
    pairs: str = "robot",
    relevance_distance: float | None = 3.0,
    max_steps: int | None = None,
    human_speed_factor: float | None = SPEED_LIMIT_FACTOR,
) -> Episode:
    """Run the robot in place of pedestrian ``pid`` (see the module docstring): the closed
    loop (:func:`~ergodic_dso.navigation.loop.closed_loop`) among :class:`ReplayedPeople`.

    Parameters
    ----------
    recording : Recording
    pid : int, the pedestrian the robot replaces
    strategy : str, a name of :data:`~ergodic_dso.navigation.strategies.STRATEGIES`
    planner : PlannerConfig, optional; default :func:`default_planner`. Its ``dt`` is
        replaced by ``recording.dt`` (the robot plans at the recording's rate) and its
        ``pairs`` by ``pairs``.
    max_others, sensing_radius : what the robot sees (:func:`observe_others`)
    time_limit_factor : the episode stops after this many times the person's duration
    goal_tol : arrival radius (m)
    robot_radius, human_radius : radii (m) given to the planner's collision constraint
    human_std, human_diffusion : ``base_std`` (default the planner's ``prior_std``) and
        ``diffusion`` (m^2/s) of the constant-velocity predictions
    pairs : ``"robot"`` (robot-person constraints only) or ``"all"``
        (:attr:`PlannerConfig.pairs <ergodic_dso.navigation.strategies.PlannerConfig>`)
    relevance_distance : people whose predicted means stay farther than this from the
        robot's straight-line prior are left out of the plan (``None``: keep all seen)
    max_steps : stop after this many plans (tests); ``None``: the time limit alone
    human_speed_factor : a planned person's speed limit as a multiple of their observed
        pace (see :class:`ReplayedPeople`); ``None``: ``planner.human_speed_limit``

    Returns
    -------
    Episode
        Its ``source`` holds ``sequence``, ``pid`` and ``time_limit`` (s). With
        ``status="failed"`` and ``error`` if the strategy raised (the path then ends where
        the failure happened).
    """
    if pid not in recording.tracks:
        raise KeyError(f"{recording.name}: no pedestrian with id {pid}")
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {sorted(STRATEGIES)}, got {strategy!r}")
    dt = float(recording.dt)
    planner = default_planner(dt) if planner is None else replace(planner, dt=dt)
    planner = replace(planner, pairs=pairs)
    track = recording.tracks[pid]
    robot = pedestrian_robot(recording, pid, robot_radius)
    time_limit = float(time_limit_factor) * track.duration
    n_max = int(math.ceil(time_limit / dt - 1e-9))
    if max_steps is not None:
        n_max = min(n_max, int(max_steps))
    if np.linalg.norm(robot.start - robot.goal) <= goal_tol:
        n_max = 0  # already there: no plan
    base_std = planner.prior_std if human_std is None else float(human_std)
    people = ReplayedPeople(
        recording, pid, robot, planner, sensing_radius, max_others, human_radius,
        base_std, human_diffusion, relevance_distance, human_speed_factor,
    )
    ep = closed_loop(
        make_strategy(strategy, planner), robot, people, dt, n_max, goal_tolerance=goal_tol,
        catch_errors=True,
    )
    ep.source = {"sequence": recording.name, "pid": int(pid), "time_limit": time_limit}
    return ep


# --------------------------------------------------------------------------- metrics
def _others_on_grid(
    recording: Recording, pid: int, times: np.ndarray
) -> list[tuple[int, slice, np.ndarray]]:
    """Each other person present during ``times``: its id, the slice of ``times`` when it
    is present and its recorded positions there, linearly interpolated ``(k, 2)``."""
    out = []
    for other, track in recording.tracks.items():
        if other == pid:
            continue
        inside = np.flatnonzero(
            (times >= track.times[0] - TIME_TOL) & (times <= track.times[-1] + TIME_TOL)
        )
        if inside.size == 0:
            continue
        sl = slice(int(inside[0]), int(inside[-1]) + 1)
        tq = np.clip(times[sl], track.times[0], track.times[-1])
        pos = np.stack(
            [
                np.interp(tq, track.times, track.positions[:, 0]),
                np.interp(tq, track.times, track.positions[:, 1]),
            ],
            axis=1,
        )
        out.append((other, sl, pos))
    return out


def _interaction_metrics(
    recording: Recording, pid: int, times: np.ndarray, path: np.ndarray
) -> dict[str, float]:
    """Contacts at :data:`COLLISION_THRESHOLDS` and the minimum centre distance of an
    agent moving on ``path`` at ``times`` to every other recorded person (linear motion
    between samples; only while the other person is present)."""
    counts = dict.fromkeys(COLLISION_THRESHOLDS, 0)
    dmin = math.inf
    for _, sl, pos in _others_on_grid(recording, pid, times):
        own = path[sl]
        dmin = min(dmin, M.min_separation(own, pos))
        for thr in COLLISION_THRESHOLDS:
            counts[thr] += M.collisions(own, pos, thr)
    out = {f"collisions_{thr:g}": float(counts[thr]) for thr in COLLISION_THRESHOLDS}
    out["min_distance"] = dmin
    return out


def human_reference(recording: Recording, pid: int) -> dict[str, Any]:
    """The figures of the recorded person itself, on the ``dt`` grid from its start.

    Its path is the track linearly interpolated at ``t0 + k dt``; path-length ratio 1,
    time to goal its duration, success 1, freezing on the recorded samples against its own
    (clamped) mean speed; no planning times.
    """
    track = recording.tracks[pid]
    dt = recording.dt
    n = max(int(round(track.duration / dt)), 0)
    times = track.times[0] + dt * np.arange(n + 1)
    tq = np.clip(times, track.times[0], track.times[-1])
    path = np.stack(
        [
            np.interp(tq, track.times, track.positions[:, 0]),
            np.interp(tq, track.times, track.positions[:, 1]),
        ],
        axis=1,
    )
    out: dict[str, Any] = _interaction_metrics(recording, pid, times, path)
    v_pref = _preferred_speed(track)
    out.update(
        path_length=track.path_length,
        path_length_ratio=1.0,
        time_to_goal=track.duration,
        success=1.0,
        freezing=float(
            M.freezing(track.times, track.positions, v_pref, FREEZE_FRAC, FREEZE_DURATION)
        ),
        freezing_time=M.freezing_time(
            track.times, track.positions, v_pref, FREEZE_FRAC, FREEZE_DURATION
        ),
        plan_time_mean=None,
        plan_time_max=None,
        n_plans=0,
    )
    return out


def _robot_metrics(recording: Recording, ep: Episode, goal_tol: float) -> dict[str, Any]:
    pid, robot = ep.source["pid"], ep.robot
    track = recording.tracks[pid]
    out: dict[str, Any] = _interaction_metrics(recording, pid, ep.times, ep.robot_path)
    length = M.path_length(ep.robot_path)
    ttg = M.time_to_goal(ep.times, ep.robot_path, robot.goal, goal_tol)
    ttg = ttg if ttg <= ep.source["time_limit"] + 1e-9 else math.inf
    until = ttg if math.isfinite(ttg) else None
    reached = bool(np.linalg.norm(ep.robot_path[-1] - robot.goal) <= goal_tol)
    diags = [p.diagnostics for p in ep.plans]
    plan_times = [float(d.get("seconds", math.nan)) for d in diags]
    violations = [float(d.get("max_violation", math.nan)) for d in diags]
    statuses = [str(d.get("status", "")) for d in diags]
    seen = [len(o.seen) for o in ep.observations]
    planned = [len(o.ids) for o in ep.observations]
    out.update(
        path_length=length,
        path_length_ratio=length / track.path_length if track.path_length > 0 else math.nan,
        time_to_goal=ttg,
        success=float(reached and math.isfinite(ttg)),
        freezing=float(
            M.freezing(ep.times, ep.robot_path, robot.speed, FREEZE_FRAC, FREEZE_DURATION, until)
        ),
        freezing_time=M.freezing_time(
            ep.times, ep.robot_path, robot.speed, FREEZE_FRAC, FREEZE_DURATION, until
        ),
        plan_time_mean=float(np.mean(plan_times)) if plan_times else math.nan,
        plan_time_max=float(np.max(plan_times)) if plan_times else math.nan,
        n_plans=len(plan_times),
        unconverged_plans=sum(s not in ("converged", "unconstrained") for s in statuses),
        fallback_plans=sum(bool(d.get("fallback")) for d in diags),
        max_plan_violation=float(np.nanmax(violations)) if violations else math.nan,
        others_seen_mean=float(np.mean(seen)) if seen else 0.0,
        others_planned_mean=float(np.mean(planned)) if planned else 0.0,
    )
    return out


def run_pedestrian_episode(
    recording: Recording,
    pid: int,
    strategy: str,
    planner: PlannerConfig | None = None,
    goal_tol: float = 0.3,
    **options: Any,
) -> dict[str, Any]:
    """One episode and its metrics, as a JSON-ready record.

    Runs :func:`simulate_pedestrian_episode` (``options`` are passed on: ``max_others``,
    ``sensing_radius``, ``time_limit_factor``, radii, ``human_std``, ``human_diffusion``,
    ``pairs``, ``relevance_distance``, ``max_steps``) and returns

    - ``sequence``, ``pid``, ``strategy``, ``status`` (``"ok"`` or ``"failed"``),
      ``error`` (``None`` unless failed), ``t0``, ``duration`` (the person's), ``start``,
      ``goal``, ``preferred_speed``, ``speed_limit``, ``time_limit``;
    - the robot's :data:`EPISODE_METRIC_KEYS`: ``collisions_0.2`` / ``collisions_0.6``
      (distinct events of the robot's centre within 0.2 / 0.6 m of another's, summed
      over people), ``min_distance`` (m), ``path_length`` (m), ``path_length_ratio``
      (robot / person), ``time_to_goal`` (s from the start, ``inf`` if not reached within
      the limit), ``success`` (1.0 if reached within the limit, collisions reported
      separately), ``freezing`` (episodes) and ``freezing_time`` (s), ``plan_time_mean``
      and ``plan_time_max`` (s); plus ``n_plans``, ``unconverged_plans``, ``fallback_plans``
      (``dsc-particle`` plans from its Gaussian fallback),
      ``max_plan_violation``, ``others_seen_mean``, ``others_planned_mean``. For a failed
      episode these are ``None``;
    - ``human``: the same figures for the recorded person (:func:`human_reference`);
    - ``robot_path``: the robot's positions, one per ``dt`` from ``t0``.
    """
    ep = simulate_pedestrian_episode(
        recording,
        pid,
        strategy,
        planner=planner,
        goal_tol=goal_tol,
        **options,
    )
    track = recording.tracks[pid]
    ok = ep.status != "failed"
    record: dict[str, Any] = {
        "sequence": recording.name,
        "pid": int(pid),
        "strategy": strategy,
        "status": "ok" if ok else "failed",
        "error": ep.error,
        "t0": float(track.times[0]),
        "duration": track.duration,
        "start": ep.robot.start.tolist(),
        "goal": ep.robot.goal.tolist(),
        "preferred_speed": ep.robot.speed,
        "speed_limit": ep.robot.speed_limit,
        "time_limit": ep.source["time_limit"],
    }
    if ok:
        record.update(_robot_metrics(recording, ep, goal_tol))
    else:
        record.update(dict.fromkeys(EPISODE_METRIC_KEYS))
    record["human"] = human_reference(recording, pid)
    record["robot_path"] = np.round(ep.robot_path, 4).tolist()
    return record


# --------------------------------------------------------------------------- summary
def finite_values(values: Sequence[Any]) -> list[float]:
    """The values that are numbers and finite, as floats (``None``, NaN and inf left out)."""
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def _mean(values: Sequence[Any]) -> float | None:
    vals = finite_values(values)
    return float(np.mean(vals)) if vals else None


def _summary_entry(rows: list[dict[str, Any]], n_failed: int) -> dict[str, Any]:
    n_total = len(rows) + n_failed
    out: dict[str, Any] = {"n_episodes": n_total, "n_failed": n_failed}
    for thr in COLLISION_THRESHOLDS:
        key = f"collisions_{thr:g}"
        out[key] = float(sum(r[key] for r in rows))
        out[f"episodes_with_collision_{thr:g}"] = int(sum(r[key] > 0 for r in rows))
    dists = finite_values([r["min_distance"] for r in rows])
    out["min_distance_mean"] = float(np.mean(dists)) if dists else None
    out["min_distance_min"] = float(np.min(dists)) if dists else None
    out["path_length_ratio_mean"] = _mean([r["path_length_ratio"] for r in rows])
    out["time_to_goal_mean"] = _mean([r["time_to_goal"] for r in rows if r["success"]])
    out["success_rate"] = float(sum(r["success"] for r in rows)) / n_total if n_total else None
    out["freezing"] = float(sum(r["freezing"] for r in rows))
    out["freezing_time"] = float(sum(r["freezing_time"] for r in rows))
    n_plans = sum(r.get("n_plans", 0) for r in rows)
    if n_plans:
        pooled = sum(r["plan_time_mean"] * r["n_plans"] for r in rows if r["n_plans"])
        out["plan_time_mean"] = pooled / n_plans
        out["plan_time_max"] = float(max(r["plan_time_max"] for r in rows if r["n_plans"]))
    else:
        out["plan_time_mean"] = out["plan_time_max"] = None
    return out


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``summary.json``'s content: one entry per strategy and ``"human"``.

    Each entry holds :data:`SUMMARY_KEYS`: ``n_episodes`` and ``n_failed``; totals of
    ``collisions_0.2`` / ``collisions_0.6`` (events) and the number of episodes with any;
    ``min_distance_mean`` and ``min_distance_min`` (m); ``path_length_ratio_mean``;
    ``time_to_goal_mean`` (s, over the successful episodes); ``success_rate`` (over all
    episodes, a failed one counting as unsuccessful); totals of ``freezing`` (episodes)
    and ``freezing_time`` (s); ``plan_time_mean`` (pooled over every plan) and
    ``plan_time_max`` (s; ``None`` for the human). Averages leave out failed episodes.
    The human entry counts each episode once.
    """
    by_strategy: dict[str, list[dict[str, Any]]] = {}
    humans: dict[tuple[str, int], dict[str, Any]] = {}
    for rec in records:
        by_strategy.setdefault(rec["strategy"], []).append(rec)
        humans.setdefault((rec["sequence"], rec["pid"]), rec["human"])
    summary = {}
    for name, recs in by_strategy.items():
        ok = [r for r in recs if r["status"] == "ok"]
        summary[name] = _summary_entry(ok, len(recs) - len(ok))
    summary["human"] = _summary_entry(list(humans.values()), 0)
    return summary


# --------------------------------------------------------------------------- figures
def _colour(name: str, k: int) -> str:
    """The figures' palette (:mod:`ergodic_dso.studies.plotting`): a strategy's colour, and
    the people's colour for the recorded person (``"human"``)."""
    from ergodic_dso.studies import plotting

    return plotting.HUMAN_COLOR if name == "human" else plotting.strategy_color(name, k)


def plot_episodes(
    recording: Recording,
    records: Sequence[dict[str, Any]],
    path: str | os.PathLike[str],
    max_panels: int = 4,
) -> None:
    """Figure of a few episodes: each panel one replaced person (dashed, the people's
    colour), the robot of every strategy, and the others' tracks during the episode
    (faint)."""
    from matplotlib.figure import Figure

    pids = list(dict.fromkeys(r["pid"] for r in records))[:max_panels]
    if not pids:
        return
    strategies = list(dict.fromkeys(r["strategy"] for r in records))
    fig = Figure(figsize=(4.2 * len(pids), 4.4), constrained_layout=True)
    axes = fig.subplots(1, len(pids), squeeze=False)[0]
    for ax, pid in zip(axes, pids, strict=True):
        track = recording.tracks[pid]
        recs = [r for r in records if r["pid"] == pid]
        t_end = max(
            [track.times[-1]] + [r["t0"] + recording.dt * (len(r["robot_path"]) - 1) for r in recs]
        )
        for other, tr in recording.tracks.items():
            if other == pid:
                continue
            m = (tr.times >= track.times[0] - TIME_TOL) & (tr.times <= t_end + TIME_TOL)
            if np.any(m):
                ax.plot(tr.positions[m, 0], tr.positions[m, 1], color="0.6", lw=0.8, alpha=0.5)
        ax.plot(
            track.positions[:, 0], track.positions[:, 1], "--", color=_colour("human", 0),
            lw=1.6, label="person",
        )
        for k, name in enumerate(strategies):
            for r in recs:
                if r["strategy"] != name or not r["robot_path"]:
                    continue
                p = np.asarray(r["robot_path"], dtype=float)
                ls = "-" if r["status"] == "ok" else ":"
                ax.plot(p[:, 0], p[:, 1], ls, color=_colour(name, k), lw=1.4, label=name)
        ax.plot(*track.start, "o", color=_colour("human", 0), ms=5)
        ax.plot(*track.goal, "*", color=_colour("human", 0), ms=10)
        ax.set_title(f"{recording.name}, pedestrian {pid}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    axes[0].legend(fontsize=7, loc="best")
    fig.savefig(path, dpi=120)


def plot_min_distance_hist(
    summary_rows: dict[str, list[float]], path: str | os.PathLike[str]
) -> None:
    """Histogram of the per-episode minimum distances: side-by-side bars per bin, one
    colour per strategy and the human, with the 0.2 m and 0.6 m thresholds marked."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), constrained_layout=True)
    ax = fig.subplots()
    finite = [v for vals in summary_rows.values() for v in vals]
    hi = max([1.0] + finite)
    bins = np.linspace(0.0, hi * 1.05, 16)
    width = (bins[1] - bins[0]) / (len(summary_rows) + 1)
    for k, (name, vals) in enumerate(summary_rows.items()):
        counts, _ = np.histogram(vals, bins=bins)
        ax.bar(
            bins[:-1] + (k + 0.5) * width,
            counts,
            width=width,
            align="edge",
            color=_colour(name, k),
            label=f"{name} ({len(vals)})",
        )
    for thr in COLLISION_THRESHOLDS:
        ax.axvline(thr, color="0.4", ls=":", lw=1)
    ax.set_xlabel("minimum centre distance to another person (m)")
    ax.set_ylabel("episodes")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)


# --------------------------------------------------------------------------- batch
_FINGERPRINTED = ("distributions", "measures", "problem", "solvers", "navigation", "studies")


def code_fingerprint() -> dict[str, Any]:
    """MD5 of the source files this evaluation runs through (as they are on disk now), one
    digest per package of the library (its ``.py`` files in sorted order) and one for
    ``kernels``, and the git commit, if any: a record of which code produced a result."""
    import kernels

    here = Path(__file__).resolve().parents[1]
    folders = {name: here / name for name in _FINGERPRINTED}
    folders["kernels"] = Path(kernels.__file__).resolve().parent
    digests = {}
    for name, folder in folders.items():
        h = hashlib.md5()
        for f in sorted(folder.rglob("*.py")):
            h.update(f.relative_to(folder).as_posix().encode())
            h.update(f.read_bytes())
        digests[name] = h.hexdigest()
    commit = None
    try:
        import subprocess

        root = Path(__file__).resolve().parents[1]
        commit = (
            subprocess.run(
                ["git", "-C", str(root), "rev-parse", "HEAD"],
                capture_output=True,
                text=True,
                timeout=10,
                check=True,
            ).stdout.strip()
            or None
        )
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"git_commit": commit, "md5": digests}


def evaluate_sequence(
    sequence_dir: str | os.PathLike[str],
    strategies: Sequence[str] = DEFAULT_STRATEGIES,
    max_episodes: int | None = 5,
    seed: int = 0,
    planner: PlannerConfig | None = None,
    progress: bool = True,
    out: str | os.PathLike[str] | None = None,
    num_threads: int | None = 1,
    recording: Recording | None = None,
    **options: Any,
) -> dict[str, Any]:
    """Every strategy on sampled episodes of one sequence.

    The episodes are :func:`~ergodic_dso.studies.pedestrians.select_episodes` with its defaults
    (tracks of at least 4 s and 2 m start-to-goal) and ``max_episodes``/``seed``: a
    uniform sample without replacement, ``np.random.default_rng(seed)`` over the sorted
    qualifying ids (all of them when ``max_episodes`` is ``None`` or not smaller). Every
    strategy runs on every episode (:func:`run_pedestrian_episode`, ``options`` passed
    on); a strategy that raises leaves a ``"failed"`` record and the batch goes on.

    Parameters
    ----------
    sequence_dir : the sequence folder (holding ``obsmat.txt``) or the file
    strategies : names of :data:`~ergodic_dso.navigation.strategies.STRATEGIES`
    max_episodes, seed : the sample of episodes
    planner : PlannerConfig, optional (default :func:`default_planner`); ``dt`` is set to
        the recording's
    progress : tqdm bar over episode x strategy runs
    out : folder for ``summary.json`` (keyed by strategy and ``"human"``, see
        :func:`summarize`), ``episodes.jsonl`` (one record per episode x strategy),
        ``run.json`` (settings, ids, wall time), ``episodes.png`` and
        ``min_distance_hist.png``. JSON is strict (``inf``/``nan`` written as ``null``).
    num_threads : torch intra-op threads during the run (restored after; ``None``: leave
        as is). One is fastest for these small problems on a shared machine.
    recording : the sequence as :func:`~ergodic_dso.studies.pedestrians.load_obsmat` read it
        from ``sequence_dir``, when the caller has it already (not read again)

    Returns
    -------
    dict with ``summary``, ``episodes`` (the records), ``pids``, ``sequence``,
    ``seconds`` (wall time) and ``settings``.
    """
    strategies = list(strategies)
    unknown = [s for s in strategies if s not in STRATEGIES]
    if unknown:
        raise ValueError(f"unknown strategies {unknown}; choose from {sorted(STRATEGIES)}")
    if recording is None:
        recording = load_obsmat(sequence_dir)
    planner = (
        default_planner(recording.dt) if planner is None else replace(planner, dt=recording.dt)
    )
    pids = select_episodes(recording, max_episodes=max_episodes, seed=seed)
    code = code_fingerprint()  # the code as it is when the run starts
    jobs = [(pid, name) for pid in pids for name in strategies]
    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), desc=f"pedestrians {recording.name}", unit="run")
    records: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    try:
        for pid, name in jobs:
            if bar is not None:
                bar.set_postfix_str(f"pid {pid} {name}")
            records.append(run_pedestrian_episode(recording, pid, name, planner=planner, **options))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        if num_threads is not None:
            torch.set_num_threads(old_threads)
    seconds = time.perf_counter() - t_start
    summary = summarize(records)
    settings = {
        "sequence_dir": str(sequence_dir),
        "strategies": strategies,
        "max_episodes": max_episodes,
        "seed": seed,
        "planner": {
            k: (str(v) if k == "dtype" else v)
            for k, v in asdict(replace(planner, pairs=options.get("pairs", "robot"))).items()
        },
        "options": options,
        "code": code,
    }
    result = {
        "sequence": recording.name,
        "pids": pids,
        "summary": summary,
        "episodes": records,
        "seconds": seconds,
        "settings": settings,
    }
    if out is not None:
        write_outputs(recording, result, out)
    return result


def write_outputs(recording: Recording, result: dict[str, Any], out: str | os.PathLike) -> None:
    """Write ``summary.json``, ``episodes.jsonl``, ``run.json`` and the two figures."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(dumps(result["summary"], indent=2) + "\n")
    with open(out / "episodes.jsonl", "w", encoding="utf-8") as handle:
        for rec in result["episodes"]:
            handle.write(dumps(rec) + "\n")
    run = {k: result[k] for k in ("sequence", "pids", "seconds", "settings")}
    (out / "run.json").write_text(dumps(run, indent=2, default=str) + "\n")
    write_figures(recording, result["episodes"], out)


def write_figures(
    recording: Recording, records: Sequence[dict[str, Any]], out: str | os.PathLike
) -> None:
    """``episodes.png`` and ``min_distance_hist.png`` from episode records (those of
    :func:`run_pedestrian_episode`, or the lines of ``episodes.jsonl``)."""
    out = Path(out)
    plot_episodes(recording, records, out / "episodes.png")
    dists: dict[str, list[float]] = {}
    for rec in records:
        if rec["status"] == "ok":
            dists.setdefault(rec["strategy"], []).extend(finite_values([rec["min_distance"]]))
    seen = set()
    human = []
    for rec in records:
        if rec["pid"] not in seen:
            seen.add(rec["pid"])
            human.extend(finite_values([rec["human"]["min_distance"]]))
    dists["human"] = human
    plot_min_distance_hist(dists, out / "min_distance_hist.png")


# --------------------------------------------------------------------------- command
_TABLE = (
    ("n", "n_episodes", "{:d}"),
    ("fail", "n_failed", "{:d}"),
    ("coll@0.2", "collisions_0.2", "{:.0f}"),
    ("coll@0.6", "collisions_0.6", "{:.0f}"),
    ("dmin mean", "min_distance_mean", "{:.2f}"),
    ("dmin min", "min_distance_min", "{:.2f}"),
    ("path ratio", "path_length_ratio_mean", "{:.3f}"),
    ("ttg (s)", "time_to_goal_mean", "{:.1f}"),
    ("success", "success_rate", "{:.2f}"),
    ("freeze", "freezing", "{:.0f}"),
    ("plan mean", "plan_time_mean", "{:.3f}"),
    ("plan max", "plan_time_max", "{:.3f}"),
)


def format_table(summary: dict[str, dict[str, Any]]) -> str:
    """The summary as a plain-text table, one row per strategy (``human`` last)."""
    names = [n for n in summary if n != "human"] + (["human"] if "human" in summary else [])
    header = ["strategy"] + [h for h, _, _ in _TABLE]
    rows = []
    for name in names:
        entry = summary[name]
        row = [name]
        for _, key, fmt in _TABLE:
            v = entry.get(key)
            row.append("-" if v is None else fmt.format(v))
        rows.append(row)
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
    lines = [
        "  ".join(
            c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in [header] + rows
    ]
    return "\n".join(lines)
