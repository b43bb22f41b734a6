"""Build the parametric roundabout (or a town of them): plain-XML sources and ``netconvert``.

Geometry of the built roundabout (right-hand traffic, counter-clockwise ring): arm
``i`` points at ``360 * i / arms`` degrees from east. Node ``r<i>`` is where arm ``i``
meets the ring, node ``f<i>`` is its fringe (dead-end) node. Edge ``in_<i>`` runs
``f<i> -> r<i>``, ``out_<i>`` runs ``r<i> -> f<i>`` and ``ring_<i>_<i+1>`` is the ring
arc ``r<i> -> r<i+1>`` (a polyline, so its length is the real arc length).

A town (``grid=(rows, cols)``, 4 arms) is rows x cols such roundabouts, ``2 * (radius +
arm_length)`` apart: roundabout ``<r>x<c>`` has ring nodes ``n<r>x<c>_<i>`` and ring edges
``ring<r>x<c>_<i>_<i+1>``; an arm facing a neighbour becomes the two-way road joining them
(``link<a>_<b>`` from ring node to ring node, ``2 * arm_length`` long), the arms on the
town's border keep their fringe (``in<r>x<c>_<i>``, ``out<r>x<c>_<i>``, node ``f<r>x<c>_<i>``).
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import sumolib
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from charsim.errors import ConfigError, NetworkError
from charsim.network.inspect import load_net
from charsim.sumo_paths import sumo_binary, sumo_home

log = logging.getLogger(__name__)

__all__ = ["SOURCE_STEM", "RoundaboutSpec", "build_roundabout", "parse_grid", "write_sources"]

#: Base name of the plain-XML sources (``<stem>.nod.xml``, ``<stem>.edg.xml``).
SOURCE_STEM = "roundabout"

# Fixed netconvert options of the built roundabout. No turnarounds: a U-turn on a
# roundabout is a full lap of the ring, not a reversal at the arm's mouth or the fringe.
_NETCONVERT_OPTIONS = ("--no-turnarounds", "true", "--roundabouts.guess", "false")

# Shortest ring arc / arm [m] left between junctions that still counts as a road.
_MIN_EDGE_M = 5.0

# Largest angle [deg] between two shape points of a ring arc.
_ARC_STEP_DEG = 5.0


# ---------------------------------------------------------------------------- spec


class RoundaboutSpec(BaseModel):
    """Parameters of the generated roundabout; out-of-range values raise ConfigError.

    Example: ``RoundaboutSpec(arms=3, ring_lanes=1, radius=20.0)``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    radius: float = Field(35.0, ge=10.0, le=200.0)
    """Radius of the ring carriageway's centre line, the circle through the ring nodes [m]."""
    ring_lanes: int = Field(2, ge=1, le=4)
    """Lanes on the circulating ring [-]."""
    arms: int = Field(4, ge=3, le=6)
    """Number of two-way arms, evenly spaced around the ring [-]."""
    arm_length: float = Field(200.0, ge=20.0, le=2000.0)
    """Length of each arm from its fringe node to the ring node [m]."""
    arm_lanes: int = Field(2, ge=1, le=4)
    """Lanes per direction on each arm [-]."""
    speed: float = Field(13.89, ge=1.0, le=40.0)
    """Speed limit on the arms, and on the ring unless ``ring_speed`` is set [m/s]."""
    ring_speed: float | None = Field(None, ge=1.0, le=40.0)
    """Speed limit on the ring; ``None`` means the same as ``speed`` [m/s]."""

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise ConfigError(_spec_error_line(exc)) from None

    @classmethod
    def model_validate(cls, obj: Any, **kwargs: Any) -> RoundaboutSpec:  # type: ignore[override]
        """Validate a mapping (e.g. from YAML); errors raise ConfigError like ``__init__``."""
        try:
            return super().model_validate(obj, **kwargs)
        except ValidationError as exc:
            raise ConfigError(_spec_error_line(exc)) from None

    @property
    def ring_speed_mps(self) -> float:
        """Effective ring speed limit [m/s]."""
        return self.speed if self.ring_speed is None else self.ring_speed

    @classmethod
    def valid_range(cls, name: str) -> tuple[float, float] | None:
        """Inclusive ``(low, high)`` bounds of field ``name``; ``None`` if it has none."""
        info = cls.model_fields.get(name)
        if info is None:
            return None
        lo = hi = None
        for m in info.metadata:
            lo = getattr(m, "ge", lo)
            hi = getattr(m, "le", hi)
        return (lo, hi) if lo is not None and hi is not None else None


def _fmt(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _spec_error_line(exc: ValidationError) -> str:
    """One line for the first problem pydantic found (field, value, what is valid)."""
    err = exc.errors()[0]
    inner = err.get("ctx", {}).get("error")
    if isinstance(inner, ConfigError):  # model_validate runs __init__, which already said it
        return str(inner)
    name = ".".join(str(p) for p in err["loc"]) or "roundabout"
    value = err.get("input")
    if err["type"] == "extra_forbidden":
        return (f"unknown roundabout parameter {name!r}; "
                f"valid: {', '.join(RoundaboutSpec.model_fields)}")
    rng = RoundaboutSpec.valid_range(name)
    if rng is None:
        return f"{name}={value!r} is invalid: {err['msg']}"
    if err["type"] in {"greater_than_equal", "less_than_equal"}:
        return f"{name}={_fmt(value)} is out of range; valid: {_fmt(rng[0])}..{_fmt(rng[1])}"
    return f"{name}={value!r} is invalid ({err['msg']}); valid: {_fmt(rng[0])}..{_fmt(rng[1])}"


# --------------------------------------------------------------------- build / sources


def _xml_num(v: float) -> str:
    return f"{round(v, 2) + 0.0:.2f}"  # + 0.0 turns -0.0 into 0.0


def _node_xy(spec: RoundaboutSpec, i: int, radius: float) -> tuple[float, float]:
    a = 2.0 * math.pi * i / spec.arms
    return radius * math.cos(a), radius * math.sin(a)


def _arc_shape(spec: RoundaboutSpec, i: int) -> str:
    """Polyline of the ring arc from arm ``i`` to arm ``i+1`` (counter-clockwise)."""
    a0 = 2.0 * math.pi * i / spec.arms
    span = 2.0 * math.pi / spec.arms
    steps = max(2, math.ceil(math.degrees(span) / _ARC_STEP_DEG))
    pts = []
    for k in range(steps + 1):
        a = a0 + span * k / steps
        pts.append(f"{_xml_num(spec.radius * math.cos(a))},{_xml_num(spec.radius * math.sin(a))}")
    return " ".join(pts)


def _ring_edge_id(spec: RoundaboutSpec, i: int) -> str:
    return f"ring_{i}_{(i + 1) % spec.arms}"


def _write_xml(root: ET.Element, path: Path) -> None:
    ET.indent(root, space="    ")
    tree = ET.ElementTree(root)
    with open(path, "wb") as fh:
        tree.write(fh, encoding="UTF-8", xml_declaration=True)
        fh.write(b"\n")


def parse_grid(text: str) -> tuple[int, int]:
    """``"RxC"`` -> (rows, cols), each 1..10.

    Raises:
        ConfigError: not of that form or out of range.
    """
    m = re.fullmatch(r"([0-9]+)x([0-9]+)", text.strip().lower())  # ASCII digits only
    if m is None:
        raise ConfigError(f"grid {text!r} is not ROWSxCOLS (e.g. 2x2)")
    rows, cols = int(m[1]), int(m[2])
    if not (1 <= rows <= 10 and 1 <= cols <= 10):
        raise ConfigError(f"grid {text!r}: rows and cols must be 1..10")
    return rows, cols


def _town_elements(spec: RoundaboutSpec, rows: int, cols: int,
                   comment: str) -> tuple[ET.Element, ET.Element]:
    """Node and edge elements of a rows x cols town of ``spec`` roundabouts."""
    if spec.arms != 4:
        raise ConfigError(f"a grid town needs arms=4 (one arm per neighbour direction), "
                          f"got arms={spec.arms}")
    d = 2.0 * (spec.radius + spec.arm_length)
    nodes = ET.Element("nodes")
    nodes.append(ET.Comment(comment))
    edges = ET.Element("edges")
    edges.append(ET.Comment(comment))
    arm = {"numLanes": str(spec.arm_lanes), "speed": _xml_num(spec.speed), "priority": "2"}
    ring = {"numLanes": str(spec.ring_lanes), "speed": _xml_num(spec.ring_speed_mps),
            "priority": "3", "spreadType": "center"}
    # arm i -> the neighbour it faces (row, col offset) and that neighbour's facing arm
    faces = {0: (0, 1, 2), 1: (1, 0, 3), 2: (0, -1, 0), 3: (-1, 0, 1)}
    rbs = []
    for r in range(rows):
        for c in range(cols):
            t = f"{r}x{c}"
            cx, cy = c * d, r * d
            for i in range(4):
                x, y = _node_xy(spec, i, spec.radius)
                ET.SubElement(nodes, "node", id=f"n{t}_{i}", x=_xml_num(cx + x), y=_xml_num(cy + y),
                              type="priority")
            for i in range(4):
                dr, dc, j = faces[i]
                rr, cc = r + dr, c + dc
                if 0 <= rr < rows and 0 <= cc < cols:
                    u = f"{rr}x{cc}"
                    ET.SubElement(edges, "edge", {"id": f"link{t}_{u}", "from": f"n{t}_{i}",
                                                  "to": f"n{u}_{j}", **arm})
                    continue
                x, y = _node_xy(spec, i, spec.radius + spec.arm_length)
                ET.SubElement(nodes, "node", id=f"f{t}_{i}", x=_xml_num(cx + x), y=_xml_num(cy + y),
                              type="priority", fringe="outer")
                ET.SubElement(edges, "edge", {"id": f"in{t}_{i}", "from": f"f{t}_{i}",
                                              "to": f"n{t}_{i}", **arm})
                ET.SubElement(edges, "edge", {"id": f"out{t}_{i}", "from": f"n{t}_{i}",
                                              "to": f"f{t}_{i}", **arm})
            ring_ids = [f"ring{t}_{i}_{(i + 1) % 4}" for i in range(4)]
            for i in range(4):
                shape = " ".join(
                    f"{_xml_num(cx + float(px))},{_xml_num(cy + float(py))}"
                    for px, py in (p.split(",") for p in _arc_shape(spec, i).split()))
                ET.SubElement(edges, "edge", {"id": ring_ids[i], "from": f"n{t}_{i}",
                                              "to": f"n{t}_{(i + 1) % 4}", "shape": shape, **ring})
            rbs.append((" ".join(f"n{t}_{i}" for i in range(4)), " ".join(ring_ids)))
    for nodes_s, edges_s in rbs:
        ET.SubElement(edges, "roundabout", nodes=nodes_s, edges=edges_s)
    return nodes, edges


def write_sources(
    spec: RoundaboutSpec, directory: Path, stem: str = SOURCE_STEM,
    grid: tuple[int, int] | None = None,
) -> tuple[Path, Path]:
    """Write the plain-XML node and edge files of ``spec`` for netconvert.

    The edge file carries an explicit ``<roundabout nodes=... edges=.../>`` element, so
    the ring is a roundabout for SUMO without guessing.

    Args:
        spec: roundabout parameters.
        directory: existing directory to write into.
        stem: base name of the files.
        grid: (rows, cols) for a town of roundabouts (arms=4); ``None``: one roundabout.

    Returns:
        Paths of ``<stem>.nod.xml`` and ``<stem>.edg.xml``.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise ConfigError(f"output directory '{directory}' does not exist; create it first")
    n = spec.arms
    comment = (
        f" charsim roundabout: radius={_fmt(spec.radius)} m, ring_lanes={spec.ring_lanes},"
        f" arms={n}, arm_length={_fmt(spec.arm_length)} m, arm_lanes={spec.arm_lanes},"
        f" speed={_fmt(spec.speed)} m/s, ring_speed={_fmt(spec.ring_speed_mps)} m/s."
        " Generated by charsim.network.write_sources; edit the spec, not this file. "
    )
    if grid is not None and tuple(grid) != (1, 1):
        comment = comment.replace(" charsim roundabout:", f" charsim town {grid[0]}x{grid[1]}:")
        nodes, edges = _town_elements(spec, int(grid[0]), int(grid[1]), comment)
        nod_path = directory / f"{stem}.nod.xml"
        edg_path = directory / f"{stem}.edg.xml"
        _write_xml(nodes, nod_path)
        _write_xml(edges, edg_path)
        return nod_path, edg_path

    nodes = ET.Element("nodes")
    nodes.append(ET.Comment(comment))
    for i in range(n):
        x, y = _node_xy(spec, i, spec.radius)
        ET.SubElement(nodes, "node", id=f"r{i}", x=_xml_num(x), y=_xml_num(y), type="priority")
    for i in range(n):
        x, y = _node_xy(spec, i, spec.radius + spec.arm_length)
        ET.SubElement(nodes, "node", id=f"f{i}", x=_xml_num(x), y=_xml_num(y),
                      type="priority", fringe="outer")

    edges = ET.Element("edges")
    edges.append(ET.Comment(comment))
    arm = {"numLanes": str(spec.arm_lanes), "speed": _xml_num(spec.speed), "priority": "2"}
    for i in range(n):
        ET.SubElement(edges, "edge", {"id": f"in_{i}", "from": f"f{i}", "to": f"r{i}", **arm})
        ET.SubElement(edges, "edge", {"id": f"out_{i}", "from": f"r{i}", "to": f"f{i}", **arm})
    # spreadType=center: the node circle is the carriageway's centre line, so ``radius``
    # is the ring radius a driver would name (lane centres at radius +- k * lane width).
    ring = {"numLanes": str(spec.ring_lanes), "speed": _xml_num(spec.ring_speed_mps),
            "priority": "3", "spreadType": "center"}
    for i in range(n):
        ET.SubElement(edges, "edge", {"id": _ring_edge_id(spec, i), "from": f"r{i}",
                                      "to": f"r{(i + 1) % n}", "shape": _arc_shape(spec, i),
                                      **ring})
    ET.SubElement(edges, "roundabout", nodes=" ".join(f"r{i}" for i in range(n)),
                  edges=" ".join(_ring_edge_id(spec, i) for i in range(n)))

    nod_path = directory / f"{stem}.nod.xml"
    edg_path = directory / f"{stem}.edg.xml"
    _write_xml(nodes, nod_path)
    _write_xml(edges, edg_path)
    return nod_path, edg_path


def build_roundabout(spec: RoundaboutSpec, out: Path, overwrite: bool = True,
                     sources: Path | None = None, grid: tuple[int, int] | None = None) -> Path:
    """Build the roundabout of ``spec`` (or a ``grid`` town of them) with netconvert and
    write it to ``out``.

    The write is atomic: netconvert runs in a scratch directory and the result is
    renamed into place, so a failed build leaves ``out`` untouched (or absent). Every
    output is checked before netconvert runs, so a bad one writes nothing.

    Args:
        spec: roundabout parameters.
        out: target ``.net.xml`` path (``.net.xml.gz``: gzip-compressed); its directory
            must exist.
        overwrite: replace an existing ``out`` (and existing source files).
        sources: also write the plain-XML sources (``roundabout.nod.xml``,
            ``roundabout.edg.xml``) into this existing directory.
        grid: (rows, cols) of a town (see :func:`write_sources`); ``None``: one roundabout.

    Returns:
        ``out`` as an absolute path.

    Raises:
        ConfigError: the directory of ``out`` or ``sources`` does not exist, an output is a
            directory, exists (without ``overwrite``) or cannot be written.
        NetworkError: netconvert failed or produced no roundabout.
    """
    from charsim.io import check_out_file

    out = Path(out).absolute()
    if not out.parent.is_dir():
        what = "is not a directory" if out.parent.exists() else "does not exist; create it first"
        raise ConfigError(f"output directory '{out.parent}' {what}")
    targets = [out]
    if sources is not None:
        sources = Path(sources)
        if not sources.is_dir():
            what = "is not a directory" if sources.exists() else "does not exist; create it first"
            raise ConfigError(f"sources directory '{sources}' {what}")
        targets += [sources / f"{SOURCE_STEM}.nod.xml", sources / f"{SOURCE_STEM}.edg.xml"]
        if out.resolve() in {t.resolve() for t in targets[1:]}:
            raise ConfigError(f"--out '{out}' is one of the sources' files (--sources {sources} "
                              f"writes {SOURCE_STEM}.nod.xml and {SOURCE_STEM}.edg.xml); "
                              "need another name")
    for t in targets:
        check_out_file(t, overwrite)
    with tempfile.TemporaryDirectory(prefix="charsim-net-") as tmp:
        tmpdir = Path(tmp)
        nod, edg = write_sources(spec, tmpdir, grid=grid)
        # netconvert compresses an output named .gz (sumolib reads either)
        net_name = f"{SOURCE_STEM}.net.xml" + (".gz" if out.suffix.lower() == ".gz" else "")
        # Relative names and cwd=tmp keep scratch paths out of the net's header.
        cmd = [sumo_binary("netconvert"), "--node-files", nod.name, "--edge-files", edg.name,
               "--output-file", net_name, *_NETCONVERT_OPTIONS]
        log.debug("running %s", " ".join(cmd))
        env = {**os.environ, "SUMO_HOME": str(sumo_home())}
        try:
            proc = subprocess.run(cmd, cwd=tmpdir, env=env, capture_output=True, text=True,
                                  timeout=120, check=False)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise NetworkError(f"netconvert could not run: {exc}") from None
        for line in proc.stderr.splitlines():
            if line.strip():
                log.debug("netconvert: %s", line)
        built = tmpdir / net_name
        if proc.returncode != 0 or not built.is_file():
            msg = next((ln for ln in proc.stderr.splitlines() if "Error" in ln),
                       proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "")
            raise NetworkError(f"netconvert failed (exit {proc.returncode}): {msg}")
        _check_built(spec, load_net(built), grid)
        _atomic_copy(built, out)
        if sources is not None:
            for src in (nod, edg):
                _atomic_copy(src, sources / src.name)
    log.info("wrote %s", out)
    return out


def _check_built(spec: RoundaboutSpec, net: sumolib.net.Net,
                 grid: tuple[int, int] | None = None) -> None:
    """Reject geometry netconvert could only realise with degenerate edges."""
    if not net.getRoundabouts():
        raise NetworkError("netconvert produced a network without a <roundabout>")
    if grid is not None and tuple(grid) != (1, 1):
        want = grid[0] * grid[1]
        if len(net.getRoundabouts()) != want:
            raise NetworkError(f"netconvert produced {len(net.getRoundabouts())} roundabouts, "
                               f"not the grid's {want}")
        short = min(e.getLength() for e in net.getEdges())
        if short < _MIN_EDGE_M:
            raise NetworkError(f"an edge of the town is {short:.1f} m long after the junctions "
                               f"(need >= {_fmt(_MIN_EDGE_M)} m); increase radius or arm_length")
        return
    ring = min(net.getEdge(_ring_edge_id(spec, i)).getLength() for i in range(spec.arms))
    if ring < _MIN_EDGE_M:
        raise NetworkError(
            f"radius={_fmt(spec.radius)} m is too small for {spec.arms} arms with "
            f"{spec.arm_lanes} arm lanes and {spec.ring_lanes} ring lanes: the ring between "
            f"two arms is {ring:.1f} m long after the junctions (need >= {_fmt(_MIN_EDGE_M)} m); "
            "increase radius or reduce arms/lanes"
        )
    arm = min(net.getEdge(f"{d}_{i}").getLength() for i in range(spec.arms) for d in ("in", "out"))
    if arm < _MIN_EDGE_M:
        raise NetworkError(
            f"arm_length={_fmt(spec.arm_length)} m is too short: arms are {arm:.1f} m long after "
            f"the junctions (need >= {_fmt(_MIN_EDGE_M)} m); increase arm_length"
        )


def _atomic_copy(src: Path, dst: Path) -> None:
    from charsim.io import clean_staging, staging_prefix

    clean_staging(dst.parent, dst.name)  # what a killed build left
    fd, tmp_name = tempfile.mkstemp(prefix=staging_prefix(dst.name), suffix=".tmp", dir=dst.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        shutil.copyfile(src, tmp)
        shutil.copymode(src, tmp)  # mkstemp's 0600 would make the net private
        os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

