"""Pilot (not product code): an LSTM IIN that gets the universal policy's actions as inputs.

    python scripts/pilot_policy_inputs.py OUT EPOCHS [THREADS]          # residuals at step t
    PF_DEC=1 python scripts/pilot_policy_inputs.py OUT EPOCHS [THREADS] # at the last decision

Per step, the net gets besides (õ_t, ã_t) the residuals ã_t − Π(õ, c_j) of the shipped
policy's deterministic action at K = 9 fixed anchor characters c_j (the box centre and
the 8 corners of [0.2, 0.8]^3, c_sigma = 0.1): what the action says about the character,
measured against what drivers of known characters would have done. With ``PF_DEC=1`` the
residual is taken against the policy's action at the window's last decision step (the
action held since; the decision flag is one more input), so it is exact at every step
and the policy runs once per decision, not once per step. Everything else is the shipped
recipe (``charsim/models/iin_lstm.train.yaml``, ``--epochs`` EPOCHS): trained through
``charsim.iin.train.train_iin`` with ``IINNet`` swapped for the subclass below, scored on
2000 held-out windows per l with ``charsim.iin.infer.evaluate``; OUT/pilot.json holds the
numbers. The saved ``iin.pt`` is not loadable by ``load_iin`` (the extra weights).
"""
import itertools, json, sys, time
import numpy as np, torch
from torch import nn
import charsim.iin.train as T
from charsim.iin.model import IINNet
from charsim.policy.controller import load_policy
from charsim.iin.data import read_pairs
from charsim.iin.infer import evaluate

K_LEVELS = (0.2, 0.8)
pol = load_policy(None)
actor = pol.policy.actor
OLOW = torch.as_tensor(pol.observation_space.low); OHIGH = torch.as_tensor(pol.observation_space.high)

class PFNet(IINNet):
    def __init__(self, spec, x_mean=None, x_std=None):
        super().__init__(spec, x_mean, x_std)
        anchors = [[0.5] * 3] + [list(c) for c in itertools.product(K_LEVELS, repeat=3)]
        a = torch.tensor(anchors, dtype=torch.float32)
        a = torch.cat([a, torch.full_like(a, 0.1)], 1)          # (K, 6): c_mu, c_sigma
        self.register_buffer("anchors", a)
        self.k = len(anchors)
        lin = [m for m in actor.latent_pi if isinstance(m, nn.Linear)]
        self.pi = nn.Sequential(nn.Linear(26, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 2))
        with torch.no_grad():
            self.pi[0].weight.copy_(lin[0].weight); self.pi[0].bias.copy_(lin[0].bias)
            self.pi[2].weight.copy_(lin[1].weight); self.pi[2].bias.copy_(lin[1].bias)
            self.pi[4].weight.copy_(actor.mu.weight); self.pi[4].bias.copy_(actor.mu.bias)
        self.pi.requires_grad_(False)
        h = spec.hidden
        self.pre[0] = nn.Linear(self.pre[0].in_features + 2 * self.k, h)

    def feats(self, x):
        o = x[..., : self.spec.obs_dim]; a = x[..., self.spec.obs_dim:]
        with torch.no_grad():
            # first layer split: W_o o + W_c c_j
            W = self.pi[0].weight; b = self.pi[0].bias
            oc = torch.maximum(torch.minimum(o, OHIGH[:20]), OLOW[:20])
            h_o = oc @ W[:, :20].T + b                              # (..., 256)
            h_c = self.anchors @ W[:, 20:].T                         # (K, 256)
            h1 = torch.relu(h_o.unsqueeze(-2) + h_c)                 # (..., K, 256)
            act = torch.tanh(self.pi[4](self.pi[3](self.pi[2](h1))))  # (..., K, 2)
        r = a.unsqueeze(-2) - act
        return r.flatten(-2)

    def forward(self, x, state=None, decision=None):
        z = torch.cat([self.normalise(x), self.feats(x)], -1)
        z = self.pre(z)
        feat, state = self.rnn(z, state)
        mu, sigma = self.outputs(feat)
        return mu, sigma, state

class PFNetDec(PFNet):
    """Residuals against the policy's action at the window's last decision step (the action
    held since), the decision flag as one more input."""
    def forward(self, x, state=None, decision=None):
        z = self.normalise(x)
        d = torch.as_tensor(decision).to(torch.bool).reshape(z.shape[:-1])
        z = torch.cat([z, d.to(z.dtype).unsqueeze(-1)], -1)
        o_dim = self.spec.obs_dim
        act = self.feats_act(x)                                       # (B, T, K, 2)
        t = torch.arange(x.shape[-2]).expand(d.shape)
        last = torch.where(d, t, torch.full_like(t, -1)).cummax(dim=-1).values
        last = torch.where(last < 0, t, last)
        act = torch.gather(act, -3, last[..., None, None].expand(act.shape))
        r = (x[..., o_dim:].unsqueeze(-2) - act).flatten(-2)
        z = self.pre(torch.cat([z, r], -1))
        feat, state = self.rnn(z, state)
        mu, sigma = self.outputs(feat)
        return mu, sigma, state

    def feats_act(self, x):
        o = x[..., : self.spec.obs_dim]
        with torch.no_grad():
            W = self.pi[0].weight; b = self.pi[0].bias
            oc = torch.maximum(torch.minimum(o, OHIGH[:20]), OLOW[:20])
            h1 = torch.relu((oc @ W[:, :20].T + b).unsqueeze(-2) + self.anchors @ W[:, 20:].T)
            return torch.tanh(self.pi[4](self.pi[3](self.pi[2](h1))))

import os
if os.environ.get("PF_DEC"):
    PFNet = PFNetDec
T.IINNet = PFNet
out = sys.argv[1]; epochs = int(sys.argv[2])
cfg = T.load_iin_train_config("charsim/models/iin_lstm.train.yaml", epochs=epochs, threads=int(sys.argv[3]) if len(sys.argv) > 3 else 1,
                              decision_input=True if os.environ.get("PF_DEC") else None)
t0 = time.time()
summ = T.train_iin("runs/models/data/train.parquet", cfg, out, overwrite=True)
print("val", summ["val_accuracy"], "best", summ["best_epoch"], "min", round((time.time() - t0) / 60, 1), flush=True)
# reload best weights into a PFNet
blob = torch.load(out + "/iin.pt", weights_only=False)
from charsim.iin.model import IINSpec
sp = blob["spec"]; sp["obs_names"] = tuple(sp["obs_names"]); sp["action_names"] = tuple(sp["action_names"])
net = PFNet(IINSpec(**sp)); net.load_state_dict(blob["state_dict"]); net.eval()
ts = read_pairs("runs/models/data/held.parquet")
res = evaluate(net, ts, [1, 10, 100, 200], n=2000)
for r in res:
    print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items() if k in ("l", "accuracy", "mse_ratio", "prior_accuracy")}, flush=True)
json.dump({"val": summ["val_accuracy"], "res": res}, open(out + "/pilot.json", "w"), default=float)
