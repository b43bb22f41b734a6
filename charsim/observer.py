"""The observer: the paper's meta-agent, who watches every vehicle through noisy sensors.

Each simulation step it receives the controlled vehicles' true (o_t, a_t) and emits

    õ_t = o_t + N(0, sigma_obs),     ã_t = a_t + N(0, sigma_act)

for the vehicles it can see (all of them, or those within ``sensing_range`` metres of its
``position``). It never reads the character and imports nothing from SUMO: positions, if
partial visibility is wanted, are handed in by the caller (the session reads them from the
world). Noise is drawn from its own seeded stream, so one root seed gives one noise draw.

    obs = Observer(sigma_obs=0.1, seed=7)
    seen = obs.observe(ids, o, a)               # -> ObservedPairs(ids, obs, act)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from charsim import seeding
from charsim.errors import ConfigError


def add_pair_noise(x: Any, obs_dim: int, sigma_obs: float, sigma_act: float | None, rng: Any) -> Any:
    """The meta-agent's noise on recorded pairs: x + N(0, sigma) per feature, ``sigma_obs``
    on the first ``obs_dim`` features (õ) and ``sigma_act`` on the rest (ã).

    The one place where observation noise is added outside a live run: IIN training,
    offline inference and the paper's windows call it. ``x`` is a numpy array (float32,
    ``rng`` a numpy Generator) or a torch tensor (``rng`` a torch Generator); one draw for
    the whole array. Zero noise returns ``x`` itself.

    Raises:
        ValueError: a negative or non-finite sigma.
    """
    sigma_act = sigma_obs if sigma_act is None else sigma_act
    for name, v in (("sigma_obs", sigma_obs), ("sigma_act", sigma_act)):
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"observer noise {name}={v!r}; need a finite number >= 0")
    if sigma_obs <= 0 and sigma_act <= 0:
        return x
    if isinstance(x, np.ndarray):
        scale = np.empty(x.shape[-1], dtype=np.float32)
        scale[:obs_dim] = sigma_obs
        scale[obs_dim:] = sigma_act
        return x + rng.standard_normal(x.shape, dtype=np.float32) * scale
    import torch

    tscale = torch.empty(x.shape[-1])
    tscale[:obs_dim] = sigma_obs
    tscale[obs_dim:] = sigma_act
    return x + torch.randn(x.shape, generator=rng) * tscale


@dataclass(frozen=True)
class ObservedPairs:
    """What the observer reports for one step.

    Attributes:
        ids: the vehicles it saw, a subset of the input ids in their order.
        obs: noisy observations õ_t, shape (n, obs_dim), float32 (normalised units of
            :mod:`charsim.spaces`).
        act: noisy actions ã_t, shape (n, act_dim), float32.
        index: rows of the input arrays these correspond to, shape (n,).
    """

    ids: list[str]
    obs: np.ndarray
    act: np.ndarray
    index: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    def pairs(self) -> np.ndarray:
        """(õ_t, ã_t) side by side, shape (n, obs_dim + act_dim): the IIN's input."""
        return np.concatenate([self.obs, self.act], axis=1)


class Observer:
    """Noisy, optionally range-limited view of every controlled vehicle.

    Args:
        sigma_obs: std of the Gaussian noise on each observation feature [normalised
            units], >= 0.
        sigma_act: std of the noise on each action component [normalised units], >= 0;
            ``None`` = ``sigma_obs``.
        sensing_range: the observer sees vehicles within this distance of ``position``
            [m], > 0; ``None`` = sees all.
        position: observer position (x, y) [m] in network coordinates; needed with a
            ``sensing_range``.
        seed: root seed of the noise stream.
        stream: name of the noise stream under ``seed`` (observers of different vehicle
            sets draw independent noise).
    """

    def __init__(self, sigma_obs: float = 0.0, sigma_act: float | None = None,
                 sensing_range: float | None = None, position: tuple[float, float] | None = None,
                 seed: int = 0, stream: str = "observer") -> None:
        sigma_act = sigma_obs if sigma_act is None else sigma_act
        for name, v in (("sigma_obs", sigma_obs), ("sigma_act", sigma_act)):
            if not isinstance(v, int | float | np.floating | np.integer) or not np.isfinite(v) or v < 0:
                raise ConfigError(f"observer noise {name}={v!r}; need a finite number >= 0")
        if sensing_range is not None:
            if not np.isfinite(sensing_range) or sensing_range <= 0:
                raise ConfigError(f"observer sensing_range={sensing_range!r} m; need a number > 0 "
                                  "(or none to see every vehicle)")
            if position is None:
                raise ConfigError("observer sensing_range is set but position is not; "
                                  "give the observer's (x, y) [m]")
        self.sigma_obs = float(sigma_obs)
        self.sigma_act = float(sigma_act)
        self.sensing_range = None if sensing_range is None else float(sensing_range)
        if position is not None:
            pos = np.asarray(position, dtype=float).ravel()
            if pos.shape != (2,) or not np.all(np.isfinite(pos)):
                raise ConfigError(f"observer position={position!r}; need two finite numbers (x, y) [m]")
        self.position = None if position is None else np.asarray(position, dtype=float).ravel()
        self.seed = int(seed)
        self.stream = stream
        self.rng = seeding.stream(self.seed, stream)

    @property
    def needs_positions(self) -> bool:
        """Whether :meth:`observe` needs vehicle positions (partial visibility)."""
        return self.sensing_range is not None

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise stream (same seed -> same noise)."""
        if seed is not None:
            self.seed = int(seed)
        self.rng = seeding.stream(self.seed, self.stream)

    def visible(self, positions: np.ndarray) -> np.ndarray:
        """Mask of the vehicles within sensing range; ``positions`` (n, 2) [m]."""
        if self.sensing_range is None:
            return np.ones(len(positions), dtype=bool)
        d = np.asarray(positions, dtype=float).reshape(-1, 2) - self.position
        return np.einsum("ij,ij->i", d, d) <= self.sensing_range**2

    def observe(self, ids: list[str], obs: np.ndarray, act: np.ndarray,
                positions: np.ndarray | None = None) -> ObservedPairs:
        """Noisy pairs of the visible vehicles.

        Args:
            ids: vehicle ids, one per row.
            obs: true observations o_t, shape (n, obs_dim).
            act: true actions a_t, shape (n, act_dim).
            positions: (n, 2) positions [m]; required when a sensing range is set.
        """
        obs = np.asarray(obs, dtype=np.float32)
        act = np.asarray(act, dtype=np.float32)
        n = len(ids)
        if obs.shape[0] != n or act.shape[0] != n:
            raise ValueError(f"observer got {n} ids, {obs.shape[0]} observations, {act.shape[0]} actions")
        if self.sensing_range is not None:
            if positions is None:
                raise ValueError("observer has a sensing range: positions are required")
            if np.shape(positions) != (n, 2):
                raise ValueError(f"observer got {n} ids but positions of shape {np.shape(positions)}; "
                                 f"need ({n}, 2)")
            idx = np.flatnonzero(self.visible(positions))
        else:
            idx = np.arange(n)
        o = obs[idx]
        a = act[idx]
        # noise is drawn for the visible rows only, in one call per array: the stream
        # advances by what was seen, deterministic for a given run
        if self.sigma_obs > 0 and len(idx):
            o = o + self.rng.normal(0.0, self.sigma_obs, size=o.shape).astype(np.float32)
        if self.sigma_act > 0 and len(idx):
            a = a + self.rng.normal(0.0, self.sigma_act, size=a.shape).astype(np.float32)
        return ObservedPairs(ids=[ids[i] for i in idx], obs=o, act=a, index=idx)
