"""Reward components R_n (paper eq. for r_t) and the fixed terms outside the character.

Every component is a vectorised function of :class:`RewardInputs` (arrays over the
controlled vehicles of one decision step) returning one value per vehicle, on
comparable scales (about [-2, 1]). The reward of vehicle i is

    r_i = sum_n c̄_{i,n} R_n(i) - collision_penalty * failed_i + progress_weight * x_i
          - speed_cost * x_i^2,     x_i = (distance driven / step) / (v* dt)

where c̄ is the expected character (paper eq. 1, with the true truncated mean). The
failure penalty keeps a fixed weight so that the magnitude of c is identifiable too.

New components are added with ``@REWARDS.register("name")``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from charsim.config import RewardConfig
from charsim.registry import Registry

FloatArray = np.ndarray


@dataclass(frozen=True)
class RewardInputs:
    """Per-vehicle quantities after one decision step (arrays of shape (n,)).

    Attributes:
        speed: speed after the step [m/s].
        v_target: desired speed, the lane's speed limit [m/s].
        accel: realised acceleration over the step [m/s^2].
        prev_accel: realised acceleration over the previous step [m/s^2].
        dt: decision interval [s].
        time_gap_leader: gap to the leader / own speed [s] (``inf`` if none in range).
        time_gap_follower: follower's gap / follower's speed [s] (``inf`` if none).
        lane_changed: 1 if the vehicle changed lane during the step, else 0.
        progress: distance driven during the step [m].
        failed: 1 on collision or teleport, else 0.
        gap_leader: bumper-to-bumper gap to the leader [m] (NaN if none in range).
    """

    speed: FloatArray
    v_target: FloatArray
    accel: FloatArray
    prev_accel: FloatArray
    dt: float
    time_gap_leader: FloatArray
    time_gap_follower: FloatArray
    lane_changed: FloatArray
    progress: FloatArray
    failed: FloatArray
    gap_leader: FloatArray | None = None


RewardFn = Callable[[RewardInputs, RewardConfig], FloatArray]
REWARDS: Registry[RewardFn] = Registry("reward component")


@REWARDS.register("speed")
def speed_reward(x: RewardInputs, cfg: RewardConfig) -> FloatArray:
    """R1 = 1 - |v - v*| / v*, in [-1, 1]: 1 at the speed limit v*, 0 at standstill."""
    vt = np.maximum(x.v_target, 0.1)
    return np.minimum(np.maximum(1.0 - np.abs(x.speed - vt) / vt, -1.0), 1.0)


def _log_gap(tau: FloatArray, cfg: RewardConfig) -> FloatArray:
    lo = 0.1
    t = np.fmax(np.fmin(tau, cfg.time_gap_max), lo)  # fmin maps NaN ("nobody there") to the max
    return np.log(t / cfg.time_gap_ref) / np.log(cfg.time_gap_max / cfg.time_gap_ref)


@REWARDS.register("speed_linear")
def speed_linear_reward(x: RewardInputs, cfg: RewardConfig) -> FloatArray:
    """R1' = min(v, 1.2 v*) / v*, in [0, 1.2]: more speed is always worth more.

    Unlike ``speed`` (peaked at the limit, where every character ends up in free flow)
    its optimum moves with the weight once a fixed ``speed_cost`` x^2 term pulls back:
    with weight c, free-flow speed solves max (c + p) x - k x^2, x* = (c + p) / 2k.
    """
    vt = np.maximum(x.v_target, 0.1)
    return np.minimum(np.maximum(x.speed, 0.0), 1.2 * vt) / vt


@REWARDS.register("safety")
def safety_reward(x: RewardInputs, cfg: RewardConfig) -> FloatArray:
    """R2 = (1 - w_f) phi(tau_leader) + w_f phi(tau_follower); phi(tau) = ln(tau/tau_ref)/ln(tau_max/tau_ref).

    w_f = ``reward.follower_weight`` (default 0.5: the mean of both gaps).

    tau is clipped to [0.1 s, tau_max]; phi is 0 at the reference gap, 1 at tau_max and
    keeps falling (to about -2) for shorter gaps, so it does not saturate where it matters:
    a larger safety weight always pays for a larger gap up to tau_max.
    """
    wf = cfg.follower_weight
    return (1.0 - wf) * _log_gap(x.time_gap_leader, cfg) + wf * _log_gap(x.time_gap_follower, cfg)


@REWARDS.register("safety_headway")
def safety_headway_reward(x: RewardInputs, cfg: RewardConfig) -> FloatArray:
    """R2' = ln(r) / ln(r_max), r = gap / (s0 + v tau_ref) clipped to [0.1, r_max].

    The IDM-style desired gap s* = s0 + v tau_ref (s0 = ``reward.standstill_gap``,
    tau_ref = ``reward.time_gap_ref``, r_max = ``time_gap_max / time_gap_ref``): 0 at the
    desired gap, 1 at r_max times it (or with nobody in range), down to about -1.7 when
    tailgating. Unlike the pure time gap it does not saturate at low speed, where
    gap / speed is large for every driver: a safety-minded driver also keeps a longer
    standstill gap in a queue, so the weight shows in slow traffic too.
    """
    if x.gap_leader is None:
        raise ValueError("safety_headway needs RewardInputs.gap_leader")
    r_max = cfg.time_gap_max / cfg.time_gap_ref
    desired = cfg.standstill_gap + np.maximum(x.speed, 0.0) * cfg.time_gap_ref
    r = np.fmax(np.fmin(x.gap_leader / desired, r_max), 0.1)  # fmin: NaN (nobody) -> r_max
    return np.log(r) / np.log(r_max)


@REWARDS.register("comfort")
def comfort_reward(x: RewardInputs, cfg: RewardConfig) -> FloatArray:
    """R3 = -min((jerk / jerk_ref)^2, 1) - lane_change_cost * lane_changed, in [-1.5, 0]."""
    jerk = (x.accel - x.prev_accel) / x.dt
    return -np.minimum((jerk / cfg.jerk_ref) ** 2, 1.0) - cfg.lane_change_cost * x.lane_changed


@REWARDS.register("comfort_accel")
def comfort_accel_reward(x: RewardInputs, cfg: RewardConfig) -> FloatArray:
    """R3' = -min((a / a_ref)^2 + (jerk / jerk_ref)^2, clip) - lane_change_cost * lane_changed.

    Penalises acceleration itself, not only its changes, so a comfort-minded driver
    visibly accelerates and brakes more gently (``reward.accel_ref`` [m/s^2]); the cost of
    one step is capped at ``reward.comfort_clip`` (default 3: with a_ref 1.5 braking
    harder than 2.6 m/s^2 costs no more).
    """
    jerk = (x.accel - x.prev_accel) / x.dt
    cost = (x.accel / cfg.accel_ref) ** 2 + (jerk / cfg.jerk_ref) ** 2
    return -np.minimum(cost, cfg.comfort_clip) - cfg.lane_change_cost * x.lane_changed


def reward_components(x: RewardInputs, cfg: RewardConfig) -> FloatArray:
    """Stack the configured components: shape (n, N)."""
    fns = [REWARDS.get(name) for name in cfg.components]
    if len(x.speed) == 0:
        return np.zeros((0, len(fns)))
    return np.stack([fn(x, cfg) for fn in fns], axis=1)


def fixed_reward(x: RewardInputs, cfg: RewardConfig) -> FloatArray:
    """The terms outside the character: failure penalty, progress and speed cost (per vehicle).

    ``x`` = distance driven over the step / (v* dt): 1 at the speed limit.
    """
    rate = x.progress / (np.maximum(x.v_target, 0.1) * x.dt)
    return -cfg.collision_penalty * x.failed + cfg.progress_weight * rate - cfg.speed_cost * rate**2


def total_reward(components: FloatArray, weights: FloatArray, fixed: FloatArray) -> FloatArray:
    """r = sum_n c̄_n R_n + fixed, per vehicle; ``weights`` is the expected character (n, N)."""
    return (components * weights).sum(axis=1) + fixed
