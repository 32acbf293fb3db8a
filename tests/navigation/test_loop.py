"""The closed-loop core (ergodic_dso.navigation.loop) with a stand-in strategy and world."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from ergodic_dso.navigation.loop import World, closed_loop
from ergodic_dso.navigation.records import Observation, Plan, Robot

DT = 0.5
ROBOT = Robot(start=np.zeros(2), goal=np.array([2.0, 0.0]), speed=1.0, speed_limit=1.5, radius=0.3)


class _Straight:
    """Straight to the goal at the preferred speed; counts its resets."""

    name = "straight"

    def __init__(self, fail_at: float | None = None):
        self.resets = 0
        self.fail_at = fail_at

    def reset(self):
        self.resets += 1

    def plan(self, state):
        if self.fail_at is not None and state.t >= self.fail_at:
            raise RuntimeError("boom")
        delta = state.robot_goal - state.robot_pos
        dist = float(np.linalg.norm(delta))
        speed = min(state.robot_speed, dist / DT)
        command = delta / dist * speed if dist > 0 else np.zeros(2)
        return Plan(self.name, None, list(state.human_priors), command, {"seconds": 0.0})


class _Crowd(World):
    """Nobody moves; the person sensed changes at ``switch`` (s)."""

    name = "still"

    def __init__(self, start_time: float = 0.0, switch: float = 1.0):
        self.start_time = start_time
        self.switch = switch

    def observe(self, t, robot_pos, robot_vel):
        ids = (1,) if t < self.switch else (2,)
        return Observation(
            ids, np.ones((1, 2)), np.zeros((1, 2)), [None], np.full(1, 0.3), None, ids, {}
        )


def test_loop_reaches_the_goal_on_the_worlds_clock():
    strategy = _Straight()
    ep = closed_loop(strategy, ROBOT, _Crowd(start_time=10.0), DT, 20, goal_tolerance=0.1)
    assert ep.status == "reached" and ep.error is None
    np.testing.assert_allclose(ep.times, 10.0 + DT * np.arange(5))
    np.testing.assert_allclose(ep.robot_path[-1], ROBOT.goal)
    assert len(ep.plans) == len(ep.observations) == 4 and ep.robot is ROBOT
    assert ep.human_model == "still" and ep.human_paths.shape == (0, 0, 2)


def test_loop_drops_the_warm_start_when_the_people_change():
    strategy = _Straight()
    closed_loop(strategy, ROBOT, _Crowd(switch=1.0), DT, 20, goal_tolerance=0.1)
    # a new episode, the first observation, and the change of person at t = 1
    assert strategy.resets == 3


def test_loop_records_or_raises_a_failure():
    ep = closed_loop(_Straight(fail_at=1.0), ROBOT, _Crowd(), DT, 20, catch_errors=True)
    assert ep.status == "failed" and "RuntimeError: boom" in ep.error
    assert len(ep.plans) == 2 and ep.robot_path.shape == (3, 2)
    with pytest.raises(RuntimeError, match="boom"):
        closed_loop(_Straight(fail_at=1.0), ROBOT, _Crowd(), DT, 20)


def test_loop_times_out():
    ep = closed_loop(_Straight(), ROBOT, _Crowd(), DT, 2)
    assert ep.status == "timeout" and len(ep.plans) == 2


class _Probe(_Straight):
    """:class:`_Straight` that records what a full collection would visit at each plan:
    whether an object made before the loop is frozen out of it."""

    def __init__(self, old: object, **kw):
        super().__init__(**kw)
        self.old = old
        self.tracked: list[bool] = []

    def plan(self, state):
        self.tracked.append(any(o is self.old for o in gc.get_objects(generation=2)))
        return super().plan(state)


@pytest.mark.parametrize("fail_at", [None, 1.0])
def test_loop_freezes_the_older_objects_out_of_the_collector_and_restores_it(fail_at):
    old = [object()]  # a tracked container made before the loop
    gc.collect()  # (survivors of a full collection are in the oldest generation)
    assert any(o is old for o in gc.get_objects(generation=2))
    probe = _Probe(old, fail_at=fail_at)
    closed_loop(probe, ROBOT, _Crowd(), DT, 20, goal_tolerance=0.1, catch_errors=True)
    assert probe.tracked and not any(probe.tracked)  # frozen while the loop ran
    assert gc.get_freeze_count() == 0  # undone, after a failure too


class _Seen(_Straight):
    """:class:`_Straight` that records, at each plan, which of two objects the collector
    sees (frozen objects it does not)."""

    def __init__(self, kept: object, fresh: object, **kw):
        super().__init__(**kw)
        self.kept, self.fresh = kept, fresh
        self.seen: list[tuple[bool, bool]] = []

    def plan(self, state):
        live = gc.get_objects()
        self.seen.append((any(o is self.kept for o in live), any(o is self.fresh for o in live)))
        return super().plan(state)


def test_loop_leaves_a_callers_freeze_alone():
    """A caller's freeze is neither undone nor extended by the loop: an object the caller
    froze stays out of the collector's view during and after the loop, one made after the
    caller's freeze stays in it. (The freeze count itself is no test: frozen objects that
    die leave the permanent generation.)"""
    kept = [object()]
    gc.freeze()
    try:
        fresh = [object()]
        probe = _Seen(kept, fresh)
        closed_loop(probe, ROBOT, _Crowd(), DT, 20, goal_tolerance=0.1)
        assert probe.seen and all(s == (False, True) for s in probe.seen)
        live = gc.get_objects()
        assert not any(o is kept for o in live) and any(o is fresh for o in live)
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
