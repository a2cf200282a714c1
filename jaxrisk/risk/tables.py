"""Risk tables: everything RAO* needs about near-collision risk, in one jitted call per search.

Time bases (README, *The world*): control periods t = 0..H*c-1 index both ``ego_paths[:, t]`` and the
prediction's future step t+1 (``pred.mean[:, t]``); decision step d (0-based) covers control
periods d*c .. (d+1)*c-1. Prediction steps beyond H*c are ignored (not even read for NaN checks).

Indexing.
  * Ego sequences: P = A^H; sequence p is the lexicographic base-A code of its actions
    (a_1..a_H), first action most significant (``encode_prefix``). The ego prefix of length d+1
    of sequence p is p // A^(H-1-d); sequences sharing it must have identical positions over
    decision steps 0..d (the caller's contract; distances are computed once per distinct prefix,
    on the first sequence of each prefix group, ``ego_paths[::A^(H-1-d)]``).
  * Agent labels: the label of branch s at decision step d is ``pred.maneuver[s, d*c]``. Its
    prefix at depth d is (label_0..label_d) encoded in base M, first label most significant,
    code < M^(d+1). Tables are padded to C = M^H codes; codes >= M^(d+1) at depth d hold zeros.

Estimator. Per agent j, branch s, K shared-over-time draws ``draws[j, s]`` (``montecarlo``),
independent across (j, s) (``agent_branch_draws``), common across ego sequences. For ego sequence
p and decision step d, per branch:
  alpha_s = P_hat(first near collision in step d | s)       (none in steps < d, one in d)
  beta_s  = P_hat(no near collision in steps < d | s)        (beta = 1 at d = 0)
and per label-prefix group g at depth d with weights p_s = prob_s (valid branches of g):
  step_risk[j, p, d, g]        = sum_g p_s alpha_s / sum_g p_s beta_s      (0/0 -> 0)
  prefix_surv_prob[j, p, d, g] = sum_g p_s beta_s  = P(prefix g, no collision before d)
step_risk is the ratio of two unbiased mixture estimates (consistent, with O(1/K) ratio bias); its
standard error is the delta-method one for independent branches,
  Var = sum_g p_s^2 [a(1-a) - 2R a(1-b) + R^2 b(1-b)] / (K (sum_g p_s b)^2),  a=alpha_s, b=beta_s,
which for a single branch is R(1-R)/(K beta): binomial on the K*beta surviving samples.
0/0 -> 0 arises when the group has no mass or no sample survived to step d; either way the
planner multiplies the entry by a zero probability of reaching it.

Polar quadrature (``estimator="polar"``, ``draws`` holds N unit directions per branch,
``polar.agent_branch_directions``). Per branch, ego prefix q at depth d and direction, the ray's
near-collision intervals over control periods 0..(d+1)c-1 are reduced to hulls of HULL_STEPS
consecutive periods within each decision step (prefix q keeps its parent q // A's hulls and adds
its own step's), and mu_d(q) is the Rayleigh measure of their exact union averaged over the
directions (``polar``). Then, exactly as above,
  alpha_s = mu_d(q) - mu_{d-1}(q // A),   beta_s = 1 - mu_{d-1}(q // A)      (mu_{-1} = 0),
the first hits in step d being the difference of two nested sets on every ray. The same ratio
is formed with the even-indexed half of the directions, and ``step_risk_se`` holds the error
estimate (not a standard error: there is no sampling)
  |R_N - R_{N/2}| + (1 + R) tau sum_g p_s / sum_g p_s beta_s,     tau = exp(-R_MAX^2/2),
the half-rule difference plus the truncated mass. The skip test below uses z_max = R_MAX, which
makes it exact for the quadrature too: a skipped block has no point of the disk |z| <= R_MAX
within d_s of any ego path, so every ray's interval is empty and the skipped zeros are the
quadrature's own.

Exact chaining for the planner. With step_risk r_d and the survival-conditioned child probability
  P(g' | g, no collision before d+1) = prefix_surv_prob[d+1, g'] / sum_{children g'' of g} prefix_surv_prob[d+1, g'']
the recursion er = r + (1 - r) sum_g' P(g' | ...) er(g') reproduces the mixture's total risk
sum_s p_s P_hat(collision in steps 0..d_max | s) / sum_s p_s exactly (tested). Using the
unconditional ``prefix_prob`` for children instead is exact only when survival does not vary
between branches of a group. Agents are independent given their labels and their draws are
independent, so the joint child probability and the node risk (``joint_risk``) factorise.

Masked agents (``agent_mask`` False): a single branch of probability 1 with code 0 at every depth
(prefix_prob = prefix_surv_prob = 1 at code 0), zero risk, zero SE, pruned_mass 0.

Invalid inputs (flagged per agent in ``bad_input``, never silent):
  * non-finite positions/Cholesky factors in a valid branch, or non-finite ego positions: those
    distances count as collisions (conservative);
  * non-finite probability or a label outside [0, M) in a valid branch: the branch is dropped.
"""

import functools
import math

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..intent.predict import Prediction
from ..options import RiskEstimator, values
from . import polar
from .montecarlo import agent_branch_draws, window_hits

ESTIMATORS = values(RiskEstimator)
"""``risk.estimator`` values: K shared-over-time Monte Carlo draws per branch (``montecarlo``) or
the polar quadrature with N directions per branch (``polar``); both read one (n, S, K|N, 2) array
of nodes, built once per session by ``estimator_nodes``."""


def estimator_nodes(estimator: str, key: jax.Array, num_agents: int, num_branches: int, resolution: int) -> jax.Array:
    """The (n, S, R, 2) nodes ``risk_tables`` reads: standard-normal draws (R = K samples) for
    ``montecarlo``, unit directions with a fixed random shift (R = N directions) for ``polar``.
    Deterministic in ``key``: reuse the array across calls (common random numbers)."""
    if estimator == "montecarlo":
        return agent_branch_draws(key, num_agents, num_branches, resolution)
    if estimator == "polar":
        return polar.agent_branch_directions(key, num_agents, num_branches, resolution)
    raise ValueError(f"unknown risk estimator {estimator!r}; expected one of {ESTIMATORS}")


@struct.dataclass
class RiskTable:
    """Risk tables for n agents, P = A^H ego sequences, H decision steps, C = M^H prefix codes.

    Fields:
      prefix_prob:      (n, H, C) float32, P(label prefix with this code at depth d), mixture of
                        the prediction's branches; codes >= M^(d+1) are 0. Sums to 1 - pruned_mass.
      pruned_mass:      (n,) float32, the prediction's pruned probability (0 for masked agents).
      step_risk:        (n, P, H, C) float32, P(near collision with agent j during decision step
                        d | label prefix at depth d, no near collision with j before step d) for
                        ego sequence p (depends only on p's prefix of length d+1).
      step_risk_se:     (n, P, H, C) float32, delta-method standard error of step_risk
                        (``montecarlo``), or the quadrature's error estimate (``polar``).
      prefix_surv_prob: (n, P, H, C) float32, P(label prefix at depth d AND no near collision with
                        agent j before step d) for ego sequence p; equals prefix_prob at d = 0.
      bad_input:        (n,) bool, True where non-finite numbers or out-of-range labels reached
                        this agent's table (see module docstring for the fallbacks).
    """

    prefix_prob: jax.Array
    pruned_mass: jax.Array
    step_risk: jax.Array
    step_risk_se: jax.Array
    prefix_surv_prob: jax.Array
    bad_input: jax.Array


def encode_prefix(digits: jax.Array, base: int) -> jax.Array:
    """Lexicographic base-``base`` code of digits (d,) int, first digit most significant; () int32."""
    powers = base ** jnp.arange(digits.shape[-1] - 1, -1, -1, dtype=jnp.int32)
    return jnp.sum(digits.astype(jnp.int32) * powers, axis=-1)


def _prefix_codes(labels: jax.Array, base: int) -> jax.Array:
    """Codes (H,) of all prefixes of labels (H,): code_d = encode_prefix(labels[:d+1])."""
    horizon = labels.shape[-1]
    # Upper-triangular place values: prefix d gives label d' <= d the weight base^(d-d').
    place = np.array([[base ** (d - dp) if dp <= d else 0 for d in range(horizon)] for dp in range(horizon)], np.int32)
    return labels.astype(jnp.int32) @ place


def ellipse_to_disk(ego_paths, pred: Prediction, along: float, across: float):
    """(ego_paths, pred) in coordinates where the near-collision ellipse of semi-axes ``along``
    (x) and ``across`` (y) is the disk of radius ``across``: x scaled by across / along. A linear
    map of a Gaussian path is a Gaussian path (means and Cholesky rows scaled alike), so the tables
    of the scaled inputs with safety distance ``across`` are the ellipse's risks, with every
    estimator and the exact block skip. Equal axes return the inputs unchanged."""
    if along == across:
        return ego_paths, pred
    scale = jnp.array([across / along, 1.0], jnp.float32)
    return ego_paths * scale, pred.replace(mean=pred.mean * scale, chol=pred.chol * scale[:, None])


SKIP_BLOCK = 8
"""Branches per skip test: the tables loop over blocks of this many branches of one agent and
skip a block that no draw can bring near the ego (``far_from_every_path``); with Monte Carlo also
each group of a decision step's ego prefixes that share a first action, where no draw of the block
can reach them in that step (``_sampled_hits``)."""

ROUNDING_MARGIN_M = 1e-3
"""Slack (m) on the skip test for float32 rounding of the distances it bounds (about 1e-5 m at
the few hundred metres of a scenario)."""


def far_from_every_path(ego_paths, mean, chol, valid, safety_sq, z_max):
    """True when no draw of any valid branch comes within the safety distance of any ego path.

    ego_paths (P, T, 2), mean (S, T, 2), chol (S, T, 2, 2), valid (S,), z_max (S,) the largest
    |z| among each branch's draws. With x_t = m_t + L_t z, |x_t - e_t| >= |m_t - e_t| - ||L_t||_F |z|
    (the Frobenius norm bounds the largest singular value), so when |m_t - e_t| - d exceeds
    ||L_t||_F z_max at every step no draw can hit: the skip is exact for the given draws and
    changes no number of the tables (for the polar quadrature z_max = R_MAX, the radius it
    integrates over, so the same argument holds for every ray). Unlike the paper's code, which returned zero whenever the
    mean distance exceeded d, this holds however wide the tube is. Non-finite inputs are never
    far (the full computation flags them).
    """
    # Written out per component: as reductions over the axes of size 2, XLA's CPU backend hands
    # these to a library kernel that took a fifth of a table's time.
    dx, dy = mean[None, ..., 0] - ego_paths[:, None, :, 0], mean[None, ..., 1] - ego_paths[:, None, :, 1]
    gap = jnp.sqrt(dx * dx + dy * dy) - jnp.sqrt(safety_sq)  # (P, S, T)
    frobenius_sq = chol[..., 0, 0] ** 2 + chol[..., 0, 1] ** 2 + chol[..., 1, 0] ** 2 + chol[..., 1, 1] ** 2
    reach = jnp.sqrt(frobenius_sq) * z_max[:, None] + ROUNDING_MARGIN_M  # (S, T)
    far = jnp.isfinite(gap) & jnp.isfinite(reach) & (gap >= reach)
    return jnp.all(jnp.where(valid[None, :, None], far, True))


def blocks_far(ego_paths, mean, chol, valid, safety_sq, z_max):
    """``far_from_every_path`` of every block of branches (NB, block, ...) against the same ego
    paths: (NB,) bool."""
    per_block = jax.vmap(far_from_every_path, in_axes=(None, 0, 0, 0, None, 0))
    return per_block(ego_paths, mean, chol, valid, safety_sq, z_max)


# Both estimators loop over blocks of branches with lax.map (a loop, not a vmap): the loop boundary
# materialises each depth's hits, which otherwise XLA fuses into every consumer and recomputes
# once per deeper depth; and a cond inside it really skips the work on a block (or group of ego
# prefixes) that cannot come near (padding and pruned branches included). Everything outside the
# loops (the skip tests, the tables from the loops' counts) is vectorised over a piece's trials:
# written per trial, its few dozen small operations cost about half of a lane-change table.


def _unless(far, compute):
    """``compute()``, or zeros of its shapes where every entry of ``far`` is True (a cond: the
    work is really skipped).

    ``compute`` is traced once, into a jaxpr that the cond's branch replays: tracing it for its
    shapes and again as the branch doubled the Python tracing per level of nesting, four times
    over for the groups inside a block, seconds per table program at H = 4."""
    traced, shapes = jax.make_jaxpr(compute, return_shape=True)()
    replay = jax.extend.core.jaxpr_as_fun(traced)
    none = lambda: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return jax.lax.cond(jnp.all(far), none, lambda: jax.tree.unflatten(jax.tree.structure(shapes), replay()))


def _prefix_groups(ego_paths, num_actions, horizon, decision_clocks):
    """The ego prefixes that share one skip test: [(depth d, rows (size, c, 2))], the paths of the
    prefixes of length d + 1 over decision step d, first the depth-0 group of all A prefixes, then
    per depth d >= 1 the A groups of the prefixes that share a first action (at H = 2 the
    continuations of one prefix of depth 0). Grouping by the first action rather than by the parent
    keeps 1 + (H - 1) A conds per block (13 at H = 4 rather than 85), which XLA compiles in seconds."""
    a, c = num_actions, decision_clocks
    groups = []
    for d in range(horizon):
        count = a ** min(d, 1)
        size = a ** (d + 1) // count
        rows = ego_paths[:: a ** (horizon - 1 - d), d * c:(d + 1) * c]
        groups += [(d, rows[g * size:(g + 1) * size]) for g in range(count)]
    return groups


def _groups_far(ego_paths, mb, lb, okb, zmb, safety_sq, num_actions, horizon, decision_clocks):
    """(NB, groups) bool: per block of branches (NB, block, ...) and prefix group
    (``_prefix_groups``), whether no draw of the block can reach the group in its step."""
    c = decision_clocks
    return jnp.stack([blocks_far(rows, mb[:, :, d * c:(d + 1) * c], lb[:, :, d * c:(d + 1) * c], okb, safety_sq, zmb)
                      for d, rows in _prefix_groups(ego_paths, num_actions, horizon, decision_clocks)], axis=1)


def _sampled_first_hits(ego_paths, mb, lb, zb, far, safety_sq, num_actions, horizon, decision_clocks):
    """Monte Carlo first hits of every block of branches against every distinct ego prefix.

    ego_paths (P, H*c, 2); per block (NB, block, ...): means mb, Cholesky factors lb, draws zb;
    far (NB, groups) from ``_groups_far``. Returns per depth d (NB, block, A^(d+1)) float32: the
    number of draws of a branch whose first near collision with ego prefix q is in decision step d
    (its paths taken from the first sequence of each prefix group; ``_first_hit_counts``). A group
    that is far is exact zeros, and a block whose every group is far is not entered at all.
    """
    a, c = num_actions, decision_clocks
    groups = _prefix_groups(ego_paths, num_actions, horizon, decision_clocks)
    hits = jax.vmap(jax.vmap(window_hits, in_axes=(0, None, None, None, None)), in_axes=(None, 0, 0, 0, None))

    def one_block(args):
        m, l, z, far_groups = args

        def group(k):
            d, rows = groups[k]
            return _unless(far_groups[k], lambda: hits(rows, m[:, d * c:(d + 1) * c], l[:, d * c:(d + 1) * c], z,
                                                       safety_sq))

        def compute():
            per_depth = [[k for k, (d, _) in enumerate(groups) if d == depth] for depth in range(horizon)]
            return _first_hit_counts(tuple(jnp.concatenate([group(k) for k in ks], axis=1) for ks in per_depth), a)

        return _unless(far_groups, compute)

    return jax.lax.map(one_block, (mb, lb, zb, far))


def _first_hit_counts(hits, num_actions):
    """Per depth d, (..., A^(d+1)) float32: the draws whose first hit along prefix q is at depth d,
    from per-depth hits (..., A^(d+1), K) bool (counts, exact integers in float32)."""
    alive = jnp.ones(hits[0].shape[:-2] + (1, hits[0].shape[-1]), dtype=bool)
    counts = []
    for hit in hits:
        alive = jnp.repeat(alive, num_actions, axis=-2)  # row q inherits its parent prefix q // A
        counts.append(jnp.sum(hit & alive, axis=-1, dtype=jnp.float32))
        alive = alive & ~hit
    return tuple(counts)


def _hit_stats(first_hits, num_samples, num_actions):
    """alpha, beta (..., P, H) float32 from per-depth first-hit counts (..., A^(d+1)) of K draws;
    see module docstring."""
    horizon = len(first_hits)
    # The draws alive at depth d + 1 are those alive at d less those first hit at d; dividing the
    # counts by K gives the same numbers as means over the draws.
    alive_count = jnp.full(first_hits[0].shape[:-1] + (1,), float(num_samples), jnp.float32)
    alphas, betas = [], []
    for d, hit_count in enumerate(first_hits):
        stride = num_actions ** (horizon - 1 - d)
        alive_count = jnp.repeat(alive_count, num_actions, axis=-1)
        alphas.append(jnp.repeat(hit_count / num_samples, stride, axis=-1))
        betas.append(jnp.repeat(alive_count / num_samples, stride, axis=-1))
        alive_count = alive_count - hit_count
    return jnp.stack(alphas, axis=-1), jnp.stack(betas, axis=-1)


def _first_hit_stats(hits, num_actions):
    """alpha, beta (..., P, H) float32 from per-depth hits (..., A^(d+1), K); see module docstring."""
    return _hit_stats(_first_hit_counts(hits, num_actions), hits[0].shape[-1], num_actions)


def _branch_window_measures(ego_paths, mean, chol, directions, safety_sq, num_actions, horizon, decision_clocks):
    """Polar counterpart of one branch's hits (``_sampled_hits``): per depth d, for the A^(d+1)
    distinct ego prefixes, (mu_d with all N directions, mu_d with the even-indexed N/2), each (A^(d+1),)."""
    c = decision_clocks
    (bx, by), bb = polar.ray_geometry(chol, directions)
    finite_agent = polar.agent_finite(mean, chol)
    lo = hi = None
    out = []
    for d in range(horizon):
        window = slice(d * c, (d + 1) * c)
        new_lo, new_hi = polar.window_hulls(
            ego_paths[:: num_actions ** (horizon - 1 - d), window], mean[window], (bx[window], by[window]),
            bb[window], finite_agent[window], safety_sq,
        )
        if lo is None:
            lo, hi = new_lo, new_hi
        else:  # prefix q continues its parent q // A: the parent's hulls, then this step's
            lo = jnp.concatenate([jnp.repeat(lo, num_actions, axis=0), new_lo], axis=1)
            hi = jnp.concatenate([jnp.repeat(hi, num_actions, axis=0), new_hi], axis=1)
        out.append(polar.ray_sums(polar.union_measure(lo, hi)))
    return tuple(out)


def _polar_measures(ego_paths, mb, lb, directions, far, safety_sq, num_actions, horizon, decision_clocks):
    """``_branch_window_measures`` of every block of branches (NB, block, ...), a block that no
    point of the quadrature's disk brings near any ego path (far (NB,), ``blocks_far``) being
    exact zeros."""
    window = functools.partial(_branch_window_measures, num_actions=num_actions, horizon=horizon,
                               decision_clocks=decision_clocks)
    per_block = jax.vmap(window, in_axes=(None, 0, 0, 0, None))

    def block(args):
        m, l, u, skip = args
        return _unless(skip, lambda: per_block(ego_paths, m, l, u, safety_sq))

    return jax.lax.map(block, (mb, lb, directions, far))


def _per_sequence(measures, num_actions):
    """Per-depth values (..., A^(d+1)) of nested ego prefixes spread to the P sequences: (value at
    depth d of the sequence's prefix, value at depth d-1 of its parent prefix (0 at d = 0)), each
    (..., P, H)."""
    horizon = len(measures)
    previous = jnp.zeros(measures[0].shape[:-1] + (1,), jnp.float32)
    current, parents = [], []
    for d, mu in enumerate(measures):
        stride = num_actions ** (horizon - 1 - d)
        current.append(jnp.repeat(mu, stride, axis=-1))
        parents.append(jnp.repeat(jnp.repeat(previous, num_actions, axis=-1), stride, axis=-1))
        previous = mu
    return jnp.stack(current, axis=-1), jnp.stack(parents, axis=-1)


def _first_hit_measures(measures, num_actions):
    """alpha, beta (..., P, H) from per-depth union measures (..., A^(d+1)) of nested sets."""
    mu, parent = _per_sequence(measures, num_actions)
    return jnp.clip(mu - parent, 0.0, 1.0), 1.0 - parent


def _validate(ego_paths, pred, agent_mask, draws, num_maneuvers, decision_clocks, horizon, estimator="montecarlo"):
    """Static shape checks at trace time; returns the number of ego actions A."""
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown risk estimator {estimator!r}; expected one of {ESTIMATORS}")
    if horizon < 1 or decision_clocks < 1 or num_maneuvers < 1:
        raise ValueError(f"horizon, decision_clocks, num_maneuvers must be >= 1, got {horizon}, {decision_clocks}, {num_maneuvers}")
    num_seq, periods, two = ego_paths.shape
    if two != 2 or periods != horizon * decision_clocks:
        raise ValueError(f"ego_paths must be (P, H*c={horizon * decision_clocks}, 2), got {ego_paths.shape}")
    num_actions = round(num_seq ** (1.0 / horizon))
    if num_actions**horizon != num_seq:
        raise ValueError(f"ego_paths has P={num_seq} sequences, not A^H for any integer A with H={horizon}")
    n, s, h = pred.maneuver.shape
    if h < periods:
        raise ValueError(f"prediction horizon h={h} is shorter than H*c={periods}")
    if pred.mean.shape != (n, s, h, 2) or pred.chol.shape != (n, s, h, 2, 2) or pred.prob.shape != (n, s):
        raise ValueError("pred fields must be prob (n,S), maneuver (n,S,h), mean (n,S,h,2), chol (n,S,h,2,2)")
    if agent_mask.shape != (n,):
        raise ValueError(f"agent_mask must be ({n},), got {agent_mask.shape}")
    if draws.ndim != 4 or draws.shape[:2] != (n, s) or draws.shape[3] != 2:
        raise ValueError(f"draws must be (n={n}, S={s}, K, 2), got {draws.shape}")
    if estimator == "polar" and draws.shape[2] % 2:
        raise ValueError(f"the polar estimator needs an even number of directions (its error estimate uses the half rule), got {draws.shape[2]}")
    return num_actions


@functools.partial(jax.jit, static_argnames=("num_maneuvers", "decision_clocks", "horizon", "estimator"))
def risk_tables(
    ego_paths: jax.Array,
    pred: Prediction,
    agent_mask: jax.Array,
    draws: jax.Array,
    safety_distance,
    *,
    num_maneuvers: int,
    decision_clocks: int,
    horizon: int,
    estimator: str = "montecarlo",
) -> RiskTable:
    """Build the ``RiskTable`` for one planning problem (``risk_tables_batched`` for B).

    Args:
      ego_paths: (P, H*c, 2) float32 ego positions per control period for the P = A^H sequences.
      pred: ``Prediction`` with a leading agent axis: prob (n,S), maneuver (n,S,h) int32,
        mean (n,S,h,2), chol (n,S,h,2,2), valid (n,S) bool, pruned_mass (n,); h >= H*c.
      agent_mask: (n,) bool, False for padded agents.
      draws: (n, S, K, 2) float32 nodes of the estimator, ``estimator_nodes``: standard-normal
        draws ``agent_branch_draws(key, n, S, K)`` for ``montecarlo``, unit directions
        ``polar.agent_branch_directions(key, n, S, N)`` for ``polar`` (common random numbers:
        reuse the same array across calls).
      safety_distance: () float, d_s in metres (traced: sweeping it does not recompile).
      num_maneuvers: M (static); decision_clocks: c (static); horizon: H (static);
      estimator: "montecarlo" or "polar" (static; module docstring).
    """
    one = lambda x: x[None]
    table = risk_tables_batched(one(ego_paths), jax.tree.map(one, pred), one(agent_mask), draws, safety_distance,
                                num_maneuvers=num_maneuvers, decision_clocks=decision_clocks, horizon=horizon,
                                estimator=estimator)
    return jax.tree.map(lambda x: x[0], table)


@functools.partial(jax.jit, static_argnames=("num_maneuvers", "decision_clocks", "horizon", "batch_size", "estimator"))
def risk_tables_batched(
    ego_paths: jax.Array,
    pred: Prediction,
    agent_mask: jax.Array,
    draws: jax.Array,
    safety_distance,
    *,
    num_maneuvers: int,
    decision_clocks: int,
    horizon: int,
    batch_size: int | None = None,
    estimator: str = "montecarlo",
) -> RiskTable:
    """``risk_tables`` for B trials in one call: every input and output gains a leading B axis.

    ego_paths (B, P, H*c, 2), pred fields (B, n, ...), agent_mask (B, n); ``draws`` (n, S, K, 2) is
    shared by all trials (each trial's estimates stay unbiased; their MC errors are correlated, so
    vmap ``risk_tables`` with per-trial draws where independent errors matter).
    The skip tests and the tables from the estimator's counts are vectorised over the trials; the
    estimator's loop over blocks of branches runs trial by trial (``lax.map``, ``batch_size``
    trials vectorised at a time; None: one at a time). On CPU one trial's working set fits in
    cache and a vmapped batch of 100 does not: ``jax.vmap(risk_tables)`` gives identical numbers
    more slowly (README, *Benchmarks*).
    """
    num_actions = _validate(ego_paths[0], jax.tree.map(lambda x: x[0], pred), agent_mask[0], draws, num_maneuvers,
                            decision_clocks, horizon, estimator)
    trials, n, s = pred.prob.shape
    periods = horizon * decision_clocks
    num_samples = draws.shape[2]
    mean = pred.mean[:, :, :, :periods]
    chol = pred.chol[:, :, :, :periods]
    labels = pred.maneuver[:, :, :, : periods : decision_clocks]  # (B, n, S, H): maneuver at d*c
    safety_sq = jnp.asarray(safety_distance, jnp.float32) ** 2

    valid = pred.valid & agent_mask[:, :, None]
    block = math.gcd(s, SKIP_BLOCK)
    blocks = lambda x: x.reshape((n * s // block, block) + x.shape[2:])  # one trial's (n, S, ...)
    per_branch = lambda x: x.reshape((trials, n, s) + x.shape[3:])  # (B, NB, block, ...) -> (B, n, S, ...)
    mb, lb, okb = (jax.vmap(blocks)(x) for x in (mean, chol, valid))
    loop = lambda body, *xs: jax.lax.map(lambda x: body(*x), xs, batch_size=batch_size)
    static = dict(num_actions=num_actions, horizon=horizon, decision_clocks=decision_clocks)
    if estimator == "polar":
        zmb = jnp.full(okb.shape[1:], polar.R_MAX, jnp.float32)  # the disk the quadrature integrates over
        far = jax.vmap(blocks_far, in_axes=(0, 0, 0, 0, None, None))(ego_paths, mb, lb, okb, safety_sq, zmb)
        measures = loop(lambda e, m, l, f: _unless(f, lambda: _polar_measures(e, m, l, blocks(draws), f, safety_sq,
                                                                              **static)), ego_paths, mb, lb, far)
        alpha, beta = _first_hit_measures(tuple(per_branch(m[0]) for m in measures), num_actions)  # (B, n, S, P, H)
        alpha_half, beta_half = _first_hit_measures(tuple(per_branch(m[1]) for m in measures), num_actions)
    else:
        zmb = blocks(jnp.max(jnp.linalg.norm(draws, axis=-1), axis=-1))  # (NB, block)
        groups_far = functools.partial(_groups_far, zmb=zmb, safety_sq=safety_sq, **static)
        far = jax.vmap(groups_far)(ego_paths, mb, lb, okb)
        first_hits = loop(lambda e, m, l, f: _unless(f, lambda: _sampled_first_hits(e, m, l, blocks(draws), f,
                                                                                    safety_sq, **static)),
                          ego_paths, mb, lb, far)
        alpha, beta = _hit_stats(tuple(per_branch(h) for h in first_hits), num_samples, num_actions)  # (B, n, S, P, H)

    codes_total = num_maneuvers**horizon
    labels_ok = jnp.all((labels >= 0) & (labels < num_maneuvers), axis=-1)
    prob_ok = jnp.isfinite(pred.prob)
    weights = jnp.where(valid & labels_ok & prob_ok, pred.prob, 0.0).astype(jnp.float32)  # (B, n, S)
    onehot = jax.nn.one_hot(_prefix_codes(labels, num_maneuvers), codes_total, dtype=jnp.float32)  # (B,n,S,H,C)
    group_w = weights[..., None, None] * onehot
    group_w2 = weights[..., None, None] ** 2 * onehot

    def group_sum(per_branch_value, w):
        return jnp.einsum("bjspd,bjsdc->bjpdc", per_branch_value, w)

    num = group_sum(alpha, group_w)
    den = group_sum(beta, group_w)
    has_den = den > 0
    safe_den = jnp.where(has_den, den, 1.0)
    ratio = jnp.where(has_den, num / safe_den, 0.0)
    if estimator == "polar":
        half_den = group_sum(beta_half, group_w)
        safe_half = jnp.where(half_den > 0, half_den, 1.0)
        ratio_half = jnp.where(half_den > 0, group_sum(alpha_half, group_w) / safe_half, 0.0)
        truncation = (1.0 + ratio) * polar.TRUNCATION_MASS * jnp.sum(group_w, axis=2)[:, :, None]
        err = jnp.abs(ratio - ratio_half) + truncation / safe_den
        se = jnp.where(has_den, err, 0.0)
    else:
        var_terms = (
            group_sum(alpha * (1.0 - alpha), group_w2)
            - 2.0 * ratio * group_sum(alpha * (1.0 - beta), group_w2)
            + ratio**2 * group_sum(beta * (1.0 - beta), group_w2)
        )
        se = jnp.where(has_den, jnp.sqrt(jnp.clip(var_terms, 0.0, None) / num_samples) / safe_den, 0.0)

    masked = ~agent_mask
    code_zero = jnp.zeros((codes_total,), jnp.float32).at[0].set(1.0)
    prefix_prob = jnp.where(masked[..., None, None], code_zero, jnp.sum(group_w, axis=2))
    surv = jnp.where(masked[..., None, None, None], code_zero, den)

    positions_finite = jnp.all(jnp.isfinite(mean), axis=(-2, -1)) & jnp.all(jnp.isfinite(chol), axis=(-3, -2, -1))
    branch_bad = valid & ~(positions_finite & labels_ok & prob_ok)
    ego_bad = ~jnp.all(jnp.isfinite(ego_paths), axis=(1, 2, 3))
    bad_input = agent_mask & (jnp.any(branch_bad, axis=-1) | ego_bad[:, None])
    return RiskTable(
        prefix_prob=prefix_prob,
        pruned_mass=jnp.where(agent_mask, pred.pruned_mass, 0.0).astype(jnp.float32),
        step_risk=ratio,
        step_risk_se=se,
        prefix_surv_prob=surv,
        bad_input=bad_input,
    )
