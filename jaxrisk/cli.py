"""The ``jaxrisk`` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import argtypes
from .config import ConfigError, load_config


def _cmd_validate(args) -> int:
    for path in args.files:
        cfg = load_config(path)
        print(f"{path}: ok ({cfg.kind}, {cfg.agents.count} agent(s), control period {cfg.world.control_period_s} s)")
    return 0


def _cmd_demos(args) -> int:
    from .world.demos import generate_demonstrations, save_demonstrations

    cfg = load_config(args.config)
    n = args.per_maneuver or cfg.experiment.demos_per_maneuver
    seed = cfg.experiment.demo_seed if args.seed is None else args.seed
    demos = generate_demonstrations(cfg, seed, n)
    save_demonstrations(args.out, demos)
    counts = ", ".join(f"{name}: {int((demos.maneuver == m).sum())}" for m, name in enumerate(demos.maneuver_names))
    print(f"wrote {args.out}: {len(demos.lengths)} demonstrations ({counts}), "
          f"lengths {demos.lengths.min()}-{demos.lengths.max()} steps of {demos.control_period} s")
    return 0


def _cmd_plot_scenario(args) -> int:
    from .world.demos import generate_demonstrations, load_demonstrations
    from .world.plot import plot_scenario

    cfg = load_config(args.config)
    if args.demos:
        demos = load_demonstrations(args.demos)
    else:
        demos = generate_demonstrations(cfg, cfg.experiment.demo_seed, cfg.experiment.demos_per_maneuver)
    plot_scenario(cfg, demos, args.out)
    print(f"wrote {args.out}")
    return 0


def _planner_names(text: str) -> list[str]:
    from .experiments.loop import PLANNERS

    names = argtypes.names(text)
    unknown = [n for n in names if n not in PLANNERS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown planner(s) {unknown or text!r}; expected some of {', '.join(PLANNERS)}")
    return names


def _model(args, cfg):
    from .intent.from_config import intent_model, library_for

    return intent_model(cfg, library_for(cfg, getattr(args, "pfts", None), getattr(args, "demos", None)))


def _cmd_fit(args) -> int:
    from .intent.from_config import library_for, library_from_tracks
    from .intent.tubes import save_library

    cfg = load_config(args.config)
    lib = library_from_tracks(cfg, args.tracks, args.frame) if args.tracks else library_for(cfg, None, args.demos)
    save_library(args.out, lib)
    print(f"wrote {args.out}: tubes {dict(zip(lib.names, map(int, lib.length)))} (clocks of "
          f"{lib.control_period} s), covariance floor {lib.cov_floor} m^2")
    return 0


def _backend(args):
    """The ``--backend`` of a sweep command (a context manager: a Ray instance it starts is shut
    down at the end); a missing ``ray`` is invalid input, not a crash."""
    from .experiments.backends import RayMissing, make_backend

    try:
        return make_backend(args.backend, args.address, args.workers)
    except RayMissing as exc:
        raise ValueError(f"--backend ray: {exc}") from exc


def _add_backend_options(s) -> None:
    s.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="where chunks run: this process, or Ray actors (pip install 'jaxrisk[ray]')")
    s.add_argument("--address", type=argtypes.ray_address, default=None,
                   help="with --backend ray: 'auto' or ray://HOST:PORT of a running cluster "
                        "(default: start a local Ray instance sized to this machine)")
    s.add_argument("--workers", type=argtypes.positive_int, default=None,
                   help="with --backend ray: actors (default: one per CPU of the cluster)")


def _cmd_sweep(args) -> int:
    from .experiments.sweep import run_sweep, spec_list

    cfg = load_config(args.config)
    specs = spec_list(args.planners, args.risk_bounds or [cfg.planner.risk_bound])
    with _backend(args) as backend:  # first: a bad --backend stops the command before the tubes are fitted
        model = _model(args, cfg)
        res = run_sweep(cfg, model, specs, trials=args.trials or cfg.experiment.trials,
                        seed=cfg.experiment.seed if args.seed is None else args.seed, out_dir=Path(args.out),
                        chunk=args.chunk, resume=args.resume, backend=backend)
    for row in res["rows"]:
        ct = row["completion_time_s"]["mean"]
        print(f"{row['label']:<32} success {100 * row['success_rate']:6.2f} % "
              f"[{100 * row['success_ci95'][0]:.2f}, {100 * row['success_ci95'][1]:.2f}]  "
              f"completion {'-' if ct is None else f'{ct:.2f} s'}  fallback steps {row['fallback_steps']}  "
              f"planning median {row['planning_time_ms']['median']:.2f} ms")
    print(f"wrote {args.out}/results.json and trials.csv ({res['wall_time_s']:.1f} s)")
    return 0


def _cmd_risk_sweep(args) -> int:
    from .experiments.sweep import run_risk_sweep

    cfg = load_config(args.config)
    with _backend(args) as backend:
        model = _model(args, cfg)
        sweep = run_risk_sweep(cfg, model, args.bounds, trials=args.trials or cfg.experiment.trials,
                               seed=cfg.experiment.seed if args.seed is None else args.seed, out_dir=Path(args.out),
                               chunk=args.chunk, resume=args.resume, backend=backend)
    for row, cal in zip(sweep["rows"], sweep["calibration"]):
        print(f"Delta={row['risk_bound']:<8g} success {100 * row['success_rate']:6.2f} %  completion "
              f"{row['completion_time_s']['mean'] or float('nan'):.2f} s  observed collisions "
              f"{cal['observed_collision_rate']:.4f} {cal['observed_ci95']}  claimed (chained) "
              f"{cal['claimed']['chained_trial_mean']:.2e}")
    print(f"wrote {args.out}/risk_sweep.json and risk_sweep.png")
    return 0


def _cmd_plot_trial(args) -> int:
    import json

    from .experiments.figures import plot_trial
    from .experiments.sweep import load_row

    root = Path(args.results)
    manifest = json.loads((root / "sweep.json").read_text())
    row = args.row or manifest["rows"][0]
    if row not in manifest["rows"]:
        raise SystemExit(f"error: row {row!r} not in {manifest['rows']}")
    from .experiments.reproduce import CONFIGS

    if not args.config and manifest["scenario"] not in CONFIGS:
        raise SystemExit(f"error: scenario {manifest['scenario']!r} has no default config; pass --config")
    cfg = load_config(args.config or CONFIGS[manifest["scenario"]])
    data = load_row(root / "chunks" / row)
    if not 0 <= args.trial < data["outcome"].shape[0]:
        raise SystemExit(f"error: trial {args.trial} not in 0..{data['outcome'].shape[0] - 1}")
    plot_trial(cfg, data, args.trial, row, args.out)
    print(f"wrote {args.out}")
    if args.gif:
        from .experiments.figures import animate_trial

        animate_trial(cfg, data, args.trial, row, args.gif)
        print(f"wrote {args.gif}")
    return 0


def _cmd_convert(args) -> int:
    from .data.gps_lane_changes import convert

    result = convert(args.data, args.out)
    print(result.text)
    return 0


def _cmd_reproduce(args) -> int:
    from .experiments.reproduce import reproduce

    with _backend(args) as backend:
        reproduce(Path(args.out), trials=args.trials, quick=args.quick, backend=backend)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxrisk", description=__doc__.splitlines()[0] + " Risk-bounded planning among uncertain drivers.")
    p.add_argument("--traceback", action="store_true", help="on an error, show the Python traceback")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("validate-config", help="check scenario TOML files")
    s.add_argument("files", nargs="+")
    s.set_defaults(func=_cmd_validate)

    s = sub.add_parser("demos", help="roll out the driver models into demonstrations (.npz)")
    s.add_argument("--config", required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--per-maneuver", type=argtypes.positive_int, default=None, help="default: experiment.demos_per_maneuver")
    s.add_argument("--seed", type=int, default=None, help="default: experiment.demo_seed")
    s.set_defaults(func=_cmd_demos)

    s = sub.add_parser("plot-scenario", help="top-down figure of a scenario with demonstrations")
    s.add_argument("--config", required=True)
    s.add_argument("--demos", default=None, help="demonstrations file (default: generate)")
    s.add_argument("--out", required=True)
    s.set_defaults(func=_cmd_plot_scenario)

    s = sub.add_parser("fit", help="learn flow tubes (Alg. 1) from demonstrations or recorded tracks")
    s.add_argument("--config", required=True)
    s.add_argument("--demos", default=None, help="demonstrations .npz (default: generate them)")
    s.add_argument("--tracks", default=None, help="recorded tracks CSV (track_id,t,x,y,label)")
    s.add_argument("--frame", default="world", choices=["world", "road"])
    s.add_argument("--out", required=True)
    s.set_defaults(func=_cmd_fit)

    for name, func, helptext in (("sweep", _cmd_sweep, "closed-loop trials of planners x risk bounds"),
                                 ("risk-sweep", _cmd_risk_sweep, "planner 'ours' across risk bounds (Fig. 5)")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("--config", required=True)
        if name == "sweep":
            s.add_argument("--planners", type=_planner_names, default=["ours"], help="comma-separated: ours,ours_exact,conservative,"
                                                              "risky,acceleration_based")
            s.add_argument("--risk-bounds", type=argtypes.probabilities, default=None, help="default: planner.risk_bound")
        else:
            s.add_argument("--bounds", type=argtypes.probabilities, default=[0.0001, 0.001, 0.01, 0.1, 0.5, 0.99])
        s.add_argument("--trials", type=argtypes.positive_int, default=None, help="default: experiment.trials")
        s.add_argument("--seed", type=int, default=None, help="default: experiment.seed")
        s.add_argument("--pfts", default=None, help="tube library .npz (default: fit on generated demos)")
        s.add_argument("--chunk", type=argtypes.positive_int, default=250, help="trials per chunk written to disk")
        s.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out "
                                                             "(under either backend)")
        _add_backend_options(s)
        s.add_argument("--out", required=True)
        s.set_defaults(func=func)

    s = sub.add_parser("plot-trial", help="figure of one trial of a sweep")
    s.add_argument("--results", required=True, help="a sweep's output directory")
    s.add_argument("--row", default=None, help="row name (default: the first), e.g. ours_delta0.001")
    s.add_argument("--trial", type=int, required=True)
    s.add_argument("--gif", default=None, help="also write an animated GIF of the trial here")
    s.add_argument("--config", default=None, help="default: the scenario's config in configs/")
    s.add_argument("--out", required=True)
    s.set_defaults(func=_cmd_plot_trial)

    from .data.gps_lane_changes import DATA_ROOT as GPS_ROOT
    from .data.real_eval import add_real_eval_command
    from .intent.evaluate import add_intent_command
    from .intent.refine import add_refine_command
    from .planner.profile import add_profile_command

    add_intent_command(sub)
    add_profile_command(sub)
    add_refine_command(sub)
    add_real_eval_command(sub)
    s = sub.add_parser("convert", help="convert recordings to the generic tracks CSV")
    s.add_argument("dataset", choices=["gps-lane-changes"])
    s.add_argument("--data", default=str(GPS_ROOT), help="the dataset's folder")
    s.add_argument("--out", required=True, help="directory for train.csv and test_<receiver>.csv")
    s.set_defaults(func=_cmd_convert)

    s = sub.add_parser("reproduce", help="regenerate every result and figure on the default configs")
    s.add_argument("--out", default="results", help="directory for result files (default: results/)")
    s.add_argument("--trials", type=argtypes.positive_int, default=None, help="closed-loop trials per row (default: the configs')")
    s.add_argument("--quick", action="store_true", help="small profile grid and refinement (a smoke run)")
    _add_backend_options(s)
    s.set_defaults(func=_cmd_reproduce)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run a command. Invalid input (ValueError, which ConfigError and TrackFormatError are, and
    files that cannot be read) ends with its message and exit status 2; ``--traceback`` shows
    where it was raised instead."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:
        if args.traceback:
            raise
        print(f"error: {exc}", file=sys.stderr)
        if not isinstance(exc, ConfigError):
            print("(run with --traceback to see where)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
