"""The trained universal policy as a controller (``control.controller: policy``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from charsim import spaces
from charsim.character import CharacterSpace
from charsim.errors import ModelError
from charsim.io import not_there
from charsim.types import Observation

if TYPE_CHECKING:
    from charsim.config import ScenarioConfig

SHIPPED_POLICY = "policy.zip"


def shipped_policy_path() -> Path:
    """Path of the policy that ships in ``charsim.models`` (may not exist in a dev tree)."""
    return Path(str(resources.files("charsim.models") / SHIPPED_POLICY))


def load_policy(path: str | Path | None = None) -> Any:
    """Load an SB3 SAC model (``policy.zip``) for inference on the CPU.

    Raises:
        ModelError: the file is missing, not a model, or made for other spaces.
    """
    from stable_baselines3 import SAC

    p = Path(path) if path is not None else shipped_policy_path()
    why = not_there(p)
    if why:
        hint = "train one with 'charsim train policy'" if path is None else "give a policy.zip"
        if p.is_dir() and (p / "policy.zip").is_file():
            hint = f"its model is '{p / 'policy.zip'}'"
        raise ModelError(f"policy model '{p}' {why}; {hint}")
    try:
        model = SAC.load(p, device="cpu")
    except Exception as exc:  # SB3 raises zipfile/pickle/key errors for foreign files
        raise ModelError(f"policy model '{p}' cannot be loaded: {type(exc).__name__}: {exc}") from None
    want = (spaces.OBS_DIM + 6,)
    got = model.observation_space.shape
    if got != want:
        raise ModelError(f"policy model '{p}' was trained for observations of shape {got}; "
                         f"this charsim produces {want}")
    if model.action_space.shape != (spaces.ACTION_DIM,):
        raise ModelError(f"policy model '{p}' has actions of shape {model.action_space.shape}; "
                         f"need ({spaces.ACTION_DIM},)")
    return model


class PolicyController:
    """Deterministic actions of the universal policy for every controlled vehicle at once.

    Args:
        path: a ``policy.zip``; default: the shipped one.
    """

    name = "policy"
    drives = True

    def __init__(self, path: str | Path | None = None) -> None:
        import torch

        self.model = load_policy(path)
        self.path = path
        self._torch = torch
        self._low = self.model.observation_space.low
        self._high = self.model.observation_space.high
        policy = self.model.policy
        policy.set_training_mode(False)  # once: SB3's predict() walks every module each call
        actor = getattr(policy, "actor", None)
        # SB3's deterministic SAC action is tanh(mu(latent_pi(features))), unscaled to the
        # action space; computed here without predict()'s per-call tensor conversion, mode
        # switch and distribution objects (the same operations: equal actions, tested)
        self._direct = (actor is not None and not getattr(actor, "use_sde", True)
                        and bool(getattr(policy, "squash_output", False)))

    def reset(self, seed: int) -> None:
        pass

    def character_space(self) -> CharacterSpace:
        """The character box the policy was trained on, from the bounds of its character
        inputs (the last 2N of its observation space: c_mu, then c_sigma)."""
        n = (len(self._low) - spaces.OBS_DIM) // 2
        return CharacterSpace(n=n, low=float(self._low[-2 * n]), high=float(self._high[-2 * n]),
                              sigma_high=float(self._high[-1]))

    def warnings(self, cfg: ScenarioConfig) -> list[str]:
        """One line if the scenario's characters reach outside the box the policy was
        trained on (it sees them clipped to that box)."""
        mine, trained = cfg.character.space(), self.character_space()
        if not mine.beyond(trained):
            return []
        return [(f"the scenario's characters ({mine.box_text()}) reach outside the box the "
                 f"policy was trained on ({trained.box_text()}): it drives a character beyond "
                 "that box as if it were at the box's edge")]

    def inputs(self, ob: Observation) -> np.ndarray:
        """The policy input rows: o_t followed by the character inputs, clipped to the space."""
        x = np.concatenate([ob.obs, ob.policy_character], axis=1).astype(np.float32)
        return np.clip(x, self._low, self._high)

    def act(self, ob: Observation) -> np.ndarray:
        if not len(ob):
            return np.zeros((0, spaces.ACTION_DIM), dtype=np.float32)
        return self.act_rows(self.inputs(ob))

    def act_rows(self, x: np.ndarray) -> np.ndarray:
        """Deterministic actions of policy input rows :meth:`inputs` made, (M, ACTION_DIM)."""
        torch = self._torch
        if not self._direct:
            with torch.no_grad():
                a, _ = self.model.predict(x, deterministic=True)
            return np.asarray(a, dtype=np.float32).reshape(len(x), spaces.ACTION_DIM)
        policy = self.model.policy
        actor = policy.actor
        with torch.no_grad():
            features = actor.extract_features(torch.as_tensor(x), actor.features_extractor)
            a = torch.tanh(actor.mu(actor.latent_pi(features))).numpy()
        a = policy.unscale_action(a)
        return np.asarray(a, dtype=np.float32).reshape(len(x), spaces.ACTION_DIM)
