r"""Moving particles: the coupled problem solved for the particles' positions and weights,
in 1-D and 2-D, per step or as plans that are motions.

Agent ``i``'s plan at step ``t`` is the kernel density ``p_i = sum_a w_a N(x_a, h_i^2 I)``
of ``N`` particles whose positions and weights are both free (``optimize=
"weights+positions"``). The problem,

.. math:: \min \sum_{i, t} KL(p_i^t \| \bar p_i^t) \quad \text{s.t.} \quad
          \langle p_i^t, p_j^t \rangle_\rho \le b_{ij}^t, \quad
          p_i^t(W) \le p_{wall}

(``<p, q>_rho = int int p(x) q(y) N(x - y; 0, rho^2 I)``, ``rho`` the collision width, 0
for the Dirac kernel; ``p(W)`` the mass inside the walls; with a
:class:`~ergodic_dso.problem.motion.Motion`, also the speed rows ``|m_i^t - m_i^{t-1}| <=
l_i`` of the weighted means and the rows at the interpolated sub-steps), is not convex.
Its unrestricted per-step optimum has the form ``p_i ∝ pbar_i exp(-sum_j lambda_ij (N_rho
* p_j) - kappa_i 1_W)``, which a kernel density only approaches (its holes are no sharper
than its kernel). :func:`solve_moving`:

1. **start**: the weights-only problem on the given particles, by the exact dual
   (:func:`~ergodic_dso.solvers.dual.solve_dual`; the steps alone). Its multipliers and
   weights choose the basin and the multipliers' scale. *Live* agent-steps: a free agent's
   steps in a pair whose constraint is active at the start (a positive multiplier, or an
   overlap within ``1e-3`` of the bound), whose wall mass is within ``1e-3`` of its bound,
   and every step where its given particles are not its prior itself (where they are, with
   nothing active, the start is the optimum, KL 0, and is kept); with a motion every step
   of every free agent (the steps are tied). Only the steps with a live agent are solved;
2. **on a grid** per step (:class:`~ergodic_dso.solvers._grids.StepGrids`: over the live
   agents' priors, every component plus or minus 6 deviations, and their particles, plus 6
   kernel widths; with a motion also every box before the step and the next one and the
   agent's position, cut to the square the agent can reach (:func:`_motion_box`); node
   spacing ``h / 4`` in 1-D, ``h / 2`` in 2-D, at most 4096 or 160 nodes per axis): each
   live agent's location density ``pi_i`` (point masses on the nodes; its plan ``p_i =
   G_h pi_i / dx^d``) starts at the tilted prior of the start and takes rounds of mirror
   descent on the Lagrangian of the problem restricted to kernel densities,

   .. math:: \log \pi_i \leftarrow \log \pi_i - G_{h_i} \log(p_i / \bar p_i) -
             \sum_j \lambda_{ij} C_{ij} - \kappa_i F_i - \sum_t \nu_t f_t
             + \text{const}, \qquad
             C_{ij} = G_{s_{ij}} \pi_j / dx^d,\ s_{ij}^2 = h_i^2 + h_j^2 + \rho^2

   (``C_ij`` the overlap's gradient in ``pi_i``, exact for a fixed partner; ``F_i`` each
   node's kernel mass inside the walls; ``f_t`` the speed row's field, below; step 1, the
   exact best response where the kernel is a delta: longer steps diverge). Each row's
   multiplier is the root that puts it, linearised at the current densities, on its bound,
   Gauss-Seidel over the rows, all steps at once (:func:`_tilt_round`): the pairs, the
   walls (:func:`_wall_roots`), then the speed rows (:func:`_speed_roots`: row ``t``
   linearised along its current step's direction ``u^t``, ``u^t . (m^t - m^{t-1}) <= l``,
   whose field is ``f_t = u^t . x / l`` on step ``t`` and its negative on step ``t - 1``;
   the even rows at once, then the odd ones). With a motion two more things hold the
   densities to motions: the nodes no particle can reach carry no mass (farther than ``(t
   + 1) l`` from the agent's position along paths out of the walls: :func:`_blocked`,
   Dijkstra on a grid), and the wall rows are also checked at the sub-steps with each
   step's density carried back rigidly along its mean's step (:func:`_substep_walls`).
   The rounds stop when the grid KL changes by less than ``tol`` in a round with every
   row within ``1e-3`` of its bound;
3. **particles**, per step (no motion): ``N`` weighted points that quantize ``pi_i``: from
   its quantiles (1-D: ``(k + 1/2) / N``; 2-D: the Knothe-Rosenblatt map of Hammersley
   points), ``_LLOYD`` Lloyd steps (each node's mass to its nearest particle, each
   particle to its cell's centre of mass), the weights the cells' masses; then ``polish``
   rounds of the same mirror descent on the weights (``log w_a -= (G_h log(p_i /
   pbar_i))(x_a) + sum_j lambda_ij (K_ij w_j)_a + kappa_i F_i(x_a)``, exact overlap kernels
   ``K_ij``), and last roots (:func:`_meet_bounds`) that tilt the weights until every exact
   overlap and wall mass meets its bound;
3'. **particles as motions** (with a motion, :func:`_motion_particles`): ``N``
   trajectories with one weight each. Step ``t``'s points are the images of the same
   Hammersley points under the Knothe-Rosenblatt map of ``pi_i^t``, at equal weights,
   reordered step by step by the assignment of least squared distance to the step before
   (:func:`_match`) and made to move at most ``l`` a step from the agent's position
   (:func:`_clip_steps`); their weights then solve the trajectory-weight problem on these
   particles (KL to the equal weights, every row of the problem: steps, sub-steps, walls;
   :func:`~ergodic_dso.solvers.trajectory.solve_trajectory_dual` to a relative violation
   of ``1e-3``). Shared weights are what makes the plan a motion: per-step weights let
   mass leave a particle at one step and reappear on another at the next, on the far side
   of a wall or a person, which no sub-step check of the particles' straight lines sees.
   The mean of such a mixture moves within the speed bound because every trajectory does.

The reported divergence is the KL of the returned kernel densities by quadrature on the
step's grid (exact kernel sums at the nodes), never a plug-in at the particles' centres,
which clustering fools. Measurements are in ``docs/design.md`` ("Moving particles") and
``benchmarks/README.md``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from ergodic_dso.distributions.components import Components, log_cross_kernel
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures._boxes import box_mass_iso
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.problem.motion import project_trajectories
from ergodic_dso.solvers._grids import StepGrids, hammersley, tiny
from ergodic_dso.solvers.dual import solve_dual
from ergodic_dso.solvers.result import SolveResult, Status, build_result

__all__ = ["problem_error", "solve_moving"]

_RATIO = {1: 4.0, 2: 2.0}  # kernel width / node spacing
_MAX_NODES = {1: 4096, 2: 160}  # nodes per axis
_REACH = 6.0  # grid margins, in prior deviations and kernel widths
_START_TOL = 1e-3  # tolerance of the weights-only start
_LLOYD = 10  # Lloyd steps of the placement
_FLOOR = 50.0  # smallest log-mass kept, below the largest
_GEODESIC_NODES = {1: 8192, 2: 400}  # nodes per axis of the grid of _geodesic, at most
_SHARED_TOL = 1e-3  # relative violation of the trajectory-weight solve (with a motion)


def problem_error(problem: CouplingProblem) -> str | None:
    """Why :func:`solve_moving` does not take ``problem`` (``None``: it does)."""
    if problem.motion is not None and problem.accel_agents():
        return "acceleration rows (motion.max_turn; the speed rows and sub-steps are taken)"
    if problem.aggregate or problem.smoothness != 0.0 or problem.divergence != "kl":
        return "an aggregated constraint, smoothness or a divergence other than kl"
    if problem.d not in (1, 2):
        return f"d = {problem.d} (the grids of the moving-particle solver are 1-D or 2-D)"
    if not any(m == "weights+positions" for m in problem.modes):
        return "no 'weights+positions' agent"
    for i, (m, q) in enumerate(zip(problem.modes, problem.init, strict=True)):
        if m not in ("weights+positions", "fixed") or not isinstance(q, ParticlePreference):
            return f"agent {i} is not a 'weights+positions' or fixed particle agent"
    return None


# -- small pieces ---------------------------------------------------------------------------


def _gauss(x: Tensor, y: Tensor, s2: Tensor) -> Tensor:
    """``N(x_a - y_b; 0, s2_t I)`` for ``x (T, M, d)``, ``y (T, N, d)``, ``s2 (T,)``:
    ``(T, M, N)``."""
    d = x.shape[-1]
    s2 = s2[:, None, None]
    return torch.exp(-0.5 * torch.cdist(x, y).square() / s2) / (2 * math.pi * s2) ** (d / 2)


def _kernel_sum(x: Tensor, y: Tensor, w: Tensor, s2: Tensor, chunk: int = 1 << 22) -> Tensor:
    """``sum_b w_b N(x_a - y_b; 0, s2_t I)`` for ``x (T, M, d)``, ``y (T, N, d)``, ``w (T,
    N)``: ``(T, M)``, in chunks of ``x`` of about ``chunk`` kernel entries."""
    T, M, _ = x.shape
    step = max(1, chunk // max(1, T * y.shape[1]))
    return torch.cat([(_gauss(x[:, a:a + step], y, s2) @ w[..., None])[..., 0]
                      for a in range(0, M, step)], 1)


def _root(gap: Callable[[Tensor], tuple[Tensor, Tensor | None]], need: Tensor, guess: Tensor,
          iters: int = 100, rtol: float = 1e-10) -> Tensor:
    """Per step, the ``lambda >= 0`` with ``gap(lambda) = 0`` for a ``gap`` that falls with
    ``lambda``; 0 where ``gap(0) <= 0`` or not ``need`` (``(T,)``). ``gap`` returns its
    value ``(T,)`` and its derivative (``None`` where it has none). Newton's steps from
    ``guess`` where a derivative is given, kept inside a bracket (expanding from ``guess``,
    bisected when a step leaves it); else the Illinois variant of regula falsi."""
    zero = torch.zeros_like(guess)
    g0, _ = gap(zero)
    need = need & (g0 > 0)
    if not bool(need.any()):
        return zero
    lo, glo = zero, g0
    hi = torch.full_like(guess, math.inf)
    ghi = torch.full_like(guess, -math.inf)
    x = torch.where(guess > 0, guess, zero)
    gx, dx = gap(x)
    newton = dx is not None
    side = torch.zeros_like(guess)
    for _ in range(iters):
        above = gx > 0  # the root is above x
        lo = torch.where(need & above, x, lo)
        glo = torch.where(need & above, gx, glo)
        hi = torch.where(need & ~above, x, hi)
        ghi = torch.where(need & ~above, gx, ghi)
        if newton:
            step = x - gx / dx.clamp_max(-tiny(dx))
        else:  # Illinois: halve the stale end's value when the same end moves twice
            glo = torch.where(~above & (side < 0), 0.5 * glo, glo)
            ghi = torch.where(above & (side > 0), 0.5 * ghi, ghi)
            side = torch.where(above, 1.0, -1.0).to(guess.dtype)
            step = hi - ghi * (hi - lo) / (ghi - glo).clamp_max(-tiny(glo))
        bad = ~((step > lo) & (step < hi))
        open_hi = torch.isinf(hi)
        fallback = torch.where(open_hi, torch.where(lo > 0, 4 * lo, torch.ones_like(lo)),
                               0.5 * (lo + hi))
        step = torch.where(bad, fallback, step)
        done = ~need | (~open_hi & (hi - lo <= rtol * hi)) | ((step - x).abs() <= rtol * x)
        x = torch.where(need, step, zero)
        if bool(done.all()):
            break
        if bool((lo > 1e30).any()):
            raise ValueError("an overlap bound cannot be met by tilting the weights")
        gx, dx = gap(x)
    return x


# -- the solver's state ---------------------------------------------------------------------


@dataclasses.dataclass
class _Setup:
    """What the rounds read and never change, on the steps solved (``steps``, the steps
    with a live agent; every per-step tensor here has one entry per step solved)."""

    problem: CouplingProblem
    steps: Tensor  # (S,) indices of the steps solved
    h: dict[int, Tensor]  # kernel widths per agent, (S,)
    s2: dict[tuple[int, int], Tensor]  # overlap kernel variances per pair, (S,)
    bound: dict[tuple[int, int], Tensor]  # (S,)
    live: dict[int, Tensor]  # (S,) bool per moved agent: the agent-steps moved
    moved: list[int]  # the free agents with a live step
    pairs: list[tuple[int, int]]  # the pairs with a moved agent
    grids: StepGrids
    log_prior: dict[int, Tensor]  # log pbar_i at the nodes, (S, M), moved agents
    fixed_field: dict[tuple[int, int], Tensor]  # (i, j): C_ij at the nodes, j not moved
    start: dict[int, Tensor] = dataclasses.field(default_factory=dict)  # (d,) every agent
    ell: dict[int, float] = dataclasses.field(default_factory=dict)  # longest step, rows'
    substeps: int = 0  # interpolated instants checked per interval (motion)
    cells: Tensor | None = None  # the walls' disjoint cells (R, 2, d), or None
    p_wall: float = 1.0  # the bound on a free agent's wall mass
    wall_field: dict[int, Tensor] = dataclasses.field(default_factory=dict)  # (S, M) nodes
    blocked: dict[int, Tensor] = dataclasses.field(default_factory=dict)  # (S, M) unreachable
    nodes: Tensor | None = None  # the grids' node coordinates (S, M, d)


@dataclasses.dataclass
class _Multipliers:
    """The rows' multipliers, in tilt units (a row's field times its multiplier is its term
    of the log-masses' update), on the steps solved, changed by the rounds."""

    lam: dict[tuple[int, int], Tensor]  # (S,) per pair: the overlaps
    nu: dict[int, Tensor] = dataclasses.field(default_factory=dict)  # (S,) speed rows
    kappa: dict[tuple[int, int], Tensor] = dataclasses.field(default_factory=dict)  # walls


def _weights_problem(problem: CouplingProblem) -> CouplingProblem:
    """The same problem with the particles' positions held: ``"weights"`` for every
    ``"weights+positions"`` agent."""
    return problem.with_modes(["fixed" if m == "fixed" else "weights" for m in problem.modes])


def _step_components(problem: CouplingProblem, i: int, steps: Tensor) -> Components:
    """Agent ``i``'s prior as per-step Gaussian mixtures, on ``steps`` only."""
    c = problem.priors[i].components()
    return Components(c.means[steps], c.log_weights[steps], c.cov[steps], c.kind)


def _log_density(c: Components, x: Tensor) -> Tensor:
    """``log sum_k w_k N(x; m_k, C_k)`` per step at ``x (S, M, d)``, ``(S, M)``."""
    pts = Components(x, x.new_zeros(x.shape[:-1]), x.new_zeros(x.shape[0], 1), "iso")
    centre = c.means.median(1, keepdim=True).values  # as Preference.log_prob expands it
    return torch.logsumexp(c.log_weights[:, None, :] + log_cross_kernel(pts, c, centre=centre),
                           -1)


def _box(c: Components, x: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """Per step, the box ``(S, d)`` holding a prior (every component's mean plus or minus
    ``_REACH`` deviations) and particles ``x (S, N, d)``, widened by ``_REACH`` kernel
    widths ``h (S,)``."""
    sd = torch.diagonal(c.full_cov(), dim1=-2, dim2=-1).sqrt().expand_as(c.means)
    keep = (c.log_weights > -30)[..., None]
    lo = torch.where(keep, c.means - _REACH * sd, math.inf).amin(1)
    hi = torch.where(keep, c.means + _REACH * sd, -math.inf).amax(1)
    lo = torch.minimum(lo, x.amin(1)) - _REACH * h[:, None]
    hi = torch.maximum(hi, x.amax(1)) + _REACH * h[:, None]
    return lo, hi


def _wall_mass(x: Tensor, h: Tensor, cells: Tensor) -> Tensor:
    """The mass of each kernel ``N(x_a, h_t^2 I)`` inside the walls' cells, ``(T, S)``, for
    ``x (T, S, d)``, ``h (T,)`` (positive: bandwidths, and their interpolations at
    sub-steps, which are)."""
    return box_mass_iso(x, h[:, None], cells).clamp(0.0, 1.0)


def _geodesic(points: Tensor, start: Tensor, cells: Tensor, spacing: float) -> Tensor:
    """The length of the shortest path from ``start (d,)`` to each of ``points (..., d)``
    that stays out of the walls' ``cells``, on a grid of ``spacing`` over the points' box
    (``_GEODESIC_NODES`` nodes per axis at most; 1-D: the two neighbours, 2-D: the eight,
    a diagonal only where both its sides are free; Dijkstra), divided by the grid metric's
    largest excess over the Euclidean one (1.0824 in 2-D), so that no point a path can
    reach is given a longer distance; ``inf`` where no free path leads (inside a wall)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    d = points.shape[-1]
    flat = points.reshape(-1, d)
    lo = torch.minimum(flat.amin(0), start)
    hi = torch.maximum(flat.amax(0), start)
    step = max(spacing, float((hi - lo).max()) / (_GEODESIC_NODES[d] - 1))
    shape = [int(math.ceil(float(v) / step)) + 1 for v in (hi - lo)]
    axes = [torch.arange(n, dtype=points.dtype) for n in shape]
    index = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d)
    coords = lo + index * step
    inside = ((coords[:, None, :] >= cells[:, 0]) & (coords[:, None, :] <= cells[:, 1]))
    free = ~inside.all(-1).any(-1)
    grid_free = free.reshape(shape).numpy()
    ids = np.arange(int(np.prod(shape))).reshape(shape)
    rows, cols, lengths = [], [], []
    offsets = [(1,)] if d == 1 else [(1, 0), (0, 1), (1, 1), (1, -1)]
    for off in offsets:
        src = tuple(slice(max(0, -o), n - max(0, o)) for o, n in zip(off, shape, strict=True))
        dst = tuple(slice(max(0, o), n - max(0, -o) if o < 0 else n) for o, n in
                    zip(off, shape, strict=True))
        ok = grid_free[src] & grid_free[dst]
        if d == 2 and off[0] and off[1]:  # no corner cutting
            ok &= grid_free[(src[0], dst[1])] & grid_free[(dst[0], src[1])]
        rows.append(ids[src][ok])
        cols.append(ids[dst][ok])
        lengths.append(np.full(int(ok.sum()), step * math.sqrt(sum(o * o for o in off))))
    graph = coo_matrix((np.concatenate(lengths), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(ids.size, ids.size))
    near = ((coords - start) ** 2).sum(-1) + torch.where(free, 0.0, math.inf)
    origin = int(near.argmin())
    dist = torch.as_tensor(dijkstra(graph, directed=False, indices=origin), dtype=points.dtype)
    dist = dist + float(near[origin]) ** 0.5
    k = torch.round((flat - lo) / step).long()
    for a in range(d):
        k[:, a] = k[:, a].clamp(0, shape[a] - 1)
    node = (k * torch.tensor([int(np.prod(shape[a + 1:])) for a in range(d)])).sum(-1)
    out = dist[node] / (1.0824 if d == 2 else 1.0) - step * math.sqrt(d)
    return out.clamp_min(0.0).reshape(points.shape[:-1])


def _blocked(setup: _Setup) -> dict[int, Tensor]:
    """With a motion, each moved agent's grid nodes no particle can reach ``(S, M)``: those
    farther than ``(t + 1) l`` from its position now, along paths out of the walls
    (:func:`_geodesic`; straight lines without walls). Their mass is held at 0."""
    out = {}
    nodes = setup.nodes
    for i, ell in setup.ell.items():
        if i not in setup.moved:
            continue
        start = setup.start[i]
        if setup.cells is None:
            dist = (nodes - start).norm(dim=-1)
        else:
            dist = _geodesic(nodes, start, setup.cells, float(setup.grids.spacing.min()))
        radius = ell * torch.arange(1, nodes.shape[0] + 1, dtype=nodes.dtype)
        blocked = dist > radius[:, None] * (1 + 1e-9)
        out[i] = blocked & ~blocked.all(-1, keepdim=True)  # (a step none reaches: unmasked)
    return out


def _motion_box(lo: Tensor, hi: Tensor, start: Tensor, ell: float, h: Tensor
                ) -> tuple[Tensor, Tensor]:
    """With a motion, the boxes ``(T, d)`` of the steps widened to every box before them
    and the next one, and to the agent's position now (a step's mass comes from there and
    goes toward its neighbours'), then cut to the square of half-side ``(t + 1) l`` around
    that position (no particle that moves at most ``l`` a step from there gets farther);
    both widened by ``_REACH`` kernel widths ``h (T,)``."""
    pad = _REACH * h[:, None]
    lo = torch.minimum(torch.cummin(torch.minimum(lo, torch.cat([lo[1:], lo[-1:]])), 0).values,
                       start - pad)
    hi = torch.maximum(torch.cummax(torch.maximum(hi, torch.cat([hi[1:], hi[-1:]])), 0).values,
                       start + pad)
    if math.isfinite(ell):
        reach = ell * torch.arange(1, lo.shape[0] + 1, dtype=lo.dtype)[:, None] + pad
        lo, hi = torch.maximum(lo, start - reach), torch.minimum(hi, start + reach)
    return lo, hi


def _at_prior(problem: CouplingProblem, i: int, weights: Tensor) -> Tensor:
    """Per step ``(T,)``: whether agent ``i``'s given particles with ``weights (T, N)`` are
    its prior itself (a particle prior with the same particles, weights and kernel): KL 0,
    the optimum where no constraint is active."""
    p, q = problem.priors[i], problem.init[i]
    if not isinstance(p, ParticlePreference) or p.particles.shape != q.particles.shape:
        return torch.zeros(problem.T, dtype=torch.bool)
    return ((p.particles == q.particles).flatten(1).all(-1)
            & (p.weights.to(weights.dtype) - weights).abs().le(1e-12).all(-1)
            & (p.bandwidth == q.bandwidth))


def _setup(problem: CouplingProblem, start: SolveResult
           ) -> tuple[_Setup, dict[tuple[int, int], Tensor], dict[int, Tensor]]:
    """The set-up, and on the steps solved the start's multipliers ``lambda_ij^t`` (tilt
    units, ``(S,)`` per pair) and every agent's weights ``(S, N)``.

    Live agent-steps: those of a free agent in a pair whose constraint is active at the
    start (a positive multiplier or an overlap within ``1e-3`` of the bound), and those
    whose start is not the prior itself (where the start, KL 0, is the optimum)."""
    T, dtype = problem.T, problem.dtype
    free = [i for i, m in enumerate(problem.modes) if m == "weights+positions"]
    rho2 = (problem.collision_width or 0.0) ** 2
    h = {i: q.bandwidth.to(dtype) for i, q in enumerate(problem.init)}
    s2 = {(i, j): h[i] ** 2 + h[j] ** 2 + rho2 for i, j in problem.pairs}
    bound = {(i, j): problem.bound(i, j) for i, j in problem.pairs}
    mult = start.multipliers[:len(problem.pairs) * T].reshape(len(problem.pairs), T)
    lam = {p: (mult[k] / bound[p]).clamp_min(0) for k, p in enumerate(problem.pairs)}
    weights = {i: q.weights.to(dtype) for i, q in enumerate(start.preferences)}
    motion = problem.motion
    if motion is None:
        live = {i: ~_at_prior(problem, i, weights[i]) for i in free}
    else:  # the steps of a motion are tied: every step of every free agent is solved
        live = {i: torch.ones(T, dtype=torch.bool) for i in free}
    cells = None if problem.walls is None else problem.walls.cells.to(dtype)
    if cells is not None:  # a step whose start is at (or above) its wall bound is live
        for i in free:
            mass = (weights[i] * _wall_mass(problem.init[i].particles.to(dtype), h[i],
                                            cells)).sum(-1)
            live[i] |= mass >= (1 - 1e-3) * problem.max_wall_mass
    for (i, j) in problem.pairs:
        x, y = problem.init[i].particles, problem.init[j].particles
        ov = (weights[i] * (_gauss(x, y, s2[(i, j)]) @ weights[j][..., None])[..., 0]).sum(-1)
        active = (lam[(i, j)] > 0) | (ov >= (1 - 1e-3) * bound[(i, j)])
        for a in (i, j):
            if a in live:
                live[a] |= active
    steps = torch.stack(list(live.values())).any(0).nonzero()[:, 0]
    moved = [i for i in free if bool(live[i][steps].any())]
    pairs = [p for p in problem.pairs if any(a in moved for a in p)]
    comps = {i: _step_components(problem, i, steps) for i in moved}
    lo = hi = None
    for i in moved:
        a, b = _box(comps[i], problem.init[i].particles[steps].to(dtype), h[i][steps])
        if motion is not None:
            a, b = _motion_box(a, b, motion.start[i].to(dtype), float(motion.max_step[i]),
                               h[i][steps])
        on = live[i][steps][:, None]
        a, b = torch.where(on, a, math.inf), torch.where(on, b, -math.inf)
        lo, hi = (a, b) if lo is None else (torch.minimum(lo, a), torch.maximum(hi, b))
    hmin = torch.stack([h[i][steps] for i in moved]).amin(0) if moved else None
    d = problem.d
    grids = StepGrids.covering(lo, hi, hmin / _RATIO[d], _MAX_NODES[d]) if moved else None
    nodes = grids.nodes() if moved else None
    log_prior = {i: _log_density(comps[i], nodes) for i in moved}
    fixed_field = {}
    for (i, j) in pairs:
        for a, b in ((i, j), (j, i)):
            if a in moved and b not in moved:
                fixed_field[(a, b)] = _kernel_sum(
                    nodes, problem.init[b].particles[steps].to(dtype), weights[b][steps],
                    s2[(i, j)][steps])
    setup = _Setup(problem, steps, {i: v[steps] for i, v in h.items()},
                   {p: v[steps] for p, v in s2.items()},
                   {p: v[steps] for p, v in bound.items()},
                   {i: live[i][steps] for i in moved}, moved, pairs, grids, log_prior,
                   fixed_field, nodes=nodes)
    if cells is not None and moved:
        setup.cells, setup.p_wall = cells, float(problem.max_wall_mass)
        setup.wall_field = {i: _wall_mass(nodes, setup.h[i], cells) for i in moved}
    if motion is not None:
        setup.start = {i: motion.start[i].to(dtype) for i in range(problem.A)}
        setup.ell = {i: float(motion.max_step[i]) for i in problem.speed_agents()}
        setup.substeps = motion.substeps
        if moved:
            setup.blocked = _blocked(setup)
    return setup, {p: v[steps] for p, v in lam.items()}, {i: v[steps] for i, v in
                                                           weights.items()}


def _mean_steps(setup: _Setup, i: int, log_mass: Tensor, pos: Tensor) -> Tensor:
    """The steps ``m^t - m^{t-1}`` ``(T, d)`` of agent ``i``'s means at the masses
    ``log_mass (T, S)`` at ``pos (T, S, d)``, step ``-1`` its position now."""
    m = (torch.exp(log_mass)[..., None] * pos).sum(1)
    return m - torch.cat([setup.start[i][None], m[:-1]])


def _speed_dirs(setup: _Setup, log_mass: dict[int, Tensor], pos: dict[int, Tensor]
                ) -> dict[int, Tensor]:
    """Per moved agent with a speed bound, the unit directions ``u^t (T, d)`` of its
    means' steps ``m^t - m^{t-1}`` at the masses ``log_mass[i] (T, S)`` at ``pos[i] (T, S,
    d)`` (step ``-1``: the agent's position now; 0 for a step of length 0)."""
    out = {}
    for i in setup.ell:
        if i in log_mass:
            step = _mean_steps(setup, i, log_mass[i], pos[i])
            norm = step.norm(dim=-1, keepdim=True)
            out[i] = torch.where(norm > 0, step / norm.clamp_min(tiny(norm)), 0.0)
    return out


def _speed_fields(x: Tensor, u: Tensor, ell: float) -> tuple[Tensor, Tensor]:
    """The fields ``f^t = u^t . x / l`` of the speed rows ``(T, S)`` on the masses of their
    own step, ``x[t]``, and of the step before, ``x[t - 1]`` (row 0: zeros)."""
    now = (x * u[:, None, :]).sum(-1) / ell
    before = (x[:-1] * u[1:, None, :]).sum(-1) / ell
    return now, torch.cat([torch.zeros_like(now[:1]), before])


def _add_speed_tilt(tilt: Tensor, nu: Tensor, now: Tensor, before: Tensor) -> Tensor:
    """``tilt (T, S)`` plus the speed rows' ``nu_t f^t`` on step ``t`` and ``- nu_t f^t``
    on step ``t - 1``."""
    back = (nu[1:, None] * before[1:])
    return tilt + nu[:, None] * now - torch.cat([back, torch.zeros_like(back[:1])])


def _speed_roots(setup: _Setup, base: dict[int, Tensor], tilt: dict[int, Tensor],
                 pos: dict[int, Tensor], dirs: dict[int, Tensor], nu: dict[int, Tensor]
                 ) -> None:
    """The speed rows' multipliers, Gauss-Seidel over the rows (the even rows at once, then
    the odd ones: rows ``t`` and ``t + 2`` share no step). Row ``t`` of agent ``i`` ties the
    means of steps ``t - 1`` and ``t`` (step ``-1``: the agent's position now); linearised
    along the direction ``u^t`` of the current step (:func:`_speed_dirs`) it reads ``u^t .
    (m^t - m^{t-1}) / l - 1 <= 0``, whose gradient in the masses is the field ``f^t = u^t .
    x / l`` (``+`` on step ``t``, ``-`` on step ``t - 1``). Its multiplier ``nu_t >= 0`` is
    the root that puts the tilted masses ``∝ exp(rest - nu f)`` (step ``t``) and ``∝
    exp(rest + nu f)`` (step ``t - 1``) on the row; 0 where the row holds untilted.
    ``base[i] - tilt[i]``: the log-masses before normalisation ``(T, S)``, ``tilt``
    holding ``nu``'s tilt (:func:`_add_speed_tilt`); updates ``tilt`` and ``nu`` in
    place."""
    for i, u in dirs.items():
        ell, x = setup.ell[i], pos[i]
        T = x.shape[0]
        now_all, before_all = _speed_fields(x, u, ell)
        fixed_all = (u * setup.start[i]).sum(-1) / ell
        for parity in (0, 1):
            rows = torch.arange(parity, T, 2, device=x.device)
            if rows.numel() == 0:
                continue
            prev = (rows - 1).clamp_min(0)
            has_prev = (rows >= 1)[:, None]
            f_now, f_prev = now_all[rows], before_all[rows]
            old = nu[i][rows]
            rest_now = base[i][rows] - tilt[i][rows] + old[:, None] * f_now
            rest_prev = base[i][prev] - tilt[i][prev] - old[:, None] * f_prev
            fixed = fixed_all[rows]

            def gap(v: Tensor, rest_now=rest_now, rest_prev=rest_prev, f_now=f_now,
                    f_prev=f_prev, has_prev=has_prev[:, 0], fixed=fixed
                    ) -> tuple[Tensor, Tensor]:
                a = torch.softmax(rest_now - v[:, None] * f_now, -1)
                b = torch.softmax(rest_prev + v[:, None] * f_prev, -1)
                mn, mp = (a * f_now).sum(-1), (b * f_prev).sum(-1)
                vn = ((a * f_now * f_now).sum(-1) - mn * mn).clamp_min(0)
                vp = ((b * f_prev * f_prev).sum(-1) - mp * mp).clamp_min(0)
                mp = torch.where(has_prev, mp, fixed)
                vp = torch.where(has_prev, vp, 0.0)
                return mn - mp - 1.0, -(vn + vp)

            new = _root(gap, u[rows].abs().sum(-1) > 0, old)
            change = (new - old)[:, None]
            t_now = tilt[i][rows] + change * f_now
            t_prev = tilt[i][prev] - torch.where(has_prev, change * f_prev, 0.0)
            tilt[i] = tilt[i].index_copy(0, prev, t_prev).index_copy(0, rows, t_now)
            nu[i] = nu[i].index_copy(0, rows, new)


def _wall_roots(setup: _Setup, base: dict[int, Tensor], tilt: dict[int, Tensor],
                walls: dict[tuple[int, int], Tensor], kappa: dict[tuple[int, int], Tensor]
                ) -> None:
    """The wall rows' multipliers, Gauss-Seidel over the rows, every step at once: row
    ``(i, r)`` (``r = 0`` the steps, ``r = 1..k`` the sub-steps of a motion) has the field
    ``f = walls[(i, r)] (T, S)``, the kernel mass inside the walls of each of agent ``i``'s
    masses, and ``kappa >= 0`` is the root that puts ``sum m f`` of the tilted masses ``∝
    exp(rest - kappa f)`` on ``p_wall``; 0 where the row holds untilted. Updates ``tilt``
    and ``kappa`` in place."""
    for key, f in walls.items():
        i = key[0]
        old = kappa[key]
        rest = base[i] - tilt[i] + old[:, None] * f

        def gap(v: Tensor, rest=rest, f=f) -> tuple[Tensor, Tensor]:
            m = torch.softmax(rest - v[:, None] * f, -1)
            mean = (m * f).sum(-1)
            var = ((m * f * f).sum(-1) - mean * mean).clamp_min(0)
            return mean / setup.p_wall - 1.0, -var / setup.p_wall

        new = _root(gap, setup.live[i], old)
        tilt[i] = tilt[i] + (new - old)[:, None] * f
        kappa[key] = new


def _wall_violation(setup: _Setup, log_mass: dict[int, Tensor],
                    walls: dict[tuple[int, int], Tensor]) -> float:
    """The largest relative excess of the wall rows ``walls`` (as in :func:`_wall_roots`)."""
    worst = 0.0
    for (i, _), f in walls.items():
        if i in log_mass:
            mass = (torch.exp(log_mass[i]) * f).sum(-1)
            worst = max(worst, float(mass.max()) / setup.p_wall - 1.0)
    return worst


def _substep_walls(setup: _Setup, log_pi: dict[int, Tensor]) -> dict[tuple[int, int], Tensor]:
    """With a motion, the grid's wall rows at the sub-steps: row ``(i, j + 1)`` is the wall
    mass at fraction ``s = (j + 1) / (k + 1)`` of the interval ending at step ``t`` of the
    density of step ``t`` carried back rigidly along its mean's step, ``pi_i^t(x + (1 - s)
    Delta^t)`` with ``Delta^t = m^t - m^{t-1}`` at the current densities, its kernel width
    interpolated (``(1 - s) h^{t-1} + s h^t``): the field ``f(x) = P_{N(x - (1 - s)
    Delta^t, h_s^2 I)}(W)`` at the nodes. The first interval (from a point, where every
    particle starts) is not checked here, unlike in the trajectory-weight solve and the
    Gaussian problem (:meth:`~ergodic_dso.CouplingProblem.first_interval_checked`)."""
    k = setup.substeps
    out: dict[tuple[int, int], Tensor] = {}
    if not (k and setup.start and setup.cells is not None):
        return out
    for i, lp in log_pi.items():
        delta = _mean_steps(setup, i, lp, setup.nodes)
        h = setup.h[i]
        h_prev = torch.cat([torch.zeros_like(h[:1]), h[:-1]])
        for j in range(k):
            s = (j + 1) / (k + 1)
            f = _wall_mass(setup.nodes - (1 - s) * delta[:, None, :],
                           (1 - s) * h_prev + s * h, setup.cells)
            f[0] = 0.0
            out[(i, j + 1)] = f
    return out


def _speed_violation(setup: _Setup, log_mass: dict[int, Tensor], pos: dict[int, Tensor]
                     ) -> float:
    """The largest relative excess ``|m^t - m^{t-1}| / l - 1`` of the moved agents' means
    (0 without motion)."""
    worst = 0.0
    for i, ell in setup.ell.items():
        if i in log_mass:
            step = _mean_steps(setup, i, log_mass[i], pos[i])
            worst = max(worst, float(step.norm(dim=-1).max()) / ell - 1.0)
    return worst


def _tilt_round(setup: _Setup, log_mass: dict[int, Tensor], grad: dict[int, Tensor],
                field: dict[tuple[int, int], Tensor], mult: _Multipliers,
                pos: dict[int, Tensor] | None = None, walls: dict[int, Tensor] | None = None
                ) -> dict[int, Tensor]:
    """One mirror-descent step on the moved agents' masses (nodes or particles):
    per pair (Gauss-Seidel) the multiplier ``lambda_ij^t`` that puts the overlap,
    linearised at the current masses, on the bound; with walls (``walls[i]``, the masses'
    kernel mass inside the walls ``(T, S_i)``) the multiplier ``kappa_i^t`` that puts the
    wall mass on its bound (:func:`_wall_roots`); with a motion (``pos[i]`` the masses'
    positions ``(T, S_i, d)``) the speed rows' (:func:`_speed_roots`); then ``log m_i <-
    log m_i - grad_i - sum_j lambda_ij field_ij - kappa_i walls_i - sum_t nu_t f_t``
    normalised. ``log_mass[i]``, ``grad[i]``: ``(T, S_i)``; ``field[(i, j)]``: ``(T,
    S_i)``, the overlap's gradient in ``m_i`` (``C_ij``). Updates ``mult`` in place;
    returns the new log-masses."""
    live = setup.live
    base = {i: log_mass[i] - grad[i] for i in log_mass}
    tilt = {i: torch.zeros_like(base[i]) for i in log_mass}
    lam, nu = mult.lam, mult.nu
    for (i, j), lij in lam.items():
        for a, b in ((i, j), (j, i)):
            if a in tilt:
                tilt[a] = tilt[a] + lij[:, None] * field[(a, b)]
    for (i, r), f in (walls or {}).items():
        tilt[i] = tilt[i] + mult.kappa.setdefault((i, r), torch.zeros_like(f[:, 0]))[:, None] * f
    dirs = _speed_dirs(setup, log_mass, pos) if pos is not None else {}
    for i, u in dirs.items():
        tilt[i] = _add_speed_tilt(tilt[i], nu[i], *_speed_fields(pos[i], u, setup.ell[i]))
    for p in setup.pairs:
        i, j = p
        sides = [(a, b) for a, b in ((i, j), (j, i)) if a in tilt]
        mass = {a: torch.exp(log_mass[a]) for a, _ in sides}
        a0, b0 = sides[0]
        ov = (mass[a0] * field[(a0, b0)]).sum(-1)
        rest = {a: base[a] - tilt[a] + lam[p][:, None] * field[(a, b)] for a, b in sides}
        linear = len(sides) == 2

        def gap(lmb: Tensor, rest=rest, sides=sides, ov=ov, linear=linear, p=p,
                mass=mass) -> Tensor:
            total = -ov if linear else torch.zeros_like(ov)
            slope = torch.zeros_like(ov)
            for a, b in sides:
                f = field[(a, b)]
                m = torch.softmax(rest[a] - lmb[:, None] * f, -1)
                mean = (m * f).sum(-1)
                var = (m * f * f).sum(-1) - mean * mean
                total = total + torch.where(live[a], mean, (mass[a] * f).sum(-1))
                slope = slope - torch.where(live[a], var.clamp_min(0), 0.0)
            return total - setup.bound[p], slope

        need = torch.zeros_like(ov, dtype=torch.bool)
        for a, _ in sides:
            need |= live[a]
        new = _root(gap, need, lam[p])
        for a, b in sides:
            tilt[a] = tilt[a] + (new - lam[p])[:, None] * field[(a, b)]
        lam[p] = new
    if walls:
        _wall_roots(setup, base, tilt, walls, mult.kappa)
    if dirs:
        _speed_roots(setup, base, tilt, pos, dirs, nu)
    out = {}
    for i in log_mass:
        step = _floored(torch.log_softmax(base[i] - tilt[i], -1))
        out[i] = torch.where(live[i][:, None], step, log_mass[i])
    return out


def _floored(log_mass: Tensor) -> Tensor:
    """``log m`` held at least ``_FLOOR`` below its largest entry per step (no mass
    reaches exactly 0, where mirror descent could never bring it back), normalised."""
    top = log_mass.amax(-1, keepdim=True)
    return torch.log_softmax(torch.maximum(log_mass, top - _FLOOR), -1)


def _masked(setup: _Setup, log_pi: dict[int, Tensor]) -> dict[int, Tensor]:
    """``log pi`` with no mass on the nodes no particle reaches (``setup.blocked``),
    normalised."""
    out = dict(log_pi)
    for i, b in setup.blocked.items():
        if i in out:
            out[i] = torch.log_softmax(out[i].masked_fill(b, -math.inf), -1)
    return out


def _grid_round(setup: _Setup, log_pi: dict[int, Tensor], mult: _Multipliers
                ) -> tuple[dict[int, Tensor], float, float]:
    """One round of mirror descent on the location densities: returns the new ``log pi``,
    the grid KL of the current ones (summed over the live agent-steps) and their largest
    relative overlap (or speed) violation."""
    g = setup.grids
    cell = g.cell[:, None]
    shape = (1, g.T, *g.shape)
    dens, grad, field = {}, {}, dict(setup.fixed_field)
    kl = 0.0
    for i, lp in log_pi.items():
        pi = torch.exp(lp)
        p = g.blur(pi.reshape(shape), setup.h[i][None]).reshape(g.T, -1) / cell
        log_ratio = torch.log(p.clamp_min(tiny(p))) - setup.log_prior[i]
        dens[i] = pi
        grad[i] = g.blur(log_ratio.reshape(shape), setup.h[i][None]).reshape(g.T, -1)
        kl += float(((p * log_ratio).sum(-1) * g.cell * setup.live[i]).sum())
    blurred: dict[tuple[int, int], Tensor] = {}
    worst = 0.0
    for (i, j) in setup.pairs:
        s = setup.s2[(i, j)].sqrt()
        for a, b in ((i, j), (j, i)):
            if a in log_pi and b in log_pi:
                key = (b, tuple(setup.s2[(i, j)].tolist()))
                if key not in blurred:
                    blurred[key] = g.blur(dens[b].reshape(shape), s[None]).reshape(g.T, -1)
                field[(a, b)] = blurred[key] / cell
        a = i if i in log_pi else j
        ov = (dens[a] * field[(a, j if a == i else i)]).sum(-1)
        steps = setup.live.get(i, torch.zeros_like(ov, dtype=torch.bool)) | setup.live.get(
            j, torch.zeros_like(ov, dtype=torch.bool))
        if bool(steps.any()):
            worst = max(worst, float((ov / setup.bound[(i, j)] - 1)[steps].max()))
    pos = dict.fromkeys(log_pi, setup.nodes) if setup.ell else None
    if pos is not None:
        worst = max(worst, _speed_violation(setup, log_pi, pos))
    walls = None
    if setup.cells is not None:
        walls = {(i, 0): f for i, f in setup.wall_field.items()}
        walls.update(_substep_walls(setup, log_pi))
    if walls:
        worst = max(worst, _wall_violation(setup, log_pi, walls))
    return _masked(setup, _tilt_round(setup, log_pi, grad, field, mult, pos, walls)), kl, worst


def _particle_fields(kernels: dict[tuple[int, int], Tensor], w: dict[int, Tensor]
                     ) -> dict[tuple[int, int], Tensor]:
    """``C_ij = K_ij w_j`` at agent ``i``'s particles for every pair (``kernels[(i, j)]``,
    ``(T, N_i, N_j)``), ``(T, N_i)``."""
    out = {}
    for (i, j), K in kernels.items():
        out[(i, j)] = (K @ w[j][..., None])[..., 0]
        out[(j, i)] = (K.transpose(1, 2) @ w[i][..., None])[..., 0]
    return out


def _particle_round(setup: _Setup, x: dict[int, Tensor], lw: dict[int, Tensor],
                    w_all: dict[int, Tensor], kernels: dict, mult: _Multipliers,
                    walls: dict[int, Tensor] | None) -> dict[int, Tensor]:
    """One round of mirror descent on the moved agents' weights (positions held;
    ``kernels``: the pairs' overlap kernels ``K_ij (T, N_i, N_j)``; ``walls``: the
    particles' wall masses ``(T, N_i)`` of :func:`_wall_fields`, or ``None``)."""
    g = setup.grids
    grad = {}
    for i in lw:
        h = setup.h[i]
        # Linear binning smooths by a triangle of variance dx^2 / 6 per axis: take it off
        # the kernel so the binned density is the kernel density to fourth order.
        hb = (h**2 - g.spacing**2 / 6).clamp_min(0.25 * h**2).sqrt()
        pi = g.bin(x[i][None], torch.exp(lw[i])[None])
        p = g.blur(pi, hb[None]).reshape(g.T, -1) / g.cell[:, None]
        log_ratio = torch.log(p.clamp_min(tiny(p))) - setup.log_prior[i]
        smooth = g.blur(log_ratio.reshape(1, g.T, *g.shape), h[None])
        grad[i] = g.read(smooth, x[i][None])[0]
    w = dict(w_all)
    w.update({i: torch.exp(v) for i, v in lw.items()})
    rows = None if walls is None else {(i, 0): walls[i] for i in lw}
    return _tilt_round(setup, lw, grad, _particle_fields(kernels, w), mult, None, rows)


def _wall_fields(setup: _Setup, x: dict[int, Tensor]) -> dict[int, Tensor]:
    """The moved agents' per-particle wall masses ``(S, N)`` at positions ``x``."""
    return {i: _wall_mass(x[i], setup.h[i], setup.cells) for i in setup.moved}


def _match(setup: _Setup, x: dict[int, Tensor]) -> None:
    """Reorder every moved agent's particles at step ``t`` to follow those of step ``t -
    1`` (``t = 1 .. T-1`` in turn): the one-to-one assignment of least total squared
    distance (:func:`scipy.optimize.linear_sum_assignment`), so that the straight lines of
    the sub-steps carry each particle to its counterpart (a discrete optimal transport
    between the two steps' particles, each counted once; they weigh alike, the weights come
    after). Updates ``x`` in place."""
    from scipy.optimize import linear_sum_assignment

    for i in setup.moved:
        xi = x[i].clone()
        for t in range(1, xi.shape[0]):
            cost = torch.cdist(xi[t - 1], xi[t]).square().cpu().double().numpy()
            xi[t] = xi[t][torch.as_tensor(linear_sum_assignment(cost)[1], device=xi.device)]
        x[i] = xi


def _clip_steps(setup: _Setup, x: dict[int, Tensor]) -> None:
    """Every moved agent's particles made motions from its position now: particle ``n``
    steps at most the agent's longest step ``l`` per step, ``y^t = y^{t-1} + clip(x^t -
    y^{t-1}, l)`` (:func:`~ergodic_dso.problem.motion.project_trajectories`), in the order
    :func:`_match` gave. Updates ``x`` in place."""
    for i, ell in setup.ell.items():
        if i in setup.moved:
            x[i] = project_trajectories(x[i], setup.start[i], ell)


def _meet_bounds(setup: _Setup, kernels: dict, w: dict[int, Tensor], lam: dict,
                 walls: dict[int, Tensor] | None = None, sweeps: int = 200) -> None:
    """Per row (Gauss-Seidel, until every row is within ``1e-9`` of its bound or ``sweeps``
    times): per pair, the tilt ``delta >= 0`` of both agents' weights where they are live,
    ``w_i ∝ w_i exp(-delta K_ij w_j)``, that puts the exact overlap on the bound where it is
    above (``lambda += delta``); per agent with walls (``walls[i]``, its particles' wall
    masses ``(S, N)``), the tilt ``w_i ∝ w_i exp(-kappa walls_i)`` that puts its wall mass on
    the bound where it is above. Updates ``w`` and ``lam`` in place."""
    for _ in range(sweeps):
        done = True
        for p, K in kernels.items():
            i, j = p
            off = torch.zeros_like(setup.bound[p], dtype=torch.bool)
            on = {a: setup.live.get(a, off)[:, None] for a in p}
            psi_i = torch.where(on[i], (K @ w[j][..., None])[..., 0], 0.0)
            psi_j = torch.where(on[j], (K.transpose(1, 2) @ w[i][..., None])[..., 0], 0.0)
            li, lj = torch.log(w[i]), torch.log(w[j])
            lb = torch.log(setup.bound[p])

            def excess(delta: Tensor, K=K, li=li, lj=lj, psi_i=psi_i, psi_j=psi_j, lb=lb
                       ) -> Tensor:
                a = torch.softmax(li - delta[:, None] * psi_i, -1)
                c = torch.softmax(lj - delta[:, None] * psi_j, -1)
                ov = (a[:, None, :] @ K @ c[:, :, None])[:, 0, 0]
                return torch.log(ov.clamp_min(tiny(ov))) - lb

            over = excess(torch.zeros_like(lb)) > 1e-9
            if not bool(over.any()):
                continue
            done = False
            delta = _root(lambda v, f=excess: (f(v) + 1e-10, None), over,
                          torch.zeros_like(lb))
            w[i] = torch.softmax(li - delta[:, None] * psi_i, -1)
            w[j] = torch.softmax(lj - delta[:, None] * psi_j, -1)
            lam[p] = lam[p] + delta
        for i, f in (walls or {}).items():
            if float(((w[i] * f).sum(-1) / setup.p_wall - 1).max()) <= 1e-9:
                continue
            done = False
            lw = torch.log(w[i])
            tilt = {i: torch.zeros_like(lw)}
            _wall_roots(setup, {i: lw}, tilt, {(i, 0): f * (1 + 1e-10)},
                        {(i, 0): torch.zeros_like(lw[:, 0])})
            w[i] = torch.softmax(lw - tilt[i], -1)
        if done:
            return


def _divergence(setup: _Setup, x: Tensor, w: Tensor, i: int) -> Tensor:
    """``KL(p_i || pbar_i)`` per step solved, ``(S,)``, of the kernel density ``p_i``
    itself, by quadrature on the step's grid (exact kernel sums at the nodes); 0 where the
    agent is not live (it is its prior there)."""
    g = setup.grids
    p = _kernel_sum(setup.nodes, x, w, setup.h[i] ** 2)
    log_ratio = torch.log(p.clamp_min(tiny(p))) - setup.log_prior[i]
    kl = (torch.where(p > 0, p * log_ratio, 0.0)).sum(-1) * g.cell
    return torch.where(setup.live[i], kl, 0.0)


def _start_densities(setup: _Setup, x: dict, lam: dict, weights: dict
                     ) -> dict[int, Tensor]:
    """The location densities ``log pi_i (S, M)`` the grid rounds start from: on the live
    steps the tilted prior of the start, ``pbar_i exp(-sum_j lambda_ij psi_ij)``, the
    partners' given particles ``x`` at the start's weights (binned, or a fixed partner's
    exact field); on the others the given particles (binned), which only their partners'
    fields read."""
    g = setup.grids
    log_pi = {}
    for i in setup.moved:
        logit = setup.log_prior[i] + g.cell.log()[:, None]
        for (a, b), lab in lam.items():
            if i in (a, b) and bool((lab > 0).any()):
                j = b if a == i else a
                field = setup.fixed_field.get((i, j))
                if field is None:  # a moved partner: binned, blurred by s_ij
                    field = g.blur(g.bin(x[j][None], weights[j][None]),
                                   setup.s2[(a, b)].sqrt()[None]).reshape(g.T, -1) / (
                                       g.cell[:, None])
                logit = logit - lab[:, None] * field
        held = g.bin(x[i][None], weights[i][None])
        held = torch.log(held.reshape(g.T, -1).clamp_min(tiny(held)))
        log_pi[i] = torch.where(setup.live[i][:, None], _floored(logit), held)
    return _masked(setup, log_pi)


def _grid_phase(setup: _Setup, log_pi: dict, mult: _Multipliers, max_iter: int,
                tol: float, history: list) -> tuple[dict[int, Tensor], bool]:
    """Up to ``max_iter`` grid rounds; stops when the grid KL changed by at most ``tol``
    (relative) with the overlaps within ``1e-3`` of their bounds (then ``True``)."""
    kl_prev = math.inf
    for k in range(max_iter):
        log_pi, kl, worst = _grid_round(setup, log_pi, mult)
        history.append({"phase": "grid", "round": k, "grid_kl": kl, "violation": worst})
        if abs(kl_prev - kl) <= tol * max(abs(kl), 1e-3) and worst <= 1e-3:
            return log_pi, True
        kl_prev = kl
    return log_pi, False


def _mapped(setup: _Setup, pi: Tensor, i: int) -> Tensor:
    """Agent ``i``'s ``N`` Hammersley points under the Knothe-Rosenblatt map of each step's
    grid density ``pi (S, M)`` (the quantiles ``(k + 1/2) / N`` in 1-D), ``(S, N, d)``."""
    g, problem = setup.grids, setup.problem
    u = hammersley(problem.init[i].N, problem.d, problem.dtype)
    return g.place(pi.reshape(1, g.T, *g.shape), u)[0]


def _place(setup: _Setup, log_pi: dict, x0: dict, weights: dict
           ) -> tuple[dict[int, Tensor], dict[int, Tensor]]:
    """Every agent's particles ``(S, N, d)`` and weights ``(S, N)``: the moved agents'
    quantize ``pi_i`` on their live steps (from its quantiles, ``_LLOYD`` Lloyd steps, the
    weights the cells' masses); the given particles ``x0`` and the start's weights
    elsewhere."""
    x, w = dict(x0), dict(weights)
    for i in setup.moved:
        pi = torch.exp(log_pi[i])
        placed, cells = setup.grids.quantize(pi, _mapped(setup, pi, i), _LLOYD)
        live = setup.live[i][:, None, None]
        x[i] = torch.where(live, placed, x[i])
        w[i] = torch.where(live[..., 0], cells, w[i])
    return x, w


def _polish(setup: _Setup, x: dict, w: dict, mult: _Multipliers, rounds: int,
            history: list) -> None:
    """``rounds`` of mirror descent on the moved agents' weights (with the walls), then
    the last roots (:func:`_meet_bounds`: the overlaps and wall masses). Updates ``w`` and
    ``mult`` in place."""
    kernels = {(i, j): _gauss(x[i], x[j], setup.s2[(i, j)]) for i, j in setup.pairs}
    walls = _wall_fields(setup, x) if setup.cells is not None else None
    lw = {i: torch.log(w[i]) for i in setup.moved}
    for k in range(rounds):
        lw = _particle_round(setup, x, lw, w, kernels, mult, walls)
        history.append({"phase": "polish", "round": k})
    w.update({i: torch.exp(v) for i, v in lw.items()})
    _meet_bounds(setup, kernels, w, mult.lam, walls)


def _motion_particles(setup: _Setup, log_pi: dict, x0: dict, weights: dict
                      ) -> tuple[dict[int, Tensor], dict[int, Tensor], SolveResult]:
    """With a motion: every moved agent's ``N`` particles as trajectories with one weight
    each. Step ``t``'s particles are the images of the same ``N`` Hammersley points under
    the Knothe-Rosenblatt map of ``pi_i^t`` (the quantiles in 1-D), at equal weights;
    reordered step by step to follow the step before (:func:`_match`) and made motions
    from the agent's position (:func:`_clip_steps`). The trajectories' weights then solve
    the trajectory-weight problem on these particles (the same bounds, walls and motion;
    KL to the equal weights; :func:`~ergodic_dso.solvers.trajectory.solve_trajectory_dual`):
    shared weights keep each plan a mixture of whole motions, so its mean moves within the
    speed bound and the sub-step checks see the mass that travels. Returns the particles
    and weights ``(T, N, d)``, ``(T, N)`` of every agent and the trajectory solve's
    result."""
    from ergodic_dso.solvers.trajectory import solve_trajectory_dual

    problem = setup.problem
    dtype = problem.dtype
    x, w = dict(x0), dict(weights)
    for i in setup.moved:
        x[i] = _mapped(setup, torch.exp(log_pi[i]), i)
    _match(setup, x)
    _clip_steps(setup, x)
    priors, init, modes = [], [], []
    for i, q in enumerate(problem.init):
        if i in setup.moved:
            placed = ParticlePreference(x[i], None, q.bandwidth.to(dtype), validate=False)
            priors.append(placed)  # the trajectory solve's reference: the equal weights
            init.append(placed)
            modes.append("trajectory-weights")
        else:
            priors.append(problem.priors[i])
            init.append(q)
            modes.append("fixed")
    shared = solve_trajectory_dual(
        dataclasses.replace(problem, priors=priors, init=init, optimize=modes, free=None),
        tol=_SHARED_TOL)
    for i in setup.moved:
        w[i] = shared.preferences[i].weights.to(dtype)
    return x, w, shared


def solve_moving(
    problem: CouplingProblem,
    max_iter: int = 200,
    tol: float = 1e-5,
    polish: int = 20,
) -> SolveResult:
    """Solve a particle problem for the particles' positions and weights (module doc): the
    weights-only start, at most ``max_iter`` rounds of mirror descent on the grids, then
    particles that quantize the grid densities with ``polish`` rounds on their weights and
    last roots (per step), or, with a motion, trajectories with one weight each solved by
    the trajectory-weight dual.

    Parameters
    ----------
    problem : CouplingProblem
        Particle agents in ``"weights+positions"`` (moved) or ``"fixed"`` mode, ``d`` 1 or
        2, walls and a motion (speed rows, sub-steps) allowed; no acceleration rows, no
        aggregate, no smoothness, the KL divergence (:func:`problem_error`). The moved
        agents' given particles are taken as samples of their priors (the start reweights
        them).
    max_iter : int
        Rounds of mirror descent on the grid, at most.
    tol : float
        The grid rounds stop when the grid KL changed by less than ``tol`` (relative) in a
        round with every row within ``1e-3`` (relative) of its bound; status
        ``"converged"`` when they stopped so (and, with a motion, the trajectory-weight
        solve converged), else ``"max_iterations"`` (or that solve's status).
    polish : int
        Rounds of mirror descent on the placed particles' weights (per step; not used with
        a motion).

    Returns
    -------
    SolveResult
        ``objective``: ``sum_{i,t} KL(p_i^t || pbar_i^t)`` by quadrature on the grids;
        ``multipliers (C,)`` in the problem's layout: the log-overlap rows' ``lambda_ij^t
        b_ij^t`` (pairs x steps; the start's on the steps not solved), the wall rows'
        ``kappa_i^t p_wall`` and the speed rows' ``nu / 2`` from the grid rounds, 0 for the
        sub-step rows; ``history``: one entry per grid round (``phase`` ``"grid"``,
        ``grid_kl`` summed over the live agent-steps, ``violation`` the largest relative
        excess of a row) and per polish round (``phase`` ``"polish"``), or the
        trajectory-weight solve (``phase`` ``"shared weights"``).

    Raises
    ------
    ValueError
        A problem the solver does not take (naming why), or bounds that fixed particles
        (or tilted weights) cannot meet.
    """
    why = problem_error(problem)
    if why is not None:
        raise ValueError(f"solve_moving does not take this problem: {why}")
    started = time.perf_counter()
    start = solve_dual(_weights_problem(problem).with_motion(None), tol=_START_TOL)
    setup, lam, weights = _setup(problem, start)
    steps, history, settled = setup.steps, [], True
    status = message = None
    x0 = {i: q.particles[steps].to(problem.dtype) for i, q in enumerate(problem.init)}
    x, w = dict(x0), dict(weights)
    zeros = torch.zeros(len(steps), dtype=problem.dtype)
    mult = _Multipliers(lam, {i: zeros.clone() for i in setup.ell if i in setup.moved},
                        {(i, 0): zeros.clone() for i in setup.wall_field})
    objective = 0.0
    if setup.moved:
        log_pi = _start_densities(setup, x0, lam, weights)
        log_pi, settled = _grid_phase(setup, log_pi, mult, max_iter, tol, history)
        if problem.motion is None:
            x, w = _place(setup, log_pi, x0, weights)
            _polish(setup, x, w, mult, polish, history)
        else:
            x, w, shared = _motion_particles(setup, log_pi, x0, weights)
            history.append({"phase": "shared weights", "status": str(shared.status),
                            "iterations": shared.iterations})
            if shared.status is not Status.CONVERGED:
                status, message = shared.status, f"the shared weights: {shared.message}"
        objective = sum(float(_divergence(setup, x[i], w[i], i).sum()) for i in setup.moved)
    # Back to every step: the steps not solved keep the given particles and the start.
    prefs = []
    for i, (q, r) in enumerate(zip(problem.init, start.preferences, strict=True)):
        if i not in setup.moved:
            prefs.append(r)
            continue
        xi = q.particles.to(problem.dtype).clone()
        lw = r.log_weights.to(problem.dtype).clone()
        xi[steps], lw[steps] = x[i], torch.log(w[i])
        prefs.append(ParticlePreference(xi.to(q.dtype), lw.to(q.dtype), q.bandwidth,
                                        normalize=True))
    P, T, dtype = len(problem.pairs), problem.T, problem.dtype
    pair_rows = start.multipliers[:P * T].to(dtype).reshape(P, T).clone()
    for k, p in enumerate(problem.pairs):
        pair_rows[k, steps] = lam[p] * setup.bound[p]
    rows = [pair_rows.flatten()]
    if problem.walls is not None:  # g = P(W) / p_wall - 1: kappa p_wall
        walls = start.multipliers[P * T:(P + problem.A) * T].to(dtype).reshape(-1, T).clone()
        for (i, r), k in mult.kappa.items():
            if r == 0:
                walls[i, steps] = k * setup.p_wall
        rows.append(walls.flatten())
    for name, n in problem.motion_rows():  # the speed rows' (g = |step|^2 / l^2 - 1: nu / 2)
        block = torch.zeros(n, T, dtype=dtype)
        if name == "speed":
            for k, i in enumerate(problem.speed_agents()):
                if i in mult.nu:
                    block[k, steps] = 0.5 * mult.nu[i]
        rows.append(block.flatten())
    mult = torch.cat(rows)
    return build_result(
        prefs, objective, problem.violation_report(prefs), mult,
        status=status or (Status.CONVERGED if settled else Status.MAX_ITERATIONS),
        started=started, history=history, iterations=len(history),
        message=message or ("" if settled else "the grid rounds did not settle"))
