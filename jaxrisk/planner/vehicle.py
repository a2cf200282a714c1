"""The vehicle CC-POMDP of the paper, built on precomputed risk tables.

One jitted call (the builder from ``make_planning_tables``) rolls out the ego for all P = A^H
action sequences and builds the risk tables for all agents; the host-side ``VehicleProblem``
then exposes them to the search (``search.CCProblem``) with no arithmetic beyond products and
sums. ``vehicle_problem`` fills its parameters from a configuration.

Tree. A node ``(d, e, g)`` is the belief after d decision steps: ``e`` is the base-A code of
the ego's first d actions and ``g`` the per-agent base-M codes of the agents' maneuver labels
in steps 0..d-1. OR nodes choose the ego's next action a; the AND node branches over the
agents' joint labels during step d. Agents are independent given their labels, so a joint
branch's probability is the product of per-agent conditional probabilities
``P(g'_j | g_j, no near collision with j so far)`` (``RiskTable.prefix_surv_prob``, which makes
the recursion exact for the Monte Carlo mixture), and its node risk is
``1 - prod_j (1 - step_risk[j, p, d, g'_j])``.

Pruning. Joint branches below ``epsilon`` are dropped and the rest renormalised (so every AND
node's outcomes sum to 1 and the search sees no missing mass), as the paper sets unlikely
discrete states to zero; the largest mass dropped at any AND node is reported in
``VehicleProblem.pruned_mass``, and the prediction's own pruned mass, renormalised away the same
way by the conditional probabilities, in ``prediction_pruned_mass``, so a caller can see how
much the risk estimate ignores.

Costs. Action a costs ``action_costs[a] * T`` with T the decision step (s). A horizon leaf
is worth ``min_rate * max(0, goal - s_leaf) / v_max`` (time still to drive at the top speed
and the cheapest rate); the interior heuristic ``min_rate * max((H - d) T, (goal - s) / v_max)``
never over-estimates the remaining cost, since each remaining step costs at least
``min_rate * T`` and the ego cannot advance faster than ``v_max``.
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import time
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..risk.tables import RiskTable, ellipse_to_disk, risk_tables_batched
from ..world.scenario import Scenario, WorldState
from . import compiled
from .problem import SearchResult, failed_result, sum_left
from .registry import solve


@struct.dataclass
class PlanningTables:
    """Everything one search needs; a leading trial axis B is added by vmap.

    risk: RiskTable (n agents, P = A^H sequences, H steps, C = M^H codes).
    ego_s: (P, H) float32, ego arc length at the end of each decision step of each sequence.
    ego_s0: () float32, ego arc length now.
    valid_actions: (A,) bool, first actions that do what their name says now.
    """

    risk: RiskTable
    ego_s: jax.Array
    ego_s0: jax.Array
    valid_actions: jax.Array


def action_sequences(num_actions: int, horizon: int) -> np.ndarray:
    """(A^H, H) int32, lexicographic (first action most significant), matching risk tables."""
    return np.array(list(itertools.product(range(num_actions), repeat=horizon)), np.int32).reshape(-1, horizon)


def make_planning_tables(scenario: Scenario, horizon: int, clocks: int, batched: bool = False):
    """Jitted ``(state, branches, draws, futures) -> PlanningTables`` for one trial.

    branches: ``Branches`` with a leading agent axis (n, ...), indexing ``futures`` (the
    ``FutureTables`` they were predicted with), horizon h >= horizon * clocks; the prediction
    is gathered here, per trial, rather than stored per agent by the recognizer;
    draws: (n, S, K, 2) nodes of the configured estimator (``scenario.cfg.risk.estimator``;
    ``risk.tables.estimator_nodes``), shared by all calls (common random numbers).
    ``batched``: the builder takes B trials (states and branches with a leading B axis; the
    tables gain one). The ego rollouts, the prediction's gather and the tables are then vectorised
    over the B trials (``risk_tables_batched``) but for the estimator's loop over blocks of
    branches, which runs one trial at a time (``lax.map``): one trial's working set fits in cache.
    Without ``batched`` it is the same computation for a batch of one.
    """
    seqs = jnp.asarray(action_sequences(len(scenario.actions), horizon))
    num_maneuvers = len(scenario.maneuvers)
    along, across = scenario.cfg.world.safety_axes_m
    estimator = scenario.cfg.risk.estimator

    def rollouts(state: WorldState):
        return jax.vmap(lambda q: scenario.ego_rollout(state, q, clocks))(seqs)

    def build_batch(states, branches, draws, futures):
        paths, s = jax.vmap(rollouts)(states)
        pred = jax.vmap(jax.vmap(lambda b: b.dense(futures)))(branches)
        paths, pred = ellipse_to_disk(paths, pred, along, across)   # the world's near-collision region
        table = risk_tables_batched(paths, pred, states.mask[:, 1:], draws, across, num_maneuvers=num_maneuvers,
                                    decision_clocks=clocks, horizon=horizon, estimator=estimator)
        return PlanningTables(risk=table, ego_s=s[:, :, clocks - 1::clocks], ego_s0=states.kin.s[:, 0],
                              valid_actions=jax.vmap(scenario.ego_action_valid)(states))

    def build(state, branches, draws, futures):
        one = lambda x: x[None]
        return jax.tree.map(lambda x: x[0], build_batch(jax.tree.map(one, state), jax.tree.map(one, branches),
                                                        draws, futures))

    return jax.jit(build_batch if batched else build)


def warm_compiled(num_agents: int, num_maneuvers: int) -> None:
    """Load (or compile) the compiled searches (:mod:`jaxrisk.planner.compiled`) for ``num_agents``
    agents before anything is timed: numba types each kernel on its first use, about a second with
    their code cached on disk (several to compile)."""
    M = int(num_maneuvers)
    zeros = np.zeros(num_agents * 2 * M)
    off, hoff = np.array([0], np.int64), np.array([0, 1], np.int64)
    valid, costs = np.ones(2, bool), np.ones(2)
    compiled.leaf_sums(zeros, zeros, 0, 1, 1, M, num_agents, 0, (0,) * num_agents, 1e-4, 0.0, 0.0)
    compiled.rao_star(zeros, zeros, off, np.zeros(3), hoff, valid, costs, num_agents, 2, M, 1, 1e-4, 0.1, 10, 0.0)
    compiled.safest(zeros, zeros, off, np.zeros(3), hoff, valid, costs, num_agents, 2, M, 1, 1e-4, 0.0)


class _Prepared:
    """``VehicleProblem``'s construction for the first ``count`` rows of tables with a leading trial
    axis: the checks and the per-step arrays (float64), computed for all rows at once with the
    same elementwise operations (and sums over the last axis) as for one, then ``fill`` hands a
    problem its row."""

    def __init__(self, tables: PlanningTables, count: int, *, action_costs, decision_s: float, goal_s: float,
                 max_speed: float, num_maneuvers: int, epsilon: float):
        r = tables.risk
        rows = slice(0, count)
        step_risk = np.asarray(r.step_risk, np.float64)[rows]
        surv = np.asarray(r.prefix_surv_prob, np.float64)[rows]
        _, n, P, H, codes = step_risk.shape
        A, M = len(action_costs), int(num_maneuvers)
        ego_s = np.asarray(tables.ego_s, np.float64)[rows]
        valid = np.asarray(tables.valid_actions, bool)[rows]
        ego_s0 = np.asarray(tables.ego_s0, np.float64)[rows]
        if A ** H != P or M ** H != codes or surv.shape != step_risk.shape:
            raise ValueError(f"tables of shape {step_risk.shape[1:]} do not match A={A} actions and "
                             f"M={M} maneuvers at H={H}, or prefix_surv_prob is {surv.shape[1:]}")
        if ego_s.shape[1:] != (P, H) or valid.shape[1:] != (A,):
            raise ValueError(f"ego_s {ego_s.shape[1:]} must be (P, H) = {(P, H)} and valid_actions "
                             f"{valid.shape[1:]} must be (A,) = {(A,)}")
        if not (np.all(np.isfinite(step_risk)) and np.all(np.isfinite(surv)) and np.all(np.isfinite(ego_s))
                and np.all(np.isfinite(ego_s0))):
            raise ValueError("planning tables contain NaN or inf (step_risk, prefix_surv_prob or ego_s)")
        if np.any((step_risk < 0) | (step_risk > 1)) or np.any(surv < 0):
            raise ValueError("step_risk must lie in [0, 1] and prefix_surv_prob be >= 0")
        if not 0.0 <= epsilon < 1.0:
            raise ValueError(f"epsilon must be in [0, 1), got {epsilon}")
        if decision_s <= 0 or max_speed <= 0 or min(action_costs) <= 0:
            raise ValueError("decision_s, max_speed and every action cost must be > 0")
        self.n, self.P, self.H, self.A, self.M = n, P, H, A, M
        self.epsilon = float(epsilon)
        self.costs = tuple(float(c) * decision_s for c in action_costs)
        self.decision_s = float(decision_s)
        self.min_rate = float(min(action_costs))
        self.goal_s, self.v_max = float(goal_s), float(max_speed)
        self.ego_s0 = ego_s0.tolist()
        self.valid = valid.tolist()
        self.prediction_pruned_mass = np.asarray(r.pruned_mass, np.float64)[rows]
        self.bad_input = np.asarray(r.bad_input, bool)[rows]
        # Per step d, indexed by the ego prefix q of length d+1 (its first full sequence is
        # q * A^(H-1-d)) and the agent's parent code g at depth d-1: arrays (B, n, A^(d+1), M^d, M),
        # views into one flat row per trial for the compiled searches (``compiled``'s layout).
        shapes = [(n, A ** (d + 1), M ** d, M) for d in range(H)]
        self.offsets = np.cumsum([0] + [int(np.prod(shape)) for shape in shapes[:-1]], dtype=np.int64)
        self.cond_flat = np.empty((count, sum(int(np.prod(shape)) for shape in shapes)))
        self.safe_flat = np.empty_like(self.cond_flat)
        self.cond, self.safe = [], []
        for d, shape in enumerate(shapes):
            prefixes = slice(None, None, A ** (H - 1 - d))
            block = slice(self.offsets[d], self.offsets[d] + int(np.prod(shape)))
            cond = self.cond_flat[:, block].reshape((count,) + shape)
            safe = self.safe_flat[:, block].reshape((count,) + shape)
            w = surv[:, :, prefixes, d, : M ** (d + 1)].reshape(cond.shape)
            total = w.sum(axis=-1, keepdims=True)
            cond[...] = np.divide(w, total, out=np.zeros_like(w), where=total > 0)
            safe[...] = 1.0 - step_risk[:, :, prefixes, d, : M ** (d + 1)].reshape(safe.shape)
            self.cond.append(cond)
            self.safe.append(safe)
        # Heuristic per node depth d and ego prefix e (A^d of them), also flat per trial.
        heuristic = []
        for d in range(H + 1):
            at = ego_s0[:, None] if d == 0 else ego_s[:, :: A ** (H - d), d - 1]
            to_go = np.maximum(0.0, self.goal_s - at) / self.v_max
            heuristic.append(self.min_rate * np.maximum((H - d) * self.decision_s, to_go))
        self.heuristic = [h.tolist() for h in heuristic]
        self.heuristic_flat = np.concatenate(heuristic, axis=1)
        self.heuristic_offsets = np.cumsum([0] + [A ** d for d in range(H)], dtype=np.int64)
        self.valid_array = valid
        self.cost_array = np.asarray(self.costs)
        self.order_fits = compiled.order_fits(n, A, M, H)
        self.riskless_action = self._riskless_actions(step_risk, valid, heuristic[H])

    def _riskless_actions(self, step_risk, valid, leaf_heuristic) -> list[int | None]:
        """Per row, the first action of the cheapest ego sequence where no step risk is positive
        (None elsewhere). There every node risk is 0, so no policy's execution risk exceeds any
        bound, and since costs and leaf values depend on the ego's actions alone the optimum is the
        open-loop sequence of least ``sum of action costs + leaf heuristic``, ties to the earlier
        action (RAO*'s and the exact solver's order)."""
        riskless = ~np.any(step_risk.reshape(len(step_risk), -1) > 0.0, axis=1)
        seqs = action_sequences(self.A, self.H)
        total = np.asarray(self.costs)[seqs].sum(axis=1) + leaf_heuristic  # (rows, P)
        first = total.reshape(len(total), self.A, -1).min(axis=2)  # (rows, A)
        best = np.argmin(np.where(valid, first, np.inf), axis=1)
        return [int(a) if ok and valid[b].any() else None for b, (ok, a) in enumerate(zip(riskless, best))]

    def fill(self, problem: VehicleProblem, b: int) -> None:
        """Make ``problem`` the one of row b."""
        for name in ("n", "P", "H", "A", "M", "epsilon", "costs", "decision_s", "min_rate", "goal_s", "v_max"):
            setattr(problem, name, getattr(self, name))
        problem.ego_s0 = self.ego_s0[b]
        problem.root = (0, 0, (0,) * self.n)
        problem._root_actions = tuple(a for a in range(self.A) if self.valid[b][a])
        problem._all_actions = tuple(range(self.A))
        problem.pruned_mass = 0.0
        problem.prediction_pruned_mass = self.prediction_pruned_mass[b]
        problem.bad_input = self.bad_input[b]
        problem._cond = [c[b] for c in self.cond]
        problem._safe = [s[b] for s in self.safe]
        problem._heuristic = [h[b] for h in self.heuristic]
        problem._flat = (self.cond_flat[b], self.safe_flat[b], self.offsets, self.heuristic_flat[b],
                         self.heuristic_offsets, self.valid_array[b], self.cost_array,
                         self.n, self.A, self.M, self.H, self.epsilon)
        problem._order_fits = self.order_fits
        problem.riskless_action = self.riskless_action[b]
        problem._children = {}
        problem._risk = {}


class _Policy(Mapping):
    """The compiled RAO*'s policy, node ``(d, e, g)`` -> action, read from its arrays (nodes (k, 2 + n),
    actions (k,)) into a dict only when first looked at: the closed loop reads only the root action."""

    def __init__(self, nodes: np.ndarray, actions: np.ndarray):
        self._arrays, self._dict = (nodes, actions), None

    def _items(self) -> dict:
        if self._dict is None:
            nodes, actions = self._arrays
            self._dict = {(int(row[0]), int(row[1]), tuple(row[2:].tolist())): int(a) for row, a in zip(nodes, actions)}
        return self._dict

    def __getitem__(self, node):
        return self._items()[node]

    def __iter__(self):
        return iter(self._items())

    def __len__(self):
        return len(self._arrays[1])

    def __repr__(self):
        return repr(self._items())


class VehicleProblem:
    """``search.CCProblem`` over one trial's host-side ``PlanningTables`` (numpy arrays).

    Nodes are ``(d, e, g)`` (module docstring) with ``g`` a tuple of n ints. Construction turns
    the tables, per decision step d and ego prefix of length d+1, into each agent's
    survival-conditioned child probabilities and no-near-collision factors (float64, one
    vectorised pass); the per-node methods then only look up and multiply Python floats:
    per-agent child lists are cached, partial joint products below ``epsilon`` are dropped
    agent by agent (a product of probabilities <= 1 never grows back), and each child's node
    risk is computed with its probability and cached.

    Attributes besides the ``CCProblem`` ones: ``pruned_mass`` (largest joint mass dropped by
    the epsilon pruning at any AND node generated so far), ``prediction_pruned_mass`` (n,)
    (the recognizer's pruned mass, renormalised away by the conditional probabilities),
    ``bad_input`` (n,) bool (``RiskTable.bad_input``: those agents' risks use the conservative
    fallbacks of ``risk.tables``), ``riskless_action`` (where no step risk is positive, the first
    action of the optimal policy, which needs no search; None elsewhere).
    """

    def __init__(self, tables: PlanningTables, *, action_costs, decision_s: float, goal_s: float,
                 max_speed: float, num_maneuvers: int, epsilon: float):
        prepared = _Prepared(jax.tree.map(lambda x: np.asarray(x)[None], tables), 1, action_costs=action_costs,
                             decision_s=decision_s, goal_s=goal_s, max_speed=max_speed,
                             num_maneuvers=num_maneuvers, epsilon=epsilon)
        prepared.fill(self, 0)

    @classmethod
    def piece(cls, tables: PlanningTables, count: int, **args) -> list[VehicleProblem]:
        """The problems of rows 0..count-1 of a piece's tables (a leading trial axis), the same as
        ``cls(row's tables, **args)`` each: the tables are checked and turned into the per-step
        arrays in one vectorised pass over the rows (one trial at a time, NumPy's per-call cost on
        small arrays made construction about 80 us, a third of a lane-change search once its sums
        were compiled; about 30 us a trial here)."""
        prepared = _Prepared(tables, count, **args)
        problems = []
        for b in range(count):
            problem = cls.__new__(cls)
            prepared.fill(problem, b)
            problems.append(problem)
        return problems

    def actions(self, node):
        d = node[0]
        if d >= self.H:
            return ()
        return self._root_actions if d == 0 else self._all_actions

    def _agent_children(self, d: int, q: int, j: int, g: int):
        """[(code, P(code | g, no near collision with j before d), 1 - step risk)] of agent j in
        step d after ego prefix q (length d+1) and label prefix g; zero-probability codes dropped."""
        key = (d, q, j, g)
        kids = self._children.get(key)
        if kids is None:
            cond = self._cond[d][j, q, g].tolist()
            safe = self._safe[d][j, q, g].tolist()
            base = g * self.M
            kids = [(base + k, cond[k], safe[k]) for k in range(self.M) if cond[k] > 0.0]
            self._children[key] = kids
        return kids

    def outcomes(self, node, action):
        d, e, g = node
        q = e * self.A + action
        eps = self.epsilon
        partial = [(1.0, 1.0, ())]
        for j in range(self.n):
            kids = self._agent_children(d, q, j, g[j])
            partial = [(p * c, s * t, codes + (code,)) for p, s, codes in partial
                       for code, c, t in kids if p * c >= eps]
        kept = sum_left(p for p, _, _ in partial)
        if kept <= 0.0:
            return []
        self.pruned_mass = max(self.pruned_mass, 1.0 - kept)
        out = []
        for p, s, codes in partial:
            child = (d + 1, q, codes)
            self._risk[child] = 1.0 - s
            out.append((p / kept, child))
        return out

    def terminal_outcome_sums(self, node, action):
        """The optional ``CCProblem`` fast path at depth H - 1 (None above it): ``outcomes``'
        enumeration without building the children, their risks summed as ``risk`` would give them
        (1 - the product of the agents' no-near-collision factors) and their common heuristic.
        The ``epsilon`` pruning and ``pruned_mass`` are ``outcomes``'; the float operations are
        the same, in the same order (compiled: :func:`compiled.leaf_sums`; tests/test_vehicle.py checks the
        searches agree bit for bit)."""
        d, e, g = node
        if d + 1 < self.H:
            return None
        q = e * self.A + action
        cond, safe, off, heur, hoff = self._flat[:5]
        count, missing, weighted, value, self.pruned_mass = compiled.leaf_sums(
            cond, safe, int(off[d]), self.A ** (d + 1), self.M ** d, self.M, self.n, q, g, self.epsilon,
            heur[hoff[d + 1] + q], self.pruned_mass)
        return count, missing, weighted, value

    def compiled_rao_star(self, risk_bound: float, max_expansions: int) -> SearchResult | None:
        """The optional ``CCProblem`` fast path of ``rao_star``: the same search compiled
        (:func:`compiled.rao_star`), its result and ``pruned_mass`` the generic search's bit for bit;
        None where its node order code would not fit in an int64 (``compiled.order_fits``)."""
        if not self._order_fits:
            return None
        t0 = time.perf_counter()
        (status, action, value, er, expanded, evaluated, self.pruned_mass, nodes,
         actions) = compiled.rao_star(*self._flat, float(risk_bound), int(max_expansions), self.pruned_mass)
        if status != compiled.SOLVED:
            return failed_result(compiled.STATUS[status], expanded, evaluated, t0)
        return SearchResult(True, None if action < 0 else int(action), _Policy(nodes, actions), value, er, expanded,
                            evaluated, time.perf_counter() - t0, "solved")

    def compiled_safest(self) -> tuple[int | None, float, float]:
        """The optional ``CCProblem`` fast path of ``safest_action``, compiled
        (:func:`compiled.safest`): its result and ``pruned_mass`` the generic walk's bit for bit."""
        action, er, cost, self.pruned_mass = compiled.safest(*self._flat, self.pruned_mass)
        return (None if action < 0 else int(action)), er, cost

    def cost(self, node, action):
        return self.costs[action]

    def risk(self, node):
        cached = self._risk.get(node)
        if cached is not None:
            return cached
        d, e, g = node
        if d == 0:
            return 0.0
        q, safe = e, 1.0  # e is the ego prefix of length d, the q of step d - 1
        for j in range(self.n):
            parent, k = divmod(g[j], self.M)
            safe *= self._safe[d - 1][j, q, parent, k]
        return 1.0 - float(safe)

    def heuristic(self, node):
        return self._heuristic[node[0]][node[1]]

    def is_terminal(self, node):
        return node[0] >= self.H


def problem_args(cfg, scenario: Scenario, *, epsilon: float | None = None) -> dict:
    """``VehicleProblem`` keyword arguments (costs, decision step, goal, speed limit, maneuvers,
    epsilon) of ``cfg`` (a ``ScenarioConfig``); ``epsilon`` defaults to ``cfg.intent.epsilon``."""
    return dict(action_costs=cfg.ego.action_costs,
                decision_s=cfg.planner.decision_clocks * cfg.world.control_period_s, goal_s=scenario.goal_s,
                max_speed=cfg.world.max_speed_mps, num_maneuvers=len(scenario.maneuvers),
                epsilon=cfg.intent.epsilon if epsilon is None else epsilon)


def vehicle_problem(cfg, scenario: Scenario, tables: PlanningTables, *, epsilon: float | None = None,
                    cls=VehicleProblem) -> VehicleProblem:
    """``cls(tables, **problem_args(cfg, scenario, epsilon=epsilon))``."""
    return cls(tables, **problem_args(cfg, scenario, epsilon=epsilon))


@contextlib.contextmanager
def gc_paused():
    """Pause Python's cyclic garbage collector inside the block (reference counting still frees
    everything acyclic; the search tree's parent/child cycles wait for the next collection).

    A search allocates about ten objects per node, which triggers collections; with JAX's many
    live objects in the heap a full collection costs more than a typical search and lands on
    whichever plan triggers it.
    """
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def solve_gc_paused(problem, risk_bound: float, solver: str = "rao_star", **options) -> SearchResult:
    """``search.solve`` inside ``gc_paused()``: same result, without collector pauses."""
    with gc_paused():
        return solve(problem, risk_bound, solver, **options)
