"""Bad input at the public entries of the distributions, the measures and the solvers.

Every case calls one entry point with one bad argument and asserts the exception type
(``ValueError`` for a bad value, ``TypeError`` for a wrong type) and that the message names
the argument. The cases are generated from tables: per entry point, the arguments and the
kinds of bad value each can get (wrong type, wrong shape, empty, NaN, inf, negative, zero,
huge, a CUDA device where CUDA is absent, a wrong dtype). The numerical fixes (a squared
distance never negative, masses in ``[0, 1]``) are tested at the end.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable

import pytest
import torch

import ergodic_dso as eds
from ergodic_dso.distributions import gaussian_process_noise, straight_line_intent
from ergodic_dso.measures.divergences import ergodic_metric
from ergodic_dso.measures.overlaps import (
    ball_volume,
    log_overlap,
    overlap,
    overlap_to_probability,
    probability_to_overlap,
)
from ergodic_dso.measures.walls import Walls, wall_mass
from ergodic_dso.solvers.batched import solve_batch
from ergodic_dso.solvers.result import SolveResult

F64 = torch.float64
T, d = 3, 2
NO_CUDA = not torch.cuda.is_available()


# -- valid arguments, from which each case changes one --------------------------------------
def _gauss(T: int = T) -> eds.GaussianPreference:
    mean = torch.linspace(0, 1, T, dtype=F64)[:, None].expand(T, d).clone()
    return eds.GaussianPreference(mean, 0.1 * torch.eye(d, dtype=F64).expand(T, d, d).clone())


def _parts(shift: float = 0.0, N: int = 8) -> eds.ParticlePreference:
    g = torch.Generator().manual_seed(0)
    return eds.ParticlePreference(torch.randn(T, N, d, generator=g, dtype=F64) + shift,
                                  bandwidth=0.3)


def _mix() -> eds.GaussianMixturePreference:
    return eds.GaussianMixturePreference.from_gaussians([_gauss(), _gauss()])


def _boxes() -> torch.Tensor:
    return torch.tensor([[[0.5, 0.5], [1.0, 1.0]]], dtype=F64)


def _problem(**kw) -> eds.CouplingProblem:
    a, b = _gauss(), _gauss()
    return eds.CouplingProblem([a, b], collision_probability=0.05, **kw)


# -- kinds of bad value, by what the argument is ---------------------------------------------
V, TY = ValueError, TypeError
NAN, INF = math.nan, math.inf

POSITIVE = [  # a positive finite real
    ("type", "abc", TY), ("type", None, TY), ("type", True, TY), ("type", [1.0], TY),
    ("type", 1j, TY), ("shape", torch.ones(2), TY),
    ("nan", NAN, V), ("inf", INF, V), ("-inf", -INF, V), ("negative", -1.0, V), ("zero", 0.0, V),
]
NONNEG = [c for c in POSITIVE if c[0] != "zero"]
INT1 = [  # an integer >= 1
    ("type", "3", TY), ("type", 2.5, TY), ("type", True, TY), ("type", None, TY),
    ("nan", NAN, TY), ("inf", INF, TY), ("negative", -1, V), ("zero", 0, V),
]
INT0 = [c for c in INT1 if c[0] != "zero"]
DEVICE = [("type", 3, TY), ("type", 1.5, TY), ("unknown", "nodevice", V)] + (
    [("cuda", "cuda", V), ("cuda", "cuda:0", V), ("cuda", torch.device("cuda"), V)]
    if NO_CUDA else []
)
DTYPE = [("type", "float32", TY), ("type", 3, TY), ("dtype", torch.int64, V),
         ("dtype", torch.bool, V), ("dtype", torch.complex64, V)]
PREF = [("type", torch.zeros(T, d), TY), ("type", None, TY), ("type", "p", TY),
        ("type", [1.0, 2.0], TY), ("type", 3.0, TY)]


def _tensor_cases(shape: tuple[int, ...], empty_axis: int = 0) -> list:
    """Bad tensors for an argument of ``shape``: wrong type, shape, empty, NaN, inf, complex."""
    good = torch.ones(shape, dtype=F64)
    empty = list(shape)
    empty[empty_axis] = 0
    nan, inf = good.clone(), good.clone()
    nan.view(-1)[0], inf.view(-1)[-1] = NAN, INF
    return [
        ("type", "abc", TY), ("type", None, TY), ("type", object(), TY),
        ("type", torch.ones(shape, dtype=torch.complex128), TY),
        ("shape", torch.ones(*shape, 2, dtype=F64), V), ("shape", torch.ones(5, dtype=F64), V),
        ("empty", torch.zeros(empty, dtype=F64), V), ("nan", nan, V), ("inf", inf, V),
    ]


def _points(value: float, where: int = 0) -> torch.Tensor:
    x = torch.zeros(T, 4, d, dtype=F64)
    x.view(-1)[where] = value
    return x


BAD_POINTS = [("nan", _points(NAN), V), ("inf", _points(INF, 5), V),
              ("-inf", _points(-INF, -1), V), ("huge", _points(1e200), V),
              ("huge", _points(-1e300, 5), V)]


def _log_weights(*values: float, N: int = 8) -> torch.Tensor:
    lw = torch.zeros(T, N, dtype=F64)
    lw[0, : len(values)] = torch.tensor(values, dtype=F64)
    return lw


LOG_WEIGHTS = [  # bad log-weights (T, 8) of a particle set
    ("nan", _log_weights(NAN), V), ("inf", _log_weights(INF), V),
    ("-inf", torch.full((T, 8), -INF, dtype=F64), V),
    ("-inf", _log_weights(*[-INF] * 8), V),  # one step without any weight
    ("shape", torch.zeros(T, 9, dtype=F64), V), ("shape", torch.zeros(8, dtype=F64), V),
    ("shape", torch.zeros(T + 1, 8, dtype=F64), V), ("empty", torch.zeros(T, 0, dtype=F64), V),
    ("type", "w", TY), ("type", None, TY), ("type", torch.zeros(T, 8, dtype=torch.complex128), TY),
]


def _particle_problem(N: int = 8) -> eds.CouplingProblem:
    return eds.CouplingProblem([_parts(0.0, N), _parts(3.0, N)], collision_probability=0.05)


WARM_REPRESENTATION = [  # warm starts in another representation than the agents'
    ("type", [_parts(), _parts()], TY), ("type", [_gauss(), _parts()], TY),
    ("type", [_mix(), _gauss()], TY), ("type", [_gauss(), _mix()], TY),
]
WARM_PARTICLES = [  # ... and for particle agents
    ("type", [_gauss(), _gauss()], TY), ("type", [_parts(), _mix()], TY),
    ("shape", [_parts(N=9), _parts()], V), ("shape", [_parts(), _parts(N=4)], V),
]


# -- the table: entry point -> (argument, its bad values, call with the bad value) -----------
def _sl(**kw):
    args = dict(start=torch.zeros(d, dtype=F64), goal=torch.ones(d, dtype=F64), speed=1.0,
                dt=0.2, T=T)
    args.update(kw)
    return eds.GaussianPreference.straight_line(**args)


def _sli(**kw):
    args = dict(start=torch.zeros(d, dtype=F64), goal=torch.ones(d, dtype=F64), speed=1.0,
                dt=0.2, T=T)
    args.update(kw)
    return straight_line_intent(**args)


def _gpn(**kw):
    args = dict(T=T, n=4, d=d, dt=0.2, lengthscale=1.0)
    args.update(kw)
    return gaussian_process_noise(**args)


COV = 0.1 * torch.eye(d, dtype=F64).expand(T, d, d)
COVS = 0.1 * torch.eye(d, dtype=F64).expand(T, 2, d, d)
GOOD_X = torch.zeros(T, 4, d, dtype=F64)

TABLE: dict[str, list[tuple[str, list, Callable]]] = {
    "GaussianPreference": [
        ("mean", _tensor_cases((T, d)) + [("huge", torch.full((T, d), 1e200, dtype=F64), V),
                                          ("huge", torch.full((T, d), -1e100, dtype=F64), V)],
         lambda v: eds.GaussianPreference(v, COV)),
        ("cov", _tensor_cases((T, d, d), 1)
         + [("negative", -COV, V), ("zero", 0 * COV, V), ("huge", 1e300 * COV, V),
            ("huge", 1e160 * COV, V), ("tiny", 1e-300 * COV, V)],
         lambda v: eds.GaussianPreference(torch.zeros(T, d, dtype=F64), v)),
        ("cov", [("huge", (1e20 * COV).float(), V), ("tiny", (1e-30 * COV).float(), V)],
         lambda v: eds.GaussianPreference(torch.zeros(T, d), v)),
    ],
    "GaussianPreference.straight_line": [
        ("speed", POSITIVE, lambda v: _sl(speed=v)),
        ("dt", POSITIVE, lambda v: _sl(dt=v)),
        ("T", INT1, lambda v: _sl(T=v)),
        ("std", POSITIVE, lambda v: _sl(std=v)),
        ("diffusion", NONNEG, lambda v: _sl(diffusion=v)),
        ("device", DEVICE, lambda v: _sl(device=v)),
        ("dtype", DTYPE, lambda v: _sl(dtype=v)),
        ("start", _tensor_cases((d,))[:4] + [("empty", torch.zeros(0), V),
                                            ("nan", torch.tensor([NAN, 0.0]), V)],
         lambda v: _sl(start=v)),
        ("goal", [("nan", torch.tensor([NAN, 0.0]), V), ("shape", torch.ones(3), V)],
         lambda v: _sl(goal=v)),
    ],
    "GaussianPreference.to": [
        ("device", DEVICE, lambda v: _gauss().to(device=v)),
        ("dtype", DTYPE, lambda v: _gauss().to(dtype=v)),
    ],
    "ParticlePreference": [
        ("particles", _tensor_cases((T, 4, d), 1), lambda v: eds.ParticlePreference(v)),
        ("particles", [("empty", torch.zeros(0, 4, d), V), ("empty", torch.zeros(T, 4, 0), V)],
         lambda v: eds.ParticlePreference(v)),
        ("bandwidth", [c for c in POSITIVE if c[0] not in ("type", "shape")]
         + [("type", "nope", V), ("shape", torch.ones(T + 1, dtype=F64), V)],
         lambda v: eds.ParticlePreference(GOOD_X, bandwidth=v)),
        ("particles", [("huge", 1e200, V), ("huge", 1e100, V)],
         lambda v: eds.ParticlePreference(torch.randn(T, 4, d, dtype=F64) * v)),
        ("particles", [("huge", 1e10, V)],
         lambda v: eds.ParticlePreference(torch.randn(T, 4, d) * v, bandwidth=1.0)),
        ("bandwidth", [("huge", 1e300, V), ("huge", 1e100, V), ("tiny", 1e-300, V),
                       ("tiny", 1e-160, V)],
         lambda v: eds.ParticlePreference(GOOD_X, bandwidth=v)),
        ("log_weights", [("nan", torch.full((T, 4), NAN), V), ("inf", torch.full((T, 4), INF), V),
                         ("-inf", torch.full((T, 4), -INF), V),
                         ("shape", torch.zeros(T, 5), V), ("type", "w", TY)],
         lambda v: eds.ParticlePreference(GOOD_X, v, normalize=True)),
    ],
    "ParticlePreference.from_preference": [
        ("n", INT1, lambda v: eds.ParticlePreference.from_preference(_gauss(), v)),
        ("prior", PREF, lambda v: eds.ParticlePreference.from_preference(v, 4)),
    ],
    "ParticlePreference.to": [
        ("device", DEVICE, lambda v: _parts().to(device=v)),
        ("dtype", DTYPE, lambda v: _parts().to(dtype=v)),
    ],
    "GaussianMixturePreference": [
        ("means", _tensor_cases((T, 2, d), 1),
         lambda v: eds.GaussianMixturePreference(v, COVS)),
        ("means", [("huge", torch.full((T, 2, d), 1e200, dtype=F64), V)],
         lambda v: eds.GaussianMixturePreference(v, COVS)),
        ("covs", [("negative", -COVS, V), ("nan", COVS * NAN, V), ("type", "c", TY),
                  ("huge", COVS * 1e300, V), ("tiny", COVS * 1e-300, V),
                  ("shape", COV, V)],
         lambda v: eds.GaussianMixturePreference(torch.zeros(T, 2, d, dtype=F64), v)),
        ("log_weights", [("-inf", torch.full((2,), -INF), V), ("nan", torch.full((2,), NAN), V),
                         ("inf", torch.tensor([INF, 0.0]), V), ("shape", torch.zeros(3), V),
                         ("type", "w", TY)],
         lambda v: eds.GaussianMixturePreference(torch.zeros(T, 2, d, dtype=F64), COVS, v)),
    ],
    "GaussianMixturePreference.from_gaussians": [
        ("gaussians", [("type", _gauss(), TY), ("type", "g", TY), ("empty", [], V),
                       ("type", [_gauss(), torch.zeros(T, d)], TY),
                       ("shape", [_gauss(), _gauss(T + 1)], V)],
         lambda v: eds.GaussianMixturePreference.from_gaussians(v)),
        ("weights", [("negative", [1.0, -1.0], V), ("zero", [0.0, 0.0], V),
                     ("nan", [NAN, 1.0], V), ("inf", [INF, 1.0], V), ("shape", [1.0], V),
                     ("type", "w", TY), ("-inf", [-INF, 1.0], V),
                     ("shape", [[1.0, 1.0]], V), ("type", [1j, 1.0], TY)],
         lambda v: eds.GaussianMixturePreference.from_gaussians([_gauss(), _gauss()], v)),
    ],
    "GaussianMixturePreference.to": [
        ("device", DEVICE, lambda v: _mix().to(device=v)),
        ("dtype", DTYPE, lambda v: _mix().to(dtype=v)),
    ],
    "Preference.sample": [
        ("n", INT1, lambda v: _gauss().sample(v)),
        ("generator", [("type", 3, TY), ("type", "g", TY)], lambda v: _gauss().sample(4, v)),
    ],
    "Preference.log_prob": [
        ("x", [("type", "x", TY), ("shape", torch.zeros(T + 1, 4, d), V),
               ("shape", torch.zeros(T, 4, d + 1), V), ("type", None, TY)],
         lambda v: _gauss().log_prob(v)),
        *[("x", BAD_POINTS, lambda v, make=make: make().log_prob(v))
          for make in (_gauss, _parts, _mix)],
    ],
    "ParticlePreference.with_weights": [
        ("log_weights", LOG_WEIGHTS, lambda v: _parts().with_weights(v)),
        ("log_weights", [("unnormalised", torch.zeros(T, 8, dtype=F64), V),
                         ("unnormalised", torch.full((T, 8), -10.0, dtype=F64), V)],
         lambda v: _parts().with_weights(v, normalize=False)),
    ],
    "flexibility": [("p", PREF, lambda v: eds.flexibility(v))],
    "straight_line_intent": [
        ("speed", POSITIVE, lambda v: _sli(speed=v)),
        ("T", INT1, lambda v: _sli(T=v)),
        ("device", DEVICE, lambda v: _sli(device=v)),
    ],
    "gaussian_process_noise": [
        ("T", INT1, lambda v: _gpn(T=v)),
        ("n", INT1, lambda v: _gpn(n=v)),
        ("lengthscale", [c for c in POSITIVE if c[1] is not None and c[0] != "shape"],
         lambda v: _gpn(lengthscale=v)),
        ("kernel", [("unknown", "nope", V)], lambda v: _gpn(kernel=v)),
        ("dtype", DTYPE, lambda v: _gpn(dtype=v)),
    ],
    "overlap": [
        ("p", PREF, lambda v: overlap(v, _gauss())),
        ("q", PREF, lambda v: overlap(_gauss(), v)),
        ("collision_width", [c for c in POSITIVE if c[1] is not None]
         + [("huge", 1e300, V)],
         lambda v: overlap(_gauss(), _parts(), collision_width=v)),
        ("p and q", [("shape", _gauss(T + 1), V),
                     ("dtype", _gauss().to(dtype=torch.float32), V)],
         lambda v: overlap(_gauss(), v)),
    ],
    "log_overlap": [
        ("p", PREF, lambda v: log_overlap(v, _parts())),
        ("collision_width", [("inf", INF, V), ("nan", NAN, V), ("negative", -1.0, V)],
         lambda v: log_overlap(_parts(), _parts(), collision_width=v)),
    ],
    "ergodic_metric": [
        ("p", PREF, lambda v: ergodic_metric(v, _gauss())),
        ("q", PREF, lambda v: ergodic_metric(_gauss(), v)),
        ("p and q", [("shape", _gauss(T + 1), V)], lambda v: ergodic_metric(_gauss(), v)),
    ],
    "kl": [
        ("p", PREF, lambda v: eds.kl(v, _gauss())),
        ("q", PREF, lambda v: eds.kl(_gauss(), v)),
        ("method", [("unknown", "nope", V), ("type", 3, TY)],
         lambda v: eds.kl(_gauss(), _gauss(), method=v)),
        ("n_samples", INT1, lambda v: eds.kl(_mix(), _gauss(), n_samples=v)),
    ],
    "wasserstein2": [
        ("p", PREF, lambda v: eds.wasserstein2(v, _gauss())),
        ("n_samples", INT1, lambda v: eds.wasserstein2(_gauss(), _gauss(), n_samples=v)),
    ],
    "Walls": [
        ("boxes", [("type", "b", TY), ("type", None, TY), ("shape", torch.zeros(1, 3, d), V),
                   ("empty", torch.zeros(0, 2, d), V), ("empty", torch.zeros(1, 2, 0), V),
                   ("nan", _boxes() * NAN, V), ("inf", _boxes() * INF, V),
                   ("negative", _boxes().flip(1), V)],
         lambda v: Walls(v)),
    ],
    "Walls.to": [
        ("device", DEVICE, lambda v: Walls(_boxes()).to(device=v)),
        ("dtype", DTYPE, lambda v: Walls(_boxes()).to(dtype=v)),
    ],
    "wall_mass": [
        ("p", PREF, lambda v: wall_mass(v, _boxes())),
        ("walls", [("type", "w", TY), ("type", None, TY),
                   ("shape", torch.zeros(1, 2, d + 1), V)],
         lambda v: wall_mass(_gauss(), v)),
        ("nodes", INT1, lambda v: wall_mass(_gauss(), _boxes(), nodes=v)),
    ],
    "ball_volume": [
        ("radius", POSITIVE + [("huge", 1e300, V), ("tiny", 1e-200, V)],
         lambda v: ball_volume(v, 2)),
        ("d", INT1, lambda v: ball_volume(0.5, v)),
    ],
    "overlap_to_probability": [
        ("overlap_value", [("type", "o", TY), ("type", None, TY)],
         lambda v: overlap_to_probability(v, 0.5)),
        ("radius", [("nan", NAN, V), ("negative", -1.0, V)],
         lambda v: overlap_to_probability(1.0, v)),
    ],
    "probability_to_overlap": [
        ("probability", [("type", "p", TY), ("type", None, TY), ("nan", NAN, V),
                         ("negative", -0.1, V), ("zero", 0.0, V), ("huge", 1.5, V),
                         ("inf", INF, V)],
         lambda v: probability_to_overlap(v, 0.5)),
    ],
    "solve": [
        ("problem", [("type", [_gauss(), _gauss()], TY), ("type", None, TY)],
         lambda v: eds.solve(v)),
        ("method", [("unknown", "nope", V), ("type", 3, TY)],
         lambda v: eds.solve(_problem(), method=v)),
        ("tol", NONNEG, lambda v: eds.solve(_problem(), tol=v)),
        ("ftol", NONNEG, lambda v: eds.solve(_problem(), ftol=v)),
        ("gtol", [c for c in NONNEG if c[1] is not None], lambda v: eds.solve(_problem(), gtol=v)),
        ("max_outer", INT0, lambda v: eds.solve(_problem(), max_outer=v)),
        ("max_inner", INT0, lambda v: eds.solve(_problem(), max_inner=v)),
        ("penalty", POSITIVE, lambda v: eds.solve(_problem(), penalty=v)),
        ("penalty_growth", POSITIVE + [("small", 0.5, V), ("one", 1.0, V)],
         lambda v: eds.solve(_problem(), penalty_growth=v)),
        ("max_penalty", [c for c in POSITIVE if c[0] != "inf"],
         lambda v: eds.solve(_problem(), max_penalty=v)),
        ("history_size", INT1, lambda v: eds.solve(_problem(), history_size=v)),
        ("time_limit", [c for c in NONNEG if c[1] is not None and c[0] != "inf"],
         lambda v: eds.solve(_problem(), time_limit=v)),
        ("max_evaluations", INT1[:3] + INT1[4:],
         lambda v: eds.solve(_problem(), method="al", max_evaluations=v)),
        ("threads", INT1[:3] + INT1[4:], lambda v: eds.solve(_problem(), threads=v)),
        ("multipliers", [("type", [0.0] * 6, TY), ("shape", torch.zeros(5, dtype=F64), V),
                         ("shape", torch.zeros(7, dtype=F64), V),
                         ("nan", torch.full((T * 1,), NAN, dtype=F64), V),
                         ("empty", torch.zeros(0, dtype=F64), V)],
         lambda v: eds.solve(_problem(), multipliers=v)),
        ("warm_start", [("shape", [_gauss(T + 1), _gauss(T + 1)], V),
                        ("shape", [_gauss()], V), ("type", _gauss(), TY),
                        ("type", [torch.zeros(T, d), _gauss()], TY), ("type", "w", TY),
                        ("empty", [], V)],
         lambda v: eds.solve(_problem(), warm_start=v)),
        *[("warm_start", WARM_REPRESENTATION, lambda v, m=m: eds.solve(_problem(), method=m,
                                                                          warm_start=v))
          for m in ("auto", "al")],
        *[("warm_start", WARM_PARTICLES, lambda v, m=m: eds.solve(_particle_problem(), method=m,
                                                                     warm_start=v))
          for m in ("auto", "al", "dual", "ibr")],
        ("n_iters", INT0, lambda v: eds.solve(_problem(), method="ibr", n_iters=v)),
        ("beta", NONNEG, lambda v: eds.solve(_problem(), method="ibr", beta=v)),
    ],
    "SolveResult": [
        ("status", [("unknown", "nope", V), ("empty", "", V), ("unknown", "Converged", V)],
         lambda v: SolveResult([], 0.0, 0.0, False, v, {}, torch.zeros(0), 1.0)),
    ],
    "solve_batch": [
        ("device", DEVICE, lambda v: solve_batch([_problem()], device=v)),
        ("dtype", DTYPE, lambda v: solve_batch([_problem()], dtype=v)),
    ],
}


def _cases():
    for entry, rows in TABLE.items():
        for arg, bad, call in rows:
            for k, (kind, value, exc) in enumerate(bad):
                yield pytest.param(call, value, exc, arg, id=f"{entry}-{arg}-{kind}-{k}")


CASES = list(_cases())


@pytest.mark.parametrize("call, value, exc, arg", CASES)
def test_bad_input(call, value, exc, arg):
    with pytest.raises(exc) as info:
        call(value)
    # the message names the argument (for a pair: both)
    names = arg.split(" and ")
    message = str(info.value)
    for name in names:
        assert re.search(rf"\b{re.escape(name)}\b", message), message
    # a bad value is not reported as a wrong type
    if exc is ValueError:
        assert not isinstance(info.value, TypeError), message
    # the message says what it got
    assert re.search(r"\b(got|found)\b", message), message
    # never an internal exception type dressed as a public one
    assert type(info.value).__module__ in ("builtins", "ergodic_dso._validation"), info.value


def test_case_count():
    assert len(CASES) >= 300


# -- the numerical fixes -------------------------------------------------------------------
def _near(h: float, delta: float, dtype: torch.dtype):
    """Two sets of 49 particles ``0.1`` apart near ``(0.5, 0.5)``, one moved by ``delta``."""
    g = torch.Generator().manual_seed(0)
    grid = torch.stack(torch.meshgrid(torch.arange(7.0), torch.arange(7.0), indexing="ij"), -1)
    grid = 0.2 + 0.1 * grid.reshape(1, 49, 2).to(F64)
    x = (grid + 0.01 * torch.rand(T, 49, d, generator=g, dtype=F64)).to(dtype)
    return (eds.ParticlePreference(x, bandwidth=h),
            eds.ParticlePreference(x + delta, bandwidth=h))


def _exact_shifted(p: eds.ParticlePreference, q: eds.ParticlePreference):
    """``||p - q||^2`` per step for equally weighted, well separated 2-D kernels of width
    ``h``, particle ``n`` of ``q`` that of ``p`` moved by ``s_n``: ``sum_n w^2 2 (4 pi
    h^2)^-1 (1 - exp(-|s_n|^2 / (4 h^2)))`` (the cross terms between different particles are
    below 1e-300), from the stored coordinates and bandwidth in float64."""
    h = p.bandwidth.double()[:, None]
    s2 = (q.particles.double() - p.particles.double()).square().sum(-1)  # (T, N)
    w2 = (1.0 / p.N) ** 2
    return (w2 * 2 / (4 * math.pi * h * h) * -torch.expm1(-s2 / (4 * h * h))).sum(-1)


@pytest.mark.parametrize("h, delta, dtype, rtol", [
    (1e-6, 1e-9, F64, 1e-6), (1e-3, 1e-6, torch.float32, 1e-3), (1e-4, 1e-5, F64, 1e-6),
])
def test_ergodic_metric_nonnegative_and_exact_for_narrow_kernels(h, delta, dtype, rtol):
    p, q = _near(h, delta, dtype)
    got = ergodic_metric(p, q)
    assert bool((got >= 0).all())
    want = _exact_shifted(p, q)
    torch.testing.assert_close(got.double(), want, rtol=rtol, atol=0)


@pytest.mark.parametrize("make", [
    lambda: (_parts(), _parts()),
    lambda: (_parts(), _parts().with_weights(torch.randn(T, 8, dtype=F64))),
    lambda: (_gauss(), _gauss()),
    lambda: (_mix(), _gauss()),
    lambda: (_parts(shift=1e3), _parts(shift=1e3 + 1e-12)),
    lambda: (_parts(shift=1e3).to(dtype=torch.float32), _parts(shift=1e3).to(dtype=torch.float32)),
])
def test_ergodic_metric_nonnegative(make):
    p, q = make()
    assert bool((ergodic_metric(p, q) >= 0).all())
    assert bool((ergodic_metric(p, p) == 0).all())


def test_ergodic_metric_keeps_well_resolved_values():
    p, q = _parts(), _parts(shift=0.5)
    naive = overlap(p, p) - 2 * overlap(p, q) + overlap(q, q)
    assert torch.equal(ergodic_metric(p, q), naive)


def test_ergodic_metric_gradient_is_finite():
    x = torch.rand(T, 6, d, dtype=F64, requires_grad=True)
    p = eds.ParticlePreference(x, bandwidth=1e-6)
    q = eds.ParticlePreference(x.detach() + 1e-9, bandwidth=1e-6)
    ergodic_metric(p, q).sum().backward()
    assert bool(torch.isfinite(x.grad).all())


@pytest.mark.parametrize("make", [_gauss, _parts, _mix])
@pytest.mark.parametrize("boxes", [
    [[[-1e3, -1e3], [1e3, 1e3]]], [[[0.0, 0.0], [1e-9, 1e-9]]],
    [[[-10.0, -10.0], [0.3, 10.0]], [[0.3, -10.0], [10.0, 10.0]]],
])
def test_wall_mass_in_unit_interval(make, boxes):
    m = wall_mass(make(), torch.tensor(boxes, dtype=F64))
    assert bool(((m >= 0) & (m <= 1 + 1e-12)).all()), m


def test_overlap_finite_and_nonnegative_for_a_huge_kernel():
    got = overlap(_gauss(), _parts(), collision_width=1e150)
    assert bool(torch.isfinite(got).all()) and bool((got >= 0).all())


# -- values at the edge that are accepted, with the right answer -----------------------------
@pytest.mark.parametrize("make", [_gauss, _parts, _mix])
def test_log_prob_of_far_points_is_exact_not_nan(make):
    """Points ``1e30`` and ``1e60`` away (within the coordinates taken) have the log density
    of a Gaussian kernel there, ``-|x|^2 / (2 s^2)`` to leading order, never NaN; the other
    points of the step are unchanged."""
    p = make()
    far = _points(1e30, 0) + _points(-1e60, 3)  # point 0 at x = 1e30, point 1 at y = -1e60
    got = p.log_prob(far)
    near = p.log_prob(torch.zeros(T, 4, d, dtype=F64))
    assert not bool(torch.isnan(got).any())
    torch.testing.assert_close(got[0, 2:], near[0, 2:])
    torch.testing.assert_close(got[1:], near[1:])
    var = float(p.covariance()[0, 0, 0])  # >= every kernel's variance: a lower bound
    assert float(got[0, 0]) <= -1e60 / (2 * var) * 0.99 and float(got[0, 0]) > -INF
    assert float(got[0, 1]) <= -1e120 / (2 * var) * 0.99


def test_zero_weights_are_accepted_where_some_weight_is_left():
    mix = eds.GaussianMixturePreference.from_gaussians([_gauss(), _gauss(T)], [0.0, 2.0])
    assert torch.equal(mix.components().log_weights[:, 0], torch.full((T,), -INF, dtype=F64))
    p = _parts().with_weights(_log_weights(-INF, -INF))
    w = p.weights
    assert torch.equal(w[0, :2], torch.zeros(2, dtype=F64))
    torch.testing.assert_close(w.sum(-1), torch.ones(T, dtype=F64))
    # normalize=False keeps log-weights that already sum to one
    q = _parts().with_weights(p.log_weights, normalize=False)
    assert torch.equal(q.log_weights, p.log_weights)


def test_warm_start_in_the_agents_representation_still_works():
    prob = _problem()
    first = eds.solve(prob)
    again = eds.solve(prob, warm_start=first)
    assert again.status == first.status and again.objective <= first.objective + 1e-9
    parts = _particle_problem()
    res = eds.solve(parts)
    assert eds.solve(parts, warm_start=res).status == "converged"
    assert eds.solve(parts, method="al", warm_start=res.preferences).status == "converged"
    # a fixed agent's entry is not used, whatever it is
    fixed = eds.CouplingProblem([_gauss(), _parts(3.0)], collision_probability=0.05,
                                free=[True, False])
    assert eds.solve(fixed, warm_start=[_gauss(), _mix()]).status == "converged"
