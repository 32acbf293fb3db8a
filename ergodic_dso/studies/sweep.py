"""Batch experiments: expand a YAML config into runs, run them in parallel, keep every result.

The runner knows nothing about what one run does: a run is a call ``fn(**params) -> dict``
of the run function the config names, and its result is a flat dict of metrics (floats,
ints, bools, strings).

A config is data, so its ``run`` names only a trusted function: a runner of :data:`RUNNERS`
(by its name, its ``"module:function"`` or a moved spelling of that, e.g.
``ergodic_dso.experiments:run_episode``), or a ``"module:function"`` that the caller allows
explicitly (``--allow-run MODULE:FUNC`` on the command line, ``allow_run=[...]`` or
``run_fn=`` in :func:`run_sweep`). Anything else is refused before its module is imported.

Config format (YAML or an equivalent dict)::

    name: door_width                            # names the sweep (default: file stem / "sweep")
    run: episode                                # a runner of RUNNERS, called as fn(**params)
    base: {scene: bottleneck, steps: 60}        # defaults for every run
    grid:                                       # cartesian product (optional)
      door_width: [1.2, 1.8]
      human.flexibility: [0.1, 0.3]             # dotted key: params["human"]["flexibility"]
    runs:                                       # explicit runs (optional), each x the grid
      - {strategy: ptp}
      - {strategy: dsc-gaussian, solver.iters: 50}
    seeds: [0, 1, 2]                            # each run x each seed, as param ``seed``
                                                # ({range: [0, 500]}: the seeds 0..499)

Every run's params are ``base`` deep-merged with one ``runs`` entry, one grid point and one
seed (dotted keys address nested params everywhere). A grid key may override ``base`` but not
a key that a ``runs`` entry sets, and ``seed`` comes from ``seeds`` only when ``seeds`` is
given; such clashes are :class:`ValueError`\\ s. Each run has a ``run_id``: the first 10 hex
digits of the SHA-1 of its params' canonical JSON, so the same config gives the same ids.

Results go to ``OUT/records.jsonl``, one strict JSON line per finished run (a non-finite
float is written as ``null``), appended (flushed and fsynced) the moment it finishes: a
killed sweep keeps every run that finished, and ``resume=True`` runs only the rest (after
dropping a line that a kill cut short, with a backup of the file). At the end
``OUT/summary.csv`` (one row per run) and ``OUT/config.yaml`` (the config as run) are
written.

Backends: ``"local"`` (a spawn-context process pool on this machine, whose workers end when
the main process dies or is terminated), ``"serial"`` (in this process; for debugging and
tests) and ``"dask"`` (a ``dask.distributed`` cluster: a ``LocalCluster`` on this machine, or
any scheduler by address; needs ``pip install "ergodic_dso[distributed]"``, and on a remote
cluster every worker needs ``ergodic_dso`` and the run function's module importable).

Example, without the simulator::

    from ergodic_dso.studies.sweep import run_sweep, plot_sweep
    cfg = {"name": "toy", "run": "toy",
           "grid": {"x": [0, 1, 2], "scale": [1.0, 2.0]}, "seeds": [0, 1, 2]}
    res = run_sweep(cfg, "results/toy", backend="serial")
    plot_sweep(res.records, x="x", y="y", hue="scale", path="results/toy/y_vs_x.png")
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import hashlib
import importlib
import inspect
import itertools
import json
import math
import multiprocessing
import os
import pickle
import shutil
import signal
import socket
import sys
import threading
import time
import traceback
import uuid
import warnings
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import yaml

from ergodic_dso.studies._cli import EXIT_FAILED, EXIT_USAGE, OneLineParser, UsageError, report

__all__ = [
    "BACKENDS",
    "CONFIG_KEYS",
    "RUNNERS",
    "SweepResult",
    "aggregate",
    "expand_config",
    "load_config",
    "load_records",
    "main_sweep",
    "plot_sweep",
    "resolve_run_fn",
    "run_sweep",
    "summary_table",
]

#: Top-level keys a sweep config may have.
CONFIG_KEYS = ("name", "run", "base", "grid", "runs", "seeds", "description")
#: Names accepted by ``run_sweep(backend=...)``.
BACKENDS = ("local", "serial", "dask")
#: The run functions a config's ``run`` may name without being allowed explicitly: a short
#: name -> ``"module:function"``. A config may give either (or a moved spelling of the
#: latter, see ``_MOVED_MODULES``); the module is imported only when a sweep runs.
RUNNERS: dict[str, str] = {
    "episode": "ergodic_dso.studies.episodes:run_episode",
    "crowdnav": "ergodic_dso.studies.crowdnav:run_crowdnav_episode",
    "toy": "ergodic_dso.studies.sweep:_toy_run",
}

RECORDS_FILE = "records.jsonl"
SUMMARY_FILE = "summary.csv"
CONFIG_FILE = "config.yaml"
LOCK_FILE = ".sweep.lock"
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
    the grid's keys, last key fastest), for each seed. The config is validated on the way;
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

    out: list[dict] = []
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
            for seed in seeds if seeds is not None else [None]:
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


# --------------------------------------------------------------------------- one run


def _plain_metric(value: Any, key: str) -> Any:
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    item = getattr(value, "item", None)
    shape = getattr(value, "shape", None)
    if item is not None and shape is not None and tuple(shape) == ():
        return item()  # 0-d numpy array or torch tensor
    if isinstance(value, (list, tuple)):
        return [_plain_metric(v, f"{key}[{i}]") for i, v in enumerate(value)]
    raise TypeError(
        f"metric {key!r} is a {type(value).__name__}; metrics must be numbers, bools, "
        "strings, None or lists of them"
    )


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ergodic_dso")
    except PackageNotFoundError:  # run from a source tree that is not installed
        return "unknown"


def _record(
    run: Mapping,
    name: str,
    status: str,
    metrics: dict,
    exc: BaseException | None,
    seconds: float,
    tb: str | None = None,
) -> dict:
    return {
        "run_id": run["run_id"],
        "sweep": name,
        "status": status,
        "params": {k: v for k, v in run.items() if k != "run_id"},
        "metrics": metrics,
        "error": None if exc is None else f"{type(exc).__name__}: {exc}",
        "traceback": tb,
        "seconds": round(seconds, 6),
        "timestamp": _now(),
        "version": _version(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }


def _execute(fn: str | Callable, run: dict, name: str) -> dict:
    """Run one run and return its record; never raises for an exception of the run."""
    params = copy.deepcopy({k: v for k, v in run.items() if k != "run_id"})
    t0 = time.perf_counter()
    try:
        func = _import_target(fn) if isinstance(fn, str) else fn
        result = func(**params)
        if not isinstance(result, Mapping):
            raise TypeError(
                f"run function returned a {type(result).__name__}, expected a dict of metrics"
            )
        metrics = {}
        for k, v in result.items():
            if not isinstance(k, str):
                raise TypeError(f"metric names must be strings, got {k!r}")
            metrics[k] = _plain_metric(v, k)
        json.dumps(metrics)
    except Exception as exc:
        return _record(
            run, name, "failed", {}, exc, time.perf_counter() - t0, traceback.format_exc()
        )
    return _record(run, name, "ok", metrics, None, time.perf_counter() - t0)


_PR_SET_PDEATHSIG = 1  # prctl option of <linux/prctl.h>


def _die_with_parent(parent_pid: int, poll: float = 0.5) -> None:
    """End this process when ``parent_pid`` (the sweep's main process) is gone.

    On Linux the kernel sends SIGTERM when the parent dies (``prctl(PR_SET_PDEATHSIG)``);
    elsewhere, or if that fails, a daemon thread polls ``os.getppid()`` every ``poll``
    seconds and exits the process once the parent has changed (the orphan was re-parented).
    """
    if os.getppid() != parent_pid:  # the parent died before this process got here
        os._exit(1)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0:
                if os.getppid() != parent_pid:  # died between the check and the prctl
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll)
        os._exit(1)

    threading.Thread(target=watch, name="sweep-parent-watch", daemon=True).start()


def _init_worker(n_threads: int, parent_pid: int) -> None:
    """Process-pool initializer: end with the main process, and keep torch from
    oversubscribing the cores."""
    _die_with_parent(parent_pid)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(max(1, n_threads))


def _toy_run(
    x: float, seed: int = 0, fail_if: float | None = None, sleep: float = 0.0, scale: float = 1.0
) -> dict:
    """A stand-in run function for tests and docs: ``y = scale * x**2 + N(0, 0.1)`` noise.

    The noise is drawn from ``numpy.random.default_rng(seed)``, so the metrics are a
    deterministic function of the params. Raises ValueError when ``x == fail_if``; sleeps
    ``sleep`` seconds first (to make runs take time).
    """
    if sleep:
        time.sleep(sleep)
    if fail_if is not None and x == fail_if:
        raise ValueError(f"toy run fails for x={x}")
    noise = float(np.random.default_rng(seed).normal(0.0, 0.1))
    return {"y": scale * x**2 + noise, "noise": noise, "ok": True, "kind": "toy"}


# --------------------------------------------------------------------------- records


class _RecordWriter:
    """Appends one JSON line per record to ``records.jsonl``, flushed and fsynced."""

    def __init__(self, path: Path):
        self.path = path
        self._f = open(path, "a+b")  # noqa: SIM115 - closed in close()
        self._f.seek(0, os.SEEK_END)
        if self._f.tell() > 0:
            self._f.seek(-1, os.SEEK_END)
            if self._f.read(1) != b"\n":
                # a killed writer left a partial line: end it so the next record stays whole
                self._f.write(b"\n")
                self._sync()

    def _sync(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())

    def write(self, record: dict) -> None:
        line = json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n"
        self._f.write(line.encode())
        self._sync()

    def close(self) -> None:
        self._f.close()


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, ±inf) in it replaced by ``None``, so that
    it dumps as strict JSON; mappings and lists are copied, anything else is kept."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _why_not_record(rec: Any) -> str | None:
    """Why a parsed line is not a record of a sweep, or None if it is one."""
    if not isinstance(rec, dict):
        return f"a JSON {type(rec).__name__}, not an object"
    if not isinstance(rec.get("run_id"), str):
        return "no string 'run_id'"
    if rec.get("status") not in ("ok", "failed"):
        return f"'status' is {rec.get('status')!r}, not 'ok' or 'failed'"
    for key in ("params", "metrics"):
        if not isinstance(rec.get(key), dict):
            return f"no mapping {key!r}"
    return None


class _Scan(NamedTuple):
    """What ``records.jsonl`` holds, line by line (indices are 0-based line numbers)."""

    records: list[dict]  # the lines that are records, in file order
    lines: list[bytes]  # every line of the file, without its newline
    unreadable: list[int]  # lines that are not JSON (a write cut short by a kill)
    invalid: list[tuple[int, str]]  # JSON lines that are not records, with the reason
    truncated: bool  # the last line is unreadable and has no newline


def _scan_records(path: Path) -> _Scan:
    data = path.read_bytes()
    lines = data.split(b"\n")
    if lines and lines[-1] == b"":
        lines.pop()
    records, unreadable, invalid = [], [], []
    for i, raw in enumerate(lines):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except ValueError:
            unreadable.append(i)
            continue
        why = _why_not_record(rec)
        if why is None:
            records.append(rec)
        else:
            invalid.append((i, why))
    truncated = bool(unreadable) and unreadable[-1] == len(lines) - 1 and not data.endswith(b"\n")
    return _Scan(records, lines, unreadable, invalid, truncated)


def _line_list(indices: Sequence[int], limit: int = 5) -> str:
    shown = ", ".join(str(i + 1) for i in indices[:limit])
    more = f" and {len(indices) - limit} more" if len(indices) > limit else ""
    return f"line{'s' if len(indices) > 1 else ''} {shown}{more}"


def _warn_invalid(path: Path, scan: _Scan, stacklevel: int) -> None:
    if scan.invalid:
        (i, why), n = scan.invalid[0], len(scan.invalid)
        what = "is not a sweep record" if n == 1 else "are not sweep records"
        warnings.warn(
            f"{path}: {_line_list([j for j, _ in scan.invalid])} {what} (line {i + 1}: "
            f"{why}); ignored",
            RuntimeWarning,
            stacklevel=stacklevel + 1,
        )


def _read_records(path: Path) -> list[dict]:
    """Every record in ``path``, in file order; other lines are skipped with a warning."""
    scan = _scan_records(path)
    if scan.unreadable:
        bad = scan.unreadable
        why = "truncated by an interrupted write" if scan.truncated and len(bad) == 1 else "corrupt"
        what = "is not a complete record" if len(bad) == 1 else "are not complete records"
        warnings.warn(
            f"{path}: {_line_list(bad)} {what} ({why}); skipped",
            RuntimeWarning,
            stacklevel=3,
        )
    _warn_invalid(path, scan, 3)
    return scan.records


def _backup_path(path: Path, suffix: str = "bak") -> Path:
    """``path.<suffix>``, or ``path.<suffix>.N`` for the first free ``N``."""
    bak = path.with_name(f"{path.name}.{suffix}")
    i = 1
    while bak.exists():
        bak = path.with_name(f"{path.name}.{suffix}.{i}")
        i += 1
    return bak


def _repaired_records(path: Path) -> list[dict]:
    """The records of ``path`` for a resume, after dropping its unreadable lines.

    A line that is not JSON (the last one, cut short by a kill mid-write, or one an earlier
    writer ended) is dropped from the file, which is first copied to ``records.jsonl.bak``
    (or ``.bak.N``); one warning says so. Lines that are JSON but not records stay in the
    file and are ignored with a warning.
    """
    scan = _scan_records(path)
    if scan.unreadable:
        bak = _backup_path(path)
        shutil.copy2(path, bak)
        drop = set(scan.unreadable)
        kept = b"".join(ln + b"\n" for i, ln in enumerate(scan.lines) if i not in drop)
        _atomic_write(path, kept)
        what = "cut short by an interrupted write" if scan.truncated else "not JSON"
        warnings.warn(
            f"{path}: dropped {_line_list(scan.unreadable)} ({what}); the original file is "
            f"kept as {bak}",
            RuntimeWarning,
            stacklevel=3,
        )
    _warn_invalid(path, scan, 3)
    return scan.records


def _of_config(path: Path, records: list[dict], runs: list[dict]) -> list[dict]:
    """The records whose run_id and params are those of a run of the config.

    A record with a run_id of the config but other params (edited by hand, or from another
    version of a run) is ignored with a warning; records of runs not in the config (a changed
    grid) are ignored with another one. Both stay in the file.
    """
    by_id = {}
    for run in runs:
        by_id[run["run_id"]] = canonical_json({k: v for k, v in run.items() if k != "run_id"})
    kept, wrong, other = [], [], set()
    for rec in records:
        want = by_id.get(rec["run_id"])
        if want is None:
            other.add(rec["run_id"])
        elif canonical_json(rec["params"]) != want:
            wrong.append(rec["run_id"])
        else:
            kept.append(rec)
    if wrong:
        warnings.warn(
            f"{path}: {len(wrong)} record(s) (run_id {', '.join(sorted(set(wrong))[:5])}) "
            "have params that differ from their run's in this config; ignored",
            RuntimeWarning,
            stacklevel=3,
        )
    if other:
        warnings.warn(
            f"{path}: records of {len(other)} run(s) not in this config; kept in the file, "
            "left out of this sweep",
            RuntimeWarning,
            stacklevel=3,
        )
    return kept


def _latest(records: Iterable[dict]) -> list[dict]:
    """The last record of each run_id, in the order the run_ids first appear."""
    out: dict[str, dict] = {}
    for rec in records:
        out[rec["run_id"]] = rec
    return list(out.values())


def load_records(out: str | Path, *, latest: bool = True) -> list[dict]:
    """Records of a sweep directory (or of a ``records.jsonl`` file).

    With ``latest`` (default) only the last record of each run_id is kept (a run that failed
    and then succeeded on ``--resume`` appears once, as ok); ``latest=False`` gives every
    line. A truncated or corrupt line (a killed writer) is skipped with a RuntimeWarning.
    """
    path = Path(out)
    if path.is_dir():
        path = path / RECORDS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no sweep records at {str(path)!r}")
    recs = _read_records(path)
    return _latest(recs) if latest else recs


def _as_records(records: Any) -> list[dict]:
    if isinstance(records, SweepResult):
        return records.records
    if isinstance(records, (str, Path)):
        return load_records(records)
    return _latest(records)


# --------------------------------------------------------------------------- tables


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def summary_table(records: Iterable[dict] | SweepResult | str | Path) -> list[dict]:
    """One row per run: run_id, status, every param (flattened, dotted), every metric,
    seconds and error.

    A metric whose name clashes with a param or with these columns is named ``metric.NAME``.
    """
    rows = []
    for rec in _as_records(records):
        params = _flatten(rec.get("params") or {})
        row = {"run_id": rec["run_id"], "status": rec["status"], **params}
        for k, v in (rec.get("metrics") or {}).items():
            col = k if k not in row and k not in ("seconds", "error") else f"metric.{k}"
            row[col] = v
        row["seconds"] = rec.get("seconds")
        row["error"] = rec.get("error")
        rows.append(row)
    return rows


def _columns(rows: Sequence[Mapping]) -> list[str]:
    cols: dict[str, None] = {}
    for row in rows:
        for k in row:
            if k not in ("seconds", "error"):
                cols.setdefault(k, None)
    return [*cols, "seconds", "error"] if rows else []


def _cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return v


def _atomic_write(path: Path, text: str | bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(text if isinstance(text, bytes) else text.encode())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _write_summary(path: Path, rows: list[dict]) -> None:
    import io

    buf = io.StringIO()
    cols = _columns(rows)
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({c: _cell(row.get(c)) for c in cols})
    _atomic_write(path, buf.getvalue())


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, str)


def _group_key(v: Any) -> Any:
    return json.dumps(v, sort_keys=True) if isinstance(v, (list, dict)) else v


def _sort_key(v: Any) -> tuple:
    if v is None:
        return (2, "")
    if _is_number(v):
        return (0, float(v), "")
    return (1, 0.0, str(v))


def aggregate(
    records: Iterable[dict] | SweepResult | str | Path,
    by: Sequence[str],
    metrics: Sequence[str],
) -> list[dict]:
    """Mean, std, min, max and count of ``metrics`` over the ok runs of each ``by`` group.

    ``by`` names params (dotted for nested ones). Each row holds the ``by`` values, ``n``
    (ok runs in the group) and, per metric ``m``: ``m_mean``, ``m_std`` (sample std, 0 for a
    single value), ``m_min``, ``m_max`` and ``m_n`` (the finite values used: NaN and None
    values are left out). Bools count as 0/1, so ``success_mean`` is a rate. Rows are sorted
    by the ``by`` values. Failed runs are left out.
    """
    by, metrics = list(by), list(metrics)
    recs = [r for r in _as_records(records) if r.get("status") == "ok"]
    if not recs:
        raise ValueError("no ok records to aggregate")
    flat = [_flatten(r.get("params") or {}) for r in recs]
    for b in by:
        if not any(b in p for p in flat):
            known = sorted({k for p in flat for k in p})
            raise ValueError(f"aggregate: by={b!r} is not a param; params are {known}")
    for m in metrics:
        if not any(m in (r.get("metrics") or {}) for r in recs):
            known = sorted({k for r in recs for k in (r.get("metrics") or {})})
            raise ValueError(f"aggregate: metric {m!r} is not in the records; metrics are {known}")
    groups: dict[tuple, list[int]] = {}
    first: dict[tuple, tuple] = {}
    for i, p in enumerate(flat):
        vals = tuple(p.get(b) for b in by)
        key = tuple(_group_key(v) for v in vals)
        groups.setdefault(key, []).append(i)
        first.setdefault(key, vals)
    rows = []
    for key in sorted(groups, key=lambda k: tuple(_sort_key(v) for v in first[k])):
        idx = groups[key]
        row: dict[str, Any] = dict(zip(by, first[key], strict=True))
        row["n"] = len(idx)
        for m in metrics:
            vals = []
            for i in idx:
                v = (recs[i].get("metrics") or {}).get(m)
                if v is None:
                    continue
                if not _is_number(v):
                    raise ValueError(
                        f"aggregate: metric {m!r} has a non-numeric value {v!r} "
                        f"(run {recs[i]['run_id']})"
                    )
                if math.isfinite(float(v)):
                    vals.append(float(v))
            a = np.asarray(vals, dtype=float)
            n = a.size
            row[f"{m}_mean"] = float(a.mean()) if n else math.nan
            row[f"{m}_std"] = float(a.std(ddof=1)) if n > 1 else (0.0 if n else math.nan)
            row[f"{m}_min"] = float(a.min()) if n else math.nan
            row[f"{m}_max"] = float(a.max()) if n else math.nan
            row[f"{m}_n"] = n
        rows.append(row)
    return rows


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


# --------------------------------------------------------------------------- running


@dataclasses.dataclass
class SweepResult:
    """What :func:`run_sweep` did.

    ``records`` holds the latest record of every run of the config, in the config's order;
    ``n_skipped`` runs were already ok in ``out`` (resume) and ``n_run`` ran in this call.
    """

    name: str
    out: Path
    records: list[dict]
    n_run: int
    n_skipped: int
    seconds: float

    @property
    def n_ok(self) -> int:
        return sum(r["status"] == "ok" for r in self.records)

    @property
    def n_failed(self) -> int:
        return sum(r["status"] != "ok" for r in self.records)

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.records if r["status"] != "ok"]

    @property
    def ok(self) -> bool:
        return self.n_failed == 0

    @property
    def records_path(self) -> Path:
        return self.out / RECORDS_FILE

    @property
    def summary_path(self) -> Path:
        return self.out / SUMMARY_FILE

    @property
    def config_path(self) -> Path:
        return self.out / CONFIG_FILE

    def table(self) -> list[dict]:
        return summary_table(self.records)


@contextlib.contextmanager
def _locked(out: Path):
    """Hold an exclusive lock on ``out`` so two sweeps never append to one records file."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    f = open(out / LOCK_FILE, "w")  # noqa: SIM115
    try:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            raise ValueError(f"another sweep is running in {str(out)!r}") from exc
        yield
    finally:
        f.close()


def _crash_record(run: dict, name: str, exc: BaseException, note: str) -> dict:
    rec = _record(run, name, "failed", {}, exc, 0.0, note)
    rec["error"] = f"{type(exc).__name__}: {exc} ({note})"
    return rec


def _pool_pass(
    fn, queue: deque, workers: int, name: str, emit, threads: int, isolated: bool, stats: dict
) -> list[dict]:
    """Run runs from ``queue`` on a fresh spawn pool, at most ``workers`` in flight.

    Stops when the queue is empty or a worker process dies (the pool is then unusable; the
    runs not yet submitted stay in ``queue``). Returns the runs that were in flight when it
    died; with ``isolated`` (one run in flight) that run is recorded as failed instead.
    ``stats`` counts the runs that came back from a worker and the recorded crashes.
    """
    ctx = multiprocessing.get_context("spawn")
    before = set(multiprocessing.active_children())
    ex = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(threads, os.getpid()),
    )
    inflight: dict = {}
    victims: list[dict] = []
    broken = False
    try:
        while (queue and not broken) or inflight:
            while queue and len(inflight) < workers and not broken:
                try:
                    fut = ex.submit(_execute, fn, run := queue.popleft(), name)
                except BrokenProcessPool as exc:  # died before its futures tell: run it later
                    queue.appendleft(run)
                    broken = True
                    if not inflight:  # a worker died with no run in flight
                        stats["idle_breaks"] += 1
                        if stats["idle_breaks"] >= 5:
                            raise RuntimeError(
                                "backend 'local': worker processes keep dying with no run in flight"
                            ) from exc
                    break
                inflight[fut] = run
            if not inflight:
                break
            done, _ = wait(inflight, return_when=FIRST_COMPLETED)
            for fut in done:
                run = inflight.pop(fut)
                try:
                    rec = fut.result()
                except BrokenProcessPool as exc:
                    broken = True
                    if not isolated:
                        victims.append(run)
                        continue
                    stats["crashes"] += 1
                    emit(_crash_record(run, name, exc, "the worker process died running it"))
                    if stats["returned"] == 0 and stats["crashes"] >= 3:
                        raise RuntimeError(
                            "backend 'local': worker processes die before any run finishes "
                            "(is the script that starts the sweep guarded by "
                            "'if __name__ == \"__main__\":', and is the run function "
                            "importable?); use backend='serial' to see the error"
                        ) from exc
                    continue
                except Exception as exc:  # e.g. params or a result that cannot be pickled
                    emit(_crash_record(run, name, exc, "raised by the process pool"))
                    continue
                stats["returned"] += 1
                emit(rec)
    except BaseException:
        # interrupted (Ctrl-C, SIGTERM) or failed: stop the runs in flight, not just the queue
        ex.shutdown(wait=False, cancel_futures=True)
        for proc in set(multiprocessing.active_children()) - before:
            proc.terminate()
        raise
    ex.shutdown(wait=True)
    return victims


def _run_local(fn, todo: list[dict], workers: int, name: str, emit) -> None:
    threads = max(1, (os.cpu_count() or 1) // workers)
    queue = deque(todo)
    stats = {"returned": 0, "crashes": 0, "idle_breaks": 0}
    while queue:
        victims = deque(_pool_pass(fn, queue, workers, name, emit, threads, workers == 1, stats))
        # a worker died with these in flight: run them one at a time to find the one that kills
        while victims:
            _pool_pass(fn, victims, 1, name, emit, threads, True, stats)


def _run_dask(fn, todo: list[dict], workers: int, scheduler, name: str, emit) -> None:
    try:
        import distributed
    except ImportError as exc:
        raise ImportError(
            "backend 'dask' needs dask.distributed: pip install 'ergodic_dso[distributed]' "
            "(or 'dask[distributed]')"
        ) from exc
    cluster = None
    if isinstance(scheduler, distributed.Client):
        client, own = scheduler, False
    elif scheduler:
        client, own = distributed.Client(scheduler), True
    else:
        cluster = distributed.LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        )
        client, own = distributed.Client(cluster), True
    futures: dict = {}
    try:
        tag = uuid.uuid4().hex[:8]
        for run in todo:
            fut = client.submit(
                _execute, fn, run, name, pure=False, key=f"sweep-{name}-{run['run_id']}-{tag}"
            )
            futures[fut.key] = (fut, run)
        for fut in distributed.as_completed([f for f, _ in futures.values()]):
            _, run = futures.pop(fut.key)
            try:
                emit(fut.result())
            except Exception as exc:  # KilledWorker, a lost scheduler, ...
                emit(_crash_record(run, name, exc, "raised by the dask cluster"))
            fut.release()
    finally:
        for fut, _ in futures.values():
            fut.cancel()
        if own:
            client.close()
        if cluster is not None:
            cluster.close()


@contextlib.contextmanager
def _sigterm_interrupts():
    """Within it, SIGTERM raises KeyboardInterrupt in the main thread: a terminated sweep
    stops its workers and keeps its records as after Ctrl-C (in another thread: no change)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    old = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old if old is not None else signal.SIG_DFL)


def _out_dir(out: str | Path) -> Path:
    """``out`` as a directory, created if needed; a ValueError if a file is in the way."""
    out = Path(out)
    for anc in (out, *out.parents):
        if anc.exists() or anc.is_symlink():
            if not anc.is_dir():
                where = "is" if anc == out else f"lies under {str(anc)!r}, which is"
                raise ValueError(f"output directory {str(out)!r} {where} not a directory")
            break
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create output directory {str(out)!r}: {exc}") from exc
    return out


def _is_sweep_of(out: Path, runs: list[dict], as_run: dict) -> bool:
    """Whether ``out`` holds a sweep of this config: a record of one of its ``runs`` (the
    run_id and params of a run; a config grown since keeps its old runs) or, before any
    record, its ``config.yaml`` (the same keys, the same runner)."""
    rec_path = out / RECORDS_FILE
    if rec_path.is_file():
        by_id = {r["run_id"]: canonical_json({k: v for k, v in r.items() if k != "run_id"})
                 for r in runs}
        with contextlib.suppress(OSError, TypeError, ValueError):
            for rec in _scan_records(rec_path).records:
                if by_id.get(rec["run_id"]) == canonical_json(rec["params"]):
                    return True
    cfg_path = out / CONFIG_FILE
    if cfg_path.is_file():
        with contextlib.suppress(OSError, TypeError, ValueError, yaml.YAMLError):
            old = yaml.safe_load(cfg_path.read_text())
            if isinstance(old, dict):
                same = {k: v for k, v in old.items() if k != "run"}
                ours = {k: v for k, v in as_run.items() if k != "run"}
                return canonical_json(same) == canonical_json(ours) and _same_runner(
                    old.get("run"), as_run.get("run")
                )
    return False


def _check_foreign_out(out: Path, runs: list[dict], as_run: dict, force: bool) -> None:
    """Refuse an ``out`` that holds files (other than hidden ones) but no sweep of this config
    (:func:`_is_sweep_of`), unless ``force``: another run's outputs would be overwritten."""
    if force or not out.is_dir():
        return
    names = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    if not names or _is_sweep_of(out, runs, as_run):
        return
    shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
    raise ValueError(
        f"output directory {str(out)!r} is not empty ({shown}) and holds no sweep of this "
        "config; choose another directory, or pass force=True (--force) to write into it"
    )


def _config_as_run(cfg: dict, spec: str) -> dict:
    out = {k: cfg[k] for k in CONFIG_KEYS if k in cfg}
    out["run"] = spec
    return _plain(out, "config")


def run_sweep(
    config: Mapping | str | Path,
    out: str | Path,
    resume: bool = False,
    backend: str = "local",
    workers: int | None = None,
    progress: bool = True,
    run_fn: Callable | str | None = None,
    scheduler: str | Any | None = None,
    allow_run: Iterable[str] = (),
    force: bool = False,
) -> SweepResult:
    """Run every run of ``config`` and record each one in ``out/records.jsonl``.

    Parameters
    ----------
    config : dict, or path to a YAML file
        The sweep (see the module docstring); validated before anything runs.
    out : directory
        Created if needed. Each finished run appends one JSON line to ``records.jsonl``
        (flushed and fsynced): run_id, sweep, params, status ("ok"/"failed"), metrics,
        error and traceback (failures), seconds, timestamp, version (``ergodic_dso``'s),
        host and pid. At the end ``summary.csv`` (one row per run of the config) and
        ``config.yaml`` (the config as run) are written.
    resume : bool
        Read the records already in ``out`` and run only the runs of ``config`` that have
        no ok record: runs recorded as *failed are run again* (their new record is appended;
        the last record of a run_id wins). A line that is not JSON (cut short by a kill) is
        dropped from the file, after a copy of it to ``records.jsonl.bak``; lines that are
        not records (no ``params``, ``metrics`` or ``status``) and records whose params are
        not those of their run in ``config`` are ignored; each with one RuntimeWarning.
        Records of runs that are not in ``config`` stay in the file but are left out of
        ``summary.csv``. Without it, a non-empty ``records.jsonl`` in ``out`` is a
        ValueError (unless ``force``).
    force : bool
        Write into an ``out`` that holds files but no sweep of this config (no record of
        one of its runs, no ``config.yaml`` of it; hidden files do not count), which is
        otherwise a ValueError: another run's outputs would be overwritten. Without
        ``resume``, an existing ``records.jsonl`` is moved to ``records.jsonl.old`` (or
        ``.old.N``) and the sweep starts over.
    backend : "local", "serial" or "dask"
        "local": a ``ProcessPoolExecutor`` with the spawn start method (scripts that call
        this need an ``if __name__ == "__main__":`` guard); a run whose worker process dies
        (segfault, OOM kill) is recorded as failed and the sweep goes on. "serial": in this
        process, in order. "dask": ``dask.distributed``: ``scheduler`` (an address such as
        ``"tcp://host:8786"`` or a ``distributed.Client``) when given, else a
        ``LocalCluster(n_workers=workers, threads_per_worker=1, processes=True)``.
    workers : int, optional
        Parallel runs for "local" and the LocalCluster; default ``min(2, os.cpu_count())``.
        Ignored by "serial" and by a given scheduler.
    progress : bool
        Show a tqdm bar with the ok/failed counts (on stderr).
    run_fn : callable or "module:function", optional
        Overrides the config's ``run``; the caller's choice, so trusted. For "local" it
        must be picklable (a module-level function).
    allow_run : "module:function" strings
        Functions the config's ``run`` may name besides the runners of :data:`RUNNERS`;
        any other ``run`` is a ValueError before anything is imported.

    A run that raises is recorded as failed and the sweep goes on. Interrupting the sweep
    (Ctrl-C, SIGTERM, kill) keeps every record written so far; rerun with ``resume=True``.
    Non-finite floats in a record are written, and returned, as ``None``.
    """
    t0 = time.perf_counter()
    cfg = _as_config(config)
    runs = expand_config(cfg)
    name = cfg.get("name", "sweep")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 1
    ):
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    if scheduler is not None and backend != "dask":
        raise ValueError(f"scheduler is only used by backend 'dask', not {backend!r}")
    workers = workers or min(2, os.cpu_count() or 1)

    if run_fn is None:
        if cfg.get("run") is None:
            raise ValueError(
                f"config key 'run' is missing: name the run function (a runner of "
                f"{', '.join(RUNNERS)}, or an allowed 'module:function'), or pass run_fn"
            )
        spec = cfg["run"]
        if isinstance(allow_run, str):
            allow_run = [allow_run]
        fn: str | Callable = _trusted_target(spec, allow_run, "config key 'run'")
        func = _import_target(fn, "run")
    elif isinstance(run_fn, str):
        _check_run_spec(run_fn, "run_fn")
        spec = run_fn
        fn = _target_of(run_fn)
        func = _import_target(fn, "run_fn")
    elif callable(run_fn):
        func = fn = run_fn
        spec = _spec_of(run_fn)
        if backend == "local":
            try:
                pickle.dumps(run_fn)
            except Exception as exc:
                raise ValueError(
                    f"run_fn {spec} cannot be pickled for backend 'local': use a module-level "
                    "function, a 'module:function' string, or backend 'serial'/'dask'"
                ) from exc
    else:
        raise ValueError(f"run_fn must be a callable or 'module:function', got {run_fn!r}")
    _check_signature(func, runs, spec)
    as_run = _config_as_run(cfg, spec)
    if not isinstance(force, bool):
        raise TypeError(f"force must be a bool, got {type(force).__name__} {force!r}")
    _check_foreign_out(Path(out), runs, as_run, force)

    out = _out_dir(out)
    rec_path = out / RECORDS_FILE
    with _locked(out):
        existing: list[dict] = []
        if rec_path.exists() and rec_path.read_bytes().strip():
            if force and not resume:  # start over, the old records kept aside
                rec_path.replace(_backup_path(rec_path, "old"))
            elif not resume:
                raise ValueError(
                    f"{str(rec_path)!r} already holds records: pass resume=True (--resume) to "
                    "run only the missing runs, force=True (--force) to start over, or "
                    "choose another output directory"
                )
            else:
                existing = _of_config(rec_path, _repaired_records(rec_path), runs)
        cfg_path = out / CONFIG_FILE
        if resume and cfg_path.is_file():
            with contextlib.suppress(yaml.YAMLError):
                old = yaml.safe_load(cfg_path.read_text()) or {}
                if isinstance(old, dict) and not _same_runner(old.get("run"), spec):
                    warnings.warn(
                        f"resuming {str(out)!r}: its runs used run={old.get('run')!r}, this "
                        f"sweep uses {spec!r}; runs already ok are not run again",
                        stacklevel=2,
                    )
        _atomic_write(cfg_path, yaml.safe_dump(as_run, sort_keys=False))

        latest = {r["run_id"]: r for r in _latest(existing)}
        done = {rid for rid, r in latest.items() if r["status"] == "ok"}
        todo = [r for r in runs if r["run_id"] not in done]
        n_skipped = len(runs) - len(todo)

        from tqdm import tqdm

        counts = {"ok": sum(r["run_id"] in done for r in runs), "failed": 0}
        bar = tqdm(
            total=len(runs),
            initial=n_skipped,
            desc=name,
            unit="run",
            disable=not progress,
            dynamic_ncols=True,
        )
        bar.set_postfix(counts, refresh=False)
        writer = _RecordWriter(rec_path)

        def emit(rec: dict) -> None:
            rec = _finite(rec)
            writer.write(rec)
            latest[rec["run_id"]] = rec
            counts["ok" if rec["status"] == "ok" else "failed"] += 1
            bar.update(1)
            bar.set_postfix(counts, refresh=False)

        try:
            with _sigterm_interrupts():
                if backend == "serial":
                    for run in todo:
                        emit(_execute(fn, run, name))
                elif backend == "local" and todo:
                    _run_local(fn, todo, workers, name, emit)
                elif todo:
                    _run_dask(fn, todo, workers, scheduler, name, emit)
        finally:
            writer.close()
            bar.close()

        records = [latest[r["run_id"]] for r in runs if r["run_id"] in latest]
        _write_summary(out / SUMMARY_FILE, summary_table(records))
        _atomic_write(cfg_path, yaml.safe_dump(as_run, sort_keys=False))
    return SweepResult(
        name=name,
        out=out,
        records=records,
        n_run=len(todo),
        n_skipped=n_skipped,
        seconds=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------- CLI


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def format_table(rows: Sequence[Mapping], columns: Sequence[str] | None = None) -> str:
    """Rows as a fixed-width text table."""
    if not rows:
        return "(no rows)"
    cols = list(columns) if columns is not None else list(rows[0])
    cells = [[_fmt(r.get(c)) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def _summary_text(res: SweepResult, max_rows: int = 30, max_metrics: int = 6) -> str:
    lines = [
        f"sweep {res.name!r}: {len(res.records)} runs, {res.n_ok} ok, {res.n_failed} failed "
        f"({res.n_run} run in this call, {res.n_skipped} already done) in {res.seconds:.1f} s "
        f"-> {res.out}"
    ]
    ok = [r for r in res.records if r["status"] == "ok"]
    if ok:
        flat = [_flatten(r["params"]) for r in ok]
        keys = list(dict.fromkeys(k for p in flat for k in p))
        by = [k for k in keys if k != "seed" and len({_group_key(p.get(k)) for p in flat}) > 1]
        metrics = [
            m
            for m in dict.fromkeys(k for r in ok for k in r["metrics"])
            if all(_is_number(r["metrics"].get(m)) or r["metrics"].get(m) is None for r in ok)
        ][:max_metrics]
        if metrics:
            rows = aggregate(ok, by, metrics)
            single = all(row["n"] == 1 for row in rows)
            table = []
            for row in rows[:max_rows]:
                t = {b: row[b] for b in by}
                if not single:
                    t["n"] = row["n"]
                for m in metrics:
                    mean, std = row[m + "_mean"], row[m + "_std"]
                    t[m] = f"{mean:.4g}" if single else f"{mean:.4g} ± {std:.2g}"
                table.append(t)
            head = "results of the ok runs:" if single else "mean ± std over seeds (ok runs):"
            lines += ["", head, format_table(table)]
            if len(rows) > max_rows:
                lines.append(f"... {len(rows) - max_rows} more groups in {res.summary_path}")
    if res.failed:
        lines += ["", "failed runs:"]
        for r in res.failed[:10]:
            lines.append(f"  {r['run_id']}  {r['params']}  {r['error']}")
        if len(res.failed) > 10:
            lines.append(f"  ... {len(res.failed) - 10} more in {res.summary_path}")
    return "\n".join(lines)


def main_sweep(argv: list[str] | None = None, debug: bool = False) -> int:
    """``ergodic-dso sweep CONFIG --out DIR [...]``; returns 0 if every run is ok, 1 if some
    failed (or the sweep itself raised an unexpected error, one line on stderr), 2 for a bad
    config or arguments (one line on stderr, ``ergodic-dso sweep: error: ...``) and 130 when
    interrupted. ``debug`` (or ``--debug`` in ``argv``) lets the sweep's own errors propagate
    with their traceback instead (a failing run is recorded either way)."""
    p = OneLineParser(
        prog="ergodic-dso sweep",
        description="Run a batch of experiments from a YAML sweep config; every finished run "
        "is appended to OUT/records.jsonl, so an interrupted sweep can be resumed.",
    )
    p.add_argument("config", metavar="CONFIG", help="sweep config (YAML)")
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output directory; refused if it holds files but no sweep of this config, "
        "unless --force",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="run only the runs without an ok record in DIR (failed ones run again)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="write into a DIR that holds another run's outputs; without --resume, start "
        "over (the old records.jsonl is kept as records.jsonl.old)",
    )
    p.add_argument(
        "--allow-run",
        action="append",
        default=[],
        metavar="MODULE:FUNC",
        help="let the config's run name this function (besides the registered runners: "
        f"{', '.join(RUNNERS)}); may be repeated",
    )
    p.add_argument("--backend", choices=BACKENDS, default="local")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        metavar="N",
        help="parallel runs (default: min(2, cpu count))",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDR",
        help="dask scheduler address, e.g. tcp://host:8786 (backend dask)",
    )
    p.add_argument(
        "--plot",
        action="append",
        nargs="+",
        default=[],
        metavar="X:Y",
        help="after the sweep, plot metric Y against param X to DIR/Y_vs_X.png",
    )
    p.add_argument("--hue", default="strategy", help="param drawn as separate lines in plots")
    p.add_argument("--band", choices=("std", "minmax"), default="std")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--debug",
        action="store_true",
        help="on an error of the sweep itself, show the traceback instead of the one-line "
        "message",
    )
    try:
        args = p.parse_args(argv)
        plots = []
        for spec in itertools.chain.from_iterable(args.plot):
            parts = spec.split(":")
            if len(parts) != 2 or not all(parts):
                p.error(f"--plot takes X:Y (param:metric), got {spec!r}")
            plots.append(tuple(parts))
        if args.scheduler and args.backend != "dask":
            p.error("--scheduler needs --backend dask")
    except UsageError as exc:
        report(p.prog, str(exc))
        return EXIT_USAGE
    try:
        res = run_sweep(
            args.config,
            args.out,
            resume=args.resume,
            backend=args.backend,
            workers=args.workers,
            progress=not args.no_progress,
            scheduler=args.scheduler,
            allow_run=args.allow_run,
            force=args.force,
        )
    except (ValueError, FileNotFoundError, ImportError) as exc:
        if debug or args.debug:
            raise
        report(p.prog, str(exc))
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(
            f"\ninterrupted: the finished runs are in {args.out}/{RECORDS_FILE}; "
            "rerun with --resume to run the rest",
            file=sys.stderr,
        )
        return 130
    except Exception as exc:
        if debug or args.debug:
            raise
        report(p.prog, f"{type(exc).__name__}: {exc} (rerun with --debug for the traceback)")
        return EXIT_FAILED
    print(_summary_text(res))
    for x, y in plots:
        path = Path(args.out) / f"{y}_vs_{x}.png".replace("/", "_")
        try:
            plot_sweep(res.records, x=x, y=y, hue=args.hue, path=path, band=args.band)
        except ValueError as exc:
            print(f"plot {x}:{y}: {exc}", file=sys.stderr)
            continue
        print(f"plot: {path}")
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main_sweep())
