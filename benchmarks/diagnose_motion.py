"""Why a Gaussian plan that is a motion costs hundreds of evaluations.

Run from the repository root::

    OMP_NUM_THREADS=1 python benchmarks/diagnose_motion.py            # dsc-gaussian, 1 s
    OMP_NUM_THREADS=1 python benchmarks/diagnose_motion.py --strategy tsc --time 2

It drives the case study's closed loop (the bottleneck, the cooperative person, the
defaults of ``PlannerConfig``) for ``--time`` simulated seconds and records every
``solve`` call of the robot's strategy (the warm start and the passing-side starts are
separate calls). It prints, per call, the wall time, the objective evaluations, the inner
(L-BFGS) and outer (multiplier) iterations and the status. Then, for one call (``--call``,
default the first warm-started one), at the start the solver is given (the warm start,
its multipliers ``lambda`` and the closed loop's penalty ``mu``):

* the augmented Lagrangian ``L(x) = f(x) + (|max(0, lambda + mu g(x))|^2 - |lambda|^2) /
  (2 mu)``, its Hessian by central differences of the gradient (``2 n`` evaluations), the
  condition number over the variables that enter the problem (the unused upper entry of
  each Cholesky factor left out), the same after a diagonal (Jacobi) scaling, and where the
  largest and smallest eigenvectors live (agent, step, variable);
* the active rows (``lambda + mu g > 0``) per constraint family;
* how many L-BFGS iterations the subproblem at these multipliers needs to reach the
  solver's gradient tolerance (max-norm ``1e-5``) from the warm start with the initial
  matrix ``H0`` of plain L-BFGS (``gamma I``), with the Gauss-Newton matrix ``(grad^2 f +
  mu J_A^T J_A)^{-1}`` (``J_A`` the active rows' Jacobian), and with the exact Hessian at
  the start, each with a backtracking (Armijo) line search and 20 pairs.

The last part says how much a better model of the curvature could save: the iteration
counts with the exact Hessian as ``H0`` bound what any fixed preconditioner reaches.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

import numpy as np
import torch
from scipy.linalg import cho_factor, cho_solve

GTOL = 1e-5  # the inner gradient tolerance of the closed loop (PlannerConfig.gtol)


def robot_calls(strategy: str, seconds: float) -> list:
    """The robot's ``solve`` calls over ``seconds`` of the case study's closed loop, as
    ``(problem, options, result, wall seconds)`` (the cooperative person's calls, made by
    its own strategy object, are left out)."""
    import ergodic_dso.navigation.strategies as strategies
    from ergodic_dso.navigation.planning import PlannerConfig
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig, simulate

    scene = bottleneck()
    robot = strategies.make_strategy(strategy, PlannerConfig(dt=scene.dt, horizon=scene.horizon))
    calls: list = []
    planning = [False]
    real_solve, real_plan = strategies.solve, robot.plan

    def recording(problem, **options):
        t0 = time.perf_counter()
        result = real_solve(problem, **options)
        if planning[0]:
            calls.append((problem, options, result, time.perf_counter() - t0))
        return result

    def plan(state):
        planning[0] = True
        try:
            return real_plan(state)
        finally:
            planning[0] = False

    robot.plan = plan
    strategies.solve = recording
    try:
        simulate(scene, robot, "cooperative", SimulationConfig(max_time=seconds))
    finally:
        strategies.solve = real_solve
    return calls


def family_rows(prob) -> list[tuple[str, int]]:
    """The constraint vector's families and their row counts, in order."""
    T = prob.T
    rows = []
    if prob.pairs:
        rows.append(("overlap", len(prob.pairs) * T))
    if prob.walls is not None:
        rows.append(("wall", prob.A * T))
    rows += [(name, r * T) for name, r in prob.motion_rows()]
    return rows


def variable_names(prob) -> list[str]:
    """A label per flat variable: agent, mean or Cholesky factor (raw), index."""
    names = []
    shapes = prob.variable_shapes()
    agents = [i for i in prob.free_agents for _ in range(len(shapes) // len(prob.free_agents))]
    for a, sh in zip(agents, shapes, strict=True):
        kind = "mean" if len(sh) == 2 else "factor"
        for idx in np.ndindex(*sh):
            names.append(f"agent {a} {kind}[{', '.join(map(str, idx))}]")
    return names


def numpy_lagrangian(prob, lam: torch.Tensor, mu: float):
    """The solver's own augmented Lagrangian (:mod:`ergodic_dso.solvers.al`) at the fixed
    multipliers ``lam`` and penalty ``mu``, as ``x (n,) -> (L, grad L)`` in NumPy."""
    from ergodic_dso.solvers.al import _Lagrangian

    fg = _Lagrangian(prob, mu)
    fg.start = lam

    def call(x: np.ndarray) -> tuple[float, np.ndarray]:
        f, grad, _ = fg(torch.from_numpy(x))
        return f, grad.numpy().copy()

    return call


def hessian(grad, x: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """Symmetrised central-difference Hessian of ``grad`` at ``x``."""
    n = x.size
    H = np.empty((n, n))
    for k in range(n):
        e = np.zeros(n)
        e[k] = h
        H[:, k] = (grad(x + e) - grad(x - e)) / (2 * h)
    return 0.5 * (H + H.T)


def lbfgs_iterations(fg, x: np.ndarray, H0=None, max_iter: int = 300, m: int = 20):
    """L-BFGS (two-loop recursion, ``H0`` a Cholesky factor or ``None`` for ``gamma I``)
    with a backtracking Armijo line search, until ``|grad|_inf <= GTOL``. Returns the
    iterations, the evaluations and the final value."""
    f, g = fg(x)
    S: list[np.ndarray] = []
    Y: list[np.ndarray] = []
    gamma, evals = 1.0, 1
    for it in range(max_iter):
        if np.abs(g).max() <= GTOL:
            return it, evals, f
        q = g.copy()
        alphas = []
        for s, y in zip(reversed(S), reversed(Y), strict=True):
            a = s @ q / (y @ s)
            alphas.append(a)
            q -= a * y
        r = gamma * q if H0 is None else cho_solve(H0, q)
        for (s, y), a in zip(zip(S, Y, strict=True), reversed(alphas), strict=True):
            r += s * (a - y @ r / (y @ s))
        d = -r
        if H0 is None and not S:
            d = -g * min(1.0, 1.0 / np.abs(g).sum())
        slope, t = g @ d, 1.0
        while True:
            fn, gn = fg(x + t * d)
            evals += 1
            if math.isfinite(fn) and fn <= f + 1e-4 * t * slope:
                break
            t *= 0.5
            if t < 1e-12:
                return it, evals, f
        s, y = t * d, gn - g
        if y @ s > 1e-10 * np.linalg.norm(s) * np.linalg.norm(y):
            S.append(s)
            Y.append(y)
            gamma = (s @ y) / (y @ y)
            if len(S) > m:
                S.pop(0)
                Y.pop(0)
        x, f, g = x + s, fn, gn
    return max_iter, evals, f


def _factor(M: np.ndarray, dead: np.ndarray):
    M = M.copy()
    M[dead, dead] = 1.0
    w = np.linalg.eigvalsh(M)
    if w[0] <= 1e-9 * w[-1]:  # shift an indefinite or singular matrix to positive
        M += (1e-9 * w[-1] - w[0]) * np.eye(len(M))
    return cho_factor(M)


def diagnose(prob, options: dict, top: int = 4) -> None:
    from ergodic_dso.solvers.warm import select_warm

    mu = float(options.get("penalty", 1.0))
    x0, lam0, _, _ = select_warm(prob, options["candidates"], None, mu)
    lam = torch.zeros(0, dtype=prob.dtype) if lam0 is None else lam0.clamp_min(0.0)
    st, vjp = prob.evaluate_vjp(x0)
    g = st.constraints.detach()
    if lam.numel() != g.numel():
        lam = torch.zeros_like(g)
    fg = numpy_lagrangian(prob, lam, mu)
    x = x0.numpy().copy()
    t0 = time.perf_counter()
    H = hessian(lambda z: fg(z)[1], x)
    names = variable_names(prob)
    dead = np.abs(np.diag(H)) < 1e-9
    live = ~dead
    w, V = np.linalg.eigh(H[live][:, live])
    d = np.sqrt(np.abs(np.diag(H[live][:, live])))
    ws = np.linalg.eigvalsh(H[live][:, live] / d[:, None] / d[None, :])
    live_names = [n for n, k in zip(names, live, strict=True) if k]
    print(f"\nthe augmented Lagrangian at the warm start (penalty {mu:g}), "
          f"{int(live.sum())} variables ({int(dead.sum())} unused), Hessian in "
          f"{time.perf_counter() - t0:.1f} s:")
    print(f"  eigenvalues {w[0]:.3g} .. {w[-1]:.3g}: condition number {w[-1] / w[0]:.3g}; "
          f"after Jacobi scaling {ws[-1] / ws[0]:.3g}")
    for label, j in [("largest", -1), ("2nd largest", -2), ("smallest", 0)]:
        v = V[:, j]
        idx = np.argsort(-np.abs(v))[:top]
        parts = ", ".join(f"{live_names[k]} {v[k]:+.2f}" for k in idx)
        print(f"  {label} ({w[j]:.3g}): {parts}")
    shifted = (lam + mu * g).clamp_min(0.0)
    off, act = 0, []
    for name, n in family_rows(prob):
        a = int((shifted[off : off + n] > 0).sum())
        act.append(f"{name} {a}/{n}")
        off += n
    print(f"  active rows (lambda + mu g > 0): {', '.join(act)}")
    rows = torch.nonzero(shifted > 0).flatten().tolist()
    J = np.stack([vjp(0.0, torch.nn.functional.one_hot(torch.tensor(c), g.numel()).to(g))
                  .numpy() for c in rows]) if rows else np.zeros((0, x.size))
    Hf = hessian(lambda z: prob.evaluate_vjp(torch.from_numpy(z))[1](
        1.0, torch.zeros_like(g)).numpy(), x)
    print(f"\nL-BFGS on this subproblem to |grad|_inf <= {GTOL:g} (Armijo backtracking, "
          "20 pairs):")
    for label, H0 in [
        ("H0 = gamma I (plain L-BFGS)", None),
        ("H0 = Gauss-Newton (grad^2 f + mu J_A^T J_A)^-1", _factor(Hf + mu * J.T @ J, dead)),
        ("H0 = exact Hessian at the start, inverted", _factor(H, dead)),
    ]:
        t0 = time.perf_counter()
        it, ev, f = lbfgs_iterations(fg, x.copy(), H0)
        print(f"  {label:<52} {it:>4} iterations, {ev:>4} evaluations, L = {f:.6f}, "
              f"{time.perf_counter() - t0:.2f} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--strategy", default="dsc-gaussian")
    ap.add_argument("--time", type=float, default=1.0, help="simulated seconds")
    ap.add_argument("--call", type=int, default=None,
                    help="the call to diagnose (default: the first warm-started one)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    calls = robot_calls(args.strategy, args.time)
    print(f"{args.strategy}: {len(calls)} solve calls of the robot in {args.time:g} s of the "
          f"closed loop ({time.perf_counter() - t0:.0f} s wall, the person's calls included)")
    print(f"{'call':>4} {'start':>8} {'ms':>7} {'evals':>6} {'inner':>6} {'outer':>6}  status")
    for k, (_, opts, res, s) in enumerate(calls):
        start = "warm" if "candidates" in opts else "side"
        print(f"{k:>4} {start:>8} {1e3 * s:>7.0f} {res.evaluations:>6} "
              f"{res.inner_iterations:>6} {res.iterations:>6}  {res.status}")
    warm = [k for k, c in enumerate(calls) if "candidates" in c[1]]
    k = args.call if args.call is not None else (warm[0] if warm else None)
    if k is None or "candidates" not in calls[k][1]:
        print("no warm-started call to diagnose (try a longer --time)")
        return 0
    print(f"\ncall {k}:")
    diagnose(calls[k][0], calls[k][1])
    return 0


if __name__ == "__main__":
    sys.exit(main())
