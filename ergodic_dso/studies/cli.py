"""The ``ergodic-dso`` console command.

Subcommands: ``case-study`` (the paper's bottleneck, every strategy), ``sweep`` (a batch of
runs from a YAML config) and ``pedestrians`` (the robot in place of a recorded person).

A bad argument or input file is reported as one line on stderr,
``ergodic-dso <command>: error: ...``, with exit status 2; a run whose every episode failed
exits with status 1. ``--debug`` (before or after the command) shows the traceback instead.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ergodic_dso.studies._cli import (
    EXIT_USAGE,
    OneLineParser,
    RunFailed,
    UsageError,
    check_out_dir,
    failure_summary,
    finite_float,
    integer,
    names,
    report,
    run_command,
)

if TYPE_CHECKING:
    from ergodic_dso.studies.pedestrians import Recording

PROG = "ergodic-dso"
_DEBUG_HELP = "on an error, show the traceback instead of the one-line message"
#: What ``case-study`` writes into ``--out``: a folder holding any of these is another run's.
CASE_STUDY_OUTPUTS = (
    "summary.json",
    "episodes",
    "fig1_preferences.png",
    "fig2_strategies.png",
    "fig_intents.png",
    "fig3_evolution.png",
    "fig3_evolution.gif",
    "metrics.png",
    "flexibility.png",
)
#: The numeric options of ``case-study``: flag, checked type, default, help (unclosed).
_CASE_STUDY_NUMBERS = (
    ("--max-time", finite_float(0.0), 20.0, "episode time limit (s, > 0"),
    ("--horizon", integer(1), 25, "planning horizon (steps, >= 1"),
    ("--door-width", finite_float(0.0), 1.8, "door width (m, 0 < width < 8, the room's height"),
    ("--n-particles", integer(1), 256, "particles for dsc-particle (>= 1"),
)
_TABLE_KEYS = (
    "time_to_goal",
    "door_time_gap",
    "min_separation",
    "detour_ratio",
    "collisions",
    "freezing",
    "pacing_mismatch",
    "plan_time_mean",
)


def _case_study_setup(args: argparse.Namespace) -> dict[str, Any]:
    """The checked inputs of ``case-study``: strategies, human models, scene, planner."""
    from ergodic_dso.navigation.humans import HUMAN_MODELS, make_human_model
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.strategies import STRATEGIES, PlannerConfig

    strategies = names("--strategies", args.strategies, STRATEGIES)
    models = names("--human-models", args.human_models, HUMAN_MODELS)
    check_out_dir(args.out, CASE_STUDY_OUTPUTS, args.force)
    try:
        scene = bottleneck(door_width=args.door_width, horizon=args.horizon)
    except ValueError as exc:
        raise UsageError(f"argument --door-width: {exc}") from exc
    try:
        planner = PlannerConfig(
            dt=scene.dt,
            horizon=args.horizon,
            n_particles=args.n_particles,
            divergence=args.divergence,
        )
    except ValueError as exc:
        raise UsageError(f"invalid planner settings: {exc}") from exc
    for model in models:  # a model whose optional library is missing fails every episode
        try:
            make_human_model(model, planner=planner)
        except ImportError as exc:
            raise UsageError(f"argument --human-models: {model!r}: {exc}") from exc
    return {"strategies": strategies, "models": models, "scene": scene, "planner": planner}


def _episode_statuses(summary: dict[str, Any], strategies: Sequence[str]) -> list[str]:
    """The status of every episode of a case-study summary (all human models)."""
    by_model = summary.get("by_human_model") or {None: summary}
    return [str(rows[s].get("status", "")) for rows in by_model.values() for s in strategies]


def _case_study(args: argparse.Namespace) -> int:
    from ergodic_dso.navigation.simulation import SimulationConfig
    from ergodic_dso.studies.case_study import run_case_study

    setup = _case_study_setup(args)
    strategies = setup["strategies"]
    summary = run_case_study(
        args.out,
        strategies,
        setup["models"],
        scene=setup["scene"],
        planner=setup["planner"],
        sim=SimulationConfig(max_time=args.max_time),
        figures=not args.no_figures,
        animation=not args.no_animation,
        progress=not args.no_progress,
    )
    print(f"{'strategy':<14}" + "".join(f"{k:>16}" for k in _TABLE_KEYS))
    for s in strategies:
        row = summary[s]
        cells = []
        for k in _TABLE_KEYS:
            v = row.get(k)
            cells.append(
                f"{v:>16.3f}" if isinstance(v, float) and math.isfinite(v) else f"{str(v):>16}"
            )
        print(f"{s:<14}" + "".join(cells))
    print(f"wrote {args.out}/summary.json")
    sys.stdout.flush()
    statuses = _episode_statuses(summary, strategies)
    failed = [s.removeprefix("failed: ") for s in statuses if s.startswith("failed")]
    if failed and len(failed) == len(statuses):
        raise RunFailed(f"all {len(statuses)} episodes failed: {failure_summary(failed)}")
    if failed:
        report(
            f"{PROG} case-study",
            f"{len(failed)} of {len(statuses)} episodes failed: {failure_summary(failed)}",
            kind="warning",
        )
    return 0


def _sweep(args: argparse.Namespace, rest: list[str]) -> int:
    from ergodic_dso.studies.sweep import main_sweep

    return main_sweep(rest, debug=args.debug)


def _pedestrians(args: argparse.Namespace, rest: list[str]) -> int:
    return main_pedestrians(rest, debug=args.debug)


#: What ``pedestrians`` writes into ``--out``: a folder holding any of these is another run's.
PEDESTRIANS_OUTPUTS = (
    "summary.json",
    "episodes.jsonl",
    "run.json",
    "episodes.png",
    "min_distance_hist.png",
)


def pedestrians_parser() -> argparse.ArgumentParser:
    """The argument parser of ``ergodic-dso pedestrians`` (its errors raise a usage error)."""
    from ergodic_dso.navigation.strategies import STRATEGIES
    from ergodic_dso.studies.crowd_eval import DEFAULT_STRATEGIES

    parser = OneLineParser(
        prog="ergodic-dso pedestrians",
        description=(
            "Replace sampled pedestrians of an ETH/UCY sequence by the robot (others "
            "replayed, predictions from the past only) and compare every strategy with "
            "the person it replaced. Writes OUT/summary.json (keyed by strategy and "
            "'human'), OUT/episodes.jsonl, OUT/run.json, OUT/episodes.png and "
            "OUT/min_distance_hist.png. A bad argument or file exits with status 2, a run "
            "whose every episode failed with status 1."
        ),
    )
    parser.add_argument(
        "--sequence", required=True, help="sequence folder (with obsmat.txt), or the file"
    )
    parser.add_argument(
        "--out",
        required=True,
        help="output folder; refused if it holds another run's outputs, unless --force",
    )
    parser.add_argument(
        "--force", action="store_true", help="overwrite the outputs of another run in --out"
    )
    parser.add_argument(
        "--strategies",
        default=",".join(DEFAULT_STRATEGIES),
        help=f"comma-separated strategies (default {','.join(DEFAULT_STRATEGIES)}; "
        f"available {','.join(STRATEGIES)})",
    )
    parser.add_argument(
        "--max-episodes", type=integer(1), default=5, help="episodes sampled (>= 1, default 5)"
    )
    parser.add_argument(
        "--seed", type=integer(0), default=0, help="seed of the episode sample (>= 0, default 0)"
    )
    parser.add_argument(
        "--horizon", type=integer(1), default=12, help="planning steps (>= 1, default 12 = 4.8 s)"
    )
    parser.add_argument(
        "--n-particles", type=integer(1), default=128, help="particles (>= 1, default 128)"
    )
    parser.add_argument(
        "--max-others", type=integer(0), default=6, help="people seen at most (>= 0, default 6)"
    )
    parser.add_argument(
        "--sensing-radius",
        type=finite_float(0.0),
        default=6.0,
        help="metres (> 0, default 6)",
    )
    parser.add_argument(
        "--pairs",
        choices=("robot", "all"),
        default="robot",
        help="collision constraints on robot-person pairs only (default) or all pairs",
    )
    parser.add_argument(
        "--max-steps",
        type=integer(1),
        default=None,
        help="stop each episode after N >= 1 plans (smoke tests)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    return parser


def _check_sequence(sequence: str, max_episodes: int, seed: int) -> Recording:
    """The recording ``sequence`` loads; a usage error unless it loads and has a track that
    makes an episode."""
    from ergodic_dso.studies.pedestrians import (
        MIN_EPISODE_DISPLACEMENT,
        MIN_EPISODE_DURATION,
        load_obsmat,
        select_episodes,
    )

    try:
        recording = load_obsmat(sequence)
    except (OSError, ValueError) as exc:
        raise UsageError(f"argument --sequence: {exc}") from exc
    if not select_episodes(recording, max_episodes=max_episodes, seed=seed):
        raise UsageError(
            f"argument --sequence: none of the {len(recording.tracks)} tracks of "
            f"{recording.name!r} makes an episode (at least {MIN_EPISODE_DURATION:g} s and "
            f"{MIN_EPISODE_DISPLACEMENT:g} m from start to goal)"
        )
    return recording


def _run_pedestrians(args: argparse.Namespace) -> int:
    from ergodic_dso.navigation.strategies import STRATEGIES
    from ergodic_dso.studies.crowd_eval import default_planner, evaluate_sequence, format_table

    strategies = names("--strategies", args.strategies, STRATEGIES)
    check_out_dir(args.out, PEDESTRIANS_OUTPUTS, args.force)
    recording = _check_sequence(args.sequence, args.max_episodes, args.seed)
    try:
        planner = default_planner(horizon=args.horizon, n_particles=args.n_particles)
    except ValueError as exc:
        raise UsageError(f"invalid planner settings: {exc}") from exc
    result = evaluate_sequence(
        args.sequence,
        strategies=strategies,
        max_episodes=args.max_episodes,
        seed=args.seed,
        planner=planner,
        progress=not args.no_progress,
        out=args.out,
        max_others=args.max_others,
        sensing_radius=args.sensing_radius,
        pairs=args.pairs,
        max_steps=args.max_steps,
        recording=recording,
    )
    print(
        f"{result['sequence']}: {len(result['pids'])} episodes (pedestrians "
        f"{', '.join(map(str, result['pids']))}), {result['seconds']:.0f} s"
    )
    print(format_table(result["summary"]))
    print(f"wrote {Path(args.out) / 'summary.json'}")
    sys.stdout.flush()
    errors = [str(r["error"]) for r in result["episodes"] if r["status"] == "failed"]
    n_runs = len(result["episodes"])
    if errors and len(errors) == n_runs:
        raise RunFailed(f"all {n_runs} runs failed: {failure_summary(errors)}")
    if errors:
        report(
            "ergodic-dso pedestrians",
            f"{len(errors)} of {n_runs} runs failed: {failure_summary(errors)}",
            kind="warning",
        )
    return 0


def main_pedestrians(argv: Sequence[str] | None = None, debug: bool = False) -> int:
    """``ergodic-dso pedestrians``: the robot in place of recorded pedestrians.

    Returns the exit status: 0, 2 for a bad argument or sequence file (one line on stderr
    naming it), 1 when every run failed. ``debug`` (or ``--debug`` in ``argv``) lets the
    exception propagate instead.
    """
    parser = pedestrians_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        report(parser.prog, str(exc))
        return EXIT_USAGE
    return run_command(parser.prog, lambda: _run_pedestrians(args), debug or args.debug)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(
        prog=PROG,
        description="Distribution space coupling for robots among people (ergodic_dso).",
    )
    p.add_argument(
        "--debug",
        dest="global_debug",
        action="store_true",
        help=_DEBUG_HELP,
    )
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser(
        "case-study",
        help="the bottleneck case study: every strategy in closed loop",
        description=(
            "The bottleneck case study: every strategy in closed loop against every human "
            "model. Writes OUT/summary.json, OUT/episodes/ and the figures. A bad argument "
            "exits with status 2, a run whose every episode failed with status 1."
        ),
    )
    c.add_argument(
        "--out",
        required=True,
        help="output folder (summary.json, episodes/, figures); refused if it holds another "
        "run's outputs, unless --force",
    )
    c.add_argument(
        "--force", action="store_true", help="overwrite the outputs of another run in --out"
    )
    c.add_argument(
        "--strategies",
        default="ptp,tsc,dsc-gaussian,dsc-particle",
        help="comma-separated strategies (default: %(default)s)",
    )
    c.add_argument(
        "--human-models",
        default="cooperative",
        help="comma-separated: cooperative, social-force, orca, constant-velocity "
        "(default: %(default)s)",
    )
    for flag, kind, default, what in _CASE_STUDY_NUMBERS:
        c.add_argument(flag, type=kind, default=default, help=f"{what}, default %(default)s)")
    c.add_argument("--divergence", default="kl", choices=["kl", "ergodic", "wasserstein"])
    c.add_argument("--no-figures", action="store_true", help="write no figures")
    c.add_argument(
        "--no-animation", action="store_true", help="write no animation (fig3_evolution.gif)"
    )
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.add_argument(
        "--debug",
        action="store_true",
        help=_DEBUG_HELP,
    )
    sub.add_parser(
        "sweep", help="batch experiments from a YAML config (see `sweep --help`)", add_help=False
    )
    sub.add_parser(
        "pedestrians",
        help="the robot in place of a recorded pedestrian (see `pedestrians --help`)",
        add_help=False,
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``ergodic-dso`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    n_debug = 0
    while n_debug < len(argv) and argv[n_debug] == "--debug":
        n_debug += 1
    if n_debug < len(argv) and argv[n_debug] in ("sweep", "pedestrians"):
        command, rest = argv[n_debug], argv[n_debug + 1 :]
        ns = argparse.Namespace(command=command, debug=n_debug > 0)
        return (_sweep if command == "sweep" else _pedestrians)(ns, rest)
    parser = build_parser()
    try:
        args, extras = parser.parse_known_args(argv)
        if extras:  # reported by the command's parser, not the top-level one
            prog = f"{PROG} {args.command}"
            raise UsageError(
                f"unrecognized arguments: {' '.join(extras)} (see {prog} --help)", prog=prog
            )
    except UsageError as exc:
        report(exc.prog or PROG, str(exc))
        return EXIT_USAGE
    debug = args.global_debug or args.debug
    return run_command(f"{PROG} {args.command}", lambda: _case_study(args), debug)


if __name__ == "__main__":
    sys.exit(main())
