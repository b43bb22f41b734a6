"""IIN training (charsim.iin.train): losses and averaging, end to end on synthetic data, bad input.

SUMO-free and small (hidden <= 16, a few dozen batches)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pydantic
import pytest
import torch
import yaml

from charsim.character import CharacterSpace
from charsim.errors import ConfigError, ModelError
from charsim.iin import IINNet, load_iin
from charsim.iin.data import read_pairs
from charsim.iin.infer import evaluate
from charsim.iin.model import (
    running_average,
)
from charsim.iin.train import (
    IINTrainConfig,
    load_iin_train_config,
    prefix_average,
    train_iin,
    window_loss,
)
from tests.iin_helpers import ACT_DIM, N_CHAR, OBS_DIM, D, make_frame, tiny_net  # noqa: F401

torch.set_num_threads(1)


@pytest.mark.parametrize(("family", "low", "high"), [
    ("truncnorm", 0.0, 1.0), ("gaussian", 0.0, 1.0), ("gamma", 0.2, 2.0), ("poisson", 0.5, 5.0)])
def test_kl_of_a_distribution_with_itself_is_zero(family: str, low: float, high: float) -> None:
    space = CharacterSpace(family=family, low=low, high=high, sigma_low=0.01, sigma_high=0.3)
    p = space.sample_params(np.random.default_rng(0), 50)
    mu = torch.tensor(p.mu, dtype=torch.float64)
    sg = torch.tensor(p.sigma, dtype=torch.float64)
    kl = space.dist.torch_kl((mu, sg), (mu, sg))
    assert kl.shape == (50, N_CHAR)
    assert float(kl.abs().max()) < 1e-9
    # and it is positive for a different q
    kl2 = space.dist.torch_kl((mu, sg), (mu * 0.9 + 0.05, sg * 1.5 if family != "poisson" else sg))
    assert float(kl2.min()) > 0.0


def _batch(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(6, 5, D, generator=g)
    mask = torch.ones(6, 5, dtype=torch.bool)
    mask[0, 3:] = False
    mask[4, 1:] = False
    mu = torch.rand(6, N_CHAR, generator=g)
    sigma = 0.02 + 0.18 * torch.rand(6, N_CHAR, generator=g)
    return x, mask, mu, sigma


@pytest.mark.parametrize("loss", ["ce", "mse", "kl"])
def test_window_loss_values(loss: str) -> None:
    net = tiny_net("lstm")
    x, mask, mu, sigma = _batch()
    val, m_hat = window_loss(net, x, mask, mu, sigma, loss)
    m_t, s_t, _ = net(x)
    exp_m = running_average(m_t, mask)
    exp_s = running_average(s_t, mask)
    torch.testing.assert_close(m_hat, exp_m)
    dist = net.spec.space().dist
    if loss == "mse":
        expected = (((exp_m - mu) ** 2).sum(-1) + ((exp_s - sigma) ** 2).sum(-1)).mean()
    elif loss == "kl":
        expected = dist.torch_kl((mu, sigma), (exp_m, exp_s)).sum(-1).mean()
    else:
        expected = dist.torch_cross_entropy((mu, sigma), (exp_m, exp_s)).sum(-1).mean()
    assert val.shape == ()
    torch.testing.assert_close(val, expected)
    assert torch.isfinite(val)
    # masked steps do not matter: changing them leaves the loss unchanged
    x2 = x.clone()
    x2[0, 3:] = 50.0
    x2[4, 1:] = -50.0
    val2, _ = window_loss(net, x2, mask, mu, sigma, loss)
    torch.testing.assert_close(val2, val)


def test_prefix_average_is_the_running_mean_of_the_valid_steps() -> None:
    v = torch.tensor([[[1.0], [3.0], [5.0], [100.0]], [[2.0], [-50.0], [4.0], [6.0]]])
    mask = torch.tensor([[True, True, True, False], [True, False, True, True]])
    got = prefix_average(v, mask)[..., 0]
    torch.testing.assert_close(got, torch.tensor([[1.0, 2.0, 3.0, 3.0], [2.0, 2.0, 3.0, 4.0]]))
    torch.testing.assert_close(prefix_average(v)[..., 0][0], torch.tensor([1.0, 2.0, 3.0, 27.25]))
    # the last valid prefix is the window's running average
    torch.testing.assert_close(prefix_average(v, mask)[:, -1], running_average(v, mask))


@pytest.mark.parametrize("loss", ["ce", "mse", "kl"])
def test_every_step_loss_is_the_mean_over_window_prefixes(loss: str) -> None:
    """supervise="every_step" = the mean of the end-of-window loss over the windows
    x[:, :t], t = 1..T (the LSTM is causal, so one pass gives every prefix)."""
    net = tiny_net("lstm")
    x, _, mu, sigma = _batch(2)
    full = torch.ones(x.shape[:2], dtype=torch.bool)
    val, m_hat = window_loss(net, x, full, mu, sigma, loss, supervise="every_step")
    end, m_end = window_loss(net, x, full, mu, sigma, loss)
    torch.testing.assert_close(m_hat, m_end)  # the reported estimate is the end-of-window one
    t_max = x.shape[1]
    expected = torch.stack([window_loss(net, x[:, :t], full[:, :t], mu, sigma, loss)[0]
                            for t in range(1, t_max + 1)]).mean()
    torch.testing.assert_close(val, expected)
    assert not torch.isclose(val, end)
    # masked steps count for nothing, in the outputs and in the average over steps
    x2, mask, _, _ = _batch(2)
    x3 = x2.clone()
    x3[0, 3:] = 50.0
    x3[4, 1:] = -50.0
    a, _ = window_loss(net, x2, mask, mu, sigma, loss, supervise="every_step")
    b, _ = window_loss(net, x3, mask, mu, sigma, loss, supervise="every_step")
    torch.testing.assert_close(a, b)
    # a window of one valid step weighs one step, not T: row 4 alone = its t = 1 loss
    one, _ = window_loss(net, x2[4:5], mask[4:5], mu[4:5], sigma[4:5], loss, supervise="every_step")
    first, _ = window_loss(net, x2[4:5, :1], mask[4:5, :1], mu[4:5], sigma[4:5], loss)
    torch.testing.assert_close(one, first)


@pytest.mark.parametrize("power", [0.5, 1.0])
def test_prefix_weight_weighs_the_loss_after_t_steps_by_t_to_the_power(power: float) -> None:
    net = tiny_net("lstm")
    x, _, mu, sigma = _batch(2)
    full = torch.ones(x.shape[:2], dtype=torch.bool)
    t_max = x.shape[1]
    per_t = torch.stack([window_loss(net, x[:, :t], full[:, :t], mu, sigma, "mse")[0]
                         for t in range(1, t_max + 1)])
    w = torch.arange(1, t_max + 1, dtype=per_t.dtype) ** power
    got, _ = window_loss(net, x, full, mu, sigma, "mse", supervise="every_step", prefix_weight=power)
    torch.testing.assert_close(got, (per_t * w).sum() / w.sum())
    uniform, _ = window_loss(net, x, full, mu, sigma, "mse", supervise="every_step")
    assert not torch.isclose(got, uniform)
    # "both" adds the end-of-window loss, which the weights leave alone
    both, _ = window_loss(net, x, full, mu, sigma, "mse", supervise="both", prefix_weight=power)
    torch.testing.assert_close(both, got + per_t[-1])
    # t counts valid steps: a row whose only valid step is the first weighs 1 ** power
    x2, mask, _, _ = _batch(2)
    one, _ = window_loss(net, x2[4:5], mask[4:5], mu[4:5], sigma[4:5], "mse",
                         supervise="every_step", prefix_weight=power)
    first, _ = window_loss(net, x2[4:5, :1], mask[4:5, :1], mu[4:5], sigma[4:5], "mse")
    torch.testing.assert_close(one, first)


def test_prefix_weight_needs_per_step_supervision() -> None:
    with pytest.raises(ConfigError, match="prefix_weight=1 needs supervise"):
        load_iin_train_config(None, prefix_weight=1.0, supervise="end")
    with pytest.raises(ConfigError, match="prefix_weight"):
        load_iin_train_config(None, prefix_weight=-0.5, supervise="both")
    assert load_iin_train_config(None, prefix_weight=0.5, supervise="both").prefix_weight == 0.5


@pytest.mark.parametrize("loss", ["ce", "mse"])
def test_window_loss_with_the_last_readout(loss: str) -> None:
    """readout "last": the end loss is on the output at each window's last valid step, the
    every-step loss on every valid step's output; masked steps count for nothing."""
    net = tiny_net("lstm", readout="last")
    x, mask, mu, sigma = _batch(3)
    m_t, s_t, _ = net(x)
    end, m_hat = window_loss(net, x, mask, mu, sigma, loss)
    last = mask.sum(1) - 1  # masks here are a valid prefix
    rows = torch.arange(len(x))
    torch.testing.assert_close(m_hat, m_t[rows, last])
    dist = net.spec.space().dist

    def value(m_p: torch.Tensor, s_p: torch.Tensor, tm: torch.Tensor, ts_: torch.Tensor) -> torch.Tensor:
        if loss == "mse":
            return ((m_p - tm) ** 2).sum(-1) + ((s_p - ts_) ** 2).sum(-1)
        return dist.torch_cross_entropy((tm, ts_), (m_p, s_p)).sum(-1)

    torch.testing.assert_close(end, value(m_t[rows, last], s_t[rows, last], mu, sigma).mean())
    every, _ = window_loss(net, x, mask, mu, sigma, loss, supervise="every_step")
    per = value(m_t, s_t, mu[:, None], sigma[:, None])
    w = mask.to(per.dtype)
    torch.testing.assert_close(every, (per * w).sum() / w.sum())
    # not the mean readout's numbers
    mean_net = tiny_net("lstm")
    mean_end, _ = window_loss(mean_net, x, mask, mu, sigma, loss)
    assert not torch.isclose(mean_end, end)
    x2 = x.clone()
    x2[0, 3:] = 50.0
    x2[4, 1:] = -50.0
    for sup in ("end", "every_step", "both"):
        a, _ = window_loss(net, x, mask, mu, sigma, loss, supervise=sup)
        b, _ = window_loss(net, x2, mask, mu, sigma, loss, supervise=sup)
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("loss", ["ce", "mse"])
def test_both_supervision_is_end_plus_every_step(loss: str) -> None:
    """supervise="both" = the end-of-window loss + the every-step loss, masks respected."""
    net = tiny_net("lstm")
    x, mask, mu, sigma = _batch(2)
    both, m_both = window_loss(net, x, mask, mu, sigma, loss, supervise="both")
    end, m_end = window_loss(net, x, mask, mu, sigma, loss)
    every, _ = window_loss(net, x, mask, mu, sigma, loss, supervise="every_step")
    torch.testing.assert_close(both, end + every)
    torch.testing.assert_close(m_both, m_end)
    assert float(every.detach()) > 0 and float(end.detach()) > 0


@pytest.mark.parametrize("arch", ["lstm", "ff"])
@pytest.mark.parametrize("loss", ["ce", "mse"])
def test_gradients_reach_every_parameter(arch: str, loss: str) -> None:
    net = tiny_net(arch).train()
    x, mask, mu, sigma = _batch(1)
    val, _ = window_loss(net, x, mask, mu, sigma, loss)
    val.backward()
    params = list(net.named_parameters())
    assert params
    for name, p in params:
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().max()) > 0.0, name


def test_training_writes_its_outputs(trained: dict) -> None:
    out, cfg, summary = trained["out"], trained["cfg"], trained["summary"]
    assert sorted(p.name for p in out.iterdir()) == ["iin.pt", "train.yaml", "training.json"]
    assert summary["trajectories"] == {"train": 54, "val": 6}
    assert summary["rows"] == {"train": 54 * 40, "val": 6 * 40}
    assert 1 <= summary["epochs_run"] <= cfg.epochs
    assert len(summary["history"]) == summary["epochs_run"]
    assert 0 <= summary["best_epoch"] < summary["epochs_run"]
    assert summary["val_loss"] == min(h["val_loss"] for h in summary["history"])
    assert summary["interrupted"] is False
    assert summary["val_accuracy"] > summary["val_prior_accuracy"]
    batch_reports = [r for r in trained["reports"] if "batch" in r]
    assert len(batch_reports) == summary["epochs_run"] * cfg.batches_per_epoch
    assert all(np.isfinite(r["loss"]) for r in batch_reports)
    on_disk = json.loads((out / "training.json").read_text())
    assert on_disk["best_epoch"] == summary["best_epoch"]
    assert on_disk["val_loss"] == pytest.approx(summary["val_loss"])
    written = yaml.safe_load((out / "train.yaml").read_text())
    assert written["data"] == str(trained["data"])
    assert written["hidden"] == 16 and written["length"] == 20 and written["loss"] == "ce"
    net = load_iin(out)
    assert net.spec.hidden == 16 and net.spec.arch == "lstm"
    assert net.spec.space() == CharacterSpace()  # no metadata: the default space
    assert net.extra["epoch"] == summary["best_epoch"]


def test_trained_iin_beats_the_prior_on_held_out_data(trained: dict, tmp_path: Path) -> None:
    net = load_iin(trained["out"])
    test = tmp_path / "test.parquet"
    make_frame([40] * 20, seed=99, easy=True).to_parquet(test)
    ts = read_pairs(test)
    (res,) = evaluate(net, ts, [20], n=300)
    assert res["l"] == 20 and res["n"] == 300
    assert res["mse_ratio"] < 0.5
    assert res["accuracy_mean"] > res["prior_accuracy_mean"]
    # the same evaluation twice gives the same numbers (seeded windows and noise)
    (again,) = evaluate(net, ts, [20], n=300)
    assert again["mse"] == res["mse"]


def test_negative_noise_is_rejected() -> None:
    with pytest.raises(pydantic.ValidationError):
        IINTrainConfig(noise=-1)
    with pytest.raises(ConfigError, match="noise"):
        load_iin_train_config(None, noise=-1.0)
    with pytest.raises(ConfigError, match="noise_action"):
        load_iin_train_config(None, noise_action=-0.5)
    assert load_iin_train_config(None, noise=0.1).noise == 0.1
    assert IINTrainConfig().window == 200 and IINTrainConfig(arch="ff").window == 1


def test_train_config_from_yaml(tmp_path: Path) -> None:
    p = tmp_path / "iin.yaml"
    p.write_text("data: somewhere.parquet\nhidden: 16\nnoise: 0.05\n")
    cfg = load_iin_train_config(p, hidden=32, lr=None)
    assert (cfg.hidden, cfg.noise, cfg.lr) == (32, 0.05, 2e-3)
    p.write_text("hidden: 16\nunknown_knob: 3\n")
    with pytest.raises(ConfigError, match="unknown_knob"):
        load_iin_train_config(p)
    with pytest.raises(ConfigError, match="IIN training config .*missing.yaml' does not exist"):
        load_iin_train_config(tmp_path / "missing.yaml")


TINY = IINTrainConfig(hidden=8, length=5, epochs=1, batches_per_epoch=2, batch=4, val_windows=8)


def test_train_on_a_missing_dataset(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        train_iin(tmp_path / "missing.parquet", TINY, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_train_on_a_non_parquet_file(tmp_path: Path) -> None:
    bad = tmp_path / "data.parquet"
    bad.write_text("traj_id,step\n1,2\n")
    with pytest.raises(ConfigError, match="not a parquet file"):
        train_iin(bad, TINY, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_train_on_a_parquet_without_obs_columns(tmp_path: Path) -> None:
    path = tmp_path / "data.parquet"
    df = make_frame([5, 5])
    df.drop(columns=[f"obs_{j}" for j in range(OBS_DIM)]).to_parquet(path)
    with pytest.raises(ConfigError, match=r"obs_\*"):
        train_iin(path, TINY, tmp_path / "out")
    df.drop(columns=["c_sigma_2"]).to_parquet(path)
    with pytest.raises(ConfigError, match="c_sigma_2"):
        train_iin(path, TINY, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_kl_loss_needs_positive_c_sigma(tmp_path: Path) -> None:
    path = tmp_path / "det.parquet"
    make_frame([6] * 4, sigma=(0.0, 0.0)).to_parquet(path)
    cfg = TINY.model_copy(update={"loss": "kl"})
    with pytest.raises(ConfigError, match="loss 'kl' needs c_sigma > 0"):
        train_iin(path, cfg, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    # cross-entropy accepts deterministic characters
    summary = train_iin(path, TINY, tmp_path / "out")
    assert np.isfinite(summary["val_loss"])


def test_train_into_a_non_empty_directory(tmp_path: Path) -> None:
    path = tmp_path / "data.parquet"
    make_frame([6] * 4).to_parquet(path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(ConfigError, match="not empty"):
        train_iin(path, TINY, out)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "keep me"
    # with overwrite it trains there
    train_iin(path, TINY, out, overwrite=True)
    assert (out / "iin.pt").is_file()


def test_mixed_window_lengths(trained: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """length_min: each batch draws its length from [length_min, length]; validation stays
    at length; length_min > length is refused naming both."""
    from charsim.iin.data import TrajectorySet

    seen: list[int] = []
    orig = TrajectorySet.sample_index

    def spy(self, rng, batch, length, min_length=1):  # noqa: ANN001, ANN202
        seen.append(int(length))
        return orig(self, rng, batch, length, min_length)

    monkeypatch.setattr(TrajectorySet, "sample_index", spy)
    cfg = IINTrainConfig(hidden=8, length=20, length_min=3, epochs=1, batches_per_epoch=40,
                         batch=8, val_windows=16)
    train_iin(trained["data"], cfg, tmp_path / "m")
    val, batches = seen[0], seen[1:]
    assert val == 20 and len(batches) == 40
    assert min(batches) >= 3 and max(batches) <= 20 and len(set(batches)) > 5
    with pytest.raises(ConfigError, match="length_min=30 > length=20"):
        load_iin_train_config(None, length=20, length_min=30)


def _max_weight_change(a: IINNet, b: IINNet) -> float:
    return max(float((pa - pb).detach().abs().max()) for pa, pb in zip(a.parameters(), b.parameters()))


def test_init_fine_tunes_a_saved_iin_and_ema_averages_the_weights(trained: dict, tmp_path: Path) -> None:
    """init starts from the saved weights (the first validation equals the saved net's
    loss after one tiny step); ema saves the averaged net, which a decay near 1 keeps at
    the starting weights while plain steps move them; another architecture is refused."""
    start = load_iin(trained["out"])
    base = trained["cfg"].model_copy(update={"init": str(trained["out"]), "epochs": 1,
                                             "batches_per_epoch": 5, "lr": 1e-2})
    train_iin(trained["data"], base, tmp_path / "plain")
    moved = _max_weight_change(load_iin(tmp_path / "plain"), start)
    assert moved > 1e-3
    ema = base.model_copy(update={"ema": 0.999999})
    summary = train_iin(trained["data"], ema, tmp_path / "ema")
    kept = _max_weight_change(load_iin(tmp_path / "ema"), start)
    assert kept < 1e-3 * moved
    # the averaged net at the start is the trained one: as good on validation
    assert summary["val_accuracy"] == pytest.approx(trained["summary"]["val_accuracy"], abs=0.02)
    assert yaml.safe_load((tmp_path / "ema" / "train.yaml").read_text())["ema"] == 0.999999
    with pytest.raises(ConfigError, match=r"another architecture: hidden=16 \(config: 8\)"):
        train_iin(trained["data"], base.model_copy(update={"hidden": 8}), tmp_path / "h8")
    assert not (tmp_path / "h8").exists()  # refused before anything is written
    with pytest.raises(ModelError, match="missing"):
        train_iin(trained["data"], base.model_copy(update={"init": str(tmp_path / "missing")}),
                  tmp_path / "m")
    with pytest.raises(ConfigError, match="ema"):
        load_iin_train_config(None, ema=1.0)


def test_training_with_every_step_supervision(trained: dict, tmp_path: Path) -> None:
    """supervise: every_step trains, records the option, beats the prior at a short window
    and at the full one; an unknown value is refused naming the valid ones."""
    cfg = trained["cfg"].model_copy(update={"supervise": "every_step"})
    out = tmp_path / "es"
    summary = train_iin(trained["data"], cfg, out)
    assert summary["val_accuracy"] > summary["val_prior_accuracy"]
    assert yaml.safe_load((out / "train.yaml").read_text())["supervise"] == "every_step"
    net = load_iin(out)
    test = tmp_path / "test.parquet"
    make_frame([40] * 20, seed=99, easy=True).to_parquet(test)
    for res in evaluate(net, read_pairs(test), [2, 20], n=200):
        assert res["mse_ratio"] < 0.6, res
    with pytest.raises(ConfigError, match="supervise"):
        load_iin_train_config(None, supervise="sometimes")


def test_training_with_the_last_readout(trained: dict, tmp_path: Path) -> None:
    """readout: last trains, is saved with the model and recorded in train.yaml, and the
    model's held-out estimates (its latest outputs) beat the prior at a short and the full
    window."""
    cfg = trained["cfg"].model_copy(update={"readout": "last", "supervise": "both"})
    out = tmp_path / "last"
    summary = train_iin(trained["data"], cfg, out)
    assert summary["val_accuracy"] > summary["val_prior_accuracy"]
    assert yaml.safe_load((out / "train.yaml").read_text())["readout"] == "last"
    net = load_iin(out)
    assert net.spec.readout == "last"
    test = tmp_path / "test.parquet"
    make_frame([40] * 20, seed=99, easy=True).to_parquet(test)
    for res in evaluate(net, read_pairs(test), [2, 20], n=200):
        assert res["mse_ratio"] < 0.6, res


def test_a_window_longer_than_every_trajectory_trains_the_same_net(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--length past the longest trajectory is padding only: the arrays are cut to the longest
    trajectory (--length 100000 once filled 24 GB), and the net is the one of --length = the
    longest, weight for weight."""
    from tests.procs import pairs_frame

    from charsim.iin.data import TrajectorySet

    widths: list[int] = []
    sample = TrajectorySet.sample_index

    def recorded(self: TrajectorySet, rng: object, batch: int, length: int, *a: object) -> object:
        widths.append(length)
        return sample(self, rng, batch, length, *a)

    monkeypatch.setattr(TrajectorySet, "sample_index", recorded)
    data = tmp_path / "d.parquet"
    pairs_frame(n_traj=40, length=30).to_parquet(data)
    nets = {}
    for length in (30, 100_000):
        cfg = IINTrainConfig(hidden=8, length=length, epochs=2, batches_per_epoch=5, batch=8,
                             val_windows=16)
        summary = train_iin(data, cfg, tmp_path / f"l{length}")
        assert summary["epochs_run"] == 2
        assert max(widths) <= 30  # no window array wider than the longest trajectory
        nets[length] = torch.load(tmp_path / f"l{length}" / "iin.pt", weights_only=False)
    a, b = (n["state_dict"] for n in nets.values())
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a if isinstance(a[k], torch.Tensor))


def test_the_stop_reason_is_the_max_minutes_limit_only_when_epochs_were_left(tmp_path: Path) -> None:
    data = tmp_path / "train.parquet"
    make_frame([20] * 12, seed=0, easy=True).to_parquet(data)
    for epochs, stopped, ran in ((1, "epochs", 1), (3, "max_minutes", 1)):
        cfg = TINY.model_copy(update={"epochs": epochs, "max_minutes": 1e-9})
        summary = train_iin(data, cfg, tmp_path / f"out{epochs}")
        assert (summary["stopped"], summary["epochs_run"]) == (stopped, ran), summary["stopped"]
