"""Networks: the roundabout spec and builder, the shipped net, load/inspect on user nets, CLI."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from typer.testing import CliRunner

from charsim.cli import net as net_cli
from charsim.errors import ConfigError, NetworkError
from charsim.network import (
    NetInfo,
    RoundaboutSpec,
    Route,
    build_roundabout,
    default_net,
    inspect_net,
    load_net,
    shipped_file,
    write_sources,
)
from charsim.sumo_paths import sumo_binary, sumo_home

SUMO_NETS = Path(__file__).resolve().parents[1] / "sumo_nets"


def _strip_header(text: str) -> str:
    """Drop netconvert's leading comment (timestamp and options)."""
    return re.sub(r"<!--.*?-->", "", text, count=1, flags=re.S)


def _run(tool: str, *args: str, cwd: Path) -> None:
    env = {"SUMO_HOME": str(sumo_home()), "PATH": "/usr/bin:/bin"}
    proc = subprocess.run([sumo_binary(tool), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


@pytest.fixture(scope="module")
def default_info() -> NetInfo:
    return inspect_net(default_net())


@pytest.fixture(scope="module")
def small_net(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("small") / "small.net.xml"
    return build_roundabout(RoundaboutSpec(arms=3, ring_lanes=1, radius=20.0), out)


@pytest.fixture(scope="module")
def grid_net(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("grid")
    _run("netgenerate", "--grid", "--grid.number", "2", "--grid.length", "100",
         "--grid.attach-length", "50", "-o", "grid.net.xml", cwd=d)
    return d / "grid.net.xml"


def _simulate(net: Path, routes: tuple[Route, ...], workdir: Path, reps: int = 3) -> ET.Element:
    """Run sumo with ``reps`` vehicles per route (mixed vTypes); return the statistics."""
    vehicles = []
    for rep in range(reps):
        for k, r in enumerate(routes):
            vtype = "charsim_rl" if (rep + k) % 4 == 0 else "background"
            vehicles.append((rep * 20 + k % 5, f"v{rep}_{k}", vtype, " ".join(r.edges)))
    vehicles.sort()
    lines = ["<routes>"]
    for t, vid, vtype, edges in vehicles:
        lines.append(f'  <vehicle id="{vid}" type="{vtype}" depart="{t}" departLane="best">'
                     f'<route edges="{edges}"/></vehicle>')
    lines.append("</routes>")
    rou = workdir / "all.rou.xml"
    rou.write_text("\n".join(lines))
    stats = workdir / "stats.xml"
    _run("sumo", "-n", str(net), "-a", str(shipped_file("vtypes.add.xml")), "-r", str(rou),
         "--end", "300", "--no-step-log", "--seed", "7", "--statistic-output", str(stats),
         cwd=workdir)
    root = ET.parse(stats).getroot()
    assert int(root.find("vehicles").get("loaded")) == len(vehicles)
    return root


# ------------------------------------------------------------------------ spec


@pytest.mark.parametrize(
    ("field", "value", "valid"),
    [
        ("radius", 9.0, "10..200"), ("radius", 201.0, "10..200"),
        ("ring_lanes", 0, "1..4"), ("ring_lanes", 7, "1..4"),
        ("arms", 2, "3..6"), ("arms", 7, "3..6"),
        ("arm_length", 19.0, "20..2000"), ("arm_length", 2500.0, "20..2000"),
        ("arm_lanes", 0, "1..4"), ("arm_lanes", 5, "1..4"),
        ("speed", 0.5, "1..40"), ("speed", 41.0, "1..40"),
        ("ring_speed", 0.0, "1..40"),
    ],
)
def test_spec_out_of_range_names_value_and_range(field: str, value: float, valid: str) -> None:
    with pytest.raises(ConfigError) as exc:
        RoundaboutSpec(**{field: value})
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{field}=") and f"valid: {valid}" in msg
    assert re.search(rf"{field}={value:g}\b", msg)


def test_spec_rejects_unknown_field_and_wrong_type() -> None:
    with pytest.raises(ConfigError, match=r"unknown roundabout parameter 'lanes'; valid: radius"):
        RoundaboutSpec(lanes=2)
    with pytest.raises(ConfigError, match=r"^arms=2\.5 is invalid .*valid: 3\.\.6$"):
        RoundaboutSpec(arms=2.5)


def test_spec_model_validate_raises_config_error() -> None:
    assert RoundaboutSpec.model_validate({"arms": 5}).arms == 5
    with pytest.raises(ConfigError, match=r"^arms=9 is out of range; valid: 3\.\.6$"):
        RoundaboutSpec.model_validate({"arms": 9})


def test_spec_defaults_and_ring_speed() -> None:
    s = RoundaboutSpec()
    assert (s.radius, s.ring_lanes, s.arms, s.arm_length, s.arm_lanes, s.speed) == (
        35.0, 2, 4, 200.0, 2, 13.89)
    assert s.ring_speed_mps == 13.89
    assert RoundaboutSpec(ring_speed=11.11).ring_speed_mps == 11.11
    assert RoundaboutSpec.valid_range("ring_lanes") == (1, 4)


# ----------------------------------------------------------------------- build


def test_build_small_roundabout(small_net: Path) -> None:
    info = inspect_net(small_net)
    assert len(info.roundabouts) == 1
    rb = info.roundabouts[0]
    assert rb.nodes == ("r0", "r1", "r2")
    assert rb.radius_m == pytest.approx(20.0, abs=0.1)
    assert info.ring_edges == {"ring_0_1", "ring_1_2", "ring_2_0"}
    assert info.ring_lanes == 1
    assert info.entry_edges == ("in_0", "in_1", "in_2")
    assert info.exit_edges == ("out_0", "out_1", "out_2")
    assert len(info.routes) == 3 * 2
    # 1 ring lane + 3 arms x 2 directions x 2 lanes
    assert info.drivable_lanes == info.total_lanes == 3 * 1 + 3 * 2 * 2
    assert info.warnings == ()


def test_small_roundabout_every_route_arrives(small_net: Path, tmp_path: Path) -> None:
    info = inspect_net(small_net, allow_uturn=True)
    assert len(info.routes) == 9
    stats = _simulate(small_net, info.routes, tmp_path)
    assert stats.find("vehicles").get("running") == "0"
    assert stats.find("vehicles").get("waiting") == "0"
    assert stats.find("teleports").get("total") == "0"
    assert stats.find("safety").get("collisions") == "0"


def test_build_geometry_too_small_fails_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "tiny.net.xml"
    with pytest.raises(NetworkError, match=r"^radius=10 m is too small for 4 arms"):
        build_roundabout(RoundaboutSpec(radius=10.0), out)
    assert list(tmp_path.iterdir()) == []


def test_build_failure_leaves_existing_out_untouched(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "net.xml"
    out.write_text("old")
    monkeypatch.setattr("charsim.network.build.sumo_binary", lambda name: "/bin/false")
    with pytest.raises(NetworkError, match=r"netconvert failed \(exit 1\)"):
        build_roundabout(RoundaboutSpec(), out)
    assert out.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["net.xml"]


def test_build_into_missing_directory_is_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        build_roundabout(RoundaboutSpec(), tmp_path / "nope" / "x.net.xml")


def test_shipped_sources_and_net_match_a_rebuild(tmp_path: Path) -> None:
    nod, edg = write_sources(RoundaboutSpec(), tmp_path)
    assert nod.read_bytes() == (SUMO_NETS / "roundabout.nod.xml").read_bytes()
    assert edg.read_bytes() == (SUMO_NETS / "roundabout.edg.xml").read_bytes()
    assert ET.parse(edg).getroot().find("roundabout").get("nodes") == "r0 r1 r2 r3"
    rebuilt = build_roundabout(RoundaboutSpec(), tmp_path / "rebuilt.net.xml")
    assert _strip_header(rebuilt.read_text()) == _strip_header(default_net().read_text())


# ------------------------------------------------------------ shipped default net


def test_default_net_layout(default_info: NetInfo) -> None:
    info = default_info
    assert default_net().is_file() and default_net().name == "roundabout.net.xml"
    assert [rb.nodes for rb in info.roundabouts] == [("r0", "r1", "r2", "r3")]
    assert info.roundabouts[0].radius_m == pytest.approx(35.0, abs=0.1)
    assert info.ring_edges == {"ring_0_1", "ring_1_2", "ring_2_3", "ring_3_0"}
    assert info.ring_lanes == 2
    assert info.entry_edges == ("in_0", "in_1", "in_2", "in_3")
    assert info.exit_edges == ("out_0", "out_1", "out_2", "out_3")
    assert info.drivable_lanes == info.total_lanes == 8 * 2 + 4 * 2
    x0, y0, x1, y1 = info.bbox
    assert x1 - x0 == pytest.approx(470.0, abs=1.0) and y1 - y0 == pytest.approx(470.0, abs=1.0)
    assert info.warnings == ()


def test_default_net_routes(default_info: NetInfo) -> None:
    routes = default_info.routes
    assert len(routes) == 12
    assert {(r.entry, r.exit) for r in routes} == {
        (f"in_{i}", f"out_{j}") for i in range(4) for j in range(4) if i != j}
    by_pair = {(r.entry, r.exit): r for r in routes}
    assert by_pair["in_0", "out_1"].edges == ("in_0", "ring_0_1", "out_1")
    assert by_pair["in_0", "out_3"].edges == ("in_0", "ring_0_1", "ring_1_2", "ring_2_3", "out_3")
    # Each further quarter of ring adds one ring edge plus one through-junction.
    q1, q2, q3 = (by_pair["in_0", f"out_{j}"].length_m for j in (1, 2, 3))
    assert q1 < q2 < q3 and q3 - q2 == pytest.approx(q2 - q1, abs=0.5)
    assert 40.0 < q2 - q1 < 60.0  # a quarter of a 2*pi*35 m ring is 55 m
    net = load_net(default_net())
    plain = sum(net.getEdge(e).getLength() for e in by_pair["in_0", "out_1"].edges)
    assert q1 > plain  # includes the junction-internal lanes
    assert default_info.ring_exit_edge(by_pair["in_2", "out_0"]) == "out_0"
    assert len(default_info.routes_from("in_3")) == 3
    with pytest.raises(NetworkError, match=r"'out_0' is not an entry edge.*valid: in_0, in_1"):
        default_info.routes_from("out_0")


def test_default_net_uturns_go_round_the_ring() -> None:
    info = inspect_net(default_net(), allow_uturn=True)
    assert len(info.routes) == 16
    lap = next(r for r in info.routes if (r.entry, r.exit) == ("in_1", "out_1"))
    assert lap.edges == ("in_1", "ring_1_2", "ring_2_3", "ring_3_0", "ring_0_1", "out_1")


def test_default_net_every_route_arrives_without_teleports(tmp_path: Path) -> None:
    info = inspect_net(default_net(), allow_uturn=True)
    stats = _simulate(default_net(), info.routes, tmp_path, reps=4)
    assert stats.find("vehicles").get("inserted") == str(4 * 16)
    assert stats.find("vehicles").get("running") == "0"
    assert stats.find("vehicles").get("waiting") == "0"
    assert stats.find("teleports").get("total") == "0"
    assert stats.find("safety").get("collisions") == "0"


def test_default_net_lane_connections() -> None:
    net = load_net(default_net())
    entry = net.getEdge("in_0")
    # both arm lanes feed the two ring lanes, lane by lane
    to_ring = sorted((c.getFromLane().getIndex(), c.getToLane().getIndex())
                     for c in entry.getOutgoing()[net.getEdge("ring_0_1")])
    assert to_ring == [(0, 0), (1, 1)]
    ring = net.getEdge("ring_0_1")
    # the outer ring lane exits onto both exit lanes; the ring continues lane by lane
    assert sorted((c.getFromLane().getIndex(), c.getToLane().getIndex())
                  for c in ring.getOutgoing()[net.getEdge("out_1")]) == [(0, 0), (0, 1)]
    assert sorted((c.getFromLane().getIndex(), c.getToLane().getIndex())
                  for c in ring.getOutgoing()[net.getEdge("ring_1_2")]) == [(0, 0), (1, 1)]
    assert net.getEdge("in_0").getSpeed() == pytest.approx(13.89)
    assert ring.getSpeed() == pytest.approx(13.89)


def test_vtypes_file() -> None:
    root = ET.parse(shipped_file("vtypes.add.xml")).getroot()
    dist = root.find("vTypeDistribution[@id='background']")
    types = dist.findall("vType")
    assert 4 <= len(types) <= 6
    assert sum(float(t.get("probability")) for t in types) == pytest.approx(1.0)
    for attr in ("speedFactor", "tau", "accel", "decel", "lcAssertive", "sigma"):
        assert len({t.get(attr) for t in types}) > 1, attr
    assert min(float(t.get("tau")) for t in types) >= 1.0  # collision-free Krauss at 1 s steps
    rl = root.find("vType[@id='charsim_rl']")
    assert {k: rl.get(k) for k in ("sigma", "accel", "decel", "emergencyDecel", "length",
                                   "minGap", "tau", "color")} == {
        "sigma": "0.0", "accel": "2.6", "decel": "4.5", "emergencyDecel": "9.0",
        "length": "5.0", "minGap": "2.5", "tau": "1.0", "color": "red"}


def test_shipped_file_unknown_name() -> None:
    with pytest.raises(NetworkError, match=r"shipped file 'nope.xml' not found"):
        shipped_file("nope.xml")


# --------------------------------------------------------------- load / user nets


def test_load_net_missing_file(tmp_path: Path) -> None:
    with pytest.raises(NetworkError, match=r"network file '.*x\.net\.xml' does not exist$"):
        load_net(tmp_path / "x.net.xml")


def test_load_net_not_xml(tmp_path: Path) -> None:
    bad = tmp_path / "bad.net.xml"
    bad.write_text("this is not xml\n")
    with pytest.raises(NetworkError, match=r"'.*bad\.net\.xml' is not XML: syntax error: line 1"):
        load_net(bad)


def test_load_net_xml_but_not_a_net(tmp_path: Path) -> None:
    rou = tmp_path / "routes.xml"
    rou.write_text('<routes><vehicle id="a" depart="0"/></routes>')
    with pytest.raises(NetworkError, match=r"'.*routes\.xml' is not a SUMO network: root element "
                                           r"is <routes>, expected <net>"):
        load_net(rou)


def test_load_net_directory(tmp_path: Path) -> None:
    with pytest.raises(NetworkError, match="is a directory"):
        load_net(tmp_path)


def test_net_without_roundabout_is_accepted_with_warning(grid_net: Path) -> None:
    info = inspect_net(grid_net)
    assert info.roundabouts == () and info.ring_edges == frozenset() and info.ring_lanes == 0
    assert len(info.entry_edges) == 8 and len(info.exit_edges) == 8
    assert not any(e.startswith(":") for e in info.entry_edges + info.exit_edges)
    assert len(info.routes) == 8 * 7  # every other fringe edge, no U-turn back out
    assert all(info.ring_exit_edge(r) is None for r in info.routes)
    assert len(info.warnings) == 1 and info.warnings[0].startswith("no <roundabout> in network")


def test_net_without_entries_is_rejected(tmp_path: Path) -> None:
    _run("netgenerate", "--grid", "--grid.number", "2", "--grid.length", "100",
         "-o", "closed.net.xml", cwd=tmp_path)
    with pytest.raises(NetworkError, match=r"'closed\.net\.xml' has no drivable route"):
        inspect_net(tmp_path / "closed.net.xml")


def test_pedestrian_lanes_are_not_drivable(tmp_path: Path) -> None:
    (tmp_path / "p.nod.xml").write_text(
        '<nodes><node id="a" x="0" y="0"/><node id="b" x="100" y="0"/>'
        '<node id="c" x="200" y="0"/></nodes>')
    (tmp_path / "p.edg.xml").write_text(
        '<edges>'
        '<edge id="ab" from="a" to="b" numLanes="1" speed="13.89" sidewalkWidth="2"/>'
        '<edge id="bc" from="b" to="c" numLanes="1" speed="13.89"/>'
        '<edge id="walk" from="c" to="a" numLanes="1" allow="pedestrian" '
        'shape="200,0 200,50 0,50 0,0"/>'
        '</edges>')
    _run("netconvert", "-n", "p.nod.xml", "-e", "p.edg.xml", "-o", "p.net.xml", cwd=tmp_path)
    info = inspect_net(tmp_path / "p.net.xml")
    assert info.total_lanes == 4  # ab: sidewalk + road, bc: road, walk: footpath
    assert info.drivable_lanes == 2
    assert info.entry_edges == ("ab",) and info.exit_edges == ("bc",)
    assert [r.edges for r in info.routes] == [("ab", "bc")]
    assert info.bbox[3] == pytest.approx(50.0)  # the footpath's shape counts


def test_network_module_never_imports_libsumo() -> None:
    code = ("import sys, charsim.network, charsim.cli.net; "
            "print(any(m in sys.modules for m in ('libsumo', 'traci')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# -------------------------------------------------------------------------- CLI


runner = CliRunner()


def test_cli_check_default_net() -> None:
    res = runner.invoke(net_cli.app, ["check", str(default_net())])
    assert res.exit_code == 0, res.output
    assert "in_0 in_1 in_2 in_3" in res.output
    assert "out_0 out_1 out_2 out_3" in res.output
    assert "12 entry->exit" in res.output
    assert "24 drivable (passenger) of 24" in res.output


def test_cli_check_json(grid_net: Path) -> None:
    res = runner.invoke(net_cli.app, ["check", "--json", str(grid_net)])
    assert res.exit_code == 0
    data = json.loads(res.stdout)
    assert len(data["routes"]) == 56 and data["ring_lanes"] == 0
    assert data["warnings"][0].startswith("no <roundabout>")
    assert "warning:" in res.stderr


def test_cli_check_garbage_file(tmp_path: Path) -> None:
    bad = tmp_path / "garbage.net.xml"
    bad.write_bytes(b"\x00\x01garbage")
    res = runner.invoke(net_cli.app, ["check", str(bad)])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("error: network file") and "garbage.net.xml" in lines[0]


def test_cli_build_rejects_ring_lanes_9(tmp_path: Path) -> None:
    out = tmp_path / "r.net.xml"
    res = runner.invoke(net_cli.app, ["build", "--ring-lanes", "9", "--out", str(out)])
    assert res.exit_code == 2
    assert res.stderr.strip() == "error: ring_lanes=9 is out of range; valid: 1..4"
    assert not out.exists()


def test_cli_build_writes_net(tmp_path: Path) -> None:
    out = tmp_path / "r.net.xml"
    res = runner.invoke(net_cli.app, ["build", "--arms", "5", "--ring-speed", "11.11",
                                      "--arm-length", "80", "--out", str(out),
                                      "--sources", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "5 entries, 5 exits, 20 routes" in res.output
    assert (tmp_path / "roundabout.edg.xml").is_file()
    net = load_net(out)
    assert net.getEdge("ring_4_0").getSpeed() == pytest.approx(11.11)
    assert net.getEdge("in_4").getSpeed() == pytest.approx(13.89)


def test_cli_build_help_states_units_and_ranges() -> None:
    res = runner.invoke(net_cli.app, ["build", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    for text in ("[m], 10..200", "[-], 1..4", "[-], 3..6", "[m], 20..2000", "[m/s], 1..40"):
        assert text in res.output, text


def test_grid_town_builds_every_roundabout_and_routes_through_several(tmp_path: Path) -> None:
    from charsim.network import parse_grid

    out = tmp_path / "town.net.xml"
    res = CliRunner().invoke(net_cli.app, ["build", "--grid", "2x3", "--ring-lanes", "1",
                                           "--arm-length", "120", "--out", str(out)])
    assert res.exit_code == 0, res.output
    info = inspect_net(out)
    assert len(info.roundabouts) == 6
    assert all(rb.radius_m == pytest.approx(35.0, abs=0.1) for rb in info.roundabouts)
    assert info.ring_lanes == 1
    assert len(info.entry_edges) == len(info.exit_edges) == 2 * (2 + 3)  # border arms
    rings = [{e for e in rb.edges} for rb in info.roundabouts]
    passes = [sum(any(e in ring for e in r.edges) for ring in rings) for r in info.routes]
    assert max(passes) >= 3 and min(passes) >= 1  # routes cross several roundabouts
    check = CliRunner().invoke(net_cli.app, ["check", str(out)])
    assert check.exit_code == 0 and check.output.count("roundabout ") >= 6
    assert parse_grid("3X4") == (3, 4)
    for bad, named in (("2y2", "ROWSxCOLS"), ("0x2", "1..10"), ("2 x 2", "ROWSxCOLS"),
                       ("+2x2", "ROWSxCOLS"), ("2x\u0662", "ROWSxCOLS")):
        with pytest.raises(ConfigError, match=named):
            parse_grid(bad)
    res = CliRunner().invoke(net_cli.app, ["build", "--grid", "2x2", "--arms", "3", "--out",
                                           str(tmp_path / "bad.net.xml")])
    assert res.exit_code == 2 and "arms=4" in res.output
    assert not (tmp_path / "bad.net.xml").exists()


# ------------------------------------------------ what SUMO refuses, and build's outputs


def _broken_nets(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Nets sumolib reads and SUMO refuses (with SUMO's reason), made from the shipped one."""
    text = default_net().read_text()
    no_node = tmp_path / "no_node.net.xml"
    no_node.write_text("\n".join(ln for ln in text.splitlines() if '<junction id="f0"' not in ln))
    bogus = tmp_path / "bogus_ring.net.xml"
    bogus.write_text(re.sub(r'<roundabout nodes="r0 r1 r2 r3" edges="[^"]*"',
                            '<roundabout nodes="r0 r1 r2 r3" edges="ring_0_1 bogus"', text))
    assert bogus.read_text() != text
    return {"no_node": (no_node, "Unknown from-node 'f0' for edge 'in_0'"),
            "bogus": (bogus, "Unknown edge 'bogus' in roundabout")}


@pytest.mark.parametrize("case", ["no_node", "bogus"])
def test_cli_check_runs_sumo_and_gives_its_reason(tmp_path: Path, case: str) -> None:
    path, reason = _broken_nets(tmp_path)[case]
    inspect_net(path)  # sumolib alone reads it
    res = runner.invoke(net_cli.app, ["check", str(path)])
    assert res.exit_code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: network file") and reason in lines[0], lines


@pytest.mark.parametrize("backend", ["libsumo", "traci"])
def test_run_on_a_net_sumo_refuses_is_one_line_with_its_reason(tmp_path: Path, backend: str) -> None:
    path, reason = _broken_nets(tmp_path)["no_node"]
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "charsim", "run", "--net", str(path), "--backend",
                           backend, "--steps", "20", "-q", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: SUMO") and reason in lines[0], lines
    assert "Traceback" not in proc.stderr + proc.stdout
    assert not out.exists() and not list(tmp_path.glob("run*partial*"))


def test_a_path_with_a_comma_is_refused_by_name(tmp_path: Path) -> None:
    """SUMO splits file options at commas: the run would fail with SUMO's "File 'a' is not
    accessible" for each half; charsim says why before SUMO starts."""
    path = tmp_path / "my,net.net.xml"
    path.write_bytes(default_net().read_bytes())
    res = runner.invoke(net_cli.app, ["check", str(path)])
    assert res.exit_code == 2 and "has a comma in its path" in res.stderr
    from tests.cli_helpers import invoke, stderr_of

    out = tmp_path / "run"
    res = invoke("run", "--net", str(path), "--steps", "10", "-q", "--out", str(out))
    assert res.exit_code == 2
    assert stderr_of(res).strip().startswith("error: network file") and "comma" in stderr_of(res)
    assert not out.exists()


def test_a_negative_edge_length_is_one_error(tmp_path: Path) -> None:
    bad = tmp_path / "neg.net.xml"
    bad.write_text(re.sub(r'length="[0-9.]+"', 'length="-5"', default_net().read_text()))
    with pytest.raises(NetworkError, match="has length -5; lengths are >= 0 m"):
        inspect_net(bad)
    res = runner.invoke(net_cli.app, ["check", str(bad)])
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1


def test_build_gz_out_is_gzip_compressed(tmp_path: Path) -> None:
    out = tmp_path / "r.net.xml.gz"
    res = runner.invoke(net_cli.app, ["build", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:2] == b"\x1f\x8b"  # gzip's magic
    info = inspect_net(out)
    assert len(info.routes) == 12


@pytest.mark.parametrize("name", ["roundabout.edg.xml", "roundabout.nod.xml"])
def test_build_out_that_is_a_sources_file_is_refused_before_writing(tmp_path: Path, name: str) -> None:
    res = runner.invoke(net_cli.app, ["build", "--sources", str(tmp_path), "--out",
                                      str(tmp_path / name)])
    assert res.exit_code == 2
    assert "is one of the sources' files" in res.stderr
    assert list(tmp_path.iterdir()) == []


def test_build_interrupted_after_writing_says_the_net_was_written(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C during the summary's inspection (seconds on a big town) came after the net
    was written; the message said "nothing was written"."""
    def interrupted(*a: object, **k: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(net_cli, "inspect_net", interrupted)
    out = tmp_path / "r.net.xml"
    res = runner.invoke(net_cli.app, ["build", "--out", str(out)])
    assert res.exit_code == 130
    assert f"the network was written to {out}" in res.stderr
    assert "nothing was written" not in res.stderr
    assert inspect_net(out).routes


def test_run_says_the_nets_warnings(grid_net: Path, tmp_path: Path) -> None:
    from tests.cli_helpers import invoke, stderr_of

    res = invoke("run", "--net", str(grid_net), "--steps", "10", "-q", "--out", str(tmp_path / "r"))
    assert res.exit_code == 0, res.output
    assert "warning: no <roundabout> in network" in stderr_of(res)


def test_config_yaml_reruns_a_relative_net_from_anywhere(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """config.yaml held `net: nets/r.net.xml`, relative to the first run's working
    directory: rerunning it from elsewhere said the file does not exist."""
    from charsim.config import load_config
    from tests.cli_helpers import invoke

    (tmp_path / "nets").mkdir()
    (tmp_path / "nets" / "r.net.xml").write_bytes(default_net().read_bytes())
    monkeypatch.chdir(tmp_path)
    res = invoke("run", "--net", "nets/r.net.xml", "--steps", "10", "-q", "--out", "first")
    assert res.exit_code == 0, res.output
    cfg = load_config(tmp_path / "first" / "config.yaml")
    assert cfg.net == str(tmp_path / "nets" / "r.net.xml")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    res = invoke("run", "--config", str(tmp_path / "first" / "config.yaml"), "-q", "--out", "again")
    assert res.exit_code == 0, res.output
    assert load_config(elsewhere / "again" / "config.yaml") == cfg
