"""Load any SUMO network with sumolib and find what the co-simulation needs in it.

:func:`inspect_net` finds the roundabouts and their ring edges, the entry/exit edges at
the network fringe and one route per entry -> exit pair.
"""

from __future__ import annotations

import gzip
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax import SAXException

import sumolib

from charsim.errors import NetworkError

__all__ = ["DRIVABLE_VCLASS", "NetInfo", "Roundabout", "Route", "inspect_net", "load_net",
           "sumo_loads"]

#: Vehicle class whose permissions decide whether a lane is drivable.
DRIVABLE_VCLASS = "passenger"


def _open_maybe_gz(path: Path) -> Any:
    with open(path, "rb") as fh:
        magic = fh.read(2)
    return gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")


def _root_tag(path: Path) -> str:
    with _open_maybe_gz(path) as fh:
        for _event, elem in ET.iterparse(fh, events=("start",)):
            return elem.tag
    return ""


def load_net(path: Path | str, *, with_internal: bool = False) -> sumolib.net.Net:
    """Read a SUMO network (``.net.xml`` or ``.net.xml.gz``) with sumolib.

    Args:
        path: network file.
        with_internal: also load internal junction lanes (ids starting with ``:``).

    Raises:
        NetworkError: the file is missing, unreadable, not XML or not a SUMO network.
    """
    path = Path(path)
    name = str(path)
    if not path.exists():
        raise NetworkError(f"network file '{name}' does not exist")
    if path.is_dir():
        raise NetworkError(f"network file '{name}' is a directory; expected a .net.xml file")
    try:
        tag = _root_tag(path)
    except ET.ParseError as exc:
        raise NetworkError(f"network file '{name}' is not XML: {exc}") from None
    except (OSError, EOFError) as exc:
        raise NetworkError(f"network file '{name}' cannot be read: {exc}") from None
    if tag != "net":
        raise NetworkError(
            f"network file '{name}' is not a SUMO network: root element is <{tag or 'none'}>, "
            "expected <net> (build one with netconvert or 'charsim net build')"
        )
    try:
        return sumolib.net.readNet(str(path), withInternal=with_internal)
    except SAXException as exc:
        raise NetworkError(f"network file '{name}' is not XML: {exc}") from None
    except (OSError, EOFError) as exc:
        raise NetworkError(f"network file '{name}' cannot be read: {exc}") from None
    except Exception as exc:  # sumolib raises bare errors on malformed nets
        raise NetworkError(f"network file '{name}' is not a valid SUMO network: "
                           f"{type(exc).__name__}: {exc}") from None



@dataclass(frozen=True)
class Route:
    """A drivable path from an entry edge to an exit edge."""

    entry: str
    """First edge (an entry edge)."""
    exit: str
    """Last edge (an exit edge)."""
    edges: tuple[str, ...]
    """Normal (non-internal) edges in driving order, ``entry`` ... ``exit``."""
    length_m: float
    """Length along the route including junction-internal lanes [m]."""


@dataclass(frozen=True)
class Roundabout:
    """One ``<roundabout>`` of a network."""

    nodes: tuple[str, ...]
    """Junction ids on the ring."""
    edges: tuple[str, ...]
    """Ring edge ids."""
    center: tuple[float, float]
    """Approximate ring centre, the mean of the ring nodes' positions [m]."""
    radius_m: float
    """Approximate radius, the mean node distance from ``center`` [m]."""


@dataclass(frozen=True)
class NetInfo:
    """What the co-simulation needs to know about a SUMO network."""

    path: Path
    """Network file."""
    roundabouts: tuple[Roundabout, ...]
    """All roundabouts, in file order."""
    ring_edges: frozenset[str]
    """Edges on any roundabout ring."""
    ring_lanes: int
    """Largest lane count of a ring edge (0 without roundabout) [-]."""
    entry_edges: tuple[str, ...]
    """Drivable edges nothing drives into: vehicles are inserted there (natural order)."""
    exit_edges: tuple[str, ...]
    """Drivable edges that lead nowhere: vehicles leave the network there (natural order)."""
    drivable_lanes: int
    """Lanes (on normal edges) that allow the ``passenger`` class [-]."""
    total_lanes: int
    """All lanes on normal edges [-]."""
    bbox: tuple[float, float, float, float]
    """Bounding box ``(xmin, ymin, xmax, ymax)`` [m]."""
    routes: tuple[Route, ...]
    """One shortest route per entry -> reachable exit pair (see :func:`inspect_net`)."""
    warnings: tuple[str, ...] = field(default=())
    """Problems that do not stop a simulation (e.g. no roundabout)."""

    def ring_exit_edge(self, route: Route) -> str | None:
        """First edge after the last ring edge of ``route``.

        Returns ``None`` when the route does not touch a ring or ends on it.
        """
        last = None
        for k, e in enumerate(route.edges):
            if e in self.ring_edges:
                last = k
        if last is None or last + 1 >= len(route.edges):
            return None
        return route.edges[last + 1]

    def routes_from(self, entry: str) -> tuple[Route, ...]:
        """Routes starting at edge ``entry``.

        Raises:
            NetworkError: ``entry`` is not an entry edge.
        """
        if entry not in self.entry_edges:
            raise NetworkError(
                f"edge {entry!r} is not an entry edge of '{self.path.name}'; "
                f"valid: {', '.join(self.entry_edges)}"
            )
        return tuple(r for r in self.routes if r.entry == entry)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (sets become sorted lists)."""
        return {
            "path": str(self.path),
            "roundabouts": [
                {"nodes": list(r.nodes), "edges": list(r.edges), "center": list(r.center),
                 "radius_m": r.radius_m}
                for r in self.roundabouts
            ],
            "ring_edges": sorted(self.ring_edges),
            "ring_lanes": self.ring_lanes,
            "entry_edges": list(self.entry_edges),
            "exit_edges": list(self.exit_edges),
            "drivable_lanes": self.drivable_lanes,
            "total_lanes": self.total_lanes,
            "bbox": list(self.bbox),
            "routes": [
                {"entry": r.entry, "exit": r.exit, "edges": list(r.edges),
                 "length_m": r.length_m, "ring_exit": self.ring_exit_edge(r)}
                for r in self.routes
            ],
            "warnings": list(self.warnings),
        }


def _natural_key(s: str) -> list[Any]:
    """Sort key putting ``in_2`` before ``in_10``."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def _drivable(edge: Any) -> bool:
    return any(lane.allows(DRIVABLE_VCLASS) for lane in edge.getLanes())


def _is_internal(edge: Any) -> bool:
    return edge.getID().startswith(":") or edge.getFunction() == "internal"


def _is_reverse(a: Any, b: Any) -> bool:
    return a.getFromNode() is b.getToNode() and a.getToNode() is b.getFromNode()


def _drivable_links(edges: Mapping[Any, Any], me: Any) -> list[Any]:
    """Neighbouring edges linked to ``me`` by a passenger-usable connection (no reversals)."""
    out = []
    for other, conns in edges.items():
        if _is_internal(other) or not _drivable(other) or _is_reverse(other, me):
            continue
        if any(c.getFromLane().allows(DRIVABLE_VCLASS) and c.getToLane().allows(DRIVABLE_VCLASS)
               for c in conns):
            out.append(other)
    return out


def inspect_net(path: Path | str, *, allow_uturn: bool = False) -> NetInfo:
    """Find roundabouts, entry/exit edges and entry -> exit routes of a SUMO network.

    An entry edge is a drivable edge no other edge leads into (its from-node is a dead
    end or fringe; a reversal from its own opposite edge does not count); an exit edge
    is one that leads to no other edge. Internal (``:``) edges are ignored. Routes are
    ``net.getShortestPath(entry, exit, vClass="passenger")`` for every reachable pair.

    Args:
        path: network file.
        allow_uturn: keep routes that leave on the arm they entered on (exit's to-node
            is the entry's from-node). Without it such routes are kept only for an
            entry that has no other route.

    Raises:
        NetworkError: unreadable file (see :func:`load_net`), or no drivable
            entry -> exit route at all.
    """
    path = Path(path)
    net = load_net(path, with_internal=True)
    warnings: list[str] = []

    for e in net.getEdges(withInternal=True):  # the route search below needs lengths >= 0
        if not e.getLength() >= 0.0:
            raise NetworkError(f"network file '{path.name}' is not a valid SUMO network: edge "
                               f"'{e.getID()}' has length {e.getLength():g}; lengths are >= 0 m")
    normal = [e for e in net.getEdges(withInternal=False) if not _is_internal(e)]
    drivable = [e for e in normal if _drivable(e)]
    total_lanes = sum(e.getLaneNumber() for e in normal)
    drivable_lanes = sum(1 for e in normal for lane in e.getLanes() if lane.allows(DRIVABLE_VCLASS))

    rbs: list[Roundabout] = []
    for rb in net.getRoundabouts():
        node_ids = tuple(rb.getNodes())
        coords = [net.getNode(n).getCoord() for n in node_ids if net.hasNode(n)]
        cx = sum(c[0] for c in coords) / len(coords) if coords else 0.0
        cy = sum(c[1] for c in coords) / len(coords) if coords else 0.0
        rad = sum(math.hypot(c[0] - cx, c[1] - cy) for c in coords) / len(coords) if coords else 0.0
        rbs.append(Roundabout(nodes=node_ids, edges=tuple(rb.getEdges() or ()),
                              center=(cx, cy), radius_m=rad))
    ring_edges = frozenset(e for rb in rbs for e in rb.edges if net.hasEdge(e))
    ring_lanes = max((net.getEdge(e).getLaneNumber() for e in ring_edges), default=0)
    if not rbs:
        warnings.append(f"no <roundabout> in network '{path.name}'; vehicles still drive, "
                        "ring features will be zero")

    entries = sorted((e.getID() for e in drivable if not _drivable_links(e.getIncoming(), e)),
                     key=_natural_key)
    exits = sorted((e.getID() for e in drivable if not _drivable_links(e.getOutgoing(), e)),
                   key=_natural_key)

    routes: list[Route] = []
    for ent_id in entries:
        ent = net.getEdge(ent_id)
        found: list[tuple[bool, Route]] = []
        for ex_id in exits:
            ex = net.getEdge(ex_id)
            if ex is ent:
                edges_, cost = [ent], ent.getLength()
            else:
                edges_, cost = net.getShortestPath(ent, ex, vClass=DRIVABLE_VCLASS,
                                                   withInternal=True)
            if not edges_:
                continue
            ids = tuple(e.getID() for e in edges_ if not _is_internal(e))
            uturn = ex is not ent and ex.getToNode() is ent.getFromNode()
            found.append((uturn, Route(ent_id, ex_id, ids, round(float(cost), 2))))
        if not allow_uturn and any(not u for u, _ in found):
            found = [(u, r) for u, r in found if not u]
        routes.extend(r for _, r in found)

    if not routes:
        raise NetworkError(
            f"network '{path.name}' has no drivable route from an entry to an exit edge "
            f"(entries: {', '.join(entries) or 'none'}; exits: {', '.join(exits) or 'none'}); "
            "vehicles need fringe edges where they can enter and leave"
        )
    unreachable = [e for e in entries if not any(r.entry == e for r in routes)]
    if unreachable:
        warnings.append(f"entry edges without any route to an exit: {', '.join(unreachable)}")

    try:  # netconvert's convBoundary covers edge shapes, not just nodes
        xmin, ymin, xmax, ymax = net.getBoundary()
    except (KeyError, TypeError, ValueError, AttributeError):
        (xmin, ymin), (xmax, ymax) = net.getBBoxXY()
    return NetInfo(
        path=path,
        roundabouts=tuple(rbs),
        ring_edges=ring_edges,
        ring_lanes=ring_lanes,
        entry_edges=tuple(entries),
        exit_edges=tuple(exits),
        drivable_lanes=drivable_lanes,
        total_lanes=total_lanes,
        bbox=(float(xmin), float(ymin), float(xmax), float(ymax)),
        routes=tuple(routes),
        warnings=tuple(warnings),
    )


SUMO_LOAD_TIMEOUT_S = 300.0
"""How long :func:`sumo_loads` lets SUMO load a network [s]."""


def sumo_loads(path: Path | str) -> None:
    """Check that SUMO itself loads the network (``sumo -n FILE --end 0``, a process of its
    own): sumolib reads some files SUMO refuses (a junction an edge names is missing, a
    roundabout names an unknown edge).

    Raises:
        NetworkError: SUMO refused it (its first error line), or could not be run.
    """
    import subprocess

    from charsim.sumo_paths import sumo_binary

    path = Path(path)
    cmd = [sumo_binary("sumo"), "-n", str(path), "--end", "0", "--no-step-log", "true",
           "--no-warnings", "true", "--duration-log.disable", "true"]
    try:
        proc = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                              errors="replace", timeout=SUMO_LOAD_TIMEOUT_S, check=False)
    except subprocess.TimeoutExpired:
        raise NetworkError(f"SUMO did not finish loading network file '{path.name}' within "
                           f"{SUMO_LOAD_TIMEOUT_S:g} s") from None
    except OSError as exc:
        raise NetworkError(f"SUMO could not be run to load '{path.name}': "
                           f"{exc.strerror or exc}") from None
    if proc.returncode != 0:
        said = [ln.strip() for ln in (proc.stderr + proc.stdout).splitlines()]
        errors = [ln for ln in said if ln.startswith("Error")]
        why = errors[0] if errors else (said[-1] if said else f"exit code {proc.returncode}")
        raise NetworkError(f"network file '{path.name}' is not one SUMO loads: {why}")
