"""What is optimised per agent of a :class:`~ergodic_dso.problem.coupling.CouplingProblem`.

* Gaussian agents: ``"mean+cov"`` (distribution space coupling: intent and flexibility),
  ``"mean"`` (trajectory space coupling: the spread stays at the prior's), or ``"fixed"``;
* particle agents: ``"weights"`` (per-step log-weights of fixed prior samples),
  ``"trajectory-weights"`` (one log-weight per trajectory sample, shared by every step),
  ``"weights+positions"``, or ``"fixed"``.
"""

from __future__ import annotations

__all__ = ["FIXED_POSITION_MODES", "GAUSSIAN_MODES", "PARTICLE_MODES"]

GAUSSIAN_MODES = ("mean+cov", "mean", "fixed")
PARTICLE_MODES = ("weights", "trajectory-weights", "weights+positions", "fixed")
#: particle modes whose positions do not move (kernel tables can be computed once)
FIXED_POSITION_MODES = ("weights", "trajectory-weights", "fixed")
