"""The CrowdNav-protocol study: one seeded case as a sweep run, and the table of a sweep.

:func:`run_crowdnav_episode` is the sweep runner ``crowdnav``
(:data:`~ergodic_dso.studies.sweep.RUNNERS`; the configs ``experiments/crowdnav_*.yaml``):
test case ``seed = i`` of a setting (generated with ``numpy`` seed ``100 + i``,
:func:`~ergodic_dso.navigation.crowdnav.scenarios.case_seed`), one policy in the
closed loop (:func:`~ergodic_dso.navigation.loop.closed_loop` in a
:class:`~ergodic_dso.navigation.crowdnav.world.CrowdNavWorld`), and the CrowdNav metrics
(:func:`~ergodic_dso.navigation.crowdnav.metrics.crowdnav_outcome`) with the planning time.

:func:`crowdnav_summary` reads a sweep's records into one row per group (by default per
policy) with 95 % confidence intervals:

* success, collision and timeout rates: Wilson score intervals (:func:`wilson_interval`);
* navigation time, path length and RMS jerk over the *successful* episodes, and planning
  time over all: Student-t intervals of the mean (:func:`t_interval`);
* frequency of being in danger, pooled as CrowdNav pools it (danger steps over all steps of
  all episodes): a percentile bootstrap over episodes (:func:`bootstrap_ratio`, seeded).

:func:`crowdnav_table` writes the rows as Markdown, :func:`plot_crowdnav_summary` draws them
and :func:`plot_crowdnav_episode` draws one episode. From the shell::

    ergodic-dso sweep experiments/crowdnav_circle.yaml --out results/crowdnav_circle
    python -m ergodic_dso.studies.crowdnav results/crowdnav_circle --figure summary.png
"""

from __future__ import annotations

import argparse
import inspect
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from scipy import stats

from ergodic_dso.navigation.crowdnav import (
    CrowdNavConfig,
    CrowdNavWorld,
    case_seed,
    crowdnav_outcome,
    generate_case,
    make_policy,
)
from ergodic_dso.navigation.loop import closed_loop
from ergodic_dso.navigation.planning import PlannerConfig
from ergodic_dso.navigation.records import Episode
from ergodic_dso.navigation.strategies import STRATEGIES
from ergodic_dso.solvers import ensure_compiled
from ergodic_dso.studies.episodes import ExperimentStrategy
from ergodic_dso.studies.plotting import (
    HUMAN_COLOR,
    ROBOT_COLOR,
    draw_trajectory,
    save_figure,
    strategy_color,
)
from ergodic_dso.studies.sweep import load_records, summary_table

__all__ = [
    "RATE_KEYS",
    "bootstrap_ratio",
    "crowdnav_summary",
    "crowdnav_table",
    "main",
    "plot_crowdnav_episode",
    "plot_crowdnav_summary",
    "run_crowdnav_episode",
    "simulate_crowdnav_episode",
    "t_interval",
    "wilson_interval",
]

#: The rates of the summary (each with a Wilson interval).
RATE_KEYS = ("success", "collision", "timeout")


# --------------------------------------------------------------------------- one case


def simulate_crowdnav_episode(**params: Any) -> tuple[Episode, dict[str, Any]]:
    """Run test case ``seed`` of a setting with one policy; takes the parameters of
    :func:`run_crowdnav_episode` and returns the
    :class:`~ergodic_dso.navigation.records.Episode` (with its plans, for figures) and its
    metrics."""
    try:
        bound = inspect.signature(run_crowdnav_episode).bind(**params)
    except TypeError as exc:
        raise TypeError(f"simulate_crowdnav_episode: {exc}") from None
    bound.apply_defaults()
    return _simulate(dict(bound.arguments))


def _simulate(a: dict[str, Any]) -> tuple[Episode, dict[str, Any]]:
    """:func:`simulate_crowdnav_episode` from every argument of :func:`run_crowdnav_episode`,
    by name."""
    if a["threads"] is not None:
        torch.set_num_threads(int(a["threads"]))
    config = CrowdNavConfig(
        scenario=a["scenario"], n_humans=a["n_humans"], human_model=a["human"],
        robot_visible=bool(a["robot_visible"]), **dict(a["setting"] or {}),
    )
    planner_kw = {"seed": int(a["seed"]), "n_particles": int(a["n_particles"])}
    planner_kw.update(a["planner"] or {})
    planner_kw["dt"] = config.dt
    planner_kw.setdefault("horizon", int(a["horizon"]))
    cfg = PlannerConfig(**planner_kw)
    if a["policy"] in STRATEGIES:  # no timed plan carries numba's compile or cache load
        ensure_compiled()
    case = generate_case(config, case_seed(a["seed"]))
    world = CrowdNavWorld(config, case, cfg, a["prediction"])
    policy = make_policy(a["policy"], cfg, **dict(a["policy_kwargs"] or {}))
    if a["max_humans"] is not None:
        if a["policy"] not in STRATEGIES:
            raise ValueError(
                f"max_humans applies to the strategies, not to policy {a['policy']!r}"
            )
        policy = ExperimentStrategy(
            policy, case.human_goals, np.full(case.n_humans, config.human_speed),
            max_humans=a["max_humans"],
        )
    ep = closed_loop(
        policy, world.robot, world, config.dt, config.n_steps,
        goal_tolerance=config.robot_radius,
    )
    out = crowdnav_outcome(
        ep.times, ep.robot_path, ep.human_paths, case.robot_goal, config.robot_radius,
        config.human_radius, config.time_limit, config.discomfort_dist,
    )
    secs = [plan.diagnostics.get("seconds", math.nan) for plan in ep.plans]
    out["plan_time_mean"] = float(np.mean(secs)) if secs else math.nan
    out["plan_time_max"] = float(np.max(secs)) if secs else math.nan
    ok = ("converged", "unconstrained", "reactive")
    out["unconverged_plans"] = float(
        sum(plan.diagnostics.get("status") not in ok for plan in ep.plans)
    )
    out["stopped_plans"] = float(sum(bool(plan.diagnostics.get("stopped")) for plan in ep.plans))
    out["case_seed"] = float(case.seed)
    out["status"] = ep.status
    ep.metrics = out
    ep.source = {"case_seed": case.seed, "setting": config}
    return ep, out


def run_crowdnav_episode(
    policy: str = "orca",
    scenario: str = "circle",
    n_humans: int = 5,
    human: str = "orca",
    robot_visible: bool = False,
    seed: int = 0,
    prediction: str = "constant-velocity",
    horizon: int = 8,
    n_particles: int = 64,
    planner: Mapping[str, Any] | None = None,
    policy_kwargs: Mapping[str, Any] | None = None,
    max_humans: int | None = None,
    setting: Mapping[str, Any] | None = None,
    threads: int | None = 1,
    label: str | None = None,
) -> dict[str, Any]:
    """One CrowdNav test case with one policy (the sweep runner ``crowdnav``).

    Parameters
    ----------
    policy : a name of :data:`~ergodic_dso.navigation.crowdnav.policies.POLICIES`:
        ``orca``, ``social-force`` (the reactive baselines), ``ptp`` (with the default
        constant-velocity predictions: constant-velocity prediction then planning), ``tsc``,
        ``dsc-gaussian``, ``dsc-particle``, ``ibr``
    scenario : ``circle`` or ``square``
    n_humans : int, people (5, 10, 20)
    human : ``orca`` or ``social-force``, the people's model
    robot_visible : bool, whether the people react to the robot (default: invisible)
    seed : int, the test case's index ``i`` (generated with seed ``100 + i``); also the
        planner's seed (particle draws)
    prediction : ``constant-velocity`` (default: the robot sees positions and velocities) or
        ``goal`` (the straight line to each person's true goal)
    horizon : int, planning horizon (steps of 0.25 s)
    n_particles : int, particles per agent of ``dsc-particle`` / ``ibr``
    planner : other :class:`~ergodic_dso.navigation.planning.PlannerConfig` fields
        (``motion``, ``passing_sides``, ...); ``dt`` is always the setting's
    policy_kwargs : options of a baseline's model (e.g. ``radius_margin`` of ORCA)
    max_humans : int, optional, couple a strategy with its nearest people only
    setting : other :class:`~ergodic_dso.navigation.crowdnav.scenarios.CrowdNavConfig`
        fields (``time_limit``, ``circle_radius``, ...)
    threads : int, torch intra-op threads (None leaves them)
    label : str, optional, a name for the tables (e.g. ``cv-ptp``); not used by the run

    Returns
    -------
    dict: the keys of :data:`~ergodic_dso.navigation.crowdnav.metrics.OUTCOME_KEYS`, plus
    ``plan_time_mean`` / ``plan_time_max`` (s per call), ``unconverged_plans`` and
    ``stopped_plans`` (calls whose solver did not converge / whose plan was not executed),
    ``case_seed`` and ``status`` (the loop's: ``reached``, ``collision`` or ``timeout``).
    """
    return _simulate(dict(locals()))[1]


# --------------------------------------------------------------------------- statistics


def _confidence(confidence: float) -> float:
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    return float(confidence)


def wilson_interval(k: float, n: int, confidence: float = 0.95) -> tuple[float, float]:
    r"""Wilson score interval of a rate ``k / n``:

    .. math::

        \frac{\hat p + z^2 / 2n \pm z \sqrt{\hat p (1 - \hat p) / n + z^2 / 4 n^2}}
        {1 + z^2 / n}, \qquad z = \Phi^{-1}\big(\tfrac{1 + c}{2}\big).

    Returns ``(nan, nan)`` for ``n = 0``.
    """
    c = _confidence(confidence)
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return math.nan, math.nan
    z = float(stats.norm.ppf(0.5 + c / 2))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def t_interval(values: Iterable[float], confidence: float = 0.95) -> tuple[float, float, float]:
    r"""Mean and Student-t interval ``mean -/+ t_{n-1} s / sqrt(n)`` of the finite
    ``values``; ``(mean, nan, nan)`` for one value, all NaN for none."""
    c = _confidence(confidence)
    a = np.asarray([float(v) for v in values if v is not None], dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(a.mean())
    if a.size == 1:
        return mean, math.nan, math.nan
    half = float(stats.t.ppf(0.5 + c / 2, a.size - 1)) * float(a.std(ddof=1)) / math.sqrt(a.size)
    return mean, mean - half, mean + half


def bootstrap_ratio(
    num: Sequence[float],
    den: Sequence[float],
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """``sum(num) / sum(den)`` and its percentile bootstrap interval, resampling the
    ``(num_i, den_i)`` pairs (episodes) ``n_boot`` times with ``default_rng(seed)``."""
    c = _confidence(confidence)
    x, y = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"num and den must be 1-D of the same length, got {x.shape}, {y.shape}")
    if x.size == 0 or y.sum() <= 0:
        return math.nan, math.nan, math.nan
    ratio = float(x.sum() / y.sum())
    idx = np.random.default_rng(seed).integers(0, x.size, size=(int(n_boot), x.size))
    ys = y[idx].sum(axis=1)
    boots = x[idx].sum(axis=1)[ys > 0] / ys[ys > 0]
    lo, hi = np.quantile(boots, [0.5 - c / 2, 0.5 + c / 2])
    return ratio, float(lo), float(hi)


# --------------------------------------------------------------------------- summary


def _rows(records: Any) -> list[dict]:
    if isinstance(records, (str, Path)):
        records = load_records(records)
    return summary_table(records)


def crowdnav_summary(
    records: Any, by: Sequence[str] = ("policy",), confidence: float = 0.95
) -> list[dict[str, Any]]:
    """One row per group of a CrowdNav sweep (see the module docstring).

    Parameters
    ----------
    records : a sweep directory, its records, or a :class:`~ergodic_dso.studies.sweep.SweepResult`
    by : params (dotted for nested ones) to group by
    confidence : level of every interval

    Returns
    -------
    list of dict, sorted by the ``by`` values: the ``by`` values, ``n`` (ok runs),
    ``n_failed``; per rate ``r`` of :data:`RATE_KEYS` ``r``, ``r_lo``, ``r_hi``;
    ``navigation_time``, ``path_length``, ``rms_jerk`` (over successes) and
    ``plan_time_mean`` (over all), each with ``_lo``, ``_hi``; ``danger_frequency`` with
    ``_lo``, ``_hi`` (pooled, bootstrap).
    """
    rows = _rows(records)
    groups: dict[tuple, list[dict]] = {}
    failed: dict[tuple, int] = {}
    for r in rows:
        key = tuple(str(r.get(b)) for b in by)
        if r["status"] == "ok":
            groups.setdefault(key, []).append(r)
        else:
            failed[key] = failed.get(key, 0) + 1
    out = []
    for key in sorted(set(groups) | set(failed)):
        g = groups.get(key, [])
        row: dict[str, Any] = dict(zip(by, key, strict=True))
        n = len(g)
        row["n"], row["n_failed"] = n, failed.get(key, 0)
        for rate in RATE_KEYS:
            k = sum(float(r[rate]) for r in g)
            row[rate] = k / n if n else math.nan
            row[f"{rate}_lo"], row[f"{rate}_hi"] = wilson_interval(k, n, confidence)
        wins = [r for r in g if float(r["success"]) == 1.0]
        for m in ("navigation_time", "path_length", "rms_jerk"):
            row[m], row[f"{m}_lo"], row[f"{m}_hi"] = t_interval(
                [r.get(m) for r in wins], confidence
            )
        row["plan_time_mean"], row["plan_time_mean_lo"], row["plan_time_mean_hi"] = t_interval(
            [r.get("plan_time_mean") for r in g], confidence
        )
        d = bootstrap_ratio(
            [float(r["danger_steps"]) for r in g], [float(r["steps"]) for r in g], confidence
        )
        row["danger_frequency"], row["danger_frequency_lo"], row["danger_frequency_hi"] = d
        out.append(row)
    return out


def _ci(row: Mapping[str, Any], key: str, digits: int, scale: float = 1.0) -> str:
    v, lo, hi = (row.get(k) for k in (key, f"{key}_lo", f"{key}_hi"))
    if v is None or not math.isfinite(v):
        return "n/a"
    if lo is None or not math.isfinite(lo):
        return f"{v * scale:.{digits}f}"
    return f"{v * scale:.{digits}f} [{lo * scale:.{digits}f}, {hi * scale:.{digits}f}]"


def crowdnav_table(rows: Sequence[Mapping[str, Any]], by: Sequence[str] = ("policy",)) -> str:
    """The rows of :func:`crowdnav_summary` as a Markdown table: value [95 % interval]."""
    head = [*by, "n", "success", "collision", "timeout", "nav. time (s)", "danger freq.",
            "path (m)", "RMS jerk (m/s³)", "plan time (ms)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        n = f"{r['n']}" + (f" (+{r['n_failed']} failed)" if r.get("n_failed") else "")
        cells = [str(r[b]) for b in by] + [n]
        cells += [_ci(r, k, 2) for k in RATE_KEYS]
        cells += [_ci(r, "navigation_time", 2), _ci(r, "danger_frequency", 3),
                  _ci(r, "path_length", 2), _ci(r, "rms_jerk", 1),
                  _ci(r, "plan_time_mean", 1, 1e3)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _figure(figsize: tuple[float, float]) -> Figure:
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def plot_crowdnav_summary(
    rows: Sequence[Mapping[str, Any]],
    path: str | Path | None = None,
    by: Sequence[str] = ("policy",),
    title: str | None = None,
) -> Figure:
    """Two panels: the three rates per group with their Wilson intervals, and the
    navigation time over successes with its t interval; saved as a PNG at ``path``."""
    many = len(rows) > 6  # wider, with steeper labels, so that long names stay apart
    fig = _figure((max(10.0, 1.1 * len(rows) + 2.0), 5.0 if many else 3.8))
    ax_r, ax_t = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2.2, 1]})
    labels = [" / ".join(str(r[b]) for b in by) for r in rows]
    x = np.arange(len(rows))
    width = 0.26
    colours = {"success": "#2e7d32", "collision": "#c62828", "timeout": "#9e9e9e"}
    for j, rate in enumerate(RATE_KEYS):
        v = np.array([r[rate] for r in rows], dtype=float)
        lo = np.array([r[f"{rate}_lo"] for r in rows], dtype=float)
        hi = np.array([r[f"{rate}_hi"] for r in rows], dtype=float)
        ax_r.bar(x + (j - 1) * width, v, width, color=colours[rate], label=rate,
                 yerr=np.clip(np.stack([v - lo, hi - v]), 0.0, None), capsize=3)
    if many:
        ax_r.set_xticks(x, labels, rotation=45, ha="right", rotation_mode="anchor")
    else:
        ax_r.set_xticks(x, labels, rotation=20, ha="right")
    ax_r.set_ylim(0, 1.05)
    ax_r.set_ylabel("rate (95 % Wilson)")
    ax_r.legend(frameon=False, ncol=3, loc="upper center")
    for i, r in enumerate(rows):
        v = r["navigation_time"]
        if not math.isfinite(v):
            continue
        lo, hi = r["navigation_time_lo"], r["navigation_time_hi"]
        err = None if not math.isfinite(lo) else [[max(v - lo, 0.0)], [max(hi - v, 0.0)]]
        ax_t.bar(i, v, 0.6, color=strategy_color(labels[i].split(" / ")[0], i), yerr=err,
                 capsize=3)
    # (the narrower panel: steeper labels so that long names do not run into each other)
    ax_t.set_xticks(x, labels, rotation=45, ha="right", rotation_mode="anchor")
    ax_t.set_ylabel("navigation time over successes (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def _draw_episode(ax: Any, ep: Episode, title: str | None) -> None:
    sc = ep.scene
    radii = sc.radii.detach().cpu().double().numpy()
    goal = sc.goals[0].detach().cpu().double().numpy()
    for h in range(ep.human_paths.shape[0]):
        draw_trajectory(ax, ep.human_paths[h], HUMAN_COLOR, linewidth=1.0,
                        label="people" if h == 0 else None)
        ax.add_patch(Circle(ep.human_paths[h, -1], radii[1 + h], fill=False,
                            color=HUMAN_COLOR))
    draw_trajectory(ax, ep.robot_path, ROBOT_COLOR, label=f"robot ({ep.strategy})")
    ax.add_patch(Circle(ep.robot_path[-1], radii[0], fill=False, color=ROBOT_COLOR))
    ax.plot(*goal, "*", color=ROBOT_COLOR, markersize=12)
    ax.set_aspect("equal")
    ax.legend(frameon=False, loc="upper right", fontsize=8)
    outcome = ep.metrics.get("outcome", ep.status) if ep.metrics else ep.status
    ax.set_title(title or f"{ep.strategy}: {outcome} at {ep.times[-1]:.2f} s")


def plot_crowdnav_episode(
    ep: Episode | Sequence[Episode],
    path: str | Path | None = None,
    title: str | Sequence[str] | None = None,
) -> Figure:
    """One episode, or several side by side: the people's paths (orange, their bodies at
    the end), the robot's (blue, its body at the end: at the collision after one) and its
    goal (star); saved as a PNG at ``path``."""
    eps = [ep] if isinstance(ep, Episode) else list(ep)
    titles = [title] * len(eps) if title is None or isinstance(title, str) else list(title)
    fig = _figure((5.0 * len(eps), 5.0))
    axes = np.atleast_1d(fig.subplots(1, len(eps)))
    for ax, e, t in zip(axes, eps, titles, strict=True):
        _draw_episode(ax, e, t)
    fig.tight_layout()
    return save_figure(fig, path)


# --------------------------------------------------------------------------- command line


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ergodic_dso.studies.crowdnav DIR [DIR ...] [--by policy,...]
    [--cases START:STOP] [--figure PNG]``: the table of one or more sweeps' records (only
    the cases ``START <= seed < STOP`` with ``--cases``)."""
    ap = argparse.ArgumentParser(
        prog="python -m ergodic_dso.studies.crowdnav",
        description="Summary table (95 %% intervals) of CrowdNav sweep records.",
    )
    ap.add_argument("dirs", nargs="+", help="sweep output folders (records.jsonl)")
    ap.add_argument("--by", default="policy", help="comma-separated params to group by")
    ap.add_argument("--cases", help="START:STOP, only the cases START <= seed < STOP")
    ap.add_argument("--figure", help="also draw the summary as a PNG here")
    args = ap.parse_args(argv)
    by = [b.strip() for b in args.by.split(",") if b.strip()]
    records: list[dict] = []
    for d in args.dirs:
        records.extend(load_records(d))
    if args.cases:
        try:
            start, stop = (int(v) for v in args.cases.split(":"))
        except ValueError:
            ap.error(f"--cases must be START:STOP (ints), got {args.cases!r}")
        records = [r for r in records if start <= int(r["params"].get("seed", -1)) < stop]
    rows = crowdnav_summary(records, by)
    print(crowdnav_table(rows, by))
    if args.figure:
        plot_crowdnav_summary(rows, args.figure, by)
    return 0


if __name__ == "__main__":
    sys.exit(main())
