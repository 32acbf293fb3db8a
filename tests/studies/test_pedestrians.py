"""Tests of the ETH / UCY pedestrian loader, episode selection and the constant-velocity prior."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from ergodic_dso.studies.pedestrians import (
    Recording,
    Track,
    constant_velocity_prior,
    load_obsmat,
    select_episodes,
)

# The recorded pedestrians live in ../shared/data next to the repository (or /work/shared).
DATA = next(
    (
        cand
        for cand in (
            Path(__file__).resolve().parents[3] / "shared" / "data" / "pedestrians",
            Path("/work/shared/data/pedestrians"),
        )
        if cand.is_dir()
    ),
    Path(__file__).resolve().parents[3] / "shared" / "data" / "pedestrians",
)
SEQUENCES = ("eth", "hotel", "zara01")
# Frame steps stated in the data README.
README_STEPS = {"eth": 6, "hotel": 10, "zara01": 10}
DT = 0.4

needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="pedestrian data not available")


# --------------------------------------------------------------------------- helpers


def _raw_rows(path: Path) -> list[list[str]]:
    """Split the file by hand, independently of the loader."""
    with open(path) as handle:
        return [line.split() for line in handle if line.strip()]


def _row(frame: float, pid: int, x: float, y: float, vx: float = 0.0, vy: float = 0.0) -> str:
    return f"{frame} {pid} {x} 0 {y} {vx} 0 {vy}"


def _write(tmp_path: Path, lines: list[str], name: str = "obsmat.txt") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    return path


def _good_lines() -> list[str]:
    """Pedestrian 1 at frames 0..30, pedestrian 2 at frames 10..30, step 10."""
    return [
        _row(0, 1, 0.0, 0.0, 1.0, 0.0),
        _row(10, 1, 0.4, 0.0, 1.0, 0.0),
        _row(20, 1, 0.8, 0.0, 1.0, 0.0),
        _row(30, 1, 1.2, 0.0, 1.0, 0.0),
        _row(10, 2, 5.0, 1.0, 0.0, -1.0),
        _row(20, 2, 5.0, 0.6, 0.0, -1.0),
        _row(30, 2, 5.0, 0.2, 0.0, -1.0),
    ]


@pytest.fixture(scope="module")
def recordings() -> dict[str, Recording]:
    if not DATA.is_dir():
        pytest.skip("pedestrian data not available")
    return {name: load_obsmat(DATA / name) for name in SEQUENCES}


# --------------------------------------------------------------------------- shipped data


@needs_data
@pytest.mark.parametrize("name", SEQUENCES)
def test_sequence_matches_independent_count(recordings: dict[str, Recording], name: str) -> None:
    rec = recordings[name]
    rows = _raw_rows(DATA / name / "obsmat.txt")
    per_pid = Counter(int(float(r[1])) for r in rows)
    assert rec.name == name
    assert rec.dt == DT
    assert rec.frame_step == README_STEPS[name]
    assert len(rec.tracks) == len(per_pid)
    assert rec.n_rows == len(rows)
    assert {pid: len(tr) for pid, tr in rec.tracks.items()} == dict(per_pid)
    # Times follow the README formula, computed here from the raw frame numbers.
    first = min(float(r[0]) for r in rows)
    by_pid: dict[int, list[tuple[float, float, float]]] = {}
    for r in rows:
        by_pid.setdefault(int(float(r[1])), []).append((float(r[0]), float(r[2]), float(r[4])))
    for pid, track in rec.tracks.items():
        raw = sorted(by_pid[pid])
        frames = np.array([f for f, _, _ in raw])
        np.testing.assert_allclose(track.times, (frames - first) / README_STEPS[name] * DT)
        np.testing.assert_array_equal(track.positions, [[x, y] for _, x, y in raw])
        assert np.all(np.diff(track.times) > 0)


@needs_data
def test_measured_track_counts(recordings: dict[str, Recording]) -> None:
    counts = {name: (len(r.tracks), r.n_rows) for name, r in recordings.items()}
    assert counts == {"eth": (360, 8908), "hotel": (390, 6544), "zara01": (148, 5024)}


@needs_data
@pytest.mark.parametrize("name", SEQUENCES)
def test_times_on_the_annotation_grid(recordings: dict[str, Recording], name: str) -> None:
    rec = recordings[name]
    for track in rec.tracks.values():
        steps = (track.times - track.times[0]) / DT
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    phase = np.round((rec.times() / DT) % 1.0, 9) % 1.0
    # hotel and zara01: every time is a multiple of 0.4 s. eth re-anchors its annotation
    # grid twice after pauses (frames 3768 -> 4163 and 7979 -> 8091), 5 and 3 frames of
    # the 6-frame step off the first grid; the exact times keep those offsets.
    expected = {0.0} if name != "eth" else {0.0, round(5 / 6, 9), 0.5}
    assert set(phase.tolist()) == expected


@needs_data
@pytest.mark.parametrize("name", SEQUENCES)
def test_velocities_match_finite_differences(recordings: dict[str, Recording], name: str) -> None:
    # Measured: eth and hotel store np.gradient of the positions (central differences inside,
    # one-sided at the ends), agreeing to 2.4e-6 m/s; zara01 stores the backward difference
    # (the forward one on the first row), agreeing to 2.5e-5 m/s. The files carry 7-8
    # significant digits, hence the tolerance of 1e-4 m/s. Any other scheme is off by up
    # to 0.8-1.9 m/s, so the tolerance discriminates.
    tol = 1e-4
    worst = 0.0
    for track in recordings[name].tracks.values():
        if len(track) < 2:
            continue
        t, p, v = track.times, track.positions, track.velocities
        if name == "zara01":
            fd = np.diff(p, axis=0) / np.diff(t)[:, None]
            expected = np.vstack([fd[:1], fd])
        else:
            expected = np.gradient(p, t, axis=0)
        worst = max(worst, float(np.abs(v - expected).max()))
    assert worst < tol


@needs_data
def test_single_observation_track_in_hotel(recordings: dict[str, Recording]) -> None:
    singles = [pid for pid, tr in recordings["hotel"].tracks.items() if len(tr) == 1]
    assert singles == [314]
    track = recordings["hotel"].tracks[314]
    assert track.duration == 0.0 and track.mean_speed == 0.0 and track.path_length == 0.0


@needs_data
def test_directory_and_file_paths_agree(recordings: dict[str, Recording]) -> None:
    rec = load_obsmat(DATA / "zara01" / "obsmat.txt")
    assert rec.name == "zara01"
    assert rec.tracks.keys() == recordings["zara01"].tracks.keys()
    assert load_obsmat(str(DATA / "zara01"), name="z").name == "z"


def test_row_order_does_not_matter(tmp_path: Path) -> None:
    lines = _good_lines()
    a = load_obsmat(_write(tmp_path, lines, "a.txt"))
    shuffled = [lines[i] for i in np.random.default_rng(3).permutation(len(lines))]
    b = load_obsmat(_write(tmp_path, shuffled, "b.txt"))
    assert a.tracks.keys() == b.tracks.keys() == {1, 2}
    for pid in a.tracks:
        np.testing.assert_array_equal(a.tracks[pid].times, b.tracks[pid].times)
        np.testing.assert_array_equal(a.tracks[pid].positions, b.tracks[pid].positions)
        np.testing.assert_array_equal(a.tracks[pid].velocities, b.tracks[pid].velocities)
    np.testing.assert_allclose(a.tracks[2].times, [0.4, 0.8, 1.2])


def test_track_with_gap_and_grid_reanchored_after_a_pause(tmp_path: Path) -> None:
    lines = _good_lines() + [
        _row(60, 1, 2.4, 0.0),  # pedestrian 1 resumes after a gap of 3 steps
        _row(125, 3, 0.0, 0.0),  # annotation resumes off the first grid, as in eth
        _row(135, 3, 0.5, 0.0),
    ]
    rec = load_obsmat(_write(tmp_path, lines))
    np.testing.assert_allclose(rec.tracks[1].times, [0.0, 0.4, 0.8, 1.2, 2.4])
    np.testing.assert_allclose(rec.tracks[3].times, [5.0, 5.4])
    assert rec.tracks[1].present_at(1.8)
    np.testing.assert_allclose(rec.tracks[1].position_at(1.8), [1.8, 0.0])


# --------------------------------------------------------------------------- malformed files


def _assert_names(err: pytest.ExceptionInfo[BaseException], path: Path, *needles: str) -> None:
    message = str(err.value)
    assert str(path) in message
    for needle in needles:
        assert re.search(needle, message), (needle, message)


# (row index, the row written there, what the message must name)
_BAD_ROWS = {
    "wrong_number_of_columns": (2, "20 1 0.8 0 0.0 1.0 0", ("line 3", "8 .*columns", "found 7")),
    "non_numeric_value": (
        1,
        "10 1 abc 0 0.0 1.0 0 0.0",
        ("line 2", "non-numeric", "'abc'", "pos_x"),
    ),
    **{
        f"non_finite_{bad}": (4, f"10 2 5.0 0 1.0 0.0 0 {bad}", ("line 5", "non-finite", "v_y"))
        for bad in ("nan", "inf", "-Infinity")
    },
}


@pytest.mark.parametrize("case", sorted(_BAD_ROWS))
def test_bad_row_is_named(tmp_path: Path, case: str) -> None:
    index, row, needles = _BAD_ROWS[case]
    lines = _good_lines()
    lines[index] = row
    path = _write(tmp_path, lines)
    with pytest.raises(ValueError) as err:
        load_obsmat(path)
    _assert_names(err, path, *needles)


def test_non_integer_frame(tmp_path: Path) -> None:
    lines = _good_lines()
    lines[3] = _row(30.5, 1, 1.2, 0.0)
    path = _write(tmp_path, lines)
    with pytest.raises(ValueError) as err:
        load_obsmat(path)
    _assert_names(err, path, "line 4", "frame_number must be an integer")


def test_duplicate_row(tmp_path: Path) -> None:
    lines = _good_lines() + [_row(20, 2, 9.0, 9.0)]
    path = _write(tmp_path, lines)
    with pytest.raises(ValueError) as err:
        load_obsmat(path)
    _assert_names(err, path, "line 8", "duplicate", "frame 20", "pedestrian 2", "line 6")


def test_frame_off_the_grid_between_frames(tmp_path: Path) -> None:
    # Frame 15 splits the 10-frame step in two; enough other frames keep 10 the most
    # common difference (on a tie the smallest difference would be taken as the step).
    lines = _good_lines() + [_row(15, 3, 2.0, 2.0), _row(40, 1, 1.6, 0.0), _row(50, 1, 2.0, 0.0)]
    path = _write(tmp_path, lines)
    with pytest.raises(ValueError) as err:
        load_obsmat(path)
    _assert_names(err, path, "line 8", "frame 15", "off the grid", "step 10")


def test_frame_off_the_grid_within_a_track(tmp_path: Path) -> None:
    lines = _good_lines() + [_row(100, 3, 2.0, 2.0), _row(115, 3, 2.5, 2.0)]
    path = _write(tmp_path, lines)
    with pytest.raises(ValueError) as err:
        load_obsmat(path)
    _assert_names(err, path, "line 9", "frame 115", "pedestrian 3", "off the grid")


@pytest.mark.parametrize("content", ["", "\n  \n\t\n"])
def test_empty_file(tmp_path: Path, content: str) -> None:
    path = tmp_path / "obsmat.txt"
    path.write_text(content)
    with pytest.raises(ValueError) as err:
        load_obsmat(tmp_path)
    _assert_names(err, path, "empty")


def test_single_frame_file(tmp_path: Path) -> None:
    path = _write(tmp_path, [_row(0, 1, 0.0, 0.0), _row(0, 2, 1.0, 0.0)])
    with pytest.raises(ValueError) as err:
        load_obsmat(path)
    _assert_names(err, path, "single annotated frame")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        load_obsmat(tmp_path / "nope.txt")
    with pytest.raises(FileNotFoundError, match="obsmat.txt"):
        load_obsmat(tmp_path)  # a directory without obsmat.txt


# --------------------------------------------------------------------------- Track / Recording


def test_track_properties() -> None:
    track = Track(
        pid=7,
        times=np.array([0.0, 1.0, 2.0]),
        positions=np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 0.0]]),
        velocities=np.zeros((3, 2)),
    )
    np.testing.assert_array_equal(track.start, [0.0, 0.0])
    np.testing.assert_array_equal(track.goal, [3.0, 0.0])
    assert track.duration == 2.0
    assert track.path_length == pytest.approx(9.0)
    assert track.mean_speed == pytest.approx(4.5)
    np.testing.assert_allclose(track.position_at(0.5), [1.5, 2.0])
    np.testing.assert_allclose(track.position_at(2.0), [3.0, 0.0])
    assert track.present_at(0.0) and track.present_at(2.0) and not track.present_at(2.1)
    for t in (-0.1, 2.1):
        with pytest.raises(ValueError, match="outside"):
            track.position_at(t)
    with pytest.raises(ValueError):
        track.positions[0, 0] = 1.0  # read-only
    with pytest.raises(ValueError, match="strictly increasing"):
        Track(1, np.array([0.0, 0.0]), np.zeros((2, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="positions"):
        Track(1, np.array([0.0, 1.0]), np.zeros((2, 3)), np.zeros((2, 2)))


def test_positions_at(tmp_path: Path) -> None:
    rec = load_obsmat(_write(tmp_path, _good_lines()))
    ids, pos = rec.positions_at(0.0)
    assert ids == [1] and pos.shape == (1, 2)
    ids, pos = rec.positions_at(0.6)
    assert ids == [1, 2]
    np.testing.assert_allclose(pos, [[0.6, 0.0], [5.0, 0.8]])
    ids, pos = rec.positions_at(0.6, exclude=[1])
    assert ids == [2] and pos.shape == (1, 2)
    ids, pos = rec.positions_at(5.0)
    assert ids == [] and pos.shape == (0, 2)
    np.testing.assert_allclose(rec.times(), [0.0, 0.4, 0.8, 1.2])


@needs_data
def test_history_never_contains_the_future(recordings: dict[str, Recording]) -> None:
    rec = recordings["eth"]
    pid = max(rec.tracks, key=lambda i: len(rec.tracks[i]))
    full = rec.tracks[pid]
    before = full.positions.copy()
    for t in (full.times[0], full.times[5], full.times[5] + 0.2, full.times[-1], 1e9):
        hist = rec.history(pid, t)
        assert np.all(hist.times <= t)
        k = len(hist)
        assert k == int(np.sum(full.times <= t))
        np.testing.assert_array_equal(hist.positions, full.positions[:k])
        for name in ("times", "positions", "velocities"):
            assert not np.shares_memory(getattr(hist, name), getattr(full, name))
    hist = rec.history(pid, full.times[10], horizon_steps=4)
    np.testing.assert_array_equal(hist.times, full.times[7:11])
    # Mutating the history (once made writable) leaves the recording untouched.
    hist.positions.flags.writeable = True
    hist.positions[:] = -99.0
    np.testing.assert_array_equal(full.positions, before)
    assert not full.positions.flags.writeable
    with pytest.raises(ValueError, match="first observed"):
        rec.history(pid, full.times[0] - 0.4)
    with pytest.raises(KeyError):
        rec.history(10_000, 0.0)
    with pytest.raises(ValueError, match="horizon_steps"):
        rec.history(pid, full.times[-1], horizon_steps=0)


# --------------------------------------------------------------------------- prior


def _alter_future(rec: Recording, t: float, seed: int) -> Recording:
    """Same recording up to ``t``; every observation after ``t`` is replaced by noise."""
    rng = np.random.default_rng(seed)
    tracks = {}
    for pid, tr in rec.tracks.items():
        pos, vel = tr.positions.copy(), tr.velocities.copy()
        future = tr.times > t
        pos[future] = rng.normal(0.0, 10.0, size=(int(future.sum()), 2))
        vel[future] = rng.normal(0.0, 3.0, size=(int(future.sum()), 2))
        tracks[pid] = Track(pid, tr.times, pos, vel)
    return Recording(rec.name, tracks, rec.dt, rec.frame_step)


@needs_data
def test_prior_uses_no_future_information(recordings: dict[str, Recording]) -> None:
    rec = recordings["hotel"]
    pid = max(rec.tracks, key=lambda i: len(rec.tracks[i]))
    t = float(rec.tracks[pid].times[len(rec.tracks[pid]) // 2]) + 0.1  # between frames too
    other = _alter_future(rec, t, seed=1)
    mean_a, cov_a = constant_velocity_prior(rec.history(pid, t), horizon=12, dt=0.4)
    mean_b, cov_b = constant_velocity_prior(other.history(pid, t), horizon=12, dt=0.4)
    np.testing.assert_array_equal(mean_a, mean_b)
    np.testing.assert_array_equal(cov_a, cov_b)
    # The test has teeth: the two futures differ, and so would a prior that saw them.
    cheat_a = constant_velocity_prior(rec.tracks[pid], horizon=12, dt=0.4)[0]
    cheat_b = constant_velocity_prior(other.tracks[pid], horizon=12, dt=0.4)[0]
    assert not np.allclose(cheat_a, cheat_b)


def test_prior_identical_for_files_that_differ_only_after_t(tmp_path: Path) -> None:
    common = [_row(10 * k, 1, 0.5 * k, 0.1 * k * k) for k in range(6)]
    future_a = [_row(10 * k, 1, 0.5 * k, 0.0) for k in range(6, 12)]
    future_b = [_row(10 * k, 1, -3.0 * k, 7.0) for k in range(6, 12)]
    rec_a = load_obsmat(_write(tmp_path, common + future_a, "a.txt"))
    rec_b = load_obsmat(_write(tmp_path, future_b[::-1] + common, "b.txt"))
    t = 5 * DT
    for n_fit in (1, 3, 6):
        a = constant_velocity_prior(rec_a.history(1, t), 8, 0.2, n_fit=n_fit)
        b = constant_velocity_prior(rec_b.history(1, t), 8, 0.2, n_fit=n_fit)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])


def test_prior_formula() -> None:
    v = np.array([1.2, -0.5])
    times = np.array([0.0, 0.4, 0.8, 1.2, 1.6])
    positions = np.array(
        [[9.0, 9.0], [5.0, 5.0]] + [list(np.array([1.0, 2.0]) + v * s) for s in times[2:]]
    )
    track = Track(3, times, positions, np.zeros((5, 2)))
    mean, cov = constant_velocity_prior(track, horizon=4, dt=0.25, base_std=0.2, diffusion=0.3)
    assert mean.shape == (4, 2) and cov.shape == (4, 2, 2)
    assert mean.dtype == np.float64 and cov.dtype == np.float64
    lead = 0.25 * np.arange(1, 5)
    # Only the last 3 observations are fitted, so the two outliers at the start are ignored.
    np.testing.assert_allclose(mean, positions[-1] + lead[:, None] * v)
    np.testing.assert_allclose(cov, (0.04 + 0.3 * lead)[:, None, None] * np.eye(2))
    # From a later t_now the lead times (and the spread) count from the last observation.
    mean2, cov2 = constant_velocity_prior(track, horizon=4, dt=0.25, t_now=1.7)
    np.testing.assert_allclose(mean2, positions[-1] + (0.1 + lead)[:, None] * v)
    np.testing.assert_allclose(cov2[:, 0, 0], 0.01 + 0.1 * (0.1 + lead))
    # A single observation means standing still.
    single = Track(4, times[:1], positions[:1], np.zeros((1, 2)))
    mean1, _ = constant_velocity_prior(single, horizon=3, dt=0.4)
    np.testing.assert_array_equal(mean1, np.repeat(positions[:1], 3, axis=0))
    with pytest.raises(ValueError, match="horizon"):
        constant_velocity_prior(track, horizon=0, dt=0.4)
    with pytest.raises(ValueError, match="t_now"):
        constant_velocity_prior(track, horizon=2, dt=0.4, t_now=1.0)


# --------------------------------------------------------------------------- episodes


@needs_data
@pytest.mark.parametrize("name", SEQUENCES)
def test_select_episodes_thresholds(recordings: dict[str, Recording], name: str) -> None:
    rec = recordings[name]
    chosen = select_episodes(rec, min_duration=6.0, min_displacement=3.0)
    assert chosen == sorted(chosen) and chosen
    for pid, track in rec.tracks.items():
        ok = track.duration >= 6.0 and np.linalg.norm(track.goal - track.start) >= 3.0
        assert (pid in chosen) == ok


@needs_data
def test_select_episodes_seeded_sample(recordings: dict[str, Recording]) -> None:
    rec = recordings["eth"]
    eligible = select_episodes(rec)
    first = select_episodes(rec, max_episodes=20, seed=5)
    assert first == select_episodes(rec, max_episodes=20, seed=5)
    assert len(first) == 20 and first == sorted(first) and set(first) <= set(eligible)
    others = [select_episodes(rec, max_episodes=20, seed=s) for s in (6, 7, 8)]
    assert any(o != first for o in others)
    assert select_episodes(rec, max_episodes=10_000) == eligible
    assert select_episodes(rec, max_episodes=0) == []
    with pytest.raises(ValueError, match="max_episodes"):
        select_episodes(rec, max_episodes=-1)
