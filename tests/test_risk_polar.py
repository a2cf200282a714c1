"""Tests for jaxrisk.risk.polar (polar-quadrature risk) and the tables' ``estimator="polar"``.

Independent references: scipy's non-central chi-square (isotropic single step), 1-D quadrature of
the conditional normal CDF (anisotropic single step, ``test_risk.disk_prob_quad``), brute-force
NumPy Monte Carlo with 2^18 draws and float64 ray casting with an exact sort-and-merge union
(multi-step), a sort-and-merge union of random intervals (the no-sort union), and float64 tables
built from the reference's per-ray union measures.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import ncx2

from jaxrisk.risk import polar
from jaxrisk.risk.tables import estimator_nodes, risk_tables

from .conftest import chained_execution_risk
from .test_risk import (
    A, C_STEPS, H, M, N_AGENTS, N_BRANCHES, RADIUS, crossing_case, disk_prob_quad, ego_sequences,
    radial_intervals, random_prediction, sorted_union_measure, union_prob_raycast,
)

branch_risk_jit = jax.jit(polar.branch_risk, static_argnames="decision_clocks")
union_measure_jit = jax.jit(polar.union_measure)
N_FINE = 256  # directions for accuracy tests
N_TABLE = 64  # one direction count for all table tests: one compilation
ANGULAR_TOL = 1e-2  # relative error of the N_FINE rule on single ellipses (measured <= 4.3e-3)


def as32(*arrays):
    return [jnp.asarray(a, jnp.float32) for a in arrays]


def exact_per_ray(ego, mean, chol, radius, directions):
    """Float64 Rayleigh measure of the exact union of the steps' intervals along each direction."""
    out = []
    for u in np.asarray(directions, np.float64):
        out.append(union_prob_raycast_dir(ego, mean, chol, radius, u))
    return np.array(out)


def union_prob_raycast_dir(ego, mean, chol, radius, u):
    offsets = np.asarray(mean, np.float64) - np.asarray(ego, np.float64)
    return sorted_union_measure(radial_intervals(offsets, chol, u, radius, polar.R_MAX))


# ---------------------------------------------------------------- single branch


@pytest.mark.parametrize("separation", [0.0, 1.0, 3.0, 4.0, 6.0, 9.0])
def test_single_step_isotropic_matches_noncentral_chi2(separation):
    sigma, radius = 1.5, 2.0
    u = polar.ray_directions(jax.random.key(1), N_FINE)
    risk, err = branch_risk_jit(*as32([[separation, 0.0]], [[0.0, 0.0]], [sigma * np.eye(2)]), u, radius)
    exact = ncx2.cdf(radius**2 / sigma**2, df=2, nc=separation**2 / sigma**2)
    if separation > radius:
        assert exact > 1e-7  # the mean misses the ego, the risk is not zero
    assert abs(float(risk) - exact) <= ANGULAR_TOL * max(exact, 1e-3), (float(risk), exact)
    assert float(err) >= np.float32(polar.TRUNCATION_MASS) * (1 - 1e-6)


@pytest.mark.parametrize("ego_xy", [(0.3, -0.2), (2.5, 1.0), (-1.0, 2.0), (3.5, 0.5), (6.0, 2.0)])
def test_single_step_anisotropic_matches_quadrature(ego_xy):
    cov = np.array([[2.5, 0.9], [0.9, 0.6]])
    radius = 1.8
    u = polar.ray_directions(jax.random.key(2), N_FINE)
    risk, _ = branch_risk_jit(*as32([ego_xy], [[0.0, 0.0]], [np.linalg.cholesky(cov)]), u, radius)
    exact = disk_prob_quad([0.0, 0.0], cov, ego_xy, radius)
    assert abs(float(risk) - exact) <= ANGULAR_TOL * max(exact, 1e-3), (float(risk), exact)


def test_multistep_matches_brute_force_mc_and_exact_raycast():
    ego, mean, chol = crossing_case()
    radius = 1.5
    u = polar.ray_directions(jax.random.key(3), N_FINE)
    risk, err = branch_risk_jit(*as32(ego, mean, chol), u, radius)
    exact = union_prob_raycast(ego, mean, chol, radius, num_angles=4096)
    z = np.random.default_rng(0).standard_normal((1 << 18, 2))
    hits = np.zeros(len(z), bool)
    for e, m, L in zip(ego, mean, chol):
        hits |= np.sum((m - e + z @ L.T) ** 2, axis=1) < radius**2
    brute = hits.mean()
    assert abs(brute - exact) <= 4.5 * np.sqrt(exact * (1 - exact) / len(z))  # the references agree
    # The hulls over HULL_STEPS steps can only add measure; on this crossing they add little.
    assert exact - 1e-4 <= float(risk) <= exact + 5e-3, (float(risk), exact)


@settings(max_examples=30, deadline=None)
@given(
    ego=st.tuples(st.floats(-6, 6), st.floats(-6, 6)),
    diag=st.tuples(st.floats(0.2, 3.0), st.floats(0.2, 3.0)),
    off=st.floats(-1.5, 1.5),
    radius=st.floats(0.5, 4.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_single_step_rays_are_exact_for_the_given_directions(ego, diag, off, radius, seed):
    """With one step there is no union: the rule equals the float64 mean over the same directions."""
    chol = np.array([[diag[0], 0.0], [off, diag[1]]])
    u = polar.ray_directions(jax.random.key(seed), 16)
    risk, _ = branch_risk_jit(*as32([ego], [[0.0, 0.0]], [chol]), u, radius)
    expected = np.mean(exact_per_ray([ego], [[0.0, 0.0]], [chol], radius, u))
    assert abs(float(risk) - expected) <= 2e-5 * max(1.0, expected / 1e-2), (float(risk), expected)


interval = st.tuples(st.floats(0.0, 6.0), st.floats(0.0, 6.0)).map(lambda p: (min(p), max(p)))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(interval, st.just((0.5, 1.5)), st.just((1.5, 2.0)), st.just((np.inf, -np.inf))),
                min_size=1, max_size=7))
def test_union_measure_matches_sort_and_merge(intervals):
    """The no-sort union (uncovered ends) against sorting and merging: ties, touching, empties."""
    padded = intervals + [(np.inf, -np.inf)] * (7 - len(intervals))  # one shape: one compilation
    lo = jnp.asarray([[[a] for a, _ in padded]], jnp.float32)  # (Q=1, G=7, N=1)
    hi = jnp.asarray([[[b] for _, b in padded]], jnp.float32)
    got = float(union_measure_jit(lo, hi)[0, 0])
    finite = [(float(np.float32(a)), float(np.float32(b))) for a, b in intervals if a < b]
    assert abs(got - sorted_union_measure(finite)) <= 1e-6


def test_same_key_same_numbers_and_keys_matter():
    ego, mean, chol = as32(*crossing_case())
    u = lambda k: polar.ray_directions(jax.random.key(k), 32)
    a, b, c = (branch_risk_jit(ego, mean, chol, u(k), 1.5) for k in (7, 7, 8))
    assert float(a[0]) == float(b[0]) and float(a[1]) == float(b[1])
    assert float(a[0]) != float(c[0])
    d = polar.agent_branch_directions(jax.random.key(7), 3, 4, 16)
    np.testing.assert_array_equal(d, polar.agent_branch_directions(jax.random.key(7), 3, 4, 16))
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)


def test_error_estimate_tracks_the_error_as_directions_grow():
    """Over shifts, the error of the N-direction rule shrinks faster than 1/sqrt(N) (MC's rate)
    and the half-rule estimate is of the error's size."""
    sigma, radius, separation = 1.2, 2.0, 3.0
    exact = ncx2.cdf(radius**2 / sigma**2, df=2, nc=separation**2 / sigma**2)
    args = as32([[separation, 0.0]], [[0.0, 0.0]], [sigma * np.eye(2)])
    rms, est = {}, {}
    for n in (16, 64):
        runs = [branch_risk_jit(*args, polar.ray_directions(jax.random.key(k), n), radius) for k in range(40)]
        rms[n] = np.sqrt(np.mean([(float(r) - exact) ** 2 for r, _ in runs]))
        est[n] = np.median([float(e) for _, e in runs])
    assert rms[64] < rms[16] / 4  # 1/sqrt(N) would give / 2
    for n in rms:
        assert 0.2 * rms[n] <= est[n] <= 20 * rms[n], (n, rms[n], est[n])


def test_non_finite_steps_count_as_collisions_and_degenerate_factor():
    ego, mean, chol = as32(*crossing_case())
    u = polar.ray_directions(jax.random.key(0), 16)
    risk, _ = branch_risk_jit(ego, mean, chol.at[3].set(jnp.nan), u, 1.5)
    assert float(risk) == 1.0
    # A point mass (zero factor) at the ego is a certain collision, away from it none.
    zero = jnp.zeros((1, 2, 2))
    assert float(branch_risk_jit(jnp.zeros((1, 2)), jnp.array([[0.5, 0.0]]), zero, u, 1.0)[0]) == pytest.approx(1.0, abs=1e-7)
    assert float(branch_risk_jit(jnp.zeros((1, 2)), jnp.array([[2.0, 0.0]]), zero, u, 1.0)[0]) == 0.0


# ---------------------------------------------------------------- risk tables


def build(ego, pred, mask, nodes, radius=RADIUS, estimator="polar"):
    return risk_tables(jnp.asarray(ego), pred, jnp.asarray(mask), nodes, radius, num_maneuvers=M,
                       decision_clocks=C_STEPS, horizon=H, estimator=estimator)


def reference_tables(ego, pred, mask, nodes, radius):
    """Float64 step risks from the exact per-ray unions over the same directions."""
    n, s = pred.prob.shape
    risk = np.zeros((n, ego.shape[0], H, M**H))
    for j in range(n):
        if not mask[j]:
            continue
        for p in range(ego.shape[0]):
            mu = np.zeros((s, H + 1))
            for b in range(s):
                if not pred.valid[j, b]:
                    continue
                for d in range(H):
                    t = (d + 1) * C_STEPS
                    mu[b, d + 1] = np.mean(exact_per_ray(ego[p, :t], pred.mean[j, b, :t], pred.chol[j, b, :t], radius, nodes[j, b]))
            alpha, beta = mu[:, 1:] - mu[:, :-1], 1.0 - mu[:, :-1]
            for d in range(H):
                labels = np.asarray(pred.maneuver[j, :, : H * C_STEPS : C_STEPS])
                codes = [sum(int(labels[b, i]) * M ** (d - i) for i in range(d + 1)) for b in range(s)]
                w = np.where(np.asarray(pred.valid[j]), np.asarray(pred.prob[j], np.float64), 0.0)
                for code in set(codes):
                    g = np.array(codes) == code
                    den = np.sum(w[g] * beta[g, d])
                    risk[j, p, d, code] = np.sum(w[g] * alpha[g, d]) / den if den > 0 else 0.0
    return risk


def test_polar_tables_match_exact_union_reference_and_chain():
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(21)
    mask = np.ones(N_AGENTS, bool)
    nodes = estimator_nodes("polar", jax.random.key(21), N_AGENTS, N_BRANCHES, N_TABLE)
    table = build(ego, pred, mask, nodes)
    expected = reference_tables(ego, pred, mask, np.asarray(nodes), RADIUS)
    # Differences: float32, and the HULL_STEPS hulls (conservative) within a window.
    np.testing.assert_allclose(table.step_risk, expected, atol=5e-3)
    assert np.max(expected) > 0.05
    # Same chaining identity as for Monte Carlo: the tables reproduce the branch mixture.
    for j in range(N_AGENTS):
        for p in range(A**H):
            mix = sum(float(pred.prob[j, b]) * float(branch_risk_jit(jnp.asarray(ego[p]), pred.mean[j, b, : H * C_STEPS],
                                                                      pred.chol[j, b, : H * C_STEPS], nodes[j, b], RADIUS,
                                                                      decision_clocks=C_STEPS)[0])
                      for b in range(N_BRANCHES) if pred.valid[j, b])
            chained = chained_execution_risk(table, j, p, M)
            np.testing.assert_allclose(chained, mix, atol=2e-5)
    # Error estimates are finite, non-negative, and zero where there is no mass.
    assert np.all(np.isfinite(table.step_risk_se)) and np.all(np.asarray(table.step_risk_se) >= 0)
    # Deterministic: same nodes, same numbers.
    for a, b in zip(jax.tree.leaves(table), jax.tree.leaves(build(ego, pred, mask, nodes))):
        np.testing.assert_array_equal(a, b)


def test_polar_skip_is_exact():
    """Blocks skipped by ``far_from_every_path`` (z_max = R_MAX) hold the zeros the quadrature
    computes for them: the tables equal those built with skipping disabled."""
    import jaxrisk.risk.tables as tables

    ego = ego_sequences(A, H, C_STEPS)
    branches = 8
    pred = random_prediction(11, s=branches)
    far = np.zeros((N_AGENTS, branches, 1, 2), np.float32)
    far[1, :, :, 1] = 60.0  # agent 1: its whole block far
    pred = pred.replace(mean=pred.mean + far)
    mask = np.ones(N_AGENTS, bool)
    nodes = estimator_nodes("polar", jax.random.key(11), N_AGENTS, branches, N_TABLE)
    skipped = build(ego, pred, mask, nodes)
    original = tables.far_from_every_path
    try:
        tables.far_from_every_path = lambda *a: jnp.bool_(False)
        unskipped_fn = jax.jit(tables.risk_tables.__wrapped__, static_argnames=("num_maneuvers", "decision_clocks", "horizon", "estimator"))
        unskipped = unskipped_fn(jnp.asarray(ego), pred, jnp.asarray(mask), nodes, RADIUS, num_maneuvers=M,
                                 decision_clocks=C_STEPS, horizon=H, estimator="polar")
    finally:
        tables.far_from_every_path = original
    assert bool(original(jnp.asarray(ego), pred.mean[1, :, : H * C_STEPS], pred.chol[1, :, : H * C_STEPS],
                         pred.valid[1], RADIUS**2, jnp.full((branches,), polar.R_MAX)))
    for a, b in zip(jax.tree.leaves(skipped), jax.tree.leaves(unskipped)):
        np.testing.assert_array_equal(a, b)
    assert np.max(np.asarray(skipped.step_risk[0])) > 0.05


def test_polar_bad_inputs_are_flagged_and_conservative():
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(4)
    mask = np.ones(N_AGENTS, bool)
    nodes = estimator_nodes("polar", jax.random.key(4), N_AGENTS, N_BRANCHES, N_TABLE)
    bad = build(ego, pred.replace(chol=pred.chol.at[0, :, 0].set(jnp.nan)), mask, nodes)
    np.testing.assert_array_equal(bad.bad_input, [True, False])
    filled = np.asarray(bad.prefix_prob[0, 0]) > 0
    np.testing.assert_allclose(np.asarray(bad.step_risk[0, :, 0])[:, filled], 1.0)
    np.testing.assert_array_equal(bad.step_risk[0, :, 1], 0.0)
    assert np.all(np.isfinite(bad.step_risk_se))


def test_unknown_estimator_and_odd_directions_are_errors():
    ego = ego_sequences(A, H, C_STEPS)
    pred = random_prediction(6)
    mask = np.ones(N_AGENTS, bool)
    nodes = estimator_nodes("polar", jax.random.key(6), N_AGENTS, N_BRANCHES, N_TABLE)
    with pytest.raises(ValueError, match="estimator"):
        build(ego, pred, mask, nodes, estimator="qmc")
    with pytest.raises(ValueError, match="even"):
        build(ego, pred, mask, nodes[:, :, :-1])
    with pytest.raises(ValueError, match="estimator"):
        estimator_nodes("qmc", jax.random.key(0), 1, 1, 4)
