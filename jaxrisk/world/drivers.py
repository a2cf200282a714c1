"""Stochastic human-like driver models: per-driver style parameters and per-maneuver controls.

Agents choose their maneuver without regard to the ego (as in the paper's model), but a lane
changer times its move by gap acceptance in the target lane, the ego included, and every agent
keeps a safe gap to the vehicle ahead with the Intelligent Driver Model. Style parameters
are drawn once per driver, so demonstrations of one maneuver differ in timing and shape,
and every maneuver starts by cruising, so maneuvers are hard to tell apart at first.
"""

import jax
import jax.numpy as jnp
from flax import struct

from ..config import Range

# Maneuver indices, in the order of ``agents.maneuvers`` in the configs.
FORWARD, SLOW_DOWN = 0, 1
KEEP_LANE, CHANGE_LEFT, CHANGE_RIGHT = 0, 1, 2


@struct.dataclass
class DriverStyle:
    """Per-driver style, all fields (V,) float32 (index 0, the ego, is unused).

    desired_speed: cruise speed (m/s).
    onset_s: left turn slow_down: latest time braking starts; lane change: time the driver
      starts looking for a gap in the target lane (its lateral move starts once it accepts one).
    brake_decel: slow_down: braking starts once stopping needs this deceleration (m/s^2).
    stop_s: slow_down: arc length of the stop point (m).
    dwell_s: slow_down: time the driver yields at the stop point before driving on (s).
    lc_duration_s: duration of a lane change's lateral move (s).
    headway_s: car-following time headway (s).
    hesitate: 1.0 if a forward driver brakes briefly mid-way, else 0.0.
    hes_start_s, hes_duration_s, hes_decel: that brief braking.
    latest_s: lane change: from this time the driver also accepts the forced-merge gap (the
      population's smallest critical gap and time to contact, ``lane_change_start``).
    accepted_gap_m: lane change: smallest bumper gap to a vehicle in the target lane accepted (m).
    accepted_ttc_s: lane change: smallest time to contact with a closing vehicle in the target
      lane accepted (s).
    noise_amp: (V, 2, K) amplitudes of the smooth actuation noise (accel, lateral speed).
    noise_rot: (V, 2, K, 2) (cos, sin) of each component's phase advance per control period.
    """

    desired_speed: jax.Array
    onset_s: jax.Array
    brake_decel: jax.Array
    stop_s: jax.Array
    dwell_s: jax.Array
    lc_duration_s: jax.Array
    headway_s: jax.Array
    hesitate: jax.Array
    hes_start_s: jax.Array
    hes_duration_s: jax.Array
    hes_decel: jax.Array
    latest_s: jax.Array
    accepted_gap_m: jax.Array
    accepted_ttc_s: jax.Array
    noise_amp: jax.Array
    noise_rot: jax.Array


NOISE_COMPONENTS = 3


def sample_noise(key, n: int, accel_std: float, lateral_std: float, dt: float):
    """Smooth actuation noise: per driver and channel (accel, lateral speed) a sum of K
    sinusoids with random frequencies (0.2-1.5 rad/s), phases and weights, scaled so its
    standard deviation over time is ``accel_std`` / ``lateral_std``. Drawn once per driver,
    so stepping the world needs no random numbers (a per-step normal draw would cost more
    than the rest of the step on a CPU), and the noise is low-frequency like a human's.

    Returns (amp (n, 2, K), rot (n, 2, K, 2), phase (n, 2, K, 2)): the phase is carried in
    the world state as (cos, sin) and advanced by the rotation ``rot`` each control period.
    """
    k_f, k_p, k_a = jax.random.split(key, 3)
    shape = (n, 2, NOISE_COMPONENTS)
    omega = jax.random.uniform(k_f, shape, jnp.float32, 0.2, 1.5)
    theta = jax.random.uniform(k_p, shape, jnp.float32, 0.0, 2 * jnp.pi)
    weights = jax.random.dirichlet(k_a, jnp.ones(NOISE_COMPONENTS), (n, 2))
    # A sinusoid of amplitude a has variance a^2 / 2.
    std = jnp.array([accel_std, lateral_std], jnp.float32)[None, :, None]
    rot = jnp.stack([jnp.cos(omega * dt), jnp.sin(omega * dt)], -1)
    return std * jnp.sqrt(2.0 * weights), rot, jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)


def actuation_noise(phase, style: DriverStyle):
    """Noise now and the phase one control period later.

    phase: (V, 2, K, 2) -> (accel noise (V,), lateral-speed noise (V,), next phase).
    """
    x = jnp.sum(style.noise_amp * phase[..., 1], axis=-1)
    c, s = phase[..., 0], phase[..., 1]
    rc, rs = style.noise_rot[..., 0], style.noise_rot[..., 1]
    return x[:, 0], x[:, 1], jnp.stack([c * rc - s * rs, s * rc + c * rs], -1)


def uniform(key, r: Range, shape):
    return jax.random.uniform(key, shape, jnp.float32, r.lo, r.hi)


def min_jerk(tau):
    """Minimum-jerk profile p(tau) and dp/dtau on tau in [0, 1] (clipped outside)."""
    tau = jnp.clip(tau, 0.0, 1.0)
    p = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    dp = 30.0 * tau**2 * (1.0 - tau) ** 2
    return p, dp


def left_turn_agent_accel(t, s, v, stopped_s, maneuver, style: DriverStyle, max_accel, max_decel, dt):
    """Longitudinal acceleration of an oncoming agent at the intersection, and whether it is
    waiting at its stop point (so the caller accumulates ``stopped_s``). All (V,).

    forward: cruise at the desired speed (some drivers brake briefly on the way).
    slow_down: cruise, brake to a stop at ``stop_s``, yield for ``dwell_s``, then drive on.
    """
    cruise = jnp.clip(1.5 * (style.desired_speed - v), -max_decel, max_accel)
    in_hesitation = (style.hesitate > 0) & (t >= style.hes_start_s) & (t < style.hes_start_s + style.hes_duration_s)
    forward = jnp.where(in_hesitation, -style.hes_decel, cruise)
    to_stop = style.stop_s - s
    need = v**2 / (2.0 * jnp.maximum(to_stop, 0.05))
    braking = (t >= style.onset_s) | (need >= style.brake_decel)
    stopped = (to_stop < 0.05) | (v < 0.05)
    released = stopped_s >= style.dwell_s
    waiting = stopped & braking & ~released
    slow = jnp.where(braking, -jnp.minimum(need, max_decel), cruise)
    slow = jnp.where(waiting, -v / dt, slow)
    slow = jnp.where(released, jnp.clip(1.0 * (style.desired_speed - v), 0.0, 0.5 * max_accel), slow)
    is_forward = maneuver == FORWARD
    return jnp.where(is_forward, forward, slow), waiting & ~is_forward


def gap_accepted(s, v, d, mask, lane_target, min_gap_m, min_ttc_s, lane_width, vehicle_length):
    """(V,) bool: vehicle i accepts the gap in the lane it would enter (centre ``lane_target[i]``).

    Every other active vehicle j whose centre is in that lane (within half a lane width) must
    leave a bumper gap of at least ``min_gap_m[i]`` and, when closing (j behind and faster, or
    ahead and slower), a time to contact of at least ``min_ttc_s[i]``: the lead and lag gap
    acceptance of microscopic lane-change models (e.g. Ahmed et al. 1996, MITSIM), with the
    critical gap drawn per driver so that aggressive drivers cut in ahead of a closing car.
    All vehicles share one road axis (s); a vehicle beside i (|s_j - s_i| < length) leaves a
    negative gap and is never accepted.
    """
    ds = s[None, :] - s[:, None]  # (i, j) > 0: j ahead of i
    behind = ds <= 0
    gap = jnp.abs(ds) - vehicle_length
    closing = jnp.where(behind, v[None, :] - v[:, None], v[:, None] - v[None, :])
    ok = (gap >= min_gap_m[:, None]) & ((closing <= 0) | (gap >= min_ttc_s[:, None] * closing))
    idx = jnp.arange(s.shape[0])
    relevant = (jnp.abs(d[None, :] - lane_target[:, None]) < 0.5 * lane_width) & mask[None, :] & (
        idx[None, :] != idx[:, None])
    return jnp.all(~relevant | ok, axis=1)


def lane_change_start(t, lc_start_s, accepted, forced_accepted, style: DriverStyle, not_started=1e9):
    """(V,) start time of each driver's lateral move after this control period's decision: the
    first t with t >= onset_s and its own gap ``accepted``, or t >= latest_s and the forced-merge
    gap ``forced_accepted`` (the population's most aggressive critical gap: a driver who has
    waited long enough takes what the boldest driver takes, but never a space that a vehicle
    beside it occupies); ``not_started`` until then. Every driver decides (a keep_lane driver's
    move has zero width), so the demonstrations of every maneuver share one timing distribution."""
    start_now = ((t >= style.onset_s) & accepted) | ((t >= style.latest_s) & forced_accepted)
    return jnp.where(lc_start_s < not_started, lc_start_s, jnp.where(start_now, t, not_started))


def lane_lateral_command(t, d, lane_start, lane_target, style: DriverStyle, maneuver, lc_start_s):
    """Lateral speed command: minimum-jerk lane change from ``lane_start`` to ``lane_target``
    starting at ``lc_start_s`` (keep_lane: hold ``lane_start``), with feedback on ``d``. The
    profile starts slowly (a tenth of the lane after a quarter of the move), so a lane change is
    visible well before the vehicle crosses the line (half way)."""
    duration = style.lc_duration_s
    p, dp = min_jerk((t - lc_start_s) / duration)
    changing = maneuver != KEEP_LANE
    delta = jnp.where(changing, lane_target - lane_start, 0.0)
    started = t >= lc_start_s
    d_ref = lane_start + delta * p
    vd_ref = jnp.where(started, delta * dp / duration, 0.0)
    return vd_ref + 2.0 * (d_ref - d)
