"""Monte Carlo probability of near collision between the ego and one Gaussian agent path.

Near collision (paper, *Problem Formulation*): the centre distance between the ego and an agent
falls below the safety distance ``d_s`` at some control period. The agent's position at control
period t follows one branch of the hybrid prediction, N(mean_t, chol_t chol_t^T).

Sampling model. A sample is a whole agent path ``x_t = mean_t + chol_t @ z`` built from ONE
standard-normal draw ``z in R^2`` shared by all T steps: the flow tube is read as a family of
consistent paths, each keeping the same normalised offset from the tube mean (a driver who runs
"0.8 sigma ahead and 0.3 sigma left" does so for the whole horizon). Consequences:
  * the path risk P(z in union_t E_t), E_t = {z : |mean_t + chol_t z - ego_t| < d_s}, lies between
    max_t of the per-step risks and their sum, and is usually far below the independent-steps
    value 1 - prod_t(1 - r_t), which would redraw the agent every 0.2 s and count a long close pass
    as many independent chances to collide;
  * per-step marginals are exact (each x_t ~ N(mean_t, Sigma_t)); only the coupling across steps is
    a modelling choice. If real deviations decorrelate over the horizon, the shared draw
    underestimates relative to a model with decorrelation; the predictor carries no cross-time
    covariance, so no coupling is more justified by the data;
  * distances are checked at control periods only; a crossing between two periods is missed when
    the relative speed times the period exceeds roughly 2 d_s.

Common random numbers. Draws come from a fixed ``jax.random`` key, so the same plan gets the same
risk and differences between ego plans are estimated with the same z (low variance). Unlike the
paper's code, no shortcut returns zero when the mean distance exceeds d_s: every sample is tested.

Estimator and standard error. With K i.i.d. draws the branch estimate r_hat = (1/K) sum_k 1[hit_k]
is unbiased with variance r(1-r)/K, reported as the plug-in binomial standard error
sqrt(r_hat(1-r_hat)/K). For a mixture with exact weights p_s and INDEPENDENT draws per branch,
sum_s p_s r_hat_s has variance sum_s p_s^2 r_s(1-r_s)/K (``mixture_se``). The plug-in SE is 0
when no sample hits; then 3/K is the usual 95 % upper bound (rule of three) on the true risk.

Antithetic pairs (z, -z) are not used: the disk is symmetric, so when the ego sits near the
tube mean 1[hit(z)] == 1[hit(-z)] and pairing doubles the variance while breaking the binomial SE.

Non-finite inputs: a step whose ego or agent numbers are not all finite counts as a collision for
every draw (conservative fallback); callers flag it (see ``tables.RiskTable.bad_input``).
"""

import functools

import jax
import jax.numpy as jnp

DEFAULT_NUM_SAMPLES = 1024


def standard_normal_draws(key: jax.Array, num_samples: int) -> jax.Array:
    """K standard-normal draws z_k in R^2, shape (K, 2) float32; same key -> same draws."""
    return jax.random.normal(key, (num_samples, 2), dtype=jnp.float32)


def branch_draws(key: jax.Array, index: jax.Array, num_samples: int) -> jax.Array:
    """Draws for one (agent, branch, ...) index: ``key`` folded with ``index`` (int), (K, 2).

    Folding in the index (rather than splitting one array) keeps a branch's draws independent of
    how many branches or agents are padded around it, and independent across indices, which the
    mixture standard error and the product over agents in ``joint_risk`` rely on.
    """
    return standard_normal_draws(jax.random.fold_in(key, index), num_samples)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def agent_branch_draws(
    key: jax.Array, num_agents: int, num_branches: int, num_samples: int = DEFAULT_NUM_SAMPLES
) -> jax.Array:
    """Draws for every (agent j, branch s): ``branch_draws(fold_in(key, j), s, K)``, (n, S, K, 2).

    Independent across agents (so the product over agents in ``joint_risk`` of independent
    unbiased factors is unbiased) and across branches (so ``mixture_se`` holds). Common random
    numbers mean one set serves every planning call: compute it once per (n, S, K) and reuse it,
    since generating it costs about as much as a small risk table on CPU.
    """
    per_agent = lambda j: jax.vmap(branch_draws, in_axes=(None, 0, None))(
        jax.random.fold_in(key, j), jnp.arange(num_branches), num_samples
    )
    return jax.vmap(per_agent)(jnp.arange(num_agents))


def sq_distance(ego_t: jax.Array, mean_t: jax.Array, chol_t: jax.Array, z: jax.Array) -> jax.Array:
    """Squared centre distance () between ego_t (2,) and one agent sample mean_t + chol_t @ z.

    Single-instance kernel: mean_t (2,), chol_t (2, 2), z (2,). Written out per component so that
    the vmapped form keeps the sample axis innermost (contiguous, SIMD) and the agent sample is
    computed once per (step, draw), not once per ego path.
    """
    x = mean_t[0] + chol_t[0, 0] * z[0] + chol_t[0, 1] * z[1] - ego_t[0]
    y = mean_t[1] + chol_t[1, 0] * z[0] + chol_t[1, 1] * z[1] - ego_t[1]
    return x * x + y * y


def window_hits(ego: jax.Array, mean: jax.Array, chol: jax.Array, z: jax.Array, safety_sq) -> jax.Array:
    """Per draw, whether its sample path nears the ego at any of the T steps; (K,) bool.

    Args: ego (T, 2), mean (T, 2), chol (T, 2, 2), z (K, 2), safety_sq () = d_s**2.
    A step with non-finite ego/mean/chol counts as a collision for every draw (conservative;
    tested once per step rather than per draw, which keeps the inner loop at a few flops).
    The scan over steps is fully unrolled: windows are short (c steps) and the unrolled form
    lets XLA fuse the whole window into one pass with the hit flags in registers instead of
    reducing a materialised (..., T, K) distance array.
    """
    per_draw = jax.vmap(sq_distance, in_axes=(None, None, None, 0))
    finite = (
        jnp.all(jnp.isfinite(ego), axis=-1)
        & jnp.all(jnp.isfinite(mean), axis=-1)
        & jnp.all(jnp.isfinite(chol), axis=(-2, -1))
    )

    def step(hit, inputs):
        ego_t, mean_t, chol_t, finite_t = inputs
        return hit | (per_draw(ego_t, mean_t, chol_t, z) < safety_sq) | ~finite_t, None

    hits, _ = jax.lax.scan(step, jnp.zeros(z.shape[0], dtype=bool), (ego, mean, chol, finite), unroll=True)
    return hits


def binomial_se(risk: jax.Array, num_samples: int) -> jax.Array:
    """Plug-in binomial standard error sqrt(r(1-r)/K) of a K-sample frequency (elementwise)."""
    return jnp.sqrt(jnp.clip(risk * (1.0 - risk), 0.0, None) / num_samples)


def branch_risk(ego, mean, chol, z, safety_distance):
    """MC near-collision probability over T steps for one branch path.

    Args:
      ego: (T, 2) ego positions; mean: (T, 2); chol: (T, 2, 2); z: (K, 2) draws;
      safety_distance: () float, d_s in metres.
    Returns (risk, se), both () float32: frequency of sample paths with a near collision at some
    step, and its binomial standard error.
    """
    risk = jnp.mean(window_hits(ego, mean, chol, z, safety_distance**2), dtype=jnp.float32)
    return risk, binomial_se(risk, z.shape[0])


def mixture_se(prob: jax.Array, branch_risks: jax.Array, num_samples: int) -> jax.Array:
    """Standard error of sum_s prob_s r_hat_s with exact weights and independent draws per branch.

    prob (S,), branch_risks (S,): sqrt(sum_s prob_s^2 r_s(1-r_s)/K), () float32.
    """
    return jnp.sqrt(jnp.sum(prob**2 * jnp.clip(branch_risks * (1.0 - branch_risks), 0.0, None)) / num_samples)


def mixture_risk(ego, prob, mean, chol, valid, z, safety_distance):
    """Near-collision probability of the ego path against one agent's mixture of branch paths.

    Args:
      ego: (T, 2); prob: (S,) branch probabilities; mean: (S, T, 2); chol: (S, T, 2, 2);
      valid: (S,) bool (padding weighs 0; a non-finite prob of a valid branch propagates to the
      result, visibly); z: (S, K, 2) draws, independent across branches
      (e.g. ``agent_branch_draws(key, 1, S, K)[0]``); safety_distance: () float.
    Returns (risk, se, branch_risks): () float32 sum_s prob_s r_hat_s, its ``mixture_se``, and the
    per-branch estimates (S,).
    """
    weights = jnp.where(valid, prob, 0.0)
    risks, _ = jax.vmap(branch_risk, in_axes=(None, 0, 0, 0, None))(ego, mean, chol, z, safety_distance)
    return jnp.sum(weights * risks), mixture_se(weights, risks, z.shape[1]), risks


def joint_risk(risks: jax.Array) -> jax.Array:
    """Probability of near colliding with any agent, agents independent: 1 - prod_j (1 - r_j).

    Reduces the last axis of ``risks`` (..., n). Computed as -expm1(sum log1p(-r)) so that risks
    near 1e-6 are not lost to float32 rounding of 1 - r.
    """
    return -jnp.expm1(jnp.sum(jnp.log1p(-risks), axis=-1))
