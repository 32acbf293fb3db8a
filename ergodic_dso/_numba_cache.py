"""Numba's on-disk caches of kernels that compile in code from other modules.

numba's ``cache=True`` keeps a function's machine code next to its source
(``__pycache__/<module>.<function>-<line>.py<ver>.nbi`` and ``.nbc``) and reuses it while the
*defining* file's time stamp and size are unchanged. A kernel that calls an ``@njit`` helper
of another module, or reads another module's constants, compiles them into its own code; when
only that other file changes (an edit, a ``git checkout``), numba loads the old machine code
and the kernel computes what the old helper did, silently.

:func:`drop_stale` guards against that: a kernel module calls it at import with the files it
compiles in, and the module's cache files are deleted when the SHA-256 of those files differs
from the one recorded when the cache was last checked (``__pycache__/<module>.deps.sha256``),
so numba compiles afresh. Caches that numba keeps elsewhere (``NUMBA_CACHE_DIR``, or the
user-wide directory it falls back to where ``__pycache__`` is not writable) are not
touched; a read-only install, whose files do not change, has nothing to guard.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

__all__ = ["drop_stale"]


def _digest(files: Sequence[Path]) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def drop_stale(module_file: str, depends_on: Sequence[str]) -> bool:
    """Delete the numba cache files of the module at ``module_file`` when a file in
    ``depends_on`` (paths of the modules whose helpers and constants its kernels compile in)
    changed since the last call; record the new digest. Returns whether files were deleted.
    Errors of the file system (a read-only ``__pycache__``) are ignored: the guard then does
    nothing."""
    src = Path(module_file)
    pycache = src.parent / "__pycache__"
    try:
        digest = _digest([Path(p) for p in depends_on])
        stamp = pycache / f"{src.stem}.deps.sha256"
        if stamp.is_file() and stamp.read_text().strip() == digest:
            return False
        dropped = False
        if pycache.is_dir():
            for f in [*pycache.glob(f"{src.stem}.*.nbi"), *pycache.glob(f"{src.stem}.*.nbc")]:
                f.unlink(missing_ok=True)
                dropped = True
        pycache.mkdir(exist_ok=True)
        stamp.write_text(digest + "\n")
        return dropped
    except OSError:
        return False
