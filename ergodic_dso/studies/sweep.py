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
    order: grid                                 # or "seeds": the seeds outermost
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

The module is in four files: this one runs sweeps (one run, the pool and Dask backends,
:func:`run_sweep`, the command line); ``_sweep_config.py`` reads and expands configs and
resolves run functions; ``_sweep_records.py`` keeps the records and builds the tables;
``_sweep_plots.py`` draws :func:`plot_sweep`. Every name is importable from here.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import json
import multiprocessing
import os
import pickle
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
from typing import Any

import numpy as np
import yaml

from ergodic_dso.studies._cli import EXIT_FAILED, EXIT_USAGE, OneLineParser, UsageError, report
from ergodic_dso.studies._sweep_config import (  # noqa: F401 (also names of this module)
    _ID_LEN,
    _MOVED_MODULES,
    CONFIG_KEYS,
    ORDERS,
    RUNNERS,
    _as_config,
    _check_run_spec,
    _check_signature,
    _import_target,
    _leaf_paths,
    _merge_at,
    _merged,
    _overlaps,
    _plain,
    _same_runner,
    _seed_list,
    _spec_of,
    _split_key,
    _target_of,
    _trusted_target,
    canonical_json,
    expand_config,
    load_config,
    resolve_run_fn,
    run_id_of,
)
from ergodic_dso.studies._sweep_plots import (  # noqa: F401 (also names of this module)
    plot_sweep,
)
from ergodic_dso.studies._sweep_records import (  # noqa: F401 (also names of this module)
    CONFIG_FILE,
    LOCK_FILE,
    RECORDS_FILE,
    SUMMARY_FILE,
    SweepResult,
    _as_records,
    _atomic_write,
    _backup_path,
    _cell,
    _columns,
    _finite,
    _flatten,
    _group_key,
    _is_number,
    _latest,
    _line_list,
    _of_config,
    _read_records,
    _RecordWriter,
    _repaired_records,
    _Scan,
    _scan_records,
    _sort_key,
    _warn_invalid,
    _why_not_record,
    _write_summary,
    aggregate,
    load_records,
    summary_table,
)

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

#: Names accepted by ``run_sweep(backend=...)``.
BACKENDS = ("local", "serial", "dask")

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


# --------------------------------------------------------------------------- running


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
