"""The online planning loop (paper Alg. 2), batched across trials in lock-step.

At each control period, for all B trials at once: one jitted call filters and predicts every
agent from its observation window, jitted calls roll out the ego's action sequences and build the
risk tables of the live trials (in pieces, ``TABLE_PIECE``), the host-side planner (RAO* or the
exact solver) runs once per live trial as soon as its piece is built (in this process, or in
worker processes: ``SEARCH_WORKERS``), and one jitted call steps the world. Finished trials (goal,
near collision, time limit) are frozen by the world and cost neither risk-table nor planner time.

Planners: :mod:`jaxrisk.experiments.planners` (the Table 1 rows and plug-ins).

Fallback: when the planner finds no policy within the bound, the ego takes
``Scenario.fallback_action`` (stop, or finish a turn already begun; keep lane with car
following), or with ``planner.fallback = "safest"`` the first action of the policy with the
least execution risk under the planner's own model (``planner.problem.safest_action``), and the
step is counted.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..config import ScenarioConfig
from ..intent.filter import IntentModel, uniform_log_prior
from ..intent.longitudinal import traffic_from_windows
from ..intent.perception import RecognizerSettings, futures, perceive
from ..intent.predict import reads_traffic
from ..planner.vehicle import make_planning_tables, problem_args
from ..planner.workers import worker_pool
from ..risk.tables import estimator_nodes
from ..world.scenario import Scenario
from .planners import TRUE_MANEUVERS, PlannerSpec, SearchJob, SearchPlanner, solve_piece
from .sharding import trial_mesh, trial_parallel

OUTCOMES = ("success", "near_collision", "timeout")

TABLE_PIECE = 32
"""Live trials per risk-table call. XLA runs each call on one core, so the work of a step is spread
over the cores: worker threads build the tables of later pieces while the pieces already built are
searched. A piece is padded to a power of two, so a sweep compiles at most log2(TABLE_PIECE) + 1
table shapes. The numbers do not depend on the split (tested)."""
TABLE_WORKERS = 2
SEARCH_WORKERS = 0
"""Processes that run the host-side search (``planner.workers``; 0: in the calling process). Since
the vehicle problem's RAO* is compiled (``planner.compiled``) the loop's own process is faster: 250
lane-change trials of ``conservative`` took 27.3 and 23.6 s against 38.4 and 30.5 s with 2
processes, 500 of ``ours`` 21.2 and 23.3 s against 22.1, 23.1 and 22.6 s (README, Experiments). A
pure-Python search (the exact solver of ``ours_exact``) may still gain from 2."""


def _run_now(fn, *args) -> Future:
    """``fn(*args)`` in this process, as an already finished future (``search_workers=0``)."""
    done = Future()
    done.set_result(fn(*args))
    return done


def table_pieces(live_rows: np.ndarray, piece: int | None = None):
    """[(rows, padded)]: the live trial indices in consecutive pieces, each with its rows padded
    (repeating its first) to a power of two. A piece holds ``piece`` rows (default: ``TABLE_PIECE``,
    or, with fewer live trials than ``TABLE_WORKERS`` such pieces, the largest power of two that
    still gives every table thread a piece, so a small sweep uses every core and pads at most its
    last piece)."""
    if piece is None:
        share = -(-len(live_rows) // TABLE_WORKERS)
        piece = min(TABLE_PIECE, 1 << int(np.floor(np.log2(max(share, 1)))))
    out = []
    for start in range(0, len(live_rows), piece):
        rows = live_rows[start:start + piece]
        size = 1 << int(np.ceil(np.log2(len(rows))))
        out.append((rows, np.concatenate([rows, np.full(size - len(rows), rows[0])])))
    return out


class TrialLog:
    """Host-side record of B trials over at most T control periods (numpy arrays).

    Per step (B, T): action int8 (-1 once finished), exec_risk float32 (the chosen policy's
    execution risk; NaN when none), feasible bool, search_ms float32, nodes_expanded int32,
    pruned_mass float32 (joint branch mass dropped by epsilon in the search).
    maneuver_probs (B, T, n, M) float32: recognised maneuver probabilities the planner used.
    flagged (B, T, n) bool: the agent was flagged by the model-mismatch signal at that step
    (its prediction then carried the mismatch response, ``jaxrisk.intent.mismatch``).
    positions (B, T + 1, V, 2) float32: all vehicles, from reset on.
    Per trial (B,): outcome (index into OUTCOMES), completion_time_s (NaN unless success),
    fallback_steps, steps, agent_maneuver (B, n), min_distance_m.
    jax_ms (T,): wall time the host waited for the batched JAX calls per step (the risk
    tables of later pieces are built while earlier pieces are searched, so this is what JAX
    adds to a step, not its total compute).
    """

    def __init__(self, b: int, t: int, n: int, m: int, v: int):
        self.action = np.full((b, t), -1, np.int8)
        self.exec_risk = np.full((b, t), np.nan, np.float32)
        self.feasible = np.zeros((b, t), bool)
        self.search_ms = np.full((b, t), np.nan, np.float32)
        self.nodes_expanded = np.zeros((b, t), np.int32)
        self.pruned_mass = np.zeros((b, t), np.float32)
        self.maneuver_probs = np.full((b, t, n, m), np.nan, np.float32)
        self.flagged = np.zeros((b, t, n), bool)
        self.positions = np.zeros((b, t + 1, v, 2), np.float32)
        self.jax_ms = np.zeros((t,), np.float64)

    def finish(self, state, steps_run: int):
        self.steps_run = steps_run
        collided = np.asarray(state.collided)
        reached = np.asarray(state.reached_goal)
        self.outcome = np.where(reached, 0, np.where(collided, 1, 2)).astype(np.int8)
        self.completion_time_s = np.where(reached, np.asarray(state.completion_time), np.nan)
        self.fallback_steps = ((self.action >= 0) & ~self.feasible).sum(axis=1)
        self.steps = (self.action >= 0).sum(axis=1)
        self.agent_maneuver = np.asarray(state.maneuver)[:, 1:]
        self.agent_mask = np.asarray(state.mask)[:, 1:]
        self.min_distance_m = np.asarray(state.min_distance)
        return self


class Kernels(NamedTuple):
    """The jitted, batched kernels of a scenario (B trials): perceive (filter + predict every
    agent), tables (risk tables of chosen rows), step, reset, positions, fallback (actions)."""

    perceive: Callable
    tables: Callable
    step: Callable
    reset: Callable
    positions: Callable
    fallback: Callable


@functools.lru_cache(maxsize=4)
def _compiled(cfg: ScenarioConfig, mesh=None) -> Kernels:
    """The kernels of a scenario, shared by every planner spec (one compilation per config and
    model shape rather than per sweep row). With a device ``mesh`` their trial axis is split
    over it (``sharding.trial_parallel``; without one they are the plain kernels)."""
    sc = Scenario(cfg)
    settings = RecognizerSettings.from_config(cfg)
    shard = trial_parallel(mesh)

    def perceive_all(model, states, log_prior, hold, fixed, target, oracle):
        """``oracle``: the maneuver marginal is each agent's true maneuver instead of ``target``."""
        num_m = target.shape[0]
        truth = jax.nn.one_hot(jnp.maximum(states.maneuver[:, 1:], 0), num_m)
        targets = jnp.where(oracle, truth, jnp.broadcast_to(target, truth.shape))
        # One vmap over every (trial, agent) pair rather than one per axis: under two, XLA fuses
        # the kinematic-support test's matrix product with its minimum into a kernel 5-15x slower
        # (the left turn's step took 80 ms at 1000 trials; README, *The closed loop's perception
        # call*, for the numbers compared).
        b, n = hold.shape
        pairs = lambda x: x.reshape((b * n,) + x.shape[2:])
        args = (pairs(log_prior), pairs(states.history[:, 1:]), pairs(hold), pairs(targets))
        if not reads_traffic(model):
            agent = lambda p, w, k, tg: perceive(model, settings, p, w, fixed, tg, k)
        else:
            # The traffic model sees every other vehicle, the ego included, from its window.
            others = np.array([[v for v in range(n + 1) if v != j + 1] for j in range(n)])   # (n, V - 1)
            windows, valid = states.history[:, others], states.mask[:, others]               # (B, n, V - 1, ...)
            traffic = jax.vmap(jax.vmap(lambda ws, ok: traffic_from_windows(model.lib, ws, ok)))(windows, valid)
            agent = lambda p, w, k, tg, tr: perceive(model, settings, p, w, fixed, tg, k, tr)
            args = args + (jax.tree.map(pairs, traffic),)
        seen = jax.vmap(agent)(*args)
        return jax.tree.map(lambda x: x.reshape((b, n) + x.shape[1:]), seen)

    build = make_planning_tables(sc, cfg.planner.horizon, cfg.planner.decision_clocks, batched=True)
    # The rows are gathered before the split, so each device builds the tables of its share of
    # the picked rows, whichever devices hold their states.
    build_rows = shard(build, replicated=(2, 3))

    def tables(states, branches, rows, draws, fut):
        picked_states, picked_branches = jax.tree.map(lambda x: x[rows], (states, branches))
        return build_rows(picked_states, picked_branches, draws, fut)

    return Kernels(jax.jit(shard(perceive_all, replicated=(0, 4, 5, 6))), jax.jit(tables),
                   jax.jit(shard(jax.vmap(sc.step))), jax.jit(shard(jax.vmap(sc.reset))),
                   jax.jit(shard(jax.vmap(sc.positions))), jax.jit(shard(jax.vmap(sc.fallback_action))))


class ClosedLoop:
    """Batched closed-loop trials of one planner on one scenario."""

    def __init__(self, cfg: ScenarioConfig, model: IntentModel, spec: PlannerSpec,
                 search_workers: int = SEARCH_WORKERS, devices=None):
        """``devices``: the JAX devices the batched kernels split the trials over (default: every
        local device; one device, no split)."""
        self.cfg, self.model, self.spec = cfg, model, spec
        self.search_workers = search_workers
        self.sc = sc = Scenario(cfg)
        self.n, self.M = sc.n_agents, len(sc.maneuvers)
        p = cfg.planner
        self.H, self.c = p.horizon, p.decision_clocks
        if cfg.mismatch.enabled and model.mismatch is None:
            raise ValueError("mismatch.enabled needs a calibrated model (jaxrisk.intent.from_config.intent_model); "
                             "set [mismatch] enabled = false to run without the mismatch signal")
        if spec.name == "acceleration_based" and cfg.kind != "left_turn":
            raise ValueError("acceleration_based is defined for the left turn only")
        self.planner = spec.planner()
        belief = None if self.planner is None else self.planner.belief(cfg.kind, sc.maneuvers)
        self.oracle = jnp.bool_(isinstance(belief, str) and belief == TRUE_MANEUVERS)
        if self.oracle:
            belief = [1.0 / self.M] * self.M  # replaced per agent in the kernel
        if belief is not None and (len(belief) != self.M or abs(sum(belief) - 1.0) > 1e-6 or min(belief) < 0):
            raise ValueError(f"planner {spec.name!r}: belief {list(belief)} is not a distribution over "
                             f"{self.M} maneuvers")
        self.fixed = jnp.bool_(belief is not None)
        self.target = jnp.full((self.M,), 1.0 / self.M, jnp.float32) if belief is None else jnp.asarray(belief, jnp.float32)
        self.kernels = _compiled(cfg, trial_mesh(devices))
        self.draws = estimator_nodes(cfg.risk.estimator, jax.random.PRNGKey(cfg.risk.seed), self.n,
                                     cfg.intent.max_branches, cfg.risk.resolution)
        self.futures = futures(model, RecognizerSettings.from_config(cfg))
        self._accel_rule = jax.jit(self._acceleration_rule)
        self.uniform_prior = uniform_log_prior(model.lib)

    # ----------------------------------------------------------- baselines
    def _acceleration_rule(self, states, committed):
        """(B,) actions of the acceleration-based baseline and the updated commitment."""
        dt = self.sc.dt
        hist = states.history[:, 1]  # (B, W, 2) of the (single) agent
        speed = jnp.linalg.norm(jnp.diff(hist[:, -3:], axis=1), axis=-1) / dt  # (B, 2)
        accel = (speed[:, 1] - speed[:, 0]) / dt
        passed = hist[:, -1, 1] < -self.cfg.world.safety_distance_m  # beyond the conflict point (y = 0)
        started = states.t > 2 * dt  # the first two differences include the extrapolated history
        turn = committed | passed | (started & (accel < self.cfg.experiment.acceleration_threshold_mps2))
        return turn.astype(jnp.int32), turn

    # ---------------------------------------------------------------- run
    def initial_beliefs(self, b: int):
        """(log_prior (b, n, M, L), hold (b, n) int32): every agent's filter state before its first
        window (uniform prior, not flagged)."""
        log_prior = jnp.broadcast_to(self.uniform_prior, (b, self.n) + self.uniform_prior.shape)
        return log_prior, jnp.zeros((b, self.n), jnp.int32)

    def perceive(self, states, log_prior, hold):
        """One batched perception step of every agent (``Kernels.perceive``) with this loop's
        model and planner belief: the :class:`jaxrisk.intent.perception.Perception` (B, n)."""
        return self.kernels.perceive(self.model, states, log_prior, hold, self.fixed, self.target, self.oracle)

    def search_job(self) -> SearchJob:
        solver = self.planner.solver if isinstance(self.planner, SearchPlanner) else self.cfg.planner.solver
        opts = {"max_expansions": self.cfg.planner.max_expansions} if solver == "rao_star" else {}
        return SearchJob(problem_args(self.cfg, self.sc), self.spec.risk_bound, solver, opts, str(self.cfg.planner.fallback))

    def run(self, keys, progress=None) -> TrialLog:
        """Run B trials (keys (B,) PRNG keys) to completion; ``progress(steps_done)`` per step."""
        b = keys.shape[0]
        sc = self.sc
        t_max = sc.max_steps
        log = TrialLog(b, t_max, self.n, self.M, sc.num_vehicles)
        states = self.kernels.reset(keys)
        log.positions[:, 0] = np.asarray(self.kernels.positions(states))
        log_prior, hold = self.initial_beliefs(b)
        committed = jnp.zeros((b,), bool)
        planner = self.planner is not None
        job = self.search_job() if planner else None
        builtin = isinstance(self.planner, SearchPlanner)
        # A plug-in plans in this process: its class need not be importable by a worker.
        search = worker_pool(self.search_workers).submit if builtin and self.search_workers > 0 else _run_now
        plan = solve_piece if builtin else getattr(self.planner, "plan", None)
        k = 0
        fetch = lambda st, br, rows: jax.device_get(self.kernels.tables(st, br, jnp.asarray(rows), self.draws,
                                                                        self.futures))
        with ThreadPoolExecutor(max_workers=TABLE_WORKERS) as threads:
            for k in range(t_max):
                live = ~np.asarray(states.done)
                if not live.any():
                    break
                live_idx = np.flatnonzero(live)
                t0 = time.perf_counter()
                seen = self.perceive(states, log_prior, hold)
                log_prior, branches, probs, hold = seen.log_post, seen.branches, seen.maneuver_probs, seen.hold
                actions = np.array(self.kernels.fallback(states), np.int32)
                pieces = []
                if planner:
                    pieces = [(rows, threads.submit(fetch, states, branches, padded))
                              for rows, padded in table_pieces(live_idx)]
                else:
                    acc_actions, committed = self._accel_rule(states, committed)
                    actions = np.asarray(acc_actions, np.int32)
                log.maneuver_probs[live, k] = np.asarray(probs)[live]
                log.flagged[live, k] = np.asarray(seen.flagged)[live]
                log.jax_ms[k] = (time.perf_counter() - t0) * 1e3
                searches = []
                for rows, built in pieces:  # pieces in order, each searched as soon as it is built
                    t0 = time.perf_counter()
                    tables = built.result()
                    log.jax_ms[k] += (time.perf_counter() - t0) * 1e3
                    searches.append((rows, search(plan, tables, len(rows), job)))
                for rows, found in searches:
                    for i, (ok, action, er, ms, nodes, pruned) in zip(rows, found.result()):
                        log.search_ms[i, k], log.nodes_expanded[i, k], log.pruned_mass[i, k] = ms, nodes, pruned
                        if ok:
                            actions[i], log.feasible[i, k], log.exec_risk[i, k] = action, True, er
                        elif action is not None:  # the planner's own fallback (planner.fallback)
                            actions[i] = action
                if not planner:
                    log.feasible[live_idx, k] = True
                log.action[live_idx, k] = actions[live_idx]
                states = self.kernels.step(states, jnp.asarray(actions))
                log.positions[:, k + 1] = np.asarray(self.kernels.positions(states))
                if progress is not None:
                    progress(1)
        return log.finish(states, k + 1)
