"""``charsim train ...``: train the universal policy (and, later, the IIN)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from charsim.cli.common import console, errors_to_exit, fail

app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, add_completion=False,
                  help="Train models: the universal policy.")


@app.command("policy")
@errors_to_exit
def policy(
    config: Path | None = typer.Option(None, "--config", "-c", help="Training YAML (TrainConfig fields: scenario, steps, slots, densities, seed, sac...)."),
    steps: int | None = typer.Option(None, "--steps", help="Transitions to collect, idle slots included [transitions], >= 1."),
    slots: int | None = typer.Option(None, "--slots", help="Controlled vehicles learning at a time [veh], 1..256."),
    seed: int | None = typer.Option(None, "--seed", help="Root seed (simulations, SAC, torch)."),
    checkpoint_every: int | None = typer.Option(None, "--checkpoint-every", help="Transitions between checkpoints [transitions]."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Run directory (new or empty) [default: runs/train-policy]."),
    resume: Path | None = typer.Option(None, "--resume", help="Continue the training run in this directory from its last checkpoint."),
) -> None:
    """Train the character-conditioned universal policy (SB3 SAC, paper Algorithm 1).

    Many controlled vehicles of one SUMO simulation share the policy; each simulation
    draws its density from the config's densities. Writes OUT/train.yaml, OUT/tb/
    (TensorBoard), OUT/checkpoints/ (for --resume), OUT/policy.zip and OUT/training.json.
    Ctrl-C saves a checkpoint and exits (code 130); --resume OUT continues.
    """
    from charsim.policy.train import load_train_config, train_policy

    if resume is not None:
        run_dir = resume
        if not (run_dir / "train.yaml").is_file():
            raise fail(f"cannot resume: '{run_dir}' has no train.yaml (not a training run directory)")
        tcfg = load_train_config(run_dir / "train.yaml", steps=steps)
    else:
        run_dir = out or Path("runs") / "train-policy"
        tcfg = load_train_config(config, steps=steps, slots=slots, seed=seed,
                                 checkpoint_every=checkpoint_every)
    total = tcfg.steps
    progress = Progress(
        TextColumn("[bold]train[/]"), BarColumn(), TextColumn("{task.completed:,}/{task.total:,}"),
        TextColumn("return {task.fields[ret]}  {task.fields[out]}"), TimeElapsedColumn(),
        TimeRemainingColumn(), console=console,
    )
    with progress:
        task = progress.add_task("train", total=total, ret="-", out="")

        def report(d: dict) -> None:
            o = d["outcomes"]
            fin = sum(o.values()) or 1
            progress.update(task, completed=d["steps"],
                            ret=f"{d['return']:.2f}" if d["return"] is not None else "-",
                            out=f"arrived {o.get('arrived', 0) / fin:.0%} collided {o.get('collision', 0) / fin:.0%}")

        summary = train_policy(tcfg, run_dir, resume=resume is not None, report=report,
                               steps=steps)
    if summary["interrupted"]:
        console.print(f"interrupted at {summary['steps']:,} transitions; checkpoint saved. "
                      f"Continue with: charsim train policy --resume {run_dir}")
        raise typer.Exit(code=130)
    console.print(f"trained {summary['steps']:,} transitions in {summary['wall_time_s'] / 60:.1f} min; "
                  f"model: [bold]{run_dir / 'policy.zip'}[/]")
