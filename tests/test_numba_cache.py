"""The guard against numba caches that compiled in another module's old code
(:mod:`ergodic_dso._numba_cache`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ergodic_dso._numba_cache import drop_stale


def _layout(tmp_path: Path) -> tuple[Path, Path, Path]:
    kern = tmp_path / "kern.py"
    dep = tmp_path / "helpers.py"
    kern.write_text("# kernels\n")
    dep.write_text("C = 1.0\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    return kern, dep, cache


def _cache_files(cache: Path, stem: str) -> list[Path]:
    files = [cache / f"{stem}.f-10.py311.nbi", cache / f"{stem}.f-10.py311.nbc"]
    for f in files:
        f.write_bytes(b"machine code")
    return files


def test_caches_are_dropped_when_a_dependency_changes(tmp_path):
    kern, dep, cache = _layout(tmp_path)
    # the first check records the digest (a cache of unknown provenance is dropped)
    files = _cache_files(cache, "kern")
    assert drop_stale(str(kern), [str(dep)]) and not any(f.exists() for f in files)
    # unchanged dependencies: numba's own files stay
    files = _cache_files(cache, "kern")
    other = _cache_files(cache, "other")
    assert not drop_stale(str(kern), [str(dep)])
    assert all(f.exists() for f in files)
    # a changed dependency (same size, other bytes): the module's files go, nobody else's
    dep.write_text("C = 2.0\n")
    assert drop_stale(str(kern), [str(dep)])
    assert not any(f.exists() for f in files) and all(f.exists() for f in other)
    assert not drop_stale(str(kern), [str(dep)])


def test_a_missing_or_unwritable_cache_is_left_alone(tmp_path):
    kern, dep, cache = _layout(tmp_path)
    assert not drop_stale(str(kern), [str(tmp_path / "missing.py")])  # unreadable: nothing
    assert not (cache / "kern.deps.sha256").exists()
    # a __pycache__ that cannot hold files (here: a file in its place) is an OSError, ignored
    cache.rmdir()
    cache.write_text("not a directory")
    assert not drop_stale(str(kern), [str(dep)])
    assert cache.read_text() == "not a directory"


def test_the_wall_kernels_guard_their_dependencies():
    """The compiled evaluation records the digest of the wall masses it compiles in."""
    pytest.importorskip("numba")
    import ergodic_dso.problem._fused2_numba as fused

    stamp = Path(fused.__file__).parent / "__pycache__" / "_fused2_numba.deps.sha256"
    assert stamp.is_file() and len(stamp.read_text().strip()) == 64
