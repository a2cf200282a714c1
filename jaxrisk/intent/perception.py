"""One agent's perception step, shared by the closed loop, the planning profile, refinement
and the tests: filter (eq. 6) -> optional maneuver override -> hybrid prediction (eqs. 7-8)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from ..config import ScenarioConfig
from ..options import Scheme
from .filter import IntentModel, filter_step, maneuver_probabilities
from .predict import Prediction, predict


@dataclass(frozen=True)
class RecognizerSettings:
    """The recognizer's settings, built once from a config (:meth:`from_config`).

    window: w, observation window (control periods); scheme: filter scheme;
    horizon_periods: prediction horizon h (control periods); epsilon: discrete states below
    this probability are pruned; max_branches: S, kept branches per agent.
    """

    window: int
    scheme: Scheme
    horizon_periods: int
    epsilon: float
    max_branches: int

    @classmethod
    def from_config(cls, cfg: ScenarioConfig) -> RecognizerSettings:
        i = cfg.intent
        return cls(window=i.window, scheme=i.scheme, horizon_periods=horizon_periods(cfg),
                   epsilon=i.epsilon, max_branches=i.max_branches)


def horizon_periods(cfg: ScenarioConfig) -> int:
    """Prediction horizon h in control periods."""
    return int(round(cfg.intent.horizon_s / cfg.world.control_period_s))


class Perception(NamedTuple):
    """One agent's step: log_post (M, L) the filter's posterior (the next step's prior),
    prediction (S branches), maneuver_probs (M,) of the distribution the prediction used,
    fallback () bool (the filter fell back to its prior)."""

    log_post: jax.Array
    prediction: Prediction
    maneuver_probs: jax.Array
    fallback: jax.Array


def fixed_maneuver_posterior(log_post, mask, target):
    """Replace the maneuver marginal of log_post (M, L) by ``target`` (M,), keeping each
    maneuver's clock distribution; a maneuver with no finite state gets uniform clocks."""
    row = logsumexp(log_post, axis=1, keepdims=True)
    uniform = jnp.where(mask, -jnp.log(jnp.sum(mask, axis=1, keepdims=True)), -jnp.inf)
    cond = jnp.where(jnp.isfinite(row), log_post - row, uniform)
    return cond + jnp.log(target)[:, None]


def perceive(model: IntentModel, settings: RecognizerSettings, log_prior, window,
             fixed=False, target=None) -> Perception:
    """Filter ``window`` (w, 2) from ``log_prior`` (M, L), then predict. Where ``fixed`` (a
    bool, may be traced) the maneuver marginal is replaced by ``target`` (M,) before
    predicting (the Conservative / Risky baselines, the oracle); ``target=None``: never."""
    fr = filter_step(model, log_prior, window, settings.scheme)
    used = fr.log_post
    if target is not None:
        used = jnp.where(fixed, fixed_maneuver_posterior(fr.log_post, model.lib.mask, target), used)
    pred = predict(model, used, window, settings.horizon_periods, settings.epsilon, settings.max_branches)
    return Perception(fr.log_post, pred, maneuver_probabilities(used), fr.fallback)
