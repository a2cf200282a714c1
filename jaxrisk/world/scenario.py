"""The vectorised kinematic driving world: state, reset, step, ego action rollouts.

One ``Scenario`` holds the constants of a configuration and exposes pure, jittable functions
of a single trial; batch axes (trials) are added with ``jax.vmap``. Vehicle index 0 is the
ego; indices 1..n are agent slots, padded to ``agents.max_count`` and masked.

Near collision (``world.near_collision``), tested at the end of each control period:
``"disk"``, the centre distance between the ego and an active agent below
``world.safety_distance_m`` (the left turn's 3 m is below the lane width, so the oncoming agent
passing the ego waiting at its stop line is not one); ``"outline"`` (the lane change), the
relative centre position inside the smallest road-aligned ellipse that contains every relative
position at which the two vehicles' outlines touch, semi-axes sqrt(2) (L, W). A 3 m disk is
smaller than a 4.5 m vehicle: two vehicles side by side mid-lane-change, or one cutting in a
metre ahead of the other, overlap at centre distances of 3-4.5 m without it counting.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from ..config import ScenarioConfig
from . import drivers
from .drivers import DriverStyle, uniform
from .dynamics import Kinematics, Limits, acc_accel, idm_accel, step_kinematics
from .geometry import make_route, position

FAR = 1e4  # gap to an absent leader (m)
NOT_STARTED = 1e9  # lc_start_s of a lateral move not yet begun (s)


@struct.dataclass
class WorldState:
    """State of one trial. V = 1 + agents.max_count vehicles, W = intent.window.

    t: () float32 time since reset (s); step: () int32 control periods since reset.
    kin: Kinematics with (V,) fields; route: (V, 6) route of each vehicle.
    lane_start: (V,) lateral offset where the current lateral maneuver started (m).
    lane_target: (V,) lateral offset the vehicle is heading for (m).
    maneuver: (V,) int32 agent maneuver index (ego: -1). style: DriverStyle, (V, ...) fields.
    noise_phase: (V, 2, K, 2) (cos, sin) phases of the actuation-noise sinusoids.
    stopped_s: (V,) time each agent has spent yielding at its stop point (s).
    lc_start_s: (V,) time each agent's lateral move started (s; NOT_STARTED before its
      gap acceptance fires; the ego's entry is unused).
    mask: (V,) bool, active vehicles (ego always).
    history: (V, W, 2) last W positions, newest last (before the first step: the positions
      the vehicles would have had at constant velocity).
    collided, reached_goal, timed_out, done: () bool; done freezes the trial.
    completion_time: () float32, time the goal was reached (-1 before).
    min_distance: () float32, smallest ego-agent distance so far in the near-collision metric
                  (m; :meth:`Scenario.ego_agent_distance`, the centre distance for the disk).
    """

    t: jax.Array
    step: jax.Array
    kin: Kinematics
    route: jax.Array
    lane_start: jax.Array
    lane_target: jax.Array
    maneuver: jax.Array
    style: DriverStyle
    noise_phase: jax.Array
    stopped_s: jax.Array
    lc_start_s: jax.Array
    mask: jax.Array
    history: jax.Array
    collided: jax.Array
    reached_goal: jax.Array
    timed_out: jax.Array
    done: jax.Array
    completion_time: jax.Array
    min_distance: jax.Array


DYNAMIC_FIELDS = ("t", "step", "kin", "lane_start", "lane_target", "noise_phase", "stopped_s", "lc_start_s", "history", "collided",
                  "reached_goal", "timed_out", "done", "completion_time", "min_distance")


AGENT_FOLLOW_HALF = 0.6
"""Agents follow a vehicle whose centre is within this many lane widths of their lane(s):
attentive human drivers brake for a car that has begun to enter their lane."""


class Scenario:
    """Constants and pure functions of one scenario configuration."""

    def __init__(self, cfg: ScenarioConfig):
        if not cfg.simulated:
            raise ValueError(f"config {cfg.name!r} is of kind 'recorded': it describes recorded tracks and has "
                             "no world to simulate (use jaxrisk fit/refine/evaluate --tracks)")
        self.cfg = cfg
        w = cfg.world
        self.kind = cfg.kind
        self.dt = w.control_period_s
        self.substeps = w.substeps
        self.limits = Limits(max_speed=w.max_speed_mps, max_accel=w.max_accel_mps2, max_decel=w.max_decel_mps2,
                             max_lateral_speed=w.max_lateral_speed_mps)
        self.n_agents = cfg.agents.max_count
        self.num_vehicles = 1 + self.n_agents
        self.window = cfg.intent.window
        self.maneuvers = cfg.agents.maneuvers
        self.actions = cfg.ego.actions
        index = lambda name: self.actions.index(name) if name in self.actions else -1
        self.a_slow, self.a_left, self.a_right = index("slow_down"), index("change_left"), index("change_right")
        self.max_steps = int(round(w.time_limit_s / self.dt))
        self.lane_width = w.lane_width_m
        if self.kind == "left_turn":
            g = cfg.left_turn
            radius = g.stop_line_m + 0.5 * self.lane_width
            self.ego_route = make_route(0.5 * self.lane_width, -g.stop_line_m, math.pi / 2, 0.0, radius, math.pi / 2)
            self.goal_s = radius * math.pi / 2 + g.exit_length_m
            # The turn starts at the stop line on an arc of this radius centred at
            # (-stop_line, -stop_line); the oncoming lane's centre is x = -lane/2. The ego's
            # centre comes within the safety distance of it at this arc length.
            reach = (g.stop_line_m - 0.5 * self.lane_width + w.safety_distance_m) / radius
            self.conflict_s = radius * math.acos(min(1.0, reach))
        else:
            g = cfg.lane_change
            self.ego_route = make_route(0.0, 0.0, 0.0)
            self.goal_s = g.road_length_m
            self.max_offset = (g.num_lanes - 1) * self.lane_width

    # ------------------------------------------------------------------ reset
    def sample_styles(self, key, n: int) -> tuple[jax.Array, DriverStyle]:
        """Draw n driver styles from the configured distributions (fields (n, ...)), returned after
        the initial phase (n, 2, K, 2) of their actuation noise."""
        k = jax.random.split(key, 12)
        if self.kind == "left_turn":
            g = self.cfg.left_turn
            speed = uniform(k[0], g.agent_speed_mps, (n,))
            onset = uniform(k[1], g.brake_onset_s, (n,))
            lc_duration = jnp.ones((n,))
            headway = jnp.ones((n,))
            latest = acc_gap = acc_ttc = jnp.zeros((n,))
        else:
            g = self.cfg.lane_change
            speed = uniform(k[0], g.agent_speed_mps, (n,))
            onset = uniform(k[1], g.lane_change_onset_s, (n,))
            lc_duration = uniform(k[2], g.lane_change_duration_s, (n,))
            headway = uniform(k[3], g.follow_time_headway_s, (n,))
            k_gap = jax.random.split(k[11], 3)
            latest = uniform(k_gap[0], g.lane_change_latest_s, (n,))
            acc_gap = uniform(k_gap[1], g.accepted_gap_m, (n,))
            acc_ttc = uniform(k_gap[2], g.accepted_ttc_s, (n,))
        zeros = jnp.zeros((n,))
        amp, rot, phase = drivers.sample_noise(k[9], n, self.cfg.agents.accel_noise_std_mps2,
                                                      self.cfg.agents.lateral_noise_std_mps, self.dt)
        if self.kind == "left_turn":
            brake = uniform(k[4], g.brake_decel_mps2, (n,))
            dwell = uniform(k[10], g.yield_dwell_s, (n,))
            hesitate = (jax.random.uniform(k[5], (n,)) < g.hesitation_prob).astype(jnp.float32)
            hes = (uniform(k[6], g.hesitation_start_s, (n,)), uniform(k[7], g.hesitation_duration_s, (n,)),
                   uniform(k[8], g.hesitation_decel_mps2, (n,)))
        else:
            brake, dwell, hesitate, hes = zeros, zeros, zeros, (zeros, zeros, zeros)
        return phase, DriverStyle(desired_speed=speed, onset_s=onset, brake_decel=brake, stop_s=zeros, dwell_s=dwell,
                           lc_duration_s=lc_duration, headway_s=headway, hesitate=hesitate,
                           hes_start_s=hes[0], hes_duration_s=hes[1], hes_decel=hes[2],
                           latest_s=latest, accepted_gap_m=acc_gap, accepted_ttc_s=acc_ttc, noise_amp=amp, noise_rot=rot)

    def reset(self, key, maneuver=None) -> WorldState:
        """A new trial. ``maneuver`` (n,) int32 forces the agents' maneuvers (demonstrations)."""
        k_style, k_man, k_place = jax.random.split(key, 3)
        n = self.n_agents
        phase, style = self.sample_styles(k_style, n)
        probs = jnp.asarray(self.cfg.agents.maneuver_probs, jnp.float32)
        drawn = jax.random.choice(k_man, len(self.maneuvers), (n,), p=probs).astype(jnp.int32)
        man = drawn if maneuver is None else jnp.asarray(maneuver, jnp.int32)
        mask_agents = jnp.arange(n) < self.cfg.agents.count
        w = self.lane_width
        if self.kind == "left_turn":
            g = self.cfg.left_turn
            dist = uniform(k_place, g.agent_start_distance_m, (n,))
            margin = uniform(jax.random.fold_in(k_place, 1), g.stop_margin_m, (n,))
            style = style.replace(stop_s=dist - g.stop_line_m - margin)
            routes = jax.vmap(lambda dd: make_route(-0.5 * w, dd, -math.pi / 2))(dist)
            d0 = jnp.zeros((n,))
            target = d0
            s0 = jnp.zeros((n,))
            ego_v, ego_d = 0.0, 0.0
        else:
            g = self.cfg.lane_change
            keys = jax.random.split(k_place, n)
            xs = jnp.stack([uniform(keys[i], g.agent_start_x_m[i], ()) for i in range(n)])
            lanes = jnp.asarray(g.agent_lanes[:n], jnp.int32)
            step_dir = jnp.where(man == drivers.CHANGE_LEFT, 1, jnp.where(man == drivers.CHANGE_RIGHT, -1, 0))
            target_lane = lanes + step_dir
            feasible = (target_lane >= 0) & (target_lane < g.num_lanes)
            # Maneuver probabilities are those of an agent with lanes on both sides; a change
            # off the road becomes keep_lane (documented in the README).
            man = jnp.where(feasible, man, drivers.KEEP_LANE)
            target_lane = jnp.where(feasible, target_lane, lanes)
            # One shared road axis: every route starts at x = 0, so s is the x coordinate.
            routes = jnp.tile(self.ego_route[None], (n, 1))
            s0 = xs
            d0 = lanes.astype(jnp.float32) * w
            target = target_lane.astype(jnp.float32) * w
            ego_v, ego_d = g.ego_speed_mps, g.ego_start_lane * w
        kin = Kinematics(s=jnp.concatenate([jnp.zeros((1,)), s0]), v=jnp.concatenate([jnp.array([ego_v]), style.desired_speed]),
                         d=jnp.concatenate([jnp.array([ego_d]), d0]), vd=jnp.zeros((1 + n,)))
        pad1 = lambda x, v0: jnp.concatenate([jnp.full_like(x[:1], v0), x])
        style = jax.tree.map(lambda x: pad1(x, 0.0), style)
        phase = pad1(phase, 0.0)
        state = WorldState(
            t=jnp.float32(0.0), step=jnp.int32(0), kin=kin,
            route=jnp.concatenate([self.ego_route[None], routes]),
            lane_start=kin.d, lane_target=pad1(target, ego_d), maneuver=pad1(man, -1), style=style,
            noise_phase=phase, stopped_s=jnp.zeros((1 + n,)), lc_start_s=jnp.full((1 + n,), NOT_STARTED, jnp.float32),
            mask=pad1(mask_agents, True), history=jnp.zeros((1 + n, self.window, 2)),
            collided=jnp.bool_(False), reached_goal=jnp.bool_(False), timed_out=jnp.bool_(False),
            done=jnp.bool_(False), completion_time=jnp.float32(-1.0), min_distance=jnp.float32(FAR))
        # History before t = 0: where the vehicles would have been at constant velocity.
        back = (jnp.arange(self.window, dtype=jnp.float32) - (self.window - 1)) * self.dt
        hist = jax.vmap(lambda r, s, v, d: jax.vmap(lambda b: position(r, s + v * b, d))(back))(
            state.route, kin.s, kin.v, kin.d)
        return state.replace(history=hist, min_distance=self.ego_agent_distance(state).min())

    # ------------------------------------------------------------- observables
    def positions(self, state: WorldState):
        """World positions of all vehicles, (V, 2)."""
        return jax.vmap(position)(state.route, state.kin.s, state.kin.d)

    def ego_agent_distance(self, state: WorldState):
        """Ego-agent distances in the near-collision metric, (n,): the centre distance with the
        offset along the road scaled by across / along (``world.safety_axes_m``), so that a near
        collision is a distance below the across semi-axis (the plain centre distance for the
        disk); inactive agents at FAR."""
        p = self.positions(state)
        d = p[1:] - p[0]
        scale = self.cfg.world.safety_scale
        if scale != (1.0, 1.0):   # the disk keeps its unscaled program
            d = d * jnp.array(scale, d.dtype)
        dist = jnp.linalg.norm(d, axis=-1)
        return jnp.where(state.mask[1:], dist, FAR)

    # ---------------------------------------------------------------- controls
    def _leader(self, i, kin, lane_a, lane_b, mask, half):
        """Gap (bumper to bumper) and speed of the nearest vehicle ahead of i whose centre lies
        within ``half`` of lateral offsets lane_a or lane_b. All vehicles here share one
        straight road axis."""
        ahead = kin.s - kin.s[i]
        overlap = (jnp.abs(kin.d - lane_a) < half) | (jnp.abs(kin.d - lane_b) < half)
        idx = jnp.arange(self.num_vehicles)
        ok = mask & overlap & (ahead > 0) & (idx != i)
        gap = jnp.where(ok, ahead - self.cfg.world.vehicle_length_m, FAR)
        j = jnp.argmin(gap)
        return gap[j], jnp.where(gap[j] < FAR, kin.v[j], kin.v[i])

    def agent_controls(self, state: WorldState):
        """(accel (V,), lateral_speed (V,), waiting (V,) bool) of the driver models; index 0 is
        overwritten by the ego; ``waiting``: yielding at a stop point (accumulates stopped_s)."""
        kin, style = state.kin, state.style
        if self.kind == "left_turn":
            accel, waiting = drivers.left_turn_agent_accel(state.t, kin.s, kin.v, state.stopped_s, state.maneuver,
                                                           style, self.limits.max_accel, self.limits.max_decel,
                                                           self.dt)
            lat = 2.0 * (0.0 - kin.d)
            return accel, lat, waiting
        else:
            g = self.cfg.lane_change

            # Agents choose their maneuvers without regard to the ego (the paper's model), but
            # their car following brakes for whatever is ahead, the ego included: a human
            # driver does not rear-end the car in front whatever their intention.
            # An agent follows in its own lane, in the target lane too once its move began, and
            # in the target lane alone once the move is complete: a driver who has left a lane
            # does not brake for the traffic passing in it (before, a faster car overtaking in the
            # lane an agent had left made it brake at full deceleration for a car that was not in
            # its way, the largest error left to the predictor; README, *Along-road model*).
            started = state.t >= state.lc_start_s
            moved = state.t >= state.lc_start_s + style.lc_duration_s
            lane_a = jnp.where(moved, state.lane_target, state.lane_start)
            lane_b = jnp.where(started, state.lane_target, state.lane_start)

            def follow(i):
                gap, v_lead = self._leader(i, kin, lane_a[i], lane_b[i], state.mask,
                                           AGENT_FOLLOW_HALF * self.lane_width)
                return acc_accel(kin.v[i], gap, v_lead, style.desired_speed[i], style.headway_s[i],
                                 g.follow_min_gap_m, self.limits.max_accel)

            accel = jax.vmap(follow)(jnp.arange(self.num_vehicles))
            lat = drivers.lane_lateral_command(state.t, kin.d, state.lane_start, state.lane_target, style,
                                               state.maneuver, state.lc_start_s)
        return accel, lat, jnp.zeros_like(kin.s, bool)

    def lane_change_starts(self, state: WorldState):
        """(V,) ``lc_start_s`` after this control period's gap-acceptance decisions."""
        if self.kind == "left_turn":
            return state.lc_start_s
        g, k, st = self.cfg.lane_change, state.kin, state.style
        accept = lambda gap, ttc: drivers.gap_accepted(k.s, k.v, k.d, state.mask, state.lane_target, gap, ttc,
                                                       self.lane_width, self.cfg.world.vehicle_length_m)
        forced = accept(jnp.full_like(k.s, g.accepted_gap_m.lo), jnp.full_like(k.s, g.accepted_ttc_s.lo))
        return drivers.lane_change_start(state.t, state.lc_start_s, accept(st.accepted_gap_m, st.accepted_ttc_s),
                                         forced, st, NOT_STARTED)

    def ego_leader(self, kin: Kinematics, lane_target, mask):
        """(gap, speed) of the vehicle the ego's car following reacts to: the nearest one ahead
        already inside the ego's lane or its target lane (centre within half a lane width), a
        last-resort safety layer that does not anticipate a cut-in."""
        return self._leader(0, kin, kin.d[0], lane_target, mask, 0.5 * self.lane_width)

    def _ego_following(self, v, gap, v_leader):
        """The ego's car following (the IDM at its desired speed and headway) behind a vehicle at
        bumper gap ``gap`` driving ``v_leader``: in its lane, or, for ``slow_down``, one it yields to."""
        g = self.cfg.lane_change
        return idm_accel(v, gap, v_leader, g.ego_speed_mps, g.ego_follow_time_headway_s, g.follow_min_gap_m,
                         self.limits.max_accel)

    def yield_accel(self, kin: Kinematics, mask):
        """() the braking of ``slow_down``: the ego yields to the adjacent-lane traffic from beside
        it to ``ego_slow_lookahead_m`` ahead (where a cut-in would come from) as if that traffic had
        already merged: the IDM's acceleration behind the most constraining such vehicle, with the
        ego's own car-following parameters, clipped to [-ego_comfort_decel_mps2, 0]; the full
        comfortable braking when there is none. Matching the adjacent speed (the rule before)
        opened no gap to a vehicle already beside or just ahead, so no ego action could make room
        for its cut-in (README, *The world*)."""
        g = self.cfg.lane_change
        lateral = jnp.abs(kin.d - kin.d[0])
        ahead = kin.s - kin.s[0]
        near = (mask & (jnp.arange(self.num_vehicles) > 0) & (lateral > 0.5 * self.lane_width)
                & (lateral < 1.5 * self.lane_width) & (ahead > -self.cfg.world.vehicle_length_m)
                & (ahead < g.ego_slow_lookahead_m))
        behind = self._ego_following(kin.v[0], ahead - self.cfg.world.vehicle_length_m, kin.v)
        accel = jnp.min(jnp.where(near, behind, FAR))
        return jnp.clip(jnp.where(jnp.any(near), accel, -g.ego_comfort_decel_mps2), -g.ego_comfort_decel_mps2, 0.0)

    def ego_controls(self, kin: Kinematics, lane_target, ego_action, leader_gap, leader_v, yielding):
        """Ego (accel, lateral speed) for a discrete action. All scalars. Lane change: every
        action cruises at ``ego_speed_mps`` with car following (``ego_leader``); ``slow_down``
        brakes by ``yielding`` (:meth:`yield_accel`) where that is the stronger (and never speeds
        up)."""
        if self.kind == "left_turn":
            g = self.cfg.left_turn
            turn = jnp.clip(2.0 * (g.ego_turn_speed_mps - kin.v[0]), -self.limits.max_decel, g.ego_accel_mps2)
            stop = -jnp.minimum(self.limits.max_decel, kin.v[0] / self.dt)
            return jnp.where(ego_action == 1, turn, stop), -2.0 * kin.d[0]
        accel = self._ego_following(kin.v[0], leader_gap, leader_v)
        accel = jnp.where(ego_action == self.a_slow, jnp.minimum(accel, yielding), accel)
        return accel, 2.0 * (lane_target - kin.d[0])

    def ego_lane_target(self, kin: Kinematics, lane_target, ego_action):
        """Lane change: change_left / change_right move the target one lane, if the ego is not
        already changing and the lane exists; otherwise the action keeps the lane."""
        if self.kind == "left_turn":
            return lane_target
        settled = jnp.abs(kin.d[0] - lane_target) < 0.1 * self.lane_width
        delta = jnp.where(ego_action == self.a_left, self.lane_width,
                          jnp.where(ego_action == self.a_right, -self.lane_width, 0.0))
        new = lane_target + delta
        ok = settled & (new >= -1e-3) & (new <= self.max_offset + 1e-3)
        return jnp.where(ok, new, lane_target)

    def ego_action_valid(self, state: WorldState):
        """(|A|,) bool: actions that do what their name says now (others act as keep_lane)."""
        if self.kind == "left_turn":
            return jnp.ones((len(self.actions),), bool)
        targets = jax.vmap(lambda a: self.ego_lane_target(state.kin, state.lane_target[0], a))(
            jnp.arange(len(self.actions)))
        lane_keeping = (jnp.arange(len(self.actions)) == 0) | (jnp.arange(len(self.actions)) == self.a_slow)
        return lane_keeping | (targets != state.lane_target[0])

    def fallback_action(self, state: WorldState):
        """() int32, the safe action when the planner finds no policy within the risk bound:
        ``ego.fallback_action`` (stop / keep lane with car following), except that a
        left-turning ego that can no longer stop short of the oncoming lane (its stopping
        point s + v^2 / (2 max_decel) lies past ``conflict_s``, where its centre comes within
        the safety distance of that lane's centre line) clears the intersection instead of
        stopping in the agent's path."""
        fallback = self.actions.index(self.cfg.ego.fallback_action)
        if self.kind == "left_turn":
            turn = self.actions.index("turn")
            s, v = state.kin.s[0], state.kin.v[0]
            committed = s + v * v / (2.0 * self.limits.max_decel) > self.conflict_s
            return jnp.where(committed, turn, fallback).astype(jnp.int32)
        return jnp.int32(fallback)

    # -------------------------------------------------------------------- step
    def advance(self, state: WorldState, ego_action) -> WorldState:
        """One control period of the world, without freezing finished trials."""
        state = state.replace(lc_start_s=self.lane_change_starts(state))
        accel, lat, waiting = self.agent_controls(state)
        noise_a, noise_lat, phase = drivers.actuation_noise(state.noise_phase, state.style)
        moving = state.kin.v > 0.5
        accel = accel + jnp.where(moving, noise_a, 0.0)
        lat = lat + jnp.where(moving, noise_lat, 0.0)
        target0 = self.ego_lane_target(state.kin, state.lane_target[0], ego_action)
        if self.kind == "left_turn":
            gap, v_lead, yielding = FAR, 0.0, 0.0
        else:
            gap, v_lead = self.ego_leader(state.kin, target0, state.mask)
            yielding = self.yield_accel(state.kin, state.mask)
        ego_a, ego_lat = self.ego_controls(state.kin, target0, ego_action, gap, v_lead, yielding)
        accel, lat = accel.at[0].set(ego_a), lat.at[0].set(ego_lat)
        kin = step_kinematics(state.kin, accel, lat, self.dt, self.substeps, self.limits)
        lane_start = state.lane_start.at[0].set(jnp.where(target0 != state.lane_target[0], kin.d[0],
                                                          state.lane_start[0]))
        new = state.replace(t=state.t + self.dt, step=state.step + 1, kin=kin, noise_phase=phase,
                            stopped_s=state.stopped_s + jnp.where(waiting, self.dt, 0.0),
                            lane_start=lane_start, lane_target=state.lane_target.at[0].set(target0))
        pos = self.positions(new)
        history = jnp.concatenate([state.history[:, 1:], pos[:, None]], axis=1)
        dist = self.ego_agent_distance(new)
        collided = state.collided | jnp.any(dist < self.cfg.world.safety_axes_m[1])
        reached = state.reached_goal | ((kin.s[0] >= self.goal_s) & ~collided)
        completion = jnp.where(reached & ~state.reached_goal, new.t, state.completion_time)
        timed_out = (new.step >= self.max_steps) & ~reached & ~collided
        return new.replace(history=history, collided=collided, reached_goal=reached, timed_out=timed_out,
                           done=collided | reached | timed_out, completion_time=completion,
                           min_distance=jnp.minimum(state.min_distance, dist.min()))

    def step(self, state: WorldState, ego_action) -> WorldState:
        """One control period; a finished trial (``done``) stays frozen."""
        new = self.advance(state, ego_action)
        # Select only what advance changes: copying the per-trial constants (routes, styles)
        # through a select every step would dominate the cost of a large batch.
        dynamic = {name: jax.tree.map(lambda a, b: jnp.where(state.done, a, b), getattr(state, name), getattr(new, name))
                   for name in DYNAMIC_FIELDS}
        return new.replace(**dynamic)

    # ------------------------------------------------------- planner rollouts
    def ego_rollout(self, state: WorldState, action_seq, clocks_per_action: int):
        """Nominal ego motion for a sequence of discrete actions, each held for
        ``clocks_per_action`` control periods: action_seq (H,) int -> (positions (H * c, 2),
        arc length along the ego route (H * c,)).

        Only the ego is simulated (no noise); for car following, other vehicles are
        extrapolated at constant speed along their routes.
        """
        steps = action_seq.shape[0] * clocks_per_action

        def body(carry, k):
            kin, target = carry
            a = action_seq[k // clocks_per_action]
            target_new = self.ego_lane_target(kin, target, a)
            others = Kinematics(s=(state.kin.s + state.kin.v * (k * self.dt)).at[0].set(kin.s[0]),
                                v=state.kin.v.at[0].set(kin.v[0]), d=state.kin.d.at[0].set(kin.d[0]),
                                vd=state.kin.vd)
            if self.kind == "left_turn":
                gap, v_lead, yielding = FAR, 0.0, 0.0
            else:
                gap, v_lead = self.ego_leader(others, target_new, state.mask)
                yielding = self.yield_accel(others, state.mask)
            ego_a, ego_lat = self.ego_controls(kin, target_new, a, gap, v_lead, yielding)
            ego_only = jax.tree.map(lambda x: x[:1], kin)
            nk = step_kinematics(ego_only, ego_a[None], ego_lat[None], self.dt, self.substeps, self.limits)
            kin = jax.tree.map(lambda x, y: x.at[0].set(y[0]), kin, nk)
            return (kin, target_new), (position(state.route[0], kin.s[0], kin.d[0]), kin.s[0])

        _, (path, s) = jax.lax.scan(body, (state.kin, state.lane_target[0]), jnp.arange(steps))
        return path, s
