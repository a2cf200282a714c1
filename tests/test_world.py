import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from jaxrisk.world import drivers
from jaxrisk.world.demos import generate_demonstrations, load_demonstrations, save_demonstrations
from jaxrisk.world.dynamics import Kinematics, Limits, acc_accel, idm_accel, step_kinematics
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
        trajs = lc_demos.of(m)
        # A demonstration ends D + 1 s after min(start, latest_s): a lane changer whose
        # forced-merge gap had not appeared by latest_s is cut before its move (known, README).
        done = [abs((traj[-1, 1] - traj[0, 1]) - dy) < 0.3 for traj in trajs]
        assert sum(done) >= 0.9 * len(trajs)
        for traj in trajs:
            # Never backwards; an agent that merged close behind the ego may brake to a stop when
            # the ego slows for the vehicle ahead (IDM at a gap under a metre), then drives on.
            assert np.all(np.diff(traj[:, 0]) >= 0) and traj[-1, 0] > traj[0, 0] + 20.0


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


def test_a_demonstration_does_not_depend_on_how_many_are_drawn(lane_change_cfg):
    # Demonstration n of a maneuver has its own key, and the rollouts run in batches of one fixed
    # size, so it is the same float32 numbers in a draw of 2 per maneuver as in one of 100 (before,
    # XLA's code for a batch of 6 and one of 300 rounded lane-change positions differently).
    many = generate_demonstrations(lane_change_cfg, seed=5, per_maneuver=100)
    few = generate_demonstrations(lane_change_cfg, seed=5, per_maneuver=2)
    t = few.positions.shape[1]
    for m in range(len(lane_change_cfg.agents.maneuvers)):
        rows = np.flatnonzero(many.maneuver == m)[:2]
        np.testing.assert_array_equal(few.lengths[few.maneuver == m], many.lengths[rows])
        np.testing.assert_array_equal(few.positions[few.maneuver == m], many.positions[rows, :t])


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


@pytest.mark.parametrize("name", ["left_turn_cfg", "lane_change_cfg"])
def test_reset_and_step_give_states_of_one_type(request, name):
    """Every field of a reset state has the dtype, weak type and shape of a stepped one: a jitted
    kernel that takes the state (perception, tables, step) then compiles one program for both,
    not a second for the first control period."""
    sc = Scenario(request.getfixturevalue(name))
    state = sc.reset(jax.random.PRNGKey(0))
    stepped = jax.jit(sc.step)(state, 0)
    paths = jax.tree_util.tree_flatten_with_path(state)[0]
    assert jax.tree.structure(state) == jax.tree.structure(stepped)
    for (path, a), b in zip(paths, jax.tree.leaves(stepped)):
        assert jax.typeof(a) == jax.typeof(b), jax.tree_util.keystr(path)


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


@pytest.mark.parametrize("rel, near", [((4.0, 1.0), True), ((-4.4, 1.7), True), ((6.0, 0.5), True),
                                       ((6.5, 0.0), False), ((0.0, 2.7), False), ((4.6, 1.9), False)])
def test_lane_change_near_collision_covers_touching_outlines(lane_change_cfg, rel, near):
    """world.near_collision = 'outline': every relative position where the 4.5 x 1.8 m outlines
    touch is a near collision ((4.0, 1.0) and (-4.4, 1.7) overlap at centre distances of 4.1 and
    4.7 m, which a 3 m disk missed), and so is a bumper gap of 1.5 m in one lane; passing in the
    next lane (2.7 m across) and outlines 0.1 m apart both ways are not."""
    sc = Scenario(lane_change_cfg)
    state = sc.reset(jax.random.PRNGKey(0))
    kin = state.kin
    moved = state.replace(kin=kin.replace(s=kin.s.at[1].set(kin.s[0] + rel[0]), d=kin.d.at[1].set(kin.d[0] + rel[1])))
    offset = np.asarray(sc.positions(moved))[1] - np.asarray(sc.positions(moved))[0]
    np.testing.assert_allclose(offset, rel, atol=1e-4)
    along, across = lane_change_cfg.world.safety_axes_m
    inside = (rel[0] / along) ** 2 + (rel[1] / across) ** 2 < 1.0
    assert (float(sc.ego_agent_distance(moved)[0]) < across) == inside == near
    if rel == (4.0, 1.0):   # far enough inside that the period's motion keeps it there
        assert bool(sc.step(moved, 0).collided)


def test_lane_change_ego_follows_slow_leader(lane_change_cfg):
    sc = Scenario(lane_change_cfg)
    state = sc.reset(jax.random.PRNGKey(1), maneuver=jnp.zeros(3, jnp.int32))  # all agents keep lane
    step = jax.jit(sc.step)
    for _ in range(150):
        state = step(state, 0)
    assert not bool(state.collided)
    assert float(state.min_distance) > lane_change_cfg.world.safety_axes_m[1]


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


# ---------------------------------------------------------------- lane change: gap acceptance
def _lane_scene(cfg, agent_s, agent_v, ttc, gap=1.0, onset=0.0, latest=50.0):
    """Ego in lane 0 at s = 0 and 14 m/s; one active agent (slot 3, left lane) at ``agent_s``
    driving ``agent_v`` that wants to change right into the ego's lane; no noise."""
    sc = Scenario(cfg)
    state = sc.reset(jax.random.PRNGKey(0), maneuver=jnp.array([0, 0, drivers.CHANGE_RIGHT], jnp.int32))
    w = cfg.world.lane_width_m
    kin = state.kin.replace(s=state.kin.s.at[0].set(0.0).at[3].set(agent_s),
                             v=state.kin.v.at[0].set(14.0).at[3].set(agent_v),
                             d=state.kin.d.at[0].set(0.0).at[3].set(w))
    style = state.style.replace(desired_speed=state.style.desired_speed.at[3].set(agent_v),
                                 onset_s=state.style.onset_s.at[3].set(onset),
                                 latest_s=state.style.latest_s.at[3].set(latest),
                                 accepted_gap_m=state.style.accepted_gap_m.at[3].set(gap),
                                 accepted_ttc_s=state.style.accepted_ttc_s.at[3].set(ttc),
                                 noise_amp=jnp.zeros_like(state.style.noise_amp))
    state = state.replace(kin=kin, style=style, mask=jnp.array([True, False, False, True]),
                          lane_start=kin.d, lane_target=state.lane_target.at[3].set(0.0).at[0].set(0.0))
    return sc, state


def _start_time(sc, state, steps, action=0):
    step = jax.jit(sc.step)
    for _ in range(steps):
        state = step(state, action)
    return float(state.lc_start_s[3]), state


def test_aggressive_driver_cuts_in_ahead_of_the_closing_ego(lane_change_cfg):
    # Bumper gap 20 - 4.5 = 15.5 m, closing at 5 m/s: time to contact 3.1 s.
    sc, state = _lane_scene(lane_change_cfg, agent_s=20.0, agent_v=9.0, ttc=2.0)
    start, _ = _start_time(sc, state, 2)
    assert start == pytest.approx(0.0)  # accepted at the first decision, ahead of the ego


def test_cautious_driver_waits_until_the_ego_has_passed(lane_change_cfg):
    sc, state = _lane_scene(lane_change_cfg, agent_s=20.0, agent_v=9.0, ttc=5.0, gap=3.0)
    start, end = _start_time(sc, state, 60)
    # Hand-solved: the ego (14 m/s) gains 5 m/s on the agent (9 m/s); the agent accepts once
    # the ego, now ahead and pulling away (not closing), leaves a bumper gap of 3 m:
    # s_ego - s_agent - 4.5 >= 3 <=> 5 t >= 20 + 7.5 <=> t >= 5.5 s, decided at the next period.
    assert 5.4 <= start <= 5.8
    ds_at_start = 14.0 * start - (20.0 + 9.0 * start)
    assert ds_at_start - lane_change_cfg.world.vehicle_length_m >= 3.0 - 5.0 * 0.2
    assert not bool(end.collided)


def test_driver_whose_gap_never_comes_takes_the_forced_merge_gap_at_its_latest_time(lane_change_cfg):
    g = lane_change_cfg.lane_change
    # Time to contact 3.1 s: above the boldest driver's 1.5 s, so accepted once latest_s is reached.
    sc, state = _lane_scene(lane_change_cfg, agent_s=20.0, agent_v=9.0, ttc=50.0, gap=500.0, latest=1.0)
    start, _ = _start_time(sc, state, 8)
    assert start == pytest.approx(1.0, abs=1e-5)
    # The ego beside the agent (bumper gap < 0): not even a forced merge starts into it.
    sc, state = _lane_scene(lane_change_cfg, agent_s=2.0, agent_v=14.0, ttc=50.0, gap=500.0, latest=0.0)
    start, _ = _start_time(sc, state, 5)
    assert start > 1e8
    assert g.accepted_ttc_s.lo == 1.5 and g.accepted_gap_m.lo == 1.0


def _acc_reference(v, gap, v_l, v0, T, s0, a, b, c=0.99):
    """Kesting, Treiber & Helbing (2010), eqs. 3, 8 and 9, with the leader's acceleration zero."""
    s_star = s0 + max(0.0, v * T + v * (v - v_l) / (2 * math.sqrt(a * b)))
    a_idm = a * (1 - (v / v0) ** 4 - (s_star / gap) ** 2)
    a_cah = 0.0 if v_l * (v - v_l) <= 0 else -(v - v_l) ** 2 / (2 * gap)
    if a_idm >= a_cah:
        return a_idm
    return (1 - c) * a_idm + c * (a_cah + b * math.tanh((a_idm - a_cah) / b))


@pytest.mark.parametrize("v, gap, v_l", [(8.4, 3.3, 11.0),   # merged ahead, pulling away: gentle
                                          (9.0, 6.0, 7.0),    # closing on a slower leader
                                          (9.0, 80.0, 9.0),   # far: the IDM's own value
                                          (0.0, 2.0, 3.0)])
def test_acc_model_against_the_published_formulas(v, gap, v_l):
    got = float(acc_accel(jnp.float32(v), jnp.float32(gap), jnp.float32(v_l), 9.0, 1.6, 4.0, 3.0, 2.0))
    assert got == pytest.approx(_acc_reference(v, gap, v_l, 9.0, 1.6, 4.0, 3.0, 2.0), rel=1e-5, abs=1e-5)
    # The heuristic only ever softens the IDM's braking, and a leader pulling away costs no more
    # than about the comfortable deceleration (the IDM brakes at over 40 m/s^2 in the first case).
    assert got >= float(idm_accel(v, gap, v_l, 9.0, 1.6, 4.0, 3.0, 2.0)) - 1e-5
    if v_l > v:
        assert got > -2.0 - 0.01 * 50


def test_a_driver_who_has_left_a_lane_stops_following_it(lane_change_cfg):
    """An agent that changed from the ego's lane into the left lane, the ego overtaking it in the
    lane it left (2 m ahead, centre to centre): mid-move it still attends both lanes and brakes for
    the ego at the deceleration limit; once its move is complete it cruises (free road: IDM's
    acceleration at its desired speed is 0)."""
    cfg = lane_change_cfg
    w = cfg.world.lane_width_m
    sc, state = _lane_scene(cfg, agent_s=10.0, agent_v=9.0, ttc=2.0)
    duration = float(state.style.lc_duration_s[3])
    state = state.replace(kin=state.kin.replace(s=state.kin.s.at[0].set(12.0)),
                          maneuver=state.maneuver.at[3].set(drivers.CHANGE_LEFT),
                          lane_start=state.lane_start.at[3].set(0.0), lane_target=state.lane_target.at[3].set(w))
    agent_accel = lambda st: float(sc.agent_controls(st)[0][3])
    mid = state.replace(t=jnp.float32(0.5 * duration), lc_start_s=state.lc_start_s.at[3].set(0.0))
    done = state.replace(t=jnp.float32(duration + 0.2), lc_start_s=state.lc_start_s.at[3].set(0.0))
    assert agent_accel(mid) < -0.5 * cfg.world.max_decel_mps2
    assert agent_accel(done) == pytest.approx(0.0, abs=1e-5)


def test_no_move_before_onset(lane_change_cfg):
    sc, state = _lane_scene(lane_change_cfg, agent_s=60.0, agent_v=9.0, ttc=1.0, onset=1.4)
    start, _ = _start_time(sc, state, 10)
    assert start == pytest.approx(1.4, abs=1e-5)


def _gap_accepted_reference(s, v, d, mask, target, acc_gap, acc_ttc, lane_w, length):
    out = []
    for i in range(len(s)):
        ok = True
        for j in range(len(s)):
            if j == i or not mask[j] or abs(d[j] - target[i]) >= 0.5 * lane_w:
                continue
            gap = abs(s[j] - s[i]) - length
            closing = v[j] - v[i] if s[j] <= s[i] else v[i] - v[j]
            ok &= gap >= acc_gap[i] and (closing <= 0 or gap >= acc_ttc[i] * closing)
        out.append(ok)
    return np.array(out)


def test_gap_accepted_matches_brute_force():
    rng = np.random.default_rng(0)
    fields = {f.name: np.zeros(5, np.float32) for f in dataclasses.fields(drivers.DriverStyle)}
    for _ in range(30):
        s = rng.uniform(-30, 30, 5).astype(np.float32)
        v = rng.uniform(5, 15, 5).astype(np.float32)
        d = rng.choice([0.0, 1.0, 3.5, 4.2], 5).astype(np.float32)
        target = rng.choice([0.0, 3.5], 5).astype(np.float32)
        mask = rng.uniform(size=5) < 0.8
        fields.update(accepted_gap_m=rng.uniform(0, 6, 5).astype(np.float32),
                      accepted_ttc_s=rng.uniform(1, 6, 5).astype(np.float32))
        style = drivers.DriverStyle(**{k: jnp.asarray(x) for k, x in fields.items()})
        got = drivers.gap_accepted(jnp.asarray(s), jnp.asarray(v), jnp.asarray(d), jnp.asarray(mask),
                                   jnp.asarray(target), style.accepted_gap_m, style.accepted_ttc_s, 3.5, 4.5)
        want = _gap_accepted_reference(s, v, d, mask, target, fields["accepted_gap_m"], fields["accepted_ttc_s"],
                                       3.5, 4.5)
        np.testing.assert_array_equal(np.asarray(got), want)


# ---------------------------------------------------------------- lane change: the ego's actions
def _yield_reference(v, gap, v_l, cfg):
    """slow_down's braking behind an adjacent vehicle, written out: the IDM (Treiber et al. 2000)
    with the ego's car-following parameters (its comfortable deceleration b = 2 m/s^2 in s*),
    clipped to [-ego_comfort_decel_mps2, 0]."""
    g, w = cfg.lane_change, cfg.world
    a, b = w.max_accel_mps2, 2.0
    s_star = g.follow_min_gap_m + max(0.0, v * g.ego_follow_time_headway_s + v * (v - v_l) / (2 * math.sqrt(a * b)))
    idm = a * (1 - (v / g.ego_speed_mps) ** 4 - (s_star / max(gap, 0.1)) ** 2)
    return min(max(idm, -g.ego_comfort_decel_mps2), 0.0)


@pytest.mark.parametrize("agent_s, agent_v", [(3.0, 14.0),    # beside, as fast: brakes to let it in
                                              (12.0, 9.0),    # just ahead, slower: opens a gap behind it
                                              (45.0, 14.0)])  # far ahead, as fast: brakes gently
def test_slow_down_yields_to_the_adjacent_traffic_as_if_it_had_merged(lane_change_cfg, agent_s, agent_v):
    """The ego (14 m/s) behind or beside an agent in the next lane, no vehicle in its own lane:
    slow_down brakes as the IDM would behind that agent, comfortably, never harder; matching the
    agent's speed (the rule before) would not brake at all in the first case."""
    cfg = lane_change_cfg
    sc, state = _lane_scene(cfg, agent_s=agent_s, agent_v=agent_v, ttc=50.0, gap=500.0)
    slow = sc.actions.index("slow_down")
    step = jax.jit(sc.step)
    dt, length = cfg.world.control_period_s, cfg.world.vehicle_length_m
    braked = 0.0
    for _ in range(15):
        v, ahead, v_l = (float(state.kin.v[0]), float(state.kin.s[3] - state.kin.s[0]), float(state.kin.v[3]))
        want = _yield_reference(v, ahead - length, v_l, cfg)
        state = step(state, slow)
        np.testing.assert_allclose(float(state.kin.v[0]), v + want * dt, atol=1e-4)
        braked = min(braked, want)
    assert float(state.kin.d[0]) == pytest.approx(0.0, abs=1e-5)  # slow_down keeps the lane
    if agent_s < 20.0:
        assert braked == pytest.approx(-cfg.lane_change.ego_comfort_decel_mps2)
    else:
        assert -cfg.lane_change.ego_comfort_decel_mps2 < braked < 0.0


def test_slow_down_without_adjacent_traffic_sheds_2_mps_and_keep_lane_cruises(lane_change_cfg):
    g = lane_change_cfg.lane_change
    sc, state = _lane_scene(lane_change_cfg, agent_s=200.0, agent_v=9.0, ttc=50.0, gap=500.0)
    slowed = sc.step(state, sc.actions.index("slow_down"))
    dt = lane_change_cfg.world.control_period_s
    np.testing.assert_allclose(float(slowed.kin.v[0]), 14.0 - g.ego_comfort_decel_mps2 * dt, atol=1e-5)
    cruised = sc.step(state, sc.actions.index("keep_lane"))
    np.testing.assert_allclose(float(cruised.kin.v[0]), 14.0, atol=1e-3)


def test_keep_lane_ignores_a_cut_in_until_it_is_inside_the_lane(lane_change_cfg):
    sc = Scenario(lane_change_cfg)
    w = lane_change_cfg.world.lane_width_m
    kin = Kinematics(s=jnp.array([0.0, 0.0, 0.0, 15.0]), v=jnp.array([14.0, 0.0, 0.0, 9.0]),
                     d=jnp.array([0.0, 0.0, 0.0, 0.55 * w]), vd=jnp.zeros(4))
    mask = jnp.array([True, False, False, True])
    gap, _ = sc.ego_leader(kin, 0.0, mask)
    assert float(gap) >= 1e3  # still mostly in its own lane: not followed
    gap, v_lead = sc.ego_leader(kin.replace(d=kin.d.at[3].set(0.45 * w)), 0.0, mask)
    np.testing.assert_allclose([float(gap), float(v_lead)], [15.0 - lane_change_cfg.world.vehicle_length_m, 9.0])


def test_three_action_config_still_runs(lane_change_cfg):
    from jaxrisk.config import replace
    import dataclasses
    cfg = replace(lane_change_cfg, ego=dataclasses.replace(lane_change_cfg.ego, actions=(
        "keep_lane", "change_left", "change_right"), action_costs=(1.0, 1.2, 1.2), fallback_action="keep_lane"))
    sc = Scenario(cfg)
    assert sc.a_slow == -1 and sc.a_left == 1 and sc.a_right == 2
    state = sc.reset(jax.random.PRNGKey(3))
    moved = sc.step(state, 1)
    assert float(moved.lane_target[0]) == pytest.approx(cfg.world.lane_width_m)
