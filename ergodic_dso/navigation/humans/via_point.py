"""A wrapper that sends people through a via point before their goal."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from ergodic_dso.navigation.humans.base import HumanModel, WorldState

__all__ = ["ViaPointHuman"]


class ViaPointHuman(HumanModel):
    """A human model whose people first walk to a via point, then to their goal.

    Human ``h`` with a via point is handed ``vias[h]`` as its goal until it has passed it
    (it is within ``tolerance`` of it, or beyond it: ``(pos - via) . (goal - via) > 0``),
    and its true goal from then on. People without a via point are left alone.

    Parameters
    ----------
    base : HumanModel
    vias : dict[int, (2,)], human index to via point
    tolerance : float, distance (m) at which a via point counts as reached
    """

    def __init__(
        self, base: HumanModel, vias: Mapping[int, Sequence[float]], tolerance: float = 0.4
    ) -> None:
        self.base = base
        self.name = base.name
        self.vias = {int(h): np.asarray(v, dtype=np.float64) for h, v in vias.items()}
        self.tolerance = float(tolerance)
        self._passed: set[int] = set()

    @property
    def last_flexibility(self) -> np.ndarray | None:
        """The wrapped model's realised flexibility (None where it has none)."""
        return getattr(self.base, "last_flexibility", None)

    def _update(self, state: WorldState) -> None:
        for h, v in self.vias.items():
            if h >= state.n_humans or h in self._passed:
                continue
            pos, goal = state.humans_pos[h], state.humans_goal[h]
            if np.linalg.norm(pos - v) <= self.tolerance or np.dot(pos - v, goal - v) > 0:
                self._passed.add(h)

    def _redirected(self, state: WorldState) -> WorldState:
        goals = state.humans_goal.copy()
        for h, v in self.vias.items():
            if h < state.n_humans and h not in self._passed:
                goals[h] = v
        return dataclasses.replace(state, humans_goal=goals)

    def reset(self, state: WorldState) -> None:
        self._passed = set()
        self._update(state)
        self.base.reset(self._redirected(state))

    def step(self, state: WorldState) -> np.ndarray:
        self._update(state)
        return self.base.step(self._redirected(state))
