"""Score a pilot net of ``scripts/pilot_policy_inputs.py`` on the Table 1 windows of an
``eval paper`` report and pair it with that report's IRC estimates (not product code).

    PF_DEC=1 python scripts/pilot_table1.py PILOT_OUT REPORT_DIR [--held PATH] [--seed 0] [--n 1000]

The windows are the report's (``charsim.evaluation.paper._Held.windows``, same seed, n
and tag, sigma_test = 0), so the difference is paired window by window.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

HERE = Path(__file__).resolve().parent


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("pilot", type=Path)
    ap.add_argument("report", type=Path)
    ap.add_argument("--held", type=Path, default=Path("runs/models/data/held.parquet"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n", type=int, default=1000)
    args = ap.parse_args()
    sys.argv = ["pilot", "/nonexistent", "1"]  # the pilot module reads argv when run whole
    src = (HERE / "pilot_policy_inputs.py").read_text().split("T.IINNet = PFNet")[0]
    ns: dict = {"__name__": "pilot"}
    exec(compile(src, "pilot_policy_inputs.py", "exec"), ns)
    from charsim.evaluation.paper import _Held
    from charsim.iin.model import IINSpec, readout

    torch.set_num_threads(1)
    blob = torch.load(args.pilot / "iin.pt", weights_only=False)
    sp = blob["spec"]
    sp["obs_names"], sp["action_names"] = tuple(sp["obs_names"]), tuple(sp["action_names"])
    net = ns["PFNet"](IINSpec(**sp))
    net.load_state_dict(blob["state_dict"])
    net.eval()
    space = net.spec.space()
    held = _Held(args.held, space)
    est = pd.read_parquet(args.report / "estimates.parquet")
    t1 = est[(est.experiment == "table1") & (est.noise == 0)]
    print(f"{args.pilot} (epoch {blob['extra'].get('epoch')}) vs IRC of {args.report}, Table 1 windows")
    for ln in sorted(int(v) for v in t1[t1.method == "IRC"].l.unique()):
        x, mask, dec, traj = held.windows(args.n, ln, args.seed, 0.0, "table1")
        with torch.inference_mode():
            kw = {"decision": torch.from_numpy(dec)} if os.environ.get("PF_DEC") else {}
            m, _, _ = net(torch.from_numpy(x), **kw)
            mh = readout(m, torch.from_numpy(mask), net.spec.readout).numpy()
        acc = space.accuracy(held.ts.mu[traj], mh)
        irc = t1[(t1.method == "IRC") & (t1.l == ln)].sort_values("window")
        assert (held.ts.traj_id[traj] == irc.traj_id.to_numpy()).all(), "not the report's windows"
        lstm = t1[(t1.method == "Proposed (LSTM)") & (t1.l == ln)].sort_values("window")
        d = acc - irc.accuracy.to_numpy()
        print(f"l = {ln:3d}: pilot {acc.mean():.4f}  IRC {irc.accuracy.mean():.4f}  "
              f"report's LSTM {lstm.accuracy.mean():.4f}  pilot − IRC {d.mean():+.4f} ± "
              f"{d.std() / np.sqrt(len(d)):.4f}")


if __name__ == "__main__":
    main()
