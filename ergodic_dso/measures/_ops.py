"""Array namespaces of the written-out kernels: the same code on torch tensors or NumPy arrays.

The box-mass and pair kernels (:func:`~ergodic_dso.measures._gauss2.bvn2_forward`, the
problem's 2-D pair kernels, ...) are written once against the small namespace
:class:`TorchOps`; :class:`NumpyOps` runs them on NumPy arrays, whose per-call overhead on
the CPU is about a third of torch's, for the planning problems' tiny tensors.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.special import ndtr as _sp_ndtr
from scipy.special import ndtri as _sp_ndtri

__all__ = ["NumpyOps", "TorchOps"]


class TorchOps:
    """The array operations of the written-out kernels, for torch tensors (any device)."""

    exp = staticmethod(torch.exp)
    log = staticmethod(torch.log)
    sqrt = staticmethod(torch.sqrt)
    ndtr = staticmethod(torch.special.ndtr)
    ndtri = staticmethod(torch.special.ndtri)
    sin = staticmethod(torch.sin)
    asin = staticmethod(torch.asin)

    @staticmethod
    def stack(arrays, axis: int = 0):
        return torch.stack(arrays, axis)

    @staticmethod
    def zeros(shape, like):
        return torch.zeros(shape, dtype=like.dtype, device=like.device)

    @staticmethod
    def clip(x, lo: float, hi: float):
        return x.clamp(lo, hi)

    @staticmethod
    def where(cond, a, b):
        return torch.where(cond, a, b)

    @staticmethod
    def flip_sign(a):
        """``-1`` where ``a > 0``, ``1`` elsewhere, in ``a``'s dtype."""
        return torch.where(a > 0, -1.0, 1.0).to(a.dtype)

    @staticmethod
    def index_add(target, index, values):
        """``target`` plus ``values`` added at the rows ``index`` (repeats accumulate)."""
        return target.index_add(0, index, values)

    @staticmethod
    def flatnonzero(mask):
        return torch.nonzero(mask.reshape(-1)).squeeze(-1)

    @staticmethod
    def amin_last(x):
        return x.amin(-1)

    @staticmethod
    def eps(x) -> float:
        return torch.finfo(x.dtype).eps


class NumpyOps:
    """:class:`TorchOps` for NumPy arrays (the CPU fast path)."""

    exp = staticmethod(np.exp)
    log = staticmethod(np.log)
    sqrt = staticmethod(np.sqrt)
    ndtr = staticmethod(_sp_ndtr)
    ndtri = staticmethod(_sp_ndtri)
    sin = staticmethod(np.sin)
    asin = staticmethod(np.arcsin)

    @staticmethod
    def stack(arrays, axis: int = 0):
        """``np.stack`` for same-shaped arrays along the first or the last axis (filling a
        preallocated array: half the overhead of ``np.stack`` for a few small arrays)."""
        first = arrays[0]
        if axis == 0:
            out = np.empty((len(arrays), *first.shape), dtype=first.dtype)
            for i, a in enumerate(arrays):
                out[i] = a
            return out
        if axis != -1:
            return np.stack(arrays, axis)
        out = np.empty((*first.shape, len(arrays)), dtype=first.dtype)
        for i, a in enumerate(arrays):
            out[..., i] = a
        return out

    @staticmethod
    def zeros(shape, like):
        return np.zeros(shape, dtype=like.dtype)

    @staticmethod
    def clip(x, lo: float, hi: float):
        return np.clip(x, lo, hi)

    @staticmethod
    def where(cond, a, b):
        return np.where(cond, a, b)

    @staticmethod
    def flip_sign(a):
        return np.where(a > 0, -1.0, 1.0).astype(a.dtype)

    @staticmethod
    def index_add(target, index, values):
        out = target.copy()
        np.add.at(out, index, values)
        return out

    @staticmethod
    def flatnonzero(mask):
        return np.flatnonzero(mask)

    @staticmethod
    def amin_last(x):
        return x.min(-1)

    @staticmethod
    def eps(x) -> float:
        return float(np.finfo(x.dtype).eps)
