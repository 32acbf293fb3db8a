"""The trajectory dual's compiled kernels against its tensor operations, on the case study's
own ``dsc-particle`` plans.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_trajectory_dual.py              # about 1 min
    OMP_NUM_THREADS=1 python benchmarks/bench_trajectory_dual.py --seconds 4 --rounds 3

The robot's ``solve_trajectory_weights`` calls over the first ``--seconds`` of the case
study (the bottleneck, the cooperative person, ``PlannerConfig`` defaults: 256 samples per
agent, plans that are motions with their sub-steps, walls) are recorded, then each is
solved ``--rounds`` times with ``backend="torch"`` (tensor operations) and with the default
(the compiled kernels of :mod:`ergodic_dso.solvers._trajectory_dual_numba` where numba is
installed), the two alternating which goes first. It prints, per call, the samples per
agent, the SCP iterations, the median of each backend and their ratio, and how far the two
results lie apart (objective, relative; largest violation); then the medians over the calls.
The particles' wall masses are computed before this call (in ``solve_trajectory_dual``)
and are not part of it.
"""

from __future__ import annotations

import argparse
import statistics
import time


def record_calls(seconds: float) -> list:
    """The robot's ``(problem, options)`` of every ``solve_trajectory_weights`` call in the
    case study's ``dsc-particle`` episode, cut at ``seconds``."""
    import ergodic_dso.solvers.trajectory as tr
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig, simulate

    calls: list = []
    inner = tr.solve_trajectory_weights

    def recorded(problem, **options):
        calls.append((problem, options))
        return inner(problem, **options)

    tr.solve_trajectory_weights = recorded
    try:
        simulate(bottleneck(), "dsc-particle", "cooperative", SimulationConfig(max_time=seconds))
    finally:
        tr.solve_trajectory_weights = inner
    # the cooperative person plans with the Gaussian solver: every call recorded is the robot's
    return calls


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="closed-loop seconds recorded")
    parser.add_argument("--rounds", type=int, default=5, help="solves per call and backend")
    parser.add_argument("--every", type=int, default=4, help="time every this many calls")
    args = parser.parse_args(argv)

    import torch

    from ergodic_dso.solvers import compile_kernels
    from ergodic_dso.solvers.trajectory_dual import solve_trajectory_weights

    torch.set_num_threads(1)
    print(f"compiling (or loading) the kernels: {compile_kernels():.2f} s", flush=True)
    calls = record_calls(args.seconds)[:: args.every]
    print(f"{len(calls)} calls recorded; median of {args.rounds} solves per backend, ms")
    print(f"{'call':>4} {'samples':>10} {'iters':>5} {'torch':>8} {'compiled':>9} {'ratio':>6}"
          f" {'d objective':>12} {'d violation':>12}")
    ratios, t_all, c_all = [], [], []
    for k, (problem, options) in enumerate(calls):
        opts = {n: v for n, v in options.items() if n != "backend"}
        times: dict = {"torch": [], "auto": []}
        res: dict = {}
        for r in range(args.rounds):
            for b in (("torch", "auto") if r % 2 == 0 else ("auto", "torch")):
                t0 = time.perf_counter()
                res[b] = solve_trajectory_weights(problem, backend=b, **opts)
                times[b].append(time.perf_counter() - t0)
        t, c = (1e3 * statistics.median(times[b]) for b in ("torch", "auto"))
        ratios.append(t / c)
        t_all.append(t)
        c_all.append(c)
        a, b = res["torch"], res["auto"]
        dobj = abs(a.objective - b.objective) / max(1.0, abs(a.objective))
        dviol = abs(a.max_violation - b.max_violation)
        ns = "/".join(str(x.shape[1]) for x in problem.particles)
        print(f"{k:>4} {ns:>10} {b.iterations:>5} {t:>8.1f} {c:>9.1f} {t / c:>5.2f}x"
              f" {dobj:>12.1e} {dviol:>12.1e}", flush=True)
    print(f"median over the calls: torch {statistics.median(t_all):.1f} ms, compiled "
          f"{statistics.median(c_all):.1f} ms, ratio {statistics.median(ratios):.2f}x "
          f"({min(ratios):.2f} to {max(ratios):.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
