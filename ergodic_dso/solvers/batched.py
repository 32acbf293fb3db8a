"""Plan many independent scenes with one solve.

``solve_batch(problems)`` merges ``S`` independent :class:`~ergodic_dso.CouplingProblem`
instances into one problem whose agents are all the scenes' agents and whose collision
pairs stay inside each scene (``pairs=``). The objective and the constraints are separable
over scenes,

.. math:: \\min_{P} \\sum_{s=1}^S \\sum_{i \\in s} \\sum_t D(P_i^t \\| \\bar P_i^t)
          \\quad \\text{s.t.} \\quad g_s(P_s) \\le 0 \\quad (s = 1..S),

so its optimum is the tuple of the scenes' optima. It is solved once (one L-BFGS loop, one
set of augmented Lagrangian outer iterations for the whole batch) and the result is split
back into one :class:`~ergodic_dso.SolveResult` per scene.

What the merge needs, and checks (``ValueError`` otherwise): every problem has the same
``T``, ``d``, dtype, device, divergence, smoothness, collision kernel width, trajectory wall
spread and walls (or none), and none uses the aggregated constraint (a single constraint
over all pairs is not separable by scene). Pair bounds may differ per scene (another
collision probability, other radii, a raw ``max_overlap``): the merged problem takes them as
an ``(A, A)`` ``max_overlap`` matrix, read from each scene with ``problem.bound(i, j)``.

Examples
--------
>>> results = solve_batch([problem_a, problem_b], tol=1e-3)  # doctest: +SKIP
>>> results[0].preferences, results[0].max_violation           # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ergodic_dso._validation import check_device, check_dtype
from ergodic_dso.distributions.components import log_cross_kernel
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.measures._support import same_support as _same_support
from ergodic_dso.problem.coupling import CouplingProblem, ProblemState
from ergodic_dso.solvers._front import solve
from ergodic_dso.solvers.result import SolveResult, Status, build_result, max_violation
from ergodic_dso.solvers.warm import init_for

__all__ = ["BatchLayout", "StackedProblem", "merge_problems", "solve_batch", "split_result"]

# Default of ``solve(method="al")``'s ``tol``, used to tell whether one scene's constraints
# are met when the batch as a whole did not converge.
_DEFAULT_TOL = 1e-4


@dataclass(frozen=True)
class BatchLayout:
    """Where each scene sits in the merged problem.

    Attributes
    ----------
    agent_offsets : list[int], first merged agent index of each scene
    constraint_index : list[Tensor]
        Per scene, a ``(C_s,)`` long tensor: for each of the scene's own constraint values
        (pairs x steps, then agents x steps, the layout of
        :meth:`CouplingProblem.constraint_values`), its index in the merged constraint
        vector, or ``-1`` where the merged problem has no such constraint (a pair of two
        fixed agents is a constraint of a scene without free agents only).
    """

    agent_offsets: list[int]
    constraint_index: list[Tensor]


# ------------------------------------------------------------------ stacked evaluation


class _Bilinear(torch.autograd.Function):
    """``w_i^T K w_j`` per batch element, ``(..., N) x (..., N, N) x (..., N) -> (...)``.

    Both products it needs, ``u = w_i^T K`` (the gradient in ``w_j``) and ``v = w_j^T K^T``
    (the gradient in ``w_i``), are row-vector products against contiguous matrices (``K``
    and a stored ``K^T``), the fastest layout of a batched matrix-vector product on the
    CPU; autograd through ``K @ w_j`` would need a product with the transposed view instead.
    First derivatives only.
    """

    @staticmethod
    def forward(ctx, wi: Tensor, wj: Tensor, K: Tensor, Kt: Tensor) -> Tensor:
        u = (wi.unsqueeze(-2) @ K).squeeze(-2)
        v = (wj.unsqueeze(-2) @ Kt).squeeze(-2)
        ctx.save_for_backward(u, v)
        return (u * wj).sum(-1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        u, v = ctx.saved_tensors
        g = grad.unsqueeze(-1)
        return g * v, g * u, None, None


class StackedProblem(CouplingProblem):
    """A :class:`CouplingProblem` that evaluates all agents and pairs at once.

    All-Gaussian problems are stacked by :class:`CouplingProblem` itself (see
    :meth:`CouplingProblem.evaluate`); this subclass adds the stacked evaluation of particle
    problems: the agents' log-weights as ``(A, T, N)`` and the pairs' fixed kernel matrices
    as ``(P, T, N, N)``, so that one evaluation of a merged batch is a fixed number of tensor
    operations. Same problem, same numbers (to round-off). The particle path applies when
    every agent is particles with ``"weights"`` or ``"fixed"``, all with the same ``N``, each
    free one on its reference's particles, ``divergence == "kl"`` and the constraints are per
    step (not aggregated); walls are added through the base class. Otherwise it is the base
    class's evaluation. ``stacked`` tells whether either stacked path is used.
    """

    def __post_init__(self) -> None:
        super().__post_init__()
        self._stack: dict | None = None
        self._stack_ready = False

    @property
    def stacked(self) -> bool:
        """Whether :meth:`evaluate` uses a stacked path (Gaussian or particles)."""
        if self.gaussian_stacked:
            return True
        if not self._stack_ready:
            self._stack = self._build_stack()
            self._stack_ready = True
        return self._stack is not None

    # -- set-up ----------------------------------------------------------------------
    def _build_stack(self) -> dict | None:
        if self.divergence != "kl" or self.aggregate or self.A == 0:
            return None
        init, modes = self.init, self.modes
        if not all(isinstance(q, ParticlePreference) for q in init):
            return None
        if any(m not in ("weights", "fixed") for m in modes):
            return None
        if len({q.N for q in init}) != 1:
            return None
        for i in self.free_agents:
            ref = self.references[i]
            if not (isinstance(ref, ParticlePreference) and _same_support(init[i], ref)):
                return None
        dev = self.device
        # Where each agent's log-weights sit in the variable list (CouplingProblem.variables).
        pos = {i: [k] for k, i in enumerate(self.free_agents)}
        free = torch.tensor(self.free_agents, dtype=torch.long, device=dev)
        st: dict = {"pos": pos, "free": free, "n_vars": len(self.free_agents)}
        if self.pairs:
            st["I"] = torch.tensor([i for i, _ in self.pairs], dtype=torch.long, device=dev)
            st["J"] = torch.tensor([j for _, j in self.pairs], dtype=torch.long, device=dev)
        # Constant parts (fixed agents) exactly as the base class builds them.
        with torch.no_grad():
            base = CouplingProblem.preferences(self, CouplingProblem.variables(self))
        st["lw0"] = torch.stack([q.log_weights.detach() for q in base])  # (A, T, N)
        if self.free_agents:
            st["lv"] = torch.stack(
                [self.references[i].log_weights.detach() for i in self.free_agents]
            )
        if self.pairs:
            extra = 0.0 if self.collision_width is None else self.collision_width**2
            Ks, cs = [], []
            for i, j in self.pairs:
                cached = self.particle_tables.kernels.get((i, j))
                if cached is None:
                    lk = log_cross_kernel(init[i].components(), init[j].components(), extra)
                    lk = lk.detach()
                    c = lk.flatten(1).amax(-1)
                    cached = (torch.exp(lk - c[:, None, None]), c)
                Ks.append(cached[0])
                cs.append(cached[1])
            st["K"] = torch.stack(Ks)  # (P, T, N, N)
            st["Kt"] = st["K"].transpose(-1, -2).contiguous()
            st["c"] = torch.stack(cs)  # (P, T)
            # the problem's particle tables hold views of the stack (kept for its methods)
            for p, (i, j) in enumerate(self.pairs):
                self.particle_tables.kernels[(i, j)] = (st["K"][p], st["c"][p])
        return st

    # -- evaluation ------------------------------------------------------------------
    def evaluate(self, variables: Sequence[Tensor]) -> ProblemState:
        if (
            self.gaussian_stacked
            or not self.stacked
            or len(variables) != self._stack["n_vars"]
        ):
            return super().evaluate(variables)
        obj, lo, prefs = self._evaluate_particles(variables)
        if self.smoothness > 0:
            mus = torch.stack([prefs[i].mean() for i in self.free_agents])
            if mus.shape[1] >= 3:
                acc = mus[:, 2:] - 2 * mus[:, 1:-1] + mus[:, :-2]
                obj = obj + self.smoothness * (acc * acc).sum()
        W = self.wall_masses(prefs) if self.walls is not None else None
        return ProblemState(obj, self.assemble_constraints(lo, W), prefs)

    def _evaluate_particles(self, variables):
        st = self._stack
        pos = st["pos"]
        free = self.free_agents
        if len(free) == self.A:
            LW = torch.stack([variables[pos[i][0]] for i in range(self.A)])
        else:
            LW = st["lw0"]
            if free:
                LW = LW.index_copy(0, st["free"], torch.stack([variables[pos[i][0]] for i in free]))
        LW = LW - torch.logsumexp(LW, -1, keepdim=True)
        W = LW.exp()
        obj = torch.zeros((), dtype=LW.dtype, device=LW.device)
        if free:
            # importance-weight KL to the reference weights, as divergences.kl "weights"
            Wf, LWf = W[st["free"]], LW[st["free"]]
            ratio = torch.where(Wf > 0, LWf - st["lv"], torch.zeros_like(Wf))
            obj = (Wf * ratio).sum()
        lo = None
        if self.pairs:
            inner = _Bilinear.apply(W[st["I"]], W[st["J"]], st["K"], st["Kt"])  # (P, T)
            lo = st["c"] + torch.log(inner.clamp_min(torch.finfo(inner.dtype).tiny))
        prefs = [
            q if m == "fixed" else ParticlePreference(q.particles, lw, q.bandwidth, validate=False)
            for q, m, lw in zip(self.init, self.modes, LW.unbind(0), strict=True)
        ]
        return obj, lo, prefs


# ------------------------------------------------------------------------------- merging


def _same_walls(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    ca = a.cells.detach().to("cpu", torch.float64)
    cb = b.cells.detach().to("cpu", torch.float64)
    return ca.shape == cb.shape and bool(torch.equal(ca, cb))


def _check_batch(problems: Sequence[CouplingProblem]) -> None:
    if len(problems) == 0:
        raise ValueError("problems must hold at least one CouplingProblem")
    for k, p in enumerate(problems):
        if not isinstance(p, CouplingProblem):
            raise ValueError(f"problems[{k}] must be a CouplingProblem, got {type(p).__name__}")
        if p.aggregate:
            raise ValueError(
                f"problems[{k}] uses the aggregated constraint, which sums over all pairs and "
                "is not separable by scene: solve it on its own"
            )
        if p.motion is not None:
            raise ValueError(
                f"problems[{k}] has motion constraints, which this batch does not merge: "
                "solve it on its own"
            )
    p0 = problems[0]
    for k, p in enumerate(problems[1:], start=1):
        for name, a, b in (
            ("(T, d)", (p.T, p.d), (p0.T, p0.d)),
            ("dtype", p.dtype, p0.dtype),
            ("device", p.device, p0.device),
            ("divergence", p.divergence, p0.divergence),
            ("smoothness", p.smoothness, p0.smoothness),
            ("collision_width", p.collision_width, p0.collision_width),
            ("trajectory_wall_std", p.trajectory_wall_std, p0.trajectory_wall_std),
        ):
            if a != b:
                raise ValueError(
                    f"problems[{k}] has {name} = {a}, but problems[0] has {b}: a batch needs "
                    "them equal"
                )
        if not _same_walls(p.walls, p0.walls):
            raise ValueError(
                f"problems[{k}] has other walls than problems[0] (or walls where the other has "
                "none): a batch needs the same walls for every scene"
            )
        if p.walls is not None and p.max_wall_mass != p0.max_wall_mass:
            raise ValueError(
                f"problems[{k}] has max_wall_mass = {p.max_wall_mass}, but problems[0] has "
                f"{p0.max_wall_mass}: a batch needs them equal"
            )


def merge_problems(
    problems: Sequence[CouplingProblem],
    init: Sequence[Sequence] | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    vectorize: bool = True,
) -> tuple[CouplingProblem, BatchLayout]:
    """One problem holding every scene's agents, with collision pairs inside scenes only.

    Parameters
    ----------
    problems : sequence of CouplingProblem, ``S`` scenes (see the module docstring for what
        they must share)
    init : sequence (S) of preference lists, optional
        Starting preferences per scene (default each scene's ``init``).
    dtype, device : optional
        Build the merged problem in this dtype / on this device (default the scenes').
    vectorize : bool
        Return a :class:`StackedProblem` (all agents evaluated at once; default) instead of
        a plain :class:`CouplingProblem`.

    Returns
    -------
    merged : CouplingProblem (or StackedProblem) with ``A = sum_s A_s`` agents
    layout : BatchLayout
    """
    _check_batch(problems)
    p0 = problems[0]
    dtype = p0.dtype if dtype is None else dtype
    device = p0.device if device is None else torch.device(device)
    A = sum(p.A for p in problems)
    priors, inits, modes, radii, pairs = [], [], [], [], []
    bounds = torch.ones(A, A, dtype=torch.float64)
    varying: dict[tuple[int, int], Tensor] = {}
    agent_offsets = []
    off = 0
    for s, p in enumerate(problems):
        agent_offsets.append(off)
        start = p.init if init is None or init[s] is None else init[s]
        priors += [q.to(dtype=dtype, device=device) for q in p.priors]
        inits += [q.to(dtype=dtype, device=device) for q in start]
        modes += list(p.modes)
        radii.append(p.radii.to(torch.float64))
        for i, j in p.pairs:
            b = p.bound(i, j).detach().to("cpu", torch.float64)
            key = (i + off, j + off)
            pairs.append(key)
            bounds[key] = bounds[key[::-1]] = b.max()
            if not bool((b == b[0]).all()):
                varying[key] = b
        off += p.A
    cls = StackedProblem if vectorize else CouplingProblem
    merged = cls(
        priors,
        init=inits,
        optimize=modes,
        radius=torch.cat(radii),
        max_overlap=bounds if pairs else None,
        walls=p0.walls,
        max_wall_mass=p0.max_wall_mass,
        divergence=p0.divergence,
        smoothness=p0.smoothness,
        collision_width=p0.collision_width,
        trajectory_wall_std=p0.trajectory_wall_std,
        pairs=pairs,
    )
    if varying:
        # Bounds that change over time: CouplingProblem takes an (A, A) matrix of one value
        # per pair, so the per-step bounds are written into its table of log bounds. (They
        # would not survive ``with_init``; solve_batch never calls solve with a warm start
        # for that reason, it builds the merged problem from the warm start instead.)
        log_bounds = merged.log_bounds
        if not isinstance(log_bounds, dict):
            raise ValueError("bounds that vary over time cannot be merged by this version")
        for key, b in varying.items():
            if key in log_bounds:
                log_bounds[key] = torch.log(b).to(dtype=merged.dtype, device=merged.device)
    layout = BatchLayout(agent_offsets, _constraint_index(problems, merged, agent_offsets))
    return merged, layout


def _constraint_index(
    problems: Sequence[CouplingProblem], merged: CouplingProblem, agent_offsets: list[int]
) -> list[Tensor]:
    """Merged index of every scene constraint value (see :class:`BatchLayout`)."""
    T = merged.T
    where = {pair: k for k, pair in enumerate(merged.pairs)}
    n_pair = len(merged.pairs) * T
    steps = torch.arange(T)
    out = []
    for p, off in zip(problems, agent_offsets, strict=True):
        rows = []
        for i, j in p.pairs:
            k = where.get((i + off, j + off))
            rows.append(steps + k * T if k is not None else torch.full((T,), -1))
        if p.walls is not None:
            rows += [n_pair + (a + off) * T + steps for a in range(p.A)]
        out.append(torch.cat(rows) if rows else torch.zeros(0, dtype=torch.long))
    return out


def _scene_multipliers(p: CouplingProblem, lam: Tensor, index: Tensor) -> Tensor:
    out = torch.zeros(index.numel(), dtype=lam.dtype, device=lam.device)
    ok = index >= 0
    out[ok.to(lam.device)] = lam[index[ok].to(lam.device)]
    return out.to(dtype=p.dtype, device=p.device)


def _merged_multipliers(
    merged: CouplingProblem, layout: BatchLayout, multipliers: Sequence[Tensor | None]
) -> Tensor | None:
    if all(m is None for m in multipliers):
        return None
    T = merged.T
    C = len(merged.pairs) * T + (merged.A * T if merged.walls is not None else 0)
    lam = torch.zeros(C, dtype=merged.dtype, device=merged.device)
    for m, index in zip(multipliers, layout.constraint_index, strict=True):
        if m is None or m.numel() != index.numel():
            continue
        m = m.detach().to(dtype=merged.dtype, device=merged.device)
        ok = index >= 0
        lam[index[ok].to(lam.device)] = m[ok.to(lam.device)]
    return lam


def _prime_cache(p: CouplingProblem, merged: CouplingProblem, offset: int) -> None:
    """Hand the merged problem's fixed-particle kernels and wall masses to a scene, so that
    its ``violation_report`` does not compute them again (same particles, dtype, device)."""
    if (merged.dtype, merged.device) != (p.dtype, p.device):
        return
    source, target = merged.particle_tables, p.particle_tables
    entries = [(("K", *pair), value, target.kernels) for pair, value in source.kernels.items()]
    entries += [(("wall", i), value, target.wall_masses) for i, value in source.wall_masses.items()]
    for key, value, table in entries:
        idx = [k - offset for k in key[1:]]
        if not all(isinstance(k, int) and 0 <= k < p.A for k in idx):
            continue
        if key[0] == "K" and tuple(idx) not in p.pairs:
            continue
        # The kernel was built from the merged init, which holds this scene's particles.
        same = all(merged.init[k + offset].__class__ is p.init[k].__class__ for k in idx) and all(
            not hasattr(p.init[k], "particles")
            or torch.equal(merged.init[k + offset].particles, p.init[k].particles)
            for k in idx
        )
        if same:
            table.setdefault(tuple(idx) if key[0] == "K" else idx[0], value)


def split_result(
    problems: Sequence[CouplingProblem],
    merged: CouplingProblem,
    layout: BatchLayout,
    result: SolveResult,
    tol: float = _DEFAULT_TOL,
) -> list[SolveResult]:
    """Per-scene results from the merged problem's result.

    Each scene gets its own preferences (in its dtype and on its device), objective,
    violations and ``max_violation`` (from ``problem.violation_report`` on the scene),
    multipliers and status. ``history``, ``iterations``, ``inner_iterations``,
    ``evaluations``, ``penalty`` and ``seconds`` are those of the whole batch.

    Status of a scene: the batch's, except that when the batch did not converge (or was
    infeasible) a scene whose own constraints are met within ``tol`` is
    ``"max_iterations"`` (met, but the joint solve did not settle), not ``"infeasible"``.
    """
    out = []
    for s, p in enumerate(problems):
        off = layout.agent_offsets[s]
        prefs = [
            q.detach().to(dtype=p.dtype, device=p.device)
            for q in result.preferences[off : off + p.A]
        ]
        _prime_cache(p, merged, off)
        with torch.no_grad():
            viol = p.violation_report(prefs)
            objective = float(p.evaluate(p.variables(prefs)).objective)
        maxv = max_violation(viol)
        status, message = result.status, result.message
        if status in (Status.INFEASIBLE, Status.MAX_ITERATIONS) and maxv <= tol:
            status = Status.MAX_ITERATIONS
            message = (
                f"this scene's constraints are met (max violation {maxv:.3g}); the batch "
                f"stopped with status {result.status.value!r}"
            )
        if result.multipliers.numel():
            lam = _scene_multipliers(p, result.multipliers, layout.constraint_index[s])
        else:
            lam = torch.zeros(0, dtype=p.dtype, device=p.device)
        scene = build_result(
            prefs,
            objective,
            viol,
            lam,
            status=status,
            seconds=result.seconds,
            penalty=result.penalty,
            history=list(result.history),
            iterations=result.iterations,
            inner_iterations=result.inner_iterations,
            evaluations=result.evaluations,
            message=message,
        )
        scene.method = result.method
        out.append(scene)
    return out


def solve_batch(
    problems: Sequence[CouplingProblem],
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
    vectorize: bool = True,
    **solve_options,
) -> list[SolveResult]:
    """Solve independent scenes at once; one :class:`SolveResult` per problem, in order.

    Parameters
    ----------
    problems : sequence of CouplingProblem
        ``S`` independent scenes (same ``T``, ``d``, dtype, divergence, walls; see the module
        docstring).
    dtype, device : optional
        Solve in this dtype / on this device (e.g. ``torch.float32`` for float64 scenes);
        the results are returned in each scene's own dtype and device, and their violations
        are evaluated there.
    vectorize : bool
        Evaluate the merged problem with :class:`StackedProblem` (default), one set of
        tensor operations for all scenes; ``False`` uses the plain per-agent loop.
    **solve_options
        Passed to :func:`~ergodic_dso.solve` (``method``, here ``"al"`` unless given,
        ``tol``, ``max_outer``, ...).
        ``warm_start`` and ``multipliers`` are per scene: sequences of length ``S`` whose
        entries are a :class:`SolveResult`, a list of preferences, or ``None``.
        ``method="ibr"`` solves the scenes one by one (its update runs over every agent
        pair, so it cannot take a merged problem).

    Returns
    -------
    list[SolveResult], one per scene. ``objective`` and ``max_violation`` are the scene's
    own; iteration counts and ``seconds`` are those of the whole batch.

    Raises
    ------
    ValueError
        An empty or inconsistent batch (mismatched ``T``, ``d``, dtype, walls, ...).
    """
    check_device("device", device)
    check_dtype("dtype", dtype)
    problems = list(problems)
    _check_batch(problems)
    S = len(problems)
    warm = solve_options.pop("warm_start", None)
    mults = solve_options.pop("multipliers", None)
    for name, value in (("warm_start", warm), ("multipliers", mults)):
        if value is not None and (isinstance(value, (SolveResult, Tensor)) or len(value) != S):
            raise ValueError(f"{name} must be a sequence with one entry per problem ({S})")
    warm = [None] * S if warm is None else list(warm)
    mults = [None] * S if mults is None else list(mults)
    method = solve_options.setdefault("method", "al")
    if method == "ibr":
        return [
            solve(p, warm_start=w, **solve_options) for p, w in zip(problems, warm, strict=True)
        ]
    t0 = time.perf_counter()
    init, lams = [], []
    for p, w, m in zip(problems, warm, mults, strict=True):
        prefs = w.preferences if isinstance(w, SolveResult) else w
        init.append(init_for(p, prefs) if prefs is not None else None)
        if m is None and isinstance(w, SolveResult):
            m = w.multipliers
        lams.append(m)
    merged, layout = merge_problems(
        problems, init=init, dtype=dtype, device=device, vectorize=vectorize
    )
    lam = _merged_multipliers(merged, layout, lams)
    result = solve(merged, multipliers=lam, **solve_options)
    tol = float(solve_options.get("tol", _DEFAULT_TOL))
    out = split_result(problems, merged, layout, result, tol)
    seconds = time.perf_counter() - t0
    for r in out:
        r.seconds = seconds
    return out
