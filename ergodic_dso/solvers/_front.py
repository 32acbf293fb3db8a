"""The front door of the solvers: :func:`solve` and the registry :data:`SOLVERS`.

Every solver lives in a module of its own and knows nothing of this one; this module
imports them all and dispatches by name. ``method="auto"`` (the default) picks the fastest
exact method that takes the problem (:data:`AUTO`, in order), else the augmented
Lagrangian, which takes every problem.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable

import torch
from torch import Tensor

from ergodic_dso._validation import (
    ArgumentTypeError,
    OptionCheck,
    check_dtype,
    check_finite,
    check_int,
    describe,
    int_option,
    real_option,
)
from ergodic_dso._validation import check_options as check_scalars
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers import dual, moving, trajectory
from ergodic_dso.solvers.al import OPTION_CHECKS as AL_OPTION_CHECKS
from ergodic_dso.solvers.al import solve_al
from ergodic_dso.solvers.dual import solve_dual
from ergodic_dso.solvers.ibr import solve_ibr
from ergodic_dso.solvers.moving import solve_moving
from ergodic_dso.solvers.result import SolveResult
from ergodic_dso.solvers.trajectory import solve_trajectory_dual
from ergodic_dso.solvers.warm import check_warm_start

__all__ = ["AUTO", "SOLVERS", "pick_method", "solve"]

#: The methods of :func:`solve` by name: ``solver(problem, **options) -> SolveResult``.
SOLVERS: dict[str, Callable[..., SolveResult]] = {
    "al": solve_al,
    "ibr": solve_ibr,
    "dual": solve_dual,
    "trajectory-dual": solve_trajectory_dual,
    "moving": solve_moving,
}


def _dual_error(problem: CouplingProblem, options: dict) -> str | None:
    return dual.problem_error(problem)


def _moving_error(problem: CouplingProblem, options: dict) -> str | None:
    if any(m not in ("weights+positions", "fixed") for m in problem.modes):
        return "not every agent is a 'weights+positions' (or fixed) particle agent"
    return moving.problem_error(problem)


def _trajectory_error(problem: CouplingProblem, options: dict) -> str | None:
    if problem.motion is None:
        return "no motion constraints"
    return trajectory.problem_error(problem, options.get("tol", 1e-2))


#: What ``method="auto"`` tries, in order: ``(method, why_not)`` with ``why_not(problem,
#: options)`` the reason the method does not take the problem (``None``: it does). The
#: first that takes it runs, the augmented Lagrangian where none does.
AUTO: list[tuple[str, Callable[[CouplingProblem, dict], str | None]]] = [
    ("dual", _dual_error),  # weights-only particles, no motion
    ("trajectory-dual", _trajectory_error),  # trajectory-weight particles with a motion
    ("moving", _moving_error),  # weights+positions particles, 1-D/2-D
]


_TOL = real_option(low=0.0)
#: The checks of each method's scalar options, ``check(name, value)`` raising ``ValueError``
#: (a bad value) or ``TypeError`` (a wrong type), each naming the option; the augmented
#: Lagrangian's are its own (:data:`~ergodic_dso.solvers.al.OPTION_CHECKS`, also run when
#: it is called directly), the dual solver checks its options itself.
OPTION_CHECKS: dict[str, dict[str, OptionCheck]] = {
    "al": AL_OPTION_CHECKS,
    "ibr": {"n_iters": int_option(0), "beta": real_option(low=0.0)},
    "trajectory-dual": {"tol": real_option(low=0.0, low_open=True), "max_iter": int_option(1)},
    "dual": {"dtype": lambda name, value: check_dtype(name, value)},
    "moving": {"max_iter": int_option(1), "tol": real_option(low=0.0, low_open=True),
               "polish": int_option(0)},
}


def check_options(problem: CouplingProblem, method: str, options: dict) -> None:
    """Refuse bad options of ``solve(problem, method, **options)`` up front: the scalars of
    :data:`OPTION_CHECKS`, warm starts that cannot start the problem
    (:func:`~ergodic_dso.solvers.warm.check_warm_start`: another ``(T, d)``, number of agents
    or representation), and multipliers that are not a finite ``(C,)`` tensor of the
    problem's constraint count."""
    check_scalars(OPTION_CHECKS.get(method, {}), options)
    check_warm_start(problem, options.get("warm_start"))
    mult = options.get("multipliers")
    if mult is not None and method == "al":
        if not isinstance(mult, Tensor):
            raise ArgumentTypeError(f"multipliers must be a Tensor (C,), got {describe(mult)}")
        check_finite("multipliers", mult)
        C = int(problem.log_rows().numel())
        if mult.numel() != C:
            raise ValueError(
                f"multipliers must hold the problem's {C} constraint values, got "
                f"{describe(mult)}"
            )


@functools.lru_cache(maxsize=64)
def _option_names(fn: Callable[..., SolveResult]) -> frozenset[str] | None:
    """The keyword options of the solver ``fn`` (its parameters after the problem);
    ``None`` for a solver that takes any (``**options``, as a registered one may). Read
    once per function (``solve`` asks on every call)."""
    params = list(inspect.signature(fn).parameters.values())[1:]
    if any(p.kind is p.VAR_KEYWORD for p in params):
        return None
    return frozenset(
        p.name for p in params if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)
    )


def _takes(method: str) -> frozenset[str] | None:
    """The keyword options of ``SOLVERS[method]`` (see :func:`_option_names`)."""
    return _option_names(SOLVERS[method])


def check_option_names(problem: CouplingProblem, method: str, options: dict, auto: bool) -> None:
    """Refuse options that ``method`` does not take (``ValueError``), naming each, the
    methods that take it and, when ``method="auto"`` chose the method, why each of
    :data:`AUTO` declined the problem."""
    takes = _takes(method)
    unknown = [] if takes is None else sorted(set(options) - takes)
    if not unknown:
        return
    parts = []
    for name in unknown:
        takers = [m for m in SOLVERS if name in (_takes(m) or ())]
        where = (
            f"an option of method={'/'.join(repr(m) for m in takers)}" if takers
            else "an option of no method"
        )
        parts.append(f"{name!r} ({where})")
    msg = f"solve(method={method!r}) takes no option {', '.join(parts)}"
    if auto:
        why = []
        for name, why_not in AUTO:
            reason = why_not(problem, options)
            if reason is not None:
                why.append(f"{name!r}: {reason}")
        if why:
            msg += f"; method='auto' ran {method!r} because the others decline: " + "; ".join(why)
    raise ValueError(msg)


def pick_method(problem: CouplingProblem, **options) -> str:
    """The method ``solve(problem, method="auto", **options)`` runs: the first of
    :data:`AUTO` that takes the problem and every option given, else ``"al"``."""
    for name, why_not in AUTO:
        takes = _takes(name)
        if takes is not None and any(k not in takes for k in options):
            continue
        if why_not(problem, options) is None:
            return name
    return "al"


def solve(problem: CouplingProblem, method: str = "auto", **options) -> SolveResult:
    """Solve a coupling problem.

    Parameters
    ----------
    problem : CouplingProblem
    method : {"auto", "al", "dual", "trajectory-dual", "moving", "ibr"}
        ``"auto"`` (default): the fastest exact method that takes the problem and the
        options given (:func:`pick_method`): ``"dual"`` for weights-only particle problems
        without motion, ``"trajectory-dual"`` for trajectory-weight particle problems with
        motion constraints, ``"moving"`` for problems whose agents are all
        ``"weights+positions"`` (or fixed) particles in 1-D or 2-D without smoothness, an
        aggregate or acceleration rows, else
        ``"al"``. ``"al"``: the augmented Lagrangian, every problem
        (:func:`~ergodic_dso.solvers.al.solve_al`); ``"dual"``: the dual solver for
        weights-only particle problems (:func:`~ergodic_dso.solvers.dual.solve_dual`; much
        faster there); ``"trajectory-dual"``: the dual solver for trajectory-weight particle
        problems (:func:`~ergodic_dso.solvers.trajectory.solve_trajectory_dual`);
        ``"moving"``: particles whose positions and weights are solved for, per step or as
        trajectories with a motion (:func:`~ergodic_dso.solvers.moving.solve_moving`);
        ``"ibr"``: iterative best response (particles only, no constraint,
        :func:`~ergodic_dso.solvers.ibr.solve_ibr`).
        Any other key of :data:`SOLVERS`.
    **options
        ``warm_start`` (every method that takes one): a :class:`SolveResult` or one
        preference per agent, the starting point of each free agent (a fixed agent's entry
        is not used). Each must have the problem's ``(T, d)`` and the representation the
        agent is optimised in: a :class:`~ergodic_dso.GaussianPreference` for a Gaussian
        agent, a :class:`~ergodic_dso.ParticlePreference` for a particle agent, of the same
        number of particles when only its weights are optimised. A warm start in another
        representation is refused (``TypeError``), not converted: which particles or
        moments to take is the caller's choice (``ParticlePreference.from_preference``,
        ``GaussianPreference(p.mean(), p.covariance())``).
        ``"al"``: ``warm_start`` (multipliers are reused from a result), ``tol`` (relative
        violation, default ``1e-4``), ``ftol``,
        ``max_outer``, ``max_inner``, ``penalty``, ``penalty_growth``, ``max_penalty``,
        ``multipliers``, ``history_size`` (L-BFGS pairs, where the per-step BFGS model does
        not apply), ``progress``, ``gtol`` (the inner gradient tolerance, max-norm),
        ``time_limit`` (a real-time budget in seconds: the best iterate so far, status
        ``"time_limit"``), ``max_evaluations`` (the same budget counted in evaluations,
        which does not depend on the machine's speed: status ``"max_iterations"``),
        ``curvature``, ``candidates``. Every method: ``threads``
        (intra-op CPU threads during the solve, default 1; ``None`` leaves torch's setting).
        ``"ibr"``: ``warm_start``, ``n_iters``, ``beta``. The dual solvers: see theirs.

    Returns
    -------
    SolveResult
        ``method`` names the method that ran.

    Raises
    ------
    ValueError
        Unknown method or options, a bad option value (a negative or NaN tolerance, a
        penalty that is not positive, ``penalty_growth <= 1``, ...: :data:`OPTION_CHECKS`),
        a warm start of another ``(T, d)``, number of agents or number of particles,
        multipliers of another length than the problem's constraints, a safety bound that
        fixed particles cannot meet, or a method that does not take the problem (the dual
        solvers decline bounds far below their kernel values).
    TypeError
        An option of the wrong type (a string for a number, a float for a count, ...), or a
        warm start in another representation than the agent's.
    """
    if not isinstance(problem, CouplingProblem):
        raise ArgumentTypeError(
            f"problem must be a CouplingProblem, got {type(problem).__name__}"
        )
    if not isinstance(method, str):
        raise ArgumentTypeError(
            f"method must be 'auto' or one of {sorted(SOLVERS)}, got {describe(method)}"
        )
    if method != "auto" and method not in SOLVERS:
        raise ValueError(f"method must be 'auto' or one of {sorted(SOLVERS)}, got {method!r}")
    threads = options.pop("threads", 1)
    if threads is not None:
        check_int("threads", threads, 1)
    if "tol" in options:
        _TOL("tol", options["tol"])
    auto = method == "auto"
    if auto:
        method = pick_method(problem, **options)
    check_option_names(problem, method, options, auto)
    check_options(problem, method, options)
    # Weights that drift below exp(-708) become subnormal floats, whose arithmetic is
    # 10-20x slower on x86; flush them to zero during the solve (restored afterwards).
    flushed = torch.set_flush_denormal(True)
    # Planning problems are many small tensor operations: extra intra-op threads only add
    # synchronisation (a small batched Cholesky is ~1000x slower with 2 threads on a busy
    # machine), so the solve runs single-threaded on the CPU unless told otherwise.
    saved = torch.get_num_threads()
    if threads is not None and problem.device.type == "cpu":
        torch.set_num_threads(int(threads))
    try:
        result = SOLVERS[method](problem, **options)
    except TypeError as exc:
        if "unexpected keyword" in str(exc):
            raise ValueError(f"solve(method={method!r}): {exc}") from exc
        raise
    finally:
        torch.set_num_threads(saved)
        if flushed:
            torch.set_flush_denormal(False)
    result.method = method
    return result
