"""Chance-constrained search over finite-horizon AND-OR trees: problem interface and RAO*.

This is the only host-side loop of the planner (DESIGN.md): it adds and multiplies numbers
that the problem hands it (probabilities, costs, node risks, heuristics, all precomputed
by jitted table builders) and does nothing else numerically.

Semantics shared by every solver of this package (``rao_star``, ``solve_exact``,
``evaluate_policy``):

* A node is *terminal* iff ``is_terminal(node)`` or ``actions(node)`` is empty. Its value is
  ``heuristic(node)`` (the terminal / horizon cost-to-go) and its execution risk ``risk(node)``.
* Outcomes with probability 0 are dropped. The others must be finite, in (0, 1], and sum to at
  most ``1 + PROB_SUM_TOL``; the missing mass ``m = max(0, 1 - sum p)`` is what the problem
  pruned (e.g. epsilon-pruned agent branches). It costs nothing and counts as failure::

      Q(b, a)  = cost(b, a) + sum_i p_i V(b_i)
      er(b, a) = min(1, r(b) + (1 - r(b)) * (m + sum_i p_i er(b_i)))

  so a risk bound met on the modelled branches is also met whatever the pruned branches do.
* A policy is feasible iff ``er(root) <= risk_bound`` with no tolerance; ``risk_bound >= 1``
  leaves the problem unconstrained. The objective is the expected cost ``V(root)``.
* Search trees are trees: a non-terminal node key may be expanded only once (policies are
  dicts keyed by node). Terminal keys may repeat.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

PROB_SUM_TOL = 1e-9
"""Slack allowed on the sum of outcome probabilities before it is reported as an error."""

SOLVERS = ("rao_star", "exact")


class CCProblem(Protocol):
    """A finite-horizon chance-constrained (PO)MDP as a tree of belief nodes.

    OR nodes are belief nodes (``root`` and every outcome child); choosing an action gives an
    AND node whose children are ``outcomes(node, action)``. Every method must be a pure
    function of its arguments (the solvers may call it more than once, in any order).
    """

    root: Hashable

    def actions(self, node: Hashable) -> Sequence[Hashable]:
        """Actions available at ``node`` in a fixed order (ties are broken by it); () => terminal."""
        ...

    def outcomes(self, node: Hashable, action: Hashable) -> Sequence[tuple[float, Hashable]]:
        """(probability, child) pairs; probabilities sum to <= 1 (missing mass = pruned, failure)."""
        ...

    def cost(self, node: Hashable, action: Hashable) -> float:
        """Immediate cost of ``action`` at ``node`` (finite)."""
        ...

    def risk(self, node: Hashable) -> float:
        """r(b) in [0, 1]: probability that reaching belief ``node`` violates the constraint."""
        ...

    def heuristic(self, node: Hashable) -> float:
        """Admissible (never over-estimating) cost-to-go; the exact value of terminal nodes."""
        ...

    def is_terminal(self, node: Hashable) -> bool:
        """True where the horizon ends or execution stops (a node with no actions is terminal too)."""
        ...


class SearchResult(NamedTuple):
    """Outcome of a chance-constrained solve (host-side Python values, not arrays).

    Fields:
      feasible:         bool, a policy with er(root) <= risk_bound was found.
      action:           the policy's action at the root, or None (infeasible, budget exhausted,
                        or terminal root).
      policy:           dict node -> action over the non-terminal nodes the policy reaches with
                        positive probability (depth-first order); {} when not feasible.
      cost:             float, expected cost V(root) of ``policy``; math.inf when not feasible.
      exec_risk:        float, er(root) of ``policy``; math.inf when not feasible.
      nodes_expanded:   int, nodes whose actions and outcomes were generated.
      node_evaluations: int, nodes whose risk and heuristic were evaluated.
      wall_time_s:      float, wall-clock seconds of the solve.
      status:           str, "solved", "infeasible" (no policy meets the bound, or RAO*'s
                        pruning found none) or "budget_exhausted" (RAO* hit max_expansions).
    """

    feasible: bool
    action: Hashable | None
    policy: dict
    cost: float
    exec_risk: float
    nodes_expanded: int
    node_evaluations: int
    wall_time_s: float
    status: str


@dataclass(frozen=True)
class ExplicitProblem:
    """A ``CCProblem`` given by tables (tests, fixtures, hand-built examples).

    Fields:
      root:            the root node.
      action_table:    node -> sequence of actions (absent or empty => terminal).
      outcome_table:   (node, action) -> sequence of (probability, child).
      cost_table:      (node, action) -> immediate cost.
      terminal:        nodes that are terminal even if ``action_table`` lists actions.
      failure:         constraint-violating nodes: risk 1.
      risk_table:      node -> r(b) for other nodes (absent => 0).
      heuristic_table: node -> admissible cost-to-go / terminal value (absent => 0).
    """

    root: Hashable
    action_table: Mapping[Hashable, Sequence[Hashable]]
    outcome_table: Mapping[tuple[Hashable, Hashable], Sequence[tuple[float, Hashable]]]
    cost_table: Mapping[tuple[Hashable, Hashable], float]
    terminal: frozenset = frozenset()
    failure: frozenset = frozenset()
    risk_table: Mapping[Hashable, float] = field(default_factory=dict)
    heuristic_table: Mapping[Hashable, float] = field(default_factory=dict)

    def actions(self, node):
        return () if node in self.terminal else tuple(self.action_table.get(node, ()))

    def outcomes(self, node, action):
        return tuple(self.outcome_table[(node, action)])

    def cost(self, node, action):
        return float(self.cost_table[(node, action)])

    def risk(self, node):
        return 1.0 if node in self.failure else float(self.risk_table.get(node, 0.0))

    def heuristic(self, node):
        return float(self.heuristic_table.get(node, 0.0))

    def is_terminal(self, node):
        return node in self.terminal or not self.action_table.get(node)


# ----------------------------------------------------------------------------------------
# Checked access to a problem (shared by all solvers so they read it identically).


def check_risk_bound(risk_bound: float) -> float:
    delta = float(risk_bound)
    if math.isnan(delta) or delta < 0.0:
        raise ValueError(f"risk_bound must be a number >= 0, got {risk_bound!r}")
    return delta


def node_risk(problem: CCProblem, node: Hashable) -> float:
    r = float(problem.risk(node))
    if not 0.0 <= r <= 1.0:  # also rejects NaN
        raise ValueError(f"risk({node!r}) = {r!r} is not a probability in [0, 1]")
    return r


def node_heuristic(problem: CCProblem, node: Hashable) -> float:
    h = float(problem.heuristic(node))
    if not math.isfinite(h):
        raise ValueError(f"heuristic({node!r}) = {h!r} is not finite")
    return h


def action_cost(problem: CCProblem, node: Hashable, action: Hashable) -> float:
    c = float(problem.cost(node, action))
    if not math.isfinite(c):
        raise ValueError(f"cost({node!r}, {action!r}) = {c!r} is not finite")
    return c


def checked_outcomes(
    problem: CCProblem, node: Hashable, action: Hashable
) -> tuple[list[float], list[Hashable], float]:
    """(probabilities, children, missing mass) of (node, action), zero-probability outcomes dropped."""
    probs, children = [], []
    for p, child in problem.outcomes(node, action):
        p = float(p)
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"outcome probability {p!r} of ({node!r}, {action!r}) -> {child!r} is not in [0, 1]")
        if p > 0.0:
            probs.append(p)
            children.append(child)
    total = sum(probs)
    if total > 1.0 + PROB_SUM_TOL:
        raise ValueError(f"outcome probabilities of ({node!r}, {action!r}) sum to {total!r} > 1")
    return probs, children, max(0.0, 1.0 - total)


def combine_risk(r: float, missing: float, weighted_child_risk: float) -> float:
    """er(b, a) from r(b), the pruned mass and sum_i p_i er(b_i); clipped to a probability."""
    return min(1.0, r + (1.0 - r) * (missing + weighted_child_risk))


class TreeGuard:
    """Rejects a non-terminal node key expanded twice: the policy dict could not tell them apart."""

    def __init__(self):
        self._seen = set()

    def expanding(self, key: Hashable) -> None:
        if key in self._seen:
            raise ValueError(f"node {key!r} is reached by two paths; the problem must be a tree")
        self._seen.add(key)


def evaluate_policy(problem: CCProblem, policy: Mapping[Hashable, Hashable]) -> tuple[float, float]:
    """(expected cost, execution risk) of ``policy`` from ``problem.root``.

    Raises ValueError when the policy leaves a reachable non-terminal node without an action.
    """

    def walk(node):
        r = node_risk(problem, node)
        if problem.is_terminal(node) or not problem.actions(node):
            return node_heuristic(problem, node), r
        if node not in policy:
            raise ValueError(f"policy has no action for reachable non-terminal node {node!r}")
        action = policy[node]
        probs, children, missing = checked_outcomes(problem, node, action)
        cost, weighted = action_cost(problem, node, action), 0.0
        for p, child in zip(probs, children):
            child_cost, child_risk = walk(child)
            cost += p * child_cost
            weighted += p * child_risk
        return cost, combine_risk(r, missing, weighted)

    return walk(problem.root)


def failed_result(status: str, expanded: int, evaluations: int, t0: float) -> SearchResult:
    return SearchResult(False, None, {}, math.inf, math.inf, expanded, evaluations,
                        time.perf_counter() - t0, status)


# ----------------------------------------------------------------------------------------
# RAO* (Santana, Thiebaux, Williams, AAAI 2016) on a tree.


class _Node:
    """One belief (OR) node of the explicit search tree."""

    __slots__ = ("key", "parent_edge", "prob", "reach", "order", "risk", "value", "er",
                 "terminal", "expanded", "dead", "edges", "best")

    def __init__(self, key, parent_edge, prob, reach, order, risk, value, terminal):
        self.key = key
        self.parent_edge = parent_edge  # _Edge leading here (None at the root)
        self.prob = prob                # outcome probability from the parent AND node
        self.reach = reach              # product of outcome probabilities from the root
        self.order = order              # (action index, outcome index) path: tie-break key
        self.risk = risk                # r(b)
        self.value = value              # admissible cost-to-go estimate (exact once solved)
        self.er = risk                  # admissible execution-risk estimate: er(b) >= r(b)
        self.terminal = terminal
        self.expanded = False
        self.dead = False               # no action can meet this node's risk bound
        self.edges = []                 # surviving (not risk-pruned) actions
        self.best = None                # selected _Edge


class _Edge:
    """One action (AND node) of an expanded belief node."""

    __slots__ = ("parent", "index", "action", "cost", "missing", "probs", "children", "leaf_sums")

    def __init__(self, parent, index, action, cost, missing, probs):
        self.parent = parent
        self.index = index              # position in actions(parent): last tie-break
        self.action = action
        self.cost = cost
        self.missing = missing
        self.probs = probs
        self.children = []
        # (sum_i p_i r(b_i), sum_i p_i h(b_i)) when every child is terminal: those never change,
        # so the edge keeps their sums and no child nodes (see _RaoStar._expand).
        self.leaf_sums = None


def _edge_sums(edge):
    """(sum_i p_i er(b_i), sum_i p_i V(b_i)) over an edge's children, or None when one is dead.

    One pass over the children (the search's inner loop); the sums run left to right from 0, as
    sum() would, so they equal ``leaf_sums`` formed at expansion for all-terminal edges."""
    if edge.leaf_sums is not None:
        return edge.leaf_sums
    weighted = value = 0.0
    for p, c in zip(edge.probs, edge.children):
        if c.dead:
            return None
        weighted += p * c.er
        value += p * c.value
    return weighted, value


class _RaoStar:
    """Search state of one ``rao_star`` call.

    Invariant: every unexpanded non-terminal node of the best partial policy has an entry in
    ``heap`` (stale entries are skipped when popped). Nodes are expanded one at a time, the
    most probable fringe node first (ties: depth-first action/outcome order), so the risk
    bound of each expanded node is computed from values that are all up to date.
    """

    def __init__(self, problem: CCProblem, delta: float):
        self.problem = problem
        self.delta = delta
        self.guard = TreeGuard()
        self.expansions = 0
        self.evaluations = 0
        self.heap = []
        self.pushes = 0
        self.root = self._new_node(problem.root, None, 1.0, 1.0, ())
        self._push(self.root)

    def _new_node(self, key, parent_edge, prob, reach, order):
        self.evaluations += 1
        return _Node(key, parent_edge, prob, reach, order, node_risk(self.problem, key),
                     node_heuristic(self.problem, key), bool(self.problem.is_terminal(key)))

    def _push(self, node):
        self.pushes += 1  # unique counter: heap entries never compare nodes
        heapq.heappush(self.heap, (-node.reach, node.order, self.pushes, node))

    def _push_fringe(self, edge):
        stack = [edge]
        while stack:
            for child in stack.pop().children:
                if child.terminal:
                    continue
                if not child.expanded:
                    self._push(child)
                elif child.best is not None:
                    stack.append(child.best)

    def _on_policy(self, node):
        while node.parent_edge is not None:
            if node.parent_edge.parent.best is not node.parent_edge:
                return False
            node = node.parent_edge.parent
        return True

    def _path_bounds(self, node):
        """Root-to-``node`` path and RAO*'s risk bound Delta at each node of it.

        Delta_child = (Delta' - m - sum_{siblings j} p_j er(b_j)) / p_child with
        Delta' = (Delta(b) - r(b)) / (1 - r(b)), capped at 1 (a bound >= 1 constrains nothing).
        """
        path = [node]
        while path[-1].parent_edge is not None:
            path.append(path[-1].parent_edge.parent)
        path.reverse()
        bounds = [self.delta]
        for child in path[1:]:
            bound, edge = bounds[-1], child.parent_edge
            if bound >= 1.0:
                bounds.append(1.0)
                continue
            parent_risk = edge.parent.risk
            if parent_risk >= 1.0:
                # Along the policy er <= bound, so this only happens through rounding: the
                # parent fails for certain and no child behaviour can meet its bound.
                bounds.append(-math.inf)
                continue
            available = (bound - parent_risk) / (1.0 - parent_risk)
            siblings = edge.missing + sum(p * c.er for p, c in zip(edge.probs, edge.children) if c is not child)
            bounds.append(min(1.0, (available - siblings) / child.prob))
        return path, bounds

    def _expand(self, node, bound):
        self.expansions += 1
        actions = tuple(self.problem.actions(node.key))
        if not actions:
            node.terminal = True  # its value h(b) and risk r(b) are already final
            return
        self.guard.expanding(node.key)
        node.expanded = True
        for index, action in enumerate(actions):
            probs, keys, missing = checked_outcomes(self.problem, node.key, action)
            edge = _Edge(node, index, action, action_cost(self.problem, node.key, action), missing, probs)
            if all(self.problem.is_terminal(key) for key in keys):
                # The common case at the horizon: the children's values and risks are final, so
                # only their sums are kept (same left-to-right sums as the backup would form).
                weighted = value = 0.0
                for p, key in zip(probs, keys):
                    weighted += p * node_risk(self.problem, key)
                    value += p * node_heuristic(self.problem, key)
                self.evaluations += len(keys)
                edge.leaf_sums = (weighted, value)
            else:
                edge.children = [
                    self._new_node(key, edge, p, node.reach * p, node.order + ((index, slot),))
                    for slot, (p, key) in enumerate(zip(probs, keys))
                ]
                weighted = sum(p * c.er for p, c in zip(probs, edge.children))
            # Admissible er(b, a) already over the bound: RAO* discards the action for good.
            if combine_risk(node.risk, missing, weighted) <= bound:
                node.edges.append(edge)

    def _backup(self, node, bound):
        """Bellman backup over the actions that meet ``bound``."""
        best, best_key = None, None
        for edge in node.edges:
            sums = _edge_sums(edge)
            if sums is None:
                continue
            weighted, value = sums
            er = combine_risk(node.risk, edge.missing, weighted)
            if er > bound:
                continue
            key = (edge.cost + value, er, edge.index)  # lower cost, then lower risk, then earlier action
            if best_key is None or key < best_key:
                best, best_key = edge, key
        if best is None:
            node.dead, node.value, node.er, node.best = True, math.inf, 1.0, None
        else:
            node.value, node.er = best_key[0], best_key[1]
            if best is not node.best:
                node.best = best
                self._push_fringe(best)

    def run(self, max_expansions: int) -> str:
        while self.heap:
            node = heapq.heappop(self.heap)[-1]
            if node.expanded or node.terminal or not self._on_policy(node):
                continue
            if self.expansions >= max_expansions:
                return "budget_exhausted"
            path, bounds = self._path_bounds(node)
            self._expand(node, bounds[-1])
            if node.terminal:
                continue
            # As in RAO*'s update-policy, the node and all its ancestors are backed up, bottom
            # up. Their bounds are still current: they depend only on nodes outside its subtree.
            for ancestor, bound in zip(reversed(path), reversed(bounds)):
                self._backup(ancestor, bound)
            if self.root.dead:
                return "infeasible"
        if self.root.dead or self.root.er > self.delta:
            return "infeasible"
        return "solved"

    def policy(self):
        policy, stack = {}, [self.root]
        while stack:
            node = stack.pop()
            if node.best is not None:
                policy[node.key] = node.best.action
                stack.extend(reversed(node.best.children))
        return policy


def rao_star(problem: CCProblem, risk_bound: float, *, max_expansions: int = 100_000) -> SearchResult:
    """RAO*: best-first AND-OR search for the cheapest policy with er(root) <= risk_bound.

    Faithful to Santana et al. (2016): the best partial policy's fringe is expanded (one node
    at a time, most probable first, ties by depth-first action/outcome order); an unexpanded
    node's execution risk is estimated admissibly by r(b); each expanded node gets the risk
    bound propagated from the root along the current policy (``_RaoStar._path_bounds``);
    actions whose admissible er already exceeds it are discarded permanently; values are
    backed up to the root by Bellman backups over the actions meeting the node's bound
    (ties: lower cost, then lower risk, then earlier action). A node with no such action is
    dead (value inf) and so is every action leading to it.

    Because the bound is split greedily between siblings in expansion order, RAO* is neither
    complete nor optimal under a binding risk bound (see the regression fixture in
    tests/test_search.py; ``solve_exact`` gives the true optimum); with ``risk_bound >= 1``
    and an admissible heuristic it returns the optimum. It never returns a policy whose
    execution risk exceeds ``risk_bound``: it reports ``feasible=False`` instead.

    Args:
      problem: a ``CCProblem`` (tree-structured, finite).
      risk_bound: Delta >= 0.
      max_expansions: expansion budget; when hit, the result is ``status="budget_exhausted"``
        with ``feasible=False`` (a partial policy carries no risk guarantee).
    """
    delta = check_risk_bound(risk_bound)
    if not isinstance(max_expansions, int) or max_expansions < 0:
        raise ValueError(f"max_expansions must be an int >= 0, got {max_expansions!r}")
    t0 = time.perf_counter()
    search = _RaoStar(problem, delta)
    status = search.run(max_expansions)
    if status != "solved":
        return failed_result(status, search.expansions, search.evaluations, t0)
    root = search.root
    return SearchResult(True, root.best.action if root.best is not None else None, search.policy(),
                        root.value, root.er, search.expansions, search.evaluations,
                        time.perf_counter() - t0, "solved")


def solve(problem: CCProblem, risk_bound: float, solver: str = "rao_star", **options) -> SearchResult:
    """Dispatch to a solver by name: "rao_star" (``rao_star``) or "exact" (``solve_exact``)."""
    if solver == "rao_star":
        return rao_star(problem, risk_bound, **options)
    if solver == "exact":
        from jaxrisk.planner.exact import solve_exact  # exact.py imports this module

        return solve_exact(problem, risk_bound, **options)
    raise ValueError(f"unknown solver {solver!r}; expected one of {SOLVERS}")
