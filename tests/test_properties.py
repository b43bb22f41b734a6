"""Property-based tests (hypothesis; the derandomized profile of conftest.py).

- scenario configs: every valid one validates and runs a few steps (a small sample: each
  example starts SUMO); every invalid one fails with the offending field named;
- character parameters: KL >= 0, and 0 only for equal distributions; truncated means lie
  inside the truncation bounds;
- IIN inputs: estimates stay in the character box for any finite input; NaN/inf input is
  refused with a message and changes nothing;
- dataset files given to ``infer`` / ``train iin``: dropped columns, wrong dtypes, no rows,
  duplicated keys -> one ConfigError line naming the column (one ``error:`` line in the CLI).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from typer.testing import CliRunner

from charsim.character import CharacterSpace, TruncNormFamily
from charsim.config import build_config
from charsim.errors import ConfigError
from tests.procs import pairs_frame

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------- scenario configs

@st.composite
def valid_scenarios(draw: st.DrawFn) -> dict:
    step_length = draw(st.sampled_from([0.1, 0.2, 0.25, 0.5, 1.0]))
    family = draw(st.sampled_from(["truncnorm", "gaussian", "gamma", "poisson"]))
    low = draw(st.floats(-5.0, 5.0))
    if family in ("gamma", "poisson"):  # c_mu > 0
        low = 0.1 + abs(low)
    width = draw(st.floats(0.05, 10.0))
    s_lo = draw(st.floats(0.0, 1.0))
    s_hi = s_lo + draw(st.floats(0.0, 1.0))
    k = draw(st.one_of(st.none(), st.integers(1, 4)))
    return {
        "sim": {"steps": draw(st.integers(1, 6)), "seed": draw(st.integers(0, 2**31 - 1)),
                "step_length": step_length,
                "collision_action": draw(st.sampled_from(["remove", "warn", "teleport", "none"]))},
        "demand": {"density": draw(st.floats(0.0, 3000.0)),
                   "controlled_share": draw(st.floats(0.0, 1.0))},
        "character": {"family": family, "low": low, "high": low + width, "sigma_low": s_lo,
                      "sigma_high": s_hi, "mode": draw(st.sampled_from(["expected", "sampled"]))},
        "control": {"controller": draw(st.sampled_from(["sumo", "keep", "idm", "random"])),
                    "decision_interval": None if k is None else k * step_length},
        "observer": {"noise": draw(st.floats(0.0, 1.0))},
    }


@settings(max_examples=5, deadline=None)
@given(valid_scenarios())
def test_every_valid_scenario_loads_and_runs_a_few_steps(data: dict) -> None:
    from charsim.session import Session

    cfg = build_config(data)
    assert cfg.sim.steps == data["sim"]["steps"]
    with Session(cfg) as session:
        steps = list(session.steps())
    assert len(steps) == cfg.sim.steps
    assert session.world.time == pytest.approx(cfg.sim.steps * cfg.sim.step_length)


NAN = float("nan")
BAD_FIELDS: dict[str, st.SearchStrategy] = {
    "sim.steps": st.integers(max_value=0),
    "sim.step_length": st.one_of(st.floats(max_value=0.0), st.floats(1.0001, 1e9), st.just(NAN)),
    "sim.seed": st.one_of(st.integers(max_value=-1), st.integers(min_value=2**31)),
    "sim.backend": st.text(min_size=1, max_size=8).filter(lambda s: s not in ("libsumo", "traci")),
    "demand.density": st.one_of(st.floats(max_value=-1e-9), st.just(NAN), st.just(math.inf)),
    "demand.controlled_share": st.one_of(st.floats(1.0001, 1e9), st.floats(-1e9, -1e-9)),
    "character.sigma_low": st.floats(-1e9, -1e-9),
    "character.resample_s": st.floats(max_value=0.0),
    "control.lane_change_mode": st.integers(min_value=4096),
    "reward.time_gap_ref": st.floats(max_value=0.0),
    "observer.noise": st.one_of(st.floats(-1e9, -1e-9), st.just(NAN)),
    "inference.window": st.integers(max_value=0),
}


@FAST
@given(st.sampled_from(sorted(BAD_FIELDS)), st.data())
def test_every_invalid_scenario_names_the_field(field: str, data: st.DataObject) -> None:
    value = data.draw(BAD_FIELDS[field])
    section, key = field.split(".")
    with pytest.raises(ConfigError) as exc:
        build_config({section: {key: value}})
    msg = str(exc.value)
    assert "\n" not in msg and field in msg, msg


@FAST
@given(st.sampled_from(["sim", "demand", "character", "control", "reward", "observer", "inference"]),
       st.from_regex(r"[a-z][a-z_\[\]]{0,12}", fullmatch=True))
def test_an_unknown_key_is_named(section: str, key: str) -> None:
    from charsim.config import ScenarioConfig

    assume(key not in ScenarioConfig.model_fields[section].annotation.model_fields)  # type: ignore[union-attr]
    with pytest.raises(ConfigError, match=f"unknown key '{section}.{key}'".replace("[", r"\[").replace("]", r"\]")):
        build_config({section: {key: 1}})


# ---------------------------------------------------------------------------- characters

FAMILY_RANGES = {  # (mu range, sigma range) on the box [0, 1] (gamma/poisson: (0.1, 5))
    "truncnorm": ((-0.5, 1.5), (0.05, 0.5)),
    "gaussian": ((-3.0, 3.0), (0.05, 3.0)),
    "gamma": ((0.1, 5.0), (0.05, 3.0)),
    "poisson": ((0.1, 20.0), (1.0, 1.0)),  # sigma is sqrt(mu): not a free parameter
}


@st.composite
def param_pairs(draw: st.DrawFn) -> tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    family = draw(st.sampled_from(sorted(FAMILY_RANGES)))
    (m0, m1), (s0, s1) = FAMILY_RANGES[family]
    vec = st.lists(st.floats(m0, m1), min_size=3, max_size=3)
    svec = st.lists(st.floats(s0, s1), min_size=3, max_size=3)
    return (family, np.array(draw(vec)), np.array(draw(svec)), np.array(draw(vec)),
            np.array(draw(svec)))


def _space(family: str) -> CharacterSpace:
    low, high = (0.1, 5.0) if family in ("gamma", "poisson") else (0.0, 1.0)
    return CharacterSpace(family=family, low=low, high=high)


@FAST
@given(param_pairs())
def test_kl_is_nonnegative_and_zero_only_for_equal_distributions(
        case: tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> None:
    family, mp, sp, mq, sq = case
    dist = _space(family).dist
    kl = dist.kl((mp, sp), (mq, sq))
    assert kl.shape == (3,) and np.all(np.isfinite(kl))
    assert np.all(kl >= -1e-12), kl
    assert np.all(np.abs(dist.kl((mp, sp), (mp, sp))) < 1e-9)  # KL(p, p) = 0
    differ = np.abs(mp - mq) >= 0.01
    if not dist.sigma_derived:
        differ |= np.abs(sq - sp) / sp >= 0.05
    assert np.all(kl[differ] > 1e-12), (kl, differ)  # 0 only where p = q


@FAST
@given(st.floats(-10.0, 10.0), st.floats(1e-3, 20.0), st.floats(-60.0, 60.0), st.floats(1e-4, 100.0))
def test_truncated_means_lie_inside_the_bounds(a: float, width: float, mu: float, sigma: float) -> None:
    b = a + width
    fam = TruncNormFamily(a=a, b=b)
    m = float(fam.mean(mu, sigma))
    s = float(fam.std(mu, sigma))
    assert math.isfinite(m) and a <= m <= b, (a, b, mu, sigma, m)
    assert math.isfinite(s) and 0.0 <= s <= (b - a) / 2 + 1e-9, s


# ---------------------------------------------------------------------------- IIN inputs

@pytest.fixture(scope="module")
def nets() -> dict:
    from charsim.iin.model import load_iin, shipped_iin_path

    return {arch: load_iin(shipped_iin_path(arch)) for arch in ("lstm", "ff")}


def _decision(net, n: int):  # noqa: ANN001, ANN202
    return {"decision": np.ones(n, dtype=bool)} if net.spec.uses_decisions else {}


FINITE = st.floats(allow_nan=False, allow_infinity=False)


@FAST
@given(st.sampled_from(["lstm", "ff"]), st.integers(1, 4).flatmap(
    lambda n: hnp.arrays(np.float64, (2, n, 22), elements=FINITE)))
def test_online_estimates_stay_in_the_box_for_any_finite_input(nets: dict, arch: str,
                                                              x: np.ndarray) -> None:
    from charsim.iin.model import SIGMA_MIN
    from charsim.iin.online import OnlineIIN

    net = nets[arch]
    online = OnlineIIN(net)
    ids = [f"v{i}" for i in range(x.shape[1])]
    for t in range(x.shape[0]):  # two steps: the carried state sees the input too
        mu, sigma = online.update(ids, x[t], **_decision(net, len(ids)))
        assert np.all(np.isfinite(mu)) and np.all(np.isfinite(sigma))
        assert np.all(mu >= net.spec.low) and np.all(mu <= net.spec.high), mu
        assert np.all(sigma >= SIGMA_MIN * (1 - 1e-6)), sigma


@FAST
@given(st.sampled_from(["lstm", "ff"]), st.integers(1, 4), st.data())
def test_online_refuses_nan_and_inf_and_keeps_its_state(nets: dict, arch: str, n: int,
                                                        data: st.DataObject) -> None:
    from charsim.iin.online import OnlineIIN

    net = nets[arch]
    online = OnlineIIN(net)
    ids = [f"v{i}" for i in range(n)]
    online.update(ids, np.zeros((n, 22)), **_decision(net, n))
    before = {v: online.estimate(v) for v in ids}
    x = np.zeros((n, 22))
    i, j = data.draw(st.integers(0, n - 1)), data.draw(st.integers(0, 21))
    x[i, j] = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    with pytest.raises(ValueError, match=rf"non-finite value .* at row \({i},\), pair column {j};"):
        online.update(ids, x, **_decision(net, n))
    for v in ids:
        after = online.estimate(v)
        assert after.steps == before[v].steps and np.array_equal(after.mu, before[v].mu)


def test_offline_inference_refuses_nan_pairs(nets: dict) -> None:
    from charsim.iin.data import pairs_from_frame
    from charsim.iin.infer import infer_sequences, window_estimates

    ts = pairs_from_frame(pairs_frame(n_traj=3, length=5))
    x = ts.x.copy()
    x[4, 7] = np.nan
    net = nets["ff"]
    with pytest.raises(ValueError, match=r"IIN inference: non-finite value nan at row \(4,\), pair column 7"):
        infer_sequences(net, ts, x)
    with pytest.raises(ValueError, match="non-finite"):
        window_estimates(net, x[None, :5])


# ---------------------------------------------------------------------------- dataset files

NEEDED = ["traj_id", "step"] + [f"c_mu_{j}" for j in (1, 2, 3)] + [f"c_sigma_{j}" for j in (1, 2, 3)]
PAIR_COLS = [f"obs_{j}" for j in range(20)] + ["act_0", "act_1"]


@st.composite
def broken_datasets(draw: st.DrawFn) -> tuple[pd.DataFrame, str]:
    """A dataset frame with one kind of damage, and the column name the error must give."""
    df = pairs_frame(n_traj=4, length=6, seed=draw(st.integers(0, 3)))
    kind = draw(st.sampled_from(["drop", "drop_pair", "dtype", "empty", "duplicate", "nan"]))
    if kind == "drop":
        gone = draw(st.lists(st.sampled_from(NEEDED), min_size=1, max_size=3, unique=True))
        return df.drop(columns=gone), gone[0]
    if kind == "drop_pair":
        col = draw(st.sampled_from([c for c in PAIR_COLS if c not in ("obs_19", "act_1")]))
        return df.drop(columns=[col]), col
    if kind == "dtype":
        col = draw(st.sampled_from(NEEDED + PAIR_COLS))
        bad = df[col].astype(str) if draw(st.booleans()) or col not in ("traj_id", "step") \
            else df[col].astype(float) + 0.5
        return df.assign(**{col: bad}), col
    if kind == "empty":
        return df.iloc[:0], "no rows"
    if kind == "duplicate":
        k = draw(st.integers(0, len(df) - 1))
        return pd.concat([df, df.iloc[[k]]], ignore_index=True), "(traj_id, step)"
    col = draw(st.sampled_from(PAIR_COLS + NEEDED[2:]))
    df = df.copy()
    df.loc[draw(st.integers(0, len(df) - 1)), col] = np.nan
    return df, col


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(broken_datasets())
def test_a_broken_dataset_is_one_error_naming_the_column(tmp_path: Path,
                                                         case: tuple[pd.DataFrame, str]) -> None:
    from charsim.iin.data import read_pairs

    df, needle = case
    path = tmp_path / "d.parquet"
    df.to_parquet(path)
    with pytest.raises(ConfigError) as exc:
        read_pairs(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and needle in msg, (needle, msg)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(broken_datasets(), st.sampled_from(["infer", "train iin"]))
def test_infer_and_train_iin_answer_a_broken_dataset_with_one_line(
        tmp_path: Path, case: tuple[pd.DataFrame, str], command: str) -> None:
    from charsim.cli.app import app

    df, needle = case
    path = tmp_path / "d.parquet"
    df.to_parquet(path)
    out = tmp_path / ("est.parquet" if command == "infer" else "iin")
    args = (["infer", "--data", str(path), "--out", str(out)] if command == "infer"
            else ["train", "iin", "--data", str(path), "--out", str(out), "--overwrite"])
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    try:
        err, std = res.stderr, res.stdout
    except ValueError:  # click < 8.2
        err, std = res.output, ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err
    assert std.strip() == "" and not out.exists()
