"""The written-out 2-D kernels of the stacked Gaussian evaluation (first derivatives only).

Every agent's mean ``M (A, T, 2)`` and Cholesky factor ``L = [[l0, 0], [l1, l2]]`` (entries
``(A, T)`` each, from raw factors ``l0 = exp(R00)``, ``l1 = R10``, ``l2 = exp(R11)``) give

* the KL of the free agents to their references and the pairs' log-overlaps
  (:func:`core2_forward`, :func:`core2_backward`, as one autograd node :class:`Gauss2Core`);
* the wall masses and their VJP (:func:`walls2_vjp`);
* the motion constraints and their VJP (:func:`motion2_vjp`).

Each runs in an array namespace ``ops`` (:class:`~ergodic_dso.measures._ops.TorchOps` or,
on the CPU, :class:`~ergodic_dso.measures._ops.NumpyOps`) on the constants of
:class:`CoreArrays` in the same namespace. The evaluator that chains them is
:class:`~ergodic_dso.problem.gaussian.GaussianEvaluator`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ergodic_dso.measures._boxes import active_cells as _active_cells
from ergodic_dso.measures._boxes import box_mass_diag_vjp as _box_mass_diag_vjp
from ergodic_dso.measures._boxes import skip_threshold as _skip_threshold
from ergodic_dso.measures._gauss2 import bvn2_backward as _bvn2_backward
from ergodic_dso.measures._gauss2 import bvn2_forward as _bvn2_forward
from ergodic_dso.measures._ops import NumpyOps as _NumpyOps
from ergodic_dso.measures._ops import TorchOps as _TorchOps
from ergodic_dso.problem import motion as mk
from ergodic_dso.problem.motion import pair_log_overlaps2

__all__ = [
    "CoreArrays",
    "Gauss2Core",
    "Motion2Constants",
    "core2_backward",
    "core2_forward",
    "motion2_vjp",
    "walls2_vjp",
]


@dataclass
class CoreArrays:
    """The constants of a :class:`~ergodic_dso.problem.gaussian.GaussianStack` that the 2-D
    kernels read, as torch tensors or as NumPy arrays (for
    :class:`~ergodic_dso.measures._ops.NumpyOps`)."""

    # variables: per agent the index of its mean / raw-factor variable (-1: the constant)
    mean_slot: list[int]
    raw_slot: list[int]
    mean0: list
    raw0: list
    free: object  # (F,) indices or None (all agents free)
    free_set: set | None
    # pairs
    I: object
    J: object
    # the stacked KL's references (kl_F = 0: no KL term)
    kl_F: int
    abc: tuple | None
    mq: object
    logdet_q: float
    # walls
    const: object  # indices of the constant-spread wall agents, or None
    moving: object  # indices of the moving-spread wall agents, or None (all agents)
    const_std: object
    cells: object
    n_moving: int = 0  # agents in the moving group
    n_const: int = 0  # agents in the constant group
    n_fixed: int = 0  # fixed agents (zero rows)
    wall_perm: object = None  # (A,) agent order of cat([moving, const, fixed]) rows, or None


@dataclass
class Motion2Constants:
    """The constants of :func:`motion2_vjp`, torch tensors or NumPy arrays."""

    # sizes: agents, steps, sub-steps per step, pairs; whether there are walls
    A: int
    T: int
    k: int
    P: int
    walls: bool
    max_wall_mass: float
    start: object  # (A, 2) current positions
    idx: object  # (F,) agents with a speed bound, or None
    step2: object  # (F,) their squared step bounds, or None
    aidx: object  # (F_a,) agents with an acceleration bound, or None
    last: object  # (F_a, 2) their steps before the present, or None
    turn2: object  # (F_a,) their squared bounds on the change of the step, or None
    pidx: object  # (F_s,) agents with a spread bound, or None
    anchor: object  # (F_s, 3) their spread rows' L^{-1} entries (CouplingProblem.spread_anchor)
    spread2: object  # (F_s,) their squared bounds on the change of the factor, or None
    s: object  # (k,) sub-step fractions i / (k + 1)
    sub_lb: object  # (P, 1, T) pair log bounds at the sub-steps (the first interval's own), or None
    I: object
    J: object
    sub_std: object  # (n, k T, 2) constant-spread group's std at the sub-steps, or None
    pair_first: object  # (P, 1, T) 1, or 0 on the pairs' unchecked first intervals
    wall_first: object  # (A, 1, T) 1, or 0 on the agents' unchecked first intervals


def core2_forward(
    ops, arr: CoreArrays, w2: float | None, variables: Sequence, factors: bool = True
):
    """The stacked 2-D Gaussian core (see :class:`Gauss2Core`) in the namespace ``ops``.

    Returns ``obj, lo, M, l0, l1, l2, C, L`` (``C, L (A, T, 2, 2)``; with ``factors=False``
    their entries ``(c00, c01, c11)`` and ``(l0, l1, l2)`` instead) and the intermediates of
    :func:`core2_backward`.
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


def core2_backward(ops, arr: CoreArrays, saved, g_obj, g_lo, g_M, g_l0, g_l1, g_l2, n_vars):
    """Vector-Jacobian product of :func:`core2_forward`: the upstream gradients of ``obj``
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


class Gauss2Core(torch.autograd.Function):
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
    about a hundred. The math is :func:`core2_forward` and :func:`core2_backward`.
    """

    @staticmethod
    def forward(ctx, arr, w2, *variables):
        ctx.set_materialize_grads(False)
        obj, lo, M, l0, l1, l2, C, L, saved = core2_forward(_TorchOps, arr, w2, variables)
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
        grads = core2_backward(
            _TorchOps, ctx.arr, ctx.saved, g_obj, g_lo, g_M, g_l0, g_l1, g_l2, ctx.n_vars
        )
        return (None, None, *grads)



def walls2_vjp(ops, arr: CoreArrays, M, l0, l1, l2, const_std=None, fused=None):
    """Wall masses ``(A, T)`` of the stack's agents and their vector-Jacobian product
    ``g_W (A, T) -> (g_M (A, T, 2), g_l0, g_l1, g_l2 (A, T))``, without autograd.
    ``T`` is read off ``M`` (the sub-steps of a motion have ``k T``), ``const_std``
    (default the stack's) is the constant-spread group's per-axis std ``(n, T, 2)``.
    ``fused``: the numba kernels of the moving group's masses
    (:func:`~ergodic_dso.measures._gauss2.fused_walls`, NumPy arrays only; ``None``: the
    array kernels of :func:`~ergodic_dso.measures._gauss2.bvn2_forward`), which return each
    point's mass and its five partials in one sweep."""
    T = M.shape[1]
    const_std = arr.const_std if const_std is None else const_std
    cells = arr.cells
    rows = []
    genz = diag = jac = None
    if arr.n_moving:
        mv = arr.moving
        Mm = M if mv is None else M[mv]
        e0, e1, e2 = (l0, l1, l2) if mv is None else (l0[mv], l1[mv], l2[mv])
        n = Mm.shape[0]
        m0, m1 = Mm[..., 0].reshape(-1), Mm[..., 1].reshape(-1)
        f0, f1, f2 = e0.reshape(-1), e1.reshape(-1), e2.reshape(-1)
        B, R = m0.shape[0], cells.shape[0]
        if fused is not None:
            flat, jac = fused.walls(
                m0, m1, f0, f1, f2, cells, _skip_threshold(m0.dtype)
            )
            jac = jac.reshape((n, T, 5))
        else:
            std = ops.stack([f0, ops.sqrt(f1 * f1 + f2 * f2)], -1)
            act = _active_cells(ops.stack([m0, m1], -1), std, cells, ops)
            flat = ops.zeros((B,), m0)
            if act.shape[0]:
                b, r = act // R, act % R
                mass, saved = _bvn2_forward(ops, m0[b], m1[b], f0[b], f1[b], f2[b], cells[r])
                flat = ops.index_add(flat, b, mass)
                genz = (saved, b, B, n)
        rows.append(flat.reshape((n, T)))
    if arr.n_const:
        value, diag = _box_mass_diag_vjp(M[arr.const], const_std, cells, ops)
        rows.append(value)
    if arr.n_fixed:
        rows.append(ops.zeros((arr.n_fixed, T), M))
    W = rows[0] if len(rows) == 1 else (
        np.concatenate(rows) if ops is _NumpyOps else torch.cat(rows)
    )
    if arr.wall_perm is not None:
        W = W[arr.wall_perm]

    def vjp(g_W):
        g_M = ops.zeros(M.shape, M)
        g0 = g1 = g2 = None
        mv = arr.moving
        gw = None if mv is None else g_W[mv]
        gm = ge = None
        if jac is not None:  # the moving group's partials: (n, T, 5)
            gj = (g_W if mv is None else gw)[..., None] * jac
            gm, ge = gj[..., :2], [gj[..., 2], gj[..., 3], gj[..., 4]]
        if genz is not None:
            saved, b, B, n = genz
            parts = _bvn2_backward(ops, saved, (g_W if mv is None else gw).reshape(-1)[b])
            flat = [ops.index_add(ops.zeros((B,), l0), b, q) for q in parts]
            gm = ops.stack(flat[:2], -1).reshape((n, T, 2))
            ge = [q.reshape((n, T)) for q in flat[2:]]
        if gm is not None:  # the moving group's gradients into agent order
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


def motion2_vjp(
    ops, numpy: bool, arr: CoreArrays, c: Motion2Constants, M, l0, l1, l2, w2, fused=None
):
    """The motion constraints of a 2-D all-Gaussian problem (the problem's
    ``motion_values``, written out on the stacked arrays ``M (A, T, 2)``, ``l0, l1, l2 (A,
    T)``) and their VJP ``w (R T,) -> (g_M, g_l0, g_l1, g_l2)``; ``fused`` as in
    :func:`walls2_vjp`."""
    A, T, k, P = c.A, c.T, c.k, c.P
    values, saved = [], {}
    if c.idx is not None:
        gs, D = mk.speed_rows2(ops, M[c.idx], c.start[c.idx], c.step2)
        values.append(gs.reshape(-1))
        saved["speed"] = D
    if c.aidx is not None:
        ga, E = mk.accel_rows2(ops, M[c.aidx], c.start[c.aidx], c.last, c.turn2)
        values.append(ga.reshape(-1))
        saved["accel"] = E
    if c.pidx is not None:
        gp, diffs = mk.spread_rows2(ops, l0[c.pidx], l1[c.pidx], l2[c.pidx], c.anchor,
                                    c.spread2)
        values.append(gp.reshape(-1))
        saved["spread"] = diffs
    sub = None
    if k and (P or c.walls):
        sub = mk.interpolate2(ops, M, l0, l1, l2, c.start, c.s)
        if P:
            lo, sv = mk.pair_log_overlaps2(ops, *sub, c.I, c.J, w2)
            lo = lo.reshape((P, k, T)) - c.sub_lb
            # -1 (met) on the unchecked first intervals (CouplingProblem.skip_first_interval)
            lo = lo * c.pair_first + (c.pair_first - 1.0)
            values.append(lo.reshape(-1))
            saved["pairs"] = sv
        if c.walls:
            W, wvjp = walls2_vjp(ops, arr, *sub, const_std=c.sub_std, fused=fused)
            W = (W / c.max_wall_mass - 1.0).reshape((A, k, T))
            W = W * c.wall_first + (c.wall_first - 1.0)
            values.append(W.reshape(-1))
            saved["walls"] = wvjp
    out = (np.concatenate(values) if numpy else torch.cat(values)) if values else (
        ops.zeros((0,), M)
    )

    def vjp(w):
        gM = ops.zeros(M.shape, M)
        g0, g1, g2 = (ops.zeros(l0.shape, l0) for _ in range(3))
        off = 0
        for key, idx, scale, rows_vjp in (
            ("speed", c.idx, c.step2, mk.speed_rows2_vjp),
            ("accel", c.aidx, c.turn2, mk.accel_rows2_vjp),
        ):
            if key in saved:
                n = len(idx) * T
                gm = rows_vjp(ops, saved[key], scale, w[off : off + n].reshape((-1, T)))
                gM = ops.index_add(gM, idx, gm)
                off += n
        if "spread" in saved:
            n = len(c.pidx) * T
            parts = mk.spread_rows2_vjp(saved["spread"], c.spread2,
                                        w[off : off + n].reshape((-1, T)))
            g0 = ops.index_add(g0, c.pidx, parts[0])
            g1 = ops.index_add(g1, c.pidx, parts[1])
            g2 = ops.index_add(g2, c.pidx, parts[2])
            off += n
        if sub is not None:
            gMs = ops.zeros(sub[0].shape, M)
            gs = [ops.zeros(sub[1].shape, M) for _ in range(3)]
            if "pairs" in saved:
                n = P * k * T
                wp = w[off : off + n].reshape((P, k, T)) * c.pair_first
                parts = mk.pair_log_overlaps2_vjp(
                    ops, saved["pairs"], wp.reshape((P, k * T)), *sub[1:], c.I, c.J,
                )
                gMs = gMs + parts[0]
                gs = [a + b for a, b in zip(gs, parts[1:], strict=True)]
                off += n
            if "walls" in saved:
                n = A * k * T
                ww = w[off : off + n].reshape((A, k, T)) * c.wall_first
                parts = saved["walls"](ww.reshape((A, k * T)) / c.max_wall_mass)
                gMs = gMs + parts[0]
                gs = [a if b is None else a + b for a, b in zip(gs, parts[1:], strict=True)]
                off += n
            dM, d0, d1, d2 = mk.deinterpolate2(ops, gMs, *gs, c.s, T)
            gM, g0, g1, g2 = gM + dM, g0 + d0, g1 + d1, g2 + d2
        return gM, g0, g1, g2

    return out, vjp
