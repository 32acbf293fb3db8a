"""The judgement of the outer loop's steps (:mod:`ergodic_dso.solvers.dual._loop`), written
once for the loop's Python body and its compiled run: :mod:`._numba` compiles
:func:`judge_steps`, the Python body calls it as it is (numba is optional). Plain loops
over arrays; ``min`` and ``max`` spelt out with Python's semantics (the first argument
unless the second is strictly beyond it), so that both give the same numbers."""

from __future__ import annotations

import math


def judge_steps(steps, viol, res, kl, vprev, stall, stuck, done, tol, gtol, gtol_floor, stalled,
                stall_max):  # fmt: skip
    """Which live steps are done: those within ``tol`` and their stationarity tolerance
    ``min(max(gtol sqrt(max(2 KL, 0)), gtol_floor gtol), gtol)``, and those stalled while
    violated for ``stall_max`` iterations (a violated step whose weights no longer move and
    whose violation keeps ``stalled`` of the last one cannot be repaired: its linearised
    constraints have no solution, the multipliers grow without bound), which are marked
    ``stuck``.

    Per local step ``j`` (step ``steps[j]``): its violation ``viol[j]``, stationarity
    ``res[j]`` and objective ``kl[j]``; the per-step records ``vprev, stall, stuck (T,)`` are
    updated and ``done[j]`` written."""
    floor = gtol_floor * gtol
    for j in range(steps.shape[0]):
        t = steps[j]
        v, rs = viol[j], res[j]
        a = 2.0 * kl[j]
        a = 0.0 if 0.0 > a else a
        gt = gtol * math.sqrt(a)
        gt = floor if floor > gt else gt
        gt = gtol if gtol < gt else gt
        if v > tol and rs <= gt and v >= stalled * vprev[t]:
            stall[t] += 1
        else:
            stall[t] = 0
        vprev[t] = v
        if stall[t] >= stall_max:
            stuck[t] = True
        done[j] = (v <= tol and rs <= gt) or stall[t] >= stall_max
