"""``charsim train ...``: train the universal policy (and, later, the IIN)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from charsim.cli.common import console, errors_to_exit, fail, interrupt_code, on_interrupt
from charsim.io import not_there

app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, add_completion=False,
                  help="Train models: the universal policy and the IIN.")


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
        # the run goes on as its train.yaml says, in its own directory: --steps only
        given = [name for name, v in (("--config", config), ("--slots", slots), ("--seed", seed),
                                      ("--checkpoint-every", checkpoint_every), ("--out", out))
                 if v is not None]
        if given:
            raise fail(f"--resume continues the run in '{run_dir}' as its train.yaml says: "
                       f"{', '.join(given)} cannot be combined with it (only --steps can)")
        if not run_dir.is_dir():
            what = "is a file" if run_dir.exists() else "does not exist"
            raise fail(f"cannot resume: '{run_dir}' {what} (give the --out directory of a "
                       "training run)")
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
    tasks: list = []
    on_interrupt(f"nothing was written to '{run_dir}' yet" if resume is None
                 else f"'{run_dir}' is unchanged")

    def report(d: dict) -> None:
        if not tasks:  # the bar starts once every input is checked and SAC is running
            progress.start()
            tasks.append(progress.add_task("train", total=total, ret="-", out=""))
        o = d["outcomes"]
        fin = sum(o.values()) or 1
        progress.update(tasks[0], completed=d["steps"],
                        ret=f"{d['return']:.2f}" if d["return"] is not None else "-",
                        out=f"arrived {o.get('arrived', 0) / fin:.0%} collided {o.get('collision', 0) / fin:.0%}")

    try:
        summary = train_policy(tcfg, run_dir, resume=resume is not None, report=report,
                               steps=steps)
    finally:
        if tasks:
            progress.stop()
    if summary["interrupted"]:
        console.print(f"interrupted at {summary['steps']:,} transitions; checkpoint saved. "
                      f"Continue with: charsim train policy --resume {escape(str(run_dir))}")
        raise typer.Exit(code=interrupt_code())
    console.print(f"trained {summary['steps']:,} transitions in {summary['wall_time_s'] / 60:.1f} min; "
                  f"model: [bold]{escape(str(run_dir / 'policy.zip'))}[/]")


@app.command("iin")
@errors_to_exit
def iin(
    data: Path = typer.Option(..., "--data", "-d", help="Training dataset (.parquet from 'charsim data generate')."),
    config: Path | None = typer.Option(None, "--config", "-c", help="IIN training YAML (IINTrainConfig fields); options below override it."),
    arch: str | None = typer.Option(None, "--arch", help="Network: lstm (many-to-many) or ff (one pair at a time) [default: lstm]."),
    noise: float | None = typer.Option(None, "--noise", help="sigma_train: observer noise injected while training [normalised units], >= 0 [default: 0]."),
    length: int | None = typer.Option(None, "--length", "-l", help="Training window l_train [steps], >= 1; past the longest trajectory: whole trajectories [default: 200 lstm, 1 ff]."),
    loss: str | None = typer.Option(None, "--loss", help="ce (cross-entropy, default), kl, or mse."),
    hidden: int | None = typer.Option(None, "--hidden", help="LSTM state / layer width [units] [default: 64]."),
    readout: str | None = typer.Option(None, "--readout", help="Estimate after t steps: mean (running average of the per-step outputs, paper Alg. 3) or last (the latest output; lstm only) [default: mean]."),
    epochs: int | None = typer.Option(None, "--epochs", help="Maximum epochs, >= 1 [default: 30]."),
    max_minutes: float | None = typer.Option(None, "--max-minutes", help="Stop after this wall time [min] (best epoch kept)."),
    seed: int | None = typer.Option(None, "--seed", help="Root seed (split, windows, noise, weights) [default: 0]."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Model directory (new or empty) [default: runs/train-iin]."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Allow writing into an existing non-empty --out."),
) -> None:
    """Train an Instant Inference Network (paper Algorithm 2) on a trajectory dataset.

    Windows of --length steps with noise --noise; per-step outputs averaged over the
    window (or the last one, --readout last); loss between the true and inferred
    character distributions. Split by
    trajectory, early stopping. Writes OUT/iin.pt (best epoch), OUT/train.yaml and
    OUT/training.json. Ctrl-C keeps the best epoch so far and exits (code 130).
    """
    from charsim.iin.train import load_iin_train_config, train_iin

    cfg = load_iin_train_config(config, arch=arch, noise=noise, length=length, loss=loss,
                                hidden=hidden, readout=readout, epochs=epochs, max_minutes=max_minutes, seed=seed)
    why = not_there(data)
    if why:
        raise fail(f"dataset '{data}' {why}; make one with 'charsim data generate'")
    run_dir = out or Path("runs") / "train-iin"
    total = cfg.epochs * cfg.batches_per_epoch
    progress = Progress(
        TextColumn("[bold]train iin[/]"), BarColumn(), TextColumn("{task.completed:,}/{task.total:,} batches"),
        TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(), console=console,
    )
    tasks: list = []
    state = {"val": "-"}
    on_interrupt(f"nothing was written to '{run_dir}' (interrupted before training started)")

    def report(d: dict) -> None:
        if not tasks:  # the bar starts with the first batch: an input error prints one line only
            progress.start()
            tasks.append(progress.add_task("iin", total=total, info=""))
        if "val_loss" in d:
            b = d["best"]
            state["val"] = (f"val loss {d['val_loss']:.4f} acc {d['val_accuracy']:.4f} "
                            f"(best epoch {b['epoch']})")
            return
        progress.update(tasks[0], completed=d["epoch"] * cfg.batches_per_epoch + d["batch"] + 1,
                        info=f"epoch {d['epoch']} loss {d['loss']:.4f}  {state['val']}")

    try:
        summary = train_iin(data, cfg, run_dir, report=report, overwrite=overwrite)
    finally:
        if tasks:
            progress.stop()
    if summary["interrupted"]:
        kept = ("best epoch kept" if summary["epochs_run"] else
                "no epoch had finished: the current weights kept")
        console.print(f"interrupted after {summary['epochs_run']} epochs; {kept} in "
                      f"{escape(str(run_dir / 'iin.pt'))}")
        raise typer.Exit(code=interrupt_code())
    acc = summary["val_accuracy"]
    why = {"epochs": "the last epoch", "max_minutes": "the --max-minutes limit",
           "early stopping": "early stopping"}.get(summary["stopped"], summary["stopped"])
    console.print(f"trained {summary['epochs_run']} epoch{'s' * (summary['epochs_run'] != 1)} "
                  f"(stopped by {why}) in "
                  f"{summary['wall_time_s'] / 60:.1f} min; validation accuracy "
                  f"{acc:.4f} (prior guess {summary['val_prior_accuracy']:.4f}); "
                  f"model: [bold]{escape(str(run_dir / 'iin.pt'))}[/]")
