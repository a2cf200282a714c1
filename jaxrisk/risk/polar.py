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

Union along a ray. The intervals are merged in time order into ``SLOTS`` disjoint slots
(static shapes, no sort). An interval that overlaps slots joins them; one that overlaps none
takes a free slot; when none is free (the ray meets more than SLOTS separate pieces of U) it is
merged with its nearest slot, which fills the gap between them: the measure is then an
over-estimate (conservative) by at most the filled measure, which is accumulated exactly and
reported in the error estimate. With one slot per ray the estimate is the measure of the
"radial hull" of U; two slots are exact on every ray that crosses U in at most two pieces.

Truncation. Only |z| <= R_MAX counts (mass outside: exp(-R_MAX^2/2) = 1.5e-8 at R_MAX = 6), so
a branch that no point of that disk brings within d_s of the ego has exactly zero risk and can
be skipped exactly (``tables.far_from_every_path`` with z_max = R_MAX).

Error estimate (replaces the binomial standard error, which does not apply to a deterministic
rule): ``|Q_N - Q_{N/2}|`` (the rule against its even-indexed half, both from the same
evaluations) plus the overflow measure plus the truncation mass. For a rule with error ~ N^-p,
p >= 1, the first term bounds Q_N's own error up to the constant 1/(2^p - 1) <= 1; it is an
estimate, not a bound (``benchmarks/risk_accuracy.py`` measures how often it covers the true
error).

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
DEFAULT_NUM_DIRECTIONS = 32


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


def empty_hull(shape):
    """Per ray (lo, hi): an empty hull (inf, -inf)."""
    return jnp.full(shape, jnp.inf, jnp.float32), jnp.full(shape, -jnp.inf, jnp.float32)


def hull_measure(hull):
    """Per ray: Rayleigh measure of the hull [lo, hi] (0 when empty)."""
    h_lo, h_hi = hull
    return jnp.where(h_lo < h_hi, rayleigh_tail(h_lo) - rayleigh_tail(h_hi), 0.0)


def agent_finite(mean, chol):
    """(T,) bool: the agent's mean and Cholesky factor at step t are finite."""
    return jnp.all(jnp.isfinite(mean), axis=-1) & jnp.all(jnp.isfinite(chol), axis=(-2, -1))


def sweep_window(hull, ego, mean, b, bb, finite_agent, safety_sq):
    """Add the intervals of T steps for Q ego paths to the per-ray hulls (Q, N).

    ego (Q, T, 2), mean (T, 2), b and bb (``ray_geometry``), finite_agent (T,) bool. The
    intervals of all steps are computed in one vectorised pass and reduced over steps.
    """
    finite = jnp.all(jnp.isfinite(ego), axis=-1) & finite_agent[None]  # (Q, T)
    lo, hi = ray_intervals(ego, mean, b, bb, safety_sq, finite)
    return jnp.minimum(hull[0], jnp.min(lo, axis=-2)), jnp.maximum(hull[1], jnp.max(hi, axis=-2))


def ray_sums(hull):
    """(measure with all N directions, with the even-indexed N/2), each (Q,), from one reduction."""
    measure = hull_measure(hull)
    q, n = measure.shape
    sums = jnp.sum(measure.reshape(q, n // 2, 2), axis=1)  # (Q, 2): [even, odd] directions
    return (sums[:, 0] + sums[:, 1]) / n, sums[:, 0] / (n // 2)


def branch_risk(ego, mean, chol, directions, safety_distance):
    """Polar-quadrature near-collision probability over T steps for one branch path.

    Args: ego (T, 2), mean (T, 2), chol (T, 2, 2), directions (N, 2) unit vectors, N even
    (``ray_directions``), safety_distance () in metres.
    Returns (risk, err), () float32: the quadrature and its error estimate (module docstring).
    """
    b, bb = ray_geometry(chol, directions)
    hull = sweep_window(empty_hull((1, directions.shape[0])), ego[None], mean, b, bb, agent_finite(mean, chol),
                        jnp.asarray(safety_distance, jnp.float32) ** 2)
    full, half = ray_sums(hull)
    return full[0], jnp.abs(full[0] - half[0]) + TRUNCATION_MASS
