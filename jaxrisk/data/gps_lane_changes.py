"""Labelled road-frame windows from the real GPS lane-change recordings (Driessen, TU Delft).

The data folder (see its SOURCE.txt) holds three highway trips of one car, each recorded
by four receivers at 1 Hz, with a map-matched lateral ``offset`` (m, a left lane change
makes it decrease) and 215 hand-annotated lane changes (``t_lc`` on the receivers' clock
``t``, ``direction`` left/right). The folder is read in place, never copied.

Frame ("road", as the synthetic world): x = distance travelled since the window's first
point, the cumulative length of the receiver's projected path (``x_gps``, ``y_gps``; at
~25 m/s the lateral part of each 1 s step changes it by < 0.1 %), so x needs no speed
column, whose units differ between receivers; y = -offset, so that left is +y and
``change_left`` windows climb.

Windows, all of ``n = (before_s + after_s) / control_period + 1`` points on a uniform grid,
linearly interpolated from the receiver's samples:

- ``change_left`` / ``change_right``: from ``t_lc - before_s`` to ``t_lc + after_s``. The
  median lateral profile around ``t_lc`` (all trips and receivers) is flat before
  t_lc - 3 s and settles by t_lc + 5 s, so the default 6 s either side holds the whole
  maneuver plus a second of lane keeping at each end. Annotations typed ``aborted`` are
  skipped (there is no completed change to learn).
- ``keep_lane``: consecutive non-overlapping windows of the same length, tiled from the
  start of every stretch of contiguous data on "straight" road sections that lies at least
  ``guard_s`` (default 10 s) from every annotated ``t_lc``. Interchange curves are left
  out: there the map-matched offset drifts by metres (median |dy| over 12 s 2.2 m,
  against 0.85 m on straights) without any annotated lane change.

A window is skipped, with its reason, when it runs past the recording, when a step
between the samples it uses exceeds ``max_gap_s`` (default 2 s: one missing fix is
interpolated, more is not), when it uses a missing value, or when the offset shows a
map-matching failure: ``|offset| > max_abs_offset`` (default 15 m, beyond the widest
carriageway) or a lateral jump faster than ``max_lateral_speed`` (default 4 m/s, several
times a lane change's lateral speed).

Track ids (``Demonstrations.seeds``) encode the window: ``trip * 1_000_000 +
receiver_index * 100_000 + k``, k counting the windows of that trip and receiver in time.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from collections.abc import Sequence
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxrisk.data.tracks import pad_tracks, write_tracks_csv
from jaxrisk.world.demos import Demonstrations

RECEIVERS = ("GlobalSat", "GoPro", "P20", "S9")
TRIPS = (1, 2, 3)
MANEUVER_NAMES = ("keep_lane", "change_left", "change_right")
KEEP, LEFT, RIGHT = range(3)
TRAIN_TRIPS = (1, 2)
TEST_TRIP = 3
# SOURCE.txt's check: |offset(t_lc + 4 s) - offset(t_lc - 4 s)| > 2 m in about 85 %.
CHECK_HALF_SPAN_S = 4.0
CHECK_DELTA_M = 2.0
_TRACK_ID_TRIP = 1_000_000
_TRACK_ID_RECEIVER = 100_000

# The project reads ../shared/data next to the checkout in place; JAXRISK_GPS_DATA overrides.
DATA_ROOT = Path(os.environ.get("JAXRISK_GPS_DATA",
                                Path(__file__).resolve().parents[3] / "shared" / "data" / "gps-lane-changes"))


class Recording(NamedTuple):
    """One receiver's samples of one trip (float64: the clock runs to ~4000 s).

    Fields:
      t: (T,) float64, strictly increasing time (s), the annotations' clock.
      s: (T,) float64, cumulative path length (m); NaN where the position is missing.
      y: (T,) float64, lateral position -offset (m, left = +y); NaN where missing.
      straight: (T,) bool, the sample's ``road type`` is "straight" (not an interchange curve).
    """

    t: np.ndarray
    s: np.ndarray
    y: np.ndarray
    straight: np.ndarray


class Annotation(NamedTuple):
    """One annotated lane change: ``t_lc`` (s), ``direction`` ("left"/"right"),
    ``aborted`` (bool, annotation type "aborted"), ``row`` (int, 0-based data row)."""

    t_lc: float
    direction: str
    aborted: bool
    row: int


class WindowMeta(NamedTuple):
    """Per-window metadata, aligned with the windows' Demonstrations.

    Fields:
      trip:          (N,) int32, trip number 1..3.
      receiver:      (N,) int32, index into RECEIVERS.
      t_start:       (N,) float64, recording time (s) of the window's first point.
      t_event_index: (N,) int32, grid index of t_lc in the window (before_s / period);
                     -1 for keep_lane windows.
      annotation:    (N,) int32, row of the window's annotation in its trip's file; -1 for
                     keep_lane windows.
      other_events:  (N,) int32, number of other annotated t_lc inside the window (lane
                     changes in quick succession); filter on it for isolated maneuvers.
    """

    trip: np.ndarray
    receiver: np.ndarray
    t_start: np.ndarray
    t_event_index: np.ndarray
    annotation: np.ndarray
    other_events: np.ndarray


class SkippedWindow(NamedTuple):
    """A candidate window that was not used: trip, receiver name, maneuver name,
    t_start (s), reason."""

    trip: int
    receiver: str
    maneuver: str
    t_start: float
    reason: str


class GpsWindows(NamedTuple):
    """Result of :func:`load_windows`: ``demos`` (road frame), ``meta`` (WindowMeta),
    ``skipped`` (tuple of SkippedWindow), ``annotations`` (dict trip -> count of
    annotations read, aborted included)."""

    demos: Demonstrations
    meta: WindowMeta
    skipped: tuple[SkippedWindow, ...]
    annotations: dict[int, int]


class Conversion(NamedTuple):
    """Result of :func:`convert`: ``paths`` (name -> written CSV), ``summary`` (dict per
    file, see :func:`summarize`), ``text`` (the printable summary)."""

    paths: dict[str, Path]
    summary: dict[str, dict]
    text: str


def _require(path: Path) -> Path:
    if not path.exists():
        raise FileNotFoundError(
            f"{path} not found: expected the gps-lane-changes data folder layout "
            "(gps/0N GPS <receiver>*.csv, lane change annotations/...trip N.csv)"
        )
    return path


def _rows(path: Path) -> list[dict[str, str]]:
    with _require(path).open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def _column(rows: list[dict[str, str]], name: str, path: Path) -> np.ndarray:
    if rows and name not in rows[0]:
        raise ValueError(f"{path}: no column {name!r}")
    return np.array([float(r[name]) if r[name].strip() else math.nan for r in rows])


def recording_path(root: str | Path, trip: int, receiver: str) -> Path:
    """The file of ``receiver`` (one of RECEIVERS) for ``trip``."""
    if receiver not in RECEIVERS or trip not in TRIPS:
        raise ValueError(f"unknown trip/receiver {trip}/{receiver!r}: use {TRIPS} x {RECEIVERS}")
    folder = _require(Path(root) / "gps")
    matches = sorted(folder.glob(f"{trip:02d} GPS {receiver}*.csv"))
    if len(matches) != 1:
        raise FileNotFoundError(f"{folder}: expected one '{trip:02d} GPS {receiver}*.csv', "
                                f"found {len(matches)}")
    return matches[0]


def read_recording(root: str | Path, trip: int, receiver: str) -> Recording:
    """Read one receiver's trip as a :class:`Recording`."""
    path = recording_path(root, trip, receiver)
    rows = _rows(path)
    t = _column(rows, "t", path)
    if not (np.isfinite(t).all() and (np.diff(t) > 0).all()):
        raise ValueError(f"{path}: column 't' is not finite and strictly increasing")
    px, py = _column(rows, "x_gps", path), _column(rows, "y_gps", path)
    step = np.hypot(np.diff(px), np.diff(py))
    s = np.concatenate([[0.0], np.nancumsum(step)])
    s[~(np.isfinite(px) & np.isfinite(py))] = math.nan
    straight = np.array([r["road type"].strip() == "straight" for r in rows])
    return Recording(t=t, s=s, y=-_column(rows, "offset", path), straight=straight)


def read_annotations(root: str | Path, trip: int) -> list[Annotation]:
    """The annotated lane changes of ``trip``, in file order."""
    path = Path(root) / "lane change annotations" / (
        f"lane change annotations with sections trip {trip}.csv")
    annotations = []
    for row, r in enumerate(_rows(path)):
        direction = r["direction"].strip()
        if direction not in ("left", "right"):
            raise ValueError(f"{path}: data row {row}: direction {direction!r} "
                             "is not left/right")
        annotations.append(Annotation(float(r["t_lc"]), direction,
                                      r.get("type", "").strip() == "aborted", row))
    return annotations


def _window_problem(rec: Recording, start: float, stop: float, max_gap_s: float,
                    max_lateral_speed: float, max_abs_offset: float) -> str | None:
    if start < rec.t[0] or stop > rec.t[-1]:
        return "runs past the recording"
    first = int(np.searchsorted(rec.t, start, side="right")) - 1
    last = int(np.searchsorted(rec.t, stop, side="left"))
    t, s, y = (a[first: last + 1] for a in (rec.t, rec.s, rec.y))
    dt = np.diff(t)
    if (dt > max_gap_s).any():
        return f"gap longer than max_gap_s={max_gap_s:g} s in the recording"
    if not (np.isfinite(s).all() and np.isfinite(y).all()):
        return "missing position or offset"
    if (np.abs(y) > max_abs_offset).any():
        return f"|offset| > {max_abs_offset:g} m (map-matching failure)"
    if (np.abs(np.diff(y)) > max_lateral_speed * dt).any():
        return f"lateral jump faster than {max_lateral_speed:g} m/s (map-matching failure)"
    return None


def _keep_lane_starts(rec: Recording, t_events: np.ndarray, span: float, period: float,
                      guard_s: float, max_gap_s: float) -> list[float]:
    """Start times of non-overlapping keep_lane windows in event-free contiguous data."""
    valid = np.isfinite(rec.s) & np.isfinite(rec.y) & rec.straight
    breaks = np.flatnonzero((np.diff(rec.t) > max_gap_s) | ~valid[1:] | ~valid[:-1])
    run_edges = np.concatenate([[0], breaks + 1])
    run_ends = np.concatenate([breaks, [len(rec.t) - 1]])
    events = np.sort(t_events)
    starts = []
    for a, b in zip(run_edges, run_ends):
        lo, hi = rec.t[a], rec.t[b]
        # Cut the run at every event's exclusion zone (t_lc - guard, t_lc + guard).
        cuts = [(lo, hi)]
        for e in events:
            cuts = [piece for c0, c1 in cuts
                    for piece in ((c0, min(c1, e - guard_s)), (max(c0, e + guard_s), c1))
                    if piece[1] > piece[0]]
        for c0, c1 in cuts:
            count = int(math.floor((c1 - c0 + period) / (span + period) + 1e-9))
            starts.extend(c0 + k * (span + period) for k in range(count))
    return starts


def _steps(seconds: float, period: float, name: str) -> int:
    steps = round(seconds / period)
    if steps < 0 or abs(steps * period - seconds) > 1e-9 * max(1.0, seconds):
        raise ValueError(f"{name}={seconds} must be a non-negative multiple of "
                         f"control_period={period}")
    return steps


def load_windows(
    root: str | Path,
    trips: Sequence[int] = TRAIN_TRIPS,
    receivers: Sequence[str] | None = None,
    *,
    before_s: float = 6.0,
    after_s: float = 6.0,
    control_period: float = 1.0,
    guard_s: float = 10.0,
    max_gap_s: float = 2.0,
    max_abs_offset: float = 15.0,
    max_lateral_speed: float = 4.0,
) -> GpsWindows:
    """Cut labelled road-frame windows (module docstring) for the given trips and receivers.

    Args:
      root: the gps-lane-changes folder.
      trips: trip numbers (1..3).
      receivers: names from RECEIVERS; all four when None.
      before_s, after_s: window extent around t_lc (s), multiples of control_period.
      control_period: grid step (s).
      guard_s: minimum distance (s) of every keep_lane point from any annotated t_lc.
      max_gap_s, max_abs_offset, max_lateral_speed: window rejection rules.

    Returns:
      GpsWindows; windows ordered by trip, receiver, then time.
    """
    if not control_period > 0:
        raise ValueError(f"control_period must be > 0, got {control_period}")
    k_before = _steps(before_s, control_period, "before_s")
    n_points = k_before + _steps(after_s, control_period, "after_s") + 1
    if n_points < 2:
        raise ValueError("before_s + after_s must span at least one control period")
    span = (n_points - 1) * control_period
    receivers = RECEIVERS if receivers is None else tuple(receivers)
    rules = dict(max_gap_s=max_gap_s, max_lateral_speed=max_lateral_speed,
                 max_abs_offset=max_abs_offset)

    windows, maneuver, seeds = [], [], []
    meta = {f: [] for f in WindowMeta._fields}
    skipped: list[SkippedWindow] = []
    counts: dict[int, int] = {}
    for trip in trips:
        annotations = read_annotations(root, trip)
        counts[trip] = len(annotations)
        t_events = np.array([a.t_lc for a in annotations])
        for receiver in receivers:
            rec = read_recording(root, trip, receiver)
            candidates = [(a.t_lc - k_before * control_period,
                           LEFT if a.direction == "left" else RIGHT, a)
                          for a in annotations]
            candidates += [(t0, KEEP, None) for t0 in _keep_lane_starts(
                rec, t_events, span, control_period, guard_s, max_gap_s)]
            k = 0
            for t0, m, ann in sorted(candidates, key=lambda c: c[0]):
                problem = ("annotated as aborted" if ann is not None and ann.aborted
                           else _window_problem(rec, t0, t0 + span, **rules))
                if problem:
                    skipped.append(SkippedWindow(trip, receiver, MANEUVER_NAMES[m], t0, problem))
                    continue
                grid = t0 + control_period * np.arange(n_points)
                s = np.interp(grid, rec.t, rec.s)
                windows.append(np.stack([s - s[0], np.interp(grid, rec.t, rec.y)], axis=-1))
                maneuver.append(m)
                seeds.append(trip * _TRACK_ID_TRIP
                             + RECEIVERS.index(receiver) * _TRACK_ID_RECEIVER + k)
                k += 1
                inside = (t_events >= t0) & (t_events <= t0 + span)
                others = int(inside.sum()) - (ann is not None)
                for field, value in zip(WindowMeta._fields, (
                        trip, RECEIVERS.index(receiver), t0, -1 if ann is None else k_before,
                        -1 if ann is None else ann.row, others)):
                    meta[field].append(value)
    if not windows:
        raise ValueError(f"{root}: no usable window for trips {tuple(trips)}, "
                         f"receivers {receivers}")
    positions, lengths = pad_tracks(windows)
    demos = Demonstrations(
        positions=positions, lengths=lengths, maneuver=np.asarray(maneuver, np.int32),
        seeds=np.asarray(seeds, np.int64), maneuver_names=MANEUVER_NAMES,
        control_period=float(control_period), frame="road",
    )
    dtypes = dict(trip=np.int32, receiver=np.int32, t_start=np.float64,
                  t_event_index=np.int32, annotation=np.int32, other_events=np.int32)
    window_meta = WindowMeta(**{f: np.asarray(v, dtypes[f]) for f, v in meta.items()})
    return GpsWindows(demos, window_meta, tuple(skipped), counts)


def summarize(windows: GpsWindows) -> dict:
    """Counts and lateral-displacement checks of a :class:`GpsWindows`.

    Returns a JSON-ready dict: ``counts`` ({"trip T receiver": {maneuver: n}}),
    ``skipped`` ({"maneuver: reason": n}), ``annotations`` (total read, per receiver),
    ``lane_change_windows``, ``lane_change_windows_with_other_events``,
    ``frac_window_dy_gt_2m`` (|y_last - y_first| > 2 m among lane-change windows),
    ``frac_dy_pm4s_gt_2m`` (|y(t_lc + 4 s) - y(t_lc - 4 s)| > 2 m, SOURCE.txt's check;
    None when the window is shorter), ``mean_dy`` ({maneuver: mean y_last - y_first, m})
    and ``keep_lane_abs_dy_p50_p90`` (m).
    """
    demos, meta = windows.demos, windows.meta
    last = demos.positions[np.arange(len(demos.lengths)), demos.lengths - 1, 1]
    dy = (last - demos.positions[:, 0, 1]).astype(np.float64)
    counts = Counter((int(t), RECEIVERS[r], MANEUVER_NAMES[m])
                     for t, r, m in zip(meta.trip, meta.receiver, demos.maneuver))
    keys = sorted({(t, r) for t, r, _ in counts})
    change = demos.maneuver != KEEP
    half = round(CHECK_HALF_SPAN_S / demos.control_period)
    event = int(meta.t_event_index[change][0]) if change.any() else -1
    pm4 = None
    if change.any() and event >= half and event + half < demos.positions.shape[1]:
        d4 = demos.positions[change, event + half, 1] - demos.positions[change, event - half, 1]
        pm4 = float(np.mean(np.abs(d4) > CHECK_DELTA_M))
    keep = np.abs(dy[~change])
    return {
        "counts": {f"trip {t} {r}": {m: counts[(t, r, m)] for m in MANEUVER_NAMES}
                   for t, r in keys},
        "skipped": dict(Counter(f"{s.maneuver}: {s.reason}" for s in windows.skipped)),
        "lane_change_windows_with_other_events": int((meta.other_events[change] > 0).sum()),
        "annotations": int(sum(windows.annotations.values())),
        "lane_change_windows": int(change.sum()),
        "frac_window_dy_gt_2m": float(np.mean(np.abs(dy[change]) > CHECK_DELTA_M))
        if change.any() else None,
        "frac_dy_pm4s_gt_2m": pm4,
        "mean_dy": {m: float(dy[demos.maneuver == i].mean())
                    for i, m in enumerate(MANEUVER_NAMES) if (demos.maneuver == i).any()},
        "keep_lane_abs_dy_p50_p90": [float(v) for v in np.percentile(keep, [50, 90])]
        if keep.size else None,
    }


def format_summary(summary: dict) -> str:
    """Human-readable text of :func:`summarize`'s dict."""
    lines = [f"{'':22s}" + "".join(f"{m:>14s}" for m in MANEUVER_NAMES)]
    lines += [f"{key:22s}" + "".join(f"{c[m]:14d}" for m in MANEUVER_NAMES)
              for key, c in summary["counts"].items()]
    lines.append(f"annotations read: {summary['annotations']} per receiver; lane-change windows "
                 f"kept: {summary['lane_change_windows']}, of which "
                 f"{summary['lane_change_windows_with_other_events']} hold another t_lc")
    lines += [f"skipped {n:4d}: {reason}" for reason, n in sorted(summary["skipped"].items())]

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f} %"
    lines.append(f"lane-change windows with |dy| > 2 m: over the window "
                 f"{pct(summary['frac_window_dy_gt_2m'])}, over t_lc +- 4 s "
                 f"{pct(summary['frac_dy_pm4s_gt_2m'])} (SOURCE.txt: ~85 %)")
    lines.append("mean dy: " + ", ".join(f"{m} {v:+.2f} m" for m, v in summary["mean_dy"].items()))
    if summary["keep_lane_abs_dy_p50_p90"] is not None:
        p50, p90 = summary["keep_lane_abs_dy_p50_p90"]
        lines.append(f"keep_lane |dy|: median {p50:.2f} m, 90th percentile {p90:.2f} m")
    return "\n".join(lines)


def write_windows_csv(path: str | Path, windows: GpsWindows) -> None:
    """Write windows in the generic ``track_id,t,x,y,label,scene,event_t`` format (t on the
    recording clock; scene ``trip T <receiver>``; event_t the annotated t_lc of lane-change
    windows, empty for keep_lane)."""
    meta = windows.meta
    event = np.where(meta.t_event_index >= 0,
                     meta.t_start + meta.t_event_index * windows.demos.control_period, np.nan)
    scene = [f"trip {t} {RECEIVERS[r]}" for t, r in zip(meta.trip, meta.receiver)]
    write_tracks_csv(path, windows.demos, t_start=meta.t_start, scene=scene, event_t=event)


def convert(root: str | Path, out_dir: str | Path, **window_options) -> Conversion:
    """Write ``train.csv`` (trips 1-2, all receivers), ``test.csv`` (trip 3, all receivers)
    and ``test_<receiver>.csv`` (trip 3, one receiver each).

    ``window_options`` are :func:`load_windows`' keyword arguments. Read the CSVs back with
    ``read_tracks(path, control_period=..., maneuver_names=MANEUVER_NAMES, frame="road",
    min_length=...)``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = {"train": (TRAIN_TRIPS, RECEIVERS), "test": ((TEST_TRIP,), RECEIVERS)}
    jobs.update({f"test_{r}": ((TEST_TRIP,), (r,)) for r in RECEIVERS})
    paths, summary, texts = {}, {}, []
    for name, (trips, receivers) in jobs.items():
        windows = load_windows(root, trips, receivers, **window_options)
        paths[name] = out / f"{name}.csv"
        write_windows_csv(paths[name], windows)
        summary[name] = summarize(windows)
        texts.append(f"== {paths[name]}\n{format_summary(summary[name])}")
    return Conversion(paths, summary, "\n".join(texts))
