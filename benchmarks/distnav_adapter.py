"""Adapter around the published DistNav optimiser (PyPI ``distnav==0.0.1``) for benchmarks.

DistNav (Sun, Baldini, Trautman, Murphey, "Move Beyond Trajectories: Distribution Space
Coupling for Crowd Navigation", RSS 2021) is called here as a library; none of its code is
copied. See ``benchmarks/NOTES_distnav.md`` for what it computes. In short:

* every agent ``a`` has ``N`` trajectory samples ``x_{a,i}`` of ``T`` planar points, drawn
  from its prior preference; one weight per *whole trajectory sample* (shape ``(A, N)``,
  not per time step);
* a user-supplied numba function gives the pairwise collision score of two trajectories;
  ``distnav.prepare()`` tabulates it for all ``(A N)^2`` pairs once;
* ``distnav.optimize(thred, max_iter, return_log)`` runs Gauss-Seidel sweeps over agents of
  the multiplicative update (weights kept at mean 1 per agent)

  .. math:: w_{a,i} \\leftarrow w_{a,i}\\,
            \\exp\\Big(-\\tfrac1N \\sum_{b \\ne a} \\sum_j K_{ab}[i,j]\\, w_{b,j}\\Big),
            \\qquad w_a \\leftarrow N\\, w_a / \\textstyle\\sum_i w_{a,i},

  stopping before a sweep when its diagonal objective is below ``thred`` or after
  ``max_iter`` sweeps. With ``thred = 0`` it runs exactly ``max_iter`` sweeps.

Shapes used here: ``particles`` is ``(A, N, T, 2)`` float64 (agent, sample, time, xy);
returned weights are ``(A, N)`` probabilities (each row sums to 1).

The collision score the benchmark passes to DistNav (and that :func:`distnav_collision_cost`
reproduces in numpy) is, with width ``s`` (a standard deviation, metres), height ``h``,
``d_t = |x_{a,i}(t) - x_{b,j}(t)|``:

.. math:: K_{ab}[i,j] = \\max_t\\; c(s, h)\\, \\exp\\!\\big(-d_t^2 / (2 s^2)\\big)

with ``c = h / sqrt(2 pi s^2)`` (``normalisation="distnav"``: the authors' own ``interact``
function in MurpheyLab/DistNav-ETH-Evaluation, ``a = s^2``), ``h / (2 pi s^2)``
(``"gaussian2d"``, equal to ``kernels.gaussian`` with ``cov = s^2``) or ``h``
(``"none"``). ``reduction`` may also be ``"sum"`` or ``"mean"`` over time instead of the
authors' ``"max"``.
"""

from __future__ import annotations

import contextlib
import io
import math
import time
from functools import cache
from typing import Any

import numpy as np

REDUCTIONS = ("max", "sum", "mean")
NORMALISATIONS = ("distnav", "gaussian2d", "none")

# Kernels whose numba specialisation of DistNav's jitted functions has been compiled.
_WARM: set[tuple[float, float, str, str]] = set()


# ----------------------------------------------------------------------------- the kernel


def kernel_constant(collision_width: float, height: float = 1.0, normalisation: str = "distnav"):
    """Prefactor ``c`` of the per-step kernel ``c exp(-d^2 / (2 s^2))``."""
    if collision_width <= 0:
        raise ValueError(f"collision_width must be positive, got {collision_width}")
    var = float(collision_width) ** 2
    if normalisation == "distnav":
        return float(height) / math.sqrt(2.0 * math.pi * var)
    if normalisation == "gaussian2d":
        return float(height) / (2.0 * math.pi * var)
    if normalisation == "none":
        return float(height)
    raise ValueError(f"normalisation must be one of {NORMALISATIONS}, got {normalisation!r}")


def distnav_collision_cost(
    traj_a: np.ndarray,
    traj_b: np.ndarray,
    collision_width: float,
    height: float = 1.0,
    reduction: str = "max",
    normalisation: str = "distnav",
) -> np.ndarray:
    """Pairwise collision score between two sets of trajectories, exactly as DistNav sees it.

    .. math:: K[i, j] = \\mathrm{red}_t\\; c\\, \\exp(-|a_i(t) - b_j(t)|^2 / (2 s^2))

    ``red`` is ``max`` (DistNav authors' choice), ``sum`` or ``mean`` over ``t``; ``c`` is
    given by :func:`kernel_constant`. This is the numpy reference of the numba function
    :func:`make_collision_likelihood` hands to ``distnav`` (they agree to round-off).

    Parameters
    ----------
    traj_a : (N, T, 2) or (T, 2)
    traj_b : (M, T, 2) or (T, 2)
    collision_width : float
        The kernel's standard deviation ``s`` (metres); DistNav's "safety region" ``a = s^2``.
    height : float
        DistNav's "safety weight" ``h``.

    Returns
    -------
    np.ndarray (N, M) (or a scalar for two single trajectories), float64.
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    a = np.asarray(traj_a, dtype=np.float64)
    b = np.asarray(traj_b, dtype=np.float64)
    single = a.ndim == 2 and b.ndim == 2
    a = a.reshape(-1, *a.shape[-2:])
    b = b.reshape(-1, *b.shape[-2:])
    if a.shape[1:] != b.shape[1:] or a.shape[-1] != 2:
        raise ValueError(f"trajectories must be (., T, 2) alike, got {a.shape} and {b.shape}")
    c = kernel_constant(collision_width, height, normalisation)
    d2 = ((a[:, None, :, :] - b[None, :, :, :]) ** 2).sum(-1)  # (N, M, T)
    k = c * np.exp(-0.5 * d2 / collision_width**2)
    out = {"max": k.max, "sum": k.sum, "mean": k.mean}[reduction](-1)
    return out[0, 0] if single else out


def collision_table(particles: np.ndarray, collision_width: float, **kernel: Any) -> np.ndarray:
    """All pairwise scores ``K[a, b, i, j]``, shape ``(A, A, N, N)`` (numpy reference)."""
    p = np.asarray(particles, dtype=np.float64)
    num_agents = p.shape[0]
    table = np.zeros((num_agents, num_agents, p.shape[1], p.shape[1]))
    for a in range(num_agents):
        for b in range(num_agents):
            if a != b:
                table[a, b] = distnav_collision_cost(p[a], p[b], collision_width, **kernel)
    return table


def expected_collision(table: np.ndarray, weights: np.ndarray | None = None) -> float:
    """Expected pairwise collision ``sum_{a<b} sum_{i,j} p_{a,i} p_{b,j} K[a,b,i,j]``.

    ``weights`` (A, N) are normalised per agent here (``None``: uniform, i.e. the prior).
    This is the full double sum over sample pairs, not DistNav's diagonal stopping objective.
    """
    num_agents, _, n, _ = table.shape
    if weights is None:
        p = np.full((num_agents, n), 1.0 / n)
    else:
        w = np.asarray(weights, dtype=np.float64)
        p = w / w.sum(-1, keepdims=True)
    total = 0.0
    for a in range(num_agents):
        for b in range(a + 1, num_agents):
            total += float(p[a] @ table[a, b] @ p[b])
    return total


def distnav_stopping_objective(table: np.ndarray, weights: np.ndarray) -> float:
    """DistNav 0.0.1's stopping objective, ``sum_{a<b} sum_k K[a,b,k,k] w_a,k w_b,k / N^2``.

    ``weights`` are DistNav's own mean-1 weights. It pairs sample ``k`` of one agent only
    with sample ``k`` of the other (a diagonal Monte-Carlo estimate), and the ``1/N^2``
    (the earlier in-house version divided by ``N``) makes it ``N`` times smaller than that
    estimate of the expected collision.
    """
    num_agents, _, n, _ = table.shape
    w = np.asarray(weights, dtype=np.float64)
    val = 0.0
    for a in range(num_agents):
        for b in range(a + 1, num_agents):
            val += float((np.diagonal(table[a, b]) * w[a] * w[b]).sum())
    return val / n**2


@cache
def make_collision_likelihood(
    collision_width: float,
    height: float = 1.0,
    reduction: str = "max",
    normalisation: str = "distnav",
):
    """The numba ``collision_likelihood(f1_x, f1_y, f2_x, f2_y, pred_len) -> float`` for DistNav.

    Cached per parameter set: DistNav's ``generate_expect_table`` is compiled once per
    distinct function object, so a fresh closure per call would recompile every time.
    """
    from numba import njit

    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    c = kernel_constant(collision_width, height, normalisation)
    inv2var = 0.5 / float(collision_width) ** 2
    mode = REDUCTIONS.index(reduction)

    @njit(cache=False)
    def collision_likelihood(f1_x, f1_y, f2_x, f2_y, pred_len):
        acc = 0.0
        for t in range(pred_len):
            dx = f1_x[t] - f2_x[t]
            dy = f1_y[t] - f2_y[t]
            v = c * np.exp(-(dx * dx + dy * dy) * inv2var)
            if mode == 0:
                if v > acc:
                    acc = v
            else:
                acc += v
        if mode == 2:
            acc /= pred_len
        return acc

    return collision_likelihood


# ------------------------------------------------------------------------- the optimiser


def _to_distnav_arrays(particles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, N, T, 2) -> DistNav's stacked ``samples_x, samples_y`` of shape (A N, T), agent-major."""
    p = np.asarray(particles, dtype=np.float64)
    if p.ndim != 4 or p.shape[-1] != 2:
        raise ValueError(f"particles must be (A, N, T, 2), got {p.shape}")
    num_agents, n, horizon, _ = p.shape
    if num_agents < 2:
        raise ValueError("DistNav needs at least two agents")
    xs = np.ascontiguousarray(p[..., 0].reshape(num_agents * n, horizon))
    ys = np.ascontiguousarray(p[..., 1].reshape(num_agents * n, horizon))
    return xs, ys


def _call_distnav(xs, ys, num_agents, n, horizon, kernel_fn, n_iters, thred, init_weights):
    import distnav

    with contextlib.redirect_stdout(io.StringIO()) as log:
        t0 = time.perf_counter()
        nav = distnav.distnav(kernel_fn, xs, ys, np.zeros((num_agents, n)), horizon, num_agents, n)
        nav.prepare()
        t1 = time.perf_counter()
        if init_weights is not None:
            nav.weights = init_weights.copy()
        weights = nav.optimize(thred, n_iters, False)
        t2 = time.perf_counter()
    return weights, t1 - t0, t2 - t1, log.getvalue(), nav


def warm_up(
    collision_width: float,
    height: float = 1.0,
    reduction: str = "max",
    normalisation: str = "distnav",
) -> float:
    """Compile DistNav's numba functions for this kernel on a tiny problem; returns seconds."""
    key = (float(collision_width), float(height), reduction, normalisation)
    kernel_fn = make_collision_likelihood(*key)
    xs, ys = _to_distnav_arrays(np.zeros((2, 2, 2, 2)))
    t0 = time.perf_counter()
    _call_distnav(xs, ys, 2, 2, 2, kernel_fn, 1, 0.0, None)
    _call_distnav(xs, ys, 2, 2, 2, kernel_fn, 1, 0.0, np.ones((2, 2), dtype=np.float32))
    _WARM.add(key)
    return time.perf_counter() - t0


def run_distnav(
    particles: np.ndarray,
    collision_width: float,
    n_iters: int,
    log_weights: np.ndarray | None = None,
    *,
    height: float = 1.0,
    reduction: str = "max",
    normalisation: str = "distnav",
    thred: float = 0.0,
    return_info: bool = False,
):
    """Run DistNav's optimiser on given trajectory samples.

    Parameters
    ----------
    particles : np.ndarray (A, N, T, 2)
        ``A`` agents, ``N`` trajectory samples each, ``T`` time steps, planar positions.
        Converted to DistNav's ``samples_x``/``samples_y`` of shape ``(A N, T)``, agent-major.
    collision_width : float
        Kernel standard deviation ``s`` (DistNav's ``a = s^2``); see module docstring.
    n_iters : int
        DistNav's ``max_iter``: number of Gauss-Seidel sweeps (each sweep updates every agent
        once). With ``thred = 0`` (default) exactly ``n_iters`` sweeps run.
    log_weights : np.ndarray (A, N), optional
        Initial log-weights. ``None`` (default) is the published call: DistNav always starts
        from uniform weights (samples are assumed drawn from the prior). Otherwise they are
        written into ``nav.weights`` (mean-1 scaled, float32) before ``optimize``; DistNav's
        API does not expose this, but its update is multiplicative so they act as a prior.
    height, reduction, normalisation
        Kernel parameters, see :func:`distnav_collision_cost`.
    thred : float
        DistNav's stopping threshold on its diagonal objective (see
        :func:`distnav_stopping_objective`); the authors' scripts use 1e-3 or 1e-4.
    return_info : bool
        Also return a dict with ``prepare_s`` (collision table), ``optimize_s``,
        ``iterations`` (sweeps run, parsed from DistNav's log) and ``objective``.

    Returns
    -------
    weights : np.ndarray (A, N), float64, each row sums to 1 (DistNav's own are mean 1).
    seconds : float
        Wall time (``time.perf_counter``) of building the ``distnav`` object, ``prepare()``
        (the collision table) and ``optimize()``. Numba compilation is excluded: the first
        call for a kernel triggers :func:`warm_up` outside the timed region.
    info : dict, only if ``return_info``.
    """
    if n_iters < 0:
        raise ValueError(f"n_iters must be >= 0, got {n_iters}")
    key = (float(collision_width), float(height), reduction, normalisation)
    if key not in _WARM:
        warm_up(*key)
    kernel_fn = make_collision_likelihood(*key)
    num_agents, n, horizon, _ = np.shape(particles)
    xs, ys = _to_distnav_arrays(particles)
    init = None
    if log_weights is not None:
        lw = np.asarray(log_weights, dtype=np.float64)
        if lw.shape != (num_agents, n):
            raise ValueError(f"log_weights must be {(num_agents, n)}, got {lw.shape}")
        w0 = np.exp(lw - lw.max(-1, keepdims=True))
        init = (n * w0 / w0.sum(-1, keepdims=True)).astype(np.float32)
    weights, prep_s, opt_s, log, _ = _call_distnav(
        xs, ys, num_agents, n, horizon, kernel_fn, int(n_iters), float(thred), init
    )
    w = np.asarray(weights, dtype=np.float64)
    w = w / w.sum(-1, keepdims=True)
    seconds = prep_s + opt_s
    if not return_info:
        return w, seconds
    iterations, objective = _parse_log(log)
    info = {
        "prepare_s": prep_s,
        "optimize_s": opt_s,
        "iterations": iterations,
        "objective": objective,
        "log": log,
    }
    return w, seconds, info


def _parse_log(log: str) -> tuple[int | None, float | None]:
    # "optimization terminated at iteration [k] with objective: v"
    try:
        line = [ln for ln in log.splitlines() if "terminated at iteration" in ln][-1]
        it = int(line.split("[", 1)[1].split("]", 1)[0])
        obj = float(line.rsplit(":", 1)[1])
        return it, obj
    except (IndexError, ValueError):
        return None, None


# ---------------------------------------------------------------------------- test data


def make_test_particles(
    num_agents: int,
    num_samples: int,
    horizon: int,
    seed: int = 0,
    *,
    dt: float = 0.2,
    speed: float = 1.0,
    radius: float | None = None,
    velocity_std: float = 0.15,
    diffusion: float = 0.02,
) -> np.ndarray:
    """Seeded GP-like trajectory samples of agents crossing a circle, shape (A, N, T, 2).

    Agent ``a`` starts at angle ``2 pi a / A`` on a circle of ``radius`` (default
    ``speed * horizon * dt / 2``, so all agents pass the centre at mid-horizon) and walks
    straight to the antipodal point at ``speed`` m/s. Samples at ``t_k = (k + 1) dt``,
    ``k = 0..T-1``, are the mean plus, independently per coordinate, a zero-mean Gaussian
    process with covariance ``velocity_std^2 t t' + diffusion min(t, t')`` (a random
    constant velocity plus Brownian motion), so the spread grows over time from zero at
    ``t = 0``. float64.
    """
    if num_agents < 1 or num_samples < 1 or horizon < 1:
        raise ValueError("num_agents, num_samples and horizon must be positive")
    rng = np.random.default_rng(seed)
    t = dt * np.arange(1, horizon + 1, dtype=np.float64)
    if radius is None:
        radius = speed * horizon * dt / 2.0
    ang = 2.0 * np.pi * np.arange(num_agents) / num_agents
    start = radius * np.stack([np.cos(ang), np.sin(ang)], -1)  # (A, 2)
    heading = -start / np.linalg.norm(start, axis=-1, keepdims=True)
    mean = start[:, None, :] + speed * t[None, :, None] * heading[:, None, :]  # (A, T, 2)
    cov = velocity_std**2 * np.outer(t, t) + diffusion * np.minimum.outer(t, t)
    chol = np.linalg.cholesky(cov + 1e-12 * np.eye(horizon))
    z = rng.standard_normal((num_agents, num_samples, 2, horizon))
    noise = np.einsum("tk,ansk->anst", chol, z)  # (A, N, 2, T)
    return mean[:, None, :, :] + noise.transpose(0, 1, 3, 2)
