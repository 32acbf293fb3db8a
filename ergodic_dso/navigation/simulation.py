"""Receding-horizon closed loop: the robot plans, executes one speed-limited step, the
humans move by their model, and the next plan is warm-started from the last one.

The robot's prediction of each human is the human's open-space prior from its *current*
position to its goal at its preferred speed (DESIGN.md, section 3: a perfect prior, an
imperfect model of how the prior changes during the interaction).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ergodic_dso.navigation import metrics as M
from ergodic_dso.navigation.humans import HumanModel, WorldState, make_human_model
from ergodic_dso.navigation.records import Episode
from ergodic_dso.navigation.scenes import Scene
from ergodic_dso.navigation.strategies import (
    GaussianDSC,
    PlannerConfig,
    PlanningState,
    Strategy,
    make_strategy,
    straight_line_prior,
)

__all__ = ["Cooperative", "SimulationConfig", "simulate"]


class Cooperative(HumanModel):
    """A cooperative human: solves the same Gaussian distribution space coupling from its own
    point of view, with its own true flexibility, and walks to the first step of its intent.

    The human assumes the robot follows the robot's open-space prior (it does not see the
    robot's plan), plans both preferences jointly with the same planner as the robot's
    ``dsc-gaussian`` (motions, passing sides, warm starts), with speed limits of 1.5 times
    each agent's preferred speed, and executes its own intent. Its realised flexibility is
    the trace of its planned covariance at the first step (:attr:`last_flexibility`).

    Parameters
    ----------
    config : PlannerConfig, the human's planner settings (horizon, bounds)
    true_std : float, optional, the human's own open-space spread (default the config's)
    """

    name = "cooperative"

    def __init__(
        self,
        config: PlannerConfig | None = None,
        true_std: float | None = None,
        robot_speed: float = 1.0,
    ) -> None:
        self.config = config or PlannerConfig()
        self.true_std = true_std
        self.robot_speed = robot_speed
        self._planner = GaussianDSC(self.config)
        self.last_flexibility: np.ndarray | None = None
        self.last_plan = None

    def reset(self, state: WorldState) -> None:
        self._planner.reset()
        self.last_flexibility = None
        self.last_plan = None

    def step(self, state: WorldState) -> np.ndarray:
        cfg = self.config
        H = state.n_humans
        if H == 0:
            return np.zeros((0, 2))
        robot_goal = state.extra.get("robot_goal") if hasattr(state, "extra") else None
        robot_goal = (
            state.robot_pos + state.robot_vel * cfg.horizon * cfg.dt
            if robot_goal is None
            else robot_goal
        )
        priors = [
            straight_line_prior(
                state.humans_pos[h],
                state.humans_goal[h],
                float(state.humans_speed[h]),
                cfg,
                std=self.true_std,
            )
            for h in range(H)
        ]
        robot_speed = max(self.robot_speed, 1e-3)
        view = PlanningState(
            t=state.t,
            robot_pos=np.asarray(state.robot_pos, dtype=np.float64),
            robot_vel=np.asarray(state.robot_vel, dtype=np.float64),
            robot_goal=np.asarray(robot_goal, dtype=np.float64),
            robot_speed=robot_speed,
            robot_radius=float(state.robot_radius),
            humans_pos=np.asarray(state.humans_pos, dtype=np.float64),
            humans_vel=np.asarray(state.humans_vel, dtype=np.float64),
            human_priors=priors,
            humans_radius=np.asarray(state.humans_radius, dtype=np.float64),
            walls=state.walls,
            speed_limit=1.5 * robot_speed,
            humans_speed_limit=1.5 * np.asarray(state.humans_speed, dtype=np.float64),
        )
        plan = self._planner.plan(view)
        vel = np.zeros((H, 2))
        flex = np.zeros(H)
        for h in range(H):
            p = plan.humans[h]
            target = p.mean()[0].detach().double().numpy()
            v = (target - state.humans_pos[h]) / cfg.dt
            limit = float(view.humans_speed_limit[h])
            s = float(np.linalg.norm(v))
            vel[h] = v if s <= limit else v * limit / s
            flex[h] = float(p.flexibility()[0])
        self.last_flexibility = flex
        self.last_plan = plan
        return vel


@dataclass
class SimulationConfig:
    """Closed-loop settings.

    Attributes
    ----------
    max_time : float, stop after this many seconds (s)
    goal_tolerance : float, an agent within this distance of its goal has arrived (m)
    human_std : float, optional, the spread the robot assumes for the humans' priors
    """

    max_time: float = 20.0
    goal_tolerance: float = 0.2
    human_std: float | None = None


def _human_model(
    name: str | HumanModel, planner: PlannerConfig, robot_speed: float, **kwargs: Any
) -> HumanModel:
    if isinstance(name, HumanModel):
        return name
    if name == "cooperative":
        cfg = replace(planner, **{k: v for k, v in kwargs.items() if hasattr(planner, k)})
        return Cooperative(cfg, true_std=kwargs.get("true_std"), robot_speed=robot_speed)
    return make_human_model(name, **kwargs)


def simulate(
    scene: Scene,
    strategy: str | Strategy,
    human_model: str | HumanModel = "cooperative",
    config: SimulationConfig | None = None,
    planner: PlannerConfig | None = None,
    human_kwargs: dict | None = None,
    progress: bool = False,
) -> Episode:
    """Run one closed-loop episode.

    Parameters
    ----------
    scene : Scene (agent 0 the robot, agents 1.. humans)
    strategy : a strategy name (see
        :data:`~ergodic_dso.navigation.strategies.STRATEGIES`) or instance
    human_model : "cooperative", "social-force", "orca", "constant-velocity" or an instance
    config : SimulationConfig
    planner : PlannerConfig for the robot (and a cooperative human); ``dt`` and ``horizon``
        default to the scene's
    human_kwargs : options of the human model (e.g. ``true_std`` of a cooperative human)
    progress : show a progress bar

    Returns
    -------
    Episode with the per-step record of states, plans and predictions, and its metrics.
    """
    config = config or SimulationConfig()
    planner = planner or PlannerConfig(dt=scene.dt, horizon=scene.horizon)
    if isinstance(strategy, str):
        strategy = make_strategy(strategy, planner)
    strategy.reset()
    dt = strategy.config.dt
    starts = scene.starts.detach().cpu().double().numpy()
    goals = scene.goals.detach().cpu().double().numpy()
    radii = scene.radii.detach().cpu().double().numpy()
    speeds = scene.speeds.detach().cpu().double().numpy()
    limits = scene.speed_limits.detach().cpu().double().numpy()
    walls = scene.walls.detach().cpu().double().numpy()
    H = scene.n_humans
    model = _human_model(human_model, strategy.config, float(speeds[0]), **(human_kwargs or {}))
    robot = starts[0].copy()
    robot_vel = np.zeros(2)
    humans = starts[1:].copy()
    humans_vel = np.zeros((H, 2))
    times, rpath, hpath, plans, hflex = [0.0], [robot.copy()], [humans.copy()], [], []
    n_steps = int(round(config.max_time / dt))

    def world(t: float) -> WorldState:
        ws = WorldState(
            t=t,
            dt=dt,
            humans_pos=humans,
            humans_vel=humans_vel,
            humans_goal=goals[1:],
            humans_speed=speeds[1:],
            humans_radius=radii[1:],
            robot_pos=robot,
            robot_vel=robot_vel,
            robot_radius=float(radii[0]),
            walls=walls,
        )
        ws.extra = {"robot_goal": goals[0]}
        return ws

    model.reset(world(0.0))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_steps, desc=f"{strategy.name} vs {model.name}", leave=False)
    status = "timeout"
    for k in range(n_steps):
        t = k * dt
        priors = [
            straight_line_prior(
                humans[h], goals[1 + h], float(speeds[1 + h]), strategy.config, std=config.human_std
            )
            for h in range(H)
        ]
        state = PlanningState(
            t=t,
            robot_pos=robot.copy(),
            robot_vel=robot_vel.copy(),
            robot_goal=goals[0],
            robot_speed=float(speeds[0]),
            robot_radius=float(radii[0]),
            humans_pos=humans.copy(),
            humans_vel=humans_vel.copy(),
            human_priors=priors,
            humans_radius=radii[1:],
            walls=walls,
            speed_limit=float(limits[0]),
            humans_speed_limit=limits[1:],
        )
        if np.linalg.norm(robot - goals[0]) <= config.goal_tolerance:
            # Arrived: stay put (a plan is still recorded for the predictions).
            plan = strategy.plan(state)
            plan.command = np.zeros(2)
        else:
            plan = strategy.plan(state)
        plans.append(plan)
        new_vel = model.step(world(t)) if H else np.zeros((0, 2))
        flex = getattr(model, "last_flexibility", None)
        hflex.append(np.full(H, np.nan) if flex is None else np.asarray(flex, dtype=float))
        robot_vel = np.asarray(plan.command, dtype=float)
        robot = robot + robot_vel * dt
        humans_vel = np.asarray(new_vel, dtype=float).reshape(H, 2)
        humans = humans + humans_vel * dt
        times.append((k + 1) * dt)
        rpath.append(robot.copy())
        hpath.append(humans.copy())
        if bar is not None:
            bar.update(1)
        arrived = np.linalg.norm(robot - goals[0]) <= config.goal_tolerance and all(
            np.linalg.norm(humans[h] - goals[1 + h]) <= config.goal_tolerance for h in range(H)
        )
        if arrived:
            status = "reached"
            break
    if bar is not None:
        bar.close()
    ep = Episode(
        scene=scene,
        strategy=strategy.name,
        human_model=model.name,
        times=np.array(times),
        robot_path=np.array(rpath),
        human_paths=np.stack(hpath, 1) if H else np.zeros((0, 0, 2)),
        plans=plans,
        human_flex=_flex_record(hflex, H),
        status=status,
    )
    ep.metrics = episode_summary(ep, config)
    return ep


def _flex_record(hflex: list[np.ndarray], H: int) -> np.ndarray | None:
    """Realised human flexibility ``(H, K)``: one entry per plan, NaN at the final state."""
    if not H or not hflex:
        return None
    return np.concatenate([np.stack(hflex, 1), np.full((H, 1), np.nan)], 1)


def episode_summary(ep: Episode, config: SimulationConfig | None = None) -> dict[str, float]:
    """The metrics of DESIGN.md section 3 for the robot, plus planning times and the
    pacing-mismatch index (predicted vs realised human speed and flexibility, first human).
    """
    config = config or SimulationConfig()
    scene = ep.scene
    kw: dict[str, Any] = {}
    if ep.plans and ep.human_paths.size:
        K = len(ep.plans)
        dt = float(ep.times[1] - ep.times[0])
        pred_pos = np.stack([p.humans[0].mean()[0].detach().double().numpy() for p in ep.plans])
        pred_flex = np.array([float(p.humans[0].flexibility()[0]) for p in ep.plans])
        now = ep.human_paths[0, :K]
        real = ep.human_paths[0, 1 : K + 1]
        pred_speed = np.linalg.norm(pred_pos - now, axis=-1) / dt
        real_speed = np.linalg.norm(real - now, axis=-1) / dt
        # One-step-ahead predictions, aligned with the realised path (index 0: the start).
        pred_path = np.concatenate([ep.human_paths[0, :1], pred_pos])[None]
        if ep.human_paths.shape[0] > 1:
            pred_path = np.concatenate([pred_path, ep.human_paths[1:, : K + 1]])
        kw.update(
            predicted_human_paths=pred_path, predicted_speed=pred_speed, realised_speed=real_speed
        )
        if ep.human_flex is not None and np.all(np.isfinite(ep.human_flex[0, :K])):
            kw.update(predicted_flex=pred_flex, realised_flex=ep.human_flex[0, :K])
        else:
            # No realised flexibility (a non-planning human): compare with the prior's.
            kw.update(predicted_flex=pred_flex, realised_flex=pred_flex)
        if float(np.mean(real_speed)) <= 0:
            for key in ("predicted_speed", "realised_speed", "predicted_flex", "realised_flex"):
                kw.pop(key, None)
    out = M.episode_metrics(
        ep.times, ep.robot_path, ep.human_paths, scene, goal_tol=config.goal_tolerance, **kw
    )
    secs = [p.diagnostics.get("seconds", np.nan) for p in ep.plans]
    out["plan_time_mean"] = float(np.mean(secs)) if secs else float("nan")
    out["plan_time_max"] = float(np.max(secs)) if secs else float("nan")
    out["plan_time_median"] = float(np.median(secs)) if secs else float("nan")
    viol = [p.diagnostics.get("max_violation", np.nan) for p in ep.plans]
    out["max_plan_violation"] = float(np.nanmax(viol)) if viol else float("nan")
    bad = sum(p.diagnostics.get("status") not in ("converged", "unconstrained") for p in ep.plans)
    out["unconverged_plans"] = float(bad)
    out.setdefault("pacing_mismatch", float("nan"))
    out["reached"] = float(ep.status == "reached")
    return out
