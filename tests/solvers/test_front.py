"""Tests for the front door :func:`ergodic_dso.solve`: ``method="auto"``, the registry, the
result's status and method.

* ``method="auto"`` (the default) runs the dual solver on weights-only particle problems
  without motion, the trajectory-weight dual on trajectory-weight problems with motion, and
  the augmented Lagrangian otherwise (Gaussian problems, positions that move, a smoothness
  term, options only the augmented Lagrangian takes); the result is the explicit method's,
  bit for bit, and ``result.method`` names it.
* :class:`~ergodic_dso.solvers.Status` is a ``str``: comparisons with the status strings,
  f-strings, ``repr`` of the result and JSON records read as before.
* :func:`~ergodic_dso.solvers.result.build_result` counts only the aggregated constraint
  where there is one.
"""

from __future__ import annotations

import json

import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.solvers import SOLVERS, Status, pick_method
from ergodic_dso.solvers.result import build_result, max_violation

F64 = torch.float64
T = 6


def _prior(x0, x1, s=0.3):
    m = torch.linspace(0, 1, T, dtype=F64)[:, None] * (torch.tensor(x1) - torch.tensor(x0))
    m = m + torch.tensor(x0)
    return eds.GaussianPreference(m.double(), s**2 * torch.eye(2, dtype=F64).expand(T, 2, 2))


def _priors():
    return _prior([-1.0, 0.0], [1.0, 0.0]), _prior([1.0, 0.05], [-1.0, 0.0])


def _particles(N=48):
    pa, pb = _priors()
    return [
        eds.ParticlePreference.from_preference(p, N, generator=torch.Generator().manual_seed(k))
        for k, p in enumerate((pa, pb), start=1)
    ]


def _weights_problem(**kw):
    return eds.CouplingProblem(
        _particles(), collision_probability=0.05, optimize=["weights", "weights"], **kw
    )


def _trajectory_problem():
    pa, pb = _priors()
    motion = eds.Motion(
        start=torch.tensor([[-1.2, 0.0], [1.2, 0.05]], dtype=F64),
        max_step=torch.tensor([0.6, 0.6], dtype=F64),
        substeps=1,
    )
    feasible = [
        eds.ParticlePreference(
            eds.project_trajectories(p.particles, motion.start[i], float(motion.max_step[i])),
            p.log_weights[:1].expand(T, -1),
            p.bandwidth,
            validate=False,
            normalize=True,
        )
        for i, p in enumerate(_particles())
    ]
    return eds.CouplingProblem(
        [pa, pb],
        init=feasible,
        collision_probability=0.05,
        optimize=["trajectory-weights"] * 2,
        motion=motion,
    )


def _same(a: eds.SolveResult, b: eds.SolveResult) -> None:
    assert a.objective == b.objective
    assert a.max_violation == b.max_violation
    assert a.status == b.status and a.iterations == b.iterations
    for p, q in zip(a.preferences, b.preferences, strict=True):
        assert torch.equal(p.log_weights, q.log_weights)


def test_auto_picks_dual_on_weights_only_particles():
    problem = _weights_problem()
    assert pick_method(problem) == "dual"
    auto, dual = eds.solve(problem), eds.solve(problem, method="dual")
    assert auto.method == "dual" and dual.method == "dual"
    _same(auto, dual)


def test_auto_picks_trajectory_dual_on_trajectory_weights_with_motion():
    problem = _trajectory_problem()
    assert pick_method(problem) == "trajectory-dual"
    auto = eds.solve(problem)
    explicit = eds.solve(problem, method="trajectory-dual")
    assert auto.method == "trajectory-dual"
    _same(auto, explicit)


def test_auto_picks_al_on_gaussian_problems():
    problem = eds.CouplingProblem(list(_priors()), collision_probability=0.05)
    assert pick_method(problem) == "al"
    auto, al = eds.solve(problem), eds.solve(problem, method="al")
    assert auto.method == "al"
    assert auto.objective == al.objective and auto.max_violation == al.max_violation
    for p, q in zip(auto.preferences, al.preferences, strict=True):
        assert torch.equal(p.mean(), q.mean()) and torch.equal(p.covariance(), q.covariance())


@pytest.mark.parametrize(
    "case",
    ["positions-smoothness", "smoothness", "al-option", "trajectory-without-motion"],
)
def test_auto_picks_al_where_the_duals_do_not_apply(case):
    options = {}
    if case == "positions-smoothness":  # moving particles ("moving") take no smoothness
        problem = eds.CouplingProblem(
            _particles(), collision_probability=0.05, optimize=["weights+positions"] * 2,
            smoothness=1.0,
        )
    elif case == "smoothness":
        problem = _weights_problem(smoothness=1.0)
    elif case == "al-option":
        problem, options = _weights_problem(), {"max_outer": 3}
    else:
        pa, pb = _priors()
        problem = eds.CouplingProblem(
            [pa, pb], init=_particles(), collision_probability=0.05,
            optimize=["trajectory-weights"] * 2,
        )
    assert pick_method(problem, **options) == "al"


def test_auto_with_an_al_option_is_the_al():
    problem = _weights_problem()
    auto = eds.solve(problem, max_outer=2)
    al = eds.solve(problem, method="al", max_outer=2)
    assert auto.method == "al"
    _same(auto, al)


def test_unknown_method_names_auto():
    with pytest.raises(ValueError, match="'auto'"):
        eds.solve(_weights_problem(), method="nope")


def test_a_registered_solver_runs_by_name():
    calls = []

    def mine(problem, **options):
        calls.append(options)
        return SOLVERS["dual"](problem)

    SOLVERS["mine"] = mine
    try:
        res = eds.solve(_weights_problem(), method="mine", tol=1e-3)
    finally:
        del SOLVERS["mine"]
    assert calls == [{"tol": 1e-3}] and res.method == "mine"


def test_status_is_a_string():
    res = eds.solve(_weights_problem())
    assert isinstance(res.status, Status) and isinstance(res.status, str)
    assert res.status == "converged" and res.converged
    assert f"{res.status}" == "converged" and str(res.status) == "converged"
    assert repr(res).startswith("SolveResult(status='converged'")
    assert json.loads(json.dumps({"status": res.status})) == {"status": "converged"}
    assert eds.solve(_weights_problem(), method="ibr").status == "unconstrained"


def test_result_takes_a_status_string():
    res = build_result([], 0.0, {}, torch.zeros(0), status="infeasible")
    assert res.status is Status.INFEASIBLE and not res.converged
    with pytest.raises(ValueError):
        build_result([], 0.0, {}, torch.zeros(0), status="nonsense")


def test_max_violation_counts_the_aggregate_alone():
    viol = {"overlap": torch.tensor([0.5]), "aggregate": torch.tensor([0.1])}
    assert max_violation(viol) == pytest.approx(0.1)
    assert max_violation({"overlap": torch.tensor([0.5]), "wall": torch.zeros(0)}) == 0.5
    assert max_violation({}) == 0.0


def test_an_option_of_another_method_names_it_and_why_auto_chose():
    gaussian = eds.CouplingProblem(list(_priors()), collision_probability=0.05)
    with pytest.raises(ValueError) as info:
        eds.solve(gaussian, backend="numba")
    msg = str(info.value)
    assert "solve(method='al') takes no option 'backend'" in msg
    assert "an option of method='dual'/'trajectory-dual'" in msg
    # method="auto" says why the dual solver declined the problem
    assert "'dual':" in msg and "ParticlePreference" in msg
    with pytest.raises(ValueError,
                       match="'backend' \\(an option of method='dual'/'trajectory-dual'\\)$"):
        eds.solve(gaussian, method="al", backend="numba")
    with pytest.raises(ValueError, match="'n_iterations' \\(an option of no method\\)"):
        eds.solve(_weights_problem(), method="ibr", n_iterations=3)
