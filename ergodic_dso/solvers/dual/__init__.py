"""Exact-dual sequential convex programming for weights-only particle coupling problems.

``solve_dual(problem)`` solves a :class:`~ergodic_dso.CouplingProblem` whose agents are all
particle sets with fixed positions (``optimize`` ``"weights"`` or ``"fixed"``), with
per-step constraints and the importance-weight KL. Steps are independent; at step ``t``

.. math::

    \\min_{w_i \\in \\Delta_N} \\sum_{i\\ free} KL(w_i \\| v_i) \\quad \\text{s.t.} \\quad
    s_{ij} = w_i^\\top \\tilde K_{ij} w_j \\le 1, \\qquad s_i = w_i^\\top \\tilde m_i \\le 1,

with the bounds folded into the tables: ``tilde K_ij[n, m] = N(x_n - y_m; 0, (h_i^2 + h_j^2
+ rho^2) I) / b_ij`` and ``tilde m_i[n] = P(x in W | N(x_n, h_i^2 I)) / p_wall``.

**Algorithm.** A *pass* computes ``c = tilde K w_j`` and ``d = tilde K^T w_i`` for every
stored (pair, step) block in one batched product. At the current weights ``w`` the
bilinear constraints are linearised, ``w_i'.c + d.w_j' - s <= 1``, and the convex subproblem

.. math:: \\min_{w'} \\sum_i KL(w_i' \\| v_i) + \\tau\\, KL(w_i' \\| w_i)
          \\quad \\text{s.t. the linearised constraints}

is solved exactly through its dual. With ``g_{e,i}`` the gradient field of constraint ``e``
on agent ``i`` (``c``, ``d``, a fixed partner's ``tilde K w_j`` or ``tilde m_i``),

.. math:: \\log w_i'(\\lambda) = \\frac{\\log v_i + \\tau \\log w_i - \\sum_e \\lambda_e
          g_{e,i}}{1 + \\tau} - \\log Z_i(\\lambda), \\qquad
          D(\\lambda) = -(1 + \\tau) \\sum_i \\log Z_i(\\lambda) - \\sum_e \\lambda_e r_e

(``r_e = 1 + s_e`` for two free agents, 1 otherwise), a smooth concave function of the
``E`` multipliers of a step, maximised over ``lambda >= 0`` by projected Newton steps
batched over the steps: ``grad D = sum_i E_{w_i'}[g_{e,i}] - r_e`` and ``-hess D = sum_i
Cov_{w_i'}(g_{e,i}, g_{f,i}) / (1 + tau)``, no ``N^2`` work; the curvature is factorised on
the free constraints only (``lambda_e > 0`` or a positive gradient), shifted where rounding
leaves it indefinite, and replaced by its diagonal where the shifted one is still not
positive definite. One multiplier is shared by the two agents of a pair, so a fixed point
is a KKT point of the joint problem (not a Nash point of per-agent problems).

Where many agents meet, the Jacobian of this iteration has eigenvalues near ``+1`` (slow
progress along the constraints) and below ``-1`` (oscillation): the cross-curvature
``lambda K`` of the Lagrangian, which the linearisation drops. So the next weights are not
``w'`` itself but ``w + u_1 (w' - w) + u_2 p`` (``p`` the previous step) with ``u`` minimising,
per step, a quadratic model of the merit ``sum KL + sum_e lambda_e (s_e - 1) + rho / 2
sum_{e active} (s_e - 1)^2``; every overlap is an exact quadratic in ``u`` because ``K (w' -
w)`` comes from the pass at ``w'`` and ``K p`` from earlier passes, so the step costs no
extra pass (a conjugate-direction acceleration of the SCP steps).

Passes are bounded by memory traffic, so as few tables as possible are read, each once per
pass (both products on a chunk of tables while it sits in cache):

* exact pruning: weights are probability vectors, so ``s_ij <= max_nm tilde K_ij[n, m]``;
  a block whose entries are all at most 1 (by the bounding boxes of the two clouds) can
  never be violated and is not built; its reported violation, 0, is exact. Walls whose
  largest per-particle mass is at most ``p_wall`` likewise;
* blocks with a fixed partner are reduced to the vector ``tilde K w_j`` when built;
* blocks whose overlap at the start is below 0.9 of their bound (by a moment-matched
  Gaussian estimate, then exactly) are *cold*: built once to get their overlap and fields,
  then dropped. ``tilde K w_j <= rho_j tilde K w0_j`` entrywise with ``rho_j = max_m w_j,m /
  w0_j,m`` bounds their overlap without the table; a cold block is rebuilt only when that
  bound exceeds 0.95 (checked every few iterations) or 1 (at the end, for the report), and
  joins the passes if its overlap does;
* with the fused kernels, cold blocks are first bounded from grids, without their tables:
  each cloud is cut into the cells of a grid over its box, the kernel between two cells is
  at most ``C exp(-(g_x^2 + g_y^2) / (2 var))`` (``g`` the gaps between their columns' and
  rows' extents), so ``tilde K w_j <= C E_x M_j E_y^T`` at a particle's cell (``M`` the
  cells' masses); a block whose bound (inflated by 1e-3, far above the tables' rounding)
  stays below 0.9 keeps the bounds in place of its overlap and fields and is not built.
  The loop compares these only with thresholds and rebuilds a block whenever its bound
  exceeds one, so the iterates are those of every cold block built (to the bit:
  ``tests/solvers/test_fused.py``);
* a step is *frozen* once it meets ``tol`` and ``gtol``, and from the start if its blocks
  are all cold and its weights start at the reference (its optimum); passes, dual and model
  steps run on the live steps only (their layout is rebuilt when they fall to 0.6 of it
  and the frozen steps hold enough entries to pay for the rebuild).

**Fused CPU kernels.** Where numba is installed and the problem is on the CPU
(``backend="auto"``, the default; ``"torch"`` forces the tensor operations), the hot loops
run as numba kernels beside the torch functions they replace (``_fused``, ``_numba``): one
sweep per block computes its exponent from the augmented coordinates, a fast ``exp``
(relative error below 1.5e-7 in float32, 1e-15 in float64) and both products; one pass
reads each stored table once, row by row, for both products and both weight sets (and
prefetches the row a few rows ahead where the tables outgrow a cache); the
subproblem's dual (its Newton steps and line search), the outer step (pass, model step,
fields) and the per-step statistics are one kernel call each, so that a small problem is
not a few thousand tensor operations; and the outer iterations on a layout, with the
judgement of the steps and the checks of the cold blocks (bounds, and the blocks that may
exceed the promotion threshold rebuilt and evaluated exactly), are one compiled run that
calls those kernels (``_numba.run_segment``): Python sees the loop only where the layout
changes, cold blocks are promoted, or it ends.
``tests/solvers/test_fused.py`` holds the kernels to the torch path, and the compiled loop
to the Python loop on the same kernels (to the bit).

The package: ``_check`` (the problems taken), ``_kernels`` (building and scanning blocks;
the workspace), ``_tables`` (pruning and the tables of one solve), ``_passes`` (passes over
the tables, the layout of the live steps), ``_newton`` (the dual and the model step),
``_loop`` (the outer iteration), ``_judge`` (the judgement of its steps, which the compiled
loop compiles), ``_fused`` and ``_numba`` (the fused CPU twins of the hot
functions, and their numba kernels), ``_solver`` (:func:`solve_dual`).

The tables live in a reusable per-thread workspace (:func:`release_workspace` frees it):
on the CPU, fresh memory of tens of megabytes costs as much in page faults as building
the tables.

References: Boyd & Vandenberghe, *Convex Optimization* (2004), chapter 5 (Lagrange duality,
entropy); Bertsekas, *Projected Newton methods for optimization problems with simple
constraints*, SIAM J. Control Optim. 20 (1982); Nocedal & Wright, *Numerical
Optimization*, 2nd ed., chapters 5 (conjugate directions) and 18 (sequential quadratic
programming).
"""

from ergodic_dso.solvers.dual._check import problem_error
from ergodic_dso.solvers.dual._kernels import release_workspace
from ergodic_dso.solvers.dual._solver import compile_kernels, solve_dual

__all__ = ["compile_kernels", "problem_error", "release_workspace", "solve_dual"]
