"""Moving particles: the per-step coupled problem solved by tilting and moving particles.

The per-step optimum of ``min sum_i KL(p_i || pbar_i)`` s.t. ``<p_i, p_j> <= b_ij`` has the
form

.. math:: p_i(x) \\propto \\bar p_i(x) \\exp(-\\phi_i(x)), \\qquad
          \\phi_i(x) = \\sum_{j \\sim i} \\lambda_{ij} \\sum_b w_{jb} N(x - y_{jb}; 0, s_{ij}^2 I)

with ``s_ij^2 = h_i^2 + h_j^2 + rho^2`` (the two kernels and the collision width: the overlap
of two kernel densities is ``sum_ab w_ia w_jb N(x_ia - y_jb; 0, s_ij^2 I)``) and one
multiplier ``lambda_ij >= 0`` per pair and step. :func:`solve_moving` runs, per step,
``max_iter`` rounds of:

1. the multipliers: per pair, the ``delta`` whose tilt ``w_i ∝ exp(-delta psi_ij)`` of both
   agents' current particles puts their overlap on the bound (Brent's method on the
   log-overlap), ``lambda += delta``;
2. the positions, every free agent from the same round's particles (Jacobi). 1-D: the
   target ``tau_i = pbar_i exp(-phi_i)`` with ``phi_i`` taken from the other agents' kernel
   densities (kernel ``h_j^2 + rho^2``), on a grid; Richardson-Lucy steps deblur it by the
   agent's own kernel (so the returned kernel density, not the location density,
   approaches ``tau_i``); the particles go a ``damping`` fraction of the way to its
   quantiles ``(k + 1/2) / N`` (a deterministic transport, no sampling noise). ``d > 1``:
   resampled by the weights and moved by random-walk Metropolis steps on
   ``pbar_i exp(-phi_i)``, seeded;

then a last root find tilts the final particles' weights so the overlaps meet the bounds.
The reported divergence is the KL of the returned kernel densities themselves (1-D:
quadrature; ``d > 1``: Monte Carlo from the kernel density), never the plug-in at the
particles' own centres, which clustering fools.
"""

from __future__ import annotations

import math
import time

import torch
from scipy import optimize
from torch import Tensor

from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.problem.coupling import CouplingProblem
from ergodic_dso.solvers.result import SolveResult, Status, build_result

__all__ = ["problem_error", "solve_moving"]

_GRID = 1024  # grid points of the 1-D quantile transport
_QUAD = 4096  # quadrature points of the 1-D divergence
_DRAWS = 16  # antithetic pairs of kernel draws per particle in the divergence estimate


def problem_error(problem: CouplingProblem) -> str | None:
    """Why :func:`solve_moving` does not take ``problem`` (``None``: it does)."""
    if problem.motion is not None:
        return "motion constraints"
    if problem.walls is not None:
        return "walls (not handled by the moving-particle solver)"
    if problem.aggregate or problem.smoothness != 0.0 or problem.divergence != "kl":
        return "an aggregated constraint, smoothness or a divergence other than kl"
    if not any(m == "weights+positions" for m in problem.modes):
        return "no 'weights+positions' agent"
    for i, (m, q) in enumerate(zip(problem.modes, problem.init, strict=True)):
        if m not in ("weights+positions", "fixed") or not isinstance(q, ParticlePreference):
            return f"agent {i} is not a 'weights+positions' or fixed particle agent"
    return None


def _kernel(x: Tensor, y: Tensor, s2: float) -> Tensor:
    """``N(x_a - y_b; 0, s2 I)`` for ``x (M, d)``, ``y (N, d)``: ``(M, N)``."""
    d = x.shape[-1]
    return torch.exp(-0.5 * torch.cdist(x, y).square() / s2) / (2 * math.pi * s2) ** (d / 2)


def _root_tilt(Kij: Tensor, wi: Tensor, wj: Tensor, psi_i: Tensor, psi_j: Tensor,
               bound: float, low: float) -> float:
    """The ``delta >= low`` with ``(w_i e^{-delta psi_i})^T K (w_j e^{-delta psi_j}) = b``
    (both tilts normalised; ``low`` where the bound holds there): Brent's method on the
    log-overlap over an expanding bracket."""
    lwi, lwj = torch.log(wi), torch.log(wj)

    def gap(delta: float) -> float:
        a = torch.softmax(lwi - delta * psi_i, 0)
        c = torch.softmax(lwj - delta * psi_j, 0)
        return math.log(max(float(a @ Kij @ c), 1e-300)) - math.log(bound)

    if gap(low) <= 0:  # the bound holds with no tilt left: the pair is inactive
        return low
    lo, hi = low, max(low, 0.0)
    step = 1.0 / max(float(psi_i.max()), float(psi_j.max()), 1e-300)
    while gap(hi) > 0:
        lo, hi = hi, hi + step
        step *= 2
        if step > 1e12:
            raise ValueError(f"the overlap bound {bound:g} cannot be met by tilting")
    return float(optimize.brentq(gap, lo, hi, xtol=1e-12, rtol=1e-10))


def _quantile_move(prior, t: int, x: Tensor, h: float, phi, deblur: int,
                   pi: Tensor | None) -> tuple[Tensor, Tensor]:
    """1-D: the quantiles ``(k + 1/2) / N`` of the location density ``pi`` whose kernel
    density ``pi * N(0, h^2)`` approaches ``tau = pbar exp(-phi)`` (``deblur``
    Richardson-Lucy steps ``pi <- pi (G * (tau / (G * pi)))`` on a grid of ``_GRID``
    points, from the last round's ``pi`` or ``tau``; ``deblur = 0``: ``pi = tau``).
    Returns the positions ``(N, 1)`` and ``pi (_GRID,)``."""
    N = x.shape[0]
    if isinstance(prior, ParticlePreference):
        px = prior.particles[t, :, 0]
        lo, hi = float(px.min()) - 8 * h, float(px.max()) + 8 * h
    else:
        m, s = float(prior.mean()[t, 0]), math.sqrt(float(prior.covariance()[t, 0, 0]))
        lo, hi = m - 9 * s, m + 9 * s
    g = torch.linspace(lo, hi, _GRID, dtype=x.dtype).unsqueeze(-1)
    logp = _step_log_prob(prior, t, g) - phi(g)
    tau = torch.exp(logp - logp.max())
    dens = tau if pi is None or not deblur else pi
    if deblur:
        dg = float(g[1, 0] - g[0, 0])
        half = min(int(math.ceil(6 * h / dg)), _GRID // 2)
        taps = torch.exp(-0.5 * (torch.arange(-half, half + 1, dtype=x.dtype) * dg / h) ** 2)
        taps = (taps / taps.sum()).reshape(1, 1, -1)

        def blur(v: Tensor) -> Tensor:
            return torch.nn.functional.conv1d(v.reshape(1, 1, -1), taps, padding=half)[0, 0]

        for _ in range(deblur):
            dens = dens * blur(tau / blur(dens).clamp_min(1e-300))
    cdf = torch.cat([dens.new_zeros(1), torch.cumsum(0.5 * (dens[1:] + dens[:-1]), 0)])
    cdf = cdf / cdf[-1]
    u = (torch.arange(N, dtype=x.dtype) + 0.5) / N
    k = torch.searchsorted(cdf, u).clamp(1, _GRID - 1)
    c0, c1 = cdf[k - 1], cdf[k]
    frac = (u - c0) / (c1 - c0).clamp_min(1e-300)
    q = g[k - 1, 0] + frac * (g[k, 0] - g[k - 1, 0])
    # Monotone transport: the sorted particles go to the sorted quantiles.
    out = torch.empty_like(x[:, 0])
    out[torch.argsort(x[:, 0])] = q
    return out.unsqueeze(-1), dens / dens.sum()


def _mh_move(prior, t: int, x: Tensor, w: Tensor, phi, gen: torch.Generator,
             steps: int = 10) -> Tensor:
    """``d > 1``: resample by ``w``, then ``steps`` random-walk Metropolis steps targeting
    ``pbar(x) exp(-phi(x))``, ``(N, d)``."""
    N, d = x.shape
    idx = torch.multinomial(w.float(), N, True, generator=gen)
    y = x[idx].clone()
    scale = 2.38 / math.sqrt(d) * 0.5 * y.std(0).clamp_min(1e-12)
    logp = _step_log_prob(prior, t, y) - phi(y)
    for _ in range(steps):
        z = y + scale * torch.randn(y.shape, generator=gen, dtype=y.dtype)
        logz = _step_log_prob(prior, t, z) - phi(z)
        accept = torch.log(torch.rand(N, generator=gen, dtype=y.dtype)) < logz - logp
        y = torch.where(accept[:, None], z, y)
        logp = torch.where(accept, logz, logp)
    return y


def _binned_kernel_sum(g: Tensor, y: Tensor, w: Tensor, s2: float) -> Tensor:
    """1-D: ``sum_b w_b N(g_k - y_b; 0, s2)`` on an even grid ``g (G, 1)``, ``(G,)``, by
    linear binning of ``y (N, 1)`` onto the grid and a discrete convolution (points off
    the grid are dropped: they are more than 8 prior deviations away)."""
    G, dg = g.shape[0], float(g[1, 0] - g[0, 0])
    u = (y[:, 0] - g[0, 0]) / dg
    k = torch.floor(u)
    frac = u - k
    k = k.long()
    bins = g.new_zeros(G + 1)
    inside = (k >= 0) & (k < G - 1)
    bins.index_add_(0, k[inside], w[inside] * (1 - frac[inside]))
    bins.index_add_(0, k[inside] + 1, w[inside] * frac[inside])
    s = math.sqrt(s2)
    half = min(int(math.ceil(6 * s / dg)), G - 1)
    offs = torch.arange(-half, half + 1, dtype=g.dtype) * dg
    taps = (torch.exp(-0.5 * offs.square() / s2) / math.sqrt(2 * math.pi * s2)).reshape(1, 1, -1)
    return torch.nn.functional.conv1d(bins[:G].reshape(1, 1, -1), taps, padding=half)[0, 0]


def _step_log_prob(prior, t: int, x: Tensor) -> Tensor:
    """``log pbar^t(x)`` at ``x (M, d)``, ``(M,)``."""
    full = x.unsqueeze(0).expand(prior.T, *x.shape)
    return prior.log_prob(full)[t]


class _Step:
    """The particles, weights and multipliers of one step, and their tilts."""

    def __init__(self, problem: CouplingProblem, t: int, deblur: int):
        self.problem, self.t = problem, t
        self.x = [q.particles[t].detach().clone() for q in problem.init]
        self.w = [q.weights[t].detach().clone() for q in problem.init]
        self.h = [float(q.bandwidth[t]) for q in problem.init]
        rho = problem.collision_width or 0.0
        self.s2 = {(i, j): self.h[i] ** 2 + self.h[j] ** 2 + rho**2 for i, j in problem.pairs}
        self.lam = {p: 0.0 for p in problem.pairs}
        self.deblur = deblur
        self.pi: list[Tensor | None] = [None] * problem.A  # 1-D location densities
        self.bound = {(i, j): float(problem.bound(i, j)[t]) for i, j in problem.pairs}

    def psi(self, i: int, j: int, y: Tensor, density: bool = False) -> Tensor:
        """``sum_b w_jb N(y - x_jb; 0, s^2 I)`` at ``y (M, d)``, ``(M,)``: ``s^2 = s_ij^2``
        (the potential of ``i``'s particle locations), with ``density`` ``s^2 = s_ij^2 -
        h_i^2`` (of ``i``'s kernel density)."""
        s2 = self.s2[(min(i, j), max(i, j))] - (self.h[i] ** 2 if density else 0.0)
        return _kernel(y, self.x[j], s2) @ self.w[j]

    def phi(self, i: int, density: bool = False, grid: bool = False):
        """The tilt potential ``phi_i(y) = sum_j lambda_ij psi_ij(y)`` of agent ``i`` (a
        function of ``y (M, d)``; with ``grid``, of an even 1-D grid, by binning)."""
        terms = [(j if a == i else a, lam) for (a, j), lam in self.lam.items() if i in (a, j)]

        def f(y: Tensor) -> Tensor:
            out = y.new_zeros(y.shape[0])
            for j, lam in terms:
                if lam <= 0:
                    continue
                if grid:
                    s2 = self.s2[(min(i, j), max(i, j))] - (self.h[i] ** 2 if density else 0.0)
                    out = out + lam * _binned_kernel_sum(y, self.x[j], self.w[j], s2)
                else:
                    out = out + lam * self.psi(i, j, y, density)
            return out
        return f

    def update_multipliers(self, reweight: bool) -> float:
        """Per pair, the tilt ``delta`` meeting the bound; ``lambda += delta``. With
        ``reweight`` the weights keep the tilt. Returns ``max |delta| / lambda``."""
        change = 0.0
        for (i, j), lam in self.lam.items():
            if self.problem.modes[i] == self.problem.modes[j] == "fixed":
                continue  # nothing to tilt: the pair's overlap is data
            K = _kernel(self.x[i], self.x[j], self.s2[(i, j)])
            free_i = float(self.problem.modes[i] != "fixed")
            free_j = float(self.problem.modes[j] != "fixed")
            psi_i, psi_j = K @ self.w[j] * free_i, K.T @ self.w[i] * free_j
            delta = _root_tilt(K, self.w[i], self.w[j], psi_i, psi_j, self.bound[(i, j)], -lam)
            self.lam[(i, j)] = lam + delta
            change = max(change, abs(delta) / max(lam + delta, 1e-300))
            if reweight:
                self.w[i] = torch.softmax(torch.log(self.w[i]) - delta * psi_i, 0)
                self.w[j] = torch.softmax(torch.log(self.w[j]) - delta * psi_j, 0)
        return change

    def move(self, gen: torch.Generator, damping: float) -> float:
        """Every free agent's particles toward its tilted target, all from the same
        round's particles (Jacobi: measured better than agent-after-agent on the 1-D
        problem), uniform weights after. Returns the largest move in kernel widths,
        ``max_a |x_a' - x_a| / h``."""
        new = list(self.x)
        for i, m in enumerate(self.problem.modes):
            if m == "fixed":
                continue
            prior = self.problem.priors[i]
            if self.x[i].shape[-1] == 1:
                phi = self.phi(i, density=self.deblur > 0, grid=True)
                target, self.pi[i] = _quantile_move(prior, self.t, self.x[i], self.h[i], phi,
                                                    self.deblur, self.pi[i])
                new[i] = (1 - damping) * self.x[i] + damping * target
            else:
                new[i] = _mh_move(prior, self.t, self.x[i], self.w[i], self.phi(i), gen)
        shift = 0.0
        for i, m in enumerate(self.problem.modes):
            if m != "fixed":
                shift = max(shift, float((new[i] - self.x[i]).norm(dim=-1).max()) / self.h[i])
                self.x[i] = new[i]
                self.w[i] = torch.full_like(self.w[i], 1.0 / self.w[i].numel())
        return shift

    def divergence(self, i: int, gen: torch.Generator) -> float:
        """``KL(p_i || pbar_i)`` of the kernel density ``p_i = sum_a w_a N(x_a, h^2 I)``
        itself (no plug-in at the particles' own centres). 1-D: the trapezoid rule on
        ``_QUAD`` points over ``[min x - 8 h, max x + 8 h]``; ``d > 1``: Monte Carlo from
        ``p_i``, stratified by particle, ``z_ak = x_a + h e_ak`` (``_DRAWS`` antithetic
        pairs per particle), ``sum_a w_a mean_k [log p_i(z_ak) - log pbar_i(z_ak)]``."""
        if self.problem.modes[i] == "fixed":
            return 0.0
        x, w, h = self.x[i], self.w[i], self.h[i]
        N, d = x.shape
        if d == 1:
            z = torch.linspace(float(x.min()) - 8 * h, float(x.max()) + 8 * h, _QUAD,
                               dtype=x.dtype).unsqueeze(-1)
        else:
            e = torch.randn((_DRAWS, N, d), generator=gen, dtype=x.dtype)
            z = (x + h * torch.cat([e, -e])).reshape(-1, d)  # (2 K N, d)
        log_p = torch.logsumexp(torch.log(w) + torch.log(
            _kernel(z, x, h * h).clamp_min(1e-300)), -1)
        gap = log_p - _step_log_prob(self.problem.priors[i], self.t, z)
        if d == 1:
            f = log_p.exp() * gap
            return float(torch.trapezoid(f, z[:, 0]))
        return float(gap.reshape(-1, N).mean(0) @ w)


def solve_moving(
    problem: CouplingProblem,
    max_iter: int = 24,
    tol: float = 1e-2,
    damping: float = 0.5,
    seed: int = 0,
    deblur: int = 5,
) -> SolveResult:
    """Solve a per-step particle problem by tilting and moving particles (module doc).

    Parameters
    ----------
    problem : CouplingProblem
        Particle agents in ``"weights+positions"`` (moved) or ``"fixed"`` mode, no motion,
        no walls, no aggregate, no smoothness, KL divergence (:func:`problem_error`).
    max_iter : int
        Multiplier-and-move rounds per step (all run: the deblurred positions keep
        sharpening slowly, so no stopping rule on the moves is used).
    tol : float
        Status ``"converged"`` when every multiplier changed by less than ``tol``
        (relative) in the last round, else ``"max_iterations"``.
    damping : float
        Fraction of the way to the tilted target's quantiles moved per round (1-D).
    seed : int
        Seed of the ``torch.Generator`` behind every random draw.

    Returns
    -------
    SolveResult
        ``objective``: the tilt estimate of ``sum_{i,t} KL``; ``multipliers (P * T,)``: the
        multipliers of the log-overlap constraints, ``lambda_ij^t b_ij^t`` (pairs x steps).
    """
    why = problem_error(problem)
    if why is not None:
        raise ValueError(f"solve_moving does not take this problem: {why}")
    started = time.perf_counter()
    gen = torch.Generator().manual_seed(seed)
    steps, history, settled = [], [], True
    for t in range(problem.T):
        step = _Step(problem, t, deblur)
        change = shift = math.inf
        for k in range(max_iter):
            change = step.update_multipliers(reweight=False)
            shift = step.move(gen, damping)
            history.append({"step": t, "round": k, "multiplier_change": change,
                            "max_move": shift})
        # The last round's relative multiplier change decides the status.
        settled &= change < tol
        step.update_multipliers(reweight=True)
        steps.append(step)
    objective = sum(s.divergence(i, gen) for s in steps for i in range(problem.A))
    prefs = []
    for i, q in enumerate(problem.init):
        x = torch.stack([s.x[i] for s in steps]).to(q.dtype)
        lw = torch.log(torch.stack([s.w[i] for s in steps])).to(q.dtype)
        prefs.append(ParticlePreference(x, lw, q.bandwidth, normalize=True))
    mult = torch.tensor([[s.lam[p] * s.bound[p] for s in steps] for p in problem.pairs],
                        dtype=problem.dtype).flatten()
    return build_result(
        prefs, objective, problem.violation_report(prefs), mult,
        status=Status.CONVERGED if settled else Status.MAX_ITERATIONS, started=started,
        history=history, iterations=len(history),
        message="" if settled else "multipliers did not settle")
