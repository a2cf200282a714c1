"""The model-mismatch signal and its responses (jaxrisk.intent.mismatch, README *Model mismatch*)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxrisk.config import ConfigError, Range, load_config, replace
from jaxrisk.experiments.loop import TrialLog
from jaxrisk.experiments.sweep import load_row, save_chunk
from jaxrisk.intent import filter as flt
from jaxrisk.intent import mismatch as mm
from jaxrisk.intent.from_config import fit_library, intent_model
from jaxrisk.intent.perception import RecognizerSettings, futures, perceive
from jaxrisk.options import MismatchResponse
from jaxrisk.world.scenario import Scenario

from .conftest import clean_library

W = 5
H = 8


# --- responses on a hand-made library (no world, fast) ------------------------------------------


def _settings(response, **kw):
    return RecognizerSettings(window=W, scheme="window", horizon_periods=H, epsilon=1e-4, max_branches=6,
                              mismatch=mm.MismatchSettings(enabled=True, response=response, hold_steps=0, **kw),
                              dt=0.2, cov_floor=0.01)


@pytest.fixture(scope="module")
def toy_model():
    model = flt.make_intent_model(clean_library(), W, successors=["east", "hold", "east"])
    # A window moving east at 10 m/s, 1 m per clock, at half the tubes' 2 m per clock.
    calibration = mm.MismatchCalibration(threshold=jnp.float32(20.0), false_alarm_rate=jnp.float32(0.01),
                                         windows=jnp.int32(1))
    return model.replace(mismatch=calibration)


def _dense(model, settings, seen):
    """The full prediction a Perception's branches index."""
    return seen.branches.dense(futures(model, settings))


EAST_SLOW = np.stack([np.arange(W, dtype=np.float32) * 1.0, np.zeros(W, np.float32)], -1)
EAST_TUBE = np.stack([np.arange(W, dtype=np.float32) * 2.0, np.zeros(W, np.float32)], -1)
WEST_FAST = np.stack([-np.arange(W, dtype=np.float32) * 4.0, np.zeros(W, np.float32)], -1) + 50.0


def test_score_is_minus_the_best_state_loglik(toy_model):
    from jaxrisk.intent.likelihood import window_loglik

    ll = np.asarray(window_loglik(toy_model.window, jnp.asarray(WEST_FAST)))
    assert float(mm.mismatch_score(toy_model, WEST_FAST)) == pytest.approx(-ll[np.isfinite(ll)].max(), rel=1e-6)
    assert float(mm.mismatch_score(toy_model, EAST_TUBE)) < float(mm.mismatch_score(toy_model, WEST_FAST))
    bad = EAST_TUBE.copy()
    bad[2, 0] = np.nan
    assert float(mm.mismatch_score(toy_model, bad)) == np.inf


def test_physics_response_adds_the_constant_velocity_branch(toy_model):
    prior = flt.uniform_log_prior(toy_model.lib)
    none = _settings(MismatchResponse.NONE)
    physics = _settings(MismatchResponse.PHYSICS, physics_weight=0.5, physics_accel_std_mps2=1.0,
                        physics_lateral_std_mps=0.3)
    plain = perceive(toy_model, none, prior, WEST_FAST)
    seen = perceive(toy_model, physics, prior, WEST_FAST)
    assert bool(plain.flagged) and bool(seen.flagged)
    p, q = _dense(toy_model, none, plain), _dense(toy_model, physics, seen)
    # S - 1 tube branches scaled by 1 - q; the last slot is the constant-velocity branch of mass q.
    np.testing.assert_allclose(q.prob[:-1], 0.5 * p.prob[:-1], rtol=1e-6)
    assert float(q.prob[-1]) == pytest.approx(0.5)
    assert float(q.pruned_mass) == pytest.approx(0.5 * float(p.pruned_mass + p.prob[-1]), abs=1e-6)
    assert float(jnp.sum(q.prob) + q.pruned_mass) == pytest.approx(1.0, abs=1e-5)
    tau = np.arange(1, H + 1) * 0.2
    v = np.array([-20.0, 0.0])  # 4 m per 0.2 s, westward
    np.testing.assert_allclose(q.mean[-1], WEST_FAST[-1] + tau[:, None] * v, atol=1e-4)
    cov = np.einsum("tab,tcb->tac", q.chol[-1], q.chol[-1])
    np.testing.assert_allclose(cov[:, 0, 0], 0.01 + (0.5 * tau**2) ** 2, rtol=1e-5)  # along the motion
    np.testing.assert_allclose(cov[:, 1, 1], 0.01 + (0.3 * tau) ** 2, rtol=1e-5)     # across it
    np.testing.assert_allclose(cov[:, 0, 1], 0.0, atol=1e-6)
    np.testing.assert_array_equal(q.maneuver[-1], p.maneuver[0])
    # Tube branches and everything else unchanged.
    np.testing.assert_array_equal(q.mean[:-1], p.mean[:-1])
    np.testing.assert_array_equal(seen.log_post, plain.log_post)


def test_physics_response_keeps_the_top_k_a_top_k(toy_model):
    """The response reads the most likely slot without slicing lax.top_k's output: a slice makes
    XLA's CPU backend lower the top-k as a full sort of every state, 5x slower in the lane
    change's batched perceive step (its states unchanged)."""
    physics = _settings(MismatchResponse.PHYSICS, physics_weight=0.5, physics_accel_std_mps2=1.0,
                        physics_lateral_std_mps=0.3)
    prior = flt.uniform_log_prior(toy_model.lib)
    step = jax.jit(jax.vmap(lambda w: perceive(toy_model, physics, prior, w)))
    windows = jnp.stack([jnp.asarray(WEST_FAST), jnp.asarray(EAST_TUBE)])
    hlo = step.lower(windows).compile().as_text()
    if jax.default_backend() == "cpu":
        assert " sort(" not in hlo
    batched = step(windows)
    for i, w in enumerate((WEST_FAST, EAST_TUBE)):
        one = perceive(toy_model, physics, prior, w)
        np.testing.assert_array_equal(batched.branches.state[i], one.branches.state)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a[i], b, rtol=2e-4, atol=1e-5),
                     batched.branches, one.branches)


def test_unflagged_prediction_is_the_tubes(toy_model):
    prior = flt.uniform_log_prior(toy_model.lib)
    off = perceive(toy_model.replace(mismatch=None), _settings(MismatchResponse.PHYSICS), prior, EAST_TUBE)
    for response in MismatchResponse:
        seen = perceive(toy_model, _settings(response), prior, EAST_TUBE)
        assert not bool(seen.flagged)
        jax.tree.map(np.testing.assert_array_equal, seen.branches, off.branches)


def test_widen_and_uniform_responses(toy_model):
    prior = flt.uniform_log_prior(toy_model.lib)
    none, widen = _settings(MismatchResponse.NONE), _settings(MismatchResponse.WIDEN, widen_factor=3.0)
    plain = perceive(toy_model, none, prior, EAST_SLOW)
    assert bool(plain.flagged)
    wide = perceive(toy_model, widen, prior, EAST_SLOW)
    p, q = _dense(toy_model, none, plain), _dense(toy_model, widen, wide)
    np.testing.assert_allclose(q.chol, 3.0 * p.chol, rtol=1e-6)
    np.testing.assert_array_equal(q.mean, p.mean)
    uniform = _settings(MismatchResponse.UNIFORM)
    pred = _dense(toy_model, uniform, perceive(toy_model, uniform, prior, EAST_SLOW))
    first = np.asarray(pred.maneuver[:, 0])
    mass = [float(jnp.sum(jnp.where(first == m, pred.prob, 0.0))) for m in range(3)]
    assert max(mass) - min(mass) < 0.05  # each maneuver ~1/3 (up to pruning), not the recognised belief
    assert max(np.asarray(plain.maneuver_probs)) > 0.6


def test_hold_keeps_a_flag_and_host_replay_agrees():
    scores = jnp.array([0.0, 9.0, 0.0, 0.0, 0.0, 9.0, 0.0])
    hold, got = jnp.int32(0), []
    for s in scores:
        f, hold = mm.update_flag(s > 5.0, hold, 2)
        got.append(bool(f))
    assert got == [False, True, True, True, False, True, True]
    raw = np.asarray(scores > 5.0)[None]
    np.testing.assert_array_equal(mm.held_flags(raw, np.ones_like(raw), 2)[0], got)


def test_conformal_threshold_bounds_the_false_alarm_rate():
    rng = np.random.default_rng(0)
    cal, test = rng.normal(size=2000), rng.normal(size=200_000)
    for alpha in (0.01, 0.002):
        thr = mm.conformal_threshold(cal, alpha)
        assert np.mean(test > thr) < alpha + 3 * np.sqrt(alpha / len(cal))
    assert mm.conformal_threshold(np.zeros(10), 0.01) == np.inf  # too few windows for that alpha


@settings(max_examples=40, deadline=None)
@given(v=st.floats(0.0, 20.0), a=st.floats(-6.0, 3.0), heading=st.floats(-np.pi, np.pi),
       x=st.floats(-50.0, 50.0), y=st.floats(-50.0, 50.0))
def test_kinematic_features_recover_speed_acceleration_and_place(v, a, heading, x, y):
    """Hand-solved: along a straight line s(t) = v t + a t^2 / 2 (t <= 0, newest at t = 0), the
    quadratic fit returns (v, a) exactly, scaled to metres at the horizon T."""
    t = (np.arange(W) - (W - 1)) * 0.2
    s = v * t + 0.5 * a * t**2
    if np.ptp(s) < 0.05:  # no direction of motion to speak of
        return
    u = np.array([np.cos(heading), np.sin(heading)])
    window = np.array([x, y]) + s[:, None] * u
    got = np.asarray(mm.kinematic_features(jnp.asarray(window, jnp.float32), 0.2, 4.8))
    # a window whose motion reverses (s not monotone) points u at its net displacement: v, a flip sign
    sign = np.sign(s[-1] - s[0])
    want = np.array([sign * v * 4.8, sign * 0.5 * a * 4.8**2, x, y])
    np.testing.assert_allclose(got, want, atol=0.02 + 1e-4 * np.abs(want).max())


def test_support_score_is_the_nearest_neighbour_distance():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(1)
    support = rng.normal(scale=30.0, size=(500, 4)).astype(np.float32)
    queries = rng.normal(scale=30.0, size=(50, 4)).astype(np.float32)
    got = np.asarray(jax.vmap(lambda f: mm.support_score(jnp.asarray(support), f))(jnp.asarray(queries)))
    np.testing.assert_allclose(got, cKDTree(support).query(queries)[0], atol=0.02)  # float32 expansion


# --- the left-turn world --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lt_setup(left_turn_cfg, lt_demos):
    cfg = replace(left_turn_cfg, mismatch=dataclasses.replace(left_turn_cfg.mismatch, calibration_per_maneuver=30))
    return cfg, intent_model(cfg, fit_library(cfg, lt_demos))


def _flags_along(cfg, model, world_cfg, seed, maneuver, steps):
    sc = Scenario(world_cfg)
    settings = RecognizerSettings.from_config(cfg)
    state = sc.reset(jax.random.PRNGKey(seed), maneuver=jnp.array([maneuver]))
    step = jax.jit(lambda st: sc.step(st, 0))  # the ego waits at its stop line
    agent = jax.jit(lambda p, w, k: perceive(model, settings, p, w, hold=k))
    prior, hold, flags = flt.uniform_log_prior(model.lib), jnp.int32(0), []
    for _ in range(steps):
        seen = agent(prior, state.history[1], hold)
        prior, hold = seen.log_post, seen.hold
        flags.append(bool(seen.flagged))
        state = step(state)
    return flags


def test_agent_faster_than_every_demonstration_is_flagged_at_once(lt_setup, lt_demos):
    cfg, model = lt_setup
    fastest = np.linalg.norm(lt_demos.positions[:, 1] - lt_demos.positions[:, 0], axis=-1).max() / 0.2
    assert fastest < 14.5
    fast = replace(cfg, left_turn=dataclasses.replace(cfg.left_turn, agent_speed_mps=Range(16.0, 16.0),
                                                      hesitation_prob=0.0))
    # Stated: flagged from its first window (t = 0, the world's constant-velocity history) and at
    # every step of its first 2 s.
    assert all(_flags_along(cfg, model, fast, seed=0, maneuver=0, steps=10))


def test_agent_slower_than_every_demonstration_is_flagged_by_its_kinematics(lt_setup):
    """A forward driver cruising at 9 m/s from 28 m (every demonstration driver starts at 30-42 m
    at 11-14 m/s): its constant-speed window is explained by the braking tube's clocks (its
    likelihood score stays under its threshold), but no demonstration window has that speed,
    no deceleration and that place, so the kinematic-support test flags it from t = 0."""
    cfg, model = lt_setup
    slow = replace(cfg, left_turn=dataclasses.replace(cfg.left_turn, agent_speed_mps=Range(9.0, 9.0),
                                                      agent_start_distance_m=Range(28.0, 28.0),
                                                      hesitation_prob=0.0))
    state = Scenario(slow).reset(jax.random.PRNGKey(0), maneuver=jnp.array([0]))
    score, support, _ = mm.window_scores(model, state.history[1])
    assert float(score) < float(model.mismatch.threshold)
    assert float(support) > float(model.mismatch.support_threshold)
    assert all(_flags_along(cfg, model, slow, seed=0, maneuver=0, steps=10))


def test_nominal_agents_are_not_flagged(lt_setup):
    cfg, model = lt_setup
    for maneuver in (0, 1):
        assert not any(_flags_along(cfg, model, cfg, seed=0, maneuver=maneuver, steps=40))


def test_response_is_a_validated_option(tmp_path, left_turn_cfg):
    from jaxrisk.config import SHIPPED

    text = (SHIPPED / "left_turn.toml").read_text().replace('response = "physics"', 'response = "pray"')
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="mismatch.response"):
        load_config(path)
    assert load_config("left_turn_shifted").left_turn.agent_speed_mps == Range(8.8, 16.2)
    assert load_config("lane_change_shifted").kind == "lane_change"


def test_chunks_without_flags_still_load(tmp_path):
    log = TrialLog(2, 3, 1, 2, 2)
    log.action[:] = 0
    for k, v in dict(outcome=np.zeros(2, np.int8), completion_time_s=np.ones(2), fallback_steps=np.zeros(2, int),
                     steps=np.full(2, 3), min_distance_m=np.ones(2), agent_maneuver=np.zeros((2, 1), int),
                     agent_mask=np.ones((2, 1), bool)).items():
        setattr(log, k, v)
    log.flagged[1, 2, 0] = True
    save_chunk(tmp_path / "new" / "chunk_0000.npz", log, 0)
    assert load_row(tmp_path / "new").flagged.sum() == 1
    old = dict(np.load(tmp_path / "new" / "chunk_0000.npz"))
    del old["flagged"]
    (tmp_path / "old").mkdir()
    np.savez(tmp_path / "old" / "chunk_0000.npz", **old)
    data = load_row(tmp_path / "old")
    assert data.flagged.shape == (2, 3, 1) and not data.flagged.any()
