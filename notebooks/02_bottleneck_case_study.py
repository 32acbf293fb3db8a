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
# # 02 The bottleneck case study, strategy by strategy
#
# The paper's case study (section II): a 12 m x 8 m room split by a wall at $x = 0$ with a
# 1.8 m door. The robot (blue) goes from (-5, 0) to (5, 0) at 1.0 m/s, the person (orange)
# the other way at 1.2 m/s. Four strategies plan the robot's motion:
#
# | strategy | what is optimised |
# |---|---|
# | `ptp` | prediction then planning: the person fixed at its prior, the robot plans alone |
# | `tsc` | trajectory space coupling: both trajectories, spreads fixed at the open-space prior |
# | `dsc-gaussian` | distribution space coupling: both agents' Gaussian means *and* covariances |
# | `dsc-particle` | distribution space coupling on weighted trajectory samples |
#
# First one planning call each from the start (the paper's Figure 2), then the closed
# loop against a cooperative person who solves the same coupling with its own flexibility
# (Figure 3 and the metrics).

# %%
# %matplotlib inline
import os
import time

import numpy as np
from IPython.display import display

from ergodic_dso.navigation.scenes import make_scene
from ergodic_dso.navigation.simulation import SimulationConfig, simulate
from ergodic_dso.navigation.strategies import PlannerConfig, make_strategy
from ergodic_dso.studies.episodes import episode_record, initial_planning_state
from ergodic_dso.studies.plotting import (
    figure_evolution,
    figure_flexibility,
    figure_metrics,
    figure_strategies,
)

# the test suite sets ERGODIC_DSO_SMALL=1 (small settings); opened by hand: the real ones
SMALL = os.environ.get("ERGODIC_DSO_SMALL", "0") == "1"
HORIZON = 15 if SMALL else 25  # planning horizon of the single calls (steps of 0.2 s)
N_PARTICLES = 64 if SMALL else 256
STRATEGIES = ["ptp", "tsc", "dsc-gaussian", "dsc-particle"]
# The closed loop: a cooperative person plans too, so every step costs two solves.
LOOP_STRATEGIES = ["tsc", "dsc-gaussian"] if SMALL else STRATEGIES
LOOP_TIME = 1.6 if SMALL else SimulationConfig().max_time  # seconds simulated (20 s)
LOOP_HORIZON = 8 if SMALL else HORIZON
# With SMALL the agents start 5 m apart (x = -2.5 and 2.5) so that they meet at the door
# within the short horizon and the short loop; otherwise the paper's starts (x = -5, 5).
SCENE_KW = (
    dict(robot_start=[-2.5, 0.0], robot_goal=[2.5, 0.0], human_start=[2.5, 0.0],
         human_goal=[-2.5, 0.0])
    if SMALL else {}
)

# %% [markdown]
# ## One planning call per strategy (paper, Figure 2)
#
# Every strategy plans from the same state: both agents at rest at their starts, the
# person predicted by its open-space prior (straight line, 0.3 m spread growing with
# time). Dashed lines are the preferences' 2-sigma envelopes across the motion.

# %%
scene = make_scene("bottleneck", horizon=HORIZON, **SCENE_KW)
cfg = PlannerConfig(dt=scene.dt, horizon=HORIZON, n_particles=N_PARTICLES)
state = initial_planning_state(scene, cfg)
plans = {}
for name in STRATEGIES:
    t0 = time.perf_counter()
    plans[name] = make_strategy(name, cfg).plan(state)
    d = plans[name].diagnostics
    print(f"{name:13s} {d['status']:15s} objective {d['objective']:9.3f}  "
          f"max violation {d['max_violation']:.3g}  {time.perf_counter() - t0:.2f} s")
display(figure_strategies(plans, scene))

# %% [markdown]
# What to look for: `ptp` keeps the person on its straight line and has to plan around it
# alone; `tsc` moves both intents but keeps the open-space spreads, so the only way to meet
# the overlap bound in the door is to move the means apart; the two `dsc` variants also
# narrow the spreads near the door (flexibility changes), so they need smaller detours.
# The flexibility of each agent's plan along the horizon:

# %%
print("step           " + " ".join(f"{t:5d}" for t in range(0, HORIZON, 3)))
for name, plan in plans.items():
    fr = plan.robot.flexibility().numpy()[::3]
    fh = plan.humans[0].flexibility().numpy()[::3]
    print(f"{name:13s} R " + " ".join(f"{v:5.2f}" for v in fr))
    print(f"{'':13s} H " + " ".join(f"{v:5.2f}" for v in fh))

# %% [markdown]
# ## The closed loop (paper, Figure 3)
#
# Receding horizon: the robot plans, moves one 0.2 s step toward its planned intent, the
# cooperative person does the same with its own planner, and the next plan is warm-started
# from the last. These are `make case-study`'s episodes (the same scene, 20 s, horizon 25,
# 256 particles, every strategy; a few minutes); the test suite runs a short loop of two
# strategies instead (`ERGODIC_DSO_SMALL=1`).

# %%
loop_scene = make_scene("bottleneck", horizon=LOOP_HORIZON, **SCENE_KW)
loop_cfg = PlannerConfig(dt=loop_scene.dt, horizon=LOOP_HORIZON, n_particles=N_PARTICLES)
episodes = {}
for name in LOOP_STRATEGIES:
    t0 = time.perf_counter()
    episodes[name] = simulate(
        loop_scene, name, "cooperative", SimulationConfig(max_time=LOOP_TIME), loop_cfg
    )
    print(f"{name:13s} {len(episodes[name].plans)} steps in {time.perf_counter() - t0:.1f} s")

# %%
display(figure_evolution(episodes["dsc-gaussian"], n_snapshots=2 if SMALL else 4))

# %% [markdown]
# ## Metrics
#
# The minimum separation (centre distance minus the two radii), the progress toward the
# goal, the smoothness and the planning time per call. (In the test suite's short loop
# nobody reaches the goal, so the time to goal is "never" and the door gap infinite.)

# %%
summary = {name: episode_record(ep) for name, ep in episodes.items()}
keys = ["progress", "min_separation", "path_length", "peak_accel", "rms_jerk",
        "pacing_mismatch", "plan_time_mean"]
for name, m in summary.items():
    print(f"{name:13s} " + "  ".join(f"{k} {m[k]:.3g}" for k in keys))
display(figure_metrics({n: {k: m[k] for k in keys} for n, m in summary.items()}, keys=keys))

# %%
display(figure_flexibility(episodes))
print("predicted vs realised flexibility of the person, first step of each plan (m^2):")
for name, ep in episodes.items():
    pred = np.array([float(p.humans[0].flexibility()[0]) for p in ep.plans])
    real = ep.human_flex[0] if ep.human_flex is not None else np.full_like(pred, np.nan)
    print(f"{name:13s} predicted {np.round(pred[:6], 3)}  realised {np.round(real[:6], 3)}")
