"""The other vehicles around recorded tracks (``scene`` column, a common clock): hand-built cases and
the lane-change world's own scenes written to a CSV and read back."""

import numpy as np
import pytest

from jaxrisk.config import load_config
from jaxrisk.data.tracks import read_track_set, scene_neighbours, write_tracks_csv
from jaxrisk.intent.from_config import horizon_periods
from jaxrisk.intent.longitudinal import track_scene_windows, track_windows
from jaxrisk.world.demos import demonstration_rollouts, scene_demonstrations

DT = 0.2


def write_rows(path, rows):
    """rows: (track_id, t, x, y, label, scene)."""
    with open(path, "w") as f:
        f.write("track_id,t,x,y,label,scene\n")
        for r in rows:
            f.write(",".join(str(v) for v in r) + "\n")


def straight(tid, t0, n, x0, y, speed, scene="a", label="keep_lane", direction=1.0):
    return [(tid, round(t0 + k * DT, 6), x0 + direction * speed * k * DT, y, label, scene) for k in range(n)]


def read(path, frame="road"):
    return read_track_set(path, control_period=DT, maneuver_names=("keep_lane", "change_left"), frame=frame,
                          min_length=2)


def test_neighbours_share_the_scene_and_the_clock_and_are_interpolated(tmp_path):
    """Track 1 at 10 m/s from t = 0; track 2 starts 0.1 s later (between grid points) 20 m ahead at 8
    m/s; track 3 is in another scene; track 4 ends before track 1's second window."""
    rows = (straight(1, 0.0, 20, 0.0, 0.0, 10.0) + straight(2, 0.1, 30, 20.0, 3.5, 8.0)
            + straight(3, 0.0, 20, 5.0, 0.0, 10.0, scene="b") + straight(4, 0.0, 3, 40.0, 0.0, 5.0))
    path = tmp_path / "t.csv"
    write_rows(path, rows)
    every = read(path)
    ids = np.array([1, 1])
    points, valid = scene_neighbours(every, ids, np.array([2, 10]), slots=3)
    assert points.shape == (2, 3, 2, 2) and valid.shape == (2, 3)
    # Window ending at t = 0.4 s: track 2 (at 0.2 and 0.4 s: 0.1 and 0.3 s into it) and track 4.
    assert valid[0].tolist() == [True, True, False]
    t = np.array([0.2, 0.4])
    want2 = np.stack([20.0 + 8.0 * (t - 0.1), np.full(2, 3.5)], -1)
    want4 = np.stack([40.0 + 5.0 * t, np.zeros(2)], -1)
    near = sorted([points[0, 0], points[0, 1]], key=lambda p: p[1, 0])      # track 2 is the nearer
    np.testing.assert_allclose(near[0], want2, atol=1e-4)
    np.testing.assert_allclose(near[1], want4, atol=1e-4)
    # At t = 2.0 s only track 2 is still recorded; track 3 never counts (another scene).
    assert valid[1].tolist() == [True, False, False]
    np.testing.assert_allclose(points[1, 0, :, 0], 20.0 + 8.0 * (np.array([1.8, 2.0]) - 0.1), atol=1e-4)


def test_the_nearest_vehicles_fill_the_slots(tmp_path):
    rows = straight(1, 0.0, 10, 0.0, 0.0, 10.0)
    for k, gap in enumerate([50.0, 10.0, 30.0, 20.0]):
        rows += straight(10 + k, 0.0, 10, gap, 3.5, 10.0)
    path = tmp_path / "t.csv"
    write_rows(path, rows)
    points, valid = scene_neighbours(read(path), np.array([1]), np.array([5]), slots=2)
    assert valid.all()
    np.testing.assert_allclose(points[0, :, 1, 0], [10.0 + 10.0, 20.0 + 10.0], atol=1e-4)


def test_world_frame_keeps_only_vehicles_travelling_the_same_way(tmp_path):
    """Frame world turns each track into the road frame of its own direction: an oncoming car is in
    other coordinates and is not a neighbour; a car in the same direction is, in the window's frame."""
    rows = (straight(1, 0.0, 15, 0.0, 0.0, 10.0) + straight(2, 0.0, 15, 30.0, 0.0, 10.0)
            + straight(3, 0.0, 15, 100.0, 3.5, 10.0, direction=-1.0))
    path = tmp_path / "t.csv"
    write_rows(path, rows)
    every = read(path, frame="world")
    points, valid = scene_neighbours(every, np.array([1]), np.array([5]), slots=3)
    assert valid[0].tolist() == [True, False, False]
    me = np.asarray(every.demos.positions)[0, 5]
    np.testing.assert_allclose(points[0, 0, 1] - me, [30.0, 0.0], atol=1e-3)


@pytest.mark.slow
def test_the_lane_change_worlds_scenes_come_back_from_a_csv(tmp_path):
    """The simulator's demonstration rollouts, each a scene of the driver and the vehicles around it on
    one clock, written as tracks and read back: every window's neighbours are the simulator's own."""
    cfg = load_config("lane_change")
    w, h = cfg.intent.window, horizon_periods(cfg)
    demos, tracks, scene = demonstration_rollouts(cfg, 3, 2, h, scene=True)
    as_demos, scenes = scene_demonstrations(cfg, 3, 2, h)
    n, others = scene.valid.shape
    path = tmp_path / "scenes.csv"
    write_tracks_csv(path, as_demos, scene=scenes)
    every = read_track_set(path, control_period=DT, maneuver_names=cfg.agents.maneuvers, frame="road",
                           min_length=w)
    _, _, pair = track_windows(tracks, demos.lengths, w, h)
    want, want_valid = track_scene_windows(scene, demos.lengths, w)
    for k in range(n):
        ends = np.flatnonzero(pair[k]) + w - 1                 # newest index of each window in the track
        got, got_valid = scene_neighbours(every, np.full(len(ends), k * (others + 1)), ends, slots=others)
        assert np.array_equal(got_valid.sum(1), np.full(len(ends), scene.valid[k].sum()))
        for e, g, gv in zip(range(len(ends)), got, got_valid):
            ref = want[k, e][want_valid[k, e]]
            order = lambda a: a[np.lexsort((a[:, 1, 1], a[:, 1, 0]))]
            np.testing.assert_allclose(order(g[gv]), order(ref), atol=1e-3)


@pytest.mark.slow
def test_converted_scenes_hold_the_heldout_protocols_windows(tmp_path):
    """``jaxrisk convert lane-change-scenes``: read with the shipped recorded config, every driver's
    full-future windows are exactly the held-out protocol's (one per demonstration step)."""
    from jaxrisk.cli import main
    from jaxrisk.intent.from_config import read_config_tracks
    from jaxrisk.intent.windows import make_windows

    assert main(["convert", "lane-change-scenes", "--per-maneuver", "2", "--out", str(tmp_path)]) == 0
    cfg = load_config("lane_change_scenes")
    lc = load_config("lane_change")
    demos, _ = demonstration_rollouts(lc, lc.experiment.heldout_seed, 2, 0)
    got = read_config_tracks(cfg, tmp_path / "test.csv", quiet=True)
    labelled = got.demos.subset(np.flatnonzero(got.demos.maneuver >= 0))
    assert len(labelled.lengths) == 6 and len(set(got.info.scene)) == 6
    w = make_windows(labelled, cfg.intent.window, horizon_periods(cfg))
    full = w.future_mask.all(1)
    assert int(full.sum()) == int(np.sum(demos.lengths))
    np.testing.assert_array_equal(np.sort(labelled.maneuver), np.sort(demos.maneuver))
