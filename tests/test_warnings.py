"""A run says when its models meet what they were not trained on.

The shipped policy and IIN were trained on characters in [0, 1]³ with c_sigma up to 0.2,
and the IIN on noiseless pairs. A scenario beyond that box, of another family, or with a
noisier observer runs as asked, but its accuracy can fall to the prior guess's or below
(a box of [0, 3] gave -0.08 against the prior's 0.21; noise 0.1 gave 0.94 against 0.91).
``Session.warnings`` says so, one line each; ``charsim run`` prints them, ``summary.json``
keeps them (the service's sessions list them too: tests/test_web_controls.py).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from charsim.config import resolve_scenario
from charsim.iin.model import load_iin, shipped_iin_path, trained_noise
from charsim.pipeline import build_session
from tests.cli_helpers import invoke, stderr_of


def _warnings(**fields: Any) -> list[str]:
    cfg = resolve_scenario("default")
    data = cfg.model_dump(mode="json")
    for key, value in fields.items():
        section, name = key.split("__")
        data[section][name] = value
    with build_session(data) as s:
        return s.warnings


def test_the_shipped_scenario_has_none() -> None:
    assert _warnings() == []


@pytest.mark.parametrize("fields", [
    {"character__low": 0.2, "character__high": 0.8},  # inside the box
    {"character__sigma_high": 0.1},  # narrower characters
    {"character__sigma_low": 0.2, "character__sigma_high": 0.2},
])
def test_characters_inside_the_trained_box_have_none(fields: dict[str, Any]) -> None:
    assert _warnings(**fields) == []


def test_characters_beyond_the_box_warn_for_the_policy_and_the_iin() -> None:
    w = _warnings(character__high=3.0)
    assert w == [
        ("the scenario's characters (c_mu in [0, 3], c_sigma in [0, 0.2]) reach outside the box "
         "the policy was trained on (c_mu in [0, 1], c_sigma in [0, 0.2]): it drives a character "
         "beyond that box as if it were at the box's edge"),
        ("the scenario's characters (c_mu in [0, 3], c_sigma in [0, 0.2]) reach outside the box "
         "the IIN was trained on (c_mu in [0, 1], c_sigma in [0, 0.2]), where its estimates lie: "
         "its accuracy here means less than its card's"),
    ]


def test_a_wider_sigma_or_a_negative_low_is_beyond_the_box() -> None:
    w = _warnings(character__sigma_high=0.5)
    assert len(w) == 2 and all("c_sigma in [0, 0.5]" in x for x in w)
    w = _warnings(character__low=-0.5)
    assert len(w) == 2 and all("c_mu in [-0.5, 1]" in x for x in w)


def test_another_family_warns_for_the_iin() -> None:
    w = _warnings(character__family="gamma", character__low=0.1)
    assert w == [("the scenario's characters are gamma (c_mu in [0.1, 1], c_sigma in [0, 0.2]), "
                  "and the IIN was trained on truncnorm ones (c_mu in [0, 1], c_sigma in "
                  "[0, 0.2]): its accuracy here means less than its card's")]


def test_a_noisier_observer_warns() -> None:
    assert _warnings(observer__noise=0.1) == [
        ("observer noise 0.1, but the IIN was trained at noise 0: its accuracy at another noise "
         "can be far below its card's (give inference.model (--iin) a net trained at this noise)")]
    w = _warnings(observer__noise=0.0, observer__noise_action=0.05)
    assert len(w) == 1 and w[0].startswith("observer noise 0 (actions 0.05), but the IIN was "
                                           "trained at noise 0:")


def test_without_inference_only_the_policy_is_checked() -> None:
    assert _warnings(inference__enabled=False, observer__noise=0.1) == []
    w = _warnings(inference__enabled=False, character__high=2.0)
    assert len(w) == 1 and "the policy was trained on" in w[0]


def _iin_copy(tmp_path: Path) -> Path:
    d = tmp_path / "iin"
    d.mkdir()
    shutil.copy(shipped_iin_path("lstm"), d / "iin.pt")
    return d


def test_the_training_noise_comes_from_the_models_files(tmp_path: Path) -> None:
    assert trained_noise(shipped_iin_path("lstm")) == (0.0, 0.0)  # its card.json
    d = _iin_copy(tmp_path)
    assert trained_noise(d / "iin.pt") is None  # nothing beside it says
    assert load_iin(d).trained_noise is None  # type: ignore[attr-defined]
    (d / "card.json").write_text(json.dumps({"train_config": {"noise": 0.2}}))
    assert trained_noise(d / "iin.pt") == (0.2, 0.2)
    (d / "train.yaml").write_text("noise: 0.1\nnoise_action: 0.05\n")  # train iin's: first
    assert trained_noise(d / "iin.pt") == (0.1, 0.05)
    (d / "train.yaml").write_text("noise: [unclosed\n")  # unreadable: the card's
    assert trained_noise(d / "iin.pt") == (0.2, 0.2)
    (d / "card.json").write_text("{not json")
    assert trained_noise(d / "iin.pt") is None


def test_an_iin_trained_at_the_observers_noise_has_none(tmp_path: Path) -> None:
    d = _iin_copy(tmp_path)
    (d / "train.yaml").write_text("noise: 0.1\n")
    assert _warnings(observer__noise=0.1, inference__model=str(d)) == []
    w = _warnings(observer__noise=0.0, inference__model=str(d))
    assert len(w) == 1
    assert w[0].startswith("observer noise 0, but the IIN was trained at noise 0.1:")


def test_run_prints_them_and_keeps_them_in_the_summary(tmp_path: Path) -> None:
    out = tmp_path / "r"
    res = invoke("run", "--noise", "0.1", "--steps", "10", "-q", "--out", str(out))
    assert res.exit_code == 0, res.output
    err = stderr_of(res)
    assert "warning: observer noise 0.1, but the IIN was trained at noise 0:" in err
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["warnings"]) == 1
    assert summary["warnings"][0].startswith("observer noise 0.1, but the IIN was trained")
    res = invoke("run", "--steps", "10", "-q", "--out", str(tmp_path / "plain"))
    assert res.exit_code == 0 and "warning" not in stderr_of(res)
    assert json.loads((tmp_path / "plain" / "summary.json").read_text())["warnings"] == []


def test_infer_warns_off_the_training_noise(trained: dict, tmp_path: Path) -> None:
    """``charsim infer`` adds ``--noise`` to a dataset's exact pairs: the same check, against
    the noise ``charsim train iin`` wrote to the model's train.yaml (0.02 here)."""
    args = ["infer", "--model", str(trained["out"]), "--data", str(trained["data"])]
    res = invoke(*args, "--out", str(tmp_path / "a.parquet"), "--noise", "0.02")
    assert res.exit_code == 0, res.output
    assert "warning" not in stderr_of(res)
    res = invoke(*args, "--out", str(tmp_path / "b.parquet"))
    assert res.exit_code == 0, res.output
    assert ("warning: observer noise 0, but the IIN was trained at noise 0.02: its accuracy at "
            "another noise can be far below its card's (give --model a net trained at this "
            "noise)") in " ".join(stderr_of(res).split())


@pytest.mark.parametrize("controller", ["sumo", "keep", "random", "idm"])
def test_a_controller_blind_to_the_characters_warns(controller: str) -> None:
    """Its vehicles have characters, but nothing drives by them: the accuracy printed
    against them (0.83 against the prior's 0.91 for `random` in a minute) measures nothing."""
    assert _warnings(control__controller=controller) == [
        (f"controller '{controller}' does not drive by the vehicles' characters: the inference "
         "accuracy against them measures nothing ('policy' does)")]
    assert _warnings(control__controller=controller, inference__enabled=False) == []
    assert _warnings(control__controller=controller, demand__controlled_share=0.0) == []
    assert _warnings(control__controller=controller, demand__controlled_count=0) == []


def test_a_sweeps_summary_names_the_iins_training_noise(tmp_path: Path) -> None:
    """SUMMARY.md's IIN line says the noise it was trained at, beside the sweep's noises."""
    from charsim.evaluation.sweep.report import _trained_at

    assert _trained_at(None) == " (trained at observer noise 0)"  # the shipped LSTM's card
    d = _iin_copy(tmp_path)
    assert _trained_at(str(d)) == ""  # nothing beside it says
    (d / "train.yaml").write_text("noise: 0.1\nnoise_action: 0.05\n")
    assert _trained_at(str(d)) == " (trained at observer noise 0.1, actions 0.05)"
    assert _trained_at(str(tmp_path / "gone")) == ""
