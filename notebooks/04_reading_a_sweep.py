# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 04 Reading a sweep's results
#
# A sweep expands a YAML config (``base`` deep-merged with each ``runs`` entry, each grid
# point and each seed) into runs, calls the run function on each and appends one JSON
# record per finished run to ``OUT/records.jsonl``. This notebook runs two tiny sweeps
# into a temporary directory and reads them back: records, the per-run summary table,
# aggregates (mean ± std per group) and a plot. The experiments in ``experiments/*.yaml``
# are read the same way (see ``experiments/README.md``).

# %%
# %matplotlib inline
import json
import os
import tempfile
from pathlib import Path

from IPython.display import display

from ergodic_dso.studies.sweep import (
    aggregate,
    expand_config,
    format_table,
    load_records,
    plot_sweep,
    run_sweep,
    summary_table,
)

# the test suite sets ERGODIC_DSO_SMALL=1 (small settings); opened by hand: the real ones
SMALL = os.environ.get("ERGODIC_DSO_SMALL", "0") == "1"
tmp = Path(tempfile.mkdtemp(prefix="ergodic_dso_sweep_"))

# %% [markdown]
# ## A toy sweep
#
# ``ergodic_dso.studies.sweep:_toy_run`` stands in for an experiment: ``y = scale * x^2`` plus
# seeded noise. The config is a plain dict here; in a YAML file it has the same keys.

# %%
toy = {
    "name": "toy",
    "run": "ergodic_dso.studies.sweep:_toy_run",
    "grid": {"x": [0.0, 0.5, 1.0, 1.5, 2.0], "scale": [1.0, 2.0]},
    "seeds": [0, 1, 2],
}
runs = expand_config(toy)
print(len(runs), "runs; the first:", runs[0])
res = run_sweep(toy, tmp / "toy", backend="serial", progress=False)
print(f"{res.n_ok} ok, {res.n_failed} failed in {res.seconds:.2f} s ->", sorted(
    p.name for p in res.out.iterdir()))

# %% [markdown]
# Every record keeps the run's params, its metrics, its status and provenance (time,
# version, host). ``load_records`` reads them back (the last record per run id).

# %%
records = load_records(tmp / "toy")
print(json.dumps({k: records[0][k] for k in ("run_id", "status", "params", "metrics")}, indent=1))
table = summary_table(records)
print(format_table(table[:4], ["run_id", "x", "scale", "seed", "y", "seconds"]))

# %% [markdown]
# ``aggregate`` groups the ok runs by params and gives mean, std (sample, over the seeds
# here), min, max and count per metric; ``plot_sweep`` draws a metric against a param, one
# line per value of ``hue``, with a ±1 std band.

# %%
rows = aggregate(records, by=["scale", "x"], metrics=["y"])
print(format_table(
    [{"scale": r["scale"], "x": r["x"], "n": r["n"],
      "y": f"{r['y_mean']:.3f} ± {r['y_std']:.3f}"} for r in rows]
))
display(plot_sweep(records, x="x", y="y", hue="scale"))

# %% [markdown]
# ## A two-run sweep of real episodes
#
# The experiments' run function, ``ergodic_dso.studies.episodes:run_episode``: two strategies
# in the paper's bottleneck against an ORCA person, the case study's episode length (20 s)
# and horizon (25 steps); the test suite shrinks them to a 1 s episode in a 5 m room. Dotted
# keys (``scene_kwargs.door_width``) address nested params, in the grid as in ``base``.

# %%
short = {"robot_start": [-2.5, 0.0], "robot_goal": [2.5, 0.0], "human_start": [2.5, 0.0],
         "human_goal": [-2.5, 0.0]}
real = {
    "name": "bottleneck_orca",
    "run": "ergodic_dso.studies.episodes:run_episode",
    "base": {
        "scene": "bottleneck",
        "human": "orca",
        "max_time": 1.0 if SMALL else 20.0,
        "horizon": 6 if SMALL else 25,
        "scene_kwargs": short if SMALL else {},
    },
    "grid": {"strategy": ["ptp", "dsc-gaussian"], "scene_kwargs.door_width": [1.8]},
}
print(len(expand_config(real)), "runs")
res = run_sweep(real, tmp / "real", backend="serial", progress=False)
print(f"{res.n_ok} ok, {res.n_failed} failed in {res.seconds:.1f} s")
for r in res.failed:
    print(r["error"])

# %%
metrics = ["progress", "min_separation", "path_length", "plan_time_mean"]
rows = aggregate(res.records, by=["strategy"], metrics=metrics)
print(format_table([{"strategy": r["strategy"], **{m: round(r[m + "_mean"], 3) for m in metrics}}
                    for r in rows]))
print("episode status:", {r["params"]["strategy"]: r["metrics"]["status"] for r in res.records})

# %% [markdown]
# A categorical ``x`` (the strategy) plots as categories:

# %%
display(plot_sweep(res.records, x="strategy", y="min_separation", hue=None))

# %% [markdown]
# ## The experiments' results, if they are here
#
# ``python -m ergodic_dso.studies.sweep experiments/NAME.yaml --out results/experiments/NAME``
# writes the records this cell reads (they are not part of the repository).

# %%
root = Path("results/experiments")
for cand in [root, Path("..") / root]:
    if cand.is_dir():
        root = cand
        break
for name in ["multimodal", "door_width", "crowd_density"]:
    path = root / name / "records.jsonl"
    if not path.is_file():
        print(f"{name}: no results at {path}")
        continue
    recs = load_records(path)
    ok = [r for r in recs if r["status"] == "ok"]
    print(f"{name}: {len(recs)} runs, {len(ok)} ok")
