"""The chance-constrained (PO)MDP problem interface on finite-horizon AND-OR trees.

The solvers (``rao_star``, ``exact``) are the only host-side loop of the planner: they add and multiplies numbers
that the problem hands it (probabilities, costs, node risks, heuristics, all precomputed
by jitted table builders) and do nothing else numerically.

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

import math
import time
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

PROB_SUM_TOL = 1e-9
"""Slack allowed on the sum of outcome probabilities before it is reported as an error."""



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

    # Optional (RAO* uses it where a problem has it):
    #   terminal_outcome_sums(node, action) -> (count, missing, sum_i p_i r(b_i), sum_i p_i h(b_i))
    # over the outcomes of (node, action) when every one of them is terminal, else None: the
    # number of outcomes with p > 0, the missing mass and the two sums exactly as
    # ``checked_outcomes``, ``risk`` and ``heuristic`` would give them, summed left to right in
    # ``outcomes``' order (so a search finds the same policy, bit for bit, with or without it).
    #   compiled_rao_star(risk_bound, max_expansions) -> SearchResult or None, and
    #   compiled_safest() -> (action, execution risk, cost): the problem's own compiled ``rao_star``
    # and ``safest_action``, bit for bit theirs (side effects included); None: use the generic one.


class SearchResult(NamedTuple):
    """Outcome of a chance-constrained solve (host-side Python values, not arrays).

    Fields:
      feasible:         bool, a policy with er(root) <= risk_bound was found.
      action:           the policy's action at the root, or None (infeasible, budget exhausted,
                        or terminal root).
      policy:           mapping node -> action over the non-terminal nodes the policy reaches with
                        positive probability (depth-first order; a dict, or a problem's own mapping
                        from its compiled search); {} when not feasible.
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
    policy: Mapping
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
    total = sum_left(probs)
    if total > 1.0 + PROB_SUM_TOL:
        raise ValueError(f"outcome probabilities of ({node!r}, {action!r}) sum to {total!r} > 1")
    return probs, children, max(0.0, 1.0 - total)


def sum_left(values) -> float:
    """The float sum of ``values`` left to right from 0.0. ``sum()`` did the same up to Python 3.11
    (3.12 made it compensated): the solvers use this one so that every version gives the compiled
    searches' (``planner.compiled``) numbers bit for bit."""
    total = 0.0
    for v in values:
        total += v
    return total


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


def safest_action(problem: CCProblem, generic: bool = False) -> tuple[Hashable | None, float, float]:
    """(action, execution risk, expected cost) at the root of the policy with the least execution
    risk, ties to the lower expected cost, then to the earlier action; action None at a terminal
    root. The whole tree is walked (at depth H - 1 through ``terminal_outcome_sums`` where the
    problem has it), with the semantics above.

    Below a node with r(b) < 1, er(b, a) grows strictly with every child's er, so the safest
    policy is made of its children's safest policies and the (er, cost) minimum can be taken node
    by node. Where every policy of a subtree fails for certain (its least er is 1, e.g. r(b) = 1)
    all of them tie and the cheapest is taken. ``generic``: walk here even where the problem has
    a compiled walk of its own (``compiled_safest``)."""
    own = None if generic else getattr(problem, "compiled_safest", None)
    if own is not None:
        return own()
    terminal_sums = getattr(problem, "terminal_outcome_sums", None)

    def walk(node):
        """((er, cost, action) of the safest policy, (cost, action) of the cheapest)."""
        r = node_risk(problem, node)
        actions = () if problem.is_terminal(node) else tuple(problem.actions(node))
        if not actions:
            h = node_heuristic(problem, node)
            return (r, h, None), (h, None)
        safest, cheapest = (math.inf, math.inf, None), (math.inf, None)
        for action in actions:
            summed = terminal_sums(node, action) if terminal_sums is not None else None
            if summed is not None:
                _, missing, weighted, value = summed
                value_cheapest = value
            else:
                probs, children, missing = checked_outcomes(problem, node, action)
                weighted = value = value_cheapest = 0.0
                for p, child in zip(probs, children):
                    (child_risk, child_cost, _), (child_cheapest, _) = walk(child)
                    weighted += p * child_risk
                    value += p * child_cost
                    value_cheapest += p * child_cheapest
            cost = action_cost(problem, node, action)
            candidate = (combine_risk(r, missing, weighted), cost + value, action)
            if candidate[:2] < safest[:2]:
                safest = candidate
            if cost + value_cheapest < cheapest[0]:
                cheapest = (cost + value_cheapest, action)
        if safest[0] >= 1.0:
            safest = (1.0, *cheapest)
        return safest, cheapest

    (er, cost, action), _ = walk(problem.root)
    return action, er, cost


def failed_result(status: str, expanded: int, evaluations: int, t0: float) -> SearchResult:
    return SearchResult(False, None, {}, math.inf, math.inf, expanded, evaluations,
                        time.perf_counter() - t0, status)
