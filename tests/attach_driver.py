"""The owner of a SUMO that charsim attaches to, run as its own process by tests/test_attach.py.

    python tests/attach_driver.py PORT STEPS LOG.json [HOLD_AT HOLD_S]

Connects with plain ``traci`` (order 1), adds one vehicle ``drv_0`` of its own at step 3
(a vType of the test's route file), steps STEPS times (0: until SUMO ends the
simulation) and records the estimates charsim publishes (``charsim.c_mu.1``) per vehicle.
HOLD_AT, HOLD_S: after step HOLD_AT it makes no step for HOLD_S seconds (as a paused
sumo-gui does), holding every other client's step up; it writes ``LOG.json.held`` then.
"""

from __future__ import annotations

import json
import sys
import time

import traci
from cosim_client import connect  # this script's folder (tests/) leads sys.path
from traci.exceptions import FatalTraCIError


def main() -> None:
    port, steps, log_path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    hold_at, hold_s = (int(sys.argv[4]), float(sys.argv[5])) if len(sys.argv) > 5 else (-1, 0.0)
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
            if k == hold_at:
                with open(log_path + ".held", "w") as fh:
                    fh.write(str(k))
                time.sleep(hold_s)
    except FatalTraCIError:  # SUMO reached its --end
        log["ended_by_sumo"] = True
    else:
        traci.close()
    with open(log_path, "w") as fh:
        json.dump(log, fh)


if __name__ == "__main__":
    main()
