"""Online inference (charsim.iin.online, charsim.iin.kernel): online == offline, the NumPy step, policy inputs.

SUMO-free and small (hidden <= 16, a few dozen batches)."""

from __future__ import annotations

import warnings

from pathlib import Path

import numpy as np
import pytest
import torch

from charsim.character import CharacterSpace
from charsim.errors import ModelError
from charsim.iin import Estimate, IINNet, IINSpec, OnlineIIN, load_iin, save_iin
from charsim.iin.data import pairs_from_frame
from charsim.iin.infer import infer_sequences
from tests.iin_helpers import ACT_DIM, N_CHAR, OBS_DIM, D, make_frame, tiny_net  # noqa: F401

torch.set_num_threads(1)


def _stream(ts, enter: list[int]) -> list[list[tuple[int, int]]]:
    """Per global step, the (trajectory, row-in-trajectory) pairs present."""
    horizon = max(e + int(n) for e, n in zip(enter, ts.lengths))
    return [[(k, t - e) for k, e in enumerate(enter) if e <= t < e + int(ts.lengths[k])]
            for t in range(horizon)]


@pytest.mark.parametrize("arch,window,how,shuffle", [("lstm", None, "mean", True), ("lstm", 5, "mean", True),
                                                      ("ff", None, "mean", True), ("ff", 5, "mean", True),
                                                      ("lstm", None, "last", True),
                                                      ("lstm", None, "mean", False)])
def test_online_matches_offline(arch: str, window: int | None, how: str, shuffle: bool) -> None:
    """Online = offline, the vehicles entering and leaving; in any order each step, or
    (``shuffle`` False) in a fixed order, where the slots of an unchanged set of vehicles
    are reused from the step before."""
    lengths = [9, 3, 17, 1, 12, 6, 14]
    enter = [0, 0, 2, 3, 3, 8, 11]
    ts = pairs_from_frame(make_frame(lengths, seed=4))
    net = tiny_net(arch, seed=5, layers=2 if arch == "lstm" else 1, readout=how)
    mu_off, sg_off = infer_sequences(net, ts, window=window, batch=3)
    if how == "last":  # the estimate after each step is that step's output
        per_step = np.concatenate([net(torch.from_numpy(ts.x[a:a + n][None]))[0][0].detach().numpy()
                                   for a, n in zip(ts.starts, ts.lengths)])
        np.testing.assert_allclose(mu_off, per_step, atol=1e-6)
        mean_mu, _ = infer_sequences(tiny_net(arch, seed=5, layers=2), ts)
        assert np.abs(mean_mu - mu_off).max() > 1e-3
    online = OnlineIIN(net, window=window, capacity=2)
    rng = np.random.default_rng(0)
    got_mu = np.full_like(mu_off, np.nan)
    got_sg = np.full_like(sg_off, np.nan)
    max_active = 0
    for t, present in enumerate(_stream(ts, enter)):
        if shuffle:
            present = [present[i] for i in rng.permutation(len(present))]  # any order
        ids = [f"veh{k}" for k, _ in present]
        rows = np.array([ts.starts[k] + r for k, r in present], dtype=np.int64)
        m, s = online.update(ids, ts.x[rows])
        assert m.shape == (len(ids), N_CHAR)
        got_mu[rows] = m
        got_sg[rows] = s
        max_active = max(max_active, len(online.active))
        # vehicles whose last step this was leave
        online.finish([f"veh{k}" for k, r in present if r == ts.lengths[k] - 1])
    assert max_active > 2  # the slots had to grow
    assert online.active == []
    np.testing.assert_allclose(got_mu, mu_off, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got_sg, sg_off, rtol=0, atol=1e-5)
    # finish() kept each vehicle's last running average
    ests = online.estimates()
    assert sorted(ests) == sorted(f"veh{k}" for k in range(len(lengths)))
    for k, n in enumerate(lengths):
        e = online.estimate(f"veh{k}")
        assert isinstance(e, Estimate) and e.steps == n
        last = ts.starts[k] + n - 1
        np.testing.assert_allclose(e.mu, mu_off[last], atol=1e-5)
        np.testing.assert_allclose(e.sigma, sg_off[last], atol=1e-5)


@torch.no_grad()
def test_online_window_differs_from_full_average_after_window_steps() -> None:
    ts = pairs_from_frame(make_frame([12], seed=2))
    net = tiny_net(seed=2)
    full, _ = infer_sequences(net, ts)
    win, _ = infer_sequences(net, ts, window=5)
    np.testing.assert_allclose(win[:5], full[:5], atol=1e-12)
    assert np.abs(win[5:] - full[5:]).max() > 1e-4
    # the windowed value is the mean of the last 5 per-step outputs
    per_step, _, _ = net(torch.from_numpy(ts.x[None]))
    np.testing.assert_allclose(win[11], per_step[0, 7:12].double().mean(0).numpy(), atol=1e-6)


def test_online_update_rejects_a_vehicle_twice_in_one_step() -> None:
    ts = pairs_from_frame(make_frame([4], seed=7))
    online = OnlineIIN(tiny_net(seed=7), capacity=2)
    online.update(["a", "b"], ts.x[:2])
    online.update(["a", "b"], ts.x[:2])  # the same vehicles again: fine
    with pytest.raises(ValueError, match="same vehicle id twice"):
        online.update(["a", "a"], ts.x[:2])
    with pytest.raises(ValueError, match="shape"):
        online.update(["a", "b"], ts.x[:3])


def test_reentering_vehicle_starts_from_a_fresh_state() -> None:
    ts = pairs_from_frame(make_frame([6, 4], seed=7))
    net = tiny_net(seed=7)
    mu_off, sg_off = infer_sequences(net, ts)
    online = OnlineIIN(net, capacity=1)
    assert online.estimate("car") is None
    for r in range(6):
        online.update(["car"], ts.x[r:r + 1])
    online.finish(["car", "never-seen"])  # unknown ids are ignored
    first = online.estimate("car")
    assert first is not None and first.steps == 6
    np.testing.assert_allclose(first.mu, mu_off[5], atol=1e-5)
    assert online.active == []
    # the same id comes back driving trajectory 1: a fresh state, not a continuation
    m, s = online.update(["car"], ts.x[6:7])
    np.testing.assert_allclose(m[0], mu_off[6], atol=1e-5)
    np.testing.assert_allclose(s[0], sg_off[6], atol=1e-5)
    e = online.estimate("car")
    assert e is not None and e.steps == 1
    assert online.estimates()["car"].steps == 1
    for r in range(7, 10):
        online.update(["car"], ts.x[r:r + 1])
    e = online.estimate("car")
    assert e is not None and e.steps == 4
    np.testing.assert_allclose(e.mu, mu_off[9], atol=1e-5)
    # an empty step is allowed
    m0, s0 = online.update([], np.zeros((0, D)))
    assert m0.shape == (0, N_CHAR) and s0.shape == (0, N_CHAR)
    with pytest.raises(ValueError, match="window=0"):
        OnlineIIN(net, window=0)


@pytest.mark.parametrize("arch,extra", [("lstm", {}), ("lstm", {"layers": 2, "encoder": 1}),
                                        ("lstm", {"decision_repeat": 5}), ("ff", {"layers": 2}),
                                        ("lstm", {"family": "poisson", "low": 0.5, "high": 4.0})])
def test_numpy_step_kernel_equals_the_torch_step(arch: str, extra: dict) -> None:
    """StepKernel (the online path's NumPy step) = IINNet.step to float32 rounding."""
    from charsim.iin.kernel import StepKernel

    torch.manual_seed(1)
    spec = IINSpec(arch=arch, hidden=8, **extra)  # type: ignore[arg-type]
    d = spec.in_dim
    net = IINNet(spec, np.linspace(-1, 1, d).astype(np.float32), np.linspace(1, 2, d)).eval()
    with torch.no_grad():  # large weights: saturated gates and softplus far from 0 are covered
        for p in net.parameters():
            p.mul_(4.0)
    # the LSTM gates by tanh (few rows) and by exp (from kern.exp_gates_from rows on)
    kerns = {"tanh": StepKernel(net), "exp": StepKernel(net)}
    kerns["tanh"].exp_gates_from, kerns["exp"].exp_gates_from = 10**9, 1
    kern = kerns["tanh"]
    assert kern.recurrent == (arch == "lstm")
    x = 3.0 * np.random.default_rng(2).standard_normal((4, 15, d)).astype(np.float32)
    x[:, 7] *= 30.0  # gates far beyond e^-x's float32 range (x < -88): σ = 0 exactly, no warning
    dec = np.random.default_rng(3).random((4, 15)) < 0.3 if spec.uses_decisions else None
    st_t, st_k = None, {name: None for name in kerns}
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # saturated gates: e^-x = inf is not one
        for t in range(15):
            d_t = None if dec is None else dec[:, t]
            m_t, s_t, st_t = net.step(torch.from_numpy(x[:, t]), st_t,
                                      decision=None if d_t is None else torch.from_numpy(d_t).reshape(4, 1))
            for name, k in kerns.items():
                out, st_k[name] = k(x[:, t], st_k[name], d_t)
                assert out.dtype == np.float32 and out.shape == (4, 2 * net.n)
                np.testing.assert_allclose(out[:, :net.n], m_t.numpy(), rtol=1e-5, atol=1e-5)
                np.testing.assert_allclose(out[:, net.n:], s_t.numpy(), rtol=1e-5, atol=1e-5)
                if arch == "lstm":
                    np.testing.assert_allclose(st_k[name][0], st_t[0].numpy(), atol=1e-5)
                    np.testing.assert_allclose(st_k[name][1], st_t[1].numpy(), rtol=1e-5, atol=1e-5)
                else:
                    assert st_k[name] is None
    if spec.uses_decisions:
        with pytest.raises(ValueError, match="decision"):
            kern(x[:, 0], None, None)


def test_bfloat16_products_track_the_float32_step(monkeypatch: pytest.MonkeyPatch) -> None:
    """precision="bfloat16": products of BF16_MIN_MACS multiply-adds or more run in
    bfloat16 (the step within its rounding of float32's, and not equal to it), smaller ones
    in float32 (equal); the padded input buffer a bigger batch left behind changes nothing;
    an unknown precision is refused."""
    from charsim.iin import kernel as kmod

    torch.manual_seed(0)
    spec = IINSpec(arch="lstm", obs_dim=5, act_dim=2, hidden=64, encoder=1, decision_repeat=3,
                   readout="last", policy_layers=(11, 32, 32, 2),
                   policy_anchors=_policy_net().spec.policy_anchors)
    net = IINNet(spec).eval()
    rng = np.random.default_rng(4)
    x = rng.standard_normal((40, 30, spec.in_dim)).astype(np.float32)

    def worst_difference() -> float:
        f32, bf16 = kmod.StepKernel(net), kmod.StepKernel(net, "bfloat16")
        st_f = st_b = None
        worst = 0.0
        for t in range(30):
            dec = (np.arange(len(x)) + t) % 3 == 0  # the policy's layers run at 9 anchors too
            out_f, st_f = f32(x[:, t], st_f, dec)
            out_b, st_b = bf16(x[:, t], st_b, dec)
            assert out_b.dtype == np.float32 and out_b.shape == out_f.shape
            worst = max(worst, float(np.abs(out_b - out_f).max()))
        return worst

    assert worst_difference() == 0.0  # this small net's products are all under 2 M MACs
    monkeypatch.setattr(kmod, "BF16_MIN_MACS", 1)  # every product but the first layer's
    assert 0.0 < worst_difference() < 0.03  # bfloat16 keeps 8 significant bits
    # the padding rows of the input buffer hold an earlier, bigger batch: no effect
    bf16 = kmod.StepKernel(net, "bfloat16")
    big = rng.standard_normal((42, spec.in_dim)).astype(np.float32)
    small = rng.standard_normal((35, spec.in_dim)).astype(np.float32)  # both padded to 48
    dec = np.ones(len(small), dtype=bool)
    bf16(big, None, np.ones(len(big), dtype=bool))
    again, _ = bf16(small, None, dec)
    fresh, _ = kmod.StepKernel(net, "bfloat16")(small, None, dec)
    np.testing.assert_array_equal(again, fresh)
    with pytest.raises(ValueError, match="precision='float16'; valid: float32, bfloat16"):
        kmod.StepKernel(net, "float16")


def _policy_net() -> IINNet:
    from charsim.iin.train import anchor_characters

    torch.manual_seed(0)
    spec = IINSpec(arch="lstm", obs_dim=5, act_dim=2, hidden=8, encoder=1, decision_repeat=3,
                   readout="last", policy_layers=(11, 16, 2),
                   policy_anchors=anchor_characters(CharacterSpace(), 9))
    net = IINNet(spec).eval()
    for p in net.policy.parameters():  # type: ignore[union-attr]
        torch.nn.init.normal_(p)
    return net


@pytest.mark.parametrize("encoder,mean", [(1, 0.0), (0, 0.0), (1, 2.0e4)])
def test_kernel_folds_the_inputs_into_the_first_layer_exactly(encoder: int, mean: float) -> None:
    """StepKernel folds the normalisation, the decision flag and the tiled action of the
    policy residuals into its first layer (a relu encoder or, without one, the LSTM); a
    feature whose mean is large against its std is centred instead of folded (the folded
    bias would cancel in float32): both give the torch step's numbers."""
    from charsim.iin.kernel import StepKernel
    from charsim.iin.train import anchor_characters

    torch.manual_seed(4)
    spec = IINSpec(arch="lstm", obs_dim=5, act_dim=2, hidden=8, encoder=encoder, decision_repeat=3,
                   readout="last", policy_layers=(11, 16, 2),
                   policy_anchors=anchor_characters(CharacterSpace(), 9))
    x_mean = np.linspace(-1, 1, 7).astype(np.float32)
    x_mean[2] = mean
    x_std = np.linspace(0.5, 2, 7).astype(np.float32)
    net = IINNet(spec, x_mean, x_std).eval()
    for p in net.policy.parameters():  # type: ignore[union-attr]
        torch.nn.init.normal_(p)
    kern = StepKernel(net)
    assert (kern.center is None) == (mean == 0.0)
    x = torch.randn(3, 10, 7) * 2.0
    x[..., 2] += mean
    d = torch.rand(3, 10) < 0.4
    with torch.no_grad():
        m, s, _ = net(x, decision=d)
    st, outs = None, []
    for t in range(10):
        o, st = kern(x[:, t].numpy(), st, d[:, t].numpy())
        outs.append(o)
    out = np.stack(outs, 1)
    np.testing.assert_allclose(out[..., :3], m.numpy(), atol=1e-5)
    np.testing.assert_allclose(out[..., 3:], s.numpy(), atol=1e-5)


def test_policy_inputs_hold_the_action_of_the_last_decision() -> None:
    """The residual at step t is ã_t − Π(õ_d): d the last decision step at or before t (the
    window's first step counts as one); the policy is frozen (no trainable weights)."""
    net = _policy_net()
    x = torch.randn(2, 7, 7)
    dec = torch.tensor([[1, 0, 0, 1, 0, 0, 1], [0, 0, 1, 0, 0, 0, 0]], dtype=torch.bool)
    res, held = net._policy_residuals(x, dec, None)
    acts = net.policy_actions(x[..., :5].reshape(-1, 5)).reshape(2, 7, -1)
    d_of = [[0, 0, 0, 3, 3, 3, 6], [0, 0, 2, 2, 2, 2, 2]]
    for b in range(2):
        for t in range(7):
            want = x[b, t, 5:].repeat(9) - acts[b, d_of[b][t]]
            torch.testing.assert_close(res[b, t], want)
    torch.testing.assert_close(held, acts[[0, 1], [6, 2]])
    assert all(not p.requires_grad for p in net.policy.parameters())  # type: ignore[union-attr]
    # observations are clipped to the policy's bounds before it sees them
    net.policy_low[:5] = -0.1
    net.policy_high[:5] = 0.1
    far = net.policy_actions(torch.full((1, 5), 50.0))
    torch.testing.assert_close(far, net.policy_actions(torch.full((1, 5), 0.1)))


def test_policy_input_net_steps_online_as_offline_and_reloads(tmp_path: Path) -> None:
    from charsim.iin.kernel import StepKernel

    net = _policy_net()
    x = torch.randn(4, 12, 7)
    d = torch.zeros(4, 12, dtype=torch.bool)
    d[:, ::3] = True
    d[1, 0] = False  # a vehicle first seen between two decisions
    with torch.no_grad():
        m, _, st = net(x, decision=d)
        assert len(st) == 3 and st[2].shape == (4, 18)
        state, outs = None, []
        for t in range(12):
            mu, _, state = net.step(x[:, t], state, decision=d[:, t])
            outs.append(mu)
        torch.testing.assert_close(torch.stack(outs, 1), m, atol=1e-5, rtol=0)
        m1, _, s1 = net(x[:, :5], decision=d[:, :5])  # the held actions are carried
        m2, _, _ = net(x[:, 5:], s1, decision=d[:, 5:])
        torch.testing.assert_close(torch.cat([m1, m2], 1), m, atol=1e-5, rtol=0)
    k, kst, kout = StepKernel(net), None, []
    for t in range(12):
        o, kst = k(x[:, t].numpy(), kst, d[:, t].numpy())
        kout.append(o[:, :3])
    np.testing.assert_allclose(np.stack(kout, 1), m.numpy(), atol=1e-5)
    for row in range(4):  # one vehicle at a time: the kernel's B = 1 path
        kst, kout = None, []
        for t in range(12):
            o, kst = k(x[row:row + 1, t].numpy(), kst, d[row:row + 1, t].numpy())
            kout.append(o[0, :3])
        np.testing.assert_allclose(np.stack(kout), m[row].numpy(), atol=1e-5)
    online = OnlineIIN(net, capacity=1)  # grows: the held actions move with the slots
    for t in range(12):
        ids = ["a"] if t < 4 else ["a", "late"]
        rows = [0] if t < 4 else [0, 1]
        mu_on, _ = online.update(ids, x[rows, t].numpy(), d[rows, t].numpy())
    with torch.no_grad():
        late, _, _ = net(x[1:2, 4:], decision=d[1:2, 4:])  # its own window from step 4
    np.testing.assert_allclose(mu_on[0], m[0, -1].numpy(), atol=1e-5)
    np.testing.assert_allclose(mu_on[1], late[0, -1].numpy(), atol=1e-5)
    save_iin(net, tmp_path / "m")
    back = load_iin(tmp_path / "m")
    assert back.spec == net.spec
    with torch.no_grad():
        torch.testing.assert_close(back(x, decision=d)[0], m)


def test_policy_input_specs_are_checked() -> None:
    ok = dict(arch="lstm", obs_dim=5, act_dim=2, decision_repeat=3, policy_layers=(11, 16, 2),
              policy_anchors=((0.5,) * 6,))
    IINSpec(**ok)
    with pytest.raises(ModelError, match="decision flags"):
        IINSpec(**{**ok, "decision_repeat": 0})
    with pytest.raises(ModelError, match="need arch 'lstm'"):
        IINSpec(**{**ok, "arch": "ff"})
    with pytest.raises(ModelError, match=r"policy_layers \[12, 16, 2\]: need \[11, \.\.\., 2\]"):
        IINSpec(**{**ok, "policy_layers": (12, 16, 2)})
    with pytest.raises(ModelError, match="6 values each"):
        IINSpec(**{**ok, "policy_anchors": ((0.5,) * 3,)})


@pytest.mark.parametrize("arch,window,readout", [("lstm", None, "mean"), ("ff", 3, "mean"),
                                                 ("lstm", None, "last")])
def test_estimate_arrays_equal_estimate_per_vehicle(arch: str, window: int | None, readout: str) -> None:
    # the live view's one gather gives every vehicle the numbers estimate() gives it:
    # live ones (several step counts), a finished one (its final estimate), unseen ones
    ts = pairs_from_frame(make_frame([9, 9, 9], seed=4))
    online = OnlineIIN(tiny_net(arch=arch, seed=4, readout=readout), window=window, capacity=2)
    x = ts.x
    for t in range(6):
        ids = ["a", "b"] if t < 2 else ["a", "b", "c"]
        online.update(ids, x[[0, 1, 2][: len(ids)]] + 0.01 * t)
    online.finish(["b"])
    ids = ["c", "zz", "a", "b", "never"]
    mu, sigma, steps = online.estimate_arrays(ids)
    assert mu.shape == sigma.shape == (5, N_CHAR) and steps.tolist() == [4, 0, 6, 6, 0]
    for i, vid in enumerate(ids):
        est = online.estimate(vid)
        if est is None:
            assert np.isnan(mu[i]).all() and np.isnan(sigma[i]).all()
        else:
            np.testing.assert_array_equal(mu[i], est.mu)
            np.testing.assert_array_equal(sigma[i], est.sigma)
            assert steps[i] == est.steps
