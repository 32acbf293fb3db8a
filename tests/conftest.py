"""Shared fixtures: seeded random preferences of every representation and numerical integrals.

Everything random here is drawn from a ``torch.Generator`` or ``numpy`` generator with a
fixed seed, so every test is deterministic.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import ergodic_dso as eds


def _random_spd(T: int, K: int, d: int, scale: float, g: torch.Generator) -> torch.Tensor:
    """``(T, K, d, d)`` well-conditioned SPD matrices with correlations, in float64."""
    A = torch.randn(T, K, d, d, generator=g, dtype=torch.float64)
    eye = torch.eye(d, dtype=torch.float64)
    M = 0.4 * A @ A.transpose(-1, -2) / d + 0.6 * eye
    return scale**2 * M


def make_preference(
    kind: str,
    d: int,
    dtype: torch.dtype = torch.float64,
    T: int = 2,
    seed: int = 0,
    N: int = 30,
    K: int = 3,
    scale: float = 0.6,
    bandwidth: float = 0.3,
    shift: float = 0.0,
) -> eds.Preference:
    """A seeded random preference of representation ``kind``.

    ``"gaussian"``: full correlated covariances; ``"particles"``: ``N`` non-uniformly
    weighted particles with bandwidth ``bandwidth``; ``"mixture"``: ``K`` components.
    ``shift`` moves every location by ``shift`` along each axis.
    """
    g = torch.Generator().manual_seed(seed)
    if kind == "gaussian":
        mean = 0.5 * torch.randn(T, d, generator=g, dtype=torch.float64) + shift
        cov = _random_spd(T, 1, d, scale, g)[:, 0]
        return eds.GaussianPreference(mean.to(dtype), cov.to(dtype))
    if kind == "particles":
        x = scale * torch.randn(T, N, d, generator=g, dtype=torch.float64) + shift
        lw = 0.5 * torch.randn(T, N, generator=g, dtype=torch.float64)
        lw = lw - torch.logsumexp(lw, -1, keepdim=True)
        return eds.ParticlePreference(x.to(dtype), lw.to(dtype), bandwidth)
    if kind == "mixture":
        m = 0.8 * torch.randn(T, K, d, generator=g, dtype=torch.float64) + shift
        c = _random_spd(T, K, d, 0.7 * scale, g)
        lw = 0.5 * torch.randn(T, K, generator=g, dtype=torch.float64)
        return eds.GaussianMixturePreference(m.to(dtype), c.to(dtype), lw.to(dtype))
    raise ValueError(f"unknown kind {kind!r}")


@pytest.fixture
def make_pref():
    """Factory fixture for :func:`make_preference`."""
    return make_preference


def grid(lo: float, hi: float, n: int, d: int, T: int, dtype=torch.float64):
    """A tensor grid on ``[lo, hi]^d``: points ``(T, n^d, d)`` and the cell volume.

    Used with the trapezoid rule, which for smooth densities that have decayed to ~0 at the
    box's edges is spectrally accurate (the error is far below 1e-10 at these spacings).
    """
    ax = torch.linspace(lo, hi, n, dtype=torch.float64)
    mesh = torch.meshgrid(*([ax] * d), indexing="ij")
    pts = torch.stack([m.reshape(-1) for m in mesh], -1)
    vol = float(ax[1] - ax[0]) ** d
    return pts.to(dtype).expand(T, *pts.shape), vol


@pytest.fixture
def grid_points():
    """Factory fixture for :func:`grid`."""
    return grid


@pytest.fixture
def np_rng():
    return np.random.default_rng(12345)


@pytest.fixture
def torch_gen():
    return torch.Generator().manual_seed(12345)


@pytest.fixture
def single_thread():
    """Run the test with one intra-op thread, restoring the setting afterwards.

    Tests that make thousands of tiny torch calls (``scipy.integrate.quad`` over a torch
    density, ``gradcheck``) use it: small batched LAPACK calls (``cholesky``) can pay
    milliseconds of thread wake-up each with several OpenMP threads on a busy machine.
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _use_path(problem: eds.CouplingProblem, path: str) -> bool:
    """Run ``problem``'s written-out 2-D evaluation on ``path``: ``"fused"`` (the compiled
    sweeps of :mod:`ergodic_dso.problem._fused2`, where they apply; skipped without numba),
    ``"numpy"`` or ``"torch"``. Returns whether the fused sweeps are to run."""
    from ergodic_dso.problem._fused2 import FusedGaussian2

    if path == "fused":
        pytest.importorskip("numba")
    ev = problem.evaluator
    ev.numpy_on_cpu = path != "torch"
    ev.fused = path == "fused"
    return path == "fused" and hasattr(ev, "stack") and FusedGaussian2.applies(ev)


@pytest.fixture
def use_path():
    """:func:`_use_path`: ``use_path(problem, path) -> bool`` (whether the fused sweeps run)."""
    return _use_path
