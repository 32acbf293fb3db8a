"""solve_batch: independent scenes merged into one problem give the one-by-one plans.

The merged objective is separable by scene, so the batched optimum is the tuple of the
scenes' optima; the two solves stop at different points inside the solver's tolerances,
hence the stated tolerances below (5-100x the measured differences).
"""

from __future__ import annotations

import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.solvers.batched import StackedProblem, merge_problems, solve_batch

T = 5
# Tight settings so that both solves land next to the exact optimum.
TIGHT = {"tol": 1e-6, "ftol": 1e-10}
# Measured on these scenes: objectives within 1e-6 (relative), plans within 4e-6; float32
# against float64: objectives within 8e-5, plans within 2e-3.
OBJ_RTOL = 1e-5  # relative difference of a scene's objective, batched vs one by one
PLAN_ATOL = 2e-4  # means (m), covariances (m^2) and particle weights
F32_OBJ_RTOL = 5e-4  # float32 against float64 batched plans
F32_PLAN_ATOL = 1e-2


def _line(start, goal, speed=1.0, std=0.3, dtype=torch.float64):
    return eds.GaussianPreference.straight_line(
        torch.tensor(start, dtype=dtype),
        torch.tensor(goal, dtype=dtype),
        speed,
        0.5,
        T,
        std=std,
        diffusion=0.02,
        dtype=dtype,
    )


def gaussian_scenes(dtype=torch.float64) -> list[eds.CouplingProblem]:
    """Three head-on scenes with other bounds: a collision probability, another probability
    with other radii and a third agent, and a raw per-step overlap bound that varies in t."""
    a = [
        _line([-1.5, 0.05], [1.5, 0.0], dtype=dtype),
        _line([1.5, 0.0], [-1.5, 0.0], 1.2, dtype=dtype),
    ]
    b = [
        _line([-1.5, -0.1], [1.5, 0.1], 1.1, dtype=dtype),
        _line([1.5, 0.1], [-1.5, -0.1], dtype=dtype),
        _line([0.1, -1.5], [0.0, 1.5], 0.9, std=0.25, dtype=dtype),
    ]
    c = [
        _line([-1.2, 0.2], [1.8, 0.0], dtype=dtype),
        _line([1.8, -0.1], [-1.2, 0.1], 1.3, dtype=dtype),
    ]
    bound = torch.linspace(0.05, 0.1, T, dtype=torch.float64)
    return [
        eds.CouplingProblem(a, collision_probability=0.02, radius=0.3),
        eds.CouplingProblem(b, collision_probability=0.01, radius=[0.3, 0.25, 0.35]),
        eds.CouplingProblem(c, max_overlap=bound),
    ]


def particle_scenes(dtype=torch.float64) -> list[eds.CouplingProblem]:
    out = []
    for seed, frac in ((0, 0.3), (1, 0.5)):
        g = torch.Generator().manual_seed(seed)
        priors = [
            _line([-1.5, 0.0], [1.5, 0.0], dtype=dtype),
            _line([1.5, 0.1], [-1.5, 0.0], 1.2, dtype=dtype),
        ]
        parts = [eds.ParticlePreference.from_preference(p, 48, g, bandwidth=0.1) for p in priors]
        prior = float(eds.overlap(parts[0], parts[1]).max())
        out.append(eds.CouplingProblem(priors, init=parts, max_overlap=frac * prior))
    return out


def _plans_close(p, q, atol):
    for x, y in zip(p.preferences, q.preferences, strict=True):
        if isinstance(x, eds.GaussianPreference):
            torch.testing.assert_close(x.mean(), y.mean().to(x.dtype), atol=atol, rtol=0)
            torch.testing.assert_close(
                x.covariance(), y.covariance().to(x.dtype), atol=atol, rtol=0
            )
        else:
            torch.testing.assert_close(x.weights, y.weights.to(x.dtype), atol=atol, rtol=0)


@pytest.mark.parametrize("make", [gaussian_scenes, particle_scenes], ids=["gaussian", "particles"])
def test_batch_equals_one_by_one(make):
    problems = make()
    one = [eds.solve(p, **TIGHT) for p in problems]
    batch = solve_batch(problems, **TIGHT)
    assert len(batch) == len(problems)
    for p, r1, rb in zip(problems, one, batch, strict=True):
        assert rb.status == "converged", rb
        assert rb.max_violation <= TIGHT["tol"]
        assert r1.max_violation <= TIGHT["tol"]
        assert abs(rb.objective - r1.objective) <= OBJ_RTOL * abs(r1.objective)
        _plans_close(r1, rb, PLAN_ATOL)
        # per-scene reports are the scene's own
        rep = p.violation_report(rb.preferences)
        assert rep.keys() == rb.violations.keys()
        for k in rep:
            torch.testing.assert_close(rep[k], rb.violations[k])
        assert rb.multipliers.shape == r1.multipliers.shape
        assert len(rb.preferences) == p.A
    # the batch's objective is the sum of the scenes'
    assert sum(r.objective for r in batch) == pytest.approx(
        sum(r.objective for r in one), rel=OBJ_RTOL
    )


def test_float32_batch_matches_float64():
    p64 = gaussian_scenes(torch.float64)
    r64 = solve_batch(p64, tol=1e-5, ftol=1e-9)
    # float32 problems, and float64 problems solved in float32
    r32 = solve_batch(gaussian_scenes(torch.float32), tol=1e-4, ftol=1e-7)
    r32b = solve_batch(p64, dtype=torch.float32, tol=1e-4, ftol=1e-7)
    for a, b, c in zip(r64, r32, r32b, strict=True):
        assert b.preferences[0].dtype == torch.float32
        assert c.preferences[0].dtype == torch.float64  # returned in the scene's dtype
        for r in (b, c):
            assert r.max_violation <= 1e-3
            assert abs(r.objective - a.objective) <= F32_OBJ_RTOL * abs(a.objective)
            _plans_close(a, r, F32_PLAN_ATOL)


def test_bad_batches_raise():
    g = gaussian_scenes()
    eye = torch.eye(2, dtype=torch.float64)
    short = eds.CouplingProblem(
        [
            eds.GaussianPreference(
                torch.zeros(T - 1, 2, dtype=torch.float64), 0.1 * eye.expand(T - 1, 2, 2)
            )
        ]
    )
    with pytest.raises(ValueError, match="T, d"):
        solve_batch([g[0], short])
    walls = eds.Walls(torch.tensor([[[-0.1, 0.5], [0.1, 2.0]]], dtype=torch.float64))
    walled = eds.CouplingProblem(g[0].priors, collision_probability=0.02, walls=walls)
    with pytest.raises(ValueError, match="walls"):
        solve_batch([g[0], walled])
    agg = eds.CouplingProblem(g[0].priors, collision_probability=0.02, aggregate=True)
    with pytest.raises(ValueError, match="aggregated"):
        solve_batch([g[0], agg])
    with pytest.raises(ValueError, match="dtype"):
        solve_batch([g[0], gaussian_scenes(torch.float32)[0]])
    with pytest.raises(ValueError, match="at least one"):
        solve_batch([])
    with pytest.raises(ValueError, match="one entry per problem"):
        solve_batch(g, warm_start=[None])


def _perturbed_variables(problem, seed=0):
    g = torch.Generator().manual_seed(seed)
    v = problem.variables()
    with torch.no_grad():
        for x in v:
            x.add_(0.1 * torch.randn(x.shape, generator=g, dtype=x.dtype))
    return v


def _mixed_gaussian_problem(cls):
    prefs = [
        _line([-1.5, 0.05], [1.5, 0.0]),
        _line([1.5, 0.0], [-1.5, 0.0], 1.2),
        _line([0.1, -1.5], [0.0, 1.5], 0.9),
    ]
    return cls(
        prefs,
        optimize=["mean+cov", "mean", "fixed"],
        collision_probability=0.02,
        collision_width=0.1,
        smoothness=0.5,
    )


def _particle_problem(cls):
    p = particle_scenes()[0]
    return cls(p.priors, init=p.init, optimize=["weights", "fixed"], max_overlap=0.05)


@pytest.mark.parametrize(
    "make", [_mixed_gaussian_problem, _particle_problem], ids=["gaussian", "particles"]
)
def test_stacked_evaluation_equals_base(make):
    base, stacked = make(eds.CouplingProblem), make(StackedProblem)
    assert stacked.stacked
    vb, vs = _perturbed_variables(base), _perturbed_variables(stacked)
    sb, ss = base.evaluate(vb), stacked.evaluate(vs)
    torch.testing.assert_close(ss.objective, sb.objective, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ss.constraints, sb.constraints, rtol=1e-12, atol=1e-12)
    w = torch.linspace(0.5, 1.5, sb.constraints.numel(), dtype=torch.float64)
    (sb.objective + (w * sb.constraints).sum()).backward()
    (ss.objective + (w * ss.constraints).sum()).backward()
    for a, b in zip(vb, vs, strict=True):
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-10, atol=1e-12)
    for a, b in zip(sb.preferences, ss.preferences, strict=True):
        torch.testing.assert_close(b.mean(), a.mean(), rtol=1e-12, atol=1e-12)


def test_merge_layout_and_warm_start():
    problems = gaussian_scenes()
    merged, layout = merge_problems(problems)
    assert merged.A == sum(p.A for p in problems)
    assert layout.agent_offsets == [0, 2, 5]
    # pairs stay inside scenes, with each scene's own bounds
    assert merged.pairs == [(0, 1), (2, 3), (2, 4), (3, 4), (5, 6)]
    torch.testing.assert_close(merged.bound(2, 4), problems[1].bound(0, 2))
    torch.testing.assert_close(merged.bound(5, 6), problems[2].bound(0, 1))
    cold = solve_batch(problems, tol=1e-5)
    warm = solve_batch(problems, tol=1e-5, warm_start=cold)
    assert all(r.converged for r in warm)
    assert warm[0].evaluations < cold[0].evaluations
    for a, b in zip(cold, warm, strict=True):
        assert abs(a.objective - b.objective) <= 1e-4 * abs(a.objective)


def test_ibr_runs_scene_by_scene():
    problems = particle_scenes()
    batch = solve_batch(problems, method="ibr", n_iters=5)
    for p, r in zip(problems, batch, strict=True):
        ref = eds.solve(p, method="ibr", n_iters=5)
        torch.testing.assert_close(r.preferences[0].log_weights, ref.preferences[0].log_weights)


def test_ibr_on_merged_problem_respects_pairs():
    """ibr on the merged problem (pairs only inside scenes) equals ibr scene by scene: an
    agent's update sees only its own pairs (it raised a KeyError on merged problems)."""
    problems = particle_scenes()
    merged, layout = merge_problems(problems)
    got = eds.solve(merged, method="ibr", n_iters=5)
    for s, p in enumerate(problems):
        ref = eds.solve(p, method="ibr", n_iters=5)
        for k in range(p.A):
            torch.testing.assert_close(
                got.preferences[layout.agent_offsets[s] + k].log_weights,
                ref.preferences[k].log_weights,
                rtol=1e-12,
                atol=1e-12,
            )


def test_batch_with_shared_walls():
    """Particle weights with binding walls: the batched and one-by-one solves reach the same
    plan (measured 4e-7 apart in relative objective), every constraint met to ``tol``.

    At this tight ``tol`` (1e-6) the KKT stopping rule is at the edge of what the problem's
    rounding allows: on some CPUs (``ATEN_CPU_CAPABILITY=default``) both the batched and a
    one-by-one solve stop at ``max_outer`` with the constraints met and the plans the same,
    on others they stop ``converged``. The test asserts what holds on every CPU."""
    walls = eds.Walls(torch.tensor([[[-0.5, 0.35], [0.5, 2.0]]], dtype=torch.float64))
    problems = [
        eds.CouplingProblem(p.priors, init=p.init, max_overlap=p.bound(0, 1), walls=walls)
        for p in particle_scenes()
    ]
    # the walls bind: the priors put more than max_wall_mass inside them
    assert float(problems[0].wall_masses(problems[0].init).max()) > problems[0].max_wall_mass
    opts = TIGHT
    one = [eds.solve(p, **opts) for p in problems]
    batch = solve_batch(problems, **opts)
    for p, r1, rb in zip(problems, one, batch, strict=True):
        assert rb.status in ("converged", "max_iterations"), rb
        assert rb.max_violation <= TIGHT["tol"]
        assert abs(rb.objective - r1.objective) <= OBJ_RTOL * abs(r1.objective)
        _plans_close(r1, rb, PLAN_ATOL)
        # multipliers: pairs x T then agents x T, like the scene's own solve
        assert rb.multipliers.shape == r1.multipliers.shape == ((1 + p.A) * T,)
        torch.testing.assert_close(rb.multipliers, r1.multipliers, atol=1e-2, rtol=1e-1)


def _walled_particle_scenes():
    walls = eds.Walls(torch.tensor([[[-0.5, 0.35], [0.5, 2.0]]], dtype=torch.float64))
    return [
        eds.CouplingProblem(p.priors, init=p.init, max_overlap=p.bound(0, 1), walls=walls)
        for p in particle_scenes()
    ]


@pytest.mark.parametrize("vectorize", [True, False], ids=["stacked", "loop"])
def test_merged_constraints_are_the_scenes_constraints(vectorize):
    """The layout, exactly: the merged constraint vector, gathered by the layout, is every
    scene's own constraint vector (pairs x steps, then walls), at any point."""
    problems = _walled_particle_scenes()
    merged, layout = merge_problems(problems, vectorize=vectorize)
    v = _perturbed_variables(merged, seed=3)
    with torch.no_grad():
        state = merged.evaluate(v)
        for p, off, index in zip(
            problems, layout.agent_offsets, layout.constraint_index, strict=True
        ):
            own = p.constraint_values(state.preferences[off : off + p.A])
            assert bool((index >= 0).all())
            torch.testing.assert_close(state.constraints[index], own, rtol=1e-12, atol=1e-12)
        total = sum(
            float(p.divergence_terms(state.preferences[off : off + p.A]).sum())
            for p, off in zip(problems, layout.agent_offsets, strict=True)
        )
        assert float(state.objective) == pytest.approx(total, rel=1e-12)


def test_batch_with_shared_walls_loose():
    """Walls that bind, at a looser tolerance (the tight version above is a known solver
    gap; here both solves may stop at max_iterations with the constraints met). Measured:
    objectives within 5e-6 (relative), plans within 4e-6."""
    problems = _walled_particle_scenes()
    assert float(problems[0].wall_masses(problems[0].init).max()) > problems[0].max_wall_mass
    opts = {"tol": 1e-4, "ftol": 1e-9}
    one = [eds.solve(p, **opts) for p in problems]
    batch = solve_batch(problems, **opts)
    for p, r1, rb in zip(problems, one, batch, strict=True):
        assert rb.max_violation <= opts["tol"] and r1.max_violation <= opts["tol"]
        assert abs(rb.objective - r1.objective) <= 20 * OBJ_RTOL * abs(r1.objective)
        _plans_close(r1, rb, 5 * PLAN_ATOL)
        assert rb.multipliers.shape == r1.multipliers.shape == ((1 + p.A) * T,)
        # the walls bind in the batch too: positive wall multipliers
        assert float(rb.multipliers[T:].max()) > 0
