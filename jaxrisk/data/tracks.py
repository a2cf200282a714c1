"""Recorded trajectories ("tracks") from CSV files into :class:`Demonstrations`.

README snippet (paste as is)::

    track_id,t,x,y,label
    7,0.0,0.00,0.00,change_left
    7,0.5,12.41,0.08,change_left
    7,1.0,24.90,0.61,change_left
    9,0.0,3.10,3.52,

  One row per observed position: ``track_id`` (integer), ``t`` (s, any sampling rate,
  strictly increasing within a track), ``x`` and ``y`` (m), ``label`` (a maneuver name,
  the same on every row of a track; empty for an unlabelled track). Optional columns:
  ``scene`` (any text, the same on every row of a track: tracks recorded on one road, e.g.
  one recording of a highway; empty = one common scene) and ``event_t`` (s, on the clock of
  ``t``, the same on every row of a track or empty: an annotated event such as the moment
  the vehicle crosses the lane line). Other columns are ignored; rows of different tracks
  may interleave.

Frames (``frame=``, :class:`jaxrisk.options.TrackFrame`):

- ``"road"``: x is the distance along the road, y the lateral offset (left = +y); used as is.
- ``"world"``: x, y in a fixed plane (e.g. projected GPS). Per scene, the road axis is the
  principal direction of the tracks' displacements (first to last point; an unsigned
  line, so one scene may hold both directions of a road), and each track is turned into
  the road frame of its own direction of travel along that line: x along its travel, y to
  its left, about the scene's centroid. The result is in the road frame. A scene whose
  displacements are not along one line (the axis carries less than ``STRAIGHT_SHARE`` of
  their squared length, e.g. an intersection) is reported in ``TrackSet.scene_axes``;
  give each approach road its own scene.
- ``"scenario"``: a simulator scenario's own world frame (e.g. the left turn, whose agent
  drives along -y); used as is.

Each track is resampled
  by linear interpolation onto the control-period grid from its first to its last
  timestamp; tracks with gaps, duplicated or decreasing timestamps, NaN/inf/empty
  values, unknown or mixed labels, or fewer than ``min_length`` resampled points are
  skipped and reported, never silently used.

Gap rule: a step between consecutive timestamps is a gap when it exceeds
``max_gap_factor`` (default 3) times the track's median sampling interval, or, when
``max_gap_s`` is given, that absolute number of seconds. Interpolating across a longer
hole would invent motion the sensor never saw.

Positions are stored as float32 (the project's dtype): projected coordinates of order
1e5 m lose centimetres, so subtract a local origin before writing such files.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..options import TrackFrame, values
from ..world.demos import Demonstrations

COLUMNS = ("track_id", "t", "x", "y", "label")
OPTIONAL_COLUMNS = ("scene", "event_t")
FRAMES = values(TrackFrame)
STRAIGHT_SHARE = 0.8

# A grid point this far (in control periods) past a track's last timestamp still counts,
# so tracks written at exact multiples of the period survive decimal rounding in the file.
_GRID_SLACK = 1e-4
_MAX_LINES_QUOTED = 3


class TrackFormatError(ValueError):
    """The file itself is unusable: unreadable, missing columns, bad cell, or no usable track."""


class TrackIssue(NamedTuple):
    """Why one track of a file was skipped.

    Fields:
      track_id: int, the track's ``track_id``.
      reason:   str, every problem found, separated by ``"; "``, with line numbers.
    """

    track_id: int
    reason: str


class _RawTrack(NamedTuple):
    lines: list[int]
    t: list[float]
    x: list[float]
    y: list[float]
    labels: list[str]
    scenes: list[str]
    events: list[str]


class TrackInfo(NamedTuple):
    """Per-track metadata aligned with the demonstrations of a :class:`TrackSet`.

    Fields:
      scene:   (N,) str (object array), the track's ``scene`` ("" without the column).
      t_start: (N,) float64, time (s) of the track's first point, on the file's clock.
      event_s: (N,) float64, ``event_t`` - t_start (s since the track's start); NaN: none.
      axis:    (N, 2) float64, the world direction that became the track's +x (frame
               "world"); (1, 0) for frames "road" and "scenario", which are not turned.
    """

    scene: np.ndarray
    t_start: np.ndarray
    event_s: np.ndarray
    axis: np.ndarray


class SceneAxis(NamedTuple):
    """The road axis of one scene (frame "world"): ``axis`` (2,) unit world direction,
    ``share`` (fraction of the displacements' squared length along it), ``tracks`` (count)
    and ``reversed`` (tracks travelling along -axis)."""

    axis: tuple[float, float]
    share: float
    tracks: int
    reversed: int


class TrackSet(NamedTuple):
    """Result of :func:`read_track_set`: ``demos``, ``issues`` (skipped tracks), ``info``
    (:class:`TrackInfo`), ``scene_axes`` (scene -> :class:`SceneAxis`, frame "world" only)
    and ``path``."""

    demos: Demonstrations
    issues: list[TrackIssue]
    info: TrackInfo
    scene_axes: dict
    path: Path

    def subset(self, idx) -> "TrackSet":
        idx = np.asarray(idx)
        return self._replace(demos=self.demos.subset(idx),
                             info=TrackInfo(*(np.asarray(f)[idx] for f in self.info)))


def _float_cell(cell: str, path: Path, line: int, column: str) -> float:
    text = cell.strip()
    if not text:
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise TrackFormatError(
            f"{path}: line {line}, column {column!r}: {cell!r} is not a number"
        ) from None


def _parse(path: Path) -> dict[int, _RawTrack]:
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as err:
        raise TrackFormatError(f"{path}: cannot open ({err.strerror})") from err
    tracks: dict[int, _RawTrack] = {}
    with handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        if header is None:
            raise TrackFormatError(f"{path}: empty file, expected header {','.join(COLUMNS)}")
        names = [h.strip() for h in header]
        missing = [c for c in COLUMNS if c not in names]
        if missing:
            raise TrackFormatError(
                f"{path}: line 1 (header): missing column(s) {', '.join(missing)}; "
                f"expected {','.join(COLUMNS)}, found {','.join(names)}"
            )
        col = {c: names.index(c) for c in COLUMNS + OPTIONAL_COLUMNS if c in names}
        width = max(col[c] for c in COLUMNS) + 1
        for row in reader:
            line = reader.line_num
            if not any(cell.strip() for cell in row):
                continue
            if len(row) < width:
                raise TrackFormatError(
                    f"{path}: line {line}: {len(row)} field(s), the header needs at least {width}"
                )
            tid_text = row[col["track_id"]].strip()
            try:
                tid = int(tid_text)
            except ValueError:
                raise TrackFormatError(
                    f"{path}: line {line}, column 'track_id': {tid_text!r} is not an integer"
                ) from None
            raw = tracks.setdefault(tid, _RawTrack([], [], [], [], [], [], []))
            raw.lines.append(line)
            for c in ("t", "x", "y"):
                getattr(raw, c).append(_float_cell(row[col[c]], path, line, c))
            raw.labels.append(row[col["label"]].strip())
            optional = lambda c: row[col[c]].strip() if c in col and col[c] < len(row) else ""
            raw.scenes.append(optional("scene"))
            raw.events.append(optional("event_t"))
    return tracks


def _quote_lines(lines: np.ndarray) -> str:
    shown = ", ".join(str(v) for v in lines[:_MAX_LINES_QUOTED])
    more = len(lines) - _MAX_LINES_QUOTED
    return shown + (f" (+{more} more)" if more > 0 else "")


def _time_problems(t: np.ndarray, lines: np.ndarray, max_gap_factor: float,
                   max_gap_s: float | None) -> list[str]:
    dt = np.diff(t)
    problems = []
    dup = np.flatnonzero(dt == 0)
    if dup.size:
        problems.append(
            f"duplicated timestamp t={t[dup[0]]:g} s at line(s) {_quote_lines(lines[dup + 1])}"
        )
    back = np.flatnonzero(dt < 0)
    if back.size:
        i = back[0]
        problems.append(
            f"time goes backwards (t={t[i + 1]:g} s after t={t[i]:g} s) at line(s) "
            f"{_quote_lines(lines[back + 1])}"
        )
    if problems or dt.size == 0:
        return problems
    median = float(np.median(dt))
    limit = max_gap_factor * median
    rule = f"{max_gap_factor:g} x median interval {median:g} s"
    if max_gap_s is not None and max_gap_s < limit:
        limit, rule = max_gap_s, "max_gap_s"
    gaps = np.flatnonzero(dt > limit)
    if gaps.size:
        problems.append(
            f"gap of {dt[gaps[0]]:g} s before line(s) {_quote_lines(lines[gaps + 1])} "
            f"(limit {limit:g} s = {rule})"
        )
    return problems


def _label_problems(labels: list[str], name_to_index: dict[str, int]) -> tuple[list[str], int]:
    distinct = sorted(set(labels))
    if len(distinct) > 1:
        shown = ", ".join(repr(v) for v in distinct)
        return [f"mixed labels within the track ({shown}; empty = unlabelled)"], -1
    label = distinct[0]
    if not label:
        return [], -1
    if label not in name_to_index:
        return [f"unknown label {label!r} (known: {', '.join(name_to_index)})"], -1
    return [], name_to_index[label]


def _constant(values_: list[str], what: str) -> tuple[list[str], str]:
    distinct = sorted(set(values_))
    if len(distinct) > 1:
        shown = ", ".join(repr(v) for v in distinct[:_MAX_LINES_QUOTED])
        return [f"mixed {what} values within the track ({shown}; empty = none)"], ""
    return [], distinct[0]


def _event_problems(events: list[str], t: np.ndarray) -> tuple[list[str], float]:
    problems, text = _constant(events, "event_t")
    if problems or not text:
        return problems, math.nan
    try:
        value = float(text)
    except ValueError:
        return [f"event_t {text!r} is not a number"], math.nan
    if not (math.isfinite(value) and t[0] <= value <= t[-1]):
        return [f"event_t={value:g} s lies outside the track ({t[0]:g} .. {t[-1]:g} s)"], math.nan
    return [], value - float(t[0])


def scene_axis(displacements: np.ndarray) -> tuple[np.ndarray, float]:
    """The principal (unsigned) direction of (N, 2) displacements, pointed along most of
    them, and the share of their squared length along it: ((2,) unit, float)."""
    d = np.asarray(displacements, np.float64)
    scatter = d.T @ d
    total = float(np.trace(scatter))
    if not total > 0:
        return np.array([1.0, 0.0]), 1.0
    evals, evecs = np.linalg.eigh(scatter)
    u = evecs[:, -1]
    if np.sum(np.sign(d @ u)) < 0 or (np.sum(np.sign(d @ u)) == 0 and u[np.argmax(np.abs(u))] < 0):
        u = -u
    return u, float(evals[-1] / total)


def to_road_frame(points: Sequence[np.ndarray], scenes: Sequence[str]):
    """World-frame tracks into per-scene road frames (module docstring, frame "world").

    Returns (tracks: list of (K_n, 2) float64, axis (N, 2): each track's +x in the world,
    scene_axes: dict scene -> SceneAxis).
    """
    scenes = np.asarray(scenes, dtype=object)
    out: list[np.ndarray] = [np.empty((0, 2))] * len(points)
    axis = np.zeros((len(points), 2))
    scene_axes = {}
    for scene in sorted(set(scenes.tolist())):
        rows = np.flatnonzero(scenes == scene)
        disp = np.stack([points[n][-1] - points[n][0] for n in rows])
        u, share = scene_axis(disp)
        centre = np.concatenate([points[n] for n in rows]).mean(0)
        sign = np.where(disp @ u < 0, -1.0, 1.0)
        for n, s_n in zip(rows, sign):
            a = s_n * u
            left = np.array([-a[1], a[0]])
            rel = points[n] - centre
            out[n] = np.stack([rel @ a, rel @ left], -1)
            axis[n] = a
        scene_axes[scene] = SceneAxis((float(u[0]), float(u[1])), share, len(rows),
                                      int((sign < 0).sum()))
    return out, axis, scene_axes


def resample(t: np.ndarray, xy: np.ndarray, control_period: float) -> np.ndarray:
    """Linear interpolation of one track onto ``t[0] + k * control_period``.

    Args:
      t:  (n,) float, strictly increasing timestamps (s).
      xy: (n, 2) float, positions (m).
      control_period: grid step (s).

    Returns:
      (K, 2) float64 with K = floor((t[-1] - t[0]) / control_period + 1e-4) + 1.
    """
    count = int(math.floor((t[-1] - t[0]) / control_period + _GRID_SLACK)) + 1
    grid = t[0] + control_period * np.arange(count)
    return np.stack([np.interp(grid, t, xy[:, 0]), np.interp(grid, t, xy[:, 1])], axis=-1)


def pad_tracks(tracks: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack (K_n, 2) tracks into (N, max K_n, 2) float32, repeating each last point.

    Returns (positions, lengths): (N, T_max, 2) float32 and (N,) int32.
    """
    lengths = np.array([len(p) for p in tracks], dtype=np.int32)
    t_max = int(lengths.max())
    positions = np.empty((len(tracks), t_max, 2), dtype=np.float32)
    for n, p in enumerate(tracks):
        positions[n, : len(p)] = p
        positions[n, len(p):] = p[-1]
    return positions, lengths


def read_tracks(path: str | Path, *, control_period: float, maneuver_names: Sequence[str],
                frame: str = "scenario", min_length: int, max_gap_factor: float = 3.0,
                max_gap_s: float | None = None) -> tuple[Demonstrations, list[TrackIssue]]:
    """(demos, issues) of :func:`read_track_set` (same arguments)."""
    got = read_track_set(path, control_period=control_period, maneuver_names=maneuver_names,
                         frame=frame, min_length=min_length, max_gap_factor=max_gap_factor,
                         max_gap_s=max_gap_s)
    return got.demos, got.issues


def read_track_set(
    path: str | Path,
    *,
    control_period: float,
    maneuver_names: Sequence[str],
    frame: str = "scenario",
    min_length: int,
    max_gap_factor: float = 3.0,
    max_gap_s: float | None = None,
) -> TrackSet:
    """Read a ``track_id,t,x,y,label[,scene][,event_t]`` CSV file (see module docstring).

    Args:
      path: the CSV file.
      control_period: resampling step (s), > 0.
      maneuver_names: allowed labels; a track's ``maneuver`` is its index here.
      frame: "world", "road" or "scenario" (module docstring).
      min_length: tracks with fewer resampled points are skipped (>= 1).
      max_gap_factor, max_gap_s: the gap rule of the module docstring.

    Returns:
      :class:`TrackSet`: ``demos.seeds`` holds the track ids, tracks in order of first
      appearance in the file; ``demos.frame`` is "road" for frames "world" and "road";
      ``issues`` one :class:`TrackIssue` per skipped track.

    Raises:
      TrackFormatError: the file cannot be read, lacks a column, has a non-numeric cell
        or a non-integer track id (naming file, line and column), or no track is usable.
      ValueError: invalid arguments.
    """
    path = Path(path)
    names = tuple(maneuver_names)
    if not control_period > 0:
        raise ValueError(f"control_period must be > 0, got {control_period}")
    if frame not in FRAMES:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    if min_length < 1:
        raise ValueError(f"min_length must be >= 1, got {min_length}")
    if not max_gap_factor > 0 or (max_gap_s is not None and not max_gap_s > 0):
        raise ValueError(f"gap limits must be > 0, got {max_gap_factor=}, {max_gap_s=}")
    if not names or len(set(names)) != len(names) or "" in names:
        raise ValueError(f"maneuver_names must be distinct non-empty names, got {names}")
    name_to_index = {n: i for i, n in enumerate(names)}

    raw_tracks = _parse(path)
    kept: list[np.ndarray] = []
    maneuvers: list[int] = []
    seeds: list[int] = []
    scenes: list[str] = []
    starts: list[float] = []
    events: list[float] = []
    issues: list[TrackIssue] = []
    for tid, raw in raw_tracks.items():
        lines = np.asarray(raw.lines)
        t = np.asarray(raw.t, dtype=np.float64)
        xy = np.stack([np.asarray(raw.x), np.asarray(raw.y)], axis=-1).astype(np.float64)
        bad = ~(np.isfinite(t) & np.isfinite(xy).all(axis=-1))
        if bad.any():
            problems = [f"NaN, inf or empty t/x/y at line(s) {_quote_lines(lines[bad])}"]
        else:
            problems = _time_problems(t, lines, max_gap_factor, max_gap_s)
        event = math.nan
        if not problems:
            points = resample(t, xy, control_period)
            if len(points) < min_length:
                problems.append(
                    f"only {len(points)} point(s) after resampling to {control_period:g} s, "
                    f"fewer than min_length={min_length}"
                )
            event_problems, event = _event_problems(raw.events, t)
            problems.extend(event_problems)
        label_problems, maneuver = _label_problems(raw.labels, name_to_index)
        problems.extend(label_problems)
        scene_problems, scene = _constant(raw.scenes, "scene")
        problems.extend(scene_problems)
        if problems:
            issues.append(TrackIssue(tid, "; ".join(problems)))
            continue
        kept.append(points)
        maneuvers.append(maneuver)
        seeds.append(tid)
        scenes.append(scene)
        starts.append(float(t[0]))
        events.append(event)

    if not kept:
        detail = "; ".join(f"track {i.track_id}: {i.reason}" for i in issues[:_MAX_LINES_QUOTED])
        raise TrackFormatError(
            f"{path}: no usable track ({len(raw_tracks)} read)" + (f": {detail}" if detail else "")
        )
    axis = np.tile([1.0, 0.0], (len(kept), 1))
    scene_axes: dict = {}
    if frame == TrackFrame.WORLD:
        kept, axis, scene_axes = to_road_frame(kept, scenes)
    positions, lengths = pad_tracks(kept)
    demos = Demonstrations(
        positions=positions,
        lengths=lengths,
        maneuver=np.asarray(maneuvers, dtype=np.int32),
        seeds=np.asarray(seeds, dtype=np.int64),
        maneuver_names=names,
        control_period=float(control_period),
        frame=str(TrackFrame.ROAD if frame == TrackFrame.WORLD else TrackFrame(frame)),
    )
    info = TrackInfo(scene=np.asarray(scenes, dtype=object), t_start=np.asarray(starts),
                     event_s=np.asarray(events, np.float64), axis=axis)
    return TrackSet(demos, issues, info, scene_axes, path)


NEIGHBOUR_SLOTS = 8
"""Other vehicles kept per window by :func:`scene_neighbours`: the nearest present ones."""


def scene_neighbours(every: TrackSet, track_id, end, slots: int = NEIGHBOUR_SLOTS):
    """The other vehicles around windows of recorded tracks: (points (N, K, 2, 2) float32, each one's
    positions one control period before and at the window's newest point, valid (N, K) bool).

    Window n is of the track of ``every`` with id ``track_id[n]``, its newest point at index
    ``end[n]``, i.e. at time ``t_start + end * control_period`` on the file's clock. The other vehicles are the tracks of ``every`` in the same scene and in the same
    frame (frame "world": travelling the same way along the scene's road, so their coordinates are
    the window's) that are recorded at both times, their positions linearly interpolated between
    their resampled points; the ``slots`` nearest at the newest time are kept (K = ``slots``; the
    rest padding, invalid). The scene column says which tracks share a road and ``t`` must then be
    one clock for them all; a file without it is one scene.
    """
    dt = every.demos.control_period
    index = {int(tid): k for k, tid in enumerate(every.demos.seeds)}
    own = np.array([index[int(tid)] for tid in np.asarray(track_id)], np.int64)
    pos, lengths = np.asarray(every.demos.positions, np.float64), np.asarray(every.demos.lengths)
    start = np.asarray(every.info.t_start, np.float64)
    stop = start + (lengths - 1) * dt
    group = [f"{s}|{a[0]:.6f},{a[1]:.6f}" for s, a in zip(every.info.scene, np.asarray(every.info.axis))]
    group = np.unique(np.asarray(group), return_inverse=True)[1]
    end = np.asarray(end, np.int64)
    t_now = start[own] + end * dt
    points = np.zeros((len(own), slots, 2, 2), np.float32)
    valid = np.zeros((len(own), slots), bool)
    slack = _GRID_SLACK * dt
    order = np.argsort(own, kind="stable")
    tracks_seen, first = np.unique(own[order], return_index=True)
    for track, rows in zip(tracks_seen, np.split(order, first[1:])):         # each track's windows
        times = t_now[rows, None] + np.array([-dt, 0.0])                       # (R, 2)
        others = np.flatnonzero((group == group[track]) & (start <= times[:, 0].max() + slack)
                                & (stop >= times[:, 1].min() - slack))
        others = others[others != track]
        if others.size == 0:
            continue
        k = (times[:, None, :] - start[None, others, None]) / dt               # (R, O, 2)
        last = (lengths[others] - 1)[None, :, None]
        present = np.all((k >= -_GRID_SLACK) & (k <= last + _GRID_SLACK), axis=-1)     # (R, O)
        k = np.clip(k, 0.0, last)
        lo = np.floor(k).astype(np.int64)
        hi = np.minimum(lo + 1, last)
        frac = (k - lo)[..., None]
        o = others[None, :, None]
        at = pos[o, lo] * (1 - frac) + pos[o, hi] * frac                        # (R, O, 2, 2)
        dist = np.linalg.norm(at[:, :, 1] - pos[track, end[rows]][:, None], axis=-1)
        near = np.argsort(np.where(present, dist, np.inf), axis=1, kind="stable")[:, :slots]
        take = min(slots, others.size)
        points[rows, :take] = np.take_along_axis(at, near[..., None, None], axis=1)
        valid[rows, :take] = np.take_along_axis(present, near, axis=1)
    return points, valid


def write_tracks_csv(path: str | Path, demos: Demonstrations,
                     t_start: np.ndarray | None = None, scene=None,
                     event_t: np.ndarray | None = None) -> None:
    """Write demonstrations in the ``track_id,t,x,y,label`` format that :func:`read_tracks` reads.

    Args:
      path: output file (overwritten).
      demos: the tracks; ``seeds`` become track ids, rows beyond ``lengths`` are not written.
      t_start: (N,) float, time (s) of each track's first point; zeros when omitted.
        Row k of track n is at ``t_start[n] + k * demos.control_period``.
      scene: (N,) values of a ``scene`` column (omitted when None).
      event_t: (N,) float, time (s, the clock of ``t``) of each track's event, NaN for none;
        an ``event_t`` column (omitted when None).
    """
    positions = np.asarray(demos.positions)
    lengths = np.asarray(demos.lengths)
    seeds = np.asarray(demos.seeds)
    maneuver = np.asarray(demos.maneuver)
    starts = np.zeros(len(lengths)) if t_start is None else np.asarray(t_start, np.float64)
    if len(set(seeds.tolist())) != len(seeds):
        raise ValueError("demos.seeds must be distinct: they become track ids")
    if starts.shape != lengths.shape:
        raise ValueError(f"t_start must have shape {lengths.shape}, got {starts.shape}")
    extra = (("scene",) if scene is not None else ()) + (("event_t",) if event_t is not None else ())
    with Path(path).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(COLUMNS + extra)
        for n in range(len(lengths)):
            label = demos.maneuver_names[maneuver[n]] if maneuver[n] >= 0 else ""
            times = starts[n] + demos.control_period * np.arange(lengths[n])
            tail = (() if scene is None else (str(scene[n]),)) + (
                () if event_t is None else
                ("" if not np.isfinite(event_t[n]) else repr(float(event_t[n])),))
            for k in range(lengths[n]):
                # 9 significant digits round-trip any float32 exactly.
                writer.writerow((int(seeds[n]), repr(float(times[k])),
                                 f"{positions[n, k, 0]:.9g}", f"{positions[n, k, 1]:.9g}", label)
                                + tail)
