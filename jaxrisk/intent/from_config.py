"""Build the intent recognizer of a scenario from its configuration."""

from __future__ import annotations

import sys

from ..config import ScenarioConfig
from ..data.tracks import read_tracks
from ..world.demos import generate_demonstrations, load_demonstrations
from .filter import IntentModel, make_intent_model
from .perception import horizon_periods
from .tubes import TubeLibrary, build_library_from, load_library

__all__ = ["demos_from_tracks", "fit_library", "horizon_periods", "intent_model", "library_for",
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


def intent_model(cfg: ScenarioConfig, lib: TubeLibrary) -> IntentModel:
    i = cfg.intent
    return make_intent_model(lib, window=i.window, successors=list(i.successors), switch_prob=i.switch_prob)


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
