"""One batched intent-recognition step: window likelihood + mode filter + hybrid prediction.

B trials x 3 agents, three maneuvers with tubes of L = 56 clocks (synthetic demonstrations,
resampled), w = 10, S = 32 branches, h = 24 steps (4.8 s at 0.2 s). Reports the compile
time (first call) apart from the median run time over repeats, for several B, of the step
the closed loop runs (the prediction in index form, ``predict.Branches``) and, for
comparison, of the same step writing out every branch's means and Cholesky factors
(``predict.recognize``, what the evaluation reads), and of the closed loop's step with the
observed-speed and fitted-linear along-road models (``intent.longitudinal``; the same
demonstrations in the cruise frame, each model fitted on their windows) and with the traffic model
(the fitted-linear one plus the car-following law at its starting parameters, each agent among the
trial's two others: the law runs whether or not a vehicle is ahead, so its cost does not depend on
the parameters). ``--configs`` also times the closed
loop's own perception kernel (``ClosedLoop.perceive``: filter, mismatch scores and
response, prediction) on shipped scenarios, with their fitted tubes, on the windows of trials
driven 25 steps with the fallback action.

Each step is timed twice: on one device (XLA runs such a call on one core) and split over
``--host-devices`` N host CPU devices (default: the number of cores), the closed loop's own way
of spreading its kernels over devices (``experiments.sharding.trial_parallel``: each device runs
the one-device program on its share of the trials, so the outputs are the same, checked here).
    python benchmarks/intent_step.py [--json PATH] [--scheme window|recursive|paper]
        [--configs lane_change,left_turn] [--host-devices N]
"""

import argparse
import os
import time

# The CPU is split into host devices when JAX starts, so the flag is set before anything runs.
_pre = argparse.ArgumentParser(add_help=False)
_pre.add_argument("--host-devices", type=int, default=os.cpu_count() or 1)
HOST_DEVICES = max(1, _pre.parse_known_args()[0].host_devices)
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                           f" --xla_force_host_platform_device_count={HOST_DEVICES}").strip()

import jax  # noqa: E402
import jax.numpy as jnp
import numpy as np

from common import machine, time_call, write_json
from jaxrisk.config import load_config
from jaxrisk.experiments.loop import ClosedLoop
from jaxrisk.experiments.planners import PlannerSpec
from jaxrisk.experiments.sharding import trial_mesh, trial_parallel
from jaxrisk.experiments.sweep import trial_keys
from jaxrisk.intent import filter as flt
from jaxrisk.intent import longitudinal as lo
from jaxrisk.intent import predict as pr
from jaxrisk.intent import tubes
from jaxrisk.intent.from_config import intent_model, library_for
from jaxrisk.intent.windows import make_windows
from jaxrisk.world.demos import Demonstrations

AGENTS = 3
WINDOW = 10
HORIZON = 24
BRANCHES = 32
TUBE_LENGTH = 56
DRIVEN_STEPS = 25


def closed_loop_perceive(config: str, trials: int, repeats: int, devices) -> dict:
    """Compile and median run time of a scenario's closed-loop perception call for ``trials``,
    its trial axis split over ``devices``."""
    cfg = load_config(config)
    loop = ClosedLoop(cfg, intent_model(cfg, library_for(cfg)), PlannerSpec("ours", cfg.planner.risk_bound),
                      search_workers=0, devices=devices)
    k = loop.kernels
    states = k.reset(trial_keys(cfg.experiment.seed, 0, trials))
    log_prior, hold = loop.initial_beliefs(trials)
    perceive = lambda lp, h: loop.perceive(states, lp, h)
    first = None
    for _ in range(DRIVEN_STEPS):
        t0 = time.perf_counter()
        seen = jax.block_until_ready(perceive(log_prior, hold))
        first = time.perf_counter() - t0 if first is None else first
        log_prior, hold = seen.log_post, seen.hold
        states = k.step(states, jnp.asarray(np.asarray(k.fallback(states), np.int32)))
    _, median, _ = time_call(perceive, log_prior, hold, repeats=repeats)
    lib = loop.model.lib
    return {"compile_s": first, "median_ms": median * 1e3, "agents": loop.n, "maneuvers": lib.num_maneuvers,
            "tube_length": lib.max_length, "branches": cfg.intent.max_branches,
            "mismatch_response": cfg.mismatch.response if cfg.mismatch.enabled else "off"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--scheme", default="window", choices=flt.SCHEMES)
    ap.add_argument("--configs", default="", help="comma-separated shipped scenarios whose closed-loop "
                    "perception call is timed too (e.g. lane_change,left_turn)")
    ap.add_argument("--host-devices", type=int, default=HOST_DEVICES,
                    help="host CPU devices the split timings use (default: the number of cores)")
    args = ap.parse_args()
    devices = jax.local_devices()
    split = trial_parallel(trial_mesh(devices))

    pos, lens, man = tubes.synthetic_demonstrations(jax.random.PRNGKey(0), 30)
    lib = tubes.build_library(pos, lens, man, tubes.SYNTHETIC_MANEUVERS, 0.2,
                              tube_length=TUBE_LENGTH)
    successors = ["straight", "hold", "straight"]
    model = flt.make_intent_model(lib, WINDOW, successors=successors)
    cruise_lib = tubes.build_library(pos, lens, man, tubes.SYNTHETIC_MANEUVERS, 0.2,
                                     tube_length=TUBE_LENGTH, cruise_axis=(1.0, 0.0))
    demos = Demonstrations(positions=np.asarray(pos), lengths=np.asarray(lens), maneuver=np.asarray(man),
                           seeds=np.arange(len(lens)), maneuver_names=tubes.SYNTHETIC_MANEUVERS,
                           control_period=0.2)
    train = make_windows(demos, WINDOW, HORIZON)
    cruise_model = flt.make_intent_model(cruise_lib, WINDOW, successors=successors)
    fit = lambda gain: lo.fit_speed_model(cruise_lib, train.obs, train.future, train.label, train.future_mask,
                                          fit_gain=gain)

    def branches_of(m):
        def step(log_prior, window, traffic=None):
            log_post = flt.filter_step(m, log_prior, window, args.scheme).log_post
            return pr.predict_branches(m, log_post, window, horizon=HORIZON, max_branches=BRANCHES, traffic=traffic)
        return step

    follow = lo.car_following(cruise_lib, lane_width=3.5, vehicle_length=4.5, max_decel=7.0)
    traffic_step = branches_of(cruise_model.replace(speed=fit(True).replace(follow=follow)))
    others = np.array([[b for b in range(AGENTS) if b != a] for a in range(AGENTS)])

    def traffic_trial(log_prior, windows):
        """(A, M, L), (A, w, 2): every agent among the trial's other agents."""
        valid = jnp.ones(AGENTS - 1, bool)
        traffic = jax.vmap(lambda ws: lo.traffic_from_windows(cruise_lib, ws, valid))(windows[others])
        return jax.vmap(traffic_step)(log_prior, windows, traffic)

    dense = lambda p, w: pr.recognize(model, p, w, args.scheme, horizon=HORIZON, max_branches=BRANCHES)
    kernels = {name: jax.vmap(jax.vmap(f)) for name, f in (
        ("branches", branches_of(model)), ("dense", dense),
        ("observed_speed", branches_of(cruise_model.replace(speed=fit(False)))),
        ("fitted_linear", branches_of(cruise_model.replace(speed=fit(True)))))}
    kernels["traffic"] = jax.vmap(traffic_trial)
    steps = {name: jax.jit(f) for name, f in kernels.items()}
    split_steps = {name: jax.jit(split(f)) for name, f in kernels.items()}
    out = {"machine": machine(), "scheme": args.scheme, "window": WINDOW, "horizon": HORIZON,
           "branches": BRANCHES, "maneuvers": lib.num_maneuvers, "tube_length": TUBE_LENGTH,
           "agents": AGENTS, "host_devices": len(devices), "by_trials": {}}
    for trials in (1, 100, 1000):
        # Windows cut from held-out demonstrations at random clocks, one per agent.
        key = jax.random.PRNGKey(trials)
        test_pos, test_len, _ = tubes.synthetic_demonstrations(key, trials * AGENTS)
        k_pick, k_end = jax.random.split(key)
        pick = jax.random.choice(k_pick, test_pos.shape[0], (trials * AGENTS,), replace=False)
        end = jax.random.randint(k_end, (trials * AGENTS,), WINDOW, test_len[pick] + 1)
        idx = end[:, None] - WINDOW + jnp.arange(WINDOW)[None, :]
        windows = test_pos[pick[:, None], idx].reshape(trials, AGENTS, WINDOW, 2)
        prior = jnp.broadcast_to(flt.uniform_log_prior(lib), (trials, AGENTS) + lib.mask.shape)
        row = out["by_trials"][str(trials)] = {}
        for name, step in steps.items():
            first, median, _ = time_call(step, prior, windows, repeats=args.repeats)
            split_first, split_median, _ = time_call(split_steps[name], prior, windows, repeats=args.repeats)
            same = jax.tree.all(jax.tree.map(np.array_equal, step(prior, windows), split_steps[name](prior, windows)))
            if not same:
                raise AssertionError(f"{name}: the step split over {len(devices)} devices differs from one device's")
            row[name] = {"compile_s": first, "median_ms": median * 1e3,
                         "split_compile_s": split_first, "split_median_ms": split_median * 1e3}
            print(f"B={trials:5d} x {AGENTS} agents, {name:14s}: first call (compile + run) {first:.2f} s, "
                  f"median run {median * 1e3:.2f} ms; split over {len(devices)} devices {split_median * 1e3:.2f} ms")
    big = out["by_trials"]["1000"]
    out.update(compile_s=big["branches"]["compile_s"], median_ms=big["branches"]["median_ms"],
               split_median_ms=big["branches"]["split_median_ms"],
               dense_median_ms=big["dense"]["median_ms"],
               observed_speed_median_ms=big["observed_speed"]["median_ms"],
               fitted_linear_median_ms=big["fitted_linear"]["median_ms"],
               traffic_median_ms=big["traffic"]["median_ms"],
               traffic_split_median_ms=big["traffic"]["split_median_ms"], trials=1000)
    out["closed_loop"] = {}
    for config in filter(None, args.configs.split(",")):
        row = out["closed_loop"][config] = closed_loop_perceive(config, 1000, args.repeats, devices[:1])
        row["split_median_ms"] = closed_loop_perceive(config, 1000, args.repeats, devices)["median_ms"]
        print(f"B= 1000 x {row['agents']} agents, {config} closed-loop perceive (M = {row['maneuvers']}, "
              f"L = {row['tube_length']}, S = {row['branches']}, mismatch {row['mismatch_response']}): first call "
              f"{row['compile_s']:.2f} s, median run {row['median_ms']:.2f} ms; split over {len(devices)} "
              f"devices {row['split_median_ms']:.2f} ms")
    print(f"machine: {out['machine']}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
