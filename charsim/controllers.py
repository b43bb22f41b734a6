"""Controllers: who chooses the controlled vehicles' actions.

A controller maps an :class:`~charsim.types.Observation` (all controlled vehicles of
one step) to normalised actions, shape (n, ACTION_DIM). Register new ones with
``@CONTROLLERS.register("name")``; the trained universal policy plugs in the same way.

Shipped stand-ins (for exercising the loop and as baselines):

- ``sumo``: SUMO's own driver model drives; the world records the realised actions.
- ``keep``: zero acceleration, keep lane.
- ``random``: uniform random actions in [-1, 1]^2 (seeded).
- ``idm``: the Intelligent Driver Model on the observation (own lane leader), keep lane.
- ``policy``: the trained universal policy (:mod:`charsim.policy.controller`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from charsim import seeding, spaces
from charsim.errors import ConfigError
from charsim.registry import Registry
from charsim.types import Observation


class Controller(Protocol):
    """What the session needs of a controller."""

    name: str
    drives: bool  # False: SUMO drives and the world reports realised actions

    def reset(self, seed: int) -> None: ...

    def act(self, ob: Observation) -> np.ndarray: ...


CONTROLLERS: Registry[Callable[..., Controller]] = Registry("controller")


class CharacterBlind:
    """A controller that does not drive by the vehicles' characters (every shipped one but
    the policy): with inference on, its :meth:`warnings` says the accuracy against those
    characters measures nothing. A controller may also have ``warnings(cfg)`` of its own
    (:attr:`Session.warnings <charsim.session.Session.warnings>`)."""

    name: str

    def warnings(self, cfg: Any) -> list[str]:
        d = cfg.demand
        controls = (d.controlled_count > 0 if d.controlled_count is not None
                    else d.controlled_share > 0)
        if not (cfg.inference.enabled and controls):  # attach, replay: no characters to read
            return []
        return [(f"controller '{self.name}' does not drive by the vehicles' characters: the "
                 "inference accuracy against them measures nothing ('policy' does)")]


@CONTROLLERS.register("sumo")
class SumoController(CharacterBlind):
    """SUMO's car-following and lane-change models drive (observation only)."""

    name = "sumo"
    drives = False

    def reset(self, seed: int) -> None:
        pass

    def act(self, ob: Observation) -> np.ndarray:
        return np.zeros((len(ob), spaces.ACTION_DIM), dtype=np.float32)


@CONTROLLERS.register("keep")
class KeepController(CharacterBlind):
    """Hold speed and lane."""

    name = "keep"
    drives = True

    def reset(self, seed: int) -> None:
        pass

    def act(self, ob: Observation) -> np.ndarray:
        return np.zeros((len(ob), spaces.ACTION_DIM), dtype=np.float32)


@CONTROLLERS.register("random")
class RandomController(CharacterBlind):
    """Uniform random actions (seeded from the root seed)."""

    name = "random"
    drives = True

    def __init__(self) -> None:
        self._rng = seeding.stream(0, "controller")

    def reset(self, seed: int) -> None:
        self._rng = seeding.stream(seed, "controller")

    def act(self, ob: Observation) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=(len(ob), spaces.ACTION_DIM)).astype(np.float32)


@CONTROLLERS.register("idm")
class IdmController(CharacterBlind):
    """Intelligent Driver Model (Treiber et al. 2000) computed from the observation.

    a = a_max [1 - (v/v0)^4 - (s*/s)^2],  s* = s0 + v T + v (v - v_lead) / (2 sqrt(a_max b)).
    Keeps its lane (SUMO's strategic lane changes still follow the route).

    Args:
        v0: desired speed [m/s]; T: time headway [s]; s0: jam distance [m];
        a_max: maximum acceleration [m/s^2]; b: comfortable deceleration [m/s^2].
    """

    name = "idm"
    drives = True

    def __init__(self, v0: float = 13.89, T: float = 1.5, s0: float = 2.0,
                 a_max: float = 2.6, b: float = 4.5) -> None:
        self.v0, self.T, self.s0, self.a_max, self.b = v0, T, s0, a_max, b

    def reset(self, seed: int) -> None:
        pass

    def act(self, ob: Observation) -> np.ndarray:
        o = ob.obs
        v = o[:, 0] * spaces.V_REF
        gap = np.maximum(o[:, 8] * spaces.GAP_RANGE, 0.1)
        dv = -o[:, 9] * spaces.V_REF  # approach rate v - v_lead [m/s]
        s_star = self.s0 + np.maximum(0.0, v * self.T + v * dv / (2 * np.sqrt(self.a_max * self.b)))
        free = o[:, 8] >= 1.0
        interaction = np.where(free, 0.0, (s_star / gap) ** 2)
        acc = self.a_max * (1.0 - (v / self.v0) ** 4 - interaction)
        out = np.zeros((len(ob), spaces.ACTION_DIM), dtype=np.float32)
        out[:, 0] = spaces.encode_accel(acc, self.a_max, self.b)
        return out


@CONTROLLERS.register("policy")
def _policy(model: str | None = None, **_: Any) -> Controller:
    """The trained universal policy (``control.model``, default: the shipped one)."""
    from charsim.policy.controller import PolicyController

    return PolicyController(model)


def make_controller(name: str, model: str | None = None) -> Controller:
    """Instantiate a registered controller by name (error lists the valid names).

    Args:
        name: registry name.
        model: model file for controllers that load one (``policy``).
    """
    factory = CONTROLLERS.get(name)
    try:
        return factory(model=model) if name == "policy" else factory()
    except TypeError as exc:
        if exc.__traceback__ is not None and exc.__traceback__.tb_next is None:
            # the call itself failed: the registered factory needs arguments
            raise ConfigError(f"controller {name!r} cannot be made from its name: {exc}; a "
                              "registered controller must take no arguments (pass an "
                              "instance: Session(cfg, controller=...))") from None
        raise
