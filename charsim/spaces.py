"""Observation and action layout of a controlled vehicle (no SUMO needed to read it).

Observation o_t (``OBS_NAMES``, float32, normalised, fixed order):

===================  =====================================================  ==========
name                 meaning                                                range
===================  =====================================================  ==========
speed                own speed / 20 m/s                                     [0, 2]
accel                own acceleration over the last step / 5 m/s^2           [-2, 2]
lane                 lane index / (lanes - 1) (0 = rightmost, 1 = leftmost)  [0, 1]
lanes                lane count of the current edge / 4                      [0, 1]
dist_to_exit         route distance to the ring exit edge / 100 m            [0, 3]
dist_to_entry        route distance to the ring (0 once inside) / 100 m      [0, 3]
in_ring              1 inside the roundabout ring, else 0                    {0, 1}
route_lane_offset    lanes to move to stay on the route (+ left), clipped    [-1, 1]
gap_<n>, dv_<n>      gap / 100 m (1 = nobody within 100 m) and (v_n - v)/20  [0,1],[-1,1]
===================  =====================================================  ==========

for the six neighbours ``<n>`` = leader, follower, left_leader, left_follower,
right_leader, right_follower (the EFT/Flow-style neighbourhood). Without a roundabout on
the route, ``dist_to_exit`` measures to the end of the route and ``dist_to_entry`` is 0.

Action a_t (``ACTION_NAMES``, float32 in [-1, 1]^2):

- ``accel``: a >= 0 is a * accel_max, a < 0 is a * decel_max of the controlled vType [m/s^2];
- ``lane``: > 1/3 asks for a change to the left, < -1/3 to the right, else keep.
"""

from __future__ import annotations

import numpy as np

V_REF = 20.0  # [m/s]
A_REF = 5.0  # [m/s^2]
D_REF = 100.0  # [m]
GAP_RANGE = 100.0  # [m]
MAX_LANES = 4

NEIGHBOURS = (
    "leader",
    "follower",
    "left_leader",
    "left_follower",
    "right_leader",
    "right_follower",
)

OBS_NAMES: tuple[str, ...] = (
    "speed",
    "accel",
    "lane",
    "lanes",
    "dist_to_exit",
    "dist_to_entry",
    "in_ring",
    "route_lane_offset",
) + tuple(f"{kind}_{n}" for n in NEIGHBOURS for kind in ("gap", "dv"))

OBS_DIM = len(OBS_NAMES)

_low = {"speed": 0.0, "accel": -2.0, "lane": 0.0, "lanes": 0.0, "dist_to_exit": 0.0,
        "dist_to_entry": 0.0, "in_ring": 0.0, "route_lane_offset": -1.0}
_high = {"speed": 2.0, "accel": 2.0, "lane": 1.0, "lanes": 1.0, "dist_to_exit": 3.0,
         "dist_to_entry": 3.0, "in_ring": 1.0, "route_lane_offset": 1.0}
for _n in NEIGHBOURS:
    _low[f"gap_{_n}"], _high[f"gap_{_n}"] = 0.0, 1.0
    _low[f"dv_{_n}"], _high[f"dv_{_n}"] = -1.0, 1.0

OBS_LOW = np.array([_low[n] for n in OBS_NAMES], dtype=np.float32)
OBS_HIGH = np.array([_high[n] for n in OBS_NAMES], dtype=np.float32)

ACTION_NAMES: tuple[str, ...] = ("accel", "lane")
ACTION_DIM = len(ACTION_NAMES)
ACTION_LOW = -np.ones(ACTION_DIM, dtype=np.float32)
ACTION_HIGH = np.ones(ACTION_DIM, dtype=np.float32)
LANE_THRESHOLD = 1.0 / 3.0


def decode_accel(a: np.ndarray, accel_max: float, decel_max: float) -> np.ndarray:
    """Normalised action component -> acceleration [m/s^2]."""
    a = np.minimum(np.maximum(a, -1.0), 1.0)
    return np.where(a >= 0.0, a * accel_max, a * decel_max)


def encode_accel(acc: np.ndarray, accel_max: float, decel_max: float) -> np.ndarray:
    """Acceleration [m/s^2] -> normalised action component (inverse of :func:`decode_accel`)."""
    acc = np.asarray(acc, dtype=float)
    return np.minimum(np.maximum(np.where(acc >= 0.0, acc / accel_max, acc / decel_max), -1.0), 1.0)


def decode_lane(a: np.ndarray) -> np.ndarray:
    """Normalised lane component -> intent: +1 left, 0 keep, -1 right."""
    a = np.asarray(a)
    return np.where(a > LANE_THRESHOLD, 1, np.where(a < -LANE_THRESHOLD, -1, 0)).astype(np.int8)


def character_obs_bounds(n: int, low: float, high: float, sigma_high: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the character inputs (c_mu, c_sigma) appended to o_t for the policy
    (``sigma_high``: the space's largest c_sigma, ``CharacterSpace.sigma_range()[1]``;
    poisson's sqrt(high), not the ignored ``character.sigma_high``)."""
    lo = np.concatenate([np.full(n, low), np.zeros(n)]).astype(np.float32)
    hi = np.concatenate([np.full(n, high), np.full(n, max(sigma_high, 1e-6))]).astype(np.float32)
    return lo, hi
