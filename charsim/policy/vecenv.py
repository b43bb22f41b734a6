"""A Stable-Baselines3 ``VecEnv`` view of the multi-vehicle world (parameter sharing).

One simulation, ``slots`` controlled vehicles at a time: each VecEnv index is a *slot*
that holds one controlled vehicle from the moment it enters until it leaves, then the
next vehicle that enters. Every vehicle's transitions are experience for the one shared
(universal) policy, as in paper Algorithm 1 with many agents per episode.

A slot without a vehicle is *idle*: it returns a zero observation and
``info["idle"] = True``; :class:`SlotReplayBuffer` drops those transitions (and the
first one of a slot that just received a vehicle, whose previous observation was idle),
so the buffer only ever holds real (o, a, r, o') of a vehicle.

Each "episode" of the VecEnv is one simulation of ``sim.steps`` steps with a density
drawn from ``densities`` (so the safety term binds in some and not in others); when it
ends, the vehicles still driving are truncated (``TimeLimit.truncated``) and a new
simulation starts with the next seed.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from charsim import seeding, spaces
from charsim.config import ScenarioConfig
from charsim.sim.world import World


def policy_spaces(cfg: ScenarioConfig) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """Observation (o_t followed by the character inputs) and action spaces of the policy."""
    ch = cfg.character
    clo, chi = spaces.character_obs_bounds(3, ch.low, ch.high, ch.space().sigma_range()[1])
    obs = gym.spaces.Box(np.concatenate([spaces.OBS_LOW, clo]), np.concatenate([spaces.OBS_HIGH, chi]),
                         dtype=np.float32)
    act = gym.spaces.Box(spaces.ACTION_LOW, spaces.ACTION_HIGH, dtype=np.float32)
    return obs, act


class SlotVecEnv(VecEnv):
    """SB3 VecEnv whose envs are vehicle slots of one running SUMO world.

    Args:
        cfg: scenario; ``demand.controlled_count`` is set to ``slots``.
        slots: controlled vehicles at a time (= ``num_envs``).
        densities: arrival rates to draw per simulation [veh/h per entry]; default the
            scenario's.
        seed: root seed of the sequence of simulations.
    """

    def __init__(self, cfg: ScenarioConfig, slots: int = 32, densities: Sequence[float] | None = None,
                 seed: int = 0) -> None:
        demand = cfg.demand.model_copy(update={"controlled_count": int(slots), "max_controlled": None})
        self.cfg = cfg.model_copy(update={"demand": demand})
        self.densities = list(densities) if densities else [cfg.demand.density]
        obs_space, act_space = policy_spaces(self.cfg)
        self.render_mode = None
        super().__init__(int(slots), obs_space, act_space)
        self.world = World(self.cfg, controller_drives=True)
        self._seed = int(seed)
        self._episode = -1
        self._rng = seeding.stream(seed, "vecenv")
        self._slot: list[str | None] = [None] * self.num_envs
        self._slot_of: dict[str, int] = {}
        self._returns: dict[str, float] = {}
        self._lengths: dict[str, int] = {}
        self._actions: np.ndarray | None = None
        self._t0 = time.time()
        self.completed: list[dict[str, Any]] = []  # one record per finished vehicle
        self.density = self.densities[0]

    # ---------------------------------------------------------------- helpers
    def _new_simulation(self) -> None:
        self._episode += 1
        self.density = float(self.densities[int(self._rng.integers(len(self.densities)))])
        demand = self.world.cfg.demand.model_copy(update={"density": self.density})
        self.world.cfg = self.world.cfg.model_copy(update={"demand": demand})
        self.world.start(seed=self._seed * 100_003 + self._episode)
        self._slot = [None] * self.num_envs
        self._slot_of.clear()
        ob = self.world.observe()
        while not ob.ids and not self.world.finished:
            self.world.run_to(1)
            ob = self.world.observe()

    def _assign(self) -> None:
        ob = self.world.observe()
        free = [i for i, v in enumerate(self._slot) if v is None]
        for vid in ob.ids:
            if vid not in self._slot_of and free:
                i = free.pop(0)
                self._slot[i] = vid
                self._slot_of[vid] = i
                self._returns[vid] = 0.0
                self._lengths[vid] = 0

    def _obs(self) -> np.ndarray:
        ob = self.world.observe()
        out = np.zeros((self.num_envs, self.observation_space.shape[0]), dtype=np.float32)
        if len(ob):
            both = np.concatenate([ob.obs, ob.policy_character], axis=1)
            for r, vid in enumerate(ob.ids):
                i = self._slot_of.get(vid)
                if i is not None:
                    out[i] = both[r]
        np.clip(out, self.observation_space.low, self.observation_space.high, out=out)
        return out

    # ---------------------------------------------------------------- VecEnv API
    def reset(self) -> np.ndarray:
        self._new_simulation()
        self._assign()
        return self._obs()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float32)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        assert self._actions is not None, "step_async first"
        n = self.num_envs
        rewards = np.zeros(n, dtype=np.float32)
        dones = np.zeros(n, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(n)]
        prev_obs = self._obs()
        acting = [(i, v) for i, v in enumerate(self._slot) if v is not None]
        for i in range(n):
            if self._slot[i] is None:
                infos[i]["idle"] = True
        if acting:
            self.world.act([v for _, v in acting], self._actions[[i for i, _ in acting]])
        tr = self.world.advance()
        row = {vid: k for k, vid in enumerate(tr.ids)}
        for i, vid in acting:
            k = row.get(vid)
            if k is None:  # pragma: no cover - a slot's vehicle always acts
                infos[i]["idle"] = True
                continue
            rewards[i] = tr.reward[k]
            self._returns[vid] += float(tr.reward[k])
            self._lengths[vid] += 1
            if tr.done[k]:
                dones[i] = True
                infos[i]["terminal_observation"] = prev_obs[i]
                infos[i]["outcome"] = tr.outcome[k]
                self._finish(i, vid, tr.outcome[k], infos[i])
        if self.world.finished:
            # end of this simulation: truncate the vehicles still driving, start the next
            last = self._obs()
            for i, vid in enumerate(self._slot):
                if vid is not None and not dones[i]:
                    dones[i] = True
                    infos[i]["terminal_observation"] = last[i]
                    infos[i]["TimeLimit.truncated"] = True
                    self._finish(i, vid, "unfinished", infos[i])
            self._new_simulation()
        # slots that were idle at the start keep info["idle"] even if a vehicle arrives now:
        # their transition had no real previous observation
        self._assign()
        return self._obs(), rewards, dones, infos

    def _finish(self, i: int, vid: str, outcome: str, info: dict[str, Any]) -> None:
        ret, length = self._returns.pop(vid, 0.0), self._lengths.pop(vid, 0)
        info["episode"] = {"r": ret, "l": length, "t": round(time.time() - self._t0, 6)}
        self.completed.append({"vehicle_id": vid, "outcome": outcome, "return": ret, "length": length,
                               "density": self.density, "sim": self._episode})
        self._slot[i] = None
        self._slot_of.pop(vid, None)

    def close(self) -> None:
        self.world.close()

    # ---------------------------------------------------------------- VecEnv boilerplate
    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *args: Any, indices: Any = None, **kwargs: Any) -> list[Any]:
        return [getattr(self, method_name)(*args, **kwargs)] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def seed(self, seed: int | None = None) -> list[int | None]:  # type: ignore[override]
        if seed is not None:
            self._seed = int(seed)
            self._rng = seeding.stream(seed, "vecenv")
        return [seed] * self.num_envs


class SlotReplayBuffer(ReplayBuffer):
    """Replay buffer that keeps only real vehicle transitions of a :class:`SlotVecEnv`.

    Stored flat (as one env), so idle slots cost no memory and sampling is uniform over
    real transitions.
    """

    def __init__(self, buffer_size: int, observation_space: gym.spaces.Space, action_space: gym.spaces.Space,
                 device: Any = "auto", n_envs: int = 1, optimize_memory_usage: bool = False,
                 handle_timeout_termination: bool = True) -> None:
        super().__init__(buffer_size, observation_space, action_space, device=device, n_envs=1,
                         optimize_memory_usage=optimize_memory_usage,
                         handle_timeout_termination=handle_timeout_termination)

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
            done: np.ndarray, infos: list[dict[str, Any]]) -> None:
        for i, info in enumerate(infos):
            if info.get("idle"):
                continue
            super().add(obs[i:i + 1], next_obs[i:i + 1], action[i:i + 1], reward[i:i + 1],
                        done[i:i + 1], [info])
