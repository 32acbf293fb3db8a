"""The case study on variants of the door: does what it shows hold beyond the default scene?

Each variant is the bottleneck of ``ergodic-dso case-study`` with one thing changed, run
with every strategy against the cooperative person on the planner's defaults:

* ``offset``: the person walks 0.5 m to the side of the centre line, from (5, 0.5) to
  (-5, 0.5);
* ``swapped-speeds``: the robot prefers 1.2 m/s and the person 1.0 (the default is the
  other way round);
* ``wide-door``: a 3 m door instead of 1.8 m;
* ``off-centre``: both agents off the centre line, the robot from (-5, -1) to (5, 1), the
  person from (5, -0.8) to (-5, 1.2);
* ``default``: the case study's own scene (not run unless named; ``--case-study DIR`` reads
  the summary that ``make case-study`` wrote instead);
* ``nudged``: eight copies of the default scene with the robot's start moved across the
  centre line by a few nanometres to a micrometre (``nudge+1e-09`` ... ``nudge+1e-06``; not
  run unless named). Nothing a person could see changes; what changes is the round-off of
  every solve, so these show which outcomes are properties of the scene and which are
  the branch one run's round-off picked.

Usage::

    python experiments/case_study_variants.py --out results/variants

writes ``results/variants/<variant>/`` (the case study's ``summary.json`` and episodes, no
figures) and prints one Markdown table of every variant and strategy, then the checks of
the issue on plans that are motions per variant. A variant whose ``summary.json`` exists
is read, not run again (``--force`` runs it again). ``--variants`` and ``--strategies``
take comma-separated subsets.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from ergodic_dso.navigation.scenes import bottleneck
from ergodic_dso.studies.case_study import CASE_STUDY_STRATEGIES, run_case_study

VARIANTS = {
    "default": {},
    "offset": dict(human_start=(5.0, 0.5), human_goal=(-5.0, 0.5)),
    "swapped-speeds": dict(speeds=(1.2, 1.0)),
    "wide-door": dict(door_width=3.0),
    "off-centre": dict(
        robot_start=(-5.0, -1.0), robot_goal=(5.0, 1.0),
        human_start=(5.0, -0.8), human_goal=(-5.0, 1.2),
    ),
}
#: the robot's start moved across the centre line (m), for the ``nudged`` variants
NUDGES = (1e-9, -1e-9, 3e-9, -3e-9, 1e-8, -1e-8, 1e-7, 1e-6)
VARIANTS.update({f"nudge{d:+.0e}": dict(robot_start=(-5.0, d)) for d in NUDGES})
#: names that stand for several variants on the command line
GROUPS = {"nudged": [f"nudge{d:+.0e}" for d in NUDGES]}

COLUMNS = (
    ("time_to_goal", "time to goal (s)"),
    ("door_time_gap", "door gap (s)"),
    ("min_separation", "min separation (m)"),
    ("collisions", "collisions"),
    ("wall_contacts", "wall contacts"),
    ("retreat", "retreat (m)"),
    ("peak_accel", "peak accel (m/s²)"),
    ("rms_jerk", "RMS jerk (m/s³)"),
    ("plan_speed_robot", "plan speed robot (m/s)"),
    ("plan_speed_human", "plan speed person (m/s)"),
    ("plan_min_distance", "plan min distance (m)"),
    ("plan_time_mean", "plan time mean (ms)"),
)


def _cell(key: str, value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if isinstance(value, float) and math.isinf(value):
        return "never"
    if key == "plan_time_mean":
        return f"{1000 * value:.0f}"
    if key in ("collisions", "wall_contacts"):
        return f"{value:.0f}"
    return f"{value:.2f}"


def speed_limits(variant: str) -> tuple[float, float]:
    """The robot's and the person's speed limits in ``variant`` (preferred speed times the
    scene's ``max_speed_factor``)."""
    scene = bottleneck(**VARIANTS[variant])
    lim = scene.speeds * scene.max_speed_factor
    return float(lim[0]), float(lim[1])


def checks(summary: dict, limits: tuple[float, float]) -> list[tuple[str, bool]]:
    """The claims of the issue on plans that are motions, on one variant's summary;
    ``limits``: the robot's and the person's speed limits (m/s)."""
    s = {k: v for k, v in summary.items() if not k.startswith("_")}

    def m(name, key):
        return s.get(name, {}).get(key, math.nan)

    out = []
    for name in s:
        out.append((f"{name}: no contact, no wall contact",
                    m(name, "collisions") == 0 and m(name, "wall_contacts") == 0))
        out.append((f"{name}: plans within the speed limits",
                    m(name, "plan_speed_robot") <= limits[0] * 1.001
                    and m(name, "plan_speed_human") <= limits[1] * 1.001))
        out.append((f"{name}: planned intents at least 0.6 m apart",
                    m(name, "plan_min_distance") >= 0.6))
    for name in ("dsc-gaussian", "dsc-particle"):
        if name in s:
            out.append((f"{name}: reaches within 14 s", m(name, "time_to_goal") <= 14.0))
            out.append((f"{name}: crosses the door within 1.5 s of the person",
                        m(name, "door_time_gap") <= 1.5))
            out.append((f"{name}: backs away at most 0.5 m", m(name, "retreat") <= 0.5))
    if "ptp" in s and "dsc-gaussian" in s:
        out.append(("ptp arrives later than dsc-gaussian (or never)",
                    m("ptp", "time_to_goal") > m("dsc-gaussian", "time_to_goal")))
    if "tsc" in s and "dsc-gaussian" in s:
        out.append(("tsc has the higher peak acceleration",
                    m("tsc", "peak_accel") > m("dsc-gaussian", "peak_accel")))
        out.append(("dsc-gaussian has the lower RMS jerk",
                    m("dsc-gaussian", "rms_jerk") < m("tsc", "rms_jerk")))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/variants")
    ap.add_argument(
        "--variants",
        default=",".join(v for v in VARIANTS if v != "default" and not v.startswith("nudge")),
        help="comma-separated variants (or 'nudged', the eight nudged starts)",
    )
    ap.add_argument(
        "--case-study", default=None, metavar="DIR",
        help="also read and check the default scene's summary.json in DIR (the output of "
        "`make case-study`) instead of running it",
    )
    ap.add_argument("--strategies", default=",".join(CASE_STUDY_STRATEGIES))
    ap.add_argument("--force", action="store_true", help="run variants again")
    args = ap.parse_args(argv)
    names = [n for v in args.variants.split(",") if v for n in GROUPS.get(v, [v])]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        ap.error(f"--variants: unknown {unknown}; known {sorted(VARIANTS)}")
    strategies = [s for s in args.strategies.split(",") if s]
    summaries = {}
    if args.case_study:
        summaries["default"] = json.loads((Path(args.case_study) / "summary.json").read_text())
    for v in names:
        out = Path(args.out) / v
        path = out / "summary.json"
        if path.exists() and not args.force:
            summaries[v] = json.loads(path.read_text())
            continue
        summaries[v] = run_case_study(
            out, strategies, scene=bottleneck(**VARIANTS[v]), figures=False, progress=False
        )
        print(f"{v}: {summaries[v]['_meta']['seconds']:.0f} s", flush=True)
    head = ["variant", "strategy", *(label for _, label in COLUMNS)]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for v, summary in summaries.items():
        for name, row in summary.items():
            if name.startswith("_") or name == "by_human_model":
                continue
            cells = [_cell(k, row.get(k)) for k, _ in COLUMNS]
            print("| " + " | ".join([v, f"`{name}`", *cells]) + " |")
    print()
    for v, summary in summaries.items():
        found = checks(summary, speed_limits(v))
        failed = [c for c, ok in found if not ok]
        print(f"{v}: {len(found) - len(failed)} of {len(found)} checks hold"
              + ("" if not failed else "; not: " + "; ".join(failed)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
