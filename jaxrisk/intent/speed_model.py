"""The along-road speed models' data (:mod:`jaxrisk.intent.longitudinal` defines what they do): the
fitted model, the other vehicles it reads and its car-following law, and their file form. Apart from
:mod:`jaxrisk.intent.longitudinal` so that a refined tube library (:mod:`jaxrisk.intent.tubes`) can
carry and save one without the tubes depending on the models built on them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class SpeedModel:
    """The ``observed_speed``, ``fitted_linear`` and ``traffic`` along-road models.

    Fields:
      along_var: (M, h) float32, m^2: variance of the along-road position t = 1..h steps ahead
                 of a branch of maneuver M (the maneuver of its current state) (:mod:`jaxrisk.intent.longitudinal`).
      windows:   (M,) int32, training windows each row was estimated from.
      gain:      (w - 2, h) float32, the ``fitted_linear`` model's least-squares gain of the
                 window's deviations e_j (:mod:`jaxrisk.intent.longitudinal`), or None: the newest speed alone
                 (``observed_speed``).
      follow:    the ``traffic`` model's car-following law (:class:`CarFollowing`), or None.
    """

    along_var: jax.Array
    windows: jax.Array
    gain: jax.Array | None = None
    follow: CarFollowing | None = None


@struct.dataclass
class Traffic:
    """The other vehicles around ONE agent now, K slots (padded; batch axes in front with vmap).

    Fields:
      position: (K, 2) float32, newest position (m).
      speed:    (K,) float32, newest along-road speed (m/s, two-point, as :func:`observed_speed`).
      valid:    (K,) bool, False for padding (an inactive vehicle).
    """

    position: jax.Array
    speed: jax.Array
    valid: jax.Array


@struct.dataclass
class CarFollowing:
    """The ``traffic`` model's car-following law (:mod:`jaxrisk.intent.longitudinal`).

    Fields:
      accel:       () float32, A, the law's maximum acceleration (m/s^2).
      decel:       () float32, b, its comfortable deceleration (m/s^2).
      headway:     () float32, T, its time headway (s).
      min_gap:     () float32, s0, its bumper gap at standstill (m).
      lane_offset: (M,) float32, the lateral displacement of maneuver M's tube from its first to its
                   last clock (m): the lane its branches enter (0 for keeping the lane).
      half_width:  static float, a vehicle is in a lane when its centre is within this (m).
      vehicle_length: static float, bumper gap = centre distance minus this (m).
      max_decel:   static float, the law's deceleration is clipped here (m/s^2).
      substeps:    static int, integration steps per control period.
      move_gate:   static float, the agent attends the lane a maneuver enters once its window has
                   moved this far toward it (m; the minimum-jerk move drifts a tenth of a lane,
                   0.35 m, in its first quarter, the lateral actuation noise about 0.09 m over
                   a 10-point window): before, a waiting lane changer does not follow that lane.
    """

    accel: jax.Array
    decel: jax.Array
    headway: jax.Array
    min_gap: jax.Array
    lane_offset: jax.Array
    half_width: float = struct.field(pytree_node=False, default=1.75)
    vehicle_length: float = struct.field(pytree_node=False, default=4.5)
    max_decel: float = struct.field(pytree_node=False, default=7.0)
    substeps: int = struct.field(pytree_node=False, default=4)
    move_gate: float = struct.field(pytree_node=False, default=0.2)


FOLLOW_PARAMS = ("accel", "decel", "headway", "min_gap")
"""The law's fitted parameters, all positive (fitted in log space)."""


def speed_kind(speed: SpeedModel) -> str:
    """The ``intent.longitudinal`` value a speed model implements."""
    return "traffic" if speed.follow is not None else "fitted_linear" if speed.gain is not None else "observed_speed"


_FOLLOW_STATIC = ("half_width", "vehicle_length", "max_decel", "substeps", "move_gate")


def speed_arrays(speed: SpeedModel) -> dict:
    """``speed`` as NumPy arrays under ``along_*`` keys (how a refined library carries it,
    :func:`jaxrisk.intent.tubes.save_library`); :func:`speed_from_arrays` reads them back."""
    out = {"along_kind": np.array(speed_kind(speed)), "along_var": np.asarray(speed.along_var, np.float32),
           "along_windows": np.asarray(speed.windows, np.int32)}
    if speed.gain is not None:
        out["along_gain"] = np.asarray(speed.gain, np.float32)
    if speed.follow is not None:
        f = speed.follow
        out["along_follow"] = np.array([float(getattr(f, k)) for k in FOLLOW_PARAMS], np.float32)
        out["along_lane_offset"] = np.asarray(f.lane_offset, np.float32)
        out["along_follow_static"] = np.array([float(getattr(f, k)) for k in _FOLLOW_STATIC], np.float64)
    return out


def speed_from_arrays(data) -> SpeedModel:
    """The :class:`SpeedModel` of :func:`speed_arrays`' keys in ``data`` (a mapping)."""
    f32 = lambda k: jnp.asarray(data[k], jnp.float32)
    follow = None
    if "along_follow" in data:
        params = dict(zip(FOLLOW_PARAMS, f32("along_follow")))
        static = dict(zip(_FOLLOW_STATIC, (float(x) for x in data["along_follow_static"])))
        static["substeps"] = int(static["substeps"])
        follow = CarFollowing(lane_offset=f32("along_lane_offset"), **params, **static)
    speed = SpeedModel(along_var=f32("along_var"), windows=jnp.asarray(data["along_windows"], jnp.int32),
                       gain=f32("along_gain") if "along_gain" in data else None, follow=follow)
    if str(data.get("along_kind", speed_kind(speed))) != speed_kind(speed):
        raise ValueError(f"along_kind {str(data['along_kind'])!r} does not match the stored arrays "
                         f"({speed_kind(speed)!r})")
    return speed
