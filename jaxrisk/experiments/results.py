"""Typed results of the experiments, each with ``to_json`` / ``from_json`` that keep the keys
of the files users and scripts read (``results.json``, ``risk_sweep.json``,
``planning_time.json``, ``intent.json``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


def to_jsonable(obj) -> Any:
    """Dataclasses to dicts (field order kept), tuples to lists, everything else as is."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(x) for x in obj]
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    return obj


class JsonRecord:
    """``to_json`` for frozen dataclasses; ``from_json`` rebuilds nested records by field type."""

    def to_json(self) -> dict:
        return to_jsonable(self)

    @classmethod
    def from_json(cls, d: dict):
        nested = getattr(cls, "_nested", {})
        kwargs = {}
        for f in dataclasses.fields(cls):
            v = d[f.name] if f.name in d else f.default
            if f.name in nested and v is not None:
                sub = nested[f.name]
                v = [sub.from_json(x) for x in v] if isinstance(v, list) else sub.from_json(v)
            kwargs[f.name] = v
        return cls(**kwargs)


@dataclass(frozen=True)
class SampleStats(JsonRecord):
    """Mean, sample std, median, normal 95 % interval of the mean and count of finite values
    (None where there are none)."""

    mean: float | None
    std: float | None
    median: float | None
    ci95: list[float] | None
    count: int


@dataclass(frozen=True)
class PlanningTime(JsonRecord):
    """Per live step (ms): median and p95 of search plus the step's share of the batched JAX
    time; search_median the search alone (0 for rows without a search)."""

    median: float
    p95: float
    search_median: float


@dataclass(frozen=True)
class ClaimedRisk(JsonRecord):
    """The execution risk the planner claimed: at the first step, over all steps, and chained
    over disjoint prediction windows per trial (``sweep.chained_claim``); None without a bound."""

    first_step_mean: float | None
    all_steps_mean: float | None
    chained_trial_mean: float | None


@dataclass(frozen=True)
class RowSummary(JsonRecord):
    """One row of Table 1 (``results.json["rows"][k]``): rates with exact (Clopper-Pearson)
    95 % intervals, completion time over successful trials, planning time, claims, fallbacks;
    flagged_agent_step_rate: share of the live (trial, step, agent) triples the model-mismatch
    signal flagged, trials_flagged: trials with at least one (None in results written before it)."""

    planner: str
    risk_bound: float | None
    label: str
    trials: int
    success_rate: float
    success_ci95: list[float]
    collision_rate: float
    collision_ci95: list[float]
    timeout_rate: float
    fallback_steps: int
    trials_with_fallback: int
    completion_time_s: SampleStats
    planning_time_ms: PlanningTime
    claimed_exec_risk: ClaimedRisk
    max_pruned_mass: float
    min_distance_m_median: float
    flagged_agent_step_rate: float | None = None
    trials_flagged: int | None = None

    _nested = {"completion_time_s": SampleStats, "planning_time_ms": PlanningTime,
               "claimed_exec_risk": ClaimedRisk}


@dataclass(frozen=True)
class SweepResult(JsonRecord):
    """``results.json``: every row of a sweep; ``extra`` holds caller-supplied keys, written at
    the top level."""

    scenario: str
    trials: int
    seed: int
    config: dict
    rows: list[RowSummary]
    wall_time_s: float
    versions: dict
    extra: dict = dataclasses.field(default_factory=dict)

    _nested = {"rows": RowSummary}

    def to_json(self) -> dict:
        d = to_jsonable(self)
        d.update(d.pop("extra"))
        return d

    @classmethod
    def from_json(cls, d: dict) -> SweepResult:
        known = {f.name for f in dataclasses.fields(cls)}
        fields = {k: v for k, v in d.items() if k in known and k != "rows"}
        return cls(**fields, rows=[RowSummary.from_json(r) for r in d["rows"]],
                   extra={k: v for k, v in d.items() if k not in known})


@dataclass(frozen=True)
class Calibration(JsonRecord):
    """Observed near-collision rate against the risk bound and the planner's claims."""

    risk_bound: float
    observed_collision_rate: float
    observed_ci95: list[float]
    claimed: ClaimedRisk
    bound_honoured: bool

    _nested = {"claimed": ClaimedRisk}


@dataclass(frozen=True)
class RiskSweepResult(JsonRecord):
    """``risk_sweep.json`` (paper Fig. 5)."""

    scenario: str
    trials: int
    seed: int
    rows: list[RowSummary]
    paper_fig5: dict | None  # the paper's Fig. 5 (left turn only)
    monotone: dict
    calibration: list[Calibration]
    wall_time_s: float
    versions: dict

    _nested = {"rows": RowSummary, "calibration": Calibration}


@dataclass(frozen=True)
class TrialRecords:
    """The trials of one sweep row as read back from its chunks (numpy arrays; B trials, T the
    longest trial's control periods, n agents, M maneuvers, V = n + 1 vehicles).

    Per trial (B,): outcome int8 (index into ``loop.OUTCOMES``), completion_time_s (NaN unless
    success), fallback_steps, steps, min_distance_m; agent_maneuver (B, n) the drawn
    maneuvers, agent_mask (B, n). Per step (B, T), padded past a trial's end (action -1):
    action int8, exec_risk (claimed; NaN when none), feasible, search_ms, nodes_expanded,
    pruned_mass, jax_share_ms (the step's batched JAX time divided among its live trials);
    maneuver_probs (B, T, n, M); positions (B, T + 1, V, 2) from reset on; flagged (B, T, n)
    bool, the agents the model-mismatch signal flagged (all False in chunks written before it).
    """

    outcome: Any
    completion_time_s: Any
    fallback_steps: Any
    steps: Any
    min_distance_m: Any
    agent_maneuver: Any
    agent_mask: Any
    action: Any
    exec_risk: Any
    feasible: Any
    search_ms: Any
    nodes_expanded: Any
    pruned_mass: Any
    maneuver_probs: Any
    positions: Any
    jax_share_ms: Any
    flagged: Any = None

    @property
    def trials(self) -> int:
        return int(self.outcome.shape[0])


@dataclass(frozen=True)
class ProfileRecord(JsonRecord):
    """One cell (agents, H) of the planning-time profile (``planning_time.json``; Fig. 7).

    The cell's sizes; status "ok" or "over_budget" (then ``reason`` says why and no timing is
    set); times in ms over the repeats (median and p95) of the whole plan, the risk tables, the
    host-side tables (device_get + VehicleProblem) and the search; nodes expanded (median, max)
    and evaluated (median); statuses (search outcome counts); recognize_ms (not part of the
    plan); compile_s (first recognizer and table-builder call). Fields that a cell does not
    have are left out of the JSON.
    """

    agents: int
    horizon: int
    planner: str
    distribution: str
    decision_clocks: int
    prediction_horizon_s: float
    epsilon: float
    risk_bound: float
    samples: int
    max_branches: int
    ego_sequences: int
    prefix_codes: int
    status: str = "ok"
    reason: str | None = None
    repeats: int = 0
    compile_s: float | None = None
    median_ms: float | None = None
    p95_ms: float | None = None
    risk_table_ms: float | None = None
    risk_table_p95_ms: float | None = None
    host_tables_ms: float | None = None
    search_ms: float | None = None
    search_p95_ms: float | None = None
    nodes_expanded: float | None = None
    nodes_expanded_max: int | None = None
    node_evaluations: float | None = None
    statuses: dict | None = None
    max_pruned_mass: float | None = None
    recognize_ms: float | None = None
    budget_s: float | None = None
    machine: dict | None = None

    def to_json(self) -> dict:
        return {k: v for k, v in to_jsonable(self).items() if v is not None}


@dataclass(frozen=True)
class IntentEvaluation(JsonRecord):
    """``intent.json``: the paper protocol and the held-out protocol of one scenario
    (definitions: :mod:`jaxrisk.experiments.intent_eval`), and the settings they ran with."""

    scenario: str
    paper_protocol: dict
    heldout_protocol: dict
    settings: dict
