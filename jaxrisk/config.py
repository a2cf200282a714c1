"""Scenario configuration: TOML files loaded into frozen, validated dataclasses.

Every physical parameter of a scenario lives in ``configs/*.toml``. Loading checks each
value's type and range and rejects unknown keys; errors name the file and the dotted field
(``ConfigError: configs/left_turn.toml: world.control_period_s = 0 must be > 0``).

Ranges written ``[lo, hi]`` in TOML are uniform distributions from which a per-trial (or
per-driver) value is drawn; ``lo == hi`` fixes the value.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from .options import (CovSource, Fallback, Longitudinal, MismatchResponse, NearCollision, Reference, RiskEstimator, ScenarioKind, Scheme,
                      SolverName, TrackFrame, TubeFrame, values)


class ConfigError(ValueError):
    """A configuration file is malformed; the message names the file and the field."""


def _f(default, lo=None, hi=None, *, lo_open=False, hi_open=False, doc=""):
    """A dataclass field with an allowed range (closed unless *_open)."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open,
                                            "hi_open": hi_open, "doc": doc})


def _positive(default, doc=""):
    return _f(default, 0.0, None, lo_open=True, doc=doc)


def _nonneg(default, doc=""):
    return _f(default, 0.0, None, doc=doc)


def _prob(default, doc=""):
    return _f(default, 0.0, 1.0, doc=doc)


@dataclass(frozen=True)
class Range:
    """A uniform distribution U(lo, hi); TOML ``[lo, hi]``."""

    lo: float
    hi: float

    def as_tuple(self) -> tuple[float, float]:
        return (self.lo, self.hi)


@dataclass(frozen=True)
class WorldConfig:
    control_period_s: float = _positive(0.2, "world step and replanning period (5 Hz)")
    substeps: int = _f(4, 1, 100, doc="integration sub-steps per control period")
    time_limit_s: float = _positive(40.0, "episode time limit")
    safety_distance_m: float = _positive(3.0, "near collision (near_collision = 'disk'): centre distance below this")
    near_collision: NearCollision = NearCollision.DISK
    vehicle_length_m: float = _positive(4.5)
    vehicle_width_m: float = _positive(1.8)
    max_speed_mps: float = _positive(20.0)
    max_accel_mps2: float = _positive(3.0)
    max_decel_mps2: float = _positive(7.0)
    max_lateral_speed_mps: float = _positive(1.5)
    lane_width_m: float = _positive(3.5)

    @property
    def safety_axes_m(self) -> tuple[float, float]:
        """(along, across) semi-axes of the near-collision region of the relative centre
        position, in the road frame (``NearCollision``): equal for the disk."""
        if self.near_collision == NearCollision.OUTLINE:
            return (math.sqrt(2.0) * self.vehicle_length_m, math.sqrt(2.0) * self.vehicle_width_m)
        return (self.safety_distance_m, self.safety_distance_m)

    @property
    def safety_scale(self) -> tuple[float, float]:
        """Factors on (along, across) offsets that map the near-collision region onto the disk of
        radius ``safety_axes_m[1]``: (1, 1) for the disk."""
        along, across = self.safety_axes_m
        return (across / along, 1.0)


@dataclass(frozen=True)
class LeftTurnConfig:
    """Four-way intersection centred at the origin; ego comes from the south (+y heading),
    turns left (to -x); the oncoming agent comes from the north (-y heading)."""

    stop_line_m: float = _positive(7.0, "distance of every stop line from the centre")
    exit_length_m: float = _positive(12.0, "straight after the turn up to the goal")
    ego_turn_speed_mps: float = _positive(7.5, "cruise speed of the ego's turn")
    ego_accel_mps2: float = _positive(2.5, "ego's acceleration when turning")
    agent_start_distance_m: Range = _positive(Range(30.0, 42.0))
    agent_speed_mps: Range = _positive(Range(11.0, 14.0))
    brake_onset_s: Range = _nonneg(Range(0.4, 2.0))
    brake_decel_mps2: Range = _positive(Range(2.5, 4.5))
    stop_margin_m: Range = _nonneg(Range(0.5, 3.0))
    yield_dwell_s: Range = _nonneg(Range(1.5, 4.0))
    hesitation_prob: float = _prob(0.3, "forward drivers that brake briefly mid-way")
    hesitation_decel_mps2: Range = _positive(Range(0.8, 2.0))
    hesitation_start_s: Range = _nonneg(Range(0.4, 2.0))
    hesitation_duration_s: Range = _positive(Range(0.4, 1.2))


@dataclass(frozen=True)
class LaneChangeConfig:
    """Straight road along +x; lane k has its centre at y = k * lane_width (k = 0 rightmost)."""

    num_lanes: int = _f(2, 2, 6)
    road_length_m: float = _positive(300.0, "ego goal: x beyond this")
    ego_speed_mps: float = _positive(14.0, "ego desired speed")
    ego_start_lane: int = _f(0, 0, 5)
    agent_speed_mps: Range = _positive(Range(7.5, 10.0))
    agent_lanes: tuple[int, ...] = (1, 0, 1)
    agent_start_x_m: tuple[Range, ...] = (Range(-14.0, -6.0), Range(35.0, 60.0), Range(12.0, 30.0))
    lane_change_onset_s: Range = _nonneg(Range(0.5, 6.0), "time a lane changer starts looking for a gap")
    lane_change_latest_s: Range = _nonneg(Range(8.0, 14.0), "start time of a lane changer whose gap never appears")
    accepted_gap_m: Range = _f(Range(1.0, 6.0), 0.0, doc="smallest bumper gap to the lag and lead vehicle a driver accepts")
    accepted_ttc_s: Range = _positive(Range(1.5, 6.0), "smallest time to contact with a closing lag or lead vehicle accepted")
    lane_change_duration_s: Range = _positive(Range(5.0, 10.0), "duration of the minimum-jerk lateral move")
    follow_time_headway_s: Range = _positive(Range(1.2, 2.0))
    follow_min_gap_m: float = _positive(4.0)
    ego_follow_time_headway_s: float = _positive(1.5)
    ego_comfort_decel_mps2: float = _positive(2.0, "slow_down: its largest braking, yielding to the adjacent traffic")
    ego_slow_lookahead_m: float = _positive(60.0, "slow_down: it yields to adjacent-lane vehicles up to this far ahead")


@dataclass(frozen=True)
class AgentsConfig:
    count: int = _f(1, 1, 16, doc="number of agents in a trial")
    max_count: int = _f(1, 1, 16, doc="padded agent slots (>= count)")
    maneuvers: tuple[str, ...] = ("forward", "slow_down")
    maneuver_probs: tuple[float, ...] = (0.5, 0.5)
    accel_noise_std_mps2: float = _nonneg(0.15)
    lateral_noise_std_mps: float = _nonneg(0.05)


@dataclass(frozen=True)
class EgoConfig:
    actions: tuple[str, ...] = ("stop", "turn")
    action_costs: tuple[float, ...] = (2.0, 1.0)
    fallback_action: str = "stop"


@dataclass(frozen=True)
class IntentConfig:
    window: int = _f(10, 2, 200, doc="observation window w (control periods)")
    tube_length: int = _f(0, 0, 10_000, doc="0: reference length (tube clock = control period)")
    reference: Reference = Reference.MEDOID
    cov_floor_m2: float = _positive(0.01)
    epsilon: float = _prob(1e-4, "prune discrete states below this probability")
    scheme: Scheme = Scheme.WINDOW
    switch_prob: float = _prob(0.0)
    horizon_s: float = _positive(4.8)
    max_branches: int = _f(16, 1, 4096)
    successors: tuple[str, ...] = ("forward", "hold")
    frame: TubeFrame = TubeFrame.START  # "cruise": lane change and recorded only
    longitudinal: Longitudinal = Longitudinal.TUBE  # "observed_speed", "fitted_linear", "traffic": cruise frame; "observed_pace": start frame
    likelihood_cov: CovSource = CovSource.DISPLACEMENT  # "across": the across-road part only (cruise frame)
    medoid_sample: int = _f(512, 2, 1_000_000, doc="exact medoid up to this many "
                            "demonstrations of a maneuver, else the medoid of a seeded subset")


@dataclass(frozen=True)
class MismatchConfig:
    """The model-mismatch signal and response (:mod:`jaxrisk.intent.mismatch`, README *Model mismatch*)."""

    enabled: bool = True
    false_alarm_rate: float = _f(0.002, 0.0, 0.5, lo_open=True,
                                 doc="alpha: share of nominal windows flagged (split-conformal threshold)")
    calibration_seed: int = _f(3, 0, None, doc="world rollouts the threshold is calibrated on")
    calibration_per_maneuver: int = _f(100, 1, 100_000)
    kinematic_support: bool = False  # a second test: speed, acceleration and place against the demonstrations'
    hold_s: float = _nonneg(1.0, "an agent stays flagged this long after its last flagged window")
    response: MismatchResponse = MismatchResponse.PHYSICS
    physics_weight: float = _f(0.5, 0.0, 1.0, lo_open=True, doc="mass of the constant-velocity branch")
    physics_accel_std_mps2: float = _positive(1.0, "its along-track spread: an unknown constant acceleration")
    physics_lateral_std_mps: float = _nonneg(0.3, "its cross-track spread: an unknown lateral speed")
    widen_factor: float = _f(3.0, 1.0, None, doc="response widen: Cholesky factors times this")


@dataclass(frozen=True)
class RiskConfig:
    estimator: RiskEstimator = RiskEstimator.MONTECARLO  # polar: directions (jaxrisk.risk.polar)
    samples: int = _f(512, 1, 1 << 20, doc="K, Monte Carlo draws per agent branch")
    directions: int = _f(16, 2, 1 << 16, doc="N, polar-quadrature directions per agent branch (even)")
    seed: int = _f(0, 0, None)

    @property
    def resolution(self) -> int:
        """Nodes per agent branch of the configured estimator (K draws or N directions)."""
        return self.directions if self.estimator == "polar" else self.samples


@dataclass(frozen=True)
class PlannerConfig:
    horizon: int = _f(2, 1, 8, doc="H, decision steps")
    decision_clocks: int = _f(12, 1, 1000, doc="c, control periods per decision step")
    risk_bound: float = _prob(0.001, "Delta")
    solver: SolverName = SolverName.RAO_STAR
    max_expansions: int = _f(100_000, 1, None)
    fallback: Fallback = Fallback.SAFEST


@dataclass(frozen=True)
class ExperimentConfig:
    seed: int = _f(0, 0, None)
    trials: int = _f(1000, 1, None)
    demos_per_maneuver: int = _f(100, 1, 100_000)
    demo_seed: int = _f(1, 0, None)
    heldout_seed: int = _f(2, 0, None)
    acceleration_threshold_mps2: float = _f(-1.0, None, 0.0, hi_open=True)


@dataclass(frozen=True)
class RecordedConfig:
    """Recorded tracks (kind ``recorded``, and ``jaxrisk fit|refine|evaluate --tracks`` of any
    kind): how the CSV is read and how an evaluation scores it."""

    frame: TrackFrame = TrackFrame.ROAD
    max_gap_factor: float = _positive(3.0, "a step longer than this x the median is a gap")
    stride: int = _f(1, 1, 1000, doc="control periods between evaluated windows")
    event_min_lateral_m: float = _positive(1.75, "detected lane-line crossing: a track "
                                           "whose lateral position moves at least this far")
    threshold_candidates: int = _f(200, 2, 100_000, doc="thresholds tried by the baseline")
    val_fraction: float = _f(0.2, 0.0, 1.0, lo_open=True, hi_open=True,
                             doc="refinement: validation share of the training tracks")


@dataclass(frozen=True)
class ScenarioConfig:
    name: str
    kind: ScenarioKind
    world: WorldConfig = WorldConfig()
    agents: AgentsConfig = AgentsConfig()
    ego: EgoConfig = EgoConfig()
    intent: IntentConfig = IntentConfig()
    mismatch: MismatchConfig = MismatchConfig()
    risk: RiskConfig = RiskConfig()
    planner: PlannerConfig = PlannerConfig()
    experiment: ExperimentConfig = ExperimentConfig()
    left_turn: LeftTurnConfig | None = None
    lane_change: LaneChangeConfig | None = None
    recorded: RecordedConfig = RecordedConfig()

    @property
    def geometry(self) -> LeftTurnConfig | LaneChangeConfig | None:
        return {"left_turn": self.left_turn, "lane_change": self.lane_change}.get(self.kind)

    @property
    def simulated(self) -> bool:
        """A simulator scenario (kinds left_turn and lane_change), not kind ``recorded``."""
        return self.kind != ScenarioKind.RECORDED

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


SHIPPED = Path(__file__).resolve().parent / "configs"
"""The configs that ship with the package (package data): ``load_config("left_turn")``."""


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _convert(value, tp, where: str):
    """Convert one TOML value to the annotated type, or raise naming ``where``."""
    origin = typing.get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(value, options[0], where)
    if tp is Range:
        if (not isinstance(value, list) or len(value) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise ConfigError(f"{where} must be a range [lo, hi] of two numbers, got {value!r}")
        lo, hi = float(value[0]), float(value[1])
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
            raise ConfigError(f"{where} = {value!r} must be finite with lo <= hi")
        return Range(lo, hi)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table, got {value!r}")
        return _build(tp, value, where)
    if origin is tuple:
        (elem,) = set(typing.get_args(tp)) - {Ellipsis}
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be a list of {_type_name(elem)}, got {value!r}")
        return tuple(_convert(v, elem, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if isinstance(tp, type) and issubclass(tp, StrEnum):
        if not isinstance(value, str) or value not in values(tp):
            raise ConfigError(f"{where} = {value!r} must be one of {values(tp)}")
        return tp(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp} at {where}")


def _check_range(value, meta, where: str):
    lo, hi = meta.get("lo"), meta.get("hi")
    values = value.as_tuple() if isinstance(value, Range) else (value,)
    for v in values:
        if lo is not None and (v < lo or (meta["lo_open"] and v == lo)):
            raise ConfigError(f"{where} = {value!r} must be {'>' if meta['lo_open'] else '>='} {lo}")
        if hi is not None and (v > hi or (meta["hi_open"] and v == hi)):
            raise ConfigError(f"{where} = {value!r} must be {'<' if meta['hi_open'] else '<='} {hi}")


def _build(cls, table: dict, where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(names))}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        dotted = f"{where}.{f.name}" if where else f.name
        if f.name not in table:
            if f.default is dataclasses.MISSING:
                raise ConfigError(f"{dotted} is required")
            continue
        value = _convert(table[f.name], hints[f.name], dotted)
        _check_range(value, f.metadata, dotted)
        kwargs[f.name] = value
    return cls(**kwargs)


def _require(cond: bool, message: str):
    if not cond:
        raise ConfigError(message)


SIMULATOR_MANEUVERS = {"left_turn": ("forward", "slow_down"),
                       "lane_change": ("keep_lane", "change_left", "change_right")}
"""The maneuver names the simulator's driver models implement, per scenario kind."""


EGO_ACTION_SETS = {"left_turn": (("stop", "turn"),),
                   "lane_change": (("keep_lane", "slow_down", "change_left", "change_right"),
                                   ("keep_lane", "change_left", "change_right"))}
"""The ego action sets the world implements, per scenario kind: the lane change's default set
yields with ``slow_down``; the paper's three actions stay selectable."""


def _validate(cfg: ScenarioConfig) -> None:
    """Cross-field checks that single-field ranges cannot express."""
    if cfg.kind == ScenarioKind.RECORDED:
        for other in ("left_turn", "lane_change"):
            _require(getattr(cfg, other) is None,
                     f"[{other}] table is not allowed for kind = 'recorded' (no world is simulated)")
    else:
        _require(cfg.geometry is not None, f"[{cfg.kind}] table is required for kind = {cfg.kind!r}")
        other = "lane_change" if cfg.kind == "left_turn" else "left_turn"
        _require(getattr(cfg, other) is None, f"[{other}] table is not allowed for kind = {cfg.kind!r}")
    a = cfg.agents
    _require(a.count <= a.max_count, f"agents.count = {a.count} must be <= agents.max_count = {a.max_count}")
    _require(len(a.maneuver_probs) == len(a.maneuvers),
             f"agents.maneuver_probs has {len(a.maneuver_probs)} entries for {len(a.maneuvers)} maneuvers")
    for i, p in enumerate(a.maneuver_probs):
        _require(0.0 <= p <= 1.0, f"agents.maneuver_probs[{i}] = {p} must be in [0, 1]")
    _require(abs(sum(a.maneuver_probs) - 1.0) < 1e-6, f"agents.maneuver_probs sums to {sum(a.maneuver_probs)}, not 1")
    _require(len(set(a.maneuvers)) == len(a.maneuvers), "agents.maneuvers has duplicates")
    _require(len(a.maneuvers) >= 1, "agents.maneuvers is empty")
    for k, name in enumerate(a.maneuvers):
        _require(bool(name.strip()) and name != "hold" and "," not in name,
                 f"agents.maneuvers[{k}] = {name!r} must be a non-empty name other than 'hold', without commas")
    if cfg.simulated:
        expected = SIMULATOR_MANEUVERS[cfg.kind]
        _require(a.maneuvers == expected, f"agents.maneuvers = {list(a.maneuvers)} must be {list(expected)} for "
                 f"{cfg.kind} (the simulator's driver models; recorded data with other maneuvers: kind = 'recorded')")
    i = cfg.intent
    _require(len(i.successors) == len(a.maneuvers),
             f"intent.successors has {len(i.successors)} entries for {len(a.maneuvers)} maneuvers")
    for k, s in enumerate(i.successors):
        _require(s in a.maneuvers or s == "hold", f"intent.successors[{k}] = {s!r} is not a maneuver or 'hold'")
    _require(i.longitudinal != "traffic" or cfg.kind in ("lane_change", ScenarioKind.RECORDED),
             f"intent.longitudinal = 'traffic' needs the vehicles around each driver, which the lane-change "
             f"world records (kind lane_change) and recorded tracks give (kind recorded), not kind {cfg.kind}")
    if cfg.kind == ScenarioKind.RECORDED:
        # Recorded data: any maneuver names; nothing is simulated or planned.
        return
    _require(cfg.world.near_collision == NearCollision.DISK or cfg.kind == ScenarioKind.LANE_CHANGE,
             f"world.near_collision = 'outline' needs a straight road along x (kind lane_change), not {cfg.kind}")
    e = cfg.ego
    allowed = EGO_ACTION_SETS[cfg.kind]
    _require(e.actions in allowed, f"ego.actions = {list(e.actions)} must be "
             f"{' or '.join(str(list(a)) for a in allowed)} for {cfg.kind}")
    _require(len(e.action_costs) == len(e.actions),
             f"ego.action_costs has {len(e.action_costs)} entries for {len(e.actions)} actions")
    for i, c in enumerate(e.action_costs):
        _require(c > 0, f"ego.action_costs[{i}] = {c} must be > 0")
    _require(e.fallback_action in e.actions, f"ego.fallback_action = {e.fallback_action!r} must be one of {list(e.actions)}")
    i = cfg.intent
    _require(i.frame == "start" or cfg.kind == "lane_change",
             f"intent.frame = 'cruise' needs a straight road (kind lane_change or recorded), not {cfg.kind}")
    _require(i.likelihood_cov != CovSource.ACROSS or i.frame == "cruise",
             f"intent.likelihood_cov = 'across' needs intent.frame = 'cruise' (a road axis to be across), got {i.frame!r}")
    _require(not Longitudinal(i.longitudinal).speed_model or i.frame == "cruise",
             f"intent.longitudinal = {str(i.longitudinal)!r} needs intent.frame = 'cruise' (a road axis to move "
             f"along), got {i.frame!r}")
    _require(i.longitudinal != "observed_pace" or i.frame == "start",
             f"intent.longitudinal = 'observed_pace' needs intent.frame = 'start' (tubes that carry the "
             f"along-track motion), got {i.frame!r}")
    _require(cfg.risk.directions % 2 == 0,
             f"risk.directions = {cfg.risk.directions} must be even (the error estimate halves it)")
    h_steps = round(i.horizon_s / cfg.world.control_period_s)
    _require(h_steps >= cfg.planner.horizon * cfg.planner.decision_clocks,
             f"intent.horizon_s = {i.horizon_s} covers {h_steps} control periods, fewer than "
             f"planner.horizon * planner.decision_clocks = {cfg.planner.horizon * cfg.planner.decision_clocks}")
    if cfg.kind == "lane_change":
        g = cfg.lane_change
        _require(g.ego_start_lane < g.num_lanes, f"lane_change.ego_start_lane = {g.ego_start_lane} must be < num_lanes")
        _require(len(g.agent_lanes) >= a.max_count and len(g.agent_start_x_m) >= a.max_count,
                 f"lane_change.agent_lanes / agent_start_x_m need an entry for each of agents.max_count = {a.max_count}")
        for k, lane in enumerate(g.agent_lanes):
            _require(0 <= lane < g.num_lanes, f"lane_change.agent_lanes[{k}] = {lane} must be in [0, {g.num_lanes})")


def shipped_configs() -> tuple[str, ...]:
    """Names of the configs shipped with the package (``left_turn``, ``lane_change``)."""
    return tuple(sorted(p.stem for p in SHIPPED.glob("*.toml")))


def config_path(path_or_name: str | Path) -> Path:
    """A config file: ``path_or_name`` itself when it exists (or looks like a path), else the
    shipped config of that name."""
    path = Path(path_or_name)
    if path.exists() or path.suffix or len(path.parts) > 1:
        return path
    if path.name in shipped_configs():
        return SHIPPED / f"{path.name}.toml"
    raise ConfigError(f"{path_or_name}: no such file, and no shipped config of that name "
                      f"(shipped: {', '.join(shipped_configs())})")


def load_config(path: str | Path) -> ScenarioConfig:
    """Load and validate a scenario TOML file, or a shipped config by name (``left_turn``);
    raises ConfigError naming the file and field."""
    path = config_path(path)
    try:
        with path.open("rb") as fh:
            table = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    try:
        cfg = _build(ScenarioConfig, table, "")
        _validate(cfg)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return cfg


def replace(cfg, **changes):
    """``dataclasses.replace`` that re-validates a ScenarioConfig."""
    new = dataclasses.replace(cfg, **changes)
    if isinstance(new, ScenarioConfig):
        _validate(new)
    return new
