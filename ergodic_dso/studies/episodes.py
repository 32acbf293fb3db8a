"""Batch experiments: one closed-loop episode as a flat call, for sweep configs.

:func:`run_episode` is the run function of the configs in ``experiments/*.yaml``
(``run: ergodic_dso.studies.episodes:run_episode``): it builds a scene, a planner and a human
model from plain parameters (an :class:`EpisodeSpec`), runs
:func:`~ergodic_dso.navigation.simulation.simulate` and returns the
episode's metrics as a flat dict of floats (plus ``status``).

Two things the plain simulator does not do are added here, without changing it, by
wrapping the strategy and the human model:

* **Multimodal human priors** (``prior={"kind": "mixture", ...}``): at every planning step
  the robot's prediction of each human is a Gaussian mixture, one mode per *via point*
  ("door A or door B", "left or right of the pillar"), built from the human's current
  position (:func:`via_point_prior`). ``dsc-gaussian``, ``tsc`` and ``ptp`` moment-match
  the mixture to one Gaussian (as every Gaussian strategy does); ``dsc-particle`` samples
  trajectories of the mixture.
* **Crowds** (``max_humans``): the robot couples itself only with its ``max_humans``
  nearest people at each step; the others are predicted by their open-space prior.

The true human can be sent through one of the via points (``prior["true_mode"]`` or
``human_via``): :class:`~ergodic_dso.navigation.humans.ViaPointHuman` hands any human model
the via point as the goal until the human has passed it.

Example::

    from ergodic_dso.studies.episodes import run_episode
    m = run_episode("bottleneck", "dsc-gaussian", "cooperative", max_time=3.0, horizon=10)
    m["min_separation"], m["status"]
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.navigation.humans import ViaPointHuman, make_human_model
from ergodic_dso.navigation.records import Episode, Plan
from ergodic_dso.navigation.scenes import SCENES, Scene, make_scene
from ergodic_dso.navigation.simulation import SimulationConfig, simulate
from ergodic_dso.navigation.simulation import initial_planning_state as sim_initial_state
from ergodic_dso.navigation.strategies import (
    PlannerConfig,
    PlanningState,
    Strategy,
    make_strategy,
    straight_line_prior,
)
from ergodic_dso.solvers import ensure_compiled

__all__ = [
    "EpisodeSpec",
    "ExperimentStrategy",
    "HumanPriorFn",
    "PRIOR_KINDS",
    "episode_record",
    "initial_planning_state",
    "make_human_prior_fn",
    "markdown_table",
    "run_episode",
    "simulate_episode",
    "via_point_intent",
    "via_point_prior",
]

#: Kinds of the robot's prediction prior of the humans (``prior["kind"]``).
PRIOR_KINDS = ("gaussian", "mixture")

#: ``fn(h, pos (2,), goal (2,), speed, config) -> Preference``: the robot's prior of human
#: ``h`` over the planning horizon, from its current position.
HumanPriorFn = Callable[[int, np.ndarray, np.ndarray, float, PlannerConfig], Preference]

_PRIOR_KEYS = ("kind", "offsets", "via", "weights", "anchor", "axis", "std", "true_mode")
_PLANNER_FIELDS = {f.name for f in dataclasses.fields(PlannerConfig)}
_SIM_FIELDS = {f.name for f in dataclasses.fields(SimulationConfig)}


# --------------------------------------------------------------------------- priors


def via_point_intent(
    pos: np.ndarray, via: np.ndarray, goal: np.ndarray, speed: float, dt: float, T: int
) -> np.ndarray:
    """Intent along the path ``pos -> via -> goal`` at ``speed``, stopping at the goal.

    ``x[t]`` is the point at arc length ``min(speed (t + 1) dt, L)`` along the two-segment
    path of length ``L``; ``(T, 2)``. A ``via`` point the agent has already passed (it lies
    behind the agent, ``(pos - via) . (goal - via) > 0``) or reached (within 1 cm) is
    skipped: the intent is then the straight line to the goal.
    """
    pos, via, goal = (np.asarray(a, dtype=np.float64) for a in (pos, via, goal))
    if np.dot(pos - via, goal - via) > 0 or np.linalg.norm(pos - via) < 1e-2:
        via = pos
    pts = np.stack([pos, via, goal])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(speed * dt * np.arange(1, T + 1), cum[-1])
    out = np.empty((T, pos.shape[0]))
    for t, st in enumerate(s):
        k = 0 if st <= cum[1] else 1
        frac = 0.0 if seg[k] <= 0 else (st - cum[k]) / seg[k]
        out[t] = pts[k] + min(max(frac, 0.0), 1.0) * (pts[k + 1] - pts[k])
    return out


def via_point_prior(
    pos: np.ndarray,
    goal: np.ndarray,
    speed: float,
    config: PlannerConfig,
    vias: Sequence[Sequence[float]],
    weights: Sequence[float] | None = None,
    std: float | None = None,
) -> GaussianMixturePreference:
    """A multimodal open-space prior: one Gaussian mode per via point.

    Mode ``k``'s intent is :func:`via_point_intent` through ``vias[k]`` and its covariance
    is the straight-line prior's, ``(std^2 + diffusion (t + 1) dt) I``; the mixture weights
    are ``weights`` (uniform by default), the same at every step.

    Parameters
    ----------
    pos, goal : (2,), the human's current position and goal
    speed : float, preferred speed (m/s)
    config : PlannerConfig (``dt``, ``horizon``, ``prior_std``, ``prior_diffusion``, dtype)
    vias : (K, 2), one via point per mode
    weights : (K,), optional, positive
    std : float, optional, spread at the first step (default ``config.prior_std``)
    """
    base = straight_line_prior(pos, goal, speed, config, std=std)
    speed = max(float(speed), 1e-3)
    means = [
        torch.as_tensor(
            via_point_intent(
                pos, np.asarray(v, dtype=np.float64), goal, speed, config.dt, config.horizon
            ),
            dtype=config.dtype,
        )
        for v in vias
    ]
    cov = base.covariance()
    modes = [GaussianPreference(m, cov, validate=False) for m in means]
    return GaussianMixturePreference.from_gaussians(modes, weights)


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else np.zeros_like(v)


def _prior_vias(spec: Mapping, scene: Scene, h: int) -> np.ndarray:
    """Via points ``(K, 2)`` of human ``h`` for a mixture prior spec."""
    start = scene.starts[1 + h].detach().cpu().double().numpy()
    goal = scene.goals[1 + h].detach().cpu().double().numpy()
    via = spec.get("via")
    if via is not None and spec.get("offsets") is not None:
        raise ValueError("prior: give 'offsets' or 'via', not both")
    if isinstance(via, str):
        if via != "doors":
            raise ValueError(f"prior.via must be 'doors' or a list of points, got {via!r}")
        if not scene.doors:
            raise ValueError(f"prior.via='doors' but scene {scene.name!r} has no doors")
        return np.array([d.centre for d in scene.doors], dtype=np.float64)
    if via is not None:
        pts = np.asarray(via, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
            raise ValueError(f"prior.via must be a list of [x, y] points, got {via!r}")
        return pts
    offsets = spec.get("offsets")
    if offsets is None:
        raise ValueError("a mixture prior needs 'offsets' (lateral, m) or 'via' (points)")
    off = np.asarray(offsets, dtype=np.float64).reshape(-1)
    if off.size == 0:
        raise ValueError("prior.offsets must hold at least one offset")
    anchor = spec.get("anchor")
    anchor = 0.5 * (start + goal) if anchor is None else np.asarray(anchor, dtype=np.float64)
    axis = spec.get("axis")
    if axis is None:
        u = _unit(goal - start)
        axis = np.array([-u[1], u[0]])  # to the left of the direction of travel
    axis = _unit(np.asarray(axis, dtype=np.float64))
    if not np.any(axis):
        raise ValueError("prior.axis must be a non-zero vector (and start != goal)")
    return anchor[None, :] + off[:, None] * axis[None, :]


def _check_prior(prior: Mapping | None) -> dict:
    if prior is None:
        return {"kind": "gaussian"}
    if not isinstance(prior, Mapping):
        raise ValueError(f"prior must be a mapping, got {type(prior).__name__}")
    unknown = [k for k in prior if k not in _PRIOR_KEYS]
    if unknown:
        raise ValueError(f"unknown prior key(s) {unknown}; allowed are {list(_PRIOR_KEYS)}")
    spec = dict(prior)
    spec.setdefault("kind", "gaussian")
    if spec["kind"] not in PRIOR_KINDS:
        raise ValueError(f"prior.kind must be one of {PRIOR_KINDS}, got {spec['kind']!r}")
    std = spec.get("std")
    if std is not None and not float(std) > 0:
        raise ValueError(f"prior.std must be positive, got {std}")
    return spec


def make_human_prior_fn(prior: Mapping | None, scene: Scene) -> HumanPriorFn | None:
    """The robot's prediction prior of the humans for a ``prior`` spec (None: simulate's).

    ``{"kind": "gaussian", "std": s}``: the straight-line prior with spread ``s``.
    ``{"kind": "mixture", "offsets": [o_1..o_K], "weights": [w_1..w_K]}``: mode ``k`` passes
    through ``anchor + o_k axis`` (default anchor: the midpoint of the human's start and goal
    in ``scene``; default axis: the unit normal to the left of its direction of travel),
    ``{"via": [[x, y], ...]}`` gives the via points directly and ``{"via": "doors"}`` uses
    the scene's door centres. See :func:`via_point_prior`.
    """
    spec = _check_prior(prior)
    std = spec.get("std")
    if spec["kind"] == "gaussian":
        if std is None:
            return None

        def gaussian(h, pos, goal, speed, config):
            return straight_line_prior(pos, goal, speed, config, std=float(std))

        return gaussian
    vias = [_prior_vias(spec, scene, h) for h in range(scene.n_humans)]
    K = len(vias[0]) if vias else 0
    weights = spec.get("weights")
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.size != K or np.any(w <= 0) or not np.all(np.isfinite(w)):
            raise ValueError(f"prior.weights must be {K} positive numbers, got {weights!r}")
        weights = (w / w.sum()).tolist()

    def mixture(h, pos, goal, speed, config):
        return via_point_prior(pos, goal, speed, config, vias[h], weights, std)

    mixture.vias = vias  # type: ignore[attr-defined]
    return mixture


# --------------------------------------------------------------------------- strategy


class ExperimentStrategy(Strategy):
    """A strategy wrapped with a human-prior hook and a neighbourhood cut-off.

    Before each call of the inner strategy's ``plan`` it replaces ``state.human_priors`` by
    ``human_prior_fn(h, pos_h, goal_h, speed_h, config)`` (when given) and keeps only the
    ``max_humans`` people nearest the robot (when given). The returned plan lists a
    prediction for *every* human: the planned one for the people in the problem, the prior
    for the others, so ``plan.humans[h]`` is always human ``h``. When the set of people in
    the problem changes, the inner strategy's warm start is dropped.

    Parameters
    ----------
    inner : Strategy
    goals : (H, 2), the humans' goals (the robot's knowledge of them)
    speeds : (H,), the humans' preferred speeds
    human_prior_fn : HumanPriorFn, optional
    max_humans : int, optional
    """

    def __init__(
        self,
        inner: Strategy,
        goals: np.ndarray,
        speeds: np.ndarray,
        human_prior_fn: HumanPriorFn | None = None,
        max_humans: int | None = None,
    ) -> None:
        self.inner = inner
        self.name = inner.name
        self.config = inner.config
        self._last = None
        self.goals = np.asarray(goals, dtype=np.float64).reshape(-1, 2)
        self.speeds = np.asarray(speeds, dtype=np.float64).reshape(-1)
        self.human_prior_fn = human_prior_fn
        if max_humans is not None and int(max_humans) < 1:
            raise ValueError(f"max_humans must be a positive int or None, got {max_humans}")
        self.max_humans = None if max_humans is None else int(max_humans)
        self._subset: list[int] | None = None

    def reset(self) -> None:
        self.inner.reset()
        self._subset = None

    def build_problem(self, priors, radii, walls):
        return self.inner.build_problem(priors, radii, walls)

    def plan(self, state: PlanningState) -> Plan:
        H = len(state.human_priors)
        priors = list(state.human_priors)
        if self.human_prior_fn is not None:
            cfg = self.config
            priors = [
                self.human_prior_fn(
                    h, state.humans_pos[h], self.goals[h], float(self.speeds[h]), cfg
                )
                for h in range(H)
            ]
        idx = list(range(H))
        if self.max_humans is not None and H > self.max_humans:
            dist = np.linalg.norm(np.asarray(state.humans_pos) - state.robot_pos, axis=1)
            idx = sorted(np.argsort(dist, kind="stable")[: self.max_humans].tolist())
        if self._subset is not None and idx != self._subset:
            self.inner.reset()  # the warm start and multipliers belong to other people
        self._subset = idx
        sub = dataclasses.replace(
            state,
            human_priors=[priors[i] for i in idx],
            humans_pos=np.asarray(state.humans_pos)[idx].reshape(-1, 2),
            humans_vel=np.asarray(state.humans_vel)[idx].reshape(-1, 2),
            humans_radius=np.asarray(state.humans_radius)[idx].reshape(-1),
        )
        plan = self.inner.plan(sub)
        humans = list(priors)
        for j, i in enumerate(idx):
            humans[i] = plan.humans[j]
        plan.humans = humans
        plan.diagnostics["planned_humans"] = len(idx)
        return plan


def initial_planning_state(
    scene: Scene,
    config: PlannerConfig,
    human_prior_fn: HumanPriorFn | None = None,
    human_std: float | None = None,
) -> PlanningState:
    """The robot's :class:`PlanningState` at ``t = 0`` of ``scene``, as the closed loop
    builds it (:func:`~ergodic_dso.navigation.simulation.initial_planning_state`), with each
    human predicted by ``human_prior_fn`` when given, for single planning calls
    (``strategy.plan(state)``)."""
    state = sim_initial_state(scene, config, human_std)
    if human_prior_fn is None:
        return state
    goals = scene.goals.detach().cpu().double().numpy()
    speeds = scene.speeds.detach().cpu().double().numpy()
    priors = [
        human_prior_fn(h, state.humans_pos[h], goals[1 + h], float(speeds[1 + h]), config)
        for h in range(scene.n_humans)
    ]
    return dataclasses.replace(state, human_priors=priors)


# --------------------------------------------------------------------------- one run


@dataclass
class EpisodeSpec:
    """One closed-loop episode of the experiments, from plain parameters (those of
    :func:`run_episode`, see there).

    :meth:`from_params` builds it from a flat mapping (a sweep run's params), with every key
    that is not a field collected in :attr:`flat`; :func:`simulate_episode` runs it.
    """

    # what meets what
    scene: str = "bottleneck"
    strategy: str = "dsc-gaussian"
    human: str = "cooperative"
    seed: int = 0
    # the loop and the planner's size
    max_time: float = 6.0
    horizon: int = 12
    n_particles: int = 64
    # options of the scene factory, the robot's prior of the people, the planner, the people
    scene_kwargs: dict | None = None
    prior: dict | None = None
    planner: dict | None = None
    human_kwargs: dict | None = None
    # the experiments' additions: via points of the true people, crowds, start noise
    human_via: list | None = None
    max_humans: int | None = None
    start_noise: float = 0.0
    # torch intra-op threads (None: leave them)
    threads: int | None = 1
    # any other key, routed by name (see :meth:`routed`)
    flat: dict = field(default_factory=dict)

    @classmethod
    def from_params(cls, **params: Any) -> EpisodeSpec:
        """The spec of ``params``: fields by name, anything else into :attr:`flat`."""
        names = {f.name for f in dataclasses.fields(cls)} - {"flat"}
        known = {k: v for k, v in params.items() if k in names}
        return cls(**known, flat={k: v for k, v in params.items() if k not in names})

    def routed(self) -> tuple[dict, dict, dict, dict]:
        """``(scene_kwargs, planner, human_kwargs, simulation)`` options, each flat key
        added by name: a PlannerConfig field, a parameter of the scene factory, a
        SimulationConfig field (not ``max_time``) or ``true_std`` (the human's); anything
        else is a ValueError."""
        scene_kw = dict(self.scene_kwargs or {})
        planner_kw = dict(self.planner or {})
        human_kw = dict(self.human_kwargs or {})
        sim_kw: dict[str, Any] = {}
        scene_params = _scene_params(self.scene)
        for key, value in self.flat.items():
            if key in _PLANNER_FIELDS:
                planner_kw[key] = value
            elif key in scene_params:
                scene_kw[key] = value
            elif key in _SIM_FIELDS and key != "max_time":
                sim_kw[key] = value
            elif key == "true_std":
                human_kw[key] = value
            else:
                raise ValueError(
                    f"run_episode: unknown parameter {key!r}: not a PlannerConfig field, a "
                    f"parameter of scene {self.scene!r} ({', '.join(sorted(scene_params))}), "
                    "a SimulationConfig field or true_std"
                )
        return scene_kw, planner_kw, human_kw, sim_kw

    def make_scene(self, scene_kw: dict) -> Scene:
        """The scene (``seed`` and ``horizon`` by default the spec's), its humans' starts
        jittered by ``start_noise``."""
        scene_kw = dict(scene_kw)
        if "seed" in _scene_params(self.scene):
            scene_kw.setdefault("seed", int(self.seed))
        scene_kw.setdefault("horizon", int(self.horizon))
        sc = make_scene(self.scene, **scene_kw)
        return _jitter(sc, float(self.start_noise), int(self.seed))

    def make_planner(self, planner_kw: dict, scene: Scene) -> PlannerConfig:
        """The PlannerConfig: ``planner_kw``, with ``seed``, ``n_particles``, ``horizon``
        the spec's and ``dt`` the scene's by default."""
        planner_kw = dict(planner_kw)
        planner_kw.setdefault("seed", int(self.seed))
        planner_kw.setdefault("n_particles", int(self.n_particles))
        planner_kw.setdefault("dt", float(scene.dt))
        planner_kw["horizon"] = int(planner_kw.get("horizon", self.horizon))
        return PlannerConfig(**planner_kw)

    def human_vias(self, prior: dict, prior_fn: HumanPriorFn | None, H: int) -> dict:
        """Via points of the true people: ``prior["true_mode"]``'s mode, or ``human_via``
        (one point for everybody, or one per human with ``None`` to skip)."""
        vias: dict[int, np.ndarray] = {}
        if prior.get("true_mode") is not None:
            if prior["kind"] != "mixture":
                raise ValueError("prior.true_mode needs a mixture prior")
            k = int(prior["true_mode"])
            for h in range(H):
                pts = prior_fn.vias[h]  # type: ignore[union-attr]
                if not 0 <= k < len(pts):
                    raise ValueError(f"prior.true_mode must lie in [0, {len(pts) - 1}], got {k}")
                vias[h] = pts[k]
        if self.human_via is not None:
            if vias:
                raise ValueError("give prior.true_mode or human_via, not both")
            human_via = self.human_via
            pts = np.asarray(human_via, dtype=object)
            if pts.ndim == 1 and len(pts) == 2 and all(isinstance(v, (int, float)) for v in pts):
                vias = {h: np.asarray(human_via, dtype=np.float64) for h in range(H)}
            else:
                vias = {
                    h: np.asarray(v, dtype=np.float64)
                    for h, v in enumerate(human_via)
                    if v is not None
                }
        return vias


def _scene_params(name: str) -> set[str]:
    if name not in SCENES:
        raise ValueError(f"unknown scene {name!r}; valid names: {', '.join(sorted(SCENES))}")
    return set(inspect.signature(SCENES[name]).parameters)


def _jitter(scene: Scene, noise: float, seed: int) -> Scene:
    """The scene with every human's start moved by ``N(0, noise^2 I)`` (seeded), kept clear
    of the walls (a draw that lands in a wall is redrawn)."""
    if noise <= 0 or scene.n_humans == 0:
        return scene
    rng = np.random.default_rng(10_000 + int(seed))
    starts = scene.starts.detach().cpu().double().numpy().copy()
    radii = scene.radii.detach().cpu().double().numpy()
    for h in range(1, scene.n_humans + 1):
        for _ in range(100):
            p = starts[h] + rng.normal(0.0, noise, 2)
            pt = torch.as_tensor(p, dtype=scene.walls.dtype)
            if bool(scene.in_bounds(pt)) and float(scene.signed_distance(pt)) >= radii[h]:
                starts[h] = p
                break
    return scene.with_(starts=torch.as_tensor(starts, dtype=scene.walls.dtype))


def _progress(path: np.ndarray, goal: np.ndarray) -> float:
    d0 = float(np.linalg.norm(goal - path[0]))
    if d0 <= 0:
        return 1.0
    return float(1.0 - np.linalg.norm(goal - path[-1]) / d0)


def run_episode(
    scene: str = EpisodeSpec.scene,
    strategy: str = EpisodeSpec.strategy,
    human: str = EpisodeSpec.human,
    **params: Any,
) -> dict[str, Any]:
    """Run one closed-loop episode and return its metrics (the run function of the sweeps).

    Parameters (the fields of :class:`EpisodeSpec`)
    ----------
    scene : a name of :data:`~ergodic_dso.navigation.scenes.SCENES` (``bottleneck``, ``open_room``,
        ``corridor``, ``two_door_room``, ``pillar_room``)
    strategy : ``ptp``, ``tsc``, ``dsc-gaussian``, ``dsc-particle`` or ``ibr``
    human : a name of :data:`~ergodic_dso.navigation.humans.HUMAN_MODELS` (``cooperative``,
        ``social-force``, ``orca`` or ``constant-velocity``)
    seed : int; seeds the particle draws (``PlannerConfig.seed``), the people of
        ``open_room`` (unless ``scene_kwargs`` sets ``seed``) and ``start_noise``
    max_time : float, episode length (s)
    horizon : int, planning horizon (steps, for the robot and a cooperative human)
    n_particles : int, particles per agent of ``dsc-particle`` / ``ibr``
    scene_kwargs : keyword arguments of the scene factory (e.g. ``door_width``,
        ``density``); ``horizon`` defaults to ``horizon``
    prior : the robot's prediction prior of the humans; ``None`` or ``{"kind": "gaussian",
        "std": s}``, or a mixture ``{"kind": "mixture", "offsets": [-1.0, 1.0],
        "weights": [0.5, 0.5]}`` (modes through ``anchor + offset * axis``; see
        :func:`make_human_prior_fn`: ``via``, ``anchor``, ``axis``, ``std``), whose
        ``true_mode`` (an index) sends the true human through that mode's via point
    planner : PlannerConfig fields (``prior_std``, ``collision_probability``, ...)
    human_kwargs : options of the human model (``true_std`` of a cooperative human, or
        PlannerConfig fields for its planner; ``wall_sigma`` of social force, ...)
    human_via : [x, y] or one per human (None to skip), a via point for the true human(s)
    max_humans : int, optional; couple the robot only with its nearest people (crowds)
    start_noise : float, std (m) of a seeded perturbation of the humans' starts
    threads : int, torch intra-op threads for this process (``None`` leaves it alone);
        one is fastest for these small problems on a busy machine
    **flat : any other key is routed by name to the PlannerConfig, the scene factory, the
        SimulationConfig (``goal_tolerance``, ``human_std``) or, for ``true_std``, the
        human model (:meth:`EpisodeSpec.routed`); anything else is a ValueError

    Returns
    -------
    dict: the metrics of :func:`~ergodic_dso.navigation.simulation.episode_summary` (floats), plus
    ``progress`` and ``human_progress`` (fraction of the start-to-goal distance covered at
    the end, robot and first human), ``n_humans``, ``steps`` (planning calls) and
    ``status`` (``"reached"``: everyone at their goal, or ``"timeout"``).
    """
    spec = EpisodeSpec.from_params(scene=scene, strategy=strategy, human=human, **params)
    ensure_compiled()  # no timed plan carries numba's compile or cache load
    return episode_record(simulate_episode(spec))


def episode_record(ep: Episode) -> dict[str, Any]:
    """The flat metrics dict of :func:`run_episode` for an episode."""
    sc = ep.scene
    H = sc.n_humans
    goals = sc.goals.detach().cpu().double().numpy()
    out: dict[str, Any] = {k: float(v) for k, v in ep.metrics.items()}
    out["progress"] = _progress(ep.robot_path, goals[0])
    out["human_progress"] = (
        _progress(ep.human_paths[0], goals[1]) if H and ep.human_paths.size else math.nan
    )
    out["n_humans"] = float(H)
    out["steps"] = float(len(ep.plans))
    out["status"] = ep.status
    return out


def simulate_episode(spec: EpisodeSpec | None = None, /, **params: Any) -> Episode:
    """Build and run one closed-loop episode; returns the
    :class:`~ergodic_dso.navigation.records.Episode` (with its plans, for figures).

    Takes an :class:`EpisodeSpec` or the parameters of :func:`run_episode` (which returns
    the metrics instead).
    """
    if spec is None:
        spec = EpisodeSpec.from_params(**params)
    elif params:
        raise TypeError("simulate_episode takes an EpisodeSpec or parameters, not both")
    if spec.threads is not None:
        torch.set_num_threads(int(spec.threads))
    scene_kw, planner_kw, human_kw, sim_kw = spec.routed()
    sc = spec.make_scene(scene_kw)
    cfg = spec.make_planner(planner_kw, sc)

    prior = _check_prior(spec.prior)
    prior_fn = make_human_prior_fn(prior, sc)
    goals = sc.goals[1:].detach().cpu().double().numpy()
    speeds = sc.speeds.detach().cpu().double().numpy()
    inner = make_strategy(spec.strategy, cfg)
    strat = ExperimentStrategy(inner, goals, speeds[1:], prior_fn, spec.max_humans)

    vias = spec.human_vias(prior, prior_fn, sc.n_humans)
    speed = float(human_kw.pop("robot_speed", speeds[0]))
    model = make_human_model(spec.human, planner=cfg, robot_speed=speed, **human_kw)
    if vias:
        model = ViaPointHuman(model, vias)
    sim = SimulationConfig(max_time=float(spec.max_time), **sim_kw)
    return simulate(sc, strat, model, sim)


# --------------------------------------------------------------------------- reports


def markdown_table(
    records: Any,
    by: Sequence[str],
    metrics: Sequence[str],
    digits: int = 2,
) -> str:
    """A Markdown table of ``mean ± std`` (over the ok runs of each group) per metric
    (just the value for a group of one run).

    ``records`` is anything :func:`~ergodic_dso.studies.sweep.aggregate` takes (records, a sweep
    result or its directory); ``by`` names params (dotted for nested ones). A metric's
    non-finite values (a time to goal never reached) are left out of its mean; the count
    of finite values is shown when it is not the group's ``n``.
    """
    from ergodic_dso.studies.sweep import aggregate

    rows = aggregate(records, by, metrics)
    head = [*by, "n", *metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r[b]) for b in by] + [str(r["n"])]
        for m in metrics:
            mean, std, n = r[f"{m}_mean"], r[f"{m}_std"], r[f"{m}_n"]
            if n == 0:
                cells.append("n/a")
                continue
            cell = f"{mean:.{digits}f}" if r["n"] == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"
            if n != r["n"]:
                cell += f" ({n} finite)"
            cells.append(cell)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
