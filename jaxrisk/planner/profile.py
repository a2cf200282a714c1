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

import argparse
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
from jax.scipy.special import logsumexp

from .. import argtypes
from ..config import ScenarioConfig, load_config, replace
from ..intent.filter import filter_step, uniform_log_prior
from ..intent.from_config import fit_library, horizon_steps, intent_model
from ..intent.predict import predict
from ..risk.tables import estimator_nodes
from ..world.demos import generate_demonstrations
from ..world.scenario import Scenario
from .search import SOLVERS
from .vehicle import VehicleProblem, make_planning_tables, solve_gc_paused, vehicle_problem

DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "lane_change.toml"
DEFAULT_DEMOS_PER_MANEUVER = 30
DEFAULT_MAX_NODES = 2_000_000
"""Search nodes a single plan may create before its cell is declared over budget (~1 GB)."""

DISTRIBUTIONS = ("recognized", "uniform")
CONTROL_LOOP_MS = 200.0
PAPER_MS = {  # the paper's Fig. 7 (ms), H = 1..4
    1: (2.0, 11.6, 40.1, 77.2),
    2: (4.6, 48.4, 267.3, 991.1),
    3: (18.1, 196.0, 2565.8, 35962.3),
}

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

    cfg: ScenarioConfig; scenario: Scenario; build: jitted ``(state, pred, draws) ->
    PlanningTables``; predict: jitted ``histories (n, W, 2) -> Prediction`` with an agent axis;
    draws: (n, S, K, 2) float32 common random numbers; distribution: str, the agents' belief
    (``planning_case``).
    """

    cfg: ScenarioConfig
    scenario: Scenario
    build: object
    predict: object
    draws: jax.Array
    distribution: str


def uniform_maneuvers(log_post: jax.Array, lib) -> jax.Array:
    """(M, L) log posterior with every maneuver at probability 1/M, keeping the recognized clock
    distribution within each maneuver (uniform over its clocks where it has no mass)."""
    per_maneuver = logsumexp(log_post, axis=1, keepdims=True)
    has_mass = jnp.isfinite(per_maneuver)
    uniform_clock = jnp.where(lib.mask, -jnp.log(lib.length[:, None].astype(log_post.dtype)), -jnp.inf)
    within = jnp.where(has_mass, log_post - jnp.where(has_mass, per_maneuver, 0.0), uniform_clock)
    return within - jnp.log(float(lib.num_maneuvers))


def planning_case(cfg: ScenarioConfig, model, scenario: Scenario | None = None,
                  distribution: str = "recognized") -> PlanningCase:
    """Jitted table builder and recognizer for ``cfg`` (compiled on first use). ``scenario`` may
    be one built for another horizon of the same agents (the world does not depend on H).
    ``distribution``: "recognized" (the filter's posterior) or "uniform" (``uniform_maneuvers``,
    the Conservative baseline's belief: every agent branches on all maneuvers, the worst case
    for the search)."""
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got {distribution!r}")
    sc = Scenario(cfg) if scenario is None else scenario
    i = cfg.intent
    h = horizon_steps(cfg)
    prior = uniform_log_prior(model.lib)

    def one(window):
        post = filter_step(model, prior, window, i.scheme).log_post
        if distribution == "uniform":
            post = uniform_maneuvers(post, model.lib)
        return predict(model, post, window, h, i.epsilon, i.max_branches)

    predict_all = jax.jit(jax.vmap(one))
    build = make_planning_tables(sc, cfg.planner.horizon, cfg.planner.decision_clocks)
    draws = estimator_nodes(cfg.risk.estimator, jax.random.key(cfg.risk.seed), sc.n_agents, i.max_branches,
                            cfg.risk.resolution)
    return PlanningCase(cfg, sc, build, predict_all, draws, distribution)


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
    return {"total_ms": 1e3 * (t3 - t0), "risk_table_ms": 1e3 * (t1 - t0), "host_tables_ms": 1e3 * (t2 - t1),
            "search_ms": 1e3 * (t3 - t2), "nodes_expanded": result.nodes_expanded,
            "node_evaluations": result.node_evaluations, "status": result.status, "action": result.action,
            "exec_risk": result.exec_risk, "pruned_mass": problem.pruned_mass}


def _quantiles(values) -> tuple[float, float]:
    return float(statistics.median(values)), float(np.percentile(values, 95))


def machine() -> dict:
    return {"processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "jax": jax.__version__, "backend": jax.default_backend()}


def profile_cell(case: PlanningCase, states, budget_s: float, *, solver: str = "rao_star",
                 max_nodes: int = DEFAULT_MAX_NODES) -> dict:
    """Compile, then plan once from each of ``states`` (``representative_states``); one record.

    Record fields: agents, horizon, planner, status ("ok" | "over_budget"), reason (over budget
    only), repeats (plans timed), median_ms / p95_ms (whole plan), risk_table_ms /
    risk_table_p95_ms, host_tables_ms (device_get + VehicleProblem), search_ms / search_p95_ms,
    nodes_expanded (median) / nodes_expanded_max, node_evaluations (median), statuses (search
    outcome counts), recognize_ms (not part of the plan), compile_s (first recognizer and
    table-builder call), max_pruned_mass, and the cell's sizes (ego_sequences = A^H,
    prefix_codes = M^H, samples, max_branches, epsilon, risk_bound, ...).
    """
    cfg = case.cfg
    record = {"agents": cfg.agents.count, "horizon": cfg.planner.horizon, "planner": solver,
              "distribution": case.distribution,
              "decision_clocks": cfg.planner.decision_clocks, "prediction_horizon_s": cfg.intent.horizon_s,
              "epsilon": cfg.intent.epsilon, "risk_bound": cfg.planner.risk_bound, "samples": cfg.risk.samples,
              "max_branches": cfg.intent.max_branches, "ego_sequences": len(cfg.ego.actions) ** cfg.planner.horizon,
              "prefix_codes": len(cfg.agents.maneuvers) ** cfg.planner.horizon}
    t0 = time.perf_counter()
    try:
        jax.block_until_ready(case.build(states[0], case.predict(states[0].history[1:]), case.draws))
    except (MemoryError, jax.errors.JaxRuntimeError) as exc:  # e.g. tables too large to allocate
        record.update(status="over_budget", reason=f"risk tables failed: {type(exc).__name__}: {exc}"[:300],
                      repeats=0)
        return record
    record["compile_s"] = time.perf_counter() - t0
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
            record.update(status="over_budget", reason=exc.reason, repeats=0)
            return record
        if i == 0 and run["total_ms"] > 1e3 * budget_s:
            record.update(status="over_budget", reason="first plan took longer than the per-cell budget",
                          repeats=0)
            return record
        runs.append(run)
    column = lambda key: [r[key] for r in runs]
    record["median_ms"], record["p95_ms"] = _quantiles(column("total_ms"))
    record["risk_table_ms"], record["risk_table_p95_ms"] = _quantiles(column("risk_table_ms"))
    record["host_tables_ms"] = float(statistics.median(column("host_tables_ms")))
    record["search_ms"], record["search_p95_ms"] = _quantiles(column("search_ms"))
    record["nodes_expanded"] = float(statistics.median(column("nodes_expanded")))
    record["nodes_expanded_max"] = int(max(column("nodes_expanded")))
    record["node_evaluations"] = float(statistics.median(column("node_evaluations")))
    record["statuses"] = {s: column("status").count(s) for s in sorted(set(column("status")))}
    record["max_pruned_mass"] = float(max(column("pruned_mass")))
    record["recognize_ms"] = float(statistics.median(recognize_ms))
    record.update(status="ok", repeats=len(runs))
    return record


def fit_intent_model(base: ScenarioConfig, demos_per_maneuver: int = DEFAULT_DEMOS_PER_MANEUVER):
    """The PFT recognizer of ``base`` from freshly generated demonstrations (experiment.demo_seed)."""
    demos = generate_demonstrations(base, base.experiment.demo_seed, demos_per_maneuver)
    return intent_model(base, fit_library(base, demos))


def run_profile(agents=(1, 2, 3, 4, 5), horizons=(1, 2, 3, 4), repeats: int = 10, budget_s: float = 60.0,
                out_dir=None, *, config=DEFAULT_CONFIG, planner: str = "rao_star",
                demos_per_maneuver: int = DEFAULT_DEMOS_PER_MANEUVER, max_nodes: int = DEFAULT_MAX_NODES,
                distribution: str = "recognized", log=print) -> list[dict]:
    """Profile every (agents, horizon) cell; write ``planning_time.json`` and ``.png`` to out_dir.

    Returns the records (``profile_cell``), in (agents, horizon) order. ``config`` is a
    lane-change TOML path or ``ScenarioConfig``; ``distribution`` the agents' belief
    (``planning_case``); ``log`` receives one line per cell (None: quiet).
    """
    if planner not in SOLVERS:
        raise ValueError(f"planner must be one of {SOLVERS}, got {planner!r}")
    if repeats < 1 or budget_s <= 0:
        raise ValueError(f"repeats must be >= 1 and budget_s > 0, got {repeats}, {budget_s}")
    base = config if isinstance(config, ScenarioConfig) else load_config(config)
    model = fit_intent_model(base, demos_per_maneuver)
    records = []
    for n in agents:
        # The world and its states depend on the agents only; each horizon compiles its own
        # recognizer (prediction horizon) and table builder.
        scenario = Scenario(profile_config(base, n, 1))
        states = representative_states(scenario, repeats)
        for horizon in horizons:
            case = planning_case(profile_config(base, n, horizon), model, scenario, distribution)
            record = profile_cell(case, states, budget_s, solver=planner, max_nodes=max_nodes)
            record["budget_s"] = budget_s
            record["machine"] = machine()
            records.append(record)
            if log is not None:
                log(_describe(record))
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "planning_time.json").write_text(json.dumps(records, indent=2))
        plot_profile(records, out / "planning_time.png")
    return records


def _describe(r: dict) -> str:
    head = f"agents {r['agents']} H {r['horizon']} {r['planner']}: "
    if r["status"] != "ok":
        return head + f"over budget ({r['reason']})"
    return head + (f"median {r['median_ms']:.1f} ms (p95 {r['p95_ms']:.1f}; tables {r['risk_table_ms']:.1f}, "
                   f"search {r['search_ms']:.1f}), {r['nodes_expanded']:.0f} nodes expanded, "
                   f"compile {r['compile_s']:.1f} s, searches {r['statuses']}")


def plot_profile(records: list[dict], path) -> None:
    """Log-scale median plan time against horizon, one line per number of agents (p95 as
    whiskers), over-budget cells as open triangles at the budget, the paper's Fig. 7 dotted,
    and the 200 ms period of a 5 Hz loop dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.0, 4.8))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    counts = sorted({r["agents"] for r in records} | set(PAPER_MS))
    color = {n: colors[k % len(colors)] for k, n in enumerate(counts)}
    over_label = True
    for n in sorted({r["agents"] for r in records}):
        rows = sorted((r for r in records if r["agents"] == n), key=lambda r: r["horizon"])
        ok = [r for r in rows if r["status"] == "ok"]
        if ok:
            h = [r["horizon"] for r in ok]
            med = np.array([r["median_ms"] for r in ok])
            p95 = np.array([r["p95_ms"] for r in ok])
            ax.errorbar(h, med, yerr=[np.zeros_like(med), p95 - med], color=color[n], marker="o", capsize=3,
                        label=f"{n} agent{'s' * (n > 1)} (jaxrisk, median; bar: p95)")
        for r in rows:
            if r["status"] != "ok":
                ax.plot(r["horizon"], 1e3 * r["budget_s"], marker="^", mfc="none", color=color[n], ls="none",
                        label="over budget (drawn at the budget)" if over_label else None)
                over_label = False
    for n, times in PAPER_MS.items():
        ax.plot(range(1, len(times) + 1), times, ls=":", color=color[n], marker=".",
                label=f"{n} agent{'s' * (n > 1)} (paper, Fig. 7)")
    ax.axhline(CONTROL_LOOP_MS, ls="--", color="k", lw=1, label="200 ms (5 Hz loop)")
    ax.set_yscale("log")
    ax.set_xlabel("planning horizon H (decision steps)")
    ax.set_ylabel("planning time per step (ms)")
    horizons = sorted({r["horizon"] for r in records} | {1, 2, 3, 4})
    ax.set_xticks(horizons)
    first = next((r for r in records if r["status"] == "ok"), records[0] if records else None)
    if first is not None:
        ax.set_title(f"Lane change, {first['distribution']} maneuvers: risk tables + {first['planner']} per plan\n"
                     f"({first['samples']} MC samples, \u03b5 = {first['epsilon']:g}, "
                     f"\u0394 = {first['risk_bound']:g}, {first['decision_clocks']} clocks per step)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def _cmd_profile(args) -> int:
    run_profile(args.agents, args.horizons, args.repeats, args.budget_s, args.out, config=args.config,
                planner=args.planner, demos_per_maneuver=args.demos_per_maneuver, max_nodes=args.max_nodes,
                distribution=args.distribution)
    print(f"wrote {Path(args.out) / 'planning_time.json'} and {Path(args.out) / 'planning_time.png'}")
    return 0


def add_profile_command(subparsers) -> argparse.ArgumentParser:
    """Register ``jaxrisk profile`` on an ``argparse`` subparsers object; returns its parser."""
    s = subparsers.add_parser("profile", help="planning time against horizon and number of agents (Fig. 7)")
    s.add_argument("--agents", type=argtypes.positive_ints, default=(1, 2, 3, 4, 5), help="comma-separated (default 1,2,3,4,5)")
    s.add_argument("--horizons", type=argtypes.positive_ints, default=(1, 2, 3, 4), help="comma-separated (default 1,2,3,4)")
    s.add_argument("--repeats", type=argtypes.positive_int, default=10, help="representative states per cell (default 10)")
    s.add_argument("--budget-s", type=argtypes.positive_float, default=60.0, help="per-cell budget for the first plan (default 60)")
    s.add_argument("--out", required=True, help="directory for planning_time.json and planning_time.png")
    s.add_argument("--config", default=str(DEFAULT_CONFIG), help="lane-change TOML (default configs/lane_change.toml)")
    s.add_argument("--planner", choices=SOLVERS, default="rao_star")
    s.add_argument("--distribution", choices=DISTRIBUTIONS, default="recognized",
                   help="agents' belief: the recognizer's, or uniform over maneuvers (worst case for the search)")
    s.add_argument("--demos-per-maneuver", type=argtypes.positive_int, default=DEFAULT_DEMOS_PER_MANEUVER)
    s.add_argument("--max-nodes", type=argtypes.positive_int, default=DEFAULT_MAX_NODES, help="search-node cap of one plan (memory)")
    s.set_defaults(func=_cmd_profile)
    return s
