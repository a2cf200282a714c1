"""Along-road motion of a predicted branch, for tubes in the cruise frame.

``intent.longitudinal = "tube"`` (the tubes' own): a branch cruises at the window's mean speed
along the road axis u and adds its tube's along-road deviation (:mod:`jaxrisk.intent.tubes`,
cruise frame). Both parts are averages over other drivers: the window's mean speed lags behind
a driver who is braking or accelerating now, and the deviation is the mean over DTW-aligned
demonstrations of how they sped up or slowed down for their own traffic.

``"observed_speed"``: a branch keeps its tube's motion across the road and moves along it at
the agent's newest speed, v = u . (x_w - x_{w-1}) / dt (the two-point speed, the stronger
constant-velocity baseline on exact positions). Its along-road spread is learned from the
training drivers: for every window of a demonstration of maneuver M (continued h steps past
its end, as the held-out protocol scores it), the residual r_t = u . (x_{k+t} - x_k) - v t dt,
t = 1..h, and ``along_var[M, t] = mean(r_t^2) + cov_floor``: the second moment about the
prediction, so the Gaussian is calibrated to the predictor's own error, bias included. The
covariance is ``along_var u u^T + lat n n^T``, with lat the tube's displacement variance
across the road (n perpendicular to u) and no cross term (the tubes' along-road spread,
which the cross term came from, is replaced).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .tubes import START_FRAME, TubeLibrary


@struct.dataclass
class SpeedModel:
    """The ``observed_speed`` along-road model.

    Fields:
      along_var: (M, h) float32, m^2: variance of the along-road position t = 1..h steps ahead
                 of a branch of maneuver M (the maneuver of its current state), module docstring.
      windows:   (M,) int32, training windows each row was estimated from.
    """

    along_var: jax.Array
    windows: jax.Array


def _axes(lib: TubeLibrary, dtype):
    if tuple(lib.cruise_axis) == START_FRAME:
        raise ValueError("the observed-speed model needs a library in the cruise frame (a road axis)")
    u = jnp.asarray(lib.cruise_axis, dtype)
    return u, jnp.stack([-u[1], u[0]])


def observed_speed(lib: TubeLibrary, window) -> jax.Array:
    """() the window's newest along-road speed u . (x_w - x_{w-1}) / dt (m/s)."""
    u, _ = _axes(lib, window.dtype)
    return jnp.dot(window[-1] - window[-2], u) / lib.control_period


def along_motion(lib: TubeLibrary, speed, horizon: int) -> jax.Array:
    """(h, 2) u v t dt at t = 1..h: motion at speed v () along the library's cruise axis u
    (zeros in the start frame)."""
    steps = jnp.arange(1, horizon + 1, dtype=speed.dtype) * lib.control_period
    return speed * steps[:, None] * jnp.asarray(lib.cruise_axis, speed.dtype)


def speed_motion(lib: TubeLibrary, window, horizon: int) -> jax.Array:
    """(h, 2) :func:`along_motion` at the :func:`observed_speed`: the along-road motion every
    branch of the agent adds to its lateral displacement."""
    return along_motion(lib, observed_speed(lib, window), horizon)


def speed_futures(lib: TubeLibrary, speed: SpeedModel, disp, cov):
    """The tubes' per-state futures disp (M, L, h, 2), cov (M, L, h, 2, 2) made observed-speed
    ones: the across-road part of the displacement, and the module docstring's covariance."""
    u, n = _axes(lib, disp.dtype)
    h = disp.shape[-2]
    if speed.along_var.shape != (lib.num_maneuvers, h):
        raise ValueError(f"SpeedModel.along_var has shape {speed.along_var.shape}, the prediction "
                         f"needs ({lib.num_maneuvers}, {h}): refit it for this horizon")
    lateral = jnp.einsum("...a,a->...", disp, n)
    lat_var = jnp.einsum("a,...ab,b->...", n, cov, n)
    along = speed.along_var[:, None, :]                                    # (M, 1, h)
    new_cov = (along[..., None, None] * jnp.outer(u, u) + lat_var[..., None, None] * jnp.outer(n, n))
    return lateral[..., None] * n, new_cov


def fit_speed_model(lib: TubeLibrary, obs, future, label, future_mask=None) -> SpeedModel:
    """Residual statistics of the observed speed on training windows (host-side, NumPy).

    obs (N, w, 2) windows, newest last; future (N, h, 2) the positions 1..h steps after each;
    label (N,) maneuver; future_mask (N, h) bool, False where a future step is padding (None:
    all real), as in :class:`jaxrisk.intent.windows.Windows`. Every (maneuver, step) needs an
    observed future."""
    u, _ = (np.asarray(a, np.float64) for a in _axes(lib, jnp.float32))
    obs, future, label = np.asarray(obs, np.float64), np.asarray(future, np.float64), np.asarray(label)
    mask = np.ones(future.shape[:2], bool) if future_mask is None else np.asarray(future_mask, bool)
    newest = obs[:, -1] @ u                                                # (N,)
    v_dt = newest - obs[:, -2] @ u
    t = np.arange(1, future.shape[1] + 1)
    resid = future @ u - newest[:, None] - v_dt[:, None] * t               # (N, h)
    var = np.zeros((lib.num_maneuvers, len(t)))
    for m in range(lib.num_maneuvers):
        sel = mask & (label == m)[:, None]
        count = sel.sum(0)
        if not count.all():
            raise ValueError(f"no training window of maneuver {lib.names[m]!r} with a future "
                             f"{int(np.argmin(count)) + 1} steps ahead to fit its along-road spread")
        var[m] = np.sum(np.where(sel, resid, 0.0) ** 2, 0) / count
    windows = np.array([int((label == m).sum()) for m in range(lib.num_maneuvers)])
    return SpeedModel(along_var=jnp.asarray(var + lib.cov_floor, jnp.float32), windows=jnp.asarray(windows, jnp.int32))


def track_windows(tracks, lengths, window: int, horizon: int):
    """(obs (N, K, w, 2), future (N, K, h, 2), pair (N, K) bool): window k of track n is
    ``tracks[n, k:k + w]`` and its future the next h points, for k < lengths[n] (K the
    longest). tracks (N, w - 1 + T + h, 2) hold w - 1 points before each demonstration's start,
    then the demonstration continued at least h steps past its length (the layout of
    :func:`jaxrisk.world.demos.demonstration_rollouts`)."""
    tracks, lengths = np.asarray(tracks), np.asarray(lengths)
    k = np.arange(int(lengths.max()))
    if tracks.shape[1] < k[-1] + window + horizon:
        raise ValueError(f"tracks of {tracks.shape[1]} points are too short for windows up to k = {k[-1]} "
                         f"with w = {window} and h = {horizon}")
    obs = tracks[:, k[:, None] + np.arange(window)]
    future = tracks[:, (k + window - 1)[:, None] + np.arange(1, horizon + 1)]
    return obs, future, k[None, :] < lengths[:, None]
