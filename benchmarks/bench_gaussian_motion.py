"""The fused 2-D Gaussian evaluation against the NumPy array path, one evaluation and the
case study's closed loop.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_gaussian_motion.py                 # both parts
    OMP_NUM_THREADS=1 python benchmarks/bench_gaussian_motion.py --no-closed-loop
    OMP_NUM_THREADS=1 python benchmarks/bench_gaussian_motion.py --walls --walls-closed-loop

**One evaluation.** The robot's first warm-started ``solve`` call of the case study's
``dsc-gaussian`` closed loop (the bottleneck, the cooperative person, the defaults of
``PlannerConfig``: two agents, 25 steps, walls, one sub-step, speed rows): the objective,
the constraints and their vector-Jacobian product at the call's start, on the three paths
of :meth:`~ergodic_dso.problem.gaussian.GaussianEvaluator.evaluate_vjp` (``fused``: the
compiled sweeps of :mod:`ergodic_dso.problem._fused2`; ``numpy``: the array kernels;
``torch``). ``--rounds`` interleaved rounds of ``--calls`` evaluations per path; it prints
the median per evaluation, its ratio to ``numpy``, and the largest differences of the
values and the gradient between the paths.

**The walls' negligible terms** (``--walls``). The same evaluation, and the robot's
evaluations at the start of every solve of its first ``--time`` simulated seconds of the
case study (``ptp``: a constant spread; ``dsc-gaussian``: a moving one), with the wall
masses' negligible terms left out (the default, ``measures/_bvn2_numba.py``, "Negligible
terms") and kept (``FusedGaussian2.neglect = inf``), interleaved rounds; then, with
``--walls-closed-loop``, each strategy's closed loop both ways one after the other (the
module default :data:`~ergodic_dso.problem._fused2.NEGLIGIBLE`), like the comparison below.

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


def bench_walls(args) -> None:
    """The fused evaluation with the walls' negligible terms left out and kept."""
    import math

    from diagnose_motion import robot_calls

    from ergodic_dso.measures._boxes import NEGLIGIBLE

    print("\nthe fused evaluation and its VJP at the start of the robot's solves, the walls' "
          "negligible terms left out (default) and kept (neglect = inf), us per evaluation")
    print(f"{'strategy':14s} {'calls':>5s} {'left out':>9s} {'kept':>7s} {'kept / left out':>16s}"
          f" {'|d constraints|':>16s} {'|d gradient|':>13s}")
    for name in ("ptp", "dsc-gaussian"):
        problems = [c[0] for c in robot_calls(name, args.time)]
        cases = []
        for problem in problems:
            fast = problem.evaluator.array_path()
            if fast is None or not fast.walls:
                continue
            x = torch.cat([v.detach().reshape(-1) for v in problem.variables()]).double().numpy()
            cases.append((fast, x, np.linspace(0.5, 1.5, fast.rows)))
        times: dict[str, list[float]] = {"left out": [], "kept": []}
        dc = dgrad = 0.0
        for fast, x, w in cases:
            fast.neglect = NEGLIGIBLE
            e = fast.evaluate_array(x)
            fast.neglect = math.inf
            f = fast.evaluate_array(x)
            dc = max(dc, float(np.abs(e.constraints - f.constraints).max()))
            dgrad = max(dgrad, float(np.abs(e.backward(0.7, w) - f.backward(0.7, w)).max()))
        for _ in range(args.rounds):
            for label, q in (("left out", NEGLIGIBLE), ("kept", math.inf)):
                per = []
                for fast, x, w in cases:
                    fast.neglect = q
                    fast.evaluate_array(x).backward(0.7, w)
                    t0 = time.perf_counter()
                    for _ in range(args.calls):
                        fast.evaluate_array(x).backward(0.7, w)
                    per.append((time.perf_counter() - t0) / args.calls * 1e6)
                times[label].append(statistics.median(per))
        for fast, _, _ in cases:
            fast.neglect = NEGLIGIBLE
        a, b = statistics.median(times["left out"]), statistics.median(times["kept"])
        print(f"{name:14s} {len(cases):5d} {a:9.1f} {b:7.1f} {b / a:16.2f} {dc:16.1e} "
              f"{dgrad:13.1e}")


def bench_walls_closed_loop(args) -> None:
    """The closed loop with the walls' negligible terms left out and kept."""
    import math

    import ergodic_dso.problem._fused2 as fused2

    torch.set_num_threads(1)
    default = fused2.NEGLIGIBLE
    print(f"\nthe case study's closed loop ({args.time:g} s simulated), the walls' negligible "
          "terms left out (default) and kept, every planning call of the robot, ms")
    try:
        for name in args.strategies:
            runs: dict[str, list[dict]] = {"left out": [], "kept": []}
            for k in range(args.loop_rounds):
                for label, q in (("left out", default), ("kept", math.inf)):
                    fused2.NEGLIGIBLE = q
                    r = _episode(name, args.time)
                    runs[label].append(r)
                    print(f"{name:14s} {label:9s} round {k + 1} {r['calls']:3d} calls, median "
                          f"{r['median']:4.0f} mean {r['mean']:4.0f} max {r['max']:4.0f} ms, "
                          f"<100ms {100 * r['under100']:3.0f}%, episode {r['wall']:5.1f} s  "
                          f"{r['status']}, goal {r['goal']:.2f} s, door gap {r['gap']:.2f} s",
                          flush=True)
            ratios = [a["wall"] / b["wall"] for a, b in zip(runs["kept"], runs["left out"],
                                                            strict=True)]
            print(f"{name:14s} kept / left out, episode wall time per round: "
                  + ", ".join(f"{x:.2f}x" for x in ratios))
    finally:
        fused2.NEGLIGIBLE = default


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
    ap.add_argument("--walls", action="store_true",
                    help="only the walls' negligible terms, left out and kept (evaluations)")
    ap.add_argument("--walls-closed-loop", action="store_true",
                    help="with --walls: also the closed loop both ways")
    ap.add_argument("--loop-rounds", type=int, default=2,
                    help="alternating rounds of the closed loop with --walls-closed-loop")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from ergodic_dso.problem._fused2 import kernels

    if kernels() is None:
        raise SystemExit("the fused evaluation needs numba (pip install numba)")
    from ergodic_dso.problem import compile_kernels

    print(f"compiling (or loading) the fused kernels: {compile_kernels():.2f} s")
    if args.walls:
        bench_walls(args)
        if args.walls_closed_loop:
            bench_walls_closed_loop(args)
        return
    if not args.no_evaluation:
        bench_evaluation(args)
    if not args.no_closed_loop:
        bench_closed_loop(args)


if __name__ == "__main__":
    main()
