"""``charsim run``: one scenario session with a live progress bar and a summary table."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from charsim.cli.common import console, errors_to_exit


def resolve_config(config: str | None):  # noqa: ANN201
    """Load a scenario from a YAML path or a shipped example name (``default``, ``dense``...)."""
    from charsim.config import ScenarioConfig, example_scenarios, load_config
    from charsim.errors import ConfigError

    examples = example_scenarios()
    if config is None:
        return load_config(examples["default"]) if "default" in examples else ScenarioConfig()
    p = Path(config)
    if p.exists() or p.suffix in (".yaml", ".yml"):
        return load_config(p)
    if config in examples:
        return load_config(examples[config])
    raise ConfigError(
        f"config '{config}' is neither a file nor a shipped scenario; "
        f"shipped: {', '.join(sorted(examples))}"
    )


def _controller_names() -> list[str]:
    from charsim.controllers import CONTROLLERS

    return CONTROLLERS.names()


def register(app: typer.Typer) -> None:
    @app.command("run")
    @errors_to_exit
    def run(
        config: str | None = typer.Option(
            None, "--config", "-c",
            help="Scenario YAML file, or the name of a shipped scenario (default, dense, traci).",
        ),
        net: Path | None = typer.Option(None, "--net", help="SUMO network (.net.xml) [default: shipped roundabout]."),
        density: float | None = typer.Option(None, "--density", help="Arrivals per entry [veh/h per entry], >= 0."),
        total_density: float | None = typer.Option(None, "--total-density", help="Arrivals over all entries [veh/h]; overrides --density."),
        controlled_share: float | None = typer.Option(None, "--controlled-share", help="Share of inserted vehicles that are RL-controlled [0..1]."),
        steps: int | None = typer.Option(None, "--steps", help="Simulation steps to run [steps], >= 1."),
        seed: int | None = typer.Option(None, "--seed", help="Root seed (numpy, SUMO, torch)."),
        step_length: float | None = typer.Option(None, "--step-length", help="Simulation step [s], in (0, 1]."),
        backend: str | None = typer.Option(None, "--backend", help="libsumo (in-process) or traci (socket)."),
        gui: bool | None = typer.Option(None, "--gui/--no-gui", help="Open sumo-gui (needs --backend traci and a display)."),
        controller: str | None = typer.Option(None, "--controller", help=f"Who drives the controlled vehicles: {', '.join(_controller_names())}."),
        out: Path | None = typer.Option(None, "--out", "-o", help="Run directory [default: runs/<timestamp>]; must not exist or be empty."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out directory (only once the new run is complete)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, only the summary."),
    ) -> None:
        """Run a scenario: controlled vehicles among SUMO traffic, recorded per step.

        Writes OUT/config.yaml (resolved config), OUT/steps.parquet (one row per
        controlled vehicle and step), OUT/vehicles.parquet and OUT/summary.json.
        """
        from charsim.config import override
        from charsim.controllers import CONTROLLERS
        from charsim.io import check_out_dir
        from charsim.session import Session

        cfg = resolve_config(config)
        cfg = override(
            cfg,
            net=str(net) if net is not None else None,
            **{
                "demand.density": density,
                "demand.total_density": total_density,
                "demand.controlled_share": controlled_share,
                "sim.steps": steps,
                "sim.seed": seed,
                "sim.step_length": step_length,
                "sim.backend": backend,
                "sim.gui": gui,
                "control.controller": controller,
            },
        )
        CONTROLLERS.get(cfg.control.controller)  # fail before SUMO starts
        out_dir = out or Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
        check_out_dir(out_dir, overwrite)  # fail before the run, not after it
        session = Session(cfg)
        with session:
            progress = Progress(
                TextColumn("[bold]run[/]"), BarColumn(), TextColumn("{task.completed}/{task.total} steps"),
                TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                console=console, disable=quiet, transient=False,
            )
            with progress:
                task = progress.add_task("run", total=session.total_steps, info="")
                for st in session.steps():
                    if st.index % 10 == 0:
                        c = session.world.counts
                        progress.update(task, info=f"veh {session.world.vehicle_count():3d}  "
                                        f"ctrl {len(st.observation):3d}  coll {c.collisions}")
                    progress.advance(task)
            session.save(out_dir, overwrite=overwrite)
        _print_summary(session.summary(), out_dir)

    _ = run


def _print_summary(s: dict, out_dir: Path) -> None:
    t = Table(title=f"charsim run — {s['scenario']} (seed {s['seed']}, {s['controller']})")
    t.add_column("")
    t.add_column("all", justify="right")
    t.add_column("controlled", justify="right")
    t.add_row("inserted", str(s["inserted"]), str(s["inserted_controlled"]))
    t.add_row("arrived", str(s["arrived"]), str(s["arrived_controlled"]))
    t.add_row("collisions", str(s["collisions"]), str(s["collisions_controlled"]))
    t.add_row("teleports", str(s["teleports"]), str(s["teleports_controlled"]))
    ms = s["mean_speed_controlled_mps"]
    t.add_row("mean speed [m/s]", "", f"{ms:.2f}" if ms is not None else "-")
    console.print(t)
    console.print(f"simulated {s['sim_time_s']:.1f} s in {s['wall_time_s']:.1f} s wall; "
                  f"results in [bold]{out_dir}[/]")
