"""Where the default dual solve's time goes against this machine's limits, and what the
remaining ideas of issue 18 would buy: one thread, the fused CPU kernels (numba).

* the pass kernel's read rate against the table size: tables that fit the caches against
  tables that stream from memory (what grouping steps so that a group's tables stay in the
  cache could gain at most);
* the block build's entry rate against the fast exp's rate;
* one default ``solve(problem)`` on ``bench_planning.py``'s samples (default (8, 196, 25)):
  every outer step's pass (blocks, MB, ms), the share of the solve the passes take, the
  blocks of live steps that are inactive (multiplier 0, overlap below 0.8 of the bound:
  what dropping them from the passes could save), and the iterations of a solve started
  from its own optimal multipliers (what a better start could save);
* where a default ``solve(problem)``'s time goes by stage (``--sections A,N,T ...``,
  default (2, 256, 20) and (8, 196, 25)): the front (``solve``'s method choice), the
  problem's checks, the tables' build, the outer loop, the result, and the time inside the
  kernels against the rest (the Python and tensor operations around them); means over the
  repeats, the stages and every kernel call from Python timed by wrapping them (about a
  microsecond each);
* the outer loop compiled (one kernel call per layout, the default) against its Python
  body on the same kernels (``--loops A,N,T ...``), and the cold blocks certified by
  grids where that pays (the default) against all of them swept (``--grids A,N,T ...``),
  each in alternating blocks of calls.

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python benchmarks/bench_dual_limits.py [--size A,N,T]

Medians of ``--repeats`` (default 7) runs; quote ratios, not absolute times (this machine
is shared).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _median_time(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def pass_rates(K, N: int, repeats: int) -> list[tuple[int, float, float]]:
    """``(blocks, MB, GB/s)`` of one pass (two weight sets) over tables of ``N x N`` float32."""
    rng = np.random.default_rng(0)
    sizes = (8, 26, 52, 130, 260)
    big = rng.random((max(sizes), N, N), dtype=np.float32)
    out = []
    for B in sizes:
        blk = np.arange(B, dtype=np.int64)
        bi, bj = np.zeros(B, np.int64), np.ones(B, np.int64)
        W = rng.random((2, 2, N)).astype(np.float32)
        sel = np.ones(B, np.bool_)
        c = np.zeros((B, 2, N), np.float32)
        d = np.zeros_like(c)
        dt = _median_time(lambda B=B, blk=blk, bi=bi, bj=bj, W=W, sel=sel, c=c, d=d:
                          K.pass_blocks(big, blk, bi, bj, W, sel, c, d), repeats)  # fmt: skip
        mb = B * N * N * 4 / 1e6
        out.append((B, mb, mb / 1e3 / dt))
    return out


def build_rates(K, N: int, repeats: int) -> dict:
    """Entries per second of the block build (exponent, fast exp, both products, stored)
    and of the fast exp alone, G/s."""
    rng = np.random.default_rng(0)
    B = 8
    xt = (0.5 * rng.normal(size=(B, 4, N))).astype(np.float32)
    ya = (0.5 * rng.normal(size=(B, 4, N))).astype(np.float32)
    table = np.empty((B, N, N), np.float32)
    wi = np.full((B, 1, N), 1.0 / N, np.float32)
    wj = wi.copy()
    c, d = np.zeros((B, 1, N), np.float32), np.zeros((B, 1, N), np.float32)
    s = np.zeros((B, 1), np.float32)
    floor = np.float32(-87.0)
    build = _median_time(lambda: K.build_blocks(xt, ya, floor, wi, wj, table, True, c, d, s),
                         repeats)  # fmt: skip
    x = np.linspace(-20.0, 2.0, 1 << 18).astype(np.float32)
    y = np.empty_like(x)
    ex = _median_time(lambda: K.exp_into(x, y), repeats)
    return {"build": B * N * N / build / 1e9, "exp": x.size / ex / 1e9}


def solve_anatomy(size: tuple[int, int, int], repeats: int) -> dict:
    """The default solve at ``size``: its passes, their share of the time, the inactive
    blocks in them, and a start from the optimal multipliers."""
    import bench_planning as bp
    import torch
    from distnav_adapter import make_test_particles

    import ergodic_dso as eds
    from ergodic_dso.solvers.dual import _fused, _loop

    A, N, T = size
    parts = bp.particle_priors(make_test_particles(A, N, T, seed=0), 0.3 / 2**0.5,
                               dtype=torch.float32)  # fmt: skip
    bound = 0.25 * bp.prior_max_overlap(parts)
    rows: list[tuple[int, int, float]] = []
    orig = _fused.advance

    def advance(tb, lay, st, lt, keep, opts, floor):
        live = torch.tensor(keep, dtype=torch.bool)[lay.bt]
        nb = lay.bt.numel()
        idle = live & (st.lam[:nb] <= 0) & (st.s[:nb] < 0.8)
        t0 = time.perf_counter()
        orig(tb, lay, st, lt, keep, opts, floor)
        rows.append((int(live.sum()), int(idle.sum()), time.perf_counter() - t0))

    def solve():
        return eds.solve(bp.build_particle_problem(parts, bound))

    whole = _median_time(solve, repeats)
    _loop.COMPILED_LOOP = False  # one call per pass (the compiled loop's passes to the bit)
    try:
        solve()  # (the kernels' first calls from Python load them from numba's cache)
        _fused.advance = advance
        res = solve()
    finally:
        _fused.advance = orig
        _loop.COMPILED_LOOP = True
    warm = eds.solve(bp.build_particle_problem(parts, bound), method="dual",
                     multipliers=res.multipliers)  # fmt: skip
    return {"seconds": whole, "passes": rows, "iterations": res.iterations,
            "objective": res.objective, "warm_iterations": warm.iterations,
            "warm_objective": warm.objective, "N": N}  # fmt: skip


def solve_sections(size: tuple[int, int, int], repeats: int) -> dict:
    """Mean milliseconds per default ``solve(problem)`` at ``size`` and per stage of it:
    ``front`` (``solve`` around ``solve_dual``), ``checks`` (``check_problem``, the
    kernel-ratio test included), ``tables`` (``build_tables``), ``loop`` (``run_loop``),
    ``result`` (``_finish``); the rest of ``solve_dual`` is ``other``. Also ``kernels``,
    the time inside the numba kernels called from Python (each call timed), and
    ``outside``, the rest of the solve: its Python and tensor operations."""
    import bench_planning as bp
    import torch
    from distnav_adapter import make_test_particles

    import ergodic_dso as eds
    from ergodic_dso.solvers import _front
    from ergodic_dso.solvers.dual import _solver

    A, N, T = size
    parts = bp.particle_priors(make_test_particles(A, N, T, seed=0), 0.3 / 2**0.5,
                               dtype=torch.float32)  # fmt: skip
    bound = 0.25 * bp.prior_max_overlap(parts)
    names = {"check_problem": "checks", "build_tables": "tables", "run_loop": "loop",
             "_finish": "result"}  # fmt: skip
    acc = dict.fromkeys(["dual", "checks", "tables", "loop", "result"], 0.0)

    def timed(fn, key):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                acc[key] += time.perf_counter() - t0
        return wrapper

    def solve():
        return eds.solve(bp.build_particle_problem(parts, bound))

    for _ in range(3):  # warm-up: lazy imports, numba loads
        solve()
    saved = {n: getattr(_solver, n) for n in names}
    front_dual = _front.SOLVERS["dual"]
    # the kernels as Python calls them (their calls from compiled code are bound already)
    from numba.core.registry import CPUDispatcher

    from ergodic_dso.solvers.dual import _fused

    K = _fused.kernels()
    kernels = {n: f for n in dir(K) if isinstance(f := getattr(K, n), CPUDispatcher)}
    acc["kernels"] = 0.0
    total = 0.0
    try:
        for n, key in names.items():
            setattr(_solver, n, timed(saved[n], key))
        _front.SOLVERS["dual"] = timed(front_dual, "dual")
        for n, f in kernels.items():
            setattr(K, n, timed(f, "kernels"))
        for _ in range(repeats):
            t0 = time.perf_counter()
            solve()
            total += time.perf_counter() - t0
    finally:
        for n, fn in saved.items():
            setattr(_solver, n, fn)
        _front.SOLVERS["dual"] = front_dual
        for n, f in kernels.items():
            setattr(K, n, f)
    dual = acc.pop("dual")
    acc["front"] = total - dual
    acc["other"] = dual - sum(acc[k] for k in ("checks", "tables", "loop", "result"))
    acc["outside"] = total - acc["kernels"]
    return {"total": 1e3 * total / repeats, **{k: 1e3 * v / repeats for k, v in acc.items()}}


def _alternate(size: tuple[int, int, int], blocks: int, calls: int, setting) -> dict:
    """A default ``solve(problem)`` at ``size`` under ``setting(True)`` and
    ``setting(False)`` (two ways to the same numbers), in alternating blocks of ``calls``
    calls; medians over all calls (ms) and the median of the per-block ratios (off / on).
    ``setting(None)`` restores the default."""
    import bench_planning as bp
    import torch
    from distnav_adapter import make_test_particles

    import ergodic_dso as eds

    A, N, T = size
    parts = bp.particle_priors(make_test_particles(A, N, T, seed=0), 0.3 / 2**0.5,
                               dtype=torch.float32)  # fmt: skip
    prob = bp.build_particle_problem(parts, 0.25 * bp.prior_max_overlap(parts))
    times: dict[bool, list[float]] = {True: [], False: []}
    ratios = []
    try:
        for flag in (True, False):  # warm-up: numba loads
            setting(flag)
            eds.solve(prob)
        for b in range(blocks):
            med = {}
            for flag in (True, False) if b % 2 == 0 else (False, True):
                setting(flag)
                ts = []
                for _ in range(calls):
                    t0 = time.perf_counter()
                    eds.solve(prob)
                    ts.append(time.perf_counter() - t0)
                times[flag] += ts
                med[flag] = statistics.median(ts)
            ratios.append(med[False] / med[True])
    finally:
        setting(None)
    return {"on": 1e3 * statistics.median(times[True]),
            "off": 1e3 * statistics.median(times[False]),
            "ratio": statistics.median(ratios), "ratio_min": min(ratios),
            "ratio_max": max(ratios)}  # fmt: skip


def loop_paths(size: tuple[int, int, int], blocks: int, calls: int) -> dict:
    """The outer iterations compiled (one call per layout, the default: ``on``) against
    the Python loop over the same fused kernels (one call per kernel; the same numbers to
    the bit: ``off``), :func:`_alternate`."""
    from ergodic_dso.solvers.dual import _loop

    def setting(flag):
        _loop.COMPILED_LOOP = True if flag is None else flag

    return _alternate(size, blocks, calls, setting)


def grid_paths(size: tuple[int, int, int], blocks: int, calls: int) -> dict:
    """The cold blocks certified by their grids' bounds where those pay (the default:
    ``on``) against every cold block swept (``off``; the same numbers to the bit),
    :func:`_alternate`; ``certified`` the cold blocks the grids certify (of ``cold``)."""
    from ergodic_dso.solvers.dual import _fused, _tables

    default = _fused.tile_cells
    seen = {}
    scan_cold = _tables._scan_cold

    def counted(geo, blk, xa, *args):
        out = scan_cold(geo, blk, xa, *args)
        seen["cold"] = xa.shape[0] - blk.n_hot
        return out

    bounds = _fused.tile_bounds

    def certified(*args):
        out = bounds(*args)
        seen["certified"] = int(((out[0][:, -1] < _tables.HOT) & (out[0][:, 0] <= 1.0)).sum())
        return out

    def setting(flag):
        _fused.tile_cells = default if flag or flag is None else (lambda N, blocks: 0)

    _tables._scan_cold, _fused.tile_bounds = counted, certified
    try:
        out = _alternate(size, blocks, calls, setting)
    finally:
        _tables._scan_cold, _fused.tile_bounds = scan_cold, bounds
    return {**out, "cold": seen.get("cold", 0), "certified": seen.get("certified", 0)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="8,196,25", help="A,N,T of the solve (default 8,196,25)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--sections", nargs="*", default=["2,256,20", "8,196,25"],
                    help="A,N,T sizes of the stage breakdown (default 2,256,20 8,196,25)")
    ap.add_argument("--loops", nargs="*", default=["2,256,20", "4,256,20", "8,196,25"],
                    help="A,N,T sizes of the compiled loop against the Python loop "
                         "(default 2,256,20 4,256,20 8,196,25; none: skipped)")  # fmt: skip
    ap.add_argument("--grids", nargs="*", default=["2,256,20", "4,256,20", "8,196,25"],
                    help="A,N,T sizes of the cold blocks' grids against sweeping them all "
                         "(default 2,256,20 4,256,20 8,196,25; none: skipped)")  # fmt: skip
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.split(","))
    if len(size) != 3 or min(size) < 1:
        ap.error(f"--size must be three positive integers A,N,T, got {args.size!r}")
    import torch

    torch.set_num_threads(1)
    from ergodic_dso.solvers.dual import _fused

    K = _fused.kernels()
    if K is None:
        sys.exit("this benchmark times the fused kernels: install numba (pip install numba)")
    import bench_planning as bp

    floor = bp.machine_floor()
    print(f"memory read {floor['read_gbs']:.1f} GB/s, fast exp {floor['exp_gps']:.2f} G/s "
          f"(machine_floor, one thread)")  # fmt: skip
    N = size[1]
    print(f"\npass kernel, {N} x {N} float32 tables, two weight sets:")
    rates = pass_rates(K, N, args.repeats)
    for B, mb, gbs in rates:
        print(f"  {B:4d} blocks {mb:6.1f} MB  {gbs:5.1f} GB/s")
    cached = max(g for _, mb, g in rates if mb <= 8.5)
    print(f"  in cache (<= 8 MB) / from memory ({rates[-1][1]:.0f} MB): "
          f"{cached / rates[-1][2]:.2f}x")  # fmt: skip
    br = build_rates(K, N, args.repeats)
    print(f"\nblock build {br['build']:.2f} G entries/s, fast exp alone {br['exp']:.2f} G/s "
          f"({br['exp'] / br['build']:.2f}x)")  # fmt: skip
    an = solve_anatomy(size, args.repeats)
    p = an["passes"]
    t_pass = sum(r[2] for r in p)
    blocks = sum(r[0] for r in p)
    idle = sum(r[1] for r in p)
    mb = blocks * N * N * 4 / 1e6
    print(f"\ndefault solve at {size}: {1e3 * an['seconds']:.1f} ms (median), "
          f"{an['iterations']} outer steps, objective {an['objective']:.4f}")  # fmt: skip
    print(f"  passes: {len(p)}, {blocks} block reads ({mb:.0f} MB), {1e3 * t_pass:.1f} ms "
          f"({t_pass / an['seconds']:.0%} of the solve, {mb / 1e3 / t_pass:.1f} GB/s); "
          f"at the memory read rate alone {mb / floor['read_gbs']:.1f} ms")  # fmt: skip
    print(f"  inactive block reads (multiplier 0, overlap < 0.8): {idle} ({idle / blocks:.0%})")
    print(f"  started from its own optimal multipliers: {an['warm_iterations']} outer steps "
          f"(objective {an['warm_objective']:.4f})")  # fmt: skip
    print("  per pass: blocks, inactive, ms")
    for r in p:
        print(f"    {r[0]:4d} {r[1]:4d} {1e3 * r[2]:6.2f}")
    print("\nwhere a default solve's time goes (mean ms per call, share):")
    for spec in args.sections:
        sz = tuple(int(v) for v in spec.split(","))
        if len(sz) != 3 or min(sz) < 1:
            ap.error(f"--sections takes A,N,T sizes, got {spec!r}")
        sec = solve_sections(sz, max(args.repeats, 20))
        parts = ", ".join(f"{k} {sec[k]:.2f} ({sec[k] / sec['total']:.0%})"
                          for k in ("front", "checks", "tables", "loop", "result", "other"))
        print(f"  {sz}: {sec['total']:.2f} ms: {parts}")
        print(f"    in the kernels {sec['kernels']:.2f} ({sec['kernels'] / sec['total']:.0%}), "
              f"outside them {sec['outside']:.2f} ({sec['outside'] / sec['total']:.0%})")
    sides = {
        "loops": ("the outer loop compiled against its Python body on the same kernels",
                  "compiled", "Python loop", loop_paths),
        "grids": ("the cold blocks certified by grids against all of them swept",
                  "grids", "swept", grid_paths),
    }  # fmt: skip
    for opt, (title, on, off, paths) in sides.items():
        specs = getattr(args, opt)
        if specs:
            print(f"\n{title} (medians, ms; {off} / {on} per block of calls):")
        for spec in specs:
            sz = tuple(int(v) for v in spec.split(","))
            if len(sz) != 3 or min(sz) < 1:
                ap.error(f"--{opt} takes A,N,T sizes, got {spec!r}")
            r = paths(sz, 6, max(args.repeats, 5))
            extra = (f"; {r['certified']} of {r['cold']} cold blocks certified"
                     if "cold" in r else "")  # fmt: skip
            print(f"  {sz}: {on} {r['on']:.2f}, {off} {r['off']:.2f}: {r['ratio']:.2f}x "
                  f"({r['ratio_min']:.2f} to {r['ratio_max']:.2f}){extra}")


if __name__ == "__main__":
    main()
