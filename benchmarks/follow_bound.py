"""What a car-following law could add to the lane change's along-road prediction, at best.

Held-out lane-change windows (``experiment.heldout_seed``, every window of every driver, each
continued 4.8 s), scored along the road 4.8 s ahead, per true maneuver: the newest-speed line
alone; the fitted linear model's line and gain (``intent.longitudinal = "fitted_linear"``, the
gain fitted on the demonstration drivers' windows); and the line plus the world's own
car-following law (``jaxrisk.world.dynamics``: the ACC model or the IDM, its desired speed the one
that puts the agent in equilibrium now, the world's minimum gap, acceleration and braking limits) driven by perfect
information: every other vehicle's TRUE future positions (the leader is the nearest vehicle ahead
within 0.6 lane widths of the agent's lane, or of the lane its maneuver enters from the TRUE start
of its lateral move, the first step its lateral offset has moved 0.2 m toward it), as the world's
agents choose theirs. A predictor that reads the other vehicles cannot know more than this, so
if the law does not beat the line here, no prediction of the others will make it do so.

    python benchmarks/follow_bound.py [--headways 1.2,1.6,2.0] [--json PATH]
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from common import machine, write_json
from jaxrisk import compile_cache
from jaxrisk.config import load_config
from jaxrisk.experiments.intent_eval import heldout_tracks
from jaxrisk.intent import longitudinal as lo
from jaxrisk.intent.from_config import fit_library, horizon_periods, rollout_windows
from jaxrisk.world import demos as wd
from jaxrisk.world.dynamics import acc_accel, idm_accel
from jaxrisk.world.scenario import AGENT_FOLLOW_HALF

MOVE_GATE_M = 0.2
LAWS = {"acc": acc_accel, "idm": idm_accel}


def law_deviation(cfg, law, headway, horizon):
    """Jitted (window (w, 2), others' true positions (h + 1, K, 2) from now, valid (K,), onset (),
    lane offset ()) -> (h,) the law's along-road position minus the newest-speed line's."""
    w, g = cfg.world, cfg.lane_change
    dt, substeps = w.control_period_s, w.substeps
    h_sub = dt / substeps
    half = AGENT_FOLLOW_HALF * w.lane_width_m

    def leader(pos, speed, v, e, i, valid, y0, x0, v0, onset, offset):
        gaps = pos[:, 0] - (x0 + v0 * i * h_sub + e)
        entered = (i * h_sub >= onset * dt) & (jnp.abs(pos[:, 1] - y0 - offset) < half)
        lanes = (jnp.abs(pos[:, 1] - y0) < half) | entered
        bumper = jnp.where(valid & lanes & (gaps > 0), gaps - w.vehicle_length_m, 1e6)
        j = jnp.argmin(bumper)
        return bumper[j], jnp.where(bumper[j] < 1e6, speed[j], v)

    def one(window, others, valid, onset, offset):
        x0, y0 = window[-1, 0], window[-1, 1]
        v0 = (window[-1, 0] - window[-2, 0]) / dt
        # The desired speed that puts the driver in equilibrium now (the IDM's acceleration zero
        # at t = 0 behind the leader it has), as the traffic model's free-road speed: with the
        # newest speed itself the IDM would brake for any leader in range.
        gap0, lead0 = leader(others[0], (others[1, :, 0] - others[0, :, 0]) / dt, v0, 0.0, 0, valid, y0, x0, v0,
                             onset, offset)
        s_star = g.follow_min_gap_m + jnp.maximum(
            0.0, v0 * headway + v0 * (v0 - lead0) / (2.0 * jnp.sqrt(w.max_accel_mps2 * 2.0)))
        q0 = (s_star / jnp.maximum(gap0, 0.1)) ** 2
        desired = jnp.where(q0 < 1.0, jnp.maximum(v0, 0.1) / jnp.maximum(1.0 - q0, 1e-6) ** 0.25, 1e3)

        def sub(carry, i):
            e, dv = carry
            k, frac = i // substeps, (i % substeps) / substeps
            nxt = jnp.minimum(k + 1, horizon)
            pos = others[k] * (1.0 - frac) + others[nxt] * frac
            speed = (others[nxt, :, 0] - others[k, :, 0]) / dt
            v = v0 + dv
            gap, lead = leader(pos, speed, v, e, i, valid, y0, x0, v0, onset, offset)
            a = jnp.clip(law(v, gap, lead, desired, headway, g.follow_min_gap_m, w.max_accel_mps2),
                         -w.max_decel_mps2, w.max_accel_mps2)
            dv_new = jnp.maximum(dv + a * h_sub, -v0)
            e = e + 0.5 * (dv + dv_new) * h_sub
            return (e, dv_new), e

        _, e = jax.lax.scan(sub, (jnp.zeros(()), jnp.zeros(())), jnp.arange(substeps * horizon))
        return e[substeps - 1::substeps]

    return jax.jit(jax.vmap(one))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="lane_change")
    ap.add_argument("--headways", default="1.2,1.6,2.0", help="the law's time headways (s); the world draws 1.2-2.0")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    compile_cache.enable()
    t_start = time.perf_counter()
    cfg = load_config(args.config)
    e, w = cfg.experiment, cfg.intent.window
    h = horizon_periods(cfg)
    lib = fit_library(cfg, wd.generate_demonstrations(cfg, e.demo_seed, e.demos_per_maneuver))
    train = rollout_windows(cfg, e.demo_seed, e.demos_per_maneuver)
    resid, dev, mask, _ = lo._residuals(lib, train.obs, train.future, train.label, train.future_mask)
    gain = lo._gain(dev, resid, mask)

    tracks, lengths, maneuver, scene = heldout_tracks(cfg, e.heldout_seed, e.demos_per_maneuver, h, scene=True)
    positions, valid = np.asarray(scene.positions), np.asarray(scene.valid)
    lane_offsets = np.asarray(lo.car_following(lib, cfg.world.lane_width_m, cfg.world.vehicle_length_m,
                                               cfg.world.max_decel_mps2).lane_offset)
    obs, future, others, before, onset, offset, label, ok = [], [], [], [], [], [], [], []
    for n in range(len(lengths)):
        off = float(lane_offsets[maneuver[n]])
        side = np.sign(off)
        for j in range(int(lengths[n])):
            t = j + w - 1
            window, fut = tracks[n, j:j + w], tracks[n, t + 1:t + h + 1]
            moved = (fut[:, 1] - window[-1, 1]) * side > MOVE_GATE_M
            if side == 0:
                start = h + 1
            elif (window[-1, 1] - window[0, 1]) * side > MOVE_GATE_M:
                start = 0
            else:
                start = int(moved.argmax()) + 1 if moved.any() else h + 1
            obs.append(window), future.append(fut), others.append(positions[n, t:t + h + 1])
            before.append(positions[n, t - 1])
            onset.append(start), offset.append(off), label.append(maneuver[n]), ok.append(valid[n])
    obs, future, label = np.array(obs), np.array(future), np.array(label)
    resid, dev, _, _ = lo._residuals(lib, obs, future, label, None)
    obs_j, ok_j = jnp.asarray(obs, jnp.float32), jnp.asarray(np.array(ok))
    offset_j = jnp.asarray(np.array(offset), jnp.float32)
    # What the perfect information is worth: the others held at their newest speed and lateral
    # offset (what a predictor that does not predict them sees), and the target lane attended only
    # where the window already shows the move (the traffic model's gate).
    true_others = np.array(others)
    steps = np.arange(h + 1)[None, :, None, None]
    newest = (true_others[:, 0] - np.array(before))[:, None] * np.array([1.0, 0.0])   # along only
    held = true_others[:, :1] + steps * newest
    onset_seen = np.where(np.array(onset) == 0, 0, h + 1)
    variants = {"true others and onset": (true_others, np.array(onset)),
                "others at their newest speed, true onset": (held, np.array(onset)),
                "true others, onset only once seen": (true_others, onset_seen)}
    errors = {"newest-speed line": resid[:, -1], "fitted linear (line + gain)": (resid - dev @ gain)[:, -1]}
    headways = [float(x) for x in args.headways.split(",")]
    for name, law in LAWS.items():
        for headway in headways:
            run = law_deviation(cfg, law, headway, h)
            # every headway with perfect information; the other variants at the last headway only
            for variant, (oth, start) in (variants.items() if headway == headways[-1] else list(variants.items())[:1]):
                deviation = np.asarray(run(obs_j, jnp.asarray(oth, jnp.float32), ok_j, jnp.asarray(start, jnp.float32),
                                           offset_j), np.float64)
                errors[f"line + {name} law, T = {headway} s, {variant}"] = (resid - deviation)[:, -1]

    table = {key: {lib.names[m]: float(np.abs(err[label == m]).mean()) for m in range(lib.num_maneuvers)}
             | {"all": float(np.abs(err).mean())} for key, err in errors.items()}
    print(f"{args.config}: mean |along-road error| (m) {h * cfg.world.control_period_s:.1f} s ahead, "
          f"{len(label)} held-out windows")
    cols = list(lib.names) + ["all"]
    print(f"{'':72s}" + "".join(f"{c:>14s}" for c in cols))
    for key, row in table.items():
        print(f"{key:72s}" + "".join(f"{row[c]:14.3f}" for c in cols))
    print(f"machine: {machine()}; {time.perf_counter() - t_start:.0f} s")
    write_json(args.json, {"config": args.config, "windows": int(len(label)),
                           "horizon_s": h * cfg.world.control_period_s,
                           "mean_abs_along_error_m": table, "machine": machine()})


if __name__ == "__main__":
    main()
