"""The owner of a SUMO that charsim attaches to, run as its own process by tests/test_attach.py.

    python tests/attach_driver.py PORT STEPS LOG.json

Connects with plain ``traci`` (order 1), adds one vehicle ``drv_0`` of its own at step 3
(a vType of the test's route file), steps STEPS times (0: until SUMO ends the
simulation) and records the estimates charsim publishes (``charsim.c_mu.1``) per vehicle.
"""

from __future__ import annotations

import json
import sys

import traci
from cosim_client import connect  # this script's folder (tests/) leads sys.path
from traci.exceptions import FatalTraCIError


def main() -> None:
    port, steps, log_path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    connect(port, 1, timeout_s=120.0)
    log: dict = {"steps": 0, "params": {}, "ended_by_sumo": False}
    k = 0
    try:
        while steps == 0 or k < steps:
            traci.simulationStep()
            k += 1
            log["steps"] = k
            if k == 3:
                traci.vehicle.add("drv_0", "own_route", typeID="mine", depart="now")
            for v in traci.vehicle.getIDList():
                val = traci.vehicle.getParameter(v, "charsim.c_mu.1")
                if val:
                    log["params"][v] = float(val)
            log["time"] = traci.simulation.getTime()
    except FatalTraCIError:  # SUMO reached its --end
        log["ended_by_sumo"] = True
    else:
        traci.close()
    with open(log_path, "w") as fh:
        json.dump(log, fh)


if __name__ == "__main__":
    main()
