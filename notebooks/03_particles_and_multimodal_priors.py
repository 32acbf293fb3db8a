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
# # 03 Particles and multimodal priors
#
# "Door A or door B": in a room with two doors a person's open-space preference is
# bimodal. A Gaussian can only approximate it by its moments (a mean *between* the doors,
# inside the wall, and a wide spread); a weighted particle set keeps both modes. This
# notebook builds the mixture prior the experiments use, samples it, solves one
# distribution space coupling on particles and on the moment-matched Gaussian, and shows
# how the robot's plan re-weights the person's particles.

# %%
# %matplotlib inline
import os
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

import ergodic_dso as eds
from ergodic_dso.navigation.scenes import make_scene
from ergodic_dso.navigation.strategies import PlannerConfig, make_strategy
from ergodic_dso.studies.episodes import ExperimentStrategy, initial_planning_state, via_point_prior
from ergodic_dso.studies.plotting import HUMAN_COLOR, ROBOT_COLOR, draw_preference, draw_scene

# the test suite sets ERGODIC_DSO_SMALL=1 (small settings); opened by hand: the real ones
SMALL = os.environ.get("ERGODIC_DSO_SMALL", "0") == "1"
HORIZON = 12 if SMALL else 20
N_PARTICLES = 64 if SMALL else 256

# %% [markdown]
# ## A mixture prior with one mode per door
#
# The scene: a wall at $x = 0$ with 1.2 m doors at $y = \pm 1.5$. The robot walks through
# the lower door; the person starts between the doors on the other side, 2 m from the
# wall, so that both reach the wall within the planning horizon. Mode $k$ of the
# person's prior follows the two-segment path start $\to$ door $k$ $\to$ goal at its
# preferred speed, with the open-space spread
# (`ergodic_dso.studies.episodes.via_point_prior`); the weights say how likely each door is.

# %%
scene = make_scene(
    "two_door_room", horizon=HORIZON, robot_start=[-2.5, -1.5], robot_goal=[3.0, -1.5],
    human_start=[2.0, 0.0], human_goal=[-3.0, 0.0],
)
cfg = PlannerConfig(dt=scene.dt, horizon=HORIZON, n_particles=N_PARTICLES)
doors = np.array([d.centre for d in scene.doors])  # (2, 2): lower, upper
weights = [0.5, 0.5]
start, goal = scene.starts[1].numpy(), scene.goals[1].numpy()
mix = via_point_prior(start, goal, float(scene.speeds[1]), cfg, doors, weights)
gauss = mix.moment_matched()
parts = eds.ParticlePreference.from_preference(
    mix, N_PARTICLES, torch.Generator().manual_seed(0), lengthscale=cfg.gp_lengthscale, dt=cfg.dt
)
print("mixture: T, K, d =", mix.T, mix.K, mix.d)
mid = HORIZON // 2
print(f"flexibility at step {mid}: mixture {float(mix.flexibility()[mid]):.2f}, "
      f"moment-matched {float(gauss.flexibility()[mid]):.2f}, "
      f"particles {float(parts.flexibility()[mid]):.2f} m^2")
walls = eds.Walls(scene.walls)
print("wall mass of the moment-matched Gaussian per step:",
      np.round(eds.wall_mass(gauss, walls).numpy(), 3))

# %%
fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
for ax, (title, pref, kw) in zip(axes, [
    ("mixture components", mix, dict(components=True)),
    ("moment-matched Gaussian", gauss, {}),
    (f"{N_PARTICLES} trajectory particles", parts, dict(particles=True, ellipses=False)),
], strict=True):
    draw_scene(ax, scene)
    draw_preference(ax, pref, HUMAN_COLOR, every=2, envelope=False, **kw)
    ax.set_title(title, fontsize=10)
    ax.set_xlim(-4, 4)
fig.tight_layout()

# %% [markdown]
# The moment-matched Gaussian sits in the wall between the doors: any planner that uses it
# sees a person spread thinly over both doors, and so a *low* overlap with a robot in
# either door. The particles keep the mass where the person can actually be.
#
# ## One coupling on particles, one on the moment-matched Gaussian
#
# The same planning state for `dsc-particle` (the robot's and the person's particles are
# re-weighted) and `dsc-gaussian` (both agents' Gaussian means and covariances). The
# wrapper `ExperimentStrategy` installs the mixture prediction, as the experiments do.

# %%
def prior_fn(h, pos, goal, speed, config):
    return via_point_prior(pos, goal, speed, config, doors, weights)


state = initial_planning_state(scene, cfg, human_prior_fn=prior_fn)
goals, speeds = scene.goals[1:].numpy(), scene.speeds[1:].numpy()
plans = {}
for name in ["dsc-particle", "dsc-gaussian"]:
    strat = ExperimentStrategy(make_strategy(name, cfg), goals, speeds, prior_fn)
    t0 = time.perf_counter()
    plans[name] = strat.plan(state)
    d = plans[name].diagnostics
    print(f"{name:13s} {d['status']:15s} objective {d['objective']:8.3f}  "
          f"max violation {d['max_violation']:.3g}  {time.perf_counter() - t0:.2f} s")

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
for ax, (name, plan) in zip(axes, plans.items(), strict=True):
    draw_scene(ax, scene)
    particles = name == "dsc-particle"
    draw_preference(ax, plan.robot, ROBOT_COLOR, label="robot plan", every=2,
                    envelope=False, particles=particles, ellipses=not particles)
    draw_preference(ax, plan.humans[0], HUMAN_COLOR, label="person (predicted)", every=2,
                    envelope=False, particles=particles, ellipses=not particles)
    ax.set_xlim(-4, 4)
    ax.set_title(name, fontsize=10)
axes[0].legend(fontsize=8, loc="upper left")
fig.tight_layout()

# %% [markdown]
# ## Where did the weight go?
#
# Each of the person's particles goes through one door (it was drawn from one mixture
# component). Summing the optimised weights per door gives the robot's *predicted* door
# probabilities after coupling: the coupling moves weight away from the door the robot
# takes, at the price of a KL divergence to the prior.

# %%
hp = plans["dsc-particle"].humans[0]
x = hp.particles  # (T, N, 2)
w = hp.weights  # (T, N)
# which door: the sign of y where the particle's trajectory is nearest x = 0
k_mid = x[..., 0].abs().argmin(0)
y_mid = x[k_mid, torch.arange(x.shape[1]), 1]
upper = y_mid > 0
print(f"mixture weights               : lower {weights[0]:.2f}  upper {weights[1]:.2f}")
print(f"prior particles (uniform)     : lower {float((~upper).double().mean()):.2f}  "
      f"upper {float(upper.double().mean()):.2f}")
for t in [0, HORIZON // 2, HORIZON - 1]:
    print(f"step {t:2d} optimised weights : lower {float(w[t][~upper].sum()):.2f}  "
          f"upper {float(w[t][upper].sum()):.2f}   (effective sample size "
          f"{float(hp.effective_sample_size()[t]):.1f} of {hp.N})")

fig, ax = plt.subplots(figsize=(5.5, 3.6))
t = HORIZON // 2
sc = ax.scatter(x[t, :, 0], x[t, :, 1], c=w[t] * hp.N, cmap="viridis", s=18)
draw_scene(ax, scene)
fig.colorbar(sc, ax=ax, label="weight x N (1 = prior weight)")
ax.set_title(f"person's particles at step {t}, coloured by optimised weight", fontsize=10)
ax.set_xlim(-4, 4)
fig.tight_layout()
display(fig)
plt.close(fig)

# %% [markdown]
# ## What the moment-matched Gaussian misses
#
# The robot's overlap with the person, per step, evaluated against the *mixture* (the
# belief the robot started from) and against its moment-matched Gaussian, for the robot's
# straight path through the lower door. The Gaussian underestimates the overlap near the
# door: the collision probability it reports is too small when the person does take the
# robot's door.

# %%
robot_prior = eds.GaussianPreference.straight_line(
    scene.starts[0], scene.goals[0], float(scene.speeds[0]), cfg.dt, HORIZON, std=cfg.prior_std,
)
rho = float(scene.radii[0] + scene.radii[1])
p_mix = eds.overlap_to_probability(eds.overlap(robot_prior, mix), rho)
p_gauss = eds.overlap_to_probability(eds.overlap(robot_prior, gauss), rho)
fig, ax = plt.subplots(figsize=(6, 3.4))
steps = np.arange(HORIZON)
ax.semilogy(steps, p_mix.numpy(), "o-", label="against the mixture")
ax.semilogy(steps, p_gauss.numpy(), "s-", label="against the moment-matched Gaussian")
ax.axhline(cfg.collision_probability, color="k", ls="--", lw=1, label="bound")
ax.set_xlabel("step")
ax.set_ylabel(r"$\pi\rho^2\langle P_r, P_h\rangle$")
ax.legend(fontsize=8)
fig.tight_layout()
print(f"peak collision probability: mixture {float(p_mix.max()):.3f}, "
      f"Gaussian {float(p_gauss.max()):.3f}")
