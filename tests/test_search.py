"""RAO* and the exact frontier solver against hand-solved cases and brute-force enumeration."""

import itertools
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from jaxrisk.planner.exact import solve_exact
from jaxrisk.planner.problem import ExplicitProblem, evaluate_policy, safest_action
from jaxrisk.planner.rao_star import rao_star
from jaxrisk.planner.registry import solve

COST_TOL = 1e-9
RISK_TOL = 1e-9
BOUNDARY_GAP = 1e-12  # brute-force risks this close to Delta are decided by rounding alone

A, B = "A", "B"


def regression_fixture():
    """The fully observable tree on which RAO*'s greedy risk split is suboptimal."""
    return ExplicitProblem(
        root=0,
        action_table={0: [A], 1: [A, B], 2: [A, B], 4: [A], 5: [A], 7: [A]},
        outcome_table={
            (0, A): [(0.5, 1), (0.5, 2)],
            (1, A): [(0.2, 3), (0.8, 4)],
            (1, B): [(1.0, 5)],
            (2, A): [(0.01, 10), (0.99, 11)],
            (2, B): [(1.0, 7)],
            (4, A): [(1.0, 8)],
            (5, A): [(1.0, 9)],
            (7, A): [(1.0, 12)],
        },
        cost_table={(0, A): 3, (1, A): 4, (1, B): 2, (2, A): 7, (2, B): 4, (4, A): 2, (5, A): 10, (7, A): 200},
        terminal=frozenset({3, 8, 9, 10, 11, 12}),
        failure=frozenset({3, 10}),
        heuristic_table={2: 2.0, 5: 10.0, 6: 5.0},
    )


# ---------------------------------------------------------------------------------------
# Independent reference: enumerate every deterministic policy and evaluate it directly.


def _terminal(problem, node):
    return problem.is_terminal(node) or not problem.actions(node)


def reference_cost_risk(problem, policy, node=None):
    node = problem.root if node is None else node
    r = problem.risk(node)
    if _terminal(problem, node):
        return problem.heuristic(node), r
    action = policy[node]
    outs = problem.outcomes(node, action)
    missing = 1.0 - sum(p for p, _ in outs)
    cost, weighted = problem.cost(node, action), 0.0
    for p, child in outs:
        c, e = reference_cost_risk(problem, policy, child)
        cost += p * c
        weighted += p * e
    return cost, min(1.0, r + (1.0 - r) * (missing + weighted))


def all_policies(problem, node):
    if _terminal(problem, node):
        yield {}
        return
    for action in problem.actions(node):
        children = [child for _, child in problem.outcomes(node, action)]
        for parts in itertools.product(*(list(all_policies(problem, c)) for c in children)):
            policy = {node: action}
            for part in parts:
                policy.update(part)
            yield policy


def brute_force(problem):
    return [(*reference_cost_risk(problem, pol), pol) for pol in all_policies(problem, problem.root)]


def brute_optimum(evaluated, delta):
    feasible = [cost for cost, risk, _ in evaluated if risk <= delta]
    return min(feasible) if feasible else None


# ---------------------------------------------------------------------------------------
# Random small CC-MDP trees, drawn either by hypothesis or by a seeded NumPy generator.


class _HypothesisSource:
    def __init__(self, draw):
        self.draw = draw

    def integer(self, lo, hi):
        return self.draw(st.integers(lo, hi))

    def choice(self, options):
        return self.draw(st.sampled_from(options))

    def unit(self):
        return self.draw(st.floats(0.0, 1.0))


class _NumpySource:
    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def integer(self, lo, hi):
        return int(self.rng.integers(lo, hi + 1))

    def choice(self, options):
        return options[int(self.rng.integers(len(options)))]

    def unit(self):
        return float(self.rng.uniform())


def random_tree(source, max_depth=3, max_internal=7):
    """Tree with <= 3 actions and <= 3 outcomes per node, node risks incl. failures (r = 1,
    terminal or not), pruned outcome mass, quarter-integer costs (many ties) and an admissible
    heuristic: the exact terminal cost at leaves, scale * unconstrained optimum elsewhere."""
    actions, outcomes, costs, risks, terminal_cost = {}, {}, {}, {}, {}
    terminal, failure = set(), set()
    budget = [max_internal]
    next_id = [1]

    def build(node, depth):
        risks[node] = source.choice([0.0, 0.0, 0.0, 0.0, 0.0, 0.01, 0.05, 0.3 * source.unit(), 1.0])
        n_actions = source.integer(1 if depth == 0 else 0, 3) if depth < max_depth and budget[0] > 0 else 0
        if n_actions == 0 or (risks[node] == 1.0 and source.integer(0, 1)):
            terminal.add(node)
            terminal_cost[node] = source.integer(0, 20) / 4
            return
        budget[0] -= 1
        actions[node] = [f"a{i}" for i in range(n_actions)]
        for action in actions[node]:
            # Probabilities in eighths (1/8 sometimes pruned): with quarter-integer costs every
            # expected cost is exact in floating point, so cost ties are exact ties.
            n_out, eighths = source.integer(1, 3), source.choice([8, 8, 8, 8, 7])
            parts = []
            for k in range(n_out - 1):
                parts.append(source.integer(1, eighths - sum(parts) - (n_out - 1 - k)))
            parts.append(eighths - sum(parts))
            outs = []
            for part in parts:
                child, next_id[0] = next_id[0], next_id[0] + 1
                outs.append((part / 8, child))
                build(child, depth + 1)
            outcomes[(node, action)] = outs
            costs[(node, action)] = source.integer(0, 40) / 4

    build(0, 0)
    for node, r in risks.items():
        if r == 1.0:
            failure.add(node)

    def optimum(node):
        if node in terminal:
            return terminal_cost[node]
        return min(costs[(node, a)] + sum(p * optimum(c) for p, c in outcomes[(node, a)]) for a in actions[node])

    scale = source.choice([0.0, 1.0, source.unit()])
    heuristic = {node: terminal_cost[node] if node in terminal else scale * optimum(node) for node in risks}
    return ExplicitProblem(
        root=0, action_table=actions, outcome_table=outcomes, cost_table=costs,
        terminal=frozenset(terminal), failure=frozenset(failure),
        risk_table={n: r for n, r in risks.items() if n not in failure}, heuristic_table=heuristic,
    )


@st.composite
def trees(draw):
    return random_tree(_HypothesisSource(draw))


deltas = st.one_of(st.just(0.0), st.floats(0.0, 1.0), st.just(1.0), st.just(1.5))


# ---------------------------------------------------------------------------------------
# Regression fixture (hand-solved).

FIXTURE_RAO = {
    0.1001: (107.8, 0.1, {0: A, 1: A, 4: A, 2: B, 7: A}),
    0.2: (9.3, 0.105, {0: A, 1: A, 4: A, 2: A}),
    0.0: (111.0, 0.0, {0: A, 1: B, 5: A, 2: B, 7: A}),
}
FIXTURE_EXACT = {
    0.1001: (12.5, 0.005, {0: A, 1: B, 5: A, 2: A}),
    0.2: (9.3, 0.105, {0: A, 1: A, 4: A, 2: A}),
    0.0: (111.0, 0.0, {0: A, 1: B, 5: A, 2: B, 7: A}),
}


@pytest.mark.parametrize("delta", sorted(FIXTURE_RAO))
def test_fixture_rao_star(delta):
    cost, risk, policy = FIXTURE_RAO[delta]
    result = rao_star(regression_fixture(), delta)
    assert result.feasible and result.status == "solved" and result.action == A
    assert result.cost == pytest.approx(cost, abs=COST_TOL)
    assert result.exec_risk == pytest.approx(risk, abs=RISK_TOL)
    assert result.policy == policy


@pytest.mark.parametrize("delta", sorted(FIXTURE_EXACT))
def test_fixture_exact(delta):
    cost, risk, policy = FIXTURE_EXACT[delta]
    result = solve_exact(regression_fixture(), delta)
    assert result.feasible and result.status == "solved" and result.action == A
    assert result.cost == pytest.approx(cost, abs=COST_TOL)
    assert result.exec_risk == pytest.approx(risk, abs=RISK_TOL)
    assert result.policy == policy


class _Recording(ExplicitProblem):
    """Logs the nodes whose actions are asked for, i.e. the expansion order."""

    def actions(self, node):
        self.log.append(node)
        return super().actions(node)


def test_fixture_rao_star_expands_in_hand_traced_order():
    # 0, then 1 (tie with 2 at reach 0.5 broken by outcome order) spends 0.2 of 0.2002,
    # leaving 2 a bound of 0.0002 that discards 2:A; then 7 (reach 0.5) before 4 (0.4).
    problem = _Recording(**regression_fixture().__dict__)
    object.__setattr__(problem, "log", [])
    result = rao_star(problem, 0.1001)
    assert problem.log == [0, 1, 2, 7, 4]
    assert (result.nodes_expanded, result.node_evaluations) == (5, 11)


def test_rao_star_result_depends_on_expansion_order():
    # Same tree with the root's outcomes listed 2 first: 2 is expanded first and keeps 2:A
    # (bound 0.2002); 7 then reveals 2:B's cost, 2 switches to A, and 1's bound shrinks to
    # 0.1902, which discards the risky 1:A. RAO* now finds the optimum.
    problem = regression_fixture()
    outcome_table = dict(problem.outcome_table)
    outcome_table[(0, A)] = [(0.5, 2), (0.5, 1)]
    result = rao_star(ExplicitProblem(**{**problem.__dict__, "outcome_table": outcome_table}), 0.1001)
    assert result.cost == pytest.approx(12.5, abs=COST_TOL)
    assert result.exec_risk == pytest.approx(0.005, abs=RISK_TOL)
    assert result.policy == {0: A, 2: A, 1: B, 5: A}


def test_rao_star_backup_excludes_actions_over_the_current_bound():
    # Delta = 0.1. root -X-> m (0.6), n (0.4). m: a -> ka (0.5, r 0), kb (0.5, r 0.3);
    # c -> r 0.16 leaf; b -> safe leaf. n: d -> r 0.02 leaf (cost 0); e -> safe leaf (cost 3).
    # m (bound 0.1667) keeps a (er 0.15, Q 1) and c (er 0.16, Q 5); n (bound 0.025) takes d;
    # m's bound is then 0.1533, so when ka reveals a's cost (Q 6 > 5) the backup must not
    # switch m to c: that would make er(root) = 0.104.
    problem = ExplicitProblem(
        root="root",
        action_table={"root": ["X"], "m": ["a", "c", "b"], "n": ["d", "e"], "ka": ["z"]},
        outcome_table={
            ("root", "X"): [(0.6, "m"), (0.4, "n")],
            ("m", "a"): [(0.5, "ka"), (0.5, "kb")], ("m", "c"): [(1.0, "kc")], ("m", "b"): [(1.0, "safe_m")],
            ("n", "d"): [(1.0, "kd")], ("n", "e"): [(1.0, "safe_n")],
            ("ka", "z"): [(1.0, "kz")],
        },
        cost_table={("root", "X"): 0.0, ("m", "a"): 1.0, ("m", "c"): 5.0, ("m", "b"): 20.0,
                    ("n", "d"): 0.0, ("n", "e"): 3.0, ("ka", "z"): 10.0},
        terminal=frozenset({"kb", "kc", "safe_m", "kd", "safe_n", "kz"}),
        risk_table={"kb": 0.3, "kc": 0.16, "kd": 0.02},
    )
    result = rao_star(problem, 0.1)
    assert result.policy == {"root": "X", "m": "a", "ka": "z", "n": "d"}
    assert result.cost == pytest.approx(3.6, abs=COST_TOL)
    assert result.exec_risk == pytest.approx(0.098, abs=RISK_TOL)
    assert solve_exact(problem, 0.1).cost == pytest.approx(3.6, abs=COST_TOL)


def test_fixture_brute_force_agrees():
    evaluated = brute_force(regression_fixture())
    for delta, (cost, _, _) in FIXTURE_EXACT.items():
        assert brute_optimum(evaluated, delta) == pytest.approx(cost, abs=COST_TOL)


# ---------------------------------------------------------------------------------------
# Random trees against brute force.


@settings(max_examples=150, deadline=None)
@given(problem=trees(), delta_list=st.lists(deltas, min_size=1, max_size=3))
def test_solvers_against_brute_force(problem, delta_list):
    evaluated = brute_force(problem)
    for delta in delta_list:
        if 0.0 < delta < 1.0:
            assume(all(abs(risk - delta) > BOUNDARY_GAP for _, risk, _ in evaluated))
        optimum = brute_optimum(evaluated, delta)

        exact = solve_exact(problem, delta)
        assert exact.feasible == (optimum is not None)
        rao = rao_star(problem, delta)
        assert rao.status in ("solved", "infeasible")
        if optimum is None:
            assert not rao.feasible
            for result in (exact, rao):
                assert result.action is None and result.policy == {} and math.isinf(result.cost)
            continue

        assert exact.cost == pytest.approx(optimum, abs=COST_TOL)
        # Cost ties go to the lower execution risk.
        tied = [risk for cost, risk, _ in evaluated if risk <= delta and abs(cost - optimum) <= COST_TOL]
        assert exact.exec_risk == pytest.approx(min(tied), abs=RISK_TOL)
        for result in (exact, rao):
            if not result.feasible:
                continue
            cost, risk = reference_cost_risk(problem, result.policy)
            assert risk <= delta + RISK_TOL
            assert cost == pytest.approx(result.cost, abs=COST_TOL)
            assert risk == pytest.approx(result.exec_risk, abs=RISK_TOL)
            assert result.cost >= optimum - COST_TOL
            assert result.action == result.policy.get(problem.root)
            assert evaluate_policy(problem, result.policy) == pytest.approx((cost, risk), abs=COST_TOL)
        if delta >= 1.0:  # unconstrained: AO* with an admissible heuristic is optimal
            assert rao.feasible and rao.cost == pytest.approx(optimum, abs=COST_TOL)


# ---------------------------------------------------------------------------------------
# Determinism, infeasibility, budget, validation.


class Salted:
    """A node key whose hash (hence set / dict layout) depends on a salt, equality does not."""

    __slots__ = ("value", "salt")

    def __init__(self, value, salt):
        self.value, self.salt = value, salt

    def __hash__(self):
        return hash((self.salt * 7919 + 13, self.value))

    def __eq__(self, other):
        return isinstance(other, Salted) and other.value == self.value

    def __repr__(self):
        return f"Salted({self.value!r})"


def salted(problem, salt):
    s = lambda n: Salted(n, salt)  # noqa: E731
    return ExplicitProblem(
        root=s(problem.root),
        action_table={s(n): acts for n, acts in problem.action_table.items()},
        outcome_table={(s(n), a): [(p, s(c)) for p, c in outs] for (n, a), outs in problem.outcome_table.items()},
        cost_table={(s(n), a): c for (n, a), c in problem.cost_table.items()},
        terminal=frozenset(map(s, problem.terminal)), failure=frozenset(map(s, problem.failure)),
        risk_table={s(n): r for n, r in problem.risk_table.items()},
        heuristic_table={s(n): h for n, h in problem.heuristic_table.items()},
    )


def _stable(result):
    """Everything but the timing, with node keys unwrapped."""
    policy = [(getattr(n, "value", n), a) for n, a in result.policy.items()]
    return result._replace(wall_time_s=0.0, policy=policy)


@pytest.mark.parametrize("solver", ["rao_star", "exact"])
@pytest.mark.parametrize("seed", range(4))
def test_deterministic_and_independent_of_hash_order(solver, seed):
    problem = random_tree(_NumpySource(seed), max_depth=3, max_internal=12)
    for delta in (0.0, 0.05, 0.3, 1.0):
        reference = _stable(solve(problem, delta, solver))
        assert _stable(solve(problem, delta, solver)) == reference
        for salt in range(3):
            assert _stable(solve(salted(problem, salt), delta, solver)) == reference


def test_infeasible_bound_reported_not_raised():
    # Every policy risks at least 0.05: the root itself and a pruned 0.1 of one action's mass.
    problem = ExplicitProblem(
        root="s", action_table={"s": ["go", "wait"]},
        outcome_table={("s", "go"): [(0.9, "g")], ("s", "wait"): [(1.0, "w")]},
        cost_table={("s", "go"): 1.0, ("s", "wait"): 5.0},
        terminal=frozenset({"g", "w"}), risk_table={"s": 0.05},
    )
    for delta in (0.0, 0.04999):
        for result in (rao_star(problem, delta), solve_exact(problem, delta)):
            assert not result.feasible and result.status == "infeasible"
            assert result.action is None and result.policy == {} and math.isinf(result.cost)
    # go: er = 0.05 + 0.95 * 0.1 = 0.145 (pruned mass counts as failure); wait: er = 0.05.
    for delta, (action, cost, risk) in {0.05: ("wait", 5.0, 0.05), 0.145: ("go", 1.0, 0.145)}.items():
        for result in (rao_star(problem, delta), solve_exact(problem, delta)):
            assert result.feasible and result.action == action
            assert result.cost == pytest.approx(cost, abs=COST_TOL)
            assert result.exec_risk == pytest.approx(risk, abs=RISK_TOL)


@pytest.mark.parametrize("solver", ["rao_star", "exact"])
def test_execution_risk_is_a_probability(solver):
    # Probabilities may sum to 1 + PROB_SUM_TOL; all-failure children must still give er = 1.
    problem = ExplicitProblem(root="s", action_table={"s": ["a"]},
                              outcome_table={("s", "a"): [(0.5000000001, "f"), (0.5, "g")]},
                              cost_table={("s", "a"): 1.0}, failure=frozenset({"f", "g"}))
    result = solve(problem, 1.0, solver)
    assert result.feasible and result.exec_risk == 1.0


def test_exact_breaks_cost_ties_by_lower_risk():
    # root -X-> c1, c2 (1/2 each); c1: A (1, er .2) or B (2, safe); c2: A (1, er .1) or B (2, safe).
    # Delta = 0.12 rules out (A, A); (A, B) and (B, A) both cost 1.5, with er 0.1 and 0.05.
    problem = ExplicitProblem(
        root="root", action_table={"root": ["X"], "c1": ["A", "B"], "c2": ["A", "B"]},
        outcome_table={("root", "X"): [(0.5, "c1"), (0.5, "c2")],
                       ("c1", "A"): [(1.0, "r1")], ("c1", "B"): [(1.0, "s1")],
                       ("c2", "A"): [(1.0, "r2")], ("c2", "B"): [(1.0, "s2")]},
        cost_table={("root", "X"): 0.0, ("c1", "A"): 1.0, ("c1", "B"): 2.0, ("c2", "A"): 1.0, ("c2", "B"): 2.0},
        terminal=frozenset({"r1", "s1", "r2", "s2"}), risk_table={"r1": 0.2, "r2": 0.1},
    )
    result = solve_exact(problem, 0.12)
    assert result.policy == {"root": "X", "c1": "B", "c2": "A"}
    assert result.cost == pytest.approx(1.5, abs=COST_TOL)
    assert result.exec_risk == pytest.approx(0.05, abs=RISK_TOL)


@pytest.mark.parametrize("solver", ["rao_star", "exact"])
def test_risk_of_an_inner_node_scales_what_follows(solver):
    # er(root) = 0.5 + 0.5 * er(c): c's risky action (er 0.3, cost 1) gives 0.65, its safe one
    # (cost 4) 0.5, so Delta = 0.7 admits the risky one and Delta = 0.6 does not.
    problem = ExplicitProblem(
        root="root", action_table={"root": ["X"], "c": ["risky", "safe"]},
        outcome_table={("root", "X"): [(1.0, "c")], ("c", "risky"): [(1.0, "f")], ("c", "safe"): [(1.0, "g")]},
        cost_table={("root", "X"): 0.0, ("c", "risky"): 1.0, ("c", "safe"): 4.0},
        terminal=frozenset({"f", "g"}), risk_table={"root": 0.5, "f": 0.3},
    )
    for delta, (action, cost, risk) in {0.7: ("risky", 1.0, 0.65), 0.6: ("safe", 4.0, 0.5)}.items():
        result = solve(problem, delta, solver)
        assert result.policy == {"root": "X", "c": action}
        assert result.cost == pytest.approx(cost, abs=COST_TOL)
        assert result.exec_risk == pytest.approx(risk, abs=RISK_TOL)
    assert not solve(problem, 0.49, solver).feasible


def test_terminal_root():
    problem = ExplicitProblem(root="t", action_table={}, outcome_table={}, cost_table={},
                              risk_table={"t": 0.2}, heuristic_table={"t": 3.0})
    for solver in ("rao_star", "exact"):
        ok = solve(problem, 0.2, solver)
        assert ok.feasible and ok.action is None and ok.policy == {} and ok.cost == 3.0 and ok.exec_risk == 0.2
        assert not solve(problem, 0.1, solver).feasible


def test_budget_exhausted_is_not_feasible():
    result = rao_star(regression_fixture(), 0.2, max_expansions=2)
    assert result.status == "budget_exhausted" and not result.feasible and result.action is None
    assert result.nodes_expanded == 2


def test_solve_dispatch():
    problem = regression_fixture()
    assert _stable(solve(problem, 0.1001, "exact")) == _stable(solve_exact(problem, 0.1001))
    assert _stable(solve(problem, 0.1001)) == _stable(rao_star(problem, 0.1001))
    with pytest.raises(ValueError, match="unknown solver"):
        solve(problem, 0.1, "value_iteration")


def _one_step(outs, risk=0.0):
    return ExplicitProblem(root="s", action_table={"s": ["a"]}, outcome_table={("s", "a"): outs},
                           cost_table={("s", "a"): 1.0}, terminal=frozenset({"x", "y"}), risk_table={"s": risk})


@pytest.mark.parametrize(
    "problem, delta, message",
    [
        (_one_step([(0.7, "x"), (0.7, "y")]), 0.1, "sum to"),
        (_one_step([(-0.1, "x"), (1.0, "y")]), 0.1, "not in"),
        (_one_step([(float("nan"), "x")]), 0.1, "not in"),
        (_one_step([(1.0, "x")], risk=1.5), 0.1, "not a probability"),
        (_one_step([(1.0, "x")]), -0.1, "risk_bound"),
        (_one_step([(1.0, "x")]), float("nan"), "risk_bound"),
    ],
)
@pytest.mark.parametrize("solver", ["rao_star", "exact"])
def test_invalid_inputs_raise(problem, delta, message, solver):
    with pytest.raises(ValueError, match=message):
        solve(problem, delta, solver)


@pytest.mark.parametrize("solver", ["rao_star", "exact"])
def test_non_tree_rejected(solver):
    problem = ExplicitProblem(
        root="s", action_table={"s": ["a"], "m": ["b"]},
        outcome_table={("s", "a"): [(0.5, "m"), (0.5, "m")], ("m", "b"): [(1.0, "t")]},
        cost_table={("s", "a"): 1.0, ("m", "b"): 1.0}, terminal=frozenset({"t"}),
    )
    with pytest.raises(ValueError, match="two paths"):
        solve(problem, 1.0, solver)


@settings(max_examples=150, deadline=None)
@given(problem=trees())
def test_safest_action_against_brute_force(problem):
    """The fallback's policy has the least execution risk of every deterministic policy
    (enumerated and evaluated independently), and its action and cost are those of one of them.
    Its tie-break by cost is checked on hand-solved trees below: on random trees near-ties that
    only rounding separates make the brute-force tie set ill-defined."""
    evaluated = brute_force(problem)
    action, er, cost = safest_action(problem)
    assert er == pytest.approx(min(risk for _, risk, _ in evaluated), abs=RISK_TOL)
    if _terminal(problem, problem.root):
        assert action is None
    else:
        assert any(pol.get(problem.root) == action and abs(risk - er) <= RISK_TOL and abs(c - cost) <= COST_TOL
                   for c, risk, pol in evaluated)


def test_safest_action_hand_solved():
    """Root actions: A reaches a failure w.p. 0.5 (er 0.5, cost 1), B is safe but dear (cost 9),
    C reaches a node whose cheap action is risky and dear one safe (er 0, cost 2 + 3)."""
    problem = ExplicitProblem(
        root="r", action_table={"r": ["A", "B", "C"], "m": ["cheap", "safe"]},
        outcome_table={("r", "A"): [(0.5, "f"), (0.5, "ok")], ("r", "B"): [(1.0, "ok")], ("r", "C"): [(1.0, "m")],
                       ("m", "cheap"): [(1.0, "f")], ("m", "safe"): [(1.0, "ok")]},
        cost_table={("r", "A"): 1.0, ("r", "B"): 9.0, ("r", "C"): 2.0, ("m", "cheap"): 0.0, ("m", "safe"): 3.0},
        terminal=frozenset({"f", "ok"}), failure=frozenset({"f"}))
    assert safest_action(problem) == ("C", 0.0, 5.0)
    assert rao_star(problem, 0.0).action == "C"   # the same policy is also the cheapest within 0
    # Equal risks go to the cheaper action: B and C both safe, B now the cheaper.
    cheaper_b = ExplicitProblem(root=problem.root, action_table=problem.action_table, outcome_table=problem.outcome_table,
                                cost_table={**problem.cost_table, ("r", "B"): 4.0},
                                terminal=problem.terminal, failure=problem.failure)
    assert safest_action(cheaper_b) == ("B", 0.0, 4.0)


def test_safest_action_when_every_policy_fails():
    """A root that is itself a failure (r = 1): every policy has er 1, so the cheapest is taken,
    down the tree too (the safer but dearer 'safe' below 'm' is not chosen)."""
    problem = ExplicitProblem(
        root="r", action_table={"r": ["A", "B"], "m": ["safe", "cheap"]},
        outcome_table={("r", "A"): [(1.0, "m")], ("r", "B"): [(1.0, "ok")],
                       ("m", "safe"): [(1.0, "ok")], ("m", "cheap"): [(1.0, "f")]},
        cost_table={("r", "A"): 1.0, ("r", "B"): 3.0, ("m", "safe"): 5.0, ("m", "cheap"): 0.5},
        terminal=frozenset({"f", "ok"}), failure=frozenset({"r", "f"}))
    assert safest_action(problem) == ("A", 1.0, 1.5)
