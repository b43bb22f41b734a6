"""A plain TraCI co-simulation client, run as its own process by tests/test_cosim.py.

    python tests/cosim_client.py PORT STEPS ORDER LOG.json

Connects with ``traci.init(port=PORT)`` + ``setOrder(ORDER)``, steps STEPS times (after
charsim has left it runs on alone, slowly, so that a test can see charsim did not wait),
adds one vehicle ``ext_0`` on a route of its own at step 5 and removes the first of
charsim's controlled vehicles (``rl_*``) it sees after step 40 and the first background
vehicle (``bg_*``) after step 60, each mid-route (not on its route's last edge). Writes
what it saw to LOG.json (with the most vehicle subscription results it was ever sent: it
subscribes to nothing itself).
"""

from __future__ import annotations

import json
import sys
import time

import traci


def connect(port: int, order: int, timeout_s: float) -> None:
    """``traci.init(port)`` once SUMO listens (retried for ``timeout_s``), then ``setOrder``."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            traci.init(port=port, numRetries=0)
            break
        except Exception:  # noqa: BLE001 - SUMO not listening yet
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    traci.setOrder(order)


def mid_route(vid: str) -> bool:
    """On its route, before the last edge (so its end cannot be an arrival)."""
    return traci.vehicle.getRouteIndex(vid) < len(traci.vehicle.getRoute(vid)) - 1


def main() -> None:
    port, steps, order, log_path = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    connect(port, order, timeout_s=300.0)
    log: dict = {"removed": None, "removed_bg": None, "params": {}, "step_wall_max_s": 0.0,
                 "steps": 0, "subscribed_max": 0}
    route_added = False
    for k in range(steps):
        t0 = time.monotonic()
        traci.simulationStep()
        log["step_wall_max_s"] = max(log["step_wall_max_s"], time.monotonic() - t0)
        log["steps"] = k + 1
        # this client subscribes to nothing: SUMO shares subscriptions among its clients, so
        # any result here would be charsim's (and errors for the vehicles removed below)
        log["subscribed_max"] = max(log["subscribed_max"],
                                    len(traci.vehicle.getAllSubscriptionResults()))
        ids = traci.vehicle.getIDList()
        if k == 5 and not route_added:
            edges = traci.route.getEdges(traci.route.getIDList()[0])
            traci.route.add("ext_route", edges)
            traci.vehicle.add("ext_0", "ext_route", typeID="background", depart="now")
            route_added = True
        for key, prefix, after in (("removed", "rl_", 40), ("removed_bg", "bg_", 60)):
            if log[key] is None and k > after:
                for v in ids:
                    if v.startswith(prefix) and mid_route(v):
                        traci.vehicle.remove(v)
                        log[key] = v
                        break
        gone = {log["removed"], log["removed_bg"]}
        for v in ids:
            if v.startswith("rl_") and v not in log["params"] and v not in gone:
                val = traci.vehicle.getParameter(v, "charsim.c_mu.1")
                if val:
                    log["params"][v] = float(val)
        if k >= steps // 2:
            time.sleep(0.03)  # charsim has left by now: it must not have waited for this
    log["finished_at"] = time.time()
    traci.close()
    with open(log_path, "w") as fh:
        json.dump(log, fh)


if __name__ == "__main__":
    main()
