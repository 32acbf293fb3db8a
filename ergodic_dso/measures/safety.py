"""Re-exports of the safety measures under ``ergodic_dso.measures.safety``.

This module exists for the old import paths only, including the underscored names of the
written-out internals that modules outside this package import from here. The code lives in
:mod:`~ergodic_dso.measures.overlaps` (pair overlaps), :mod:`~ergodic_dso.measures.walls`
(:class:`Walls`, :func:`wall_mass`) and the internal modules
:mod:`~ergodic_dso.measures._ops`, :mod:`~ergodic_dso.measures._boxes`,
:mod:`~ergodic_dso.measures._gauss2` and :mod:`~ergodic_dso.measures._genz`.
"""

from ergodic_dso.measures import _boxes, _gauss2, _genz, _ops
from ergodic_dso.measures.overlaps import (
    ball_volume,
    log_overlap,
    overlap,
    overlap_to_probability,
    probability_to_overlap,
)
from ergodic_dso.measures.walls import Walls, wall_mass

__all__ = [
    "Walls",
    "ball_volume",
    "log_overlap",
    "overlap",
    "overlap_to_probability",
    "probability_to_overlap",
    "wall_mass",
]

# The underscored names under which modules outside this package import the internals.
_active_cells = _boxes.active_cells
_box_mass_diag = _boxes.box_mass_diag
_box_mass_diag_vjp = _boxes.box_mass_diag_vjp
_box_mass_iso = _boxes.box_mass_iso
_genz_rule = _boxes.genz_rule
_legendre = _boxes.legendre
_ndtr_diff = _boxes.ndtr_diff
_ndtr_diff_ops = _boxes.ndtr_diff_ops
_skip_threshold = _boxes.skip_threshold
_Genz2 = _gauss2.Genz2
_box_mass_chol2 = _gauss2.box_mass_chol2
_chol2 = _gauss2.chol2
_genz2_backward = _gauss2.genz2_backward
_genz2_forward = _gauss2.genz2_forward
_box_mass_full = _genz.box_mass_full
_NumpyOps = _ops.NumpyOps
_TorchOps = _ops.TorchOps
