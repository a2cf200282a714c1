"""Benchmark: compile time and median run time of one risk-table call (lane-change sizes).

n = 3 agents, M = 3 maneuvers, S = 32 branches, |A| = 3 ego actions, c = 12 control periods per
decision step, H in {1, 2, 3}, B in {1, 100} trials per call; B > 1 both as
``jax.vmap(risk_tables)`` ("vmap") and as ``risk_tables_batched`` (lax.map over trials, "map");
estimators ``--settings NAME:RESOLUTION ...`` (default Monte Carlo with K in {512, 1024} draws
and the polar quadrature with N in {16, 32} directions). Node generation (once per session under
common random numbers) is timed separately.

    .venv/bin/python -m benchmarks.risk_tables --json results/risk_tables.json
"""

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxrisk.intent.predict import Prediction
from jaxrisk.risk import polar
from jaxrisk.risk.tables import estimator_nodes, risk_tables, risk_tables_batched

N_AGENTS, N_MANEUVERS, N_BRANCHES, N_ACTIONS, STEPS_PER_DECISION = 3, 3, 32, 3, 12
CONTROL_PERIOD_S, SAFETY_DISTANCE_M, LANE_WIDTH_M = 0.2, 2.5, 3.5


def ego_paths(horizon, rng):
    """(A^H, H*c, 2): actions = (keep lane, change left, change right) at 12 m/s, per decision step."""
    periods = horizon * STEPS_PER_DECISION
    paths = np.zeros((N_ACTIONS**horizon, periods, 2), np.float32)
    for p in range(N_ACTIONS**horizon):
        actions = [(p // N_ACTIONS ** (horizon - 1 - i)) % N_ACTIONS for i in range(horizon)]
        lateral_rate = np.repeat([(0.0, 1.0, -1.0)[a] * LANE_WIDTH_M / (STEPS_PER_DECISION * CONTROL_PERIOD_S) for a in actions], STEPS_PER_DECISION)
        paths[p, :, 0] = 12.0 * CONTROL_PERIOD_S * np.arange(1, periods + 1)
        paths[p, :, 1] = np.cumsum(lateral_rate * CONTROL_PERIOD_S) + rng.normal(0, 1e-3)
    return paths


def prediction(horizon, rng):
    """Random but plausible branches: agents ahead/behind in both lanes, growing covariance."""
    h = horizon * STEPS_PER_DECISION
    t = CONTROL_PERIOD_S * np.arange(1, h + 1)
    shape = (N_AGENTS, N_BRANCHES)
    mean = np.zeros(shape + (h, 2), np.float32)
    mean[..., 0] = rng.uniform(-15, 25, shape + (1,)) + rng.uniform(8, 16, shape + (1,)) * t
    mean[..., 1] = rng.choice([0.0, LANE_WIDTH_M], shape + (1,)) + rng.normal(0, 0.5, shape + (1,)) * t
    chol = np.zeros(shape + (h, 2, 2), np.float32)
    chol[..., 0, 0] = 0.5 + 0.4 * t
    chol[..., 1, 0] = 0.05 * t
    chol[..., 1, 1] = 0.2 + 0.1 * t
    prob = rng.dirichlet(np.ones(N_BRANCHES), N_AGENTS).astype(np.float32)
    return Prediction(
        prob=jnp.asarray(prob),
        maneuver=jnp.asarray(rng.integers(0, N_MANEUVERS, shape + (h,)), jnp.int32),
        mean=jnp.asarray(mean),
        chol=jnp.asarray(chol),
        valid=jnp.ones(shape, bool),
        pruned_mass=jnp.zeros(N_AGENTS, jnp.float32),
    )


def timed(fn, repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - start)
    return first, statistics.median(runs), min(runs)


def setting(text):
    name, _, resolution = text.partition(":")
    return name, int(resolution)


def bench(horizon, estimator, num_samples, batch, mode, repeats):
    rng = np.random.default_rng(horizon * 1000 + batch)
    draws = estimator_nodes(estimator, jax.random.key(0), N_AGENTS, N_BRANCHES, num_samples)
    static = dict(num_maneuvers=N_MANEUVERS, decision_clocks=STEPS_PER_DECISION, horizon=horizon, estimator=estimator)
    mask = jnp.ones((batch, N_AGENTS), bool)
    egos = jnp.asarray(np.stack([ego_paths(horizon, rng) for _ in range(batch)]))
    preds = jax.tree.map(lambda *x: jnp.stack(x), *[prediction(horizon, rng) for _ in range(batch)])
    if batch == 1:
        fn = jax.jit(lambda e, p, m: risk_tables(e[0], jax.tree.map(lambda x: x[0], p), m[0], draws, SAFETY_DISTANCE_M, **static))
    elif mode == "vmap":
        fn = jax.jit(jax.vmap(lambda e, p, m: risk_tables(e, p, m, draws, SAFETY_DISTANCE_M, **static)))
    else:
        fn = jax.jit(lambda e, p, m: risk_tables_batched(e, p, m, draws, SAFETY_DISTANCE_M, **static))
    start = time.perf_counter()
    compiled = fn.lower(egos, preds, mask).compile()
    compile_s = time.perf_counter() - start
    _, run_s, best_s = timed(lambda: compiled(egos, preds, mask), repeats)
    return dict(
        horizon=horizon, estimator=estimator, num_samples=num_samples, batch=batch, mode=mode, repeats=repeats, compile_s=compile_s,
        run_ms=1e3 * run_s, run_ms_min=1e3 * best_s, run_ms_per_trial=1e3 * run_s / batch,
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write results to this path")
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--horizons", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--settings", type=setting, nargs="+",
                        default=[("montecarlo", 512), ("montecarlo", 1024), ("polar", 16), ("polar", 32)],
                        help="estimator:resolution (K draws for montecarlo, N directions for polar)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 100])
    parser.add_argument("--hull-steps", type=int, default=None,
                        help="polar.HULL_STEPS for this run (default: the module's)")
    args = parser.parse_args()
    if args.hull_steps:
        polar.HULL_STEPS = args.hull_steps  # before anything is traced
    machine = dict(hull_steps=polar.HULL_STEPS, processor=platform.processor() or platform.machine(), cpu_count=os.cpu_count(), backend=jax.default_backend(), jax=jax.__version__)
    machine["load_avg_1min_at_start"] = os.getloadavg()[0]
    print(f"machine: {machine}  (timings are inflated when other processes share the cores)")
    rows = []
    for estimator, num_samples in args.settings:
        first, run, _ = timed(lambda: estimator_nodes(estimator, jax.random.key(0), N_AGENTS, N_BRANCHES, num_samples), args.repeats)
        rows.append(dict(kind="draws", estimator=estimator, num_samples=num_samples, first_call_s=first, run_ms=1e3 * run))
        print(f"nodes {estimator:10s} {num_samples:5d}: first call {first:.2f} s, run {1e3 * run:.2f} ms (once per session)")
    for horizon in args.horizons:
        for estimator, num_samples in args.settings:
            for batch, mode in [(b, m) for b in args.batches for m in (["single"] if b == 1 else ["vmap", "map"])]:
                # Large batches at long horizons take seconds per call: fewer repeats keep the run short.
                repeats = args.repeats if batch * N_ACTIONS**horizon <= 300 else max(3, args.repeats // 5)
                row = bench(horizon, estimator, num_samples, batch, mode, repeats)
                rows.append(dict(kind="table", **row))
                print(
                    f"H={horizon} {estimator:10s} {num_samples:5d} B={batch:4d} {mode:6s}: compile {row['compile_s']:.2f} s, "
                    f"run median {row['run_ms']:.2f} ms (min {row['run_ms_min']:.2f}; {row['run_ms_per_trial']:.2f} ms/trial)"
                )
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(dict(machine=machine, sizes=dict(agents=N_AGENTS, maneuvers=N_MANEUVERS, branches=N_BRANCHES, actions=N_ACTIONS, decision_clocks=STEPS_PER_DECISION), results=rows), f, indent=2)


if __name__ == "__main__":
    main()
