"""Bayesian mode filter (eq. 6): normalisation, transitions, schemes, recognition, fallbacks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp as np_logsumexp

from jaxrisk.intent import filter as flt
from jaxrisk.intent import likelihood as lk
from jaxrisk.intent import tubes

from .conftest import clean_library

W = 5
TOL = 1e-5  # float32 log-probabilities of O(1..1e2)


@pytest.fixture(scope="module")
def lib():
    lib = clean_library()
    tubes.validate_library(lib)
    return lib


@pytest.fixture(scope="module")
def model(lib):
    return flt.make_intent_model(lib, W, successors=["east", "hold", "east"])


step = jax.jit(flt.filter_step, static_argnums=3)


def brute_transition_matrix(lib, successor, switch):
    """T[(m, i) -> (m2, i2)] built state by state from the rules in the filter docstring."""
    n_m, n_l = lib.mask.shape
    length = np.asarray(lib.length)
    t = np.zeros((n_m, n_l, n_m, n_l))
    for m in range(n_m):
        for i in range(length[m]):
            stay = 1.0 - (switch if n_m > 1 else 0.0)
            if i < length[m] - 1:
                t[m, i, m, i + 1] += stay
            elif successor[m] < 0:
                t[m, i, m, i] += stay
            else:
                t[m, i, successor[m], 1] += stay
            for other in range(n_m):
                if other != m and n_m > 1:
                    t[m, i, other, 1] += switch / (n_m - 1)
    return t.reshape(n_m * n_l, n_m * n_l)


@settings(max_examples=25, deadline=None)
@given(succ=st.lists(st.integers(-1, 2), min_size=3, max_size=3),
       switch=st.floats(0.0, 0.5), seed=st.integers(0, 2**31 - 1))
def test_propagate_matches_transition_matrix(lib, succ, switch, seed):
    rng = np.random.default_rng(seed)
    mask = np.asarray(lib.mask)
    log_prior = np.where(mask, rng.normal(0, 3, size=mask.shape), -np.inf).astype(np.float32)
    trans = flt.make_transitions(lib, succ, switch)
    got = np.asarray(jax.jit(flt.propagate)(log_prior, lib, trans))
    expected_p = np.exp(log_prior.astype(np.float64)).reshape(-1) @ brute_transition_matrix(
        lib, succ, switch)
    with np.errstate(divide="ignore"):
        expected = np.log(expected_p).reshape(mask.shape)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(expected))
    fin = np.isfinite(expected)
    np.testing.assert_allclose(got[fin], expected[fin], rtol=TOL, atol=TOL)
    np.testing.assert_allclose(np_logsumexp(got[fin]), np_logsumexp(log_prior[mask]), atol=1e-4)


def test_posterior_normalised_and_shift_invariant(model, lib):
    rng = np.random.default_rng(1)
    window = np.cumsum(rng.normal(1.5, 0.3, size=(W, 2)), 0).astype(np.float32)
    prior = flt.uniform_log_prior(lib)
    for scheme in flt.SCHEMES:
        res = step(model, prior, window, scheme)
        np.testing.assert_allclose(float(jnp.exp(jax.nn.logsumexp(res.log_post))), 1.0,
                                   atol=TOL)
        assert not bool(res.fallback)
        np.testing.assert_allclose(float(flt.maneuver_probabilities(res.log_post).sum()), 1.0,
                                   atol=TOL)
    ll = lk.window_loglik(model.window, window)
    post, ev, fb = flt.bayes_update(prior, ll)
    shifted, ev2, _ = flt.bayes_update(prior, ll + 123.0)
    fin = np.isfinite(np.asarray(post))
    np.testing.assert_allclose(np.asarray(shifted)[fin], np.asarray(post)[fin], atol=1e-4)
    np.testing.assert_allclose(float(ev2 - ev), 123.0, rtol=1e-5)
    # Independent reference: NumPy softmax of prior + loglik.
    joint = np.asarray(prior, np.float64) + np.asarray(ll, np.float64)
    np.testing.assert_allclose(np.asarray(post)[fin], (joint - np_logsumexp(joint))[fin],
                               atol=1e-4)


def test_schemes_follow_their_definitions(model, lib):
    rng = np.random.default_rng(2)
    window = np.cumsum(rng.normal(1.5, 0.3, size=(W, 2)), 0).astype(np.float32)
    prior = np.asarray(step(model, None, window, "window").log_post)
    prop = np.asarray(flt.propagate(prior, lib, model.trans), np.float64)
    for scheme, tables, points in (("paper", model.window, window),
                                   ("recursive", model.pair, window[-2:])):
        joint = prop + np.asarray(lk.window_loglik(tables, points), np.float64)
        expected = joint - np_logsumexp(joint)
        got = np.asarray(step(model, prior, window, scheme).log_post)
        fin = np.isfinite(expected)
        np.testing.assert_array_equal(np.isfinite(got), fin)
        np.testing.assert_allclose(got[fin], expected[fin], atol=1e-3)


def test_recognises_true_maneuver(model, lib):
    key = jax.random.PRNGKey(0)
    predict = jax.jit(jax.vmap(lambda w: flt.maneuver_probabilities(
        flt.filter_step(model, None, w).log_post)))
    for m in range(3):
        draws = np.asarray(tubes.sample_tube_trajectories(jax.random.fold_in(key, m), lib, m, 20))
        ends = range(W, int(lib.length[m]) + 1)
        windows = np.stack([draws[:, end - W:end] for end in ends], 1) + 50.0  # anywhere
        probs = np.asarray(predict(windows.reshape(-1, W, 2))).reshape(20, len(ends), 3)
        assert np.all(np.mean(probs.argmax(-1) == m, axis=0) >= 0.95), m

    def run(scheme, traj):
        def body(log_prior, k):
            window = jax.lax.dynamic_slice_in_dim(traj, k, W)
            res = flt.filter_step(model, log_prior, window, scheme)
            return res.log_post, flt.maneuver_probabilities(res.log_post)
        return jax.lax.scan(body, flt.uniform_log_prior(lib), jnp.arange(9 - W + 1))[1]

    draws = jnp.concatenate([tubes.sample_tube_trajectories(jax.random.fold_in(key, 10 + m),
                                                            lib, m, 10) for m in range(3)])
    truth = np.repeat(np.arange(3), 10)
    for scheme in ("recursive", "paper"):
        probs = np.asarray(jax.jit(jax.vmap(lambda t: run(scheme, t)))(draws))
        for m in range(3):
            assert np.mean(probs[truth == m, -1].argmax(-1) == m) >= 0.9, (scheme, m)


def test_fallbacks_never_nan(model, lib):
    window = np.cumsum(np.full((W, 2), 1.5, np.float32), 0)
    prior = np.asarray(step(model, None, window, "window").log_post)
    nan_window = window.copy()
    nan_window[2, 1] = np.nan
    uniform = np.asarray(flt.uniform_log_prior(lib))
    res = step(model, prior, nan_window, "window")
    assert bool(res.fallback) and np.isneginf(float(res.log_evidence))
    np.testing.assert_allclose(np.asarray(res.log_post), uniform, atol=TOL)
    res = step(model, prior, nan_window, "paper")
    prop = np.asarray(flt.propagate(prior, lib, model.trans))
    fin = np.isfinite(prop)
    assert bool(res.fallback)
    np.testing.assert_allclose(np.asarray(res.log_post)[fin], (prop - np_logsumexp(prop[fin]))[fin],
                               atol=1e-4)
    # Far from every tube: finite, tiny evidence, no fallback; absurdly far: overflow -> fallback.
    far = step(model, prior, window * 300.0, "window")
    assert not bool(far.fallback) and float(far.log_evidence) < -1e4
    huge = step(model, prior, window * 1e30, "recursive")
    assert bool(huge.fallback)
    # A prior with no mass at all falls back to uniform.
    dead = step(model, np.full(prior.shape, -np.inf, np.float32), nan_window, "recursive")
    np.testing.assert_allclose(np.asarray(dead.log_post), uniform, atol=TOL)
    for r in (res, far, huge, dead):
        assert not np.any(np.isnan(np.asarray(r.log_post)))


def test_transition_builders(lib):
    t = flt.make_transitions(lib, {"north": "hold", "curve": "east"}, 0.1)
    assert t.successor.tolist() == [0, -1, 0]
    assert flt.make_transitions(lib).successor.tolist() == [0, 1, 2]
    assert flt.make_transitions(lib, [2, -1, "north"]).successor.tolist() == [2, -1, 1]
    with pytest.raises(ValueError, match="unknown maneuvers"):
        flt.make_transitions(lib, {"west": "east"})
    with pytest.raises(ValueError, match="not a maneuver"):
        flt.make_transitions(lib, ["east", "west", "east"])
    with pytest.raises(ValueError, match="switch_prob"):
        flt.make_transitions(lib, None, 1.5)
    with pytest.raises(ValueError, match="shorter than the 10-point window"):
        flt.make_intent_model(lib, 10, short_rule="exclude")
    with pytest.raises(ValueError, match="scheme"):
        flt.filter_step(flt.make_intent_model(lib, W), None, np.zeros((W, 2)), "smooth")
