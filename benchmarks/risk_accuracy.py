"""Benchmark: accuracy and cost of the risk estimators against a high-accuracy reference.

Quantity: the near-collision probability of one agent branch over one window (the union over its
control periods that the risk tables difference into alpha and beta), P(z in union_t E_t).

Cases (fixed seeds, so the set is the same on every run):
  * real lane-change branches: the PFT recognizer fitted on the lane-change demonstrations
    (``profile.fit_intent_model``), states of trials reset with seeds 0..R-1 and driven 4..58
    control periods with the ego's actions drawn at random, every valid predicted branch of
    every agent against every distinct ego action prefix at both decision steps of H = 2
    (windows of 12 and 24 control periods, ``configs/lane_change.toml``). Zero-risk windows
    (reference < 1e-9) are kept only up to ``--zeros``;
  * synthetic crossings (random relative motion and growing, rotating covariance over 12 or
    24 steps), drawn until each risk band [0.5, 2] x {1e-4, 1e-3, 1e-2} and (2e-2, 1) holds
    ``--per-band`` cases.
Reference: the same integral in float64 with the exact union of the intervals along each ray
(sorted and merged) and 8192 directions (midpoint rule); its own error is checked against the
4096-direction rule, and on a subset against 2^20-draw Monte Carlo and (single steps) scipy's
non-central chi-square.
Estimators: Monte Carlo with the tables' own draws (K = 512 unless ``--samples``) and the polar
quadrature (``jaxrisk.risk.polar``) at N directions; for the latter also the exact-union rule at
the same directions, which isolates the cost of the radial hull from the angular error.
Reported per estimator: RMSE and worst absolute error over all cases; per risk band RMSE, worst
absolute and worst relative error; how often the estimator's own error estimate (binomial SE
for Monte Carlo, ``polar``'s for the quadrature) covers the true error; and the median time of
one lane-change risk table (3 agents x 16 branches, 9 ego sequences, H = 2, c = 12) over the real
states (compile apart, estimators interleaved state by state).

    .venv/bin/python -m benchmarks.risk_accuracy --json results/risk_accuracy.json
"""

import argparse
import dataclasses
import functools
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxrisk.config import load_config, replace
from jaxrisk.planner import profile
from jaxrisk.risk import montecarlo, polar
from jaxrisk.world.scenario import Scenario

ROOT = Path(__file__).resolve().parents[1]
BANDS = {"1e-4": (0.5e-4, 2e-4), "1e-3": (0.5e-3, 2e-3), "1e-2": (0.5e-2, 2e-2), ">2e-2": (2e-2, 1.0)}
REF_DIRECTIONS = 8192
DECISION_CLOCKS = 12  # configs/lane_change.toml planner.decision_clocks


# ------------------------------------------------------------------ reference (float64, exact union)


def ray_union_measure(ego, mean, chol, radius, directions):
    """Per direction, the Rayleigh measure of the union of the T intervals (exact merge); (N,)."""
    off = np.asarray(mean, np.float64) - np.asarray(ego, np.float64)  # (T, 2)
    b = np.einsum("tij,nj->nti", np.asarray(chol, np.float64), directions)  # (N, T, 2)
    qa = np.sum(b * b, axis=-1)
    qb = np.einsum("nti,ti->nt", b, off)
    qc = np.sum(off * off, axis=-1)[None] - radius**2
    disc = qb * qb - qa * qc
    root = np.sqrt(np.maximum(disc, 0.0))
    lo = np.maximum((-qb - root) / qa, 0.0)
    hi = (-qb + root) / qa
    ok = (disc > 0) & (hi > lo)
    lo, hi = np.where(ok, lo, np.inf), np.where(ok, hi, np.inf)
    order = np.argsort(lo, axis=1)
    lo, hi = np.take_along_axis(lo, order, 1), np.take_along_axis(hi, order, 1)
    reach = np.maximum.accumulate(np.concatenate([np.zeros((len(lo), 1)), hi[:, :-1]], axis=1), axis=1)
    start = np.maximum(lo, reach)
    tail = lambda r: np.exp(-0.5 * np.where(np.isfinite(r), r, np.inf) ** 2)
    return np.sum(np.where(hi > start, tail(start) - tail(hi), 0.0), axis=1)


def midpoint_directions(n, shift=0.5):
    theta = 2 * np.pi * (np.arange(n) + shift) / n
    return np.stack([np.cos(theta), np.sin(theta)], axis=1)


def reference(ego, mean, chol, radius, n=REF_DIRECTIONS):
    return float(np.mean(ray_union_measure(ego, mean, chol, radius, midpoint_directions(n))))


def brute_force_mc(ego, mean, chol, radius, key, num=1 << 20):
    z = np.random.default_rng(key).standard_normal((num, 2))
    hit = np.zeros(num, bool)
    for e, m, L in zip(np.asarray(ego, np.float64), np.asarray(mean, np.float64), np.asarray(chol, np.float64)):
        x = m - e + z @ L.T
        hit |= np.einsum("ki,ki->k", x, x) < radius**2
    return float(hit.mean())


# ------------------------------------------------------------------ cases


def real_cases(cfg, model, num_states, max_zeros, seed=0):
    """Windows of real predicted branches against the ego's prefixes (module docstring)."""
    sc = Scenario(cfg)
    case = profile.planning_case(cfg, model, sc)
    horizon, clocks = cfg.planner.horizon, cfg.planner.decision_clocks
    num_actions = len(sc.actions)
    seqs = jnp.asarray(np.array(np.meshgrid(*[np.arange(num_actions)] * horizon, indexing="ij")).reshape(horizon, -1).T)
    rollout = jax.jit(jax.vmap(lambda st, q: sc.ego_rollout(st, q, clocks)[0], in_axes=(None, 0)))
    reset, step = jax.jit(sc.reset), jax.jit(sc.step)
    dense = jax.jit(jax.vmap(lambda b: b.dense(case.futures)))
    rng = np.random.default_rng(seed)
    radius = cfg.world.safety_distance_m
    cases, zeros, states = [], 0, []
    for i in range(num_states):
        state = reset(jax.random.key(1000 + i))
        for _ in range(4 + 6 * (i % 10)):
            state = step(state, int(rng.choice(num_actions, p=[0.6, 0.2, 0.2])))
        if bool(state.done):
            continue
        branches = case.predict(state.history[1:])
        pred = jax.device_get(dense(branches))
        paths = np.asarray(rollout(state, seqs))  # (P, H*c, 2)
        states.append((state, branches))
        for j in range(pred.prob.shape[0]):
            for s in np.flatnonzero(np.asarray(pred.valid[j])):
                for d in range(horizon):
                    stride = num_actions ** (horizon - 1 - d)
                    for p in range(0, len(paths), stride):
                        t = (d + 1) * clocks
                        item = dict(kind="real", ego=paths[p, :t], mean=np.asarray(pred.mean[j, s, :t]),
                                    chol=np.asarray(pred.chol[j, s, :t]), radius=radius, agent=j, branch=int(s))
                        gap = np.linalg.norm(item["mean"] - item["ego"], axis=-1) - radius
                        reach = np.sqrt(np.sum(item["chol"] ** 2, axis=(-2, -1))) * 8.0
                        # No point within 8 sigma of the mean gets near: P < 1e-14, recorded as 0.
                        item["ref"] = 0.0 if np.all(gap > reach) else reference(item["ego"], item["mean"], item["chol"], radius)
                        if item["ref"] < 1e-9:
                            if zeros >= max_zeros:
                                continue
                            zeros += 1
                        cases.append(item)
    return cases, states


def synthetic_case(rng, steps):
    t = np.arange(steps, dtype=np.float64)
    speed = rng.uniform(0.5, 3.0)
    ego = np.stack([speed * t, np.zeros(steps)], axis=1)
    rel = rng.uniform(-3.0, 3.0, 2)
    start = rng.uniform(-15, 15, 2)
    mean = ego + start + rel * t[:, None]
    chol = np.zeros((steps, 2, 2))
    chol[:, 0, 0] = rng.uniform(0.3, 1.5) + rng.uniform(0.0, 0.15) * t
    chol[:, 1, 0] = rng.uniform(-0.5, 0.5) * np.sin(rng.uniform(0, 1) * t)
    chol[:, 1, 1] = rng.uniform(0.15, 0.8) + rng.uniform(0.0, 0.08) * t
    return dict(kind="synthetic", ego=ego, mean=mean, chol=chol, radius=float(rng.uniform(1.5, 3.5)))


def synthetic_cases(per_band, seed=1, max_draws=200_000):
    rng = np.random.default_rng(seed)
    counts = dict.fromkeys(BANDS, 0)
    cases = []
    for _ in range(max_draws):
        if min(counts.values()) >= per_band:
            break
        item = synthetic_case(rng, int(rng.choice([12, 24])))
        # Cheap screen with a coarse exact rule before the fine reference.
        coarse = float(np.mean(ray_union_measure(item["ego"], item["mean"], item["chol"], item["radius"], midpoint_directions(256))))
        band = next((k for k, (lo, hi) in BANDS.items() if 0.8 * lo <= coarse <= 1.25 * hi), None)
        if band is None or counts[band] >= per_band:
            continue
        item["ref"] = reference(item["ego"], item["mean"], item["chol"], item["radius"])
        band = next((k for k, (lo, hi) in BANDS.items() if lo <= item["ref"] <= hi), None)
        if band is None or counts[band] >= per_band:
            continue
        counts[band] += 1
        cases.append(item)
    return cases


# ------------------------------------------------------------------ estimators on the cases


def nodes_for(case, index, estimator, resolution, real_nodes):
    if case["kind"] == "real":
        return real_nodes[(estimator, resolution)][case["agent"], case["branch"]]
    key = jax.random.fold_in(jax.random.key(7), index)
    if estimator == "montecarlo":
        return montecarlo.standard_normal_draws(key, resolution)
    return polar.ray_directions(key, resolution)


def evaluate(cases, estimator, resolution, real_nodes):
    # The polar hulls restart at every decision step (c = 12), as in the risk tables.
    fn = montecarlo.branch_risk if estimator == "montecarlo" else functools.partial(polar.branch_risk, decision_clocks=DECISION_CLOCKS)
    kernel = jax.jit(jax.vmap(fn, in_axes=(0, 0, 0, 0, 0)))
    est, err = np.zeros(len(cases)), np.zeros(len(cases))
    by_len = {}
    for i, c in enumerate(cases):
        by_len.setdefault(len(c["ego"]), []).append(i)
    for idx in by_len.values():
        stack = lambda k: jnp.asarray(np.stack([cases[i][k] for i in idx]), jnp.float32)
        nodes = jnp.stack([nodes_for(cases[i], i, estimator, resolution, real_nodes) for i in idx])
        radius = jnp.asarray([cases[i]["radius"] for i in idx], jnp.float32)
        r, e = kernel(stack("ego"), stack("mean"), stack("chol"), nodes, radius)
        est[idx], err[idx] = np.asarray(r), np.asarray(e)
    return est, err


def exact_union_same_directions(cases, resolution, real_nodes):
    out = np.zeros(len(cases))
    for i, c in enumerate(cases):
        u = np.asarray(nodes_for(c, i, "polar", resolution, real_nodes), np.float64)
        out[i] = np.mean(ray_union_measure(c["ego"], c["mean"], c["chol"], c["radius"], u))
    return out


def summarise(est, ref, err_estimate, covered_factor=1.0):
    diff = est - ref
    row = dict(rmse=float(np.sqrt(np.mean(diff**2))), worst_abs=float(np.max(np.abs(diff))),
               mean_signed=float(np.mean(diff)))
    if err_estimate is not None:
        row["error_estimate_covers"] = float(np.mean(np.abs(diff) <= covered_factor * err_estimate + 1e-12))
    for name, (lo, hi) in BANDS.items():
        m = (ref >= lo) & (ref <= hi)
        if m.any():
            row[name] = dict(count=int(m.sum()), rmse=float(np.sqrt(np.mean(diff[m] ** 2))),
                             worst_abs=float(np.max(np.abs(diff[m]))), worst_rel=float(np.max(np.abs(diff[m]) / ref[m])))
    zero = ref < 1e-9
    row["zero_ref"] = dict(count=int(zero.sum()), worst_abs=float(np.max(np.abs(diff[zero]))) if zero.any() else 0.0)
    return row


# ------------------------------------------------------------------ risk-table timing


def table_timings(base, model, states, settings, repeats):
    builds = {}
    for estimator, resolution in settings:
        cfg = replace(base, risk=dataclasses.replace(base.risk, estimator=estimator, samples=resolution if estimator == "montecarlo" else base.risk.samples,
                                                      directions=resolution if estimator == "polar" else base.risk.directions))
        case = profile.planning_case(cfg, model)
        t0 = time.perf_counter()
        jax.block_until_ready(case.build(states[0][0], states[0][1], case.draws))
        builds[(estimator, resolution)] = (case, time.perf_counter() - t0)
    runs = {k: [] for k in builds}
    for _ in range(repeats):
        for state, pred in states:
            for k, (case, _) in builds.items():
                t0 = time.perf_counter()
                jax.block_until_ready(case.build(state, pred, case.draws))
                runs[k].append(time.perf_counter() - t0)
    return {f"{e}:{r}": dict(compile_and_first_s=builds[(e, r)][1], median_ms=1e3 * statistics.median(runs[(e, r)]),
                             p90_ms=1e3 * float(np.percentile(runs[(e, r)], 90)), calls=len(runs[(e, r)]))
            for e, r in builds}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None)
    ap.add_argument("--states", type=int, default=40, help="real lane-change states (default 40)")
    ap.add_argument("--zeros", type=int, default=100, help="zero-risk real windows kept (default 100)")
    ap.add_argument("--per-band", type=int, default=150, help="synthetic cases per risk band (default 150)")
    ap.add_argument("--samples", type=int, nargs="+", default=[512])
    ap.add_argument("--directions", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--crosscheck", type=int, default=24, help="cases checked against 2^20-draw Monte Carlo")
    ap.add_argument("--timing-repeats", type=int, default=3)
    ap.add_argument("--hull-steps", type=int, default=None,
                        help="polar.HULL_STEPS for this run (default: the module's)")
    args = ap.parse_args()
    if args.hull_steps:
        polar.HULL_STEPS = args.hull_steps  # before anything is traced
    machine = dict(hull_steps=polar.HULL_STEPS, processor=platform.processor() or platform.machine(), cpu_count=os.cpu_count(),
                   backend=jax.default_backend(), jax=jax.__version__, load_avg_1min_at_start=os.getloadavg()[0])
    print(f"machine: {machine}")
    base = load_config(ROOT / "configs" / "lane_change.toml")
    t0 = time.perf_counter()
    model = profile.fit_intent_model(base)
    real, states = real_cases(base, model, args.states, args.zeros)
    synth = synthetic_cases(args.per_band)
    cases = real + synth
    ref = np.array([c["ref"] for c in cases])
    print(f"{len(cases)} cases ({len(real)} real windows from {len(states)} states, {len(synth)} synthetic) "
          f"in {time.perf_counter() - t0:.0f} s")

    # Reference checks: 8192 vs 4096 directions on all; 2^20-draw MC on a subset; ncx2 on single steps.
    coarse = np.array([reference(c["ego"], c["mean"], c["chol"], c["radius"], REF_DIRECTIONS // 2) for c in cases])
    checks = dict(ref_vs_half_max_abs=float(np.max(np.abs(coarse - ref))),
                  ref_vs_half_max_rel_nonzero=float(np.max(np.abs(coarse - ref)[ref > 1e-6] / ref[ref > 1e-6])))
    pick = np.random.default_rng(3).choice(np.flatnonzero(ref > 1e-5), min(args.crosscheck, int(np.sum(ref > 1e-5))), replace=False)
    z_scores = []
    for i in pick:
        c = cases[i]
        mc = brute_force_mc(c["ego"], c["mean"], c["chol"], c["radius"], int(i))
        z_scores.append((mc - ref[i]) / np.sqrt(ref[i] * (1 - ref[i]) / (1 << 20)))
    checks["mc_2^20_cases"] = len(pick)
    checks["mc_2^20_max_abs_z"] = float(np.max(np.abs(z_scores))) if z_scores else None
    from scipy.stats import ncx2
    ncx = []
    for sep in (0.0, 2.0, 4.0, 6.0, 8.0):
        sigma, radius = 1.3, 2.5
        exact = ncx2.cdf(radius**2 / sigma**2, 2, sep**2 / sigma**2)
        ncx.append(abs(reference([[sep, 0.0]], [[0.0, 0.0]], [sigma * np.eye(2)], radius) - exact) / exact)
    checks["ncx2_max_rel"] = float(max(ncx))
    print(f"reference checks: {checks}")

    real_nodes = {}
    n_agents, n_branches = states[0][1].prob.shape
    for k in args.samples:
        real_nodes[("montecarlo", k)] = np.asarray(montecarlo.agent_branch_draws(jax.random.key(base.risk.seed), n_agents, n_branches, k))
    for n in args.directions:
        real_nodes[("polar", n)] = np.asarray(polar.agent_branch_directions(jax.random.key(base.risk.seed), n_agents, n_branches, n))

    results = {}
    kinds = np.array([c["kind"] for c in cases])
    for k in args.samples:
        est, se = evaluate(cases, "montecarlo", k, real_nodes)
        results[f"montecarlo:{k}"] = dict(all=summarise(est, ref, 2 * np.maximum(se, 1.0 / k)),
                                          real=summarise(est[kinds == "real"], ref[kinds == "real"], None),
                                          evaluations_per_step=k)
    for n in args.directions:
        est, err = evaluate(cases, "polar", n, real_nodes)
        exact = exact_union_same_directions(cases, n, real_nodes)
        results[f"polar:{n}"] = dict(all=summarise(est, ref, err), real=summarise(est[kinds == "real"], ref[kinds == "real"], None),
                                     hull_excess=dict(max_abs=float(np.max(est - exact)), min=float(np.min(est - exact)),
                                                      max_rel=float(np.max((est - exact)[exact > 1e-9] / exact[exact > 1e-9]))),
                                     exact_union_same_directions=summarise(exact, ref, None), evaluations_per_step=n)
    settings = [("montecarlo", k) for k in args.samples] + [("polar", n) for n in args.directions]
    timings = table_timings(base, model, states, settings, args.timing_repeats)

    bands = list(BANDS)
    print(f"\n{len(cases)} cases; per band: " + ", ".join(f"{b}: {int(np.sum((ref >= BANDS[b][0]) & (ref <= BANDS[b][1])))}" for b in bands)
          + f", zero: {int(np.sum(ref < 1e-9))}")
    header = "| estimator | RMSE | worst abs | " + " | ".join(f"{b} worst rel (RMSE)" for b in bands) + " | err. est. covers | table ms |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    for name, row in results.items():
        a = row["all"]
        cells = [f"{a[b]['worst_rel']:.2f} ({a[b]['rmse']:.1e})" if b in a else "-" for b in bands]
        print(f"| {name} | {a['rmse']:.2e} | {a['worst_abs']:.2e} | " + " | ".join(cells)
              + f" | {a.get('error_estimate_covers', float('nan')):.3f} | {timings[name]['median_ms']:.2f} |")
    for name, row in results.items():
        if "hull_excess" in row:
            print(f"{name}: hull over exact union at the same directions: max {row['hull_excess']['max_abs']:.2e} "
                  f"(rel {row['hull_excess']['max_rel']:.3f}); exact-union RMSE {row['exact_union_same_directions']['rmse']:.2e}")
        print(f"{name}: real windows only RMSE {row['real']['rmse']:.2e}, worst {row['real']['worst_abs']:.2e}")
    print("timings:", json.dumps(timings))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(dict(machine=machine, cases=dict(total=len(cases), real=len(real), synthetic=len(synth),
                                                                               states=len(states)),
                                                   reference_checks=checks, results=results, table_timings=timings), indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
