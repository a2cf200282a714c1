"""The README's examples, run as a user would: each block marked ``<!-- example: NAME -->`` is
written to a fresh directory; Python files run there, shell files' ``jaxrisk`` lines run
through the command line's ``main`` (pipes and redirections through the shell)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from jaxrisk.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCK = re.compile(r"<!-- example: (\S+) -->\n```\w*\n(.*?)```", re.S)

pytestmark = pytest.mark.slow


def examples() -> dict[str, str]:
    return dict(BLOCK.findall(README.read_text()))


def run_shell(script: str, cwd: Path) -> None:
    """Each command of ``script``: plain ``jaxrisk ...`` lines through ``main`` (in process, so
    the compiled kernels are shared), anything with a pipe or redirection through bash with
    this interpreter's ``jaxrisk`` entry point first on PATH."""
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}")
    for line in script.replace("\\\n", " ").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if any(c in line for c in "|>"):
            subprocess.run(["bash", "-c", f"set -o pipefail; {line}"], cwd=cwd, env=env, check=True)
        else:
            words = shlex.split(line)
            assert words[0] == "jaxrisk", line
            assert main(words[1:]) == 0, line


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_readme_has_the_examples():
    assert {"my_planners.py", "plugin.sh", "scenario.sh", "library.py"} <= set(examples())


def test_plugin_planner_runs_as_its_own_row(in_tmp, monkeypatch):
    ex = examples()
    (in_tmp / "my_planners.py").write_text(ex["my_planners.py"])
    monkeypatch.syspath_prepend(str(in_tmp))
    run_shell(ex["plugin.sh"].replace("--trials 20", "--trials 3"), in_tmp)
    rows = json.loads((in_tmp / "plugin_sweep" / "results.json").read_text())["rows"]
    assert [r["planner"] for r in rows] == ["ours", "tight_bound"]
    ours, tight = rows
    # A tenth of the bound: its claims never exceed 0.001, the built-in row's may reach 0.01.
    assert tight["risk_bound"] == 0.01 and tight["claimed_exec_risk"]["all_steps_mean"] <= 0.001 + 1e-12


def test_scenario_written_outside_the_repo_runs(in_tmp):
    script = examples()["scenario.sh"].replace("--trials 20", "--trials 2")
    run_shell(script, in_tmp)
    text = (in_tmp / "fast_left_turn.toml").read_text()
    assert "agent_speed_mps = [13.0, 16.5]" in text
    res = json.loads((in_tmp / "fast_sweep" / "results.json").read_text())
    assert res["config"]["left_turn"]["agent_speed_mps"] == {"lo": 13.0, "hi": 16.5}
    assert [r["planner"] for r in res["rows"]] == ["ours", "conservative"]


def test_library_example_plans_one_step(in_tmp):
    (in_tmp / "library.py").write_text(examples()["library.py"])
    out = subprocess.run([sys.executable, "library.py"], cwd=in_tmp, capture_output=True, text=True, check=True)
    probs = re.search(r"P\(maneuver\): (\{.*\})", out.stdout).group(1)
    assert abs(sum(eval(probs).values()) - 1.0) < 1e-5
    action, risk = re.search(r"action: (\w+) execution risk: (\S+)", out.stdout).groups()
    assert action in ("stop", "turn") and 0.0 <= float(risk) <= 0.001
