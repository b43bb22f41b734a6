"""``charsim eval ...``: measure the policy against its bar."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from charsim.cli.common import console, errors_to_exit

app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, add_completion=False,
                  help="Evaluate models against their measured bars.")


@app.command("policy")
@errors_to_exit
def policy(
    model: Path | None = typer.Option(None, "--model", help="policy.zip [default: the shipped policy]."),
    config: str | None = typer.Option(None, "--config", "-c", help="Scenario YAML or shipped name [default: the policy's training scenario]."),
    density: float | None = typer.Option(None, "--density", help="Arrivals per entry [veh/h per entry] [default: 400]."),
    seeds: str = typer.Option("1001,1002,1003,1004,1005,1006,1007,1008", "--seeds", help="Comma list of simulation seeds (not used in training)."),
    controlled_share: float = typer.Option(0.5, "--controlled-share", help="Share of inserted vehicles driven by the policy [0..1]."),
    steps: int = typer.Option(3000, "--steps", help="Simulation steps per seed [steps]."),
    min_steps: int = typer.Option(200, "--min-steps", help="Shortest trajectory in the correlations [steps]."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Write the report as JSON here."),
) -> None:
    """Spearman rho of character vs behaviour, universality (c vs random c'), success rate.

    Prints the measured bar of the universal-policy issue and whether it is met.
    """
    from charsim.cli.run import resolve_config
    from charsim.config import override
    from charsim.io import write_json
    from charsim.policy.controller import PolicyController
    from charsim.policy.evaluate import evaluate_policy
    from charsim.policy.train import default_training_scenario

    cfg = resolve_config(config) if config else default_training_scenario()
    cfg = override(cfg, **{"demand.density": density if density is not None else 400.0,
                           "demand.controlled_share": controlled_share,
                           "sim.steps": steps, "control.controller": "policy",
                           "control.model": str(model) if model else None})
    try:
        seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    except ValueError:
        raise ValueError(f"--seeds {seeds!r} is not a comma list of integers") from None
    ctrl = PolicyController(model)
    progress = Progress(TextColumn("[bold]{task.fields[stage]}[/]"), BarColumn(),
                        TextColumn("{task.completed}/{task.total} simulations"), TimeElapsedColumn(),
                        TimeRemainingColumn(), console=console)
    with progress:
        task = progress.add_task("eval", total=3 * len(seed_list), stage="eval")
        rep = evaluate_policy(cfg, ctrl, seed_list, min_steps=min_steps,
                              progress=lambda st, k, n: progress.update(task, completed=k, stage=st))
    t = Table(title=f"universal policy — density {rep['density']:g} veh/h per entry")
    t.add_column("measure")
    t.add_column("value", justify="right")
    t.add_column("bar")
    b = rep["bar"]
    t.add_row("trajectories (>= min steps)", str(rep["trajectories"]), _ok(b["trajectories>=200"]) + " >= 200")
    t.add_row("rho(c1, mean speed)", f"{rep['rho_c1_speed']:.3f}", _ok(b["rho_c1_speed>=0.5"]) + " >= 0.5")
    t.add_row("rho(c2, mean time gap)", f"{rep['rho_c2_time_gap']:.3f}", _ok(b["rho_c2_time_gap>=0.3"]) + " >= 0.3")
    t.add_row("rho(c3, accel std)", f"{rep['rho_c3_accel_std']:.3f}", _ok(b["rho_c3_accel_std<=-0.3"]) + " <= -0.3")
    lo, hi = rep["universality_ci95"]
    t.add_row("return gain c vs c' (pairs)", f"{rep['universality_mean_gain']:.3f} [{lo:.3f}, {hi:.3f}] ({rep['universality_pairs']})",
              _ok(b["universal_ci_above_0"]) + " CI > 0")
    t.add_row("success (arrived, no crash)", f"{rep['success_rate_controlled']:.3f}", _ok(b["success>=0.95"]) + " >= 0.95")
    t.add_row("collision rate: policy / SUMO", f"{rep['collision_rate_controlled']:.3f} / {rep['collision_rate_background']:.3f}", "")
    console.print(t)
    console.print("bar met" if rep["bar_met"] else "bar NOT met")
    if out is not None:
        write_json(out, rep)
    else:
        console.print_json(json.dumps(rep))


def _ok(flag: bool) -> str:
    return "ok" if flag else "NO"
