"""Recorded tracks end to end (issue 14): frames and scenes, frame checks, libraries that always
load, refined parameters carried by --pfts, one set of windows for the metrics, the balanced
threshold baseline, class weights, splits, configurable maneuvers, ``jaxrisk evaluate``."""

import json
import math

import numpy as np
import pytest

from jaxrisk import cli
from jaxrisk.config import ConfigError, load_config
from jaxrisk.data.tracks import read_track_set, write_tracks_csv
from jaxrisk.experiments import evaluate as ev
from jaxrisk.experiments import real_eval
from jaxrisk.intent import dtw, filter as flt, from_config as fc, metrics as mt, tubes
from jaxrisk.intent import refine as rf
from jaxrisk.intent.windows import TrackSplit, make_windows, split_tracks
from jaxrisk.world.demos import Demonstrations

PERIOD = 0.5
NAMES = ("keep_lane", "change_left", "change_right")
CONFIG = """name = "tiny_recorded"
kind = "recorded"
[world]
control_period_s = 0.5
lane_width_m = 3.5
[agents]
maneuvers = {maneuvers}
maneuver_probs = {probs}
[intent]
window = 4
horizon_s = 2.0
successors = {successors}
frame = "cruise"
max_branches = 8
[recorded]
frame = "{frame}"
"""


def write_config(tmp_path, maneuvers=NAMES, successors=None, frame="road", name="tiny.toml"):
    m = len(maneuvers)
    probs = [round(1.0 / m, 6)] * (m - 1) + [round(1.0 - round(1.0 / m, 6) * (m - 1), 6)]
    text = CONFIG.format(maneuvers=json.dumps(list(maneuvers)), probs=json.dumps(probs),
                         successors=json.dumps(list(successors or [maneuvers[0]] * m)), frame=frame)
    path = tmp_path / name
    path.write_text(text)
    return path


def lane_tracks(per_label=(8, 4, 4), points=16, seed=0):
    """Road-frame lane changes, 0.5 s apart: x at 20-30 m/s, y a 3.5 m minimum-jerk shift
    (left +, right -) from 1.5 s to 5.5 s, centimetre noise. Returns Demonstrations."""
    rng = np.random.default_rng(seed)
    pos, lab = [], []
    t = np.arange(points) * PERIOD
    for m, count in enumerate(per_label):
        for _ in range(count):
            tau = np.clip((t - rng.uniform(1.0, 2.0)) / rng.uniform(3.5, 4.5), 0, 1)
            shift = 3.5 * tau**3 * (10 - 15 * tau + 6 * tau**2) * (0, 1, -1)[m]
            xy = np.stack([rng.uniform(20, 30) * t, shift], -1) + rng.normal(0, 0.02, (points, 2))
            pos.append(xy)
            lab.append(m)
    n = len(lab)
    return Demonstrations(positions=np.asarray(pos, np.float32), lengths=np.full(n, points, np.int32),
                          maneuver=np.asarray(lab, np.int32), seeds=np.arange(100, 100 + n),
                          maneuver_names=NAMES, control_period=PERIOD, frame="road")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("recorded")
    train, test = lane_tracks(seed=0), lane_tracks(per_label=(6, 3, 3), seed=1)
    test = test._replace(seeds=test.seeds + 1000)
    write_tracks_csv(root / "train.csv", train)
    # Test tracks: the event (lane-line crossing) annotated on the changes.
    event = np.where(test.maneuver > 0, 3.5, np.nan)
    write_tracks_csv(root / "test.csv", test, event_t=event)
    return root, write_config(root)


@pytest.fixture(scope="module")
def fitted(files):
    root, cfg_path = files
    lib_path = root / "lib.npz"
    assert cli.main(["fit", "--config", str(cfg_path), "--tracks", str(root / "train.csv"),
                     "--out", str(lib_path)]) == 0
    return lib_path


# --- 1. a library the fitter writes always loads --------------------------------------------------


def test_near_singular_covariance_loads(tmp_path):
    # Coordinates of 1e3 m with a spread of millimetres: float32 sums of C01 and C10 differ by
    # rounding that an absolute tolerance of 1e-7 m^2 rejected; the fitted library must load.
    rng = np.random.default_rng(3)
    n, t = 30, 12
    base = np.stack([1000.0 + 25.0 * np.arange(t), 500.0 + 0.001 * np.arange(t)], -1)
    pos = (base + rng.normal(0, 1e-3, (n, t, 2)) + rng.normal(0, 3.0, (n, 1, 2))).astype(np.float32)
    lib = tubes.build_library(pos, np.full(n, t), np.zeros(n, int), ("a",), 0.2, cov_floor=1e-6)
    for c in (np.asarray(lib.cov), np.asarray(lib.disp_cov)):
        np.testing.assert_array_equal(c, np.swapaxes(c, -1, -2))
    path = tmp_path / "near.npz"
    tubes.save_library(path, lib)
    tubes.load_library(path)


def test_symmetry_tolerance_is_relative_and_errors_name_the_file(tmp_path):
    lib = tubes.build_library(*lane_tracks()[:3], NAMES, PERIOD, cruise_axis=(1.0, 0.0))
    cov = np.asarray(lib.cov).copy()
    scale = cov[..., 0, 0].max()
    cov[0, 3, 0, 1] += 1e-7 * scale          # rounding-size: accepted (main rejected it above 1e-7 m^2)
    tubes.validate_library(lib.replace(cov=cov))
    cov[0, 3, 0, 1] += 0.1 * scale           # real asymmetry: rejected
    data = {k: np.asarray(getattr(lib, k)) for k in ("mean", "mask", "length", "disp_cov")}
    path = tmp_path / "asym.npz"
    np.savez(path, format_version=np.int64(1), names=np.array(lib.names), control_period=np.float64(0.5),
             cov_floor=np.float64(0.01), cov=cov, **data)
    with pytest.raises(ValueError, match=r"asym\.npz: cov\[0, 3\] is not symmetric"):
        tubes.load_library(path)
    with pytest.raises(ValueError, match=r"bad\.npz: refusing to write an invalid library"):
        tubes.save_library(tmp_path / "bad.npz", lib.replace(temperature=-1.0))


def test_fit_output_loads_with_metadata(fitted):
    lib = tubes.load_library(fitted)
    assert lib.names == NAMES and lib.frame == "road" and lib.temperature == 1.0
    assert lib.switch_prob is None and "train.csv" in lib.source
    np.testing.assert_allclose(lib.travel_axis, (1.0, 0.0), atol=1e-3)


def test_version_1_files_still_load(tmp_path):
    lib = tubes.build_library(*lane_tracks()[:3], NAMES, PERIOD, cruise_axis=(1.0, 0.0))
    path = tmp_path / "v1.npz"
    np.savez(path, format_version=np.int64(1), names=np.array(lib.names), control_period=np.float64(0.5),
             cov_floor=np.float64(0.01), cruise_axis=np.array([1.0, 0.0]),
             **{k: np.asarray(getattr(lib, k)) for k in ("mean", "cov", "mask", "length", "disp_cov")})
    back = tubes.load_library(path)
    assert back.travel_axis == (1.0, 0.0) and back.temperature == 1.0 and back.frame == ""


# --- 2. frames: world turns each scene's tracks into its road frame; mismatches are errors ----------


def test_world_frame_per_scene_and_direction(tmp_path):
    # Scene "north": a road along +y, driven both ways; scene "diag": a road at 30 degrees.
    rows, expected = ["track_id,t,x,y,label,scene"], {}
    t = np.arange(8) * PERIOD
    along, lateral = 25.0 * t, 0.8 * np.sin(np.pi * t / t[-1])   # a swerve to the left and back
    for tid, (scene, angle, sign) in enumerate([("north", 90, 1), ("north", 90, 1), ("north", 90, -1),
                                                ("diag", 30, 1), ("diag", 30, 1)]):
        a = sign * np.array([math.cos(math.radians(angle)), math.sin(math.radians(angle))])
        left = np.array([-a[1], a[0]])
        start = np.array([100.0 * tid, -50.0 * tid])
        xy = start + along[:, None] * a + lateral[:, None] * left
        rows += [f"{tid},{float(tk)!r},{float(x)!r},{float(y)!r},keep_lane,{scene}" for tk, (x, y) in zip(t, xy)]
        expected[tid] = a
    path = tmp_path / "two_roads.csv"
    path.write_text("\n".join(rows) + "\n")
    got = read_track_set(path, control_period=PERIOD, maneuver_names=NAMES, frame="world", min_length=4)
    assert got.demos.frame == "road"
    assert set(got.scene_axes) == {"north", "diag"} and got.scene_axes["north"].reversed == 1
    for n, tid in enumerate(got.demos.seeds):
        np.testing.assert_allclose(got.info.axis[n], expected[int(tid)], atol=1e-9)
        p = got.demos.positions[n] - got.demos.positions[n, 0]
        np.testing.assert_allclose(p[:, 0], along, atol=1e-3)     # x along its own travel
        np.testing.assert_allclose(p[:, 1], lateral, atol=1e-3)   # y to its left
    # The road frame is not the file's: frame "road" keeps the coordinates as they are.
    raw = read_track_set(path, control_period=PERIOD, maneuver_names=NAMES, frame="road", min_length=4)
    assert not np.allclose(raw.demos.positions, got.demos.positions)


def test_frame_mismatch_names_library_and_scenario(fitted, tmp_path):
    left_turn = load_config("left_turn")
    with pytest.raises(ValueError, match=r"frame mismatch: library .*lib\.npz.*'road'.*\(\+1\.00, [+-]0\.00\).*"
                       r"'left_turn'.*\(\+0\.00, -1\.00\)"):
        fc.check_library_frame(left_turn, tubes.load_library(fitted), str(fitted))
    fc.check_library_frame(load_config("lane_change"), tubes.load_library(fitted), str(fitted))
    # Tracks travelling along +y against a +x library.
    turned = lane_tracks()
    turned = turned._replace(positions=turned.positions[..., ::-1].copy())
    with pytest.raises(ValueError, match=r"frame mismatch: .* against tracks test\.csv"):
        fc.check_tracks_frame(tubes.load_library(fitted), turned, "test.csv", str(fitted))


# --- 5. refined parameters travel with the library --------------------------------------------------


def test_refined_parameters_are_carried_by_pfts(fitted, files, tmp_path, monkeypatch):
    root, cfg_path = files
    cfg = load_config(cfg_path)
    lib = tubes.load_library(fitted)
    hot = lib.replace(temperature=4.0, switch_prob=0.03)
    path = tmp_path / "refined.npz"
    tubes.save_library(path, hot)
    back = tubes.load_library(path)
    assert (back.temperature, back.switch_prob) == (4.0, pytest.approx(0.03))
    plain = flt.make_intent_model(lib, cfg.intent.window, list(cfg.intent.successors))
    model = fc.intent_model(cfg, back)                        # sweep and evaluate build this
    np.testing.assert_allclose(model.window.coef, plain.window.coef / 4.0, rtol=1e-6)
    assert float(model.trans.switch_prob) == pytest.approx(0.03)
    # jaxrisk sweep: cli._model loads --pfts through library_for and intent_model.
    args = type("A", (), {"pfts": str(path), "demos": None})()
    np.testing.assert_allclose(cli._model(args, cfg).window.coef, model.window.coef)
    # jaxrisk intent: intent_eval.evaluate builds its model with library_intent_model.
    from jaxrisk.experiments import intent_eval

    seen = {}

    def spy(lib_, *a, **k):
        seen["temperature"] = lib_.temperature
        raise KeyboardInterrupt

    monkeypatch.setattr(intent_eval.flt, "library_intent_model", spy)
    # The observed-speed spread is fitted on world rollouts first; the spy stops before it is used.
    monkeypatch.setattr(intent_eval, "speed_training_windows", lambda cfg: ())
    monkeypatch.setattr(intent_eval, "fit_speed_model", lambda lib, *a, **k: "not used")
    with pytest.raises(KeyboardInterrupt):
        intent_eval.evaluate(load_config("lane_change"), lib=back.replace(names=NAMES))
    assert seen["temperature"] == 4.0


def test_evaluate_uses_the_stored_temperature(fitted, files, tmp_path):
    root, cfg_path = files
    cfg = load_config(cfg_path)
    test = fc.read_config_tracks(cfg, root / "test.csv", quiet=True)
    cold = tubes.load_library(fitted).replace(temperature=1e7)
    res = ev.evaluate_tracks(cfg, cold, test, None, library="cold")
    assert res["maneuver_nll"] == pytest.approx(math.log(3), abs=1e-3)
    assert res["settings"]["temperature"] == 1e7


# --- 3, 4. jaxrisk evaluate: one set of windows -----------------------------------------------------


def test_evaluate_command_and_one_set_of_windows(fitted, files, tmp_path):
    root, cfg_path = files
    out = tmp_path / "eval"
    assert cli.main(["evaluate", "--config", str(cfg_path), "--tracks", str(root / "test.csv"),
                     "--train-tracks", str(root / "train.csv"), "--pfts", str(fitted), "--out", str(out)]) == 0
    res = json.loads((out / "eval.json").read_text())
    assert all(k in res for k in ev.REQUIRED_KEYS)
    assert (out / "eval.md").exists() and (out / "eval.png").stat().st_size > 0
    # Reference: the same recognizer on the same windows, restricted to full futures by hand.
    cfg = load_config(cfg_path)
    test = fc.read_config_tracks(cfg, root / "test.csv", quiet=True)
    win = make_windows(test.demos, 4, 4, 1)
    o = mt.window_outcomes(fc.intent_model(cfg, tubes.load_library(fitted)), win, max_branches=8)
    full = win.future_mask.all(1)
    assert res["windows"] == int(full.sum()) and res["windows"] < len(win.label)
    assert res["partial_horizon"]["windows"] == int((win.future_mask.any(1) & ~full).sum())
    err = np.asarray(o.err_mean, np.float64)[full]
    assert res["ade_m"] == pytest.approx(err.mean(), rel=1e-6)
    assert res["fde_m"] == pytest.approx(err[:, -1].mean(), rel=1e-6)
    pred = np.asarray(o.log_probs).argmax(1)[full]
    assert res["accuracy"] == pytest.approx(np.mean(pred == win.label[full]))
    assert np.asarray(res["confusion"]).sum() == res["windows"]
    assert res["cv_fde_m"] == pytest.approx(np.asarray(o.err_cv, np.float64)[full, -1].mean(), rel=1e-6)
    cv_end = np.asarray(o.err_cv, np.float64)[full, -1]
    for m, name in enumerate(res["settings"]["maneuvers"]):  # per true maneuver, by hand
        k = win.label[full] == m
        row = res["fde_by_maneuver"][name]
        assert row["windows"] == int(k.sum())
        if k.any():
            assert row["fde_m"] == pytest.approx(err[k, -1].mean(), rel=1e-6)
            assert row["cv_fde_m"] == pytest.approx(cv_end[k].mean(), rel=1e-6)
            assert row["ratio_to_best_cv"] == pytest.approx(
                row["fde_m"] / min(row["cv_fde_m"], row["cv_smoothed_fde_m"]))
    assert sum(r["windows"] for r in res["fde_by_maneuver"].values()) == res["windows"]
    assert res["threshold"]["fitted"] and res["threshold_balanced_accuracy"] is not None
    ev_curve = res["accuracy_by_time"]["relative_to_event"]
    assert res["accuracy_by_time"]["events"]["annotated"] == 6 and ev_curve["t_s"]


def test_split_fit_and_evaluate_are_complementary(files, tmp_path):
    root, cfg_path = files
    lib = tmp_path / "split.npz"
    csv = str(root / "train.csv")
    assert cli.main(["fit", "--config", str(cfg_path), "--tracks", csv, "--split", "0.25",
                     "--out", str(lib)]) == 0
    assert "training part" in tubes.load_library(lib).source
    out = tmp_path / "e"
    assert cli.main(["evaluate", "--config", str(cfg_path), "--tracks", csv, "--split", "0.25",
                     "--pfts", str(lib), "--out", str(out)]) == 0
    res = json.loads((out / "eval.json").read_text())
    assert res["data"]["tracks"] == 4 and res["data"]["train_track_count"] == 12   # 2 + 1 + 1 test


def test_split_tracks_is_stratified_deterministic_and_folds_cover():
    labels = np.array([0] * 20 + [1] * 5 + [2] * 3 + [-1] * 2)
    ids = np.arange(30) * 7 + 3
    train, test = split_tracks(ids, labels, TrackSplit(test_fraction=0.2, seed=1))
    assert np.bincount(labels[test] + 1, minlength=4).tolist() == [0, 4, 1, 1]
    perm = np.random.default_rng(0).permutation(30)           # file order does not matter
    _, test2 = split_tracks(ids[perm], labels[perm], TrackSplit(test_fraction=0.2, seed=1))
    assert sorted(ids[perm][test2]) == sorted(ids[test])
    seen = np.concatenate([split_tracks(ids, labels, TrackSplit(fold=f, folds=5))[1] for f in range(1, 6)])
    assert sorted(seen) == list(range(30))
    assert TrackSplit.parse("2/5") == TrackSplit(fold=2, folds=5)
    with pytest.raises(ValueError, match="FOLD/FOLDS"):
        TrackSplit.parse("6/5")


# --- 6. class weights; 9. the threshold baseline -----------------------------------------------------


def test_class_weights_balance_the_labels():
    label = np.array([0] * 94 + [1] * 4 + [2] * 2)
    w = rf.class_weights(label, 3, "balanced")
    assert [w[label == c].sum() for c in range(3)] == pytest.approx([100 / 3] * 3)
    assert w.mean() == pytest.approx(1.0)
    np.testing.assert_array_equal(rf.class_weights(label, 3, "none"), 1.0)


def test_threshold_maximises_balanced_accuracy_on_imbalanced_labels():
    # 95 keep_lane windows nearly still, 5 keep_lane with 0.6 m/s drift, 5 lane changes at
    # 0.5 m/s. Plain accuracy: "never a lane change" (100/105); balanced accuracy detects them.
    speed = np.concatenate([np.linspace(-0.1, 0.1, 95), np.full(5, 0.6), np.full(5, 0.5)])
    label = np.array([0] * 100 + [1] * 5)
    theta = real_eval.fit_threshold(speed, label)
    assert 0.1 <= theta < 0.5
    pred = np.asarray(real_eval.threshold_classify(speed, theta))
    assert mt.balanced_accuracy(pred, label, 3) == pytest.approx(0.975)
    obs = np.zeros((1, 3, 2))
    obs[0, :, 1] = [0.0, 0.5, 1.0]
    assert float(real_eval.lateral_speed(obs, 0.5)[0]) == pytest.approx(1.0)   # 1 m over 1 s
    with pytest.raises(TypeError):
        real_eval.lateral_speed(obs)                          # no silent 1 s sampling


def test_refine_reports_weights_stop_reason_and_classification():
    demos = lane_tracks(per_label=(10, 2, 2), points=14)
    lib = tubes.build_library_from(demos, cruise_axis=(1.0, 0.0))
    tr, va = split_tracks(demos.seeds, demos.maneuver, TrackSplit(test_fraction=0.3))
    train, val = (make_windows(demos.subset(i), 4, 4, 2) for i in (tr, va))
    refined, report = rf.refine(lib, train, val, steps=4, eval_every=2, patience=5, batch_size=16,
                                successors=["keep_lane"] * 3, class_weight="balanced", progress=False)
    assert report.class_weight == "balanced" and report.stop_reason == "step_cap"
    assert "step cap" in report.stop_text() and len(report.val_balanced_accuracy) == 2
    assert refined.temperature == pytest.approx(report.temperature)


# --- 7. medoid; 8. configurable maneuvers -------------------------------------------------------------


def test_pair_distances_and_sampled_medoid():
    demos = lane_tracks(per_label=(12, 0, 0), points=10)
    seqs = demos.positions - demos.positions[:, :1]
    full = np.asarray(dtw.pairwise_distances(seqs, demos.lengths))
    ia, ib = np.triu_indices(12, 1)
    got = np.asarray(dtw.pair_distances(seqs[ia], demos.lengths[ia], seqs[ib], demos.lengths[ib]))
    np.testing.assert_array_equal(got, full[ia, ib])
    assert tubes._reference_index(seqs, demos.lengths, "medoid") == int(np.argmin(full.sum(1)))
    sub = tubes.medoid_subset(12, 5, 0)
    ref = tubes._reference_index(seqs, demos.lengths, "medoid", sample=5)
    assert ref == sub[int(np.argmin(full[np.ix_(sub, sub)].sum(1)))]


def test_recorded_config_names_its_maneuvers(tmp_path):
    names = ("left_turn", "straight", "right_turn")
    cfg = load_config(write_config(tmp_path, names, ["straight", "hold", "straight"], name="x.toml"))
    assert cfg.agents.maneuvers == names and not cfg.simulated
    from jaxrisk.config import SHIPPED

    bad = (SHIPPED / "left_turn.toml").read_text().replace('maneuvers = ["forward", "slow_down"]',
                                                          'maneuvers = ["go", "slow_down"]')
    (tmp_path / "bad.toml").write_text(bad)
    with pytest.raises(ConfigError, match="agents.maneuvers = \\['go', 'slow_down'\\] must be .*kind = 'recorded'"):
        load_config(tmp_path / "bad.toml")
    bad = (tmp_path / "x.toml").read_text().replace('"hold"', '"u_turn"')
    (tmp_path / "bad2.toml").write_text(bad)
    with pytest.raises(ConfigError, match="successors\\[1\\] = 'u_turn'"):
        load_config(tmp_path / "bad2.toml")
    # Tracks with these labels fit.
    demos = lane_tracks()._replace(maneuver_names=names)
    lib = fc.fit_library(cfg, demos)
    assert lib.names == names


def test_observed_speed_on_recorded_tracks_fits_on_the_training_tracks(fitted, files, tmp_path):
    from jaxrisk.intent import longitudinal as lo

    root, cfg_path = files
    path = tmp_path / "observed.toml"
    path.write_text(cfg_path.read_text().replace('frame = "cruise"', 'frame = "cruise"\nlongitudinal = "observed_speed"'))
    cfg = load_config(path)
    lib = tubes.load_library(fitted)
    test = fc.read_config_tracks(cfg, root / "test.csv", quiet=True)
    train = fc.read_config_tracks(cfg, root / "train.csv", quiet=True)
    with pytest.raises(ValueError, match="training tracks"):
        ev.evaluate_tracks(cfg, lib, test, None)
    res = ev.evaluate_tracks(cfg, lib, test, train)
    tw = make_windows(train.demos, 4, 4, 1)
    speed = lo.fit_speed_model(lib, tw.obs, tw.future, tw.label, tw.future_mask)
    win = make_windows(test.demos, 4, 4, 1)
    o = mt.window_outcomes(fc.intent_model(cfg, lib, speed=speed), win, max_branches=8)
    full = win.future_mask.all(1)
    assert res["fde_m"] == pytest.approx(np.asarray(o.err_mean, np.float64)[full, -1].mean(), rel=1e-6)
    tube = ev.evaluate_tracks(load_config(cfg_path), lib, test, train)
    assert res["fde_m"] != pytest.approx(tube["fde_m"], rel=1e-3)
    with pytest.raises(ValueError, match="training tracks"):
        fc.intent_model(cfg, lib)
