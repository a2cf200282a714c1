"""Checks of the lane-change world itself, before any planner claim (README "Lane change").

- :func:`lane_change_calibration`: the lateral move of the simulated lane changes against the
  annotated lane changes of the GPS recordings (``../shared/data/gps-lane-changes``). Every
  profile, recorded or simulated, is fitted by least squares with a minimum-jerk move
  ``y(t) = y0 + W p((t - t0) / D)`` (p the quintic of ``world.drivers.min_jerk``; the kernel of a
  discretionary lane change is close to this fifth-order polynomial, Wang, Li & Li 2014), and
  compared by its duration ``D``, the time between 5 % and 95 % of the displacement (how
  duration is usually measured from trajectories; literature reviewed by Toledo & Zohar 2007
  puts the mean at 5-6 s) and the peak lateral speed ``1.875 |W| / D``.
- :func:`classify_near_collisions`: what each near collision of a closed-loop row was: the
  nearest agent's position relative to the ego (ahead / beside / behind: its centre more than
  ``AHEAD_M`` in front of the ego's, within that, or more than that behind; nearest in the world's
  near-collision metric, ``world.near_collision``), and whether the agent or the ego
  was changing lanes (more than ``CHANGING_M`` off the lane it started in / off a lane centre).
  The world's principle: a started maneuver is visible early enough that an ego that reads it
  (``oracle``) avoids the conflict, while one that ignores intentions (``risky``) does not; its
  near collisions are then agents' cut-ins ahead of or beside it.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from ..config import ScenarioConfig
from ..data import gps_lane_changes as gps
from ..intent.from_config import fit_library, intent_model
from ..world.demos import Demonstrations, generate_demonstrations
from ..world.drivers import KEEP_LANE
from .planners import PlannerSpec
from .results import TrialRecords
from .sweep import load_row, run_sweep

CHANGING_M = 0.3
"""Lateral distance (m) from the start lane (agent) or from a lane centre (ego) that counts as
changing lanes: beyond the drift of lane keeping (sigma 0.05 m/s lateral noise)."""
AHEAD_M = 1.5
"""Along-road centre offset (m, a third of a vehicle length) beyond which the agent is ahead of
(or behind) the ego rather than beside it."""
PERCENTILES = (10, 50, 90)


def _min_jerk(tau):
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def _tau_at(fraction: float) -> float:
    grid = np.linspace(0.0, 1.0, 100_001)
    return float(grid[np.searchsorted(_min_jerk(grid), fraction)])


SPAN_5_95 = _tau_at(0.95) - _tau_at(0.05)
"""Share of a minimum-jerk move's duration between 5 % and 95 % of its displacement."""


def fit_min_jerk(t: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float, float]:
    """Least-squares minimum-jerk fit of one lateral profile: (y0, W, t0, D, rms residual)."""
    t, y = np.asarray(t, np.float64), np.asarray(y, np.float64)
    head, tail = y[: max(2, len(y) // 6)].mean(), y[-max(2, len(y) // 6):].mean()
    width = np.clip(tail - head, -9.0, 9.0)
    # Start the fit where the profile crosses half its displacement, minus half a typical move.
    half = t[np.argmin(np.abs(y - 0.5 * (head + tail)))]
    p0 = [head, width, float(np.clip(half - 3.0, t[0], t[-1] - 0.5)), 6.0]
    fit = least_squares(lambda p: p[0] + p[1] * _min_jerk((t - p[2]) / p[3]) - y, p0,
                        bounds=([-np.inf, -10.0, t[0] - 10.0, 0.5], [np.inf, 10.0, t[-1], 20.0]))
    y0, w, t0, d = fit.x
    return float(y0), float(w), float(t0), float(d), float(np.sqrt(np.mean(fit.fun**2)))


def profile_statistics(profiles, min_width_m: float = 2.0, max_rms_m: float = 0.5) -> dict:
    """Fit every (t, y) profile; keep fits whose displacement exceeds ``min_width_m`` and whose
    rms residual is below ``max_rms_m`` (a completed lane change the model explains); return
    percentiles (``PERCENTILES``) of duration_s, duration_5_95_s, peak_lateral_speed_mps,
    displacement_m, with the counts fitted and kept."""
    fits = np.array([fit_min_jerk(t, y) for t, y in profiles]).reshape(-1, 5)
    keep = (np.abs(fits[:, 1]) > min_width_m) & (fits[:, 4] < max_rms_m)
    w, d = np.abs(fits[keep, 1]), fits[keep, 3]
    values = {"duration_s": d, "duration_5_95_s": SPAN_5_95 * d, "peak_lateral_speed_mps": 1.875 * w / d,
              "displacement_m": w}
    return {"fitted": int(len(fits)), "kept": int(keep.sum()),
            **{k: [float(x) for x in np.percentile(v, PERCENTILES)] if len(v) else None for k, v in values.items()}}


def _demo_profiles(demos: Demonstrations):
    out = []
    for i in np.flatnonzero(demos.maneuver != KEEP_LANE):
        y = demos.positions[i, : demos.lengths[i], 1]
        out.append((np.arange(len(y)) * demos.control_period, y))
    return out


def lane_change_calibration(cfg: ScenarioConfig, demos: Demonstrations, gps_root=None) -> dict:
    """The minimum-jerk statistics of the simulated lane changes (``demos``, of ``cfg``'s world)
    beside those of the GPS recordings' annotated lane changes (isolated ones: no other
    annotation in the window; all trips); ``gps`` is None when the recordings are absent."""
    g = cfg.lane_change
    w = cfg.world.lane_width_m
    configured = {"duration_s": [g.lane_change_duration_s.lo, g.lane_change_duration_s.hi],
                  "peak_lateral_speed_mps": [min(1.875 * w / g.lane_change_duration_s.hi, cfg.world.max_lateral_speed_mps),
                                             min(1.875 * w / g.lane_change_duration_s.lo, cfg.world.max_lateral_speed_mps)]}
    out = {"percentiles": list(PERCENTILES), "configured": configured, "simulated": profile_statistics(_demo_profiles(demos))}
    root = gps.DATA_ROOT if gps_root is None else gps_root
    try:
        windows = gps.load_windows(root, trips=gps.TRIPS)
    except FileNotFoundError:
        out["gps"] = None
        return out
    d, meta = windows.demos, windows.meta
    idx = np.flatnonzero((d.maneuver != gps.KEEP) & (meta.other_events == 0))
    profiles = [(np.arange(d.lengths[i]) * d.control_period, d.positions[i, : d.lengths[i], 1]) for i in idx]
    out["gps"] = profile_statistics(profiles)
    return out


def classify_near_collisions(cfg: ScenarioConfig, rec: TrialRecords) -> dict:
    """Counts of a row's near collisions by kind (module docstring): keys
    ``"<agent maneuver> <ahead|beside|behind> <agent changing|agent in lane> <ego changing|ego in lane>"``."""
    w = cfg.world.lane_width_m
    names = cfg.agents.maneuvers
    scale = np.array(cfg.world.safety_scale)  # the world's near-collision metric (Scenario.ego_agent_distance)
    kinds = Counter()
    for i in np.flatnonzero(rec.outcome == 1):
        k = int(rec.steps[i])
        pos = rec.positions[i, k]
        dist = np.where(rec.agent_mask[i], np.linalg.norm((pos[1:] - pos[0]) * scale, axis=-1), np.inf)
        j = int(np.argmin(dist))
        dx = pos[1 + j, 0] - pos[0, 0]
        where = "ahead" if dx > AHEAD_M else ("behind" if dx < -AHEAD_M else "beside")
        agent_moving = abs(pos[1 + j, 1] - rec.positions[i, 0, 1 + j, 1]) > CHANGING_M
        ego_off_centre = abs(pos[0, 1] - w * np.round(pos[0, 1] / w)) > CHANGING_M
        kinds[f"{names[rec.agent_maneuver[i, j]]} {where} "
              f"{'agent changing' if agent_moving else 'agent in lane'} "
              f"{'ego changing' if ego_off_centre else 'ego in lane'}"] += 1
    return dict(kinds.most_common())


def near_collisions_by_row(cfg: ScenarioConfig, sweep_dir, specs) -> dict:
    """{row: :func:`classify_near_collisions` of that row} for the rows of a sweep in ``sweep_dir``."""
    return {spec.row: classify_near_collisions(cfg, load_row(Path(sweep_dir) / "chunks" / spec.row))
            for spec in specs}


def format_calibration(cal: dict) -> str:
    p = "/".join(f"p{q}" for q in cal["percentiles"])
    lines = [f"lane-change lateral move ({p}); minimum-jerk fits"]
    sources = [("simulated", cal["simulated"]), ("GPS recordings", cal.get("gps"))]
    for key in ("duration_s", "duration_5_95_s", "peak_lateral_speed_mps", "displacement_m"):
        cells = [f"{name}: " + ("n/a" if s is None or s[key] is None else " / ".join(f"{x:.2f}" for x in s[key]))
                 for name, s in sources]
        lines.append(f"  {key:24s} " + "   ".join(cells))
    for name, s in sources:
        if s is not None:
            lines.append(f"  {name}: {s['kept']} of {s['fitted']} profiles kept")
    return "\n".join(lines)


VALIDATION_ROWS = ("oracle", "risky")


def check_world(cfg: ScenarioConfig, trials: int, seed: int, out_dir, gps_root=None, backend=None) -> dict:
    """The calibration and the validation of a lane-change world: ``trials`` closed-loop trials of
    ``oracle`` and ``risky`` (at ``planner.risk_bound``, tubes fitted on the world's
    demonstrations) with their near collisions classified. Writes ``world_check.json`` (and the
    rows' sweep files) under ``out_dir``; returns its content."""
    if cfg.kind != "lane_change":
        raise ValueError(f"check-world checks a lane-change world, not {cfg.kind!r}")
    out_dir = Path(out_dir)
    demos = generate_demonstrations(cfg, cfg.experiment.demo_seed, cfg.experiment.demos_per_maneuver)
    model = intent_model(cfg, fit_library(cfg, demos))
    specs = [PlannerSpec(name, cfg.planner.risk_bound) for name in VALIDATION_ROWS]
    res = run_sweep(cfg, model, specs, trials=trials, seed=seed, out_dir=out_dir / "validation", resume=True,
                    backend=backend)
    kinds = near_collisions_by_row(cfg, out_dir / "validation", specs)
    result = {"config": cfg.name, "trials": trials, "seed": seed,
              "calibration": lane_change_calibration(cfg, demos, gps_root),
              "validation": [{"planner": spec.row, "success_rate": row.success_rate, "success_ci95": row.success_ci95,
                              "near_collisions": kinds[spec.row]} for spec, row in zip(specs, res.rows)]}
    (out_dir / "world_check.json").write_text(json.dumps(result, indent=2))
    return result


def format_check(result: dict) -> str:
    lines = [format_calibration(result["calibration"]), f"closed loop, {result['trials']} trials, seed {result['seed']}:"]
    for row in result["validation"]:
        lo, hi = row["success_ci95"]
        lines.append(f"  {row['planner']:<20s} success {100 * row['success_rate']:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]")
        lines += [f"    {n:4d} near collisions: {kind}" for kind, n in row["near_collisions"].items()]
    return "\n".join(lines)
