"""Scenario config: defaults, YAML round trip, and one-line errors that name the bad key/value."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml

from charsim.character import CharacterSpace
from charsim.config import (
    CharacterConfig,
    ScenarioConfig,
    build_config,
    example_scenarios,
    load_config,
    override,
    resolve_scenario,
)
from charsim.errors import CharsimError, ConfigError


def _write(tmp_path: Path, text: str, name: str = "scenario.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _one_line(exc: pytest.ExceptionInfo[BaseException]) -> str:
    msg = str(exc.value)
    assert msg.strip() and "\n" not in msg.strip(), f"message is not one line: {msg!r}"
    return msg


def _rejected(data: dict) -> str:
    """The one-line ConfigError message build_config gives for ``data``."""
    with pytest.raises(ConfigError) as exc:
        build_config(data)
    return _one_line(exc)


# ---------------------------------------------------------------------------- defaults


def test_config_error_is_a_value_error_and_charsim_error() -> None:
    assert issubclass(ConfigError, ValueError)
    assert issubclass(ConfigError, CharsimError)


def test_defaults_are_valid_and_have_documented_values() -> None:
    cfg = ScenarioConfig()
    assert build_config() == cfg
    assert build_config({}) == cfg
    assert cfg.sim.backend == "libsumo" and cfg.sim.gui is False
    assert cfg.sim.step_length == pytest.approx(0.1)
    assert cfg.sim.steps == 1200
    assert cfg.sim.seed == 0
    assert cfg.demand.density == pytest.approx(400.0)
    assert cfg.demand.total_density is None
    assert cfg.demand.controlled_share == pytest.approx(0.3)
    assert (cfg.character.low, cfg.character.high) == (0.0, 1.0)
    assert cfg.character.sigma_low <= cfg.character.sigma_high
    assert cfg.control.controller == "sumo"
    assert cfg.reward.components == ["speed", "safety", "comfort"]
    assert cfg.action_repeat == 1  # default: decide every simulation step


def test_default_decision_every_step_for_any_step_length() -> None:
    for step in (0.05, 0.3, 1.0):
        assert build_config({"sim": {"step_length": step}}).action_repeat == 1


def test_defaults_to_yaml_round_trips(tmp_path: Path) -> None:
    cfg = ScenarioConfig()
    text = cfg.to_yaml()
    data = yaml.safe_load(text)
    assert set(data) == {"name", "net", "vtypes", "sim", "demand", "character", "control", "reward",
                         "observer", "inference"}
    assert build_config(data) == cfg
    assert load_config(_write(tmp_path, text)) == cfg


def test_non_default_config_round_trips_through_yaml_file(tmp_path: Path) -> None:
    cfg = build_config({
        "name": "custom",
        "net": "/some/where/net.net.xml",
        "sim": {"step_length": 0.2, "steps": 77, "seed": 12345, "backend": "traci", "gui": True},
        "demand": {"density": 123.5, "total_density": 900.0, "controlled_share": 0.75,
                   "controlled_count": 4},
        "character": {"family": "gaussian", "low": -1.0, "high": 2.5, "sigma_low": 0.05,
                      "sigma_high": 0.4, "mode": "sampled", "resample_s": 2.0},
        "control": {"controller": "random", "decision_interval": 0.6, "guard": "full"},
        "reward": {"time_gap_ref": 1.0, "time_gap_max": 4.0},
    })
    assert cfg.action_repeat == 3
    back = load_config(_write(tmp_path, cfg.to_yaml()))
    assert back == cfg
    assert back.sim.seed == 12345 and back.demand.total_density == pytest.approx(900.0)
    assert back.character.high == pytest.approx(2.5)


@pytest.mark.parametrize("text", ["", "# only a comment\n", "---\n"])
def test_empty_yaml_file_is_refused_with_the_way_to_defaults(tmp_path: Path, text: str) -> None:
    # an empty file is a truncated or wrong file far more often than a wish for the field
    # defaults (which are not the shipped 'default' scenario either): refuse, say how
    with pytest.raises(ConfigError) as exc:
        load_config(_write(tmp_path, text))
    msg = _one_line(exc)
    assert "is empty" in msg and "{}" in msg and str(tmp_path) in msg


def test_braces_yaml_file_gives_the_field_defaults(tmp_path: Path) -> None:
    assert load_config(_write(tmp_path, "{}\n")) == ScenarioConfig()


def test_yaml_values_are_applied(tmp_path: Path) -> None:
    p = _write(tmp_path, "sim:\n  seed: 7\n  steps: 30\ndemand:\n  density: 250\n")
    cfg = load_config(p)
    assert (cfg.sim.seed, cfg.sim.steps) == (7, 30)
    assert cfg.demand.density == pytest.approx(250.0)
    # untouched sections keep their defaults
    assert cfg.character == ScenarioConfig().character


# ---------------------------------------------------------------------------- unknown keys


def test_unknown_top_level_key_is_named() -> None:
    msg = _rejected({"simm": {"seed": 1}})
    assert "unknown key" in msg and "'simm'" in msg


def test_unknown_nested_key_is_named_with_its_section() -> None:
    msg = _rejected({"sim": {"stepp_length": 0.1}})
    assert "sim.stepp_length" in msg


def test_unknown_key_in_file_names_file_and_key(tmp_path: Path) -> None:
    p = _write(tmp_path, "demand:\n  densty: 300\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = _one_line(exc)
    assert str(p) in msg and "demand.densty" in msg


# ---------------------------------------------------------------------------- file problems


def test_malformed_yaml_names_file_and_line(tmp_path: Path) -> None:
    p = _write(tmp_path, "sim:\n  steps: 10\n  seed: a: b\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = _one_line(exc)
    assert str(p) in msg
    assert "not valid YAML" in msg
    assert "line 3" in msg


def test_yaml_list_is_not_a_mapping(tmp_path: Path) -> None:
    p = _write(tmp_path, "- sim\n- demand\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = _one_line(exc)
    assert str(p) in msg and "mapping" in msg and "list" in msg


def test_yaml_scalar_is_not_a_mapping(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="mapping"):
        load_config(_write(tmp_path, "just a string\n"))


def test_missing_file(tmp_path: Path) -> None:
    p = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = _one_line(exc)
    assert str(p) in msg and "does not exist" in msg


def test_section_that_is_not_a_mapping_is_named() -> None:
    with pytest.raises(ConfigError) as exc:
        build_config({"sim": 5})
    assert "sim" in _one_line(exc)


def test_binary_file_is_a_config_error_naming_the_file(tmp_path: Path) -> None:
    p = tmp_path / "binary.yaml"
    p.write_bytes(b"\xff\xfe\x00sim: {}\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert str(p) in str(exc.value)


# ---------------------------------------------------------------------------- values


def test_negative_density_names_key_and_value() -> None:
    msg = _rejected({"demand": {"density": -5}})
    assert "demand.density" in msg and "-5" in msg


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_non_finite_density_rejected(value: float) -> None:
    msg = _rejected({"demand": {"density": value}})
    assert "demand.density" in msg
    assert repr(value).lower().lstrip("-") in msg.lower()


def test_nan_density_from_yaml_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as exc:
        load_config(_write(tmp_path, "demand:\n  density: .nan\n"))
    msg = _one_line(exc)
    assert "demand.density" in msg and "nan" in msg


@pytest.mark.parametrize(("key", "value"), [("density", 1e12), ("density", 20_000.5),
                                            ("total_density", 1e9)])
def test_density_beyond_any_roads_capacity_rejected(key: str, value: float) -> None:
    # such arrivals only queue before the entries: memory and each step's insertion work
    # would grow without bound (a service session hung at density 1e12)
    msg = _rejected({"demand": {key: value}})
    assert f"demand.{key}" in msg and "less than or equal" in msg


def test_densest_valid_demand_accepted() -> None:
    cfg = build_config({"demand": {"density": 20_000, "total_density": 200_000}})
    assert (cfg.demand.density, cfg.demand.total_density) == (20_000, 200_000)


def test_nan_total_density_rejected() -> None:
    with pytest.raises(ConfigError, match="total_density"):
        build_config({"demand": {"total_density": math.nan}})


@pytest.mark.parametrize(("low", "high"), [(0.8, 0.2), (0.5, 0.5)])
def test_character_bounds_low_ge_high(low: float, high: float) -> None:
    msg = _rejected({"character": {"low": low, "high": high}})
    assert "character" in msg
    assert str(low) in msg and str(high) in msg


def test_character_non_finite_bound_rejected() -> None:
    with pytest.raises(ConfigError) as exc:
        build_config({"character": {"high": math.inf}})
    assert "high" in _one_line(exc)


def test_sigma_low_above_sigma_high() -> None:
    msg = _rejected({"character": {"sigma_low": 0.3, "sigma_high": 0.1}})
    assert "sigma_low=0.3" in msg and "sigma_high=0.1" in msg


def test_negative_sigma_low_rejected() -> None:
    with pytest.raises(ConfigError, match="sigma_low"):
        build_config({"character": {"sigma_low": -0.1}})


@pytest.mark.parametrize("value", [0, 0.0, -0.1])
def test_step_length_must_be_positive(value: float) -> None:
    msg = _rejected({"sim": {"step_length": value}})
    assert "sim.step_length" in msg and str(value) in msg


def test_step_length_above_one_second_rejected() -> None:
    with pytest.raises(ConfigError, match="sim.step_length"):
        build_config({"sim": {"step_length": 1.5}})


@pytest.mark.parametrize(("interval", "step"), [(0.15, 0.1), (0.05, 0.1), (0.25, 0.2)])
def test_decision_interval_must_be_multiple_of_step_length(interval: float, step: float) -> None:
    msg = _rejected({"sim": {"step_length": step}, "control": {"decision_interval": interval}})
    assert "decision_interval" in msg and str(interval) in msg
    assert "step_length" in msg and str(step) in msg


@pytest.mark.parametrize(("interval", "step", "repeat"), [(0.1, 0.1, 1), (0.3, 0.1, 3),
                                                          (0.5, 0.05, 10), (1.0, 0.2, 5)])
def test_decision_interval_multiples_accepted(interval: float, step: float, repeat: int) -> None:
    cfg = build_config({"sim": {"step_length": step}, "control": {"decision_interval": interval}})
    assert cfg.action_repeat == repeat


def test_gui_needs_traci() -> None:
    msg = _rejected({"sim": {"gui": True}})
    assert "gui" in msg and "traci" in msg
    cfg = build_config({"sim": {"gui": True, "backend": "traci"}})
    assert cfg.sim.gui is True and cfg.sim.backend == "traci"


def test_bad_backend_lists_valid_names() -> None:
    msg = _rejected({"sim": {"backend": "sumo-rl"}})
    assert "sumo-rl" in msg and "libsumo" in msg and "traci" in msg


def test_reward_needs_three_components() -> None:
    with pytest.raises(ConfigError, match="3"):
        build_config({"reward": {"components": ["speed", "safety"]}})


def test_time_gap_ref_below_max() -> None:
    msg = _rejected({"reward": {"time_gap_ref": 7.0, "time_gap_max": 6.0}})
    assert "7.0" in msg and "6.0" in msg


def test_controlled_share_above_one_rejected() -> None:
    msg = _rejected({"demand": {"controlled_share": 1.5}})
    assert "demand.controlled_share" in msg and "1.5" in msg


def test_error_from_file_names_the_file(tmp_path: Path) -> None:
    p = _write(tmp_path, "sim:\n  steps: 0\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = _one_line(exc)
    assert str(p) in msg and "sim.steps" in msg and "0" in msg


# ---------------------------------------------------------------------------- override


def test_override_applies_dotted_keys_and_skips_none() -> None:
    base = ScenarioConfig()
    cfg = override(base, **{"sim.seed": 3, "demand.density": 800.0, "sim.steps": None,
                            "net": "x.net.xml", "control.controller": None})
    assert cfg.sim.seed == 3
    assert cfg.demand.density == pytest.approx(800.0)
    assert cfg.net == "x.net.xml"
    assert cfg.sim.steps == base.sim.steps  # None skipped
    assert cfg.control.controller == base.control.controller
    # the input config is not mutated
    assert base.sim.seed == 0 and base.net is None
    assert override(base) == base
    assert override(base, **{"sim.seed": None}) == base


def test_override_revalidates_field_bounds() -> None:
    with pytest.raises(ConfigError) as exc:
        override(ScenarioConfig(), **{"demand.density": -5})
    msg = _one_line(exc)
    assert "demand.density" in msg and "-5" in msg


def test_override_revalidates_cross_field_rules() -> None:
    held = build_config({"control": {"decision_interval": 0.2}})
    assert held.action_repeat == 2
    with pytest.raises(ConfigError, match="decision_interval"):
        override(held, **{"sim.step_length": 0.3})
    assert override(held, **{"sim.step_length": 0.05}).action_repeat == 4
    with pytest.raises(ConfigError, match="traci"):
        override(ScenarioConfig(), **{"sim.gui": True})
    with pytest.raises(ConfigError) as exc:
        override(ScenarioConfig(), **{"character.low": 2.0})
    assert "2.0" in str(exc.value) and "1.0" in str(exc.value)


def test_override_unknown_leaf_key_is_named() -> None:
    with pytest.raises(ConfigError) as exc:
        override(ScenarioConfig(), **{"sim.stepp_length": 0.2})
    assert "sim.stepp_length" in _one_line(exc)


@pytest.mark.parametrize("key", ["simm.seed", "name.x"])
def test_override_unknown_section_is_a_config_error(key: str) -> None:
    with pytest.raises(ConfigError) as exc:
        override(ScenarioConfig(), **{key: 1})
    assert key.split(".")[0] in str(exc.value)


# ---------------------------------------------------------------------------- shipped


def test_example_scenarios_are_shipped() -> None:
    ex = example_scenarios()
    assert {"default", "dense", "traci"} <= set(ex)
    for path in ex.values():
        assert path.suffix == ".yaml" and path.is_file()


@pytest.mark.parametrize("name", sorted(example_scenarios()))
def test_every_shipped_scenario_loads_and_round_trips(name: str, tmp_path: Path) -> None:
    cfg = load_config(example_scenarios()[name])
    assert isinstance(cfg, ScenarioConfig)
    assert cfg.name == name
    assert load_config(_write(tmp_path, cfg.to_yaml())) == cfg


@pytest.mark.parametrize("name", sorted(example_scenarios()))
def test_every_shipped_scenario_spells_out_every_field(name: str) -> None:
    """The README: `cp charsim/scenarios/default.yaml my.yaml  # every field spelled out`;
    four fields added since (sim.order, sim.client_timeout, observer.targets,
    inference.gui_colour) were missing from all three."""
    raw = yaml.safe_load(example_scenarios()[name].read_text())

    def missing(have: dict, want: dict, pre: str = "") -> list[str]:
        out = []
        for k, v in want.items():
            if k not in have:
                out.append(pre + k)
            elif isinstance(v, dict) and isinstance(have[k], dict) and k != "vtypes":
                out += missing(have[k], v, f"{pre}{k}.")
        return out

    assert missing(raw, ScenarioConfig().model_dump(mode="json")) == []


def test_shipped_scenarios_hold_their_documented_values() -> None:
    ex = example_scenarios()
    dense = load_config(ex["dense"])
    assert dense.demand.density == pytest.approx(900.0)
    assert dense.demand.controlled_share == pytest.approx(0.2)
    assert dense.sim.steps == 1800
    traci = load_config(ex["traci"])
    assert traci.sim.backend == "traci" and traci.sim.steps == 600
    default = load_config(ex["default"])
    assert default.sim.steps == 3000 and default.sim.seed == 0
    # every shipped scenario runs the shipped LSTM IIN on a noiseless observer that sees all
    for name in ("default", "dense", "traci"):
        cfg = load_config(ex[name])
        assert cfg.inference.enabled and cfg.inference.model is None
        assert cfg.observer.noise == 0.0 and cfg.observer.sensing_range is None


# ---------------------------------------------------------------------------- character space


def test_character_space_has_the_same_bounds() -> None:
    cc = CharacterConfig(family="gaussian", low=-0.5, high=2.0, sigma_low=0.1, sigma_high=0.3)
    space = cc.space()
    assert isinstance(space, CharacterSpace)
    assert space.family == "gaussian"
    assert (space.low, space.high) == (-0.5, 2.0)
    assert (space.sigma_low, space.sigma_high) == (0.1, 0.3)
    assert space.n == 3


def test_default_character_space_matches_config() -> None:
    cc = ScenarioConfig().character
    space = cc.space()
    assert isinstance(space, CharacterSpace)
    assert (space.family, space.low, space.high, space.sigma_low, space.sigma_high) == (
        cc.family, cc.low, cc.high, cc.sigma_low, cc.sigma_high)


def test_resolve_scenario_takes_a_file_or_a_shipped_name(tmp_path: Path) -> None:
    """``charsim run --config`` and the benchmarks resolve a scenario the same way: a YAML
    file, a shipped scenario's name, or (nothing given) the shipped default scenario."""
    from charsim.config import resolve_scenario
    from charsim.errors import ConfigError

    ex = example_scenarios()
    default = resolve_scenario()
    assert default == load_config(ex["default"])
    assert default.control.decision_interval == pytest.approx(0.5)  # as the policy was trained
    assert default != ScenarioConfig()  # the shipped scenario, not the bare config defaults
    assert resolve_scenario("dense") == load_config(ex["dense"])
    own = override(default, **{"demand.density": 123.0, "name": "mine"})
    path = _write(tmp_path, own.to_yaml())
    assert resolve_scenario(path) == resolve_scenario(str(path)) == own
    with pytest.raises(ConfigError, match=r"'nope' is neither a file nor a shipped scenario; "
                                          r"shipped: default, dense, traci"):
        resolve_scenario("nope")
    with pytest.raises(ConfigError, match="missing.yaml"):
        resolve_scenario(tmp_path / "missing.yaml")  # a path that is not there: named


def test_load_config_of_a_shipped_name_points_at_resolve_scenario() -> None:
    with pytest.raises(ConfigError, match=r"shipped scenario's name: resolve_scenario\('dense'\)"):
        load_config("dense")
    assert resolve_scenario("dense").demand.density == load_config(
        example_scenarios()["dense"]).demand.density
