"""Planning-call benchmark: our solvers against DistNav on the same trajectory samples.

Run from the repository root::

    python benchmarks/bench_planning.py                      # full run (tens of minutes)
    python benchmarks/bench_planning.py --quick              # 1 size, 2 repeats (CI smoke)
    python benchmarks/bench_planning.py --batched --json out.json

For each size ``(A, N, T)`` it draws ``make_test_particles(A, N, T, seed)`` (agents on a
circle walking to antipodal points, see ``distnav_adapter``) and times one planning call,
the median of ``--repeats`` calls after a warm-up of 0.5 s, each call on a fresh problem
(kernels cached inside a call count, none carry over between calls), of

* ``dsc-particle``: ``solve(method="dual")``, particles fixed at the samples, per-step
  log-weights optimised, KL to the uniform prior weights, per-step overlap constraints;
* ``dsc-gaussian``: Gaussian priors moment-matched to the particles' kernel density
  surrogates, means and covariances optimised, the same bound;
* ``ibr``: ``solve(method="ibr")`` with as many sweeps as DistNav's call;
* ``distnav``: ``distnav.prepare() + optimize()`` (``--iters`` sweeps), timed in a separate
  process that never imports torch (torch's and numba's OpenMP runtimes oversubscribe the
  cores; see ``NOTES_distnav.md``).

The "equivalent collision function" is printed in the header. It then fits how the time of
``dsc-particle`` and ``dsc-gaussian`` grows with ``N``, ``A`` and ``T`` (log-log least
squares), measures peak memory (the peak RSS of one solve above the RSS before it, in a
fresh process: ``VmHWM`` reset through ``/proc/self/clear_refs``),
times ``dsc-gaussian`` with 2 agents and ``T = 25`` under the closed-loop settings of
``PlannerConfig`` (cold, warm-started from its own solution, and receding horizon), and
with ``--batched`` times ``solve_batch`` against one-by-one solves. ``dsc-particle`` is also
compared with DistNav interleaved (``--paired-rounds``: both timed in alternating blocks,
DistNav in a persistent subprocess), so that a shared machine's drifts hit both alike;
``--case-study`` times every planning call of the closed loop, after a probe of how long
the machine stalls a fixed small workload, once per ``--case-study-solve-threads`` value
(``PlannerConfig.solve_threads``: the plans are the same for any; the times of the others
are printed as ratios to the first value's).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import distnav_adapter as da  # noqa: E402  (numpy only at import; numba/distnav lazily)

SIZES = [(2, 256, 20), (4, 256, 20), (8, 196, 25)]
SCALING = {
    "N": [(2, n, 20) for n in (64, 128, 256, 512)],
    "A": [(a, 128, 20) for a in (2, 4, 8)],
    "T": [(2, 128, t) for t in (10, 20, 40)],
}
# The closed-loop solver settings (PlannerConfig defaults), used for every planning call.
CLOSED_LOOP = ("tol", "ftol", "gtol", "max_outer", "max_inner")


def closed_loop(kind: str) -> dict:
    """The closed loop's solver options for ``dsc-gaussian`` or ``dsc-particle``, as the
    strategies call :func:`ergodic_dso.solve`: ``dsc-particle`` the dual solver
    (``method="dual"``) at the closed loop's ``tol`` and ``dual_max_iter``; ``dsc-gaussian``
    and ``dsc-particle-al`` (the augmented Lagrangian on the particle problem, for
    reference) the PlannerConfig settings plus the initial penalty (``Strategy.penalty``;
    10 for particles, what the particle strategy used with the AL)."""
    from ergodic_dso.navigation.strategies import STRATEGIES, PlannerConfig

    cfg = PlannerConfig()
    if kind == "dsc-particle":
        return {"method": "dual", "tol": cfg.tol, "max_iter": cfg.dual_max_iter}
    opts = {k: getattr(cfg, k) for k in CLOSED_LOOP}
    if kind == "dsc-particle-al":
        opts["penalty"] = 10.0
        opts["method"] = "al"
    else:
        opts["penalty"] = float(STRATEGIES[kind].penalty)
    return opts


# ------------------------------------------------------------------------------ set-up


def _torch():
    import torch

    return torch


def machine_info(threads: int | None = None) -> dict:
    """CPU model, core count, library versions and thread settings."""
    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    info = {
        "cpu": model,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }
    try:
        root = os.path.dirname(HERE)
        rev = subprocess.run(
            ["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", root, "status", "--porcelain", "--", "ergodic_dso", "kernels"],
            capture_output=True,
            text=True,
        ).stdout.strip()
        info["git"] = rev + (" (uncommitted changes in the library)" if dirty else "")
    except OSError:
        pass
    if "torch" in sys.modules or threads is not None:
        torch = _torch()
        info["torch"] = torch.__version__
        info["torch_threads_solve"] = threads
        info["torch_threads_default"] = torch.get_num_threads()
        if torch.cuda.is_available():
            info["gpu"] = torch.cuda.get_device_name(0)
    return info


def particle_priors(particles: np.ndarray, bandwidth: float, dtype=None, device="cpu"):
    """One ``ParticlePreference`` per agent from ``(A, N, T, 2)`` samples, uniform weights."""
    torch = _torch()
    import ergodic_dso as eds

    x = torch.as_tensor(particles, dtype=dtype or torch.float64, device=device)
    x = x.permute(0, 2, 1, 3).contiguous()  # (A, T, N, 2)
    return [eds.ParticlePreference(x[a], None, bandwidth) for a in range(x.shape[0])]


def gaussian_priors(parts):
    """Gaussians with each particle surrogate's per-step mean and covariance
    (sample covariance + ``h^2 I``)."""
    import ergodic_dso as eds

    return [eds.GaussianPreference(p.mean(), p.covariance()) for p in parts]


def prior_max_overlap(priors) -> float:
    """``max_{t, i<j} <P_i^t, P_j^t>`` of the priors (density units)."""
    import ergodic_dso as eds

    A = len(priors)
    return max(
        float(eds.overlap(priors[i], priors[j]).max()) for i in range(A) for j in range(i + 1, A)
    )


def _sync(device: str) -> None:
    if device == "cuda":
        _torch().cuda.synchronize()


WARM_UP_S = 0.5  # warm-up: calls until this much wall time has passed (at least one)


def warm_up_calls(call, seconds: float = WARM_UP_S) -> int:
    """Call ``call()`` until ``seconds`` of wall time have passed, at least once; returns
    the number of calls. On this shared machine the first few calls of a size can run at
    half speed for a while (measured: 7 calls at 18-20 ms, then 11 ms), so one warm-up
    call is not enough; the same rule applies to DistNav and to ours."""
    n, end = 0, time.perf_counter() + seconds
    while n == 0 or time.perf_counter() < end:
        call()
        n += 1
    return n


def time_calls(build, run, repeats: int, device: str = "cpu"):
    """Median wall time (s) of ``run(build())`` over ``repeats`` calls after the warm-up
    (:func:`warm_up_calls`); returns (median, min, list of seconds, last result)."""

    def once():
        run(build())
        _sync(device)

    warm_up_calls(once)
    ts, res = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = run(build())
        _sync(device)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), min(ts), ts, res


# -------------------------------------------------------------------- DistNav (no torch)


def run_distnav_subprocess(args, sizes) -> dict | None:
    """DistNav's calls at every size, timed by :func:`_distnav_server` (a process that never
    imports torch) after the same warm-up as ours: the seconds of ``--repeats`` calls, the
    medians of their prepare/optimise split, the last call's weights and the expected
    collision cost of uniform and of DistNav's weights."""
    try:
        import distnav  # noqa: F401
        import numba  # noqa: F401
    except ImportError as exc:
        print(f"DistNav not available ({exc}); skipped")
        return None
    server = _DistNavServer(args)
    try:
        out = {k: server.info[k] for k in ("numba", "threads", "layer", "warm_up_s")}
        out["sizes"] = {}
        for A, N, T in sizes:
            server.time(A, N, T, 0, warm=True)
            out["sizes"][f"{A},{N},{T}"] = server.request(A, N, T, args.repeats, details=True)
    finally:
        server.close()
    return out


def _distnav_server(args) -> None:
    """A DistNav timing server (torch never imported): after the warm-up it reads requests
    ``{"A", "N", "T", "repeats"}`` (JSON lines on stdin; ``"warm_up"``: call for 0.5 s
    first, as :func:`time_calls` does; ``"details"``: add the prepare/optimise split, the
    weights and the expected collision costs) and answers each with the seconds of that
    many calls (JSON lines on the original stdout; DistNav's own prints go to stderr). Lets
    the parent alternate DistNav's calls with ours."""
    import numba

    proto = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)  # DistNav prints 'preparation finished.' on stdout
    sys.stdout = sys.stderr
    warm = da.warm_up(args.width)
    info = {
        "numba": numba.__version__,
        "threads": numba.config.NUMBA_NUM_THREADS,
        "layer": numba.config.THREADING_LAYER,
    }
    proto.write(json.dumps({"ready": True, "warm_up_s": warm, **info}) + "\n")
    proto.flush()
    cache = {}
    for line in sys.stdin:
        req = json.loads(line)
        if req.get("quit"):
            break
        key = (req["A"], req["N"], req["T"])
        if key not in cache:
            cache[key] = da.make_test_particles(*key, args.seed)
        p = cache[key]
        if req.get("warm_up"):
            warm_up_calls(lambda p=p: da.run_distnav(p, args.width, args.iters))
            proto.write(json.dumps({"seconds": []}) + "\n")
            proto.flush()
            continue
        ts, prep, opt, w = [], [], [], None
        for _ in range(req["repeats"]):
            w, sec, info = da.run_distnav(p, args.width, args.iters, return_info=True)
            ts.append(sec)
            prep.append(info["prepare_s"])
            opt.append(info["optimize_s"])
        ans = {"seconds": ts}
        if req.get("details"):
            table = da.collision_table(p, args.width)
            ans.update(
                prepare_s=statistics.median(prep),
                optimize_s=statistics.median(opt),
                weights=w.tolist(),
                E_uniform=da.expected_collision(table),
                E_distnav=da.expected_collision(table, w),
            )
        proto.write(json.dumps(ans) + "\n")
        proto.flush()


class _DistNavServer:
    """The parent's end of :func:`_distnav_server`."""

    def __init__(self, args):
        cmd = [sys.executable, os.path.abspath(__file__), "--distnav-server"]
        cmd += ["--width", str(args.width), "--iters", str(args.iters), "--seed", str(args.seed)]
        threads = args.threads if args.distnav_threads is None else args.distnav_threads
        env = dict(os.environ, NUMBA_NUM_THREADS=str(threads))
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
        self.info = json.loads(self.proc.stdout.readline())

    def request(self, A: int, N: int, T: int, repeats: int, **flags) -> dict:
        """One request (see :func:`_distnav_server`); its answer."""
        req = {"A": A, "N": N, "T": T, "repeats": repeats, **flags}
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def time(self, A: int, N: int, T: int, repeats: int, warm: bool = False) -> list[float]:
        """The seconds of ``repeats`` calls (none, after a warm-up, with ``warm``)."""
        return self.request(A, N, T, repeats, warm_up=warm)["seconds"]

    def close(self) -> None:
        try:
            self.proc.stdin.write(json.dumps({"quit": True}) + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            pass
        self.proc.wait(timeout=60)


#: The solver calls of the interleaved comparison (``--paired-solvers``): name -> options of
#: ``solve(problem, **options)``. ``default`` is ``solve(problem)`` as it stands (method
#: "auto", which picks the dual solver here, its default tolerance 1e-4 and kernels:
#: numba's where installed); ``closed-loop`` the strategies' call (``method="dual"``, ``tol``
#: 1e-2); the ``torch`` variants force the torch kernels, the solver before the fused ones.
PAIRED = {
    "default": {},
    "default-torch": {"backend": "torch"},
    "closed-loop": {"method": "dual", "tol": 1e-2, "max_iter": 200},
    "closed-loop-torch": {"method": "dual", "tol": 1e-2, "max_iter": 200, "backend": "torch"},
}


def machine_floor(read_mb: int = 256) -> dict:
    """This machine's limits for the dual solver's two hot loops, one thread, now: the
    memory read rate (a vectorised sum over ``read_mb`` MB of float32, far beyond the
    caches; GB/s) and the exp rate (numba's fast exp, the one the fused tables use, on an
    array that sits in the L2 cache; and ``torch.exp`` for reference; G/s); medians of 5.
    Without numba, numpy's sum and ``torch.exp``."""
    torch = _torch()
    from ergodic_dso.solvers.dual import _fused

    K = _fused.kernels()
    big = np.ones(read_mb * (1 << 20) // 4, dtype=np.float32)
    x = np.linspace(-20.0, 2.0, 1 << 18).astype(np.float32)
    out = np.empty_like(x)
    xt, outt = torch.from_numpy(x), torch.from_numpy(out)
    if K is not None:
        K.exp_into(x, out)
        K.read_sum(big)

    def rate(fn, n, reps=5):
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return n / statistics.median(ts)

    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        read = rate((lambda: K.read_sum(big)) if K else (lambda: big.sum()), big.nbytes)
        torch_exp = rate(lambda: [torch.exp(xt, out=outt) for _ in range(10)], 10 * x.size)
        fast_exp = rate(lambda: [K.exp_into(x, out) for _ in range(10)], 10 * x.size) if K else None
    finally:
        torch.set_num_threads(saved)
    return {
        "read_gbs": read / 1e9,
        "exp_gps": (fast_exp or torch_exp) / 1e9,
        "torch_exp_gps": torch_exp / 1e9,
        "fast_exp_gps": None if fast_exp is None else fast_exp / 1e9,
    }


def solve_work(problem, options: dict) -> dict:
    """The work of one dual solve of ``problem``: table entries built (each an ``exp``)
    and table bytes read by the passes, counted on the fused kernels' entry points (the
    torch path does the same work). The floor of that solve on this machine is ``entries
    / exp rate + bytes / read rate`` (:func:`machine_floor`): its exps and one read of
    every table a pass reads, nothing else. Counted with the loop's Python body (one call
    per kernel), whose passes are the compiled loop's to the bit."""
    import ergodic_dso as eds
    from ergodic_dso.solvers.dual import _fused, _loop

    count = {"entries": 0, "bytes": 0}
    orig = {k: getattr(_fused, k) for k in ("scan", "pass_local", "advance")}

    def scan(xa, ya, wi, wj, kdt, table):
        count["entries"] += xa.shape[0] * xa.shape[1] * xa.shape[1]
        return orig["scan"](xa, ya, wi, wj, kdt, table)

    def pass_local(tb, lay, W, sel=None, fill=None):
        n = lay.blk.numel() if sel is None else int(sel.sum())
        count["bytes"] += n * tb.N * tb.N * tb.hot.K.element_size()
        return orig["pass_local"](tb, lay, W, sel, fill)

    def advance(tb, lay, st, lt, keep, opts, floor):
        live = torch.tensor(keep, dtype=torch.bool)[lay.bt]
        count["bytes"] += int(live.sum()) * tb.N * tb.N * tb.hot.K.element_size()
        return orig["advance"](tb, lay, st, lt, keep, opts, floor)

    torch = _torch()
    compiled = _loop.COMPILED_LOOP
    try:
        _fused.scan, _fused.pass_local, _fused.advance = scan, pass_local, advance
        _loop.COMPILED_LOOP = False
        res = eds.solve(problem, **{**options, "backend": "numba"})
    finally:
        _loop.COMPILED_LOOP = compiled
        for k, v in orig.items():
            setattr(_fused, k, v)
    return {**count, "evaluations": res.evaluations, "iterations": res.iterations}


def bench_paired(args, sizes, device, dtype) -> dict | None:
    """Our solver calls (``--paired-solvers``, :data:`PAIRED`) against DistNav,
    interleaved: ``--paired-rounds`` rounds, each timing, per size, ``--paired-calls``
    DistNav calls (in a persistent subprocess, warmed up for each block) and then as many
    of each of ours; each round also measures the machine's floor (:func:`machine_floor`).
    Both see the same state of a shared machine, so the ratio of the medians (and the
    median of the per-round ratios) is less exposed to its drifts than two blocks timed
    minutes apart. Each call's floor is the work of the solve (:func:`solve_work`) at the
    round's medians of the read and exp rates."""
    try:
        import distnav  # noqa: F401
        import numba  # noqa: F401
    except ImportError as exc:
        print(f"paired comparison skipped: {exc} (pip install -e '.[bench]')", flush=True)
        return None
    import ergodic_dso as eds

    torch = _torch()
    h = args.width / math.sqrt(2.0)
    names = list(args.paired_solvers)
    # the same resources for both, and no idle OpenMP threads of ours spinning on the cores
    # while DistNav runs: torch on --threads threads for the whole comparison
    saved = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    server = _DistNavServer(args)
    floors = []
    try:
        setup = {}
        for A, N, T in sizes:
            parts = particle_priors(da.make_test_particles(A, N, T, args.seed), h, dtype, device)
            bound = args.bound_fraction * prior_max_overlap(parts)
            work = {}
            if device == "cpu":
                for name in names:
                    opts = {k: v for k, v in PAIRED[name].items() if k != "backend"}
                    work[name] = solve_work(build_particle_problem(parts, bound), opts)
            setup[(A, N, T)] = (parts, bound, work)
        out = {
            key: {"distnav": [], **{n: [] for n in names}, "round_ratios": {n: [] for n in names},
                  "result": {}}
            for key in setup
        }  # fmt: skip
        k = args.paired_calls
        for _ in range(args.paired_rounds):
            if device == "cpu":
                floors.append(machine_floor())
            for key, (parts, bound, _) in setup.items():
                server.time(*key, 0, warm=True)  # each block warmed up, as time_calls does
                dn = server.time(*key, k)
                o = out[key]
                o["distnav"] += dn
                for name in names:
                    opts = PAIRED[name]
                    _, _, ours, res = time_calls(
                        lambda parts=parts, bound=bound: build_particle_problem(parts, bound),
                        lambda p, opts=opts: eds.solve(p, threads=args.threads, **opts),
                        k,
                        device,
                    )
                    o[name] += ours
                    o["round_ratios"][name].append(statistics.median(dn) / statistics.median(ours))
                    o["result"][name] = res
    finally:
        server.close()
        torch.set_num_threads(saved)
    floor = None
    if floors:
        floor = {
            key: statistics.median(f[key] for f in floors)
            for key in ("read_gbs", "exp_gps", "torch_exp_gps")
        }
    rows = []
    for (A, N, T), o in out.items():
        dn = statistics.median(o["distnav"])
        work = setup[(A, N, T)][2]
        for name in names:
            ours = statistics.median(o[name])
            res = o["result"][name]
            row = {
                "A": A, "N": N, "T": T, "solver": name, "options": PAIRED[name],
                "method": res.method, "calls": len(o[name]), "ms": 1e3 * ours,
                "distnav_ms": 1e3 * dn, "ratio": dn / ours,
                "round_ratio_median": statistics.median(o["round_ratios"][name]),
                "round_ratio_min": min(o["round_ratios"][name]),
                "round_ratio_max": max(o["round_ratios"][name]),
                "max_violation": res.max_violation, "status": str(res.status),
                "evaluations": res.evaluations,
            }  # fmt: skip
            if floor and name in work:
                w = work[name]
                f_ms = 1e3 * (w["entries"] / (floor["exp_gps"] * 1e9)
                              + w["bytes"] / (floor["read_gbs"] * 1e9))  # fmt: skip
                row.update(floor_ms=f_ms, over_floor=1e3 * ours / f_ms, work=w)
            rows.append(row)
            print(
                f"  paired ({A}, {N}, {T}) {name}: {1e3 * ours:.1f} ms, DistNav "
                f"{1e3 * dn:.1f} ms, {dn / ours:.2f}x"
                + (f", {row['over_floor']:.2f}x the floor" if "over_floor" in row else ""),
                flush=True,
            )
    return {
        "rounds": args.paired_rounds, "calls_per_round": k, "rows": rows, "floor": floor,
        "floors": floors,
    }  # fmt: skip


# -------------------------------------------------------------------------- our solvers


def build_particle_problem(parts, bound):
    import ergodic_dso as eds

    return eds.CouplingProblem(parts, optimize=["weights"] * len(parts), max_overlap=bound)


def build_gaussian_problem(gauss, bound):
    import ergodic_dso as eds

    return eds.CouplingProblem(gauss, optimize=["mean+cov"] * len(gauss), max_overlap=bound)


def evaluate_trajectory_weights(parts, bound, weights: np.ndarray) -> dict:
    """DistNav's per-trajectory weights ``(A, N)`` put into our per-step problem (the same
    weights at every step): their max relative violation of our bound and their KL."""
    torch = _torch()

    prob = build_particle_problem(parts, bound)
    prefs = []
    for a, p in enumerate(parts):
        lw = torch.log(torch.as_tensor(weights[a], dtype=p.dtype, device=p.device))
        prefs.append(p.with_weights(lw.expand(p.T, -1).clamp_min(-1e30)))
    with torch.no_grad():
        rep = prob.violation_report(prefs)
        kl = float(prob.divergence_terms(prefs).sum())
    return {"max_violation": float(rep["overlap"].max()), "objective": kl}


def bench_sizes(args, sizes, device, dtype) -> list[dict]:
    torch = _torch()
    import ergodic_dso as eds

    h = args.width / math.sqrt(2.0)
    rows = []
    for A, N, T in sizes:
        P = da.make_test_particles(A, N, T, args.seed)
        parts = particle_priors(P, h, dtype, device)
        gauss = gaussian_priors(parts)
        prior = prior_max_overlap(parts)
        bound = args.bound_fraction * prior
        row = {"A": A, "N": N, "T": T, "bound": bound, "prior_max_overlap": prior}
        row["gauss_prior_max_overlap"] = prior_max_overlap(gauss)
        with torch.no_grad():
            lo = build_particle_problem(parts, bound).pair_log_overlaps(parts)
        row["active_fraction"] = float((lo.exp() > bound).double().mean())

        med, mn, ts, res = time_calls(
            lambda parts=parts, bound=bound: build_particle_problem(parts, bound),
            lambda p: eds.solve(p, threads=args.threads, **closed_loop("dsc-particle")),
            args.repeats,
            device,
        )
        row["dsc-particle"] = _summary(med, mn, res)
        if args.particle_al:
            med, mn, ts, res = time_calls(
                lambda parts=parts, bound=bound: build_particle_problem(parts, bound),
                lambda p: eds.solve(p, threads=args.threads, **closed_loop("dsc-particle-al")),
                max(1, min(args.repeats, 3)),
                device,
            )
            row["dsc-particle-al"] = _summary(med, mn, res)
        med, mn, ts, res = time_calls(
            lambda gauss=gauss, bound=bound: build_gaussian_problem(gauss, bound),
            lambda p: eds.solve(p, threads=args.threads, **closed_loop("dsc-gaussian")),
            args.repeats,
            device,
        )
        row["dsc-gaussian"] = _summary(med, mn, res)
        med, mn, ts, res = time_calls(
            lambda parts=parts, bound=bound: build_particle_problem(parts, bound),
            lambda p: eds.solve(p, method="ibr", n_iters=args.iters, threads=args.threads),
            args.repeats,
            device,
        )
        row["ibr"] = _summary(med, mn, res)
        rows.append(row)
        print(
            f"  ({A}, {N}, {T}): particle {row['dsc-particle']['ms']:.0f} ms, gaussian "
            f"{row['dsc-gaussian']['ms']:.0f} ms, ibr {row['ibr']['ms']:.0f} ms",
            flush=True,
        )
    return rows


def _summary(med, mn, res) -> dict:
    return {
        "ms": 1e3 * med,
        "ms_min": 1e3 * mn,
        "status": res.status,
        "objective": res.objective,
        "max_violation": res.max_violation,
        "iterations": res.iterations,
        "evaluations": res.evaluations,
    }


# ------------------------------------------------------------------------------ scaling


def bench_scaling(args, device, dtype) -> dict:
    import ergodic_dso as eds

    h = args.width / math.sqrt(2.0)
    out = {}
    for axis, sizes in SCALING.items():
        pts = []
        for A, N, T in sizes:
            P = da.make_test_particles(A, N, T, args.seed)
            parts = particle_priors(P, h, dtype, device)
            gauss = gaussian_priors(parts)
            bound = args.bound_fraction * prior_max_overlap(parts)
            pt = {"A": A, "N": N, "T": T}
            for name, builder, pri in (
                ("dsc-particle", build_particle_problem, parts),
                ("dsc-gaussian", build_gaussian_problem, gauss),
            ):
                med, mn, _, res = time_calls(
                    lambda builder=builder, pri=pri, bound=bound: builder(pri, bound),
                    lambda p, name=name: eds.solve(p, threads=args.threads, **closed_loop(name)),
                    args.scaling_repeats,
                    device,
                )
                pt[name] = {"ms": 1e3 * med, "evaluations": res.evaluations}
            pts.append(pt)
            print(
                f"  scaling {axis} ({A}, {N}, {T}): particle {pt['dsc-particle']['ms']:.0f} ms"
                f" ({pt['dsc-particle']['evaluations']} evals), gaussian "
                f"{pt['dsc-gaussian']['ms']:.0f} ms ({pt['dsc-gaussian']['evaluations']} evals)",
                flush=True,
            )
        fits = {}
        for name in ("dsc-particle", "dsc-gaussian"):
            x = np.log([p[axis] for p in pts])
            t = np.array([p[name]["ms"] for p in pts])
            e = np.array([p[name]["evaluations"] for p in pts])
            fits[name] = {
                "time": float(np.polyfit(x, np.log(t), 1)[0]),
                "time_per_eval": float(np.polyfit(x, np.log(t / e), 1)[0]),
            }
        out[axis] = {"points": pts, "exponents": fits}
    return out


# ------------------------------------------------------------------------------- memory


def _rss_kib() -> tuple[int, int] | None:
    """(VmRSS, VmHWM) of this process in KiB, from /proc/self/status (Linux)."""
    try:
        with open("/proc/self/status") as f:
            text = f.read()
    except OSError:
        return None
    vals = {}
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            vals[key] = int(rest.split()[0])
    return (vals["VmRSS"], vals["VmHWM"]) if len(vals) == 2 else None


def _reset_peak_rss() -> bool:
    """Reset the peak RSS (VmHWM) to the current RSS (Linux >= 4.0, /proc/self/clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _memory_worker(args) -> None:
    """One solve in this fresh process; print its peak memory above the RSS before (JSON).

    Peak resident set size during the solve: the kernel's high-water mark ``VmHWM`` is reset
    to the current RSS just before the solve and read after it, so the figure is the peak
    of everything the solve allocated (tensors, autograd buffers, L-BFGS history) on top of
    the process as it stood (after a tiny warm-up solve). Without ``/proc/self/clear_refs``
    it falls back to the growth of ``ru_maxrss``, which misses peaks below earlier ones.
    """
    import resource

    torch = _torch()
    import ergodic_dso as eds

    A, N, T = _parse_sizes(args.sizes)[0]
    method = args.memory_worker
    device = args.device
    h = args.width / math.sqrt(2.0)
    parts = particle_priors(da.make_test_particles(A, N, T, args.seed), h, None, device)
    bound = args.bound_fraction * prior_max_overlap(parts)
    pri = gaussian_priors(parts) if method == "dsc-gaussian" else parts
    build = build_gaussian_problem if method == "dsc-gaussian" else build_particle_problem
    prob = build(pri, bound)
    opts = {"method": "ibr", "n_iters": args.iters} if method == "ibr" else closed_loop(method)
    # a tiny solve first, so that lazy imports and one-off initialisation are not counted
    tiny = particle_priors(da.make_test_particles(2, 8, 4, args.seed), h, None, device)
    tiny_bound = prior_max_overlap(tiny)  # met at the start: only the code paths matter
    eds.solve(
        build(gaussian_priors(tiny) if method == "dsc-gaussian" else tiny, tiny_bound),
        threads=args.threads,
        **opts,
    )
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    rss0 = _rss_kib()
    hwm = rss0 is not None and _reset_peak_rss()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    eds.solve(prob, threads=args.threads, **opts)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = {"maxrss_delta_mb": (after - before) / 1024}
    if hwm:
        out["rss_before_mb"] = rss0[0] / 1024
        out["peak_mb"] = (_rss_kib()[1] - rss0[0]) / 1024
        out["method"] = "VmHWM reset"
    else:
        out["peak_mb"] = out["maxrss_delta_mb"]
        out["method"] = "ru_maxrss delta"
    if device == "cuda":
        out["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    print(json.dumps(out))


def bench_memory(args, sizes) -> list[dict]:
    rows = []
    for A, N, T in sizes:
        row = {"A": A, "N": N, "T": T}
        # the fixed-particle kernel cache: one (T, N, N) float64 table per pair
        row["kernel_cache_mb"] = A * (A - 1) / 2 * T * N * N * 8 / 2**20
        for method in ("dsc-particle", "dsc-gaussian", "ibr"):
            cmd = [sys.executable, os.path.abspath(__file__), "--memory-worker", method]
            cmd += ["--sizes", f"{A},{N},{T}", "--width", str(args.width)]
            cmd += ["--bound-fraction", str(args.bound_fraction), "--seed", str(args.seed)]
            cmd += ["--device", args.device, "--threads", str(args.threads)]
            cmd += ["--iters", str(args.iters)]
            res = subprocess.run(cmd, check=True, capture_output=True, text=True)
            row[method] = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(
            f"  memory ({A}, {N}, {T}): particle +{row['dsc-particle']['peak_mb']:.1f} "
            f"MB, gaussian +{row['dsc-gaussian']['peak_mb']:.1f} MB, ibr "
            f"+{row['ibr']['peak_mb']:.1f} MB",
            flush=True,
        )
    return rows


# ------------------------------------------------------------- closed-loop dsc-gaussian


def bench_closed_loop(args, device, dtype) -> dict:
    """dsc-gaussian, 2 agents, T = 25, PlannerConfig settings: cold; warm-started from its
    own previous solution (same problem); receding horizon (the scene one step later, warm
    start = previous solution shifted by a step, multipliers kept)."""
    import ergodic_dso as eds

    A, N, T = 2, 256, 25
    h = args.width / math.sqrt(2.0)
    reps = max(args.repeats, 5)
    P = da.make_test_particles(A, N, T + reps + 1, args.seed)
    windows = [
        gaussian_priors(particle_priors(P[:, :, k : k + T], h, dtype, device))
        for k in range(reps + 1)
    ]
    parts0 = particle_priors(P[:, :, :T], h, dtype, device)
    bound = args.bound_fraction * prior_max_overlap(parts0)
    gauss = windows[0]
    opts = dict(closed_loop("dsc-gaussian"), threads=args.threads)
    med_c, min_c, _, cold = time_calls(
        lambda: build_gaussian_problem(gauss, bound), lambda p: eds.solve(p, **opts), reps, device
    )
    med_w, min_w, _, warm = time_calls(
        lambda: build_gaussian_problem(gauss, bound),
        lambda p: eds.solve(p, warm_start=cold, **opts),
        reps,
        device,
    )
    out = {
        "bound": bound,
        "repeats": reps,
        "options": opts,
        "cold": {**_summary(med_c, min_c, cold)},
        "warm_same": {**_summary(med_w, min_w, warm)},
    }
    # receding horizon: call k plans window k, warm-started from call k-1 shifted by a step,
    # with the multipliers shifted too (as the strategies do) or as they were
    for name, shift in (("receding", True), ("receding_unshifted", False)):
        prev = eds.solve(build_gaussian_problem(windows[0], bound), **opts)
        ts, evals = [], []
        for k in range(1, reps + 1):
            t0 = time.perf_counter()
            prob = build_gaussian_problem(windows[k], bound)
            shifted = [eds.shift_preference(p) for p in prev.preferences]
            lam = _shift_multipliers(prev.multipliers, T) if shift else prev.multipliers
            prev = eds.solve(prob, warm_start=shifted, multipliers=lam, **opts)
            _sync(device)
            ts.append(time.perf_counter() - t0)
            evals.append(prev.evaluations)
        out[name] = {
            "ms": 1e3 * statistics.median(ts),
            "ms_min": 1e3 * min(ts),
            "evaluations": statistics.median(evals),
            "max_violation": prev.max_violation,
            "status": prev.status,
        }
    return out


def _shift_multipliers(lam, T: int):
    import ergodic_dso as eds

    if hasattr(eds, "shift_multipliers"):
        return eds.shift_multipliers(lam, T)
    torch = _torch()
    rows = lam.reshape(-1, T)
    return torch.cat([rows[:, 1:], rows[:, -1:]], 1).flatten()


# ------------------------------------------------------------------------------ batched


def bench_batched(args, device, dtype) -> dict:
    """S independent scenes: S one-by-one solves against one solve_batch call."""
    import ergodic_dso as eds
    from ergodic_dso.solvers.batched import solve_batch

    S = args.batched_scenes
    h = args.width / math.sqrt(2.0)
    out = {"scenes": S}
    for kind, (A, N, T) in (("dsc-gaussian", (2, 256, 25)), ("dsc-particle", (2, 64, 20))):
        opts = dict(closed_loop(kind), threads=args.threads)
        specs = []
        for s in range(S):
            parts = particle_priors(
                da.make_test_particles(A, N, T, args.seed + s), h, dtype, device
            )
            frac = args.bound_fraction * (0.8 + 0.4 * s / max(S - 1, 1))  # bounds differ
            bound = frac * prior_max_overlap(parts)
            if kind == "dsc-gaussian":
                specs.append((build_gaussian_problem, gaussian_priors(parts), bound))
            else:
                specs.append((build_particle_problem, parts, bound))

        def fresh(specs=specs):
            # new problems every call: no kernel cached between calls
            return [build(pri, bound) for build, pri, bound in specs]

        med_s, min_s, _, seq = time_calls(
            fresh,
            lambda ps, opts=opts: [eds.solve(p, **opts) for p in ps],
            args.repeats,
            device,
        )
        med_b, min_b, _, bat = time_calls(
            fresh, lambda ps, opts=opts: solve_batch(ps, **opts), args.repeats, device
        )
        out[kind] = {
            "A": A,
            "N": N,
            "T": T,
            "sequential_ms": 1e3 * med_s,
            "batched_ms": 1e3 * med_b,
            "sequential_ms_min": 1e3 * min_s,
            "batched_ms_min": 1e3 * min_b,
            "speedup": med_s / med_b,
            "max_rel_objective_diff": max(
                abs(a.objective - b.objective) / max(abs(a.objective), 1e-12)
                for a, b in zip(seq, bat, strict=True)
            ),
            "max_violation_sequential": max(r.max_violation for r in seq),
            "max_violation_batched": max(r.max_violation for r in bat),
            "evaluations_sequential": sum(r.evaluations for r in seq),
            "evaluations_batched": bat[0].evaluations,
        }
        print(
            f"  batched {kind} x{S}: sequential {1e3 * med_s:.0f} ms, batched {1e3 * med_b:.0f} ms",
            flush=True,
        )
    return out


# ------------------------------------------------------------------- case-study closed loop


def machine_stalls(seconds: float) -> dict:
    """How long this machine holds up a fixed small workload: the same 20 matrix-vector
    products (about 0.2 ms) repeated for ``seconds`` of wall time, each timed. A shared
    virtual machine stalls the process now and then (the thread's CPU time grows with the
    wall time, so the guest cannot tell); a planning call that meets such a stall takes that
    much longer whatever the planner does."""
    rng = np.random.default_rng(0)
    a = rng.random((300, 300))
    col = a[:, :1]
    ts = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t = time.perf_counter()
        for _ in range(20):
            float((a @ col).sum())
        ts.append(time.perf_counter() - t)
    ms = np.array(ts) * 1e3
    med = float(np.median(ms))
    return {
        "seconds": seconds,
        "runs": int(ms.size),
        "median_ms": med,
        "p999_ms": float(np.percentile(ms, 99.9)),
        "max_ms": float(ms.max()),
        "stalls_over_10ms": int((ms > 10.0).sum()),
    }



def bench_case_study(args) -> dict:
    """The case study's closed loop: each strategy drives the robot through the bottleneck
    against the cooperative person (``simulate`` on its defaults, ``--case-study-time``
    seconds at most). Every planning call of the robot is timed as the simulator records it
    (``Plan.diagnostics["seconds"]``: priors, problem construction and solve), so the
    target "replanning at 10 Hz" reads as every call under 100 ms. Each strategy runs once
    per ``--case-study-solve-threads`` value, one after the other (so that a drift of the
    machine hits them alike), keyed ``"name/threads"``."""
    torch = _torch()
    from ergodic_dso.navigation.planning import PlannerConfig
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig, simulate
    from ergodic_dso.solvers import compile_kernels  # (the fused sweeps and the inner solve)

    torch.set_num_threads(args.threads)
    scene = bottleneck()
    out = {"scene": scene.name, "max_time": args.case_study_time, "strategies": {},
           "compile_seconds": compile_kernels()}
    if args.stall_probe > 0:
        out["stalls"] = machine_stalls(args.stall_probe)
    for name, threads in [(n, k) for n in args.case_study_strategies
                          for k in args.case_study_solve_threads]:
        planner = PlannerConfig(dt=scene.dt, horizon=scene.horizon, solve_threads=threads)
        t0 = time.perf_counter()
        ep = simulate(scene, name, "cooperative", SimulationConfig(max_time=args.case_study_time),
                      planner)
        wall = time.perf_counter() - t0
        s = np.array([p.diagnostics["seconds"] for p in ep.plans]) * 1e3
        ev = np.array([p.diagnostics["evaluations"] for p in ep.plans])
        m = ep.metrics
        out["strategies"][f"{name}/{threads}"] = {
            "strategy": name,
            "solve_threads": threads,
            "calls": int(s.size),
            "replan_max_ms": float(s[1:].max()) if s.size > 1 else float("nan"),
            "first_ms": float(s[0]),
            "median_ms": float(np.median(s)),
            "mean_ms": float(s.mean()),
            "p95_ms": float(np.percentile(s, 95)),
            "max_ms": float(s.max()),
            "replans_under_100ms": float(np.mean(s[1:] < 100.0)) if s.size > 1 else float("nan"),
            "median_evaluations": float(np.median(ev)),
            "unconverged": int(m.get("unconverged_plans", 0)),
            "status": ep.status,
            "min_separation": float(m.get("min_separation", float("nan"))),
            "collisions": float(m.get("collisions", float("nan"))),
            "episode_seconds": wall,
        }
        print(
            f"  case study {name}, {threads} solve thread(s): median {np.median(s):.0f} ms, "
            f"max {s.max():.0f} ms over {s.size} calls ({ep.status})",
            flush=True,
        )
    return out


# ------------------------------------------------------------------------------ report


def _parse_sizes(items) -> list[tuple[int, int, int]]:
    out = []
    for it in items:
        parts = it.replace("x", ",").split(",")
        if len(parts) != 3:
            raise SystemExit(f"--sizes entries must be A,N,T; got {it!r}")
        out.append(tuple(int(v) for v in parts))
    return out


def print_report(res: dict) -> None:
    args = res["args"]
    s = args["width"]
    m = res["machine"]
    print()
    print(f"machine: {m['cpu']}, {m['cores']} cores, load average {m.get('load_average')}")
    print(f"code: git {m.get('git')}")
    print(
        f"python {m['python']}, torch {m.get('torch')} (solve threads "
        f"{m.get('torch_threads_solve')}), numpy {m['numpy']}, device {args['device']}"
    )
    dn = res.get("distnav")
    if dn:
        print(f"distnav 0.0.1, numba {dn['numba']} ({dn['threads']} threads, {dn['layer']} layer)")
    print(
        "equivalent collision function: DistNav scores a trajectory pair by "
        f"max_t c exp(-|x(t) - y(t)|^2 / (2 s^2)), s = {s}, c = 1/sqrt(2 pi s^2) (its authors'"
        " kernel), in the objective, one weight per trajectory; ours bounds, at every step t, "
        "<P_i^t, P_j^t> = sum_nm w_n v_m N(x_n - y_m; 0, 2 h^2 I) with bandwidth h = s/sqrt(2)"
        f" = {s / math.sqrt(2):.4f}, i.e. the 2-D Gaussian of DistNav's width s, per-step "
        f"weights; bound b = {args['bound_fraction']} x the prior's max overlap (printed per "
        "size), KL to the prior as the objective."
    )
    print(
        "solver settings (as the strategies call solve in the closed loop): dsc-particle "
        f"{closed_loop('dsc-particle')}; dsc-gaussian {closed_loop('dsc-gaussian')}; "
        f"dsc-particle-al (reference) {closed_loop('dsc-particle-al')}; ibr and distnav: "
        f"{args['iters']} sweeps. Times: median of {args['repeats']} calls after a "
        f"{WARM_UP_S:g} s warm-up (fresh problem each call, kernel tables built inside the "
        "call), milliseconds."
    )
    if res["sizes"]:
        print()
        hdr = (
            f"{'(A, N, T)':<13}{'bound':>8}{'prior max':>10}{'dsc-particle':>13}{'viol':>9}"
            f"{'dsc-gauss':>10}{'viol':>9}{'ibr':>8}{'viol':>8}{'distnav':>9}{'dn viol':>8}"
            f"{'DN/part':>8}{'DN/ibr':>8}"
        )
        print(hdr)
        print("-" * len(hdr))
        for r in res["sizes"]:
            key = f"{r['A']},{r['N']},{r['T']}"
            d = (dn or {}).get("sizes", {}).get(key) if dn else None
            dms = 1e3 * statistics.median(d["seconds"]) if d else float("nan")
            dv = r.get("distnav_eval", {}).get("max_violation", float("nan"))
            print(
                f"{'(' + key.replace(',', ', ') + ')':<13}{r['bound']:>8.4f}"
                f"{r['prior_max_overlap']:>10.4f}"
                f"{r['dsc-particle']['ms']:>13.1f}{r['dsc-particle']['max_violation']:>9.2g}"
                f"{r['dsc-gaussian']['ms']:>10.1f}{r['dsc-gaussian']['max_violation']:>9.2g}"
                f"{r['ibr']['ms']:>8.1f}{r['ibr']['max_violation']:>8.2g}{dms:>9.1f}{dv:>8.2g}"
                f"{dms / r['dsc-particle']['ms']:>8.3f}{dms / r['ibr']['ms']:>8.2f}"
            )
        print(
            "viol: the solution's max_violation (relative, max over pairs and steps of "
            "overlap/b - 1, floored at 0); dn viol: DistNav's per-trajectory weights put at "
            "every step of our problem. DN/part, DN/ibr: DistNav's time / ours (> 1: ours faster)."
        )
        print()
        print("details (status, outer iterations, evaluations, objective; min ms):")
        for r in res["sizes"]:
            key = f"({r['A']}, {r['N']}, {r['T']})"
            parts = []
            for name in ("dsc-particle", "dsc-gaussian", "ibr"):
                x = r[name]
                parts.append(
                    f"{name} {x['status']} {x['iterations']} it {x['evaluations']} ev "
                    f"obj {x['objective']:.4g} min {x['ms_min']:.0f} ms"
                )
            line = f"  {key} active {100 * r['active_fraction']:.0f}% of (pair, t); " + "; ".join(
                parts
            )
            if dn:
                d = dn["sizes"][f"{r['A']},{r['N']},{r['T']}"]
                ev = r.get("distnav_eval", {})
                line += (
                    f"; distnav prepare {1e3 * d['prepare_s']:.1f} ms + optimize "
                    f"{1e3 * d['optimize_s']:.1f} ms, min {1e3 * min(d['seconds']):.0f} ms, "
                    f"our-KL {ev.get('objective', float('nan')):.4g}, E[coll] "
                    f"{d['E_uniform']:.3g} -> {d['E_distnav']:.3g}"
                )
            print(line)
        if any("dsc-particle-al" in r for r in res["sizes"]):
            print()
            print("dsc-particle with the augmented Lagrangian instead (reference, median of 3):")
            for r in res["sizes"]:
                x = r.get("dsc-particle-al")
                if x:
                    print(
                        f"  ({r['A']}, {r['N']}, {r['T']}): {x['ms']:.0f} ms, {x['status']}, "
                        f"{x['evaluations']} evaluations, obj {x['objective']:.4g}, "
                        f"max_violation {x['max_violation']:.2g} (dual: "
                        f"{r['dsc-particle']['ms']:.1f} ms, obj "
                        f"{r['dsc-particle']['objective']:.4g})"
                    )
    if "scaling" in res:
        print()
        print("scaling (log-log least-squares exponent of the median time; of time/evaluation):")
        for axis, v in res["scaling"].items():
            pts = ", ".join(
                f"{p[axis]}: {p['dsc-particle']['ms']:.0f}/{p['dsc-gaussian']['ms']:.0f} ms"
                for p in v["points"]
            )
            e = v["exponents"]
            print(
                f"  {axis}: dsc-particle {e['dsc-particle']['time']:.2f} "
                f"({e['dsc-particle']['time_per_eval']:.2f}), dsc-gaussian "
                f"{e['dsc-gaussian']['time']:.2f} ({e['dsc-gaussian']['time_per_eval']:.2f})"
                f"   [{axis} = particle/gaussian ms: {pts}]"
            )
    if "memory" in res:
        print()
        print(
            "peak memory of one solve in a fresh process: its peak RSS (VmHWM, reset through "
            "/proc/self/clear_refs before the solve) minus the RSS before it; kernel = the "
            "(T, N, N) float64 tables the problem caches, one per pair"
        )
        for r in res["memory"]:
            line = (
                f"  ({r['A']}, {r['N']}, {r['T']}): dsc-particle "
                f"+{r['dsc-particle']['peak_mb']:.1f} MB (kernel "
                f"{r['kernel_cache_mb']:.1f} MB), dsc-gaussian "
                f"+{r['dsc-gaussian']['peak_mb']:.1f} MB, ibr "
                f"+{r['ibr']['peak_mb']:.1f} MB [{r['dsc-particle']['method']}]"
            )
            if "cuda_peak_mb" in r["dsc-particle"]:
                line += f" (cuda peak {r['dsc-particle']['cuda_peak_mb']:.1f} MB)"
            print(line)
    if "closed_loop" in res:
        c = res["closed_loop"]
        print()
        print(
            f"dsc-gaussian, A = 2, T = 25, closed-loop settings, bound {c['bound']:.4f} "
            f"(target < 10 ms per planning call), median of {c['repeats']}:"
        )
        for name, label in (
            ("cold", "cold"),
            ("warm_same", "warm (same problem)"),
            ("receding", "receding (shifted)"),
            ("receding_unshifted", "receding, old lambda"),
        ):
            x = c[name]
            print(
                f"  {label:<21} {x['ms']:8.1f} ms (min {x['ms_min']:.1f}), evaluations "
                f"{x['evaluations']}, max_violation {x['max_violation']:.2g}, {x['status']}"
            )
    pr = res.get("paired")
    if pr:
        print()
        print(
            f"ours against DistNav, interleaved: {pr['rounds']} rounds, each "
            f"{pr['calls_per_round']} DistNav calls then {pr['calls_per_round']} of each of ours "
            "per size (DistNav in a persistent subprocess); medians over all calls, ms"
        )
        fl = pr.get("floor")
        if fl:
            print(
                f"the machine's floor, medians over the rounds: memory read {fl['read_gbs']:.1f} "
                f"GB/s, exp {fl['exp_gps']:.2f} G/s (fast exp; torch.exp "
                f"{fl['torch_exp_gps']:.2f} G/s); a solve's floor = table entries built / exp "
                "rate + table bytes its passes read / read rate"
            )
        hdr = (
            f"{'(A, N, T)':<14}{'solver':<19}{'ms':>8}{'DistNav':>9}{'DN/ours':>8}"
            f"{'per round: med':>15}{'min':>6}{'max':>6}{'floor':>7}{'/floor':>7}{'viol':>9}"
            f"{'evals':>6}"
        )
        print(hdr)
        print("-" * len(hdr))
        for r in pr["rows"]:
            size = f"({r['A']}, {r['N']}, {r['T']})"
            f_ms = f"{r['floor_ms']:>7.1f}{r['over_floor']:>7.2f}" if "floor_ms" in r else " " * 14
            print(
                f"{size:<14}{r['solver']:<19}{r['ms']:>8.1f}{r['distnav_ms']:>9.1f}"
                f"{r['ratio']:>8.2f}{r['round_ratio_median']:>15.2f}{r['round_ratio_min']:>6.2f}"
                f"{r['round_ratio_max']:>6.2f}{f_ms}{r['max_violation']:>9.2g}"
                f"{r['evaluations']:>6}"
            )
        print(
            "solvers: " + "; ".join(f"{n} = solve(problem, **{PAIRED[n]})" for n in
                                    dict.fromkeys(r["solver"] for r in pr["rows"]))
        )  # fmt: skip
        print(
            "DN/ours: DistNav's time / ours (> 1: ours faster); /floor: ours / the floor; viol: "
            "the solution's max_violation (relative); evals: passes over the kernel tables"
        )
    if "case_study" in res:
        c = res["case_study"]
        print()
        print(
            f"case-study closed loop ({c['scene']}, cooperative person, at most "
            f"{c['max_time']:g} s): every planning call of the robot (priors, problem, solve), "
            "ms; target: replanning at 10 Hz, i.e. every call after the first under 100 ms"
        )
        hdr = (
            f"{'strategy':<14}{'thr':>4}{'calls':>6}{'first':>8}{'median':>8}{'mean':>8}"
            f"{'p95':>8}{'re-max':>8}{'<100ms':>8}{'evals':>7}{'unconv':>7}  outcome"
        )
        print(hdr)
        print("-" * len(hdr))
        base: dict[str, dict] = {}
        for x in c["strategies"].values():
            base.setdefault(x["strategy"], x)
            print(
                f"{x['strategy']:<14}{x['solve_threads']:>4}{x['calls']:>6}{x['first_ms']:>8.0f}"
                f"{x['median_ms']:>8.0f}{x['mean_ms']:>8.0f}{x['p95_ms']:>8.0f}"
                f"{x['replan_max_ms']:>8.0f}"
                f"{100 * x['replans_under_100ms']:>7.0f}%{x['median_evaluations']:>7.0f}"
                f"{x['unconverged']:>7}  {x['status']}, min separation "
                f"{x['min_separation']:.2f} m, contacts {x['collisions']:.0f}"
            )
        print(
            "thr: PlannerConfig.solve_threads; re-max: the largest re-plan (a call after the "
            "first); <100ms: share of the calls after the first under 100 ms; evals: median "
            "objective evaluations (dual: passes over the kernel tables); unconv: calls not "
            "converged"
        )
        for x in c["strategies"].values():
            b = base[x["strategy"]]
            if x is not b:
                print(
                    f"  {x['strategy']}: time with {x['solve_threads']} solve thread(s) / "
                    f"with {b['solve_threads']}: first call {x['first_ms'] / b['first_ms']:.2f}, "
                    f"largest re-plan {x['replan_max_ms'] / b['replan_max_ms']:.2f}"
                )
        st = c.get("stalls")
        if st:
            print(
                f"machine stalls (measured just before): a fixed {st['median_ms']:.2f} ms "
                f"workload repeated for {st['seconds']:g} s ({st['runs']} runs) took at most "
                f"{st['max_ms']:.1f} ms (99.9th percentile {st['p999_ms']:.2f} ms; "
                f"{st['stalls_over_10ms']} runs over 10 ms)"
            )
    if "batched" in res:
        b = res["batched"]
        print()
        print(f"batched: {b['scenes']} independent scenes, closed-loop settings")
        for kind in ("dsc-gaussian", "dsc-particle"):
            x = b[kind]
            print(
                f"  {kind} ({x['A']}, {x['N']}, {x['T']}): one-by-one {x['sequential_ms']:.0f} "
                f"ms ({x['evaluations_sequential']} evaluations), solve_batch "
                f"{x['batched_ms']:.0f} ms ({x['evaluations_batched']} evaluations), speed-up "
                f"{x['speedup']:.2f}x; max rel. objective diff {x['max_rel_objective_diff']:.2g}"
                f", max_violation {x['max_violation_sequential']:.2g} / "
                f"{x['max_violation_batched']:.2g}"
            )


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=None, help="A,N,T triples (default 3 sizes)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="1 size, 2 repeats, no scaling/memory")
    ap.add_argument("--json", default=None, help="write all results to this JSON file")
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--threads", type=int, default=1, help="solve(threads=...) (CPU)")
    ap.add_argument("--width", type=float, default=0.3, help="DistNav kernel width s (m)")
    ap.add_argument("--iters", type=int, default=50, help="DistNav / ibr sweeps")
    ap.add_argument(
        "--distnav-threads",
        type=int,
        default=None,
        help="NUMBA_NUM_THREADS for DistNav (default: --threads, the same resources as ours)",
    )
    ap.add_argument("--bound-fraction", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scaling-repeats", type=int, default=3)
    ap.add_argument("--no-sizes", action="store_true", help="skip the main table")
    ap.add_argument(
        "--paired-only",
        action="store_true",
        help="only the interleaved comparison with DistNav (and the machine's floor)",
    )
    ap.add_argument("--no-distnav", action="store_true")
    ap.add_argument("--no-scaling", action="store_true")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--no-closed-loop", action="store_true")
    ap.add_argument("--batched", action="store_true", help="also time solve_batch")
    ap.add_argument("--batched-scenes", type=int, default=16)
    ap.add_argument(
        "--particle-al",
        action="store_true",
        help="also time the augmented Lagrangian on the particle problem (slow; 3 repeats)",
    )
    ap.add_argument(
        "--case-study", action="store_true", help="also time the case study's closed loop"
    )
    ap.add_argument("--case-study-time", type=float, default=20.0, help="simulated seconds")
    ap.add_argument(
        "--stall-probe",
        type=float,
        default=10.0,
        help="seconds of the machine-stall probe run before the case study (0: none)",
    )
    ap.add_argument(
        "--case-study-solve-threads",
        type=int,
        nargs="+",
        default=[2, 1],
        help="PlannerConfig.solve_threads values, each strategy run once per value",
    )
    ap.add_argument(
        "--case-study-strategies",
        nargs="+",
        default=["ptp", "tsc", "dsc-gaussian", "dsc-particle", "ibr"],
    )
    ap.add_argument(
        "--paired-rounds",
        type=int,
        default=5,
        help="rounds of the interleaved dsc-particle / DistNav comparison (0: none)",
    )
    ap.add_argument("--paired-calls", type=int, default=3, help="calls per solver per round")
    ap.add_argument(
        "--paired-solvers",
        nargs="+",
        choices=sorted(PAIRED),
        default=list(PAIRED),
        help="our solver calls in the interleaved comparison (see PAIRED)",
    )
    ap.add_argument("--distnav-server", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--memory-worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.distnav_server:
        _distnav_server(args)
        return
    if args.memory_worker:
        _memory_worker(args)
        return
    sizes = _parse_sizes(args.sizes) if args.sizes else list(SIZES)
    if args.quick:
        sizes, args.repeats = sizes[:1], 2
        args.no_scaling = args.no_memory = True
        args.batched_scenes = min(args.batched_scenes, 4)
        args.scaling_repeats = 1
        args.paired_rounds = min(args.paired_rounds, 2)
    args.sizes = [f"{a},{n},{t}" for a, n, t in sizes]
    if args.paired_only:
        args.no_scaling = args.no_memory = args.no_closed_loop = True
        args.batched = args.case_study = args.particle_al = False

    # DistNav first, in its own process, before this one loads torch.
    skip_sizes = args.no_sizes or args.paired_only
    distnav = None if args.no_distnav or skip_sizes else run_distnav_subprocess(args, sizes)

    torch = _torch()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device available")
    dtype = torch.float64
    res = {"args": vars(args), "machine": machine_info(args.threads), "distnav": distnav}
    print("timing our solvers ...", flush=True)
    res["sizes"] = [] if skip_sizes else bench_sizes(args, sizes, args.device, dtype)
    if distnav:
        h = args.width / math.sqrt(2.0)
        for r in res["sizes"]:
            key = f"{r['A']},{r['N']},{r['T']}"
            P = da.make_test_particles(r["A"], r["N"], r["T"], args.seed)
            parts = particle_priors(P, h, dtype, args.device)
            w = np.asarray(distnav["sizes"][key]["weights"])
            r["distnav_eval"] = evaluate_trajectory_weights(parts, r["bound"], w)
            r["distnav_ms"] = 1e3 * statistics.median(distnav["sizes"][key]["seconds"])
    if not (args.no_distnav or (args.no_sizes and not args.paired_only)) and args.paired_rounds > 0:
        print("paired comparison with DistNav (interleaved) ...", flush=True)
        res["paired"] = bench_paired(args, sizes, args.device, dtype)
    if not args.no_closed_loop:
        res["closed_loop"] = bench_closed_loop(args, args.device, dtype)
    if args.batched:
        res["batched"] = bench_batched(args, args.device, dtype)
    if args.case_study:
        res["case_study"] = bench_case_study(args)
    if not args.no_scaling:
        res["scaling"] = bench_scaling(args, args.device, dtype)
    if not args.no_memory:
        res["memory"] = bench_memory(args, sizes)
    res["machine"]["load_average_end"] = os.getloadavg()
    print_report(res)
    if args.json:
        if distnav:
            for v in distnav["sizes"].values():
                v.pop("weights", None)
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2, default=str)


if __name__ == "__main__":
    main()
