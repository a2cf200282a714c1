"""Along-road motion of a predicted branch: its speed (cruise frame) or its pace along the tube
(start frame).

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

``"fitted_linear"``: as ``"observed_speed"``, plus the part of the along-road motion that the
window's own speed changes predict. With e_j = u . (x_j - x_w) + v dt (w - j), j = 1..w - 2,
the window's deviation from a line at its newest speed (zero for a driver at constant speed),
a branch moves along the road by v t dt + sum_j gain[j, t] e_j, t = 1..h: a linear predictor of
the window (so differentiable, and constant velocity when gain = 0) whose gain is fitted by
least squares on the training windows' residuals r_t above, pooled over maneuvers because the
motion is the agent's, shared by all its branches. Its spread is ``along_var`` of the residuals
that remain (the same second moment). What it reads is how the speed has been changing: the
simulated drivers' actuation noise (smooth, periods of 4-31 s) and a braking driver's
deceleration persist over the horizon, which the newest speed alone ignores.

``"traffic"``: as ``"fitted_linear"``, plus what the traffic ahead does to the agent: per
maneuver M the branch follows, with the Intelligent Driver Model's interaction term (Treiber et
al. 2000), the most constraining of the other vehicles whose centre is ahead of it at that moment
and in its lane (within half a lane width of the agent's lateral offset) or, once the window shows
the move toward it (``CarFollowing.move_gate``), in the lane M enters (that offset plus the lateral
displacement of M's tube, ``CarFollowing.lane_offset``). The other vehicles keep their observed
state: position and newest along-road speed (the ego and the other agents alike; a vehicle that
is behind now and overtakes becomes a leader once its centre is ahead). The law's free-road speed
is the one that balances it now: with q = (s*/s)^2 the interaction term at t = 0, the acceleration
is A [1 - (1 - min(q_0, 1)) (v / v_obs)^4 - q(t)], zero at t = 0 while q_0 <= 1, so the law adds
what the traffic's evolution does from here (a gap closing on a slower leader, a vehicle that
overtakes into the lane ahead), while the window's own speed changes stay the linear gain's. With
no vehicle ahead it adds exactly zero: the prediction is ``"fitted_linear"``'s. It is integrated in
the frame of the observed-speed line (the state is the position and speed offsets from it), with
``CarFollowing.substeps`` semi-implicit steps per control period and the world's deceleration
limit. Its four parameters (A, the comfortable deceleration b, the time headway T, the minimum gap
s0) are fitted with optax on the training drivers' along-road residuals, alternately with the
linear gain (:func:`fit_traffic_model`); the spread is the residuals' second moment as above. The
motion is per maneuver, (M, h, 2): every branch of maneuver M moves with M's row.

``"observed_pace"`` (start frame: the left turn, whose maneuvers are speed profiles, so the
tube's along-track motion cannot simply be replaced by a constant speed). A tube clock is one
control period of the DTW reference driver, and DTW aligns every demonstration onto that
clock, so a branch that advances one clock per step moves at the reference's pace, and the
tube's displacement covariance has the drivers' differences in pace aligned away: a driver
14 m/s fast is predicted at the reference's 12 m/s with a spread of under a metre. Here a
branch at clock i runs along its tube at the rate

    rho = v_obs / v_tube[M, i]      (v_obs: the window's mean speed, |x_w - x_1| / ((w - 1) dt);
                                     v_tube: the tube mean's over the same span ending at i)

clocks per control period, i.e. position mu[i + rho t] - mu[i] (linear interpolation between
clocks, also of the displacement covariance, which keeps it positive definite), and keeps
that rate through its successor tubes. The rate is 1 where either speed is below
``MIN_PACE_SPEED`` (a stopped driver has no pace to read), and for every branch of a maneuver
whose tube stops (its mean moves less than ``MIN_PACE_SPEED`` between two clocks somewhere:
the left turn's ``slow_down``): such a profile is set by a place (the stop line), a
deceleration and a time (the dwell), none of which scales with the driver's cruising pace
(paced anyway, ``slow_down``'s held-out FDE rose from 7.86 to 8.26 m while ``forward``'s fell
from 8.00 to 7.13 m). The futures stay observation-
independent tables (the index-form prediction, :class:`jaxrisk.intent.predict.Branches`): they
are rolled out for a geometric grid of rates ``PACE_STEP**k``, |k| <= K, from 1/2 to 2, and a
branch takes the nearest (at most 1 % off in rate: 0.7 m after 4.8 s at 14 m/s). The tube
path, the maneuver recognition and the covariance's shape are the tubes'.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from .speed_model import FOLLOW_PARAMS, CarFollowing, SpeedModel, Traffic, speed_arrays, speed_from_arrays, speed_kind
from .tubes import START_FRAME, TubeLibrary, road_axes

ALONG_ROAD = "the observed-speed model"   # what needs the road axes, in their error

__all__ = ["FOLLOW_PARAMS", "CarFollowing", "SpeedModel", "Traffic", "speed_arrays", "speed_from_arrays", "speed_kind"]


def traffic_from_windows(lib: TubeLibrary, windows, valid) -> Traffic:
    """:class:`Traffic` of the other vehicles' windows (K, w >= 2, 2), newest last; valid (K,)."""
    windows = jnp.asarray(windows, lib.mean.dtype)
    u, _ = road_axes(lib, windows.dtype, ALONG_ROAD)
    return Traffic(position=windows[:, -1], speed=(windows[:, -1] - windows[:, -2]) @ u / lib.control_period,
                   valid=jnp.asarray(valid, bool))


def car_following(lib: TubeLibrary, lane_width: float, vehicle_length: float, max_decel: float, *,
                  accel=1.5, decel=2.0, headway=1.5, min_gap=2.0, substeps: int = 4) -> CarFollowing:
    """A law for ``lib``'s maneuvers, its lanes from the tubes (:attr:`CarFollowing.lane_offset`),
    at the given parameters (defaults: Treiber et al.'s typical values, the fit's start)."""
    u, n = (np.asarray(a, np.float64) for a in road_axes(lib, jnp.float32, ALONG_ROAD))
    mean, last = np.asarray(lib.mean, np.float64), np.asarray(lib.length) - 1
    offset = (mean[np.arange(lib.num_maneuvers), last] - mean[:, 0]) @ n
    f = lambda x: jnp.asarray(x, jnp.float32)
    return CarFollowing(accel=f(accel), decel=f(decel), headway=f(headway), min_gap=f(min_gap),
                        lane_offset=f(offset), half_width=0.5 * float(lane_width),
                        vehicle_length=float(vehicle_length), max_decel=float(max_decel), substeps=int(substeps))


def follow_deviation(lib: TubeLibrary, follow: CarFollowing, window, traffic: Traffic, horizon: int,
                     lane_offset=None) -> jax.Array:
    """(M, h) (or (h,) for one ``lane_offset`` ()) the law's along-road position t = 1..h steps
    ahead minus the observed-speed line's, for the agent's ``window`` (w, 2) among ``traffic``
    (module docstring)."""
    # Every maneuver and every other vehicle is its own scalar, not a row of an (M, K) array:
    # batched, each is then one contiguous (agents,) vector and the integration loop is
    # elementwise. XLA's CPU code for the (agents, M, K) form did not vectorise (3000 agents:
    # 8.5 ms against 1.7 ms; the same formulas, equal to float32 rounding, README).
    u, n = road_axes(lib, window.dtype, ALONG_ROAD)
    x0, y0 = window[-1] @ u, window[-1] @ n
    v0 = observed_speed(lib, window)
    others = range(traffic.position.shape[0])
    ahead = [traffic.position[k] @ u - x0 for k in others]
    yk = [traffic.position[k] @ n for k in others]
    vk = [traffic.speed[k] for k in others]
    f = follow
    root_ab = 2.0 * jnp.sqrt(f.accel * f.decel)
    h = lib.control_period / f.substeps
    zero = jnp.zeros((), window.dtype)

    def interaction(v, gaps, lane):
        """q = (s*/s)^2 of the most constraining vehicle ahead (centre ahead, in a followed lane)."""
        q = zero
        for k in others:
            s_star = f.min_gap + jnp.maximum(0.0, v * f.headway + v * (v - vk[k]) / root_ab)
            q_k = (s_star / jnp.maximum(gaps[k] - f.vehicle_length, 0.1)) ** 2
            q = jnp.maximum(q, jnp.where(lane[k] & (gaps[k] > 0), q_k, 0.0))
        return q

    moved = y0 - window[0] @ n
    offsets = (f.lane_offset.astype(window.dtype) if lane_offset is None
               else jnp.asarray(lane_offset, window.dtype)[None])
    lanes, keeps = [], []
    for m in range(offsets.shape[0]):
        started = moved * jnp.sign(offsets[m]) > f.move_gate
        lane = [traffic.valid[k] & ((jnp.abs(yk[k] - y0) < f.half_width)
                                    | (started & (jnp.abs(yk[k] - (y0 + offsets[m])) < f.half_width)))
                for k in others]
        lanes.append(lane)
        keeps.append(1.0 - jnp.minimum(interaction(v0, ahead, lane), 1.0))
    free_speed = jnp.maximum(v0, 0.1)

    def sub(carry, tau):
        out = []
        for (e, dv), lane, keep in zip(carry, lanes, keeps):   # offsets from the line x0 + v0 tau, speed v0
            v = v0 + dv
            gaps = [ahead[k] + (vk[k] - v0) * tau - e for k in others]
            a = f.accel * (1.0 - keep * (v / free_speed) ** 4 - interaction(v, gaps, lane))
            a = jnp.clip(a, -f.max_decel, f.accel)
            dv_new = jnp.maximum(dv + a * h, -v0)
            out.append((e + 0.5 * (dv + dv_new) * h, dv_new))
        return tuple(out), None

    def period(carry, t):
        taus = (t * f.substeps + jnp.arange(f.substeps, dtype=window.dtype)) * h
        carry, _ = jax.lax.scan(sub, carry, taus)
        return carry, jnp.stack([e for e, _ in carry])

    start = tuple((zero, zero) for _ in lanes)
    deviation = jax.lax.scan(period, start, jnp.arange(horizon, dtype=window.dtype))[1].T   # (M, h)
    return deviation if lane_offset is None else deviation[0]


def observed_speed(lib: TubeLibrary, window) -> jax.Array:
    """() the window's newest along-road speed u . (x_w - x_{w-1}) / dt (m/s)."""
    u, _ = road_axes(lib, window.dtype, ALONG_ROAD)
    return jnp.dot(window[-1] - window[-2], u) / lib.control_period


def along_motion(lib: TubeLibrary, speed, horizon: int) -> jax.Array:
    """(h, 2) u v t dt at t = 1..h: motion at speed v () along the library's cruise axis u
    (zeros in the start frame)."""
    steps = jnp.arange(1, horizon + 1, dtype=speed.dtype) * lib.control_period
    return speed * steps[:, None] * jnp.asarray(lib.cruise_axis, speed.dtype)


def speed_deviations(lib: TubeLibrary, window) -> jax.Array:
    """(w - 2,) e_j = u . (x_j - x_w) + v dt (w - j): the window's along-road deviation from a
    line through its newest point at its newest speed (module docstring)."""
    u, _ = road_axes(lib, window.dtype, ALONG_ROAD)
    return _deviations(window @ u, jnp)


def speed_motion(lib: TubeLibrary, speed: SpeedModel, window, horizon: int, traffic: Traffic | None = None
                 ) -> jax.Array:
    """(h, 2) the along-road motion every branch of the agent adds to its lateral displacement:
    :func:`along_motion` at the :func:`observed_speed`, plus with ``speed.gain`` the fitted
    linear part ``gain^T e`` along the road axis; with ``speed.follow`` (M, h, 2), one row per
    maneuver, plus the car-following law's :func:`follow_deviation` among ``traffic`` (None: no
    other vehicle)."""
    motion = along_motion(lib, observed_speed(lib, window), horizon)
    if speed.gain is None:
        return motion
    check_gain(speed, window.shape[0], horizon)
    u, _ = road_axes(lib, window.dtype, ALONG_ROAD)
    motion = motion + (speed_deviations(lib, window) @ speed.gain)[:, None] * u
    if speed.follow is None:
        return motion
    if traffic is None:
        empty = jnp.zeros((0,), window.dtype)
        traffic = Traffic(position=jnp.zeros((0, 2), window.dtype), speed=empty, valid=jnp.zeros((0,), bool))
    return motion + follow_deviation(lib, speed.follow, window, traffic, horizon)[..., None] * u


def check_gain(speed: SpeedModel, window: int, horizon: int) -> None:
    if speed.gain.shape != (max(window - 2, 0), horizon):
        raise ValueError(f"SpeedModel.gain has shape {speed.gain.shape}, the prediction needs "
                         f"({max(window - 2, 0)}, {horizon}) for {window}-point windows: refit it")


def speed_futures(lib: TubeLibrary, speed: SpeedModel, disp, cov):
    """The tubes' per-state futures disp (M, L, h, 2), cov (M, L, h, 2, 2) made observed-speed
    ones: the across-road part of the displacement, and the module docstring's covariance."""
    u, n = road_axes(lib, disp.dtype, ALONG_ROAD)
    h = disp.shape[-2]
    if speed.along_var.shape != (lib.num_maneuvers, h):
        raise ValueError(f"SpeedModel.along_var has shape {speed.along_var.shape}, the prediction "
                         f"needs ({lib.num_maneuvers}, {h}): refit it for this horizon")
    lateral = jnp.einsum("...a,a->...", disp, n)
    lat_var = jnp.einsum("a,...ab,b->...", n, cov, n)
    along = speed.along_var[:, None, :]                                    # (M, 1, h)
    new_cov = (along[..., None, None] * jnp.outer(u, u) + lat_var[..., None, None] * jnp.outer(n, n))
    return lateral[..., None] * n, new_cov


GAIN_RCOND = 1e-6
"""Relative singular-value cutoff of the gain's least squares."""


def fit_speed_model(lib: TubeLibrary, obs, future, label, future_mask=None, *,
                    fit_gain: bool = False) -> SpeedModel:
    """Residual statistics of the observed speed on training windows (host-side, NumPy), and
    with ``fit_gain`` the ``fitted_linear`` model's gain (module docstring).

    obs (N, w, 2) windows, newest last; future (N, h, 2) the positions 1..h steps after each;
    label (N,) maneuver; future_mask (N, h) bool, False where a future step is padding (None:
    all real), as in :class:`jaxrisk.intent.windows.Windows`. Every (maneuver, step) needs an
    observed future."""
    resid, dev, mask, label = _residuals(lib, obs, future, label, future_mask)
    gain = None
    if fit_gain:
        gain = _gain(dev, resid, mask)
        resid = resid - dev @ gain
    return _speed_model(lib, resid, label, mask, gain)


def _residuals(lib: TubeLibrary, obs, future, label, future_mask):
    """(resid (N, h) the along-road residuals r_t of the newest-speed line, dev (N, w - 2) the
    windows' deviations e_j, mask (N, h), label (N,)), float64 NumPy."""
    u, _ = (np.asarray(a, np.float64) for a in road_axes(lib, jnp.float32, ALONG_ROAD))
    obs, future, label = np.asarray(obs, np.float64), np.asarray(future, np.float64), np.asarray(label)
    mask = np.ones(future.shape[:2], bool) if future_mask is None else np.asarray(future_mask, bool)
    along = obs @ u                                                        # (N, w)
    newest = along[:, -1]
    v_dt = newest - along[:, -2]
    t = np.arange(1, future.shape[1] + 1)
    return future @ u - newest[:, None] - v_dt[:, None] * t, _deviations(along, np), mask, label


def _gain(dev, resid, mask):
    """(w - 2, h) least-squares gain of the deviations for the residuals, step by step."""
    gain = np.zeros((dev.shape[1], resid.shape[1]))
    for step in range(resid.shape[1]):
        rows = mask[:, step]
        # rcond: directions the windows barely span (a fleet at exactly constant speed) get
        # no gain rather than one fitted to rounding.
        gain[:, step] = np.linalg.lstsq(dev[rows], resid[rows, step], rcond=GAIN_RCOND)[0]
    return gain


def _speed_model(lib: TubeLibrary, resid, label, mask, gain, follow=None) -> SpeedModel:
    """The model whose remaining residuals are ``resid`` (N, h): their second moment per
    (maneuver, step) plus the covariance floor."""
    var = np.zeros((lib.num_maneuvers, resid.shape[1]))
    for m in range(lib.num_maneuvers):
        sel = mask & (label == m)[:, None]
        count = sel.sum(0)
        if not count.all():
            raise ValueError(f"no training window of maneuver {lib.names[m]!r} with a future "
                             f"{int(np.argmin(count)) + 1} steps ahead to fit its along-road spread")
        var[m] = np.sum(np.where(sel, resid, 0.0) ** 2, 0) / count
    windows = np.array([int((label == m).sum()) for m in range(lib.num_maneuvers)])
    return SpeedModel(along_var=jnp.asarray(var + lib.cov_floor, jnp.float32), windows=jnp.asarray(windows, jnp.int32),
                      gain=None if gain is None else jnp.asarray(gain, jnp.float32), follow=follow)


FOLLOW_FIT_STEPS = 200
"""Adam steps per fit of the law."""
FOLLOW_FIT_BATCH = 2048
"""Training windows per Adam step (a fresh draw each step, from ``FOLLOW_FIT_KEY``; all of them when
there are fewer): the law has four parameters, and a full batch of the lane change's 19,000 windows
made the fit take about 100 s."""
FOLLOW_FIT_KEY = 0
"""Seed of the mini-batch draws (the same windows give the same fit)."""
FOLLOW_FIT_RATE = 0.05
"""Adam's learning rate on the log parameters (5 % steps)."""
FOLLOW_ALTERNATIONS = 2
"""Rounds of (law given the gain, gain given the law)."""


def fit_traffic_model(lib: TubeLibrary, obs, future, label, traffic: Traffic, follow: CarFollowing,
                      future_mask=None) -> SpeedModel:
    """The ``traffic`` model (module docstring) fitted on training windows: as
    :func:`fit_speed_model` with ``fit_gain``, and ``traffic`` (batched, (N, K) fields) the other
    vehicles at each window's newest point. The law starts at ``follow``'s parameters; each
    round fits it with optax (Adam on mini-batches of ``FOLLOW_FIT_BATCH`` windows) on the
    residuals the gain leaves, each window under its true maneuver's lanes, then refits the gain
    on the residuals the law leaves."""
    resid, dev, mask, label = _residuals(lib, obs, future, label, future_mask)
    n, h = resid.shape
    batch = min(FOLLOW_FIT_BATCH, n)
    obs32 = jnp.asarray(obs, jnp.float32)
    traffic = jax.tree.map(jnp.asarray, traffic)
    offsets = follow.lane_offset[jnp.asarray(label)]
    weight = jnp.asarray(mask, jnp.float32)
    deviation = jax.jit(jax.vmap(lambda f, o, tr, off: follow_deviation(lib, f, o, tr, h, off),
                                 in_axes=(None, 0, 0, 0)))

    def with_params(log_params):
        return follow.replace(**{k: jnp.exp(log_params[i]) for i, k in enumerate(FOLLOW_PARAMS)})

    opt = optax.adam(FOLLOW_FIT_RATE)

    @jax.jit
    def step(log_params, state, target, key):
        rows = jax.random.choice(key, n, (batch,), replace=False)
        pick = lambda x: x[rows]
        w = pick(weight)

        def loss(p):
            law = deviation(with_params(p), pick(obs32), jax.tree.map(pick, traffic), pick(offsets))
            return jnp.sum(w * (pick(target) - law) ** 2) / jnp.maximum(jnp.sum(w), 1.0)

        value, grad = jax.value_and_grad(loss)(log_params)
        updates, state = opt.update(grad, state)
        return optax.apply_updates(log_params, updates), state, value

    gain = _gain(dev, resid, mask)
    key = jax.random.PRNGKey(FOLLOW_FIT_KEY)
    for r in range(FOLLOW_ALTERNATIONS):
        log_params = jnp.log(jnp.stack([getattr(follow, k) for k in FOLLOW_PARAMS]))
        state = opt.init(log_params)
        target = jnp.asarray(resid - dev @ gain, jnp.float32)
        for i in range(FOLLOW_FIT_STEPS):
            log_params, state, _ = step(log_params, state, target, jax.random.fold_in(key, r * FOLLOW_FIT_STEPS + i))
        if not bool(jnp.all(jnp.isfinite(log_params))):
            raise FloatingPointError("the car-following fit diverged (non-finite parameters)")
        follow = with_params(log_params)
        law = np.asarray(deviation(follow, obs32, traffic, offsets), np.float64)
        gain = _gain(dev, resid - law, mask)
    return _speed_model(lib, resid - law - dev @ gain, label, mask, gain, follow)


def _deviations(along, xp):
    """(..., w - 2) :func:`speed_deviations` of along-road positions (..., w); xp: jnp or np."""
    back = xp.arange(along.shape[-1] - 1, 1, -1, dtype=along.dtype)
    return along[..., :-2] - along[..., -1:] + (along[..., -1:] - along[..., -2:-1]) * back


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


def track_scene_windows(scene, lengths, window: int):
    """(windows (N, K, V - 1, 2, 2), valid (N, K, V - 1)) NumPy: the other vehicles' last two
    points at the newest point of every window of :func:`track_windows`, from ``scene`` (a
    :class:`jaxrisk.world.demos.SceneTracks`, laid out like the tracks); each (2, 2) is what
    :func:`traffic_from_windows` reads."""
    pos, lengths = np.asarray(scene.positions), np.asarray(lengths)
    k = np.arange(int(lengths.max())) + window - 1
    windows = np.stack([pos[:, k - 1], pos[:, k]], axis=-2)                # (N, K, V - 1, 2, 2)
    return windows, np.broadcast_to(np.asarray(scene.valid)[:, None], windows.shape[:3])


PACE_STEP = 1.02
"""Ratio of neighbouring rates in the observed-pace grid."""
PACE_MAX = 2.0
"""The grid spans rates 1 / PACE_MAX .. PACE_MAX (clipped beyond)."""
MIN_PACE_SPEED = 1.0
"""m/s: below this (observed or tube speed) a branch keeps the tube's pace (rate 1)."""


@struct.dataclass
class PaceModel:
    """The ``observed_pace`` model (module docstring).

    Fields:
      rates:      (R,) float32, the rate grid PACE_STEP**k, k = -K..K (clocks per control period).
      tube_speed: (M, L) float32, m/s: the tube mean's speed over the window span ending at
                  each clock (min(i, w - 1) clocks back; clock 0 uses clocks 0..1).
      paced:      (M,) bool, the maneuver's tube never stops (module docstring): only its
                  branches take the observed pace.
      window:     static int, w, the span the speeds are taken over.
    """

    rates: jax.Array
    tube_speed: jax.Array
    paced: jax.Array
    window: int = struct.field(pytree_node=False, default=10)


def pace_model(lib: TubeLibrary, window: int) -> PaceModel:
    """The observed-pace tables of ``lib`` for w-point windows (needs no fitting)."""
    if tuple(lib.cruise_axis) != START_FRAME:
        raise ValueError("the observed-pace model is for start-frame tubes; in the cruise frame use observed_speed")
    k = int(round(np.log(PACE_MAX) / np.log(PACE_STEP)))
    rates = PACE_STEP ** np.arange(-k, k + 1, dtype=np.float64)
    mean = np.asarray(lib.mean, np.float64)
    clock = np.arange(lib.max_length)
    span = np.clip(clock, 1, window - 1)
    newest = np.maximum(clock, 1)
    dist = np.linalg.norm(mean[:, newest] - mean[:, newest - span], axis=-1)
    step = np.linalg.norm(np.diff(mean, axis=1), axis=-1) / lib.control_period          # (M, L - 1)
    inside = clock[None, 1:] < np.asarray(lib.length)[:, None]
    paced = np.all(np.where(inside, step >= MIN_PACE_SPEED, True), axis=1)
    return PaceModel(rates=jnp.asarray(rates, jnp.float32),
                     tube_speed=jnp.asarray(dist / (span * lib.control_period), jnp.float32),
                     paced=jnp.asarray(paced), window=int(window))


def pace_bins(pace: PaceModel, lib: TubeLibrary, window, state) -> jax.Array:
    """(S,) int32 rate-grid index of each branch, ``state`` (S,) flat m * L + i, for the agent's
    ``window`` (w, 2) (module docstring)."""
    w = window.shape[0]
    if w != pace.window:
        raise ValueError(f"PaceModel was built for {pace.window}-point windows, got {w}")
    observed = jnp.linalg.norm(window[-1] - window[0]) / ((w - 1) * lib.control_period)
    tube = pace.tube_speed.reshape(-1)[state]
    paced = pace.paced[state // pace.tube_speed.shape[1]]
    moving = paced & (observed >= MIN_PACE_SPEED) & (tube >= MIN_PACE_SPEED)
    rate = jnp.where(moving, observed / jnp.maximum(tube, MIN_PACE_SPEED), 1.0)
    k = (pace.rates.shape[0] - 1) // 2
    step = jnp.log(pace.rates[k + 1] / pace.rates[k])
    return (jnp.clip(jnp.round(jnp.log(rate) / step), -k, k) + k).astype(jnp.int32)
