"""Shared fixtures and builders: the shipped configs, demonstrations of them, and a small
hand-made tube library with three clearly different maneuvers."""

import jax.numpy as jnp
import numpy as np
import pytest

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
