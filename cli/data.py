"""``charsim data``: trajectory datasets of controlled vehicles (paper Appendix D)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.markup import escape
from rich.table import Table

from charsim.cli.common import console, errors_to_exit

app = typer.Typer(no_args_is_help=True, rich_markup_mode=None,
                  help="Generate trajectory datasets of controlled vehicles.")


@app.callback()
def _data() -> None:
    """Generate trajectory datasets of controlled vehicles."""
    # A callback keeps ``generate`` a sub-command even while it is the only one.


def _controller_names() -> list[str]:
    from charsim.controllers import CONTROLLERS

    return CONTROLLERS.names()


def parse_densities(text: str | None) -> list[float] | None:
    """``"200,400"`` -> ``[200.0, 400.0]`` [veh/h per entry]; ``None`` stays ``None``."""
    from charsim.errors import ConfigError

    if text is None:
        return None
    out: list[float] = []
    for part in text.split(","):
        part = part.strip()
        try:
            out.append(float(part))
        except ValueError:
            raise ConfigError(
                f"--density entry {part!r} is not a number; give veh/h per entry, e.g. 200,400"
            ) from None
    return out


@app.command("generate")
@errors_to_exit
def generate(
    episodes: int = typer.Option(..., "--episodes", "-n", help="Episodes to simulate [episodes], >= 1."),
    seed: int = typer.Option(..., "--seed", help="Dataset root seed; episode k runs with a seed derived from (seed, k)."),
    out: Path = typer.Option(..., "--out", "-o", help="Dataset file [.parquet], written atomically with a sidecar <out>.json."),
    density: str | None = typer.Option(None, "--density", help="Arrival rate(s) [veh/h per entry], comma list cycled over the episodes, e.g. 200,400 [default: the scenario's]."),
    net: Path | None = typer.Option(None, "--net", help="SUMO network (.net.xml) [default: the scenario's]."),
    mode: str | None = typer.Option(None, "--mode", help="Character mode: expected or sampled [default: the scenario's]."),
    episode_s: float = typer.Option(180.0, "--episode-s", help="Simulated time per episode [s], > 0."),
    controller: str | None = typer.Option(None, "--controller", help=f"Who drives the controlled vehicles: {', '.join(_controller_names())} [default: the scenario's]."),
    workers: int = typer.Option(1, "--workers", "-j", help="Parallel simulation processes [processes], >= 1; the dataset does not depend on it."),
    config: str | None = typer.Option(None, "--config", "-c", help="Scenario YAML file, or the name of a shipped scenario (default, dense, traci)."),
    min_steps: int = typer.Option(1, "--min-steps", help="Drop trajectories shorter than this [steps], >= 1."),
    backend: str = typer.Option("local", "--backend", help="Where episodes run: local (processes on this machine) or ray (one Ray task per episode); the dataset does not depend on it."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster address (with --backend ray) [default: start a local instance with --workers CPUs]."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file (only once the new dataset is complete)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, only the summary."),
) -> None:
    """Simulate EPISODES episodes and write every controlled vehicle's trajectory.

    One row per controlled vehicle and recorded step: traj_id, episode, vehicle_id,
    step, time, density, mode, c_mu_*, c_sigma_*, c_*, obs_*, act_*, raw state,
    rewards and the vehicle's final outcome (schema: charsim.datasets).
    """
    from charsim import datasets
    from charsim.config import resolve_scenario

    cfg = resolve_scenario(config)
    densities = parse_densities(density)
    progress = Progress(
        TextColumn("[bold]episodes[/]"), BarColumn(), MofNCompleteColumn(),
        TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
        console=console, disable=quiet, transient=False,
    )
    tasks: list = []

    def report(done: int, total: int) -> None:
        # The bar starts with the first report, i.e. once every input has been validated,
        # so a bad option prints its one error line and nothing else.
        if not tasks:
            progress.start()
            tasks.append(progress.add_task("episodes", total=total))
        progress.update(tasks[0], completed=done, total=total)

    try:
        summary = datasets.generate(
            cfg, episodes=episodes, seed=seed, out=out, workers=workers, density=densities,
            mode=mode, net=str(net) if net is not None else None, episode_s=episode_s,
            controller=controller, min_steps=min_steps, progress=report, overwrite=overwrite,
            backend=backend, address=address,
        )
    finally:
        if tasks:
            progress.stop()
    _print_summary(summary)


def _print_summary(s) -> None:  # noqa: ANN001 - a charsim.datasets.DatasetSummary
    md = s.metadata
    t = Table(title=f"charsim dataset — {s.episodes} episodes (seed {md['seed']}, "
                    f"{md['controller']}, {md['mode']})")
    t.add_column("")
    t.add_column("value", justify="right")
    t.add_row("trajectories", str(s.trajectories))
    t.add_row(escape("rows [vehicle-steps]"), str(s.rows))
    t.add_row(escape("mean length [steps]"), f"{s.mean_length:.1f}")
    if s.dropped:
        t.add_row(f"dropped (< {md['min_steps']} steps)", str(s.dropped))
    for name, n in sorted(s.outcomes.items()):
        t.add_row(f"outcome {escape(name)}", str(n))
    console.print(t)
    console.print(f"generated in {s.wall_time_s:.1f} s wall; dataset [bold]{escape(str(s.path))}[/] "
                  f"(metadata {escape(s.sidecar.name)})", highlight=False)
