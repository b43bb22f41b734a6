"""Ship a trained policy with its model card: ``python -m charsim.policy.card RUN DEST``.

Copies the run's policy to ``DEST/policy.zip`` — ``RUN/policy_selected.zip`` when
``charsim eval checkpoints RUN`` chose a checkpoint (``RUN/selection.json``), else
``RUN/policy.zip`` — and writes ``DEST/policy.card.json`` and ``DEST/policy.card.md`` from
what the run recorded (``train.yaml``, ``training.json``, ``selection.json``) and what
``charsim eval policy --model <that file> --out RUN/eval.json`` measured on held-out seeds
(the card refuses an eval.json of another file). Nothing is typed in by hand: every number
comes from those files.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import yaml

from charsim import __version__
from charsim.errors import ModelError
from charsim.cards import cpu_name, num, ship_main
from charsim.io import atomic_path, write_json, write_text


def shipped_file(run: Path) -> Path:
    """The policy a run ships: the selected checkpoint if there was a selection."""
    return run / ("policy_selected.zip" if (run / "selection.json").is_file() else "policy.zip")


def build_card(run: Path, command: str) -> dict[str, Any]:
    """The model card of training run ``run`` (needs train.yaml, training.json, eval.json)."""
    policy = shipped_file(run)
    files = {name: run / name for name in ("train.yaml", "training.json", "eval.json")}
    files[policy.name] = policy
    for name, p in files.items():
        if not p.is_file():
            raise ModelError(f"cannot write a model card: '{p}' is missing ({name})")
    train = yaml.safe_load(files["train.yaml"].read_text())
    summary = json.loads(files["training.json"].read_text())
    ev = json.loads(files["eval.json"].read_text())
    evaluated = ev.get("model")
    if evaluated is None or Path(evaluated).resolve() != policy.resolve():
        raise ModelError(f"cannot write a model card: '{files['eval.json']}' measured {evaluated!r}, "
                         f"not the shipped '{policy}'; run charsim eval policy --model {policy}")
    sel = json.loads((run / "selection.json").read_text()) if (run / "selection.json").is_file() else None
    import hashlib
    import os
    from importlib import resources

    shipped_cfg = Path(str(resources.files("charsim.models") / "policy.train.yaml"))
    same = shipped_cfg.is_file() and yaml.safe_load(shipped_cfg.read_text()) == train
    return {
        "model": "universal policy (SB3 SAC), charsim " + __version__,
        "command": command,
        "config": "charsim/models/policy.train.yaml" if same else str(files["train.yaml"]),
        "config_sha256": hashlib.sha256(files["train.yaml"].read_bytes()).hexdigest(),
        "config_matches_shipped": bool(same),
        "seed": train["seed"],
        "transitions": summary["steps"],
        "wall_time_min": round(summary["wall_time_s"] / 60.0, 1),
        "selection": None if sel is None else {
            k: sel[k] for k in ("seeds", "rule", "chosen", "candidates", "wall_time_s", "workers")},
        "total_time_min": round((summary["wall_time_s"] + (sel["wall_time_s"] if sel else 0.0)) / 60.0, 1),
        "cpu": cpu_name(),
        "cpu_count": os.cpu_count(),
        "torch_threads": summary.get("torch_threads"),
        "training": {k: train[k] for k in ("steps", "slots", "densities", "sac")},
        "held_out": ev,
    }


def card_markdown(card: dict[str, Any]) -> str:
    ev = card["held_out"]
    b = ev["bar"]
    lo, hi = ev["universality_ci95"]

    def ok(k: str) -> str:
        return "met" if b[k] else "**not met**"

    return f"""# Model card: shipped universal policy

- Model: {card['model']}
- Command: `{card['command']}` (resolved config: `{card['config']}`, identical to the shipped
  training config: {'yes' if card['config_matches_shipped'] else 'no'})
- Seed: {card['seed']}; transitions: {card['transitions']:,}; wall time: {card['wall_time_min']} min
  on {card['cpu']} ({card['cpu_count']} cores, torch threads {card['torch_threads']})
- Training: {card['training']['slots']} vehicles at a time, densities {card['training']['densities']}
  veh/h per entry, SAC {card['training']['sac']}

{_selection_md(card)}## Held-out evaluation

Seeds {ev['seeds']} (never used in training), {ev['density']:g} veh/h per entry,
{ev['trajectories']} trajectories of >= {ev['min_steps']} steps.

| measure | value | bar | |
|---|---|---|---|
| Spearman rho(c_mu_1 speed weight, mean speed) | {num(ev['rho_c1_speed'], '.3f')} | >= 0.5 | {ok('rho_c1_speed>=0.5')} |
| Spearman rho(c_mu_2 safety weight, mean time gap while moving) | {num(ev['rho_c2_time_gap'], '.3f')} | >= 0.3 | {ok('rho_c2_time_gap>=0.3')} |
{_all_steps_row(ev)}| Spearman rho(c_mu_3 comfort weight, accel std) | {num(ev['rho_c3_accel_std'], '.3f')} | <= -0.3 | {ok('rho_c3_accel_std<=-0.3')} |
| return gain, conditioned on c vs random c' ({ev['universality_pairs']} pairs) | {num(ev['universality_mean_gain'], '.3f')} [95% CI {num(lo, '.3f')}, {num(hi, '.3f')}] | CI > 0 | {ok('universal_ci_above_0')} |
| controlled vehicles reaching their exit without crash/teleport | {num(ev['success_rate_controlled'], '.3f')} | >= 0.95 | {ok('success>=0.95')} |
| collision rate: policy / SUMO's own drivers | {num(ev['collision_rate_controlled'], '.3f')} / {num(ev['collision_rate_background'], '.3f')} | | |

Bar met: {'yes' if ev['bar_met'] else 'no'}. Reproduce with `make models`.
{_remeasured_md(card)}"""


REMEASURED_KEYS = (("rho_c1_speed", "rho c1 speed"), ("rho_c2_time_gap", "rho c2 time gap"),
                   ("rho_c2_time_gap_all", "rho c2, every step"),
                   ("rho_c3_accel_std", "rho c3 accel std"),
                   ("universality_mean_gain", "return gain c vs c'"),
                   ("success_rate_controlled", "success"),
                   ("collision_rate_controlled", "collision rate, policy"),
                   ("collision_rate_background", "collision rate, SUMO's drivers"))


def _remeasured_md(card: dict[str, Any]) -> str:
    """The held-out evaluation of the shipped file run again by a later charsim, beside
    the one made when it shipped (the simulator's code moves; the file does not)."""
    again = card.get("remeasured")
    if not again:
        return ""
    ev, ev2 = card["held_out"], again["held_out"]
    rows = "\n".join(f"| {label} | {num(ev.get(k), '.3f')} | {num(ev2.get(k), '.3f')} |"
                      for k, label in REMEASURED_KEYS if k in ev2)
    return f"""
## Held-out evaluation, measured again

The same file on the same seeds, measured by charsim {again['charsim']} on {again['date']}
(`{again['command']}`; {ev2['trajectories']} trajectories). The simulator's code has
changed since the card was written, so the traffic differs in detail. The bar is
{'met' if ev2['bar_met'] else '**not met**'} again.

| measure | when shipped | measured again |
|---|---|---|
{rows}
"""


def remeasure(eval_json: str | Path, dest: str | Path, command: str) -> Path:
    """Add ``charsim eval policy``'s measurement of the shipped ``dest/policy.zip`` (by
    today's charsim) to its card, beside the one made when it shipped."""
    import datetime

    dest = Path(dest)
    ev = json.loads(Path(eval_json).read_text())
    shipped = dest / "policy.zip"
    if ev.get("model") is None or Path(ev["model"]).resolve() != shipped.resolve():
        raise ModelError(f"'{eval_json}' measured {ev.get('model')!r}, not the shipped "
                         f"'{shipped}'; run charsim eval policy --model {shipped}")
    card = json.loads((dest / "policy.card.json").read_text())
    ref = card["held_out"]
    for k in ("seeds", "density", "min_steps"):
        if ev.get(k) != ref.get(k):
            raise ModelError(f"'{eval_json}' used {k}={ev.get(k)!r}, the card's evaluation "
                             f"{ref.get(k)!r}: measure it again with the card's settings")
    card["remeasured"] = {"charsim": __version__, "date": datetime.date.today().isoformat(),
                          "command": command, "held_out": ev}
    write_json(dest / "policy.card.json", card)
    write_text(dest / "policy.card.md", card_markdown(card))
    return dest / "policy.card.md"


def _all_steps_row(ev: dict[str, Any]) -> str:
    """The time-gap correlation over every step (stopped ones too), for comparison."""
    if "rho_c2_time_gap_all" not in ev:
        return ""
    return (f"| same, time gap over every step (stopped too, gap / 0.1 m/s) | "
            f"{num(ev['rho_c2_time_gap_all'], '.3f')} | (reported only) | |\n")


def _gain(r: dict[str, Any]) -> str:
    if r.get("universality_ci95") is None:
        return "— (not a finalist)"
    lo, hi = r["universality_ci95"]
    return f"{num(r['universality_mean_gain'], '.2f')} [{num(lo, '.2f')}, {num(hi, '.2f')}]"


def _selection_md(card: dict[str, Any]) -> str:
    sel = card.get("selection")
    if not sel:
        return ""
    rows = "\n".join(
        f"| {r['transitions']:,}{' (chosen)' if r['transitions'] == sel['chosen'] else ''} | "
        f"{num(r['rho_c1_speed'], '.3f')} | {num(r['rho_c2_time_gap'], '.3f')} | "
        f"{num(r['rho_c3_accel_std'], '.3f')} | "
        f"{_gain(r)} | "
        f"{num(r['success_rate_controlled'], '.3f')} | {num(r['score'], '+.3f')} |" for r in sel["candidates"])
    return f"""## Checkpoint selection

`charsim eval checkpoints` measured the checkpoints on validation seeds {sel['seeds']} (neither
training nor held-out seeds) in {sel['wall_time_s'] / 60:.1f} min ({sel['workers']} workers); rule: {sel['rule']}.
Training + selection: {card['total_time_min']} min.

| transitions | rho c1 speed | rho c2 time gap | rho c3 accel std | gain c vs c' [95% CI] | success | score |
|---|---|---|---|---|---|---|
{rows}

"""


def ship(run: str | Path, dest: str | Path, command: str) -> Path:
    """Copy the policy into ``dest`` with its card (atomically)."""
    run, dest = Path(run), Path(dest)
    card = build_card(run, command)
    with atomic_path(dest / "policy.zip", suffix=".zip") as tmp:
        shutil.copyfile(shipped_file(run), tmp)
    write_json(dest / "policy.card.json", card)
    write_text(dest / "policy.card.md", card_markdown(card))
    return dest / "policy.zip"


if __name__ == "__main__":  # pragma: no cover - exercised by `make models`
    import sys

    if sys.argv[1:2] == ["--remeasure"]:  # make models-policy-remeasure
        del sys.argv[1]
        ship_main(remeasure, "charsim.policy.card --remeasure")
    else:
        ship_main(ship, "charsim.policy.card")
