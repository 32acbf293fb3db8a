"""Moving particles against weights only on the 1-D two-agent problem.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_moving.py [--repeats 5]

Priors N(0.02, 0.1^2) and N(-0.03, 0.2^2), overlap bound 0.2, 512 prior samples per agent
(seeded), kernel std 0.02. For ``solve(method="moving")`` (positions and weights, see
:mod:`ergodic_dso.solvers.moving`) and ``solve(method="dual")`` (weights of the fixed
samples) it prints the median wall time of ``--repeats`` solves, each on a fresh problem,
the KL of the result's kernel densities by quadrature on a fine grid (the same number for
both methods, not the solver's own estimate) and the overlap relative to the bound.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from scipy import stats

import ergodic_dso as eds

M1, S1, M2, S2, BOUND, N, H = 0.02, 0.1, -0.03, 0.2, 0.2, 512, 0.02


def problem(optimize: str) -> eds.CouplingProblem:
    priors = [eds.GaussianPreference(torch.tensor([[m]], dtype=torch.float64),
                                     torch.tensor([[[s * s]]], dtype=torch.float64))
              for m, s in ((M1, S1), (M2, S2))]
    g = torch.Generator().manual_seed(0)
    init = [eds.ParticlePreference.from_preference(p, N, generator=g, bandwidth=H)
            for p in priors]
    return eds.CouplingProblem(priors, init=init, max_overlap=BOUND, optimize=[optimize] * 2)


def quadrature(result) -> tuple[float, float]:
    """KL of the kernel densities to the Gaussian priors and their overlap, on a grid."""
    x = np.linspace(-2.5, 2.6, 20001)
    dx = x[1] - x[0]
    dens = []
    for q in result.preferences:
        c, w, h = q.particles[0, :, 0].numpy(), q.weights[0].numpy(), float(q.bandwidth[0])
        dens.append((w[None] * stats.norm.pdf(x[:, None], c[None], h)).sum(1))
    kl = sum(float(np.sum(d * np.log(np.maximum(d, 1e-300) / stats.norm.pdf(x, m, s))) * dx)
             for d, (m, s) in zip(dens, ((M1, S1), (M2, S2)), strict=True))
    return kl, float(np.sum(dens[0] * dens[1]) * dx)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    for method, optimize in (("moving", "weights+positions"), ("dual", "weights")):
        times, result = [], None
        for _ in range(args.repeats):
            prob = problem(optimize)
            t0 = time.perf_counter()
            result = eds.solve(prob, method=method)
            times.append(time.perf_counter() - t0)
        kl, ov = quadrature(result)
        print(f"{method:7s} median {statistics.median(times):7.3f} s  KL (quadrature) "
              f"{kl:.4f}  solver objective {result.objective:.4f}  overlap / bound "
              f"{ov / BOUND:.5f}  status {result.status}")


if __name__ == "__main__":
    main()
