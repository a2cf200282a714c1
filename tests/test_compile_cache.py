"""The command line's persistent compilation cache (``jaxrisk.compile_cache``)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxrisk import compile_cache
from jaxrisk.world.demos import load_demonstrations


def test_directory_comes_from_the_environment(tmp_path):
    assert compile_cache.cache_dir({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "jaxrisk" / "xla"
    assert compile_cache.cache_dir({}) == Path.home() / ".cache" / "jaxrisk" / "xla"
    assert compile_cache.cache_dir({"JAXRISK_COMPILE_CACHE": str(tmp_path / "x"), "XDG_CACHE_HOME": "/y"}) == tmp_path / "x"
    for off in ("off", "OFF", "0", "none"):
        assert compile_cache.cache_dir({"JAXRISK_COMPILE_CACHE": off}) is None


def test_jax_setting_wins_and_is_left_alone(tmp_path):
    env = {"JAX_COMPILATION_CACHE_DIR": str(tmp_path), "JAXRISK_COMPILE_CACHE": "/elsewhere"}
    assert compile_cache.enable(env) == tmp_path
    assert env == {"JAX_COMPILATION_CACHE_DIR": str(tmp_path), "JAXRISK_COMPILE_CACHE": "/elsewhere"}


def test_describe_counts_compiled_programs(tmp_path):
    assert compile_cache.describe(None) == {"dir": None, "entries": None}
    assert compile_cache.describe(tmp_path / "missing")["entries"] == 0
    (tmp_path / "jit_f-abc-cache").write_bytes(b"x")
    (tmp_path / "jit_f-abc-atime").write_bytes(b"x")
    assert compile_cache.describe(tmp_path) == {"dir": str(tmp_path), "entries": 1}


def test_trim_removes_the_entries_used_longest_ago_until_under_the_limit(tmp_path):
    for i, used in enumerate((300, 100, 400, 200)):  # entry i last used at time `used`
        f = tmp_path / f"jit_f-{i}-cache"
        f.write_bytes(b"x" * 10)
        os.utime(f, (used, used))
    (tmp_path / "jit_f-1-atime").write_bytes(b"t")  # left by JAX's own eviction in older caches
    assert compile_cache.trim(tmp_path, max_bytes=40) == 0
    assert compile_cache.trim(tmp_path, max_bytes=25) == 2  # 40 bytes -> 20: the two oldest go
    assert sorted(p.name for p in tmp_path.iterdir()) == ["jit_f-0-cache", "jit_f-2-cache"]
    assert compile_cache.trim(tmp_path / "missing", 1) == 0


def test_enable_trims_and_turns_off_jax_eviction(tmp_path, monkeypatch):
    monkeypatch.setattr(compile_cache, "MAX_BYTES", 5)
    (tmp_path / "jit_f-0-cache").write_bytes(b"x" * 10)
    env = {"JAXRISK_COMPILE_CACHE": str(tmp_path)}
    monkeypatch.delitem(sys.modules, "jax", raising=False)  # only the environment is set
    assert compile_cache.enable(env) == tmp_path
    assert not any(tmp_path.iterdir())
    assert env["JAX_COMPILATION_CACHE_MAX_SIZE"] == "-1"
    assert float(env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]) == compile_cache.MIN_COMPILE_S


def _demos_command(out: Path, cache: str, xdg: Path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.update(JAXRISK_COMPILE_CACHE=cache, XDG_CACHE_HOME=str(xdg))
    subprocess.run([sys.executable, "-m", "jaxrisk.cli", "demos", "--config", "left_turn", "--per-maneuver", "2",
                    "--seed", "4", "--out", str(out)], env=env, check=True, capture_output=True)
    return load_demonstrations(out)


@pytest.mark.slow
def test_command_line_fills_the_cache_and_reads_it_back_with_the_same_numbers(tmp_path):
    cache, xdg = tmp_path / "cache", tmp_path / "xdg"
    first = _demos_command(tmp_path / "a.npz", str(cache), xdg)
    assert compile_cache.describe(cache)["entries"] >= 1  # the demonstrations' rollout, at least
    second = _demos_command(tmp_path / "b.npz", str(cache), xdg)
    off = _demos_command(tmp_path / "c.npz", "off", xdg)
    for other in (second, off):
        np.testing.assert_array_equal(first.positions, other.positions)
        np.testing.assert_array_equal(first.lengths, other.lengths)
    assert not xdg.exists()  # off: not even the default directory
