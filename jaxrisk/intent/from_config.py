"""Build the intent recognizer of a scenario from its configuration, and check that a tube
library fits the scenario or the tracks it is used with."""

from __future__ import annotations

import sys
import warnings

import jax
import numpy as np

from ..config import ScenarioConfig
from ..data.tracks import STRAIGHT_SHARE, TrackSet, read_track_set, scene_neighbours
from ..options import Longitudinal, TrackFrame
from ..world.demos import demonstration_rollouts, generate_demonstrations, load_demonstrations
from .filter import IntentModel, library_intent_model
from .longitudinal import (SpeedModel, car_following, fit_speed_model, fit_traffic_model, pace_model, speed_kind,
                           track_scene_windows, track_windows, traffic_from_windows)
from .mismatch import (MismatchCalibration, conformal_threshold, kinematic_features, support_score, track_scores,
                       track_windows_apply)
from .perception import horizon_periods
from .tubes import START_FRAME, TubeLibrary, build_library_from, load_library, travel_axis_of
from .windows import TrackSplit, Windows, split_tracks

__all__ = ["calibrate_mismatch", "check_library_frame", "check_tracks_frame", "default_frame", "demos_from_tracks",
           "fit_library", "fit_speed", "horizon_periods", "intent_model", "library_for",
           "library_from_tracks", "read_config_tracks", "scenario_travel_axis", "split_track_set"]

SCENARIO_TRAVEL = {"left_turn": (0.0, -1.0), "lane_change": (1.0, 0.0)}
"""Direction of travel of the simulator's agents in its world frame: the left turn's oncoming
agent drives south (-y), the lane change's road runs along +x."""
MAX_FRAME_ANGLE_DEG = 45.0
"""A library whose direction of travel is further than this from the scenario's (or from the
tracks') is refused."""
_MAX_SKIPS_SHOWN = 10


def scenario_travel_axis(cfg: ScenarioConfig) -> tuple[float, float]:
    """The agents' direction of travel in the coordinates a library must use for ``cfg``:
    the simulator's layout, or the road frame's +x for kind ``recorded`` in frames road/world
    ((0, 0), no requirement, for a recorded config in frame scenario)."""
    if cfg.simulated:
        return SCENARIO_TRAVEL[cfg.kind]
    return (1.0, 0.0) if cfg.recorded.frame != TrackFrame.SCENARIO else START_FRAME


def _angle_deg(a, b) -> float | None:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if not (np.linalg.norm(a) > 0 and np.linalg.norm(b) > 0):
        return None
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _axis_text(axis) -> str:
    return f"({axis[0]:+.2f}, {axis[1]:+.2f})"


def _describe(lib: TubeLibrary, what: str) -> str:
    frame = f"frame {lib.frame!r}" if lib.frame else "frame unknown"
    return f"library {what} ({frame}, travel direction {_axis_text(lib.travel_axis)})"


def check_library_frame(cfg: ScenarioConfig, lib: TubeLibrary, what: str) -> None:
    """Raise ValueError, naming the library (``what``: its file or data) and the scenario,
    when the library's direction of travel is more than MAX_FRAME_ANGLE_DEG from the
    scenario's; warn when the library does not know its direction."""
    want = scenario_travel_axis(cfg)
    if want == START_FRAME:
        return
    angle = _angle_deg(lib.travel_axis, want)
    if angle is None:
        warnings.warn(f"{_describe(lib, what)}: direction of travel unknown, not checked against "
                      f"scenario {cfg.name!r}", stacklevel=2)
        return
    if angle > MAX_FRAME_ANGLE_DEG:
        raise ValueError(
            f"frame mismatch: {_describe(lib, what)} against scenario {cfg.name!r} (kind {cfg.kind}), "
            f"whose agents travel along {_axis_text(want)}: {angle:.0f} degrees apart. Fit the tubes "
            f"in the scenario's frame (tracks: --frame scenario for its world coordinates, road/world "
            f"for a road running along +x)")


def check_tracks_frame(lib: TubeLibrary, demos, what: str, lib_what: str) -> None:
    """Raise ValueError when tracks (``demos``, after their frame transform) travel more
    than MAX_FRAME_ANGLE_DEG away from the library's direction of travel."""
    axis = travel_axis_of(demos.positions, demos.lengths)
    angle = _angle_deg(lib.travel_axis, axis)
    if angle is not None and angle > MAX_FRAME_ANGLE_DEG:
        raise ValueError(
            f"frame mismatch: {_describe(lib, lib_what)} against tracks {what} (frame "
            f"{demos.frame!r}, travel direction {_axis_text(axis)}): {angle:.0f} degrees apart")


def fit_library(cfg: ScenarioConfig, demos, *, source: str = "", progress: bool | None = None
                ) -> TubeLibrary:
    """Alg. 1 on ``demos`` (a ``Demonstrations``) with the config's DTW reference, medoid
    sample, tube length and covariance floor; the result is checked against the scenario's
    layout (:func:`check_library_frame`)."""
    if tuple(demos.maneuver_names) != tuple(cfg.agents.maneuvers):
        raise ValueError(f"demonstrations are of maneuvers {list(demos.maneuver_names)}, "
                         f"the config's agents do {list(cfg.agents.maneuvers)}")
    i = cfg.intent
    # The cruise frame's axis is the road's: +x in the lane-change world and in the road frame.
    axis = (1.0, 0.0) if i.frame == "cruise" else START_FRAME
    frame = {"road": "road", "scenario": "scenario"}.get(demos.frame, "scenario")
    lib = build_library_from(demos, reference=i.reference, cov_floor=i.cov_floor_m2,
                             tube_length=i.tube_length or None, cruise_axis=axis,
                             medoid_sample=i.medoid_sample, frame=frame,
                             source=source or "demonstrations", progress=progress)
    check_library_frame(cfg, lib, f"fitted on {source or 'demonstrations'}")
    return lib


def intent_model(cfg: ScenarioConfig, lib: TubeLibrary, *, short_rule: str = "extrapolate",
                 cov_source: str | None = None, successors=None, calibrate: bool | None = None,
                 speed: SpeedModel | None = None) -> IntentModel:
    """The recognizer of ``cfg`` on ``lib``: the config's window, successors and switch
    probability, and every parameter a refined library carries (its temperature, and its
    switch probability when it learned one; :func:`jaxrisk.intent.filter.library_intent_model`).
    With ``mismatch.enabled`` (or ``calibrate``) the mismatch signal is calibrated on ``cfg``'s
    nominal drivers (:func:`calibrate_mismatch`; simulated worlds only). Build it from the config the tubes were fitted
    on: a closed loop on another world (the shifted-driver test) reuses this model, threshold
    included."""
    i = cfg.intent
    succ = list(i.successors) if successors is None else successors
    cov_source = str(i.likelihood_cov) if cov_source is None else cov_source
    model = library_intent_model(lib, i.window, succ, i.switch_prob, short_rule, cov_source)
    # A recorded config has no world to calibrate on: its recognizer reports no mismatch.
    if (cfg.mismatch.enabled and cfg.simulated) if calibrate is None else calibrate:
        model = model.replace(mismatch=calibrate_mismatch(cfg, model))
    if Longitudinal(i.longitudinal).speed_model:
        if speed is None:
            speed = carried_speed(cfg, lib)
        if speed is None and not cfg.simulated:
            raise ValueError(f"{cfg.name}: intent.longitudinal = {str(i.longitudinal)!r} on recorded tracks needs "
                             "it fitted on training tracks (jaxrisk evaluate --train-tracks/--split)")
        model = model.replace(speed=fit_speed(cfg, lib) if speed is None else speed)
    elif i.longitudinal == "observed_pace":
        model = model.replace(pace=pace_model(lib, i.window))
    return model


def carried_speed(cfg: ScenarioConfig, lib: TubeLibrary) -> SpeedModel | None:
    """The along-road model a refined library carries (``lib.along``) when it is the config's
    ``intent.longitudinal`` at its window and horizon; None otherwise (with a warning where the
    library carries another one: the config's is then fitted)."""
    speed = lib.along
    if speed is None:
        return None
    want, h = str(cfg.intent.longitudinal), horizon_periods(cfg)
    gain_shape = (max(cfg.intent.window - 2, 0), h)
    if (speed_kind(speed) != want or speed.along_var.shape[1] != h
            or (speed.gain is not None and speed.gain.shape != gain_shape)):
        warnings.warn(f"{cfg.name}: the library carries a refined {speed_kind(speed)!r} along-road model for a "
                      f"{speed.along_var.shape[1]}-step horizon; the config asks for {want!r} over {h} steps "
                      "with its window, which is fitted instead", stacklevel=3)
        return None
    return speed


def fit_speed(cfg: ScenarioConfig, lib: TubeLibrary) -> SpeedModel:
    """The config's speed model (:mod:`jaxrisk.intent.longitudinal`) fitted on the demonstration
    drivers' windows (:func:`fit_speed_windows`)."""
    e = cfg.experiment
    traffic = cfg.intent.longitudinal == Longitudinal.TRAFFIC
    return fit_speed_windows(cfg, lib, rollout_windows(cfg, e.demo_seed, e.demos_per_maneuver, scene=traffic,
                                                       lib=lib))


def fit_speed_windows(cfg: ScenarioConfig, lib: TubeLibrary, windows: Windows) -> SpeedModel:
    """The config's speed model fitted on ``windows``: with ``intent.longitudinal =
    "fitted_linear"`` its linear gain and spread, with ``"traffic"`` also its car-following law
    (:func:`fit_traffic_windows`; the windows need their ``traffic``), else its spread alone."""
    w = windows
    if cfg.intent.longitudinal == Longitudinal.TRAFFIC:
        if w.traffic is None:
            raise ValueError(f"{cfg.name}: intent.longitudinal = 'traffic' needs the other vehicles of every "
                             "training window")
        return fit_traffic_windows(cfg, lib, w.obs, w.future, w.label, w.traffic, w.future_mask)
    return fit_speed_model(lib, w.obs, w.future, w.label, w.future_mask,
                           fit_gain=cfg.intent.longitudinal == Longitudinal.FITTED_LINEAR)


def fit_traffic(cfg: ScenarioConfig, lib: TubeLibrary, seed: int | None = None) -> SpeedModel:
    """The ``traffic`` model fitted on the demonstration drivers and the vehicles around them
    (``seed`` as :func:`speed_training_windows`; :func:`fit_traffic_windows`)."""
    obs, future, label, traffic = speed_training_windows(cfg, seed, scene=True, lib=lib)
    return fit_traffic_windows(cfg, lib, obs, future, label, traffic)


def fit_traffic_windows(cfg: ScenarioConfig, lib: TubeLibrary, obs, future, label, traffic,
                        future_mask=None) -> SpeedModel:
    """The ``traffic`` model fitted on these windows (:func:`fit_traffic_model`): the law's lanes
    from the config's lane width, its bumper gaps from the vehicle length, its braking limited as
    the world's."""
    if cfg.kind not in ("lane_change", "recorded"):
        raise ValueError(f"{cfg.name}: intent.longitudinal = 'traffic' needs the vehicles around each driver, "
                         "which the lane-change world and recorded tracks with a common clock give")
    w = cfg.world
    follow = car_following(lib, w.lane_width_m, w.vehicle_length_m, w.max_decel_mps2, substeps=w.substeps)
    return fit_traffic_model(lib, obs, future, label, traffic, follow, future_mask)


def speed_training_windows(cfg: ScenarioConfig, seed: int | None = None, scene: bool = False, lib=None):
    """(obs (N, w, 2), future (N, h, 2), label (N,)): every window of the demonstration drivers
    (``seed``, default ``experiment.demo_seed``: the tubes' own), each continued h steps; with
    ``scene`` also the other vehicles at each window's newest point (a batched
    :class:`jaxrisk.intent.longitudinal.Traffic`, (N, V - 1) fields; ``lib`` gives its road axis)."""
    e = cfg.experiment
    w = rollout_windows(cfg, e.demo_seed if seed is None else seed, e.demos_per_maneuver, scene=scene, lib=lib)
    return (w.obs, w.future, w.label) + ((w.traffic,) if scene else ())


def rollout_windows(cfg: ScenarioConfig, seed: int, per_maneuver: int, stride: int = 1, scene: bool = False,
                    lib=None) -> Windows:
    """Every ``stride``-th window of ``per_maneuver`` demonstration drivers per maneuver of the
    simulated world (``seed``), each continued h steps past the demonstration (so every future is
    observed), as the held-out protocol scores them; with ``scene`` (needs ``lib``, for its road
    axis) ``Windows.traffic`` holds the other vehicles at each window's newest point
    (:func:`jaxrisk.intent.longitudinal.track_scene_windows`)."""
    h, window = horizon_periods(cfg), cfg.intent.window
    demos, tracks, *others = demonstration_rollouts(cfg, seed, per_maneuver, h, scene=scene)
    obs, future, pair = track_windows(tracks, demos.lengths, window, h)
    pair = pair & (np.arange(pair.shape[1]) % stride == 0)[None, :]
    demo, end = np.nonzero(pair)
    traffic = None
    if scene:
        if lib is None:
            raise ValueError("rollout_windows(scene=True) needs the library (its road axis)")
        others, valid = track_scene_windows(others[0], demos.lengths, window)
        traffic = _traffic(lib, others[pair], valid[pair])
    return Windows(obs=obs[pair], label=np.asarray(demos.maneuver)[demo].astype(np.int32), future=future[pair],
                   future_mask=np.ones(future[pair].shape[:2], bool), demo=demo.astype(np.int32),
                   end=end.astype(np.int32), traffic=traffic)


def _traffic(lib: TubeLibrary, points, valid):
    """The batched Traffic (NumPy) of the other vehicles' last two points (N, K, 2, 2), valid (N, K)."""
    return jax.tree.map(np.asarray, jax.vmap(lambda ws, ok: traffic_from_windows(lib, ws, ok))(points, valid))


def with_track_traffic(lib: TubeLibrary, every: TrackSet, demos, windows: Windows) -> Windows:
    """``windows`` (cut from ``demos``, recorded tracks of the file read as ``every``) with the other
    vehicles of ``every`` around each (:func:`jaxrisk.data.tracks.scene_neighbours`: the same scene,
    on the file's clock)."""
    ids = np.asarray(demos.seeds)[np.asarray(windows.demo)]
    return windows.replace(traffic=_traffic(lib, *scene_neighbours(every, ids, windows.end)))


def calibrate_mismatch(cfg: ScenarioConfig, model: IntentModel) -> MismatchCalibration:
    """The split-conformal thresholds of the mismatch signal (:mod:`jaxrisk.intent.mismatch`),
    from ``mismatch.calibration_per_maneuver`` rollouts per maneuver of ``cfg``'s world
    (``mismatch.calibration_seed``), every window a closed loop sees from t = 0 to h steps past
    each demonstration's end: the likelihood score at ``mismatch.false_alarm_rate``, or, with
    ``mismatch.kinematic_support``, it and the support score (against the windows of the
    demonstration drivers, ``experiment.demo_seed``) at half that rate each."""
    import jax.numpy as jnp

    m, e, h = cfg.mismatch, cfg.experiment, horizon_periods(cfg)
    alpha = m.false_alarm_rate / 2 if m.kinematic_support else m.false_alarm_rate
    w, dt = cfg.intent.window, cfg.world.control_period_s
    demos, tracks = demonstration_rollouts(cfg, m.calibration_seed, m.calibration_per_maneuver, h)
    scores, valid = track_scores(model, tracks, demos.lengths, h)
    s = scores[valid]
    out = MismatchCalibration(threshold=jnp.float32(conformal_threshold(s, alpha)),
                              false_alarm_rate=jnp.float32(m.false_alarm_rate), windows=jnp.int32(s.size))
    if not m.kinematic_support:
        return out
    feats = lambda win: kinematic_features(win, dt, cfg.intent.horizon_s)
    ref_demos, ref_tracks = demonstration_rollouts(cfg, e.demo_seed, e.demos_per_maneuver, h)
    ref, ref_valid = track_windows_apply(feats, w, ref_tracks, ref_demos.lengths, h)
    support = jnp.asarray(ref[ref_valid])
    cal, cal_valid = track_windows_apply(lambda win: support_score(support, feats(win)), w, tracks, demos.lengths, h)
    return out.replace(support=support, support_threshold=jnp.float32(conformal_threshold(cal[cal_valid], alpha)),
                       horizon_s=jnp.float32(cfg.intent.horizon_s))


def load_checked_library(cfg: ScenarioConfig, pfts) -> TubeLibrary:
    """:func:`load_library`, checked against the config's maneuvers and layout."""
    lib = load_library(pfts)
    if tuple(lib.names) != tuple(cfg.agents.maneuvers):
        raise ValueError(f"{pfts}: tubes of {list(lib.names)}, the config needs {list(cfg.agents.maneuvers)}")
    check_library_frame(cfg, lib, str(pfts))
    return lib


def library_for(cfg: ScenarioConfig, pfts: str | None = None, demos: str | None = None) -> TubeLibrary:
    """The tubes a command uses: loaded from ``pfts``, else fitted on ``demos`` (a file), else
    fitted on freshly generated demonstrations (``experiment.demo_seed``)."""
    if pfts:
        return load_checked_library(cfg, pfts)
    d = load_demonstrations(demos) if demos else generate_demonstrations(
        cfg, cfg.experiment.demo_seed, cfg.experiment.demos_per_maneuver)
    return fit_library(cfg, d, source=str(demos) if demos else "generated demonstrations")


def default_frame(cfg: ScenarioConfig, frame: str | None = None) -> str:
    """``frame`` when given, else the config's ``recorded.frame`` for kind recorded and
    ``scenario`` (the simulator's world coordinates) for the simulator kinds."""
    if frame:
        return str(TrackFrame(frame))
    return str(cfg.recorded.frame) if not cfg.simulated else str(TrackFrame.SCENARIO)


def read_config_tracks(cfg: ScenarioConfig, path, frame: str | None = None, *,
                       quiet: bool = False) -> TrackSet:
    """Recorded tracks (CSV) on the config's control period and maneuvers
    (:func:`jaxrisk.data.tracks.read_track_set`); skipped tracks (the first ten, then a
    count) and, in frame world, each scene's road axis are reported on stderr."""
    frame = default_frame(cfg, frame)
    got = read_track_set(path, control_period=cfg.world.control_period_s,
                         maneuver_names=cfg.agents.maneuvers, frame=frame,
                         min_length=cfg.intent.window, max_gap_factor=cfg.recorded.max_gap_factor)
    if not quiet:
        for p in got.issues[:_MAX_SKIPS_SHOWN]:
            print(f"{path}: skipped track {p.track_id}: {p.reason}", file=sys.stderr)
        if len(got.issues) > _MAX_SKIPS_SHOWN:
            print(f"{path}: ... {len(got.issues) - _MAX_SKIPS_SHOWN} more skipped tracks "
                  f"({len(got.issues)} of {len(got.issues) + len(got.demos.lengths)})",
                  file=sys.stderr)
        for scene, ax in got.scene_axes.items():
            name = f"scene {scene!r}" if scene else "the file (no scene column)"
            note = "" if ax.share >= STRAIGHT_SHARE else (
                f"; WARNING: only {100 * ax.share:.0f} % of the displacement lies along it, the "
                "tracks do not follow one straight road (give each road its own scene)")
            print(f"{path}: {name}: road axis {_axis_text(ax.axis)}, {ax.tracks} track(s), "
                  f"{ax.reversed} travelling the other way{note}", file=sys.stderr)
    return got


def split_track_set(tracks: TrackSet, split: TrackSplit | None, part: str) -> TrackSet:
    """The ``part`` ("train" or "test") of ``tracks`` under ``split``; all of them when
    ``split`` is None."""
    if split is None:
        return tracks
    train, test = split_tracks(tracks.demos.seeds, tracks.demos.maneuver, split)
    return tracks.subset(train if part == "train" else test)


def demos_from_tracks(cfg: ScenarioConfig, path, frame: str | None = None,
                      split: TrackSplit | None = None, part: str = "train"):
    """Recorded tracks as ``Demonstrations`` (:func:`read_config_tracks`), optionally one
    part of a split."""
    return split_track_set(read_config_tracks(cfg, path, frame), split, part).demos


def library_from_tracks(cfg: ScenarioConfig, path, frame: str | None = None,
                        split: TrackSplit | None = None,
                        progress: bool | None = None) -> TubeLibrary:
    """Alg. 1 on recorded tracks (:func:`demos_from_tracks`, the training part of ``split``)."""
    demos = demos_from_tracks(cfg, path, frame, split, "train")
    source = str(path) + (f" (training part: {split.describe()})" if split else "")
    return fit_library(cfg, demos, source=source, progress=progress)
