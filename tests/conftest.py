"""Shared fixtures. libsumo allows one simulation per process: every fixture that
starts a world closes it, and tests never hold two libsumo worlds at once."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import settings

from charsim.config import ScenarioConfig, build_config
from tests.iin_helpers import make_frame
from tests.procs import kill_spawned


# Property tests must not flake in CI: the same examples on every run.
settings.register_profile("charsim", derandomize=True)
settings.load_profile("charsim")


@pytest.fixture(autouse=True)
def _no_spawned_process_outlives_its_test() -> Iterator[None]:
    yield
    kill_spawned()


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


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A tiny IIN trained on data whose pairs carry the character (~1 s; held-out
    mse_ratio 0.03-0.07 over training seeds 0-5, the test needs < 0.5)."""
    from charsim.iin.train import IINTrainConfig, train_iin

    root = tmp_path_factory.mktemp("iin")
    data = root / "train.parquet"
    make_frame([40] * 60, seed=0, easy=True).to_parquet(data)
    out = root / "model"
    cfg = IINTrainConfig(hidden=16, length=20, epochs=6, batches_per_epoch=30, batch=32,
                         val_windows=128, lr=1e-2, noise=0.02, max_minutes=1.0, seed=0)
    reports: list[dict] = []
    summary = train_iin(data, cfg, out, report=reports.append)
    return {"data": data, "out": out, "cfg": cfg, "summary": summary, "reports": reports}
