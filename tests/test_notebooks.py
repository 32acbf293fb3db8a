"""Every notebook (a jupytext percent-format ``notebooks/*.py``) executes without error.

Each is converted to a notebook with jupytext and run by nbclient in a fresh kernel of
*this* interpreter (a kernelspec written to a temporary ``JUPYTER_PATH``, so an installed
``python3`` spec pointing at another Python cannot shadow it), in a temporary working
directory, with ``ERGODIC_DSO_SMALL=1`` (tiny settings).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
kernelspec = pytest.importorskip("ipykernel.kernelspec")

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("[0-9]*.py"))
KERNEL = "ergodic-dso-test"
CELL_TIMEOUT = 600  # s; each notebook takes well under a minute with SMALL on a laptop


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory):
    """A JUPYTER_PATH holding a kernelspec that starts this interpreter."""
    root = tmp_path_factory.mktemp("jupyter")
    kernelspec.write_kernel_spec(path=str(root / "kernels" / KERNEL))
    return root


def test_notebooks_found():
    names = [p.name for p in NOTEBOOKS]
    assert names == [
        "01_preferences_and_overlap.py",
        "02_bottleneck_case_study.py",
        "03_particles_and_multimodal_priors.py",
        "04_reading_a_sweep.py",
    ]


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_executes(path, kernel_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("JUPYTER_PATH", str(kernel_dir))
    monkeypatch.setenv("ERGODIC_DSO_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv("PYTHONWARNINGS", "ignore::DeprecationWarning")
    nb = jupytext.read(path)
    client = nbclient.NotebookClient(
        nb,
        timeout=CELL_TIMEOUT,
        kernel_name=KERNEL,
        resources={"metadata": {"path": str(tmp_path)}},
    )
    t0 = time.perf_counter()
    client.execute()
    seconds = time.perf_counter() - t0
    errors = [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.get("output_type") == "error"
    ]
    assert not errors, errors
    images = sum(
        "image/png" in o.get("data", {})
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
    )
    assert images >= 2, f"{path.name} drew {images} figures"
    print(f"{path.name}: {seconds:.1f} s with {sys.executable}")
