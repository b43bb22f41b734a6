"""The observer (paper meta-agent): noise statistics, seeding, partial visibility, bad configs."""

from __future__ import annotations

import inspect
import math
import subprocess
import sys

import numpy as np
import pytest

from charsim.errors import ConfigError
from charsim.observer import ObservedPairs, Observer

OBS_DIM, ACT_DIM = 20, 2


def true_pairs(n: int, seed: int = 0) -> tuple[list[str], np.ndarray, np.ndarray]:
    """n vehicles' true (o_t, a_t) in normalised units, float32."""
    rng = np.random.default_rng(seed)
    ids = [f"veh{i}" for i in range(n)]
    obs = rng.uniform(-1.0, 1.0, size=(n, OBS_DIM)).astype(np.float32)
    act = rng.uniform(-1.0, 1.0, size=(n, ACT_DIM)).astype(np.float32)
    return ids, obs, act


# ------------------------------------------------------------------ noise statistics


def test_noise_has_zero_mean_and_the_configured_std() -> None:
    ids, o, a = true_pairs(20000)
    seen = Observer(sigma_obs=0.1, sigma_act=0.3, seed=3).observe(ids, o, a)
    assert seen.obs.shape == (20000, OBS_DIM) and seen.act.shape == (20000, ACT_DIM)
    assert seen.obs.dtype == np.float32 and seen.act.dtype == np.float32
    do = (seen.obs - o).astype(np.float64)
    da = (seen.act - a).astype(np.float64)
    # 400k obs draws: standard error of the mean 1.6e-4, of the std 1.1e-4
    assert abs(do.mean()) < 2e-3
    assert do.std() == pytest.approx(0.1, abs=2e-3)
    # per feature (20k draws each): every feature is noisy, none is skipped or doubled
    np.testing.assert_allclose(do.std(axis=0), 0.1, atol=5e-3)
    np.testing.assert_allclose(do.mean(axis=0), 0.0, atol=5e-3)
    # 40k action draws: standard error of the std ~1e-3
    assert abs(da.mean()) < 1e-2
    assert da.std() == pytest.approx(0.3, abs=1e-2)
    np.testing.assert_allclose(da.std(axis=0), 0.3, atol=1.5e-2)
    # Gaussian: ~68.3 % of draws within one sigma
    assert np.mean(np.abs(do) < 0.1) == pytest.approx(0.6827, abs=5e-3)
    # observation and action noise are independent draws
    assert abs(np.corrcoef(do[:, 0], da[:, 0])[0, 1]) < 0.03


def test_sigma_act_none_uses_sigma_obs() -> None:
    ob = Observer(sigma_obs=0.25, seed=1)
    assert ob.sigma_act == 0.25
    ids, o, a = true_pairs(20000, seed=1)
    seen = ob.observe(ids, o, a)
    assert (seen.act - a).astype(np.float64).std() == pytest.approx(0.25, abs=8e-3)
    # an explicit 0 on the actions is not "None": actions stay exact
    exact = Observer(sigma_obs=0.25, sigma_act=0.0, seed=1).observe(ids, o, a)
    np.testing.assert_array_equal(exact.act, a)
    assert (exact.obs - o).std() == pytest.approx(0.25, abs=3e-3)


# ------------------------------------------------------------------ seeding


def test_same_seed_same_noise_other_seed_differs_and_reset_restarts() -> None:
    ids, o, a = true_pairs(50)
    first = Observer(sigma_obs=0.1, sigma_act=0.2, seed=7)
    twin = Observer(sigma_obs=0.1, sigma_act=0.2, seed=7)
    other = Observer(sigma_obs=0.1, sigma_act=0.2, seed=8)
    run1 = [first.observe(ids, o, a) for _ in range(3)]
    run2 = [twin.observe(ids, o, a) for _ in range(3)]
    for s1, s2 in zip(run1, run2):
        np.testing.assert_array_equal(s1.obs, s2.obs)
        np.testing.assert_array_equal(s1.act, s2.act)
    # the stream advances: consecutive steps get fresh noise
    assert not np.array_equal(run1[0].obs, run1[1].obs)
    o8 = other.observe(ids, o, a)
    assert not np.array_equal(o8.obs, run1[0].obs)
    assert not np.array_equal(o8.act, run1[0].act)
    # reset() restarts the stream from the first step
    first.reset()
    again = first.observe(ids, o, a)
    np.testing.assert_array_equal(again.obs, run1[0].obs)
    np.testing.assert_array_equal(again.act, run1[0].act)
    # reset(seed) switches to that seed's stream
    first.reset(seed=8)
    assert first.seed == 8
    np.testing.assert_array_equal(first.observe(ids, o, a).obs, o8.obs)


# ------------------------------------------------------------------ zero noise, no character


def test_zero_noise_returns_the_inputs_unchanged() -> None:
    ids, o, a = true_pairs(17)
    seen = Observer(seed=5).observe(ids, o, a)
    assert isinstance(seen, ObservedPairs)
    assert seen.ids == ids and len(seen) == 17
    np.testing.assert_array_equal(seen.index, np.arange(17))
    np.testing.assert_array_equal(seen.obs, o)
    np.testing.assert_array_equal(seen.act, a)
    # float64 inputs come back float32 with the same values
    seen64 = Observer().observe(ids, o.astype(np.float64), a.astype(np.float64))
    assert seen64.obs.dtype == np.float32
    np.testing.assert_array_equal(seen64.obs, o)
    pairs = seen.pairs()
    assert pairs.shape == (17, OBS_DIM + ACT_DIM)
    np.testing.assert_array_equal(pairs[:, :OBS_DIM], o)
    np.testing.assert_array_equal(pairs[:, OBS_DIM:], a)


def test_observer_takes_no_character() -> None:
    init = set(inspect.signature(Observer.__init__).parameters) - {"self"}
    observe = set(inspect.signature(Observer.observe).parameters) - {"self"}
    assert init == {"sigma_obs", "sigma_act", "sensing_range", "position", "seed", "stream"}
    assert observe == {"ids", "obs", "act", "positions"}
    with pytest.raises(TypeError):
        Observer(sigma_obs=0.1, character=np.zeros(3))  # type: ignore[call-arg]
    ids, o, a = true_pairs(3)
    with pytest.raises(TypeError):
        Observer().observe(ids, o, a, c_mu=np.zeros((3, 3)))  # type: ignore[call-arg]


def test_observer_and_iin_modules_do_not_import_sumo() -> None:
    code = ("import charsim.observer, charsim.iin, charsim.iin.train, charsim.iin.online, "
            "charsim.iin.infer, sys; "
            "assert 'libsumo' not in sys.modules and 'traci' not in sys.modules, "
            "sorted(m for m in sys.modules if 'sumo' in m or 'traci' in m)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_row_count_mismatch_is_a_value_error() -> None:
    ids, o, a = true_pairs(4)
    with pytest.raises(ValueError, match="4 ids, 3 observations"):
        Observer().observe(ids, o[:3], a)
    with pytest.raises(ValueError, match="4 ids, 4 observations, 2 actions"):
        Observer().observe(ids, o, a[:2])


def test_no_vehicles_gives_empty_pairs() -> None:
    seen = Observer(sigma_obs=0.1).observe([], np.zeros((0, OBS_DIM)), np.zeros((0, ACT_DIM)))
    assert len(seen) == 0 and seen.ids == []
    assert seen.obs.shape == (0, OBS_DIM) and seen.act.shape == (0, ACT_DIM)
    assert seen.pairs().shape == (0, OBS_DIM + ACT_DIM)


# ------------------------------------------------------------------ partial visibility


POSITIONS = np.array([[10.0, 0.0],     # at the observer
                      [100.0, 0.0],    # far
                      [13.0, 4.0],     # distance exactly 5 (on the edge: seen)
                      [10.0, -4.9],    # 4.9
                      [15.1, 0.0],     # 5.1: just outside
                      [6.0, 3.0]])     # 5.0 again, the other side


def test_sensing_range_keeps_vehicles_within_range_in_order() -> None:
    ids, o, a = true_pairs(6)
    ob = Observer(sensing_range=5.0, position=(10.0, 0.0))
    assert ob.needs_positions and not Observer().needs_positions
    np.testing.assert_array_equal(ob.visible(POSITIONS), [True, False, True, True, False, True])
    seen = ob.observe(ids, o, a, positions=POSITIONS)
    assert seen.ids == ["veh0", "veh2", "veh3", "veh5"]
    np.testing.assert_array_equal(seen.index, [0, 2, 3, 5])
    np.testing.assert_array_equal(seen.obs, o[[0, 2, 3, 5]])
    np.testing.assert_array_equal(seen.act, a[[0, 2, 3, 5]])
    # nobody in range: an empty report, not an error
    none = ob.observe(ids, o, a, positions=POSITIONS + 1000.0)
    assert none.ids == [] and none.obs.shape == (0, OBS_DIM)
    # a position without a range sees everybody
    everybody = Observer(position=(0.0, 0.0)).observe(ids, o, a, positions=POSITIONS)
    assert everybody.ids == ids


def test_noise_is_drawn_for_the_visible_rows_only() -> None:
    ids, o, a = true_pairs(6)
    ranged = Observer(sigma_obs=0.1, sensing_range=5.0, position=(10.0, 0.0), seed=11)
    full = Observer(sigma_obs=0.1, seed=11)
    vis = [0, 2, 3, 5]
    for _ in range(2):  # the streams stay in step over several steps
        r = ranged.observe(ids, o, a, positions=POSITIONS)
        f = full.observe([ids[i] for i in vis], o[vis], a[vis])
        np.testing.assert_array_equal(r.obs, f.obs)
        np.testing.assert_array_equal(r.act, f.act)
        assert not np.array_equal(r.obs, o[vis])


def test_positions_are_required_with_a_sensing_range() -> None:
    ids, o, a = true_pairs(3)
    ob = Observer(sensing_range=50.0, position=(0.0, 0.0))
    with pytest.raises(ValueError, match="positions are required"):
        ob.observe(ids, o, a)


# ------------------------------------------------------------------ invalid configs


@pytest.mark.parametrize(("kwargs", "named"), [
    ({"sigma_obs": -0.1}, "sigma_obs=-0.1"),
    ({"sigma_obs": math.nan}, "sigma_obs=nan"),
    ({"sigma_obs": math.inf}, "sigma_obs=inf"),
    ({"sigma_obs": 0.1, "sigma_act": -2.0}, "sigma_act=-2.0"),
    ({"sigma_act": math.nan}, "sigma_act=nan"),
    ({"sensing_range": 0.0, "position": (0.0, 0.0)}, "sensing_range=0.0"),
    ({"sensing_range": -5.0, "position": (0.0, 0.0)}, "sensing_range=-5.0"),
    ({"sensing_range": math.nan, "position": (0.0, 0.0)}, "sensing_range=nan"),
    ({"sensing_range": 30.0}, "position"),
])
def test_invalid_configs_raise_config_error_naming_the_value(kwargs: dict, named: str) -> None:
    with pytest.raises(ConfigError) as exc:
        Observer(**kwargs)
    assert named in str(exc.value)
    assert "\n" not in str(exc.value)
