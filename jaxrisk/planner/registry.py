"""The solvers by name: the one list that the config validation, the closed loop and the
command line read."""

from __future__ import annotations

from collections.abc import Callable

from ..options import SolverName
from .exact import solve_exact
from .problem import CCProblem, SearchResult
from .rao_star import rao_star

Solver = Callable[..., SearchResult]
"""``solver(problem, risk_bound, **options) -> SearchResult``."""

SOLVERS: dict[SolverName, Solver] = {SolverName.RAO_STAR: rao_star, SolverName.EXACT: solve_exact}
assert set(SOLVERS) == set(SolverName), "every SolverName needs a solver"


def solve(problem: CCProblem, risk_bound: float, solver: str = "rao_star", **options) -> SearchResult:
    """Run the solver named ``solver`` (a key of ``SOLVERS``)."""
    try:
        fn = SOLVERS[solver]
    except KeyError:
        raise ValueError(f"unknown solver {solver!r}; expected one of {tuple(SOLVERS)}") from None
    return fn(problem, risk_bound, **options)
