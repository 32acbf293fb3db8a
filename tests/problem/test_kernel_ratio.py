"""``max_log_kernel_ratio``: how far a pair's largest kernel entry can reach above its bound,
``max_t log(K_max / b_ij^t)`` with ``K_max = (2 pi (h_i^2 + h_j^2 + rho^2))^(-d/2)``."""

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
