"""``charsim run``: one scenario session with a live progress bar and a summary table."""

from __future__ import annotations

import os
from pathlib import Path

import typer
from charsim.cli.common import (
    console,
    default_out_dir,
    end_live_line,
    errors_to_exit,
    interrupted,
    on_interrupt,
    record_to_free,
    warn,
)
from rich.console import Group
from rich.live import Live
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from charsim import schema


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
        density: float | None = typer.Option(None, "--density", help="Arrivals per entry [veh/h per entry], 0-20000."),
        total_density: float | None = typer.Option(None, "--total-density", help="Arrivals over all entries [veh/h], 0-200000; overrides --density."),
        controlled_share: float | None = typer.Option(None, "--controlled-share", help="Share of inserted vehicles that are RL-controlled [0..1]."),
        steps: int | None = typer.Option(None, "--steps", help="Simulation steps to run [steps], >= 1."),
        seed: int | None = typer.Option(None, "--seed", help="Root seed (numpy, SUMO, torch)."),
        step_length: float | None = typer.Option(None, "--step-length", help="Simulation step [s], in (0, 1]."),
        backend: str | None = typer.Option(None, "--backend", help="libsumo (in-process) or traci (socket)."),
        num_clients: int | None = typer.Option(None, "--num-clients", help="Co-simulation: TraCI clients SUMO runs in lockstep, charsim included [clients] (needs --backend traci and --port)."),
        port: int | None = typer.Option(None, "--port", help="TraCI port SUMO listens on [port] (--backend traci) [default: a free one]."),
        order: int | None = typer.Option(None, "--order", help="Co-simulation: charsim's TraCI client order; SUMO serves clients in increasing order each step [default: 1]."),
        client_timeout: float | None = typer.Option(None, "--client-timeout", help="Co-simulation: longest wait for the other clients to connect [s] [default: 60]."),
        gui: bool | None = typer.Option(None, "--gui/--no-gui", help="Open sumo-gui (needs --backend traci and a display)."),
        controller: str | None = typer.Option(None, "--controller", help=f"Who drives the controlled vehicles: {', '.join(_controller_names())}."),
        noise: float | None = typer.Option(None, "--noise", help="Observer noise on observations and actions [normalised units], >= 0."),
        inference: bool | None = typer.Option(None, "--inference/--no-inference", help="Run the observer and the online IIN on every vehicle observer.targets names (default all: SUMO's drivers too) [default: the scenario's]."),
        iin: Path | None = typer.Option(None, "--iin", help="IIN model directory or iin.pt [default: the shipped LSTM IIN]."),
        window: int | None = typer.Option(None, "--window", help="IIN running average over the last WINDOW steps [steps], for IINs with readout mean (the shipped LSTM reads its latest output: none) [default: all]."),
        out: Path | None = typer.Option(None, "--out", "-o", help="Run directory [default: runs/<timestamp>]; must not exist or be empty."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out directory (only once the new run is complete)."),
        record: bool = typer.Option(True, "--record/--no-record", help="Record every step (steps, estimates, vehicles tables); --no-record keeps and writes only config.yaml and summary.json (long runs, services)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar, only the summary."),
    ) -> None:
        """Run a scenario: controlled vehicles among SUMO traffic, recorded per step.

        Writes OUT/config.yaml (resolved config), OUT/steps.parquet (one row per
        controlled vehicle and step), OUT/tracks.parquet (every observed vehicle's pose),
        OUT/vehicles.parquet and OUT/summary.json, with inference OUT/estimates.parquet
        and OUT/estimates.png (with --no-record: config.yaml and summary.json only).
        """
        from charsim.config import override, resolve_scenario
        from charsim.controllers import CONTROLLERS
        from charsim.errors import ConfigError
        from charsim.io import check_out_dir
        from charsim.pipeline import build_session

        cfg = resolve_scenario(config)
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
                "sim.num_clients": num_clients,
                "sim.traci_port": port,
                "sim.order": order,
                "sim.client_timeout": client_timeout,
                "sim.gui": gui,
                "control.controller": controller,
                "observer.noise": noise,
                "inference.enabled": inference,
                "inference.model": str(iin) if iin is not None else None,
                "inference.window": window,
            },
        )
        CONTROLLERS.get(cfg.control.controller)  # fail before SUMO starts
        if cfg.sim.backend != "traci":  # options that would be ignored in-process
            given = [o for o, v in (("--port", port), ("--order", order)) if v is not None]
            if given:
                raise ConfigError(f"{' and '.join(given)} {'is' if len(given) == 1 else 'are'} "
                                  "for a TraCI socket: add --backend traci (this run uses "
                                  "libsumo, in-process)")
        if cfg.sim.gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise ConfigError("--gui opens sumo-gui, which needs a display, and DISPLAY is not "
                              "set: run on a desktop (or with X forwarding), or without --gui")
        out_dir = out or default_out_dir()
        check_out_dir(out_dir, overwrite)  # fail before the run, not after it
        if cfg.sim.num_clients > 1 and cfg.sim.traci_port is not None:
            from charsim.sim.backend import check_port_free

            check_port_free(cfg.sim.traci_port)  # refused before SUMO is announced as waiting
        on_interrupt(f"SUMO stopped; nothing was written to '{out_dir}'")  # while setting up
        session = build_session(cfg, record=record)
        sim = cfg.sim
        if sim.num_clients > 1:
            console.print(f"co-simulation: SUMO on port {sim.traci_port} waits up to "
                          f"{sim.client_timeout:g} s for {sim.num_clients - 1} other TraCI "
                          f"client(s); charsim is order {sim.order}", highlight=False)
        for w in session.warnings:  # no roundabout; characters or noise the models never met
            warn(w)
        live_view = session.hooks.get("inference") is not None
        try:
            # records stream into OUT.partial/ as the run goes; moved to OUT when complete
            out_dir = record_to_free(session, out_dir, out is not None, overwrite)
            with session:  # SUMO is stopped on every way out (a timeout, Ctrl-C, SIGTERM...)
                _loop(session, quiet, live_view)
                # done: leave SUMO (a co-simulation's lockstep) before writing anything, so
                # the other clients never wait for charsim's files
                session.leave()
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM (cli.common.interruptible)
            done = session.world.step_count  # what summary.json will say
            where = f"stopped at step {done} of {session.total_steps}; SUMO stopped"
            if done == 0:
                session.abandon()
                raise interrupted(f"{where}; nothing was written to '{out_dir}'") from None
            kept = session.save(complete=False)
            raise interrupted(f"{where}; what was recorded is in '{kept}' (summary.json: "
                              "complete false)") from None
        except BaseException:
            session.abandon()  # an error: keep the streamed parts, if any, marked incomplete
            raise
        try:
            session.save(complete=True)
        except BaseException:
            session.abandon()
            raise
        _print_summary(session.summary(), out_dir)
        if session.hooks.get("inference") is not None:
            _print_accuracy(session, quiet)

    _ = run


def _loop(session, quiet: bool, live_view: bool) -> None:  # noqa: ANN001
    progress = Progress(
        TextColumn("[bold]run[/]"), BarColumn(), TextColumn("{task.completed}/{task.total} steps"),
        TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
        console=console, disable=quiet, transient=False,
    )
    task = progress.add_task("run", total=session.total_steps, info="")
    if quiet:
        for _ in session.steps():
            pass
        return
    try:
        with Live(_view(session, progress, live_view), console=console,
                  refresh_per_second=4, transient=False) as live:
            for st in session.steps():
                progress.advance(task)
                if st.index % 10 == 0:
                    c = session.world.counts
                    progress.update(task, info=f"veh {session.world.vehicle_count():3d}  "
                                    f"ctrl {len(st.observation):3d}  coll {c.collisions}")
                    live.update(_view(session, progress, live_view))
            live.update(_view(session, progress, live_view))
    finally:
        end_live_line()


def _print_summary(s: dict, out_dir: Path) -> None:
    t = Table(title=f"charsim run — {escape(str(s['scenario']))} (seed {s['seed']}, {s['controller']})")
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
                  f"results in [bold]{escape(str(out_dir))}[/]")


LIVE_ROWS = 12
_KIND_LABEL = {"controlled": "ctrl", "background": "bg", "external": "ext"}  # narrow table column


def _vehicle_table(session, title: str, rows: int = LIVE_ROWS, final: bool = False) -> Table:  # noqa: ANN001
    """True vs inferred character of the observed vehicles, with their kind (live or at the
    end); only controlled vehicles have a true character (and an accuracy)."""
    live = session.hooks["inference"]
    w = session.world
    n = w.space.n
    t = Table(title=title, title_justify="left",
              caption="kind: ctrl = charsim's, bg = SUMO background, ext = another client's",
              caption_justify="left")
    t.add_column("vehicle", no_wrap=True)
    t.add_column("kind", no_wrap=True)
    t.add_column("steps", justify="right")
    for j in range(n):
        t.add_column(f"c{j + 1}", justify="right")
        t.add_column(f"ĉ{j + 1}", justify="right")
    t.add_column("acc", justify="right")
    t.add_column("prior", justify="right")
    est = live.final_frame(finished=final)  # live view: no re-read of left vehicles
    if est.empty:
        return t
    if not final:
        est = est[est.vehicle_id.isin(set(live.online.active))]
    acc = live.accuracy_frame(w, finished=final)
    if not acc.empty:
        est = est.merge(acc[["vehicle_id", *schema.mu_cols(n), "accuracy", "prior_accuracy"]],
                        on="vehicle_id", how="left")
    est = est.sort_values("steps", ascending=False, kind="stable").head(rows)

    def num(x: object, fmt: str) -> str:
        return "–" if x is None or x != x else format(x, fmt)  # NaN: no true character

    for r in est.to_dict("records"):
        cells = [str(r["vehicle_id"]), _KIND_LABEL.get(r["kind"], str(r["kind"])), str(r["steps"])]
        for c, ch in zip(schema.mu_cols(n), schema.mu_hat_cols(n)):
            cells += [num(r.get(c), ".2f"), f"{r[ch]:.2f}"]
        cells += [num(r.get("accuracy"), ".3f"), num(r.get("prior_accuracy"), ".3f")]
        t.add_row(*cells)
    return t


def _view(session, progress: Progress, with_table: bool):  # noqa: ANN001, ANN202
    if not with_table:
        return progress
    return Group(_vehicle_table(session, "observed vehicles now: true c_mu (c) vs IIN estimate (ĉ)"), progress)


def _print_accuracy(session, quiet: bool) -> None:  # noqa: ANN001
    s = session.summary()["inference"]
    if not quiet:
        console.print(_vehicle_table(session, "final estimates (longest observed first)", rows=15,
                                     final=True))
    if not s or not s.get("vehicles"):
        console.print("inference: no vehicle was observed long enough to score")
        return
    console.print(
        f"inference accuracy 1 - ||c_mu - ĉ_mu||²/N over {s['vehicles']} controlled vehicles seen >= "
        f"{s['min_steps']} steps: [bold]{s['accuracy_mean']:.4f}[/] ± {s['accuracy_std']:.4f} "
        f"(prior-mean guess {s['prior_accuracy_mean']:.4f}; noise {s['noise']:g})")
    by = s.get("by_kind") or {}
    if by:
        console.print("inferred: " + ", ".join(f"{e['vehicles']} {k}" for k, e in by.items()))
