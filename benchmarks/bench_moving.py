"""Moving particles (``method="moving"``) against weights only (``method="dual"``).

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_moving.py                 # both parts
    OMP_NUM_THREADS=1 python benchmarks/bench_moving.py --no-sizes      # the 1-D part only

**1-D.** The two-agent problem of ``tests/solvers/test_moving.py``: priors N(0.02, 0.1^2)
and N(-0.03, 0.2^2), 512 prior samples per agent (seeded), kernel std 0.02, overlap bounds
0.2 and 0.02 (``--bounds``). For ``solve(method="moving")`` (positions and weights,
:mod:`ergodic_dso.solvers.moving`) and ``solve(method="dual")`` (weights of the fixed
samples) it prints the median wall time of ``--repeats`` solves, each on a fresh problem
after one warm-up solve, the KL of the result's kernel densities by quadrature on a fine
grid (the same judge for both methods, not the solver's own estimate), the unrestricted
optimum on a grid (``best_optimum`` of the test) and the overlap relative to the bound.

**Planning sizes.** The sizes of ``bench_planning.py`` (``--sizes``, default ``2,256,20
4,256,20 8,196,25``: agents, samples, steps), its samples (``make_test_particles``, seed 0,
2-D), particle priors with kernel std ``0.3 / sqrt 2``, bound 0.25 x the priors' largest
overlap. ``method="moving"`` with its defaults against ``method="dual"`` at the closed
loop's settings (``tol=1e-2, max_iter=200``, as ``dsc-particle`` plans): the median of
``--size-repeats`` solves each (after a warm-up solve of each, one round for moving), their
ratio, both results judged alike (``sum_{i,t} KL`` of the kernel density to the prior's
kernel density by quadrature on a grid per agent and step, spacing ``h / 3``) and the
largest relative overlap violation.

**Plans that are motions.** The first planning problem of ``dsc-particle`` in the case
study at its defaults (two agents, 256 trajectory samples each, 25 steps, walls, one
sub-step; recorded from the planner itself), solved by ``method="trajectory-dual"`` (one
weight per sample, what the planner runs: median of ``--size-repeats``) and by
``method="moving"`` on the same samples (once), both judged by the KL of their kernel
densities to the Gaussian priors by quadrature (``--no-motion`` skips it).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np
import torch
from scipy import stats

import ergodic_dso as eds

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "tests", "solvers"))

import distnav_adapter as da  # noqa: E402
from test_moving import best_optimum  # noqa: E402  (the tests' grid reference)

M1, S1, M2, S2, N, H = 0.02, 0.1, -0.03, 0.2, 512, 0.02
SIZES = [(2, 256, 20), (4, 256, 20), (8, 196, 25)]


# -- 1-D -------------------------------------------------------------------------------------


def problem_1d(optimize: str, bound: float) -> eds.CouplingProblem:
    priors = [eds.GaussianPreference(torch.tensor([[m]], dtype=torch.float64),
                                     torch.tensor([[[s * s]]], dtype=torch.float64))
              for m, s in ((M1, S1), (M2, S2))]
    g = torch.Generator().manual_seed(0)
    init = [eds.ParticlePreference.from_preference(p, N, generator=g, bandwidth=H)
            for p in priors]
    return eds.CouplingProblem(priors, init=init, max_overlap=bound, optimize=[optimize] * 2)


def quadrature_1d(result) -> tuple[float, float]:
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


def timed(build, run, repeats: int, warm=None):
    """Median wall time (s) of ``run(build())`` over ``repeats`` calls after one warm-up
    call (of ``warm`` if given, else of ``run``), and the last result."""
    (warm or run)(build())
    times, result = [], None
    for _ in range(repeats):
        prob = build()
        t0 = time.perf_counter()
        result = run(prob)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), result


def bench_1d(args) -> None:
    print("1-D, 512 samples, kernel std 0.02 (KL by quadrature; grid optimum: unrestricted)")
    for bound in args.bounds:
        ref = best_optimum(bound)
        rows = {}
        for method, optimize in (("moving", "weights+positions"), ("dual", "weights")):
            rows[method] = timed(lambda o=optimize, b=bound: problem_1d(o, b),
                                 lambda p, m=method: eds.solve(p, method=m), args.repeats)
        base = rows["dual"][0]
        for method, (sec, res) in rows.items():
            kl, ov = quadrature_1d(res)
            print(f"  bound {bound:<5g} {method:7s} median {sec:7.3f} s ({sec / base:6.1f}x "
                  f"dual)  KL {kl:.4f}  grid optimum {ref:.4f} ({kl / ref - 1:+.2%})  "
                  f"overlap / bound {ov / bound:.5f}  status {res.status}", flush=True)


# -- planning sizes --------------------------------------------------------------------------


def planning_priors(A: int, n: int, T: int) -> list[eds.ParticlePreference]:
    x = torch.as_tensor(da.make_test_particles(A, n, T, 0)).permute(0, 2, 1, 3).contiguous()
    h = 0.3 / math.sqrt(2.0)
    return [eds.ParticlePreference(x[a], None, h) for a in range(A)]


def largest_overlap(priors) -> float:
    A = len(priors)
    return max(float(eds.overlap(priors[i], priors[j]).max())
               for i in range(A) for j in range(i + 1, A))


def kl_to_prior(result, priors) -> float:
    """``sum_{i,t} KL(p_i^t || pbar_i^t)`` of kernel densities, by quadrature on a grid
    per agent and step over both particle clouds plus 5 kernel widths, spacing ``h / 3``."""
    total = 0.0
    for q, p in zip(result.preferences, priors, strict=True):
        for t in range(p.T):
            h = float(p.bandwidth[t])
            pts = torch.cat([q.particles[t], p.particles[t]])
            lo, hi = pts.amin(0) - 5 * h, pts.amax(0) + 5 * h
            axes = [torch.arange(float(a), float(b), h / 3, dtype=torch.float64)
                    for a, b in zip(lo, hi, strict=True)]
            g = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)

            def kde(x, w, g=g, h=h):
                k = torch.exp(-0.5 * torch.cdist(g, x).square() / h**2) / (2 * math.pi * h * h)
                return k @ w

            a, b = kde(q.particles[t], q.weights[t]), kde(p.particles[t], p.weights[t])
            m = a > 0
            total += float((a[m] * (a[m].log() - b[m].clamp_min(1e-300).log())).sum()
                           * (h / 3) ** 2)
    return total


def bench_sizes(args) -> None:
    print("\nplanning sizes (2-D particle priors, bound 0.25 x largest prior overlap; KL of "
          "the kernel densities to the prior's, by quadrature)")
    for A, n, T in args.sizes:
        priors = planning_priors(A, n, T)
        bound = 0.25 * largest_overlap(priors)

        def build(mode, priors=priors, bound=bound, A=A):
            return eds.CouplingProblem(priors, optimize=[mode] * A, max_overlap=bound)

        dual = timed(lambda: build("weights"),
                     lambda p: eds.solve(p, method="dual", tol=1e-2, max_iter=200),
                     args.size_repeats)
        moving = timed(lambda: build("weights+positions"),
                       lambda p: eds.solve(p, method="moving"), args.size_repeats,
                       warm=lambda p: eds.solve(p, method="moving", max_iter=1))
        for name, (sec, res) in (("dual", dual), ("moving", moving)):
            rounds = sum(1 for e in res.history if e.get("phase") == "grid")
            extra = f"  grid rounds {rounds}" if name == "moving" else ""
            print(f"  ({A}, {n}, {T}) {name:7s} median {sec:9.3f} s ({sec / dual[0]:8.1f}x "
                  f"dual)  KL {kl_to_prior(res, priors):.4f}  max violation "
                  f"{res.max_violation:.1e}  status {res.status}{extra}", flush=True)


# -- plans that are motions -------------------------------------------------------------------


def case_study_problem(dtype=torch.float64) -> eds.CouplingProblem:
    """The first planning problem of ``dsc-particle`` in the case study (its defaults: 256
    trajectory samples per agent, 25 steps, walls, one sub-step), as the planner builds it."""
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig, simulate
    from ergodic_dso.navigation.strategies import ParticleDSC, PlannerConfig

    scene = bottleneck()
    seen: list[eds.CouplingProblem] = []

    class Recording(ParticleDSC):
        def solve(self, problem, warm):
            seen.append(problem)
            return super().solve(problem, warm)

    cfg = PlannerConfig(dt=scene.dt, horizon=scene.horizon, dtype=dtype)
    simulate(scene, Recording(cfg), "constant-velocity", SimulationConfig(max_time=scene.dt),
             cfg)
    return seen[0]


def kl_to_gaussian(result, problem) -> float:
    """``sum_{i,t} KL(p_i^t || pbar_i^t)`` of the free agents' kernel densities against
    their (Gaussian) priors, by quadrature on a grid per agent and step over the prior's
    mean plus or minus 7 deviations and the particles, spacing ``h / 2`` (at most 500 nodes
    per axis)."""
    total = 0.0
    for i, (q, prior) in enumerate(zip(result.preferences, problem.priors, strict=True)):
        if problem.modes[i] == "fixed":
            continue
        mean, cov = prior.mean().double(), prior.covariance().double()
        for t in range(problem.T):
            sd = float(torch.linalg.eigvalsh(cov[t]).max().sqrt())
            h = float(q.bandwidth[t])
            x = q.particles[t].double()
            lo = torch.minimum(mean[t] - 7 * sd, x.amin(0) - 5 * h)
            hi = torch.maximum(mean[t] + 7 * sd, x.amax(0) + 5 * h)
            n = int(min(500, max(100, float((hi - lo).max()) / (h / 2))))
            axes = [torch.linspace(float(a), float(b), n, dtype=torch.float64)
                    for a, b in zip(lo, hi, strict=True)]
            g = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
            cell = float((axes[0][1] - axes[0][0]) * (axes[1][1] - axes[1][0]))
            dens = (torch.exp(-0.5 * torch.cdist(g, x).square() / h**2)
                    @ q.weights[t].double()) / (2 * math.pi * h * h)
            log_prob = torch.distributions.MultivariateNormal(mean[t], cov[t]).log_prob(g)
            m = dens > 0
            total += float((dens[m] * (dens[m].log() - log_prob[m])).sum() * cell)
    return total


def bench_motion(args) -> None:
    print("\nplans that are motions (KL of the kernel densities to the Gaussian priors, by "
          "quadrature)")
    problem = case_study_problem()
    weights = timed(lambda: problem, lambda p: eds.solve(p, method="trajectory-dual"),
                    args.size_repeats)
    moving_problem = problem.with_modes(
        ["weights+positions" if m != "fixed" else m for m in problem.modes])
    t0 = time.perf_counter()
    moving = eds.solve(moving_problem, method="moving")
    sec = time.perf_counter() - t0
    A, N = problem.A, problem.init[0].N
    label = f"case study, first dsc-particle plan ({A} x {N} x {problem.T}, walls)"
    for name, (s_, res) in (("trajectory-dual", weights), ("moving", (sec, moving))):
        print(f"  {label} {name:15s} {s_:9.3f} s ({s_ / weights[0]:7.1f}x)  KL "
              f"{kl_to_gaussian(res, problem):.3f}  max violation {res.max_violation:.1e}  "
              f"status {res.status}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="1-D solves per method")
    parser.add_argument("--bounds", type=float, nargs="+", default=[0.2, 0.02])
    parser.add_argument("--sizes", type=lambda s: tuple(int(v) for v in s.split(",")),
                        nargs="+", default=SIZES)
    parser.add_argument("--size-repeats", type=int, default=3,
                        help="solves per method and size")
    parser.add_argument("--no-1d", action="store_true")
    parser.add_argument("--no-sizes", action="store_true")
    parser.add_argument("--no-motion", action="store_true",
                        help="skip the case study's first particle plan (about 2 minutes)")
    args = parser.parse_args()
    print(f"{time.strftime('%Y-%m-%d %H:%M')}  torch {torch.__version__}, "
          f"{torch.get_num_threads()} thread(s), solve(threads=1)")
    if not args.no_1d:
        bench_1d(args)
    if not args.no_sizes:
        bench_sizes(args)
    if not args.no_motion:
        bench_motion(args)


if __name__ == "__main__":
    main()
