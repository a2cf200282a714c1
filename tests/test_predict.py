"""Hybrid prediction (eqs. 7-8): pruning, PHA rollouts, sampling, batching, gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxrisk.intent import filter as flt
from jaxrisk.intent import predict as pr
from jaxrisk.intent.metrics import constant_velocity
from jaxrisk.intent import tubes
from jaxrisk.intent.likelihood import gaussian_logpdf, likelihood_tables

from .conftest import clean_library

W = 4
H = 10
SUCCESSORS = ["north", "hold", "north"]  # chains east -> north -> north ..., and a hold
TOL = 1e-5  # float32 sums of O(10) m displacements


@pytest.fixture(scope="module")
def lib():
    return clean_library(lengths=(6, 5, 7))


@pytest.fixture(scope="module")
def model(lib):
    return flt.make_intent_model(lib, W, successors=SUCCESSORS)


predict = jax.jit(pr.predict, static_argnames=("horizon", "max_branches", "cov_mode"))


def brute_rollout(lib, successor, m, i, horizon, cov_mode):
    """Explicit PHA walk: per step, the tube, the clock, and the segments completed so far."""
    mean, cov, disp = (np.asarray(x, np.float64) for x in (lib.mean, lib.cov, lib.disp_cov))
    length = np.asarray(lib.length)
    seg = (lambda m, a, c: disp[m, a, c]) if cov_mode == "displacement" else (
        lambda m, a, c: cov[m, c])
    offset, base, a, c = np.zeros(2), np.zeros((2, 2)), i, i
    out_m, out_x, out_s = [], [], []
    for _ in range(horizon):
        end = length[m] - 1
        if c < end:
            c += 1
        elif successor[m] < 0:
            pass
        else:
            offset = offset + mean[m, end] - mean[m, a]
            base = base + seg(m, a, end)
            m, a, c = successor[m], 0, 1
        out_m.append(m)
        out_x.append(offset + mean[m, c] - mean[m, a])
        out_s.append(base + seg(m, a, c))
    return np.array(out_m), np.array(out_x), np.array(out_s)


@pytest.mark.parametrize("cov_mode", pr.COV_MODES)
def test_branches_follow_the_pha(lib, model, cov_mode):
    rng = np.random.default_rng(0)
    mask = np.asarray(lib.mask)
    log_post = np.where(mask, rng.normal(0, 1, mask.shape), -np.inf)
    log_post = (log_post - np.log(np.exp(log_post).sum())).astype(np.float32)
    position = np.array([12.0, -3.0], np.float32)
    n_states = int(mask.sum())
    pred = predict(model, log_post, position[None], horizon=H, eps=0.0, max_branches=n_states,
                   cov_mode=cov_mode)
    assert pred.prob.shape == (n_states,) and pred.mean.shape == (n_states, H, 2)
    successor = np.asarray(model.trans.successor)
    probs = np.exp(log_post)
    for s in range(n_states):
        m, i = np.unravel_index(np.argmin(np.abs(probs - float(pred.prob[s]))), probs.shape)
        bm, bx, bs = brute_rollout(lib, successor, m, i, H, cov_mode)
        np.testing.assert_array_equal(pred.maneuver[s], bm)
        np.testing.assert_allclose(pred.mean[s], position + bx, rtol=TOL, atol=1e-4)
        chol = np.asarray(pred.chol[s], np.float64)
        np.testing.assert_allclose(chol @ np.swapaxes(chol, -1, -2), bs, rtol=1e-4, atol=1e-5)
        assert np.all(np.triu(chol, 1) == 0)
    np.testing.assert_allclose(float(pred.pruned_mass), 0.0, atol=TOL)


def test_pruning_accounts_for_all_mass(lib, model):
    rng = np.random.default_rng(1)
    mask = np.asarray(lib.mask)
    logits = np.where(mask, rng.normal(0, 2.5, mask.shape), -np.inf)
    log_post = (logits - np.log(np.exp(logits).sum())).astype(np.float32)
    probs = np.exp(log_post.astype(np.float64))
    for eps, cap in ((1e-2, 8), (0.0, 4), (0.5, 8), (1e-3, 40)):
        pred = predict(model, log_post, np.zeros((1, 2), np.float32), horizon=3, eps=eps,
                       max_branches=cap)
        assert pred.prob.shape == (cap,)
        np.testing.assert_allclose(float(pred.prob.sum() + pred.pruned_mass), 1.0, atol=TOL)
        ranked = np.sort(probs[mask])[::-1]
        kept = ranked[: min(cap, ranked.size)]
        kept = kept[(kept >= eps) | (np.arange(kept.size) == 0)]  # the top state always stays
        np.testing.assert_allclose(np.sort(np.asarray(pred.prob)[np.asarray(pred.valid)])[::-1],
                                   kept, rtol=1e-5)
        np.testing.assert_allclose(float(pred.pruned_mass), 1.0 - kept.sum(), atol=TOL)
        assert np.all(np.asarray(pred.prob)[~np.asarray(pred.valid)] == 0.0)
        pred.validate()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([3, 40]), st.sampled_from([0.0, 1e-4, 1e-2, 0.3]),
       st.sampled_from([1, 32, 50]), st.booleans())
def test_select_branches_matches_a_stable_sort(seed, n, eps, cap, ties):
    """Against NumPy: the top states by probability (ties to the lower index, as lax.top_k),
    those >= eps and always the first kept, in that order; the other slots hold valid states
    with prob 0 (which ones is not part of the contract: the pruned states enter the top-k as
    -inf)."""
    rng = np.random.default_rng(seed)
    logits = rng.normal(0, rng.uniform(0.1, 6.0), n)
    if ties:  # few distinct values, some states impossible
        logits = np.round(logits)
        logits[rng.random(n) < 0.3] = -np.inf
    logits[rng.integers(n)] = max(logits.max(), 0.0)  # at least one possible state
    log_post = (logits - np.log(np.exp(logits).sum())).astype(np.float32)
    idx, prob, valid, pruned = (np.asarray(a) for a in pr.select_branches(jnp.asarray(log_post), eps, cap))
    order = np.argsort(-log_post, kind="stable")[: min(cap, n)]
    top = np.exp(log_post[order].astype(np.float64))
    keep = (top >= np.float32(eps)) | (np.arange(order.size) == 0)
    expected_valid = np.pad(keep, (0, cap - order.size))
    np.testing.assert_array_equal(valid, expected_valid)
    np.testing.assert_array_equal(idx[valid], order[keep])
    assert np.all((idx >= 0) & (idx < n))
    assert np.all(prob[~valid] == 0.0)
    np.testing.assert_allclose(prob[valid], top[keep], rtol=1e-5)
    np.testing.assert_allclose(pruned, max(1.0 - top[keep].sum(), 0.0), atol=1e-5)


def test_validate_names_the_broken_invariant(lib, model):
    log_post = np.asarray(flt.uniform_log_prior(lib))
    pred = predict(model, log_post, np.zeros((1, 2), np.float32), horizon=3, eps=0.0, max_branches=8)
    pred.validate()
    broken = {
        "shape": pred.replace(mean=pred.mean[:, :2]),
        "sum to 1": pred.replace(pruned_mass=pred.pruned_mass + 0.1),
        "padding": pred.replace(prob=pred.prob.at[-1].set(0.01), valid=pred.valid.at[-1].set(False)),
        "lower triangular": pred.replace(chol=pred.chol.at[0, 0, 0, 1].set(0.3)),
        "not finite": pred.replace(mean=pred.mean.at[0, 0, 0].set(np.nan)),
    }
    for expected, bad in broken.items():
        with pytest.raises(ValueError, match=expected):
            bad.validate()


def test_sampling(lib, model):
    rng = np.random.default_rng(2)
    mask = np.asarray(lib.mask)
    logits = np.where(mask, rng.normal(0, 1.5, mask.shape), -np.inf)
    log_post = (logits - np.log(np.exp(logits).sum())).astype(np.float32)
    pred = predict(model, log_post, np.array([[1.0, 2.0]], np.float32), horizon=H, eps=0.02,
                   max_branches=6)
    sample = jax.jit(pr.sample_trajectories, static_argnums=2)
    key = jax.random.PRNGKey(5)
    a, b = sample(key, pred, 20000), sample(key, pred, 20000)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sample(jax.random.PRNGKey(6), pred, 20000))
    a = np.asarray(a, np.float64)
    # Mixture moments at the last step, renormalised over the kept branches.
    w = np.asarray(pred.prob, np.float64) / float(pred.prob.sum())
    mu = np.asarray(pred.mean[:, -1], np.float64)
    chol = np.asarray(pred.chol[:, -1], np.float64)
    sig = chol @ np.swapaxes(chol, -1, -2)
    mix_mean = w @ mu
    mix_cov = np.einsum("s,sab->ab", w, sig + np.einsum("sa,sb->sab", mu - mix_mean,
                                                        mu - mix_mean))
    n = a.shape[0]
    # 5 standard errors of a mean / covariance estimate from n samples.
    se = np.sqrt(np.diag(mix_cov) / n)
    np.testing.assert_array_less(np.abs(a[:, -1].mean(0) - mix_mean), 5 * se)
    np.testing.assert_allclose(np.cov(a[:, -1].T), mix_cov, rtol=0.05,
                               atol=5 * np.sqrt(2 / n) * np.diag(mix_cov).max())
    # One z per sample, shared over time: solve chol_t z = x_t - mean_t for every step.
    small = np.asarray(sample(key, pred, 50), np.float64)
    means, chols = np.asarray(pred.mean, np.float64), np.asarray(pred.chol, np.float64)
    for x in small:
        spread = []
        for s in np.flatnonzero(np.asarray(pred.valid)):
            z = np.linalg.solve(chols[s], (x - means[s])[..., None])[..., 0]
            spread.append(np.abs(z - z[0]).max())
        assert min(spread) < 1e-3  # some branch explains the sample with a single z


def test_vmap_over_trials_and_agents(lib, model):
    trials, agents = 3, 2
    key = jax.random.PRNGKey(3)
    draws = tubes.sample_tube_trajectories(key, lib, 0, trials * agents)
    windows = (draws[:, 1:1 + W] + jnp.arange(trials * agents)[:, None, None]).reshape(
        trials, agents, W, 2)
    prior = jnp.broadcast_to(flt.uniform_log_prior(lib), (trials, agents) + lib.mask.shape)
    run = lambda p, w: pr.recognize(model, p, w, "recursive", horizon=H, max_branches=8)
    batched = jax.jit(jax.vmap(jax.vmap(run)))(prior, windows)
    single_run = jax.jit(run)
    for t in range(trials):
        for g in range(agents):
            single = single_run(prior[t, g], windows[t, g])
            for x, y in zip(jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(single)):
                np.testing.assert_allclose(np.asarray(x[t, g]), np.asarray(y), rtol=1e-5,
                                           atol=1e-5)


def _loss(mean, cov_factor, disp_cov, lib, window, future, cov_mode):
    """NLL of the true future positions under the predicted per-step mixtures."""
    cov = cov_factor @ jnp.swapaxes(cov_factor, -1, -2) + 0.01 * jnp.eye(2, dtype=mean.dtype)
    lib = lib.replace(mean=mean, cov=cov, disp_cov=disp_cov)
    model = flt.IntentModel(lib=lib, window=likelihood_tables(lib, W),
                            pair=likelihood_tables(lib, 2),
                            trans=flt.make_transitions(lib, SUCCESSORS))
    _, pred = pr.recognize(model, None, window, horizon=6, eps=1e-3, max_branches=8,
                           cov_mode=cov_mode)
    r = future[None] - pred.mean                                   # (S, h, 2)
    logpdf = gaussian_logpdf(r, pred.chol)
    logp = jnp.where(pred.valid[:, None], jnp.log(jnp.maximum(pred.prob, 1e-300))[:, None]
                     + logpdf, -jnp.inf)
    return -jnp.sum(jax.nn.logsumexp(logp, axis=0))


@pytest.mark.parametrize("cov_mode", pr.COV_MODES)
def test_gradient_matches_finite_differences(lib, cov_mode):
    with jax.enable_x64(True):
        lib64 = lib.replace(mean=jnp.asarray(lib.mean, jnp.float64),
                            cov=jnp.asarray(lib.cov, jnp.float64),
                            disp_cov=jnp.asarray(lib.disp_cov, jnp.float64))
        factor = jnp.linalg.cholesky(lib64.cov - 0.01 * jnp.eye(2) + 1e-3 * jnp.eye(2))
        rng = np.random.default_rng(4)
        path = np.asarray(lib64.mean[0, :W], np.float64)
        window = jnp.asarray(path + 5.0 + rng.normal(0, 0.05, path.shape))
        future = window[-1] + jnp.asarray(np.cumsum(rng.normal([2.0, 0.3], 0.3, (6, 2)), 0))
        args = (lib64.mean, factor, lib64.disp_cov)
        f = jax.jit(lambda *a: _loss(*a, lib64, window, future, cov_mode))
        grads = jax.grad(f, argnums=(0, 1, 2))(*args)
        h = 1e-6
        for which in range(3):
            g = np.asarray(grads[which])
            # Sample coordinates with non-negligible gradients plus random ones.
            flat = np.argsort(-np.abs(g).ravel())[:6].tolist() + rng.choice(g.size, 6).tolist()
            for idx in flat:
                e = np.zeros(g.size)
                e[idx] = h
                e = e.reshape(g.shape)
                plus = list(args)
                minus = list(args)
                plus[which] = args[which] + e
                minus[which] = args[which] - e
                fd = (float(f(*plus)) - float(f(*minus))) / (2 * h)
                np.testing.assert_allclose(g.ravel()[idx], fd, rtol=1e-5, atol=1e-6)
        assert float(np.abs(np.asarray(grads[0])).max()) > 0
        if cov_mode == "displacement":
            assert float(np.abs(np.asarray(grads[2])).max()) > 0
        else:
            assert float(np.abs(np.asarray(grads[1])).max()) > 0
    assert jnp.zeros(1).dtype == jnp.float32  # x64 did not leak


def test_cruise_frame_removes_speed_and_prediction_adds_it_back():
    """Constant-speed demonstrations at different speeds give a cruise-frame tube with no
    longitudinal spread, and a constant-velocity window is predicted exactly as constant
    velocity (hand-solved), at any speed the tube never saw."""
    dt, n, t = 0.2, 6, 30
    speeds = np.linspace(7.0, 11.0, n)
    clock = np.arange(t) * dt
    pos = np.stack([np.stack([v * clock, np.zeros(t)], -1) for v in speeds]).astype(np.float32)
    lib = tubes.build_library(pos, np.full(n, t), np.zeros(n, int), ["keep_lane"], dt,
                              cov_floor=0.01, cruise_axis=(1.0, 0.0))
    np.testing.assert_allclose(np.asarray(lib.mean), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(lib.cov)[..., 0, 0], 0.01, rtol=1e-3)
    start = tubes.build_library(pos, np.full(n, t), np.zeros(n, int), ["keep_lane"], dt, cov_floor=0.01)
    assert float(start.cov[0, t - 1, 0, 0]) > 1.0  # the start frame spreads by metres

    window = np.stack([3.0 + 13.0 * dt * np.arange(W), np.full(W, 1.5)], -1).astype(np.float32)
    framed, speed = tubes.cruise_frame(lib, jnp.asarray(window))
    np.testing.assert_allclose(float(speed), 13.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(framed), np.broadcast_to(window[-1], window.shape), atol=1e-4)
    model = flt.make_intent_model(lib, W, ["keep_lane"])
    log_post = flt.filter_step(model, None, window).log_post
    pred = predict(model, log_post, window, horizon=5, eps=1e-4, max_branches=4)
    expect = window[-1] + 13.0 * dt * np.arange(1, 6)[:, None] * np.array([1.0, 0.0])
    np.testing.assert_allclose(np.asarray(pred.mean[0]), expect, atol=1e-3)


def test_cruise_axis_round_trips_through_the_file(tmp_path):
    pos = np.stack([np.stack([v * np.arange(12) * 0.2, np.zeros(12)], -1) for v in (8.0, 9.0, 10.0)])
    lib = tubes.build_library(pos.astype(np.float32), np.full(3, 12), np.zeros(3, int), ["keep_lane"], 0.2,
                              cruise_axis=(1.0, 0.0))
    tubes.save_library(tmp_path / "t.npz", lib)
    assert tubes.load_library(tmp_path / "t.npz").cruise_axis == (1.0, 0.0)
    with pytest.raises(ValueError, match="cruise_axis"):
        tubes.build_library(pos.astype(np.float32), np.full(3, 12), np.zeros(3, int), ["keep_lane"], 0.2,
                            cruise_axis=(2.0, 0.0))


def test_constant_velocity_baselines_hand_solved():
    # A window whose last step jumps: 1 m per period, then 1.5 m. Two-point velocity 1.5 m per
    # period; window mean (4.5 - 0) / 4 = 1.125 m per period.
    window = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.5, 1.0]])
    steps = np.arange(1, 4)[:, None]
    for xp in (np, jnp):
        w = xp.asarray(window)
        two = np.asarray(constant_velocity(w, xp.asarray(steps)))
        mean = np.asarray(constant_velocity(w, xp.asarray(steps), smoothed=True))
        np.testing.assert_allclose(two, [[6.0, 2.0], [7.5, 3.0], [9.0, 4.0]], rtol=1e-6)
        np.testing.assert_allclose(mean, [[5.625, 1.25], [6.75, 1.5], [7.875, 1.75]], rtol=1e-6)
    # Batched windows (..., w, 2) extrapolate each window on its own.
    both = constant_velocity(np.stack([window, 2 * window]), steps, smoothed=True)
    np.testing.assert_allclose(both[1], 2 * both[0])
