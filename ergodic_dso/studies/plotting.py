"""Figures of the paper and of the experiments, with matplotlib.

Every function draws on :class:`matplotlib.figure.Figure` objects that are *not* registered
with :mod:`matplotlib.pyplot`, rendered by the Agg canvas: nothing here changes the global
backend, opens a window or leaks figures, so the module is safe on headless machines and in
tests. Functions that take a ``path`` save a PNG there (``dpi=120``, tight bounding box),
creating the parent folders.

=============================  ============================================================
:func:`draw_scene`             walls, room bounds and doors on an axes
:func:`draw_preference`        intent crosses, flexibility ellipses, envelope, particles
:func:`draw_trajectory`        a path as a solid line with an arrow head
:func:`figure_preferences`     paper Figure 1: preferences per step (crosses and ellipses)
:func:`figure_strategies`      paper Figure 2: planned and predicted trajectories per strategy
:func:`figure_evolution`       paper Figure 3: snapshots of the preferences in an episode
:func:`animate_episode`        an episode with its plans, as a GIF (or MP4)
:func:`figure_metrics`         bar charts of metrics per strategy
:func:`figure_flexibility`     predicted vs realised human flexibility, robot flexibility
=============================  ============================================================

Colours are shared by every figure: the robot is :data:`ROBOT_COLOR` (blue), people are
:data:`HUMAN_COLOR` (orange), strategies in metric charts use :data:`STRATEGY_COLORS`.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from matplotlib.animation import FFMpegWriter, PillowWriter
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Ellipse, Patch, Rectangle

from ergodic_dso.distributions.base import Preference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.distributions.particles import ParticlePreference

__all__ = [
    "HUMAN_COLOR",
    "ROBOT_COLOR",
    "STRATEGY_CAPTIONS",
    "STRATEGY_COLORS",
    "animate_episode",
    "draw_preference",
    "draw_scene",
    "draw_trajectory",
    "figure_evolution",
    "figure_flexibility",
    "figure_intents",
    "figure_metrics",
    "figure_preferences",
    "figure_strategies",
    "save_figure",
    "strategy_color",
]

#: The robot's colour in every figure.
ROBOT_COLOR = "#1f5fa8"
#: The people's colour in every figure.
HUMAN_COLOR = "#e8780c"
#: Wall fill and edge colours.
WALL_COLOR = "#b0b0b0"
WALL_EDGE = "#6e6e6e"
#: Door marker colour.
DOOR_COLOR = "#2e8b57"

#: Short captions of the strategies (paper, section II), used in panel titles.
STRATEGY_CAPTIONS: dict[str, str] = {
    "ptp": "prediction then planning",
    "tsc": "trajectory space coupling",
    "dsc": "distribution space coupling",
    "dsc-gaussian": "distribution space coupling (Gaussian)",
    "dsc-particle": "distribution space coupling (particles)",
    "ibr": "iterative best response",
}

#: Colours of the strategies in metric and flexibility charts (distinct from the agents').
STRATEGY_COLORS: dict[str, str] = {
    "ptp": "#7f7f7f",
    "tsc": "#8c5fb8",
    "dsc": "#2a9d5c",
    "dsc-gaussian": "#2a9d5c",
    "dsc-particle": "#1b7f8c",
    "ibr": "#a0522d",
}
_EXTRA_COLORS = ("#c2185b", "#6b8e23", "#455a64", "#d4a017", "#5d4037", "#00897b")

SAVE_DPI = 120
_PANEL_WIDTH = 4.2  # inches per room panel
_STACK_ASPECT = 0.35  # views flatter than this are stacked in a column


# ----------------------------------------------------------------------------- helpers
def _np(x: Any) -> np.ndarray:
    """``x`` (tensor or array-like) as a float64 numpy array, detached and on the CPU."""
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def _new_figure(figsize: tuple[float, float], **kwargs: Any) -> Figure:
    """A figure outside pyplot, with an Agg canvas (headless, never leaks)."""
    fig = Figure(figsize=figsize, **kwargs)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path | None) -> Figure:
    """Save ``fig`` as a PNG at ``path`` (``dpi=120``, tight box), creating parent folders.

    Does nothing when ``path`` is ``None``. Returns ``fig``.
    """
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=SAVE_DPI, bbox_inches="tight")
    return fig


def strategy_color(name: str, index: int = 0) -> str:
    """The colour of a strategy: :data:`STRATEGY_COLORS`, or a fallback palette by index."""
    if name in STRATEGY_COLORS:
        return STRATEGY_COLORS[name]
    base = name.split("-")[0]
    if base in STRATEGY_COLORS:
        return STRATEGY_COLORS[base]
    return _EXTRA_COLORS[index % len(_EXTRA_COLORS)]


def _agent_color(name: str, index: int) -> str:
    low = name.lower()
    if "robot" in low:
        return ROBOT_COLOR
    if any(w in low for w in ("human", "pedestrian", "person", "people")):
        return HUMAN_COLOR
    return (ROBOT_COLOR, HUMAN_COLOR, *_EXTRA_COLORS)[index % (2 + len(_EXTRA_COLORS))]


def _strategy_title(name: str, titles: Mapping[str, str] | None) -> str:
    if titles is not None and name in titles:
        return titles[name]
    caption = STRATEGY_CAPTIONS.get(name)
    return f"{name}: {caption}" if caption else name


View = tuple[float, float, float, float]


def _room_figsize(
    view: View | None,
    ncols: int,
    nrows: int = 1,
    extra_h: float = 0.6,
    panel_width: float = _PANEL_WIDTH,
) -> tuple[float, float]:
    """Figure size for a grid of room panels showing ``view = (xmin, xmax, ymin, ymax)``."""
    if view is None:
        aspect = 0.75
    else:
        xmin, xmax, ymin, ymax = view
        aspect = (ymax - ymin) / (xmax - xmin)
    return (panel_width * ncols, (panel_width * aspect + extra_h) * nrows)


def _aspect(view: View) -> float:
    """Height per width of a view."""
    return (view[3] - view[2]) / (view[1] - view[0])


def _scene_view(scene: Any, margin: float = 0.3) -> View:
    """The whole room plus ``margin``."""
    xmin, xmax, ymin, ymax = scene.bounds
    return (xmin - margin, xmax + margin, ymin - margin, ymax + margin)


def _auto_view(
    scene: Any,
    points: Sequence[np.ndarray],
    pad: float = 0.8,
    margin: float = 0.3,
    min_aspect: float = 0.45,
) -> View:
    """The part of the room that holds ``points`` (arrays ``(..., 2)``) and the doors.

    The box around the points, padded by ``pad`` metres, is clipped to the room plus
    ``margin`` and widened (about its centre, within the room) to at least ``min_aspect``
    height per width, so that panels never become slivers.
    """
    full = _scene_view(scene, margin)
    pts = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in points]
    pts += [d.endpoints() for d in getattr(scene, "doors", [])]
    pts = [p[np.isfinite(p).all(1)] for p in pts]
    pts = [p for p in pts if len(p)]
    if not pts:
        return full
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - pad, allp.max(0) + pad
    flo, fhi = np.array(full[::2]), np.array(full[1::2])
    lo, hi = np.maximum(lo, flo), np.minimum(hi, fhi)
    for axis, other in ((1, 0), (0, 1)):
        need = min_aspect * (hi[other] - lo[other]) - (hi[axis] - lo[axis])
        if need > 0:
            lo[axis] -= need / 2
            hi[axis] += need / 2
            shift = max(flo[axis] - lo[axis], 0.0) - max(hi[axis] - fhi[axis], 0.0)
            lo[axis], hi[axis] = lo[axis] + shift, hi[axis] + shift
            lo[axis], hi[axis] = max(lo[axis], flo[axis]), min(hi[axis], fhi[axis])
    return (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def _pref_extent(pref: Preference, n_std: float) -> np.ndarray:
    """Points bounding a preference's ``n_std`` ellipses, ``(2 T, 2)``."""
    m = _np(pref.mean())
    sd = np.sqrt(np.clip(np.diagonal(_np(pref.covariance()), axis1=-2, axis2=-1), 0, None))
    return np.concatenate([m - n_std * sd, m + n_std * sd])


def _resolve_view(view: View | str | None, scene: Any, points: Sequence[np.ndarray]) -> View:
    if view is None or (isinstance(view, str) and view == "room"):
        return _scene_view(scene)
    if isinstance(view, str):
        if view != "auto":
            raise ValueError(f"view must be None, 'room', 'auto' or a 4-tuple, got {view!r}")
        return _auto_view(scene, points)
    v = tuple(float(x) for x in view)
    if len(v) != 4 or not (v[0] < v[1] and v[2] < v[3]):
        raise ValueError(f"view must be (xmin, xmax, ymin, ymax) with min < max, got {view}")
    return v


def _legend_below(
    fig: Figure,
    handles: Sequence[Any],
    ncol: int,
    top: float = 1.0,
    reserve_in: float | None = None,
) -> None:
    """Lay the figure out, then put a legend of ``handles`` just under the panels.

    The saved PNG's tight bounding box takes the legend in. ``reserve_in`` inches are
    kept free at the bottom for it instead, for frames that are saved as they are (the
    animation).
    """
    frac = 0.0 if reserve_in is None else min(0.4, reserve_in / fig.get_figheight())
    fig.tight_layout(rect=(0, frac, 1, top))
    renderer = fig.canvas.get_renderer()
    inv = fig.transFigure.inverted()
    y0 = min(inv.transform(ax.get_tightbbox(renderer).p0)[1] for ax in fig.axes)
    fig.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, y0 - 0.01 if reserve_in is None else frac),
        bbox_transform=fig.transFigure,
        ncol=ncol,
        fontsize=8.5,
        frameon=False,
        handlelength=2.2,
    )


def _ellipse_params(cov: np.ndarray, n_std: float) -> tuple[float, float, float]:
    """Width, height and angle (degrees) of the ``n_std`` ellipse of a 2x2 covariance."""
    cov = 0.5 * (cov + cov.T)
    vals, vecs = np.linalg.eigh(cov)
    vals = np.clip(vals, 0.0, None)
    big = vecs[:, 1]
    angle = math.degrees(math.atan2(big[1], big[0]))
    return 2 * n_std * math.sqrt(vals[1]), 2 * n_std * math.sqrt(vals[0]), angle


def _tangents(points: np.ndarray, slow: float = 0.3) -> np.ndarray:
    """Unit directions of motion along a path ``(T, 2)``, up to sign.

    The direction at step ``t`` is that of the central difference ``x_{t+1} - x_{t-1}``
    (one-sided at the ends). Where the agent (nearly) stands still, moving less than
    ``slow`` times its median step length, the direction is too noisy to use: the last
    reliable direction is kept (the first one before it). Signs are chosen so that
    consecutive directions never point apart (a path that turns back keeps its normal's
    side), which keeps envelope lines from crossing over at reversals.
    """
    T = points.shape[0]
    if T < 2:
        return np.tile([1.0, 0.0], (T, 1))
    g = np.gradient(points, axis=0)
    norms = np.linalg.norm(g, axis=1)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    tiny = 1e-9 * max(1.0, float(np.abs(points).max()))
    moving = steps[steps > tiny]
    if moving.size == 0:
        return np.tile([1.0, 0.0], (T, 1))
    ok = norms > max(tiny, slow * float(np.median(moving)))
    if not ok.any():
        ok = norms > tiny
    u = np.zeros_like(g)
    u[ok] = g[ok] / norms[ok, None]
    # forward fill, then back fill, the steps where the agent stands still
    idx = np.where(ok, np.arange(T), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = int(np.argmax(ok))
    u = u[idx]
    # keep the orientation continuous: a reversal flips u, not the side of the normal
    for t in range(1, T):
        if u[t] @ u[t - 1] < 0:
            u[t] = -u[t]
    return u


def _envelope(mean: np.ndarray, cov: np.ndarray, n_std: float) -> tuple[np.ndarray, np.ndarray]:
    """The two envelope lines ``mean +/- n_std sigma_perp n`` of a preference, ``(T, 2)`` each.

    ``n`` is the unit normal to the direction of motion and ``sigma_perp^2 = n^T Sigma n``
    the variance along it.
    """
    u = _tangents(mean)
    n = np.stack([-u[:, 1], u[:, 0]], axis=1)
    s = np.sqrt(np.clip(np.einsum("ti,tij,tj->t", n, cov, n), 0.0, None))
    off = n_std * s[:, None] * n
    return mean + off, mean - off


def _check_2d(pref: Preference) -> None:
    if not isinstance(pref, Preference):
        raise ValueError(f"pref must be a Preference, got {type(pref).__name__}")
    if pref.d != 2:
        raise ValueError(f"room plots need a 2-D preference, got d = {pref.d}")


# ----------------------------------------------------------------------------- drawing
def draw_scene(
    ax: Axes,
    scene: Any,
    margin: float = 0.3,
    doors: bool = True,
    goals: bool = False,
    axis_labels: bool = True,
    view: View | None = None,
) -> Axes:
    """Draw a scene: wall boxes in grey, the room's bounds, and its doors.

    Parameters
    ----------
    ax : Axes
    scene : Scene
        Uses ``walls (R, 2, 2)``, ``bounds``, ``doors`` and (with ``goals``) ``goals``.
    margin : float
        Metres shown beyond the room's bounds (the outer walls show as a grey rim).
    doors : bool
        Mark each door's opening with a green dotted segment and short ticks at its jambs.
    goals : bool
        Mark the agents' goals with open stars in the agents' colours.
    axis_labels : bool
        Label the axes ``x [m]`` and ``y [m]``.
    view : (xmin, xmax, ymin, ymax), optional
        Axis limits (a zoom); default the room's bounds plus ``margin``.

    Returns
    -------
    Axes
        ``ax``, with equal aspect and limits ``view`` (or ``bounds`` plus ``margin``).
    """
    xmin, xmax, ymin, ymax = scene.bounds
    vx0, vx1, vy0, vy1 = _scene_view(scene, margin) if view is None else view
    lo = np.array([min(vx0, xmin - margin), min(vy0, ymin - margin)])
    hi = np.array([max(vx1, xmax + margin), max(vy1, ymax + margin)])
    for box in _np(scene.walls):
        a = np.maximum(box[0], lo - 1.0)
        b = np.minimum(box[1], hi + 1.0)
        if np.any(b <= a):
            continue
        ax.add_patch(
            Rectangle(
                tuple(a),
                *(b - a),
                facecolor=WALL_COLOR,
                edgecolor="none",
                zorder=1,
            )
        )
    ax.add_patch(
        Rectangle(
            (xmin, ymin),
            xmax - xmin,
            ymax - ymin,
            facecolor="none",
            edgecolor=WALL_EDGE,
            linewidth=0.8,
            zorder=1.5,
        )
    )
    if doors:
        for door in getattr(scene, "doors", []):
            ends = door.endpoints()
            ax.plot(
                ends[:, 0],
                ends[:, 1],
                color=DOOR_COLOR,
                linestyle=(0, (1.5, 1.5)),
                linewidth=1.4,
                zorder=1.6,
            )
            nrm = np.array(door.normal) * 0.15
            for e in ends:
                ax.plot(
                    [e[0] - nrm[0], e[0] + nrm[0]],
                    [e[1] - nrm[1], e[1] + nrm[1]],
                    color=DOOR_COLOR,
                    linewidth=1.4,
                    zorder=1.6,
                )
    if goals:
        for i, g in enumerate(_np(scene.goals)):
            ax.plot(
                g[0],
                g[1],
                marker="*",
                markersize=9,
                markerfacecolor="white",
                markeredgecolor=ROBOT_COLOR if i == 0 else HUMAN_COLOR,
                markeredgewidth=1.2,
                linestyle="none",
                zorder=4,
            )
    ax.set_xlim(vx0, vx1)
    ax.set_ylim(vy0, vy1)
    ax.set_aspect("equal")
    if axis_labels:
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    ax.tick_params(labelsize=8)
    return ax



def _plan_agents(plan: Any, robot_state: Any, human_states: Any) -> list[tuple]:
    """``(preference, colour, position or None)`` for the robot and each person of ``plan``;
    ``human_states`` holds one position per person it knows (fewer than the plan's people
    leaves the rest ``None``)."""
    agents = [(plan.robot, ROBOT_COLOR, robot_state)]
    agents += [
        (h, HUMAN_COLOR, human_states[i] if i < len(human_states) else None)
        for i, h in enumerate(plan.humans)
    ]
    return agents


def draw_preference(
    ax: Axes,
    pref: Preference,
    color: str,
    label: str | None = None,
    every: int = 1,
    n_std: float = 2.0,
    envelope: bool = True,
    particles: bool = False,
    ellipses: bool = True,
    crosses: bool = True,
    components: bool = False,
    alpha: float = 0.9,
    linewidth: float = 1.0,
) -> Axes:
    """Draw a 2-D preference as in the paper's Figure 1.

    At every ``every``-th step ``t = 0, every, 2 every, ...``: a cross at the intent
    ``pref.mean()[t]`` and the ellipse of ``n_std`` standard deviations of
    ``pref.covariance()[t]`` (its size shows the flexibility ``tr Sigma^t``).

    Parameters
    ----------
    ax : Axes
    pref : Preference
        Any 2-D preference (Gaussian, particles, mixture: moments are used).
    color : str
        A matplotlib colour (:data:`ROBOT_COLOR`, :data:`HUMAN_COLOR`).
    label : str, optional
        Legend label (given to the crosses, or to the envelope without crosses).
    every : int
        Stride between the steps drawn (>= 1).
    n_std : float
        Ellipse and envelope size in standard deviations.
    envelope : bool
        Dashed lines through ``mean +/- n_std sigma_perp`` along the normal to the motion,
        at every step (the paper's Figure 2 dashed lines).
    particles : bool
        For a :class:`ParticlePreference`, the particles of the drawn steps as dots whose
        opacity grows with their weight.
    ellipses, crosses : bool
        Draw the flexibility ellipses and the intent crosses.
    components : bool
        For a :class:`GaussianMixturePreference`, also each component's ellipse (thin,
        opacity by weight) at the drawn steps.
    alpha, linewidth : float
        Opacity and width of the ellipses' and envelope's lines.

    Returns
    -------
    Axes
        ``ax``; the flexibility ellipses are :class:`matplotlib.patches.Ellipse` patches
        with ``gid="flexibility"``, one per drawn step (``ceil(T / every)``); mixture
        components' ellipses have ``gid="component"``.
    """
    _check_2d(pref)
    every = int(every)
    if every < 1:
        raise ValueError(f"every must be a positive integer, got {every}")
    mean = _np(pref.mean())
    cov = _np(pref.covariance())
    steps = np.arange(0, pref.T, every)
    labelled = False
    if particles and isinstance(pref, ParticlePreference):
        x = _np(pref.particles)[steps]  # (S, N, 2)
        w = _np(pref.weights)[steps]
        rel = w / np.maximum(w.max(axis=1, keepdims=True), 1e-300)
        rgba = np.tile(to_rgba(color), (*rel.shape, 1))
        rgba[..., 3] = np.clip(0.08 + 0.72 * rel, 0.0, 1.0)
        ax.scatter(
            x[..., 0].ravel(),
            x[..., 1].ravel(),
            s=4,
            c=rgba.reshape(-1, 4),
            linewidths=0,
            zorder=2,
        )
    if components and isinstance(pref, GaussianMixturePreference):
        c = pref.components()
        cm = _np(c.means)
        cc = _np(c.full_cov())
        cw = _np(c.log_weights.exp())
        for t in steps:
            for k in range(cm.shape[1]):
                wd, ht, ang = _ellipse_params(cc[t, min(k, cc.shape[1] - 1)], n_std)
                ax.add_artist(
                    Ellipse(
                        tuple(cm[t, k]),
                        wd,
                        ht,
                        angle=ang,
                        facecolor="none",
                        edgecolor=color,
                        linewidth=0.5,
                        linestyle=":",
                        alpha=float(np.clip(0.2 + 0.8 * cw[t, k], 0, 1)),
                        zorder=2,
                        gid="component",
                    )
                )
    if ellipses:
        for t in steps:
            wd, ht, ang = _ellipse_params(cov[t], n_std)
            ax.add_patch(
                Ellipse(
                    tuple(mean[t]),
                    wd,
                    ht,
                    angle=ang,
                    facecolor=to_rgba(color, 0.08),
                    edgecolor=to_rgba(color, alpha),
                    linewidth=linewidth,
                    zorder=2.5,
                    gid="flexibility",
                )
            )
    if envelope:
        upper, lower = _envelope(mean, cov, n_std)
        for i, line in enumerate((upper, lower)):
            ax.plot(
                line[:, 0],
                line[:, 1],
                color=color,
                linestyle="--",
                linewidth=linewidth,
                alpha=alpha,
                zorder=2.6,
                label=label if (label and not crosses and i == 0) else None,
            )
        labelled = bool(label and not crosses)
    if crosses:
        ax.plot(
            mean[steps, 0],
            mean[steps, 1],
            linestyle="none",
            marker="x",
            markersize=4.5,
            markeredgewidth=1.1,
            color=color,
            zorder=3,
            label=label,
        )
        labelled = bool(label)
    if label and not labelled:
        ax.plot([], [], color=color, label=label)
    return ax


def draw_trajectory(
    ax: Axes,
    points: Any,
    color: str,
    label: str | None = None,
    start: Any = None,
    arrow: bool = True,
    linewidth: float = 1.8,
    linestyle: str = "-",
    zorder: float = 3.5,
) -> Axes:
    """A path ``(K, 2)`` as a line, with an arrow head at its end.

    ``start`` (2,), if given, is prepended (the agent's current position) and marked with a
    solid dot.
    """
    pts = _np(points).reshape(-1, 2)
    if start is not None:
        s = _np(start).reshape(1, 2)
        pts = np.concatenate([s, pts])
        ax.plot(s[0, 0], s[0, 1], "o", color=color, markersize=6, zorder=zorder + 0.5)
    ax.plot(
        pts[:, 0],
        pts[:, 1],
        color=color,
        linewidth=linewidth,
        linestyle=linestyle,
        label=label,
        zorder=zorder,
        solid_capstyle="round",
    )
    if arrow and len(pts) >= 2:
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        moving = np.nonzero(seg > 1e-6)[0]
        if moving.size:
            k = int(moving[-1])
            ax.annotate(
                "",
                xy=tuple(pts[k + 1]),
                xytext=tuple(pts[k]),
                arrowprops=dict(
                    arrowstyle="-|>,head_length=0.5,head_width=0.25",
                    color=color,
                    linewidth=linewidth,
                    shrinkA=0,
                    shrinkB=0,
                ),
                zorder=zorder,
            )
    return ax


def _agent_handles(extra: Sequence[Any] = ()) -> list[Any]:
    """Legend handles: robot, human, plus ``extra``."""
    return [
        Line2D([], [], color=ROBOT_COLOR, linewidth=1.8, marker="o", markersize=5, label="robot"),
        Line2D([], [], color=HUMAN_COLOR, linewidth=1.8, marker="o", markersize=5, label="human"),
        *extra,
    ]


# ----------------------------------------------------------------------------- figures
def figure_preferences(
    prefs: Mapping[str, Preference],
    scene: Any = None,
    path: str | Path | None = None,
    every: int | None = None,
    n_std: float = 1.0,
    particles: bool = True,
    title: str | None = None,
    view: View | str | None = None,
) -> Figure:
    """Paper Figure 1: preferences per step, crosses at the intents and flexibility ellipses.

    All preferences share one axes, coloured by name (names containing ``robot`` are blue,
    ``human``/``pedestrian`` orange, others from a palette); the scene is drawn underneath
    if given. Particle preferences also show their particles (opacity by weight).

    Parameters
    ----------
    prefs : dict[str, Preference]
        Legend label to a 2-D preference.
    scene : Scene, optional
    every : int, optional
        Stride between the steps drawn; default about 12 steps per preference.
    n_std : float
        Ellipse size in standard deviations (1 by default: Figure 1 illustrates the
        definitions, and 1-sigma ellipses overlap less).
    view : (xmin, xmax, ymin, ymax), "auto" or "room", optional
        With a scene: the axis limits; ``"auto"`` zooms on the preferences; default the
        room.
    """
    if not prefs:
        raise ValueError("prefs must hold at least one preference")
    for p in prefs.values():
        _check_2d(p)
    if every is None:
        every = max(1, math.ceil(max(p.T for p in prefs.values()) / 12))
    v = None
    if scene is not None:
        v = _resolve_view(view, scene, [_pref_extent(p, n_std) for p in prefs.values()])
    fig = _new_figure(_room_figsize(v, 1, extra_h=0.9, panel_width=6.0) if v else (6.0, 4.6))
    ax = fig.add_subplot(1, 1, 1)
    if scene is not None:
        draw_scene(ax, scene, view=v)
    for i, (name, pref) in enumerate(prefs.items()):
        draw_preference(
            ax,
            pref,
            _agent_color(name, i),
            label=name,
            every=every,
            n_std=n_std,
            envelope=False,
            particles=particles,
        )
    if scene is None:
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.25, linewidth=0.5)
    ax.legend(loc="best", fontsize=8.5, framealpha=0.9)
    step = "every step" if every == 1 else f"every {every} steps"
    ax.set_title(
        title or f"Intent (×) and flexibility ({n_std:g}σ ellipse), {step}",
        fontsize=10,
    )
    fig.tight_layout()
    return save_figure(fig, path)


def figure_strategies(
    plans: Mapping[str, Any],
    scene: Any,
    path: str | Path | None = None,
    titles: Mapping[str, str] | None = None,
    starts: Any = None,
    n_std: float = 2.0,
    ellipses: bool = False,
    every: int = 2,
    view: View | str | None = "auto",
) -> Figure:
    """Paper Figure 2: planned robot and predicted human trajectories, one panel per strategy.

    Each panel shows the scene, the start dots of the robot and the people, the robot's
    planned trajectory (``plan.robot.mean()``, solid with an arrow) and each person's
    predicted trajectory, and the preference envelopes (dashed, ``n_std`` standard
    deviations across the motion).

    Parameters
    ----------
    plans : dict[str, Plan]
        Strategy name to the plan it made (usually the first plan of an episode).
    scene : Scene
    titles : dict[str, str], optional
        Panel titles by strategy; default ``"name: caption"`` (:data:`STRATEGY_CAPTIONS`).
    starts : array (A, 2), optional
        The agents' positions when the plans were made; default ``scene.starts``.
    ellipses : bool
        Also draw the flexibility ellipses, every ``every`` steps, faintly.
    view : (xmin, xmax, ymin, ymax), "auto" or "room"
        Axis limits shared by the panels; ``"auto"`` (default) is the part of the room
        that holds the trajectories, the envelopes and the doors.
    """
    if not plans:
        raise ValueError("plans must hold at least one plan")
    n = len(plans)
    st = _np(scene.starts if starts is None else starts).reshape(-1, 2)
    extent = [st]
    for plan in plans.values():
        for pref in [plan.robot, *plan.humans]:
            _check_2d(pref)
            extent.append(_pref_extent(pref, n_std))
    v = _resolve_view(view, scene, extent)
    # side by side; a long narrow view (a corridor) stacks the panels instead
    stacked = n > 1 and _aspect(v) < _STACK_ASPECT
    nrows, ncols = (n, 1) if stacked else (1, n)
    width = 2 * _PANEL_WIDTH if stacked else _PANEL_WIDTH
    fig = _new_figure(_room_figsize(v, ncols, nrows, extra_h=0.75, panel_width=width))
    axes = [fig.add_subplot(nrows, ncols, j + 1) for j in range(n)]
    for j, (ax, (name, plan)) in enumerate(zip(axes, plans.items(), strict=True)):
        draw_scene(ax, scene, axis_labels=False, view=v)
        for pref, color, s in _plan_agents(plan, st[0], st[1:]):
            draw_preference(
                ax,
                pref,
                color,
                every=every,
                n_std=n_std,
                envelope=True,
                ellipses=ellipses,
                crosses=False,
                alpha=0.45 if ellipses else 0.8,
                linewidth=0.9,
            )
            draw_trajectory(ax, pref.mean(), color, start=s)
        ax.set_title(_strategy_title(name, titles), fontsize=10)
        if not stacked or j == n - 1:
            ax.set_xlabel("x [m]", fontsize=9)
        if stacked or j == 0:
            ax.set_ylabel("y [m]", fontsize=9)
    handles = _agent_handles(
        [
            Line2D(
                [],
                [],
                color="0.3",
                linestyle="--",
                linewidth=0.9,
                label=f"preference envelope (±{n_std:g}σ)",
            ),
            Line2D(
                [], [], color=DOOR_COLOR, linestyle=(0, (1.5, 1.5)), linewidth=1.4, label="door"
            ),
        ]
    )
    handles[0].set_label("robot: start, planned trajectory")
    handles[1].set_label("human: start, predicted trajectory")
    _legend_below(fig, handles, ncol=len(handles))
    return save_figure(fig, path)


def _door_step(means: np.ndarray, start: np.ndarray, door_x: float) -> float | None:
    """The (fractional) planned step at which an intent crosses ``x = door_x``, from
    ``start``; ``None`` if it does not within the horizon."""
    path = np.vstack([start[None], means])
    side = np.sign(path[:, 0] - door_x)
    for t in range(1, len(path)):
        if side[t] != side[0] and side[t] != 0:
            a, b = path[t - 1, 0] - door_x, path[t, 0] - door_x
            return t - 1 + a / (a - b) if a != b else float(t)
    return None


def figure_intents(
    plans: Mapping[str, Any],
    dt: float,
    starts: Any,
    door_x: float = 0.0,
    path: str | Path | None = None,
    titles: Mapping[str, str] | None = None,
) -> Figure:
    """The planned intents of robot and person from the start, side by side per strategy:
    the lateral offset ``y`` of each intent (top) and its spread ``sqrt(tr Sigma / 2)``
    (bottom) against the planned time, with the time at which each intent crosses the door
    (``x = door_x``) as a dotted line and the lateral offset there in the legend.

    Parameters
    ----------
    plans : dict[str, Plan], strategy name to its first plan
    dt : float, the plans' step (s)
    starts : array (A, 2), the agents' positions when the plans were made
    door_x : float, the door's ``x``
    """
    if not plans:
        raise ValueError("plans must hold at least one plan")
    st = _np(starts).reshape(-1, 2)
    n = len(plans)
    fig = _new_figure((3.4 * n, 4.8))
    axes = fig.subplots(2, n, sharex=True, sharey="row", squeeze=False)
    for j, (name, plan) in enumerate(plans.items()):
        top, bottom = axes[0, j], axes[1, j]
        for k, (pref, color, who) in enumerate(
            [(plan.robot, ROBOT_COLOR, "robot"), (plan.humans[0], HUMAN_COLOR, "person")]
        ):
            m = _np(pref.mean())
            spread = np.sqrt(np.maximum(_np(pref.flexibility()), 0.0) / m.shape[1])
            t = dt * np.arange(1, len(m) + 1)
            cross = _door_step(m, st[k], door_x)
            label = who
            if cross is not None:
                y_door = float(
                    np.interp(cross, np.arange(len(m) + 1), np.concatenate([[st[k, 1]], m[:, 1]]))
                )
                label = f"{who}: door at {cross * dt:.1f} s, y = {y_door:+.2f} m"
            top.plot(
                np.concatenate([[0.0], t]),
                np.concatenate([[st[k, 1]], m[:, 1]]),
                color=color,
                lw=1.6,
                label=label,
            )
            bottom.plot(t, spread, color=color, lw=1.6)
            if cross is not None:
                for ax in (top, bottom):
                    ax.axvline(cross * dt, color=color, ls=":", lw=1.1)
        top.axhline(0.0, color="0.6", lw=0.6)
        top.set_title(_strategy_title(name, titles), fontsize=9)
        top.legend(fontsize=7, loc="best")
        bottom.set_xlabel("planned time [s]", fontsize=9)
        if j == 0:
            top.set_ylabel("lateral offset y [m]", fontsize=9)
            bottom.set_ylabel("spread [m]", fontsize=9)
    return save_figure(fig, path)


def _separation(episode: Any) -> np.ndarray:
    """Distance between the robot and the nearest person at every time, ``(K,)``."""
    robot = _np(episode.robot_path).reshape(-1, 2)
    humans = _np(episode.human_paths)
    if humans.size == 0:
        return np.full(robot.shape[0], np.inf)
    humans = humans.reshape(-1, robot.shape[0], 2)
    return np.linalg.norm(humans - robot[None], axis=-1).min(0)


def _snapshot_indices(episode: Any, n: int, window_s: float | None) -> np.ndarray:
    """``n`` time indices centred on the time of minimum separation (see figure_evolution)."""
    times = _np(episode.times)
    K = len(times)
    last = min(K - 1, len(episode.plans) - 1) if episode.plans else K - 1
    last = max(last, 0)
    sep = _separation(episode)[: last + 1]
    if not np.isfinite(sep).any():
        return np.unique(np.linspace(0, last, n).round().astype(int))
    k_star = int(np.nanargmin(np.where(np.isfinite(sep), sep, np.nan)))
    dt = float(times[1] - times[0]) if K > 1 else 1.0
    if window_s is None:
        T = episode.plans[0].robot.T if episode.plans else 10
        window_s = 0.5 * T * dt
    half = max(1, int(round(window_s / dt)))
    lo, hi = k_star - half, k_star + half
    if lo < 0:
        lo, hi = 0, min(last, hi - lo)
    if hi > last:
        lo, hi = max(0, lo - (hi - last)), last
    return np.unique(np.linspace(lo, hi, n).round().astype(int))


def _episode_arrays(episode: Any) -> tuple[np.ndarray, np.ndarray]:
    robot = _np(episode.robot_path).reshape(-1, 2)
    humans = _np(episode.human_paths).reshape(-1, robot.shape[0], 2)
    return robot, humans


def _draw_state(ax: Axes, episode: Any, k: int, every: int, n_std: float) -> None:
    """Paths up to time index ``k``, bodies at ``k``, and the plan made at ``k``."""
    scene = episode.scene
    robot, humans = _episode_arrays(episode)
    radii = _np(scene.radii) if scene is not None else np.full(1 + len(humans), 0.3)
    if k < len(episode.plans):
        plan = episode.plans[k]
        for pref, color, now in _plan_agents(plan, robot[k], humans[:, k]):
            draw_preference(
                ax,
                pref,
                color,
                every=every,
                n_std=n_std,
                envelope=False,
                crosses=False,
                alpha=0.55,
                linewidth=0.7,
            )
            pts = _np(pref.mean())
            if now is not None:
                pts = np.concatenate([now[None], pts])
            ax.plot(pts[:, 0], pts[:, 1], color=color, linewidth=0.9, linestyle=":", zorder=2.8)
    agents = [(robot, ROBOT_COLOR, radii[0])]
    agents += [
        (humans[i], HUMAN_COLOR, radii[min(i + 1, len(radii) - 1)]) for i in range(len(humans))
    ]
    for path, color, r in agents:
        ax.plot(
            path[: k + 1, 0],
            path[: k + 1, 1],
            color=color,
            linewidth=1.8,
            zorder=3.5,
            solid_capstyle="round",
        )
        ax.add_patch(
            Circle(
                tuple(path[k]),
                float(r),
                facecolor=color,
                edgecolor="white",
                linewidth=0.8,
                zorder=4,
            )
        )


def _episode_extent(episode: Any, indices: Sequence[int], n_std: float) -> list[np.ndarray]:
    """Points that the panels at ``indices`` draw (paths and plan ellipses)."""
    robot, humans = _episode_arrays(episode)
    pts = [robot, humans.reshape(-1, 2)]
    for k in indices:
        if k < len(episode.plans):
            plan = episode.plans[k]
            pts += [_pref_extent(p, n_std) for p in [plan.robot, *plan.humans]]
    return pts


def _evolution_handles(n_std: float) -> list[Any]:
    return [
        Line2D([], [], color=ROBOT_COLOR, linewidth=1.8, label="robot path"),
        Line2D([], [], color=HUMAN_COLOR, linewidth=1.8, label="human path"),
        Patch(
            facecolor=to_rgba(ROBOT_COLOR, 0.08),
            edgecolor=ROBOT_COLOR,
            label=f"robot planned preference ({n_std:g}σ)",
        ),
        Patch(
            facecolor=to_rgba(HUMAN_COLOR, 0.08),
            edgecolor=HUMAN_COLOR,
            label=f"human predicted preference ({n_std:g}σ)",
        ),
    ]


def figure_evolution(
    episode: Any,
    n_snapshots: int = 4,
    path: str | Path | None = None,
    indices: Sequence[int] | None = None,
    window_s: float | None = None,
    every: int = 2,
    n_std: float = 2.0,
    ncols: int | None = None,
    view: View | str | None = "auto",
) -> Figure:
    """Paper Figure 3: snapshots of an episode with the preferences planned at each time.

    Each panel shows the paths so far (solid), the agents' bodies at that time (discs of
    their radii), the robot's planned preference and the people's predicted preferences
    made at that time (ellipses every ``every`` steps, intents dotted).

    The snapshot times are ``n_snapshots`` evenly spaced indices of a window centred on
    the time of minimum robot-human separation (the interaction at the door), of half-width
    ``window_s`` seconds (default half the planning horizon), shifted to stay inside the
    episode; ``indices`` chooses them explicitly. ``view`` is as in
    :func:`figure_strategies` (``"auto"``: the part of the room the panels use).
    """
    times = _np(episode.times)
    if indices is None:
        if n_snapshots < 1:
            raise ValueError(f"n_snapshots must be >= 1, got {n_snapshots}")
        idx = _snapshot_indices(episode, n_snapshots, window_s)
    else:
        idx = np.asarray(indices, dtype=int).reshape(-1)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= len(times):
            raise ValueError(f"indices must lie in [0, {len(times) - 1}], got {list(idx)}")
    n = len(idx)
    scene = episode.scene
    v = _resolve_view(view, scene, _episode_extent(episode, idx, n_std))
    narrow = _aspect(v) < _STACK_ASPECT
    if ncols is None:
        ncols = 1 if narrow else (2 if n == 4 else min(n, 3))
    ncols = max(1, min(int(ncols), n))
    nrows = math.ceil(n / ncols)
    width = 2 * _PANEL_WIDTH if narrow and ncols == 1 else _PANEL_WIDTH
    fig = _new_figure(_room_figsize(v, ncols, nrows, extra_h=0.55, panel_width=width))
    fig.set_figheight(fig.get_figheight() + 0.3)
    sep = _separation(episode)
    for j, k in enumerate(idx):
        ax = fig.add_subplot(nrows, ncols, j + 1)
        draw_scene(ax, scene, axis_labels=False, view=v)
        _draw_state(ax, episode, int(k), every, n_std)
        sep_txt = f",  separation {sep[k]:.2f} m" if np.isfinite(sep[k]) else ""
        ax.set_title(f"t = {times[k]:.1f} s{sep_txt}", fontsize=10)
        if j % ncols == 0:
            ax.set_ylabel("y [m]", fontsize=9)
        if j // ncols == nrows - 1 or j + ncols >= n:
            ax.set_xlabel("x [m]", fontsize=9)
    fig.suptitle(_strategy_title(episode.strategy, None), fontsize=11)
    _legend_below(fig, _evolution_handles(n_std), ncol=4)
    return save_figure(fig, path)


def animate_episode(
    episode: Any,
    path: str | Path,
    fps: int = 10,
    every: int = 1,
    plan_every: int = 2,
    n_std: float = 2.0,
    dpi: int = 70,
    view: View | str | None = None,
) -> Path:
    """Write an animation of an episode with the plan's ellipses at each step.

    A GIF (:class:`~matplotlib.animation.PillowWriter`) unless ``path`` ends in ``.mp4``
    and ``ffmpeg`` is installed; any other request is written as a GIF with the suffix
    ``.gif``. Frames are time indices ``0, every, 2 every, ...`` and the last one;
    ``plan_every`` is the stride of the plan's ellipses; ``view`` as in
    :func:`figure_strategies` (default the whole room). Returns the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    use_mp4 = path.suffix.lower() == ".mp4" and shutil.which("ffmpeg") is not None
    if path.suffix.lower() != ".gif" and not use_mp4:
        path = path.with_suffix(".gif")
    times = _np(episode.times)
    K = len(times)
    frames = list(range(0, K, max(1, int(every))))
    if frames[-1] != K - 1:
        frames.append(K - 1)
    scene = episode.scene
    v = _resolve_view(view, scene, _episode_extent(episode, frames, n_std))
    fig = _new_figure(_room_figsize(v, 1, extra_h=0.9, panel_width=6.4))
    ax = fig.add_subplot(1, 1, 1)
    name = _strategy_title(episode.strategy, None)

    draw_scene(ax, scene, goals=True, view=v)
    static = set(ax.get_children())

    def draw(k: int) -> None:
        for artist in set(ax.get_children()) - static:
            artist.remove()
        _draw_state(ax, episode, k, plan_every, n_std)
        ax.set_title(f"{name}\nt = {times[k]:4.1f} s", fontsize=10)

    draw(frames[0])  # lay out with a frame's content in place
    _legend_below(fig, _evolution_handles(n_std), ncol=2, reserve_in=0.5)
    writer = FFMpegWriter(fps=fps) if use_mp4 else PillowWriter(fps=fps)
    with writer.saving(fig, str(path), dpi):
        for k in frames:
            draw(k)
            writer.grab_frame()
    return path


def figure_metrics(
    summary: Mapping[str, Mapping[str, float]],
    keys: Sequence[str] | None = None,
    path: str | Path | None = None,
    errors: Mapping[str, Mapping[str, float]] | None = None,
    ncols: int = 4,
    labels: Mapping[str, str] | None = None,
) -> Figure:
    """Bar charts of metrics per strategy: one small panel per metric, a bar per strategy.

    Parameters
    ----------
    summary : dict[str, dict[str, float]]
        Strategy to metric name to value.
    keys : sequence of str, optional
        The metrics to show, in order; default every metric with a numeric value for some
        strategy, in order of appearance.
    errors : dict[str, dict[str, float]], optional
        Error bar half-lengths, same layout as ``summary``.
    labels : dict[str, str], optional
        Panel titles by metric; default the metric name with ``_`` as spaces.

    Notes
    -----
    A value of ``+inf`` (e.g. a time to goal never reached) is drawn as a hatched bar at
    the panel's top labelled "never"; NaN or a missing value as a hatched bar labelled
    "n/a" (``-inf`` likewise); booleans count as 0/1.
    """
    if not summary:
        raise ValueError("summary must hold at least one strategy")
    names = list(summary)
    if keys is None:  # every metric with a number somewhere (not labels such as a status)
        keys = []
        for s in names:
            for k, v in summary[s].items():
                if k not in keys and isinstance(v, (int, float, bool, np.number)):
                    keys.append(k)
    keys = list(keys)
    if not keys:
        raise ValueError("no metrics to plot")
    ncols = max(1, min(int(ncols), len(keys)))
    nrows = math.ceil(len(keys) / ncols)
    width = max(2.4, 0.45 * len(names) + 0.9)
    fig = _new_figure((width * ncols, 2.5 * nrows + 0.3))
    colors = [strategy_color(s, i) for i, s in enumerate(names)]
    x = np.arange(len(names))
    for j, key in enumerate(keys):
        ax = fig.add_subplot(nrows, ncols, j + 1)
        vals = []
        for s in names:
            v = summary[s].get(key, math.nan)
            try:
                vals.append(float(v))
            except (TypeError, ValueError):
                vals.append(math.nan)
        vals = np.array(vals)
        err = None
        if errors is not None:
            err = np.array([float(errors.get(s, {}).get(key, math.nan)) for s in names])
            err = np.where(np.isfinite(err) & np.isfinite(vals), err, 0.0)
        finite = np.isfinite(vals)
        top = float(np.max(np.abs(vals[finite]))) if finite.any() else 1.0
        top = top if top > 0 else 1.0
        ax.bar(
            x[finite],
            vals[finite],
            color=[c for c, f in zip(colors, finite, strict=True) if f],
            yerr=None if err is None else err[finite],
            capsize=2,
            width=0.7,
            edgecolor="none",
            error_kw=dict(linewidth=0.8),
        )
        for i in np.nonzero(~finite)[0]:
            ax.bar(
                x[i],
                top,
                width=0.7,
                facecolor="none",
                edgecolor=to_rgba(colors[i], 0.55),
                hatch="///",
                linewidth=0.8,
            )
            txt = "never" if vals[i] == math.inf else "n/a"
            ax.text(
                x[i],
                top * 0.5,
                txt,
                ha="center",
                va="center",
                rotation=90,
                fontsize=7.5,
                color="0.25",
                bbox=dict(facecolor="white", edgecolor="none", pad=0.5),
            )
        for i in np.nonzero(finite)[0]:
            v = vals[i]
            ax.text(
                x[i],
                v,
                f"{v:.3g}",
                ha="center",
                va="bottom" if v >= 0 else "top",
                fontsize=7,
                color="0.2",
            )
        ax.set_title((labels or {}).get(key, key.replace("_", " ")), fontsize=9.5)
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=35, ha="right", fontsize=8)
        ax.tick_params(axis="y", labelsize=7.5)
        ax.axhline(0, color="0.3", linewidth=0.6)
        ax.margins(y=0.15)
        if finite.any() and not np.any(vals[finite]):  # all zero: a unit axis, not 1e-16
            ax.set_ylim(0.0, 1.0)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    fig.tight_layout()
    return save_figure(fig, path)


def figure_flexibility(
    episodes: Any,
    path: str | Path | None = None,
    human: int = 0,
    ncols: int | None = None,
) -> Figure:
    """Predicted vs realised human flexibility over time, and the robot's, per strategy.

    For each plan ``k`` (made at ``episode.times[k]``) the figure shows the first planned
    step's flexibility ``tr Cov`` of the predicted human ``plan.humans[human]`` (orange,
    dashed) and of the robot's plan (blue), and the human's realised flexibility
    ``episode.human_flex[human, k]`` (orange, solid) where the human model has one. Door
    crossing times are dotted vertical lines in the agents' colours.

    Parameters
    ----------
    episodes : Episode or dict[str, Episode]
        One panel per episode, titled by its key (or strategy).
    """
    if not isinstance(episodes, Mapping):
        episodes = {episodes.strategy: episodes}
    if not episodes:
        raise ValueError("episodes must hold at least one episode")
    n = len(episodes)
    ncols = min(n, 3) if ncols is None else max(1, min(int(ncols), n))
    nrows = math.ceil(n / ncols)
    fig = _new_figure((4.3 * ncols, 2.9 * nrows))
    axes: list[Axes] = []
    any_realised = any_crossing = False
    for j, (name, ep) in enumerate(episodes.items()):
        ax = fig.add_subplot(nrows, ncols, j + 1, sharey=axes[0] if axes else None)
        axes.append(ax)
        times = _np(ep.times)
        kp = np.arange(min(len(ep.plans), len(times)))
        tp = times[kp]
        if len(kp):
            robot_f = np.array([float(ep.plans[k].robot.flexibility()[0]) for k in kp])
            ax.plot(tp, robot_f, color=ROBOT_COLOR, linewidth=1.5, label="robot (planned)")
            pred = np.array(
                [
                    float(ep.plans[k].humans[human].flexibility()[0])
                    if len(ep.plans[k].humans) > human
                    else math.nan
                    for k in kp
                ]
            )
            ax.plot(
                tp,
                pred,
                color=HUMAN_COLOR,
                linewidth=1.5,
                linestyle="--",
                label="human (predicted)",
            )
        if ep.human_flex is not None:
            hf = _np(ep.human_flex).reshape(-1, len(times))
            if human < len(hf):
                ax.plot(
                    times, hf[human], color=HUMAN_COLOR, linewidth=1.5, label="human (realised)"
                )
                any_realised = True
        scene = ep.scene
        if scene is not None and getattr(scene, "doors", None):
            paths = [(ep.robot_path, ROBOT_COLOR)]
            hp = _np(ep.human_paths).reshape(-1, len(times), 2)
            if human < len(hp):
                paths.append((hp[human], HUMAN_COLOR))
            for p, color in paths:
                try:
                    tc = scene.crossing_time(times, _np(p))
                except ValueError:
                    tc = None
                if tc is not None:
                    ax.axvline(tc, color=color, linestyle=":", linewidth=1.0)
                    any_crossing = True
        ax.set_title(_strategy_title(str(name), None), fontsize=9.5)
        ax.set_xlabel("time [s]", fontsize=9)
        if j % ncols == 0:
            ax.set_ylabel("flexibility tr Σ [m²]", fontsize=9)
        ax.tick_params(labelsize=8)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.25, linewidth=0.5)
        for side in ("top", "right"):
            ax.spines[side].set_visible(False)
    handles = [
        Line2D([], [], color=ROBOT_COLOR, linewidth=1.5, label="robot (planned)"),
        Line2D([], [], color=HUMAN_COLOR, linewidth=1.5, linestyle="--", label="human (predicted)"),
    ]
    if any_realised:
        handles.append(Line2D([], [], color=HUMAN_COLOR, linewidth=1.5, label="human (realised)"))
    if any_crossing:
        handles.append(
            Line2D([], [], color="0.4", linestyle=":", linewidth=1.0, label="door crossing")
        )
    _legend_below(fig, handles, ncol=len(handles))
    return save_figure(fig, path)
