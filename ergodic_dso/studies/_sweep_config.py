"""Sweep configs: loading a config, expanding it into runs with their ids, and the run
functions a config may name (the part of :mod:`ergodic_dso.studies.sweep` that reads
configs; see there for the format)."""

from __future__ import annotations

import copy
import hashlib
import importlib
import inspect
import itertools
import json
import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

#: Top-level keys a sweep config may have.
CONFIG_KEYS = ("name", "run", "base", "grid", "runs", "seeds", "order", "description")
#: The values of a config's ``order`` (see :func:`expand_config`).
ORDERS = ("grid", "seeds")
#: The run functions a config's ``run`` may name without being allowed explicitly: a short
#: name -> ``"module:function"``. A config may give either (or a moved spelling of the
#: latter, see ``_MOVED_MODULES``); the module is imported only when a sweep runs.
RUNNERS: dict[str, str] = {
    "episode": "ergodic_dso.studies.episodes:run_episode",
    "crowdnav": "ergodic_dso.studies.crowdnav:run_crowdnav_episode",
    "recorded": "ergodic_dso.studies.recorded_protocol:run_recorded_episode",
    "toy": "ergodic_dso.studies.sweep:_toy_run",
}

_ID_LEN = 10


# --------------------------------------------------------------------------- config


def load_config(path: str | Path) -> dict:
    """Read a sweep config from a YAML file; ``name`` defaults to the file's stem."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sweep config {str(path)!r} does not exist")
    try:
        config = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"sweep config {str(path)!r} is not valid YAML: {exc}") from exc
    if config is None:
        raise ValueError(f"sweep config {str(path)!r} is empty")
    if not isinstance(config, dict):
        raise ValueError(
            f"sweep config {str(path)!r} must be a mapping of keys {CONFIG_KEYS}, "
            f"got {type(config).__name__}"
        )
    config = dict(config)
    config.setdefault("name", path.stem)
    return config


def _as_config(config: Mapping | str | Path) -> dict:
    if isinstance(config, (str, Path)):
        return load_config(config)
    if not isinstance(config, Mapping):
        raise ValueError(
            f"config must be a mapping or a path to a YAML file, got {type(config).__name__}"
        )
    return dict(config)


def _plain(value: Any, where: str) -> Any:
    """``value`` as plain JSON types (numpy scalars and 0-d arrays unwrapped, tuples as lists).

    Raises a ValueError naming ``where`` for anything JSON cannot hold exactly (objects,
    non-string keys, NaN/inf: such params would make unstable or unreadable run ids).
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{where} is {value!r}: params must be finite numbers")
        return float(value)
    if isinstance(value, np.generic) or (isinstance(value, np.ndarray) and value.ndim == 0):
        return _plain(value.item(), where)
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{where} has a non-string key {k!r}")
            out[k] = _plain(v, f"{where}.{k}")
        return out
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise ValueError(
        f"{where} is a {type(value).__name__}: params must be numbers, strings, bools, "
        "None, lists or mappings"
    )


def _split_key(key: Any, where: str) -> list[str]:
    if not isinstance(key, str) or not key:
        raise ValueError(f"{where}: keys must be non-empty strings, got {key!r}")
    parts = key.split(".")
    if any(not p for p in parts):
        raise ValueError(f"{where}: key {key!r} has an empty part between dots")
    return parts


def _merge_at(dst: dict, key: str, value: Any, where: str) -> None:
    """Set ``dst[key]`` where ``key`` may be dotted; mappings are merged into mappings."""
    parts = _split_key(key, where)
    cur = dst
    for i, p in enumerate(parts[:-1]):
        if p not in cur:
            cur[p] = {}
        elif not isinstance(cur[p], dict):
            raise ValueError(
                f"{where}: cannot set {key!r}: {'.'.join(parts[: i + 1])!r} is "
                f"{cur[p]!r}, not a mapping"
            )
        cur = cur[p]
    leaf = parts[-1]
    if isinstance(value, dict):
        if leaf in cur and not isinstance(cur[leaf], dict):
            cur[leaf] = {}
        sub = cur.setdefault(leaf, {})
        for k, v in value.items():
            _merge_at(sub, k, v, where)
    else:
        cur[leaf] = copy.deepcopy(value)


def _merged(src: Mapping, where: str, into: dict | None = None) -> dict:
    out = copy.deepcopy(into) if into is not None else {}
    for k, v in src.items():
        _merge_at(out, k, v, f"{where}.{k}" if isinstance(k, str) else where)
    return out


def _leaf_paths(d: Mapping, prefix: str = "") -> list[str]:
    paths = []
    for k, v in d.items():
        p = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            paths.extend(_leaf_paths(v, p + "."))
        else:
            paths.append(p)
    return paths


def _overlaps(a: str, b: str) -> bool:
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


def canonical_json(params: Mapping) -> str:
    """The canonical JSON of ``params`` (sorted keys, no spaces) that run ids hash."""
    return json.dumps(params, sort_keys=True, separators=(",", ":"), allow_nan=False)


def run_id_of(params: Mapping) -> str:
    """The stable id of a run: 10 hex digits of the SHA-1 of its params' canonical JSON."""
    p = {k: v for k, v in params.items() if k != "run_id"}
    return hashlib.sha1(canonical_json(p).encode()).hexdigest()[:_ID_LEN]


def _check_run_spec(spec: Any, where: str = "run") -> None:
    if isinstance(spec, str) and spec in RUNNERS:
        return
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise ValueError(
            f"{where} must be a runner name ({', '.join(RUNNERS)}) or a 'module:function' "
            f"string (e.g. 'ergodic_dso.studies.sweep:_toy_run'), got {spec!r}"
        )


def _seed_list(seeds: Any) -> Any:
    """``seeds`` as given, or the list of a ``{"range": [start, stop]}`` mapping (the ints
    ``start..stop-1``, ``stop > start``)."""
    if not isinstance(seeds, Mapping):
        return seeds
    if set(seeds) != {"range"}:
        raise ValueError(
            f"config key 'seeds' as a mapping must be {{range: [start, stop]}}, got {dict(seeds)!r}"
        )
    bounds = seeds["range"]
    ok = (
        isinstance(bounds, (list, tuple))
        and len(bounds) == 2
        and all(isinstance(b, (int, np.integer)) and not isinstance(b, bool) for b in bounds)
        and bounds[1] > bounds[0]
    )
    if not ok:
        raise ValueError(
            f"config key 'seeds': range must be [start, stop] with ints stop > start, "
            f"got {bounds!r}"
        )
    return list(range(int(bounds[0]), int(bounds[1])))


def expand_config(config: Mapping | str | Path) -> list[dict]:
    """The runs of a sweep config: one params dict per run, each with its ``run_id`` first.

    Order: for each ``runs`` entry (or just ``base``), for each grid point (in the order of
    the grid's keys, last key fastest), for each seed; with ``order: seeds``, the seeds
    outermost instead (every run entry and grid point of the first seed, then of the
    second, ...), so that a sweep cut short has run every cell on its first seeds. The
    order does not change the runs or their ids. The config is validated on the way;
    every problem is a :class:`ValueError` naming its key. ``run`` is checked for its
    ``"module:function"`` form here and imported only by :func:`run_sweep`.
    """
    cfg = _as_config(config)
    unknown = [k for k in cfg if k not in CONFIG_KEYS]
    if unknown:
        raise ValueError(
            f"unknown sweep config key(s) {unknown}; allowed keys are {list(CONFIG_KEYS)}"
        )
    name = cfg.get("name", "sweep")
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"config key 'name' must be a non-empty string, got {name!r}")
    if cfg.get("run") is not None:
        _check_run_spec(cfg["run"])
    desc = cfg.get("description")
    if desc is not None and not isinstance(desc, str):
        raise ValueError(f"config key 'description' must be a string, got {desc!r}")

    base = cfg.get("base") or {}
    if not isinstance(base, Mapping):
        raise ValueError(f"config key 'base' must be a mapping, got {type(base).__name__}")
    base = _merged(_plain(base, "base"), "base")

    grid = cfg.get("grid") or {}
    if not isinstance(grid, Mapping):
        raise ValueError(f"config key 'grid' must be a mapping, got {type(grid).__name__}")
    grid_keys = list(grid)
    for key in grid_keys:
        where = f"grid.{key}"
        _split_key(key, "grid")
        values = grid[key]
        if not isinstance(values, (list, tuple)):
            raise ValueError(f"{where} must be a list of values, got {values!r}")
        if len(values) == 0:
            raise ValueError(f"{where} is an empty list: it would give no runs")
        plain = [_plain(v, f"{where}[{i}]") for i, v in enumerate(values)]
        dumped = [canonical_json({"v": v}) for v in plain]
        if len(set(dumped)) != len(dumped):
            raise ValueError(f"{where} has duplicate values {values!r}")
    for a, b in itertools.combinations(grid_keys, 2):
        if _overlaps(a, b):
            raise ValueError(f"grid keys {a!r} and {b!r} set the same param")

    runs = cfg.get("runs")
    if runs is None:
        entries = [{}]
    else:
        if not isinstance(runs, (list, tuple)):
            raise ValueError(f"config key 'runs' must be a list of mappings, got {runs!r}")
        if len(runs) == 0:
            raise ValueError("config key 'runs' is an empty list: it would give no runs")
        entries = []
        for i, entry in enumerate(runs):
            if not isinstance(entry, Mapping):
                raise ValueError(f"runs[{i}] must be a mapping of params, got {entry!r}")
            entries.append(_merged(_plain(entry, f"runs[{i}]"), f"runs[{i}]"))

    seeds = _seed_list(cfg.get("seeds"))
    if seeds is not None:
        if not isinstance(seeds, (list, tuple)) or len(seeds) == 0:
            raise ValueError(f"config key 'seeds' must be a non-empty list of ints, got {seeds!r}")
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)):
                raise ValueError(f"config key 'seeds' must hold ints, got {s!r}")
        seeds = [int(s) for s in seeds]
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"config key 'seeds' has duplicates: {seeds}")
        for key in grid_keys:
            if _overlaps(key, "seed"):
                raise ValueError(f"grid.{key} clashes with config key 'seeds' (param 'seed')")

    order = cfg.get("order", "grid")
    if order not in ORDERS:
        raise ValueError(f"config key 'order' must be one of {list(ORDERS)}, got {order!r}")

    out: list[dict] = []
    seed_rank: list[int] = []
    origin: dict[str, str] = {}
    grid_values = [grid[k] for k in grid_keys]
    for i, entry in enumerate(entries):
        where = f"runs[{i}]" if runs is not None else "base"
        paths = _leaf_paths(entry)
        for key in grid_keys:
            for p in paths:
                if _overlaps(key, p):
                    raise ValueError(
                        f"grid.{key} clashes with {where}.{p}: a run entry and the grid "
                        "must not set the same param"
                    )
        if seeds is not None and runs is not None and "seed" in entry:
            raise ValueError(f"{where}.seed clashes with config key 'seeds'")
        params_i = _merged(entry, where, into=base)
        for point in itertools.product(*grid_values):
            params_g = copy.deepcopy(params_i)
            for key, value in zip(grid_keys, point, strict=True):
                _merge_at(params_g, key, _plain(value, f"grid.{key}"), f"grid.{key}")
            for rank, seed in enumerate(seeds if seeds is not None else [None]):
                params = copy.deepcopy(params_g)
                if seed is not None:
                    params["seed"] = seed
                if "run_id" in params:
                    raise ValueError(f"{where}: 'run_id' is reserved and cannot be a param")
                rid = run_id_of(params)
                label = f"{where}, grid point {dict(zip(grid_keys, point, strict=True))}"
                label += f", seed {seed}" if seed is not None else ""
                if rid in origin:
                    raise ValueError(
                        f"duplicate run: {label} has the same params as {origin[rid]} "
                        f"(run_id {rid}): {params}"
                    )
                origin[rid] = label
                out.append({"run_id": rid, **params})
                seed_rank.append(rank)
    if order == "seeds":  # a stable sort: the grid's order within each seed
        out = [out[k] for k in sorted(range(len(out)), key=seed_rank.__getitem__)]
    return out


# Module paths that configs name and that now live elsewhere in the package: a config keeps
# working as written, without importing the deprecated module.
_MOVED_MODULES = {"ergodic_dso.experiments": "ergodic_dso.studies.episodes"}


def _target_of(spec: str) -> str:
    """The ``"module:function"`` that ``spec`` (a runner name or a moved spelling) names."""
    spec = RUNNERS.get(spec, spec)
    mod_name, attr = spec.split(":")
    return f"{_MOVED_MODULES.get(mod_name, mod_name)}:{attr}"


def _trusted_target(spec: str, allow_run: Iterable[str] = (), where: str = "run") -> str:
    """The ``"module:function"`` of ``spec`` if it is trusted, else a ValueError.

    Trusted are the runners of :data:`RUNNERS` (by name, by ``"module:function"`` or by a
    moved spelling of it) and the ``"module:function"`` strings of ``allow_run``. Nothing is
    imported.
    """
    _check_run_spec(spec, where)
    allowed = {_target_of(t) for t in RUNNERS.values()}
    for a in allow_run:
        _check_run_spec(a, "allow_run")
        allowed.add(_target_of(a))
    target = _target_of(spec)
    if target not in allowed:
        raise ValueError(
            f"{where}: {spec!r} is not a registered runner ({', '.join(RUNNERS)}, or their "
            f"'module:function'); to run it anyway, allow it explicitly with --allow-run "
            f"{spec} (allow_run=[{spec!r}] in run_sweep)"
        )
    return target


def _same_runner(a: Any, b: Any) -> bool:
    """Whether two ``run`` values name the same function (a name, a moved spelling, ...)."""
    try:
        return _target_of(a) == _target_of(b)
    except (TypeError, ValueError, AttributeError):
        return a == b


def _import_target(target: str, where: str = "run") -> Callable:
    """Import the function ``"module:function"`` (``function`` may be dotted); no trust check."""
    mod_name, attr = target.split(":")
    try:
        obj: Any = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(
            f"{where}: cannot import module {mod_name!r} of {target!r} ({exc}); it must be "
            "installed or on PYTHONPATH"
        ) from exc
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as exc:
            raise ValueError(f"{where}: module {mod_name!r} has no attribute {attr!r}") from exc
    if not callable(obj):
        raise ValueError(f"{where}: {target!r} is a {type(obj).__name__}, not a function")
    return obj


def resolve_run_fn(
    spec: str | Callable, where: str = "run", allow_run: Iterable[str] = ()
) -> Callable:
    """The run function that ``spec`` names: a callable as it is, or a trusted name (see
    :func:`_trusted_target`) imported; an untrusted name is refused before any import."""
    if callable(spec):
        return spec
    return _import_target(_trusted_target(spec, allow_run, where), where)


def _spec_of(fn: Callable) -> str:
    mod = getattr(fn, "__module__", None) or "?"
    return f"{mod}:{getattr(fn, '__qualname__', repr(fn))}"


def _check_signature(fn: Callable, runs: list[dict], spec: str) -> None:
    """Fail before any run starts if a run's params do not fit ``fn``'s signature."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return
    takes_any = any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())
    for run in runs:
        params = {k: v for k, v in run.items() if k != "run_id"}
        unknown = [] if takes_any else [k for k in params if k not in sig.parameters]
        if unknown:
            raise ValueError(
                f"run {run['run_id']}: param(s) {unknown} are not arguments of {spec}{sig}"
            )
        try:
            sig.bind(**params)
        except TypeError as exc:
            raise ValueError(
                f"run {run['run_id']} params {sorted(params)} do not fit {spec}{sig}: {exc}"
            ) from exc
