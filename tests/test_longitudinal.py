"""The observed-speed along-road model (jaxrisk.intent.longitudinal) against brute-force references."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrisk.config import ConfigError, load_config, replace
from jaxrisk.intent import filter as flt
from jaxrisk.intent import longitudinal as lo
from jaxrisk.intent import predict as pr

from .conftest import clean_library

W, H = 4, 6
AXIS = (0.6, 0.8)  # a road not along x, so a swapped or transposed axis shows
TOL = 1e-4          # float32 positions of O(100) m


@pytest.fixture(scope="module")
def lib():
    return clean_library(lengths=(6, 5, 7)).replace(cruise_axis=AXIS)


def brute_along_var(tracks, lengths, maneuver, u, window, horizon, floor, num_m):
    """Explicit loops over tracks, windows and horizon steps."""
    sums, counts = np.zeros((num_m, horizon)), np.zeros(num_m)
    for n in range(len(tracks)):
        for k in range(lengths[n]):
            win = tracks[n, k:k + window]
            v_dt = float((win[-1] - win[-2]) @ u)
            counts[maneuver[n]] += 1
            for t in range(1, horizon + 1):
                r = float((tracks[n, k + window - 1 + t] - win[-1]) @ u) - v_dt * t
                sums[maneuver[n], t - 1] += r * r
    return sums / counts[:, None] + floor, counts


def test_fit_matches_brute_force(lib):
    rng = np.random.default_rng(0)
    n, t_max = 9, 14
    lengths = rng.integers(1, t_max + 1, n)
    accel = rng.normal(0.0, 0.5, (n, 1, 1))
    t = np.arange(W - 1 + t_max + H)[None, :, None] * 0.2
    tracks = 10.0 * t * np.asarray(AXIS) + 0.5 * accel * t**2 + rng.normal(0, 0.05, (n, t.shape[1], 2))
    maneuver = np.arange(n) % 3
    obs, future, pair = lo.track_windows(tracks, lengths, W, H)
    label = np.broadcast_to(maneuver[:, None], pair.shape)
    sm = lo.fit_speed_model(lib, obs[pair], future[pair], label[pair])
    want, counts = brute_along_var(tracks, lengths, maneuver, np.asarray(AXIS), W, H, lib.cov_floor, 3)
    np.testing.assert_allclose(np.asarray(sm.along_var), want, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(sm.windows), counts)


def test_fit_refuses_short_tracks_and_missing_futures(lib):
    with pytest.raises(ValueError, match="too short"):
        lo.track_windows(np.zeros((3, W - 2 + 5 + H, 2)), np.full(3, 5), W, H)
    obs, future = np.zeros((4, W, 2)), np.zeros((4, H, 2))
    with pytest.raises(ValueError, match="'curve'"):
        lo.fit_speed_model(lib, obs, future, np.array([0, 1, 1, 0]))
    mask = np.ones((4, H), bool)
    mask[3, -1] = False
    with pytest.raises(ValueError, match=f"'curve' with a future {H} steps"):
        lo.fit_speed_model(lib, obs, future, np.array([0, 1, 1, 2]), mask)


def test_masked_future_steps_are_left_out(lib):
    rng = np.random.default_rng(2)
    obs, future = rng.normal(size=(6, W, 2)), rng.normal(size=(6, H, 2))
    mask = np.ones((6, H), bool)
    mask[0, 2:] = False
    future_poisoned = future.copy()
    future_poisoned[0, 2:] = 1e6
    label = np.array([0, 0, 1, 1, 2, 2])
    a = lo.fit_speed_model(lib, obs, future, label, mask)
    b = lo.fit_speed_model(lib, obs, future_poisoned, label, mask)
    np.testing.assert_array_equal(np.asarray(a.along_var), np.asarray(b.along_var))
    u = np.asarray(AXIS)
    r = (future[1, 2:] - obs[1, -1]) @ u - ((obs[1, -1] - obs[1, -2]) @ u) * np.arange(3, H + 1)
    np.testing.assert_allclose(np.asarray(a.along_var)[0, 2:], r**2 + lib.cov_floor, rtol=1e-5)


def test_prediction_keeps_the_tube_across_the_road_and_the_speed_along_it(lib):
    rng = np.random.default_rng(1)
    speed = lo.SpeedModel(along_var=jnp.asarray(rng.uniform(0.1, 4.0, (3, H)), jnp.float32),
                          windows=jnp.ones(3, jnp.int32))
    tube_model = flt.make_intent_model(lib, W, successors=["curve", "hold", "east"])
    speed_model = tube_model.replace(speed=speed)
    u, n = np.asarray(AXIS), np.array([-AXIS[1], AXIS[0]])
    window = jnp.asarray(np.cumsum(rng.normal(1.0, 0.3, (W, 2)), 0) + 50.0, jnp.float32)
    log_post = flt.filter_step(tube_model, flt.uniform_log_prior(lib), window).log_post
    tube = pr.predict(tube_model, log_post, window, horizon=H, max_branches=8)
    fast = pr.predict(speed_model, log_post, window, horizon=H, max_branches=8)
    np.testing.assert_array_equal(np.asarray(fast.prob), np.asarray(tube.prob))
    v_dt = float((np.asarray(window[-1]) - np.asarray(window[-2])) @ u)
    steps = np.arange(1, H + 1)
    valid = np.asarray(tube.valid)
    along = np.asarray(fast.mean)[valid] @ u
    np.testing.assert_allclose(along, np.broadcast_to(float(np.asarray(window[-1]) @ u) + v_dt * steps,
                                                      along.shape), atol=TOL)
    np.testing.assert_allclose(np.asarray(fast.mean)[valid] @ n, np.asarray(tube.mean)[valid] @ n, atol=TOL)
    # Covariance: the fitted along-road variance of the branch's maneuver on u, the tube's on n.
    chol = lambda p: np.asarray(p.chol, np.float64)[valid]
    cov_t, cov_s = (c @ np.swapaxes(c, -1, -2) for c in (chol(tube), chol(fast)))
    state_m = (np.asarray(pr.predict_branches(speed_model, log_post, window, H, max_branches=8).state)[valid]
               // lib.max_length)
    want_along = np.asarray(speed.along_var, np.float64)[state_m]
    np.testing.assert_allclose(np.einsum("a,sgab,b->sg", u, cov_s, u), want_along, rtol=1e-4)
    np.testing.assert_allclose(np.einsum("a,sgab,b->sg", n, cov_s, n),
                               np.einsum("a,sgab,b->sg", n, cov_t, n), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(np.einsum("a,sgab,b->sg", u, cov_s, n), 0.0, atol=1e-5)


def test_horizon_mismatch_is_refused(lib):
    speed = lo.SpeedModel(along_var=jnp.ones((3, H + 1)), windows=jnp.ones(3, jnp.int32))
    model = flt.make_intent_model(lib, W).replace(speed=speed)
    with pytest.raises(ValueError, match=r"along_var has shape \(3, 7\)"):
        pr.future_tables(model, H)


def test_start_frame_library_is_refused():
    model = flt.make_intent_model(clean_library(), W).replace(
        speed=lo.SpeedModel(along_var=jnp.ones((3, H)), windows=jnp.ones(3, jnp.int32)))
    with pytest.raises(ValueError, match="cruise frame"):
        pr.future_tables(model, H)


def test_config_requires_the_cruise_frame():
    cfg = load_config("left_turn")
    with pytest.raises(ConfigError, match="intent.longitudinal"):
        replace(cfg, intent=dataclasses.replace(cfg.intent, longitudinal="observed_speed"))
    lane = load_config("lane_change")
    assert lane.intent.longitudinal == "observed_speed"


def test_prediction_is_jittable_and_batched(lib):
    speed = lo.SpeedModel(along_var=jnp.ones((3, H)), windows=jnp.ones(3, jnp.int32))
    model = flt.make_intent_model(lib, W).replace(speed=speed)
    windows = jnp.cumsum(jnp.ones((5, W, 2)), axis=1) * jnp.arange(1, 6)[:, None, None]
    prior = flt.uniform_log_prior(lib)
    step = jax.jit(jax.vmap(lambda w: pr.recognize(model, prior, w, horizon=H, max_branches=4)[1].mean))
    out = np.asarray(step(windows))
    one = np.asarray(pr.recognize(model, prior, windows[3], horizon=H, max_branches=4)[1].mean)
    np.testing.assert_allclose(out[3], one, atol=TOL)
