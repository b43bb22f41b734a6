"""Gymnasium env: one RL-controlled ego vehicle among SUMO traffic on the roundabout.

Observation: the ego's o_t (:mod:`charsim.spaces`) followed by the character inputs of
the universal policy, (c_mu, c_sigma) (``expected`` mode) or (c_t, 0) (``sampled``).
Action: normalised (acceleration, lane intent) in [-1, 1]^2. Reward: the character-
weighted sum of the reward components plus the fixed failure/progress terms.

An episode: SUMO starts (or reloads) with the episode seed, background traffic warms up
for ``warmup_s``, the ego enters on a random route and drives until it reaches its exit
(terminated), collides or is teleported (terminated, penalised), or ``max_episode_steps``
decisions pass (truncated). The character is ``options["character"]`` =
``{"mu": [...], "sigma": [...]}`` when given to ``reset``, else sampled from the space.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from charsim import spaces
from charsim.config import ScenarioConfig, as_config
from charsim.errors import ConfigError
from charsim.sim.world import World
from charsim.character import CharacterSpace
from charsim.types import CharacterParams


def parse_character(obj: Any, n: int, space: CharacterSpace | None = None) -> CharacterParams:
    """Character from ``{"mu": [...], "sigma": [...]}`` or a ``CharacterParams``; with a
    ``space`` each value must lie in the scenario's character space (the policy sees it
    clipped to that space, the reward would not be). A family whose sigma is derived
    (poisson: sqrt(mu)) takes ``mu`` alone; a ``sigma`` given with it must be that one."""
    if isinstance(obj, CharacterParams):
        mu, sigma = obj
    elif isinstance(obj, dict) and "mu" in obj:
        extra = sorted(set(obj) - {"mu", "sigma"})
        if extra:
            raise ConfigError(f"character option has unknown keys {extra}; valid: mu, sigma")
        mu, sigma = obj["mu"], obj.get("sigma")
    else:
        raise ConfigError(f"character option must be {{'mu': [..], 'sigma': [..]}}, got {obj!r}")
    derived = space is not None and space.dist.sigma_derived
    try:
        mu = np.asarray(mu, dtype=float)
        sigma = None if sigma is None else np.asarray(sigma, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"character mu={mu!r} sigma={sigma!r}: need {n} numbers each") from None
    if mu.shape != (n,) or (sigma is not None and sigma.shape != (n,)):
        got = "missing" if sigma is None else f"shape {sigma.shape}"
        raise ConfigError(f"character needs {n} values for mu and sigma, got mu of shape "
                          f"{mu.shape} and sigma {got}")
    if not np.isfinite(mu).all() or (sigma is not None and not np.isfinite(sigma).all()):
        raise ConfigError(f"character mu={mu.tolist()} sigma="
                          f"{None if sigma is None else sigma.tolist()}: need finite numbers")
    if derived:
        assert space is not None
        want = np.asarray(space.dist.std(mu, None), dtype=float) if (mu > 0).all() else None
        if sigma is not None and (want is None or not np.allclose(sigma, want, atol=1e-6)):
            raise ConfigError(f"character sigma={sigma.tolist()}: the {space.family} family's "
                              "c_sigma is derived from mu (sqrt(mu)); leave sigma out")
        sigma = want
    if sigma is None:
        sigma = np.zeros(n)
    if (sigma < 0).any():
        raise ConfigError(f"character sigma={sigma.tolist()}: need sigma >= 0")
    if space is not None:
        lo, hi = space.low, space.high
        slo, shi = space.sigma_range()
        if (mu < lo).any() or (mu > hi).any():
            raise ConfigError(f"character mu={mu.tolist()}: outside the scenario's character "
                              f"space, mu in [{lo:g}, {hi:g}] (character.low/high)")
        if not derived and ((sigma < slo).any() or (sigma > shi).any()):
            raise ConfigError(f"character sigma={sigma.tolist()}: outside the scenario's "
                              f"character space, sigma in [{slo:g}, {shi:g}] "
                              "(character.sigma_low/sigma_high)")
    assert sigma is not None
    return CharacterParams(mu, sigma)


def check_render_mode(render_mode: str | None) -> None:
    """The envs render nothing themselves: ``render_mode`` must be None."""
    if render_mode is not None:
        raise ConfigError(f"render_mode={render_mode!r}; this env renders nothing (valid: None). "
                          "Watch a run in sumo-gui (sim.gui: true) or the service's web view")


class RoundaboutEnv(gym.Env):
    """Single-ego roundabout env (registered as ``charsim/Roundabout-v0``).

    Args:
        config: scenario (or a dict of its fields); its demand's controlled share is
            ignored (only the ego is controlled).
        warmup_s: background traffic time before the ego enters [s].
        max_episode_steps: decisions before truncation.
    """

    metadata = {"render_modes": []}

    def __init__(self, config: ScenarioConfig | dict[str, Any] | None = None,
                 warmup_s: float = 20.0, max_episode_steps: int = 600,
                 render_mode: str | None = None) -> None:
        check_render_mode(render_mode)
        self.render_mode = None
        if not (np.isfinite(warmup_s) and warmup_s >= 0):
            raise ConfigError(f"warmup_s={warmup_s}; need a number of seconds >= 0")
        if int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
            raise ConfigError(f"max_episode_steps={max_episode_steps}; need an integer >= 1")
        cfg = as_config(config, source="env config")
        demand = cfg.demand.model_copy(update={"controlled_share": 0.0, "controlled_count": None,
                                               "max_controlled": None})
        self.cfg = cfg.model_copy(update={"demand": demand})
        self.world = World(self.cfg, controller_drives=True)
        n = self.world.space.n
        self.n_char = n
        clo, chi = spaces.character_obs_bounds(n, self.cfg.character.low, self.cfg.character.high,
                                               self.world.space.sigma_range()[1])
        self.observation_space = gym.spaces.Box(
            np.concatenate([spaces.OBS_LOW, clo]), np.concatenate([spaces.OBS_HIGH, chi]),
            dtype=np.float32,
        )
        self.action_space = gym.spaces.Box(spaces.ACTION_LOW, spaces.ACTION_HIGH, dtype=np.float32)
        self.warmup_steps = int(round(warmup_s / self.cfg.sim.step_length))
        self.max_episode_steps = int(max_episode_steps)
        self.ego: str | None = None
        self._last_obs: np.ndarray | None = None
        self._t = 0
        self._over = False
        self._episode = 0

    def _ego_obs(self) -> np.ndarray:
        ob = self.world.observe()
        if self.ego in ob.ids:
            i = ob.ids.index(self.ego)
            o = np.concatenate([ob.obs[i], ob.policy_character[i]]).astype(np.float32)
            self._last_obs = np.clip(o, self.observation_space.low, self.observation_space.high)
        assert self._last_obs is not None
        return self._last_obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31 - 1))
        options = options or {}
        unknown = sorted(set(options) - {"character", "route"})
        if unknown:
            raise ConfigError(f"reset options {unknown} unknown; valid: character, route")
        ch = (parse_character(options["character"], self.n_char, self.world.space)
              if "character" in options else None)
        self.world.start(seed=seed)
        self.world.run_to(self.warmup_steps)
        self.ego = self.world.insert(options.get("route"), controlled=True, character=ch)
        # wait (bounded) until SUMO finds room to insert the ego
        for _ in range(int(60.0 / self.cfg.sim.step_length)):
            if self.ego in self.world.observe().ids:
                break
            self.world.run_to(1)
        else:
            raise ConfigError("the ego vehicle could not enter within 60 s; lower the density")
        self._t = 0
        self._over = False
        obs = self._ego_obs()
        return obs, self._info(None)

    def _info(self, tr: Any) -> dict[str, Any]:
        p = self.world.character_of(self.ego)  # type: ignore[arg-type]
        info: dict[str, Any] = {"vehicle_id": self.ego, "c_mu": p.mu.copy(), "c_sigma": p.sigma.copy()}
        if tr is not None:
            info.update(outcome=tr.outcome[0], reward_components=tr.components[0].copy(),
                        reward_fixed=float(tr.fixed[0]))
        return info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.ego is None:
            raise RuntimeError("call reset() before step()")
        if self._over:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset() "
                               "before step()")
        a = np.asarray(action, dtype=np.float32).reshape(1, spaces.ACTION_DIM)
        self.world.act([self.ego], a)
        tr = self.world.advance()
        self._t += 1
        if self.ego not in tr.ids:  # pragma: no cover - the ego always acts while running
            raise RuntimeError("ego vehicle vanished without an outcome")
        terminated = bool(tr.done[0])
        truncated = (not terminated) and self._t >= self.max_episode_steps
        self._over = terminated or truncated
        obs = self._ego_obs().copy()  # a new array each step, the terminal one too
        return obs, float(tr.reward[0]), terminated, truncated, self._info(tr)

    def close(self) -> None:
        self.world.close()
