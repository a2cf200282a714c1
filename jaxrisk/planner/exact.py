"""Exact finite-horizon CC-MDP solver: dynamic programming over Pareto frontiers.

A child's share of the risk bound is not fixed in advance (it depends on what its siblings
spend), so instead of one value per node the solver keeps, per subtree, every deterministic
policy that is not dominated in (expected cost, execution risk). Same model semantics as
``jaxrisk.planner.problem`` (terminal values, pruned mass as failure, er formula).

* terminal node: the single point (h(b), r(b));
* AND node (b, a): Minkowski sum of the children's frontiers weighted by p_i, plus cost(b, a),
  combined one child at a time and pruned after each child (dominance in (cost, sum p er)
  is preserved by adding the remaining children, and er is increasing in that sum);
* OR node: union of its actions' frontiers, pruned.

Besides Pareto dominance, only provably safe pruning is used. A first pass over the whole
tree computes every node's minimum achievable cost and execution risk. For any policy
through a point q at node b, er(root) >= F(b) + w(b) er(q) and V(root) >= G(b) + wc(b) cost(q),
where w, wc are path weights and F, G what the path and the off-path siblings (at their
minima) must contribute. A point is dropped when the first exceeds the risk bound, or the
second the cost U of a known feasible policy (the cheapest of: the min-risk policy, the
min-cost policy and RAO*'s policy re-evaluated on the tree, among those within the bound), by
more than a slack that rounding cannot reach.
"""

from __future__ import annotations

import math
import time

from .problem import (
    CCProblem,
    SearchResult,
    TreeGuard,
    action_cost,
    check_risk_bound,
    checked_outcomes,
    combine_risk,
    failed_result,
    node_heuristic,
    node_risk,
)
from .rao_star import rao_star

RISK_SLACK = 1e-7
"""Absolute slack on the risk lower bound before a point is dropped (covers the rounding of
the bound itself and probabilities summing to up to 1 + PROB_SUM_TOL on deep paths)."""

COST_SLACK = 1e-9
"""Relative slack on the cost lower bound before a point is dropped."""


def _pareto(points: list[tuple]) -> list[tuple]:
    """Non-dominated points (entry 0 = cost, entry 1 = risk), cost ascending, risk descending.

    The sort is stable, so among equal (cost, risk) points the first listed survives.
    """
    kept, best_risk = [], math.inf
    for point in sorted(points, key=lambda q: (q[0], q[1])):
        if point[1] < best_risk:
            kept.append(point)
            best_risk = point[1]
    return kept


class _Tree:
    """The whole search tree, read once from the problem (a child's id exceeds its parent's).

    Fields per node id: ``keys``, ``risk`` (r), ``value`` (h), ``edges`` (list of
    (action, cost, missing mass, probs, child ids); [] at terminals), and from ``_minima``:
    ``min_cost`` / ``min_cost_er`` (cheapest policy, ties to lower risk, and its risk),
    ``min_er`` / ``min_er_cost`` (safest policy, ties to lower cost, and its cost).
    """

    def __init__(self, problem: CCProblem):
        self.keys, self.risk, self.value, self.edges = [], [], [], []
        self.ids = {}  # non-terminal key -> id
        self.expansions = 0
        guard = TreeGuard()
        stack = [self._add(problem, problem.root)]
        while stack:
            i = stack.pop()
            key = self.keys[i]
            actions = () if problem.is_terminal(key) else tuple(problem.actions(key))
            if not actions:
                continue
            guard.expanding(key)
            self.ids[key] = i
            self.expansions += 1
            for action in actions:
                probs, children, missing = checked_outcomes(problem, key, action)
                ids = [self._add(problem, child) for child in children]
                self.edges[i].append((action, action_cost(problem, key, action), missing, probs, ids))
                stack.extend(reversed(ids))
        self._minima()

    def _add(self, problem, key):
        self.keys.append(key)
        self.risk.append(node_risk(problem, key))
        self.value.append(node_heuristic(problem, key))
        self.edges.append([])
        return len(self.keys) - 1

    def _minima(self):
        n = len(self.keys)
        self.min_cost, self.min_cost_er = list(self.value), list(self.risk)
        self.min_er, self.min_er_cost = list(self.risk), list(self.value)
        for i in reversed(range(n)):  # children have larger ids than their parent
            if not self.edges[i]:
                continue
            r = self.risk[i]
            cheapest, safest = (math.inf, math.inf), (math.inf, math.inf)
            for _, cost, missing, probs, ids in self.edges[i]:
                def mean(values):
                    return sum(p * values[j] for p, j in zip(probs, ids))

                cheapest = min(cheapest, (cost + mean(self.min_cost), combine_risk(r, missing, mean(self.min_cost_er))))
                safest = min(safest, (combine_risk(r, missing, mean(self.min_er)), cost + mean(self.min_er_cost)))
            self.min_cost[i], self.min_cost_er[i] = cheapest
            self.min_er[i], self.min_er_cost[i] = safest

    def evaluate(self, policy) -> tuple[float, float]:
        """(cost, er) of a policy dict on this tree."""

        def walk(i):
            if not self.edges[i]:
                return self.value[i], self.risk[i]
            action = policy[self.keys[i]]
            _, cost, missing, probs, ids = next(e for e in self.edges[i] if e[0] == action)
            weighted = 0.0
            for p, j in zip(probs, ids):
                c, e = walk(j)
                cost += p * c
                weighted += p * e
            return cost, combine_risk(self.risk[i], missing, weighted)

        return walk(0)


class _Frontiers:
    """Frontier points are tuples (cost, er, node id, action, child points); action None at terminals."""

    def __init__(self, tree: _Tree, delta: float, cost_bound: float):
        self.tree = tree
        self.delta = delta
        self.cost_bound = cost_bound
        self.risk_limit = math.inf if delta >= 1.0 else delta + RISK_SLACK
        self.cost_limit = cost_bound + COST_SLACK * (1.0 + abs(cost_bound))

    def _keep(self, risk_floor: float, cost_floor: float) -> bool:
        return risk_floor <= self.risk_limit and cost_floor <= self.cost_limit

    def node(self, i: int, f: float, w: float, g: float, wc: float) -> list[tuple]:
        """Frontier of node i; (f, w) and (g, wc) turn its risk / cost into root lower bounds."""
        t = self.tree
        r = t.risk[i]
        if not t.edges[i]:
            return [(t.value[i], r, i, None, ())] if self._keep(f + w * r, g + wc * t.value[i]) else []
        points = []
        for action, cost, missing, probs, ids in t.edges[i]:
            er_mins = [p * t.min_er[j] for p, j in zip(probs, ids)]
            cost_mins = [p * t.min_cost[j] for p, j in zip(probs, ids)]
            er_all, cost_all = sum(er_mins), sum(cost_mins)
            er_rest, cost_rest = er_all, cost_all  # children not combined yet, at their minima
            # Partial AND points: (cost so far, sum_k p_k er_k so far, chosen child points).
            partial = [(cost, 0.0, ())]
            for k, (p, j) in enumerate(zip(probs, ids)):
                er_siblings, cost_siblings = er_all - er_mins[k], cost_all - cost_mins[k]
                child = self.node(j, f + w * (r + (1.0 - r) * (missing + er_siblings)), w * (1.0 - r) * p,
                                  g + wc * (cost + cost_siblings), wc * p)
                er_rest -= er_mins[k]
                cost_rest -= cost_mins[k]
                partial = _pareto([
                    (pc + p * q[0], ps + p * q[1], chosen + (q,))
                    for pc, ps, chosen in partial
                    for q in child
                    if self._keep(f + w * combine_risk(r, missing, ps + p * q[1] + er_rest),
                                  g + wc * (pc + p * q[0] + cost_rest))
                ])
                if not partial:
                    break  # this action cannot be part of a policy within both bounds
            points.extend((pc, combine_risk(r, missing, ps), i, action, chosen) for pc, ps, chosen in partial)
        return _pareto(points)


def _policy(tree: _Tree, point: tuple) -> dict:
    policy, stack = {}, [point]
    while stack:
        _, _, i, action, children = stack.pop()
        if action is not None:
            policy[tree.keys[i]] = action
            stack.extend(reversed(children))
    return policy


def solve_exact(problem: CCProblem, risk_bound: float) -> SearchResult:
    """Cheapest deterministic policy with er(root) <= risk_bound (the true CC-MDP optimum).

    Ties in cost go to the lower execution risk, then to the earlier action / outcome choice.
    Returns ``feasible=False`` (status "infeasible") when no policy meets the bound. Reads
    the whole tree once (``node_evaluations`` = its size); the frontier work grows with the
    number of policies whose cost and risk lower bounds are within bounds, so use it as a
    reference and on small trees.
    """
    delta = check_risk_bound(risk_bound)
    t0 = time.perf_counter()
    tree = _Tree(problem)
    n_nodes = len(tree.keys)
    if tree.min_er[0] > delta + RISK_SLACK:
        return failed_result("infeasible", tree.expansions, n_nodes, t0)
    # Cost of a feasible policy, to prune with: the candidates are re-evaluated on the tree.
    cost_bound = math.inf
    if tree.min_er[0] <= delta:
        cost_bound = tree.min_er_cost[0]
    if tree.min_cost_er[0] <= delta:
        cost_bound = min(cost_bound, tree.min_cost[0])
    heuristic = rao_star(problem, delta)
    if heuristic.feasible:
        cost, er = tree.evaluate(heuristic.policy)
        if er <= delta:
            cost_bound = min(cost_bound, cost)
    root_points = _Frontiers(tree, delta, cost_bound).node(0, 0.0, 1.0, 0.0, 1.0)
    # Cost ascending with risk strictly descending: the first point within the bound is optimal.
    best = next((q for q in root_points if q[1] <= delta), None)
    if best is None:
        return failed_result("infeasible", tree.expansions, n_nodes, t0)
    return SearchResult(True, best[3], _policy(tree, best), best[0], best[1], tree.expansions,
                        n_nodes, time.perf_counter() - t0, "solved")
