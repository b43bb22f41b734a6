"""Time per inference of every estimator: LSTM / feed-forward IIN vs IRC vs VI.

    python benchmarks/bench_estimators.py --data HELD_OUT.parquet [--model DIR] [--ff DIR]
        [--n 1000] [--irc-k 100] [--vi-k 100] [--json out.json]

For l = 1 (FF IIN, VI per point) and l = 10, 100, 200 (LSTM IIN, IRC, VI per trajectory),
times one batched ``estimate`` over ``n`` windows (seconds per inference = wall / n) and
the median of ``repeats`` single-window calls (B = 1, the paper's per-sample setting). The
IINs default to the shipped ones, else untrained nets of the default architecture (the
time does not depend on the weights). Goal (paper issue 5): the LSTM IIN >= 1000x faster
than IRC per inference; the ratio is measured in the same run, one torch thread.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from charsim.datasets import read_metadata
from charsim.estimators import IRC, VI, IINEstimator, PolicyLikelihood
from charsim.estimators.likelihood import decision_repeat, decision_rows
from charsim.iin.data import read_pairs
from charsim.iin.model import IINNet, IINSpec, load_iin, shipped_iin_path


def _net(model: str | None, arch: str) -> IINNet:
    path = Path(model) if model else shipped_iin_path(arch)  # type: ignore[arg-type]
    if path.exists():
        return load_iin(path)
    return IINNet(IINSpec(arch=arch)).eval()  # type: ignore[arg-type]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--model")
    ap.add_argument("--ff")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--irc-k", type=int, default=100)
    ap.add_argument("--vi-k", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ts = read_pairs(args.data)
    dec = decision_rows(ts.steps, ts.starts, decision_repeat(read_metadata(args.data)))
    lik = PolicyLikelihood(None, _net(args.model, "lstm").spec.space())
    ests = {"lstm": IINEstimator(_net(args.model, "lstm")), "ff": IINEstimator(_net(args.ff, "ff")),
            "irc": IRC(likelihood=lik, k=args.irc_k), "vi": VI(likelihood=lik, per="point", k=args.vi_k),
            "vi_traj": VI(likelihood=lik, per="trajectory", k=args.vi_k)}
    rng = np.random.default_rng(0)
    rows = []
    for ln, keys in ((1, ["ff", "vi"]), (10, ["lstm", "irc", "vi_traj"]), (100, ["lstm", "irc", "vi_traj"]),
                     (200, ["lstm", "irc", "vi_traj"])):
        idx, mask, _ = ts.sample_index(rng, args.n, ln, min_length=ln)
        x, d = ts.x[idx], dec[idx]
        for k in keys:
            e = ests[k]
            batched = e.estimate(x, mask, d).seconds_per_inference
            single = float(np.median([e.estimate(x[i:i + 1], mask[i:i + 1], d[i:i + 1]).wall_s
                                      for i in range(args.repeats)]))
            rows.append({"method": e.label, "l": ln, "s_per_inference": batched, "latency_s": single})
            print(f"{e.label:24s} l={ln:4d}  {batched:.3e} s/inference (batched n={args.n})  "
                  f"{single:.3e} s latency (B=1)", flush=True)
    by = {(r["method"], r["l"]): r for r in rows}
    ratios = {ln: {"batched": by[("IRC", ln)]["s_per_inference"] / by[("Proposed (LSTM)", ln)]["s_per_inference"],
                   "latency": by[("IRC", ln)]["latency_s"] / by[("Proposed (LSTM)", ln)]["latency_s"]}
              for ln in (10, 100, 200)}
    for ln, r in ratios.items():
        print(f"IRC / LSTM IIN at l={ln}: {r['batched']:.0f}x batched, {r['latency']:.0f}x latency")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "irc_over_lstm": ratios, "n": args.n,
                                               "irc_k": args.irc_k, "vi_k": args.vi_k}, indent=2))


if __name__ == "__main__":
    main()
