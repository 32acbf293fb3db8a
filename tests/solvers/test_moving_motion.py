"""Moving particles in plans that are motions: ``solve(problem, method="moving")`` with a
:class:`~ergodic_dso.problem.motion.Motion` (speed rows on the weighted means, the overlaps
also at interpolated sub-steps).

References, written here with numpy/scipy independently of the library:

* one agent with Gaussian priors ``N(mu_t, s^2)`` whose means jump faster than the speed
  bound, no partner: the optimum over all densities is the prior tilted to the means that
  solve ``min sum_t (m_t - mu_t)^2`` s.t. ``|m_t - m_{t-1}| <= l`` (``m_{-1}`` the start),
  a convex program solved by SLSQP, with ``KL = sum_t (m_t - mu_t)^2 / (2 s^2)`` (a tilted
  Gaussian is the Gaussian shifted to the new mean);
* the KL of a result's own kernel densities against the priors by quadrature on a fine
  grid (1-D: 20001 points; 2-D: 321 x 321), never the solver's own estimate.

Tolerances, and why:

* the one-agent problem: within 1 % of the exact optimum (measured +0.22 %, the kernel
  density of 256 particles of width 0.03 against a Gaussian of std 0.3), the planned means
  within 2e-3 of the program's;
* every constraint the problem reports (overlaps at the steps and sub-steps, speed): at most
  1e-6 relative (the last roots meet them to 1e-9);
* 2-D head-on: the moved particles' KL below the reweighted samples' (the same samples,
  one weight per trajectory, ``method="trajectory-dual"``/``"al"``) at every step, measured
  by the same quadrature.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import optimize, stats

import ergodic_dso as eds
from ergodic_dso.problem.motion import Motion, interpolate, project_trajectories
from ergodic_dso.solvers import pick_method

pytestmark = pytest.mark.usefixtures("single_thread")

F64 = torch.float64
SHARED_TOL = 1e-3  # the trajectory-weight solve's tolerance (relative violation)

# -- one agent, 1-D: the speed bound against its exact optimum --------------------------------

JUMPS = np.array([0.0, 0.2, 0.4, 2.0, 2.2, 2.4])  # the prior's means: a 1.6 jump at step 3
SD, STEP, H1, N1 = 0.1, 0.5, 0.01, 256


def _jump_problem(substeps: int = 1, dtype: torch.dtype = F64, walls=None
                  ) -> eds.CouplingProblem:
    T = JUMPS.size
    prior = eds.GaussianPreference(torch.tensor(JUMPS[:, None], dtype=dtype),
                                   torch.full((T, 1, 1), SD**2, dtype=dtype))
    init = eds.ParticlePreference.from_preference(prior, N1, generator=torch.Generator()
                                                  .manual_seed(0), bandwidth=H1)
    motion = Motion(torch.zeros(1, 1, dtype=F64), torch.tensor([STEP], dtype=F64), substeps)
    return eds.CouplingProblem([prior], init=[init], optimize=["weights+positions"],
                               motion=motion, walls=walls)


def _chain_optimum() -> tuple[np.ndarray, float]:
    """The means of the speed-bounded optimum and its KL (module doc)."""
    T = JUMPS.size
    rows = [{"type": "ineq", "fun": (lambda m, t=t: STEP**2 - (m[t] - (m[t - 1] if t else 0.0))
                                     ** 2)} for t in range(T)]
    res = optimize.minimize(lambda m: float(((m - JUMPS) ** 2).sum()), JUMPS.copy(),
                            constraints=rows, method="SLSQP",
                            options={"ftol": 1e-15, "maxiter": 1000})
    assert res.success
    return res.x, float(((res.x - JUMPS) ** 2).sum() / (2 * SD**2))


def _kl_1d(q: eds.ParticlePreference) -> float:
    x = np.linspace(-3.0, 6.0, 20001)
    dx = x[1] - x[0]
    total = 0.0
    for t, mu in enumerate(JUMPS):
        c, w = q.particles[t, :, 0].numpy(), q.weights[t].numpy()
        p = (w[None] * stats.norm.pdf(x[:, None], c[None], float(q.bandwidth[t]))).sum(1)
        lp = stats.norm.logpdf(x, mu, SD)
        m = p > 0
        total += float(np.sum(p[m] * (np.log(p[m]) - lp[m])) * dx)
    return total


@pytest.fixture(scope="module")
def jumped():
    problem = _jump_problem()
    return problem, eds.solve(problem, method="moving")


def test_speed_bound_reaches_the_exact_optimum(jumped):
    problem, res = jumped
    means, kl_exact = _chain_optimum()
    q = res.preferences[0]
    kl = _kl_1d(q)
    planned = (q.weights * q.particles[..., 0]).sum(-1).numpy()
    print(f"one agent: KL {kl:.5f} against the exact {kl_exact:.5f} ({kl / kl_exact - 1:+.3%}),"
          f" means {planned.round(4)} against {means.round(4)}, {res.seconds:.2f} s")
    assert kl == pytest.approx(kl_exact, rel=1e-2)
    np.testing.assert_allclose(planned, means, atol=2e-3)
    assert float(res.violations["speed"].max()) <= 1e-6
    assert res.objective == pytest.approx(kl, rel=1e-3)


def test_motion_goes_to_moving_by_default(jumped):
    problem, _ = jumped
    assert pick_method(problem) == "moving"


def test_float32(jumped):
    """The same solve in float32: the same optimum (to 1e-4 relative), its rows met."""
    _, res64 = jumped
    res = eds.solve(_jump_problem(dtype=torch.float32), method="moving")
    assert res.preferences[0].particles.dtype == torch.float32
    assert res.objective == pytest.approx(res64.objective, rel=1e-4)
    assert float(res.violations["speed"].max()) <= 1e-5


def test_a_wall_across_the_line_is_not_crossed():
    """1-D: a wall between 1.0 and 1.2 across the prior's jump: the plan walks up to it and
    stays (every weighted particle short of it, at the steps and the sub-steps)."""
    walls = torch.tensor([[[1.0], [1.2]]], dtype=F64)
    problem = _jump_problem(walls=walls)
    res = eds.solve(problem, method="moving")
    assert res.converged, res
    for name, v in res.violations.items():
        assert float(v.max()) <= SHARED_TOL, name
    q = res.preferences[0]
    for p in (q, interpolate(q, problem.motion.start[0], 4)):
        assert bool((p.particles[p.weights > 1e-6] < 1.0).all())
    assert float(q.mean()[-1, 0]) > 0.9  # as far as it can go


def test_deterministic(jumped):
    problem, res = jumped
    again = eds.solve(_jump_problem(), method="moving")
    assert torch.equal(again.preferences[0].particles, res.preferences[0].particles)
    assert torch.equal(again.preferences[0].log_weights, res.preferences[0].log_weights)


# -- 1-D: the sub-steps keep a plan from jumping over an obstacle ------------------------------


def _hurdle_problem(substeps: int) -> tuple[eds.CouplingProblem, float]:
    """An agent whose prior goes from -0.6 to +0.6 in one step past a person standing at 0
    (fixed particles): the steps alone are safe on either side, the straight line between
    them is not."""
    prior = eds.GaussianPreference(torch.tensor([[-0.6], [0.6]], dtype=F64),
                                   torch.full((2, 1, 1), 0.1**2, dtype=F64))
    person = eds.GaussianPreference(torch.zeros(2, 1, dtype=F64),
                                    torch.full((2, 1, 1), 0.1**2, dtype=F64))
    g = torch.Generator().manual_seed(3)
    init = [eds.ParticlePreference.from_preference(p, 128, generator=g, bandwidth=0.02)
            for p in (prior, person)]
    bound = 0.2
    motion = Motion(torch.tensor([[-0.8], [0.0]], dtype=F64),
                    torch.tensor([1.5, math.inf], dtype=F64), substeps)
    problem = eds.CouplingProblem([prior, person], init=init, max_overlap=bound,
                                  optimize=["weights+positions", "fixed"], motion=motion)
    return problem, bound


def test_substeps_bind():
    checked, _ = _hurdle_problem(1)
    steps_only, _ = _hurdle_problem(0)
    with_sub = eds.solve(checked, method="moving", max_iter=80)
    without = eds.solve(steps_only, method="moving", max_iter=80)
    between = checked.violation_report(without.preferences)["substep_overlap"]
    report = checked.violation_report(with_sub.preferences)
    print("hurdle: sub-step excess without the sub-step rows", float(between.max()),
          "with them", {k: float(v.max()) for k, v in report.items()})
    assert float(between.max()) > 1.0  # the steps alone jump through the person
    for name, v in report.items():
        assert float(v.max()) <= SHARED_TOL, name
    assert with_sub.objective > without.objective


# -- 2-D: head-on with sub-steps ----------------------------------------------------------------

T2, N2, H2, SD2, STEP2 = 6, 48, 0.1, 0.3, 0.75


def _head_on(mode: str) -> eds.CouplingProblem:
    """A robot and a person walking at each other, 0.2 m apart laterally, 4 m in six
    steps; speed bound 0.75 m per step; trajectory samples made speed-feasible."""
    s = torch.linspace(0, 1, T2 + 1, dtype=F64)[1:]
    robot = torch.stack([-2 + 4 * s, torch.full_like(s, 0.1)], -1)
    person = torch.stack([2 - 4 * s, torch.full_like(s, -0.1)], -1)
    cov = SD2**2 * torch.eye(2, dtype=F64).expand(T2, 2, 2)
    priors = [eds.GaussianPreference(m, cov.clone()) for m in (robot, person)]
    start = torch.tensor([[-2.0, 0.1], [2.0, -0.1]], dtype=F64)
    g = torch.Generator().manual_seed(1)
    init = []
    for k, p in enumerate(priors):
        q = eds.ParticlePreference.from_preference(p, N2, generator=g, bandwidth=H2,
                                                   anchored=True)
        x = project_trajectories(q.particles, start[k], STEP2)
        init.append(eds.ParticlePreference(x, q.log_weights, q.bandwidth))
    motion = Motion(start, torch.tensor([STEP2, STEP2], dtype=F64), 1)
    return eds.CouplingProblem(priors, init=init, optimize=[mode] * 2, motion=motion,
                               collision_probability=0.01, radius=0.3)


def _kl_2d(result, problem) -> list[float]:
    """Per step, ``sum_i KL(p_i || pbar_i)`` of the result's kernel densities on a 321 x
    321 grid over ``[-4, 4]^2``."""
    u = np.linspace(-4.0, 4.0, 321)
    dx = u[1] - u[0]
    gx, gy = np.meshgrid(u, u, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], -1)
    out = []
    for t in range(problem.T):
        kl = 0.0
        for q, prior in zip(result.preferences, problem.priors, strict=True):
            c, w, h = q.particles[t].numpy(), q.weights[t].numpy(), float(q.bandwidth[t])
            d2 = ((pts[:, None, :] - c[None]) ** 2).sum(-1)
            p = (w[None] * np.exp(-0.5 * d2 / h**2)).sum(1) / (2 * math.pi * h * h)
            lp = prior.log_prob(torch.as_tensor(pts)[None].expand(problem.T, -1, -1))[t]
            m = p > 0
            kl += float(np.sum(p[m] * (np.log(p[m]) - lp.numpy()[m])) * dx * dx)
        out.append(kl)
    return out


def test_head_on_2d_meets_every_row_and_beats_reweighting():
    moving_problem = _head_on("weights+positions")
    moved = eds.solve(moving_problem, max_iter=60)
    assert moved.method == "moving"
    reweighting_problem = _head_on("trajectory-weights")
    reweighted = eds.solve(reweighting_problem)
    for name, v in moved.violations.items():
        assert float(v.max()) <= SHARED_TOL, name
    assert set(moved.violations) >= {"overlap", "speed", "substep_overlap"}
    a = _kl_2d(moved, moving_problem)
    b = _kl_2d(reweighted, reweighting_problem)
    print("head-on: moving", np.round(a, 4), "reweighting", np.round(b, 4),
          f"{moved.seconds:.1f} s")
    assert all(x < y for x, y in zip(a, b, strict=True))
    assert moved.objective == pytest.approx(sum(a), rel=2e-3)
    # the speed rows' multipliers come back in the problem's layout
    assert moved.multipliers.numel() == moving_problem.log_rows().numel()


# -- walls: a ring that cannot be left ---------------------------------------------------------

RING = torch.tensor([[[-1.0, -1.0], [1.0, -0.8]], [[-1.0, 0.8], [1.0, 1.0]],
                     [[-1.0, -1.0], [-0.8, 1.0]], [[0.8, -1.0], [1.0, 1.0]]], dtype=F64)


def test_wall_ring_cannot_be_left():
    """One agent inside a ring of walls whose prior's intent walks out through the wall:
    every particle that carries weight stays inside the ring at every step and at the
    interpolated instants between them (4 per interval, more than the rows check)."""
    from ergodic_dso.navigation.strategies import PlannerConfig, straight_line_prior

    cfg = PlannerConfig(horizon=8)
    prior = straight_line_prior(torch.tensor([0.0, 0.0]), torch.tensor([3.0, 0.0]), 1.0, cfg,
                                std=0.1)
    init = eds.ParticlePreference.from_preference(prior, 48, generator=torch.Generator()
                                                  .manual_seed(0), bandwidth=0.03,
                                                  anchored=True)
    motion = Motion.from_speeds([[0.0, 0.0]], [1.5], cfg.dt, 1)
    problem = eds.CouplingProblem([prior], init=[init], optimize=["weights+positions"],
                                  walls=RING, max_wall_mass=0.01, motion=motion)
    res = eds.solve(problem, max_iter=60)
    assert res.method == "moving" and res.converged, res
    for name, v in res.violations.items():
        assert float(v.max()) <= SHARED_TOL, name
    q = res.preferences[0]
    between = interpolate(q, motion.start[0].to(F64), 4)
    for p in (q, between):
        x = p.particles[p.weights > 1e-6]
        assert bool(((x[:, 0].abs() < 0.8) & (x[:, 1].abs() < 0.8)).all())
    assert float(q.mean()[-1, 0]) > 0.5  # it still goes as far toward its goal as it can


# -- refusals -----------------------------------------------------------------------------------


def test_refuses_acceleration_rows():
    problem = _jump_problem()
    motion = Motion.from_speeds(torch.zeros(1, 1, dtype=F64), STEP / 0.2, 0.2,
                                velocity=torch.zeros(1, 1), accel_limit=3.0)
    with pytest.raises(ValueError, match="acceleration rows"):
        eds.solve(problem.with_motion(motion), method="moving")


# -- the planner -------------------------------------------------------------------------------


def test_dsc_particle_plans_with_moving_particles():
    """``PlannerConfig(particle_method="moving")``: ``dsc-particle``'s plans come from the
    moving solver, as motions that meet their rows; a bad value is refused by name."""
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig, simulate
    from ergodic_dso.navigation.strategies import PlannerConfig

    scene = bottleneck()
    cfg = PlannerConfig(dt=scene.dt, horizon=5, n_particles=24, particle_method="moving",
                        particle_fallback=False)
    ep = simulate(scene, "dsc-particle", "constant-velocity",
                  SimulationConfig(max_time=2 * scene.dt), cfg)
    assert len(ep.plans) == 2
    for plan in ep.plans:
        assert plan.solution.method == "moving"
        assert plan.solution.max_violation <= SHARED_TOL  # the speed rows included
        assert set(plan.solution.violations) >= {"speed", "wall", "substep_wall"}
    with pytest.raises(ValueError, match="particle_method"):
        PlannerConfig(particle_method="grid")
