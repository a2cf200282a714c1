"""PFT window likelihood (paper eq. 5), in log space, for every discrete state (M, i) at once.

A window holds the last w observed positions ``o_0..o_{w-1}`` (newest last, world frame).
For state (M, i) the window is shifted so its newest point sits on mu[M][i],
``o'_j = o_j - o_{w-1} + mu[M][i]``, and

    log p(window | M, i) = sum_j log N(o'_j | mu[M][k_j], C[M][i, j]),   k_j = i - w + 1 + j.

Covariance ``cov_source``:

* ``"displacement"`` (default): C = disp_cov[M][i, k_j] = Cov(x_k - x_i) across the aligned
  demonstrations. The shift puts the newest point on mu[M][i], i.e. it conditions on where
  the vehicle is now, so what remains random is each older point's displacement from it.
  With the marginal covariance instead, a tube's early clocks (all demonstrations start at
  the origin, so Sigma is near the floor) carry far sharper densities than its late ones
  and every cruising window is drawn to the first clocks of whichever maneuver starts by
  cruising, which costs accuracy, FDE and NLL on held-out drivers (README, *Intent recognition*).
* ``"marginal"``: C = Sigma[M][k_j], eq. 5 as printed.
* ``"across"`` (cruise-frame libraries): the displacement covariance's across-road part alone,
  n' C n with n the normal to the road axis, a one-dimensional Gaussian of each point's offset
  n . d across the road. In the cruise frame the
  along-road part of a tube is the mean of how its demonstration drivers sped up or slowed
  down for their own traffic, and the along-road model (:mod:`jaxrisk.intent.longitudinal`)
  replaces it for prediction; left in the likelihood it outvotes the lateral evidence (a lane
  changer that holds its speed while it drifts half a metre toward the next lane is scored
  -30 nats along the road at ``change_right``'s moving clocks, where demonstrators slowed by
  1.3 m over the window, and 0 across; README, *Experiments*).

Clocks with fewer than w predecessors (i < w - 1, so some k_j < 0) need a rule for where
the vehicle was before its maneuver began:

* ``"extrapolate"`` (default): it was cruising into the maneuver: the tube's first clocks
  reflected through its start point, mean 2 mu[M][0] - mu[M][-k] and covariance
  Sigma[M][-k] for k < 0 (clipped to the tube's last clock; with displacement covariances,
  disp_cov[M][0, -k] + disp_cov[M][0, i], the reflected deviation before the start and the
  deviation since, taken as independent). This is exact for a maneuver
  that begins at constant velocity, as every maneuver of this project does, and the world
  fills an agent's history before t = 0 with that same constant-velocity motion, so an
  agent at clock i < w - 1 is scored as fairly as one at a later clock. (Reflection rather
  than extrapolating mu[M][1] - mu[M][0]: it uses the tube's whole initial motion, not one
  noisy difference, and matches the mirrored covariance.)
* ``"exclude"``: such states get -inf; a w-point window can only be explained by clocks with
  w clocks of tube behind them (no assumption, but early clocks can never be recognised).
* ``"clamp"``: k_j is clamped to 0 (mu[M][0], Sigma[M][0]): the vehicle stood at the start
  point before the maneuver. It matches edge-padded histories (:func:`pad_history`) of
  vehicles starting from rest, but explains any stationary window perfectly by clock 0 of
  every maneuver (Sigma[M][0] is the tiny floor), so it misreads stopped vehicles.

(Normalising a partial window by its number of points is not offered: the newest point
always sits on the mean, so a state with one available point would collect w times the
peak density of the nearly singular Sigma[M][0] and beat every state that has to explain
real motion.)
Padded clocks (i >= length[M]) always get -inf.

Fast path. With d_j = o_j - o_{w-1} and delta = mu_i - mu_k, the quadratic form is
``d_j' P d_j + 2 d_j' P delta + delta' P delta`` (P = C^-1): the last term and the
log-determinants depend on the tube only, and the window enters through five features per
point, ``(dx^2, 2 dx dy, dy^2, dx, dy)``. :func:`likelihood_tables` precomputes, once per
library, the tube-side coefficients of those features for every (j, M, i), so the
likelihood of a batch of windows against all M x L states is one matrix product
(batch, 5w) x (5w, M L) plus a constant. :func:`window_loglik_reference` is the direct
evaluation, kept as the readable specification and for tests.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..options import CovSource, ShortRule, values
from .tubes import START_FRAME, TubeLibrary, road_axes

SHORT_RULES = values(ShortRule)
COV_SOURCES = values(CovSource)
_LOG_2PI = float(np.log(2.0 * np.pi))


@struct.dataclass
class LikelihoodTables:
    """Tube-side precomputation of eq. 5 for windows of w points.

    Fields:
      coef:  (w, 5, M, L) float32, coefficient of window feature c of point j in the
             quadratic form of state (M, i); features (dx^2, 2 dx dy, dy^2, dx, dy).
      const: (M, L) float32, the window-independent part of the log-likelihood; -inf for
             padded clocks (and for excluded clocks under rule "exclude").
    """

    coef: jax.Array
    const: jax.Array

    @property
    def window(self) -> int:
        return self.coef.shape[0]


def gaussian_logpdf(resid, chol):
    """log N(resid | 0, chol chol^T) of 2-D residuals: resid (..., 2), chol (..., 2, 2) the
    lower Cholesky factor of the covariance (m^2), same leading axes -> (...,) float.

    The one Gaussian log-density of the package: the NLL of ``intent.json`` and of the
    evaluations (:func:`jaxrisk.intent.metrics.pair_metrics`), the refinement's future term
    and the reference likelihood all use it. Computed as -|z|^2 / 2 - sum log diag(chol)
    - log 2 pi with z = chol^-1 resid (a triangular solve).
    """
    z = jax.scipy.linalg.solve_triangular(chol, resid[..., None], lower=True)[..., 0]
    logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), -1)
    return -0.5 * jnp.sum(z * z, -1) - logdet - jnp.log(2.0 * jnp.pi)


def inv_logdet_2x2(cov):
    """Inverse and log-determinant of symmetric 2x2 matrices (..., 2, 2), in closed form."""
    a, b, c = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    det = a * c - b * b
    inv = jnp.stack([jnp.stack([c, -b], -1), jnp.stack([-b, a], -1)], -2) / det[..., None, None]
    return inv, jnp.log(det)


def aligned_gaussians(lib: TubeLibrary, window: int, short_rule: str,
                      cov_source: str = "displacement"):
    """The Gaussian each window point j is scored against, for every state (M, i).

    Returns mean (M, L, w, 2), cov (M, L, w, 2, 2) and usable (M, L) bool (False for padded
    clocks and for states the rule excludes); the short-window rules and covariance sources
    of the module docstring are applied here, once, for both the fast path and the reference.
    """
    if short_rule not in SHORT_RULES:
        raise ValueError(f"short_rule must be one of {SHORT_RULES}, got {short_rule!r}")
    if cov_source not in COV_SOURCES:
        raise ValueError(f"cov_source must be one of {COV_SOURCES}, got {cov_source!r}")
    length = lib.max_length
    k = np.arange(length)[:, None] - window + 1 + np.arange(window)[None, :]   # (L, w)
    before = k < 0
    clock = np.arange(length)[:, None]
    mean = lib.mean[:, np.maximum(k, 0)]
    if cov_source == "marginal":
        cov = lib.cov[:, np.maximum(k, 0)]
    else:
        cov = lib.disp_cov[:, np.broadcast_to(clock, k.shape), np.maximum(k, 0)]
    if short_rule == "extrapolate":
        mirror = np.minimum(np.abs(k), length - 1)
        back = 2.0 * lib.mean[:, None, None, 0] - lib.mean[:, mirror]
        mean = jnp.where(before[None, :, :, None], back, mean)
        if cov_source == "marginal":
            back_cov = lib.cov[:, mirror]
        else:  # pre-start deviation (mirrored) and the one since the start, independent
            back_cov = (lib.disp_cov[:, np.zeros_like(k), mirror]
                        + lib.disp_cov[:, np.zeros_like(k), np.broadcast_to(clock, k.shape)])
        cov = jnp.where(before[None, :, :, None, None], back_cov, cov)
    usable = lib.mask
    if short_rule == "exclude":
        usable = usable & ~jnp.asarray(before.any(axis=1))[None, :]
    return mean, cov, usable


def likelihood_tables(lib: TubeLibrary, window: int = 10, short_rule: str = "extrapolate",
                      cov_source: str = "displacement") -> LikelihoodTables:
    """Precompute the fast path of eq. 5 for ``lib`` and windows of ``window`` points (>= 2).

    Pure JAX in lib's arrays (differentiable with respect to mean and cov); jitted, with
    ``window`` and ``short_rule`` static.
    """
    if short_rule not in SHORT_RULES:  # checked here too, so the error is raised before jit
        raise ValueError(f"short_rule must be one of {SHORT_RULES}, got {short_rule!r}")
    if window < 2:
        raise ValueError(f"window must be >= 2 points, got {window}")
    if cov_source not in COV_SOURCES:
        raise ValueError(f"cov_source must be one of {COV_SOURCES}, got {cov_source!r}")
    if cov_source == "across" and tuple(lib.cruise_axis) == START_FRAME:
        raise ValueError("cov_source 'across' needs a cruise-frame library (a road axis to be across)")
    return _tables(lib, window, short_rule, cov_source)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _tables(lib: TubeLibrary, window: int, short_rule: str, cov_source: str
            ) -> LikelihoodTables:
    mu_k, cov_k, usable = aligned_gaussians(lib, window, short_rule, cov_source)
    delta = lib.mean[:, :, None, :] - mu_k                      # (M, L, w, 2)
    if cov_source == "across":   # the 1-D Gaussian of the offset n . d across the road
        n = road_axes(lib, delta.dtype, "cov_source 'across'")[1]
        precision = 1.0 / jnp.einsum("...ab,a,b->...", cov_k, n, n)
        offset = delta @ n
        p_delta = precision * offset
        # (n . d)^2 = n_x^2 dx^2 + n_x n_y (2 dx dy) + n_y^2 dy^2; along x: the dy^2 and dy terms alone
        feats = jnp.stack([precision * n[0] ** 2, precision * n[0] * n[1], precision * n[1] ** 2,
                           2.0 * p_delta * n[0], 2.0 * p_delta * n[1]], axis=-1)
        const = -0.5 * jnp.sum(offset * p_delta - jnp.log(precision) + _LOG_2PI, axis=-1)
    else:
        pk, logdet = inv_logdet_2x2(cov_k)                      # (M, L, w, 2, 2), (M, L, w)
        p_delta = jnp.einsum("mijab,mijb->mija", pk, delta)
        quad = jnp.einsum("mija,mija->mij", delta, p_delta)
        feats = jnp.stack([pk[..., 0, 0], 0.5 * (pk[..., 0, 1] + pk[..., 1, 0]), pk[..., 1, 1],
                           2.0 * p_delta[..., 0], 2.0 * p_delta[..., 1]], axis=-1)  # (M, L, w, 5)
        const = -0.5 * jnp.sum(quad + logdet + 2.0 * _LOG_2PI, axis=-1)
    const = jnp.where(usable, const, -jnp.inf)
    return LikelihoodTables(coef=jnp.transpose(feats, (2, 3, 0, 1)), const=const)


def window_features(window):
    """(w, 5) features (dx^2, 2 dx dy, dy^2, dx, dy) of d_j = o_j - o_newest."""
    d = window - window[-1]
    dx, dy = d[:, 0], d[:, 1]
    return jnp.stack([dx * dx, 2.0 * dx * dy, dy * dy, dx, dy], axis=-1)


def window_loglik(tables: LikelihoodTables, window) -> jax.Array:
    """log p(window | M, i) for every state: window (w, 2) -> (M, L) float32 (vmap for batches).

    NaN/inf in the window propagate into the result; the filter flags them (see
    :func:`window_is_finite`); use :func:`check_window` on user input.
    """
    window = jnp.asarray(window, tables.coef.dtype)
    if window.shape != (tables.window, 2):
        raise ValueError(f"window must have shape ({tables.window}, 2) for these tables, got "
                         f"{window.shape}")
    quad = jnp.einsum("jc,jcml->ml", window_features(window), tables.coef)
    return tables.const - 0.5 * quad


def window_loglik_reference(lib: TubeLibrary, window, short_rule: str = "extrapolate",
                            cov_source: str = "displacement") -> jax.Array:
    """Direct evaluation of eq. 5 with the same rules as the fast path: (M, L) float32."""
    window = jnp.asarray(window, lib.mean.dtype)
    mu_k, cov_k, usable = aligned_gaussians(lib, window.shape[0], short_rule, cov_source)
    shifted = window[None, None] - window[-1] + lib.mean[:, :, None, :]     # (M, L, w, 2)
    if cov_source == "across":
        n = road_axes(lib, window.dtype, "cov_source 'across'")[1]
        resid, var = (shifted - mu_k) @ n, jnp.einsum("...ab,a,b->...", cov_k, n, n)
        ll = jnp.sum(-0.5 * (resid**2 / var + jnp.log(2.0 * jnp.pi * var)), axis=-1)
    else:
        ll = jnp.sum(gaussian_logpdf(shifted - mu_k, jnp.linalg.cholesky(cov_k)), axis=-1)
    return jnp.where(usable, ll, -jnp.inf)


def window_is_finite(window) -> jax.Array:
    """() bool, True when every coordinate of the window is finite (usable inside jit)."""
    return jnp.all(jnp.isfinite(window))


def check_window(window, window_size: int) -> np.ndarray:
    """Host-side validation of user windows (..., w, 2); returns them as float32 NumPy.

    Raises ValueError for a wrong shape, a window shorter (or longer) than ``window_size``,
    or NaN/inf entries (naming the first bad window).
    """
    arr = np.asarray(window, dtype=np.float32)
    if arr.ndim < 2 or arr.shape[-1] != 2:
        raise ValueError(f"a window must be (..., w, 2) positions, got shape {arr.shape}")
    if arr.shape[-2] != window_size:
        raise ValueError(f"a window needs exactly {window_size} positions (newest last), got "
                         f"{arr.shape[-2]}; pad a short history by repeating its first point")
    finite = np.isfinite(arr).all(axis=(-1, -2))
    if not finite.all():
        bad = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"window {list(bad)} contains NaN or inf")
    return arr


def pad_history(history, length, window_size: int) -> jax.Array:
    """The last ``window_size`` points of history[:length]: (window_size, 2), jittable.

    history (T, 2); length () int >= 1, the number of observed points. A history shorter
    than the window repeats its first point in front (the assumption of rule "clamp").
    """
    idx = jnp.clip(jnp.arange(window_size) + length - window_size, 0, None)
    return jnp.asarray(history, jnp.float32)[idx]
