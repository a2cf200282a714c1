"""GPS lane-change converter: a hand-built folder, then the real recordings (skipped if absent)."""

import csv

import numpy as np
import pytest

from jaxrisk.data import gps_lane_changes as gps
from jaxrisk.data.tracks import read_tracks

ROOT = gps.DATA_ROOT
real_data = pytest.mark.skipif(
    not (ROOT / "gps").is_dir(),
    reason=f"real GPS lane-change data folder {ROOT} is absent",
)
POS_TOL = 1e-4  # float32 storage of metre-scale positions
SPEED = 25.0  # m/s of the hand-built recording


def make_folder(tmp_path):
    """Trip 1, receiver S9, 1 Hz over t = 0..500 s, driving east at 25 m/s.

    Left lane change annotated at t_lc = 102 s: offset falls linearly from 0 to -3.5 m over
    100..104 s. Samples 301..304 are missing (5 s gap), the offset spikes to 8 m at 400 s
    (map-matching failure) and 200..250 s is an interchange curve.
    """
    t = np.array([k for k in range(501) if not 300 < k < 305], dtype=float)
    offset = -np.clip((t - 100.0) / 4.0, 0.0, 1.0) * 3.5
    offset[t == 400] = 8.0
    (tmp_path / "gps").mkdir()
    with (tmp_path / "gps" / "01 GPS S9.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "x_gps", "y_gps", "offset", "road type"])
        for ti, oi in zip(t, offset):
            w.writerow([ti, 1000.0 + SPEED * ti, 5000.0, oi,
                        "curve" if 200 <= ti <= 250 else "straight"])
    ann = tmp_path / "lane change annotations"
    ann.mkdir()
    (ann / "lane change annotations with sections trip 1.csv").write_text(
        "type,direction,t_lc\n,left,102.0\n")
    return tmp_path


def test_hand_built_recording(tmp_path):
    root = make_folder(tmp_path)
    w = gps.load_windows(root, trips=(1,), receivers=("S9",), before_s=6.0, after_s=6.0)
    change = np.flatnonzero(w.demos.maneuver == gps.LEFT)
    assert change.size == 1
    i = change[0]
    # Grid 96..108 s: x = distance since 96 s, y = -offset rises 0.875 m per second 100..104.
    expected_y = np.clip((np.arange(96.0, 109.0) - 100.0) / 4.0, 0.0, 1.0) * 3.5
    np.testing.assert_allclose(w.demos.positions[i, :, 0], SPEED * np.arange(13), atol=POS_TOL)
    np.testing.assert_allclose(w.demos.positions[i, :, 1], expected_y, atol=POS_TOL)
    assert (w.meta.t_start[i], w.meta.t_event_index[i], w.meta.annotation[i]) == (96.0, 6, 0)
    assert w.meta.other_events[i] == 0
    # keep_lane tiles of 13 points with a one-step gap, >= 10 s from t_lc, straight, no gap:
    # [0, 92] -> 7, [112, 199] -> 6, [251, 300] -> 3, [305, 500] -> 15 minus the one at
    # 396..408 holding the spike.
    keep = w.demos.maneuver == gps.KEEP
    starts = w.meta.t_start[keep]
    expected = np.concatenate([0 + 13 * np.arange(7), 112 + 13 * np.arange(6),
                               251 + 13 * np.arange(3), 305 + 13 * np.arange(15)])
    np.testing.assert_array_equal(starts, expected[expected != 396])  # also: in time order
    assert [(s.maneuver, s.t_start) for s in w.skipped] == [("keep_lane", 396.0)]
    assert "lateral jump" in w.skipped[0].reason
    assert (w.demos.lengths == 13).all() and w.demos.frame == "road"
    # Before the change the car is at y = 0, after it at y = 3.5 m, straight in each window.
    keep_y = w.demos.positions[keep, :, 1]
    np.testing.assert_allclose(keep_y, np.broadcast_to(
        np.where(starts < 100, 0.0, 3.5)[:, None], keep_y.shape), atol=POS_TOL)
    np.testing.assert_array_equal(w.demos.seeds[:3], 1_000_000 + 300_000 + np.arange(3))


def test_hand_built_rejections(tmp_path):
    root = make_folder(tmp_path)
    # The change window 96..108 is clean; a tighter jump limit rejects the 0.875 m/s ramp,
    # a smaller offset bound rejects its 3.5 m end.
    for options, reason in [({"max_lateral_speed": 0.5}, "lateral jump"),
                            ({"max_abs_offset": 3.0}, "|offset| > 3 m")]:
        w = gps.load_windows(root, trips=(1,), receivers=("S9",), **options)
        assert not (w.demos.maneuver == gps.LEFT).any()
        lc = [s for s in w.skipped if s.maneuver == "change_left"]
        assert len(lc) == 1 and reason in lc[0].reason, lc
    # A change window straddling the 5 s gap is rejected.
    ann = root / "lane change annotations" / "lane change annotations with sections trip 1.csv"
    ann.write_text("type,direction,t_lc\n,right,302.0\n")
    w = gps.load_windows(root, trips=(1,), receivers=("S9",))
    assert [s.reason for s in w.skipped if s.maneuver == "change_right"] == [
        "gap longer than max_gap_s=2 s in the recording"]


def test_argument_and_folder_errors(tmp_path):
    with pytest.raises(ValueError, match="multiple of control_period"):
        gps.load_windows(make_folder(tmp_path), trips=(1,), receivers=("S9",), before_s=2.5)
    with pytest.raises(FileNotFoundError, match="gps-lane-changes data folder"):
        gps.load_windows(tmp_path / "nowhere", trips=(1,))
    with pytest.raises(ValueError, match="unknown trip/receiver"):
        gps.recording_path(tmp_path, 1, "iPhone")


def annotation_directions(trip):
    name = f"lane change annotations with sections trip {trip}.csv"
    path = ROOT / "lane change annotations" / name
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    return [r["direction"] for r in rows], np.array([float(r["t_lc"]) for r in rows])


@pytest.fixture(scope="module")
def all_windows():
    return gps.load_windows(ROOT, trips=gps.TRIPS)


@real_data
def test_real_counts_match_annotation_files(all_windows):
    w = all_windows
    assert sum(len(annotation_directions(t)[0]) for t in gps.TRIPS) == 215
    assert w.annotations == {1: 58, 2: 77, 3: 80}
    for trip in gps.TRIPS:
        directions, _ = annotation_directions(trip)
        for r, receiver in enumerate(gps.RECEIVERS):
            for m, direction in ((gps.LEFT, "left"), (gps.RIGHT, "right")):
                kept = np.sum((w.meta.trip == trip) & (w.meta.receiver == r)
                              & (w.demos.maneuver == m))
                skipped = sum(s.trip == trip and s.receiver == receiver
                              and s.maneuver == gps.MANEUVER_NAMES[m] for s in w.skipped)
                assert kept + skipped == directions.count(direction), (trip, receiver, m)
    # Most windows survive: at least 90 % of the 4 x 215 candidate lane-change windows.
    assert np.sum(w.demos.maneuver != gps.KEEP) >= 0.9 * 4 * 215


@real_data
def test_real_windows_follow_raw_offsets(all_windows):
    # Independent check of sign, clock and interpolation: y = -offset at the grid times.
    w = all_windows
    rng = np.random.default_rng(0)
    for i in rng.choice(len(w.demos.lengths), 20, replace=False):
        trip, receiver = int(w.meta.trip[i]), gps.RECEIVERS[w.meta.receiver[i]]
        with gps.recording_path(ROOT, trip, receiver).open(newline="") as f:
            rows = list(csv.DictReader(f))
        t = np.array([float(r["t"]) for r in rows])
        offset = np.array([float(r["offset"] or "nan") for r in rows])
        grid = w.meta.t_start[i] + np.arange(w.demos.lengths[i])
        np.testing.assert_allclose(w.demos.positions[i, :, 1], -np.interp(grid, t, offset),
                                   atol=POS_TOL)
        # Distance travelled over 12 s at highway speed.
        assert 100.0 < w.demos.positions[i, -1, 0] < 600.0


@real_data
def test_real_lateral_displacements(all_windows):
    w = all_windows
    d = w.demos
    dy = d.positions[:, -1, 1] - d.positions[:, 0, 1]
    assert dy[d.maneuver == gps.LEFT].mean() > 2.0
    assert dy[d.maneuver == gps.RIGHT].mean() < -2.0
    keep = np.abs(dy[d.maneuver == gps.KEEP])
    assert np.median(keep) < 1.5 and abs(dy[d.maneuver == gps.KEEP].mean()) < 0.5
    summary = gps.summarize(w)
    # SOURCE.txt: about 85 % of annotations have |offset(t+4) - offset(t-4)| > 2 m.
    assert 0.8 < summary["frac_dy_pm4s_gt_2m"] < 0.92
    assert summary["lane_change_windows"] == int(np.sum(d.maneuver != gps.KEEP))


@real_data
def test_real_keep_lane_windows_avoid_annotations(all_windows):
    w = all_windows
    span = 12.0
    for trip in gps.TRIPS:
        _, t_lc = annotation_directions(trip)
        for r in range(len(gps.RECEIVERS)):
            sel = (w.meta.trip == trip) & (w.meta.receiver == r) & (w.demos.maneuver == gps.KEEP)
            starts = np.sort(w.meta.t_start[sel])
            assert starts.size > 20
            assert (np.diff(starts) > span).all()  # no shared sample
            nearest = np.min(np.maximum(t_lc[None] - (starts[:, None] + span),
                                        starts[:, None] - t_lc[None]), axis=1)
            assert (nearest >= 10.0 - 1e-9).all()


@real_data
def test_real_convert_round_trip(tmp_path):
    result = gps.convert(ROOT, tmp_path)
    assert set(result.paths) == {"train", "test"} | {f"test_{r}" for r in gps.RECEIVERS}
    assert "change_left" in result.text
    for name, trips, receivers in [("train", (1, 2), None), ("test_P20", (3,), ("P20",))]:
        expected = gps.load_windows(ROOT, trips, receivers).demos
        back, issues = read_tracks(result.paths[name], control_period=1.0,
                                   maneuver_names=gps.MANEUVER_NAMES, frame="road", min_length=13)
        assert issues == []
        for field in ("lengths", "maneuver", "seeds"):
            np.testing.assert_array_equal(getattr(back, field), getattr(expected, field))
        np.testing.assert_allclose(back.positions, expected.positions, atol=POS_TOL)
        assert back.frame == "road" and back.maneuver_names == gps.MANEUVER_NAMES
