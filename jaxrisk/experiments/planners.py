"""The planners the closed loop runs: the paper's Table 1 rows, and planners written outside
the package.

Built-in (names of the paper's Table 1):

- ``ours``: intent recognition + RAO* under the risk bound; ``ours_exact``: the exact solver.
- ``conservative``: the same planner and risk model with the agents' maneuver distribution
  fixed at uniform; the clock within each maneuver is still estimated from the window.
- ``risky``: the same with the distribution fixed at the most favourable maneuver (left
  turn: ``slow_down``; lane change: ``keep_lane``).
- ``oracle``: the same given each agent's true maneuver (its drawn maneuver with probability
  1; the clock is still estimated from the window): the upper bound of any intent recognizer
  in this world.
- ``acceleration_based`` (left turn): no planner; turn once the agent's measured
  acceleration falls below ``experiment.acceleration_threshold_mps2`` or once it has passed
  the conflict point, and keep turning after that.

Plug-ins. Any class that satisfies :class:`Planner` runs in ``jaxrisk sweep`` beside the
built-in rows: ``jaxrisk sweep --planner-plugin mymodule:MyPlanner``. Each control period the
loop filters and predicts every agent (with the plug-in's :meth:`Planner.belief`, if any),
builds the risk tables of the live trials in pieces, and hands each piece to
:meth:`Planner.plan`, which returns one :class:`PlanOutcome` per live trial of the piece.
"""

from __future__ import annotations

import importlib
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

from ..planner.problem import safest_action
from ..planner.registry import solve
from ..planner.vehicle import PlanningTables, VehicleProblem

BUILTIN = ("ours", "ours_exact", "oracle", "conservative", "risky", "acceleration_based")
TRUE_MANEUVERS = "true_maneuvers"
"""What :meth:`Planner.belief` returns to plan on every agent's true maneuver (``oracle``)."""
FAVOURABLE = {"left_turn": "slow_down", "lane_change": "keep_lane"}


class SearchJob(NamedTuple):
    """What a planner needs besides the tables: ``VehicleProblem`` keyword arguments, the risk
    bound, the solver's name, its options (``planner.max_expansions``) and ``planner.fallback``
    (``"safest"``: where no policy meets the bound, the outcome carries the first action of the
    least-execution-risk policy; ``"action"``: none, the loop takes the scenario's rule)."""

    problem_args: dict
    risk_bound: float
    solver: str
    options: dict
    fallback: str


class PlanOutcome(NamedTuple):
    """One trial's plan: feasible (a policy within the bound was found), action (index into
    ``ego.actions``; when not feasible, the planner's own fallback, or None for the scenario's
    ``Scenario.fallback_action``), exec_risk (the policy's execution risk, the claim the sweep reports),
    search_ms (wall time), nodes_expanded, pruned_mass (joint branch mass dropped by epsilon at
    the AND nodes the search generated). Where no step risk is positive the optimal policy needs no
    search (``VehicleProblem.riskless_action``): exec_risk, search_ms, nodes_expanded and
    pruned_mass are then 0."""

    feasible: bool
    action: int | None
    exec_risk: float
    search_ms: float
    nodes_expanded: int
    pruned_mass: float


@runtime_checkable
class Planner(Protocol):
    """A planner the closed loop can run (built-in or plug-in).

    ``name`` names its rows in ``results.json`` (with the risk bound: ``name_delta0.001``).
    ``belief(kind, maneuvers)`` returns the maneuver distribution (M,) that replaces the
    recognized one before prediction (clocks are still estimated), :data:`TRUE_MANEUVERS` to
    replace it by each agent's true maneuver, or None to plan on the recognizer's belief. ``plan(tables, count, job)`` chooses for rows ``0..count-1`` of a
    piece of host-side ``PlanningTables`` (numpy, leading axis the piece's trials; rows past
    ``count`` are padding) and returns ``count`` :class:`PlanOutcome`. It runs in the loop's
    process.
    """

    name: str

    def belief(self, kind: str, maneuvers: Sequence[str]) -> Sequence[float] | str | None: ...

    def plan(self, tables: PlanningTables, count: int, job: SearchJob) -> list[PlanOutcome]: ...


def solve_piece(tables: PlanningTables, count: int, job: SearchJob) -> list[PlanOutcome]:
    """Search rows 0..count-1 of a piece with the job's solver. Module-level, so worker
    processes can run it."""
    out = []
    for problem in VehicleProblem.piece(tables, count, **job.problem_args):
        if problem.riskless_action is not None:  # every node risk 0: the cheapest policy, no search
            out.append(PlanOutcome(True, problem.riskless_action, 0.0, 0.0, 0, 0.0))
            continue
        res = solve(problem, job.risk_bound, job.solver, **job.options)
        feasible, action, ms = res.feasible and res.action is not None, res.action, res.wall_time_s * 1e3
        if not feasible:
            action = None
            if job.fallback == "safest":
                t0 = time.perf_counter()
                action = safest_action(problem)[0]
                ms += (time.perf_counter() - t0) * 1e3
        out.append(PlanOutcome(feasible, action, res.exec_risk, ms, res.nodes_expanded, problem.pruned_mass))
    return out


@dataclass(frozen=True)
class SearchPlanner:
    """A built-in row: RAO* (or the exact solver) on the risk tables, with the agents'
    maneuver distribution recognized (``ours``), true (``oracle``), uniform (``conservative``)
    or fixed at the most favourable maneuver (``risky``)."""

    name: str

    def belief(self, kind: str, maneuvers: Sequence[str]) -> Sequence[float] | str | None:
        m = len(maneuvers)
        if self.name == "oracle":
            return TRUE_MANEUVERS
        if self.name == "conservative":
            return [1.0 / m] * m
        if self.name == "risky":
            return [float(x == FAVOURABLE[kind]) for x in maneuvers]
        return None

    def plan(self, tables: PlanningTables, count: int, job: SearchJob) -> list[PlanOutcome]:
        return solve_piece(tables, count, job)

    @property
    def solver(self) -> str:
        return "exact" if self.name == "ours_exact" else "rao_star"


def load_plugin(ref: str) -> Planner:
    """``"module:Class"`` (or ``"module:factory"``) -> a :class:`Planner` instance; errors name
    the reference and what is missing. The module is looked up on ``sys.path`` and, as
    ``python -m`` would, in the current directory (the ``jaxrisk`` script does not put it there)."""
    module_name, sep, attr = ref.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"planner plugin {ref!r} must be 'module:Class'")
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"planner plugin {ref!r}: cannot import {module_name!r} ({exc})") from None
    try:
        obj = getattr(module, attr)()
    except AttributeError:
        raise ValueError(f"planner plugin {ref!r}: {module_name} has no {attr!r}") from None
    if not isinstance(obj, Planner) or not isinstance(getattr(obj, "name", None), str):
        raise ValueError(f"planner plugin {ref!r} must provide name (str), belief() and plan()")
    if obj.name in BUILTIN:
        raise ValueError(f"planner plugin {ref!r} is named {obj.name!r}, a built-in planner's name")
    return obj


@dataclass(frozen=True)
class PlannerSpec:
    """A row of Table 1: a planner and its risk bound (None for ``acceleration_based``).
    ``plugin`` ("module:Class") runs a planner written outside the package; its ``name`` is
    then the plug-in's."""

    name: str
    risk_bound: float | None = None
    plugin: str | None = None

    def __post_init__(self):
        if self.plugin is not None:
            object.__setattr__(self, "name", load_plugin(self.plugin).name)
        elif self.name not in BUILTIN:
            raise ValueError(f"unknown planner {self.name!r}; expected one of {BUILTIN}")
        if self.name == "acceleration_based":
            object.__setattr__(self, "risk_bound", None)
        elif self.risk_bound is None or not 0.0 <= self.risk_bound <= 1.0:
            raise ValueError(f"planner {self.name!r} needs a risk bound in [0, 1], got {self.risk_bound}")

    @property
    def label(self) -> str:
        return self.name if self.risk_bound is None else f"{self.name} (Delta={self.risk_bound:g})"

    @property
    def row(self) -> str:
        """The row's name in ``results.json`` and ``chunks/``."""
        return self.name if self.risk_bound is None else f"{self.name}_delta{self.risk_bound:g}"

    def planner(self) -> Planner | None:
        """The planner object (None for ``acceleration_based``, which the loop runs itself)."""
        if self.plugin is not None:
            return load_plugin(self.plugin)
        return None if self.name == "acceleration_based" else SearchPlanner(self.name)
