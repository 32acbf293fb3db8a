"""The augmented Lagrangian's array path against its tensor path, on the closed loop's own
planning problems.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/bench_array_path.py            # about 4 min
    OMP_NUM_THREADS=1 python benchmarks/bench_array_path.py --rounds 3 --seconds 1
    OMP_NUM_THREADS=1 python benchmarks/bench_array_path.py --compiled  # about 1 min

Where a problem has an array path (the fused 2-D Gaussian sweeps, float64 on the CPU),
``solve(method="al")`` iterates on NumPy vectors: the evaluation, the augmented Lagrangian,
the L-BFGS or per-step BFGS model and the line search without a tensor per evaluation
(:data:`ergodic_dso.solvers.al.ARRAY_PATH`; ``False`` gives the tensor path, the same
iteration in torch operations). The problems are recorded from closed loops: the robot's
``solve`` calls over the first ``--seconds`` of

* the case study (the bottleneck, the cooperative person, ``PlannerConfig`` defaults: plans
  that are motions, two agents, 25 steps, walls, sub-steps) for ``dsc-gaussian`` and ``tsc``;
* CrowdNav circle crossing with 5, 10 and 20 invisible ORCA people (the settings of
  ``experiments/crowdnav_*``: the per-step planner, horizon 8) for ``dsc-gaussian`` and
  ``tsc``.

Each call is solved again ``--rounds`` times on each path, the paths alternating; per
setting it prints the calls, the median time per call on each path, the ratio of the
medians and of the totals, the evaluations per call, and how far the two paths' results
lie apart (status, objective, largest violation). The paths differ in rounding only, so
their iterates part at round-off; the evaluations per call can differ by a few.

``--compiled`` compares instead, on the case study's calls (problems with motion rows, the
L-BFGS model), each inner solve as one compiled loop against the same loop in Python
(:data:`ergodic_dso.solvers.al.COMPILED_INNER`), both on the array path: the median per
call, the ratios, the microseconds per evaluation, and how many calls gave the same result
to the bit (all of them: the two take the same steps).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


def crowd_calls(policy: str, n_humans: int, seconds: float) -> list:
    """The robot's ``solve`` calls over ``seconds`` of CrowdNav case 0 (circle crossing,
    invisible ORCA people, the per-step planner of the strategies' configs), as
    ``(problem, options)``."""
    import ergodic_dso.navigation.strategies as strategies
    from ergodic_dso.studies.crowdnav import run_crowdnav_episode

    calls: list = []
    real = strategies.solve

    def recording(problem, **options):
        calls.append((problem, options))
        return real(problem, **options)

    setting: dict = {"time_limit": seconds}
    if n_humans == 20:  # as crowdnav_strategies_20.yaml: a wider circle, the same density
        setting["circle_radius"] = 8.48528137423857
    strategies.solve = recording
    try:
        run_crowdnav_episode(
            policy=policy, n_humans=n_humans, seed=0, horizon=8, n_particles=64,
            planner={"motion": False, "passing_sides": False}, setting=setting,
        )
    finally:
        strategies.solve = real
    return calls


def case_study_calls(strategy: str, seconds: float) -> list:
    from diagnose_motion import robot_calls

    return [(p, o) for p, o, _, _ in robot_calls(strategy, seconds)]


def alternate(calls: list, rounds: int, set_flag) -> tuple[dict, dict]:
    """The recorded ``calls`` solved ``rounds`` times with ``set_flag(False)`` and with
    ``set_flag(True)``, alternating which goes first; ``set_flag(True)`` after. Returns the
    seconds per flag and call, and the last result per ``(flag, call)``."""
    from ergodic_dso.solvers import solve

    times = {False: [[] for _ in calls], True: [[] for _ in calls]}
    results: dict = {}
    for r in range(rounds):
        for flag in ((False, True) if r % 2 == 0 else (True, False)):
            set_flag(flag)
            for c, (problem, options) in enumerate(calls):
                t0 = time.perf_counter()
                res = solve(problem, **options)
                times[flag][c].append(time.perf_counter() - t0)
                results[flag, c] = res
    set_flag(True)
    return times, results


def _ratios(med: dict) -> dict:
    """Per-call medians ``med[False]``, ``med[True]`` (old, new) as the median of their
    per-call ratios and the ratio of their totals (old / new)."""
    return {
        "ratio_median": statistics.median(
            a / b for a, b in zip(med[False], med[True], strict=True)
        ),
        "ratio_total": sum(med[False]) / sum(med[True]),
    }


def measure(calls: list, rounds: int) -> dict:
    import ergodic_dso.solvers.al as al

    times, results = alternate(calls, rounds, lambda f: setattr(al, "ARRAY_PATH", f))
    med = {f: [statistics.median(t) for t in times[f]] for f in times}
    same_status = sum(
        results[False, c].status == results[True, c].status for c in range(len(calls))
    )
    dobj = max(
        abs(results[False, c].objective - results[True, c].objective)
        / max(1.0, abs(results[False, c].objective))
        for c in range(len(calls))
    )
    dviol = max(
        abs(results[False, c].max_violation - results[True, c].max_violation)
        for c in range(len(calls))
    )
    evals = {
        f: statistics.mean(results[f, c].evaluations for c in range(len(calls)))
        for f in (False, True)
    }
    return {
        "calls": len(calls),
        "tensor_ms": 1e3 * statistics.median(med[False]),
        "array_ms": 1e3 * statistics.median(med[True]),
        **_ratios(med),
        "evals_tensor": evals[False],
        "evals_array": evals[True],
        "same_status": same_status,
        "dobj": dobj,
        "dviol": dviol,
    }


def measure_compiled(calls: list, rounds: int) -> dict:
    """The recorded ``calls`` solved ``rounds`` times with the compiled inner solve and with
    the Python one, alternating: medians, ratios, time per evaluation, identical results."""
    import ergodic_dso.solvers.al as al

    times, results = alternate(calls, rounds, lambda f: setattr(al, "COMPILED_INNER", f))
    med = {f: [statistics.median(t) for t in times[f]] for f in times}
    same = sum(
        results[False, c].objective == results[True, c].objective
        and results[False, c].evaluations == results[True, c].evaluations
        and bool((results[False, c].multipliers == results[True, c].multipliers).all())
        for c in range(len(calls))
    )
    evals = sum(results[True, c].evaluations for c in range(len(calls)))
    return {
        "calls": len(calls),
        "python_ms": 1e3 * statistics.median(med[False]),
        "compiled_ms": 1e3 * statistics.median(med[True]),
        **_ratios(med),
        "python_us_per_eval": 1e6 * sum(med[False]) / evals,
        "compiled_us_per_eval": 1e6 * sum(med[True]) / evals,
        "same": same,
    }


def main_compiled(rounds: int, seconds: float) -> int:
    """``--compiled``: the compiled inner solve against the Python loop."""
    from ergodic_dso.solvers import compile_kernels

    print(f"compiling (or loading) the kernels: {compile_kernels():.2f} s")
    print(f"median per call over {rounds} solves of each recorded call, each inner solve "
          "compiled or in Python (both on the array path)")
    print(f"{'setting':<26}{'calls':>6}{'python ms':>11}{'compiled ms':>13}{'ratio':>7}"
          f"{'total':>7}{'us/eval p/c':>14}{'same':>9}")
    for strategy in ("dsc-gaussian", "tsc", "ptp"):
        calls = case_study_calls(strategy, seconds)
        m = measure_compiled(calls, rounds)
        print(
            f"{'case study ' + strategy:<26}{m['calls']:>6}{m['python_ms']:>11.2f}"
            f"{m['compiled_ms']:>13.2f}{m['ratio_median']:>6.2f}x{m['ratio_total']:>6.2f}x"
            f"{m['python_us_per_eval']:>8.0f}/{m['compiled_us_per_eval']:<5.0f}"
            f"{m['same']:>5}/{m['calls']:<3}",
            flush=True,
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=5, help="solves per call and path")
    parser.add_argument("--seconds", type=float, default=2.0, help="closed-loop seconds recorded")
    parser.add_argument("--compiled", action="store_true",
                        help="the compiled inner solve against the Python loop instead")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.compiled:
        return main_compiled(args.rounds, args.seconds)
    from ergodic_dso.problem._fused2 import kernels, warm_up

    if kernels() is None:
        print("numba is not installed: there is no array path to measure")
        return 1
    print(f"compiling (or loading) the fused kernels: {warm_up():.2f} s")
    settings = [
        (f"case study {s}", lambda s=s: case_study_calls(s, args.seconds))
        for s in ("dsc-gaussian", "tsc")
    ] + [
        (f"crowdnav {n} people {p}", lambda p=p, n=n: crowd_calls(p, n, args.seconds))
        for n in (5, 10, 20)
        for p in ("dsc-gaussian", "tsc")
    ]
    head = (
        f"{'setting':<30}{'calls':>6}{'tensor ms':>11}{'array ms':>10}{'ratio':>7}"
        f"{'total':>7}{'evals t/a':>12}{'status':>8}{'|d obj|':>10}{'|d viol|':>10}"
    )
    print(f"median per call over {args.rounds} solves of each recorded call and path")
    print(head)
    for name, record in settings:
        calls = record()
        m = measure(calls, args.rounds)
        print(
            f"{name:<30}{m['calls']:>6}{m['tensor_ms']:>11.2f}{m['array_ms']:>10.2f}"
            f"{m['ratio_median']:>6.2f}x{m['ratio_total']:>6.2f}x"
            f"{m['evals_tensor']:>6.0f}/{m['evals_array']:<5.0f}"
            f"{m['same_status']:>4}/{m['calls']:<3}{m['dobj']:>10.1e}{m['dviol']:>10.1e}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
