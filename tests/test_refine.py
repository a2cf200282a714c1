"""Tube refinement: windows, parametrisation, objective value and gradients, optimisation,
determinism, save/load, real-data smoke run."""

import dataclasses
import json
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp as np_logsumexp
from scipy.stats import multivariate_normal

from jaxrisk.data import gps_lane_changes as gl
from jaxrisk.experiments import real_eval
from jaxrisk.intent import filter as flt
from jaxrisk.intent import likelihood as lk
from jaxrisk.intent import metrics as mt
from jaxrisk.intent import refine as rf
from jaxrisk.intent import windows as wn
from jaxrisk.intent import tubes

from .conftest import clean_library
from .test_predict import brute_rollout

W, H = 4, 3
SUCCESSORS = ["east", "hold", "east"]
TOL_INIT = 1e-5     # m / m^2: params round trip, float32 plus the jitter of 1e-6 m^2
TOL_VALUE = 1e-4    # nats: float32 objective against the float64 reference
TOL_LOGLIK = 1e-3   # nats: float32 fast path, whose quadratic terms of O(1e3) cancel
FD_STEP = 1e-6      # float64 central differences
FD_RTOL, FD_ATOL = 1e-5, 1e-7


to_library = jax.jit(rf.params_to_library)


@pytest.fixture(scope="module")
def lib():
    return clean_library()          # M = 3, lengths (12, 9, 12): padding is exercised


def demos_from(lib, per_maneuver=4, seed=0, noise=0.1):
    """Noisy copies of each tube's mean, world-shifted, as demonstrations (host-side)."""
    rng = np.random.default_rng(seed)
    mean, length = np.asarray(lib.mean), np.asarray(lib.length)
    pos, lens, man = [], [], []
    for m in range(len(length)):
        for _ in range(per_maneuver):
            p = mean[m] + rng.uniform(-20, 20, (1, 2)) + rng.normal(0, noise, mean[m].shape)
            pos.append(p)
            lens.append(length[m])
            man.append(m)
    return SimpleNamespace(positions=np.asarray(pos, np.float32), lengths=np.asarray(lens),
                           maneuver=np.asarray(man))


@pytest.fixture(scope="module")
def windows(lib):
    return wn.make_windows(demos_from(lib), W, H, stride=2)


# --- windows -------------------------------------------------------------------------------------


def test_make_windows_shapes_and_masks():
    t = np.arange(7, dtype=np.float32)
    pos = np.zeros((2, 7, 2), np.float32)
    pos[0] = np.stack([t, 10 * t], -1)
    pos[1, :4] = np.stack([100 + t[:4], -t[:4]], -1)
    pos[1, 4:] = pos[1, 3]                                        # padding after length 4
    demos = SimpleNamespace(positions=pos, lengths=np.array([7, 4]), maneuver=np.array([1, 0]))
    w = wn.make_windows(demos, window=3, horizon=2, stride=2)
    # demo 0: newest index 2, 4, 6; demo 1 (length 4): 2 only.
    assert w.obs.shape == (4, 3, 2) and w.future.shape == (4, 2, 2)
    np.testing.assert_array_equal(w.demo, [0, 0, 0, 1])
    np.testing.assert_array_equal(w.end, [2, 4, 6, 2])
    np.testing.assert_array_equal(w.label, [1, 1, 1, 0])
    np.testing.assert_array_equal(w.obs[1], pos[0, 2:5])
    np.testing.assert_array_equal(w.future[1], pos[0, 5:7])
    np.testing.assert_array_equal(w.future_mask, [[True, True], [True, True], [False, False],
                                                  [True, False]])
    np.testing.assert_array_equal(w.future[2], [pos[0, 6], pos[0, 6]])      # padded, masked
    np.testing.assert_array_equal(w.future[3], [pos[1, 3], pos[1, 3]])
    np.testing.assert_array_equal(w.obs[3], pos[1, :3])


def test_make_windows_rejects_bad_input():
    pos = np.zeros((1, 5, 2), np.float32)
    with pytest.raises(ValueError, match="unlabelled"):
        wn.make_windows(SimpleNamespace(positions=pos, lengths=np.array([5]),
                                        maneuver=np.array([-1])), 3, 2)
    bad = pos.copy()
    bad[0, 2, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        wn.make_windows(SimpleNamespace(positions=bad, lengths=np.array([5]),
                                        maneuver=np.array([0])), 3, 2)
    with pytest.raises(ValueError, match="no demonstration"):
        wn.make_windows(SimpleNamespace(positions=pos, lengths=np.array([2]),
                                        maneuver=np.array([0])), 3, 2)


def test_split_groups_keeps_groups_whole():
    groups = np.repeat(np.arange(10), 3)
    train, val = wn.split_groups(groups, 0.3, seed=1)
    assert set(groups[train]).isdisjoint(groups[val])
    assert len(set(groups[val])) == 3 and len(train) + len(val) == len(groups)
    np.testing.assert_array_equal(val, wn.split_groups(groups, 0.3, seed=1)[1])
    for bad in (0.0, 1.0, 2.0, float("nan")):  # used to be clipped silently to 1 or N - 1 groups
        with pytest.raises(ValueError, match="val_fraction"):
            wn.split_groups(groups, bad, seed=1)


# --- parametrisation -----------------------------------------------------------------------------


def test_init_params_reproduce_library(lib):
    back = to_library(rf.init_params(lib), lib)
    for field in ("mean", "cov", "disp_cov"):
        np.testing.assert_allclose(getattr(back, field), getattr(lib, field), atol=TOL_INIT)
    tubes.validate_library(back)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.1, 3.0))
def test_any_parameters_give_positive_definite_covariances(lib, seed, scale):
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda x: jnp.asarray(scale * rng.normal(size=np.shape(x)),
                                                jnp.float32), rf.init_params(lib))
    out = to_library(params, lib)
    tubes.validate_library(out)
    floor = lib.cov_floor
    for field in ("cov", "disp_cov"):
        eig = np.linalg.eigvalsh(np.asarray(getattr(out, field), np.float64))
        assert eig.min() >= floor * (1 - 1e-3)
    disp = np.asarray(out.disp_cov)
    np.testing.assert_array_equal(disp, np.swapaxes(disp, 1, 2))        # Cov(x_c - x_a) sym.
    length = np.asarray(lib.length)
    for m, n in enumerate(length):                                      # padding repeats
        np.testing.assert_array_equal(np.asarray(out.mean)[m, n:], np.asarray(out.mean)[m, n - 1:n]
                                      .repeat(lib.max_length - n, 0))
    np.testing.assert_array_equal(np.asarray(out.mean)[:, 0], np.asarray(lib.mean)[:, 0])


def test_temperature_scales_the_log_likelihood(lib):
    model = flt.make_intent_model(lib, W, SUCCESSORS)
    hot = rf.temper_model(model, 2.5)
    window = np.asarray(lib.mean[0, 3:3 + W]) + 7.0
    ref = np.asarray(lk.window_loglik(model.window, window), np.float64)
    got = np.asarray(lk.window_loglik(hot.window, window), np.float64)
    finite = np.isfinite(ref)
    np.testing.assert_allclose(got[finite], ref[finite] / 2.5, atol=TOL_LOGLIK)
    assert np.array_equal(np.isfinite(got), finite)


# --- objective ------------------------------------------------------------------------------------


loglik_reference = jax.jit(lk.window_loglik_reference)


def reference_objective(lib, successor, temperature, windows, idx):
    """The objective from the specifications: eq. 5 by direct evaluation, eq. 6 by hand on
    the filter's prior, the PHA rollout by brute force, SciPy Gaussians (float64)."""
    num_m, num_l = lib.mask.shape
    man_terms, fut_terms = [], []
    for n in idx:
        obs = np.asarray(windows.obs[n], np.float64)
        ll = np.asarray(loglik_reference(lib, obs), np.float64) / temperature
        joint = np.asarray(flt.uniform_log_prior(lib), np.float64) + ll
        log_post = joint - np_logsumexp(joint[np.isfinite(joint)])
        man_terms.append(-np_logsumexp(log_post[windows.label[n]]))
        mix = np.full(H, -np.inf)
        for m in range(num_m):
            for i in range(int(lib.length[m])):
                _, x, s = brute_rollout(lib, successor, m, i, H, "displacement")
                for t in range(H):
                    lp = multivariate_normal.logpdf(windows.future[n, t], obs[-1] + x[t], s[t])
                    mix[t] = np.logaddexp(mix[t], log_post[m, i] + lp)
        mask = windows.future_mask[n]
        if mask.any():
            fut_terms.append(-mix[mask].mean())
    return np.mean(man_terms) + (np.mean(fut_terms) if fut_terms else 0.0)


def test_objective_matches_reference(lib, windows):
    idx = np.arange(0, len(windows.label), 7)
    sub = windows.take(idx)
    successor = flt.make_transitions(lib, SUCCESSORS).successor
    params = rf.init_params(lib, temperature=1.7)
    base = to_library(params, lib)
    got, _ = jax.jit(rf.objective)(params, lib, successor, rf.device_windows(sub))
    want = reference_objective(base, np.asarray(successor), 1.7, sub, range(len(idx)))
    np.testing.assert_allclose(float(got), want, rtol=TOL_VALUE, atol=TOL_VALUE)


@pytest.mark.parametrize("scheme", flt.WINDOW_SCHEMES)
def test_gradient_matches_finite_differences(lib, windows, scheme):
    with jax.enable_x64(True):
        lib64 = lib.replace(mean=jnp.asarray(lib.mean, jnp.float64),
                            cov=jnp.asarray(lib.cov, jnp.float64),
                            disp_cov=jnp.asarray(lib.disp_cov, jnp.float64))
        sub = windows.take(np.arange(0, len(windows.label), 3))
        batch = rf.device_windows(sub, jnp.float64)
        successor = flt.make_transitions(lib64, SUCCESSORS).successor
        rng = np.random.default_rng(3)
        params = rf.init_params(lib64, switch_prob=0.05, temperature=1.3)
        # Away from the fitted point, so no gradient is zero by symmetry.
        params = jax.tree.map(lambda x: x + 0.05 * rng.normal(size=np.shape(x)), params)
        value_and_grad = jax.jit(jax.value_and_grad(
            lambda p: rf.objective(p, lib64, successor, batch, scheme=scheme)[0]))
        f = lambda p: value_and_grad(p)[0]          # one compilation serves both
        grads = value_and_grad(params)[1]
        fields = tuple(f.name for f in dataclasses.fields(rf.TubeParams) if f.name != "along")
        if scheme == "window":
            assert float(grads.switch_logit) == 0.0      # documented: no effect there
            fields = tuple(k for k in fields if k != "switch_logit")
        for name in fields:
            g = np.asarray(getattr(grads, name))
            x = np.asarray(getattr(params, name))
            flat = np.argsort(-np.abs(g).ravel())[:4].tolist() + rng.choice(g.size, 3).tolist()
            for k in flat:
                e = np.zeros(x.size)
                e[k] = FD_STEP
                plus = params.replace(**{name: jnp.asarray(x + e.reshape(x.shape))})
                minus = params.replace(**{name: jnp.asarray(x - e.reshape(x.shape))})
                fd = (float(f(plus)) - float(f(minus))) / (2 * FD_STEP)
                np.testing.assert_allclose(g.ravel()[k], fd, rtol=FD_RTOL, atol=FD_ATOL,
                                           err_msg=f"{name}[{k}]")
        # The fields every default setting reads (cov is read only by "marginal" settings).
        for name in ("mean", "disp_log_diag", "disp_off", "log_temperature"):
            assert np.abs(np.asarray(getattr(grads, name))).max() > 0, name
        if scheme == "recursive":
            assert float(grads.switch_logit) != 0.0
    assert jnp.zeros(1).dtype == jnp.float32  # x64 did not leak


# --- optimisation ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rough(lib):
    """The fitted tubes with covariances five times too wide: a problem refinement must fix."""
    return lib.replace(cov=5.0 * lib.cov, disp_cov=5.0 * lib.disp_cov)


@pytest.fixture(scope="module")
def runs(rough, windows):
    """Three refinements (seeds 0, 0, 1) of one fixed problem; they share one compilation."""
    train = windows.take(np.flatnonzero(windows.demo % 4 != 0))
    val = windows.take(np.flatnonzero(windows.demo % 4 == 0))
    kw = dict(steps=20, lr=0.05, patience=20, successors=SUCCESSORS, batch_size=8,
              eval_every=10)
    return train, val, [rf.refine(rough, train, val, seed=s, **kw) for s in (0, 0, 1)]


def test_refinement_lowers_the_training_objective(rough, runs):
    train, _, results = runs
    refined, report = results[0]
    successor = flt.make_transitions(rough, SUCCESSORS).successor
    batch = rf.device_windows(train)
    loss = jax.jit(lambda p: rf.objective(p, rough, successor, batch)[0])
    before = float(loss(rf.init_params(rough)))
    after = float(loss(rf.init_params(refined, temperature=report.temperature)))
    assert after < before - 0.1, (before, after)
    assert report.best_step > 0 and report.val_loss.min() < report.val_loss[0]
    assert np.all(np.isfinite(report.train_loss)) and len(report.train_loss) == report.steps


def test_refined_library_is_valid_and_round_trips(runs, tmp_path):
    refined, report = runs[2][0]
    tubes.validate_library(refined)
    for field in ("cov", "disp_cov"):
        assert np.linalg.eigvalsh(np.asarray(getattr(refined, field))).min() > 0
    path = tmp_path / "refined.npz"
    tubes.save_library(path, refined)
    back = tubes.load_library(path)
    for field in ("mean", "cov", "mask", "length", "disp_cov"):
        np.testing.assert_array_equal(getattr(back, field), getattr(refined, field))
    assert back.names == refined.names
    model = rf.refined_model(back, report, W, SUCCESSORS)
    assert model.window.coef.shape[0] == W


def test_same_seed_same_refined_tubes(runs):
    (a, ra), (b, rb), (c, rc) = runs[2]
    assert rb.compile_s == 0.0 and rc.compile_s == 0.0     # reused the first executable
    for field in ("mean", "cov", "disp_cov"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    np.testing.assert_array_equal(ra.train_loss, rb.train_loss)
    assert ra.temperature == rb.temperature
    assert not np.array_equal(a.mean, c.mean)        # the seed does drive the mini-batches


def test_refine_rejects_inconsistent_settings(lib, windows):
    with pytest.raises(ValueError, match="switch_prob"):
        rf.refine(lib, windows, windows, steps=10, eval_every=10, switch_prob=True)
    with pytest.raises(ValueError, match="multiple"):
        rf.refine(lib, windows, windows, steps=15, eval_every=10)


def test_window_outcomes_and_summary(lib, windows):
    model = flt.make_intent_model(lib, W, SUCCESSORS)
    out = mt.window_outcomes(model, windows, max_branches=8)
    mt.check_finite_outcomes(out, "test")
    s = mt.summarize_outcomes(out, windows)
    probs = np.exp(np.asarray(out.log_probs, np.float64))
    np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-5)
    onehot = np.eye(3)[windows.label]
    np.testing.assert_allclose(s["brier"], np.mean(((probs - onehot) ** 2).sum(1)), rtol=1e-9)
    assert s["accuracy"] == np.mean(probs.argmax(1) == windows.label)
    full = windows.future_mask.all(1)
    np.testing.assert_allclose(s["fde_m"], np.asarray(out.err_mean)[full, -1].mean(), rtol=1e-6)
    assert s["complete"] == full.sum() and s["with_future"] == windows.future_mask.any(1).sum()


# --- real data ------------------------------------------------------------------------------------


def test_latency_and_threshold_by_hand():
    correct = np.zeros((3, 2 * real_eval.TAU_S + 1), bool)
    correct[0, 8:] = True                      # right from tau = +2 s on
    correct[1, :] = True                       # always: -6 s
    correct[2, 5:-1] = True                    # wrong at the last step: undetected
    lat = real_eval._latency(correct)
    np.testing.assert_array_equal(lat[:2], [2.0, -6.0])
    assert np.isnan(lat[2])
    speed = np.array([-1.0, -0.05, 0.0, 0.05, 1.0])
    np.testing.assert_array_equal(real_eval.threshold_classify(speed, 0.5),
                                  [gl.RIGHT, gl.KEEP, gl.KEEP, gl.KEEP, gl.LEFT])
    label = np.array([gl.RIGHT, gl.KEEP, gl.KEEP, gl.KEEP, gl.LEFT])
    theta = real_eval.fit_threshold(speed, label)
    assert 0.05 <= theta < 1.0


@pytest.mark.skipif(not real_eval.data_available(), reason=f"GPS lane-change data not found at "
                    f"{real_eval.DATA_ROOT}")
def test_real_data_smoke():
    got = gl.load_windows(real_eval.DATA_ROOT, (1,), ("P20",))
    pick = np.concatenate([np.flatnonzero(got.demos.maneuver == m)[:3] for m in range(3)])
    demos = got.demos.subset(pick)
    lib = tubes.build_library_from(demos, cov_floor=real_eval.COV_FLOOR)
    win = wn.make_windows(demos, real_eval.WINDOW, real_eval.HORIZON, 1)
    assert win.obs.shape[1:] == (real_eval.WINDOW, 2)
    successor = flt.make_transitions(lib, list(real_eval.SUCCESSORS)).successor
    value, grads = jax.jit(jax.value_and_grad(
        lambda p: rf.objective(p, lib, successor, rf.device_windows(win))[0]))(
        rf.init_params(lib))
    assert np.isfinite(float(value))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
    assert np.abs(np.asarray(grads.mean)).max() > 0


def test_refine_command_reads_tracks(tmp_path):
    """``jaxrisk refine --tracks`` learns from a CSV (one malformed track skipped, reported)
    and writes a valid refined library and its report."""
    from jaxrisk.cli import main
    from jaxrisk.config import load_config
    from jaxrisk.data.tracks import write_tracks_csv
    from jaxrisk.intent.tubes import load_library
    from jaxrisk.world.demos import generate_demonstrations

    cfg = load_config("configs/left_turn.toml")
    demos = generate_demonstrations(cfg, seed=5, per_maneuver=8)
    csv_path = tmp_path / "tracks.csv"
    write_tracks_csv(csv_path, demos)
    with csv_path.open("a") as f:
        f.write("999,0.0,1.0,1.0,forward\n999,0.2,nan,1.0,forward\n")
    out = tmp_path / "refined.npz"
    assert main(["refine", "--config", "configs/left_turn.toml", "--tracks", str(csv_path),
                 "--steps", "20", "--eval-every", "10", "--out", str(out)]) == 0
    lib = load_library(out)
    assert lib.names == cfg.agents.maneuvers
    report = json.loads(out.with_suffix(".json").read_text())
    assert np.isfinite(report["val_loss"]).all()
