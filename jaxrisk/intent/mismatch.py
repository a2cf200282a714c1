"""Model mismatch: does the tube library explain what an agent is doing, and what to predict
when it does not (README, *Model mismatch*).

Signal. The mismatch score of a window (w, 2) is the negative log-likelihood of the window
under its best-explaining discrete state,

    score(window) = - max_{M, i usable} log p(window | M, i)        (nats; eq. 5, the filter's
                                                                      own likelihood and frame)

i.e. how well the single most plausible (maneuver, clock) of the library explains the last
w observed positions (the same ``window_loglik`` the filter uses; a window with NaN/inf
scores +inf). It is computed inside :func:`jaxrisk.intent.perception.perceive`, in the same
jitted call as the filter and the prediction.

Calibration (:func:`calibrate`). The score is compared with its distribution on nominal
drivers: ``calibration_per_maneuver`` fresh world rollouts per maneuver of the config the
tubes were fitted on, drawn with ``mismatch.calibration_seed`` (not the demonstrations'
seed, so the scores are out-of-sample like a new driver's, and not the held-out seed, so the
held-out drivers measure the false-alarm rate independently), each scored at every control
period a closed loop observes it: from t = 0 (the window is then the world's constant-
velocity history) to h steps past the end of its demonstration. The threshold is the
split-conformal quantile: the ceil((n + 1)(1 - alpha))-th smallest of the n calibration
scores, so a window exchangeable with the calibration windows exceeds it with probability
at most ``alpha = mismatch.false_alarm_rate``. A window above the threshold is *flagged*.

Kinematic support (``mismatch.kinematic_support``; on in the left-turn configs). The window
likelihood compares shapes of motion only (the recognizer shifts every window onto the tube),
and DTW-aligned clocks are not time-consistent, so the tubes' displacement covariances are
wide: a window of constant speed at 9 m/s is explained well by a braking tube's clocks where
the mean speed passes 9 m/s, although no demonstration driver ever cruised at that speed at
that place. The second signal asks exactly that. A window's kinematic features are

    f(window) = (v T, a T^2 / 2, x, y)          (metres; :func:`kinematic_features`)

with v and a the speed and acceleration at the newest point of a least-squares quadratic fit
of the along-track positions (the track direction u = unit(o_{w-1} - o_0)), T the prediction
horizon (s) and (x, y) the newest position in the world frame: each entry is the metres of
position error at the horizon (or now, for the place) that a difference in it would make.
The support score is the Euclidean distance from f to the nearest feature vector of the
demonstration drivers' windows (``experiment.demo_seed``, the rollouts the tubes are fitted
on, every window a closed loop would see), thresholded at its own split-conformal quantile on the calibration
rollouts. With both signals each threshold is taken at alpha / 2 (Bonferroni), so a nominal
window is flagged by either with probability at most alpha. The place makes this a property
of a scenario's map: it is meant for worlds whose maneuvers happen at a fixed place (an
intersection's stop line), not for a straight road where a lane change may happen anywhere.

Hold. An agent stays flagged for ``hold_steps`` control periods after its last flagged
window (a driver once seen outside the model is not trusted again on one good window).

Responses (``mismatch.response``, :func:`respond`) for a flagged agent:

* ``physics`` (default): the tube prediction keeps its S - 1 most likely branches, scaled by
  (1 - q), and the last branch slot becomes a constant-velocity branch of mass
  q = ``physics_weight``: mean x_now + v t from the newest observed velocity
  v = (x_now - x_prev) / dt, covariance along the direction of motion
  sigma0^2 + (a t^2 / 2)^2 (a = ``physics_accel_std_mps2``: an unknown constant acceleration)
  and across it sigma0^2 + (l t)^2 (l = ``physics_lateral_std_mps``), sigma0^2 the tubes'
  covariance floor. Below 0.5 m/s the direction is that of the most likely tube branch's
  motion over the horizon, or, if that is below 0.5 m too, the along-track spread in every
  direction. The dropped S-th branch's mass joins ``pruned_mass`` (the planner counts it as
  failure). The branch's maneuver labels are the most likely tube branch's.
* ``widen``: every branch's Cholesky factor times ``widen_factor`` (covariances times its square).
* ``uniform``: the maneuver marginal is replaced by uniform before predicting (clocks kept),
  the Conservative baseline's belief for that agent.
* ``none``: flag only; the prediction is the tubes'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..config import ScenarioConfig
from ..options import MismatchResponse
from .likelihood import window_is_finite, window_loglik
from .predict import Branches, FutureTables, _chol_2x2, state_rows
from .tubes import cruise_frame

MIN_SPEED = 0.5
"""m/s (and m over the horizon): below this the physics branch takes its direction from the tubes."""


@struct.dataclass
class MismatchCalibration:
    """The fitted part of the mismatch signal (a pytree; ``IntentModel.mismatch``).

    Fields (all arrays):
      threshold:       () float32, score above which a window is flagged (nats).
      false_alarm_rate: () float32, the alpha of the whole signal (both tests together).
      windows:         () int32, number of calibration windows n.
      support:         (K, 4) float32 kinematic features of the demonstration windows
                       (module docstring), or None: no kinematic-support test.
      support_threshold: () float32, support score (m) above which a window is flagged, or None.
      horizon_s:       () float32, the T of the features, or None.
    """

    threshold: jax.Array
    false_alarm_rate: jax.Array
    windows: jax.Array
    support: jax.Array | None = None
    support_threshold: jax.Array | None = None
    horizon_s: jax.Array | None = None


@dataclass(frozen=True)
class MismatchSettings:
    """The static part (from ``[mismatch]``): response kind, hold, physics-branch and widening
    parameters (module docstring). ``enabled`` False: no score is thresholded, nothing flagged."""

    enabled: bool = True
    response: MismatchResponse = MismatchResponse.PHYSICS
    hold_steps: int = 5
    physics_weight: float = 0.5
    physics_accel_std_mps2: float = 1.0
    physics_lateral_std_mps: float = 0.3
    widen_factor: float = 3.0

    @classmethod
    def from_config(cls, cfg: ScenarioConfig) -> MismatchSettings:
        m = cfg.mismatch
        return cls(enabled=m.enabled, response=m.response,
                   hold_steps=int(round(m.hold_s / cfg.world.control_period_s)),
                   physics_weight=m.physics_weight, physics_accel_std_mps2=m.physics_accel_std_mps2,
                   physics_lateral_std_mps=m.physics_lateral_std_mps, widen_factor=m.widen_factor)


def mismatch_score(model, window) -> jax.Array:
    """() float32 score of one window (w, 2) in world coordinates (module docstring)."""
    window = jnp.asarray(window, model.lib.mean.dtype)
    framed = cruise_frame(model.lib, window)[0]
    ll = window_loglik(model.window, framed)
    best = jnp.max(jnp.where(jnp.isfinite(ll), ll, -jnp.inf))
    return jnp.where(window_is_finite(window) & jnp.isfinite(best), -best, jnp.inf)


def kinematic_features(window, dt: float, horizon_s) -> jax.Array:
    """(4,) features (v T, a T^2 / 2, x, y) of a window (w, 2) in world coordinates (module
    docstring); a window that does not move has u = (1, 0) and v = a = 0."""
    window = jnp.asarray(window)
    w = window.shape[0]
    d = window[-1] - window[0]
    norm = jnp.linalg.norm(d)
    u = jnp.where(norm > 1e-6, d / jnp.maximum(norm, 1e-6), jnp.array([1.0, 0.0], window.dtype))
    along = (window - window[-1]) @ u
    t = (jnp.arange(w, dtype=window.dtype) - (w - 1)) * dt
    design = jnp.stack([jnp.ones_like(t), t, 0.5 * t**2], 1)
    coef = jnp.linalg.pinv(design) @ along
    horizon_s = jnp.asarray(horizon_s, window.dtype)
    return jnp.stack([coef[1] * horizon_s, 0.5 * coef[2] * horizon_s**2, window[-1, 0], window[-1, 1]])


def support_score(support, features) -> jax.Array:
    """() distance (m) from ``features`` (4,) to the nearest row of ``support`` (K, 4).

    Expanded as |s|^2 - 2 s.f + |f|^2 so that a batch of windows is one matrix product, not a
    (batch, K, 4) difference array; float32 cancellation costs at most a few cm here (features
    of tens of metres), far below the metre-scale thresholds."""
    sq = jnp.sum(support**2, axis=-1) - 2.0 * (support @ features) + jnp.sum(features**2)
    return jnp.sqrt(jnp.maximum(jnp.min(sq), 0.0))


def window_scores(model, window):
    """(likelihood score (), support score () or +inf on a non-finite window, 0 without a support
    test, window above a threshold ()) for one window (w, 2); ``model.mismatch`` must be set."""
    cal = model.mismatch
    score = mismatch_score(model, window)
    raw = score > cal.threshold
    if cal.support is None:
        return score, jnp.zeros((), score.dtype), raw
    window = jnp.asarray(window, model.lib.mean.dtype)
    feats = kinematic_features(jnp.where(jnp.isfinite(window), window, 0.0), model.lib.control_period, cal.horizon_s)
    support = jnp.where(window_is_finite(window), support_score(cal.support, feats), jnp.inf)
    return score, support, raw | (support > cal.support_threshold)


def update_flag(raw, hold, hold_steps: int):
    """(flagged now (), next hold counter ()): ``raw`` () bool, this window is above a threshold;
    the agent stays flagged ``hold_steps`` control periods after its last flagged window."""
    counter = jnp.where(raw, hold_steps + 1, jnp.maximum(jnp.asarray(hold, jnp.int32) - 1, 0))
    return counter > 0, counter.astype(jnp.int32)


def physics_branch(window, horizon: int, dt: float, cov_floor: float, accel_std: float, lateral_std: float,
                   tube_direction):
    """Constant-velocity mean (h, 2) and Cholesky factors (h, 2, 2) from the newest velocity of
    ``window`` (module docstring); ``tube_direction`` (2,) is used below ``MIN_SPEED``."""
    v = (window[-1] - window[-2]) / dt
    speed = jnp.linalg.norm(v)
    tube_len = jnp.linalg.norm(tube_direction)
    moving = speed > MIN_SPEED
    has_dir = moving | (tube_len > MIN_SPEED)
    u = jnp.where(moving, v / jnp.maximum(speed, 1e-6), tube_direction / jnp.maximum(tube_len, 1e-6))
    u = jnp.where(has_dir, u, jnp.array([1.0, 0.0], window.dtype))
    tau = jnp.arange(1, horizon + 1, dtype=window.dtype) * dt
    along = cov_floor + (0.5 * accel_std * tau**2) ** 2
    across = jnp.where(has_dir, cov_floor + (lateral_std * tau) ** 2, along)
    uu = jnp.outer(u, u)
    cov = along[:, None, None] * uu + across[:, None, None] * (jnp.eye(2, dtype=window.dtype) - uu)
    mean = window[-1] + tau[:, None] * v
    return mean, _chol_2x2(cov)


def add_physics_branch(br: Branches, fut: FutureTables, window, weight: float, dt: float, cov_floor: float,
                       accel_std: float, lateral_std: float) -> Branches:
    """The ``physics`` response: the last branch slot becomes the constant-velocity branch of
    mass ``weight``, the others are scaled by 1 - weight (module docstring). ``fut``: the
    tables ``br`` indexes (the most likely branch's motion gives the direction at low speed)."""
    horizon = br.cruise.shape[-2]
    slots = jnp.arange(br.state.shape[0])
    last = slots == slots.size - 1
    # Selections and sums over the slots rather than slices: a slice of lax.top_k's output
    # (br.state[0], br.prob[:-1]) makes XLA's CPU backend lower the top-k as a full sort of every
    # state, which made the lane change's perceive step 5x slower. Same values either way.
    best = jnp.sum(jnp.where(slots == 0, br.state, 0))
    # The most likely branch's last dense mean minus the current position, summed in the order
    # ``Branches.dense`` sums it, so the direction is bit for bit the dense prediction's.
    direction = br.position + (state_rows(fut.disp, best)[-1] + br.motion(best, fut)[-1]) - window[-1]
    mean, chol = physics_branch(window, horizon, dt, cov_floor, accel_std, lateral_std, direction)
    keep = 1.0 - weight
    dropped = jnp.sum(jnp.where(last, br.prob, 0.0))
    prob = jnp.where(last, jnp.asarray(weight, br.prob.dtype), keep * br.prob)
    return br.replace(prob=prob, state=jnp.where(last, best, br.state), valid=br.valid | last,
                      pruned_mass=keep * (br.pruned_mass + dropped), extra=jnp.ones((), bool),
                      extra_mean=mean, extra_chol=chol)


def widen(br: Branches, factor: float) -> Branches:
    """The ``widen`` response: every Cholesky factor times ``factor``."""
    return br.replace(scale=br.scale * factor)


def select(flag, a: Branches, b: Branches) -> Branches:
    """``a`` where ``flag`` (a traced bool), else ``b``."""
    return jax.tree.map(lambda x, y: jnp.where(flag, x, y), a, b)


# --- calibration (host side) -------------------------------------------------------------------


def track_windows_apply(fn, w: int, tracks, lengths, extra_steps: int):
    """``fn`` (a jittable function of one window (w, 2) returning a pytree of arrays) on every
    window a closed loop sees along tracks (N, w - 1 + T, 2) (the layout of
    :func:`jaxrisk.world.demos.demonstration_rollouts`): (outputs with leading (N, J), valid
    (N, J): step j < length + extra_steps)."""
    tracks = np.asarray(tracks, np.float32)
    steps = tracks.shape[1] - w + 1
    idx = np.arange(steps)[:, None] + np.arange(w)[None, :]
    run = jax.jit(jax.vmap(jax.vmap(fn)))
    parts = [jax.tree.map(np.asarray, run(jnp.asarray(tracks[k:k + 64][:, idx])))
             for k in range(0, len(tracks), 64)]
    out = jax.tree.map(lambda *p: np.concatenate(p), *parts)
    valid = np.arange(steps)[None, :] < (np.asarray(lengths)[:, None] + extra_steps)
    return out, valid


def track_scores(model, tracks, lengths, extra_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Likelihood scores (N, J) of every window a closed loop sees along tracks, and valid
    (N, J) (:func:`track_windows_apply`)."""
    return track_windows_apply(lambda win: mismatch_score(model, win), model.window.window, tracks, lengths,
                               extra_steps)


def track_flags(model, tracks, lengths, extra_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Raw flags (N, J) bool of every window a closed loop sees along tracks (either test above
    its threshold, :func:`window_scores`), and valid (N, J)."""
    raw, valid = track_windows_apply(lambda win: window_scores(model, win)[2], model.window.window, tracks,
                                     lengths, extra_steps)
    return raw & valid, valid


def conformal_threshold(scores: np.ndarray, alpha: float) -> float:
    """The ceil((n + 1)(1 - alpha))-th smallest score (+inf if that exceeds n)."""
    s = np.sort(np.asarray(scores, np.float64).ravel())
    k = math.ceil((s.size + 1) * (1.0 - alpha))
    return float("inf") if k > s.size else float(s[k - 1])


def held_flags(raw: np.ndarray, valid: np.ndarray, hold_steps: int) -> np.ndarray:
    """Host-side replay of :func:`update_flag` along each track: raw (N, J) bool -> (N, J) bool."""
    out = np.zeros_like(raw)
    counter = np.zeros(raw.shape[0], np.int64)
    for j in range(raw.shape[1]):
        counter = np.where(raw[:, j], hold_steps + 1, np.maximum(counter - 1, 0))
        out[:, j] = counter > 0
    return out & valid
