"""Path-following point-mass vehicle model with speed and acceleration limits.

Each vehicle moves along its route (see ``geometry``): longitudinal state arc length ``s``
and speed ``v``; lateral state offset ``d``. Controls are a longitudinal acceleration and a
lateral speed command. Within one control period the control is held and the state is
integrated with ``substeps`` semi-implicit Euler steps (trapezoidal in ``s``), so that the
speed limits bind exactly: ``0 <= v <= max_speed``.
"""

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Limits:
    """Actuation limits shared by all vehicles (static scalars, float): max_speed (m/s),
    max_accel and max_decel (m/s^2, both >= 0), max_lateral_speed (m/s)."""

    max_speed: float = struct.field(pytree_node=False)
    max_accel: float = struct.field(pytree_node=False)
    max_decel: float = struct.field(pytree_node=False)
    max_lateral_speed: float = struct.field(pytree_node=False)


@struct.dataclass
class Kinematics:
    """Kinematic state of V vehicles. All fields (V,) float32.

    s: arc length along the route (m); v: speed along the route (m/s), >= 0;
    d: lateral offset, left positive (m); vd: lateral speed (m/s).
    """

    s: jax.Array
    v: jax.Array
    d: jax.Array
    vd: jax.Array


def step_kinematics(kin: Kinematics, accel, lateral_speed, dt: float, substeps: int,
                    limits: Limits) -> Kinematics:
    """Advance by one control period ``dt`` holding the controls. accel, lateral_speed: like kin.s."""
    accel = jnp.clip(accel, -limits.max_decel, limits.max_accel)
    vd = jnp.clip(lateral_speed, -limits.max_lateral_speed, limits.max_lateral_speed)
    h = dt / substeps

    def sub(carry, _):
        s, v, d = carry
        v_new = jnp.clip(v + accel * h, 0.0, limits.max_speed)
        return (s + 0.5 * (v + v_new) * h, v_new, d + vd * h), None

    (s, v, d), _ = jax.lax.scan(sub, (kin.s, kin.v, kin.d), None, length=substeps)
    return Kinematics(s=s, v=v, d=d, vd=vd)


def idm_accel(v, gap, v_leader, desired_speed, headway_s, min_gap, max_accel, comfort_decel=2.0):
    """Intelligent Driver Model acceleration (Treiber et al. 2000); ``gap`` is bumper to bumper.

    Used for car following so that no vehicle drives into a slower leader; an absent leader
    is expressed by a very large gap.
    """
    dv = v - v_leader
    s_star = min_gap + jnp.maximum(0.0, v * headway_s + v * dv / (2.0 * jnp.sqrt(max_accel * comfort_decel)))
    free = 1.0 - (v / jnp.maximum(desired_speed, 0.1)) ** 4
    return max_accel * (free - (s_star / jnp.maximum(gap, 0.1)) ** 2)


ACC_COOLNESS = 0.99
"""c of the ACC model (Kesting, Treiber & Helbing 2010, their recommended value): how far the
driver trusts that a leader which is not closing in will not brake."""


def acc_accel(v, gap, v_leader, desired_speed, headway_s, min_gap, max_accel, comfort_decel=2.0,
              coolness=ACC_COOLNESS):
    """The ACC model's acceleration (Kesting, Treiber & Helbing 2010, the "enhanced IDM"): the IDM's
    (:func:`idm_accel`), unless the constant-acceleration heuristic finds the situation less
    critical, in which case the two are blended so that the braking stays near ``comfort_decel``.

    The IDM brakes at its full interaction term for any small gap, even behind a vehicle that
    pulls away, so a car that merges a few metres ahead of a driver made it brake at the
    deceleration limit; a human driver (and the ACC model) brakes gently, since the gap is opening.
    The heuristic takes the leader's acceleration as zero (it is not observed): for a leader that
    is not slower, a_CAH = 0; for a slower one, a_CAH = -(v - v_leader)^2 / (2 gap), the
    deceleration that matches its speed within the gap."""
    a_idm = idm_accel(v, gap, v_leader, desired_speed, headway_s, min_gap, max_accel, comfort_decel)
    closing = jnp.maximum(v - v_leader, 0.0)
    a_cah = -closing**2 / (2.0 * jnp.maximum(gap, 0.1))
    blend = (1.0 - coolness) * a_idm + coolness * (a_cah + comfort_decel * jnp.tanh((a_idm - a_cah) / comfort_decel))
    return jnp.where(a_idm >= a_cah, a_idm, blend)
