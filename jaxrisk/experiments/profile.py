"""Planning-time profile (paper Fig. 7): time of one plan against horizon and number of agents.

One *plan* is what the closed loop does per control period after recognition: the jitted risk
tables (``vehicle.make_planning_tables``: ego rollouts and Monte Carlo tables, warm), one
``jax.device_get`` into a ``VehicleProblem``, and the search. Recognition is done before the
clock starts (it is the same for every horizon) and timed apart as ``recognize_ms``.

Representative states (``representative_states``). Repeat ``i`` of a cell plans from
lane-change trial ``reset(key(i))`` advanced ``2 + i % 10`` control periods with the ego keeping
its lane, so the repeats span the agents' lane-change onsets (0.4-2.5 s), where the recognizer
is least sure; each agent's prediction is its recognized distribution over the three lane
maneuvers (ε = intent.epsilon). The same states serve every horizon of a number of agents.

Configurations (``profile_config``). ``agents.count = max_count = n``. For n > 3 the base
lane-change road gets further agents, alternately in the ego's lane and the other, 15 m apart
beyond the third; every agent uses the same PFT library of the three lane maneuvers, fitted
once from the base configuration's demonstrations. The prediction must cover H * c control
periods: ``intent.horizon_s`` is raised to H * c * control_period_s where the base is shorter
(c = ``planner.decision_clocks`` stays the configuration's 12, 2.4 s per decision step, so the
decision steps mean the same at every H; H = 4 predicts 9.6 s, past the 6 s lane-change tubes,
which then continue with their ``intent.successors``).

Beliefs (``planning_case``, ``distribution``). "recognized" (default) is the brief of Fig. 7:
each agent's filtered distribution. "uniform" gives every agent each maneuver with probability
1/3 (the Conservative baseline's belief), the search's worst case.

Search. It runs with Python's cyclic garbage collector paused (``vehicle.solve_gc_paused``), as
the closed loop should: a collection triggered mid-search costs more than the search.

Budget. A cell (n, H) whose first repeat runs past ``budget_s`` (the search is stopped there)
or would create more than ``max_nodes`` search nodes (the memory cap) is recorded with
``status = "over_budget"`` and a ``reason``, and not repeated. A search that ends without a
feasible policy is still timed (the closed loop would take its fallback action then).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import statistics
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..config import ScenarioConfig, load_config, replace
from ..intent.filter import uniform_log_prior
from ..intent.from_config import fit_library, fit_speed, horizon_periods, intent_model
from ..intent.perception import RecognizerSettings, futures, perceive
from ..risk.tables import estimator_nodes
from ..world.demos import generate_demonstrations
from ..world.scenario import Scenario
from .figures import plot_profile
from .results import ProfileRecord
from ..planner.registry import SOLVERS
from ..planner.vehicle import VehicleProblem, make_planning_tables, solve_gc_paused, vehicle_problem, warm_compiled

DEFAULT_CONFIG = "lane_change"
"""The shipped lane-change config (``jaxrisk.config.load_config`` takes names)."""
DEFAULT_DEMOS_PER_MANEUVER = 30
DEFAULT_MAX_NODES = 2_000_000
"""Search nodes a single plan may create before its cell is declared over budget (~1 GB)."""

DISTRIBUTIONS = ("recognized", "uniform")

EXTRA_START_GAP_M = 15.0
EXTRA_START_SPAN_M = 15.0


def profile_config(base: ScenarioConfig, agents: int, horizon: int) -> ScenarioConfig:
    """The lane-change configuration with ``agents`` agents planned at horizon ``horizon``.

    Agents beyond the base's lists are placed alternately in lane 0 and lane 1, each starting
    ``EXTRA_START_GAP_M`` further ahead than the previous one (module docstring).
    """
    if base.kind != "lane_change":
        raise ValueError(f"the planning profile is defined on the lane-change scenario, got {base.kind!r}")
    if agents < 1 or horizon < 1:
        raise ValueError(f"agents and horizon must be >= 1, got {agents}, {horizon}")
    g = base.lane_change
    lanes, starts = list(g.agent_lanes), list(g.agent_start_x_m)
    while len(lanes) < agents:
        k = len(lanes)
        lo = starts[-1].lo + EXTRA_START_GAP_M
        lanes.append(k % g.num_lanes)
        starts.append(dataclasses.replace(starts[-1], lo=lo, hi=lo + EXTRA_START_SPAN_M))
    periods = horizon * base.planner.decision_clocks
    horizon_s = max(base.intent.horizon_s, round(periods * base.world.control_period_s, 9))  # 24 * 0.2 != 4.8
    return replace(
        base,
        agents=dataclasses.replace(base.agents, count=agents, max_count=agents),
        lane_change=dataclasses.replace(g, agent_lanes=tuple(lanes), agent_start_x_m=tuple(starts)),
        intent=dataclasses.replace(base.intent, horizon_s=horizon_s),
        planner=dataclasses.replace(base.planner, horizon=horizon),
    )


class PlanningCase(NamedTuple):
    """Everything needed to plan in one (n agents, horizon) configuration.

    cfg: ScenarioConfig; scenario: Scenario; build: jitted ``(state, branches, draws) ->
    PlanningTables`` (the future tables bound); predict: jitted ``histories (n, W, 2) ->
    Branches`` with an agent axis; futures: the ``FutureTables`` they index
    (``jax.vmap(lambda b: b.dense(futures))(branches)`` is the dense prediction);
    draws: (n, S, K, 2) float32 common random numbers; distribution: str, the agents' belief
    (``planning_case``).
    """

    cfg: ScenarioConfig
    scenario: Scenario
    build: object
    predict: object
    futures: object
    draws: jax.Array
    distribution: str


def planning_case(cfg: ScenarioConfig, model, scenario: Scenario | None = None,
                  distribution: str = "recognized") -> PlanningCase:
    """Jitted table builder and recognizer for ``cfg`` (compiled on first use). ``scenario`` may
    be one built for another horizon of the same agents (the world does not depend on H).
    ``distribution``: "recognized" (the filter's posterior) or "uniform" (every maneuver at 1/M
    with the recognized clocks, the Conservative baseline's belief: every agent branches on all
    maneuvers, the worst case for the search)."""
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got {distribution!r}")
    sc = Scenario(cfg) if scenario is None else scenario
    i = cfg.intent
    settings = RecognizerSettings.from_config(cfg)
    prior = uniform_log_prior(model.lib)
    m = model.lib.num_maneuvers
    target = jnp.full((m,), 1.0 / m) if distribution == "uniform" else None

    def one(window):
        return perceive(model, settings, prior, window, fixed=True, target=target).branches

    predict_all = jax.jit(jax.vmap(one))
    build_with = make_planning_tables(sc, cfg.planner.horizon, cfg.planner.decision_clocks)
    fut = futures(model, settings)
    build = lambda state, branches, draws: build_with(state, branches, draws, fut)
    draws = estimator_nodes(cfg.risk.estimator, jax.random.key(cfg.risk.seed), sc.n_agents, i.max_branches,
                            cfg.risk.resolution)
    return PlanningCase(cfg, sc, build, predict_all, fut, draws, distribution)


def representative_states(scenario: Scenario, count: int) -> list:
    """States ``i < count``: trial ``reset(key(i))`` after ``2 + i % 10`` steps keeping the lane."""
    reset, step = jax.jit(scenario.reset), jax.jit(scenario.step)
    states = []
    for i in range(count):
        state = reset(jax.random.key(i))
        for _ in range(2 + i % 10):
            state = step(state, 0)
        states.append(state)
    return states


class _OverBudget(Exception):
    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class _Guarded(VehicleProblem):
    """A ``VehicleProblem`` that stops the search past a deadline or a node cap.

    Checked once per generated AND node (``outcomes``), the only call whose count grows with
    the tree, so the other methods keep their cost.
    """

    def arm(self, deadline: float, max_nodes: int):
        self._deadline, self._max_nodes, self._nodes = deadline, max_nodes, 0
        return self

    def outcomes(self, node, action):
        out = super().outcomes(node, action)
        self._nodes += len(out)
        if self._nodes > self._max_nodes:
            raise _OverBudget(f"more than {self._max_nodes} search nodes (memory cap)")
        if time.perf_counter() > self._deadline:
            raise _OverBudget("search ran past the per-cell budget")
        return out


def plan_timed(case: PlanningCase, state, pred, *, solver: str = "rao_star", deadline: float = math.inf,
               max_nodes: int = DEFAULT_MAX_NODES) -> dict:
    """One timed plan from ``state`` with recognized ``pred``; a record of times (ms) and the result.

    Raises ``_OverBudget`` when the deadline or node cap is hit during the search.
    """
    cfg = case.cfg
    t0 = time.perf_counter()
    tables = jax.block_until_ready(case.build(state, pred, case.draws))
    t1 = time.perf_counter()
    problem = vehicle_problem(cfg, case.scenario, jax.device_get(tables), cls=_Guarded).arm(deadline, max_nodes)
    t2 = time.perf_counter()
    options = {"max_expansions": cfg.planner.max_expansions} if solver == "rao_star" else {}
    result = solve_gc_paused(problem, cfg.planner.risk_bound, solver, **options)
    t3 = time.perf_counter()
    return PlanTiming(1e3 * (t3 - t0), 1e3 * (t1 - t0), 1e3 * (t2 - t1), 1e3 * (t3 - t2), result.nodes_expanded,
                      result.node_evaluations, result.status, result.action, result.exec_risk, problem.pruned_mass)


class PlanTiming(NamedTuple):
    """One timed plan (``plan_timed``): wall times in ms of the whole plan, the risk tables, the
    host-side tables and the search; the search's statistics and result."""

    total_ms: float
    risk_table_ms: float
    host_tables_ms: float
    search_ms: float
    nodes_expanded: int
    node_evaluations: int
    status: str
    action: int | None
    exec_risk: float
    pruned_mass: float


def _quantiles(values) -> tuple[float, float]:
    return float(statistics.median(values)), float(np.percentile(values, 95))


def machine() -> dict:
    return {"processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "jax": jax.__version__, "backend": jax.default_backend()}


def profile_cell(case: PlanningCase, states, budget_s: float, *, solver: str = "rao_star",
                 max_nodes: int = DEFAULT_MAX_NODES) -> ProfileRecord:
    """Compile, then plan once from each of ``states`` (``representative_states``); one record
    (fields: :class:`jaxrisk.experiments.results.ProfileRecord`)."""
    cfg = case.cfg
    sizes = dict(agents=cfg.agents.count, horizon=cfg.planner.horizon, planner=solver, distribution=case.distribution,
                 decision_clocks=cfg.planner.decision_clocks, prediction_horizon_s=cfg.intent.horizon_s,
                 epsilon=cfg.intent.epsilon, risk_bound=cfg.planner.risk_bound, samples=cfg.risk.samples,
                 max_branches=cfg.intent.max_branches, ego_sequences=len(cfg.ego.actions) ** cfg.planner.horizon,
                 prefix_codes=len(cfg.agents.maneuvers) ** cfg.planner.horizon)
    over = lambda reason: ProfileRecord(**sizes, status="over_budget", reason=reason, repeats=0)
    t0 = time.perf_counter()
    try:
        jax.block_until_ready(case.build(states[0], case.predict(states[0].history[1:]), case.draws))
    except (MemoryError, jax.errors.JaxRuntimeError) as exc:  # e.g. tables too large to allocate
        return over(f"risk tables failed: {type(exc).__name__}: {exc}"[:300])
    compile_s = time.perf_counter() - t0
    # The search's compiled sums load (or compile) on their first call for each agent count: a
    # tiny problem of this cell's size, so that no timed plan pays it.
    warm_compiled(cfg.agents.count, len(cfg.agents.maneuvers))
    runs, recognize_ms = [], []
    for i, state in enumerate(states):
        t1 = time.perf_counter()
        pred = jax.block_until_ready(case.predict(state.history[1:]))
        recognize_ms.append(1e3 * (time.perf_counter() - t1))
        # Only the first plan is cut short: it alone decides whether the cell is over budget.
        deadline = time.perf_counter() + budget_s if i == 0 else math.inf
        try:
            run = plan_timed(case, state, pred, solver=solver, deadline=deadline, max_nodes=max_nodes)
        except _OverBudget as exc:
            return over(exc.reason)
        if i == 0 and run.total_ms > 1e3 * budget_s:
            return over("first plan took longer than the per-cell budget")
        runs.append(run)
    column = lambda key: [getattr(r, key) for r in runs]
    median_ms, p95_ms = _quantiles(column("total_ms"))
    risk_table_ms, risk_table_p95_ms = _quantiles(column("risk_table_ms"))
    search_ms, search_p95_ms = _quantiles(column("search_ms"))
    return ProfileRecord(
        **sizes, status="ok", repeats=len(runs), compile_s=compile_s, median_ms=median_ms, p95_ms=p95_ms,
        risk_table_ms=risk_table_ms, risk_table_p95_ms=risk_table_p95_ms,
        host_tables_ms=float(statistics.median(column("host_tables_ms"))), search_ms=search_ms,
        search_p95_ms=search_p95_ms, nodes_expanded=float(statistics.median(column("nodes_expanded"))),
        nodes_expanded_max=int(max(column("nodes_expanded"))),
        node_evaluations=float(statistics.median(column("node_evaluations"))),
        statuses={s: column("status").count(s) for s in sorted(set(column("status")))},
        max_pruned_mass=float(max(column("pruned_mass"))), recognize_ms=float(statistics.median(recognize_ms)))


def fit_intent_model(base: ScenarioConfig, demos_per_maneuver: int = DEFAULT_DEMOS_PER_MANEUVER):
    """The PFT recognizer of ``base`` from freshly generated demonstrations (experiment.demo_seed)."""
    demos = generate_demonstrations(base, base.experiment.demo_seed, demos_per_maneuver)
    return intent_model(base, fit_library(base, demos))


def at_horizon(base: ScenarioConfig, model, cfg: ScenarioConfig):
    """``model`` (``fit_intent_model(base)``) for ``cfg``, a :func:`profile_config` of ``base``: the
    same model, except that an along-road model (``intent.longitudinal`` observed_speed,
    fitted_linear or traffic), whose gain and spread are fitted per step ahead, is refitted for
    the longer prediction ``cfg`` needs (H >= 3), on ``base``'s demonstration drivers continued
    that far. Cells whose prediction is the base's keep the base's model."""
    if model.speed is None or model.speed.along_var.shape[1] == horizon_periods(cfg):
        return model
    longer = replace(base, intent=dataclasses.replace(base.intent, horizon_s=cfg.intent.horizon_s))
    return model.replace(speed=fit_speed(longer, model.lib))


def run_profile(agents=(1, 2, 3, 4, 5), horizons=(1, 2, 3, 4), repeats: int = 10, budget_s: float = 60.0,
                out_dir=None, *, config=DEFAULT_CONFIG, planner: str = "rao_star",
                demos_per_maneuver: int = DEFAULT_DEMOS_PER_MANEUVER, max_nodes: int = DEFAULT_MAX_NODES,
                distribution: str = "recognized", log=print) -> list[ProfileRecord]:
    """Profile every (agents, horizon) cell; write ``planning_time.json`` and ``.png`` to out_dir.

    Returns the records (``profile_cell``), in (agents, horizon) order. ``config`` is a
    lane-change TOML path or ``ScenarioConfig``; ``distribution`` the agents' belief
    (``planning_case``); ``log`` receives one line per cell (None: quiet).
    """
    if planner not in SOLVERS:
        raise ValueError(f"planner must be one of {tuple(SOLVERS)}, got {planner!r}")
    if repeats < 1 or budget_s <= 0:
        raise ValueError(f"repeats must be >= 1 and budget_s > 0, got {repeats}, {budget_s}")
    base = config if isinstance(config, ScenarioConfig) else load_config(config)
    model = fit_intent_model(base, demos_per_maneuver)
    # The along-road model's refit depends on the prediction horizon only, not on the agents.
    by_horizon = {h: at_horizon(base, model, profile_config(base, 1, h)) for h in horizons}
    records = []
    for n in agents:
        # The world and its states depend on the agents only; each horizon compiles its own
        # recognizer (prediction horizon) and table builder.
        scenario = Scenario(profile_config(base, n, 1))
        states = representative_states(scenario, repeats)
        for horizon in horizons:
            case = planning_case(profile_config(base, n, horizon), by_horizon[horizon], scenario, distribution)
            record = profile_cell(case, states, budget_s, solver=planner, max_nodes=max_nodes)
            record = dataclasses.replace(record, budget_s=budget_s, machine=machine())
            records.append(record)
            if log is not None:
                log(_describe(record))
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        payload = [r.to_json() for r in records]
        (out / "planning_time.json").write_text(json.dumps(payload, indent=2))
        plot_profile(payload, out / "planning_time.png")
    return records


def _describe(r: ProfileRecord) -> str:
    head = f"agents {r.agents} H {r.horizon} {r.planner}: "
    if r.status != "ok":
        return head + f"over budget ({r.reason})"
    return head + (f"median {r.median_ms:.1f} ms (p95 {r.p95_ms:.1f}; tables {r.risk_table_ms:.1f}, "
                   f"search {r.search_ms:.1f}), {r.nodes_expanded:.0f} nodes expanded, "
                   f"compile {r.compile_s:.1f} s, searches {r.statuses}")
