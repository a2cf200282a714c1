"""Build the intent recognizer of a scenario from its configuration."""

from __future__ import annotations

import sys

from ..config import ScenarioConfig
from ..data.tracks import read_tracks
from ..world.demos import demonstration_rollouts, generate_demonstrations, load_demonstrations
from .filter import IntentModel, make_intent_model
from .mismatch import MismatchCalibration, conformal_threshold, track_scores
from .perception import horizon_periods
from .tubes import TubeLibrary, build_library_from, load_library

__all__ = ["calibrate_mismatch", "demos_from_tracks", "fit_library", "horizon_periods", "intent_model", "library_for",
           "library_from_tracks"]


def fit_library(cfg: ScenarioConfig, demos) -> TubeLibrary:
    """Alg. 1 on ``demos`` (a ``Demonstrations``) with the config's DTW reference, tube length
    and covariance floor."""
    if tuple(demos.maneuver_names) != tuple(cfg.agents.maneuvers):
        raise ValueError(f"demonstrations are of maneuvers {list(demos.maneuver_names)}, "
                         f"the config's agents do {list(cfg.agents.maneuvers)}")
    i = cfg.intent
    # The lane-change road runs along +x (jaxrisk.world.geometry).
    axis = (1.0, 0.0) if i.frame == "cruise" else (0.0, 0.0)
    return build_library_from(demos, reference=i.reference, cov_floor=i.cov_floor_m2,
                              tube_length=i.tube_length or None, cruise_axis=axis)


def intent_model(cfg: ScenarioConfig, lib: TubeLibrary, calibrate: bool | None = None) -> IntentModel:
    """The recognizer of ``cfg`` on ``lib``; with ``mismatch.enabled`` (or ``calibrate``) the
    mismatch signal is calibrated on ``cfg``'s nominal drivers (:func:`calibrate_mismatch`).
    Build it from the config the tubes were fitted on: a closed loop on another world (the
    shifted-driver test) reuses this model, threshold included."""
    i = cfg.intent
    model = make_intent_model(lib, window=i.window, successors=list(i.successors), switch_prob=i.switch_prob)
    if cfg.mismatch.enabled if calibrate is None else calibrate:
        model = model._replace(mismatch=calibrate_mismatch(cfg, model))
    return model


def calibrate_mismatch(cfg: ScenarioConfig, model: IntentModel) -> MismatchCalibration:
    """The split-conformal threshold of the mismatch score (:mod:`jaxrisk.intent.mismatch`) at
    ``mismatch.false_alarm_rate``, from ``mismatch.calibration_per_maneuver`` rollouts per
    maneuver of ``cfg``'s world (``mismatch.calibration_seed``), every window a closed loop sees
    from t = 0 to h steps past each demonstration's end."""
    import jax.numpy as jnp
    import numpy as np

    m, h = cfg.mismatch, horizon_periods(cfg)
    demos, tracks = demonstration_rollouts(cfg, m.calibration_seed, m.calibration_per_maneuver, h)
    scores, valid = track_scores(model, tracks, demos.lengths, h)
    s = scores[valid]
    return MismatchCalibration(threshold=jnp.float32(conformal_threshold(s, m.false_alarm_rate)),
                               false_alarm_rate=jnp.float32(m.false_alarm_rate), windows=jnp.int32(s.size))


def library_for(cfg: ScenarioConfig, pfts: str | None = None, demos: str | None = None) -> TubeLibrary:
    """The tubes a command uses: loaded from ``pfts``, else fitted on ``demos`` (a file), else
    fitted on freshly generated demonstrations (``experiment.demo_seed``)."""
    if pfts:
        lib = load_library(pfts)
        if tuple(lib.names) != tuple(cfg.agents.maneuvers):
            raise ValueError(f"{pfts}: tubes of {list(lib.names)}, the config needs {list(cfg.agents.maneuvers)}")
        return lib
    d = load_demonstrations(demos) if demos else generate_demonstrations(
        cfg, cfg.experiment.demo_seed, cfg.experiment.demos_per_maneuver)
    return fit_library(cfg, d)


def demos_from_tracks(cfg: ScenarioConfig, path, frame: str = "world"):
    """Recorded tracks (CSV ``track_id,t,x,y,label``) as ``Demonstrations`` on the config's
    control period and maneuvers; every skipped track is reported on stderr with its reason
    (:func:`jaxrisk.data.tracks.read_tracks`)."""
    demos, problems = read_tracks(path, control_period=cfg.world.control_period_s,
                                  maneuver_names=cfg.agents.maneuvers, frame=frame,
                                  min_length=cfg.intent.window)
    for p in problems:
        print(f"{path}: skipped track {p.track_id}: {p.reason}", file=sys.stderr)
    return demos


def library_from_tracks(cfg: ScenarioConfig, path, frame: str = "world") -> TubeLibrary:
    """Alg. 1 on recorded tracks (:func:`demos_from_tracks`)."""
    return fit_library(cfg, demos_from_tracks(cfg, path, frame))
