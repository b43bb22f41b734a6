"""The scenario pipeline: a :class:`~charsim.session.Session` with the hooks its config asks for.

The session is the bare run loop (world + controller + records); what watches it is
composed here, above both, so the loop never imports inference:

    session = build_session(cfg)       # + live inference when cfg.inference.enabled
    live = session.hooks.get("inference")
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from charsim.config import ScenarioConfig, as_config
from charsim.controllers import Controller
from charsim.iin.live import LiveInference
from charsim.session import Session
from charsim.sim.backend import Connection


def build_session(cfg: ScenarioConfig | dict[str, Any], controller: Controller | None = None,
                  record: bool = True, inference: LiveInference | None = None,
                  connection: Connection | None = None, stride: int = 1) -> Session:
    """A session for ``cfg`` (a scenario, or a dict of its fields as the envs take): its
    controller (or ``controller``) and, when
    ``cfg.inference.enabled`` (or given ``inference``), the observer + online IIN hook
    under the name ``"inference"``. ``connection`` / ``stride``: run on a SUMO someone
    else started (see :class:`~charsim.session.Session`).

    Raises:
        ConfigError: the IIN model cannot be loaded or does not fit the scenario.
    """
    cfg = as_config(cfg, source="build_session config")
    session = Session(cfg, controller=controller, record=record, connection=connection,
                      stride=stride)
    if inference is None and cfg.inference.enabled:
        try:
            inference = LiveInference.from_config(cfg, centre=session.world.centre, record=record)
        except BaseException:
            session.close()
            raise
    if inference is not None:
        session.add_hook(inference, "inference")
    return session


class AttachInfo:
    """Session hook of an attached session: its ``attach`` entry of ``summary.json``
    (where charsim joined, SUMO's step, the stride, and why it left)."""

    def __init__(self, host: str, port: int, order: int, sumo_step_s: float, stride: int,
                 net: Path) -> None:
        self.info: dict[str, Any] = {"host": host, "port": int(port), "order": int(order),
                                     "sumo_step_length_s": float(sumo_step_s),
                                     "stride": int(stride), "net": str(net), "ended": None}

    def __call__(self, session: Session, step: Any) -> None:
        pass

    def summary(self, session: Session) -> dict[str, Any]:
        return dict(self.info)


def attach_session(port: int, host: str = "localhost", order: int = 1,
                   steps: int | None = None, timeout_s: float = 60.0,
                   net: str | Path | None = None, record: bool = True,
                   model: str | None = None) -> Session:
    """Join a SUMO someone else started as one more TraCI client (``order``) and build a
    session on it that drives nothing and observes and infers every vehicle there.

    Charsim observes every 0.1 s (the cadence the IIN was trained at): every ``stride``
    SUMO steps, where SUMO's step length divides 0.1 s. The network is the one SUMO
    runs (its ``net-file`` option), or ``net``. ``steps`` [0.1 s steps]: when to leave
    (``None``: when SUMO ends). The session's ``attach`` hook records where it joined.

    Raises:
        SimulationError: nothing listens, the order is taken, or SUMO's step length does
            not divide 0.1 s (the connection is closed first; SUMO is never stopped).
        NetworkError: the network file SUMO names is not readable here (give ``net``).
    """
    from charsim.config import build_config
    from charsim.errors import NetworkError
    from charsim.sim.backend import TRAINED_STEP_S, observe_stride

    conn = Connection.attach(port, host=host, order=order, timeout_s=timeout_s)
    try:
        dt = float(conn.api.simulation.getDeltaT())
        stride = observe_stride(dt)
        if net is None:
            named = str(conn.api.simulation.getOption("net-file")).strip()
            if not named:
                raise NetworkError(f"SUMO on {host}:{port} names no net-file; pass --net")
            net_path = Path(named)
            if not net_path.is_file():
                raise NetworkError(f"SUMO on {host}:{port} runs network '{named}', which is not "
                                   "a file here (a relative path, another machine?); pass "
                                   "--net with its .net.xml")
        else:
            net_path = Path(net)
        cfg = build_config({
            "name": "attach", "net": str(net_path),
            "sim": {"backend": "traci", "step_length": TRAINED_STEP_S,
                    "steps": int(steps) if steps is not None else 2**31 - 1,
                    "num_clients": 2, "traci_port": int(port), "order": int(order),
                    "client_timeout": float(timeout_s)},
            "demand": {"density": 0.0, "controlled_share": 0.0},
            "control": {"controller": "sumo"},
            "observer": {"targets": "all"},
            "inference": {"enabled": True, "model": model},
        }, source="attach")
        session = build_session(cfg, record=record, connection=conn, stride=stride)
        session.add_hook(AttachInfo(host, port, order, dt, stride, net_path), "attach")
        return session
    except BaseException:
        conn.leave()  # never stop someone else's SUMO
        raise
