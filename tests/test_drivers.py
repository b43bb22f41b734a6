"""``charsim eval drivers``: what SUMO's own drivers read as (charsim.evaluation.drivers)."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from typer.testing import CliRunner, Result

from charsim.cli.app import app
from charsim.evaluation.drivers import (
    CONTRAST_SETTINGS,
    VEHICLE_COLUMNS,
    DriverJob,
    driver_types,
    kendall_tau_b,
    order_agreement,
    run_driver_type,
    type_table,
    write_vtypes,
)

runner = CliRunner()

REPORT_FILES = {"REPORT.md", "drivers.png", "types.csv", "vehicles.csv", "summary.json",
                "config.yaml"}
# the shipped background distribution (sumo_nets/vtypes.add.xml): name, speedFactor, tau [s]
SHIPPED = [("bg_timid", 0.85, 2.0), ("bg_calm", 0.95, 1.5), ("bg_normal", 1.0, 1.2),
           ("bg_brisk", 1.1, 1.05), ("bg_aggressive", 1.2, 1.0)]


def invoke(*args: str) -> Result:
    return runner.invoke(app, list(args))


def stderr_of(result: Result) -> str:
    try:
        return result.stderr
    except ValueError:  # older click: mixed into output
        return result.output


# ------------------------------------------------------------------ Kendall tau-b
def test_kendall_tau_b_matches_hand_counts() -> None:
    # 1 2 3 4 vs 1 3 2 4: of the 6 pairs 5 concordant, 1 discordant -> (5 - 1) / 6
    assert kendall_tau_b([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(4 / 6)
    # ties: x 1 2 2 3, y 1 2 3 3: C = 4, D = 0, one pair tied in x, one in y
    # -> 4 / sqrt((6 - 1) (6 - 1)) = 0.8
    assert kendall_tau_b([1, 2, 2, 3], [1, 2, 3, 3]) == pytest.approx(0.8)
    # reversed order: every pair discordant
    assert kendall_tau_b([1, 2, 3, 4, 5], [5, 4, 3, 2, 1]) == pytest.approx(-1.0)
    # 3 types, one pair swapped: (2 - 1) / 3
    assert kendall_tau_b([0.85, 1.0, 1.2], [0.3, 0.2, 0.9]) == pytest.approx(1 / 3)
    # x tied in every pair of one value: C = 2 (pairs with the 3rd), D = 0, T_x = 1
    # -> 2 / sqrt((3 - 1) * 3)
    assert kendall_tau_b([1.0, 1.0, 2.0], [0.1, 0.2, 0.3]) == pytest.approx(2 / math.sqrt(6))


def test_kendall_tau_b_undefined_and_bad_input() -> None:
    assert math.isnan(kendall_tau_b([1, 1, 1], [1, 2, 3]))  # a constant: undefined
    assert math.isnan(kendall_tau_b([1], [2]))
    with pytest.raises(ValueError, match="equal length"):
        kendall_tau_b([1, 2, 3], [1, 2])
    with pytest.raises(ValueError, match="finite"):
        kendall_tau_b([1, 2, float("nan")], [1, 2, 3])


def test_kendall_tau_b_equals_scipy_with_ties() -> None:
    rng = np.random.default_rng(3)
    for n in (2, 5, 11, 30):
        x = rng.integers(0, 4, n).astype(float)  # many ties
        y = rng.integers(0, 5, n).astype(float)
        ref = stats.kendalltau(x, y).statistic  # tau-b
        got = kendall_tau_b(x, y)
        if math.isnan(ref):
            assert math.isnan(got)
        else:
            assert got == pytest.approx(ref, abs=1e-12)


# ------------------------------------------------------------------ types and tables
def test_driver_types_are_the_shipped_background_and_the_contrast() -> None:
    types = driver_types()
    krauss = [(t.name, t.speed_factor, t.tau) for t in types if t.family == "Krauss"]
    assert krauss == SHIPPED
    for model in ("IDM", "ACC"):
        got = [(t.speed_factor, t.tau) for t in types if t.family == model]
        assert got == list(CONTRAST_SETTINGS)
        assert all(dict(t.attrs)["carFollowModel"] == model for t in types if t.family == model)
    assert len(types) == 13
    assert [t.name for t in driver_types(["ACC", "bg_calm"])] == [
        "bg_calm", "acc_sf0.85_tau0.8", "acc_sf0.85_tau2", "acc_sf1.2_tau0.8", "acc_sf1.2_tau2"]
    with pytest.raises(ValueError, match=r"'nope' is not known; valid: families acc, idm, krauss"):
        driver_types(["idm", "nope"])


def test_write_vtypes_has_the_one_type_and_charsim_rl(tmp_path: Path) -> None:
    from charsim.network import shipped_file

    idm = driver_types(["idm"])[3]
    path = write_vtypes(idm, shipped_file("vtypes.add.xml"), tmp_path / "v.add.xml")
    root = ET.parse(path).getroot()
    dist = root.find("vTypeDistribution")
    assert dist is not None and dist.get("id") == "background"
    members = dist.findall("vType")
    assert [m.get("id") for m in members] == ["idm_sf1.2_tau2"]
    assert members[0].get("carFollowModel") == "IDM"
    assert members[0].get("speedFactor") == "1.2" and members[0].get("tau") == "2"
    assert [v.get("id") for v in root.findall("vType")] == ["charsim_rl"]


def _vehicles() -> pd.DataFrame:
    rows = []
    # three types; ĉ_1 rises with speedFactor, ĉ_2 falls with tau (one pair of 3 agrees)
    for name, sf, tau, c1, c2 in (("a", 0.9, 2.0, [0.1, 0.3], [0.2, 0.4]),
                                  ("b", 1.0, 1.0, [0.4, 0.6], [0.6, 0.8]),
                                  ("c", 1.2, 1.5, [0.7, 0.9], [0.5, 0.5])):
        for k in range(2):
            r = {c: 0.0 for c in VEHICLE_COLUMNS}
            r.update(driver_type=name, family="Krauss" if name != "c" else "IDM",
                     speed_factor=sf, tau=tau, vehicle_id=f"{name}{k}", outcome="arrived",
                     steps_observed=100 + k, c_mu_hat_1=c1[k], c_mu_hat_2=c2[k], c_mu_hat_3=0.5,
                     mean_speed_mps=10 * sf, mean_time_gap_s=tau + 0.5, accel_std_mps2=1.0)
            rows.append(r)
    return pd.DataFrame(rows, columns=VEHICLE_COLUMNS)


def test_type_table_and_order_agreement_numbers() -> None:
    t = type_table(_vehicles())
    assert list(t.driver_type) == ["a", "b", "c"]
    assert t.c_mu_hat_1_mean.tolist() == pytest.approx([0.2, 0.5, 0.8])
    assert t.c_mu_hat_1_std.tolist() == pytest.approx([math.sqrt(0.02)] * 3)  # ddof 1
    assert t.c_mu_hat_1_p10.tolist() == pytest.approx([0.12, 0.42, 0.72])
    assert t.c_mu_hat_2_mean.tolist() == pytest.approx([0.3, 0.7, 0.5])
    assert t.steps_observed.tolist() == pytest.approx([100.5] * 3)
    a = order_agreement(t)
    assert a["tau_c1_speed_factor"] == pytest.approx(1.0)
    # tau 2.0, 1.0, 1.5 vs ĉ_2 0.3, 0.7, 0.5: every pair discordant
    assert a["tau_c2_tau"] == pytest.approx(-1.0)
    assert a["goal_c1_met"] and not a["goal_c2_met"] and not a["goal_met"]
    assert a["by_family"]["Krauss"]["types"] == 2
    assert a["by_family"]["Krauss"]["tau_c1_speed_factor"] == pytest.approx(1.0)
    assert a["by_family"]["IDM"]["tau_c1_speed_factor"] is None  # one type: undefined
    assert a["design_tau_speed_factor_tau"] == pytest.approx(-1 / 3)
    assert a["behaviour"]["tau_tau_mean_time_gap"] == pytest.approx(1.0)


# ------------------------------------------------------------------ the command
@pytest.mark.parametrize("args, needle", [
    (["--vehicles", "0"], "--vehicles 0; need an integer >= 1"),
    (["--workers", "0"], "--workers 0; need an integer >= 1"),
    (["--max-steps", "0"], "--max-steps 0"),
    (["--density", "-5"], "--density -5.0"),
    (["--types", "krauss,bogus"], "'bogus' is not known"),
])
def test_bad_input_is_one_error_line_and_writes_nothing(tmp_path: Path, args: list[str],
                                                        needle: str) -> None:
    out = tmp_path / "rep"
    result = invoke("eval", "drivers", "--out", str(out), *args, "-q")
    assert result.exit_code == 2, (result.output, result.exception)
    lines = stderr_of(result).strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert needle in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_non_empty_out_without_overwrite_is_refused_before_any_run(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    result = invoke("eval", "drivers", "--out", str(out), "-q")
    assert result.exit_code == 2
    assert "already exists" in stderr_of(result)
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_small_report_files_columns_and_numbers(tmp_path: Path) -> None:
    out = tmp_path / "rep"
    result = invoke("eval", "drivers", "--out", str(out), "--vehicles", "1", "--types",
                    "bg_aggressive,idm_sf0.85_tau0.8", "--min-steps", "50", "--max-steps", "900",
                    "-q")
    assert result.exit_code == 0, (result.output, result.exception)
    assert {p.name for p in out.iterdir()} == REPORT_FILES
    veh = pd.read_csv(out / "vehicles.csv")
    assert list(veh.columns) == VEHICLE_COLUMNS
    assert veh.driver_type.tolist() == ["bg_aggressive", "idm_sf0.85_tau0.8"]
    assert (veh.outcome == "arrived").all() and (veh.steps_observed >= 50).all()
    est = veh[[f"c_mu_hat_{j}" for j in (1, 2, 3)]].to_numpy()
    assert np.isfinite(est).all() and (est >= 0).all() and (est <= 1).all()
    types = pd.read_csv(out / "types.csv")
    assert types.vehicles.tolist() == [1, 1]
    assert {"c_mu_hat_1_mean", "c_mu_hat_1_std", "c_mu_hat_2_p10", "c_mu_hat_3_p90",
            "speed_factor", "tau", "sim_steps", "complete"} <= set(types.columns)
    assert types.complete.all()
    s = json.loads((out / "summary.json").read_text())
    # the goal's tau-b is computed from the type table's own numbers
    assert s["tau_c1_speed_factor"] == pytest.approx(
        kendall_tau_b(types.speed_factor, types.c_mu_hat_1_mean))
    assert s["tau_c2_tau"] == pytest.approx(kendall_tau_b(types.tau, types.c_mu_hat_2_mean))
    assert s["vehicles_min_per_type"] == 1 and s["types_short"] == []
    assert s["command"].startswith("charsim eval drivers --out")
    report = (out / "REPORT.md").read_text()
    assert "`bg_aggressive`" in report and "Kendall tau-b" in report
    assert "at the vehicle's last observed step" in report


@pytest.mark.slow
def test_run_selects_first_arrivals_by_departure_and_is_deterministic() -> None:
    """Several vehicles: the selected ones are the first by departure that arrived (no
    one skipped that arrived after >= min_steps), their behaviour follows their type, and
    the same seed gives the same estimates."""
    from charsim.config import resolve_scenario

    cfg = resolve_scenario("default")
    slow, fast = driver_types(["bg_aggressive", "bg_timid"])  # in the list's order
    assert (slow.name, fast.name) == ("bg_timid", "bg_aggressive")
    res = {}
    for d in (fast, slow):
        res[d.name] = run_driver_type(DriverJob(d, cfg, vehicles=6, min_steps=100,
                                                max_steps=2000))
    for name, r in res.items():
        assert r["complete"], name
        rows = pd.DataFrame(r["rows"])
        assert len(rows) == 6
        assert (rows.outcome == "arrived").all() and (rows.steps_observed >= 100).all()
        # taken in order of departure
        assert rows.depart_time.is_monotonic_increasing
    fa, sl = pd.DataFrame(res["bg_aggressive"]["rows"]), pd.DataFrame(res["bg_timid"]["rows"])
    # speedFactor 1.2 vs 0.85 shows in what they did
    assert fa.mean_speed_mps.mean() > sl.mean_speed_mps.mean() + 1.0
    again = run_driver_type(DriverJob(fast, cfg, vehicles=6, min_steps=100, max_steps=2000))
    pd.testing.assert_frame_equal(pd.DataFrame(again["rows"]), fa)
