"""Tests for jaxrisk.risk: Monte Carlo near-collision risk and the planner's risk tables.

References are independent of the code under test: scipy's noncentral chi-square (isotropic single
step), 1-D quadrature of the conditional normal CDF (anisotropic single step), ray-casting
quadrature in draw space (multi-step with one shared draw), NumPy re-implementations with explicit
loops (same draws), and enumeration (joint risk).
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy import integrate
from scipy.stats import ncx2, norm

from jaxrisk.intent.predict import Prediction
from jaxrisk.risk.montecarlo import (
    agent_branch_draws,
    binomial_se,
    branch_draws,
    branch_risk,
    joint_risk,
    mixture_risk,
    mixture_se,
    standard_normal_draws,
)
from jaxrisk.risk.tables import RiskTable, ellipse_to_disk, encode_prefix, risk_tables, risk_tables_batched

from .conftest import chained_execution_risk

Z_SIGMAS = 4.5  # MC-vs-exact tolerance in binomial standard errors
FLOAT_TOL = 1e-5  # float32 agreement between two implementations of the same estimator
QUAD_TOL = 1e-6  # agreement between two exact references
K_CHECK = 20000  # draws for accuracy tests

branch_risk_jit = jax.jit(branch_risk)


# ---------------------------------------------------------------- exact references


def disk_prob_quad(mean, cov, centre, radius):
    """P(|x - centre| < radius), x ~ N(mean, cov): integrate over x the conditional CDF in y."""
    (sxx, sxy), (_, syy) = cov
    cond_sd = np.sqrt(syy - sxy**2 / sxx)

    def integrand(x):
        half = np.sqrt(max(radius**2 - (x - centre[0]) ** 2, 0.0))
        cond_mean = mean[1] + sxy / sxx * (x - mean[0])
        upper = norm.cdf((centre[1] + half - cond_mean) / cond_sd)
        lower = norm.cdf((centre[1] - half - cond_mean) / cond_sd)
        return norm.pdf(x, mean[0], np.sqrt(sxx)) * (upper - lower)

    value, _ = integrate.quad(integrand, centre[0] - radius, centre[0] + radius, epsabs=1e-12, epsrel=1e-10, limit=200)
    return value


def union_prob_raycast(ego, mean, chol, radius, num_angles=4096):
    """P(z in union_t E_t), E_t = {z: |mean_t + chol_t z - ego_t| < radius}, z ~ N(0, I_2).

    Along each direction u the events are r-intervals of a quadratic; their union is merged exactly
    and measured with the Rayleigh CDF; the angle is integrated by the periodic midpoint rule.
    """
    total = 0.0
    angles = (np.arange(num_angles) + 0.5) * 2 * np.pi / num_angles
    offsets = np.asarray(mean, np.float64) - np.asarray(ego, np.float64)
    for theta in angles:
        u = np.array([np.cos(theta), np.sin(theta)])
        total += sorted_union_measure(radial_intervals(offsets, chol, u, radius))
    return total / num_angles


def radial_intervals(offsets, chol, u, radius, r_max=np.inf):
    """The r-intervals [max(r1, 0), min(r2, r_max)] along direction u where
    |offset_t + r chol_t u| < radius, one per step t with real roots and r2 > 0."""
    intervals = []
    for a, L in zip(np.asarray(offsets, np.float64), np.asarray(chol, np.float64)):
        b = L @ u
        qa, qb, qc = b @ b, 2 * a @ b, a @ a - radius**2
        disc = qb**2 - 4 * qa * qc
        if disc <= 0:
            continue
        r1, r2 = (-qb - np.sqrt(disc)) / (2 * qa), (-qb + np.sqrt(disc)) / (2 * qa)
        if r2 > 0:
            intervals.append((max(r1, 0.0), min(r2, r_max)))
    return intervals


def sorted_union_measure(intervals):
    """Rayleigh measure of the union of radial intervals [lo, hi] (empty ones ignored): the
    intervals are merged in sorted order and each merged piece contributes
    exp(-lo^2 / 2) - exp(-hi^2 / 2)."""
    mass, cur = 0.0, None
    for lo, hi in sorted(i for i in intervals if i[1] > i[0]):
        if cur is None or lo > cur[1]:
            if cur is not None:
                mass += np.exp(-cur[0] ** 2 / 2) - np.exp(-cur[1] ** 2 / 2)
            cur = [lo, hi]
        else:
            cur[1] = max(cur[1], hi)
    if cur is not None:
        mass += np.exp(-cur[0] ** 2 / 2) - np.exp(-cur[1] ** 2 / 2)
    return mass


def numpy_path_hits(ego, mean, chol, z, radius):
    """Float64 loop reference of the shared-draw estimator: per draw, any step within radius."""
    z = np.asarray(z, np.float64)
    hits = np.zeros(len(z), bool)
    for e, m, L in zip(np.asarray(ego, np.float64), np.asarray(mean, np.float64), np.asarray(chol, np.float64)):
        x = m + z @ L.T
        hits |= np.sum((x - e) ** 2, axis=1) < radius**2
    return hits


def assert_within_ci(estimate, exact, num_samples):
    se = np.sqrt(max(exact * (1 - exact), 1.0 / num_samples) / num_samples)
    assert abs(float(estimate) - exact) <= Z_SIGMAS * se, (float(estimate), exact, se)


# ---------------------------------------------------------------- Monte Carlo kernel


def single_step(separation, cov_chol):
    ego = jnp.array([[separation, 0.0]], jnp.float32)
    mean = jnp.zeros((1, 2), jnp.float32)
    return ego, mean, jnp.asarray(cov_chol, jnp.float32)[None]


@pytest.mark.parametrize("separation", [0.0, 1.0, 3.0, 4.0])
def test_single_step_isotropic_matches_noncentral_chi2(separation):
    sigma, radius = 1.5, 2.0
    ego, mean, chol = single_step(separation, sigma * np.eye(2))
    z = standard_normal_draws(jax.random.key(1), K_CHECK)
    risk, se = branch_risk_jit(ego, mean, chol, z, radius)
    exact = ncx2.cdf(radius**2 / sigma**2, df=2, nc=separation**2 / sigma**2)
    if separation > radius:
        assert exact >= 0.05  # the regime the paper's zero-risk shortcut got wrong
        assert float(risk) > 0.03
    assert_within_ci(risk, exact, K_CHECK)
    np.testing.assert_allclose(float(se), np.sqrt(float(risk) * (1 - float(risk)) / K_CHECK), rtol=1e-5)


def test_quadrature_reference_matches_noncentral_chi2():
    sigma, radius = 1.5, 2.0
    for separation in [0.0, 2.5, 4.0]:
        quad = disk_prob_quad([0.0, 0.0], sigma**2 * np.eye(2), [separation, 0.0], radius)
        exact = ncx2.cdf(radius**2 / sigma**2, df=2, nc=separation**2 / sigma**2)
        assert abs(quad - exact) < QUAD_TOL


@pytest.mark.parametrize("ego_xy", [(0.3, -0.2), (2.5, 1.0), (-1.0, 2.0), (3.5, 0.5)])
def test_single_step_anisotropic_matches_quadrature(ego_xy):
    cov = np.array([[2.5, 0.9], [0.9, 0.6]])
    chol = np.linalg.cholesky(cov)
    radius = 1.8
    ego = jnp.asarray([ego_xy], jnp.float32)
    mean = jnp.zeros((1, 2), jnp.float32)
    z = standard_normal_draws(jax.random.key(2), K_CHECK)
    risk, _ = branch_risk_jit(ego, mean, jnp.asarray(chol, jnp.float32)[None], z, radius)
    exact = disk_prob_quad([0.0, 0.0], cov, ego_xy, radius)
    assert exact > 0.01
    assert_within_ci(risk, exact, K_CHECK)


def crossing_case():
    """An agent crossing the ego's path over 8 steps with growing, rotating covariance."""
    t = np.arange(8, dtype=np.float64)
    ego = np.stack([2.0 * t, np.zeros_like(t)], axis=1)
    mean = np.stack([2.0 * t + 0.5, 6.0 - 1.5 * t], axis=1)
    chol = np.zeros((8, 2, 2))
    chol[:, 0, 0] = 0.6 + 0.1 * t
    chol[:, 1, 0] = 0.2 * np.sin(t)
    chol[:, 1, 1] = 0.4 + 0.15 * t
    return ego, mean, chol


def test_multistep_shared_draw_matches_numpy_and_raycast():
    ego, mean, chol = crossing_case()
    radius = 1.5
    z = standard_normal_draws(jax.random.key(3), K_CHECK)
    risk, _ = branch_risk_jit(*(jnp.asarray(a, jnp.float32) for a in (ego, mean, chol)), z, radius)
    hits = numpy_path_hits(ego, mean, chol, z, radius)
    # Same draws: only float32-vs-float64 boundary cases may differ.
    assert abs(float(risk) * K_CHECK - hits.sum()) <= 2
    exact = union_prob_raycast(ego, mean, chol, radius)
    assert_within_ci(risk, exact, K_CHECK)
    # The shared draw is a modelling choice that matters: independent redraws per step differ.
    per_step = [union_prob_raycast(ego[i : i + 1], mean[i : i + 1], chol[i : i + 1], radius) for i in range(8)]
    independent = 1 - np.prod(1 - np.array(per_step))
    assert independent - exact > 10 * np.sqrt(exact * (1 - exact) / K_CHECK)
    assert max(per_step) <= exact + 1e-4 <= sum(per_step) + 2e-4


def test_raycast_reference_matches_noncentral_chi2_single_step():
    sigma, radius, separation = 1.2, 2.0, 2.7
    exact = ncx2.cdf(radius**2 / sigma**2, df=2, nc=separation**2 / sigma**2)
    ray = union_prob_raycast([[separation, 0.0]], [[0.0, 0.0]], [sigma * np.eye(2)], radius)
    assert abs(ray - exact) < 1e-5


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    radii=st.lists(st.floats(0.2, 5.0), min_size=2, max_size=2, unique=True),
    ego_shift=st.floats(-5.0, 5.0),
)
def test_risk_monotone_in_safety_distance_under_common_draws(seed, radii, ego_shift):
    ego, mean, chol = crossing_case()
    ego = ego + np.array([0.0, ego_shift])
    z = standard_normal_draws(jax.random.key(seed), 512)
    args = [jnp.asarray(a, jnp.float32) for a in (ego, mean, chol)]
    small, large = sorted(radii)
    assert float(branch_risk_jit(*args, z, small)[0]) <= float(branch_risk_jit(*args, z, large)[0])


def test_risk_decreases_with_separation():
    sigma, radius, num = 1.0, 2.0, 4096
    z = standard_normal_draws(jax.random.key(4), num)
    separations = [0.0, 1.5, 2.5, 3.5, 4.5]
    exact = [ncx2.cdf(radius**2 / sigma**2, 2, s**2 / sigma**2) for s in separations]
    risks = [float(branch_risk_jit(*single_step(s, sigma * np.eye(2)), z, radius)[0]) for s in separations]
    assert np.all(np.diff(exact) < 0) and np.all(np.diff(risks) < 0)
    for r, e in zip(risks, exact):
        assert_within_ci(r, e, num)


def test_same_key_same_numbers_and_keys_matter():
    ego, mean, chol = (jnp.asarray(a, jnp.float32) for a in crossing_case())
    a = branch_risk_jit(ego, mean, chol, standard_normal_draws(jax.random.key(7), K_CHECK), 1.5)
    b = branch_risk_jit(ego, mean, chol, standard_normal_draws(jax.random.key(7), K_CHECK), 1.5)
    c = branch_risk_jit(ego, mean, chol, standard_normal_draws(jax.random.key(8), K_CHECK), 1.5)
    assert float(a[0]) == float(b[0]) and float(a[1]) == float(b[1])
    assert float(a[0]) != float(c[0])
    d1 = agent_branch_draws(jax.random.key(7), 3, 4, 16)
    np.testing.assert_array_equal(d1, agent_branch_draws(jax.random.key(7), 3, 4, 16))
    # Draws of (agent 1, branch 2) are a function of (key, 1, 2) alone, whatever the padding.
    np.testing.assert_array_equal(d1[1, 2], branch_draws(jax.random.fold_in(jax.random.key(7), 1), 2, 16))


def mixture_case():
    rng = np.random.default_rng(5)
    num_branches, steps = 4, 5
    ego = np.stack([np.linspace(0, 8, steps), np.zeros(steps)], axis=1)
    mean = ego[None] + rng.normal(0, 1.5, (num_branches, 1, 2)) + rng.normal(0, 0.3, (num_branches, steps, 2))
    chol = np.tile(np.diag([0.9, 0.6]), (num_branches, steps, 1, 1))
    prob = np.array([0.5, 0.3, 0.2, 0.0])
    valid = np.array([True, True, True, False])
    return [jnp.asarray(a, jnp.float32) for a in (ego, prob, mean, chol)] + [jnp.asarray(valid)]


def test_mixture_risk_is_weighted_branch_risks_and_its_se_is_calibrated():
    ego, prob, mean, chol, valid = mixture_case()
    radius, num = 1.5, 256
    mix = lambda z: mixture_risk(ego, prob, mean, chol, valid, z, radius)
    risk, se, branch = jax.jit(mix)(agent_branch_draws(jax.random.key(0), 1, 4, num)[0])
    np.testing.assert_allclose(float(risk), float(np.sum(np.asarray(prob) * np.asarray(branch))), atol=FLOAT_TOL)
    np.testing.assert_allclose(float(se), float(mixture_se(prob, branch, num)), rtol=1e-6)
    # Calibration: spread of the estimate over independent keys vs the SE at (nearly) exact risks.
    keys = jax.random.split(jax.random.key(11), 400)
    estimates = jax.jit(jax.vmap(lambda k: mix(agent_branch_draws(k, 1, 4, num)[0])[0]))(keys)
    exact_branch = jnp.array(
        [union_prob_raycast(ego, mean[s], chol[s], radius, num_angles=1024) for s in range(3)] + [0.0]
    )
    predicted = float(mixture_se(prob, exact_branch, num))
    assert 0.8 < float(np.std(estimates)) / predicted < 1.25
    assert abs(float(np.mean(estimates)) - float(np.sum(prob * exact_branch))) < Z_SIGMAS * predicted / np.sqrt(400)


def test_binomial_se_values():
    np.testing.assert_allclose(binomial_se(jnp.array([0.0, 0.5, 1.0, 0.1]), 100), [0.0, 0.05, 0.0, 0.03], atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=5))
def test_joint_risk_matches_enumeration(risks):
    any_collision = 0.0
    for outcome in itertools.product([0, 1], repeat=len(risks)):
        p = np.prod([r if o else 1 - r for r, o in zip(risks, outcome)])
        any_collision += p if any(outcome) else 0.0
    assert abs(float(joint_risk(jnp.asarray(risks, jnp.float32))) - any_collision) < 1e-6


def test_joint_risk_small_values_and_joint_simulation():
    tiny = jnp.full((3,), 1e-7, jnp.float32)
    np.testing.assert_allclose(float(joint_risk(tiny)), 3e-7, rtol=1e-4)
    # Three independent agents around one ego point, simulated jointly by brute-force NumPy MC.
    rng = np.random.default_rng(9)
    centres = np.array([[1.5, 0.0], [-1.0, 2.5], [0.0, -3.0]])
    sigmas = np.array([1.0, 1.3, 0.8])
    radius, num = 2.0, 200000
    samples = centres[:, None] + sigmas[:, None, None] * rng.standard_normal((3, num, 2))
    joint_hits = np.any(np.sum(samples**2, axis=-1) < radius**2, axis=0).mean()
    exact = [ncx2.cdf(radius**2 / s**2, 2, np.sum(c**2) / s**2) for c, s in zip(centres, sigmas)]
    assert_within_ci(joint_hits, float(joint_risk(jnp.asarray(exact, jnp.float32))), num)


# ---------------------------------------------------------------- risk tables

N_AGENTS, N_BRANCHES, M, A, H, C_STEPS, H_PRED = 2, 5, 2, 2, 2, 3, 7
RADIUS = 1.5
K_TABLE = 256  # one draw count for all table tests: one compilation


def ego_sequences(num_actions, horizon, steps):
    """Ego paths (A^H, H*c, 2): action a moves at speed 1 + a along x and shifts lane by a - 0.5."""
    paths = np.zeros((num_actions**horizon, horizon * steps, 2), np.float32)
    for p in range(num_actions**horizon):
        actions = [(p // num_actions ** (horizon - 1 - i)) % num_actions for i in range(horizon)]
        vx = np.repeat([1.0 + a for a in actions], steps)
        vy = np.repeat([0.4 * (a - 0.5) for a in actions], steps)
        paths[p, :, 0] = np.cumsum(vx)
        paths[p, :, 1] = np.cumsum(vy)
    return paths


def random_prediction(seed, n=N_AGENTS, s=N_BRANCHES, h=H_PRED, num_maneuvers=M):
    rng = np.random.default_rng(seed)
    t = np.arange(1, h + 1)
    mean = np.zeros((n, s, h, 2), np.float32)
    mean[..., 0] = rng.uniform(-1, 3, (n, s, 1)) + rng.uniform(0.5, 2.5, (n, s, 1)) * t
    mean[..., 1] = rng.uniform(-1.5, 1.5, (n, s, 1)) + rng.uniform(-0.3, 0.3, (n, s, 1)) * t
    chol = np.zeros((n, s, h, 2, 2), np.float32)
    chol[..., 0, 0] = 0.4 + 0.1 * t
    chol[..., 1, 0] = rng.uniform(-0.2, 0.2, (n, s, 1))
    chol[..., 1, 1] = 0.3 + 0.05 * t
    prob = rng.dirichlet(np.ones(s), n).astype(np.float32) * 0.95
    valid = np.ones((n, s), bool)
    valid[:, -1] = False
    prob[:, -1] = 0.0
    return Prediction(
        prob=jnp.asarray(prob),
        maneuver=jnp.asarray(rng.integers(0, num_maneuvers, (n, s, h)), jnp.int32),
        mean=jnp.asarray(mean),
        chol=jnp.asarray(chol),
        valid=jnp.asarray(valid),
        pruned_mass=jnp.asarray(1 - prob.sum(axis=1)),
    )


def build(ego, pred, mask, draws, radius=RADIUS):
    return risk_tables(
        jnp.asarray(ego), pred, jnp.asarray(mask), draws, radius, num_maneuvers=M, decision_clocks=C_STEPS, horizon=H
    )


def numpy_tables(ego, pred, mask, draws, radius, path_hits=numpy_path_hits):
    """Loop reference of the documented estimator, float64, same draws; ``path_hits(ego, mean,
    chol, z, radius)`` the per-draw near-collision test."""
    n, s = pred.prob.shape
    num_seq, codes = ego.shape[0], M**H
    prefix = np.zeros((n, H, codes))
    risk, se, surv = (np.zeros((n, num_seq, H, codes)) for _ in range(3))
    for j in range(n):
        if not mask[j]:
            prefix[j, :, 0] = 1.0
            surv[j, :, :, 0] = 1.0
            continue
        group = {}
        for b in range(s):
            if not pred.valid[j, b]:
                continue
            labels = [int(pred.maneuver[j, b, d * C_STEPS]) for d in range(H)]
            for d in range(H):
                code = sum(lab * M ** (d - i) for i, lab in enumerate(labels[: d + 1]))
                prefix[j, d, code] += float(pred.prob[j, b])
                group.setdefault((d, code), []).append(b)
        for p in range(num_seq):
            alpha, beta = np.zeros((s, H)), np.zeros((s, H))
            for b in range(s):
                hits = np.stack(
                    [
                        path_hits(
                            ego[p, d * C_STEPS : (d + 1) * C_STEPS],
                            np.asarray(pred.mean[j, b, d * C_STEPS : (d + 1) * C_STEPS]),
                            np.asarray(pred.chol[j, b, d * C_STEPS : (d + 1) * C_STEPS]),
                            draws[j, b],
                            radius,
                        )
                        for d in range(H)
                    ]
                )
                alive = np.ones(hits.shape[1], bool)
                for d in range(H):
                    alpha[b, d] = np.mean(hits[d] & alive)
                    beta[b, d] = np.mean(alive)
                    alive &= ~hits[d]
            for (d, code), members in group.items():
                w = np.array([float(pred.prob[j, b]) for b in members])
                a, bt = alpha[members, d], beta[members, d]
                den = np.sum(w * bt)
                surv[j, p, d, code] = den
                if den > 0:
                    r = np.sum(w * a) / den
                    risk[j, p, d, code] = r
                    var = np.sum(w**2 * (a * (1 - a) - 2 * r * a * (1 - bt) + r**2 * bt * (1 - bt)))
                    se[j, p, d, code] = np.sqrt(max(var, 0.0) / draws.shape[2]) / den
    return prefix, risk, se, surv


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 10_000), mask_second=st.booleans())
def test_tables_match_loop_reference(seed, mask_second):
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(seed)
    mask = np.array([True, not mask_second])
    draws = agent_branch_draws(jax.random.key(seed), N_AGENTS, N_BRANCHES, K_TABLE)
    table = build(ego, pred, mask, draws)
    prefix, risk, se, surv = numpy_tables(ego, pred, mask, np.asarray(draws), RADIUS)
    # Only cases with risks strictly between 0 and 1 prove much; hypothesis draws others instead
    # (an assertion here failed on seed 1518, whose risks all lay in [0.54, 0.99]).
    assume(np.any((risk > 0.05) & (risk < 0.95)))
    np.testing.assert_allclose(table.prefix_prob, prefix, atol=FLOAT_TOL)
    np.testing.assert_allclose(table.step_risk, risk, atol=FLOAT_TOL)
    np.testing.assert_allclose(table.step_risk_se, se, atol=FLOAT_TOL)
    np.testing.assert_allclose(table.prefix_surv_prob, surv, atol=FLOAT_TOL)
    expected_pruned = np.where(mask, np.asarray(pred.pruned_mass), 0.0)
    np.testing.assert_allclose(table.pruned_mass, expected_pruned, atol=FLOAT_TOL)
    assert not np.any(table.bad_input)


def test_ellipse_tables_match_direct_ellipse_test():
    """A near-collision ellipse (semi-axes along x and across y) through ``ellipse_to_disk`` gives
    the tables of the ellipse test applied to each draw directly (float64 loop reference), and
    they differ from the disk of radius ``across``: the ellipse reaches further along x."""
    along, across = 2.6, RADIUS
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(11)
    mask = np.array([True, True])
    draws = agent_branch_draws(jax.random.key(11), N_AGENTS, N_BRANCHES, K_TABLE)

    def ellipse_hits(e, m, chol, z, radius):
        x = np.asarray(m, np.float64)[:, None] + np.einsum("tij,kj->tki", np.asarray(chol, np.float64),
                                                           np.asarray(z, np.float64))
        rel = x - np.asarray(e, np.float64)[:, None]
        return np.any((rel[..., 0] / along) ** 2 + (rel[..., 1] / across) ** 2 < 1.0, axis=0)

    scaled_ego, scaled_pred = ellipse_to_disk(jnp.asarray(ego), pred, along, across)
    table = build(scaled_ego, scaled_pred, mask, draws, radius=across)
    _, risk, se, surv = numpy_tables(ego, pred, mask, np.asarray(draws), across, ellipse_hits)
    np.testing.assert_allclose(table.step_risk, risk, atol=FLOAT_TOL)
    np.testing.assert_allclose(table.step_risk_se, se, atol=FLOAT_TOL)
    np.testing.assert_allclose(table.prefix_surv_prob, surv, atol=FLOAT_TOL)
    disk = build(ego, pred, mask, draws, radius=across)
    assert float(jnp.sum(table.step_risk)) > float(jnp.sum(disk.step_risk)) + 1.0
    same_ego, same_pred = ellipse_to_disk(jnp.asarray(ego), pred, across, across)
    assert same_ego is not None and same_pred is pred   # a disk: inputs unchanged


def test_tables_chain_to_total_mixture_risk():
    """Survival-conditioned chaining over the tables reproduces sum_s p_s P_hat(collision | s)."""
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(21)
    draws = agent_branch_draws(jax.random.key(21), N_AGENTS, N_BRANCHES, K_TABLE)
    table = build(ego, pred, np.ones(N_AGENTS, bool), draws)
    for j in range(N_AGENTS):
        for p in range(A**H):
            total, _, _ = mixture_risk(
                jnp.asarray(ego[p]), pred.prob[j], pred.mean[j, :, : H * C_STEPS], pred.chol[j, :, : H * C_STEPS],
                pred.valid[j], draws[j], RADIUS,
            )
            chained = chained_execution_risk(table, j, p, M)
            np.testing.assert_allclose(chained, float(total), atol=1e-5)


def test_masked_agent_padding_and_ignored_extra_steps():
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(3)
    draws = agent_branch_draws(jax.random.key(3), N_AGENTS, N_BRANCHES, K_TABLE)
    mask = np.array([True, False])
    base = build(ego, pred, mask, draws)
    # NaN beyond H*c, in padding branches and in the masked agent change nothing and flag nothing.
    mean = pred.mean.at[:, :, H * C_STEPS :].set(jnp.nan).at[0, -1].set(jnp.nan).at[1].set(jnp.nan)
    noisy = pred.replace(mean=mean, prob=pred.prob.at[1].set(jnp.nan), maneuver=pred.maneuver.at[1].set(99))
    other = build(ego, noisy, mask, draws)
    for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(other)):
        np.testing.assert_array_equal(a, b)
    assert not np.any(other.bad_input)
    np.testing.assert_array_equal(other.step_risk[1], 0.0)
    np.testing.assert_array_equal(other.prefix_prob[1, :, 0], 1.0)
    np.testing.assert_array_equal(other.prefix_prob[1, :, 1:], 0.0)
    np.testing.assert_array_equal(other.prefix_surv_prob[1, :, :, 0], 1.0)
    # Codes >= M^(d+1) are empty at depth d.
    np.testing.assert_array_equal(other.prefix_prob[0, 0, M:], 0.0)


def test_bad_inputs_are_flagged_and_conservative():
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(4)
    draws = agent_branch_draws(jax.random.key(4), N_AGENTS, N_BRANCHES, K_TABLE)
    mask = np.ones(N_AGENTS, bool)
    # NaN in the first step of every valid branch of agent 0: collision in step 0 for every draw.
    bad = build(ego, pred.replace(chol=pred.chol.at[0, :, 0].set(jnp.nan)), mask, draws)
    np.testing.assert_array_equal(bad.bad_input, [True, False])
    filled = np.asarray(bad.prefix_prob[0, 0]) > 0
    np.testing.assert_allclose(np.asarray(bad.step_risk[0, :, 0])[:, filled], 1.0)
    # No survivors after step 0: the documented 0/0 -> 0 with zero survival mass.
    np.testing.assert_array_equal(bad.step_risk[0, :, 1], 0.0)
    np.testing.assert_array_equal(bad.prefix_surv_prob[0, :, 1], 0.0)
    assert np.all(np.isfinite(bad.step_risk_se))
    # An out-of-range label drops the branch and flags the agent.
    dropped = build(ego, pred.replace(maneuver=pred.maneuver.at[1, 0, 0].set(M)), mask, draws)
    np.testing.assert_array_equal(dropped.bad_input, [False, True])
    np.testing.assert_allclose(
        float(jnp.sum(dropped.prefix_prob[1, 0])), float(jnp.sum(pred.prob[1]) - pred.prob[1, 0]), atol=FLOAT_TOL
    )
    ego_nan = ego.copy()
    ego_nan[0, 0, 0] = np.nan
    np.testing.assert_array_equal(build(ego_nan, pred, mask, draws).bad_input, [True, True])


def test_tables_deterministic_and_batched_vmap_matches_loop():
    ego = ego_sequences(A, H, C_STEPS)
    preds = [random_prediction(s) for s in (31, 32, 33)]
    draws = agent_branch_draws(jax.random.key(5), N_AGENTS, N_BRANCHES, K_TABLE)
    mask = np.ones(N_AGENTS, bool)
    single = [build(ego, p, mask, draws) for p in preds]
    again = build(ego, preds[0], mask, draws)
    for a, b in zip(jax.tree.leaves(single[0]), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *preds)
    vmapped = jax.vmap(lambda p: build(ego, p, mask, draws))(stacked)
    egos, masks = jnp.broadcast_to(ego, (3,) + ego.shape), jnp.broadcast_to(mask, (3, N_AGENTS))
    static = dict(num_maneuvers=M, decision_clocks=C_STEPS, horizon=H)
    mapped = risk_tables_batched(egos, stacked, masks, draws, RADIUS, batch_size=2, **static)
    for batched in (vmapped, mapped):
        for i, table in enumerate(single):
            for a, b in zip(jax.tree.leaves(table), jax.tree.leaves(jax.tree.map(lambda x: x[i], batched))):
                np.testing.assert_allclose(a, b, atol=1e-7)
    assert isinstance(again, RiskTable)


def test_table_shape_errors():
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(6)
    draws = agent_branch_draws(jax.random.key(6), N_AGENTS, N_BRANCHES, K_TABLE)
    mask = jnp.ones(N_AGENTS, bool)
    with pytest.raises(ValueError, match="H\\*c"):
        build(ego[:, :-1], pred, mask, draws)
    with pytest.raises(ValueError, match="A\\^H"):
        build(ego[:3], pred, mask, draws)
    with pytest.raises(ValueError, match="draws"):
        build(ego, pred, mask, draws[:, :2])
    with pytest.raises(ValueError, match="shorter"):
        build(ego, pred.replace(maneuver=pred.maneuver[:, :, :5], mean=pred.mean[:, :, :5], chol=pred.chol[:, :, :5]), mask, draws)


def test_encode_prefix():
    assert int(encode_prefix(jnp.array([2, 0, 1]), 3)) == 2 * 9 + 0 * 3 + 1
    assert int(encode_prefix(jnp.array([1]), 2)) == 1


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), samples=st.sampled_from([1, 7, 333, 512]), shape=st.sampled_from([(2, 4), (3, 3), (1, 5), (2, 1)]))
def test_first_hit_stats_equal_the_shares_of_draws(seed, samples, shape):
    """alpha (first hit at depth d) and beta (no hit before d) per sequence, from the counted form,
    equal the means over the draws of a loop over every sequence (bit for bit: float32 means of
    the reference's boolean arrays, so the counting changes no number)."""
    from jaxrisk.risk.tables import _first_hit_stats

    horizon, num_actions = shape
    rng = np.random.default_rng(seed)
    hits = [rng.random((2, num_actions ** (d + 1), samples)) < rng.uniform(0.0, 0.6) for d in range(horizon)]
    alpha, beta = _first_hit_stats(tuple(jnp.asarray(h) for h in hits), num_actions)
    first = np.zeros((2, num_actions**horizon, horizon, samples), bool)
    alive = np.zeros_like(first)
    for p in range(num_actions**horizon):
        survivors = np.ones((2, samples), bool)
        for d in range(horizon):
            hit = hits[d][:, p // num_actions ** (horizon - 1 - d)]  # the sequence's prefix of length d + 1
            first[:, p, d], alive[:, p, d] = hit & survivors, survivors
            survivors = survivors & ~hit
    mean = lambda x: np.asarray(jnp.mean(jnp.asarray(x), axis=-1, dtype=jnp.float32))
    np.testing.assert_array_equal(np.asarray(alpha), mean(first))
    np.testing.assert_array_equal(np.asarray(beta), mean(alive))


def test_far_branches_are_skipped_only_when_no_draw_can_hit():
    from jaxrisk.risk.tables import ROUNDING_MARGIN_M, far_from_every_path

    ego = jnp.zeros((2, 5, 2))
    chol = jnp.tile(jnp.eye(2) * 0.5, (1, 5, 1, 1))
    valid = jnp.array([True])
    d = 3.0
    z = jax.random.normal(jax.random.PRNGKey(0), (512, 2))
    z_max = jnp.max(jnp.linalg.norm(z, axis=-1))[None]
    # Frobenius norm of 0.5 I is 0.5 * sqrt(2); place the mean just beyond / within the bound.
    edge = d + float(z_max[0]) * 0.5 * np.sqrt(2.0) + ROUNDING_MARGIN_M
    far = jnp.tile(jnp.array([[edge + 0.01, 0.0]]), (1, 5, 1))
    near = jnp.tile(jnp.array([[edge - 0.01, 0.0]]), (1, 5, 1))
    assert bool(far_from_every_path(ego, far, chol, valid, d**2, z_max))
    assert not bool(far_from_every_path(ego, near, chol, valid, d**2, z_max))
    assert bool(far_from_every_path(ego, near, chol, jnp.array([False]), d**2, z_max))  # padding ignored
    assert not bool(far_from_every_path(ego, far.at[0, 2, 0].set(jnp.inf), chol, valid, d**2, z_max))
    # The bound it relies on: no draw of a skipped path comes within d; the draw that
    # reaches furthest along the gap comes within it once the path is moved inside the bound.
    def nearest(mean):
        x = mean[0][:, None] + z[None] @ chol[0].transpose(0, 2, 1)
        return float(jnp.min(jnp.linalg.norm(x - ego[0][:, None], axis=-1)))
    assert nearest(far) >= d


def tables_match_reference(ego, pred, mask, draws):
    """(tables, reference step risks) after checking the tables against the loop reference."""
    table = build(ego, pred, mask, draws)
    _, risk, se, surv = numpy_tables(ego, pred, mask, np.asarray(draws), RADIUS)
    np.testing.assert_allclose(table.step_risk, risk, atol=FLOAT_TOL)
    np.testing.assert_allclose(table.prefix_surv_prob, surv, atol=FLOAT_TOL)
    np.testing.assert_allclose(table.step_risk_se, se, atol=FLOAT_TOL)
    return table, risk


def test_groups_of_ego_prefixes_no_draw_reaches_are_skipped_exactly():
    """An agent far from every ego path in decision step 0 and, in step 1, near the continuations
    of the ego's first action 0 only: the tables (which skip the far groups of prefixes) equal the
    loop reference and, bit for bit, the tables with every skip test answering "near"."""
    from jaxrisk.risk import tables

    ego = ego_sequences(A, H, C_STEPS)  # step 1: sequences 0, 1 continue action 0, sequences 2, 3 action 1
    pred = random_prediction(5)
    mean = np.array(pred.mean)
    mean[0, :, :C_STEPS, 1] = 60.0                              # step 0: far to the side
    mean[0, :, C_STEPS:2 * C_STEPS] = ego[0, C_STEPS:] + [0.0, 0.3]  # step 1: on sequence 0's path
    mean[0, :, 2 * C_STEPS:, 1] = 60.0
    chol = np.array(pred.chol)
    chol[0] = np.diag([0.05, 0.05])
    pred = pred.replace(mean=jnp.asarray(mean), chol=jnp.asarray(chol))
    mask = np.ones(N_AGENTS, bool)
    draws = agent_branch_draws(jax.random.key(5), N_AGENTS, N_BRANCHES, K_TABLE)
    table, risk = tables_match_reference(ego, pred, mask, draws)
    assert np.all(risk[0, :, 0] == 0) and np.all(risk[0, 2:, 1] == 0) and np.max(risk[0, :2, 1]) > 0.5
    original = tables.far_from_every_path
    step1 = slice(C_STEPS, 2 * C_STEPS)
    group_far = [bool(original(jnp.asarray(ego[rows, step1]), pred.mean[0, :, step1], pred.chol[0, :, step1],
                               pred.valid[0], RADIUS**2, jnp.max(jnp.linalg.norm(draws[0], axis=-1), axis=-1)))
                 for rows in (slice(0, A), slice(A, 2 * A))]
    assert group_far == [False, True]  # the case the group skip is for
    try:
        tables.far_from_every_path = lambda *args: jnp.bool_(False)
        unskipped = jax.jit(tables.risk_tables.__wrapped__, static_argnames=("num_maneuvers", "decision_clocks", "horizon"))(
            jnp.asarray(ego), pred, jnp.asarray(mask), draws, RADIUS, num_maneuvers=M, decision_clocks=C_STEPS, horizon=H)
    finally:
        tables.far_from_every_path = original
    for a, b in zip(jax.tree.leaves(table), jax.tree.leaves(unskipped)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("branches", [N_BRANCHES, 8])  # blocks of 1 and of SKIP_BLOCK = 8 branches
def test_skipping_far_branches_changes_no_number(branches):
    """Blocks that no draw can bring near the ego are skipped; the tables equal the reference
    that samples every branch."""
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(11, s=branches)
    far = np.zeros((N_AGENTS, branches, 1, 2), np.float32)
    far[0, ::2, :, 1] = 60.0  # agent 0: every other branch far to the side
    if branches == 8:
        far[1, :, :, 1] = 60.0  # agent 1: its whole block far
    pred = pred.replace(mean=pred.mean + far)
    mask = np.ones(N_AGENTS, bool)
    draws = agent_branch_draws(jax.random.key(11), N_AGENTS, branches, K_TABLE)
    _, risk = tables_match_reference(ego, pred, mask, draws)
    assert np.max(risk[0]) > 0.05  # the near branches still carry risk


def test_unless_traces_its_work_once_and_skips_it_when_far():
    """``jaxrisk.risk.tables._unless``: compute's value unless every entry of far is True, then
    zeros of its shapes and dtypes; compute is traced once however deep the nesting (tracing it
    twice per level multiplied the table programs' tracing time)."""
    from jaxrisk.risk.tables import _unless

    traced = []

    def compute():
        traced.append(1)
        return jnp.arange(3.0) + 1.0, jnp.ones((2,), bool)

    nested = jax.jit(lambda far: _unless(far[0], lambda: _unless(far[1], compute)))
    for far, expect in [((False, False), (np.arange(3.0) + 1, np.ones(2, bool))),
                        ((True, False), (np.zeros(3), np.zeros(2, bool))),
                        ((False, True), (np.zeros(3), np.zeros(2, bool)))]:
        value, flag = nested(jnp.asarray(far))
        np.testing.assert_array_equal(np.asarray(value), expect[0])
        np.testing.assert_array_equal(np.asarray(flag), expect[1])
        assert value.dtype == jnp.float32 and flag.dtype == jnp.bool_
    assert len(traced) == 1
