""":func:`compile_kernels`: every compiled kernel the solvers run, ready before planning."""

from __future__ import annotations

from ergodic_dso.solvers import al, dual, trajectory

__all__ = ["compile_kernels"]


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
