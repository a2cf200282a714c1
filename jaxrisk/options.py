"""The string options of configs, functions and the command line, each defined once.

``StrEnum`` members compare and hash equal to their values, so ``Scheme.WINDOW == "window"``
and a config, a jit static argument or a JSON file may carry either.
"""

from __future__ import annotations

from enum import StrEnum


class Option(StrEnum):
    """A string option; its repr is its value's, so messages read ``'window'``."""

    def __repr__(self) -> str:
        return repr(self.value)


class ScenarioKind(Option):
    """The simulator's scenarios, and ``recorded``: a config for recorded tracks only (its
    own maneuver names and successors; no world to simulate)."""

    LEFT_TURN = "left_turn"
    LANE_CHANGE = "lane_change"
    RECORDED = "recorded"


class NearCollision(Option):
    """What counts as a near collision (``world.near_collision``): the centre distance below
    ``world.safety_distance_m`` (a disk), or the relative centre position inside the smallest
    road-aligned ellipse that contains every position at which the outlines of two road-aligned
    vehicles of the configured size touch (semi-axes sqrt(2) times the vehicle length and width;
    a straight road along x, kind lane_change)."""

    DISK = "disk"
    OUTLINE = "outline"


class Scheme(Option):
    """Mode-filter schemes (:mod:`jaxrisk.intent.filter`)."""

    WINDOW = "window"
    RECURSIVE = "recursive"
    PAPER = "paper"


class TubeFrame(Option):
    """Tube coordinates: relative to the start point, or the deviation from cruising."""

    START = "start"
    CRUISE = "cruise"


class Longitudinal(Option):
    """Along-road motion of a predicted branch (:mod:`jaxrisk.intent.longitudinal`): the tube's
    (cruise at the window's mean speed plus the tube's along-road deviation), or the agent's
    own newest speed with the spread of its residuals on the training drivers (cruise frame),
    that speed plus a linear predictor of the window's speed changes fitted on those drivers
    (cruise frame), that plus a car-following law against the vehicles ahead in each branch's
    lanes (cruise frame, simulated worlds), or the tube run at the agent's observed pace (start
    frame)."""

    TUBE = "tube"
    OBSERVED_SPEED = "observed_speed"
    FITTED_LINEAR = "fitted_linear"
    TRAFFIC = "traffic"
    OBSERVED_PACE = "observed_pace"

    @property
    def speed_model(self) -> bool:
        """The model is a :class:`jaxrisk.intent.longitudinal.SpeedModel` fitted on training
        drivers (cruise frame)."""
        return self in (Longitudinal.OBSERVED_SPEED, Longitudinal.FITTED_LINEAR, Longitudinal.TRAFFIC)


class TrackFrame(Option):
    """Coordinates of a recorded tracks CSV (:mod:`jaxrisk.data.tracks`): ``world`` (a fixed
    plane; each scene's road axis is estimated and the tracks are turned into its road
    frame), ``road`` (already along-road / lateral offset, left = +y), ``scenario`` (a
    simulator scenario's own world frame, used as they are)."""

    WORLD = "world"
    ROAD = "road"
    SCENARIO = "scenario"


class ClassWeight(Option):
    """Weights of the training windows in refinement: equal, or inversely proportional to
    the frequency of their true maneuver (each maneuver weighs the same in total)."""

    NONE = "none"
    BALANCED = "balanced"


class CovSource(Option):
    """Covariances of the likelihood: per-window-point displacement covariances, the paper's
    per-clock marginals, or the displacement covariances' across-road component alone (cruise
    frame: the maneuver is recognised from the tubes' shape across the road, the along-road
    motion being the along-road model's; :mod:`jaxrisk.intent.likelihood`)."""

    DISPLACEMENT = "displacement"
    MARGINAL = "marginal"
    ACROSS = "across"


class ShortRule(Option):
    """Likelihood of clocks with fewer than w predecessors (:mod:`jaxrisk.intent.likelihood`)."""

    EXTRAPOLATE = "extrapolate"
    EXCLUDE = "exclude"
    CLAMP = "clamp"


class Reference(Option):
    """The DTW reference demonstration of a tube (:mod:`jaxrisk.intent.tubes`)."""

    MEDOID = "medoid"
    FIRST = "first"
    LONGEST = "longest"


class RiskEstimator(Option):
    """Near-collision risk estimators (:mod:`jaxrisk.risk.tables`): Monte Carlo draws, or the
    polar quadrature of :mod:`jaxrisk.risk.polar`."""

    MONTECARLO = "montecarlo"
    POLAR = "polar"


class Fallback(Option):
    """What the ego does at a step where the planner finds no policy within the risk bound
    (:mod:`jaxrisk.experiments.loop`)."""

    ACTION = "action"    # the scenario's fixed rule (ego.fallback_action; Scenario.fallback_action)
    SAFEST = "safest"    # the first action of the least-execution-risk policy (planner.problem.safest_action;
    #                      it walks the whole tree: about 0.7 s for 3 agents at H = 3, README "Planner")


class SolverName(Option):
    """The CC-(PO)MDP solvers; :data:`jaxrisk.planner.registry.SOLVERS` maps each to its function."""

    RAO_STAR = "rao_star"
    EXACT = "exact"


class MismatchResponse(Option):
    """What the recognizer predicts for an agent its tubes do not explain
    (:mod:`jaxrisk.intent.mismatch`)."""

    PHYSICS = "physics"
    WIDEN = "widen"
    UNIFORM = "uniform"
    NONE = "none"


def values(enum: type[StrEnum]) -> tuple[str, ...]:
    return tuple(m.value for m in enum)


def parse(enum: type[StrEnum], value, what: str) -> StrEnum:
    """``enum(value)``, or a ValueError naming ``what`` and the allowed values."""
    try:
        return enum(value)
    except ValueError:
        raise ValueError(f"{what} = {value!r} must be one of {values(enum)}") from None
