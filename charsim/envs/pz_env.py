"""PettingZoo ``ParallelEnv`` over every controlled vehicle of the roundabout.

Agents are the RL-controlled vehicles ``rl_0 .. rl_{max_agents-1}``; they come and go as
vehicles enter and leave. A vehicle's first observation arrives in the step it enters
(reward 0); its last in the step it arrives (terminated), collides or is teleported
(terminated, penalised). When no agent is in the network the env fast-forwards SUMO
until one enters. The episode ends when all ``max_agents`` have finished, or when the
live agents are truncated: after ``max_cycles`` decisions, or when the simulation reaches
the scenario's ``sim.steps`` (its horizon; the fast-forward counts too). Agents that never
entered by then are neither terminated nor truncated.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

from charsim import spaces
from charsim.config import ScenarioConfig, as_config
from charsim.envs.gym_env import check_render_mode
from charsim.errors import ConfigError
from charsim.sim.world import World
from charsim.types import Observation


class RoundaboutParallelEnv(ParallelEnv):
    """All controlled vehicles as agents of one shared (universal) policy.

    Args:
        config: scenario; ``demand.controlled_share`` decides which vehicles are agents.
        max_agents: controlled vehicles per episode.
        max_cycles: decision steps before every live agent is truncated (None: only the
            scenario's ``sim.steps`` ends the episode).
    """

    metadata = {"name": "charsim_roundabout_v0", "render_modes": []}

    def __init__(self, config: ScenarioConfig | dict[str, Any] | None = None,
                 max_agents: int = 8, max_cycles: int | None = None,
                 render_mode: str | None = None) -> None:
        check_render_mode(render_mode)
        self.render_mode = None
        for name, v in (("max_agents", max_agents), ("max_cycles", max_cycles)):
            if v is None and name == "max_cycles":
                continue
            if int(v) != v or v < 1:
                raise ConfigError(f"{name}={v}; need an integer >= 1")
        cfg = as_config(config, source="env config")
        demand = cfg.demand.model_copy(update={"max_controlled": int(max_agents)})
        self.cfg = cfg.model_copy(update={"demand": demand})
        self.world = World(self.cfg, controller_drives=True)
        self.possible_agents = [f"rl_{i}" for i in range(int(max_agents))]
        self.agents: list[str] = []
        self.max_cycles = None if max_cycles is None else int(max_cycles)
        n = self.world.space.n
        clo, chi = spaces.character_obs_bounds(n, self.cfg.character.low, self.cfg.character.high,
                                               self.world.space.sigma_range()[1])
        self._obs_space = gym.spaces.Box(np.concatenate([spaces.OBS_LOW, clo]),
                                         np.concatenate([spaces.OBS_HIGH, chi]), dtype=np.float32)
        self._act_space = gym.spaces.Box(spaces.ACTION_LOW, spaces.ACTION_HIGH, dtype=np.float32)
        self._cycles = 0
        self._seed: int | None = None
        self._episode = 0

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> gym.spaces.Box:
        return self._obs_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> gym.spaces.Box:
        return self._act_space

    def _rows(self, ob: Observation) -> dict[str, np.ndarray]:
        both = np.concatenate([ob.obs, ob.policy_character], axis=1).astype(np.float32)
        both = np.clip(both, self._obs_space.low, self._obs_space.high)
        return {vid: both[i] for i, vid in enumerate(ob.ids)}

    def _wait_for_agents(self) -> Observation:
        ob = self.world.observe()
        while not ob.ids and not self._all_done():
            self.world.run_to(1)
            ob = self.world.observe()
        return ob

    def _all_done(self) -> bool:
        started = self.world._n_rl  # noqa: SLF001 - world counts controlled insertions
        if started < len(self.possible_agents):
            return self.world.finished
        return all(self.world.agents[a].outcome != "running" for a in self.world.agents) or self.world.finished

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._seed = int(seed)
        elif self._seed is None:
            self._seed = self.cfg.sim.seed
        else:
            self._seed += 1
        self.world.start(seed=self._seed)
        self._cycles = 0
        ob = self._wait_for_agents()
        self.agents = list(ob.ids)
        return self._rows(ob), {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]) -> tuple[
        dict[str, np.ndarray], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]
    ]:
        ob = self.world.observe()
        ids = [a for a in ob.ids if a in actions]
        if ids:
            self.world.act(ids, np.stack([np.asarray(actions[a], dtype=np.float32) for a in ids]))
        tr = self.world.advance()
        self._cycles += 1
        nxt = self._wait_for_agents() if all(tr.done) else self.world.observe()
        rows = self._rows(nxt)
        obs: dict[str, np.ndarray] = {}
        rew: dict[str, float] = {}
        term: dict[str, bool] = {}
        trunc: dict[str, bool] = {}
        info: dict[str, dict[str, Any]] = {}
        last = dict(zip(ob.ids, np.clip(np.concatenate([ob.obs, ob.policy_character], axis=1),
                                        self._obs_space.low, self._obs_space.high).astype(np.float32)))
        timeout = ((self.max_cycles is not None and self._cycles >= self.max_cycles)
                   or self.world.finished)
        for i, vid in enumerate(tr.ids):
            obs[vid] = rows.get(vid, last[vid])
            rew[vid] = float(tr.reward[i])
            term[vid] = bool(tr.done[i])
            trunc[vid] = timeout and not term[vid]
            info[vid] = {"outcome": tr.outcome[i], "reward_components": tr.components[i].copy()}
        for vid, o in rows.items():
            if vid not in obs:  # entered during this step
                obs[vid], rew[vid], term[vid], trunc[vid], info[vid] = o, 0.0, False, timeout, {}
        self.agents = [a for a in rows if not (term.get(a) or trunc.get(a))]
        return obs, rew, term, trunc, info

    def close(self) -> None:
        self.world.close()
