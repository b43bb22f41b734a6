"""``charsim export`` and ``charsim replay``: recorded trajectories in the INTERACTION layout."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape

from charsim.cli.common import console, errors_to_exit, on_interrupt

FORMATS = ("interaction",)


def register(app: typer.Typer) -> None:
    @app.command("export")
    @errors_to_exit
    def export(
        run_dir: Path = typer.Argument(..., help="Run directory (charsim run / attach / replay --out)."),
        format: str = typer.Option(..., "--format", help=f"Output layout: {', '.join(FORMATS)}."),  # noqa: A002
        out: Path | None = typer.Option(None, "--out", "-o", help="CSV file [default: RUN_DIR/tracks_interaction.csv]."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out file."),
    ) -> None:
        """Write a run's observed vehicles (every kind, every step) as tracks in the
        INTERACTION dataset's CSV layout: track_id, frame_id, timestamp_ms, agent_type, x, y,
        vx, vy, psi_rad, length, width (vehicle centre, heading 0 = east, counter-clockwise).
        """
        from charsim.errors import ConfigError
        from charsim.interaction import export_run, write_csv
        from charsim.io import check_out_file

        if format not in FORMATS:
            raise ConfigError(f"format {format!r} is not known; valid: {', '.join(FORMATS)}")
        target = out if out is not None else run_dir / "tracks_interaction.csv"
        check_out_file(target, overwrite, suffix=".csv")
        df = export_run(run_dir)
        write_csv(df, target, overwrite=overwrite)
        console.print(f"{df.track_id.nunique()} tracks, {len(df):,} rows, frames "
                      f"{df.frame_id.min() if len(df) else 0}..{df.frame_id.max() if len(df) else 0}"
                      f" -> [bold]{escape(str(target))}[/]")

    @app.command("replay")
    @errors_to_exit
    def replay(
        tracks: Path = typer.Option(..., "--tracks", help="Tracks in the INTERACTION CSV layout (0.1 s frames)."),
        net: Path = typer.Option(..., "--net", help="The SUMO network (.net.xml) the tracks were recorded on."),
        iin: Path | None = typer.Option(None, "--iin", help="IIN model directory or iin.pt [default: the shipped LSTM IIN]."),
        out: Path = typer.Option(Path("runs/replay"), "--out", "-o", help="Run directory; must not exist or be empty."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out directory (only once the new one is complete)."),
    ) -> None:
        """Replay recorded tracks in SUMO (moveToXY onto the network's lanes every frame) and
        infer each track's character with the online IIN: OUT/estimates.parquet,
        vehicles.parquet, tracks.parquet, summary.json and estimates.png. Tracks are
        vehicles track_<track_id> of kind external.
        """
        from charsim import schema
        from charsim.interaction import read_tracks
        from charsim.io import check_out_dir
        from charsim.replay import replay as run_replay

        check_out_dir(out, overwrite)
        df = read_tracks(tracks)
        on_interrupt(f"SUMO stopped; nothing was written to '{out}'")
        run_replay(df, net, out, overwrite=overwrite, model=str(iin) if iin is not None else None)
        import pandas as pd

        veh = pd.read_parquet(out / "vehicles.parquet")
        first = schema.mu_hat_cols()[0]
        inferred = int(veh[first].notna().sum()) if first in veh else 0
        console.print(f"replayed {df.track_id.nunique()} tracks over {df.frame_id.nunique()} "
                      f"frames; inferred {inferred}; results in [bold]{escape(str(out))}[/]")

    _ = export, replay
