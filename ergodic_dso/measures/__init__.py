"""Measures between preferences: overlaps (pair safety), wall masses, divergences.

* :mod:`~ergodic_dso.measures.overlaps`: ``<P^t, Q^t>`` in closed form, and the collision
  probability ``V_d(rho) <P^t, Q^t>``.
* :mod:`~ergodic_dso.measures.walls`: :class:`Walls` and the wall mass ``P^t(W)``.
* :mod:`~ergodic_dso.measures.divergences`: KL, the kernel ergodic metric and ``W_2^2`` to a
  prior.

The ``_``-modules hold the written-out internals (array namespaces, box masses, the 2-D box
mass from the corner CDFs, Genz's cubature beyond 2-D) that the problem layer's fast paths
share.
"""

from ergodic_dso.measures.divergences import *  # noqa: F403
from ergodic_dso.measures.divergences import __all__ as _divergences_all
from ergodic_dso.measures.overlaps import *  # noqa: F403
from ergodic_dso.measures.overlaps import __all__ as _overlaps_all
from ergodic_dso.measures.walls import *  # noqa: F403
from ergodic_dso.measures.walls import __all__ as _walls_all

__all__ = [*_overlaps_all, *_walls_all, *_divergences_all]
