"""The paper's bottleneck case study (section II): every strategy in closed loop against a
human model, with the summary, the episode records and the figures.

``run_case_study(out)`` is what ``ergodic-dso case-study --out DIR`` runs.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ergodic_dso.navigation.metrics import EPISODE_KEYS, plan_motion_checks
from ergodic_dso.navigation.records import Episode, Plan
from ergodic_dso.navigation.scenes import Scene, bottleneck
from ergodic_dso.navigation.simulation import (
    SimulationConfig,
    initial_planning_state,
    simulate,
)
from ergodic_dso.navigation.strategies import PlannerConfig, make_strategy
from ergodic_dso.solvers import compile_kernels
from ergodic_dso.studies._json import to_jsonable

__all__ = ["CASE_STUDY_STRATEGIES", "initial_plans", "run_case_study", "to_jsonable"]

CASE_STUDY_STRATEGIES = ("ptp", "tsc", "dsc-gaussian", "dsc-particle")
# The robot's episode metrics (less two that the summary leaves out), the pacing mismatch
# and the planning times.
SUMMARY_KEYS = (
    *(k for k in EPISODE_KEYS if k not in ("reached_goal", "freezing_time")),
    "pacing_mismatch",
    "plan_time_mean",
    "plan_time_max",
)


def initial_plans(
    scene: Scene, strategies: Sequence[str], planner: PlannerConfig
) -> dict[str, Plan]:
    """One planning call of each strategy from the scene's start (the paper's Figure 2)."""
    return {
        name: make_strategy(name, planner).plan(initial_planning_state(scene, planner))
        for name in strategies
    }


def plan_means(plans: Sequence[Plan]) -> tuple[np.ndarray, np.ndarray]:
    """The planned robot intents ``(P, T, 2)`` and predicted people's intents ``(P, H, T, 2)``
    of ``plans``, float64."""
    robot = np.stack([p.robot.mean().detach().double().numpy() for p in plans])
    humans = np.stack(
        [np.stack([h.mean().detach().double().numpy() for h in p.humans]) for p in plans]
    )
    return robot, humans


def plan_checks(ep: Episode, dt: float) -> dict[str, float]:
    """:func:`~ergodic_dso.navigation.metrics.plan_motion_checks` over every plan of ``ep``:
    the largest planned speeds of the robot and of the predicted people, each plan's first
    step from where the agent stood, and the closest the two intents come between steps."""
    plans = ep.plans
    if not plans or not plans[0].humans:
        return {}
    k = len(plans)
    robot, humans = plan_means(plans)
    return plan_motion_checks(
        ep.robot_path[:k], robot, ep.human_paths[:, :k].transpose(1, 0, 2), humans, dt
    )


def _save_episode(ep: Episode, path: Path) -> None:
    """``path.npz`` with the trajectories and per-step predictions, ``path.json`` with the
    metrics and the per-step solver diagnostics."""
    path.parent.mkdir(parents=True, exist_ok=True)
    plans = ep.plans
    robot_mean, human_mean = plan_means(plans)
    arrays = {
        "times": ep.times,
        "robot_path": ep.robot_path,
        "human_paths": ep.human_paths,
        "robot_plan_mean": robot_mean,
        "robot_plan_flex": np.stack(
            [p.robot.flexibility().detach().double().numpy() for p in plans]
        ),
        "human_pred_mean": human_mean,
        "human_pred_flex": np.stack(
            [np.stack([h.flexibility().detach().double().numpy() for h in p.humans]) for p in plans]
        ),
        "commands": np.stack([p.command for p in plans]),
    }
    if ep.human_flex is not None:
        arrays["human_flex"] = ep.human_flex
    np.savez_compressed(path.with_suffix(".npz"), **arrays)
    meta = {
        "strategy": ep.strategy,
        "human_model": ep.human_model,
        "status": ep.status,
        "metrics": ep.metrics,
        "diagnostics": [p.diagnostics for p in plans],
    }
    path.with_suffix(".json").write_text(json.dumps(to_jsonable(meta), indent=1))


def run_case_study(
    out: str | Path,
    strategies: Sequence[str] = CASE_STUDY_STRATEGIES,
    human_models: Sequence[str] = ("cooperative",),
    scene: Scene | None = None,
    planner: PlannerConfig | None = None,
    sim: SimulationConfig | None = None,
    figures: bool = True,
    animation: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Run every strategy against every human model and write the results.

    Writes ``out/summary.json`` (keyed by strategy; with several human models, the first
    model's metrics at the top level and all of them under ``"by_human_model"``),
    ``out/episodes/<strategy>__<human>.{npz,json}`` and the figures ``fig1_preferences.png``,
    ``fig2_strategies.png``, ``fig_intents.png`` (the planned intents' lateral offsets and
    spreads at the door), ``fig3_evolution.png``, ``fig3_evolution.gif``,
    ``metrics.png`` and ``flexibility.png``.

    Returns the summary dict.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene = scene or bottleneck()
    planner = planner or PlannerConfig(dt=scene.dt, horizon=scene.horizon)
    sim = sim or SimulationConfig()
    torch.set_num_threads(1)  # small problems: one thread is faster here
    # compiled before the episodes, so that no planning call's time includes it
    compile_seconds = compile_kernels()
    summary: dict[str, Any] = {}
    by_model: dict[str, dict[str, Any]] = {}
    episodes: dict[str, Episode] = {}
    jobs = [(s, h) for h in human_models for s in strategies]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(jobs, desc="case study", unit="episode")
    t0 = time.perf_counter()
    for name, model in jobs:
        if bar is not None:
            bar.set_postfix(strategy=name, human=model)
        try:
            ep = simulate(scene, name, model, sim, planner)
            metrics = {k: ep.metrics.get(k, float("nan")) for k in SUMMARY_KEYS}
            metrics.update({k: v for k, v in ep.metrics.items() if k not in metrics})
            metrics.update(plan_checks(ep, planner.dt))
            metrics["status"] = ep.status
            _save_episode(ep, out / "episodes" / f"{name}__{model}")
            if model == human_models[0]:
                episodes[name] = ep
        except Exception as exc:  # a failing strategy is recorded, the others go on
            metrics = {"status": f"failed: {type(exc).__name__}: {exc}"}
        by_model.setdefault(model, {})[name] = metrics
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    for name in strategies:
        summary[name] = by_model[human_models[0]][name]
    if len(human_models) > 1:
        summary["by_human_model"] = by_model
    summary["_meta"] = {
        "scene": scene.name,
        "human_models": list(human_models),
        "dt": planner.dt,
        "horizon": planner.horizon,
        "seconds": time.perf_counter() - t0,
        "compile_seconds": compile_seconds,
        "planner": {
            k: (str(v) if isinstance(v, torch.dtype) else v) for k, v in vars(planner).items()
        },
    }
    (out / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=1))
    if figures:
        _figures(out, scene, planner, strategies, episodes, summary, animation)
    return summary


def _figures(
    out: Path,
    scene: Scene,
    planner: PlannerConfig,
    strategies: Sequence[str],
    episodes: dict[str, Episode],
    summary: dict[str, Any],
    animation: bool,
) -> None:
    from ergodic_dso.studies import plotting

    plans = initial_plans(
        scene,
        [s for s in ("ptp", "tsc", "dsc-gaussian") if s in strategies] or list(strategies)[:3],
        planner,
    )
    first = next(iter(plans.values()))
    plotting.figure_preferences(
        {"robot": first.robot, "human": first.humans[0]}, scene, path=out / "fig1_preferences.png"
    )
    plotting.figure_strategies(plans, scene, path=out / "fig2_strategies.png")
    plotting.figure_intents(
        plans, planner.dt, scene.starts, door_x=0.0, path=out / "fig_intents.png"
    )
    dsc = episodes.get("dsc-gaussian") or next(iter(episodes.values()), None)
    if dsc is not None:
        plotting.figure_evolution(dsc, path=out / "fig3_evolution.png")
        if animation:
            plotting.animate_episode(dsc, out / "fig3_evolution.gif")
    table = {k: v for k, v in summary.items() if k in strategies and "time_to_goal" in v}
    if table:
        plotting.figure_metrics(table, path=out / "metrics.png")
    if episodes:
        plotting.figure_flexibility(episodes, path=out / "flexibility.png")
