"""A closed-loop re-planning call of ``dsc-particle`` on CrowdNav circle crossings (the
sweeps' settings: 5 ORCA people, horizon 8, 64 particles per agent), and where its time
goes: the particle draws, the problem's construction, the dual solve and the rest of the
call, means per call over every call of ``--cases`` episodes.

The particle draws are timed two ways in the same process, in alternating rounds: the
planner's per-agent :class:`~ergodic_dso.TrajectorySampler` (the default, which keeps a
Gaussian prior's draws) against ``ParticlePreference.from_preference`` from a freshly seeded
generator at every call (what the sampler replaces, the same particles). The episodes'
outcomes must be the same both ways (checked: every metric but the planning times).

    OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 python benchmarks/bench_replanning.py [--cases 4]

Quote ratios and medians over the rounds, not absolute times (this machine is shared).
"""

from __future__ import annotations

import argparse
import statistics
import time
from contextlib import contextmanager

import torch

from ergodic_dso import ParticlePreference
from ergodic_dso.navigation import strategies
from ergodic_dso.solvers.dual import compile_kernels
from ergodic_dso.studies.crowdnav import run_crowdnav_episode

SETTINGS = dict(scenario="circle", n_humans=5, human="orca", robot_visible=False, horizon=8,
                n_particles=64, policy="dsc-particle",
                planner={"motion": False, "passing_sides": False})  # fmt: skip


class _FromPreference:
    """A sampler with :class:`~ergodic_dso.TrajectorySampler`'s interface that draws at
    every call, as ``from_preference`` from a freshly seeded generator (the baseline)."""

    def __init__(self, n, seed, *, lengthscale, dt, anchored):
        self.n, self.seed, self.kw = n, seed, dict(lengthscale=lengthscale, dt=dt,
                                                   anchored=anchored)  # fmt: skip

    def sample(self, prior, bandwidth="prior"):
        g = torch.Generator().manual_seed(self.seed)
        return ParticlePreference.from_preference(prior, self.n, g, bandwidth=bandwidth,
                                                  **self.kw)  # fmt: skip


@contextmanager
def _timed(acc: dict):
    """Time the planning call and its parts (``acc[name]``: seconds, summed)."""
    cls = strategies.ParticleDSC
    saved = {k: getattr(cls, k) for k in ("plan", "_particles", "build_problem", "solve")}

    def wrap(name, fn):
        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                acc[name] = acc.get(name, 0.0) + time.perf_counter() - t0
                if name == "plan":
                    acc["calls"] = acc.get("calls", 0) + 1

        return timed

    try:
        for k, fn in saved.items():
            setattr(cls, k, wrap(k, fn))
        yield
    finally:
        for k, fn in saved.items():
            setattr(cls, k, fn)


def run(cases: int, baseline: bool) -> tuple[dict, list[dict]]:
    """Per-call means (ms) of the call and its parts over ``cases`` episodes, and the
    episodes' metrics; ``baseline``: the draws by ``from_preference`` at every call."""
    acc: dict = {}
    saved = strategies.TrajectorySampler
    if baseline:
        strategies.TrajectorySampler = _FromPreference
    try:
        with _timed(acc):
            out = [run_crowdnav_episode(seed=s, **SETTINGS) for s in range(cases)]
    finally:
        strategies.TrajectorySampler = saved
    n = acc.pop("calls")
    ms = {k: 1e3 * v / n for k, v in acc.items()}
    ms["problem"] = ms["build_problem"] - ms["_particles"]
    ms["rest"] = ms["plan"] - ms["build_problem"] - ms["solve"]
    ms["calls"] = n
    keep = [{k: v for k, v in r.items() if not k.startswith("plan_time")} for r in out]
    return ms, keep


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=4, help="episodes per round (default 4)")
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds (default 5)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    compile_kernels()
    run(1, False)  # (first calls: imports, numba's cache)
    rows = {False: [], True: []}
    metrics = {}
    for _ in range(args.rounds):
        for baseline in (True, False):
            ms, m = run(args.cases, baseline)
            rows[baseline].append(ms)
            metrics.setdefault(baseline, m)
    same = metrics[True] == metrics[False]
    parts = ("plan", "_particles", "problem", "solve", "rest")
    names = {"plan": "the call", "_particles": "particle draws", "problem": "problem",
             "solve": "dual solve", "rest": "rest"}  # fmt: skip
    print(f"dsc-particle re-planning on CrowdNav circle crossings, {args.cases} episodes "
          f"({rows[False][0]['calls']} calls) per round, {args.rounds} rounds, one thread; "
          "medians over the rounds of each round's mean per call (ms):")  # fmt: skip
    print(f"{'':24}" + "".join(f"{names[p]:>16}" for p in parts))
    for baseline, label in ((True, "from_preference"), (False, "TrajectorySampler")):
        med = {p: statistics.median(r[p] for r in rows[baseline]) for p in parts}
        print(f"{label:24}" + "".join(f"{med[p]:>16.3f}" for p in parts))
    ratios = [b["plan"] / a["plan"] for a, b in zip(rows[False], rows[True], strict=True)]
    print(f"the call, from_preference / TrajectorySampler per round: median "
          f"{statistics.median(ratios):.2f}x ({min(ratios):.2f} to {max(ratios):.2f})")  # fmt: skip
    print(f"the episodes' outcomes the same both ways: {same}")
    if not same:
        raise SystemExit("the two samplers gave different episodes")


if __name__ == "__main__":
    main()
