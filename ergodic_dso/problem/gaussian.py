"""The stacked evaluation of an all-Gaussian coupling problem: every agent at once as
``(A, T, ...)`` tensors, every pair as ``(P, T, ...)``, closed forms for ``d = 2``.

With ``M (A, T, d)`` and ``L (A, T, d, d)`` every agent's means and Cholesky factors
(``S = L L^T``):

* KL per free agent and step (the references ``N(m_q, L_q L_q^T)``):
  ``0.5 [|L_q^{-1} L|_F^2 + |L_q^{-1} (m_q - m)|^2 - d + log|S_q| - log|S|]``;
* pairs ``(i, j)``: ``log N(m_i - m_j; 0, S_i + S_j + w^2 I)``;
* walls: ``P(W)`` for agents whose spread moves (or is correlated) from the bivariate normal
  CDF at the cells' corners in 2-D (Genz's conditioning beyond 2-D), exact products of CDFs
  for a constant per-axis spread.

:class:`GaussianEvaluator` is built once from the problem and holds the stack's constants
(:mod:`ergodic_dso.problem._gauss_stack`: the stack, the KL's references, the 2-D kernels'
arrays and motion constants). In 2-D with the KL, :meth:`GaussianEvaluator.evaluate_vjp`
chains the written-out kernels of :mod:`ergodic_dso.problem._gauss2` by hand, without
autograd.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.measures._boxes import box_mass_diag as _box_mass_diag
from ergodic_dso.measures._gauss2 import box_mass_chol2 as _box_mass_chol2
from ergodic_dso.measures._gauss2 import fused_walls as _fused_walls
from ergodic_dso.measures._genz import box_mass_full as _box_mass_full
from ergodic_dso.measures._ops import NumpyOps as _NumpyOps
from ergodic_dso.measures._ops import TorchOps as _TorchOps
from ergodic_dso.problem._aggregate import log_total_vjp
from ergodic_dso.problem._factors import LOG_2PI, factor2
from ergodic_dso.problem._fused2 import FusedGaussian2
from ergodic_dso.problem._fused2 import kernels as _fused_kernels
from ergodic_dso.problem._fused2 import warm_up as _warm_up
from ergodic_dso.problem._gauss2 import (
    CoreArrays,
    Gauss2Core,
    Motion2Constants,
    core2_backward,
    core2_forward,
    motion2_vjp,
    walls2_vjp,
)
from ergodic_dso.problem._gauss_stack import (
    GaussianStack,
    build_stack,
    core_arrays,
    motion2_constants,
)
from ergodic_dso.problem.reference import VJP, ReferenceEvaluator
from ergodic_dso.problem.state import LazyState, ProblemState

if TYPE_CHECKING:
    from ergodic_dso.problem.coupling import CouplingProblem

__all__ = ["FAST_NUMPY", "FUSED", "GaussianEvaluator", "compile_kernels"]

#: Default of :attr:`GaussianEvaluator.numpy_on_cpu`: run the written-out 2-D kernels of
#: :meth:`GaussianEvaluator.evaluate_vjp` in NumPy on the CPU (``False``: in torch, as on
#: other devices).
FAST_NUMPY = True

#: Default of :attr:`GaussianEvaluator.fused`: on the CPU, where numba is installed, the 2-D
#: evaluation with the KL in two compiled sweeps (:mod:`~ergodic_dso.problem._fused2`) when
#: it applies, else the NumPy path with the wall masses compiled
#: (:mod:`~ergodic_dso.measures._bvn2_numba`); ``False``: the NumPy path's array kernels.
FUSED = True


def compile_kernels() -> float:
    """Compile the fused evaluation's numba kernels now (or load them from numba's cache),
    so that a timed run does not pay it in its first evaluation; returns the seconds it took
    (about ten on a fresh install, well under one after; 0 without numba)."""
    return _warm_up()


class GaussianEvaluator(ReferenceEvaluator):
    """The stacked evaluation of a problem whose every agent starts Gaussian (see the module
    docstring); the same numbers as :class:`~ergodic_dso.problem.reference.ReferenceEvaluator`
    up to round-off.

    Attributes
    ----------
    stack : GaussianStack
        Where each agent's mean and factor come from (:mod:`ergodic_dso.problem._gauss_stack`).
    numpy_on_cpu : bool
        Run the written-out 2-D kernels in NumPy on the CPU (default :data:`FAST_NUMPY`).
    fused : bool
        On the CPU, where numba is installed, the compiled evaluation (default
        :data:`FUSED`; see there).
    """

    def __init__(self, problem: CouplingProblem):
        super().__init__(problem)
        self.stack: GaussianStack = build_stack(problem)
        self.numpy_on_cpu = FAST_NUMPY
        self.fused = FUSED
        self._fused2: FusedGaussian2 | None = None  # built at the first fused evaluation
        self._fused2_tried = False
        # per array namespace (True: NumPy), built at first use
        self._arrays: dict[bool, CoreArrays] = {}
        self._motion: dict[bool, Motion2Constants] = {}

    @classmethod
    def applies(cls, problem: CouplingProblem) -> bool:
        """Whether every agent's ``init`` is Gaussian."""
        return all(isinstance(q, GaussianPreference) for q in problem.init)

    def arrays(self, numpy: bool) -> CoreArrays:
        """The 2-D kernels' constants, NumPy arrays or torch tensors."""
        arr = self._arrays.get(numpy)
        if arr is None:
            walls = self.problem.walls
            cells = None if walls is None else walls.cells
            arr = self._arrays[numpy] = core_arrays(self.stack, cells, numpy)
        return arr

    def motion_constants(self, numpy: bool) -> Motion2Constants:
        """The 2-D motion kernels' constants, NumPy arrays or torch tensors."""
        c = self._motion.get(numpy)
        if c is None:
            c = self._motion[numpy] = motion2_constants(self.problem, self.stack, numpy)
        return c

    def evaluate(self, variables: Sequence[Tensor]) -> ProblemState:
        """Objective and constraints at ``variables``, stacked (:meth:`evaluate_stacked` and
        the motion rows of the problem's ``motion_values``); a variable list of another
        length agent by agent."""
        if len(variables) != self.stack.n_vars:
            return self.evaluate_loop(variables)
        state = self.evaluate_stacked(variables)
        pb = self.problem
        if pb.motion is None:
            return state
        g = torch.cat([state.constraints, pb.motion_values(pb.preferences(variables))])
        return ProblemState(state.objective, g, state.preferences)

    def evaluate_vjp(self, x: Tensor) -> tuple[ProblemState, VJP]:
        """Evaluate at flat variables ``x (n,)`` and return the vector-Jacobian product: in
        2-D with the KL written out (:meth:`_evaluate_vjp2`), otherwise by autograd."""
        if self.problem.d == 2 and self.stack.kl is not None:
            fast = self._fast2() if self.fused and x.device.type == "cpu" else None
            if fast is not None:
                return fast.evaluate_vjp(x)
            return self._evaluate_vjp2(x)
        return super().evaluate_vjp(x)

    def array_path(self) -> FusedGaussian2 | None:
        """The fused sweeps of this problem (:class:`~ergodic_dso.problem._fused2.
        FusedGaussian2`) where they apply, numba is installed and the problem is float64 on
        the CPU; else ``None``."""
        pb = self.problem
        if not (self.fused and pb.device.type == "cpu" and pb.dtype == torch.float64):
            return None
        if not (pb.d == 2 and self.stack.kl is not None):
            return None
        return self._fast2()

    def evaluate_stacked(self, variables: Sequence[Tensor]) -> ProblemState:
        """The stacked evaluation (see the module docstring), without the motion rows.

        In 2-D everything is written out on the entries of ``L = [[l0, 0], [l1, l2]]`` and
        ``S``: ``det S = s00 s11 - s01^2``, ``S^{-1} = [[s11, -s01], [-s01, s00]] / det``, no
        batched linear algebra; with the KL the objective and the pairs are one autograd node
        (:class:`~ergodic_dso.problem._gauss2.Gauss2Core`).
        """
        pb, st = self.problem, self.stack
        T = pb.T
        free = st.free
        if pb.d == 2 and st.kl is not None:
            obj, lo, W, M, Cfull, Lfull = self._stacked2_kl(variables)
        else:
            M = torch.stack(
                [variables[k] if k >= 0 else st.mean0[i] for i, k in enumerate(st.mean_slot)]
            )
            R = torch.stack(
                [variables[k] if k >= 0 else st.raw0[i] for i, k in enumerate(st.raw_slot)]
            )
            stacked = self._stacked2 if pb.d == 2 else self._stacked_general
            obj, lo, W, Cfull, Lfull = stacked(M, R)
        prefs = self._preferences(variables, Cfull, Lfull)
        if obj is None:
            obj = self.divergence_terms(prefs).sum()
        if pb.smoothness > 0 and T >= 3 and pb.free_agents:
            mu = M if free is None else M[free]
            acc = mu[:, 2:] - 2 * mu[:, 1:-1] + mu[:, :-2]
            obj = obj + pb.smoothness * (acc * acc).sum()
        return ProblemState(obj, pb.assemble_constraints(lo, W), prefs)

    def _stacked2_kl(self, variables: Sequence[Tensor]) -> tuple:
        """2-D with the KL: ``obj, lo (P, T) or None, W (A, T) or None, M (A, T, 2), C, L (A,
        T, 2, 2)``; the KL and the pairs in one autograd node, the walls downstream."""
        pb = self.problem
        w2 = None if pb.collision_width is None else pb.collision_width**2
        arr = self.arrays(False)
        obj, lo, M, l0, l1, l2, Cfull, Lfull = Gauss2Core.apply(arr, w2, *variables)
        if not pb.pairs:
            lo = None
        W = None
        if pb.walls is not None:
            W = self._walls2(M, l0, l1, l2)
        return obj, lo, W, M, Cfull, Lfull

    def _stacked2(self, M: Tensor, R: Tensor) -> tuple:
        """2-D with another divergence (the objective comes from the preferences, ``obj =
        None``): ``obj, lo, W, C, L`` from ``M (A, T, 2)`` and raw factors ``R (A, T, 2,
        2)``."""
        pb, st = self.problem, self.stack
        A, T = pb.A, pb.T
        lo = W = Cfull = Lfull = None
        l0, l1, l2, _ = factor2(R)  # (A, T) each
        c00, c01, c11 = l0 * l0, l0 * l1, l1 * l1 + l2 * l2
        if pb.pairs:
            CC = torch.stack([c00, c01, c11], -1)  # (A, T, 3)
            S = CC[st.I] + CC[st.J]
            if pb.collision_width is not None:
                w2 = pb.collision_width**2
                S = S + torch.tensor([w2, 0.0, w2], dtype=S.dtype, device=S.device)
            s0, s1, s2 = S.unbind(-1)
            dx, dy = (M[st.I] - M[st.J]).unbind(-1)
            det = s0 * s2 - s1 * s1
            quad = (s2 * dx * dx - 2.0 * s1 * dx * dy + s0 * dy * dy) / det
            lo = -0.5 * (2.0 * LOG_2PI + torch.log(det) + quad)
        if pb.walls is not None:
            W = self._walls2(M, l0, l1, l2)
        if any(m == "mean+cov" for m in pb.modes):
            zero = torch.zeros_like(l0)
            Cfull = torch.stack([c00, c01, c01, c11], -1).view(A, T, 2, 2)
            Lfull = torch.stack([l0, zero, l1, l2], -1).view(A, T, 2, 2)
        return None, lo, W, Cfull, Lfull

    def _stacked_general(self, M: Tensor, R: Tensor) -> tuple:
        """Any ``d`` (batched linear algebra): ``obj (None without the KL), lo, W, C, L`` from
        ``M (A, T, d)`` and raw factors ``R (A, T, d, d)``."""
        pb, st = self.problem, self.stack
        d = pb.d
        lo = W = None
        diag = torch.diagonal(R, dim1=-2, dim2=-1)
        L = torch.tril(R, -1) + torch.diag_embed(torch.exp(diag))
        C = L @ L.transpose(-1, -2)
        obj = self._kl_general(M, L, diag.sum(-1)) if st.kl is not None else None
        if pb.pairs:
            S = C[st.I] + C[st.J]
            if pb.collision_width is not None:
                eye = torch.eye(d, dtype=S.dtype, device=S.device)
                S = S + pb.collision_width**2 * eye
            diff = M[st.I] - M[st.J]
            Ls = torch.linalg.cholesky(S)
            z = torch.linalg.solve_triangular(Ls, diff.unsqueeze(-1), upper=False)
            logdet = 2.0 * torch.log(torch.diagonal(Ls, dim1=-2, dim2=-1)).sum(-1)
            lo = -0.5 * (d * LOG_2PI + logdet + (z * z).sum((-2, -1)))
        if pb.walls is not None:
            W = self._walls_general(M, L)
        return obj, lo, W, C, L

    def _preferences(self, variables: Sequence, C, L) -> list[Preference]:
        """The preferences of the stacked evaluation: fixed agents as they are, ``"mean"``
        agents on their fixed spread, the others on the stacked covariances and factors
        ``C, L (A, T, d, d)`` (``None`` without ``"mean+cov"`` agents)."""
        st = self.stack
        prefs: list[Preference] = []
        for i, m in enumerate(self.problem.modes):
            if m == "fixed":
                prefs.append(st.fixed_prefs[i])
                continue
            mean = variables[st.mean_slot[i]]
            if m == "mean":
                fp = st.fixed_prefs[i]
                prefs.append(
                    GaussianPreference(mean, fp.covariance(), validate=False, _chol=fp.cholesky)
                )
            else:
                prefs.append(GaussianPreference(mean, C[i], validate=False, _chol=L[i]))
        return prefs

    def _kl_general(self, M, L, logdet_l) -> Tensor:
        """The stacked KL for any ``d`` (batched triangular products)."""
        pb, st = self.problem, self.stack
        kl = st.kl
        if not kl.F:
            return torch.zeros((), dtype=M.dtype, device=M.device)
        f = st.free
        if f is not None:
            M, L, logdet_l = M[f], L[f], logdet_l[f]
        Aq = kl.Lq_inv @ L
        z = kl.Lq_inv @ (kl.mq - M).unsqueeze(-1)
        total = (Aq * Aq).sum() + (z * z).sum() - 2.0 * logdet_l.sum()
        return 0.5 * (total + (kl.logdet_q - pb.d * kl.F * pb.T))

    def _walls_rows(self, moving: Tensor | None, const_means: Tensor | None) -> Tensor:
        """Wall masses ``(A, T)`` in agent order from the moving and constant groups' rows;
        fixed agents' rows are zero."""
        pb, st = self.problem, self.stack
        rows = [r for r in (moving, const_means) if r is not None]
        n_fixed = pb.A - len(st.moving) - len(st.const)
        if n_fixed:
            rows.append(torch.zeros(n_fixed, pb.T, dtype=pb.dtype, device=pb.device))
        W = torch.cat(rows) if len(rows) > 1 else rows[0]
        return W if st.wall_perm is None else W.index_select(0, st.wall_perm)

    def _const_walls(self, M) -> Tensor | None:
        pb, st = self.problem, self.stack
        if not st.const:
            return None
        cells = pb.walls.cells
        return _box_mass_diag(M[st.const], st.const_std, cells)

    def _walls2(self, M, l0, l1, l2) -> Tensor:
        """Wall masses ``(A, T)`` in 2-D (:func:`~ergodic_dso.measures._gauss2.box_mass_chol2`
        on the factor's entries for the moving agents)."""
        pb, st = self.problem, self.stack
        moving = None
        if st.moving:
            Mm = M
            if len(st.moving) < pb.A:
                idx = st.moving
                Mm, l0, l1, l2 = M[idx], l0[idx], l1[idx], l2[idx]
            m0, m1 = Mm.unbind(-1)
            moving = _box_mass_chol2(
                m0.reshape(-1),
                m1.reshape(-1),
                l0.reshape(-1),
                l1.reshape(-1),
                l2.reshape(-1),
                pb.walls.cells,
            ).view(Mm.shape[0], pb.T)
        return self._walls_rows(moving, self._const_walls(M))

    def _walls_general(self, M, L) -> Tensor:
        pb, st = self.problem, self.stack
        moving = None
        if st.moving:
            Mm, Lm = M[st.moving], L[st.moving]
            n, d = Mm.shape[0], pb.d
            if d == 1:
                moving = _box_mass_diag(Mm, Lm[..., 0], pb.walls.cells)
            else:
                moving = _box_mass_full(
                    Mm.reshape(-1, d), Lm.reshape(-1, d, d), pb.walls.cells
                ).view(n, pb.T)
        return self._walls_rows(moving, self._const_walls(M))

    def _fast2(self) -> FusedGaussian2 | None:
        """The fused evaluation of this problem (built at the first call), or ``None`` where
        it does not apply or numba is not installed."""
        if not self._fused2_tried:
            # (set before the flag: a solve on another thread that sees the flag sees it)
            if FusedGaussian2.applies(self) and _fused_kernels() is not None:
                self._fused2 = FusedGaussian2(self)
            self._fused2_tried = True
        return self._fused2

    def _evaluate_vjp2(self, x: Tensor) -> tuple[ProblemState, VJP]:
        """:meth:`evaluate_vjp` of a 2-D Gaussian problem with the KL: the kernels of
        :mod:`~ergodic_dso.problem._gauss2` (:class:`~ergodic_dso.problem._gauss2.Gauss2Core`'s
        core, the corner CDFs and the exact CDF products of the walls, the motion rows)
        called directly and chained by hand; on the CPU in NumPy
        (:class:`~ergodic_dso.measures._ops.NumpyOps`, a third of torch's per-call
        overhead), on other devices in torch."""
        pb = self.problem
        A, T = pb.A, pb.T
        shapes = pb.variable_shapes()
        sizes = [math.prod(sh) for sh in shapes]
        x = x.detach()
        numpy = self.numpy_on_cpu and x.device.type == "cpu"
        ops = _NumpyOps if numpy else _TorchOps
        cells = None if pb.walls is None else pb.walls.cells
        arr = self.arrays(numpy)
        tvars = [v.view(sh) for v, sh in zip(x.split(sizes), shapes, strict=True)]
        if numpy:
            xn = x.numpy()
            offsets = [0, *itertools.accumulate(sizes)]
            variables = [
                xn[a:b].reshape(sh)
                for a, b, sh in zip(offsets[:-1], offsets[1:], shapes, strict=True)
            ]
        else:
            variables = tvars
        w2 = None if pb.collision_width is None else pb.collision_width**2
        fused = _fused_walls() if numpy and self.fused else None

        def to_torch(a):
            return torch.from_numpy(np.ascontiguousarray(a)) if numpy else a

        # A trial step of a line search may overflow a spread (exp of a raw factor): the
        # value is then infinite and the step is backed off, without NumPy's warnings.
        quiet = np.errstate(over="ignore", invalid="ignore", divide="ignore")
        with torch.no_grad(), quiet:
            obj, lo, M, l0, l1, l2, Cf, Lf, saved = core2_forward(
                ops, arr, w2, variables, factors=False
            )
            W = wall = None
            if cells is not None:
                W, wall = walls2_vjp(ops, arr, M, l0, l1, l2, fused=fused)
            acc = None
            if pb.smoothness > 0 and T >= 3 and pb.free_agents:
                mu = M if arr.free is None else M[arr.free]
                acc = mu[:, 2:] - 2 * mu[:, 1:-1] + mu[:, :-2]
                obj = obj + pb.smoothness * (acc * acc).sum()
            lo_t = to_torch(lo) if pb.pairs else None
            W_t = None if W is None else to_torch(W)
            g = pb.assemble_constraints(lo_t, W_t)
            mot = None
            if pb.motion is not None:
                c = self.motion_constants(numpy)
                mot_values, mot = motion2_vjp(ops, numpy, arr, c, M, l0, l1, l2, w2, fused)
                g = torch.cat([g, to_torch(mot_values)])
            C0 = g.numel() if mot is None else g.numel() - mot_values.shape[0]

        def make_prefs() -> list[Preference]:
            Cf_t = Lf_t = None
            if "mean+cov" in pb.modes:
                shape = (A, T, 2, 2)
                c00, c01, c11 = Cf
                Cf_t = to_torch(ops.stack([c00, c01, c01, c11], -1).reshape(shape))
                Lf_t = to_torch(ops.stack([l0, 0.0 * l1, l1, l2], -1).reshape(shape))
            return self._preferences(tvars, Cf_t, Lf_t)

        obj_t = torch.as_tensor(obj, dtype=x.dtype, device=x.device)
        state = LazyState(obj_t, g, make_prefs)
        n_vars = len(shapes)

        def vjp(w_obj: float, w_c_all: Tensor) -> Tensor:
            with torch.no_grad(), np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                g_lo, g_W = self._step_weights(w_c_all[:C0], lo_t, W_t)
                if numpy:
                    g_lo = None if g_lo is None else g_lo.cpu().numpy()
                    g_W = None if g_W is None else g_W.cpu().numpy()
                g_M = g_l0 = g_l1 = g_l2 = None
                if g_W is not None:
                    g_M, g_l0, g_l1, g_l2 = wall(g_W)
                if mot is not None:
                    w_m = w_c_all[C0:]
                    parts = mot(w_m.cpu().numpy() if numpy else w_m)
                    g_M, g_l0, g_l1, g_l2 = (
                        q if p is None else (p if q is None else p + q)
                        for p, q in zip((g_M, g_l0, g_l1, g_l2), parts, strict=True)
                    )
                if acc is not None:
                    gm = _second_difference_vjp(ops, (2.0 * pb.smoothness * w_obj) * acc, T)
                    if g_M is None:
                        g_M = ops.zeros(M.shape, M)
                    g_M = g_M + gm if arr.free is None else ops.index_add(g_M, arr.free, gm)
                grads = core2_backward(
                    ops, arr, saved, w_obj, g_lo, g_M, g_l0, g_l1, g_l2, n_vars
                )
                flat = [
                    ops.zeros((n,), M) if gr is None else gr.reshape(-1)
                    for gr, n in zip(grads, sizes, strict=True)
                ]
                if numpy:
                    return torch.from_numpy(np.concatenate(flat))
                return torch.cat(flat)

        return state, vjp

    def _step_weights(self, w_c: Tensor, lo: Tensor | None, W: Tensor | None) -> tuple:
        """The weights ``w_c`` of the pair and wall constraints as upstream gradients of the
        log-overlaps ``lo (P, T)`` and the wall masses ``W (A, T)`` (``None`` where there are
        none): per step ``w_c`` itself (``/ p_wall`` for the walls); aggregated, the
        gradient of the log-sum (:func:`~ergodic_dso.problem._aggregate.log_total_vjp`):
        ``w exp(lo - log b - m) / s`` and ``w exp(-m) / (s p_wall)``."""
        pb = self.problem
        A, T, P = pb.A, pb.T, len(pb.pairs)
        g_lo = g_W = None
        if pb.aggregate:
            if w_c.numel():
                log_r = (lo - pb.pair_log_bounds()).flatten() if P else None
                u = None if W is None else (W / pb.max_wall_mass).flatten()
                g_r, g_u = log_total_vjp(w_c.reshape(()), log_r, u)
                if P:
                    g_lo = g_r.view(P, T)
                if W is not None:
                    g_W = (g_u / pb.max_wall_mass).reshape(A, T).contiguous()
        else:
            if P:
                g_lo = w_c[: P * T].view(P, T)
            if W is not None:
                g_W = w_c[P * T :].view(A, T) / pb.max_wall_mass
        return g_lo, g_W


def _second_difference_vjp(ops, ga, T: int):
    """The gradient ``(F, T, 2)`` of the means from upstream gradients ``ga (F, T - 2, 2)`` of
    their second differences ``mu[2:] - 2 mu[1:-1] + mu[:-2]``."""
    gm = ops.zeros(ga.shape[:1] + (T, 2), ga)
    gm[:, :-2] += ga
    gm[:, 1:-1] -= 2.0 * ga
    gm[:, 2:] += ga
    return gm
