"""Where a closed-loop step's time goes: B trials of one planner, stage by stage, serially.

The loop of ``jaxrisk.experiments.loop`` overlaps its stages (risk tables in threads, search
in worker processes); here every stage runs alone in this process and is timed with
``block_until_ready``, so the shares add up: recognition (filter + predict every agent), ego
rollouts, risk tables (without the rollouts they include), transfer of the tables to the host,
the host-side search, the world step, and the bookkeeping between them. A first pass over
the same trials compiles every shape and is not timed.
    python benchmarks/step_profile.py [--config configs/lane_change.toml] [--planner ours]
        [--trials 256] [--json PATH]
"""

import argparse
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from common import machine, write_json
from jaxrisk.config import load_config
from jaxrisk.experiments.loop import ClosedLoop, table_pieces
from jaxrisk.experiments.planners import PlannerSpec, solve_piece
from jaxrisk.experiments.sweep import trial_keys
from jaxrisk.intent.from_config import intent_model, library_for
from jaxrisk.planner.vehicle import action_sequences

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("recognize", "ego_rollouts", "risk_tables", "transfer", "search", "world_step", "bookkeeping")


def ego_rollouts(loop: ClosedLoop):
    """Jitted ``(states, rows) -> paths``: the ego rollouts the risk-table kernel does first
    (``make_planning_tables(batched=True)``: vectorised over the piece's trials)."""
    seqs = jnp.asarray(action_sequences(len(loop.sc.actions), loop.H))
    one = lambda st: jax.vmap(lambda q: loop.sc.ego_rollout(st, q, loop.c))(seqs)
    return jax.jit(lambda states, rows: jax.vmap(one)(jax.tree.map(lambda x: x[rows], states)))


def run(loop: ClosedLoop, keys, rollouts):
    """One pass of B trials: (seconds per stage, live trial-steps)."""
    k, sc, job = loop.kernels, loop.sc, loop.search_job()
    spent, trial_steps = defaultdict(float), 0
    clock = time.perf_counter
    states = k.reset(keys)
    log_prior, hold = loop.initial_beliefs(keys.shape[0])
    for _ in range(sc.max_steps):
        start = clock()
        live = ~np.asarray(states.done)
        if not live.any():
            break
        trial_steps += int(live.sum())
        t0 = clock()
        seen = jax.block_until_ready(loop.perceive(states, log_prior, hold))
        spent["recognize"] += clock() - t0
        log_prior, hold = seen.log_post, seen.hold
        actions = np.array(k.fallback(states), np.int32)
        for rows, padded in table_pieces(np.flatnonzero(live)):
            idx = jnp.asarray(padded)
            t0 = clock()
            jax.block_until_ready(rollouts(states, idx))
            t1 = clock()
            tables = jax.block_until_ready(k.tables(states, seen.branches, idx, loop.draws, loop.futures))
            t2 = clock()
            tables = jax.device_get(tables)
            t3 = clock()
            found = solve_piece(tables, len(rows), job)
            t4 = clock()
            spent["ego_rollouts"] += t1 - t0
            spent["risk_tables"] += (t2 - t1) - (t1 - t0)
            spent["transfer"] += t3 - t2
            spent["search"] += t4 - t3
            for i, (ok, action, *_rest) in zip(rows, found):
                if ok:
                    actions[i] = action
        t0 = clock()
        states = jax.block_until_ready(k.step(states, jnp.asarray(actions)))
        np.asarray(k.positions(states))
        spent["world_step"] += clock() - t0
        spent["total"] += clock() - start
    staged = sum(spent[s] for s in STAGES if s != "bookkeeping")
    spent["bookkeeping"] = spent["total"] - staged
    return spent, trial_steps


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=str(ROOT / "configs" / "lane_change.toml"))
    ap.add_argument("--planner", default="ours")
    ap.add_argument("--risk-bound", type=float, default=0.001)
    ap.add_argument("--trials", type=int, default=256)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    loop = ClosedLoop(cfg, intent_model(cfg, library_for(cfg)), PlannerSpec(args.planner, args.risk_bound),
                      search_workers=0)
    keys = trial_keys(cfg.experiment.seed, 0, args.trials)
    rollouts = ego_rollouts(loop)
    t0 = time.perf_counter()
    run(loop, keys, rollouts)
    warmup_s = time.perf_counter() - t0
    spent, trial_steps = run(loop, keys, rollouts)
    total = spent["total"]
    out = {"config": cfg.name, "planner": args.planner, "risk_bound": args.risk_bound, "trials": args.trials,
           "trial_steps": trial_steps, "serial_total_s": total, "warmup_s": warmup_s,
           "serial_trial_steps_per_s": trial_steps / total, "stages": {}, "machine": machine()}
    print(f"{args.trials} trials of {args.planner!r} ({cfg.name}), {trial_steps} live trial-steps, every stage "
          f"serial in one process: {total:.1f} s ({trial_steps / total:.0f} trial-steps/s; warm-up pass "
          f"{warmup_s:.1f} s)")
    for s in STAGES:
        out["stages"][s] = {"s": spent[s], "us_per_trial_step": 1e6 * spent[s] / trial_steps,
                            "share": spent[s] / total}
        print(f"  {s:13s} {spent[s]:7.2f} s  {1e6 * spent[s] / trial_steps:8.1f} us/trial-step  "
              f"{100 * spent[s] / total:5.1f} %")
    print(f"machine: {out['machine']}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
