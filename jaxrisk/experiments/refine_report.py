"""The refinement report (``refine.json``, ``figures/refine.png``): both synthetic scenarios
and the real GPS lane changes, before and after :func:`jaxrisk.intent.refine.refine`."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..config import load_config
from ..intent.filter import WINDOW_SCHEMES, make_intent_model
from ..intent.from_config import fit_library, fit_speed_windows, horizon_periods, rollout_windows
from ..intent.metrics import check_finite_outcomes, summarize_outcomes, window_outcomes
from ..intent.refine import refine, refined_model
from ..intent.windows import make_windows, split_groups
from ..options import Longitudinal
from ..world.demos import generate_demonstrations, load_demonstrations
from . import real_eval as real
from .figures import plot_report


class RefineSettings(NamedTuple):
    """Sizes of the report run (``quick`` shrinks them for smoke runs)."""

    per_maneuver: int | None   # demonstrations per maneuver; None: the config's
    steps: int
    eval_every: int
    patience: int
    batch_size: int
    lr: float
    stride: int                # window stride in the synthetic demonstrations
    val_fraction: float
    seed: int


FULL = RefineSettings(per_maneuver=None, steps=600, eval_every=20, patience=5, batch_size=128,
                      lr=0.05, stride=2, val_fraction=0.2, seed=0)
QUICK = RefineSettings(per_maneuver=12, steps=20, eval_every=10, patience=2, batch_size=64,
                       lr=0.05, stride=4, val_fraction=0.25, seed=0)
SCENARIOS = ("left_turn", "lane_change")
METRICS = ("accuracy", "maneuver_nll", "brier", "nll", "ade_m", "fde_m")


def config_demos(cfg, seed: int, per_maneuver: int, cache_dir: Path | None):
    """Demonstrations of ``cfg`` for ``seed``; reuses ``cache_dir/demos_<name>.npz`` (written
    by ``jaxrisk reproduce``) when its track ids say it holds exactly these draws."""
    if cache_dir is not None:
        path = Path(cache_dir) / f"demos_{cfg.name}.npz"
        if path.exists():
            demos = load_demonstrations(path)
            m = len(cfg.agents.maneuvers)
            expected = (seed * 1_000_000 + np.repeat(np.arange(m), per_maneuver) * 100_000
                        + np.tile(np.arange(per_maneuver), m))
            if np.array_equal(demos.seeds, expected):
                return demos
    return generate_demonstrations(cfg, seed, per_maneuver)


def synthetic_refinement(cfg, demos, heldout, settings: RefineSettings = FULL) -> dict:
    """Fit on ``demos`` (the config's ``demo_seed`` draws), refine on a split of them (by
    demonstration), evaluate before/after on windows of ``heldout`` (``heldout_seed``).

    A config whose ``intent.longitudinal`` is a speed model (the lane change's) refines it with the
    tubes: its windows are the demonstration drivers continued past their demonstrations (with
    the vehicles around them for ``traffic``; :func:`jaxrisk.intent.from_config.rollout_windows`,
    the same seeds and counts), the model is fitted on the training split, and "before" is the
    fitted tubes with that fit."""
    i = cfg.intent
    if i.scheme not in WINDOW_SCHEMES:
        raise ValueError(f"{cfg.name}: refinement supports schemes {WINDOW_SCHEMES}, the config uses "
                         f"{i.scheme!r}")
    lib = fit_library(cfg, demos)
    w, h = i.window, horizon_periods(cfg)
    successors = list(i.successors)
    train_idx, val_idx = split_groups(np.arange(len(demos.lengths)), settings.val_fraction,
                                      settings.seed)
    speed = None
    if Longitudinal(i.longitudinal).speed_model:
        scene = i.longitudinal == Longitudinal.TRAFFIC
        per = len(demos.lengths) // len(lib.names)
        every = rollout_windows(cfg, cfg.experiment.demo_seed, per, settings.stride, scene, lib)
        train, val = every.of_demos(train_idx), every.of_demos(val_idx)
        test = rollout_windows(cfg, cfg.experiment.heldout_seed, len(heldout.lengths) // len(lib.names),
                               settings.stride, scene, lib)
        speed = fit_speed_windows(cfg, lib, train)
    else:
        train = make_windows(demos.subset(train_idx), w, h, settings.stride)
        val = make_windows(demos.subset(val_idx), w, h, settings.stride)
        test = make_windows(heldout, w, h, settings.stride)
    refined, report = refine(
        lib, train, val, steps=settings.steps, lr=settings.lr, seed=settings.seed,
        patience=settings.patience, successors=successors, init_switch_prob=i.switch_prob,
        scheme=i.scheme, batch_size=settings.batch_size, eval_every=settings.eval_every, speed=speed)
    models = {"before": make_intent_model(lib, w, successors=successors,
                                          switch_prob=i.switch_prob).replace(speed=speed),
              "after": refined_model(refined, report, w, successors)}
    if speed is not None:
        # What the along-road parameters add: the refined tubes with the model as fitted.
        models["after_fitted_along"] = models["after"].replace(speed=speed)
    result = {"scenario": cfg.name, "maneuvers": list(lib.names), "window": w, "horizon_steps": h,
              "control_period_s": cfg.world.control_period_s,
              "longitudinal": "tube" if speed is None else str(i.longitudinal),
              "windows": {"train": len(train.label), "val": len(val.label),
                          "test": len(test.label)},
              "refine": report.summary()}
    for name, model in models.items():
        out = window_outcomes(model, test, scheme=i.scheme, eps=i.epsilon,
                              max_branches=i.max_branches)
        check_finite_outcomes(out, f"{cfg.name} {name}")
        result[name] = summarize_outcomes(out, test)
    return result


def run_refine_report(out_dir, figures_dir, quick: bool = False, data_root=None,
                      demos_dir=None) -> dict:
    """Write ``out_dir/refine.json``, ``out_dir/real_eval.json`` (when the GPS data folder is
    present) and ``figures_dir/refine.png``; returns the refine.json payload.

    Synthetic scenarios: the shipped left_turn and lane_change configs (demonstrations
    reused from ``demos_dir``, default ``out_dir``, when ``jaxrisk reproduce`` saved them
    there). Real data: :func:`jaxrisk.experiments.real_eval.real_eval` on ``data_root`` (default: its DATA_ROOT).
    """
    t_start = time.perf_counter()
    out_dir, figures_dir = Path(out_dir), Path(figures_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = QUICK if quick else FULL
    report = {"settings": settings._asdict(), "objective": "maneuver NLL + per-step future "
              "mixture NLL (nats), see jaxrisk.intent.refine", "datasets": {}}
    for name in SCENARIOS:
        cfg = load_config(name)
        n = settings.per_maneuver or cfg.experiment.demos_per_maneuver
        demos = config_demos(cfg, cfg.experiment.demo_seed, n, demos_dir or out_dir)
        heldout = config_demos(cfg, cfg.experiment.heldout_seed, n, None)
        report["datasets"][name] = synthetic_refinement(cfg, demos, heldout, settings)
    root = Path(data_root) if data_root is not None else real.DATA_ROOT
    if real.data_available(root):
        result = real.real_eval(root, quick=quick, seed=settings.seed)
        real.write_json(out_dir / "real_eval.json", result)
        pooled = result["models"]
        report["datasets"]["gps_lane_changes"] = {
            "refine": result["refine"], "before": pooled["before"]["all"],
            "after": pooled["after"]["all"], "windows": result["windows"]}
        report["real_by_time"] = real.accuracy_curves(result)
    else:
        report["real_skipped"] = f"{root} not found: real-data evaluation skipped"
        print(report["real_skipped"])
    report["wall_s"] = round(time.perf_counter() - t_start, 1)
    (out_dir / "refine.json").write_text(json.dumps(report, indent=2))
    plot_report(report, figures_dir / "refine.png")
    for name, d in report["datasets"].items():
        b, a = d["before"], d["after"]
        print(f"{name}: " + ", ".join(f"{k} {b.get(k, float('nan')):.3f} -> "
                                      f"{a.get(k, float('nan')):.3f}" for k in METRICS))
    print(f"wrote {out_dir / 'refine.json'} and {figures_dir / 'refine.png'} "
          f"in {report['wall_s']} s")
    return report
