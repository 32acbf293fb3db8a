"""The ``ergodic-dso`` console command.

Subcommands: ``case-study`` (the paper's bottleneck, every strategy), ``sweep`` (a batch of
runs from a YAML config) and ``pedestrians`` (the robot in place of a recorded person).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence


def _case_study(args: argparse.Namespace) -> int:
    from ergodic_dso.navigation.scenes import bottleneck
    from ergodic_dso.navigation.simulation import SimulationConfig
    from ergodic_dso.navigation.strategies import STRATEGIES, PlannerConfig
    from ergodic_dso.studies.case_study import run_case_study

    strategies = [s.strip() for s in args.strategies.split(",") if s.strip()]
    for s in strategies:
        if s not in STRATEGIES:
            print(
                f"error: unknown strategy {s!r}; choose from {sorted(STRATEGIES)}", file=sys.stderr
            )
            return 2
    models = [m.strip() for m in args.human_models.split(",") if m.strip()]
    scene = bottleneck(door_width=args.door_width, horizon=args.horizon)
    planner = PlannerConfig(
        dt=scene.dt, horizon=args.horizon, n_particles=args.n_particles, divergence=args.divergence
    )
    summary = run_case_study(
        args.out,
        strategies,
        models,
        scene=scene,
        planner=planner,
        sim=SimulationConfig(max_time=args.max_time),
        figures=not args.no_figures,
        animation=not args.no_animation,
        progress=not args.no_progress,
    )
    keys = (
        "time_to_goal",
        "door_time_gap",
        "min_separation",
        "detour_ratio",
        "collisions",
        "freezing",
        "pacing_mismatch",
        "plan_time_mean",
    )
    print(f"{'strategy':<14}" + "".join(f"{k:>16}" for k in keys))
    for s in strategies:
        row = summary[s]
        cells = []
        for k in keys:
            v = row.get(k)
            cells.append(
                f"{v:>16.3f}" if isinstance(v, float) and math.isfinite(v) else f"{str(v):>16}"
            )
        print(f"{s:<14}" + "".join(cells))
    print(f"wrote {args.out}/summary.json")
    return 0


def _sweep(args: argparse.Namespace, rest: list[str]) -> int:
    from ergodic_dso.studies.sweep import main_sweep

    return main_sweep(rest)


def _pedestrians(args: argparse.Namespace, rest: list[str]) -> int:
    from ergodic_dso.studies.crowd_eval import main_pedestrians

    return main_pedestrians(rest)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ergodic-dso",
        description="Distribution space coupling for robots among people (ergodic_dso).",
    )
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser(
        "case-study", help="the bottleneck case study: every strategy in closed loop"
    )
    c.add_argument("--out", required=True, help="output directory (summary.json, figures)")
    c.add_argument(
        "--strategies",
        default="ptp,tsc,dsc-gaussian,dsc-particle",
        help="comma-separated strategies (default: %(default)s)",
    )
    c.add_argument(
        "--human-models",
        default="cooperative",
        help="comma-separated: cooperative, social-force, orca, constant-velocity",
    )
    c.add_argument(
        "--max-time",
        type=float,
        default=20.0,
        help="episode time limit (s, default %(default)s)",
    )
    c.add_argument("--horizon", type=int, default=25, help="planning horizon (steps)")
    c.add_argument("--door-width", type=float, default=1.8, help="door width (m)")
    c.add_argument(
        "--n-particles",
        type=int,
        default=256,
        help="particles for dsc-particle (default %(default)s)",
    )
    c.add_argument("--divergence", default="kl", choices=["kl", "ergodic", "wasserstein"])
    c.add_argument("--no-figures", action="store_true")
    c.add_argument("--no-animation", action="store_true")
    c.add_argument("--no-progress", action="store_true")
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
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("sweep", "pedestrians"):
        ns = argparse.Namespace(command=argv[0])
        return (_sweep if argv[0] == "sweep" else _pedestrians)(ns, argv[1:])
    args = build_parser().parse_args(argv)
    if args.command == "case-study":
        return _case_study(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
