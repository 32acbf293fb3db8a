"""The experiments' run function, its prior and crowd wrappers, and the sweep configs."""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.navigation.humans import HumanModel, ViaPointHuman, WorldState
from ergodic_dso.navigation.metrics import EPISODE_KEYS
from ergodic_dso.navigation.scenes import make_scene
from ergodic_dso.navigation.strategies import PlannerConfig, make_strategy
from ergodic_dso.studies.episodes import (
    EpisodeSpec,
    ExperimentStrategy,
    initial_planning_state,
    make_human_prior_fn,
    run_episode,
    simulate_episode,
    via_point_intent,
    via_point_prior,
)
from ergodic_dso.studies.sweep import expand_config, resolve_run_fn

EXPERIMENTS = Path(__file__).resolve().parents[2] / "experiments"
EXTRA_KEYS = ("progress", "human_progress", "n_humans", "steps", "status", "plan_time_mean")
TINY = dict(max_time=0.6, horizon=4, n_particles=16)
TWO_DOORS = dict(
    robot_start=[-3.0, -1.5],
    robot_goal=[3.0, -1.5],
    human_start=[3.0, 0.0],
    human_goal=[-3.0, 0.0],
)


def _check_metrics(m: dict) -> None:
    for k in EPISODE_KEYS + EXTRA_KEYS:
        assert k in m, k
    for k, v in m.items():
        if k != "status":
            assert isinstance(v, float), (k, v)
    assert m["status"] in ("reached", "timeout")
    assert m["steps"] == 3.0


# --------------------------------------------------------------------------- run_episode


def test_run_episode_bottleneck_returns_metrics():
    m = run_episode("bottleneck", "tsc", "cooperative", **TINY)
    _check_metrics(m)
    assert m["n_humans"] == 1.0
    assert 0.0 < m["progress"] < 1.0
    assert m["min_separation"] > 0


def test_run_episode_compiles_the_kernels_once_before_its_first_plan(monkeypatch):
    """The sweeps' episode runner compiles (or loads) the solvers' kernels before the first
    episode of a process, so that its first timed plan does not carry them; not again."""
    from ergodic_dso.solvers import _compile

    calls = []
    monkeypatch.setattr(_compile, "compile_kernels", lambda: calls.append(1) or 0.0)
    monkeypatch.setattr(_compile, "_COMPILED", False)
    for _ in range(2):
        _check_metrics(run_episode("bottleneck", "tsc", "cooperative", **TINY))
    assert calls == [1]


@pytest.mark.parametrize("strategy", ["dsc-particle", "dsc-gaussian"])
def test_run_episode_mixture_prior(strategy):
    prior = {"kind": "mixture", "via": "doors", "weights": [0.7, 0.3], "true_mode": 0}
    m = run_episode("two_door_room", strategy, "orca", scene_kwargs=TWO_DOORS, prior=prior, **TINY)
    _check_metrics(m)


@pytest.mark.parametrize(
    "strategy, kind",
    [
        # dsc-particle samples the mixture: particles from both modes, apart laterally (the
        # prior alone has a lateral variance of 0.09 + 0.02 t)
        ("dsc-particle", ParticlePreference),
        # ptp moment-matches it: one Gaussian, as wide as the two modes apart
        ("ptp", GaussianPreference),
    ],
)
def test_mixture_prior_reaches_the_strategies(strategy, kind):
    prior = {"kind": "mixture", "offsets": [-1.5, 1.5], "axis": [0.0, 1.0]}
    ep = simulate_episode(
        scene="two_door_room",
        strategy=strategy,
        human="constant-velocity",
        scene_kwargs=TWO_DOORS,
        prior=prior,
        **TINY,
    )
    pred = ep.plans[0].humans[0]
    assert isinstance(pred, kind)
    if kind is ParticlePreference:
        lateral = pred.particles[-1, :, 1].var()
    else:
        lateral = pred.covariance()[-1, 1, 1]
    assert float(lateral) > 0.2


def test_flat_params_are_routed():
    ep = simulate_episode(
        scene="bottleneck",
        strategy="ptp",
        human="constant-velocity",
        door_width=1.2,
        prior_std=0.2,
        goal_tolerance=0.3,
        **TINY,
    )
    assert ep.scene.doors[0].width == pytest.approx(1.2)
    assert ep.plans[0].diagnostics["planned_humans"] == 1
    with pytest.raises(ValueError, match="unknown parameter 'door_wdith'"):
        run_episode("bottleneck", "ptp", "constant-velocity", door_wdith=1.2, **TINY)


def test_episode_spec_from_flat_params():
    spec = EpisodeSpec.from_params(scene="bottleneck", horizon=5, door_width=1.2, true_std=0.4)
    assert (spec.scene, spec.horizon, spec.strategy) == ("bottleneck", 5, "dsc-gaussian")
    assert spec.flat == {"door_width": 1.2, "true_std": 0.4}
    scene_kw, planner_kw, human_kw, sim_kw = spec.routed()
    assert scene_kw == {"door_width": 1.2} and human_kw == {"true_std": 0.4}
    assert planner_kw == {} and sim_kw == {}
    a = simulate_episode(EpisodeSpec.from_params(strategy="ptp", human="constant-velocity", **TINY))
    b = simulate_episode(strategy="ptp", human="constant-velocity", **TINY)
    np.testing.assert_array_equal(a.robot_path, b.robot_path)
    with pytest.raises(TypeError, match="not both"):
        simulate_episode(EpisodeSpec(), strategy="ptp")


@pytest.mark.parametrize(
    "prior, match",
    [
        ({"kind": "spline"}, "prior.kind"),
        ({"kind": "mixture"}, "offsets"),
        ({"kind": "mixture", "offsets": [-1, 1], "weights": [1.0]}, "weights"),
        ({"kind": "mixture", "offsets": [-1, 1], "via": "doors"}, "not both"),
        ({"kind": "mixture", "offsets": [-1, 1], "true_mode": 2}, "true_mode"),
        ({"kind": "gaussian", "true_mode": 0}, "true_mode"),
        ({"kind": "gaussian", "colour": 1}, "unknown prior key"),
    ],
)
def test_bad_priors_raise(prior, match):
    with pytest.raises(ValueError, match=match):
        run_episode("bottleneck", "ptp", "constant-velocity", prior=prior, **TINY)


def test_start_noise_is_seeded():
    kw = dict(scene="bottleneck", strategy="ptp", human="constant-velocity", start_noise=0.2)
    a = simulate_episode(seed=3, **kw, **TINY).human_paths[0, 0]
    b = simulate_episode(seed=3, **kw, **TINY).human_paths[0, 0]
    c = simulate_episode(seed=4, **kw, **TINY).human_paths[0, 0]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c) and not np.allclose(a, [5.0, 0.0])


# --------------------------------------------------------------------------- priors


def test_via_point_intent_goes_through_the_via_at_speed():
    x = via_point_intent([3.0, 0.0], [0.0, 1.5], [-3.0, 0.0], speed=1.0, dt=0.2, T=40)
    assert x.shape == (40, 2)
    steps = np.linalg.norm(np.diff(np.vstack([[3.0, 0.0], x]), axis=0), axis=1)
    legs = 2 * math.hypot(3.0, 1.5)
    n_moving = int(legs // 0.2)
    np.testing.assert_allclose(
        steps[: n_moving - 1][steps[: n_moving - 1] > 0].min(), 0.2, atol=0.03
    )
    assert np.min(np.linalg.norm(x - [0.0, 1.5], axis=1)) < 0.1
    np.testing.assert_allclose(x[-1], [-3.0, 0.0], atol=1e-12)
    # a via point behind the agent is skipped: the straight line
    y = via_point_intent([-1.0, 0.0], [0.0, 1.5], [-3.0, 0.0], speed=1.0, dt=0.2, T=5)
    np.testing.assert_allclose(y[:, 1], 0.0, atol=1e-12)


def test_via_point_prior_is_a_mixture_with_the_open_space_spread():
    cfg = PlannerConfig(horizon=8, prior_std=0.25)
    mix = via_point_prior([3.0, 0.0], [-3.0, 0.0], 1.2, cfg, [[0.0, -1.5], [0.0, 1.5]], [0.8, 0.2])
    assert isinstance(mix, GaussianMixturePreference)
    assert (mix.T, mix.K, mix.d) == (8, 2, 2)
    c = mix.components()
    np.testing.assert_allclose(c.log_weights.exp()[0].numpy(), [0.8, 0.2])
    assert float(c.means[-1, 0, 1]) < -0.5 < 0.5 < float(c.means[-1, 1, 1])
    np.testing.assert_allclose(float(c.cov[0, 0, 0, 0]), 0.25**2 + 0.02 * 0.2)
    # the moment-matched Gaussian puts the mean between the modes, 0.8 of the way down
    g = mix.moment_matched()
    np.testing.assert_allclose(float(g.mean()[-1, 1]), 0.6 * float(c.means[-1, 0, 1]), rtol=1e-9)


def test_offsets_are_lateral_to_the_start_goal_line():
    scene = make_scene("pillar_room")  # person from (5, 0) to (-5, 0): its left is -y
    fn = make_human_prior_fn({"kind": "mixture", "offsets": [-1.0, 2.0]}, scene)
    np.testing.assert_allclose(fn.vias[0], [[0.0, 1.0], [0.0, -2.0]], atol=1e-12)
    fn = make_human_prior_fn({"kind": "mixture", "via": "doors"}, scene)
    np.testing.assert_allclose(fn.vias[0][:, 0], 0.0)
    assert make_human_prior_fn(None, scene) is None
    g = make_human_prior_fn({"kind": "gaussian", "std": 0.5}, scene)
    p = g(0, np.array([5.0, 0.0]), np.array([-5.0, 0.0]), 1.2, PlannerConfig(horizon=3))
    np.testing.assert_allclose(float(p.covariance()[0, 0, 0]), 0.25 + 0.02 * 0.2)


# --------------------------------------------------------------------------- wrappers


def test_experiment_strategy_plans_with_the_nearest_people():
    scene = make_scene("open_room", n_humans=5, seed=1, horizon=4)
    cfg = PlannerConfig(horizon=4, max_outer=2, max_inner=5)
    state = initial_planning_state(scene, cfg)
    goals, speeds = scene.goals[1:].numpy(), scene.speeds[1:].numpy()
    strat = ExperimentStrategy(make_strategy("tsc", cfg), goals, speeds, max_humans=2)
    plan = strat.plan(state)
    assert len(plan.humans) == 5
    assert plan.diagnostics["planned_humans"] == 2
    d = np.linalg.norm(state.humans_pos - state.robot_pos, axis=1)
    far = int(np.argmax(d))
    # a person left out of the problem is predicted by its prior
    torch.testing.assert_close(plan.humans[far].mean(), state.human_priors[far].mean())
    with pytest.raises(ValueError, match="max_humans"):
        ExperimentStrategy(make_strategy("tsc", cfg), goals, speeds, max_humans=0)


class _GoalSeeker(HumanModel):
    """Walks straight at its goal at its preferred speed; records the goals it was given."""

    name = "goal-seeker"

    def __init__(self):
        self.goals = []

    def step(self, state: WorldState) -> np.ndarray:
        self.goals.append(state.humans_goal.copy())
        d = state.humans_goal - state.humans_pos
        n = np.linalg.norm(d, axis=1, keepdims=True)
        return np.where(n > 1e-9, d / np.maximum(n, 1e-9), 0.0) * state.humans_speed[:, None]


def test_via_point_human_switches_to_the_goal_after_the_via():
    base = _GoalSeeker()
    model = ViaPointHuman(base, {0: [0.0, 1.5]})
    kw = dict(
        t=0.0,
        dt=0.2,
        humans_vel=np.zeros((1, 2)),
        humans_goal=[[-3.0, 0.0]],
        humans_speed=[1.0],
        humans_radius=[0.3],
        robot_pos=[-3.0, -1.5],
        robot_vel=[0.0, 0.0],
        robot_radius=0.3,
        walls=np.zeros((0, 2, 2)),
    )
    model.reset(WorldState(humans_pos=[[3.0, 0.0]], **kw))
    model.step(WorldState(humans_pos=[[3.0, 0.0]], **kw))
    np.testing.assert_allclose(base.goals[-1][0], [0.0, 1.5])
    model.step(WorldState(humans_pos=[[-0.3, 1.4]], **kw))  # past the via point
    np.testing.assert_allclose(base.goals[-1][0], [-3.0, 0.0])
    model.step(WorldState(humans_pos=[[0.5, 1.0]], **kw))  # stays switched
    np.testing.assert_allclose(base.goals[-1][0], [-3.0, 0.0])


# --------------------------------------------------------------------------- configs


@pytest.mark.parametrize(
    "name, n_runs", [("multimodal", 24), ("door_width", 16), ("crowd_density", 24)]
)
def test_experiment_configs_expand_and_resolve(name, n_runs):
    path = EXPERIMENTS / f"{name}.yaml"
    runs = expand_config(path)
    assert len(runs) == n_runs
    fn = resolve_run_fn("ergodic_dso.studies.episodes:run_episode")
    assert fn is run_episode
    sig = inspect.signature(fn)
    for run in runs:
        sig.bind(**{k: v for k, v in run.items() if k != "run_id"})
    strategies = {r["strategy"] for r in runs}
    assert strategies == {"ptp", "tsc", "dsc-gaussian", "dsc-particle"}


@pytest.mark.parametrize("max_time", [-5.0, 0.0, float("nan"), float("inf")])
def test_a_run_that_cannot_run_is_refused(max_time):
    """An episode of no time is an error (a sweep records it as failed), not an empty "ok"."""
    with pytest.raises(ValueError, match="max_time"):
        run_episode("bottleneck", "ptp", "constant-velocity", max_time=max_time)
