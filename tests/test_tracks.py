"""CSV track reader: resampling against hand-solved and SciPy references, malformed input."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import interp1d

from jaxrisk.data.tracks import TrackFormatError, TrackIssue, read_tracks, write_tracks_csv
from jaxrisk.world.demos import Demonstrations

NAMES = ("keep_lane", "change_left")
HEADER = "track_id,t,x,y,label\n"
# Values pass through float32 storage; metre-scale coordinates keep ~1e-7 relative error.
POS_TOL = 1e-5


def write(tmp_path, body, header=HEADER, name="tracks.csv"):
    path = tmp_path / name
    path.write_text(header + body)
    return path


def good_track(tid, label="keep_lane", n=6, period=0.5):
    return "".join(f"{tid},{k * period},{10.0 * k},{0.1 * k},{label}\n" for k in range(n))


def test_resampling_matches_hand_computed_interpolation(tmp_path):
    # Track 4: samples at 0, 0.3, 1.0, 1.25 s; grid step 0.5 s covers 0, 0.5, 1.0 (1.5 > 1.25).
    # At 0.5 s: x = 3 + (0.2 / 0.7) * 7 = 5, y = 1 + (0.2 / 0.7) * (-2) = 0.428571...
    body = (
        "4,0.0,0.0,0.0,change_left\n4,0.3,3.0,1.0,change_left\n"
        "4,1.0,10.0,-1.0,change_left\n4,1.25,12.5,4.0,change_left\n"
    ) + good_track(5, label="", n=9)
    demos, issues = read_tracks(write(tmp_path, body), control_period=0.5,
                                maneuver_names=NAMES, min_length=2)
    assert issues == []
    np.testing.assert_array_equal(demos.seeds, [4, 5])
    np.testing.assert_array_equal(demos.lengths, [3, 9])
    np.testing.assert_array_equal(demos.maneuver, [1, -1])
    expected = np.array([[0.0, 0.0], [5.0, 1.0 - 0.4 / 0.7], [10.0, -1.0]])
    np.testing.assert_allclose(demos.positions[0, :3], expected, atol=POS_TOL)
    # Padding repeats the last valid point.
    np.testing.assert_array_equal(demos.positions[0, 3:], np.repeat(demos.positions[0, 2:3], 6, 0))
    assert demos.positions.dtype == np.float32 and demos.positions.shape == (2, 9, 2)
    assert demos.lengths.dtype == np.int32 and demos.seeds.dtype == np.int64
    assert demos.frame == "scenario" and demos.control_period == 0.5
    assert demos.maneuver_names == NAMES


@settings(max_examples=25, deadline=None)
@given(
    steps=st.lists(st.floats(0.05, 0.4), min_size=2, max_size=30),
    values=st.lists(st.floats(-50.0, 50.0), min_size=31, max_size=31),
    period=st.sampled_from([0.1, 0.2, 0.25]),
)
def test_resampling_matches_scipy_on_irregular_sampling(tmp_path_factory, steps, values, period):
    t = np.concatenate([[1.0], 1.0 + np.cumsum(steps)])
    x = np.asarray(values[: len(t)])
    y = -2.0 * x
    rows = zip(t.tolist(), x.tolist(), y.tolist())
    body = "".join(f"3,{ti!r},{xi!r},{yi!r},\n" for ti, xi, yi in rows)
    path = write(tmp_path_factory.mktemp("irregular"), body)
    demos, _ = read_tracks(path, control_period=period, maneuver_names=NAMES,
                           min_length=1, max_gap_factor=100.0)
    count = math.floor((t[-1] - t[0]) / period + 1e-4) + 1
    grid = np.minimum(t[0] + period * np.arange(count), t[-1])
    reference = interp1d(t, np.stack([x, y], -1), axis=0)(grid)
    assert demos.lengths[0] == count
    np.testing.assert_allclose(demos.positions[0, :count], reference, atol=POS_TOL * 50)


BAD_TRACKS = {
    "gap": ("2,0,0,0,keep_lane\n2,1,1,0,keep_lane\n2,2,2,0,keep_lane\n2,10,3,0,keep_lane\n"
            "2,11,4,0,keep_lane\n", "gap of 8 s"),
    "duplicate": ("2,0,0,0,keep_lane\n2,1,1,0,keep_lane\n2,1,2,0,keep_lane\n2,2,3,0,keep_lane\n",
                  "duplicated timestamp t=1 s"),
    "non_monotone": ("2,0,0,0,keep_lane\n2,2,1,0,keep_lane\n2,1,2,0,keep_lane\n"
                     "2,3,3,0,keep_lane\n", "time goes backwards"),
    "nan": ("2,0,0,0,keep_lane\n2,1,nan,0,keep_lane\n2,2,2,0,keep_lane\n", "NaN, inf or empty"),
    "inf": ("2,0,0,0,keep_lane\n2,1,1,inf,keep_lane\n2,2,2,0,keep_lane\n", "NaN, inf or empty"),
    "empty_cell": ("2,0,0,0,keep_lane\n2,,1,0,keep_lane\n2,2,2,0,keep_lane\n", "NaN, inf or empty"),
    "too_short": ("2,0,0,0,keep_lane\n2,0.5,1,0,keep_lane\n", "fewer than min_length=3"),
    "unknown_label": (good_track(2, label="u_turn"), "unknown label 'u_turn'"),
    "mixed_labels": (good_track(2, n=3) + "2,1.5,3,0,change_left\n", "mixed labels"),
    "mixed_with_empty": (good_track(2, n=3) + "2,1.5,3,0,\n", "mixed labels"),
}


@pytest.mark.parametrize("case", sorted(BAD_TRACKS))
def test_bad_track_is_reported_and_only_it_is_skipped(tmp_path, case):
    bad, message = BAD_TRACKS[case]
    path = write(tmp_path, good_track(1) + bad + good_track(3, label="change_left"))
    demos, issues = read_tracks(path, control_period=0.5, maneuver_names=NAMES, min_length=3)
    assert [i.track_id for i in issues] == [2]
    assert message in issues[0].reason, issues[0].reason
    np.testing.assert_array_equal(demos.seeds, [1, 3])
    np.testing.assert_array_equal(demos.maneuver, [0, 1])
    np.testing.assert_array_equal(demos.lengths, [6, 6])


def test_line_numbers_in_issue(tmp_path):
    # Header is line 1, track 1 lines 2-7, the NaN row of track 2 is line 9.
    path = write(tmp_path, good_track(1) + BAD_TRACKS["nan"][0])
    _, issues = read_tracks(path, control_period=0.5, maneuver_names=NAMES, min_length=3)
    assert issues == [TrackIssue(2, "NaN, inf or empty t/x/y at line(s) 9")]


def test_absolute_gap_limit(tmp_path):
    # Uniform 2 s sampling passes the relative rule (3 x median) but not max_gap_s=1.5.
    body = "".join(f"2,{2 * k},{k},0,keep_lane\n" for k in range(5))
    path = write(tmp_path, good_track(1) + body)
    demos, issues = read_tracks(path, control_period=0.5, maneuver_names=NAMES, min_length=3)
    assert issues == [] and demos.seeds.tolist() == [1, 2]
    demos, issues = read_tracks(path, control_period=0.5, maneuver_names=NAMES, min_length=3,
                                max_gap_s=1.5)
    assert [i.track_id for i in issues] == [2] and "max_gap_s" in issues[0].reason
    assert demos.seeds.tolist() == [1]


def test_missing_column_names_file_and_column(tmp_path):
    path = write(tmp_path, "1,0,0,keep_lane\n", header="track_id,t,x,label\n", name="nocol.csv")
    with pytest.raises(TrackFormatError, match=r"nocol\.csv: line 1 .*missing column\(s\) y"):
        read_tracks(path, control_period=0.5, maneuver_names=NAMES, min_length=1)


def test_no_usable_track_is_an_error(tmp_path):
    path = write(tmp_path, BAD_TRACKS["gap"][0], name="allbad.csv")
    with pytest.raises(TrackFormatError, match=r"allbad\.csv: no usable track .*track 2: gap"):
        read_tracks(path, control_period=0.5, maneuver_names=NAMES, min_length=1)
    empty = write(tmp_path, "", name="headeronly.csv")
    with pytest.raises(TrackFormatError, match="no usable track"):
        read_tracks(empty, control_period=0.5, maneuver_names=NAMES, min_length=1)


@pytest.mark.parametrize("row, where", [
    ("1,0,abc,0,keep_lane\n", r"line 3, column 'x': 'abc' is not a number"),
    ("1.5,0,0,0,keep_lane\n", r"line 3, column 'track_id': '1.5' is not an integer"),
    ("1,0,0\n", r"line 3: 3 field\(s\)"),
])
def test_unparseable_cell_names_line_and_column(tmp_path, row, where):
    path = write(tmp_path, "1,0,0,0,keep_lane\n" + row)
    with pytest.raises(TrackFormatError, match=where):
        read_tracks(path, control_period=0.5, maneuver_names=NAMES, min_length=1)


def test_road_frame_and_extra_columns(tmp_path):
    # Columns in another order plus an extra one; frame="road" is carried to the result.
    header = "label,y,speed,x,t,track_id\n"
    body = "".join(f"change_left,{0.5 * k},25,{25.0 * k},{k},8\n" for k in range(4))
    demos, issues = read_tracks(write(tmp_path, body, header=header), control_period=1.0,
                                maneuver_names=NAMES, frame="road", min_length=4)
    assert issues == [] and demos.frame == "road"
    np.testing.assert_allclose(demos.positions[0], [[25.0 * k, 0.5 * k] for k in range(4)])
    with pytest.raises(ValueError, match="frame must be one of"):
        read_tracks(write(tmp_path, body, header=header), control_period=1.0,
                    maneuver_names=NAMES, frame="lane", min_length=4)


@settings(max_examples=15, deadline=None)
@given(lengths=st.lists(st.integers(1, 12), min_size=1, max_size=5), seed=st.integers(0, 2**31))
def test_write_then_read_round_trip(tmp_path_factory, lengths, seed):
    rng = np.random.default_rng(seed)
    n, t_max = len(lengths), max(lengths)
    positions = rng.normal(0.0, 30.0, (n, t_max, 2)).astype(np.float32)
    for i, length in enumerate(lengths):
        positions[i, length:] = positions[i, length - 1]
    demos = Demonstrations(
        positions=positions, lengths=np.asarray(lengths, np.int32),
        maneuver=rng.integers(-1, len(NAMES), n).astype(np.int32),
        seeds=rng.choice(10**9, n, replace=False).astype(np.int64),
        maneuver_names=NAMES, control_period=0.2, frame="road",
    )
    t_start = rng.uniform(-100.0, 1000.0, n)
    path = tmp_path_factory.mktemp("rt") / "rt.csv"
    write_tracks_csv(path, demos, t_start=t_start)
    back, issues = read_tracks(path, control_period=0.2, maneuver_names=NAMES, frame="road",
                               min_length=1)
    assert issues == []
    for field in ("lengths", "maneuver", "seeds"):
        np.testing.assert_array_equal(getattr(back, field), getattr(demos, field))
    np.testing.assert_allclose(back.positions, demos.positions, atol=POS_TOL)
