"""The vehicle CC-POMDP against an independent branch model, brute force, and the left turn.

Hand-built tables come from an explicit *branch model*: per agent a few predicted branches with
label sequences and probabilities, and per (branch, ego prefix, step) a hazard, the probability
of a first near collision in that step given none before. The tables are the mixture statistics
of ``risk.tables`` computed from it in float64; the references below use the branch model
directly (joint enumeration over the agents' branches), never the tables' layout.
"""

import dataclasses
import itertools
import math

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxrisk.intent.filter import filter_step, uniform_log_prior
from jaxrisk.intent.from_config import fit_library, horizon_periods, intent_model
from jaxrisk.intent.predict import future_tables, predict_branches
from jaxrisk.cli import build_parser
from jaxrisk.config import replace
from jaxrisk.experiments.figures import plot_profile
from jaxrisk.experiments.profile import (at_horizon, fit_intent_model, planning_case, profile_cell, profile_config,
                                        representative_states)
from jaxrisk.experiments.planners import SearchJob, solve_piece
from jaxrisk.planner.problem import evaluate_policy, safest_action, sum_left
from jaxrisk.planner.rao_star import rao_star
from jaxrisk.planner.registry import solve
from jaxrisk.planner.vehicle import (PlanningTables, VehicleProblem, make_planning_tables, solve_gc_paused,
                                     vehicle_problem)
from jaxrisk.risk.montecarlo import agent_branch_draws
from jaxrisk.risk.tables import RiskTable
from jaxrisk.world.scenario import Scenario

PROB_TOL = 1e-12   # float64 sums and products of O(10) probabilities
COST_TOL = 1e-9
DECISION_S, V_MAX, COSTS = 2.0, 10.0, (1.0, 1.5)


class BranchModel:
    """Agents' branches and hazards; ``agents[j]`` is (labels (S, H), prob (S,), hazard) or None
    (masked), hazard[d] of shape (S, A^(d+1)) indexed by the ego prefix of length d+1."""

    def __init__(self, rng, n, A, M, H, *, masked=(), certain_hits=False):
        self.n, self.A, self.M, self.H = n, A, M, H
        self.agents = []
        for j in range(n):
            if j in masked:
                self.agents.append(None)
                continue
            S = int(rng.integers(1, 5))
            labels = rng.integers(0, M, (S, H))
            prob = rng.dirichlet(np.ones(S)) * rng.uniform(0.9, 1.0)  # < 1: the prediction pruned some
            hazard = []
            for d in range(H):
                h = rng.uniform(0.0, 0.5, (S, A ** (d + 1))) * (rng.random((S, A ** (d + 1))) < 0.7)
                if certain_hits:
                    h = np.where(rng.random(h.shape) < 0.15, 1.0, h)
                hazard.append(h)
            self.agents.append((labels, prob, hazard))
        self.ego_step = [rng.uniform(0.0, V_MAX * DECISION_S, A ** (d + 1)) for d in range(H)]
        self.ego_s0 = float(rng.uniform(0.0, 20.0))
        self.valid = np.array([True] + [bool(rng.random() < 0.7) for _ in range(A - 1)])

    def branches(self, j):
        """[(prob, labels (H,), hazard getter)] of agent j; a masked agent: one certain branch."""
        if self.agents[j] is None:
            return [(1.0, np.zeros(self.H, int), lambda d, q: 0.0)]
        labels, prob, hazard = self.agents[j]
        return [(prob[s], labels[s], (lambda s: lambda d, q: hazard[d][s, q])(s)) for s in range(len(prob))]

    def code(self, labels, d):
        return int(sum(labels[k] * self.M ** (d - k) for k in range(d + 1)))

    def survival(self, haz, prefixes, d):
        """P(no near collision in steps < d) along ego prefixes (prefixes[k]: length k+1)."""
        return math.prod(1.0 - haz(k, prefixes[k]) for k in range(d))

    def tables(self) -> PlanningTables:
        n, A, M, H = self.n, self.A, self.M, self.H
        P, C = A**H, M**H
        surv, risk = np.zeros((n, P, H, C)), np.zeros((n, P, H, C))
        ego_s = np.zeros((P, H))
        for p in range(P):
            prefixes = [p // A ** (H - 1 - d) for d in range(H)]
            ego_s[p] = self.ego_s0 + np.cumsum([self.ego_step[d][prefixes[d]] for d in range(H)])
            for j in range(n):
                for d in range(H):
                    num = np.zeros(C)
                    for w, labels, haz in self.branches(j):
                        beta = self.survival(haz, prefixes, d)
                        c = self.code(labels, d)
                        surv[j, p, d, c] += w * beta
                        num[c] += w * beta * haz(d, prefixes[d])
                    risk[j, p, d] = np.divide(num, surv[j, p, d], out=np.zeros(C), where=surv[j, p, d] > 0)
        prefix = np.zeros((n, H, C))
        for j in range(n):
            for w, labels, _ in self.branches(j):
                for d in range(H):
                    prefix[j, d, self.code(labels, d)] += w
        table = RiskTable(prefix_prob=prefix, pruned_mass=1.0 - prefix[:, 0].sum(-1),
                          step_risk=risk, step_risk_se=np.zeros_like(risk), prefix_surv_prob=surv,
                          bad_input=np.zeros(n, bool))
        return PlanningTables(risk=table, ego_s=ego_s, ego_s0=np.float64(self.ego_s0), valid_actions=self.valid)

    def problem(self, epsilon=0.0, costs=COSTS) -> VehicleProblem:
        return VehicleProblem(self.tables(), action_costs=costs[: self.A], decision_s=DECISION_S,
                              goal_s=self.ego_s0 + 0.75 * self.H * V_MAX * DECISION_S, max_speed=V_MAX,
                              num_maneuvers=self.M, epsilon=epsilon)

    # -------------------------------------------------------------- references
    def conditional(self, j, q_prefixes, d, parent, child):
        """P(agent j's prefix code ``child`` at depth d | code ``parent`` at d-1, no near
        collision with j before d), ego prefixes q_prefixes[k] of length k+1, k <= d."""
        num = den = 0.0
        for w, labels, haz in self.branches(j):
            beta = self.survival(haz, q_prefixes, d)
            if d == 0 or self.code(labels, d - 1) == parent:
                den += w * beta
                if self.code(labels, d) == child:
                    num += w * beta
        return num / den

    def step_risk(self, j, q_prefixes, d, code):
        num = den = 0.0
        for w, labels, haz in self.branches(j):
            if self.code(labels, d) == code:
                beta = self.survival(haz, q_prefixes, d)
                den += w * beta
                num += w * beta * haz(d, q_prefixes[d])
        return num / den if den > 0 else 0.0

    def policy_risk(self, policy, root):
        """Collision probability of ``policy`` by enumeration over the agents' joint branches."""
        per_agent = [self.branches(j) for j in range(self.n)]
        norm = math.prod(sum(b[0] for b in bs) for bs in per_agent)
        total = 0.0
        for combo in itertools.product(*per_agent):
            weight = math.prod(b[0] for b in combo) / norm
            node, alive = root, 1.0
            for d in range(self.H):
                q = node[1] * self.A + policy[node]
                alive *= math.prod(1.0 - haz(d, q) for _, _, haz in combo)
                if alive == 0.0:
                    break  # later steps cannot change a certain collision
                node = (d + 1, q, tuple(self.code(labels, d) for _, labels, _ in combo))
            total += weight * (1.0 - alive)
        return total


def prefixes_of(A, d, q):
    """Ego prefixes of lengths 1..d+1 of the length-(d+1) prefix q."""
    return [q // A ** (d - k) for k in range(d + 1)]


def walk(problem, visit):
    """Call visit(node, action, outcomes) at every AND node of the whole tree."""
    stack = [problem.root]
    while stack:
        node = stack.pop()
        for a in problem.actions(node):
            outs = problem.outcomes(node, a)
            visit(node, a, outs)
            stack.extend(child for _, child in outs)


def random_policy(problem, rng):
    policy, stack = {}, [problem.root]
    while stack:
        node = stack.pop()
        acts = problem.actions(node)
        if acts:
            policy[node] = acts[int(rng.integers(len(acts)))]
            stack.extend(child for _, child in problem.outcomes(node, policy[node]))
    return policy


def optimal_cost_to_go(problem, node, memo):
    if node not in memo:
        acts = problem.actions(node)
        memo[node] = problem.heuristic(node) if not acts else min(
            problem.cost(node, a) + sum(p * optimal_cost_to_go(problem, c, memo) for p, c in problem.outcomes(node, a))
            for a in acts)
    return memo[node]


sizes = st.tuples(st.integers(1, 2), st.integers(1, 2), st.integers(0, 2**31 - 1))  # (n, H, seed)


# ------------------------------------------------------------------------ hand-solved case


def test_hand_solved_one_agent():
    """1 agent, A = M = H = 2: branch (0,0) w.p. 0.6 and (1,1) w.p. 0.4; only action 1 in step 0
    endangers branch (1,1), with hazard 0.5. Action 1 is the cheaper one and every ego prefix
    advances equally, so only the risk bound can make the planner avoid it."""
    m = BranchModel(np.random.default_rng(0), 1, 2, 2, 2)
    hazard = [np.zeros((2, 2)), np.zeros((2, 4))]
    hazard[0][1, 1] = 0.5
    m.agents = [(np.array([[0, 0], [1, 1]]), np.array([0.6, 0.4]), hazard)]
    m.valid = np.array([True, True])
    m.ego_step = [np.full(2, 10.0), np.full(4, 10.0)]
    prob = m.problem(costs=(1.5, 1.0))
    outs = {child: p for p, child in prob.outcomes(prob.root, 1)}
    assert outs.keys() == {(1, 1, (0,)), (1, 1, (1,))}
    assert outs[(1, 1, (0,))] == pytest.approx(0.6, abs=PROB_TOL)
    assert prob.risk((1, 1, (1,))) == pytest.approx(0.5, abs=PROB_TOL)
    assert prob.risk((1, 1, (0,))) == 0.0
    # The survivor of (1,1) has one continuation, code 3 = labels (1,1).
    assert prob.outcomes((1, 1, (1,)), 0) == [(1.0, (2, 2, (3,)))]
    policy = {prob.root: 1, (1, 1, (0,)): 0, (1, 1, (1,)): 0}
    assert evaluate_policy(prob, policy)[1] == pytest.approx(0.4 * 0.5, abs=PROB_TOL)
    free, bounded = rao_star(prob, 1.0), rao_star(prob, 0.1)
    assert (free.action, bounded.action) == (1, 0)
    assert free.exec_risk == pytest.approx(0.2, abs=PROB_TOL) and bounded.exec_risk == 0.0
    assert bounded.cost == pytest.approx(free.cost + 0.5 * DECISION_S, abs=COST_TOL)


# --------------------------------------------------------------- tree against branch model


@settings(max_examples=25, deadline=None)
@given(sizes, st.sampled_from([0.0, 0.02, 0.1]))
def test_outcomes_and_node_risk(size, epsilon):
    n, H, seed = size
    rng = np.random.default_rng(seed)
    m = BranchModel(rng, n, 2, 2, H, masked=(1,) if n == 2 and seed % 3 == 0 else ())
    prob = m.problem(epsilon)
    fresh = m.problem(epsilon)  # risk() before outcomes(): the uncached path
    count = [0]

    def visit(node, action, outs):
        d, e, g = node
        q = e * m.A + action
        qs = prefixes_of(m.A, d, q)
        per_agent = [[(c, m.conditional(j, qs, d, g[j], c)) for c in range(g[j] * m.M, (g[j] + 1) * m.M)]
                     for j in range(n)]
        joint = {}
        for combo in itertools.product(*per_agent):
            p = math.prod(x for _, x in combo)
            if p > 0 and p >= epsilon:
                joint[(d + 1, q, tuple(c for c, _ in combo))] = p
        kept = sum(joint.values())
        got = {child: p for p, child in outs}
        assert got.keys() == joint.keys()
        assert sum(got.values()) == pytest.approx(1.0, abs=PROB_TOL)
        for child, p in joint.items():
            assert got[child] == pytest.approx(p / kept, abs=PROB_TOL)
            expect = 1.0 - math.prod(1.0 - m.step_risk(j, qs, d, child[2][j]) for j in range(n))
            assert prob.risk(child) == pytest.approx(expect, abs=PROB_TOL)
            assert fresh.risk(child) == pytest.approx(expect, abs=PROB_TOL)
        count[0] += 1

    walk(prob, visit)
    assert count[0] > 0
    assert prob.risk(prob.root) == 0.0


@settings(max_examples=25, deadline=None)
@given(sizes, st.booleans())
def test_execution_risk_matches_enumeration(size, certain_hits):
    n, H, seed = size
    rng = np.random.default_rng(seed)
    m = BranchModel(rng, n, 2, 2, H, certain_hits=certain_hits)
    prob = m.problem(0.0)
    for policy in (random_policy(prob, rng), rao_star(prob, 1.0).policy):
        _, er = evaluate_policy(prob, policy)
        assert er == pytest.approx(m.policy_risk(policy, prob.root), abs=PROB_TOL)


@settings(max_examples=25, deadline=None)
@given(sizes, st.sampled_from([0.0, 0.05]))
def test_heuristic_is_admissible(size, epsilon):
    n, H, seed = size
    rng = np.random.default_rng(seed)
    prob = BranchModel(rng, n, 2, 2, H).problem(epsilon)
    memo = {}
    optimal_cost_to_go(prob, prob.root, memo)
    for node, value in memo.items():
        assert prob.heuristic(node) <= value + COST_TOL
    leaves = [node for node in memo if prob.is_terminal(node)]
    assert leaves and all(memo[node] == prob.heuristic(node) for node in leaves)


@settings(max_examples=25, deadline=None)
@given(sizes, st.floats(0.005, 0.3))
def test_exact_no_worse_than_rao_star_and_both_within_bound(size, delta):
    n, H, seed = size
    rng = np.random.default_rng(seed)
    prob = BranchModel(rng, n, 2, 2, H).problem(0.0)
    exact, rao = solve(prob, delta, "exact"), solve(prob, delta, "rao_star")
    if rao.feasible:
        assert exact.feasible and exact.cost <= rao.cost + COST_TOL
    for result in (exact, rao):
        if result.feasible:
            assert result.exec_risk <= delta
            cost, er = evaluate_policy(prob, result.policy)
            assert cost == pytest.approx(result.cost, abs=COST_TOL) and er == pytest.approx(result.exec_risk, abs=PROB_TOL)


class WithoutLeafSums(VehicleProblem):
    """The same problem seen through the generic ``CCProblem`` methods only."""

    terminal_outcome_sums = None
    compiled_rao_star = None
    compiled_safest = None


def search_fields(result):
    return (result.feasible, result.action, dict(result.policy), result.cost, result.exec_risk, result.status,
            result.nodes_expanded, result.node_evaluations)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3), st.integers(1, 3), st.integers(0, 2**31 - 1), st.sampled_from([0.0, 1e-3, 0.05]),
       st.sampled_from([0.0, 0.001, 0.05, 1.0]), st.sampled_from([100_000, 3, 0]), st.booleans())
def test_fast_paths_change_no_search(n, H, seed, epsilon, delta, budget, mask_one):
    """RAO* compiled (``compiled.rao_star``) and node by node with VehicleProblem's fast path at
    depth H - 1 give the generic search's result bit for bit: status, policy, cost, execution risk,
    expansions, evaluations and the pruned mass; so does the safest-policy walk (compiled and
    generic) after it. Masked agents, certain hits, exact ties, an exhausted budget, a single valid
    first action, and bounds of 0 and 1 included."""
    rng = np.random.default_rng(seed)
    model = BranchModel(rng, n, 3, 3, H, masked=(0,) if mask_one and n > 1 else (), certain_hits=bool(seed % 2))
    if seed % 3 == 0:
        model.valid = np.array([True, False, False])
    if seed % 4 < 2:   # actions 0 and 1 cost and advance alike: exact ties (in risk too where it is 0)
        model.ego_step = [np.repeat(step[::3], 3) for step in model.ego_step]
    tables = model.tables()
    kwargs = dict(action_costs=(1.0, 1.0, 1.2), decision_s=DECISION_S,
                  goal_s=model.ego_s0 + 0.75 * H * V_MAX * DECISION_S, max_speed=V_MAX, num_maneuvers=3,
                  epsilon=epsilon)
    fast, summed = VehicleProblem(tables, **kwargs), VehicleProblem(tables, **kwargs)
    slow = WithoutLeafSums(tables, **kwargs)
    results = [rao_star(fast, delta, max_expansions=budget),
               rao_star(summed, delta, max_expansions=budget, generic=True),
               rao_star(slow, delta, max_expansions=budget)]
    assert not (results[0].feasible and isinstance(results[0].policy, dict))   # the compiled search ran
    assert search_fields(results[0]) == search_fields(results[1]) == search_fields(results[2])
    assert fast.pruned_mass == summed.pruned_mass == slow.pruned_mass
    assert safest_action(fast) == safest_action(summed, generic=True) == safest_action(slow)
    assert fast.pruned_mass == summed.pruned_mass == slow.pruned_mass


def summed_outcomes(problem, node, action):
    """``terminal_outcome_sums`` through the generic methods: ``outcomes``' probabilities and
    children, each child's ``risk`` and ``heuristic``, summed left to right from 0.0."""
    kids = [(p, child) for p, child in problem.outcomes(node, action) if p > 0.0]
    total = sum_left(p for p, _ in kids)
    return (len(kids), max(0.0, 1.0 - total), sum_left(p * problem.risk(c) for p, c in kids),
            sum_left(p * problem.heuristic(c) for p, c in kids))


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 3), st.integers(1, 3), st.integers(0, 2**31 - 1), st.sampled_from([0.0, 1e-3, 0.05]),
       st.booleans())
def test_compiled_terminal_sums_equal_the_enumeration_everywhere(n, H, seed, epsilon, mask_one):
    """Every node at depth H - 1 and every action: the compiled sums (``compiled.leaf_sums``) are
    the generic enumeration's bit for bit, and so is the pruned mass after each call (a search
    reads only some of these nodes; here all of them, masked agents and certain hits included)."""
    rng = np.random.default_rng(seed)
    model = BranchModel(rng, n, len(COSTS), 3, H, masked=(0,) if mask_one and n > 1 else (),
                        certain_hits=bool(seed % 2))
    kwargs = dict(action_costs=COSTS, decision_s=DECISION_S, goal_s=model.ego_s0 + 0.75 * H * V_MAX * DECISION_S,
                  max_speed=V_MAX, num_maneuvers=3, epsilon=epsilon)
    fast, slow = VehicleProblem(model.tables(), **kwargs), VehicleProblem(model.tables(), **kwargs)
    d, A = H - 1, len(COSTS)
    for e in range(A ** d):
        for g in itertools.product(range(3 ** d), repeat=n):
            for action in range(A):
                node = (d, e, g)
                assert fast.terminal_outcome_sums(node, action) == summed_outcomes(slow, node, action)
                assert fast.pruned_mass == slow.pruned_mass


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3), st.integers(1, 3), st.integers(0, 2**31 - 1), st.sampled_from([0.0, 1e-3, 0.05]),
       st.sampled_from([1e-9, 0.001, 1.0]), st.sampled_from([0.0, 0.75, 2.0]))
def test_riskless_tables_are_planned_without_search(n, H, seed, epsilon, delta, goal_steps):
    """Where no step risk is positive, ``riskless_action`` is the first action RAO* and the exact
    solver choose (every node risk is 0, so the cheapest policy is optimal at any bound), exact ties
    included: actions 0 and 1 cost the same and, in some cases, advance the ego alike, and a goal
    already reached (``goal_steps`` 0) makes every leaf worth 0. ``solve_piece`` then runs no search.
    One positive step risk anywhere and there is no shortcut. (At a bound of exactly 0 the search
    can call such a problem infeasible: the renormalised outcome probabilities of a pruned AND node
    sum to 1 - 1e-16, and the residue counts as failure; the shortcut's execution risk 0 is exact.)"""
    rng = np.random.default_rng(seed)
    model = BranchModel(rng, n, 3, 3, H)
    model.agents = [(labels, prob, [h * 0.0 for h in hazard]) for labels, prob, hazard in model.agents]
    if seed % 2:
        model.ego_step = [np.repeat(step[::3], 3) for step in model.ego_step]  # actions 0, 1, 2 advance alike
    costs = (1.0, 1.0, 1.2)
    args = dict(action_costs=costs, decision_s=DECISION_S, goal_s=model.ego_s0 + goal_steps * H * V_MAX * DECISION_S,
                max_speed=V_MAX, num_maneuvers=3, epsilon=epsilon)
    tables = model.tables()
    problem = VehicleProblem(tables, **args)
    searched, exact = rao_star(VehicleProblem(tables, **args), delta), solve(VehicleProblem(tables, **args), delta, "exact")
    assert problem.riskless_action == searched.action == exact.action
    assert searched.exec_risk == pytest.approx(0.0, abs=PROB_TOL)
    [out] = solve_piece(jax.tree.map(lambda x: np.asarray(x)[None], tables), 1, SearchJob(args, delta, "rao_star", {}, "safest"))
    assert out == (True, searched.action, 0.0, 0.0, 0, 0.0)
    j = int(rng.integers(n))
    labels, prob, hazard = model.agents[j]
    hazard[H - 1][0, -1] = 1e-9
    assert VehicleProblem(model.tables(), **args).riskless_action is None


@pytest.mark.parametrize("seed", range(4))
def test_solve_piece_falls_back_on_the_safest_action(seed):
    """Where RAO* finds no policy within the bound, ``planner.fallback = 'safest'`` hands the loop
    the first action of the least-execution-risk policy (and ``'action'`` none: the scenario's
    rule); a feasible search is untouched either way."""
    model = BranchModel(np.random.default_rng(seed), 2, 3, 2, 2)
    tables = jax.tree.map(lambda x: np.asarray(x)[None], model.tables())
    args = dict(action_costs=(1.0, 1.5, 2.0), decision_s=DECISION_S, goal_s=model.ego_s0 + 0.75 * 2 * V_MAX * DECISION_S,
                max_speed=V_MAX, num_maneuvers=2, epsilon=0.0)
    problem = VehicleProblem(model.tables(), **args)
    safest, least_risk, _ = safest_action(problem)
    assert least_risk > 0.0   # so that a bound of 0 leaves RAO* no policy
    for fallback, expected in (("safest", safest), ("action", None)):
        [out] = solve_piece(tables, 1, SearchJob(args, 0.0, "rao_star", {}, fallback))
        assert not out.feasible and out.action == expected
        [free] = solve_piece(tables, 1, SearchJob(args, 1.0, "rao_star", {}, fallback))
        assert free.feasible and free.action == rao_star(VehicleProblem(model.tables(), **args), 1.0).action


def test_invalid_tables_are_rejected():
    m = BranchModel(np.random.default_rng(1), 1, 2, 2, 2)
    t = m.tables()
    bad = t.replace(risk=t.risk.replace(step_risk=np.where(t.risk.step_risk >= 0, np.nan, 0.0)))
    with pytest.raises(ValueError, match="NaN"):
        VehicleProblem(bad, action_costs=COSTS, decision_s=DECISION_S, goal_s=50.0, max_speed=V_MAX,
                       num_maneuvers=2, epsilon=0.0)
    with pytest.raises(ValueError, match="do not match"):
        VehicleProblem(t, action_costs=COSTS, decision_s=DECISION_S, goal_s=50.0, max_speed=V_MAX,
                       num_maneuvers=3, epsilon=0.0)


# ------------------------------------------------------------------------ left turn, end to end


@pytest.fixture(scope="module")
def left_turn_planner(left_turn_cfg, lt_demos):
    cfg = left_turn_cfg
    lib = fit_library(cfg, lt_demos)
    model = intent_model(cfg, lib)
    sc = Scenario(cfg)
    i = cfg.intent
    h = horizon_periods(cfg)
    predict = jax.jit(jax.vmap(lambda w: predict_branches(model, filter_step(model, uniform_log_prior(lib), w, i.scheme)
                                                          .log_post, w, h, i.epsilon, i.max_branches)))
    fut = future_tables(model, h)
    build = make_planning_tables(sc, cfg.planner.horizon, cfg.planner.decision_clocks)
    draws = agent_branch_draws(jax.random.key(cfg.risk.seed), sc.n_agents, i.max_branches, cfg.risk.samples)
    reset = jax.jit(sc.reset)  # one compilation instead of op-by-op dispatch

    def plan(seed):
        state = reset(jax.random.key(seed))
        tables = jax.device_get(build(state, predict(state.history[1:]), draws, fut))
        problem = vehicle_problem(cfg, sc, tables)
        return tables, problem, solve_gc_paused(problem, cfg.planner.risk_bound, cfg.planner.solver,
                                                max_expansions=cfg.planner.max_expansions)

    return plan


def test_left_turn_end_to_end(left_turn_planner, left_turn_cfg):
    tables, problem, result = left_turn_planner(seed=1)
    assert not tables.risk.bad_input.any()
    # At reset the oncoming agent may still go forward or slow down: the tree branches on it.
    assert len(problem.outcomes(problem.root, 0)) == 2
    assert result.feasible and result.exec_risk <= left_turn_cfg.planner.risk_bound
    assert result.action in problem.actions(problem.root)
    assert evaluate_policy(problem, result.policy) == pytest.approx((result.cost, result.exec_risk), abs=COST_TOL)
    _, _, again = left_turn_planner(seed=1)
    assert (again.policy, again.cost, again.exec_risk) == (result.policy, result.cost, result.exec_risk)


# ------------------------------------------------------------------------ profile helpers


def test_profile_config_extends_agents_and_prediction(lane_change_cfg):
    base = lane_change_cfg
    cfg = profile_config(base, 5, 4)
    g, c = cfg.lane_change, cfg.planner.decision_clocks
    assert (cfg.agents.count, cfg.agents.max_count, cfg.planner.horizon) == (5, 5, 4)
    assert g.agent_lanes[:3] == base.lane_change.agent_lanes[:3] and len(g.agent_lanes) == 5
    assert all(0 <= lane < g.num_lanes for lane in g.agent_lanes)
    starts = [r.lo for r in g.agent_start_x_m]
    assert starts[3] > starts[2] and starts[4] > starts[3]
    assert horizon_periods(cfg) >= 4 * c and cfg.agents.maneuvers == base.agents.maneuvers
    assert profile_config(base, 1, 2).intent.horizon_s == base.intent.horizon_s  # already long enough
    state = jax.jit(Scenario(cfg).reset)(jax.random.key(0))
    assert state.mask.tolist() == [True] * 6


def test_profile_refits_the_along_road_model_for_a_longer_prediction(lane_change_cfg):
    """At H = 3 the prediction runs 36 steps, past the shipped 24-step along-road model: the
    profile's model for that cell is refitted that far (gain and spread per step ahead), and the
    cell plans; a cell whose prediction is the base's keeps the base's model."""
    base = lane_change_cfg
    base = replace(base, experiment=dataclasses.replace(base.experiment, demos_per_maneuver=4),
                   mismatch=dataclasses.replace(base.mismatch, enabled=False))
    model = fit_intent_model(base, demos_per_maneuver=4)
    assert model.speed is not None and model.speed.gain is not None  # the shipped fitted linear model
    assert at_horizon(base, model, profile_config(base, 3, 2)) is model
    cfg = profile_config(base, 1, 3)
    longer = at_horizon(base, model, cfg)
    h = horizon_periods(cfg)
    assert h > horizon_periods(base)
    assert longer.speed.along_var.shape[-1] == h and longer.speed.gain.shape[-1] == h
    scenario = Scenario(profile_config(base, 1, 1))
    record = profile_cell(planning_case(cfg, longer, scenario), representative_states(scenario, 2), budget_s=60.0)
    assert record.status == "ok" and record.repeats == 2


def test_plot_and_cli(tmp_path):
    records = [{"agents": n, "horizon": h, "planner": "rao_star", "distribution": "recognized", "status": "ok",
                "median_ms": 1.0 + n * h, "p95_ms": 2.0 + n * h, "samples": 512, "epsilon": 1e-4,
                "risk_bound": 1e-3, "decision_clocks": 12, "budget_s": 60.0} for n in (1, 2) for h in (1, 2)]
    records.append(dict(records[-1], horizon=3, status="over_budget", reason="test"))
    plot_profile(records, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 10_000
    parser = build_parser()
    args = parser.parse_args(["profile", "--agents", "1,3", "--horizons", "2", "--repeats", "4", "--out", "x"])
    assert (args.agents, args.horizons, args.repeats, args.out, args.planner) == ((1, 3), (2,), 4, "x", "rao_star")
    with pytest.raises(SystemExit):
        parser.parse_args(["profile", "--agents", "0,a", "--out", "x"])
