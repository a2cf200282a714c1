"""Eq.-5 window likelihood: fast path and reference against SciPy, rules, and input errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import multivariate_normal, norm

from jaxrisk.intent import likelihood as lk
from jaxrisk.intent import tubes

W = 6
# float32 matrix-product expansion vs float64 SciPy: the expanded quadratic form cancels
# terms up to ~(20 m)^2 / Sigma, so allow 1e-4 relative plus 1e-2 absolute (3e-3 seen) on sums of
# O(1e2..1e4) nats.
RTOL = 1e-4
ATOL = 1e-2


@pytest.fixture(scope="module")
def lib():
    pos, lens, man = tubes.synthetic_demonstrations(jax.random.PRNGKey(0), 6, t_max=40,
                                                    distance=60.0)
    return tubes.build_library(pos, lens, man, tubes.SYNTHETIC_MANEUVERS, 0.2)


@pytest.fixture(scope="module")
def cruise_lib():
    pos, lens, man = tubes.synthetic_demonstrations(jax.random.PRNGKey(0), 6, t_max=40,
                                                    distance=60.0)
    return tubes.build_library(pos, lens, man, tubes.SYNTHETIC_MANEUVERS, 0.2, cruise_axis=(1.0, 0.0))


def scipy_loglik(lib, window, rule, source="displacement"):
    """Eq. 5 summed point by point with scipy.stats (float64)."""
    mean, cov = np.asarray(lib.mean, np.float64), np.asarray(lib.cov, np.float64)
    disp = np.asarray(lib.disp_cov, np.float64)
    last = mean.shape[1] - 1
    window = np.asarray(window, np.float64)
    w = len(window)
    out = np.full(lib.mask.shape, -np.inf)
    for m in range(mean.shape[0]):
        for i in range(int(lib.length[m])):
            if rule == "exclude" and i < w - 1:
                continue
            total = 0.0
            for j in range(w):
                k = i - w + 1 + j
                if k >= 0 or rule == "clamp":
                    k = max(k, 0)
                    mu = mean[m, k]
                    sig = cov[m, k] if source == "marginal" else disp[m, i, k]
                else:  # extrapolate: the first clocks reflected through the start point
                    mirror = min(-k, last)
                    mu = 2 * mean[m, 0] - mean[m, mirror]
                    sig = (cov[m, mirror] if source == "marginal"
                           else disp[m, 0, mirror] + disp[m, 0, i])
                point = window[j] - window[-1] + mean[m, i]
                if source == "across":   # the across-road (y) marginal alone
                    total += norm.logpdf(point[1], mu[1], np.sqrt(sig[1, 1]))
                else:
                    total += multivariate_normal.logpdf(point, mu, sig)
            out[m, i] = total
    return out


fast = jax.jit(lk.window_loglik)
reference = jax.jit(lk.window_loglik_reference, static_argnums=(2, 3))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), rule=st.sampled_from(lk.SHORT_RULES),
       source=st.sampled_from(lk.COV_SOURCES))
def test_fast_path_and_reference_match_scipy(lib, cruise_lib, seed, rule, source):
    lib = cruise_lib if source == "across" else lib   # across the road needs a road axis
    rng = np.random.default_rng(seed)
    # A noisy drive in a random direction, at a random place: windows near and far from tubes.
    step = rng.uniform(0, 3, size=2)
    window = rng.uniform(-100, 100, size=2) + np.cumsum(step + rng.normal(0, 0.3, (W, 2)), 0)
    expected = scipy_loglik(lib, window, rule, source)
    tables = lk.likelihood_tables(lib, W, rule, source)
    got_fast = np.asarray(fast(tables, window.astype(np.float32)))
    got_ref = np.asarray(reference(lib, window.astype(np.float32), rule, source))
    finite = np.isfinite(expected)
    np.testing.assert_array_equal(np.isfinite(got_fast), finite)
    np.testing.assert_array_equal(np.isfinite(got_ref), finite)
    np.testing.assert_allclose(got_fast[finite], expected[finite], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(got_ref[finite], expected[finite], rtol=RTOL, atol=ATOL)


def test_across_ignores_the_along_road_motion_and_needs_a_road_axis(lib, cruise_lib):
    """'across' scores a window by its offsets across the road only: stretching the window along
    the road changes no number, while it does change the full displacement likelihood."""
    rng = np.random.default_rng(4)
    window = np.cumsum(np.array([2.0, 0.0]) + rng.normal(0, 0.2, (W, 2)), 0).astype(np.float32)
    stretched = window * np.array([1.3, 1.0], np.float32)
    across = lk.likelihood_tables(cruise_lib, W, "extrapolate", "across")
    full = lk.likelihood_tables(cruise_lib, W, "extrapolate", "displacement")
    np.testing.assert_allclose(np.asarray(fast(across, stretched)), np.asarray(fast(across, window)), rtol=1e-5)
    changed = np.asarray(fast(full, stretched)) - np.asarray(fast(full, window))
    assert np.max(np.abs(changed[np.isfinite(changed)])) > 1.0
    with pytest.raises(ValueError, match="cruise-frame"):
        lk.likelihood_tables(lib, W, "extrapolate", "across")


def test_across_is_across_the_library_road_axis(cruise_lib):
    """A road along any direction: the demonstrations and the window rotated by 30 degrees, the
    library's cruise axis with them, give the same 'across' likelihood as along x (fast path and
    reference), so the offsets scored are those across the road, not along y."""
    theta = np.deg2rad(30.0)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]], np.float32)
    pos, lens, man = tubes.synthetic_demonstrations(jax.random.PRNGKey(0), 6, t_max=40, distance=60.0)
    rotated = tubes.build_library(np.asarray(pos) @ rot.T, lens, man, tubes.SYNTHETIC_MANEUVERS, 0.2,
                                  cruise_axis=tuple(float(a) for a in rot[:, 0]))
    rng = np.random.default_rng(5)
    window = np.cumsum(np.array([2.0, 0.0]) + rng.normal(0, 0.2, (W, 2)), 0).astype(np.float32)
    want = np.asarray(fast(lk.likelihood_tables(cruise_lib, W, "extrapolate", "across"), window))
    finite = np.isfinite(want)
    for got in (fast(lk.likelihood_tables(rotated, W, "extrapolate", "across"), window @ rot.T),
                reference(rotated, window @ rot.T, "extrapolate", "across")):
        got = np.asarray(got)
        np.testing.assert_array_equal(np.isfinite(got), finite)
        np.testing.assert_allclose(got[finite], want[finite], rtol=RTOL, atol=ATOL)


def test_demo_windows_match_scipy(lib):
    # Windows cut from a demonstration: the regime where terms nearly cancel.
    pos, lens, _ = tubes.synthetic_demonstrations(jax.random.PRNGKey(7), 1, t_max=40,
                                                  distance=60.0)
    for source in (c for c in lk.COV_SOURCES if c != "across"):   # across: a cruise-frame library, above
        tables = lk.likelihood_tables(lib, W, "extrapolate", source)
        for n in range(3):
            for end in (W, 15, int(lens[n])):
                window = np.asarray(pos[n, end - W:end])
                expected = scipy_loglik(lib, window, "extrapolate", source)
                got = np.asarray(fast(tables, window))
                finite = np.isfinite(expected)
                np.testing.assert_allclose(got[finite], expected[finite], rtol=RTOL, atol=ATOL)


def test_rules_and_padding(lib):
    window = np.cumsum(np.ones((W, 2), np.float32), 0)
    got = {rule: np.asarray(fast(lk.likelihood_tables(lib, W, rule), window))
           for rule in lk.SHORT_RULES}
    mask = np.asarray(lib.mask)
    full = mask.copy()
    full[:, : W - 1] = False
    assert np.all(np.isneginf(got["exclude"][:, : W - 1]))
    for rule in lk.SHORT_RULES:
        assert np.all(np.isneginf(got[rule][~mask]))
        # Rules only differ on clocks with fewer than w predecessors.
        np.testing.assert_array_equal(got[rule][full], got["exclude"][full])
    for rule in ("clamp", "extrapolate"):
        assert np.all(np.isfinite(got[rule][mask]))


def test_extrapolate_scores_cruising_agents_at_early_clocks():
    # A tube at constant velocity: an agent that cruised into it fits early clocks as well as
    # later ones under "extrapolate"; a standing-then-moving window fits clock 1 under "clamp".
    t = np.arange(12, dtype=np.float32)
    aligned = np.stack([2.0 * t, 0 * t], -1)[None] + np.random.default_rng(0).normal(
        0, 0.05, (6, 12, 2)).astype(np.float32)
    mean, cov, disp = tubes.tube_statistics(aligned - aligned[:, :1], 0.01)
    one = tubes.TubeLibrary(mean=mean[None], cov=cov[None], mask=jnp.ones((1, 12), bool),
                            length=jnp.array([12], jnp.int32), disp_cov=disp[None],
                            names=("cruise",), control_period=0.2, cov_floor=0.01)
    cruising = np.stack([2.0 * np.arange(W), np.zeros(W)], -1).astype(np.float32)
    ext = np.asarray(fast(lk.likelihood_tables(one, W, "extrapolate"), cruising))[0]
    assert ext.max() - ext.min() < 5.0  # early clocks score like later ones
    clamp_cruising = np.asarray(fast(lk.likelihood_tables(one, W, "clamp"), cruising))[0]
    assert clamp_cruising[: W - 1].max() < ext.max() - 100.0  # "clamp" rejects them
    excl = np.asarray(fast(lk.likelihood_tables(one, W, "exclude"), cruising))[0]
    np.testing.assert_array_equal(ext[W - 1:], excl[W - 1:])
    standing = np.concatenate([np.zeros((W - 2, 2)), cruising[:2]]).astype(np.float32)
    clamp = np.asarray(fast(lk.likelihood_tables(one, W, "clamp"), standing))[0]
    assert np.argmax(clamp) == 1


def test_translation_invariance_and_batching(lib):
    tables = lk.likelihood_tables(lib, W)
    rng = np.random.default_rng(3)
    windows = np.cumsum(rng.normal(1.0, 0.5, size=(4, W, 2)), 1).astype(np.float32)
    batched = np.asarray(jax.vmap(fast, in_axes=(None, 0))(tables, windows))
    moved = np.asarray(jax.vmap(fast, in_axes=(None, 0))(tables, windows + np.float32(37.0)))
    for b in range(4):
        np.testing.assert_allclose(batched[b], np.asarray(fast(tables, windows[b])), rtol=1e-6)
    finite = np.isfinite(batched)
    np.testing.assert_allclose(moved[finite], batched[finite], rtol=1e-5, atol=1e-3)


def test_window_errors(lib):
    tables = lk.likelihood_tables(lib, W)
    good = np.zeros((3, W, 2))
    assert lk.check_window(good, W).dtype == np.float32
    with pytest.raises(ValueError, match=f"needs exactly {W} positions"):
        lk.check_window(np.zeros((W - 2, 2)), W)
    nan = good.copy()
    nan[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"window \[1\] contains NaN"):
        lk.check_window(nan, W)
    inf = good.copy()
    inf[2, 0, 1] = np.inf
    with pytest.raises(ValueError, match=r"window \[2\] contains NaN or inf"):
        lk.check_window(inf, W)
    with pytest.raises(ValueError, match=r"\(\.\.\., w, 2\)"):
        lk.check_window(np.zeros((W, 3)), W)
    with pytest.raises(ValueError, match="must have shape"):
        lk.window_loglik(tables, np.zeros((W - 1, 2)))
    assert not bool(lk.window_is_finite(nan[1])) and bool(lk.window_is_finite(good[0]))
    with pytest.raises(ValueError, match="short_rule"):
        lk.likelihood_tables(lib, W, "average")
    with pytest.raises(ValueError, match="short_rule"):
        lk.aligned_gaussians(lib, W, "average")
    with pytest.raises(ValueError, match="cov_source"):
        lk.likelihood_tables(lib, W, "exclude", "joint")


def test_pad_history():
    history = np.arange(20, dtype=np.float32).reshape(10, 2)
    np.testing.assert_array_equal(lk.pad_history(history, 3, 5),
                                  history[[0, 0, 0, 1, 2]])
    np.testing.assert_array_equal(lk.pad_history(history, 8, 5), history[3:8])
    jitted = jax.jit(lk.pad_history, static_argnums=2)
    np.testing.assert_array_equal(jitted(history, jnp.int32(8), 5), history[3:8])
