"""Deprecated path of :mod:`ergodic_dso.studies.cli` (kept for one release)."""

if __name__ == "__main__":
    from ergodic_dso.studies.cli import main

    raise SystemExit(main())
else:
    from ergodic_dso._compat import moved

    moved(__name__, "ergodic_dso.studies.cli")
