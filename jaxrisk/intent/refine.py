"""Differentiable refinement of flow tubes with optax, and window-level evaluation.

Alg. 1 fits tubes by moments of DTW-aligned demonstrations; nothing in it looks at how well
the recognizer then classifies or predicts. :func:`refine` tunes a fitted library by
gradient descent on exactly that.

Training data (:func:`make_windows`): triples cut from labelled demonstrations or tracks,
(observed window o_{e-w+1..e} of w positions, true maneuver label, true future x_{e+1..e+h}),
one per newest index e = w-1, w-1+stride, ... of each demonstration. Where the demonstration
ends before e + h the future is padded and masked; the prediction itself continues past
tube ends through the PHA successors, so partial futures still score it.

Objective (per window, then averaged over the windows of a mini-batch)::

    loss = -log p(M_true | window)                                         (intent term)
           + (1 / |valid t|) * sum_{valid t} -log sum_{M,i} p(M, i | window)
                                      N(x_{e+t} | o_e + d[M,i,t], C[M,i,t])   (future term)

- p(M, i | window) is the recognizer's posterior (scheme "window": eq. 6 from the filter's
  uniform prior with the eq.-5 likelihood; scheme "recursive": from that prior at the
  window's first point, the filter's pair updates along the window), with the log-likelihood
  multiplied by 1 / T, T the likelihood temperature (eq. 5 treats the w points of a window
  as independent given the state, which they are not, so T > 1 undoes over-confidence).
- d, C are the PHA rollout of every state (:func:`jaxrisk.intent.predict.future_tables`):
  the hybrid prediction of eqs. 7-8 with no epsilon pruning (pruning is a non-smooth
  top-k; the pruned mass is below eps by construction), per-step marginal mixture.
  The future term is averaged over windows that have at least one valid future step.

Parameters (:class:`TubeParams`): tube means (clock 0 held at its fitted value: the
likelihood and prediction only use mean differences, so a common shift is a free
direction), per-clock covariances and per-(clock, clock) displacement covariances, each as
``L L^T + cov_floor I`` with L lower triangular with log-parametrised diagonal, so every
covariance stays symmetric positive definite with eigenvalues >= cov_floor; optionally
log T and logit(switch_prob). The switch probability only enters the recursive scheme (the
window scheme's prior is uniform, and prediction does not branch on switches). A parameter
the recognizer settings do not read (e.g. ``cov`` when the likelihood's ``cov_source`` and
the prediction's ``cov_mode`` are both "displacement") gets a zero gradient and keeps its
fitted value.

Optimisation: optax (default Adam) with global-norm gradient clipping, mini-batches drawn
without replacement from the training windows with ``fold_in(PRNGKey(seed), step)``, the
whole step jitted (``lax.scan`` over ``eval_every`` steps), the objective vmapped over the
windows; every ``eval_every`` steps the full validation objective is computed, and the
parameters with the lowest validation objective are returned (early stopping after
``patience`` evaluations without improvement). If no step improves on the fitted library,
the fitted library is returned unchanged.

Evaluation (:func:`window_outcomes`, :func:`summarize_outcomes`) runs the real recognizer
(pruned :func:`jaxrisk.intent.predict.predict`) on each window and scores it with
:func:`jaxrisk.intent.evaluate._pair_metrics`, so the metric definitions are those of
``intent.json``: ADE/FDE of the probability-weighted mixture mean, NLL per position under
the mixture renormalised over the kept branches, Brier score, constant-velocity errors.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.special import logsumexp

from .. import argtypes
from . import evaluate as intent_eval
from . import predict as pr
from .filter import IntentModel, Transitions, filter_step, make_intent_model, uniform_log_prior
from .likelihood import LikelihoodTables, likelihood_tables
from .tubes import TubeLibrary, cruise_frame, validate_library

SCHEMES = ("window", "recursive")
OPTIMIZERS = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd,
              "rmsprop": optax.rmsprop}
# The fitted covariance minus the floor is singular at clock 0 (every demonstration starts at
# the origin); its Cholesky factor starts from this fraction of the floor instead of 0.
_JITTER_FRACTION = 1e-4
_LOG_2PI = float(np.log(2.0 * np.pi))
_EVAL_CHUNK = 256


# --- windows -----------------------------------------------------------------------------------


class Windows(NamedTuple):
    """N (observed window, label, future) triples cut from demonstrations.

    Fields:
      obs:         (N, w, 2) float32, observed positions, newest last (the demos' frame).
      label:       (N,) int32, true maneuver index.
      future:      (N, h, 2) float32, true positions 1..h steps after the newest observed
                   one; past the demonstration's end, its last point (masked).
      future_mask: (N, h) bool, True where ``future`` is a real observation.
      demo:        (N,) int32, index of the source demonstration.
      end:         (N,) int32, index in it of the newest observed point.
    """

    obs: np.ndarray
    label: np.ndarray
    future: np.ndarray
    future_mask: np.ndarray
    demo: np.ndarray
    end: np.ndarray

    @property
    def window(self) -> int:
        return self.obs.shape[1]

    @property
    def horizon(self) -> int:
        return self.future.shape[1]

    def take(self, idx) -> "Windows":
        idx = np.asarray(idx)
        return Windows(*(np.asarray(x)[idx] for x in self))


def make_windows(demos, window: int, horizon: int, stride: int = 1) -> Windows:
    """Cut every (window, label, future) triple of ``demos`` (module docstring); host-side.

    demos: an object with ``positions`` (N, T, 2), ``lengths`` (N,), ``maneuver`` (N,) (a
    ``Demonstrations``). Newest indices e run over w-1, w-1+stride, ... < length; demos
    shorter than w give none. Raises ValueError for unlabelled (-1) demonstrations, NaN/inf
    positions, or when no window fits.
    """
    if window < 2 or horizon < 1 or stride < 1:
        raise ValueError(f"need window >= 2, horizon >= 1, stride >= 1; got {window}, "
                         f"{horizon}, {stride}")
    pos = np.asarray(demos.positions, np.float32)
    lengths = np.asarray(demos.lengths, np.int64)
    label = np.asarray(demos.maneuver, np.int64)
    if np.any(label < 0):
        raise ValueError(f"demonstration {int(np.flatnonzero(label < 0)[0])} is unlabelled; "
                         "refinement needs the true maneuver of every window")
    t_max = pos.shape[1]
    inside = np.arange(t_max)[None, :] < lengths[:, None]
    bad = np.flatnonzero(~np.all(np.isfinite(pos) | ~inside[..., None], axis=(1, 2)))
    if bad.size:
        raise ValueError(f"demonstration {int(bad[0])} has NaN/inf positions within its length")
    ends = np.arange(window - 1, t_max, stride)
    demo, which = np.nonzero(ends[None, :] < lengths[:, None])
    if demo.size == 0:
        raise ValueError(f"no demonstration has the {window} points a window needs")
    end = ends[which]
    obs = pos[demo[:, None], end[:, None] - window + 1 + np.arange(window)[None, :]]
    t_future = end[:, None] + 1 + np.arange(horizon)[None, :]
    mask = t_future < lengths[demo][:, None]
    future = pos[demo[:, None], np.minimum(t_future, lengths[demo][:, None] - 1)]
    return Windows(obs=obs, label=label[demo].astype(np.int32), future=future,
                   future_mask=mask, demo=demo.astype(np.int32), end=end.astype(np.int32))


def split_groups(groups, val_fraction: float, seed: int):
    """Split items by group into (train_idx, val_idx): every group lands wholly on one side.

    groups (N,) hashable-by-value ints; about ``val_fraction`` of the groups (at least one,
    and at least one left for training) go to validation, chosen by
    ``jax.random.permutation(PRNGKey(seed))``.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction!r}")
    groups = np.asarray(groups)
    unique, inverse = np.unique(groups, return_inverse=True)
    if unique.size < 2:
        raise ValueError("a train/validation split needs at least two groups")
    n_val = int(np.clip(round(val_fraction * unique.size), 1, unique.size - 1))
    order = np.asarray(jax.random.permutation(jax.random.PRNGKey(seed), unique.size))
    is_val = np.zeros(unique.size, bool)
    is_val[order[:n_val]] = True
    return np.flatnonzero(~is_val[inverse]), np.flatnonzero(is_val[inverse])


# --- parameters ----------------------------------------------------------------------------------


class TubeParams(NamedTuple):
    """Free parameters of a library (M maneuvers, L clocks); a pytree for optax.

    Fields:
      mean:          (M, L, 2) float32, tube means (m); clock 0 and padding are overwritten.
      cov_log_diag:  (M, L, 2) float32, log of the Cholesky diagonal of Sigma - floor I.
      cov_off:       (M, L) float32, its (1, 0) entry.
      disp_log_diag: (M, L, L, 2) float32, the same for disp_cov[a, c]; only a <= c is read.
      disp_off:      (M, L, L) float32.
      log_temperature: () float32, log T of the likelihood temperature.
      switch_logit:  () float32, logit of the per-step switch probability.
    """

    mean: jax.Array
    cov_log_diag: jax.Array
    cov_off: jax.Array
    disp_log_diag: jax.Array
    disp_off: jax.Array
    log_temperature: jax.Array
    switch_logit: jax.Array


def _factor(excess, jitter):
    """Log-diagonal Cholesky parameters of symmetric PSD 2x2 ``excess`` (+ jitter where
    singular): (..., 2), (...)."""
    a = jnp.maximum(excess[..., 0, 0], jitter)
    l11 = jnp.sqrt(a)
    l21 = excess[..., 1, 0] / l11
    l22_sq = jnp.maximum(excess[..., 1, 1] - l21 * l21, jitter)
    return jnp.stack([jnp.log(l11), 0.5 * jnp.log(l22_sq)], -1), l21


def _covariance(log_diag, off, floor):
    """L L^T + floor I for L = [[exp(d0), 0], [off, exp(d1)]]: (..., 2, 2)."""
    d0, d1 = jnp.exp(log_diag[..., 0]), jnp.exp(log_diag[..., 1])
    c00 = d0 * d0 + floor
    c01 = d0 * off
    c11 = off * off + d1 * d1 + floor
    return jnp.stack([jnp.stack([c00, c01], -1), jnp.stack([c01, c11], -1)], -2)


def init_params(lib: TubeLibrary, switch_prob: float = 0.0, temperature: float = 1.0
                ) -> TubeParams:
    """Parameters reproducing ``lib`` (to within the jitter at singular clocks).

    switch_prob is clipped to [1e-4, 1 - 1e-4] so that its logit is finite.
    """
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    floor = lib.cov_floor
    eye = jnp.eye(2, dtype=lib.mean.dtype)
    jitter = _JITTER_FRACTION * floor
    cov_d, cov_o = _factor(lib.cov - floor * eye, jitter)
    disp_d, disp_o = _factor(lib.disp_cov - floor * eye, jitter)
    p = float(np.clip(switch_prob, 1e-4, 1.0 - 1e-4))
    dtype = lib.mean.dtype
    return TubeParams(mean=lib.mean, cov_log_diag=cov_d, cov_off=cov_o, disp_log_diag=disp_d,
                      disp_off=disp_o, log_temperature=jnp.asarray(np.log(temperature), dtype),
                      switch_logit=jnp.asarray(np.log(p / (1.0 - p)), dtype))


def params_to_library(params: TubeParams, base: TubeLibrary) -> TubeLibrary:
    """The library of ``params`` with ``base``'s structure (lengths, mask, names, floor).

    Padded clocks repeat the last valid clock and disp_cov[a, c] = disp_cov[c, a], as
    Alg. 1's libraries do; so the result passes :func:`validate_library`.
    """
    num_l = base.max_length
    clock = jnp.minimum(jnp.arange(num_l)[None, :], (base.length - 1)[:, None])   # (M, L)
    take = jax.vmap(lambda x, i: x[i])
    mean = take(params.mean, clock)
    mean = mean - mean[:, :1] + base.mean[:, :1]
    cov = _covariance(take(params.cov_log_diag, clock), take(params.cov_off, clock),
                      base.cov_floor)
    lo = jnp.minimum(clock[:, :, None], clock[:, None, :])                         # (M, L, L)
    hi = jnp.maximum(clock[:, :, None], clock[:, None, :])
    take2 = jax.vmap(lambda x, a, c: x[a, c])
    disp = _covariance(take2(params.disp_log_diag, lo, hi), take2(params.disp_off, lo, hi),
                       base.cov_floor)
    return base.replace(mean=mean, cov=cov, disp_cov=disp)


def temperature_of(params: TubeParams) -> jax.Array:
    return jnp.exp(params.log_temperature)


def switch_prob_of(params: TubeParams) -> jax.Array:
    return jax.nn.sigmoid(params.switch_logit)


# --- recognizer with a temperature ---------------------------------------------------------------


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
    return model._replace(window=_temper(model.window, inv), pair=_temper(model.pair, inv))


def tempered_intent_model(lib: TubeLibrary, window: int,
                          successors: Sequence[int | str] | Mapping[str, str] | None = None,
                          switch_prob: float = 0.0, temperature: float = 1.0,
                          short_rule: str = "extrapolate", cov_source: str = "displacement"
                          ) -> IntentModel:
    """:func:`make_intent_model` plus the likelihood temperature of a refinement (host-side)."""
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    model = make_intent_model(lib, window, successors=successors, switch_prob=switch_prob,
                              short_rule=short_rule, cov_source=cov_source)
    return temper_model(model, temperature) if temperature != 1.0 else model


def _traced_model(lib: TubeLibrary, successor, switch_prob, temperature, window: int,
                  short_rule: str, cov_source: str) -> IntentModel:
    """The IntentModel of make_intent_model, built from traced values (no host checks)."""
    model = IntentModel(lib=lib, window=likelihood_tables(lib, window, short_rule, cov_source),
                        pair=likelihood_tables(lib, 2, short_rule, cov_source),
                        trans=Transitions(successor=successor, switch_prob=switch_prob))
    return temper_model(model, temperature)


def window_posterior(model: IntentModel, obs, scheme: str = "window") -> jax.Array:
    """log p(M, i | window) (M, L) of one window (w, 2), starting from the filter's uniform
    prior (module docstring); scheme "window" or "recursive"."""
    uniform = uniform_log_prior(model.lib)
    if scheme == "window":
        return filter_step(model, uniform, obs, "window").log_post
    if scheme != "recursive":
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")

    framed = cruise_frame(model.lib, obs)[0]

    def body(log_post, j):
        pair = jax.lax.dynamic_slice_in_dim(framed, j, 2)
        return filter_step(model, log_post, pair, "recursive", in_tube_frame=True).log_post, None

    return jax.lax.scan(body, uniform, jnp.arange(obs.shape[0] - 1))[0]


# --- objective -----------------------------------------------------------------------------------


class ObjectiveSums(NamedTuple):
    """Weighted sums over a batch, combined by :func:`combine` (all () float32).

    Fields: maneuver_nll (sum of w_n * intent term), weight (sum of w_n), future_nll (sum of
    w_n * future term over windows with a valid future), future_weight (their weight).
    """

    maneuver_nll: jax.Array
    weight: jax.Array
    future_nll: jax.Array
    future_weight: jax.Array


def combine(s: ObjectiveSums):
    """(objective, maneuver term, future term) from sums; empty parts count as 0."""
    man = s.maneuver_nll / jnp.maximum(s.weight, 1e-12)
    fut = s.future_nll / jnp.maximum(s.future_weight, 1e-12)
    return man + fut, man, fut


def _gauss_logpdf(resid, chol):
    """log N(resid | 0, chol chol^T) for lower-triangular 2x2 chol (..., 2, 2)."""
    l11, l21, l22 = chol[..., 0, 0], chol[..., 1, 0], chol[..., 1, 1]
    z0 = resid[..., 0] / l11
    z1 = (resid[..., 1] - l21 * z0) / l22
    return -0.5 * (z0 * z0 + z1 * z1) - jnp.log(l11 * l22) - _LOG_2PI


def _window_terms(model: IntentModel, fut: pr.FutureTables, obs, label, future, mask,
                  scheme: str):
    log_post = window_posterior(model, obs, scheme)
    maneuver_nll = -logsumexp(log_post[label])
    motion = pr.cruise_motion(model.lib, obs, fut.disp.shape[2])
    resid = future[None, None] - (obs[-1] + (fut.disp + motion))                     # (M, L, h, 2)
    mix = logsumexp(log_post[..., None] + _gauss_logpdf(resid, fut.chol), axis=(0, 1))
    count = jnp.sum(mask)
    future_nll = -jnp.sum(jnp.where(mask, mix, 0.0)) / jnp.maximum(count, 1)
    return maneuver_nll, future_nll, count > 0


def objective_sums(params: TubeParams, base: TubeLibrary, successor, windows: Windows, weight,
                   *, scheme: str = "window", short_rule: str = "extrapolate",
                   cov_source: str = "displacement", cov_mode: str = "displacement"
                   ) -> ObjectiveSums:
    """Weighted objective sums of ``windows`` (a batch, leading axis N; weight (N,)).

    Pure and jittable in params, the base library's arrays, successor (M,) int32 and the
    windows; vmapped over windows.
    """
    lib = params_to_library(params, base)
    model = _traced_model(lib, successor, switch_prob_of(params), temperature_of(params),
                          windows.obs.shape[1], short_rule, cov_source)
    fut = pr.future_tables(model, windows.future.shape[1], cov_mode)
    terms = jax.vmap(_window_terms, in_axes=(None, None, 0, 0, 0, 0, None))
    man, fut_nll, has = terms(model, fut, windows.obs, windows.label, windows.future,
                              windows.future_mask, scheme)
    w_future = weight * has
    return ObjectiveSums(maneuver_nll=jnp.sum(weight * man), weight=jnp.sum(weight),
                         future_nll=jnp.sum(w_future * fut_nll), future_weight=jnp.sum(w_future))


def objective(params: TubeParams, base: TubeLibrary, successor, windows: Windows, **kwargs):
    """(objective, (maneuver term, future term)) of a batch of windows, equal weights;
    kwargs are :func:`objective_sums`' recognizer settings."""
    weight = jnp.ones(windows.label.shape, params.mean.dtype)
    total, man, fut = combine(objective_sums(params, base, successor, windows, weight, **kwargs))
    return total, (man, fut)


def device_windows(w: Windows, dtype=jnp.float32) -> Windows:
    """``w`` as JAX arrays, positions in ``dtype`` (float64 for gradient checks)."""
    return Windows(obs=jnp.asarray(w.obs, dtype), label=jnp.asarray(w.label, jnp.int32),
                   future=jnp.asarray(w.future, dtype),
                   future_mask=jnp.asarray(w.future_mask, bool),
                   demo=jnp.asarray(w.demo, jnp.int32), end=jnp.asarray(w.end, jnp.int32))


def _chunked(w: Windows, chunk: int):
    """Windows padded to a multiple of ``chunk`` and reshaped (C, chunk, ...), with weights."""
    n = w.label.shape[0]
    size = -(-n // chunk) * chunk
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], size - n, axis=0)])
    padded = Windows(*(pad(np.asarray(x)) for x in w))
    weight = (np.arange(size) < n).astype(np.float32)
    shape = lambda x: x.reshape((size // chunk, chunk) + x.shape[1:])
    return jax.tree.map(shape, device_windows(padded)), jnp.asarray(shape(weight))


# --- refinement ----------------------------------------------------------------------------------


class RefineReport(NamedTuple):
    """What one :func:`refine` run did (host-side values).

    Fields:
      steps:          int, optimizer steps taken (early stopping may end before ``steps``).
      best_step:      int, step of the returned parameters (0: the fitted library).
      train_loss:     (steps,) float64, mini-batch objective before each step.
      eval_step:      (E,) int64, steps at which the validation objective was computed.
      val_loss:       (E,) float64, validation objective there.
      val_maneuver:   (E,) float64, its intent term.
      val_future:     (E,) float64, its future term.
      temperature:    float, likelihood temperature of the returned parameters.
      switch_prob:    float, switch probability of the returned parameters.
      stopped_early:  bool.
      batch_size, n_train, n_val: int.
      compile_s:      float, AOT compile time of the training step and validation functions
                      (0 when an earlier call with the same shapes and settings compiled them).
      train_s:        float, wall time of the optimizer steps (validation excluded).
      steps_per_s, windows_per_s: float, throughput of the optimizer steps.
    """

    steps: int
    best_step: int
    train_loss: np.ndarray
    eval_step: np.ndarray
    val_loss: np.ndarray
    val_maneuver: np.ndarray
    val_future: np.ndarray
    temperature: float
    switch_prob: float
    stopped_early: bool
    batch_size: int
    n_train: int
    n_val: int
    compile_s: float
    train_s: float
    steps_per_s: float
    windows_per_s: float

    def summary(self) -> dict:
        """JSON-ready dict (curves as lists)."""
        out = {}
        for k, v in self._asdict().items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


def _labels(temperature: bool, switch_prob: bool) -> TubeParams:
    train = lambda on: "train" if on else "freeze"
    return TubeParams(mean="train", cov_log_diag="train", cov_off="train",
                      disp_log_diag="train", disp_off="train",
                      log_temperature=train(temperature), switch_logit=train(switch_prob))


def make_optimizer(name_or_tx, lr: float, temperature: bool, switch_prob: bool,
                   clip_norm: float = 10.0) -> optax.GradientTransformation:
    """Global-norm clipping, then ``name_or_tx`` (a name in OPTIMIZERS at rate lr, or an optax
    transformation) on the trained fields, with the frozen ones held fixed.

    Named optimizers are cached, so equal settings give the same transformation object and
    :func:`refine` can reuse its compiled step."""
    if isinstance(name_or_tx, str):
        if name_or_tx not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {sorted(OPTIMIZERS)}, got {name_or_tx!r}")
        return _named_optimizer(name_or_tx, float(lr), bool(temperature), bool(switch_prob),
                                float(clip_norm))
    return _wrap_optimizer(name_or_tx, temperature, switch_prob, clip_norm)


@functools.lru_cache(maxsize=16)
def _named_optimizer(name, lr, temperature, switch_prob, clip_norm):
    return _wrap_optimizer(OPTIMIZERS[name](lr), temperature, switch_prob, clip_norm)


def _wrap_optimizer(inner, temperature, switch_prob, clip_norm):
    labels = _labels(temperature, switch_prob)
    return optax.chain(optax.clip_by_global_norm(clip_norm),
                       optax.multi_transform({"train": inner, "freeze": optax.set_to_zero()},
                                             labels))


def _train_chunk(params, opt_state, start, key, train: Windows, lib, successor, *, tx,
                 n_train: int, batch: int, eval_every: int, settings: tuple):
    """``eval_every`` optimizer steps from step ``start``: (params, opt_state, losses)."""

    def body(carry, step):
        p, state = carry
        idx = jax.random.choice(jax.random.fold_in(key, step), n_train, (batch,), replace=False)
        (loss, _), grads = jax.value_and_grad(objective, has_aux=True)(
            p, lib, successor, jax.tree.map(lambda x: x[idx], train), **dict(settings))
        updates, state = tx.update(grads, state, p)
        return (optax.apply_updates(p, updates), state), loss

    (params, opt_state), losses = jax.lax.scan(body, (params, opt_state),
                                               start + jnp.arange(eval_every))
    return params, opt_state, losses


def _validation(params, val: Windows, val_weight, lib, successor, *, settings: tuple):
    """combine() of the objective sums over chunked validation windows."""
    sums = jax.lax.map(lambda bw: objective_sums(params, lib, successor, bw[0], bw[1],
                                                 **dict(settings)), (val, val_weight))
    return combine(jax.tree.map(jnp.sum, sums))


_COMPILED: dict = {}
_COMPILED_MAX = 8


def _compiled(fn, static: dict, *args):
    """(AOT-compiled ``fn`` for these static settings and argument shapes, seconds spent
    compiling now: 0 when an earlier call's executable is reused)."""
    leaves, treedef = jax.tree.flatten(args)
    key = (fn, tuple(sorted(static.items())), treedef,
           tuple((np.shape(x), np.dtype(x.dtype)) for x in leaves))
    if key in _COMPILED:
        return _COMPILED[key], 0.0
    t0 = time.perf_counter()
    exe = jax.jit(functools.partial(fn, **static)).lower(*args).compile()
    if len(_COMPILED) >= _COMPILED_MAX:
        _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[key] = exe
    return exe, time.perf_counter() - t0


def _check_windows(lib: TubeLibrary, name: str, w: Windows):
    if len(w.label) == 0:
        raise ValueError(f"{name} windows are empty")
    if np.any((w.label < 0) | (w.label >= lib.num_maneuvers)):
        raise ValueError(f"{name} windows have labels outside 0..{lib.num_maneuvers - 1}")
    if not (np.all(np.isfinite(w.obs)) and np.all(np.isfinite(w.future))):
        raise ValueError(f"{name} windows contain NaN or inf")


def refine(lib: TubeLibrary, train_windows: Windows, val_windows: Windows, *, steps: int = 600,
           lr: float = 0.05, optimizer="adam", seed: int = 0, patience: int = 5,
           temperature: bool = True, switch_prob: bool = False,
           successors: Sequence[int | str] | Mapping[str, str] | None = None,
           init_switch_prob: float = 0.0, scheme: str = "window",
           short_rule: str = "extrapolate", cov_source: str = "displacement",
           cov_mode: str = "displacement", batch_size: int = 128, eval_every: int = 20,
           clip_norm: float = 10.0
           ) -> tuple[TubeLibrary, RefineReport]:
    """Refine ``lib`` on training windows with early stopping on validation windows.

    Args:
      lib: fitted library (Alg. 1).
      train_windows, val_windows: :class:`Windows` of the same w and h.
      steps: maximum optimizer steps, a multiple of ``eval_every``.
      lr: learning rate (ignored when ``optimizer`` is an optax transformation).
      optimizer: a name in OPTIMIZERS or an optax GradientTransformation.
      seed: mini-batch key; same seed, same inputs -> same refined library.
      patience: validation evaluations without improvement before stopping.
      temperature: learn the likelihood temperature (else T = 1).
      switch_prob: learn the switch probability (scheme "recursive" only), from
        ``init_switch_prob``.
      successors: PHA successors (as :func:`jaxrisk.intent.filter.make_transitions`), for the
        future term.
      scheme, short_rule, cov_source, cov_mode: recognizer settings (module docstring; the
        last three as in make_intent_model and predict).
      batch_size: windows per step (capped at the number of training windows).
      eval_every: steps between validation evaluations.
      clip_norm: global gradient-norm clip.
    Returns:
      (refined TubeLibrary, RefineReport). Raises FloatingPointError when the objective
      becomes non-finite.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
    if switch_prob and scheme == "window":
        raise ValueError("switch_prob=True has no effect under scheme 'window' (its prior is "
                         "uniform and predictions do not branch on switches); use scheme "
                         "'recursive' or switch_prob=False")
    if steps < eval_every or steps % eval_every or eval_every < 1:
        raise ValueError(f"steps ({steps}) must be a positive multiple of eval_every "
                         f"({eval_every})")
    if patience < 1:
        raise ValueError(f"patience must be >= 1, got {patience}")
    if train_windows.window != val_windows.window or (
            train_windows.horizon != val_windows.horizon):
        raise ValueError("train and validation windows differ in window or horizon length")
    validate_library(lib)
    _check_windows(lib, "training", train_windows)
    _check_windows(lib, "validation", val_windows)
    # make_intent_model validates the window length against the tubes for this short_rule.
    base_model = make_intent_model(lib, train_windows.window, successors=successors,
                                   switch_prob=init_switch_prob, short_rule=short_rule,
                                   cov_source=cov_source)
    successor = base_model.trans.successor
    settings = (("cov_mode", cov_mode), ("cov_source", cov_source), ("scheme", scheme),
                ("short_rule", short_rule))
    params = init_params(lib, init_switch_prob)
    tx = make_optimizer(optimizer, lr, temperature, switch_prob, clip_norm)
    opt_state = tx.init(params)

    n_train = len(train_windows.label)
    batch = min(batch_size, n_train)
    train = device_windows(train_windows)
    val, val_weight = _chunked(val_windows, min(_EVAL_CHUNK, len(val_windows.label)))
    key = jax.random.PRNGKey(seed)
    chunk_c, t_chunk = _compiled(
        _train_chunk, dict(tx=tx, n_train=n_train, batch=batch, eval_every=eval_every,
                           settings=settings),
        params, opt_state, jnp.int32(0), key, train, lib, successor)
    val_c, t_val = _compiled(_validation, dict(settings=settings), params, val, val_weight, lib,
                             successor)
    compile_s = t_chunk + t_val

    def val_now(p):
        out = tuple(float(x) for x in val_c(p, val, val_weight, lib, successor))
        if not np.all(np.isfinite(out)):
            raise FloatingPointError(f"validation objective is {out[0]} at step {done}")
        return out

    done, train_s = 0, 0.0
    best_params, best_step = params, 0
    evals, losses = [(0,) + val_now(params)], []
    best = evals[0][1]
    since_best = 0
    while done < steps and since_best < patience:
        t0 = time.perf_counter()
        params, opt_state, chunk_losses = chunk_c(params, opt_state, jnp.int32(done), key, train,
                                                  lib, successor)
        chunk_losses = np.asarray(jax.block_until_ready(chunk_losses), np.float64)
        train_s += time.perf_counter() - t0
        if not np.all(np.isfinite(chunk_losses)):
            bad = done + int(np.flatnonzero(~np.isfinite(chunk_losses))[0])
            raise FloatingPointError(f"training objective became non-finite at step {bad}")
        losses.append(chunk_losses)
        done += eval_every
        evals.append((done,) + val_now(params))
        if evals[-1][1] < best:
            best, best_params, best_step, since_best = evals[-1][1], params, done, 0
        else:
            since_best += 1

    refined = lib if best_step == 0 else params_to_library(best_params, lib)
    validate_library(refined)
    ev = np.asarray(evals, np.float64)
    report = RefineReport(
        steps=done, best_step=best_step, train_loss=np.concatenate(losses),
        eval_step=ev[:, 0].astype(np.int64), val_loss=ev[:, 1], val_maneuver=ev[:, 2],
        val_future=ev[:, 3],
        temperature=float(temperature_of(best_params)) if temperature else 1.0,
        switch_prob=float(switch_prob_of(best_params)) if switch_prob else init_switch_prob,
        stopped_early=done < steps, batch_size=batch, n_train=n_train,
        n_val=len(val_windows.label), compile_s=compile_s, train_s=train_s,
        steps_per_s=done / train_s, windows_per_s=done * batch / train_s)
    return refined, report


def refined_model(lib: TubeLibrary, report: RefineReport, window: int, successors=None,
                  short_rule: str = "extrapolate", cov_source: str = "displacement"
                  ) -> IntentModel:
    """The recognizer of a refinement: its library, temperature and switch probability."""
    return tempered_intent_model(lib, window, successors, report.switch_prob,
                                 report.temperature, short_rule, cov_source)


# --- evaluation ----------------------------------------------------------------------------------


class Outcomes(NamedTuple):
    """The recognizer's result on N windows (``window_outcomes``).

    Fields:
      log_probs: (N, M) float32, log p(M | window).
      err_mean:  (N, h) float32, distance (m) of the mixture mean from the true position.
      nll:       (N, h) float32, -log p(true position) under the (renormalised) mixture.
      err_cv:    (N, h) float32, distance of the constant-velocity extrapolation.
    """

    log_probs: jax.Array
    err_mean: jax.Array
    nll: jax.Array
    err_cv: jax.Array


@functools.partial(jax.jit, static_argnames=("horizon", "scheme", "max_branches", "cov_mode"))
def _outcomes(model: IntentModel, obs, future, horizon: int, scheme: str, eps: float,
              max_branches: int, cov_mode: str) -> Outcomes:
    key = jax.random.PRNGKey(0)  # _pair_metrics also draws samples; they are not used here

    def one(o, f):
        log_post = window_posterior(model, o, scheme)
        pred = pr.predict(model, log_post, o, horizon, eps, max_branches, cov_mode)
        err_mean, _, nll, err_cv = intent_eval._pair_metrics(pred, o, f, key, 1)
        return Outcomes(logsumexp(log_post, axis=-1), err_mean, nll, err_cv)

    return jax.lax.map(lambda x: one(*x), (obs, future), batch_size=_EVAL_CHUNK)


def window_outcomes(model: IntentModel, windows: Windows, *, scheme: str = "window",
                    eps: float = 1e-4, max_branches: int = 32,
                    cov_mode: str = "displacement") -> Outcomes:
    """Run the recognizer (posterior, pruned hybrid prediction) on every window."""
    dtype = model.lib.mean.dtype
    return _outcomes(model, jnp.asarray(windows.obs, dtype), jnp.asarray(windows.future, dtype),
                     windows.horizon, scheme, eps, max_branches, cov_mode)


def classification_summary(probs, label, log_probs=None) -> dict:
    """accuracy, Brier (sum over maneuvers of (p_M - 1[M true])^2) and, given log_probs,
    maneuver NLL (-log p(M true)), means over windows; probs (N, M), label (N,)."""
    probs, label = np.asarray(probs, np.float64), np.asarray(label)
    onehot = np.eye(probs.shape[1])[label]
    out = {"accuracy": float(np.mean(probs.argmax(1) == label)),
           "brier": float(np.mean(np.sum((probs - onehot) ** 2, axis=1))),
           "windows": int(len(label))}
    if log_probs is not None:
        lp = np.asarray(log_probs, np.float64)[np.arange(len(label)), label]
        out["maneuver_nll"] = float(-lp.mean())
    return out


def summarize_outcomes(out: Outcomes, windows: Windows, select=None) -> dict:
    """Metrics over the windows (``select``: optional bool mask or indices).

    Classification metrics over all selected windows. Future metrics over the selected
    windows with at least one observed future step (``with_future``): ADE, NLL and CV ADE
    average each window's observed steps, then the windows; FDE and CV FDE are the errors
    at step h of the windows whose whole horizon is observed (``complete``; None if none).
    """
    idx = np.arange(len(windows.label)) if select is None else np.asarray(select)
    if idx.dtype == bool:
        idx = np.flatnonzero(idx)
    if idx.size == 0:
        raise ValueError("no window selected")
    log_probs = np.asarray(out.log_probs, np.float64)[idx]
    res = classification_summary(np.exp(log_probs), windows.label[idx], log_probs)
    mask = np.asarray(windows.future_mask[idx])
    has, full = mask.any(axis=1), mask.all(axis=1)
    res.update(with_future=int(has.sum()), complete=int(full.sum()))
    if has.any():
        err, nll, cv = (np.asarray(x, np.float64)[idx] for x in (out.err_mean, out.nll,
                                                                  out.err_cv))
        per_window = lambda x: (np.sum(x * mask, 1)[has] / mask.sum(1)[has]).mean()
        res.update(ade_m=float(per_window(err)), nll=float(per_window(nll)),
                   cv_ade_m=float(per_window(cv)))
        res.update(fde_m=float(err[full, -1].mean()) if full.any() else None,
                   cv_fde_m=float(cv[full, -1].mean()) if full.any() else None)
    return res


def check_finite_outcomes(out: Outcomes, what: str) -> None:
    """Raise FloatingPointError when any metric input is NaN (log_probs may be -inf)."""
    for name, x in out._asdict().items():
        if np.isnan(np.asarray(x)).any():
            raise FloatingPointError(f"{what}: {name} contains NaN")


# --- report --------------------------------------------------------------------------------------


class RefineSettings(NamedTuple):
    """Sizes of the report run (``quick`` shrinks them for smoke runs)."""

    per_maneuver: int | None   # demonstrations per maneuver; None: the config's
    steps: int
    eval_every: int
    patience: int
    batch_size: int
    lr: float
    stride: int                # window stride in the synthetic demonstrations
    val_fraction: float
    seed: int


FULL = RefineSettings(per_maneuver=None, steps=600, eval_every=20, patience=5, batch_size=128,
                      lr=0.05, stride=2, val_fraction=0.2, seed=0)
QUICK = RefineSettings(per_maneuver=12, steps=20, eval_every=10, patience=2, batch_size=64,
                       lr=0.05, stride=4, val_fraction=0.25, seed=0)
CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
SCENARIOS = ("left_turn", "lane_change")
METRICS = ("accuracy", "maneuver_nll", "brier", "nll", "ade_m", "fde_m")


def _config_demos(cfg, seed: int, per_maneuver: int, cache_dir: Path | None):
    """Demonstrations of ``cfg`` for ``seed``; reuses ``cache_dir/demos_<name>.npz`` (written
    by ``jaxrisk reproduce``) when its track ids say it holds exactly these draws."""
    from ..world.demos import generate_demonstrations, load_demonstrations

    if cache_dir is not None:
        path = Path(cache_dir) / f"demos_{cfg.name}.npz"
        if path.exists():
            demos = load_demonstrations(path)
            m = len(cfg.agents.maneuvers)
            expected = (seed * 1_000_000 + np.repeat(np.arange(m), per_maneuver) * 100_000
                        + np.tile(np.arange(per_maneuver), m))
            if np.array_equal(demos.seeds, expected):
                return demos
    return generate_demonstrations(cfg, seed, per_maneuver)


def synthetic_refinement(cfg, demos, heldout, settings: RefineSettings = FULL) -> dict:
    """Fit on ``demos`` (the config's ``demo_seed`` draws), refine on a split of them (by
    demonstration), evaluate before/after on windows of ``heldout`` (``heldout_seed``)."""
    from .from_config import fit_library, horizon_steps

    i = cfg.intent
    if i.scheme not in SCHEMES:
        raise ValueError(f"{cfg.name}: refinement supports schemes {SCHEMES}, the config uses "
                         f"{i.scheme!r}")
    lib = fit_library(cfg, demos)
    w, h = i.window, horizon_steps(cfg)
    successors = list(i.successors)
    train_idx, val_idx = split_groups(np.arange(len(demos.lengths)), settings.val_fraction,
                                      settings.seed)
    train = make_windows(demos.subset(train_idx), w, h, settings.stride)
    val = make_windows(demos.subset(val_idx), w, h, settings.stride)
    test = make_windows(heldout, w, h, settings.stride)
    refined, report = refine(
        lib, train, val, steps=settings.steps, lr=settings.lr, seed=settings.seed,
        patience=settings.patience, successors=successors, init_switch_prob=i.switch_prob,
        scheme=i.scheme, batch_size=settings.batch_size, eval_every=settings.eval_every)
    models = {"before": make_intent_model(lib, w, successors=successors,
                                          switch_prob=i.switch_prob),
              "after": refined_model(refined, report, w, successors)}
    result = {"scenario": cfg.name, "maneuvers": list(lib.names), "window": w, "horizon_steps": h,
              "control_period_s": cfg.world.control_period_s,
              "windows": {"train": len(train.label), "val": len(val.label),
                          "test": len(test.label)},
              "refine": report.summary()}
    for name, model in models.items():
        out = window_outcomes(model, test, scheme=i.scheme, eps=i.epsilon,
                              max_branches=i.max_branches)
        check_finite_outcomes(out, f"{cfg.name} {name}")
        result[name] = summarize_outcomes(out, test)
    return result


def plot_report(report: dict, path: Path) -> None:
    """figures/refine.png: validation curves, before/after bars, real accuracy against time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = [(k, v) for k, v in report["datasets"].items()]
    fig, axes = plt.subplots(2, 4, figsize=(17, 8.2))
    for ax, (name, d) in zip(axes[0, :3], sets):
        r = d["refine"]
        ax.plot(np.arange(1, len(r["train_loss"]) + 1), r["train_loss"], color="0.75",
                lw=0.8, label="train (mini-batch)")
        ax.plot(r["eval_step"], r["val_loss"], "o-", ms=3, color="C0", label="validation")
        ax.axvline(r["best_step"], color="C3", ls="--", lw=1, label=f"best step {r['best_step']}")
        ax.set(title=f"{name}: objective", xlabel="optimizer step", ylabel="nats")
        ax.legend(fontsize=8)
    for ax in axes[0, len(sets):3]:
        ax.axis("off")
    ax = axes[0, 3]
    real = report.get("real_by_time")
    if real:
        for label, key, style in (("fitted tubes", "before", "o-"), ("refined", "after", "s-"),
                                  ("lateral-speed threshold", "threshold", "^--")):
            ax.plot(real["tau_s"], real[key], style, ms=4, label=label)
        ax.set(title="GPS trip 3: lane-change accuracy", xlabel="t - t_lc (s)",
               ylabel="accuracy", ylim=(0, 1.02))
        ax.legend(fontsize=8)
    else:
        ax.axis("off")
    panels = (("accuracy", "accuracy"), ("brier", "Brier score"),
              ("nll", "future NLL (nats / position)"), ("ade_m", "ADE (m)"))
    x = np.arange(len(sets))
    for ax, (key, title) in zip(axes[1], panels):
        before = [d["before"].get(key, np.nan) for _, d in sets]
        after = [d["after"].get(key, np.nan) for _, d in sets]
        ax.bar(x - 0.2, before, 0.4, label="fitted (Alg. 1)", color="C0")
        ax.bar(x + 0.2, after, 0.4, label="refined", color="C1")
        for xi, b, a in zip(x, before, after):
            ax.text(xi - 0.2, b, f"{b:.3g}", ha="center", va="bottom", fontsize=7)
            ax.text(xi + 0.2, a, f"{a:.3g}", ha="center", va="bottom", fontsize=7)
        if key == "ade_m":
            cv = [d["before"].get("cv_ade_m", np.nan) for _, d in sets]
            ax.scatter(x, cv, marker="_", s=900, linewidths=2, color="k", zorder=3,
                       label="constant velocity")
            ax.legend(fontsize=8)
        ax.set_xticks(x, [n for n, _ in sets], fontsize=8)
        ax.set_title(f"held-out {title}")
    axes[1, 0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_refine_report(out_dir, figures_dir, quick: bool = False, data_root=None,
                      demos_dir=None) -> dict:
    """Write ``out_dir/refine.json``, ``out_dir/real_eval.json`` (when the GPS data folder is
    present) and ``figures_dir/refine.png``; returns the refine.json payload.

    Synthetic scenarios: configs/left_turn.toml and configs/lane_change.toml (demonstrations
    reused from ``demos_dir``, default ``out_dir``, when ``jaxrisk reproduce`` saved them
    there). Real data: :func:`jaxrisk.data.real_eval.real_eval` on ``data_root`` (default: its DATA_ROOT).
    """
    # Imported here: jaxrisk.data.real_eval builds on this module.
    from ..config import load_config
    from ..data import real_eval as real

    t_start = time.perf_counter()
    out_dir, figures_dir = Path(out_dir), Path(figures_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = QUICK if quick else FULL
    report = {"settings": settings._asdict(), "objective": "maneuver NLL + per-step future "
              "mixture NLL (nats), see jaxrisk.intent.refine", "datasets": {}}
    for name in SCENARIOS:
        cfg = load_config(CONFIG_DIR / f"{name}.toml")
        n = settings.per_maneuver or cfg.experiment.demos_per_maneuver
        demos = _config_demos(cfg, cfg.experiment.demo_seed, n, demos_dir or out_dir)
        heldout = _config_demos(cfg, cfg.experiment.heldout_seed, n, None)
        report["datasets"][name] = synthetic_refinement(cfg, demos, heldout, settings)
    root = Path(data_root) if data_root is not None else real.DATA_ROOT
    if real.data_available(root):
        result = real.real_eval(root, quick=quick, seed=settings.seed)
        real.write_json(out_dir / "real_eval.json", result)
        pooled = result["models"]
        report["datasets"]["gps_lane_changes"] = {
            "refine": result["refine"], "before": pooled["before"]["all"],
            "after": pooled["after"]["all"], "windows": result["windows"]}
        report["real_by_time"] = real.accuracy_curves(result)
    else:
        report["real_skipped"] = f"{root} not found: real-data evaluation skipped"
        print(report["real_skipped"])
    report["wall_s"] = round(time.perf_counter() - t_start, 1)
    (out_dir / "refine.json").write_text(json.dumps(report, indent=2))
    plot_report(report, figures_dir / "refine.png")
    for name, d in report["datasets"].items():
        b, a = d["before"], d["after"]
        print(f"{name}: " + ", ".join(f"{k} {b.get(k, float('nan')):.3f} -> "
                                      f"{a.get(k, float('nan')):.3f}" for k in METRICS))
    print(f"wrote {out_dir / 'refine.json'} and {figures_dir / 'refine.png'} "
          f"in {report['wall_s']} s")
    return report


# --- command line --------------------------------------------------------------------------------


def _cmd_refine(args) -> int:
    from ..config import load_config
    from ..world.demos import load_demonstrations
    from .from_config import demos_from_tracks, fit_library, horizon_steps
    from .tubes import load_library, save_library

    if args.report:
        run_refine_report(args.report, args.figures, quick=args.quick)
        return 0
    if not args.config or not args.out:
        raise SystemExit("jaxrisk refine: --config and --out are required without --report")
    cfg = load_config(args.config)
    e, i = cfg.experiment, cfg.intent
    if args.tracks:
        demos = demos_from_tracks(cfg, args.tracks, args.frame)
    elif args.demos:
        demos = load_demonstrations(args.demos)
    else:
        demos = _config_demos(cfg, e.demo_seed, e.demos_per_maneuver, None)
    lib = load_library(args.library) if args.library else fit_library(cfg, demos)
    w, h = i.window, horizon_steps(cfg)
    train_idx, val_idx = split_groups(np.arange(len(demos.lengths)), args.val_fraction, args.seed)
    train = make_windows(demos.subset(train_idx), w, h, args.stride)
    val = make_windows(demos.subset(val_idx), w, h, args.stride)
    refined, report = refine(lib, train, val, steps=args.steps, lr=args.lr, seed=args.seed,
                             patience=args.patience, successors=list(i.successors),
                             init_switch_prob=i.switch_prob, scheme=i.scheme,
                             batch_size=args.batch_size, eval_every=args.eval_every)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_library(out, refined)
    sidecar = out.with_suffix(".json")
    sidecar.write_text(json.dumps(report.summary(), indent=2))
    print(f"wrote {out} (refined library) and {sidecar} (report: temperature "
          f"{report.temperature:.3f}, switch_prob {report.switch_prob:.4f}); validation "
          f"objective {report.val_loss[0]:.4f} -> {report.val_loss.min():.4f} at step "
          f"{report.best_step}; {report.steps_per_s:.1f} steps/s, "
          f"{report.windows_per_s:.0f} windows/s")
    return 0


def add_refine_command(subparsers) -> None:
    """``jaxrisk refine``: refine a scenario's tubes (or, with --report, the whole report)."""
    s = subparsers.add_parser("refine", help="refine flow tubes with optax (differentiable "
                              "recognizer and predictor)")
    s.add_argument("--config", help="scenario TOML")
    s.add_argument("--out", help="refined library (.npz); the report goes next to it (.json)")
    s.add_argument("--demos", default=None, help="demonstrations .npz (default: generate the "
                   "config's demo_seed demonstrations)")
    s.add_argument("--tracks", default=None, help="recorded tracks CSV (track_id,t,x,y,label) "
                   "instead of demonstrations")
    s.add_argument("--frame", default="world", choices=["world", "road"], help="coordinates of --tracks")
    s.add_argument("--pfts", "--library", dest="library", default=None,
                   help="start from this library .npz (default: fit the demonstrations or tracks)")
    s.add_argument("--steps", type=argtypes.positive_int, default=FULL.steps)
    s.add_argument("--lr", type=argtypes.positive_float, default=FULL.lr)
    s.add_argument("--seed", type=int, default=FULL.seed)
    s.add_argument("--patience", type=argtypes.positive_int, default=FULL.patience)
    s.add_argument("--batch-size", type=argtypes.positive_int, default=FULL.batch_size)
    s.add_argument("--eval-every", type=argtypes.positive_int, default=FULL.eval_every)
    s.add_argument("--stride", type=argtypes.positive_int, default=FULL.stride)
    s.add_argument("--val-fraction", type=argtypes.open_fraction, default=FULL.val_fraction)
    s.add_argument("--report", default=None, help="instead: write refine.json and "
                   "real_eval.json to this directory")
    s.add_argument("--figures", default="figures", help="with --report: figure directory")
    s.add_argument("--quick", action="store_true", help="with --report: a small smoke run")
    s.set_defaults(func=_cmd_refine)
