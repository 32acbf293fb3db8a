"""The passing side: starts of a solve in each basin of a head-on encounter.

Two agents head-on on one line sit at a saddle of the overlap: its gradient across the line
is zero, so a local solver started on the line stays on it and meets the bound by slowing
down (or, without the motion constraints, by teleporting along the line). The problem has,
for each pair that meets, a *pass left*, a *pass right* and a *yield* basin.
:func:`passing_starts` builds one start in each, from any plan (the priors, or the previous
plan shifted by a step), in the order of the keep-right convention (right first):

* ``"left"`` / ``"right"``: every free agent of a meeting pair moves its intent towards its
  own left (right) around the meeting step ``t*``, by ``rho_ij / 2`` when both agents are
  free (``rho_ij`` when its partner is fixed), with the bump ``exp(-(t - t*)^2 / (2 w^2))``;
  both agents keeping to the same side of their own motion pass each other;
* ``"yield"``: the robot (agent 0) waits: its intent held at its current position (a
  motion whatever the speed limit, crossing no wall); the others as given.

Pairs meet when their intents come within ``reach`` times the contact distance within the
horizon; with several agents only those pairs are moved, and every meeting pair is moved to
the same side (left, or right), so the number of starts stays three.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.gaussian import GaussianPreference

__all__ = [
    "Encounter",
    "PassingStart",
    "encounters",
    "particle_sides",
    "passing_starts",
    "waiting",
    "yield_start",
]

#: pairs whose intents come within this multiple of the contact distance meet
REACH = 2.0


class Encounter(NamedTuple):
    """Two agents whose intents meet within the horizon.

    Attributes
    ----------
    i, j : int, the agents
    step : int, the step of their closest approach ``t*``
    distance : float, the distance of their intents there (m)
    """

    i: int
    j: int
    step: int
    distance: float


class PassingStart(NamedTuple):
    """One start of the passing-side search: its name and the preferences to solve from."""

    name: str
    preferences: list[Preference]


def encounters(
    prefs: Sequence[Preference],
    pairs: Sequence[tuple[int, int]],
    contact: Sequence[float] | Tensor,
    reach: float = REACH,
) -> list[Encounter]:
    """The pairs whose intents come within ``reach * contact`` of each other.

    Parameters
    ----------
    prefs : preferences with means ``(T, d)``
    pairs : the pairs ``(i, j)`` to check
    contact : contact distance ``rho_ij`` per pair (m), same order as ``pairs``
    """
    out = []
    for (i, j), rho in zip(pairs, contact, strict=True):
        dist = torch.linalg.vector_norm(prefs[i].mean() - prefs[j].mean(), dim=-1)
        t = int(dist.argmin())
        if float(dist[t]) < reach * float(rho):
            out.append(Encounter(i, j, t, float(dist[t])))
    return out


def _left_normal(mean: Tensor, start: Tensor, step: int) -> Tensor | None:
    """Unit normal to the left of the motion from ``start`` to ``mean[step]`` (2-D)."""
    ahead = mean[max(step, 0)] - start
    if float(torch.linalg.vector_norm(ahead)) < 1e-6:
        ahead = mean[-1] - start
    n = float(torch.linalg.vector_norm(ahead))
    if n < 1e-6:
        return None
    u = ahead / n
    return torch.stack([-u[1], u[0]])


def _moved(p: GaussianPreference, offset: Tensor) -> GaussianPreference:
    return GaussianPreference(p.mean() + offset, p.covariance(), validate=False, _chol=p.cholesky)


def passing_starts(
    prefs: Sequence[Preference],
    start: Tensor,
    free: Sequence[bool],
    pairs: Sequence[tuple[int, int]],
    contact: Sequence[float] | Tensor,
    width: float | None = None,
) -> list[PassingStart]:
    """Starts in the right, left and yield basins of the meeting pairs (empty if none meet).

    Parameters
    ----------
    prefs : list of Preference, one per agent (Gaussian agents are moved, others kept)
    start : Tensor (A, 2), current positions
    free : which agents the problem optimises (fixed ones are not moved)
    pairs, contact : the problem's pairs and their contact distances ``rho_ij`` (m)
    width : the bump's width in steps (default ``max(2, T / 5)``)
    """
    prefs = list(prefs)
    if not prefs or prefs[0].d != 2:
        return []
    meet = encounters(prefs, pairs, contact)
    if not meet:
        return []
    T = prefs[0].T
    w = max(2.0, T / 5.0) if width is None else float(width)
    rho = {(i, j): float(r) for (i, j), r in zip(pairs, contact, strict=True)}
    out = []
    for name, sign in (("right", -1.0), ("left", 1.0)):
        offsets: dict[int, Tensor] = {}
        for e in meet:
            both = free[e.i] and free[e.j]
            for a in (e.i, e.j):
                p = prefs[a]
                if not free[a] or not isinstance(p, GaussianPreference):
                    continue
                n = _left_normal(p.mean(), start[a].to(p.mean()), e.step)
                if n is None:
                    continue
                t = torch.arange(T, dtype=p.dtype, device=p.device)
                bump = torch.exp(-0.5 * ((t - e.step) / w) ** 2)
                amount = sign * rho[(e.i, e.j)] * (0.5 if both else 1.0)
                off = amount * bump[:, None] * n
                offsets[a] = off if a not in offsets else offsets[a] + off
        moved = [_moved(p, offsets[a]) if a in offsets else p for a, p in enumerate(prefs)]
        out.append(PassingStart(name, moved))
    held = yield_start(prefs, start, free)
    if held is not None:
        out.append(held)
    return out


def yield_start(
    prefs: Sequence[Preference], start: Tensor, free: Sequence[bool]
) -> PassingStart | None:
    """The ``"yield"`` start: the robot (agent 0) waiting at its current position
    (:func:`waiting`), the other agents as in ``prefs``; ``None`` where the robot is fixed
    or not Gaussian."""
    robot = prefs[0]
    if not free[0] or not isinstance(robot, GaussianPreference):
        return None
    return PassingStart("yield", [waiting(robot, start[0]), *prefs[1:]])


def waiting(p: GaussianPreference, position: Tensor) -> GaussianPreference:
    """``p`` with its intent held at ``position`` over the whole horizon (its spread kept):
    a start that is a motion whatever the speed limit, and that crosses no wall."""
    mean = position.to(p.mean()).expand_as(p.mean()).clone()
    return GaussianPreference(mean, p.covariance(), validate=False, _chol=p.cholesky)


def particle_sides(
    prefs: Sequence[Preference],
    free: Sequence[bool],
    pairs: Sequence[tuple[int, int]],
    contact: Sequence[float] | Tensor,
    start: Tensor,
) -> list[tuple[str, dict[int, Tensor]]]:
    """The passing basins of particle plans: for the pairs that meet, which trajectory
    samples of each free agent pass the other on its right, and which on its left.

    A sample of agent ``i`` passes ``j`` on its right when, at the meeting step ``t*``, it
    lies to the right of ``i``'s motion as seen from ``j``'s intent: ``u_i x (x_n - mu_j) <
    0`` with ``u_i`` the direction from ``i``'s current position to its intent at ``t*``.
    Returns ``[("right", {agent: mask (N,)}), ("left", ...)]`` (empty if nobody meets); an
    agent in several meeting pairs keeps the samples on the chosen side of all of them.
    """
    meet = encounters(prefs, pairs, contact)
    if not meet or prefs[0].d != 2:
        return []
    out = []
    for name, sign in (("right", -1.0), ("left", 1.0)):
        masks: dict[int, Tensor] = {}
        for e in meet:
            for a, b in ((e.i, e.j), (e.j, e.i)):
                p = prefs[a]
                if not free[a] or not hasattr(p, "particles"):
                    continue
                mean = p.mean()
                ahead = mean[e.step] - start[a].to(mean)
                n = float(torch.linalg.vector_norm(ahead))
                if n < 1e-6:
                    continue
                u = ahead / n
                rel = p.particles[e.step] - prefs[b].mean()[e.step]  # (N, 2)
                cross = u[0] * rel[:, 1] - u[1] * rel[:, 0]
                side = sign * cross > 0
                masks[a] = side if a not in masks else masks[a] & side
        out.append((name, masks))
    return out
