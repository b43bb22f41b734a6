"""``charsim attach``: join a SUMO someone else started, drive nothing, read every vehicle."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.live import Live
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from charsim.cli.common import (
    console,
    default_out_dir,
    end_live_line,
    errors_to_exit,
    interrupt_signal_name,
    interrupted,
    on_interrupt,
    record_to_free,
    warn,
)


def register(app: typer.Typer) -> None:
    @app.command("attach")
    @errors_to_exit
    def attach(
        port: int = typer.Option(..., "--port", help="TraCI port the other SUMO listens on (its --remote-port) [port]."),
        host: str = typer.Option("localhost", "--host", help="Host SUMO runs on."),
        order: int = typer.Option(1, "--order", help="charsim's TraCI client order (unique among the clients; SUMO serves them in increasing order each step)."),
        steps: int | None = typer.Option(None, "--steps", help="Leave after this many observation steps [steps of 0.1 s] [default: when SUMO ends or on Ctrl-C]."),
        net: Path | None = typer.Option(None, "--net", help="The network SUMO runs (.net.xml) [default: SUMO's own net-file option]."),
        client_timeout: float = typer.Option(60.0, "--client-timeout", help="Longest wait for SUMO to accept charsim (listening, all its clients there) [s]."),
        iin: Path | None = typer.Option(None, "--iin", help="IIN model directory or iin.pt [default: the shipped LSTM IIN]."),
        out: Path | None = typer.Option(None, "--out", "-o", help="Run directory [default: runs/attach-<timestamp>]; must not exist or be empty."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out directory (only once the new one is complete)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No live view, only the final lines."),
    ) -> None:
        """Join someone else's SUMO (sumo-gui, another co-simulation) as one more TraCI
        client: drive nothing, observe and infer every vehicle there every 0.1 s, publish
        the estimates as vehicle parameters charsim.c_mu.<j>, and write the run directory
        (config.yaml, steps.parquet, estimates.parquet, vehicles.parquet, tracks.parquet,
        summary.json, estimates.png)
        when leaving: at --steps, when SUMO has no vehicles left (running or pending) or
        closes the connection, or on Ctrl-C / SIGTERM. The other SUMO is never stopped.
        """
        from charsim.errors import ConfigError, SimulationLost
        from charsim.io import check_out_dir
        from charsim.pipeline import attach_session

        if steps is not None and steps < 1:
            raise ConfigError(f"steps={steps}; need >= 1 (or leave --steps out: run until SUMO ends)")
        if not 1 <= port <= 65535:
            raise ConfigError(f"port={port}; need 1..65535")
        if client_timeout <= 0:
            raise ConfigError(f"client-timeout={client_timeout:g}; need > 0 seconds")
        out_dir = out or default_out_dir("attach-")
        check_out_dir(out_dir, overwrite)  # fail before joining, not after
        on_interrupt(f"nothing was written to '{out_dir}'; SUMO on {host}:{port} was not touched")
        if not quiet:
            console.print(f"attach: joining SUMO on {host}:{port} as TraCI client order {order} "
                          f"(waiting up to {client_timeout:g} s)", highlight=False)
        session = attach_session(port, host=host, order=order, steps=steps,
                                 timeout_s=client_timeout, net=net,
                                 model=str(iin) if iin is not None else None)
        info = session.hooks["attach"].info  # type: ignore[attr-defined]
        if not quiet:
            console.print(f"attach: SUMO steps {info['sumo_step_length_s']:g} s, observing every "
                          f"{info['stride']} step(s) (0.1 s) on {escape(info['net'])}",
                          highlight=False)
        for w in session.warnings:  # e.g. a network without a roundabout, an IIN's other noise
            warn(w)
        ended = "steps"
        try:
            out_dir = record_to_free(session, out_dir, out is not None, overwrite)
            with session:  # leaves (never stops) the other SUMO on every way out
                try:
                    _loop(session, quiet)
                except SimulationLost:
                    ended = "sumo"  # SUMO ended the simulation (or died): leave, keep what was read
                except KeyboardInterrupt:
                    ended = interrupt_signal_name()
                if session.world.sumo_empty:
                    ended = "empty"
                session.leave()  # before writing: the other clients never wait for charsim's files
        except BaseException:
            session.abandon()
            raise
        info["ended"] = ended
        on_interrupt(f"interrupted while writing; what reached disk is in '{out_dir}.partial'")
        try:
            session.save(complete=True)  # attached: the run ends where SUMO or the user ends it
        except BaseException:
            session.abandon()
            raise
        s = session.summary()
        by = (s.get("inference") or {}).get("by_kind") or {}
        seen = ", ".join(f"{e['vehicles']} {k}" for k, e in by.items() if e["vehicles"])
        why = {"steps": f"after {s['steps']} steps", "sumo": "SUMO closed the connection",
               "empty": "SUMO has no vehicles left"}.get(ended, ended)
        done = (f"left SUMO on {host}:{port} ({why}) at t={session.world.time:.1f} s; inferred "
                f"{seen or 'no vehicle'}; results in {out_dir}")
        if ended in ("steps", "sumo", "empty"):
            console.print(done, highlight=False)
            return
        raise interrupted(done)

    _ = attach


def _loop(session, quiet: bool) -> None:  # noqa: ANN001
    """Step until the session is finished; a live view of the estimates unless ``quiet``."""
    if quiet:
        for _ in session.steps():
            pass
        return
    from charsim.cli.run import _view

    bounded = session.total_steps < 2**31 - 1
    progress = Progress(TextColumn("[bold]attach[/]"), *([BarColumn()] if bounded else []),
                        TextColumn("{task.completed} steps"), TextColumn("{task.fields[info]}"),
                        TimeElapsedColumn(), console=console, transient=False)
    task = progress.add_task("attach", total=session.total_steps if bounded else None, info="")
    try:
        with Live(_view(session, progress, True), console=console, refresh_per_second=4,
                  transient=False) as live:
            for st in session.steps():
                progress.advance(task)
                if st.index % 10 == 0:
                    n = len(st.watched.observation) if st.watched is not None else 0
                    progress.update(task, info=f"t {session.world.time:7.1f} s  observed {n:3d}")
                    live.update(_view(session, progress, True))
            live.update(_view(session, progress, True))
    finally:
        end_live_line()
