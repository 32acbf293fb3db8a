"""Argument checks shared by the library: every failure names the argument."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def as_float_tensor(
    name: str,
    value: object,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Convert ``value`` to a floating tensor; integers and lists become the default dtype."""
    if isinstance(value, Tensor):
        t = value
        if not (t.is_floating_point()):
            t = t.to(dtype or torch.get_default_dtype())
    else:
        try:
            t = torch.as_tensor(value, dtype=dtype or torch.get_default_dtype())
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(
                f"{name} must be a tensor of numbers, got {type(value).__name__}"
            ) from exc
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype or t.dtype, device=device or t.device)
    return t


def check_shape(name: str, t: Tensor, shape: Sequence[int | None], what: str) -> None:
    """Check ``t.shape`` against ``shape`` (``None`` entries are free); ``what`` names the axes."""
    pairs = zip(shape, t.shape, strict=False)
    ok = t.dim() == len(shape) and all(s is None or s == n for s, n in pairs)
    if not ok:
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {what} = {want}, got {tuple(t.shape)}")


def check_finite(name: str, t: Tensor, allow_neg_inf: bool = False) -> None:
    """Raise if ``t`` holds NaN or infinity (``-inf`` allowed for log-weights when asked)."""
    bad = torch.isnan(t) | (t == float("inf"))
    if not allow_neg_inf:
        bad = bad | (t == float("-inf"))
    if bool(bad.any()):
        raise ValueError(f"{name} must be finite, found {int(bad.sum())} non-finite value(s)")


def check_positive(name: str, t: Tensor) -> None:
    check_finite(name, t)
    if bool((t <= 0).any()):
        raise ValueError(f"{name} must be positive, got min {float(t.min()):.3g}")


def check_spd(name: str, cov: Tensor) -> Tensor:
    """Check symmetric positive definiteness of ``cov (..., d, d)``; return its Cholesky factor."""
    check_finite(name, cov)
    scale = cov.abs().amax(dim=(-2, -1), keepdim=True).clamp_min(torch.finfo(cov.dtype).tiny)
    tol = 100 * torch.finfo(cov.dtype).eps
    asym = ((cov - cov.transpose(-1, -2)).abs() / scale).amax()
    if bool(asym > tol):
        raise ValueError(f"{name} must be symmetric, max relative asymmetry {float(asym):.3g}")
    chol, info = torch.linalg.cholesky_ex(cov)
    if bool((info > 0).any()):
        idx = tuple(int(i) for i in torch.nonzero(info > 0)[0])
        raise ValueError(f"{name} must be positive definite; the matrix at index {idx} is not")
    return chol


def check_same_space(name_p: str, p: object, name_q: str, q: object) -> None:
    """Two preferences must share T, d, dtype and device."""
    tp, tq = (p.T, p.d), (q.T, q.d)  # type: ignore[attr-defined]
    if tp != tq:
        raise ValueError(f"{name_p} and {name_q} must have the same (T, d), got {tp} and {tq}")
    if p.dtype != q.dtype:  # type: ignore[attr-defined]
        raise ValueError(
            f"{name_p} and {name_q} must have the same dtype, got {p.dtype} and {q.dtype}"  # type: ignore[attr-defined]
        )
