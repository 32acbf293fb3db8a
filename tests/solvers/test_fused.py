"""The fused CPU kernels of the dual solver (``ergodic_dso.solvers.dual._fused``, numba)
held to the torch functions they replace, and the solver without numba.

Tolerances. A table entry is ``exp(e)`` with ``e = sum_k xa_k ya_k`` (augmented
coordinates): each path rounds ``e`` to about ``eps sum_k |xa_k ya_k|`` and its ``exp`` to a
few ``eps`` (the fast ``exp``: at most 2.5e-7 / 2e-15 relative, asserted here), so an entry
is within ``beta = 4 eps (1 + sum_k |xa_k ya_k|)`` of the float64 value of the same inputs;
a field ``sum_m K_nm w_m`` (positive terms) within ``sum_m K_nm w_m (beta_nm + (N + 2)
eps)``. Both paths are held to that bound against float64, on float32 and float64, for
random blocks and those of real problems (tiny bandwidths, zero weights, empty sets). The
dual, the outer step and whole solves are held to the torch path within stated
tolerances (the iterations are the same; their roundings differ).
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.solvers.dual import _fused, _loop, _tables, solve_dual
from ergodic_dso.solvers.dual._kernels import EXP_FLOOR, augmented, scan
from ergodic_dso.solvers.dual._passes import pass_local
from ergodic_dso.solvers.dual._tables import build_tables

F32, F64 = torch.float32, torch.float64
needs_numba = pytest.mark.skipif(_fused.kernels() is None, reason="numba is not installed")


def _crossing(A, N, T, seed=0, spread=0.4, h=0.15, d=2, dtype=F64):
    """``A`` agents on a unit circle, all passing the centre mid-horizon."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.3, 1.7, T, dtype=F64)
    prefs = []
    for a in range(A):
        ang = 2 * math.pi * a / A
        start = torch.zeros(d, dtype=F64)
        start[0] = math.cos(ang)
        if d > 1:
            start[1] = math.sin(ang)
        elif a % 2:
            start[0] = -1.0
        x = start[None, :] * (1 - t[:, None])
        x = x[:, None, :] + spread * torch.randn(T, N, d, generator=g, dtype=F64)
        prefs.append(eds.ParticlePreference(x.to(dtype), None, h))
    return prefs


def _max_overlap(prefs):
    A = len(prefs)
    return max(
        float(eds.overlap(prefs[i], prefs[j]).max()) for i in range(A) for j in range(i + 1, A)
    )


def _problems():
    """Small problems of every kind the dual takes: several agents, a fixed one, walls,
    unequal particle counts with unusable particles (``-inf`` log-weights), tiny
    bandwidths, ``d`` = 1, 2, 3."""
    out = {}
    parts = _crossing(3, 40, 4, seed=1)
    out["crossing"] = eds.CouplingProblem(parts, max_overlap=0.3 * _max_overlap(parts))
    parts = _crossing(3, 30, 3, seed=2)
    out["fixed"] = eds.CouplingProblem(
        parts, optimize=["weights", "fixed", "weights"], max_overlap=0.4 * _max_overlap(parts)
    )
    parts = _crossing(2, 36, 3, seed=3, spread=0.35)
    walls = eds.Walls(torch.tensor([[[-0.2, 0.15], [0.2, 1.0]]], dtype=F64))
    out["walls"] = eds.CouplingProblem(
        parts, max_overlap=0.5 * _max_overlap(parts), walls=walls, max_wall_mass=0.05
    )
    a, b = _crossing(2, 40, 3, seed=4)
    lw = torch.full((3, 25), -math.log(20.0), dtype=F64)
    lw[:, 20:] = -math.inf  # unusable particles
    b = eds.ParticlePreference(b.particles[:, :25], lw, 0.15)
    out["unequal"] = eds.CouplingProblem([a, b], max_overlap=0.4 * _max_overlap([a, b]))
    parts = _crossing(2, 40, 3, seed=5, spread=0.05, h=0.02)  # tiny bandwidth
    out["tiny"] = eds.CouplingProblem(parts, max_overlap=0.3 * _max_overlap(parts))
    parts = _crossing(2, 30, 3, seed=6, d=1)
    out["1d"] = eds.CouplingProblem(parts, max_overlap=0.4 * _max_overlap(parts))
    parts = _crossing(3, 30, 3, seed=7, d=3)
    out["3d"] = eds.CouplingProblem(parts, max_overlap=0.3 * _max_overlap(parts))
    return out


PROBLEMS = _problems()


# --------------------------------------------------------------------------- the exp


@needs_numba
@pytest.mark.parametrize("dtype, bound", [(np.float32, 2.5e-7), (np.float64, 2e-15)])
def test_fast_exp_accuracy(dtype, bound):
    """The fast exp on a dense grid of its whole range (down to the smallest normal
    number, up to where it saturates), against float64 / long double exp: the relative
    error bound the tables' tolerance is built on (measured: 8.6e-8 and 3.8e-16)."""
    K = _fused.kernels()
    lo, hi = (K._LO32, K._HI32) if dtype == np.float32 else (K._LO64, K._HI64)
    x = np.linspace(float(lo), float(hi), 1 << 21).astype(dtype)
    x = np.concatenate([x, np.array([0.0, -1e-30, 1e-30, -1.0, 1.0], dtype=dtype)])
    out = np.empty_like(x)
    K.exp_into(x, out)
    ref = np.exp(x.astype(np.longdouble))
    assert float(np.max(np.abs(out - ref) / ref)) <= bound
    assert out[-5] == 1.0
    below = np.array([lo - 1, -1e4, -np.inf], dtype=dtype)  # below the normal range: 0
    K.exp_into(below, out[:3])
    assert (out[:3] == 0).all()


# ------------------------------------------------------------------------- the tables


def _reference(xa, ya, wi, wj, floor):
    """Float64 ``s, c, d`` of the blocks given by the (rounded) coordinates, and the bounds
    on each path's error (module docstring)."""
    eps = torch.finfo(xa.dtype).eps
    X, Y = xa.double(), ya.double()
    E = torch.bmm(X, Y)
    K = E.clamp_min(floor).exp()
    beta = 4 * eps * (1 + torch.bmm(X.abs(), Y.abs()))
    N = K.shape[-1]
    Wi, Wj = wi.double(), wj.double()
    c = torch.einsum("bnm,bkm->bkn", K, Wj)
    d = torch.einsum("bnm,bkn->bkm", K, Wi)
    tc = torch.einsum("bnm,bkm->bkn", K * (beta + (N + 2) * eps), Wj)
    td = torch.einsum("bnm,bkn->bkm", K * (beta + (N + 2) * eps), Wi)
    s = (Wi * c).sum(-1)
    ts = (Wi * tc).sum(-1) + N * eps * s
    return (s, c, d), (ts, tc, td), K, K * beta


def _random_blocks(B, N, D, k, dtype, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    xa = (scale * torch.randn(B, N, D, generator=g, dtype=F64)).to(dtype)
    ya = (scale * torch.randn(B, D, N, generator=g, dtype=F64)).to(dtype)
    w = torch.rand(2, B, k, N, generator=g, dtype=F64)
    w[:, :, :, ::7] = 0.0  # weights of unusable particles (-inf log-weights)
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-300)
    return xa, ya, w[0].to(dtype), w[1].to(dtype)


def _block_cases():
    """``(name, xa, ya, wi, wj)``: random coordinates and the augmented coordinates of
    real problems' blocks."""
    cases = []
    for dtype in (F32, F64):
        for B, N, D, k, scale in [(0, 16, 4, 1, 1.0), (5, 33, 4, 0, 1.0), (6, 40, 4, 1, 1.5),
                                  (4, 57, 4, 2, 1.0), (3, 20, 3, 3, 1.0), (4, 31, 5, 2, 1.0),
                                  (3, 48, 4, 2, 6.0)]:  # fmt: skip
            xa, ya, wi, wj = _random_blocks(B, N, D, k, dtype, seed=B * 100 + N + k)
            cases.append((f"random-{dtype}-{B}x{N}x{D}-k{k}-s{scale}", xa, ya, wi, wj))
        for name in ("crossing", "tiny", "1d", "3d"):
            prob = PROBLEMS[name]
            A = prob.A
            X = torch.stack([q.particles for q in prob.init]).transpose(-1, -2)  # (A,T,d,N)
            mu = X.mean(-1)
            h2 = torch.stack([q.bandwidth**2 for q in prob.init])
            ia = torch.tensor([0, 0, 1] if A > 2 else [0, 0])
            ja = torch.tensor([1, 2, 2] if A > 2 else [1, 1])
            t = torch.tensor([1, 2, 0] if A > 2 else [1, 2])
            var = h2[ia, t] + h2[ja, t]
            logc = -math.log(0.2) - 0.5 * prob.d * torch.log(2 * math.pi * var)
            xa, ya = augmented(X - mu.unsqueeze(-1), ia, ja, t, mu, var, logc, dtype)
            N = xa.shape[1]
            _, _, wi, wj = _random_blocks(len(t), N, 1, 2, dtype, seed=len(name))
            cases.append((f"{name}-{dtype}", xa, ya, wi, wj))
    return cases


@needs_numba
@pytest.mark.parametrize("case", _block_cases(), ids=lambda c: c[0])
def test_fused_scan_matches_torch(case):
    """The fused sweep (``exp`` of the exponent, stored table, both products, the
    overlaps) and the torch sweep, each within the error bound of float64 on the same
    inputs, with and without storing the tables."""
    _, xa, ya, wi, wj = case
    kdt = xa.dtype
    floor = EXP_FLOOR[kdt]
    B, N = xa.shape[0], xa.shape[1]
    (s0, c0, d0), (ts, tc, td), K, tk = _reference(xa, ya, wi, wj, floor)
    tab_f = torch.full((B, N, N), math.nan, dtype=kdt)
    tab_t = torch.full((B, N, N), math.nan, dtype=kdt)
    fused = _fused.scan(xa, ya, wi, wj, kdt, tab_f)
    ref = scan(xa, ya, wi, wj, kdt, tab_t)
    for out, tab in ((fused, tab_f), (ref, tab_t)):
        for got, want, tol in zip(out, (s0, c0, d0), (ts, tc, td), strict=True):
            assert got.dtype == kdt and got.shape == want.shape
            assert bool(((got.double() - want).abs() <= tol).all())
        assert bool(((tab.double() - K).abs() <= tk).all())
    dropped = _fused.scan(xa, ya, wi, wj, kdt, None)
    for a, b in zip(dropped, fused, strict=True):
        assert torch.equal(a, b)


@needs_numba
@pytest.mark.parametrize("dtype", [F32, F64])
@pytest.mark.parametrize("k", [1, 2, 3])
@pytest.mark.parametrize("N", [1, 2, 45, 130])
def test_fused_pass_matches_torch(dtype, k, N):
    """One pass over stored tables (every block, and a selection with the others kept
    from ``fill``), fused and torch, within ``(N + 2) eps`` of float64 (sums of positive
    terms), including zero weights and an empty layout; tables of odd and even sizes (the
    fused pass takes two rows at a time for two weight sets, an odd table's last alone)."""
    g = torch.Generator().manual_seed(k)
    nb, R = 7, 5
    K = torch.rand(nb + 2, N, N, generator=g, dtype=F64).pow(4).to(dtype)
    W = torch.rand(k, R, N, generator=g, dtype=F64)
    W[:, :, ::5] = 0.0
    W = W.to(dtype)
    blk = torch.tensor([0, 1, 2, 4, 5, 6, 8])
    bi = torch.tensor([0, 1, 2, 3, 4, 0, 1])
    bj = torch.tensor([1, 2, 3, 4, 0, 2, 4])
    runs = [(0, 3, 0), (4, 7, 3), (8, 9, 6)]
    tb = SimpleNamespace(hot=SimpleNamespace(K=K), kdt=dtype, wdt=dtype, N=N, arrays={})
    lay = SimpleNamespace(blk=blk, bi=bi, bj=bj, runs=runs)
    eps = torch.finfo(dtype).eps
    Kd, Wd = K.double()[blk], W.double()
    c_ref = torch.einsum("bnm,kbm->bkn", Kd, Wd[:, bj])
    d_ref = torch.einsum("bnm,kbn->bkm", Kd, Wd[:, bi])
    tol = (N + 2) * eps
    sel = torch.tensor([True, False, True, True, False, True, False])
    fill = (torch.full((nb, k, N), 3.0, dtype=dtype), torch.full((nb, k, N), 4.0, dtype=dtype))
    for fn in (_fused.pass_local, pass_local):
        c, d = fn(tb, lay, W)
        assert bool(((c.double() - c_ref).abs() <= tol * c_ref + 1e-300).all())
        assert bool(((d.double() - d_ref).abs() <= tol * d_ref + 1e-300).all())
        c, d = fn(tb, lay, W, sel, fill)
        assert bool((c[~sel] == 3.0).all()) and bool((d[~sel] == 4.0).all())
        assert bool(((c[sel].double() - c_ref[sel]).abs() <= tol * c_ref[sel] + 1e-300).all())
        assert bool(((d[sel].double() - d_ref[sel]).abs() <= tol * d_ref[sel] + 1e-300).all())
    empty = SimpleNamespace(blk=blk[:0], bi=bi[:0], bj=bj[:0], runs=[])
    c, d = _fused.pass_local(tb, empty, W)
    assert c.shape == (0, k, N) and d.shape == (0, k, N)


@needs_numba
@pytest.mark.parametrize("d", [1, 2, 3])
def test_fused_moments_and_gaussian_estimates_match_torch(d):
    """The clouds' weighted means and covariances under one and two weight sets, and the
    overlaps of the moment-matched Gaussians (the larger over the sets), in one kernel each
    and by the tensor operations: the same float64 values within 1e-12 (relative), for
    weights with zeros, a point mass and one agent's clouds away from the others'; a
    covariance that is not positive definite gets an infinite estimate."""
    g = torch.Generator().manual_seed(d)
    A, T, N = 3, 4, 37
    XT = torch.randn(A, T, d, N, generator=g, dtype=F64) * 0.7
    XT[1] += 2.0  # agent 1 away from the others
    W1 = torch.rand(A, T, N, generator=g, dtype=F64)
    W1[:, :, ::4] = 0.0
    W1[2, 1] = 0.0
    W1[2, 1, 5] = 1.0  # a point mass: its covariance is zero
    W1 = W1 / W1.sum(-1, keepdim=True)
    W2 = torch.rand(A, T, N, generator=g, dtype=F64)
    W2 = W2 / W2.sum(-1, keepdim=True)
    ia, ja = torch.tensor([0, 0, 1]), torch.tensor([1, 2, 2])
    var = 0.05 + torch.rand(3, T, generator=g, dtype=F64)
    logb = torch.log(0.1 + torch.rand(3, T, generator=g, dtype=F64))
    for Ws in ([W1], [W1, W2]):
        got = _fused.moments(XT, torch.stack(Ws))
        want = [_tables._moments(XT, W) for W in Ws]
        for (gm, gc), (wm, wc) in zip(got, want, strict=True):
            assert gm.shape == (A, T, d) and gc.shape == (A, T, d, d)
            assert torch.allclose(gm, wm, rtol=1e-12, atol=1e-14)
            assert torch.allclose(gc, wc, rtol=1e-12, atol=1e-14)
        est = _fused.gauss_estimates(want, ia, ja, var, logb)
        ref = torch.stack(
            [_tables._gauss_overlap(m[ia], c[ia], m[ja], c[ja], var, logb) for m, c in want]
        ).amax(0)
        assert est.shape == (3, T)
        assert torch.allclose(est, ref, rtol=1e-12, atol=0.0)
        assert bool((est > 0).all()) and bool(torch.isfinite(est).all())
    # a covariance that is not positive definite (unreachable with a positive variance):
    # no estimate to order the block by, so it goes first
    bad = var.clone()
    bad[1, 2] = -100.0
    est = _fused.gauss_estimates(want, ia, ja, bad, logb)
    assert est[1, 2] == math.inf and bool(torch.isfinite(est[0]).all())


@needs_numba
@pytest.mark.parametrize("d", [1, 2, 3])
def test_fused_boxes_and_far_test_are_the_tensor_operations_to_the_bit(d):
    """The clouds' bounding boxes over their usable particles and the candidates'
    far-particle distances (to the other cloud's first usable particle), one kernel each:
    the values of the tensor operations to the bit, with unusable particles and a cloud
    with none usable (its box ``big, -big``, its distances ``-big``)."""
    g = torch.Generator().manual_seed(10 + d)
    A, T, N = 3, 4, 29
    XT = torch.randn(A, T, d, N, generator=g, dtype=F64) * 3.0
    usable = torch.rand(A, T, N, generator=g) > 0.3
    usable[..., 0] = True
    usable[1, 2] = False  # a cloud with no usable particle
    first_ok = usable.to(torch.int64).argmax(-1)
    big = torch.finfo(F64).max
    um = usable.unsqueeze(-2)
    lo, hi = _fused.boxes(XT, usable, big)
    assert torch.equal(lo, torch.where(um, XT, big).amin(-1))
    assert torch.equal(hi, torch.where(um, XT, -big).amax(-1))
    assert bool((lo[1, 2] == big).all()) and bool((hi[1, 2] == -big).all())
    ic = torch.tensor([0, 1, 2, 1, 0, 2])
    jc = torch.tensor([1, 0, 0, 2, 2, 1])
    tc = torch.tensor([0, 2, 3, 1, 2, 2])
    y0 = XT[jc, tc, :, first_ok[jc, tc]]
    dx = XT[ic, tc] - y0.unsqueeze(-1)
    want = torch.where(usable[ic, tc], sum(dx[:, k] ** 2 for k in range(d)), -big).amax(-1)
    got = _fused.far_from_first(XT, usable, first_ok, ic, jc, tc, big)
    assert torch.equal(got, want)
    assert float(got[1]) == -big


@needs_numba
@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_fused_candidates_are_the_tensor_operations(name):
    """The candidate blocks of every problem kind (the box, far-particle and exact tests,
    the Gaussian estimates and the order, hot ones first and each group step-major) in one
    kernel and by the tensor operations on the same geometry: the same blocks in the same
    order, the same fields to the bit, the same number of hot ones."""
    prob = PROBLEMS[name]
    geo = _tables._geometry(prob, [None] * prob.A, True)
    free = set(prob.free_agents)
    rows = [(p, i, j) for p, (i, j) in enumerate(prob.pairs) if i in free and j in free]
    if not rows:
        pytest.skip("no pair of free agents")
    got = _tables._candidates(prob, geo, rows)
    want = _tables._candidates(prob, dataclasses.replace(geo, fused=False), rows)
    assert got.n_hot == want.n_hot and got.pair.numel() > 0
    for f in ("pair", "a", "b", "t", "var", "logc", "logb"):
        x, y = getattr(got, f), getattr(want, f)
        assert x.dtype == y.dtype and torch.equal(x, y), f


@needs_numba
@pytest.mark.parametrize("case", ["boxes", "particles"])
def test_fused_candidates_refuse_an_infeasible_bound_as_the_tensor_operations(case):
    """A bound below every entry of a block, found by the boxes (two tight clouds on one
    spot) or only by the particles' exact distances (wide clouds that interleave, whose
    boxes and far-particle test cannot decide): the kernel raises the tensor operations'
    error, naming the same agents and step."""
    g = torch.Generator().manual_seed(3)
    T, N = 3, 20
    y = 1e-3 * torch.randn(T, N, 2, generator=g, dtype=F64)  # a cluster at the origin
    y[1:] += 5.0  # far at steps 1 and 2: only step 0 is infeasible
    if case == "boxes":  # a second cluster beside it: a bound far below every entry
        x, bound = 0.1 + 1e-3 * torch.randn(T, N, 2, generator=g, dtype=F64), 1e-3
    else:  # a ring of radius 1 around it: the entries N(1; 0, 2 I) = 0.062 are above the
        # bound 0.055, but the boxes' corners (sqrt(2) apart, 0.048) and the far-particle
        # test (the ring's distances to the cluster's first particle) cannot tell
        ang = torch.linspace(0.0, 2 * math.pi, N + 1, dtype=F64)[:N]
        x = torch.stack([ang.cos(), ang.sin()], -1)[None].repeat(T, 1, 1)
        x = x + 1e-4 * torch.randn(T, N, 2, generator=g, dtype=F64)
        bound = 0.055
    a, b = eds.ParticlePreference(x, None, 1.0), eds.ParticlePreference(y, None, 1.0)
    prob = eds.CouplingProblem([a, b], max_overlap=bound)
    geo = _tables._geometry(prob, [None] * prob.A, True)
    rows = [(0, 0, 1)]
    msgs = []
    for gg in (geo, dataclasses.replace(geo, fused=False)):
        with pytest.raises(ValueError, match="infeasible safety bound") as err:
            _tables._candidates(prob, gg, rows)
        msgs.append(str(err.value))
    assert msgs[0] == msgs[1] and "step 0" in msgs[0]


# ------------------------------------------------------------- the iteration's pieces


def _iterate(prob, dtype, steps):
    """Tables (built by torch), layout and the live steps' state after ``steps`` outer
    iterations of the torch path (so that the model step has a previous step)."""
    tb = build_tables(prob, dtype, dtype, [None] * prob.A, False)
    full, live, vprev, _ = _loop._start(prob, tb, None)
    lay, st, _, _ = _loop._enter(tb, full, live)
    opts = _loop.LoopOptions(
        tol=1e-4, max_iter=50, progress=False, gtol=1e-2, tau=0.5, rho=10.0, accelerate=True,
        max_newton=10,
    )  # fmt: skip
    floor = 0.5 * math.log(torch.finfo(dtype).tiny)
    for _ in range(steps):
        lt, _ = _loop._subproblem(tb, lay, st, vprev, opts)
        _loop._advance(tb, lay, st, lt, [True] * lay.Tl, opts, floor)
    return tb, lay, st, vprev, opts, floor


def _copy(st):
    return dataclasses.replace(st, arrays={})


ITER_CASES = [(name, dtype, steps) for name in ("crossing", "fixed", "walls", "unequal", "tiny",
              "1d", "3d") for dtype in (F32, F64) for steps in (0, 2)]  # fmt: skip


@needs_numba
@pytest.mark.parametrize("name, dtype, steps", ITER_CASES)
def test_fused_iteration_matches_torch(name, dtype, steps):
    """From the same state: the subproblem's dual (weights and multipliers), the
    per-step statistics and the outer step (weights, fields, values, the step) of the
    fused path and of the torch path. The iterations are the same; float64 agrees to
    1e-9, float32 to 2e-3 of the weights (its Newton steps stop at a tolerance, and a
    step more or less moves the multipliers by about that). (In inference mode, as the
    solver runs: the table workspace is an inference tensor.)"""
    with torch.inference_mode():
        _check_iteration(name, dtype, steps)


def _check_iteration(name, dtype, steps):
    tb, lay, st, vprev, opts, floor = _iterate(PROBLEMS[name], dtype, steps)
    if lay.Tl == 0:
        pytest.skip("no live step")
    rtol = 1e-9 if dtype == F64 else 2e-3
    st_t, st_f = _copy(st), _copy(st)
    lt_t, _ = _loop._subproblem(tb, lay, st_t, vprev, opts)
    tb.fused = True
    lt_f, _ = _loop._subproblem(tb, lay, st_f, vprev, opts)
    tb.fused = False
    w_t, w_f = lt_t.double().exp(), lt_f.double().exp()
    assert float((w_t - w_f).abs().sum(-1).max()) <= rtol
    lam_scale = 1.0 + float(st_t.lam.abs().max())
    assert float((st_t.lam - st_f.lam).abs().max()) <= 50 * rtol * lam_scale
    # the statistics and the outer step from the torch path's subproblem solution
    for a, b in zip(_loop._step_stats(lay, st, lt_t, opts.tau),
                    _fused.step_stats(lay, _copy(st), lt_t, opts.tau), strict=True):  # fmt: skip
        assert np.allclose(a, b, rtol=1e-3 if dtype == F32 else 1e-10, atol=1e-6)
    keep = [t % 3 != 1 for t in range(lay.Tl)] if steps else [True] * lay.Tl
    st_t, st_f = _copy(st), _copy(st)
    _loop._advance(tb, lay, st_t, lt_t, keep, opts, floor)
    _fused.advance(tb, lay, st_f, lt_t, keep, opts, floor)
    close = 1e-8 if dtype == F64 else 1e-4
    assert float((st_t.w - st_f.w).abs().sum(-1).max()) <= close
    for a, b in ((st_t.c, st_f.c), (st_t.d, st_f.d), (st_t.s, st_f.s)):
        assert float((a - b).abs().max()) <= close * (1.0 + float(a.abs().max()))
    # the log-weights are those of the weights (floored, NEG on unusable particles)
    own = torch.log(st_f.w.double()).clamp_min(floor) + lay.dead.double()
    assert torch.allclose(st_f.l.double(), own, rtol=1e-6, atol=1e-5)
    for a, b in zip(st_t.prev, st_f.prev, strict=True):
        assert float((a - b).abs().max()) <= close * (1.0 + float(a.abs().max()))


# ------------------------------------------------------------- the dual's Newton step

# (the dual's curvature on the free set, with reg scale on its diagonal; the path taken)
NEWTON_CASES = {
    "positive definite": (np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.2], [0.0, 0.2, 3.0]]), 0),
    # smallest eigenvalue about -2.5e-4: positive definite after the shift of 1e-3
    "after the shift": (np.array([[1.0, 1.0], [1.0, 1.0 - 5e-4]]), 1),
    # eigenvalues 3 and -1: no shift of 1e-3 helps, the step is the diagonal one
    "indefinite": (np.array([[1.0, 2.0], [2.0, 1.0]]), 2),
}


@needs_numba
@pytest.mark.parametrize("case", sorted(NEWTON_CASES))
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_newton_direction_falls_back_to_the_diagonal_step(case, dtype):
    """The dual's Newton step (fused kernel and torch twin) on a positive definite
    curvature is ``H^{-1} g``; where ``H`` is indefinite by more than the shift ``1e3 reg
    scale``, the factor is partial and the step is ``g_a / max(H_aa + shift, shift)`` on
    both paths, not a solve with a partly stale factor (which depended on uninitialised
    memory)."""
    H0, path = NEWTON_CASES[case]
    H0 = H0.astype(dtype)
    n = H0.shape[0]
    g = np.linspace(1.0, -0.5, n).astype(dtype)
    reg, scale = dtype(1e-6), dtype(1.0)
    shift = 1e3 * reg * scale
    K = _fused.kernels()
    # a work array larger than n, filled with garbage: only its leading block is used
    H = np.full((n + 2, n + 2), np.nan, dtype=dtype)
    H[:n, :n] = H0
    L = np.full_like(H, 7.0)
    x = np.full(n + 2, np.nan, dtype=dtype)
    assert K.newton_direction(H, L, g, x, n, reg, scale) == path
    eps = float(np.finfo(dtype).eps)
    if path < 2:
        A = H0.astype(np.float64) + (shift if path else 0.0) * np.eye(n)
        want = np.linalg.solve(A, g.astype(np.float64))
        rtol = 8 * eps * np.linalg.cond(A)  # a backward-stable solve's forward error
    else:
        want = g / np.maximum(np.diag(H0).astype(np.float64) + shift, shift)
        rtol = 4 * eps
    assert np.allclose(x[:n], want, rtol=rtol, atol=0)
    from ergodic_dso.solvers.dual._newton import newton_direction

    gt = torch.from_numpy(g)
    t = newton_direction(torch.from_numpy(H0)[None], gt[None], float(reg),
                         torch.full((1, 1), float(scale), dtype=gt.dtype))  # fmt: skip
    assert np.allclose(t[0].double().numpy(), want, rtol=rtol, atol=0)


# ---------------------------------------------------------------------- whole solves


@needs_numba
@pytest.mark.parametrize("name", sorted(PROBLEMS))
@pytest.mark.parametrize("tol", [1e-3, 1e-7])
def test_fused_solve_matches_torch(name, tol):
    """Whole solves (float32 at ``tol`` 1e-3, float64 at 1e-7): the same status, both
    within ``tol``, objectives within ``10 tol`` of each other (relative), weights within
    ``100 tol`` (L1, per step)."""
    prob = PROBLEMS[name]
    a = solve_dual(prob, tol=tol, backend="torch")
    b = solve_dual(prob, tol=tol, backend="numba")
    assert a.status == b.status
    if a.converged:
        assert a.max_violation <= tol and b.max_violation <= tol
    assert abs(a.objective - b.objective) <= 10 * tol * max(abs(a.objective), 1e-3)
    for p, q in zip(a.preferences, b.preferences, strict=True):
        assert float((p.weights - q.weights).abs().sum(-1).max()) <= 100 * tol


def _loop_cases():
    """Problems whose loops meet every event of ``_loop.run_loop``: cold blocks checked and
    promoted, layouts shrunk (many steps), the iteration limit, stuck steps (jointly
    infeasible bounds), and the small problems of every kind."""
    out = {name: (prob, {}) for name, prob in PROBLEMS.items()}
    out["crossing-limit"] = (PROBLEMS["crossing"], {"max_iter": 3})
    out["walls-tight"] = (PROBLEMS["walls"], {"tol": 1e-7})
    parts = _crossing(6, 48, 16, seed=8, spread=0.3, h=0.12)
    out["crowd"] = (eds.CouplingProblem(parts, max_overlap=0.25 * _max_overlap(parts)), {})
    out["crowd-closed-loop"] = (out["crowd"][0], {"tol": 1e-2})
    parts = _crossing(6, 48, 16, seed=15, spread=0.3, h=0.12)  # a check promotes a block
    out["crowd-promote"] = (eds.CouplingProblem(parts, max_overlap=0.25 * _max_overlap(parts)), {})
    x = torch.tensor([[[-1.0], [1.0]]], dtype=F64)
    free = eds.ParticlePreference(x, None, 0.1)
    left = eds.ParticlePreference(torch.tensor([[[-1.0]]], dtype=F64), None, 0.1)
    right = eds.ParticlePreference(torch.tensor([[[1.0]]], dtype=F64), None, 0.1)
    near = float(eds.overlap(eds.ParticlePreference(x[:, :1], None, 0.1), left)[0])
    out["stuck"] = (
        eds.CouplingProblem([free, left, right], max_overlap=0.3 * near,
                            free=[True, False, False]),  # fmt: skip
        {},
    )
    return out


LOOP_CASES = _loop_cases()


def _assert_same_solve(a, b) -> None:
    """Two solve results equal to the bit: history, status, message, iteration counts,
    objective, multipliers, weights and violations (the passes counted aside)."""
    assert a.history == b.history
    assert (a.status, a.message, a.iterations, a.inner_iterations) == (
        b.status, b.message, b.iterations, b.inner_iterations
    )  # fmt: skip
    assert a.objective == b.objective and torch.equal(a.multipliers, b.multipliers)
    for p, q in zip(a.preferences, b.preferences, strict=True):
        assert torch.equal(p.log_weights, q.log_weights)
    assert a.violations.keys() == b.violations.keys()
    for k in a.violations:
        assert torch.equal(a.violations[k], b.violations[k])


@needs_numba
@pytest.mark.parametrize("name", sorted(LOOP_CASES))
@pytest.mark.parametrize("dtype", [F32, F64])
def test_compiled_loop_gives_the_python_loop_to_the_bit(monkeypatch, name, dtype):
    """The outer iterations as one compiled run per layout (``_numba.run_segment``, the
    default) and as the Python loop calling the same fused kernels one by one: the same
    weights, multipliers, violations, history, status and counts to the bit, on float32
    and float64 (the compiled loop makes the same calls in the same order, and its
    bookkeeping rounds as Python's does; the checks of the cold blocks are made inside the
    run, which returns after one only where blocks are to be promoted). Also checks that
    the cases meet the loop's events they are there for."""
    prob, opts = LOOP_CASES[name]
    opts = {**opts, "dtype": dtype}
    if dtype == F32 and name == "stuck":
        pytest.skip("its bound is too far below its kernel values for float32")
    segments = []
    rebuilt = []  # tables the checks made in the compiled run rebuilt
    orig = _fused.segment

    def counted(*args):
        before = args[3].cold_reads
        out = orig(*args)
        segments.append(int(out[0]))
        rebuilt.append(args[3].cold_reads - before)
        return out

    checks = []
    orig_check = _fused.cold_check

    def check(*args):
        checks.append(_loop.COMPILED_LOOP)
        return orig_check(*args)

    monkeypatch.setattr(_fused, "segment", counted)
    monkeypatch.setattr(_fused, "cold_check", check)
    a = solve_dual(prob, backend="numba", **opts)
    monkeypatch.setattr(_loop, "COMPILED_LOOP", False)
    b = solve_dual(prob, backend="numba", **opts)
    assert segments, "the compiled loop did not run"
    _assert_same_solve(a, b)
    assert a.evaluations == b.evaluations
    ev = _loop.Event
    if name == "crossing-limit":
        assert a.status == "max_iterations" and segments[-1] == ev.LAST
    if name == "stuck":
        assert a.status == "infeasible" and segments[-1] == ev.DONE
    if name.startswith("crowd"):  # checks made in the run that rebuild blocks
        assert ev.CHECK not in segments and sum(rebuilt) > 0
        assert 0 < checks.count(True) < checks.count(False)  # (the last check: the loop's)
    if name == "crowd":
        assert ev.SHRINK in segments
    if name == "crowd-promote":
        assert ev.PROMOTE in segments


@needs_numba
@pytest.mark.parametrize("name", sorted(LOOP_CASES))
def test_fused_layout_is_the_torch_layout(name):
    """The layout of the live steps from the fused kernel (``_numba.layout_all``) and from
    the tensor operations: every index map, field and run the same, for every step live,
    none, and random subsets."""
    from ergodic_dso.solvers.dual._passes import make_layout

    prob, _ = LOOP_CASES[name]
    with torch.inference_mode():
        tb = build_tables(prob, F64, F64, [None] * prob.A, True)
        g = torch.Generator().manual_seed(0)
        masks = [torch.ones(prob.T, dtype=torch.bool), torch.zeros(prob.T, dtype=torch.bool)]
        masks += [torch.rand(prob.T, generator=g) < 0.5 for _ in range(6)]
        for live in masks:
            a = make_layout(tb, live)
            tb.fused = False
            b = make_layout(tb, live)
            tb.fused = True
            for f in dataclasses.fields(a):
                if f.name in ("hidx", "arrays"):  # (the torch matrix dual's map only)
                    continue
                x, y = getattr(a, f.name), getattr(b, f.name)
                if isinstance(x, torch.Tensor):
                    assert x.dtype == y.dtype and torch.equal(x, y), f.name
                    if x.is_floating_point():  # (-0.0 and 0.0 too)
                        assert torch.equal(x.signbit(), y.signbit()), f.name
                else:
                    assert x == y, f.name


@needs_numba
@pytest.mark.parametrize("kdt", [F32, F64])
@pytest.mark.parametrize("scale", [0.01, 1.0, 30.0])
def test_fused_augmented_coordinates_are_the_torch_ones_to_the_bit(kdt, scale):
    """``_fused.augmented`` (one kernel for planar particles) gives the coordinates of
    ``_kernels.augmented`` to the bit (the same float64 expressions in the same order,
    rounded once to the tables' dtype), for clouds and gaps from 0.01 to 30 units; other
    dimensions go to the tensor operations."""
    g = torch.Generator().manual_seed(int(scale * 100))
    A, T, N, B = 5, 7, 50, 200
    for d in (2, 3):
        xc = scale * torch.randn(A, T, d, N, generator=g, dtype=F64)
        mu = scale * torch.randn(A, T, d, generator=g, dtype=F64)
        ia = torch.randint(0, A, (B,), generator=g)
        ja = (ia + 1) % A
        t = torch.randint(0, T, (B,), generator=g)
        var = torch.rand(B, generator=g, dtype=F64) * 0.5 + 1e-3
        logc = 5.0 * torch.randn(B, generator=g, dtype=F64)
        xa, ya = augmented(xc, ia, ja, t, mu, var, logc, kdt)
        fa, fy = _fused.augmented(xc, ia, ja, t, mu, var, logc, kdt)
        assert fa.shape == xa.shape and fy.shape == ya.shape and fa.dtype == kdt
        assert torch.equal(fa, xa) and torch.equal(fy, ya)


# ------------------------------------------------------------ the cold blocks' grids


def _tile_case(seed, N, S, k, spread):
    """Two clouds of ``N`` planar particles at ``S`` steps, their centres from 0 to 2.5
    kernel widths apart, some particles weightless; ``k`` weight sets."""
    g = torch.Generator().manual_seed(seed)
    var = torch.full((S,), 2 * 0.15**2, dtype=F64)
    sep = torch.linspace(0.0, 2.5, S, dtype=F64) * var.sqrt()
    X = spread * torch.randn(2, S, N, 2, generator=g, dtype=F64)
    X[1, :, :, 0] += sep[:, None]
    X[1, :, : N // 8] = X[1, :, : N // 8].mean(1, keepdim=True)  # a tight cluster
    W = torch.rand(k, 2, S, N, generator=g, dtype=F64)
    W[..., : N // 10] = 0.0
    W = W / W.sum(-1, keepdim=True)
    logc = -torch.log(2 * math.pi * var) + torch.linspace(-1.0, 2.0, S, dtype=F64)
    return X, W, var, logc


@needs_numba
@pytest.mark.parametrize("kdt", [F32, F64])
@pytest.mark.parametrize("cells", [1, 3, 8, 24])
@pytest.mark.parametrize("k", [1, 2])
def test_cold_grids_bound_the_tables(kdt, cells, k):
    """``_fused.tile_bounds``: the grid bounds on a block's overlap (at every weight set)
    and on its two fields (at the last) are at least what the table of the block gives
    (built by the torch path in ``kdt``), for clouds from coincident to far apart, a tight
    cluster, weightless particles and every grid size; and not far above it for
    overlapping clouds on a fine grid (the bound at ``cells = 24`` within 2.5x the overlap
    wherever that is above 1e-3)."""
    N, S = 120, 9
    X, W, var, logc = _tile_case(0, N, S, k, spread=0.2)
    XT = X.transpose(-1, -2).contiguous()  # (2, S, 2, N)
    a = torch.zeros(S, dtype=torch.long)
    b = torch.ones(S, dtype=torch.long)
    t = torch.arange(S)
    ub, c0, d0 = _fused.tile_bounds(XT, XT.amin(-1), XT.amax(-1), W, a, b, t, var, logc, kdt,
                                    cells)  # fmt: skip
    mu = torch.zeros(2, S, 2, dtype=F64)
    xa, ya = augmented(XT, a, b, t, mu, var, logc, kdt)
    tab = torch.empty(S, N, N, dtype=kdt)
    s, c, d = scan(xa, ya, W[:, 0].transpose(0, 1), W[:, 1].transpose(0, 1), kdt, tab)
    s, c, d = s.double(), c[:, -1].double(), d[:, -1].double()
    assert bool((ub >= s).all()), (ub / s).min()
    assert bool((c0 >= c).all()) and bool((d0 >= d).all())
    # the fields' bounds give the overlap's at the last weight set
    wi, wj = W[-1, 0], W[-1, 1]
    assert torch.allclose((wi * c0).sum(-1), ub[:, -1], rtol=1e-12)
    assert torch.allclose((d0 * wj).sum(-1), ub[:, -1], rtol=1e-12)
    if cells == 24:
        big = s > 1e-3
        assert bool(big.any()) and bool((ub[big] <= 2.5 * s[big]).all()), (ub / s)[big].max()


def _grid_cases():
    """The planar loop cases, and warm starts (weights away from the reference: two
    weight sets per block)."""
    out = {n: c for n, c in LOOP_CASES.items() if LOOP_CASES[n][0].d == 2}
    prob = LOOP_CASES["crowd"][0]
    out["crowd-warm"] = (prob, {"warm": True})
    return out


GRID_CASES = _grid_cases()


@needs_numba
@pytest.mark.parametrize("name", sorted(GRID_CASES))
@pytest.mark.parametrize("dtype", [F32, F64])
def test_cold_grids_give_the_same_solve_to_the_bit(monkeypatch, name, dtype):
    """Cold blocks certified by the grids' bounds, not swept (the fused default where
    they pay; here on every problem), against every cold block swept: the same weights,
    multipliers, violations, history, status and message to the bit (the loop compares
    the cold blocks' values only with thresholds and rebuilds a block whenever its bound
    exceeds one; the grids' bounds are at least the swept values). The passes counted may
    differ (a looser bound rebuilds a block more often). Checks that the grids certified
    blocks."""
    prob, opts = GRID_CASES[name]
    opts = {**opts, "dtype": dtype}
    if opts.pop("warm", False):
        opts["warm_start"] = solve_dual(prob, backend="numba", max_iter=2, dtype=dtype)
    certified = []
    orig = _fused.tile_bounds

    def counted(*args):
        out = orig(*args)
        certified.append(int((out[0][:, -1] < 0.9).sum()))
        return out

    monkeypatch.setattr(_fused, "tile_bounds", counted)
    monkeypatch.setattr(_fused, "TILE_MIN_PARTICLES", 0)
    monkeypatch.setattr(_fused, "TILE_MIN_ENTRIES", 0)
    a = solve_dual(prob, backend="numba", **opts)
    monkeypatch.setattr(_fused, "tile_cells", lambda N, blocks: 0)
    b = solve_dual(prob, backend="numba", **opts)
    _assert_same_solve(a, b)
    if name.startswith("crowd"):
        assert sum(certified) > 0


@needs_numba
@pytest.mark.parametrize("name", ["crowd", "crossing-limit", "walls-tight", "stuck"])
def test_compiled_loop_paused_after_every_iteration_gives_the_same_solve(monkeypatch, name):
    """The compiled run pauses (returns to the loop, which calls it again) once its passes
    have read ``_fused.PAUSE_ENTRIES`` table entries; with the budget at one entry it pauses
    before every iteration after its first, and the solve is the same to the bit as one
    without pauses, whatever event follows (checks of the cold blocks, smaller layouts,
    the iteration limit, stuck steps)."""
    prob, opts = LOOP_CASES[name]
    opts = {**opts, "dtype": F64}
    events = []
    orig = _fused.segment

    def counted(*args):
        out = orig(*args)
        events.append(_loop.Event(int(out[0])))
        return out

    monkeypatch.setattr(_fused, "segment", counted)
    a = solve_dual(prob, backend="numba", **opts)
    assert _loop.Event.PAUSE not in events  # the default budget: no pause at these sizes
    events.clear()
    monkeypatch.setattr(_fused, "PAUSE_ENTRIES", 1)
    b = solve_dual(prob, backend="numba", **opts)
    _assert_same_solve(a, b)
    assert a.evaluations == b.evaluations
    pauses = events.count(_loop.Event.PAUSE)
    # at most one iteration per call after a pause: every iteration but those that end in
    # another event (or follow one) starts after a pause
    assert pauses >= a.iterations - (len(events) - pauses) > 0


@needs_numba
def test_compiled_loop_event_codes_are_the_loops():
    K = _fused.kernels()
    names = ["CHECK", "DONE", "DIVERGED", "LAST", "SHRINK", "FAILED", "END", "PAUSE", "PROMOTE"]
    assert [getattr(K, f"_EV_{n}") for n in names] == [_loop.Event[n].value for n in names]


@needs_numba
def test_auto_picks_numba_on_the_cpu_and_torch_when_asked():
    prob = PROBLEMS["crossing"]
    assert _fused.use_fused("auto", torch.device("cpu"))
    assert not _fused.use_fused("torch", torch.device("cpu"))
    calls = []
    orig = _fused.scan

    def counted(*args):
        calls.append(1)
        return orig(*args)

    try:
        _fused.scan = counted
        eds.solve(prob)  # method auto, backend auto
        n_auto = len(calls)
        eds.solve(prob, backend="torch")
        assert n_auto > 0 and len(calls) == n_auto
    finally:
        _fused.scan = orig


def test_bad_backend_is_refused():
    prob = PROBLEMS["crossing"]
    with pytest.raises(ValueError, match="backend must be one of"):
        solve_dual(prob, backend="cuda")
    with pytest.raises(ValueError, match="backend must be one of"):
        eds.solve(prob, method="dual", backend="fast")


def test_solver_runs_without_numba():
    """With numba unimportable the package imports, ``backend="auto"`` runs the torch path
    and ``backend="numba"`` is refused with the reason (a fresh interpreter)."""
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import math, torch, ergodic_dso as eds\n"
        "from ergodic_dso.solvers.dual import _fused, solve_dual\n"
        "g = torch.Generator().manual_seed(0)\n"
        "x = [torch.randn(2, 20, 2, generator=g, dtype=torch.float64) * 0.3 for _ in range(2)]\n"
        "prob = eds.CouplingProblem([eds.ParticlePreference(v, None, 0.2) for v in x],\n"
        "                           max_overlap=0.3)\n"
        "assert _fused.kernels() is None\n"
        "r = eds.solve(prob)\n"
        "assert r.method == 'dual' and r.converged, r\n"
        "try:\n"
        "    solve_dual(prob, backend='numba')\n"
        "except ValueError as e:\n"
        "    assert 'numba' in str(e)\n"
        "else:\n"
        "    raise AssertionError('backend=numba without numba')\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


@needs_numba
def test_compile_kernels_leaves_nothing_to_compile_for_a_solve(monkeypatch):
    """After ``compile_kernels`` (what the planners call once per process), a solve on
    every path of the fused kernels (the cold blocks' grid bounds included, float32 and
    float64, cold and warm-started) compiles no new signature of any kernel: no planning
    call pays a compile."""
    import numba

    from ergodic_dso.solvers.dual import compile_kernels

    compile_kernels()
    K = _fused.kernels()

    def signatures():
        return {n: len(f.signatures) for n in dir(K)
                if isinstance(f := getattr(K, n), numba.core.registry.CPUDispatcher)}  # fmt: skip

    before = signatures()
    monkeypatch.setattr(_fused, "TILE_MIN_PARTICLES", 0)
    monkeypatch.setattr(_fused, "TILE_MIN_ENTRIES", 0)
    prob, _ = LOOP_CASES["crowd-promote"]
    for dtype in (F32, F64):
        first = solve_dual(prob, backend="numba", dtype=dtype, max_iter=3)
        solve_dual(prob, backend="numba", dtype=dtype, warm_start=first)
    after = signatures()
    assert {n: (before[n], after[n]) for n in after if after[n] != before.get(n)} == {}


@needs_numba
@pytest.mark.parametrize("name", ["crowd", "walls", "fixed"])
@pytest.mark.parametrize("dtype", [F32, F64])
def test_fused_layout_entry_and_exit_are_the_tensor_operations(monkeypatch, name, dtype):
    """The compiled path's entry into a layout (``_fused.local_state``: the live steps'
    state gathered into the compiled run's buffers) and exit (``_fused.leave_local``: the
    state written back in place) against the tensor gathers and copies of
    ``_loop._enter`` and ``_loop._leave``: the same local state, objective and violation
    of the other steps, and full state to the bit, with and without a previous step, on
    random subsets of the steps."""
    prob, _ = LOOP_CASES[name]
    g = torch.Generator().manual_seed(1)
    with torch.inference_mode():
        tb = build_tables(prob, dtype, dtype, [None] * prob.A, True)
        full, _, _, _ = _loop._start(prob, tb, None)
        full.lam = torch.rand(full.lam.shape, generator=g, dtype=dtype)
        for trial in range(4):
            live = (torch.rand(prob.T, generator=g) < 0.6).tolist()
            live[trial % prob.T] = True
            full.prev = None if trial % 2 else tuple(
                torch.randn(x.shape, generator=g, dtype=dtype) for x in (full.w, full.c, full.d)
            )  # fmt: skip
            lays, locals_, rests = [], [], []
            for compiled in (True, False):
                monkeypatch.setattr(_loop, "COMPILED_LOOP", compiled)
                lay, st, ro, rv = _loop._enter(tb, full, live)
                lays.append(lay)
                locals_.append(st)
                rests.append((ro, rv))
            a, b = locals_
            assert rests[0] == rests[1]
            for k in ("l", "w", "c", "d", "s", "lam", "lv"):
                assert torch.equal(getattr(a, k), getattr(b, k)), k
            assert (a.prev is None) == (b.prev is None)
            if a.prev is not None:
                assert all(torch.equal(x, y) for x, y in zip(a.prev, b.prev, strict=True))
            # a new local state back into two copies of the full one, by each exit
            new = _loop._Local(
                **{k: torch.randn(getattr(b, k).shape, generator=g, dtype=dtype)
                   for k in ("l", "w", "c", "d", "s", "lam", "lv")},  # fmt: skip
                prev=None if trial % 2 else tuple(
                    torch.randn(x.shape, generator=g, dtype=dtype) for x in b.prev
                ),  # fmt: skip
                steps=b.steps,
            )
            outs = []
            for fused in (True, False):
                f = _loop._State(**{k: getattr(full, k).clone() for k in
                                    ("l", "w", "c", "d", "s", "lam")}, prev=None)  # fmt: skip
                if full.prev is not None:
                    f.prev = tuple(x.clone() for x in full.prev)
                tb.fused = fused
                _loop._leave(tb, f, lays[1], new)
                tb.fused = True
                outs.append(f)
            fa, fb = outs
            for k in ("l", "w", "c", "d", "s", "lam"):
                assert torch.equal(getattr(fa, k), getattr(fb, k)), k
            assert (fa.prev is None) == (fb.prev is None)
            if fa.prev is not None:
                assert all(torch.equal(x, y) for x, y in zip(fa.prev, fb.prev, strict=True))
