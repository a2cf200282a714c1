"""Polar quadrature of the near-collision probability: exact along rays, periodic rule in angle.

Same quantity as ``montecarlo`` (read its docstring for the sampling model): a sample path is
``x_t = mean_t + chol_t @ z`` with one ``z ~ N(0, I_2)`` shared by the T steps, so the risk of a
branch over a window is the standard-normal measure of ``U = union_t E_t``,
``E_t = {z : |mean_t + chol_t z - ego_t| < d_s}`` (each E_t an ellipse). In polar coordinates
``z = r u_theta`` that measure is

    P(z in U) = (1/2pi) int_0^2pi  mu_r({r >= 0 : r u_theta in U}) dtheta,
    mu_r([r1, r2]) = exp(-r1^2/2) - exp(-r2^2/2)            (the Rayleigh law of |z|).

Along one ray E_t is the interval where the quadratic ``|a_t + r b|^2 - d_s^2`` is negative,
``a_t = mean_t - ego_t``, ``b = chol_t u_theta``: its two roots, clipped to [0, R_MAX]. The
estimator evaluates the inner measure exactly (union of the T intervals, Rayleigh measure in
closed form) and the outer integral with the N-point periodic rectangle rule
``theta_i = 2pi (i + s) / N``; the shift ``s`` comes from a fixed key per (agent, branch), so the
numbers are deterministic (common random numbers: same state, same risk) and, over the shift,
unbiased. The angular integrand is continuous with square-root kinks where a ray is tangent to
an ellipse, so the rule's error falls about as N^-1.5 (against K^-0.5 for Monte Carlo).

Union along a ray. Each step's set on a ray is one interval (E_t is convex); the union of T of
them needs care with static shapes and no sort. The steps are grouped in runs of ``HULL_STEPS``
consecutive control periods (never across a decision step in the tables); each run is replaced by
the hull of its intervals, and the union of the hulls is measured exactly (``union_measure``:
uncovered ends, O(G^2) comparisons for G hulls). Consecutive steps' intervals nearly always
overlap, so the hull adds measure only where a ray leaves and re-enters the union within a run;
it never removes any: the estimate is conservative per ray, and exact with ``HULL_STEPS = 1``.
``benchmarks/risk_accuracy.py`` measures the excess against the exact union at the same
directions.

Truncation. Only |z| <= R_MAX counts (mass outside: exp(-R_MAX^2/2) = 1.5e-8 at R_MAX = 6), so
a branch that no point of that disk brings within d_s of the ego has exactly zero risk and can
be skipped exactly (``tables.far_from_every_path`` with z_max = R_MAX).

Error estimate (replaces the binomial standard error, which does not apply to a deterministic
rule): ``|Q_N - Q_{N/2}|`` (the rule against its even-indexed half, both from the same
evaluations) plus the truncation mass. For a rule with error ~ N^-p, p >= 1, the first term
exceeds Q_N's own angular error by the factor 2^p - 1 >= 1 on average; it is an estimate, not a
bound, and it does not include the hulls' (conservative) excess; ``benchmarks/risk_accuracy.py``
measures how often it covers the true error.

Non-finite inputs: a step whose ego or agent numbers are not all finite covers the whole ray
for every direction (risk 1, as every Monte Carlo draw counts as a hit there).
"""

import functools
import math

import jax
import jax.numpy as jnp

R_MAX = 6.0
"""Radius (in standard deviations of z) beyond which the quadrature ignores mass."""
TRUNCATION_MASS = math.exp(-R_MAX**2 / 2)
DEFAULT_NUM_DIRECTIONS = 16
HULL_STEPS = 2
"""Consecutive steps whose intervals along a ray are replaced by their hull (module docstring);
read when a kernel is traced."""


def ray_directions(key: jax.Array, num_directions: int) -> jax.Array:
    """N unit vectors at angles 2pi (i + s) / N, s ~ U[0, 1) from ``key``; (N, 2) float32."""
    shift = jax.random.uniform(key, (), jnp.float32)
    theta = (2.0 * jnp.pi / num_directions) * (jnp.arange(num_directions, dtype=jnp.float32) + shift)
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=-1)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def agent_branch_directions(key: jax.Array, num_agents: int, num_branches: int, num_directions: int = DEFAULT_NUM_DIRECTIONS) -> jax.Array:
    """Directions for every (agent j, branch s): ``ray_directions(fold_in(fold_in(key, j), s), N)``,
    (n, S, N, 2): the same indexing as ``montecarlo.agent_branch_draws``, so a branch's rule does
    not depend on the padding around it and the shifts are independent across (j, s)."""
    per_agent = lambda j: jax.vmap(lambda s: ray_directions(jax.random.fold_in(jax.random.fold_in(key, j), s), num_directions))(
        jnp.arange(num_branches)
    )
    return jax.vmap(per_agent)(jnp.arange(num_agents))


def rayleigh_tail(r):
    """P(|z| > r) = exp(-r^2/2) for z ~ N(0, I_2) (0 at r = inf)."""
    return jnp.exp(-0.5 * r * r)


def ray_geometry(chol: jax.Array, directions: jax.Array):
    """Per step and direction: b = chol_t u as components (bx, by) and 1/|b|^2, each (T, N),
    shared by every ego path. Written out per component (no dot product): these arrays are small
    and one elementwise pass is cheaper than a matrix-multiply call."""
    u0, u1 = directions[None, :, 0], directions[None, :, 1]
    bx = chol[:, 0, 0, None] * u0 + chol[:, 0, 1, None] * u1
    by = chol[:, 1, 0, None] * u0 + chol[:, 1, 1, None] * u1
    # Floored so that a degenerate factor (a point mass) gives the whole ray or nothing.
    bb = jnp.maximum(bx * bx + by * by, 1e-30)
    return (bx, by), bb


def ray_intervals(ego, mean, b, bb, safety_sq, finite):
    """Interval [lo, hi] of r in [0, R_MAX] where ``|mean_t + r b - ego_t| < d_s``, per ray.

    ego (Q, T, 2) for Q ego paths, mean (T, 2), b = (bx, by) and bb = |b|^2 each (T, N),
    finite (Q, T) bool. Returns lo, hi (Q, T, N); an empty interval is (inf, -inf); a non-finite
    step is (0, inf). All steps at once: the roots vectorise over (Q, T, N) in one pass.
    """
    bx, by = b
    ox = (mean[None, :, 0] - ego[..., 0])[..., None]  # a = mean - ego, (Q, T, 1)
    oy = (mean[None, :, 1] - ego[..., 1])[..., None]
    proj = ox * bx[None] + oy * by[None]  # a . b, (Q, T, N)
    excess = ox * ox + oy * oy - safety_sq  # |a|^2 - d^2
    disc = proj * proj - excess * bb[None]
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv = 1.0 / bb[None]
    lo = jnp.maximum((-proj - root) * inv, 0.0)
    hi = jnp.minimum((-proj + root) * inv, R_MAX)
    ok = (disc > 0.0) & (hi > lo)
    bad = ~finite[..., None]
    lo = jnp.where(bad, 0.0, jnp.where(ok, lo, jnp.inf))
    hi = jnp.where(bad, jnp.inf, jnp.where(ok, hi, -jnp.inf))
    return lo, hi


def agent_finite(mean, chol):
    """(T,) bool: the agent's mean and Cholesky factor at step t are finite."""
    return jnp.all(jnp.isfinite(mean), axis=-1) & jnp.all(jnp.isfinite(chol), axis=(-2, -1))


def window_hulls(ego, mean, b, bb, finite_agent, safety_sq):
    """Per ray, the hulls of the intervals of consecutive groups of HULL_STEPS steps.

    ego (Q, T, 2), mean (T, 2), b and bb (``ray_geometry``), finite_agent (T,) bool.
    Returns lo, hi (Q, G, N) with G = ceil(T / HULL_STEPS); an empty hull is (inf, -inf).
    """
    finite = jnp.all(jnp.isfinite(ego), axis=-1) & finite_agent[None]  # (Q, T)
    lo, hi = ray_intervals(ego, mean, b, bb, safety_sq, finite)
    q, steps, n = lo.shape
    groups = -(-steps // HULL_STEPS)
    pad = groups * HULL_STEPS - steps
    if pad:
        lo = jnp.concatenate([lo, jnp.full((q, pad, n), jnp.inf, lo.dtype)], axis=1)
        hi = jnp.concatenate([hi, jnp.full((q, pad, n), -jnp.inf, hi.dtype)], axis=1)
    lo = jnp.min(lo.reshape(q, groups, HULL_STEPS, n), axis=2)
    hi = jnp.max(hi.reshape(q, groups, HULL_STEPS, n), axis=2)
    return lo, hi


def union_measure(lo, hi):
    """Rayleigh measure of the union of G intervals per ray, exactly; lo, hi (Q, G, N) -> (Q, N).

    Without sorting: a left end that lies in no other interval (ties broken by index) starts a
    piece of the union and a right end that lies in no other interval ends one, so the measure
    is sum over uncovered left ends of exp(-lo^2/2) minus the same over uncovered right ends.
    O(G^2) comparisons per ray, for the few hulls of a window.
    """
    groups = lo.shape[1]
    nonempty = lo < hi
    total = jnp.zeros(lo.shape[:1] + lo.shape[2:], lo.dtype)
    for i in range(groups):
        start_covered = jnp.zeros_like(nonempty[:, i])
        end_covered = jnp.zeros_like(nonempty[:, i])
        for j in range(groups):
            if j == i:
                continue
            before = lo[:, j] < lo[:, i] if j > i else lo[:, j] <= lo[:, i]
            after = hi[:, j] > hi[:, i] if j > i else hi[:, j] >= hi[:, i]
            start_covered |= nonempty[:, j] & before & (lo[:, i] <= hi[:, j])
            end_covered |= nonempty[:, j] & after & (lo[:, j] <= hi[:, i])
        ok = nonempty[:, i]
        total = total + jnp.where(ok & ~start_covered, rayleigh_tail(lo[:, i]), 0.0)
        total = total - jnp.where(ok & ~end_covered, rayleigh_tail(hi[:, i]), 0.0)
    return jnp.maximum(total, 0.0)


def ray_sums(measure):
    """(mean over all N directions, over the even-indexed N/2), each (Q,), from one reduction."""
    q, n = measure.shape
    sums = jnp.sum(measure.reshape(q, n // 2, 2), axis=1)  # (Q, 2): [even, odd] directions
    return (sums[:, 0] + sums[:, 1]) / n, sums[:, 0] / (n // 2)


def branch_risk(ego, mean, chol, directions, safety_distance, decision_clocks=None):
    """Polar-quadrature near-collision probability over T steps for one branch path.

    Args: ego (T, 2), mean (T, 2), chol (T, 2, 2), directions (N, 2) unit vectors, N even
    (``ray_directions``), safety_distance () in metres; decision_clocks (static, optional):
    start a new hull group at every multiple of c, as the risk tables do (their number for the
    whole window is then this one).
    Returns (risk, err), () float32: the quadrature and its error estimate (module docstring).
    """
    b, bb = ray_geometry(chol, directions)
    finite_agent = agent_finite(mean, chol)
    safety_sq = jnp.asarray(safety_distance, jnp.float32) ** 2
    steps = ego.shape[0]
    c = steps if decision_clocks is None else decision_clocks
    hulls = [window_hulls(ego[None, w], mean[w], (b[0][w], b[1][w]), bb[w], finite_agent[w], safety_sq)
             for w in (slice(t, min(t + c, steps)) for t in range(0, steps, c))]
    lo = jnp.concatenate([h[0] for h in hulls], axis=1)
    hi = jnp.concatenate([h[1] for h in hulls], axis=1)
    full, half = ray_sums(union_measure(lo, hi))
    return full[0], jnp.abs(full[0] - half[0]) + TRUNCATION_MASS
