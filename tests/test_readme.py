"""The README's opening example runs as written (the first ``python`` block)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_example_runs(capsys):
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README.md has no python example"
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)
    result = scope["result"]
    assert result.converged, result
    assert result.max_violation <= 1e-4  # solve()'s default tol
    out = capsys.readouterr().out
    assert "SolveResult(status='converged'" in out
    # the motion part: a start per passing side, each solved to a feasible motion
    names = [st.name for st in scope["starts"]]
    assert names == ["right", "left", "yield"]
    for plan in scope["plans"]:
        assert plan.max_violation <= 1e-4, plan
