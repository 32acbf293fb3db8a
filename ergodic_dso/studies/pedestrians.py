r"""Recorded pedestrian trajectories (ETH / UCY ``obsmat.txt`` files).

The ETH (``eth``, ``hotel``) and UCY (``zara01``) benchmark sequences store one row per
pedestrian per annotated frame, whitespace-separated, in eight columns::

    frame_number  pedestrian_id  pos_x  pos_z  pos_y  v_x  v_z  v_y

Positions are in metres and velocities in metres per second; ``pos_z`` and ``v_z`` are
unused. Annotations are ``dt = 0.4`` s apart and frame numbers advance by a constant step
per sequence, so the time of a row is

.. math::

    t = \frac{\text{frame} - \text{frame}_0}{\text{step}} \, dt ,

with :math:`\text{frame}_0` the first annotated frame of the file and the step inferred
as the most common positive difference between consecutive distinct frame numbers.

This module loads such a file into a :class:`Recording` of :class:`Track` objects, picks
evaluation episodes (:func:`select_episodes`) and builds the constant-velocity prediction
a robot would make of a person from what it has observed so far
(:func:`constant_velocity_prior`). :meth:`Recording.history` is the only way a planner
should look at another person: it returns a copy of the track truncated at the current
time, so no future observation can leak into a plan.

Notes
-----
The annotation grid of ``eth`` is re-anchored twice, after pauses in the annotation
(between frames 3768 and 4163, and 7979 and 8091): the later frames are 5 and 3 frames
off the grid of the first frame. The loader accepts such a re-anchoring after a pause
(two distinct annotated frames closer than one step, or one track whose frames are not a
whole number of steps apart, are still errors) and keeps the exact times given by the
formula above, so the later ``eth`` times are not multiples of ``dt`` although every
track, and every set of people seen together, stays on a common ``dt`` grid.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "Recording",
    "Track",
    "constant_velocity_prior",
    "load_obsmat",
    "select_episodes",
]

#: Absolute tolerance (seconds) used when comparing a query time with observation times.
TIME_TOL = 1e-9
#: An evaluation episode's track lasts at least this long (s) ...
MIN_EPISODE_DURATION = 4.0
#: ... and ends at least this far (m) from where it starts (:func:`select_episodes`).
MIN_EPISODE_DISPLACEMENT = 2.0

_COLUMNS = ("frame_number", "pedestrian_id", "pos_x", "pos_z", "pos_y", "v_x", "v_z", "v_y")


def _frozen_copy(array: np.ndarray, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    """Return a read-only float64 copy of ``array``, checking its trailing shape."""
    out = np.array(array, dtype=np.float64, copy=True)
    if out.ndim != 1 + len(shape_tail) or out.shape[1:] != shape_tail:
        want = "(K, " + ", ".join(str(s) for s in shape_tail) + ")" if shape_tail else "(K,)"
        raise ValueError(f"{name} must have shape {want}, got {out.shape}")
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class Track:
    """The observations of one pedestrian.

    The arrays are read-only float64 copies of what was passed in, so a track is an
    immutable value; call ``.copy()`` on an array to get a writable one.

    Parameters
    ----------
    pid : int
        Pedestrian id.
    times : np.ndarray (K,)
        Observation times in seconds, strictly increasing, ``K >= 1``. Gaps (missing
        annotations) are allowed.
    positions : np.ndarray (K, 2)
        Positions ``(x, y)`` in metres at ``times``.
    velocities : np.ndarray (K, 2)
        Velocities ``(v_x, v_y)`` in metres per second at ``times``, as recorded.
    """

    pid: int
    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray

    def __post_init__(self) -> None:
        times = _frozen_copy(self.times, (), "times")
        positions = _frozen_copy(self.positions, (2,), "positions")
        velocities = _frozen_copy(self.velocities, (2,), "velocities")
        k = times.shape[0]
        if k == 0:
            raise ValueError(f"track {self.pid}: a track needs at least one observation")
        if positions.shape[0] != k or velocities.shape[0] != k:
            raise ValueError(
                f"track {self.pid}: times {times.shape}, positions {positions.shape} and "
                f"velocities {velocities.shape} disagree on the number of observations"
            )
        for name, arr in (("times", times), ("positions", positions), ("velocities", velocities)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"track {self.pid}: {name} contains non-finite values")
        if k > 1 and not np.all(np.diff(times) > 0):
            raise ValueError(f"track {self.pid}: times must be strictly increasing")
        object.__setattr__(self, "pid", int(self.pid))
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "velocities", velocities)

    def __len__(self) -> int:
        """Number of observations ``K``."""
        return int(self.times.shape[0])

    @property
    def start(self) -> np.ndarray:
        """First observed position, shape (2,)."""
        return self.positions[0].copy()

    @property
    def goal(self) -> np.ndarray:
        """Last observed position, shape (2,)."""
        return self.positions[-1].copy()

    @property
    def duration(self) -> float:
        """``times[-1] - times[0]`` in seconds (0 for a single observation)."""
        return float(self.times[-1] - self.times[0])

    @property
    def path_length(self) -> float:
        r"""Length of the polyline through the positions, :math:`\sum_k \|p_{k+1} - p_k\|`."""
        return float(np.sum(np.linalg.norm(np.diff(self.positions, axis=0), axis=1)))

    @property
    def mean_speed(self) -> float:
        """``path_length / duration`` in m/s; 0.0 for a track observed only once."""
        duration = self.duration
        return self.path_length / duration if duration > 0 else 0.0

    def present_at(self, t: float) -> bool:
        """Whether ``t`` lies in ``[times[0], times[-1]]`` (up to :data:`TIME_TOL`).

        A pedestrian counts as present during gaps of its own track.
        """
        return bool(self.times[0] - TIME_TOL <= t <= self.times[-1] + TIME_TOL)

    def position_at(self, t: float) -> np.ndarray:
        """Position at time ``t`` by linear interpolation between observations.

        Parameters
        ----------
        t : float
            Query time in seconds, inside ``[times[0], times[-1]]``.

        Returns
        -------
        np.ndarray (2,)
            Interpolated ``(x, y)``.

        Raises
        ------
        ValueError
            If ``t`` is outside the observed interval.
        """
        if not self.present_at(t):
            raise ValueError(
                f"track {self.pid}: time {t} is outside its observed interval "
                f"[{self.times[0]}, {self.times[-1]}]"
            )
        tq = min(max(float(t), float(self.times[0])), float(self.times[-1]))
        return np.array(
            [
                np.interp(tq, self.times, self.positions[:, 0]),
                np.interp(tq, self.times, self.positions[:, 1]),
            ],
            dtype=np.float64,
        )


@dataclass(frozen=True)
class Recording:
    """A recorded sequence: the tracks of all its pedestrians.

    Parameters
    ----------
    name : str
        Sequence name, e.g. ``"eth"``.
    tracks : dict[int, Track]
        Tracks keyed by pedestrian id (a copy of the mapping is kept, sorted by id).
    dt : float
        Annotation interval in seconds (0.4 for ETH / UCY).
    frame_step : int
        Frame-number step between consecutive annotations.
    """

    name: str
    tracks: dict[int, Track]
    dt: float
    frame_step: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be positive and finite, got {self.dt}")
        if int(self.frame_step) != self.frame_step or self.frame_step < 1:
            raise ValueError(f"frame_step must be a positive integer, got {self.frame_step}")
        for pid, track in self.tracks.items():
            if int(pid) != track.pid:
                raise ValueError(f"tracks[{pid}] holds the track of pedestrian {track.pid}")
        object.__setattr__(self, "tracks", {int(k): self.tracks[k] for k in sorted(self.tracks)})
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "frame_step", int(self.frame_step))

    @property
    def ids(self) -> list[int]:
        """Pedestrian ids, sorted."""
        return list(self.tracks)

    @property
    def n_rows(self) -> int:
        """Total number of observations over all tracks."""
        return sum(len(track) for track in self.tracks.values())

    def times(self) -> np.ndarray:
        """All distinct observation times, sorted, shape (U,)."""
        if not self.tracks:
            return np.zeros(0, dtype=np.float64)
        return np.unique(np.concatenate([track.times for track in self.tracks.values()]))

    def positions_at(self, t: float, exclude: Iterable[int] = ()) -> tuple[list[int], np.ndarray]:
        """Positions of the pedestrians present at time ``t``.

        Parameters
        ----------
        t : float
            Time in seconds.
        exclude : iterable of int
            Ids to leave out (e.g. the pedestrian the robot replaces).

        Returns
        -------
        ids : list[int]
            Ids of the pedestrians present at ``t`` (:meth:`Track.present_at`), sorted.
        positions : np.ndarray (M, 2)
            Their linearly interpolated positions, row ``m`` for ``ids[m]``.
        """
        skip = {int(i) for i in exclude}
        ids = [pid for pid, tr in self.tracks.items() if pid not in skip and tr.present_at(t)]
        positions = np.zeros((len(ids), 2), dtype=np.float64)
        for m, pid in enumerate(ids):
            positions[m] = self.tracks[pid].position_at(t)
        return ids, positions

    def history(self, pid: int, t: float, horizon_steps: int | None = None) -> Track:
        """What an observer at time ``t`` has seen of pedestrian ``pid``.

        Parameters
        ----------
        pid : int
            Pedestrian id.
        t : float
            Current time in seconds. Only observations with ``times <= t`` (up to
            :data:`TIME_TOL`) are kept; nothing is interpolated towards ``t``.
        horizon_steps : int, optional
            If given (``>= 1``), keep at most this many most recent observations.

        Returns
        -------
        Track
            A new track of ``K' <= K`` observations, owning copies of the data (it shares
            no memory with the recording).

        Raises
        ------
        KeyError
            If ``pid`` is not in the recording.
        ValueError
            If the pedestrian has not been observed by time ``t``, or ``horizon_steps``
            is not a positive integer.
        """
        if pid not in self.tracks:
            raise KeyError(f"{self.name}: no pedestrian with id {pid}")
        if horizon_steps is not None and (int(horizon_steps) != horizon_steps or horizon_steps < 1):
            raise ValueError(f"horizon_steps must be a positive integer, got {horizon_steps}")
        track = self.tracks[pid]
        stop = int(np.searchsorted(track.times, t + TIME_TOL, side="right"))
        if stop == 0:
            raise ValueError(
                f"{self.name}: pedestrian {pid} is first observed at {track.times[0]} s, "
                f"after t = {t} s"
            )
        begin = 0 if horizon_steps is None else max(0, stop - int(horizon_steps))
        # Explicit copies of the past rows only; Track copies again, so nothing aliases.
        return Track(
            pid=track.pid,
            times=track.times[begin:stop].copy(),
            positions=track.positions[begin:stop].copy(),
            velocities=track.velocities[begin:stop].copy(),
        )


def _resolve_path(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / "obsmat.txt"
    if p.is_dir():
        raise IsADirectoryError(f"pedestrian file {p} is a folder, not a file")
    if not p.is_file():
        raise FileNotFoundError(f"pedestrian file not found: {p}")
    return p


def _parse_rows(file: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse an obsmat file.

    Returns
    -------
    values : np.ndarray (R, 8)
        The numeric rows.
    frames_pids : np.ndarray (R, 2) int64
        Frame number and pedestrian id of each row.
    line_numbers : np.ndarray (R,) int64
        1-based line number of each row in the file.
    """
    try:
        return _parse_text(file)
    except UnicodeDecodeError as exc:
        raise ValueError(f"{file}: not a UTF-8 text file ({exc.reason})") from None


def _parse_text(file: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_parse_rows` of a UTF-8 file (a UnicodeDecodeError otherwise)."""
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    with open(file, encoding="utf-8") as handle:
        for lineno, line in enumerate(handle, start=1):
            fields = line.split()
            if not fields:
                continue  # blank lines carry nothing
            if len(fields) != len(_COLUMNS):
                raise ValueError(
                    f"{file}, line {lineno}: expected {len(_COLUMNS)} whitespace-separated "
                    f"columns ({' '.join(_COLUMNS)}), found {len(fields)}"
                )
            values: list[float] = []
            for column, field in zip(_COLUMNS, fields, strict=True):
                try:
                    value = float(field)
                except ValueError:
                    raise ValueError(
                        f"{file}, line {lineno}: non-numeric value {field!r} in column {column}"
                    ) from None
                if not math.isfinite(value):
                    raise ValueError(
                        f"{file}, line {lineno}: non-finite value {field!r} in column {column}"
                    )
                values.append(value)
            for column, value in zip(_COLUMNS[:2], values[:2], strict=True):
                if value != round(value):
                    raise ValueError(
                        f"{file}, line {lineno}: {column} must be an integer, got {value}"
                    )
            rows.append(values)
            line_numbers.append(lineno)
    if not rows:
        raise ValueError(f"{file}: empty file, no data rows")
    values_arr = np.asarray(rows, dtype=np.float64)
    frames_pids = np.rint(values_arr[:, :2]).astype(np.int64)
    return values_arr, frames_pids, np.asarray(line_numbers, dtype=np.int64)


def _infer_step(file: Path, unique_frames: np.ndarray) -> int:
    """Most common positive difference of sorted distinct frames (smallest on ties)."""
    if unique_frames.shape[0] < 2:
        raise ValueError(
            f"{file}: cannot infer the frame step from a single annotated frame "
            f"({unique_frames[0]})"
        )
    diffs, counts = np.unique(np.diff(unique_frames), return_counts=True)
    return int(diffs[np.argmax(counts)])


def load_obsmat(
    path: str | os.PathLike[str], dt: float = 0.4, name: str | None = None
) -> Recording:
    """Load an ETH / UCY ``obsmat.txt`` file.

    Parameters
    ----------
    path : str or os.PathLike
        The sequence directory (holding ``obsmat.txt``) or the file itself.
    dt : float
        Seconds between annotations (0.4 for ETH / UCY).
    name : str, optional
        Recording name; defaults to the name of the sequence directory.

    Returns
    -------
    Recording
        One :class:`Track` per pedestrian, sorted by time, with times
        ``(frame - first_frame) / frame_step * dt``, positions ``(pos_x, pos_y)`` and
        velocities ``(v_x, v_y)``. Row order in the file does not matter.

    Raises
    ------
    FileNotFoundError
        If the file (or ``obsmat.txt`` in the directory) does not exist.
    IsADirectoryError
        If ``obsmat.txt`` in the directory is itself a directory.
    ValueError
        Naming the file and line: a row without exactly 8 columns, a non-numeric or
        non-finite value, a non-integer frame number or id, a duplicate
        ``(frame, pedestrian)`` row, or a frame off the step grid; also an empty file, one
        that is not UTF-8 text, or one with a single annotated frame (the step cannot be
        inferred).

    Notes
    -----
    The step is the most common positive difference between consecutive distinct frame
    numbers. A frame is off the grid if it is less than one step after the previous
    annotated frame, or if the pedestrian's previous frame is not a whole number of steps
    earlier. After a pause longer than a step the grid may be re-anchored (``eth`` does
    this twice); times stay exact, so they need not be multiples of ``dt`` there.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive and finite, got {dt}")
    file = _resolve_path(path)
    if name is None:
        name = file.resolve().parent.name
    values, frames_pids, line_numbers = _parse_rows(file)
    frames, pids = frames_pids[:, 0], frames_pids[:, 1]

    # Sort by (pid, frame); duplicates are then adjacent.
    order = np.lexsort((line_numbers, frames, pids))
    values, frames, pids, line_numbers = (
        values[order],
        frames[order],
        pids[order],
        line_numbers[order],
    )
    same = (np.diff(frames) == 0) & (np.diff(pids) == 0)
    if np.any(same):
        i = int(np.flatnonzero(same)[0])
        raise ValueError(
            f"{file}, line {line_numbers[i + 1]}: duplicate row for frame {frames[i]} and "
            f"pedestrian {pids[i]} (first given on line {line_numbers[i]})"
        )

    unique_frames = np.unique(frames)
    step = _infer_step(file, unique_frames)

    # Two distinct annotated frames less than a step apart cannot both be on a grid.
    gaps = np.diff(unique_frames)
    if np.any(gaps < step):
        j = int(np.flatnonzero(gaps < step)[0])
        frame = unique_frames[j + 1]
        line = int(line_numbers[frames == frame].min())
        raise ValueError(
            f"{file}, line {line}: frame {frame} is off the grid of step {step} "
            f"(only {gaps[j]} frames after frame {unique_frames[j]})"
        )
    # Within a track, frames must be a whole number of steps apart.
    within = (np.diff(pids) == 0) & (np.diff(frames) % step != 0)
    if np.any(within):
        i = int(np.flatnonzero(within)[0])
        raise ValueError(
            f"{file}, line {line_numbers[i + 1]}: frame {frames[i + 1]} of pedestrian "
            f"{pids[i + 1]} is off the grid of step {step} (previous frame of that "
            f"pedestrian: {frames[i]}, on line {line_numbers[i]})"
        )

    first = int(unique_frames[0])
    times = (frames - first) / step * dt
    tracks: dict[int, Track] = {}
    bounds = np.flatnonzero(np.diff(pids)) + 1
    for rows in np.split(np.arange(pids.shape[0]), bounds):
        pid = int(pids[rows[0]])
        tracks[pid] = Track(
            pid=pid,
            times=times[rows],
            positions=values[rows][:, [2, 4]],
            velocities=values[rows][:, [5, 7]],
        )
    return Recording(name=name, tracks=tracks, dt=dt, frame_step=step)


def select_episodes(
    recording: Recording,
    min_duration: float = MIN_EPISODE_DURATION,
    min_displacement: float = MIN_EPISODE_DISPLACEMENT,
    max_episodes: int | None = None,
    seed: int = 0,
) -> list[int]:
    """Ids of pedestrians whose track makes a useful evaluation episode.

    A track qualifies if ``duration >= min_duration`` (seconds) and
    ``||goal - start|| >= min_displacement`` (metres).

    Parameters
    ----------
    recording : Recording
        The sequence.
    min_duration : float
        Minimum observed duration in seconds.
    min_displacement : float
        Minimum straight-line distance from start to goal in metres.
    max_episodes : int, optional
        If given and fewer tracks are wanted than qualify, a uniform random sample of
        this size without replacement, drawn with ``np.random.default_rng(seed)`` from
        the sorted qualifying ids.
    seed : int
        Seed of the sample.

    Returns
    -------
    list[int]
        Qualifying ids, sorted ascending.
    """
    if max_episodes is not None and (int(max_episodes) != max_episodes or max_episodes < 0):
        raise ValueError(f"max_episodes must be a non-negative integer, got {max_episodes}")
    eligible = [
        pid
        for pid, track in recording.tracks.items()
        if track.duration >= min_duration
        and float(np.linalg.norm(track.goal - track.start)) >= min_displacement
    ]
    eligible.sort()
    if max_episodes is None or max_episodes >= len(eligible):
        return eligible
    rng = np.random.default_rng(seed)
    chosen = rng.choice(np.asarray(eligible, dtype=np.int64), size=int(max_episodes), replace=False)
    return sorted(int(pid) for pid in chosen)


def constant_velocity_prior(
    history: Track,
    horizon: int,
    dt: float,
    base_std: float = 0.1,
    diffusion: float = 0.1,
    n_fit: int = 3,
    t_now: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    r"""Constant-velocity Gaussian prediction of a person from their observed history.

    The velocity :math:`\hat v` is the least-squares slope of position against time over
    the last ``n`` = ``min(n_fit, K)`` observations (zero if ``n = 1``):

    .. math::

        \hat v = \frac{\sum_k (t_k - \bar t)(p_k - \bar p)}{\sum_k (t_k - \bar t)^2},

    and, with :math:`t_K, p_K` the last observation and :math:`\tau_k = t_{now} + k\,dt`,

    .. math::

        \mu_k = p_K + \hat v\,(\tau_k - t_K), \qquad
        \Sigma_k = \left(\sigma_0^2 + D\,(\tau_k - t_K)\right) I_2,
        \qquad k = 1, \dots, \text{horizon},

    so that for :math:`t_{now} = t_K` the variance is :math:`\sigma_0^2 + D\,k\,dt`.
    Only ``history`` is read: pass ``recording.history(pid, t)`` so the prediction uses
    nothing after ``t``.

    Parameters
    ----------
    history : Track
        Observations up to now, ``K >= 1``.
    horizon : int
        Number of predicted steps ``T >= 1``.
    dt : float
        Prediction step in seconds.
    base_std : float
        :math:`\sigma_0`, standard deviation (m) at zero lead time.
    diffusion : float
        :math:`D`, variance growth in m^2/s.
    n_fit : int
        Number of most recent observations used to fit the velocity.
    t_now : float, optional
        Time the prediction starts from; defaults to the last observation time
        ``history.times[-1]`` and may not be earlier.

    Returns
    -------
    mean : np.ndarray (T, 2)
        Predicted positions at :math:`\tau_1, \dots, \tau_T`.
    cov : np.ndarray (T, 2, 2)
        Isotropic covariances.
    """
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon}")
    if int(n_fit) != n_fit or n_fit < 1:
        raise ValueError(f"n_fit must be a positive integer, got {n_fit}")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive and finite, got {dt}")
    if base_std < 0 or diffusion < 0 or (base_std == 0 and diffusion == 0):
        raise ValueError(
            f"base_std ({base_std}) and diffusion ({diffusion}) must be non-negative and "
            "not both zero"
        )
    t_last = float(history.times[-1])
    if t_now is None:
        t_now = t_last
    elif t_now < t_last - TIME_TOL:
        raise ValueError(f"t_now ({t_now}) is before the last observation ({t_last})")

    n = min(int(n_fit), len(history))
    times = history.times[-n:]
    positions = history.positions[-n:]
    if n == 1:
        velocity = np.zeros(2, dtype=np.float64)
    else:
        tc = times - times.mean()
        velocity = (tc @ (positions - positions.mean(axis=0))) / float(tc @ tc)

    lead = t_now + dt * np.arange(1, int(horizon) + 1, dtype=np.float64) - t_last  # (T,)
    mean = positions[-1][None, :] + lead[:, None] * velocity[None, :]
    var = base_std**2 + diffusion * lead
    cov = var[:, None, None] * np.eye(2, dtype=np.float64)[None, :, :]
    return np.ascontiguousarray(mean, dtype=np.float64), cov.astype(np.float64)
