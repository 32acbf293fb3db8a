"""Tests of ergodic_dso.studies.plotting: every figure is written,
has its panels, and leaks nothing.

Synthetic data only: straight-line Gaussian preferences (T = 10) in the bottleneck scene,
a particle preference sampled from one, and a short straight-line episode.
"""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from matplotlib.collections import PathCollection
from matplotlib.figure import Figure
from matplotlib.patches import Ellipse, Rectangle
from PIL import Image

from ergodic_dso.distributions.gaussian import GaussianPreference
from ergodic_dso.distributions.mixture import GaussianMixturePreference
from ergodic_dso.distributions.particles import ParticlePreference
from ergodic_dso.navigation.records import Episode, Plan
from ergodic_dso.navigation.scenes import bottleneck
from ergodic_dso.studies import plotting

T = 10
DT = 0.2


@pytest.fixture(autouse=True)
def no_figure_leak():
    """No test may leave a pyplot figure open."""
    before = list(plt.get_fignums())
    yield
    assert plt.get_fignums() == before


@pytest.fixture(scope="module")
def scene():
    return bottleneck(horizon=T)


def _prefs(robot_at, human_at, scene) -> tuple[GaussianPreference, GaussianPreference]:
    robot = GaussianPreference.straight_line(
        torch.as_tensor(robot_at), scene.goals[0], 1.0, DT, T, std=0.3, diffusion=0.05
    )
    human = GaussianPreference.straight_line(
        torch.as_tensor(human_at), scene.goals[1], 1.2, DT, T, std=0.3, diffusion=0.05
    )
    return robot, human


@pytest.fixture(scope="module")
def gaussians(scene):
    return _prefs(scene.starts[0], scene.starts[1], scene)


@pytest.fixture(scope="module")
def particles(gaussians):
    return ParticlePreference.from_preference(gaussians[1], 64, torch.Generator().manual_seed(0))


@pytest.fixture(scope="module")
def plans(scene, gaussians, particles):
    robot, human = gaussians
    return {
        "ptp": Plan("ptp", robot, [human], np.zeros(2)),
        "tsc": Plan("tsc", robot, [human], np.zeros(2)),
        "dsc-particle": Plan("dsc-particle", robot, [particles], np.zeros(2)),
    }


def _episode(scene, K: int = 12, strategy: str = "dsc-gaussian", flex: bool = True) -> Episode:
    times = np.arange(K) * DT
    robot_path = np.stack([-1.2 + 1.0 * times, np.full(K, -0.3)], 1)
    human_path = np.stack([1.2 - 1.2 * times, np.full(K, 0.3)], 1)
    plans = []
    for k in range(K - 1):
        r, h = _prefs(robot_path[k], human_path[k], scene)
        plans.append(Plan(strategy, r, [h], np.array([1.0, 0.0])))
    human_flex = np.full((1, K), 0.2) - 0.01 * np.arange(K) if flex else None
    return Episode(
        scene, strategy, "cooperative", times, robot_path, human_path[None], plans, human_flex
    )


@pytest.fixture(scope="module")
def episode(scene):
    return _episode(scene)


def _png_ok(path) -> None:
    assert path.exists() and path.stat().st_size > 1000
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.size[0] > 100 and im.size[1] > 100


def _ellipses(ax) -> list[Ellipse]:
    return [p for p in ax.patches if type(p) is Ellipse]  # not the agents' Circles


# ----------------------------------------------------------------------------- drawing
def test_draw_scene_walls_limits_aspect(scene):
    fig = Figure()
    ax = fig.add_subplot()
    assert plotting.draw_scene(ax, scene, margin=0.3) is ax
    xmin, xmax, ymin, ymax = scene.bounds
    assert ax.get_xlim() == pytest.approx((xmin - 0.3, xmax + 0.3))
    assert ax.get_ylim() == pytest.approx((ymin - 0.3, ymax + 0.3))
    assert ax.get_aspect() == 1.0
    rects = [p for p in ax.patches if isinstance(p, Rectangle)]
    assert len(rects) == scene.walls.shape[0] + 1  # the wall boxes and the room's outline
    assert len(ax.lines) >= 1  # the door


def test_draw_scene_view(scene):
    fig = Figure()
    ax = fig.add_subplot()
    plotting.draw_scene(ax, scene, view=(-2.0, 2.0, -1.0, 1.0))
    assert ax.get_xlim() == pytest.approx((-2.0, 2.0))
    assert ax.get_ylim() == pytest.approx((-1.0, 1.0))


@pytest.mark.parametrize("every", [1, 2, 3, 10])
def test_draw_preference_one_ellipse_per_drawn_step(gaussians, every):
    fig = Figure()
    ax = fig.add_subplot()
    out = plotting.draw_preference(ax, gaussians[0], plotting.ROBOT_COLOR, "robot", every=every)
    assert out is ax
    assert len(_ellipses(ax)) == math.ceil(T / every)
    dashed = [ln for ln in ax.lines if ln.get_linestyle() == "--"]
    assert len(dashed) == 2  # the envelope
    handles, labels = ax.get_legend_handles_labels()
    assert labels == ["robot"]


def test_draw_preference_ellipse_size_and_envelope(gaussians):
    robot = gaussians[0]
    fig = Figure()
    ax = fig.add_subplot()
    plotting.draw_preference(ax, robot, "C0", n_std=2.0)
    std = torch.sqrt(robot.covariance()[:, 0, 0]).numpy()
    widths = np.array([e.width for e in _ellipses(ax)])
    np.testing.assert_allclose(widths, 4.0 * std, rtol=1e-9)
    # straight line along +x, isotropic: envelope at mean_y +/- 2 std
    upper, lower = (ln.get_ydata() for ln in ax.lines if ln.get_linestyle() == "--")
    mean_y = robot.mean()[:, 1].numpy()
    np.testing.assert_allclose(np.sort([upper, lower], axis=0)[1], mean_y + 2 * std, atol=1e-9)
    np.testing.assert_allclose(np.sort([upper, lower], axis=0)[0], mean_y - 2 * std, atol=1e-9)


def test_draw_preference_options(gaussians, particles):
    fig = Figure()
    ax = fig.add_subplot()
    plotting.draw_preference(
        ax, particles, plotting.HUMAN_COLOR, every=2, particles=True, envelope=False
    )
    assert len(_ellipses(ax)) == 5
    dots = [c for c in ax.collections if isinstance(c, PathCollection)]
    assert len(dots) == 1 and len(dots[0].get_offsets()) == 5 * 64
    alphas = dots[0].get_facecolors()[:, 3]
    assert alphas.min() > 0 and alphas.max() <= 1
    assert not [ln for ln in ax.lines if ln.get_linestyle() == "--"]
    ax2 = Figure().add_subplot()
    plotting.draw_preference(ax2, gaussians[0], "C0", ellipses=False, crosses=False)
    assert not _ellipses(ax2)


def test_draw_preference_mixture_components(gaussians):
    r, h = gaussians
    mix = GaussianMixturePreference(
        torch.stack([r.mean(), h.mean()], 1),
        torch.stack([r.covariance(), h.covariance()], 1),
        torch.log(torch.tensor([0.3, 0.7], dtype=r.dtype)).expand(T, 2),
    )
    ax = Figure().add_subplot()
    plotting.draw_preference(ax, mix, "C2", every=5, components=True)
    gids = [e.get_gid() for e in _ellipses(ax)]
    assert gids.count("flexibility") == 2 and gids.count("component") == 2 * 2


def test_draw_preference_rejects_bad_input(gaussians):
    ax = Figure().add_subplot()
    one_d = GaussianPreference(torch.zeros(3, 1), torch.ones(3, 1, 1))
    with pytest.raises(ValueError, match="2-D"):
        plotting.draw_preference(ax, one_d, "C0")
    with pytest.raises(ValueError, match="every"):
        plotting.draw_preference(ax, gaussians[0], "C0", every=0)


def test_tangents_standing_still_and_reversal():
    pts = np.array([[0.0, 0], [1, 0], [2, 0], [2, 1e-9], [2, 0], [1, 0], [0, 0]])
    u = plotting._tangents(pts)
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(np.abs(u[:, 0]), 1.0, atol=1e-6)  # never turns sideways
    assert np.all(np.sum(u[1:] * u[:-1], 1) > 0)  # orientation kept through the reversal


def test_draw_trajectory_arrow(gaussians):
    ax = Figure().add_subplot()
    plotting.draw_trajectory(ax, gaussians[0].mean(), "C0", start=[-5.0, 0.0])
    assert len(ax.texts) == 1  # the arrow (an annotation)
    line = [ln for ln in ax.lines if len(ln.get_xdata()) > 1][0]
    assert len(line.get_xdata()) == T + 1


# ----------------------------------------------------------------------------- figures
def test_figure_preferences(tmp_path, scene, gaussians, particles):
    path = tmp_path / "nested" / "dir" / "fig1.png"
    fig = plotting.figure_preferences(
        {"robot": gaussians[0], "human": particles}, scene=scene, path=path, every=1
    )
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 1
    assert len(_ellipses(fig.axes[0])) == 2 * T
    _png_ok(path)
    fig2 = plotting.figure_preferences({"robot": gaussians[0]}, path=tmp_path / "f.png")
    assert len(fig2.axes) == 1 and fig2.axes[0].get_aspect() == 1.0
    _png_ok(tmp_path / "f.png")
    with pytest.raises(ValueError):
        plotting.figure_preferences({})


def test_figure_strategies(tmp_path, scene, plans):
    path = tmp_path / "fig2.png"
    fig = plotting.figure_strategies(plans, scene, path=path)
    assert len(fig.axes) == 3
    titles = [ax.get_title() for ax in fig.axes]
    assert "prediction then planning" in titles[0]
    assert "trajectory space coupling" in titles[1]
    for ax in fig.axes:
        assert ax.get_aspect() == 1.0
        xmin, xmax, ymin, ymax = scene.bounds
        lo, hi = ax.get_xlim()
        assert xmin - 0.31 <= lo < hi <= xmax + 0.31
        agents = (plotting.ROBOT_COLOR, plotting.HUMAN_COLOR)
        envelopes = [
            ln for ln in ax.lines if ln.get_linestyle() == "--" and ln.get_color() in agents
        ]
        assert len(envelopes) == 4  # two lines per agent
    _png_ok(path)
    fig = plotting.figure_strategies(
        {"ptp": plans["ptp"]}, scene, titles={"ptp": "custom"}, view=None, ellipses=True
    )
    assert len(fig.axes) == 1 and fig.axes[0].get_title() == "custom"
    assert len(_ellipses(fig.axes[0])) == 2 * math.ceil(T / 2)


def test_figure_evolution(tmp_path, episode):
    path = tmp_path / "fig3.png"
    fig = plotting.figure_evolution(episode, n_snapshots=4, path=path)
    assert len(fig.axes) == 4
    assert all(ax.get_title().startswith("t = ") for ax in fig.axes)
    assert all(_ellipses(ax) for ax in fig.axes)
    _png_ok(path)
    fig = plotting.figure_evolution(episode, indices=[0, 11], every=5)
    assert len(fig.axes) == 2
    assert len(_ellipses(fig.axes[0])) == 2 * 2  # robot and human plans, every 5 steps
    assert not _ellipses(fig.axes[1])  # the last time has no plan
    with pytest.raises(ValueError):
        plotting.figure_evolution(episode, indices=[99])


def test_snapshots_centred_on_min_separation(episode):
    idx = plotting._snapshot_indices(episode, 3, window_s=0.4)
    sep = plotting._separation(episode)
    k_star = int(np.argmin(sep[: len(episode.plans)]))
    assert list(idx) == [k_star - 2, k_star, k_star + 2]


def test_animate_episode(tmp_path, episode):
    out = plotting.animate_episode(episode, tmp_path / "anim" / "ep.gif", fps=5, every=4, dpi=40)
    assert out.suffix == ".gif" and out.stat().st_size > 1000
    with Image.open(out) as im:
        assert im.format == "GIF"
        assert im.n_frames == len(range(0, 12, 4)) + 1  # every 4th step and the last
    out = plotting.animate_episode(episode, tmp_path / "ep.mp4", every=11, dpi=40)
    assert out.suffix in (".gif", ".mp4") and out.exists()


def test_figure_metrics_nan_inf(tmp_path):
    summary = {
        "ptp": {"time_to_goal": 11.0, "min_separation": 0.8, "collisions": 0.0},
        "tsc": {"time_to_goal": math.inf, "min_separation": math.nan, "collisions": 1.0},
        "dsc-gaussian": {"time_to_goal": 10.0, "min_separation": 0.7},
    }
    path = tmp_path / "metrics.png"
    fig = plotting.figure_metrics(summary, path=path)
    assert len(fig.axes) == 3
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert "never" in texts and texts.count("n/a") == 2  # nan and the missing value
    _png_ok(path)
    fig = plotting.figure_metrics(summary, keys=["collisions"], errors={"ptp": {"collisions": 0.1}})
    assert len(fig.axes) == 1
    all_bad = {"a": {"x": math.nan}, "b": {"x": -math.inf}}
    assert len(plotting.figure_metrics(all_bad).axes) == 1
    # a label (the episode's status) is no metric; an all-zero panel keeps a unit axis
    labelled = {"a": {"status": "reached", "collisions": 0.0}, "b": {"collisions": 0.0}}
    fig = plotting.figure_metrics(labelled)
    assert [ax.get_title() for ax in fig.axes] == ["collisions"]
    assert fig.axes[0].get_ylim() == (0.0, 1.0)


def test_figure_flexibility(tmp_path, scene, episode):
    path = tmp_path / "flex.png"
    fig = plotting.figure_flexibility(episode, path=path)
    assert len(fig.axes) == 1
    labels = [ln.get_label() for ln in fig.axes[0].lines]
    assert {"robot (planned)", "human (predicted)", "human (realised)"} <= set(labels)
    pred = [ln for ln in fig.axes[0].lines if ln.get_label() == "human (predicted)"][0]
    expected = [float(p.humans[0].flexibility()[0]) for p in episode.plans]
    np.testing.assert_allclose(pred.get_ydata(), expected)
    _png_ok(path)
    no_flex = _episode(scene, strategy="ptp", flex=False)
    fig = plotting.figure_flexibility({"dsc-gaussian": episode, "ptp": no_flex})
    assert len(fig.axes) == 2
    assert "human (realised)" not in [ln.get_label() for ln in fig.axes[1].lines]


def test_module_does_not_change_backend():
    import matplotlib

    backend = matplotlib.get_backend()
    import importlib

    importlib.reload(plotting)
    assert matplotlib.get_backend() == backend


def test_figure_strategies_stacks_narrow_rooms():
    from ergodic_dso.navigation.scenes import corridor

    sc = corridor(horizon=T)
    robot, human = _prefs(sc.starts[0], sc.starts[1], sc)
    plan = Plan("tsc", robot, [human], np.zeros(2))
    fig = plotting.figure_strategies({"ptp": plan, "tsc": plan}, sc)
    top, bottom = (ax.get_position() for ax in fig.axes)
    assert top.y0 > bottom.y1  # one above the other, not side by side
