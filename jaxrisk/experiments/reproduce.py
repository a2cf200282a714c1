"""``jaxrisk reproduce``: regenerate every result file and committed figure from the defaults.

Steps, each written as soon as it is done (a rerun with the same ``--out`` resumes the
closed-loop sweeps chunk by chunk instead of starting over):

1. demonstrations and scenario figures (``FIGURES/scenario_*.png``, ``FIGURES`` = ``--figures``,
   default ``figures/``);
2. intent evaluation, ``OUT/<scenario>/intent.json``;
3. Table 1: ``OUT/<scenario>/results.json`` and ``trials.csv`` for the paper's rows and
   ``oracle``, and one trial figure per scenario (``figures/trial_*.png``); for the lane change
   also ``OUT/lane_change/world_check.json`` (``world_check``: the lateral move against the GPS
   recordings, the rows' near collisions by kind);
3b. model mismatch: ``OUT/<scenario>/mismatch.json`` (the mismatch signal's calibration, false
   alarms on the held-out nominal drivers, detection on shifted ones) and the shifted-driver
   sweep ``OUT/<scenario>_shifted/`` (the ``<scenario>_shifted`` config's drivers, planned with the
   tubes and calibration of the nominal world; rows ``SHIFTED_ROWS``);
4. the risk-bound sweeps (Fig. 5), ``OUT/risk_sweep/`` (left turn, the paper's bounds) and
   ``OUT/risk_sweep_lane_change/`` (``RISK_SWEEPS``), each with ``figures/<dir>.png``;
5. the planning-time profile (Fig. 7), ``OUT/profile/planning_time.json`` and
   ``figures/planning_time.png``;
6. tube refinement and the real-data evaluation, ``OUT/refine/*.json``, ``figures/refine.png``;
7. ``OUT/report.md``: every table next to the paper's numbers, with 95 % intervals.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import jax

from .. import compile_cache
from ..config import load_config, replace
from ..intent.from_config import fit_library, intent_model
from ..world.demos import generate_demonstrations, save_demonstrations
from .figures import PAPER_FIG5, plot_scenario, plot_trial
from .intent_eval import PAPER_TESTS, evaluate, summary_line
from .mismatch_eval import evaluate_mismatch
from .planners import PlannerSpec
from .profile import run_profile
from .refine_report import run_refine_report
from .sweep import load_row, run_risk_sweep, run_sweep
from .world_check import format_calibration, lane_change_calibration, near_collisions_by_row

CONFIGS = ("left_turn", "lane_change")
"""The shipped configs the reproduction runs (``jaxrisk.config.load_config`` takes names)."""
# Table 1 of the paper: (planner, risk bound) -> (success %, completion time s);

# ``oracle`` (each agent's true maneuver) is ours, not the paper's: (None, None).
PAPER_TABLE1 = {
    "left_turn": {("oracle", 0.001): (None, None), ("conservative", 0.001): (100.0, 9.60),
                  ("risky", 0.001): (56.8, 4.80), ("acceleration_based", None): (82.1, 8.87),
                  ("ours", 0.001): (100.0, 8.64)},
    "lane_change": {("oracle", 0.001): (None, None), ("conservative", 0.001): (100.0, 26.74),
                    ("risky", 0.001): (28.6, 19.20), ("ours", 0.001): (100.0, 24.67), ("ours", 0.01): (99.8, 23.19)},
}
RISK_SWEEPS = {"left_turn": ("risk_sweep", PAPER_FIG5["risk_bound"]),
               "lane_change": ("risk_sweep_lane_change", (0.0001, 0.001, 0.01, 0.1, 0.5))}
"""Per scenario: the risk-bound sweep's directory (and figure name) and its bounds. The paper's
Fig. 5 is the left turn's; the lane change's has no paper counterpart."""

SHIFTED_ROWS = {
    "left_turn": [("conservative", 0.001), ("risky", 0.001), ("acceleration_based", None), ("ours", 0.001)],
    "lane_change": [("conservative", 0.001), ("ours", 0.001)],
}
"""The shifted-driver sweep's rows (at the Table 1 trial count): every Table 1 row of the left turn;
the two rows with a stated target in the lane change, whose rows take ten times as long."""


@dataclass(frozen=True)
class ReproduceSettings:
    """What a reproduction runs; every stage scales with it.

    trials: closed-loop trials per Table 1 / Fig. 5 row (None: ``experiment.trials``);
    demos_per_maneuver: demonstrations per maneuver for the tubes and the held-out drivers
    (None: ``experiment.demos_per_maneuver``); paper_tests_fraction: share of the paper
    protocol's tests; profile: the Fig. 7 grid, with a per-cell budget (a cell over budget is
    reported as such, not dropped); refine_quick: the refinement report's smoke settings.
    """

    quick: bool
    trials: int | None
    demos_per_maneuver: int | None
    paper_tests_fraction: float
    profile: dict
    refine_quick: bool


FULL = ReproduceSettings(quick=False, trials=None, demos_per_maneuver=None, paper_tests_fraction=1.0,
                         profile=dict(agents=(1, 2, 3, 4, 5), horizons=(1, 2, 3, 4), repeats=5, budget_s=20.0),
                         refine_quick=False)
QUICK = ReproduceSettings(quick=True, trials=100, demos_per_maneuver=30, paper_tests_fraction=0.2,
                          profile=dict(agents=(1, 2, 3), horizons=(1, 2), repeats=2, budget_s=20.0),
                          refine_quick=True)


def _table1_specs(name: str):
    return [PlannerSpec(p, b) for p, b in PAPER_TABLE1[name]]


def _reuse_rows(src: Path, dst: Path, rows: list[str]) -> None:
    """Copy the chunks of ``rows`` that the sweep in ``src`` already ran (the same config, model,
    seed, trial count and chunk size: the same trials, bit for bit) into the sweep in ``dst``,
    which then resumes past them; rows ``dst`` holds already are left alone."""
    for row in rows:
        have, want = src / "chunks" / row, dst / "chunks" / row
        if have.is_dir() and not want.exists():
            shutil.copytree(have, want)


def _release() -> None:
    """Drop the compiled programs and traces held in memory between stages that share few of
    them (the persistent compilation cache keeps them on disk). Every stage's programs kept made
    the process grow through the run, to 3.4-3.8 GB by the refinement."""
    jax.clear_caches()
    gc.collect()


def _step(title: str):
    print(f"== {title}", flush=True)
    return time.perf_counter()


def reproduce(out: Path, trials: int | None = None, quick: bool = False,
              figures: Path = Path("figures"), backend=None) -> dict:
    """Run every step (module docstring); returns the timings (s) per step. ``quick``: the
    ``QUICK`` settings (every stage smaller); ``trials`` overrides either's trial count.
    ``backend`` runs the closed-loop sweeps' chunks (``experiments.backends``; default: this
    process)."""
    settings = QUICK if quick else FULL
    if trials is not None:
        settings = dataclasses.replace(settings, trials=trials)
    out, figures_dir = Path(out), Path(figures)
    out.mkdir(parents=True, exist_ok=True)
    figures_dir.mkdir(parents=True, exist_ok=True)
    cache = compile_cache.describe(jax.config.jax_compilation_cache_dir)
    (out / "settings.json").write_text(json.dumps(dataclasses.asdict(settings) | {"compile_cache": cache}, indent=2))
    timings = {}
    for name in CONFIGS:
        t0 = _step(f"{name}: demonstrations, tubes, intent evaluation")
        cfg = load_config(name)
        if settings.demos_per_maneuver is not None:
            cfg = replace(cfg, experiment=dataclasses.replace(cfg.experiment,
                                                              demos_per_maneuver=settings.demos_per_maneuver))
        demos = generate_demonstrations(cfg, cfg.experiment.demo_seed, cfg.experiment.demos_per_maneuver)
        save_demonstrations(out / f"demos_{name}.npz", demos)
        plot_scenario(cfg, demos, figures_dir / f"scenario_{name}.png")
        (out / name).mkdir(exist_ok=True)
        lib = fit_library(cfg, demos)
        tests = max(1, round(settings.paper_tests_fraction * PAPER_TESTS[name]))
        intent = evaluate(cfg, lib=lib, paper_tests=tests)
        (out / name / "intent.json").write_text(json.dumps(intent.to_json(), indent=2))
        print(summary_line(intent), flush=True)
        timings[f"{name}_intent"] = time.perf_counter() - t0

        t0 = _step(f"{name}: Table 1")
        model = intent_model(cfg, lib)
        n = settings.trials or cfg.experiment.trials
        specs = _table1_specs(name)
        run_sweep(cfg, model, specs, trials=n, seed=cfg.experiment.seed, out_dir=out / name, resume=True,
                  backend=backend)
        ours = next(s for s in specs if s.name == "ours")
        data = load_row(out / name / "chunks" / ours.row)
        plot_trial(cfg, data, 0, ours.label, figures_dir / f"trial_{name}.png")
        if cfg.kind == "lane_change":
            check = {"calibration": lane_change_calibration(cfg, demos),
                     "near_collisions": near_collisions_by_row(cfg, out / name, specs)}
            (out / name / "world_check.json").write_text(json.dumps(check, indent=2))
        timings[f"{name}_table1"] = time.perf_counter() - t0

        t0 = _step(f"{name}: model mismatch (shifted drivers, tubes of the nominal world)")
        shifted = load_config(f"{name}_shifted")
        mism = evaluate_mismatch(cfg, model, demos, shifted)
        (out / name / "mismatch.json").write_text(json.dumps(mism, indent=2))
        print(f"{name}: mismatch threshold {mism['threshold_nats']:.2f} nats, held-out false alarms "
              f"{100 * mism['heldout']['flagged_with_hold_rate']:.2f} % of windows (with hold)", flush=True)
        shifted_specs = [PlannerSpec(p, b) for p, b in SHIFTED_ROWS[name]]
        run_sweep(shifted, model, shifted_specs, trials=n, seed=cfg.experiment.seed, out_dir=out / f"{name}_shifted",
                  resume=True)
        ours_shifted = next(s for s in shifted_specs if s.name == "ours")
        data = load_row(out / f"{name}_shifted" / "chunks" / ours_shifted.row)
        flagged = (data.flagged & data.agent_mask[:, None, :]).any(axis=(1, 2)).nonzero()[0]
        plot_trial(shifted, data, int(flagged[0]) if len(flagged) else 0, ours_shifted.label,
                   figures_dir / f"trial_{name}_shifted.png")
        timings[f"{name}_shifted"] = time.perf_counter() - t0

        t0 = _step(f"{name}: risk-bound sweep (Fig. 5)")
        sweep_dir, bounds = RISK_SWEEPS[name]
        _reuse_rows(out / name, out / sweep_dir, [PlannerSpec("ours", b).row for b in bounds])
        run_risk_sweep(cfg, model, list(bounds), trials=n, seed=cfg.experiment.seed, out_dir=out / sweep_dir,
                       resume=True, backend=backend)
        shutil.copyfile(out / sweep_dir / "risk_sweep.png", figures_dir / f"{sweep_dir}.png")
        timings[sweep_dir] = time.perf_counter() - t0
        _release()

    t0 = _step("planning-time profile (Fig. 7)")
    grid = settings.profile
    run_profile(grid["agents"], grid["horizons"], grid["repeats"], grid["budget_s"], out / "profile",
                config="lane_change")
    shutil.copyfile(out / "profile" / "planning_time.png", figures_dir / "planning_time.png")
    timings["profile"] = time.perf_counter() - t0
    _release()

    t0 = _step("tube refinement and real lane changes")
    run_refine_report(out / "refine", figures_dir, quick=settings.refine_quick, demos_dir=out)
    timings["refine"] = time.perf_counter() - t0

    timings["total"] = sum(timings.values())
    (out / "timings.json").write_text(json.dumps(timings, indent=2))
    report = render_report(out, timings, settings, cache)
    (out / "report.md").write_text(report)
    print(report)
    return timings


def _pct(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _table1(out: Path, name: str) -> list[str]:
    res = json.loads((out / name / "results.json").read_text())
    lines = [f"### {name} ({res['trials']} trials per row, seed {res['seed']})", "",
             "| planner | Δ | success % [95 % CI] | paper success % | completion s [95 % CI] | paper s "
             "| collisions % | timeouts % | fallback steps | planning ms median / p95 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for row in res["rows"]:
        paper = PAPER_TABLE1[name].get((row["planner"], row["risk_bound"]), (None, None))
        ct = row["completion_time_s"]
        ci = row["success_ci95"]
        time_text = "-" if ct["mean"] is None else f"{ct['mean']:.2f} [{ct['ci95'][0]:.2f}, {ct['ci95'][1]:.2f}]"
        lines.append(
            f"| {row['planner']} | {'-' if row['risk_bound'] is None else row['risk_bound']} | "
            f"{_pct(row['success_rate'])} [{_pct(ci[0])}, {_pct(ci[1])}] | "
            f"{'-' if paper[0] is None else paper[0]} | {time_text} | {'-' if paper[1] is None else paper[1]} | "
            f"{_pct(row['collision_rate'])} | {_pct(row['timeout_rate'])} | {row['fallback_steps']} | "
            f"{row['planning_time_ms']['median']:.2f} / {row['planning_time_ms']['p95']:.2f} |")
    return lines + [""]


def _rate_ci(row) -> str:
    lo, hi = row["collision_ci95"]
    return f"{_pct(row['collision_rate'])} [{_pct(lo)}, {_pct(hi)}]"


def _claim(row) -> str:
    c = row["claimed_exec_risk"]["chained_trial_mean"]
    return "-" if c is None else f"{100 * c:.3f}"


def mismatch_section(out: Path) -> list[str]:
    """Report section: the mismatch signal (``mismatch.json``) and claimed against observed
    near-collision rates on nominal and shifted drivers, side by side."""
    lines = ["## Model mismatch", "",
             "Tubes fitted and the mismatch signal calibrated on the nominal world; the shifted rows run the "
             "`<scenario>_shifted` drivers (every driver range 2.5 times as wide) against them. Claimed: the mean "
             "of the chained per-trial execution risks the planner claimed (%); observed: near-collision rate % "
             "[95 % CI]; flagged: share of live agent-steps the mismatch signal flagged.", "",
             "| scenario | held-out false alarms % of windows (with hold) | thresholds: likelihood nats / "
             "kinematic support m | shifted windows flagged % | faster than every demonstration: flagged at "
             "first window | slower than every demonstration: flagged at first window |",
             "|---|---|---|---|---|---|"]

    def first_window(m, key):
        d = m.get("shifted", {}).get(key, {})
        ff = d.get("flagged_at_first_window")
        return "-" if ff is None else f"{100 * ff:.0f} % of {d['tracks']}"

    for name in CONFIGS:
        path = out / name / "mismatch.json"
        if not path.exists():
            continue
        m = json.loads(path.read_text())
        support = m.get("support_threshold_m")
        lines.append(f"| {name} | {100 * m['heldout']['flagged_window_rate']:.2f} "
                     f"({100 * m['heldout']['flagged_with_hold_rate']:.2f}) | {m['threshold_nats']:.2f} / "
                     f"{'-' if support is None else f'{support:.2f}'} | "
                     f"{100 * m['shifted']['flagged_with_hold_rate']:.1f} | "
                     f"{first_window(m, 'faster_than_every_demonstration')} | "
                     f"{first_window(m, 'slower_than_every_demonstration')} |")
    lines += ["", "| scenario | planner | Δ | nominal claimed % | nominal observed % [95 % CI] | nominal flagged % "
                  "| shifted claimed % | shifted observed % [95 % CI] | shifted flagged % | shifted fallback steps "
                  "| shifted success % | shifted completion s |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in CONFIGS:
        nominal, shifted = out / name / "results.json", out / f"{name}_shifted" / "results.json"
        if not (nominal.exists() and shifted.exists()):
            continue
        nom = {(r["planner"], r["risk_bound"]): r for r in json.loads(nominal.read_text())["rows"]}
        for r in json.loads(shifted.read_text())["rows"]:
            n = nom.get((r["planner"], r["risk_bound"]))
            ct = r["completion_time_s"]["mean"]
            flag = lambda x: "-" if x is None or x.get("flagged_agent_step_rate") is None else \
                f"{100 * x['flagged_agent_step_rate']:.2f}"
            lines.append(
                f"| {name} | {r['planner']} | {'-' if r['risk_bound'] is None else r['risk_bound']} | "
                f"{'-' if n is None else _claim(n)} | {'-' if n is None else _rate_ci(n)} | {flag(n)} | "
                f"{_claim(r)} | {_rate_ci(r)} | {flag(r)} | {r['fallback_steps']} | {_pct(r['success_rate'])} | "
                f"{'-' if ct is None else f'{ct:.2f}'} |")
    return lines + [""]


def _risk_sweep_section(out: Path, name: str) -> list[str]:
    sweep_dir, _ = RISK_SWEEPS[name]
    path = out / sweep_dir / "risk_sweep.json"
    if not path.exists():
        return []
    sweep = json.loads(path.read_text())
    paper5 = dict(zip(PAPER_FIG5["risk_bound"], zip(PAPER_FIG5["success_pct"], PAPER_FIG5["completion_s"]))) \
        if name == "left_turn" else {}
    lines = [f"## Risk-bound sweep (Fig. 5, {name})", "",
             "| Δ | success % [95 % CI] | paper % | completion s | paper s | observed near-collision rate "
             "[95 % CI] | at or below Δ | claimed execution risk (mean of chained per-trial claims) |",
             "|---|---|---|---|---|---|---|---|"]
    for row, cal in zip(sweep["rows"], sweep["calibration"]):
        ps, pt = paper5.get(row["risk_bound"], ("-", "-"))
        ci, oc = row["success_ci95"], cal["observed_ci95"]
        ct = row["completion_time_s"]["mean"]
        lines.append(f"| {row['risk_bound']} | {_pct(row['success_rate'])} [{_pct(ci[0])}, {_pct(ci[1])}] | {ps} | "
                     f"{'-' if ct is None else f'{ct:.2f}'} | {pt} | {cal['observed_collision_rate']:.4f} "
                     f"[{oc[0]:.4f}, {oc[1]:.4f}] | {'yes' if oc[0] <= row['risk_bound'] else 'NO'} | "
                     f"{cal['claimed']['chained_trial_mean']:.2e} |")
    mono = sweep["monotone"]
    return lines + ["", f"Monotone within intervals: success {mono['success_decreasing']}, completion time "
                        f"{mono['completion_time_decreasing']}.", ""]


def _world_check_section(out: Path) -> list[str]:
    path = out / "lane_change" / "world_check.json"
    if not path.exists():
        return []
    check = json.loads(path.read_text())
    lines = ["## Lane-change world check", "", "```", format_calibration(check["calibration"]), "```", "",
             "Near collisions of the Table 1 rows by kind (nearest agent's maneuver, its position relative to the "
             "ego, whether it or the ego was changing lanes):", ""]
    for row, kinds in check["near_collisions"].items():
        text = "; ".join(f"{n} {k}" for k, n in kinds.items()) or "none"
        lines.append(f"- {row}: {text}")
    return lines + [""]


def render_report(out: Path, timings: dict, settings: ReproduceSettings = FULL, cache: dict | None = None) -> str:
    """``report.md``; ``cache``: :func:`jaxrisk.compile_cache.describe` at the start of the run,
    which says whether the wall times include compilation."""
    lines = ["# jaxrisk reproduction report", "",
             "Generated by `jaxrisk reproduce`; every number below is read from the JSON files next to this "
             "report. Intervals: Clopper-Pearson 95 % for rates, normal 95 % for mean completion times "
             "(collision-free completions, as in the paper).", "",
             f"Settings ({'quick' if settings.quick else 'full'}; `settings.json`): "
             f"{settings.trials or 'the configs’ (1000)'} trials per row, "
             f"{settings.demos_per_maneuver or 'the configs’ (100)'} demonstrations per maneuver, "
             f"{settings.paper_tests_fraction:g} of the paper protocol's tests, profile grid agents "
             f"{list(settings.profile['agents'])} x H {list(settings.profile['horizons'])} with "
             f"{settings.profile['repeats']} repeats, refinement {'smoke' if settings.refine_quick else 'full'} "
             "settings.", ""]
    lines += ["## Intent recognition", "",
              "| scenario | paper-protocol accuracy (paper) | end error m (paper) | held-out accuracy | "
              "held-out FDE m | constant-velocity FDE m (two points / window mean) | FDE reduction against the "
              "stronger | Brier | NLL |",
              "|---|---|---|---|---|---|---|---|---|"]
    anchors = {"left_turn": (96.19, 2.02), "lane_change": (98.5, 2.23)}
    along = []
    for name in CONFIGS:
        d = json.loads((out / name / "intent.json").read_text())
        p, h = d["paper_protocol"], d["heldout_protocol"]
        a = anchors[name]
        lines.append(f"| {name} | {_pct(p['accuracy'])} ({a[0]}) | {p['end_displacement_error_m']:.2f} ({a[1]}) | "
                     f"{_pct(h['accuracy'])} | {h['fde_m']:.2f} | {h['cv_fde_m']:.2f} / {h['cv_smoothed_fde_m']:.2f} | "
                     f"{_pct(h['fde_reduction_vs_best_cv'])} % | {h['brier']:.3f} | {h['nll']:.2f} |")
        if "longitudinal" in h:
            along.append(f"{name}, held-out, by along-road model (configured: {d['settings']['longitudinal']}): "
                         + "; ".join(f"{k} FDE {v['fde_m']:.2f} m, NLL {v['nll']:.2f}"
                                     for k, v in h["longitudinal"].items()) + ".")
    lines += [""] + along if along else []
    lines += ["", "## Table 1", ""]
    for name in CONFIGS:
        lines += _table1(out, name)
    lines += mismatch_section(out)
    for name in CONFIGS:
        lines += _risk_sweep_section(out, name)
    lines += _world_check_section(out)
    prof = json.loads((out / "profile" / "planning_time.json").read_text())
    lines += ["## Planning time (Fig. 7, lane change, RAO*)", "",
              "| agents | H | median ms | p95 ms | risk tables ms | search ms | nodes expanded | status |",
              "|---|---|---|---|---|---|---|---|"]
    for r in prof:
        def num(k):
            return "-" if r.get(k) is None else f"{r[k]:.1f}"
        lines.append(f"| {r['agents']} | {r['horizon']} | {num('median_ms')} | {num('p95_ms')} | "
                     f"{num('risk_table_ms')} | {num('search_ms')} | {r.get('nodes_expanded', '-')} | "
                     f"{r.get('status', 'ok')} |")
    ref = json.loads((out / "refine" / "refine.json").read_text())
    lines += ["", "## Tube refinement (held-out splits)", "",
              "Where a dataset's along-road model is a speed model (`longitudinal`), it is refined with the "
              "tubes; " + ", ".join(f"{n}: {d.get('longitudinal', 'tube')}" for n, d in ref["datasets"].items()) + ".",
              "", "| dataset | metric | before | after |", "|---|---|---|---|"]
    for name, d in ref["datasets"].items():
        for k in sorted(set(d["before"]) & set(d["after"])):
            b, a = d["before"][k], d["after"][k]
            if isinstance(b, (int, float)) and isinstance(a, (int, float)):
                lines.append(f"| {name} | {k} | {b:.4f} | {a:.4f} |")
    lines += ["", "## Wall time (s)", ""]
    if cache is not None:
        if cache["dir"] is None:
            state = "off: every program was compiled in this run."
        elif not cache["entries"]:
            state = f"`{cache['dir']}`, empty at the start: every program was compiled in this run."
        else:
            state = (f"`{cache['dir']}`, {cache['entries']} compiled programs at the start: programs an "
                     "earlier run compiled were loaded, so these times are partly without compilation.")
        lines += [f"Compilation cache (`jaxrisk.compile_cache`): {state}", ""]
    lines += ["| step | s |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in timings.items()]
    return "\n".join(lines) + "\n"
