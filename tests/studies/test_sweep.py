"""Batch-experiment runner: config expansion, records, resume after a kill, backends, plots."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

import ergodic_dso
from ergodic_dso.studies import sweep
from ergodic_dso.studies.sweep import (
    aggregate,
    expand_config,
    load_records,
    main_sweep,
    plot_sweep,
    run_sweep,
    summary_table,
)

TOY = "ergodic_dso.studies.sweep:_toy_run"


def toy_config(**extra) -> dict:
    cfg = {"name": "toy", "run": TOY, "grid": {"x": [0.0, 1.0, 2.0]}, "seeds": [0, 1]}
    cfg.update(extra)
    return cfg


def by_id(records) -> dict:
    return {r["run_id"]: (r["status"], r["metrics"]) for r in records}


def raw_lines(out: Path) -> list[bytes]:
    return (out / "records.jsonl").read_bytes().split(b"\n")


def _exit_if_one(x: float, seed: int = 0) -> dict:
    """A run whose worker process dies (as in a segfault or an OOM kill) for x == 1."""
    if x == 1:
        os._exit(3)
    return {"y": x}


# --------------------------------------------------------------------------- expand_config


def test_expand_counts_grid_runs_seeds():
    cfg = {
        "run": TOY,
        "base": {"scene": "bottleneck", "steps": 60, "strategy": "dsc-gaussian"},
        "grid": {"door_width": [1.2, 1.8], "strategy": ["ptp", "tsc"]},
        "runs": [{"steps": 30}, {"steps": 60}, {"steps": 90, "scene": "corridor"}],
        "seeds": [0, 1, 2],
    }
    runs = expand_config(cfg)
    assert len(runs) == 3 * 2 * 2 * 3
    assert all(list(r)[0] == "run_id" for r in runs)
    assert len({r["run_id"] for r in runs}) == len(runs)
    combos = {(r["steps"], r["door_width"], r["strategy"], r["seed"]) for r in runs}
    assert len(combos) == len(runs)
    # grid overrides base; runs entries override base
    assert {r["strategy"] for r in runs} == {"ptp", "tsc"}
    assert {r["scene"] for r in runs if r["steps"] == 90} == {"corridor"}
    assert {r["scene"] for r in runs if r["steps"] != 90} == {"bottleneck"}
    # order: runs entry, then grid (last key fastest), then seed
    assert [(r["door_width"], r["strategy"], r["seed"]) for r in runs[:4]] == [
        (1.2, "ptp", 0), (1.2, "ptp", 1), (1.2, "ptp", 2), (1.2, "tsc", 0),
    ]  # fmt: skip


def test_seeds_as_a_range():
    runs = expand_config({"run": TOY, "base": {"x": 1.0}, "seeds": {"range": [2, 5]}})
    assert [r["seed"] for r in runs] == [2, 3, 4]
    same = expand_config({"run": TOY, "base": {"x": 1.0}, "seeds": [2, 3, 4]})
    assert [r["run_id"] for r in runs] == [r["run_id"] for r in same]


def test_expand_without_grid_runs_or_seeds_is_one_run():
    (run,) = expand_config({"run": TOY, "base": {"x": 1.0}})
    assert run == {"run_id": run["run_id"], "x": 1.0}
    assert "seed" not in run


def test_nested_dotted_keys():
    cfg = {
        "run": TOY,
        "base": {"human": {"flexibility": 0.5, "speed": 1.2}, "solver.iters": 10},
        "grid": {"human.flexibility": [0.1, 0.3]},
        "runs": [{"solver": {"tol": 1e-6}}, {"solver.iters": 50}],
    }
    runs = expand_config(cfg)
    assert len(runs) == 4
    for r in runs:
        assert r["human"]["speed"] == 1.2  # the rest of the nested dict is kept
        assert r["human"]["flexibility"] in (0.1, 0.3)
        assert "human.flexibility" not in r
    assert runs[0]["solver"] == {"iters": 10, "tol": 1e-6}  # merged, not replaced
    assert runs[2]["solver"] == {"iters": 50}


def test_run_ids_are_stable_and_depend_only_on_params():
    cfg = toy_config(base={"scale": 2.0, "sleep": 0.0})
    ids = [r["run_id"] for r in expand_config(cfg)]
    assert ids == [r["run_id"] for r in expand_config(cfg)]
    # same params written in another key order and with another name: same ids
    reordered = {
        "seeds": [0, 1],
        "grid": {"x": [0.0, 1.0, 2.0]},
        "base": {"sleep": 0.0, "scale": 2.0},
        "run": "some.other:fn",
        "name": "other",
    }
    assert ids == [r["run_id"] for r in expand_config(reordered)]
    # ids are a hash of the canonical JSON, the same in any process
    assert ids[0] == sweep.run_id_of({"scale": 2.0, "sleep": 0.0, "x": 0.0, "seed": 0})
    assert all(len(i) == 10 and int(i, 16) >= 0 for i in ids)
    changed = [r["run_id"] for r in expand_config(toy_config(base={"scale": 3.0, "sleep": 0.0}))]
    assert not set(ids) & set(changed)


def test_config_from_yaml_file(tmp_path):
    path = tmp_path / "door_width.yaml"
    path.write_text(
        "run: ergodic_dso.studies.sweep:_toy_run\n"
        "grid:\n  x: [1.2, 1.8]\n  human.flexibility: [0.1, 0.3]\n"
        "seeds: [0, 1, 2]\n"
    )
    runs = expand_config(path)
    assert len(runs) == 12
    assert runs[0]["human"] == {"flexibility": 0.1}
    assert sweep.load_config(path)["name"] == "door_width"
    assert [r["run_id"] for r in expand_config(str(path))] == [r["run_id"] for r in runs]


@pytest.mark.parametrize(
    "cfg, match",
    [
        ({"run": TOY, "grid": {"x": [1]}, "seed": [0]}, r"unknown sweep config key.*'seed'"),
        ({"run": TOY, "grid": {"x": []}}, r"grid\.x is an empty list"),
        ({"run": TOY, "grid": {"x": 1.0}}, r"grid\.x must be a list"),
        ({"run": TOY, "grid": {"x": [1, 1]}}, r"grid\.x has duplicate values"),
        ({"run": TOY, "grid": [1, 2]}, r"'grid' must be a mapping"),
        ({"run": TOY, "base": [1]}, r"'base' must be a mapping"),
        ({"run": TOY, "runs": []}, r"'runs' is an empty list"),
        ({"run": TOY, "runs": [{"x": 1}, 3]}, r"runs\[1\] must be a mapping"),
        ({"run": TOY, "seeds": []}, r"'seeds' must be a non-empty list"),
        ({"run": TOY, "seeds": [0, 1.5]}, r"'seeds' must hold ints"),
        ({"run": TOY, "seeds": [0, 0]}, r"'seeds' has duplicates"),
        ({"run": TOY, "seeds": {"range": [3, 3]}}, r"'seeds': range must be \[start, stop\]"),
        ({"run": TOY, "seeds": {"range": [0, 2.5]}}, r"'seeds': range must be"),
        ({"run": TOY, "seeds": {"from": 0}}, r"'seeds' as a mapping must be"),
        ({"run": "no_colon", "base": {"x": 1}}, r"run must be a runner name .* or a 'module:"),
        ({"run": TOY, "name": ""}, r"'name' must be a non-empty string"),
        ({"run": TOY, "grid": {"seed": [0, 1]}, "seeds": [0]}, r"grid\.seed clashes"),
        ({"run": TOY, "runs": [{"seed": 3}], "seeds": [0]}, r"runs\[0\]\.seed clashes"),
        ({"run": TOY, "grid": {"x": [1]}, "runs": [{"x": 2}]}, r"grid\.x clashes with runs\[0\]"),
        ({"run": TOY, "grid": {"h": [{"a": 1}], "h.a": [1]}}, r"grid keys 'h' and 'h\.a'"),
        ({"run": TOY, "base": {"h": 1}, "grid": {"h.a": [1]}}, r"cannot set 'h\.a'"),
        ({"run": TOY, "grid": {"a..b": [1]}}, r"empty part"),
        ({"run": TOY, "runs": [{"x": 1}, {"x": 1}]}, r"duplicate run: runs\[1\]"),
        ({"run": TOY, "base": {"run_id": "a"}}, r"'run_id' is reserved"),
        ({"run": TOY, "base": {"x": float("nan")}}, r"base\.x is nan"),
        ({"run": TOY, "base": {"x": object()}}, r"base\.x is a object"),
    ],
)
def test_expand_validation_errors_name_the_key(cfg, match):
    with pytest.raises(ValueError, match=match):
        expand_config(cfg)


def test_run_function_is_checked_before_anything_runs(tmp_path):
    with pytest.raises(ValueError, match=r"run: cannot import module 'no_such_module_xyz'"):
        run_sweep(
            {"run": "no_such_module_xyz:f"}, tmp_path / "a", backend="serial",
            allow_run=["no_such_module_xyz:f"],
        )  # fmt: skip
    with pytest.raises(ValueError, match=r"run: module 'ergodic_dso.studies.sweep' has no"):
        run_sweep(
            {"run": "ergodic_dso.studies.sweep:nope"}, tmp_path / "b", backend="serial",
            allow_run=["ergodic_dso.studies.sweep:nope"],
        )  # fmt: skip
    with pytest.raises(ValueError, match=r"config key 'run' is missing"):
        run_sweep({"base": {"x": 1}}, tmp_path / "c", backend="serial")
    # a typo in a grid key fails up front, not as N failed runs
    with pytest.raises(ValueError, match=r"param\(s\) \['xx'\] are not arguments of .*_toy_run"):
        run_sweep({"run": TOY, "grid": {"xx": [1]}}, tmp_path / "d", backend="serial")
    with pytest.raises(ValueError, match=r"cannot be pickled for backend 'local'"):
        run_sweep({"base": {"x": 1}}, tmp_path / "e", run_fn=lambda x: {"y": x})
    with pytest.raises(ValueError, match=r"backend must be one of"):
        run_sweep(toy_config(), tmp_path / "f", backend="ray")
    assert not (tmp_path / "d" / "records.jsonl").exists()


# --------------------------------------------------------------------------- trusted runners

EVIL_RUNS = [
    "os:system",
    "subprocess:getoutput",
    "builtins:eval",
    "shutil:rmtree",
    "ergodic_dso.studies.sweep:run_sweep",  # a function of the package, but not a runner
    "ergodic_dso.experiments:os.system",  # a moved spelling does not trust the whole module
]


@pytest.mark.parametrize("spec", EVIL_RUNS)
def test_config_run_must_be_a_registered_runner(tmp_path, spec):
    target = tmp_path / "pwned"
    cfg = {"run": spec, "base": {"command": f"touch {target}"}}
    with pytest.raises(ValueError) as info:
        run_sweep(cfg, tmp_path / "out", backend="serial", progress=False)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"config key 'run': {spec!r} is not a registered runner")
    assert f"--allow-run {spec}" in msg and "allow_run=" in msg
    assert not target.exists()
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_refused_runner_is_not_even_imported(tmp_path, monkeypatch, capsys):
    marker = tmp_path / "imported"
    (tmp_path / "sweep_evil_mod.py").write_text(
        f"open({str(marker)!r}, 'w').close()\n\ndef f(x):\n    return {{'y': x}}\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text(yaml.safe_dump({"run": "sweep_evil_mod:f", "grid": {"x": [1, 2]}}))
    argv = [str(cfg_path), "--out", str(tmp_path / "out"), "--backend", "serial", "--no-progress"]
    assert main_sweep(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(
        "ergodic-dso sweep: error: config key 'run': 'sweep_evil_mod:f'"
    )
    assert not marker.exists() and "sweep_evil_mod" not in sys.modules
    # named on the command line, it runs
    assert main_sweep([*argv, "--allow-run", "sweep_evil_mod:f"]) == 0
    assert marker.exists()
    assert {r["metrics"]["y"] for r in load_records(tmp_path / "out")} == {1, 2}
    # and from Python
    res = run_sweep(
        {"run": "sweep_evil_mod:f", "base": {"x": 3}}, tmp_path / "py", backend="serial",
        progress=False, allow_run=["sweep_evil_mod:f"],
    )  # fmt: skip
    assert res.records[0]["metrics"] == {"y": 3}


def test_registered_runner_spellings():
    episode = "ergodic_dso.studies.episodes:run_episode"
    for spec in ("episode", episode, "ergodic_dso.experiments:run_episode"):
        assert sweep._trusted_target(spec) == episode
    for spec in ("toy", TOY):
        assert sweep.resolve_run_fn(spec) is sweep._toy_run
    assert set(sweep.RUNNERS) == {"episode", "crowdnav", "recorded", "toy"}
    crowdnav = "ergodic_dso.studies.crowdnav:run_crowdnav_episode"
    assert sweep._trusted_target("crowdnav") == crowdnav
    recorded = "ergodic_dso.studies.recorded_protocol:run_recorded_episode"
    assert sweep._trusted_target("recorded") == recorded
    # every config of experiments/ names a registered runner, and expands
    for path in sorted(Path(__file__).resolve().parents[2].glob("experiments/*.yaml")):
        cfg = sweep.load_config(path)
        want = (crowdnav if path.stem.startswith("crowdnav") else
                recorded if path.stem.startswith("pedestrians") else episode)
        assert sweep._trusted_target(cfg["run"]) == want
        assert sweep.expand_config(cfg)
    with pytest.raises(ValueError, match=r"'os:system' is not a registered runner"):
        sweep.resolve_run_fn("os:system")
    assert sweep.resolve_run_fn("os:getcwd", allow_run=["os:getcwd"]) is os.getcwd


def test_resume_with_another_spelling_of_the_runner(tmp_path):
    run_sweep(toy_config(run="toy"), tmp_path, backend="serial", progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the same runner: no "its runs used run=" warning
        res = run_sweep(toy_config(), tmp_path, resume=True, backend="serial", progress=False)
    assert (res.n_run, res.n_skipped) == (0, 6)
    with pytest.warns(UserWarning, match=r"its runs used run='ergodic_dso.studies.sweep:_toy"):
        run_sweep(toy_config(), tmp_path, resume=True, backend="serial", progress=False,
                  run_fn=_non_finite)  # fmt: skip


def test_run_fn_from_python_is_trusted(tmp_path):
    # run_fn (a callable or a string) is the caller's choice; the config's run is then unused
    cfg = {"run": "os:system", "grid": {"x": [1.0, 2.0]}}
    res = run_sweep(cfg, tmp_path / "a", backend="serial", progress=False, run_fn=sweep._toy_run)
    assert res.ok and len(res.records) == 2
    res = run_sweep(cfg, tmp_path / "b", backend="serial", progress=False, run_fn=TOY)
    assert by_id(res.records) == by_id(load_records(tmp_path / "a"))


# --------------------------------------------------------------------------- records


def test_failing_run_is_recorded_and_the_others_finish(tmp_path):
    out = tmp_path / "out"
    res = run_sweep(toy_config(base={"fail_if": 1.0}), out, backend="serial", progress=False)
    assert (res.n_ok, res.n_failed, res.n_run, res.n_skipped) == (4, 2, 6, 0)
    assert not res.ok
    failed = res.failed
    assert {r["params"]["x"] for r in failed} == {1.0}
    for r in failed:
        assert r["error"] == "ValueError: toy run fails for x=1.0"
        assert "Traceback" in r["traceback"] and "_toy_run" in r["traceback"]
        assert r["metrics"] == {}
    ok = [r for r in res.records if r["status"] == "ok"]
    for r in ok:
        p = r["params"]
        noise = float(np.random.default_rng(p["seed"]).normal(0.0, 0.1))
        assert r["metrics"]["y"] == pytest.approx(p["x"] ** 2 + noise)
        assert r["error"] is None and r["traceback"] is None
    for r in res.records:
        assert r["version"] == ergodic_dso.__version__
        assert r["seconds"] >= 0 and r["timestamp"].endswith("+00:00")
        assert r["sweep"] == "toy"
    # the file holds exactly these records, and so does load_records
    assert by_id(load_records(out)) == by_id(res.records)
    assert len([ln for ln in raw_lines(out) if ln]) == 6
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["run"] == TOY and saved["grid"] == {"x": [0.0, 1.0, 2.0]}


def test_existing_records_need_resume(tmp_path):
    run_sweep(toy_config(), tmp_path, backend="serial", progress=False)
    with pytest.raises(ValueError, match=r"already holds records: pass resume=True \(--resume\)"):
        run_sweep(toy_config(), tmp_path, backend="serial", progress=False)
    res = run_sweep(toy_config(), tmp_path, resume=True, backend="serial", progress=False)
    assert (res.n_run, res.n_skipped, res.n_ok) == (0, 6, 6)


def _no_constants(token: str):
    raise AssertionError(f"records.jsonl holds the non-JSON token {token}")


def strict_lines(out: Path) -> list[dict]:
    """Every line of ``out/records.jsonl``, parsed as strict JSON (no NaN/Infinity)."""
    return [json.loads(ln, parse_constant=_no_constants) for ln in raw_lines(out) if ln]


def _non_finite(x: float, seed: int = 0) -> dict:
    inf = float("inf")
    return {"nan": float("nan"), "inf": inf, "neg": -inf, "list": [1.0, inf, [np.nan]],
            "np": np.float64("nan"), "y": x}  # fmt: skip


@pytest.mark.parametrize("backend", ["serial", "local"])
def test_records_are_strict_json(tmp_path, backend):
    cfg = {"grid": {"x": [0.5, 1.5]}}
    res = run_sweep(cfg, tmp_path, backend=backend, workers=2, progress=False, run_fn=_non_finite)
    want = {"nan": None, "inf": None, "neg": None, "list": [1.0, None, [None]], "np": None}
    lines = strict_lines(tmp_path)
    assert len(lines) == 2
    for rec in [*lines, *res.records, *load_records(tmp_path)]:
        assert rec["status"] == "ok"
        assert {k: v for k, v in rec["metrics"].items() if k != "y"} == want
    (row,) = aggregate(res.records, by=[], metrics=["nan", "y"])
    assert row["nan_n"] == 0 and row["y_mean"] == 1.0
    assert sweep._finite({"a": [float("nan"), {"b": -math.inf}], "c": "nan"}) == {
        "a": [None, {"b": None}], "c": "nan"}  # fmt: skip


def test_resume_repairs_a_truncated_last_line(tmp_path):
    full = run_sweep(toy_config(), tmp_path / "full", backend="serial", progress=False)
    lines = [ln for ln in raw_lines(tmp_path / "full") if ln]
    # an interrupted sweep: 2 records, then half of the third one, no newline
    part = tmp_path / "part"
    part.mkdir()
    original = b"\n".join(lines[:2]) + b"\n" + lines[2][:40]
    (part / "records.jsonl").write_bytes(original)
    with pytest.warns(RuntimeWarning, match=r"line 3 is not a complete record \(truncated"):
        assert len(load_records(part)) == 2
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = run_sweep(toy_config(), part, resume=True, backend="serial", progress=False)
    (warning,) = caught  # one warning, naming the backup
    assert re.search(r"dropped line 3 \(cut short by an interrupted write\); the original "
                     r"file is kept as .*records\.jsonl\.bak$", str(warning.message))  # fmt: skip
    assert (part / "records.jsonl.bak").read_bytes() == original
    assert (res.n_run, res.n_skipped) == (4, 2)
    after = raw_lines(part)
    assert after[:2] == lines[:2]  # what was written stays as it was
    assert len(strict_lines(part)) == 6  # the partial line is gone, every line is a record
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # repaired: no more warnings on load
        recs = load_records(part)
        again = run_sweep(toy_config(), part, resume=True, backend="serial", progress=False)
    assert by_id(recs) == by_id(full.records) == by_id(again.records)
    assert again.n_run == 0 and not (part / "records.jsonl.bak.1").exists()


BAD_LINES = [
    b"[1, 2]",
    b'"a string"',
    b"{not json",
    b'{"status": "ok", "params": {}, "metrics": {}}',
    b'{"run_id": 5, "status": "ok", "params": {}, "metrics": {}}',
    b'{"run_id": "%s", "status": "ok"}',
    b'{"run_id": "%s", "status": "ok", "metrics": {"y": 99}}',
    b'{"run_id": "%s", "status": "weird", "params": {}, "metrics": {}}',
    b'{"run_id": "%s", "status": "ok", "params": [], "metrics": {}}',
    b'{"run_id": "%s", "status": "ok", "params": {}, "metrics": null}',
]


@pytest.mark.parametrize("bad", BAD_LINES)
def test_resume_ignores_lines_that_are_not_records(tmp_path, bad):
    full = run_sweep(toy_config(), tmp_path, backend="serial", progress=False)
    rid = full.records[0]["run_id"]
    line = bad.replace(b"%s", rid.encode()) if b"%s" in bad else bad
    with open(tmp_path / "records.jsonl", "ab") as f:
        f.write(line + b"\n")  # e.g. a hand-appended line that would hide a real record
    with pytest.warns(RuntimeWarning, match=r"line 7 (is not a sweep record|\(not JSON\))"):
        res = run_sweep(toy_config(), tmp_path, resume=True, backend="serial", progress=False)
    assert (res.n_run, res.n_skipped) == (0, 6)
    assert by_id(res.records) == by_id(full.records)
    assert len(summary_table(res.records)) == 6


def test_resume_ignores_records_whose_params_are_not_the_config_runs(tmp_path):
    cfg = toy_config()
    full = run_sweep(cfg, tmp_path, backend="serial", progress=False)
    lines = strict_lines(tmp_path)
    forged = dict(lines[0], params={**lines[0]["params"], "x": 7.0})  # another run's params
    stranger = dict(lines[1], run_id="0123456789", params={"x": 9.0, "seed": 0})
    with open(tmp_path / "records.jsonl", "w") as f:
        for rec in [forged, *lines[1:], stranger]:
            f.write(json.dumps(rec) + "\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = run_sweep(cfg, tmp_path, resume=True, backend="serial", progress=False)
    text = [str(w.message) for w in caught]
    assert len(text) == 2
    assert re.search(rf"1 record\(s\) \(run_id {lines[0]['run_id']}\) have params that differ",
                     text[0])  # fmt: skip
    assert "records of 1 run(s) not in this config" in text[1]
    assert (res.n_run, res.n_skipped) == (1, 5)  # the forged run is run again
    assert by_id(res.records) == by_id(full.records)


def test_resume_reruns_failed_runs(tmp_path):
    calls = []

    def flaky(x: float, seed: int = 0) -> dict:
        calls.append(x)
        if x == 1.0 and calls.count(1.0) <= 2:
            raise RuntimeError("transient")
        return {"y": x}

    first = run_sweep(toy_config(), tmp_path, backend="serial", progress=False, run_fn=flaky)
    assert first.n_failed == 2
    res = run_sweep(
        toy_config(), tmp_path, resume=True, backend="serial", progress=False, run_fn=flaky
    )
    assert (res.n_run, res.n_skipped, res.n_ok, res.n_failed) == (2, 4, 6, 0)
    assert len(calls) == 8
    assert len(load_records(tmp_path, latest=False)) == 8  # the failures are kept in the file
    assert {r["status"] for r in load_records(tmp_path)} == {"ok"}


def _children(pid: int) -> list[int]:
    """The pids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        if int(text.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X")  # a zombie has ended


def _wait_gone(pids, seconds: float) -> list[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        left = [p for p in pids if _alive(p)]
        if not left:
            return []
        time.sleep(0.05)
    return [p for p in pids if _alive(p)]


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killed_sweep_leaves_no_workers_and_keeps_its_records(tmp_path, sig):
    cfg = toy_config(grid={"x": [float(i) for i in range(6)]}, base={"sleep": 0.3})
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "ergodic_dso.studies.sweep", str(tmp_path / "cfg.yaml"),
           "--out", str(out), "--backend", "local", "--workers", "2", "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            rec = out / "records.jsonl"
            if rec.exists() and rec.read_bytes().count(b"\n") >= 3:
                break
            assert proc.poll() is None, "the sweep ended before it could be killed"
            time.sleep(0.02)
        else:
            pytest.fail("no records were written within 60 s")
        children = _children(proc.pid)  # the 2 pool workers and the resource tracker
        assert proc.poll() is None, "the sweep finished before it could be killed"
        assert len(children) >= 2
        os.kill(proc.pid, sig)  # the main process only, not its process group
        proc.wait(timeout=30)
        left = _wait_gone(children, 5.0)
        assert not left, f"processes {left} outlived the sweep killed by {sig.name}"
    finally:
        if proc.poll() is None:
            proc.kill()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    err = proc.stderr.read().decode()
    proc.stderr.close()
    if sig == signal.SIGTERM:
        assert proc.returncode == 130 and "rerun with --resume" in err
    before = [ln for ln in raw_lines(out) if ln]
    kept = strict_lines(out)  # every record written before the kill parses
    assert 3 <= len(kept) < 12 and len(kept) == len(before)
    assert {r["status"] for r in kept} == {"ok"}
    assert not (out / "summary.csv").exists()

    res = run_sweep(cfg, out, resume=True, backend="serial", progress=False)
    assert res.n_skipped == len(kept) and res.n_run == 12 - len(kept)
    assert raw_lines(out)[: len(before)] == before
    all_lines = strict_lines(out)
    assert len(all_lines) == 12  # no run ran twice, none is lost
    assert sorted(r["run_id"] for r in all_lines) == sorted(r["run_id"] for r in expand_config(cfg))
    assert res.ok


def test_sigterm_interrupts_the_sweep_and_the_handler_is_restored(tmp_path):
    def terminated_at_two(x: float, seed: int = 0) -> dict:
        if x == 2.0:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises before this ends
        return {"y": x}

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"):
        run_sweep(toy_config(), tmp_path, backend="serial", progress=False,
                  run_fn=terminated_at_two)  # fmt: skip
    assert signal.getsignal(signal.SIGTERM) is before
    assert [r["params"]["x"] for r in strict_lines(tmp_path)] == [0.0, 0.0, 1.0, 1.0]


_WATCHED = """
import sys, time
from ergodic_dso.studies.sweep import _die_with_parent
sys.platform = "fallback"  # not linux: the polling thread watches the parent
_die_with_parent(int(sys.argv[1]), poll=0.05)
print("watching", flush=True)
time.sleep(60)
"""

_PARENT = """
import os, subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], str(os.getpid())])
print(child.pid, flush=True)
time.sleep(60)
"""


def test_worker_without_prctl_ends_with_its_parent():
    parent = subprocess.Popen(
        [sys.executable, "-c", _PARENT, _WATCHED], stdout=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        child = int(parent.stdout.readline())
        assert parent.stdout.readline().strip() == "watching"
        parent.kill()
        parent.wait(timeout=30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                os.kill(child, 0)
            except ProcessLookupError:
                break
            if Path(f"/proc/{child}").exists() and not _alive(child):
                break
            time.sleep(0.05)
        else:
            pytest.fail("the watched process outlived its parent")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(parent.pid, signal.SIGKILL)
        parent.stdout.close()
        parent.wait(timeout=30)


def test_local_backend_survives_a_dying_worker(tmp_path):
    cfg = {"grid": {"x": [0, 1, 2]}}
    res = run_sweep(cfg, tmp_path, backend="local", workers=2, progress=False, run_fn=_exit_if_one)
    status = {r["params"]["x"]: r["status"] for r in res.records}
    assert status == {0: "ok", 1: "failed", 2: "ok"}
    (dead,) = res.failed
    assert "BrokenProcessPool" in dead["error"] and "died running it" in dead["error"]


def test_dask_backend_matches_local(tmp_path):
    pytest.importorskip("distributed")
    cfg = toy_config(base={"fail_if": 2.0}, grid={"x": [0.0, 1.0, 2.0], "scale": [1.0, 3.0]})
    local = run_sweep(cfg, tmp_path / "local", backend="local", workers=2, progress=False)
    t0 = time.perf_counter()
    dask = run_sweep(cfg, tmp_path / "dask", backend="dask", workers=2, progress=False)
    seconds = time.perf_counter() - t0
    print(f"dask backend, LocalCluster(2 workers), {len(dask.records)} runs: {seconds:.1f} s")
    assert len(local.records) == len(dask.records) == 12
    assert by_id(dask.records) == by_id(local.records)
    assert (dask.n_ok, dask.n_failed) == (8, 4)
    assert {r["pid"] for r in dask.records}.isdisjoint({os.getpid()})
    assert by_id(load_records(tmp_path / "dask")) == by_id(local.records)


# --------------------------------------------------------------------------- outputs


def test_summary_csv_has_one_row_per_run(tmp_path):
    def nested(human: dict, seed: int = 0) -> dict:
        return {"collisions": int(human["flexibility"] * 10) + seed, "seed": "clash"}

    cfg = {"name": "nested", "grid": {"human.flexibility": [0.1, 0.3]}, "seeds": [0, 1, 2]}
    res = run_sweep(cfg, tmp_path, backend="serial", progress=False, run_fn=nested)
    with open(tmp_path / "summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 == len(res.records)
    assert list(rows[0])[:4] == ["run_id", "status", "human.flexibility", "seed"]
    assert {"collisions", "metric.seed", "seconds", "error"} <= set(rows[0])
    assert [r["run_id"] for r in rows] == [r["run_id"] for r in expand_config(cfg)]
    assert {r["status"] for r in rows} == {"ok"}
    table = summary_table(res.records)
    assert table[0]["collisions"] == 1 and table[0]["metric.seed"] == "clash"
    assert summary_table(tmp_path) == table


def test_aggregate_mean_std_n(tmp_path):
    res = run_sweep(
        toy_config(base={"fail_if": 2.0}, seeds=[0, 1, 2]), tmp_path, backend="serial",
        progress=False,
    )  # fmt: skip
    rows = aggregate(res.records, by=["x"], metrics=["y", "ok"])
    assert [r["x"] for r in rows] == [0.0, 1.0]  # x = 2 failed: left out
    noise = [float(np.random.default_rng(s).normal(0.0, 0.1)) for s in (0, 1, 2)]
    for row in rows:
        ys = np.array(noise) + row["x"] ** 2
        assert row["n"] == row["y_n"] == 3
        assert row["y_mean"] == pytest.approx(ys.mean())
        assert row["y_std"] == pytest.approx(ys.std(ddof=1))
        assert (row["y_min"], row["y_max"]) == (pytest.approx(ys.min()), pytest.approx(ys.max()))
        assert row["ok_mean"] == 1.0
    (whole,) = aggregate(res.records, by=[], metrics=["y"])
    assert whole["n"] == 6
    with pytest.raises(ValueError, match=r"by='door' is not a param"):
        aggregate(res.records, by=["door"], metrics=["y"])
    with pytest.raises(ValueError, match=r"metric 'kind' has a non-numeric value"):
        aggregate(res.records, by=["x"], metrics=["kind"])


def test_plot_sweep_writes_png(tmp_path):
    cfg = toy_config(grid={"x": [0.0, 1.0, 2.0], "scale": [1.0, 2.0]}, seeds=[0, 1, 2])
    res = run_sweep(cfg, tmp_path / "out", backend="serial", progress=False)
    path = tmp_path / "plots" / "y_vs_x.png"
    fig = plot_sweep(res.records, x="x", y="y", hue="scale", path=path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = fig.axes[0]
    assert len(ax.lines) == 2 and len(ax.collections) == 2  # a line and a band per hue
    np.testing.assert_allclose(ax.lines[1].get_ydata()[2], 2 * 4 + np.mean(
        [np.random.default_rng(s).normal(0.0, 0.1) for s in (0, 1, 2)]))  # fmt: skip
    # default hue "strategy" is not a param: one line, averaging over scale (with a warning)
    with pytest.warns(UserWarning, match=r"params \['scale'\] also vary"):
        fig = plot_sweep(tmp_path / "out", x="x", y="y", path=tmp_path / "one.png", band="minmax")
    assert len(fig.axes[0].lines) == 1 and (tmp_path / "one.png").is_file()
    with pytest.raises(ValueError, match=r"x='door' is not a param"):
        plot_sweep(res.records, x="door", y="y")


def test_main_sweep_cli(tmp_path, capsys):
    path = tmp_path / "cfg.yaml"
    cfg = toy_config(base={"fail_if": 2.0}, grid={"x": [0.0, 1.0, 2.0], "scale": [1.0, 2.0]})
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    argv = [str(path), "--out", str(out), "--backend", "serial", "--no-progress"]
    rc = main_sweep([*argv, "--plot", "x:y", "--hue", "scale"])
    text = capsys.readouterr().out
    assert rc == 1  # some runs failed
    assert "12 runs, 8 ok, 4 failed" in text and "mean ± std over seeds (ok runs)" in text
    assert "failed runs:" in text and "toy run fails for x=2.0" in text
    assert (out / "y_vs_x.png").is_file() and (out / "summary.csv").is_file()
    assert main_sweep(argv) == 2  # records exist, no --resume
    assert "--resume" in capsys.readouterr().err
    assert main_sweep([*argv, "--resume"]) == 1
    assert "4 run in this call, 8 already done" in capsys.readouterr().out
    assert main_sweep([str(tmp_path / "missing.yaml"), "--out", str(tmp_path / "x")]) == 2


def test_main_sweep_out_that_is_not_a_directory(tmp_path, capsys):
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(toy_config()))
    afile = tmp_path / "a_file"
    afile.write_text("x")
    for out, why in [
        (afile, r"is not a directory"),
        (afile / "sub", r"lies under '.*a_file', which is not a directory"),
        (afile / "sub" / "deeper", r"lies under '.*a_file', which is not a directory"),
    ]:
        assert main_sweep([str(path), "--out", str(out), "--backend", "serial"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err
        assert re.match(
            rf"ergodic-dso sweep: error: output directory '{re.escape(str(out))}' {why}", err
        )
        with pytest.raises(ValueError, match=why):
            run_sweep(toy_config(), out, backend="serial", progress=False)
    assert afile.read_text() == "x"


def test_order_seeds_puts_the_seeds_outermost():
    """``order: seeds`` runs every cell of the first seed before the second seed's, with the
    same runs and ids; a value outside ORDERS is refused by name."""
    cfg = {"run": "toy", "base": {"sleep": 0.0}, "grid": {"x": [0, 1, 2]}, "seeds": [5, 6]}
    by_grid = expand_config(cfg)
    by_seed = expand_config({**cfg, "order": "seeds"})
    assert [(r["x"], r["seed"]) for r in by_grid] == [(0, 5), (0, 6), (1, 5), (1, 6), (2, 5),
                                                       (2, 6)]
    assert [(r["x"], r["seed"]) for r in by_seed] == [(0, 5), (1, 5), (2, 5), (0, 6), (1, 6),
                                                       (2, 6)]
    assert sorted(r["run_id"] for r in by_grid) == sorted(r["run_id"] for r in by_seed)
    assert expand_config({**cfg, "order": "grid"}) == by_grid
    with pytest.raises(ValueError, match="config key 'order' must be one of"):
        expand_config({**cfg, "order": "random"})
