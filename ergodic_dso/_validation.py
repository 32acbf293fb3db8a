"""Argument checks shared by the library: every failure names the argument."""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence

import torch
from torch import Tensor


def as_float_tensor(
    name: str,
    value: object,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Convert ``value`` to a floating tensor; integers and lists become the default dtype."""
    dtype = check_dtype("dtype", dtype)
    device = check_device("device", device)
    if isinstance(value, Tensor):
        t = value
        if t.is_complex():
            raise ArgumentTypeError(f"{name} must be a real tensor, got {describe(t)}")
        if not (t.is_floating_point()):
            t = t.to(dtype or torch.get_default_dtype())
    else:
        if isinstance(value, (str, bytes)) or value is None:
            raise ArgumentTypeError(
                f"{name} must be a tensor of numbers, got {type(value).__name__}"
            )
        try:
            t = torch.as_tensor(value, dtype=dtype or torch.get_default_dtype())
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ArgumentTypeError(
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
    if bool(torch.isfinite(t).all()):  # (the common case in one reduction)
        return
    bad = torch.isnan(t) | (t == float("inf"))
    if not allow_neg_inf:
        bad = bad | (t == float("-inf"))
    if bool(bad.any()):
        raise ValueError(f"{name} must be finite, found {int(bad.sum())} non-finite value(s)")


def check_log_weights(name: str, lw: Tensor, shape: Sequence[int | None], what: str) -> None:
    """Log-weights ``(..., K)`` of ``shape``: finite or ``-inf`` (a zero weight), NaN and
    ``+inf`` refused, and not all ``-inf`` along the last axis (every distribution keeps
    some mass)."""
    check_shape(name, lw, shape, what)
    check_finite(name, lw, allow_neg_inf=True)
    dead = torch.isneginf(lw).all(-1)
    if bool(dead.any()):
        where = tuple(int(i) for i in dead.nonzero()[0])
        at = f" at index {where}" if where else ""
        raise ValueError(
            f"{name} must give at least one positive weight, got all -inf{at}"
        )


def check_weights(name: str, w: Tensor, shape: Sequence[int | None], what: str) -> None:
    """Weights ``(..., K)`` of ``shape``: finite, non-negative and not all zero along the last
    axis (they are normalised by the caller)."""
    check_shape(name, w, shape, what)
    check_finite(name, w)
    if bool((w < 0).any()):
        raise ValueError(f"{name} must be non-negative, got min {float(w.min()):.3g}")
    if bool((w == 0).all(-1).any()):
        raise ValueError(f"{name} must not be all zero (they are normalised), got all zeros")


def variance_range(dtype: torch.dtype) -> tuple[float, float]:
    """``(lo, hi)``: variances in ``[lo, hi]`` keep their sums, products and the squared
    distances of coordinates up to ``sqrt(hi) / 2`` finite and normal in ``dtype``:
    ``lo = sqrt(tiny)``, ``hi = sqrt(max) / 1024`` (float64: about 1.5e-154 and 1.3e151)."""
    fi = torch.finfo(dtype)
    return fi.tiny**0.5, fi.max**0.5 / 1024


def check_coordinates(name: str, t: Tensor) -> None:
    """Coordinates must be at most ``sqrt(hi) / 2`` in magnitude (:func:`variance_range`), so
    that their squared distances are finite."""
    if t.numel() == 0:
        return
    bound = variance_range(t.dtype)[1] ** 0.5 / 2
    big = float(t.detach().abs().max())
    if big > bound:
        raise ValueError(
            f"{name} must have coordinates of magnitude at most {bound:.3g} in {t.dtype} (their "
            f"squared distances must be finite), got {big:.3g}"
        )


def check_variances(name: str, v: Tensor, what: str = "variances") -> None:
    """Variances must lie in :func:`variance_range` (``what`` names them in the message)."""
    if v.numel() == 0:
        return
    lo, hi = variance_range(v.dtype)
    vmin, vmax = float(v.detach().min()), float(v.detach().max())
    if vmin < lo or vmax > hi:
        raise ValueError(
            f"{name} must have {what} between {lo:.3g} and {hi:.3g} in {v.dtype} (their sums and "
            f"products must be finite and normal), got {vmin:.3g} to {vmax:.3g}"
        )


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
    check_variances(name, torch.diagonal(cov, dim1=-2, dim2=-1))
    chol, info = torch.linalg.cholesky_ex(cov)
    if bool((info > 0).any()):
        idx = tuple(int(i) for i in torch.nonzero(info > 0)[0])
        least = float(torch.linalg.eigvalsh(cov[idx].detach().double()).min())
        raise ValueError(
            f"{name} must be positive definite; the matrix at index {idx} is not (got least "
            f"eigenvalue {least:.3g})"
        )
    return chol


def check_same_space(name_p: str, p: object, name_q: str, q: object) -> None:
    """Two preferences must share T, d, dtype and device."""
    if p.device != q.device:  # type: ignore[attr-defined]
        raise ValueError(
            f"{name_p} and {name_q} must be on the same device, got {p.device} and {q.device}"  # type: ignore[attr-defined]
        )
    tp, tq = (p.T, p.d), (q.T, q.d)  # type: ignore[attr-defined]
    if tp != tq:
        raise ValueError(f"{name_p} and {name_q} must have the same (T, d), got {tp} and {tq}")
    if p.dtype != q.dtype:  # type: ignore[attr-defined]
        raise ValueError(
            f"{name_p} and {name_q} must have the same dtype, got {p.dtype} and {q.dtype}"  # type: ignore[attr-defined]
        )


class ArgumentTypeError(TypeError, ValueError):
    """A wrong type: a ``TypeError`` that ``except ValueError`` also catches, so that code
    catching ``ValueError`` for any bad argument keeps catching wrong types."""


def describe(value: object) -> str:
    """A short account of ``value`` for a message: its type, with the shape of a tensor."""
    if isinstance(value, Tensor):
        return f"a {value.dtype} tensor of shape {tuple(value.shape)} on {value.device}"
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) <= 40 else text[:37] + '...'}"


def check_instance(name: str, value: object, types: type | tuple[type, ...], what: str) -> None:
    """Raise ``TypeError`` unless ``value`` is one of ``types``; ``what`` names the allowed."""
    if not isinstance(value, types):
        raise ArgumentTypeError(f"{name} must be {what}, got {describe(value)}")


def check_real(
    name: str,
    value: object,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    allow_inf: bool = False,
) -> float:
    """``float(value)`` for a real number (a Python or NumPy number, or a one-element tensor)
    in ``[low, high]`` (an end open when asked); ``TypeError`` for other types, ``ValueError``
    for NaN, an infinity (unless ``allow_inf``) or a value out of range."""
    if isinstance(value, bool) or not (
        isinstance(value, numbers.Real) or (isinstance(value, Tensor) and value.numel() == 1
                                            and not value.is_complex())
    ):
        raise ArgumentTypeError(f"{name} must be a real number, got {describe(value)}")
    x = float(value)
    lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
    hi = "" if high is None else f"{'<' if high_open else '<='} {high:g}"
    kind = "a real number" if allow_inf else "a finite real number"
    allowed = " ".join(s for s in (kind, " and ".join(s for s in (lo, hi) if s)) if s)
    bad_low = low is not None and (x <= low if low_open else x < low)
    bad_high = high is not None and (x >= high if high_open else x > high)
    if math.isnan(x) or (math.isinf(x) and not allow_inf) or bad_low or bad_high:
        raise ValueError(f"{name} must be {allowed}, got {x:g}")
    return x


def check_int(name: str, value: object, low: int | None = None) -> int:
    """``int(value)`` for an integer (not a bool) of at least ``low``; ``TypeError`` for other
    types (a float too), ``ValueError`` below ``low``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ArgumentTypeError(f"{name} must be an integer, got {describe(value)}")
    n = int(value)
    if low is not None and n < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {n}")
    return n


def check_device(name: str, device: object) -> torch.device | None:
    """``torch.device(device)`` (``None`` passes); ``TypeError`` for a value that names no
    device, ``ValueError`` for an unknown device or a CUDA device when CUDA is not available
    (or its index is out of range)."""
    if device is None:
        return None
    if isinstance(device, torch.device) and device.type == "cpu":
        return device
    if not isinstance(device, (str, torch.device)):
        raise ArgumentTypeError(
            f"{name} must be a torch.device or a string, got {describe(device)}"
        )
    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"{name} must name a torch device, got {device!r}: {exc}") from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"{name} must be a device of this machine, got {device!r}: CUDA is not "
                "available here (torch.cuda.is_available() is False); use 'cpu'"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"{name} must be a device of this machine, got {device!r}: only "
                f"{torch.cuda.device_count()} CUDA device(s) here"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(
            f"{name} must be a device of this machine, got {device!r}: MPS is not available"
        )
    return dev


def check_dtype(name: str, dtype: object) -> torch.dtype | None:
    """A floating ``torch.dtype`` (``None`` passes); ``TypeError`` for a non-dtype,
    ``ValueError`` for an integer, boolean or complex dtype."""
    if dtype is None:
        return None
    if not isinstance(dtype, torch.dtype):
        raise ArgumentTypeError(f"{name} must be a torch.dtype, got {describe(dtype)}")
    if not dtype.is_floating_point:
        raise ValueError(f"{name} must be a floating dtype (float32, float64, ...), got {dtype}")
    return dtype


def check_nonempty(name: str, t: Tensor, what: str) -> None:
    """Every axis of ``t`` has at least one entry; ``what`` names the axes, e.g. ``"(T, d)"``."""
    if t.numel() == 0:
        axes = [a.strip() for a in what.strip("()").split(",")]
        empty = [a for a, n in zip(axes, t.shape, strict=False) if n == 0]
        raise ValueError(
            f"{name} must have shape {what} with {', '.join(empty) or 'every axis'} >= 1, "
            f"got {tuple(t.shape)}"
        )


#: A check of one named option, ``check(name, value)``: raises or returns nothing useful.
OptionCheck = Callable[[str, object], object]


def real_option(**bounds) -> OptionCheck:
    """The check of a real option with :func:`check_real`'s ``bounds``."""
    return lambda name, value: check_real(name, value, **bounds)


def int_option(low: int) -> OptionCheck:
    """The check of an integer option of at least ``low``."""
    return lambda name, value: check_int(name, value, low)


def optional(check: OptionCheck) -> OptionCheck:
    """``check``, with ``None`` allowed."""
    return lambda name, value: None if value is None else check(name, value)


def check_options(checks: dict[str, OptionCheck], options: dict[str, object]) -> None:
    """Run ``checks[name](name, value)`` for every option given that has a check."""
    for name, value in options.items():
        check = checks.get(name)
        if check is not None:
            check(name, value)
