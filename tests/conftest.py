"""Shared fixtures and builders: the shipped configs, demonstrations of them, and a small
hand-made tube library with three clearly different maneuvers.

The suite shares one persistent XLA compilation cache between its processes (the xdist workers,
the Ray actors and the scripts the tests start), since most of a closed-loop test's time is
compiling the loop that another process has compiled already; it lives for one run (a fresh
temporary directory, removed at the end) unless ``JAX_COMPILATION_CACHE_DIR`` names one."""

import atexit
import os
import shutil
import tempfile

from jaxrisk import compile_cache  # imports no JAX

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # the first process (xdist's controller); its children inherit
    os.environ[compile_cache.ENV] = tempfile.mkdtemp(prefix="jaxrisk-test-xla-")
    atexit.register(shutil.rmtree, os.environ[compile_cache.ENV], ignore_errors=True)
    compile_cache.enable()

import jax.numpy as jnp  # noqa: E402  (after the cache settings, which JAX reads at import)
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jaxrisk.config import load_config
from jaxrisk.intent import tubes
from jaxrisk.world.demos import generate_demonstrations

LENGTHS = (12, 9, 12)


@pytest.fixture(scope="session")
def left_turn_cfg():
    return load_config("left_turn")


@pytest.fixture(scope="session")
def lane_change_cfg():
    return load_config("lane_change")


@pytest.fixture(scope="session")
def lt_demos(left_turn_cfg):
    """20 left-turn demonstrations per maneuver (seed 5)."""
    return generate_demonstrations(left_turn_cfg, seed=5, per_maneuver=20)


@pytest.fixture(scope="session")
def lc_demos(lane_change_cfg):
    """20 lane-change demonstrations per maneuver (seed 5)."""
    return generate_demonstrations(lane_change_cfg, seed=5, per_maneuver=20)


def clean_library(lengths=LENGTHS, demos=8, seed=0):
    """Three clearly different maneuvers (east, north, east with a left curve), 1 clock = 0.2 s."""
    rng = np.random.default_rng(seed)
    tubes_ = []
    for m, length in enumerate(lengths):
        t = np.arange(length, dtype=np.float32)
        base = [np.stack([2 * t, 0 * t], -1), np.stack([0 * t, 2 * t], -1),
                np.stack([2 * t, 0.15 * t**2], -1)][m]
        rate = 1.0 + 0.05 * rng.normal(size=(demos, 1, 1))
        aligned = rate * base + 0.05 * rng.normal(size=(demos, length, 2))
        tubes_.append([np.asarray(x) for x in tubes.tube_statistics(aligned.astype(np.float32),
                                                                    0.01)])
    l_max = max(lengths)
    pad = lambda x, axes: np.pad(x, [(0, l_max - x.shape[a]) if a in axes else (0, 0)
                                     for a in range(x.ndim)], mode="edge")
    return tubes.TubeLibrary(
        mean=jnp.asarray(np.stack([pad(t[0], (0,)) for t in tubes_])),
        cov=jnp.asarray(np.stack([pad(t[1], (0,)) for t in tubes_])),
        mask=jnp.asarray(np.arange(l_max)[None] < np.array(lengths)[:, None]),
        length=jnp.asarray(lengths, jnp.int32),
        disp_cov=jnp.asarray(np.stack([pad(t[2], (0, 1)) for t in tubes_])),
        names=("east", "north", "curve"), control_period=0.2, cov_floor=0.01)


def chained_execution_risk(table, j, p, num_maneuvers):
    """Execution risk of ego sequence p against agent j chained over a ``RiskTable``: the
    step risk of each decision step plus, if it survives, the survival-weighted risk of the
    label prefixes that follow (the identity the tests check against the branch mixture)."""
    depth = table.step_risk.shape[2]
    m_count = num_maneuvers

    def execution_risk(d, code):
        r = float(table.step_risk[j, p, d, code])
        if d == depth - 1:
            return r
        children = [code * m_count + m for m in range(m_count)]
        mass = np.array([float(table.prefix_surv_prob[j, p, d + 1, ch]) for ch in children])
        if mass.sum() == 0:
            return r
        return r + (1 - r) * sum(w / mass.sum() * execution_risk(d + 1, ch) for w, ch in zip(mass, children))

    root_mass = np.asarray(table.prefix_prob[j, 0, :m_count])
    return sum(w * execution_risk(0, g) for g, w in enumerate(root_mass))
