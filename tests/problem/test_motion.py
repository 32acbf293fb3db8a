"""Plans that are motions (:mod:`ergodic_dso.problem.motion`).

* The written-out 2-D motion constraints (NumPy and torch) equal autograd through the
  generic evaluation, values and vector-Jacobian products, to ``1e-10`` in float64.
* Interpolation: sub-step preferences are those of straight sample paths (checked against a
  Monte Carlo of ``mu + L z``), particles on straight lines between their positions.
* On random problems (Gaussian and particles) every solved plan moves within its speed
  bound (to the solver's tolerance) and meets the overlap bound at the sub-steps too;
  without the motion constraints the same problems violate both (so the checks can fail).
* A wall ring can no longer be crossed between steps.
* ``agent_rows(a)`` names exactly the rows that change when agent ``a`` alone moves.
"""

from __future__ import annotations

import math
from dataclasses import fields

import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.navigation.passing import waiting
from ergodic_dso.problem.motion import (
    Motion,
    accel_rows,
    interpolate,
    max_planned_speed,
    project_trajectories,
)

F64 = torch.float64
EXACT = 1e-10


def _random_gaussian(T, d, g, shift):
    m = 0.5 * torch.randn(T, d, generator=g, dtype=F64) + shift
    A = torch.randn(T, d, d, generator=g, dtype=F64)
    C = 0.3 * (0.4 * A @ A.mT / d + 0.6 * torch.eye(d, dtype=F64))
    return m, C


def _problem(modes, d=2, seed=0, walls=True, k=1, trajectory_wall_std=None, width=0.2,
             dtype=F64, T=6, accel=False, spread=False):
    g = torch.Generator().manual_seed(seed)
    A = len(modes)
    priors, init = [], []
    for a in range(A):
        m, C = _random_gaussian(T, d, g, 0.3 * a)
        priors.append(eds.GaussianPreference(m.to(dtype), C.to(dtype)))
    for a in range(A):
        m, C = _random_gaussian(T, d, g, 0.3 * a)
        init.append(eds.GaussianPreference(m.to(dtype), C.to(dtype)))
    boxes = torch.tensor(
        [[[-0.3] * d, [0.2] * d], [[0.4] + [-1.0] * (d - 1), [0.9] + [0.5] * (d - 1)]],
        dtype=dtype,
    )
    start = 0.4 * torch.randn(A, d, generator=g, dtype=F64)
    step = torch.tensor([0.3 + 0.1 * a for a in range(A)], dtype=F64)
    if A > 1:
        step[-1] = float("inf")  # an agent whose speed is free (sub-steps still checked)
    last = turn = None
    if accel:  # every agent's step before the present, and the change bound (one free)
        last = 0.2 * torch.randn(A, d, generator=g, dtype=F64)
        turn = torch.tensor([0.15 + 0.05 * a for a in range(A)], dtype=F64)
        turn[0] = float("inf") if A > 2 else turn[0]
    return eds.CouplingProblem(
        priors,
        init=init,
        optimize=modes,
        max_overlap=0.05,
        walls=boxes if walls else None,
        collision_width=width,
        trajectory_wall_std=trajectory_wall_std,
        motion=Motion(start, step, k, last, turn, _spread_steps(A) if spread else None),
    )


def _spread_steps(A):
    """Spread bounds per agent, one of them free (``inf``)."""
    c = torch.tensor([0.05 + 0.05 * a for a in range(A)], dtype=F64)
    c[-1] = float("inf")
    return c


MOTION_CASES = {
    "mean+cov": dict(modes=["mean+cov"] * 2),
    "mixed": dict(modes=["mean+cov", "mean", "fixed"]),
    "points": dict(modes=["mean", "fixed", "mean+cov"], trajectory_wall_std=0.05),
    "two-substeps-dirac": dict(modes=["mean+cov", "mean"], k=2, width=None),
    "no-walls": dict(modes=["mean+cov", "mean+cov"], walls=False),
    "steps-only": dict(modes=["mean+cov", "mean"], k=0),
    "accel": dict(modes=["mean+cov", "mean+cov"], accel=True),
    "accel-mixed": dict(modes=["mean+cov", "mean", "mean+cov", "fixed"], accel=True,
                        trajectory_wall_std=0.05),
    "spread": dict(modes=["mean+cov", "mean+cov", "mean", "mean+cov"], spread=True),
    "spread-accel": dict(modes=["mean+cov", "mean", "mean+cov"], spread=True, accel=True,
                         trajectory_wall_std=0.05),
}


#: the written-out 2-D evaluation's paths (the ``use_path`` fixture of conftest.py)
EVALUATION_PATHS = ["fused", "numpy", "torch"]


@pytest.mark.parametrize("path", EVALUATION_PATHS)
@pytest.mark.parametrize("case", sorted(MOTION_CASES))
def test_motion_vjp_equals_autograd(case, path, use_path):
    problem = _problem(seed=3, **MOTION_CASES[case])
    fused = use_path(problem, path)
    g = torch.Generator().manual_seed(4)
    v = [(t + 0.1 * torch.randn(t.shape, generator=g, dtype=F64)).detach().requires_grad_(True)
         for t in problem.variables()]
    x = torch.cat([t.detach().reshape(-1) for t in v])
    state, vjp = problem.evaluate_vjp(x)
    ref = problem.evaluate_loop(v)
    n_motion = sum(n for _, n in problem.motion_rows()) * problem.T
    assert n_motion > 0
    assert state.constraints.numel() == ref.constraints.numel()
    torch.testing.assert_close(state.constraints.detach(), ref.constraints.detach(),
                               rtol=0, atol=EXACT)
    w = torch.linspace(0.5, 1.5, ref.constraints.numel(), dtype=F64)
    got = vjp(0.7, w)
    want = torch.autograd.grad(0.7 * ref.objective + (w * ref.constraints).sum(), v)
    torch.testing.assert_close(got, torch.cat([t.reshape(-1) for t in want]), rtol=0,
                               atol=EXACT)
    assert (problem.evaluator._fused2 is not None) == fused


def test_motion_rows_layout_and_report():
    problem = _problem(["mean+cov", "mean", "fixed"], k=2)
    names = [n for n, _ in problem.motion_rows()]
    assert names == ["speed", "substep_overlap", "substep_wall"]
    rows = dict(problem.motion_rows())
    assert rows["speed"] == 2  # free agents with a finite step bound (agent 2 is fixed)
    assert rows["substep_overlap"] == 2 * len(problem.pairs)
    first = problem.motion_values(problem.init)[2 * problem.T :].view(-1, problem.T)[:, 0]
    # the interval from the current positions: -1 (met) exactly where it is unchecked
    pairs, walls = problem.first_interval_checked()
    free = torch.tensor([m != "fixed" for m in problem.modes])  # (fixed agents: no walls)
    checked = torch.cat([pairs.repeat_interleave(2), (walls & free).repeat_interleave(2)])
    assert bool(checked.any()) and not bool(checked.all())  # (both kinds in this problem)
    assert bool((first[~checked] == -1).all())
    assert bool((first[checked] != -1).all())
    g = problem.constraint_values(problem.init)
    assert g.numel() == (len(problem.pairs) + problem.A + sum(rows.values())) * problem.T
    report = problem.violation_report(problem.init)
    assert set(report) >= {"overlap", "wall", "speed", "substep_overlap", "substep_wall"}
    rel = problem.relative_violation(g)
    assert float(rel.max()) == pytest.approx(max(float(r.max()) for r in report.values()))


@pytest.mark.parametrize("spread", [False, True])
def test_agent_rows_are_the_rows_an_agent_moves(spread):
    """``agent_rows(a)`` lists exactly the rows of each family that change when agent ``a``
    alone moves (the evaluator's own layout), for three free agents and two sub-steps
    (with spread rows: it also widens)."""
    problem = _problem(["mean+cov", "mean+cov", "mean+cov"], k=2, spread=spread)
    assert set(problem.violation_report(problem.init)) == set(problem.agent_rows(0))
    assert ("spread" in problem.agent_rows(0)) == spread
    for a in range(problem.A):
        prefs = list(problem.init)
        p = prefs[a]
        prefs[a] = eds.GaussianPreference(p.mean() + 0.37,
                                          p.covariance() * (1.3 if spread else 1.0))
        rows = problem.agent_rows(a)
        for name in rows:
            # the raw values (the relative violations, floored at 0, would hide changes)
            g0 = _family_values(problem, problem.init, name)
            g1 = _family_values(problem, prefs, name)
            changed = torch.nonzero((g0 != g1).any(-1)).flatten().tolist()
            assert changed == rows[name], (a, name, changed, rows[name])


def _family_values(problem, prefs, name):
    """The raw constraint values ``(rows, T)`` of one family of ``violation_report``."""
    g = problem.constraint_values(prefs)
    T, P, A = problem.T, len(problem.pairs), problem.A
    offsets = {"overlap": (0, P), "wall": (P * T, A)}
    off = (P + A) * T
    for fam, n in problem.motion_rows():
        offsets[fam] = (off, n)
        off += n * T
    start, n = offsets[name]
    return g[start : start + n * T].view(n, T)


def test_gaussian_interpolation_is_that_of_sample_paths():
    """``N((1-s) mu0 + s mu1, L_s L_s^T)``: the law of ``(1-s) (mu0 + L0 z) + s (mu1 + L1 z)``."""
    g = torch.Generator().manual_seed(0)
    m, C = _random_gaussian(2, 2, g, 0.0)
    p = eds.GaussianPreference(m, C)
    start = torch.tensor([0.3, -0.2], dtype=F64)
    sub = interpolate(p, start, 3)  # (3 T,) index j T + t
    assert sub.T == 6
    z = torch.randn(200_000, 2, generator=g, dtype=F64)
    L = p.cholesky
    for j, s in enumerate([0.25, 0.5, 0.75]):
        path = (1 - s) * (m[0] + z @ L[0].T) + s * (m[1] + z @ L[1].T)
        torch.testing.assert_close(sub.mean()[j * 2 + 1], path.mean(0), atol=0.01, rtol=0)
        torch.testing.assert_close(sub.covariance()[j * 2 + 1], path.T.cov(), atol=0.01, rtol=0)
        # from the current position (a point) to step 0
        torch.testing.assert_close(sub.mean()[j * 2], (1 - s) * start + s * m[0])
        torch.testing.assert_close(sub.covariance()[j * 2], s * s * C[0])


def test_particle_interpolation_moves_particles_on_straight_lines():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, 5, 2, generator=g, dtype=F64)
    lw = torch.log_softmax(torch.randn(3, 5, generator=g, dtype=F64), -1)
    p = eds.ParticlePreference(x, lw, torch.tensor([0.1, 0.2, 0.3], dtype=F64))
    start = torch.zeros(2, dtype=F64)
    sub = interpolate(p, start, 1)
    torch.testing.assert_close(sub.particles[1], 0.5 * (x[0] + x[1]))
    torch.testing.assert_close(sub.particles[0], 0.5 * x[0])
    torch.testing.assert_close(sub.bandwidth, torch.tensor([0.05, 0.15, 0.25], dtype=F64))
    torch.testing.assert_close(sub.log_weights, lw)


def test_project_trajectories_is_feasible_and_keeps_feasible_paths():
    g = torch.Generator().manual_seed(2)
    paths = torch.cumsum(0.5 * torch.randn(10, 40, 2, generator=g, dtype=F64), 0)
    start = torch.zeros(2, dtype=F64)
    out = project_trajectories(paths, start, 0.3)
    prev = torch.cat([start.expand(1, 40, 2), out[:-1]])
    assert float(torch.linalg.vector_norm(out - prev, dim=-1).max()) <= 0.3 + 1e-12
    slow = torch.cumsum(0.01 * torch.ones(10, 4, 2, dtype=F64), 0)
    torch.testing.assert_close(project_trajectories(slow, start, 0.3), slow)
    # any convex combination of feasible paths is feasible
    w = torch.softmax(torch.randn(40, generator=g, dtype=F64), 0)
    mean = (w[None, :, None] * out).sum(1)
    assert max_planned_speed(mean, start, 1.0) <= 0.3 + 1e-12


def _turns(paths, start, last):
    """The largest change of step of trajectories ``(T, N, d)`` (``last`` the step before)."""
    N = paths.shape[1]
    rows = accel_rows(paths.transpose(0, 1), start.expand(N, -1), last.expand(N, -1),
                      torch.ones(N, dtype=paths.dtype))
    return float((rows + 1).clamp_min(0).sqrt().max())


@pytest.mark.parametrize("fast_start", [False, True])
def test_project_trajectories_with_an_acceleration_bound(fast_start):
    """Every step at most ``max_step`` and every change of step at most ``max_turn`` (from
    the step before the present); feasible paths unchanged; convex combinations feasible."""
    g = torch.Generator().manual_seed(5)
    paths = torch.cumsum(0.4 * torch.randn(12, 50, 2, generator=g, dtype=F64), 0)
    start = torch.zeros(2, dtype=F64)
    last = torch.tensor([0.25, -0.1], dtype=F64) * (3.0 if fast_start else 1.0)
    step, turn = 0.3, 0.08
    out = project_trajectories(paths, start, step, last, turn)
    prev = torch.cat([start.expand(1, 50, 2), out[:-1]])
    assert float(torch.linalg.vector_norm(out - prev, dim=-1).max()) <= step + 1e-12
    # (a step before the present beyond max_step is shortened to it first)
    lead = last * min(1.0, step / float(torch.linalg.vector_norm(last)))
    assert _turns(out, start, lead) <= turn + 1e-12
    assert _turns(paths, start, lead) > 10 * turn  # (the check can fail)
    w = torch.softmax(torch.randn(50, generator=g, dtype=F64), 0)
    mean = (w[None, :, None] * out).sum(1, keepdim=True)
    assert _turns(mean, start, lead) <= turn + 1e-12
    smooth = start + lead * torch.arange(1, 13, dtype=F64)[:, None, None].expand(12, 3, 2)
    torch.testing.assert_close(project_trajectories(smooth, start, step, lead, turn), smooth)


def _head_on(motion: bool, lateral: float = 0.0, T: int = 20):
    """Two agents head-on on ``y = 0`` (the case study's speeds and sizes)."""
    from ergodic_dso.navigation.strategies import PlannerConfig, straight_line_prior

    cfg = PlannerConfig(horizon=T)
    r0, h0 = [-2.0, 0.0], [2.0, lateral]
    pr = straight_line_prior(torch.tensor(r0), torch.tensor([5.0, 0.0]), 1.0, cfg)
    ph = straight_line_prior(torch.tensor(h0), torch.tensor([-5.0, lateral]), 1.2, cfg)
    mo = Motion.from_speeds([r0, h0], [1.5, 1.8], cfg.dt, 1) if motion else None
    return eds.CouplingProblem([pr, ph], collision_probability=0.01, radius=0.3,
                               collision_width=0.3, motion=mo), cfg


@pytest.mark.parametrize("lateral", [0.05, -0.2])
def test_solved_gaussian_plans_are_motions(lateral):
    """With motion the plan moves within the speed limits and meets the bound at the
    midpoints; without it the same problem's optimum teleports (the check can fail)."""
    problem, cfg = _head_on(True, lateral)
    res = eds.solve(problem, tol=1e-3, max_outer=30)
    assert res.converged, res
    start = problem.motion.start
    for i, v in enumerate([1.5, 1.8]):
        assert max_planned_speed(res.preferences[i].mean(), start[i], cfg.dt) <= v * 1.001
    rep = problem.violation_report(res.preferences)
    assert float(rep["substep_overlap"].max()) <= 1e-3
    free, _ = _head_on(False, lateral)
    res0 = eds.solve(free, tol=1e-3, max_outer=30)
    speed0 = max_planned_speed(res0.preferences[0].mean(), start[0], cfg.dt)
    assert speed0 > 1.5 * 1.2
    assert float(problem.violation_report(res0.preferences)["substep_overlap"].max()) > 0.1


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_solved_plans_meet_the_acceleration_bound(dtype):
    """Head-on, the person walking at 1.2 m/s: with an acceleration bound of 1 m/s^2 on the
    person the solved plan changes the person's velocity by at most 1 m/s per second (to the
    solver's tolerance); without it the same problem's person swerves faster."""
    from ergodic_dso.navigation.strategies import PlannerConfig, straight_line_prior

    cfg = PlannerConfig(horizon=20)
    r0, h0 = [-2.0, 0.0], [2.0, 0.05]
    pr = straight_line_prior(torch.tensor(r0), torch.tensor([5.0, 0.0]), 1.0, cfg)
    ph = straight_line_prior(torch.tensor(h0), torch.tensor([-5.0, 0.05]), 1.2, cfg)
    vel = [[1.0, 0.0], [-1.2, 0.0]]

    def plan(accel):
        mo = Motion.from_speeds([r0, h0], [1.5, 1.8], cfg.dt, 1, velocity=vel,
                                accel_limit=None if accel is None else [float("inf"), accel])
        problem = eds.CouplingProblem([pr.to(dtype), ph.to(dtype)], collision_probability=0.01,
                                      radius=0.3, collision_width=0.3, motion=mo)
        return problem, eds.solve(problem, tol=1e-3, max_outer=40)

    def worst_accel(res, mo):
        m = res.preferences[1].mean().double().unsqueeze(1)
        return _turns(m, mo.start[1].double(), mo.last_step[1].double()) / cfg.dt**2

    problem, res = plan(1.0)
    assert res.max_violation <= 1e-3, res
    assert problem.motion_rows()[1] == ("accel", 1)
    assert worst_accel(res, problem.motion) <= 1.0 * (1 + 1e-3) ** 0.5 + 1e-4
    free, res0 = plan(None)
    assert worst_accel(res0, problem.motion) > 1.5


def test_trajectory_dual_takes_acceleration_feasible_samples_only():
    """``method="trajectory-dual"`` refuses samples that turn faster than ``max_turn`` and,
    on projected samples, plans means that meet the bound (a convex combination)."""
    from ergodic_dso.navigation.strategies import PlannerConfig, straight_line_prior

    cfg = PlannerConfig(horizon=10)
    r0, h0 = [-1.5, 0.0], [1.5, 0.1]
    priors = [
        straight_line_prior(torch.tensor(r0), torch.tensor([5.0, 0.0]), 1.0, cfg),
        straight_line_prior(torch.tensor(h0), torch.tensor([-5.0, 0.1]), 1.2, cfg),
    ]
    mo = Motion.from_speeds([r0, h0], [1.5, 1.8], cfg.dt, 1, velocity=[[1.0, 0.0], [-1.2, 0.0]],
                            accel_limit=[float("inf"), 1.5])
    g = torch.Generator().manual_seed(0)
    raw = [eds.ParticlePreference.from_preference(p, 64, g, dt=cfg.dt, anchored=True)
           for p in priors]

    def problem(parts):
        return eds.CouplingProblem(priors, init=parts, optimize=["trajectory-weights"] * 2,
                                   collision_probability=0.01, radius=0.3, motion=mo)

    speed_only = [
        eds.ParticlePreference(
            project_trajectories(p.particles, mo.start[i], float(mo.max_step[i])),
            p.log_weights, p.bandwidth, validate=False)
        for i, p in enumerate(raw)
    ]
    with pytest.raises(ValueError, match="acceleration-feasible"):
        eds.solve(problem(speed_only), method="trajectory-dual")
    feasible = [
        eds.ParticlePreference(
            project_trajectories(p.particles, mo.start[i], float(mo.max_step[i]),
                                 mo.last_step[i], float(mo.max_turn[i])),
            p.log_weights, p.bandwidth, validate=False)
        for i, p in enumerate(raw)
    ]
    res = eds.solve(problem(feasible), method="trajectory-dual")
    assert "accel" in res.violations
    assert float(res.violations["accel"].max()) <= 1e-9
    m = res.preferences[1].mean().unsqueeze(1)
    assert _turns(m, mo.start[1], mo.last_step[1]) <= float(mo.max_turn[1]) + 1e-9


def test_wall_ring_cannot_be_crossed():
    """One agent inside a ring of walls, its prior's intent outside: without motion the plan
    jumps through the wall between steps; with it every sub-step keeps off the wall."""
    from ergodic_dso.navigation.strategies import PlannerConfig, straight_line_prior

    cfg = PlannerConfig(horizon=15)
    ring = torch.tensor(
        [
            [[-1.0, -1.0], [1.0, -0.8]],
            [[-1.0, 0.8], [1.0, 1.0]],
            [[-1.0, -1.0], [-0.8, 1.0]],
            [[0.8, -1.0], [1.0, 1.0]],
        ],
        dtype=F64,
    )
    prior = straight_line_prior(torch.tensor([0.0, 0.0]), torch.tensor([3.0, 0.0]), 1.0, cfg,
                                std=0.1)

    def plan(motion, warm=None):
        mo = Motion.from_speeds([[0.0, 0.0]], [1.5], cfg.dt, 1) if motion else None
        prob = eds.CouplingProblem([prior], walls=ring, max_wall_mass=0.01, motion=mo)
        return prob, eds.solve(prob, tol=1e-3, max_outer=30, penalty=10.0, warm_start=warm)

    def inside(m):
        return bool(((m[:, 0].abs() < 0.8) & (m[:, 1].abs() < 0.8)).all())

    # from a start that waits (the passing search's "yield"), the plan stays in the ring
    prob, res = plan(True, [waiting(prior, torch.zeros(2, dtype=F64))])
    assert res.converged, res
    means = res.preferences[0].mean()
    assert inside(means) and inside(interpolate(res.preferences[0], prob.motion.start[0], 4).mean())
    assert max_planned_speed(means, prob.motion.start[0], cfg.dt) <= 1.5 * 1.001
    # from the prior, whose intent runs through the wall, no plan that crosses it is
    # reported feasible (a local solver may end outside, but then violating the speed bound)
    prob, res = plan(True)
    crossed = not inside(res.preferences[0].mean())
    assert not (crossed and res.max_violation <= 1e-3), res
    # without the motion constraints the plan jumps through the wall, reported feasible
    _, res0 = plan(False)
    assert res0.converged and not inside(res0.preferences[0].mean())


def test_bad_motion_is_refused():
    problem_args = dict(collision_probability=0.01)
    p = eds.GaussianPreference.straight_line(torch.zeros(2), torch.ones(2), 1.0, 0.2, 5)
    with pytest.raises(ValueError, match="motion.start"):
        eds.CouplingProblem([p, p], motion=Motion(torch.zeros(3, 2), torch.ones(2)),
                            **problem_args)
    with pytest.raises(ValueError, match="motion.max_step"):
        eds.CouplingProblem([p, p], motion=Motion(torch.zeros(2, 2), torch.tensor([1.0, -1])),
                            **problem_args)
    with pytest.raises(ValueError, match="motion.substeps"):
        eds.CouplingProblem([p, p], motion=Motion(torch.zeros(2, 2), torch.ones(2), -1),
                            **problem_args)
    with pytest.raises(TypeError, match="motion must be a Motion"):
        eds.CouplingProblem([p, p], motion=(1, 2), **problem_args)
    with pytest.raises(ValueError, match="go together"):
        eds.CouplingProblem([p, p], motion=Motion(torch.zeros(2, 2), torch.ones(2), 1,
                                                  torch.zeros(2, 2)), **problem_args)
    with pytest.raises(ValueError, match="motion.last_step"):
        eds.CouplingProblem([p, p], motion=Motion(torch.zeros(2, 2), torch.ones(2), 1,
                                                  torch.zeros(3), torch.ones(2)),
                            **problem_args)
    with pytest.raises(ValueError, match="motion.max_turn"):
        eds.CouplingProblem([p, p], motion=Motion(torch.zeros(2, 2), torch.ones(2), 1,
                                                  torch.zeros(2, 2), torch.tensor([1.0, 0.0])),
                            **problem_args)
    with pytest.raises(ValueError, match="velocity is needed"):
        Motion.from_speeds(torch.zeros(2, 2), 1.0, 0.2, accel_limit=2.0)
    with pytest.raises(ValueError, match="motion.max_spread_step"):
        eds.CouplingProblem([p, p], motion=Motion(torch.zeros(2, 2), torch.ones(2), 1,
                                                  max_spread_step=torch.tensor([1.0, -1.0])),
                            **problem_args)
    with pytest.raises(ValueError, match="motion.spread_anchor"):
        eds.CouplingProblem([p, p], motion=Motion(torch.zeros(2, 2), torch.ones(2), 1,
                                                  max_spread_step=torch.ones(2),
                                                  spread_anchor=torch.zeros(2, 2)),
                            **problem_args)
    assert [f.name for f in fields(Motion)] == [
        "start", "max_step", "substeps", "last_step", "max_turn", "max_spread_step",
        "spread_anchor",
    ]


def test_batch_refuses_motion_problems():
    from ergodic_dso.solvers.batched import solve_batch

    problem = _problem(["mean+cov", "mean"])
    with pytest.raises(ValueError, match="motion constraints"):
        solve_batch([problem, problem])


def test_first_interval_bounds_follow_the_present():
    """The interval from the current positions to step 0 is checked for every pair: against
    the pair's bound where its positions now meet it with the kernel alone (zero spreads),
    else against the present's own overlap (no closer than now); the choice flips at the
    bound's distance. An agent's walls are checked where it stands outside every cell."""
    T, w = 4, 0.21
    prior = eds.GaussianPreference(torch.zeros(T, 2, dtype=F64),
                                   0.01 * torch.eye(2, dtype=F64).expand(T, 2, 2).clone())

    def problem(start, walls=None, width=w, motion=True):
        mo = Motion.from_speeds(start, [1.0] * len(start), 0.4, 1) if motion else None
        return eds.CouplingProblem([prior] * len(start), collision_probability=0.01,
                                   radius=0.21, collision_width=width, walls=walls, motion=mo)

    lb = float(problem([[0.0, 0.0], [1.0, 0.0]]).pair_log_bounds()[0, 0])
    # log N(d; 0, w^2 I) = log b  <=>  d^2 = -2 w^2 (log b + log(2 pi w^2))
    d = math.sqrt(-2 * w * w * (lb + math.log(2 * math.pi * w * w)))
    cell = torch.tensor([[[-0.1, 0.9 * d], [0.1, 1.1 * d]]], dtype=F64)
    near = d * (1 - 1e-6)
    pb = problem([[0.0, 0.0], [d * (1 + 1e-6), 0.0], [0.0, near]], walls=cell)
    pairs, walls = pb.first_interval_checked()
    assert pb.pairs == [(0, 1), (0, 2), (1, 2)]
    assert pairs.tolist() == [True, True, True]
    assert walls.tolist() == [True, True, False]  # agent 2 stands inside the cell
    bounds = pb.first_interval_log_bounds()
    now = -0.5 * near * near / (w * w) - math.log(2 * math.pi * w * w)
    assert float(bounds[0]) == pytest.approx(lb, abs=1e-12)  # farther than d: the bound
    assert float(bounds[2]) == pytest.approx(lb, abs=1e-12)
    assert float(bounds[1]) == pytest.approx(now, abs=1e-12)  # closer: no closer than now
    assert float(bounds[1]) > lb
    torch.testing.assert_close(pb.substep_pair_log_bounds()[:, 0, 0], bounds)
    torch.testing.assert_close(pb.substep_pair_log_bounds()[:, 0, 1:], pb.pair_log_bounds()[:, 1:])
    # without a kernel (a Dirac) two distinct points never overlap; one point is unchecked
    pairs, _ = problem([[0.0, 0.0], [0.01, 0.0], [0.0, 0.0]], width=None).first_interval_checked()
    assert pairs.tolist() == [True, False, True]
    # without motion there is no interval
    pairs, walls = problem([[0.0, 0.0], [1.0, 0.0]], motion=False).first_interval_checked()
    assert not bool(pairs.any()) and not bool(walls.any())


def _past_a_standing_person(representation, person_at, std, substeps):
    """A robot at 4 m/s (limit 4.5) with 0.4 s steps, heading along ``y = 0`` towards a
    person standing at ``person_at``, solved as Gaussian means (``method="al"``) or
    trajectory weights of 256 samples of spread ``std`` (``method="trajectory-dual"``):
    ``(problem, result)``."""
    from ergodic_dso.navigation.strategies import PlannerConfig, straight_line_prior

    T, dt = 8, 0.4
    cfg = PlannerConfig(horizon=T, dt=dt)
    robot = straight_line_prior(torch.tensor([0.0, 0.0]), torch.tensor([20.0, 0.0]), 4.0, cfg,
                                std=0.05 if representation == "gaussian" else std)
    person = _standing_person(T, person_at)
    mo = Motion.from_speeds([[0.0, 0.0], person_at], [4.5, 1.0], dt, substeps)
    opts = dict(collision_probability=0.01, radius=0.21, collision_width=0.21, motion=mo)
    if representation == "gaussian":
        pb = eds.CouplingProblem([robot, person], optimize=["mean", "fixed"], **opts)
        return pb, eds.solve(pb, tol=1e-3, max_outer=30, penalty=10.0)
    g = torch.Generator().manual_seed(0)
    parts = eds.ParticlePreference.from_preference(robot, 256, g, dt=dt)
    parts = eds.ParticlePreference(
        project_trajectories(parts.particles, mo.start[0], float(mo.max_step[0])),
        parts.log_weights, parts.bandwidth, validate=False)
    other = eds.ParticlePreference.from_preference(person, 64, g, dt=dt, anchored=True)
    pb = eds.CouplingProblem([robot, person], init=[parts, other],
                             optimize=["trajectory-weights", "fixed"], **opts)
    return pb, eds.solve(pb, method="trajectory-dual", tol=1e-3)


def _closest_in_first_interval(res, person_at):
    """The smallest distance from the person to the robot's intent on its first interval."""
    m0 = res.preferences[0].mean()[0]
    s = torch.linspace(0, 1, 101, dtype=F64)[:, None]
    return float(torch.linalg.vector_norm(s * m0 - torch.tensor(person_at, dtype=F64),
                                          dim=-1).min())


@pytest.mark.parametrize("representation", ["gaussian", "particles"])
def test_first_interval_keeps_a_close_pair_from_closing(representation):
    """Two agents already closer than their bound allows, one walking at the other: the
    first interval's rows (against the present's own overlap) keep the walker from passing
    through the one who stands, where a rule that skipped such pairs let it through. (5
    sub-steps: 1.8 m steps need them to keep 0.3 m between checked instants.)"""
    person_at = [0.5, 0.05]  # 0.5 m ahead, inside the 0.68 m the bound needs
    pb, res = _past_a_standing_person(representation, person_at, 1.0, 5)
    assert float(pb.first_interval_log_bounds()[0]) > float(pb.pair_log_bounds()[0, 0])
    assert float(pb.violation_report(pb.init)["substep_overlap"][:, 0].max()) > 1.0
    assert res.converged, res
    assert float(pb.violation_report(res.preferences)["substep_overlap"].max()) <= 1e-3
    assert _closest_in_first_interval(res, person_at) > 0.3


def _standing_person(T, at):
    return eds.GaussianPreference(torch.tensor([at], dtype=F64).expand(T, 2).clone(),
                                  (0.05 ** 2 * torch.eye(2, dtype=F64)).expand(T, 2, 2).clone())


@pytest.mark.parametrize("representation", ["gaussian", "particles"])
def test_first_interval_cannot_pass_through_a_person(representation):
    """A robot fast enough to pass a standing person within its first step (4 m/s, 0.4 s):
    its prior's first interval runs through the person while step 0 itself is clear (the
    Gaussian's; the samples' wider spread overlaps the person at step 0 too). The
    first interval's sub-steps see it (the prior violates them), and the solved plan,
    Gaussian (``method="al"``) or trajectory weights (``method="trajectory-dual"``), meets
    them: its intent keeps off the person all the way from where the robot stands."""
    person_at = [0.75, 0.08]
    # (the samples need a spread that puts some of them beside the person)
    pb, res = _past_a_standing_person(representation, person_at, 0.5, 1)
    assert bool(pb.first_interval_checked()[0].all())
    before = pb.violation_report(pb.init)
    if representation == "gaussian":
        assert float(before["overlap"].max()) == 0.0  # step 0 is clear ...
    assert float(before["substep_overlap"][:, 0].max()) > 10.0  # ... its interval is not
    assert res.converged, res
    after = pb.violation_report(res.preferences)
    assert float(after["substep_overlap"].max()) <= 1e-3
    # the intent from the present to step 0 passes the person farther than 0.2 m
    assert _closest_in_first_interval(res, person_at) > 0.2


def test_spread_rows_stop_a_plan_widening_past_a_person():
    """A person standing on the robot's line, the robot fast enough to pass them within its
    first step. Its spread free, the solve meets the first interval's rows by widening step
    0 (to metres) with its intent still through the person, and calls that converged; with
    the spread rows (``Motion.max_spread_step``) no plan through the person is reported
    feasible (this solve, on the saddle of the line, reports none)."""
    from ergodic_dso.navigation.strategies import PlannerConfig, straight_line_prior
    from ergodic_dso.problem.motion import spread_rows

    T, dt = 8, 0.4
    cfg = PlannerConfig(horizon=T, dt=dt)
    at = [0.75, 0.0]
    robot = straight_line_prior(torch.tensor([0.0, 0.0]), torch.tensor([20.0, 0.0]), 4.0, cfg,
                                std=0.05)
    person = _standing_person(T, at)

    def plan(spread):
        mo = Motion.from_speeds([[0.0, 0.0], at], [4.5, 1.0], dt, 1).with_spread_step(spread)
        pb = eds.CouplingProblem([robot, person], optimize=["mean+cov", "fixed"],
                                 collision_probability=0.01, radius=0.21,
                                 collision_width=0.21, motion=mo)
        res = eds.solve(pb, tol=1e-3, max_outer=30, penalty=10.0)
        m0 = res.preferences[0].mean()[0]
        s = torch.linspace(0, 1, 101, dtype=F64)[:, None]
        through = float(torch.linalg.vector_norm(s * m0 - torch.tensor(at, dtype=F64),
                                                 dim=-1).min()) < 0.2
        return pb, res, through

    def widest(res):
        return float(res.preferences[0].covariance()[0].diagonal().sqrt().max())

    _, free, through = plan(None)
    assert free.converged and through
    assert widest(free) > 1.0  # (from 0.05)
    c = 4.5 * dt
    pb, res, through = plan(c)
    assert "spread" in pb.violation_report(pb.init)
    assert not (through and res.max_violation <= 1e-3), res
    # (the solve reports no feasible plan here; the spread of its best one stays nearer c)
    L = res.preferences[0].cholesky.unsqueeze(0)
    assert float(spread_rows(L, pb.spread_anchor(), torch.tensor([c], dtype=F64)).max()) < 0.5
    assert widest(res) < 0.5 * widest(free)


def test_spread_rows_start_from_the_anchor():
    """With ``Motion.spread_anchor`` the first spread row measures step 0 from the anchor,
    not from the reference, on every evaluation path (the problem's rows equal those of
    :func:`spread_rows` at the anchor)."""
    from ergodic_dso.problem.motion import spread_rows

    base = _problem(["mean+cov", "mean+cov"], spread=True, walls=False)
    anchor = 0.2 * torch.eye(2, dtype=F64).expand(2, 2, 2).clone()
    anchor[1, 1, 0] = 0.05
    mo = Motion(base.motion.start, base.motion.max_step, 1, None, None,
                base.motion.max_spread_step, anchor)
    pb = eds.CouplingProblem(base.references, init=base.init, optimize=base.modes,
                             max_overlap=0.05, collision_width=0.2, motion=mo)
    agents = pb.spread_agents()
    assert agents == [0]  # (agent 1's bound is inf)
    torch.testing.assert_close(pb.spread_anchor(), anchor[agents])
    want = spread_rows(torch.stack([pb.init[i].cholesky for i in agents]), anchor[agents],
                       mo.max_spread_step[agents])
    got = pb.violation_report(pb.init)["spread"]
    torch.testing.assert_close(got, want.clamp_min(0.0))
    assert float(want[0, 0]) != float(spread_rows(
        torch.stack([pb.init[i].cholesky for i in agents]),
        torch.stack([pb.references[i].cholesky[0] for i in agents]),
        mo.max_spread_step[agents])[0, 0])


def test_trajectory_dual_backends_agree_through_a_door():
    """Robot and person head-on through a door (walls, two free agents of 128 and 96
    samples, the speed-bounded sub-steps): ``method="trajectory-dual"`` with its compiled
    kernels (the particles' wall masses, the table sweep, the subproblem duals) and with
    torch operations ends at the same plan: both converged within ``tol``, objectives
    within 1e-4 (relative), weights within 1e-3 (l1) per agent."""
    pytest.importorskip("numba")
    from ergodic_dso.navigation.strategies import PlannerConfig, straight_line_prior

    T, dt = 12, 0.4
    cfg = PlannerConfig(horizon=T, dt=dt)
    robot = straight_line_prior(torch.tensor([-3.0, 0.0]), torch.tensor([3.0, 0.0]), 1.2, cfg,
                                std=0.4)
    person = straight_line_prior(torch.tensor([3.0, 0.1]), torch.tensor([-3.0, 0.1]), 1.2, cfg,
                                 std=0.4)
    door = torch.tensor([[[-0.2, -4.0], [0.2, -1.0]], [[-0.2, 1.0], [0.2, 4.0]]], dtype=F64)
    mo = Motion.from_speeds([[-3.0, 0.0], [3.0, 0.1]], [1.5, 1.8], dt, 2)
    g = torch.Generator().manual_seed(1)
    parts = [eds.ParticlePreference.from_preference(p, n, g, dt=dt)
             for p, n in ((robot, 128), (person, 96))]
    parts = [eds.ParticlePreference(project_trajectories(q.particles, mo.start[i],
                                                         float(mo.max_step[i])),
                                    q.log_weights, q.bandwidth, validate=False)
             for i, q in enumerate(parts)]
    pb = eds.CouplingProblem([robot, person], init=parts, walls=door, max_wall_mass=0.02,
                             optimize=["trajectory-weights"] * 2, collision_probability=0.02,
                             radius=0.3, collision_width=0.3, motion=mo)
    a = eds.solve(pb, method="trajectory-dual", tol=1e-3, backend="numba")
    b = eds.solve(pb, method="trajectory-dual", tol=1e-3, backend="torch")
    assert a.converged and b.converged, (a, b)
    assert a.max_violation <= 1e-3 and b.max_violation <= 1e-3
    assert a.objective == pytest.approx(b.objective, rel=1e-4)
    assert a.objective > 1e-3  # (the bounds bind: the weights moved)
    for p, q in zip(a.preferences, b.preferences, strict=True):
        wp, wq = p.log_weights[0].double().exp(), q.log_weights[0].double().exp()
        assert float((wp - wq).abs().sum()) <= 1e-3
