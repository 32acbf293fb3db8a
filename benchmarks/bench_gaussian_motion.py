"""The fused 2-D Gaussian evaluation against the NumPy array path, one evaluation and the
case study's closed loop.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_gaussian_motion.py                 # both parts
    OMP_NUM_THREADS=1 python benchmarks/bench_gaussian_motion.py --no-closed-loop

**One evaluation.** The robot's first warm-started ``solve`` call of the case study's
``dsc-gaussian`` closed loop (the bottleneck, the cooperative person, the defaults of
``PlannerConfig``: two agents, 25 steps, walls, one sub-step, speed rows): the objective,
the constraints and their vector-Jacobian product at the call's start, on the three paths
of :meth:`~ergodic_dso.problem.gaussian.GaussianEvaluator.evaluate_vjp` (``fused``: the
compiled sweeps of :mod:`ergodic_dso.problem._fused2`; ``numpy``: the array kernels;
``torch``). ``--rounds`` interleaved rounds of ``--calls`` evaluations per path; it prints
the median per evaluation, its ratio to ``numpy``, and the largest differences of the
values and the gradient between the paths.

**The closed loop.** ``--strategies`` (default ``ptp``, ``tsc``, ``dsc-gaussian``) each
drive the robot through the case study (``simulate`` on its defaults, ``--time`` simulated
seconds), once with the fused evaluation and once with the array path (the module default
:data:`~ergodic_dso.problem.gaussian.FUSED` switched off), one after the other in this
process. Per run: the planning calls' median, mean, 95th percentile and largest time
(``Plan.diagnostics["seconds"]``: priors, problem and every solve of the call), the share of
re-plans under 100 ms, the evaluations per call, the time per evaluation, the episode's wall
time and its outcome (time to goal, door gap, closest separation), then the ratios of the
array path's times to the fused path's. With the fused evaluation the solver also iterates
on NumPy vectors (its array path, :data:`ergodic_dso.solvers.al.ARRAY_PATH`; without the
fused sweeps it iterates on tensors), so the closed-loop ratios are of both changes together
(``benchmarks/bench_array_path.py`` separates the solver's part). The two runs solve the
same problems with the same formulas; their iterates part at round-off, so the outcomes
agree to the tolerances of the case study's other-CPU check, not to the bit.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

PATHS = ("fused", "numpy", "torch")


def _set_path(problem, path: str) -> None:
    ev = problem.evaluator
    ev.numpy_on_cpu = path != "torch"
    ev.fused = path == "fused"


def bench_evaluation(args) -> None:
    from diagnose_motion import robot_calls

    calls = robot_calls("dsc-gaussian", 1.0)
    warm = [c for c in calls if "candidates" in c[1]]
    problem = (warm or calls)[0][0]
    x = torch.cat([v.detach().reshape(-1) for v in problem.variables()])
    st0, _ = problem.evaluate_vjp(x)
    w = torch.linspace(0.5, 1.5, st0.constraints.numel(), dtype=x.dtype)
    values = {}
    for path in PATHS:
        _set_path(problem, path)
        st, vjp = problem.evaluate_vjp(x)
        values[path] = (float(st.objective), st.constraints.clone(), vjp(0.7, w).clone())
    times: dict[str, list[float]] = {p: [] for p in PATHS}
    for _ in range(args.rounds):
        for path in PATHS:
            _set_path(problem, path)
            for _ in range(3):
                st, vjp = problem.evaluate_vjp(x)
                vjp(0.7, w)
            t0 = time.perf_counter()
            for _ in range(args.calls):
                st, vjp = problem.evaluate_vjp(x)
                vjp(0.7, w)
            times[path].append((time.perf_counter() - t0) / args.calls * 1e3)
    n = x.numel()
    print(f"one evaluation and its VJP: {n} variables, {st0.constraints.numel()} rows "
          f"(the robot's first warm-started call of the dsc-gaussian case study)")
    print(f"{'path':8s} {'ms (median)':>12s} {'min':>7s} {'max':>7s} {'numpy / path':>13s}")
    base = statistics.median(times["numpy"])
    for path in PATHS:
        t = times[path]
        med = statistics.median(t)
        print(f"{path:8s} {med:12.3f} {min(t):7.3f} {max(t):7.3f} {base / med:13.2f}")
    f_obj, f_g, f_grad = values["fused"]
    for path in ("numpy", "torch"):
        obj, g, grad = values[path]
        scale = float(grad.abs().max())
        dg = float((grad - f_grad).abs().max())
        print(f"fused vs {path}: objective {abs(obj - f_obj):.1e}, constraints "
              f"{float((g - f_g).abs().max()):.1e}, gradient {dg:.1e} (largest entry {scale:.1f})")


def _episode(name: str, seconds: float) -> dict:
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig, simulate

    t0 = time.perf_counter()
    ep = simulate(bottleneck(), name, "cooperative", SimulationConfig(max_time=seconds))
    wall = time.perf_counter() - t0
    s = np.array([p.diagnostics["seconds"] for p in ep.plans]) * 1e3
    ev = np.array([p.diagnostics.get("evaluations") or 0 for p in ep.plans], dtype=float)
    m = ep.metrics
    return {
        "calls": s.size,
        "median": float(np.median(s)),
        "mean": float(s.mean()),
        "p95": float(np.percentile(s, 95)),
        "max": float(s.max()),
        "under100": float(np.mean(s[1:] < 100.0)) if s.size > 1 else float("nan"),
        "evals": float(ev.mean()),
        "ms_per_eval": float(s.sum() / max(ev.sum(), 1.0)),
        "wall": wall,
        "status": ep.status,
        "goal": float(m.get("time_to_goal", float("nan"))),
        "gap": float(m.get("door_time_gap", float("nan"))),
        "sep": float(m.get("min_separation", float("nan"))),
    }


def bench_closed_loop(args) -> None:
    import ergodic_dso.problem.gaussian as gaussian

    torch.set_num_threads(1)
    default = gaussian.FUSED
    print(f"\nthe case study's closed loop ({args.time:g} s simulated), every planning call "
          "of the robot, ms; evaluations per call: the chosen solve's")
    head = (f"{'strategy':14s} {'path':6s} {'calls':>5s} {'median':>7s} {'mean':>7s} "
            f"{'p95':>7s} {'max':>7s} {'<100ms':>7s} {'evals':>6s} {'ms/eval':>8s} "
            f"{'wall s':>7s}  outcome")
    print(head)
    print("-" * len(head))
    try:
        for name in args.strategies:
            runs = {}
            for path, fused in (("fused", True), ("numpy", False)):
                gaussian.FUSED = fused
                r = runs[path] = _episode(name, args.time)
                print(f"{name:14s} {path:6s} {r['calls']:5d} {r['median']:7.0f} {r['mean']:7.0f} "
                      f"{r['p95']:7.0f} {r['max']:7.0f} {100 * r['under100']:6.0f}% "
                      f"{r['evals']:6.0f} {r['ms_per_eval']:8.2f} {r['wall']:7.1f}  "
                      f"{r['status']}, goal {r['goal']:.2f} s, door gap {r['gap']:.2f} s, "
                      f"separation {r['sep']:.3f} m", flush=True)
            a, b = runs["numpy"], runs["fused"]
            per_eval = a["ms_per_eval"] / b["ms_per_eval"]
            print(f"{name:14s} numpy / fused: median {a['median'] / b['median']:.2f}x, mean "
                  f"{a['mean'] / b['mean']:.2f}x, ms per evaluation {per_eval:.2f}x, episode "
                  f"{a['wall'] / b['wall']:.2f}x")
    finally:
        gaussian.FUSED = default


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7, help="interleaved rounds (evaluation)")
    ap.add_argument("--calls", type=int, default=50, help="evaluations per path and round")
    ap.add_argument("--no-evaluation", action="store_true")
    ap.add_argument("--no-closed-loop", action="store_true")
    ap.add_argument("--time", type=float, default=20.0, help="simulated seconds per episode")
    ap.add_argument("--strategies", nargs="+", default=["ptp", "tsc", "dsc-gaussian"])
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from ergodic_dso.problem._fused2 import kernels

    if kernels() is None:
        raise SystemExit("the fused evaluation needs numba (pip install numba)")
    from ergodic_dso.problem import compile_kernels

    print(f"compiling (or loading) the fused kernels: {compile_kernels():.2f} s")
    if not args.no_evaluation:
        bench_evaluation(args)
    if not args.no_closed_loop:
        bench_closed_loop(args)


if __name__ == "__main__":
    main()
