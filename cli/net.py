"""``charsim net``: build the parametric roundabout and check any SUMO network."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from charsim.cli.common import console, errors_to_exit, on_interrupt, warn
from charsim.network import (
    SOURCE_STEM,
    NetInfo,
    RoundaboutSpec,
    build_roundabout,
    inspect_net,
    parse_grid,
    sumo_loads,
)
from charsim.sumo_paths import check_sumo_file_name

app = typer.Typer(no_args_is_help=True, rich_markup_mode=None, add_completion=False,
                  help="Build and check SUMO networks.")

_D = RoundaboutSpec()  # option defaults come from the spec itself


def _h(name: str, text: str, unit: str) -> str:
    """Help text with unit and the spec's valid range."""
    lo, hi = RoundaboutSpec.valid_range(name) or ("?", "?")
    return f"{text} [{unit}], {lo:g}..{hi:g}."


@app.command()
@errors_to_exit
def build(
    radius: float = typer.Option(
        _D.radius, help=_h("radius", "Ring radius (carriageway centre)", "m")),
    ring_lanes: int = typer.Option(_D.ring_lanes, help=_h("ring_lanes", "Lanes on the ring", "-")),
    arms: int = typer.Option(_D.arms, help=_h("arms", "Two-way arms, evenly spaced", "-")),
    arm_length: float = typer.Option(
        _D.arm_length, help=_h("arm_length", "Arm length, fringe node to ring", "m")),
    arm_lanes: int = typer.Option(
        _D.arm_lanes, help=_h("arm_lanes", "Lanes per direction on each arm", "-")),
    speed: float = typer.Option(_D.speed, help=_h("speed", "Speed limit on arms and ring", "m/s")),
    ring_speed: float | None = typer.Option(
        None, help=_h("ring_speed", "Speed limit on the ring if not --speed", "m/s")),
    out: Path = typer.Option(Path("roundabout.net.xml"), "--out", "-o",
                             help="Network file to write (.net.xml; .net.xml.gz compressed), atomically."),
    sources: Path | None = typer.Option(
        None, help="Also write the plain-XML sources (roundabout.nod.xml, roundabout.edg.xml) "
                   "into this existing directory."),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="Replace an existing --out (and existing source files)."),
    grid: str | None = typer.Option(
        None, help="Build a town: ROWSxCOLS roundabouts (each with the options above, arms=4) "
                   "joined by two-way roads 2 x arm_length long, e.g. 2x2."),
) -> None:
    """Build a roundabout network (or a --grid town of them) with SUMO's netconvert."""
    spec = RoundaboutSpec(radius=radius, ring_lanes=ring_lanes, arms=arms, arm_length=arm_length,
                          arm_lanes=arm_lanes, speed=speed, ring_speed=ring_speed)
    cells = parse_grid(grid) if grid is not None else None
    # every output is checked before netconvert runs: a bad one writes nothing
    path = build_roundabout(spec, out, overwrite=overwrite, sources=sources, grid=cells)
    on_interrupt(f"the network was written to {path}" + (" (and its sources)" if sources else ""))
    if sources is not None:
        nod, edg = (sources / f"{SOURCE_STEM}.nod.xml", sources / f"{SOURCE_STEM}.edg.xml")
        console.print(Text(f"sources: {nod}, {edg}"), highlight=False, soft_wrap=True)
    info = inspect_net(path)
    console.print(
        f"[bold green]built[/] {escape(str(path))}: "
        f"{f'{cells[0]}x{cells[1]} town of {len(info.roundabouts)} roundabouts, ' if cells else ''}"
        f"{spec.arms} arms x {spec.arm_lanes} lanes, "
        f"ring r={spec.radius:g} m x {spec.ring_lanes} lanes, "
        f"{spec.speed:g}/{spec.ring_speed_mps:g} m/s (arms/ring); "
        f"{len(info.entry_edges)} entries, {len(info.exit_edges)} exits, "
        f"{len(info.routes)} routes",
        highlight=False,
        soft_wrap=True,
    )
    _print_warnings(info)


@app.command()
@errors_to_exit
def check(
    file: Path = typer.Argument(..., help="SUMO network file (.net.xml or .net.xml.gz)."),
    as_json: bool = typer.Option(False, "--json", help="Print the network summary as JSON."),
    allow_uturn: bool = typer.Option(
        False, help="Also count routes that leave on the arm they entered on."),
) -> None:
    """Check that a SUMO network is usable and summarise it."""
    info = inspect_net(file, allow_uturn=allow_uturn)
    check_sumo_file_name(file, "network file")
    sumo_loads(file)
    if as_json:
        typer.echo(json.dumps(info.to_dict(), indent=2))
        _print_warnings(info)
        return
    table = Table(title=f"network {escape(str(info.path))}", show_header=False, title_justify="left")
    table.add_column("item", style="bold")
    table.add_column("value")
    for k, rb in enumerate(info.roundabouts):
        table.add_row(f"roundabout {k}",
                      f"nodes {' '.join(rb.nodes)}; r~{rb.radius_m:.1f} m at "
                      f"({rb.center[0]:.1f}, {rb.center[1]:.1f})")
    if not info.roundabouts:
        table.add_row("roundabouts", "none")
    table.add_row("ring edges", " ".join(sorted(info.ring_edges)) or "-")
    table.add_row("ring lanes", str(info.ring_lanes))
    table.add_row(f"entry edges ({len(info.entry_edges)})", " ".join(info.entry_edges))
    table.add_row(f"exit edges ({len(info.exit_edges)})", " ".join(info.exit_edges))
    table.add_row("lanes", f"{info.drivable_lanes} drivable (passenger) of {info.total_lanes}")
    x0, y0, x1, y1 = info.bbox
    table.add_row("extent", f"{x1 - x0:.0f} m x {y1 - y0:.0f} m")
    table.add_row("routes", f"{len(info.routes)} entry->exit"
                  + ("" if allow_uturn else " (U-turns excluded)"))
    console.print(table)
    _print_warnings(info)


def _print_warnings(info: NetInfo) -> None:
    for w in info.warnings:
        warn(w)
