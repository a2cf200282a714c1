"""Sweep backends (local, Ray) and the trial-axis sharding over devices.

One Ray instance serves the module (``ray_backend``, two actors); the tests reuse its actors,
which compile once, and the test that interrupts a Ray sweep (and so kills them) runs last."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxrisk.experiments.backends import KILL_ENV, LocalBackend, RayBackend, RayMissing, make_backend
from jaxrisk.experiments.planners import PlannerSpec
from jaxrisk.experiments.sweep import run_sweep
from jaxrisk.intent.from_config import fit_library, intent_model
from jaxrisk.intent.tubes import save_library
from jaxrisk.world.demos import generate_demonstrations

ROOT = Path(__file__).resolve().parents[1]
TRIALS, CHUNK, SEED = 6, 2, 3
SPECS = [PlannerSpec("ours", 0.001), PlannerSpec("conservative", 0.001)]
TIMINGS = ("wall_time_s", "versions", "backend")  # everything else in results.json must match

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tubes(left_turn_cfg, tmp_path_factory):
    lib = fit_library(left_turn_cfg, generate_demonstrations(left_turn_cfg, seed=1, per_maneuver=20))
    path = tmp_path_factory.mktemp("tubes") / "pfts.npz"
    save_library(path, lib)
    return path, intent_model(left_turn_cfg, lib)


@pytest.fixture(scope="module")
def ray_backend():
    pytest.importorskip("ray", reason="the Ray backend's tests need ray (in the 'test' extra)")
    backend = RayBackend(workers=2)
    backend._connect()
    yield backend
    backend.close()


def _cli(args, out):
    from jaxrisk.cli import main

    assert main(["sweep", "--config", str(ROOT / "configs" / "left_turn.toml"), "--planners", "ours,conservative",
                 "--risk-bounds", "0.001", "--trials", str(TRIALS), "--seed", str(SEED), "--chunk", str(CHUNK),
                 "--out", str(out)] + args) == 0
    return json.loads((out / "results.json").read_text())


def _numbers(results):
    """results.json without its timings: rows without planning times, and every other key."""
    rows = [{k: v for k, v in r.items() if k != "planning_time_ms"} for r in results["rows"]]
    return rows, {k: v for k, v in results.items() if k not in TIMINGS + ("rows",)}


def _per_trial(out):
    """Every chunk's arrays except the timings, by file."""
    return {str(p.relative_to(out)): {k: v for k, v in np.load(p).items() if k not in ("search_ms", "jax_share_ms")}
            for p in sorted((out / "chunks").glob("*/chunk_*.npz"))}


def _assert_same_sweep(a: Path, b: Path):
    ra, rb = (json.loads((d / "results.json").read_text()) for d in (a, b))
    assert _numbers(ra) == _numbers(rb)
    assert (a / "trials.csv").read_text() == (b / "trials.csv").read_text()
    ta, tb = _per_trial(a), _per_trial(b)
    assert list(ta) == list(tb)
    for name in ta:
        for key in ta[name]:
            np.testing.assert_array_equal(ta[name][key], tb[name][key], err_msg=f"{name} {key}")


@pytest.fixture(scope="module")
def local_ref(tubes, tmp_path_factory):
    """The reference: the command line's sweep on the local backend."""
    out = tmp_path_factory.mktemp("local")
    res = _cli(["--pfts", str(tubes[0])], out)
    assert res["backend"] == {"name": "local"}
    return out


def test_ray_sweep_gives_the_local_numbers(ray_backend, local_ref, tubes, tmp_path, monkeypatch):
    # ray_backend first: Ray starts its daemons before this process's JAX starts threads
    from jaxrisk import cli

    class Borrowed:  # the module's backend, left open for the next tests
        def __enter__(self):
            return ray_backend

        def __exit__(self, *exc):
            pass

    # The command line's own Ray backend would start a second pool of actors, which compile
    # again; lend it the module's (the backend the options choose is tested below).
    monkeypatch.setattr(cli, "_backend", lambda args: Borrowed())
    out = tmp_path / "ray"
    res = _cli(["--pfts", str(tubes[0]), "--backend", "ray", "--workers", "2"], out)
    assert res["backend"]["name"] == "ray" and res["backend"]["workers"] == 2
    _assert_same_sweep(local_ref, out)
    run = ray_backend.last_run
    assert len(run["chunks"]) == len(SPECS) * TRIALS // CHUNK and not run["retried"]
    assert len({c["pid"] for c in run["chunks"]}) == 2  # both actors ran chunks


def test_a_worker_that_dies_costs_only_its_chunk(local_ref, tubes, ray_backend, left_turn_cfg, tmp_path,
                                                  monkeypatch):
    marker = tmp_path / "killed"
    monkeypatch.setenv(KILL_ENV, f"conservative_delta0.001,2,{marker}")
    out = tmp_path / "ray"
    run_sweep(left_turn_cfg, tubes[1], SPECS, trials=TRIALS, seed=SEED, out_dir=out, chunk=CHUNK,
              backend=ray_backend)
    assert marker.exists()  # the actor did exit mid-chunk
    run = ray_backend.last_run
    assert run["retried"] == [("conservative_delta0.001", 2)]
    done = [(c["row"], c["start"]) for c in run["chunks"]]
    assert sorted(done) == sorted({(r, s) for r in ("ours_delta0.001", "conservative_delta0.001")
                                   for s in range(0, TRIALS, CHUNK)})  # each exactly once
    assert len({c["pid"] for c in run["chunks"]}) >= 2
    _assert_same_sweep(local_ref, out)


class Interrupted(Exception):
    pass


class StopAfter:
    """A backend that is interrupted once ``n`` chunks are written, as Ctrl-C would."""

    def __init__(self, inner, n):
        self.inner, self.n, self.name = inner, n, inner.name

    def describe(self):
        return self.inner.describe()

    def run_chunks(self, cfg, model, seed, tasks, on_done, progress=None):
        count = [0]

        def stop(task, log):
            on_done(task, log)
            count[0] += 1
            if count[0] == self.n:
                raise Interrupted

        self.inner.run_chunks(cfg, model, seed, tasks, stop, progress)


# The Ray interruption kills the pool's actors: it comes last.
@pytest.mark.parametrize("first,then", [("local", "ray"), ("ray", "local")])
def test_a_sweep_interrupted_under_one_backend_resumes_under_the_other(first, then, local_ref, tubes, ray_backend,
                                                                       left_turn_cfg, tmp_path):
    backends = {"local": LocalBackend(), "ray": ray_backend}
    out = tmp_path / "sweep"
    with pytest.raises(Interrupted):
        run_sweep(left_turn_cfg, tubes[1], SPECS, trials=TRIALS, seed=SEED, out_dir=out, chunk=CHUNK,
                  backend=StopAfter(backends[first], 2))
    assert len(list((out / "chunks").glob("*/chunk_*.npz"))) >= 2
    if first == "ray":
        assert not ray_backend._pool  # no actor left computing chunks nobody will write
    with pytest.raises(FileExistsError):
        run_sweep(left_turn_cfg, tubes[1], SPECS, trials=TRIALS, seed=SEED, out_dir=out, chunk=CHUNK,
                  backend=backends[then])
    res = run_sweep(left_turn_cfg, tubes[1], SPECS, trials=TRIALS, seed=SEED, out_dir=out, chunk=CHUNK,
                    resume=True, backend=backends[then])
    assert res.extra["backend"]["name"] == then
    _assert_same_sweep(local_ref, out)


def test_backend_options(monkeypatch):
    from jaxrisk.cli import main

    assert isinstance(make_backend("local"), LocalBackend)
    with pytest.raises(ValueError, match="--backend ray"):
        make_backend("local", address="auto")
    base = ["sweep", "--config", str(ROOT / "configs" / "left_turn.toml"), "--out", "/nonexistent/x"]
    with pytest.raises(SystemExit) as exc:
        main(base + ["--backend", "ray", "--address", "nohost"])
    assert exc.value.code == 2
    assert main(base + ["--workers", "2"]) == 2  # --workers without --backend ray
    from jaxrisk.cli import _backend, build_parser

    chosen = _backend(build_parser().parse_args(base + ["--backend", "ray", "--workers", "2"]))
    assert isinstance(chosen, RayBackend) and (chosen.address, chosen.workers) == (None, 2)
    # Without ray: a one-line error naming the extra, before any work.
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(RayMissing, match=r"pip install 'jaxrisk\[ray\]'"):
        RayBackend()
    assert main(base + ["--backend", "ray"]) == 2


def test_ray_address_values():
    import argparse

    from jaxrisk.argtypes import ray_address

    for ok in ("auto", "ray://head:10001", "10.0.0.5:6379"):
        assert ray_address(ok) == ok
    for bad in ("", "head", "ray://head", "ray://head:port"):
        with pytest.raises(argparse.ArgumentTypeError):
            ray_address(bad)


SHARDED = r"""
import sys
import jax, jax.numpy as jnp, numpy as np
from jaxrisk.config import load_config
from jaxrisk.experiments.loop import ClosedLoop, PlannerSpec
from jaxrisk.experiments.sharding import trial_mesh, trial_parallel
from jaxrisk.experiments.sweep import trial_keys
from jaxrisk.intent.from_config import intent_model
from jaxrisk.intent.tubes import load_library

assert len(jax.devices()) == 2, jax.devices()
mesh = trial_mesh()
fn = lambda x, w: jnp.sin(x) @ w
x, w = jnp.arange(10.0).reshape(5, 2), jnp.ones((2, 3))
out = jax.jit(trial_parallel(mesh)(fn, replicated=(1,)))(x, w)  # 5 rows over 2 devices: padded
np.testing.assert_array_equal(out, fn(x, w))
even = jax.jit(trial_parallel(mesh)(fn, replicated=(1,)))(x[:4], w)
assert len(even.sharding.device_set) == 2

cfg = load_config(sys.argv[1])
model = intent_model(cfg, load_library(sys.argv[2]))
log = ClosedLoop(cfg, model, PlannerSpec("ours", 0.001), search_workers=0).run(trial_keys(3, 0, 2))
np.savez(sys.argv[3], **{k: getattr(log, k) for k in ("action", "exec_risk", "nodes_expanded", "pruned_mass",
                                                       "positions", "maneuver_probs", "outcome", "min_distance_m")})
"""


def test_sharded_kernels_give_the_one_device_numbers(local_ref, tubes, tmp_path):
    """Two forced host devices against this one-device process: the first chunk of the
    reference sweep (trials 0 and 1 of 'ours', which finish at different steps, so the risk
    tables of a lone live trial are padded for the split too)."""
    from jaxrisk.experiments.sharding import trial_mesh, trial_parallel

    fn = lambda x: x + 1
    assert trial_mesh() is None and trial_parallel(None)(fn) is fn  # one device: the plain kernels
    script, out = tmp_path / "sharded.py", tmp_path / "log.npz"
    script.write_text(SHARDED)
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    proc = subprocess.run([sys.executable, str(script), str(ROOT / "configs" / "left_turn.toml"), str(tubes[0]),
                           str(out)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    two, one = np.load(out), np.load(local_ref / "chunks" / "ours_delta0.001" / "chunk_0000.npz")
    steps = (one["action"] >= 0).sum(axis=1)
    assert steps.min() > 5 and steps[0] != steps[1]
    for key in two:
        np.testing.assert_array_equal(two[key], one[key], err_msg=key)
