"""Scores of the recognizer and predictor against true maneuvers and futures.

Definitions shared by ``intent.json``, refinement and the real-data evaluation: ADE/FDE of the
probability-weighted mixture mean, NLL per position under the mixture renormalised over the
kept branches, Brier score (sum over maneuvers of (p_M - 1[M true])^2), and the errors of two
constant-velocity baselines (:func:`constant_velocity`): from the last two observed points, and
from the window's mean velocity (smoothed), so that a predictor is compared with the stronger.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.scipy.special import logsumexp

from . import predict as pr
from .filter import IntentModel, window_posterior
from .likelihood import gaussian_logpdf
from .windows import Windows

EVAL_CHUNK = 256
"""Windows per compiled call of :func:`window_outcomes`."""


def constant_velocity(window, steps, smoothed: bool = False):
    """Constant-velocity extrapolation from the newest point of window (..., w, 2) at ``steps``
    (h, 1) control periods ahead -> (..., h, 2), for NumPy or JAX arrays. Velocity per period:
    the last two points' difference, or (``smoothed``) the window's mean, (newest - oldest) / (w - 1),
    which averages out the single-period jitter of a maneuver's start and of recorded positions."""
    newest = window[..., -1:, :]
    if smoothed:
        velocity = (newest - window[..., :1, :]) / (window.shape[-2] - 1)
    else:
        velocity = newest - window[..., -2:-1, :]
    return newest + steps * velocity


def pair_metrics(pred: pr.Prediction, window, future, key, k_samples: int):
    """Errors of one prediction against the true future (h, 2).

    Returns (err_mean (h,), err_samples (k, h), nll (h,), err_cv (h,), err_cv_smoothed (h,)).
    """
    weight = pred.prob / jnp.sum(pred.prob)
    mean = jnp.einsum("s,sha->ha", weight, pred.mean)
    err_mean = jnp.linalg.norm(mean - future, axis=-1)
    samples = pr.sample_trajectories(key, pred, k_samples)
    err_samples = jnp.linalg.norm(samples - future, axis=-1)
    resid = future[None] - pred.mean                                       # (S, h, 2)
    logpdf = gaussian_logpdf(resid, pred.chol)
    logw = jnp.where(weight > 0, jnp.log(jnp.where(weight > 0, weight, 1.0)), -jnp.inf)
    nll = -jax.nn.logsumexp(logw[:, None] + logpdf, axis=0)
    steps = jnp.arange(1, future.shape[0] + 1, dtype=future.dtype)[:, None]
    err_cv, err_cv_smoothed = (jnp.linalg.norm(constant_velocity(window, steps, smooth) - future, axis=-1)
                               for smooth in (False, True))
    return err_mean, err_samples, nll, err_cv, err_cv_smoothed


@struct.dataclass
class Outcomes:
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


_future_tables = jax.jit(pr.future_tables, static_argnums=(1, 2))
"""One compiled roll-out of the futures per (model structure, horizon, covariance mode)."""


@functools.partial(jax.jit, static_argnames=("horizon", "scheme", "max_branches"))
def _outcomes(model: IntentModel, fut: pr.FutureTables, obs, future, traffic, horizon: int, scheme: str,
              eps: float, max_branches: int) -> Outcomes:
    key = jax.random.PRNGKey(0)  # _pair_metrics also draws samples; they are not used here

    def one(o, f, tr):
        log_post = window_posterior(model, o, scheme)
        pred = pr.predict_branches(model, log_post, o, horizon, eps, max_branches, tr).dense(fut)
        err_mean, _, nll, err_cv, _ = pair_metrics(pred, o, f, key, 1)
        return Outcomes(log_probs=logsumexp(log_post, axis=-1), err_mean=err_mean, nll=nll, err_cv=err_cv)

    return jax.vmap(one)(obs, future, traffic)


def window_outcomes(model: IntentModel, windows: Windows, *, scheme: str = "window",
                    eps: float = 1e-4, max_branches: int = 32,
                    cov_mode: str = "displacement") -> Outcomes:
    """Run the recognizer (posterior, pruned hybrid prediction) on every window.

    The future tables are rolled out once, and the windows go through one compiled call per
    ``EVAL_CHUNK`` (the last chunk padded) from a host loop. Inside one ``lax.map`` this
    evaluation hung now and then in ``jaxrisk reproduce`` (every XLA thread waiting on a futex,
    no CPU used; about one run in two of the refinement stage, not diagnosed further). A model
    that reads the traffic (:func:`jaxrisk.intent.predict.reads_traffic`) reads
    ``windows.traffic`` (None: no other vehicle)."""
    dtype = model.lib.mean.dtype
    fut = _future_tables(model, windows.horizon, cov_mode)
    obs, future = np.asarray(windows.obs, dtype), np.asarray(windows.future, dtype)
    traffic = windows.traffic if pr.reads_traffic(model) else None
    n = len(obs)
    parts = []
    for start in range(0, n, EVAL_CHUNK):
        idx = np.minimum(np.arange(start, start + EVAL_CHUNK), n - 1)
        rows = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[idx]), traffic)
        out = _outcomes(model, fut, jnp.asarray(obs[idx]), jnp.asarray(future[idx]), rows, windows.horizon, scheme,
                        eps, max_branches)
        parts.append(jax.tree.map(lambda x: np.asarray(x)[:min(EVAL_CHUNK, n - start)], out))
    return jax.tree.map(lambda *p: jnp.asarray(np.concatenate(p)), *parts)


def confusion_matrix(pred, label, num_classes: int) -> np.ndarray:
    """(M, M) int64 counts: row = true maneuver, column = predicted."""
    out = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(out, (np.asarray(label, np.int64), np.asarray(pred, np.int64)), 1)
    return out


def recalls(pred, label, num_classes: int) -> list[float | None]:
    """Per-maneuver recall (fraction of its windows predicted as it); None where a maneuver
    has no window."""
    conf = confusion_matrix(pred, label, num_classes)
    support = conf.sum(1)
    return [float(conf[m, m] / support[m]) if support[m] else None for m in range(num_classes)]


def balanced_accuracy(pred, label, num_classes: int) -> float:
    """Mean of the per-maneuver recalls over the maneuvers present in ``label``."""
    r = [v for v in recalls(pred, label, num_classes) if v is not None]
    return float(np.mean(r)) if r else float("nan")


def classification_summary(probs, label, log_probs=None) -> dict:
    """accuracy, balanced accuracy (mean per-maneuver recall over the maneuvers present),
    Brier (sum over maneuvers of (p_M - 1[M true])^2) and, given log_probs, maneuver NLL
    (-log p(M true)), means over windows; probs (N, M), label (N,)."""
    probs, label = np.asarray(probs, np.float64), np.asarray(label)
    onehot = np.eye(probs.shape[1])[label]
    pred = probs.argmax(1)
    out = {"accuracy": float(np.mean(pred == label)),
           "balanced_accuracy": balanced_accuracy(pred, label, probs.shape[1]),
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
    for field in dataclasses.fields(out):
        name, x = field.name, getattr(out, field.name)
        if np.isnan(np.asarray(x)).any():
            raise FloatingPointError(f"{what}: {name} contains NaN")
