"""One agent's perception step, shared by the closed loop, the planning profile, refinement
and the tests: filter (eq. 6) -> optional maneuver override -> hybrid prediction (eqs. 7-8)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct
from jax.scipy.special import logsumexp

from ..config import ScenarioConfig
from ..options import MismatchResponse, Scheme
from . import mismatch as mm
from .filter import IntentModel, filter_step, maneuver_probabilities
from .predict import Branches, FutureTables, future_tables, predict_branches


@dataclass(frozen=True)
class RecognizerSettings:
    """The recognizer's settings, built once from a config (:meth:`from_config`).

    window: w, observation window (control periods); scheme: filter scheme;
    horizon_periods: prediction horizon h (control periods); epsilon: discrete states below
    this probability are pruned; max_branches: S, kept branches per agent; mismatch: the
    model-mismatch response (:class:`jaxrisk.intent.mismatch.MismatchSettings`); dt: control
    period (s), cov_floor: the tubes' covariance floor (m^2), both for the physics branch.
    """

    window: int
    scheme: Scheme
    horizon_periods: int
    epsilon: float
    max_branches: int
    mismatch: mm.MismatchSettings = mm.MismatchSettings(enabled=False)
    dt: float = 0.2
    cov_floor: float = 0.01

    @classmethod
    def from_config(cls, cfg: ScenarioConfig) -> RecognizerSettings:
        i = cfg.intent
        return cls(window=i.window, scheme=i.scheme, horizon_periods=horizon_periods(cfg),
                   epsilon=i.epsilon, max_branches=i.max_branches,
                   mismatch=mm.MismatchSettings.from_config(cfg), dt=cfg.world.control_period_s,
                   cov_floor=i.cov_floor_m2)


def horizon_periods(cfg: ScenarioConfig) -> int:
    """Prediction horizon h in control periods."""
    return int(round(cfg.intent.horizon_s / cfg.world.control_period_s))


@struct.dataclass
class Perception:
    """One agent's step: log_post (M, L) the filter's posterior (the next step's prior),
    branches (the prediction's S branches in index form, :class:`jaxrisk.intent.predict.Branches`:
    ``branches.dense(futures(model, settings))`` is the full prediction; for a flagged agent,
    after the mismatch response), maneuver_probs
    (M,) the recognized (or the baseline's fixed) maneuver distribution before any mismatch
    response, fallback () bool (the filter fell back
    to its prior), mismatch_score () (nats, :func:`jaxrisk.intent.mismatch.mismatch_score`),
    support_score () (m, the kinematic-support distance; 0 without that test,
    :func:`jaxrisk.intent.mismatch.window_scores`),
    flagged () bool (the agent is treated as unexplained this step), hold () int32 (the
    mismatch hold counter: pass it to the next step)."""

    log_post: jax.Array
    branches: Branches
    maneuver_probs: jax.Array
    fallback: jax.Array
    mismatch_score: jax.Array
    support_score: jax.Array
    flagged: jax.Array
    hold: jax.Array


@functools.partial(jax.jit, static_argnums=1)
def futures(model: IntentModel, settings: RecognizerSettings) -> FutureTables:
    """The tables every agent's :attr:`Perception.branches` index (observation-independent;
    jitted, and inlined where it is called inside a jitted step)."""
    return future_tables(model, settings.horizon_periods)


def fixed_maneuver_posterior(log_post, mask, target):
    """Replace the maneuver marginal of log_post (M, L) by ``target`` (M,), keeping each
    maneuver's clock distribution; a maneuver with no finite state gets uniform clocks."""
    row = logsumexp(log_post, axis=1, keepdims=True)
    uniform = jnp.where(mask, -jnp.log(jnp.sum(mask, axis=1, keepdims=True)), -jnp.inf)
    cond = jnp.where(jnp.isfinite(row), log_post - row, uniform)
    return cond + jnp.log(target)[:, None]


def perceive(model: IntentModel, settings: RecognizerSettings, log_prior, window,
             fixed=False, target=None, hold=None, traffic=None) -> Perception:
    """Filter ``window`` (w, 2) from ``log_prior`` (M, L), score it for model mismatch, then
    predict. Where ``fixed`` (a bool, may be traced) the maneuver marginal is replaced by
    ``target`` (M,) before predicting (the Conservative / Risky baselines, the oracle);
    ``target=None``: never. ``hold`` () int32: the previous step's ``Perception.hold`` (None:
    0). ``traffic``: the other vehicles (:class:`jaxrisk.intent.longitudinal.Traffic`; the
    ``traffic`` along-road model reads them). A flagged agent (a score above its threshold in
    ``model.mismatch``, or within the hold) gets
    ``settings.mismatch.response`` (:mod:`jaxrisk.intent.mismatch`); with the mismatch
    disabled or no calibration in ``model`` nothing is flagged and the prediction is the tubes'."""
    ms = settings.mismatch
    window = jnp.asarray(window, model.lib.mean.dtype)
    fr = filter_step(model, log_prior, window, settings.scheme)
    hold = jnp.zeros((), jnp.int32) if hold is None else jnp.asarray(hold, jnp.int32)
    if model.mismatch is not None:
        score, support, raw = mm.window_scores(model, window)
    else:
        score, support, raw = mm.mismatch_score(model, window), jnp.zeros(()), jnp.zeros((), bool)
    if ms.enabled and model.mismatch is not None:
        flagged, hold = mm.update_flag(raw, hold, ms.hold_steps)
    else:
        flagged, hold = jnp.zeros((), bool), jnp.zeros((), jnp.int32)
    respond = ms.enabled and model.mismatch is not None and ms.response != MismatchResponse.NONE
    used = fr.log_post
    if target is not None:
        used = jnp.where(fixed, fixed_maneuver_posterior(fr.log_post, model.lib.mask, target), used)
    probs = maneuver_probabilities(used)
    if respond and ms.response == MismatchResponse.UNIFORM:
        num_m = model.lib.num_maneuvers
        uniform = fixed_maneuver_posterior(used, model.lib.mask, jnp.full((num_m,), 1.0 / num_m))
        used = jnp.where(flagged, uniform, used)
    pred = predict_branches(model, used, window, settings.horizon_periods, settings.epsilon, settings.max_branches,
                            traffic)
    if respond and ms.response == MismatchResponse.PHYSICS:
        pred = mm.select(flagged, mm.add_physics_branch(pred, futures(model, settings), window, ms.physics_weight,
                                                        settings.dt, settings.cov_floor, ms.physics_accel_std_mps2,
                                                        ms.physics_lateral_std_mps), pred)
    elif respond and ms.response == MismatchResponse.WIDEN:
        pred = mm.select(flagged, mm.widen(pred, ms.widen_factor), pred)
    return Perception(log_post=fr.log_post, branches=pred, maneuver_probs=probs, fallback=fr.fallback,
                      mismatch_score=score, support_score=support, flagged=flagged, hold=hold)
