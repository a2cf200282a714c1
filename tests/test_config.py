import re

import pytest

from jaxrisk import cli
from jaxrisk.cli import main
from jaxrisk.config import SHIPPED as CONFIGS
from jaxrisk.config import ConfigError, load_config, shipped_configs
from jaxrisk.options import Scheme, SolverName


def _write(tmp_path, text, old, new):
    assert old in text, old
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize("old,new,field", [
    ("control_period_s = 0.2", "control_period_s = 0.0", "world.control_period_s"),
    ("risk_bound = 0.001", "risk_bound = 1.5", "planner.risk_bound"),
    ("risk_bound = 0.001", "risk_bound = -0.1", "planner.risk_bound"),
    ("agent_speed_mps = [11.0, 14.0]", "agent_speed_mps = [-1.0, 14.0]", "left_turn.agent_speed_mps"),
    ("agent_speed_mps = [11.0, 14.0]", "agent_speed_mps = [14.0, 11.0]", "left_turn.agent_speed_mps"),
    ("substeps = 4", "substeps = 2.5", "world.substeps"),
    ("substeps = 4", 'substeps = "four"', "world.substeps"),
    ("max_expansions = 100000", "max_expansions = 100000\nmax_expansion = 3", "max_expansion"),
    ("maneuver_probs = [0.5, 0.5]", "maneuver_probs = [0.5, 0.6]", "agents.maneuver_probs"),
    ('solver = "rao_star"', 'solver = "magic"', "planner.solver"),
    ('fallback_action = "stop"', 'fallback_action = "fly"', "ego.fallback_action"),
    ("horizon_s = 4.8", "horizon_s = 1.0", "intent.horizon_s"),
    ('estimator = "montecarlo"', 'estimator = "quadrature"', "risk.estimator"),
    ("directions = 16", "directions = 33", "risk.directions"),
    ("directions = 16", "directions = 0", "risk.directions"),
])
def test_bad_values_name_file_and_field(tmp_path, old, new, field):
    text = (CONFIGS / "left_turn.toml").read_text()
    path = _write(tmp_path, text, old, new)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    message = str(err.value)
    assert str(path) in message and field in message


def test_lane_change_lane_out_of_range(tmp_path):
    text = (CONFIGS / "lane_change.toml").read_text()
    path = _write(tmp_path, text, "agent_lanes = [1, 0, 1]", "agent_lanes = [1, 0, 2]")
    with pytest.raises(ConfigError, match=re.escape("lane_change.agent_lanes[2]")):
        load_config(path)


def test_defaults_load_and_are_frozen(left_turn_cfg, lane_change_cfg):
    assert left_turn_cfg.world.control_period_s == 0.2
    assert lane_change_cfg.agents.count == 3
    with pytest.raises(Exception):
        left_turn_cfg.world.control_period_s = 0.1  # frozen


def test_validate_config_cli(tmp_path, capsys):
    assert main(["validate-config", str(CONFIGS / "left_turn.toml"), str(CONFIGS / "lane_change.toml")]) == 0
    bad = _write(tmp_path, (CONFIGS / "left_turn.toml").read_text(), "control_period_s = 0.2", "control_period_s = -1")
    assert main(["validate-config", str(bad)]) == 2
    assert "world.control_period_s" in capsys.readouterr().err


@pytest.mark.parametrize("argv, named", [
    (["sweep", "--planners", "ours,fast"], "fast"),
    (["sweep", "--risk-bounds", "0.01,-1"], "--risk-bounds"),
    (["risk-sweep", "--bounds", "nan"], "--bounds"),
    (["sweep", "--trials", "0"], "--trials"),
    (["risk-sweep", "--chunk", "-5"], "--chunk"),
    (["reproduce", "--trials", "two"], "--trials"),
])
def test_cli_rejects_bad_arguments_before_running(argv, named, capsys):
    # Rejected by argparse (exit 2, the offending option named) before any config is read or
    # trial run: "--trials 0" used to run the config's 1000 trials.
    extra = [] if argv[0] == "reproduce" else ["--config", str(CONFIGS / "left_turn.toml"), "--out", "unused"]
    with pytest.raises(SystemExit) as exc:
        main(argv + extra)
    assert exc.value.code == 2
    assert named in capsys.readouterr().err


@pytest.mark.parametrize("argv, named", [
    (["profile", "--repeats", "0"], "--repeats"),
    (["profile", "--agents", "1,0"], "--agents"),
    (["profile", "--budget-s", "inf"], "--budget-s"),
    (["refine", "--config", "x.toml", "--val-fraction", "2"], "--val-fraction"),
    (["refine", "--config", "x.toml", "--lr", "-0.1"], "--lr"),
    (["refine", "--config", "x.toml", "--steps", "0"], "--steps"),
])
def test_cli_rejects_bad_numbers_of_profile_and_refine(argv, named, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--out", "unused"])
    assert exc.value.code == 2
    assert named in capsys.readouterr().err


def test_cli_reports_input_errors_without_traceback(tmp_path, capsys):
    # A missing file and demonstrations of the wrong scenario: one "error:" line and status 2;
    # --traceback re-raises the original exception.
    missing = tmp_path / "none.npz"
    assert main(["fit", "--config", str(CONFIGS / "left_turn.toml"), "--demos", str(missing), "--out", "x"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and str(missing) in err and "Traceback" not in err
    with pytest.raises(FileNotFoundError):
        main(["--traceback", "fit", "--config", str(CONFIGS / "left_turn.toml"), "--demos", str(missing),
              "--out", "x"])


def test_shipped_configs_load_by_name_and_path(tmp_path, monkeypatch):
    assert shipped_configs() == ("gps_lane_changes", "lane_change", "lane_change_scenes", "lane_change_shifted",
                                 "left_turn", "left_turn_shifted")
    monkeypatch.chdir(tmp_path)  # names resolve wherever the user is
    by_name = load_config("left_turn")
    assert by_name == load_config(CONFIGS / "left_turn.toml")
    assert by_name.intent.scheme == Scheme.WINDOW == "window" and by_name.planner.solver is SolverName.RAO_STAR
    with pytest.raises(ConfigError, match="no shipped config of that name"):
        load_config("left_trun")
    with pytest.raises(ConfigError, match="no such file"):
        load_config("missing/left_turn.toml")


def test_string_options_name_the_field_and_the_choices(tmp_path):
    bad = _write(tmp_path, (CONFIGS / "left_turn.toml").read_text(), 'scheme = "window"', 'scheme = "magic"')
    with pytest.raises(ConfigError, match=r"intent.scheme = 'magic' must be one of \('window', 'recursive', 'paper'\)"):
        load_config(bad)


def test_command_line_lists_match_the_library():
    from jaxrisk.experiments import planners, profile, refine_report

    assert cli.BUILTIN_PLANNERS == planners.BUILTIN
    assert cli.DISTRIBUTIONS == profile.DISTRIBUTIONS
    refine = cli.build_parser().parse_args(["refine", "--config", "left_turn", "--out", "x"])
    full = refine_report.FULL
    assert (refine.steps, refine.lr, refine.seed, refine.patience, refine.batch_size, refine.eval_every,
            refine.stride, refine.val_fraction) == (full.steps, full.lr, full.seed, full.patience, full.batch_size,
                                                   full.eval_every, full.stride, full.val_fraction)
    prof = cli.build_parser().parse_args(["profile", "--out", "x"])
    assert (prof.demos_per_maneuver, prof.max_nodes) == (profile.DEFAULT_DEMOS_PER_MANEUVER, profile.DEFAULT_MAX_NODES)
