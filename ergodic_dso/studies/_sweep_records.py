"""Sweep records: the append-only records file (its scan, repair and latest record per run),
the summary table and aggregates of :mod:`ergodic_dso.studies.sweep`, and
:class:`SweepResult`."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ergodic_dso.studies._sweep_config import canonical_json

RECORDS_FILE = "records.jsonl"
SUMMARY_FILE = "summary.csv"
CONFIG_FILE = "config.yaml"
LOCK_FILE = ".sweep.lock"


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
