"""Strict JSON for the studies' outputs: one converter for every file they write."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import torch

__all__ = ["dumps", "to_jsonable"]


def to_jsonable(obj: Any) -> Any:
    """``obj`` in strict-JSON form.

    Mappings (keys as strings), lists and tuples are converted element by element; numpy
    arrays and torch tensors become (nested) lists (a one-element tensor its number), numpy
    scalars Python numbers,
    numpy booleans ``bool``; NaN and infinities become ``None``. Anything else is returned
    as it is.
    """
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu()
        return to_jsonable(obj.item() if obj.numel() == 1 else obj.tolist())
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    return obj


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`to_jsonable` ``(obj)``, refusing NaN (``allow_nan=False``)."""
    return json.dumps(to_jsonable(obj), allow_nan=False, **kwargs)
