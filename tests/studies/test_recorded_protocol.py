"""Tests for ergodic_dso.studies.recorded_protocol: the full recorded-pedestrian protocol.

The outcomes against their definitions (DistNav's ETH evaluation: collision below 0.21 m,
discomfort from 0.21 to 0.3 m, a path more than 1.25 times the person's) on hand-made
values and on a swept contact between two samples; the runner on the two-person recording
of ``test_crowd_eval`` (a stand-in strategy that walks straight, so the numbers are known);
the summary against :func:`wilson_interval`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_crowd_eval import _mini_recording, _StraightLine, _write_obsmat

from ergodic_dso.navigation import metrics as M
from ergodic_dso.studies import crowd_eval as ce
from ergodic_dso.studies import recorded_protocol as rp
from ergodic_dso.studies.crowdnav import wilson_interval
from ergodic_dso.studies.sweep import load_records, run_sweep


@pytest.mark.parametrize(
    ("distance", "ratio", "expected"),
    [
        (0.20, 1.0, (1.0, 0.0, 0.0)),
        (0.21, 1.0, (0.0, 1.0, 0.0)),
        (0.299, 1.25, (0.0, 1.0, 0.0)),
        (0.30, 1.26, (0.0, 0.0, 1.0)),
        (math.inf, 1.0, (0.0, 0.0, 0.0)),  # nobody else was ever there
    ],
)
def test_outcomes_follow_their_definitions(distance, ratio, expected):
    out = rp.outcomes(distance, ratio)
    assert (out["collision"], out["discomfort"], out["detour"]) == expected


def test_missing_values_are_nan():
    out = rp.outcomes(None, None)
    assert all(math.isnan(v) for v in out.values())


def test_a_contact_between_two_samples_counts():
    """Two people 1.6 m apart at both samples, on crossing lines: at the samples nobody is
    near, on the straight lines between them they meet (0.1 m apart halfway)."""
    a = np.array([[-0.8, 0.05], [0.8, 0.05]])
    b = np.array([[0.8, -0.05], [-0.8, -0.05]])
    assert np.linalg.norm(a - b, axis=1).min() > 1.5
    d = M.min_separation(a, b)
    assert d == pytest.approx(0.1)
    assert rp.outcomes(d, 1.0)["collision"] == 1.0


def test_runner_on_a_two_person_recording(tmp_path, monkeypatch):
    seq = _write_obsmat(tmp_path / "mini", _mini_recording())
    monkeypatch.setattr(ce, "make_strategy", lambda name, cfg: _StraightLine())
    rp._recording.cache_clear()
    rp._eligible.cache_clear()
    out = rp.run_recorded_episode(str(seq), "ptp", 0, horizon=4, n_particles=16)
    # the robot walks y = 0 straight at the walker on y = 0.15: a collision; the person it
    # replaced bulged to y = -0.5 and kept 0.65 m
    assert out["pid"] == 1
    assert out["min_distance"] == pytest.approx(0.15, abs=1e-9)
    assert (out["collision"], out["discomfort"], out["detour"]) == (1.0, 0.0, 0.0)
    # (0.65 at the sample at x = 4; the chords between samples pass 2e-5 closer)
    assert out["human_min_distance"] == pytest.approx(0.65, abs=1e-4)
    assert out["human_collision"] == 0.0 and out["human_detour"] == 0.0
    with pytest.raises(ValueError, match="seed must be the rank of an eligible track, 0 to 1"):
        rp.run_recorded_episode(str(seq), "ptp", 2)


def _mini_sweep(tmp_path, monkeypatch, strategies: list[str]):
    """The protocol's sweep over both people of the two-person recording, with the
    stand-in strategy; returns the sequence folder and the sweep's result."""
    seq = _write_obsmat(tmp_path / "mini", _mini_recording())
    monkeypatch.setattr(ce, "make_strategy", lambda name, cfg: _StraightLine())
    rp._recording.cache_clear()
    rp._eligible.cache_clear()
    cfg = {"name": "mini", "run": "recorded",
           "base": {"sequence": str(seq), "horizon": 4, "n_particles": 16},
           "grid": {"strategy": strategies}, "seeds": {"range": [0, 2]}}
    return seq, run_sweep(cfg, tmp_path / "out", backend="serial")


def test_sweep_and_summary(tmp_path, monkeypatch):
    _, res = _mini_sweep(tmp_path, monkeypatch, ["ptp", "tsc"])
    assert res.ok and len(res.records) == 4
    rows = rp.protocol_summary(res.records)
    assert [(r["strategy"], r["n"]) for r in rows] == [("ptp", 2), ("tsc", 2), ("human", 2)]
    for r in rows[:2]:
        k = 2 * r["collision"]
        assert (r["collision_lo"], r["collision_hi"]) == pytest.approx(wilson_interval(k, 2))
    assert rows[2]["detour"] == 0.0  # the people's own paths: ratio 1
    table = rp.protocol_table(rows)
    assert table.count("\n") == 4 and "| mini | human | 2 |" in table


def test_table_and_worst_episodes_from_the_command(tmp_path, monkeypatch, capsys):
    seq, _ = _mini_sweep(tmp_path, monkeypatch, ["ptp"])
    records = load_records(tmp_path / "out")
    assert len(records) == 2 and rp.worst_episodes(records) == [(str(seq), 0, "ptp")]
    figure = tmp_path / "worst.png"
    assert rp.main([str(tmp_path / "out"), "--figure", str(figure)]) == 0
    out = capsys.readouterr().out
    assert "| mini | ptp | 2 |" in out and "mini pedestrian 1" in out
    assert figure.stat().st_size > 1000


def _paired_record(strategy: str, pid: int, robot_d: float, person_d: float) -> dict:
    m = {"sequence": "toy", "pid": pid, "min_distance": robot_d, "human_min_distance": person_d}
    m.update(rp.outcomes(robot_d, 1.0))
    m.update({"human_" + k: v for k, v in rp.outcomes(person_d, 1.0).items()})
    return {"status": "ok", "params": {"strategy": strategy, "seed": pid}, "metrics": m}


def test_paired_contacts_count_the_discordant_episodes_and_sign_test_them():
    # robot only in 5 episodes, the person only in none, both in one, neither in two
    pairs = [(0.1, 0.5)] * 5 + [(0.1, 0.15), (0.5, 0.6), (0.8, math.inf)]
    recs = [_paired_record("x", k, a, b) for k, (a, b) in enumerate(pairs)]
    recs.append({"status": "failed", "params": {"strategy": "x", "seed": 99}, "metrics": {}})
    (row,) = rp.paired_contacts(recs)
    assert (row["n"], row["both"], row["robot_only"], row["person_only"]) == (8, 1, 5, 0)
    # exact two-sided sign test: P(K = 0 or K = 5), K ~ Binomial(5, 1/2)
    assert row["p"] == pytest.approx(2 * 0.5**5)
    # the mean distance difference over the finite ones (the last pair has inf)
    diffs = [a - b for a, b in pairs[:-1]]
    assert row["distance_diff"] == pytest.approx(sum(diffs) / len(diffs))
    assert row["distance_diff_lo"] < row["distance_diff"] < row["distance_diff_hi"]
    table = rp.paired_table([row])
    assert "| toy | x | 8 | 1 | 5 | 0 | 0.0625 |" in table


def test_paired_contacts_without_discordant_episodes_have_p_one():
    recs = [_paired_record("y", k, 0.5, 0.6) for k in range(3)]
    (row,) = rp.paired_contacts(recs)
    assert (row["robot_only"], row["person_only"], row["p"]) == (0, 0, 1.0)
