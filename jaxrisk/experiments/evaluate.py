"""Score a tube library on recorded test tracks: ``jaxrisk evaluate`` (``eval.json``,
``eval.md``, ``eval.png``).

Protocol (every setting from the config; nothing from function defaults):

- Windows. Every labelled test track is cut into (observed window, true maneuver, true
  future) triples (:func:`jaxrisk.intent.windows.make_windows`): window w =
  ``intent.window`` points, horizon h = ``intent.horizon_s / world.control_period_s``
  steps, one window every ``recorded.stride`` control periods, from the first full window
  of the track to its last point. Unlabelled tracks are not scored (counted).
- Recognizer and predictor. The config's recognizer (``intent.scheme``, ``epsilon``,
  ``max_branches``, successors) on the library, with every parameter a refined library
  carries (temperature, switch probability).
- One set for the headline. Every metric at the top level of ``eval.json`` (accuracy,
  balanced accuracy, per-maneuver recall, confusion matrix, Brier, maneuver NLL, ADE, FDE,
  future NLL, and the same for the baselines) is over the **full-future windows**: those
  whose whole h-step future is recorded. Windows with a partial future are reported apart
  (``partial_horizon``: ADE over their recorded steps, error at their last recorded step),
  and classification over every window (``all_windows``) apart too.
- Time. Accuracy against the time of the window's newest point since the track's start,
  and against its time relative to the track's event: the annotated ``event_t`` of the CSV
  (a file with any annotation: tracks without one have no event), else (road frame, no
  annotation in the file) the detected lane-line crossing, the first time the lateral position
  passes the midpoint between its first and last value, for tracks whose lateral position
  moves at least ``recorded.event_min_lateral_m``. Bins of max(control period, 0.5 s);
  every window with an observed window counts (classification needs no future); bins with
  fewer than ``MIN_BIN`` windows are left out.
- Baselines. Constant velocity from the last two observed points (``cv``) and from the
  mean velocity over the whole window (``cv_smoothed``). A kinematic threshold classifier
  (maneuvers ``keep_lane``, ``change_left``, ``change_right`` in the road frame only): the
  lateral speed over the window, (y_newest - y_oldest) / ((w - 1) control period),
  ``change_left`` above theta, ``change_right`` below -theta, else ``keep_lane``; theta
  maximises balanced accuracy on the windows of the *training* tracks among
  ``recorded.threshold_candidates`` quantiles of |speed|. Without training tracks it is
  not fitted (reported as such).

ADE: mean over the h steps of the distance of the probability-weighted mixture mean from
the true position, then over windows; FDE: the same at step h; NLL: -log p(true position)
under the mixture per position (nats), as in :mod:`jaxrisk.intent.metrics`.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from ..config import ScenarioConfig
from ..data.tracks import TrackSet
from ..intent import metrics as mt
from ..intent.from_config import (carried_speed, check_tracks_frame, fit_speed_windows, intent_model,
                                  with_track_traffic)
from ..intent.longitudinal import SpeedModel
from ..intent.perception import horizon_periods
from ..intent.tubes import TubeLibrary
from ..intent.windows import Windows, make_windows
from ..options import Longitudinal, TrackFrame
from . import real_eval

EVAL_CHUNK = 2048
"""Windows per compiled call of the recognizer (the last chunk is padded)."""
MIN_BIN = 5
LANE_NAMES = ("keep_lane", "change_left", "change_right")
REQUIRED_KEYS = ("accuracy", "balanced_accuracy", "ade_m", "fde_m", "cv_fde_m",
                 "threshold_balanced_accuracy", "windows")


def _bar(total: int, desc: str, progress: bool | None):
    from tqdm import tqdm

    disable = (not sys.stderr.isatty()) if progress is None else not progress
    return tqdm(total=total, desc=desc, unit="window", disable=disable, dynamic_ncols=True,
                leave=False)


def recognizer_outcomes(cfg: ScenarioConfig, lib: TubeLibrary, windows: Windows,
                        progress: bool | None = None, speed: SpeedModel | None = None) -> mt.Outcomes:
    """:func:`jaxrisk.intent.metrics.window_outcomes` of the config's recognizer on every
    window, EVAL_CHUNK windows per call, with a progress bar; ``speed``: the observed-speed
    model (``intent.longitudinal = "observed_speed"`` or ``"fitted_linear"``)."""
    i = cfg.intent
    model = intent_model(cfg, lib, speed=speed)
    n = len(windows.label)
    parts = []
    with _bar(n, "evaluate", progress) as bar:
        for start in range(0, n, EVAL_CHUNK):
            idx = np.arange(start, min(start + EVAL_CHUNK, n))
            k = idx.size
            if n > EVAL_CHUNK and k < EVAL_CHUNK:
                idx = np.concatenate([idx, np.full(EVAL_CHUNK - k, idx[-1])])
            out = mt.window_outcomes(model, windows.take(idx), scheme=i.scheme, eps=i.epsilon,
                                     max_branches=i.max_branches)
            parts.append(jax.tree.map(lambda x: np.asarray(x)[:k], out))
            bar.update(k)
    out = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    mt.check_finite_outcomes(out, "evaluate")
    return out


def smoothed_cv_errors(windows: Windows) -> np.ndarray:
    """(N, h) distances of the constant-velocity prediction at the window's mean velocity,
    (newest - oldest) / (w - 1) per step, from the true future."""
    steps = np.arange(1, windows.horizon + 1)[:, None]
    pred = mt.constant_velocity(np.asarray(windows.obs, np.float64), steps, smoothed=True)
    return np.linalg.norm(pred - np.asarray(windows.future, np.float64), axis=-1)


def detect_events(demos, info, min_lateral_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(event_s (N,) seconds since each track's start, NaN for none; source (N,) str:
    "annotated", "detected" or ""): the CSV's event_t, else in the road frame the lane-line
    crossing of the module docstring."""
    event = np.asarray(info.event_s, np.float64).copy()
    source = np.where(np.isfinite(event), "annotated", "").astype(object)
    if demos.frame != TrackFrame.ROAD or np.isfinite(event).any():
        # Annotations, where a file has them, are authoritative: a track without one has
        # no event (e.g. lane keeping whose map-matched offset drifts).
        return event, source
    dt = demos.control_period
    for n in np.flatnonzero(~np.isfinite(event)):
        y = np.asarray(demos.positions[n, : demos.lengths[n], 1], np.float64)
        if len(y) < 2 or abs(y[-1] - y[0]) < min_lateral_m:
            continue
        mid = 0.5 * (y[0] + y[-1])
        side = np.sign(y - mid) * np.sign(y[-1] - y[0])          # -1 before, +1 after
        k = int(np.argmax(side >= 0))
        if k == 0:
            continue
        frac = (mid - y[k - 1]) / (y[k] - y[k - 1]) if y[k] != y[k - 1] else 0.0
        event[n] = (k - 1 + frac) * dt
        source[n] = "detected"
    return event, source


def _curve(times: np.ndarray, correct: dict, bin_s: float) -> dict:
    """Accuracy per time bin (centre = multiple of bin_s) for each entry of ``correct``."""
    ok = np.isfinite(times)
    if not ok.any():
        return {"t_s": [], "windows": [], **{k: [] for k in correct}}
    key = np.round(times[ok] / bin_s).astype(np.int64)
    bins, counts = np.unique(key, return_counts=True)
    bins = bins[counts >= MIN_BIN]
    out = {"t_s": [round(float(b * bin_s), 6) for b in bins],
           "windows": [int((key == b).sum()) for b in bins]}
    for name, c in correct.items():
        c = np.asarray(c)[ok]
        out[name] = [float(c[key == b].mean()) for b in bins]
    return out


def _classes(pred, label, names, probs=None, log_probs=None) -> dict:
    m = len(names)
    conf = mt.confusion_matrix(pred, label, m)
    out = {"accuracy": float(np.mean(pred == label)) if len(label) else None,
           "balanced_accuracy": mt.balanced_accuracy(pred, label, m) if len(label) else None,
           "recall": dict(zip(names, mt.recalls(pred, label, m))),
           "confusion": conf.tolist(), "windows": int(len(label))}
    if probs is not None and len(label):
        s = mt.classification_summary(probs, label, log_probs)
        out.update(brier=s["brier"], maneuver_nll=s.get("maneuver_nll"))
    return out


def _errors(err: np.ndarray, mask: np.ndarray, rows: np.ndarray) -> dict:
    """ADE/FDE of full-future rows, or (partial rows) ADE over recorded steps and the error
    at the last recorded step."""
    if rows.size == 0:
        return {"ade_m": None, "fde_m": None}
    e, m = err[rows], mask[rows]
    last = m.shape[1] - 1 - np.argmax(m[:, ::-1], axis=1)
    return {"ade_m": float((np.sum(e * m, 1) / m.sum(1)).mean()),
            "fde_m": float(e[np.arange(len(rows)), last].mean())}


def training_speed(cfg: ScenarioConfig, lib: TubeLibrary, train: TrackSet | None,
                   scene: TrackSet | None = None) -> SpeedModel | None:
    """With ``intent.longitudinal`` a speed model (:mod:`jaxrisk.intent.longitudinal`): the one a
    refined library carries, else the model fitted on the windows of the labelled training tracks
    (the ``traffic`` model with the other vehicles of ``scene``, default ``train``: the file they
    were read from); else None."""
    along = Longitudinal(cfg.intent.longitudinal)
    if not along.speed_model:
        return None
    carried = carried_speed(cfg, lib)
    if carried is not None:
        return carried
    if train is None:
        raise ValueError(f"intent.longitudinal = {str(along)!r} is fitted on the training tracks: "
                         "give --train-tracks or --split")
    win = training_windows(cfg, train, lib if along == Longitudinal.TRAFFIC else None, scene)
    return fit_speed_windows(cfg, lib, win)


def training_windows(cfg: ScenarioConfig, train: TrackSet, lib: TubeLibrary | None = None,
                     scene: TrackSet | None = None) -> Windows:
    """The windows of the labelled training tracks, cut as the test tracks are; with ``lib`` also
    the other vehicles of ``scene`` (default ``train``) around each (``Windows.traffic``)."""
    demos = train.demos.subset(np.flatnonzero(train.demos.maneuver >= 0))
    windows = make_windows(demos, cfg.intent.window, horizon_periods(cfg), cfg.recorded.stride)
    return windows if lib is None else with_track_traffic(lib, train if scene is None else scene, demos, windows)


def threshold_baseline(cfg: ScenarioConfig, train: TrackSet | None, names) -> dict:
    """The fitted lateral-speed threshold (module docstring), or why there is none."""
    if not all(n in names for n in LANE_NAMES):
        return {"fitted": False, "reason": f"needs maneuvers {list(LANE_NAMES)}, the config has "
                f"{list(names)}"}
    if train is None:
        return {"fitted": False, "reason": "no training tracks (give --train-tracks or --split)"}
    if train.demos.frame != TrackFrame.ROAD:
        return {"fitted": False, "reason": f"needs road-frame tracks, the training tracks are in "
                f"frame {train.demos.frame!r}"}
    win = training_windows(cfg, train)
    keep, left, right = (names.index(n) for n in LANE_NAMES)
    speed = real_eval.lateral_speed(win.obs, cfg.world.control_period_s)
    theta = real_eval.fit_threshold(speed, win.label, cfg.recorded.threshold_candidates,
                                    keep, left, right)
    pred = np.asarray(real_eval.threshold_classify(speed, theta, keep, left, right))
    return {"fitted": True, "theta_mps": theta, "train_windows": int(len(win.label)),
            "train_balanced_accuracy": mt.balanced_accuracy(pred, win.label, len(names)),
            "indices": (keep, left, right)}


def evaluate_tracks(cfg: ScenarioConfig, lib: TubeLibrary, test: TrackSet,
                    train: TrackSet | None = None, *, library: str = "",
                    split: dict | None = None, progress: bool | None = None,
                    scene: TrackSet | None = None, train_scene: TrackSet | None = None) -> dict:
    """The ``eval.json`` payload (module docstring) of ``lib`` on the ``test`` tracks;
    ``train`` (the training tracks, for the threshold baseline) may be None. ``scene``,
    ``train_scene``: the track files the test and training tracks were read from (default: the
    tracks themselves), whose other vehicles the ``traffic`` along-road model reads."""
    t0 = time.perf_counter()
    names = tuple(cfg.agents.maneuvers)
    if tuple(lib.names) != names:
        raise ValueError(f"library {library}: tubes of {list(lib.names)}, the config needs {list(names)}")
    if tuple(test.demos.maneuver_names) != names:
        raise ValueError(f"test tracks are of maneuvers {list(test.demos.maneuver_names)}, "
                         f"the config's are {list(names)}")
    check_tracks_frame(lib, test.demos, str(test.path), library)
    i, dt = cfg.intent, cfg.world.control_period_s
    w, h = i.window, horizon_periods(cfg)
    labelled = np.flatnonzero(test.demos.maneuver >= 0)
    if labelled.size == 0:
        raise ValueError(f"{test.path}: no labelled test track to score")
    demos = test.demos.subset(labelled)
    info = type(test.info)(*(np.asarray(f)[labelled] for f in test.info))
    windows = make_windows(demos, w, h, cfg.recorded.stride)
    if i.longitudinal == Longitudinal.TRAFFIC:
        windows = with_track_traffic(lib, test if scene is None else scene, demos, windows)
    out = recognizer_outcomes(cfg, lib, windows, progress, speed=training_speed(cfg, lib, train, train_scene))

    log_probs = np.asarray(out.log_probs, np.float64)
    probs = np.exp(log_probs)
    pred = probs.argmax(1)
    label = np.asarray(windows.label)
    mask = np.asarray(windows.future_mask)
    full = np.flatnonzero(mask.all(1))
    partial = np.flatnonzero(mask.any(1) & ~mask.all(1))
    err, nll, cv = (np.asarray(x, np.float64) for x in (out.err_mean, out.nll, out.err_cv))
    cv_s = smoothed_cv_errors(windows)

    base = threshold_baseline(cfg, train, names)
    pred_thr = None
    if base["fitted"]:
        keep, left, right = base.pop("indices")
        pred_thr = np.asarray(real_eval.threshold_classify(
            real_eval.lateral_speed(windows.obs, dt), base["theta_mps"], keep, left, right))

    if full.size == 0:
        raise ValueError(f"{test.path}: no window of the test tracks has its whole {h}-step "
                         f"future recorded (tracks need at least w + h = {w + h} points)")
    head = _classes(pred[full], label[full], names, probs[full], log_probs[full])
    result = {
        "set": f"full-future windows: the {len(full)} windows (of {len(label)}) whose whole "
               f"{h}-step ({h * dt:g} s) future is recorded",
        **head,
        "ade_m": float(err[full].mean()), "fde_m": float(err[full, -1].mean()),
        "nll": float(nll[full].mean()),
        "cv_ade_m": float(cv[full].mean()), "cv_fde_m": float(cv[full, -1].mean()),
        "cv_smoothed_ade_m": float(cv_s[full].mean()),
        "cv_smoothed_fde_m": float(cv_s[full, -1].mean()),
        "error_by_step_m": {"tubes": err[full].mean(0).tolist(), "cv": cv[full].mean(0).tolist(),
                            "cv_smoothed": cv_s[full].mean(0).tolist()},
        "threshold_accuracy": None, "threshold_balanced_accuracy": None,
    }
    result["fde_reduction_vs_cv"] = 1.0 - result["fde_m"] / result["cv_fde_m"] if result["cv_fde_m"] else None
    result["fde_by_maneuver"] = fde_by_maneuver(err[full, -1], cv[full, -1], cv_s[full, -1], label[full], names)
    if pred_thr is not None:
        thr = _classes(pred_thr[full], label[full], names)
        result.update(threshold_accuracy=thr["accuracy"],
                      threshold_balanced_accuracy=thr["balanced_accuracy"],
                      threshold_recall=thr["recall"], threshold_confusion=thr["confusion"])
    result["threshold"] = base

    result["all_windows"] = {"tubes": _classes(pred, label, names, probs, log_probs)}
    if pred_thr is not None:
        result["all_windows"]["threshold"] = _classes(pred_thr, label, names)
    result["partial_horizon"] = {
        "windows": int(len(partial)),
        "without_future": int((~mask.any(1)).sum()),
        "rule": "errors over each window's recorded future steps; fde_m at its last recorded step",
        "tubes": _errors(err, mask, partial), "cv": _errors(cv, mask, partial),
        "cv_smoothed": _errors(cv_s, mask, partial)}

    bin_s = max(dt, 0.5)
    correct = {"tubes": pred == label}
    if pred_thr is not None:
        correct["threshold"] = pred_thr == label
    t_since = windows.end * dt
    event_s, event_source = detect_events(demos, info, cfg.recorded.event_min_lateral_m)
    t_event = t_since - event_s[windows.demo]
    result["accuracy_by_time"] = {
        "since_start": _curve(t_since.astype(np.float64), correct, bin_s),
        "relative_to_event": _curve(t_event, correct, bin_s),
        "bin_s": bin_s, "min_windows_per_bin": MIN_BIN,
        "events": {"annotated": int((event_source == "annotated").sum()),
                   "detected": int((event_source == "detected").sum()),
                   "none": int((event_source == "").sum())},
        "note": "every window (classification needs no future); time of the window's newest point"}
    counts = np.bincount(demos.maneuver, minlength=len(names))
    result["data"] = {
        "test_tracks": str(test.path), "tracks": int(len(demos.lengths)),
        "unlabelled_tracks_skipped": int(len(test.demos.lengths) - labelled.size),
        "skipped_tracks": len(test.issues), "tracks_per_maneuver": dict(zip(names, counts.tolist())),
        "windows_per_maneuver": dict(zip(names, np.bincount(label, minlength=len(names)).tolist())),
        "frame": demos.frame, "split": split,
        "scene_axes": {k: v._asdict() for k, v in test.scene_axes.items()},
        "train_tracks": None if train is None else str(train.path),
        "train_track_count": None if train is None else int(len(train.demos.lengths))}
    result["settings"] = {
        "config": cfg.name, "kind": str(cfg.kind), "library": library, "library_source": lib.source,
        "library_frame": lib.frame, "library_travel_axis": list(lib.travel_axis),
        "maneuvers": list(names), "window": w, "horizon_steps": h, "control_period_s": dt,
        "stride": cfg.recorded.stride, "scheme": str(i.scheme), "epsilon": i.epsilon,
        "max_branches": i.max_branches, "successors": list(i.successors),
        "temperature": lib.temperature,
        "switch_prob": i.switch_prob if lib.switch_prob is None else lib.switch_prob,
        "tube_lengths": np.asarray(lib.length).tolist(),
        "wall_s": round(time.perf_counter() - t0, 2)}
    return result


def fde_by_maneuver(fde, cv_fde, cv_smoothed_fde, label, names) -> dict:
    """Mean end errors (m) per true maneuver of the scored windows: the predictor's, both
    constant-velocity baselines', and the predictor's over the stronger (lower) of the two
    (``ratio_to_best_cv``; None without windows). fde, cv_fde, cv_smoothed_fde, label: (N,)."""
    out = {}
    for m, name in enumerate(names):
        k = label == m
        if not k.any():
            out[name] = {"windows": 0, "fde_m": None, "cv_fde_m": None, "cv_smoothed_fde_m": None,
                         "ratio_to_best_cv": None}
            continue
        row = {"windows": int(k.sum()), "fde_m": float(fde[k].mean()), "cv_fde_m": float(cv_fde[k].mean()),
               "cv_smoothed_fde_m": float(cv_smoothed_fde[k].mean())}
        row["ratio_to_best_cv"] = row["fde_m"] / min(row["cv_fde_m"], row["cv_smoothed_fde_m"])
        out[name] = row
    return out


def _fmt(v, spec=".3f") -> str:
    return "-" if v is None else format(v, spec)


def markdown(result: dict) -> str:
    """eval.md: the headline table, the per-maneuver recall and end errors, and the
    partial-horizon errors."""
    r, d = result, result["data"]
    names = r["settings"]["maneuvers"]
    lines = [f"# Evaluation on {d['test_tracks']}", "",
             f"Library `{r['settings']['library']}` (fitted on {r['settings']['library_source'] or '?'}), "
             f"config `{r['settings']['config']}`; {d['tracks']} labelled test tracks. Set: {r['set']}.",
             "", "| predictor | accuracy | balanced accuracy | Brier | ADE m | FDE m | NLL |",
             "|---|---|---|---|---|---|---|",
             f"| tubes | {_fmt(r['accuracy'])} | {_fmt(r['balanced_accuracy'])} | {_fmt(r['brier'])} | "
             f"{_fmt(r['ade_m'], '.2f')} | {_fmt(r['fde_m'], '.2f')} | {_fmt(r['nll'], '.2f')} |",
             f"| constant velocity (last two points) | - | - | - | {_fmt(r['cv_ade_m'], '.2f')} | "
             f"{_fmt(r['cv_fde_m'], '.2f')} | - |",
             f"| constant velocity (window mean) | - | - | - | {_fmt(r['cv_smoothed_ade_m'], '.2f')} | "
             f"{_fmt(r['cv_smoothed_fde_m'], '.2f')} | - |",
             f"| lateral-speed threshold | {_fmt(r['threshold_accuracy'])} | "
             f"{_fmt(r['threshold_balanced_accuracy'])} | - | - | - | - |", ""]
    lines += ["| recall | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
              "| tubes | " + " | ".join(_fmt(r["recall"][n]) for n in names) + " |"]
    if r.get("threshold_recall"):
        lines.append("| threshold | " + " | ".join(_fmt(r["threshold_recall"][n]) for n in names) + " |")
    lines += ["", "| true maneuver | windows | FDE m | CV FDE m (last two points / window mean) | FDE / stronger CV |",
              "|---|---|---|---|---|"]
    for name, row in r["fde_by_maneuver"].items():
        lines.append(f"| {name} | {row['windows']} | {_fmt(row['fde_m'], '.2f')} | {_fmt(row['cv_fde_m'], '.2f')} / "
                     f"{_fmt(row['cv_smoothed_fde_m'], '.2f')} | {_fmt(row['ratio_to_best_cv'], '.2f')} |")
    p = r["partial_horizon"]
    lines += ["", f"Partial-horizon windows (apart): {p['windows']}; tubes ADE "
              f"{_fmt(p['tubes']['ade_m'], '.2f')} m, error at the last recorded step "
              f"{_fmt(p['tubes']['fde_m'], '.2f')} m; constant velocity "
              f"{_fmt(p['cv']['ade_m'], '.2f')} / {_fmt(p['cv']['fde_m'], '.2f')} m.",
              f"All {r['all_windows']['tubes']['windows']} windows: accuracy "
              f"{_fmt(r['all_windows']['tubes']['accuracy'])}, balanced accuracy "
              f"{_fmt(r['all_windows']['tubes']['balanced_accuracy'])}.",
              "Threshold baseline: " + (f"theta {r['threshold']['theta_mps']:.3f} m/s fitted on "
                                         f"{r['threshold']['train_windows']} training windows"
                                         if r["threshold"]["fitted"] else r["threshold"]["reason"]) + "."]
    return "\n".join(lines) + "\n"


def write_evaluation(result: dict, out_dir, figure: str | Path | None = None) -> dict:
    """Write ``out_dir/eval.json``, ``eval.md`` and the figure (``out_dir/eval.png``, or
    ``figure``); returns the paths."""
    from .figures import plot_evaluation

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "eval.json", "markdown": out / "eval.md",
             "figure": Path(figure) if figure else out / "eval.png"}
    paths["json"].write_text(json.dumps(result, indent=2, allow_nan=False))
    paths["markdown"].write_text(markdown(result))
    plot_evaluation(result, paths["figure"])
    return paths


def summary_line(result: dict) -> str:
    r = result
    thr = r["threshold_balanced_accuracy"]
    return (f"{r['windows']} full-future windows: accuracy {r['accuracy']:.3f}, balanced "
            f"{r['balanced_accuracy']:.3f}, ADE {r['ade_m']:.2f} m, FDE {r['fde_m']:.2f} m "
            f"(constant velocity {r['cv_fde_m']:.2f} m, smoothed {r['cv_smoothed_fde_m']:.2f} m), "
            f"NLL {r['nll']:.2f}; threshold balanced accuracy "
            f"{'-' if thr is None else f'{thr:.3f}'}")
