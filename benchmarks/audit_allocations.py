"""Does any result depend on uninitialised memory? Runs the same solves and episodes twice,
with the package as it is and with every fresh allocation poisoned, and compares them.

Run from the repository root::

    python benchmarks/audit_allocations.py            # about 5 min
    python benchmarks/audit_allocations.py --quick    # the solves only, about 2 min

(the poisoned copy compiles its numba kernels afresh, about a minute).

The poisoned copy is the package copied into a temporary folder with every ``np.empty`` /
``np.empty_like`` of the compiled kernels and their wrappers (:data:`REWRITTEN`) rewritten
to ``np.full`` (floats NaN, integers a large value, booleans True), and, at run time,
``np.empty``, ``np.empty_like``, ``torch.empty`` and ``torch.empty_like`` filled the same
way. A kernel that reads memory it has not written then gives NaN or another number, so a
difference between the two runs names a read of uninitialised memory. Each run prints a
JSON record per check: the dual solves of ``bench_planning.py``'s samples (sizes, seeds,
float32 and float64; hashes of the weights and multipliers), CrowdNav episodes of every
policy (10 people, two cases, 12 s) and, without ``--quick``, the case study's summary.

Nothing here is timed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: The modules whose ``np.empty`` calls are rewritten (the numba kernels and their wrappers).
REWRITTEN = (
    "ergodic_dso/measures/_bvn2_numba.py",
    "ergodic_dso/measures/_ops.py",
    "ergodic_dso/problem/_fused2.py",
    "ergodic_dso/problem/_fused2_numba.py",
    "ergodic_dso/solvers/_lbfgs_numba.py",
    "ergodic_dso/solvers/dual/_fused.py",
    "ergodic_dso/solvers/dual/_numba.py",
    "ergodic_dso/solvers/quasi_newton.py",
)

_POISON = '''
import numpy as np
import torch


def _fill_np(out):
    if np.issubdtype(out.dtype, np.floating):
        out.fill(np.nan)
    elif out.dtype == np.bool_:
        out.fill(True)
    elif np.issubdtype(out.dtype, np.integer):
        out.fill(np.iinfo(out.dtype).max // 2 + 3)
    return out


def _fill_torch(t):
    if t.dtype.is_floating_point:
        t.fill_(float("nan"))
    elif t.dtype == torch.bool:
        t.fill_(True)
    else:
        t.fill_(torch.iinfo(t.dtype).max // 2 + 3)
    return t


_np_empty, _np_empty_like = np.empty, np.empty_like
_t_empty, _t_empty_like = torch.empty, torch.empty_like
np.empty = lambda *a, **k: _fill_np(_np_empty(*a, **k))
np.empty_like = lambda *a, **k: _fill_np(_np_empty_like(*a, **k))
torch.empty = lambda *a, **k: _fill_torch(_t_empty(*a, **k))
torch.empty_like = lambda *a, **k: _fill_torch(_t_empty_like(*a, **k))
'''


def _rewrite(source: str) -> str:
    """Every ``np.empty(shape, dtype=...)`` / ``np.empty_like(a)`` call as ``np.full``."""
    out, i = [], 0
    pattern = re.compile(r"np\.empty(_like)?\(")
    while (m := pattern.search(source, i)) is not None:
        out.append(source[i : m.start()])
        j, depth = m.end(), 1
        while depth:
            depth += {"(": 1, ")": -1}.get(source[j], 0)
            j += 1
        args, depth, cur = [], 0, ""
        for ch in source[m.end() : j - 1]:
            depth += {"(": 1, "[": 1, "{": 1, ")": -1, "]": -1, "}": -1}.get(ch, 0)
            if ch == "," and depth == 0:
                args.append(cur.strip())
                cur = ""
            else:
                cur += ch
        args.append(cur.strip())
        args = [a for a in args if a]
        dtype = " ".join(args[1:])
        fill = ("-4611686018427387904" if "int" in dtype else "True" if "bool" in dtype
                else "np.nan")  # fmt: skip
        if m.group(1):  # empty_like(a, ...)
            out.append(f"np.full_like({args[0]}, {fill}{''.join(', ' + a for a in args[1:])})")
        else:
            rest = [a if a.startswith("dtype") else f"dtype={a}" for a in args[1:]]
            out.append(f"np.full({args[0]}, {fill}{''.join(', ' + a for a in rest)})")
        i = j
    out.append(source[i:])
    return "".join(out)


_CHECKS = '''
import hashlib, json, sys
sys.path.insert(0, {bench!r})
import torch
quick = {quick!r}
records = {{}}
import bench_planning as bp
from distnav_adapter import make_test_particles
import ergodic_dso as eds
for (A, N, T) in [(8, 196, 25), (4, 256, 20), (2, 256, 20), (6, 128, 12)]:
    for seed in (0, 1):
        for dtype in (torch.float32, torch.float64):
            parts = bp.particle_priors(make_test_particles(A, N, T, seed=seed), 0.3 / 2**0.5,
                                       dtype=dtype)
            res = eds.solve(bp.build_particle_problem(parts, 0.25 * bp.prior_max_overlap(parts)))
            h = hashlib.sha1()
            for p in res.preferences:
                h.update(p.log_weights.detach().numpy().tobytes())
            h.update(res.multipliers.detach().numpy().tobytes())
            records[f"solve {{(A, N, T)}} seed {{seed}} {{dtype}}"] = [
                res.iterations, res.objective, h.hexdigest()]
if not quick:
    from ergodic_dso.studies.crowdnav import run_crowdnav_episode
    for policy in ("ptp", "tsc", "dsc-gaussian", "dsc-particle", "ibr", "orca", "social-force"):
        for seed in (0, 5):
            m = run_crowdnav_episode(policy=policy, n_humans=10, seed=seed, horizon=8,
                                     n_particles=64, setting={{"time_limit": 12.0}},
                                     planner={{"motion": False, "passing_sides": False}})
            records[f"crowdnav {{policy}} case {{seed}}"] = [
                m[k] for k in ("outcome", "end_time", "min_gap", "path_length", "rms_jerk")]
    from ergodic_dso.studies.cli import main
    out = {out!r}
    main(["case-study", "--out", out, "--no-animation", "--no-progress", "--no-figures",
          "--force"])
    summary = json.load(open(out + "/summary.json"))
    def strip(x):
        if isinstance(x, dict):
            return {{k: strip(v) for k, v in x.items()
                     if not ("time" in k and ("plan" in k or "solve" in k))
                     and k not in ("seconds", "compile_seconds")}}
        return [strip(v) for v in x] if isinstance(x, list) else x
    records["case study"] = strip(summary)
print(json.dumps(records, sort_keys=True))
'''


def _run(pythonpath: Path | None, prelude: str, quick: bool, out: Path) -> dict:
    code = prelude + _CHECKS.format(bench=str(ROOT / "benchmarks"), quick=quick, out=str(out))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=pythonpath or ROOT, check=True)  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the solves only")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "poisoned"
        shutil.copytree(ROOT / "ergodic_dso", copy / "ergodic_dso",
                        ignore=shutil.ignore_patterns("__pycache__"))  # fmt: skip
        for rel in REWRITTEN:
            path = copy / rel
            path.write_text(_rewrite(path.read_text()))
        print("the package as it is ...", flush=True)
        real = _run(None, "", args.quick, Path(tmp) / "cs_real")
        print("the poisoned copy ...", flush=True)
        check = f"import ergodic_dso\nassert ergodic_dso.__file__.startswith({str(copy)!r})\n"
        poisoned = _run(copy, _POISON + check, args.quick, Path(tmp) / "cs_poisoned")
    differ = [k for k in real if real[k] != poisoned.get(k)]
    for k in differ:
        print(f"DIFFERS: {k}\n  as it is: {real[k]}\n  poisoned: {poisoned.get(k)}")
    print(f"{len(real)} checks, {len(differ)} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
