"""``CouplingProblem`` refuses bad arguments up front, naming the argument."""

from __future__ import annotations

import math

import pytest
import torch

import ergodic_dso as eds

F64 = torch.float64
T = 4


def _priors(A: int = 2) -> list[eds.GaussianPreference]:
    out = []
    for a in range(A):
        mean = torch.zeros(T, 2, dtype=F64) + torch.tensor([float(a), 0.0], dtype=F64)
        out.append(eds.GaussianPreference(mean, 0.1 * torch.eye(2, dtype=F64).expand(T, 2, 2)))
    return out


# (arguments, the name the message must hold)
BAD = {
    "radius_nan": ({"radius": math.nan}, "radius"),
    "radius_inf": ({"radius": math.inf}, "radius"),
    "radius_zero": ({"radius": 0.0}, "radius"),
    "radius_negative": ({"radius": -0.3}, "radius"),
    "radius_wrong_length": ({"radius": [0.3, 0.3, 0.3]}, "radius"),
    "smoothness_nan": ({"smoothness": math.nan}, "smoothness"),
    "smoothness_inf": ({"smoothness": math.inf}, "smoothness"),
    "smoothness_negative": ({"smoothness": -1.0}, "smoothness"),
    "collision_width_negative": ({"collision_width": -1.0}, "collision_width"),
    "collision_width_zero": ({"collision_width": 0.0}, "collision_width"),
    "collision_width_nan": ({"collision_width": math.nan}, "collision_width"),
    "collision_width_inf": ({"collision_width": math.inf}, "collision_width"),
    "collision_probability_3x3": (
        {"collision_probability": torch.full((3, 3), 0.01)},
        "collision_probability",
    ),
    "collision_probability_vector": (
        {"collision_probability": torch.full((2,), 0.01)},
        "collision_probability",
    ),
    "collision_probability_one": ({"collision_probability": 1.0}, "collision_probability"),
    "collision_probability_nan": ({"collision_probability": math.nan}, "collision_probability"),
    "optimize_too_short": ({"optimize": ["mean+cov"]}, "optimize"),
    "optimize_unknown": ({"optimize": ["mean+cov", "everything"]}, "optimize"),
    "free_too_long": ({"free": [True, True, True]}, "free"),
    "pairs_same_agent": ({"pairs": [(0, 0)]}, "pairs"),
    "pairs_one_index": ({"pairs": [(0,)]}, "pairs"),
    "pairs_three_indices": ({"pairs": [(0, 1, 2)]}, "pairs"),
    "budget_nan": ({"aggregate": True, "budget": math.nan}, "budget"),
    "budget_inf": ({"aggregate": True, "budget": math.inf}, "budget"),
    "budget_zero": ({"aggregate": True, "budget": 0.0}, "budget"),
    "budget_negative": ({"aggregate": True, "budget": -2.0}, "budget"),
    "budget_text": ({"aggregate": True, "budget": "T"}, "budget"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_argument_is_refused_by_name(case):
    kwargs, name = BAD[case]
    kwargs = {"collision_probability": 0.01, **kwargs}
    with pytest.raises(ValueError, match=name):
        eds.CouplingProblem(_priors(), **kwargs)


def test_a_good_problem_still_builds():
    prob = eds.CouplingProblem(_priors(), collision_probability=0.01, collision_width=0.15)
    assert prob.A == 2 and prob.T == T
