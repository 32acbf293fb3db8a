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
# # 01 Preferences, flexibility and the overlap constraint
#
# A *preference* is one probability density per time step over where an agent would like
# to be. Its mean sequence is the **intent**; the trace of its covariance is the
# **flexibility**, the agent's willingness to deviate (paper, Definitions 1 to 3). Safety
# between two agents is the **overlap** of their preferences, the inner product
# $\langle P, Q\rangle = \int p\,q\,dx$, and $\pi\rho^2\langle P, Q\rangle$ approximates the
# probability that they come closer than the collision radius $\rho$. Safety against the
# walls is the **wall mass** $P(x \in W)$.
#
# This notebook builds Gaussian and particle preferences, plots the overlap against the
# separation and the flexibility, checks the collision probability against Monte Carlo and
# computes the wall mass of a preference in the bottleneck's door.

# %%
# %matplotlib inline
import os

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

import ergodic_dso as eds
from ergodic_dso.navigation.scenes import make_scene
from ergodic_dso.studies.plotting import figure_preferences

# the test suite sets ERGODIC_DSO_SMALL=1 (small settings); opened by hand: the real ones
SMALL = os.environ.get("ERGODIC_DSO_SMALL", "0") == "1"
N_PARTICLES = 128 if SMALL else 1024  # particles per preference
N_MC = 20_000 if SMALL else 400_000  # Monte Carlo samples
torch.manual_seed(0)

# %% [markdown]
# ## Gaussian and particle preferences
#
# The open-space prior of a person: a straight line from the start to the goal at the
# preferred speed, with an isotropic spread whose variance grows with time. The particle
# preference draws trajectory samples of it (particle $n$ at successive steps is one
# trajectory) and smooths them with a small Gaussian kernel, a tenth of the prior's spread
# by default.

# %%
T, dt = 10, 0.2
gauss = eds.GaussianPreference.straight_line(
    torch.tensor([5.0, 0.0], dtype=torch.float64),
    torch.tensor([-5.0, 0.0], dtype=torch.float64),
    speed=1.2, dt=dt, T=T, std=0.3, diffusion=0.05,
)
gen = torch.Generator().manual_seed(0)
parts = eds.ParticlePreference.from_preference(gauss, N_PARTICLES, gen, lengthscale=1.0, dt=dt)
print("shapes: mean", tuple(gauss.mean().shape), "cov", tuple(gauss.covariance().shape),
      "particles", tuple(parts.particles.shape), "log-weights", tuple(parts.log_weights.shape))
print("flexibility tr Sigma^t, Gaussian :", np.round(eds.flexibility(gauss).numpy(), 3))
print("flexibility tr Cov^t, particles  :", np.round(eds.flexibility(parts).numpy(), 3))
print("bandwidth per step               :", np.round(parts.bandwidth.numpy(), 3))
print("Mardia kurtosis (2-D Gaussian: 8):", np.round(parts.kurtosis().numpy(), 2))

# %%
display(figure_preferences({"human (Gaussian)": gauss, "human (particles)": parts}, every=3))

# %% [markdown]
# ## Overlap against separation
#
# For two Gaussians the overlap is closed form,
# $\langle N(\mu_1, \Sigma_1), N(\mu_2, \Sigma_2)\rangle
# = N(\mu_1 - \mu_2; 0, \Sigma_1 + \Sigma_2)$; for particles it is a double sum over kernel
# pairs. With isotropic spreads $\sigma$ in 2-D it decays as $\exp(-s^2 / 4\sigma^2)$ with the
# separation $s$.

# %%
def point(x: float, std: float) -> eds.GaussianPreference:
    """A one-step 2-D Gaussian preference at (x, 0)."""
    return eds.GaussianPreference(
        torch.tensor([[x, 0.0]], dtype=torch.float64),
        std**2 * torch.eye(2, dtype=torch.float64)[None],
    )


seps = np.linspace(0.0, 2.5, 26)
stds = [0.15, 0.3, 0.5]
fig, ax = plt.subplots(figsize=(6, 3.8))
for s in stds:
    ov = [float(eds.overlap(point(0.0, s), point(x, s))[0]) for x in seps]
    line, = ax.semilogy(seps, ov, label=f"Gaussian, std {s} m")
    gp = eds.ParticlePreference.from_preference(point(0.0, s), N_PARTICLES, gen)
    qs = [eds.ParticlePreference.from_preference(point(x, s), N_PARTICLES, gen) for x in seps[::5]]
    ov_p = [float(eds.overlap(gp, q)[0]) for q in qs]
    ax.semilogy(seps[::5], ov_p, "o", color=line.get_color(), ms=4)
rho = 0.6  # two 0.3 m bodies
bound = eds.probability_to_overlap(0.01, rho)
ax.axhline(bound, color="k", ls="--", lw=1, label="bound for 1 % collision probability")
ax.set_xlabel("separation s [m]")
ax.set_ylabel(r"overlap $\langle P, Q\rangle$ [1/m$^2$]")
ax.set_ylim(1e-4, 20)
ax.legend(fontsize=8)
ax.set_title("Overlap vs separation (lines: closed form, dots: particles)", fontsize=10)
fig.tight_layout()

# %% [markdown]
# The particle overlaps (dots) follow the closed form, slightly above it: the kernel
# bandwidth adds its variance to both spreads.
#
# ## Flexibility as a way to make room
#
# At a fixed separation the overlap is *not* monotone in the spread: it peaks at
# $\sigma^2 = s^2/4$. An agent can make the constraint hold either by moving its intent
# away or, if it is close, by *narrowing* its preference (committing to its intent): that
# is the extra freedom distribution space coupling adds to trajectory space coupling.

# %%
sig = np.linspace(0.05, 1.2, 60)
fig, ax = plt.subplots(figsize=(6, 3.5))
for s in [0.6, 1.0, 1.5]:
    ov = [float(eds.overlap(point(0.0, v), point(s, v))[0]) for v in sig]
    ax.plot(sig, eds.overlap_to_probability(np.array(ov), rho), label=f"separation {s} m")
    ax.axvline(s / 2, color=ax.lines[-1].get_color(), ls=":", lw=1)
ax.axhline(0.01, color="k", ls="--", lw=1, label="1 % bound")
ax.set_xlabel(r"spread $\sigma$ of both agents [m] (dotted: $\sigma = s/2$)")
ax.set_ylabel(r"$\pi\rho^2\langle P, Q\rangle$")
ax.legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# ## Collision probability: closed form vs Monte Carlo
#
# $\pi\rho^2\langle P, Q\rangle$ is the probability that $X - Y$ falls in a disc of radius
# $\rho$ when the density of $X - Y$ is flat over that disc. It is accurate when the
# spreads are large compared with $\rho$ and overestimates near a peak of a narrow density.

# %%
rows = []
g = torch.Generator().manual_seed(1)
for s, std in [(1.0, 0.5), (1.5, 0.5), (1.0, 0.3), (2.0, 0.8)]:
    p, q = point(0.0, std), point(s, std)
    closed = float(eds.overlap_to_probability(eds.overlap(p, q), rho)[0])
    x = p.sample(N_MC, generator=g)[0]
    y = q.sample(N_MC, generator=g)[0]
    mc = float(((x - y).norm(dim=-1) < rho).double().mean())
    rows.append((s, std, closed, mc))
print(f"{'sep':>5} {'std':>5} {'pi rho^2 <P,Q>':>15} {'Monte Carlo':>12}")
for s, std, closed, mc in rows:
    print(f"{s:5.2f} {std:5.2f} {closed:15.4f} {mc:12.4f}")

# %% [markdown]
# ## Wall mass in the bottleneck's door
#
# The bottleneck has a 1.8 m door in a wall at $x = 0$. The walls are inflated by the
# agent's radius (0.3 m) so that the wall mass measures the agent's *centre* reaching a
# wall: the free gap is then 1.2 m. A preference centred in the door keeps its wall mass
# below 1 % only if it is narrow enough; off centre it must be narrower still.

# %%
scene = make_scene("bottleneck")
boxes = scene.walls.clone()
boxes[:, 0] -= 0.3
boxes[:, 1] += 0.3
walls = eds.Walls(boxes)
sig = np.linspace(0.05, 0.8, 40)
fig, ax = plt.subplots(figsize=(6, 3.5))
for y0 in [0.0, 0.3]:
    mass = [float(eds.wall_mass(eds.GaussianPreference(
        torch.tensor([[0.0, y0]], dtype=torch.float64),
        v**2 * torch.eye(2, dtype=torch.float64)[None]), walls)[0]) for v in sig]
    ax.plot(sig, mass, label=f"centre (0, {y0})")
# Monte Carlo check at one point
v, y0 = 0.4, 0.3
pt = eds.GaussianPreference(torch.tensor([[0.0, y0]], dtype=torch.float64),
                            v**2 * torch.eye(2, dtype=torch.float64)[None])
xs = pt.sample(N_MC, generator=g)[0]
mc = float(walls.contains(xs).double().mean())
ax.plot([v], [mc], "kx", label=f"Monte Carlo ({N_MC} samples)")
ax.axhline(0.01, color="k", ls="--", lw=1, label="1 % bound")
ax.set_xlabel(r"spread $\sigma$ [m]")
ax.set_ylabel("wall mass P(W)")
ax.legend(fontsize=8)
fig.tight_layout()
print(f"closed form {float(eds.wall_mass(pt, walls)[0]):.4f}, Monte Carlo {mc:.4f}")
