"""Flow tubes on real recordings: the GPS lane-change data, before and after refinement.

Protocol (``real_eval``; writes ``real_eval.json``):

- Fit. Tubes (Alg. 1, medoid DTW reference, ``cov_floor`` 0.01 m^2) on the 13-point
  windows (t_lc - 6 s .. t_lc + 6 s, 1 Hz) of trips 1-2, all four receivers, in the road
  frame: keep_lane / change_left / change_right. The windows' y is the lateral position,
  not start-relative; the fitter makes every tube start-relative, and the recognizer
  shifts each observation window onto the tube, so only shapes are compared.
- Recognizer. w = 4 points (3 s of motion: at 1 Hz a lane change's lateral move spans
  4-6 samples, so a longer window would mostly see either the lead-in or the settling, and
  every extra point multiplies the over-confidence of eq. 5's independence assumption);
  scheme "window", successors keep_lane after every maneuver, horizon h = 4 s (4 steps).
- Test. Trip 3, per receiver, windows cut with ``before_s = 6 + (w - 1)`` and
  ``after_s = 6 + h``, so that at every time t - t_lc = -6 .. +6 s the recognizer sees a
  full w-point history and the whole h-step future is recorded (keep_lane windows are tiles
  of the same length, evaluated at the same 13 positions). Metrics per window: maneuver
  accuracy, maneuver NLL, Brier score, future NLL, ADE/FDE (definitions of
  :mod:`jaxrisk.intent.metrics`); accuracy against t - t_lc for the lane-change windows;
  detection latency per lane change = the first t - t_lc from which the true maneuver
  stays the most likely through t_lc + 3 s (undetected when it is not most likely then).
  Not through +6 s: the lateral move is over by then, the window sees lane keeping, and a
  recognizer that (rightly) says so would count as never detecting. Read the latency next
  to the keep_lane accuracy: a recognizer that calls every window a lane change has
  latency -6 s.
- Along-road model. ``observed_speed``: the fitted tubes with the observed-speed along-road
  model (:mod:`jaxrisk.intent.longitudinal`, its spread fitted on every training window);
  ``fitted_linear``: the same plus its linear gain, fitted on those windows;
  ``fitted_linear_refined``: the tubes and that model refined together (below), starting from
  the model fitted on the refinement's training windows.
- Baselines. Constant velocity (last two points) for ADE/FDE; a lateral-speed threshold
  classifier: v = (y_newest - y_oldest) / ((w - 1) * 1 s), change_left when v > theta,
  change_right when v < -theta, else keep_lane, with theta maximising balanced accuracy
  (mean per-maneuver recall) on the training windows (trips 1-2, every position); its
  one-hot probabilities give its Brier score (it has no NLL).
- Refinement. :func:`jaxrisk.intent.refine.refine` on windows of trips 1-2, split into
  training and validation by GPS window group (trip, 30 s block of the recording clock),
  so the four receivers' copies of one lane change never straddle the split; then the same
  trip-3 metrics for the refined recognizer.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..data import gps_lane_changes as gl
from ..intent import metrics as mt
from ..intent import refine as rf
from ..intent import windows as wn
from ..intent.filter import make_intent_model
from ..intent.longitudinal import fit_speed_model
from ..intent.tubes import build_library_from

DATA_ROOT = gl.DATA_ROOT
WINDOW = 4
HORIZON = 4
TAU_S = 6
DETECT_UNTIL_S = 3
BEFORE_S = AFTER_S = 6.0
CONTROL_PERIOD = 1.0
COV_FLOOR = 0.01
SUCCESSORS = ("keep_lane", "keep_lane", "keep_lane")
GROUP_S = 30.0
REFINE = dict(steps=1000, lr=0.05, patience=5, batch_size=256, eval_every=20)
REFINE_QUICK = dict(steps=20, lr=0.02, patience=2, batch_size=64, eval_every=10)


def data_available(root=DATA_ROOT) -> bool:
    root = Path(root)
    return (root / "gps").is_dir() and (root / "lane change annotations").is_dir()


def lateral_speed(obs, control_period: float):
    """(N,) lateral speed (m/s) over each window obs (N, w, 2) sampled every
    ``control_period`` seconds (road frame: y is the lateral position)."""
    if not control_period > 0:
        raise ValueError(f"control_period must be > 0, got {control_period}")
    obs = jnp.asarray(obs)
    return (obs[:, -1, 1] - obs[:, 0, 1]) / ((obs.shape[1] - 1) * control_period)


def threshold_classify(speed, theta, keep: int = gl.KEEP, left: int = gl.LEFT,
                       right: int = gl.RIGHT):
    """Maneuver indices (N,) from lateral speeds (N,): ``left`` above theta, ``right`` below
    -theta, else ``keep``."""
    return jnp.where(speed > theta, left, jnp.where(speed < -theta, right, keep))


def fit_threshold(speed, label, candidates: int = 200, keep: int = gl.KEEP,
                  left: int = gl.LEFT, right: int = gl.RIGHT) -> float:
    """The theta among ``candidates`` quantiles of |speed| with the highest balanced accuracy
    (mean recall over the maneuvers present in ``label``; the smallest theta on ties).

    Balanced, not plain, accuracy: on data that are mostly lane keeping, plain accuracy is
    maximised by a threshold no window reaches ("never a lane change")."""
    speed = jnp.asarray(speed)
    label = jnp.asarray(label)
    thetas = jnp.quantile(jnp.abs(speed), jnp.linspace(0.0, 1.0, candidates))
    pred = threshold_classify(speed[None, :], thetas[:, None], keep, left, right)
    classes = [c for c in (keep, left, right) if bool(jnp.any(label == c))]
    recall = [jnp.sum((pred == c) & (label == c)[None], axis=1) / jnp.sum(label == c)
              for c in classes]
    score = jnp.mean(jnp.stack(recall), axis=0)
    return float(thetas[int(jnp.argmax(score))])


def _groups(meta: gl.WindowMeta) -> np.ndarray:
    block = np.floor(meta.t_start / GROUP_S).astype(np.int64)
    return meta.trip.astype(np.int64) * 1_000_000 + block


def _latency(correct: np.ndarray) -> np.ndarray:
    """Per row of correct (E, T) over tau = -TAU_S, -TAU_S + 1, ...: the first tau from which
    every later entry is True; NaN when the last one is False."""
    suffix = np.flip(np.cumprod(np.flip(correct, 1), axis=1), 1).astype(bool)
    first = np.argmax(suffix, axis=1)
    return np.where(suffix[:, -1], first - TAU_S, np.nan).astype(np.float64)


def _time_metrics(pred: np.ndarray, windows: wn.Windows, tau: np.ndarray, select: np.ndarray):
    """Accuracy against tau and detection latency of lane-change windows in ``select``."""
    change = select & (windows.label != gl.KEEP)
    correct = pred == windows.label
    taus = np.arange(-TAU_S, TAU_S + 1)
    by_tau = [float(correct[change & (tau == t)].mean()) if (change & (tau == t)).any()
              else None for t in taus]
    demos = np.unique(windows.demo[change])
    table = np.zeros((demos.size, taus.size), bool)
    for row, d in enumerate(demos):
        rows = np.flatnonzero(change & (windows.demo == d))
        table[row, tau[rows] + TAU_S] = correct[rows]
    lat = _latency(table[:, : DETECT_UNTIL_S + TAU_S + 1])
    found = np.isfinite(lat)
    keep = select & (windows.label == gl.KEEP)
    return {"lane_change_accuracy_by_tau": by_tau,
            "keep_lane_accuracy": float(correct[keep].mean()) if keep.any() else None,
            "lane_changes": int(demos.size),
            "detected": float(found.mean()) if demos.size else None,
            "latency_median_s": float(np.median(lat[found])) if found.any() else None,
            "latency_mean_s": float(np.mean(lat[found])) if found.any() else None}


def _blocks(windows, tau, receiver, summarize, pred) -> dict:
    """Metrics pooled ("all") and per receiver."""
    subsets = {"all": np.ones(len(windows.label), bool)}
    subsets.update({r: receiver == i for i, r in enumerate(gl.RECEIVERS)})
    out = {}
    for name, sel in subsets.items():
        if sel.any():
            out[name] = {**summarize(sel), **_time_metrics(pred, windows, tau, sel)}
    return out


def real_eval(root=DATA_ROOT, *, window: int = WINDOW, horizon: int = HORIZON,
              quick: bool = False, seed: int = 0, val_fraction: float = 0.2) -> dict:
    """The real_eval.json payload (module docstring). ``quick``: a third of the training
    windows and a short refinement, for smoke runs."""
    train_set = gl.load_windows(root, gl.TRAIN_TRIPS, before_s=BEFORE_S, after_s=AFTER_S,
                                control_period=CONTROL_PERIOD)
    demos, meta = train_set.demos, train_set.meta
    if quick:
        keep = np.arange(len(demos.lengths))[::3]
        demos, meta = demos.subset(keep), gl.WindowMeta(*(np.asarray(f)[keep] for f in meta))
    # Road frame, x along the road: tubes in the cruise frame (jaxrisk.intent.tubes), as the
    # synthetic lane change; highway speeds differ by metres per second between drivers.
    lib = build_library_from(demos, cov_floor=COV_FLOOR, cruise_axis=(1.0, 0.0))
    test_set = gl.load_windows(root, (gl.TEST_TRIP,), before_s=TAU_S + window - 1.0,
                               after_s=TAU_S + float(horizon), control_period=CONTROL_PERIOD)
    test = wn.make_windows(test_set.demos, window, horizon, 1)
    event = test_set.meta.t_event_index[test.demo]
    n_test = test_set.demos.lengths[test.demo]
    tau = np.where(event >= 0, test.end - event, test.end - (window - 1) - TAU_S)
    usable = (np.abs(tau) <= TAU_S) & (test.end + horizon <= n_test - 1)
    test = test.take(np.flatnonzero(usable))
    tau = tau[usable]
    receiver = test_set.meta.receiver[test.demo]

    train_idx, val_idx = wn.split_groups(_groups(meta), val_fraction, seed)
    train = wn.make_windows(demos.subset(train_idx), window, horizon, 1)
    val = wn.make_windows(demos.subset(val_idx), window, horizon, 1)
    refined, report = rf.refine(lib, train, val, seed=seed, successors=list(SUCCESSORS),
                                **(REFINE_QUICK if quick else REFINE))
    every = wn.make_windows(demos, window, horizon, 1)
    before = make_intent_model(lib, window, successors=list(SUCCESSORS))
    fit = lambda w, gain: fit_speed_model(lib, w.obs, w.future, w.label, w.future_mask, fit_gain=gain)
    # The tubes and the fitted linear model refined together, from the model fitted on the training split.
    joint, joint_report = rf.refine(lib, train, val, seed=seed, successors=list(SUCCESSORS), speed=fit(train, True),
                                    **(REFINE_QUICK if quick else REFINE))
    models = {"before": before, "after": rf.refined_model(refined, report, window, list(SUCCESSORS)),
              "observed_speed": before.replace(speed=fit(every, False)),
              "fitted_linear": before.replace(speed=fit(every, True)),
              "fitted_linear_refined": rf.refined_model(joint, joint_report, window, list(SUCCESSORS))}
    result = {"models": {}}
    for name, model in models.items():
        out = mt.window_outcomes(model, test)
        mt.check_finite_outcomes(out, f"GPS {name}")
        pred = np.asarray(out.log_probs).argmax(1)
        result["models"][name] = _blocks(
            test, tau, receiver, lambda sel, out=out: mt.summarize_outcomes(out, test, sel), pred)
    cv = {k: {"ade_m": v["cv_ade_m"], "fde_m": v["cv_fde_m"]}
          for k, v in result["models"]["before"].items()}

    theta = fit_threshold(lateral_speed(every.obs, CONTROL_PERIOD), every.label)
    pred_thr = np.asarray(threshold_classify(lateral_speed(test.obs, CONTROL_PERIOD), theta))
    onehot = np.eye(lib.num_maneuvers)[pred_thr]
    result["models"]["threshold"] = _blocks(
        test, tau, receiver,
        lambda sel: mt.classification_summary(onehot[sel], test.label[sel]), pred_thr)
    result["models"]["constant_velocity"] = cv
    result.update(
        refine=report.summary(), refine_fitted_linear=joint_report.summary(), threshold_mps=theta,
        windows={"train_gps_windows": int(len(demos.lengths)),
                 "train": int(len(train.label)), "val": int(len(val.label)),
                 "test_gps_windows": {r: int((test_set.meta.receiver == i).sum())
                                      for i, r in enumerate(gl.RECEIVERS)},
                 "test": int(len(test.label)),
                 "test_skipped": len(test_set.skipped)},
        settings={"window": window, "horizon_steps": horizon,
                  "control_period_s": CONTROL_PERIOD, "tau_s": [-TAU_S, TAU_S],
                  "detect_until_s": DETECT_UNTIL_S,
                  "cov_floor_m2": COV_FLOOR, "successors": list(SUCCESSORS),
                  "tube_lengths": np.asarray(lib.length).tolist(), "quick": quick,
                  "seed": seed, "val_fraction": val_fraction, "group_s": GROUP_S,
                  "refine": REFINE_QUICK if quick else REFINE,
                  "refined_temperature": report.temperature})
    return result


def accuracy_curves(result: dict) -> dict:
    """Pooled lane-change accuracy against t - t_lc for before / after / threshold."""
    m = result["models"]
    return {"tau_s": list(range(-TAU_S, TAU_S + 1)),
            **{k: m[k]["all"]["lane_change_accuracy_by_tau"]
               for k in ("before", "after", "threshold")}}


def write_json(path, payload: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # allow_nan=False: a NaN metric must fail here, not turn into invalid JSON.
    path.write_text(json.dumps(payload, indent=2, allow_nan=False))


def format_result(result: dict) -> str:
    lines = [f"{'':18s}{'acc':>7s}{'Brier':>7s}{'m.NLL':>7s}{'f.NLL':>7s}{'ADE':>6s}{'FDE':>6s}"
             f"{'detect':>8s}{'lat.med':>8s}"]
    fmt = lambda d, k, spec: format(d[k], spec) if d.get(k) is not None else "-".rjust(
        int(spec.split(".")[0]))
    for name in ("before", "after", "observed_speed", "fitted_linear", "fitted_linear_refined", "threshold"):
        for rec, d in result["models"][name].items():
            lines.append(f"{name + ' ' + rec:18s}{fmt(d, 'accuracy', '7.3f')}"
                         f"{fmt(d, 'brier', '7.3f')}{fmt(d, 'maneuver_nll', '7.2f')}"
                         f"{fmt(d, 'nll', '7.2f')}{fmt(d, 'ade_m', '6.2f')}"
                         f"{fmt(d, 'fde_m', '6.2f')}{fmt(d, 'detected', '8.2f')}"
                         f"{fmt(d, 'latency_median_s', '8.1f')}")
    cv = result["models"]["constant_velocity"]["all"]
    lines.append(f"constant velocity: ADE {cv['ade_m']:.2f} m, FDE {cv['fde_m']:.2f} m; "
                 f"threshold {result['threshold_mps']:.3f} m/s")
    return "\n".join(lines)
