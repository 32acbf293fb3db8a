"""Paper Figure 4 in 1-D: trajectory space against distribution space coupling.

Two agents approach each other on a line over ``T`` steps: the robot's open-space intent
moves right, the human's left, and the two cross near the middle. Both are solved as one
:class:`~ergodic_dso.CouplingProblem` with the same collision bound and KL divergence:

* **trajectory space coupling** (left): ``optimize=["mean", "mean"]``, the positions move
  and the spreads stay at the prior's (static flexibility);
* **distribution space coupling** (right): ``optimize=["mean+cov", "mean+cov"]``, the
  spreads evolve too.

Every step is one row of curves, time running downwards: faint curves are the priors, solid
curves the optimised preferences, and the line through the rows is each agent's intent.
The trajectory space solution is feasible for distribution space coupling, so the latter's
objective can only be lower.

Usage::

    python experiments/figure4_1d.py --out results/figure4

writes ``figure4_1d.png`` and prints the objectives, flexibilities per step and constraint
violations of both solutions.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

import ergodic_dso as eds

# Colours of the library's figures (ergodic_dso.studies.plotting).
ROBOT_COLOR = "#1f5fa8"
HUMAN_COLOR = "#e8780c"

T = 5
ROBOT_MEANS = [-1.2, -0.7, -0.2, 0.3, 0.8]  # moving right, 0.5 per step
HUMAN_MEANS = [1.0, 0.5, 0.0, -0.5, -1.0]  # moving left, 0.5 per step
ROBOT_STD = 0.25
HUMAN_STD = 0.35
COLLISION_PROBABILITY = 0.05
RADIUS = 0.25  # per agent; rho = 0.5, so the 1-D bound is p / (2 rho) = 0.05 per metre


def priors() -> list[eds.GaussianPreference]:
    """The robot's and the human's open-space preferences, ``(T, 1)`` means."""
    out = []
    for means, std in ((ROBOT_MEANS, ROBOT_STD), (HUMAN_MEANS, HUMAN_STD)):
        m = torch.tensor(means, dtype=torch.float64).reshape(T, 1)
        cov = torch.full((T, 1, 1), std**2, dtype=torch.float64)
        out.append(eds.GaussianPreference(m, cov))
    return out


def solve_both() -> dict[str, eds.SolveResult]:
    """Trajectory space (``"tsc"``) and distribution space (``"dsc"``) coupling."""
    pri = priors()
    out = {}
    for name, mode in (("tsc", "mean"), ("dsc", "mean+cov")):
        problem = eds.CouplingProblem(
            pri,
            collision_probability=COLLISION_PROBABILITY,
            radius=RADIUS,
            optimize=[mode, mode],
        )
        out[name] = eds.solve(problem)
    return out


def _density(p: eds.Preference, x: np.ndarray) -> np.ndarray:
    pts = torch.as_tensor(x, dtype=p.dtype).reshape(1, -1, 1).expand(p.T, -1, 1)
    return p.prob(pts).numpy()


def figure(results: dict[str, eds.SolveResult], path: Path) -> Figure:
    """Two panels of ``T`` rows of densities; saved as a PNG at ``path``."""
    pri = priors()
    x = np.linspace(-2.4, 2.4, 600)
    prior_dens = [_density(p, x) for p in pri]
    peak = max(
        float(np.max(_density(p, x))) for r in results.values() for p in r.preferences
    )
    scale = 0.85 / peak  # the tallest curve fills 85 % of a row
    fig = Figure(figsize=(10.0, 6.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    titles = {
        "tsc": "Trajectory space coupling\n(positions move, spreads fixed)",
        "dsc": "Distribution space coupling\n(positions and spreads move)",
    }
    colors = (ROBOT_COLOR, HUMAN_COLOR)
    names = ("robot", "human")
    for ax, (key, res) in zip(axes, results.items(), strict=True):
        for i, (p, color) in enumerate(zip(res.preferences, colors, strict=True)):
            dens = _density(p, x)
            mean = p.mean()[:, 0].numpy()
            for t in range(T):
                base = -float(t)  # time runs downwards, one row per step
                ax.plot(x, base + scale * prior_dens[i][t], color=color, lw=1.0, ls="--",
                        alpha=0.45)
                ax.fill_between(x, base, base + scale * dens[t], color=color, alpha=0.18, lw=0)
                ax.plot(x, base + scale * dens[t], color=color, lw=1.8)
            # The intent: the optimised mean at every step, joined across the rows.
            ax.plot(mean, -np.arange(T), color=color, lw=1.2, marker="o", ms=4,
                    label=f"{names[i]} intent")
        flex = [p.flexibility().numpy() for p in res.preferences]
        for t in range(T):
            ax.axhline(-t, color="0.85", lw=0.6, zorder=0)
            # Flexibility tr Sigma of both agents at this step, at the row's right end.
            for i, dy in ((0, 0.62), (1, 0.42)):
                ax.text(x[-1] - 0.05, -t + dy, f"{flex[i][t]:.3f}", color=colors[i],
                        fontsize=8, ha="right", va="center")
            if t == 0:
                ax.text(x[-1] - 0.05, 0.85, "flexibility", color="0.35", fontsize=8,
                        ha="right", va="center")
        ax.set_title(f"{titles[key]}\nobjective {res.objective:.3f}", fontsize=11)
        ax.set_xlabel("position x (m)")
        ax.set_xlim(x[0], x[-1])
    axes[0].set_yticks(-np.arange(T), [f"t = {t + 1}" for t in range(T)])
    axes[0].set_ylabel("time step (one row of densities per step)")
    axes[0].set_ylim(-(T - 1) - 0.25, 1.05)
    handles = [
        axes[0].plot([], [], color="0.3", ls="--", alpha=0.6, label="prior preference")[0],
        axes[0].plot([], [], color="0.3", lw=1.8, label="optimised preference")[0],
    ]
    lines = [h for h in axes[0].get_lines() if h.get_label().endswith("intent")]
    fig.legend(handles=[*handles, *lines], loc="lower center", ncol=4, frameon=False,
               bbox_to_anchor=(0.5, -0.01))
    fig.subplots_adjust(bottom=0.15, top=0.86, wspace=0.06)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return fig


def main(argv: list[str] | None = None) -> dict[str, eds.SolveResult]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/figure4", help="output folder")
    args = parser.parse_args(argv)
    results = solve_both()
    out = Path(args.out) / "figure4_1d.png"
    figure(results, out)
    bound = COLLISION_PROBABILITY / eds.ball_volume(2 * RADIUS, 1)
    print(f"1-D Figure 4: T = {T}, overlap bound {bound:.4g} per metre")
    for key, res in results.items():
        print(f"{key}: status {res.status}, objective {res.objective:.6f}, "
              f"max_violation {res.max_violation:.3g}")
        for i, name in enumerate(("robot", "human")):
            flex = res.preferences[i].flexibility().numpy()
            print(f"  {name} flexibility per step: " + " ".join(f"{f:.4f}" for f in flex))
    saved = 1 - results["dsc"].objective / results["tsc"].objective
    print(f"distribution space coupling lowers the objective by {100 * saved:.1f} %")
    print(f"wrote {out}")
    assert math.isfinite(results["dsc"].objective)
    return results


if __name__ == "__main__":
    main()
