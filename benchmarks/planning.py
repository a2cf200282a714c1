"""Benchmark: one lane-change plan with 3 agents at H = 2 and H = 3 (risk tables + RAO*).

A plan is what the closed loop does per control period after recognition: the jitted planning
tables (ego rollouts + Monte Carlo risk tables, warm), one ``jax.device_get`` into a
``VehicleProblem``, and ``rao_star`` (``jaxrisk.experiments.profile.plan_timed``). States are
``profile.representative_states`` (trials reset with seeds 0..R-1, advanced 2..11 control
periods), each agent's belief its recognized distribution over the three lane maneuvers,
epsilon = intent.epsilon of configs/lane_change.toml. Compile time (first recognizer and table
builder call) is reported apart; run times are medians and 95th percentiles over the states.
``--distribution uniform`` gives every agent all three maneuvers (the search's worst case).

    .venv/bin/python benchmarks/planning.py --json results/planning.json
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

from jaxrisk.config import load_config  # noqa: E402
from jaxrisk.experiments import profile  # noqa: E402
from jaxrisk.world.scenario import Scenario  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TARGET_MS = {2: 20.0, 3: 200.0}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None)
    ap.add_argument("--states", type=int, default=30, help="representative states (default 30)")
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--horizons", default="2,3")
    ap.add_argument("--distribution", choices=profile.DISTRIBUTIONS, default="recognized")
    args = ap.parse_args()
    base = load_config(ROOT / "configs" / "lane_change.toml")
    out = {"machine": machine(), "agents": args.agents, "states": args.states, "distribution": args.distribution,
           "samples": base.risk.samples, "max_branches": base.intent.max_branches, "epsilon": base.intent.epsilon,
           "risk_bound": base.planner.risk_bound, "horizons": {}}
    print(out["machine"])
    t0 = time.perf_counter()
    model = profile.fit_intent_model(base)
    print(f"intent model from demonstrations: {time.perf_counter() - t0:.1f} s")
    scenario = Scenario(profile.profile_config(base, args.agents, 1))
    states = profile.representative_states(scenario, args.states)
    for horizon in (int(h) for h in args.horizons.split(",")):
        cfg = profile.profile_config(base, args.agents, horizon)
        case = profile.planning_case(cfg, profile.at_horizon(base, model, cfg), scenario, args.distribution)
        t0 = time.perf_counter()
        jax.block_until_ready(case.build(states[0], case.predict(states[0].history[1:]), case.draws))
        compile_s = time.perf_counter() - t0
        preds = [jax.block_until_ready(case.predict(s.history[1:])) for s in states]
        runs = [profile.plan_timed(case, s, p) for s, p in zip(states, preds)]
        row = {"compile_s": compile_s}
        for key in ("risk_table_ms", "host_tables_ms", "search_ms", "total_ms"):
            values = [getattr(r, key) for r in runs]
            row[key] = {"median": statistics.median(values), "p95": float(np.percentile(values, 95)),
                        "max": max(values)}
        nodes = [r.nodes_expanded for r in runs]
        row["nodes_expanded"] = {"median": statistics.median(nodes), "max": max(nodes)}
        row["statuses"] = {s: sum(r.status == s for r in runs) for s in sorted({r.status for r in runs})}
        row["target_total_median_ms"] = TARGET_MS.get(horizon)
        out["horizons"][str(horizon)] = row
        t = row["total_ms"]
        print(f"n={args.agents} H={horizon}: compile {compile_s:.1f} s | total median {t['median']:.2f} ms, "
              f"p95 {t['p95']:.2f} ms (tables {row['risk_table_ms']['median']:.2f}, host "
              f"{row['host_tables_ms']['median']:.2f}, search {row['search_ms']['median']:.2f} ms) | nodes "
              f"expanded median {row['nodes_expanded']['median']}, max {row['nodes_expanded']['max']} | "
              f"{row['statuses']}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
