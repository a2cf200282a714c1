"""Where a sweep's chunks of trials run: in this process, or on Ray actors.

A backend has one job, ``run_chunks(cfg, model, seed, tasks, on_done, progress=None)``: run
every ``ChunkTask`` (a planner spec and a range of trial indices) and call
``on_done(task, log)`` in the calling process once per task, as each finishes, with its
``TrialLog``. What is missing, where a chunk is written and how rows are merged stay with the
sweep (``sweep.run_sweep``); a backend never touches the output directory. Trial i's numbers
depend only on its key ``fold_in(PRNGKey(seed), i)`` and on the chunk it runs in, never on
which process or worker runs that chunk, so both backends give the same per-trial outcomes.

- ``LocalBackend``: the chunks one after the other in this process (the closed loop spreads a
  step over the cores itself: table threads, and search worker processes if asked for).
- ``RayBackend``: a pool of actors, each holding the config and model and compiling the
  kernels once (per chunk shape), then running chunk after chunk; the driver hands the next
  chunk to whichever actor is idle. An actor that dies mid-chunk costs only that chunk: it is
  given to a fresh actor, and ``on_done`` is called exactly once per task. ``ray`` is an
  optional dependency (``pip install 'jaxrisk[ray]'``), imported only here.
"""

from __future__ import annotations

import os
import time
from collections import deque
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from ..config import ScenarioConfig
from ..intent.filter import IntentModel
from .loop import SEARCH_WORKERS, ClosedLoop, TrialLog
from .planners import PlannerSpec

RAY_SEARCH_WORKERS = 0
"""Search processes per Ray actor. An actor is given one CPU and searches in its own process:
the cores are shared out between actors, not inside each (benchmarks/scale.py measured both;
README, *Sweeps on a Ray cluster*)."""
RAY_RETRIES = 2
"""Times one chunk is handed to a fresh actor after its actor died, before the sweep stops."""
KILL_ENV = "JAXRISK_TEST_KILL_CHUNK"
"""Fault injection for the tests: ``ROW,FIRST_TRIAL,MARKER`` makes the actor running that chunk
exit abruptly a few steps in, once (the first actor to create the file MARKER does)."""
INSTALL_HINT = "the Ray backend needs ray: pip install 'jaxrisk[ray]'"


def trial_keys(seed: int, start: int, count: int):
    """The keys of trials ``start .. start + count - 1``: ``fold_in(PRNGKey(seed), i)``, the same
    whichever chunk or worker runs trial i."""
    import jax

    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(np.arange(start, start + count))


class ChunkTask(NamedTuple):
    """Trials ``start .. start + count - 1`` of the sweep row ``row`` (planner ``spec``)."""

    row: str
    spec: PlannerSpec
    start: int
    count: int


class LocalBackend:
    """Every chunk in this process, in the order given."""

    name = "local"

    def __init__(self, search_workers: int = SEARCH_WORKERS):
        self.search_workers = search_workers

    def describe(self) -> dict:
        return {"name": self.name}

    def run_chunks(self, cfg: ScenarioConfig, model: IntentModel, seed: int, tasks: list[ChunkTask],
                   on_done: Callable[[ChunkTask, TrialLog], None],
                   progress: Callable[[ChunkTask, int], None] | None = None) -> None:
        loops = {}
        for task in tasks:
            loop = loops.get(task.spec)
            if loop is None:
                loop = loops[task.spec] = ClosedLoop(cfg, model, task.spec, search_workers=self.search_workers)
            steps = iter(range(1, 1 << 30))
            tick = None if progress is None else (lambda _: progress(task, next(steps)))
            on_done(task, loop.run(trial_keys(seed, task.start, task.count), progress=tick))

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ChunkWorker:
    """The body of a Ray actor: one scenario, one model, loops compiled on first use and kept."""

    def __init__(self, cfg: ScenarioConfig, model, search_workers: int):
        import jax
        import jax.numpy as jnp

        self.cfg, self.search_workers = cfg, search_workers
        self.model = jax.tree.map(jnp.asarray, model)
        self.loops = {}

    def where(self) -> dict:
        import jax

        import jaxrisk

        return {"source": str(Path(jaxrisk.__file__).resolve().parent), "pid": os.getpid(),
                "devices": len(jax.local_devices())}

    @staticmethod
    def _die_here(task: ChunkTask, kill: str | None) -> bool:
        parts = kill.split(",", 2) if kill else None
        if not parts or len(parts) < 3 or parts[:2] != [task.row, str(task.start)]:
            return False
        try:
            os.close(os.open(parts[2], os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return False
        return True

    def run(self, task: ChunkTask, seed: int, kill: str | None = None):
        """(log, seconds in the closed loop, peak resident MiB, pid of this process)."""
        import resource

        t0 = time.perf_counter()
        loop = self.loops.get(task.spec)
        if loop is None:
            loop = self.loops[task.spec] = ClosedLoop(self.cfg, self.model, task.spec,
                                                      search_workers=self.search_workers)
        def die_at_step_2(_, steps=iter(range(1 << 30))):
            if next(steps) == 2:
                os._exit(1)  # no cleanup, no reply: as a killed or crashed process leaves it

        tick = die_at_step_2 if self._die_here(task, kill) else None
        log = loop.run(trial_keys(seed, task.start, task.count), progress=tick)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        return log, time.perf_counter() - t0, peak, os.getpid()


def _require_ray():
    try:
        import ray
    except ImportError as exc:
        raise RayMissing(INSTALL_HINT) from exc
    return ray


class RayMissing(ImportError):
    """``ray`` is not installed."""


def _fingerprint(tree) -> str:
    """A digest of a pytree of host arrays (structure, dtypes, shapes and bytes)."""
    import hashlib

    import jax

    leaves, treedef = jax.tree.flatten(tree)
    h = hashlib.sha256(str(treedef).encode())
    for leaf in leaves:
        a = np.ascontiguousarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _source_root() -> str:
    """The folder the driver imported jaxrisk from (a checkout or site-packages)."""
    import jaxrisk

    return str(Path(jaxrisk.__file__).resolve().parents[1])


class RayBackend:
    """Chunks as tasks on a pool of Ray actors.

    ``address``: None starts a local Ray instance sized to this machine (``num_cpus``, default
    every core) and shuts it down on ``close``; ``"auto"`` or ``"ray://host:port"`` joins a
    running cluster, which must have jaxrisk's dependencies installed (the driver's jaxrisk
    source itself is shipped with the job's ``runtime_env`` ``py_modules``, so a Ray already
    initialised in this process for a cluster must have been given it). A local instance's actors
    import jaxrisk from the driver's own source folder (``PYTHONPATH``), so an uninstalled
    checkout works. If Ray is already initialised in this process it is used and left running.

    ``workers``: actors (default: the cluster's CPUs / ``cpus_per_worker``). Statistics of the
    last ``run_chunks`` are in ``last_run``.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, *, num_cpus: int | None = None,
                 cpus_per_worker: float = 1.0, search_workers: int = RAY_SEARCH_WORKERS, retries: int = RAY_RETRIES):
        if workers is not None and workers < 1:
            raise ValueError(f"--workers must be at least 1, got {workers}")
        self._ray = _require_ray()
        self.address, self.workers, self.num_cpus = address, workers, num_cpus
        self.cpus_per_worker, self.search_workers, self.retries = cpus_per_worker, search_workers, retries
        self._started = False
        self._pool: list = []
        self._pool_for = None
        self._actor_cls = None
        self.init_s = None
        self.last_run: dict = {}

    # ------------------------------------------------------------ cluster
    def _connect(self) -> None:
        ray = self._ray
        if ray.is_initialized():
            return
        import logging

        t0 = time.perf_counter()
        if self.address is None:
            cpus = self.num_cpus or (int(np.ceil(self.workers * self.cpus_per_worker)) if self.workers
                                     else os.cpu_count())
            # "local": a new instance, never a cluster that happens to run on this machine. A
            # bounded object store: it only holds chunk logs in flight to the driver.
            ray.init(address="local", num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING,
                     object_store_memory=512 << 20)
        else:
            # Ray uploads a local folder only for a whole job, not per actor.
            ray.init(address=self.address, logging_level=logging.WARNING,
                     runtime_env={"py_modules": [str(Path(_source_root()) / "jaxrisk")]})
        self._started = True
        self.init_s = time.perf_counter() - t0

    def _local_cluster(self) -> bool:
        return self.address is None

    def _runtime_env(self) -> dict | None:
        """A local instance's actors: the driver's source folder first on their path (a
        cluster's job ships it instead, ``_connect``)."""
        if not self._local_cluster():
            return None
        paths = [_source_root()] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        return {"env_vars": {"PYTHONPATH": os.pathsep.join(dict.fromkeys(paths))}}

    def _worker_count(self) -> int:
        if self.workers:
            return self.workers
        cpus = self._ray.cluster_resources().get("CPU", 1.0)
        return max(1, int(cpus // self.cpus_per_worker))

    def _new_actor(self, cfg, model_ref):
        if self._actor_cls is None:
            self._actor_cls = self._ray.remote(ChunkWorker)
        env = self._runtime_env()
        options = {"runtime_env": env} if env else {}
        cls = self._actor_cls.options(num_cpus=self.cpus_per_worker, max_restarts=0, **options)
        return cls.remote(cfg, model_ref, self.search_workers)

    def _check_source(self, actors) -> None:
        """A local actor that imported another jaxrisk than the driver would compute other numbers."""
        if not self._local_cluster():
            return
        mine = str(Path(_source_root()) / "jaxrisk")
        for info in self._ray.get([a.where.remote() for a in actors]):
            if info["source"] != mine:
                raise RuntimeError(f"a Ray worker imported jaxrisk from {info['source']}, the driver from {mine}")

    def _actors(self, cfg, model):
        """The pool for (cfg, model): kept between calls with equal ones (a model reloaded from
        the same file included), so their compiled kernels survive; replaced otherwise."""
        import jax

        host_model = jax.tree.map(np.asarray, model)
        key = (cfg, _fingerprint(host_model))
        if self._pool_for == key and self._pool:
            return self._pool
        self._kill_pool()
        self._model_ref = self._ray.put(host_model)
        self._pool = [self._new_actor(cfg, self._model_ref) for _ in range(self._worker_count())]
        self._check_source(self._pool)
        self._pool_for = key
        return self._pool

    def _kill_pool(self) -> None:
        for actor in self._pool:
            self._ray.kill(actor)
        self._pool, self._pool_for = [], None

    def describe(self) -> dict:
        return {"name": self.name, "address": self.address or "local", "workers": len(self._pool) or self.workers,
                "search_workers_per_actor": self.search_workers}

    # --------------------------------------------------------------- run
    def run_chunks(self, cfg: ScenarioConfig, model: IntentModel, seed: int, tasks: list[ChunkTask],
                   on_done: Callable[[ChunkTask, TrialLog], None],
                   progress: Callable[[ChunkTask, int], None] | None = None) -> None:
        """Run ``tasks`` on the pool, one chunk per idle actor; ``on_done`` in completion order.
        ``progress`` is not called: a worker's steps are not sent to the driver."""
        ray = self._ray
        self._connect()
        kill = os.environ.get(KILL_ENV)
        t0 = time.perf_counter()
        actors = list(self._actors(cfg, model))
        startup = time.perf_counter() - t0
        queue, idle, running = deque(tasks), list(actors), {}
        attempts, done, chunks, retried = {}, set(), [], []
        first = {id(a): True for a in actors}
        try:
            while queue or running:
                while queue and idle:
                    actor, task = idle.pop(0), queue.popleft()
                    running[actor.run.remote(task, seed, kill)] = (actor, task, time.perf_counter())
                ready, _ = ray.wait(list(running), num_returns=1)
                actor, task, sent = running.pop(ready[0])
                try:
                    log, compute_s, peak_mib, pid = ray.get(ready[0])
                except ray.exceptions.RayActorError as exc:
                    attempts[task] = attempts.get(task, 0) + 1
                    if attempts[task] > self.retries:
                        raise RuntimeError(f"chunk {task.row} trials {task.start}..{task.start + task.count - 1}: "
                                           f"its worker died {attempts[task]} times; last: {exc}") from exc
                    retried.append(task)
                    self._pool.remove(actor)
                    ray.kill(actor)
                    fresh = self._new_actor(cfg, self._model_ref)
                    self._pool.append(fresh)
                    first[id(fresh)] = True
                    idle.append(fresh)
                    queue.appendleft(task)
                    continue
                if task in done:  # cannot happen: a task is resubmitted only when its reply failed
                    raise RuntimeError(f"chunk {task} finished twice")
                done.add(task)
                idle.append(actor)
                chunks.append({"row": task.row, "start": task.start, "count": task.count, "compute_s": compute_s,
                               "roundtrip_s": time.perf_counter() - sent, "first_on_actor": first[id(actor)],
                               "peak_rss_mib": peak_mib, "pid": pid})
                first[id(actor)] = False
                on_done(task, log)
        except BaseException:
            # Interrupted or failed: no actor goes on computing chunks nobody will write.
            self._kill_pool()
            raise
        finally:
            self.last_run = {"workers": len(actors), "startup_s": startup, "init_s": self.init_s, "chunks": chunks,
                             "retried": [(t.row, t.start) for t in retried]}

    def close(self) -> None:
        """Kill the actors; shut Ray down if this backend started it."""
        if self._ray.is_initialized():
            self._kill_pool()
            if self._started:
                self._ray.shutdown()
        self._started = False

    def __enter__(self):
        # Started before the caller's JAX work: Ray forks its daemons, and a fork after JAX
        # has started its threads draws JAX's fork warning.
        self._connect()
        return self

    def __exit__(self, *exc):
        self.close()


def make_backend(name: str, address: str | None = None, workers: int | None = None):
    """The backend a command line asked for (``--backend``, ``--address``, ``--workers``)."""
    if name == "local":
        if address is not None or workers is not None:
            raise ValueError("--address and --workers need --backend ray")
        return LocalBackend()
    if name == "ray":
        return RayBackend(address=address, workers=workers)
    raise ValueError(f"--backend must be local or ray, got {name!r}")
