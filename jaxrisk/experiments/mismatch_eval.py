"""The model-mismatch signal on nominal and shifted drivers: ``OUT/<scenario>/mismatch.json``.

* Calibration: the threshold of ``model.mismatch`` (``jaxrisk.intent.mismatch``).
* False alarms: the share of the held-out nominal drivers' windows (``experiment.heldout_seed``,
  every window a closed loop sees, from t = 0 to h steps past each demonstration's end) that
  are flagged, per window and with the hold the closed loop applies; per maneuver.
* Detection: the same on rollouts of the shifted world (``shifted``; drivers unlike the
  demonstrations), overall and for the agents whose initial speed exceeds (is below) every
  training demonstration's: the share flagged at their first window and the steps until the
  first flag.
"""

from __future__ import annotations

import numpy as np

from ..config import ScenarioConfig
from ..intent.filter import IntentModel
from ..intent.from_config import horizon_periods
from ..intent.mismatch import MismatchSettings, held_flags, track_flags
from ..world.demos import Demonstrations, demonstration_rollouts


def _initial_speed(demos: Demonstrations) -> np.ndarray:
    return np.linalg.norm(demos.positions[:, 1] - demos.positions[:, 0], axis=-1) / demos.control_period


def _flags(cfg: ScenarioConfig, model: IntentModel, world: ScenarioConfig, seed: int, per_maneuver: int):
    h = horizon_periods(cfg)
    demos, tracks = demonstration_rollouts(world, seed, per_maneuver, h)
    raw, valid = track_flags(model, tracks, demos.lengths, h)
    held = held_flags(raw, valid, MismatchSettings.from_config(cfg).hold_steps)
    return demos, raw, held, valid


def _rates(cfg, demos, raw, held, valid) -> dict:
    out = {"windows": int(valid.sum()), "flagged_window_rate": float(raw.sum() / valid.sum()),
           "flagged_with_hold_rate": float(held.sum() / valid.sum()),
           "tracks_flagged": float(held.any(axis=1).mean()), "per_maneuver": {}}
    for m, name in enumerate(cfg.agents.maneuvers):
        k = demos.maneuver == m
        out["per_maneuver"][name] = {"flagged_window_rate": float(raw[k].sum() / valid[k].sum()),
                                     "flagged_with_hold_rate": float(held[k].sum() / valid[k].sum())}
    return out


def evaluate_mismatch(cfg: ScenarioConfig, model: IntentModel, train: Demonstrations,
                      shifted: ScenarioConfig | None = None, per_maneuver: int | None = None) -> dict:
    """Calibration, held-out false alarms and (with ``shifted``) detection; a JSON-able dict.
    ``train``: the demonstrations the tubes were fitted on (for "faster than every demonstration")."""
    if model.mismatch is None:
        raise ValueError("the model has no mismatch calibration (mismatch.enabled = false?)")
    e = cfg.experiment
    n = per_maneuver or e.demos_per_maneuver
    cal = model.mismatch
    out = {"threshold_nats": float(cal.threshold),
           "support_threshold_m": None if cal.support_threshold is None else float(cal.support_threshold),
           "support_windows": None if cal.support is None else int(cal.support.shape[0]),
           "false_alarm_rate_target": float(cal.false_alarm_rate),
           "calibration_windows": int(cal.windows), "calibration_seed": cfg.mismatch.calibration_seed,
           "hold_steps": MismatchSettings.from_config(cfg).hold_steps, "response": str(cfg.mismatch.response),
           "heldout_seed": e.heldout_seed, "heldout": _rates(cfg, *_flags(cfg, model, cfg, e.heldout_seed, n))}
    if shifted is not None:
        demos, raw, held, valid = _flags(cfg, model, shifted, e.heldout_seed, n)
        det = _rates(cfg, demos, raw, held, valid)
        speed, train_speed = _initial_speed(demos), _initial_speed(train)
        first = np.where(raw.any(axis=1), np.argmax(raw, axis=1), -1)

        def detection(sel):
            return {"tracks": int(sel.sum()),
                    "flagged_at_first_window": float(raw[sel, 0].mean()) if sel.any() else None,
                    "max_steps_to_first_flag": int(first[sel].max()) if sel.any() and (first[sel] >= 0).all() else None,
                    "never_flagged": int((first[sel] < 0).sum())}

        det["fastest_demonstration_mps"] = float(train_speed.max())
        det["slowest_demonstration_mps"] = float(train_speed.min())
        det["faster_than_every_demonstration"] = detection(speed > train_speed.max())
        det["slower_than_every_demonstration"] = detection(speed < train_speed.min())
        out["shifted"] = {"config": shifted.name, **det}
    return out
