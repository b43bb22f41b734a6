"""``charsim eval ...`` input checks: a bad option is one ``error:`` line and exit 2 before
any work starts, with nothing written; existing outputs need ``--overwrite``; every JSON
report is strict JSON (a measure that could not be taken is ``null``, never ``NaN``).

Small inputs only: a 6 x 20-step dataset, a copy of the shipped policy as the one
checkpoint of a run, and simulations of at most 30 steps.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import Result

from tests.cli_helpers import invoke, stderr_of
from tests.procs import pairs_frame


def error_line(result: Result) -> str:
    """The single ``error: ...`` line of a command refused with exit code 2."""
    assert result.exit_code == 2, (result.output, result.exception)
    lines = [ln for ln in stderr_of(result).splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr_of(result)
    assert "Traceback" not in result.output
    return lines[0]


def strict_json(path: Path) -> Any:
    """Parse as a strict JSON parser does: a bare NaN / Infinity is an error."""
    def refuse(const: str) -> Any:
        raise ValueError(f"{path}: non-standard JSON constant {const}")

    return json.loads(path.read_text(), parse_constant=refuse)


def tree(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.fixture
def held(tmp_path: Path) -> Path:
    p = tmp_path / "held.parquet"
    pairs_frame(n_traj=6, length=20).to_parquet(p)
    return p


@pytest.fixture
def policy_run(tmp_path: Path) -> Path:
    """A policy run directory whose one checkpoint is the shipped policy."""
    from charsim.policy.controller import shipped_policy_path

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copyfile(shipped_policy_path(), run / "checkpoints" / "step_00000100.zip")
    return run


# ------------------------------------------------------------------------ eval iin
@pytest.mark.parametrize("args, named", [
    (["--robust-length", "0"], "--robust-length 0; need an integer >= 1"),
    (["--robust-length", "-3"], "--robust-length -3; need an integer >= 1"),
    (["--robust-length", "50"], "--robust-length: no trajectory of dataset"),
    (["--lengths", "5,30"], "--lengths: no trajectory of dataset"),
])
def test_eval_iin_refuses_bad_window_lengths_before_evaluating(held: Path, tmp_path: Path,
                                                               args: list[str], named: str) -> None:
    out = tmp_path / "out.json"
    base = ["--lengths", "5"] if "--lengths" not in args else []
    line = error_line(invoke("eval", "iin", "--data", str(held), "--n", "4", *base, *args, "-o", str(out)))
    assert named in line, line
    if "no trajectory" in line:
        assert "the longest has 20" in line, line
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["held.parquet"]


def test_eval_iin_refuses_an_existing_out_unless_overwrite(held: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.json"
    out.write_text("earlier report\n")
    args = ["eval", "iin", "--data", str(held), "--n", "4", "--lengths", "5", "--robust-length", "5",
            "--out", str(out)]
    line = error_line(invoke(*args))
    assert str(out) in line and "--overwrite" in line, line
    assert out.read_text() == "earlier report\n"
    res = invoke(*args, "--overwrite")
    assert res.exit_code == 0, res.output
    rep = strict_json(out)
    assert [c["l"] for c in rep["by_length"]] == [5] and rep["robustness_length"] == 5


# --------------------------------------------------------------------- eval policy
def test_eval_policy_refuses_an_existing_out_without_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    out.write_text("earlier report\n")
    line = error_line(invoke("eval", "policy", "--seeds", "5", "--steps", "30", "--min-steps", "20",
                             "--out", str(out)))
    assert str(out) in line and "--overwrite" in line, line
    assert out.read_text() == "earlier report\n"


@pytest.mark.parametrize("args, named", [
    (["--steps", "10", "--min-steps", "-1"], "--min-steps -1; need an integer >= 0"),
    (["--steps", "0", "--min-steps", "0"], "--steps 0; need an integer >= 1"),
    (["--steps", "20", "--min-steps", "20"], "--steps 20 must exceed --min-steps 20"),
])
def test_eval_policy_refuses_bad_steps(tmp_path: Path, args: list[str], named: str) -> None:
    out = tmp_path / "eval.json"
    line = error_line(invoke("eval", "policy", "--seeds", "5", *args, "--out", str(out)))
    assert named in line, line
    assert list(tmp_path.iterdir()) == []


def test_eval_policy_writes_strict_json_and_overwrites_only_when_asked(tmp_path: Path) -> None:
    """30 steps: the few short trajectories leave correlations undefined (null, not NaN)."""
    out = tmp_path / "eval.json"
    out.write_text("earlier report\n")
    res = invoke("eval", "policy", "--seeds", "5", "--steps", "30", "--min-steps", "20",
                 "--out", str(out), "--overwrite")
    assert res.exit_code == 0, res.output
    rep = strict_json(out)
    assert rep["min_steps"] == 20 and rep["bar_met"] is False
    assert None in (rep["rho_c1_speed"], rep["rho_c2_time_gap"], rep["rho_c3_accel_std"],
                    rep["universality_mean_gain"], rep["success_rate_controlled"])


# ---------------------------------------------------------------- eval checkpoints
def test_eval_checkpoints_refuses_steps_that_cannot_hold_min_steps(policy_run: Path) -> None:
    before = tree(policy_run)
    line = error_line(invoke("eval", "checkpoints", str(policy_run), "--seeds", "2001", "--steps", "200"))
    assert "--steps 200 must exceed --min-steps 200" in line, line
    line = error_line(invoke("eval", "checkpoints", str(policy_run), "--min-steps", "-1"))
    assert "--min-steps -1" in line, line
    assert tree(policy_run) == before  # no selection.json, no policy_selected.zip


def test_eval_checkpoints_fails_when_nothing_could_be_scored(policy_run: Path) -> None:
    """30-step simulations hold too few trajectories of >= 20 steps: every score is NaN."""
    before = tree(policy_run)
    res = invoke("eval", "checkpoints", str(policy_run), "--seeds", "2001", "--steps", "30",
                 "--min-steps", "20")
    line = error_line(res)
    assert "no checkpoint could be scored" in line and ">= 20 steps" in line, line
    assert "chosen" not in res.output
    assert tree(policy_run) == before


def _fake_behaviour(job: tuple[Any, ...]) -> dict[str, Any]:
    path = job[0]
    nan = float("nan")
    measured = path.endswith("step_00000400.zip")
    rho = (0.6, 0.4, -0.4) if measured else (nan, nan, nan)
    return {"rho_c1_speed": rho[0], "rho_c2_time_gap": rho[1], "rho_c2_time_gap_all": nan,
            "rho_c3_accel_std": rho[2], "success_rate_controlled": np.float64(1.0 if measured else nan),
            "trajectories": 30 if measured else 1}


def _fake_universality(job: tuple[Any, ...]) -> dict[str, Any]:
    return {"universality_mean_gain": float("nan"), "universality_ci95": [float("nan"), float("inf")],
            "universality_pairs": 0}


def test_selection_skips_unscored_checkpoints_and_writes_strict_json(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from charsim.evaluation import checkpoints as ck

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "step_00000200.zip").write_bytes(b"unscored")
    (run / "checkpoints" / "step_00000400.zip").write_bytes(b"scored")
    monkeypatch.setattr(ck, "_behaviour_one", _fake_behaviour)
    monkeypatch.setattr(ck, "_universality_one", _fake_universality)
    res = ck.select_checkpoint(run, [2001], steps=300, min_steps=20, workers=1)
    assert res["chosen"] == 400  # a NaN score never wins
    assert (run / "policy_selected.zip").read_bytes() == b"scored"
    sel = strict_json(run / "selection.json")
    assert sel["chosen"] == 400
    rows = {r["transitions"]: r for r in sel["candidates"]}
    assert rows[200]["score"] is None and rows[200]["rho_c1_speed"] is None
    assert rows[400]["rho_c2_time_gap_all"] is None and rows[400]["universality_ci95"] == [None, None]
    assert math.isclose(rows[400]["score"], 0.1)


def test_selection_of_only_unscored_checkpoints_writes_nothing(tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    from charsim.evaluation import checkpoints as ck

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "step_00000200.zip").write_bytes(b"unscored")
    monkeypatch.setattr(ck, "_behaviour_one", _fake_behaviour)
    monkeypatch.setattr(ck, "_universality_one", _fake_universality)
    with pytest.raises(ValueError, match="no checkpoint could be scored"):
        ck.select_checkpoint(run, [2001], steps=300, min_steps=20, workers=1)
    assert sorted(p.name for p in run.iterdir()) == ["checkpoints"]


def test_json_safe_nulls_every_non_finite_number() -> None:
    from charsim.evaluation.metrics import json_safe

    obj = {"a": float("nan"), "b": [1.5, float("inf"), (np.float32("nan"), -np.inf)],
           "c": {"d": np.array([0.5, np.nan])}, "e": 3, "f": True, "g": "nan", "h": None}
    assert json_safe(obj) == {"a": None, "b": [1.5, None, [None, None]], "c": {"d": [0.5, None]},
                              "e": 3, "f": True, "g": "nan", "h": None}
    json.dumps(json_safe(obj), allow_nan=False)


# -------------------------------------------------------------------- eval paper
def _no_generation(*args: Any, **kwargs: Any) -> Any:
    raise AssertionError("eval paper generated data before checking its inputs")


@pytest.mark.parametrize("policy, named", [
    ("nosuch.zip", "policy model '{p}' does not exist"),
    ("bad.zip", "policy model '{p}' cannot be loaded"),
])
def test_eval_paper_checks_the_policy_before_generating_data(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                              policy: str, named: str) -> None:
    from charsim.evaluation.paper import report

    monkeypatch.setattr(report, "_generate", _no_generation)
    (tmp_path / "bad.zip").write_text("not a policy")
    p = tmp_path / policy
    out = tmp_path / "pp"
    line = error_line(invoke("eval", "paper", "--quick", "--policy", str(p), "--out", str(out)))
    assert named.format(p=p) in line, line
    assert sorted(x.name for x in tmp_path.iterdir()) == ["bad.zip"]  # no report, no staging


def test_eval_paper_checks_the_held_out_datas_policy_before_working(held: Path, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Without --policy, IRC/VI use the policy that drove the held-out data (its metadata)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from charsim.evaluation.paper import report
    from charsim.schema import METADATA_KEY

    monkeypatch.setattr(report, "_generate", _no_generation)
    gone = tmp_path / "gone.zip"
    table = pa.Table.from_pandas(pairs_frame(n_traj=6, length=220), preserve_index=False)
    meta = {"config": {"control": {"model": str(gone)}}, "mode": "expected"}
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           METADATA_KEY: json.dumps(meta).encode()})
    data = tmp_path / "held_meta.parquet"
    pq.write_table(table, data)
    out = tmp_path / "pp"
    line = error_line(invoke("eval", "paper", "--quick", "--table1-only", "--held-out", str(data),
                             "--out", str(out)))
    assert f"policy model '{gone}'" in line and "--policy" in line, line
    assert not out.exists()


def test_eval_paper_has_the_short_workers_flag(tmp_path: Path) -> None:
    out = tmp_path / "pp"
    line = error_line(invoke("eval", "paper", "--quick", "-j", "0", "--out", str(out)))
    assert "--workers 0; need an integer >= 1" in line, line
    assert not out.exists()


def test_iin_card_reads_null_measures_as_n_a() -> None:
    """``eval iin`` writes a measure it could not take as null (strict JSON): the card says n/a."""
    from charsim.iin.card import card_markdown

    row = {"l": 10, "accuracy_mean": 0.9, "accuracy_std": 0.01, "prior_accuracy_mean": 0.8,
           "mse_ratio": None, "r2": [0.5, None, 0.25], "sigma_mae": 0.1, "sigma_mae_prior": None}
    card = {"model": "IIN (lstm)", "command": "cmd", "train_config": {"arch": "lstm"},
            "data": "d.parquet", "data_meta": {}, "seed": 0, "wall_time_min": 1.0,
            "epochs_run": 1, "best_epoch": 0, "stopped": "epochs", "trajectories": [1, 1],
            "val_accuracy": 0.9, "cpu": "cpu", "cpu_count": 2, "torch_threads": 1,
            "held_out": {"by_length": [row], "robustness": [], "bar": {}, "trajectories": 5,
                         "inferences_per_cell": 10, "robustness_length": 10, "bar_met": False}}
    md = card_markdown(card)
    assert "| n/a | 0.50, n/a, 0.25 | 0.100 (n/a) |" in md


# ------------------------------------- seeds, repeated values, and paths of the wrong kind
@pytest.mark.parametrize("cmd, named", [
    (["eval", "iin", "--n", "4", "--lengths", "5", "--robust-length", "5", "--seed", "-1"],
     "--seed -1; need an integer >= 0"),
    (["eval", "iin", "--n", "4", "--lengths", "5,5", "--robust-length", "5"],
     "--lengths '5,5' lists 5 more than once"),
    (["eval", "iin", "--n", "4", "--lengths", "5", "--robust-length", "5", "--noises", "0,0.1,0"],
     "--noises '0,0.1,0' lists 0 more than once"),
    (["eval", "policy", "--seeds", "-1", "--steps", "30", "--min-steps", "20"],
     "--seeds '-1'; need a non-empty list of integers >= 0"),
    # a repeated seed ran its simulation twice: twice the trajectories and pairs of the bar
    (["eval", "policy", "--seeds", "1001,1001", "--steps", "30", "--min-steps", "20"],
     "--seeds '1001,1001' lists 1001 more than once"),
])
def test_seeds_and_lists_are_checked_before_any_work(held: Path, tmp_path: Path, cmd: list[str],
                                                     named: str) -> None:
    """A negative seed was numpy's 'expected non-negative integer', after the progress bar."""
    out = tmp_path / "out.json"
    args = [*cmd[:2], *(["--data", str(held)] if cmd[1] == "iin" else []), *cmd[2:], "-o", str(out)]
    res = invoke(*args)
    assert named in error_line(res)
    assert "cells" not in res.output and "simulations" not in res.output  # no progress started
    assert not out.exists()


def test_eval_checkpoints_refuses_a_negative_or_repeated_seed(policy_run: Path) -> None:
    for seeds, named in (("-1", ">= 0"), ("3,3", "3 more than once")):
        line = error_line(invoke("eval", "checkpoints", str(policy_run), "--seeds", seeds,
                                 "--steps", "30", "--min-steps", "20"))
        assert named in line, line
    assert not (policy_run / "selection.json").exists()


def test_paths_of_the_wrong_kind_say_so(tmp_path: Path, held: Path, policy_run: Path) -> None:
    """They all said 'does not exist'; a policy run directory now points at its model."""
    from charsim.policy.controller import shipped_policy_path

    shutil.copyfile(shipped_policy_path(), policy_run / "policy.zip")
    empty = tmp_path / "empty"
    empty.mkdir()
    line = error_line(invoke("eval", "policy", "--model", str(empty), "--seeds", "1", "--steps",
                             "30", "--min-steps", "20"))
    assert f"'{empty}' is a directory; give a policy.zip" in line, line
    line = error_line(invoke("eval", "policy", "--model", str(policy_run), "--seeds", "1",
                             "--steps", "30", "--min-steps", "20"))
    assert f"is a directory; its model is '{policy_run / 'policy.zip'}'" in line, line
    line = error_line(invoke("eval", "checkpoints", str(held), "--seeds", "1", "--steps", "30",
                             "--min-steps", "20"))
    assert f"run directory '{held}' is not a directory" in line, line
    from charsim.network import default_net

    line = error_line(invoke("replay", "--tracks", str(empty), "--net", str(default_net()),
                             "--out", str(tmp_path / "r")))
    assert f"tracks file '{empty}' is a directory" in line, line
    line = error_line(invoke("train", "policy", "--resume", str(held)))
    assert f"'{held}' is a file" in line, line
    line = error_line(invoke("train", "iin", "--data", str(empty), "--out", str(tmp_path / "i")))
    assert f"dataset '{empty}' is a directory" in line, line


def test_train_policy_resume_refuses_the_options_it_would_ignore(tmp_path: Path) -> None:
    """--resume continued in its own directory with its own train.yaml: -o, -c, --slots,
    --seed and --checkpoint-every were accepted and silently ignored."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "train.yaml").write_text("steps: 100\n")
    for extra, named in ((["-o", str(tmp_path / "elsewhere")], "--out"), (["--slots", "8"], "--slots"),
                         (["--seed", "3", "--checkpoint-every", "10"], "--seed, --checkpoint-every")):
        line = error_line(invoke("train", "policy", "--resume", str(run), *extra))
        assert f"{named} cannot be combined with it (only --steps can)" in line, line
    assert not (tmp_path / "elsewhere").exists()
    assert sorted(p.name for p in run.iterdir()) == ["train.yaml"]


def test_eval_drivers_refuses_min_steps_above_max_steps(tmp_path: Path) -> None:
    line = error_line(invoke("eval", "drivers", "--min-steps", "200", "--max-steps", "100",
                             "--out", str(tmp_path / "d")))
    assert "--min-steps 200 exceeds --max-steps 100" in line, line
    assert list(tmp_path.iterdir()) == []
