"""The lane-change world checks: minimum-jerk fits and the near-collision classification."""

import numpy as np
import pytest

from jaxrisk.experiments.results import TrialRecords
from jaxrisk.experiments.world_check import SPAN_5_95, classify_near_collisions, fit_min_jerk, profile_statistics
from jaxrisk.world.drivers import min_jerk


def _profile(t, y0, w, t0, d):
    return y0 + w * np.asarray(min_jerk((t - t0) / d)[0])


@pytest.mark.parametrize("w,t0,d", [(3.5, 2.0, 6.0), (-3.4, 4.5, 9.0), (3.6, 1.0, 5.0)])
def test_min_jerk_fit_recovers_a_clean_move(w, t0, d):
    t = np.arange(0.0, 16.0, 0.2)
    y0, w_hat, t0_hat, d_hat, rms = fit_min_jerk(t, _profile(t, 1.0, w, t0, d))
    np.testing.assert_allclose([y0, w_hat, t0_hat, d_hat], [1.0, w, t0, d], atol=1e-3)
    assert rms < 1e-4


def test_min_jerk_fit_on_noisy_1hz_samples():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 13.0, 1.0)
    y = _profile(t, 0.0, 3.5, 2.5, 7.0) + rng.normal(0.0, 0.1, t.shape)
    _, w_hat, _, d_hat, _ = fit_min_jerk(t, y)
    assert abs(w_hat - 3.5) < 0.3 and abs(d_hat - 7.0) < 1.5


def test_profile_statistics_derived_quantities():
    t = np.arange(0.0, 16.0, 0.2)
    stats = profile_statistics([(t, _profile(t, 0.0, 3.5, 2.0, 7.0)), (t, np.zeros_like(t))])
    assert stats["fitted"] == 2 and stats["kept"] == 1  # lane keeping is not a lane change
    np.testing.assert_allclose(stats["duration_s"], [7.0] * 3, atol=1e-3)
    np.testing.assert_allclose(stats["peak_lateral_speed_mps"], [1.875 * 3.5 / 7.0] * 3, atol=1e-3)
    # 5-95 % of a quintic's displacement, hand-solved: p(0.189) = 0.0498, p(0.190) = 0.0505, so
    # tau_5 = 0.1892 and, by symmetry, tau_95 = 0.8108.
    assert SPAN_5_95 == pytest.approx(0.6215, abs=1e-3)


def test_near_collisions_are_classified_by_position_and_lane_change(lane_change_cfg):
    # Two trials, one near collision each, one success. Positions (B, T + 1, V, 2).
    pos = np.zeros((3, 3, 4, 2), np.float32)
    pos[:, 0, 1:] = [[-10.0, 3.5], [40.0, 0.0], [20.0, 3.5]]  # start: agent 3 in the left lane
    pos[0, 2] = [[30.0, 0.0], [10.0, 3.5], [60.0, 0.0], [32.5, 1.2]]  # agent 3 cutting in just ahead
    pos[1, 2] = [[30.0, 0.8], [10.0, 3.5], [60.0, 0.0], [31.0, 3.4]]  # the ego drifting into agent 3 beside
    n = 3
    rec = TrialRecords(outcome=np.array([1, 1, 0], np.int8), completion_time_s=np.full(n, np.nan),
                       fallback_steps=np.zeros(n), steps=np.array([2, 2, 2]), min_distance_m=np.zeros(n),
                       agent_maneuver=np.array([[0, 0, 2], [0, 0, 0], [0, 0, 0]]), agent_mask=np.ones((n, 3), bool),
                       action=None, exec_risk=None, feasible=None, search_ms=None, nodes_expanded=None,
                       pruned_mass=None, maneuver_probs=None, positions=pos, jax_share_ms=None)
    assert classify_near_collisions(lane_change_cfg, rec) == {
        "change_right ahead agent changing ego in lane": 1, "keep_lane beside agent in lane ego changing": 1}
