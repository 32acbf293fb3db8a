"""The problem's evaluators: which one a problem gets, what ``with_init`` shares, and the
stacked log bounds.

* :func:`~ergodic_dso.problem.evaluators.evaluator_for` gives an all-Gaussian problem the
  stacked :class:`~ergodic_dso.problem.gaussian.GaussianEvaluator`, any other the
  :class:`~ergodic_dso.problem.reference.ReferenceEvaluator`; both give the same numbers.
* ``with_init`` on the same particles shares the kernel tables (either problem's builds serve
  both); on other particles it does not.
* ``pair_log_bounds`` follows a bound written after construction (as ``merge_problems``
  does).
"""

from __future__ import annotations

import torch

import ergodic_dso as eds
from ergodic_dso.problem import (
    GaussianEvaluator,
    ParticleTables,
    ReferenceEvaluator,
    evaluator_for,
)

F64 = torch.float64
T = 5


def _gaussians():
    s = torch.linspace(0, 1, T, dtype=F64)[:, None]
    cov = 0.09 * torch.eye(2, dtype=F64).expand(T, 2, 2).clone()
    a = eds.GaussianPreference(s * torch.tensor([2.0, 0.0], dtype=F64) - 1.0, cov)
    b = eds.GaussianPreference(s * torch.tensor([-2.0, 0.1], dtype=F64) + 1.0, cov)
    return a, b


def _particles(seed: int = 1):
    a, b = _gaussians()
    return [
        eds.ParticlePreference.from_preference(p, 32, generator=torch.Generator().manual_seed(k))
        for k, p in enumerate((a, b), start=seed)
    ]


def test_evaluator_for_picks_the_stacked_path_for_gaussians():
    gauss = eds.CouplingProblem(list(_gaussians()), collision_probability=0.05)
    assert isinstance(gauss.evaluator, GaussianEvaluator) and gauss.gaussian_stacked
    assert isinstance(evaluator_for(gauss), GaussianEvaluator)
    parts = eds.CouplingProblem(_particles(), collision_probability=0.05)
    assert type(parts.evaluator) is ReferenceEvaluator and not parts.gaussian_stacked
    assert not hasattr(gauss, "_cache") and not hasattr(parts, "_cache")
    v = gauss.variables()
    with torch.no_grad():
        a, b = gauss.evaluate(v), ReferenceEvaluator(gauss).evaluate(v)
    torch.testing.assert_close(a.objective, b.objective, rtol=0, atol=1e-12)
    torch.testing.assert_close(a.constraints, b.constraints, rtol=0, atol=1e-12)


def test_with_init_shares_the_kernel_tables_of_the_same_particles():
    prob = eds.CouplingProblem(_particles(), collision_probability=0.05, walls=None)
    assert isinstance(prob.particle_tables, ParticleTables)
    warm = [p.with_weights(p.log_weights.flip(-1)) for p in prob.init]
    again = prob.with_init(warm)
    assert again.particle_tables is prob.particle_tables
    assert again.references is prob.references
    again.pair_log_overlaps(again.init)  # builds the table in the shared object
    assert (0, 1) in prob.particle_tables.kernels
    other = prob.with_init(_particles(seed=7))
    assert other.particle_tables is not prob.particle_tables
    assert not other.particle_tables.kernels


def test_pair_log_bounds_follow_a_written_bound():
    prob = eds.CouplingProblem(list(_gaussians()), max_overlap=0.2)
    first = prob.pair_log_bounds()
    assert first is prob.pair_log_bounds()  # stacked once
    prob.log_bounds[(0, 1)] = torch.linspace(-2.0, -1.0, T, dtype=F64)
    torch.testing.assert_close(prob.pair_log_bounds()[0], torch.linspace(-2.0, -1.0, T, dtype=F64))


def test_array_state_builds_its_tensors_when_read():
    """:class:`~ergodic_dso.problem.state.ArrayState` (the state of an array-path
    evaluation): the objective and constraints of the evaluation as tensors of the
    problem's dtype, the preferences from their builder, each made at first access."""
    import numpy as np

    from ergodic_dso.problem.state import ArrayState

    made = []
    g = np.array([-0.5, 0.25, 1.0])
    st = ArrayState(1.5, g, torch.float32, lambda: made.append(1) or ["p"])
    assert st._tensors is None and not made
    assert st.constraints.dtype == torch.float32 and st.objective.dtype == torch.float32
    torch.testing.assert_close(st.constraints, torch.tensor([-0.5, 0.25, 1.0]))
    assert float(st.objective) == 1.5 and st.constraints is st.constraints
    assert st.preferences == ["p"] and st.preferences == ["p"] and made == [1]
    st.objective = torch.tensor(2.0)
    assert float(st.objective) == 2.0 and st.constraints.shape == (3,)
