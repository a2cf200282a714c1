"""Hybrid prediction (paper eqs. 7-8): future discrete states and Gaussian positions of an agent."""

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.scipy.special import logsumexp

from ..options import CovSource, values
from . import longitudinal
from .filter import IntentModel, filter_step
from .tubes import TubeLibrary, cruise_frame


@struct.dataclass
class Prediction:
    """Predicted hybrid state of ONE agent over a horizon of h control periods.

    Each branch s is one surviving discrete state (maneuver M, clock i) of the filtered
    distribution at the current step, evolved deterministically by the PHA transitions
    (clock advances one tube clock per control period; at a tube end the maneuver moves to
    its successor). Branches are padded to a static count S (``valid`` masks padding,
    padding has ``prob == 0``). Batch axes (trials, agents) are added in front with vmap.

    Fields:
      prob:        (S,) float32, probability of each branch; sums to 1 - pruned_mass.
      maneuver:    (S, h) int32, maneuver index of the branch at each future step t = 1..h.
      mean:        (S, h, 2) float32, mean world-frame position (m) at future step t = 1..h.
      chol:        (S, h, 2, 2) float32, lower Cholesky factor of the position covariance.
      valid:       (S,) bool, False for padding branches.
      pruned_mass: () float32, probability removed by epsilon-pruning and by the S cap.
    """

    prob: jax.Array
    maneuver: jax.Array
    mean: jax.Array
    chol: jax.Array
    valid: jax.Array
    pruned_mass: jax.Array

    def validate(self, atol: float = 1e-5) -> None:
        """Raise ValueError naming the first broken invariant (host-side; leading batch axes
        allowed): consistent shapes; probabilities in [0, 1], zero on padding, summing with
        the pruned mass to 1; finite means on valid branches; lower-triangular Cholesky
        factors with positive diagonals."""
        prob, valid, pruned = np.asarray(self.prob), np.asarray(self.valid), np.asarray(self.pruned_mass)
        mean, chol, maneuver = np.asarray(self.mean), np.asarray(self.chol), np.asarray(self.maneuver)
        lead, s = prob.shape[:-1], prob.shape[-1]
        h = mean.shape[-2]
        expected = {"valid": (valid, lead + (s,)), "maneuver": (maneuver, lead + (s, h)),
                    "mean": (mean, lead + (s, h, 2)), "chol": (chol, lead + (s, h, 2, 2)),
                    "pruned_mass": (pruned, lead)}
        for name, (x, shape) in expected.items():
            if x.shape != shape:
                raise ValueError(f"Prediction.{name} has shape {x.shape}, expected {shape}")
        if np.any((prob < -atol) | (prob > 1 + atol)) or np.any(prob[~valid] != 0):
            raise ValueError("Prediction.prob must lie in [0, 1] and be 0 on padding branches")
        if np.any(np.abs(prob.sum(-1) + pruned - 1.0) > atol):
            raise ValueError("Prediction.prob + pruned_mass must sum to 1")
        if not np.isfinite(mean[valid]).all():
            raise ValueError("Prediction.mean is not finite on a valid branch")
        c = chol[valid]
        if np.any(c[..., 0, 1] != 0) or not np.all((c[..., 0, 0] > 0) & (c[..., 1, 1] > 0)):
            raise ValueError("Prediction.chol must be lower triangular with a positive diagonal")


COV_MODES = values(CovSource)


def _chol_2x2(cov):
    """Lower Cholesky factor of symmetric positive-definite (..., 2, 2) in closed form."""
    a, b, c = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    l11 = jnp.sqrt(a)
    l21 = b / l11
    l22 = jnp.sqrt(c - l21 * l21)
    zero = jnp.zeros_like(a)
    return jnp.stack([jnp.stack([l11, zero], -1), jnp.stack([l21, l22], -1)], -2)


def _rollout(lib: TubeLibrary, successor, m0, i0, horizon: int, cov_mode: str, rate=None):
    """Future (maneuver, displacement from now, covariance) of one branch: (h,), (h, 2), (h, 2, 2).

    The carry is (m, a, c, offset, base): the branch is in tube m at clock c, entered at
    clock a (its current clock for the first tube, 0 for successors); ``offset`` and ``base``
    accumulate the mean displacement and covariance of the tubes already completed. ``rate``
    None: the clock advances one per control period; a () float: that many (the observed-pace
    model, :mod:`jaxrisk.intent.longitudinal`), c is fractional and the tables are linearly
    interpolated between clocks (a successor starts at clock ``rate``).
    """

    def at(table, c):
        """table[..., c] for a clock c (int, or float: interpolated)."""
        if rate is None:
            return table(c)
        lo = jnp.floor(c).astype(jnp.int32)
        f = c - lo
        return table(lo) + f * (table(lo + jnp.minimum(1, lib.max_length - 1 - lo)) - table(lo))

    def seg_cov(m, a, c):
        return at(lambda k: lib.disp_cov[m, a, k] if cov_mode == "displacement" else lib.cov[m, k], c)

    def step(carry, _):
        m, a, c, offset, base = carry
        end = lib.length[m] - 1
        at_end = c >= end
        hold = successor[m] < 0
        switch = at_end & ~hold
        new_offset = jnp.where(switch, offset + lib.mean[m, end] - lib.mean[m, a], offset)
        new_base = jnp.where(switch, base + seg_cov(m, a, end), base)
        new_m = jnp.where(switch, successor[m], m)
        new_a = jnp.where(switch, 0, a)
        if rate is None:
            first, advanced = 1, c + 1
        else:
            first = jnp.minimum(rate, lib.length[new_m] - 1).astype(c.dtype)
            advanced = jnp.minimum(c + rate, end).astype(c.dtype)
        new_c = jnp.where(switch, first, jnp.where(at_end, c, advanced))
        disp = new_offset + at(lambda k: lib.mean[new_m, k], new_c) - lib.mean[new_m, new_a]
        cov = new_base + seg_cov(new_m, new_a, new_c)
        return (new_m, new_a, new_c, new_offset, new_base), (new_m, disp, cov)

    dtype = lib.mean.dtype
    c0 = i0 if rate is None else jnp.asarray(i0, dtype)
    init = (m0, i0, c0, jnp.zeros((2,), dtype), jnp.zeros((2, 2), dtype))
    _, (maneuver, disp, cov) = jax.lax.scan(step, init, None, length=horizon)
    return maneuver, disp, cov


@struct.dataclass
class FutureTables:
    """The PHA rollout of every discrete state (M, i) over h steps; observation-independent.

    Fields:
      maneuver: (M, L, h) int32, maneuver at future step t = 1..h.
      disp:     (M, L, h, 2) float32, mean displacement from the current position (m), in
                the library's frame (with ``model.speed``: its across-road part only).
      chol:     (M, L, h, 2, 2) float32, lower Cholesky factor of its covariance.
    With ``model.pace`` (the observed-pace model) the leading axis is (R * M): one (M, L)
    block per rate of its grid, so a flat state r * M * L + m * L + i picks rate r.
    """

    maneuver: jax.Array
    disp: jax.Array
    chol: jax.Array


def cruise_motion(lib: TubeLibrary, window, horizon: int) -> jax.Array:
    """(h, 2) what the cruise frame takes out of a prediction: u v t dt at t = 1..h, with v the
    window's mean speed along the cruise axis u (zeros in the start frame;
    :func:`jaxrisk.intent.tubes.cruise_frame`). Add it to every branch's displacement."""
    return longitudinal.along_motion(lib, cruise_frame(lib, window)[1], horizon)


def future_tables(model: IntentModel, horizon: int, cov_mode: str = "displacement"
                  ) -> FutureTables:
    """Roll out every state once. Inside a vmap over agents this does not depend on the
    batched inputs, so JAX computes it once per call and each agent only gathers rows."""
    if cov_mode not in COV_MODES:
        raise ValueError(f"cov_mode must be one of {COV_MODES}, got {cov_mode!r}")
    lib = model.lib
    m, i = jnp.meshgrid(jnp.arange(lib.num_maneuvers), jnp.arange(lib.max_length),
                        indexing="ij")
    if model.pace is None:
        roll = lambda m, i: _rollout(lib, model.trans.successor, m, i, horizon, cov_mode)
        maneuver, disp, cov = jax.vmap(jax.vmap(roll))(m, i)
    else:
        # One table per rate of the grid, stacked as (R * M, L, ...): flat state r * M * L + m * L + i.
        paced = lambda r: jax.vmap(jax.vmap(lambda m, i: _rollout(lib, model.trans.successor, m, i, horizon,
                                                                  cov_mode, r)))(m, i)
        maneuver, disp, cov = (x.reshape((-1,) + x.shape[2:]) for x in jax.vmap(paced)(model.pace.rates))
    if model.speed is not None:
        disp, cov = longitudinal.speed_futures(lib, model.speed, disp, cov)
    return FutureTables(maneuver=maneuver.astype(jnp.int32), disp=disp, chol=_chol_2x2(cov))


def state_rows(table, state):
    """Rows ``state`` (flat discrete states m * L + i, any shape) of a per-state table (M, L, ...)."""
    return table.reshape((-1,) + table.shape[2:])[state]


@struct.dataclass
class Branches:
    """A :class:`Prediction` of ONE agent in index form: what the recognizer keeps per step.

    The branches' futures are rows of the observation-independent :class:`FutureTables`, so
    per agent only their indices and the agent's own translation are stored; ``dense`` gathers
    the full prediction where it is read (the risk tables gather per trial, inside their loop).
    Batch axes (trials, agents) are added in front with vmap.

    Fields:
      prob:        (S,) float32, as ``Prediction.prob``.
      state:       (S,) int32, flat discrete state m * L + i of each branch (a row of the tables;
                   with the observed-pace model r * M * L + m * L + i, r its rate).
      valid:       (S,) bool, as ``Prediction.valid``.
      pruned_mass: () float32, as ``Prediction.pruned_mass``.
      position:    (2,) float32, the agent's current position (newest window point).
      cruise:      (h, 2) float32, the along-road motion every branch adds: :func:`cruise_motion`
                   of the agent's window, or with ``model.speed`` its observed speed's
                   (:func:`jaxrisk.intent.longitudinal.speed_motion`); with the ``traffic``
                   model (M, h, 2), a row per maneuver (:meth:`motion`).
      scale:       () float32, multiplies every Cholesky factor (1; the ``widen`` response).
      extra:       () bool, slot S - 1 holds ``extra_mean``/``extra_chol`` instead of its state's
                   future (the ``physics`` response, :mod:`jaxrisk.intent.mismatch`).
      extra_mean:  (h, 2) float32, extra_chol: (h, 2, 2) float32 (zeros unless set).
    """

    prob: jax.Array
    state: jax.Array
    valid: jax.Array
    pruned_mass: jax.Array
    position: jax.Array
    cruise: jax.Array
    scale: jax.Array
    extra: jax.Array
    extra_mean: jax.Array
    extra_chol: jax.Array

    def motion(self, state, fut: FutureTables) -> jax.Array:
        """(..., h, 2) the along-road motion of branches at flat states ``state`` (any shape):
        ``cruise``, or its row of each state's maneuver (the ``traffic`` model)."""
        if self.cruise.ndim == 2:
            return jnp.broadcast_to(self.cruise, jnp.shape(state) + self.cruise.shape)
        return self.cruise[state // fut.disp.shape[1]]

    def dense(self, fut: FutureTables) -> Prediction:
        """The full prediction of this agent (one agent: vmap for batch axes)."""
        rows = lambda table: state_rows(table, self.state)
        mean = self.position + (rows(fut.disp) + self.motion(self.state, fut))
        chol = rows(fut.chol) * self.scale
        last = jnp.arange(self.state.shape[0]) == self.state.shape[0] - 1
        use = (last & self.extra)[:, None, None]
        return Prediction(prob=self.prob, maneuver=rows(fut.maneuver),
                          mean=jnp.where(use, self.extra_mean, mean),
                          chol=jnp.where(use[..., None], self.extra_chol, chol),
                          valid=self.valid, pruned_mass=self.pruned_mass)


def reads_traffic(model: IntentModel) -> bool:
    """The model's prediction reads the other vehicles (the ``traffic`` along-road model)."""
    return model.speed is not None and model.speed.follow is not None


def predict_branches(model: IntentModel, log_post, window, horizon: int = 24, eps: float = 1e-4,
                     max_branches: int = 32, traffic=None) -> Branches:
    """The index form of :func:`predict` (same arguments; the covariance mode is the
    :class:`FutureTables`' the branches are gathered from). ``traffic``: the other vehicles
    (:class:`jaxrisk.intent.longitudinal.Traffic`), read by the ``traffic`` model only (None: none)."""
    lib = model.lib
    window = jnp.asarray(window, lib.mean.dtype)
    if window.ndim != 2 or window.shape[-1] != 2:
        raise ValueError(f"window must be (w, 2) positions, newest last; got shape {window.shape}")
    idx, prob, valid, pruned_mass = select_branches(log_post, eps, max_branches)
    dtype = lib.mean.dtype
    along = (cruise_motion(lib, window, horizon) if model.speed is None
             else longitudinal.speed_motion(lib, model.speed, window, horizon, traffic))
    if model.pace is not None:
        idx = longitudinal.pace_bins(model.pace, lib, window, idx) * lib.num_maneuvers * lib.max_length + idx
    return Branches(prob=prob, state=idx, valid=valid, pruned_mass=pruned_mass, position=window[-1],
                    cruise=along, scale=jnp.ones((), dtype),
                    extra=jnp.zeros((), bool), extra_mean=jnp.zeros((horizon, 2), dtype),
                    extra_chol=jnp.zeros((horizon, 2, 2), dtype))


def predict(model: IntentModel, log_post, window, horizon: int = 24, eps: float = 1e-4,
            max_branches: int = 32, cov_mode: str = "displacement") -> Prediction:
    """Hybrid prediction (eqs. 7-8) of one agent from its filtered state.

    Args:
      model: IntentModel (tubes and transitions; ``switch_prob`` is not branched on: every
        branch follows the nominal transitions).
      log_post: (M, L) normalised log posterior (FilterResult.log_post).
      window: (w, 2) the observed window, newest point (the current position) last; the
        cruise frame reads the agent's speed from it.
      horizon: h, number of control periods predicted (static).
      eps: states with probability < eps are pruned (the most likely state never is, so a
        prediction is never empty).
      max_branches: S, the static number of branches; the S most likely states survive
        the cap (lax.top_k), in decreasing probability.
      cov_mode: "displacement" (default): covariance of x_{i+t} - x_i across aligned demos,
        since the current position is observed; "marginal": Sigma[M][i+t] as in the paper.
        Past a tube end, the completed tube's term and the successor's are added.
    Returns:
      Prediction (see its docstring); prob is not renormalised after pruning.
    """
    fut = future_tables(model, horizon, cov_mode)
    return predict_branches(model, log_post, window, horizon, eps, max_branches).dense(fut)


PRUNE_MARGIN = 1e-3
"""Slack (nats) below log(eps) under which a state cannot be kept: far above the float32 rounding
of exp(log p) >= eps at the posteriors' magnitudes (about 1e-6)."""


def select_branches(log_post, eps: float = 1e-4, max_branches: int = 32):
    """The surviving discrete states of one agent (the pruning step of :func:`predict`).

    log_post (M, L) -> (idx (S,) int32 flat state index m * L + i, prob (S,), valid (S,) bool,
    pruned_mass ()). The top-S states by probability (lax.top_k, decreasing) with
    prob >= eps survive, and always the most likely one; padding repeats the last index with
    prob 0. pruned_mass is the total posterior mass minus the kept mass (clipped at 0).

    States that cannot survive (below ``eps`` by more than float32 rounding, never the most
    likely one) enter the top-k as -inf: the kept states and their order are the same, only the
    indices of non-kept slots (prob 0, ``valid`` False) may differ. It makes XLA's CPU top-k, a
    partial sort that updates its heap for every competing state, about 1.6x faster on the
    lane-change posteriors (README, *Benchmarks*).
    """
    num_states = log_post.size
    k = min(max_branches, num_states)
    flat = log_post.reshape(num_states)
    floor = jnp.minimum(jnp.log(jnp.asarray(eps, flat.dtype)) - PRUNE_MARGIN, jnp.max(flat))
    top_log, idx = jax.lax.top_k(jnp.where(flat < floor, -jnp.inf, flat), k)
    top = jnp.exp(top_log)
    keep = (top >= eps) | (jnp.arange(k) == 0)
    kept = jnp.where(keep, top, 0.0)
    pruned_mass = jnp.maximum(jnp.exp(logsumexp(log_post)) - jnp.sum(kept), 0.0)
    pad = max_branches - k
    return (jnp.pad(idx, (0, pad), mode="edge").astype(jnp.int32), jnp.pad(kept, (0, pad)),
            jnp.pad(keep, (0, pad)), pruned_mass)


def recognize(model: IntentModel, log_prior, window, scheme: str = "window", horizon: int = 24,
              eps: float = 1e-4, max_branches: int = 32, cov_mode: str = "displacement"):
    """Filter then predict for one agent; the newest window point is its current position.

    Returns (FilterResult, Prediction). vmap over agents and trials.
    """
    result = filter_step(model, log_prior, window, scheme)
    pred = predict(model, result.log_post, window, horizon, eps, max_branches, cov_mode)
    return result, pred


def sample_trajectories(key, pred: Prediction, k: int) -> jax.Array:
    """k trajectories (k, h, 2) from the predicted mixture of one agent.

    Each sample draws a branch with probability proportional to ``prob`` (the pruned mass
    is not sampled) and one standard-normal z (2,) shared by all its steps:
    x_t = mean[b, t] + chol[b, t] z.
    """
    k_branch, k_z = jax.random.split(key)
    logits = jnp.where(pred.prob > 0, jnp.log(jnp.where(pred.prob > 0, pred.prob, 1.0)),
                       -jnp.inf)
    branch = jax.random.categorical(k_branch, logits, shape=(k,))
    z = jax.random.normal(k_z, (k, 2), pred.mean.dtype)
    return pred.mean[branch] + jnp.einsum("khab,kb->kha", pred.chol[branch], z)
