import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from jaxrisk.world import drivers
from jaxrisk.world.demos import generate_demonstrations, load_demonstrations, save_demonstrations
from jaxrisk.world.dynamics import Kinematics, Limits, step_kinematics
from jaxrisk.world.env import DrivingEnv
from jaxrisk.world.geometry import make_route, position
from jaxrisk.world.scenario import Scenario

ATOL_M = 1e-4  # float32 positions of order 10 m


def test_kinematics_against_hand_integration():
    limits = Limits(max_speed=10.0, max_accel=3.0, max_decel=6.0, max_lateral_speed=1.0)
    kin = Kinematics(s=jnp.array([0.0, 5.0]), v=jnp.array([9.0, 1.0]), d=jnp.array([0.0, 1.0]), vd=jnp.zeros(2))
    accel = jnp.array([4.0, -8.0])  # both beyond the limits: clipped to 3 and -6
    lat = jnp.array([0.5, -2.0])
    out = step_kinematics(kin, accel, lat, dt=0.2, substeps=4, limits=limits)
    s, v, d = np.array([0.0, 5.0]), np.array([9.0, 1.0]), np.array([0.0, 1.0])
    a = np.array([3.0, -6.0])
    vd = np.array([0.5, -1.0])
    h = 0.05
    for _ in range(4):
        v_new = np.clip(v + a * h, 0.0, 10.0)
        s = s + 0.5 * (v + v_new) * h
        v = v_new
        d = d + vd * h
    np.testing.assert_allclose(out.s, s, atol=1e-5)
    np.testing.assert_allclose(out.v, v, atol=1e-5)
    np.testing.assert_allclose(out.d, d, atol=1e-6)
    assert float(out.v[1]) == 0.0  # speed never negative


def test_route_arc_geometry():
    r = make_route(1.75, -7.0, math.pi / 2, 0.0, 8.75, math.pi / 2)
    centre = np.array([-7.0, -7.0])
    for s in np.linspace(0.0, 8.75 * math.pi / 2, 7):
        p = np.asarray(position(r, jnp.float32(s), 0.0))
        assert abs(np.linalg.norm(p - centre) - 8.75) < ATOL_M
    end = np.asarray(position(r, jnp.float32(8.75 * math.pi / 2 + 5.0), 0.0))
    np.testing.assert_allclose(end, [-12.0, 1.75], atol=1e-3)
    # Lateral offset is to the left of the heading: heading north, left is -x.
    np.testing.assert_allclose(position(r, jnp.float32(0.0), 1.0), [0.75, -7.0], atol=ATOL_M)


def test_turn_reaches_goal_in_configured_time(left_turn_cfg):
    sc = Scenario(left_turn_cfg)
    g = left_turn_cfg.left_turn
    state = sc.reset(jax.random.PRNGKey(3))
    state = state.replace(mask=state.mask.at[1].set(False))  # no agent: nothing to collide with
    step = jax.jit(sc.step)
    while not bool(state.done):
        state = step(state, 1)
    # Accelerate at ego_accel to the turn speed, then cruise (hand-solved).
    t_acc = g.ego_turn_speed_mps / g.ego_accel_mps2
    s_acc = 0.5 * g.ego_accel_mps2 * t_acc**2
    expected = t_acc + (sc.goal_s - s_acc) / g.ego_turn_speed_mps
    assert bool(state.reached_goal) and not bool(state.collided)
    assert abs(float(state.completion_time) - expected) <= left_turn_cfg.world.control_period_s + 1e-6


def test_left_turn_demos_do_what_their_names_say(left_turn_cfg, lt_demos):
    dt = lt_demos.control_period
    for traj in lt_demos.of(drivers.FORWARD):
        speed_end = np.linalg.norm(traj[-1] - traj[-2]) / dt
        assert speed_end > 8.0
        assert traj[-1, 1] < -left_turn_cfg.left_turn.stop_line_m + 0.5  # crossed the intersection
    g = left_turn_cfg.left_turn
    for traj in lt_demos.of(drivers.SLOW_DOWN):
        speed = np.linalg.norm(np.diff(traj, axis=0), axis=1) / dt
        waiting = speed < 0.2
        assert waiting.sum() * dt >= g.yield_dwell_s.lo - dt  # yields for at least the shortest dwell
        assert np.all(traj[1:][waiting, 1] > g.stop_line_m)  # ... before its stop line
        assert traj[-1, 1] < -g.stop_line_m + 0.5  # then drives through
    assert len(set(lt_demos.lengths.tolist())) > 3  # demonstrations differ in length


def test_lane_demos_do_what_their_names_say(lc_demos):
    w = 3.5
    expected = {drivers.KEEP_LANE: 0.0, drivers.CHANGE_LEFT: w, drivers.CHANGE_RIGHT: -w}
    for m, dy in expected.items():
        for traj in lc_demos.of(m):
            assert abs((traj[-1, 1] - traj[0, 1]) - dy) < 0.3
            assert np.all(np.diff(traj[:, 0]) > 0)  # drives forward


def test_same_seed_same_demos(left_turn_cfg, lt_demos, tmp_path):
    again = generate_demonstrations(left_turn_cfg, seed=5, per_maneuver=20)
    np.testing.assert_array_equal(again.positions, lt_demos.positions)
    np.testing.assert_array_equal(again.lengths, lt_demos.lengths)
    other = generate_demonstrations(left_turn_cfg, seed=6, per_maneuver=20)
    assert not np.array_equal(other.positions[:, :5], lt_demos.positions[:, :5])
    save_demonstrations(tmp_path / "d.npz", lt_demos)
    loaded = load_demonstrations(tmp_path / "d.npz")
    np.testing.assert_array_equal(loaded.positions, lt_demos.positions)
    assert loaded.maneuver_names == lt_demos.maneuver_names


@pytest.mark.parametrize("name", ["left_turn_cfg", "lane_change_cfg"])
def test_vmapped_and_unbatched_steps_agree(request, name):
    sc = Scenario(request.getfixturevalue(name))
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    actions = jnp.array([0, 1, 1, 0])
    batch = jax.vmap(sc.reset)(keys)
    step_b = jax.jit(jax.vmap(sc.step))
    step_1 = jax.jit(sc.step)
    singles = [sc.reset(k) for k in keys]
    for _ in range(10):
        batch = step_b(batch, actions)
        singles = [step_1(s, a) for s, a in zip(singles, actions)]
    for i, s in enumerate(singles):
        np.testing.assert_allclose(batch.kin.s[i], s.kin.s, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(batch.kin.d[i], s.kin.d, rtol=1e-6, atol=1e-5)


def test_near_collision_detection(left_turn_cfg):
    sc = Scenario(left_turn_cfg)
    state = sc.reset(jax.random.PRNGKey(0))
    ego = np.asarray(sc.positions(state))[0]
    d_s = left_turn_cfg.world.safety_distance_m

    def place(agent_xy):
        # The agent route is vertical (x = -1.75): put the agent at the wanted y by its arc length.
        start_y = float(state.route[1, 1])
        s = start_y - agent_xy[1]
        lateral = agent_xy[0] - float(state.route[1, 0])  # heading south, so left is +x
        return state.replace(kin=state.kin.replace(s=state.kin.s.at[1].set(s), d=state.kin.d.at[1].set(lateral),
                                                    v=state.kin.v.at[1].set(0.0)),
                             style=state.style.replace(desired_speed=state.style.desired_speed.at[1].set(0.0)))

    close = place((ego[0], ego[1] + d_s - 0.5))
    assert abs(float(sc.ego_agent_distance(close)[0]) - (d_s - 0.5)) < 1e-3
    assert bool(sc.step(close, 0).collided)
    far = place((ego[0], ego[1] + d_s + 0.5))
    assert not bool(sc.step(far, 0).collided)
    masked = close.replace(mask=close.mask.at[1].set(False))
    assert not bool(sc.step(masked, 0).collided)


def test_lane_change_ego_follows_slow_leader(lane_change_cfg):
    sc = Scenario(lane_change_cfg)
    state = sc.reset(jax.random.PRNGKey(1), maneuver=jnp.zeros(3, jnp.int32))  # all agents keep lane
    step = jax.jit(sc.step)
    for _ in range(150):
        state = step(state, 0)
    assert not bool(state.collided)
    assert float(state.min_distance) > lane_change_cfg.world.safety_distance_m


def test_ego_rollout_matches_world_without_agents(left_turn_cfg):
    sc = Scenario(left_turn_cfg)
    state = sc.reset(jax.random.PRNGKey(2))
    state = state.replace(mask=state.mask.at[1].set(False))
    seq = jnp.array([0, 1])
    path, arc = sc.ego_rollout(state, seq, 12)
    s = state
    for k in range(24):
        s = sc.advance(s, seq[k // 12])
        np.testing.assert_allclose(path[k], sc.positions(s)[0], atol=1e-4)
        np.testing.assert_allclose(arc[k], s.kin.s[0], atol=1e-4)


def test_brax_wrappers_run(left_turn_cfg):
    env = EpisodeWrapper(VmapWrapper(DrivingEnv(left_turn_cfg)), episode_length=40, action_repeat=1)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    assert state.obs.shape == (3, env.observation_size)
    step = jax.jit(env.step)
    for _ in range(40):
        state = step(state, jnp.tile(jnp.array([0.0, 1.0]), (3, 1)))
    assert np.all(np.asarray(state.done) == 1.0)
    assert np.all(np.isfinite(np.asarray(state.obs)))
