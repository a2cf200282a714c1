"""Intent-recognition evaluation of one scenario: ``intent.json``.

Two protocols, both on tubes learned (Alg. 1) from ``experiment.demos_per_maneuver``
world demonstrations drawn with ``experiment.demo_seed``:

* Paper protocol (the paper's numbers come from trajectories of its own tubes). A pool of
  10 trajectories per maneuver is drawn from the learned tubes, independently per clock
  (x_i ~ N(mu[M][i], Sigma[M][i])). Each test draws its maneuver (two maneuvers: with
  probabilities (p, 1 - p), p ~ U(0, 1) per test; more: uniformly) and one pool trajectory
  of it. Every step k with a full window, k in [w - 1, min(25, L_M - 1)), is a (test, step)
  pair. Accuracy: fraction of pairs whose most likely maneuver is the true one. Scored with the
  paper's own likelihood and prediction covariances (per-clock Sigma, "marginal"), and with
  this library's default ("displacement") under ``default_model``. End
  displacement error: distance between a sample of the predicted mixture at the tube's end
  (t = L_M - 1 - k steps ahead, capped at h) and the trajectory's end point, averaged over
  ``samples`` draws per pair and over pairs (the paper samples); the error of the mixture
  mean is reported beside it.
* Held-out protocol. Fresh world rollouts (``experiment.heldout_seed``), each continued
  h steps past the end of its demonstration so that every step has a full 4.8 s future;
  the window at time t = 0 uses the world's constant-velocity history before t = 0, as in
  closed-loop trials. Every step k of a demonstration (t = k * control_period since the
  maneuver began) is a pair. ADE/FDE: mean / final distance of the probability-weighted
  mixture mean over t = 1..h; minADE/minFDE: best of ``k_samples`` = 6 samples; NLL: mean
  over pairs and future steps of -log p(x_true | mixture) (nats per position, branches
  renormalised over the kept ones); Brier: sum over maneuvers of (p_M - 1[M true])^2;
  CV: constant velocity from the last two observed points, and (``cv_smoothed``) from the
  window's mean velocity (:func:`jaxrisk.intent.metrics.constant_velocity`); the stronger of
  the two is the baseline (``cv_best_fde_m``). ``fde_by_maneuver`` / ``nll_by_maneuver``: FDE and
  NLL over the pairs of each true maneuver. Every scheme is run and the difference is reported.
  ``longitudinal``: the held-out scores of the along-road models (``intent.longitudinal``,
  :mod:`jaxrisk.intent.longitudinal`) that apply on a simulated world (cruise frame: tube,
  observed_speed and fitted_linear, and on the lane change, whose rollouts record the vehicles
  around each driver, traffic; start frame: tube and observed_pace); every
  other held-out number is the configured model's. The paper protocol scores the tubes' own
  along-road motion: its trajectories are independent per-clock draws from the tubes, whose
  point-to-point steps are not a velocity (``observed_speed_end_displacement_error_m`` is the
  observed-speed model's end error on them, for the record).

    jaxrisk intent --config configs/left_turn.toml --out results/left_turn
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..config import ScenarioConfig
from ..intent import filter as flt
from ..intent import longitudinal
from ..intent import predict as pr
from ..intent import tubes
from ..intent.from_config import carried_speed, fit_library, fit_traffic, horizon_periods, speed_training_windows
from ..intent.longitudinal import fit_speed_model, pace_model
from ..intent.metrics import pair_metrics
from ..options import Longitudinal
from ..world import demos as world_demos
from .results import IntentEvaluation

POOL_PER_MANEUVER = 10
PAPER_STEPS = 25
PAPER_TESTS = {"left_turn": 1000, "lane_change": 100}
K_SAMPLES = 6
END_SAMPLES = 16


# --- held-out world rollouts -------------------------------------------------------------------


def heldout_tracks(cfg: ScenarioConfig, seed: int, per_maneuver: int, extra_steps: int, scene: bool = False):
    """Demonstrations of ``generate_demonstrations(cfg, seed, per_maneuver)``, continued
    (:func:`jaxrisk.world.demos.demonstration_rollouts`).

    Returns (tracks (N, w - 1 + T + extra_steps, 2) float32: the w - 1 history points before
    t = 0, then the demonstration's rollout not truncated at its end; lengths (N,);
    maneuver (N,)), with ``scene`` also the other vehicles' tracks (a
    :class:`jaxrisk.world.demos.SceneTracks` laid out like the tracks).
    """
    demos, tracks, *others = world_demos.demonstration_rollouts(cfg, seed, per_maneuver, extra_steps, scene=scene)
    return (tracks, demos.lengths, demos.maneuver, *others)


@functools.partial(jax.jit, static_argnames=("num_steps", "scheme", "horizon", "max_branches",
                                             "k_samples", "cov_mode"))
def run_tracks(model: flt.IntentModel, tracks, key, num_steps: int, scheme: str, horizon: int,
               eps: float, max_branches: int, k_samples: int, cov_mode: str = "displacement", scene=None):
    """Filter and predict along tracks (N, T, 2); step j sees window tracks[j:j+w] and the
    future tracks[j+w:j+w+h] (T >= num_steps + w - 1 + h), and with ``scene`` (a SceneTracks,
    positions (N, T, K, 2)) the other vehicles' last two points (the ``traffic`` model). All
    outputs have leading (N, J): maneuver_probs (M,), fallback (), err_mean (h,), err_samples
    (k, h), nll (h,), err_cv (h,), err_cv_smoothed (h,).
    """
    w = model.window.window

    def track(traj, key, others, valid):
        def body(log_prior, j):
            window = jax.lax.dynamic_slice_in_dim(traj, j, w)
            future = jax.lax.dynamic_slice_in_dim(traj, j + w, horizon)
            res = flt.filter_step(model, log_prior, window, scheme)
            traffic = None if others is None else longitudinal.traffic_from_windows(
                model.lib, jnp.swapaxes(jax.lax.dynamic_slice_in_dim(others, j + w - 2, 2), 0, 1), valid)
            fut = pr.future_tables(model, horizon, cov_mode)
            pred = pr.predict_branches(model, res.log_post, window, horizon, eps, max_branches, traffic).dense(fut)
            metrics = pair_metrics(pred, window, future, jax.random.fold_in(key, j), k_samples)
            return res.log_post, (flt.maneuver_probabilities(res.log_post), res.fallback,
                                  *metrics)

        return jax.lax.scan(body, flt.uniform_log_prior(model.lib), jnp.arange(num_steps))[1]

    keys = jax.random.split(key, tracks.shape[0])
    dtype = model.lib.mean.dtype
    others, valid = (None, None) if scene is None else (jnp.asarray(scene.positions, dtype), scene.valid)
    return jax.vmap(track)(jnp.asarray(tracks, dtype), keys, others, valid)


# --- protocols ---------------------------------------------------------------------------------


def paper_protocol(cfg: ScenarioConfig, model: flt.IntentModel, key, tests: int,
                   cov_mode: str = "displacement"):
    lib = model.lib
    w, h = cfg.intent.window, horizon_periods(cfg)
    num_m = lib.num_maneuvers
    k_pool, k_man, k_pick, k_run = jax.random.split(key, 4)
    pool = jnp.stack([tubes.sample_tube_trajectories(jax.random.fold_in(k_pool, m), lib, m,
                                                     POOL_PER_MANEUVER) for m in range(num_m)])
    if num_m == 2:
        k_p, k_m = jax.random.split(k_man)
        p = jax.random.uniform(k_p, (tests,))
        truth = (jax.random.uniform(k_m, (tests,)) >= p).astype(jnp.int32)
    else:
        truth = jax.random.randint(k_man, (tests,), 0, num_m)
    pick = jax.random.randint(k_pick, (tests,), 0, POOL_PER_MANEUVER)
    trajs = pool[truth, pick]                                              # (tests, L, 2)
    num_steps = PAPER_STEPS - (w - 1)
    need = num_steps + w - 1 + h
    trajs = jnp.pad(trajs, ((0, 0), (0, max(0, need - trajs.shape[1])), (0, 0)), mode="edge")
    probs, _, err_mean, err_samples, *_ = run_tracks(
        model, trajs, k_run, num_steps=num_steps, scheme=cfg.intent.scheme, horizon=h,
        eps=cfg.intent.epsilon, max_branches=cfg.intent.max_branches, k_samples=END_SAMPLES,
        cov_mode=cov_mode)
    truth = np.asarray(truth)
    length = np.asarray(lib.length)[truth]                                 # (tests,)
    k = np.arange(num_steps)[None, :] + w - 1                              # clock of step j
    pair = k < np.minimum(PAPER_STEPS, length - 1)[:, None]
    ahead = np.minimum(length[:, None] - 1 - k, h)                         # steps to the end
    idx = np.clip(ahead - 1, 0, h - 1)
    end_mean = np.take_along_axis(np.asarray(err_mean), idx[..., None], -1)[..., 0]
    end_samples = np.take_along_axis(np.asarray(err_samples), idx[..., None, None], -1)[..., 0]
    correct = np.asarray(probs).argmax(-1) == truth[:, None]
    return {"accuracy": float(correct[pair].mean()),
            "end_displacement_error_m": float(end_samples.mean(-1)[pair].mean()),
            "end_displacement_error_mean_m": float(end_mean[pair].mean()),
            "tests": int(tests), "pairs": int(pair.sum())}


def heldout_protocol(cfg: ScenarioConfig, model: flt.IntentModel, key, tracks, lengths,
                     maneuver, cov_mode: str = "displacement", schemes=flt.SCHEMES, scene=None):
    """``scene``: the other vehicles' tracks (a SceneTracks), read by the ``traffic`` model only."""
    h, dt = horizon_periods(cfg), cfg.world.control_period_s
    scene = scene if pr.reads_traffic(model) else None
    num_steps = int(lengths.max())
    out = {}
    for scheme in schemes:
        probs, fallback, err_mean, err_samples, nll, err_cv, err_cv_s = (np.asarray(x) for x in run_tracks(
            model, tracks, key, num_steps=num_steps, scheme=scheme, horizon=h,
            eps=cfg.intent.epsilon, max_branches=cfg.intent.max_branches, k_samples=K_SAMPLES,
            cov_mode=cov_mode, scene=scene))
        pair = np.arange(num_steps)[None, :] < lengths[:, None]
        correct = probs.argmax(-1) == maneuver[:, None]
        onehot = np.eye(probs.shape[-1])[maneuver][:, None, :]
        by_time = [[round(j * dt, 6), float(correct[pair[:, j], j].mean())]
                   for j in range(num_steps) if pair[:, j].sum() >= 0.5 * len(lengths)]
        out[scheme] = {
            "accuracy": float(correct[pair].mean()),
            "accuracy_by_time": by_time,
            "ade_m": float(err_mean.mean(-1)[pair].mean()),
            "fde_m": float(err_mean[..., -1][pair].mean()),
            "min_ade_m": float(err_samples.mean(-1).min(-1)[pair].mean()),
            "min_fde_m": float(err_samples[..., -1].min(-1)[pair].mean()),
            "nll": float(nll.mean(-1)[pair].mean()),
            "brier": float(((probs - onehot) ** 2).sum(-1)[pair].mean()),
            "cv_ade_m": float(err_cv.mean(-1)[pair].mean()),
            "cv_fde_m": float(err_cv[..., -1][pair].mean()),
            "cv_smoothed_ade_m": float(err_cv_s.mean(-1)[pair].mean()),
            "cv_smoothed_fde_m": float(err_cv_s[..., -1][pair].mean()),
            "fallbacks": int(fallback[pair].sum()),
            "tests": int(len(lengths)), "pairs": int(pair.sum())}
        out[scheme]["cv_best_fde_m"] = min(out[scheme]["cv_fde_m"], out[scheme]["cv_smoothed_fde_m"])
        by_m = lambda x: {name: float(x[pair & (maneuver == m)[:, None]].mean())
                          for m, name in enumerate(model.lib.names) if (maneuver == m).any()}
        out[scheme]["fde_by_maneuver"] = by_m(err_mean[..., -1])
        out[scheme]["nll_by_maneuver"] = by_m(nll.mean(-1))
    return out


def evaluate(cfg: ScenarioConfig, successors=None, short_rule: str = "extrapolate",
             cov_source: str | None = None, seed: int = 0,
             lib: tubes.TubeLibrary | None = None, source: str = "demonstrations",
             paper_tests: int | None = None) -> IntentEvaluation:
    """The ``intent.json`` payload for one scenario (module docstring).

    successors: None (``cfg.intent.successors``) or anything :func:`make_transitions` takes;
    short_rule, cov_source: the likelihood's options (:mod:`jaxrisk.intent.likelihood`; cov_source
    None: ``intent.likelihood_cov``). Predictions use the displacement covariance (:func:`jaxrisk.intent.predict.predict`).
    lib: evaluate this library (e.g. ``jaxrisk fit --tracks``) instead of fitting the config's
    demonstrations; source names where it came from in ``settings``. paper_tests: the paper
    protocol's number of tests (default ``PAPER_TESTS``, the paper's).
    """
    t0 = time.perf_counter()
    e, i = cfg.experiment, cfg.intent
    cov_source = str(i.likelihood_cov) if cov_source is None else cov_source
    if lib is None:
        lib = fit_library(cfg, world_demos.generate_demonstrations(cfg, e.demo_seed, e.demos_per_maneuver))
    succ = list(i.successors) if successors is None else successors
    # library_intent_model: a refined library's temperature (and switch probability) apply.
    # Every number below is the configured along-road model's (intent.longitudinal); the held-out
    # protocol also scores the others that apply (``longitudinal``).
    start_frame = tuple(lib.cruise_axis) == tubes.START_FRAME
    speed_fit = cfg.simulated and not start_frame
    if Longitudinal(i.longitudinal).speed_model and not speed_fit:
        raise ValueError(f"intent.longitudinal = {str(i.longitudinal)!r}: jaxrisk intent scores it on a simulated "
                         "world in the cruise frame; score recorded tracks with jaxrisk evaluate --train-tracks/--split")
    # The along-road models that apply to this library: name -> (speed, pace) of the model.
    along = {"tube": (None, None)}
    if speed_fit:
        train = speed_training_windows(cfg)
        along["observed_speed"] = (fit_speed_model(lib, *train), None)
        along["fitted_linear"] = (fit_speed_model(lib, *train, fit_gain=True), None)
        if cfg.kind == "lane_change":
            along["traffic"] = (fit_traffic(cfg, lib), None)
    # A refined library's along-road model (jaxrisk refine) is the configured one's.
    carried = carried_speed(cfg, lib) if speed_fit else None
    if carried is not None:
        along[str(i.longitudinal)] = (carried, None)
    if start_frame:
        along["observed_pace"] = (None, pace_model(lib, i.window))
    model = flt.library_intent_model(lib, i.window, succ, i.switch_prob, short_rule, cov_source)
    with_along = lambda name: model.replace(speed=along[name][0], pace=along[name][1])
    model = with_along(i.longitudinal)
    key = jax.random.PRNGKey(seed)
    h = horizon_periods(cfg)
    tracks, lengths, maneuver, *scene = heldout_tracks(cfg, e.heldout_seed, e.demos_per_maneuver, h,
                                                       scene="traffic" in along)
    scene = scene[0] if scene else None
    # The paper's scripts score eq. 5 with the per-clock Sigma[M][i] and predict with
    # Sigma[M][i+t]; its test trajectories are independent per-clock draws, which that
    # likelihood models exactly. Our default (displacement covariances) is reported beside.
    tests = PAPER_TESTS.get(cfg.name, 1000) if paper_tests is None else paper_tests
    # Its trajectories are independent per-clock draws, with no velocity to observe: it scores the
    # tubes' own along-road motion, and the observed-speed model's end error is reported beside.
    paper_model = flt.library_intent_model(lib, i.window, succ, i.switch_prob, short_rule, "marginal")
    paper = paper_protocol(cfg, paper_model, jax.random.fold_in(key, 0), tests, "marginal")
    paper["likelihood_cov"] = paper["prediction_cov"] = "marginal"
    paper["default_model"] = paper_protocol(cfg, model.replace(speed=None, pace=None), jax.random.fold_in(key, 0), tests)
    if speed_fit:
        paper["observed_speed_end_displacement_error_m"] = paper_protocol(
            cfg, paper_model.replace(speed=along["observed_speed"][0]), jax.random.fold_in(key, 0), tests,
            "marginal")["end_displacement_error_m"]
    schemes = heldout_protocol(cfg, model, jax.random.fold_in(key, 1), tracks, lengths, maneuver, scene=scene)
    heldout = dict(schemes[i.scheme])
    heldout["scheme_comparison"] = {
        s: {k: schemes[s][k] for k in ("accuracy", "ade_m", "fde_m", "nll", "brier")}
        for s in flt.SCHEMES}
    if len(along) > 1 and cfg.simulated:
        scored = {name: schemes[i.scheme] if name == i.longitudinal else heldout_protocol(
            cfg, with_along(name), jax.random.fold_in(key, 1), tracks, lengths, maneuver, schemes=(i.scheme,),
            scene=scene)[i.scheme]
            for name in along}
        keep = ("accuracy", "brier", "ade_m", "fde_m", "min_fde_m", "nll", "cv_best_fde_m", "fde_by_maneuver",
                "nll_by_maneuver")
        heldout["longitudinal"] = {name: {k: scored[name][k] for k in keep} for name in along}
    heldout["fde_reduction_vs_cv"] = 1.0 - heldout["fde_m"] / heldout["cv_fde_m"]
    heldout["fde_reduction_vs_best_cv"] = 1.0 - heldout["fde_m"] / heldout["cv_best_fde_m"]
    return IntentEvaluation(
        scenario=cfg.name,
        paper_protocol=paper,
        heldout_protocol=heldout,
        settings={
            "library": source, "maneuvers": list(lib.names), "tube_lengths": np.asarray(lib.length).tolist(),
            "demos_per_maneuver": e.demos_per_maneuver, "demo_seed": e.demo_seed,
            "heldout_seed": e.heldout_seed, "window": i.window, "horizon_steps": h,
            "control_period_s": cfg.world.control_period_s, "epsilon": i.epsilon,
            "max_branches": i.max_branches, "scheme": i.scheme, "reference": i.reference,
            "cov_floor_m2": i.cov_floor_m2,
            "switch_prob": i.switch_prob if lib.switch_prob is None else lib.switch_prob,
            "temperature": lib.temperature,
            "successors": [lib.names[s] if s >= 0 else "hold"
                           for s in np.asarray(model.trans.successor).tolist()],
            "short_rule": short_rule, "likelihood_cov": cov_source, "longitudinal": str(i.longitudinal),
            "longitudinal_refined": carried is not None,
            "prediction_cov": "displacement", "seed": seed,
            "paper_pool_per_maneuver": POOL_PER_MANEUVER, "paper_steps": PAPER_STEPS,
            "paper_end_samples": END_SAMPLES, "k_samples": K_SAMPLES,
            "wall_s": round(time.perf_counter() - t0, 2)},
    )


def summary_line(result: IntentEvaluation) -> str:
    p, hd = result.paper_protocol, result.heldout_protocol
    return (f"{result.scenario}: paper protocol accuracy {p['accuracy']:.4f}, end error "
            f"{p['end_displacement_error_m']:.2f} m; held-out accuracy {hd['accuracy']:.4f}, "
            f"FDE {hd['fde_m']:.2f} m (CV {hd['cv_fde_m']:.2f} m)")
