"""Where a command's compilation time goes: run a ``jaxrisk`` command with ``JAX_LOG_COMPILES=1``
and a fresh (empty) compilation cache, then sum the XLA compilations per program name, counting
apart the ones loaded from the cache (the same program compiled earlier in the run, e.g. by a
shifted config whose kernels are identical) and the small host-side operations (under
``--small-s`` each). Reports the command's wall time beside them.

    python benchmarks/compile_census.py [--json PATH] [--top 15] -- reproduce --quick --trials 20 \
        --out /tmp/q --figures /tmp/qf
"""

import argparse
import collections
import os
import re
import subprocess
import sys
import tempfile
import time

from common import machine, write_json

COMPILED = re.compile(r"Finished XLA compilation of (.+?) in ([0-9.e+-]+) sec")
HIT = "Persistent compilation cache hit"


def census(log_lines, small_s: float) -> dict:
    """Per program name: compilations, their seconds, cache hits; totals, and the small ones."""
    programs = collections.defaultdict(lambda: {"compiled": 0, "seconds": 0.0, "cache_hits": 0})
    hit = False
    for line in log_lines:
        if HIT in line:
            hit = True
            continue
        m = COMPILED.search(line)
        if m:
            p = programs[m.group(1)]
            if hit:
                p["cache_hits"] += 1
            else:
                p["compiled"] += 1
                p["seconds"] += float(m.group(2))
            hit = False
    small = [(name, p) for name, p in programs.items() if p["compiled"] and p["seconds"] / p["compiled"] < small_s]
    return {"programs": dict(programs),
            "compiled": sum(p["compiled"] for p in programs.values()),
            "compile_s": sum(p["seconds"] for p in programs.values()),
            "cache_hits": sum(p["cache_hits"] for p in programs.values()),
            "small": {"under_s": small_s, "compiled": sum(p["compiled"] for _, p in small),
                      "compile_s": sum(p["seconds"] for _, p in small)}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--small-s", type=float, default=0.3)
    ap.add_argument("command", nargs="+", help="the jaxrisk command line, after --")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="jaxrisk-census-") as cache:
        env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
        env.update(JAX_LOG_COMPILES="1", JAXRISK_COMPILE_CACHE=cache)
        t0 = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "jaxrisk.cli", *args.command], env=env, text=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        wall = time.perf_counter() - t0
    if run.returncode:
        sys.exit(f"command failed ({run.returncode}):\n{run.stderr[-3000:]}")
    out = census(run.stderr.splitlines(), args.small_s)
    out.update(machine=machine(), command=args.command, wall_s=wall)
    print(f"{' '.join(args.command)}: {wall:.1f} s wall, {out['compiled']} programs compiled in "
          f"{out['compile_s']:.1f} s ({out['cache_hits']} loaded from this run's cache; "
          f"{out['small']['compiled']} under {args.small_s} s each: {out['small']['compile_s']:.1f} s)")
    for name, p in sorted(out["programs"].items(), key=lambda kv: -kv[1]["seconds"])[: args.top]:
        print(f"{p['seconds']:8.1f} s {p['compiled']:5d} compiled {p['cache_hits']:4d} loaded  {name}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
