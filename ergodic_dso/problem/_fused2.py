"""The fused CPU evaluation of a 2-D Gaussian problem with the KL: one numba sweep for the
values and one for the vector-Jacobian product (:mod:`ergodic_dso.problem._fused2_numba`).

The array path of :meth:`~ergodic_dso.problem.gaussian.GaussianEvaluator.evaluate_vjp`
(NumPy on the CPU) makes some four hundred small array operations per evaluation and its
gradient; on the problems of the closed loop (two to a few agents, 8 to 25 steps) their
overhead is most of the time. :class:`FusedGaussian2` computes the same numbers (the same
formulas, in float64, summed in another order: equal to round-off; the tests hold it, the
NumPy and the torch path to autograd, ``tests/problem/test_fast_gaussian.py`` and
``tests/problem/test_motion.py``) in two compiled loops. It applies to the problems the
strategies build (:meth:`FusedGaussian2.applies`): ``d = 2``, the KL, constraints per step
(not aggregated) and no smoothness term; with or without walls (agents whose spread moves
by the corner CDFs of :mod:`~ergodic_dso.measures._bvn2_numba`, those of a constant per-axis
spread by the exact products of CDFs),
pairs and motion rows. numba is
optional: without it (or elsewhere) the array path runs.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import torch
from torch import Tensor

from ergodic_dso._compat import optional_module
from ergodic_dso.distributions.base import Preference
from ergodic_dso.measures._boxes import NEGLIGIBLE, skip_threshold
from ergodic_dso.problem.state import ArrayState, LazyState, ProblemState

if TYPE_CHECKING:
    from ergodic_dso.problem.gaussian import GaussianEvaluator

__all__ = [
    "ArrayEvaluation", "FusedConstants", "FusedGaussian2", "kernels", "warm_problem", "warm_up",
]

_I64 = np.int64


def kernels() -> ModuleType | None:
    """The numba kernels (compiled, or loaded from numba's cache, on first use); ``None``
    where numba is not installed."""
    return optional_module("ergodic_dso.problem._fused2_numba")


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


class ArrayEvaluation(NamedTuple):
    """One fused evaluation in NumPy (:meth:`FusedGaussian2.evaluate_array`)."""

    objective: float
    constraints: np.ndarray  # (C,) the constraint values g
    #: ``(w_obj, w_c (C,)) -> (n,)``: ``d (w_obj f + w_c^T g) / dx`` at this evaluation
    backward: Callable[[float, np.ndarray], np.ndarray]
    factors: tuple[np.ndarray, np.ndarray, np.ndarray]  # (A, T) each: l0, l1, l2 of L


class FusedConstants(NamedTuple):
    """A problem's constants as the compiled inner solve (:mod:`~ergodic_dso.solvers._al_numba`)
    reads them: :func:`~ergodic_dso.problem._fused2_numba.forward`'s arguments after ``x``
    (in its order), then what sizes the work arrays (:attr:`FusedGaussian2` attributes of the
    same names)."""

    # variables
    mean_off: np.ndarray
    raw_off: np.ndarray
    M0: np.ndarray
    R0: np.ndarray
    # the KL
    free: np.ndarray
    abc: np.ndarray
    mq: np.ndarray
    logdet_q: float
    # pairs
    I: np.ndarray  # noqa: E741
    J: np.ndarray
    w2: float
    lb: np.ndarray
    lb_first: np.ndarray
    # walls
    kind: np.ndarray
    cstd: np.ndarray
    cstd_sub: np.ndarray
    cells: np.ndarray
    thr: float
    neglect: float
    max_wall: float
    # motion
    start: np.ndarray
    sidx: np.ndarray
    step2: np.ndarray
    aidx: np.ndarray
    last: np.ndarray
    turn2: np.ndarray
    s: np.ndarray
    motion: int
    pidx: np.ndarray
    anchor: np.ndarray
    spread2: np.ndarray
    pair_first: np.ndarray
    wall_first: np.ndarray
    # not forward's
    walls: bool
    rows: int
    n: int


class FusedGaussian2:
    """The fused evaluation of one problem, built from its
    :class:`~ergodic_dso.problem.gaussian.GaussianEvaluator` (its constants as float64
    arrays, the flat offsets of every agent's variables).

    Attributes
    ----------
    A, T, P, k : agents, steps, pairs, sub-steps per step (0 without motion)
    n : int, the number of flat variables
    """

    def __init__(self, ev: GaussianEvaluator) -> None:
        pb = ev.problem
        self.ev = ev
        self.dtype = pb.dtype
        arr = ev.arrays(True)
        st = ev.stack
        self.A, self.T = A, T = pb.A, pb.T
        self.P = P = len(pb.pairs)
        shapes = pb.variable_shapes()
        self.shapes = shapes
        self.sizes = sizes = [math.prod(sh) for sh in shapes]
        self.n = sum(sizes)
        offsets = [0, *itertools.accumulate(sizes)]
        self.offsets = offsets
        self.mean_off = np.array([offsets[k] if k >= 0 else -1 for k in arr.mean_slot], _I64)
        self.raw_off = np.array([offsets[k] if k >= 0 else -1 for k in arr.raw_slot], _I64)
        M0 = np.zeros((A, T, 2))
        R0 = np.zeros((A, T, 4))
        for i in range(A):
            if arr.mean_slot[i] < 0:
                M0[i] = arr.mean0[i]
            if arr.raw_slot[i] < 0:
                R0[i] = np.asarray(arr.raw0[i], dtype=np.float64).reshape(T, 4)
        self.M0, self.R0 = M0, R0
        # the KL's references
        free = list(range(A)) if arr.free is None else [int(i) for i in arr.free]
        if arr.kl_F:
            self.free = np.array(free, _I64)
            self.abc = _f64(np.stack([np.asarray(c) for c in arr.abc]))
            self.mq = _f64(arr.mq)
        else:
            self.free = np.zeros(0, _I64)
            self.abc = np.zeros((3, 0, T))
            self.mq = np.zeros((0, T, 2))
        self.logdet_q = float(arr.logdet_q)
        # pairs
        self.I = np.array([i for i, _ in pb.pairs], _I64)
        self.J = np.array([j for _, j in pb.pairs], _I64)
        self.w2 = 0.0 if pb.collision_width is None else float(pb.collision_width) ** 2
        self.lb = _f64(pb.pair_log_bounds().detach().cpu()) if P else np.zeros((0, T))
        # walls
        self.thr = skip_threshold(self.dtype)
        # wall terms bounded by exp(-neglect) are left out (_bvn2_numba, "Negligible terms";
        # inf keeps them all)
        self.neglect = NEGLIGIBLE
        # walls: per agent 1 (a full covariance), 2 (a constant per-axis spread) or 0 (none)
        self.kind = np.zeros(A, np.int8)
        self.walls = pb.walls is not None
        k = 0 if pb.motion is None else pb.motion.substeps
        self.cstd = np.zeros((A, T, 2))
        self.cstd_sub = np.zeros((A, k * T, 2))
        if self.walls:
            self.kind[list(st.moving)] = 1
            self.kind[list(st.const)] = 2
            self.cells = _f64(arr.cells)
            for n, i in enumerate(st.const):
                self.cstd[i] = arr.const_std[n]
        else:
            self.cells = np.zeros((0, 2, 2))
        self.max_wall = float(pb.max_wall_mass)
        # motion
        if pb.motion is None:
            self.motion = 0
            self.k = 0
            self.start = np.zeros((A, 2))
            self.sidx = self.aidx = np.zeros(0, _I64)
            self.step2 = self.turn2 = np.zeros(0)
            self.last = np.zeros((0, 2))
            self.s = np.zeros(0)
            self.lb_first = np.zeros(P)
            self.pair_first = np.zeros(P, np.int8)
            self.wall_first = np.zeros(A, np.int8)
            self.pidx = np.zeros(0, _I64)
            self.anchor = np.zeros((0, 3))
            self.spread2 = np.zeros(0)
        else:
            c = ev.motion_constants(True)
            self.motion = 1
            self.k = c.k
            self.start = _f64(c.start)
            self.sidx = np.zeros(0, _I64) if c.idx is None else np.asarray(c.idx, _I64)
            self.step2 = np.zeros(0) if c.idx is None else _f64(c.step2)
            self.aidx = np.zeros(0, _I64) if c.aidx is None else np.asarray(c.aidx, _I64)
            self.turn2 = np.zeros(0) if c.aidx is None else _f64(c.turn2)
            self.last = np.zeros((0, 2)) if c.aidx is None else _f64(c.last)
            self.s = _f64(c.s) if self.k else np.zeros(0)
            self.pidx = np.zeros(0, _I64) if c.pidx is None else np.asarray(c.pidx, _I64)
            self.anchor = np.zeros((0, 3)) if c.pidx is None else _f64(c.anchor)
            self.spread2 = np.zeros(0) if c.pidx is None else _f64(c.spread2)
            # the first interval (the masks of the array path, 1 where checked; the bounds
            # 0 where unchecked: those rows read -1)
            self.lb_first = _f64(c.sub_lb[:, 0, 0]) if P else np.zeros(0)
            self.pair_first = np.asarray(c.pair_first[:, 0, 0]).astype(np.int8)
            self.wall_first = np.asarray(c.wall_first[:, 0, 0]).astype(np.int8)
            if self.walls and st.const and self.k:
                for n, i in enumerate(st.const):
                    self.cstd_sub[i] = c.sub_std[n]
        rows = P * T + (A * T if self.walls else 0)
        if self.motion:
            rows += (len(self.sidx) + len(self.aidx) + len(self.pidx)) * T
            if self.k and P:
                rows += P * self.k * T
            if self.k and self.walls:
                rows += A * self.k * T
        self.rows = rows

    @property
    def constants(self) -> FusedConstants:
        """The constants the compiled inner solve evaluates with (read when asked, so that a
        changed :attr:`neglect` is seen)."""
        c = FusedConstants(*(getattr(self, name) for name in FusedConstants._fields))
        # (scalar types fixed, so that every problem reaches the same compiled signature)
        return c._replace(neglect=float(self.neglect), walls=bool(self.walls),
                          rows=int(self.rows), n=int(self.n))

    def own_constants(self) -> FusedConstants:
        """:attr:`constants` with every array copied: what one solve evaluates with. numba
        counts the references to an array's memory atomically at each compiled call that
        takes it (two counts per array per evaluation), so two solves of one problem on
        two threads that read the same arrays contend for those counters' cache lines;
        with copies each solve counts its own (``docs/motion.md``, "Solves side by
        side")."""
        return FusedConstants(*(v.copy() if isinstance(v, np.ndarray) else v
                                for v in self.constants))

    @staticmethod
    def applies(ev: GaussianEvaluator) -> bool:
        """Whether the fused sweeps compute this problem: 2-D, the KL, per-step constraints,
        no smoothness term, float32 or float64 on the CPU."""
        pb = ev.problem
        return (
            pb.d == 2
            and ev.stack.kl is not None
            and not pb.aggregate
            and not (pb.smoothness > 0 and pb.T >= 3 and pb.free_agents)
            and pb.device.type == "cpu"
            and pb.dtype in (torch.float32, torch.float64)
        )

    def evaluate_array(self, xn: np.ndarray) -> ArrayEvaluation:
        """The objective ``f`` and the constraint values ``g (C,)`` at the flat float64
        variables ``xn (n,)`` and their vector-Jacobian product, all NumPy: the form an
        array-level solver iterates on, without tensors per call. Each evaluation owns its
        intermediate arrays, so its ``backward`` stays valid after later evaluations."""
        K = kernels()
        A, T, P, k = self.A, self.T, self.P, self.k
        kT = k * T
        M = np.empty((A, T, 2))
        l0, l1, l2 = np.empty((A, T)), np.empty((A, T)), np.empty((A, T))
        g = np.empty(self.rows)
        pair_sv = np.empty((P, T, 6))
        wall_jac = np.zeros((A, T, 5))
        D = np.empty((A, T, 2))
        E = np.empty((len(self.aidx), T, 2))
        Ms = np.empty((A, kT, 2))
        s0, s1, s2 = np.empty((A, kT)), np.empty((A, kT)), np.empty((A, kT))
        sub_sv = np.empty((P, kT, 6))
        sub_jac = np.zeros((A, kT, 5))
        # (the kernels compute with numba's IEEE semantics: no NumPy error state to set)
        obj = K.forward(
            xn, self.mean_off, self.raw_off, self.M0, self.R0,
            self.free, self.abc, self.mq, self.logdet_q,
            self.I, self.J, self.w2, self.lb, self.lb_first,
            self.kind, self.cstd, self.cstd_sub, self.cells, self.thr, self.neglect,
            self.max_wall,
            self.start, self.sidx, self.step2, self.aidx, self.last, self.turn2, self.s,
            self.motion, self.pidx, self.anchor, self.spread2,
            self.pair_first, self.wall_first,
            M, l0, l1, l2, g, pair_sv, wall_jac, D, E, Ms, s0, s1, s2, sub_sv, sub_jac,
        )

        def backward(w_obj: float, wc: np.ndarray) -> np.ndarray:
            out = np.empty(self.n)
            K.backward(
                float(w_obj), _f64(wc), self.mean_off, self.raw_off,
                self.free, self.abc, self.mq,
                self.I, self.J,
                self.kind, self.walls, self.max_wall,
                self.sidx, self.step2, self.aidx, self.turn2, self.s, self.motion,
                self.pidx, self.anchor, self.spread2, self.pair_first, self.wall_first,
                M, l0, l1, l2, pair_sv, wall_jac, D, E, s0, s1, s2, sub_sv, sub_jac,
                out,
            )
            return out

        return ArrayEvaluation(float(obj), g, backward, (l0, l1, l2))

    def state(self, x: Tensor | np.ndarray, e: ArrayEvaluation) -> LazyState:
        """The :class:`~ergodic_dso.problem.state.ProblemState` of the evaluation ``e`` at
        ``x (n,)`` (a tensor or float64 array holding the same variables, which the state's
        preferences view): the objective and constraints as tensors of the problem's dtype
        and the preferences, each built when first read."""
        dtype = self.dtype
        ev, pb = self.ev, self.ev.problem
        A, T = self.A, self.T
        l0, l1, l2 = e.factors

        def make_prefs() -> list[Preference]:
            # built only when a caller reads the preferences (most evaluations of a solve
            # read the objective, the constraints and the VJP alone)
            xt = torch.from_numpy(x) if isinstance(x, np.ndarray) else x
            tvars = [v.view(sh) for v, sh in zip(xt.split(self.sizes), self.shapes, strict=True)]
            Cf = Lf = None
            if "mean+cov" in pb.modes:
                c01 = l0 * l1
                Cf = np.stack([l0 * l0, c01, c01, l1 * l1 + l2 * l2], -1).reshape(A, T, 2, 2)
                Lf = np.stack([l0, np.zeros_like(l0), l1, l2], -1).reshape(A, T, 2, 2)
                Cf, Lf = torch.from_numpy(Cf).to(dtype), torch.from_numpy(Lf).to(dtype)
            return ev._preferences(tvars, Cf, Lf)

        return ArrayState(e.objective, e.constraints, dtype, make_prefs)

    def evaluate_vjp(self, x: Tensor) -> tuple[ProblemState, object]:
        """The problem's value at the flat variables ``x (n,)`` and its vector-Jacobian
        product ``(w_obj, w_c (C,)) -> (n,)``, as
        :meth:`~ergodic_dso.problem.gaussian.GaussianEvaluator.evaluate_vjp`
        (:meth:`evaluate_array` wrapped in tensors)."""
        x = x.detach()
        e = self.evaluate_array(_f64(x.numpy()))
        dtype = self.dtype

        def vjp(w_obj: float, w_c: Tensor) -> Tensor:
            return torch.from_numpy(e.backward(w_obj, w_c.detach().cpu().numpy())).to(dtype)

        return self.state(x, e), vjp


def warm_problem():
    """A small problem with walls, a pair and motion rows (three steps, one sub-step): what
    :func:`warm_up` evaluates, and the compiled inner solve's warm-up solves."""
    from ergodic_dso.distributions.gaussian import GaussianPreference
    from ergodic_dso.problem.coupling import CouplingProblem
    from ergodic_dso.problem.motion import Motion

    T = 3
    line = torch.linspace(0.0, 1.0, T, dtype=torch.float64)[:, None]
    cov = 0.1 * torch.eye(2, dtype=torch.float64).expand(T, 2, 2)
    priors = [
        GaussianPreference(torch.cat([line - 1.0, 0.0 * line], 1), cov),
        GaussianPreference(torch.cat([1.0 - line, 0.1 + 0.0 * line], 1), cov),
    ]
    walls = torch.tensor([[[-2.0, 0.5], [2.0, 1.0]]], dtype=torch.float64)
    start = torch.tensor([[-1.2, 0.0], [1.2, 0.1]], dtype=torch.float64)
    motion = Motion(start, torch.tensor([0.6, 0.6], dtype=torch.float64), 1,
                    torch.zeros(2, 2, dtype=torch.float64),
                    torch.tensor([0.5, 0.5], dtype=torch.float64))
    return CouplingProblem(priors, max_overlap=0.05, walls=walls, collision_width=0.2,
                           motion=motion)


def warm_up() -> float:
    """Compile the fused kernels (or load them from numba's cache) now, by evaluating
    :func:`warm_problem` once; returns the seconds it took (0 without numba). The first
    evaluation of a fresh install otherwise pays the compilation (about ten seconds),
    inside whatever it times."""
    if kernels() is None:
        return 0.0
    import time

    t0 = time.perf_counter()
    problem = warm_problem()
    x = torch.cat([v.detach().reshape(-1) for v in problem.variables()])
    state, vjp = problem.evaluate_vjp(x)
    vjp(1.0, torch.ones_like(state.constraints))
    return time.perf_counter() - t0
