"""Time the published DistNav optimiser (``distnav==0.0.1``) through ``distnav_adapter``.

Run from the repository root::

    python benchmarks/time_distnav.py [--iters 50] [--repeats 5] [--width 0.3] [--json out.json]

For each size (A, N, T) it reports the median over ``--repeats`` calls (after a numba
warm-up) of the table build (``prepare``), the sweeps (``optimize``) and their total, checks
that the weights are normalised and lower the expected pairwise collision below the uniform
(prior) weights, and cross-checks the weights against a PyTorch re-implementation of the
same update (``torch_reference``), which it times in a separate process on the same number
of threads (torch and numba in one process oversubscribe the cores through two OpenMP
runtimes, which slowed DistNav 10-300x in our runs).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import distnav_adapter as da  # noqa: E402

SIZES = [(2, 256, 20), (4, 256, 20), (8, 196, 25)]


def torch_reference(particles, collision_width, n_iters, height=1.0, dtype=None):
    """The same problem in PyTorch: max-over-time kernel table, Gauss-Seidel sweeps in log space.

    ``l_a <- l_a - sum_{b != a} K_ab softmax(l_b)``, then ``l_a <- log_softmax(l_a)``; this is
    DistNav's update (its mean-1 weights are ``N softmax(l_a)``). Returns (weights (A, N), s).
    """
    import torch

    dtype = dtype or torch.float64
    t0 = time.perf_counter()
    x = torch.as_tensor(particles, dtype=dtype)  # (A, N, T, 2)
    num_agents = x.shape[0]
    c = da.kernel_constant(collision_width, height, "distnav")
    # (A, A, N, N): max_t c exp(-|x_ai(t) - x_bj(t)|^2 / (2 s^2)); one agent pair at a time.
    table = torch.zeros(num_agents, num_agents, x.shape[1], x.shape[1], dtype=dtype)
    for a in range(num_agents):
        for b in range(a + 1, num_agents):
            d = torch.cdist(
                x[a].transpose(0, 1),
                x[b].transpose(0, 1),
                compute_mode="donot_use_mm_for_euclid_dist",
            )  # (T, N, N)
            # max_t of a decreasing function of d_t = that function of min_t d_t
            table[a, b] = c * torch.exp(-0.5 * d.amin(0).square() / collision_width**2)
            table[b, a] = table[a, b].T
    logw = torch.full((num_agents, x.shape[1]), -float(np.log(x.shape[1])), dtype=dtype)
    for _ in range(n_iters):
        for a in range(num_agents):
            p = logw.exp()
            ev = torch.einsum("bij,bj->i", table[a], p)  # table[a, a] is zero
            logw[a] = torch.log_softmax(logw[a] - ev, 0)
    w = logw.exp()
    return w.numpy(), time.perf_counter() - t0


def _torch_worker(args) -> None:
    """Time ``torch_reference`` in this (separate) process; write weights and times to npz."""
    import torch

    torch.set_num_threads(args.threads)
    torch_reference(da.make_test_particles(2, 8, 4, 0), args.width, 2, args.height)  # warm-up
    out = {}
    for num_agents, n, horizon in SIZES:
        p = da.make_test_particles(num_agents, n, horizon, args.seed)
        ts, w = [], None
        for _ in range(args.repeats):
            w, st = torch_reference(p, args.width, args.iters, args.height)
            ts.append(st)
        out[f"w_{num_agents}_{n}_{horizon}"] = w
        out[f"t_{num_agents}_{n}_{horizon}"] = np.array(ts)
    np.savez(args.torch_worker, **out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=50, help="DistNav max_iter (sweeps), thred=0")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--width", type=float, default=0.3, help="kernel std s (m); a = s^2")
    ap.add_argument("--height", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-torch", action="store_true", help="skip the PyTorch reference")
    ap.add_argument("--json", default=None)
    ap.add_argument("--torch-worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.torch_worker:
        _torch_worker(args)
        return

    # torch is never imported in this process: its bundled libgomp and numba's OpenMP pool
    # (system libgomp) oversubscribe the cores and slow DistNav down 10-300x.
    import numba

    threads = numba.config.NUMBA_NUM_THREADS
    print(
        f"numba {numba.__version__}, threads {threads}, threading layer "
        f"{numba.config.THREADING_LAYER}, cpus {os.cpu_count()}, width {args.width}, "
        f"height {args.height}, iters {args.iters}, repeats {args.repeats}"
    )
    warm = da.warm_up(args.width, args.height)
    print(f"numba warm-up (compile, excluded): {warm:.2f} s (layer {numba.threading_layer()})")

    rows, weights = [], {}
    for num_agents, n, horizon in SIZES:
        p = da.make_test_particles(num_agents, n, horizon, args.seed)
        tot, prep, opt = [], [], []
        for _ in range(args.repeats):
            w, s, info = da.run_distnav(
                p, args.width, args.iters, height=args.height, return_info=True
            )
            tot.append(s)
            prep.append(info["prepare_s"])
            opt.append(info["optimize_s"])
        weights[(num_agents, n, horizon)] = w
        table = da.collision_table(p, args.width, height=args.height)
        e_uni = da.expected_collision(table)
        e_opt = da.expected_collision(table, w)
        ess = 1.0 / (w**2).sum(-1)
        _, _, stop = da.run_distnav(
            p, args.width, 150, height=args.height, thred=1e-3, return_info=True
        )
        row = {
            "A": num_agents,
            "N": n,
            "T": horizon,
            "iters": info["iterations"],
            "total_s": statistics.median(tot),
            "total_s_min": min(tot),
            "total_s_max": max(tot),
            "prepare_s": statistics.median(prep),
            "optimize_s": statistics.median(opt),
            "per_sweep_ms": 1e3 * statistics.median(opt) / max(args.iters, 1),
            "row_sums_max_err": float(np.abs(w.sum(-1) - 1.0).max()),
            "E_uniform": e_uni,
            "E_distnav": e_opt,
            "ess_min": float(ess.min()),
            "ess_mean": float(ess.mean()),
            "sweeps_to_thred_1e-3": stop["iterations"],
        }
        rows.append(row)
        assert row["row_sums_max_err"] < 1e-6, row
        assert e_opt < e_uni, row

    if not args.no_torch:
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "torch_ref.npz")
            cmd = [sys.executable, os.path.abspath(__file__), "--torch-worker", path]
            cmd += ["--threads", str(threads), "--iters", str(args.iters)]
            cmd += ["--repeats", str(args.repeats), "--width", str(args.width)]
            cmd += ["--height", str(args.height), "--seed", str(args.seed)]
            subprocess.run(cmd, check=True)
            ref = dict(np.load(path))
        for row in rows:
            key = f"{row['A']}_{row['N']}_{row['T']}"
            w = weights[(row["A"], row["N"], row["T"])]
            row["torch_ref_total_s"] = float(np.median(ref[f"t_{key}"]))
            row["torch_ref_max_abs_diff"] = float(np.abs(ref[f"w_{key}"] - w).max())

    for row in rows:
        print(json.dumps(row))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
