"""The observed-speed along-road model (jaxrisk.intent.longitudinal) against brute-force references."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrisk.config import ConfigError, Range, load_config, replace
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
    assert lane.intent.longitudinal == "fitted_linear"
    assert replace(lane, intent=dataclasses.replace(lane.intent, longitudinal="traffic")).intent.longitudinal == "traffic"
    # Recorded tracks give the other vehicles (a scene column on one clock); the left turn does not.
    gps = load_config("gps_lane_changes")
    assert replace(gps, intent=dataclasses.replace(gps.intent, longitudinal="traffic")).intent.longitudinal == "traffic"
    with pytest.raises(ConfigError, match="intent.longitudinal = 'traffic' needs the vehicles around"):
        replace(cfg, intent=dataclasses.replace(cfg.intent, longitudinal="traffic", frame="cruise"))


def test_prediction_is_jittable_and_batched(lib):
    speed = lo.SpeedModel(along_var=jnp.ones((3, H)), windows=jnp.ones(3, jnp.int32))
    model = flt.make_intent_model(lib, W).replace(speed=speed)
    windows = jnp.cumsum(jnp.ones((5, W, 2)), axis=1) * jnp.arange(1, 6)[:, None, None]
    prior = flt.uniform_log_prior(lib)
    step = jax.jit(jax.vmap(lambda w: pr.recognize(model, prior, w, horizon=H, max_branches=4)[1].mean))
    out = np.asarray(step(windows))
    one = np.asarray(pr.recognize(model, prior, windows[3], horizon=H, max_branches=4)[1].mean)
    np.testing.assert_allclose(out[3], one, atol=TOL)


# --- the fitted linear model (intent.longitudinal = "fitted_linear") -------------------------------


def brute_deviations(win, u):
    """e_j = u . (x_j - x_w) + v dt (w - j), j = 1..w - 2, by explicit loops (1-based j)."""
    w = len(win)
    v_dt = float((win[-1] - win[-2]) @ u)
    return np.array([float((win[j - 1] - win[-1]) @ u) + v_dt * (w - j) for j in range(1, w - 1)])


def quadratic_tracks(accel, rng, lateral_noise=0.0):
    """Tracks along AXIS at 10 m/s with constant along-road accelerations ``accel`` (n,)."""
    t = np.arange(W - 1 + 12 + H)[None, :] * 0.2
    s = 10.0 * t + 0.5 * np.asarray(accel)[:, None] * t**2
    u, n = np.asarray(AXIS), np.array([-AXIS[1], AXIS[0]])
    d = rng.normal(0.0, lateral_noise, s.shape) if lateral_noise else 0.0
    return s[..., None] * u + np.asarray(d)[..., None] * n + 3.0


def test_gain_is_the_least_squares_fit_of_the_residuals(lib):
    rng = np.random.default_rng(5)
    n = 12
    tracks = quadratic_tracks(rng.normal(0, 1.0, n), rng) + rng.normal(0, 0.05, (n, W - 1 + 12 + H, 2))
    lengths = rng.integers(3, 13, n)
    maneuver = np.arange(n) % 3
    obs, future, pair = lo.track_windows(tracks, lengths, W, H)
    label = np.broadcast_to(maneuver[:, None], pair.shape)
    sm = lo.fit_speed_model(lib, obs[pair], future[pair], label[pair], fit_gain=True)
    u = np.asarray(AXIS)
    feats, resid, man = [], [], []
    for k in range(n):
        for j in range(lengths[k]):
            win = tracks[k, j:j + W]
            feats.append(brute_deviations(win, u))
            v_dt = float((win[-1] - win[-2]) @ u)
            resid.append([float((tracks[k, j + W - 1 + t] - win[-1]) @ u) - v_dt * t for t in range(1, H + 1)])
            man.append(maneuver[k])
    feats, resid, man = np.array(feats), np.array(resid), np.array(man)
    want = np.linalg.lstsq(feats, resid, rcond=None)[0]                       # (W - 2, H)
    assert np.asarray(sm.gain).shape == (W - 2, H)
    np.testing.assert_allclose(np.asarray(sm.gain), want, rtol=1e-4, atol=1e-4)
    left = resid - feats @ want
    var = np.stack([np.mean(left[man == m] ** 2, 0) for m in range(3)]) + lib.cov_floor
    np.testing.assert_allclose(np.asarray(sm.along_var), var, rtol=1e-4)
    # The jitted deviations are the loops' (float32 positions of O(100) m).
    win = jnp.asarray(tracks[0, :W], jnp.float32)
    np.testing.assert_allclose(np.asarray(lo.speed_deviations(lib, win)), brute_deviations(tracks[0, :W], u),
                               atol=TOL)


def test_constant_deceleration_is_predicted_exactly(lib):
    """Hand-solved: drivers at constant along-road accelerations. The window's deviation from
    its newest-speed line is linear in the acceleration, and so is the future, so a gain fitted
    on some drivers predicts a new one (braking at 1.5 m/s^2) exactly, where the newest speed
    alone is off by a t dt (t + 1) / 2 after t steps. The lateral noise stays across the road."""
    rng = np.random.default_rng(6)
    train = quadratic_tracks(rng.uniform(-2.0, 2.0, 8), rng, lateral_noise=0.02)
    lengths = np.full(8, 10)
    obs, future, pair = lo.track_windows(train, lengths, W, H)
    label = np.broadcast_to((np.arange(8) % 3)[:, None], pair.shape)
    fitted = lo.fit_speed_model(lib, obs[pair], future[pair], label[pair], fit_gain=True)
    plain = lo.fit_speed_model(lib, obs[pair], future[pair], label[pair])
    assert plain.gain is None
    np.testing.assert_allclose(np.asarray(fitted.along_var), lib.cov_floor, atol=1e-6)   # no residual left
    test = quadratic_tracks(np.array([-1.5]), rng)[0]
    window = jnp.asarray(test[4:4 + W], jnp.float32)
    u, dt = np.asarray(AXIS), 0.2
    t = np.arange(1, H + 1)
    truth = (test[4 + W - 1 + t] - test[4 + W - 1]) @ u
    along = lambda sm: np.asarray(lo.speed_motion(lib, sm, window, H)) @ u
    np.testing.assert_allclose(along(fitted), truth, atol=2e-3)
    np.testing.assert_allclose(truth - along(plain), -1.5 * dt * dt * t * (t + 1) / 2, atol=2e-3)
    # Across the road no motion is added by either model.
    n = np.array([-AXIS[1], AXIS[0]])
    np.testing.assert_allclose(np.asarray(lo.speed_motion(lib, fitted, window, H)) @ n, 0.0, atol=1e-4)


def test_zero_gain_is_the_observed_speed_and_a_wrong_gain_is_refused(lib):
    along_var = jnp.asarray(np.random.default_rng(3).uniform(0.1, 2.0, (3, H)), jnp.float32)
    plain = lo.SpeedModel(along_var=along_var, windows=jnp.ones(3, jnp.int32))
    zero = plain.replace(gain=jnp.zeros((W - 2, H), jnp.float32))
    base = flt.make_intent_model(lib, W, successors=["curve", "hold", "east"])
    window = jnp.asarray(np.cumsum(np.random.default_rng(4).normal(1.0, 0.3, (W, 2)), 0) + 50.0, jnp.float32)
    log_post = flt.filter_step(base, flt.uniform_log_prior(lib), window).log_post
    a = pr.predict(base.replace(speed=plain), log_post, window, horizon=H, max_branches=8)
    b = pr.predict(base.replace(speed=zero), log_post, window, horizon=H, max_branches=8)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match=r"gain has shape \(2, 5\)"):
        lo.speed_motion(lib, plain.replace(gain=jnp.zeros((W - 2, H - 1))), window, H)


def test_fitted_motion_is_differentiable_in_the_window(lib):
    """The along-road motion is linear in the window: jax.jacobian equals central differences."""
    rng = np.random.default_rng(7)
    sm = lo.SpeedModel(along_var=jnp.ones((3, H)), windows=jnp.ones(3, jnp.int32),
                       gain=jnp.asarray(rng.normal(0, 1.0, (W - 2, H)), jnp.float32))
    window = np.cumsum(rng.normal(1.0, 0.3, (W, 2)), 0)
    f = lambda x: lo.speed_motion(lib, sm, x, H)
    jac = np.asarray(jax.jacobian(f)(jnp.asarray(window, jnp.float32)))           # (H, 2, W, 2)
    step = 1e-2
    for j in range(W):
        for c in range(2):
            e = np.zeros_like(window)
            e[j, c] = step
            fd = (np.asarray(f(jnp.asarray(window + e, jnp.float32))) - np.asarray(f(jnp.asarray(window - e, jnp.float32)))) / (2 * step)
            np.testing.assert_allclose(jac[:, :, j, c], fd, atol=2e-3)


@pytest.mark.slow
def test_fitted_gain_beats_the_newest_speed_on_held_out_lane_change_drivers():
    """The shipped lane change: fitted on the demonstration drivers, scored on the held-out ones
    (``experiment.heldout_seed``) along the road 4.8 s ahead. Measured: 0.97 m against 1.12 m."""
    from jaxrisk.intent.from_config import speed_training_windows

    cfg = load_config("lane_change")
    lib = clean_library(lengths=(6, 5, 7)).replace(cruise_axis=(1.0, 0.0))
    train = speed_training_windows(cfg)
    obs, future, _ = speed_training_windows(cfg, cfg.experiment.heldout_seed)
    h = future.shape[1]

    def along_error(sm):
        motion = jax.jit(jax.vmap(lambda w: lo.speed_motion(lib, sm, w, h)))(jnp.asarray(obs))
        return float(np.mean(np.abs(future[:, -1, 0] - obs[:, -1, 0] - np.asarray(motion)[:, -1, 0])))

    fitted = along_error(lo.fit_speed_model(lib, *train, fit_gain=True))
    newest = along_error(lo.fit_speed_model(lib, *train))
    assert fitted < 0.97 * newest, (fitted, newest)


# --- the observed-pace model (start frame) ----------------------------------------------------------


@pytest.fixture(scope="module")
def start_lib():
    return clean_library(lengths=(12, 9, 12))


def test_rate_one_block_is_the_tube_tables(start_lib):
    tube = flt.make_intent_model(start_lib, W, successors=["curve", "hold", "east"])
    paced = tube.replace(pace=lo.pace_model(start_lib, W))
    k = (paced.pace.rates.shape[0] - 1) // 2
    assert float(paced.pace.rates[k]) == 1.0
    ft, fp = pr.future_tables(tube, H), pr.future_tables(paced, H)
    m = start_lib.num_maneuvers
    for name in ("maneuver", "disp", "chol"):
        np.testing.assert_array_equal(np.asarray(getattr(fp, name))[k * m:(k + 1) * m], np.asarray(getattr(ft, name)))


def brute_paced(lib, m, i, rate, horizon):
    """NumPy reference inside one tube: clock i + rate t, tables interpolated linearly."""
    mean, disp = np.asarray(lib.mean, np.float64)[m], np.asarray(lib.disp_cov, np.float64)[m]
    clocks = i + rate * np.arange(1, horizon + 1)
    lo_, f = np.floor(clocks).astype(int), (clocks - np.floor(clocks))[:, None]
    d = mean[lo_] + f * (mean[lo_ + 1] - mean[lo_]) - mean[i]
    cov = disp[i, lo_] + f[..., None] * (disp[i, lo_ + 1] - disp[i, lo_])
    return d, cov


def test_paced_branch_runs_at_the_observed_speed(start_lib):
    """A window driving east at 3 m per clock against the east tube's 2: every east branch runs
    its tube at the grid rate nearest 1.5 (the tube speeds by hand: 2 m per 0.2 s clock)."""
    model = flt.make_intent_model(start_lib, W, successors=["curve", "hold", "east"])
    model = model.replace(pace=lo.pace_model(start_lib, W))
    np.testing.assert_allclose(np.asarray(model.pace.tube_speed)[0, :12], 10.0, rtol=0.05)
    window = jnp.asarray(np.stack([np.arange(W) * 3.0, np.zeros(W)], -1) + 7.0, jnp.float32)
    log_post = flt.filter_step(model, flt.uniform_log_prior(start_lib), window).log_post
    br = pr.predict_branches(model, log_post, window, H, max_branches=8)
    pred = br.dense(pr.future_tables(model, H))
    rates = np.asarray(model.pace.rates)
    state = np.asarray(br.state)
    per_rate = start_lib.num_maneuvers * start_lib.max_length
    checked = 0
    for s in range(8):
        r, rest = divmod(int(state[s]), per_rate)
        m, i = divmod(rest, start_lib.max_length)
        speed = float(np.asarray(model.pace.tube_speed)[m, i])
        want_rate = rates[np.argmin(np.abs(np.log(rates) - np.log(15.0 / speed)))]
        assert rates[r] == pytest.approx(want_rate)
        if m != 0 or not np.asarray(br.valid)[s] or i + rates[r] * H >= start_lib.length[m] - 1:
            continue   # other tubes and tube ends: the rate above, the motion in the next test
        d, cov = brute_paced(start_lib, m, i, rates[r], H)
        np.testing.assert_allclose(np.asarray(pred.mean)[s], np.asarray(window[-1]) + d, atol=TOL * 10)
        c = np.asarray(pred.chol, np.float64)[s]
        np.testing.assert_allclose(c @ np.swapaxes(c, -1, -2), cov, rtol=1e-4, atol=1e-6)
        checked += 1
    assert checked >= 1


def test_paced_branch_finishes_its_tube_then_its_successor_at_the_same_rate(start_lib):
    """Hand-solved: tube 'north' (9 clocks) at rate 2 from clock 5 reaches its end (clock 8) at
    step 2 (clock 7 -> clamped 8), then enters its successor 'east' at clock 2 and runs on by 2."""
    model = flt.make_intent_model(start_lib, W, successors=["east", "east", "east"])
    rate = jnp.float32(2.0)
    man, disp, _ = pr._rollout(start_lib, model.trans.successor, jnp.int32(1), jnp.int32(5), 4, "displacement", rate)
    mean = np.asarray(start_lib.mean, np.float64)
    north = mean[1, 8] - mean[1, 5]
    want = [mean[1, 7] - mean[1, 5], north, north + mean[0, 2] - mean[0, 0], north + mean[0, 4] - mean[0, 0]]
    np.testing.assert_array_equal(np.asarray(man), [1, 1, 0, 0])
    np.testing.assert_allclose(np.asarray(disp), np.array(want), atol=TOL)


def test_pace_is_one_when_stopped_and_clipped_at_the_grid_ends(start_lib):
    pace = lo.pace_model(start_lib, W)
    k = (pace.rates.shape[0] - 1) // 2
    state = jnp.arange(3, dtype=jnp.int32)   # east clocks 0..2: tube speed 10 m/s
    still = jnp.zeros((W, 2), jnp.float32)
    fast = jnp.asarray(np.stack([np.arange(W) * 8.0, np.zeros(W)], -1), jnp.float32)   # 40 m/s: rate 4
    np.testing.assert_array_equal(np.asarray(lo.pace_bins(pace, start_lib, still, state)), k)
    np.testing.assert_array_equal(np.asarray(lo.pace_bins(pace, start_lib, fast, state)), 2 * k)
    assert float(pace.rates[-1]) == pytest.approx(lo.PACE_MAX, rel=0.02)
    with pytest.raises(ValueError, match="4-point windows"):
        lo.pace_bins(pace, start_lib, jnp.zeros((W + 1, 2)), state)
    with pytest.raises(ValueError, match="start-frame"):
        lo.pace_model(start_lib.replace(cruise_axis=AXIS), W)


def test_config_requires_the_start_frame_for_the_pace():
    lane = load_config("lane_change")
    with pytest.raises(ConfigError, match="observed_pace"):
        replace(lane, intent=dataclasses.replace(lane.intent, longitudinal="observed_pace"))
    assert load_config("left_turn").intent.longitudinal == "observed_pace"


def test_left_turn_driver_faster_than_every_demonstration_is_predicted_at_its_own_pace(left_turn_cfg, lt_demos):
    """A forward driver at 16 m/s (demonstrations: 11-14 m/s): the tube branch runs at the DTW
    reference's pace and falls more than 6 m behind in 2.4 s; the paced branch stays within 2 m (the
    tube's mean, which it follows, slows where demonstrations hesitate)."""
    from jaxrisk.intent.from_config import fit_library, intent_model
    from jaxrisk.intent.perception import RecognizerSettings, perceive, futures
    from jaxrisk.world.scenario import Scenario

    cfg = replace(left_turn_cfg, mismatch=dataclasses.replace(left_turn_cfg.mismatch, enabled=False),
                  left_turn=dataclasses.replace(left_turn_cfg.left_turn, agent_speed_mps=Range(16.0, 16.0),
                                                hesitation_prob=0.0))
    lib = fit_library(cfg, lt_demos)
    paced = intent_model(cfg, lib)
    assert np.asarray(paced.pace.paced).tolist() == [True, False]   # slow_down's tube stops: not paced
    settings = RecognizerSettings.from_config(cfg)
    sc = Scenario(cfg)
    state = sc.reset(jax.random.PRNGKey(0), maneuver=jnp.array([0]))
    truth = [np.asarray(state.history[1][-1])]
    for _ in range(12):
        state = sc.step(state, 0)
        truth.append(np.asarray(state.history[1][-1]))
    first = sc.reset(jax.random.PRNGKey(0), maneuver=jnp.array([0])).history[1]
    err = {}
    for name, model in (("tube", paced.replace(pace=None)), ("pace", paced)):
        seen = perceive(model, settings, flt.uniform_log_prior(lib), first)
        pred = seen.branches.dense(futures(model, settings))
        best = int(np.argmax(np.asarray(pred.prob)))
        err[name] = np.linalg.norm(np.asarray(pred.mean)[best, 11] - truth[12])
    assert err["pace"] < 2.0 and err["tube"] > 6.0   # measured: 1.7 m and 9.0 m


# --- the traffic model's car-following law ----------------------------------------------------------

LANES = np.array([0.0, 3.5, -3.5])   # lane offsets of the three maneuvers (keep, left, right)


def law(lib, **params):
    base = dict(accel=1.5, decel=2.0, headway=1.5, min_gap=2.0)
    base.update(params)
    return lo.car_following(lib, 3.5, 4.5, 7.0, **base).replace(lane_offset=jnp.asarray(LANES, jnp.float32))


def road_window(speed, lateral=0.0, start=20.0, w=W):
    """A w-point window driving ``speed`` along AXIS at ``lateral`` (m, left of it), newest at ``start``."""
    u, n = np.asarray(AXIS), np.array([-AXIS[1], AXIS[0]])
    along = start - speed * 0.2 * np.arange(w - 1, -1, -1)
    return jnp.asarray(along[:, None] * u + lateral * n, jnp.float32)


def traffic(rows):
    """Traffic from (along, lateral, speed) rows in the road frame of AXIS."""
    u, n = np.asarray(AXIS), np.array([-AXIS[1], AXIS[0]])
    rows = np.asarray(rows, np.float64).reshape(-1, 3)
    return lo.Traffic(position=jnp.asarray(rows[:, :1] * u + rows[:, 1:2] * n, jnp.float32),
                      speed=jnp.asarray(rows[:, 2], jnp.float32), valid=jnp.ones(len(rows), bool))


def reference_law(f, x0, y0, v0, moved, rows, offset, horizon, dt=0.2):
    """Float64 loops: the law of the module docstring for one maneuver's lanes."""
    a, b, T, s0 = (float(getattr(f, k)) for k in lo.FOLLOW_PARAMS)
    sub = dt / f.substeps
    lanes = [y0] + ([y0 + offset] if np.sign(offset) * moved > f.move_gate else [])
    followed = [list(r) for r in rows if any(abs(r[1] - y) < f.half_width for y in lanes)]

    def q_of(x, v):
        q = 0.0
        for xk, _, vk in followed:
            if xk - x > 0:
                s_star = s0 + max(0.0, v * T + v * (v - vk) / (2 * np.sqrt(a * b)))
                q = max(q, (s_star / max(xk - x - f.vehicle_length, 0.1)) ** 2)
        return q

    keep = 1.0 - min(q_of(x0, v0), 1.0)
    x, v, out = x0, v0, []
    for t in range(horizon):
        for _ in range(f.substeps):
            acc = np.clip(a * (1 - keep * (v / max(v0, 0.1)) ** 4 - q_of(x, v)), -f.max_decel, a)
            v_new = max(v + acc * sub, 0.0)
            x += 0.5 * (v + v_new) * sub
            v = v_new
            for r in followed:
                r[0] += r[2] * sub
        out.append(x - x0 - v0 * (t + 1) * dt)
    return np.array(out)


@pytest.mark.parametrize("moved", [0.0, 0.5])
def test_traffic_law_against_a_float64_reference(lib, moved):
    """A driver at 10 m/s, a slower car 25 m ahead in its lane, a faster one overtaking from behind
    in the lane to its left, one far ahead two lanes right: each maneuver's lanes pick its leaders,
    and the left lane counts once the window has moved toward it (``moved`` m)."""
    f = law(lib)
    rows = [(45.0, 0.0, 7.0), (12.0, 3.5, 16.0), (60.0, -7.0, 5.0)]
    window = road_window(10.0, start=20.0) + jnp.asarray(moved * np.linspace(-1.0, 0.0, W)[:, None]
                                                          * np.array([-AXIS[1], AXIS[0]]), jnp.float32)
    h = 20
    got = np.asarray(lo.follow_deviation(lib, f, window, traffic(rows), h))      # (M, h)
    y0 = 0.0
    for m, offset in enumerate(LANES):
        want = reference_law(f, 20.0, y0, 10.0, moved, rows, offset, h)
        np.testing.assert_allclose(got[m], want, atol=5e-3)
    # The slower leader brakes every maneuver; the overtaking car adds to change_left's once moved.
    assert np.all(got[:, -1] < -1.0)
    if moved:
        assert got[1, -1] < got[0, -1] - 0.5


def test_a_branch_behind_a_stopped_leader_stops_short_of_it(lib):
    f = law(lib, accel=1.0, decel=2.0)
    h = 75                                                    # 15 s: time to stop from 12 m/s
    dev = np.asarray(lo.follow_deviation(lib, f, road_window(12.0), traffic([(60.0, 0.0, 0.0)]), h))[0]
    position = 20.0 + 12.0 * 0.2 * np.arange(1, h + 1) + dev
    speed = np.diff(np.concatenate([[20.0], position])) / 0.2
    assert np.all(position <= 60.0 - f.vehicle_length + 1e-3)     # never reaches the stopped car's bumper
    assert speed[-1] < 0.05 and np.all(speed >= -1e-3)     # float32 positions: 1e-4 m steps
    assert 60.0 - f.vehicle_length - position[-1] < 3 * float(f.min_gap)


def test_a_follower_in_balance_keeps_its_speed(lib):
    """Hand-solved: a leader 30 m ahead at the driver's own 10 m/s (q = (17 / 25.5)^2 < 1). The
    balancing free-road speed makes the law's acceleration zero, and with the gap and the speeds
    unchanged it stays zero."""
    f = law(lib)
    dev = np.asarray(lo.follow_deviation(lib, f, road_window(10.0), traffic([(50.0, 0.0, 10.0)]), H))
    np.testing.assert_allclose(dev, 0.0, atol=1e-4)


def test_no_vehicle_ahead_in_the_lanes_gives_the_fitted_linear_prediction_bit_for_bit(lib):
    rng = np.random.default_rng(8)
    gain = jnp.asarray(rng.normal(0, 0.1, (W - 2, H)), jnp.float32)
    fitted = lo.SpeedModel(along_var=jnp.ones((3, H)), windows=jnp.ones(3, jnp.int32), gain=gain)
    with_law = fitted.replace(follow=law(lib))
    base = flt.make_intent_model(lib, W, successors=["curve", "hold", "east"])
    window = road_window(9.0) + jnp.asarray(rng.normal(0, 0.05, (W, 2)), jnp.float32)
    log_post = flt.filter_step(base, flt.uniform_log_prior(lib), window).log_post
    fut = pr.future_tables(base.replace(speed=fitted), H)
    # Behind it, and ahead but two lanes over: nothing for any maneuver to follow.
    others = traffic([(5.0, 0.0, 14.0), (30.0, 7.0, 3.0), (30.0, -7.0, 3.0)])
    plain = pr.predict_branches(base.replace(speed=fitted), log_post, window, H, max_branches=8).dense(fut)
    for tr in (others, None):
        got = pr.predict_branches(base.replace(speed=with_law), log_post, window, H, max_branches=8,
                                  traffic=tr).dense(fut)
        for x, y in zip(jax.tree.leaves(plain), jax.tree.leaves(got)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_law_is_differentiable_in_its_parameters(lib):
    """Gradients of the predicted positions in A, b, T and s0 against central differences."""
    rows = traffic([(45.0, 0.0, 7.0), (12.0, 3.5, 16.0)])
    window = road_window(10.0) + jnp.asarray(np.linspace(-0.5, 0.0, W)[:, None] * np.array([-AXIS[1], AXIS[0]]),
                                             jnp.float32)
    values = np.array([1.5, 2.0, 1.5, 2.0])

    def total(p):
        f = law(lib).replace(**{k: p[i] for i, k in enumerate(lo.FOLLOW_PARAMS)})
        return jnp.sum(lo.follow_deviation(lib, f, window, rows, 15) * jnp.arange(1, 16))

    grad = np.asarray(jax.grad(total)(jnp.asarray(values, jnp.float32)))
    for i in range(4):
        e = np.zeros(4)
        e[i] = 1e-2 * values[i]
        fd = (float(total(jnp.asarray(values + e, jnp.float32))) - float(total(jnp.asarray(values - e, jnp.float32)))) / (2 * e[i])
        assert grad[i] == pytest.approx(fd, rel=3e-2, abs=1e-2), (lo.FOLLOW_PARAMS[i], grad[i], fd)
    assert np.all(np.abs(grad) > 1e-3)


def test_fit_recovers_drivers_who_follow_the_law(lib):
    """Drivers generated by the law at A = 1.2, b = 2.5, T = 1.1, s0 = 3 behind slower leaders: the
    fit, started at other values, leaves almost none of the along-road residual that the linear
    model leaves, and finds A and T within 15 %."""
    rng = np.random.default_rng(11)
    truth = law(lib, accel=1.2, decel=2.5, headway=1.1, min_gap=3.0)
    n = 160
    speed = rng.uniform(8.0, 12.0, n)
    windows = jnp.stack([road_window(v, start=20.0) for v in speed])
    ahead, lead_speed = 20.0 + rng.uniform(15.0, 40.0, n), speed - rng.uniform(0.0, 4.0, n)
    tr = lo.Traffic(position=jnp.asarray(ahead[:, None, None] * np.asarray(AXIS), jnp.float32),
                    speed=jnp.asarray(lead_speed[:, None], jnp.float32), valid=jnp.ones((n, 1), bool))
    dev = jax.vmap(lambda w, t: lo.follow_deviation(lib, truth, w, t, H, 0.0))(windows, tr)
    u = np.asarray(AXIS)
    t = np.arange(1, H + 1)
    future = (20.0 + speed[:, None] * 0.2 * t + np.asarray(dev))[..., None] * u
    label = np.arange(n) % 3
    # Every maneuver drives in the leader's lane here; the fit starts at the law's defaults.
    start = law(lib).replace(lane_offset=jnp.zeros(3, jnp.float32))
    got = lo.fit_traffic_model(lib, np.asarray(windows), future, label, tr, start)
    linear = lo.fit_speed_model(lib, np.asarray(windows), future, label, fit_gain=True)
    left = np.asarray(got.along_var)[:, -1] - lib.cov_floor
    assert np.all(left < 0.02 * (np.asarray(linear.along_var)[:, -1] - lib.cov_floor))
    assert float(got.follow.accel) == pytest.approx(1.2, rel=0.15)
    assert float(got.follow.headway) == pytest.approx(1.1, rel=0.15)
