"""Ship a trained IIN with its model card: ``python -m charsim.iin.card RUN DEST 'COMMAND'``.

Copies ``RUN/iin.pt`` to ``DEST/iin.pt`` and writes ``DEST/card.json`` / ``DEST/card.md``
from what the run recorded (``train.yaml``, ``training.json``) and what ``charsim eval iin
--out RUN/eval.json`` measured on a held-out dataset. Every number comes from those files.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import yaml

from charsim import __version__
from charsim.errors import ModelError
from charsim.io import atomic_path, write_json, write_text
from charsim.cards import cpu_name, num, ship_main


def build_card(run: Path, command: str) -> dict[str, Any]:
    files = {n: run / n for n in ("train.yaml", "training.json", "eval.json", "iin.pt")}
    for name, p in files.items():
        if not p.is_file():
            raise ModelError(f"cannot write an IIN model card: '{p}' is missing ({name})")
    train = yaml.safe_load(files["train.yaml"].read_text())
    summary = json.loads(files["training.json"].read_text())
    ev = json.loads(files["eval.json"].read_text())
    data_meta: dict[str, Any] = {}
    side = Path(str(train["data"]) + ".json")
    if side.is_file():
        d = json.loads(side.read_text())
        data_meta = {k: d.get(k) for k in ("seed", "episodes", "densities", "mode", "controller",
                                            "episode_s")}
        data_meta.update({k: d.get("summary", {}).get(k) for k in ("trajectories", "rows")})
    return {
        "model": f"IIN ({train['arch']}), charsim {__version__}",
        "command": command,
        "train_config": {k: v for k, v in train.items() if k != "data"},
        "data": train["data"],
        "data_meta": data_meta,
        "seed": train["seed"],
        "wall_time_min": round(summary["wall_time_s"] / 60.0, 1),
        "epochs_run": summary["epochs_run"],
        "best_epoch": summary["best_epoch"],
        "stopped": summary["stopped"],
        "trajectories": summary["trajectories"],
        "val_accuracy": summary["val_accuracy"],
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch_threads": summary.get("torch_threads"),
        "held_out": ev,
    }


def card_markdown(card: dict[str, Any]) -> str:
    ev = card["held_out"]
    rows = "\n".join(
        f"| {r['l']} | {r['accuracy_mean']:.4f} ± {3 * r['accuracy_std']:.4f} | {r['prior_accuracy_mean']:.4f} "
        f"| {num(r['mse_ratio'], '.3f')} | {', '.join(num(v, '.2f') for v in r['r2'])} "
        f"| {num(r['sigma_mae'], '.3f')} ({num(r['sigma_mae_prior'], '.3f')}) |" for r in ev["by_length"])
    robust = "\n".join(f"| {r['noise']:g} | {r['accuracy_mean']:.4f} ± {3 * r['accuracy_std']:.4f} |"
                       for r in ev["robustness"])
    bar = "\n".join(f"- {'met' if v else '**not met**'}: `{k}`"
                    + (" (informative, not part of the bar)" if k == "c1_best_r2" else "")
                    for k, v in ev["bar"].items())
    dm = card["data_meta"]
    return f"""# Model card: shipped IIN ({card['train_config']['arch']})

- Model: {card['model']}
- Command: `{card['command']}`
- Training config: `{card['train_config']}`
- Training data: `{card['data']}` (seed {dm.get('seed')}, {dm.get('episodes')} episodes,
  densities {dm.get('densities')} veh/h per entry, mode {dm.get('mode')}, controller
  {dm.get('controller')}); trajectories train/val {card['trajectories']}
- Seed: {card['seed']}; wall time: {card['wall_time_min']} min on {card['cpu']} ({card['cpu_count']} cores,
  torch threads {card['torch_threads']}); {card['epochs_run']} epochs ({card['stopped']}), best epoch
  {card['best_epoch']}, validation accuracy {card['val_accuracy']:.4f}

## Held-out evaluation

{ev['trajectories']} trajectories of a dataset generated with a seed not used in training;
{ev['inferences_per_cell']} inferences (random windows of l steps) per cell, sigma_test = 0.

| l | accuracy (mean ± 3 std) | prior-mean guess | MSE / prior MSE | R² c1, c2, c3 | ĉ_sigma MAE (prior) |
|---|---|---|---|---|---|
{rows}

Robustness (l = {ev['robustness_length']}):

| sigma_test | accuracy (mean ± 3 std) |
|---|---|
{robust}

{bar}

Bar met: {'yes' if ev['bar_met'] else 'no'}. Reproduce with `make models`.
"""


def ship(run: str | Path, dest: str | Path, command: str) -> Path:
    run, dest = Path(run), Path(dest)
    card = build_card(run, command)
    dest.mkdir(parents=True, exist_ok=True)
    with atomic_path(dest / "iin.pt", suffix=".pt") as tmp:
        shutil.copyfile(run / "iin.pt", tmp)
    write_json(dest / "card.json", card)
    write_text(dest / "card.md", card_markdown(card))
    return dest / "iin.pt"


if __name__ == "__main__":  # pragma: no cover - exercised by `make models`
    ship_main(ship, "charsim.iin.card")
