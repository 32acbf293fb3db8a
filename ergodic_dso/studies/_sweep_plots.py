"""Sweep plots: :func:`plot_sweep`, a metric against a swept parameter per group (the
figures of :mod:`ergodic_dso.studies.sweep`)."""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ergodic_dso.studies._sweep_records import (
    SweepResult,
    _as_records,
    _flatten,
    _group_key,
    _is_number,
    _sort_key,
    aggregate,
)

# --------------------------------------------------------------------------- plots


def plot_sweep(
    records: Iterable[dict] | SweepResult | str | Path,
    x: str,
    y: str,
    hue: str | None = "strategy",
    path: str | Path | None = None,
    *,
    band: str = "std",
    title: str | None = None,
):
    """Metric ``y`` against param ``x``, one line per value of param ``hue``.

    Each point is the mean over the ok runs with that ``x`` and ``hue`` (the seeds, and any
    other param that varies, which a warning names); the shaded band is mean ± 1 sample std
    (``band="std"``) or the min-max range (``band="minmax"``). A ``hue`` that no run has
    gives one line. Non-numeric ``x`` values are placed as categories. Saved as PNG to
    ``path`` when given; returns the :class:`matplotlib.figure.Figure` (no pyplot state).
    """
    from matplotlib.figure import Figure

    if band not in ("std", "minmax"):
        raise ValueError(f"band must be 'std' or 'minmax', got {band!r}")
    recs = _as_records(records)
    ok = [r for r in recs if r.get("status") == "ok"]
    if not ok:
        raise ValueError("plot_sweep: no ok records to plot")
    flat = [_flatten(r.get("params") or {}) for r in ok]
    if not any(x in p for p in flat):
        known = sorted({k for p in flat for k in p})
        raise ValueError(f"plot_sweep: x={x!r} is not a param; params are {known}")
    hue_used = hue if hue and any(hue in p for p in flat) else None
    if hue_used == x:
        hue_used = None
    by = [hue_used, x] if hue_used else [x]
    rows = aggregate(ok, by, [y])
    varying = sorted(
        k
        for k in {k for p in flat for k in p}
        if k not in (x, hue_used, "seed") and len({_group_key(p.get(k)) for p in flat}) > 1
    )
    if varying:
        warnings.warn(
            f"plot_sweep: params {varying} also vary; each point averages over them",
            stacklevel=2,
        )

    xs_all = [r[x] for r in rows]
    numeric = all(_is_number(v) and not isinstance(v, bool) for v in xs_all)
    cats: list[Any] = []
    if not numeric:
        for v in sorted({_group_key(v): v for v in xs_all}.values(), key=_sort_key):
            cats.append(_group_key(v))

    fig = Figure(figsize=(6.4, 4.2), layout="constrained")
    ax = fig.add_subplot()
    hues = (
        sorted({_group_key(r.get(hue_used)) for r in rows}, key=_sort_key) if hue_used else [None]
    )
    ns = []
    for hv in hues:
        pts = [r for r in rows if not hue_used or _group_key(r.get(hue_used)) == hv]
        pts = [r for r in pts if r[f"{y}_n"] > 0]
        if not pts:
            continue
        pts.sort(key=lambda r: _sort_key(r[x]))
        xv = np.array([float(r[x]) if numeric else cats.index(_group_key(r[x])) for r in pts])
        mean = np.array([r[f"{y}_mean"] for r in pts])
        if band == "std":
            sd = np.array([r[f"{y}_std"] for r in pts])
            lo, hi = mean - sd, mean + sd
        else:
            lo = np.array([r[f"{y}_min"] for r in pts])
            hi = np.array([r[f"{y}_max"] for r in pts])
        label = None if hue_used is None else f"{hv}"
        (line,) = ax.plot(xv, mean, marker="o", label=label)
        ax.fill_between(xv, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
        ns.extend(r[f"{y}_n"] for r in pts)
    if not numeric:
        ax.set_xticks(range(len(cats)), [str(c) for c in cats])
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    if hue_used:
        ax.legend(title=hue_used)
    ax.grid(alpha=0.3)
    n_failed = len(recs) - len(ok)
    band_txt = "±1 std" if band == "std" else "min-max"
    n_txt = f"n={min(ns)}" if ns and min(ns) == max(ns) else f"n={min(ns)}-{max(ns)}"
    sub = f"mean, band {band_txt}, {n_txt} per point"
    if n_failed:
        sub += f", {n_failed} failed run(s) left out"
    name = ok[0].get("sweep")
    head = title if title is not None else (f"{name}: {y} vs {x}" if name else f"{y} vs {x}")
    ax.set_title(f"{head}\n{sub}", fontsize=10)
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png", dpi=120)
    return fig
