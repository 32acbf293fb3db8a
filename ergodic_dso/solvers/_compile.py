""":func:`compile_kernels`: every compiled kernel the solvers run, ready before planning."""

from __future__ import annotations

from ergodic_dso.solvers import al, dual, trajectory

__all__ = ["compile_kernels", "ensure_compiled"]

_COMPILED = False  # compile_kernels() has run in this process


def compile_kernels() -> float:
    """Compile now, or load from numba's cache, the kernels of the augmented Lagrangian
    (the fused Gaussian evaluation and its compiled inner solve,
    :func:`~ergodic_dso.solvers.al.compile_kernels`) and of the trajectory-weight solver
    (the table sweep, the subproblem dual and the particles' wall masses,
    :func:`~ergodic_dso.solvers.trajectory.compile_kernels`) and of the per-step dual (its
    fused kernels and compiled loop, :func:`~ergodic_dso.solvers.dual.compile_kernels`),
    so that no planning call pays it (about a minute on a fresh install, about a second
    from the cache); returns the seconds it took (0 without numba)."""
    return al.compile_kernels() + trajectory.compile_kernels() + dual.compile_kernels()


def ensure_compiled() -> float:
    """:func:`compile_kernels` the first time it is called in this process, nothing after
    (the runners of the sweeps call it before an episode's first timed plan); returns the
    seconds it took (0 after the first call)."""
    global _COMPILED
    if _COMPILED:
        return 0.0
    seconds = compile_kernels()
    _COMPILED = True
    return seconds
