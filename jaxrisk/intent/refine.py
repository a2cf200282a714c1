"""Differentiable refinement of flow tubes with optax.

Alg. 1 fits tubes by moments of DTW-aligned demonstrations; nothing in it looks at how well
the recognizer then classifies or predicts. :func:`refine` tunes a fitted library by
gradient descent on exactly that.

Training data (:func:`jaxrisk.intent.windows.make_windows`): triples cut from labelled demonstrations or tracks,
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
log T and logit(switch_prob); with an along-road speed model (``speed``,
:mod:`jaxrisk.intent.longitudinal`) also its parameters (:class:`AlongParams`: the spread, the
linear gain, the car-following law's A, b, T, s0), d then being the tubes' across-road
displacement plus the model's along-road motion and C its covariance, exactly as the predictor
uses them. The switch probability only enters the recursive scheme (the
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

Evaluation lives in :mod:`jaxrisk.intent.metrics` (the definitions of ``intent.json``).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.scipy.special import logsumexp

from . import longitudinal as lg
from . import predict as pr
from .filter import (WINDOW_SCHEMES, IntentModel, Transitions, make_intent_model, temper_model,
                     window_posterior)
from .likelihood import gaussian_logpdf, likelihood_tables
from .tubes import TubeLibrary, validate_library
from .windows import Windows

OPTIMIZERS = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd,
              "rmsprop": optax.rmsprop}
# The fitted covariance minus the floor is singular at clock 0 (every demonstration starts at
# the origin); its Cholesky factor starts from this fraction of the floor instead of 0.
_JITTER_FRACTION = 1e-4
_VAL_CHUNK = 256
"""Validation windows per batch of the validation objective."""


# --- parameters ----------------------------------------------------------------------------------


@struct.dataclass
class TubeParams:
    """Free parameters of a library (M maneuvers, L clocks); a pytree for optax.

    Fields:
      mean:          (M, L, 2) float32, tube means (m); clock 0 and padding are overwritten.
      cov_log_diag:  (M, L, 2) float32, log of the Cholesky diagonal of Sigma - floor I.
      cov_off:       (M, L) float32, its (1, 0) entry.
      disp_log_diag: (M, L, L, 2) float32, the same for disp_cov[a, c]; only a <= c is read.
      disp_off:      (M, L, L) float32.
      log_temperature: () float32, log T of the likelihood temperature.
      switch_logit:  () float32, logit of the per-step switch probability.
      along:         :class:`AlongParams` of the along-road model refined with the tubes, or
                     None (the tubes' own along-road motion).
    """

    mean: jax.Array
    cov_log_diag: jax.Array
    cov_off: jax.Array
    disp_log_diag: jax.Array
    disp_off: jax.Array
    log_temperature: jax.Array
    switch_logit: jax.Array
    along: AlongParams | None = None


@struct.dataclass
class AlongParams:
    """Free parameters of an along-road model (:class:`jaxrisk.intent.longitudinal.SpeedModel`).

    Fields:
      log_var:    (M, h) float32, log(along_var - cov_floor): the spread stays above the floor.
      gain:       (w - 2, h) float32, the ``fitted_linear`` gain, or None (``observed_speed``).
      log_follow: (4,) float32, log of the car-following law's (A, b, T, s0), or None (no law).
    """

    log_var: jax.Array
    gain: jax.Array | None = None
    log_follow: jax.Array | None = None


def along_params(speed: lg.SpeedModel, floor: float) -> AlongParams:
    """Parameters reproducing ``speed`` (to within the jitter where its spread is at the floor)."""
    excess = jnp.maximum(speed.along_var - floor, _JITTER_FRACTION * floor)
    follow = None if speed.follow is None else jnp.log(
        jnp.stack([getattr(speed.follow, k) for k in lg.FOLLOW_PARAMS]))
    return AlongParams(log_var=jnp.log(excess), gain=speed.gain, log_follow=follow)


def speed_of(along: AlongParams, base: lg.SpeedModel, floor: float) -> lg.SpeedModel:
    """The speed model of ``along`` with ``base``'s structure (window counts, lanes, statics)."""
    follow = base.follow
    if follow is not None:
        follow = follow.replace(**{k: jnp.exp(along.log_follow[i]) for i, k in enumerate(lg.FOLLOW_PARAMS)})
    return base.replace(along_var=floor + jnp.exp(along.log_var), gain=along.gain, follow=follow)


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


def init_params(lib: TubeLibrary, switch_prob: float = 0.0, temperature: float = 1.0,
                speed: lg.SpeedModel | None = None) -> TubeParams:
    """Parameters reproducing ``lib`` (to within the jitter at singular clocks), and ``speed``
    when given (:func:`along_params`).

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
                      switch_logit=jnp.asarray(np.log(p / (1.0 - p)), dtype),
                      along=None if speed is None else along_params(speed, floor))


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
                  short_rule: str, cov_source: str, speed=None) -> IntentModel:
    """The IntentModel of make_intent_model, built from traced values (no host checks)."""
    model = IntentModel(lib=lib, window=likelihood_tables(lib, window, short_rule, cov_source),
                        pair=likelihood_tables(lib, 2, short_rule, cov_source),
                        trans=Transitions(successor=successor, switch_prob=switch_prob), speed=speed)
    return temper_model(model, temperature)


# --- objective -----------------------------------------------------------------------------------


@struct.dataclass
class ObjectiveSums:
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


def _window_terms(model: IntentModel, fut: pr.FutureTables, obs, label, future, mask, traffic,
                  scheme: str):
    log_post = window_posterior(model, obs, scheme)
    maneuver_nll = -logsumexp(log_post[label])
    h = fut.disp.shape[2]
    if model.speed is None:
        motion = pr.cruise_motion(model.lib, obs, h)
    else:
        motion = lg.speed_motion(model.lib, model.speed, obs, h, traffic)
        motion = motion[:, None] if motion.ndim == 3 else motion      # traffic: a row per maneuver
    resid = future[None, None] - (obs[-1] + (fut.disp + motion))                     # (M, L, h, 2)
    mix = logsumexp(log_post[..., None] + gaussian_logpdf(resid, fut.chol), axis=(0, 1))
    count = jnp.sum(mask)
    future_nll = -jnp.sum(jnp.where(mask, mix, 0.0)) / jnp.maximum(count, 1)
    return maneuver_nll, future_nll, count > 0


def objective_sums(params: TubeParams, base: TubeLibrary, successor, windows: Windows, weight,
                   speed: lg.SpeedModel | None = None, *, scheme: str = "window",
                   short_rule: str = "extrapolate", cov_source: str = "displacement",
                   cov_mode: str = "displacement") -> ObjectiveSums:
    """Weighted objective sums of ``windows`` (a batch, leading axis N; weight (N,)).

    Pure and jittable in params, the base library's arrays, successor (M,) int32, the windows
    and ``speed`` (the along-road model whose structure ``params.along`` fills; None with
    ``params.along`` None); vmapped over windows.
    """
    lib = params_to_library(params, base)
    along = None if params.along is None else speed_of(params.along, speed, base.cov_floor)
    model = _traced_model(lib, successor, switch_prob_of(params), temperature_of(params),
                          windows.obs.shape[1], short_rule, cov_source, along)
    fut = pr.future_tables(model, windows.future.shape[1], cov_mode)
    terms = jax.vmap(_window_terms, in_axes=(None, None, 0, 0, 0, 0, 0, None))
    man, fut_nll, has = terms(model, fut, windows.obs, windows.label, windows.future,
                              windows.future_mask, windows.traffic, scheme)
    w_future = weight * has
    return ObjectiveSums(maneuver_nll=jnp.sum(weight * man), weight=jnp.sum(weight),
                         future_nll=jnp.sum(w_future * fut_nll), future_weight=jnp.sum(w_future))


def objective(params: TubeParams, base: TubeLibrary, successor, windows: Windows, speed=None,
              **kwargs):
    """(objective, (maneuver term, future term)) of a batch of windows, equal weights;
    kwargs are :func:`objective_sums`' recognizer settings."""
    weight = jnp.ones(windows.label.shape, params.mean.dtype)
    total, man, fut = combine(objective_sums(params, base, successor, windows, weight, speed, **kwargs))
    return total, (man, fut)


def device_windows(w: Windows, dtype=jnp.float32) -> Windows:
    """``w`` as JAX arrays, positions (and the traffic's states) in ``dtype`` (float64 for
    gradient checks)."""
    cast = lambda x: jnp.asarray(x, dtype if np.issubdtype(np.asarray(x).dtype, np.floating) else None)
    return Windows(obs=jnp.asarray(w.obs, dtype), label=jnp.asarray(w.label, jnp.int32),
                   future=jnp.asarray(w.future, dtype),
                   future_mask=jnp.asarray(w.future_mask, bool),
                   demo=jnp.asarray(w.demo, jnp.int32), end=jnp.asarray(w.end, jnp.int32),
                   traffic=jax.tree.map(cast, w.traffic))


def _chunked(w: Windows, chunk: int):
    """Windows padded to a multiple of ``chunk`` and reshaped (C, chunk, ...), with weights."""
    n = w.label.shape[0]
    size = -(-n // chunk) * chunk
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], size - n, axis=0)])
    padded = jax.tree.map(lambda x: pad(np.asarray(x)), w)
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
      stop_reason:    str, why the run ended: "early_stopping" (``patience`` evaluations
                      without improvement) or "step_cap" (``steps`` reached first).
      class_weight:   str, the window weighting (:class:`jaxrisk.options.ClassWeight`).
      class_counts:   list of int, training windows per maneuver.
      val_accuracy, val_balanced_accuracy: [fitted, returned] most-likely-maneuver accuracy
                      and balanced accuracy on the validation windows.
      along:          the along-road model refined with the tubes (:func:`along_summary` of
                      the fitted and the returned one), or {} without one.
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
    stop_reason: str = "step_cap"
    class_weight: str = "none"
    class_counts: tuple = ()
    val_accuracy: tuple = ()
    val_balanced_accuracy: tuple = ()
    along: dict = {}

    def summary(self) -> dict:
        """JSON-ready dict (curves as lists)."""
        out = {}
        for k, v in self._asdict().items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else (list(v) if isinstance(v, tuple) else v)
        return out

    def stop_text(self) -> str:
        """One line: where the run stopped and why."""
        if self.stop_reason == "early_stopping":
            return (f"stopped early at step {self.steps}: no validation improvement in the last "
                    f"evaluations since step {self.best_step}")
        still = ("the validation objective was still improving (best at the last evaluation): "
                 "more --steps may help" if self.best_step == self.steps else
                 f"best at step {self.best_step}")
        return f"stopped at the step cap ({self.steps} steps), not by early stopping; {still}"


def _labels(temperature: bool, switch_prob: bool):
    """optax labels of a TubeParams (a function of it: the along-road part varies)."""
    train = lambda on: "train" if on else "freeze"

    def labels(params: TubeParams) -> TubeParams:
        return jax.tree.map(lambda _: "train", params).replace(
            log_temperature=train(temperature), switch_logit=train(switch_prob))

    return labels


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


def _weighted_objective(params, base, successor, windows, weight, speed, **kwargs):
    total, man, fut = combine(objective_sums(params, base, successor, windows, weight, speed, **kwargs))
    return total, (man, fut)


def _train_chunk(params, opt_state, start, key, train: Windows, train_weight, lib, successor, speed, *,
                 tx, n_train: int, batch: int, eval_every: int, settings: tuple):
    """``eval_every`` optimizer steps from step ``start``: (params, opt_state, losses)."""

    def body(carry, step):
        p, state = carry
        idx = jax.random.choice(jax.random.fold_in(key, step), n_train, (batch,), replace=False)
        (loss, _), grads = jax.value_and_grad(_weighted_objective, has_aux=True)(
            p, lib, successor, jax.tree.map(lambda x: x[idx], train), train_weight[idx], speed,
            **dict(settings))
        updates, state = tx.update(grads, state, p)
        return (optax.apply_updates(p, updates), state), loss

    (params, opt_state), losses = jax.lax.scan(body, (params, opt_state),
                                               start + jnp.arange(eval_every))
    return params, opt_state, losses


def _validation(params, val: Windows, val_weight, lib, successor, speed, *, settings: tuple):
    """combine() of the objective sums over chunked validation windows."""
    sums = jax.lax.map(lambda bw: objective_sums(params, lib, successor, bw[0], bw[1], speed,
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


def class_weights(label, num_classes: int, rule: str) -> np.ndarray:
    """(N,) float32 window weights: ones (rule "none"), or N / (K * n_c) for a window of a
    maneuver with n_c windows among the K maneuvers present (rule "balanced"), so that every
    maneuver present carries the same total weight and the weights average 1."""
    label = np.asarray(label, np.int64)
    if rule == "none":
        return np.ones(len(label), np.float32)
    if rule != "balanced":
        raise ValueError(f"class_weight must be 'none' or 'balanced', got {rule!r}")
    counts = np.bincount(label, minlength=num_classes).astype(np.float64)
    present = int((counts > 0).sum())
    return (len(label) / (present * counts[label])).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("scheme",))
def _posteriors(model: IntentModel, obs, scheme: str):
    return jax.lax.map(lambda o: logsumexp(window_posterior(model, o, scheme), axis=-1), obs,
                       batch_size=_VAL_CHUNK)


def _classification(model: IntentModel, windows: Windows, scheme: str) -> tuple[float, float]:
    """(accuracy, balanced accuracy) of the most likely maneuver on ``windows``."""
    from .metrics import balanced_accuracy

    pred = np.asarray(_posteriors(model, jnp.asarray(windows.obs, model.lib.mean.dtype),
                                  scheme)).argmax(1)
    label = np.asarray(windows.label)
    return float(np.mean(pred == label)), balanced_accuracy(pred, label, model.lib.num_maneuvers)


def _quiet_bar(total: int, desc: str, progress: bool | None):
    import sys

    from tqdm import tqdm

    disable = (not sys.stderr.isatty()) if progress is None else not progress
    return tqdm(total=total, desc=desc, unit="step", disable=disable, dynamic_ncols=True,
                leave=False)


def refine(lib: TubeLibrary, train_windows: Windows, val_windows: Windows, *, steps: int = 600,
           lr: float = 0.05, optimizer="adam", seed: int = 0, patience: int = 5,
           temperature: bool = True, switch_prob: bool = False,
           successors: Sequence[int | str] | Mapping[str, str] | None = None,
           init_switch_prob: float = 0.0, scheme: str = "window",
           short_rule: str = "extrapolate", cov_source: str = "displacement",
           cov_mode: str = "displacement", batch_size: int = 128, eval_every: int = 20,
           clip_norm: float = 10.0, class_weight: str = "none",
           init_temperature: float | None = None, progress: bool | None = None,
           speed: lg.SpeedModel | None = None) -> tuple[TubeLibrary, RefineReport]:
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
      class_weight: "none" (every window weighs 1) or "balanced" (:func:`class_weights`,
        applied to the training batches and, with the validation windows' own counts, to the
        validation objective used for early stopping).
      init_temperature: starting likelihood temperature; None: ``lib.temperature`` (1 for a
        fitted library, the stored value for a refined one).
      progress: a progress bar on stderr (None: only on a terminal).
      speed: an along-road model (:class:`jaxrisk.intent.longitudinal.SpeedModel`, e.g. fitted
        on the training windows) refined with the tubes: its spread, its linear gain and its
        car-following law's four parameters (the ``traffic`` model needs the windows'
        ``traffic``). None: the tubes' own along-road motion.
    Returns:
      (refined TubeLibrary carrying its temperature, its switch probability when learned,
      and with ``speed`` the refined along-road model (``along``); RefineReport). Raises
      FloatingPointError when the objective becomes non-finite.
    """
    if scheme not in WINDOW_SCHEMES:
        raise ValueError(f"scheme must be one of {WINDOW_SCHEMES}, got {scheme!r}")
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
    if speed is not None:
        _check_speed(lib, speed, train_windows, val_windows)
    # make_intent_model validates the window length against the tubes for this short_rule.
    base_model = make_intent_model(lib, train_windows.window, successors=successors,
                                   switch_prob=init_switch_prob, short_rule=short_rule,
                                   cov_source=cov_source)
    successor = base_model.trans.successor
    settings = (("cov_mode", cov_mode), ("cov_source", cov_source), ("scheme", scheme),
                ("short_rule", short_rule))
    t_init = lib.temperature if init_temperature is None else float(init_temperature)
    params = init_params(lib, init_switch_prob, t_init, speed)
    m = lib.num_maneuvers
    train_weight = jnp.asarray(class_weights(train_windows.label, m, class_weight))
    val_class_weight = class_weights(val_windows.label, m, class_weight)
    tx = make_optimizer(optimizer, lr, temperature, switch_prob, clip_norm)
    opt_state = tx.init(params)

    n_train = len(train_windows.label)
    batch = min(batch_size, n_train)
    train = device_windows(train_windows)
    val, val_weight = _chunked(val_windows, min(_VAL_CHUNK, len(val_windows.label)))
    if class_weight != "none":
        padded = np.zeros(val_weight.size, np.float32)
        padded[: len(val_class_weight)] = val_class_weight
        val_weight = val_weight * jnp.asarray(padded.reshape(val_weight.shape))
    key = jax.random.PRNGKey(seed)
    chunk_c, t_chunk = _compiled(
        _train_chunk, dict(tx=tx, n_train=n_train, batch=batch, eval_every=eval_every,
                           settings=settings),
        params, opt_state, jnp.int32(0), key, train, train_weight, lib, successor, speed)
    val_c, t_val = _compiled(_validation, dict(settings=settings), params, val, val_weight, lib,
                             successor, speed)
    compile_s = t_chunk + t_val

    def val_now(p):
        out = tuple(float(x) for x in val_c(p, val, val_weight, lib, successor, speed))
        if not np.all(np.isfinite(out)):
            raise FloatingPointError(f"validation objective is {out[0]} at step {done}")
        return out

    done, train_s = 0, 0.0
    best_params, best_step = params, 0
    evals, losses = [(0,) + val_now(params)], []
    best = evals[0][1]
    since_best = 0
    bar = _quiet_bar(steps, "refine", progress)
    while done < steps and since_best < patience:
        t0 = time.perf_counter()
        params, opt_state, chunk_losses = chunk_c(params, opt_state, jnp.int32(done), key, train,
                                                  train_weight, lib, successor, speed)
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
        bar.update(eval_every)
        bar.set_postfix(train=f"{float(chunk_losses.mean()):.3f}", val=f"{evals[-1][1]:.3f}",
                        best=f"{best:.3f}")
    bar.close()

    t_best = float(temperature_of(best_params))
    s_best = float(switch_prob_of(best_params)) if switch_prob else init_switch_prob
    refined = lib if best_step == 0 else params_to_library(best_params, lib)
    refined = refined.replace(temperature=t_best,
                              switch_prob=s_best if switch_prob else lib.switch_prob)
    along = {}
    if speed is not None:
        best_speed = speed if best_step == 0 else speed_of(best_params.along, speed, lib.cov_floor)
        refined = refined.replace(along=best_speed)
        along = {"fitted": along_summary(speed, lib), "refined": along_summary(best_speed, lib)}
    validate_library(refined)
    before = _classification(tempered_intent_model(lib, train_windows.window, successors,
                                                   init_switch_prob, t_init, short_rule,
                                                   cov_source), val_windows, scheme)
    after = _classification(tempered_intent_model(refined, train_windows.window, successors,
                                                  s_best, t_best, short_rule, cov_source),
                            val_windows, scheme)
    ev = np.asarray(evals, np.float64)
    report = RefineReport(
        steps=done, best_step=best_step, train_loss=np.concatenate(losses),
        eval_step=ev[:, 0].astype(np.int64), val_loss=ev[:, 1], val_maneuver=ev[:, 2],
        val_future=ev[:, 3],
        temperature=t_best, switch_prob=s_best,
        stopped_early=done < steps, batch_size=batch, n_train=n_train,
        n_val=len(val_windows.label), compile_s=compile_s, train_s=train_s,
        steps_per_s=done / train_s, windows_per_s=done * batch / train_s,
        stop_reason="early_stopping" if done < steps else "step_cap",
        class_weight=str(class_weight),
        class_counts=tuple(int(c) for c in np.bincount(train_windows.label, minlength=m)),
        val_accuracy=(before[0], after[0]), val_balanced_accuracy=(before[1], after[1]),
        along=along)
    return refined, report


def _check_speed(lib: TubeLibrary, speed: lg.SpeedModel, *windows: Windows) -> None:
    w, h = windows[0].window, windows[0].horizon
    if speed.along_var.shape != (lib.num_maneuvers, h):
        raise ValueError(f"the along-road model's spread has shape {tuple(speed.along_var.shape)}, "
                         f"the windows need ({lib.num_maneuvers}, {h})")
    if speed.gain is not None:
        lg.check_gain(speed, w, h)
    if speed.follow is not None and any(win.traffic is None for win in windows):
        raise ValueError("the traffic along-road model needs the other vehicles of every window "
                         "(Windows.traffic)")


def along_summary(speed: lg.SpeedModel, lib: TubeLibrary) -> dict:
    """JSON-ready: the model's kind, its along-road standard deviation at the horizon per
    maneuver (m), the gain's Frobenius norm and the law's parameters."""
    out = {"kind": lg.speed_kind(speed),
           "along_sd_at_horizon_m": dict(zip(lib.names, np.sqrt(np.asarray(speed.along_var)[:, -1]).tolist()))}
    if speed.gain is not None:
        out["gain_norm"] = float(np.linalg.norm(np.asarray(speed.gain)))
    if speed.follow is not None:
        out["follow"] = {k: float(getattr(speed.follow, k)) for k in lg.FOLLOW_PARAMS}
    return out


def refined_model(lib: TubeLibrary, report: RefineReport, window: int, successors=None,
                  short_rule: str = "extrapolate", cov_source: str = "displacement"
                  ) -> IntentModel:
    """The recognizer of a refinement: its library, temperature and switch probability, and
    the along-road model refined with it (``lib.along``)."""
    model = tempered_intent_model(lib, window, successors, report.switch_prob,
                                  report.temperature, short_rule, cov_source)
    return model.replace(speed=lib.along)


