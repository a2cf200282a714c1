"""The online planning loop (paper Alg. 2), batched across trials in lock-step.

At each control period, for all B trials at once: one jitted call filters and predicts every
agent from its observation window, jitted calls roll out the ego's action sequences and
build the risk tables of the live trials (in pieces, ``TABLE_PIECE``), the host-side planner
(RAO* or the exact solver) runs once per live trial in worker processes as soon as its piece
is built, and one jitted call steps the world. Finished trials (goal, near collision, time
limit) are frozen by the world and cost neither risk-table nor planner time.

Planners (names of the paper's Table 1):

- ``ours``: intent recognition + RAO* under the risk bound; ``ours_exact``: the exact solver.
- ``conservative``: the same planner and risk model with the agents' maneuver distribution
  fixed at uniform; the clock within each maneuver is still estimated from the window.
- ``risky``: the same with the distribution fixed at the most favourable maneuver (left
  turn: ``slow_down``; lane change: ``keep_lane``).
- ``acceleration_based`` (left turn): no planner; turn once the agent's measured
  acceleration falls below ``experiment.acceleration_threshold_mps2`` or once it has passed
  the conflict point, and keep turning after that.

Fallback: when the planner finds no policy within the bound, the ego takes
``Scenario.fallback_action`` (stop, or finish a turn already begun; keep lane with car
following) and the step is counted.
"""

from __future__ import annotations

import functools
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from ..config import ScenarioConfig
from ..intent.filter import IntentModel, filter_step, maneuver_probabilities, uniform_log_prior
from ..intent.from_config import horizon_steps
from ..intent.predict import predict
from ..planner.search import solve
from ..planner.vehicle import PlanningTables, VehicleProblem, make_planning_tables, problem_args
from ..planner.workers import worker_pool
from ..risk.tables import estimator_nodes
from ..world.scenario import Scenario

PLANNERS = ("ours", "ours_exact", "conservative", "risky", "acceleration_based")
FAVOURABLE = {"left_turn": "slow_down", "lane_change": "keep_lane"}
OUTCOMES = ("success", "near_collision", "timeout")

TABLE_PIECE = 32
"""Live trials per risk-table call. XLA runs each call on one core and the search is host-side
Python, so the work of a step is spread over the cores: worker threads build the tables of later
pieces while worker processes search the pieces already built (on a 2-core CPU the lane-change
Table 1 went from 970 s to 464 s). A piece is padded to a power of two, so a sweep compiles at most
log2(TABLE_PIECE) + 1 table shapes. The numbers do not depend on the split (tested)."""
TABLE_WORKERS = 2
SEARCH_WORKERS = 2
"""Processes that run the host-side search (``planner.workers``; 0: in the calling process)."""


class SearchJob(NamedTuple):
    """What a search worker needs besides the tables: ``VehicleProblem`` keyword arguments,
    the risk bound, the solver's name and its options."""

    problem_args: dict
    risk_bound: float
    solver: str
    options: dict


def solve_piece(tables: PlanningTables, count: int, job: SearchJob) -> list[tuple]:
    """Search rows 0..count-1 of a piece's host-side tables; per row (feasible, action,
    exec_risk, wall_ms, nodes_expanded, pruned_mass). Module-level, so worker processes can
    run it."""
    out = []
    for r in range(count):
        problem = VehicleProblem(jax.tree.map(lambda x: x[r], tables), **job.problem_args)
        res = solve(problem, job.risk_bound, job.solver, **job.options)
        out.append((res.feasible and res.action is not None, res.action, res.exec_risk,
                    res.wall_time_s * 1e3, res.nodes_expanded, problem.pruned_mass))
    return out


def _run_now(fn, *args) -> Future:
    """``fn(*args)`` in this process, as an already finished future (``search_workers=0``)."""
    done = Future()
    done.set_result(fn(*args))
    return done


def table_pieces(live_rows: np.ndarray, piece: int | None = None):
    """[(rows, padded)]: the live trial indices in consecutive pieces of at most ``piece``
    (default ``TABLE_PIECE``), each with its rows padded (repeating its first) to a power of two."""
    piece = piece or TABLE_PIECE
    out = []
    for start in range(0, len(live_rows), piece):
        rows = live_rows[start:start + piece]
        size = 1 << int(np.ceil(np.log2(len(rows))))
        out.append((rows, np.concatenate([rows, np.full(size - len(rows), rows[0])])))
    return out


@dataclass(frozen=True)
class PlannerSpec:
    """A planner of Table 1 and its risk bound (None for ``acceleration_based``)."""

    name: str
    risk_bound: float | None = None

    def __post_init__(self):
        if self.name not in PLANNERS:
            raise ValueError(f"unknown planner {self.name!r}; expected one of {PLANNERS}")
        if self.name == "acceleration_based":
            object.__setattr__(self, "risk_bound", None)
        elif self.risk_bound is None or not 0.0 <= self.risk_bound <= 1.0:
            raise ValueError(f"planner {self.name!r} needs a risk bound in [0, 1], got {self.risk_bound}")

    @property
    def label(self) -> str:
        return self.name if self.risk_bound is None else f"{self.name} (Delta={self.risk_bound:g})"


class TrialLog:
    """Host-side record of B trials over at most T control periods (numpy arrays).

    Per step (B, T): action int8 (-1 once finished), exec_risk float32 (the chosen policy's
    execution risk; NaN when none), feasible bool, search_ms float32, nodes_expanded int32,
    pruned_mass float32 (joint branch mass dropped by epsilon in the search).
    maneuver_probs (B, T, n, M) float32: recognised maneuver probabilities the planner used.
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


def fixed_maneuver_posterior(log_post, mask, target):
    """Replace the maneuver marginal of log_post (M, L) by ``target`` (M,), keeping each
    maneuver's clock distribution; a maneuver with no finite state gets uniform clocks."""
    row = logsumexp(log_post, axis=1, keepdims=True)
    uniform = jnp.where(mask, -jnp.log(jnp.sum(mask, axis=1, keepdims=True)), -jnp.inf)
    cond = jnp.where(jnp.isfinite(row), log_post - row, uniform)
    return cond + jnp.log(target)[:, None]


@functools.lru_cache(maxsize=4)
def _compiled(cfg: ScenarioConfig):
    """The jitted kernels of a scenario, shared by every planner spec (one compilation per
    config and model shape rather than per sweep row): perceive, tables, step, reset,
    positions, fallback."""
    sc = Scenario(cfg)
    intent = cfg.intent
    h = horizon_steps(cfg)

    def one_agent(model, log_prior, window, fixed, target):
        fr = filter_step(model, log_prior, window, intent.scheme)
        used = jnp.where(fixed, fixed_maneuver_posterior(fr.log_post, model.lib.mask, target), fr.log_post)
        pred = predict(model, used, window, h, intent.epsilon, intent.max_branches)
        return fr.log_post, pred, maneuver_probabilities(used), fr.fallback

    def perceive(model, states, log_prior, fixed, target):
        agent = lambda p, w: one_agent(model, p, w, fixed, target)
        return jax.vmap(jax.vmap(agent))(log_prior, states.history[:, 1:])

    build = make_planning_tables(sc, cfg.planner.horizon, cfg.planner.decision_clocks)

    def tables(states, preds, rows, draws):
        picked = jax.tree.map(lambda x: x[rows], (states, preds))
        return jax.lax.map(lambda x: build(x[0], x[1], draws), picked)

    return (jax.jit(perceive), jax.jit(tables), jax.jit(jax.vmap(sc.step)), jax.jit(jax.vmap(sc.reset)),
            jax.jit(jax.vmap(sc.positions)), jax.jit(jax.vmap(sc.fallback_action)))


class ClosedLoop:
    """Batched closed-loop trials of one planner on one scenario."""

    def __init__(self, cfg: ScenarioConfig, model: IntentModel, spec: PlannerSpec,
                 search_workers: int = SEARCH_WORKERS):
        self.cfg, self.model, self.spec = cfg, model, spec
        self.search_workers = search_workers
        self.sc = sc = Scenario(cfg)
        self.n, self.M = sc.n_agents, len(sc.maneuvers)
        p = cfg.planner
        self.H, self.c = p.horizon, p.decision_clocks
        if spec.name == "acceleration_based" and cfg.kind != "left_turn":
            raise ValueError("acceleration_based is defined for the left turn only")
        if spec.name == "conservative":
            target = jnp.full((self.M,), 1.0 / self.M)
        elif spec.name == "risky":
            target = jnp.zeros((self.M,)).at[sc.maneuvers.index(FAVOURABLE[cfg.kind])].set(1.0)
        else:
            target = None
        self.fixed = jnp.bool_(target is not None)
        self.target = jnp.full((self.M,), 1.0 / self.M) if target is None else target
        self._perceive, self._tables, self._step, self._reset, self._positions, self._fallback = _compiled(cfg)
        self.draws = estimator_nodes(cfg.risk.estimator, jax.random.PRNGKey(cfg.risk.seed), self.n,
                                     cfg.intent.max_branches, cfg.risk.resolution)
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
    def search_job(self) -> SearchJob:
        solver = "exact" if self.spec.name == "ours_exact" else "rao_star"
        opts = {"max_expansions": self.cfg.planner.max_expansions} if solver == "rao_star" else {}
        return SearchJob(problem_args(self.cfg, self.sc), self.spec.risk_bound, solver, opts)

    def run(self, keys, progress=None) -> TrialLog:
        """Run B trials (keys (B,) PRNG keys) to completion; ``progress(steps_done)`` per step."""
        b = keys.shape[0]
        sc = self.sc
        t_max = sc.max_steps
        log = TrialLog(b, t_max, self.n, self.M, sc.num_vehicles)
        states = self._reset(keys)
        log.positions[:, 0] = np.asarray(self._positions(states))
        log_prior = jnp.broadcast_to(self.uniform_prior, (b, self.n) + self.uniform_prior.shape)
        committed = jnp.zeros((b,), bool)
        planner = self.spec.name != "acceleration_based"
        job = self.search_job() if planner else None
        search = worker_pool(self.search_workers).submit if planner and self.search_workers > 0 else _run_now
        k = 0
        fetch = lambda st, pr, rows: jax.device_get(self._tables(st, pr, jnp.asarray(rows), self.draws))
        with ThreadPoolExecutor(max_workers=TABLE_WORKERS) as threads:
            for k in range(t_max):
                live = ~np.asarray(states.done)
                if not live.any():
                    break
                live_idx = np.flatnonzero(live)
                t0 = time.perf_counter()
                log_prior, preds, probs, _ = self._perceive(self.model, states, log_prior, self.fixed, self.target)
                actions = np.array(self._fallback(states), np.int32)
                pieces = []
                if planner:
                    pieces = [(rows, threads.submit(fetch, states, preds, padded))
                              for rows, padded in table_pieces(live_idx)]
                else:
                    acc_actions, committed = self._accel_rule(states, committed)
                    actions = np.asarray(acc_actions, np.int32)
                log.maneuver_probs[live, k] = np.asarray(probs)[live]
                log.jax_ms[k] = (time.perf_counter() - t0) * 1e3
                searches = []
                for rows, built in pieces:  # pieces in order, each searched as soon as it is built
                    t0 = time.perf_counter()
                    tables = built.result()
                    log.jax_ms[k] += (time.perf_counter() - t0) * 1e3
                    searches.append((rows, search(solve_piece, tables, len(rows), job)))
                for rows, found in searches:
                    for i, (ok, action, er, ms, nodes, pruned) in zip(rows, found.result()):
                        log.search_ms[i, k], log.nodes_expanded[i, k], log.pruned_mass[i, k] = ms, nodes, pruned
                        if ok:
                            actions[i], log.feasible[i, k], log.exec_risk[i, k] = action, True, er
                if not planner:
                    log.feasible[live_idx, k] = True
                log.action[live_idx, k] = actions[live_idx]
                states = self._step(states, jnp.asarray(actions))
                log.positions[:, k + 1] = np.asarray(self._positions(states))
                if progress is not None:
                    progress(1)
        return log.finish(states, k + 1)
