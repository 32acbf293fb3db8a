"""Moving particles: the per-step coupled problem solved for the particles' positions and
weights, in 1-D and 2-D.

Agent ``i``'s plan at step ``t`` is the kernel density ``p_i = sum_a w_a N(x_a, h_i^2 I)``
of ``N`` particles whose positions and weights are both free (``optimize=
"weights+positions"``). The problem, per step,

.. math:: \\min \\sum_i KL(p_i \\| \\bar p_i) \\quad \\text{s.t.} \\quad
          \\langle p_i, p_j \\rangle_\\rho \\le b_{ij}

(``<p, q>_rho = int int p(x) q(y) N(x - y; 0, rho^2 I)``, ``rho`` the collision width, 0
for the Dirac kernel), is not convex. Its unrestricted optimum has the form ``p_i ∝ pbar_i
exp(-sum_j lambda_ij (N_rho * p_j))``, which a kernel density only approaches (its holes
are no sharper than its kernel). :func:`solve_moving`:

1. **start**: the weights-only problem on the given particles, by the exact dual
   (:func:`~ergodic_dso.solvers.dual.solve_dual`). Its multipliers and weights choose the
   basin and the multipliers' scale. *Live* agent-steps: a free agent's steps in a pair
   whose constraint is active at the start (a positive multiplier, or an overlap within
   ``1e-3`` of the bound), and every step where its given particles are not its prior
   itself (where they are, with nothing active, the start is the optimum, KL 0, and is
   kept). Only the steps with a live agent are solved;
2. **on a grid** per step (:class:`~ergodic_dso.solvers._grids.StepGrids`: over the live
   agents' priors, every component plus or minus 6 deviations, and their particles, plus 6
   kernel widths; node spacing ``h / 4`` in 1-D, ``h / 2`` in 2-D, at most 4096 or 160
   nodes per axis): each live agent's location density ``pi_i`` (point masses on the
   nodes; its plan ``p_i = G_h pi_i / dx^d``) starts at the tilted prior of the start and
   takes rounds of mirror descent on the Lagrangian of the problem restricted to kernel
   densities,

   .. math:: \\log \\pi_i \\leftarrow \\log \\pi_i - G_{h_i} \\log(p_i / \\bar p_i) -
             \\sum_j \\lambda_{ij} C_{ij} + \\text{const}, \\qquad
             C_{ij} = G_{s_{ij}} \\pi_j / dx^d,\\ s_{ij}^2 = h_i^2 + h_j^2 + \\rho^2

   (``C_ij`` the overlap's gradient in ``pi_i``, exact for a fixed partner; step 1, the
   exact best response where the kernel is a delta: longer steps diverge); per pair,
   Gauss-Seidel over the pairs and all steps at once, ``lambda_ij`` is the root that puts
   the overlap, linearised at the current densities, on the bound (:func:`_tilt_round`).
   The rounds stop when the grid KL changes by less than ``tol`` in a round with the
   overlaps within ``1e-3`` of their bounds;
3. **particles**: ``N`` weighted points that quantize ``pi_i``: from its quantiles (1-D:
   ``(k + 1/2) / N``; 2-D: the Knothe-Rosenblatt map of Hammersley points), ``_LLOYD``
   Lloyd steps (each node's mass to its nearest particle, each particle to its cell's
   centre of mass), the weights the cells' masses; then ``polish`` rounds of the same
   mirror descent on the weights (``log w_a -= (G_h log(p_i / pbar_i))(x_a) + sum_j
   lambda_ij (K_ij w_j)_a``, exact overlap kernels ``K_ij``), and a last root per pair
   (:func:`_meet_bounds`) that tilts both weights, ``w_i ∝ w_i exp(-delta K_ij w_j)``,
   until every exact overlap meets its bound.

The reported divergence is the KL of the returned kernel densities by quadrature on the
step's grid (exact kernel sums at the nodes), never a plug-in at the particles' centres,
which clustering fools. The steps are independent (no motion); measurements are in
``docs/design.md`` ("Moving particles") and ``benchmarks/README.md``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import torch
from torch import Tensor

from ergodic_dso.distributions.components import Components, log_cross_kernel
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers._grids import StepGrids, hammersley
from ergodic_dso.solvers.dual import solve_dual
from ergodic_dso.solvers.result import SolveResult, Status, build_result

__all__ = ["problem_error", "solve_moving"]

_RATIO = {1: 4.0, 2: 2.0}  # kernel width / node spacing
_MAX_NODES = {1: 4096, 2: 160}  # nodes per axis
_REACH = 6.0  # grid margins, in prior deviations and kernel widths
_START_TOL = 1e-3  # tolerance of the weights-only start
_LLOYD = 10  # Lloyd steps of the placement
_FLOOR = 50.0  # smallest log-mass kept, below the largest


def problem_error(problem: CouplingProblem) -> str | None:
    """Why :func:`solve_moving` does not take ``problem`` (``None``: it does)."""
    if problem.motion is not None:
        return "motion constraints"
    if problem.walls is not None:
        return "walls (not handled by the moving-particle solver)"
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
            step = x - gx / dx.clamp_max(-1e-300)
        else:  # Illinois: halve the stale end's value when the same end moves twice
            glo = torch.where(~above & (side < 0), 0.5 * glo, glo)
            ghi = torch.where(above & (side > 0), 0.5 * ghi, ghi)
            side = torch.where(above, 1.0, -1.0).to(guess.dtype)
            step = hi - ghi * (hi - lo) / (ghi - glo).clamp_max(-1e-300)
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


def _weights_problem(problem: CouplingProblem) -> CouplingProblem:
    """The same problem with the particles' positions held: ``"weights"`` for every
    ``"weights+positions"`` agent."""
    kwargs = {f.name: getattr(problem, f.name) for f in dataclasses.fields(problem) if f.init}
    kwargs["optimize"] = ["fixed" if m == "fixed" else "weights" for m in problem.modes]
    kwargs["free"] = None
    return CouplingProblem(**kwargs)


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
    mult = start.multipliers.reshape(len(problem.pairs), T)
    lam = {p: (mult[k] / bound[p]).clamp_min(0) for k, p in enumerate(problem.pairs)}
    weights = {i: q.weights.to(dtype) for i, q in enumerate(start.preferences)}
    live = {i: ~_at_prior(problem, i, weights[i]) for i in free}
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
                   fixed_field)
    return setup, {p: v[steps] for p, v in lam.items()}, {i: v[steps] for i, v in
                                                           weights.items()}


def _tilt_round(setup: _Setup, log_mass: dict[int, Tensor], grad: dict[int, Tensor],
                field: dict[tuple[int, int], Tensor], lam: dict[tuple[int, int], Tensor]
                ) -> dict[int, Tensor]:
    """One mirror-descent step on the moved agents' masses (nodes or particles):
    per pair (Gauss-Seidel) the multiplier ``lambda_ij^t`` that puts the overlap,
    linearised at the current masses, on the bound, then ``log m_i <- log m_i - grad_i -
    sum_j lambda_ij field_ij`` normalised. ``log_mass[i]``, ``grad[i]``: ``(T, S_i)``;
    ``field[(i, j)]``: ``(T, S_i)``, the overlap's gradient in ``m_i`` (``C_ij``).
    Updates ``lam`` in place; returns the new log-masses."""
    live = setup.live
    base = {i: log_mass[i] - grad[i] for i in log_mass}
    tilt = {i: torch.zeros_like(base[i]) for i in log_mass}
    for (i, j), lij in lam.items():
        for a, b in ((i, j), (j, i)):
            if a in tilt:
                tilt[a] = tilt[a] + lij[:, None] * field[(a, b)]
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


def _grid_round(setup: _Setup, log_pi: dict[int, Tensor], lam: dict
                ) -> tuple[dict[int, Tensor], float, float]:
    """One round of mirror descent on the location densities: returns the new ``log pi``,
    the grid KL of the current ones (summed over the live agent-steps) and their largest
    relative overlap violation."""
    g = setup.grids
    cell = g.cell[:, None]
    shape = (1, g.T, *g.shape)
    dens, grad, field = {}, {}, dict(setup.fixed_field)
    kl = 0.0
    for i, lp in log_pi.items():
        pi = torch.exp(lp)
        p = g.blur(pi.reshape(shape), setup.h[i][None]).reshape(g.T, -1) / cell
        log_ratio = torch.log(p.clamp_min(1e-300)) - setup.log_prior[i]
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
    return _tilt_round(setup, log_pi, grad, field, lam), kl, worst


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
                    w_all: dict[int, Tensor], kernels: dict, lam: dict) -> dict[int, Tensor]:
    """One round of mirror descent on the moved agents' weights (positions held;
    ``kernels``: the pairs' overlap kernels ``K_ij (T, N_i, N_j)``)."""
    g = setup.grids
    grad = {}
    for i in lw:
        h = setup.h[i]
        # Linear binning smooths by a triangle of variance dx^2 / 6 per axis: take it off
        # the kernel so the binned density is the kernel density to fourth order.
        hb = (h**2 - g.spacing**2 / 6).clamp_min(0.25 * h**2).sqrt()
        pi = g.bin(x[i][None], torch.exp(lw[i])[None])
        p = g.blur(pi, hb[None]).reshape(g.T, -1) / g.cell[:, None]
        log_ratio = torch.log(p.clamp_min(1e-300)) - setup.log_prior[i]
        smooth = g.blur(log_ratio.reshape(1, g.T, *g.shape), h[None])
        grad[i] = g.read(smooth, x[i][None])[0]
    w = dict(w_all)
    w.update({i: torch.exp(v) for i, v in lw.items()})
    return _tilt_round(setup, lw, grad, _particle_fields(kernels, w), lam)


def _meet_bounds(setup: _Setup, kernels: dict, w: dict[int, Tensor], lam: dict,
                 sweeps: int = 100) -> None:
    """Per pair (Gauss-Seidel, until every overlap is within ``1e-9`` of its bound or
    ``sweeps`` times), the tilt ``delta >= 0`` of both agents' weights where they are live,
    ``w_i ∝ w_i exp(-delta K_ij w_j)``, that puts the exact overlap on the bound where it is
    above; ``lambda += delta``. Updates ``w`` and ``lam`` in place."""
    for _ in range(sweeps):
        done = True
        for p in setup.pairs:
            i, j = p
            K = kernels[p]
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
                return torch.log(ov.clamp_min(1e-300)) - lb

            over = excess(torch.zeros_like(lb)) > 1e-9
            if not bool(over.any()):
                continue
            done = False
            delta = _root(lambda v, f=excess: (f(v) + 1e-10, None), over,
                          torch.zeros_like(lb))
            w[i] = torch.softmax(li - delta[:, None] * psi_i, -1)
            w[j] = torch.softmax(lj - delta[:, None] * psi_j, -1)
            lam[p] = lam[p] + delta
        if done:
            return


def _divergence(setup: _Setup, x: Tensor, w: Tensor, i: int) -> Tensor:
    """``KL(p_i || pbar_i)`` per step solved, ``(S,)``, of the kernel density ``p_i``
    itself, by quadrature on the step's grid (exact kernel sums at the nodes); 0 where the
    agent is not live (it is its prior there)."""
    g = setup.grids
    p = _kernel_sum(g.nodes(), x, w, setup.h[i] ** 2)
    log_ratio = torch.log(p.clamp_min(1e-300)) - setup.log_prior[i]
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
        held = torch.log(held.reshape(g.T, -1).clamp_min(1e-300))
        log_pi[i] = torch.where(setup.live[i][:, None], _floored(logit), held)
    return log_pi


def _grid_phase(setup: _Setup, log_pi: dict, lam: dict, max_iter: int, tol: float,
                history: list) -> tuple[dict[int, Tensor], bool]:
    """Up to ``max_iter`` grid rounds; stops when the grid KL changed by at most ``tol``
    (relative) with the overlaps within ``1e-3`` of their bounds (then ``True``)."""
    kl_prev = math.inf
    for k in range(max_iter):
        log_pi, kl, worst = _grid_round(setup, log_pi, lam)
        history.append({"phase": "grid", "round": k, "grid_kl": kl, "violation": worst})
        if abs(kl_prev - kl) <= tol * max(abs(kl), 1e-3) and worst <= 1e-3:
            return log_pi, True
        kl_prev = kl
    return log_pi, False


def _place(setup: _Setup, log_pi: dict, x0: dict, weights: dict
           ) -> tuple[dict[int, Tensor], dict[int, Tensor]]:
    """Every agent's particles ``(S, N, d)`` and weights ``(S, N)``: the moved agents'
    quantize ``pi_i`` on their live steps (from its quantiles, ``_LLOYD`` Lloyd steps, the
    weights the cells' masses); the given particles ``x0`` and the start's weights
    elsewhere."""
    problem, g = setup.problem, setup.grids
    dtype = problem.dtype
    x, w = dict(x0), dict(weights)
    for i in setup.moved:
        N = problem.init[i].N
        pi = torch.exp(log_pi[i])
        placed = g.place(pi.reshape(1, g.T, *g.shape), hammersley(N, problem.d, dtype))[0]
        placed, cells = g.quantize(pi, placed, _LLOYD)
        live = setup.live[i][:, None, None]
        x[i] = torch.where(live, placed, x[i])
        w[i] = torch.where(live[..., 0], cells, w[i])
    return x, w


def _polish(setup: _Setup, x: dict, w: dict, lam: dict, rounds: int, history: list) -> None:
    """``rounds`` of mirror descent on the moved agents' weights, then the last root per
    pair (:func:`_meet_bounds`). Updates ``w`` and ``lam`` in place."""
    kernels = {(i, j): _gauss(x[i], x[j], setup.s2[(i, j)]) for i, j in setup.pairs}
    lw = {i: torch.log(w[i]) for i in setup.moved}
    for k in range(rounds):
        lw = _particle_round(setup, x, lw, w, kernels, lam)
        history.append({"phase": "polish", "round": k})
    w.update({i: torch.exp(v) for i, v in lw.items()})
    _meet_bounds(setup, kernels, w, lam)


def solve_moving(
    problem: CouplingProblem,
    max_iter: int = 200,
    tol: float = 1e-5,
    polish: int = 20,
) -> SolveResult:
    """Solve a per-step particle problem for the particles' positions and weights (module
    doc): the weights-only start, at most ``max_iter`` rounds of mirror descent on the
    grids, particles that quantize the grid densities, ``polish`` rounds on their weights,
    a last root per pair.

    Parameters
    ----------
    problem : CouplingProblem
        Particle agents in ``"weights+positions"`` (moved) or ``"fixed"`` mode, ``d`` 1 or
        2, no motion, no walls, no aggregate, no smoothness, KL divergence
        (:func:`problem_error`). The moved agents' given particles are taken as samples of
        their priors (the start reweights them).
    max_iter : int
        Rounds of mirror descent on the grid, at most.
    tol : float
        The grid rounds stop when the grid KL changed by less than ``tol`` (relative) in a
        round with the overlaps within ``1e-3`` (relative) of their bounds; status
        ``"converged"`` when they stopped so, else ``"max_iterations"``.
    polish : int
        Rounds of mirror descent on the placed particles' weights.

    Returns
    -------
    SolveResult
        ``objective``: ``sum_{i,t} KL(p_i^t || pbar_i^t)`` by quadrature on the grids;
        ``multipliers (P * T,)``: the log-overlap constraints' multipliers, ``lambda_ij^t
        b_ij^t`` (pairs x steps; the start's on the steps not solved); ``history``: one
        entry per grid round (``phase`` ``"grid"``, ``grid_kl`` summed over the live
        agent-steps, ``violation`` the largest relative overlap excess) and per polish
        round (``phase`` ``"polish"``).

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
    start = solve_dual(_weights_problem(problem), tol=_START_TOL)
    setup, lam, weights = _setup(problem, start)
    steps, history, settled = setup.steps, [], True
    x0 = {i: q.particles[steps].to(problem.dtype) for i, q in enumerate(problem.init)}
    x, w = dict(x0), dict(weights)
    objective = 0.0
    if setup.moved:
        log_pi = _start_densities(setup, x0, lam, weights)
        log_pi, settled = _grid_phase(setup, log_pi, lam, max_iter, tol, history)
        x, w = _place(setup, log_pi, x0, weights)
        _polish(setup, x, w, lam, polish, history)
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
    mult = start.multipliers.to(problem.dtype).reshape(len(problem.pairs), problem.T).clone()
    for k, p in enumerate(problem.pairs):
        mult[k, steps] = lam[p] * setup.bound[p]
    return build_result(
        prefs, objective, problem.violation_report(prefs), mult.flatten(),
        status=Status.CONVERGED if settled else Status.MAX_ITERATIONS, started=started,
        history=history, iterations=len(history),
        message="" if settled else "the grid rounds did not settle")
