"""Refinement of an along-road model with the tubes (issue 13, point 3): the future term against a
float64 reference, gradients in the spread, the gain and the car-following law against central
differences, a refinement that learns, and the refined model carried by the library file."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from jaxrisk.config import load_config, replace
from jaxrisk.intent import filter as flt
from jaxrisk.intent import longitudinal as lo
from jaxrisk.intent import refine as rf
from jaxrisk.intent import tubes
from jaxrisk.intent import windows as wn
from jaxrisk.intent.from_config import carried_speed, horizon_periods

from .conftest import clean_library
from .test_predict import brute_rollout
from .test_refine import demos_from

W, H = 4, 3
AXIS = (0.6, 0.8)          # a road not along x, so a swapped axis shows
SUCCESSORS = ["east", "hold", "east"]
TOL_VALUE = 1e-4           # nats: float32 objective against the float64 reference
FD_STEP = 1e-6
FD_RTOL, FD_ATOL = 1e-5, 1e-7


@pytest.fixture(scope="module")
def lib():
    return clean_library().replace(cruise_axis=AXIS)


@pytest.fixture(scope="module")
def windows(lib):
    return wn.make_windows(demos_from(lib), W, H, stride=2)


def speed_model(lib, seed=0, follow=False):
    rng = np.random.default_rng(seed)
    m = lib.num_maneuvers
    model = lo.SpeedModel(along_var=jnp.asarray(lib.cov_floor + rng.uniform(0.2, 2.0, (m, H)), jnp.float32),
                          windows=jnp.full(m, 10, jnp.int32),
                          gain=jnp.asarray(rng.normal(0, 0.3, (W - 2, H)), jnp.float32))
    if follow:
        law = lo.car_following(lib, 3.5, 4.5, 7.0, accel=1.5, decel=2.0, headway=1.5, min_gap=2.0)
        model = model.replace(follow=law.replace(lane_offset=jnp.zeros(m, jnp.float32)))
    return model


def with_leaders(lib, w: wn.Windows, gap=20.0, slower=2.0):
    """Every window given one vehicle ``gap`` m ahead of it along the road, in its lane, ``slower`` m/s
    slower than its newest speed."""
    u = np.asarray(AXIS)
    newest = np.asarray(w.obs[:, -1], np.float64)
    speed = (newest - np.asarray(w.obs[:, -2])) @ u / lib.control_period
    tr = lo.Traffic(position=(newest + gap * u)[:, None].astype(np.float32),
                    speed=(speed - slower)[:, None].astype(np.float32), valid=np.ones((len(speed), 1), bool))
    return w.replace(traffic=tr)


def reference_future_term(lib, successor, speed, w: wn.Windows, log_posts):
    """The future term with a fitted-linear along-road model from its definition (float64 loops,
    SciPy Gaussians): each branch keeps its tube's displacement across the road and moves along it by
    v t dt + sum_j gain[j, t] e_j, covariance along_var[M, t] u u^T + (n^T C n) n n^T."""
    u = np.asarray(AXIS, np.float64)
    n = np.array([-u[1], u[0]])
    gain, var = np.asarray(speed.gain, np.float64), np.asarray(speed.along_var, np.float64)
    terms = []
    for k in range(len(w.label)):
        obs = np.asarray(w.obs[k], np.float64)
        x = obs @ u
        v_dt = x[-1] - x[-2]
        e = np.array([x[j] - x[-1] + v_dt * (W - 1 - j) for j in range(W - 2)])
        along = np.array([v_dt * t + e @ gain[:, t - 1] for t in range(1, H + 1)])
        mix = np.full(H, -np.inf)
        for m in range(lib.num_maneuvers):
            for i in range(int(lib.length[m])):
                _, disp, cov = brute_rollout(lib, successor, m, i, H, "displacement")
                for t in range(H):
                    mean = obs[-1] + (disp[t] @ n) * n + along[t] * u
                    c = var[m, t] * np.outer(u, u) + (n @ cov[t] @ n) * np.outer(n, n)
                    lp = multivariate_normal.logpdf(w.future[k, t], mean, c)
                    mix[t] = np.logaddexp(mix[t], log_posts[k][m, i] + lp)
        mask = w.future_mask[k]
        if mask.any():
            terms.append(-mix[mask].mean())
    return float(np.mean(terms))


def test_future_term_with_an_along_road_model_matches_a_reference(lib, windows):
    sub = windows.take(np.arange(0, len(windows.label), 5))
    successor = flt.make_transitions(lib, SUCCESSORS).successor
    speed = speed_model(lib)
    params = rf.init_params(lib, temperature=1.4, speed=speed)
    _, (_, got) = jax.jit(rf.objective)(params, lib, successor, rf.device_windows(sub), speed)
    base = jax.jit(rf.params_to_library)(params, lib)
    model = rf.tempered_intent_model(base, W, SUCCESSORS, temperature=1.4)
    posts = [np.asarray(flt.window_posterior(model, jnp.asarray(o), "window"), np.float64) for o in sub.obs]
    want = reference_future_term(base, np.asarray(successor), speed, sub, posts)
    np.testing.assert_allclose(float(got), want, rtol=TOL_VALUE, atol=TOL_VALUE)
    # The along-road model is what is scored: the tubes' own along-road motion scores otherwise.
    _, (_, tube_only) = jax.jit(rf.objective)(rf.init_params(lib, temperature=1.4), lib, successor,
                                              rf.device_windows(sub))
    assert abs(float(tube_only) - want) > 0.1


def test_gradients_in_the_along_road_parameters_match_finite_differences(lib, windows):
    with jax.enable_x64(True):
        to64 = lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x
        lib64 = lib.replace(mean=to64(lib.mean), cov=to64(lib.cov), disp_cov=to64(lib.disp_cov))
        sub = with_leaders(lib, windows.take(np.arange(0, len(windows.label), 8)))
        batch = rf.device_windows(sub, jnp.float64)
        successor = flt.make_transitions(lib64, SUCCESSORS).successor
        speed = jax.tree.map(to64, speed_model(lib, follow=True))
        rng = np.random.default_rng(5)
        params = jax.tree.map(to64, rf.init_params(lib64, temperature=1.3, speed=speed))
        along = jax.tree.map(lambda x: x + 0.05 * rng.normal(size=np.shape(x)), params.along)
        params = params.replace(along=along)
        value_and_grad = jax.jit(jax.value_and_grad(lambda p: rf.objective(p, lib64, successor, batch, speed)[0]))
        f = lambda p: float(value_and_grad(p)[0])
        grads = value_and_grad(params)[1].along
        for name in ("log_var", "gain", "log_follow"):
            g, x = np.asarray(getattr(grads, name)), np.asarray(getattr(params.along, name))
            assert np.abs(g).max() > 0, name
            for k in np.argsort(-np.abs(g).ravel())[:3].tolist() + rng.choice(g.size, 1).tolist():
                e = np.zeros(x.size)
                e[k] = FD_STEP
                shifted = lambda s: params.replace(along=params.along.replace(
                    **{name: jnp.asarray(x + s * e.reshape(x.shape))}))
                fd = (f(shifted(1)) - f(shifted(-1))) / (2 * FD_STEP)
                np.testing.assert_allclose(g.ravel()[k], fd, rtol=FD_RTOL, atol=FD_ATOL, err_msg=f"{name}[{k}]")
    assert jnp.zeros(1).dtype == jnp.float32


@pytest.fixture(scope="module")
def along_run(lib, windows):
    """A traffic model started too narrow and at a wrong law, refined with the tubes."""
    w = with_leaders(lib, windows)
    train, val = (w.take(np.flatnonzero(sel)) for sel in (w.demo % 4 != 0, w.demo % 4 == 0))
    start = speed_model(lib, follow=True)
    start = start.replace(along_var=lib.cov_floor + 0.05 * (start.along_var - lib.cov_floor))
    refined, report = rf.refine(lib, train, val, steps=20, lr=0.1, patience=20, successors=SUCCESSORS,
                                batch_size=8, eval_every=10, speed=start)
    return train, start, refined, report


def test_refinement_learns_the_along_road_model_and_the_library_carries_it(lib, along_run, tmp_path):
    train, start, refined, report = along_run
    successor = flt.make_transitions(lib, SUCCESSORS).successor
    batch = rf.device_windows(train)
    loss = jax.jit(lambda p, s: rf.objective(p, lib, successor, batch, s)[0])
    before = float(loss(rf.init_params(lib, speed=start), start))
    after = float(loss(rf.init_params(refined, temperature=report.temperature, speed=refined.along), refined.along))
    assert report.best_step > 0 and after < before - 0.1, (before, after)
    for part in ("along_var", "gain"):                 # every part of the model was trained
        assert not np.allclose(getattr(refined.along, part), getattr(start, part)), part
    assert report.along["fitted"]["kind"] == report.along["refined"]["kind"] == "traffic"
    assert report.along["refined"]["follow"] != report.along["fitted"]["follow"]
    model = rf.refined_model(refined, report, W, SUCCESSORS)
    assert model.speed is refined.along
    path = tmp_path / "refined.npz"
    tubes.save_library(path, refined)
    back = tubes.load_library(path).along
    for x, y in zip(jax.tree.leaves(refined.along), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert jax.tree.structure(back) == jax.tree.structure(refined.along)   # the law's static settings too


def test_refine_refuses_the_traffic_model_without_the_other_vehicles(lib, windows):
    with pytest.raises(ValueError, match="other vehicles"):
        rf.refine(lib, windows, windows, steps=10, eval_every=10, speed=speed_model(lib, follow=True))


def test_a_config_uses_the_carried_model_only_where_it_is_the_configured_one():
    cfg = load_config("lane_change")
    h, m = horizon_periods(cfg), len(cfg.agents.maneuvers)
    speed = lo.SpeedModel(along_var=jnp.ones((m, h)), windows=jnp.ones(m, jnp.int32),
                          gain=jnp.zeros((cfg.intent.window - 2, h)))
    lib = SimpleLib(speed)
    assert str(cfg.intent.longitudinal) == "fitted_linear"
    assert carried_speed(cfg, lib) is speed
    other = replace(cfg, intent=dataclasses.replace(cfg.intent, longitudinal="observed_speed"))
    with pytest.warns(UserWarning, match="carries a refined 'fitted_linear'"):
        assert carried_speed(other, lib) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert carried_speed(cfg, SimpleLib(None)) is None


@dataclasses.dataclass
class SimpleLib:
    along: object
