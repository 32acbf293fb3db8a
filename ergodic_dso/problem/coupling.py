"""The distribution space coupling problem (paper, section III), apart from any solver.

.. math::

    \\min_{P_1..P_A} \\sum_i \\sum_t D(P_i^t \\| \\bar P_i^t)
    \\quad \\text{s.t.} \\quad V_d(\\rho_{ij}) \\langle P_i^t, P_j^t \\rangle \\le p_{coll},
    \\quad P_i^t(W) \\le p_{wall}

for every step ``t``, pair ``i < j`` and agent ``i``. A :class:`CouplingProblem` knows its
variables (what is optimised, per agent), how to turn a flat list of tensors into
preferences, and how to evaluate the objective and the constraints as ``g <= 0``; it knows
nothing about how it is solved (see :mod:`ergodic_dso.solvers.al`).

What is optimised, per agent (``optimize``):

* Gaussian agents: ``"mean+cov"`` (distribution space coupling: intent and flexibility),
  ``"mean"`` (trajectory space coupling: the spread stays at the prior's), or ``"fixed"``;
* particle agents: ``"weights"`` (per-step log-weights of fixed prior samples),
  ``"trajectory-weights"`` (one log-weight per trajectory sample, shared by every step),
  ``"weights+positions"``, or ``"fixed"``.

Constraint functions, all dimensionless and ``<= 0`` when met:

* pairs: ``log <P_i^t, P_j^t> - log b_ij`` (log space keeps the scale of overlaps that span
  tens of orders of magnitude);
* walls: ``P_i^t(W) / p_wall - 1``;
* aggregated (the paper's single constraint, ``aggregate=True``):
  ``(sum_{t,i<j} <P_i^t, P_j^t> / b_ij + sum_{t,i} P_i^t(W) / p_wall) / budget - 1``;
* with ``motion`` (:class:`~ergodic_dso.problem.motion.Motion`, plans that are motions), after
  those: the speed of every free agent's intent, then the pairs and the walls at the
  interpolated sub-steps (rows of ``T`` each, see :mod:`ergodic_dso.problem.motion`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields

import numpy as np
import torch
from torch import Tensor

from ergodic_dso.distributions.preferences import (
    GaussianMixturePreference,
    GaussianPreference,
    ParticlePreference,
    Preference,
)
from ergodic_dso.measures.divergences import DIVERGENCES, kl_gaussian
from ergodic_dso.measures.safety import (
    Walls,
    _active_cells,
    _box_mass_chol2,
    _box_mass_diag,
    _box_mass_diag_vjp,
    _box_mass_full,
    _chol2,
    _genz2_backward,
    _genz2_forward,
    _legendre,
    _NumpyOps,
    _TorchOps,
    ball_volume,
    log_overlap,
    wall_mass,
)
from ergodic_dso.problem import motion as mk
from ergodic_dso.problem.motion import Motion, interpolate, pair_log_overlaps2, speed_rows

__all__ = ["CouplingProblem", "ProblemState"]

GAUSSIAN_MODES = ("mean+cov", "mean", "fixed")
PARTICLE_MODES = ("weights", "trajectory-weights", "weights+positions", "fixed")
#: particle modes whose positions do not move (kernel tables can be computed once)
FIXED_POSITION_MODES = ("weights", "trajectory-weights", "fixed")


@dataclass
class ProblemState:
    """What one evaluation of the problem returns.

    Attributes
    ----------
    objective : Tensor ()
        ``sum_i sum_t D(P_i^t || Pbar_i^t)`` (+ the smoothness term).
    constraints : Tensor (C,)
        All constraint functions ``g``; met when ``g <= 0``.
    preferences : list[Preference]
    """

    objective: Tensor
    constraints: Tensor
    preferences: list[Preference]


class _LazyState(ProblemState):
    """A :class:`ProblemState` whose preferences are built at first access (a solver reads
    them once, after its last evaluation)."""

    def __init__(self, objective: Tensor, constraints: Tensor, make: Callable[[], list]):
        self.objective = objective
        self.constraints = constraints
        self._make = make
        self._prefs: list[Preference] | None = None

    @property  # type: ignore[override]
    def preferences(self) -> list[Preference]:
        if self._prefs is None:
            self._prefs = self._make()
        return self._prefs

    @preferences.setter
    def preferences(self, value: list[Preference]) -> None:
        self._prefs = value


def _per_particle_wall_mass(p: ParticlePreference, walls: Walls) -> Tensor:
    """Mass of each particle's kernel inside the walls, ``(T, N)``."""
    from ergodic_dso.measures.safety import _box_mass_iso

    cells = walls.cells.to(dtype=p.dtype, device=p.device)
    return _box_mass_iso(p.particles, p.bandwidth.unsqueeze(-1), cells)


def _tril_raw_from_chol(chol: Tensor) -> Tensor:
    raw = torch.tril(chol, -1)
    return raw + torch.diag_embed(torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)))


def _chol_from_raw(raw: Tensor) -> Tensor:
    return torch.tril(raw, -1) + torch.diag_embed(torch.exp(torch.diagonal(raw, dim1=-2, dim2=-1)))


_LOG_2PI = math.log(2 * math.pi)


@dataclass
class _GaussianStack:
    """Constants of the stacked evaluation of an all-Gaussian problem (built at first use).

    Every agent's mean and raw Cholesky factor (``_tril_raw_from_chol``: strict lower
    triangle, log-diagonal) are stacked into ``M (A, T, d)`` and ``R (A, T, d, d)``; a free
    agent contributes its variables, the others constants.

    Attributes
    ----------
    n_vars : int, length of the variable list this stack evaluates
    mean_slot, raw_slot : list[int], per agent the index of its mean / raw-factor variable,
        ``-1`` for a constant
    mean0, raw0 : list[Tensor | None], per agent the constant mean ``(T, d)`` / raw factor
        ``(T, d, d)`` where there is no variable
    fixed_prefs : list[Preference | None], per agent the preference returned as it is
        (fixed agents) or the fixed spread of a ``"mean"`` agent (whose covariance and
        Cholesky factor are reused)
    free : Tensor (F,) or None, the free agents (``None``: all agents are free)
    kl : dict or None, reference constants of the stacked KL (``None``: the objective is
        :meth:`CouplingProblem.divergence_terms` on the preferences)
    I, J : Tensor (P,) or None, the pairs' agents
    moving : list[int], agents whose wall mass goes through Genz's cubature (a spread that is
        optimised or correlated)
    const : list[int], agents with a constant per-axis spread ``const_std (n, T, d)`` (a
        trajectory point, or a fixed diagonal covariance): exact products of CDFs
    wall_perm : Tensor (A,) or None, the agent order of ``cat([moving, const, fixed])`` rows
    """

    n_vars: int
    mean_slot: list[int]
    raw_slot: list[int]
    mean0: list
    raw0: list
    fixed_prefs: list
    free: Tensor | None
    kl: dict | None
    I: Tensor | None = None
    J: Tensor | None = None
    moving: list = field(default_factory=list)
    const: list = field(default_factory=list)
    const_std: Tensor | None = None
    wall_perm: Tensor | None = None
    arrays: dict = field(default_factory=dict)


def _factor2(R: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Entries of ``L = [[l0, 0], [l1, l2]]`` from raw factors ``R (..., 2, 2)``:
    ``l0 = exp(R00)``, ``l1 = R10``, ``l2 = exp(R11)``, and ``log det L = R00 + R11``."""
    r00, _, r10, r11 = R.flatten(-2).unbind(-1)
    return torch.exp(r00), r10, torch.exp(r11), r00 + r11


VJP = Callable[[float, Tensor], Tensor]

#: Run the written-out 2-D kernels of :meth:`CouplingProblem.evaluate_vjp` in NumPy on the
#: CPU (``False``: in torch, as on other devices).
FAST_NUMPY = True


@dataclass
class _CoreArrays:
    """The constants of a :class:`_GaussianStack` that the 2-D kernels read, as torch tensors
    or as NumPy arrays (for :class:`~ergodic_dso.measures.safety._NumpyOps`)."""

    mean_slot: list[int]
    raw_slot: list[int]
    mean0: list
    raw0: list
    free: object  # (F,) indices or None (all agents free)
    free_set: set | None
    I: object
    J: object
    kl_F: int
    abc: tuple | None
    mq: object
    logdet_q: float
    const: object  # indices of the constant-spread wall agents, or None
    moving: object  # indices of the moving-spread wall agents, or None (all agents)
    const_std: object
    cells: object
    u: object
    w: object


def _core_arrays(st: _GaussianStack, cells: Tensor | None, numpy: bool) -> _CoreArrays:
    """:class:`_CoreArrays` of ``st`` (cached on it), torch or NumPy."""
    key = "np" if numpy else "torch"
    cached = st.arrays.get(key)
    if cached is not None:
        return cached

    def conv(x):
        if x is None or not numpy:
            return x
        return x.detach().cpu().numpy()

    A = len(st.mean_slot)
    kl = st.kl or {"F": 0}
    dev = None if cells is None else cells.device
    dtype = None if cells is None else cells.dtype
    u = w = None
    if cells is not None:
        u, w = _legendre(24, dtype, dev)
    moving = None
    if st.moving and len(st.moving) < A:
        moving = torch.tensor(st.moving, dtype=torch.long, device=dev)
    const = torch.tensor(st.const, dtype=torch.long, device=dev) if st.const else None
    arr = _CoreArrays(
        mean_slot=st.mean_slot,
        raw_slot=st.raw_slot,
        mean0=[conv(m) for m in st.mean0],
        raw0=[conv(r) for r in st.raw0],
        free=conv(st.free),
        free_set=None if st.free is None else set(st.free.tolist()),
        I=conv(st.I),
        J=conv(st.J),
        kl_F=kl["F"],
        abc=tuple(conv(t) for t in kl["abc"]) if kl["F"] else None,
        mq=conv(kl.get("mq")),
        logdet_q=float(kl.get("logdet_q", 0.0)),
        const=conv(const),
        moving=conv(moving),
        const_std=conv(st.const_std),
        cells=conv(cells),
        u=conv(u),
        w=conv(w),
    )
    st.arrays[key] = arr
    return arr


def _core2_forward(
    ops, arr: _CoreArrays, w2: float | None, variables: Sequence, factors: bool = True
):
    """The stacked 2-D Gaussian core (see :class:`_Gauss2Core`) in the namespace ``ops``.

    Returns ``obj, lo, M, l0, l1, l2, C, L`` (``C, L (A, T, 2, 2)``; with ``factors=False``
    their entries ``(c00, c01, c11)`` and ``(l0, l1, l2)`` instead) and the intermediates of
    :func:`_core2_backward`.
    """
    M = ops.stack(
        [variables[k] if k >= 0 else arr.mean0[i] for i, k in enumerate(arr.mean_slot)], 0
    )
    R = ops.stack(
        [variables[k] if k >= 0 else arr.raw0[i] for i, k in enumerate(arr.raw_slot)], 0
    )
    r00, r10, r11 = R[..., 0, 0], R[..., 1, 0], R[..., 1, 1]
    l0, l1, l2 = ops.exp(r00), r10, ops.exp(r11)
    c00, c01, c11 = l0 * l0, l0 * l1, l1 * l1 + l2 * l2
    f = arr.free
    obj = ops.zeros((), M)
    saved_kl = None
    if arr.kl_F:
        Mf, f0, f1, f2 = (M, l0, l1, l2) if f is None else (M[f], l0[f], l1[f], l2[f])
        ldf = (r00 + r11) if f is None else (r00[f] + r11[f])
        a, b, c = arr.abc
        dm = arr.mq - Mf
        dm0, dm1 = dm[..., 0], dm[..., 1]
        t0, t1, t2 = a * f0, b * f0 + c * f1, c * f2
        z0, z1 = a * dm0, b * dm0 + c * dm1
        total = (t0 * t0 + t1 * t1 + t2 * t2 + z0 * z0 + z1 * z1 - 2.0 * ldf).sum()
        obj = 0.5 * (total + (arr.logdet_q - 2.0 * arr.kl_F * M.shape[1]))
        saved_kl = (t0, t1, t2, z0, z1)
    lo = None
    saved_pair = None
    if arr.I is not None:
        lo, saved_pair = pair_log_overlaps2(ops, M, l0, l1, l2, arr.I, arr.J, w2)
    shape = (*l0.shape, 2, 2)
    if factors:
        C = ops.stack([c00, c01, c01, c11], -1).reshape(shape)
        L = ops.stack([l0, 0.0 * l1, l1, l2], -1).reshape(shape)
    else:  # the caller builds them later, from (c00, c01, c11) and (l0, l1, l2)
        C, L = (c00, c01, c11), (l0, l1, l2)
    return obj, lo, M, l0, l1, l2, C, L, (saved_kl, saved_pair, l0, l1, l2)


def _core2_backward(ops, arr: _CoreArrays, saved, g_obj, g_lo, g_M, g_l0, g_l1, g_l2, n_vars):
    """Vector-Jacobian product of :func:`_core2_forward`: the upstream gradients of ``obj``
    (a number), ``lo (P, T)``, ``M (A, T, 2)`` and ``l0, l1, l2 (A, T)`` (each may be
    ``None``) to one gradient per variable (``None`` where nothing flows)."""
    saved_kl, saved_pair, l0, l1, l2 = saved
    shape = l0.shape
    gM = ops.zeros((*shape, 2), l0) if g_M is None else g_M
    G0 = ops.zeros(shape, l0) if g_l0 is None else g_l0
    G1 = ops.zeros(shape, l0) if g_l1 is None else g_l1
    G2 = ops.zeros(shape, l0) if g_l2 is None else g_l2
    if saved_pair is not None and g_lo is not None:
        s0, s1, s2, idet, v0, v1 = saved_pair
        # d lo / d S on the symmetric entries (s1 stands for both off-diagonal entries)
        hs = ops.stack(
            [
                -0.5 * g_lo * (s2 * idet - v0 * v0),
                -g_lo * (-s1 * idet - v0 * v1),
                -0.5 * g_lo * (s0 * idet - v1 * v1),
            ],
            -1,
        )  # (P, T, 3)
        gv = ops.stack([-g_lo * v0, -g_lo * v1], -1)
        gM = ops.index_add(ops.index_add(gM, arr.I, gv), arr.J, -gv)
        Gc = ops.index_add(ops.index_add(ops.zeros((*shape, 3), l0), arr.I, hs), arr.J, hs)
        gc00, gc01, gc11 = Gc[..., 0], Gc[..., 1], Gc[..., 2]
        G0 = G0 + 2.0 * l0 * gc00 + l1 * gc01
        G1 = G1 + l0 * gc01 + 2.0 * l1 * gc11
        G2 = G2 + 2.0 * l2 * gc11
    g_logdet = None
    if saved_kl is not None and g_obj is not None:
        t0, t1, t2, z0, z1 = saved_kl
        a, b, c = arr.abc
        k0, k1, k2 = g_obj * (a * t0 + b * t1), g_obj * (c * t1), g_obj * (c * t2)
        km = ops.stack([-g_obj * (a * z0 + b * z1), -g_obj * (c * z1)], -1)
        f = arr.free
        if f is None:
            G0, G1, G2, gM = G0 + k0, G1 + k1, G2 + k2, gM + km
        else:
            G0, G1, G2 = ops.index_add(G0, f, k0), ops.index_add(G1, f, k1), ops.index_add(
                G2, f, k2
            )
            gM = ops.index_add(gM, f, km)
        g_logdet = g_obj
    # raw factor: l0 = exp(R00), l1 = R10, l2 = exp(R11); the KL's -log det L = -(R00 + R11)
    gR00, gR11 = G0 * l0, G2 * l2
    out: list = [None] * n_vars
    free = arr.free_set
    for i, (km_, kr) in enumerate(zip(arr.mean_slot, arr.raw_slot, strict=True)):
        if km_ >= 0:
            out[km_] = gM[i]
        if kr >= 0:
            r00, r11 = gR00[i], gR11[i]
            if g_logdet is not None and (free is None or i in free):
                r00, r11 = r00 - g_logdet, r11 - g_logdet
            out[kr] = ops.stack([r00, 0.0 * r00, G1[i], r11], -1).reshape((*r00.shape, 2, 2))
    return out


class _Gauss2Core(torch.autograd.Function):
    """The stacked 2-D Gaussian core with its gradient written out (first derivatives only).

    From the variables (and the stack's constants for the other agents) it returns

    * ``obj``: ``sum_{i free, t} KL(N(m, L L^T) || N(m_q, L_q L_q^T))``, written out with
      ``L_q^{-1} L = [[a l0, 0], [b l0 + c l1, c l2]]`` and ``z = L_q^{-1} (m_q - m)``;
    * ``lo (P, T)``: ``log N(m_i - m_j; 0, S)``, ``S = S_i + S_j + w^2 I``;
    * ``M (A, T, 2)`` and the factor's entries ``l0, l1, l2 (A, T)``, for the walls and the
      smoothness term downstream (their gradients come back through ``backward``);
    * ``C, L (A, T, 2, 2)``: covariances and factors for the returned preferences (not
      differentiable).

    Backward, with ``v = S^{-1} (m_i - m_j)``: ``d lo / d m_i = -v``, ``d lo / d S =
    -(S^{-1} - v v^T) / 2``; the KL gives ``d / d l0 = a t0 + b t1``, ``d / d l1 = c t1``,
    ``d / d l2 = c t2`` and ``d / d m = -L_q^{-T} z``; ``S_i = L_i L_i^T`` and ``l0 =
    exp(R00)``, ``l2 = exp(R11)`` chain it to the raw factors. One autograd node instead of
    about a hundred. The math is :func:`_core2_forward` and :func:`_core2_backward`.
    """

    @staticmethod
    def forward(ctx, arr, w2, *variables):
        ctx.set_materialize_grads(False)
        obj, lo, M, l0, l1, l2, C, L, saved = _core2_forward(_TorchOps, arr, w2, variables)
        ctx.arr, ctx.saved, ctx.n_vars = arr, saved, len(variables)
        ctx.mark_non_differentiable(C, L)
        if lo is None:
            lo = torch.zeros(0, M.shape[1], dtype=M.dtype, device=M.device)
        return obj, lo, M, l0, l1, l2, C, L

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_obj, g_lo, g_M, g_l0, g_l1, g_l2, _gC, _gL):
        if g_lo is not None and ctx.arr.I is None:
            g_lo = None
        grads = _core2_backward(
            _TorchOps, ctx.arr, ctx.saved, g_obj, g_lo, g_M, g_l0, g_l1, g_l2, ctx.n_vars
        )
        return (None, None, *grads)


def _gauss_log_overlaps(
    prefs: Sequence[GaussianPreference],
    pairs: Sequence[tuple[int, int]],
    collision_width: float | None,
) -> Tensor:
    """``log N(m_i - m_j; 0, S_i + S_j + w^2 I)`` for every pair ``(P, T)``, stacked: in 2-D
    on the entries of ``S`` (``det S = s00 s11 - s01^2``), beyond by a batched Cholesky."""
    I = [i for i, _ in pairs]
    J = [j for _, j in pairs]
    M = torch.stack([p.mean() for p in prefs])
    C = torch.stack([p.covariance() for p in prefs])
    S = C[I] + C[J]
    diff = M[I] - M[J]
    d = M.shape[-1]
    w2 = 0.0 if collision_width is None else collision_width**2
    if d == 2:
        s0, s2 = S[..., 0, 0] + w2, S[..., 1, 1] + w2
        s1 = 0.5 * (S[..., 0, 1] + S[..., 1, 0])
        dx, dy = diff.unbind(-1)
        det = s0 * s2 - s1 * s1
        quad = (s2 * dx * dx - 2.0 * s1 * dx * dy + s0 * dy * dy) / det
        return -0.5 * (2.0 * _LOG_2PI + torch.log(det) + quad)
    if w2:
        S = S + w2 * torch.eye(d, dtype=S.dtype, device=S.device)
    Ls = torch.linalg.cholesky(S)
    z = torch.linalg.solve_triangular(Ls, diff.unsqueeze(-1), upper=False)
    logdet = 2.0 * torch.log(torch.diagonal(Ls, dim1=-2, dim2=-1)).sum(-1)
    return -0.5 * (d * _LOG_2PI + logdet + (z * z).sum((-2, -1)))


def _kl_constants(refs: Sequence[GaussianPreference], d: int) -> dict:
    """What the stacked KL needs of the references ``N(m_q, L_q L_q^T)``: their means
    ``(F, T, d)``, ``log |S_q|`` summed, and ``L_q^{-1}`` (for ``d = 2`` its entries
    ``[[a, 0], [b, c]] = [[1/q0, 0], [-q1/(q0 q2), 1/q2]]``, each ``(F, T)``)."""
    Lq = torch.stack([r.cholesky.detach() for r in refs])  # (F, T, d, d)
    out = {
        "mq": torch.stack([r.mean().detach() for r in refs]),
        "logdet_q": float(2.0 * torch.log(torch.diagonal(Lq, dim1=-2, dim2=-1)).sum()),
        "F": len(refs),
    }
    if d == 2:
        q0, q1, q2 = Lq[..., 0, 0], Lq[..., 1, 0], Lq[..., 1, 1]
        out["abc"] = (1.0 / q0, -q1 / (q0 * q2), 1.0 / q2)
    else:
        eye = torch.eye(d, dtype=Lq.dtype, device=Lq.device).expand_as(Lq)
        out["Lq_inv"] = torch.linalg.solve_triangular(Lq, eye, upper=False)
    return out


@dataclass
class CouplingProblem:
    """Distribution space coupling of ``A`` agents over ``T`` steps in ``d`` dimensions.

    Parameters
    ----------
    priors : sequence of Preference
        The open-space preferences ``Pbar_i``, one per agent (agent 0 is the robot).
        Gaussian, mixture or particles; all share ``T``, ``d`` and dtype.
    init : sequence of Preference, optional
        Initial preferences (the representation that is optimised). By default a Gaussian
        prior starts from itself; a mixture prior needs an ``init`` (e.g. particles from
        :meth:`ParticlePreference.from_preference`, or its moment-matched Gaussian);
        particle priors start from themselves.
    collision_probability : float or Tensor (A, A), optional
        Bound on ``V_d(rho_ij) <P_i^t, P_j^t>`` per pair (``pi rho^2 <.,.>`` in 2-D).
    radius : float or sequence (A,)
        Agent radii; the collision radius of a pair is ``rho_ij = r_i + r_j``.
    max_overlap : float, Tensor (T,) or Tensor (A, A), optional
        A raw per-step overlap bound in density units (instead of ``collision_probability``).
    walls : Walls or Tensor (R, 2, d), optional
    max_wall_mass : float
        Bound ``p_wall`` on each ``P_i^t(W)``.
    divergence : {"kl", "ergodic", "wasserstein"}
    aggregate : bool
        Use the paper's single aggregated constraint instead of per-step ones.
    budget : float, optional
        Right-hand side of the aggregated constraint, in units of the per-step bounds
        (default ``T``).
    smoothness : float
        Weight of ``sum_t |mu_{t+1} - 2 mu_t + mu_{t-1}|^2`` on every free agent's mean
        (Gaussian means, particle weighted means); 0 by default.
    optimize : sequence of str, optional
        What is optimised per agent (see the module docstring); default ``"mean+cov"`` for
        Gaussians and ``"weights"`` for particles.
    free : sequence of bool, optional
        Shortcut: ``False`` marks an agent ``"fixed"`` (prediction then planning fixes the
        human).
    collision_width : float, optional
        Width of a Gaussian collision kernel (``None``: the Dirac delta).
    trajectory_wall_std : float, optional
        For agents optimised in ``"mean"`` mode (trajectory space), evaluate the wall
        constraint on the trajectory itself, as the mass of ``N(mu^t, s^2 I)`` with this
        ``s``, instead of on the fixed-spread preference (a trajectory planner checks its
        path against the walls, not the spread it does not control).
    pairs : sequence of (i, j), optional
        The agent pairs that carry a collision constraint (default: every pair). Agents in
        independent scenes solved as one problem have no pair across scenes.
    motion : Motion, optional
        Temporal coupling (:mod:`ergodic_dso.problem.motion`): every free agent's intent moves at
        most ``motion.max_step`` per step from ``motion.start``, and the pair and wall
        constraints also hold at ``motion.substeps`` interpolated instants per step.
    """

    priors: Sequence[Preference]
    init: Sequence[Preference] | None = None
    collision_probability: float | Tensor | None = None
    radius: float | Sequence[float] = 0.3
    max_overlap: float | Tensor | None = None
    walls: Walls | Tensor | None = None
    max_wall_mass: float = 0.01
    divergence: str = "kl"
    aggregate: bool = False
    budget: float | None = None
    smoothness: float = 0.0
    optimize: Sequence[str] | None = None
    free: Sequence[bool] | None = None
    collision_width: float | None = None
    trajectory_wall_std: float | None = None
    pairs: Sequence[tuple[int, int]] | None = None
    motion: Motion | None = None
    _cache: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        self.priors = list(self.priors)
        if not self.priors:
            raise ValueError("priors must hold at least one preference")
        for i, p in enumerate(self.priors):
            if not isinstance(p, Preference):
                raise ValueError(f"priors[{i}] must be a Preference, got {type(p).__name__}")
        p0 = self.priors[0]
        for i, p in enumerate(self.priors):
            if (p.T, p.d, p.dtype) != (p0.T, p0.d, p0.dtype):
                raise ValueError(
                    f"priors[{i}] has (T, d, dtype) = {(p.T, p.d, p.dtype)}, expected "
                    f"{(p0.T, p0.d, p0.dtype)} like priors[0]"
                )
        if self.divergence not in DIVERGENCES:
            raise ValueError(
                f"divergence must be one of {sorted(DIVERGENCES)}, got {self.divergence!r}"
            )
        A = self.A
        if self.init is None:
            init = []
            for i, p in enumerate(self.priors):
                if isinstance(p, GaussianMixturePreference):
                    raise ValueError(
                        f"priors[{i}] is a mixture: give init (particles or a Gaussian) for it"
                    )
                init.append(p)
            self.init = init
        self.init = list(self.init)
        if len(self.init) != A:
            raise ValueError(f"init must hold {A} preferences, got {len(self.init)}")
        for i, q in enumerate(self.init):
            if (q.T, q.d, q.dtype) != (p0.T, p0.d, p0.dtype):
                raise ValueError(f"init[{i}] must match the priors' (T, d, dtype)")
            if isinstance(q, GaussianMixturePreference):
                raise ValueError(f"init[{i}] must be Gaussian or particles, not a mixture")
        # What is optimised.
        modes = []
        for i, q in enumerate(self.init):
            default = "mean+cov" if isinstance(q, GaussianPreference) else "weights"
            m = default if self.optimize is None else self.optimize[i]
            if self.free is not None and not self.free[i]:
                m = "fixed"
            allowed = GAUSSIAN_MODES if isinstance(q, GaussianPreference) else PARTICLE_MODES
            if m not in allowed:
                raise ValueError(f"optimize[{i}] must be one of {allowed} for {type(q).__name__}")
            modes.append(m)
        if self.optimize is not None and len(self.optimize) != A:
            raise ValueError(f"optimize must hold {A} entries, got {len(self.optimize)}")
        if self.free is not None and len(self.free) != A:
            raise ValueError(f"free must hold {A} entries, got {len(self.free)}")
        self.modes = modes
        # Radii and pair bounds.
        r = torch.as_tensor(self.radius, dtype=torch.float64)
        if r.dim() == 0:
            r = r.expand(A)
        if r.shape != (A,) or bool((r <= 0).any()):
            raise ValueError(f"radius must be positive, one value or one per agent ({A}), got {r}")
        self.radii = r
        if self.pairs is None:
            self.pairs = [(i, j) for i in range(A) for j in range(i + 1, A)]
        else:
            pairs = []
            for pair in self.pairs:
                i, j = (int(k) for k in pair)
                if not (0 <= i < A and 0 <= j < A and i != j):
                    raise ValueError(f"pairs must hold distinct agent indices in [0, {A}), "
                                     f"got {pair}")
                pairs.append((min(i, j), max(i, j)))
            self.pairs = sorted(set(pairs))
        free = set(self.free_agents)
        if free:
            # A pair of two fixed agents is a constant, not a constraint of this problem.
            self.pairs = [(i, j) for i, j in self.pairs if i in free or j in free]
        self._log_bounds = self._pair_log_bounds()
        if self.walls is not None and not isinstance(self.walls, Walls):
            self.walls = Walls(self.walls)
        if self.walls is not None:
            if self.walls.d != self.d:
                raise ValueError(f"walls must be in d = {self.d}, got {self.walls.d}")
            if not 0 < self.max_wall_mass < 1:
                raise ValueError(f"max_wall_mass must lie in (0, 1), got {self.max_wall_mass}")
            self.walls = self.walls.to(dtype=self.dtype, device=self.device)
        if self.smoothness < 0:
            raise ValueError(f"smoothness must be non-negative, got {self.smoothness}")
        if self.budget is not None and not self.budget > 0:
            raise ValueError(f"budget must be positive, got {self.budget}")
        if self.motion is not None:
            if not isinstance(self.motion, Motion):
                raise TypeError(f"motion must be a Motion, got {type(self.motion).__name__}")
            self.motion = self.motion.checked(A, self.d, self.dtype, self.device)
        # Particle references: weights-only particles measure KL to their own prior samples.
        self.references = [self._reference(i) for i in range(A)]
        # The stacked all-Gaussian evaluation, built at first use (see _gaussian_stack).
        self._gstack: _GaussianStack | None = None
        self._gstack_ready = False
        self._kl_consts: dict | None = None
        self._lb_cache: tuple | None = None

    # -- sizes -------------------------------------------------------------------------
    @property
    def A(self) -> int:
        return len(self.priors)

    @property
    def T(self) -> int:
        return self.priors[0].T

    @property
    def d(self) -> int:
        return self.priors[0].d

    @property
    def dtype(self) -> torch.dtype:
        return self.priors[0].dtype

    @property
    def device(self) -> torch.device:
        return self.priors[0].device

    @property
    def free_agents(self) -> list[int]:
        return [i for i, m in enumerate(self.modes) if m != "fixed"]

    # -- set-up ------------------------------------------------------------------------
    def _pair_log_bounds(self) -> dict[tuple[int, int], Tensor]:
        T, A = self.T, self.A
        if self.collision_probability is not None and self.max_overlap is not None:
            raise ValueError("give collision_probability or max_overlap, not both")
        out: dict[tuple[int, int], Tensor] = {}
        if not self.pairs:
            return out
        if self.collision_probability is None and self.max_overlap is None:
            raise ValueError(
                "a problem with two or more agents needs collision_probability or max_overlap"
            )
        for i, j in self.pairs:
            if self.collision_probability is not None:
                p = torch.as_tensor(self.collision_probability, dtype=torch.float64)
                pij = p[i, j] if p.dim() == 2 else p
                if pij.dim() != 0 or not 0 < float(pij) < 1:
                    raise ValueError(
                        "collision_probability must lie in (0, 1) (one value or an (A, A) "
                        f"matrix); got {pij.tolist()} for pair ({i}, {j})"
                    )
                rho = float(self.radii[i] + self.radii[j])
                b = torch.full((T,), float(pij) / ball_volume(rho, self.d), dtype=torch.float64)
            else:
                m = torch.as_tensor(self.max_overlap, dtype=torch.float64)
                if m.dim() == 2 and m.shape == (A, A):
                    m = m[i, j]
                b = m.expand(T) if m.dim() == 0 else m
                if b.shape != (T,) or bool((b <= 0).any()) or not bool(torch.isfinite(b).all()):
                    raise ValueError(
                        "max_overlap must be positive and finite: one value, (T,) or (A, A)"
                    )
            out[(i, j)] = torch.log(b).to(dtype=self.dtype, device=self.device)
        return out

    def _reference(self, i: int) -> Preference:
        prior, q = self.priors[i], self.init[i]
        if isinstance(q, ParticlePreference) and not isinstance(prior, ParticlePreference):
            # Weighted prior samples: KL to the uniformly weighted samples is the
            # importance-weight estimate of KL to the prior.
            return ParticlePreference(q.particles, None, q.bandwidth, validate=False)
        return prior

    def bound(self, i: int, j: int) -> Tensor:
        """The overlap bound ``b_ij`` per step in density units, ``(T,)``."""
        return self._log_bounds[(min(i, j), max(i, j))].exp()

    # -- variables ---------------------------------------------------------------------
    def variables(self, prefs: Sequence[Preference] | None = None) -> list[Tensor]:
        """Unconstrained variables (fresh leaf tensors) for the free agents.

        Gaussian ``"mean+cov"``: mean ``(T, d)`` and the log-diagonal Cholesky factor
        ``(T, d, d)``; ``"mean"``: the mean; particles ``"weights"``: log-weights ``(T, N)``;
        ``"trajectory-weights"``: log-weights ``(N,)``; ``"weights+positions"``: log-weights
        and positions ``(T, N, d)``.
        """
        prefs = list(self.init if prefs is None else prefs)
        out: list[Tensor] = []
        for i in self.free_agents:
            q, m = prefs[i], self.modes[i]
            if isinstance(q, GaussianPreference):
                out.append(q.mean().detach().clone())
                if m == "mean+cov":
                    out.append(_tril_raw_from_chol(q.cholesky.detach()).clone())
            elif isinstance(q, ParticlePreference):
                if m == "trajectory-weights":
                    lw = q.log_weights.detach()
                    if q.T > 1 and not bool((lw == lw[:1]).all()):
                        raise ValueError(
                            f"init[{i}] must have the same weights at every step for "
                            "optimize='trajectory-weights'"
                        )
                    out.append(lw[0].clone())
                    continue
                out.append(q.log_weights.detach().clone())
                if m == "weights+positions":
                    out.append(q.particles.detach().clone())
            else:
                raise ValueError(f"preference {i} must be Gaussian or particles to be optimised")
        return [v.requires_grad_(True) for v in out]

    def preferences(self, variables: Sequence[Tensor]) -> list[Preference]:
        """The agents' preferences for these variables (fixed agents from ``init``)."""
        it = iter(variables)
        prefs: list[Preference] = []
        for i, q in enumerate(self.init):
            m = self.modes[i]
            if m == "fixed":
                prefs.append(q)
            elif isinstance(q, GaussianPreference):
                mean = next(it)
                if m == "mean+cov":
                    prefs.append(GaussianPreference.from_cholesky(mean, _chol_from_raw(next(it))))
                else:
                    # Trajectory space: the spread stays the prior's (not the warm start's).
                    fixed = self.priors[i] if isinstance(self.priors[i], GaussianPreference) else q
                    prefs.append(
                        GaussianPreference(
                            mean, fixed.covariance(), validate=False, _chol=fixed.cholesky
                        )
                    )
            else:
                assert isinstance(q, ParticlePreference)
                lw = next(it)
                lw = lw - torch.logsumexp(lw, -1, keepdim=True)
                if m == "trajectory-weights":
                    lw = lw.expand(q.T, -1)
                x = next(it) if m == "weights+positions" else q.particles
                prefs.append(ParticlePreference(x, lw, q.bandwidth, validate=False))
        return prefs

    # -- evaluation --------------------------------------------------------------------
    def divergence_terms(self, prefs: Sequence[Preference]) -> Tensor:
        """``D(P_i^t || Pbar_i^t)`` for the free agents, ``(A_free, T)``."""
        rows = []
        for i in self.free_agents:
            p, ref = prefs[i], self.references[i]
            if (
                self.divergence == "kl"
                and self.modes[i] == "mean"
                and isinstance(ref, GaussianPreference)
            ):
                rows.append(kl_gaussian(p, ref))  # type: ignore[arg-type]
            else:
                rows.append(DIVERGENCES[self.divergence](p, ref))
        if not rows:
            return torch.zeros(0, self.T, dtype=self.dtype, device=self.device)
        return torch.stack(rows)

    def _log_pair_overlap(self, prefs: Sequence[Preference], i: int, j: int) -> Tensor:
        a, b = prefs[i], prefs[j]
        fixed_pos = (
            isinstance(a, ParticlePreference)
            and isinstance(b, ParticlePreference)
            and self.modes[i] in FIXED_POSITION_MODES
            and self.modes[j] in FIXED_POSITION_MODES
        )
        if not fixed_pos:
            return log_overlap(a, b, self.collision_width)
        # Positions do not move: the kernel matrix is computed once and reused, scaled by
        # its per-step maximum c_t so that log <P_i, P_j> = c_t + log(w^T exp(logK - c_t) v)
        # is a matrix-vector product instead of a logsumexp over N^2 terms.
        key = ("K", i, j)
        if key not in self._cache:
            from ergodic_dso.distributions.preferences import log_cross_kernel

            extra = 0.0 if self.collision_width is None else self.collision_width**2
            with torch.no_grad():  # (positions do not move: no gradient through them)
                lk = log_cross_kernel(a.components(), b.components(), extra)
                c = lk.flatten(1).amax(-1)
                # in place: fresh buffers of this size cost as much in page faults as exp
                self._cache[key] = (lk.sub_(c[:, None, None]).exp_(), c)
        K, c = self._cache[key]
        kv = (K @ b.log_weights.exp().unsqueeze(-1)).squeeze(-1)
        inner = (a.log_weights.exp() * kv).sum(-1)
        return c + torch.log(inner.clamp_min(torch.finfo(inner.dtype).tiny))

    def pair_log_overlaps(self, prefs: Sequence[Preference]) -> Tensor:
        """``log <P_i^t, P_j^t>`` for every pair, ``(n_pairs, T)``.

        Gaussian preferences are evaluated stacked, in closed form (:func:`_gauss_log_overlaps`);
        others pair by pair.
        """
        if self.pairs and all(type(p) is GaussianPreference for p in prefs):
            return _gauss_log_overlaps(prefs, self.pairs, self.collision_width)
        return self._pair_log_overlaps_loop(prefs)

    def _pair_log_overlaps_loop(self, prefs: Sequence[Preference]) -> Tensor:
        if not self.pairs:
            return torch.zeros(0, self.T, dtype=self.dtype, device=self.device)
        return torch.stack([self._log_pair_overlap(prefs, i, j) for i, j in self.pairs])

    def wall_masses(self, prefs: Sequence[Preference]) -> Tensor:
        """``P_i^t(W)`` for every agent, ``(A, T)`` (zeros without walls).

        A fixed agent's row is zero: it is not planned, so its wall mass is not a constraint
        of this problem (a predicted person whose prior grazes a wall must not make the
        robot's problem infeasible). Gaussian preferences are evaluated stacked
        (:meth:`_gauss_wall_masses`), others agent by agent.
        """
        if self.walls is not None and all(type(p) is GaussianPreference for p in prefs):
            return self._gauss_wall_masses(prefs)
        return self._wall_masses_loop(prefs)

    def _gauss_wall_masses(self, prefs: Sequence[GaussianPreference]) -> Tensor:
        """Stacked wall masses of Gaussian preferences ``(A, T)``: trajectory points
        (``"mean"`` agents with ``trajectory_wall_std``) as exact products of CDFs, every
        other free agent by Genz's cubature on its own covariance (exact for diagonal ones),
        zero rows for fixed agents."""
        A, T, d = self.A, self.T, self.d
        cells = self.walls.cells
        W = torch.zeros(A, T, dtype=self.dtype, device=self.device)
        iso = [
            i
            for i, m in enumerate(self.modes)
            if m == "mean" and self.trajectory_wall_std is not None
        ]
        full = [i for i, m in enumerate(self.modes) if m != "fixed" and i not in iso]
        rows, values = [], []
        if iso:
            M = torch.stack([prefs[i].mean() for i in iso])
            s = torch.full_like(M, self.trajectory_wall_std**2).sqrt()
            rows += iso
            values.append(_box_mass_diag(M, s, cells))
        if full:
            M = torch.stack([prefs[i].mean() for i in full])
            C = torch.stack([prefs[i].covariance() for i in full])
            if d == 1:
                values.append(_box_mass_diag(M, C[..., 0].sqrt(), cells))
            elif d == 2:
                c01 = 0.5 * (C[..., 0, 1] + C[..., 1, 0])
                l0, l1, l2 = _chol2(C[..., 0, 0], c01, C[..., 1, 1])
                values.append(
                    _box_mass_chol2(
                        M[..., 0].reshape(-1),
                        M[..., 1].reshape(-1),
                        l0.reshape(-1),
                        l1.reshape(-1),
                        l2.reshape(-1),
                        cells,
                    ).view(len(full), T)
                )
            else:
                L = torch.linalg.cholesky(C)
                values.append(
                    _box_mass_full(M.reshape(-1, d), L.reshape(-1, d, d), cells).view(len(full), T)
                )
            rows += full
        if not rows:
            return W
        idx = torch.tensor(rows, dtype=torch.long, device=self.device)
        return W.index_copy(0, idx, torch.cat(values))

    def _wall_masses_loop(self, prefs: Sequence[Preference]) -> Tensor:
        if self.walls is None:
            return torch.zeros(self.A, self.T, dtype=self.dtype, device=self.device)
        rows = []
        for i, p in enumerate(prefs):
            mode = self.modes[i]
            if mode == "fixed":
                rows.append(torch.zeros(self.T, dtype=self.dtype, device=self.device))
                continue
            if isinstance(p, ParticlePreference) and mode in FIXED_POSITION_MODES:
                # Fixed particles: the mass of each particle's kernel is computed once.
                key = ("wall", i)
                if key not in self._cache:
                    self._cache[key] = _per_particle_wall_mass(p, self.walls).detach()
                rows.append((p.weights * self._cache[key]).sum(-1))
            elif (
                self.trajectory_wall_std is not None
                and isinstance(p, GaussianPreference)
                and mode in ("mean", "fixed")
            ):
                eye = torch.eye(self.d, dtype=self.dtype, device=self.device)
                cov = (self.trajectory_wall_std**2 * eye).expand(self.T, self.d, self.d)
                point = GaussianPreference(p.mean(), cov, validate=False)
                rows.append(wall_mass(point, self.walls))
            else:
                rows.append(wall_mass(p, self.walls))
        return torch.stack(rows)

    def evaluate(self, variables: Sequence[Tensor]) -> ProblemState:
        """Objective and constraint functions ``g (C,)`` at ``variables``.

        All-Gaussian problems are evaluated stacked (:meth:`_evaluate_gaussian`: every
        agent at once as ``(A, T, ...)`` tensors, every pair as ``(P, T, ...)``, closed forms
        for ``d = 2``); other problems agent by agent (:meth:`evaluate_loop`). Both give the
        same numbers up to round-off.
        """
        st = self._gaussian_stack()
        if st is None or len(variables) != st.n_vars:
            return self.evaluate_loop(variables)
        return self._with_motion(self._evaluate_gaussian(variables, st), variables)

    def evaluate_loop(self, variables: Sequence[Tensor]) -> ProblemState:
        """:meth:`evaluate` agent by agent and pair by pair, for every representation (the
        reference the stacked Gaussian evaluation is tested against)."""
        prefs = self.preferences(variables)
        obj = self.divergence_terms(prefs).sum()
        if self.smoothness > 0:
            for i in self.free_agents:
                mu = prefs[i].mean()
                if mu.shape[0] >= 3:
                    acc = mu[2:] - 2 * mu[1:-1] + mu[:-2]
                    obj = obj + self.smoothness * (acc * acc).sum()
        lo = self._pair_log_overlaps_loop(prefs) if self.pairs else None
        W = self._wall_masses_loop(prefs) if self.walls is not None else None
        g = self._assemble_constraints(lo, W)
        if self.motion is not None:
            g = torch.cat([g, self.motion_values(prefs)])
        return ProblemState(obj, g, prefs)

    # -- plans that are motions --------------------------------------------------------
    def motion_rows(self) -> list[tuple[str, int]]:
        """The motion constraints' families and their numbers of rows of ``T``, in order:
        ``("speed", F)`` (free agents with a finite step bound), ``("substep_overlap",
        k P)``, ``("substep_wall", k A)`` (with walls); empty without ``motion``."""
        if self.motion is None:
            return []
        k = self.motion.substeps
        rows = [("speed", len(self._speed_agents()))]
        if k and self.pairs:
            rows.append(("substep_overlap", k * len(self.pairs)))
        if k and self.walls is not None:
            rows.append(("substep_wall", k * self.A))
        return [r for r in rows if r[1]]

    def _speed_agents(self) -> list[int]:
        steps = self.motion.max_step
        return [i for i in self.free_agents if bool(torch.isfinite(steps[i]))]

    def motion_values(self, prefs: Sequence[Preference]) -> Tensor:
        """The motion constraints ``g (R T,)`` at ``prefs`` in the order of
        :meth:`motion_rows`: ``|mu_i^t - mu_i^{t-1}|^2 / l_i^2 - 1`` for the speed, then
        ``log <P_i^s, P_j^s> - log b_ij^t`` and ``P_i^s(W) / p_wall - 1`` at the sub-steps
        ``s`` of the interval ending at step ``t``
        (:func:`~ergodic_dso.problem.motion.interpolate`).
        """
        mo = self.motion
        out = []
        agents = self._speed_agents()
        if agents:
            M = torch.stack([prefs[i].mean() for i in agents])
            out.append(speed_rows(M, mo.start[agents], mo.max_step[agents]).flatten())
        k = mo.substeps
        if k and (self.pairs or self.walls is not None):
            sub = [interpolate(p, mo.start[i], k) for i, p in enumerate(prefs)]
            if self.pairs:
                if all(type(p) is GaussianPreference for p in sub):
                    lo = _gauss_log_overlaps(sub, self.pairs, self.collision_width)
                else:
                    lo = torch.stack(
                        [log_overlap(sub[i], sub[j], self.collision_width) for i, j in self.pairs]
                    )
                lo = lo.view(len(self.pairs), k, self.T) - self._pair_lb()[:, None, :]
                out.append(self._skip_first_interval(lo).flatten())
            if self.walls is not None:
                W = (self._substep_walls(sub) / self.max_wall_mass - 1.0).view(self.A, k, self.T)
                out.append(self._skip_first_interval(W).flatten())
        if not out:
            return torch.zeros(0, dtype=self.dtype, device=self.device)
        return torch.cat(out)

    def _skip_first_interval(self, g: Tensor) -> Tensor:
        """``g (R, k, T)`` with the interval from the current positions to step 0 set to -1
        (met): the plan cannot move the current positions, and an agent that stands within
        a wall's inflation or touches another would otherwise make every plan infeasible.
        Step 0 itself is checked, and the interval is at most ``v dt`` long."""
        keep = torch.ones(g.shape[-1], dtype=torch.bool, device=g.device)
        keep[0] = False
        return torch.where(keep, g, torch.full_like(g, -1.0))

    def _substep_walls(self, sub: Sequence[Preference]) -> Tensor:
        """Wall masses at the sub-steps ``(A, k T)`` (fixed agents 0; trajectory points of
        ``"mean"`` agents with ``trajectory_wall_std`` as in :meth:`wall_masses`)."""
        rows = []
        for i, p in enumerate(sub):
            mode = self.modes[i]
            if mode == "fixed":
                rows.append(torch.zeros(p.T, dtype=self.dtype, device=self.device))
            elif (
                self.trajectory_wall_std is not None
                and isinstance(p, GaussianPreference)
                and mode == "mean"
            ):
                s = torch.full_like(p.mean(), self.trajectory_wall_std)
                rows.append(_box_mass_diag(p.mean().unsqueeze(0), s.unsqueeze(0),
                                           self.walls.cells)[0])
            else:
                rows.append(wall_mass(p, self.walls))
        return torch.stack(rows)

    def _with_motion(self, state: ProblemState, variables: Sequence[Tensor]) -> ProblemState:
        if self.motion is None:
            return state
        g = torch.cat([state.constraints, self.motion_values(self.preferences(variables))])
        return ProblemState(state.objective, g, state.preferences)

    def log_rows(self) -> Tensor:
        """Which constraint values are log-ratios (pair overlaps), ``(C,)`` bool; their
        relative violation is ``exp(g) - 1``, the others' ``g``."""
        T = self.T
        if self.aggregate:
            flags = [torch.zeros(1 if (self.pairs or self.walls is not None) else 0,
                                 dtype=torch.bool)]
        else:
            flags = [torch.ones(len(self.pairs) * T, dtype=torch.bool)]
            if self.walls is not None:
                flags.append(torch.zeros(self.A * T, dtype=torch.bool))
        for name, n in self.motion_rows():
            flags.append(torch.full((n * T,), name == "substep_overlap", dtype=torch.bool))
        return torch.cat(flags).to(self.device)

    def relative_violation(self, g: Tensor) -> Tensor:
        """Relative violations ``max(value / bound - 1, 0)`` from constraint values ``g (C,)``
        (``exp(g) - 1`` for log-ratios)."""
        if g.numel() == 0:
            return g
        key = ("log_rows", g.numel())
        mask = self._cache.get(key)
        if mask is None:
            mask = self._cache[key] = self.log_rows()
        if mask.numel() != g.numel():
            raise ValueError(f"g must hold {mask.numel()} constraint values, got {g.numel()}")
        return torch.where(mask, torch.expm1(g), g).clamp_min(0.0)

    def variable_shapes(self) -> list[torch.Size]:
        """Shapes of the tensors :meth:`variables` returns, in order (without building them)."""
        cached = self._cache.get("shapes")
        if cached is not None and cached[0] == self.modes and cached[1] is self.init:
            return cached[2]
        out: list[torch.Size] = []
        T, d = self.T, self.d
        for i in self.free_agents:
            q, m = self.init[i], self.modes[i]
            if isinstance(q, GaussianPreference):
                out.append(torch.Size((T, d)))
                if m == "mean+cov":
                    out.append(torch.Size((T, d, d)))
            elif m == "trajectory-weights":
                out.append(torch.Size((q.N,)))
            else:
                out.append(torch.Size((T, q.N)))
                if m == "weights+positions":
                    out.append(torch.Size((T, q.N, d)))
        self._cache["shapes"] = (list(self.modes), self.init, out)
        return out

    def evaluate_vjp(self, x: Tensor) -> tuple[ProblemState, VJP]:
        """Evaluate at flat variables and return a vector-Jacobian product.

        Parameters
        ----------
        x : Tensor (n,)
            The variables of :meth:`variables`, flattened and concatenated.

        Returns
        -------
        state : ProblemState
            As :meth:`evaluate` (its tensors may carry an autograd graph; use their values).
        vjp : callable ``(w_obj, w_c (C,)) -> Tensor (n,)``
            ``d (w_obj f(x) + w_c^T g(x)) / dx``, once per evaluation.

        2-D all-Gaussian problems with the KL divergence use the written-out derivatives of
        the stacked evaluation (no autograd graph); every other problem autograd.
        """
        st = self._gaussian_stack()
        if st is not None and self.d == 2 and st.kl is not None:
            return self._gauss2_vjp(x, st)
        shapes = self.variable_shapes()
        sizes = [math.prod(sh) for sh in shapes]
        with torch.enable_grad():
            leaf = x.detach().requires_grad_(True)
            variables = [v.view(sh) for v, sh in zip(leaf.split(sizes), shapes, strict=True)]
            state = self.evaluate(variables)

        def vjp(w_obj: float, w_c: Tensor) -> Tensor:
            outs, weights = [], []
            if state.objective.requires_grad:
                outs.append(state.objective)
                weights.append(torch.as_tensor(w_obj, dtype=x.dtype, device=x.device))
            if state.constraints.numel() and state.constraints.requires_grad:
                outs.append(state.constraints)
                weights.append(w_c.to(state.constraints))
            if not outs:
                return torch.zeros_like(x)
            (grad,) = torch.autograd.grad(outs, leaf, weights, allow_unused=True, retain_graph=True)
            return torch.zeros_like(x) if grad is None else grad

        return state, vjp

    def _gauss2_vjp(self, x: Tensor, st: _GaussianStack) -> tuple[ProblemState, VJP]:
        """:meth:`evaluate_vjp` of a 2-D Gaussian problem with the KL: the kernels of
        :class:`_Gauss2Core` and :class:`~ergodic_dso.measures.safety._Genz2` and the exact CDF
        products of the walls, called directly and chained by hand; on the CPU in NumPy
        (:class:`~ergodic_dso.measures.safety._NumpyOps`, a third of torch's per-call overhead), on
        other devices in torch."""
        A, T = self.A, self.T
        shapes = self.variable_shapes()
        sizes = [math.prod(sh) for sh in shapes]
        x = x.detach()
        numpy = FAST_NUMPY and x.device.type == "cpu"
        ops = _NumpyOps if numpy else _TorchOps
        cells = None if self.walls is None else self.walls.cells
        arr = _core_arrays(st, cells, numpy)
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
        w2 = None if self.collision_width is None else self.collision_width**2

        def to_torch(a):
            return torch.from_numpy(np.ascontiguousarray(a)) if numpy else a

        # A trial step of a line search may overflow a spread (exp of a raw factor): the
        # value is then infinite and the step is backed off, without NumPy's warnings.
        quiet = np.errstate(over="ignore", invalid="ignore", divide="ignore")
        with torch.no_grad(), quiet:
            obj, lo, M, l0, l1, l2, Cf, Lf, saved = _core2_forward(
                ops, arr, w2, variables, factors=False
            )
            W = wall = None
            if cells is not None:
                W, wall = self._walls2_vjp(ops, arr, st, M, l0, l1, l2)
            acc = None
            if self.smoothness > 0 and T >= 3 and self.free_agents:
                mu = M if arr.free is None else M[arr.free]
                acc = mu[:, 2:] - 2 * mu[:, 1:-1] + mu[:, :-2]
                obj = obj + self.smoothness * (acc * acc).sum()
            lo_t = to_torch(lo) if self.pairs else None
            g = self._assemble_constraints(lo_t, None if W is None else to_torch(W))
            mot = None
            if self.motion is not None:
                mot_values, mot = self._motion2_vjp(ops, numpy, arr, st, M, l0, l1, l2, w2)
                g = torch.cat([g, to_torch(mot_values)])
            C0 = g.numel() if mot is None else g.numel() - mot_values.shape[0]

        def make_prefs() -> list[Preference]:
            prefs: list[Preference] = []
            Cf_t = Lf_t = None
            if "mean+cov" in self.modes:
                shape = (A, T, 2, 2)
                c00, c01, c11 = Cf
                Cf_t = to_torch(ops.stack([c00, c01, c01, c11], -1).reshape(shape))
                Lf_t = to_torch(ops.stack([l0, 0.0 * l1, l1, l2], -1).reshape(shape))
            for i, m in enumerate(self.modes):
                if m == "fixed":
                    prefs.append(st.fixed_prefs[i])
                elif m == "mean":
                    fp = st.fixed_prefs[i]
                    mean = tvars[st.mean_slot[i]]
                    prefs.append(
                        GaussianPreference(mean, fp.covariance(), validate=False, _chol=fp.cholesky)
                    )
                else:
                    mean = tvars[st.mean_slot[i]]
                    prefs.append(GaussianPreference(mean, Cf_t[i], validate=False, _chol=Lf_t[i]))
            return prefs

        obj_t = torch.as_tensor(obj, dtype=x.dtype, device=x.device)
        state = _LazyState(obj_t, g, make_prefs)
        P = len(self.pairs)
        n_vars = len(shapes)

        def vjp(w_obj: float, w_c_all: Tensor) -> Tensor:
            w_c = w_c_all[:C0]
            with torch.no_grad(), np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                g_lo = g_W = None
                if self.aggregate:
                    if w_c.numel():
                        budget = float(T if self.budget is None else self.budget)
                        wc = w_c.reshape(()) / budget
                        if P:
                            g_lo = wc * torch.exp(lo_t - self._pair_lb())
                        if W is not None:
                            g_W = (wc / self.max_wall_mass).expand(A, T).contiguous()
                else:
                    if P:
                        g_lo = w_c[: P * T].view(P, T)
                    if W is not None:
                        g_W = w_c[P * T :].view(A, T) / self.max_wall_mass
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
                    ga = (2.0 * self.smoothness * w_obj) * acc
                    gm = ops.zeros(acc.shape[:1] + (T, 2), acc)
                    gm[:, :-2] += ga
                    gm[:, 1:-1] -= 2.0 * ga
                    gm[:, 2:] += ga
                    if g_M is None:
                        g_M = ops.zeros(M.shape, M)
                    g_M = g_M + gm if arr.free is None else ops.index_add(g_M, arr.free, gm)
                grads = _core2_backward(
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

    def _motion2_consts(self, numpy: bool, st: _GaussianStack) -> dict:
        """Constants of :meth:`_motion2_vjp` (cached per array namespace)."""
        key = ("motion2", numpy)
        c = self._cache.get(key)
        if c is not None:
            return c
        mo, T, k = self.motion, self.T, self.motion.substeps
        agents = self._speed_agents()
        s = torch.arange(1, k + 1, dtype=self.dtype, device=self.device) / (k + 1)
        c = {
            "start": mo.start,
            "idx": torch.tensor(agents, dtype=torch.long, device=self.device) if agents else None,
            "step2": mo.max_step[agents] ** 2 if agents else None,
            "s": s,
            "lb": self._pair_lb() if self.pairs else None,
            "I": st.I,
            "J": st.J,
            "sub_std": None,
            # zero weight on the unchecked first interval (_skip_first_interval)
            "first_mask": (torch.arange(T, device=self.device) > 0).to(self.dtype),
        }
        if self.walls is not None and st.const and k:
            rows = []
            for n, i in enumerate(st.const):
                std = st.const_std[n]  # (T, 2)
                if self.modes[i] == "mean" and self.trajectory_wall_std is not None:
                    rows.append(std.expand(k, T, 2).reshape(k * T, 2))
                else:  # a fixed diagonal spread, interpolated like the factor
                    prev = torch.cat([torch.zeros_like(std[:1]), std[:-1]])
                    a = s[:, None, None]
                    rows.append(((1 - a) * prev + a * std).reshape(k * T, 2))
            c["sub_std"] = torch.stack(rows)
        if numpy:
            c = {n: (v.detach().cpu().numpy() if isinstance(v, Tensor) else v)
                 for n, v in c.items()}
        self._cache[key] = c
        return c

    def _motion2_vjp(self, ops, numpy: bool, arr, st, M, l0, l1, l2, w2):
        """The motion constraints of a 2-D all-Gaussian problem (:meth:`motion_values`,
        written out on the stacked arrays) and their VJP ``w (R T,) -> (g_M, g_l0, g_l1,
        g_l2)``."""
        c = self._motion2_consts(numpy, st)
        A, T, k, P = self.A, self.T, self.motion.substeps, len(self.pairs)
        values, saved = [], {}
        if c["idx"] is not None:
            gs, D = mk.speed_rows2(ops, M[c["idx"]], c["start"][c["idx"]], c["step2"])
            values.append(gs.reshape(-1))
            saved["speed"] = D
        sub = None
        if k and (P or self.walls is not None):
            sub = mk.interpolate2(ops, M, l0, l1, l2, c["start"], c["s"])
            if P:
                lo, sv = mk.pair_log_overlaps2(ops, *sub, c["I"], c["J"], w2)
                lo = lo.reshape((P, k, T)) - c["lb"][:, None, :]
                lo[..., 0] = -1.0  # the first interval is not checked (_skip_first_interval)
                values.append(lo.reshape(-1))
                saved["pairs"] = sv
            if self.walls is not None:
                W, wvjp = self._walls2_vjp(ops, arr, st, *sub, const_std=c["sub_std"])
                W = (W / self.max_wall_mass - 1.0).reshape((A, k, T))
                W[..., 0] = -1.0
                values.append(W.reshape(-1))
                saved["walls"] = wvjp
        out = (np.concatenate(values) if numpy else torch.cat(values)) if values else (
            ops.zeros((0,), M)
        )

        def vjp(w):
            gM = ops.zeros(M.shape, M)
            g0, g1, g2 = (ops.zeros(l0.shape, l0) for _ in range(3))
            off = 0
            if "speed" in saved:
                n = len(c["idx"]) * T
                gm = mk.speed_rows2_vjp(ops, saved["speed"], c["step2"],
                                        w[off : off + n].reshape((-1, T)))
                gM = ops.index_add(gM, c["idx"], gm)
                off += n
            if sub is not None:
                gMs = ops.zeros(sub[0].shape, M)
                gs = [ops.zeros(sub[1].shape, M) for _ in range(3)]
                if "pairs" in saved:
                    n = P * k * T
                    wp = w[off : off + n].reshape((P, k, T)) * c["first_mask"]
                    parts = mk.pair_log_overlaps2_vjp(
                        ops, saved["pairs"], wp.reshape((P, k * T)), *sub[1:], c["I"], c["J"],
                    )
                    gMs = gMs + parts[0]
                    gs = [a + b for a, b in zip(gs, parts[1:], strict=True)]
                    off += n
                if "walls" in saved:
                    n = A * k * T
                    ww = w[off : off + n].reshape((A, k, T)) * c["first_mask"]
                    parts = saved["walls"](ww.reshape((A, k * T)) / self.max_wall_mass)
                    gMs = gMs + parts[0]
                    gs = [a if b is None else a + b for a, b in zip(gs, parts[1:], strict=True)]
                    off += n
                dM, d0, d1, d2 = mk.deinterpolate2(ops, gMs, *gs, c["s"], T)
                gM, g0, g1, g2 = gM + dM, g0 + d0, g1 + d1, g2 + d2
            return gM, g0, g1, g2

        return out, vjp

    def _walls2_vjp(
        self, ops, arr: _CoreArrays, st: _GaussianStack, M, l0, l1, l2, const_std=None
    ):
        """Wall masses ``(A, T)`` of :meth:`_walls2` and their vector-Jacobian product
        ``g_W (A, T) -> (g_M (A, T, 2), g_l0, g_l1, g_l2 (A, T))``, without autograd.
        ``T`` is read off ``M`` (the sub-steps of a motion have ``k T``), ``const_std``
        (default the stack's) is the constant-spread group's per-axis std ``(n, T, 2)``."""
        A, T = self.A, M.shape[1]
        const_std = arr.const_std if const_std is None else const_std
        cells = arr.cells
        rows = []
        genz = diag = None
        if st.moving:
            mv = arr.moving
            Mm = M if mv is None else M[mv]
            e0, e1, e2 = (l0, l1, l2) if mv is None else (l0[mv], l1[mv], l2[mv])
            n = Mm.shape[0]
            m0, m1 = Mm[..., 0].reshape(-1), Mm[..., 1].reshape(-1)
            f0, f1, f2 = e0.reshape(-1), e1.reshape(-1), e2.reshape(-1)
            B, R = m0.shape[0], cells.shape[0]
            std = ops.stack([f0, ops.sqrt(f1 * f1 + f2 * f2)], -1)
            act = _active_cells(ops.stack([m0, m1], -1), std, cells, ops)
            flat = ops.zeros((B,), m0)
            if act.shape[0]:
                b, r = act // R, act % R
                mass, saved = _genz2_forward(
                    ops, m0[b], m1[b], f0[b], f1[b], f2[b], cells[r], arr.u, arr.w
                )
                flat = ops.index_add(flat, b, mass)
                genz = (saved, b, B, n)
            rows.append(flat.reshape((n, T)))
        if st.const:
            value, diag = _box_mass_diag_vjp(M[arr.const], const_std, cells, ops)
            rows.append(value)
        n_fixed = A - len(st.moving) - len(st.const)
        if n_fixed:
            rows.append(ops.zeros((n_fixed, T), M))
        W = rows[0] if len(rows) == 1 else (
            np.concatenate(rows) if ops is _NumpyOps else torch.cat(rows)
        )
        if st.wall_perm is not None:
            perm = st.wall_perm.cpu().numpy() if ops is _NumpyOps else st.wall_perm
            W = W[perm]

        def vjp(g_W):
            g_M = ops.zeros(M.shape, M)
            g0 = g1 = g2 = None
            if genz is not None:
                saved, b, B, n = genz
                mv = arr.moving
                gw = g_W if mv is None else g_W[mv]
                parts = _genz2_backward(ops, saved, gw.reshape(-1)[b])
                flat = [ops.index_add(ops.zeros((B,), l0), b, q) for q in parts]
                gm = ops.stack(flat[:2], -1).reshape((n, T, 2))
                ge = [q.reshape((n, T)) for q in flat[2:]]
                if mv is None:
                    g_M = g_M + gm
                    g0, g1, g2 = ge
                else:
                    g_M = ops.index_add(g_M, mv, gm)
                    g0, g1, g2 = (ops.index_add(ops.zeros(l0.shape, l0), mv, q) for q in ge)
            if diag is not None:
                g_M = ops.index_add(g_M, arr.const, diag(g_W[arr.const]))
            return g_M, g0, g1, g2

        return W, vjp

    # -- stacked Gaussian evaluation ---------------------------------------------------
    @property
    def gaussian_stacked(self) -> bool:
        """Whether :meth:`evaluate` takes the stacked all-Gaussian path (every agent's
        ``init`` Gaussian)."""
        return self._gaussian_stack() is not None

    def _gaussian_stack(self) -> _GaussianStack | None:
        if not self._gstack_ready:
            self._gstack = self._build_gaussian_stack()
            self._gstack_ready = True
        return self._gstack

    def _build_gaussian_stack(self) -> _GaussianStack | None:
        if not all(isinstance(q, GaussianPreference) for q in self.init):
            return None
        A, T, d = self.A, self.T, self.d
        dev, dt = self.device, self.dtype
        mean_slot, raw_slot, mean0, raw0, fixed_prefs = [], [], [], [], []
        k = 0
        for i, (q, m) in enumerate(zip(self.init, self.modes, strict=True)):
            if m == "fixed":
                mean_slot.append(-1)
                raw_slot.append(-1)
                mean0.append(q.mean().detach())
                raw0.append(_tril_raw_from_chol(q.cholesky.detach()))
                fixed_prefs.append(q)
            elif m == "mean":
                # Trajectory space: the spread stays the prior's (as in preferences()).
                fixed = self.priors[i] if isinstance(self.priors[i], GaussianPreference) else q
                mean_slot.append(k)
                raw_slot.append(-1)
                k += 1
                mean0.append(None)
                raw0.append(_tril_raw_from_chol(fixed.cholesky.detach()))
                fixed_prefs.append(fixed)
            else:
                mean_slot.append(k)
                raw_slot.append(k + 1)
                k += 2
                mean0.append(None)
                raw0.append(None)
                fixed_prefs.append(None)
        free = self.free_agents
        kl = None
        if self.divergence == "kl" and all(
            isinstance(self.references[i], GaussianPreference) for i in free
        ):
            if not free:
                kl = {"F": 0}
            else:
                if self._kl_consts is None:
                    self._kl_consts = _kl_constants([self.references[i] for i in free], d)
                kl = self._kl_consts
        st = _GaussianStack(
            n_vars=k,
            mean_slot=mean_slot,
            raw_slot=raw_slot,
            mean0=mean0,
            raw0=raw0,
            fixed_prefs=fixed_prefs,
            free=None if len(free) == A else torch.tensor(free, dtype=torch.long, device=dev),
            kl=kl,
        )
        if self.pairs:
            st.I = torch.tensor([i for i, _ in self.pairs], dtype=torch.long, device=dev)
            st.J = torch.tensor([j for _, j in self.pairs], dtype=torch.long, device=dev)
        if self.walls is not None:
            const_std = []
            for i, m in enumerate(self.modes):
                if m == "fixed":
                    continue
                if m == "mean" and self.trajectory_wall_std is not None:
                    st.const.append(i)
                    s2 = torch.full((T, d), self.trajectory_wall_std**2, dtype=dt, device=dev)
                    const_std.append(s2.sqrt())
                    continue
                if m == "mean":
                    cov = fixed_prefs[i].covariance().detach()
                    diag = torch.diagonal(cov, dim1=-2, dim2=-1)
                    if not bool((cov - torch.diag_embed(diag)).abs().gt(0).any()):
                        st.const.append(i)
                        const_std.append(diag.sqrt())
                        continue
                st.moving.append(i)
            if const_std:
                st.const_std = torch.stack(const_std)
            order = st.moving + st.const + [i for i in range(A) if self.modes[i] == "fixed"]
            if order != list(range(A)):
                st.wall_perm = torch.tensor(
                    [order.index(i) for i in range(A)], dtype=torch.long, device=dev
                )
        return st

    def _pair_lb(self) -> Tensor:
        """The pairs' log bounds ``(P, T)``, stacked once (read at first use: merge_problems
        writes per-step bounds after construction)."""
        tensors = tuple(self._log_bounds[p] for p in self.pairs)
        cached = self._lb_cache
        if cached is None or len(cached[0]) != len(tensors) or any(
            a is not b for a, b in zip(cached[0], tensors, strict=True)
        ):
            cached = (tensors, torch.stack(tensors))
            self._lb_cache = cached
        return cached[1]

    def _evaluate_gaussian(self, variables: Sequence[Tensor], st: _GaussianStack) -> ProblemState:
        """The stacked evaluation of an all-Gaussian problem.

        With ``M (A, T, d)`` and ``L (A, T, d, d)`` every agent's means and Cholesky factors
        (``S = L L^T``):

        * KL per free agent and step (the references ``N(m_q, L_q L_q^T)``):
          ``0.5 [|L_q^{-1} L|_F^2 + |L_q^{-1} (m_q - m)|^2 - d + log|S_q| - log|S|]``;
        * pairs ``(i, j)``: ``log N(m_i - m_j; 0, S_i + S_j + w^2 I)``;
        * walls: ``P(W)`` by Genz's conditioning for agents whose spread moves (or is
          correlated), exact products of CDFs for a constant per-axis spread.

        For ``d = 2`` everything is written out on the entries of ``L = [[l0, 0], [l1, l2]]``
        and ``S``: ``det S = s00 s11 - s01^2``, ``S^{-1} = [[s11, -s01], [-s01, s00]] / det``,
        no batched linear algebra.
        """
        A, T, d = self.A, self.T, self.d
        free = st.free
        lo = W = None
        Cfull = Lfull = None
        fused = d == 2 and st.kl is not None
        if fused:
            # KL and pairs in one autograd node (_Gauss2Core); walls downstream
            w2 = None if self.collision_width is None else self.collision_width**2
            arr = _core_arrays(st, None if self.walls is None else self.walls.cells, False)
            obj, lo, M, l0, l1, l2, Cfull, Lfull = _Gauss2Core.apply(arr, w2, *variables)
            if not self.pairs:
                lo = None
            if self.walls is not None:
                W = self._walls2(st, M, l0, l1, l2)
        else:
            M = torch.stack(
                [variables[k] if k >= 0 else st.mean0[i] for i, k in enumerate(st.mean_slot)]
            )
            R = torch.stack(
                [variables[k] if k >= 0 else st.raw0[i] for i, k in enumerate(st.raw_slot)]
            )
        if fused:
            pass
        elif d == 2:  # another divergence: the objective from the preferences, below
            l0, l1, l2, _ = _factor2(R)  # (A, T) each
            c00, c01, c11 = l0 * l0, l0 * l1, l1 * l1 + l2 * l2
            obj = None
            if self.pairs:
                CC = torch.stack([c00, c01, c11], -1)  # (A, T, 3)
                S = CC[st.I] + CC[st.J]
                if self.collision_width is not None:
                    w2 = self.collision_width**2
                    S = S + torch.tensor([w2, 0.0, w2], dtype=S.dtype, device=S.device)
                s0, s1, s2 = S.unbind(-1)
                dx, dy = (M[st.I] - M[st.J]).unbind(-1)
                det = s0 * s2 - s1 * s1
                quad = (s2 * dx * dx - 2.0 * s1 * dx * dy + s0 * dy * dy) / det
                lo = -0.5 * (2.0 * _LOG_2PI + torch.log(det) + quad)
            if self.walls is not None:
                W = self._walls2(st, M, l0, l1, l2)
            if any(m == "mean+cov" for m in self.modes):
                zero = torch.zeros_like(l0)
                Cfull = torch.stack([c00, c01, c01, c11], -1).view(A, T, 2, 2)
                Lfull = torch.stack([l0, zero, l1, l2], -1).view(A, T, 2, 2)
        else:
            diag = torch.diagonal(R, dim1=-2, dim2=-1)
            L = torch.tril(R, -1) + torch.diag_embed(torch.exp(diag))
            C = L @ L.transpose(-1, -2)
            Cfull, Lfull = C, L
            obj = self._kl_general(st, M, L, diag.sum(-1)) if st.kl is not None else None
            if self.pairs:
                S = C[st.I] + C[st.J]
                if self.collision_width is not None:
                    eye = torch.eye(d, dtype=S.dtype, device=S.device)
                    S = S + self.collision_width**2 * eye
                diff = M[st.I] - M[st.J]
                Ls = torch.linalg.cholesky(S)
                z = torch.linalg.solve_triangular(Ls, diff.unsqueeze(-1), upper=False)
                logdet = 2.0 * torch.log(torch.diagonal(Ls, dim1=-2, dim2=-1)).sum(-1)
                lo = -0.5 * (d * _LOG_2PI + logdet + (z * z).sum((-2, -1)))
            if self.walls is not None:
                W = self._walls_general(st, M, L)
        prefs: list[Preference] = []
        for i, m in enumerate(self.modes):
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
                prefs.append(GaussianPreference(mean, Cfull[i], validate=False, _chol=Lfull[i]))
        if obj is None:
            obj = self.divergence_terms(prefs).sum()
        if self.smoothness > 0 and T >= 3 and self.free_agents:
            mu = M if free is None else M[free]
            acc = mu[:, 2:] - 2 * mu[:, 1:-1] + mu[:, :-2]
            obj = obj + self.smoothness * (acc * acc).sum()
        return ProblemState(obj, self._assemble_constraints(lo, W), prefs)

    def _kl_general(self, st, M, L, logdet_l) -> Tensor:
        """The stacked KL for any ``d`` (batched triangular products)."""
        kl = st.kl
        if not kl["F"]:
            return torch.zeros((), dtype=M.dtype, device=M.device)
        f = st.free
        if f is not None:
            M, L, logdet_l = M[f], L[f], logdet_l[f]
        Aq = kl["Lq_inv"] @ L
        z = kl["Lq_inv"] @ (kl["mq"] - M).unsqueeze(-1)
        total = (Aq * Aq).sum() + (z * z).sum() - 2.0 * logdet_l.sum()
        return 0.5 * (total + (kl["logdet_q"] - self.d * kl["F"] * self.T))

    def _walls_rows(self, st, moving: Tensor | None, const_means: Tensor | None) -> Tensor:
        """Wall masses ``(A, T)`` in agent order from the moving and constant groups' rows;
        fixed agents' rows are zero."""
        rows = [r for r in (moving, const_means) if r is not None]
        n_fixed = self.A - len(st.moving) - len(st.const)
        if n_fixed:
            rows.append(torch.zeros(n_fixed, self.T, dtype=self.dtype, device=self.device))
        W = torch.cat(rows) if len(rows) > 1 else rows[0]
        return W if st.wall_perm is None else W.index_select(0, st.wall_perm)

    def _const_walls(self, st, M) -> Tensor | None:
        if not st.const:
            return None
        cells = self.walls.cells
        return _box_mass_diag(M[st.const], st.const_std, cells)

    def _walls2(self, st, M, l0, l1, l2) -> Tensor:
        """Wall masses ``(A, T)`` in 2-D (:func:`~ergodic_dso.measures.safety._box_mass_chol2`
        on the
        factor's entries for the moving agents)."""
        moving = None
        if st.moving:
            Mm = M
            if len(st.moving) < self.A:
                idx = st.moving
                Mm, l0, l1, l2 = M[idx], l0[idx], l1[idx], l2[idx]
            m0, m1 = Mm.unbind(-1)
            moving = _box_mass_chol2(
                m0.reshape(-1),
                m1.reshape(-1),
                l0.reshape(-1),
                l1.reshape(-1),
                l2.reshape(-1),
                self.walls.cells,
            ).view(Mm.shape[0], self.T)
        return self._walls_rows(st, moving, self._const_walls(st, M))

    def _walls_general(self, st, M, L) -> Tensor:
        moving = None
        if st.moving:
            Mm, Lm = M[st.moving], L[st.moving]
            n, d = Mm.shape[0], self.d
            if d == 1:
                moving = _box_mass_diag(Mm, Lm[..., 0], self.walls.cells)
            else:
                moving = _box_mass_full(
                    Mm.reshape(-1, d), Lm.reshape(-1, d, d), self.walls.cells
                ).view(n, self.T)
        return self._walls_rows(st, moving, self._const_walls(st, M))

    def _assemble_constraints(self, lo: Tensor | None, W: Tensor | None) -> Tensor:
        """Constraint vector from log-overlaps ``lo (P, T)`` and wall masses ``W (A, T)``:
        pairs x steps, then agents x steps; a single value with ``aggregate``."""
        empty = torch.zeros(0, dtype=self.dtype, device=self.device)
        pair_g = empty if lo is None else (lo - self._pair_lb()).flatten()
        wall_ratio = empty if W is None else (W / self.max_wall_mass).flatten()
        if not self.aggregate:
            if lo is None:
                return wall_ratio - 1.0
            if W is None:
                return pair_g
            return torch.cat([pair_g, wall_ratio - 1.0])
        if lo is None and W is None:
            return empty
        budget = float(self.T if self.budget is None else self.budget)
        total = torch.exp(pair_g).sum() + wall_ratio.sum()
        return (total / budget - 1.0).reshape(1)

    def constraint_values(self, prefs: Sequence[Preference]) -> Tensor:
        """All constraint functions, ``(C,)``: pairs x steps, then agents x steps (walls);
        a single value with ``aggregate``."""
        lo = self.pair_log_overlaps(prefs) if self.pairs else None
        W = self.wall_masses(prefs) if self.walls is not None else None
        g = self._assemble_constraints(lo, W)
        if self.motion is not None:
            g = torch.cat([g, self.motion_values(prefs)])
        return g

    def violation_report(self, prefs: Sequence[Preference]) -> dict[str, Tensor]:
        """Relative violations ``max(value / bound - 1, 0)`` per constraint family.

        Returns a dict with ``"overlap"`` ``(n_pairs, T)`` (ratio of the overlap to its
        bound, minus one, floored at 0), ``"wall"`` ``(A, T)`` and, with ``aggregate``,
        ``"aggregate"`` ``(1,)``.
        """
        with torch.no_grad():
            out: dict[str, Tensor] = {}
            if self.pairs:
                lo = self.pair_log_overlaps(prefs)
                lb = torch.stack([self._log_bounds[p] for p in self.pairs])
                out["overlap"] = (torch.exp(lo - lb) - 1.0).clamp_min(0.0)
            if self.walls is not None:
                out["wall"] = (self.wall_masses(prefs) / self.max_wall_mass - 1.0).clamp_min(0.0)
            if self.aggregate:
                out["aggregate"] = self.constraint_values(prefs)[:1].clamp_min(0.0)
            if self.motion is not None:
                gm = self.motion_values(prefs)
                off = 0
                for name, n in self.motion_rows():
                    rows = gm[off : off + n * self.T].view(n, self.T)
                    off += n * self.T
                    rel = torch.expm1(rows) if name == "substep_overlap" else rows
                    out[name] = rel.clamp_min(0.0)
            return out

    def with_motion(self, motion: Motion | None) -> CouplingProblem:
        """The same problem with other temporal coupling (``None``: the steps alone)."""
        kwargs = {f.name: getattr(self, f.name) for f in fields(self) if f.init}
        kwargs["motion"] = motion
        return CouplingProblem(**kwargs)

    def with_init(self, init: Sequence[Preference]) -> CouplingProblem:
        """The same problem started from other preferences.

        Cached kernel matrices are kept when every particle agent keeps its particles, and the
        references' constants of the stacked Gaussian KL when the references are kept.
        """
        kwargs = {f.name: getattr(self, f.name) for f in fields(self) if f.init}
        kwargs["init"] = init
        new = CouplingProblem(**kwargs)
        same = all(
            not isinstance(a, ParticlePreference)
            or (isinstance(b, ParticlePreference) and a.particles is b.particles)
            for a, b in zip(self.init, new.init, strict=True)
        )
        if same:
            new._cache = self._cache
        new.references = self.references if same else new.references
        if same and new.modes == self.modes:
            new._kl_consts = self._kl_consts
        return new
