"""How many solves a plan makes: the passing-side search of a re-plan.

* :class:`SideMemory` counts the re-plans between checks and takes the basins other than the
  plan's own in turn.
* A warm-started re-plan whose plan can be executed solves from the warm start and at most
  one other start (none between the checks while the warm solve converges within ``tol``);
  the first plan of an episode solves from every basin.
* A re-plan whose warm plan cannot be executed (relative violation above the stop rule's)
  solves from every start: the basins, waiting and the priors.
* With ``replan_evaluations`` a check after a warm solve within ``tol``
  spends at most what the warm solve left, and a check cut short is never the plan; a warm
  solve that misses ``tol`` is repaired by a full solve.
* ``dsc-particle``: a re-plan solves the samples of its own side, the other side only on a
  check.

The assertions are on the starts each plan tried (their names and counts, read from the
plan's diagnostics) and on budgets, not on where a solve ends: they hold on any CPU.
"""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np
import pytest

from ergodic_dso.navigation import strategies
from ergodic_dso.navigation._side_search import SideMemory
from ergodic_dso.navigation.strategies import (
    PlannerConfig,
    PlanningState,
    make_strategy,
    straight_line_prior,
)

BASINS = {"right", "left", "yield"}


def test_side_memory_takes_the_other_basins_in_turn():
    m = SideMemory()
    assert [m.due(3) for _ in range(3)] == [False, False, True]
    m.chose("right")
    names = ["right", "left", "yield"]
    assert m.pick(names) == "left" and m.since_check == 0
    assert m.pick(names) == "yield"
    assert m.pick(names) == "left"
    m.chose("warm")  # a re-plan from the warm start keeps the basin
    assert m.basin == "right"
    m.chose("yield")
    assert m.pick(names) in {"right", "left"} and m.basin == "yield"
    assert m.pick(["yield"]) is None
    assert m.pick([]) is None


def _head_on(robot: np.ndarray, person: np.ndarray, cfg: PlannerConfig) -> PlanningState:
    """A robot walking to +x and a person walking to -x on the same line."""
    prior = straight_line_prior(person, np.array([-6.0, person[1]]), 1.2, cfg)
    return PlanningState(
        t=0.0, robot_pos=robot, robot_vel=np.zeros(2), robot_goal=np.array([6.0, 0.0]),
        robot_speed=1.0, robot_radius=0.3, humans_pos=person[None],
        humans_vel=np.array([[-1.2, 0.0]]), human_priors=[prior],
        humans_radius=np.array([0.3]), walls=None, speed_limit=1.5,
    )


def _episode(strategy, cfg: PlannerConfig, steps: int) -> list[dict]:
    """``steps`` plans of a head-on encounter, the robot moving to its plan's first step
    and the person walking straight on; the plans' diagnostics."""
    robot, person = np.array([-2.5, 0.0]), np.array([2.5, 0.0])
    out = []
    for _ in range(steps):
        plan = strategy.plan(_head_on(robot, person, cfg))
        out.append(plan.diagnostics)
        robot = robot + plan.command * cfg.dt
        person = person + np.array([-1.2, 0.0]) * cfg.dt
    return out


def _replan_with_warm_violation(monkeypatch, cfg: PlannerConfig, violation: float,
                                calls: list | None = None):
    """A head-on ``dsc-gaussian`` re-plan whose warm solve is reported at the relative
    ``violation`` (a wrapper of the strategies' ``solve``; ``calls`` records the options of
    every solve of the re-plan)."""
    strategy = make_strategy("dsc-gaussian", cfg)
    robot, person = np.array([-2.5, 0.0]), np.array([2.5, 0.0])
    strategy.plan(_head_on(robot, person, cfg))
    real = strategies.solve

    def reported(problem, **options):
        if calls is not None:
            calls.append(options)
        res = real(problem, **options)
        if "candidates" in options:  # the warm start's solve
            res.max_violation = violation
        return res

    monkeypatch.setattr(strategies, "solve", reported)
    return strategy.plan(_head_on(robot + [0.2, 0.0], person - [0.24, 0.0], cfg))


@pytest.fixture(scope="module")
def gaussian_episode():
    cfg = PlannerConfig(horizon=12, side_check_every=3)
    return cfg, _episode(make_strategy("dsc-gaussian", cfg), cfg, 8)


def test_a_replan_solves_from_the_warm_start_and_at_most_one_basin(gaussian_episode):
    cfg, diags = gaussian_episode
    first = diags[0]
    assert set(first["passing_starts"]) == BASINS  # the first plan: every basin
    basin = first["passing"]
    since = 0
    for d in diags[1:]:
        starts = list(d["passing_starts"])
        assert starts[0] == "warm"
        assert d["robot_violation"] <= cfg.stop_violation  # (executable: no full search)
        since += 1
        others = starts[1:]
        assert len(others) <= 1
        warm = d["passing_starts"]["warm"]
        sound = warm["status"] == "converged" and warm["max_violation"] <= cfg.tol
        if others:
            # a check: due, or the warm solve did not converge or missed tol; never from
            # the plan's own basin; waiting and the priors only after a missed tol
            assert since >= cfg.side_check_every or not sound
            assert others[0] != basin
            assert others[0] in BASINS or (others[0] == "prior"
                                           and warm["max_violation"] > cfg.tol)
            since = 0
        else:
            assert since < cfg.side_check_every and sound
        if d["passing"] != "warm":
            basin = d["passing"]
    assert any(len(d["passing_starts"]) == 2 for d in diags[1:])  # some check was made


def test_the_plans_do_not_depend_on_the_solve_threads():
    """One thread or two: the same starts, objectives, evaluations and commands to the bit
    (each solve runs alone on its thread; a due check starts from the warm start's basins
    whichever)."""
    runs = []
    for threads in (1, 2):
        cfg = PlannerConfig(horizon=12, side_check_every=2, solve_threads=threads)
        strategy = make_strategy("dsc-gaussian", cfg)
        robot, person = np.array([-2.5, 0.0]), np.array([2.5, 0.0])
        out = []
        for _ in range(6):
            plan = strategy.plan(_head_on(robot, person, cfg))
            out.append((plan.command.tolist(), plan.diagnostics["passing"],
                        {n: (r["objective"], r["max_violation"], r["evaluations"])
                         for n, r in plan.diagnostics["passing_starts"].items()}))
            robot = robot + plan.command * cfg.dt
            person = person + np.array([-1.2, 0.0]) * cfg.dt
        runs.append(out)
    assert runs[0] == runs[1]
    assert sum(len(starts) == 2 for _, _, starts in runs[0][1:]) >= 2  # due checks were made


def test_a_due_check_runs_beside_the_warm_solve(monkeypatch):
    """At a due re-plan the warm solve and the check are in flight together: each solve
    waits at a two-party barrier before it starts (run one after the other, the first
    would wait alone and the barrier break)."""
    cfg = PlannerConfig(horizon=12, side_check_every=1)
    strategy = make_strategy("dsc-gaussian", cfg)
    robot, person = np.array([-2.5, 0.0]), np.array([2.5, 0.0])
    strategy.plan(_head_on(robot, person, cfg))
    real = strategies.solve
    barrier = threading.Barrier(2, timeout=30.0)
    calls: list[dict] = []

    def together(problem, **options):
        calls.append(options)
        barrier.wait()
        return real(problem, **options)

    monkeypatch.setattr(strategies, "solve", together)
    plan = strategy.plan(_head_on(robot + [0.2, 0.0], person - [0.24, 0.0], cfg))
    assert list(plan.diagnostics["passing_starts"])[0] == "warm"
    assert len(calls) == 2 and not barrier.broken
    assert "candidates" in calls[0] and "warm_start" in calls[1]


def test_solve_threads_is_checked():
    for bad in (0, 1.5):
        with pytest.raises(ValueError, match="solve_threads"):
            PlannerConfig(solve_threads=bad)


def test_a_replan_that_cannot_be_executed_searches_every_basin(monkeypatch):
    """The warm solve reported beyond the stop rule (its violation inflated by a wrapper of
    the strategies' ``solve``): the re-plan then solves from every start, the basins
    (right, left, yield) and the priors, and keeps one of them."""
    cfg = PlannerConfig(horizon=12)
    plan = _replan_with_warm_violation(monkeypatch, cfg, 10 * cfg.stop_violation)
    assert set(plan.diagnostics["passing_starts"]) == {"warm", "prior"} | BASINS
    assert plan.diagnostics["passing"] != "warm"


def test_a_budgeted_check_spends_what_the_warm_solve_left():
    cfg = PlannerConfig(horizon=12, side_check_every=1, replan_evaluations=500)
    diags = _episode(make_strategy("dsc-gaussian", cfg), cfg, 5)
    checked = 0
    for d in diags[1:]:
        st = d["passing_starts"]
        warm = st["warm"]["evaluations"]
        others = [n for n in st if n != "warm"]
        if warm > cfg.replan_evaluations - cfg.max_inner:
            assert not others  # too little left: the check waits
        for n in others:
            checked += 1
            assert st[n]["evaluations"] <= cfg.replan_evaluations - warm
            if st[n]["status"] != "converged":
                assert d["passing"] != n  # cut short: not the plan
    assert checked


def test_a_warm_plan_that_misses_tol_is_repaired_outside_the_budget(monkeypatch):
    """The warm solve reported above ``tol`` (below the stop rule): the re-plan solves from
    one other start in full, whatever the budget (here one evaluation)."""
    cfg = PlannerConfig(horizon=12, replan_evaluations=1)
    calls: list[dict] = []
    plan = _replan_with_warm_violation(monkeypatch, cfg, 3 * cfg.tol, calls)
    assert len(plan.diagnostics["passing_starts"]) == 2
    assert len(calls) == 2 and "max_evaluations" not in calls[1]


def test_replan_evaluations_is_checked():
    with pytest.raises(ValueError, match="replan_evaluations"):
        PlannerConfig(replan_evaluations=0)
    with pytest.raises(ValueError, match="replan_evaluations"):
        PlannerConfig(replan_evaluations=2.5)


def test_a_particle_replan_solves_its_own_side():
    cfg = PlannerConfig(horizon=12, n_particles=64, side_check_every=3)
    diags = _episode(make_strategy("dsc-particle", cfg), cfg, 6)
    assert set(diags[0]["passing_starts"]) == {"right", "left"}
    side = diags[0]["passing"]
    since = 0
    for d in diags[1:]:
        if d.get("fallback") or "passing_starts" not in d:
            continue
        starts = list(d["passing_starts"])
        since += 1
        own = d["passing_starts"][starts[0]]
        assert starts[0] == side  # the side of the last plan first
        if len(starts) == 2:
            assert since >= cfg.side_check_every or own["status"] != "converged" \
                or own["max_violation"] > cfg.tol
            since = 0
        else:
            assert own["status"] == "converged"
        side = d["passing"]
    # a check every third re-plan at the latest
    assert sum(len(d.get("passing_starts", {})) == 2 for d in diags[1:]) >= 1


def test_without_passing_sides_a_replan_solves_once():
    cfg = replace(PlannerConfig(horizon=12), passing_sides=False)
    diags = _episode(make_strategy("dsc-gaussian", cfg), cfg, 3)
    assert list(diags[0]["passing_starts"]) == ["prior"]
    assert all(list(d["passing_starts"]) == ["warm"] for d in diags[1:]
               if d["robot_violation"] <= cfg.stop_violation)
