"""Bounds on particle kernel tables without building them: ``max_log_kernel_ratio`` (how far
a pair's largest kernel entry can reach above its bound, ``max_t log(K_max / b_ij^t)`` with
``K_max = (2 pi (h_i^2 + h_j^2 + rho^2))^(-d/2)``) and the bounding-box bounds that let the
violation report and ``ibr`` leave far pairs out."""

from __future__ import annotations

import math

import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.problem.particles import max_log_kernel_ratio

F64 = torch.float64


def _particles(T, N, centre, h, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.tensor(centre, dtype=F64) + 0.3 * torch.randn(T, N, 2, generator=g, dtype=F64)
    return eds.ParticlePreference(x, None, h)


@pytest.mark.parametrize("width", [None, 0.2])
def test_ratio_is_the_largest_over_pairs_and_steps(width):
    """Three particle agents with per-step bandwidths and one Gaussian agent (left out), a
    collision probability per pair: the ratio equals the formula written out for every
    particle pair and step."""
    T = 4
    hs = [torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=F64), 0.25,
          torch.tensor([0.5, 0.05, 0.2, 0.3], dtype=F64)]  # fmt: skip
    parts = [_particles(T, 16, (float(k), 0.0), h, k) for k, h in enumerate(hs)]
    gauss = eds.GaussianPreference(torch.zeros(T, 2, dtype=F64),
                                   0.3 * torch.eye(2, dtype=F64).expand(T, 2, 2))  # fmt: skip
    probs = torch.full((4, 4), 0.05, dtype=F64)
    probs[0, 2] = probs[2, 0] = 0.001  # a smaller bound: a larger ratio
    problem = eds.CouplingProblem(
        [*parts, gauss], optimize=["weights", "weights", "weights", "fixed"],
        collision_probability=probs, radius=0.3, collision_width=width,
    )  # fmt: skip
    w2 = 0.0 if width is None else width**2
    want = -math.inf
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        for t in range(T):
            hi = float(parts[i].bandwidth[t])
            hj = float(parts[j].bandwidth[t])
            kmax = 1.0 / (2 * math.pi * (hi**2 + hj**2 + w2))
            b = float(problem.bound(i, j)[t])
            want = max(want, math.log(kmax / b))
    assert max_log_kernel_ratio(problem) == pytest.approx(want, rel=1e-12)


def test_ratio_without_particle_pairs_is_minus_infinity():
    T = 3
    cov = 0.2 * torch.eye(2, dtype=F64).expand(T, 2, 2)
    g = [eds.GaussianPreference(torch.full((T, 2), float(k), dtype=F64), cov) for k in range(2)]
    problem = eds.CouplingProblem(g, collision_probability=0.05, radius=0.3)
    assert max_log_kernel_ratio(problem) == -math.inf


# ------------------------------------------------------------- box bounds on the tables


def _cloud(T, N, centre, spread, h, seed, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    x = torch.tensor(centre, dtype=F64) + spread * torch.randn(T, N, 2, generator=g, dtype=F64)
    return eds.ParticlePreference(x.to(dtype), None, h)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("width", [None, 0.3])
def test_box_bounds_lie_above_every_table_maximum(dtype, width):
    """``box_log_kernel_bounds`` against the tables' own largest log entries ``c_t``: never
    below, on pairs from overlapping to 20 m apart (float32 tables round far pairs' ``c_t``
    by about 1e-4 nats, within the margin); on overlapping clouds the bound is the kernel
    of two coincident particles plus the margin."""
    from ergodic_dso.problem.particles import BOX_MARGIN, ParticleTables, box_log_kernel_bounds

    T = 5
    prefs = [_cloud(T, 32, (d, 0.5 * d), 0.4, 0.15 + 0.05 * k, k, dtype)
             for k, d in enumerate([0.0, 0.3, 2.0, 6.0, 20.0])]  # fmt: skip
    pairs = [(i, j) for i in range(5) for j in range(i + 1, 5)]
    tables = ParticleTables(width, None)
    extra = 0.0 if width is None else width**2
    bound = box_log_kernel_bounds(prefs, pairs, extra)
    for n, (i, j) in enumerate(pairs):
        _, c = tables.kernel(i, j, prefs[i], prefs[j])
        assert bool((c.double() <= bound[n]).all()), (i, j)
    h0, h1 = float(prefs[0].bandwidth[0]), float(prefs[1].bandwidth[0])  # (in the dtype)
    var = h0**2 + h1**2 + extra
    coincident = -math.log(2 * math.pi * var)
    want = coincident + BOX_MARGIN + 1e-5 * abs(coincident)
    assert torch.allclose(bound[0], torch.full_like(bound[0], want), rtol=1e-12)


def _far_problem(dtype=F64):
    T = 4
    prefs = [_cloud(T, 24, c, 0.3, 0.2, k, dtype)
             for k, c in enumerate([(0.0, 0.0), (0.4, 0.0), (15.0, 0.0), (15.3, 0.2)])]  # fmt: skip
    return eds.CouplingProblem(prefs, max_overlap=0.5 * _max_overlap(prefs))


def _max_overlap(prefs):
    return max(float(eds.overlap(prefs[i], prefs[j]).max())
               for i in range(len(prefs)) for j in range(i + 1, len(prefs)))  # fmt: skip


def test_violation_report_leaves_out_only_pairs_the_boxes_certify():
    """Two encounters 15 m apart: the four pairs across them meet their bounds by their
    bounding boxes, so the report builds no table for them; the report equals the one
    computed from every pair's exact log overlap, to the bit."""
    problem = _far_problem()
    prefs = list(problem.init)
    met = problem.evaluator.pairs_met(prefs)
    assert met == [False, True, True, True, True, False]  # (0,1), (0,2), ..., (2,3)
    report = problem.violation_report(prefs)
    across = [(0, 2), (0, 3), (1, 2), (1, 3)]
    assert not any(p in problem.particle_tables.kernels for p in across)
    lo = problem.evaluator.pair_log_overlaps_loop(prefs)
    lb = problem.pair_log_bounds()
    want = (torch.exp(lo - lb) - 1.0).clamp_min(0.0)
    assert torch.equal(report["overlap"], want)
    assert float(want[0].max()) > 0 and float(want[5].max()) > 0  # the encounters violate


def test_ibr_skips_pairs_unbuilt_with_the_same_weights(monkeypatch):
    """``ibr`` leaves out the pairs whose boxes keep their scaled entries below its skip
    threshold without building their tables; with the box test switched off (every pair
    built) the weights, objective and report are the same to the bit."""
    import ergodic_dso.solvers.ibr as ibr_mod

    problem = _far_problem()
    fast = eds.solve(problem, method="ibr")
    assert not any(p in problem.particle_tables.kernels for p in [(0, 2), (1, 3)])
    monkeypatch.setattr(ibr_mod, "_SKIP_MARGIN", math.inf)
    slow = eds.solve(_far_problem(), method="ibr")
    for a, b in zip(fast.preferences, slow.preferences, strict=True):
        assert torch.equal(a.log_weights, b.log_weights)
    assert fast.objective == slow.objective
    for k in fast.violations:
        assert torch.equal(fast.violations[k], slow.violations[k])
