"""The augmented Lagrangian's array path (``solve_al`` iterating on NumPy vectors where the
problem has ``array_path()``, the fused 2-D Gaussian sweeps) held to the tensor path.

The two paths run the same iteration (the same L-BFGS or per-step BFGS model, the same line
search and stopping rules) on the same evaluation; they differ in rounding only (NumPy and
torch sum in other orders, and the array L-BFGS applies the two-loop recursion where the
tensor one applies the compact form of the same matrix). So a direction agrees to about
1e-10 relative, and a solve run to tight tolerances ends at the same plan to the solver's
tolerance: these are the bounds asserted.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import ergodic_dso as eds
import ergodic_dso.solvers.al as al
from ergodic_dso.problem.motion import Motion
from ergodic_dso.solvers import quasi_newton as qn

F64 = torch.float64
numba = pytest.importorskip("numba")


def _head_on(T: int = 12, motion: bool = False, dtype: torch.dtype = F64):
    """Two agents walking at each other 0.4 m apart laterally, a wall box beside one;
    optionally with speed bounds and one sub-step."""
    priors = [
        eds.GaussianPreference.straight_line(
            torch.tensor(start, dtype=F64), torch.tensor(goal, dtype=F64),
            speed, 0.25, T, std=0.3, diffusion=0.02,
        ).to(dtype)
        for start, goal, speed in (([-2.0, 0.2], [2.0, 0.2], 1.0), ([2.0, -0.2], [-2.0, -0.2], 1.2))
    ]
    walls = torch.tensor([[[-0.5, 1.0], [0.5, 2.0]]], dtype=dtype)
    bound = 0.3 * float(eds.overlap(priors[0], priors[1]).max())
    mot = None
    if motion:
        start = torch.tensor([[-2.2, 0.2], [2.3, -0.2]], dtype=F64)
        mot = Motion(start, torch.tensor([0.3, 0.36], dtype=F64), 1)
    return eds.CouplingProblem(priors, max_overlap=bound, walls=walls, motion=mot)


def test_array_path_is_the_fused_float64_cpu_evaluation():
    problem = _head_on()
    fast = problem.array_path()
    assert fast is not None and fast is problem.evaluator._fused2
    x = torch.cat([v.detach().reshape(-1) for v in problem.variables()])
    e = fast.evaluate_array(x.numpy().copy())
    state, vjp = problem.evaluate_vjp(x)
    # the same sweeps: the tensor evaluation is the array one, wrapped
    assert e.objective == float(state.objective)
    np.testing.assert_array_equal(e.constraints, state.constraints.numpy())
    w = np.linspace(0.5, 1.5, e.constraints.size)
    np.testing.assert_array_equal(e.backward(0.7, w), vjp(0.7, torch.from_numpy(w)).numpy())
    # no array path: float32 (the solver iterates in float32 tensors), or no fused sweeps
    assert _head_on(dtype=torch.float32).array_path() is None
    off = _head_on()
    off.evaluator.fused = False
    assert off.array_path() is None
    gen = torch.Generator().manual_seed(0)
    particles = [eds.ParticlePreference.from_preference(p, 16, gen) for p in off.priors]
    assert eds.CouplingProblem(particles, max_overlap=1.0).array_path() is None


def _two_loop(S, Y, g):
    """Nocedal & Wright's algorithm 7.4, written out (oldest pair first)."""
    q = g.copy()
    rho = [1.0 / float(y @ s) for s, y in zip(S, Y, strict=True)]
    alpha = [0.0] * len(S)
    for k in range(len(S) - 1, -1, -1):
        alpha[k] = rho[k] * float(S[k] @ q)
        q = q - alpha[k] * Y[k]
    r = q * (float(S[-1] @ Y[-1]) / float(Y[-1] @ Y[-1]))
    for k in range(len(S)):
        r = r + S[k] * (alpha[k] - rho[k] * float(Y[k] @ r))
    return -r


def test_lbfgs_memory_on_arrays_is_the_two_loop_recursion():
    """Arrays in, arrays out: the compiled recursion and its NumPy fallback against the
    written-out one and against the tensor memory (compact form), as the ring wraps."""
    rng = np.random.default_rng(0)
    n, m = 40, 5
    A = rng.standard_normal((n, n))
    H = A @ A.T + n * np.eye(n)
    arr, ten = qn.LBFGSMemory(m), qn.LBFGSMemory(m)
    S, Y = [], []
    for _ in range(13):  # the ring wraps around twice
        s = rng.standard_normal(n)
        y = H @ s + 0.1 * rng.standard_normal(n)
        arr.push(s, y, float(s @ y))
        ten.push(torch.from_numpy(s), torch.from_numpy(y), float(s @ y))
        S, Y = (S + [s])[-m:], (Y + [y])[-m:]
        g = rng.standard_normal(n)
        got = arr.direction(g)
        assert isinstance(got, np.ndarray)
        want = _two_loop(S, Y, g)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(arr.two_loop(g), want, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ten.direction(torch.from_numpy(g)).numpy(), want,
                                   rtol=1e-10, atol=1e-12)
        assert arr.gamma == pytest.approx(ten.gamma, rel=1e-12)
    arr.reset()
    g = rng.standard_normal(n)
    np.testing.assert_array_equal(arr.direction(g), -g)


def test_lbfgs_iteration_on_arrays_follows_the_tensor_one():
    """A convex quartic: the same iterations, evaluations and end point from both."""
    rng = np.random.default_rng(1)
    n = 30
    A = rng.standard_normal((n, n))
    Q = A @ A.T / n + np.eye(n)
    c = rng.standard_normal(n)

    def fg_np(z):
        r = z - c
        Qr = Q @ r
        return float(0.5 * r @ Qr + 0.25 * (r**4).sum()), Qr + r**3, None

    def fg_t(z):
        f, g, _ = fg_np(z.numpy())
        return f, torch.from_numpy(g), None

    x0 = np.zeros(n)
    f, g, _ = fg_np(x0)
    a = qn.lbfgs(fg_np, x0, f, g, None, qn.LBFGSMemory(8), 200, 1e-10, 1e-14)
    b = qn.lbfgs(fg_t, torch.from_numpy(x0), f, torch.from_numpy(g), None,
                 qn.LBFGSMemory(8), 200, 1e-10, 1e-14)
    assert isinstance(a.x, np.ndarray) and isinstance(b.x, torch.Tensor)
    assert a.iterations == b.iterations and a.evaluations == b.evaluations
    np.testing.assert_allclose(a.x, b.x.numpy(), rtol=0, atol=1e-9)
    assert np.abs(a.g).max() <= 1e-6  # stationary (it stops when f changes by < 1e-14)


@pytest.mark.parametrize("motion", [False, True], ids=["per-step", "motion"])
def test_array_path_solves_like_the_tensor_path(monkeypatch, motion):
    """Tight tolerances, cold and warm (a previous result's plan and multipliers): the same
    status and the same plan to the solver's tolerance on both paths; the array path is
    the one that ran."""
    opts = {"tol": 1e-6, "ftol": 1e-12, "max_outer": 30, "max_inner": 200}
    runs = {}
    for flag in (False, True):
        monkeypatch.setattr(al, "ARRAY_PATH", flag)
        problem = _head_on(motion=motion)
        cold = eds.solve(problem, method="al", **opts)
        warm = eds.solve(problem, method="al", warm_start=cold, **opts)
        runs[flag] = (cold, warm)
    for a, b in zip(runs[False], runs[True], strict=True):
        assert a.converged and b.converged
        assert a.max_violation <= 1e-6 and b.max_violation <= 1e-6
        assert abs(a.objective - b.objective) <= 1e-6 * abs(a.objective)
        for p, q in zip(a.preferences, b.preferences, strict=True):
            torch.testing.assert_close(p.mean(), q.mean(), rtol=0, atol=1e-4)
            torch.testing.assert_close(p.covariance(), q.covariance(), rtol=0, atol=1e-4)
        assert torch.isfinite(b.multipliers).all() and (b.multipliers >= 0).all()
        # multipliers are estimates (to the penalty times the violation): to 0.1 % of scale
        scale = float(a.multipliers.abs().max())
        assert scale > 0
        torch.testing.assert_close(a.multipliers, b.multipliers, rtol=0, atol=1e-3 * scale)
    cold, warm = runs[True]
    assert warm.evaluations < cold.evaluations


def test_array_dot_sums_in_index_order():
    """The array path's inner products add one term after another in index order (the
    BLAS ``ddot`` behind NumPy's ``a @ b`` keeps several partial sums, in an order that
    depends on the CPU): on terms where the order decides the rounding, the result is the
    sequential sum, not the reversed one."""
    a = np.array([1e16, 1.0, -1e16, 1.0])
    ones = np.ones(4)
    assert qn.array_dot(a, ones) == 1.0  # ((1e16 + 1) - 1e16) + 1: the first 1 is lost
    assert qn._asum(np.array([1e16, 1.0, 1.0])) == 1e16  # each 1 lost in turn
    rng = np.random.default_rng(3)
    x = rng.standard_normal(301) * 10.0 ** rng.integers(-8, 9, 301)
    y = rng.standard_normal(301)
    seq = 0.0
    for u, v in zip(x.tolist(), y.tolist(), strict=True):
        seq += u * v
    assert qn.array_dot(x, y) == seq
    seq = 0.0
    for u in x.tolist():
        seq += abs(u)
    assert qn._asum(x) == seq


_DIGEST = """
import hashlib, sys
sys.path.insert(0, sys.argv[1])
import ergodic_dso as eds
import test_array_path as t
res = eds.solve(t._head_on(T=12, motion=True), method="al", tol=1e-8, ftol=1e-12,
                max_outer=30)
h = hashlib.sha256()
for p in res.preferences:
    h.update(p.mean().detach().double().numpy().tobytes())
    h.update(p.covariance().detach().double().numpy().tobytes())
print(res.evaluations, h.hexdigest())
"""


def test_array_path_rounds_the_same_on_every_blas_kernel(tmp_path):
    """A tight solve on the array path gives the same plan to the bit whichever kernels
    OpenBLAS picks for the CPU (``OPENBLAS_CORETYPE`` makes it take those of another core:
    Prescott, SSE3 only, against this machine's own). With NumPy's ``a @ b`` in the line
    search the two took 749 and 812 evaluations to different plans."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "digest.py"
    script.write_text(_DIGEST)
    here = str(Path(__file__).resolve().parent)
    out = []
    for core in (None, "Prescott"):
        env = dict(os.environ, OMP_NUM_THREADS="1")
        env.pop("OPENBLAS_CORETYPE", None)
        if core is not None:
            env["OPENBLAS_CORETYPE"] = core
        run = subprocess.run([sys.executable, str(script), here], env=env,
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]
        out.append(run.stdout.strip().splitlines()[-1])
    assert out[0] == out[1]


def _same_solve(a: eds.SolveResult, b: eds.SolveResult) -> None:
    """Two solves that took the same steps: every number of the result equal to the bit."""
    assert (a.status, a.evaluations, a.iterations, a.inner_iterations) == (
        b.status, b.evaluations, b.iterations, b.inner_iterations)
    assert a.objective == b.objective and a.max_violation == b.max_violation
    assert a.history == b.history
    torch.testing.assert_close(a.multipliers, b.multipliers, rtol=0, atol=0)
    for p, q in zip(a.preferences, b.preferences, strict=True):
        torch.testing.assert_close(p.mean(), q.mean(), rtol=0, atol=0)
        torch.testing.assert_close(p.covariance(), q.covariance(), rtol=0, atol=0)


@pytest.mark.parametrize("case", ["tight", "budget", "penalty"])
def test_compiled_inner_solve_takes_the_python_steps(monkeypatch, case):
    """``COMPILED_INNER``: each inner solve as one compiled loop gives the iterates of
    :func:`~ergodic_dso.solvers.quasi_newton.lbfgs` in Python to the bit (the same formulas
    in the same order), on a tight solve (752 evaluations, L-BFGS restarts across the outer
    iterations), one cut short by an evaluation budget inside a line search, and one from a
    large penalty."""
    kw = {"tight": dict(tol=1e-8, ftol=1e-12, max_outer=30),
          "budget": dict(tol=1e-8, ftol=1e-12, max_evaluations=137),
          "penalty": dict(tol=1e-6, penalty=300.0)}[case]
    calls = []
    inner = al._inner_compiled
    monkeypatch.setattr(al, "_inner_compiled", lambda *a: calls.append(1) or inner(*a))
    runs = []
    for flag in (True, False):
        monkeypatch.setattr(al, "COMPILED_INNER", flag)
        runs.append(eds.solve(_head_on(T=12, motion=True), method="al", **kw))
    assert calls and len(calls) == runs[0].iterations  # every inner solve compiled, once
    _same_solve(*runs)
    if case == "budget":
        assert runs[0].evaluations == 137 and runs[0].status == "max_iterations"


def test_compiled_inner_solve_plans_the_case_study_start_as_python(monkeypatch):
    """The robot's first ``dsc-gaussian`` plan of the bottleneck (the door's walls, the
    cooperative person, every passing start) is the same plan either way."""
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import initial_planning_state
    from ergodic_dso.navigation.strategies import PlannerConfig, make_strategy

    scene = bottleneck()
    planner = PlannerConfig(dt=scene.dt, horizon=scene.horizon)
    plans = []
    for flag in (True, False):
        monkeypatch.setattr(al, "COMPILED_INNER", flag)
        state = initial_planning_state(scene, planner)
        plans.append(make_strategy("dsc-gaussian", planner).plan(state))
    for p, q in zip([plans[0].robot, *plans[0].humans], [plans[1].robot, *plans[1].humans],
                    strict=True):
        torch.testing.assert_close(p.mean(), q.mean(), rtol=0, atol=0)
        torch.testing.assert_close(p.covariance(), q.covariance(), rtol=0, atol=0)


def test_compile_kernels_compiles_the_inner_solve():
    """``solvers.compile_kernels()`` leaves the compiled inner solve ready (a signature
    compiled or loaded from the cache) and returns the seconds it took."""
    from ergodic_dso.measures import _bvn2_numba
    from ergodic_dso.solvers import _al_numba, _trajectory_dual_numba, compile_kernels

    seconds = compile_kernels()
    assert isinstance(seconds, float) and seconds >= 0.0
    assert _al_numba.inner_solve.signatures and _al_numba.evaluate.signatures
    # the trajectory dual's: the subproblem dual, the table sweep for float32 and float64
    # tables, the particles' wall masses
    assert _trajectory_dual_numba.dual_solve.signatures
    assert len(_trajectory_dual_numba.build_blocks.signatures) >= 2
    assert _bvn2_numba.iso_masses.signatures
