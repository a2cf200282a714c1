"""Sweep scaling: the Ray backend with 1 and 2 actors against the local backend, on this machine.

Every configuration runs the same sweep (planner 'ours' at the config's risk bound, N trials in
chunks) through ``run_sweep``, chunk files and merge included, after a warm-up sweep with another
seed that compiles every worker's kernels for the chunk shape (Ray: one warm-up chunk per actor).
Reported per configuration, medians over repeats:

- wall time of the sweep's chunks (``wall_s``) and of the merge into results.json (``merge_s``);
- per chunk, what the worker spent in the closed loop (``chunk_compute_s``) and the Ray overhead,
  the driver's round trip minus that (submission, the log's transfer, scheduling);
- worker-seconds per trial (chunk compute / chunk size), the cost a cluster plan scales;
- bytes per trial of a chunk in memory and on disk, the actors' peak resident memory;
- that every configuration gives the same results.json numbers.

Ray's start (``ray.init``) and the actors' start and compilation are reported apart. All
configurations are warmed up first and their repeats interleaved, so that a shared machine's
changing load falls on all of them alike.
    python benchmarks/scale.py [--config configs/left_turn.toml] [--trials 200] [--chunk 25]
        [--workers 1,2] [--search-workers 0] [--repeats 3] [--json PATH]
"""

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from common import machine, write_json
from jaxrisk.config import load_config
from jaxrisk.experiments.backends import LocalBackend, RayBackend
from jaxrisk.experiments.loop import SEARCH_WORKERS
from jaxrisk.experiments.planners import PlannerSpec
from jaxrisk.experiments.sweep import run_sweep
from jaxrisk.intent.from_config import intent_model, library_for

ROOT = Path(__file__).resolve().parents[1]


def numbers(res):
    return [{k: v for k, v in r.items() if k != "planning_time_ms"} for r in res["rows"]]


def chunk_bytes(out: Path) -> dict:
    files = sorted((out / "chunks").glob("*/chunk_*.npz"))
    trials = sum(int(np.load(f)["outcome"].shape[0]) for f in files)
    memory = sum(sum(a.nbytes for a in np.load(f).values()) for f in files)
    disk = sum(f.stat().st_size for f in files)
    return {"memory_bytes_per_trial": memory / trials, "disk_bytes_per_trial": disk / trials}


class Config:
    """One backend configuration: its warm-up, then one timed sweep per ``run`` call."""

    def __init__(self, name, backend, cfg, model, spec, args, workdir: Path):
        self.name, self.backend, self.cfg, self.model, self.spec, self.args = name, backend, cfg, model, spec, args
        self.ray = isinstance(backend, RayBackend)
        self.workdir = workdir
        self.walls, self.merges, self.compute, self.overhead, self.per_trial, self.peak = [], [], [], [], [], []
        self.res = self.sizes = None
        t0 = time.perf_counter()
        run_sweep(cfg, model, [spec], trials=args.chunk * (backend.workers if self.ray else 1), seed=10**6,
                  out_dir=workdir / f"{name}_warmup", chunk=args.chunk, backend=backend)
        self.warmup_s = time.perf_counter() - t0
        self.actors_start_s = backend.last_run["startup_s"] if self.ray else None

    def run(self, r: int) -> None:
        out = self.workdir / f"{self.name}_{r}"
        t0 = time.perf_counter()
        self.res = run_sweep(self.cfg, self.model, [self.spec], trials=self.args.trials, seed=self.cfg.experiment.seed,
                             out_dir=out, chunk=self.args.chunk, backend=self.backend).to_json()
        self.walls.append(self.res["wall_time_s"])
        self.merges.append(time.perf_counter() - t0 - self.res["wall_time_s"])
        if self.ray:
            chunks = self.backend.last_run["chunks"]
            self.compute += [c["compute_s"] for c in chunks]
            self.overhead += [c["roundtrip_s"] - c["compute_s"] for c in chunks]
            self.per_trial += [c["compute_s"] / c["count"] for c in chunks]
            self.peak += [c["peak_rss_mib"] for c in chunks]
        self.sizes = chunk_bytes(out)
        shutil.rmtree(out)

    def row(self) -> dict:
        args, wall = self.args, statistics.median(self.walls)
        row = {"backend": self.name, "workers": self.backend.workers if self.ray else 1, "chunk": args.chunk,
               "trials": args.trials, "chunks": -(-args.trials // args.chunk), "warmup_incl_compile_s": self.warmup_s,
               "wall_s": wall, "walls_s": self.walls, "merge_s": statistics.median(self.merges),
               "trials_per_s": args.trials / wall, **self.sizes, "numbers": numbers(self.res)}
        if self.ray:
            row.update(search_workers_per_actor=self.backend.search_workers, actors_start_s=self.actors_start_s,
                       chunk_compute_s=statistics.median(self.compute),
                       ray_overhead_per_chunk_s=statistics.median(self.overhead),
                       ray_overhead_per_chunk_max_s=max(self.overhead),
                       worker_s_per_trial=statistics.median(self.per_trial), actor_peak_rss_mib=max(self.peak))
        else:
            row.update(search_workers=SEARCH_WORKERS, worker_s_per_trial=wall / args.trials)
        print(f"{self.name:<22} wall {row['wall_s']:7.2f} s ({row['trials_per_s']:6.1f} trials/s), merge "
              f"{row['merge_s']:.2f} s" + (f", per chunk: compute {row['chunk_compute_s']:.2f} s, Ray overhead "
                                           f"{1e3 * row['ray_overhead_per_chunk_s']:.1f} ms; "
                                           f"{1e3 * row['worker_s_per_trial']:.1f} worker-ms/trial"
                                           if self.ray else ""), flush=True)
        return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=str(ROOT / "configs" / "left_turn.toml"))
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=25)
    ap.add_argument("--workers", default="1,2", help="Ray actor counts to measure")
    ap.add_argument("--search-workers", default="0", help="search processes per actor to measure (comma list)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-local", action="store_true", help="skip the local backend")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config)
    model = intent_model(cfg, library_for(cfg))
    spec = PlannerSpec("ours", cfg.planner.risk_bound)
    load = {"before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        import logging

        import ray

        t0 = time.perf_counter()
        # Every configuration's actors stay up (warm) so that the timed repeats can interleave,
        # which spreads a shared machine's load changes over all of them; one sweep runs at a
        # time, so the logical CPUs beyond the physical ones are never all busy.
        ray.init(address="local", num_cpus=max(os.cpu_count(), 8), include_dashboard=False, logging_level=logging.WARNING,
                 object_store_memory=512 << 20)
        init_s = time.perf_counter() - t0
        configs = [] if args.no_local else [Config("local", LocalBackend(), cfg, model, spec, args, tmp)]
        for sw in (int(x) for x in args.search_workers.split(",")):
            for w in (int(x) for x in args.workers.split(",")):
                configs.append(Config(f"ray w={w} search={sw}", RayBackend(workers=w, search_workers=sw), cfg, model,
                                      spec, args, tmp))
        for r in range(args.repeats):
            for c in configs:
                c.run(r)
        rows = [c.row() for c in configs]
        for c in configs:
            c.backend.close()
        ray.shutdown()
    load["after"] = os.getloadavg()
    same = all(r["numbers"] == rows[0]["numbers"] for r in rows)
    print(f"ray.init {init_s:.1f} s; every configuration gives the same results.json numbers: {same}")
    print(f"machine: {machine()}; load average before/after: {load}")
    for r in rows:
        r.pop("numbers")
    write_json(args.json, {"config": cfg.name, "planner": spec.label, "ray_init_s": init_s, "same_numbers": same,
                           "rows": rows, "machine": machine(), "load_average": load})


if __name__ == "__main__":
    main()
