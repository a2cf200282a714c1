import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrisk.experiments.loop import ClosedLoop
from jaxrisk.experiments.planners import PlannerSpec
from jaxrisk.experiments.results import SweepResult
from jaxrisk.experiments.sweep import chained_claim, run_sweep, spec_list, trial_keys
from jaxrisk.intent.from_config import fit_library, intent_model
from jaxrisk.intent.perception import fixed_maneuver_posterior
from jaxrisk.world.demos import generate_demonstrations

TRIALS = 6

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def lt_model(left_turn_cfg):
    demos = generate_demonstrations(left_turn_cfg, seed=1, per_maneuver=20)
    return intent_model(left_turn_cfg, fit_library(left_turn_cfg, demos))


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory, left_turn_cfg, lt_model):
    out = tmp_path_factory.mktemp("sweep")
    specs = spec_list(["ours", "acceleration_based"], [0.01])
    results = run_sweep(left_turn_cfg, lt_model, specs, trials=TRIALS, seed=3, out_dir=out, chunk=3)
    return out, results


def test_sweep_writes_valid_results(sweep_dir):
    out, results = sweep_dir
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk == json.loads(json.dumps(results.to_json()))
    assert SweepResult.from_json(on_disk) == results
    for key in ("scenario", "trials", "seed", "config", "rows", "wall_time_s", "versions"):
        assert key in on_disk
    for row in on_disk["rows"]:
        assert row["trials"] == TRIALS
        assert abs(row["success_rate"] + row["collision_rate"] + row["timeout_rate"] - 1.0) < 1e-12
        lo, hi = row["success_ci95"]
        assert 0.0 <= lo <= row["success_rate"] <= hi <= 1.0
        for key in ("mean", "std", "median"):
            assert key in row["completion_time_s"]
        assert {"median", "p95"} <= set(row["planning_time_ms"])
    lines = (out / "trials.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + TRIALS * len(on_disk["rows"])


def test_resume_gives_the_same_numbers(tmp_path, sweep_dir, left_turn_cfg, lt_model):
    out, results = sweep_dir
    specs = spec_list(["ours", "acceleration_based"], [0.01])
    # An interrupted sweep: only the first chunk of the first row exists.
    part = tmp_path / "part"
    run_sweep(left_turn_cfg, lt_model, specs[:1], trials=3, seed=3, out_dir=part, chunk=3)
    (part / "sweep.json").unlink()
    resumed = run_sweep(left_turn_cfg, lt_model, specs, trials=TRIALS, seed=3, out_dir=part, chunk=3, resume=True)
    strip = lambda res: [{k: v for k, v in r.to_json().items() if k != "planning_time_ms"} for r in res.rows]
    assert strip(resumed) == strip(results)
    with pytest.raises(FileExistsError):
        run_sweep(left_turn_cfg, lt_model, specs, trials=TRIALS, seed=3, out_dir=part, chunk=3)


def test_every_planner_row_feeds_the_shared_perception_kernel_one_type(left_turn_cfg, lt_model):
    """The perception kernel is shared by a scenario's rows; its belief arguments have one type
    whichever planner runs (a weak-typed uniform target compiled a second program for ``ours``)."""
    loops = [ClosedLoop(left_turn_cfg, lt_model, PlannerSpec(name, 0.001)) for name in ("ours", "risky", "oracle")]
    types = [tuple(jax.typeof(x) for x in (loop.fixed, loop.target, loop.oracle)) for loop in loops]
    assert types[0] == types[1] == types[2]


def test_risky_turns_at_the_first_step(left_turn_cfg, lt_model):
    loop = ClosedLoop(left_turn_cfg, lt_model, PlannerSpec("risky", 0.001))
    log = loop.run(trial_keys(0, 0, 4))
    assert np.all(log.action[:, 0] == left_turn_cfg.ego.actions.index("turn"))
    # Agent believed to slow down with probability 1.
    np.testing.assert_allclose(log.maneuver_probs[:, 0, 0, 1], 1.0, atol=1e-6)


def test_acceleration_based_waits_for_a_forward_agent_and_turns_for_a_braking_one(left_turn_cfg, lt_model):
    loop = ClosedLoop(left_turn_cfg, lt_model, PlannerSpec("acceleration_based"))
    sc = loop.sc
    keys = trial_keys(0, 0, 2)
    states = loop.kernels.reset(keys)
    forced = jax.vmap(lambda k, m: sc.reset(k, maneuver=m))(keys, jnp.array([[0], [1]], jnp.int32))
    # No hesitation for the forward driver, early braking for the slow one.
    style = forced.style.replace(hesitate=forced.style.hesitate.at[:, 1].set(0.0),
                                  onset_s=forced.style.onset_s.at[:, 1].set(0.4))
    states = forced.replace(style=style)
    committed = jnp.zeros((2,), bool)
    first_turn = [None, None]
    for k in range(40):
        actions, committed = loop._accel_rule(states, committed)
        for i in range(2):
            if first_turn[i] is None and int(actions[i]) == 1:
                first_turn[i] = k
        states = loop.kernels.step(states, actions)
    agent_y = np.asarray(jax.vmap(sc.positions)(states))[:, 1, 1]
    assert first_turn[1] is not None and first_turn[1] < 10  # braking detected within 2 s
    assert first_turn[0] is not None  # the forward agent was let pass first...
    assert agent_y[0] < -left_turn_cfg.world.safety_distance_m
    assert not bool(states.collided[0])


def test_collision_is_counted_as_one(left_turn_cfg, lt_model):
    """Turning regardless into a forward agent timed to meet the ego ends in a near collision."""
    loop = ClosedLoop(left_turn_cfg, lt_model, PlannerSpec("risky", 1.0))
    log = loop.run(trial_keys(0, 0, 16))
    forward = log.agent_maneuver[:, 0] == 0
    collided = log.outcome == 1
    assert collided.any()
    assert np.all(np.isnan(log.completion_time_s[collided]))
    assert not np.any(collided & ~forward)  # a yielding agent is never hit
    # Frozen after the collision: no more actions.
    k = log.steps[collided][0]
    assert np.all(log.action[np.flatnonzero(collided)[0], k:] == -1)


def test_infeasible_steps_fall_back_and_are_counted(left_turn_cfg, lt_model):
    loop = ClosedLoop(left_turn_cfg, lt_model, PlannerSpec("conservative", 0.0))
    log = loop.run(trial_keys(0, 0, 4))
    infeasible = (log.action >= 0) & ~log.feasible
    assert infeasible.any()
    np.testing.assert_array_equal(log.fallback_steps, infeasible.sum(axis=1))
    assert np.all(np.isnan(log.exec_risk[infeasible]))
    stop = left_turn_cfg.ego.actions.index("stop")
    # Before the ego has begun to turn, the fallback is to stop.
    assert np.all(log.action[:, 0][infeasible[:, 0]] == stop)


def test_fixed_maneuver_posterior_keeps_clocks():
    log_post = jnp.log(jnp.array([[0.1, 0.3, 0.0], [0.2, 0.2, 0.2]]) + 1e-30)
    mask = jnp.array([[True, True, False], [True, True, True]])
    out = np.exp(np.asarray(fixed_maneuver_posterior(log_post, mask, jnp.array([0.5, 0.5]))))
    np.testing.assert_allclose(out.sum(axis=1), [0.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(out[0, :2] / out[0, :2].sum(), [0.25, 0.75], rtol=1e-5)
    # A maneuver with no finite state gets uniform clocks over its valid ones.
    dead = jnp.array([[-jnp.inf, -jnp.inf, -jnp.inf], [0.0, -1.0, -2.0]])
    out = np.exp(np.asarray(fixed_maneuver_posterior(dead, mask, jnp.array([0.5, 0.5]))))
    np.testing.assert_allclose(out[0], [0.25, 0.25, 0.0], atol=1e-7)


def test_chained_claim():
    er = np.array([[0.1, np.nan, 0.2, 0.0], [np.nan, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(chained_claim(er, 2), [1 - 0.9 * 0.8, 0.0])


def test_same_seed_same_trials(left_turn_cfg, lt_model):
    loop = ClosedLoop(left_turn_cfg, lt_model, PlannerSpec("ours", 0.01))
    a = loop.run(trial_keys(5, 0, 3))
    b = loop.run(trial_keys(5, 0, 3))
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.exec_risk, b.exec_risk)
    np.testing.assert_array_equal(a.positions, b.positions)


def test_polar_estimator_runs_the_loop_deterministically(left_turn_cfg, lt_model):
    """``risk.estimator = "polar"`` reaches the closed loop's tables; same seed, same trials."""
    import dataclasses

    from jaxrisk.config import replace

    cfg = replace(left_turn_cfg, risk=dataclasses.replace(left_turn_cfg.risk, estimator="polar", directions=16))
    loop = ClosedLoop(cfg, lt_model, PlannerSpec("ours", 0.01), search_workers=0)
    assert loop.draws.shape[2] == 16
    np.testing.assert_allclose(np.linalg.norm(np.asarray(loop.draws), axis=-1), 1.0, atol=1e-6)
    a = loop.run(trial_keys(5, 0, 3))
    b = loop.run(trial_keys(5, 0, 3))
    np.testing.assert_array_equal(a.action, b.action)
    np.testing.assert_array_equal(a.exec_risk, b.exec_risk)
    assert np.all(np.isfinite(a.exec_risk[a.action >= 0]))


def test_table_pieces_and_search_workers_change_no_number(left_turn_cfg, lt_model, monkeypatch):
    from jaxrisk.experiments import loop as loop_module

    keys = trial_keys(7, 0, 5)
    spec = PlannerSpec("ours", 0.01)
    pooled = ClosedLoop(left_turn_cfg, lt_model, spec, search_workers=2).run(keys)  # one piece of 5 (padded to 8)
    monkeypatch.setattr(loop_module, "TABLE_PIECE", 2)  # pieces of 2, 2, 1, searched in this process
    local = ClosedLoop(left_turn_cfg, lt_model, spec, search_workers=0).run(keys)
    for field in ("action", "exec_risk", "nodes_expanded", "pruned_mass", "positions", "outcome"):
        np.testing.assert_array_equal(getattr(pooled, field), getattr(local, field), err_msg=field)
    assert np.isfinite(pooled.search_ms[pooled.action >= 0]).all()


def test_table_pieces_cover_the_live_rows_once():
    from jaxrisk.experiments.loop import table_pieces

    live = np.array([0, 3, 4, 9, 10, 11, 20])
    pieces = table_pieces(live, piece=3)
    assert [list(rows) for rows, _ in pieces] == [[0, 3, 4], [9, 10, 11], [20]]
    assert [len(padded) for _, padded in pieces] == [4, 4, 1]
    assert all((padded[:len(rows)] == rows).all() and (padded[len(rows):] == rows[0]).all() for rows, padded in pieces)


def test_plot_trial_writes_png_and_gif(sweep_dir, tmp_path):
    from PIL import Image

    from jaxrisk.cli import main

    out, _ = sweep_dir
    png, gif = tmp_path / "t.png", tmp_path / "t.gif"
    assert main(["plot-trial", "--results", str(out), "--row", "ours_delta0.01", "--trial", "1",
                 "--out", str(png), "--gif", str(gif)]) == 0
    assert Image.open(png).size[0] > 500
    assert Image.open(gif).n_frames > 1


def test_oracle_plans_on_each_agents_true_maneuver(left_turn_cfg, lt_model):
    loop = ClosedLoop(left_turn_cfg, lt_model, PlannerSpec("oracle", 0.001))
    log = loop.run(trial_keys(0, 0, 8))
    live = log.action >= 0  # (B, T)
    probs = log.maneuver_probs[live]  # (steps, n, M)
    truth = np.repeat(log.agent_maneuver[:, None], log.action.shape[1], axis=1)[live]
    # exp(logsumexp) of a maneuver's clocks in float32: about L = 56 roundings of 6e-8 each
    # (1.8e-6 was seen on one machine, below 1e-6 on another).
    np.testing.assert_allclose(probs.max(axis=-1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(probs.argmax(axis=-1), truth)
    assert len(set(log.agent_maneuver[:, 0])) == 2  # both maneuvers occur in these trials


def test_risk_sweep_reuses_table1_rows(tmp_path, sweep_dir, left_turn_cfg, lt_model):
    """reproduce's Fig. 5 resumes past the rows Table 1 ran: the same trials, not run again."""
    from jaxrisk.experiments.reproduce import _reuse_rows
    from jaxrisk.experiments.sweep import run_risk_sweep

    out, results = sweep_dir
    row = PlannerSpec("ours", 0.01).row
    _reuse_rows(out, tmp_path, [row, PlannerSpec("ours", 0.5).row])
    copied = sorted(p.name for p in (tmp_path / "chunks").iterdir())
    assert copied == [row]  # only what the source holds
    before = {p.name: p.read_bytes() for p in (tmp_path / "chunks" / row).iterdir()}
    sweep = run_risk_sweep(left_turn_cfg, lt_model, [0.01], trials=TRIALS, seed=3, out_dir=tmp_path, chunk=3,
                           resume=True)
    assert {p.name: p.read_bytes() for p in (tmp_path / "chunks" / row).iterdir()} == before
    strip = lambda r: {k: v for k, v in r.to_json().items() if k != "planning_time_ms"}
    assert strip(sweep.rows[0]) == strip(next(r for r in results.rows if r.risk_bound == 0.01))


def test_closed_loop_traffic_model_sees_every_other_vehicle(lane_change_cfg, lc_demos):
    """The loop's batched perception with intent.longitudinal = "traffic": each agent's along-road
    motion is the law's against the other vehicles' windows, the ego's included (computed here one
    agent at a time), and the law does act on some of them (a vehicle ahead in their lanes)."""
    import dataclasses

    from jaxrisk.config import replace
    from jaxrisk.experiments.backends import trial_keys
    from jaxrisk.intent import longitudinal as lo
    from jaxrisk.intent.perception import horizon_periods

    cfg = replace(lane_change_cfg, intent=dataclasses.replace(lane_change_cfg.intent, longitudinal="traffic"),
                  mismatch=dataclasses.replace(lane_change_cfg.mismatch, enabled=False))
    lib = fit_library(cfg, lc_demos)
    h, w = horizon_periods(cfg), cfg.intent.window
    world = cfg.world
    speed = lo.SpeedModel(along_var=jnp.ones((3, h)), windows=jnp.ones(3, jnp.int32),
                          gain=jnp.zeros((w - 2, h), jnp.float32),
                          follow=lo.car_following(lib, world.lane_width_m, world.vehicle_length_m, world.max_decel_mps2))
    model = intent_model(cfg, lib, calibrate=False, speed=speed)
    loop = ClosedLoop(cfg, model, PlannerSpec("ours", 0.001), search_workers=0)
    states = loop.kernels.reset(trial_keys(0, 0, 4))
    for _ in range(30):
        states = loop.kernels.step(states, jnp.zeros(4, jnp.int32))
    cruise = np.asarray(loop.perceive(states, *loop.initial_beliefs(4)).branches.cruise)      # (B, n, M, h, 2)
    hist, mask = np.asarray(states.history), np.asarray(states.mask)
    acted = 0
    for b in range(4):
        for j in range(loop.n):
            others = [v for v in range(loop.n + 1) if v != j + 1]
            tr = lo.traffic_from_windows(lib, hist[b, others], mask[b, others])
            want = np.asarray(lo.speed_motion(lib, speed, jnp.asarray(hist[b, j + 1]), h, tr))
            np.testing.assert_allclose(cruise[b, j], want, atol=1e-3)
            free = np.asarray(lo.speed_motion(lib, speed.replace(follow=None), jnp.asarray(hist[b, j + 1]), h))
            acted += int(np.abs(want - free).max() > 1e-2)
    assert acted > 0
