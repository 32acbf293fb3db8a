"""Shared pieces of the ``ergodic-dso`` commands: one-line errors, checked argument types and
output folders.

A command reports a bad argument or input file as one line on stderr,
``<prog>: error: <message>``, and exits with :data:`EXIT_USAGE`; a run whose every episode
failed exits with :data:`EXIT_FAILED`. With ``--debug`` the exception propagates instead
(the traceback is shown).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import NoReturn

__all__ = [
    "EXIT_FAILED",
    "EXIT_USAGE",
    "OneLineParser",
    "RunFailed",
    "UsageError",
    "check_out_dir",
    "failure_summary",
    "finite_float",
    "integer",
    "names",
    "report",
    "run_command",
]

#: Exit status of a run whose every episode failed.
EXIT_FAILED = 1
#: Exit status of a bad argument or input file (argparse's own).
EXIT_USAGE = 2


class UsageError(Exception):
    """A bad argument or input file; the message names the argument and what is allowed.
    ``prog`` is the command that found it, when known (argparse's subcommand parsers)."""

    def __init__(self, message: str, prog: str | None = None) -> None:
        super().__init__(message)
        self.prog = prog


class RunFailed(Exception):
    """The command ran but every episode failed; the message says why."""


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors raise :class:`UsageError` (reported as one line by
    :func:`run_command`) instead of printing the usage and exiting."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see {self.prog} --help)", prog=self.prog)


def report(prog: str, message: str, kind: str = "error") -> None:
    """Print ``<prog>: <kind>: <message>`` as one line on stderr."""
    text = " ".join(str(message).split("\n"))
    print(f"{prog}: {kind}: {text}", file=sys.stderr, flush=True)


def run_command(prog: str, body: Callable[[], int], debug: bool = False) -> int:
    """Run ``body`` and turn its errors into one stderr line and an exit status.

    :class:`UsageError` gives :data:`EXIT_USAGE`, :class:`RunFailed` :data:`EXIT_FAILED`, any
    other exception :data:`EXIT_FAILED` with its type named. With ``debug`` every exception
    propagates.
    """
    try:
        return body()
    except UsageError as exc:
        if debug:
            raise
        report(exc.prog or prog, str(exc))
        return EXIT_USAGE
    except RunFailed as exc:
        if debug:
            raise
        report(prog, str(exc))
        return EXIT_FAILED
    except Exception as exc:
        if debug:
            raise
        report(prog, f"{type(exc).__name__}: {exc} (rerun with --debug for the traceback)")
        return EXIT_FAILED


# --------------------------------------------------------------------------- argument types
def integer(minimum: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer ``>= minimum``."""
    what = {0: "a non-negative integer", 1: "a positive integer"}.get(
        minimum, f"an integer >= {minimum}"
    )

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = what
    return parse


def finite_float(minimum: float | None = None, *, strict: bool = True) -> Callable[[str], float]:
    """An argparse ``type``: a finite number, ``> minimum`` (``>= minimum`` unless
    ``strict``) when ``minimum`` is given."""
    if minimum is None:
        what = "a finite number"
    elif minimum == 0:
        what = "a positive finite number" if strict else "a non-negative finite number"
    else:
        what = f"a finite number {'>' if strict else '>='} {minimum:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        below = minimum is not None and (value <= minimum if strict else value < minimum)
        if not math.isfinite(value) or below:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = what
    return parse


def names(option: str, text: str, valid: Iterable[str]) -> list[str]:
    """The comma-separated names of ``text``, each one of ``valid``, at least one."""
    valid = list(valid)
    chosen = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in chosen if s not in valid]
    if unknown:
        raise UsageError(
            f"argument {option}: unknown {', '.join(map(repr, unknown))}; "
            f"choose from {','.join(valid)}"
        )
    if not chosen:
        raise UsageError(f"argument {option}: no name given; choose from {','.join(valid)}")
    return chosen


# --------------------------------------------------------------------------- output folder
def check_out_dir(out: str | os.PathLike[str], outputs: Sequence[str], force: bool) -> Path:
    """Check that the command may write its ``outputs`` (names inside the folder) to ``out``.

    ``out`` must be a folder or creatable as one (its nearest existing parent a writable
    folder); a folder that already holds one of ``outputs`` is another run's and is refused
    unless ``force``. Nothing is created.
    """
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"argument --out: {path} exists and is not a folder")
    if path.is_dir():
        taken = [name for name in outputs if (path / name).exists()]
        if taken and not force:
            raise UsageError(
                f"argument --out: {path} holds the outputs of another run "
                f"({', '.join(taken)}); choose a new folder or pass --force to overwrite them"
            )
        parent = path
    else:
        parent = path.absolute().parent
        while not parent.exists():
            parent = parent.parent
        if not parent.is_dir():
            raise UsageError(f"argument --out: cannot create {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"argument --out: cannot write to {parent} (permission denied)")
    return path


# --------------------------------------------------------------------------- failures
def failure_summary(errors: Sequence[str], limit: int = 3) -> str:
    """The distinct error messages of failed runs (their first lines: a recorded traceback
    is left out), most frequent first, with their counts:
    ``"3 x ValueError: ...; 1 x ImportError: ..."`` (at most ``limit`` of them)."""
    counts = Counter((str(e).strip().splitlines() or [""])[0] for e in errors)
    parts = [f"{n} x {msg}" for msg, n in counts.most_common(limit)]
    if len(counts) > limit:
        parts.append(f"{len(counts) - limit} other errors")
    return "; ".join(parts)
