"""The CrowdNav study: the runner through the sweep's registry, the summary's intervals, the
table and the figures."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ergodic_dso.studies.crowdnav import (
    bootstrap_ratio,
    crowdnav_summary,
    crowdnav_table,
    plot_crowdnav_episode,
    plot_crowdnav_summary,
    simulate_crowdnav_episode,
    t_interval,
    wilson_interval,
)
from ergodic_dso.studies.sweep import RUNNERS, run_sweep

pytest.importorskip("pyrvo")


def test_a_tiny_sweep_through_the_registered_runner(tmp_path):
    assert RUNNERS["crowdnav"] == "ergodic_dso.studies.crowdnav:run_crowdnav_episode"
    cfg = {
        "name": "crowdnav_tiny",
        "run": "crowdnav",
        "base": {"scenario": "circle", "n_humans": 5, "human": "orca"},
        "runs": [{"policy": "orca", "label": "orca"}],
        "seeds": {"range": [0, 2]},
    }
    res = run_sweep(cfg, tmp_path / "out", backend="serial", progress=False)
    assert [r["status"] for r in res.records] == ["ok", "ok"]
    m = res.records[0]["metrics"]
    assert m["outcome"] in ("success", "collision", "timeout")
    assert m["case_seed"] == 100.0 and res.records[1]["metrics"]["case_seed"] == 101.0
    assert m["success"] + m["collision"] + m["timeout"] == 1.0
    rows = crowdnav_summary(tmp_path / "out", by=["label"])
    assert len(rows) == 1 and rows[0]["n"] == 2 and rows[0]["label"] == "orca"
    k = sum(r["metrics"]["success"] for r in res.records)
    assert rows[0]["success"] == k / 2
    assert (rows[0]["success_lo"], rows[0]["success_hi"]) == pytest.approx(wilson_interval(k, 2))
    table = crowdnav_table(rows, ["label"])
    assert table.splitlines()[2].startswith("| orca | 2 |")
    png = tmp_path / "summary.png"
    plot_crowdnav_summary(rows, png, ["label"])
    assert png.stat().st_size > 0


def test_wilson_interval_known_values():
    # the standard 95 % Wilson intervals of 0/10 and 5/10
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=5e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=5e-5)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=5e-5)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError, match="k <= n"):
        wilson_interval(3, 2)


def test_t_interval_and_bootstrap():
    mean, lo, hi = t_interval([1.0, 2.0, 3.0, math.nan])
    # t_{0.975, 2} = 4.302653, s = 1: half-width 4.302653 / sqrt(3)
    assert mean == 2.0 and hi - mean == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    assert lo == pytest.approx(2 * mean - hi)
    assert math.isnan(t_interval([5.0])[1]) and math.isnan(t_interval([])[0])
    num, den = np.array([1.0, 0.0, 3.0, 2.0]), np.array([10.0, 20.0, 10.0, 10.0])
    r = bootstrap_ratio(num, den, seed=3)
    assert r == bootstrap_ratio(num, den, seed=3)
    assert r[0] == pytest.approx(6.0 / 50.0) and r[1] <= r[0] <= r[2]


def test_episode_figure(tmp_path):
    ep, out = simulate_crowdnav_episode(policy="orca", seed=1)
    assert ep.metrics is out and ep.times[-1] == pytest.approx(out["end_time"])
    png = tmp_path / "episode.png"
    plot_crowdnav_episode(ep, png)
    assert png.stat().st_size > 0
    fig = plot_crowdnav_episode([ep, ep], None, ["a", "b"])
    assert [ax.get_title() for ax in fig.axes] == ["a", "b"]


def test_the_runner_compiles_the_kernels_once_before_a_strategys_first_plan(monkeypatch):
    """A strategy's first episode in a process compiles (or loads) the solvers' kernels
    before its first timed plan, later ones do not; the reactive baselines never."""
    from ergodic_dso.solvers import _compile
    from ergodic_dso.studies import crowdnav

    calls = []
    monkeypatch.setattr(_compile, "compile_kernels", lambda: calls.append(1) or 0.0)
    monkeypatch.setattr(_compile, "_COMPILED", False)
    short = {"setting": {"time_limit": 0.5}}
    crowdnav.run_crowdnav_episode(policy="orca", **short)
    assert calls == []
    plan = {"planner": {"motion": False, "passing_sides": False}}
    for seed in (0, 1):
        m = crowdnav.run_crowdnav_episode(policy="ptp", seed=seed, **plan, **short)
        assert m["plan_time_max"] > 0
    assert calls == [1]


_NO_NEW_SIGNATURES = """
import importlib, json
from ergodic_dso.solvers import ensure_compiled
ensure_compiled()
MODS = ['ergodic_dso.solvers.dual._numba', 'ergodic_dso.solvers._al_numba',
        'ergodic_dso.solvers._trajectory_dual_numba', 'ergodic_dso.solvers._lbfgs_numba',
        'ergodic_dso.measures._bvn2_numba', 'ergodic_dso.problem._fused2_numba']
def snap():
    out = {}
    for m in MODS:
        for k, v in vars(importlib.import_module(m)).items():
            if hasattr(v, 'signatures'):
                out[m + '.' + k] = {str(s) for s in v.signatures}
    return out
before = snap()
from ergodic_dso.studies.crowdnav import run_crowdnav_episode
for policy in ('ptp', 'tsc', 'dsc-gaussian', 'dsc-particle', 'ibr'):
    run_crowdnav_episode(policy=policy, robot_visible=True, seed=0,
                         planner={'motion': False, 'passing_sides': False})
after = snap()
print(json.dumps(sorted(k for k in after if after[k] - before.get(k, set()))))
"""


def test_compile_kernels_covers_every_kernel_a_crowdnav_strategy_calls():
    """After ``ensure_compiled()`` no CrowdNav strategy's episode compiles (or loads) a
    numba kernel of a new type signature, so none of its timed plans carries one (checked
    in a fresh process, whose kernels are only those loaded since it started)."""
    import json
    import os
    import subprocess
    import sys

    pytest.importorskip("numba")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", _NO_NEW_SIGNATURES], capture_output=True,
                         text=True, env=env, timeout=900, check=True)  # fmt: skip
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
