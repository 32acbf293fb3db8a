"""The package's layering, read from the source with ``ast``, and the old import paths.

Layer order (imports go downward only; same-layer imports are fine):

    kernels -> ergodic_dso._validation/_compat/_numba_cache -> distributions -> measures
    -> problem -> solvers -> navigation -> studies

Every import of every module of ``ergodic_dso/`` and ``kernels/`` counts: module-level and
function-level, ``import x``, ``from x import y`` and relative imports (resolved against the
importing module's package). ``from P import X`` is an import of the module ``P.X`` when that
module exists, of ``P`` otherwise. Checked:

* (a) no import goes upward, and nothing imports the public face ``ergodic_dso`` (its
  ``__init__.py``); the face itself and the old-path shims are exempt as importers;
* (b) no ``from M import _name`` with ``M`` another module that is not an ``_``-module (a
  module whose own name starts with ``_``): shared internals live in ``_``-modules;
* (c) nothing inside the package imports an old-path shim (``ergodic_dso/<name>.py`` calling
  ``moved(...)``).
"""

from __future__ import annotations

import ast
import importlib
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ergodic_dso", "kernels")
FACE = "ergodic_dso"

# The layers, lowest first; a module belongs to the layer of its longest matching prefix.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("kernels",),
    ("ergodic_dso._validation", "ergodic_dso._compat", "ergodic_dso._numba_cache"),
    ("ergodic_dso.distributions",),
    ("ergodic_dso.measures",),
    ("ergodic_dso.problem",),
    ("ergodic_dso.solvers",),
    ("ergodic_dso.navigation",),
    ("ergodic_dso.studies",),
)

# Imports that break a rule and must stay, as (importing module, imported module or
# "module:name") -> why. Keep it empty: an entry is a debt to pay, with its reason.
ALLOWED: dict[tuple[str, str], str] = {}


class Import(NamedTuple):
    """One imported module (and, for ``from M import name``, the name) of one module."""

    importer: str  # dotted name of the importing module
    path: Path  # its file
    line: int  # line of the import statement
    target: str  # dotted name of the imported module
    name: str | None  # the name taken from ``target`` (``from target import name``), if any


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    """Every module of the checked packages: dotted name -> file."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            if "__pycache__" not in path.parts:
                out[_module_name(path)] = path
    return out


SOURCES = _sources()


def _trees() -> dict[str, ast.Module]:
    return {name: ast.parse(path.read_text(), str(path)) for name, path in SOURCES.items()}


TREES = _trees()


def _shim_target(tree: ast.Module) -> str | None:
    """The new path of an old-path shim (the string in its ``moved(__name__, "...")`` call)."""
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id == "moved"
            and len(node.args) == 2
            and isinstance(node.args[1], ast.Constant)
        ):
            return node.args[1].value
    return None


# Old-path shims: ``ergodic_dso/<name>.py`` files that call ``moved``, old path -> new path.
SHIMS: dict[str, str] = {
    name: target
    for name, tree in TREES.items()
    if name.count(".") == 1
    and name.startswith(FACE + ".")
    and (target := _shim_target(tree)) is not None
}


def _package_of(module: str) -> str:
    """The package against which ``module``'s relative imports resolve."""
    return module if SOURCES[module].name == "__init__.py" else module.rpartition(".")[0]


def _imports(module: str) -> list[Import]:
    """Every import of ``module`` of a module of the checked packages, in source order."""
    path, out = SOURCES[module], []
    for node in ast.walk(TREES[module]):
        if isinstance(node, ast.Import):
            for alias in node.names:
                out.append(Import(module, path, node.lineno, alias.name, None))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _package_of(module).split(".")
                base = base[: len(base) - (node.level - 1)]
                if node.module:
                    base.append(node.module)
                source = ".".join(base)
            else:
                source = node.module or ""
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                if sub in SOURCES:  # ``from P import X`` with X a module: an import of P.X
                    out.append(Import(module, path, node.lineno, sub, None))
                else:
                    out.append(Import(module, path, node.lineno, source, alias.name))
    out = [i for i in out if i.target.split(".")[0] in PACKAGES]
    return sorted(out, key=lambda i: i.line)


def _layer(module: str) -> int | None:
    best, best_len = None, -1
    for level, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = level, len(prefix)
    return best


def _is_private_name(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _is_underscore_module(module: str) -> bool:
    return module.rpartition(".")[2].startswith("_")


def _where(imp: Import) -> str:
    return f"{imp.path.relative_to(ROOT)}:{imp.line}"


def _violations() -> list[str]:
    """One line per broken rule: ``file:line: what``."""
    out = []
    for module in SOURCES:
        exempt = module == FACE or module in SHIMS
        own = _layer(module)
        if own is None and not exempt:
            out.append(f"{SOURCES[module].relative_to(ROOT)}:1: {module} is in no layer")
        for imp in _imports(module):
            key = (imp.target, f"{imp.target}:{imp.name}")
            if any((module, k) in ALLOWED for k in key):
                continue
            if (
                imp.name is not None
                and _is_private_name(imp.name)
                and imp.target != module
                and not _is_underscore_module(imp.target)
            ):
                out.append(
                    f"{_where(imp)}: (b) private name {imp.name} from {imp.target}, "
                    "which is not an _-module"
                )
            if exempt:
                continue
            if imp.target in SHIMS:
                out.append(f"{_where(imp)}: (c) deprecated path {imp.target}")
            elif imp.target == FACE:
                what = f"{FACE}.{imp.name}" if imp.name else FACE
                out.append(f"{_where(imp)}: (a) the public face ({what})")
            elif imp.target not in SOURCES:
                out.append(f"{_where(imp)}: {imp.target} is not a module of the package")
            elif own is not None:
                target_layer = _layer(imp.target)
                if target_layer is None:
                    out.append(f"{_where(imp)}: {imp.target} is in no layer")
                elif target_layer > own:
                    out.append(f"{_where(imp)}: (a) upward import of {imp.target}")
    return out


def test_imports_follow_the_layers():
    found = _violations()
    assert not found, "imports that break the layering:\n" + "\n".join(found)


def test_the_checker_reads_every_module():
    # the packages' sources, their layers and the shims, as the checker sees them
    assert {"ergodic_dso", "kernels", "ergodic_dso.measures._gauss2"} <= set(SOURCES)
    assert all(_layer(m) is not None for m in SOURCES if m != FACE and m not in SHIMS)
    assert SHIMS["ergodic_dso.solver"] == "ergodic_dso.solvers"
    imports = _imports("ergodic_dso.measures.walls")
    assert ("ergodic_dso.measures._gauss2", "chol2") in {(i.target, i.name) for i in imports}


def test_the_checker_resolves_and_flags(tmp_path):
    # a relative import, ``from P import module``, a private name and an upward import
    src = (
        "from . import _boxes\n"
        "from .divergences import _same_support\n"
        "def f():\n"
        "    from ergodic_dso.problem import coupling\n"
        "    from ergodic_dso import safety, kl\n"
    )
    name = "ergodic_dso.measures.probe"
    SOURCES[name], TREES[name] = tmp_path / "probe.py", ast.parse(src)
    try:
        got = {(i.line, i.target, i.name) for i in _imports(name)}
        assert got == {
            (1, "ergodic_dso.measures._boxes", None),
            (2, "ergodic_dso.measures.divergences", "_same_support"),
            (4, "ergodic_dso.problem.coupling", None),
            (5, "ergodic_dso.safety", None),
            (5, "ergodic_dso", "kl"),
        }
        SOURCES[name] = ROOT / "ergodic_dso" / "measures" / "probe.py"
        flagged = [v for v in _violations() if "probe.py" in v]
        assert [v.split(": ", 1)[1].split(" ")[0] for v in flagged] == ["(b)", "(a)", "(c)", "(a)"]
    finally:
        del SOURCES[name], TREES[name]


# -- the old import paths --------------------------------------------------------------------


@pytest.mark.parametrize("old", sorted(SHIMS))
def test_old_path_warns_and_is_the_new_module(old, monkeypatch):
    new = SHIMS[old]
    monkeypatch.delitem(sys.modules, old, raising=False)
    with pytest.warns(DeprecationWarning, match=new.replace(".", r"\.")):
        module = importlib.import_module(old)
    target = importlib.import_module(new)
    assert module is target
    for name in getattr(target, "__all__", ()):
        assert getattr(module, name) is getattr(target, name)


_DIST = "ergodic_dso.distributions"
_MEAS = "ergodic_dso.measures"

# The public names of the modules that were split, and the modules they live in now.
_PREFERENCES = {
    "Components": f"{_DIST}.components",
    "log_cross_kernel": f"{_DIST}.components",
    "Preference": f"{_DIST}.base",
    "flexibility": f"{_DIST}.base",
    "GaussianPreference": f"{_DIST}.gaussian",
    "GaussianMixturePreference": f"{_DIST}.mixture",
    "ParticlePreference": f"{_DIST}.particles",
    "PRIOR_BANDWIDTH_FRACTION": f"{_DIST}.particles",
    "gaussian_process_noise": f"{_DIST}.priors",
    "straight_line_intent": f"{_DIST}.priors",
}
_SAFETY = {
    "ball_volume": f"{_MEAS}.overlaps",
    "log_overlap": f"{_MEAS}.overlaps",
    "overlap": f"{_MEAS}.overlaps",
    "overlap_to_probability": f"{_MEAS}.overlaps",
    "probability_to_overlap": f"{_MEAS}.overlaps",
    "Walls": f"{_MEAS}.walls",
    "wall_mass": f"{_MEAS}.walls",
}
@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@pytest.mark.parametrize(
    "path, names",
    [
        ("ergodic_dso.preferences", _PREFERENCES),
        (_DIST, _PREFERENCES),
        ("ergodic_dso.safety", _SAFETY),
        (_MEAS, _SAFETY),
    ],
)
def test_split_modules_keep_their_names(path, names):
    module = importlib.import_module(path)
    for name, home in names.items():
        assert getattr(module, name) is getattr(importlib.import_module(home), name), name
