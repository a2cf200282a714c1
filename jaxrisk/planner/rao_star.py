"""RAO* (Santana, Thiebaux, Williams, AAAI 2016) on a finite-horizon AND-OR tree.

Semantics (terminal nodes, pruned mass as failure, the execution-risk recursion, feasibility)
are those of :mod:`jaxrisk.planner.problem`.
"""

from __future__ import annotations

import heapq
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
    sum_left,
)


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
        # The problem's own sums over all-terminal outcomes, where it has them (CCProblem).
        self.terminal_sums = getattr(problem, "terminal_outcome_sums", None)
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
            siblings = edge.missing + sum_left(p * c.er for p, c in zip(edge.probs, edge.children) if c is not child)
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
            summed = self.terminal_sums(node.key, action) if self.terminal_sums is not None else None
            if summed is not None:
                # All outcomes terminal, and the problem summed them itself: no children.
                count, missing, weighted, value = summed
                edge = _Edge(node, index, action, action_cost(self.problem, node.key, action), missing, ())
                self.evaluations += count
                edge.leaf_sums = (weighted, value)
            else:
                probs, keys, missing = checked_outcomes(self.problem, node.key, action)
                edge = _Edge(node, index, action, action_cost(self.problem, node.key, action), missing, probs)
                if all(self.problem.is_terminal(key) for key in keys):
                    # The common case at the horizon: the children's values and risks are final,
                    # so only their sums are kept (same left-to-right sums as the backup would form).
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
                    weighted = sum_left(p * c.er for p, c in zip(probs, edge.children))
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


def rao_star(problem: CCProblem, risk_bound: float, *, max_expansions: int = 100_000,
             generic: bool = False) -> SearchResult:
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
      generic: search node by node here even where the problem has a compiled search of its own
        (``compiled_rao_star``, which must give this search's result bit for bit).
    """
    delta = check_risk_bound(risk_bound)
    if not isinstance(max_expansions, int) or max_expansions < 0:
        raise ValueError(f"max_expansions must be an int >= 0, got {max_expansions!r}")
    own = None if generic else getattr(problem, "compiled_rao_star", None)
    result = own(delta, max_expansions) if own is not None else None
    if result is not None:
        return result
    t0 = time.perf_counter()
    search = _RaoStar(problem, delta)
    status = search.run(max_expansions)
    if status != "solved":
        return failed_result(status, search.expansions, search.evaluations, t0)
    root = search.root
    return SearchResult(True, root.best.action if root.best is not None else None, search.policy(),
                        root.value, root.er, search.expansions, search.evaluations,
                        time.perf_counter() - t0, "solved")
