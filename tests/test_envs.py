"""Gymnasium and PettingZoo envs pass the official API checkers and behave as documented."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from charsim import spaces
from charsim.envs import ENV_ID, RoundaboutEnv, RoundaboutParallelEnv
from charsim.errors import ConfigError


@pytest.fixture
def env():
    e = RoundaboutEnv({"sim": {"steps": 100000}, "demand": {"density": 400}}, max_episode_steps=150)
    yield e
    e.close()


def test_gym_env_passes_check_env(env) -> None:
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (spaces.OBS_DIM + 6,)
    assert env.action_space.shape == (2,)


def test_gym_make_registered_id() -> None:
    e = gym.make(ENV_ID, config={"sim": {"steps": 100000}}, max_episode_steps=20)
    try:
        obs, info = e.reset(seed=1)
        assert e.observation_space.contains(obs)
        assert info["vehicle_id"].startswith("rl_")
    finally:
        e.close()


def test_reset_with_seed_is_deterministic_and_character_option_is_used(env) -> None:
    ch = {"mu": [0.2, 0.7, 0.4], "sigma": [0.05, 0.0, 0.1]}
    o1, _ = env.reset(seed=5, options={"character": ch})
    traj1 = [env.step(np.array([0.3, 0.0], np.float32))[0] for _ in range(30)]
    o2, info = env.reset(seed=5, options={"character": ch})
    traj2 = [env.step(np.array([0.3, 0.0], np.float32))[0] for _ in range(30)]
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(np.array(traj1), np.array(traj2))
    np.testing.assert_allclose(o1[-6:], np.r_[ch["mu"], ch["sigma"]], rtol=1e-6)
    np.testing.assert_allclose(info["c_mu"], ch["mu"])


def test_episode_ends_with_outcome_and_reward_adds_up(env) -> None:
    env.reset(seed=2)
    total, steps = 0.0, 0
    while True:
        obs, r, term, trunc, info = env.step(np.array([0.5, 0.0], np.float32))
        w = env.world.momentary_of(info["vehicle_id"])
        assert r == pytest.approx(float(np.dot(w, info["reward_components"]) + info["reward_fixed"]))
        total += r
        steps += 1
        if term or trunc:
            break
    assert (term and info["outcome"] in ("arrived", "collision", "teleport")) or (trunc and steps == 150)


def test_bad_character_option_is_rejected(env) -> None:
    with pytest.raises(ConfigError, match="3 values"):
        env.reset(seed=0, options={"character": {"mu": [0.1, 0.2], "sigma": [0, 0]}})
    # outside the scenario's box [0, 1]^3 x [0, 0.2]^3: the policy would see it clipped
    for ch in ({"mu": [5, 5, 5], "sigma": [0, 0, 0]}, {"mu": [0.5, 0.5, 0.5], "sigma": [0.3, 0, 0]}):
        with pytest.raises(ConfigError, match=r"outside the scenario's character space"):
            env.reset(seed=0, options={"character": ch})


def test_step_after_the_end_says_reset_and_every_observation_is_a_new_array(env) -> None:
    obs0, _ = env.reset(seed=2)
    seen = [obs0]
    while True:
        obs, _, term, trunc, _ = env.step(np.array([0.5, 0.0], np.float32))
        assert all(obs is not o for o in seen)  # the terminal one too
        seen.append(obs)
        if term or trunc:
            break
    with pytest.raises(RuntimeError, match=r"episode has ended .* call reset\(\)"):
        env.step(np.array([0.5, 0.0], np.float32))
    env.reset(seed=3)  # and a reset starts the next one
    env.step(np.array([0.0, 0.0], np.float32))


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"max_episode_steps": 0}, "max_episode_steps=0"), ({"warmup_s": -5}, "warmup_s=-5"),
])
def test_bad_env_arguments_are_config_errors(kwargs: dict, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        RoundaboutEnv({}, **kwargs)
    with pytest.raises(ConfigError, match="max_agents=0"):
        RoundaboutParallelEnv({}, max_agents=0)


def test_parallel_env_passes_api_test_and_agents_come_and_go() -> None:
    pz = RoundaboutParallelEnv({"demand": {"controlled_share": 0.6, "density": 600}}, max_agents=6)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            parallel_api_test(pz, num_cycles=3000)
        assert not [w for w in caught if "agent" in str(w.message).lower()]
        obs, _ = pz.reset(seed=3)
        seen, max_live, ended = set(obs), len(obs), set()
        for _ in range(3000):
            acts = {a: pz.action_space(a).sample() for a in pz.agents}
            obs, rew, term, trunc, info = pz.step(acts)
            seen |= set(obs)
            ended |= {a for a in term if term[a] or trunc[a]}
            max_live = max(max_live, len(pz.agents))
            for a, o in obs.items():
                assert pz.observation_space(a).contains(o)
            if not pz.agents:
                break
        assert len(seen) == 6 and ended == seen
        assert max_live >= 2
    finally:
        pz.close()


def test_a_poisson_character_reaches_the_policy_with_its_derived_sigma() -> None:
    """poisson's c_sigma is sqrt(c_mu), up to 1 here: the observation must carry it, not
    clip it to character.sigma_high (ignored by that family)."""
    cfg = {"sim": {"steps": 100000}, "character": {"family": "poisson", "low": 0.1, "high": 1.0}}
    e = RoundaboutEnv(cfg, max_episode_steps=5)
    try:
        assert e.observation_space.high[-1] == pytest.approx(1.0)
        obs, info = e.reset(seed=0)
        np.testing.assert_allclose(obs[-3:], info["c_sigma"], rtol=1e-6)
        assert max(info["c_sigma"]) > 0.2
        mu = [0.9, 0.5, 0.5]
        obs, info = e.reset(seed=0, options={"character": {"mu": mu}})
        np.testing.assert_allclose(info["c_sigma"], np.sqrt(mu), rtol=1e-9)
        np.testing.assert_allclose(obs[-3:], np.sqrt(mu), rtol=1e-6)
        e.reset(seed=0, options={"character": {"mu": mu, "sigma": np.sqrt(mu).tolist()}})
        with pytest.raises(ConfigError, match=r"derived from mu .*leave sigma out"):
            e.reset(seed=0, options={"character": {"mu": mu, "sigma": [0.1, 0.1, 0.1]}})
    finally:
        e.close()
    pz = RoundaboutParallelEnv({**cfg, "demand": {"controlled_share": 1.0}}, max_agents=2)
    try:
        obs, _ = pz.reset(seed=1)
        for _ in range(200):
            if obs:
                break
            obs = pz.step({})[0]
        for a, o in obs.items():
            np.testing.assert_allclose(o[-3:], np.sqrt(pz.world.agents[a].params.mu), rtol=1e-6)
    finally:
        pz.close()


def test_reset_options_and_render_mode_are_checked(env) -> None:
    with pytest.raises(ConfigError, match=r"reset options \['charcter'\] unknown; valid: character, route"):
        env.reset(seed=0, options={"charcter": {"mu": [0.5] * 3}})
    with pytest.raises(ConfigError, match=r"unknown keys \['sigma_'\]"):
        env.reset(seed=0, options={"character": {"mu": [0.5] * 3, "sigma_": [0.1] * 3}})
    with pytest.raises(ConfigError, match=r"mu of shape \(1, 3\)"):
        env.reset(seed=0, options={"character": {"mu": [[0.5] * 3]}})
    _, info = env.reset(seed=0, options={"character": {"mu": [0.5] * 3, "sigma": None}})
    np.testing.assert_array_equal(info["c_sigma"], [0.0, 0.0, 0.0])  # no sigma: a Dirac
    e = gym.make(ENV_ID, config={"sim": {"steps": 100000}}, render_mode=None)
    e.close()
    for make in (lambda: RoundaboutEnv({}, render_mode="human"),
                 lambda: RoundaboutParallelEnv({}, render_mode="rgb_array")):
        with pytest.raises(ConfigError, match=r"render_mode='(human|rgb_array)'; this env renders nothing"):
            make()


def test_the_parallel_env_ends_at_the_scenarios_horizon_by_default() -> None:
    pz = RoundaboutParallelEnv({"sim": {"steps": 300}, "demand": {"controlled_share": 0.5,
                                                                   "density": 800}}, max_agents=50)
    try:
        assert pz.max_cycles is None
        obs, _ = pz.reset(seed=2)
        truncated: set[str] = set()
        while pz.agents:
            obs, _, term, trunc, _ = pz.step({a: np.zeros(2, np.float32) for a in pz.agents})
            truncated |= {a for a in trunc if trunc[a]}
        assert pz.world.step_count == 300
        assert truncated and all(pz.world.agents[a].outcome == "running" for a in truncated)
    finally:
        pz.close()
    pz = RoundaboutParallelEnv({"demand": {"controlled_share": 0.5, "density": 800}},
                               max_agents=50, max_cycles=40)
    try:
        pz.reset(seed=2)
        n = 0
        while pz.agents:
            pz.step({a: np.zeros(2, np.float32) for a in pz.agents})
            n += 1
        assert n == 40
    finally:
        pz.close()
