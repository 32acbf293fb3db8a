"""The constants of the stacked evaluation of an all-Gaussian problem, built once from it.

* :class:`GaussianStack`: where every agent's mean and raw Cholesky factor come from (a
  variable or a constant), the pairs' agents and the wall groups;
* :class:`KLConstants`: the free agents' references of the stacked KL;
* :func:`core_arrays`, :func:`motion2_constants`: what the written-out 2-D kernels of
  :mod:`ergodic_dso.problem._gauss2` read, as torch tensors or NumPy arrays.

Read by :class:`~ergodic_dso.problem.gaussian.GaussianEvaluator`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.problem._factors import raw_from_chol
from ergodic_dso.problem._gauss2 import CoreArrays, Motion2Constants

if TYPE_CHECKING:
    from ergodic_dso.problem.coupling import CouplingProblem

__all__ = [
    "GaussianStack",
    "KLConstants",
    "build_stack",
    "core_arrays",
    "kl_constants",
    "motion2_constants",
]


@dataclass
class KLConstants:
    """What the stacked KL needs of the free agents' references ``N(m_q, L_q L_q^T)``.

    Attributes
    ----------
    F : int, number of free agents (0: no KL term)
    mq : Tensor (F, T, d), their means
    logdet_q : float, ``sum log |S_q|``
    abc : tuple of Tensor (F, T), for ``d = 2`` the entries of
        ``L_q^{-1} = [[a, 0], [b, c]] = [[1/q0, 0], [-q1/(q0 q2), 1/q2]]``
    Lq_inv : Tensor (F, T, d, d), for other ``d`` the inverse factors
    """

    F: int
    mq: Tensor | None = None
    logdet_q: float = 0.0
    abc: tuple | None = None
    Lq_inv: Tensor | None = None


def kl_constants(refs: Sequence[GaussianPreference], d: int) -> KLConstants:
    """:class:`KLConstants` of the references ``refs``."""
    Lq = torch.stack([r.cholesky.detach() for r in refs])  # (F, T, d, d)
    out = KLConstants(
        F=len(refs),
        mq=torch.stack([r.mean().detach() for r in refs]),
        logdet_q=float(2.0 * torch.log(torch.diagonal(Lq, dim1=-2, dim2=-1)).sum()),
    )
    if d == 2:
        q0, q1, q2 = Lq[..., 0, 0], Lq[..., 1, 0], Lq[..., 1, 1]
        out.abc = (1.0 / q0, -q1 / (q0 * q2), 1.0 / q2)
    else:
        eye = torch.eye(d, dtype=Lq.dtype, device=Lq.device).expand_as(Lq)
        out.Lq_inv = torch.linalg.solve_triangular(Lq, eye, upper=False)
    return out


@dataclass
class GaussianStack:
    """Constants of the stacked evaluation of an all-Gaussian problem.

    Every agent's mean and raw Cholesky factor (:func:`~ergodic_dso.problem._factors.
    raw_from_chol`: strict lower triangle, log-diagonal) are stacked into ``M (A, T, d)`` and
    ``R (A, T, d, d)``; a free agent contributes its variables, the others constants.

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
    kl : KLConstants or None, the stacked KL's references (``None``: the objective is the
        problem's ``divergence_terms`` on the preferences)
    I, J : Tensor (P,) or None, the pairs' agents
    moving : list[int], agents whose wall mass goes through the full-covariance box mass (a
        spread that is optimised or correlated)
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
    kl: KLConstants | None
    I: Tensor | None = None
    J: Tensor | None = None
    moving: list = field(default_factory=list)
    const: list = field(default_factory=list)
    const_std: Tensor | None = None
    wall_perm: Tensor | None = None


def build_stack(pb: CouplingProblem) -> GaussianStack:
    """The :class:`GaussianStack` of an all-Gaussian problem ``pb`` (every ``init``
    Gaussian)."""
    A, T, d = pb.A, pb.T, pb.d
    dev, dt = pb.device, pb.dtype
    mean_slot, raw_slot, mean0, raw0, fixed_prefs = [], [], [], [], []
    k = 0
    for i, (q, m) in enumerate(zip(pb.init, pb.modes, strict=True)):
        if m == "fixed":
            mean_slot.append(-1)
            raw_slot.append(-1)
            mean0.append(q.mean().detach())
            raw0.append(raw_from_chol(q.cholesky.detach()))
            fixed_prefs.append(q)
        elif m == "mean":
            # Trajectory space: the spread stays the prior's (as in preferences()).
            fixed = pb.priors[i] if isinstance(pb.priors[i], GaussianPreference) else q
            mean_slot.append(k)
            raw_slot.append(-1)
            k += 1
            mean0.append(None)
            raw0.append(raw_from_chol(fixed.cholesky.detach()))
            fixed_prefs.append(fixed)
        else:
            mean_slot.append(k)
            raw_slot.append(k + 1)
            k += 2
            mean0.append(None)
            raw0.append(None)
            fixed_prefs.append(None)
    free = pb.free_agents
    kl = None
    if pb.divergence == "kl" and all(
        isinstance(pb.references[i], GaussianPreference) for i in free
    ):
        kl = kl_constants([pb.references[i] for i in free], d) if free else KLConstants(F=0)
    st = GaussianStack(
        n_vars=k,
        mean_slot=mean_slot,
        raw_slot=raw_slot,
        mean0=mean0,
        raw0=raw0,
        fixed_prefs=fixed_prefs,
        free=None if len(free) == A else torch.tensor(free, dtype=torch.long, device=dev),
        kl=kl,
    )
    if pb.pairs:
        st.I = torch.tensor([i for i, _ in pb.pairs], dtype=torch.long, device=dev)
        st.J = torch.tensor([j for _, j in pb.pairs], dtype=torch.long, device=dev)
    if pb.walls is not None:
        const_std = []
        for i, m in enumerate(pb.modes):
            if m == "fixed":
                continue
            if m == "mean" and pb.trajectory_wall_std is not None:
                st.const.append(i)
                s2 = torch.full((T, d), pb.trajectory_wall_std**2, dtype=dt, device=dev)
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
        order = st.moving + st.const + [i for i in range(A) if pb.modes[i] == "fixed"]
        if order != list(range(A)):
            st.wall_perm = torch.tensor(
                [order.index(i) for i in range(A)], dtype=torch.long, device=dev
            )
    return st


def core_arrays(st: GaussianStack, cells: Tensor | None, numpy: bool) -> CoreArrays:
    """:class:`~ergodic_dso.problem._gauss2.CoreArrays` of ``st`` with the walls' ``cells``,
    torch tensors or NumPy arrays."""

    def conv(x):
        if x is None or not numpy:
            return x
        return x.detach().cpu().numpy()

    A = len(st.mean_slot)
    kl = st.kl if st.kl is not None else KLConstants(F=0)
    dev = None if cells is None else cells.device
    moving = None
    if st.moving and len(st.moving) < A:
        moving = torch.tensor(st.moving, dtype=torch.long, device=dev)
    const = torch.tensor(st.const, dtype=torch.long, device=dev) if st.const else None
    return CoreArrays(
        mean_slot=st.mean_slot,
        raw_slot=st.raw_slot,
        mean0=[conv(m) for m in st.mean0],
        raw0=[conv(r) for r in st.raw0],
        free=conv(st.free),
        free_set=None if st.free is None else set(st.free.tolist()),
        I=conv(st.I),
        J=conv(st.J),
        kl_F=kl.F,
        abc=tuple(conv(t) for t in kl.abc) if kl.F else None,
        mq=conv(kl.mq),
        logdet_q=float(kl.logdet_q),
        const=conv(const),
        moving=conv(moving),
        const_std=conv(st.const_std),
        cells=conv(cells),
        n_moving=len(st.moving),
        n_const=len(st.const),
        n_fixed=A - len(st.moving) - len(st.const),
        wall_perm=conv(st.wall_perm),
    )


def _factor_entries(chol: Tensor) -> Tensor:
    """``(l0, l1, l2)`` of 2-D Cholesky factors ``chol (F, 2, 2)``, as ``(F, 3)``."""
    return torch.stack([chol[:, 0, 0], chol[:, 1, 0], chol[:, 1, 1]], -1)


def _first_mask(checked: Tensor, T: int, dtype: torch.dtype) -> Tensor:
    """``(R, 1, T)``: 1, and 0 at step 0 of the rows whose first interval is unchecked
    (``checked (R,)`` bool, :meth:`~ergodic_dso.CouplingProblem.first_interval_checked`)."""
    mask = torch.ones(checked.shape[0], 1, T, dtype=dtype, device=checked.device)
    mask[:, 0, 0] = checked.to(dtype)
    return mask


def motion2_constants(pb: CouplingProblem, st: GaussianStack, numpy: bool) -> Motion2Constants:
    """:class:`~ergodic_dso.problem._gauss2.Motion2Constants` of ``pb`` (with ``motion``),
    torch tensors or NumPy arrays."""
    mo, T, k = pb.motion, pb.T, pb.motion.substeps
    agents = pb.speed_agents()
    acc = pb.accel_agents()
    spr = pb.spread_agents()
    first_pairs, first_walls = pb.first_interval_checked()
    s = torch.arange(1, k + 1, dtype=pb.dtype, device=pb.device) / (k + 1)
    sub_std = None
    if pb.walls is not None and st.const and k:
        rows = []
        for n, i in enumerate(st.const):
            std = st.const_std[n]  # (T, 2)
            if pb.modes[i] == "mean" and pb.trajectory_wall_std is not None:
                rows.append(std.expand(k, T, 2).reshape(k * T, 2))
            else:  # a fixed diagonal spread, interpolated like the factor
                prev = torch.cat([torch.zeros_like(std[:1]), std[:-1]])
                a = s[:, None, None]
                rows.append(((1 - a) * prev + a * std).reshape(k * T, 2))
        sub_std = torch.stack(rows)

    def conv(v):
        return v.detach().cpu().numpy() if numpy and isinstance(v, Tensor) else v

    return Motion2Constants(
        A=pb.A,
        T=T,
        k=k,
        P=len(pb.pairs),
        walls=pb.walls is not None,
        max_wall_mass=pb.max_wall_mass,
        start=conv(mo.start),
        idx=conv(torch.tensor(agents, dtype=torch.long, device=pb.device) if agents else None),
        step2=conv(mo.max_step[agents] ** 2 if agents else None),
        aidx=conv(torch.tensor(acc, dtype=torch.long, device=pb.device) if acc else None),
        last=conv(mo.last_step[acc] if acc else None),
        turn2=conv(mo.max_turn[acc] ** 2 if acc else None),
        pidx=conv(torch.tensor(spr, dtype=torch.long, device=pb.device) if spr else None),
        anchor=conv(_factor_entries(pb.spread_anchor()) if spr else None),
        spread2=conv(mo.max_spread_step[spr] ** 2 if spr else None),
        s=conv(s),
        sub_lb=conv(pb.substep_pair_log_bounds().to(pb.dtype) if pb.pairs else None),
        I=conv(st.I),
        J=conv(st.J),
        sub_std=conv(sub_std),
        # zero weight on the unchecked first intervals (CouplingProblem.skip_first_interval)
        pair_first=conv(_first_mask(first_pairs, T, pb.dtype)),
        wall_first=conv(_first_mask(first_walls, T, pb.dtype)),
    )

