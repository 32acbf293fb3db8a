"""Safety bounds of ``1e-30`` to ``1e-300`` (valid, if extreme) are solved or reported
infeasible, per step and aggregated, for Gaussian and particle problems; never a failed
solve, a NaN or an internal exception.

Each outcome is checked independently of the solver: the returned preferences' overlaps by
:func:`~ergodic_dso.measures.overlaps.log_overlap` and their wall masses by
:func:`~ergodic_dso.measures.walls.wall_mass`, in float64 and in log space (a bound of
``1e-300`` against overlaps of ``1e-30`` is a ratio of ``1e270``), against the bound; or, for
a reported infeasibility, the status ``"infeasible"`` with a message that says so (or the
solver's ``ValueError`` naming the infeasible bound). The head-on Gaussian problem is
feasible at every bound (the means can move apart), and there the solve must not report it
infeasible.

A converged solve meets the bound to the solver's tolerance. Several of these augmented
Lagrangian solves end at their iteration limit instead (measured: the objective still falls
from 40 to 80 outer iterations, by 0.3 to 1 %), and where the last iterate stands then is a
matter of round-off: two evaluation paths whose objectives differ in the last bit (the
fused and the NumPy evaluation) end at violations of ``3e-6`` and ``2e-4``. For those the
test asks what holds on any CPU: the reported ``max_violation`` is the violation measured
independently, and it is within 1 % of the bound.
"""

from __future__ import annotations

import math

import pytest
import torch
from test_solver import TOL, corridor, head_on

import ergodic_dso as eds
from ergodic_dso.measures.overlaps import log_overlap
from ergodic_dso.measures.walls import wall_mass
from ergodic_dso.solvers import pick_method

F64 = torch.float64
BOUNDS = [1e-300, 1e-100, 1e-30]


def _problem(kind: str, bound: float, aggregate: bool, dtype: torch.dtype):
    priors = head_on(dtype=dtype)
    kw: dict = {}
    if kind == "gaussian-walls":
        kw["walls"] = corridor(dtype)
    if kind.startswith("particles"):
        priors = [
            eds.ParticlePreference.from_preference(
                p, 64, generator=torch.Generator().manual_seed(i)
            )
            for i, p in enumerate(priors)
        ]
    if kind == "particles-trajectory":
        start = [[-1.3, -0.15], [1.34, 0.15]]
        kw["optimize"] = ["trajectory-weights"] * 2
        kw["motion"] = eds.Motion.from_speeds(start, [10.0, 10.0], 0.2)
    return eds.CouplingProblem(priors, max_overlap=bound, aggregate=aggregate, **kw)


def _log_ratios(
    problem: eds.CouplingProblem, prefs, bound: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``log(<P_i, P_j> / bound)`` for every pair and step, and ``P_i(W) / p_wall`` for every
    free agent and step (empty without walls), in float64 by the public measures."""
    p64 = [p.to(dtype=F64) for p in prefs]
    lr = [log_overlap(p64[i], p64[j]) - math.log(bound) for i, j in problem.pairs]
    walls = torch.zeros(0, dtype=F64)
    if problem.walls is not None:
        w64 = problem.walls.to(dtype=F64)
        walls = torch.cat([wall_mass(p64[i], w64) for i in problem.free_agents])
        walls = walls / problem.max_wall_mass
    return torch.cat(lr), walls


def _assert_met(
    problem: eds.CouplingProblem, res: eds.SolveResult, bound: float, tol: float
) -> None:
    """The bound met to ``tol`` (relative), re-measured in float64; a float32 solve gets the
    round-off of its log-overlaps on top, ``1e-6 |log bound|`` nats (8 float32 ulps: the
    spacing of float32 numbers near ``log 1e-300 = -690.8`` is ``6e-5``)."""
    log_r, walls = _log_ratios(problem, res.preferences, bound)
    assert not bool(torch.isnan(log_r).any() or (log_r == math.inf).any())
    slack = 1e-6 * abs(math.log(bound)) if problem.dtype == torch.float32 else 0.0
    if problem.aggregate:
        # log(sum_k r_k + sum_l u_l) <= log(T (1 + tol))
        total = torch.logsumexp(torch.cat([log_r, walls.log()]), 0)
        assert float(total) <= math.log(problem.T) + math.log1p(tol) + slack, float(total)
    else:
        assert float(log_r.max()) <= math.log1p(tol) + slack, float(log_r.max())
        if walls.numel():
            assert float(walls.max()) <= 1.0 + tol, float(walls.max())


def _measured_violation(problem: eds.CouplingProblem, res: eds.SolveResult, bound: float) -> float:
    """The relative violation of ``res``'s preferences, measured as :func:`_assert_met` does
    (``exp(excess) - 1`` of the largest log-ratio, or of the aggregated log-sum over ``log
    T``; 0 when met)."""
    log_r, walls = _log_ratios(problem, res.preferences, bound)
    if problem.aggregate:
        total = torch.logsumexp(torch.cat([log_r, walls.log()]), 0)
        excess = float(total) - math.log(problem.T)
    else:
        excess = float(log_r.max())
        if walls.numel():
            excess = max(excess, math.log(float(walls.max())))
    return math.expm1(max(excess, 0.0))


def _assert_outcome(
    problem: eds.CouplingProblem, res: eds.SolveResult, bound: float, tol: float
) -> None:
    """Converged: the bound met to ``tol``. At the iteration limit: the violation reported as
    measured (to the float32 slack of :func:`_assert_met`) and within 1 %."""
    if res.status != "max_iterations":
        _assert_met(problem, res, bound, tol)
        return
    measured = _measured_violation(problem, res, bound)
    slack = 1e-6 * abs(math.log(bound)) if problem.dtype == torch.float32 else 1e-9
    assert abs(measured - res.max_violation) <= slack + 1e-6 * res.max_violation, (
        measured, res.max_violation)
    assert measured <= 1e-2, measured


CASES = [
    (kind, bound, agg, dtype)
    for kind, dtypes in [
        ("gaussian", (F64, torch.float32)),
        ("gaussian-walls", (F64, torch.float32)),
        ("particles", (F64, torch.float32)),
    ]
    for dtype in dtypes
    for bound in BOUNDS
    for agg in (True, False)
] + [("particles-trajectory", bound, False, F64) for bound in BOUNDS]


@pytest.mark.parametrize(
    "kind, bound, aggregate, dtype",
    CASES,
    ids=[f"{k}-{b:g}-{'agg' if a else 'step'}-{str(t)[6:]}" for k, b, a, t in CASES],
)
def test_tiny_bound_is_solved_or_reported_infeasible(kind, bound, aggregate, dtype):
    problem = _problem(kind, bound, aggregate, dtype)
    try:
        res = eds.solve(problem)
    except ValueError as exc:  # the particles' own check: no reweighting meets the bound
        assert kind.startswith("particles") and "infeasible" in str(exc), exc
        return
    assert res.status != "failed", res.message
    assert math.isfinite(res.objective)
    assert not math.isnan(res.max_violation)
    for p in res.preferences:
        assert bool(torch.isfinite(p.mean()).all())
    if res.status == "infeasible":
        assert "cannot be met" in res.message, res.message
        # the Gaussian head-on problem is feasible at every bound (the means move apart)
        assert kind != "gaussian", res.message
        return
    tol = TOL if res.method == "al" else 1e-2  # the dual solvers' default tolerance
    _assert_outcome(problem, res, bound, tol)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_aggregated_bound_of_1e300_is_solved(dtype):
    """The case the issue reported (``aggregate=True, max_overlap=1e-300`` failed at
    iteration 0): solved (see the module docstring for a solve at its iteration limit), the
    objective above the per-step problem's lower bound 0 and, where the per-step solve met
    its bound (a feasible point of the weaker aggregated constraint), not above it."""
    agg = eds.solve(_problem("gaussian", 1e-300, True, dtype))
    step = eds.solve(_problem("gaussian", 1e-300, False, dtype))
    assert agg.status in ("converged", "max_iterations") and step.status != "failed"
    _assert_outcome(_problem("gaussian", 1e-300, True, dtype), agg, 1e-300, TOL)
    assert 0.0 < agg.objective
    if step.max_violation <= TOL:
        assert agg.objective <= step.objective * (1 + 1e-3)


def test_dual_solvers_decline_tiny_bounds_with_a_reason():
    """The dual solvers work in ratio units ``K / b``: beyond their range ``auto`` takes the
    augmented Lagrangian and an explicit ``method`` is refused, naming the alternative."""
    problem = _problem("particles", 1e-30, False, F64)
    assert pick_method(problem) == "al"
    with pytest.raises(ValueError, match="method='al'"):
        eds.solve(problem, method="dual")
    traj = _problem("particles-trajectory", 1e-100, False, F64)
    assert pick_method(traj) == "al"
    with pytest.raises(ValueError, match="method='al'"):
        eds.solve(traj, method="trajectory-dual")
    # a moderate bound stays with the duals
    assert pick_method(_problem("particles", 1e-12, False, F64)) == "dual"
    assert pick_method(_problem("particles-trajectory", 1e-30, False, F64)) == (
        "trajectory-dual"
    )


def test_aggregated_particle_infeasibility_is_refused_up_front():
    """With the aggregated constraint the closest-pair check sums over the steps: a bound
    that single steps cannot meet but the budget can is not refused, one that the smallest
    achievable overlaps already exceed is."""
    priors = [
        eds.ParticlePreference(torch.zeros(3, 4, 2, dtype=F64), bandwidth=0.1),
        eds.ParticlePreference(torch.zeros(3, 4, 2, dtype=F64), bandwidth=0.1),
    ]
    # coincident particles: every overlap is K_max = 1 / (2 pi 0.02) = 7.96
    kmax = 1.0 / (2 * math.pi * 0.02)
    fine = eds.CouplingProblem(priors, max_overlap=kmax * 1.01, aggregate=True)
    assert eds.solve(fine).status == "converged"
    per_step = eds.CouplingProblem(priors, max_overlap=kmax * 0.5)
    with pytest.raises(ValueError, match="infeasible safety bound for agents"):
        eds.solve(per_step)
    tight = eds.CouplingProblem(priors, max_overlap=kmax * 0.5, aggregate=True)
    with pytest.raises(ValueError, match="infeasible aggregated safety bound"):
        eds.solve(tight)
    generous = eds.CouplingProblem(
        priors, max_overlap=kmax * 0.5, aggregate=True, budget=2 * 3 * 1.01
    )
    assert eds.solve(generous).status == "converged"
