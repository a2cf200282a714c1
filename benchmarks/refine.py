"""Tube refinement throughput: optimizer steps per second and training windows per second.

Problem: the three synthetic maneuvers of ``tubes.synthetic_demonstrations`` (30 per
maneuver), tubes resampled to L clocks, windows of w points with an h-step future cut every
2 steps; Adam, the full objective of ``jaxrisk.intent.refine`` (intent term + per-step future
mixture NLL, vmapped over the mini-batch, jitted with lax.scan over 20 steps). For each batch
size, the first ``refine`` call compiles (reported apart); the next ``--repeats`` calls reuse
the executable and give the steps/s, of which the median is reported. Validation passes are
not timed. With the GPS lane-change data present, the same for its 1 Hz problem
(L = 13, w = 4, h = 4).
    python benchmarks/refine.py [--json PATH] [--steps 100] [--repeats 3]
"""

import argparse
import statistics

import jax
import numpy as np

from common import machine, write_json
from jaxrisk.data import gps_lane_changes as gl
from jaxrisk.experiments import real_eval
from jaxrisk.intent import refine as rf
from jaxrisk.intent import windows as wn
from jaxrisk.intent import tubes
from jaxrisk.world.demos import Demonstrations

TUBE_LENGTH = 40
WINDOW = 10
HORIZON = 24
BATCHES = (32, 128, 512)
EVAL_EVERY = 20


def synthetic_problem():
    pos, lens, man = tubes.synthetic_demonstrations(jax.random.PRNGKey(0), 30)
    lib = tubes.build_library(pos, lens, man, tubes.SYNTHETIC_MANEUVERS, 0.2,
                              tube_length=TUBE_LENGTH)
    demos = Demonstrations(positions=np.asarray(pos), lengths=np.asarray(lens),
                              maneuver=np.asarray(man), seeds=np.arange(len(lens)),
                              maneuver_names=tubes.SYNTHETIC_MANEUVERS, control_period=0.2)
    train_idx, val_idx = wn.split_groups(np.arange(len(lens)), 0.2, 0)
    make = lambda idx: wn.make_windows(demos.subset(idx), WINDOW, HORIZON, 2)
    return lib, make(train_idx), make(val_idx), ["straight", "hold", "straight"]


def gps_problem():
    got = gl.load_windows(real_eval.DATA_ROOT, gl.TRAIN_TRIPS)
    lib = tubes.build_library_from(got.demos, cov_floor=real_eval.COV_FLOOR)
    train_idx, val_idx = wn.split_groups(real_eval._groups(got.meta), 0.2, 0)
    make = lambda idx: wn.make_windows(got.demos.subset(idx), real_eval.WINDOW,
                                       real_eval.HORIZON, 1)
    return lib, make(train_idx), make(val_idx), list(real_eval.SUCCESSORS)


def measure(name, problem, steps, repeats):
    lib, train, val, successors = problem
    rows = {}
    for batch in BATCHES:
        kw = dict(steps=steps, eval_every=EVAL_EVERY, patience=steps, batch_size=batch,
                  successors=successors, seed=0)
        _, first = rf.refine(lib, train, val, **kw)
        runs = [rf.refine(lib, train, val, **kw)[1] for _ in range(repeats)]
        sps = statistics.median(r.steps_per_s for r in runs)
        rows[str(first.batch_size)] = {"compile_s": first.compile_s, "steps_per_s": sps,
                                       "windows_per_s": sps * first.batch_size,
                                       "steps_per_s_runs": [r.steps_per_s for r in runs],
                                       "steps": runs[0].steps}
        print(f"{name}: batch {first.batch_size:4d}: compile {first.compile_s:5.2f} s, "
              f"{sps:7.1f} steps/s, {sps * first.batch_size:9.0f} windows/s (median of "
              f"{repeats})")
    return {"maneuvers": lib.num_maneuvers, "tube_length": lib.max_length,
            "window": train.window, "horizon": train.horizon, "train_windows": len(train.label),
            "val_windows": len(val.label), "by_batch": rows}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.steps % EVAL_EVERY:
        raise SystemExit(f"--steps must be a multiple of {EVAL_EVERY}")
    out = {"machine": machine(), "steps": args.steps, "repeats": args.repeats,
           "problems": {"synthetic": measure("synthetic", synthetic_problem(), args.steps,
                                             args.repeats)}}
    if real_eval.data_available():
        out["problems"]["gps_lane_changes"] = measure("gps", gps_problem(), args.steps,
                                                      args.repeats)
    else:
        print(f"GPS data not found at {real_eval.DATA_ROOT}: skipping its problem")
    print(f"machine: {out['machine']}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
