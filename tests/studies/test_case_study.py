"""Strategies, the closed loop and the case-study command on small settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ergodic_dso.navigation.records import Episode
from ergodic_dso.navigation.scenes import bottleneck
from ergodic_dso.navigation.simulation import SimulationConfig, initial_planning_state, simulate
from ergodic_dso.navigation.strategies import (
    STRATEGIES,
    PlannerConfig,
    make_strategy,
    straight_line_prior,
)
from ergodic_dso.studies.case_study import SUMMARY_KEYS, initial_plans
from ergodic_dso.studies.cli import main

CONSTRAINED = ("ptp", "tsc", "dsc-gaussian", "dsc-particle")


@pytest.fixture(scope="module")
def scene():
    return bottleneck(horizon=10)


@pytest.fixture(scope="module")
def planner():
    # (shared trajectory weights need enough samples to make room 3 m from the door: with
    # 48 no reweighting meets the bound there, measured; with 256 it converges)
    return PlannerConfig(horizon=10, n_particles=256, tol=1e-2)


@pytest.fixture(scope="module")
def plans(scene, planner):
    # Start 3 m from the door, so the two agents meet at it inside the 2 s horizon.
    s = scene.with_(starts=torch.tensor([[-1.2, 0.0], [1.4, 0.0]], dtype=torch.float64))
    return s, initial_plans(s, list(STRATEGIES), planner)


@pytest.mark.parametrize("name", CONSTRAINED)
def test_strategy_keeps_its_constraints(plans, name, planner):
    _, got = plans
    plan = got[name]
    # Every plan meets its constraints (per step, speed, sub-steps) to the planner's
    # tolerance. Within the closed loop's budget (8 outer iterations) a plan that is a
    # motion may end before its objective has settled ("max_iterations"), never infeasible.
    assert plan.diagnostics["max_violation"] <= planner.tol
    assert plan.diagnostics["status"] in ("converged", "max_iterations")
    if name != "dsc-particle":
        assert plan.diagnostics["passing"] in plan.diagnostics["passing_starts"]
    assert plan.robot.mean().shape == (planner.horizon, 2)
    assert len(plan.humans) == 1 and plan.humans[0].T == planner.horizon
    assert np.linalg.norm(plan.command) <= 1.5 * 1.0 + 1e-9  # speed limit of the robot


def test_strategies_differ_in_what_they_optimise(plans):
    _, got = plans
    # ptp keeps the human at its prior; tsc keeps both spreads; dsc changes spreads.
    ptp, tsc, dsc = got["ptp"], got["tsc"], got["dsc-gaussian"]
    prior_h = ptp.humans[0]
    assert torch.allclose(ptp.humans[0].mean(), prior_h.mean())
    assert torch.allclose(tsc.humans[0].covariance(), prior_h.covariance())
    assert not torch.allclose(dsc.humans[0].covariance(), prior_h.covariance(), atol=1e-4)
    # the constraints are active at the door: the robot's plan is not its prior
    s, _ = plans
    prior_r = straight_line_prior(
        s.starts[0].numpy(), s.goals[0].numpy(), 1.0, PlannerConfig(horizon=10)
    )
    assert (dsc.robot.mean() - prior_r.mean()).norm(dim=-1).max() > 0.05
    assert (dsc.robot.flexibility() - prior_r.flexibility()).abs().max() > 0.01


def test_ibr_runs_unconstrained(plans):
    _, got = plans
    assert got["ibr"].diagnostics["status"] == "unconstrained"
    assert np.isfinite(got["ibr"].command).all()


@pytest.mark.parametrize("name", ["dsc-gaussian", "dsc-particle"])
def test_warm_start_off_plans_cold_every_call(plans, planner, name):
    """``PlannerConfig(warm_start=False)``: a second call on the same state starts from the
    priors again (no preferences, multipliers or curvature carried over), so it repeats the
    first call exactly; with warm starts the second call starts at the first's solution."""
    scene, _ = plans
    state = initial_planning_state(scene, planner)
    cold = make_strategy(name, planner, warm_start=False)
    first, second = cold.plan(state), cold.plan(state)
    assert second.diagnostics["evaluations"] == first.diagnostics["evaluations"]
    torch.testing.assert_close(second.robot.mean(), first.robot.mean(), rtol=0, atol=0)
    warm = make_strategy(name, planner)
    warm.plan(state)
    again = warm.plan(state)
    if name == "dsc-gaussian":  # (dsc-particle plans from its priors by default, see below)
        assert again.diagnostics["evaluations"] < first.diagnostics["evaluations"]


def test_dsc_particle_warm_start_is_the_previous_weights_shifted(scene, planner, monkeypatch):
    """With ``particle_warm_start`` ``dsc-particle`` starts a call from the previous call's
    weights shifted by a step (step t from the old step t + 1, the last repeated); by
    default from the priors (a second call on the same state then repeats the first
    exactly)."""
    import ergodic_dso.navigation.strategies as strategies_mod

    # (from the scene's start nobody meets within the horizon: one solve per plan, no
    # passing-side search)
    state = initial_planning_state(scene, planner)
    seen = []
    real = strategies_mod.solve

    def spy(problem, **kw):
        seen.append(kw.get("warm_start"))
        return real(problem, **kw)

    monkeypatch.setattr(strategies_mod, "solve", spy)
    s = make_strategy("dsc-particle", planner, particle_warm_start=True)
    s.plan(state)
    prev = s._last.preferences
    s.plan(state)
    assert seen[0] is None and seen[1] is not None
    for old, new in zip(prev, seen[1], strict=True):
        torch.testing.assert_close(new.log_weights[:-1], old.log_weights[1:], rtol=0, atol=0)
        torch.testing.assert_close(new.log_weights[-1], old.log_weights[-1], rtol=0, atol=0)
    cold = make_strategy("dsc-particle", planner)
    first, second = cold.plan(state), cold.plan(state)
    assert seen[-1] is None and seen[-2] is None
    assert second.diagnostics["evaluations"] == first.diagnostics["evaluations"]
    torch.testing.assert_close(second.robot.mean(), first.robot.mean(), rtol=0, atol=0)


def test_unknown_strategy(planner):
    with pytest.raises(ValueError, match="strategy must be one of"):
        make_strategy("nope", planner)


def test_planner_config_validation():
    with pytest.raises(ValueError, match="collision_probability"):
        PlannerConfig(collision_probability=1.5)
    with pytest.raises(ValueError, match="horizon"):
        PlannerConfig(horizon=1)


@pytest.fixture(scope="module")
def episode(scene, planner) -> Episode:
    s = scene.with_(starts=torch.tensor([[-1.5, 0.0], [1.5, 0.0]], dtype=torch.float64))
    return simulate(s, "dsc-gaussian", "constant-velocity", SimulationConfig(max_time=1.0), planner)


def test_simulation_records_are_complete(episode, planner):
    K = len(episode.times)
    assert K == 6  # 1.0 s at dt 0.2, plus the start
    np.testing.assert_allclose(np.diff(episode.times), planner.dt)
    assert episode.robot_path.shape == (K, 2)
    assert episode.human_paths.shape == (1, K, 2)
    assert len(episode.plans) == K - 1
    for k, plan in enumerate(episode.plans):
        # the robot executed the plan's command for one step
        np.testing.assert_allclose(
            episode.robot_path[k + 1], episode.robot_path[k] + plan.command * planner.dt
        )
        assert {"status", "seconds", "max_violation"} <= set(plan.diagnostics)
    for key in SUMMARY_KEYS:
        assert key in episode.metrics


def test_constant_velocity_human_walks_straight(episode):
    # standing start: walks to its goal at the preferred speed 1.2 m/s along -x
    steps = np.diff(episode.human_paths[0], axis=0)
    np.testing.assert_allclose(steps, np.tile([-1.2 * 0.2, 0.0], (len(steps), 1)), atol=1e-12)


def test_initial_state_matches_scene(scene, planner):
    st = initial_planning_state(scene, planner)
    np.testing.assert_allclose(st.robot_pos, [-5.0, 0.0])
    np.testing.assert_allclose(st.humans_pos, [[5.0, 0.0]])
    assert st.human_priors[0].T == planner.horizon


def test_case_study_command_end_to_end(tmp_path):
    out = tmp_path / "cs"
    rc = main(
        [
            "case-study",
            "--out",
            str(out),
            "--max-time",
            "0.8",
            "--horizon",
            "6",
            "--n-particles",
            "32",
            "--no-animation",
            "--no-progress",
        ]
    )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    for name in CONSTRAINED:
        assert name in summary
        for key in SUMMARY_KEYS:
            assert key in summary[name], (name, key)
    for fig in ("fig1_preferences.png", "fig2_strategies.png", "fig_intents.png",
                "fig3_evolution.png", "metrics.png"):
        assert (out / fig).stat().st_size > 0
    assert (out / "episodes" / "dsc-gaussian__cooperative.npz").exists()
    # strict JSON: no NaN or Infinity tokens
    text = (out / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text


def _outcome(summary: dict) -> dict:
    """A summary without its planning times (the only machine-dependent numbers)."""
    return {
        name: {k: v for k, v in m.items() if not k.startswith("plan_time")}
        for name, m in summary.items()
        if name != "_meta"
    }


def test_case_study_twice_gives_the_same_summary(tmp_path):
    """Deterministic: no time limit, seeded particles, a fixed order of passing starts."""
    args = ["--max-time", "1.6", "--horizon", "8", "--n-particles", "32",
            "--strategies", "ptp,dsc-gaussian,dsc-particle", "--no-figures", "--no-progress"]
    runs = []
    for k in range(2):
        out = tmp_path / f"cs{k}"
        assert main(["case-study", "--out", str(out), *args]) == 0
        runs.append(json.loads((out / "summary.json").read_text()))
    assert _outcome(runs[0]) == _outcome(runs[1])


@pytest.mark.parametrize("name", ["ptp", "tsc", "dsc-gaussian", "dsc-particle", "ibr"])
def test_closed_loop_plans_are_motions(scene, planner, name):
    """Every plan of every strategy moves within the speed limits from the agents' current
    positions (the robot's 1.5 m/s, the person's 1.8 m/s as predicted), and the robot's and
    person's intents stay apart between the steps (linear interpolation of the means)."""
    from ergodic_dso.problem.motion import max_planned_speed

    s = scene.with_(starts=torch.tensor([[-1.6, 0.0], [1.6, 0.0]], dtype=torch.float64))
    ep = simulate(s, name, "constant-velocity", SimulationConfig(max_time=1.2), planner)
    for k, plan in enumerate(ep.plans):
        r0 = torch.as_tensor(ep.robot_path[k])
        h0 = torch.as_tensor(ep.human_paths[0, k])
        assert max_planned_speed(plan.robot.mean().double(), r0, planner.dt) <= 1.5 + 1e-6
        if name not in ("ptp", "ibr"):  # (ptp and ibr do not predict a reacting person)
            assert max_planned_speed(plan.humans[0].mean().double(), h0, planner.dt) <= 1.8 + 1e-6
        if name != "ibr":  # (ibr enforces no bound)
            rm = torch.cat([r0[None], plan.robot.mean().double()])
            hm = torch.cat([h0[None], plan.humans[0].mean().double()])
            a = torch.linspace(0, 1, 11, dtype=torch.float64)[:, None, None]
            gap = ((1 - a) * (rm[:-1] - hm[:-1]) + a * (rm[1:] - hm[1:])).norm(dim=-1)
            assert float(gap[:, 1:].min()) >= 0.6, (k, float(gap.min()))


def _variants_module():
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "experiments" / "case_study_variants.py"
    spec = importlib.util.spec_from_file_location("case_study_variants", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_variant_checks_on_a_hand_made_summary():
    """The variants script's checks read a summary as the case study writes it: each claim
    flips with the number it is about."""
    v = _variants_module()
    row = dict(collisions=0.0, wall_contacts=0.0, plan_speed_robot=1.5, plan_speed_human=1.8,
               plan_min_distance=0.9, time_to_goal=11.0, door_time_gap=1.2, retreat=0.0,
               peak_accel=3.0, rms_jerk=4.0)
    summary = {
        "ptp": dict(row, time_to_goal=12.0),
        "tsc": dict(row, peak_accel=6.0, rms_jerk=14.0),
        "dsc-gaussian": dict(row),
        "_meta": {},
    }
    assert v.speed_limits("default") == pytest.approx((1.5, 1.8))
    assert v.speed_limits("swapped-speeds") == pytest.approx((1.8, 1.5))
    assert all(ok for _, ok in v.checks(summary, (1.5, 1.8)))
    bad = dict(summary, **{"dsc-gaussian": dict(row, door_time_gap=1.9, retreat=0.6)})
    failed = {c for c, ok in v.checks(bad, (1.5, 1.8)) if not ok}
    assert failed == {
        "dsc-gaussian: crosses the door within 1.5 s of the person",
        "dsc-gaussian: backs away at most 0.5 m",
    }
    failed = {c for c, ok in v.checks(summary, (1.4, 1.8)) if not ok}
    assert failed == {f"{s}: plans within the speed limits" for s in ("ptp", "tsc", "dsc-gaussian")}
    with pytest.raises(SystemExit):
        v.main(["--variants", "narrow"])
