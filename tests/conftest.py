"""Shared fixtures. libsumo allows one simulation per process: every fixture that
starts a world closes it, and tests never hold two libsumo worlds at once."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import settings

from charsim.config import ScenarioConfig, build_config


# Property tests must not flake in CI: the same examples on every run.
settings.register_profile("charsim", derandomize=True)
settings.load_profile("charsim")


def make_cfg(**sections: Any) -> ScenarioConfig:
    """A scenario from nested dicts, e.g. make_cfg(sim={"steps": 100})."""
    return build_config(sections)


@pytest.fixture
def world_factory() -> Iterator[Any]:
    """Create started worlds and close them all at teardown."""
    from charsim.sim.world import World

    made: list[World] = []

    def make(cfg: ScenarioConfig, drives: bool = True) -> World:
        w = World(cfg, controller_drives=drives)
        made.append(w)
        return w.start()

    yield make
    for w in made:
        w.close()
