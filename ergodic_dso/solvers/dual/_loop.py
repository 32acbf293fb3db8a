"""The outer iteration of the dual solver on its tables (:mod:`ergodic_dso.solvers.dual`):
subproblem duals, frozen steps, passes, model steps and the checks of the cold blocks."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers.dual import _fused
from ergodic_dso.solvers.dual._judge import judge_steps
from ergodic_dso.solvers.dual._newton import dual_scalar, dual_solve, model_step
from ergodic_dso.solvers.dual._passes import (
    Layout,
    cold_check,
    make_layout,
    pass_all,
    pass_local,
    values,
    values_local,
)
from ergodic_dso.solvers.dual._tables import Tables, promote
from ergodic_dso.solvers.result import Status

_PROMOTE = 0.95  # a checked block above this fraction joins the passes
_DUAL_REL = 0.03  # dual tolerance relative to the violation (inexact early)
_SHRINK = 0.6  # rebuild the layout when the live steps fall to this fraction of it
_SHRINK_MIN = 4096  # ... and the frozen steps hold this many gradient entries (F S N each)
_GTOL_FLOOR = 0.1  # the stationarity tolerance of a step is at least this share of gtol
_DUAL_FLOOR = 0.1  # ... and the dual tolerance at least this share of tol
_STALLED = 0.99  # a violated, unmoving step whose violation keeps this share of the last: stalled
_DIVERGE = 1e12  # multipliers above this diverge: the bounds cannot be met together
_STALL = 8  # iterations a violated step may stay put before it is declared infeasible
_CHECK_EVERY = 4  # outer iterations between checks of the blocks left out of the passes


@dataclass
class _State:
    """The iterate of the loop, on the rows, blocks and constraints of a layout (all of
    them: the full state; the live steps': its local copy, :class:`_Local`)."""

    # the weights, (rows, N)
    l: Tensor  # log-weights
    w: Tensor  # weights, exp(l)
    # the fields of the hot blocks, (blocks, N)
    c: Tensor  # tilde K w_j
    d: Tensor  # tilde K^T w_i
    # the constraints, (constraints,)
    s: Tensor  # values (hot blocks, fixed-partner blocks, walls)
    lam: Tensor  # multipliers
    # the previous step (weights, c, d changes), for the model step; None after a restart
    prev: tuple[Tensor, Tensor, Tensor] | None


@dataclass
class _Local(_State):
    """The state of the live steps, in local rows (see :class:`Layout`)."""

    lv: Tensor | None = None  # (F*Tl, N) the reference log-weights of the local rows
    steps: list[int] | None = None  # the steps
    lt: Tensor | None = None  # (F*Tl, N) the last subproblem's solution, log w'
    arrays: dict = field(default_factory=dict)  # numpy views for the fused kernels


class LoopOptions(NamedTuple):
    """The options of the loop (see :func:`~ergodic_dso.solvers.dual.solve_dual`)."""

    tol: float  # largest relative violation accepted
    max_iter: int  # outer iterations
    progress: bool  # a tqdm bar
    gtol: float  # stationarity tolerance
    tau: float  # weight of the proximal term
    rho: float  # weight of the penalty in the merit of the model step
    accelerate: bool  # take the two-direction model step
    max_newton: int  # projected Newton steps on the dual per outer iteration


@dataclass
class _Steps:
    """Per-step bookkeeping, ``(T,)`` numpy arrays (a few dozen steps: cheaper than
    tensor operations, and the compiled loop updates them in place)."""

    vprev: np.ndarray  # float64: the last violation
    stall: np.ndarray  # int64: iterations stuck
    stuck: np.ndarray  # bool: given up as infeasible


class Outcome(NamedTuple):
    """Where the loop of :func:`run_loop` ends."""

    # the solution, in the working dtype
    l: Tensor  # (F*T, N) log-weights
    s: Tensor  # (C,) constraint values (hot blocks, fixed-partner blocks, walls)
    lam_e: Tensor  # (C,) multipliers, one per constraint
    # the record
    history: list[dict]  # one entry per outer iteration
    iterations: int  # outer iterations
    inner_iterations: int  # Newton steps on the dual
    passes: int  # passes over the kernel tables
    status: Status
    message: str


class Event(IntEnum):
    """Where :func:`_segment` (and its compiled twin, whose ``_EV_*`` codes these are)
    hands the loop back to :func:`run_loop`."""

    CHECK = 0  # an iteration's first half made: the cold blocks are due for a check
    DONE = 1  # every step frozen
    DIVERGED = 2  # multipliers above _DIVERGE
    LAST = 3  # the last iteration's first half made
    SHRINK = 4  # an iteration made: the live steps fit a smaller layout
    FAILED = 5  # non-finite objective or stationarity
    END = 6  # the iterations spent
    PAUSE = 7  # the compiled run's share of work made (nothing of the next iteration)
    PROMOTE = 8  # an iteration's first half and a check of the cold blocks made (compiled
    # run: tb.s_cold holds it): blocks are to join the passes


# the outer iterations of the fused path as one compiled run per layout (False: the
# Python body below on the fused kernels, one call per kernel; the two give the same
# numbers, tests/solvers/test_fused.py)
COMPILED_LOOP = True


class _Rules(NamedTuple):
    """The loop's constants, handed to the compiled loop (which cannot import this
    module)."""

    dual_rel: float = _DUAL_REL
    gtol_floor: float = _GTOL_FLOOR
    stall: int = _STALL
    check_every: int = _CHECK_EVERY
    shrink: float = _SHRINK
    shrink_min: int = _SHRINK_MIN
    promote: float = _PROMOTE
    dual_floor: float = _DUAL_FLOOR
    stalled: float = _STALLED
    diverge: float = _DIVERGE


@dataclass
class _Run:
    """What the iterations of one solve carry from layout to layout: the per-step records
    (numpy, so that the compiled loop updates them in place), the counters and the
    history (one row per outer iteration)."""

    steps: _Steps
    live: np.ndarray  # (T,) bool: the steps still iterated
    n_pass: int
    # rec[it] = (violation, stationarity, dual steps, passes, live steps, Tl) and
    # rec_kl[it, :Tl] the KL of every local step (the objective is their exact sum)
    rec: np.ndarray  # (max_iter, 6)
    rec_kl: np.ndarray  # (max_iter, T)
    full: _State  # the full state (its weights: the cold blocks' checks)
    since_check: int = 0
    inner: int = 0
    cold_reads: int = 0  # tables of cold blocks the checks rebuilt
    rules: _Rules = _Rules()


def run_loop(
    problem: CouplingProblem, tb: Tables, multipliers: Tensor | None, opts: LoopOptions
) -> Outcome:
    """The outer iteration on the tables ``tb`` (see the module docstring).

    Per iteration, on the live steps (local copies of the state, written back when the
    layout shrinks): the subproblem's dual at the current weights ``w`` gives ``w'``; the
    steps that meet ``tol`` and their stationarity tolerance are frozen; one pass at ``w'``
    (and at ``w' - w``) gives the fields there; the model step combines ``w' - w`` with the
    previous step; the fields follow by linearity. The cold blocks are checked every few
    iterations and at the end. The iterations run in :func:`_segment` (with the fused
    kernels: one compiled call per layout, :func:`._fused.segment`) until one of the
    :class:`Event` s handled here.
    """
    max_iter = opts.max_iter
    T = tb.T
    wdt = tb.wdt
    lv = tb.lv
    n_pass = tb.passes
    C = tb.hot.bt.numel() + tb.xt.numel() + tb.wt.numel()
    if tb.ref_ok:  # the reference meets every constraint: it is the optimum
        z = lv.new_zeros(C)
        tb.s_cold = tb.s_cold.new_zeros(tb.s_cold.shape)
        return Outcome(
            l=lv,
            s=z,
            lam_e=z,
            history=[],
            iterations=0,
            inner_iterations=0,
            passes=n_pass,
            status=Status.CONVERGED,
            message="the reference weights meet every constraint",
        )
    full, live, vprev, n_pass = _start(problem, tb, multipliers)
    history: list[dict] = []
    status, message = Status.MAX_ITERATIONS, ""
    bar = None
    if opts.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_iter, desc="dual SCP", leave=False)
    # a weight that underflowed may grow again (half the exponent range: no subnormals)
    floor = 0.5 * math.log(torch.finfo(wdt).tiny)
    steps = _Steps(
        vprev=np.array(vprev, dtype=np.float64),
        stall=np.zeros(T, dtype=np.int64),
        stuck=np.zeros(T, dtype=np.bool_),
    )
    run = _Run(
        steps=steps,
        live=np.array(live, dtype=np.bool_),
        n_pass=n_pass,
        rec=np.zeros((max_iter, 6)),
        rec_kl=np.zeros((max_iter, T)),
        full=full,
    )
    live = run.live
    segment = _fused.segment if (tb.fused and COMPILED_LOOP) else _segment
    lay, st, rest_obj, rest_viol = _enter(tb, full, live)
    it, tail = 0, False
    while True:
        code, it, last = segment(tb, lay, st, run, opts, it, tail, rest_viol, rest_obj, floor)
        event = Event(code)
        for k in range(len(history), last + 1):  # the iterations recorded meanwhile
            viol, res, ns, np_, nl, Tl = run.rec[k].tolist()
            obj = math.fsum(run.rec_kl[k, : int(Tl)].tolist()) + rest_obj
            history.append(
                {
                    "outer": k,
                    "objective": obj,
                    "max_violation": viol,
                    "stationarity": res,
                    "dual_steps": int(ns),
                    "passes": int(np_),
                    "live_steps": int(nl),
                }
            )
            if bar is not None:
                bar.update(1)
                bar.set_postfix(objective=f"{obj:.4g}", violation=f"{viol:.2g}")
        tail = False
        if event in (Event.CHECK, Event.PROMOTE):
            # the blocks left out of the passes: those close to their bound join them
            if event == Event.CHECK:  # (the compiled run makes the check itself)
                fw = full.w.index_copy(0, lay.rows, st.w)
                tb.s_cold, read = cold_check(tb, fw, _PROMOTE)
                run.cold_reads += read
            up = (tb.s_cold > _PROMOTE) & tb.cold_alive
            if bool(up.any()):
                _leave(tb, full, lay, st)
                for t in torch.unique(tb.cold.bt[up]).tolist():
                    live[t] = True
                run.cold_reads += _take_cold(tb, full, up)
                lay, st, rest_obj, rest_viol = _enter(tb, full, live)
                it += 1
            else:
                tail = True  # the iteration goes on where it stopped
        elif event == Event.DONE:
            status = Status.CONVERGED
            if steps.stuck.any():
                bad = np.flatnonzero(steps.stuck).tolist()
                status = Status.INFEASIBLE
                message = (
                    f"the bounds cannot be met together at steps {bad}: the violation "
                    "stays while the weights no longer move"
                )
            break
        elif event == Event.DIVERGED:
            bad = torch.unique(lay.steps[lay.con_t[st.lam > _DIVERGE]]).tolist()
            status = Status.INFEASIBLE
            message = f"the multipliers diverge: the bounds cannot be met together at steps {bad}"
            break
        elif event == Event.FAILED:
            status, message = Status.FAILED, "non-finite weights or multipliers"
            break
        elif event == Event.PAUSE:  # back in Python (a Ctrl-C is taken here): go on
            pass
        elif event == Event.SHRINK:  # a smaller layout pays off
            _leave(tb, full, lay, st)
            lay, st, rest_obj, rest_viol = _enter(tb, full, live)
            it += 1
        else:  # Event.LAST, Event.END
            break
    if bar is not None:
        bar.close()
    _leave(tb, full, lay, st)
    if tb.cold.bt.numel():  # the report needs them at the final weights, exact above 1
        tb.s_cold, read = cold_check(tb, full.w, 1.0)
        run.cold_reads += read
    # tables of cold blocks read one by one count as (a fraction of) passes
    n_pass = run.n_pass
    stored = tb.hot.bt.numel() + int(tb.cold_alive.sum())
    n_pass += math.ceil(run.cold_reads / stored) if run.cold_reads else 0
    return Outcome(
        l=full.l,
        s=full.s,
        lam_e=full.lam,
        history=history,
        iterations=len(history),
        inner_iterations=run.inner,
        passes=n_pass,
        status=status,
        message=message,
    )


def _segment(
    tb: Tables,
    lay: Layout,
    st: _Local,
    run: _Run,
    opts: LoopOptions,
    it: int,
    tail: bool,
    rest_viol: float,
    rest_obj: float,
    floor: float,
) -> tuple[Event, int, int]:
    """Outer iterations on the layout ``lay`` from iteration ``it`` (from its second half,
    the convergence checks, where ``tail``) until an :class:`Event`; returns it, the
    iteration it happened at and the last iteration recorded in ``run`` (-1: none). Per
    iteration: the subproblem, the per-step statistics and the judgement of every step
    (the first half), then the checks and the pass (the second)."""
    tol, max_iter, gtol, tau = opts.tol, opts.max_iter, opts.gtol, opts.tau
    steps, live = run.steps, run.live
    stats = _fused.step_stats if tb.fused else _step_stats
    advance = _fused.advance if tb.fused else _advance
    check_cold = bool(tb.cold.bt.numel())
    N = tb.N
    last = -1
    while True:
        if not tail:
            if it >= max_iter:
                return Event.END, it, last
            steps_l = st.steps
            Tl = lay.Tl
            lt, ns = _subproblem(tb, lay, st, steps.vprev, opts)
            st.lt = lt
            run.inner += ns
            viol_p, res_p, kl_p = stats(lay, st, lt, tau)
            viol = max(max(viol_p, default=-1.0), rest_viol, 0.0)
            obj = math.fsum(kl_p) + rest_obj
            res = max(res_p, default=0.0)
            if not all(math.isfinite(x) for x in res_p):
                res = math.nan
            run.rec[it] = (viol, res, ns, run.n_pass, int(live.sum()), Tl)
            run.rec_kl[it, :Tl] = kl_p
            last = it
            if not (math.isfinite(obj) and math.isfinite(res)):
                return Event.FAILED, it, last
            local = np.asarray(steps_l, dtype=np.int64)
            done = np.zeros(Tl, dtype=np.bool_)
            judge_steps(local, np.asarray(viol_p, dtype=np.float64),
                        np.asarray(res_p, dtype=np.float64), np.asarray(kl_p, dtype=np.float64),
                        steps.vprev, steps.stall, steps.stuck, done, tol, gtol, _GTOL_FLOOR,
                        _STALLED, _STALL)  # fmt: skip
            live[local[done]] = False
            run.since_check += 1
            if check_cold and (
                not live.any() or it == max_iter - 1 or run.since_check >= _CHECK_EVERY
            ):
                run.since_check = 0
                return Event.CHECK, it, last
        tail = False
        if not live.any():
            return Event.DONE, it, last
        if float(st.lam.max()) > _DIVERGE:
            return Event.DIVERGED, it, last
        if it == max_iter - 1:
            return Event.LAST, it, last
        Tl = lay.Tl
        advance(tb, lay, st, st.lt, [bool(live[t]) for t in st.steps], opts, floor)
        run.n_pass += 1
        n_live = int(live.sum())
        frozen = (Tl - n_live) * lay.gsrc.numel() // max(Tl, 1) * N  # entries (F S N)
        if n_live <= _SHRINK * Tl and frozen >= _SHRINK_MIN:
            return Event.SHRINK, it, last
        it += 1


def _step_stats(lay: Layout, st: _Local, lt: Tensor, tau: float) -> tuple[list, list, list]:
    """Per live step (lists over the local steps): the largest ``s - 1`` (``-1`` without
    constraints), the stationarity ``(1 + tau) sqrt(sum_i sum_n w_n (log w'_n - log
    w_n)^2)`` at the subproblem's solution ``lt = log w'``, and the KL ``sum_i sum_n w_n
    (log w_n - log v_n)`` (stationarity is relative to it where it is small)."""
    l_l, w_l, s_l, lv_l, Tl = st.l, st.w, st.s, st.lv, lay.Tl
    F = l_l.shape[0] // max(Tl, 1)
    dl = lt - l_l
    res_t = (1.0 + tau) * (w_l * dl * dl).sum(-1).view(F, Tl).sum(0).sqrt()  # (Tl,)
    viol_t = torch.full((Tl,), -1.0, dtype=l_l.dtype, device=l_l.device)
    if s_l.numel():
        viol_t = viol_t.scatter_reduce(0, lay.con_t, s_l - 1.0, "amax")
    kl_t = (w_l * (l_l - lv_l)).sum(-1).view(F, Tl).sum(0)
    viol_p, res_p, kl_p = torch.stack([viol_t, res_t, kl_t]).tolist()
    return viol_p, res_p, kl_p


def _subproblem(
    tb: Tables, lay: Layout, st: _Local, vprev: list[float], opts: LoopOptions
) -> tuple[Tensor, int]:
    """The linearised subproblem at the live steps' state ``st``, solved through its dual
    (warm-started from ``st.lam``, which takes the new multipliers): its solution ``log w'
    (F*Tl, N)`` and the Newton steps made. (With ``tb.fused``: its fused twin.)"""
    # per step: inexact while far from feasible, as accurate as needed close to it
    dual_tol = [max(_DUAL_REL * vprev[t], _DUAL_FLOOR * opts.tol) for t in st.steps]
    if tb.fused:
        return _fused.subproblem(tb, lay, st, dual_tol, opts)
    l_l, c_l, d_l, s_l, lam_l, lv_l = st.l, st.c, st.d, st.s, st.lam, st.lv
    Tl, E, N, tau = lay.Tl, lay.E, tb.N, opts.tau
    grid = s_l.new_zeros(Tl * E)
    r = 1.0 + lay.both * grid.index_copy(0, lay.flatpos, s_l)
    lam = grid.index_copy(0, lay.flatpos, lam_l)
    G = torch.cat([c_l, d_l, lay.cx, lay.mw, c_l.new_zeros(1, N)])[lay.gsrc]  # (F*Tl,S,N)
    dtol = torch.tensor(dual_tol, dtype=tb.wdt, device=tb.lv.device)
    base = lv_l + tau * l_l
    if E == 1:
        lt, lam, ns = dual_scalar(lay, G[:, 0], base, r, lam, tau, dtol, opts.max_newton)
    else:
        lt, lam, ns = dual_solve(lay, G, base, r, lam, tau, dtol, opts.max_newton)
    st.lam = lam[lay.flatpos]
    return lt, ns


def _advance(
    tb: Tables,
    lay: Layout,
    st: _Local,
    lt: Tensor,
    keep: list[bool],
    opts: LoopOptions,
    floor: float,
) -> None:
    """One step of the live steps' state ``st`` from its weights ``w`` towards the
    subproblem's solution ``w' = exp(lt)``: a pass at ``w'`` and along ``w' - w``, the
    model step combining ``w' - w`` with the previous step (``keep``: the local steps still
    live; the others stay), the fields by linearity. One pass over the tables."""
    l_l, w_l, c_l, d_l, s_l, lam_l, lv_l = st.l, st.w, st.c, st.d, st.s, st.lam, st.lv
    Tl, wdt, dev = lay.Tl, tb.wdt, tb.lv.device
    all_live = all(keep)
    live_l = None if all_live else torch.tensor(keep, dtype=torch.bool, device=dev)
    if not all_live:  # the steps done now stay as they are
        lt = torch.where(live_l[lay.rowstep].unsqueeze(-1), lt, l_l)
    wt_l = lt.exp()
    D1 = wt_l - w_l
    sweep = _fused.pass_local if tb.fused else pass_local
    if all_live:
        ct, dtt = sweep(tb, lay, torch.stack([wt_l, D1]))
    else:  # the blocks of the frozen steps keep their fields
        zc = torch.zeros_like(c_l)
        ct, dtt = sweep(
            tb,
            lay,
            torch.stack([wt_l, D1]),
            live_l[lay.bt],
            (torch.stack([c_l, zc], 1), torch.stack([d_l, zc], 1)),
        )
    c_new, Dc1, d_new, Dd1 = ct[:, 0], ct[:, 1], dtt[:, 0], dtt[:, 1]
    prev = st.prev
    if prev is not None:
        Dw = torch.stack([D1, prev[0]], 1)  # (F*Tl, 2, N)
        Dc = torch.stack([Dc1, prev[1]], 1)  # (nbl, 2, N)
    else:
        Dw, Dc = D1.unsqueeze(1), Dc1.unsqueeze(1)
    if opts.accelerate and prev is not None:  # (the first step has nothing to combine)
        u = model_step(tb, lay, w_l, l_l - lv_l, wt_l, c_l, s_l, lam_l, opts.rho, Dw, Dc)
    else:
        u = torch.zeros(Tl, Dw.shape[1], dtype=wdt, device=dev)
        u[:, 0] = 1.0
    if not all_live:
        u = u * live_l.unsqueeze(-1)  # frozen steps stay
    urow = u[lay.rowstep]  # (F*Tl, m)
    ublk = u[lay.bt]  # (nbl, m)
    # w + sum_k u_k D_k; its fields anchored on the fresh ones at w' = w + D_1
    step_w = torch.bmm(urow.unsqueeze(1), Dw).squeeze(1)
    c_next = c_new + (ublk[:, :1] - 1.0) * Dc1
    d_next = d_new + (ublk[:, :1] - 1.0) * Dd1
    if prev is not None:
        c_next = c_next + ublk[:, 1:] * prev[1]
        d_next = d_next + ublk[:, 1:] * prev[2]
    w_new = (w_l + step_w).clamp_min(0.0)
    st.prev = (step_w, c_next - c_l, d_next - d_l)
    st.w, st.l = w_new, torch.log(w_new).clamp_min(floor) + lay.dead
    st.c, st.d = c_next, d_next
    st.s = values_local(lay, w_new, c_next)


def _start(
    problem: CouplingProblem, tb: Tables, multipliers: Tensor | None
) -> tuple[_State, list[bool], list[float], int]:
    """The starting state: weights, fields, constraint values and multipliers; the steps
    to iterate; the violation per step; the passes made so far."""
    T = tb.T
    F = len(tb.free)
    wdt, dev = tb.wdt, tb.lv.device
    lv = tb.lv
    n_pass = tb.passes
    nh, nx = tb.hot.bt.numel(), tb.xt.numel()
    C = nh + nx + tb.wt.numel()
    # an agent without any constraint at a step keeps its reference there (its optimum);
    # steps without constraints and converged steps are left out of the iteration
    has_con = torch.zeros(T, dtype=torch.bool, device=dev)
    has_con[torch.cat([tb.hot.bt, tb.cold.bt, tb.xt, tb.wt])] = True
    has_row = torch.zeros(F * T, dtype=torch.bool, device=dev)
    has_row[torch.cat([tb.hot.bi, tb.hot.bj, tb.cold.bi, tb.cold.bj, tb.xi, tb.wi])] = True
    l = torch.where(has_row.unsqueeze(-1), tb.start, lv)
    w = l.exp()
    if tb.c0 is None:  # blocks joined the passes while building: fields at the start
        c, d = pass_all(tb, w.unsqueeze(0))
        c, d = c[:, 0], d[:, 0]
        n_pass += 1 if nh else 0
    else:  # they came with the tables (steps without constraints hold no block)
        c, d = tb.c0.contiguous(), tb.d0.contiguous()
    s = values(tb, w, c)
    lam_e = torch.zeros(C, dtype=wdt, device=dev)  # one multiplier per constraint
    if multipliers is not None:
        lam_e = _lam_from_al(problem, tb, multipliers, s)
    live = has_con.clone()
    con_t = torch.cat([tb.hot.bt, tb.xt, tb.wt])  # step of every constraint in the passes
    # a step whose blocks are all cold (below HOT of their bound at the start) and whose
    # weights start at the reference is solved: the reference is its optimum, feasible
    only_cold = has_con.clone()
    only_cold[con_t] = False
    if bool(only_cold.any()):
        at_ref = (l == lv).all(-1).view(F, T).all(0)
        live = live & ~(only_cold & at_ref)
    full = _State(l=l, w=w, c=c, d=d, s=s, lam=lam_e, prev=None)
    vprev_t = torch.full((T,), -1.0, dtype=wdt, device=dev)  # last violation, per step
    if C:
        vprev_t = vprev_t.scatter_reduce(0, con_t, s - 1.0, "amax")
    return full, live.tolist(), vprev_t.tolist(), n_pass


def _enter(
    tb: Tables, full: _State, live: list[bool]
) -> tuple[Layout, _Local, float, float]:
    """The layout of the ``live`` steps, the local copy of the state there, and the
    objective and largest violation of the other steps."""
    T, F, dev, lv = tb.T, len(tb.free), tb.lv.device, tb.lv
    lay = make_layout(tb, torch.tensor(live, dtype=torch.bool, device=dev))
    rows, blk, cons = lay.rows, lay.blk, lay.cons
    if tb.fused and COMPILED_LOOP:  # straight into the compiled run's buffers
        local, arrays = _fused.local_state(tb, lay, full)
        st = _Local(**local, steps=lay.steps.tolist(), arrays=arrays)
    else:
        prev = None
        if full.prev is not None:
            pw, pc, pd = full.prev
            prev = (pw.index_select(0, rows), pc.index_select(0, blk), pd.index_select(0, blk))
        st = _Local(
            l=full.l.index_select(0, rows),
            w=full.w.index_select(0, rows),
            c=full.c.index_select(0, blk),
            d=full.d.index_select(0, blk),
            s=full.s.index_select(0, cons),
            lam=full.lam.index_select(0, cons),
            prev=prev,
            lv=lv.index_select(0, rows),
            steps=lay.steps.tolist(),
        )
    # the objective and the violations of the steps outside the layout (none: 0 and -1)
    rest_obj, rest_viol = 0.0, -1.0
    if rows.numel() < T * F:
        out = torch.ones(T * F, dtype=torch.bool, device=dev).index_fill_(0, rows, False)
        out = torch.nonzero(out).squeeze(-1)
        kl = full.l.index_select(0, out).sub_(lv.index_select(0, out))
        rest_obj = float(kl.mul_(full.w.index_select(0, out)).sum())  # sum w (l - lv)
    if cons.numel() < full.s.numel():
        outc = torch.ones(full.s.numel(), dtype=torch.bool, device=dev).index_fill_(0, cons, False)
        outc = torch.nonzero(outc).squeeze(-1)
        rest_viol = float((full.s.index_select(0, outc) - 1.0).max())
    return lay, st, rest_obj, rest_viol


def _leave(tb: Tables, full: _State, lay: Layout, st: _Local) -> None:
    """Write the local state ``st`` of ``lay`` back into ``full`` (in place: the loop owns
    ``full``'s tensors; the previous step is 0 outside the layout)."""
    if tb.fused:  # (one kernel)
        _fused.leave_local(lay, full, st)
        return
    rows, blk, cons = lay.rows, lay.blk, lay.cons
    full.l.index_copy_(0, rows, st.l)
    full.w.index_copy_(0, rows, st.w)
    full.c.index_copy_(0, blk, st.c)
    full.d.index_copy_(0, blk, st.d)
    full.s.index_copy_(0, cons, st.s)
    full.lam.index_copy_(0, cons, st.lam)
    if st.prev is not None:
        if full.prev is None:
            full.prev = (torch.zeros_like(full.w), torch.zeros_like(full.c),
                         torch.zeros_like(full.d))  # fmt: skip
        else:
            for x in full.prev:
                x.zero_()
        for x, idx, y in zip(full.prev, (rows, blk, blk), st.prev, strict=True):
            x.index_copy_(0, idx, y)
    else:
        full.prev = None


def _take_cold(tb: Tables, full: _State, up: Tensor) -> int:
    """Move the cold blocks ``up`` into the passes: their multipliers start at 0, their
    fields at the current weights; returns the tables read."""
    wdt = tb.wdt
    n_old = tb.hot.bt.numel()
    promote(tb, up)
    n_new = tb.hot.bt.numel() - n_old
    lm = full.lam
    full.lam = torch.cat([lm[:n_old], lm.new_zeros(n_new), lm[n_old:]])
    # the fields of the new blocks (the others are up to date)
    Kn, hb = tb.hot.K[n_old:], tb.hot
    if tb.fused:
        new = SimpleNamespace(
            blk=torch.arange(n_old, n_old + n_new), bi=hb.bi[n_old:], bj=hb.bj[n_old:]
        )
        cn, dn = _fused.pass_local(tb, new, full.w.unsqueeze(0))
        cn, dn = cn[:, 0], dn[:, 0]
    else:
        Wk = full.w.to(tb.kdt)
        cn = torch.bmm(Wk[hb.bj[n_old:]].unsqueeze(1), Kn.transpose(1, 2)).squeeze(1)
        dn = torch.bmm(Wk[hb.bi[n_old:]].unsqueeze(1), Kn).squeeze(1)
    full.c = torch.cat([full.c, cn.to(wdt)])
    full.d = torch.cat([full.d, dn.to(wdt)])
    full.s = values(tb, full.w, full.c)
    full.prev = None
    return n_new


def _lam_from_al(problem: CouplingProblem, tb: Tables, multipliers: Tensor, s: Tensor) -> Tensor:
    """Multipliers in the augmented Lagrangian's layout and convention, one per constraint.

    The AL multiplier ``mu`` of ``log s <= 0`` enters stationarity as ``mu grad s / s``, so
    ``lam = mu / s`` (``s`` at the start, at least 0.1); walls share the convention."""
    T = tb.T
    P = len(problem.pairs)
    n_w = problem.A * T if problem.walls is not None else 0
    mu = multipliers.detach().to(dtype=tb.wdt, device=tb.lv.device).reshape(-1)
    if mu.numel() != P * T + n_w:
        raise ValueError(
            f"multipliers must hold {P * T + n_w} values (pairs x steps"
            f"{', then agents x steps' if n_w else ''}), got {mu.numel()}"
        )
    if not bool(torch.isfinite(mu).all()):
        raise ValueError("multipliers must be finite")
    mu = mu.clamp_min(0.0)
    pair_mu = mu[: P * T].reshape(P, T)
    parts = [pair_mu[tb.hot.bpair, tb.hot.bt], pair_mu[tb.xpair, tb.xt]]
    parts.append(mu[P * T :].reshape(problem.A, T)[tb.wagent, tb.wt] if n_w else mu[:0])
    lam_e = torch.cat(parts)
    nb = tb.hot.bt.numel() + tb.xt.numel()
    return lam_e / torch.cat([s[:nb].clamp_min(0.1), s.new_ones(s.numel() - nb)])
