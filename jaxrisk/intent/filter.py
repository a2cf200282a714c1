"""Bayesian mode filter (paper eq. 6) over the discrete states (maneuver M, clock i) of one agent.

PHA discrete transitions, one per control period (:func:`propagate`):

* the clock advances by one: (M, i) -> (M, i + 1) while i < length[M] - 1;
* at the tube end e = length[M] - 1, ``successor[M] = S >= 0`` moves the agent to (S, 1).
  Clock 1, not 0: every tube is start-relative, so (S, 0) is the very position where M
  ended, and one control period later the agent is one clock into S. A maneuver that is
  its own successor therefore restarts (repeats its motion from where it ended; right for
  cruising). ``successor[M] = -1`` holds the last clock instead: (M, e) -> (M, e), the
  agent stays where the tube ends (right for a maneuver that ends at rest);
* with probability ``switch_prob`` per step the driver abandons M for one of the other
  maneuvers (uniformly) and starts it where it is, i.e. at clock 1 of the new tube.

Schemes (:func:`filter_step`, ``scheme=``):

* ``"window"`` (default): uniform prior over valid states times the eq.-5 likelihood of the
  w-point window, exactly eq. 6; every observation is counted once per posterior.
* ``"recursive"``: propagated previous posterior times the eq.-5 likelihood of the newest
  *pair* of points (a 2-point window: the newest point alone carries no information, it is
  shifted onto the mean by construction). Each one-step displacement is counted once.
* ``"paper"``: propagated previous posterior times the full w-point likelihood. Each
  observation is counted up to w times (over-confident); kept for comparison.

Normalisation is by logsumexp. Fallback: when the update has no finite normaliser (the
window holds NaN/inf, or every state has -inf / NaN log-probability) the posterior is the
normalised prior ("window": uniform over valid states; "recursive"/"paper": the propagated
prior, or uniform if that is degenerate too), and ``fallback`` is True. An observation far
from every tube is not an error in log space: it gives a finite but very low
``log_evidence``, which callers can threshold.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.scipy.special import logsumexp

from ..options import Scheme, values
from .likelihood import LikelihoodTables, likelihood_tables, window_is_finite, window_loglik
from .tubes import TubeLibrary, cruise_frame

SCHEMES = values(Scheme)
HOLD = -1


@struct.dataclass
class Transitions:
    """PHA discrete transitions (module docstring).

    Fields:
      successor:   (M,) int32, maneuver entered at the end of each tube, or -1 to hold.
      switch_prob: () float32, per-step probability of switching to another maneuver.
    """

    successor: jax.Array
    switch_prob: jax.Array


@struct.dataclass
class IntentModel:
    """Everything the recognizer needs for one scenario (a pytree; share it across agents).

    Fields:
      lib:    TubeLibrary.
      window: LikelihoodTables for w-point windows (schemes "window" and "paper").
      pair:   LikelihoodTables for 2-point windows (scheme "recursive").
      trans:  Transitions.
      mismatch: a ``jaxrisk.intent.mismatch.MismatchCalibration`` (the threshold of the
              model-mismatch signal), or None: nothing is flagged
              (:func:`jaxrisk.intent.from_config.intent_model` attaches it).
      speed:  a ``jaxrisk.intent.longitudinal.SpeedModel``: branches move along the road at
              the agent's observed speed (``intent.longitudinal = "observed_speed"``), or None:
              at the tubes' (:mod:`jaxrisk.intent.longitudinal`).
      pace:   a ``jaxrisk.intent.longitudinal.PaceModel``: start-frame branches run along
              their tubes at the agent's observed pace (``intent.longitudinal =
              "observed_pace"``), or None: one clock per control period.
    """

    lib: TubeLibrary
    window: LikelihoodTables
    pair: LikelihoodTables
    trans: Transitions
    mismatch: object = None
    speed: object = None
    pace: object = None


@struct.dataclass
class FilterResult:
    """One filter update for one agent.

    Fields:
      log_post:     (M, L) float32, normalised log posterior; -inf on padded clocks.
      log_evidence: () float32, log normaliser (log marginal likelihood); -inf on fallback.
      fallback:     () bool, True when the posterior is the documented fallback.
    """

    log_post: jax.Array
    log_evidence: jax.Array
    fallback: jax.Array


def make_transitions(lib: TubeLibrary,
                     successors: Sequence[int | str] | Mapping[str, str] | None = None,
                     switch_prob: float = 0.0) -> Transitions:
    """Host-side builder. ``successors``: None (every maneuver its own successor), one entry
    per maneuver (an index, a name, or ``"hold"`` / -1), or a mapping name -> name/"hold"
    (unlisted maneuvers are their own successors)."""
    names = lib.names
    if successors is None:
        successors = list(names)
    elif isinstance(successors, Mapping):
        unknown = [k for k in successors if k not in names]
        if unknown:
            raise ValueError(f"unknown maneuvers {unknown} in successors; known: {names}")
        successors = [successors.get(n, n) for n in names]
    if len(successors) != len(names):
        raise ValueError(f"successors has {len(successors)} entries for {len(names)} maneuvers")
    out = []
    for name, s in zip(names, successors):
        if isinstance(s, str):
            if s == "hold":
                out.append(HOLD)
            elif s in names:
                out.append(names.index(s))
            else:
                raise ValueError(f"successor {s!r} of {name!r} is not a maneuver or 'hold'")
        elif s == HOLD or 0 <= int(s) < len(names):
            out.append(int(s))
        else:
            raise ValueError(f"successor {s} of {name!r} is not in -1..{len(names) - 1}")
    if not 0.0 <= switch_prob <= 1.0:
        raise ValueError(f"switch_prob must be in [0, 1], got {switch_prob}")
    return Transitions(successor=jnp.asarray(out, jnp.int32),
                       switch_prob=jnp.asarray(switch_prob, jnp.float32))


def make_intent_model(lib: TubeLibrary, window: int = 10,
                      successors: Sequence[int | str] | Mapping[str, str] | None = None,
                      switch_prob: float = 0.0, short_rule: str = "extrapolate",
                      cov_source: str = "displacement") -> IntentModel:
    """Precompute the likelihood tables and transitions for ``lib`` (host-side)."""
    short = np.asarray(lib.length) < window
    if short_rule == "exclude" and short.any():
        bad = [n for n, s in zip(lib.names, short) if s]
        raise ValueError(f"tubes {bad} are shorter than the {window}-point window, so rule "
                         "'exclude' leaves them no state; use a shorter window or rule 'clamp'")
    return IntentModel(lib=lib, window=likelihood_tables(lib, window, short_rule, cov_source),
                       pair=likelihood_tables(lib, 2, short_rule, cov_source),
                       trans=make_transitions(lib, successors, switch_prob))


def _temper(tables: LikelihoodTables, inv_temperature) -> LikelihoodTables:
    # Scaling the fast path's coefficients and constant scales the log-likelihood exactly.
    # Unusable states keep -inf without entering the product: d(-inf * t)/dt = -inf would
    # turn their zero cotangent into NaN.
    usable = jnp.isfinite(tables.const)
    const = jnp.where(usable, tables.const, 0.0) * inv_temperature
    return LikelihoodTables(coef=tables.coef * inv_temperature,
                            const=jnp.where(usable, const, -jnp.inf))


def temper_model(model: IntentModel, temperature) -> IntentModel:
    """``model`` with every eq.-5 log-likelihood divided by ``temperature`` (> 0); jittable."""
    inv = 1.0 / jnp.asarray(temperature, model.lib.mean.dtype)
    return model.replace(window=_temper(model.window, inv), pair=_temper(model.pair, inv))


def library_intent_model(lib: TubeLibrary, window: int,
                         successors: Sequence[int | str] | Mapping[str, str] | None = None,
                         switch_prob: float = 0.0, short_rule: str = "extrapolate",
                         cov_source: str = "displacement") -> IntentModel:
    """:func:`make_intent_model` with the parameters a refined library carries: its
    likelihood temperature (``lib.temperature``) and, when it has one, its switch
    probability (``lib.switch_prob`` replaces ``switch_prob``). A fitted library gives
    exactly :func:`make_intent_model`."""
    if lib.switch_prob is not None:
        switch_prob = lib.switch_prob
    model = make_intent_model(lib, window, successors, switch_prob, short_rule, cov_source)
    return temper_model(model, lib.temperature) if lib.temperature != 1.0 else model


def uniform_log_prior(lib: TubeLibrary) -> jax.Array:
    """(M, L) float32: uniform over maneuvers, then uniform over each tube's valid clocks.

    Uniform over the (M, i) pairs themselves would give each maneuver prior mass in
    proportion to its tube length (a 56-clock tube would outweigh a 19-clock one 3:1 before
    any observation); -inf on padding.
    """
    per_clock = -jnp.log(lib.length.astype(lib.mean.dtype) * lib.num_maneuvers)
    return jnp.where(lib.mask, per_clock[:, None], -jnp.inf)


def propagate(log_prior, lib: TubeLibrary, trans: Transitions) -> jax.Array:
    """One control period of the PHA transitions applied to log_prior (M, L) -> (M, L).

    Unnormalised in, unnormalised out (total mass is conserved).
    """
    num_m, length = lib.num_maneuvers, lib.max_length
    top = jnp.max(log_prior)
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    p = jnp.exp(log_prior - top)
    switch = trans.switch_prob if num_m > 1 else 0.0
    stay = p * (1.0 - switch)
    is_end = jnp.arange(length)[None, :] == (lib.length - 1)[:, None]
    advanced = jnp.pad(jnp.where(is_end, 0.0, stay)[:, :-1], ((0, 0), (1, 0)))
    end_mass = jnp.sum(jnp.where(is_end, stay, 0.0), axis=1)
    hold = trans.successor < 0
    held = jnp.where(is_end & hold[:, None], end_mass[:, None], 0.0)
    entering = jnp.zeros((num_m,), p.dtype).at[jnp.where(hold, 0, trans.successor)].add(
        jnp.where(hold, 0.0, end_mass))
    if num_m > 1:
        total = jnp.sum(p, axis=1)
        # Mass of the *other* maneuvers, summed directly (sum - own cancels in float32).
        others = (1.0 - jnp.eye(num_m, dtype=p.dtype)) @ total
        entering = entering + switch * others / (num_m - 1)
    out = advanced + held
    out = out.at[:, 1].add(entering)
    out = jnp.where(lib.mask, out, 0.0)
    safe = jnp.where(out > 0, out, 1.0)
    return jnp.where(out > 0, jnp.log(safe) + top, -jnp.inf)


def bayes_update(log_prior, log_lik, fallback_log_prior=None):
    """Normalised log posterior of log_prior + log_lik, with the documented fallback.

    Returns (log_post, log_evidence, fallback) as in :class:`FilterResult`. The fallback is
    log_prior normalised, or ``fallback_log_prior`` (normalised) when log_prior has no
    finite mass either (uniform if that is degenerate too, so it must be given finite).
    """
    joint = log_prior + log_lik
    evidence = logsumexp(joint)
    ok = jnp.isfinite(evidence) & ~jnp.any(jnp.isnan(joint))
    prior_norm = logsumexp(log_prior)
    prior_ok = jnp.isfinite(prior_norm)
    if fallback_log_prior is None:
        fallback_log_prior = log_prior
    back = jnp.where(prior_ok, log_prior - prior_norm,
                     fallback_log_prior - logsumexp(fallback_log_prior))
    # Keep the discarded branch finite so that gradients through jnp.where stay finite.
    safe_joint = jnp.where(ok, joint, 0.0)
    post = jnp.where(ok, safe_joint - jnp.where(ok, evidence, 0.0), back)
    return post, jnp.where(ok, evidence, -jnp.inf), ~ok


def filter_step(model: IntentModel, log_prior, window, scheme: str = "window",
                in_tube_frame: bool = False) -> FilterResult:
    """One eq.-6 update: log_prior (M, L) (ignored by "window"), window (w, 2), newest last,
    in world coordinates (or already in the library's frame, ``in_tube_frame``)."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    window = jnp.asarray(window, model.lib.mean.dtype)
    finite = window_is_finite(window)
    if not in_tube_frame:
        window = cruise_frame(model.lib, window)[0]
    uniform = uniform_log_prior(model.lib)
    if scheme == "window":
        prior = uniform
        loglik = window_loglik(model.window, window)
    else:
        prior = propagate(log_prior, model.lib, model.trans)
        tables = model.pair if scheme == "recursive" else model.window
        loglik = window_loglik(tables, window[-tables.window:])
    loglik = jnp.where(finite, loglik, jnp.nan)
    post, evidence, fallback = bayes_update(prior, loglik, uniform)
    return FilterResult(log_post=post, log_evidence=evidence, fallback=fallback)


def maneuver_probabilities(log_post) -> jax.Array:
    """Marginal p(M): log_post (..., M, L) -> (..., M) float32."""
    return jnp.exp(logsumexp(log_post, axis=-1))


WINDOW_SCHEMES = (Scheme.WINDOW.value, Scheme.RECURSIVE.value)
"""Schemes that score a window on its own (``window_posterior``); the paper's scheme needs a
propagated prior."""


def window_posterior(model: IntentModel, obs, scheme: str = "window") -> jax.Array:
    """log p(M, i | window) (M, L) of one window (w, 2), starting from the filter's uniform
    prior; scheme "window" or "recursive"."""
    uniform = uniform_log_prior(model.lib)
    if scheme == "window":
        return filter_step(model, uniform, obs, "window").log_post
    if scheme != "recursive":
        raise ValueError(f"scheme must be one of {WINDOW_SCHEMES}, got {scheme!r}")

    framed = cruise_frame(model.lib, obs)[0]

    def body(log_post, j):
        pair = jax.lax.dynamic_slice_in_dim(framed, j, 2)
        return filter_step(model, log_post, pair, "recursive", in_tube_frame=True).log_post, None

    return jax.lax.scan(body, uniform, jnp.arange(obs.shape[0] - 1))[0]
