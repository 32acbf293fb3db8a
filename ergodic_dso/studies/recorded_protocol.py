"""The full recorded-pedestrian protocol: the robot in place of every eligible person of a
sequence, as a sweep (``experiments/pedestrians_*.yaml``, runner ``"recorded"``).

One run is one episode of :mod:`ergodic_dso.studies.crowd_eval`: the robot replaces the
``seed``-th eligible person of ``sequence`` (the order of
:func:`~ergodic_dso.studies.pedestrians.select_episodes`: tracks of at least 4 s and 2 m,
ids ascending), the others are replayed, predictions come from the past only. A config with
``seeds: {range: [0, N]}`` runs every eligible track of a sequence with ``N`` of them.

Besides the episode metrics of :func:`~ergodic_dso.studies.crowd_eval.run_pedestrian_episode`
(on the continuous paths: both agents move linearly between the 0.4 s samples), each record
has the per-episode outcomes of DistNav's evaluation on ETH, for the robot and, under
``human_``, for the person it replaced:

* ``collision``: the smallest centre distance to anyone below :data:`COLLISION_DISTANCE`
  (0.21 m);
* ``discomfort``: that distance in ``[0.21, 0.3)`` m (:data:`DISCOMFORT_DISTANCE`);
* ``detour``: the path more than :data:`FREEZING_RATIO` (1.25) times the person's (DistNav's
  "freezing"; the person's own ratio is 1, so their rate is 0 by definition).

:func:`protocol_summary` turns the records into rates with Wilson intervals per sequence
and strategy, with the people's own rates as a row of their own (``strategy`` ``"human"``);
:func:`paired_contacts` compares the robot with the person it replaced episode by episode.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

from ergodic_dso.studies.crowd_eval import (
    default_planner,
    finite_values,
    plot_episodes,
    run_pedestrian_episode,
)
from ergodic_dso.studies.crowdnav import t_interval, wilson_interval
from ergodic_dso.studies.pedestrians import Recording, load_obsmat, select_episodes

__all__ = [
    "COLLISION_DISTANCE",
    "DISCOMFORT_DISTANCE",
    "FREEZING_RATIO",
    "main",
    "outcomes",
    "paired_contacts",
    "paired_table",
    "plot_worst_episodes",
    "protocol_summary",
    "protocol_table",
    "run_recorded_episode",
]

#: A centre distance below this is a collision (m), as in DistNav's ETH evaluation.
COLLISION_DISTANCE = 0.21
#: A smallest distance from :data:`COLLISION_DISTANCE` up to this is discomfort (m).
DISCOMFORT_DISTANCE = 0.3
#: A path longer than this many times the person's counts as a detour ("freezing").
FREEZING_RATIO = 1.25

#: The metrics of a record copied from the episode (robot and ``human_``).
_KEPT = ("min_distance", "path_length_ratio", "time_to_goal", "success", "collisions_0.2",
         "collisions_0.6", "freezing", "freezing_time")
#: The robot's planning figures copied from the episode.
_PLANNING = ("plan_time_mean", "plan_time_max", "n_plans", "unconverged_plans",
             "fallback_plans", "max_plan_violation")
#: The rates of :func:`protocol_summary`.
RATES = ("collision", "discomfort", "detour", "success")


def outcomes(min_distance: float | None, path_length_ratio: float | None) -> dict[str, float]:
    """DistNav's per-episode outcomes from an episode's smallest centre distance (m) and
    path-length ratio: ``collision`` (``d < 0.21``), ``discomfort`` (``0.21 <= d < 0.3``)
    and ``detour`` (``ratio > 1.25``), each 0.0 or 1.0 (NaN where the input is missing)."""
    out: dict[str, float] = {}
    d = math.nan if min_distance is None else float(min_distance)  # inf: nobody was there
    if math.isnan(d):
        out["collision"] = out["discomfort"] = math.nan
    else:
        out["collision"] = float(d < COLLISION_DISTANCE)
        out["discomfort"] = float(COLLISION_DISTANCE <= d < DISCOMFORT_DISTANCE)
    if path_length_ratio is None or not math.isfinite(path_length_ratio):
        out["detour"] = math.nan
    else:
        out["detour"] = float(path_length_ratio > FREEZING_RATIO)
    return out


@functools.lru_cache(maxsize=8)
def _recording(sequence: str) -> Recording:
    """A sequence, loaded once per process (a sweep worker runs many of its episodes)."""
    return load_obsmat(sequence)


@functools.lru_cache(maxsize=8)
def _eligible(sequence: str) -> tuple[int, ...]:
    return tuple(select_episodes(_recording(sequence)))


def run_recorded_episode(
    sequence: str,
    strategy: str,
    seed: int,
    horizon: int = 12,
    n_particles: int = 128,
    max_others: int = 6,
    sensing_radius: float = 6.0,
    pairs: str = "robot",
) -> dict[str, Any]:
    """One episode of the protocol (module doc) and its flat record.

    Parameters
    ----------
    sequence : the sequence folder (with ``obsmat.txt``) or file
    strategy : ``ptp``, ``tsc``, ``dsc-gaussian``, ``dsc-particle`` or ``ibr``
    seed : the rank of the replaced person among the sequence's eligible tracks (``0`` to
        ``N - 1``); a rank beyond them is a ``ValueError``
    horizon, n_particles : the planner's (:func:`~ergodic_dso.studies.crowd_eval.
        default_planner`, the recording's ``dt``)
    max_others, sensing_radius, pairs : as ``ergodic-dso pedestrians``

    Returns
    -------
    dict of ``sequence`` (its name), ``pid``, the robot's ``collision``, ``discomfort``,
    ``detour`` (:func:`outcomes`), ``min_distance``, ``path_length_ratio``,
    ``time_to_goal``, ``success``, ``collisions_0.2``, ``collisions_0.6``, ``freezing``,
    ``freezing_time`` and planning figures, and the person's same figures under
    ``human_``; an episode the simulator failed raises (the sweep records the failure).
    """
    ids = _eligible(str(sequence))
    rank = int(seed)
    if not 0 <= rank < len(ids):
        raise ValueError(f"seed must be the rank of an eligible track, 0 to {len(ids) - 1} for "
                         f"{sequence!r}, got {seed}")
    recording = _recording(str(sequence))
    planner = default_planner(recording.dt, horizon=int(horizon), n_particles=int(n_particles))
    rec = run_pedestrian_episode(recording, ids[rank], strategy, planner=planner,
                                 max_others=max_others, sensing_radius=sensing_radius,
                                 pairs=pairs)
    if rec["status"] != "ok":
        raise RuntimeError(f"episode of pid {ids[rank]} failed: {rec['error']}")
    out: dict[str, Any] = {"sequence": rec["sequence"], "pid": rec["pid"]}
    out.update(outcomes(rec["min_distance"], rec["path_length_ratio"]))
    out.update({k: rec[k] for k in _KEPT + _PLANNING})
    human = rec["human"]
    for k, v in outcomes(human["min_distance"], human["path_length_ratio"]).items():
        out[f"human_{k}"] = v
    out.update({f"human_{k}": human[k] for k in _KEPT})
    return out


def _metrics(record: Mapping[str, Any]) -> Mapping[str, Any]:
    return record.get("metrics", record)


def _ok_runs(records: Sequence[Mapping[str, Any]]) -> list[tuple[str, str, Mapping[str, Any]]]:
    """``(sequence, strategy, metrics)`` of the ok records, in their order."""
    return [(str(_metrics(r)["sequence"]), str(r.get("params", r)["strategy"]), _metrics(r))
            for r in records if r.get("status", "ok") == "ok"]


def protocol_summary(records: Sequence[Mapping[str, Any]], confidence: float = 0.95
                     ) -> list[dict[str, Any]]:
    """Rates per sequence and strategy: for each of :data:`RATES` the fraction of the ok
    episodes and its Wilson interval (``{rate}_lo``, ``{rate}_hi``), ``n``, the mean
    smallest distance and path-length ratio, the mean time to goal over the successful
    episodes and the mean planning time; then, per sequence, a row ``strategy="human"`` with
    the replaced people's own figures (each person once, from the first strategy's runs).
    ``records`` are sweep records (``status`` ``"ok"`` kept, ``params`` and ``metrics``)."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    people: dict[str, dict[int, Mapping[str, Any]]] = {}
    for seq, strategy, m in _ok_runs(records):
        groups.setdefault((seq, strategy), []).append(m)
        people.setdefault(seq, {}).setdefault(int(m["pid"]), m)
    rows = []
    for (seq, strategy), ms in sorted(groups.items()):
        rows.append(_row(seq, strategy, ms, "", confidence))
    for seq, by_pid in sorted(people.items()):
        rows.append(_row(seq, "human", list(by_pid.values()), "human_", confidence))
    return rows


def _mean(values: Sequence[float]) -> float:
    """The mean of the finite values (NaN where there are none)."""
    v = finite_values(values)
    return sum(v) / len(v) if v else math.nan


def _row(seq: str, strategy: str, ms: Sequence[Mapping[str, Any]], prefix: str,
         confidence: float) -> dict[str, Any]:
    row: dict[str, Any] = {"sequence": seq, "strategy": strategy, "n": len(ms)}
    for rate in RATES:
        vals = finite_values([m.get(prefix + rate) for m in ms])
        k, n = sum(vals), len(vals)
        row[rate] = k / n if n else math.nan
        row[f"{rate}_lo"], row[f"{rate}_hi"] = wilson_interval(k, n, confidence) if n else (
            math.nan, math.nan)
    row["min_distance"] = _mean([m[prefix + "min_distance"] for m in ms])
    row["path_length_ratio"] = _mean([m[prefix + "path_length_ratio"] for m in ms])
    row["time_to_goal"] = _mean([m[prefix + "time_to_goal"] for m in ms
                                 if float(m[prefix + "success"] or 0.0) > 0])
    row["plan_time_mean"] = _mean([m.get("plan_time_mean") for m in ms]) if not prefix else (
        math.nan)
    return row


def protocol_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table of :func:`protocol_summary`'s rows: rates with their intervals,
    the mean smallest distance, path-length ratio, time to goal and planning time (ms)."""
    head = ["sequence", "strategy", "n", "collision < 0.21 m", "discomfort 0.21-0.3 m",
            "detour > 1.25", "success", "min distance (m)", "path ratio", "time to goal (s)",
            "plan time (ms)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def rate(row: Mapping[str, Any], k: str) -> str:
        if not math.isfinite(row[k]):
            return "n/a"
        return f"{row[k]:.3f} [{row[k + '_lo']:.3f}, {row[k + '_hi']:.3f}]"

    def num(v: float, fmt: str) -> str:
        return "n/a" if not math.isfinite(v) else format(v, fmt)

    for r in rows:
        lines.append("| " + " | ".join([
            r["sequence"], r["strategy"], str(r["n"]), rate(r, "collision"),
            rate(r, "discomfort"), rate(r, "detour"), rate(r, "success"),
            num(r["min_distance"], ".2f"), num(r["path_length_ratio"], ".2f"),
            num(r["time_to_goal"], ".2f"), num(1e3 * r["plan_time_mean"], ".0f"),
        ]) + " |")
    return "\n".join(lines)


def paired_contacts(records: Sequence[Mapping[str, Any]], confidence: float = 0.95
                    ) -> list[dict[str, Any]]:
    """The robot against the person it replaced, episode by episode, per sequence and
    strategy: how many episodes have a collision (below :data:`COLLISION_DISTANCE`) of
    both, of the robot only and of the person only; the exact two-sided sign test on the
    discordant episodes (McNemar's exact test: ``p = P(|K - n/2| >= |k - n/2|)`` for ``K ~
    Binomial(n, 1/2)``, ``n = robot_only + person_only``, ``k = robot_only``); and the mean
    of the robot's smallest distance minus the person's with its Student t interval. ``p``
    is 1 where no episode is discordant."""
    from scipy.stats import binomtest

    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for seq, strategy, m in _ok_runs(records):
        groups.setdefault((seq, strategy), []).append(m)

    def both_finite(ms: Sequence[Mapping[str, Any]], key: str) -> list[tuple[float, float]]:
        """``(robot, person)`` values of ``key`` where both are finite numbers."""
        pairs = (finite_values([m.get(key), m.get("human_" + key)]) for m in ms)
        return [(a, b) for a, b in (v for v in pairs if len(v) == 2)]

    rows = []
    for (seq, strategy), ms in sorted(groups.items()):
        pairs = both_finite(ms, "collision")
        both = sum(1 for a, b in pairs if a > 0 and b > 0)
        robot = sum(1 for a, b in pairs if a > 0 and b <= 0)
        person = sum(1 for a, b in pairs if a <= 0 and b > 0)
        n_disc = robot + person
        p = float(binomtest(robot, n_disc, 0.5).pvalue) if n_disc else 1.0
        diffs = [a - b for a, b in both_finite(ms, "min_distance")]
        mean, lo, hi = t_interval(diffs, confidence) if diffs else (math.nan,) * 3
        rows.append({"sequence": seq, "strategy": strategy, "n": len(pairs), "both": both,
                     "robot_only": robot, "person_only": person, "p": p,
                     "distance_diff": mean, "distance_diff_lo": lo, "distance_diff_hi": hi})
    return rows


def paired_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table of :func:`paired_contacts`'s rows."""
    head = ["sequence", "strategy", "n", "both collide", "robot only", "person only",
            "sign test p", "robot - person smallest distance (m)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        d = r["distance_diff"]
        dist = "n/a" if not math.isfinite(d) else (
            f"{d:+.3f} [{r['distance_diff_lo']:+.3f}, {r['distance_diff_hi']:+.3f}]"
            if math.isfinite(r["distance_diff_lo"]) else f"{d:+.3f}")
        lines.append("| " + " | ".join([
            r["sequence"], r["strategy"], str(r["n"]), str(r["both"]), str(r["robot_only"]),
            str(r["person_only"]), f"{r['p']:.3g}", dist,
        ]) + " |")
    return "\n".join(lines)


def worst_episodes(records: Sequence[Mapping[str, Any]]) -> list[tuple[str, int, str]]:
    """Per sequence and strategy, the ok episode whose robot came closest to anyone:
    ``(sequence, rank, strategy)`` (``rank`` the run's ``seed``), in the records' order."""
    best: dict[tuple[str, str], tuple[float, int]] = {}
    for r in records:
        if r.get("status", "ok") != "ok":
            continue
        m, params = _metrics(r), r.get("params", r)
        key = (str(params["sequence"]), str(params["strategy"]))
        d = float(m["min_distance"]) if m.get("min_distance") is not None else math.inf
        if key not in best or d < best[key][0]:
            best[key] = (d, int(params["seed"]))
    return [(seq, rank, strategy) for (seq, strategy), (_, rank) in best.items()]


def plot_worst_episodes(records: Sequence[Mapping[str, Any]], path: str | os.PathLike,
                        horizon: int = 12, n_particles: int = 128) -> list[tuple[str, int]]:
    """The figure of the worst episodes (:func:`worst_episodes`), run again (the episodes
    are deterministic) with every strategy of the records on each of their people, one
    panel per person (:func:`~ergodic_dso.studies.crowd_eval.plot_episodes`; one sequence
    per figure: the first one's). Returns the ``(sequence, pid)`` drawn."""
    worst = worst_episodes(records)
    if not worst:
        return []
    seq = worst[0][0]
    strategies = list(dict.fromkeys(s for _, _, s in worst))
    ranks = list(dict.fromkeys(rank for q, rank, _ in worst if q == seq))
    recording = _recording(seq)
    planner = default_planner(recording.dt, horizon=int(horizon), n_particles=int(n_particles))
    ids = _eligible(seq)
    runs = [run_pedestrian_episode(recording, ids[rank], name, planner=planner)
            for rank in ranks for name in strategies]
    plot_episodes(recording, runs, path, max_panels=len(ranks))
    return [(recording.name, ids[rank]) for rank in ranks]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ergodic_dso.studies.recorded_protocol OUT [OUT ...] [--figure PNG]``:
    the tables of the sweeps in ``OUT`` (:func:`protocol_table`, then the robot against the
    person it replaced, :func:`paired_table`) and, with ``--figure``,
    the worst episodes of the first one (:func:`plot_worst_episodes`)."""
    from ergodic_dso.studies.sweep import load_records

    parser = argparse.ArgumentParser(description="the recorded-pedestrian protocol's table")
    parser.add_argument("out", nargs="+", help="sweep output folders")
    parser.add_argument("--figure", help="write the worst episodes of the first folder here")
    args = parser.parse_args(argv)
    records = [r for out in args.out for r in load_records(out)]
    print(protocol_table(protocol_summary(records)))
    print()
    print(paired_table(paired_contacts(records)))
    if args.figure:
        drawn = plot_worst_episodes(load_records(args.out[0]), args.figure)
        print(f"worst episodes ({', '.join(f'{q} pedestrian {p}' for q, p in drawn)}) -> "
              f"{args.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
