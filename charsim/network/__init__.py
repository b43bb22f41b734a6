"""SUMO road networks: build the parametric roundabout, load and inspect any net.

The default network ships in ``charsim.sumo_nets`` (plain-XML sources plus the net
compiled from them by SUMO's ``netconvert``). :func:`build_roundabout` regenerates it
(or a variant) from a :class:`RoundaboutSpec`; :func:`inspect_net` reads any SUMO
network with sumolib and finds what the co-simulation needs: roundabouts and their
ring edges, the entry/exit edges at the network fringe and one route per
entry -> exit pair.

Geometry of the built roundabout (right-hand traffic, counter-clockwise ring): arm
``i`` points at ``360 * i / arms`` degrees from east. Node ``r<i>`` is where arm ``i``
meets the ring, node ``f<i>`` is its fringe (dead-end) node. Edge ``in_<i>`` runs
``f<i> -> r<i>``, ``out_<i>`` runs ``r<i> -> f<i>`` and ``ring_<i>_<i+1>`` is the ring
arc ``r<i> -> r<i+1>`` (a polyline, so its length is the real arc length).

Modules: :mod:`~charsim.network.build` (spec, sources, netconvert),
:mod:`~charsim.network.inspect` (loading and inspection) and
:mod:`~charsim.network.shipped` (the shipped files). This package uses sumolib and the
``netconvert`` program only; it never imports libsumo.
"""

from __future__ import annotations

from charsim.network.build import (
    SOURCE_STEM,
    RoundaboutSpec,
    build_roundabout,
    parse_grid,
    write_sources,
)
from charsim.network.inspect import (
    DRIVABLE_VCLASS,
    NetInfo,
    Roundabout,
    Route,
    inspect_net,
    load_net,
    sumo_loads,
)
from charsim.network.shipped import DEFAULT_NET, default_net, shipped_file

__all__ = [
    "parse_grid",
    "DEFAULT_NET",
    "DRIVABLE_VCLASS",
    "SOURCE_STEM",
    "NetInfo",
    "Roundabout",
    "RoundaboutSpec",
    "Route",
    "build_roundabout",
    "default_net",
    "inspect_net",
    "load_net",
    "shipped_file",
    "sumo_loads",
    "write_sources",
]
