"""The ``ergodic-dso`` commands fail clearly (ergodic_dso.studies.cli, crowd_eval).

A bad argument or input file: exit status 2, one line on stderr naming the argument
(``ergodic-dso <command>: error: argument --x: ...``), no traceback, nothing written. A run
whose every episode failed: exit status 1 and one line saying why. ``--debug`` re-raises.
The commands run in-process through :func:`ergodic_dso.studies.cli.main`; a few run as a
subprocess for the real exit status.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from ergodic_dso.studies import case_study as cs
from ergodic_dso.studies import cli
from ergodic_dso.studies import crowd_eval as ce
from ergodic_dso.studies.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _row(frame: int, pid: int, x: float, y: float) -> str:
    return f"{frame} {pid} {x} 0.0 {y} 0.0 0.0 0.0"


def _valid_obsmat() -> str:
    """Pedestrian 1 walks 5.5 m in 4.4 s (an episode), pedestrian 2 stands by."""
    rows = [_row(10 * k, 1, 0.5 * k, 0.0) for k in range(12)]
    rows += [_row(10 * k, 2, 2.0, 3.0) for k in range(12)]
    return "\n".join(rows) + "\n"


@pytest.fixture
def sequence(tmp_path: Path) -> Path:
    folder = tmp_path / "seq"
    folder.mkdir()
    (folder / "obsmat.txt").write_text(_valid_obsmat())
    return folder


def _check_error(capsys, rc: int, option: str, status: int = 2) -> str:
    """The exit status, one stderr line ``ergodic-dso ...: error: ...`` naming ``option``."""
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == status, err
    assert len(lines) == 1, err
    assert lines[0].startswith("ergodic-dso"), err
    assert ": error: " in lines[0], err
    assert option in lines[0], err
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------- case-study
CASE_STUDY_BAD = [
    (["--horizon", "0"], "--horizon"),
    (["--horizon", "-3"], "--horizon"),
    (["--horizon", "2.5"], "--horizon"),
    (["--horizon", "many"], "--horizon"),
    (["--horizon", ""], "--horizon"),
    (["--door-width", "0"], "--door-width"),
    (["--door-width", "-1"], "--door-width"),
    (["--door-width", "nan"], "--door-width"),
    (["--door-width", "inf"], "--door-width"),
    (["--door-width", "100"], "--door-width"),
    (["--door-width", "8"], "--door-width"),
    (["--door-width", "wide"], "--door-width"),
    (["--n-particles", "0"], "--n-particles"),
    (["--n-particles", "-5"], "--n-particles"),
    (["--n-particles", "1e3"], "--n-particles"),
    (["--n-particles", "x"], "--n-particles"),
    (["--max-time", "-1"], "--max-time"),
    (["--max-time", "0"], "--max-time"),
    (["--max-time", "nan"], "--max-time"),
    (["--max-time", "inf"], "--max-time"),
    (["--max-time", "-inf"], "--max-time"),
    (["--max-time", "soon"], "--max-time"),
    (["--strategies", ","], "--strategies"),
    (["--strategies", ""], "--strategies"),
    (["--strategies", "bogus"], "--strategies"),
    (["--strategies", "ptp,bogus"], "--strategies"),
    (["--human-models", ","], "--human-models"),
    (["--human-models", "bogus"], "--human-models"),
    (["--human-models", "cooperative,robot"], "--human-models"),
    (["--divergence", "l2"], "--divergence"),
    (["--bogus-flag"], "--bogus-flag"),
    (["--horizon"], "--horizon"),
]


@pytest.mark.parametrize(
    ("args", "option"), CASE_STUDY_BAD, ids=[" ".join(a) or "empty" for a, _ in CASE_STUDY_BAD]
)
def test_case_study_bad_argument(tmp_path, capsys, args, option):
    out = tmp_path / "out"
    rc = main(["case-study", "--out", str(out), *args])
    line = _check_error(capsys, rc, option)
    assert line.startswith("ergodic-dso case-study: error:")
    assert not out.exists()


def test_case_study_missing_out(capsys):
    _check_error(capsys, main(["case-study", "--no-progress"]), "--out")


@pytest.mark.parametrize("model", ["orca", "social-force"])
def test_case_study_missing_optional_dependency(tmp_path, capsys, monkeypatch, model):
    from ergodic_dso.navigation.humans import social_force

    monkeypatch.setitem(sys.modules, "pyrvo", None)  # import pyrvo -> ImportError
    monkeypatch.setitem(sys.modules, "pysocialforce", None)
    monkeypatch.setattr(social_force, "_PSF", None)
    out = tmp_path / "out"
    rc = main(["case-study", "--out", str(out), "--human-models", f"cooperative,{model}"])
    line = _check_error(capsys, rc, "--human-models")
    assert model in line and "pip install" in line
    assert not out.exists()


def _other_run(out: Path, name: str) -> None:
    out.mkdir()
    if name == "episodes":
        (out / name).mkdir()
    else:
        (out / name).write_text("{}")


@pytest.mark.parametrize("name", ["summary.json", "episodes", "metrics.png", "fig3_evolution.gif"])
def test_case_study_refuses_another_runs_out(tmp_path, capsys, name):
    out = tmp_path / "out"
    _other_run(out, name)
    rc = main(["case-study", "--out", str(out), "--no-progress"])
    line = _check_error(capsys, rc, "--out")
    assert name in line and "--force" in line
    assert sorted(p.name for p in out.iterdir()) == [name]  # untouched


@pytest.mark.parametrize("where", ["file", "under-file"])
def test_case_study_out_not_a_folder(tmp_path, capsys, where):
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" if where == "file" else tmp_path / "file" / "sub" / "out"
    rc = main(["case-study", "--out", str(out), "--no-progress"])
    _check_error(capsys, rc, "--out")


def _failing_simulate(*args, **kwargs):
    raise RuntimeError("the planner exploded")


def test_case_study_every_episode_failed(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cs, "simulate", _failing_simulate)
    out = tmp_path / "out"
    rc = main(
        ["case-study", "--out", str(out), "--strategies", "ptp,tsc",
         "--human-models", "cooperative,constant-velocity", "--no-figures", "--no-progress"]
    )  # fmt: skip
    line = _check_error(capsys, rc, "all 4 episodes failed", status=1)
    assert "4 x RuntimeError: the planner exploded" in line
    summary = json.loads((out / "summary.json").read_text())  # the failures are recorded
    assert summary["ptp"]["status"].startswith("failed")


def test_case_study_force_overwrites_and_some_failed_warns(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    _other_run(out, "summary.json")

    def fake_run(out, strategies, models, **kwargs):
        rows = {s: {"status": "goal", "time_to_goal": 1.0} for s in strategies}
        rows[strategies[0]] = {"status": "failed: ValueError: bad"}
        Path(out, "summary.json").write_text(json.dumps(rows))
        return rows

    monkeypatch.setattr(cs, "run_case_study", fake_run)
    rc = main(["case-study", "--out", str(out), "--force", "--no-progress"])
    captured = capsys.readouterr()
    assert rc == 0
    assert captured.err.strip().splitlines() == [
        "ergodic-dso case-study: warning: 1 of 4 episodes failed: 1 x ValueError: bad"
    ]
    assert "wrote" in captured.out
    assert json.loads((out / "summary.json").read_text())["tsc"]["status"] == "goal"


@pytest.mark.parametrize("where", ["global", "command"])
def test_case_study_debug_reraises(tmp_path, monkeypatch, where):
    from ergodic_dso.studies._cli import UsageError

    (tmp_path / "file").write_text("x")
    args = ["case-study", "--out", str(tmp_path / "file")]
    argv = ["--debug", *args] if where == "global" else [*args, "--debug"]
    with pytest.raises(UsageError, match="--out"):
        main(argv)


def test_top_level_errors(capsys):
    _check_error(capsys, main([]), "command")
    _check_error(capsys, main(["no-such-command"]), "no-such-command")


def test_help_mentions_the_checks(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["case-study", "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    assert "--force" in text and "--debug" in text and "> 0" in text


# --------------------------------------------------------------------------- pedestrians
PEDESTRIANS_BAD = [
    (["--max-episodes", "0"], "--max-episodes"),
    (["--max-episodes", "-1"], "--max-episodes"),
    (["--max-episodes", "few"], "--max-episodes"),
    (["--seed", "-1"], "--seed"),
    (["--seed", "0.5"], "--seed"),
    (["--horizon", "0"], "--horizon"),
    (["--horizon", "-2"], "--horizon"),
    (["--horizon", "x"], "--horizon"),
    (["--n-particles", "0"], "--n-particles"),
    (["--n-particles", "nan"], "--n-particles"),
    (["--max-others", "-1"], "--max-others"),
    (["--max-others", "all"], "--max-others"),
    (["--sensing-radius", "-1"], "--sensing-radius"),
    (["--sensing-radius", "0"], "--sensing-radius"),
    (["--sensing-radius", "nan"], "--sensing-radius"),
    (["--sensing-radius", "inf"], "--sensing-radius"),
    (["--sensing-radius", "far"], "--sensing-radius"),
    (["--max-steps", "0"], "--max-steps"),
    (["--max-steps", "-2"], "--max-steps"),
    (["--max-steps", "1.5"], "--max-steps"),
    (["--pairs", "some"], "--pairs"),
    (["--strategies", ","], "--strategies"),
    (["--strategies", "bogus"], "--strategies"),
    (["--strategies", "ptp,,bogus"], "--strategies"),
    (["--unknown"], "--unknown"),
    (["--seed"], "--seed"),
]


@pytest.mark.parametrize(
    ("args", "option"), PEDESTRIANS_BAD, ids=[" ".join(a) for a, _ in PEDESTRIANS_BAD]
)
def test_pedestrians_bad_argument(tmp_path, capsys, sequence, args, option):
    out = tmp_path / "out"
    rc = main(["pedestrians", "--sequence", str(sequence), "--out", str(out), *args])
    line = _check_error(capsys, rc, option)
    assert line.startswith("ergodic-dso pedestrians: error:")
    assert not out.exists()


@pytest.mark.parametrize("missing", ["--sequence", "--out"])
def test_pedestrians_missing_required(tmp_path, capsys, sequence, missing):
    given = {"--sequence": str(sequence), "--out": str(tmp_path / "out")}
    del given[missing]
    argv = ["pedestrians", *[x for kv in given.items() for x in kv]]
    _check_error(capsys, main(argv), missing)


def _binary() -> bytes:
    return bytes(range(256)) * 4


#: Malformed obsmat files: name -> content (bytes), or None for "no file".
BAD_FILES: dict[str, bytes | None] = {
    "missing": None,
    "empty": b"",
    "blank-lines": b"\n\n   \n",
    "one-row": (_row(0, 1, 0.0, 0.0) + "\n").encode(),
    "one-frame": (_row(0, 1, 0.0, 0.0) + "\n" + _row(0, 2, 1.0, 0.0) + "\n").encode(),
    "seven-columns": b"0 1 0.0 0.0 0.0 0.0 0.0\n10 1 0.5 0.0 0.0 0.0 0.0\n",
    "nine-columns": b"0 1 0.0 0.0 0.0 0.0 0.0 0.0 9\n10 1 0.5 0.0 0.0 0.0 0.0 0.0 9\n",
    "ragged": (_valid_obsmat() + "120 1 6.0 0.0\n").encode(),
    "text": b"this is not a recording\nat all, really\n",
    "words": b"a b c d e f g h\n",
    "nan": (_valid_obsmat() + _row(120, 1, float("nan"), 0.0) + "\n").encode(),
    "inf": (_valid_obsmat() + _row(120, 1, 0.0, float("inf")) + "\n").encode(),
    "header-row": (
        "frame_number pedestrian_id pos_x pos_z pos_y v_x v_z v_y\n" + _valid_obsmat()
    ).encode(),
    "csv": _valid_obsmat().replace(" ", ",").encode(),
    "binary": _binary(),
    "nul-bytes": b"\x00\x00\x00\x00 \x00 \x00 \x00 \x00 \x00 \x00 \x00\n",
    "utf16": _valid_obsmat().encode("utf-16"),
    "fractional-frame": (_valid_obsmat() + "120.5 1 6.0 0.0 0.0 0.0 0.0 0.0\n").encode(),
    "fractional-id": (_valid_obsmat() + "120 1.5 6.0 0.0 0.0 0.0 0.0 0.0\n").encode(),
    "duplicate-row": (_valid_obsmat() + _row(0, 1, 0.0, 0.0) + "\n").encode(),
    "off-grid-frame": (_valid_obsmat() + _row(115, 3, 0.0, 0.0) + "\n").encode(),
    "off-grid-track": (_valid_obsmat() + _row(135, 1, 6.0, 0.0) + "\n").encode(),
    "no-episode-short": "\n".join(_row(10 * k, 1, 0.5 * k, 0.0) for k in range(5)).encode(),
    "no-episode-standing": "\n".join(
        _row(10 * k, p, float(p), 0.0) for k in range(20) for p in (1, 2)
    ).encode(),
}


def _bad_sequence(tmp_path: Path, name: str, form: str) -> Path:
    """The malformed file as a sequence folder (``folder/obsmat.txt``) or as the file."""
    folder = tmp_path / "seq"
    folder.mkdir()
    content = BAD_FILES[name]
    file = folder / "obsmat.txt" if form == "folder" else folder / f"{name}.txt"
    if content is not None:
        file.write_bytes(content)
    return folder if form == "folder" else file


@pytest.mark.parametrize("form", ["folder", "file"])
@pytest.mark.parametrize("name", list(BAD_FILES))
def test_pedestrians_bad_file(tmp_path, capsys, name, form):
    seq = _bad_sequence(tmp_path, name, form)
    out = tmp_path / "out"
    rc = main(["pedestrians", "--sequence", str(seq), "--out", str(out), "--no-progress"])
    line = _check_error(capsys, rc, "--sequence")
    if name.startswith("no-episode"):
        assert "makes an episode" in line
    else:
        assert "obsmat.txt" in line if form == "folder" else f"{name}.txt" in line
    assert not out.exists()


def test_pedestrians_sequence_folder_is_a_folder(tmp_path, capsys):
    (tmp_path / "seq" / "obsmat.txt").mkdir(parents=True)
    rc = main(["pedestrians", "--sequence", str(tmp_path / "seq"), "--out", str(tmp_path / "o")])
    assert "is a folder" in _check_error(capsys, rc, "--sequence")


def test_pedestrians_unreadable_file(tmp_path, capsys, monkeypatch, sequence):
    from ergodic_dso.studies import pedestrians

    def denied(file, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(file))

    monkeypatch.setattr(pedestrians, "open", denied, raising=False)  # as for mode 000
    rc = main(["pedestrians", "--sequence", str(sequence), "--out", str(tmp_path / "o")])
    assert "Permission denied" in _check_error(capsys, rc, "--sequence")


@pytest.mark.parametrize(
    "name", ["summary.json", "episodes.jsonl", "run.json", "episodes.png", "min_distance_hist.png"]
)
def test_pedestrians_refuses_another_runs_out(tmp_path, capsys, sequence, name):
    out = tmp_path / "out"
    _other_run(out, name)
    rc = main(["pedestrians", "--sequence", str(sequence), "--out", str(out)])
    line = _check_error(capsys, rc, "--out")
    assert name in line and "--force" in line


@pytest.mark.parametrize("where", ["file", "under-file"])
def test_pedestrians_out_not_a_folder(tmp_path, capsys, sequence, where):
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" if where == "file" else tmp_path / "file" / "out"
    rc = main(["pedestrians", "--sequence", str(sequence), "--out", str(out)])
    _check_error(capsys, rc, "--out")


class _Exploding:
    """A strategy whose every plan raises."""

    name = "exploding"

    def reset(self) -> None:
        pass

    def plan(self, state):
        raise RuntimeError("no plan today")


def test_pedestrians_every_run_failed(tmp_path, capsys, monkeypatch, sequence):
    monkeypatch.setattr(ce, "make_strategy", lambda name, planner: _Exploding())
    out = tmp_path / "out"
    _other_run(out, "summary.json")
    rc = main(
        ["pedestrians", "--sequence", str(sequence), "--out", str(out), "--force",
         "--strategies", "ptp,tsc", "--no-progress"]
    )  # fmt: skip
    line = _check_error(capsys, rc, "all 2 runs failed", status=1)
    assert "no plan today" in line
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ptp"]["n_failed"] == 1


def test_pedestrians_debug_reraises(tmp_path, sequence):
    (sequence / "obsmat.txt").write_text("not a recording\n")
    argv = ["pedestrians", "--sequence", str(sequence), "--out", str(tmp_path / "o")]
    with pytest.raises(Exception, match="non-numeric|columns"):
        main([*argv, "--debug"])
    with pytest.raises(Exception, match="non-numeric|columns"):
        main(["--debug", *argv])
    with pytest.raises(Exception, match="non-numeric|columns"):
        cli.main_pedestrians(argv[1:], debug=True)


def test_pedestrians_help(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["pedestrians", "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    assert "--force" in text and "--debug" in text and "or the file" in text


# --------------------------------------------------------------------------- sweep
def _sweep_config(tmp_path: Path, xs=(0.0, 1.0), name: str = "cfg.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"name": "toy", "run": "toy", "grid": {"x": list(xs)}}))
    return path


def _sweep(config: Path, out: Path, *extra: str) -> int:
    return main(["sweep", str(config), "--out", str(out), "--backend", "serial",
                 "--no-progress", *extra])  # fmt: skip


def _record_ids(out: Path) -> list[str]:
    return [json.loads(ln)["run_id"] for ln in (out / "records.jsonl").read_text().splitlines()]


SWEEP_BAD = [
    (["--workers", "two"], "--workers"),
    (["--backend", "cloud"], "--backend"),
    (["--plot", "x"], "--plot"),
    (["--scheduler", "tcp://h:1"], "--scheduler"),
    (["--band", "wide"], "--band"),
    (["--bogus-flag"], "--bogus-flag"),
]


@pytest.mark.parametrize("args, option", SWEEP_BAD, ids=[o + str(i) for i, (_, o) in
                                                         enumerate(SWEEP_BAD)])
def test_sweep_bad_argument(tmp_path, capsys, args, option):
    rc = _sweep(_sweep_config(tmp_path), tmp_path / "out", *args)
    _check_error(capsys, rc, option)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["summary.json", "episodes", "notes.txt", "records.jsonl"])
def test_sweep_refuses_another_runs_out(tmp_path, capsys, name):
    """A folder with files but no sweep of this config (a case study's, a foreign file, a
    records file of other runs) is refused, with and without --resume, and left as it is."""
    out = tmp_path / "out"
    if name == "records.jsonl":
        other = _sweep_config(tmp_path, xs=(5.0, 6.0), name="other.yaml")
        assert _sweep(other, out) == 0
        capsys.readouterr()
    else:
        _other_run(out, name)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    config = _sweep_config(tmp_path)
    for extra in ([], ["--resume"]):
        line = _check_error(capsys, _sweep(config, out, *extra), "--force")
        assert "holds no sweep of this config" in line
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_sweep_force_writes_into_another_runs_out(tmp_path, capsys):
    out = tmp_path / "out"
    other = _sweep_config(tmp_path, xs=(5.0, 6.0), name="other.yaml")
    assert _sweep(other, out) == 0
    old_ids = _record_ids(out)
    (out / "summary.json").write_text("{}")  # and a file of another command
    config = _sweep_config(tmp_path)
    assert _sweep(config, out, "--force") == 0
    new_ids = _record_ids(out)
    assert len(new_ids) == 2 and not set(new_ids) & set(old_ids)  # started over
    kept = (out / "records.jsonl.old").read_text().splitlines()
    assert [json.loads(ln)["run_id"] for ln in kept] == old_ids  # the old records kept aside
    assert (out / "summary.json").read_text() == "{}"  # what is not the sweep's stays
    assert yaml.safe_load((out / "config.yaml").read_text())["grid"] == {"x": [0.0, 1.0]}


def test_sweep_own_out_resumes_and_force_starts_over(tmp_path, capsys):
    out = tmp_path / "out"
    config = _sweep_config(tmp_path)
    assert _sweep(config, out) == 0
    first = _record_ids(out)
    capsys.readouterr()
    # its own records: --resume (as before), or --force to start over
    line = _check_error(capsys, _sweep(config, out), "--resume")
    assert "--force" in line
    assert _sweep(config, out, "--resume") == 0
    assert "0 run in this call, 2 already done" in capsys.readouterr().out
    assert _record_ids(out) == first
    assert _sweep(config, out, "--force") == 0
    assert _record_ids(out) == first  # the same runs, run again into a fresh file
    assert len((out / "records.jsonl.old").read_text().splitlines()) == 2
    # a grown config resumes its sweep without --force (its old runs are records of it)
    grown = _sweep_config(tmp_path, xs=(0.0, 1.0, 2.0), name="grown.yaml")
    assert _sweep(grown, out, "--resume") == 0
    assert "1 run in this call, 2 already done" in capsys.readouterr().out


def test_sweep_out_with_hidden_files_or_its_config_only_is_not_refused(tmp_path, capsys):
    config = _sweep_config(tmp_path)
    hidden = tmp_path / "hidden"
    hidden.mkdir()
    (hidden / ".gitkeep").write_text("")
    assert _sweep(config, hidden) == 0
    # killed before its first record: only its config.yaml (and the lock) are there
    started = tmp_path / "started"
    assert _sweep(config, started) == 0
    (started / "records.jsonl").unlink()
    (started / "summary.csv").unlink()
    assert _sweep(config, started) == 0
    # ... but another config's config.yaml alone is another sweep
    other = _sweep_config(tmp_path, xs=(5.0,), name="other.yaml")
    (started / "records.jsonl").unlink()
    capsys.readouterr()
    _check_error(capsys, _sweep(other, started), "--force")


def test_sweep_help_mentions_force(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["sweep", "--help"])
    assert stop.value.code == 0
    assert "--force" in capsys.readouterr().out


# --------------------------------------------------------------------------- subprocess
def _run(*argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "ergodic_dso.studies.cli", *argv],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


def test_subprocess_exit_status(tmp_path, sequence):
    proc = _run("case-study", "--out", str(tmp_path / "o"), "--door-width", "nan")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "ergodic-dso case-study: error: argument --door-width: must be a positive finite "
        "number, got 'nan' (see ergodic-dso case-study --help)"
    ]
    (sequence / "obsmat.txt").write_bytes(_binary())
    proc = _run("pedestrians", "--sequence", str(sequence), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--sequence" in lines[0] and "UTF-8" in lines[0]
    proc = _run("--debug", "pedestrians", "--sequence", str(sequence), "--out", str(tmp_path))
    assert proc.returncode == 1 and "Traceback" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_valid_file_still_loads(sequence):
    """The synthetic recording behind the argument cases is itself valid."""
    rec = ce.load_obsmat(sequence)
    assert ce.select_episodes(rec) == [1]
    assert np.isclose(rec.dt, 0.4)


def test_pedestrians_reads_the_sequence_once(tmp_path, monkeypatch, sequence):
    from ergodic_dso.studies import pedestrians

    reads = []
    real = pedestrians.load_obsmat

    def counted(path, *args, **kwargs):
        reads.append(path)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(pedestrians, "load_obsmat", counted)
    monkeypatch.setattr(ce, "load_obsmat", counted)
    monkeypatch.setattr(ce, "make_strategy", lambda name, planner: _Exploding())
    out = tmp_path / "out"
    main(["pedestrians", "--sequence", str(sequence), "--out", str(out), "--strategies", "ptp",
          "--no-progress"])  # fmt: skip
    assert len(reads) == 1
    assert json.loads((out / "summary.json").read_text())["ptp"]["n_failed"] == 1


def test_sweep_debug_shows_the_sweeps_own_errors(tmp_path, capsys, monkeypatch):
    """A sweep that itself fails (here: its summary cannot be written) exits 1 with one line
    naming the error; with --debug (after or before the command) the error propagates."""
    from ergodic_dso.studies import sweep

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(sweep, "run_sweep", broken)
    config = _sweep_config(tmp_path)
    line = _check_error(capsys, _sweep(config, tmp_path / "out"), "disk full", status=1)
    assert "OSError" in line and "--debug" in line
    with pytest.raises(OSError, match="disk full"):
        _sweep(config, tmp_path / "out", "--debug")
    with pytest.raises(OSError, match="disk full"):
        main(["--debug", "sweep", str(config), "--out", str(tmp_path / "out")])
    monkeypatch.setattr(sweep, "run_sweep", lambda *a, **k: (_ for _ in ()).throw(
        ValueError("bad grid")))
    _check_error(capsys, _sweep(config, tmp_path / "out"), "bad grid")
    with pytest.raises(ValueError, match="bad grid"):
        _sweep(config, tmp_path / "out", "--debug")
