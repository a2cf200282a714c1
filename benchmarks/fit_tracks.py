"""``jaxrisk fit`` on many recorded tracks of one maneuver: wall time of the whole command path
(CSV read, resampling, medoid, DTW alignments, statistics), compile apart.

Problem: ``--tracks`` synthetic tracks of one maneuver ("lateral" of
``tubes.synthetic_demonstrations``: a 3.5 m minimum-jerk shift at 8-12 m/s, 0.2 s sampling,
43-64 points each) written to a CSV, fitted with a ``recorded`` config of that one maneuver
(exact medoid up to ``intent.medoid_sample`` = 512 tracks, else the medoid of a seeded
512-track subset; then all N alignments). The first call compiles (reported apart); the
next ``--repeats`` calls reuse the executables, and their median is reported, split into
reading the CSV and building the library.

    python benchmarks/fit_tracks.py [--tracks 5000] [--repeats 3] [--json PATH]
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from common import machine, write_json
from jaxrisk.config import load_config
from jaxrisk.data.tracks import write_tracks_csv
from jaxrisk.intent import tubes
from jaxrisk.intent.from_config import fit_library, read_config_tracks
from jaxrisk.world.demos import Demonstrations

CONFIG = """name = "bench_one_maneuver"
kind = "recorded"
[world]
control_period_s = 0.2
[agents]
maneuvers = ["lateral"]
maneuver_probs = [1.0]
[intent]
window = 10
horizon_s = 4.8
successors = ["lateral"]
frame = "cruise"
medoid_sample = 512
[recorded]
frame = "road"
"""


def problem(count: int, folder: Path):
    pos, lens, man = tubes.synthetic_demonstrations(jax.random.PRNGKey(0), count)
    rows = np.flatnonzero(np.asarray(man) == 2)
    pos = np.asarray(pos)[rows]
    pos = pos - pos[:, :1]                              # road frame: start at the origin
    demos = Demonstrations(positions=pos, lengths=np.asarray(lens)[rows],
                           maneuver=np.zeros(len(rows), np.int32), seeds=np.arange(len(rows)),
                           maneuver_names=("lateral",), control_period=0.2, frame="road")
    csv = folder / "tracks.csv"
    write_tracks_csv(csv, demos)
    cfg_path = folder / "one.toml"
    cfg_path.write_text(CONFIG)
    return load_config(cfg_path), csv, demos


def fit_once(cfg, csv):
    t0 = time.perf_counter()
    tracks = read_config_tracks(cfg, csv, quiet=True)
    t1 = time.perf_counter()
    lib = fit_library(cfg, tracks.demos, source=str(csv), progress=False)
    jax.block_until_ready(lib.disp_cov)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, lib


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tracks", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg, csv, demos = problem(args.tracks, Path(tmp))
        rows = int(demos.lengths.sum())
        first_read, first_build, lib = fit_once(cfg, csv)
        runs = [fit_once(cfg, csv)[:2] for _ in range(args.repeats)]
    read = statistics.median(r[0] for r in runs)
    build = statistics.median(r[1] for r in runs)
    total = statistics.median(r[0] + r[1] for r in runs)
    out = {"machine": machine(), "tracks": args.tracks, "csv_rows": rows,
           "medoid_sample": cfg.intent.medoid_sample, "tube_length": int(lib.length[0]),
           "first_call_s": first_read + first_build, "first_build_s": first_build,
           "median_total_s": total, "median_read_s": read, "median_build_s": build,
           "runs_s": [r[0] + r[1] for r in runs], "repeats": args.repeats, "target_s": 60.0}
    print(f"{args.tracks} tracks ({rows} CSV rows) of one maneuver: first call (compiles) "
          f"{out['first_call_s']:.1f} s; median of {args.repeats}: {total:.1f} s (read {read:.1f} s, "
          f"build {build:.1f} s); target <= 60 s")
    print(f"machine: {out['machine']}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
