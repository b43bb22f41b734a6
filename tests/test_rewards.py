"""Reward components: formulas, ranges and monotonicity (no SUMO)."""

from __future__ import annotations

import numpy as np
import pytest

from charsim.config import RewardConfig
from charsim.errors import RegistryError
from charsim.rewards import REWARDS, RewardInputs, fixed_reward, reward_components, total_reward


def _inputs(n: int = 1, **kw) -> RewardInputs:  # noqa: ANN003
    base = dict(speed=np.full(n, 10.0), v_target=np.full(n, 13.89), accel=np.zeros(n),
                prev_accel=np.zeros(n), dt=0.1, time_gap_leader=np.full(n, 1.5),
                time_gap_follower=np.full(n, 1.5), lane_changed=np.zeros(n), progress=np.ones(n),
                failed=np.zeros(n))
    base.update({k: np.asarray(v, dtype=float) for k, v in kw.items()})
    return RewardInputs(**base)


CFG = RewardConfig()


def test_speed_reward_peaks_at_target() -> None:
    v = np.array([0.0, 6.945, 13.89, 20.835, 50.0])
    r = REWARDS.get("speed")(_inputs(5, speed=v), CFG)
    np.testing.assert_allclose(r, [0.0, 0.5, 1.0, 0.5, -1.0], atol=1e-9)


def test_safety_reward_is_log_time_gap_without_saturation_below_max() -> None:
    tau = np.array([0.05, 0.375, 1.5, 3.0, 6.0, 30.0, np.nan])
    r = REWARDS.get("safety")(_inputs(7, time_gap_leader=tau, time_gap_follower=tau), CFG)
    np.testing.assert_allclose(r[2], 0.0, atol=1e-12)  # reference gap
    np.testing.assert_allclose(r[4], 1.0)  # tau_max
    np.testing.assert_allclose(r[1], -1.0)  # tau_ref / 4 -> -1 on a log scale
    assert np.all(np.diff(r[:5]) > 0)  # strictly increasing up to tau_max
    assert r[5] == r[6] == 1.0  # beyond tau_max and "nobody" are a free road


def test_safety_headway_uses_idm_desired_gap_and_does_not_saturate_when_slow() -> None:
    cfg = RewardConfig(time_gap_ref=2.0, time_gap_max=8.0, standstill_gap=4.0)  # r_max = 4
    v = np.array([0.0, 0.0, 0.0, 10.0, 10.0, 10.0, 10.0])
    gap = np.array([4.0, 16.0, 1.0, 24.0, 96.0, 500.0, np.nan])  # desired: 4 m, 24 m
    r = REWARDS.get("safety_headway")(_inputs(7, speed=v, gap_leader=gap), cfg)
    np.testing.assert_allclose(r, [0.0, 1.0, -1.0, 0.0, 1.0, 1.0, 1.0], atol=1e-12)
    # standing in a queue: a longer gap is always worth more (the time gap is inf there)
    g = np.linspace(0.5, 16.0, 20)
    assert np.all(np.diff(REWARDS.get("safety_headway")(_inputs(20, speed=np.zeros(20), gap_leader=g), cfg)) > 0)
    # at equal gap, more speed is less safe
    rs = REWARDS.get("safety_headway")(_inputs(3, speed=[5.0, 10.0, 15.0], gap_leader=[30.0] * 3), cfg)
    assert rs[0] > rs[1] > rs[2]
    assert rs.min() >= np.log(0.1) / np.log(4.0)
    with pytest.raises(ValueError, match="gap_leader"):
        REWARDS.get("safety_headway")(_inputs(1), cfg)


def test_comfort_reward_squared_jerk_and_lane_change() -> None:
    r = REWARDS.get("comfort")(_inputs(4, accel=[0.0, 0.5, 2.0, 0.0], lane_changed=[0, 0, 0, 1]), CFG)
    np.testing.assert_allclose(r, [0.0, -(5.0 / 10.0) ** 2, -1.0, -CFG.lane_change_cost])


def test_components_stack_weights_and_fixed_terms() -> None:
    x = _inputs(2, failed=[0, 1])
    comps = reward_components(x, CFG)
    assert comps.shape == (2, 3)
    fixed = fixed_reward(x, CFG)
    np.testing.assert_allclose(fixed, [0.0, -CFG.collision_penalty])
    w = np.array([[1.0, 0.0, 0.0], [0.2, 0.3, 0.5]])
    np.testing.assert_allclose(total_reward(comps, w, fixed), (comps * w).sum(1) + fixed)


def test_progress_and_speed_cost_terms_have_fixed_weights() -> None:
    cfg = RewardConfig(progress_weight=2.0, speed_cost=0.5)
    x = 1.389 / (13.89 * 0.1)  # 1.389 m in 0.1 s at v* = 13.89 m/s: rate 1
    np.testing.assert_allclose(fixed_reward(_inputs(1, progress=[1.389]), cfg), [2.0 * x - 0.5 * x**2])


def test_linear_speed_optimum_moves_with_weight() -> None:
    """With progress p and speed cost k, free-flow optimum x* = (c + p) / 2k grows with c."""
    cfg = RewardConfig(progress_weight=0.8, speed_cost=0.8)
    v = np.linspace(0, 1.2 * 13.89, 241)
    x = _inputs(len(v), speed=v, progress=v * 0.1)
    r1 = REWARDS.get("speed_linear")(x, cfg)
    best = [v[np.argmax(c * r1 + fixed_reward(x, cfg))] / 13.89 for c in (0.0, 0.5, 1.0)]
    np.testing.assert_allclose(best, [0.5, 0.8125, 1.125], atol=0.01)


def test_comfort_accel_penalises_acceleration_itself() -> None:
    r = REWARDS.get("comfort_accel")(_inputs(3, accel=[0.0, 1.0, 2.0], prev_accel=[0.0, 1.0, 2.0]), CFG)
    np.testing.assert_allclose(r, [0.0, -0.25, -1.0])


def test_comfort_accel_cost_is_capped_at_comfort_clip() -> None:
    x = _inputs(3, accel=[-3.0, -6.0, -9.0], prev_accel=[-3.0, -6.0, -9.0])
    # default clip 3: braking at 6 and 9 m/s^2 costs the same as at 3.46 m/s^2 (a_ref 2)
    np.testing.assert_allclose(REWARDS.get("comfort_accel")(x, CFG), [-2.25, -3.0, -3.0])
    wide = CFG.model_copy(update={"comfort_clip": 16.0})
    np.testing.assert_allclose(REWARDS.get("comfort_accel")(x, wide), [-2.25, -9.0, -16.0])


def test_unknown_component_lists_valid_names() -> None:
    with pytest.raises(RegistryError, match="valid: comfort, comfort_accel, safety, safety_headway, speed, speed_linear"):
        REWARDS.get("sped")
